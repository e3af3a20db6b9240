"""Mondrian conformal calibration: the risk groups, trajectory scores, the smooth margin, and
the calibrations over one engine (docs/conventions.md §4-5). The exact ranks are in
:mod:`~safety_filters.conformal.ranks`.

The risk h = min_l h_l(x_hat) is cut by thresholds tau_1 < ... < tau_{R-1} into R groups,
numbered from 0 (highest risk, every estimate outside the safe set included); a value exactly
at a threshold belongs to the upper (lower-risk) group. :class:`RiskAwareMondrianCP`,
:class:`PerBarrierMondrianCP` (whose score gives a margin per barrier) and :class:`GlobalCP`
(the one-group case) are thin classes over one engine. The risk indicator is always the
caller's ``risk_fn(x_hat [T, n]) -> h [T]``: nothing here knows the barriers.
"""

from __future__ import annotations

import datetime as _dt
import json
import math
import numbers
import os
import sys
import warnings
from collections.abc import Callable, Mapping, Sequence
from decimal import Decimal
from pathlib import Path
from typing import Any, ClassVar, NamedTuple, Protocol, TypeVar, runtime_checkable

import numpy as np
from numpy.typing import ArrayLike

from safety_filters.conformal.certificate import Certificate
from safety_filters.conformal.io import (
    CalibrationFileError,
    read_calibration_file,
    write_calibration_file,
)
from safety_filters.conformal.ranks import (
    check_count,
    conformal_rank,
    exact_rate,
    kth_smallest,
    min_calibration_size,
)
from safety_filters.conformal.scores import SCORE_NAMES, BarrierScore, NormScore, Score
from safety_filters.conformal.world import check_world
from safety_filters.jit import jit

__all__ = [
    "SCALE_FLOOR",
    "ConformalWarning",
    "GlobalCP",
    "MarginSource",
    "PerBarrierMondrianCP",
    "RiskAwareMondrianCP",
    "ZeroMargin",
    "check_compatible",
    "conformal_quantile",
    "load_calibration",
    "risk_group",
    "smooth_margin",
    "trajectory_scores",
]

RiskFn = Callable[[np.ndarray], ArrayLike]

# ------------------------------------------------------------------------------ warnings


class ConformalWarning(UserWarning):
    """A calibration that is valid but weak: infinite or non-monotone quantiles, empty groups."""


_PACKAGE_DIR = os.path.join(os.path.dirname(__file__), "")


def _warn(message: str) -> None:
    """A :class:`ConformalWarning` attributed to the first caller outside this package."""
    if sys.version_info >= (3, 12):
        warnings.warn(message, ConformalWarning, skip_file_prefixes=(_PACKAGE_DIR,))
        return
    level, frame = 2, sys._getframe(1)
    while frame is not None and frame.f_code.co_filename.startswith(_PACKAGE_DIR):
        level, frame = level + 1, frame.f_back
    warnings.warn(message, ConformalWarning, stacklevel=level)


# ---------------------------------------------------------------------- the quantile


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
    arr = np.asarray(scores, dtype=float)
    if arr.ndim != 1:
        raise ValueError(f"scores must be 1-D, got shape {arr.shape}")
    for bad, what in ((~np.isfinite(arr), "finite"), (arr < 0, "non-negative")):
        if bad.any():
            i = int(np.flatnonzero(bad)[0])
            why = " (they are error norms, i.e. margin radii)" if what == "non-negative" else ""
            raise ValueError(f"scores must be {what}{why}, got {arr[i]} at index {i}")
    k = conformal_rank(arr.size, miscoverage)
    if k > arr.size:
        _warn(
            f"conformal quantile is +inf: {arr.size} score(s) at miscoverage {miscoverage} need "
            f"rank k={k} > n={arr.size}; a finite quantile needs at least "
            f"{min_calibration_size(miscoverage)} scores"
        )
    return kth_smallest(arr, k)


# --------------------------------------------------------------------------- risk groups


def _check_thresholds(thresholds: ArrayLike, name: str = "thresholds") -> np.ndarray:
    arr = np.asarray(thresholds, dtype=float)
    if arr.ndim != 1:
        raise ValueError(f"{name} must be a 1-D sequence of floats, got shape {arr.shape}")
    if not np.isfinite(arr).all():
        raise ValueError(f"{name} must be finite, got {arr.tolist()}")
    if arr.size > 1 and not (np.diff(arr) > 0).all():
        raise ValueError(f"{name} must be strictly increasing, got {arr.tolist()}")
    return arr


def _check_h(h: ArrayLike) -> np.ndarray:
    arr = np.asarray(h, dtype=float)
    nan = np.isnan(arr)
    if nan.any():
        where = tuple(int(i) for i in np.argwhere(nan)[0])
        raise ValueError(f"h contains NaN (first at index {where}); the risk is undefined")
    return arr


@jit
def _group_of(h: float, tau: np.ndarray) -> int:
    """The group of one risk value: the thresholds at or below it (a value exactly at tau_r
    lands in the upper, lower-risk group), ``np.searchsorted(tau, h, "right")``."""
    if np.isnan(h):
        return tau.shape[0]  # NaN sorts after every number
    g = 0
    while g < tau.shape[0] and tau[g] <= h:
        g += 1
    return g


@jit
def _group_rows(h: np.ndarray, tau: np.ndarray, out: np.ndarray) -> None:
    for i in range(h.shape[0]):
        out[i] = _group_of(h[i], tau)


def _groups(h: np.ndarray, tau: np.ndarray) -> np.ndarray:
    flat = np.ascontiguousarray(h, dtype=float).reshape(-1)
    out = np.empty(flat.shape, dtype=np.intp)
    _group_rows(flat, np.ascontiguousarray(tau, dtype=float), out)
    return out.reshape(np.shape(h))


def risk_group(h: ArrayLike, thresholds: ArrayLike) -> np.ndarray:
    """Mondrian taxonomy kappa: the risk group of each risk value.

    Args:
        h: ``[...]`` risk indicator ``min_l h_l(x_hat)``, any shape; ``h < 0`` is group 0.
        thresholds: ``[R - 1]`` strictly increasing finite thresholds (may be empty).

    Returns:
        ``[...]`` integer groups in ``0..R-1``, same shape as h (0-d for a scalar).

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


# --------------------------------------------------------------------- trajectory scores


def _check_risk_fn(risk_fn: Any) -> None:
    if not callable(risk_fn):
        raise ValueError(f"risk_fn must be callable x_hat [T, n] -> h [T], got {risk_fn!r}")


def _check_score(score: Score | None) -> Score:
    """The score to fit with: ``None`` is the norm score."""
    if score is None:
        return NormScore()
    if not isinstance(score, Score) or getattr(score, "name", None) not in SCORE_NAMES:
        raise ValueError(
            f"score must be None, NormScore() or BarrierScore(barriers, lipschitz), got {score!r}"
        )
    return score


def _check_score_name(name: object) -> str:
    if not isinstance(name, str) or name not in SCORE_NAMES:
        raise ValueError(f"score must be one of {list(SCORE_NAMES)}, got {name!r}")
    return name


_LAYOUT = (
    "the expected layout is a list of trajectories, each a [T_j, n] array (T_j steps, n "
    "state components, e.g. [L, alpha, phi]): [x_0, x_1, ...]"
)


class _Pairs(NamedTuple):
    """Checked trajectory pairs: the N pairs, and their steps concatenated (``x``, ``x_hat``
    ``[M, n]``, ``lengths`` ``[N]`` the T_j)."""

    pairs: list[tuple[np.ndarray, np.ndarray]]
    x: np.ndarray
    x_hat: np.ndarray
    lengths: np.ndarray


def _check_pairs(
    true_trajectories: Sequence[ArrayLike], estimated_trajectories: Sequence[ArrayLike]
) -> _Pairs:
    layout = _LAYOUT
    for name, given in (("true_trajectories", true_trajectories),
                        ("estimated_trajectories", estimated_trajectories)):  # fmt: skip
        if isinstance(given, np.ndarray) and given.ndim != 3:
            raise ValueError(
                f"{name} is one array of shape {given.shape}; {layout}. For one trajectory "
                "pass [x]; split a concatenation of runs into its runs (scores are taken per "
                "trajectory); a transposed [n, T] array is x.T"
            )
    true_list = list(true_trajectories)
    est_list = list(estimated_trajectories)
    if len(true_list) != len(est_list):
        raise ValueError(
            f"got {len(true_list)} true and {len(est_list)} estimated trajectories; "
            f"they must pair up one to one: {layout}, for each (collect_calibration_data "
            "returns the two lists: trues, ests)"
        )
    pairs = []
    dim = None
    for j, (x, x_hat) in enumerate(zip(true_list, est_list, strict=True)):
        x = np.asarray(x, dtype=float)
        x_hat = np.asarray(x_hat, dtype=float)
        if x.ndim != 2 or x_hat.ndim != 2:
            raise ValueError(
                f"trajectory {j}: expected [T, n] arrays, got true shape {x.shape} and "
                f"estimated shape {x_hat.shape}; {layout}"
            )
        if x.shape != x_hat.shape:
            raise ValueError(
                f"trajectory {j}: true shape {x.shape} and estimated shape {x_hat.shape} "
                f"differ (one estimate per true state); {layout}"
            )
        if dim is None:
            dim = x.shape[1]
        elif x.shape[1] != dim:
            raise ValueError(
                f"trajectory {j}: state dimension {x.shape[1]} (shape {x.shape}) differs from "
                f"the first trajectory's {dim}; {layout} (transposed [n, T_j] arrays: x.T)"
            )
        pairs.append((x, x_hat))
    lengths = np.array([x.shape[0] for x, _ in pairs], dtype=np.intp)
    if pairs:
        x_all = np.concatenate([x for x, _ in pairs])
        x_hat_all = np.concatenate([x_hat for _, x_hat in pairs])
    else:
        x_all = x_hat_all = np.zeros((0, 0))
    # One pass over every state; only when it fails is the first bad entry looked for.
    if not (np.isfinite(x_all).all() and np.isfinite(x_hat_all).all()):
        for j, (x, x_hat) in enumerate(pairs):
            for label, arr in (("true", x), ("estimated", x_hat)):
                bad = ~np.isfinite(arr)
                if bad.any():
                    t, i = (int(v) for v in np.argwhere(bad)[0])
                    raise ValueError(
                        f"trajectory {j}: {label} state is not finite ({arr[t, i]}) at step "
                        f"{t}, component {i}"
                    )
    steps = int(lengths.max(initial=0))
    if dim is not None and dim > 3 and steps < dim:
        raise ValueError(
            f"every trajectory has fewer steps than state components (at most {steps} steps "
            f"of {dim}, trajectory 0 has shape {pairs[0][0].shape}): transposed [n, T_j] "
            f"arrays? {layout}; pass [x.T for x in trajectories]"
        )
    return _Pairs(pairs, x_all, x_hat_all, lengths)


def _risk_of(risk_fn: RiskFn, x_hat: np.ndarray, j: int) -> np.ndarray:
    try:
        h = np.asarray(risk_fn(x_hat), dtype=float)
    except (ValueError, IndexError) as err:
        raise ValueError(
            f"trajectory {j}: risk_fn failed on the estimated trajectory of shape "
            f"{x_hat.shape} ({err}); {_LAYOUT}"
        ) from err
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


def _group_maxima(
    checked: _Pairs,
    tau: np.ndarray,
    risk_fn: RiskFn | None,
    step_fn: Callable[[np.ndarray, np.ndarray], np.ndarray],
    width: int | None = None,
) -> np.ndarray:
    """``[N, R]`` (or ``[N, R, width]``) maxima of ``step_fn`` per trajectory and group.

    ``step_fn(x [T, n], x_hat [T, n])`` gives ``[T]`` (or ``[T, width]``) scores >= 0, row
    by row; -1 marks a group the trajectory never visited. Without risk_fn every step is
    group 0. The scores of all trajectories come from one call on their concatenated steps;
    risk_fn is called per trajectory.
    """
    pairs, lengths = checked.pairs, checked.lengths
    n_groups = tau.size + 1
    best = np.full((len(pairs), n_groups) + (() if width is None else (width,)), -1.0)
    if not lengths.sum():
        return best
    try:
        step_scores = step_fn(checked.x, checked.x_hat)
    except ValueError:
        # Say which trajectory: the first one that fails on its own.
        for j, (x, x_hat) in enumerate(pairs):
            try:
                step_fn(x, x_hat)
            except ValueError as err:
                raise ValueError(f"trajectory {j}: {err}") from err
        raise
    if risk_fn is None:
        groups = np.zeros(checked.x.shape[0], dtype=np.intp)
    else:
        h = [_risk_of(risk_fn, x_hat, j) for j, (_, x_hat) in enumerate(pairs) if x_hat.shape[0]]
        groups = _groups(np.concatenate(h), tau)
    rows = np.repeat(np.arange(len(pairs)), lengths)
    scores = np.ascontiguousarray(step_scores, dtype=float).reshape(rows.size, -1)
    _group_max_rows(scores, rows, groups, best.reshape(len(pairs), n_groups, -1))
    return best


@jit
def _group_max_rows(scores, rows, groups, best) -> None:
    """``best[rows[i], groups[i]] = max(best[...], scores[i])`` for every step i (NaN
    propagates, as ``np.maximum`` does)."""
    for i in range(scores.shape[0]):
        for l in range(scores.shape[1]):
            v, b = scores[i, l], best[rows[i], groups[i], l]
            if v > b or (v != v and b == b):
                best[rows[i], groups[i], l] = v


def _visited(best: np.ndarray) -> list[np.ndarray]:
    """R arrays ``[n_r]`` of ``[N, R]`` group maxima: the visiting trajectories' scores."""
    return [best[best[:, r] >= 0, r] for r in range(best.shape[1])]


def trajectory_scores(
    true_trajectories: Sequence[ArrayLike],
    estimated_trajectories: Sequence[ArrayLike],
    thresholds: ArrayLike,
    risk_fn: RiskFn,
    *,
    score: Score | None = None,
) -> list[np.ndarray]:
    """Trajectory-level nonconformity scores per risk group (eq:non-conformity-score).

    For trajectory j and every group r it visits, ``E_r^j = max s(x^j(t), x_hat^j(t))``
    over its steps t whose estimate lies in group r (by ``h(x_hat^j(t))``), s the per-step
    score. A trajectory contributes to every group it visits; a zero-length one to none.

    Args:
        true_trajectories: N arrays ``[T_j, n]`` of true states.
        estimated_trajectories: N arrays ``[T_j, n]`` of estimates, paired with the above.
        thresholds: ``[R - 1]`` strictly increasing thresholds on h.
        risk_fn: Maps one estimated trajectory ``[T_j, n]`` to its risk ``[T_j]``.
        score: The per-step score: ``None`` (:class:`NormScore`) or a :class:`BarrierScore`.

    Returns:
        R arrays; array r holds ``[n_r]`` scores, in trajectory order, of the trajectories
        that visit group r.

    Raises:
        ValueError: unpaired or mis-shaped trajectories, non-finite states, a risk_fn or
            barriers output of the wrong shape or not finite (the message names the
            trajectory index), or a score that is not one of the named scores.
    """
    _check_risk_fn(risk_fn)
    score = _check_score(score)
    tau = _check_thresholds(thresholds)
    pairs = _check_pairs(true_trajectories, estimated_trajectories)
    return _visited(_group_maxima(pairs, tau, risk_fn, score))


# ------------------------------------------------------------------------- smooth margin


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
    h: np.ndarray, tau: np.ndarray, q: np.ndarray, eps: float | None
) -> tuple[np.ndarray, np.ndarray]:
    """:func:`smooth_margin` on checked inputs (the runtime path of the calibrations)."""
    flat = np.ascontiguousarray(h, dtype=float).reshape(-1)
    q_tilde = np.empty(flat.shape)
    dq_dh = np.empty(flat.shape)
    _margin_rows(flat, tau, np.ascontiguousarray(q, dtype=float), eps or 0.0, q_tilde, dq_dh)
    return q_tilde.reshape(np.shape(h)), dq_dh.reshape(np.shape(h))


@jit
def _margin_rows(h, tau, q, eps, q_tilde, dq_dh) -> None:
    for i in range(h.shape[0]):
        g = _group_of(h[i], tau)
        q_active = q[g]
        q_tilde[i], dq_dh[i] = q_active, 0.0
        # Buffer I_r = [tau_r, tau_r + eps] sits at the bottom of the lower-risk group g =
        # j + 1, j the threshold below h. eps < every gap, so a point is in at most one.
        if g == 0 or not h[i] - tau[g - 1] <= eps:
            continue
        q_lo, q_hi = q[g - 1], q[g]
        if not (np.isfinite(q_lo) and np.isfinite(q_hi)):
            q_tilde[i] = np.inf  # an infinite neighbour keeps the buffer infinite
            continue
        # eq:smooth_margin in convex-combination form: exact at both buffer ends, and
        # clipped so rounding never takes it outside [q_lo, q_hi].
        frac = min(max((h[i] - tau[g - 1]) / eps, 0.0), 1.0)
        q_interp = (1.0 - frac) * q_lo + frac * q_hi
        q_interp = min(max(q_interp, min(q_lo, q_hi)), max(q_lo, q_hi))
        # Clip from below by the active group's quantile: coverage even for non-monotone q.
        if q_interp >= q_active:
            q_tilde[i], dq_dh[i] = q_interp, (q_hi - q_lo) / eps


def smooth_margin(
    h: ArrayLike, thresholds: ArrayLike, quantiles: ArrayLike, buffer: float
) -> tuple[np.ndarray, np.ndarray]:
    """Smooth coverage-preserving margin q_tilde(h) and its derivative (eq:smooth_margin).

    With tau_r the threshold between group r-1 (higher risk) and group r, inside the buffer
    ``I_r = [tau_r, tau_r + eps]``::

        q_tilde = q_{r-1} + (q_r - q_{r-1}) (h - tau_r) / eps

    and ``q_tilde = q_{group(h)}`` elsewhere. Then ``q_tilde = max(q_tilde, q_{group(h)})``,
    so the margin never drops below the active group's quantile, even when the quantiles are
    not monotone (there the margin jumps up at tau_r instead of ramping). A buffer next to an
    infinite quantile is infinite.

    Args:
        h: ``[...]`` risk indicator, any shape.
        thresholds: ``[R - 1]`` strictly increasing thresholds.
        quantiles: ``[R]`` group quantiles, non-negative, +inf allowed.
        buffer: eps > 0, smaller than every gap between consecutive thresholds.

    Returns:
        ``(q_tilde, dq_dh)``, both ``[...]`` like h. The derivative is the interpolation
        slope inside a buffer where the interpolation is active (one-sided at the buffer
        ends) and 0 elsewhere, where the max clips, or next to an infinite quantile.

    Raises:
        ValueError: NaN in h; bad thresholds; wrong number of quantiles, negative or NaN
            quantiles; buffer not positive or not smaller than every threshold gap.
    """
    tau = _check_thresholds(thresholds)
    q = _check_quantiles(quantiles, tau.size + 1)
    eps = _check_buffer(buffer, tau)
    return _smooth_margin(_check_h(h), tau, q, eps)


# -------------------------------------------------------------------- margin sources


@runtime_checkable
class MarginSource(Protocol):
    """What a shield needs from a calibration: the margin as a function of the risk h.

    ``margin(h)`` gives ``(q_tilde, dq_dh)`` in one of two shapes:

    * one margin for every barrier: both shaped like h, ``[...]`` (barrier l is tightened to
      ``h_l - L_l q_tilde``);
    * one margin per barrier: both ``[..., n_b]``, the last axis in the order of the
      barriers (:class:`PerBarrierMondrianCP`; barrier l is tightened to
      ``h_l - L_l q_tilde[..., l]``).

    Either way ``q_tilde >= 0`` (+inf where nothing is certified, with ``dq_dh = 0``) and
    ``dq_dh`` is the derivative in h of the same entry.

    Attributes:
        thresholds: The risk thresholds the margin was calibrated with; ``()`` for a margin
            that does not depend on h (global CP, no margin).
    """

    thresholds: tuple[float, ...]

    def margin(self, h: ArrayLike) -> tuple[np.ndarray, np.ndarray]:
        """``(q_tilde, dq_dh)``, both ``[...]`` like h, or both ``[..., n_b]`` per barrier."""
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

    A margin source with ``thresholds == ()`` does not depend on h and is compatible with
    any thresholds; otherwise the thresholds must agree to 1e-12.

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


# -------------------------------------------------------------------------------- engine

_C = TypeVar("_C", bound="_MondrianCP")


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


def _check_deltas(miscoverage: Any, n_groups: int) -> tuple[float, ...]:
    """One miscoverage per group (a single number applies to every group), each in (0, 1)."""
    if isinstance(miscoverage, numbers.Real | Decimal) and not isinstance(miscoverage, bool):
        deltas = [miscoverage] * n_groups
    else:
        try:
            deltas = list(miscoverage)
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
        exact_rate(d, name="miscoverage" if n_groups == 1 else f"miscoverage[{r}]")
    return tuple(float(d) for d in deltas)


def _check_group(group: Any, tau: tuple[float, ...] | None) -> int | None:
    """The one risk group a global calibration is restricted to (None: every step)."""
    if group is None:
        return None
    if isinstance(group, bool) or not isinstance(group, numbers.Integral):
        raise ValueError(f"group must be an integer or None, got {group!r}")
    if tau is None:
        raise ValueError(f"group {group} needs thresholds that define it, got thresholds None")
    if not 0 <= group <= len(tau):
        raise ValueError(f"group must be in 0..{len(tau)} for these thresholds, got {group}")
    return int(group)


def _margin_text(margins: Any) -> str:
    """Margins (nested lists of numbers) to 4 significant digits, for a message."""
    if isinstance(margins, list | tuple):
        return "[" + ", ".join(_margin_text(m) for m in margins) + "]"
    return f"{margins:.4g}"


def _rates(visits: np.ndarray, covered: np.ndarray) -> np.ndarray:
    """``covered / visits`` per group, NaN where unvisited."""
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(visits > 0, covered / np.maximum(visits, 1), np.nan)


class _MondrianCP(MarginSource):
    """The engine: R risk groups, a miscoverage per group and a table of margins.

    ``quantiles_`` holds the ``[R]`` conformal quantiles (eq:quantile) of the calibration
    scores, ``counts_`` their numbers; the table (``[R]``, or ``[R, n_b]`` for a margin per
    barrier) is what :meth:`margin` interpolates (eq:smooth_margin, column by column). The
    public classes fit and build it; the engine records, reports, warns, saves and loads.
    """

    kind: ClassVar[str]
    _builder: ClassVar[str] = "from_quantiles"
    #: The kind's own file keys and the attributes that hold them.
    _file_keys: ClassVar[tuple[tuple[str, str], ...]] = ()

    def __init__(
        self, thresholds: Sequence[float], miscoverage: float | Sequence[float], buffer: float
    ) -> None:
        tau = _check_thresholds(thresholds)
        self._setup(tau, _check_deltas(miscoverage, tau.size + 1), _check_buffer(buffer, tau))

    def _setup(self, tau: np.ndarray, deltas: tuple[float, ...], buffer: float | None) -> None:
        self._tau = tau
        self._deltas = deltas
        self._min_n = np.array([min_calibration_size(d) for d in deltas], dtype=int)
        self._table: np.ndarray | None = None
        self.thresholds: tuple[float, ...] = tuple(float(t) for t in tau)
        self.miscoverage: Any = deltas
        self.buffer = buffer
        self.min_n_for_finite_: Any = self._min_n
        self.quantiles_: np.ndarray | None = None
        self.counts_: np.ndarray | None = None
        self.score_: str | None = None
        self.scores_: Any = None
        self.report_: dict[str, Any] = {}
        self.source_: dict[str, Any] | None = None
        self.created_: str | None = None
        self.certificate_: Certificate | None = None
        self.world_: dict[str, Any] | None = None

    @property
    def n_groups(self) -> int:
        """Number of risk groups R."""
        return self._tau.size + 1

    @property
    def margins_(self) -> np.ndarray:
        """The margins the calibration applies, one row per risk group: ``[R]``, or
        ``[R, n_b]`` for a margin per barrier (a copy; +inf where no certificate exists).

        Raises:
            RuntimeError: not calibrated yet.
        """
        return np.array(self._require_fitted(), dtype=float)

    def set_certificate(self, certificate: Certificate | None) -> _MondrianCP:
        """Carry ``certificate``, a closed-loop certificate of exactly this calibration (or
        drop it with None); it is saved and loaded with the calibration.

        Returns:
            self.

        Raises:
            ValueError: not a :class:`~safety_filters.Certificate`, or one of another
                calibration (kind, score, thresholds or margins differ).
        """
        if certificate is not None:
            if not isinstance(certificate, Certificate):
                raise ValueError(
                    f"certificate must be a Certificate or None, got {type(certificate).__name__}"
                )
            if not certificate.matches(self):
                raise ValueError(
                    f"the certificate is of another calibration: it certifies a "
                    f"{certificate.kind!r} calibration with the {certificate.score!r} score, "
                    f"thresholds {list(certificate.thresholds)} and margins "
                    f"{_margin_text(certificate.margins)}; this one is a {self.kind!r} with "
                    f"the {self.score_!r} score, thresholds {list(self.thresholds)} and margins "
                    f"{_margin_text(self.margins_.tolist())}"
                )
        self.certificate_ = certificate
        return self

    def _require_fitted(self) -> np.ndarray:
        if self._table is None:
            raise RuntimeError(
                f"{type(self).__name__} is not calibrated: call fit() or {self._builder}() first"
            )
        return self._table

    def _check_counts(self, counts: Sequence[int] | None, name: str) -> np.ndarray | None:
        if counts is None:
            return None
        counts = list(counts)
        if len(counts) != self.n_groups:
            raise ValueError(
                f"{name} must have one entry per group: expected {self.n_groups}, got {len(counts)}"
            )
        return np.array([check_count(c, f"{name}[{r}]") for r, c in enumerate(counts)])

    def _group_quantiles(self, scores: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
        """``[R]`` exact-rank conformal quantiles (eq:quantile) and counts of R score arrays."""
        quantiles = np.array(
            [
                kth_smallest(s, conformal_rank(s.size, d))
                for s, d in zip(scores, self._deltas, strict=True)
            ]
        )
        return quantiles, np.array([s.size for s in scores], dtype=int)

    def _label(self, r: int) -> str:
        return _group_label(r, self.thresholds)

    def _record(
        self,
        quantiles: np.ndarray,
        counts: np.ndarray | None,
        score: str,
        scores: Any,
        source: dict[str, Any] | None,
        *,
        world: dict[str, Any] | None = None,
        table: np.ndarray | None = None,
        data: str = "trajectories",
        notes: Sequence[str] = (),
        **findings: Any,
    ) -> None:
        """Keep the fitted values, stamp the time, warn about the weak points and report.

        The messages: every group with an infinite quantile (``data`` names what the counts
        count), then ``notes``, then non-monotone margins; ``findings`` join the report.
        """
        self.quantiles_ = quantiles
        self._table = quantiles if table is None else table
        self.counts_ = counts
        self.score_ = score
        self.scores_ = scores
        self.source_ = source
        self.world_ = world
        self.created_ = _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")
        self.certificate_ = None  # a certificate belongs to the margins it was made for
        empty = [] if counts is None else [r for r in range(self.n_groups) if counts[r] == 0]
        infinite = [r for r in range(self.n_groups) if math.isinf(quantiles[r])]
        messages = []
        for r in infinite:
            if r in empty:
                why = "has no calibration data (no trajectory visited it)"
            elif counts is not None:
                why = (
                    f"has only n={counts[r]} {data}; a finite quantile at miscoverage "
                    f"{self._deltas[r]} needs n >= {self._min_n[r]}"
                )
            else:
                why = "was given an infinite quantile"
            messages.append(f"{self._label(r)} {why}: q_hat = +inf, no finite margin certifies it")
        messages += notes
        non_monotone = []
        columns = self._table[:, None] if self._table.ndim == 1 else self._table
        for l, q in enumerate(columns.T):
            pairs = [[r, r + 1] for r in range(self.n_groups - 1) if q[r + 1] > q[r]]
            if not pairs:
                continue
            text = ", ".join(
                f"{self._label(b)} q_hat={q[b]:g} > {self._label(a)} q_hat={q[a]:g}"
                for a, b in pairs
            )
            what = "" if self._table.ndim == 1 else f" of barrier {l}"
            messages.append(
                f"non-monotone quantiles{what} ({text}): a lower-risk group has a larger "
                "quantile; the smooth margin is clipped to the active group's quantile "
                "(coverage kept) and jumps at those thresholds"
            )
            non_monotone += pairs if self._table.ndim == 1 else [[l, *p] for p in pairs]
        for message in messages:
            _warn(message)
        self.report_ = {
            "empty_groups": empty,
            "infinite_groups": infinite,
            "non_monotone": non_monotone,
            **findings,
            "warnings": messages,
        }

    def group(self, h: ArrayLike) -> np.ndarray:
        """Risk group of each h, ``[...]`` ints in ``0..R-1`` (see :func:`risk_group`)."""
        return _groups(_check_h(h), self._tau)

    def margin(self, h: ArrayLike) -> tuple[np.ndarray, np.ndarray]:
        """Smooth margin ``(q_tilde, dq_dh)`` at risk h ``[...]`` (see :func:`smooth_margin`).

        Both are ``[...]`` like h, or ``[..., n_b]`` for a margin per barrier (each barrier's
        column of the table, never below the active group's entry).
        """
        q = self._require_fitted()
        h = _check_h(h)
        if q.ndim == 1:
            return _smooth_margin(h, self._tau, q, self.buffer)
        parts = [_smooth_margin(h, self._tau, q[:, l], self.buffer) for l in range(q.shape[1])]
        return np.stack([p[0] for p in parts], axis=-1), np.stack([p[1] for p in parts], axis=-1)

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
        return float(1 - sum(exact_rate(self._deltas[int(r)]) for r in v))

    def _coverage(
        self,
        true_trajectories: Sequence[ArrayLike],
        estimated_trajectories: Sequence[ArrayLike],
        risk_fn: RiskFn,
        step_fn: Callable[[np.ndarray, np.ndarray], np.ndarray],
    ) -> dict[str, np.ndarray]:
        """Per group: visiting trajectories, those whose maximum is within the table's entry
        (every barrier's, for a margin per barrier), and the rate."""
        table = self._table
        _check_risk_fn(risk_fn)
        pairs = _check_pairs(true_trajectories, estimated_trajectories)
        width = None if table.ndim == 1 else table.shape[1]
        maxima = _group_maxima(pairs, self._tau, risk_fn, step_fn, width)
        visited = (maxima if width is None else maxima[..., 0]) >= 0  # [N, R]
        within = (maxima <= table) & (visited if width is None else visited[..., None])
        visits = visited.sum(axis=0)
        covered = (within if width is None else within.all(axis=-1)).sum(axis=0)
        out = {"visits": visits, "covered": covered, "rate": _rates(visits, covered)}
        if width is not None:
            out["covered_by_barrier"] = within.sum(axis=0)
        return out

    def save(self, path: str | os.PathLike[str]) -> None:
        """Write the calibration atomically to a versioned JSON file (:mod:`.io`)."""
        self._require_fitted()
        fields = {
            "kind": self.kind,
            "score": self.score_,
            "thresholds": list(self.thresholds),
            "miscoverage": list(self._deltas),
            "buffer": self.buffer,
            "quantiles": [float(q) for q in self.quantiles_],
            "counts": None if self.counts_ is None else [int(c) for c in self.counts_],
            "min_n_for_finite": [int(m) for m in self._min_n],
            "source": self.source_,
            "created": self.created_,
            "certificate": None if self.certificate_ is None else self.certificate_.to_dict(),
            "world": self.world_,
        }
        for key, attr in self._file_keys:
            value = getattr(self, attr)
            fields[key] = value.tolist() if isinstance(value, np.ndarray) else value
        write_calibration_file(path, fields)

    @classmethod
    def load(cls: type[_C], path: str | os.PathLike[str]) -> _C:
        """Read a calibration of this class written by :meth:`save`.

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


# --------------------------------------------------------------------------- the classes


class RiskAwareMondrianCP(_MondrianCP):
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
        score_: The score the quantiles bound, ``"norm"`` or ``"barrier"``; either way the
            shield's tightening ``h_l(x_hat) - L_l q_tilde`` is covered.
        scores_: R arrays ``[n_r]`` of trajectory-level scores (``None`` from quantiles).
        report_: dict with ``empty_groups``, ``infinite_groups``, ``non_monotone`` (adjacent
            pairs ``[r, r + 1]`` with ``q_{r+1} > q_r``) and the warning messages.
        source_: Provenance metadata given to fit, or ``None``.
        created_: ISO-8601 UTC time the calibration was made.
        certificate_: The closed-loop :class:`~safety_filters.Certificate` it carries
            (:meth:`set_certificate`), or None.
        world_: The fingerprint of the world it was fitted in (``world=`` of :meth:`fit`),
            JSON data, or None.
    """

    kind = "risk_aware_mondrian"

    def fit(
        self,
        true_trajectories: Sequence[ArrayLike],
        estimated_trajectories: Sequence[ArrayLike],
        risk_fn: RiskFn,
        *,
        score: Score | None = None,
        source: dict[str, Any] | None = None,
        world: Mapping[str, Any] | None = None,
    ) -> RiskAwareMondrianCP:
        """Calibrate the group quantiles on trajectory pairs.

        Args:
            true_trajectories: N arrays ``[T_j, n]`` of true states.
            estimated_trajectories: N arrays ``[T_j, n]`` of estimates.
            risk_fn: ``x_hat [T_j, n] -> h [T_j]``, the min barrier of the estimate.
            score: The per-step score: ``None`` for :class:`NormScore` (the paper's) or a
                :class:`BarrierScore` (never larger quantiles, see there).
            source: Free-form JSON-serialisable provenance (scenario, seed, controller...).
            world: The fingerprint of the world the trajectories come from
                (``env.unwrapped.world_fingerprint`` of the env they were collected on),
                kept in ``world_``; a safety-filter wrapper then refuses an env of another
                world. None: no world, unchecked.

        Returns:
            self, with the fitted attributes set. Emits a :class:`ConformalWarning` for every
            group with an infinite quantile and for non-monotone quantiles.
        """
        src, fingerprint = _check_source(source), check_world(world)
        _check_risk_fn(risk_fn)
        score = _check_score(score)
        pairs = _check_pairs(true_trajectories, estimated_trajectories)
        scores = _visited(_group_maxima(pairs, self._tau, risk_fn, score))
        self._record(*self._group_quantiles(scores), score.name, scores, src, world=fingerprint)
        self.report_["n_trajectories"] = pairs.lengths.size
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
        score: str = "norm",
        source: dict[str, Any] | None = None,
        world: Mapping[str, Any] | None = None,
    ) -> RiskAwareMondrianCP:
        """Build a calibration from known quantiles (no scores); warns like :meth:`fit`.

        Args:
            thresholds: ``[R - 1]`` thresholds.
            miscoverage: ``[R]`` per-group delta_r or one float.
            quantiles: ``[R]`` q_hat_r >= 0, +inf allowed.
            buffer: eps of eq:smooth_margin.
            counts: Optional ``[R]`` n_r, kept for the record.
            score: Name of the score the quantiles bound, ``"norm"`` or ``"barrier"``.
            source: Optional JSON-serialisable provenance.
            world: Optional world fingerprint, as for :meth:`fit`.
        """
        cp = cls(thresholds, miscoverage, buffer)
        q = _check_quantiles(quantiles, cp.n_groups)
        n = cp._check_counts(counts, "counts")
        cp._record(
            q.copy(), n, _check_score_name(score), None, _check_source(source),
            world=check_world(world),
        )  # fmt: skip
        return cp

    def coverage(
        self,
        true_trajectories: Sequence[ArrayLike],
        estimated_trajectories: Sequence[ArrayLike],
        risk_fn: RiskFn,
        *,
        score: Score | None = None,
    ) -> dict[str, np.ndarray]:
        """Empirical per-group trajectory-level coverage on test trajectories.

        What to report beside the union bound: docs/conventions.md §7.

        Args:
            true_trajectories: N arrays ``[T_j, n]``.
            estimated_trajectories: N arrays ``[T_j, n]``.
            risk_fn: As in :meth:`fit`.
            score: The score of the fit (``None`` for the norm score); its name must be
                ``score_``.

        Returns:
            ``{"visits": [R] ints, "covered": [R] ints, "rate": [R] floats}``: trajectories
            visiting each group, how many of them have ``E_r <= q_hat_r``, and the ratio
            (NaN for unvisited groups). Compare ``rate`` with ``1 - delta_r``.
        """
        self._require_fitted()
        score = _check_score(score)
        if score.name != self.score_:
            raise ValueError(
                f"this calibration certifies the {self.score_!r} score; coverage needs that "
                f"score, got {score.name!r}"
            )
        return self._coverage(true_trajectories, estimated_trajectories, risk_fn, score)

    def __repr__(self) -> str:
        q = None if self.quantiles_ is None else self.quantiles_.tolist()
        return (
            f"RiskAwareMondrianCP(thresholds={self.thresholds}, miscoverage={self.miscoverage}, "
            f"buffer={self.buffer}, quantiles={q}, score={self.score_!r})"
        )


SCALE_FLOOR = 1e-12
"""Smallest scale: a barrier the scale half saw no error on keeps a finite normalised score."""


def _check_barrier_score(score: Any, n_barriers: int | None = None) -> BarrierScore:
    if not isinstance(score, BarrierScore):
        raise ValueError(
            f"score must be a BarrierScore(barriers, lipschitz): the per-barrier margins are "
            f"in barrier coordinates, got {score!r}"
        )
    if n_barriers is not None and score.n_barriers != n_barriers:
        raise ValueError(
            f"score has {score.n_barriers} barriers, the calibration {n_barriers}: use the "
            "score it was fitted with"
        )
    return score


class PerBarrierMondrianCP(_MondrianCP):
    """Risk-Aware Mondrian CP with one margin per group and barrier (docs/conventions.md §4).

    The score is the per-barrier error ``M_j[r, l] = max |h_l(x) - h_l(x_hat)| / L_l`` over
    trajectory j's steps in group r (:meth:`BarrierScore.per_barrier`), normalised by scales
    fitted on a held-out half:

    1. the even-indexed trajectories fit the scales: ``s[r, l]`` is the ``k``-th smallest of
       their ``M_j[r, l]``, ``k = ceil(n'_r (1 - delta_r))`` (exact), over the ``n'_r`` of
       them visiting r; a group none visits takes the same quantile pooled over all groups
       (all ones without any even trajectory); every scale is floored at :data:`SCALE_FLOOR`;
    2. the odd-indexed trajectories give ``E_j[r] = max_l M_j[r, l] / s[r, l]`` and the
       exact-rank conformal quantile ``q_hat[r]`` at ``delta_r``;
    3. the margins are ``q[r, l] = s[r, l] q_hat[r]``, interpolated per barrier by
       eq:smooth_margin.

    The scales depend on the even half only, so the odd half and a new trajectory stay
    exchangeable: ``P(E[r] <= q_hat[r]) >= 1 - delta_r``, which is
    ``|h_l(x) - h_l(x_hat)| <= L_l q[r, l]`` for every barrier at every step in group r, the
    tightening the shield applies. The split must not depend on the errors: pass the
    trajectories in an order chosen without looking at them (the order of collection).

    Args:
        thresholds, miscoverage, buffer: As for :class:`RiskAwareMondrianCP`.

    Attributes (after :meth:`fit` or :meth:`from_quantiles`):
        barrier_quantiles_: ``[R, n_b]`` margins ``q[r, l]`` in units of the score (the
            shield tightens barrier l by ``L_l q``); +inf where no certificate.
        quantiles_: ``[R]`` conformal quantiles q_hat_r of the normalised score.
        scales_: ``[R, n_b]`` positive scales s fitted on the even-indexed trajectories.
        counts_: ``[R]`` odd-indexed (calibration-half) trajectories visiting each group.
        scale_counts_: ``[R]`` even-indexed (scale-half) trajectories visiting each group
            (``None`` when built without them); 0 means pooled scales.
        n_barriers: n_b.
        min_n_for_finite_: ``[R]`` smallest ``counts_[r]`` giving a finite quantile.
        score_: Always ``"barrier"``.
        scores_: R arrays ``[n_r]`` of the calibration half's normalised scores.
        report_: dict with ``empty_groups`` (no calibration-half data), ``infinite_groups``,
            ``non_monotone`` (``[l, r, r + 1]`` with ``q[r + 1, l] > q[r, l]``),
            ``scale_fallback_groups``, ``floored_scales`` (``[r, l]``) and the warnings.
        source_, created_, certificate_, world_: As for :class:`RiskAwareMondrianCP`.
    """

    kind = "per_barrier_mondrian"
    _file_keys = (("scales", "scales_"), ("scale_counts", "scale_counts_"))
    scales_: np.ndarray | None = None
    scale_counts_: np.ndarray | None = None

    @property
    def barrier_quantiles_(self) -> np.ndarray | None:
        """``[R, n_b]`` margins (``None`` until fitted)."""
        return self._table

    @property
    def n_barriers(self) -> int | None:
        """Number of barriers n_b (``None`` until fitted)."""
        return None if self.scales_ is None else int(self.scales_.shape[1])

    def fit(
        self,
        true_trajectories: Sequence[ArrayLike],
        estimated_trajectories: Sequence[ArrayLike],
        risk_fn: RiskFn,
        *,
        score: BarrierScore,
        source: dict[str, Any] | None = None,
        world: Mapping[str, Any] | None = None,
    ) -> PerBarrierMondrianCP:
        """Fit the scales on the even-indexed and the quantiles on the odd-indexed half.

        Args:
            true_trajectories: N arrays ``[T_j, n]`` of true states, in an order that does
                not depend on their errors.
            estimated_trajectories: N arrays ``[T_j, n]`` of estimates.
            risk_fn: ``x_hat [T_j, n] -> h [T_j]``, the min barrier of the estimate.
            score: The :class:`BarrierScore` (barriers and Lipschitz constants).
            source: Free-form JSON-serialisable provenance.
            world: The world fingerprint, as for :meth:`RiskAwareMondrianCP.fit`.

        Returns:
            self. Warns (:class:`ConformalWarning`) for infinite groups, pooled scales and
            non-monotone margins.
        """
        src, fingerprint = _check_source(source), check_world(world)
        _check_risk_fn(risk_fn)
        score = _check_barrier_score(score)
        pairs = _check_pairs(true_trajectories, estimated_trajectories)
        maxima = _group_maxima(pairs, self._tau, risk_fn, score.per_barrier, score.n_barriers)
        visited = maxima[:, :, 0] >= 0  # [N, R]; every barrier's maximum is >= 0 when visited
        even = np.arange(pairs.lengths.size) % 2 == 0
        scales, scale_counts = self._scales(maxima[even], visited[even])
        normalised = (maxima[~even] / scales).max(axis=-1)  # [N_odd, R]
        odd_visits = visited[~even]
        scores = [normalised[odd_visits[:, r], r] for r in range(self.n_groups)]
        self._set(*self._group_quantiles(scores), scales, scale_counts, scores, src, fingerprint)
        self.report_["n_trajectories"] = pairs.lengths.size
        self.report_["n_scale_trajectories"] = int(even.sum())
        self.report_["n_calibration_trajectories"] = int((~even).sum())
        return self

    def _scales(self, maxima: np.ndarray, visited: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``[R, n_b]`` scales and ``[R]`` visit counts of the scale half (step 1)."""
        pooled = maxima[visited]  # [visits over all groups, n_b]
        scales = np.ones((self.n_groups, maxima.shape[-1]))
        counts = visited.sum(axis=0)
        for r, delta in enumerate(self._deltas):
            data = maxima[visited[:, r], r] if counts[r] else pooled
            if data.shape[0]:
                k = math.ceil(data.shape[0] * (1 - exact_rate(delta)))
                scales[r] = np.partition(data, k - 1, axis=0)[k - 1]
        return np.maximum(scales, SCALE_FLOOR), counts.astype(int)

    @classmethod
    def from_quantiles(
        cls,
        thresholds: Sequence[float],
        miscoverage: float | Sequence[float],
        quantiles: Sequence[float],
        scales: ArrayLike,
        buffer: float,
        counts: Sequence[int] | None = None,
        scale_counts: Sequence[int] | None = None,
        *,
        source: dict[str, Any] | None = None,
        world: Mapping[str, Any] | None = None,
    ) -> PerBarrierMondrianCP:
        """Build a calibration from known normalised quantiles and scales; warns like :meth:`fit`.

        Args:
            quantiles: ``[R]`` q_hat_r >= 0 of the normalised score, +inf allowed.
            scales: ``[R, n_b]`` positive finite scales; the margins are
                ``scales * quantiles[:, None]`` (scales of ones give the margins directly).
            counts: Optional ``[R]`` calibration-half counts n_r.
            scale_counts: Optional ``[R]`` scale-half counts.
            thresholds, miscoverage, buffer, source, world: As for
                :meth:`RiskAwareMondrianCP.from_quantiles`.
        """
        cp = cls(thresholds, miscoverage, buffer)
        q = _check_quantiles(quantiles, cp.n_groups)
        s = np.array(scales, dtype=float)
        if s.ndim != 2 or s.shape[0] != cp.n_groups or s.shape[1] == 0:
            raise ValueError(
                f"scales must have shape ({cp.n_groups}, n_b) (one row per group, n_b >= 1), "
                f"got {s.shape}"
            )
        if not (np.isfinite(s).all() and (s > 0).all()):
            raise ValueError(f"scales must be positive and finite, got {s.tolist()}")
        n = cp._check_counts(counts, "counts")
        n_scale = cp._check_counts(scale_counts, "scale_counts")
        cp._set(q.copy(), n, s, n_scale, None, _check_source(source), check_world(world))
        return cp

    def _set(self, quantiles, counts, scales, scale_counts, scores, source, world) -> None:
        """Record a fit: the margins are ``scales * quantiles`` (+inf where q_hat is)."""
        self.scales_ = scales
        self.scale_counts_ = scale_counts
        fallback = [] if scale_counts is None else np.flatnonzero(scale_counts == 0).tolist()
        notes = [
            f"{self._label(r)} has no trajectory in the scale (even-indexed) half: its scales "
            "are pooled over all groups (coverage kept, the split of its margin over the "
            "barriers may be poor)"
            for r in fallback
            if not math.isinf(quantiles[r])
        ]
        self._record(
            quantiles, counts, "barrier", scores, source, world=world,
            table=scales * quantiles[:, None],  # s > 0: an infinite q_hat gives +inf, no NaN
            data="trajectories in the calibration (odd-indexed) half", notes=notes,
            scale_fallback_groups=fallback,
            floored_scales=np.argwhere(scales <= SCALE_FLOOR).tolist(),
        )  # fmt: skip

    def coverage(
        self,
        true_trajectories: Sequence[ArrayLike],
        estimated_trajectories: Sequence[ArrayLike],
        risk_fn: RiskFn,
        *,
        score: BarrierScore,
    ) -> dict[str, np.ndarray]:
        """Empirical per-group coverage on test trajectories (docs/conventions.md §7).

        A trajectory visiting group r is covered there when every per-barrier score of every
        one of its steps in r is within the barrier's margin, ``M[r, l] <= q[r, l]`` for all l.

        Args:
            true_trajectories: N arrays ``[T_j, n]``.
            estimated_trajectories: N arrays ``[T_j, n]``.
            risk_fn: As in :meth:`fit`.
            score: The :class:`BarrierScore` of the fit (same number of barriers).

        Returns:
            ``{"visits": [R], "covered": [R], "rate": [R], "covered_by_barrier": [R, n_b]}``:
            visiting trajectories, how many are covered (and the ratio, NaN where unvisited),
            and per barrier how many are within that barrier's margin.
        """
        q = self._require_fitted()
        score = _check_barrier_score(score, q.shape[1])
        return self._coverage(true_trajectories, estimated_trajectories, risk_fn, score.per_barrier)

    def __repr__(self) -> str:
        q = None if self._table is None else self._table.tolist()
        return (
            f"PerBarrierMondrianCP(thresholds={self.thresholds}, "
            f"miscoverage={self.miscoverage}, buffer={self.buffer}, barrier_quantiles={q})"
        )


class GlobalCP(_MondrianCP):
    """Split CP with one pooled bound, a constant margin: the one-group case (the paper's
    global baselines).

    Its calibration scores are each trajectory's worst score over all its steps, or, fitted
    with ``group=r``, over its steps in risk group r of some thresholds (the paper's global
    CP "calibrated on the low-risk (high-risk) region only"); its margin is one group's
    either way, so it does not depend on h.

    Args:
        miscoverage: delta in (0, 1).

    Attributes (after :meth:`fit` or :meth:`from_quantile`):
        quantile_: The pooled quantile q_hat (+inf if too few scores).
        count_: Number n of calibration scores (``None`` from a quantile without count).
        min_n_for_finite_: Smallest n giving a finite quantile at delta.
        scores_: ``[n]`` trajectory-level scores (``None`` from a quantile).
        calibration_group_: Group the scores were restricted to, or ``None`` (all steps).
        calibration_thresholds_: Thresholds used to define that group, or ``None``.
        report_, score_, source_, created_, certificate_, world_: As for
            :class:`RiskAwareMondrianCP`.
    """

    kind = "global"
    _builder = "from_quantile"
    _file_keys = (
        ("calibration_group", "calibration_group_"),
        ("calibration_thresholds", "calibration_thresholds_"),
    )

    def __init__(self, miscoverage: float) -> None:
        self._setup(np.zeros(0), _check_deltas(miscoverage, 1), None)
        self.miscoverage = self._deltas[0]
        self.min_n_for_finite_ = int(self._min_n[0])
        self.calibration_group_: int | None = None
        self.calibration_thresholds_: tuple[float, ...] | None = None

    @property
    def quantile_(self) -> float | None:
        """The pooled quantile q_hat (``None`` until fitted)."""
        return None if self.quantiles_ is None else float(self.quantiles_[0])

    @property
    def count_(self) -> int | None:
        """Number n of calibration scores (``None`` if unknown)."""
        return None if self.counts_ is None else int(self.counts_[0])

    def _label(self, r: int) -> str:
        group, tau = self.calibration_group_, self.calibration_thresholds_ or ()
        return "global CP" + ("" if group is None else f" on {_group_label(group, tau)}")

    def fit(
        self,
        true_trajectories: Sequence[ArrayLike],
        estimated_trajectories: Sequence[ArrayLike],
        risk_fn: RiskFn | None = None,
        *,
        group: int | None = None,
        thresholds: Sequence[float] | None = None,
        score: Score | None = None,
        source: dict[str, Any] | None = None,
        world: Mapping[str, Any] | None = None,
    ) -> GlobalCP:
        """Calibrate the pooled quantile.

        Args:
            true_trajectories: N arrays ``[T_j, n]``.
            estimated_trajectories: N arrays ``[T_j, n]``.
            risk_fn: ``x_hat [T_j, n] -> h [T_j]``; required with ``group`` only.
            group: Restrict the calibration to this risk group, or ``None``.
            thresholds: ``[R - 1]`` thresholds defining the groups; required with ``group``.
            score: The per-step score: ``None`` for :class:`NormScore` or a
                :class:`BarrierScore`.
            source: Optional JSON-serialisable provenance.
            world: The world fingerprint, as for :meth:`RiskAwareMondrianCP.fit`.

        Returns:
            self (warns if the quantile is infinite).
        """
        src, fingerprint = _check_source(source), check_world(world)
        score = _check_score(score)
        pairs = _check_pairs(true_trajectories, estimated_trajectories)
        if group is None:
            if thresholds is not None:
                raise ValueError(
                    "thresholds were given without group; pass group=r to calibrate on one "
                    "risk group, or neither for all steps"
                )
            tau, risk_fn, column = np.zeros(0), None, 0
        else:
            if thresholds is None or risk_fn is None:
                raise ValueError(
                    f"group={group!r} needs both thresholds and risk_fn to find the group's steps"
                )
            _check_risk_fn(risk_fn)
            tau = _check_thresholds(thresholds)
            column = _check_group(group, tuple(tau))
        scores = _visited(_group_maxima(pairs, tau, risk_fn, score))[column]
        self.calibration_group_ = None if group is None else column
        self.calibration_thresholds_ = None if group is None else tuple(float(t) for t in tau)
        self._record(*self._group_quantiles([scores]), score.name, scores, src, world=fingerprint)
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
        score: str = "norm",
        source: dict[str, Any] | None = None,
        world: Mapping[str, Any] | None = None,
    ) -> GlobalCP:
        """Build a global calibration from a known quantile (+inf allowed).

        ``score`` names the score the quantile bounds (``"norm"`` or ``"barrier"``);
        ``source`` and ``world`` are as for :meth:`fit`.
        """
        cp = cls(miscoverage)
        name = _check_score_name(score)
        q = _check_quantiles([quantile], 1, name="quantile")
        n = None if count is None else np.array([check_count(count, "count")])
        tau = None if thresholds is None else tuple(float(t) for t in _check_thresholds(thresholds))
        cp.calibration_group_ = _check_group(group, tau)
        cp.calibration_thresholds_ = tau
        cp._record(q, n, name, None, _check_source(source), world=check_world(world))
        return cp

    def union_bound(self, visited_groups: ArrayLike | None = None) -> float:
        """``1 - delta``: one pooled group, whatever is visited."""
        return super().union_bound([0])

    def __repr__(self) -> str:
        return (
            f"GlobalCP(miscoverage={self.miscoverage}, quantile={self.quantile_}, "
            f"score={self.score_!r})"
        )


def load_calibration(
    path: str | os.PathLike[str],
) -> RiskAwareMondrianCP | PerBarrierMondrianCP | GlobalCP:
    """Load any calibration file written by ``save``, returning the matching class.

    Raises:
        FileNotFoundError: no such file.
        CalibrationFileError: bad JSON, wrong format tag, unsupported version or kind,
            missing keys, or values the calibration refuses (score, thresholds, quantiles,
            scales, buffer); the message names the path and the problem.
    """
    path = Path(path)
    f = read_calibration_file(path)
    try:
        kind, counts, buffer = f["kind"], f["counts"], f["buffer"]
        if kind == "global":
            cp = GlobalCP.from_quantile(
                f["miscoverage"][0], f["quantiles"][0], None if counts is None else counts[0],
                group=f["calibration_group"], thresholds=f["calibration_thresholds"],
                score=f["score"], source=f["source"], world=f["world"],
            )  # fmt: skip
        elif buffer is None:
            raise ValueError("'buffer' must be a number, got None")
        elif kind == "risk_aware_mondrian":
            cp = RiskAwareMondrianCP.from_quantiles(
                f["thresholds"], f["miscoverage"], f["quantiles"], buffer, counts,
                score=f["score"], source=f["source"], world=f["world"],
            )  # fmt: skip
        elif f["score"] != "barrier":
            raise ValueError(
                f"a per-barrier calibration is barrier-scored, got score {f['score']!r}"
            )
        else:
            cp = PerBarrierMondrianCP.from_quantiles(
                f["thresholds"], f["miscoverage"], f["quantiles"], f["scales"], buffer, counts,
                f["scale_counts"], source=f["source"], world=f["world"],
            )  # fmt: skip
        expected = [int(m) for m in cp._min_n]
        if f["min_n_for_finite"] != expected:
            raise ValueError(
                f"'min_n_for_finite' {f['min_n_for_finite']} is inconsistent with miscoverage "
                f"{f['miscoverage']} (expected {expected})"
            )
    except ValueError as err:
        raise CalibrationFileError(f"{path}: {err}") from err
    if f["certificate"] is not None:
        try:
            cp.set_certificate(Certificate.from_dict(f["certificate"]))
        except ValueError as err:  # CertificateFileError included
            raise CalibrationFileError(f"{path}: its certificate: {err}") from err
    cp.created_ = f["created"]
    if cp.world_ is None:
        _warn(
            f"{path} carries no world (the fingerprint of the world it was fitted in): a "
            "safety-filter wrapper cannot check it against the env it shields and uses it "
            "unchecked. Fit it with fit(..., world=env.unwrapped.world_fingerprint) to "
            "record its world"
        )
    return cp
