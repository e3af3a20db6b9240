"""The built-in estimators: the surrogate camera pipeline and the one that measures nothing."""

from __future__ import annotations

import numpy as np

from lf_env import rng
from lf_env.estimation.frame import IMU_FIELDS, FrameEstimator
from lf_env.sensors import measure_camera

__all__ = ["NullEstimator", "SurrogateEstimator"]


class SurrogateEstimator(FrameEstimator):
    """The surrogate camera pipeline (:func:`lf_env.sensors.measure_camera`).

    The error model is ``config.sensor`` (:class:`lf_env.config.SensorConfig`;
    docs/estimation.md, "The surrogate's error model").

    Args:
        config: The world's configuration.
        num_worlds: B.
    """

    name = "surrogate"

    def _measure(self, truth, rows, noise):
        cfg = self.config
        n = cfg.num_followers
        slip = rng.uniform(truth.rng_key, truth.step, rng.STREAM_MISCLASS, 2 * n)
        l_hat, phi_hat, det, _ = measure_camera(
            truth.x_true, noise.bearing, noise.range, slip.reshape(-1, n, 2), cfg.sensor,
            cfg.safe_set,
        )  # fmt: skip
        return l_hat, phi_hat, det


class NullEstimator(FrameEstimator):
    """Measures no predecessor: every frame is without a detection (IMU and broadcast only).

    For environments that hand out raw sensor data and leave perception to the user
    (``LeaderFollowerCamera-v0``): the estimate is the reset prior, never valid.
    """

    name = "none"
    sensor_fields = IMU_FIELDS

    def _measure(self, truth, rows, noise):
        shape = (truth.poses.shape[0], self.config.num_followers)
        return np.full(shape, np.nan), np.full(shape, np.nan), np.zeros(shape, dtype=bool)
