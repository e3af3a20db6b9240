"""Closed-loop certification: exact binomial statistics, certificates, the in-loop algorithm.

Most statistical checks run on a synthetic closed loop whose truth is known exactly: per
risk group a visit probability pi_r(q) and an exponential trajectory score with scale
sigma_r(q), both functions of the margins q the shield applies, so the exceedance rate of
every calibration is ``p_r(q) = exp(-q_r / sigma_r(q))`` and the acceptance probability of a
certificate can be computed in closed form. Each statistical test states what it detects.
"""

from __future__ import annotations

import functools
import json
import math
import warnings
from collections.abc import Callable
from dataclasses import dataclass
from fractions import Fraction

import gymnasium as gym
import numpy as np
import pytest
from scipy import stats

import lf_env  # noqa: F401
from lf_env import FormationController
from safety_filters import (
    BarrierScore,
    Certificate,
    ConformalWarning,
    GlobalCP,
    PerBarrierMondrianCP,
    RiskAwareMondrianCP,
    VectorSafetyFilterWrapper,
    certify,
    collect_calibration_data,
    load_calibration,
)
from safety_filters.closed_loop import run_closed_loop
from safety_filters.conformal import CalibrationFileError, conformal_rank
from safety_filters.conformal.certificate import (
    CertificateFileError,
    Trajectory,
    TrajectoryBatch,
    calibration_data,
    certify_trajectories,
    check_seed_blocks,
)
from safety_filters.conformal.ranks import (
    binomial_cdf,
    clopper_pearson_lower,
    clopper_pearson_upper,
    max_certified_exceedances,
    min_certification_size,
    pac_conformal_rank,
)
from safety_filters.in_loop import (
    certified_calibration,
    certified_steps,
    certify_inflations,
    find_calibration,
    inflate,
    pac_calibration,
    with_margins,
)

TAU = (0.1, 0.45)
DELTAS = (0.01, 0.10, 0.45)
BUFFER = 0.05
#: A risk h inside each group and outside the buffers, so the applied margin is q_r itself.
CENTRES = np.array([0.05, 0.3, 0.8])


# ----------------------------------------------------------------------- exact references
def binom_cdf(j: int, n: int, p: Fraction) -> Fraction:
    """P(Binomial(n, p) <= j) from math.comb in rational arithmetic (an independent sum)."""
    return sum((math.comb(n, i) * p**i * (1 - p) ** (n - i) for i in range(j + 1)), Fraction(0))


def bisect_upper(k: int, n: int, alpha: Fraction) -> Fraction:
    """The p with P(Binomial(n, p) <= k) = alpha, by bisection on the exact tail."""
    lo, hi = Fraction(0), Fraction(1)
    for _ in range(64):
        mid = (lo + hi) / 2
        lo, hi = (mid, hi) if binom_cdf(k, n, mid) > alpha else (lo, mid)
    return (lo + hi) / 2


def brute_max_exceedances(n: int, delta: Fraction, alpha: Fraction) -> int:
    return max([-1] + [j for j in range(n + 1) if binom_cdf(j, n, delta) <= alpha])


def brute_pac_rank(n: int, delta: Fraction, conf: Fraction) -> int:
    for k in range(1, n + 2):
        if binom_cdf(k - 1, n, 1 - delta) >= conf:
            return k
    raise AssertionError("unreachable: k = n + 1 always qualifies")


# ------------------------------------------------------------------- binomial statistics
def test_clopper_pearson_bounds_match_bisection_on_the_exact_tail():
    for conf in (Fraction(9, 10), Fraction(95, 100)):
        for n in (1, 2, 5, 13, 20):
            for k in range(n):
                exact = bisect_upper(k, n, 1 - conf)
                got = float(clopper_pearson_upper(k, n, float(conf)))
                assert got == pytest.approx(float(exact), rel=1e-9, abs=1e-12)
                # lower bound on a success rate = 1 - upper bound on the failure rate
                low = float(clopper_pearson_lower(n - k, n, float(conf)))
                assert low == pytest.approx(1 - float(exact), rel=1e-9, abs=1e-12)
    assert float(clopper_pearson_upper(3, 3, 0.95)) == 1.0
    assert float(clopper_pearson_upper(0, 0, 0.95)) == 1.0
    assert float(clopper_pearson_lower(0, 4, 0.95)) == 0.0
    np.testing.assert_allclose(
        clopper_pearson_upper([0, 1], [10, 10], 0.95),
        [float(clopper_pearson_upper(0, 10, 0.95)), float(clopper_pearson_upper(1, 10, 0.95))],
    )


def test_binomial_cdf_is_the_exact_tail_rounded_once():
    for p in (Fraction(1, 100), Fraction(55, 100), Fraction(9, 10), Fraction(99, 100)):
        for n in (0, 1, 2, 7, 30, 61, 200):
            for k in sorted({0, n // 3, n // 2, max(n - 1, 0), n}):
                assert binomial_cdf(k, n, float(p)) == float(binom_cdf(k, n, p))
    # and what scipy's (floating-point) binomial gives, far from underflow
    for n, k, p in ((400, 380, 0.99), (100, 49, 0.9), (36, 7, 0.99), (1000, 560, 0.55)):
        assert binomial_cdf(k, n, p) == pytest.approx(stats.binom.cdf(k, n, p), rel=1e-9)
    with pytest.raises(ValueError, match=r"0 <= k <= n, got k=3, n=2"):
        binomial_cdf(3, 2, 0.5)
    with pytest.raises(ValueError, match="p must be in the open interval"):
        binomial_cdf(1, 2, 1.0)


def test_max_exceedances_and_pac_rank_match_brute_force():
    for delta in (Fraction(1, 100), Fraction(1, 10), Fraction(45, 100), Fraction(7, 20)):
        for conf in (Fraction(9, 10), Fraction(95, 100)):
            for n in (0, 1, 2, 7, 30, 61):
                d, c = float(delta), float(conf)
                assert max_certified_exceedances(n, d, c) == brute_max_exceedances(
                    n, delta, 1 - conf
                )
                assert pac_conformal_rank(n, d, c) == brute_pac_rank(n, delta, conf)


def test_certified_count_agrees_with_the_clopper_pearson_bound():
    # e <= e_max exactly when the upper bound is <= delta (away from float ties)
    for n in (5, 40, 299, 300, 1000):
        for delta in (0.01, 0.1, 0.45):
            e_max = max_certified_exceedances(n, delta, 0.95)
            for e in range(max(0, e_max - 2), min(n, e_max + 3) + 1):
                assert (e <= e_max) == (float(clopper_pearson_upper(e, n, 0.95)) <= delta)


def test_min_certification_size_is_exact():
    for delta, conf in ((0.01, 0.95), (0.1, 0.95), (0.45, 0.95), (0.01, 0.975), (0.3, 0.8)):
        n = min_certification_size(delta, conf)
        d, a = Fraction(repr(delta)), 1 - Fraction(repr(conf))
        assert (1 - d) ** n <= a < (1 - d) ** (n - 1) or n == 1
        assert max_certified_exceedances(n, delta, conf) == 0
        assert max_certified_exceedances(n - 1, delta, conf) == -1
    assert min_certification_size(0.01, 0.95) == 299


def test_pac_rank_is_never_below_the_marginal_rank_at_confidence_0_9():
    for n in range(0, 500, 7):
        for delta in (0.01, 0.1, 0.45):
            assert pac_conformal_rank(n, delta, 0.9) >= conformal_rank(n, delta)


def test_pac_quantile_covers_in_the_promised_share_of_draws():
    """Detects a PAC rank that is one too low (or a marginal one): over 20000 draws of n
    uniform scores, the k-th smallest covers a fresh score (its coverage is its own value)
    with probability >= 1 - delta in at least `confidence` of the draws, and the share
    equals the exact P(Binomial(n, 1 - delta) <= k - 1) within a 1e-4 two-sided test."""
    rng = np.random.default_rng(3)
    n, delta, conf, draws = 60, 0.1, 0.9, 20000
    k = pac_conformal_rank(n, delta, conf)
    coverage = np.sort(rng.random((draws, n)), axis=1)[:, k - 1]
    good = int((coverage >= 1 - delta).sum())
    exact = float(binom_cdf(k - 1, n, 1 - Fraction(1, 10)))
    assert exact >= conf
    assert stats.binomtest(good, draws, exact).pvalue > 1e-4
    assert stats.binomtest(good, draws, conf, alternative="less").pvalue > 1e-4
    # the marginal rank gives only 1 - delta on average: far fewer good draws
    marginal = np.sort(rng.random((draws, n)), axis=1)[:, conformal_rank(n, delta) - 1]
    assert (marginal >= 1 - delta).mean() < 0.75


def test_statistics_validate_their_arguments():
    with pytest.raises(ValueError, match="confidence must be in the open interval"):
        clopper_pearson_upper(1, 2, 1.0)
    with pytest.raises(ValueError, match=r"0 <= k <= n, got k=3, n=2"):
        clopper_pearson_upper(3, 2, 0.9)
    with pytest.raises(ValueError, match="k must be integer counts"):
        clopper_pearson_lower(0.5, 2, 0.9)
    with pytest.raises(ValueError, match="n must be a non-negative integer"):
        pac_conformal_rank(-1, 0.1, 0.9)
    with pytest.raises(ValueError, match="miscoverage must be in the open interval"):
        max_certified_exceedances(10, 0.0, 0.9)


# --------------------------------------------------------------------- a synthetic loop
@dataclass(frozen=True)
class Law:
    """A synthetic closed loop: the margins q [R] it runs under set pi_r(q) and sigma_r(q)."""

    visit: Callable[[np.ndarray], np.ndarray]
    scale: Callable[[np.ndarray], np.ndarray]

    def exceedance(self, q: np.ndarray) -> np.ndarray:
        """The true p_r(q) = P(E_r > q_r | visit r) with E_r ~ sigma_r Exp(1)."""
        with np.errstate(over="ignore"):
            return np.where(np.isinf(q), 0.0, np.exp(-q / self.scale(q)))


def constant_law(visit, scale) -> Law:
    return Law(lambda q: np.asarray(visit, float), lambda q: np.asarray(scale, float))


def synthetic_run(law: Law, calibration, seeds) -> list[Trajectory]:
    """Runs of the synthetic loop: one control step per visited group, low risk last.

    The state is [h, error] with the true error 0: the estimate's first component puts
    the step in its group, the norm score is the error. The final state repeats the last
    step (it has no margin), so calibration data and certification see the same visits.
    """
    q = calibration.margins_
    pi, sigma = law.visit(q), law.scale(q)
    applied, _ = calibration.margin(CENTRES)  # [3] the margin at each group's risk
    groups = calibration.group(CENTRES)
    out = []
    for seed in seeds:
        rng = np.random.default_rng(seed)
        visited = np.flatnonzero(rng.random(3) < pi)
        errors = sigma[visited] * rng.exponential(size=visited.size)
        x_true = np.zeros((visited.size + 1, 2))
        x_true[:-1, 0] = CENTRES[visited]
        x_true[-1, 0] = CENTRES[visited[-1]]
        x_hat = x_true.copy()
        x_hat[:-1, 1] = errors
        x_hat[-1, 1] = errors[-1]
        safe = np.ones(visited.size + 1, bool)
        out.append(Trajectory(x_true, x_hat, safe, applied[visited], groups[visited], seed))
    return out


def risk_first(x_hat: np.ndarray) -> np.ndarray:
    return x_hat[:, 0]


def fit_synthetic(runs, deltas=DELTAS) -> RiskAwareMondrianCP:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConformalWarning)
        return RiskAwareMondrianCP(TAU, deltas, BUFFER).fit(*calibration_data(runs), risk_first)


def quantiles(q, deltas=DELTAS) -> RiskAwareMondrianCP:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConformalWarning)
        return RiskAwareMondrianCP.from_quantiles(TAU, deltas, q, BUFFER)


def acceptance_probability(law: Law, q, runs: int, confidence: float, deltas=DELTAS) -> float:
    """Exact P(certified) of a fixed calibration on the synthetic loop.

    The groups are independent by construction; group r is certified when its visits n
    are few enough to show rarity or its exceedances e | n ~ Binomial(n, p_r) few enough
    to show coverage, each test at level alpha / 2.
    """
    q = np.asarray(q, float)
    pi, p = law.visit(q), law.exceedance(q)
    half = 1 - (1 - Fraction(repr(confidence))) / 2
    total = 1.0
    for r, delta in enumerate(deltas):
        v_max = max_certified_exceedances(runs, delta, half)
        acc = 0.0
        for n in range(runs + 1):
            pass_n = 1.0 if n <= v_max else 0.0
            e_max = max_certified_exceedances(n, delta, half)
            if not pass_n and e_max >= 0:
                pass_n = float(stats.binom.cdf(e_max, n, p[r]))
            acc += stats.binom.pmf(n, runs, pi[r]) * pass_n
        total *= acc
    return total


def test_synthetic_runs_are_what_the_certificate_counts():
    law = constant_law([0.3, 1.0, 1.0], [0.01, 0.02, 0.05])
    cal = quantiles([0.02, 0.05, 0.04])
    runs = synthetic_run(law, cal, range(50))
    cert = certify_trajectories(runs, cal)
    for r in range(3):
        g = cert.groups[r]
        visits = sum(r in tr.group for tr in runs)
        exceed = sum(
            bool(((tr.x_hat[:-1, 1] > cal.quantiles_[r]) & (tr.group == r)).any()) for tr in runs
        )
        assert (g.visits, g.exceedances) == (visits, exceed)
        assert g.upper_bound == float(clopper_pearson_upper(exceed, visits, 0.975))
    assert cert.safe_runs == 50 and cert.seeds == tuple(range(50))


# -------------------------------------------------------------------- certificate tests
def times_certified(law: Law, cal, reps: int, runs: int, conf: float) -> int:
    """How many of `reps` certificates, each on its own `runs` fresh runs, are certified."""
    return sum(
        certify_trajectories(
            synthetic_run(law, cal, range(rep * runs, (rep + 1) * runs)), cal, confidence=conf
        ).certified
        for rep in range(reps)
    )


@pytest.mark.parametrize("reps", [100, pytest.param(1000, marks=pytest.mark.slow)])
def test_an_invalid_shield_is_certified_at_most_alpha_of_the_time(reps):
    """Detects a test that is too lenient (a two-sided or normal bound, no alpha / 2 split
    of a group's two tests, exceedances counted per step instead of per run): group 2's
    exceedance rate is 0.46 > delta = 0.45 (group 0 is never visited, group 1 covered), and
    over `reps` repetitions of 250 fresh runs the share certified must equal the exact
    acceptance probability (two-sided binomial test, p > 1e-4), which is <= alpha.
    Measured: 4 of 100 certified (40 of 1000, slow) against the exact 0.0429."""
    law = constant_law([0.0, 1.0, 1.0], [0.002, 0.02, 1.0])
    q = [0.02, 0.1, -math.log(0.46)]
    cal = quantiles(q)
    assert law.exceedance(np.array(q))[2] == pytest.approx(0.46)
    runs, conf = 250, 0.8
    certified = times_certified(law, cal, reps, runs, conf)
    exact = acceptance_probability(law, q, runs, conf)
    assert 0.01 < exact <= 1 - conf
    assert stats.binomtest(certified, reps, exact).pvalue > 1e-4
    assert stats.binomtest(certified, reps, 1 - conf, alternative="greater").pvalue > 1e-4


def test_a_shield_well_below_delta_is_certified_most_of_the_time():
    """The power: groups 1 and 2 exceed at half their targets, group 0 is never visited.
    Over 60 repetitions of 400 runs at confidence 0.9 the share certified must equal the
    exact acceptance probability (two-sided binomial test, p > 1e-4): detects a certificate
    that is too strict (alpha split more than stated, a visit counted twice). Measured
    power: 59 of 60 certified, against the exact 0.981."""
    law = constant_law([0.0, 1.0, 1.0], [0.01, 0.02, 0.05])
    q = -np.array([0.01, 0.02, 0.05]) * np.log(np.array(DELTAS) / 2)  # p_r = delta_r / 2
    cal = quantiles(q)
    np.testing.assert_allclose(law.exceedance(q)[1:], np.array(DELTAS[1:]) / 2)
    reps, runs, conf = 60, 400, 0.9
    certified = times_certified(law, cal, reps, runs, conf)
    exact = acceptance_probability(law, q, runs, conf)
    assert exact > 0.9
    assert stats.binomtest(certified, reps, exact).pvalue > 1e-4


def test_a_rarely_visited_group_is_certified_by_its_rarity():
    # group 0 never visited: its coverage cannot be shown, its rarity can with enough runs
    law = constant_law([0.0, 1.0, 1.0], [0.01, 0.001, 0.001])
    cal = quantiles([0.2, 0.1, 0.1])
    need = min_certification_size(0.01, 0.975)
    few = certify_trajectories(synthetic_run(law, cal, range(need - 1)), cal)
    many = certify_trajectories(synthetic_run(law, cal, range(need)), cal)
    assert not few.groups[0].certified and "too few runs" in few.groups[0].reason
    assert many.groups[0].rare and many.certified
    assert many.union_bound == pytest.approx(
        1 - sum(min(g.upper_bound, g.visit_upper_bound) for g in many.groups)
    )
    assert many.union_bound_confidence == pytest.approx(1 - 3 * 0.05)


def test_group_reasons_name_what_is_missing():
    law = constant_law([1.0, 1.0, 1.0], [0.01, 0.02, 1.0])
    cal = quantiles([0.1, 0.1, 0.1])  # group 2: p = exp(-0.1) = 0.9 > 0.45
    cert = certify_trajectories(synthetic_run(law, cal, range(40)), cal)
    g0, g2 = cert.groups[0], cert.groups[2]
    assert g0.reason.startswith("too few visits to certify its coverage (40;")
    assert g0.reason.endswith("and too few runs (40 < 368) to show it is rarely visited")
    assert "visited too often to be rare (40 of 40 runs" in g2.reason
    assert g2.reason.startswith("too many exceedances (")
    assert cert.groups[1].certified and cert.groups[1].reason == ""
    assert not cert.certified and "NOT certified" in cert.summary()


def test_runs_are_cut_at_their_first_violation_and_unknown_margins_exceed():
    x = np.zeros((4, 2))
    x[:, 0] = 0.8
    x_hat = x.copy()
    x_hat[:, 1] = [0.0, 0.5, 0.0, 0.0]
    cal = quantiles([0.1, 0.1, 0.1])
    groups = np.full(3, 2)
    # the exceedance at step 1 comes after the violation at step 1: cut away
    cut = Trajectory(x, x_hat, np.array([True, False, True, True]), np.full(3, 0.1), groups)
    assert cut.calibration_pair()[0].shape == (1, 2)
    c = certify_trajectories([cut], cal)
    assert (c.groups[2].visits, c.groups[2].exceedances, c.safe_runs) == (1, 0, 0)
    # the same run, safe: exceeds; an infinite margin covers; a NaN margin does not
    safe = np.ones(4, bool)
    assert (
        certify_trajectories([Trajectory(x, x_hat, safe, np.full(3, 0.1), groups)], cal)
        .groups[2]
        .exceedances
        == 1
    )
    inf_margin = Trajectory(x, x_hat, safe, np.array([0.1, np.inf, 0.1]), groups)
    assert certify_trajectories([inf_margin], cal).groups[2].exceedances == 0
    x_hat0 = x.copy()
    nan_margin = Trajectory(x, x_hat0, safe, np.array([0.1, np.nan, 0.1]), groups)
    assert certify_trajectories([nan_margin], cal).groups[2].exceedances == 1
    x_hat0[2, 1] = np.nan
    lost = Trajectory(x, x_hat0, safe, np.full(3, 0.1), groups)
    assert certify_trajectories([lost], cal).groups[2].exceedances == 1


def test_per_barrier_and_global_calibrations_are_certified_with_their_own_score():
    def barriers(x):
        return np.stack([x[:, 0] - 0.0, 1.0 - x[:, 1]], axis=-1)

    score = BarrierScore(barriers, [1.0, 1.0])
    x = np.zeros((3, 2))
    x[:, 0] = 0.8
    x_hat = x.copy()
    x_hat[:, 1] = 0.3  # barrier 1 error 0.3, barrier 0 error 0
    safe, groups = np.ones(3, bool), np.full(2, 2)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConformalWarning)
        pb = PerBarrierMondrianCP.from_quantiles(
            TAU, DELTAS, [1, 1, 1], [[1, 1]] * 2 + [[0.5, 0.2]], BUFFER
        )
    run = Trajectory(x, x_hat, safe, np.tile([0.5, 0.2], (2, 1)), groups)
    assert certify_trajectories([run], pb, score=score).groups[2].exceedances == 1  # 0.3 > 0.2
    ok = Trajectory(x, x_hat, safe, np.tile([0.2, 0.5], (2, 1)), groups)
    assert certify_trajectories([ok], pb, score=score).groups[2].exceedances == 0
    with pytest.raises(ValueError, match=r"expected \[T, 2\] \(one per barrier\)"):
        certify_trajectories([Trajectory(x, x_hat, safe, np.full(2, 0.5), groups)], pb, score=score)
    with pytest.raises(ValueError, match="certifies the 'barrier' score: pass score="):
        certify_trajectories([run], pb)
    glob = GlobalCP.from_quantile(0.1, 0.25)
    g = certify_trajectories([Trajectory(x, x_hat, safe, np.full(2, 0.25), np.zeros(2, int))], glob)
    assert len(g.groups) == 1 and g.groups[0].exceedances == 1 and g.kind == "global"


def test_certify_trajectories_validates_its_input():
    cal = quantiles([0.1, 0.1, 0.1])
    x = np.zeros((3, 2))
    good = Trajectory(x, x, np.ones(3, bool), np.zeros(2), np.zeros(2, int))
    with pytest.raises(ValueError, match="needs at least one run"):
        certify_trajectories([], cal)
    with pytest.raises(ValueError, match="trajectory 0 must be a Trajectory, got tuple"):
        certify_trajectories([(x, x)], cal)
    with pytest.raises(ValueError, match=r"group 3 out of range for 3 risk group\(s\)"):
        certify_trajectories([Trajectory(x, x, np.ones(3, bool), np.zeros(2), [0, 3])], cal)
    with pytest.raises(ValueError, match=r"with per-group targets delta_r\), got ZeroMargin"):
        from safety_filters.conformal import ZeroMargin

        certify_trajectories([good], ZeroMargin())
    with pytest.raises(ValueError, match="x_true is not finite at step 1"):
        Trajectory([[0.0], [np.nan]], [[0.0], [0.0]], [True, True], [0.1], [0])
    with pytest.raises(ValueError, match=r"margin must be \[T\] or \[T, n_b\] with T = 2"):
        Trajectory(x, x, np.ones(3, bool), np.zeros(3), np.zeros(2, int))
    with pytest.raises(ValueError, match=r"safe must be \[T \+ 1\] = \[3\] bools"):
        Trajectory(x, x, np.ones(3), np.zeros(2), np.zeros(2, int))
    with pytest.raises(ValueError, match=r"group must be \[T\] = \[2\] non-negative ints"):
        Trajectory(x, x, np.ones(3, bool), np.zeros(2), np.zeros(2))


def _random_runs(rng, lengths, width=None, n=3):
    """Runs of the given lengths with cuts, infinite and NaN margins and lost estimates."""
    runs = []
    for j, t in enumerate(lengths):
        x = rng.uniform(0.0, 1.0, (t + 1, n))
        x_hat = x + rng.normal(0.0, 0.1, x.shape)
        x_hat[rng.random(t + 1) < 0.05] = np.nan
        safe = rng.random(t + 1) > 0.02
        margin = rng.uniform(0.0, 0.25, (t,) if width is None else (t, width))
        margin[rng.random(t) < 0.05] = np.inf
        margin[rng.random(t) < 0.05] = np.nan
        runs.append(Trajectory(x, x_hat, safe, margin, rng.integers(0, 3, t), 100 + j))
    return runs


def _padded(runs, time_major):
    """The runs as one TrajectoryBatch, NaN padding, stored run- or time-major."""
    horizon = max(r.steps for r in runs)

    def pad(name, size, fill):
        out = np.full((horizon + size,) + getattr(runs[0], name).shape[1:] + (len(runs),), fill)
        out = np.moveaxis(out, -1, 0 if not time_major else 1)
        out = np.ascontiguousarray(out) if not time_major else out
        rows = np.moveaxis(out, 1, 0) if time_major else out
        for j, r in enumerate(runs):
            a = getattr(r, name)
            rows[j, : a.shape[0]] = a
        return np.moveaxis(out, 1, 0) if time_major else out

    arrays = [pad("x_true", 1, np.nan), pad("x_hat", 1, np.nan), pad("safe", 1, False),
              pad("margin", 0, np.nan), pad("group", 0, 0).astype(int)]  # fmt: skip
    return TrajectoryBatch(*arrays, np.array([r.steps for r in runs]), [r.seed for r in runs])


@pytest.mark.parametrize("time_major", [False, True])
def test_a_batch_of_runs_gives_the_certificate_and_data_of_its_trajectories(time_major):
    """A TrajectoryBatch is its runs: the same certificates (norm, barrier and per-barrier
    scores, cuts, infinite and NaN margins, lost estimates), the same calibration data and
    each run as its Trajectory, bit for bit, whatever the memory order."""
    rng = np.random.default_rng(4)
    lengths = [0, 5, 40, 1, 33, 17, 0, 40]
    score = BarrierScore(lambda x: np.stack([x[:, 0], 1 - x[:, 2]], axis=-1), [1.0, 0.5])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConformalWarning)
        pb = PerBarrierMondrianCP.from_quantiles(TAU, DELTAS, [1, 1, 1], [[0.1, 0.2]] * 3, BUFFER)
    barrier = RiskAwareMondrianCP.from_quantiles(TAU, DELTAS, [0.2, 0.15, 0.1], BUFFER,
                                                 score="barrier")  # fmt: skip
    for cal, width, sc in ((quantiles([0.2, 0.15, 0.1]), None, None), (barrier, None, score),
                           (pb, 2, score)):  # fmt: skip
        runs = _random_runs(rng, lengths, width)
        batch = _padded(runs, time_major)
        assert (batch.x_true.strides[0] < batch.x_true.strides[1]) == time_major
        assert len(batch) == len(runs)
        assert certify_trajectories(batch, cal, score=sc) == certify_trajectories(
            runs, cal, score=sc
        )
        for a, b in zip(calibration_data(batch), calibration_data(runs), strict=True):
            assert len(a) == len(b)
            for x, y in zip(a, b, strict=True):
                np.testing.assert_array_equal(x, y)
        for a, b in zip(batch, runs, strict=True):
            for name in ("x_true", "x_hat", "safe", "margin", "group"):
                np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
            assert a.seed == b.seed and a.cut == b.cut
        np.testing.assert_array_equal(batch.cuts, [r.cut for r in runs])


def test_a_batch_of_runs_validates_its_input():
    x = np.zeros((2, 4, 3))
    safe, margin, group = np.ones((2, 4), bool), np.zeros((2, 3)), np.zeros((2, 3), int)
    steps = np.array([3, 1])
    TrajectoryBatch(x, x, safe, margin, group, steps)  # padding past a run is never read
    bad_x = x.copy()
    bad_x[1, 2] = np.nan  # run 1 ends at step 1: padding
    TrajectoryBatch(bad_x, x, safe, margin, group, steps)
    bad_x[1, 1] = np.nan
    with pytest.raises(ValueError, match="run 1: x_true is not finite at step 1"):
        TrajectoryBatch(bad_x, x, safe, margin, group, steps)
    with pytest.raises(ValueError, match=r"\[N, T \+ 1, n\] arrays of one shape"):
        TrajectoryBatch(x, x[:, :3], safe, margin, group, steps)
    with pytest.raises(ValueError, match=r"steps must be \[N\] = \[2\] ints"):
        TrajectoryBatch(x, x, safe, margin, group, np.array([3.0, 1.0]))
    with pytest.raises(ValueError, match=r"steps must be in 0..T = 0..3, got \[4, 1\]"):
        TrajectoryBatch(x, x, safe, margin, group, np.array([4, 1]))
    with pytest.raises(ValueError, match=r"safe must be \[N, T \+ 1\] = \[2, 4\] bools"):
        TrajectoryBatch(x, x, safe.astype(int), margin, group, steps)
    negative = margin.copy()
    negative[1, 2] = -1.0  # padding: allowed
    TrajectoryBatch(x, x, safe, negative, group, steps)
    negative[0, 2] = -1.0
    with pytest.raises(ValueError, match=r"margin must be \[N, T\] or \[N, T, n_b\]"):
        TrajectoryBatch(x, x, safe, negative, group, steps)
    with pytest.raises(ValueError, match=r"group must be \[N, T\] = \[2, 3\] non-negative"):
        TrajectoryBatch(x, x, safe, margin, group.astype(float), steps)
    with pytest.raises(ValueError, match="one seed per run"):
        TrajectoryBatch(x, x, safe, margin, group, steps, [1])
    with pytest.raises(ValueError, match="a seed must be an int or None, got True"):
        TrajectoryBatch(x, x, safe, margin, group, steps, [1, True])
    batch = TrajectoryBatch(x, x, safe, margin, group, steps, [7, None])
    assert batch[-1].seed is None and batch[0].steps == 3 and batch[1].steps == 1
    with pytest.raises(IndexError, match="run 2 of a batch of 2"):
        batch[2]
    assert not batch.x_true.flags.writeable and x.flags.writeable  # a read-only view
    cal = quantiles([0.1, 0.1, 0.1])
    with pytest.raises(ValueError, match=r"margins have shape \(2, 3\), expected \[N, T, 2\]"):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", ConformalWarning)
            pb = PerBarrierMondrianCP.from_quantiles(TAU, DELTAS, [1, 1, 1], [[1, 1]] * 3, BUFFER)
        certify_trajectories(batch, pb, score=BarrierScore(lambda x: x[:, :2], [1.0, 1.0]))
    far = group.copy()
    far[1, 0] = 3
    with pytest.raises(ValueError, match=r"trajectory 1: group 3 out of range for 3 risk"):
        certify_trajectories(TrajectoryBatch(x, x, safe, margin, far, steps), cal)
    far[1, 0], far[1, 2] = 0, 3  # padding
    certify_trajectories(TrajectoryBatch(x, x, safe, margin, far, steps), cal)
    empty = TrajectoryBatch(x[:0], x[:0], safe[:0], margin[:0], group[:0], steps[:0])
    with pytest.raises(ValueError, match="needs at least one run"):
        certify_trajectories(empty, cal)
    assert calibration_data(empty) == ([], [])


# ------------------------------------------------------------------------ certificate file
def _a_certificate() -> tuple[Certificate, RiskAwareMondrianCP]:
    law = constant_law([0.3, 1.0, 1.0], [0.01, 0.02, 0.05])
    cal = quantiles([0.02, np.inf, 0.04])
    runs = synthetic_run(law, cal, range(30))
    return certify_trajectories(runs, cal, method="risk_aware", provenance={"a": 1}), cal


def test_certificate_json_round_trip_and_atomic_file(tmp_path):
    cert, cal = _a_certificate()
    assert Certificate.from_dict(json.loads(json.dumps(cert.to_dict()))) == cert
    path = tmp_path / "cert.json"
    cert.save(path)
    assert Certificate.load(path) == cert
    assert sorted(p.name for p in tmp_path.iterdir()) == ["cert.json"]  # no temporary left
    assert cert.matches(cal) and not cert.matches(inflate(cal, 1.1))
    assert json.loads(path.read_text())["margins"][1] == "inf"


def test_a_calibration_carries_its_certificate_through_its_file(tmp_path):
    cert, cal = _a_certificate()
    assert cal.certificate_ is None
    assert cal.set_certificate(cert) is cal and cal.certificate_ is cert
    path = tmp_path / "cal.json"
    cal.save(path)
    loaded = load_calibration(path)
    assert loaded.certificate_ == cert and cert.matches(loaded)
    # a calibration rebuilt with other margins does not keep it; one of others is refused
    assert inflate(cal, 1.1).certificate_ is None
    with pytest.raises(
        ValueError, match=r"of another calibration: .* margins \[0\.02, inf, 0\.04\]"
    ):
        inflate(cal, 1.1).set_certificate(cert)
    with pytest.raises(ValueError, match="must be a Certificate or None, got dict"):
        cal.set_certificate(cert.to_dict())
    # a file whose certificate does not belong to its margins, or is tampered, is refused
    raw = json.loads(path.read_text())
    raw["quantiles"][0] = 0.03
    path.write_text(json.dumps(raw))
    with pytest.raises(
        CalibrationFileError, match="its certificate: the certificate is of another"
    ):
        load_calibration(path)
    raw = json.loads(path.read_text())
    raw["quantiles"][0] = 0.02
    raw["certificate"]["certified"] = not cert.certified
    path.write_text(json.dumps(raw))
    with pytest.raises(CalibrationFileError, match="its certificate: inconsistent certificate"):
        load_calibration(path)
    # a file without the key (written before certificates existed) loads without one
    del raw["certificate"]
    path.write_text(json.dumps(raw))
    assert load_calibration(path).certificate_ is None
    cal.set_certificate(None)
    assert cal.certificate_ is None


def test_a_bad_certificate_file_is_rejected_with_a_clear_error(tmp_path):
    cert, _ = _a_certificate()
    path = tmp_path / "c.json"
    path.write_text("{not json")
    with pytest.raises(CertificateFileError, match="invalid JSON"):
        Certificate.load(path)
    for change, match in (
        ({"format": "lf-env-conformal"}, "not an lf-env-certificate file"),
        ({"version": 7}, "unsupported version 7"),
        ({"certified": not cert.certified}, "certified is .*, its counts give"),
        ({"union_bound": 0.99}, "union_bound is 0.99, its counts give"),
    ):
        path.write_text(json.dumps({**cert.to_dict(), **change}))
        with pytest.raises(CertificateFileError, match=match):
            Certificate.load(path)
    raw = cert.to_dict()
    raw["groups"][0]["exceedances"] = raw["groups"][0]["visits"] + 1
    path.write_text(json.dumps(raw))
    with pytest.raises(CertificateFileError, match="need exceedances <= visits <= runs"):
        Certificate.load(path)
    del raw["groups"]
    path.write_text(json.dumps(raw))
    with pytest.raises(CertificateFileError, match=f"{path}: malformed certificate: 'groups'"):
        Certificate.load(path)


# ----------------------------------------------------------------------- calibration edits
def test_with_margins_inflate_and_pac_keep_the_kind_and_settings():
    cal = fit_synthetic(
        synthetic_run(constant_law([1.0] * 3, [0.01, 0.02, 0.05]), quantiles([0.1] * 3), range(200))
    )
    big = inflate(cal, 1.5)
    np.testing.assert_array_equal(big.margins_, cal.quantiles_ * 1.5)
    assert (big.thresholds, big.miscoverage, big.buffer) == (
        cal.thresholds,
        cal.miscoverage,
        cal.buffer,
    )
    pac = pac_calibration(cal, 0.9)
    for r, s in enumerate(cal.scores_):
        k = pac_conformal_rank(s.size, DELTAS[r], 0.9)
        expected = math.inf if k > s.size else np.sort(s)[k - 1]
        assert pac.quantiles_[r] == expected
        assert pac.quantiles_[r] >= cal.quantiles_[r]
    assert pac.source_["rank"] == "pac"
    with pytest.raises(ValueError, match="a finite number >= 1, got 0.5"):
        inflate(cal, 0.5)
    with pytest.raises(ValueError, match="built from quantiles"):
        pac_calibration(big, 0.9)
    glob = GlobalCP.from_quantile(0.1, 0.3, score="barrier")
    assert inflate(glob, 2.0).quantile_ == 0.6 and inflate(glob, 2.0).score_ == "barrier"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConformalWarning)
        pb = PerBarrierMondrianCP.from_quantiles(
            TAU, DELTAS, [np.inf, 2.0, 1.0], [[1, 1], [0.1, 0.2], [0.3, 0.4]], BUFFER
        )
    np.testing.assert_array_equal(
        with_margins(pb, [[np.inf] * 2, [0.5, 0.6], [0.3, 0.0]]).margins_,
        [[np.inf] * 2, [0.5, 0.6], [0.3, 1e-12]],
    )
    with pytest.raises(ValueError, match="all finite or all \\+inf"):
        with_margins(pb, [[np.inf, 1.0], [0.5, 0.6], [0.3, 0.4]])


# -------------------------------------------------------------------------- find stage
def oscillating_law() -> Law:
    """Group 0 under a margin q_0: infinite (the shield stops there) drives the loop in with
    small errors; a small finite margin lets large errors in; a large one keeps the loop
    out (no visits, so no finite quantile)."""

    def visit(q):
        return np.array([1.0 if (np.isinf(q[0]) or q[0] < 0.2) else 0.0, 1.0, 1.0])

    def scale(q):
        return np.array([0.02 if np.isinf(q[0]) else 0.1, 0.02, 0.05])

    return Law(visit, scale)


def test_the_naive_update_oscillates_and_the_monotone_one_converges():
    law = oscillating_law()
    run = functools.partial(synthetic_run, law)
    blocks = [range(10_000 * (k + 1), 10_000 * (k + 1) + 300) for k in range(8)]
    start = quantiles([0.05, 0.1, 0.1])
    naive = find_calibration(run, fit_synthetic, start, blocks, update="naive")
    q0 = [m[0] for m in naive.margins]
    assert not naive.converged and naive.iterations == 8
    # period 3: small -> large -> inf -> small ...
    assert q0[1] > 0.2 and np.isinf(q0[2]) and q0[3] < 0.2 and q0[4] > 0.2 and np.isinf(q0[5])
    mono = find_calibration(run, fit_synthetic, start, blocks, update="monotone")
    assert mono.converged and mono.iterations <= 3
    stacked = np.array(mono.margins[1:])
    assert (np.diff(stacked, axis=0) >= 0).all()  # a fitted margin is never lowered
    np.testing.assert_array_equal(mono.margins[1], mono.fitted[0])  # the start is no floor
    assert 0.2 < mono.calibration.quantiles_[0] < np.inf  # the large margin was kept
    assert np.isinf(mono.fitted[-1][0])  # though its last fit had no finite quantile


def test_procedures_as_steps_interleaved_give_what_each_gives_alone():
    """certified_steps yields the runs certified_calibration makes, block by block; two
    procedures stepped in turn (as a batching runner steps them) end as each does alone."""
    run = functools.partial(synthetic_run, oscillating_law())
    blocks = [[range(10_000 * (k + 1) + 400 * p, 10_000 * (k + 1) + 400 * p + 300)
               for k in range(9)] for p in range(2)]  # fmt: skip
    starts = [quantiles([0.05, 0.1, 0.1]), quantiles([0.3, 0.1, 0.1])]
    alone = [
        certified_calibration(run, fit_synthetic, start, b[:4], b[4:], rank="pac")
        for start, b in zip(starts, blocks, strict=True)
    ]
    steps = [
        certified_steps(fit_synthetic, start, b[:4], b[4:], rank="pac")
        for start, b in zip(starts, blocks, strict=True)
    ]
    requests = [next(s) for s in steps]
    results, seen = [None, None], [[], []]
    while any(r is not None for r in requests):
        for p, s in enumerate(steps):
            if requests[p] is None:
                continue
            calibration, seeds = requests[p]
            seen[p].append(list(seeds))
            try:
                requests[p] = s.send(run(calibration, seeds))
            except StopIteration as stop:
                results[p], requests[p] = stop.value, None
    for p, (mine, theirs) in enumerate(zip(results, alone, strict=True)):
        want = [list(b) for b in blocks[p][: theirs.found.iterations]]
        want += [list(b) for b in blocks[p][4 : 4 + len(theirs.search.candidates)]]
        assert seen[p] == want
        assert mine.search.summary() == theirs.search.summary()
        np.testing.assert_array_equal(mine.found.margins, theirs.found.margins)
        assert [c.certificate_ for c in mine.search.candidates] == [
            c.certificate_ for c in theirs.search.candidates
        ]


def test_find_validates_its_arguments():
    run = functools.partial(synthetic_run, oscillating_law())
    start = quantiles([0.05, 0.1, 0.1])
    with pytest.raises(ValueError, match="update must be 'monotone' or 'naive', got 'max'"):
        find_calibration(run, fit_synthetic, start, [[1]], update="max")
    with pytest.raises(ValueError, match=r"seeds \[1\] appear twice"):
        find_calibration(run, fit_synthetic, start, [[1, 2], [1]])
    with pytest.raises(ValueError, match="fit returned a GlobalCP, expected a RiskAwareMondrianCP"):
        find_calibration(run, lambda runs: GlobalCP.from_quantile(0.1, 1.0), start, [[1]])


# ------------------------------------------------------------------- the whole procedure
EASY = (0.2, 0.2, 0.45)  # targets that a few dozen runs certify in groups 0 and 1


def scale_free_law(p_high: float) -> Law:
    """Errors that grow with the margin: group 2's exceedance rate is p_high whatever q."""

    def scale(q):
        finite = np.where(np.isfinite(q), q, 1.0)
        return np.array([0.002, 0.002, max(finite[2], 1e-9) / math.log(1 / p_high)])

    return Law(lambda q: np.array([1.0, 1.0, 1.0]), scale)


def _procedure(law, rep, find_runs, cert_runs, conf, deltas=DELTAS, rank="marginal"):
    base = 1_000_000 * (rep + 1)
    find = [range(base + k * find_runs, base + (k + 1) * find_runs) for k in range(4)]
    start = base + 4 * find_runs
    cert = [range(start + j * cert_runs, start + (j + 1) * cert_runs) for j in range(5)]
    return certified_calibration(
        functools.partial(synthetic_run, law),
        functools.partial(fit_synthetic, deltas=deltas),
        quantiles([0.05, 0.1, 0.1], deltas),
        find,
        cert,
        rank=rank,
        confidence=conf,
        rtol=0.1,
    )


@pytest.mark.parametrize(
    ("reps", "runs"), [(40, 60), pytest.param(400, 150, marks=pytest.mark.slow)]
)
def test_find_certify_inflate_certifies_an_invalid_loop_at_most_alpha_of_the_time(reps, runs):
    """Detects missing alpha spending: in this loop group 2's exceedance rate is 0.455 >
    0.45 for every calibration and every inflation (its errors scale with the margin), so
    any certificate the procedure returns is wrong. Five inflation steps each tested at
    alpha = 0.2 would pass with probability 1 - (1 - 0.075)^5 = 0.32 at 150 runs a step;
    spent over the budget, 1 - (1 - 0.0116)^5 = 0.057. The procedure must pass at most alpha
    of the time (one-sided binomial test, p > 1e-4); the fast size detects only gross
    errors (no alpha / 2 split either), the slow one missing spending. Measured: 0 of 40
    (fast), 15 of 400 (slow)."""
    law = scale_free_law(0.455)
    conf = 0.8
    passed = sum(
        _procedure(law, rep, runs, runs, conf, deltas=EASY).certified for rep in range(reps)
    )
    assert stats.binomtest(passed, reps, 1 - conf, alternative="greater").pvalue > 1e-4


def test_find_certify_inflate_certifies_a_valid_loop_and_records_its_steps():
    # the oscillating loop: the monotone fixed point keeps group 0 out (rare), and groups
    # 1, 2 are certified after enough inflation; 500 runs per block show group 0's rarity
    out = _procedure(oscillating_law(), 0, 300, 500, 0.9)
    search = out.search
    assert out.found.converged and out.certified and out.calibration is search.calibration
    assert search.summary().startswith(f"certified at step {search.step} of 5 (inflation x")
    assert len(search.certificates) == search.step
    assert search.certificate.provenance["step"] == search.step
    alphas = [1 - Fraction(repr(c)) for c in search.step_confidences]
    assert sum(alphas) <= Fraction(1, 10) and all(a == Fraction(1, 50) for a in alphas)
    np.testing.assert_allclose(
        search.calibration.margins_,
        out.found.calibration.margins_ * search.factor,
    )
    pac = _procedure(oscillating_law(), 0, 300, 500, 0.9, rank="pac")
    assert pac.rank == "pac" and pac.found.calibration.source_["rank"] == "pac"
    assert pac.certified


def test_inflation_search_reports_not_certified_within_the_budget():
    law = scale_free_law(0.9)
    run = functools.partial(synthetic_run, law)
    blocks = [range(j * 50, (j + 1) * 50) for j in range(3)]
    out = certify_inflations(
        run, quantiles([0.05, 0.1, 0.1]), blocks, inflations=(1, 2, 4), spending=(0.5, 0.25, 0.25)
    )
    assert not out.certified and out.calibration is None and out.step is None
    assert out.summary() == "not certified within the budget of 3 inflation steps"
    assert [c.provenance["inflation"] for c in out.certificates] == [1.0, 2.0, 4.0]
    assert out.step_confidences == (0.975, 0.9875, 0.9875)
    with pytest.raises(ValueError, match="one block of seeds per inflation step: 3 inflations"):
        certify_inflations(run, quantiles([0.1] * 3), blocks[:2], inflations=(1, 2, 4))
    with pytest.raises(ValueError, match="increasing finite factors >= 1"):
        certify_inflations(run, quantiles([0.1] * 3), blocks, inflations=(1, 1, 2))
    with pytest.raises(ValueError, match="summing to at most 1"):
        certify_inflations(
            run, quantiles([0.1] * 3), blocks, inflations=(1, 2, 4), spending=(0.5, 0.5, 0.5)
        )
    with pytest.raises(ValueError, match="appear twice"):
        certified_calibration(run, fit_synthetic, quantiles([0.1] * 3), [[1, 2]], [[2, 3]])
    # The certify stage's arguments are checked before the find stage runs anything.
    calls = []

    def counted(*args):
        calls.append(args)
        return run(*args)

    with pytest.raises(ValueError, match="one block of seeds per inflation step"):
        certified_calibration(counted, fit_synthetic, quantiles([0.1] * 3), [[1, 2]], [[3, 4]])
    with pytest.raises(ValueError, match="summing to at most 1"):
        certified_calibration(
            counted, fit_synthetic, quantiles([0.1] * 3), [[1, 2]], [[3], [4]],
            inflations=(1, 2), spending=(0.9, 0.9),
        )  # fmt: skip
    assert calls == []


# ------------------------------------------------------------------------ the real backend
def _venv(num_envs: int, horizon_s: float = 8.0):
    return gym.make_vec(
        "lf_env:LeaderFollower-v0",
        num_envs=num_envs,
        vectorization_mode="vector_entry_point",
        horizon_s=horizon_s,
    )


def test_certificates_are_the_same_batched_or_not():
    cal = RiskAwareMondrianCP.from_quantiles(TAU, DELTAS, [0.2, 0.15, 0.1], 0.12)
    seeds = [5, 9, 2, 40, 41]
    batched = run_closed_loop(_venv(3), FormationController(), "risk_aware", cal, seeds)
    single = run_closed_loop(_venv(1), FormationController(), "risk_aware", cal, seeds)
    for a, b in zip(batched, single, strict=True):
        for name in ("x_true", "x_hat", "safe", "margin", "group"):
            np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
        assert a.seed == b.seed
    assert certify_trajectories(batched, cal) == certify_trajectories(single, cal)
    assert certify(_venv(2), FormationController(), "risk_aware", cal, seeds) == (
        certify_trajectories(single, cal, method="risk_aware")
    )


def test_the_fast_backend_end_to_end():
    """A RiskAwareMondrianCP fitted on collector runs, certified on fresh runs under its own
    shield: the recorded margins and groups are the calibration's at the estimate's risk,
    and the counts are recomputed here from the runs."""
    venv = _venv(8, horizon_s=10.0)
    model = venv.unwrapped.control_affine_model
    policy = FormationController()

    def risk(x_hat):
        return model.barriers(x_hat).min(-1)

    trues, ests = collect_calibration_data(
        VectorSafetyFilterWrapper(venv, "nominal"), policy, 40, seed=1000
    )
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConformalWarning)
        cal = RiskAwareMondrianCP(TAU, DELTAS, 0.12).fit(trues, ests, risk)
    runs = run_closed_loop(venv, policy, "risk_aware", cal, range(16))
    visits, exceed = np.zeros(3, int), np.zeros(3, int)
    for tr in runs:
        h = risk(tr.x_hat[:-1])
        np.testing.assert_array_equal(tr.margin, cal.margin(h)[0])
        np.testing.assert_array_equal(tr.group, cal.group(h))
        end = min(tr.cut, tr.steps)
        err = np.linalg.norm(tr.x_true[:end] - tr.x_hat[:end], axis=-1)
        for r in range(3):
            here = tr.group[:end] == r
            visits[r] += here.any()
            exceed[r] += (here & (err > tr.margin[:end])).any()
    cert = certify_trajectories(runs, cal, method="risk_aware")
    assert [(g.visits, g.exceedances) for g in cert.groups] == list(
        zip(visits, exceed, strict=True)
    )
    assert cert.runs == 16 and cert.safe_runs == sum(tr.safe.all() for tr in runs)
    # the barrier score and the per-barrier kind through certify(), model's barriers
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConformalWarning)
        score = BarrierScore(model.barriers, model.lipschitz)
        pb = PerBarrierMondrianCP(TAU, DELTAS, 0.12).fit(trues, ests, risk, score=score)
    cert_pb = certify(venv, policy, "risk_aware_per_barrier", pb, range(100, 108))
    assert cert_pb.kind == "per_barrier_mondrian" and cert_pb.score == "barrier"
    assert cert_pb == certify_trajectories(
        run_closed_loop(venv, policy, "risk_aware_per_barrier", pb, range(100, 108)),
        pb,
        score=score,
        method="risk_aware_per_barrier",
    )


def test_run_closed_loop_validates_its_arguments():
    cal = RiskAwareMondrianCP.from_quantiles(TAU, DELTAS, [0.2, 0.15, 0.1], 0.12)
    venv = _venv(2)
    policy = FormationController()
    with pytest.raises(ValueError, match="a repeated seed repeats a run"):
        run_closed_loop(venv, policy, "risk_aware", cal, [1, 2, 1])
    with pytest.raises(ValueError, match="env is already shielded"):
        run_closed_loop(VectorSafetyFilterWrapper(venv, "nominal"), policy, "risk_aware", cal, [1])
    with pytest.raises(ValueError, match="needs a Gymnasium vector env, got"):
        run_closed_loop(gym.make("lf_env:LeaderFollower-v0"), policy, "risk_aware", cal, [1])
    with pytest.raises(KeyError, match=r"records info\['nope'\]"):
        run_closed_loop(venv, policy, "risk_aware", cal, [1], safe_key="nope")
    assert check_seed_blocks([range(3), [7]]) == [[0, 1, 2], [7]]
