"""PettingZoo environment ``leader_follower_v0``: a leader and a chain of followers.

>>> from lf_env import leader_follower_v0
>>> penv = leader_follower_v0.parallel_env(num_followers=2)   # parallel API
>>> aec = leader_follower_v0.env(num_followers=2)             # AEC API (PettingZoo converter)

See :class:`lf_env.parallel_env.LeaderFollowerParallelEnv` for spaces, rewards and info.
"""

from __future__ import annotations

from pettingzoo.utils.conversions import parallel_to_aec, parallel_to_aec_wrapper

from lf_env.parallel_env import LeaderFollowerParallelEnv

__all__ = ["env", "parallel_env", "raw_env"]


def parallel_env(**kwargs) -> LeaderFollowerParallelEnv:
    """The parallel env; keyword arguments go to :class:`LeaderFollowerParallelEnv`."""
    return LeaderFollowerParallelEnv(**kwargs)


def raw_env(**kwargs):
    """The AEC env without PettingZoo's order-enforcing wrapper."""
    return parallel_to_aec_wrapper(parallel_env(**kwargs))


def env(**kwargs):
    """The AEC env (agents act in turn), through PettingZoo's parallel-to-AEC converter."""
    return parallel_to_aec(parallel_env(**kwargs))
