"""Split, Mondrian and risk-aware conformal calibration, the smooth margin, save/load.

Risk-Aware Mondrian CP (SPEC section 4, paper section "Risk-Aware Mondrian Conformal
Prediction"): the scalar risk ``h(x_hat) = min_l h_l(x_hat)`` is cut by thresholds
``tau_1 < ... < tau_{R-1}`` into R groups. This module numbers the groups from 0:

* group 0 = ``{h < tau_1}`` (highest risk, also every estimate outside the safe set),
* group r = ``{tau_r <= h < tau_{r+1}}``,
* group R-1 = ``{h >= tau_{R-1}}`` (lowest risk).

A value exactly at a threshold belongs to the upper (lower-risk) group. Each calibration
trajectory contributes, to every group it visits, its worst error over its steps in that
group (eq:non-conformity-score); group r's quantile is the ``k``-th smallest of its ``n_r``
scores with ``k = ceil((n_r + 1)(1 - delta_r))`` (eq:quantile), or +inf when ``k > n_r``.
The runtime margin is the piecewise-linear eq:smooth_margin, clipped from below by the
active group's quantile so it never under-covers (SPEC section 5).

The module knows nothing about the leader-follower model: the risk indicator is always
supplied by the caller as ``risk_fn(x_hat [T, n]) -> h [T]``. Everything is numpy only.
"""

from __future__ import annotations

import datetime as _dt
import json
import math
import numbers
import os
import secrets
import warnings
from collections.abc import Callable, Iterable, Sequence
from decimal import Decimal
from fractions import Fraction
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import numpy as np
from numpy.typing import ArrayLike

__all__ = [
    "FORMAT_TAG",
    "FORMAT_VERSION",
    "CalibrationFileError",
    "ConformalWarning",
    "GlobalCP",
    "MarginSource",
    "RiskAwareMondrianCP",
    "ZeroMargin",
    "check_compatible",
    "conformal_quantile",
    "conformal_rank",
    "load_calibration",
    "min_calibration_size",
    "risk_group",
    "smooth_margin",
    "trajectory_scores",
]

FORMAT_TAG = "lf-env-conformal"
FORMAT_VERSION = 1

_KIND_RISK_AWARE = "risk_aware_mondrian"
_KIND_GLOBAL = "global"

RiskFn = Callable[[np.ndarray], ArrayLike]


class ConformalWarning(UserWarning):
    """A calibration that is valid but weak: infinite or non-monotone quantiles, empty groups."""


class CalibrationFileError(ValueError):
    """A calibration file that cannot be trusted (corrupted, foreign or inconsistent)."""


# ----------------------------------------------------------------------------- exact ranks


def _exact_miscoverage(miscoverage: Any, name: str = "miscoverage") -> Fraction:
    """The miscoverage as an exact fraction of its decimal spelling, checked to be in (0, 1).

    A float is read through its shortest round-trip decimal (``repr``), so ``0.44`` becomes
    ``44/100`` and not the binary double ``0.440000000000000002220...``.
    """
    if isinstance(miscoverage, bool) or not isinstance(miscoverage, numbers.Real | Decimal):
        raise ValueError(
            f"{name} must be a real number in the open interval (0, 1), got {miscoverage!r} "
            f"({type(miscoverage).__name__})"
        )
    if isinstance(miscoverage, numbers.Rational):
        frac = Fraction(int(miscoverage.numerator), int(miscoverage.denominator))
    elif isinstance(miscoverage, Decimal):
        if not miscoverage.is_finite():
            raise ValueError(f"{name} must be in the open interval (0, 1), got {miscoverage!r}")
        frac = Fraction(miscoverage)
    else:
        value = float(miscoverage)
        if not math.isfinite(value):
            raise ValueError(f"{name} must be in the open interval (0, 1), got {miscoverage!r}")
        frac = Fraction(repr(value))
    if not 0 < frac < 1:
        raise ValueError(f"{name} must be in the open interval (0, 1), got {miscoverage!r}")
    return frac


def _check_count(n: Any, name: str = "n") -> int:
    if isinstance(n, bool) or not isinstance(n, numbers.Integral):
        raise ValueError(f"{name} must be a non-negative integer, got {n!r} ({type(n).__name__})")
    if n < 0:
        raise ValueError(f"{name} must be a non-negative integer, got {n!r}")
    return int(n)


def conformal_rank(n: int, miscoverage: float) -> int:
    """The split-conformal rank ``k = ceil((n + 1)(1 - delta))``, computed exactly.

    The product is formed in rational arithmetic from the decimal spelling of ``delta``. In
    floating point the rank is one off in thousands of ordinary cases: for ``n = 24`` and
    ``delta = 0.44``, ``25 * (1 - 0.44)`` evaluates to ``14.000000000000002`` and its ceiling
    to 15, while the exact value is ``25 * 56/100 = 14``. A rank one too high gives a larger
    (over-conservative) quantile, or an infinite one when it overshoots ``n``.

    Args:
        n: Number of calibration scores, ``n >= 0``.
        miscoverage: delta in (0, 1); a float, ``Fraction`` or ``Decimal``.

    Returns:
        The 1-indexed rank k, ``1 <= k <= n + 1``; ``k > n`` means no finite quantile.

    Raises:
        ValueError: n is not a non-negative integer or delta is not in (0, 1).
    """
    n = _check_count(n)
    delta = _exact_miscoverage(miscoverage)
    return math.ceil((n + 1) * (1 - delta))


def min_calibration_size(miscoverage: float) -> int:
    """Smallest n for which ``conformal_rank(n, delta) <= n`` (a finite quantile exists).

    ``ceil((n + 1)(1 - delta)) <= n`` iff ``(n + 1)(1 - delta) <= n`` iff ``n >= 1/delta - 1``,
    evaluated exactly (e.g. 99 for delta = 0.01, 9 for 0.1, 2 for 0.45).

    Args:
        miscoverage: delta in (0, 1).

    Returns:
        The minimal calibration-set size, at least 1.
    """
    delta = _exact_miscoverage(miscoverage)
    return max(1, math.ceil(1 / delta - 1))


def _check_scores(scores: ArrayLike, name: str = "scores") -> np.ndarray:
    arr = np.asarray(scores, dtype=float)
    if arr.ndim != 1:
        raise ValueError(f"{name} must be 1-D, got shape {arr.shape}")
    bad = ~np.isfinite(arr)
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise ValueError(f"{name} must be finite, got {arr[i]} at index {i}")
    if (arr < 0).any():
        i = int(np.flatnonzero(arr < 0)[0])
        raise ValueError(
            f"{name} must be non-negative (they are error norms, i.e. margin radii), "
            f"got {arr[i]} at index {i}"
        )
    return arr


def _kth_smallest(scores: np.ndarray, k: int) -> float:
    if k > scores.size:
        return math.inf
    return float(np.partition(scores, k - 1)[k - 1])


def conformal_quantile(scores: ArrayLike, miscoverage: float) -> float:
    """Split-conformal quantile: the k-th smallest score, ``k = conformal_rank(n, delta)``.

    Args:
        scores: ``[n]`` finite non-negative nonconformity scores (e.g. ``||x - x_hat||``).
        miscoverage: delta in (0, 1).

    Returns:
        The quantile q_hat; ``+inf`` (with a :class:`ConformalWarning`) when ``k > n``,
        including ``n = 0``: too few scores certify nothing, they never give a zero margin.

    Raises:
        ValueError: scores not 1-D, not finite or negative; delta not in (0, 1).
    """
    arr = _check_scores(scores)
    k = conformal_rank(arr.size, miscoverage)
    if k > arr.size:
        warnings.warn(
            f"conformal quantile is +inf: {arr.size} score(s) at miscoverage {miscoverage} need "
            f"rank k={k} > n={arr.size}; a finite quantile needs at least "
            f"{min_calibration_size(miscoverage)} scores",
            ConformalWarning,
            stacklevel=2,
        )
        return math.inf
    return _kth_smallest(arr, k)


# ----------------------------------------------------------------------- Mondrian taxonomy


def _check_thresholds(thresholds: ArrayLike, name: str = "thresholds") -> np.ndarray:
    arr = np.asarray(thresholds, dtype=float)
    if arr.ndim != 1:
        raise ValueError(f"{name} must be a 1-D sequence of floats, got shape {arr.shape}")
    if not np.isfinite(arr).all():
        raise ValueError(f"{name} must be finite, got {arr.tolist()}")
    if arr.size > 1 and not (np.diff(arr) > 0).all():
        raise ValueError(f"{name} must be strictly increasing, got {arr.tolist()}")
    return arr


def _check_h(h: ArrayLike, name: str = "h") -> np.ndarray:
    arr = np.asarray(h, dtype=float)
    nan = np.isnan(arr)
    if nan.any():
        where = tuple(int(i) for i in np.argwhere(nan)[0])
        raise ValueError(f"{name} contains NaN (first at index {where}); the risk is undefined")
    return arr


def _groups(h: np.ndarray, tau: np.ndarray) -> np.ndarray:
    # side="right": a value exactly at tau_r lands in the upper (lower-risk) group.
    return np.asarray(np.searchsorted(tau, h, side="right"))


def risk_group(h: ArrayLike, thresholds: ArrayLike) -> np.ndarray:
    """Mondrian taxonomy kappa: the risk group of each risk value.

    Args:
        h: ``[...]`` risk indicator ``min_l h_l(x_hat)``, any shape; ``h < 0`` is group 0.
        thresholds: ``[R - 1]`` strictly increasing finite thresholds (may be empty).

    Returns:
        ``[...]`` integer groups in ``0..R-1``, same shape as h (0-d for a scalar); group 0 is
        ``h < tau_1``, a value exactly at a threshold goes to the upper (lower-risk) group.

    Raises:
        ValueError: h contains NaN, or the thresholds are not strictly increasing and finite.
    """
    tau = _check_thresholds(thresholds)
    return _groups(_check_h(h), tau)


def _group_label(r: int, tau: Sequence[float]) -> str:
    tau = list(tau)
    if not tau:
        return "group 0 (all h)"
    if r == 0:
        return f"group 0 (h < {tau[0]:g})"
    if r == len(tau):
        return f"group {r} (h >= {tau[-1]:g})"
    return f"group {r} ({tau[r - 1]:g} <= h < {tau[r]:g})"


def _check_pairs(
    true_trajectories: Sequence[ArrayLike], estimated_trajectories: Sequence[ArrayLike]
) -> list[tuple[np.ndarray, np.ndarray]]:
    true_list = list(true_trajectories)
    est_list = list(estimated_trajectories)
    if len(true_list) != len(est_list):
        raise ValueError(
            f"got {len(true_list)} true and {len(est_list)} estimated trajectories; "
            "they must pair up one to one"
        )
    pairs = []
    dim = None
    for j, (x, x_hat) in enumerate(zip(true_list, est_list, strict=True)):
        x = np.asarray(x, dtype=float)
        x_hat = np.asarray(x_hat, dtype=float)
        if x.ndim != 2 or x_hat.ndim != 2:
            raise ValueError(
                f"trajectory {j}: expected [T, n] arrays, got true shape {x.shape} and "
                f"estimated shape {x_hat.shape}"
            )
        if x.shape != x_hat.shape:
            raise ValueError(
                f"trajectory {j}: true shape {x.shape} and estimated shape {x_hat.shape} differ"
            )
        if dim is None:
            dim = x.shape[1]
        elif x.shape[1] != dim:
            raise ValueError(
                f"trajectory {j}: state dimension {x.shape[1]} differs from the first "
                f"trajectory's {dim}"
            )
        for label, arr in (("true", x), ("estimated", x_hat)):
            bad = ~np.isfinite(arr)
            if bad.any():
                t, i = (int(v) for v in np.argwhere(bad)[0])
                raise ValueError(
                    f"trajectory {j}: {label} state is not finite ({arr[t, i]}) at step {t}, "
                    f"component {i}"
                )
        pairs.append((x, x_hat))
    return pairs


def _risk_of(risk_fn: RiskFn, x_hat: np.ndarray, j: int) -> np.ndarray:
    h = np.asarray(risk_fn(x_hat), dtype=float)
    if h.shape != (x_hat.shape[0],):
        raise ValueError(
            f"trajectory {j}: risk_fn returned shape {h.shape}, expected ({x_hat.shape[0]},) "
            "(one risk value per step)"
        )
    nan = np.isnan(h)
    if nan.any():
        raise ValueError(
            f"trajectory {j}: risk_fn returned NaN at step {int(np.flatnonzero(nan)[0])}"
        )
    return h


def _group_max_scores(
    pairs: list[tuple[np.ndarray, np.ndarray]], tau: np.ndarray, risk_fn: RiskFn | None
) -> list[np.ndarray]:
    n_groups = tau.size + 1
    # Scores are norms (>= 0), so -1 marks "trajectory never visited this group".
    best = np.full((len(pairs), n_groups), -1.0)
    for j, (x, x_hat) in enumerate(pairs):
        if x.shape[0] == 0:
            continue
        step_scores = np.linalg.norm(x - x_hat, axis=1)
        if risk_fn is None:
            g = np.zeros(x.shape[0], dtype=np.intp)
        else:
            g = _groups(_risk_of(risk_fn, x_hat, j), tau)
        np.maximum.at(best[j], g, step_scores)
    return [best[best[:, r] >= 0, r] for r in range(n_groups)]


def trajectory_scores(
    true_trajectories: Sequence[ArrayLike],
    estimated_trajectories: Sequence[ArrayLike],
    thresholds: ArrayLike,
    risk_fn: RiskFn,
) -> list[np.ndarray]:
    """Trajectory-level nonconformity scores per risk group (eq:non-conformity-score).

    For trajectory j and every group r it visits, ``E_r^j = max ||x^j(t) - x_hat^j(t)||_2``
    over its steps t whose estimate lies in group r, the group coming from
    ``h(x_hat^j(t))``. A trajectory contributes to every group it visits; a zero-length
    trajectory contributes nothing.

    Args:
        true_trajectories: N arrays ``[T_j, n]`` of true states.
        estimated_trajectories: N arrays ``[T_j, n]`` of estimates, paired with the above.
        thresholds: ``[R - 1]`` strictly increasing thresholds on h.
        risk_fn: Maps one estimated trajectory ``[T_j, n]`` to its risk ``[T_j]`` (the min
            barrier ``min_l h_l``). Required: this module does not know the barriers.

    Returns:
        R arrays; array r holds ``[n_r]`` scores, in trajectory order, of the trajectories
        that visit group r.

    Raises:
        ValueError: unpaired or mis-shaped trajectories, non-finite states, or a risk_fn
            output of the wrong shape or with NaN (the message names the trajectory index).
    """
    if not callable(risk_fn):
        raise ValueError(f"risk_fn must be callable x_hat [T, n] -> h [T], got {risk_fn!r}")
    tau = _check_thresholds(thresholds)
    return _group_max_scores(_check_pairs(true_trajectories, estimated_trajectories), tau, risk_fn)


# -------------------------------------------------------------------------- smooth margin


def _check_buffer(buffer: Any, tau: np.ndarray) -> float:
    if isinstance(buffer, bool) or not isinstance(buffer, numbers.Real):
        raise ValueError(f"buffer must be a positive float, got {buffer!r}")
    eps = float(buffer)
    if not (math.isfinite(eps) and eps > 0):
        raise ValueError(f"buffer must be a positive finite float, got {buffer!r}")
    if tau.size > 1:
        gaps = np.diff(tau)
        if eps >= gaps.min():
            r = int(np.argmin(gaps))
            raise ValueError(
                f"buffer {eps:g} must be smaller than every threshold gap; the gap "
                f"{tau[r + 1]:g} - {tau[r]:g} = {gaps[r]:g} is not larger"
            )
    return eps


def _check_quantiles(quantiles: ArrayLike, n_groups: int, name: str = "quantiles") -> np.ndarray:
    q = np.asarray(quantiles, dtype=float)
    if q.shape != (n_groups,):
        raise ValueError(
            f"{name} must have one entry per group: expected shape ({n_groups},) "
            f"(len(thresholds) + 1), got {q.shape}"
        )
    if np.isnan(q).any() or (q < 0).any():
        raise ValueError(f"{name} must be non-negative (or +inf), got {q.tolist()}")
    return q


def _smooth_margin(
    h: np.ndarray, tau: np.ndarray, q: np.ndarray, eps: float
) -> tuple[np.ndarray, np.ndarray]:
    g = _groups(h, tau)
    q_active = q[g]
    q_tilde = q_active.copy()
    dq_dh = np.zeros(h.shape)
    if tau.size == 0:
        return q_tilde, dq_dh
    # Buffer I_r = [tau_r, tau_r + eps] sits at the bottom of the lower-risk group g = j + 1,
    # j the 0-indexed threshold below h. eps < every gap, so a point is in at most one buffer.
    j = np.maximum(g - 1, 0)
    offset = h - tau[j]
    in_buffer = (g >= 1) & (offset <= eps)
    if q_tilde.ndim == 1 and q_tilde.size > 64:
        # Batched hot path: the interpolation only where it can apply (elementwise the same
        # operations, so the same numbers); everything else keeps q_active and slope 0.
        sel = np.flatnonzero(in_buffer)
        if sel.size:
            q_t, dq_t = _buffer_margin(offset[sel], j[sel], q_active[sel], q, eps)
            q_tilde[sel] = q_t
            dq_dh[sel] = dq_t
        return q_tilde, dq_dh
    q_lo, q_hi = q[j], q[j + 1]
    finite = np.isfinite(q_lo) & np.isfinite(q_hi)
    lo = np.where(finite, q_lo, 0.0)
    hi = np.where(finite, q_hi, 0.0)
    slope = (hi - lo) / eps
    # eq:smooth_margin in convex-combination form: exact at both buffer ends, and clipped so
    # rounding never takes it outside [q_lo, q_hi].
    frac = np.clip(offset / eps, 0.0, 1.0)
    q_interp = np.clip((1.0 - frac) * lo + frac * hi, np.minimum(lo, hi), np.maximum(lo, hi))
    # Clip from below by the active group's quantile: coverage even for non-monotone q_hat.
    use_interp = in_buffer & finite & (q_interp >= q_active)
    q_tilde = np.where(use_interp, q_interp, q_tilde)
    # An infinite neighbour keeps the buffer infinite (no inf - inf, derivative 0).
    q_tilde = np.where(in_buffer & ~finite, math.inf, q_tilde)
    dq_dh = np.where(use_interp, slope, dq_dh)
    return q_tilde, dq_dh


def _buffer_margin(
    offset: np.ndarray, j: np.ndarray, q_active: np.ndarray, q: np.ndarray, eps: float
) -> tuple[np.ndarray, np.ndarray]:
    """q_tilde and dq_dh of :func:`_smooth_margin` at points that are all inside a buffer."""
    q_lo, q_hi = q[j], q[j + 1]
    finite = np.isfinite(q_lo) & np.isfinite(q_hi)
    lo = np.where(finite, q_lo, 0.0)
    hi = np.where(finite, q_hi, 0.0)
    slope = (hi - lo) / eps
    frac = np.clip(offset / eps, 0.0, 1.0)
    q_interp = np.clip((1.0 - frac) * lo + frac * hi, np.minimum(lo, hi), np.maximum(lo, hi))
    use_interp = finite & (q_interp >= q_active)
    q_tilde = np.where(use_interp, q_interp, q_active)
    q_tilde = np.where(~finite, math.inf, q_tilde)
    return q_tilde, np.where(use_interp, slope, 0.0)


def smooth_margin(
    h: ArrayLike, thresholds: ArrayLike, quantiles: ArrayLike, buffer: float
) -> tuple[np.ndarray, np.ndarray]:
    """Smooth coverage-preserving margin q_tilde(h) and its derivative (eq:smooth_margin).

    With 0-indexed groups and tau_r the threshold between group r-1 (higher risk) and group
    r, inside the buffer ``I_r = [tau_r, tau_r + eps]``::

        q_tilde = q_{r-1} + (q_r - q_{r-1}) (h - tau_r) / eps

    and ``q_tilde = q_{group(h)}`` elsewhere. Then ``q_tilde = max(q_tilde, q_{group(h)})``,
    so the margin never drops below the active group's quantile, even when the quantiles are
    not monotone (there the margin jumps up at tau_r instead of ramping). For monotone
    quantiles q_tilde is continuous and piecewise linear. A buffer next to an infinite
    quantile is infinite.

    Args:
        h: ``[...]`` risk indicator, any shape.
        thresholds: ``[R - 1]`` strictly increasing thresholds.
        quantiles: ``[R]`` group quantiles, non-negative, +inf allowed.
        buffer: eps > 0, smaller than every gap between consecutive thresholds.

    Returns:
        ``(q_tilde, dq_dh)``, both ``[...]`` like h: the margin and ``d q_tilde / d h``. The
        derivative is the interpolation slope inside a buffer where the interpolation is
        active (one-sided at the buffer ends) and 0 elsewhere, where the max clips, or next
        to an infinite quantile.

    Raises:
        ValueError: NaN in h; bad thresholds; wrong number of quantiles, negative or NaN
            quantiles; buffer not positive or not smaller than every threshold gap.
    """
    tau = _check_thresholds(thresholds)
    q = _check_quantiles(quantiles, tau.size + 1)
    eps = _check_buffer(buffer, tau)
    return _smooth_margin(_check_h(h), tau, q, eps)


# ------------------------------------------------------------------------ margin sources


@runtime_checkable
class MarginSource(Protocol):
    """What a shield needs from a calibration: the margin as a function of the risk h.

    Attributes:
        thresholds: The risk thresholds the margin was calibrated with; ``()`` for a margin
            that does not depend on h (global CP, no margin).
    """

    thresholds: tuple[float, ...]

    def margin(self, h: ArrayLike) -> tuple[np.ndarray, np.ndarray]:
        """``(q_tilde, dq_dh)``, both shaped like h ``[...]``."""
        ...


class ZeroMargin(MarginSource):
    """No conformal margin: the filter acts on the raw estimate (the paper's nominal CBF)."""

    def __init__(self) -> None:
        self.thresholds: tuple[float, ...] = ()

    def margin(self, h: ArrayLike) -> tuple[np.ndarray, np.ndarray]:
        """Zero margin and zero derivative, shaped like h ``[...]``."""
        h = _check_h(h)
        return np.zeros(h.shape), np.zeros(h.shape)

    def group(self, h: ArrayLike) -> np.ndarray:
        """All zeros (a single group), shaped like h."""
        return np.zeros(_check_h(h).shape, dtype=np.intp)

    def __repr__(self) -> str:
        return "ZeroMargin()"


def check_compatible(margin_source: MarginSource, thresholds: ArrayLike) -> None:
    """Check that a calibration was made with the risk thresholds a shield expects.

    A margin source with ``thresholds == ()`` (global CP, no margin) does not depend on h and
    is compatible with any thresholds. Otherwise the thresholds must agree to 1e-12.

    Args:
        margin_source: Any :class:`MarginSource`.
        thresholds: ``[R - 1]`` thresholds the shield expects.

    Raises:
        TypeError: margin_source does not implement MarginSource.
        ValueError: the thresholds do not match (or the expected ones are invalid).
    """
    if not isinstance(margin_source, MarginSource):
        raise TypeError(
            f"expected a MarginSource (with .thresholds and .margin(h)), got "
            f"{type(margin_source).__name__}"
        )
    expected = _check_thresholds(thresholds)
    got = np.asarray(margin_source.thresholds, dtype=float)
    if got.size == 0:
        return
    if got.shape != expected.shape or not np.allclose(got, expected, rtol=0.0, atol=1e-12):
        raise ValueError(
            f"calibration thresholds {got.tolist()} do not match the expected thresholds "
            f"{expected.tolist()}; recalibrate or configure the shield with the calibration's"
        )


def _check_source(source: Any) -> dict[str, Any] | None:
    if source is None:
        return None
    if not isinstance(source, dict):
        raise ValueError(f"source must be a dict of provenance metadata or None, got {source!r}")
    try:
        # A JSON round trip both checks serialisability and stores a private copy.
        return json.loads(json.dumps(source, allow_nan=False))
    except (TypeError, ValueError) as err:
        raise ValueError(f"source must be JSON-serialisable (finite numbers): {err}") from err


def _now_iso() -> str:
    return _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")


def _fraction_sum_bound(deltas: Iterable[float]) -> float:
    return float(1 - sum((_exact_miscoverage(d) for d in deltas), Fraction(0)))


class RiskAwareMondrianCP(MarginSource):
    """Risk-Aware Mondrian conformal calibration with per-group miscoverage (eq:quantile).

    Args:
        thresholds: ``[R - 1]`` strictly increasing thresholds tau on the risk h.
        miscoverage: ``[R]`` per-group delta_r in (0, 1), group 0 (highest risk) first, or a
            single float for all groups (plain Mondrian CP).
        buffer: Width eps of the transition buffers of eq:smooth_margin, smaller than every
            threshold gap.

    Attributes (after :meth:`fit` or :meth:`from_quantiles`):
        quantiles_: ``[R]`` group quantiles q_hat_r (+inf where no finite certificate).
        counts_: ``[R]`` number n_r of calibration trajectories visiting each group (``None``
            if built from quantiles without counts).
        min_n_for_finite_: ``[R]`` smallest n_r giving a finite quantile at delta_r.
        scores_: R arrays ``[n_r]`` of trajectory-level scores (``None`` from quantiles).
        report_: dict with ``empty_groups``, ``infinite_groups``, ``non_monotone`` (adjacent
            pairs ``[r, r + 1]`` with ``q_{r+1} > q_r``) and the warning messages.
        source_: Provenance metadata given to fit, or ``None``.
        created_: ISO-8601 UTC time the calibration was made.
    """

    kind = _KIND_RISK_AWARE

    def __init__(
        self,
        thresholds: Sequence[float] = (0.1, 0.45),
        miscoverage: float | Sequence[float] = (0.01, 0.10, 0.45),
        buffer: float = 0.12,
    ) -> None:
        tau = _check_thresholds(thresholds)
        n_groups = tau.size + 1
        if isinstance(miscoverage, numbers.Real | Decimal) and not isinstance(miscoverage, bool):
            deltas = [miscoverage] * n_groups
        else:
            try:
                deltas = list(miscoverage)  # type: ignore[arg-type]
            except TypeError as err:
                raise ValueError(
                    f"miscoverage must be a float or a sequence of {n_groups} floats, "
                    f"got {miscoverage!r}"
                ) from err
            if len(deltas) != n_groups:
                raise ValueError(
                    f"miscoverage needs one value per group: expected {n_groups} "
                    f"(len(thresholds) + 1), got {len(deltas)}"
                )
        for r, d in enumerate(deltas):
            _exact_miscoverage(d, name=f"miscoverage[{r}]")
        self._tau = tau
        self.thresholds: tuple[float, ...] = tuple(float(t) for t in tau)
        self.miscoverage: tuple[float, ...] = tuple(float(d) for d in deltas)
        self.buffer: float = _check_buffer(buffer, tau)
        self.min_n_for_finite_ = np.array(
            [min_calibration_size(d) for d in self.miscoverage], dtype=int
        )
        self.quantiles_: np.ndarray | None = None
        self.counts_: np.ndarray | None = None
        self.scores_: list[np.ndarray] | None = None
        self.report_: dict[str, Any] = {}
        self.source_: dict[str, Any] | None = None
        self.created_: str | None = None

    @property
    def n_groups(self) -> int:
        """Number of risk groups R."""
        return len(self.thresholds) + 1

    def fit(
        self,
        true_trajectories: Sequence[ArrayLike],
        estimated_trajectories: Sequence[ArrayLike],
        risk_fn: RiskFn,
        *,
        source: dict[str, Any] | None = None,
    ) -> RiskAwareMondrianCP:
        """Calibrate the group quantiles on trajectory pairs.

        Args:
            true_trajectories: N arrays ``[T_j, n]`` of true states.
            estimated_trajectories: N arrays ``[T_j, n]`` of estimates.
            risk_fn: ``x_hat [T_j, n] -> h [T_j]``, the min barrier of the estimate.
            source: Free-form JSON-serialisable provenance (scenario, seed, controller...).

        Returns:
            self, with the fitted attributes set. Emits a :class:`ConformalWarning` for every
            group with an infinite quantile and for non-monotone quantiles.
        """
        src = _check_source(source)
        if not callable(risk_fn):
            raise ValueError(f"risk_fn must be callable x_hat [T, n] -> h [T], got {risk_fn!r}")
        pairs = _check_pairs(true_trajectories, estimated_trajectories)
        scores = _group_max_scores(pairs, self._tau, risk_fn)
        quantiles = np.array(
            [
                _kth_smallest(s, conformal_rank(s.size, d))
                for s, d in zip(scores, self.miscoverage, strict=True)
            ]
        )
        counts = np.array([s.size for s in scores], dtype=int)
        self._set_fitted(quantiles, counts, scores, src, stacklevel=3)
        self.report_["n_trajectories"] = len(pairs)
        return self

    @classmethod
    def from_quantiles(
        cls,
        thresholds: Sequence[float],
        miscoverage: float | Sequence[float],
        quantiles: Sequence[float],
        buffer: float,
        counts: Sequence[int] | None = None,
        *,
        source: dict[str, Any] | None = None,
    ) -> RiskAwareMondrianCP:
        """Build a calibration from known quantiles (no scores).

        Args:
            thresholds: ``[R - 1]`` thresholds.
            miscoverage: ``[R]`` per-group delta_r or one float.
            quantiles: ``[R]`` q_hat_r >= 0, +inf allowed.
            buffer: eps of eq:smooth_margin.
            counts: Optional ``[R]`` n_r, kept for the record.
            source: Optional JSON-serialisable provenance.

        Returns:
            A fitted :class:`RiskAwareMondrianCP` (warns like :meth:`fit`).
        """
        return cls._build(thresholds, miscoverage, quantiles, buffer, counts, source, 4)

    @classmethod
    def _build(
        cls,
        thresholds: Sequence[float],
        miscoverage: float | Sequence[float],
        quantiles: Sequence[float],
        buffer: float,
        counts: Sequence[int] | None,
        source: dict[str, Any] | None,
        stacklevel: int,
    ) -> RiskAwareMondrianCP:
        cp = cls(thresholds, miscoverage, buffer)
        q = _check_quantiles(quantiles, cp.n_groups)
        n = None
        if counts is not None:
            counts = list(counts)
            if len(counts) != cp.n_groups:
                raise ValueError(
                    f"counts must have one entry per group: expected {cp.n_groups}, "
                    f"got {len(counts)}"
                )
            n = np.array([_check_count(c, f"counts[{r}]") for r, c in enumerate(counts)])
        cp._set_fitted(q.copy(), n, None, _check_source(source), stacklevel=stacklevel)
        return cp

    def _set_fitted(
        self,
        quantiles: np.ndarray,
        counts: np.ndarray | None,
        scores: list[np.ndarray] | None,
        source: dict[str, Any] | None,
        stacklevel: int,
    ) -> None:
        self.quantiles_ = quantiles
        self.counts_ = counts
        self.scores_ = scores
        self.source_ = source
        self.created_ = _now_iso()
        messages = []
        empty = [] if counts is None else [r for r in range(self.n_groups) if counts[r] == 0]
        infinite = [r for r in range(self.n_groups) if math.isinf(quantiles[r])]
        for r in infinite:
            label = _group_label(r, self.thresholds)
            if r in empty:
                why = "has no calibration data (no trajectory visited it)"
            elif counts is not None:
                why = (
                    f"has only n={counts[r]} trajectories; a finite quantile at miscoverage "
                    f"{self.miscoverage[r]} needs n >= {self.min_n_for_finite_[r]}"
                )
            else:
                why = "was given an infinite quantile"
            messages.append(f"{label} {why}: q_hat = +inf, no finite margin certifies it")
        non_monotone = [
            [r, r + 1] for r in range(self.n_groups - 1) if quantiles[r + 1] > quantiles[r]
        ]
        if non_monotone:
            pairs = ", ".join(
                f"{_group_label(b, self.thresholds)} q_hat={quantiles[b]:g} > "
                f"{_group_label(a, self.thresholds)} q_hat={quantiles[a]:g}"
                for a, b in non_monotone
            )
            messages.append(
                f"non-monotone quantiles ({pairs}): a lower-risk group has a larger quantile; "
                "the smooth margin is clipped to the active group's quantile (coverage kept) "
                "and jumps at those thresholds"
            )
        for message in messages:
            warnings.warn(message, ConformalWarning, stacklevel=stacklevel)
        self.report_ = {
            "empty_groups": empty,
            "infinite_groups": infinite,
            "non_monotone": non_monotone,
            "warnings": messages,
        }

    def _require_fitted(self) -> np.ndarray:
        if self.quantiles_ is None:
            raise RuntimeError(
                "RiskAwareMondrianCP is not calibrated: call fit() or from_quantiles() first"
            )
        return self.quantiles_

    def group(self, h: ArrayLike) -> np.ndarray:
        """Risk group of each h, ``[...]`` ints in ``0..R-1`` (see :func:`risk_group`)."""
        return _groups(_check_h(h), self._tau)

    def margin(self, h: ArrayLike) -> tuple[np.ndarray, np.ndarray]:
        """Smooth margin ``(q_tilde, dq_dh)`` at risk h ``[...]`` (see :func:`smooth_margin`)."""
        q = self._require_fitted()
        return _smooth_margin(_check_h(h), self._tau, q, self.buffer)

    def union_bound(self, visited_groups: ArrayLike) -> float:
        """Theorem 1's safety bound ``1 - sum_{r in V} delta_r`` for visited groups V.

        Args:
            visited_groups: Group indices visited by a trajectory, duplicates allowed (e.g.
                ``cp.group(h_trajectory)``).

        Returns:
            The bound, computed exactly from the decimal deltas (0.44 for the paper's
            deltas over all three groups). It may be <= 0, i.e. vacuous.
        """
        v = np.asarray(visited_groups)
        if v.size == 0:
            return 1.0
        if not np.issubdtype(v.dtype, np.integer):
            raise ValueError(f"visited_groups must be integer group indices, got {v.dtype}")
        v = np.unique(v)
        if v.min() < 0 or v.max() >= self.n_groups:
            raise ValueError(f"visited_groups must be in 0..{self.n_groups - 1}, got {v.tolist()}")
        return _fraction_sum_bound(self.miscoverage[int(r)] for r in v)

    def coverage(
        self,
        true_trajectories: Sequence[ArrayLike],
        estimated_trajectories: Sequence[ArrayLike],
        risk_fn: RiskFn,
    ) -> dict[str, np.ndarray]:
        """Empirical per-group trajectory-level coverage on test trajectories (SPEC section 7).

        Args:
            true_trajectories: N arrays ``[T_j, n]``.
            estimated_trajectories: N arrays ``[T_j, n]``.
            risk_fn: As in :meth:`fit`.

        Returns:
            ``{"visits": [R] ints, "covered": [R] ints, "rate": [R] floats}``: trajectories
            visiting each group, how many of them have ``E_r <= q_hat_r``, and the ratio
            (NaN for unvisited groups). Compare ``rate`` with ``1 - delta_r``.
        """
        q = self._require_fitted()
        scores = trajectory_scores(true_trajectories, estimated_trajectories, self._tau, risk_fn)
        visits = np.array([s.size for s in scores], dtype=int)
        covered = np.array([int((s <= q[r]).sum()) for r, s in enumerate(scores)], dtype=int)
        with np.errstate(invalid="ignore", divide="ignore"):
            rate = np.where(visits > 0, covered / np.maximum(visits, 1), np.nan)
        return {"visits": visits, "covered": covered, "rate": rate}

    def save(self, path: str | os.PathLike[str]) -> None:
        """Write the calibration atomically to a versioned JSON file (see module docs)."""
        q = self._require_fitted()
        payload = _payload(
            kind=self.kind,
            thresholds=list(self.thresholds),
            miscoverage=list(self.miscoverage),
            buffer=self.buffer,
            quantiles=q,
            counts=self.counts_,
            min_n=self.min_n_for_finite_,
            source=self.source_,
            created=self.created_,
        )
        _write_json_atomic(Path(path), payload)

    @classmethod
    def load(cls, path: str | os.PathLike[str]) -> RiskAwareMondrianCP:
        """Read a calibration written by :meth:`save`.

        Raises:
            CalibrationFileError: the file is corrupted, foreign, of another kind or
                inconsistent; the message names the path and the problem.
        """
        cp = load_calibration(path)
        if not isinstance(cp, cls):
            raise CalibrationFileError(
                f"{path}: holds a {cp.kind!r} calibration, expected {cls.kind!r} "
                "(use load_calibration to load any kind)"
            )
        return cp

    def __repr__(self) -> str:
        q = None if self.quantiles_ is None else self.quantiles_.tolist()
        return (
            f"RiskAwareMondrianCP(thresholds={self.thresholds}, miscoverage={self.miscoverage}, "
            f"buffer={self.buffer}, quantiles={q})"
        )


class GlobalCP(MarginSource):
    """Split CP with one pooled bound: a constant margin (the paper's global baselines).

    Args:
        miscoverage: delta in (0, 1).

    Attributes (after :meth:`fit` or :meth:`from_quantile`):
        quantile_: The pooled quantile q_hat (+inf if too few scores).
        count_: Number n of calibration scores (``None`` from a quantile without count).
        min_n_for_finite_: Smallest n giving a finite quantile at delta.
        scores_: ``[n]`` trajectory-level scores (``None`` from a quantile).
        calibration_group_: Group the scores were restricted to, or ``None`` (all steps).
        calibration_thresholds_: Thresholds used to define that group, or ``None``.
        report_: dict with the warning messages.
        source_, created_: As for :class:`RiskAwareMondrianCP`.
    """

    kind = _KIND_GLOBAL

    def __init__(self, miscoverage: float) -> None:
        _exact_miscoverage(miscoverage)
        self.miscoverage: float = float(miscoverage)
        self.thresholds: tuple[float, ...] = ()
        self.min_n_for_finite_: int = min_calibration_size(self.miscoverage)
        self.quantile_: float | None = None
        self.count_: int | None = None
        self.scores_: np.ndarray | None = None
        self.calibration_group_: int | None = None
        self.calibration_thresholds_: tuple[float, ...] | None = None
        self.report_: dict[str, Any] = {}
        self.source_: dict[str, Any] | None = None
        self.created_: str | None = None

    def fit(
        self,
        true_trajectories: Sequence[ArrayLike],
        estimated_trajectories: Sequence[ArrayLike],
        risk_fn: RiskFn | None = None,
        *,
        group: int | None = None,
        thresholds: Sequence[float] | None = None,
        source: dict[str, Any] | None = None,
    ) -> GlobalCP:
        """Calibrate the pooled quantile.

        With ``group=None`` each trajectory's score is its maximum error over all its steps
        (risk_fn is not needed). With ``group=r`` and ``thresholds``, the score is the
        maximum over the trajectory's steps in group r only, over the trajectories visiting
        r: the paper's "global CP calibrated on the low-risk (high-risk) region only".

        Args:
            true_trajectories: N arrays ``[T_j, n]``.
            estimated_trajectories: N arrays ``[T_j, n]``.
            risk_fn: ``x_hat [T_j, n] -> h [T_j]``; required with ``group``.
            group: Restrict the calibration to this risk group, or ``None``.
            thresholds: ``[R - 1]`` thresholds defining the groups; required with ``group``.
            source: Optional JSON-serialisable provenance.

        Returns:
            self (warns if the quantile is infinite).
        """
        src = _check_source(source)
        pairs = _check_pairs(true_trajectories, estimated_trajectories)
        if group is None:
            if thresholds is not None:
                raise ValueError(
                    "thresholds were given without group; pass group=r to calibrate on one "
                    "risk group, or neither for all steps"
                )
            scores = _group_max_scores(pairs, np.zeros(0), None)[0]
            tau_used = None
        else:
            if thresholds is None or risk_fn is None:
                raise ValueError(
                    f"group={group!r} needs both thresholds and risk_fn to find the group's steps"
                )
            if not callable(risk_fn):
                raise ValueError(f"risk_fn must be callable x_hat -> h, got {risk_fn!r}")
            tau = _check_thresholds(thresholds)
            if isinstance(group, bool) or not isinstance(group, numbers.Integral):
                raise ValueError(f"group must be an integer in 0..{tau.size}, got {group!r}")
            if not 0 <= group <= tau.size:
                raise ValueError(
                    f"group must be in 0..{tau.size} for these thresholds, got {group}"
                )
            scores = _group_max_scores(pairs, tau, risk_fn)[int(group)]
            tau_used = tuple(float(t) for t in tau)
        k = conformal_rank(scores.size, self.miscoverage)
        self._set_fitted(
            _kth_smallest(scores, k), scores.size, scores, group, tau_used, src, stacklevel=3
        )
        return self

    @classmethod
    def from_quantile(
        cls,
        miscoverage: float,
        quantile: float,
        count: int | None = None,
        *,
        group: int | None = None,
        thresholds: Sequence[float] | None = None,
        source: dict[str, Any] | None = None,
    ) -> GlobalCP:
        """Build a global calibration from a known quantile (+inf allowed)."""
        return cls._build(miscoverage, quantile, count, group, thresholds, source, stacklevel=4)

    @classmethod
    def _build(
        cls,
        miscoverage: float,
        quantile: float,
        count: int | None,
        group: int | None,
        thresholds: Sequence[float] | None,
        source: dict[str, Any] | None,
        stacklevel: int,
    ) -> GlobalCP:
        cp = cls(miscoverage)
        q = float(_check_quantiles([quantile], 1, name="quantile")[0])
        n = None if count is None else _check_count(count, "count")
        tau = None
        if thresholds is not None:
            tau = tuple(float(t) for t in _check_thresholds(thresholds))
        if group is not None:
            if isinstance(group, bool) or not isinstance(group, numbers.Integral):
                raise ValueError(f"group must be an integer or None, got {group!r}")
            if tau is None or not 0 <= group <= len(tau):
                raise ValueError(
                    f"group {group} needs thresholds that define it, got thresholds {tau}"
                )
            group = int(group)
        cp._set_fitted(q, n, None, group, tau, _check_source(source), stacklevel=stacklevel)
        return cp

    def _set_fitted(
        self,
        quantile: float,
        count: int | None,
        scores: np.ndarray | None,
        group: int | None,
        thresholds: tuple[float, ...] | None,
        source: dict[str, Any] | None,
        stacklevel: int,
    ) -> None:
        self.quantile_ = quantile
        self.count_ = count
        self.scores_ = scores
        self.calibration_group_ = group
        self.calibration_thresholds_ = thresholds
        self.source_ = source
        self.created_ = _now_iso()
        messages = []
        if math.isinf(quantile):
            where = "" if group is None else f" on {_group_label(group, thresholds or ())}"
            n_text = "an unknown number of" if count is None else f"only n={count}"
            messages.append(
                f"global CP{where} has {n_text} calibration scores; a finite quantile at "
                f"miscoverage {self.miscoverage} needs n >= {self.min_n_for_finite_}: "
                "q_hat = +inf"
            )
        for message in messages:
            warnings.warn(message, ConformalWarning, stacklevel=stacklevel)
        self.report_ = {"warnings": messages}

    def _require_fitted(self) -> float:
        if self.quantile_ is None:
            raise RuntimeError("GlobalCP is not calibrated: call fit() or from_quantile() first")
        return self.quantile_

    def group(self, h: ArrayLike) -> np.ndarray:
        """All zeros (one pooled group), shaped like h."""
        return np.zeros(_check_h(h).shape, dtype=np.intp)

    def margin(self, h: ArrayLike) -> tuple[np.ndarray, np.ndarray]:
        """Constant margin ``(q_hat, 0)``, both shaped like h ``[...]``."""
        q = self._require_fitted()
        h = _check_h(h)
        return np.full(h.shape, q), np.zeros(h.shape)

    def union_bound(self, visited_groups: ArrayLike | None = None) -> float:
        """``1 - delta``: one pooled group, whatever is visited."""
        return _fraction_sum_bound([self.miscoverage])

    def save(self, path: str | os.PathLike[str]) -> None:
        """Write the calibration atomically to a versioned JSON file (see module docs)."""
        q = self._require_fitted()
        payload = _payload(
            kind=self.kind,
            thresholds=[],
            miscoverage=[self.miscoverage],
            buffer=None,
            quantiles=np.array([q]),
            counts=None if self.count_ is None else np.array([self.count_]),
            min_n=np.array([self.min_n_for_finite_]),
            source=self.source_,
            created=self.created_,
        )
        payload["calibration_group"] = self.calibration_group_
        payload["calibration_thresholds"] = (
            None if self.calibration_thresholds_ is None else list(self.calibration_thresholds_)
        )
        _write_json_atomic(Path(path), payload)

    @classmethod
    def load(cls, path: str | os.PathLike[str]) -> GlobalCP:
        """Read a calibration written by :meth:`save` (raises :class:`CalibrationFileError`)."""
        cp = load_calibration(path)
        if not isinstance(cp, cls):
            raise CalibrationFileError(
                f"{path}: holds a {cp.kind!r} calibration, expected {cls.kind!r} "
                "(use load_calibration to load any kind)"
            )
        return cp

    def __repr__(self) -> str:
        return f"GlobalCP(miscoverage={self.miscoverage}, quantile={self.quantile_})"


# ---------------------------------------------------------------------------- save / load


def _payload(
    *,
    kind: str,
    thresholds: list[float],
    miscoverage: list[float],
    buffer: float | None,
    quantiles: np.ndarray,
    counts: np.ndarray | None,
    min_n: np.ndarray,
    source: dict[str, Any] | None,
    created: str | None,
) -> dict[str, Any]:
    return {
        "format": FORMAT_TAG,
        "version": FORMAT_VERSION,
        "kind": kind,
        "thresholds": [float(t) for t in thresholds],
        "miscoverage": [float(d) for d in miscoverage],
        "buffer": buffer,
        # JSON has no infinity; +inf is spelled "inf".
        "quantiles": ["inf" if math.isinf(q) else float(q) for q in quantiles],
        "counts": None if counts is None else [int(c) for c in counts],
        "min_n_for_finite": [int(m) for m in min_n],
        "source": source,
        "created": created or _now_iso(),
    }


def _write_json_atomic(path: Path, payload: dict[str, Any]) -> None:
    """Serialise into a temporary file next to ``path``, then ``os.replace`` it into place.

    A failure at any point (unserialisable source, full disk) leaves the previous file, if
    any, untouched and removes the temporary file.
    """
    tmp = path.with_name(f".{path.name}.{secrets.token_hex(6)}.tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as fh:
            json.dump(payload, fh, indent=2, allow_nan=False)
            fh.write("\n")
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


_REQUIRED_KEYS = (
    "format",
    "version",
    "kind",
    "thresholds",
    "miscoverage",
    "buffer",
    "quantiles",
    "counts",
    "min_n_for_finite",
    "source",
    "created",
)


def _reject_constant(name: str) -> None:
    raise ValueError(f"non-standard JSON constant {name} (infinite quantiles are spelled 'inf')")


def _number_list(raw: dict[str, Any], key: str, allow_inf: bool = False) -> list[float]:
    value = raw[key]
    if not isinstance(value, list):
        raise ValueError(f"{key!r} must be a list, got {type(value).__name__}")
    out = []
    for i, v in enumerate(value):
        if allow_inf and v == "inf":
            out.append(math.inf)
        elif isinstance(v, bool) or not isinstance(v, int | float):
            hint = " or 'inf'" if allow_inf else ""
            raise ValueError(f"{key}[{i}] must be a number{hint}, got {v!r}")
        else:
            out.append(float(v))
    return out


def _int_list(raw: dict[str, Any], key: str) -> list[int] | None:
    value = raw[key]
    if value is None and key == "counts":
        return None
    if not isinstance(value, list) or any(
        isinstance(v, bool) or not isinstance(v, int) or v < 0 for v in value
    ):
        raise ValueError(f"{key!r} must be a list of non-negative integers, got {value!r}")
    return list(value)


def _from_payload(raw: Any) -> RiskAwareMondrianCP | GlobalCP:
    if not isinstance(raw, dict):
        raise ValueError(f"top level must be a JSON object, got {type(raw).__name__}")
    if raw.get("format") != FORMAT_TAG:
        raise ValueError(
            f"not an {FORMAT_TAG} file (format tag {raw.get('format')!r}, expected {FORMAT_TAG!r})"
        )
    version = raw.get("version")
    if isinstance(version, bool) or version != FORMAT_VERSION:
        raise ValueError(
            f"unsupported version {version!r} (this reader understands version {FORMAT_VERSION})"
        )
    missing = [k for k in _REQUIRED_KEYS if k not in raw]
    if missing:
        raise ValueError(f"missing keys {missing}")
    kind = raw["kind"]
    if kind not in (_KIND_RISK_AWARE, _KIND_GLOBAL):
        raise ValueError(
            f"unknown kind {kind!r} (expected {_KIND_RISK_AWARE!r} or {_KIND_GLOBAL!r})"
        )
    thresholds = _number_list(raw, "thresholds")
    _check_thresholds(thresholds)
    miscoverage = _number_list(raw, "miscoverage")
    quantiles = _number_list(raw, "quantiles", allow_inf=True)
    counts = _int_list(raw, "counts")
    min_n = _int_list(raw, "min_n_for_finite")
    n_groups = len(thresholds) + 1
    if kind == _KIND_GLOBAL and thresholds:
        raise ValueError(f"a global calibration has no thresholds, got {thresholds}")
    for key, seq in (
        ("miscoverage", miscoverage),
        ("quantiles", quantiles),
        ("counts", counts),
        ("min_n_for_finite", min_n),
    ):
        if seq is not None and len(seq) != n_groups:
            raise ValueError(
                f"length mismatch: {key!r} has {len(seq)} entries, expected {n_groups} "
                f"(len(thresholds) + 1)"
            )
    for r, d in enumerate(miscoverage):
        _exact_miscoverage(d, name=f"miscoverage[{r}]")
    expected_min_n = [min_calibration_size(d) for d in miscoverage]
    if min_n != expected_min_n:
        raise ValueError(
            f"'min_n_for_finite' {min_n} is inconsistent with miscoverage {miscoverage} "
            f"(expected {expected_min_n})"
        )
    source = raw["source"]
    if source is not None and not isinstance(source, dict):
        raise ValueError(f"'source' must be an object or null, got {type(source).__name__}")
    if not isinstance(raw["created"], str):
        raise ValueError(f"'created' must be an ISO time string, got {raw['created']!r}")
    if kind == _KIND_RISK_AWARE:
        buffer = raw["buffer"]
        if isinstance(buffer, bool) or not isinstance(buffer, int | float):
            raise ValueError(f"'buffer' must be a number, got {buffer!r}")
        cp: RiskAwareMondrianCP | GlobalCP = RiskAwareMondrianCP._build(
            thresholds, miscoverage, quantiles, float(buffer), counts, source, stacklevel=5
        )
    else:
        group = raw.get("calibration_group")
        cal_tau = raw.get("calibration_thresholds")
        if cal_tau is not None:
            cal_tau = _number_list(raw, "calibration_thresholds")
        cp = GlobalCP._build(
            miscoverage[0],
            quantiles[0],
            None if counts is None else counts[0],
            group,
            cal_tau,
            source,
            stacklevel=5,
        )
    cp.created_ = raw["created"]
    return cp


def load_calibration(path: str | os.PathLike[str]) -> RiskAwareMondrianCP | GlobalCP:
    """Load any calibration file written by ``save``, returning the matching class.

    Args:
        path: The JSON file.

    Returns:
        A fitted :class:`RiskAwareMondrianCP` or :class:`GlobalCP`.

    Raises:
        FileNotFoundError: no such file.
        CalibrationFileError: bad JSON, wrong format tag, unknown version or kind, missing
            keys, wrong types, lengths that do not match, invalid thresholds, miscoverage,
            quantiles or buffer. The message names the path and the problem.
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except UnicodeDecodeError as err:
        raise CalibrationFileError(f"{path}: not UTF-8 text ({err})") from err
    try:
        raw = json.loads(text, parse_constant=_reject_constant)
    except ValueError as err:
        raise CalibrationFileError(f"{path}: invalid JSON ({err})") from err
    try:
        return _from_payload(raw)
    except CalibrationFileError:
        raise
    except ValueError as err:
        raise CalibrationFileError(f"{path}: {err}") from err
