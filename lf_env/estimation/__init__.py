"""The estimation seam: where each follower's estimate of its predecessor comes from.

The batched world hands the ground truth of B worlds to ONE :class:`Estimator` at every
control step, and every face of the package (the Gymnasium and vector envs, the PettingZoo
env, lf-bench) reads the estimates from there: ``"surrogate"`` (:class:`SurrogateEstimator`,
numpy), ``"camera"`` (``perception.estimator.CameraEstimator``, found through the
``lf_env.estimators`` entry point group), ``"none"`` (:class:`NullEstimator`) or any
registered factory. :class:`FrameEstimator` writes once what every camera stack needs
around its pipeline: IMU and broadcast headings, frame rate and latency, injected faults
and hold-last-valid (docs/estimation.md describes each).
"""

from __future__ import annotations

from lf_env.estimation.builtin import NullEstimator, SurrogateEstimator
from lf_env.estimation.frame import FrameEstimator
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
