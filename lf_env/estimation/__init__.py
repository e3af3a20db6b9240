"""The estimation seam: where each follower's estimate of its predecessor comes from.

The world hands the ground truth of B worlds to one :class:`Estimator` per step:
``"surrogate"``, ``"camera"`` (through the ``lf_env.estimators`` entry point), ``"none"`` or
any registered factory; :class:`FrameEstimator` adds the timing, faults and
hold-last-valid every camera stack needs (docs/estimation.md).
"""

from __future__ import annotations

from lf_env.estimation.builtin import NullEstimator, SurrogateEstimator
from lf_env.estimation.frame import IMU_FIELDS, FrameEstimator
from lf_env.estimation.protocol import Estimate, Estimator, GroundTruth
from lf_env.estimation.registry import (
    ENTRY_POINT_GROUP,
    available_estimators,
    make_estimator,
    register_estimator,
)

# EstimatorFactory is not in __all__ (it never was) but stays importable from here.
from lf_env.estimation.registry import EstimatorFactory as EstimatorFactory

__all__ = [
    "ENTRY_POINT_GROUP",
    "IMU_FIELDS",
    "Estimate",
    "Estimator",
    "FrameEstimator",
    "GroundTruth",
    "NullEstimator",
    "SurrogateEstimator",
    "available_estimators",
    "make_estimator",
    "register_estimator",
]
