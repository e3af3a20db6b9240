"""PettingZoo parallel view over the batched world: a leader and a chain of followers."""

from __future__ import annotations

from typing import Any

import numpy as np
from gymnasium import spaces
from gymnasium.utils import seeding
from pettingzoo import ParallelEnv

from lf_env import checks as check
from lf_env.config import WorldConfig
from lf_env.core.actions import check_action
from lf_env.gym_env import follower_observation_space
from lf_env.views import (
    ActionScale,
    RenderModes,
    WorldView,
    agent_in_world,
    follower_info,
    make_config,
    require_reset,
    require_running,
)

__all__ = ["LEADER", "LeaderFollowerParallelEnv"]

LEADER = "leader_0"


class LeaderFollowerParallelEnv(WorldView, ParallelEnv):
    """A leader and ``num_followers`` followers in a chain on the oval race track.

    ## Description

    Follower i sees its predecessor i-1 through its camera (follower 1 sees the leader) and
    must keep formation while the true relative state stays in the perception-safe set.
    See :class:`lf_env.gym_env.LeaderFollowerEnv` for the single-follower task.

    ## Agents

    ``"leader_0"`` and ``"follower_1"`` ... ``"follower_N"``.

    ## Action Spaces

    * followers: ``Box(2,)`` [v, omega] in the follower's limits (clipped and flagged in
      info when outside; anything but two real numbers, and NaN/inf, raise ValueError
      naming the agent and the world); ``Box(-1, 1, (2,))`` with ``normalize_actions=True``
      (-1 and 1 the limits, as in :class:`~lf_env.gym_env.LeaderFollowerEnv`);
    * leader, ``leader_mode="scripted"`` (default): ``Discrete(1)``; the scripted leader has
      no choice to make, pass 0 (an int: anything else raises ValueError);
    * leader, ``leader_mode="controlled"``: ``Box(2,)`` [v, omega] in the leader's limits
      (normalised like the followers' with ``normalize_actions=True``).

    :meth:`check_action` runs the check of one agent's action (without the finiteness test
    of the Box actions), for safety-filter wrappers.

    ## Observation Spaces

    * followers: ``Box(10,)`` float32, layout :data:`lf_env.core.OBS_FIELDS` (estimate,
      validity, IMU heading, broadcast heading and control of the predecessor, setpoint);
    * leader: ``Box(6,)`` float32 ``[x, y, theta, v_cmd, omega_cmd, time_s]``: its pose, the
      command it will apply next (the script's, or its last applied when controlled) and
      the time since reset.

    ## Rewards

    Each follower: ``-(e_L^2 + e_alpha^2)`` on its true state. Leader: the followers' mean.

    ## Episode End

    All agents terminate together when any follower's true state leaves the safe set
    (``terminate_on_violation``), and truncate together at the horizon (``max_cycles``
    steps, when given). ``step()`` after
    the end, and ``step()``, ``render()`` and ``state()`` before the first ``reset()``
    raise :class:`lf_env.ResetNeeded` (a RuntimeError).

    ## Info

    Followers: the keys of :class:`~lf_env.gym_env.LeaderFollowerEnv`'s info (ground-truth
    relative state, world poses, barrier values, safe, true risk group, ``cost``, ...).
    Leader: ``pose``, ``applied_action``, ``action_clipped``, ``scripted``, ``time_s``.
    Values are numpy scalars and arrays, the same keys after ``reset()`` and every
    ``step()``.

    ## Arguments

    ``num_followers``, ``leader_mode``, ``config`` (a WorldConfig) or keyword overrides of
    its fields (an unknown keyword raises TypeError), ``max_cycles`` (the horizon in
    steps, PettingZoo's name; ``horizon_s = max_cycles * dt_s``), ``estimator`` and
    ``estimator_kwargs`` (where the followers' estimates come from, as for
    :class:`~lf_env.gym_env.LeaderFollowerEnv`), ``render_mode`` (``None``,
    ``"rgb_array"`` or ``"human"``, as for :class:`~lf_env.gym_env.LeaderFollowerEnv`),
    ``normalize_actions``. ``np_random`` is the env's generator, seeded by ``reset(seed)``
    (the world's own noise has its own counter-based streams).

    ## Version History

    * v0: initial version.
    """

    metadata = RenderModes(
        ("rgb_array", "human"), render_fps=20, name="leader_follower_v0", is_parallelizable=True
    )

    def __init__(
        self,
        num_followers: int | None = None,
        leader_mode: str = "scripted",
        config: WorldConfig | None = None,
        render_mode: str | None = None,
        estimator: Any = "surrogate",
        estimator_kwargs: dict | None = None,
        max_cycles: int | None = None,
        normalize_actions: bool = False,
        **overrides,
    ) -> None:
        if config is not None and num_followers not in (None, config.num_followers):
            raise ValueError(
                f"num_followers={num_followers!r} contradicts config.num_followers="
                f"{config.num_followers!r}; give one of them"
            )
        if num_followers is not None:
            overrides = {**overrides, "num_followers": num_followers}
        config = make_config(config, overrides)
        if max_cycles is not None:
            check.int_at_least("max_cycles", max_cycles, 1)
            if "horizon_s" in overrides:
                raise ValueError("give max_cycles (steps) or horizon_s (seconds), not both")
            config = make_config(config, {"horizon_s": max_cycles * config.dt_s})
        self.max_cycles = max_cycles
        self._scale = ActionScale(config.follower_limits, normalize_actions)
        self._leader_scale = ActionScale(config.leader_limits, normalize_actions)
        self._open(config, 1, render_mode, estimator, estimator_kwargs, leader_mode,
                   normalize_actions)  # fmt: skip
        self.metadata = {**self.metadata, "render_fps": int(round(1.0 / config.dt_s))}
        self.leader_mode = leader_mode
        self.np_random, self.np_random_seed = seeding.np_random()
        n = config.num_followers
        self.followers = [f"follower_{i + 1}" for i in range(n)]
        self.possible_agents = [LEADER, *self.followers]
        self.agents: list[str] = []
        follower_action = self._scale.space
        if leader_mode == "scripted":
            leader_action: spaces.Space = spaces.Discrete(1)
        else:
            leader_action = self._leader_scale.space
        follower_obs = follower_observation_space(config)
        # [x, y, theta, v_cmd, omega_cmd, time_s] with finite, generous bounds.
        high = np.array([1e4, 1e4, np.pi, 100.0, 100.0, 1e6], np.float32)
        low = np.array([-1e4, -1e4, -np.pi, -100.0, -100.0, 0.0], np.float32)
        # Per-agent spaces cached in instance dicts (as PettingZoo's own envs do).
        self.observation_spaces = {
            LEADER: spaces.Box(low, high, dtype=np.float32),
            **{f: follower_obs for f in self.followers},
        }
        self.action_spaces = {LEADER: leader_action, **{f: follower_action for f in self.followers}}
        self.state_space = spaces.Box(-1e4, 1e4, shape=(3 * (n + 1),), dtype=np.float32)

    @property
    def control_affine_agents(self) -> list[str]:
        """The agents ``control_affine_model`` describes (every follower): the ones a
        safety-filter wrapper shields by default."""
        return list(self.followers)

    def observation_space(self, agent: str) -> spaces.Space:
        self._check_agent(agent)
        return self.observation_spaces[agent]

    def action_space(self, agent: str) -> spaces.Space:
        self._check_agent(agent)
        return self.action_spaces[agent]

    def _check_agent(self, agent: str) -> None:
        if agent not in self.possible_agents:
            raise ValueError(f"unknown agent {agent!r}; agents are {self.possible_agents}")

    def check_action(self, agent: str, action) -> np.ndarray | int:
        """One agent's action as :meth:`step` takes it, or the ValueError it raises.

        A Box action (a follower's, the controlled leader's) comes back as a float ``[2]``
        array; NaN and inf pass (a safety filter answers them with its fallback, and
        :meth:`step` rejects them). The scripted leader's must be the int 0.

        Raises:
            ValueError: an unknown agent, or an action its space does not hold.
        """
        self._check_agent(agent)
        if agent == LEADER and self.leader_mode == "scripted":
            try:
                arr = np.asarray(action)
            except (TypeError, ValueError):
                arr = np.asarray(None)
            if arr.shape != () or arr.dtype.kind not in "iu" or arr != 0:
                raise ValueError(
                    f"action of {LEADER} in world 0 must be the int 0 (the scripted leader's "
                    f"action space is Discrete(1)), got {action!r}"
                )
            return 0
        return check_action(action, (2,), "action", agent_in_world(agent), values=False)

    def reset(self, seed: int | None = None, options: dict | None = None):
        self._snap = self.world.reset(seeds=None if seed is None else [seed])  # checks seed
        if seed is not None:
            self.np_random, self.np_random_seed = seeding.np_random(seed)
        self.agents = list(self.possible_agents)
        self._updated()
        return self._observations(), self._infos()

    def step(self, actions: dict[str, Any]):
        require_reset(self._snap, "step")
        require_running(not self.agents)
        missing = [a for a in self.agents if a not in actions]
        if missing:
            raise ValueError(f"actions missing for agents {missing}")
        unknown = [a for a in actions if a not in self.possible_agents]
        if unknown:
            raise ValueError(f"actions given for unknown agents {unknown}")
        # The types and shapes checked here, the values by the world (one check, one message).
        followers = np.stack([self.check_action(name, actions[name]) for name in self.followers])
        leader = self.check_action(LEADER, actions[LEADER])
        leader_action = None
        if self.leader_mode == "controlled":
            leader_action = self._leader_scale.physical(leader)[None]
        self._snap = s = self.world.step(self._scale.physical(followers)[None], leader_action)
        rewards = {name: float(s.reward[0, i]) for i, name in enumerate(self.followers)}
        rewards[LEADER] = float(np.mean(s.reward[0]))
        term, trunc = bool(s.terminated[0]), bool(s.truncated[0])
        terminations = {a: term for a in self.agents}
        truncations = {a: trunc for a in self.agents}
        obs, infos = self._observations(), self._infos()
        if term or trunc:
            self.agents = []
        self._updated()
        return obs, {a: rewards[a] for a in terminations}, terminations, truncations, infos

    def _observations(self) -> dict[str, np.ndarray]:
        s = self._snap
        obs = {name: s.obs[0, i].astype(np.float32) for i, name in enumerate(self.followers)}
        lead = np.concatenate([s.poses[0, 0], s.leader_command[0], s.time_s[:1]])
        obs[LEADER] = lead.astype(np.float32)
        return obs

    def _infos(self) -> dict[str, dict[str, Any]]:
        s = self._snap
        infos = {name: follower_info(s, 0, i) for i, name in enumerate(self.followers)}
        infos[LEADER] = {
            "pose": s.poses[0, 0].copy(),
            "applied_action": s.applied[0, 0].copy(),
            "action_clipped": s.leader_action_clipped[0],
            "scripted": np.bool_(self.leader_mode == "scripted"),
            "time_s": s.time_s[0],
        }
        return infos

    def state(self) -> np.ndarray:
        """World poses of all robots, flattened ``[3 (N+1)]`` float32."""
        require_reset(self._snap, "state")
        return self._snap.poses[0].reshape(-1).astype(np.float32)

    def close(self) -> None:
        self._close_window()
        self.world.close()
