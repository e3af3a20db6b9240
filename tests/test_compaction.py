"""Dropping worlds from a batch: :meth:`lf_env.core.World.keep` (each kept world goes on bit
for bit as in the whole batch) and lf-bench's compacted rollout (the same numbers as the
rollout that steps every row to the end)."""

from __future__ import annotations

import dataclasses
from dataclasses import replace

import numpy as np
import pytest

from lf_env import FormationController
from lf_env.config import FaultConfig, RobotLimits, TimingConfig, WorldConfig
from lf_env.core import World
from lf_env.estimation import SurrogateEstimator

FAULTS = FaultConfig(
    dropout_rate=0.05, dropout_mean_frames=3.0, nan_rate=0.05, imu_drift_radps=0.005,
    broadcast_delay_s=0.1, broadcast_loss_rate=0.1, broadcast_loss_mean_steps=4.0,
)  # fmt: skip
LIMITS = RobotLimits(accel_max_mps2=2.0, yaw_accel_max_radps2=6.0)
#: Faults, latency and a frame rate below the control rate, limits, a chain of two.
HARD = WorldConfig(
    num_followers=2,
    timing=TimingConfig(latency_s=0.1, frame_rate_hz=15.0),
    faults=FAULTS,
    follower_limits=LIMITS,
    terminate_on_violation=False,
)
SEEDS = [11, 12, 13, 14, 15, 16]
FIELDS = [f.name for f in dataclasses.fields(World(num_worlds=1).reset(seeds=[0]))]


def _controller(config: WorldConfig):
    return FormationController.from_config(config)


def _run(config, steps, drops=None, resets=None, estimator="surrogate"):
    """Snapshots of the world rows still kept at each step, as ``{original row: [snap
    fields at each step]}``, under the formation controller on the estimate.

    ``drops``: step -> the ORIGINAL rows to keep from then on; ``resets``: step -> the
    original rows that start a new episode at that step.
    """
    world = World(config, len(SEEDS), estimator=estimator)
    ctrl = _controller(config)
    rows = np.arange(len(SEEDS))
    snap = world.reset(seeds=SEEDS)
    out = {int(r): [] for r in rows}

    def record(s):
        for j, r in enumerate(rows.tolist()):
            out[r].append({k: np.copy(getattr(s, k)[j]) for k in FIELDS})

    record(snap)
    obs = snap.obs
    for t in range(steps):
        if drops and t in drops:
            keep = np.flatnonzero(np.isin(rows, drops[t]))
            assert world.keep(keep)
            rows, obs = rows[keep], obs[keep]
            assert world.num_worlds == rows.size == world.estimator.num_worlds
        reset = None
        if resets and t in resets:
            reset = np.isin(rows, resets[t])
        snap = world.step(ctrl(obs), reset_mask=reset)
        obs = snap.obs
        record(snap)
    return out


def _assert_same(kept, whole):
    for r, snaps in kept.items():
        ref = whole[r][: len(snaps)]
        for t, (a, b) in enumerate(zip(snaps, ref, strict=True)):
            for k in FIELDS:
                np.testing.assert_array_equal(a[k], b[k], err_msg=f"row {r} step {t} {k}")


@pytest.mark.parametrize(
    "config",
    [HARD, replace(HARD, timing=TimingConfig()), WorldConfig(terminate_on_violation=False)],
    ids=["faults_latency_chain", "faults_direct_chain", "default"],
)
def test_kept_worlds_go_on_bit_for_bit(config):
    whole = _run(config, 120, resets={70: [1, 4]})
    drops = {15: [0, 1, 3, 4, 5], 40: [1, 4, 5], 90: [4]}
    kept = _run(config, 120, drops=drops, resets={70: [1, 4]})
    assert [len(v) for v in kept.values()] == [41, 91, 16, 41, 121, 91]
    _assert_same(kept, whole)


def test_the_none_estimator_drops_worlds_too():
    whole = _run(HARD, 40, estimator="none")
    kept = _run(HARD, 40, drops={10: [2, 5]}, estimator="none")
    _assert_same(kept, whole)


def test_estimates_returned_before_a_drop_stay_untouched():
    world = World(HARD, 4)
    ctrl = _controller(HARD)
    snap = world.reset(seeds=[1, 2, 3, 4])
    for _ in range(5):
        snap = world.step(ctrl(snap.obs))
    before = {k: np.copy(getattr(snap, k)) for k in FIELDS}
    world.keep([1, 3])
    world.step(ctrl(snap.obs[[1, 3]]))
    for k in FIELDS:
        np.testing.assert_array_equal(getattr(snap, k), before[k], err_msg=k)
    assert world.seeds == [2, 4]
    assert world.speed_scale.shape == (2,)


class _NoKeep:
    """A user's estimator without ``keep``: the surrogate's estimates only."""

    def __init__(self, config, num_worlds):
        self._inner = SurrogateEstimator(config, num_worlds)
        self.num_worlds = num_worlds

    def reset(self, truth, seeds=None, mask=None):
        return self._inner.reset(truth, seeds, mask)

    def estimate(self, truth, mask=None, need=None):
        return self._inner.estimate(truth, mask, need)

    def close(self):
        pass


def test_an_estimator_without_keep_leaves_every_world_stepping():
    world = World(HARD, 3, estimator=_NoKeep)
    snap = world.reset(seeds=[1, 2, 3])
    assert world.keep([0, 2]) is False
    assert world.num_worlds == 3
    assert world.step(np.zeros((3, 2, 2))).x_true.shape == (3, 2, 3)
    del snap


@pytest.mark.parametrize(
    ("rows", "match"),
    [
        ([], "must be a non-empty 1-D sequence of row indices, got \\[\\]"),
        ([0, 4], "index 4 out of range 0..3"),
        ([-1, 2], "index -1 out of range 0..3"),
        ([2, 1], "indices not strictly increasing in \\[2, 1\\]"),
        ([1, 1], "indices not strictly increasing"),
        ([True, False, True, False], "non-empty 1-D sequence of row indices"),
        ([[0, 1]], "non-empty 1-D sequence of row indices"),
        ([0.0, 1.0], "non-empty 1-D sequence of row indices, got \\[0.0, 1.0\\]"),
    ],
)
def test_bad_selections_are_refused(rows, match):
    world = World(HARD, 4)
    world.reset(seeds=[1, 2, 3, 4])
    with pytest.raises(ValueError, match=match):
        world.keep(rows)
    with pytest.raises(ValueError, match=match):
        world.estimator.keep(rows)
    assert world.num_worlds == 4 and world.estimator.num_worlds == 4


@pytest.mark.parametrize("workers", [0, 2], ids=["in_process", "processes"])
def test_camera_estimator_drops_worlds(workers):
    pytest.importorskip("pybullet")
    pytest.importorskip("torch")
    config = WorldConfig(horizon_s=2.0, terminate_on_violation=False)
    u = np.tile([0.4, 0.1], (3, 1, 1))
    u[1, 0] = [0.3, -0.2]

    def run(drop: bool):
        world = World(config, 3, estimator="camera", estimator_kwargs={"workers": workers})
        try:
            out = [world.reset(seeds=[3, 4, 5]).x_hat]
            rows = np.arange(3)
            for t in range(5):
                if drop and t == 2:
                    assert world.keep([0, 2])
                    rows = rows[[0, 2]]
                    assert world.estimator.last_phi_box.shape == (2, 1)
                x_hat = np.full((3, 1, 3), np.nan)
                x_hat[rows] = world.step(u[rows]).x_hat
                out.append(x_hat)
            return np.stack(out)
        finally:
            world.close()

    whole, kept = run(False), run(True)
    assert np.isfinite(kept[:, [0, 2]]).all()
    # Batch composition may move a float's last bit (the network's batch).
    np.testing.assert_allclose(kept[:, [0, 2]], whole[:, [0, 2]], rtol=0, atol=1e-9)
    np.testing.assert_array_equal(kept[:3, 1], whole[:3, 1])
