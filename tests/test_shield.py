"""The conformal CBF-QP shield: assembly vs finite differences, the CBF condition, fallbacks."""

from __future__ import annotations

import numpy as np
import pytest

from lf_env import LeaderFollowerModel
from safety_filters import ConformalCBFShield, GlobalCP, RiskAwareMondrianCP
from safety_filters.cbf import cbf_constraints, lie_derivatives
from safety_filters.qp import OSQPBackend, cbf_residual, solve_qp

MODEL = LeaderFollowerModel()
CP = RiskAwareMondrianCP.from_quantiles((0.1, 0.45), (0.01, 0.10, 0.45), [0.30, 0.12, 0.05], 0.12)


def _states(rng, n, phi=(-0.7, 0.7), dist=(0.6, 2.8)):
    return np.column_stack([rng.uniform(*dist, n), rng.uniform(-0.8, 0.8, n), rng.uniform(*phi, n)])


def _h_tilde(x):
    h = MODEL.barriers(x)
    q, _ = CP.margin(h.min(-1))
    return h - q[:, None]


def _buffer_states(rng):
    """States whose risk h lies inside the buffers [tau, tau + eps], where q~' != 0."""
    x = _states(rng, 3000)
    risk = MODEL.barriers(x).min(-1)
    inside = ((risk > 0.1 + 1e-3) & (risk < 0.22 - 1e-3)) | (
        (risk > 0.45 + 1e-3) & (risk < 0.57 - 1e-3)
    )
    return x[inside][:300]


def test_margin_gradient_term_vs_finite_differences(rng):
    """L_f h~ + L_g h~ u equals d/dt h~(x(t)) by finite differences, inside the buffers."""
    x = _buffer_states(rng)
    n = len(x)
    assert n > 50
    u_lead = np.column_stack([rng.uniform(0, 1, n), rng.uniform(-1, 1, n)])
    u = np.column_stack([rng.uniform(-0.5, 2, n), rng.uniform(-2, 2, n)])
    con = cbf_constraints(MODEL, x, u_lead, CP, 3.0)
    assert np.all(con.dq_dh != 0)
    xdot = MODEL.f(x, u_lead) + np.einsum("bij,bj->bi", MODEL.g(x), u)
    dt = 1e-7
    fd = (_h_tilde(x + dt * xdot) - _h_tilde(x - dt * xdot)) / (2 * dt)
    lie = con.lf_h_tilde + np.einsum("blm,bm->bl", con.A, u)
    np.testing.assert_allclose(lie, fd, atol=1e-5)
    # Without the q~' term the derivative would be wrong: the test can tell the difference.
    lf_h, lg_h = lie_derivatives(MODEL, x, u_lead)
    plain = lf_h + np.einsum("blm,bm->bl", lg_h, u)
    assert np.abs(plain - fd).max() > 0.1


def test_model_fast_path_equals_generic_chain_rule(rng):
    x = _states(rng, 500)
    u_lead = np.column_stack([rng.uniform(0, 1, 500), rng.uniform(-1, 1, 500)])

    class Generic:  # the same model without its analytic lie_derivatives
        lipschitz, u_min, u_max = MODEL.lipschitz, MODEL.u_min, MODEL.u_max
        f, g = staticmethod(MODEL.f), staticmethod(MODEL.g)
        barriers, barrier_jacobian = (
            staticmethod(MODEL.barriers),
            staticmethod(MODEL.barrier_jacobian),
        )

    lf_fast, lg_fast = lie_derivatives(MODEL, x, u_lead)
    lf_gen, lg_gen = lie_derivatives(Generic(), x, u_lead)
    np.testing.assert_allclose(lf_fast, lf_gen, atol=1e-12)
    np.testing.assert_allclose(lg_fast, lg_gen, atol=1e-12)


def test_fused_barriers_and_lie_derivatives_are_the_models_own(rng):
    """The shield's one-pass path gives the model's barriers and Lie derivatives bit for bit,
    NaN and L <= 0 rows included, and the shield's constraints equal those of a model
    without it."""
    x = _states(rng, 300)
    x[:3] = [[np.nan, 0.1, 0.2], [0.0, 0.1, 0.2], [-0.5, 0.3, 4.0]]
    u_lead = np.column_stack([rng.uniform(0, 1, 300), rng.uniform(-1, 1, 300)])
    with np.errstate(invalid="ignore"):
        h, lf, lg = MODEL.barriers_and_lie_derivatives(x, u_lead)
        lf_m, lg_m = MODEL.lie_derivatives(x, u_lead)
        np.testing.assert_array_equal(h, MODEL.barriers(x))
    np.testing.assert_array_equal(lf, lf_m)
    np.testing.assert_array_equal(lg, lg_m)

    class Unfused:  # the same model without the one-pass method
        lipschitz, u_min, u_max = MODEL.lipschitz, MODEL.u_min, MODEL.u_max
        f, g = staticmethod(MODEL.f), staticmethod(MODEL.g)
        barriers, barrier_jacobian = (
            staticmethod(MODEL.barriers),
            staticmethod(MODEL.barrier_jacobian),
        )
        lie_derivatives = staticmethod(MODEL.lie_derivatives)

    good = slice(3, None)
    fused = cbf_constraints(MODEL, x[good], u_lead[good], CP, 3.0)
    plain = cbf_constraints(Unfused(), x[good], u_lead[good], CP, 3.0)
    for name in ("A", "b", "h", "h_tilde", "lf_h_tilde", "q_tilde"):
        np.testing.assert_array_equal(getattr(fused, name), getattr(plain, name))


def test_lie_derivatives_are_chain_rule_of_model(rng):
    x = _states(rng, 200)
    u_lead = np.column_stack([rng.uniform(0, 1, 200), rng.uniform(-1, 1, 200)])
    u = np.column_stack([rng.uniform(-0.5, 2, 200), rng.uniform(-2, 2, 200)])
    con = cbf_constraints(MODEL, x, u_lead, CP, 3.0)
    xdot = MODEL.f(x, u_lead) + np.einsum("bij,bj->bi", MODEL.g(x), u)
    dt = 1e-7
    fd = (_h_tilde(x + dt * xdot) - _h_tilde(x - dt * xdot)) / (2 * dt)
    lhs = np.einsum("blm,bm->bl", con.A, u)
    lf = -con.b - 3.0 * con.h_tilde
    np.testing.assert_allclose(lhs + lf, fd, atol=1e-5)
    np.testing.assert_allclose(lf, con.lf_h_tilde, atol=1e-12)


@pytest.mark.parametrize("backend", ["exact", "osqp"])
def test_cbf_condition_holds_at_returned_action(rng, backend):
    n = 400
    x = _states(rng, n)
    u_lead = np.column_stack([rng.uniform(0, 1, n), rng.uniform(-1, 1, n)])
    u_nom = np.column_stack([rng.uniform(-0.5, 2, n), rng.uniform(-2.5, 2.5, n)])
    shield = ConformalCBFShield(MODEL, CP, backend=backend)
    u, rep = shield.filter(x, u_nom, u_lead)
    con = cbf_constraints(MODEL, x, u_lead, CP, 3.0)
    ok = rep.feasible
    assert ok.mean() > 0.5
    assert np.all(cbf_residual(u[ok], con.A[ok], con.b[ok]) >= -1e-6)
    assert np.all((u >= MODEL.u_min - 1e-9) & (u <= MODEL.u_max + 1e-9))
    # Where the nominal action already satisfies the constraints it is returned unchanged.
    nom_ok = np.all(np.einsum("blm,bm->bl", con.A, u_nom) >= con.b, -1)
    nom_ok &= np.all((u_nom >= MODEL.u_min) & (u_nom <= MODEL.u_max), -1)
    np.testing.assert_allclose(u[nom_ok], u_nom[nom_ok], atol=1e-6)


def test_backends_agree_through_the_shield(rng):
    n = 200
    x = _states(rng, n)
    u_lead = np.column_stack([rng.uniform(0, 1, n), rng.uniform(-1, 1, n)])
    u_nom = np.column_stack([rng.uniform(-0.5, 2, n), rng.uniform(-2.5, 2.5, n)])
    ue, re = ConformalCBFShield(MODEL, CP, backend="exact").filter(x, u_nom, u_lead)
    uo, ro = ConformalCBFShield(MODEL, CP, backend="osqp").filter(x, u_nom, u_lead)
    np.testing.assert_array_equal(re.feasible, ro.feasible)
    np.testing.assert_allclose(ue[re.feasible], uo[re.feasible], atol=1e-6)


def test_each_shield_keeps_its_own_qp_backend(rng, monkeypatch):
    """The OSQP set-up belongs to the shield: built once, reused every step, never shared."""
    n = 50
    x = _states(rng, n)
    u_lead = np.column_stack([rng.uniform(0, 1, n), rng.uniform(-1, 1, n)])
    u_nom = np.column_stack([rng.uniform(-0.5, 2, n), rng.uniform(-2.5, 2.5, n)])
    first, second = (ConformalCBFShield(MODEL, CP, backend="osqp") for _ in range(2))
    assert isinstance(first._qp_backend, OSQPBackend)
    assert first._qp_backend is not second._qp_backend
    backend = first._qp_backend
    first.filter(x, u_nom, u_lead)
    # Later steps build no backend: they reuse the shield's object and its solvers.
    monkeypatch.setattr(OSQPBackend, "__init__", lambda *a, **k: pytest.fail("new backend"))
    u1, _ = first.filter(x, u_nom, u_lead)
    assert first._qp_backend is backend
    u2, _ = ConformalCBFShield(MODEL, CP).filter(x, u_nom, u_lead)
    np.testing.assert_allclose(u1, u2, atol=1e-6)


def test_infeasible_gives_minimal_relaxation_not_u_nom():
    # Margin so large that the tightened FOV barriers are deeply negative: infeasible.
    big = GlobalCP.from_quantile(0.01, 0.9)
    x = np.array([[1.5, 0.0, 0.5], [1.5, 0.2, -0.6]])
    u_nom = np.array([[1.0, 2.0], [1.0, -2.0]])
    u_lead = np.array([[0.6, 0.0], [0.6, 0.2]])
    shield = ConformalCBFShield(MODEL, big)
    u, rep = shield.filter(x, u_nom, u_lead)
    assert not rep.feasible.any()
    assert rep.fallback_names() == ["infeasible", "infeasible"]
    assert np.all(np.linalg.norm(u - u_nom, axis=-1) > 1e-3)
    con = cbf_constraints(MODEL, x, u_lead, big, 3.0)
    w = np.maximum(np.linalg.norm(con.A, axis=-1), 1e-6)
    s = rep.relaxation
    assert np.all(s > 0)
    at = solve_qp(u_nom, con.A, con.b - s[:, None] * w, MODEL.u_min, MODEL.u_max)
    below = solve_qp(u_nom, con.A, con.b - 0.99 * s[:, None] * w, MODEL.u_min, MODEL.u_max)
    assert at.feasible.all() and not below.feasible.any()


def test_bad_inputs_are_flagged_and_stop_without_raising():
    shield = ConformalCBFShield(MODEL, CP)
    x = np.array([[1.5, 0.0, 0.0], [np.nan, 0.0, 0.0], [1.5, 0.0, 0.0], [0.0, 0.0, 0.0]])
    u_nom = np.array([[1.0, 0.0], [1.0, 0.0], [np.inf, 0.0], [1.0, 0.0]])
    u_lead = np.zeros((4, 2))
    u, rep = shield.filter(x, u_nom, u_lead)
    assert rep.fallback_names() == ["none", "bad_input", "bad_input", "bad_input"]
    np.testing.assert_array_equal(u[1:], 0.0)
    assert rep.feasible.tolist() == [True, False, False, False]


def test_infinite_margin_means_no_certificate_and_its_fallback():
    cp = RiskAwareMondrianCP.from_quantiles(
        (0.1, 0.45), (0.01, 0.10, 0.45), [np.inf, 0.1, 0.05], 0.12
    )
    x = np.array([[1.5, 0.0, 0.7], [1.5, 0.0, 0.0]])  # risk group 0 (inf) and group 2
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        shield = ConformalCBFShield(MODEL, cp)
        stopping = ConformalCBFShield(MODEL, cp, fallback={"no_certificate": "stop"})
    u, rep = shield.filter(x, np.ones((2, 2)), np.zeros((2, 2)))
    assert rep.fallback_names() == ["no_certificate", "none"]
    assert rep.fallback_action_names() == ["largest_margin", "none"]  # the default
    assert not rep.feasible[0] and rep.feasible[1]
    u, rep = stopping.filter(x, np.ones((2, 2)), np.zeros((2, 2)))
    assert rep.fallback_action_names() == ["stop", "none"]
    np.testing.assert_array_equal(u[0], 0.0)


def test_lost_estimate_held_then_stop():
    shield = ConformalCBFShield(MODEL, CP, max_hold_steps=3)
    x = np.tile([1.5, 0.0, 0.0], (3, 1))
    u, rep = shield.filter(
        x, np.ones((3, 2)), np.zeros((3, 2)),
        estimate_valid=np.array([True, False, False]), steps_since_valid=np.array([0, 3, 4]),
    )  # fmt: skip
    assert rep.fallback_names() == ["none", "none", "estimate_lost"]
    assert rep.estimate_held.tolist() == [False, True, True]
    np.testing.assert_array_equal(u[2], 0.0)


def test_construction_errors():
    with pytest.raises(ValueError, match="cbf_gain must be finite and > 0"):
        ConformalCBFShield(MODEL, CP, cbf_gain=0.0)
    with pytest.raises(ValueError, match="unknown backend"):
        ConformalCBFShield(MODEL, CP, backend="gurobi")
    with pytest.raises(ValueError, match="max_hold_steps"):
        ConformalCBFShield(MODEL, CP, max_hold_steps=-1)
    with pytest.raises(ValueError, match="threshold"):
        ConformalCBFShield(MODEL, CP, expected_thresholds=(0.2, 0.5))
    with pytest.raises(ValueError, match="has no 'f'"):
        ConformalCBFShield(object(), CP)
    with pytest.raises(ValueError, match=r"u_nom must have shape \(2, 2\)"):
        ConformalCBFShield(MODEL, CP).filter(np.ones((2, 3)), np.ones((3, 2)), np.zeros((2, 2)))


def test_buffer_wider_than_gap_and_bad_miscoverage_rejected():
    with pytest.raises(ValueError, match="buffer"):
        RiskAwareMondrianCP(thresholds=(0.1, 0.2), miscoverage=0.1, buffer=0.15)
    with pytest.raises(ValueError, match="miscoverage"):
        RiskAwareMondrianCP((0.1, 0.45), miscoverage=(0.01, 1.0, 0.45), buffer=0.12)


class _PerBarrier:
    """A margin per barrier: barrier l's margin is ``weights[l]`` times CP's smooth margin."""

    thresholds = (0.1, 0.45)

    def __init__(self, weights):
        self.weights = np.asarray(weights, dtype=float)

    def margin(self, h):
        q, dq = CP.margin(h)
        return q[..., None] * self.weights, dq[..., None] * self.weights

    def group(self, h):
        return CP.group(h)


def test_per_barrier_margins_tighten_each_barrier_by_its_own(rng):
    """h~_l = h_l - L_l q~_l, and the q~' term of each barrier vs finite differences."""
    src = _PerBarrier([0.2, 0.2, 1.0, 1.0])  # a small range margin, the full bearing one
    x = _buffer_states(rng)
    n = len(x)
    u_lead = np.column_stack([rng.uniform(0, 1, n), rng.uniform(-1, 1, n)])
    u = np.column_stack([rng.uniform(-0.5, 2, n), rng.uniform(-2, 2, n)])
    con = cbf_constraints(MODEL, x, u_lead, src, 3.0)
    h = MODEL.barriers(x)
    q, _ = CP.margin(h.min(-1))
    np.testing.assert_allclose(con.h_tilde, h - q[:, None] * src.weights, atol=1e-15)
    np.testing.assert_allclose(con.q_barrier, q[:, None] * src.weights)
    np.testing.assert_allclose(con.q_tilde, q)  # the largest barrier margin

    def h_tilde(xs):
        hs = MODEL.barriers(xs)
        qs, _ = src.margin(hs.min(-1))
        return hs - qs

    xdot = MODEL.f(x, u_lead) + np.einsum("bij,bj->bi", MODEL.g(x), u)
    dt = 1e-7
    fd = (h_tilde(x + dt * xdot) - h_tilde(x - dt * xdot)) / (2 * dt)
    np.testing.assert_allclose(con.lf_h_tilde + np.einsum("blm,bm->bl", con.A, u), fd, atol=1e-5)


def test_per_barrier_margin_through_the_shield_and_no_certificate():
    shield = ConformalCBFShield(MODEL, _PerBarrier([0.5, 0.5, 1.0, 1.0]))
    x = np.array([[1.5, 0.0, 0.0], [1.5, 0.0, 0.7]])
    u, rep = shield.filter(x, np.array([[0.5, 0.0], [0.5, 1.0]]), np.zeros((2, 2)))
    assert rep.feasible.all() and rep.barrier_margin.shape == (2, 4)
    np.testing.assert_allclose(rep.barrier_margin[:, 0], 0.5 * rep.margin)
    with pytest.warns(Warning, match="infinite quantile"):
        inf = RiskAwareMondrianCP.from_quantiles((0.1, 0.45), 0.1, [np.inf, 0.1, 0.05], 0.12)

    class _InfBearing(_PerBarrier):
        def margin(self, h):
            q, dq = inf.margin(h)
            return np.stack([0 * q, 0 * q, q, q], -1), np.stack([0 * dq, 0 * dq, dq, dq], -1)

    shield = ConformalCBFShield(MODEL, _InfBearing([1, 1, 1, 1]))
    _, rep = shield.filter(x, np.array([[0.5, 0.0], [0.5, 0.0]]), np.zeros((2, 2)))
    # The second estimate is in the high-risk group: the bearing barriers have no finite
    # margin, so the row has no certificate even though the range's margin is 0.
    assert rep.fallback_names() == ["none", "no_certificate"]


# Scattered rows, blocks of rows (read as slices) and one source for every row.
@pytest.mark.parametrize("index", [[0, 1, 0, 1, 1, 0], [0, 0, 0, 1, 1, 1], [1] * 6])
def test_margin_argument_of_filter_and_row_margins(rng, index):
    from safety_filters.shield import RowMargins

    x = _states(rng, 6)
    u_nom = np.column_stack([rng.uniform(0, 1, 6), rng.uniform(-1, 1, 6)])
    lead = np.zeros((6, 2))
    big = RiskAwareMondrianCP.from_quantiles((0.1, 0.45), 0.1, [0.4, 0.3, 0.2], 0.12)
    rows = RowMargins([CP, big], index)
    u, rep = ConformalCBFShield(MODEL).filter(x, u_nom, lead, margin=rows)
    for i, src in enumerate([(CP, big)[k] for k in index]):
        ui, ri = ConformalCBFShield(MODEL, src).filter(x[i : i + 1], u_nom[i : i + 1], lead[:1])
        np.testing.assert_array_equal(u[i], ui[0])
        assert rep.margin[i] == ri.margin[0] and rep.risk_group[i] == ri.risk_group[0]
    np.testing.assert_array_equal(rows.subset(np.array([1, 2])).index, np.take(index, [1, 2]))
    with pytest.raises(ValueError, match="index must be"):
        RowMargins([CP], [0, 1])
    with pytest.raises(ValueError, match="margin must be a MarginSource"):
        ConformalCBFShield(MODEL).filter(x, u_nom, lead, margin=0.3)
