"""safety_filters: risk-aware Mondrian conformal calibration and the conformal CBF-QP shield.

Generic: it knows control-affine models and barriers through a small protocol
(:class:`~safety_filters.cbf.ControlAffineModel`), not any particular environment. The
names here are those of the README; the rest of the API lives in its modules:
:mod:`~safety_filters.conformal`, :mod:`~safety_filters.cbf`, :mod:`~safety_filters.qp`,
:mod:`~safety_filters.shield`, :mod:`~safety_filters.wrappers`,
:mod:`~safety_filters.methods`, :mod:`~safety_filters.closed_loop` (certificates on a vector
env) and :mod:`~safety_filters.in_loop` (a calibration made and certified in its loop).
"""

from __future__ import annotations

from importlib.metadata import PackageNotFoundError
from importlib.metadata import version as _version

from safety_filters.closed_loop import certify
from safety_filters.collect import collect_calibration_data
from safety_filters.conformal import (
    BarrierScore,
    Certificate,
    ConformalWarning,
    GlobalCP,
    PerBarrierMondrianCP,
    RiskAwareMondrianCP,
    load_calibration,
)
from safety_filters.shield import ConformalCBFShield
from safety_filters.wrappers import (
    ParallelSafetyFilterWrapper,
    SafetyFilterWrapper,
    VectorSafetyFilterWrapper,
)

try:
    __version__ = _version("lf-env")
except PackageNotFoundError:  # the source tree, not installed
    __version__ = "0+unknown"

__all__ = [
    "BarrierScore",
    "Certificate",
    "ConformalCBFShield",
    "ConformalWarning",
    "GlobalCP",
    "ParallelSafetyFilterWrapper",
    "PerBarrierMondrianCP",
    "RiskAwareMondrianCP",
    "SafetyFilterWrapper",
    "VectorSafetyFilterWrapper",
    "certify",
    "collect_calibration_data",
    "load_calibration",
]
