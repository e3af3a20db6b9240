"""lf-bench's per-trial metrics: a trial's numbers are its own, whatever else is in the batch."""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest

from lf_bench import metrics
from lf_bench.config import ProtocolConfig
from lf_bench.metrics import trial_table
from lf_bench.protocol import collect, fit_calibrations
from lf_bench.rollout import rollout
from lf_env.geometry import wrap_angle
from lf_env.safe_set import barriers_and_min

FIELDS = ("e_l", "e_alpha", "mean_margin", "min_h", "mean_intervention")


@pytest.fixture(scope="module")
def mixed():
    """A two-follower rollout of unfiltered, filtered and margin rows (some fail early)."""
    config = ProtocolConfig(followers=2, calibration_runs=30, methods=("global_high",))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        cal = fit_calibrations(config, collect(config)).by_method
    methods = ["no_filter", "oracle", "global_high", "nominal"] * 3
    seeds = list(range(500, 500 + len(methods)))
    return rollout(config, seeds, methods, cal), methods, seeds


def _same(a: np.ndarray, b: np.ndarray) -> bool:
    return bool(np.all((a == b) | (np.isnan(a) & np.isnan(b))))


def test_a_trial_alone_gives_its_numbers_in_the_batch_bit_for_bit(mixed, monkeypatch):
    roll, methods, seeds = mixed
    whole = trial_table(roll, methods, seeds)
    for size in (1, 3, 5, 256):  # blocks of other sizes, a last block of one row
        monkeypatch.setattr(metrics, "_BLOCK_ROWS", size)
        blocked = trial_table(roll, methods, seeds)
        for name in FIELDS:
            assert _same(getattr(blocked, name), getattr(whole, name)), (size, name)
    for b in range(len(seeds)):
        alone = trial_table(roll.take([b]), [methods[b]], [seeds[b]])
        for name in FIELDS:
            assert _same(getattr(alone, name), getattr(whole, name)[b : b + 1]), (b, name)


def test_metrics_match_a_plain_reference(mixed):
    roll, methods, seeds = mixed
    table = trial_table(roll, methods, seeds)
    steps = roll.x_true.shape[0]
    h = barriers_and_min(roll.x_true, roll.safe_set, check_values=False)[1].min(-1)  # [T+1, B]
    assert len(set(roll.fail_step.tolist())) > 3  # trials end at several steps
    for b in range(len(seeds)):
        end = min(int(roll.fail_step[b]), steps - 1) + 1  # steps 0 .. failure
        x, sp = roll.x_true[:end, b], roll.setpoint[:end, b]
        e_l = [math.fsum(abs(x[t, i, 0] - sp[t, 0]) for i in range(2)) / 2 for t in range(end)]
        e_a = [
            math.fsum(abs(float(wrap_angle(x[t, i, 1] - sp[t, 1]))) for i in range(2)) / 2
            for t in range(end)
        ]
        assert table.e_l[b] == pytest.approx(math.fsum(e_l) / end, rel=1e-12)
        assert table.e_alpha[b] == pytest.approx(math.fsum(e_a) / end, rel=1e-12)
        assert table.min_h[b] == h[:end, b].min()
        margins = [
            roll.margin[t, b].mean() for t in range(end) if np.isfinite(roll.margin[t, b]).all()
        ]
        if margins:
            assert table.mean_margin[b] == pytest.approx(
                math.fsum(margins) / len(margins), rel=1e-12
            )
        else:
            assert np.isnan(table.mean_margin[b])
        filtered = roll.fallback[:end, b] >= 0
        if filtered.any():
            mean_u = math.fsum(roll.intervention[:end, b][filtered]) / filtered.sum()
            assert table.mean_intervention[b] == pytest.approx(mean_u, rel=1e-12)
        else:
            assert methods[b] == "no_filter" and np.isnan(table.mean_intervention[b])
