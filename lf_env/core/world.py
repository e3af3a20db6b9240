""":class:`World`, B batched leader-follower worlds stepped at once."""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from lf_env import checks as check
from lf_env import rng
from lf_env.config import WorldConfig, world_fingerprint
from lf_env.core.actions import check_action, follower_name
from lf_env.core.observation import OBS_DIM, OBS_INDEX, Snapshot
from lf_env.dynamics import arc_from
from lf_env.estimation import Estimate, Estimator, GroundTruth, make_estimator
from lf_env.geometry import follower_pose_from_relative, relative_from, wrap
from lf_env.jit import jit, maximum, minimum
from lf_env.safe_set import barrier_values_and_min, group_of
from lf_env.scenarios import Script, script_at

# The world's own states are finite by construction (validated actions, exact arcs), so its
# step runs the math core's formulas in three compiled passes over the worlds (_advance,
# _truth_pass, _observe_pass) without the public functions' value checks.

__all__ = ["World", "horizon_steps"]

# The world's per-world state, first axis the world (what World.keep subsets), and the
# broadcast rings, second axis the world.
_ROW_STATE = (
    "_world_key", "_episode", "_ep_key", "_poses", "_applied", "_speed", "_step", "_plan",
    "_setpoint", "_regime", "_u_pred", "_bc_h", "_bc_age", "_bc_lost", "_trig",
)  # fmt: skip
_RING_STATE = ("_bc_ring_u", "_bc_ring_h")

# Where each field of the observation vector starts (lf_env.core.observation.OBS_FIELDS).
_OBS_FIELDS = ("x_hat", "valid", "heading_imu", "heading_pred", "u_pred", "setpoint")
_OBS_START = np.array([OBS_INDEX[name].start for name in _OBS_FIELDS])
_NO_DRAWS = np.zeros((0, 0))


def horizon_steps(config: WorldConfig, script: Script | None = None) -> int:
    """The control steps of an episode of ``config``: its ``horizon_s`` (the scenario's
    duration when None) over ``dt_s``, rounded, at least 1 (``script``: the scenario's
    :class:`~lf_env.scenarios.Script`, when already built)."""
    if config.horizon_s is not None:
        horizon_s = config.horizon_s
    else:
        horizon_s = (script or Script(config.scenario)).duration_s
    return max(1, int(round(horizon_s / config.dt_s)))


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
        self.horizon_steps = horizon_steps(cfg, self.script)
        self._thresholds = np.asarray(cfg.risk_thresholds, dtype=float)
        self._f_lo = np.asarray(cfg.follower_limits.lower, dtype=float)
        self._f_hi = np.asarray(cfg.follower_limits.upper, dtype=float)
        self._l_lo = np.asarray(cfg.leader_limits.lower, dtype=float)
        self._l_hi = np.asarray(cfg.leader_limits.upper, dtype=float)
        self._f_rated = cfg.follower_limits.rate_limited
        self._l_rated = cfg.leader_limits.rate_limited
        self._f_rate = np.asarray(cfg.follower_limits.max_change(cfg.dt_s), dtype=float)
        self._l_rate = np.asarray(cfg.leader_limits.max_change(cfg.dt_s), dtype=float)

        b, n = self.num_worlds, cfg.num_followers
        self._world_key = rng.seed_key(np.arange(b, dtype=np.int64))
        self._seeds: list[int | None] = [None] * b
        self._episode = np.zeros(b, dtype=np.int64)
        self._ep_key = rng.episode_key(self._world_key, self._episode)
        self._poses = np.zeros((b, n + 1, 3))
        # [B, N+1, 2] sin and cos of each robot's heading, of the poses at the last truth:
        # the relative states compute them, the next step's arcs reuse them.
        self._trig = np.zeros((b, n + 1, 2))
        self._trig[..., 1] = 1.0
        self._applied = np.zeros((b, n + 1, 2))
        self._speed = np.ones(b)
        self._step = np.zeros(b, dtype=np.int64)
        self._seeded = False
        self._plan = np.zeros((b, 2))
        self._setpoint = np.zeros((b, 2))
        self._regime = np.zeros(b, dtype=np.int64)
        # The predecessor's broadcast (lf_env.config.FaultConfig: delay and loss).
        self._bc_delay = cfg.faults.broadcast_delay_steps(cfg.dt_s)
        self._bc_loss = cfg.faults.broadcast_loss_rate > 0
        self._bc_faulty = self._bc_delay > 0 or self._bc_loss
        self._bc_start = float(cfg.faults.broadcast_start_prob)
        self._bc_stop = 1.0 / cfg.faults.broadcast_loss_mean_steps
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
        truth = self._truth(mask, none)
        est = self.estimator.reset(truth, new_seeds, mask)
        return self._observe(truth, est, np.zeros((b, self.num_followers), dtype=bool), none)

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
            words: list[int] = []  # the seeds below 2**64, keyed in one batch
            for i, s in enumerate(seeds):
                if s is None or not mask[i]:
                    continue
                if not isinstance(s, (int, np.integer)) or isinstance(s, bool) or s < 0:
                    raise ValueError(f"seeds must be non-negative ints, got {s!r} at world {i}")
                self._seeds[i] = new_seeds[i] = int(s)
                reseed[i] = True
                if s < 1 << 64:
                    words.append(i)
                else:
                    self._world_key[i] = rng.seed_key(int(s))
            if words:
                word = np.array([new_seeds[i] for i in words], dtype=np.uint64)
                self._world_key[words] = rng.seed_key(word)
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
        b, n = self.num_worlds, self.num_followers
        reset = np.zeros(b, dtype=bool) if reset_mask is None else np.asarray(reset_mask, bool)
        if reset.shape != (b,):
            raise ValueError(f"reset_mask must have shape ({b},), got {reset.shape}")
        act = check_action(
            follower_actions, (b, n, 2), "follower_actions", follower_name, ignore=reset
        )
        controlled = self.leader_mode == "controlled"
        if not controlled:
            if leader_action is not None:
                raise ValueError(
                    "leader_action was given but leader_mode is 'scripted'; "
                    "use leader_mode='controlled' to drive the leader"
                )
            lead = self._plan  # the script's (rate-limited) command, computed at observe
        else:
            if leader_action is None:
                raise ValueError("leader_mode is 'controlled': step() needs leader_action [B, 2]")
            lead = check_action(
                leader_action, (b, 2), "leader_action", lambda i: f"leader_0 in world {i[0]}", reset
            )
        poses, applied = np.empty_like(self._poses), np.empty_like(self._applied)
        f_flag, l_flag = np.empty((b, n), dtype=bool), np.empty(b, dtype=bool)
        _advance(
            act, lead, reset, controlled, self._f_lo, self._f_hi, self._f_rated, self._f_rate,
            self._l_lo, self._l_hi, self._l_rated, self._l_rate, self._applied, self._poses,
            self._trig, self.config.dt_s, applied, poses, f_flag, l_flag,
        )  # fmt: skip
        self._poses, self._applied = poses, applied
        self._step = self._step + 1
        any_reset = bool(reset.any())
        if any_reset:
            new_seeds = self._init_episodes(reset, None)
        truth = self._truth(reset, ~reset)
        if any_reset:
            self.estimator.reset(truth, new_seeds, reset)
        est = self.estimator.estimate(truth, None if not any_reset else ~reset, need)
        return self._observe(truth, est, f_flag, l_flag)

    # ---------------------------------------------------------------- helpers
    def _truth(self, reset: np.ndarray, advance: np.ndarray) -> GroundTruth:
        """The ground truth the estimator measures (the setpoint of the current time), and
        the broadcast each follower receives (``reset``, ``advance`` [B]: worlds that start
        a new episode and worlds that stepped).

        The broadcast: ``self._u_pred`` [B, N, 2] and ``self._bc_age`` [B, N]. The message
        sent at step t is the predecessor's command for the coming step (the scripted
        leader's plan) or its last applied control, and its heading. A delay delivers the
        message of step ``max(t - delay, 0)`` (before the episode the robots stood still at
        their initial poses, so step 0's message stands for earlier ones); a loss keeps the
        last delivered message and counts its age. Under broadcast faults the truth carries
        the delivered true heading (else None: the current one).
        """
        b, n, cfg = self.num_worlds, self.num_followers, self.config
        t_s, regime = np.empty(b), np.empty(b, dtype=np.intp)
        plan, setpoint = np.empty((b, 2)), np.empty((b, 2))
        x, u_pred = np.empty((b, n, 3)), np.empty((b, n, 2))
        faulty = self._bc_faulty
        if faulty:
            bc_h, bc_age = np.empty((b, n)), np.empty((b, n), dtype=np.int64)
            bc_lost = np.empty((b, n), dtype=bool)
        else:  # unused
            bc_h, bc_age, bc_lost = self._bc_h, self._bc_age, self._bc_lost
        draws = _NO_DRAWS
        if self._bc_loss:
            draws = rng.uniform(self._ep_key, self._step, rng.STREAM_BROADCAST, n)
        script = self.script
        _truth_pass(
            self._step, self._speed, cfg.dt_s, script.ends_s, script.table, script.regimes,
            self.leader_mode == "scripted", self._l_rated, self._l_rate, self._l_lo, self._l_hi,
            self._poses, self._applied, cfg.camera.offset_m, self._trig, reset, advance, faulty,
            self._bc_delay, self._bc_ring_u, self._bc_ring_h, self._u_pred, self._bc_h,
            self._bc_age, self._bc_lost, self._bc_loss, draws, self._bc_start, self._bc_stop,
            t_s, plan, setpoint, regime, x, u_pred, bc_h, bc_age, bc_lost,
        )  # fmt: skip
        self._plan, self._setpoint, self._regime = plan, setpoint, regime
        self._u_pred = u_pred
        if faulty:
            self._bc_h, self._bc_age, self._bc_lost = bc_h, bc_age, bc_lost
        return GroundTruth(
            self._poses, x, self._step, t_s, setpoint, self._ep_key, cfg.dt_s,
            bc_h if faulty else None,
        )  # fmt: skip

    def _observe(
        self, truth: GroundTruth, est: Estimate, f_flag: np.ndarray, l_flag: np.ndarray
    ) -> Snapshot:
        cfg = self.config
        b, n = self.num_worlds, self.num_followers
        x, setpoint, t_s = truth.x_true, truth.setpoint, truth.time_s
        leader_cmd = self._plan if self.leader_mode == "scripted" else self._applied[:, 0].copy()
        obs, hb = np.empty((b, n, OBS_DIM)), np.empty((b, n, 4))
        h, cost, reward, age = (np.empty((b, n)) for _ in range(4))
        safe, group = np.empty((b, n), dtype=bool), np.empty((b, n), dtype=np.intp)
        terminated, truncated = np.empty(b, dtype=bool), np.empty(b, dtype=bool)
        _check_estimate(est, b, n, self.estimator)
        safe_set = cfg.safe_set
        _observe_pass(
            x, setpoint, t_s, self._step, est.x_hat, est.valid, est.heading_imu,
            est.heading_pred, est.frame_time_s, self._u_pred, float(safe_set.d_min_m),
            float(safe_set.d_max_m), float(safe_set.psi_max_rad), self._thresholds,
            self.horizon_steps, cfg.terminate_on_violation, _OBS_START,
            obs, hb, h, safe, group, cost, reward, age, terminated, truncated,
        )  # fmt: skip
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
            estimate_age_s=age,
            broadcast_age_steps=self._bc_age,
            poses=self._poses.copy(),
            applied=self._applied.copy(),
            u_pred=self._u_pred,
            leader_command=leader_cmd,
            barriers=hb,
            h=h,
            safe=safe,
            risk_group=group,
            cost=cost,
            reward=reward,
            action_clipped=f_flag,
            leader_action_clipped=l_flag,
            setpoint=setpoint,
            regime=self._regime,
            step=self._step.copy(),
            time_s=t_s,
            terminated=terminated,
            truncated=truncated,
        )


def _check_estimate(est: Estimate, b: int, n: int, estimator: object) -> None:
    """The shapes of an estimator's estimate of B worlds x N followers (the compiled pass
    reads them without bounds checks)."""
    for field, shape in (("x_hat", (b, n, 3)), ("valid", (b, n)), ("heading_imu", (b, n)),
                         ("heading_pred", (b, n)), ("frame_time_s", (b, n))):  # fmt: skip
        got = getattr(getattr(est, field), "shape", None)
        if got != shape:
            raise ValueError(
                f"the estimator {type(estimator).__name__} returned {field} of shape {got}, "
                f"expected an array of shape {shape}"
            )


# ------------------------------------------------------------------ kernels
# One pass over the worlds each; their formulas are the math core's (arc_from, relative_from,
# script_at, barrier_values_and_min, group_of, wrap), called here as in the public functions.


@jit
def _clip(value: float, lo: float, hi: float) -> float:
    """``value`` in ``[lo, hi]`` (np.clip's arithmetic: the max, then the min)."""
    return minimum(maximum(value, lo), hi)


@jit
def _ramp(prev: float, command: float, step_max: float, lo: float, hi: float) -> float:
    """The applied control: ``prev`` moved toward ``command`` by at most ``step_max``, in
    ``[lo, hi]``."""
    return _clip(prev + _clip(command - prev, -step_max, step_max), lo, hi)


@jit
def _control(command: float, lo: float, hi: float, rated: bool, rate: float, prev: float):
    """``(applied, clipped)``: one component of the control a robot applies for
    ``command``, clipped to ``[lo, hi]`` (``clipped``: the clip changed it), then
    rate-limited from ``prev``."""
    value = _clip(command, lo, hi)
    return (_ramp(prev, value, rate, lo, hi) if rated else value), value != command


@jit
def _advance(
    act,
    lead,
    reset,
    controlled,
    f_lo,
    f_hi,
    f_rated,
    f_rate,
    l_lo,
    l_hi,
    l_rated,
    l_rate,
    applied,
    poses,
    trig,
    dt,
    new_applied,
    new_poses,
    f_flag,
    l_flag,
) -> None:
    """The applied controls ``new_applied [B, N+1, 2]`` of the followers' actions ``act
    [B, N, 2]`` and the leader's ``lead [B, 2]`` (its action if ``controlled``, else the
    script's plan, applied as it is), the clip flags, and the poses after the step (from
    ``poses`` and the sines and cosines ``trig`` of their headings). A world that resets
    applies zeros (its actions are not read)."""
    n = act.shape[1]
    for b in range(act.shape[0]):
        r = reset[b]
        l_flag[b] = False
        for k in range(2):
            if controlled:
                u, clipped = _control(0.0 if r else lead[b, k], l_lo[k], l_hi[k], l_rated,
                                      l_rate[k], applied[b, 0, k])  # fmt: skip
                new_applied[b, 0, k] = u
                l_flag[b] = l_flag[b] or (clipped and not r)
            else:
                new_applied[b, 0, k] = lead[b, k]
        for i in range(n):
            f_flag[b, i] = False
            for k in range(2):
                u, clipped = _control(0.0 if r else act[b, i, k], f_lo[k], f_hi[k], f_rated,
                                      f_rate[k], applied[b, i + 1, k])  # fmt: skip
                new_applied[b, i + 1, k] = u
                f_flag[b, i] = f_flag[b, i] or (clipped and not r)
        for j in range(n + 1):
            new_poses[b, j, 0], new_poses[b, j, 1], new_poses[b, j, 2] = arc_from(
                poses[b, j, 0], poses[b, j, 1], poses[b, j, 2], trig[b, j, 0], trig[b, j, 1],
                new_applied[b, j, 0], new_applied[b, j, 1], dt,
            )  # fmt: skip


@jit
def _truth_pass(
    step,
    speed,
    dt,
    ends_s,
    table,
    regimes,
    scripted,
    l_rated,
    l_rate,
    l_lo,
    l_hi,
    poses,
    applied,
    d,
    trig,
    reset,
    advance,
    faulty,
    delay,
    ring_u,
    ring_h,
    u_pred,
    bc_h,
    bc_age,
    bc_lost,
    loss,
    draws,
    start_prob,
    stop_prob,
    t_s,
    plan,
    setpoint,
    regime,
    x,
    new_u_pred,
    new_bc_h,
    new_bc_age,
    new_bc_lost,
) -> None:
    """Each world's time, script (the scripted leader's plan rate-limited from its applied
    control), relative states and delivered broadcast (see :meth:`World._truth`); the
    sines and cosines of the headings ``trig``, and the broadcast's ring ``ring_u``,
    ``ring_h``, are updated in place, the rest goes to the ``new_`` outputs (written only
    if ``faulty``) and ``new_u_pred``."""
    n = x.shape[1]
    slots = delay + 1
    for b in range(step.shape[0]):
        t = step[b] * dt
        t_s[b] = t
        plan[b, 0], plan[b, 1], setpoint[b, 0], setpoint[b, 1], regime[b] = script_at(
            t, speed[b], ends_s, table, regimes
        )
        if scripted and l_rated:
            for k in range(2):
                plan[b, k] = _ramp(applied[b, 0, k], plan[b, k], l_rate[k], l_lo[k], l_hi[k])
        for j in range(n + 1):
            trig[b, j, 0], trig[b, j, 1] = math.sin(poses[b, j, 2]), math.cos(poses[b, j, 2])
        for i in range(n):
            x[b, i, 0], x[b, i, 1], x[b, i, 2] = relative_from(
                poses[b, i, 0], poses[b, i, 1], poses[b, i, 2], poses[b, i + 1, 0],
                poses[b, i + 1, 1], poses[b, i + 1, 2], trig[b, i + 1, 1], trig[b, i + 1, 0], d,
            )  # fmt: skip
        # The message sent this step: the predecessor's command or last applied control.
        for i in range(n):
            if i == 0 and scripted:
                sent_v, sent_w = plan[b, 0], plan[b, 1]
            else:
                sent_v, sent_w = applied[b, i, 0], applied[b, i, 1]
            if not faulty:
                new_u_pred[b, i, 0], new_u_pred[b, i, 1] = sent_v, sent_w
                continue
            sent_h = poses[b, i, 2]
            if reset[b]:
                for slot in range(slots):
                    ring_u[slot, b, i, 0], ring_u[slot, b, i, 1] = sent_v, sent_w
                    ring_h[slot, b, i] = sent_h
            w = step[b] % slots  # step t's message, slot t % (d+1)
            ring_u[w, b, i, 0], ring_u[w, b, i, 1] = sent_v, sent_w
            ring_h[w, b, i] = sent_h
            src = max(step[b] - delay, 0) % slots
            fresh = True
            new_bc_lost[b, i] = bc_lost[b, i]
            if loss:
                lost = draws[b, i] >= stop_prob if bc_lost[b, i] else draws[b, i] < start_prob
                lost = lost and advance[b] and not reset[b]  # a reset delivers its first
                if advance[b]:
                    new_bc_lost[b, i] = lost
                fresh = not lost
            if fresh and (advance[b] or reset[b]):
                new_u_pred[b, i, 0], new_u_pred[b, i, 1] = (
                    ring_u[src, b, i, 0],
                    ring_u[src, b, i, 1],
                )
                new_bc_h[b, i] = ring_h[src, b, i]
            else:
                new_u_pred[b, i, 0], new_u_pred[b, i, 1] = u_pred[b, i, 0], u_pred[b, i, 1]
                new_bc_h[b, i] = bc_h[b, i]
            age = bc_age[b, i]
            if advance[b]:
                age = 0 if fresh else age + 1
            new_bc_age[b, i] = 0 if reset[b] else age


@jit
def _observe_pass(
    x,
    setpoint,
    t_s,
    step,
    x_hat,
    valid,
    heading_imu,
    heading_pred,
    frame_time_s,
    u_pred,
    d_min,
    d_max,
    psi,
    tau,
    horizon,
    terminate,
    start,
    obs,
    hb,
    h,
    safe,
    group,
    cost,
    reward,
    age,
    terminated,
    truncated,
) -> None:
    """The barriers, safety, risk groups, costs, rewards and observations of every follower,
    and each world's end flags (the observation's layout at the field offsets ``start``)."""
    n = x.shape[1]
    s_x, s_valid, s_imu, s_pred, s_u, s_set = (
        start[0], start[1], start[2], start[3], start[4], start[5]
    )  # fmt: skip
    for b in range(x.shape[0]):
        all_safe = True
        for i in range(n):
            hb[b, i, 0], hb[b, i, 1], hb[b, i, 2], hb[b, i, 3], h_i = barrier_values_and_min(
                x[b, i, 0], x[b, i, 2], d_min, d_max, psi
            )
            h[b, i] = h_i
            safe_i = h_i >= 0.0
            safe[b, i] = safe_i
            all_safe = all_safe and safe_i
            group[b, i] = group_of(h_i, tau)
            cost[b, i] = 0.0 if safe_i else 1.0
            e_l = x[b, i, 0] - setpoint[b, 0]
            e_a = wrap(x[b, i, 1] - setpoint[b, 1])
            reward[b, i] = -(e_l * e_l + e_a * e_a)
            age[b, i] = t_s[b] - frame_time_s[b, i]
            for k in range(3):
                obs[b, i, s_x + k] = x_hat[b, i, k]
            obs[b, i, s_valid] = valid[b, i]
            obs[b, i, s_imu] = heading_imu[b, i]
            obs[b, i, s_pred] = heading_pred[b, i]
            obs[b, i, s_u], obs[b, i, s_u + 1] = u_pred[b, i, 0], u_pred[b, i, 1]
            obs[b, i, s_set], obs[b, i, s_set + 1] = setpoint[b, 0], setpoint[b, 1]
        ended = terminate and not all_safe
        terminated[b] = ended
        truncated[b] = step[b] >= horizon and not ended
