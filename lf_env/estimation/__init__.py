"""The estimation seam: where each follower's estimate of its predecessor comes from.

The batched world (:class:`lf_env.core.World`) computes the ground truth of B worlds at
every control step and hands it to ONE :class:`Estimator`, which returns each follower's
:class:`Estimate`. Every face of the package (the Gymnasium env, the native vector env, the
PettingZoo env and lf-bench) reads the estimate from there, so all of them see the same
numbers for the same seed, whichever estimator is plugged in:

* ``"surrogate"`` (:class:`SurrogateEstimator`): the perception error model
  (:mod:`lf_env.sensors`), numpy only;
* ``"camera"``: the real perception pipeline on rendered RGB-D frames
  (``perception.estimator.CameraEstimator``; pybullet and torch). lf_env never imports it:
  it is found through the ``lf_env.estimators`` entry point group, so any installed
  package can add an estimator the same way;
* ``"none"`` (:class:`NullEstimator`): measures nothing (for envs that hand out raw
  images and leave perception to the user).

What an estimator built on :class:`FrameEstimator` does, written once in this package:

* **IMU and broadcast.** The follower's IMU heading and its predecessor's broadcast heading
  are measured with each frame (:func:`lf_env.sensors.measure_headings`).
* **Timing** (:class:`lf_env.config.TimingConfig`): frames are taken at the camera's rate;
  the estimate available at step t comes from the latest frame taken at or before
  ``t - latency``; the camera's L_hat and phi_hat, and alpha_hat =
  wrap(theta_pred - theta_imu - phi_hat), all come from that one frame.
* **Faults** (:class:`lf_env.config.FaultConfig`), whichever estimator measured: detection
  dropouts and NaN measurements drop a frame's detection; an IMU drift biases the heading
  alpha_hat is built from; the broadcast heading is the one the (possibly delayed or lost)
  broadcast delivers (:attr:`GroundTruth.broadcast_heading`). A measurement that is not
  finite never reaches an estimate: it counts as no detection.
* **Hold-last-valid.** When the delivered frame has no detection, the last valid estimate
  is held: ``valid`` is False and ``steps_since_valid`` counts the control steps since a
  delivered frame last had one (0 when it has). A repeated frame (between two camera
  frames) is not a missed detection. At the start of an episode there is nothing to hold:
  frame 0's measurement is taken if it is finite, else the prior "at the setpoint
  distance, in the image centre", ``[L_d, wrap(theta_pred - theta_imu), 0]``, flagged
  invalid.

``frame_time_s`` is the time (since the episode's start) of the frame the estimate
``x_hat`` came from, so ``time_s - frame_time_s`` is its age; the headings of an
:class:`Estimate` are those of the latest delivered frame (the ones alpha_hat was built from
whenever that frame had a detection).

Randomness is counter based (:mod:`lf_env.rng`): draws depend on the world's episode key,
the frame's step and a stream id, so world b of a batch sees what a lone world sees.

Modules: :mod:`~lf_env.estimation.protocol` (:class:`GroundTruth`, :class:`Estimate`,
:class:`Estimator`), :mod:`~lf_env.estimation.frame` (:class:`FrameEstimator`),
:mod:`~lf_env.estimation.builtin` (the surrogate and the null estimator),
:mod:`~lf_env.estimation.registry` (names, entry points, :func:`make_estimator`).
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
