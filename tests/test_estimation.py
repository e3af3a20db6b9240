"""The estimation seam: timing (latency, frame rate), actuation limits, hold-last-valid,
the estimator registry, determinism and bad input."""

from __future__ import annotations

import math
from dataclasses import replace

import gymnasium as gym
import numpy as np
import pytest

import lf_env  # noqa: F401  (registers the envs)
from lf_env import FormationController, leader_follower_v0
from lf_env.config import RobotLimits, SensorConfig, TimingConfig, WorldConfig
from lf_env.core import World
from lf_env.estimation import (
    Estimate,
    NullEstimator,
    SurrogateEstimator,
    available_estimators,
    make_estimator,
    register_estimator,
)
from lf_env.gym_env import LeaderFollowerVectorEnv
from lf_env.parallel_env import LeaderFollowerParallelEnv

#: A noise-free surrogate: no noise or bias, a tiny leader (never cut), very fine bearing bins.
EXACT = SensorConfig(
    leader_half_width_m=1e-4,
    num_bearing_bins=200_001,
    bearing_noise_rad=0.0,
    bearing_noise_cut_rad=0.0,
    misclass_prob=0.0,
    misclass_prob_cut=0.0,
    range_noise_m=0.0,
    range_noise_quad=0.0,
    range_bias_cut=0.0,
    range_bias_m=0.0,
    heading_noise_rad=0.0,
    detect_min_visible=1e-6,
)
HALF_BIN = 1.52 / 200_001 / 2 + 1e-12


def _run(config: WorldConfig, steps: int, seeds=(3,), actions=None):
    """Snapshots of a rollout under the formation controller on the estimate."""
    world = World(config, len(seeds))
    ctrl = FormationController.__new__(FormationController)
    FormationController.__init__(ctrl, config.camera.offset_m, config.gains)
    snap = world.reset(seeds=list(seeds))
    snaps = [snap]
    for t in range(steps):
        act = ctrl(snap.obs) if actions is None else actions(t, snap)
        snap = world.step(act)
        snaps.append(snap)
    return snaps


def _world(**timing) -> WorldConfig:
    return WorldConfig(sensor=EXACT, timing=TimingConfig(**timing), terminate_on_violation=False)


def _close(a: np.ndarray, b: np.ndarray) -> None:
    """Equal up to the bearing bins' quantisation (phi and alpha carry it, L is exact)."""
    err = np.abs(a - b)
    err[..., 1:] = np.abs(np.angle(np.exp(1j * (a[..., 1:] - b[..., 1:]))))
    assert err[..., 0].max() < 1e-12, err[..., 0].max()
    assert err[..., 1:].max() <= HALF_BIN, err[..., 1:].max()


def test_at_zero_latency_the_estimate_is_the_current_true_state():
    snaps = _run(_world(), 60)
    for s in snaps:
        _close(s.x_hat, s.x_true)
        assert np.all(s.estimate_age_s == 0.0) and s.detected.all()


def test_latency_of_two_steps_gives_the_true_state_two_steps_earlier():
    snaps = _run(_world(latency_s=0.1), 80)
    assert World(_world(latency_s=0.1)).estimator.delay_steps == 2
    moved = 0.0
    for t, s in enumerate(snaps):
        src = max(t - 2, 0)  # before frame 2 is old enough, frame 0 (the robots stood still)
        _close(s.x_hat, snaps[src].x_true)
        np.testing.assert_allclose(s.frame_time_s, src * 0.05, rtol=0, atol=1e-12)
        np.testing.assert_allclose(s.estimate_age_s, (t - src) * 0.05, rtol=0, atol=1e-12)
        moved = max(moved, float(np.abs(s.x_true - snaps[src].x_true).max()))
    assert moved > 10 * HALF_BIN  # the test could tell a delayed estimate from a fresh one


def test_alpha_hat_comes_from_the_frames_headings():
    """alpha_hat of a delayed frame uses that frame's headings, not the current ones."""
    snaps = _run(_world(latency_s=0.1), 40)
    for t, s in enumerate(snaps[2:], start=2):
        old = snaps[t - 2]
        th_f, th_l = old.poses[:, 1, 2], old.poses[:, 0, 2]
        alpha = np.angle(np.exp(1j * (th_l - th_f - s.x_hat[:, 0, 2])))
        np.testing.assert_allclose(s.x_hat[:, 0, 1], alpha, rtol=0, atol=1e-12)
        np.testing.assert_allclose(s.heading_imu[:, 0], th_f, rtol=0, atol=1e-12)


def test_a_latency_between_steps_rounds_up():
    for latency, steps in (
        (0.07, 2),
        (0.05, 1),
        (0.05 + 1e-11, 1),
        (0.05 + 1e-6, 2),
        (0.051, 2),
        (0.01, 1),
    ):
        assert TimingConfig(latency_s=latency).delay_steps(0.05) == steps
    snaps = _run(_world(latency_s=0.07), 30)
    for t, s in enumerate(snaps):
        _close(s.x_hat, snaps[max(t - 2, 0)].x_true)


def test_frames_at_10hz_under_20hz_control_repeat_every_other_step():
    snaps = _run(_world(frame_rate_hz=10.0), 60)
    for t, s in enumerate(snaps):
        frame = t - t % 2
        _close(s.x_hat, snaps[frame].x_true)
        if t % 2:
            np.testing.assert_array_equal(s.x_hat, snaps[t - 1].x_hat)
            # A repeated frame is not a missed detection.
            assert s.detected.all() and (s.steps_since_detection == 0).all()
        np.testing.assert_allclose(s.estimate_age_s, (t % 2) * 0.05, atol=1e-12)


def _reference_frame(t: int, rate: float, delay: int, dt: float = 0.05) -> int:
    """The definition, by brute force: the latest frame step j <= t - delay (frame 0 before)."""
    frames = [j for j in range(t + 1) if j == 0 or any(
        (j - 1) * dt + 1e-9 < k / rate <= j * dt + 1e-9 for k in range(int(t * dt * rate) + 2)
    )]  # fmt: skip
    ok = [j for j in frames if j <= max(t - delay, 0)]
    return ok[-1]


def test_15hz_camera_with_100ms_latency_follows_the_definition():
    snaps = _run(_world(latency_s=0.1, frame_rate_hz=15.0), 90)
    for t, s in enumerate(snaps):
        src = _reference_frame(t, 15.0, 2)
        _close(s.x_hat, snaps[src].x_true)
        np.testing.assert_allclose(s.frame_time_s, src * 0.05, atol=1e-12)
    # 15 Hz under 20 Hz: 3 frames in every 4 control steps.
    ticks = [_reference_frame(t, 15.0, 0) for t in range(40)]
    assert len(set(ticks)) == 30


def test_a_camera_faster_than_control_gives_a_frame_every_step():
    snaps = _run(_world(frame_rate_hz=50.0), 20)
    for s in snaps:
        _close(s.x_hat, s.x_true)


def test_held_estimate_counts_steps_and_keeps_its_frame_time():
    # The leader leaves the image for good: the follower turns away on the spot.
    cfg = replace(_world(latency_s=0.05), sensor=replace(EXACT, leader_half_width_m=0.11))
    snaps = _run(cfg, 40, actions=lambda t, s: np.array([[[0.0, 2.0]]]))
    lost = [t for t, s in enumerate(snaps) if not s.detected[0, 0]]
    assert lost, "the leader never left the image"
    first = lost[0]
    for t in range(first, len(snaps)):
        s = snaps[t]
        assert not s.detected[0, 0] and s.steps_since_detection[0, 0] == t - first + 1
        np.testing.assert_array_equal(s.x_hat, snaps[first - 1].x_hat)
        np.testing.assert_array_equal(s.frame_time_s, snaps[first - 1].frame_time_s)
        assert s.estimate_age_s[0, 0] == pytest.approx(t * 0.05 - s.frame_time_s[0, 0])


# ------------------------------------------------------------------ actuation
LIMITS = RobotLimits(accel_max_mps2=2.0, yaw_accel_max_radps2=6.0)


def test_acceleration_limits_hold_exactly_and_the_command_is_reached():
    cfg = replace(_world(), follower_limits=LIMITS)
    rng = np.random.default_rng(0)
    commands = rng.uniform([-0.5, -2.5], [2.0, 2.5], size=(200, 1, 1, 2))
    commands[100:] = commands[100]  # then hold one command: it must be reached
    snaps = _run(cfg, 199, actions=lambda t, s: commands[t])
    applied = np.array([s.applied[0, 1] for s in snaps])  # [T+1, 2]
    step = np.abs(np.diff(applied, axis=0))
    assert step[:, 0].max() <= 2.0 * 0.05 + 1e-12 and step[:, 1].max() <= 6.0 * 0.05 + 1e-12
    assert np.isclose(step[:, 0].max(), 0.1) and np.isclose(step[:, 1].max(), 0.3)
    np.testing.assert_array_equal(applied[-1], commands[-1, 0, 0])
    assert np.all(applied[0] == 0.0)  # at rest after the reset


def test_default_limits_respond_at_once():
    cmd = np.array([[[1.3, -0.7]]])
    snaps = _run(_world(), 3, actions=lambda t, s: cmd)
    np.testing.assert_array_equal(snaps[1].applied[0, 1], cmd[0, 0])


def test_scripted_leader_with_limits_broadcasts_what_it_applies():
    cfg = replace(_world(), leader_limits=RobotLimits(v_max_mps=1.5, omega_max_radps=2.0,
                                                      accel_max_mps2=0.5,
                                                      yaw_accel_max_radps2=1.0))  # fmt: skip
    snaps = _run(cfg, 300)
    for a, b in zip(snaps[:-1], snaps[1:], strict=False):
        np.testing.assert_array_equal(b.applied[0, 0], a.leader_command[0])
        np.testing.assert_array_equal(a.u_pred[0, 0], a.leader_command[0])
        assert np.all(np.abs(b.applied[0, 0] - a.applied[0, 0]) <= [0.025 + 1e-12, 0.05 + 1e-12])


def test_controlled_leader_is_rate_limited_too():
    cfg = replace(_world(), leader_limits=RobotLimits(accel_max_mps2=1.0))
    world = World(cfg, 1, leader_mode="controlled")
    world.reset(seeds=[0])
    s = world.step(np.zeros((1, 1, 2)), leader_action=np.array([[1.0, 0.5]]))
    np.testing.assert_allclose(s.applied[0, 0], [0.05, 0.5])


# --------------------------------------------------------------- determinism
ON = WorldConfig(
    timing=TimingConfig(latency_s=0.1, frame_rate_hz=15.0),
    follower_limits=LIMITS,
    terminate_on_violation=False,
)


def test_same_seed_same_rollout_with_timing_and_limits_batched_or_not():
    batched = _run(ON, 120, seeds=(4, 9, 11))
    again = _run(ON, 120, seeds=(4, 9, 11))
    for a, b in zip(batched, again, strict=True):
        np.testing.assert_array_equal(a.obs, b.obs)
    for w, seed in enumerate((4, 9, 11)):
        alone = _run(ON, 120, seeds=(seed,))
        for a, b in zip(batched, alone, strict=True):
            np.testing.assert_array_equal(a.obs[w], b.obs[0])
            np.testing.assert_array_equal(a.x_true[w], b.x_true[0])
            np.testing.assert_array_equal(a.estimate_age_s[w], b.estimate_age_s[0])


def test_vector_env_autoreset_keeps_each_world_equal_to_a_lone_world():
    cfg = replace(ON, horizon_s=2.0)
    venv = LeaderFollowerVectorEnv(num_envs=3, config=cfg)
    lone = [gym.make("lf_env:LeaderFollower-v0", config=cfg).unwrapped for _ in range(3)]
    ctrl = FormationController()
    obs, _ = venv.reset(seed=20)
    singles = [env.reset(seed=20 + b)[0] for b, env in enumerate(lone)]
    for _ in range(100):  # several episodes: the autoreset happens mid-run
        np.testing.assert_array_equal(obs, np.stack(singles))
        actions = ctrl(obs)
        obs, _, term, trunc, _ = venv.step(actions)
        for b, env in enumerate(lone):
            if env.world._step[0] >= env.world.horizon_steps:
                singles[b] = env.reset()[0]
            else:
                singles[b] = env.step(actions[b])[0]


# ----------------------------------------------------------------- bad input
@pytest.mark.parametrize(
    ("make", "match"),
    [
        (lambda: TimingConfig(latency_s=-0.1), r"latency_s must be a finite number >= 0.*-0\.1"),
        (lambda: TimingConfig(latency_s=math.nan), r"latency_s must be a finite number >= 0.*nan"),
        (lambda: TimingConfig(latency_s=math.inf), r"latency_s .*inf"),
        (lambda: TimingConfig(frame_rate_hz=0.0), r"frame_rate_hz must be None or .*> 0.*0\.0"),
        (lambda: TimingConfig(frame_rate_hz=-15), r"frame_rate_hz .*-15"),
        (lambda: TimingConfig(frame_rate_hz=math.nan), r"frame_rate_hz .*nan"),
        (lambda: RobotLimits(accel_max_mps2=0.0), r"accel_max_mps2 must be None or .*> 0"),
        (lambda: RobotLimits(accel_max_mps2=-2.0), r"accel_max_mps2 .*-2\.0"),
        (lambda: RobotLimits(yaw_accel_max_radps2=0), r"yaw_accel_max_radps2 .*got 0"),
        (lambda: RobotLimits(yaw_accel_max_radps2=math.nan), r"yaw_accel_max_radps2 .*nan"),
        (lambda: RobotLimits(accel_max_mps2="2"), r"accel_max_mps2 .*'2'"),
    ],
)
def test_bad_timing_and_limits_name_the_field_value_and_range(make, match):
    with pytest.raises(ValueError, match=match):
        make()


# ------------------------------------------------------------------ registry
def test_estimator_names_and_errors():
    assert {"surrogate", "none", "camera"} <= set(available_estimators())
    with pytest.raises(ValueError, match=r"unknown estimator 'kalman'.*surrogate"):
        World(estimator="kalman")
    est = SurrogateEstimator(WorldConfig(), 2)
    assert World(num_worlds=2, estimator=est).estimator is est
    with pytest.raises(ValueError, match="built for 2 worlds, the world has 3"):
        World(num_worlds=3, estimator=est)
    with pytest.raises(ValueError, match="estimator_kwargs"):
        make_estimator(est, WorldConfig(), 2, workers=1)
    with pytest.raises(ValueError, match="must be a name, a factory"):
        World(estimator=3.5)
    # An estimator class is a factory (it has the instance's methods, unbound).
    built = make_estimator(SurrogateEstimator, WorldConfig(), 3)
    assert isinstance(built, SurrogateEstimator) and built.num_worlds == 3


def test_registered_factory_is_used_by_every_face():
    calls = []

    def factory(config, num_worlds, **kwargs):
        calls.append((num_worlds, kwargs))
        return NullEstimator(config, num_worlds)

    register_estimator("test-null", factory)
    env = gym.make("lf_env:LeaderFollower-v0", estimator="test-null", estimator_kwargs={"a": 1})
    obs, info = env.reset(seed=0)
    assert calls == [(1, {"a": 1})]
    assert not info["estimate_valid"] and obs[3] == 0.0
    obs, *_, info = env.step(np.zeros(2, np.float32))
    assert info["steps_since_detection"] == 1
    with pytest.raises(ValueError, match="built-in"):
        register_estimator("surrogate", factory)


def test_parallel_env_takes_the_estimator():
    penv = LeaderFollowerParallelEnv(num_followers=2, estimator="none")
    _, infos = penv.reset(seed=1)
    assert not infos["follower_1"]["estimate_valid"] and not infos["follower_2"]["estimate_valid"]
    surrogate = leader_follower_v0.parallel_env(num_followers=2, estimator="surrogate")
    assert isinstance(surrogate, LeaderFollowerParallelEnv)
    _, infos = surrogate.reset(seed=1)
    assert infos["follower_2"]["estimate_valid"] and "estimate_age_s" in infos["follower_2"]


def test_returned_estimates_are_never_changed_afterwards():
    est = SurrogateEstimator(ON, 2)
    world = World(ON, 2, estimator=est)
    snap = world.reset(seeds=[0, 1])
    first = Estimate(
        snap.x_hat.copy(),
        snap.detected.copy(),
        snap.steps_since_detection.copy(),
        snap.frame_time_s.copy(),
        snap.heading_imu.copy(),
        snap.heading_pred.copy(),
    )
    kept = snap
    for _ in range(10):
        world.step(np.zeros((2, 1, 2)), reset_mask=np.array([False, True]))
    np.testing.assert_array_equal(kept.x_hat, first.x_hat)
    np.testing.assert_array_equal(kept.steps_since_detection, first.steps_since_valid)
    np.testing.assert_array_equal(kept.heading_imu, first.heading_imu)


# -------------------------------------------------------------------- faults
def test_detection_dropout_has_its_rate_and_burst_length():
    from lf_env.config import FaultConfig

    cfg = replace(_world(), faults=FaultConfig(dropout_rate=0.1, dropout_mean_frames=5.0))
    snaps = _run(cfg, 400, seeds=tuple(range(60)))
    det = np.array([s.detected[:, 0] for s in snaps[1:]])  # [T, B]
    assert det.shape == (400, 60) and snaps[0].detected.all()  # frame 0 is never dropped
    assert abs((1 - det.mean()) - 0.1) < 0.02
    runs = []
    for col in det.T:
        edges = np.diff(np.r_[0, (~col).astype(int), 0])
        runs += list(np.flatnonzero(edges == -1) - np.flatnonzero(edges == 1))
    assert abs(np.mean(runs) - 5.0) < 0.6
    # Dropped frames hold the last valid estimate and count up, as any missed detection.
    s = next(s for s in snaps if not s.detected.all())
    assert (s.steps_since_detection[~s.detected] >= 1).all()


def test_dropout_validation_and_the_default_is_off():
    from lf_env.config import FaultConfig

    assert not FaultConfig().any
    with pytest.raises(ValueError, match=r"dropout_rate must be in \[0, 1\), got 1\.0"):
        FaultConfig(dropout_rate=1.0)
    with pytest.raises(ValueError, match=r"dropout_mean_frames must be >= 1.*0\.5"):
        FaultConfig(dropout_mean_frames=0.5)
    with pytest.raises(ValueError, match="lower the rate or lengthen"):
        FaultConfig(dropout_rate=0.9, dropout_mean_frames=1.0)


def test_z_depth_range_is_short_by_cos_phi():
    cfg = replace(_world(), sensor=replace(EXACT, range_z_depth=True, range_bias_m=-0.1))
    for s in _run(cfg, 30):
        l_true, phi = s.x_true[..., 0], s.x_true[..., 2]
        np.testing.assert_allclose(s.x_hat[..., 0], l_true * np.cos(phi) - 0.1, atol=1e-12)


def test_override_paths_presets_and_errors():
    from lf_env.config import SENSOR_PRESETS, override

    w = override(WorldConfig(), {"timing.latency_s": 0.1, "sensor": "improved_range",
                                 "sensor.correlation": 0.3, "dt_s": 0.1})  # fmt: skip
    assert w.timing.latency_s == 0.1 and w.dt_s == 0.1 and w.sensor.correlation == 0.3
    assert w.sensor.range_bias_m == SENSOR_PRESETS["improved_range"].range_bias_m
    assert SENSOR_PRESETS["default"] == SensorConfig()
    with pytest.raises(ValueError, match=r"unknown WorldConfig field 'timming'.*'timing'"):
        override(WorldConfig(), {"timming.latency_s": 0.1})
    with pytest.raises(ValueError, match=r"timing has no field 'latency'.*'latency_s'"):
        override(WorldConfig(), {"timing.latency": 0.1})
    with pytest.raises(ValueError, match=r"unknown sensor preset 'gazebo'.*improved_range"):
        override(WorldConfig(), {"sensor": "gazebo"})
    with pytest.raises(ValueError, match="timing must be a TimingConfig"):
        override(WorldConfig(), {"timing": 0.1})


# ------------------------------------------------ NaN measurements, IMU drift, broadcast
def _faults(**kw):
    from lf_env.config import FaultConfig

    return replace(_world(), faults=FaultConfig(**kw))


def test_nan_measurements_never_reach_the_estimate():
    snaps = _run(_faults(nan_rate=0.3), 300, seeds=(1, 2, 3))
    det = np.array([s.detected for s in snaps[1:]])
    assert abs((1 - det.mean()) - 0.3) < 0.05
    for s in snaps:
        assert np.all(np.isfinite(s.obs)) and np.all(np.isfinite(s.x_hat))
    for a, b in zip(snaps[:-1], snaps[1:], strict=True):  # a failed frame holds the last estimate
        held = ~b.detected
        np.testing.assert_array_equal(b.x_hat[held], a.x_hat[held])


def test_imu_drift_biases_the_heading_and_alpha_hat_linearly():
    snaps = _run(_faults(imu_drift_radps=0.02), 200, seeds=(5, 6, 7, 8))
    signs = set()
    for s in snaps[1:]:
        bias = np.angle(np.exp(1j * (s.heading_imu - s.poses[:, 1:, 2])))
        drift = np.abs(bias) / s.time_s[:, None]
        np.testing.assert_allclose(drift, 0.02, atol=1e-9)
        signs |= set(np.sign(bias).ravel().tolist())
        # alpha_hat errs by minus the bias (alpha_hat = theta_pred - theta_imu - phi_hat).
        e_alpha = np.angle(np.exp(1j * (s.x_hat[..., 1] - s.x_true[..., 1])))
        np.testing.assert_allclose(e_alpha, -bias, atol=HALF_BIN + 1e-9)
    assert signs == {-1.0, 1.0}  # a random sign per follower and episode


def test_broadcast_delay_delivers_the_message_of_two_steps_earlier():
    snaps = _run(_faults(broadcast_delay_s=0.1), 60)
    for t, s in enumerate(snaps):
        src = snaps[max(t - 2, 0)]
        sent = src.leader_command  # the scripted leader broadcasts its plan
        np.testing.assert_array_equal(s.u_pred[:, 0], sent)
        np.testing.assert_allclose(s.heading_pred, src.poses[:, :-1, 2], atol=1e-12)
        assert (s.broadcast_age_steps == 0).all()  # delayed, not lost


def test_broadcast_loss_holds_the_last_message_and_counts_its_age():
    snaps = _run(_faults(broadcast_loss_rate=0.3, broadcast_loss_mean_steps=8.0), 400,
                 seeds=tuple(range(30)))  # fmt: skip
    ages = np.array([s.broadcast_age_steps for s in snaps])
    assert (ages[0] == 0).all() and ages.max() >= 10
    assert abs((ages > 0).mean() - 0.3) < 0.04
    for a, b in zip(snaps[:-1], snaps[1:], strict=True):
        lost = b.broadcast_age_steps > 0
        np.testing.assert_array_equal(b.u_pred[lost], a.u_pred[lost])
        np.testing.assert_array_equal(b.broadcast_age_steps[lost], a.broadcast_age_steps[lost] + 1)
        np.testing.assert_array_equal(b.u_pred[:, 0][~lost[:, 0]], b.leader_command[~lost[:, 0]])


def test_shield_falls_back_when_the_broadcast_is_too_old():
    from safety_filters import ConformalCBFShield

    shield = ConformalCBFShield(LeaderFollowerModelForTests(), max_broadcast_age_steps=5,
                                fallback={"broadcast_lost": "stop"})  # fmt: skip
    x = np.tile([1.5, 0.0, 0.0], (3, 1))
    u, rep = shield.filter(x, np.full((3, 2), 0.5), np.zeros((3, 2)),
                           broadcast_age=np.array([0, 5, 6]))  # fmt: skip
    assert rep.fallback_names() == ["none", "none", "broadcast_lost"]
    assert rep.fallback_action_names() == ["none", "none", "stop"]
    np.testing.assert_array_equal(u[2], [0.0, 0.0])
    with pytest.raises(ValueError, match="max_broadcast_age_steps must be an int >= 0"):
        ConformalCBFShield(LeaderFollowerModelForTests(), max_broadcast_age_steps=-1)


def LeaderFollowerModelForTests():  # noqa: N802 - reads as the class it returns
    from lf_env import LeaderFollowerModel

    return LeaderFollowerModel()


ALL_FAULTS = dict(dropout_rate=0.05, dropout_mean_frames=3.0, nan_rate=0.05,
                  imu_drift_radps=0.005, broadcast_delay_s=0.1, broadcast_loss_rate=0.05,
                  broadcast_loss_mean_steps=4.0)  # fmt: skip


def test_faults_are_deterministic_batched_or_not():
    from lf_env.config import FaultConfig

    cfg = replace(ON, faults=FaultConfig(**ALL_FAULTS))
    batched = _run(cfg, 150, seeds=(4, 9))
    for w, seed in enumerate((4, 9)):
        alone = _run(cfg, 150, seeds=(seed,))
        for a, b in zip(batched, alone, strict=True):
            np.testing.assert_array_equal(a.obs[w], b.obs[0])
            np.testing.assert_array_equal(a.broadcast_age_steps[w], b.broadcast_age_steps[0])


@pytest.mark.parametrize(
    ("kw", "match"),
    [
        ({"nan_rate": 1.0}, r"nan_rate must be in \[0, 1\), got 1\.0"),
        ({"imu_drift_radps": -0.1}, r"imu_drift_radps must be >= 0, got -0\.1"),
        ({"broadcast_delay_s": float("nan")}, r"broadcast_delay_s must be a finite number"),
        ({"broadcast_loss_rate": -0.1}, r"broadcast_loss_rate must be in \[0, 1\)"),
        ({"broadcast_loss_mean_steps": 0.5}, r"broadcast_loss_mean_steps must be >= 1"),
    ],
)
def test_fault_settings_are_validated(kw, match):
    from lf_env.config import FaultConfig

    with pytest.raises(ValueError, match=match):
        FaultConfig(**kw)
