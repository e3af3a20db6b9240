"""Fit the surrogate perception model (lf_env.sensors) to measured errors.

Pure numpy/scipy, no torch, no pybullet. The surrogate (see :mod:`lf_env.sensors`) models

* the visible part of the leader, from its half width w: centre c and cut fraction;
* the bearing class: ``idx = bin(c + sigma_b(cut) n)``, then a one-bin slip with probability
  ``p(cut)``; ``sigma_b(cut) = bearing_noise + bearing_noise_cut * cut``, ``p(cut) =
  misclass + (misclass_cut - misclass) * cut``;
* the range: ``L_hat = c(phi) [L (1 + range_bias_cut * cut) + (range_noise + range_noise_quad
  L^2) n] + range_bias_m`` with ``c(phi) = cos(phi)`` for a z-depth estimator
  (``range_z_depth``) and 1 otherwise;
* detection: visible fraction >= ``detect_min_visible``;
* AR(1) noise with coefficient ``correlation`` per control step.

The fits are maximum likelihood for the per-step marginals (bearing: the exact class
probabilities of the model; range: Gaussian), each mixed with an outlier component (a
fitted share of the steps whose class is uniform over the bins, or whose range error is
uniform over the errors' span: gross errors the surrogate cannot produce, such as a
detection of something other than the leader, which would otherwise inflate the fitted
noise of every step; the share is reported as ``outlier_prob``), a threshold search for the
detection limit,
and simulation (indirect inference) for the AR(1) coefficient: the surrogate is replayed on
the measured true trajectories for a grid of coefficients and the one whose lag-1
autocorrelation of the errors matches the measured one is kept.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
from scipy import optimize, special

from lf_env.config import SafeSetConfig, SensorConfig
from lf_env.geometry import wrap_angle
from lf_env.sensors import NoiseState, perceive, visibility

__all__ = [
    "BearingFit",
    "RangeFit",
    "autocorr_lag1",
    "fit_bearing",
    "fit_detection",
    "fit_range",
    "replay_surrogate",
    "scores",
]


#: Starting outlier shares of the fits: the likelihood has a local optimum where a wide
#: noise explains the gross errors instead (from 0.01 the default pipeline's bearing fit
#: ends there, 50 nats worse than from 0.001), so each fit starts from both.
_OUTLIER_STARTS = (0.001, 0.01)


def _best_of_starts(nll, starts, options: dict):
    """Nelder-Mead from each start; the result with the least ``nll``."""
    runs = [optimize.minimize(nll, np.asarray(s, float), method="Nelder-Mead", options=options)
            for s in starts]  # fmt: skip
    return min(runs, key=lambda r: r.fun)


def scores(x: np.ndarray, x_hat: np.ndarray) -> np.ndarray:
    """Per-step nonconformity scores ``||x - x_hat||`` (angles wrapped), ``[...]``."""
    d = np.asarray(x, float) - np.asarray(x_hat, float)
    d[..., 1:] = wrap_angle(d[..., 1:])
    return np.linalg.norm(d, axis=-1)


def _phi_of_norm(z: np.ndarray) -> np.ndarray:
    return 0.5 * special.erfc(-z / np.sqrt(2.0))


def class_probability(
    center: np.ndarray,
    sigma: np.ndarray,
    p_slip: np.ndarray,
    psi: float,
    k: int,
    cls: np.ndarray,
) -> np.ndarray:
    """The surrogate's probability ``[T]`` of bearing class ``cls`` (of its distribution over
    the k classes: a Gaussian bearing quantised into k bins over the FOV, then a slip to a
    neighbouring bin with probability ``p_slip``, split evenly; a slip past the first or
    last bin stays there).

    Args:
        center: ``[T]`` bearing of the visible part's centre, rad.
        sigma: ``[T]`` pre-quantisation noise std, rad.
        p_slip: ``[T]`` one-bin slip probability.
        psi: Half FOV.
        k: Classes.
        cls: ``[T]`` the classes, in ``0..k-1``.
    """
    edges = np.linspace(-psi, psi, k + 1)[1:-1]
    scale = np.maximum(sigma, 1e-9)

    def cdf(j: np.ndarray) -> np.ndarray:  # P(bin < j): 0 below the first bin, 1 above the last
        inner = _phi_of_norm((edges[np.clip(j - 1, 0, k - 2)] - center) / scale)
        return np.where(j <= 0, 0.0, np.where(j >= k, 1.0, inner))

    def p_bin(j: np.ndarray) -> np.ndarray:
        return cdf(j + 1) - cdf(j)

    half = 0.5 * p_slip
    own = p_bin(cls)
    q = (1.0 - p_slip) * own
    q = np.where(cls >= 1, q + half * p_bin(cls - 1), q)  # slip up from cls - 1
    q = np.where(cls <= k - 2, q + half * p_bin(cls + 1), q)  # slip down from cls + 1
    return np.where((cls == 0) | (cls == k - 1), q + half * own, q)


@dataclass
class BearingFit:
    """Fitted bearing-model parameters and the fit's negative log likelihood."""

    half_width_m: float
    bearing_noise_rad: float
    bearing_noise_cut_rad: float
    misclass_prob: float
    misclass_prob_cut: float
    outlier_prob: float
    nll: float
    n: int


def fit_bearing(
    x: np.ndarray,
    cls: np.ndarray,
    psi: float,
    k: int,
    half_widths: np.ndarray | None = None,
) -> BearingFit:
    """Maximum-likelihood fit of the surrogate's bearing model to observed classes.

    Args:
        x: ``[T, 3]`` true relative states of the detected steps.
        cls: ``[T]`` observed (predicted) bearing classes.
        psi: Half FOV.
        k: Classes.
        half_widths: Grid of leader half widths to try (m).

    Returns:
        The best fit over the grid.
    """
    half_widths = np.arange(0.08, 0.205, 0.01) if half_widths is None else half_widths
    cls = np.asarray(cls, dtype=np.int64)
    best: BearingFit | None = None
    for w in half_widths:
        center, frac = visibility(x, psi, float(w))
        cut = 1.0 - frac

        def nll(theta, center=center, cut=cut):
            s0, s1 = np.exp(theta[0]), np.exp(theta[1])
            p0, p1 = special.expit(theta[2]), special.expit(theta[3])
            eps = special.expit(theta[4])
            q = class_probability(center, s0 + s1 * cut, p0 + (p1 - p0) * cut, psi, k, cls)
            q = (1.0 - eps) * q + eps / k
            return -np.sum(np.log(np.maximum(q, 1e-12)))

        res = _best_of_starts(
            nll,
            [
                [
                    np.log(0.02),
                    np.log(0.05),
                    special.logit(0.05),
                    special.logit(0.2),
                    special.logit(e),
                ]
                for e in _OUTLIER_STARTS
            ],
            {"maxiter": 4000},
        )
        th = res.x
        fit = BearingFit(
            float(w),
            float(np.exp(th[0])),
            float(np.exp(th[1])),
            float(special.expit(th[2])),
            float(special.expit(th[3])),
            float(special.expit(th[4])),
            float(res.fun),
            int(len(cls)),
        )
        if best is None or fit.nll < best.nll:
            best = fit
    return best


@dataclass
class RangeFit:
    """Fitted range-model parameters (``range_z_depth`` is the estimator's, not fitted)."""

    range_noise_m: float
    range_noise_quad: float
    range_bias_cut: float
    range_bias_m: float
    range_z_depth: bool
    outlier_prob: float
    residual_bias_m: float
    nll: float
    n: int


def fit_range(
    l_true: np.ndarray,
    l_hat: np.ndarray,
    cut: np.ndarray,
    phi: np.ndarray | None = None,
    z_depth: bool = False,
) -> RangeFit:
    """Maximum likelihood of ``L_hat ~ N(c L (1 + b cut) + c0, (c (a + q L^2))^2)``, mixed
    with a share of outliers uniform over the span of ``L_hat - c L``.

    ``c = cos(phi)`` for a z-depth estimator (``z_depth``), else 1; ``c0`` is the constant
    bias (the visible surface's offset, the background a loose box mixes in).

    Args:
        l_true: ``[T]`` true L, m.
        l_hat: ``[T]`` estimated L, m.
        cut: ``[T]`` cut fraction in [0, 1].
        phi: ``[T]`` true bearing, rad (needed with ``z_depth``).
        z_depth: The estimator returns a z-depth, not a distance.

    Returns:
        The fit, with the median residual of the fully visible steps under the fitted model
        (a value far from 0 says the model misses a structure).
    """
    l_true, l_hat, cut = (np.asarray(v, float) for v in (l_true, l_hat, cut))
    if z_depth and phi is None:
        raise ValueError("fit_range(z_depth=True) needs the true bearing phi")
    c = np.cos(np.asarray(phi, float)) if z_depth else np.ones_like(l_true)
    raw = l_hat - c * l_true
    outlier_density = 1.0 / max(float(np.ptp(raw)), 1e-3)

    def nll(theta):
        a, q, b, c0 = np.exp(theta[0]), np.exp(theta[1]), theta[2], theta[3]
        eps = special.expit(theta[4])
        s = c * (a + q * l_true**2)
        r = l_hat - c * l_true * (1.0 + b * cut) - c0
        normal = np.exp(-0.5 * (r / s) ** 2) / (np.sqrt(2.0 * np.pi) * s)
        return -np.sum(np.log((1.0 - eps) * normal + eps * outlier_density))

    res = _best_of_starts(
        nll,
        [
            [np.log(0.01), np.log(0.01), 0.0, float(np.median(raw)), special.logit(e)]
            for e in _OUTLIER_STARTS
        ],
        {"maxiter": 12000, "xatol": 1e-7, "fatol": 1e-7},
    )
    a, q, b, c0 = np.exp(res.x[0]), np.exp(res.x[1]), max(res.x[2], 0.0), res.x[3]
    eps = float(special.expit(res.x[4]))
    full = cut <= 0
    model = c * l_true * (1.0 + b * cut) + c0
    bias = float(np.median((l_hat - model)[full])) if full.any() else float("nan")
    return RangeFit(float(a), float(q), float(b), float(c0), bool(z_depth), eps, bias,
                    float(res.fun), int(len(l_true)))  # fmt: skip


def fit_detection(frac: np.ndarray, detected: np.ndarray) -> float:
    """Visible-fraction threshold that best separates detected from undetected steps."""
    frac, detected = np.asarray(frac, float), np.asarray(detected, bool)
    grid = np.linspace(0.0, 1.0, 101)
    errors = [np.sum(detected != (frac >= t)) for t in grid]
    best = np.flatnonzero(np.asarray(errors) == np.min(errors))
    return float(grid[best].mean())


def autocorr_lag1(values: np.ndarray, episode: np.ndarray, usable: np.ndarray) -> float:
    """Lag-1 autocorrelation of a per-step series over consecutive usable steps of each episode."""
    v = np.asarray(values, float)
    ok = usable[1:] & usable[:-1] & (episode[1:] == episode[:-1])
    if ok.sum() < 10:
        return float("nan")
    a, b = v[:-1][ok], v[1:][ok]
    a, b = a - a.mean(), b - b.mean()
    return float(np.sum(a * b) / np.sqrt(np.sum(a * a) * np.sum(b * b)))


def replay_surrogate(
    x_true: np.ndarray,
    heading_own: np.ndarray,
    heading_pred: np.ndarray,
    episode: np.ndarray,
    sensor: SensorConfig,
    safe_set: SafeSetConfig,
    seed: int = 0,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Run the surrogate perception along recorded true trajectories (open loop).

    Noise is AR(1) within each episode (fresh, stationary at its first step), and a lost
    leader holds the last estimate, as the batched core does.

    Args:
        x_true: ``[T, 3]`` true relative states, episodes concatenated in time order.
        heading_own: ``[T]`` follower's true heading, rad.
        heading_pred: ``[T]`` predecessor's true heading, rad.
        episode: ``[T]`` episode index of each step.
        sensor: Surrogate parameters.
        safe_set: Safe set (psi_max).
        seed: Noise seed.

    Returns:
        ``(x_hat [T, 3] held, detected [T], fresh [T, 3] this step's raw estimate)``.
    """
    rng = np.random.default_rng(seed)
    t_all = len(x_true)
    draws = rng.standard_normal((t_all, 4))
    slip = rng.uniform(size=(t_all, 2))
    starts = np.r_[True, episode[1:] != episode[:-1]]
    state = np.zeros((t_all, 4))
    s = np.sqrt(1.0 - sensor.correlation**2)
    for t in range(t_all):
        state[t] = draws[t] if starts[t] else sensor.correlation * state[t - 1] + s * draws[t]
    noise = NoiseState.fresh(state)
    out = perceive(x_true, heading_own, heading_pred, noise, slip, sensor, safe_set)
    held = out.x_hat.copy()
    for t in range(1, t_all):
        if not starts[t] and not out.detected[t]:
            held[t] = held[t - 1]
    return held, out.detected, out.x_hat


def with_fitted(
    base: SensorConfig, bearing: BearingFit, rng_fit: RangeFit, detect_min: float, rho: float
) -> SensorConfig:
    """``base`` with the fitted fields replaced."""
    return replace(
        base,
        leader_half_width_m=round(bearing.half_width_m, 3),
        bearing_noise_rad=round(bearing.bearing_noise_rad, 4),
        bearing_noise_cut_rad=round(bearing.bearing_noise_cut_rad, 4),
        misclass_prob=round(bearing.misclass_prob, 4),
        misclass_prob_cut=round(bearing.misclass_prob_cut, 4),
        range_noise_m=round(rng_fit.range_noise_m, 4),
        range_noise_quad=round(rng_fit.range_noise_quad, 4),
        range_bias_cut=round(rng_fit.range_bias_cut, 4),
        range_bias_m=round(rng_fit.range_bias_m, 4),
        range_z_depth=rng_fit.range_z_depth,
        detect_min_visible=round(detect_min, 3),
        correlation=round(rho, 3),
    )
