""":class:`FrameEstimator`, the base of the estimators that measure frames: the frame schedule
and latency, IMU and broadcast headings, faults, one-frame assembly and hold-last-valid.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any, ClassVar

import numpy as np

from lf_env import checks as check
from lf_env import rng
from lf_env.config import WorldConfig, world_fingerprint
from lf_env.estimation.protocol import Estimate, GroundTruth
from lf_env.geometry import wrap_angle
from lf_env.sensors import NoiseState, leader_bearing, measure_headings

__all__ = ["IMU_FIELDS", "FrameEstimator"]

#: The :class:`~lf_env.config.SensorConfig` fields every frame estimator reads: the IMU and
#: broadcast heading noise and the AR(1) correlation of its error processes.
IMU_FIELDS = ("heading_noise_rad", "correlation")

# The per-world state of a FrameEstimator, first axis the world (what keep subsets besides
# the noise states), and the frame ring, second axis the world.
_ROW_STATE = ("_x_hat", "_valid", "_since", "_frame_step", "_th_imu", "_th_pred", "_lost",
              "_drift_sign")  # fmt: skip
_RING_STATE = ("_ring_x", "_ring_det", "_ring_imu", "_ring_pred")


class FrameEstimator:
    """Base of the estimators that measure frames: timing, IMU, one-frame assembly, hold.

    A subclass implements :meth:`_measure` (the camera pipeline's L_hat, phi_hat and
    detection for a set of worlds) and, if it has per-episode state, :meth:`_start`.

    Args:
        config: The world's configuration (``timing``, ``sensor``, ``dt_s``).
        num_worlds: B.
    """

    #: The estimator's name in a world fingerprint (empty: its class's import path).
    name: ClassVar[str] = ""
    #: The SensorConfig fields its errors depend on (None: all of them).
    sensor_fields: ClassVar[tuple[str, ...] | None] = None

    def __init__(self, config: WorldConfig, num_worlds: int) -> None:
        if not isinstance(config, WorldConfig):
            raise ValueError(f"config must be a WorldConfig, got {type(config).__name__}")
        self.config = config
        self.num_worlds = b = check.int_at_least("num_worlds", num_worlds, 1)
        n = config.num_followers
        timing = config.timing
        self.delay_steps = timing.delay_steps(config.dt_s)
        self._every = timing.every_step(config.dt_s)
        self._direct = self.delay_steps == 0 and self._every
        self._noise = NoiseState.fresh(np.zeros((b, n, 4)))
        self._x_hat = np.zeros((b, n, 3))
        self._valid = np.zeros((b, n), dtype=bool)
        self._since = np.zeros((b, n), dtype=np.int64)
        self._frame_step = np.zeros((b, n), dtype=np.int64)
        self._th_imu = np.zeros((b, n))
        self._th_pred = np.zeros((b, n))
        self._lost = np.zeros((b, n), dtype=bool)  # detection-dropout state
        self._drift_sign = np.ones((b, n))  # the IMU drift's sign, per episode
        self._is_frame = np.zeros(0, dtype=bool)
        self._deliver = np.zeros(0, dtype=np.int64)
        if not self._direct:
            period = 1 if self._every else math.ceil(1.0 / (timing.frame_rate_hz * config.dt_s))
            # Slot j % R holds frame j until it is delivered: a frame is delivered at most
            # delay + period - 1 steps after it was taken, so R = delay + period suffices.
            self._slots = self.delay_steps + period + 1
            r = self._slots
            self._ring_x = np.zeros((r, b, n, 3))
            self._ring_det = np.zeros((r, b, n), dtype=bool)
            self._ring_imu = np.zeros((r, b, n))
            self._ring_pred = np.zeros((r, b, n))

    # ------------------------------------------------------------------ hooks
    def _start(self, rows: np.ndarray, seeds: list[int | None], truth: GroundTruth) -> None:
        """New episodes in worlds ``rows`` (``seeds`` aligned with them). Default: nothing."""

    def _keep(self, rows: np.ndarray) -> None:
        """Keep the subclass's own per-world state of worlds ``rows`` only (see :meth:`keep`).
        Default: nothing (no such state)."""

    def _measure(
        self, truth: GroundTruth, rows: np.ndarray | None, noise: NoiseState
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """One frame of k worlds.

        Args:
            truth: The scene of those k worlds (:meth:`GroundTruth.take`).
            rows: ``[k]`` their indices among the B worlds, or None when they are all B.
            noise: The unit-variance noise states of these worlds for this frame
                (``bearing``, ``range`` are free for the camera model to use).

        Returns:
            ``(l_hat [k, N], phi_hat [k, N], detected [k, N])``; values where not detected
            may be NaN.
        """
        raise NotImplementedError

    def close(self) -> None:
        """Nothing to release by default."""

    def world_fingerprint(self) -> dict[str, Any]:
        """The fingerprint of the world its estimates come from
        (:func:`lf_env.config.world_fingerprint` of its config, name and sensor fields)."""
        name = self.name or f"{type(self).__module__}:{type(self).__qualname__}"
        return world_fingerprint(self.config, name, sensor_fields=self.sensor_fields)

    # --------------------------------------------------------------- schedule
    def _schedule(self, t_max: int) -> tuple[np.ndarray, np.ndarray]:
        """``(is_frame [T], deliver [T])`` tables of the frame schedule, T > t_max.

        Frame at step t iff a camera tick lies in ((t-1) dt, t dt] (and at t = 0);
        ``deliver[t]`` is the latest frame step at or before ``max(t - delay, 0)``.
        """
        if self._is_frame.shape[0] <= t_max:
            size = max(2 * self._is_frame.shape[0], t_max + 1, 256)
            idx = np.arange(size, dtype=np.int64)
            if self._every:
                is_frame = np.ones(size, dtype=bool)
            else:
                ticks = np.floor(idx * (self.config.dt_s * self.config.timing.frame_rate_hz) + 1e-9)
                is_frame = np.concatenate([[True], ticks[1:] > ticks[:-1]])
            last = np.maximum.accumulate(np.where(is_frame, idx, 0))
            deliver = last[np.maximum(idx - self.delay_steps, 0)]
            if np.any(idx - deliver >= self._slots):  # pragma: no cover - by construction
                raise RuntimeError("frame ring too small for this schedule")
            self._is_frame, self._deliver = is_frame, deliver
        return self._is_frame, self._deliver

    # ------------------------------------------------------------------ frames
    def _frames(
        self, truth: GroundTruth, rows: np.ndarray | None, need: np.ndarray | None
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Take frames in worlds ``rows`` (None: all): ``(x, detected, th_imu, th_pred)``."""
        cfg = self.config
        n = cfg.num_followers
        sub = truth.take(rows)
        draws = rng.normal(sub.rng_key, sub.step, rng.STREAM_SENSOR, 4 * n).reshape(-1, n, 4)
        if rows is None:
            self._noise = noise = self._noise.advance(cfg.sensor.correlation, draws)
        else:
            noise = _noise_rows(self._noise, rows).advance(cfg.sensor.correlation, draws)
            self._noise = _noise_put(self._noise, rows, noise)
        x, det, th_imu, th_pred = self._frame(
            sub, rows, noise, need if rows is None or need is None else need[rows]
        )
        faults = cfg.faults
        if faults.dropout_rate > 0:
            u = rng.uniform(sub.rng_key, sub.step, rng.STREAM_DROPOUT, n)
            was = self._lost if rows is None else self._lost[rows]
            lost = np.where(was, u >= 1.0 / faults.dropout_mean_frames,
                            u < faults.dropout_start_prob)  # fmt: skip
            if rows is None:
                self._lost = lost
            else:
                self._lost = self._lost.copy()
                self._lost[rows] = lost
            det = det & ~lost
            x = np.where(lost[..., None], np.nan, x)
        if faults.nan_rate > 0:  # the pipeline returns NaN: the seam holds the last estimate
            bad = rng.uniform(sub.rng_key, sub.step, rng.STREAM_NAN, n) < faults.nan_rate
            det = det & ~bad
            x = np.where(bad[..., None], np.nan, x)
        return x, det, th_imu, th_pred

    def _frame(
        self,
        truth: GroundTruth,
        rows: np.ndarray | None,
        noise: NoiseState,
        need: np.ndarray | None,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """One frame of the worlds of ``truth`` (already taken): headings, the camera's
        measurement of the needed worlds, and alpha_hat from that frame's headings."""
        n = self.config.num_followers
        own = truth.poses[:, 1:, 2]
        drift = self.config.faults.imu_drift_radps
        if drift:  # an uncalibrated gyro bias integrates into the heading
            sign = self._drift_sign if rows is None else self._drift_sign[rows]
            own = own + (drift * truth.time_s)[:, None] * sign
        th_imu, th_pred = measure_headings(
            own, truth.predecessor_heading, noise.heading_own, noise.heading_pred,
            self.config.sensor,
        )  # fmt: skip
        if need is None or need.all():
            l_hat, phi_hat, det = self._measure(truth, rows, noise)
        else:
            # Only the needed worlds are measured; the others' frames have no detection.
            k = truth.poses.shape[0]
            l_hat = np.full((k, n), np.nan)
            phi_hat = np.full((k, n), np.nan)
            det = np.zeros((k, n), dtype=bool)
            sel = np.flatnonzero(need)
            if sel.size:
                every = np.arange(k) if rows is None else rows
                l_hat[sel], phi_hat[sel], det[sel] = self._measure(
                    truth.take(sel), every[sel], _noise_rows(noise, sel)
                )
        x = np.empty(l_hat.shape + (3,))
        x[..., 0] = l_hat
        x[..., 1] = leader_bearing(th_pred, th_imu, phi_hat)
        x[..., 2] = phi_hat
        det = np.asarray(det, dtype=bool)
        # A measurement that is not finite (a failed inference) is no detection.
        finite = np.all(np.isfinite(x), axis=-1)
        if not finite.all():
            det = det & finite
        return x, det, th_imu, th_pred

    def _estimate(self) -> Estimate:
        return Estimate(
            self._x_hat,
            self._valid,
            self._since,
            self._frame_step * self.config.dt_s,
            self._th_imu,
            self._th_pred,
        )

    # ------------------------------------------------------------- protocol
    def reset(
        self,
        truth: GroundTruth,
        seeds: Sequence[int | None] | None = None,
        mask: np.ndarray | None = None,
    ) -> Estimate:
        """Start new episodes in the worlds of ``mask`` (see :class:`Estimator`)."""
        b, n = self.num_worlds, self.config.num_followers
        rows = np.arange(b) if mask is None else np.flatnonzero(mask)
        if rows.size == 0:
            return self._estimate()
        seeds = [None] * b if seeds is None else list(seeds)
        if len(seeds) != b:
            raise ValueError(f"seeds must have length {b}, got {len(seeds)}")
        key = truth.rng_key[rows]
        zero = np.zeros(rows.size, dtype=np.uint64)
        draws = rng.normal(key, zero, rng.STREAM_SENSOR_INIT, 4 * n).reshape(-1, n, 4)
        self._noise = _noise_put(self._noise, rows, NoiseState.fresh(draws))
        self._lost = self._lost.copy()
        self._lost[rows] = False
        if self.config.faults.imu_drift_radps:
            u = rng.uniform(key, zero, rng.STREAM_IMU_DRIFT, n)
            self._drift_sign = self._drift_sign.copy()
            self._drift_sign[rows] = np.where(u < 0.5, -1.0, 1.0)
        self._start(rows, [seeds[r] for r in rows], truth)
        # Frame 0: NOT advanced (the fresh states are stationary), taken whatever it shows.
        sub = truth.take(rows)
        x, det, th_imu, th_pred = self._frame(sub, rows, _noise_rows(self._noise, rows), None)
        if not self._direct:
            self._ring_x[0, rows] = x
            self._ring_det[0, rows] = det
            self._ring_imu[0, rows] = th_imu
            self._ring_pred[0, rows] = th_pred
        prior = np.empty_like(x)
        prior[..., 0] = sub.setpoint[:, None, 0]
        prior[..., 1] = wrap_angle(th_pred - th_imu)
        prior[..., 2] = 0.0
        usable = det[..., None] | np.all(np.isfinite(x), axis=-1, keepdims=True)
        self._put(rows, np.where(usable, x, prior), det, 0, 0, th_imu, th_pred)
        return self._estimate()

    def estimate(
        self, truth: GroundTruth, mask: np.ndarray | None = None, need: np.ndarray | None = None
    ) -> Estimate:
        """The estimate after one step of the worlds in ``mask`` (see :class:`Estimator`)."""
        if mask is not None and mask.all():
            mask = None
        if self._direct:
            rows = None if mask is None else np.flatnonzero(mask)
            if rows is not None and rows.size == 0:
                return self._estimate()
            x, det, th_imu, th_pred = self._frames(truth, rows, need)
            step = truth.step if rows is None else truth.step[rows]
        else:
            rows = np.arange(self.num_worlds) if mask is None else np.flatnonzero(mask)
            if rows.size == 0:
                return self._estimate()
            step = truth.step[rows]
            is_frame, deliver = self._schedule(int(step.max()))
            take = is_frame[step]
            if take.any():
                fr = rows[take]
                xf, df, tif, tpf = self._frames(truth, fr, need)
                slot = step[take] % self._slots
                self._ring_x[slot, fr] = xf
                self._ring_det[slot, fr] = df
                self._ring_imu[slot, fr] = tif
                self._ring_pred[slot, fr] = tpf
            src = deliver[step]
            slot = src % self._slots
            x = self._ring_x[slot, rows]
            det = self._ring_det[slot, rows]
            th_imu = self._ring_imu[slot, rows]
            th_pred = self._ring_pred[slot, rows]
            step = src  # the frame's own step
        self._hold(rows, x, det, step, th_imu, th_pred)
        return self._estimate()

    def keep(self, rows: np.ndarray | list[int]) -> None:
        """Keep the worlds ``rows`` only (see :meth:`lf_env.core.World.keep`): every
        per-world state (noise processes, frame ring, hold, faults) and the subclass's own
        (:meth:`_keep`) is subset; estimates returned earlier stay untouched.

        Args:
            rows: ``[k]`` strictly increasing indices of the worlds to keep, ``k >= 1``.

        Raises:
            ValueError: ``rows`` is not a non-empty, strictly increasing sequence of ints in
                ``0..B-1``.
        """
        rows = check.row_selection("rows", rows, self.num_worlds)
        self._keep(rows)
        self._noise = _noise_rows(self._noise, rows)
        for name in _ROW_STATE:
            setattr(self, name, getattr(self, name)[rows])
        if not self._direct:
            for name in _RING_STATE:  # [slots, B, ...]
                setattr(self, name, getattr(self, name)[:, rows])
        self.num_worlds = int(rows.size)

    # ------------------------------------------------------------------ state
    def _hold(self, rows, x, det, frame_step, th_imu, th_pred) -> None:
        """Hold-last-valid on the delivered frames of worlds ``rows`` (None: all)."""
        if rows is None:
            self._since = np.where(det, 0, self._since + 1)
            self._x_hat = np.where(det[..., None], x, self._x_hat)
            self._frame_step = np.where(det, np.asarray(frame_step)[:, None], self._frame_step)
            self._valid, self._th_imu, self._th_pred = det, th_imu, th_pred
            return
        since = np.where(det, 0, self._since[rows] + 1)
        held = np.where(det[..., None], x, self._x_hat[rows])
        fstep = np.where(det, np.asarray(frame_step)[:, None], self._frame_step[rows])
        self._put(rows, held, det, since, fstep, th_imu, th_pred)

    def _put(self, rows, x_hat, valid, since, frame_step, th_imu, th_pred) -> None:
        """Write worlds ``rows`` into NEW state arrays (returned estimates stay untouched)."""
        for name, value in (
            ("_x_hat", x_hat),
            ("_valid", valid),
            ("_since", since),
            ("_frame_step", frame_step),
            ("_th_imu", th_imu),
            ("_th_pred", th_pred),
        ):
            arr = getattr(self, name).copy()
            arr[rows] = value
            setattr(self, name, arr)


def _noise_rows(noise: NoiseState, rows: np.ndarray) -> NoiseState:
    return NoiseState(
        noise.bearing[rows], noise.range[rows], noise.heading_own[rows], noise.heading_pred[rows]
    )


def _noise_put(noise: NoiseState, rows: np.ndarray, part: NoiseState) -> NoiseState:
    out = []
    for name in ("bearing", "range", "heading_own", "heading_pred"):
        arr = getattr(noise, name).copy()
        arr[rows] = getattr(part, name)
        out.append(arr)
    return NoiseState(*out)
