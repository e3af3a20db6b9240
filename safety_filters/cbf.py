"""The conformal CBF constraints: the control-affine model they need, the barriers' Lie
derivatives and the QP rows of the tightened barriers (eq:ccbf-qp; assembly, no solving).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np

from safety_filters.conformal import MarginSource
from safety_filters.jit import jit

__all__ = ["CBFConstraints", "ControlAffineModel", "cbf_constraints", "lie_derivatives"]


@runtime_checkable
class ControlAffineModel(Protocol):
    """What the shield needs to know of a system: x_dot = f(x, u_lead) + g(x) u, barriers.

    Attributes:
        lipschitz: ``[n_b]`` Lipschitz constants L_l of the barriers (Euclidean norm of x).
        u_min: ``[m]`` lower corner of the control box U.
        u_max: ``[m]`` upper corner of U.
    """

    lipschitz: np.ndarray
    u_min: np.ndarray
    u_max: np.ndarray

    def f(self, x: np.ndarray, u_lead: np.ndarray) -> np.ndarray:
        """``[B, n]`` drift for ``x [B, n]``, ``u_lead [B, m_lead]``."""
        ...

    def g(self, x: np.ndarray) -> np.ndarray:
        """``[B, n, m]`` input matrix."""
        ...

    def barriers(self, x: np.ndarray) -> np.ndarray:
        """``[B, n_b]`` barrier values (>= 0 is safe)."""
        ...

    def barrier_jacobian(self, x: np.ndarray) -> np.ndarray:
        """``[B, n_b, n]`` barrier gradients."""
        ...


@dataclass
class CBFConstraints:
    """QP data of the conformal CBF condition, ``A u >= b``, batched.

    Attributes:
        A: ``[B, n_b, m]`` rows L_g h~_l.
        b: ``[B, n_b]`` right-hand sides -(L_f h~_l + gamma h~_l).
        h: ``[B, n_b]`` barrier values at x_hat.
        h_tilde: ``[B, n_b]`` tightened barriers h_l - L_l q~.
        lf_h_tilde: ``[B, n_b]`` L_f h~_l, including the q~' term.
        q_tilde: ``[B]`` the margin q~(h(x_hat)) (the largest of the barriers' margins when
            the source gives one per barrier).
        dq_dh: ``[B]`` its derivative in h (``[B, n_b]`` for a margin per barrier).
        risk: ``[B]`` h(x_hat) = min_l h_l(x_hat).
        argmin: ``[B]`` l*, the minimising barrier.
        q_barrier: ``[B, n_b]`` each barrier's margin (q~ on every barrier for a scalar
            margin).
    """

    A: np.ndarray
    b: np.ndarray
    h: np.ndarray
    h_tilde: np.ndarray
    lf_h_tilde: np.ndarray
    q_tilde: np.ndarray
    dq_dh: np.ndarray
    risk: np.ndarray
    argmin: np.ndarray
    q_barrier: np.ndarray


def lie_derivatives(
    model: ControlAffineModel, x: np.ndarray, u_lead: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """L_f h_l ``[B, n_b]`` and L_g h_l ``[B, n_b, m]`` of the model's barriers.

    Uses the model's own ``lie_derivatives(x, u_lead)`` when it has one (an analytic fast
    path), else the chain rule through ``barrier_jacobian``, ``f`` and ``g``.
    """
    fast = getattr(model, "lie_derivatives", None)
    if callable(fast):
        return fast(x, u_lead)
    jac = np.asarray(model.barrier_jacobian(x), dtype=float)
    fx = model.f(x, u_lead)
    gx = model.g(x)
    # Small fixed inner dimension: explicit sums beat einsum/matmul on large batches.
    lf = jac[..., 0] * fx[:, None, 0]
    lg = jac[..., 0, None] * gx[:, None, 0, :]
    for k in range(1, fx.shape[-1]):
        lf = lf + jac[..., k] * fx[:, None, k]
        lg = lg + jac[..., k, None] * gx[:, None, k, :]
    return lf, lg


def cbf_constraints(
    model: ControlAffineModel,
    x_hat: np.ndarray,
    u_lead: np.ndarray,
    margin: MarginSource,
    cbf_gain: float | np.ndarray,
) -> CBFConstraints:
    """Assemble the conformal CBF constraints (no solving; pure).

    With h~_l = h_l - L_l q~(h_{l*}), the chain rule gives
    ``grad h~_l = grad h_l - L_l q~'(h) grad h_{l*}``, so
    ``L_f h~_l = L_f h_l - L_l q~' L_f h_{l*}`` and likewise for L_g: the q~' term costs no
    more than the plain Lie derivatives.

    Args:
        model: The control-affine model and its barriers.
        x_hat: ``[B, n]`` state estimates (finite).
        u_lead: ``[B, m_lead]`` predecessor controls (finite).
        margin: Margin source q~(h) (``margin(h) -> (q~, dq~/dh)``, each ``[B]``, or
            ``[B, n_b]`` for one margin per barrier).
        cbf_gain: gamma, a scalar or ``[n_b]``.

    Returns:
        The constraint data; where q~ is infinite, ``h_tilde`` is -inf and ``b`` is +inf.
    """
    h = np.ascontiguousarray(model.barriers(x_hat), dtype=float)
    lf_h, lg_h = lie_derivatives(model, x_hat, u_lead)
    bsz, n_b = h.shape
    argmin = np.empty(bsz, dtype=np.intp)
    risk = np.empty(bsz)
    _risk_rows(h, argmin, risk)
    q, dq = margin.margin(risk)
    q = np.asarray(q, dtype=float)
    dq = np.asarray(dq, dtype=float)
    lip = np.ascontiguousarray(np.broadcast_to(np.asarray(model.lipschitz, dtype=float), (n_b,)))
    gamma = np.ascontiguousarray(np.broadcast_to(np.asarray(cbf_gain, dtype=float), (n_b,)))
    lg_h = np.ascontiguousarray(lg_h, dtype=float)
    h_tilde = np.empty_like(h)
    lf = np.empty_like(h)
    lg = np.empty(lg_h.shape)
    b = np.empty_like(h)
    # A scalar margin is the one column of every barrier.
    q_cols, dq_cols = (q, dq) if q.ndim == 2 else (q[:, None], dq[:, None])
    _tighten_rows(
        h, np.ascontiguousarray(lf_h, dtype=float), lg_h, argmin,
        np.ascontiguousarray(q_cols), np.ascontiguousarray(dq_cols), lip, gamma,
        h_tilde, lf, lg, b,
    )  # fmt: skip
    if q.ndim == 2:
        q_barrier, q = q, q.max(axis=-1)
    else:
        q_barrier = np.broadcast_to(q[:, None], h.shape)
    return CBFConstraints(lg, b, h, h_tilde, lf, q, dq, risk, argmin, q_barrier)


@jit
def _risk_rows(h: np.ndarray, argmin: np.ndarray, risk: np.ndarray) -> None:
    """h(x_hat) = min_l h_l and the minimising l* of each row (the first of equal ones; a
    NaN wins, as in ``np.argmin``)."""
    for r in range(h.shape[0]):
        best = 0
        for l in range(1, h.shape[1]):
            if np.isnan(h[r, best]):
                break
            if h[r, l] < h[r, best] or np.isnan(h[r, l]):
                best = l
        argmin[r] = best
        risk[r] = h[r, best]


@jit
def _tighten_rows(h, lf_h, lg_h, argmin, q, dq, lip, gamma, h_tilde, lf, lg, b) -> None:
    """The rows of the tightened barriers h~_l = h_l - L_l q~_l with the q~' term through
    l*; a row whose margins are not all finite gets h~ = -inf and b = +inf."""
    n_b, m = lg_h.shape[1], lg_h.shape[2]
    per_barrier = q.shape[1] > 1
    for r in range(h.shape[0]):
        finite = True
        for l in range(q.shape[1]):
            finite = finite and np.isfinite(q[r, l])
        star = argmin[r]
        for l in range(n_b):
            col = l if per_barrier else 0
            q_f = q[r, col] if finite else 0.0
            coef = lip[l] * (dq[r, col] if finite else 0.0)
            tight = h[r, l] - lip[l] * q_f
            lf[r, l] = lf_h[r, l] - coef * lf_h[r, star]
            for k in range(m):
                lg[r, l, k] = lg_h[r, l, k] - coef * lg_h[r, star, k]
            if finite:
                h_tilde[r, l] = tight
                b[r, l] = -(lf[r, l] + gamma[l] * tight)
            else:
                h_tilde[r, l] = -np.inf
                b[r, l] = np.inf
