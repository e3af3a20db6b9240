"""The exact batched solver: enumerate every candidate of every instance at once (numpy)."""

from __future__ import annotations

import functools
from typing import Any

import numpy as np

from safety_filters.qp.prepare import QPData

__all__ = ["solve_prepared"]

_CHUNK = 1024  # instances per enumeration chunk
_AXIS_EPS = 1e-12  # |direction component| below this: the line is parallel to that box axis


def solve_prepared(
    data: QPData, *, det_tol: float = 1e-12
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
    one with the smallest objective wins.

    The box-clipped nominal input is tried first for the whole batch; only the instances it
    does not solve (some half-plane binds) go through the full enumeration. Both stages give
    the same answer as enumerating everything: when candidate 0 is feasible it has the
    smallest objective of all candidates, since it minimises over the whole box.

    Args:
        data: Prepared batch.
        det_tol: Vertices of two lines with ``|â_i × â_j| = |sin angle| ≤ det_tol`` are
            skipped (parallel or nearly so). Skipping is safe: near such a vertex the best
            point on either line violates the other by at most ``det_tol`` times the box
            size, well inside the feasibility tolerance.

    Returns:
        ``(u [B, 2], feasible [B], info)``, before :func:`~safety_filters.qp.prepare.finish`.
    """
    # x and y components in separate contiguous [B, ·] arrays: every step below is then a
    # plain elementwise numpy kernel (strided [..., 0] views and [B, K, m] temporaries
    # reduced over a short last axis are several times slower). prepare_qp's normals are
    # contiguous per component already, so only u_nom is copied here.
    ux = np.ascontiguousarray(data.u_nom[:, 0:1])  # [B, 1]
    uy = np.ascontiguousarray(data.u_nom[:, 1:2])
    box = (data.u_min[:, 0:1], data.u_min[:, 1:2], data.u_max[:, 0:1], data.u_max[:, 1:2])
    nx = np.ascontiguousarray(data.normals[..., 0])  # [B, m]
    ny = np.ascontiguousarray(data.normals[..., 1])
    c = data.offsets
    tol = data.tol
    shift = tol * (data.scale_col + np.abs(c)) - c  # a·u + shift ≥ 0: row holds

    batch, m = c.shape
    x0 = np.minimum(np.maximum(ux, box[0]), box[2])
    y0 = np.minimum(np.maximum(uy, box[1]), box[3])
    best = np.zeros(batch, dtype=np.intp)
    lhs = x0 * nx
    lhs += y0 * ny
    lhs += shift
    holds = lhs >= 0.0
    # Column by column: a reduction over a short last axis is several times slower.
    feasible = np.ones(batch, dtype=bool) if m == 0 else holds[:, 0].copy()
    for i in range(1, m):
        feasible &= holds[:, i]
    u = np.hstack((x0, y0))
    hard = np.flatnonzero(~feasible)
    # Chunks keep the [chunk, K] temporaries in cache.
    args = (ux, uy, *box, nx, ny, c, shift, data.scale[:, None])
    for start in range(0, hard.size, _CHUNK):
        # All instances hard (common for small B): slices are views, no gather needed.
        chunk = slice(start, start + _CHUNK) if hard.size == batch else hard[start : start + _CHUNK]
        u[chunk], feasible[chunk], best[chunk] = _enumerate(
            *(arg[chunk] for arg in args), tol, det_tol
        )
    feasible &= data.zero_ok
    info = {
        "backend": "exact",
        "iterations": None,
        "status": None,
        "candidate": np.where(feasible, best, -1),
    }
    return u, feasible, info


def _enumerate(
    ux: np.ndarray,
    uy: np.ndarray,
    lox: np.ndarray,
    loy: np.ndarray,
    hix: np.ndarray,
    hiy: np.ndarray,
    nx: np.ndarray,
    ny: np.ndarray,
    c: np.ndarray,
    shift: np.ndarray,
    s: np.ndarray,
    tol: float,
    det_tol: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Build every candidate of every instance, keep the feasible ones, pick the best.

    Args:
        ux, uy: Nominal input components, shape ``[B, 1]``.
        lox, loy, hix, hiy: Box bounds, shape ``[B, 1]``.
        nx, ny: Unit row normal components, shape ``[B, m]``.
        c: Normalised offsets, shape ``[B, m]``.
        shift: ``tol_i − c_i``, shape ``[B, m]``: row ``i`` holds at ``u`` iff
            ``â_i · u + shift_i ≥ 0``.
        s: Instance scale, shape ``[B, 1]``.
        tol: Feasibility tolerance.
        det_tol: Parallel-line threshold on ``|sin angle|``.

    Returns:
        ``(u [B, 2], feasible [B], candidate index [B])``.
    """
    batch, m = c.shape
    X = np.empty((batch, 1 + m + m * (m - 1) // 2))  # candidates, [B, K]
    Y = np.empty_like(X)
    # Candidate 0: no half-plane active, the minimiser over the box alone.
    np.minimum(np.maximum(ux, lox), hix, out=X[:, :1])
    np.minimum(np.maximum(uy, loy), hiy, out=Y[:, :1])

    # Candidates 1..m: best point of line i inside the box. On the line u = p + t d with
    # p the projection of u_nom and d the unit direction, the objective is ½t² + const, so
    # the answer is t = 0 clipped to the interval of t that keeps u in the box.
    r = c - (nx * ux + ny * uy)
    px, py = ux + r * nx, uy + r * ny
    dx, dy = -ny, nx
    t_lo, t_hi = [], []
    for p, d, lo, hi in ((px, dx, lox, hix), (py, dy, loy, hiy)):
        # Axis-parallel lines give no bound on t here (the box check below decides).
        moving = np.abs(d) > _AXIS_EPS
        inv = np.where(moving, 1.0 / np.where(moving, d, 1.0), 0.0)
        t1, t2 = (lo - p) * inv, (hi - p) * inv
        t_lo.append(np.where(moving, np.minimum(t1, t2), -np.inf))
        t_hi.append(np.where(moving, np.maximum(t1, t2), np.inf))
    t = np.minimum(np.maximum(np.maximum(t_lo[0], t_lo[1]), 0.0), np.minimum(t_hi[0], t_hi[1]))
    np.add(px, t * dx, out=X[:, 1 : 1 + m])
    np.add(py, t * dy, out=Y[:, 1 : 1 + m])

    # Remaining candidates: vertex of lines i < j.
    ii, jj = _pairs(m)
    nxi, nyi, nxj, nyj = nx[:, ii], ny[:, ii], nx[:, jj], ny[:, jj]
    det = nxi * nyj - nyi * nxj
    vertex_ok = np.abs(det) > det_tol
    det_safe = np.where(vertex_ok, det, 1.0)
    ci, cj = c[:, ii], c[:, jj]
    np.divide(ci * nyj - cj * nyi, det_safe, out=X[:, 1 + m :])
    np.divide(nxi * cj - nxj * ci, det_safe, out=Y[:, 1 + m :])

    box_tol = 2.0 * tol * s
    valid = (X >= lox - box_tol) & (X <= hix + box_tol)
    valid &= Y >= loy - box_tol
    valid &= Y <= hiy + box_tol
    valid[:, 1 + m :] &= vertex_ok
    for i in range(m):
        valid &= X * nx[:, i : i + 1] + Y * ny[:, i : i + 1] + shift[:, i : i + 1] >= 0.0
    obj = (X - ux) ** 2 + (Y - uy) ** 2
    obj[~valid] = np.inf
    best = np.argmin(obj, axis=1)
    rows = np.arange(batch)
    u = np.stack((X[rows, best], Y[rows, best]), axis=1)
    return u, valid[rows, best], best


@functools.cache
def _pairs(m: int) -> tuple[np.ndarray, np.ndarray]:
    """Row index pairs ``i < j`` of the vertex candidates, ``np.triu_indices(m, 1)``."""
    return np.triu_indices(m, 1)
