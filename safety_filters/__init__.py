"""safety_filters: risk-aware Mondrian conformal calibration and the conformal CBF-QP shield.

Generic: it knows control-affine models and barriers through a small protocol
(:class:`~safety_filters.shield.ControlAffineModel`), not any particular environment.
"""

from __future__ import annotations

from safety_filters.binomial import clopper_pearson_lower, clopper_pearson_upper, pac_conformal_rank
from safety_filters.certificate import Certificate, CertificateFileError
from safety_filters.certify import certify, certify_trajectories
from safety_filters.closed_loop import Trajectory, run_closed_loop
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
from safety_filters.in_loop import certified_calibration, certify_inflations, find_calibration
from safety_filters.qp import QPResult, available_backends, solve_qp
from safety_filters.shield import (
    FALLBACKS,
    CBFConstraints,
    ConformalCBFShield,
    ControlAffineModel,
    ShieldReport,
    cbf_constraints,
)
from safety_filters.wrappers import (
    METHODS,
    FilterKeys,
    ParallelSafetyFilterWrapper,
    SafetyFilterWrapper,
    VectorSafetyFilterWrapper,
    make_shield,
)

__all__ = [
    "Certificate",
    "CertificateFileError",
    "Trajectory",
    "certified_calibration",
    "certify",
    "certify_inflations",
    "certify_trajectories",
    "clopper_pearson_lower",
    "clopper_pearson_upper",
    "find_calibration",
    "pac_conformal_rank",
    "run_closed_loop",
    "collect_calibration_data",
    "FALLBACKS",
    "METHODS",
    "BarrierScore",
    "CBFConstraints",
    "CalibrationFileError",
    "ConformalCBFShield",
    "ConformalWarning",
    "ControlAffineModel",
    "FilterKeys",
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
