"""The fit of the surrogate (:class:`lf_env.config.SensorConfig`) to the
real pipeline's errors, the half width chosen by how well a replay reproduces the scores."""

from __future__ import annotations

from dataclasses import asdict
from typing import Any

import numpy as np

from lf_env.config import SensorConfig, WorldConfig
from lf_env.safe_set import min_barrier, risk_group
from lf_env.sensors import visibility
from perception import fit as F
from perception.analysis.tables import TAU

__all__ = ["fit_surrogate"]


def _discrepancy(real: dict[str, np.ndarray], held: np.ndarray, world: WorldConfig) -> float:
    """How far replayed surrogate estimates are from the real ones, in score distribution.

    Sum over risk groups of the Kolmogorov-Smirnov distance between the per-step scores
    (groups with >= 20 real steps) and between the per-trajectory maxima (groups visited
    by >= 5 trajectories), each group judged on h of its own estimates.
    """
    from scipy.stats import ks_2samp

    ep = real["episode"]
    s_r, g_r = (
        F.scores(real["x_true"], real["x_hat"]),
        risk_group(min_barrier(real["x_hat"], world.safe_set)[0], TAU),
    )
    s_s, g_s = F.scores(real["x_true"], held), risk_group(min_barrier(held, world.safe_set)[0], TAU)
    total = 0.0
    for g in range(len(TAU) + 1):
        a, b = s_r[g_r == g], s_s[g_s == g]
        if a.size >= 20:
            total += ks_2samp(a, b).statistic if b.size > 0 else 1.0
        ta = [s_r[(g_r == g) & (ep == e)].max() for e in np.unique(ep[g_r == g])]
        tb = [s_s[(g_s == g) & (ep == e)].max() for e in np.unique(ep[g_s == g])]
        if len(ta) >= 5 and len(tb) > 0:
            total += ks_2samp(ta, tb).statistic
        elif len(ta) >= 5:
            total += 1.0
    return float(total)


def fit_surrogate(
    real: dict[str, np.ndarray],
    x_all: np.ndarray,
    fresh_all: np.ndarray,
    detected_all: np.ndarray,
    world: WorldConfig,
    half_widths: np.ndarray | None = None,
    replay_seeds: int = 5,
) -> tuple[SensorConfig, dict[str, Any]]:
    """Fit the surrogate's parameters to the measured errors.

    For each leader half width w of a grid: the bearing model by maximum likelihood
    (:func:`perception.fit.fit_bearing`), the range model (:func:`perception.fit.fit_range`)
    and the detection limit (:func:`perception.fit.fit_detection`) given w. The half width
    plays two roles in the surrogate (where the cut starts for the bearing, where the
    leader disappears for detection) and the real pipeline need not agree on one value,
    so w is chosen by how well the surrogate, replayed on the real true trajectories,
    reproduces the real per-group score distributions (:func:`_discrepancy`). Last, the
    AR(1) coefficient is chosen to match the lag-1 autocorrelations of the bearing and
    range errors along the real trajectories.

    Args:
        real: Closed-loop records (:func:`run_closed_loop`).
        x_all: ``[T, 3]`` true states of every sample (closed loop + static sweep).
        fresh_all: ``[T, 3]`` fresh estimates (NaN where not detected).
        detected_all: ``[T]`` detected flags.
        world: World configuration (safe set, bins, base sensor config).
        half_widths: Grid of half widths, m.
        replay_seeds: Noise seeds the discrepancy of each half width is averaged over.

    Returns:
        ``(fitted SensorConfig, details)``.
    """
    from perception.bearing_net import bin_of

    psi, k = world.safe_set.psi_max_rad, world.sensor.num_bearing_bins
    base = world.sensor
    grid = np.round(np.arange(0.06, 0.165, 0.01), 3) if half_widths is None else half_widths
    v = np.isfinite(fresh_all[:, 2])
    cls = bin_of(fresh_all[v, 2], psi, k)
    ep = real["episode"]
    replay = (real["x_true"], real["heading_own"], real["heading_pred"], ep)
    per_w = []
    for w in grid:
        bfit = F.fit_bearing(x_all[v], cls, psi, k, half_widths=np.array([w]))
        _, frac = visibility(x_all[v], psi, float(w))
        rfit = F.fit_range(
            x_all[v, 0], fresh_all[v, 0], 1.0 - frac, x_all[v, 2], base.range_z_depth
        )
        _, frac_det = visibility(x_all, psi, float(w))
        detect_min = F.fit_detection(frac_det, detected_all)
        det_errors = int(np.sum(detected_all != (frac_det >= detect_min)))
        sens = F.with_fitted(base, bfit, rfit, detect_min, 0.0)
        # Common random numbers over the grid, averaged over a few noise seeds.
        disc = np.mean(
            [
                _discrepancy(
                    real, F.replay_surrogate(*replay, sens, world.safe_set, seed=s)[0], world
                )
                for s in range(replay_seeds)
            ]
        )
        per_w.append(
            {
                "half_width_m": float(w),
                "bearing": bfit,
                "range": rfit,
                "detect_min_visible": detect_min,
                "detection_errors": det_errors,
                "discrepancy": float(disc),
            }
        )
    best = min(per_w, key=lambda r: r["discrepancy"])
    mle = min(per_w, key=lambda r: r["bearing"].nll)
    bfit, rfit, detect_min = best["bearing"], best["range"], best["detect_min_visible"]

    valid = real["valid"]
    e_phi = real["fresh"][:, 2] - real["x_true"][:, 2]
    e_l = real["fresh"][:, 0] - real["x_true"][:, 0]
    target = (F.autocorr_lag1(e_phi, ep, valid), F.autocorr_lag1(e_l, ep, valid))
    candidates = {}
    for rho in np.round(np.arange(0.0, 0.96, 0.05), 2):
        sens = F.with_fitted(base, bfit, rfit, detect_min, float(rho))
        _, det_s, fresh_s = F.replay_surrogate(*replay, sens, world.safe_set, seed=1)
        ok = det_s & valid
        candidates[float(rho)] = (
            F.autocorr_lag1(fresh_s[:, 2] - real["x_true"][:, 2], ep, ok),
            F.autocorr_lag1(fresh_s[:, 0] - real["x_true"][:, 0], ep, ok),
        )
    rho_best = min(
        candidates,
        key=lambda r: np.nansum((np.asarray(candidates[r]) - np.asarray(target)) ** 2),
    )
    fitted = F.with_fitted(base, bfit, rfit, detect_min, rho_best)
    info = {
        "bearing": asdict(bfit),
        "range": asdict(rfit),
        "detect_min_visible": detect_min,
        "half_width_by_discrepancy_m": best["half_width_m"],
        "half_width_by_bearing_likelihood_m": mle["half_width_m"],
        "half_width_grid": [
            {
                "half_width_m": r["half_width_m"],
                "bearing_nll": r["bearing"].nll,
                "detection_errors": r["detection_errors"],
                "discrepancy": r["discrepancy"],
            }
            for r in per_w
        ],
        "autocorrelation_target": {"bearing": target[0], "range": target[1]},
        "autocorrelation_by_rho": {str(r): list(c) for r, c in candidates.items()},
        "correlation": rho_best,
    }
    return fitted, info
