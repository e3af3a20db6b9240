"""The conformal CBF constraints: the control-affine model they need, the barriers' Lie
derivatives and the QP rows of the tightened barriers (eq:ccbf-qp), assembled alone
(:func:`cbf_constraints`) or with their exact solution in one compiled pass
(:func:`solve_cbf_qp`, the shield's common case).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np

from safety_filters.conformal import MarginSource
from safety_filters.jit import jit, row_jit
from safety_filters.qp.exact import DET_TOL, solve_row
from safety_filters.qp.prepare import (
    ACTIVE_TOL,
    TOL,
    QPResult,
    clip,
    finish_row,
    holds_at,
    is_active,
    offset_cap,
    row_norm,
    row_shift,
    squares_norm,
    unit_row,
)

__all__ = [
    "CBFConstraints",
    "ControlAffineModel",
    "barrier_terms",
    "cbf_constraints",
    "chain_term",
    "intervention_row",
    "lie_derivatives",
    "solve_cbf_qp",
    "tighten_row",
]

_BLOCK = 128  # instances per block of solve_cbf_qp's kernel (its scratch stays in L1)


@runtime_checkable
class ControlAffineModel(Protocol):
    """What the shield needs to know of a system: x_dot = f(x, u_lead) + g(x) u, barriers.

    A model may also have analytic fast paths, which the shield then uses:
    ``lie_derivatives(x, u_lead) -> (L_f h, L_g h)`` and
    ``barriers_and_lie_derivatives(x, u_lead) -> (h, L_f h, L_g h)`` (one pass).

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


def _barriers_and_lie_derivatives(model: ControlAffineModel, x: np.ndarray, u_lead: np.ndarray):
    """``(h, L_f h, L_g h)`` of the model's barriers: its own
    ``barriers_and_lie_derivatives(x, u_lead)`` when it has one (one pass), else its
    ``barriers`` and :func:`lie_derivatives`."""
    fused = getattr(model, "barriers_and_lie_derivatives", None)
    if callable(fused):
        return fused(x, u_lead)
    return (model.barriers(x), *lie_derivatives(model, x, u_lead))


def _per_barrier(value, n_b: int) -> np.ndarray:
    """A scalar or ``[n_b]`` value as a C-contiguous float ``[n_b]`` (no copy if it is one)."""
    arr = np.asarray(value, dtype=float)
    if arr.shape == (n_b,) and arr.flags.c_contiguous:
        return arr
    if arr.ndim == 0:
        return np.full(n_b, float(arr))
    return np.ascontiguousarray(np.broadcast_to(arr, (n_b,)))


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
    terms = _Terms(model, x_hat, u_lead, margin, cbf_gain)
    _tighten_rows(*terms.inputs, *terms.outputs)
    return terms.constraints()


def solve_cbf_qp(
    model: ControlAffineModel,
    x_hat: np.ndarray,
    u_lead: np.ndarray,
    margin: MarginSource,
    cbf_gain: float | np.ndarray,
    u_nom: np.ndarray,
    u_min: np.ndarray,
    u_max: np.ndarray,
) -> tuple[CBFConstraints, QPResult, np.ndarray, bool]:
    """The conformal CBF constraints and their exact QP solution in one compiled pass.

    The same numbers, bit for bit, as :func:`cbf_constraints` followed by
    :func:`~safety_filters.qp.solve_qp` on the exact backend with its default tolerances;
    each formula is the one those use (:func:`tighten_row`, the row functions of
    :mod:`safety_filters.qp`). Instances whose margin is infinite are solved too, on their
    infinite rows; the caller discards them.

    Args:
        model, x_hat, u_lead, margin, cbf_gain: As for :func:`cbf_constraints`.
        u_nom: ``[B, 2]`` nominal inputs (finite).
        u_min: ``[2]`` lower corner of the box shared by the batch (finite).
        u_max: ``[2]`` upper corner (finite, ``>= u_min``); the box's values are not checked.

    Returns:
        ``(constraints, result, intervention, finite)``: the constraint data, the
        :class:`~safety_filters.qp.QPResult`, ``|u - u_nom|`` ``[B]`` and whether every
        entry of the constraints' ``A`` and ``b`` is finite.

    Raises:
        ValueError: a model with other than two inputs, or arrays of other shapes.
    """
    terms = _Terms(model, x_hat, u_lead, margin, cbf_gain)
    lo = np.asarray(u_min, dtype=float)
    hi = np.asarray(u_max, dtype=float)
    bsz, n_b = terms.h.shape
    inputs = terms.outputs[2].shape[2]
    if inputs != 2 or lo.shape != (2,) or hi.shape != (2,) or np.shape(u_nom) != (bsz, 2):
        raise ValueError(
            f"the exact QP takes two inputs: L_g h [B, n_b, 2], u_nom [B, 2] and a box [2]; got "
            f"{inputs} inputs, u_nom {np.shape(u_nom)}, u_min {lo.shape}, u_max {hi.shape}"
        )
    scale = 1.0 + max(map(abs, lo.tolist() + hi.tolist()))
    u = np.empty((bsz, 2))
    feasible = np.empty(bsz, dtype=bool)
    best = np.empty(bsz, dtype=np.intp)
    active = np.empty((bsz, n_b), dtype=bool)
    intervention = np.empty(bsz)
    finite = _solve_cbf_rows(
        *terms.inputs, *terms.outputs, u_nom, lo[0], lo[1], hi[0], hi[1], scale, TOL,
        ACTIVE_TOL, DET_TOL, u, feasible, best, active, intervention,
    )  # fmt: skip
    info = {"backend": "exact", "iterations": None, "status": None, "candidate": best}
    return terms.constraints(), QPResult(u, feasible, active, info), intervention, bool(finite)


class _Terms:
    """The barriers, Lie derivatives, risk and margin of a batch, and the arrays of the
    tightened rows (filled by a kernel): what :func:`cbf_constraints` and
    :func:`solve_cbf_qp` share."""

    def __init__(self, model, x_hat, u_lead, margin, cbf_gain) -> None:
        h, lf_h, lg_h = _barriers_and_lie_derivatives(model, x_hat, u_lead)
        h = np.ascontiguousarray(h, dtype=float)
        bsz, n_b = h.shape
        argmin = np.empty(bsz, dtype=np.intp)
        risk = np.empty(bsz)
        _risk_rows(h, argmin, risk)
        q, dq = margin.margin(risk)
        q = np.asarray(q, dtype=float)
        dq = np.asarray(dq, dtype=float)
        lip, gamma = _per_barrier(model.lipschitz, n_b), _per_barrier(cbf_gain, n_b)
        lg_h = np.ascontiguousarray(lg_h, dtype=float)
        # A scalar margin is the one column of every barrier.
        q_cols, dq_cols = (q, dq) if q.ndim == 2 else (q[:, None], dq[:, None])
        self.inputs = (
            h, np.ascontiguousarray(lf_h, dtype=float), lg_h, argmin,
            np.ascontiguousarray(q_cols), np.ascontiguousarray(dq_cols), lip, gamma,
        )  # fmt: skip
        # h_tilde, lf, lg, b
        self.outputs = (np.empty_like(h), np.empty_like(h), np.empty(lg_h.shape), np.empty_like(h))
        self.h, self.q, self.dq, self.risk, self.argmin = h, q, dq, risk, argmin

    def constraints(self) -> CBFConstraints:
        h_tilde, lf, lg, b = self.outputs
        q = self.q
        if q.ndim == 2:
            q_barrier, q = q, q.max(axis=-1)
        else:
            q_barrier = np.broadcast_to(q[:, None], self.h.shape)
        return CBFConstraints(
            lg, b, self.h, h_tilde, lf, q, self.dq, self.risk, self.argmin, q_barrier
        )


@jit
def _risk_rows(h: np.ndarray, argmin: np.ndarray, risk: np.ndarray) -> None:
    """h(x_hat) = min_l h_l and the minimising l* of each row (the first of equal ones; a
    NaN wins, as in ``np.argmin``)."""
    for r in range(h.shape[0]):
        # Branch-free scan (the minimiser varies from row to row); NaN rows looked at after.
        best, low, nan = 0, h[r, 0], np.isnan(h[r, 0])
        for l in range(1, h.shape[1]):
            value = h[r, l]
            lower = value < low
            best = l if lower else best
            low = value if lower else low
            nan = nan | np.isnan(value)
        if nan:
            best = 0
            while not np.isnan(h[r, best]):
                best += 1
        argmin[r] = best
        risk[r] = h[r, best]


@jit
def chain_term(v: float, coef: float, v_star: float) -> float:
    """An entry of a Lie derivative of h~_l: ``v - L_l q~' v_star``, with ``coef = L_l q~'``
    and ``v_star`` the same entry of barrier l*'s."""
    return v - coef * v_star


@jit
def barrier_terms(h_l, lf_h_l, lf_star, lip_l, gamma_l, q_l, dq_l, finite):
    """Barrier l's tightened terms from its value, L_f h_l, l*'s L_f h, L_l, gamma_l and its
    margin q~ and q~': ``(coef, h~_l, L_f h~_l, b_l)`` with ``coef = L_l q~'`` (the factor of
    l*'s Lie derivatives, :func:`chain_term`); h~ = -inf and b = +inf where the row's
    margins are not ``finite``."""
    q_f = q_l if finite else 0.0
    coef = lip_l * (dq_l if finite else 0.0)
    tight = h_l - lip_l * q_f
    lf_l = chain_term(lf_h_l, coef, lf_star)
    if finite:
        return coef, tight, lf_l, -(lf_l + gamma_l * tight)
    return coef, -np.inf, lf_l, np.inf


@row_jit
def tighten_row(h, lf_h, lg_h, argmin, q, dq, lip, gamma, r, h_tilde, lf, lg, b) -> None:
    """Row ``r`` of the tightened barriers h~_l = h_l - L_l q~_l with the q~' term through
    l* (``argmin[r]``), written to ``h_tilde[r], lf[r], lg[r], b[r]`` (:func:`barrier_terms`,
    :func:`chain_term`). ``q, dq``: ``[B, 1]`` (one margin) or ``[B, n_b]``."""
    n_b, m = lg_h.shape[1], lg_h.shape[2]
    per_barrier = q.shape[1] > 1
    finite = True
    for l in range(q.shape[1]):
        finite = finite and np.isfinite(q[r, l])
    star = argmin[r]
    lf_star = lf_h[r, star]
    if m == 2:  # the QP's case, unrolled: l*'s L_g h is read once, into registers
        lg_star_0, lg_star_1 = lg_h[r, star, 0], lg_h[r, star, 1]
        for l in range(n_b):
            col = l if per_barrier else 0
            coef, h_tilde[r, l], lf[r, l], b[r, l] = barrier_terms(
                h[r, l], lf_h[r, l], lf_star, lip[l], gamma[l], q[r, col], dq[r, col], finite
            )
            lg[r, l, 0] = chain_term(lg_h[r, l, 0], coef, lg_star_0)
            lg[r, l, 1] = chain_term(lg_h[r, l, 1], coef, lg_star_1)
    else:
        for l in range(n_b):
            col = l if per_barrier else 0
            coef, h_tilde[r, l], lf[r, l], b[r, l] = barrier_terms(
                h[r, l], lf_h[r, l], lf_star, lip[l], gamma[l], q[r, col], dq[r, col], finite
            )
            for k in range(m):
                lg[r, l, k] = chain_term(lg_h[r, l, k], coef, lg_h[r, star, k])


@jit
def _tighten_rows(h, lf_h, lg_h, argmin, q, dq, lip, gamma, h_tilde, lf, lg, b) -> None:
    for r in range(h.shape[0]):
        tighten_row(h, lf_h, lg_h, argmin, q, dq, lip, gamma, r, h_tilde, lf, lg, b)


@jit
def _solve_cbf_rows(
    h, lf_h, lg_h, argmin, q, dq, lip, gamma, h_tilde, lf, lg, b, u_nom, lox, loy, hix, hiy,
    s, tol, active_tol, det_tol, u, feasible, best, active, intervention,
):  # fmt: skip
    """Tighten, normalise, solve and finish each instance (what _tighten_rows and the exact
    solver's kernel do one after the other), block by block: the normalisation, with its
    divisions and square roots, runs over a block's rows at once in vector code."""
    batch, n_b = h.shape
    cap = offset_cap(s)
    # Scratch of one block, barrier-major: entry i * _BLOCK + t is barrier i of instance t.
    size = n_b * _BLOCK
    ax, ay, bound = np.empty(size), np.empty(size), np.empty(size)
    nxs, nys, cs = np.empty(size), np.empty(size), np.empty(size)
    zeros, holds = np.empty(size, dtype=np.bool_), np.empty(size, dtype=np.bool_)
    exact = np.empty(size, dtype=np.bool_)
    x0, y0, first = np.empty(_BLOCK), np.empty(_BLOCK), np.empty(_BLOCK, dtype=np.bool_)
    nx, ny, c, shift = np.empty(n_b), np.empty(n_b), np.empty(n_b), np.empty(n_b)
    zero = np.empty(n_b, dtype=np.bool_)
    finite = True
    for k0 in range(0, batch, _BLOCK):
        n = min(_BLOCK, batch - k0)
        for t in range(n):
            tighten_row(h, lf_h, lg_h, argmin, q, dq, lip, gamma, k0 + t, h_tilde, lf, lg, b)
            for i in range(n_b):
                j = i * _BLOCK + t
                ax[j], ay[j], bound[j] = lg[k0 + t, i, 0], lg[k0 + t, i, 1], b[k0 + t, i]
        for i in range(n_b):
            base = i * _BLOCK
            for t in range(n):
                j = base + t
                norm, exact[j] = squares_norm(ax[j], ay[j])
                nxs[j], nys[j], cs[j], zeros[j], holds[j] = unit_row(
                    ax[j], ay[j], bound[j], norm, cap, tol
                )
        for i in range(n_b):
            for j in range(i * _BLOCK, i * _BLOCK + n):
                if exact[j] and abs(bound[j]) < np.inf:
                    continue
                finite = finite and np.isfinite(ax[j]) and np.isfinite(ay[j])
                finite = finite and np.isfinite(bound[j])
                if not exact[j]:  # squares that could overflow: the norm that avoids them
                    nxs[j], nys[j], cs[j], zeros[j], holds[j] = unit_row(
                        ax[j], ay[j], bound[j], row_norm(ax[j], ay[j]), cap, tol
                    )
        # Candidate 0 (the box-clipped u_nom) and every zero row's test, over the block.
        for t in range(n):
            r = k0 + t
            x0[t], y0[t] = clip(u_nom[r, 0], lox, hix), clip(u_nom[r, 1], loy, hiy)
            first[t] = True
        for i in range(n_b):
            base = i * _BLOCK
            for t in range(n):
                j = base + t
                at_0 = holds_at(x0[t], y0[t], nxs[j], nys[j], row_shift(cs[j], s, tol))
                first[t] = first[t] & at_0 & holds[j]
        for t in range(n):
            r = k0 + t
            ux, uy = u_nom[r, 0], u_nom[r, 1]
            if first[t]:  # solved by candidate 0 (what solve_row finds first)
                x, y = x0[t], y0[t]
                feasible[r], best[r] = True, 0
                for i in range(n_b):
                    j = i * _BLOCK + t
                    active[r, i] = is_active(x, y, nxs[j], nys[j], cs[j], zeros[j], bound[j], s,
                                             active_tol)  # fmt: skip
            else:
                zero_ok = True
                for i in range(n_b):
                    j = i * _BLOCK + t
                    nx[i], ny[i], c[i], zero[i] = nxs[j], nys[j], cs[j], zeros[j]
                    zero_ok = zero_ok and holds[j]
                x, y, cand = solve_row(
                    ux, uy, lox, loy, hix, hiy, nx, ny, c, s, tol, det_tol, shift
                )
                feasible[r] = cand >= 0 and zero_ok
                best[r] = cand if feasible[r] else -1
                x, y = finish_row(
                    x, y, feasible[r], ux, uy, lox, loy, hix, hiy, nx, ny, c, s, zero, b, r,
                    active_tol, active,
                )  # fmt: skip
            u[r, 0], u[r, 1] = x, y
            intervention[r] = intervention_row(u, u_nom, r)
    return finite


@row_jit
def intervention_row(u, u_nom, r) -> float:
    """``|u[r] - u_nom[r]|``, the intervention of instance ``r``."""
    total = 0.0
    for k in range(u.shape[1]):
        d = u[r, k] - u_nom[r, k]
        total += d * d
    return math.sqrt(total)
