"""What the views of the world share: the Gymnasium env, the vector env, the PettingZoo env.

The configuration from ``config`` or keyword overrides, the opening of the world, the
action box (physical or normalised), the top-view render with what a shield shows on it,
and the episode-order errors (:class:`ResetNeeded`).
"""

from __future__ import annotations

import functools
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

__all__ = [
    "INFO_KEYS",
    "ActionScale",
    "RenderModes",
    "ResetNeeded",
    "WorldView",
    "action_box",
    "agent_in_world",
    "follower_info",
    "follower_infos",
    "make_config",
]

#: The keys of a follower's info (:func:`follower_infos`), in every env after every reset
#: and step (what :attr:`WorldView.info_keys` declares to wrappers).
INFO_KEYS = (
    "x_true", "x_hat", "estimate_valid", "steps_since_detection", "estimate_age_s",
    "frame_time_s", "broadcast_age_steps", "u_pred", "pose", "predecessor_pose", "barriers",
    "h", "safe", "risk_group", "cost", "action_clipped", "applied_action", "setpoint", "regime",
    "time_s",
)  # fmt: skip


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
    """``config`` (default: the default world) with keyword overrides of its fields.

    Raises:
        TypeError: an override that is no field of :class:`WorldConfig` (an unexpected
            keyword argument, as Python and Gymnasium say).
    """
    if config is not None:
        check.instance_of("config", config, WorldConfig)
    base = config or WorldConfig()
    valid = {f.name for f in fields(WorldConfig)}
    unknown = set(overrides) - valid
    if unknown:
        raise TypeError(
            f"unexpected keyword arguments {sorted(unknown)}: no such configuration keys; "
            f"expected some of {sorted(valid)}"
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


class ActionScale:
    """A robot's action space, physical or normalised, and the map to physical controls.

    With ``normalize=True`` the space is the symmetric ``Box(-1, 1, (2,))`` and an action a
    means the control ``lo + (a + 1) (hi - lo) / 2`` of the box [lo, hi] (so -1 and 1 are
    the box's corners); otherwise the space is the box itself and the map is the identity.

    Args:
        limits: The robot's limits (its box).
        normalize: Offer the normalised space.
    """

    def __init__(self, limits: RobotLimits, normalize: bool) -> None:
        self.normalize = check.flag("normalize_actions", normalize)
        self.low = np.asarray(limits.lower, dtype=float)
        self.high = np.asarray(limits.upper, dtype=float)
        if self.normalize:
            self.space = spaces.Box(-1.0, 1.0, (2,), dtype=np.float32)
        else:
            self.space = action_box(limits)

    def physical(self, action: np.ndarray) -> np.ndarray:
        """Controls ``[..., 2]`` in m/s and rad/s of actions ``[..., 2]`` of :attr:`space`."""
        if not self.normalize:
            return action
        return self.low + (action + 1.0) * (0.5 * (self.high - self.low))


def _agent_in_world(agent: str, idx: tuple[int, ...]) -> str:
    return f"{agent} in world {idx[0] if idx else 0}"


def agent_in_world(agent: str) -> Callable[[tuple[int, ...]], str]:
    """``name_of`` for :func:`lf_env.core.check_action`: ``agent`` in the indexed world (0
    when the actions have no world axis). Picklable, as the envs that hold it are."""
    return functools.partial(_agent_in_world, agent)


def follower_infos(snap: Snapshot, i: int) -> dict[str, np.ndarray]:
    """Follower ``i``'s info of every world, each entry with a leading ``[B]`` axis (views)."""
    return {
        "x_true": snap.x_true[:, i],
        "x_hat": snap.x_hat[:, i],
        "estimate_valid": snap.detected[:, i],
        "steps_since_detection": snap.steps_since_detection[:, i],
        "estimate_age_s": snap.estimate_age_s[:, i],
        "frame_time_s": snap.frame_time_s[:, i],
        "broadcast_age_steps": snap.broadcast_age_steps[:, i],
        "u_pred": snap.u_pred[:, i],
        "pose": snap.poses[:, i + 1],
        "predecessor_pose": snap.poses[:, i],
        "barriers": snap.barriers[:, i],
        "h": snap.h[:, i],
        "safe": snap.safe[:, i],
        "risk_group": snap.risk_group[:, i],
        "cost": snap.cost[:, i],
        "action_clipped": snap.action_clipped[:, i],
        "applied_action": snap.applied[:, i + 1],
        "setpoint": snap.setpoint,
        "regime": snap.regime,
        "time_s": snap.time_s,
    }


def follower_info(snap: Snapshot, b: int, i: int) -> dict[str, Any]:
    """Follower ``i``'s info in world ``b``: numpy scalars and array copies (keys: the env
    docstring's Info), so that clients that convert info to tensors read their dtypes."""
    infos = follower_infos(snap, i)
    return {k: v[b] if v.ndim == 1 else v[b].copy() for k, v in infos.items()}


class RenderModes:
    """A view class's ``metadata``, made when it is read: ``"human"`` is declared only where
    its window can open (:func:`lf_env.render.window_available`), so that checkers that try
    every declared mode pass on headless machines. An env keeps the metadata it was made
    with.

    Args:
        modes: The render modes, ``"human"`` among them.
        **fixed: The other metadata entries.
    """

    def __init__(self, modes: tuple[str, ...], **fixed: Any) -> None:
        self.modes = modes
        self.fixed = fixed

    def __get__(self, obj: Any, owner: type) -> dict[str, Any]:
        from lf_env.render import window_available

        human = window_available()
        modes = [m for m in self.modes if m != "human" or human]
        return {"render_modes": modes, **self.fixed}


class WorldView(ProvidesControlAffineModel):
    """Base of the fast views: the world they view, its opening and its top-view render.

    Attributes set by :meth:`_open`: ``config``, ``render_mode``, ``world``,
    ``normalize_actions``; the view keeps its latest snapshot in ``_snap`` (None before the
    first reset).
    """

    #: The vector env renders a list (one image per world); the others one image.
    _renders_list = False
    #: Render modes besides None.
    _render_modes: tuple[str, ...] = ("rgb_array", "human")
    _snap: Snapshot | None = None

    def _open(
        self,
        config: WorldConfig,
        num_worlds: int,
        render_mode: str | None,
        estimator: Any,
        estimator_kwargs: dict | None,
        leader_mode: str = "scripted",
        normalize_actions: bool = False,
    ) -> None:
        check.choice("render_mode", render_mode, (None, *self._render_modes))
        self.config = config
        self.render_mode = render_mode
        self.normalize_actions = check.flag("normalize_actions", normalize_actions)
        self._window = None
        if render_mode == "human":
            from lf_env.render import HumanWindow

            self._window = HumanWindow(f"lf-env: {type(self).__name__}")
        self.world = World(
            config, num_worlds, leader_mode, estimator=estimator, estimator_kwargs=estimator_kwargs
        )
        self._snap = None
        self._shield_overlay: dict[str, dict[str, Any]] = {}

    @property
    def info_keys(self) -> tuple[str, ...]:
        """The keys of a follower's info, after every reset and step (the Info section)."""
        return INFO_KEYS

    def show_shield(self, agent: str, overlay: dict[str, Any] | None) -> None:
        """What a safety filter did for ``agent``, drawn on the next rendered frames.

        Args:
            agent: The follower (``"follower_1"`` ...).
            overlay: None (draw nothing), or arrays with a leading world axis ``[B]``:
                ``tightening`` ``[B, 4]`` how much each barrier h1..h4 is tightened (L_l
                q_l, the FOV and range drawn shrunk by it), ``u_nom`` and ``action``
                ``[B, 2]`` the nominal and the executed control (m/s, rad/s; drawn as
                their 1 s paths where they differ), and ``label``, one string per world
                (e.g. the fallback that acted; "" for none).
        """
        if overlay is None:
            self._shield_overlay.pop(agent, None)
        else:
            self._shield_overlay[agent] = overlay

    def render(self) -> np.ndarray | list[np.ndarray] | None:
        """The top view (:func:`lf_env.render.draw_top_view`) for ``render_mode="rgb_array"``
        (a list, one per world, from the vector env); None for ``render_mode=None`` and for
        ``"human"``, whose window :meth:`reset` and :meth:`step` update.

        Raises:
            ResetNeeded: before the first ``reset()``.
        """
        require_reset(self._snap, "render")
        if self.render_mode == "rgb_array":
            images = [self._frame(b) for b in range(self._snap.poses.shape[0])]
            return images if self._renders_list else images[0]
        if self.render_mode == "human":
            self._window.show(self._frame(0), self.metadata.get("render_fps", 20))
        return None

    def _frame(self, b: int) -> np.ndarray:
        """World ``b``'s top view with the estimates and the shields' overlays."""
        from lf_env.render import draw_top_view

        s = self._snap
        n = s.x_hat.shape[1]
        shields = [None] * n
        for i in range(n):
            overlay = self._shield_overlay.get(f"follower_{i + 1}")
            if overlay is not None:
                shields[i] = {k: v[b] for k, v in overlay.items()}
        return draw_top_view(
            self.config, s.poses[b], s.safe[b], s.h[b], float(s.time_s[b]), int(s.regime[b]),
            x_hat=s.x_hat[b], shields=shields,
        )  # fmt: skip

    def _updated(self) -> None:
        """After a reset or step: the human window shows the new frame."""
        if self.render_mode == "human":
            self.render()

    def _close_window(self) -> None:
        if self._window is not None:
            self._window.close()
            self._window = None
