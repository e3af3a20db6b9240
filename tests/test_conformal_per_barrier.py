"""Tests for PerBarrierMondrianCP: the split fit, per-barrier margins, reports, save/load."""

from __future__ import annotations

import json
import math
import warnings
from fractions import Fraction

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from safety_filters.conformal import (
    BarrierScore,
    CalibrationFileError,
    ConformalWarning,
    GlobalCP,
    MarginSource,
    NormScore,
    PerBarrierMondrianCP,
    RiskAwareMondrianCP,
    load_calibration,
    risk_group,
    smooth_margin,
)
from safety_filters.conformal.mondrian import SCALE_FLOOR

TAU = (0.1, 0.45)
DELTAS = (0.01, 0.10, 0.45)
EPS = 0.12
# Range-like barriers on component 0, bearing-like ones on component 2 (with L = 2), none
# on component 1 (an error there never counts).
LIP = np.array([1.0, 1.0, 2.0, 2.0])


def barriers(x: np.ndarray) -> np.ndarray:
    return np.stack([x[..., 0], 1.5 - x[..., 0], 2 * x[..., 2] + 1.0, 1.0 - 2 * x[..., 2]], -1)


SCORE = BarrierScore(barriers, LIP)


def risk_first(x_hat: np.ndarray) -> np.ndarray:
    return x_hat[:, 0]


def _quiet(fn, *args, **kwargs):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConformalWarning)
        return fn(*args, **kwargs)


def simulate(rng, n, t_steps=30):
    x = rng.uniform(-0.1, 0.7, size=(n, t_steps, 3))
    sigma = np.array([0.08, 0.3, 0.01]) * (1 + 2 * (x[:, :, :1] < 0.1))
    return x, x + sigma * rng.normal(size=x.shape)


def oracle_rank(n: int, delta: float, plus_one: bool) -> int:
    """ceil((n + 1)(1 - delta)) (conformal) or ceil(n (1 - delta)) (empirical), exactly."""
    return math.ceil((n + int(plus_one)) * (1 - Fraction(str(delta))))


def reference_fit(x, x_hat, tau=TAU, deltas=DELTAS):
    """Steps 1-4 of the method by masks and sorting, independent of the implementation."""
    per_step = np.abs(barriers(x) - barriers(x_hat)) / LIP  # [N, T, n_b]
    h = x_hat[:, :, 0]
    edges = [-np.inf, *tau, np.inf]
    masks = [(h >= edges[r]) & (h < edges[r + 1]) for r in range(len(tau) + 1)]
    maxima = np.stack([np.where(m[..., None], per_step, -1.0).max(axis=1) for m in masks], 1)
    visited = np.stack([m.any(axis=1) for m in masks], axis=1)  # [N, R]
    even = np.arange(x.shape[0]) % 2 == 0
    n_groups, n_b = len(masks), LIP.size
    scales = np.ones((n_groups, n_b))
    pooled = [maxima[j, r] for j in np.flatnonzero(even) for r in range(n_groups) if visited[j, r]]
    for r in range(n_groups):
        rows = [maxima[j, r] for j in np.flatnonzero(even) if visited[j, r]] or pooled
        if rows:
            k = oracle_rank(len(rows), deltas[r], plus_one=False)
            scales[r] = [sorted(v[l] for v in rows)[k - 1] for l in range(n_b)]
    scales = np.maximum(scales, SCALE_FLOOR)
    q_hat = np.zeros(n_groups)
    counts = np.zeros(n_groups, dtype=int)
    for r in range(n_groups):
        e = sorted((maxima[j, r] / scales[r]).max() for j in np.flatnonzero(~even) if visited[j, r])
        k = oracle_rank(len(e), deltas[r], plus_one=True)
        q_hat[r] = e[k - 1] if k <= len(e) else math.inf
        counts[r] = len(e)
    return scales, q_hat, counts, visited[even].sum(axis=0)


# -------------------------------------------------------------------------------- fit


def test_fit_matches_independent_reference():
    rng = np.random.default_rng(21)
    x, x_hat = simulate(rng, 401)
    cp = _quiet(PerBarrierMondrianCP(TAU, DELTAS, EPS).fit, list(x), list(x_hat), risk_first,
                score=SCORE, source={"seed": 21})  # fmt: skip
    scales, q_hat, counts, scale_counts = reference_fit(x, x_hat)
    np.testing.assert_array_equal(cp.scales_, scales)
    np.testing.assert_array_equal(cp.quantiles_, q_hat)
    np.testing.assert_array_equal(cp.barrier_quantiles_, scales * q_hat[:, None])
    np.testing.assert_array_equal(cp.counts_, counts)
    np.testing.assert_array_equal(cp.scale_counts_, scale_counts)
    assert cp.n_barriers == 4 and cp.score_ == "barrier" and cp.source_ == {"seed": 21}
    assert cp.report_["n_trajectories"] == 401
    assert cp.report_["n_scale_trajectories"] == 201
    assert cp.report_["n_calibration_trajectories"] == 200
    assert [s.size for s in cp.scores_] == counts.tolist()
    # A range error does not tighten the bearing barriers: their margins are much smaller.
    assert np.all(cp.barrier_quantiles_[:, 2:] < 0.5 * cp.barrier_quantiles_[:, :2])


def test_group_without_scale_data_uses_pooled_scales_with_warning():
    rng = np.random.default_rng(5)
    x, x_hat = simulate(rng, 400)
    x_hat[::2, :, 0] = np.abs(x_hat[::2, :, 0]) + 0.1  # even trajectories never in group 0
    with pytest.warns(
        ConformalWarning, match=r"group 0 \(h < 0.1\) has no trajectory in the scale"
    ):
        cp = PerBarrierMondrianCP(TAU, DELTAS, EPS).fit(
            list(x), list(x_hat), risk_first, score=SCORE
        )
    scales, q_hat, counts, scale_counts = reference_fit(x, x_hat)
    assert scale_counts[0] == 0 and counts[0] > 0
    np.testing.assert_array_equal(cp.scales_, scales)
    np.testing.assert_array_equal(cp.quantiles_, q_hat)
    assert cp.report_["scale_fallback_groups"] == [0]


def test_no_scale_data_at_all_gives_unit_scales_and_floors_zero_errors():
    x = [np.full((5, 3), 0.3)]
    with pytest.warns(ConformalWarning):
        cp = PerBarrierMondrianCP(TAU, DELTAS, EPS).fit(x, x, risk_first, score=SCORE)
    # The one (even) trajectory has no error: its group's scales and the pooled ones that
    # the unvisited groups take are 0, floored.
    np.testing.assert_array_equal(cp.scales_, SCALE_FLOOR)
    assert cp.report_["floored_scales"] == [[r, l] for r in range(3) for l in range(4)]
    assert cp.report_["scale_fallback_groups"] == [0, 2]
    assert cp.report_["infinite_groups"] == [0, 1, 2]
    empty = _quiet(PerBarrierMondrianCP(TAU, DELTAS, EPS).fit, [], [], risk_first, score=SCORE)
    np.testing.assert_array_equal(empty.scales_, 1.0)
    assert np.isinf(empty.barrier_quantiles_).all()


def test_infinite_groups_warn_naming_the_calibration_half():
    rng = np.random.default_rng(2)
    x, x_hat = simulate(rng, 60)
    with pytest.warns(ConformalWarning) as record:
        cp = PerBarrierMondrianCP(TAU, DELTAS, EPS).fit(
            list(x), list(x_hat), risk_first, score=SCORE
        )
    messages = [str(w.message) for w in record]
    assert any(
        "group 0 (h < 0.1) has only n=30 trajectories in the calibration (odd-indexed) half" in m
        and "needs n >= 99" in m
        for m in messages
    )
    assert cp.report_["infinite_groups"] == [0]
    assert np.isinf(cp.barrier_quantiles_[0]).all()
    assert np.isfinite(cp.barrier_quantiles_[1:]).all()


def test_non_monotone_per_barrier_warns_and_reports():
    scales = [[1.0, 1.0], [1.0, 3.0], [1.0, 1.0]]
    with pytest.warns(ConformalWarning, match="non-monotone quantiles of barrier 1") as record:
        cp = PerBarrierMondrianCP.from_quantiles(TAU, DELTAS, [0.3, 0.2, 0.1], scales, EPS)
    assert len(record) == 1
    assert cp.report_["non_monotone"] == [[1, 0, 1]]
    np.testing.assert_allclose(cp.barrier_quantiles_, [[0.3, 0.3], [0.2, 0.6], [0.1, 0.1]])


def test_fit_and_coverage_validation():
    traj = [np.zeros((3, 3))] * 4
    for bad in (None, NormScore(), barriers):
        with pytest.raises(ValueError, match="score must be a BarrierScore"):
            PerBarrierMondrianCP(TAU, DELTAS, EPS).fit(traj, traj, risk_first, score=bad)
    with pytest.raises(ValueError, match="risk_fn must be callable"):
        PerBarrierMondrianCP(TAU, DELTAS, EPS).fit(traj, traj, None, score=SCORE)
    wrong = BarrierScore(lambda x: barriers(x)[:, :3], [1.0, 1.0])
    with pytest.raises(ValueError, match=r"trajectory 0: barriers returned shape \(3, 3\)"):
        PerBarrierMondrianCP(TAU, DELTAS, EPS).fit(traj, traj, risk_first, score=wrong)
    cp = _quiet(PerBarrierMondrianCP(TAU, DELTAS, EPS).fit, traj, traj, risk_first, score=SCORE)
    three = BarrierScore(lambda x: barriers(x)[:, :3], [1.0, 1.0, 1.0])
    with pytest.raises(ValueError, match="score has 3 barriers, the calibration 4"):
        cp.coverage(traj, traj, risk_first, score=three)
    with pytest.raises(RuntimeError, match="call fit\\(\\) or from_quantiles\\(\\) first"):
        PerBarrierMondrianCP(TAU, DELTAS, EPS).margin(0.2)
    assert PerBarrierMondrianCP(TAU, DELTAS, EPS).n_barriers is None


@pytest.mark.parametrize(
    ("quantiles", "scales", "counts", "scale_counts", "match"),
    [
        ([0.3, 0.2], [[1.0]] * 3, None, None, r"expected shape \(3,\)"),
        ([0.3, 0.2, 0.1], [1.0, 1.0, 1.0], None, None, r"shape \(3, n_b\).*got \(3,\)"),
        ([0.3, 0.2, 0.1], [[1.0]] * 2, None, None, r"shape \(3, n_b\).*got \(2, 1\)"),
        ([0.3, 0.2, 0.1], np.ones((3, 0)), None, None, r"n_b >= 1.*got \(3, 0\)"),
        ([0.3, 0.2, 0.1], [[1.0], [0.0], [1.0]], None, None, "positive and finite"),
        ([0.3, 0.2, 0.1], [[1.0], [math.inf], [1.0]], None, None, "positive and finite"),
        ([0.3, 0.2, 0.1], [[1.0]] * 3, [1, 2], None, "counts must have one entry per group"),
        ([0.3, 0.2, 0.1], [[1.0]] * 3, None, [1, -2, 3], r"scale_counts\[1\] must be a non-neg"),
        ([0.3, -0.2, 0.1], [[1.0]] * 3, None, None, "non-negative"),
    ],
)
def test_from_quantiles_validation(quantiles, scales, counts, scale_counts, match):
    with pytest.raises(ValueError, match=match):
        PerBarrierMondrianCP.from_quantiles(TAU, DELTAS, quantiles, scales, EPS, counts,
                                            scale_counts)  # fmt: skip


# ---------------------------------------------------------------------------- margins

Q = np.array([[0.3, 0.05], [0.2, 0.04], [0.1, 0.01]])  # monotone columns


def _cp():
    """Margins Q directly: unit normalised quantiles and Q as the scales."""
    return _quiet(PerBarrierMondrianCP.from_quantiles, TAU, 0.1, np.ones(3), Q, EPS)


@pytest.mark.parametrize("shape", [(), (5,), (2, 3)])
def test_margin_shape_is_h_shape_plus_barriers(shape):
    h = np.linspace(-0.2, 0.8, max(1, math.prod(shape))).reshape(shape)
    q, dq = _cp().margin(h)
    assert q.shape == dq.shape == (*shape, 2)
    for l in range(2):
        q_l, dq_l = smooth_margin(h, TAU, Q[:, l], EPS)
        np.testing.assert_array_equal(q[..., l], q_l)
        np.testing.assert_array_equal(dq[..., l], dq_l)


def test_per_barrier_margin_is_continuous_for_monotone_columns():
    h = np.linspace(-0.2, 1.0, 200_001)
    q, dq = _cp().margin(h)
    dh = h[1] - h[0]
    max_slope = np.abs(np.diff(Q, axis=0)).max(axis=0) / EPS
    assert np.all(np.abs(np.diff(q, axis=0)).max(axis=0) <= max_slope * dh * (1 + 1e-6))
    # By hand at the middle of the first buffer: halfway between groups 0 and 1.
    q_mid, dq_mid = _cp().margin(TAU[0] + EPS / 2)
    np.testing.assert_allclose(q_mid, [0.25, 0.045])
    np.testing.assert_allclose(dq_mid, [(0.2 - 0.3) / EPS, (0.04 - 0.05) / EPS])


@st.composite
def per_barrier_case(draw):
    n_thr = draw(st.integers(0, 3))
    gaps = draw(st.lists(st.floats(0.02, 1.0), min_size=n_thr, max_size=n_thr))
    tau = draw(st.floats(-1.0, 1.0)) + np.cumsum([0.0, *gaps])[:n_thr]
    eps = draw(st.floats(1e-3, 0.999)) * min(gaps[: n_thr - 1], default=1.0)
    n_b = draw(st.integers(1, 4))
    rows = st.lists(st.floats(1e-3, 10.0), min_size=n_b, max_size=n_b)
    scales = np.array(draw(st.lists(rows, min_size=n_thr + 1, max_size=n_thr + 1)))
    entry = st.one_of(st.floats(0.0, 10.0), st.just(math.inf))
    q_hat = draw(st.lists(entry, min_size=n_thr + 1, max_size=n_thr + 1))
    h = draw(st.lists(st.floats(-3.0, 3.0), min_size=1, max_size=30))
    return tuple(tau), eps, q_hat, scales, np.array(h + list(tau) + list(tau + eps))


@settings(max_examples=150, deadline=None)
@given(per_barrier_case())
def test_per_barrier_margin_never_below_active_group(case):
    tau, eps, q_hat, scales, h = case
    cp = _quiet(PerBarrierMondrianCP.from_quantiles, tau, 0.1, q_hat, scales, eps)
    q, dq = cp.margin(h)
    q_groups = np.where(np.isinf(q_hat)[:, None], math.inf, scales * np.array(q_hat)[:, None])
    active = q_groups[risk_group(h, tau)]  # [len(h), n_b]
    assert np.all(q >= active)
    assert not np.isnan(q).any() and not np.isnan(dq).any()
    lower = q_groups[np.maximum(risk_group(h, tau) - 1, 0)]
    assert np.all(q <= np.maximum(active, lower))


def test_group_union_bound_and_protocol():
    cp = _cp()
    h = np.linspace(-0.2, 1.0, 101)
    np.testing.assert_array_equal(cp.group(h), risk_group(h, TAU))
    assert isinstance(cp, MarginSource)
    assert cp.union_bound([0, 1, 2, 2]) == pytest.approx(0.7)
    assert cp.union_bound([]) == 1.0
    assert cp.n_barriers == 2
    with pytest.raises(ValueError, match="visited_groups must be in 0..2"):
        cp.union_bound([3])


def test_coverage_method_matches_independent_count():
    rng = np.random.default_rng(9)
    x, x_hat = simulate(rng, 300)
    cp = _quiet(
        PerBarrierMondrianCP(TAU, DELTAS, EPS).fit, list(x), list(x_hat), risk_first, score=SCORE
    )
    xt, xt_hat = simulate(rng, 200)
    report = cp.coverage(list(xt), list(xt_hat), risk_first, score=SCORE)
    per_step = np.abs(barriers(xt) - barriers(xt_hat)) / LIP
    h = xt_hat[:, :, 0]
    for r, m in enumerate([h < TAU[0], (h >= TAU[0]) & (h < TAU[1]), h >= TAU[1]]):
        visited = m.any(axis=1)
        ok = np.where(m[..., None], per_step <= cp.barrier_quantiles_[r], True)  # [N, T, n_b]
        assert report["visits"][r] == visited.sum()
        assert report["covered"][r] == (ok.all(axis=(1, 2)) & visited).sum()
        np.testing.assert_array_equal(
            report["covered_by_barrier"][r], (ok.all(axis=1) & visited[:, None]).sum(axis=0)
        )
        assert report["rate"][r] == pytest.approx(report["covered"][r] / visited.sum())


# -------------------------------------------------------------------------- save/load


def _saved(tmp_path):
    cp = _quiet(
        PerBarrierMondrianCP.from_quantiles,
        TAU,
        DELTAS,
        [math.inf, 1.1, 1.05],
        [[0.3, 0.05], [0.2, 0.04], [0.1, SCALE_FLOOR]],
        EPS,
        [40, 150, 140],
        [0, 150, 141],
        source={"seed": 3},
    )
    path = tmp_path / "pb.json"
    cp.save(path)
    return cp, path


def test_save_load_round_trip(tmp_path):
    cp, path = _saved(tmp_path)
    raw = json.loads(path.read_text())
    assert raw["kind"] == "per_barrier_mondrian" and raw["score"] == "barrier"
    assert raw["version"] == 2 and raw["quantiles"][0] == "inf"
    loaded = _quiet(load_calibration, path)
    assert isinstance(loaded, PerBarrierMondrianCP)
    assert not isinstance(loaded, RiskAwareMondrianCP)
    for attr in ("barrier_quantiles_", "quantiles_", "scales_", "counts_", "scale_counts_"):
        np.testing.assert_array_equal(getattr(loaded, attr), getattr(cp, attr))
    assert loaded.thresholds == cp.thresholds and loaded.miscoverage == cp.miscoverage
    assert loaded.buffer == cp.buffer and loaded.source_ == {"seed": 3}
    assert loaded.created_ == cp.created_ and loaded.n_barriers == 2
    assert loaded.report_["floored_scales"] == [[2, 1]]
    assert loaded.report_["scale_fallback_groups"] == [0]
    h = np.linspace(-0.2, 1.0, 51)
    np.testing.assert_array_equal(loaded.margin(h)[0], cp.margin(h)[0])
    _quiet(PerBarrierMondrianCP.load, path)
    with pytest.raises(CalibrationFileError, match="expected 'risk_aware_mondrian'"):
        _quiet(RiskAwareMondrianCP.load, path)
    RiskAwareMondrianCP.from_quantiles(TAU, DELTAS, [0.3, 0.2, 0.1], EPS).save(tmp_path / "r.json")
    with pytest.raises(CalibrationFileError, match="expected 'per_barrier_mondrian'"):
        PerBarrierMondrianCP.load(tmp_path / "r.json")


def test_fitted_round_trip_is_float_exact(tmp_path):
    rng = np.random.default_rng(4)
    x, x_hat = simulate(rng, 300)
    cp = _quiet(
        PerBarrierMondrianCP(TAU, DELTAS, EPS).fit, list(x), list(x_hat), risk_first, score=SCORE
    )
    cp.save(tmp_path / "fit.json")
    loaded = _quiet(load_calibration, tmp_path / "fit.json")
    np.testing.assert_array_equal(loaded.barrier_quantiles_, cp.barrier_quantiles_)
    np.testing.assert_array_equal(loaded.scale_counts_, cp.scale_counts_)


def test_every_kind_round_trips(tmp_path):
    kinds = [
        RiskAwareMondrianCP.from_quantiles(TAU, DELTAS, [0.3, 0.2, 0.1], EPS, score="barrier"),
        GlobalCP.from_quantile(0.1, 0.25, count=40, score="barrier"),
        _cp(),
    ]
    for i, cp in enumerate(kinds):
        path = tmp_path / f"{i}.json"
        cp.save(path)
        loaded = load_calibration(path)
        assert type(loaded) is type(cp) and loaded.score_ == cp.score_ == "barrier"
        h = np.linspace(-0.5, 1.0, 31)
        np.testing.assert_array_equal(loaded.margin(h)[0], cp.margin(h)[0])


@pytest.mark.parametrize(
    ("key", "value", "match"),
    [
        ("scales", None, r"missing keys \['scales'\]"),
        ("scale_counts", None, r"missing keys \['scale_counts'\]"),
        ("scales", [[0.3, 0.05], [0.2, 0.04]], r"scales must have shape \(3, n_b\)"),
        ("scales", [[0.3, 0.05], [0.2], [0.1, 0.1]], "rows must be non-empty and of one length"),
        ("scales", [[], [], []], "rows must be non-empty"),
        ("scales", [], "'scales' must be a non-empty list of lists"),
        ("scales", "1.0", "'scales' must be a non-empty list of lists"),
        ("scales", [[0.3, "x"], [0.2, 0.04], [0.1, 0.1]], r"scales\[0\]\[1\] must be a number"),
        ("scales", [0.3, 0.2, 0.1], r"'scales\[0\]' must be a list"),
        ("scales", [[0.3, -1.0], [0.2, 0.04], [0.1, 0.1]], "scales must be positive"),
        ("scale_counts", [1, 2], "scale_counts must have one entry per group"),
        ("scale_counts", [1, 2.5, 3], "'scale_counts' must be a list of non-negative integers"),
        ("score", "norm", "a per-barrier calibration is barrier-scored, got score 'norm'"),
        ("version", 1, r"unsupported version 1 \(this reader understands version 2\)"),
        ("buffer", "0.1", "'buffer' must be a number"),
    ],
)
def test_load_corrupted_per_barrier_file(tmp_path, key, value, match):
    _, path = _saved(tmp_path)
    raw = json.loads(path.read_text())
    if value is None:
        del raw[key]
    else:
        raw[key] = value
    if key == "version":
        del raw["score"]
    path.write_text(json.dumps(raw))
    with pytest.raises(CalibrationFileError, match=match) as info:
        _quiet(load_calibration, path)
    assert str(path) in str(info.value)
