"""The built-in estimators: the surrogate camera pipeline and the one that measures nothing."""

from __future__ import annotations

import numpy as np

from lf_env import rng
from lf_env.config import WorldConfig
from lf_env.estimation.frame import IMU_FIELDS, FrameEstimator
from lf_env.jit import jit
from lf_env.rng import row_base, unit
from lf_env.sensors import camera, camera_params

_MISCLASS = rng.STREAM_MISCLASS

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

    def __init__(self, config: WorldConfig, num_worlds: int) -> None:
        super().__init__(config, num_worlds)
        self._camera = camera_params(config.sensor, config.safe_set)

    def _measure(self, truth, rows, noise):
        shape = truth.x_true.shape[:2]
        l_hat, phi_hat = np.empty(shape), np.empty(shape)
        det = np.empty(shape, dtype=bool)
        _measure_rows(
            truth.x_true, noise.bearing, noise.range, truth.rng_key, truth.step, self._camera,
            l_hat, phi_hat, det,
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


@jit
def _measure_rows(x, bearing_noise, range_noise, key, step, params, l_hat, phi_hat, det):
    """:func:`lf_env.sensors.camera` of every follower of every world, its misclassification
    uniforms drawn from the world's stream (:func:`lf_env.rng.uniform`'s row, in pairs)."""
    for r in range(x.shape[0]):
        base = row_base(key[r], np.uint64(step[r]), _MISCLASS)
        for j in range(x.shape[1]):
            l_hat[r, j], phi_hat[r, j], det[r, j], _ = camera(
                x[r, j, 0], x[r, j, 2], bearing_noise[r, j], range_noise[r, j],
                unit(base, 2 * j + 1), unit(base, 2 * j + 2), params,
            )  # fmt: skip
