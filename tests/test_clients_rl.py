"""The RL libraries of the optional extras (``pip install 'lf-env[clients]'``, ``[rllib]``):
a short rollout of each through the shielded parallel env and the shielded vector env, the
info arriving with its values. Slow (``make bench``): the libraries take seconds to import."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

from lf_env import leader_follower_v0
from lf_env.gym_env import LeaderFollowerEnv, LeaderFollowerVectorEnv
from lf_env.marl import FollowersOnly
from safety_filters import (
    ParallelSafetyFilterWrapper,
    RiskAwareMondrianCP,
    SafetyFilterWrapper,
    VectorSafetyFilterWrapper,
)

pytestmark = [pytest.mark.slow, pytest.mark.filterwarnings("ignore")]

CP = RiskAwareMondrianCP.from_quantiles((0.1, 0.45), (0.01, 0.10, 0.45), [0.2, 0.1, 0.05], 0.12)


def _chain():
    return FollowersOnly(
        ParallelSafetyFilterWrapper(
            leader_follower_v0.parallel_env(num_followers=2), method="risk_aware", calibration=CP
        )
    )


def _vector(mode: str):
    return VectorSafetyFilterWrapper(
        LeaderFollowerVectorEnv(3, autoreset_mode=mode), method="risk_aware", calibration=CP
    )


def test_torchrl_pettingzoo_and_gym_wrappers_of_the_shielded_envs():
    pytest.importorskip("torchrl")
    from torchrl.envs import GymWrapper, PettingZooWrapper
    from torchrl.envs.utils import check_env_specs

    env = PettingZooWrapper(_chain(), use_mask=False)
    check_env_specs(env)
    td = env.rollout(20)
    info = td["next", "follower", "info"]
    assert info["shield_margin"].shape == (20, 2)
    assert float(info["shield_margin"][-1, 0]) > 0.0 and info["cost"].shape == (20, 2)
    venv = GymWrapper(_vector("Disabled"))  # the mode TorchRL prefers (it resets by mask)
    venv.auto_register_info_dict()
    check_env_specs(venv)
    td = venv.rollout(20)
    assert td["next", "shield_margin"].shape[:2] == (3, 20)
    assert float(td["next", "shield_margin"][0, -1]) > 0.0
    assert bool(td["next", "safe"][0, 0])  # a numpy bool arrives as a bool tensor
    same_step = GymWrapper(_vector("SameStep"))  # TorchRL reads final_obs itself
    check_env_specs(same_step)
    assert same_step.rollout(20)["next", "observation"].shape == (3, 20, 10)


def test_torchrl_reads_the_env_infos_by_name():
    pytest.importorskip("torchrl")
    from torchrl.envs import GymWrapper
    from torchrl.envs.gym_like import default_info_dict_reader

    env = GymWrapper(SafetyFilterWrapper(LeaderFollowerEnv(), method="nominal"))
    env.set_info_dict_reader(default_info_dict_reader(["cost", "safe", "shield_intervention"]))
    td = env.rollout(5)
    assert td["next", "cost"].shape[0] == 5 and "shield_intervention" in td["next"].keys()


def test_tianshou_vector_env_over_the_shielded_env():
    pytest.importorskip("tianshou")
    from tianshou.env import DummyVectorEnv

    def make():
        return SafetyFilterWrapper(
            LeaderFollowerEnv(normalize_actions=True), method="risk_aware", calibration=CP
        )

    venv = DummyVectorEnv([make, make])
    venv.reset(seed=0)
    for _ in range(10):
        _, _, _, _, info = venv.step(np.zeros((2, 2)))
    assert info[0]["cost"] == 0.0 and info[1]["shield_margin"] > 0.0
    # A symmetric box: what Tianshou takes max_action from.
    space = venv.action_space[0]
    assert np.all(space.low == -space.high)


def test_rllib_pettingzoo_wrapper_of_the_shielded_chain():
    pytest.importorskip("ray.rllib")
    from ray.rllib.env.wrappers.pettingzoo_env import ParallelPettingZooEnv

    env = ParallelPettingZooEnv(_chain())
    obs, infos = env.reset(seed=0)
    assert "shield_margin" in infos["follower_1"]
    for _ in range(10):
        obs, _, term, _, infos = env.step({a: np.zeros(2, np.float32) for a in obs})
    assert not term["__all__"]
    assert infos["follower_2"]["shield_margin"] > 0.0 and infos["follower_2"]["cost"] == 0.0


def test_gymnasium_sync_vector_env_of_shielded_envs_keeps_the_final_info():
    import gymnasium as gym

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        venv = gym.vector.SyncVectorEnv(
            [lambda: SafetyFilterWrapper(LeaderFollowerEnv(), method="no_filter")] * 2,
            autoreset_mode=gym.vector.AutoresetMode.SAME_STEP,
        )
    venv.reset(seed=0)
    for _ in range(50):
        _, _, term, _, infos = venv.step(np.tile([0.0, 2.5], (2, 1)))
        if term.any():
            break
    assert infos["final_info"]["cost"][0] == 1.0 and not infos["final_info"]["safe"][0]
