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


# ------------------------------------------------------------- lf-bench's rollout
@pytest.fixture(scope="module")
def paper():
    """A small protocol on the paper's condition (most calibrated methods infeasible at
    t = 0, no_filter and nominal failing later: rows drop early and late), calibrated."""
    import warnings

    from lf_bench.conditions import CONDITIONS
    from lf_bench.config import ProtocolConfig
    from lf_bench.methods import ALL_METHODS, CERTIFIED
    from lf_bench.report import batch_rows, calibrate

    config = ProtocolConfig(
        world=CONDITIONS["paper"].world(), condition="paper", trials=6, calibration_runs=30,
        seed=1, certify_runs=20, methods=tuple(m for m in ALL_METHODS if m not in CERTIFIED),
    )  # fmt: skip
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        cal = calibrate(config)
    row_methods, seeds, _ = batch_rows(config, config.methods)
    return config, cal, row_methods, seeds


ARRAYS = ("x_true", "x_hat", "valid", "setpoint", "regime", "margin", "risk", "fallback",
          "intervention", "alive", "fail_step", "violated", "infeasible")  # fmt: skip


def _done_step(roll) -> np.ndarray:
    """``[B]`` the step from which on each row is frozen with every follower cut."""
    from lf_env.safe_set import barriers_and_min

    h = barriers_and_min(roll.x_true, roll.safe_set, check_values=False)[1]  # [T+1, B, N]
    bad = h < 0
    cut = np.where(bad.any(axis=0), bad.argmax(axis=0), h.shape[0] + 1).max(axis=-1)
    frozen = np.where(roll.alive.all(axis=0), h.shape[0] + 1, (~roll.alive).argmax(axis=0))
    return np.maximum(cut, frozen)


def _assert_compacted_equal(compacted, whole):
    """Equal arrays, but for the states of dropped rows after they were done: NaN there."""
    assert compacted.x_true.shape == whole.x_true.shape
    dropped = np.isnan(compacted.x_true[..., 0])  # [T+1, B, N]
    assert dropped.any(), "no row was dropped: the test proves nothing"
    after = np.arange(whole.x_true.shape[0])[:, None] > _done_step(whole)[None, :]  # [T+1, B]
    assert not (dropped & ~after[..., None]).any(), "a row was dropped before it was done"
    for name in ARRAYS:
        a, b = getattr(compacted, name), getattr(whole, name)
        if name in ("x_true", "x_hat"):
            np.testing.assert_array_equal(np.isnan(a[..., 0]), dropped)
            np.testing.assert_array_equal(a[~dropped], b[~dropped], err_msg=name)
        elif name == "valid":
            np.testing.assert_array_equal(a, b & ~dropped, err_msg=name)
        else:
            np.testing.assert_array_equal(a, b, err_msg=name)


def _outputs(config, cal, roll, row_methods, seeds) -> dict:
    """Everything the report computes from a trials rollout, as comparable text."""
    import json

    from lf_bench.certification import trajectories
    from lf_bench.report import assemble

    run = assemble(config, cal, [roll])
    rows = [b for b, m in enumerate(row_methods) if m == "risk_aware"]
    runs = trajectories(roll, rows, 0, cal.by_method["risk_aware"][0], [seeds[b] for b in rows])
    pairs = roll.cut_pairs(range(len(seeds)), 0)
    return {
        "summary": json.dumps(run.summary, sort_keys=True, default=str),
        "table": json.dumps(run.table.rows(), default=str),
        "runs": [(t.x_true, t.x_hat, t.safe, t.margin, t.group) for t in runs],
        "pairs": pairs,
        "ends": roll.cut_ends(range(len(seeds)), 0),
        "regime_median": np.median(roll.regime, axis=1),  # the time-series figure's shading
    }


def _assert_outputs_equal(a: dict, b: dict) -> None:
    assert a["summary"] == b["summary"]
    assert a["table"] == b["table"]
    for key in ("runs", "pairs"):
        for x, y in zip(a[key], b[key], strict=True):
            for u, v in zip(x, y, strict=True):
                np.testing.assert_array_equal(u, v)
    np.testing.assert_array_equal(a["ends"], b["ends"])
    np.testing.assert_array_equal(a["regime_median"], b["regime_median"])


def test_compacted_trials_give_the_numbers_of_the_whole_batch(paper):
    from lf_bench.rollout import Rollout, rollout

    config, cal, row_methods, seeds = paper
    whole = rollout(config, seeds, row_methods, cal.by_method, compact=False)
    compacted = rollout(config, seeds, row_methods, cal.by_method)
    _assert_compacted_equal(compacted, whole)
    reference = _outputs(config, cal, whole, row_methods, seeds)
    _assert_outputs_equal(_outputs(config, cal, compacted, row_methods, seeds), reference)
    # Nothing reads a dropped row's states: poisoned with states far out of the safe set
    # or deep inside it, with valid estimates, they give the same numbers.
    for poison in ([0.01, 3.0, -3.0], [1.2, 0.0, 0.0]):
        arrays = {name: getattr(compacted, name).copy() for name in ARRAYS[:10]}
        dropped = np.isnan(arrays["x_true"][..., 0])
        arrays["x_true"][dropped] = arrays["x_hat"][dropped] = poison
        arrays["valid"][dropped] = True
        bad = Rollout.from_arrays(
            arrays, compacted.fail_step, compacted.violated, compacted.infeasible,
            compacted.dt_s, compacted.safe_set,
        )  # fmt: skip
        _assert_outputs_equal(_outputs(config, cal, bad, row_methods, seeds), reference)


def test_a_compacted_rollout_records_only_the_rows_still_running(paper):
    """The dropped rows' later steps are not stored: the segments hold the row-steps the
    world stepped, and every block of rows assembles as the whole batch's."""
    from lf_bench.rollout import rollout

    config, cal, row_methods, seeds = paper
    whole = rollout(config, seeds, row_methods, cal.by_method, compact=False)
    compacted = rollout(config, seeds, row_methods, cal.by_method)
    stored = sum(s.rows.size * (s.stop - s.start) for s in compacted._segments)
    assert stored < 0.6 * whole.num_rows * whole.num_steps, stored
    order = np.random.default_rng(0).permutation(whole.num_rows)
    for rows in (order[:7], order[7:8], np.arange(3, 40), order):
        for stop in (None, 70):
            part, ref = compacted.take(rows, stop=stop), whole.take(rows, stop=stop)
            for name in ("setpoint", "regime", "margin", "risk", "fallback", "alive"):
                np.testing.assert_array_equal(getattr(part, name), getattr(ref, name), name)
            np.testing.assert_array_equal(part.fail_step, compacted.fail_step[rows])
    with pytest.raises(ValueError, match="distinct rows"):
        compacted.take([1, 1])


def test_a_rollout_through_files_reads_back_the_same(paper, tmp_path):
    """What reproduce's second process sends: the arrays as files, memory-mapped back."""
    from lf_bench.rollout import rollout

    config, cal, row_methods, seeds = paper
    roll = rollout(config, seeds, row_methods, cal.by_method)
    back = roll.to_files(tmp_path).mapped()
    for name in ARRAYS:
        np.testing.assert_array_equal(getattr(back, name), getattr(roll, name), err_msg=name)
    part = back.take(range(5, 30), stop=80)
    np.testing.assert_array_equal(part.x_hat, roll.x_hat[:80, 5:30])
    with pytest.raises(ValueError, match="read-only"):
        back._segments[0].arrays["x_true"][0, 0] = 0.0


def test_compacted_runs_until_cut_and_calibration_runs_are_those_of_the_whole_batch(paper):
    from lf_bench.rollout import rollout

    config, cal, row_methods, seeds = paper
    kw = dict(until_cut=True)
    whole = rollout(config, seeds[:60], row_methods[:60], cal.by_method, **kw, compact=False)
    compacted = rollout(config, seeds[:60], row_methods[:60], cal.by_method, **kw)
    _assert_compacted_equal(compacted, whole)
    collector = [config.collector] * 30
    seeds = config.calibration_seeds()
    whole = rollout(config, seeds, collector, compact=False)
    compacted = rollout(config, seeds, collector)
    _assert_compacted_equal(compacted, whole)  # every row done before the end: none stepped
    for i in range(config.followers):
        for a, b in zip(compacted.cut_pairs(range(30), i), whole.cut_pairs(range(30), i),
                        strict=True):  # fmt: skip
            for u, v in zip(a, b, strict=True):
                np.testing.assert_array_equal(u, v)


def test_a_world_that_cannot_drop_rows_steps_them_all(paper, monkeypatch):
    from lf_bench.rollout import rollout

    config, cal, row_methods, seeds = paper
    whole = rollout(config, seeds[:60], row_methods[:60], cal.by_method, compact=False)
    monkeypatch.setattr(World, "keep", lambda self, rows: False)
    kept = rollout(config, seeds[:60], row_methods[:60], cal.by_method)
    for name in ARRAYS:
        np.testing.assert_array_equal(getattr(kept, name), getattr(whole, name), err_msg=name)


def test_a_compacted_chain_gives_the_numbers_of_the_whole_batch():
    """Two followers, each its own calibration: a row is done once both are cut (half the
    rows start with the second follower out of range, a quarter with both)."""
    from lf_bench.config import ProtocolConfig
    from lf_bench.rollout import rollout
    from lf_env.config import ScenarioConfig
    from safety_filters import RiskAwareMondrianCP

    world = WorldConfig(scenario=ScenarioConfig(init_l_range_m=(2.5, 3.5)))
    config = ProtocolConfig(world=world, followers=2, trials=1, calibration_runs=1, seed=3)
    margins = {
        "risk_aware": [
            RiskAwareMondrianCP.from_quantiles((0.1, 0.45), (0.01, 0.1, 0.45), q, 0.12)
            for q in ([0.2, 0.1, 0.05], [0.3, 0.15, 0.02])
        ]
    }
    methods = ["no_filter", "nominal", "risk_aware", "oracle"]
    row_methods = [m for m in methods for _ in range(16)]
    seeds = list(range(16)) * len(methods)
    whole = rollout(config, seeds, row_methods, margins, compact=False)
    compacted = rollout(config, seeds, row_methods, margins)
    _assert_compacted_equal(compacted, whole)
    for i in range(2):
        for a, b in zip(compacted.cut_pairs(range(len(seeds)), i),
                        whole.cut_pairs(range(len(seeds)), i), strict=True):  # fmt: skip
            for u, v in zip(a, b, strict=True):
                np.testing.assert_array_equal(u, v)


def _batch_axes(obj, b: int, seen=None) -> list[str]:
    """Names of the array attributes of ``obj`` (and of the objects it holds) with an axis
    of length ``b``."""
    seen = set() if seen is None else seen
    if id(obj) in seen or not hasattr(obj, "__dict__"):
        return []
    seen.add(id(obj))
    found = []
    for name, value in vars(obj).items():
        if isinstance(value, np.ndarray) and b in value.shape:
            found.append(f"{type(obj).__name__}.{name} {value.shape}")
        elif hasattr(value, "__dict__") and type(value).__module__.startswith("lf_env"):
            found += _batch_axes(value, b, seen)
    return found


def test_keep_leaves_no_array_of_the_old_batch_size():
    """Every per-world array of the world and its estimator is subset, so a state added
    later without a place in World.keep (or the estimator's keep) fails here."""
    b = 7  # a size no other axis of these arrays has
    world = World(HARD, b)
    ctrl = _controller(HARD)
    snap = world.reset(seeds=list(range(b)))
    for _ in range(5):
        snap = world.step(ctrl(snap.obs))
    before = _batch_axes(world, b)
    assert any("World._poses" in n for n in before) and any("Estimator" in n for n in before)
    assert world.keep([1, 4, 6])
    assert _batch_axes(world, b) == []
    world.step(ctrl(snap.obs[[1, 4, 6]]))
