"""The conformal CBF constraints: the control-affine model they need, the barriers' Lie
derivatives and the QP rows of the tightened barriers (eq:ccbf-qp; assembly, no solving).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np

from safety_filters.conformal import MarginSource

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
    h = model.barriers(x_hat)
    lf_h, lg_h = lie_derivatives(model, x_hat, u_lead)
    bsz, n_b = h.shape
    argmin = np.argmin(h, axis=-1)
    # Flat indices of (row, argmin): one 1-D gather instead of 2-D fancy indexing.
    flat = np.arange(0, bsz * n_b, n_b) + argmin
    risk = h.reshape(-1)[flat]
    q, dq = margin.margin(risk)
    q = np.asarray(q, dtype=float)
    dq = np.asarray(dq, dtype=float)
    lip = np.asarray(model.lipschitz, dtype=float)
    if q.ndim == 2:
        # One margin per barrier (e.g. PerBarrierMondrianCP): h~_l = h_l - L_l q~_l(h). A row
        # has a certificate only if every barrier's margin is finite.
        finite = np.all(np.isfinite(q), axis=-1)
        all_finite = bool(finite.all())
        q_f = q if all_finite else np.where(finite[:, None], q, 0.0)
        coef = lip[None, :] * (dq if all_finite else np.where(finite[:, None], dq, 0.0))
        h_tilde = h - lip[None, :] * q_f
        q_barrier, q = q, q.max(axis=-1)
    else:
        finite = np.isfinite(q)
        all_finite = bool(finite.all())
        q_f = q if all_finite else np.where(finite, q, 0.0)
        coef = lip[None, :] * (dq if all_finite else np.where(finite, dq, 0.0))[:, None]
        h_tilde = h - lip[None, :] * q_f[:, None]  # [B, n_b]
        q_barrier = None
    gamma = np.broadcast_to(np.asarray(cbf_gain, dtype=float), h.shape[-1:])
    lf_star = lf_h.reshape(-1)[flat]  # [B]
    lg_star = np.take(lg_h.reshape(bsz * n_b, lg_h.shape[-1]), flat, axis=0)  # [B, m]
    # Column by column (the same products and differences as the broadcast expressions
    # lf_h - coef * lf_star[:, None] and lg_h - coef[..., None] * lg_star[:, None, :]): long
    # 1-D kernels instead of broadcasts over an inner axis of 2 or 4.
    lf = np.empty_like(h)
    lg = np.empty(lg_h.shape)
    b = np.empty_like(h)
    for l in range(n_b):
        c_l = coef[:, l]
        np.subtract(lf_h[:, l], c_l * lf_star, out=lf[:, l])
        for k in range(lg.shape[-1]):
            np.subtract(lg_h[:, l, k], c_l * lg_star[:, k], out=lg[:, l, k])
        np.add(lf[:, l], gamma[l] * h_tilde[:, l], out=b[:, l])
    np.negative(b, out=b)
    if not all_finite:
        h_tilde = np.where(finite[:, None], h_tilde, -np.inf)
        b = np.where(finite[:, None], b, np.inf)
    if q_barrier is None:
        q_barrier = np.broadcast_to(q[:, None], h.shape)
    return CBFConstraints(lg, b, h, h_tilde, lf, q, dq, risk, argmin, q_barrier)
