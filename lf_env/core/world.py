""":class:`World`, B batched leader-follower worlds stepped at once."""

from __future__ import annotations

from typing import Any

import numpy as np

from lf_env import checks as check
from lf_env import rng
from lf_env.config import RobotLimits, WorldConfig, world_fingerprint
from lf_env.core.actions import check_action, follower_name
from lf_env.core.observation import OBS_DIM, OBS_INDEX, Snapshot
from lf_env.dynamics import integrate_unicycle
from lf_env.estimation import Estimate, Estimator, GroundTruth, make_estimator
from lf_env.geometry import follower_pose_from_relative, relative_state, wrap_angle
from lf_env.safe_set import barriers_and_min, risk_group
from lf_env.scenarios import Script

# The world's own states are finite by construction (validated actions, exact arcs), so the
# hot path skips the math functions' value checks (check_values=False).

__all__ = ["World"]

# The world's per-world state, first axis the world (what World.keep subsets), and the
# broadcast rings, second axis the world.
_ROW_STATE = (
    "_world_key", "_episode", "_ep_key", "_poses", "_applied", "_speed", "_step", "_plan",
    "_setpoint", "_regime", "_x", "_u_pred", "_bc_h", "_bc_age", "_bc_lost",
)  # fmt: skip
_RING_STATE = ("_bc_ring_u", "_bc_ring_h")


class World:
    """B batched leader-follower worlds.

    Args:
        config: The world's configuration.
        num_worlds: B.
        leader_mode: ``"scripted"`` (the scenario drives the leader) or ``"controlled"``
            (the caller passes the leader's action to :meth:`step`).
        estimator: Where the followers' estimates come from (:mod:`lf_env.estimation`): a
            name (``"surrogate"``, the default; ``"camera"`` with the perception package;
            ``"none"``), a factory ``(config, num_worlds, **kwargs) -> Estimator`` or an
            estimator instance built for ``num_worlds`` worlds.
        estimator_kwargs: Keyword arguments for the estimator's factory.
    """

    def __init__(
        self,
        config: WorldConfig | None = None,
        num_worlds: int = 1,
        leader_mode: str = "scripted",
        estimator: str | Estimator | object = "surrogate",
        estimator_kwargs: dict | None = None,
    ) -> None:
        if config is not None and not isinstance(config, WorldConfig):
            raise ValueError(f"config must be a WorldConfig, got {type(config).__name__}")
        self.config = config or WorldConfig()
        self.num_worlds = check.int_at_least("num_worlds", num_worlds, 1)
        check.choice("leader_mode", leader_mode, ("scripted", "controlled"))
        self.leader_mode = leader_mode
        self.script = Script(self.config.scenario)
        cfg = self.config
        horizon_s = cfg.horizon_s if cfg.horizon_s is not None else self.script.duration_s
        self.horizon_steps = max(1, int(round(horizon_s / cfg.dt_s)))
        self._thresholds = np.asarray(cfg.risk_thresholds, dtype=float)
        self._f_lo = np.asarray(cfg.follower_limits.lower)
        self._f_hi = np.asarray(cfg.follower_limits.upper)
        self._l_lo = np.asarray(cfg.leader_limits.lower)
        self._l_hi = np.asarray(cfg.leader_limits.upper)
        self._f_rate = _rate_limit(cfg.follower_limits, cfg.dt_s)
        self._l_rate = _rate_limit(cfg.leader_limits, cfg.dt_s)

        b, n = self.num_worlds, cfg.num_followers
        self._world_key = rng.seed_key(np.arange(b, dtype=np.int64))
        self._seeds: list[int | None] = [None] * b
        self._episode = np.zeros(b, dtype=np.int64)
        self._ep_key = rng.episode_key(self._world_key, self._episode)
        self._poses = np.zeros((b, n + 1, 3))
        self._applied = np.zeros((b, n + 1, 2))
        self._speed = np.ones(b)
        self._step = np.zeros(b, dtype=np.int64)
        self._seeded = False
        self._plan = np.zeros((b, 2))
        self._setpoint = np.zeros((b, 2))
        self._regime = np.zeros(b, dtype=np.int64)
        self._x = np.zeros((b, n, 3))
        # The predecessor's broadcast (lf_env.config.FaultConfig: delay and loss).
        self._bc_delay = cfg.faults.broadcast_delay_steps(cfg.dt_s)
        self._bc_loss = cfg.faults.broadcast_loss_rate > 0
        self._bc_ring_u = np.zeros((self._bc_delay + 1, b, n, 2))
        self._bc_ring_h = np.zeros((self._bc_delay + 1, b, n))
        self._u_pred = np.zeros((b, n, 2))
        self._bc_h = np.zeros((b, n))
        self._bc_age = np.zeros((b, n), dtype=np.int64)
        self._bc_lost = np.zeros((b, n), dtype=bool)
        self.estimator: Estimator = make_estimator(
            estimator, self.config, self.num_worlds, **(estimator_kwargs or {})
        )

    # ------------------------------------------------------------------ reset
    @property
    def num_followers(self) -> int:
        """N, the followers in each world's chain."""
        return self.config.num_followers

    @property
    def seeds(self) -> list[int | None]:
        """Each world's seed (None before its first reset)."""
        return list(self._seeds)

    @property
    def world_fingerprint(self) -> dict[str, Any]:
        """The fingerprint of this world (:func:`lf_env.config.world_fingerprint`): its
        estimator's own (``estimator.world_fingerprint()``), else the config with the
        estimator's class as its name and every sensor field."""
        own = getattr(self.estimator, "world_fingerprint", None)
        if callable(own):
            return own()
        kind = type(self.estimator)
        return world_fingerprint(self.config, f"{kind.__module__}:{kind.__qualname__}")

    @property
    def speed_scale(self) -> np.ndarray:
        """``[B]`` each world's leader speed factor in its current episode (the scenario's
        speed jitter): the script's times scale by it (:meth:`lf_env.scenarios.Script.lookup`
        at ``(step * dt_s, speed_scale)`` gives each world's setpoint and regime)."""
        return self._speed.copy()

    def close(self) -> None:
        """Release the estimator's resources (render processes of the camera estimator)."""
        self.estimator.close()

    def reset(
        self, seeds: np.ndarray | list[int | None] | None = None, mask: np.ndarray | None = None
    ) -> Snapshot:
        """Start new episodes in the worlds selected by ``mask``.

        Args:
            seeds: ``[B]`` non-negative ints (or None entries) re-seeding each world; a world
                given no seed starts its next episode from its current seed. On the first
                reset with no seed, seeds are drawn from the OS's entropy.
            mask: ``[B]`` bool, the worlds to reset (default all). Others are untouched.

        Returns:
            The snapshot of all B worlds (the untouched ones as they were).
        """
        b = self.num_worlds
        mask = np.ones(b, dtype=bool) if mask is None else np.asarray(mask, dtype=bool)
        if mask.shape != (b,):
            raise ValueError(f"mask must have shape ({b},), got {mask.shape}")
        new_seeds = self._init_episodes(mask, seeds)
        none = np.zeros(b, dtype=bool)
        truth = self._truth(reset_mask=mask, advance=np.zeros(b, dtype=bool))
        est = self.estimator.reset(truth, new_seeds, mask)
        return self._observe(truth, est, np.zeros((b, self.num_followers), dtype=bool), none, mask)

    def _init_episodes(self, mask: np.ndarray, seeds) -> list[int | None]:
        """New episodes in the worlds of ``mask``; returns each world's new seed or None."""
        b, n, cfg = self.num_worlds, self.num_followers, self.config
        reseed = np.zeros(b, dtype=bool)
        new_seeds: list[int | None] = [None] * b
        if seeds is None and not self._seeded:
            entropy = np.random.SeedSequence().generate_state(2, dtype=np.uint32)
            base = int(entropy[0]) * (1 << 20) + int(entropy[1] % (1 << 20))
            seeds = [base + i for i in range(b)]
        if seeds is not None:
            seeds = [seeds] if np.isscalar(seeds) else list(seeds)
            if len(seeds) != b:
                raise ValueError(f"seeds must have length {b}, got {len(seeds)}")
            for i, s in enumerate(seeds):
                if s is None or not mask[i]:
                    continue
                if not isinstance(s, (int, np.integer)) or isinstance(s, bool) or s < 0:
                    raise ValueError(f"seeds must be non-negative ints, got {s!r} at world {i}")
                self._world_key[i] = rng.seed_key(s)
                self._seeds[i] = new_seeds[i] = int(s)
                reseed[i] = True
        self._seeded = True
        self._episode = np.where(reseed, 0, np.where(mask, self._episode + 1, self._episode))
        self._ep_key = np.where(mask, rng.episode_key(self._world_key, self._episode), self._ep_key)
        key = self._ep_key[mask]
        m = key.shape[0]
        if m == 0:
            return new_seeds
        zero = np.zeros(m, dtype=np.uint64)
        u = rng.uniform(key, zero, rng.STREAM_INIT, 3 * n + 1)
        sc = cfg.scenario

        def span(lo_hi, draw):
            return lo_hi[0] + (lo_hi[1] - lo_hi[0]) * draw

        x0 = np.stack(
            [
                span(sc.init_l_range_m, u[:, 0:n]),
                span(sc.init_alpha_range_rad, u[:, n : 2 * n]),
                span(sc.init_phi_range_rad, u[:, 2 * n : 3 * n]),
            ],
            axis=-1,
        )
        poses = np.zeros((m, n + 1, 3))
        for i in range(n):
            poses[:, i + 1] = follower_pose_from_relative(
                poses[:, i], x0[:, i], cfg.camera.offset_m, check_values=False
            )
        self._poses[mask] = poses
        self._speed[mask] = 1.0 + sc.speed_jitter * (2.0 * u[:, 3 * n] - 1.0)
        self._applied[mask] = 0.0
        self._step[mask] = 0
        return new_seeds

    def keep(self, rows: np.ndarray | list[int]) -> bool:
        """Keep only the worlds ``rows``: the batch shrinks to them, in that order.

        Every per-world array of the world and of its estimator is subset. A kept world goes
        on exactly as it would have in the whole batch: its random streams are keyed by its
        own seed and episode (:mod:`lf_env.rng`), so its snapshots are the same, bit for bit.
        An estimator that cannot drop worlds (without a ``keep`` method, see
        :class:`~lf_env.estimation.Estimator`) leaves the world as it is: it then keeps
        stepping every world, and this returns False.

        Args:
            rows: ``[k]`` strictly increasing indices of the worlds to keep, ``k >= 1``.

        Returns:
            True if the batch now holds the worlds ``rows`` only (``num_worlds == k``);
            False if the estimator cannot drop worlds (nothing changed).

        Raises:
            ValueError: ``rows`` is not a non-empty, strictly increasing sequence of ints in
                ``0..B-1``.
        """
        rows = check.row_selection("rows", rows, self.num_worlds)
        keep_estimator = getattr(self.estimator, "keep", None)
        if not callable(keep_estimator):
            return False
        keep_estimator(rows)
        for name in _ROW_STATE:
            setattr(self, name, getattr(self, name)[rows])
        for name in _RING_STATE:  # [slots, B, ...]
            setattr(self, name, getattr(self, name)[:, rows])
        self._seeds = [self._seeds[r] for r in rows.tolist()]
        self.num_worlds = int(rows.size)
        return True

    # ------------------------------------------------------------------- step
    def step(
        self,
        follower_actions: np.ndarray,
        leader_action: np.ndarray | None = None,
        reset_mask: np.ndarray | None = None,
        need: np.ndarray | None = None,
    ) -> Snapshot:
        """Advance every world by one control step.

        Args:
            follower_actions: ``[B, N, 2]`` follower controls [v, omega]. Values outside the
                robot's box are clipped (and flagged in the snapshot).
            leader_action: ``[B, 2]`` leader controls, required iff ``leader_mode`` is
                ``"controlled"``.
            reset_mask: ``[B]`` bool: worlds that start a new episode instead of stepping
                (their actions are ignored; used for the vector env's autoreset).
            need: ``[B]`` bool: worlds whose estimate matters (default all); the estimator
                may skip measuring the others (used by lf-bench for finished trials).

        Returns:
            The snapshot after the step.

        Raises:
            ValueError: on actions that are not real numbers of these shapes, or NaN/inf in a
                world that steps, naming the agent and the world.
        """
        b, n, cfg = self.num_worlds, self.num_followers, self.config
        reset = np.zeros(b, dtype=bool) if reset_mask is None else np.asarray(reset_mask, bool)
        act = check_action(
            follower_actions, (b, n, 2), "follower_actions", follower_name, ignore=reset
        )
        any_reset = bool(reset.any())
        if any_reset:
            act = np.where(reset[:, None, None], 0.0, act)
        clipped = np.minimum(np.maximum(act, self._f_lo), self._f_hi)  # np.clip's arithmetic
        changed = clipped != act
        f_flag = changed[..., 0] | changed[..., 1]  # any over [v, omega]
        if self._f_rate is not None:
            clipped = _ramp(self._applied[:, 1:], clipped, self._f_rate, self._f_lo, self._f_hi)
        if self.leader_mode == "scripted":
            if leader_action is not None:
                raise ValueError(
                    "leader_action was given but leader_mode is 'scripted'; "
                    "use leader_mode='controlled' to drive the leader"
                )
            u_lead = self._plan  # the script's (rate-limited) command, computed at observe
            l_flag = np.zeros(b, dtype=bool)
        else:
            if leader_action is None:
                raise ValueError("leader_mode is 'controlled': step() needs leader_action [B, 2]")
            la = check_action(
                leader_action, (b, 2), "leader_action", lambda i: f"leader_0 in world {i[0]}", reset
            )
            la = np.where(reset[:, None], 0.0, la)
            u_lead = np.clip(la, self._l_lo, self._l_hi)
            l_flag = np.any(u_lead != la, axis=-1)
            if self._l_rate is not None:
                u_lead = _ramp(self._applied[:, 0], u_lead, self._l_rate, self._l_lo, self._l_hi)
        u_all = np.concatenate([u_lead[:, None, :], clipped], axis=1)
        self._poses = integrate_unicycle(self._poses, u_all, cfg.dt_s, check_values=False)
        self._applied = u_all
        self._step = self._step + 1
        if any_reset:
            new_seeds = self._init_episodes(reset, None)
        truth = self._truth(reset_mask=reset if any_reset else None, advance=~reset)
        if any_reset:
            self.estimator.reset(truth, new_seeds, reset)
        est = self.estimator.estimate(truth, None if not any_reset else ~reset, need)
        return self._observe(truth, est, f_flag & ~reset[:, None], l_flag & ~reset, reset)

    # ---------------------------------------------------------------- helpers
    def _truth(self, reset_mask: np.ndarray | None, advance: np.ndarray) -> GroundTruth:
        """The ground truth the estimator measures (the setpoint of the current time), and
        the broadcast each follower receives (``advance``: worlds that stepped)."""
        t_s = self._step * self.config.dt_s
        plan, setpoint, regime = self.script.lookup(t_s, self._speed)
        if self._l_rate is not None and self.leader_mode == "scripted":
            plan = _ramp(self._applied[:, 0], plan, self._l_rate, self._l_lo, self._l_hi)
        self._plan, self._setpoint, self._regime = plan, setpoint, regime
        poses = self._poses
        self._x = relative_state(
            poses[:, :-1], poses[:, 1:], self.config.camera.offset_m, check_values=False
        )
        heading = self._broadcast(reset_mask, advance)
        return GroundTruth(
            poses, self._x, self._step, t_s, setpoint, self._ep_key, self.config.dt_s, heading
        )

    def _broadcast(self, reset_mask: np.ndarray | None, advance: np.ndarray) -> np.ndarray | None:
        """What each follower's predecessor broadcast delivers: ``self._u_pred`` [B, N, 2],
        ``self._bc_age`` [B, N]; returns the delivered true heading (None: the current one).

        The message sent at step t is the predecessor's command for the coming step (the
        scripted leader's plan) or its last applied control, and its heading. A delay
        delivers the message of step ``max(t - delay, 0)`` (before the episode the robots
        stood still at their initial poses, so step 0's message stands for earlier ones); a
        loss keeps the last delivered message and counts its age.
        """
        sent_u = self._applied[:, :-1].copy()
        sent_u[:, 0] = self._plan if self.leader_mode == "scripted" else self._applied[:, 0]
        if self._bc_delay == 0 and not self._bc_loss:
            self._u_pred = sent_u
            return None
        b, n = self.num_worlds, self.num_followers
        sent_h = self._poses[:, :-1, 2].copy()
        if reset_mask is not None and reset_mask.any():
            self._bc_ring_u[:, reset_mask] = sent_u[reset_mask]
            self._bc_ring_h[:, reset_mask] = sent_h[reset_mask]
        slots = self._bc_delay + 1
        rows = np.arange(b)
        self._bc_ring_u[self._step % slots, rows] = sent_u  # step t's message, slot t % (d+1)
        self._bc_ring_h[self._step % slots, rows] = sent_h
        src = np.maximum(self._step - self._bc_delay, 0) % slots
        due_u, due_h = self._bc_ring_u[src, rows], self._bc_ring_h[src, rows]
        fresh = np.ones((b, n), dtype=bool)
        faults = self.config.faults
        if self._bc_loss:
            u = rng.uniform(self._ep_key, self._step, rng.STREAM_BROADCAST, n)
            lost = np.where(self._bc_lost, u >= 1.0 / faults.broadcast_loss_mean_steps,
                            u < faults.broadcast_start_prob)  # fmt: skip
            lost &= advance[:, None]  # a reset delivers its first message
            if reset_mask is not None:
                lost &= ~reset_mask[:, None]
            self._bc_lost = np.where(advance[:, None], lost, self._bc_lost)
            fresh = ~lost
        keep = ~fresh | ~(advance | (reset_mask if reset_mask is not None else False))[:, None]
        self._u_pred = np.where(keep[..., None], self._u_pred, due_u)
        self._bc_h = np.where(keep, self._bc_h, due_h)
        age = np.where(fresh, 0, self._bc_age + 1)
        self._bc_age = np.where(advance[:, None], age, self._bc_age)
        if reset_mask is not None:
            self._bc_age = np.where(reset_mask[:, None], 0, self._bc_age)
        return self._bc_h

    def _observe(
        self,
        truth: GroundTruth,
        est: Estimate,
        f_flag: np.ndarray,
        l_flag: np.ndarray,
        reset_mask: np.ndarray,
    ) -> Snapshot:
        cfg = self.config
        b, n = self.num_worlds, self.num_followers
        x, setpoint = truth.x_true, truth.setpoint
        leader_cmd = self._plan if self.leader_mode == "scripted" else self._applied[:, 0].copy()
        u_pred = self._u_pred
        hb, h = barriers_and_min(x, cfg.safe_set, check_values=False)
        safe = h >= 0.0
        e_l = x[..., 0] - setpoint[:, None, 0]
        e_a = wrap_angle(x[..., 1] - setpoint[:, None, 1])

        obs = np.empty((b, n, OBS_DIM))
        obs[..., OBS_INDEX["x_hat"]] = est.x_hat
        obs[..., OBS_INDEX["valid"]] = est.valid[..., None]
        obs[..., OBS_INDEX["heading_imu"]] = est.heading_imu[..., None]
        obs[..., OBS_INDEX["heading_pred"]] = est.heading_pred[..., None]
        obs[..., OBS_INDEX["u_pred"]] = u_pred
        obs[..., OBS_INDEX["setpoint"]] = setpoint[:, None, :]

        unsafe_any = ~np.all(safe, axis=-1)
        terminated = unsafe_any if cfg.terminate_on_violation else np.zeros(b, dtype=bool)
        truncated = (self._step >= self.horizon_steps) & ~terminated
        # The estimator never changes the arrays of an estimate it returned, so the
        # snapshot can hold them without copies.
        return Snapshot(
            obs=obs,
            x_true=x,
            x_hat=est.x_hat,
            detected=est.valid,
            steps_since_detection=est.steps_since_valid,
            heading_imu=est.heading_imu,
            heading_pred=est.heading_pred,
            frame_time_s=est.frame_time_s,
            estimate_age_s=truth.time_s[:, None] - est.frame_time_s,
            broadcast_age_steps=self._bc_age,
            poses=self._poses.copy(),
            applied=self._applied.copy(),
            u_pred=u_pred,
            leader_command=leader_cmd,
            barriers=hb,
            h=h,
            safe=safe,
            risk_group=risk_group(h, self._thresholds, check_values=False),
            cost=(~safe).astype(float),
            reward=-(e_l * e_l + e_a * e_a),
            action_clipped=f_flag,
            leader_action_clipped=l_flag,
            setpoint=setpoint,
            regime=self._regime,
            step=self._step.copy(),
            time_s=truth.time_s,
            terminated=terminated,
            truncated=truncated,
        )


def _rate_limit(limits: RobotLimits, dt_s: float) -> np.ndarray | None:
    """``[2]`` largest change of (v, omega) per step, or None without limits."""
    return np.asarray(limits.max_change(dt_s)) if limits.rate_limited else None


def _ramp(prev: np.ndarray, command: np.ndarray, step_max: np.ndarray, lo, hi) -> np.ndarray:
    """The applied control: ``prev`` moved toward ``command`` by at most ``step_max``."""
    out = prev + np.clip(command - prev, -step_max, step_max)
    return np.minimum(np.maximum(out, lo), hi)
