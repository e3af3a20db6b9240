"""Tests for safety_filters.qp: exact enumeration vs OSQP vs cvxpy, KKT, edge cases, validation."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from scipy.optimize import linprog, nnls

from safety_filters import qp
from safety_filters.qp import (
    CvxpyBackend,
    OSQPBackend,
    QPResult,
    available_backends,
    cbf_residual,
    prepare_qp,
    solve_qp,
)

LO = np.array([-1.0, -1.5])
HI = np.array([1.0, 1.5])
UNIT_LO = np.array([-1.0, -1.0])
UNIT_HI = np.array([1.0, 1.0])

# Reference backends are built once for the module (their set-up is the slow part).
OSQP = OSQPBackend()
CVXPY = CvxpyBackend()


# --------------------------------------------------------------------------- helpers


def random_batch(
    rng: np.random.Generator, batch: int, m: int = 4, infeasible_frac: float = 0.1
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Random instances around the box LO..HI; roughly infeasible_frac of them infeasible."""
    u_nom = rng.normal(0.0, 1.5, (batch, 2))
    A = rng.normal(size=(batch, m, 2)) * rng.lognormal(0.0, 1.0, (batch, m, 1))
    anchor = rng.uniform(LO, HI, (batch, 2))
    b = np.einsum("bmk,bk->bm", A, anchor) - rng.exponential(0.3, (batch, m))
    bad = rng.random(batch) < infeasible_frac
    b[bad] += 4.0 * np.linalg.norm(A[bad], axis=2)  # pushes the half-planes off the box
    return u_nom, A, b


def objective(u: np.ndarray, u_nom: np.ndarray) -> np.ndarray:
    return 0.5 * np.sum((u - u_nom) ** 2, axis=-1)


def max_violation(u: np.ndarray, A: np.ndarray, b: np.ndarray, lo, hi) -> np.ndarray:
    """Largest violation of a normalised row or box side at u, shape [B] (0 if feasible)."""
    norm = np.hypot(A[..., 0], A[..., 1])  # no underflow for tiny rows
    safe = np.where(norm > 0, norm, 1.0)
    with np.errstate(over="ignore"):  # b / ‖a‖ of a subnormal row: inf, violated for sure
        rows = b / safe - np.einsum("bmk,bk->bm", A / safe[..., None], u)
    rows = np.where(norm > 0, rows, np.maximum(b, 0.0))
    box = np.maximum(np.broadcast_to(lo, u.shape) - u, u - np.broadcast_to(hi, u.shape))
    both = np.concatenate((rows, box), axis=1)
    return np.maximum(both.max(axis=1, initial=-np.inf), 0.0)


def chebyshev_margin(A: np.ndarray, b: np.ndarray, lo, hi) -> float:
    """max t s.t. â_i·u ≥ b̂_i + t for every nonzero row and u in the box (LP, scipy)."""
    norm = np.hypot(A[:, 0], A[:, 1])
    keep = norm > 0
    if np.any(~keep & (b > 0)):
        return -float(b[~keep].max())
    with np.errstate(over="ignore"):
        An, bn = A[keep] / norm[keep, None], b[keep] / norm[keep]
    bn = np.clip(bn, -1e6, 1e6)  # rows of tiny norm: far outside the box either way
    if not len(bn):
        return np.inf
    # Variables (u0, u1, t); minimise −t subject to −â·u + t ≤ −b̂.
    res = linprog(
        c=[0.0, 0.0, -1.0],
        A_ub=np.hstack((-An, np.ones((len(bn), 1)))),
        b_ub=-bn,
        bounds=[(lo[0], hi[0]), (lo[1], hi[1]), (None, 10.0)],
        method="highs",
    )
    assert res.status == 0, res.message
    return -res.fun


def assert_same_solution(
    ref: QPResult,
    other: QPResult,
    u_nom: np.ndarray,
    A: np.ndarray,
    b: np.ndarray,
    lo,
    hi,
    *,
    atol: float = 1e-6,
    label: str = "",
) -> None:
    """Same verdicts; same u where feasible; the fallback clip(u_nom) where infeasible."""
    mismatch = np.flatnonzero(ref.feasible != other.feasible)
    assert mismatch.size == 0, f"{label}: verdicts differ at instances {mismatch[:10]}"
    f = ref.feasible
    np.testing.assert_allclose(other.u[f], ref.u[f], atol=atol, rtol=0, err_msg=label)
    lo, hi = np.broadcast_to(lo, u_nom.shape), np.broadcast_to(hi, u_nom.shape)
    fallback = np.clip(u_nom, lo, hi)
    np.testing.assert_array_equal(ref.u[~f], fallback[~f])
    np.testing.assert_array_equal(other.u[~f], fallback[~f])
    assert not ref.active[~f].any() and not other.active[~f].any()
    viol = max_violation(ref.u[f], A[f], b[f], lo[f], hi[f])
    assert np.all(viol <= 1e-8), f"{label}: exact solution violates by {viol.max()}"


def kkt_residual(u, u_nom, A, b, lo, hi, act_tol: float = 1e-7) -> float:
    """Stationarity residual of u with multipliers λ ≥ 0 on the active set (NNLS).

    Constraints g_i(u) = â_i·u − b̂_i ≥ 0 (rows, normalised) and the four box sides; the KKT
    condition of min ½‖u − u_nom‖² is u − u_nom = Σ λ_i ∇g_i, λ_i ≥ 0, λ_i = 0 off the
    active set. Returns ‖u − u_nom − Σ λ_i ∇g_i‖ minimised over λ ≥ 0.
    """
    grads = []
    norm = np.hypot(A[:, 0], A[:, 1])
    for a, bi, n in zip(A, b, norm, strict=True):
        if n > 0 and abs(a @ u - bi) / n <= act_tol * (1.0 + abs(bi) / n):
            grads.append(a / n)
    for k in range(2):
        e = np.eye(2)[k]
        if abs(u[k] - lo[k]) <= act_tol:
            grads.append(e)
        if abs(u[k] - hi[k]) <= act_tol:
            grads.append(-e)
    rhs = u - u_nom
    if not grads:
        return float(np.linalg.norm(rhs))
    _, rnorm = nnls(np.array(grads).T, rhs)
    return float(rnorm)


def pad_rows(rows: list[tuple[float, float, float]], m: int = 4):
    """A [1, m, 2], b [1, m] from (a0, a1, b) rows, padded with rows far outside the box."""
    rows = list(rows) + [(0.6, 0.8, -100.0)] * (m - len(rows))
    arr = np.array(rows, dtype=float)
    return arr[None, :, :2], arr[None, :, 2]


# Adversarial cases: (name, u_nom, rows, lo, hi, expected u or None, expected feasible,
# well_conditioned). Badly conditioned cases (nearly parallel, single point) are compared by
# objective and feasibility rather than by u.
EPS_ANGLE = 1e-9
CASES = [
    ("parallel_redundant", (0, 0), [(1, 0, 0.2), (2, 0, 0.6)], None, None, (0.3, 0), True, True),
    ("strip_low", (0, 0.4), [(1, 0, 0.2), (-1, 0, -0.5)], None, None, (0.2, 0.4), True, True),
    ("strip_high", (0.9, 0.2), [(1, 0, 0.2), (-1, 0, -0.5)], None, None, (0.5, 0.2), True, True),
    (
        "nearly_parallel_same",
        (0, 0),
        [(1, 0, 0.3), (np.cos(EPS_ANGLE), np.sin(EPS_ANGLE), 0.3)],
        None,
        None,
        (0.3, 0.0),
        True,
        False,
    ),
    (
        "nearly_parallel_wedge",
        (0.1, -0.2),
        [(1, 0, 0.3), (-np.cos(1e-7), -np.sin(1e-7), -0.3 - 1e-9)],
        None,
        None,
        (0.3, -0.2),
        True,
        False,
    ),
    (
        "nearly_parallel_vertex",
        (0.2 - 0.5, 0.1 - 0.5e-6 / 2),
        [(1, 0, 0.2), (np.cos(1e-6), np.sin(1e-6), 0.2 * np.cos(1e-6) + 0.1 * np.sin(1e-6))],
        None,
        None,
        (0.2, 0.1),
        True,
        False,
    ),
    (
        "duplicate",
        (0, 0),
        [(1, 1, 0.5), (1, 1, 0.5), (1, 1, 0.5)],
        None,
        None,
        (0.25, 0.25),
        True,
        True,
    ),
    ("vertex", (0, 0), [(1, 0, 0.3), (0, 1, 0.4)], None, None, (0.3, 0.4), True, True),
    ("line_and_box", (2, 0), [(1, 1, 1.5)], None, None, (1.0, 0.5), True, True),
    ("box_only_active", (3, -3), [(1, 0, -2)], None, None, (1.0, -1.5), True, True),
    ("contradictory", (0, 0), [(1, 0, 0.5), (-1, 0, -0.3)], None, None, None, False, True),
    ("outside_box", (0, 0), [(1, 0, 2.0)], None, None, None, False, True),
    (
        "empty_triangle",
        (0, 0),
        [(1, 0, 0.5), (0, 1, 0.5), (-1, -1, -0.5)],
        None,
        None,
        None,
        False,
        True,
    ),
    ("just_outside_corner", (0, 0), [(1, 1, 2.001)], UNIT_LO, UNIT_HI, None, False, True),
    (
        "single_point",
        (0, 0),
        [(1, 0, 0.5), (-1, 0, -0.5), (0, 1, 0.3), (0, -1, -0.3)],
        None,
        None,
        (0.5, 0.3),
        True,
        False,
    ),
    ("corner_point", (0, 0), [(1, 1, 2.0)], UNIT_LO, UNIT_HI, (1.0, 1.0), True, False),
    ("segment", (0, 2), [(1, 0, 0.5), (-1, 0, -0.5)], None, None, (0.5, 1.5), True, True),
    (
        "u_nom_feasible",
        (0.1, 0.2),
        [(1, 0, -0.5), (0, 1, -0.5)],
        None,
        None,
        (0.1, 0.2),
        True,
        True,
    ),
    # Active row with a zero multiplier: interior-point (CLARABEL) is only ~1e-6 accurate.
    ("u_nom_on_line", (0.1, 0.2), [(1, 0, 0.1), (0, 1, -0.5)], None, None, (0.1, 0.2), True, False),
    ("zero_row_b0", (0.1, 0.2), [(0, 0, 0.0), (1, 0, 0.3)], None, None, (0.3, 0.2), True, True),
    ("zero_row_neg", (0.1, 0.2), [(0, 0, -1.0)], None, None, (0.1, 0.2), True, True),
    ("zero_row_tiny", (0.1, 0.2), [(0, 0, 1e-12)], None, None, (0.1, 0.2), True, True),
    ("zero_row_bad", (0.1, 0.2), [(0, 0, 1.0), (1, 0, 0.3)], None, None, None, False, True),
    ("mixed_scales", (0, 0), [(1e6, 0, 3e5), (0, 1e-6, 4e-7)], None, None, (0.3, 0.4), True, True),
    (
        "degenerate_box",
        (0, 0),
        [(1, 0, 0.2)],
        np.array([0.5, 0.5]),
        np.array([0.5, 0.5]),
        (0.5, 0.5),
        True,
        True,
    ),
]
CASE_IDS = [case[0] for case in CASES]


def case_arrays(case, scale: float = 1.0):
    name, u_nom, rows, lo, hi, expect, feasible, well = case
    A, b = pad_rows(rows)
    lo = LO if lo is None else lo
    hi = HI if hi is None else hi
    return np.array([u_nom], dtype=float), scale * A, scale * b, lo, hi, expect, feasible, well


# --------------------------------------------------------------------------- basics


def test_available_backends_lists_all_three():
    assert available_backends() == ("exact", "osqp", "cvxpy")
    assert qp.BACKENDS == ("exact", "osqp", "cvxpy")


def test_result_unpacks_like_a_tuple():
    A, b = pad_rows([(1, 0, 0.3)])
    result = solve_qp(np.zeros((1, 2)), A, b, LO, HI)
    u, feasible = result[:2]
    u2, feasible2, active, info = result
    assert u is result.u and feasible is result.feasible
    assert u.shape == (1, 2) and feasible.dtype == bool and active.shape == (1, 4)
    np.testing.assert_allclose(u2, [[0.3, 0.0]])
    assert info["backend"] == "exact" and info["iterations"] is None
    assert active.tolist() == [[True, False, False, False]]
    assert feasible2.tolist() == [True]


def test_cbf_residual():
    u = np.array([[1.0, 2.0], [0.0, 0.0]])
    A = np.array([[[1.0, 0.0], [0.0, 1.0]], [[1.0, 1.0], [2.0, 0.0]]])
    b = np.array([[0.5, 3.0], [-1.0, 0.5]])
    np.testing.assert_allclose(cbf_residual(u, A, b, reduce=False), [[0.5, -1.0], [1.0, -0.5]])
    np.testing.assert_allclose(cbf_residual(u, A, b), [-1.0, -0.5])
    assert np.all(cbf_residual(u, np.zeros((2, 0, 2)), np.zeros((2, 0))) == np.inf)


# --------------------------------------------------------------------------- cross-backend


def test_exact_vs_osqp_random(rng):
    u_nom, A, b = random_batch(rng, 5000)
    exact = solve_qp(u_nom, A, b, LO, HI)
    osqp = solve_qp(u_nom, A, b, LO, HI, OSQP)
    assert 0.02 < (~exact.feasible).mean() < 0.3  # both verdicts are exercised
    assert (exact.info["candidate"] > 4).any()  # some vertex optima
    assert_same_solution(exact, osqp, u_nom, A, b, LO, HI, label="osqp")
    np.testing.assert_array_equal(exact.active, osqp.active)


def test_exact_vs_cvxpy_random(rng):
    u_nom, A, b = random_batch(rng, 400)
    exact = solve_qp(u_nom, A, b, LO, HI)
    cvx = solve_qp(u_nom, A, b, LO, HI, CVXPY)
    assert cvx.info["solver"] == "CLARABEL"
    assert_same_solution(exact, cvx, u_nom, A, b, LO, HI, label="cvxpy")


@pytest.mark.parametrize("m", [0, 1, 2, 6])
def test_exact_vs_osqp_other_row_counts(rng, m):
    u_nom, A, b = random_batch(rng, 300, m=m)
    exact = solve_qp(u_nom, A, b, LO, HI)
    osqp = solve_qp(u_nom, A, b, LO, HI, OSQP)
    assert_same_solution(exact, osqp, u_nom, A, b, LO, HI, label=f"m={m}")
    if m == 0:
        np.testing.assert_array_equal(exact.u, np.clip(u_nom, LO, HI))


def test_string_backends_agree(rng):
    u_nom, A, b = random_batch(rng, 20)
    r_osqp = solve_qp(u_nom, A, b, LO, HI, "osqp")
    r_cvx = solve_qp(u_nom, A, b, LO, HI, "cvxpy")
    r_exact = solve_qp(u_nom, A, b, LO, HI, "exact")
    assert r_osqp.info["backend"] == "osqp" and r_cvx.info["backend"] == "cvxpy"
    assert_same_solution(r_exact, r_osqp, u_nom, A, b, LO, HI)
    assert_same_solution(r_exact, r_cvx, u_nom, A, b, LO, HI)


def test_backend_objects_are_made_by_name_and_not_cached(rng):
    """No module-level cache: a name gives a new object; an object is what keeps set-ups."""
    assert not hasattr(qp, "_BACKEND_CACHE")
    first, second = qp.make_backend("osqp"), qp.make_backend("osqp")
    assert isinstance(first, OSQPBackend) and first is not second
    assert isinstance(qp.make_backend("cvxpy", solver="OSQP"), CvxpyBackend)
    with pytest.raises(ValueError, match=r"unknown backend 'nope'"):
        qp.make_backend("nope")
    with pytest.raises(ValueError, match=r"the exact backend is a function"):
        qp.make_backend("exact")
    u_nom, A, b = random_batch(rng, 10)
    by_name = solve_qp(u_nom, A, b, LO, HI, "osqp", eps_abs=1e-9)
    by_object = solve_qp(u_nom, A, b, LO, HI, first)
    np.testing.assert_array_equal(by_name.feasible, by_object.feasible)
    np.testing.assert_allclose(by_name.u, by_object.u, atol=1e-7)


@pytest.mark.parametrize("scale", [1.0, 1e6, 1e-6], ids=["unit", "huge", "tiny"])
@pytest.mark.parametrize("case", CASES, ids=CASE_IDS)
def test_adversarial_cases(case, scale):
    u_nom, A, b, lo, hi, expect, feasible, well = case_arrays(case, scale)
    if case[0] == "zero_row_tiny" and scale > 1:
        # 0·u ≥ 1e-6: zero rows use the absolute tolerance (1e-9), so this one is violated.
        feasible, expect = False, None
    exact = solve_qp(u_nom, A, b, lo, hi)
    assert exact.feasible[0] == feasible
    if expect is not None:
        np.testing.assert_allclose(exact.u[0], expect, atol=1e-6 if well else 1e-5)
    if case[0].startswith("u_nom_"):
        np.testing.assert_array_equal(exact.u, u_nom)  # exactly, not merely close
    for backend in (OSQP, CVXPY):
        other = solve_qp(u_nom, A, b, lo, hi, backend)
        label = f"{case[0]} x{scale:g} {backend.name}"
        if well:
            assert_same_solution(exact, other, u_nom, A, b, lo, hi, label=label)
            continue
        # Degenerate geometry: the optimum is ill-conditioned, compare what is well defined.
        assert other.feasible[0] == feasible, label
        viol = max_violation(other.u, A, b, lo, hi)
        assert viol[0] <= 1e-6, label
        assert abs(objective(other.u, u_nom) - objective(exact.u, u_nom))[0] <= 1e-6, label


def test_scaling_rows_changes_nothing(rng):
    u_nom, A, b = random_batch(rng, 500)
    base = solve_qp(u_nom, A, b, LO, HI)
    for k in (1e6, 1e-6, 1e150, 1e-150):
        row_scale = k * rng.uniform(0.5, 2.0, (500, 4))
        scaled = solve_qp(u_nom, A * row_scale[..., None], b * row_scale, LO, HI)
        np.testing.assert_array_equal(scaled.feasible, base.feasible)
        np.testing.assert_allclose(scaled.u, base.u, atol=1e-12, rtol=0)


def test_huge_offsets_are_clipped_but_keep_their_verdict():
    A, b = pad_rows([(1e-200, 0.0, 1.0), (1.0, 0.0, 0.0)])  # needs u0 >= 1e200: infeasible
    assert not solve_qp(np.zeros((1, 2)), A, b, LO, HI).feasible[0]
    A, b = pad_rows([(1e-200, 0.0, -1.0), (1.0, 0.0, 0.25)])  # u0 >= -1e200: redundant
    result = solve_qp(np.zeros((1, 2)), A, b, LO, HI)
    assert result.feasible[0]
    np.testing.assert_allclose(result.u, [[0.25, 0.0]])
    assert np.all(np.abs(prepare_qp(np.zeros((1, 2)), A, b, LO, HI).offsets) <= 10 * 2.5)


# --------------------------------------------------------------------------- exact backend


def test_exact_kkt_conditions(rng):
    """Optimality of exact solutions checked without any other solver."""
    u_nom, A, b = random_batch(rng, 600, infeasible_frac=0.0)
    lo = rng.uniform(-2.0, -0.1, (600, 2))
    hi = lo + rng.uniform(0.0, 3.0, (600, 2))
    result = solve_qp(u_nom, A, b, lo, hi)
    kinds = set()
    for k in np.flatnonzero(result.feasible):
        u = result.u[k]
        norm = np.linalg.norm(A[k], axis=1)
        assert np.all(A[k] @ u >= b[k] - 1e-9 * (norm * 3.0 + np.abs(b[k])))
        assert np.all(u >= lo[k]) and np.all(u <= hi[k])
        assert kkt_residual(u, u_nom[k], A[k], b[k], lo[k], hi[k]) <= 1e-7 * (
            1.0 + np.linalg.norm(u - u_nom[k])
        ), k
        kinds.add(int(result.active[k].sum()))
    assert kinds >= {0, 1, 2}  # unconstrained, one-line and vertex optima all checked
    assert result.feasible.mean() > 0.5


def test_infeasible_verdicts_are_certified_by_lp(rng):
    u_nom, A, b = random_batch(rng, 300, infeasible_frac=0.3)
    result = solve_qp(u_nom, A, b, LO, HI)
    margins = np.array([chebyshev_margin(A[k], b[k], LO, HI) for k in range(300)])
    np.testing.assert_array_equal(result.feasible, margins > 0)
    assert (~result.feasible).sum() > 30


def test_feasible_u_nom_is_returned_exactly(rng):
    u_nom = rng.uniform(LO, HI, (400, 2))
    A = rng.normal(size=(400, 4, 2))
    b = np.einsum("bmk,bk->bm", A, u_nom) - rng.uniform(0.0, 1.0, (400, 4))
    b[:, 0] = np.einsum("bk,bk->b", A[:, 0], u_nom)  # u_nom on the boundary of row 0
    result = solve_qp(u_nom, A, b, LO, HI)
    assert result.feasible.all()
    np.testing.assert_array_equal(result.u, u_nom)
    assert np.all(result.info["candidate"] == 0)


def test_batch_equals_one_by_one(rng):
    u_nom, A, b = random_batch(rng, 3000)
    batched = solve_qp(u_nom, A, b, LO, HI)  # > one enumeration chunk
    for k in rng.choice(3000, 40, replace=False):
        single = solve_qp(u_nom[k : k + 1], A[k : k + 1], b[k : k + 1], LO, HI)
        np.testing.assert_array_equal(single.u[0], batched.u[k])
        assert single.feasible[0] == batched.feasible[k]


def test_per_instance_box_matches_shared_box(rng):
    u_nom, A, b = random_batch(rng, 60)
    lo = rng.uniform(-2.0, 0.0, (60, 2))
    hi = lo + rng.uniform(0.0, 3.0, (60, 2))
    batched = solve_qp(u_nom, A, b, lo, hi)
    per_osqp = solve_qp(u_nom, A, b, lo, hi, OSQP)
    assert_same_solution(batched, per_osqp, u_nom, A, b, lo, hi)
    for k in range(60):
        single = solve_qp(u_nom[k : k + 1], A[k : k + 1], b[k : k + 1], lo[k], hi[k])
        np.testing.assert_array_equal(single.u[0], batched.u[k])


def test_empty_batch():
    for backend in ("exact", OSQP, CVXPY):
        result = solve_qp(np.zeros((0, 2)), np.zeros((0, 4, 2)), np.zeros((0, 4)), LO, HI, backend)
        assert result.u.shape == (0, 2) and result.feasible.shape == (0,)
        assert result.active.shape == (0, 4)


def test_infeasible_fallback_and_active_flags():
    A, b = pad_rows([(1, 0, 0.5), (-1, 0, -0.3)])
    u_nom = np.array([[3.0, -0.2]])
    for backend in ("exact", OSQP, CVXPY):
        result = solve_qp(u_nom, A, b, LO, HI, backend)
        assert not result.feasible[0]
        np.testing.assert_array_equal(result.u, [[1.0, -0.2]])  # clip(u_nom) to the box
        assert not result.active.any()


def test_active_set_tolerance():
    A, b = pad_rows([(1, 0, 0.3), (0, 1, 0.4), (0, 1, 0.4 - 1e-8), (0, 1, 0.4 - 1e-3)])
    result = solve_qp(np.zeros((1, 2)), A, b, LO, HI)
    np.testing.assert_allclose(result.u, [[0.3, 0.4]])
    assert result.active[0].tolist() == [True, True, True, False]
    strict = solve_qp(np.zeros((1, 2)), A, b, LO, HI, active_tol=1e-12)
    assert strict.active[0].tolist() == [True, True, False, False]


def test_osqp_recovers_from_stalls():
    """A zero-width box makes ADMM stagnate at 1e-9; the polished retry still solves it."""
    u_nom, A, b = (
        np.array([[0.0, 1.0]]),
        np.array([[[0.0, 0.0], [0.0625, 1.0]]]),
        np.array([[0, 1e-6]]),
    )
    lo, hi = np.array([0.0, 0.0]), np.array([1.0, 0.0])
    exact = solve_qp(u_nom, A, b, lo, hi)
    osqp = solve_qp(u_nom, A, b, lo, hi, OSQPBackend())
    np.testing.assert_allclose(exact.u, [[1.6e-5, 0.0]], atol=1e-12)
    assert "retries" in osqp.info
    assert_same_solution(exact, osqp, u_nom, A, b, lo, hi)


def test_osqp_prints_nothing(rng, capfd):
    """OSQP's "Polishing not needed" line (C stdout) is avoided for inactive instances."""
    u_nom = rng.uniform(LO / 2, HI / 2, (50, 2))
    A, b = np.repeat(pad_rows([(1, 0, -0.9)])[0], 50, axis=0), np.full((50, 4), -2.0)
    result = solve_qp(u_nom, A, b, LO, HI, OSQP)
    np.testing.assert_allclose(result.u, u_nom, atol=1e-8)
    assert capfd.readouterr().out == ""


def test_osqp_reports_iterations_and_status(rng):
    u_nom, A, b = random_batch(rng, 50)
    result = solve_qp(u_nom, A, b, LO, HI, OSQP)
    assert result.info["iterations"].shape == (50,)
    assert set(result.info["status"]) <= {"solved", "solved inaccurate", "primal infeasible"}
    np.testing.assert_array_equal(result.feasible, result.info["status"] != "primal infeasible")


# --------------------------------------------------------------------------- property test

coord = st.floats(-3.0, 3.0, allow_nan=False, allow_infinity=False)
small_int = st.integers(-3, 3).map(float)  # integer data makes degenerate geometry likely


width = st.one_of(st.just(0.0), st.floats(1e-3, 3.0))  # zero-width boxes included


@st.composite
def small_instance(draw):
    m = draw(st.integers(1, 4))
    value = draw(st.sampled_from([coord, small_int]))
    u_nom = np.array([draw(value), draw(value)])
    A = np.array([[draw(value), draw(value)] for _ in range(m)])
    b = np.array([draw(value) for _ in range(m)])
    lo = np.array([draw(st.floats(-2.0, 0.0)), draw(st.floats(-2.0, 0.0))])
    hi = lo + np.array([draw(width), draw(width)])
    return u_nom, A, b, lo, hi


@settings(max_examples=500, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(small_instance())
def test_property_exact_matches_osqp(instance):
    u_nom, A, b, lo, hi = instance
    args = (u_nom[None], A[None], b[None], lo, hi)
    exact = solve_qp(*args)
    margin = chebyshev_margin(A, b, lo, hi)
    # Oracle-free checks first: the LP verdict, feasibility and KKT optimality.
    if abs(margin) > 1e-7:  # else: empty or a single point/segment up to rounding
        assert exact.feasible[0] == (margin > 0)
    if exact.feasible[0]:
        assert max_violation(exact.u, A[None], b[None], lo, hi)[0] <= 1e-8
        step = np.linalg.norm(exact.u[0] - u_nom)
        assert kkt_residual(exact.u[0], u_nom, A, b, lo, hi) <= 1e-7 * (1.0 + step)
    if np.any(hi - lo < 1e-3) or abs(margin) <= 1e-7:
        # Zero-width boxes are equality rows, on which ADMM at 1e-9 stagnates (OSQP itself
        # then returns ~1e-5-accurate points); thin feasible sets make both verdicts
        # defensible. OSQP is only an oracle on the well-posed remainder.
        return
    osqp = solve_qp(*args, OSQP)
    if osqp.info["status"][0] == "maximum iterations reached":
        # ADMM converges slowly in narrow wedges (two active constraints a few degrees
        # apart): OSQP gives up there, and the exact answer was checked above without it.
        return
    assert osqp.feasible[0] == exact.feasible[0]
    if exact.feasible[0]:
        gap = objective(osqp.u, u_nom) - objective(exact.u, u_nom)
        assert abs(gap[0]) <= 1e-6
        # u itself is pinned down to 1e-6 unless the feasible set is very thin there.
        if margin > 1e-3:
            np.testing.assert_allclose(osqp.u, exact.u, atol=1e-6)


# --------------------------------------------------------------------------- validation


def _valid():
    A, b = pad_rows([(1, 0, 0.3)])
    A, b = np.repeat(A, 3, axis=0), np.repeat(b, 3, axis=0)
    return np.zeros((3, 2)), A, b


@pytest.mark.parametrize(
    ("mutate", "match"),
    [
        (
            lambda u, A, b: (np.zeros(2), A[:1], b[:1]),
            r"u_nom must have shape \[B, 2\].*u_nom\[None\]",
        ),
        (lambda u, A, b: (np.zeros((3, 3)), A, b), r"u_nom must have shape \[B, 2\], got \(3, 3\)"),
        (
            lambda u, A, b: (u, A[:, :, 0], b),
            r"A must have shape \[B, m, 2\] with B = 3, got \(3, 4\)",
        ),
        (lambda u, A, b: (u, A[:2], b), r"A must have shape .* got \(2, 4, 2\)"),
        (
            lambda u, A, b: (u, A, b[:, :3]),
            r"b must have shape \[B, m\] = \[3, 4\] .* got \(3, 3\)",
        ),
    ],
    ids=["u_nom_1d", "u_nom_3cols", "A_2d", "A_batch", "b_rows"],
)
def test_shape_validation(mutate, match):
    u, A, b = mutate(*_valid())
    with pytest.raises(ValueError, match=match):
        solve_qp(u, A, b, LO, HI)


@pytest.mark.parametrize(
    ("name", "index", "value"),
    [("u_nom", 2, np.nan), ("A", 1, np.inf), ("b", 0, -np.inf), ("b", 2, np.nan)],
)
def test_non_finite_inputs_name_argument_and_instance(name, index, value):
    u, A, b = _valid()
    arrays = {"u_nom": u, "A": A, "b": b}
    arrays[name].reshape(3, -1)[index, 0] = value
    with pytest.raises(ValueError, match=rf"{name} contains NaN or inf at instance {index}"):
        solve_qp(u, A, b, LO, HI)


def test_box_validation():
    u, A, b = _valid()
    with pytest.raises(ValueError, match=r"u_min must be <= u_max .* at instance 0"):
        solve_qp(u, A, b, np.array([0.5, 0.0]), np.array([0.4, 1.0]))
    lo = np.tile(LO, (3, 1))
    lo[1] = [2.0, 0.0]
    with pytest.raises(ValueError, match=r"u_min = \[2.0, 0.0\] .* at instance 1"):
        solve_qp(u, A, b, lo, HI)
    with pytest.raises(ValueError, match=r"u_min must have shape \[2\] .* got \(3,\)"):
        solve_qp(u, A, b, np.zeros(3), HI)
    with pytest.raises(ValueError, match=r"u_max must have shape .* \[3, 2\].*got \(2, 2\)"):
        solve_qp(u, A, b, LO, np.ones((2, 2)))
    with pytest.raises(ValueError, match=r"u_max must be finite .* at instance 0"):
        solve_qp(u, A, b, LO, np.array([np.inf, 1.0]))


def test_option_validation():
    u, A, b = _valid()
    with pytest.raises(ValueError, match=r"unknown backend 'gurobi'; expected one of 'exact', "):
        solve_qp(u, A, b, LO, HI, "gurobi")
    with pytest.raises(ValueError, match=r"tol must be a finite number >= 0, got -1"):
        solve_qp(u, A, b, LO, HI, tol=-1e-9)
    with pytest.raises(ValueError, match=r"active_tol must be a finite number >= 0, got nan"):
        solve_qp(u, A, b, LO, HI, active_tol=float("nan"))
    with pytest.raises(ValueError, match=r"cannot be applied to a backend instance"):
        solve_qp(u, A, b, LO, HI, OSQP, eps_abs=1e-3)
    with pytest.raises(ValueError, match=r"solver 'NOPE' is not installed"):
        CvxpyBackend(solver="NOPE")
    with pytest.raises(TypeError):
        solve_qp(u, A, b, LO, HI, "exact", eps_abs=1e-3)


def test_unvalidated_path_equals_validated_solve_qp():
    """The shield's validate=False path gives the validating solver's numbers, bit for bit."""
    rng = np.random.default_rng(77)
    lo, hi = np.array([-0.5, -2.5]), np.array([2.0, 2.5])
    for m in (1, 4, 6):
        u_nom = rng.uniform(-3, 3, (500, 2))
        A = rng.normal(size=(500, m, 2)) * np.exp(rng.normal(0, 2, (500, m, 1)))
        b = rng.normal(size=(500, m))
        A[:20, 0] = 0.0  # zero rows, satisfied or not
        b[:10, 0] = -1.0
        A[20:40, 1 % m] = A[20:40, 0]  # parallel duplicates
        per_instance = (np.broadcast_to(lo, (500, 2)).copy(), np.broadcast_to(hi, (500, 2)))
        for box in ((lo, hi), per_instance):
            ref = solve_qp(u_nom, A, b, *box)
            fast = solve_qp(u_nom, A, b, *box, validate=False)
            np.testing.assert_array_equal(fast.u, ref.u)
            np.testing.assert_array_equal(fast.feasible, ref.feasible)
            np.testing.assert_array_equal(fast.active, ref.active)
            np.testing.assert_array_equal(fast.info["candidate"], ref.info["candidate"])
        # A shared box and the same box per instance give the same numbers too.
        shared = solve_qp(u_nom, A, b, lo, hi)
        np.testing.assert_array_equal(shared.u, solve_qp(u_nom, A, b, *per_instance).u)
        prepared = prepare_qp(u_nom, A, b, lo, hi, validate=False)
        np.testing.assert_array_equal(prepared.normals, prepare_qp(u_nom, A, b, lo, hi).normals)


def test_a_reference_solver_that_cannot_decide_says_so():
    """CLARABEL stalls on two nearly duplicate rows scaled by 1e6 (found by the fuzz in
    benchmarks/bench_soak.py); the backend retries, then reports no verdict rather than an
    infeasibility the exact solver (and an LP: the feasible set holds a ball of radius 1.2)
    refutes."""
    u_nom = np.array([[0.10438339344685695, 1.9091966525376256]])
    A = np.array([[[-969941.4754417408, 243338.3122689458],
                   [-969941.4756850791, 243338.3112990042],
                   [969941.4754417408, -243338.3122689458],
                   [-243338.3122689458, -969941.4754417408]]])  # fmt: skip
    b = np.array([[-123375.04295149403, -123375.140404971, -9876624.957048506, -50000000.0]])
    lo, hi = np.array([-0.5, -2.5]), np.array([2.0, 2.5])
    exact = solve_qp(u_nom, A, b, lo, hi, "exact")
    assert exact.feasible[0] and chebyshev_margin(A[0], b[0], lo, hi) > 1.0
    ref = solve_qp(u_nom, A, b, lo, hi, CvxpyBackend())
    if ref.info["verdict"][0]:  # a future solver may decide it: then it must agree
        assert ref.feasible[0]
    else:
        assert not ref.feasible[0] and ref.info["status"][0].startswith("no verdict")
