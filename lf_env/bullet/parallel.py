"""PettingZoo parallel camera environment: a leader and a chain of camera-equipped followers."""

from __future__ import annotations

from typing import Any

import numpy as np
from gymnasium import spaces
from pettingzoo import ParallelEnv

from lf_env.bullet.config import RenderConfig
from lf_env.bullet.env import (
    CameraView,
    RenderModesMetadata,
    camera_info,
    camera_observation,
    camera_observation_space,
)
from lf_env.bullet.sensor import Frame
from lf_env.config import WorldConfig
from lf_env.parallel_env import LEADER, LeaderFollowerParallelEnv

__all__ = ["CameraParallelEnv"]


class CameraParallelEnv(CameraView, ParallelEnv):
    """A leader and ``num_followers`` followers, each follower seeing its predecessor.

    ## Description

    :class:`lf_env.parallel_env.LeaderFollowerParallelEnv` (same agents, actions, rewards,
    episode ends, dynamics, scenario and seeds) with each follower's perception estimate
    replaced by the rendered RGB-D view of its camera. Follower i's camera sees robot i-1
    (follower 1 sees the red leader; follower k >= 2 sees follower k-1, whose body colour
    is the (k-1)-th of :attr:`lf_env.bullet.config.SceneConfig.follower_rgb`).

    ## Observation Spaces

    * followers: the ``Dict`` of :class:`lf_env.bullet.env.LeaderFollowerCameraEnv`
      (``rgb``, ``depth``, ``heading_imu``, ``heading_pred``, ``u_pred``, ``setpoint``, and
      ``leader_mask`` = the predecessor's segmentation with ``with_mask=True``);
    * leader: ``Box(6,)`` as in the estimate-vector env.

    ## Info

    Followers: the estimate-vector env's keys with the camera changes of
    :class:`~lf_env.bullet.env.LeaderFollowerCameraEnv` (no estimate keys: perception is
    the user's; ``camera_intrinsics``, ``camera_extrinsics``, ...). Leader: as the fast
    backend.

    ## Arguments

    ``num_followers``, ``leader_mode``, ``config`` or keyword overrides (as the fast
    backend), ``render_config`` (:class:`~lf_env.bullet.config.RenderConfig`),
    ``with_mask``, ``render_mode`` (``None``, ``"rgb_array"``: chase view behind follower
    1, or ``"human"``: pybullet GUI window).

    Seeding: ``reset(seed=s)`` seeds the core and the image noise; the same seed and
    actions give identical images.

    ## Version History

    * v0: initial version.
    """

    metadata = RenderModesMetadata(name="leader_follower_camera_v0", is_parallelizable=True)

    def __init__(
        self,
        num_followers: int | None = None,
        leader_mode: str = "scripted",
        config: WorldConfig | None = None,
        render_mode: str | None = None,
        render_config: RenderConfig | None = None,
        with_mask: bool = False,
        **overrides,
    ) -> None:
        self._open(
            lambda: LeaderFollowerParallelEnv(
                num_followers, leader_mode, config, estimator="none", **overrides
            ),
            render_mode,
            render_config,
            with_mask,
        )
        inner = self._inner
        self.leader_mode = leader_mode
        self.followers = list(inner.followers)
        self.possible_agents = list(inner.possible_agents)
        self.agents: list[str] = []
        self.state_space = inner.state_space
        follower_obs = camera_observation_space(self.config, self.render_config, self.with_mask)
        # Per-agent spaces cached in instance dicts (as PettingZoo's own envs do).
        self.observation_spaces = {
            **inner.observation_spaces,
            **{f: follower_obs for f in self.followers},
        }
        self.action_spaces = dict(inner.action_spaces)
        self._rng = np.random.default_rng()
        self.frames: list[Frame] = []

    @property
    def control_affine_agents(self) -> list[str]:
        """The followers (a safety filter needs an estimate, which this env leaves to the
        user: see :attr:`LeaderFollowerParallelEnv.control_affine_agents`)."""
        return list(self.followers)

    def observation_space(self, agent: str) -> spaces.Space:
        self._inner._check_agent(agent)
        return self.observation_spaces[agent]

    def action_space(self, agent: str) -> spaces.Space:
        self._inner._check_agent(agent)
        return self.action_spaces[agent]

    def check_action(self, agent: str, action) -> np.ndarray | int:
        """:meth:`lf_env.parallel_env.LeaderFollowerParallelEnv.check_action` (the same)."""
        return self._inner.check_action(agent, action)

    def reset(self, seed: int | None = None, options: dict | None = None):
        obs, infos = self._inner.reset(seed=seed, options=options)  # checks the seed
        if seed is not None:
            self._rng = np.random.default_rng(seed)
        self.rig.new_episode(self._rng)
        self.agents = list(self._inner.agents)
        return self._observe(obs, infos)

    def step(self, actions: dict[str, Any]):
        obs, rewards, terminations, truncations, infos = self._inner.step(actions)
        obs, infos = self._observe(obs, infos)
        self.agents = list(self._inner.agents)
        return obs, rewards, terminations, truncations, infos

    def _observe(self, obs: dict, infos: dict) -> tuple[dict, dict]:
        poses = [infos[LEADER]["pose"]] + [infos[f]["pose"] for f in self.followers]
        self._poses = np.stack(poses)
        self.frames = self.rig.capture(self._poses, self._rng, masks=self.with_mask)
        obs, infos = dict(obs), dict(infos)
        for name, frame in zip(self.followers, self.frames, strict=True):
            obs[name] = camera_observation(obs[name], frame, self.with_mask)
            infos[name] = camera_info(infos[name], self.rig, frame, self.with_mask)
        return obs, infos

    def state(self) -> np.ndarray:
        """World poses of all robots, flattened ``[3 (N+1)]`` float32."""
        return self._inner.state()
