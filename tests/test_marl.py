"""Multi-agent: the followers as the agents (lf_env.marl) and SuperSuit's SB3 conversion of the
shielded chain (lf_env.sb3.pettingzoo_vec_env), each follower with its own calibration."""

from __future__ import annotations

import numpy as np
import pytest

from lf_env import leader_follower_v0
from lf_env.marl import FollowersOnly
from safety_filters import ParallelSafetyFilterWrapper, RiskAwareMondrianCP


def _cal(q: float) -> RiskAwareMondrianCP:
    return RiskAwareMondrianCP.from_quantiles((0.1, 0.45), (0.01, 0.10, 0.45), [q, q, q], 0.12)


def test_followers_only_hides_the_scripted_leader():
    env = FollowersOnly(leader_follower_v0.parallel_env(num_followers=2))
    assert env.possible_agents == ["follower_1", "follower_2"]
    obs, infos = env.reset(seed=3)
    assert set(obs) == set(infos) == {"follower_1", "follower_2"} and env.agents == list(obs)
    assert env.observation_space("follower_1") == env.observation_space("follower_2")
    lone = leader_follower_v0.parallel_env(num_followers=2)
    want, _ = lone.reset(seed=3)
    np.testing.assert_array_equal(obs["follower_2"], want["follower_2"])
    act = {a: np.array([1.0, 0.0], np.float32) for a in obs}
    o, r, term, trunc, info = env.step(act)
    o_ref, r_ref, term_ref, trunc_ref, info_ref = lone.step({"leader_0": 0, **act})
    for a in obs:
        np.testing.assert_array_equal(o[a], o_ref[a])
        assert (r[a], term[a], trunc[a]) == (r_ref[a], term_ref[a], trunc_ref[a])
        np.testing.assert_array_equal(info[a]["x_true"], info_ref[a]["x_true"])
    assert "leader_0" not in r and "leader_0" not in info
    with pytest.raises(ValueError, match="the agents are"):
        env.step({"leader_0": 0})
    with pytest.raises(ValueError, match="unknown agent 'leader_0'"):
        env.action_space("leader_0")
    with pytest.raises(ValueError, match="leader is controlled"):
        FollowersOnly(leader_follower_v0.parallel_env(leader_mode="controlled"))


def test_shielded_chain_as_an_sb3_vec_env_seeds_truncates_and_learns():
    pytest.importorskip("supersuit")
    from stable_baselines3 import PPO

    from lf_env.sb3 import pettingzoo_vec_env

    cals = {"follower_1": _cal(0.05), "follower_2": _cal(0.1)}
    penv = leader_follower_v0.parallel_env(num_followers=2, horizon_s=0.5)
    shielded = ParallelSafetyFilterWrapper(penv, method="risk_aware", calibration=cals)
    venv = pettingzoo_vec_env(FollowersOnly(shielded), 3)
    assert venv.num_envs == 6
    assert venv.seed(10) == [10, 10, 11, 11, 12, 12]
    obs = venv.reset()
    lone, _ = leader_follower_v0.parallel_env(num_followers=2, horizon_s=0.5).reset(seed=12)
    np.testing.assert_array_equal(obs[5], lone["follower_2"])  # world 2 seeded with 10 + 2
    for _ in range(10):  # the horizon is 10 steps
        obs, rewards, dones, infos = venv.step(np.tile([[1.0, 0.0]], (6, 1)).astype(np.float32))
    assert dones.all() and all(i["TimeLimit.truncated"] for i in infos)
    assert all("terminal_observation" in i for i in infos)
    # Each follower's shield has its own calibration: the margins differ.
    margins = [i["shield_margin"] for i in infos[:2]]
    assert margins[0] == pytest.approx(0.05) and margins[1] == pytest.approx(0.1)
    model = PPO("MlpPolicy", venv, n_steps=8, batch_size=48, n_epochs=1, seed=0, device="cpu")
    model.learn(48)
    assert model.num_timesteps == 48


def test_pettingzoo_vec_env_checks_its_worlds():
    pytest.importorskip("supersuit")
    from lf_env.sb3 import pettingzoo_vec_env

    env = FollowersOnly(leader_follower_v0.parallel_env())
    with pytest.raises(ValueError, match="num_worlds must be an int >= 1"):
        pettingzoo_vec_env(env, 0)
