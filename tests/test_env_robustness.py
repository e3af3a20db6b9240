"""Odd but plausible inputs to every env: seeds, episode order, actions, num_envs, render,
the scripted leader's action. Each raises a ValueError or ResetNeeded that says what was
expected, or works; none is silently reinterpreted."""

from __future__ import annotations

import gc
import weakref
from decimal import Decimal

import gymnasium as gym
import numpy as np
import pytest

import lf_env
from lf_env import ResetNeeded, World, WorldConfig, leader_follower_v0, rng
from lf_env.bullet import CameraParallelEnv, LeaderFollowerCameraEnv
from lf_env.gym_env import LeaderFollowerEnv, LeaderFollowerVectorEnv
from lf_env.parallel_env import LeaderFollowerParallelEnv

BIG_SEEDS = [2**63 - 1, 2**63, 2**64 - 1, 2**64, 10**30]

#: Actions that are not two real numbers, and the message each gets.
NOT_REAL = [
    (["a", "b"], r"must hold real numbers \(int or float\) \[v, omega\].*dtype <U1"),
    (["1.0", "2.0"], r"must hold real numbers"),  # numeric strings are not cast
    (np.array([1 + 1j, 0]), r"must hold real numbers.*complex128"),
    (np.array([Decimal(1), Decimal(0)], dtype=object), r"must hold real numbers.*object"),
    (np.array([True, False]), r"must hold real numbers.*bool"),
    ({"v": 1.0, "omega": 0.0}, r"must hold real numbers"),
    (None, r"must hold real numbers"),
    ([1.0, [2.0]], r"must be \[v, omega\], real numbers of shape \(2,\)"),
    (np.zeros(3), r"must have shape \(2,\) \[v, omega\], got shape \(3,\)"),
    (np.zeros((1, 2)), r"must have shape \(2,\) \[v, omega\], got shape \(1, 2\)"),
    (0.5, r"must have shape \(2,\) \[v, omega\], got shape \(\)"),
]


def _gym_camera():
    return LeaderFollowerCameraEnv()


# ------------------------------------------------------------------------------ seeds
@pytest.mark.parametrize("seed", BIG_SEEDS)
def test_every_seed_gymnasium_accepts_works_and_is_deterministic(seed):
    a, b = LeaderFollowerEnv(), LeaderFollowerEnv()
    obs_a, _ = a.reset(seed=seed)
    obs_b, _ = b.reset(seed=seed)
    np.testing.assert_array_equal(obs_a, obs_b)
    for _ in range(5):
        step_a, step_b = a.step(np.zeros(2)), b.step(np.zeros(2))
        np.testing.assert_array_equal(step_a[0], step_b[0])
    assert not np.array_equal(obs_a, LeaderFollowerEnv().reset(seed=seed - 1)[0])


def test_big_seeds_in_the_vector_and_pettingzoo_envs():
    seed = 2**64 - 1  # world 1 gets 2**64: across the 64-bit edge
    venv = LeaderFollowerVectorEnv(num_envs=2)
    obs, _ = venv.reset(seed=seed)
    for b in range(2):
        np.testing.assert_array_equal(obs[b], LeaderFollowerEnv().reset(seed=seed + b)[0])
    penv = leader_follower_v0.parallel_env(num_followers=2)
    obs, _ = penv.reset(seed=10**30)
    again, _ = penv.reset(seed=10**30)
    np.testing.assert_array_equal(obs["follower_2"], again["follower_2"])


def test_small_seeds_keep_their_keys():
    """Seeds below 2**64 are mixed as before (the golden numbers rest on it)."""
    for seed in (0, 5, 2**31, 2**63 - 1):
        assert rng.seed_key(seed) == rng.seed_key(np.int64(seed))
    assert rng.seed_key(2**63) == rng.seed_key(np.uint64(2**63))
    assert rng.seed_key(2**64) != rng.seed_key(2**64 + 1)
    with pytest.raises(ValueError, match="seeds must be non-negative ints, got -1 at world 0"):
        World().reset(seeds=[-1])


# ---------------------------------------------------------------------- episode order
def _end_single(env):
    env.reset(seed=0)
    while True:
        *_, terminated, truncated, _ = env.step(np.zeros(2, np.float32))
        if terminated or truncated:
            return


def test_step_after_the_end_raises_in_the_gymnasium_envs():
    for env in (
        LeaderFollowerEnv(horizon_s=0.3),
        gym.make("lf_env:LeaderFollower-v0", horizon_s=0.3).unwrapped,
        LeaderFollowerCameraEnv(horizon_s=0.3),
    ):
        _end_single(env)
        with pytest.raises(ResetNeeded, match=r"episode has ended .* call reset\(\) before step"):
            env.step(np.zeros(2, np.float32))
        env.reset(seed=1)
        env.step(np.zeros(2, np.float32))  # a reset starts a new episode
        env.close()


def test_step_after_termination_raises():
    env = LeaderFollowerEnv()
    env.reset(seed=0)
    terminated = False
    for _ in range(400):  # full reverse: the leader drives out of range
        _, _, terminated, _, info = env.step(np.array([-0.5, 0.0], np.float32))
        if terminated:
            break
    assert terminated and not info["safe"]
    with pytest.raises(ResetNeeded, match="episode has ended"):
        env.step(np.zeros(2, np.float32))


@pytest.mark.parametrize("factory", [LeaderFollowerParallelEnv, CameraParallelEnv])
def test_step_after_the_end_raises_in_the_pettingzoo_envs(factory):
    env = factory(horizon_s=0.3)
    env.reset(seed=0)
    while env.agents:
        env.step({"leader_0": 0, "follower_1": np.zeros(2, np.float32)})
    with pytest.raises(ResetNeeded, match="episode has ended"):
        env.step({"leader_0": 0, "follower_1": np.zeros(2, np.float32)})
    env.close()


ALL_ENVS = {
    "gym": LeaderFollowerEnv,
    "vector": lambda **kw: LeaderFollowerVectorEnv(num_envs=2, **kw),
    "parallel": LeaderFollowerParallelEnv,
    "camera": LeaderFollowerCameraEnv,
    "camera_parallel": CameraParallelEnv,
}


@pytest.mark.parametrize("name", sorted(ALL_ENVS))
def test_render_and_step_before_reset_raise_the_same_error_in_every_env(name):
    env = ALL_ENVS[name](render_mode="rgb_array")
    with pytest.raises(ResetNeeded, match=r"call reset\(\) before render\(\)"):
        env.render()
    with pytest.raises(ResetNeeded, match=r"call reset\(\) before step\(\)"):
        env.step({} if "parallel" in name else np.zeros((2, 2) if name == "vector" else 2))
    # ResetNeeded is both a RuntimeError and Gymnasium's ResetNeeded
    with pytest.raises(RuntimeError):
        env.render()
    with pytest.raises(gym.error.ResetNeeded):
        env.render()
    env.reset(seed=0)
    frame = env.render()
    frames = frame if isinstance(frame, list) else [frame]
    assert all(f.dtype == np.uint8 and f.ndim == 3 for f in frames)
    env.close()
    quiet = ALL_ENVS[name]()
    quiet.reset(seed=0)
    assert quiet.render() is None  # render_mode=None: nothing to render, after a reset
    quiet.close()


def test_state_before_reset_raises():
    with pytest.raises(ResetNeeded, match=r"call reset\(\) before state\(\)"):
        LeaderFollowerParallelEnv().state()


# ---------------------------------------------------------------------------- actions
@pytest.mark.parametrize(("action", "match"), NOT_REAL)
def test_single_env_rejects_what_is_not_two_real_numbers(action, match):
    env = LeaderFollowerEnv()
    env.reset(seed=0)
    with pytest.raises(ValueError, match=r"action of follower_1 in world 0 " + match):
        env.step(action)
    with pytest.raises(ValueError, match=r"action of follower_1 in world 0 " + match):
        env.check_action(action)
    env.step(np.zeros(2, np.float32))  # nothing was stepped by the rejected actions


@pytest.mark.parametrize(("action", "match"), NOT_REAL[:6])
def test_pettingzoo_env_rejects_what_is_not_two_real_numbers(action, match):
    penv = leader_follower_v0.parallel_env(num_followers=2, leader_mode="controlled")
    penv.reset(seed=0)
    ok = np.zeros(2, np.float32)
    with pytest.raises(ValueError, match=r"action of follower_2 in world 0 " + match):
        penv.step({"leader_0": ok, "follower_1": ok, "follower_2": action})
    with pytest.raises(ValueError, match=r"action of leader_0 in world 0 " + match):
        penv.step({"leader_0": action, "follower_1": ok, "follower_2": ok})
    with pytest.raises(ValueError, match=r"non-finite action for leader_0 in world 0"):
        penv.step({"leader_0": np.array([np.nan, 0.0]), "follower_1": ok, "follower_2": ok})


def test_vector_env_rejects_wrong_actions_naming_the_world():
    venv = LeaderFollowerVectorEnv(num_envs=3)
    venv.reset(seed=0)
    with pytest.raises(ValueError, match=r"actions must have shape \(3, 2\).*got shape \(6,\)"):
        venv.step(np.zeros(6))  # never reshaped into worlds
    with pytest.raises(ValueError, match=r"action of follower_1 in world 0 must have shape \(2,"):
        venv.step(np.zeros((3, 3)))
    bad = [[0.0, 0.0], [0.0, 0.0], ["x", 0.0]]
    with pytest.raises(ValueError, match=r"action of follower_1 in world 2 must hold real"):
        venv.step(bad)
    actions = np.zeros((3, 2))
    actions[1, 1] = np.inf
    with pytest.raises(ValueError, match=r"non-finite action for follower_1 in world 1: \[0.0"):
        venv.step(actions)


def test_world_names_the_agent_of_a_ragged_or_non_numeric_action():
    world = World(WorldConfig(num_followers=2), num_worlds=2)
    world.reset(seeds=[0, 1])
    ok = [0.0, 0.0]
    with pytest.raises(ValueError, match=r"action of follower_2 in world 1 must have shape \(2,"):
        world.step([[ok, ok], [ok, [0.0]]])
    with pytest.raises(ValueError, match=r"action of follower_1 in world 1 must hold real"):
        world.step([[ok, ok], [[1j, 0.0], ok]])
    with pytest.raises(ValueError, match=r"follower_actions must have shape \(2, 2, 2\)"):
        world.step([ok, ok])
    with pytest.raises(ValueError, match=r"follower_actions must have shape \(2, 2, 2\)"):
        world.step("fast")


@pytest.mark.parametrize("action", [0.7, 0.0, 1, -1, "0", True, [0], np.array([0]), None])
def test_the_scripted_leaders_action_is_checked_not_cast(action):
    penv = LeaderFollowerParallelEnv()
    penv.reset(seed=0)
    with pytest.raises(ValueError, match=r"action of leader_0 in world 0 must be the int 0"):
        penv.step({"leader_0": action, "follower_1": np.zeros(2, np.float32)})
    for zero in (0, np.int64(0), np.array(0)):
        penv.step({"leader_0": zero, "follower_1": np.zeros(2, np.float32)})


# --------------------------------------------------------------------------- num_envs
@pytest.mark.parametrize("num_envs", [0, -2, 2.5, True, "4", None])
def test_num_envs_must_be_a_positive_int(num_envs):
    with pytest.raises(ValueError, match=rf"num_envs must be an int >= 1, got {num_envs!r}"):
        LeaderFollowerVectorEnv(num_envs=num_envs)
    with pytest.raises(ValueError, match="num_envs must be an int >= 1"):
        gym.make_vec(
            "lf_env:LeaderFollower-v0", num_envs=num_envs, vectorization_mode="vector_entry_point"
        )


def test_num_envs_takes_numpy_ints():
    assert LeaderFollowerVectorEnv(num_envs=np.int64(2)).num_envs == 2


# ------------------------------------------------------------------ per-agent spaces
@pytest.mark.parametrize("name", sorted(ALL_ENVS))
def test_deleting_an_env_frees_it(name):
    env = ALL_ENVS[name]()
    env.reset(seed=0)
    if "parallel" in name:  # the per-agent spaces are what a cache would keep alive
        for agent in env.possible_agents:
            env.observation_space(agent)
            env.action_space(agent)
        assert env.observation_space("follower_1") is env.observation_spaces["follower_1"]
    env.close()
    ref = weakref.ref(env)
    del env
    gc.collect()
    assert ref() is None


def test_unknown_agents_raise_in_the_space_getters():
    for env in (LeaderFollowerParallelEnv(), CameraParallelEnv()):
        with pytest.raises(ValueError, match=r"unknown agent 'follower_9'; agents are"):
            env.observation_space("follower_9")
        with pytest.raises(ValueError, match=r"unknown agent 'follower_9'"):
            env.action_space("follower_9")
        env.close()


def test_camera_render_modes_are_read_when_an_env_is_made(monkeypatch):
    from lf_env.bullet import env as camera_module
    from lf_env.bullet import scene

    monkeypatch.setattr(scene, "display_available", lambda: False)
    assert LeaderFollowerCameraEnv.metadata["render_modes"] == ["rgb_array"]
    headless = LeaderFollowerCameraEnv()
    monkeypatch.setattr(scene, "display_available", lambda: True)
    assert camera_module.render_modes() == ["rgb_array", "human"]
    assert CameraParallelEnv.metadata["render_modes"] == ["rgb_array", "human"]
    # an env keeps the modes of the moment it was made
    assert headless.metadata["render_modes"] == ["rgb_array"]
    assert headless.metadata["render_fps"] == 20
    headless.close()


def test_lf_env_exports_reset_needed():
    assert lf_env.ResetNeeded is ResetNeeded and "ResetNeeded" in lf_env.__all__


@pytest.mark.parametrize("seed", [3.0, "3", True, np.bool_(False)])
def test_the_vector_env_says_what_a_seed_must_be(seed):
    with pytest.raises(ValueError, match=r"seed must be an int >= 0, a list of 2 ints"):
        LeaderFollowerVectorEnv(num_envs=2).reset(seed=seed)


def test_seeds_are_checked_before_anything_uses_them():
    with pytest.raises(ValueError, match=r"seeds must be non-negative ints, got -1 at world 0"):
        CameraParallelEnv().reset(seed=-1)  # not numpy's error from the image-noise rng
    with pytest.raises(ValueError, match=r"seeds must be non-negative ints, got 2.0 at world 0"):
        LeaderFollowerParallelEnv().reset(seed=2.0)
    with pytest.raises(ValueError, match=r"num_followers must be an int >= 1, got True"):
        LeaderFollowerParallelEnv(num_followers=True)
