"""safety_filters: risk-aware Mondrian conformal calibration and the conformal CBF-QP shield.

Generic: it knows control-affine models and barriers through a small protocol
(:class:`~safety_filters.cbf.ControlAffineModel`), not any particular environment.
"""

from __future__ import annotations

from safety_filters.cbf import CBFConstraints, ControlAffineModel, cbf_constraints
from safety_filters.collect import collect_calibration_data
from safety_filters.conformal import (
    BarrierScore,
    CalibrationFileError,
    ConformalWarning,
    GlobalCP,
    MarginSource,
    NormScore,
    PerBarrierMondrianCP,
    RiskAwareMondrianCP,
    Score,
    ZeroMargin,
    check_compatible,
    conformal_quantile,
    conformal_rank,
    load_calibration,
    min_calibration_size,
    risk_group,
    smooth_margin,
    trajectory_scores,
)
from safety_filters.qp import QPResult, available_backends, solve_qp
from safety_filters.shield import FALLBACKS, ConformalCBFShield, ShieldReport
from safety_filters.wrappers import (
    ParallelSafetyFilterWrapper,
    SafetyFilterWrapper,
    VectorSafetyFilterWrapper,
    make_shield,
)

__all__ = [
    "collect_calibration_data",
    "FALLBACKS",
    "BarrierScore",
    "CBFConstraints",
    "CalibrationFileError",
    "ConformalCBFShield",
    "ConformalWarning",
    "ControlAffineModel",
    "GlobalCP",
    "MarginSource",
    "NormScore",
    "ParallelSafetyFilterWrapper",
    "PerBarrierMondrianCP",
    "QPResult",
    "RiskAwareMondrianCP",
    "SafetyFilterWrapper",
    "Score",
    "ShieldReport",
    "VectorSafetyFilterWrapper",
    "ZeroMargin",
    "available_backends",
    "cbf_constraints",
    "check_compatible",
    "conformal_quantile",
    "conformal_rank",
    "load_calibration",
    "make_shield",
    "min_calibration_size",
    "risk_group",
    "smooth_margin",
    "solve_qp",
    "trajectory_scores",
]
