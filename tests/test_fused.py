"""solve_cbf_qp, the shield's one-pass assembly and exact QP, against its reference: the same
numbers, bit for bit, as cbf_constraints followed by solve_qp on the exact backend."""

from __future__ import annotations

import numpy as np
import pytest

from lf_env import LeaderFollowerModel
from safety_filters import GlobalCP, PerBarrierMondrianCP, RiskAwareMondrianCP
from safety_filters.cbf import cbf_constraints, solve_cbf_qp
from safety_filters.conformal import ZeroMargin
from safety_filters.qp import solve_qp

MODEL = LeaderFollowerModel()
CP = RiskAwareMondrianCP.from_quantiles((0.1, 0.45), (0.01, 0.10, 0.45), [0.30, 0.12, 0.05], 0.12)
PER_BARRIER = PerBarrierMondrianCP.from_quantiles(
    (0.1, 0.45), (0.01, 0.10, 0.45), [0.3, 0.2, 0.1],
    [[1.0, 0.5, 2.0, 1.5], [1.0, 1.0, 0.5, 0.5], [0.2, 0.3, 0.4, 0.1]], 0.12,
)  # fmt: skip
# A group without a certificate: its instances get infinite rows, which are solved and ignored.
NO_CERT = RiskAwareMondrianCP.from_quantiles(
    (0.1, 0.45), (0.01, 0.10, 0.45), [np.inf, 0.12, 0.05], 0.12
)


def _assert_same(model, x, u_lead, margin, u_nom, gain=3.0):
    con = cbf_constraints(model, x, u_lead, margin, gain)
    # validate=False: the reference takes infinite and NaN rows too, as the shield's call does.
    ref = solve_qp(u_nom, con.A, con.b, model.u_min, model.u_max, validate=False)
    got_con, got, intervention, finite = solve_cbf_qp(
        model, x, u_lead, margin, gain, u_nom, model.u_min, model.u_max
    )
    assert finite == (np.isfinite(con.A).all() and np.isfinite(con.b).all())
    for field in ("A", "b", "h", "h_tilde", "lf_h_tilde", "q_tilde", "dq_dh", "risk", "argmin",
                  "q_barrier"):  # fmt: skip
        np.testing.assert_array_equal(getattr(got_con, field), getattr(con, field), err_msg=field)
    for field in ("u", "feasible", "active"):
        np.testing.assert_array_equal(getattr(got, field), getattr(ref, field), err_msg=field)
    np.testing.assert_array_equal(got.info["candidate"], ref.info["candidate"])
    du = ref.u - u_nom
    np.testing.assert_array_equal(intervention, np.sqrt(du[:, 0] ** 2 + du[:, 1] ** 2))
    return ref


@pytest.mark.parametrize(
    "margin", [CP, PER_BARRIER, NO_CERT, ZeroMargin(), GlobalCP.from_quantile(0.01, 0.9)]
)
@pytest.mark.parametrize("batch", [1, 127, 128, 1000 + 37])
def test_same_numbers_as_assembly_then_exact_qp(margin, batch, rng):
    """Every candidate kind, infeasible instances and blocks of every fill are covered."""
    x = np.column_stack(
        [
            rng.uniform(0.2, 3.3, batch),
            rng.uniform(-1.2, 1.2, batch),
            rng.uniform(-0.95, 0.95, batch),
        ]
    )
    u_lead = rng.uniform(-1.5, 1.5, (batch, 2))
    u_nom = rng.uniform(-3.0, 3.0, (batch, 2))
    ref = _assert_same(MODEL, x, u_lead, margin, u_nom)
    if batch > 1000 and margin is CP:  # the enumeration and infeasibility, not only candidate 0
        assert (ref.info["candidate"] > 0).any() and not ref.feasible.all()


class _RowsModel:
    """A model whose barriers and Lie derivatives are given arrays (zero, tiny, huge, NaN rows)."""

    def __init__(self, h, lf, lg) -> None:
        self.h, self.lf, self.lg = h, lf, lg
        self.lipschitz = np.ones(h.shape[1])
        self.u_min, self.u_max = np.array([-1.0, -2.0]), np.array([1.0, 2.0])

    def barriers(self, x):
        return self.h

    def lie_derivatives(self, x, u_lead):
        return self.lf, self.lg

    f = g = barrier_jacobian = None


def test_same_numbers_on_rows_that_need_care(rng):
    """Zero rows (held or not), rows whose squares overflow or underflow (their norm by
    hypot) and rows with NaN give what the reference gives."""
    batch, n_b = 300, 3
    h = rng.uniform(-0.2, 1.0, (batch, n_b))
    lf = rng.uniform(-2.0, 2.0, (batch, n_b))
    lg = rng.standard_normal((batch, n_b, 2))
    lg[::7, 0] = 0.0
    lg[::11, 1] *= 1e200
    lg[::13, 2] *= 1e-200
    lg[5, 1, 0] = np.nan
    h[::17, 0] = -5.0  # a zero row that does not hold (b > tol)
    model = _RowsModel(h, lf, lg)
    x = np.ones((batch, 3))
    u_nom = rng.uniform(-2.0, 2.0, (batch, 2))
    with np.errstate(all="ignore"):
        _assert_same(model, x, np.zeros((batch, 2)), ZeroMargin(), u_nom, gain=1.0)


class _AnyRiskMargin:
    """Zero margin at any risk, NaN included (ZeroMargin refuses NaN)."""

    thresholds = ()

    def margin(self, h):
        return np.zeros(np.shape(h)), np.zeros(np.shape(h))


def test_risk_and_its_barrier_are_np_min_and_np_argmin(rng):
    """The first minimiser of equal values, and the first NaN where a row has one."""
    h = rng.integers(-2, 3, (4000, 5)).astype(float)
    h[rng.random(h.shape) < 0.05] = np.nan
    h[::9] = -0.0
    model = _RowsModel(h, np.zeros_like(h), np.zeros(h.shape + (2,)))
    con = cbf_constraints(model, np.ones((4000, 3)), np.zeros((4000, 2)), _AnyRiskMargin(), 1.0)
    np.testing.assert_array_equal(con.argmin, np.argmin(h, axis=-1))
    np.testing.assert_array_equal(con.risk, np.min(h, axis=-1))


def test_refuses_what_the_exact_qp_cannot_take(rng):
    x = np.array([[1.0, 0.1, 0.2]])
    with pytest.raises(ValueError, match=r"two inputs.*u_nom \(1, 3\)"):
        solve_cbf_qp(MODEL, x, np.zeros((1, 2)), CP, 3.0, np.zeros((1, 3)), MODEL.u_min,
                     MODEL.u_max)  # fmt: skip
    three = _RowsModel(np.ones((1, 4)), np.zeros((1, 4)), np.zeros((1, 4, 3)))
    with pytest.raises(ValueError, match="got 3 inputs"):
        solve_cbf_qp(three, x, np.zeros((1, 2)), ZeroMargin(), 1.0, np.zeros((1, 2)),
                     three.u_min, three.u_max)  # fmt: skip
