"""Risk-aware Mondrian conformal calibration, the smooth margin and the calibration file.

:mod:`~safety_filters.conformal.mondrian` holds the engine and the calibrations,
:mod:`~safety_filters.conformal.scores` the per-step scores,
:mod:`~safety_filters.conformal.ranks` the exact rank and binomial arithmetic,
:mod:`~safety_filters.conformal.certificate` a calibration's closed-loop certificate,
:mod:`~safety_filters.conformal.world` the world it was fitted in and
:mod:`~safety_filters.conformal.io` the file format (docs/conventions.md §4-5, §11-12).
Numpy and scipy only.
"""

from __future__ import annotations

from safety_filters.conformal.certificate import Certificate, CertificateFileError
from safety_filters.conformal.io import FORMAT_TAG, FORMAT_VERSION, CalibrationFileError
from safety_filters.conformal.mondrian import (
    ConformalWarning,
    GlobalCP,
    MarginSource,
    PerBarrierMondrianCP,
    RiskAwareMondrianCP,
    ZeroMargin,
    check_compatible,
    conformal_quantile,
    load_calibration,
    risk_group,
    smooth_margin,
    trajectory_scores,
)
from safety_filters.conformal.ranks import conformal_rank, min_calibration_size
from safety_filters.conformal.scores import BarrierScore, NormScore, Score
from safety_filters.conformal.world import WORLD_RTOL, world_differences

__all__ = [
    "FORMAT_TAG",
    "FORMAT_VERSION",
    "WORLD_RTOL",
    "BarrierScore",
    "CalibrationFileError",
    "Certificate",
    "CertificateFileError",
    "ConformalWarning",
    "GlobalCP",
    "MarginSource",
    "NormScore",
    "PerBarrierMondrianCP",
    "RiskAwareMondrianCP",
    "Score",
    "ZeroMargin",
    "check_compatible",
    "conformal_quantile",
    "conformal_rank",
    "load_calibration",
    "min_calibration_size",
    "risk_group",
    "smooth_margin",
    "trajectory_scores",
    "world_differences",
]
