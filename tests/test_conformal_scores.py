"""Tests for the pluggable nonconformity scores and what records them (score_, file v2)."""

from __future__ import annotations

import json
import math
import warnings

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from safety_filters.conformal import (
    FORMAT_VERSION,
    BarrierScore,
    CalibrationFileError,
    ConformalWarning,
    GlobalCP,
    NormScore,
    RiskAwareMondrianCP,
    load_calibration,
    trajectory_scores,
)

TAU = (0.1, 0.45)
DELTAS = (0.01, 0.10, 0.45)
EPS = 0.12


def _paper_cp():
    """The risk-aware calibration with the paper's settings."""
    return RiskAwareMondrianCP(TAU, DELTAS, EPS)


def risk_first(x_hat: np.ndarray) -> np.ndarray:
    return x_hat[:, 0]


def _quiet(fn, *args, **kwargs):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConformalWarning)
        return fn(*args, **kwargs)


# Linear barriers a_l . x + b_l have Lipschitz constant ||a_l||; sin(a . x) has ||a|| too.
A = np.array([[1.0, 0.0, 0.0], [0.0, 2.0, 0.0], [1.0, 0.0, 1.0]])
B = np.array([-0.5, 0.0, 0.0])


def linear_barriers(x: np.ndarray) -> np.ndarray:
    return x @ A.T + B


LIN_LIP = np.linalg.norm(A, axis=1)


# ------------------------------------------------------------------------ the scores


def test_barrier_score_by_hand():
    x = np.array([[1.0, 2.0, 0.0]])
    x_hat = np.array([[1.2, 1.5, 0.3]])
    score = BarrierScore(linear_barriers, LIN_LIP)
    # h1 = x0 - 0.5: |1.0 - 1.2| / 1 = 0.2; h2 = 2 x1: |4 - 3| / 2 = 0.5;
    # h3 = x0 + x2: |1.0 - 1.5| / sqrt(2) = 0.35355...
    np.testing.assert_allclose(score.per_barrier(x, x_hat), [[0.2, 0.5, 0.5 / math.sqrt(2)]])
    np.testing.assert_allclose(score(x, x_hat), [0.5])
    np.testing.assert_allclose(NormScore()(x, x_hat), [math.sqrt(0.04 + 0.25 + 0.09)])
    assert score.name == "barrier" and NormScore().name == "norm"
    assert score.n_barriers == 3


@pytest.mark.parametrize("lead", [(), (5,), (2, 3)])
def test_scores_take_leading_axes(lead):
    rng = np.random.default_rng(1)
    x = rng.normal(size=(*lead, 3))
    x_hat = x + rng.normal(scale=0.1, size=x.shape)
    score = BarrierScore(linear_barriers, LIN_LIP)
    assert score(x, x_hat).shape == lead
    assert score.per_barrier(x, x_hat).shape == (*lead, 3)
    assert NormScore()(x, x_hat).shape == lead
    np.testing.assert_allclose(NormScore()(x, x_hat), np.linalg.norm(x - x_hat, axis=-1))
    flat = score.per_barrier(x.reshape(-1, 3), x_hat.reshape(-1, 3))
    np.testing.assert_array_equal(score.per_barrier(x, x_hat).reshape(-1, 3), flat)


def test_trajectory_scores_with_barrier_score_by_hand():
    # Risk from x_hat[:, 0]; steps in groups 2, 1, 0, 1.
    x_hat = np.array([[0.5, 0, 0], [0.3, 0, 0], [0.05, 0, 0], [0.3, 0, 0]])
    x = x_hat + np.array([[0.1, 0, 0], [0, 0.2, 0], [0, 0, 0.4], [0.3, 0, 0]])
    score = BarrierScore(linear_barriers, LIN_LIP)
    scores = trajectory_scores([x], [x_hat], TAU, risk_first, score=score)
    # Step errors in barrier units: [0.1, 0.2, 0.4 / sqrt(2), 0.3] (the max over barriers).
    np.testing.assert_allclose(scores[0], [0.4 / math.sqrt(2)])
    np.testing.assert_allclose(scores[1], [0.3])
    np.testing.assert_allclose(scores[2], [0.1])
    norm = trajectory_scores([x], [x_hat], TAU, risk_first)
    np.testing.assert_allclose(norm[0], [0.4])


@pytest.mark.parametrize(
    ("barriers", "lipschitz", "match"),
    [
        ("not callable", [1.0], "barriers must be callable"),
        (linear_barriers, [], r"non-empty 1-D sequence.*got shape \(0,\)"),
        (linear_barriers, [[1.0, 1.0]], r"non-empty 1-D.*got shape \(1, 2\)"),
        (linear_barriers, [1.0, 0.0, 1.0], "positive and finite"),
        (linear_barriers, [1.0, -2.0, 1.0], "positive and finite"),
        (linear_barriers, [1.0, math.inf, 1.0], "positive and finite"),
        (linear_barriers, [1.0, math.nan, 1.0], "positive and finite"),
    ],
)
def test_barrier_score_init_validation(barriers, lipschitz, match):
    with pytest.raises(ValueError, match=match):
        BarrierScore(barriers, lipschitz)


def test_barrier_score_call_validation():
    score = BarrierScore(linear_barriers, [1.0, 1.0])  # 3 barriers returned, 2 constants
    x = np.zeros((4, 3))
    with pytest.raises(ValueError, match=r"returned shape \(4, 3\) for the true states.*\(4, 2\)"):
        score(x, x)
    nan_at = BarrierScore(lambda x: np.where(x[:, :2] > 0.5, np.nan, x[:, :2]), [1.0, 1.0])
    x_hat = np.zeros((4, 3))
    x_hat[2, 1] = 1.0
    with pytest.raises(
        ValueError, match="returned nan for the estimated state at step 2, barrier 1"
    ):
        nan_at(np.zeros((4, 3)), x_hat)
    with pytest.raises(ValueError, match="same shape"):
        NormScore()(np.zeros((4, 3)), np.zeros((4, 2)))
    with pytest.raises(ValueError, match="same shape"):
        NormScore()(0.0, 0.0)
    # Inside a fit the message names the trajectory.
    traj = [np.zeros((3, 3)), np.zeros((3, 3))]
    with pytest.raises(ValueError, match="trajectory 0: barriers returned shape"):
        _paper_cp().fit(traj, traj, risk_first, score=score)
    # A batch that fails is retried trajectory by trajectory to name the first bad one.
    nan_in_second = BarrierScore(lambda x: np.where(x[:, :1] > 0.5, np.nan, x[:, :1]), [1.0])
    ones = [np.zeros((3, 3)), np.ones((2, 3))]
    with pytest.raises(ValueError, match="trajectory 1: barriers returned nan for the true"):
        trajectory_scores(ones, ones, TAU, risk_first, score=nan_in_second)
    for bad in ("barrier", NormScore, object()):
        with pytest.raises(ValueError, match="score must be None, NormScore"):
            _paper_cp().fit(traj, traj, risk_first, score=bad)
        with pytest.raises(ValueError, match="score must be None, NormScore"):
            trajectory_scores(traj, traj, TAU, risk_first, score=bad)


# ------------------------------------------------- barrier quantiles <= norm quantiles


@st.composite
def calibration_case(draw):
    """Random trajectories, random barriers with true Lipschitz constants, random groups."""
    seed = draw(st.integers(0, 2**32 - 1))
    rng = np.random.default_rng(seed)
    n_traj = draw(st.integers(0, 60))
    n_dim = draw(st.integers(1, 4))
    n_b = draw(st.integers(1, 5))
    lengths = rng.integers(0, 12, size=n_traj)
    if n_traj and lengths.max() < n_dim:
        # fit reads a set of [T, n] arrays all shorter than n > 3 as transposed and refuses it.
        lengths[0] = n_dim
    scale = draw(st.sampled_from([0.0, 1e-3, 0.1, 1.0]))
    x = [rng.normal(size=(t, n_dim)) for t in lengths]
    # Some components error-free: the barrier score ignores what no barrier sees.
    mask = rng.random(n_dim) < 0.7
    x_hat = [xi + scale * mask * rng.standard_t(3, size=xi.shape) for xi in x]
    a = rng.normal(size=(n_b, n_dim))
    a[rng.random(a.shape) < 0.3] = 0.0
    a[np.all(a == 0, axis=1), 0] = 1.0
    b = rng.normal(size=n_b)
    nonlinear = draw(st.booleans())
    # L_l >= ||a_l||: a larger constant is still a Lipschitz constant.
    lip = np.linalg.norm(a, axis=1) * draw(st.sampled_from([1.0, 1.0, 2.5]))

    def barriers(xs: np.ndarray) -> np.ndarray:
        lin = xs @ a.T + b
        return np.sin(lin) if nonlinear else lin

    n_thr = draw(st.integers(0, 2))
    tau = np.sort(rng.uniform(-1.0, 1.0, size=n_thr))
    if n_thr == 2 and tau[1] - tau[0] < 0.05:
        tau[1] = tau[0] + 0.05
    deltas = [draw(st.sampled_from([0.01, 0.05, 0.1, 0.3, 0.45])) for _ in range(n_thr + 1)]
    return x, x_hat, BarrierScore(barriers, lip), tuple(tau), deltas


# Up to rounding in h_l(x) - h_l(x_hat) (an ulp of the barrier values, here O(1)).
ROUNDING = 1e-12


@settings(max_examples=150, deadline=None)
@given(calibration_case())
def test_barrier_quantiles_never_exceed_norm_quantiles(case):
    x, x_hat, score, tau, deltas = case
    buffer = 0.01
    norm = _quiet(RiskAwareMondrianCP(tau, deltas, buffer).fit, x, x_hat, risk_first)
    barrier = _quiet(
        RiskAwareMondrianCP(tau, deltas, buffer).fit, x, x_hat, risk_first, score=score
    )
    np.testing.assert_array_equal(barrier.counts_, norm.counts_)
    for s_b, s_n in zip(barrier.scores_, norm.scores_, strict=True):
        assert np.all(s_b <= s_n + ROUNDING)
    inf = np.isinf(norm.quantiles_)
    np.testing.assert_array_equal(np.isinf(barrier.quantiles_), inf)
    assert np.all(barrier.quantiles_[~inf] <= norm.quantiles_[~inf] + ROUNDING)
    g_norm = _quiet(GlobalCP(deltas[0]).fit, x, x_hat)
    g_barrier = _quiet(GlobalCP(deltas[0]).fit, x, x_hat, score=score)
    assert g_barrier.count_ == g_norm.count_
    assert g_barrier.quantile_ <= g_norm.quantile_ + ROUNDING or math.isinf(g_norm.quantile_)


def test_barrier_quantiles_equal_norm_quantiles_for_errors_along_a_barrier():
    rng = np.random.default_rng(4)
    x = [rng.uniform(-0.2, 0.8, size=(30, 3)) for _ in range(300)]
    x_hat = []
    for xi in x:
        e = np.zeros_like(xi)
        e[:, 0] = rng.normal(scale=0.05, size=xi.shape[0])  # only along the gradient e_0
        x_hat.append(xi + e)
    # h = (x0, -x0): the error is along both gradients, so the scores agree exactly.
    score = BarrierScore(lambda xs: np.stack([xs[:, 0], -xs[:, 0]], axis=1), [1.0, 1.0])
    norm = _quiet(_paper_cp().fit, x, x_hat, risk_first)
    barrier = _quiet(_paper_cp().fit, x, x_hat, risk_first, score=score)
    assert np.isfinite(norm.quantiles_).all()
    np.testing.assert_array_equal(barrier.quantiles_, norm.quantiles_)
    for s_b, s_n in zip(barrier.scores_, norm.scores_, strict=True):
        np.testing.assert_array_equal(s_b, s_n)
    # And with no error at all both are zero.
    zero = _quiet(_paper_cp().fit, x, x, risk_first, score=score)
    np.testing.assert_array_equal(zero.quantiles_, 0.0)


def test_barrier_score_ignores_an_error_no_barrier_sees():
    # The alpha-like component 1 carries all the error; the barriers read 0 and 2 only.
    rng = np.random.default_rng(8)
    x = [rng.uniform(0.0, 0.6, size=(20, 3)) for _ in range(200)]
    x_hat = [xi + np.array([0.0, 1.0, 0.0]) * rng.normal(size=(20, 1)) for xi in x]
    score = BarrierScore(lambda xs: xs[:, [0, 2]], [1.0, 1.0])
    cp = _quiet(_paper_cp().fit, x, x_hat, risk_first, score=score)
    np.testing.assert_array_equal(cp.quantiles_, [0.0, 0.0, 0.0])
    norm = _quiet(_paper_cp().fit, x, x_hat, risk_first)
    assert np.all(norm.quantiles_ > 1.0)


# ----------------------------------------------------- the recorded score and coverage


def _sim(rng, n):
    x = rng.uniform(-0.1, 0.7, size=(n, 25, 3))
    return x, x + rng.normal(scale=0.05, size=x.shape)


def test_fit_records_score_and_coverage_needs_it():
    rng = np.random.default_rng(11)
    x, x_hat = _sim(rng, 300)
    score = BarrierScore(linear_barriers, LIN_LIP)
    cp = _quiet(_paper_cp().fit, list(x), list(x_hat), risk_first, score=score)
    assert cp.score_ == "barrier"
    assert _quiet(_paper_cp().fit, list(x), list(x_hat), risk_first).score_ == "norm"
    assert GlobalCP(0.1).fit(list(x), list(x_hat), score=score).score_ == "barrier"
    xt, xt_hat = _sim(rng, 200)
    with pytest.raises(ValueError, match="certifies the 'barrier' score.*got 'norm'"):
        cp.coverage(list(xt), list(xt_hat), risk_first)
    report = cp.coverage(list(xt), list(xt_hat), risk_first, score=score)
    per_step = np.abs(linear_barriers(xt) - linear_barriers(xt_hat)) / LIN_LIP
    err = per_step.max(axis=-1)
    h = xt_hat[:, :, 0]
    for r, m in enumerate([h < TAU[0], (h >= TAU[0]) & (h < TAU[1]), h >= TAU[1]]):
        visited = m.any(axis=1)
        e = np.where(m, err, -np.inf).max(axis=1)[visited]
        assert report["visits"][r] == visited.sum()
        assert report["covered"][r] == int((e <= cp.quantiles_[r]).sum())
    assert "score='barrier'" in repr(cp)


def test_from_quantiles_score_name_validation():
    cp = RiskAwareMondrianCP.from_quantiles(TAU, DELTAS, [0.3, 0.2, 0.1], EPS, score="barrier")
    assert cp.score_ == "barrier"
    with pytest.raises(ValueError, match=r"score must be one of \['norm', 'barrier'\], got 'l2'"):
        RiskAwareMondrianCP.from_quantiles(TAU, DELTAS, [0.3, 0.2, 0.1], EPS, score="l2")
    with pytest.raises(ValueError, match="score must be one of"):
        GlobalCP.from_quantile(0.1, 0.2, score=None)


# ------------------------------------------------------------------------- file format


def test_score_round_trips_through_the_file(tmp_path):
    cp = RiskAwareMondrianCP.from_quantiles(TAU, DELTAS, [0.3, 0.2, 0.1], EPS, score="barrier")
    cp.save(tmp_path / "b.json")
    raw = json.loads((tmp_path / "b.json").read_text())
    assert raw["version"] == FORMAT_VERSION == 2 and raw["score"] == "barrier"
    assert load_calibration(tmp_path / "b.json").score_ == "barrier"
    g = GlobalCP.from_quantile(0.1, 0.2, score="barrier")
    g.save(tmp_path / "g.json")
    assert GlobalCP.load(tmp_path / "g.json").score_ == "barrier"


def test_version_1_files_are_refused_naming_the_version(tmp_path):
    """One format: a file of the version before ``score`` existed is refused, not guessed."""
    path = tmp_path / "ra.json"
    RiskAwareMondrianCP.from_quantiles(TAU, DELTAS, [0.3, 0.2, 0.05], EPS).save(path)
    raw = {k: v for k, v in json.loads(path.read_text()).items() if k != "score"}
    path.write_text(json.dumps({**raw, "version": 1}))
    with pytest.raises(CalibrationFileError, match=r"unsupported version 1 \(.*version 2\)"):
        load_calibration(path)


@pytest.mark.parametrize(
    ("edit", "match"),
    [
        (lambda raw: {k: v for k, v in raw.items() if k != "score"}, r"missing keys \['score'\]"),
        (lambda raw: {**raw, "score": "l2"}, r"score must be one of \['norm', 'barrier'\]"),
        (lambda raw: {**raw, "score": None}, "score must be one of"),
        (lambda raw: {**raw, "version": 0}, r"unsupported version 0 .*version 2"),
    ],
)
def test_bad_score_or_version_in_file(tmp_path, edit, match):
    path = tmp_path / "cal.json"
    RiskAwareMondrianCP.from_quantiles(TAU, DELTAS, [0.3, 0.2, 0.1], EPS).save(path)
    path.write_text(json.dumps(edit(json.loads(path.read_text()))))
    with pytest.raises(CalibrationFileError, match=match) as info:
        load_calibration(path)
    assert str(path) in str(info.value)
