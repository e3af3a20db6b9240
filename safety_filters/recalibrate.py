"""Calibrations rebuilt with other margins: read, replace, inflate, re-rank with the PAC rank.

What a calibration made in its own loop (:mod:`safety_filters.in_loop`) does to a fitted
calibration between runs, and what a certificate (:mod:`safety_filters.certify`) records of
it: its margins as one array with a row per risk group. Works on the three calibrated
kinds (:class:`RiskAwareMondrianCP`, :class:`PerBarrierMondrianCP`, :class:`GlobalCP`)
through their public attributes and from-quantile constructors.
"""

from __future__ import annotations

import math
import numbers
import warnings
from typing import Any

import numpy as np

from safety_filters.binomial import pac_conformal_rank
from safety_filters.conformal import (
    ConformalWarning,
    GlobalCP,
    PerBarrierMondrianCP,
    RiskAwareMondrianCP,
)
from safety_filters.conformal.mondrian import SCALE_FLOOR, _kth_smallest

__all__ = ["calibration_margins", "inflate", "pac_calibration", "with_margins"]


def calibration_margins(calibration: Any) -> np.ndarray:
    """The margins a calibration applies, one row per risk group.

    Args:
        calibration: A fitted :class:`RiskAwareMondrianCP` (``[R]`` quantiles),
            :class:`PerBarrierMondrianCP` (``[R, n_b]`` margins) or :class:`GlobalCP`
            (``[1]``: one pooled group).

    Returns:
        A copy of the margins, +inf where no certificate exists.

    Raises:
        ValueError: another kind of margin source, or one not fitted.
    """
    if isinstance(calibration, PerBarrierMondrianCP):
        margins = calibration.barrier_quantiles_
    elif isinstance(calibration, RiskAwareMondrianCP):
        margins = calibration.quantiles_
    elif isinstance(calibration, GlobalCP):
        margins = None if calibration.quantile_ is None else np.array([calibration.quantile_])
    else:
        raise ValueError(
            "expected a RiskAwareMondrianCP, PerBarrierMondrianCP or GlobalCP calibration (one "
            f"with per-group targets delta_r), got {type(calibration).__name__}"
        )
    if margins is None:
        raise ValueError(f"the {type(calibration).__name__} is not calibrated: fit it first")
    return np.array(margins, dtype=float)


def with_margins(calibration: Any, margins: Any, *, source: dict | None = None) -> Any:
    """A calibration of the same kind and settings that applies ``margins`` instead.

    Args:
        calibration: A fitted RiskAwareMondrianCP, PerBarrierMondrianCP or GlobalCP.
        margins: The new margins, shaped like :func:`calibration_margins` of it, >= 0, +inf
            allowed (for a PerBarrierMondrianCP a row is all finite or all +inf).
        source: The new calibration's provenance (default the old one's).

    Returns:
        A new calibration built from quantiles (thresholds, targets, buffer, score, counts
        and provenance kept; no scores). Its warnings about infinite groups are not repeated.
    """
    old = calibration_margins(calibration)
    m = np.array(margins, dtype=float)
    if m.shape != old.shape or np.isnan(m).any() or (m < 0).any():
        raise ValueError(f"margins must be {old.shape} values >= 0 (+inf allowed), got {m!r}")
    cp = calibration
    source = cp.source_ if source is None else source
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConformalWarning)
        if isinstance(cp, PerBarrierMondrianCP):
            inf_rows = np.isinf(m).any(axis=1)
            if (np.isinf(m).all(axis=1) != inf_rows).any():
                raise ValueError(f"a per-barrier row must be all finite or all +inf, got {m!r}")
            # Quantile 1 and the margins as scales reproduce them exactly (a zero margin is
            # floored at SCALE_FLOOR, never lowered).
            q = np.where(inf_rows, math.inf, 1.0)
            scales = np.where(inf_rows[:, None], 1.0, np.maximum(m, SCALE_FLOOR))
            return PerBarrierMondrianCP.from_quantiles(
                cp.thresholds,
                cp.miscoverage,
                q,
                scales,
                cp.buffer,
                cp.counts_,
                cp.scale_counts_,
                source=source,
            )
        if isinstance(cp, RiskAwareMondrianCP):
            return RiskAwareMondrianCP.from_quantiles(
                cp.thresholds,
                cp.miscoverage,
                m,
                cp.buffer,
                cp.counts_,
                score=cp.score_,
                source=source,
            )
        return GlobalCP.from_quantile(
            cp.miscoverage,
            float(m[0]),
            cp.count_,
            group=cp.calibration_group_,
            thresholds=cp.calibration_thresholds_,
            score=cp.score_,
            source=source,
        )


def inflate(calibration: Any, factor: float) -> Any:
    """The calibration with every margin multiplied by ``factor`` >= 1 (+inf stays +inf)."""
    if (
        isinstance(factor, bool)
        or not isinstance(factor, numbers.Real)
        or not (math.isfinite(factor) and factor >= 1)
    ):
        raise ValueError(f"an inflation factor must be a finite number >= 1, got {factor!r}")
    return with_margins(calibration, calibration_margins(calibration) * float(factor))


def pac_calibration(calibration: Any, confidence: float) -> Any:
    """The calibration re-ranked with the PAC rank (:func:`~safety_filters.pac_conformal_rank`).

    Group r's quantile becomes the k-th smallest of its scores with
    ``k = pac_conformal_rank(n_r, delta_r, confidence)`` instead of the marginal rank: with
    probability >= ``confidence`` over the calibration runs, its coverage of a fresh run of
    the same loop is at least ``1 - delta_r`` (for a PerBarrierMondrianCP, of the normalised
    score, given its scale half).

    Args:
        calibration: A calibration fitted on scores (``scores_`` set).
        confidence: The probability over the calibration draw, in (0, 1).

    Returns:
        A new calibration of the same kind; its ``source_`` records the rank.
    """
    scores = getattr(calibration, "scores_", None)
    if scores is None:
        raise ValueError(
            "pac_calibration needs a calibration fitted on scores (scores_ is None: it was "
            "built from quantiles)"
        )
    cp = calibration
    source = {**(cp.source_ or {}), "rank": "pac", "pac_confidence": float(confidence)}
    if isinstance(cp, GlobalCP):
        s = np.asarray(scores)
        k = pac_conformal_rank(s.size, cp.miscoverage, confidence)
        return with_margins(cp, [_kth_smallest(s, k)], source=source)
    q = np.array(
        [
            _kth_smallest(s, pac_conformal_rank(s.size, d, confidence))
            for s, d in zip(scores, cp.miscoverage, strict=True)
        ]
    )
    if isinstance(cp, PerBarrierMondrianCP):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", ConformalWarning)
            return PerBarrierMondrianCP.from_quantiles(
                cp.thresholds,
                cp.miscoverage,
                q,
                cp.scales_,
                cp.buffer,
                cp.counts_,
                cp.scale_counts_,
                source=source,
            )
    return with_margins(cp, q, source=source)
