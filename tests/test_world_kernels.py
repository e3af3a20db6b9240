"""The world's compiled step against a plain numpy reference of the same step, bit for bit.

:class:`_ReferenceWorld` computes a step with the public math functions and numpy (the
clip and its flags, rate limits, arcs, the script, the relative states, the broadcast
with delay and loss, barriers, risk groups, rewards, the observation); it shares
:class:`lf_env.core.World`'s state, resets and estimator, so the two run side by side from
the same seeds and must give the same snapshots in every feature: both leader modes, rate
limits on the leader and the followers, clipped and NaN actions, reset masks (autoreset),
broadcast delay and loss, chains of several followers, termination and truncation.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from lf_env import rng
from lf_env.config import FaultConfig, RobotLimits, ScenarioConfig, WorldConfig
from lf_env.controllers import FormationController, formation_control
from lf_env.core import OBS_DIM, OBS_INDEX, Snapshot, World
from lf_env.dynamics import integrate_unicycle
from lf_env.estimation import Estimate, GroundTruth
from lf_env.geometry import relative_state, wrap_angle
from lf_env.safe_set import barriers_and_min, risk_group


def _ramp(prev, command, step_max, lo, hi):
    out = prev + np.clip(command - prev, -step_max, step_max)
    return np.minimum(np.maximum(out, lo), hi)


class _ReferenceWorld(World):
    """:class:`World` with its step's glue in numpy over the public math functions (its
    reset, which calls ``_truth`` and ``_observe``, runs on them too)."""

    def step(self, follower_actions, leader_action=None, reset_mask=None, need=None):
        b, cfg = self.num_worlds, self.config
        reset = np.zeros(b, dtype=bool) if reset_mask is None else np.asarray(reset_mask, bool)
        act = np.where(reset[:, None, None], 0.0, np.asarray(follower_actions, dtype=float))
        clipped = np.minimum(np.maximum(act, self._f_lo), self._f_hi)
        f_flag = np.any(clipped != act, axis=-1)
        if self._f_rated:
            clipped = _ramp(self._applied[:, 1:], clipped, self._f_rate, self._f_lo, self._f_hi)
        if self.leader_mode == "scripted":
            u_lead, l_flag = self._plan, np.zeros(b, dtype=bool)
        else:
            la = np.where(reset[:, None], 0.0, np.asarray(leader_action, dtype=float))
            u_lead = np.clip(la, self._l_lo, self._l_hi)
            l_flag = np.any(u_lead != la, axis=-1)
            if self._l_rated:
                u_lead = _ramp(self._applied[:, 0], u_lead, self._l_rate, self._l_lo, self._l_hi)
        u_all = np.concatenate([u_lead[:, None, :], clipped], axis=1)
        self._poses = integrate_unicycle(self._poses, u_all, cfg.dt_s)
        self._applied = u_all
        self._step = self._step + 1
        new_seeds = self._init_episodes(reset, None) if reset.any() else None
        truth = self._truth(reset, ~reset)
        if reset.any():
            self.estimator.reset(truth, new_seeds, reset)
        est = self.estimator.estimate(truth, None if not reset.any() else ~reset, need)
        return self._observe(truth, est, f_flag & ~reset[:, None], l_flag & ~reset)

    def _truth(self, reset, advance):
        cfg = self.config
        t_s = self._step * cfg.dt_s
        plan, setpoint, regime = self.script.lookup(t_s, self._speed)
        if self._l_rated and self.leader_mode == "scripted":
            plan = _ramp(self._applied[:, 0], plan, self._l_rate, self._l_lo, self._l_hi)
        self._plan, self._setpoint, self._regime = plan, setpoint, regime
        poses = self._poses
        self._x = relative_state(poses[:, :-1], poses[:, 1:], cfg.camera.offset_m)
        heading = self._broadcast(reset, advance)
        return GroundTruth(
            poses, self._x, self._step, t_s, setpoint, self._ep_key, cfg.dt_s, heading
        )

    def _broadcast(self, reset, advance):
        sent_u = self._applied[:, :-1].copy()
        sent_u[:, 0] = self._plan if self.leader_mode == "scripted" else self._applied[:, 0]
        if not self._bc_faulty:
            self._u_pred = sent_u
            return None
        b, n = self.num_worlds, self.num_followers
        sent_h = self._poses[:, :-1, 2].copy()
        self._bc_ring_u[:, reset] = sent_u[reset]
        self._bc_ring_h[:, reset] = sent_h[reset]
        slots, rows = self._bc_delay + 1, np.arange(b)
        self._bc_ring_u[self._step % slots, rows] = sent_u
        self._bc_ring_h[self._step % slots, rows] = sent_h
        src = np.maximum(self._step - self._bc_delay, 0) % slots
        due_u, due_h = self._bc_ring_u[src, rows], self._bc_ring_h[src, rows]
        fresh = np.ones((b, n), dtype=bool)
        if self._bc_loss:
            u = rng.uniform(self._ep_key, self._step, rng.STREAM_BROADCAST, n)
            lost = np.where(self._bc_lost, u >= self._bc_stop, u < self._bc_start)
            lost &= advance[:, None] & ~reset[:, None]
            self._bc_lost = np.where(advance[:, None], lost, self._bc_lost)
            fresh = ~lost
        keep = ~fresh | ~(advance | reset)[:, None]
        self._u_pred = np.where(keep[..., None], self._u_pred, due_u)
        self._bc_h = np.where(keep, self._bc_h, due_h)
        age = np.where(advance[:, None], np.where(fresh, 0, self._bc_age + 1), self._bc_age)
        self._bc_age = np.where(reset[:, None], 0, age)
        return self._bc_h

    def _observe(self, truth, est, f_flag, l_flag):
        cfg = self.config
        x, setpoint = truth.x_true, truth.setpoint
        hb, h = barriers_and_min(x, cfg.safe_set)
        safe = h >= 0.0
        e_l = x[..., 0] - setpoint[:, None, 0]
        e_a = wrap_angle(x[..., 1] - setpoint[:, None, 1])
        obs = np.empty(x.shape[:2] + (OBS_DIM,))
        obs[..., OBS_INDEX["x_hat"]] = est.x_hat
        obs[..., OBS_INDEX["valid"]] = est.valid[..., None]
        obs[..., OBS_INDEX["heading_imu"]] = est.heading_imu[..., None]
        obs[..., OBS_INDEX["heading_pred"]] = est.heading_pred[..., None]
        obs[..., OBS_INDEX["u_pred"]] = self._u_pred
        obs[..., OBS_INDEX["setpoint"]] = setpoint[:, None, :]
        unsafe_any = ~np.all(safe, axis=-1)
        terminated = unsafe_any & cfg.terminate_on_violation
        leader = self._plan if self.leader_mode == "scripted" else self._applied[:, 0].copy()
        return Snapshot(
            obs=obs, x_true=x, x_hat=est.x_hat, detected=est.valid,
            steps_since_detection=est.steps_since_valid, heading_imu=est.heading_imu,
            heading_pred=est.heading_pred, frame_time_s=est.frame_time_s,
            estimate_age_s=truth.time_s[:, None] - est.frame_time_s,
            broadcast_age_steps=self._bc_age, poses=self._poses.copy(),
            applied=self._applied.copy(), u_pred=self._u_pred, leader_command=leader,
            barriers=hb, h=h, safe=safe,
            risk_group=risk_group(h, self._thresholds), cost=(~safe).astype(float),
            reward=-(e_l * e_l + e_a * e_a), action_clipped=f_flag,
            leader_action_clipped=l_flag, setpoint=setpoint, regime=self._regime,
            step=self._step.copy(), time_s=truth.time_s, terminated=terminated,
            truncated=(self._step >= self.horizon_steps) & ~terminated,
        )  # fmt: skip


_FAULTS = FaultConfig(broadcast_delay_s=0.1, broadcast_loss_rate=0.2, broadcast_loss_mean_steps=3.0)
_LIMITS = RobotLimits(accel_max_mps2=1.5, yaw_accel_max_radps2=5.0)


def _config(variant: str) -> WorldConfig:
    base = WorldConfig(num_followers=3)
    if variant == "paper":
        return WorldConfig()
    if variant == "rate_limits":
        return dataclasses.replace(base, follower_limits=_LIMITS, leader_limits=_LIMITS)
    if variant == "broadcast_delay":
        return dataclasses.replace(base, faults=FaultConfig(broadcast_delay_s=0.15))
    if variant == "broadcast_faults":
        return dataclasses.replace(base, faults=_FAULTS, follower_limits=_LIMITS)
    if variant == "terminate":
        return dataclasses.replace(base, terminate_on_violation=True, horizon_s=6.0)
    raise AssertionError(variant)


def _assert_same(a: Snapshot, b: Snapshot, where: str) -> None:
    for field in a.__dict__:
        x, y = getattr(a, field), getattr(b, field)
        assert x.shape == y.shape and x.dtype == y.dtype, f"{field} at {where}"
        np.testing.assert_array_equal(x, y, err_msg=f"{field} at {where}")


@pytest.mark.parametrize("leader_mode", ["scripted", "controlled"])
@pytest.mark.parametrize(
    "variant", ["paper", "rate_limits", "broadcast_delay", "broadcast_faults", "terminate"]
)
def test_compiled_step_equals_the_numpy_reference(variant, leader_mode):
    cfg = _config(variant)
    b, n = 6, cfg.num_followers
    seeds = list(range(40, 40 + b))
    world = World(cfg, b, leader_mode=leader_mode)
    ref = _ReferenceWorld(cfg, b, leader_mode=leader_mode)
    snap, snap_ref = world.reset(seeds=seeds), ref.reset(seeds=seeds)
    _assert_same(snap, snap_ref, "reset")
    draw = np.random.default_rng(7)
    ctrl = FormationController.from_config(cfg)
    for t in range(160):
        # Nominal actions with noise, some far outside the box (clipped and flagged).
        act = ctrl(snap.obs) + draw.normal(0.0, 0.3, (b, n, 2))
        act[draw.random((b, n)) < 0.1] *= 8.0
        reset = draw.random(b) < 0.04 if t % 5 == 4 else None
        if reset is not None:
            act[reset] = np.nan  # a resetting world's actions are not read
        lead = None
        if leader_mode == "controlled":
            lead = np.stack([draw.uniform(-0.5, 2.0, b), draw.uniform(-2.0, 2.0, b)], axis=-1)
        snap = world.step(act, lead, reset_mask=reset)
        snap_ref = ref.step(act, lead, reset_mask=reset)
        _assert_same(snap, snap_ref, f"step {t + 1}")
    if variant == "broadcast_faults":  # the faults were exercised
        assert snap.broadcast_age_steps.max() > 0
    if variant == "rate_limits":
        assert np.any(snap.action_clipped)


def test_partial_reset_on_the_compiled_world_equals_the_reference():
    cfg = _config("broadcast_faults")
    b = 5
    world, ref = World(cfg, b), _ReferenceWorld(cfg, b)
    seeds = [3, 1, 4, 1, 5]
    world.reset(seeds=seeds), ref.reset(seeds=seeds)
    u = np.full((b, cfg.num_followers, 2), 0.4)
    for _ in range(40):
        world.step(u), ref.step(u)
    mask = np.array([True, False, True, False, False])
    _assert_same(world.reset(mask=mask), ref.reset(mask=mask), "partial reset")


def test_snapshots_returned_earlier_never_change():
    cfg = _config("broadcast_faults")
    world = World(cfg, 4)
    snaps = [world.reset(seeds=[0, 1, 2, 3])]
    for t in range(30):
        reset = np.array([t % 7 == 6, False, False, t % 11 == 10])
        snaps.append(world.step(np.full((4, 3, 2), 0.5), reset_mask=reset))
    copies = [Snapshot(**{k: v.copy() for k, v in s.__dict__.items()}) for s in snaps]
    world.reset(mask=np.array([True, True, False, False]))
    for _ in range(3):
        world.step(np.full((4, 3, 2), 0.5), reset_mask=np.array([False, True, False, False]))
    for k, (snap, copy) in enumerate(zip(snaps, copies, strict=True)):
        _assert_same(snap, copy, f"snapshot {k}")


def test_script_lookup_broadcasts_times_against_speeds():
    from lf_env.scenarios import Script

    script = Script(ScenarioConfig())
    t_s = np.linspace(0.0, 1.2 * script.duration_s, 7)[:, None]  # [7, 1]
    speed = np.array([0.9, 1.0, 1.1])  # [3]
    cmd, setpoint, regime = script.lookup(t_s, speed)
    assert cmd.shape == setpoint.shape == (7, 3, 2) and regime.shape == (7, 3)
    for i in range(7):
        for j in range(3):
            k = int(np.searchsorted(script.ends_s, t_s[i, 0] * speed[j], side="right"))
            k = min(k, len(script.segments) - 1)
            seg = script.segments[k]
            np.testing.assert_array_equal(
                cmd[i, j], [seg.v_mps * speed[j], seg.omega_radps * speed[j]]
            )
            np.testing.assert_array_equal(setpoint[i, j], [seg.l_d_m, seg.alpha_d_rad])
            assert regime[i, j] == ("low", "medium", "high").index(seg.regime)


def test_controller_on_observations_equals_formation_control():
    cfg = WorldConfig(num_followers=2)
    world = World(cfg, 5)
    snap = world.reset(seeds=list(range(5)))
    ctrl = FormationController.from_config(cfg)
    for _ in range(20):
        snap = world.step(ctrl(snap.obs))
    obs = snap.obs
    expect = formation_control(
        obs[..., OBS_INDEX["x_hat"]], obs[..., OBS_INDEX["u_pred"]],
        obs[..., OBS_INDEX["setpoint"]], cfg.camera.offset_m, cfg.gains,
    )  # fmt: skip
    np.testing.assert_array_equal(ctrl(obs), expect)
    np.testing.assert_array_equal(ctrl(obs[1, 0]), expect[1, 0])  # one observation [OBS_DIM]
    np.testing.assert_array_equal(ctrl(obs[:, 1]), expect[:, 1])  # a strided view
    np.testing.assert_array_equal(ctrl(obs.astype(np.float32)), formation_control(
        obs.astype(np.float32)[..., OBS_INDEX["x_hat"]],
        obs.astype(np.float32)[..., OBS_INDEX["u_pred"]],
        obs.astype(np.float32)[..., OBS_INDEX["setpoint"]], cfg.camera.offset_m, cfg.gains,
    ))  # fmt: skip
    assert ctrl(obs[:0]).shape == (0, 2, 2)


_BAD_OBS = [
    ("u_pred", np.nan, r"obs must be finite, got nan at index \(3, 1, 6\)"),
    ("heading_imu", np.inf, r"obs must be finite, got inf at index \(3, 1, 4\)"),
    ("x_hat", 0.0, r"obs\[\.\.\., 0\] \(L_hat.*must be > 0, got 0.0 at index \(3, 1\)"),
    ("setpoint", -1.0, r"obs\[\.\.\., 8\] \(L_d.*must be > 0, got -1.0 at index \(3, 1\)"),
]


@pytest.mark.parametrize(("field", "value", "match"), _BAD_OBS)
def test_controller_names_the_first_bad_observation(field, value, match):
    cfg = WorldConfig(num_followers=2)
    obs = World(cfg, 5).reset(seeds=list(range(5))).obs.copy()
    obs[3, 1, OBS_INDEX[field].start] = value
    obs[4, 0, OBS_INDEX[field].start] = value  # a later one is not the one named
    with pytest.raises(ValueError, match=match):
        FormationController.from_config(cfg)(obs)


def test_a_reset_mask_of_another_shape_is_an_error():
    world = World(WorldConfig(), 3)
    world.reset(seeds=[0, 1, 2])
    with pytest.raises(ValueError, match=r"reset_mask must have shape \(3,\), got \(2,\)"):
        world.step(np.zeros((3, 1, 2)), reset_mask=[True, False])


class _ShortEstimator:
    """An estimator whose estimates lack the last world."""

    def _estimate(self, truth):
        b, n = truth.x_true.shape[:2]
        full = np.zeros((b, n))
        return Estimate(truth.x_true[:-1], full.astype(bool), full, full, full, full)

    def reset(self, truth, seeds, mask):
        return self._estimate(truth)

    def estimate(self, truth, mask, need):
        return self._estimate(truth)

    def close(self):
        pass


def test_an_estimate_of_another_shape_is_an_error():
    world = World(WorldConfig(), 3, estimator=_ShortEstimator())
    with pytest.raises(ValueError, match=r"_ShortEstimator returned x_hat of shape \(2, 1, 3\), "
                                         r"expected an array of shape \(3, 1, 3\)"):  # fmt: skip
        world.reset(seeds=[0, 1, 2])


def test_a_batch_of_seeds_is_keyed_as_each_seed_alone():
    seeds = [0, 2**63 - 1, 2**63, 2**64 - 1, 2**64, 10**30, np.int64(7), np.uint64(2**63 + 5)]
    world = World(WorldConfig(), len(seeds))
    world.reset(seeds=seeds)
    for b, seed in enumerate(seeds):
        assert world._world_key[b] == rng.seed_key(int(seed)), b
    # A partial reseed keys only the worlds of the mask; None keeps a world's seed.
    world.reset(seeds=[None, 5, 6, None, 8, 9, 10, 11], mask=[True, True] + [False] * 6)
    assert world.seeds[:3] == [0, 5, 2**63]
    assert world._world_key[1] == rng.seed_key(5) and world._world_key[2] == rng.seed_key(2**63)


@pytest.mark.parametrize(
    ("shape", "in_place"),
    [((3,), True), ((7, 3), True), ((5, 4, 3), True), ((5, 4, 1, 3), True),
     ((3, 2, 4, 3), False), ((0, 3), True), ((2, 0, 3), True)],
)  # fmt: skip
def test_barriers_read_strided_states_in_place_and_agree_with_their_copy(shape, in_place):
    from lf_env.jit import as_grid

    x = np.abs(np.random.default_rng(2).normal(size=shape)) + [0.5, 0.0, 0.0]
    strided = x
    if x.ndim >= 3:  # laid out as a fancy-indexed [T, k, ..., 3]: axes 0 and 1 do not merge
        strided = np.swapaxes(np.ascontiguousarray(np.swapaxes(x, 0, 1)), 0, 1)
        assert x.size == 0 or not strided.flags.c_contiguous
    assert x.size == 0 or np.shares_memory(as_grid(strided), strided) == in_place
    safe = WorldConfig().safe_set
    hb, h = barriers_and_min(np.ascontiguousarray(x), safe)
    hb_s, h_s = barriers_and_min(strided, safe)
    np.testing.assert_array_equal(hb_s, hb)
    np.testing.assert_array_equal(h_s, h)
    assert hb.shape == shape[:-1] + (4,) and h.shape == shape[:-1]
    np.testing.assert_array_equal(h, np.min(hb, axis=-1))
    np.testing.assert_array_equal(hb[..., 0], x[..., 0] - safe.d_min_m)
