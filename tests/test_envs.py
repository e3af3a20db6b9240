"""Gymnasium, vector and PettingZoo faces: API checkers, determinism, info, bad input."""

from __future__ import annotations

import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from pettingzoo.test import api_test, parallel_api_test, parallel_seed_test

import lf_env
from lf_env import FormationController, leader_follower_v0
from lf_env.gym_env import LeaderFollowerEnv, LeaderFollowerVectorEnv

INFO_KEYS = {
    "x_true", "x_hat", "estimate_valid", "steps_since_detection", "u_pred", "pose",
    "predecessor_pose", "barriers", "h", "safe", "risk_group", "cost", "action_clipped",
    "applied_action", "setpoint", "regime", "time_s",
}  # fmt: skip


@pytest.fixture(autouse=True)
def _quiet_checker_warnings():
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=".*symmetric and normalized.*")
        warnings.filterwarnings("ignore", message=".*different observation space sizes.*")
        warnings.filterwarnings("ignore", message=".*Observations are different shapes.*")
        yield


@pytest.mark.parametrize("env_id", lf_env.ENV_IDS)
def test_gymnasium_check_env_on_every_registered_id(env_id):
    env = gym.make(f"lf_env:{env_id}")
    check_env(env.unwrapped)
    env.close()


def test_sb3_check_env():
    from stable_baselines3.common.env_checker import check_env as sb3_check_env

    sb3_check_env(LeaderFollowerEnv(), warn=False)


def test_make_and_render_top_view():
    env = gym.make("lf_env:LeaderFollower-v0", render_mode="rgb_array")
    env.reset(seed=0)
    img = env.render()
    assert img.dtype == np.uint8 and img.ndim == 3 and img.shape[2] == 3
    assert img.std() > 5  # something was drawn


def test_info_has_ground_truth_for_calibration():
    env = LeaderFollowerEnv()
    _, info = env.reset(seed=1)
    assert INFO_KEYS <= set(info)
    _, _, _, _, info = env.step(np.zeros(2, np.float32))
    assert info["barriers"].shape == (4,)
    assert info["h"] == pytest.approx(info["barriers"].min())
    assert info["cost"] == (0.0 if info["safe"] else 1.0)


def test_gym_bad_actions():
    env = LeaderFollowerEnv()
    env.reset(seed=0)
    with pytest.raises(ValueError, match=r"shape \(2,\)"):
        env.step(np.zeros(3))
    with pytest.raises(
        ValueError, match=r"non-finite action for follower_1 in world 0: \[nan, 0.0\]"
    ):
        env.step(np.array([np.nan, 0.0]))
    _, _, _, _, info = env.step(np.array([100.0, 0.0]))
    assert info["action_clipped"] and info["applied_action"][0] == env.action_space.high[0]
    with pytest.raises(ValueError, match="one follower"):
        LeaderFollowerEnv(num_followers=2)
    with pytest.raises(TypeError, match=r"unexpected keyword arguments \['dtt'\]"):
        LeaderFollowerEnv(dtt=0.1)
    with pytest.raises(ValueError, match="render_mode"):
        LeaderFollowerEnv(render_mode="ansi")


def test_gym_overrides_reach_the_world():
    env = gym.make("lf_env:LeaderFollower-v0", dt_s=0.1, horizon_s=2.0)
    env.reset(seed=0)
    steps = 0
    while True:
        steps += 1
        *_, term, trunc, _ = env.step(np.zeros(2, np.float32))
        if term or trunc:
            break
    assert steps == 20


def _gym_rollout(env, seed, steps, policy):
    obs, _ = env.reset(seed=seed)
    out = [obs]
    for _ in range(steps):
        obs, *_ = env.step(policy(obs))
        out.append(obs)
    return np.array(out)


def test_gym_determinism():
    pol = FormationController()
    a = _gym_rollout(LeaderFollowerEnv(), 4, 100, pol)
    b = _gym_rollout(LeaderFollowerEnv(), 4, 100, pol)
    np.testing.assert_array_equal(a, b)


def test_make_vec_native_and_equal_to_single_envs():
    venv = gym.make_vec(
        "lf_env:LeaderFollower-v0", num_envs=4, vectorization_mode="vector_entry_point"
    )
    assert isinstance(venv.unwrapped, LeaderFollowerVectorEnv)
    pol = FormationController()
    obs, infos = venv.reset(seed=20)
    traj = [obs]
    for _ in range(60):
        obs, *_ = venv.step(pol(obs))
        traj.append(obs)
    traj = np.array(traj)
    for b in range(4):
        single = _gym_rollout(LeaderFollowerEnv(), 20 + b, 60, pol)
        np.testing.assert_array_equal(traj[:, b], single)
    assert infos["x_true"].shape == (4, 3) and infos["_x_true"].all()


def test_vector_autoreset_next_step():
    venv = LeaderFollowerVectorEnv(num_envs=3, horizon_s=0.5)
    venv.reset(seed=0)
    done_seen = False
    for k in range(1, 13):
        obs, rew, term, trunc, info = venv.step(np.zeros((3, 2), np.float32))
        if k == 10:
            assert trunc.all()
            done_seen = True
        if k == 11:  # the step after the end resets and ignores the action
            assert not (term | trunc).any() and (rew == 0).all()
            assert (info["time_s"] == 0).all()
    assert done_seen
    with pytest.raises(ValueError, match=r"actions must have shape \(3, 2\)"):
        venv.step(np.zeros(2))


def test_vector_equals_single_across_autoreset():
    """World b keeps matching a single env through episode boundaries (autoreset)."""
    venv = LeaderFollowerVectorEnv(num_envs=2, horizon_s=0.5)
    obs, _ = venv.reset(seed=7)
    seq = [obs]
    for _ in range(25):
        obs, *_ = venv.step(np.full((2, 2), 0.2, np.float32))
        seq.append(obs)
    single = LeaderFollowerEnv(horizon_s=0.5)
    o, _ = single.reset(seed=8)
    ref = [o]
    while len(ref) < 26:
        o, _, te, tr, _ = single.step(np.full(2, 0.2, np.float32))
        ref.append(o)
        if (te or tr) and len(ref) < 26:
            o, _ = single.reset()
            ref.append(o)
    np.testing.assert_array_equal(np.array(seq)[:, 1], np.array(ref[:26]))


@pytest.mark.parametrize("num_followers", [1, 2])
def test_pettingzoo_parallel_api(num_followers):
    parallel_api_test(leader_follower_v0.parallel_env(num_followers=num_followers), num_cycles=300)


def test_pettingzoo_controlled_leader_api():
    parallel_api_test(
        leader_follower_v0.parallel_env(num_followers=2, leader_mode="controlled"), num_cycles=200
    )


def test_pettingzoo_parallel_seed_test():
    parallel_seed_test(lambda: leader_follower_v0.parallel_env(num_followers=2), num_cycles=300)


def test_pettingzoo_aec_api():
    api_test(leader_follower_v0.env(num_followers=2), num_cycles=100)


def test_pettingzoo_infos_and_errors():
    penv = leader_follower_v0.parallel_env(num_followers=2)
    obs, infos = penv.reset(seed=3)
    assert penv.agents == ["leader_0", "follower_1", "follower_2"]
    assert INFO_KEYS <= set(infos["follower_2"])
    assert infos["leader_0"]["scripted"]
    actions = {a: penv.action_space(a).sample() for a in penv.agents}
    actions["follower_2"] = np.array([np.inf, 0.0])
    with pytest.raises(ValueError, match=r"non-finite action for follower_2 in world 0: \[inf"):
        penv.step(actions)
    actions["follower_2"] = np.zeros(3)
    with pytest.raises(ValueError, match=r"follower_2 in world 0 must have shape \(2,\)"):
        penv.step(actions)
    with pytest.raises(ValueError, match="missing for agents"):
        penv.step({"leader_0": 0})
    with pytest.raises(ValueError, match="unknown agent"):
        penv.observation_space("follower_9")
    with pytest.raises(ValueError, match="contradicts"):
        leader_follower_v0.parallel_env(num_followers=3, config=lf_env.WorldConfig(num_followers=2))


def test_pettingzoo_matches_batched_world_chain():
    """The parallel env is a view of World: same seed, same follower observations."""
    pol = FormationController()
    penv = leader_follower_v0.parallel_env(num_followers=2)
    obs, _ = penv.reset(seed=5)
    world = lf_env.World(lf_env.WorldConfig(num_followers=2), num_worlds=1)
    snap = world.reset(seeds=[5])
    for _ in range(50):
        np.testing.assert_array_equal(obs["follower_2"], snap.obs[0, 1].astype(np.float32))
        acts = {f: pol(obs[f].astype(float)) for f in ("follower_1", "follower_2")}
        obs, *_ = penv.step({"leader_0": 0, **acts})
        snap = world.step(np.stack([acts["follower_1"], acts["follower_2"]])[None])


def test_formation_controller_tracks_in_low_risk_segment():
    env = LeaderFollowerEnv()
    pol = FormationController()
    obs, info = env.reset(seed=0)
    errs = []
    for _ in range(240):  # the first 12 s: the low-risk straight
        obs, _, term, _, info = env.step(pol(obs))
        assert not term
        errs.append(abs(info["x_true"][0] - info["setpoint"][0]))
    assert np.mean(errs[-60:]) < 0.1


def test_pettingzoo_image_env_through_the_factory():
    penv = leader_follower_v0.parallel_env(estimator="none", num_followers=1)
    obs, infos = penv.reset(seed=0)
    assert obs["follower_1"]["rgb"].dtype == np.uint8
    assert "x_true" in infos["follower_1"]
    penv.close()
    with pytest.raises(ValueError, match="unknown estimator 'gazebo'"):
        leader_follower_v0.parallel_env(estimator="gazebo")
