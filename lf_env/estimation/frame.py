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
from lf_env.geometry import wrap
from lf_env.jit import jit
from lf_env.rng import normal_row, row_base, unit
from lf_env.sensors import NoiseState, alpha_hat, ar1_step, noisy_heading

__all__ = ["IMU_FIELDS", "FrameEstimator"]

#: The :class:`~lf_env.config.SensorConfig` fields every frame estimator reads: the IMU and
#: broadcast heading noise and the AR(1) correlation of its error processes.
IMU_FIELDS = ("heading_noise_rad", "correlation")

# The per-world state of a FrameEstimator, first axis the world (what keep subsets besides
# the noise states), and the frame ring, second axis the world.
_ROW_STATE = ("_x_hat", "_valid", "_since", "_frame_time_s", "_th_imu", "_th_pred", "_lost",
              "_drift_sign")  # fmt: skip
_RING_STATE = ("_ring_x", "_ring_det", "_ring_imu", "_ring_pred")
# The streams of the draws the kernels make.
_SENSOR_INIT, _SENSOR, _IMU_DRIFT = rng.STREAM_SENSOR_INIT, rng.STREAM_SENSOR, rng.STREAM_IMU_DRIFT
_DROPOUT, _NAN = rng.STREAM_DROPOUT, rng.STREAM_NAN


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
        # The AR(1) noise states (bearing, range, IMU heading, broadcast heading), in place.
        self._noise = np.zeros((4, b, n))
        # The hold: new arrays at every step, so that returned estimates never change.
        self._x_hat = np.zeros((b, n, 3))
        self._valid = np.zeros((b, n), dtype=bool)
        self._since = np.zeros((b, n), dtype=np.int64)
        self._frame_time_s = np.zeros((b, n))
        self._th_imu = np.zeros((b, n))
        self._th_pred = np.zeros((b, n))
        self._lost = np.zeros((b, n), dtype=bool)  # detection-dropout state, in place
        self._drift_sign = np.ones((b, n))  # the IMU drift's sign, per episode, in place
        self._all_worlds = np.ones(b, dtype=bool)  # the kernels' mask of every world (read only)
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
    def _step(self, truth: GroundTruth, active: np.ndarray, need: np.ndarray, fresh: bool):
        """One estimator step of the worlds ``active`` ([B] bool): take their frames (all of
        them if ``fresh``, the start of an episode; else those of the schedule), measure the
        ``need``-ed ones with :meth:`_measure`, and deliver and hold into NEW state arrays
        (returned estimates stay untouched)."""
        cfg = self.config
        b, n = self.num_worlds, cfg.num_followers
        sensor, faults = cfg.sensor, cfg.faults
        step, key, time_s, poses, heading, setpoint = _truth_arrays(truth, b, n)
        if self._direct:
            is_frame, deliver = _NO_FRAMES, _NO_DELIVERY
        else:
            is_frame, deliver = self._schedule(int(step.max()))
        rho = float(sensor.correlation)
        measured = np.empty(b, dtype=np.int64)  # the worlds whose frame is measured
        pos = np.empty(b, dtype=np.int64)  # each world's index in `measured`, or -1
        noise = np.empty((4, b, n))  # the measured worlds' noise states of this frame
        th_imu = np.empty((b, n))  # the frames' headings, by world
        th_pred = np.empty((b, n))
        m = _take_frames(
            active, need, fresh, self._direct, is_frame, step, key, time_s, poses, heading,
            self._noise, rho, math.sqrt(1.0 - rho * rho), float(sensor.heading_noise_rad),
            float(faults.imu_drift_radps), self._drift_sign, self._lost, measured, pos, noise,
            th_imu, th_pred,
        )  # fmt: skip
        l_hat = phi_hat = _NO_MEASUREMENT
        det = _NO_DETECTION
        if m:
            rows = None if m == b else measured[:m]
            part = NoiseState(*noise[:, :m])
            l_hat, phi_hat, det = self._measure(truth.take(rows), rows, part)
            l_hat, phi_hat, det = _checked_measurement(type(self), l_hat, phi_hat, det, (m, n))
        new = (
            np.empty((b, n, 3)), np.empty((b, n), dtype=bool), np.empty((b, n), dtype=np.int64),
            np.empty((b, n)), np.empty((b, n)), np.empty((b, n)),
        )  # fmt: skip
        if self._direct:
            ring = _NO_RING
        else:
            ring = (self._ring_x, self._ring_det, self._ring_imu, self._ring_pred)
        dropout = faults.dropout_rate > 0
        dropout_end = 1.0 / faults.dropout_mean_frames if dropout else 0.0
        _deliver(
            active, fresh, self._direct, is_frame, deliver, step, key, setpoint, cfg.dt_s, pos,
            l_hat, phi_hat, det, th_imu, th_pred, dropout, dropout_end, faults.dropout_start_prob,
            faults.nan_rate, self._lost, *ring, self._x_hat, self._valid, self._since,
            self._frame_time_s, self._th_imu, self._th_pred, *new,
        )  # fmt: skip
        (self._x_hat, self._valid, self._since, self._frame_time_s, self._th_imu,
         self._th_pred) = new  # fmt: skip

    def _estimate(self) -> Estimate:
        return Estimate(
            self._x_hat,
            self._valid,
            self._since,
            self._frame_time_s,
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
        b = self.num_worlds
        active = _world_mask("mask", mask, self._all_worlds)
        rows = np.flatnonzero(active)
        if rows.size == 0:
            return self._estimate()
        seeds = [None] * b if seeds is None else list(seeds)
        if len(seeds) != b:
            raise ValueError(f"seeds must have length {b}, got {len(seeds)}")
        self._start(rows, [seeds[r] for r in rows], truth)
        # Frame 0: fresh stationary noise states, taken whatever it shows.
        self._step(truth, active, self._all_worlds, fresh=True)
        return self._estimate()

    def estimate(
        self, truth: GroundTruth, mask: np.ndarray | None = None, need: np.ndarray | None = None
    ) -> Estimate:
        """The estimate after one step of the worlds in ``mask`` (see :class:`Estimator`)."""
        active = _world_mask("mask", mask, self._all_worlds)
        if mask is not None and not active.any():
            return self._estimate()
        self._step(truth, active, _world_mask("need", need, self._all_worlds), fresh=False)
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
        self._noise = self._noise[:, rows]
        for name in _ROW_STATE:
            setattr(self, name, getattr(self, name)[rows])
        if not self._direct:
            for name in _RING_STATE:  # [slots, B, ...]
                setattr(self, name, getattr(self, name)[:, rows])
        self._all_worlds = np.ones(rows.size, dtype=bool)
        self.num_worlds = int(rows.size)


# Stand-ins of the arrays a kernel does not read on a path (no frame ring, no measurement).
_NO_FRAMES = np.zeros(0, dtype=bool)
_NO_DELIVERY = np.zeros(0, dtype=np.int64)
_NO_MEASUREMENT = np.zeros((0, 0))
_NO_DETECTION = np.zeros((0, 0), dtype=bool)
_NO_RING = (np.zeros((0, 0, 0, 3)), np.zeros((0, 0, 0), dtype=bool), np.zeros((0, 0, 0)),
            np.zeros((0, 0, 0)))  # fmt: skip


def _world_mask(name: str, mask: np.ndarray | None, every: np.ndarray) -> np.ndarray:
    """``mask`` as a [B] bool array (None: ``every``, all True)."""
    if mask is None:
        return every
    b = every.shape[0]
    mask = np.asarray(mask, dtype=bool)
    if mask.shape != (b,):
        raise ValueError(f"{name} must be a bool array of shape ({b},), got shape {mask.shape}")
    return mask


def _truth_arrays(truth: GroundTruth, b: int, n: int) -> tuple[np.ndarray, ...]:
    """``(step, rng_key, time_s, poses, predecessor_heading, setpoint)`` of ``truth`` in the
    kernels' dtypes, checked against B worlds and N followers (``x_true`` too)."""
    out = (
        np.asarray(truth.step, dtype=np.int64),
        np.asarray(truth.rng_key, dtype=np.uint64),
        np.asarray(truth.time_s, dtype=np.float64),
        np.asarray(truth.poses, dtype=np.float64),
        np.asarray(truth.predecessor_heading, dtype=np.float64),
        np.asarray(truth.setpoint, dtype=np.float64),
        np.asarray(truth.x_true),
    )
    shapes = ((b,), (b,), (b,), (b, n + 1, 3), (b, n), (b, 2), (b, n, 3))
    if tuple(a.shape for a in out) != shapes:
        names = ("step", "rng_key", "time_s", "poses", "predecessor_heading", "setpoint", "x_true")
        for name, value, shape in zip(names, out, shapes, strict=True):
            if value.shape != shape:
                raise ValueError(
                    f"truth.{name} must have shape {shape} (B={b} worlds, N={n} followers), "
                    f"got {value.shape}"
                )
    return out[:-1]


def _checked_measurement(kind, l_hat, phi_hat, det, shape):
    """``_measure``'s outputs as contiguous float64, float64 and bool arrays of ``shape``."""
    out = (
        np.ascontiguousarray(l_hat, dtype=np.float64),
        np.ascontiguousarray(phi_hat, dtype=np.float64),
        np.ascontiguousarray(det, dtype=bool),
    )
    for name, value in zip(("l_hat", "phi_hat", "detected"), out, strict=True):
        if value.shape != shape:
            raise ValueError(
                f"{kind.__name__}._measure returned {name} of shape {value.shape}, "
                f"expected {shape} (the measured worlds x followers)"
            )
    return out


@jit
def _take_frames(
    active, need, fresh, direct, is_frame, step, key, time_s, poses, pred_heading, noise,
    rho, scale, sigma_heading, drift, drift_sign, lost, measured, pos, noise_out, th_imu,
    th_pred,
):  # fmt: skip
    """The frames of one step: the worlds that take one, their noise states (advanced by
    one AR(1) step, or fresh at an episode's start, in ``noise [4, B, N]`` in place) and
    their IMU and broadcast headings (``th_imu``, ``th_pred`` by world); the worlds among
    them whose frame is measured (``measured``, each world's index there in ``pos``, else
    -1) and their noise states (``noise_out``). At a start (``fresh``) also the episode's
    dropout state and IMU drift sign. Returns the number of measured worlds."""
    n = noise.shape[2]
    draws = np.empty(4 * n)
    m = 0
    for r in range(active.shape[0]):
        pos[r] = -1
        if not active[r] or not (fresh or direct or is_frame[step[r]]):
            continue
        if fresh:
            normal_row(key[r], np.uint64(0), _SENSOR_INIT, draws)
            for j in range(n):
                for c in range(4):
                    noise[c, r, j] = draws[4 * j + c]
                lost[r, j] = False
            if drift:
                base = row_base(key[r], np.uint64(0), _IMU_DRIFT)
                for j in range(n):
                    drift_sign[r, j] = -1.0 if unit(base, j + 1) < 0.5 else 1.0
        else:
            normal_row(key[r], np.uint64(step[r]), _SENSOR, draws)
            for j in range(n):
                for c in range(4):
                    noise[c, r, j] = ar1_step(noise[c, r, j], rho, scale, draws[4 * j + c])
        for j in range(n):
            own = poses[r, j + 1, 2]
            if drift:  # an uncalibrated gyro bias integrates into the heading
                own = own + (drift * time_s[r]) * drift_sign[r, j]
            th_imu[r, j] = noisy_heading(own, noise[2, r, j], sigma_heading)
            th_pred[r, j] = noisy_heading(pred_heading[r, j], noise[3, r, j], sigma_heading)
        if need[r]:
            pos[r] = m
            for c in range(4):
                for j in range(n):
                    noise_out[c, m, j] = noise[c, r, j]
            measured[m] = r
            m += 1
    return m


@jit
def _deliver(
    active, fresh, direct, is_frame, deliver, step, key, setpoint, dt_s, pos, l_hat,
    phi_hat, det, th_imu, th_pred, dropout, dropout_end, dropout_start, nan_rate, lost,
    ring_x, ring_det, ring_imu, ring_pred, x_hat, valid, since, frame_time_s, imu, pred,
    x_hat_out, valid_out, since_out, frame_time_out, imu_out, pred_out,
):  # fmt: skip
    """Assemble each frame of this step (alpha_hat from its headings; a measurement that is
    not finite, a dropout or a NaN fault is no detection), store it in the frame ring,
    deliver each active world's due frame and hold the last valid estimate: the ``*_out``
    state arrays (the inactive worlds' copied). At an episode's start (``fresh``) the frame
    is delivered at once without faults, and a value that is not finite gives way to the
    prior (the setpoint's L, alpha from the headings, phi = 0)."""
    n = x_hat.shape[1]
    slots = ring_x.shape[0]
    for r in range(active.shape[0]):
        if not active[r]:
            for j in range(n):
                for c in range(3):
                    x_hat_out[r, j, c] = x_hat[r, j, c]
                valid_out[r, j] = valid[r, j]
                since_out[r, j] = since[r, j]
                frame_time_out[r, j] = frame_time_s[r, j]
                imu_out[r, j] = imu[r, j]
                pred_out[r, j] = pred[r, j]
            continue
        t = step[r]
        frame = fresh or direct or is_frame[t]
        p = pos[r]
        for j in range(n):
            if frame:
                l, phi, ok = np.nan, np.nan, False  # not measured: no detection
                if p >= 0:
                    l, phi, ok = l_hat[p, j], phi_hat[p, j], det[p, j]
                a = alpha_hat(th_pred[r, j], th_imu[r, j], phi)
                finite = np.isfinite(l) and np.isfinite(a) and np.isfinite(phi)
                ok = ok and finite
                if fresh:
                    valid_out[r, j] = ok
                    since_out[r, j] = 0
                    frame_time_out[r, j] = 0.0
                    imu_out[r, j] = th_imu[r, j]
                    pred_out[r, j] = th_pred[r, j]
                    if finite:
                        x_hat_out[r, j, 0], x_hat_out[r, j, 1], x_hat_out[r, j, 2] = l, a, phi
                    else:
                        x_hat_out[r, j, 0] = setpoint[r, 0]
                        x_hat_out[r, j, 1] = wrap(th_pred[r, j] - th_imu[r, j])
                        x_hat_out[r, j, 2] = 0.0
                else:
                    if dropout:
                        u = unit(row_base(key[r], np.uint64(t), _DROPOUT), j + 1)
                        gone = u >= dropout_end if lost[r, j] else u < dropout_start
                        lost[r, j] = gone
                        if gone:
                            l, a, phi, ok = np.nan, np.nan, np.nan, False
                    if nan_rate > 0:  # the pipeline returns NaN: the hold keeps the last one
                        if unit(row_base(key[r], np.uint64(t), _NAN), j + 1) < nan_rate:
                            l, a, phi, ok = np.nan, np.nan, np.nan, False
                if not direct:
                    slot = 0 if fresh else t % slots
                    ring_x[slot, r, j, 0], ring_x[slot, r, j, 1], ring_x[slot, r, j, 2] = l, a, phi
                    ring_det[slot, r, j] = ok
                    ring_imu[slot, r, j] = th_imu[r, j]
                    ring_pred[slot, r, j] = th_pred[r, j]
            if fresh:
                continue
            if direct:
                src, ti, tp = t, th_imu[r, j], th_pred[r, j]
            else:  # the due frame from the ring
                src = deliver[t]
                slot = src % slots
                l, a, phi = ring_x[slot, r, j, 0], ring_x[slot, r, j, 1], ring_x[slot, r, j, 2]
                ok, ti, tp = ring_det[slot, r, j], ring_imu[slot, r, j], ring_pred[slot, r, j]
            # Hold-last-valid.
            if ok:
                x_hat_out[r, j, 0], x_hat_out[r, j, 1], x_hat_out[r, j, 2] = l, a, phi
                since_out[r, j] = 0
                frame_time_out[r, j] = src * dt_s
            else:
                for c in range(3):
                    x_hat_out[r, j, c] = x_hat[r, j, c]
                since_out[r, j] = since[r, j] + 1
                frame_time_out[r, j] = frame_time_s[r, j]
            valid_out[r, j] = ok
            imu_out[r, j] = ti
            pred_out[r, j] = tp
