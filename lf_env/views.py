"""What the views of the world share: the Gymnasium env, the vector env, the PettingZoo env.

The configuration from ``config`` or keyword overrides, the opening of the world, the
action box, the top-view render, and the episode-order errors (:class:`ResetNeeded`).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import fields, replace
from typing import Any

import gymnasium
import numpy as np
from gymnasium import spaces

from lf_env import checks as check
from lf_env.config import RobotLimits, WorldConfig
from lf_env.core import Snapshot, World
from lf_env.model import ProvidesControlAffineModel

__all__ = ["ResetNeeded", "WorldView", "action_box", "agent_in_world", "make_config"]


class ResetNeeded(RuntimeError, gymnasium.error.ResetNeeded):
    """A call that needs a running episode came before ``reset()`` or after the episode ended.

    Both a :class:`RuntimeError` and Gymnasium's :class:`gymnasium.error.ResetNeeded` (what
    Gymnasium's order-enforcing wrapper raises), so either ``except`` catches it.
    """


def require_reset(snap: Snapshot | np.ndarray | None, call: str) -> None:
    """Raise :class:`ResetNeeded` for ``call()`` when the env was never reset."""
    if snap is None:
        raise ResetNeeded(f"call reset() before {call}()")


def require_running(ended: bool) -> None:
    """Raise :class:`ResetNeeded` for ``step()`` after the episode ended."""
    if ended:
        raise ResetNeeded(
            "the episode has ended (terminated or truncated): call reset() before step()"
        )


def make_config(config: WorldConfig | None, overrides: dict) -> WorldConfig:
    """``config`` (default: the default world) with keyword overrides of its fields."""
    if config is not None:
        check.instance_of("config", config, WorldConfig)
    base = config or WorldConfig()
    valid = {f.name for f in fields(WorldConfig)}
    unknown = set(overrides) - valid
    if unknown:
        raise ValueError(
            f"unknown configuration keys {sorted(unknown)}; expected some of {sorted(valid)}"
        )
    return replace(base, **overrides) if overrides else base


def one_follower_config(config: WorldConfig | None, overrides: dict) -> WorldConfig:
    """:func:`make_config` for the Gymnasium envs, which have one follower."""
    config = make_config(config, overrides)
    if config.num_followers != 1:
        raise ValueError(
            "LeaderFollower-v0 has one follower; got num_followers="
            f"{config.num_followers}. Use lf_env.leader_follower_v0.parallel_env for chains."
        )
    return config


def action_box(limits: RobotLimits) -> spaces.Box:
    """The ``Box(2,)`` float32 of a robot's controls [v, omega]."""
    lo, hi = np.array(limits.lower, np.float32), np.array(limits.upper, np.float32)
    return spaces.Box(lo, hi, dtype=np.float32)


def agent_in_world(agent: str) -> Callable[[tuple[int, ...]], str]:
    """``name_of`` for :func:`lf_env.core.check_action`: ``agent`` in the indexed world (0
    when the actions have no world axis)."""
    return lambda idx: f"{agent} in world {idx[0] if idx else 0}"


class WorldView(ProvidesControlAffineModel):
    """Base of the fast views: the world they view, its opening and its top-view render.

    Attributes set by :meth:`_open`: ``config``, ``render_mode``, ``world``; the view keeps
    its latest snapshot in ``_snap`` (None before the first reset).
    """

    #: The vector env renders a list (one image per world); the others one image.
    _renders_list = False
    _snap: Snapshot | None = None

    def _open(
        self,
        config: WorldConfig,
        num_worlds: int,
        render_mode: str | None,
        estimator: Any,
        estimator_kwargs: dict | None,
        leader_mode: str = "scripted",
    ) -> None:
        check.choice("render_mode", render_mode, (None, "rgb_array"))
        self.config = config
        self.render_mode = render_mode
        self.world = World(
            config, num_worlds, leader_mode, estimator=estimator, estimator_kwargs=estimator_kwargs
        )
        self._snap = None

    def render(self) -> np.ndarray | list[np.ndarray] | None:
        """The top view (:func:`lf_env.render.draw_top_view`) for ``render_mode="rgb_array"``
        (a list, one per world, from the vector env); None for ``render_mode=None``.

        Raises:
            ResetNeeded: before the first ``reset()``.
        """
        require_reset(self._snap, "render")
        if self.render_mode != "rgb_array":
            return None
        from lf_env.render import draw_top_view

        s = self._snap
        images = [
            draw_top_view(
                self.config, s.poses[b], s.safe[b], s.h[b], float(s.time_s[b]), int(s.regime[b])
            )
            for b in range(s.poses.shape[0])
        ]
        return images if self._renders_list else images[0]
