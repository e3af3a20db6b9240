"""collect_calibration_data: single and vector envs give the same cut trajectory pairs."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import lf_env  # noqa: F401
from lf_env import FormationController
from safety_filters import SafetyFilterWrapper, VectorSafetyFilterWrapper, collect_calibration_data


@pytest.mark.parametrize("method", ["nominal", "no_filter"])
def test_vector_and_single_envs_give_the_same_pairs(method):
    policy = FormationController()
    single = SafetyFilterWrapper(gym.make("lf_env:LeaderFollower-v0", horizon_s=30.0), method)
    venv = gym.make_vec(
        "lf_env:LeaderFollower-v0", num_envs=3, vectorization_mode="vector_entry_point",
        horizon_s=30.0,
    )  # fmt: skip
    vec = VectorSafetyFilterWrapper(venv, method)
    a_true, a_est = collect_calibration_data(single, policy, 4, seed=7)
    b_true, b_est = collect_calibration_data(vec, policy, 4, seed=7)
    assert len(b_true) == 4
    for x, y, xh, yh in zip(a_true, b_true, a_est, b_est, strict=True):
        np.testing.assert_array_equal(x, y)
        np.testing.assert_array_equal(xh, yh)
    if method == "no_filter":  # unshielded runs leave the safe set: cut before that step
        from lf_env import LeaderFollowerModel

        model = LeaderFollowerModel()
        assert any(len(x) < 601 for x in a_true)
        for x in a_true:
            assert (model.barriers(x).min(-1) >= 0).all()


def test_collect_validates_its_arguments():
    env = gym.make("lf_env:LeaderFollower-v0")
    with pytest.raises(ValueError, match="episodes must be a positive int, got 0"):
        collect_calibration_data(env, FormationController(), 0)
    cam = gym.make("lf_env:LeaderFollowerCamera-v0")
    with pytest.raises(KeyError, match=r"reads info\['x_hat'\]"):
        collect_calibration_data(cam, lambda obs: np.zeros(2, np.float32), 1)


def test_a_progress_bar_changes_nothing():
    env = gym.make("lf_env:LeaderFollower-v0")
    policy = FormationController.from_config(env.unwrapped.config)
    quiet = collect_calibration_data(env, policy, 2, seed=5)
    shown = collect_calibration_data(env, policy, 2, seed=5, progress=True)
    for a, b in zip(quiet[0] + quiet[1], shown[0] + shown[1], strict=True):
        np.testing.assert_array_equal(a, b)


def test_vector_collection_is_the_same_in_every_autoreset_mode():
    import gymnasium as gym

    from lf_env import FormationController
    from lf_env.gym_env import LeaderFollowerVectorEnv
    from safety_filters import collect_calibration_data

    policy = FormationController()
    runs = {}
    for mode in ("NextStep", "SameStep"):
        env = LeaderFollowerVectorEnv(3, autoreset_mode=gym.vector.AutoresetMode(mode))
        runs[mode] = collect_calibration_data(env, policy, 3, seed=7)
    for a, b in zip(*runs.values(), strict=True):
        for x, y in zip(a, b, strict=True):
            np.testing.assert_array_equal(x, y)
