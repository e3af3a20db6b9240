"""Gymnasium views over the batched world: one follower behind a scripted leader.

``LeaderFollowerEnv`` is a plain :class:`gymnasium.Env` (one world) and
``LeaderFollowerVectorEnv`` the native :class:`gymnasium.vector.VectorEnv` (B worlds in one
:class:`~lf_env.core.World`, no Python loop per world). Both are registered as
``LeaderFollower-v0``; ``gym.make_vec(..., vectorization_mode="vector_entry_point")`` gives
the native vector env.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from gymnasium.vector.utils import batch_space

from lf_env import checks as check
from lf_env.config import WorldConfig
from lf_env.core import OBS_DIM, OBS_INDEX
from lf_env.core.actions import check_action
from lf_env.views import (
    ActionScale,
    RenderModes,
    ResetNeeded,
    WorldView,
    agent_in_world,
    follower_info,
    follower_infos,
    one_follower_config,
    require_reset,
    require_running,
)

__all__ = [
    "LeaderFollowerEnv",
    "LeaderFollowerVectorEnv",
    "follower_observation_space",
]


def follower_observation_space(config: WorldConfig) -> spaces.Box:
    """The Box of one follower's observation vector (layout :data:`lf_env.core.OBS_FIELDS`)."""
    # Finite, generous bounds (no real estimate, speed or setpoint comes near them).
    low = np.full(OBS_DIM, -np.pi, dtype=np.float32)
    high = np.full(OBS_DIM, np.pi, dtype=np.float32)
    lim = max(abs(v) for v in (*config.leader_limits.lower, *config.leader_limits.upper))
    big = np.float32(max(10.0, 2.0 * lim))
    low[OBS_INDEX["u_pred"]], high[OBS_INDEX["u_pred"]] = -big, big
    low[OBS_INDEX["x_hat"].start], high[OBS_INDEX["x_hat"].start] = 0.0, 100.0
    low[OBS_INDEX["setpoint"].start], high[OBS_INDEX["setpoint"].start] = 0.0, 100.0
    low[OBS_INDEX["valid"]], high[OBS_INDEX["valid"]] = 0.0, 1.0
    return spaces.Box(low, high, dtype=np.float32)


class LeaderFollowerEnv(WorldView, gym.Env):
    """One follower keeps formation behind a scripted leader on an oval race track.

    ## Description

    The follower (a Jackal-size unicycle) sees the leader (a ROSbot-size unicycle) only
    through its camera's perception estimate x_hat = [L_hat, alpha_hat, phi_hat]. It must
    track the formation setpoint [L_d, alpha_d] while the true relative state x stays in the
    perception-safe set C = {D_min <= L <= D_max, |phi| <= psi_max}. The leader's script
    runs through low-, medium- and high-risk regimes (lf_env.scenarios); in the high-risk
    segment the setpoint lies beyond the FOV edge, so only a safety filter keeps the leader
    in view.

    ## Action Space

    ``Box(2,)`` float32: [v (m/s), omega (rad/s)] within the follower's limits
    (default v in [-0.5, 2.0], omega in [-2.5, 2.5]); with ``normalize_actions=True`` the
    symmetric ``Box(-1, 1, (2,))``, -1 and 1 meaning the limits (``info["applied_action"]``
    stays in m/s and rad/s). Values outside are clipped and ``info["action_clipped"]`` is
    True. Anything but two real numbers (another shape,
    strings, complex, bool, objects) and NaN/inf raise ValueError naming the agent and the
    world (``"follower_1 in world 0"``); :meth:`check_action` runs the same check without
    the finiteness test.

    ## Observation Space

    ``Box(10,)`` float32:

    | index | field        | meaning                                              |
    |-------|--------------|------------------------------------------------------|
    | 0-2   | x_hat        | estimate [L_hat (m), alpha_hat (rad), phi_hat (rad)] |
    | 3     | valid        | 1 if the leader was detected this step (else held)   |
    | 4     | heading_imu  | own IMU heading (rad)                                |
    | 5     | heading_pred | predecessor's broadcast heading (rad)                |
    | 6-7   | u_pred       | predecessor's broadcast control [v, omega]           |
    | 8-9   | setpoint     | formation setpoint [L_d (m), alpha_d (rad)]          |

    ## Rewards

    ``-(e_L^2 + e_alpha^2)`` on the TRUE state, e = x - x_d (angle wrapped).

    ## Starting State

    Leader at the start of the first straight heading +x; follower with L ~ U(1.2, 1.8),
    alpha, phi ~ U(-0.15, 0.15); the leader's speed varies by +-10 % per episode.

    ## Episode End

    Termination when the true state leaves C (``terminate_on_violation``, default on);
    truncation at the horizon (one lap of the script, about 58 s at 20 Hz by default).
    ``step()`` after the end, ``step()`` and ``render()`` before the first ``reset()``
    raise :class:`lf_env.ResetNeeded` (a RuntimeError and a
    ``gymnasium.error.ResetNeeded``).

    Seeding: ``reset(seed=s)`` takes every seed Gymnasium takes (any int >= 0); seeds of
    2**64 and more are hashed to 64 bits (:func:`lf_env.rng.seed_key`).

    ## Info

    ``x_true``, ``x_hat``, ``estimate_valid``, ``steps_since_detection``,
    ``estimate_age_s`` (age of ``x_hat``: latency, frame rate and holding),
    ``frame_time_s`` (time of the frame ``x_hat`` came from), ``u_pred`` (the
    predecessor's broadcast control as received), ``broadcast_age_steps`` (steps since
    the broadcast last arrived: 0 unless broadcast faults are on), ``pose``,
    ``predecessor_pose``, ``barriers`` [h1..h4], ``h`` (min), ``safe``, ``risk_group``
    (true Mondrian group, 0 = highest risk), ``cost`` (1 on violation), ``action_clipped``
    (the command was outside the box), ``applied_action`` (what the robot applied: the
    clipped command, rate-limited under acceleration limits), ``setpoint``, ``regime``
    (0/1/2 = low/medium/high, intended by the script), ``time_s``. Values are numpy scalars
    (``np.float64``, ``np.bool_``, ``np.int64``) and arrays, the same keys after ``reset()``
    and every ``step()`` (:data:`lf_env.views.INFO_KEYS`).

    ## Arguments

    ``config``: a :class:`~lf_env.config.WorldConfig` (``num_followers`` must be 1), or
    keyword overrides of its fields (``dt_s=0.1``, ``timing=TimingConfig(latency_s=0.1)``,
    ``terminate_on_violation=False``...); ``estimator``: where the estimate comes from,
    ``"surrogate"`` (default, the fast measurement model) or ``"camera"`` (the perception
    pipeline on rendered RGB-D frames; pybullet and torch), or any name, factory or
    instance :func:`lf_env.estimation.make_estimator` takes; ``estimator_kwargs``: passed
    to the estimator's factory (``workers=``, ``pipeline=`` for the camera);
    ``render_mode``: ``None``, ``"rgb_array"`` (top view: the robots, the FOV, the
    estimate beside the truth, and what a safety filter did) or ``"human"`` (the same in a
    window; needs pygame, ``pip install 'lf-env[render]'``, and a display);
    ``normalize_actions``: the symmetric action space above. The observation space and
    info keys are the same for every estimator. An unknown keyword raises TypeError.

    ## Version History

    * v0: initial version.
    """

    metadata = RenderModes(("rgb_array", "human"), render_fps=20)

    def __init__(
        self,
        config: WorldConfig | None = None,
        render_mode: str | None = None,
        estimator: Any = "surrogate",
        estimator_kwargs: dict | None = None,
        normalize_actions: bool = False,
        **overrides,
    ) -> None:
        config = one_follower_config(config, overrides)
        self._scale = ActionScale(config.follower_limits, normalize_actions)
        self._open(config, 1, render_mode, estimator, estimator_kwargs, "scripted",
                   normalize_actions)  # fmt: skip
        self.metadata = {**self.metadata, "render_fps": int(round(1.0 / config.dt_s))}
        self.observation_space = follower_observation_space(config)
        self.action_space = self._scale.space
        self._ended = False

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self._snap = self.world.reset(seeds=None if seed is None else [seed])
        self._ended = False
        self._updated()
        return self._obs(), follower_info(self._snap, 0, 0)

    def check_action(self, action) -> np.ndarray:
        """``action`` as a float ``[2]`` array, or the ValueError :meth:`step` raises for it
        (NaN and inf pass: a safety filter answers them with its fallback). For wrappers, so
        that they reject a wrong action with the env's own message."""
        return check_action(action, (2,), "action", agent_in_world("follower_1"), values=False)

    def step(self, action):
        require_reset(self._snap, "step")
        require_running(self._ended)
        # The type and shape checked here, the values by the world (one check, one message).
        u = self._scale.physical(self.check_action(action))
        self._snap = s = self.world.step(u[None, None])
        terminated, truncated = bool(s.terminated[0]), bool(s.truncated[0])
        self._ended = terminated or truncated
        self._updated()
        return self._obs(), float(s.reward[0, 0]), terminated, truncated, follower_info(s, 0, 0)

    def _obs(self) -> np.ndarray:
        return self._snap.obs[0, 0].astype(np.float32)

    def close(self) -> None:
        self._close_window()
        self.world.close()
        super().close()


class LeaderFollowerVectorEnv(WorldView, gym.vector.VectorEnv):
    """B copies of ``LeaderFollower-v0`` on one batched world (native vectorisation).

    Observations ``[B, 10]``, actions ``[B, 2]``, rewards/terminations/truncations ``[B]``.
    ``infos`` is a dict of arrays with a leading ``[B]`` axis under the same keys as the
    single env's info (``x_true`` ``[B, 3]``, ``safe`` ``[B]``, ...), each with Gymnasium's
    ``"_key"`` mask.

    Autoreset (``autoreset_mode``, also in ``metadata["autoreset_mode"]``), Gymnasium's
    three modes:

    * ``NEXT_STEP`` (default): the step after an episode ends resets that world (its
      action is ignored, its reward 0) and returns its first observation;
    * ``SAME_STEP``: the step that ends an episode resets that world at once and returns
      its first observation and info; the final step's observation and info are in
      ``infos["final_obs"]`` (an object array, None for the other worlds) and
      ``infos["final_info"]`` (``"_final_obs"``, ``"_final_info"``: the worlds that ended);
    * ``DISABLED``: an ended world waits for ``reset(options={"reset_mask": mask})``;
      stepping it first raises :class:`lf_env.ResetNeeded`.

    ``reset(options={"reset_mask": mask})`` resets only the worlds of ``mask`` (the
    others keep their state, observation and info) in every mode.

    Seeding: ``reset(seed=s)`` seeds world b with ``s + b``, so world b equals a single
    ``LeaderFollower-v0`` reset with seed ``s + b``, number for number.

    Actions other than real numbers of shape ``[B, 2]`` and NaN/inf in a world that steps
    raise ValueError naming the agent and the world (:meth:`check_action` without the
    finiteness test). ``step()`` and ``render()`` before the first ``reset()`` raise
    :class:`lf_env.ResetNeeded`.

    Args:
        num_envs: B, an int >= 1.
        config: World configuration (``num_followers`` must be 1) or keyword overrides.
        render_mode: ``None`` or ``"rgb_array"`` (top views of every world, as a list).
        estimator, estimator_kwargs: as for :class:`LeaderFollowerEnv` (one estimator
            serves all B worlds in one batched call).
        autoreset_mode: A :class:`gymnasium.vector.AutoresetMode` or its value
            (``"NextStep"``, ``"SameStep"``, ``"Disabled"``).
        normalize_actions: The symmetric action space of :class:`LeaderFollowerEnv`.
    """

    metadata = {
        "render_modes": ["rgb_array"],
        "autoreset_mode": gym.vector.AutoresetMode.NEXT_STEP,
    }
    _renders_list = True
    _render_modes = ("rgb_array",)

    def __init__(
        self,
        num_envs: int = 1,
        config: WorldConfig | None = None,
        render_mode: str | None = None,
        estimator: Any = "surrogate",
        estimator_kwargs: dict | None = None,
        autoreset_mode: gym.vector.AutoresetMode | str = gym.vector.AutoresetMode.NEXT_STEP,
        normalize_actions: bool = False,
        **overrides,
    ) -> None:
        self.num_envs = check.int_at_least("num_envs", num_envs, 1)
        self.autoreset_mode = _autoreset_mode(autoreset_mode)
        self.metadata = {**self.metadata, "autoreset_mode": self.autoreset_mode}
        config = one_follower_config(config, overrides)
        self._scale = ActionScale(config.follower_limits, normalize_actions)
        self._open(config, self.num_envs, render_mode, estimator, estimator_kwargs, "scripted",
                   normalize_actions)  # fmt: skip
        self.single_observation_space = follower_observation_space(config)
        self.single_action_space = self._scale.space
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self._autoreset = np.zeros(self.num_envs, dtype=bool)
        self._names = agent_in_world("follower_1")

    def reset(self, *, seed: int | list[int | None] | None = None, options: dict | None = None):
        super().reset(seed=seed if isinstance(seed, int) else None)
        if seed is None or isinstance(seed, (list, tuple, np.ndarray)):
            seeds = seed  # one per world (the world checks them)
        elif isinstance(seed, (int, np.integer)) and not isinstance(seed, (bool, np.bool_)):
            seeds = [int(seed) + b for b in range(self.num_envs)]
        else:
            raise ValueError(
                f"seed must be an int >= 0, a list of {self.num_envs} ints (or None entries), "
                f"or None; got {seed!r}"
            )
        mask = None
        if options is not None and "reset_mask" in options:
            mask = np.asarray(options["reset_mask"], dtype=bool)
        snap = self.world.reset(seeds=seeds, mask=mask)
        # The worlds outside the mask keep their snapshot (flags of their last step too).
        self._snap = snap if mask is None or self._snap is None else self._snap.where(mask, snap)
        reset = np.ones(self.num_envs, bool) if mask is None else mask
        self._autoreset = np.where(reset, False, self._autoreset)
        return self._obs(), self._infos()

    def check_action(self, actions) -> np.ndarray:
        """``actions`` as a float ``[B, 2]`` array, or the ValueError :meth:`step` raises
        for them (NaN and inf pass: a safety filter answers them with its fallback)."""
        return check_action(actions, (self.num_envs, 2), "actions", self._names, values=False)

    def step(self, actions):
        require_reset(self._snap, "step")
        arr = self._scale.physical(self.check_action(actions))
        mode = self.autoreset_mode
        if mode == gym.vector.AutoresetMode.DISABLED and self._autoreset.any():
            raise ResetNeeded(
                f"the episodes of worlds {np.flatnonzero(self._autoreset).tolist()} have ended "
                "(autoreset_mode DISABLED): reset them with reset(options={'reset_mask': mask}) "
                "before step()"
            )
        reset = self._autoreset
        self._snap = s = self.world.step(arr[:, None, :], reset_mask=reset)
        terminated = s.terminated & ~reset
        truncated = s.truncated & ~reset
        rewards = np.where(reset, 0.0, s.reward[:, 0])
        done = terminated | truncated
        if mode != gym.vector.AutoresetMode.SAME_STEP or not done.any():
            self._autoreset = done
            return self._obs(), rewards, terminated, truncated, self._infos()
        final_obs, final_info = self._obs(), self._infos(done)
        self._snap = s.where(done, self.world.reset(mask=done))
        infos = self._infos()
        infos["final_obs"] = np.full(self.num_envs, None, dtype=object)
        for b in np.flatnonzero(done):
            infos["final_obs"][b] = final_obs[b]
        infos["final_info"] = final_info
        infos["_final_obs"], infos["_final_info"] = done, done.copy()
        return self._obs(), rewards, terminated, truncated, infos

    def _obs(self) -> np.ndarray:
        return self._snap.obs[:, 0].astype(np.float32)

    def _infos(self, present: np.ndarray | None = None) -> dict[str, np.ndarray]:
        """The infos of every world, ``"_key"`` True where ``present`` (default: all)."""
        infos = follower_infos(self._snap, 0)
        mask = np.ones(self.num_envs, dtype=bool) if present is None else present
        infos.update({f"_{k}": mask for k in list(infos)})
        return infos

    def close_extras(self, **kwargs) -> None:
        self.world.close()


def _autoreset_mode(mode: Any) -> gym.vector.AutoresetMode:
    try:
        return gym.vector.AutoresetMode(mode)
    except ValueError:
        names = [m.value for m in gym.vector.AutoresetMode]
        raise ValueError(
            f"autoreset_mode must be a gymnasium.vector.AutoresetMode or one of {names}, "
            f"got {mode!r}"
        ) from None
