"""The batched world: determinism, batched equals looped, sensors, scenario, validation."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from lf_env import rng as lrng
from lf_env.config import (
    CameraConfig,
    ControllerGains,
    RobotLimits,
    SafeSetConfig,
    ScenarioConfig,
    Segment,
    SensorConfig,
    WorldConfig,
)
from lf_env.controllers import formation_control
from lf_env.core import World, horizon_steps
from lf_env.geometry import relative_state
from lf_env.sensors import NoiseState, perceive, visibility


def _rollout(world, seeds, steps):
    snap = world.reset(seeds=seeds)
    cfg = world.config
    out = [snap]
    for _ in range(steps):
        u = formation_control(
            snap.x_hat, snap.u_pred, snap.setpoint[:, None], cfg.camera.offset_m, cfg.gains
        )
        snap = world.step(u)
        out.append(snap)
    return out


def test_same_seed_bit_identical():
    a = _rollout(World(num_worlds=3), [5, 6, 7], 150)
    b = _rollout(World(num_worlds=3), [5, 6, 7], 150)
    for sa, sb in zip(a, b, strict=True):
        for field in ("obs", "x_true", "x_hat", "poses"):
            np.testing.assert_array_equal(getattr(sa, field), getattr(sb, field))


def test_different_seeds_differ():
    a = _rollout(World(num_worlds=1), [1], 20)
    b = _rollout(World(num_worlds=1), [2], 20)
    assert not np.array_equal(a[-1].obs, b[-1].obs)


@pytest.mark.parametrize("num_followers", [1, 2])
def test_batched_equals_looped(num_followers):
    cfg = WorldConfig(num_followers=num_followers)
    seeds = [11, 12, 13, 14]
    batched = _rollout(World(cfg, num_worlds=4), seeds, 200)
    for b, seed in enumerate(seeds):
        alone = _rollout(World(cfg, num_worlds=1), [seed], 200)
        for sb, sa in zip(batched, alone, strict=True):
            np.testing.assert_array_equal(sb.obs[b], sa.obs[0])
            np.testing.assert_array_equal(sb.x_true[b], sa.x_true[0])


def test_partial_reset_leaves_other_worlds_untouched():
    w = World(num_worlds=3)
    w.reset(seeds=[1, 2, 3])
    for _ in range(5):
        snap = w.step(np.zeros((3, 1, 2)))
    again = w.reset(mask=np.array([False, True, False]))
    for field in ("obs", "x_true", "poses"):
        np.testing.assert_array_equal(getattr(again, field)[[0, 2]], getattr(snap, field)[[0, 2]])
    assert again.step.tolist() == [5, 0, 5]


def test_unseeded_reset_continues_with_next_episode():
    w = World(num_worlds=1)
    first = w.reset(seeds=[9])
    second = w.reset()
    assert not np.array_equal(first.x_true, second.x_true)
    w2 = World(num_worlds=1)
    w2.reset(seeds=[9])
    np.testing.assert_array_equal(w2.reset().x_true, second.x_true)


def test_true_state_is_world_geometry_and_chain_order():
    cfg = WorldConfig(num_followers=3)
    snap = World(cfg, num_worlds=2).reset(seeds=[0, 1])
    for i in range(3):
        np.testing.assert_allclose(
            snap.x_true[:, i],
            relative_state(snap.poses[:, i], snap.poses[:, i + 1], cfg.camera.offset_m),
        )


def test_actions_are_clipped_and_flagged():
    w = World(num_worlds=2)
    w.reset(seeds=[0, 1])
    snap = w.step(np.array([[[10.0, 0.0]], [[0.5, 0.0]]]))
    assert snap.action_clipped.tolist() == [[True], [False]]
    assert snap.applied[0, 1, 0] == RobotLimits().v_max_mps


def test_nan_action_names_agent_and_world():
    w = World(WorldConfig(num_followers=2), num_worlds=3)
    w.reset(seeds=[0, 1, 2])
    act = np.zeros((3, 2, 2))
    act[2, 1, 0] = np.nan
    with pytest.raises(ValueError, match=r"follower_2 in world 2"):
        w.step(act)
    with pytest.raises(ValueError, match=r"must have shape \(3, 2, 2\)"):
        w.step(np.zeros((3, 2)))


def test_leader_modes():
    w = World(num_worlds=1, leader_mode="controlled")
    w.reset(seeds=[0])
    with pytest.raises(ValueError, match="needs leader_action"):
        w.step(np.zeros((1, 1, 2)))
    snap = w.step(np.zeros((1, 1, 2)), leader_action=np.array([[5.0, 0.0]]))
    assert snap.leader_action_clipped.tolist() == [True]
    scripted = World(num_worlds=1)
    scripted.reset(seeds=[0])
    with pytest.raises(ValueError, match="leader_mode is 'scripted'"):
        scripted.step(np.zeros((1, 1, 2)), leader_action=np.zeros((1, 2)))
    with pytest.raises(ValueError, match="leader_mode must be"):
        World(leader_mode="remote")


def test_termination_on_violation_and_truncation():
    cfg = WorldConfig(horizon_s=1.0)
    w = World(cfg, num_worlds=1)
    w.reset(seeds=[0])
    snap = None
    for _ in range(20):
        snap = w.step(np.zeros((1, 1, 2)))  # follower stands still, leader drives away slowly
    assert snap.truncated[0] and not snap.terminated[0]
    w = World(WorldConfig(), num_worlds=1)
    w.reset(seeds=[0])
    for _ in range(100):  # spin in place: the leader leaves the FOV
        snap = w.step(np.array([[[0.0, 2.5]]]))
        if snap.terminated[0]:
            break
    assert snap.terminated[0] and not snap.safe[0, 0] and snap.cost[0, 0] == 1.0
    assert snap.risk_group[0, 0] == 0


def test_scenario_regimes_induced_by_nominal_controller():
    """Under the nominal controller the script produces low, medium and high risk phases."""
    cfg = WorldConfig(terminate_on_violation=False)
    snaps = _rollout(World(cfg, num_worlds=16), list(range(16)), World(cfg).horizon_steps)
    phi = np.array([s.x_true[:, 0, 2] for s in snaps])
    regime = np.array([s.regime for s in snaps])
    psi = cfg.safe_set.psi_max_rad
    settled_low = (
        (regime == 0)
        & (np.arange(len(snaps))[:, None] > 60)
        & (np.arange(len(snaps))[:, None] < 250)
    )
    assert np.median(np.abs(phi[settled_low])) < 0.1
    medium = np.abs(phi[regime == 1])
    assert 0.2 < np.median(medium) < psi - 0.1
    # In the high-risk segment the unfiltered nominal controller drives phi past the FOV edge.
    assert np.mean(np.abs(phi[regime == 2]) > psi) > 0.3


def test_surrogate_error_is_biased_inward_when_cut():
    sensor, ss = SensorConfig(), SafeSetConfig()
    n = 4000
    x = np.column_stack([np.full(n, 1.5), np.zeros(n), np.linspace(-0.9, 0.9, n)])
    draws = np.random.default_rng(0).normal(size=(n, 4))
    slip = np.random.default_rng(1).uniform(size=(n, 2))
    out = perceive(x, np.zeros(n), np.zeros(n), NoiseState.fresh(draws), slip, sensor, ss)
    center, frac = visibility(x, ss.psi_max_rad, sensor.leader_half_width_m)
    cut = frac < 1.0
    err = out.x_hat[:, 2] - x[:, 2]
    interior = np.abs(x[:, 2]) < 0.4
    edge = cut & out.detected & (np.abs(x[:, 2]) > 0.7)
    assert abs(np.mean(err[interior])) < 0.02  # unbiased (to quantisation) inside
    inward = np.sign(err[edge]) == -np.sign(x[edge, 2])
    assert inward.mean() > 0.8  # biased toward the image centre at the edge
    assert np.mean(-np.sign(x[edge, 2]) * err[edge]) > 0.03
    assert np.mean(np.abs(err[edge])) > 2 * np.mean(np.abs(err[interior]))
    assert np.std(np.abs(err[edge])) > np.std(err[interior]) * 0.5
    # Fully outside the image: not detected.
    far = np.abs(x[:, 2]) > ss.psi_max_rad + np.arctan(sensor.leader_half_width_m / 1.5)
    assert not out.detected[far].any()
    # Bearing estimates are bin centres.
    width = 2 * ss.psi_max_rad / sensor.num_bearing_bins
    k = (out.x_hat[:, 2] + ss.psi_max_rad) / width - 0.5
    np.testing.assert_allclose(k, np.round(k), atol=1e-9)


def test_range_noise_follows_the_quadratic_model():
    """Range std = range_noise_m + range_noise_quad L^2 when the leader is fully visible."""
    sensor = SensorConfig(range_noise_m=0.01, range_noise_quad=0.01, range_bias_m=0.0)
    ss = SafeSetConfig()
    n = 20000
    for dist in (0.6, 1.5, 2.8):
        x = np.column_stack([np.full(n, dist), np.zeros(n), np.zeros(n)])
        draws = np.random.default_rng(3).normal(size=(n, 4))
        slip = np.full((n, 2), 0.9)
        out = perceive(x, np.zeros(n), np.zeros(n), NoiseState.fresh(draws), slip, sensor, ss)
        expected = 0.01 + 0.01 * dist * dist
        err = out.x_hat[:, 0] - dist
        assert abs(np.mean(err)) < 4 * expected / np.sqrt(n)
        assert np.std(err) == pytest.approx(expected, rel=0.03)


def test_rng_streams_uniform_and_normal_statistics():
    key = lrng.seed_key(np.arange(2000, dtype=np.int64))
    u = lrng.uniform(key, np.zeros(2000, np.uint64), 0, 50).ravel()
    assert 0 < u.min() and u.max() < 1
    assert abs(u.mean() - 0.5) < 0.005 and abs(u.var() - 1 / 12) < 0.002
    z = lrng.normal(key, np.ones(2000, np.uint64), 1, 50).ravel()
    assert abs(z.mean()) < 0.02 and abs(z.std() - 1) < 0.02
    with pytest.raises(ValueError, match="non-negative integers"):
        lrng.seed_key(np.array([-1]))


# ------------------------------------------------------------------ configuration checks
@pytest.mark.parametrize(
    ("factory", "match"),
    [
        (lambda: SafeSetConfig(d_min_m=3.0, d_max_m=3.0), "d_min_m must be < d_max_m"),
        (lambda: SafeSetConfig(d_min_m=-1.0), "d_min_m must be > 0"),
        (lambda: SafeSetConfig(psi_max_rad=1.6), r"psi_max_rad must be in \(0, pi/2\)"),
        (lambda: SafeSetConfig(psi_max_rad=0.0), r"psi_max_rad must be in \(0, pi/2\)"),
        (lambda: SafeSetConfig(d_max_m=float("nan")), "d_max_m must be a finite number"),
        (lambda: CameraConfig(offset_m=0.0), "offset_m must be > 0"),
        (lambda: CameraConfig(fov_rad=3.5), r"fov_rad must be in \(0, pi\)"),
        (lambda: CameraConfig(width_px=4), "width_px must be an int >= 8"),
        (lambda: CameraConfig(height_m=0.0), "height_m must be > 0"),
        (lambda: RobotLimits(v_min_mps=1.0, v_max_mps=0.5), "v_min_mps must be < v_max_mps"),
        (lambda: RobotLimits(omega_max_radps=0.0), "omega_max_radps must be > 0"),
        (lambda: ControllerGains(k_l=0.0), "k_l must be > 0"),
        (lambda: ControllerGains(k_alpha=-1.0), "k_alpha must be > 0"),
        (lambda: Segment(0.0, 1.0, 0.0, 1.5, 0.0), "duration_s must be > 0"),
        (lambda: Segment(1.0, 1.0, 0.0, 1.5, 0.0, regime="extreme"), "regime must be"),
        (lambda: Segment(1.0, 1.0, 0.0, -1.5, 0.0), "l_d_m must be > 0"),
        (lambda: ScenarioConfig(speed_jitter=1.0), r"speed_jitter must be in \[0, 1\)"),
        (lambda: ScenarioConfig(radius_m=0.0), "radius_m must be > 0"),
        (lambda: ScenarioConfig(init_l_range_m=(2.0, 1.0)), "low <= high"),
        (lambda: ScenarioConfig(init_l_range_m=(0.0, 1.0)), "init_l_range_m must be positive"),
        (lambda: ScenarioConfig(init_phi_range_rad=(0.1,)), "must be a tuple"),
        (lambda: ScenarioConfig(segments=()), "non-empty tuple of Segment"),
        (lambda: SensorConfig(num_bearing_bins=0), "num_bearing_bins must be a positive int"),
        (lambda: SensorConfig(correlation=1.0), r"correlation must be in \[0, 1\)"),
        (lambda: SensorConfig(misclass_prob=1.5), r"misclass_prob must be in \[0, 1\]"),
        (lambda: SensorConfig(range_noise_m=-0.1), "range_noise_m must be >= 0"),
        (lambda: SensorConfig(leader_half_width_m=0.0), "leader_half_width_m must be > 0"),
        (lambda: WorldConfig(dt_s=0.0), "dt_s must be > 0"),
        (lambda: WorldConfig(dt_s=-0.05), "dt_s must be > 0"),
        (lambda: WorldConfig(num_followers=0), "num_followers must be an int >= 1"),
        (lambda: WorldConfig(horizon_s=0.01), "horizon_s must be >= dt_s"),
        (lambda: WorldConfig(risk_thresholds=(0.45, 0.1)), "strictly increasing"),
        (lambda: WorldConfig(risk_thresholds=(0.1, float("inf"))), "finite numbers"),
        (
            lambda: WorldConfig(safe_set=SafeSetConfig(psi_max_rad=0.5)),
            "psi_max_rad must be half of camera.fov_rad",
        ),
        (lambda: World(num_worlds=0), "num_worlds must be an int >= 1"),
    ],
)
def test_invalid_configuration_raises(factory, match):
    with pytest.raises(ValueError, match=match):
        factory()


def test_configs_are_frozen():
    with pytest.raises(dataclasses.FrozenInstanceError):
        WorldConfig().dt_s = 0.1  # type: ignore[misc]


def test_reset_validation():
    w = World(num_worlds=2)
    with pytest.raises(ValueError, match="seeds must have length 2"):
        w.reset(seeds=[1])
    with pytest.raises(ValueError, match="non-negative ints, got -3 at world 1"):
        w.reset(seeds=[1, -3])
    with pytest.raises(ValueError, match=r"mask must have shape \(2,\)"):
        w.reset(mask=np.ones(3, bool))


@pytest.mark.parametrize("horizon_s", [None, 6.0, 0.07])
def test_horizon_steps_of_a_config_are_its_worlds(horizon_s):
    """horizon_steps(config) is the world's episode length without building a world (the
    scenario's duration when horizon_s is None)."""
    cfg = WorldConfig(horizon_s=horizon_s)
    world = World(cfg)
    assert horizon_steps(cfg) == world.horizon_steps
    duration = world.script.duration_s if horizon_s is None else horizon_s
    assert horizon_steps(cfg) == round(duration / cfg.dt_s)
