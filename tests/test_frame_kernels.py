"""FrameEstimator's compiled step against a plain-numpy reference of the same definitions
(frame schedule and ring, AR(1) noise, headings, faults, hold-last-valid, the reset prior),
bit for bit, over masks, needs, keeps and every timing and fault path."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from lf_env import rng
from lf_env.config import FaultConfig, TimingConfig, WorldConfig
from lf_env.estimation import Estimate, GroundTruth, SurrogateEstimator
from lf_env.geometry import wrap_angle

FAULTS = FaultConfig(dropout_rate=0.2, dropout_mean_frames=3.0, nan_rate=0.1, imu_drift_radps=0.05)
CONFIGS = {
    "direct": WorldConfig(),
    "latency": WorldConfig(timing=TimingConfig(latency_s=0.1)),
    "15hz": WorldConfig(timing=TimingConfig(frame_rate_hz=15.0)),
    "latency_15hz_faults_chain": WorldConfig(
        num_followers=2, timing=TimingConfig(latency_s=0.1, frame_rate_hz=15.0), faults=FAULTS
    ),
    "faults_chain": WorldConfig(num_followers=3, faults=FAULTS),
}
FIELDS = ("x_hat", "valid", "steps_since_valid", "frame_time_s", "heading_imu", "heading_pred")


class Flaky(SurrogateEstimator):
    """The surrogate with some measurements NaN while still claiming a detection (a failed
    inference): the seam must not take them."""

    def _measure(self, truth, rows, noise):
        l_hat, phi_hat, det = super()._measure(truth, rows, noise)
        u = rng.uniform(truth.rng_key, truth.step, 99, 2 * self.config.num_followers)
        l_hat = np.where(u[:, 0::2] < 0.1, np.nan, l_hat)
        phi_hat = np.where(u[:, 1::2] < 0.05, np.inf, phi_hat)
        return l_hat, phi_hat, det | (u[:, 0::2] < 0.5)


class Reference:
    """The estimator's definitions in plain numpy, one array operation at a time."""

    def __init__(self, config: WorldConfig, b: int, measure) -> None:
        self.config, self.b, self.measure = config, b, measure
        n = config.num_followers
        timing = config.timing
        self.delay = timing.delay_steps(config.dt_s)
        every = timing.every_step(config.dt_s)
        period = 1 if every else math.ceil(1.0 / (timing.frame_rate_hz * config.dt_s))
        self.slots = self.delay + period + 1
        self.every = every
        self.noise = np.zeros((4, b, n))
        self.x_hat = np.zeros((b, n, 3))
        self.valid = np.zeros((b, n), dtype=bool)
        self.since = np.zeros((b, n), dtype=np.int64)
        self.fstep = np.zeros((b, n), dtype=np.int64)
        self.th = np.zeros((2, b, n))
        self.lost = np.zeros((b, n), dtype=bool)
        self.sign = np.ones((b, n))
        self.ring_x = np.zeros((self.slots, b, n, 3))
        self.ring_det = np.zeros((self.slots, b, n), dtype=bool)
        self.ring_th = np.zeros((self.slots, 2, b, n))

    def is_frame(self, t: np.ndarray) -> np.ndarray:
        if self.every:
            return np.ones(t.shape, dtype=bool)
        f = self.config.dt_s * self.config.timing.frame_rate_hz
        return (t == 0) | (np.floor(t * f + 1e-9) > np.floor((t - 1) * f + 1e-9))

    def deliver(self, t: np.ndarray) -> np.ndarray:
        src = np.maximum(t - self.delay, 0)
        while not self.is_frame(src).all():
            src = np.where(self.is_frame(src), src, src - 1)
        return src

    def frame(self, truth: GroundTruth, rows: np.ndarray, need: np.ndarray):
        """The frame of worlds ``rows`` with their current noise states."""
        cfg, n = self.config, self.config.num_followers
        sub = truth.take(rows)
        own = sub.poses[:, 1:, 2]
        if cfg.faults.imu_drift_radps:
            own = own + (cfg.faults.imu_drift_radps * sub.time_s)[:, None] * self.sign[rows]
        sigma = cfg.sensor.heading_noise_rad
        th_imu = wrap_angle(own + sigma * self.noise[2, rows])
        th_pred = wrap_angle(sub.predecessor_heading + sigma * self.noise[3, rows])
        l_hat = np.full((rows.size, n), np.nan)
        phi_hat = np.full((rows.size, n), np.nan)
        det = np.zeros((rows.size, n), dtype=bool)
        sel = np.flatnonzero(need[rows])
        if sel.size:
            from lf_env.sensors import NoiseState

            l_hat[sel], phi_hat[sel], det[sel] = self.measure(
                truth.take(rows[sel]), rows[sel], NoiseState(*self.noise[:, rows[sel]])
            )
        x = np.stack([l_hat, wrap_angle(th_pred - th_imu - phi_hat), phi_hat], axis=-1)
        return x, det & np.isfinite(x).all(axis=-1), th_imu, th_pred

    def reset(self, truth: GroundTruth, mask: np.ndarray) -> None:
        cfg, n = self.config, self.config.num_followers
        rows = np.flatnonzero(mask)
        zero = np.zeros(rows.size, dtype=np.uint64)
        key = truth.rng_key[rows]
        draws = rng.normal(key, zero, rng.STREAM_SENSOR_INIT, 4 * n).reshape(-1, n, 4)
        self.noise[:, rows] = np.moveaxis(draws, -1, 0)
        self.lost[rows] = False
        if cfg.faults.imu_drift_radps:
            u = rng.uniform(key, zero, rng.STREAM_IMU_DRIFT, n)
            self.sign[rows] = np.where(u < 0.5, -1.0, 1.0)
        x, det, th_imu, th_pred = self.frame(truth, rows, np.ones(self.b, dtype=bool))
        self.ring_x[0, rows], self.ring_det[0, rows] = x, det
        self.ring_th[0, :, rows] = np.stack([th_imu, th_pred], axis=1)
        prior = np.stack(
            [
                np.broadcast_to(truth.setpoint[rows, None, 0], det.shape),
                wrap_angle(th_pred - th_imu),
                np.zeros(det.shape),
            ],
            axis=-1,
        )
        self.x_hat[rows] = np.where(np.isfinite(x).all(-1, keepdims=True), x, prior)
        self.valid[rows], self.since[rows], self.fstep[rows] = det, 0, 0
        self.th[:, rows] = np.stack([th_imu, th_pred])

    def estimate(self, truth: GroundTruth, mask: np.ndarray, need: np.ndarray) -> None:
        cfg, n = self.config, self.config.num_followers
        rows = np.flatnonzero(mask)
        step = truth.step[rows]
        fr = rows[self.is_frame(step)]
        t = truth.step[fr]
        draws = rng.normal(truth.rng_key[fr], t, rng.STREAM_SENSOR, 4 * n).reshape(-1, n, 4)
        rho = cfg.sensor.correlation
        self.noise[:, fr] = rho * self.noise[:, fr] + np.sqrt(1 - rho * rho) * np.moveaxis(
            draws, -1, 0
        )
        x, det, th_imu, th_pred = self.frame(truth, fr, need)
        faults = cfg.faults
        if faults.dropout_rate > 0:
            u = rng.uniform(truth.rng_key[fr], t, rng.STREAM_DROPOUT, n)
            was = self.lost[fr]
            self.lost[fr] = np.where(
                was, u >= 1.0 / faults.dropout_mean_frames, u < faults.dropout_start_prob
            )
            det = det & ~self.lost[fr]
            x = np.where(self.lost[fr][..., None], np.nan, x)
        if faults.nan_rate > 0:
            bad = rng.uniform(truth.rng_key[fr], t, rng.STREAM_NAN, n) < faults.nan_rate
            det = det & ~bad
            x = np.where(bad[..., None], np.nan, x)
        slot = t % self.slots
        self.ring_x[slot, fr], self.ring_det[slot, fr] = x, det
        self.ring_th[slot, :, fr] = np.stack([th_imu, th_pred], axis=1)
        src = self.deliver(step)
        x, det = self.ring_x[src % self.slots, rows], self.ring_det[src % self.slots, rows]
        self.x_hat[rows] = np.where(det[..., None], x, self.x_hat[rows])
        self.since[rows] = np.where(det, 0, self.since[rows] + 1)
        self.fstep[rows] = np.where(det, src[:, None], self.fstep[rows])
        self.valid[rows] = det
        self.th[:, rows] = self.ring_th[src % self.slots, :, rows].transpose(1, 0, 2)

    def keep(self, rows: np.ndarray) -> None:
        self.b = rows.size
        for name in ("x_hat", "valid", "since", "fstep", "lost", "sign"):
            setattr(self, name, getattr(self, name)[rows])
        for name in ("noise", "ring_x", "ring_det", "th"):
            setattr(self, name, getattr(self, name)[:, rows])
        self.ring_th = self.ring_th[:, :, rows]

    def fields(self) -> tuple[np.ndarray, ...]:
        return (self.x_hat, self.valid, self.since, self.fstep * self.config.dt_s, *self.th)


def _truth(gen, b, n, step, key, dt_s, broadcast: bool) -> GroundTruth:
    poses = gen.uniform(-np.pi, np.pi, (b, n + 1, 3))
    x = np.stack(
        [gen.uniform(0.1, 4.0, (b, n)), gen.uniform(-3, 3, (b, n)), gen.uniform(-1.3, 1.3, (b, n))],
        axis=-1,
    )
    heading = gen.uniform(-4, 4, (b, n)) if broadcast else None
    setpoint = gen.uniform(0.5, 1.5, (b, 2))
    return GroundTruth(poses, x, step.copy(), step * dt_s, setpoint, key, dt_s, heading)


def _check(est: SurrogateEstimator, ref: Reference, out: Estimate, where: str) -> None:
    for name, want in zip(FIELDS, ref.fields(), strict=True):
        np.testing.assert_array_equal(getattr(out, name), want, err_msg=f"{where}: {name}")


@pytest.mark.parametrize("name", sorted(CONFIGS))
@pytest.mark.parametrize("broadcast", [False, True])
def test_the_compiled_step_is_the_reference_bit_for_bit(name, broadcast):
    config = replace(CONFIGS[name], terminate_on_violation=False)
    n, b = config.num_followers, 9
    gen = np.random.default_rng([len(name), broadcast])
    est = Flaky(config, b)
    ref = Reference(config, b, Flaky(config, b)._measure)
    key = rng.seed_key(np.arange(b) + 100)
    step = np.zeros(b, dtype=np.int64)
    truth = _truth(gen, b, n, step, key, config.dt_s, broadcast)
    out = est.reset(truth)
    ref.reset(truth, np.ones(b, dtype=bool))
    _check(est, ref, out, "reset")
    returned = [(out, [np.copy(getattr(out, f)) for f in FIELDS])]
    for t in range(60):
        if t == 30:  # drop some worlds
            rows = np.sort(gen.choice(b, size=b - 3, replace=False))
            est.keep(rows)
            ref.keep(rows)
            b, key, step = rows.size, key[rows], step[rows]
        restart = gen.random(b) < 0.08
        mask = ~restart if restart.any() else (gen.random(b) < 0.8 if t % 7 == 3 else None)
        need = None if t % 3 else gen.random(b) < 0.7
        step = np.where(restart, 0, step + (1 if mask is None else mask))
        key = np.where(restart, rng.episode_key(key, np.full(b, t)), key)
        truth = _truth(gen, b, n, step, key, config.dt_s, broadcast)
        if restart.any():
            out = est.reset(truth, mask=restart)
            ref.reset(truth, restart)
            _check(est, ref, out, f"step {t} reset")
        active = np.ones(b, dtype=bool) if mask is None else mask
        out = est.estimate(truth, mask=mask, need=need)
        ref.estimate(truth, active, np.ones(b, dtype=bool) if need is None else need)
        _check(est, ref, out, f"step {t}")
        returned.append((out, [np.copy(getattr(out, f)) for f in FIELDS]))
    for out, copies in returned:  # an estimate returned earlier never changes
        for f, copy in zip(FIELDS, copies, strict=True):
            np.testing.assert_array_equal(getattr(out, f), copy)
    assert any(not o.valid.all() for o, _ in returned) and any(o.valid.any() for o, _ in returned)


def test_bad_truth_need_and_measurement_shapes_are_named():
    config = WorldConfig()
    est = SurrogateEstimator(config, 3)
    key = rng.seed_key(np.arange(3))
    truth = _truth(np.random.default_rng(0), 3, 1, np.zeros(3, np.int64), key, 0.05, False)
    est.reset(truth)
    with pytest.raises(ValueError, match=r"need must be a bool array of shape \(3,\), got"):
        est.estimate(truth, need=np.ones(2, dtype=bool))
    with pytest.raises(ValueError, match=r"mask must be a bool array of shape \(3,\)"):
        est.estimate(truth, mask=np.ones((3, 1), dtype=bool))
    short = replace(truth, setpoint=truth.setpoint[:2])
    with pytest.raises(ValueError, match=r"truth.setpoint must have shape \(3, 2\).*got \(2, 2\)"):
        est.estimate(short)

    class Wrong(SurrogateEstimator):
        def _measure(self, truth, rows, noise):
            l_hat, phi_hat, det = super()._measure(truth, rows, noise)
            return l_hat[:, :0], phi_hat, det

    with pytest.raises(ValueError, match=r"Wrong._measure returned l_hat of shape \(3, 0\)"):
        Wrong(config, 3).reset(truth)


@pytest.mark.parametrize("n", [1, 3])
def test_the_surrogates_pass_is_measure_camera_with_the_misclass_stream(n):
    from lf_env.config import SensorConfig
    from lf_env.sensors import NoiseState, measure_camera

    sensor = SensorConfig(misclass_prob=0.3, misclass_prob_cut=0.6, range_z_depth=True)
    config = WorldConfig(num_followers=n, sensor=sensor)
    b = 50
    gen = np.random.default_rng(n)
    truth = _truth(gen, b, n, gen.integers(0, 500, b), rng.seed_key(np.arange(b)), 0.05, False)
    noise = NoiseState(*gen.standard_normal((4, b, n)))
    got = SurrogateEstimator(config, b)._measure(truth, None, noise)
    slip = rng.uniform(truth.rng_key, truth.step, rng.STREAM_MISCLASS, 2 * n).reshape(b, n, 2)
    want = measure_camera(truth.x_true, noise.bearing, noise.range, slip, sensor, config.safe_set)
    for a, w in zip(got, want[:3], strict=True):
        np.testing.assert_array_equal(a, w)
    assert 0 < want[2].mean() < 1  # both detections and misses


def test_heading_functions_compute_their_formulas_on_any_broadcast_shape():
    from lf_env.config import SensorConfig
    from lf_env.sensors import leader_bearing, measure_headings

    gen = np.random.default_rng(5)
    sensor = SensorConfig(heading_noise_rad=0.3)
    own, noise = gen.uniform(-9, 9, (4, 1)), gen.standard_normal(3)
    th_own, th_pred = measure_headings(own, [1.0, 4.0, -7.0], noise, 0.5, sensor)
    np.testing.assert_array_equal(th_own, wrap_angle(own + 0.3 * noise))
    np.testing.assert_array_equal(th_pred, wrap_angle(np.array([1.0, 4.0, -7.0]) + 0.3 * 0.5))
    scalar = measure_headings(3.0, 1.0, 0.5, -0.5, sensor)
    assert all(np.ndim(v) == 0 for v in scalar)
    got = leader_bearing(own, noise, [[0.1], [0.2], [np.nan], [9.0]])
    want = wrap_angle(own - noise - np.array([[0.1], [0.2], [np.nan], [9.0]]))
    assert got.shape == (4, 3) and np.isnan(got[2]).all()
    np.testing.assert_array_equal(got, want)
