"""Gymnasium registration of the package's environments (run on ``import lf_env``)."""

from __future__ import annotations

import gymnasium as gym

__all__ = ["ENV_IDS", "register_envs"]

ENV_IDS = ("LeaderFollower-v0", "LeaderFollowerCamera-v0")


def register_envs() -> None:
    """Register ``LeaderFollower-v0`` and ``LeaderFollowerCamera-v0`` (idempotent).

    The camera env's module (and pybullet) is imported only when the env is made.
    """
    if "LeaderFollower-v0" not in gym.registry:
        gym.register(
            id="LeaderFollower-v0",
            entry_point="lf_env.gym_env:LeaderFollowerEnv",
            vector_entry_point="lf_env.gym_env:LeaderFollowerVectorEnv",
            disable_env_checker=False,
        )
    if "LeaderFollowerCamera-v0" not in gym.registry:
        gym.register(
            id="LeaderFollowerCamera-v0",
            entry_point="lf_env.bullet.env:LeaderFollowerCameraEnv",
            disable_env_checker=False,
        )
