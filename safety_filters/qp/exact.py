"""The exact batched solver: enumerate the candidates of each instance (a compiled kernel)."""

from __future__ import annotations

from typing import Any

import numpy as np

from safety_filters.jit import jit, row_jit
from safety_filters.qp.prepare import (
    QPData,
    QPResult,
    checked_batch,
    clip,
    finish_row,
    holds_at,
    normalise_row,
    row_shift,
)

__all__ = ["DET_TOL", "solve_exact", "solve_prepared", "solve_row"]

_AXIS_EPS = 1e-12  # |direction component| below this: the line is parallel to that box axis
#: The default ``det_tol`` of the exact solver (see :func:`solve_prepared`).
DET_TOL = 1e-12


def solve_prepared(
    data: QPData, *, det_tol: float = DET_TOL
) -> tuple[np.ndarray, np.ndarray, dict[str, Any]]:
    """Exact enumeration on prepared data.

    A strictly convex QP in the plane is solved at one of ``1 + m + m(m−1)/2`` candidates:
    the box-clipped nominal input (no half-plane active), the best point of each constraint
    line inside the box, and the vertex of each pair of lines. Why they suffice: drop the
    rows that are not tight at the optimum ``u*``; by convexity ``u*`` stays optimal. No
    tight row: ``u*`` minimises over the box, i.e. is the clipped nominal input; tight rows
    on one line: ``u*`` is that line's best point in the box; two non-parallel tight rows:
    ``u*`` is their vertex. So a non-empty polygon's minimiser is a candidate, and no
    feasible candidate means the QP is infeasible. The feasible candidates are kept and the
    one with the smallest objective wins (the first of equal ones).

    The box-clipped nominal input is tried first; only an instance it does not solve (some
    half-plane binds) goes through the full enumeration. Both give the same answer as
    enumerating everything: when candidate 0 is feasible it has the smallest objective of
    all candidates, since it minimises over the whole box.

    Args:
        data: Prepared batch.
        det_tol: Vertices of two lines with ``|â_i × â_j| = |sin angle| ≤ det_tol`` are
            skipped (parallel or nearly so). Skipping is safe: near such a vertex the best
            point on either line violates the other by at most ``det_tol`` times the box
            size, well inside the feasibility tolerance.

    Returns:
        ``(u [B, 2], feasible [B], info)``, before :func:`~safety_filters.qp.prepare.finish`.
    """
    batch = data.batch_size
    u = np.empty((batch, 2))
    feasible = np.empty(batch, dtype=bool)
    best = np.empty(batch, dtype=np.intp)
    lo, hi = data.box_rows
    _solve_rows(
        np.ascontiguousarray(data.u_nom), lo, hi, data.normal_components, data.offsets,
        data.scale, data.zero_ok, data.tol, float(det_tol), u, feasible, best,
    )  # fmt: skip
    info = {"backend": "exact", "iterations": None, "status": None, "candidate": best}
    return u, feasible, info


@jit
def _holds(x, y, nx, ny, shift) -> bool:
    """Every half-plane holds at (x, y): ``â_i · u + shift_i ≥ 0``."""
    for i in range(nx.shape[0]):
        if not holds_at(x, y, nx[i], ny[i], shift[i]):
            return False
    return True


@jit
def _line_point(ux, uy, nx, ny, c, lox, loy, hix, hiy):
    """The best point of the line ``â · u = c`` inside the box: on ``u = p + t d`` with p
    the projection of u_nom and d the unit direction the objective is ½t² + const, so
    t = 0 clipped to the interval of t that keeps u in the box."""
    r = c - (nx * ux + ny * uy)
    px, py = ux + r * nx, uy + r * ny
    dx, dy = -ny, nx
    t_lo, t_hi = -np.inf, np.inf
    # Axis-parallel lines give no bound on t here (the box check decides).
    if abs(dx) > _AXIS_EPS:
        inv = 1.0 / dx
        t1, t2 = (lox - px) * inv, (hix - px) * inv
        t_lo, t_hi = min(t1, t2), max(t1, t2)
    if abs(dy) > _AXIS_EPS:
        inv = 1.0 / dy
        t1, t2 = (loy - py) * inv, (hiy - py) * inv
        t_lo, t_hi = max(t_lo, min(t1, t2)), min(t_hi, max(t1, t2))
    t = min(max(t_lo, 0.0), t_hi)
    return px + t * dx, py + t * dy


@row_jit
def solve_row(ux, uy, lox, loy, hix, hiy, nx, ny, c, s, tol, det_tol, shift):
    """One instance's ``(x, y, candidate)`` from its normalised rows ``nx, ny, c [m]``;
    candidate −1 if no candidate is feasible (``shift [m]`` is scratch space)."""
    m = c.shape[0]
    for i in range(m):
        shift[i] = row_shift(c[i], s, tol)
    # Candidate 0: no half-plane active, the minimiser over the box alone.
    x0 = clip(ux, lox, hix)
    y0 = clip(uy, loy, hiy)
    if _holds(x0, y0, nx, ny, shift):
        return x0, y0, 0
    best_k, best_obj, best_x, best_y = -1, np.inf, x0, y0
    box_tol = 2.0 * tol * s
    cand = 1
    for i in range(m + m * (m - 1) // 2):
        if i < m:  # candidates 1..m: the best point of line i
            x, y = _line_point(ux, uy, nx[i], ny[i], c[i], lox, loy, hix, hiy)
        else:  # then the vertex of lines a < b, in np.triu_indices(m, 1) order
            a, b = _pair(m, i - m)
            det = nx[a] * ny[b] - ny[a] * nx[b]
            if not abs(det) > det_tol:
                cand += 1
                continue
            x = (c[a] * ny[b] - c[b] * ny[a]) / det
            y = (nx[a] * c[b] - nx[b] * c[a]) / det
        inside = x >= lox - box_tol and x <= hix + box_tol
        inside = inside and y >= loy - box_tol and y <= hiy + box_tol
        if inside and _holds(x, y, nx, ny, shift):
            obj = (x - ux) * (x - ux) + (y - uy) * (y - uy)
            if obj < best_obj:
                best_k, best_obj, best_x, best_y = cand, obj, x, y
        cand += 1
    return best_x, best_y, best_k


@jit
def _solve_rows(u_nom, lo, hi, normals, offsets, scale, zero_ok, tol, det_tol, u, feasible, best):
    batch, m = offsets.shape
    shared_box = lo.shape[0] == 1
    nx, ny, c, shift = np.empty(m), np.empty(m), np.empty(m), np.empty(m)
    for k in range(batch):
        j = 0 if shared_box else k
        for i in range(m):
            nx[i], ny[i], c[i] = normals[0, k, i], normals[1, k, i], offsets[k, i]
        u[k, 0], u[k, 1], cand = solve_row(
            u_nom[k, 0], u_nom[k, 1], lo[j, 0], lo[j, 1], hi[j, 0], hi[j, 1], nx, ny, c,
            scale[k], tol, det_tol, shift,
        )  # fmt: skip
        feasible[k] = cand >= 0 and zero_ok[k]
        best[k] = cand if feasible[k] else -1


@jit
def _exact_rows(u_nom, A, b, lo, hi, scale, tol, active_tol, det_tol, u, feasible, best, active):
    """Normalise, solve and finish each instance in one pass (what prepare_qp, solve_prepared
    and finish do one after the other, row by row)."""
    shared_box = lo.shape[0] == 1
    m = b.shape[1]
    nx, ny, c, shift = np.empty(m), np.empty(m), np.empty(m), np.empty(m)
    zero = np.empty(m, dtype=np.bool_)
    for k in range(b.shape[0]):
        j = 0 if shared_box else k
        lox, loy, hix, hiy = lo[j, 0], lo[j, 1], hi[j, 0], hi[j, 1]
        ux, uy, s = u_nom[k, 0], u_nom[k, 1], scale[k]
        zero_ok = normalise_row(A, b, k, s, tol, nx, ny, c, zero)
        x, y, cand = solve_row(ux, uy, lox, loy, hix, hiy, nx, ny, c, s, tol, det_tol, shift)
        feasible[k] = cand >= 0 and zero_ok
        best[k] = cand if feasible[k] else -1
        u[k, 0], u[k, 1] = finish_row(
            x, y, feasible[k], ux, uy, lox, loy, hix, hiy, nx, ny, c, s, zero, b, k,
            active_tol, active,
        )  # fmt: skip


def solve_exact(
    u_nom: np.ndarray,
    A: np.ndarray,
    b: np.ndarray,
    u_min: np.ndarray,
    u_max: np.ndarray,
    *,
    tol: float,
    active_tol: float,
    validate: bool,
    det_tol: float = DET_TOL,
) -> QPResult:
    """:func:`~safety_filters.qp.solve_qp` on the exact backend: the same checks, numbers
    and result as :func:`~safety_filters.qp.prepare_qp`, :func:`solve_prepared` and
    :func:`~safety_filters.qp.prepare.finish` in turn, in one pass over the batch."""
    u_nom, A, b, u_min, u_max, scale, _ = checked_batch(
        u_nom, A, b, u_min, u_max, tol=tol, validate=validate
    )
    batch = u_nom.shape[0]
    u = np.empty((batch, 2))
    feasible = np.empty(batch, dtype=bool)
    best = np.empty(batch, dtype=np.intp)
    active = np.empty(b.shape, dtype=bool)
    _exact_rows(
        u_nom, A, b, u_min.reshape(-1, 2), u_max.reshape(-1, 2), scale, float(tol),
        float(active_tol), float(det_tol), u, feasible, best, active,
    )  # fmt: skip
    info = {"backend": "exact", "iterations": None, "status": None, "candidate": best}
    return QPResult(u=u, feasible=feasible, active=active, info=info)


@jit
def _pair(m, index):
    """The ``index``-th pair ``(a, b)``, a < b, of ``m`` rows in np.triu_indices order."""
    a = 0
    while index >= m - 1 - a:
        index -= m - 1 - a
        a += 1
    return a, a + 1 + index
