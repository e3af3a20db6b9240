"""Tests for safety_filters.conformal: exact ranks, taxonomy, coverage, margin, save/load."""

from __future__ import annotations

import json
import math
import os
import warnings
from decimal import Decimal
from fractions import Fraction
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.stats import binomtest

from safety_filters.conformal import (
    BarrierScore,
    CalibrationFileError,
    ConformalWarning,
    GlobalCP,
    MarginSource,
    PerBarrierMondrianCP,
    RiskAwareMondrianCP,
    ZeroMargin,
    check_compatible,
    conformal_quantile,
    conformal_rank,
    load_calibration,
    min_calibration_size,
    risk_group,
    smooth_margin,
    trajectory_scores,
)
from safety_filters.conformal import io as cf_io

TAU = (0.1, 0.45)
DELTAS = (0.01, 0.10, 0.45)
EPS = 0.12


def _paper_cp():
    """The risk-aware calibration with the paper's settings."""
    return RiskAwareMondrianCP(TAU, DELTAS, EPS)


def risk_first(x_hat: np.ndarray) -> np.ndarray:
    """Risk indicator of the synthetic trajectories: the first state component."""
    return x_hat[:, 0]


def oracle_rank(n: int, delta: Fraction) -> int:
    """ceil((n + 1)(1 - delta)) in pure integer arithmetic."""
    num = (n + 1) * (delta.denominator - delta.numerator)
    return -(-num // delta.denominator)


# ------------------------------------------------------------------------------- ranks

GRID_DELTAS = [(i / 100, Fraction(i, 100)) for i in range(1, 100)] + [
    (0.005, Fraction(5, 1000)),
    (0.125, Fraction(1, 8)),
]


def test_rank_matches_fraction_oracle_on_grid():
    mismatched_naive = 0
    for n in range(501):
        for delta, exact in GRID_DELTAS:
            k = conformal_rank(n, delta)
            assert k == oracle_rank(n, exact), (n, delta)
            assert k == math.ceil((n + 1) * (1 - exact))
            mismatched_naive += math.ceil((n + 1) * (1 - delta)) != k
    # The naive float formula is off by one in hundreds of cases of this grid alone.
    assert mismatched_naive > 100


def test_rank_float_trap_n24_delta044():
    assert conformal_rank(24, 0.44) == 14
    assert math.ceil((24 + 1) * (1 - 0.44)) == 15  # the trap the exact formula avoids
    scores = np.arange(1.0, 25.0)
    assert conformal_quantile(scores, 0.44) == 14.0


@pytest.mark.parametrize(
    ("n", "delta", "k"),
    [(9, 0.1, 9), (8, 0.1, 9), (99, 0.01, 99), (98, 0.01, 99), (0, 0.5, 1), (2, 0.45, 2)],
)
def test_rank_boundaries_k_equals_n_and_n_plus_one(n, delta, k):
    assert conformal_rank(n, delta) == k
    finite = math.isfinite(_quiet(conformal_quantile, np.linspace(0.0, 1.0, n) if n else [], delta))
    assert finite == (k <= n)


def test_rank_accepts_exact_types():
    assert conformal_rank(2, Fraction(1, 3)) == 2
    assert conformal_rank(24, Decimal("0.44")) == 14
    assert conformal_rank(np.int64(24), np.float64(0.44)) == 14


def test_min_calibration_size_matches_brute_force():
    for delta, _ in GRID_DELTAS:
        n_min = min_calibration_size(delta)
        assert conformal_rank(n_min, delta) <= n_min
        assert all(conformal_rank(n, delta) > n for n in range(n_min))
    assert [min_calibration_size(d) for d in DELTAS] == [99, 9, 2]


@pytest.mark.parametrize(
    ("n", "delta", "match"),
    [
        (-1, 0.1, "non-negative integer, got -1"),
        (3.0, 0.1, "non-negative integer, got 3.0"),
        (True, 0.1, "non-negative integer"),
        (5, 0.0, r"open interval \(0, 1\), got 0.0"),
        (5, 1.0, r"open interval \(0, 1\), got 1.0"),
        (5, -0.2, r"open interval \(0, 1\)"),
        (5, float("nan"), r"open interval \(0, 1\), got nan"),
        (5, float("inf"), r"open interval \(0, 1\)"),
        (5, Decimal("NaN"), r"open interval \(0, 1\)"),
        (5, Fraction(3, 2), r"open interval \(0, 1\)"),
        (5, "0.1", "real number"),
        (5, True, "real number"),
    ],
)
def test_rank_validation(n, delta, match):
    with pytest.raises(ValueError, match=match):
        conformal_rank(n, delta)


# ---------------------------------------------------------------------------- quantile


def _quiet(fn, *args, **kwargs):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConformalWarning)
        return fn(*args, **kwargs)


def test_quantile_matches_independent_sorted_implementation():
    rng = np.random.default_rng(1)
    for n in [1, 2, 5, 24, 57, 100, 313]:
        scores = rng.exponential(size=n).tolist()
        for delta, exact in GRID_DELTAS[::7]:
            k = oracle_rank(n, exact)
            expected = sorted(scores)[k - 1] if k <= n else math.inf
            assert _quiet(conformal_quantile, scores, delta) == expected


def test_quantile_infinite_with_warning_when_rank_exceeds_n():
    with pytest.warns(ConformalWarning, match=r"k=9 > n=8.*at least 9 scores"):
        assert conformal_quantile(np.ones(8), 0.1) == math.inf
    with pytest.warns(ConformalWarning, match="n=0"):
        assert conformal_quantile([], 0.5) == math.inf


@pytest.mark.parametrize(
    ("scores", "match"),
    [
        (np.ones((2, 3)), r"1-D, got shape \(2, 3\)"),
        ([1.0, float("nan")], "finite, got nan at index 1"),
        ([1.0, float("inf")], "finite, got inf at index 1"),
        ([0.5, -0.1], "non-negative.*-0.1 at index 1"),
    ],
)
def test_quantile_validation(scores, match):
    with pytest.raises(ValueError, match=match):
        conformal_quantile(scores, 0.1)


# ---------------------------------------------------------------------------- taxonomy


def test_risk_group_boundaries_and_shapes():
    h = np.array([-1.0, 0.0, 0.0999, 0.1, 0.2, 0.45, 0.46, np.inf, -np.inf])
    np.testing.assert_array_equal(risk_group(h, TAU), [0, 0, 0, 1, 1, 2, 2, 2, 0])
    h2 = h[:8].reshape(2, 4)
    assert risk_group(h2, TAU).shape == (2, 4)
    assert risk_group(0.1, TAU).shape == ()
    assert int(risk_group(0.1, TAU)) == 1
    np.testing.assert_array_equal(risk_group([-5.0, 5.0], ()), [0, 0])


@pytest.mark.parametrize(
    ("h", "thresholds", "match"),
    [
        ([0.2, np.nan], TAU, r"NaN \(first at index \(1,\)\)"),
        ([0.2], (0.45, 0.1), "strictly increasing"),
        ([0.2], (0.1, 0.1), "strictly increasing"),
        ([0.2], (0.1, np.inf), "finite"),
        ([0.2], [[0.1, 0.2]], "1-D"),
    ],
)
def test_risk_group_validation(h, thresholds, match):
    with pytest.raises(ValueError, match=match):
        risk_group(h, thresholds)


def test_trajectory_scores_group_maxima_by_hand():
    # Risk path h = x_hat[:, 0]; errors only in the second component so h is unaffected.
    x_hat = np.array([[0.5, 0, 0], [0.3, 0, 0], [0.05, 0, 0], [0.3, 0, 0], [0.1, 0, 0]])
    err = np.array([0.01, 0.2, 0.5, 0.3, 0.4])
    x = x_hat.copy()
    x[:, 1] += err
    x_hat2 = np.array([[0.6, 0, 0], [0.7, 0, 0]])
    x2 = x_hat2 + np.array([[0, 0.05, 0], [0, 0.02, 0]])
    scores = trajectory_scores([x, x2], [x_hat, x_hat2], TAU, risk_first)
    # Trajectory 0 visits groups 2 (0.5), 1 (0.3, 0.3, 0.1 exactly at tau -> group 1), 0.
    np.testing.assert_allclose(scores[0], [0.5])
    np.testing.assert_allclose(scores[1], [0.4])
    np.testing.assert_allclose(scores[2], [0.01, 0.05])


def test_trajectory_scores_zero_length_contributes_nothing():
    scores = trajectory_scores([np.zeros((0, 3))], [np.zeros((0, 3))], TAU, risk_first)
    assert [s.size for s in scores] == [0, 0, 0]


def test_trajectory_scores_of_ragged_runs_equal_a_per_trajectory_reference():
    """Runs of different lengths (empty ones included) scored in one pass: each group's
    maxima are those of a plain loop over each trajectory's own steps, bit for bit."""
    rng = np.random.default_rng(11)
    lengths = [0, 1, 7, 30, 0, 12, 3]
    trues = [rng.uniform(0.0, 0.8, (t, 3)) for t in lengths]
    ests = [x + rng.normal(0, 0.05, x.shape) for x in trues]
    score = BarrierScore(lambda x: np.stack([x[:, 0], 1 - x[:, 2]], axis=-1), [1.0, 2.0])
    for s in (None, score):
        step = s or (lambda x, xh: np.linalg.norm(x - xh, axis=1))
        expected = [[], [], []]
        for x, xh in zip(trues, ests, strict=True):
            if not len(x):
                continue
            g, e = risk_group(risk_first(xh), TAU), step(x, xh)
            for r in range(3):
                if (g == r).any():
                    expected[r].append(e[g == r].max())
        got = trajectory_scores(trues, ests, TAU, risk_first, score=s)
        for r in range(3):
            np.testing.assert_array_equal(got[r], expected[r])


def _traj(t=4, n=3, fill=0.3):
    return np.full((t, n), fill)


@pytest.mark.parametrize(
    ("true", "est", "fn", "match"),
    [
        ([_traj()], [_traj()], None, "risk_fn must be callable"),
        ([_traj(), _traj()], [_traj()], risk_first, "2 true and 1 estimated"),
        ([np.zeros(4)], [np.zeros(4)], risk_first, r"trajectory 0: expected \[T, n\]"),
        ([_traj()], [_traj(t=5)], risk_first, "trajectory 0: true shape .* differ"),
        ([_traj(), _traj(n=2)], [_traj(), _traj(n=2)], risk_first, "trajectory 1: state dim"),
        (
            [_traj(), np.where(np.eye(4, 3) > 0, np.nan, 0.3)],
            [_traj(), _traj()],
            risk_first,
            "trajectory 1: true state is not finite",
        ),
        (
            [_traj()],
            [np.where(np.eye(4, 3) > 0, np.inf, 0.3)],
            risk_first,
            "trajectory 0: estimated state is not finite",
        ),
        ([_traj()], [_traj()], lambda xh: xh[:2, 0], r"trajectory 0: risk_fn returned shape"),
        (
            [_traj(), _traj()],
            [_traj(), _traj()],
            lambda xh: np.full(xh.shape[0], np.nan),
            "trajectory 0: risk_fn returned NaN at step 0",
        ),
    ],
)
def test_trajectory_scores_validation(true, est, fn, match):
    with pytest.raises(ValueError, match=match):
        trajectory_scores(true, est, TAU, fn)


# ------------------------------------------------------------- statistical coverage


def simulate(rng: np.random.Generator, n: int, t_steps: int = 40, rho: float = 0.9):
    """Heteroscedastic, AR(1)-correlated estimates along random-walk risk trajectories.

    The true risk h (first component) random-walks; the estimation error's scale grows as
    h -> 0 (near the safe-set boundary), so groups have very different score distributions.
    """
    h0 = rng.uniform(-0.05, 0.65, size=n)
    steps = rng.normal(0.0, 0.04, size=(n, t_steps))
    steps[:, 0] = 0.0
    h = h0[:, None] + np.cumsum(steps, axis=1)
    x = np.zeros((n, t_steps, 3))
    x[:, :, 0] = h
    x[:, :, 1] = rng.normal(size=(n, 1))
    xi = rng.normal(size=(n, t_steps, 3))
    e = np.empty_like(xi)
    e[:, 0] = xi[:, 0]
    for t in range(1, t_steps):
        e[:, t] = rho * e[:, t - 1] + math.sqrt(1 - rho**2) * xi[:, t]
    sigma = 0.01 + 0.08 * np.exp(-np.clip(h, 0.0, None) / 0.15)
    return x, x + sigma[:, :, None] * e


def independent_group_maxima(err: np.ndarray, x_hat: np.ndarray) -> np.ndarray:
    """``[N, 3, k]`` per-trajectory max of ``err [N, T, k]`` per group (NaN where unvisited)."""
    h = x_hat[:, :, 0]
    masks = [h < TAU[0], (h >= TAU[0]) & (h < TAU[1]), h >= TAU[1]]
    out = np.full((x_hat.shape[0], 3, err.shape[-1]), np.nan)
    for r, m in enumerate(masks):
        visited = m.any(axis=1)
        out[visited, r] = np.where(m[..., None], err, -np.inf).max(axis=1)[visited]
    return out


def independent_group_scores(x: np.ndarray, x_hat: np.ndarray) -> np.ndarray:
    """``[N, 3]`` per-trajectory max error norm per group (NaN where unvisited), by masks."""
    return independent_group_maxima(np.linalg.norm(x - x_hat, axis=2)[..., None], x_hat)[..., 0]


# Barriers of the synthetic state: range-like on component 0, a mixed linear one and a
# nonlinear one; each entry of SIM_LIP is a Lipschitz constant of its barrier.
SIM_LIP = np.array([1.0, 1.0, 0.5 * math.sqrt(2), 1.0])


def sim_barriers(x: np.ndarray) -> np.ndarray:
    return np.stack(
        [x[..., 0], 1.5 - x[..., 0], 0.5 * (x[..., 1] + x[..., 2]) + 1.0, np.sin(x[..., 2])], -1
    )


SIM_SCORE = BarrierScore(sim_barriers, SIM_LIP)


def sim_barrier_errors(x: np.ndarray, x_hat: np.ndarray) -> np.ndarray:
    """``[N, T, n_b]`` per-barrier errors ``|h_l(x) - h_l(x_hat)| / L_l``, vectorised."""
    return np.abs(sim_barriers(x) - sim_barriers(x_hat)) / SIM_LIP


def assert_group_coverage(fit, margins, step_errors, pooled, seed=20240607):
    """Per-group trajectory-level coverage: one-sided binomial tests with Bonferroni.

    Args:
        fit: ``(x_list, x_hat_list) -> calibration`` (warnings silenced).
        margins: ``calibration -> [3, k]`` margin of each group and error column.
        step_errors: ``(x, x_hat) -> [N, T, k]`` per-step errors; a trajectory is covered in
            a group when every column of every one of its steps there is within the margin.
        pooled: ``(x_list, x_hat_list) -> [k]`` margins of the same score pooled over all
            groups at delta = 0.45, which must demonstrably under-cover group 0 (power).
    """
    rng = np.random.default_rng(seed)
    n_draws, n_cal, n_test = 300, 300, 20
    alpha = 0.01 / 3  # Bonferroni over the three groups
    hits = np.zeros(3, dtype=int)
    trials = np.zeros(3, dtype=int)
    p_upper = np.zeros(3)
    wrong_hits = 0
    wrong_trials = 0
    for _ in range(n_draws):
        x, x_hat = simulate(rng, n_cal)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", ConformalWarning)
            cp = fit(list(x), list(x_hat))
            q_pooled = pooled(list(x), list(x_hat))
        q = margins(cp)
        xt, xt_hat = simulate(rng, n_test)
        test_errors = independent_group_maxima(step_errors(xt, xt_hat), xt_hat)
        for r in range(3):
            visitors = np.flatnonzero(~np.isnan(test_errors[:, r, 0]))
            if visitors.size == 0:
                continue
            # One fresh test trajectory per draw and group: independent Bernoulli trials.
            errors = test_errors[visitors[0], r]
            trials[r] += 1
            hits[r] += np.all(errors <= q[r])
            n_r = cp.counts_[r]
            p_upper[r] += min(1.0, 1 - DELTAS[r] + 1 / (n_r + 1))
            if r == 0:
                wrong_trials += 1
                wrong_hits += np.all(errors <= q_pooled)
    assert (trials > 0.9 * n_draws).all()
    for r in range(3):
        low = binomtest(int(hits[r]), int(trials[r]), 1 - DELTAS[r], alternative="less")
        assert low.pvalue > alpha, (r, hits[r], trials[r])
        # Exact split CP is also not much more conservative than 1 - delta + 1/(n + 1).
        p_hi = p_upper[r] / trials[r]
        if p_hi < 1.0:
            high = binomtest(int(hits[r]), int(trials[r]), p_hi, alternative="greater")
            assert high.pvalue > alpha, (r, hits[r], trials[r], p_hi)
    # Power check: the pooled delta=0.45 bound demonstrably under-covers the high-risk group.
    wrong = binomtest(wrong_hits, wrong_trials, 1 - DELTAS[0], alternative="less")
    assert wrong.pvalue < alpha


def test_per_group_trajectory_coverage_binomial():
    assert_group_coverage(
        lambda x, x_hat: _paper_cp().fit(x, x_hat, risk_first),
        lambda cp: cp.quantiles_[:, None],
        lambda x, x_hat: np.linalg.norm(x - x_hat, axis=2)[..., None],
        lambda x, x_hat: [GlobalCP(0.45).fit(x, x_hat).quantile_],
    )


def test_per_group_trajectory_coverage_binomial_barrier_score():
    assert_group_coverage(
        lambda x, x_hat: _paper_cp().fit(x, x_hat, risk_first, score=SIM_SCORE),
        lambda cp: cp.quantiles_[:, None],
        lambda x, x_hat: sim_barrier_errors(x, x_hat).max(axis=-1, keepdims=True),
        lambda x, x_hat: [GlobalCP(0.45).fit(x, x_hat, score=SIM_SCORE).quantile_],
        seed=20240608,
    )


def test_per_group_trajectory_coverage_binomial_per_barrier():
    # Covered: every per-barrier error of every step in the group within its own margin.
    assert_group_coverage(
        lambda x, x_hat: PerBarrierMondrianCP(TAU, DELTAS, EPS).fit(
            x, x_hat, risk_first, score=SIM_SCORE
        ),
        lambda cp: cp.barrier_quantiles_,
        sim_barrier_errors,
        lambda x, x_hat: (
            PerBarrierMondrianCP((), 0.45, EPS)
            .fit(x, x_hat, risk_first, score=SIM_SCORE)
            .barrier_quantiles_[0]
        ),
        seed=20240609,
    )


def test_coverage_method_matches_independent_count():
    rng = np.random.default_rng(5)
    x, x_hat = simulate(rng, 400)
    cp = _quiet(_paper_cp().fit, list(x), list(x_hat), risk_first)
    xt, xt_hat = simulate(rng, 200)
    report = cp.coverage(list(xt), list(xt_hat), risk_first)
    scores = independent_group_scores(xt, xt_hat)
    for r in range(3):
        s = scores[~np.isnan(scores[:, r]), r]
        assert report["visits"][r] == s.size
        assert report["covered"][r] == int((s <= cp.quantiles_[r]).sum())
        assert report["rate"][r] == pytest.approx(report["covered"][r] / s.size)


def test_fit_matches_independent_scores_and_quantiles():
    rng = np.random.default_rng(3)
    x, x_hat = simulate(rng, 250)
    cp = _quiet(
        _paper_cp().fit,
        list(x),
        list(x_hat),
        risk_first,
        source={"seed": 3},
    )
    scores = independent_group_scores(x, x_hat)
    for r in range(3):
        s = scores[~np.isnan(scores[:, r]), r]
        np.testing.assert_allclose(cp.scores_[r], s)
        assert cp.counts_[r] == s.size
        k = oracle_rank(s.size, Fraction(str(DELTAS[r])))
        assert cp.quantiles_[r] == (sorted(s)[k - 1] if k <= s.size else math.inf)
    np.testing.assert_array_equal(cp.min_n_for_finite_, [99, 9, 2])
    assert cp.source_ == {"seed": 3}
    assert cp.report_["n_trajectories"] == 250


# ----------------------------------------------------------- empty and unseen groups


def test_unseen_group_is_infinite_with_warning_never_zero():
    rng = np.random.default_rng(0)
    x, x_hat = simulate(rng, 100)
    x_hat[:, :, 0] = np.abs(x_hat[:, :, 0]) + 0.2  # never in group 0
    with pytest.warns(ConformalWarning) as record:
        cp = RiskAwareMondrianCP(TAU, 0.1, EPS).fit(list(x), list(x_hat), risk_first)
    messages = [str(w.message) for w in record]
    assert any("group 0 (h < 0.1) has no calibration data" in m for m in messages)
    assert cp.quantiles_[0] == math.inf
    assert cp.counts_[0] == 0
    assert cp.report_["empty_groups"] == [0]
    q, dq = cp.margin(np.array([-0.5, 0.05]))
    assert np.all(q == math.inf) and np.all(dq == 0)


def test_fit_without_trajectories_warns_for_every_group():
    with pytest.warns(ConformalWarning) as record:
        cp = _paper_cp().fit([], [], risk_first)
    assert np.all(np.isinf(cp.quantiles_))
    assert sum("no calibration data" in str(w.message) for w in record) == 3


def test_too_few_scores_warning_names_group_and_needed_n():
    x_hat = [np.array([[0.05, 0, 0]])] * 10
    x = [xh + 0.01 for xh in x_hat]
    with pytest.warns(ConformalWarning) as record:
        cp = _paper_cp().fit(x, x_hat, risk_first)
    messages = [str(w.message) for w in record]
    assert len(messages) == 3
    assert "group 0 (h < 0.1) has only n=10 trajectories" in messages[0]
    assert "needs n >= 99" in messages[0]
    assert "group 1 (0.1 <= h < 0.45) has no calibration data" in messages[1]
    assert cp.report_["infinite_groups"] == [0, 1, 2]
    assert cp.report_["empty_groups"] == [1, 2]
    assert cp.report_["warnings"] == messages


def test_non_monotone_quantiles_warn_and_are_reported():
    with pytest.warns(ConformalWarning, match="non-monotone"):
        cp = RiskAwareMondrianCP.from_quantiles(TAU, DELTAS, [0.2, 0.3, 0.1], EPS, [120, 50, 40])
    assert cp.report_["non_monotone"] == [[0, 1]]
    with warnings.catch_warnings():
        warnings.simplefilter("error", ConformalWarning)
        ok = RiskAwareMondrianCP.from_quantiles(TAU, DELTAS, [0.3, 0.2, 0.1], EPS)
    assert ok.report_["non_monotone"] == []


# ------------------------------------------------------------------------ smooth margin

Q_MONO = np.array([0.3, 0.2, 0.05])


def test_margin_values_match_eq_smooth_margin():
    h = np.array([-0.2, 0.0999, 0.1, 0.16, 0.22, 0.3, 0.45, 0.51, 0.57, 2.0])
    q, dq = smooth_margin(h, TAU, Q_MONO, EPS)
    expected = [0.3, 0.3, 0.3, 0.25, 0.2, 0.2, 0.2, 0.125, 0.05, 0.05]
    np.testing.assert_allclose(q, expected, atol=1e-12)
    s1, s2 = (0.2 - 0.3) / EPS, (0.05 - 0.2) / EPS
    np.testing.assert_allclose(dq, [0, 0, s1, s1, s1, 0, s2, s2, s2, 0], atol=1e-12)


def test_margin_is_continuous_for_monotone_quantiles():
    h = np.linspace(-0.2, 1.0, 200_001)
    q, _ = smooth_margin(h, TAU, Q_MONO, EPS)
    dh = h[1] - h[0]
    max_slope = np.abs(np.diff(Q_MONO)).max() / EPS
    assert np.abs(np.diff(q)).max() <= max_slope * dh * (1 + 1e-6)
    # And right at the kinks tau and tau + eps.
    for t in (*TAU, *(t + EPS for t in TAU)):
        below, above = smooth_margin([t - 1e-9, t + 1e-9], TAU, Q_MONO, EPS)[0]
        assert abs(below - above) < 1e-7


def test_margin_shape_and_scalar():
    h = np.linspace(0, 1, 24).reshape(2, 3, 4)
    q, dq = smooth_margin(h, TAU, Q_MONO, EPS)
    assert q.shape == dq.shape == (2, 3, 4)
    q0, dq0 = smooth_margin(0.16, TAU, Q_MONO, EPS)
    assert q0.shape == () and float(q0) == pytest.approx(0.25)


def test_margin_non_monotone_never_below_active_and_jumps_up():
    q_bad = np.array([0.1, 0.3, 0.2])
    h = np.linspace(-0.2, 1.0, 10_001)
    q, dq = smooth_margin(h, TAU, q_bad, EPS)
    assert np.all(q >= q_bad[risk_group(h, TAU)])
    in_first_buffer = (h >= 0.1) & (h <= 0.1 + EPS)
    np.testing.assert_array_equal(q[in_first_buffer], 0.3)  # clipped: no ramp down to 0.1
    np.testing.assert_array_equal(dq[in_first_buffer], 0.0)


def test_margin_with_infinite_quantiles_has_no_nan():
    h = np.linspace(-0.2, 1.0, 1001)
    for quantiles in ([np.inf, 0.2, 0.05], [0.3, np.inf, 0.05], [0.3, 0.2, np.inf]):
        q, dq = smooth_margin(h, TAU, quantiles, EPS)
        assert not np.isnan(q).any() and not np.isnan(dq).any()
        assert np.all(q >= np.asarray(quantiles)[risk_group(h, TAU)])
        assert np.all(dq[np.isinf(q)] == 0)
    q, _ = smooth_margin([0.1, 0.1 + EPS, 0.1 + EPS + 1e-9], TAU, [np.inf, 0.2, 0.05], EPS)
    np.testing.assert_array_equal(q, [np.inf, np.inf, 0.2])


def test_margin_derivative_matches_central_differences():
    rng = np.random.default_rng(7)
    h = rng.uniform(-0.3, 1.0, 5000)
    kinks = np.array([*TAU, *(t + EPS for t in TAU)])
    step = 1e-6
    h = h[np.abs(h[:, None] - kinks[None, :]).min(axis=1) > 10 * step]
    for quantiles in (Q_MONO, np.array([0.1, 0.3, 0.2]), np.array([0.5, 0.5, 0.1])):
        q_plus, _ = smooth_margin(h + step, TAU, quantiles, EPS)
        q_minus, _ = smooth_margin(h - step, TAU, quantiles, EPS)
        _, dq = smooth_margin(h, TAU, quantiles, EPS)
        np.testing.assert_allclose(dq, (q_plus - q_minus) / (2 * step), atol=1e-6)


@st.composite
def margin_case(draw):
    n_thr = draw(st.integers(0, 4))
    starts = draw(st.floats(-1.0, 1.0))
    gaps = draw(st.lists(st.floats(0.01, 1.0), min_size=n_thr, max_size=n_thr))
    tau = starts + np.cumsum([0.0, *gaps])[:n_thr]
    min_gap = min(gaps[: n_thr - 1], default=1.0)
    eps = draw(st.floats(1e-3, 0.999)) * min_gap
    qs = draw(
        st.lists(
            st.one_of(st.floats(0.0, 10.0), st.just(math.inf)),
            min_size=n_thr + 1,
            max_size=n_thr + 1,
        )
    )
    h = draw(st.lists(st.floats(-3.0, 3.0), min_size=1, max_size=30))
    return tau, np.array(qs), eps, np.array(h + list(tau) + list(tau + eps))


@settings(max_examples=200, deadline=None)
@given(margin_case())
def test_margin_over_approximates_active_quantile_property(case):
    tau, quantiles, eps, h = case
    q, dq = smooth_margin(h, tau, quantiles, eps)
    active = quantiles[risk_group(h, tau)]
    assert np.all(q >= active)
    assert not np.isnan(q).any() and not np.isnan(dq).any()
    # Never above the larger of the two quantiles adjacent to the point.
    lower_neighbour = quantiles[np.maximum(risk_group(h, tau) - 1, 0)]
    assert np.all(q <= np.maximum(active, lower_neighbour))


@pytest.mark.parametrize(
    ("h", "thresholds", "quantiles", "buffer", "match"),
    [
        ([0.2], TAU, Q_MONO, 0.0, "positive finite float, got 0.0"),
        ([0.2], TAU, Q_MONO, -0.1, "positive finite float"),
        ([0.2], TAU, Q_MONO, math.inf, "positive finite float"),
        ([0.2], TAU, Q_MONO, "0.1", "positive float"),
        ([0.2], TAU, Q_MONO, 0.35, r"smaller than every threshold gap.*0.45 - 0.1 = 0.35"),
        ([0.2], TAU, Q_MONO, 0.5, "smaller than every threshold gap"),
        ([0.2], TAU, [0.3, 0.2], EPS, r"expected shape \(3,\).*got \(2,\)"),
        ([0.2], TAU, [0.3, -0.2, 0.1], EPS, "non-negative"),
        ([0.2], TAU, [0.3, np.nan, 0.1], EPS, "non-negative"),
        ([np.nan], TAU, Q_MONO, EPS, "NaN"),
        ([0.2], (0.45, 0.1), Q_MONO, EPS, "strictly increasing"),
    ],
)
def test_smooth_margin_validation(h, thresholds, quantiles, buffer, match):
    with pytest.raises(ValueError, match=match):
        smooth_margin(h, thresholds, quantiles, buffer)


# ------------------------------------------------------------------------- classes


def test_risk_aware_margin_and_group_delegate():
    cp = RiskAwareMondrianCP.from_quantiles(TAU, DELTAS, Q_MONO, EPS, counts=[150, 300, 280])
    h = np.linspace(-0.2, 1.0, 101)
    np.testing.assert_array_equal(cp.group(h), risk_group(h, TAU))
    for a, b in zip(cp.margin(h), smooth_margin(h, TAU, Q_MONO, EPS), strict=True):
        np.testing.assert_array_equal(a, b)
    assert isinstance(cp, MarginSource)
    assert cp.n_groups == 3


def test_union_bound_exact():
    cp = _paper_cp()
    assert cp.union_bound([0, 1, 2]) == 0.44
    assert cp.union_bound(np.array([2, 2, 1, 2])) == 0.45
    assert cp.union_bound([]) == 1.0
    assert cp.union_bound([0]) == 0.99
    assert GlobalCP(0.1).union_bound() == 0.9


@pytest.mark.parametrize(
    ("groups", "match"), [([0, 3], r"in 0..2, got \[0, 3\]"), ([-1], "in 0..2"), ([0.5], "integer")]
)
def test_union_bound_validation(groups, match):
    with pytest.raises(ValueError, match=match):
        _paper_cp().union_bound(groups)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"miscoverage": (0.01, 0.1)}, "expected 3 .*got 2"),
        ({"miscoverage": None}, "float or a sequence of 3 floats"),
        ({"miscoverage": (0.01, 1.0, 0.45)}, r"miscoverage\[1\] must be in the open interval"),
        ({"miscoverage": 0.0}, r"miscoverage\[0\] must be in the open interval"),
        ({"thresholds": (0.45, 0.1)}, "strictly increasing"),
        ({"buffer": 0.4}, "smaller than every threshold gap"),
        ({"buffer": -1.0}, "positive"),
    ],
)
def test_risk_aware_init_validation(kwargs, match):
    with pytest.raises(ValueError, match=match):
        RiskAwareMondrianCP(**{"thresholds": TAU, "miscoverage": DELTAS, "buffer": EPS, **kwargs})


def test_risk_aware_scalar_miscoverage_broadcasts():
    cp = RiskAwareMondrianCP(TAU, miscoverage=0.1, buffer=EPS)
    assert cp.miscoverage == (0.1, 0.1, 0.1)
    np.testing.assert_array_equal(cp.min_n_for_finite_, [9, 9, 9])


def test_risk_aware_fit_validation():
    x = [_traj()]
    with pytest.raises(ValueError, match="source must be a dict"):
        _paper_cp().fit(x, x, risk_first, source=["x"])
    with pytest.raises(ValueError, match="JSON-serialisable"):
        _paper_cp().fit(x, x, risk_first, source={"a": object()})
    with pytest.raises(ValueError, match="JSON-serialisable"):
        _paper_cp().fit(x, x, risk_first, source={"a": math.nan})
    with pytest.raises(ValueError, match="risk_fn must be callable"):
        _paper_cp().fit(x, x, None)
    with pytest.raises(RuntimeError, match="not calibrated"):
        _paper_cp().margin([0.2])


@pytest.mark.parametrize(
    ("quantiles", "counts", "match"),
    [
        ([0.3, 0.2], None, r"expected shape \(3,\)"),
        (Q_MONO, [1, 2], "counts must have one entry per group"),
        (Q_MONO, [1, -2, 3], r"counts\[1\] must be a non-negative integer"),
        (Q_MONO, [1, 2.5, 3], r"counts\[1\] must be a non-negative integer"),
    ],
)
def test_from_quantiles_validation(quantiles, counts, match):
    with pytest.raises(ValueError, match=match):
        RiskAwareMondrianCP.from_quantiles(TAU, DELTAS, quantiles, EPS, counts)


def test_global_cp_pooled_and_group_restricted():
    rng = np.random.default_rng(11)
    x, x_hat = simulate(rng, 300)
    scores = independent_group_scores(x, x_hat)
    pooled = GlobalCP(0.45).fit(list(x), list(x_hat))
    all_max = np.linalg.norm(x - x_hat, axis=2).max(axis=1)
    k = oracle_rank(300, Fraction(45, 100))
    assert pooled.quantile_ == sorted(all_max)[k - 1]
    assert pooled.count_ == 300
    for r, delta in ((0, 0.01), (2, 0.45)):
        cp = _quiet(GlobalCP(delta).fit, list(x), list(x_hat), risk_first, group=r, thresholds=TAU)
        s = scores[~np.isnan(scores[:, r]), r]
        k = oracle_rank(s.size, Fraction(str(delta)))
        assert cp.quantile_ == (sorted(s)[k - 1] if k <= s.size else math.inf)
        assert cp.calibration_group_ == r and cp.calibration_thresholds_ == TAU
    q, dq = pooled.margin(np.zeros((4, 2)))
    assert q.shape == (4, 2) and np.all(q == pooled.quantile_) and np.all(dq == 0)
    assert pooled.thresholds == ()
    assert isinstance(pooled, MarginSource)


def test_global_cp_too_few_scores_warns():
    x = [_traj(fill=0.05)] * 5
    with pytest.warns(ConformalWarning, match=r"only n=5.*n >= 99"):
        cp = GlobalCP(0.01).fit(x, x)
    assert cp.quantile_ == math.inf


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"thresholds": TAU}, "thresholds were given without group"),
        ({"group": 0}, "needs both thresholds and risk_fn"),
        ({"group": 0, "thresholds": TAU, "risk_fn": 3}, "risk_fn must be callable"),
        ({"group": 3, "thresholds": TAU, "risk_fn": risk_first}, r"in 0..2 .*got 3"),
        ({"group": 1.0, "thresholds": TAU, "risk_fn": risk_first}, "integer"),
        ({"source": "me"}, "source must be a dict"),
    ],
)
def test_global_cp_fit_validation(kwargs, match):
    x = [_traj()]
    with pytest.raises(ValueError, match=match):
        GlobalCP(0.1).fit(x, x, **kwargs)


def test_global_cp_validation_misc():
    with pytest.raises(ValueError, match="open interval"):
        GlobalCP(1.5)
    with pytest.raises(ValueError, match="needs thresholds that define it"):
        GlobalCP.from_quantile(0.1, 0.2, group=1)
    with pytest.raises(ValueError, match="non-negative"):
        GlobalCP.from_quantile(0.1, -0.2)
    with pytest.raises(RuntimeError, match="not calibrated"):
        GlobalCP(0.1).margin([0.0])


def test_zero_margin_and_check_compatible():
    zero = ZeroMargin()
    q, dq = zero.margin(np.ones((3, 2)))
    assert q.shape == (3, 2) and not q.any() and not dq.any()
    assert isinstance(zero, MarginSource)
    cp = RiskAwareMondrianCP.from_quantiles(TAU, DELTAS, Q_MONO, EPS)
    check_compatible(cp, TAU)
    check_compatible(cp, [0.1, 0.45 + 1e-14])
    check_compatible(zero, TAU)
    check_compatible(GlobalCP.from_quantile(0.1, 0.2), (0.3,))
    with pytest.raises(ValueError, match=r"calibration thresholds \[0.1, 0.45\] do not match"):
        check_compatible(cp, (0.1, 0.5))
    with pytest.raises(ValueError, match="do not match"):
        check_compatible(cp, (0.1,))
    with pytest.raises(ValueError, match="strictly increasing"):
        check_compatible(cp, (0.5, 0.1))
    with pytest.raises(TypeError, match="expected a MarginSource"):
        check_compatible(object(), TAU)


# ---------------------------------------------------------------------------- save/load


def _saved(tmp_path: Path) -> tuple[RiskAwareMondrianCP, Path]:
    cp = _quiet(
        RiskAwareMondrianCP.from_quantiles,
        TAU,
        DELTAS,
        [math.inf, 0.2, 0.05],
        EPS,
        [50, 300, 280],
        source={"scenario": "oval", "seed": 1},
    )
    path = tmp_path / "cal.json"
    cp.save(path)
    return cp, path


def test_save_load_round_trip_preserves_inf(tmp_path):
    cp, path = _saved(tmp_path)
    raw = json.loads(path.read_text())
    assert raw["format"] == "lf-env-conformal" and raw["version"] == 2
    assert raw["kind"] == "risk_aware_mondrian" and raw["score"] == "norm"
    assert raw["quantiles"][0] == "inf"
    with pytest.warns(ConformalWarning, match="group 0"):
        loaded = load_calibration(path)
    assert isinstance(loaded, RiskAwareMondrianCP)
    assert loaded.thresholds == cp.thresholds and loaded.miscoverage == cp.miscoverage
    assert loaded.buffer == cp.buffer
    np.testing.assert_array_equal(loaded.quantiles_, cp.quantiles_)
    np.testing.assert_array_equal(loaded.counts_, [50, 300, 280])
    np.testing.assert_array_equal(loaded.min_n_for_finite_, [99, 9, 2])
    assert loaded.source_ == {"scenario": "oval", "seed": 1}
    assert loaded.created_ == cp.created_
    h = np.linspace(-0.2, 1.0, 51)
    np.testing.assert_array_equal(loaded.margin(h)[0], cp.margin(h)[0])
    _quiet(RiskAwareMondrianCP.load, path)
    with pytest.raises(CalibrationFileError, match="expected 'global'"):
        _quiet(GlobalCP.load, path)


def test_save_load_round_trip_fitted_float_exact(tmp_path):
    rng = np.random.default_rng(2)
    x, x_hat = simulate(rng, 300)
    cp = _quiet(_paper_cp().fit, list(x), list(x_hat), risk_first)
    cp.save(tmp_path / "fit.json")
    loaded = _quiet(RiskAwareMondrianCP.load, tmp_path / "fit.json")
    np.testing.assert_array_equal(loaded.quantiles_, cp.quantiles_)
    np.testing.assert_array_equal(loaded.counts_, cp.counts_)


def test_global_save_load_round_trip(tmp_path):
    g = GlobalCP.from_quantile(0.01, 0.37, count=120, group=0, thresholds=TAU, source={"a": 1})
    g.save(tmp_path / "g.json")
    loaded = GlobalCP.load(tmp_path / "g.json")
    assert loaded.quantile_ == 0.37 and loaded.count_ == 120
    assert loaded.calibration_group_ == 0 and loaded.calibration_thresholds_ == TAU
    assert loaded.miscoverage == 0.01 and loaded.thresholds == ()
    inf = _quiet(GlobalCP.from_quantile, 0.01, math.inf)
    inf.save(tmp_path / "inf.json")
    assert _quiet(load_calibration, tmp_path / "inf.json").quantile_ == math.inf
    with pytest.raises(CalibrationFileError, match="expected 'risk_aware_mondrian'"):
        RiskAwareMondrianCP.load(tmp_path / "g.json")


def _mutate(raw, key, value):
    raw = dict(raw)
    if value is _DELETE:
        del raw[key]
    else:
        raw[key] = value
    return raw


_DELETE = object()


@pytest.mark.parametrize(
    ("key", "value", "match"),
    [
        ("format", "something-else", "not an lf-env-conformal file"),
        ("version", 3, "unsupported version 3"),
        ("version", True, "unsupported version True"),
        ("version", _DELETE, "unsupported version None"),
        ("kind", "mystery", "unknown kind 'mystery'"),
        ("quantiles", _DELETE, r"missing keys \['quantiles'\]"),
        ("created", _DELETE, r"missing keys \['created'\]"),
        ("quantiles", [0.3, 0.2], "length mismatch: 'quantiles' has 2 entries, expected 3"),
        ("miscoverage", [0.01, 0.1], "length mismatch: 'miscoverage'"),
        ("counts", [1, 2], "length mismatch: 'counts'"),
        ("min_n_for_finite", [99, 9], "length mismatch: 'min_n_for_finite'"),
        ("min_n_for_finite", [99, 9, 3], "inconsistent with miscoverage"),
        ("thresholds", [0.45, 0.1], "strictly increasing"),
        ("thresholds", [0.1, "x"], r"thresholds\[1\] must be a number"),
        ("thresholds", "0.1", "'thresholds' must be a list"),
        ("quantiles", ["Infinity", 0.2, 0.05], r"quantiles\[0\] must be a number or 'inf'"),
        ("quantiles", [0.3, -0.2, 0.05], "non-negative"),
        ("miscoverage", [0.01, 1.5, 0.45], r"miscoverage\[1\] must be in the open interval"),
        ("counts", [1, -2, 3], "'counts' must be a list of non-negative integers"),
        ("buffer", 0.4, "smaller than every threshold gap"),
        ("buffer", None, "'buffer' must be a number"),
        ("source", [1, 2], "'source' must be an object or null"),
        ("created", 12, "'created' must be an ISO time string"),
    ],
)
def test_load_corrupted_fields(tmp_path, key, value, match):
    _, path = _saved(tmp_path)
    raw = json.loads(path.read_text())
    path.write_text(json.dumps(_mutate(raw, key, value)))
    with pytest.raises(CalibrationFileError, match=match) as info:
        _quiet(load_calibration, path)
    assert str(path) in str(info.value)


@pytest.mark.parametrize(
    ("text", "match"),
    [
        ('{"format": "lf-env-conformal", ', "invalid JSON"),
        ("", "invalid JSON"),
        ("[1, 2, 3]", "top level must be a JSON object"),
        ('{"quantiles": [NaN]}', "invalid JSON.*non-standard JSON constant NaN"),
    ],
)
def test_load_corrupted_text(tmp_path, text, match):
    path = tmp_path / "bad.json"
    path.write_text(text)
    with pytest.raises(CalibrationFileError, match=match) as info:
        load_calibration(path)
    assert str(path) in str(info.value)
    assert isinstance(info.value, ValueError)


def test_load_binary_garbage_and_global_with_thresholds(tmp_path):
    path = tmp_path / "bin.json"
    path.write_bytes(b"\xff\xfe\x00garbage")
    with pytest.raises(CalibrationFileError, match="not UTF-8"):
        load_calibration(path)
    GlobalCP.from_quantile(0.1, 0.2).save(path)
    raw = json.loads(path.read_text())
    path.write_text(json.dumps({**raw, "thresholds": [0.1]}))
    with pytest.raises(CalibrationFileError, match="global calibration has no thresholds"):
        load_calibration(path)
    with pytest.raises(FileNotFoundError):
        load_calibration(tmp_path / "missing.json")


def test_atomic_write_keeps_previous_file_on_serialisation_failure(tmp_path):
    cp, path = _saved(tmp_path)
    before = path.read_bytes()
    cp.source_["bad"] = object()  # becomes unserialisable after fit-time validation
    with pytest.raises(TypeError):
        cp.save(path)
    assert path.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["cal.json"]


def test_atomic_write_keeps_previous_file_when_replace_fails(tmp_path, monkeypatch):
    cp, path = _saved(tmp_path)
    before = path.read_bytes()

    def failing_replace(src, dst):
        raise OSError("disk full")

    monkeypatch.setattr(cf_io.os, "replace", failing_replace)
    with pytest.raises(OSError, match="disk full"):
        cp.save(path)
    monkeypatch.undo()
    assert path.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["cal.json"]


def test_saved_file_respects_umask(tmp_path):
    _, path = _saved(tmp_path)
    old = os.umask(0o022)
    os.umask(old)
    assert path.stat().st_mode & 0o777 == 0o666 & ~old
