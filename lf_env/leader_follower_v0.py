"""PettingZoo environment ``leader_follower_v0``: a leader and a chain of followers.

>>> from lf_env import leader_follower_v0
>>> penv = leader_follower_v0.parallel_env(num_followers=2)   # parallel API
>>> aec = leader_follower_v0.env(num_followers=2)             # AEC API (PettingZoo converter)
>>> cam = leader_follower_v0.parallel_env(estimator="none")   # raw rendered RGB-D images

See :class:`lf_env.parallel_env.LeaderFollowerParallelEnv` for spaces, rewards and info.
"""

from __future__ import annotations

from pettingzoo.utils.conversions import parallel_to_aec, parallel_to_aec_wrapper

from lf_env.parallel_env import LeaderFollowerParallelEnv

__all__ = ["env", "parallel_env", "raw_env"]


def parallel_env(estimator: str = "surrogate", **kwargs):
    """The parallel env.

    Args:
        estimator: Where the followers' estimates come from
            (:func:`lf_env.estimation.available_estimators`): ``"surrogate"``, ``"camera"``
            or another registered name gives the estimate-vector env
            :class:`LeaderFollowerParallelEnv`; ``"none"`` gives each follower its rendered
            RGB-D images instead (:class:`lf_env.bullet.CameraParallelEnv`; imports
            pybullet), as ``LeaderFollowerCamera-v0`` does for Gymnasium.
        **kwargs: Passed to the env class (``num_followers``, ``leader_mode``, ``config``,
            ``render_mode``, world overrides; the estimate-vector env also takes
            ``estimator_kwargs``, ``max_cycles`` and ``normalize_actions``, the image env
            ``render_config`` and ``with_mask``). An unknown keyword raises TypeError.
    """
    if estimator == "none":
        from lf_env.bullet import CameraParallelEnv

        return CameraParallelEnv(**kwargs)
    return LeaderFollowerParallelEnv(estimator=estimator, **kwargs)


def raw_env(**kwargs):
    """The AEC env without PettingZoo's order-enforcing wrapper."""
    return parallel_to_aec_wrapper(parallel_env(**kwargs))


def env(**kwargs):
    """The AEC env (agents act in turn), through PettingZoo's parallel-to-AEC converter."""
    return parallel_to_aec(parallel_env(**kwargs))
