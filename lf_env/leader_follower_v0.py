"""PettingZoo environment ``leader_follower_v0``: a leader and a chain of followers.

>>> from lf_env import leader_follower_v0
>>> penv = leader_follower_v0.parallel_env(num_followers=2)   # parallel API
>>> aec = leader_follower_v0.env(num_followers=2)             # AEC API (PettingZoo converter)
>>> cam = leader_follower_v0.parallel_env(backend="pybullet")  # rendered RGB-D cameras

See :class:`lf_env.parallel_env.LeaderFollowerParallelEnv` for spaces, rewards and info.
"""

from __future__ import annotations

from pettingzoo.utils.conversions import parallel_to_aec, parallel_to_aec_wrapper

from lf_env.parallel_env import LeaderFollowerParallelEnv

__all__ = ["BACKENDS", "env", "parallel_env", "raw_env"]


BACKENDS = ("fast", "pybullet")


def parallel_env(backend: str = "fast", **kwargs):
    """The parallel env.

    Args:
        backend: ``"fast"`` (the batched core with the surrogate perception,
            :class:`LeaderFollowerParallelEnv`) or ``"pybullet"`` (each follower's rendered
            RGB-D camera, :class:`lf_env.bullet.CameraParallelEnv`; imports pybullet).
        **kwargs: Passed to the env class (``num_followers``, ``leader_mode``, ``config``,
            ``render_mode``, world overrides; the camera env also takes ``render_config``
            and ``with_mask``).
    """
    if backend == "fast":
        return LeaderFollowerParallelEnv(**kwargs)
    if backend == "pybullet":
        from lf_env.bullet import CameraParallelEnv

        return CameraParallelEnv(**kwargs)
    raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}")


def raw_env(**kwargs):
    """The AEC env without PettingZoo's order-enforcing wrapper."""
    return parallel_to_aec_wrapper(parallel_env(**kwargs))


def env(**kwargs):
    """The AEC env (agents act in turn), through PettingZoo's parallel-to-AEC converter."""
    return parallel_to_aec(parallel_env(**kwargs))
