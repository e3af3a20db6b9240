"""Batched two-input CBF-QP: an exact enumeration solver and OSQP / cvxpy reference backends.

For every instance ``b`` of a batch this module solves

    min_u  ½‖u − u_nom_b‖²   s.t.   A_b u ≥ b_b   (m half-planes),   u_min ≤ u ≤ u_max,

with ``u ∈ R²`` (SPEC section 6). The box may be shared by the batch (shape ``[2]``) or given
per instance (shape ``[B, 2]``); it must be finite, which keeps the feasible set bounded.

Backends (``solve_qp(..., backend=name)``):

* ``"exact"``: vectorised numpy, no Python loop over the batch. A strictly convex QP in the
  plane is solved at one of a finite number of candidates: the box-clipped nominal input
  (no half-plane active), the best point of each constraint line inside the box (one
  half-plane active, with or without a box side), or the vertex of two constraint lines.
  All candidates of all instances are built at once, the feasible ones are kept and the
  one with the smallest objective wins. This is the candidate set of "treat the box as four
  more half-planes and enumerate the unconstrained point, every projection and every
  pairwise vertex", with the box-only candidates folded into closed forms, so the work per
  instance is ``1 + m + m(m−1)/2`` candidates against ``m`` rows (11 × 4 for ``m = 4``)
  instead of 37 × 8. Why the set suffices: drop the rows that are not tight at the optimum
  ``u*``; by convexity ``u*`` stays optimal. No tight row: ``u*`` minimises over the box,
  i.e. is the clipped nominal input. Tight rows all on one line: ``u*`` is the best point of
  that line in the box. Two non-parallel tight rows: ``u*`` is their vertex. So if the
  polygon is non-empty its minimiser is a candidate, and no feasible candidate means the QP
  is infeasible. Instances whose clipped nominal input is already feasible (the common case
  in a shield) skip the enumeration. Measured here (``benchmarks/bench_qp.py``, m = 4):
  about 0.7 µs per instance batched over 10,000 instances (0.9 µs when every instance has
  an active row; a third of it validation and normalisation), against 30-65 µs per
  instance for the OSQP loop and 1.1-1.2 ms for cvxpy. A single-instance call costs about
  110 µs, nearly all of it numpy call overhead, no better than OSQP at batch 1.
* ``"osqp"``: OSQP used directly through :class:`OSQPBackend`, set up once per number of
  rows and updated per instance (warm-started), tolerances 1e-9 with polishing.
* ``"cvxpy"``: a DPP-parametrised cvxpy problem built once per number of rows
  (:class:`CvxpyBackend`), solved per instance with CLARABEL (or OSQP) at tight tolerances.

Conventions shared by all backends:

* **Preprocessing** (:func:`prepare_qp`): inputs are validated (shapes, NaN/inf, box order),
  every row is normalised by its norm (``a / ‖a‖``, ``b / ‖a‖``), so scaling a row and its
  bound by 1e6 or 1e-6 changes nothing. The normalised offset is clipped to ``±10 s``
  (``s = 1 + max |box bound|`` of the instance): a line that far lies entirely outside the
  box, so clipping it keeps its verdict (always satisfied or never) and avoids overflow.
  A row with ``‖a‖ = 0`` exactly is a *zero row*, ``0 · u ≥ b``: it is satisfied iff
  ``b ≤ tol`` (absolute, there is no norm to scale by) and is otherwise ignored by the
  solvers.
* **Feasibility tolerance** ``tol`` (default 1e-9, relative): a point satisfies normalised
  row ``i`` if ``â_i · u − b̂_i ≥ −tol · (s + |b̂_i|)`` and the box within ``2 · tol · s``.
* **Infeasible instances** get ``feasible = False`` and the fallback ``u = clip(u_nom, u_min,
  u_max)``: a deterministic, actuator-valid point, identical for every backend. It is *not*
  safe; the caller (the shield) decides what to apply and must report the failure.
* **Returned u** of a feasible instance is clipped into the box (a change of at most the
  tolerance), so it always respects the actuator limits exactly.
* **Active set** ``active[b, i]`` is True iff the instance is feasible and
  ``|â_i · u − b̂_i| ≤ active_tol · (s + |b̂_i|)`` (default ``active_tol = 1e-6``); a zero row
  is active iff ``|b_i| ≤ active_tol``. It is computed from the returned ``u`` in the same
  way for every backend.

Example:
    >>> import numpy as np
    >>> u, feasible, active, info = solve_qp(
    ...     np.array([[1.0, 0.0]]), np.array([[[-1.0, 0.0]]]), np.array([[-0.5]]),
    ...     np.array([-1.0, -1.0]), np.array([1.0, 1.0]))
    >>> u, feasible
    (array([[0.5, 0. ]]), array([ True]))
"""

from __future__ import annotations

import functools
import importlib.util
import warnings
from dataclasses import dataclass
from typing import Any, NamedTuple, Protocol

import numpy as np

__all__ = [
    "BACKENDS",
    "CvxpyBackend",
    "OSQPBackend",
    "QPData",
    "QPResult",
    "available_backends",
    "cbf_residual",
    "prepare_qp",
    "solve_qp",
    "solve_qp_exact",
]

BACKENDS: tuple[str, ...] = ("exact", "osqp", "cvxpy")
"""Names accepted by :func:`solve_qp`, in order of preference."""

_OFFSET_CLIP = 10.0  # normalised offsets are clipped to ±_OFFSET_CLIP · s (see module doc)
_CHUNK = 1024  # instances per enumeration chunk
_AXIS_EPS = 1e-12  # |direction component| below this: the line is parallel to that box axis


class QPResult(NamedTuple):
    """Solution of a batch of QPs.

    A NamedTuple, so ``u, feasible = result[:2]`` and ``u, feasible, active, info = result``
    both work, as do the attribute names.

    Attributes:
        u: Solutions, shape ``[B, 2]``. For an infeasible instance, the fallback
            ``clip(u_nom, u_min, u_max)``.
        feasible: Shape ``[B]``, bool. False iff the instance has no feasible point (within
            the tolerance) or, for the iterative backends, the solver did not report success.
        active: Shape ``[B, m]``, bool. Half-plane constraints active at ``u`` (see the module
            docstring for the tolerance); all False for infeasible instances.
        info: Backend diagnostics: always ``"backend"`` (name), ``"iterations"`` (``[B]`` int
            array or None) and ``"status"`` (``[B]`` str array or None). The exact backend
            adds ``"candidate"`` (``[B]`` int: 0 the clipped nominal input, ``i`` in
            ``1..m`` the best point on line ``i − 1``, larger the pairwise vertices in
            ``np.triu_indices(m, 1)`` order; −1 if infeasible), OSQP ``"retries"`` (int)
            and cvxpy ``"solver"`` (name).
    """

    u: np.ndarray
    feasible: np.ndarray
    active: np.ndarray
    info: dict[str, Any]


@dataclass(frozen=True)
class QPData:
    """Validated, row-normalised QP batch shared by all backends (built by :func:`prepare_qp`).

    Attributes:
        u_nom: Nominal inputs, shape ``[B, 2]``.
        normals: Unit row normals ``â_i = a_i / ‖a_i‖``, shape ``[B, m, 2]``; zero rows are
            ``(0, 0)``.
        offsets: Normalised offsets ``b̂_i = b_i / ‖a_i‖`` clipped to ``±10 s``, shape
            ``[B, m]``; zero rows hold −1, so that ``0 · u ≥ −1`` never binds.
        u_min: Lower box bounds, shape ``[B, 2]``.
        u_max: Upper box bounds, shape ``[B, 2]``.
        scale: ``s = 1 + max |box bound|`` per instance, shape ``[B]``.
        b_raw: The caller's ``b``, shape ``[B, m]`` (used for zero rows).
        zero_rows: Shape ``[B, m]``, bool, rows with ``‖a_i‖ = 0``.
        zero_ok: Shape ``[B]``, bool, every zero row of the instance has ``b_i ≤ tol``.
        tol: Feasibility tolerance used.
    """

    u_nom: np.ndarray
    normals: np.ndarray
    offsets: np.ndarray
    u_min: np.ndarray
    u_max: np.ndarray
    scale: np.ndarray
    b_raw: np.ndarray
    zero_rows: np.ndarray
    zero_ok: np.ndarray
    tol: float

    @property
    def batch_size(self) -> int:
        """Number of instances ``B``."""
        return self.u_nom.shape[0]

    @property
    def num_rows(self) -> int:
        """Number of half-plane rows ``m``."""
        return self.offsets.shape[1]


class _Backend(Protocol):
    name: str

    def solve_prepared(self, data: QPData) -> tuple[np.ndarray, np.ndarray, dict[str, Any]]: ...


def available_backends() -> tuple[str, ...]:
    """Names of the backends whose dependencies are installed.

    Returns:
        A subset of :data:`BACKENDS`; ``"exact"`` (numpy only) is always present.
    """
    names = ["exact"]
    for name, module in (("osqp", "osqp"), ("cvxpy", "cvxpy")):
        if importlib.util.find_spec(module) is not None:
            names.append(name)
    return tuple(names)


def cbf_residual(u: np.ndarray, A: np.ndarray, b: np.ndarray, *, reduce: bool = True) -> np.ndarray:
    """Constraint residual ``A u − b`` of a batch (non-negative means satisfied).

    Args:
        u: Inputs, shape ``[B, 2]``.
        A: Constraint rows, shape ``[B, m, 2]``.
        b: Constraint bounds, shape ``[B, m]``.
        reduce: If True return the minimum over the ``m`` constraints (``+inf`` when
            ``m = 0``); otherwise every residual.

    Returns:
        Shape ``[B]`` if ``reduce`` else ``[B, m]``, in the units of ``b`` (unnormalised).
    """
    u = np.asarray(u, dtype=float)
    A = np.asarray(A, dtype=float)
    b = np.asarray(b, dtype=float)
    residual = A[..., 0] * u[:, None, 0] + A[..., 1] * u[:, None, 1] - b
    if not reduce:
        return residual
    if residual.shape[1] == 0:
        return np.full(residual.shape[0], np.inf)
    return residual.min(axis=1)


def _first_bad(arr: np.ndarray) -> int | None:
    """Index along axis 0 of the first instance holding a NaN or inf, or None."""
    bad = ~np.isfinite(arr.reshape(arr.shape[0], -1)).all(axis=1)
    return int(np.argmax(bad)) if bad.any() else None


def _as_box(value: Any, name: str, batch: int) -> np.ndarray:
    arr = np.asarray(value, dtype=float)
    if arr.shape == (2,):
        arr = np.broadcast_to(arr, (batch, 2))
    elif arr.shape != (batch, 2):
        raise ValueError(
            f"{name} must have shape [2] (shared box) or [B, 2] = [{batch}, 2] (per-instance "
            f"box), got {arr.shape}"
        )
    bad = None if np.isfinite(arr).all() else _first_bad(arr)
    if bad is not None:
        raise ValueError(
            f"{name} must be finite (the box keeps the feasible set bounded); got "
            f"{arr[bad].tolist()} at instance {bad}"
        )
    return arr


def prepare_qp(
    u_nom: np.ndarray,
    A: np.ndarray,
    b: np.ndarray,
    u_min: np.ndarray,
    u_max: np.ndarray,
    *,
    tol: float = 1e-9,
) -> QPData:
    """Validate a QP batch and normalise its rows (QP data assembly, apart from solving).

    Args:
        u_nom: Nominal inputs, shape ``[B, 2]`` (one instance is ``u_nom[None]``).
        A: Half-plane rows, shape ``[B, m, 2]``.
        b: Half-plane bounds, shape ``[B, m]``; the constraints are ``A_b u ≥ b_b``.
        u_min: Lower input bounds, shape ``[2]`` or ``[B, 2]``, finite.
        u_max: Upper input bounds, shape ``[2]`` or ``[B, 2]``, finite, ``≥ u_min``.
        tol: Relative feasibility tolerance (see the module docstring), ``≥ 0``.

    Returns:
        The normalised batch.

    Raises:
        ValueError: On a wrong shape, a NaN/inf (naming the argument and the instance),
            ``u_min > u_max`` or a negative ``tol``.
    """
    if not np.isfinite(tol) or tol < 0:
        raise ValueError(f"tol must be a finite number >= 0, got {tol!r}")
    u_nom = np.asarray(u_nom, dtype=float)
    A = np.asarray(A, dtype=float)
    b = np.asarray(b, dtype=float)
    if u_nom.ndim != 2 or u_nom.shape[1] != 2:
        hint = " (for one instance pass u_nom[None])" if u_nom.shape == (2,) else ""
        raise ValueError(f"u_nom must have shape [B, 2], got {u_nom.shape}{hint}")
    batch = u_nom.shape[0]
    if A.ndim != 3 or A.shape[0] != batch or A.shape[2] != 2:
        raise ValueError(f"A must have shape [B, m, 2] with B = {batch}, got {A.shape}")
    m = A.shape[1]
    if b.shape != (batch, m):
        raise ValueError(f"b must have shape [B, m] = [{batch}, {m}] to match A, got {b.shape}")
    for name, arr in (("u_nom", u_nom), ("A", A), ("b", b)):
        bad = None if np.isfinite(arr).all() else _first_bad(arr)
        if bad is not None:
            raise ValueError(
                f"{name} contains NaN or inf at instance {bad}: {np.asarray(arr[bad]).tolist()}"
            )
    lo = _as_box(u_min, "u_min", batch)
    hi = _as_box(u_max, "u_max", batch)
    order = (lo > hi).any(axis=1)
    if order.any():
        i = int(np.argmax(order))
        raise ValueError(
            f"u_min must be <= u_max elementwise, got u_min = {lo[i].tolist()} and "
            f"u_max = {hi[i].tolist()} at instance {i}"
        )

    scale = 1.0 + np.maximum(np.abs(lo), np.abs(hi)).max(axis=1, initial=0.0)  # [B]
    return _normalise(u_nom, A, b, lo, hi, scale, scale[:, None], float(tol))


def _normalise(
    u_nom: np.ndarray,
    A: np.ndarray,
    b: np.ndarray,
    lo: np.ndarray,
    hi: np.ndarray,
    scale: np.ndarray,
    scale_col: np.ndarray | float,
    tol: float,
) -> QPData:
    """Row normalisation of :func:`prepare_qp` on already validated inputs.

    ``scale_col`` is ``scale[:, None]`` or, for a box shared by the batch, the scalar scale
    (the same numbers, broadcast).
    """
    norm = np.hypot(A[..., 0], A[..., 1])  # [B, m], hypot: no overflow for huge rows
    zero_rows = norm == 0.0
    any_zero = bool(zero_rows.any())
    safe_norm = np.where(zero_rows, 1.0, norm) if any_zero else norm
    normals = A / safe_norm[..., None]
    with np.errstate(over="ignore"):
        offsets = b / safe_norm
    cap = _OFFSET_CLIP * scale_col
    offsets = np.minimum(np.maximum(offsets, -cap, out=offsets), cap, out=offsets)
    if any_zero:
        offsets = np.where(zero_rows, -1.0, offsets)
        zero_ok = ~(zero_rows & (b > tol)).any(axis=1)
    else:
        zero_ok = np.ones(u_nom.shape[0], dtype=bool)
    return QPData(
        u_nom=u_nom,
        normals=normals,
        offsets=offsets,
        u_min=lo,
        u_max=hi,
        scale=scale,
        b_raw=b,
        zero_rows=zero_rows,
        zero_ok=zero_ok,
        tol=tol,
    )


def _solve_exact_trusted(
    u_nom: np.ndarray,
    A: np.ndarray,
    b: np.ndarray,
    u_min: np.ndarray,
    u_max: np.ndarray,
    scale: float,
    *,
    tol: float = 1e-9,
    active_tol: float = 1e-6,
) -> QPResult:
    """``solve_qp(u_nom, A, b, u_min, u_max, "exact")`` without the input validation.

    For internal callers (the shield) that have already guaranteed what :func:`prepare_qp`
    checks: float arrays ``u_nom [B, 2]``, ``A [B, m, 2]``, ``b [B, m]``, all finite, and a
    shared finite box ``u_min <= u_max`` of shape ``[2]`` whose scale
    ``1 + max(|u_min|, |u_max|)`` is ``scale``. The numbers are those of :func:`solve_qp`:
    the same operations, on the x and y components kept apart (so the normalised rows are
    built once, contiguous) and with the shared box and scale broadcast as scalars.
    """
    batch, m = b.shape
    ax, ay = A[..., 0], A[..., 1]
    norm = np.hypot(ax, ay)  # [B, m]
    zero_rows = norm == 0.0
    any_zero = bool(zero_rows.any())
    safe_norm = np.where(zero_rows, 1.0, norm) if any_zero else norm
    nx = ax / safe_norm
    ny = ay / safe_norm
    with np.errstate(over="ignore"):
        c = b / safe_norm
    cap = _OFFSET_CLIP * scale
    np.minimum(np.maximum(c, -cap, out=c), cap, out=c)
    if any_zero:
        c = np.where(zero_rows, -1.0, c)
        zero_ok = ~(zero_rows & (b > tol)).any(axis=1)
    else:
        zero_ok = np.ones(batch, dtype=bool)
    lo = np.broadcast_to(u_min, (batch, 2))
    hi = np.broadcast_to(u_max, (batch, 2))
    ux = np.ascontiguousarray(u_nom[:, 0:1])
    uy = np.ascontiguousarray(u_nom[:, 1:2])
    box = (lo[:, 0:1], lo[:, 1:2], hi[:, 0:1], hi[:, 1:2])
    u, feasible, info = _exact_components(
        ux, uy, box, nx, ny, c, scale, np.broadcast_to(scale, (batch, 1)), tol, zero_ok, 1e-12
    )
    # _finish on the components.
    u = np.minimum(np.maximum(u, u_min), u_max)
    all_feasible = bool(np.all(feasible))
    if not all_feasible:
        fallback = np.minimum(np.maximum(u_nom, u_min), u_max)
        u = np.where(feasible[:, None], u, fallback)
    gap = nx * u[:, 0:1]
    gap += ny * u[:, 1:2]
    gap -= c
    np.abs(gap, out=gap)
    active = gap <= active_tol * (scale + np.abs(c))
    if any_zero:
        active = np.where(zero_rows, np.abs(b) <= active_tol, active)
    if not all_feasible:
        active &= feasible[:, None]
    return QPResult(u=u, feasible=feasible, active=active, info=info)


def _exact_prepared(
    data: QPData, *, det_tol: float = 1e-12
) -> tuple[np.ndarray, np.ndarray, dict[str, Any]]:
    """Exact enumeration on prepared data (see the module docstring for the candidate set).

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
        ``(u [B, 2], feasible [B], info)``.
    """
    # x and y components in separate contiguous [B, ·] arrays: every step below is then a
    # plain elementwise numpy kernel (strided [..., 0] views and [B, K, m] temporaries
    # reduced over a short last axis were measured 2-4x slower).
    ux = np.ascontiguousarray(data.u_nom[:, 0:1])  # [B, 1]
    uy = np.ascontiguousarray(data.u_nom[:, 1:2])
    box = (data.u_min[:, 0:1], data.u_min[:, 1:2], data.u_max[:, 0:1], data.u_max[:, 1:2])
    nx = np.ascontiguousarray(data.normals[..., 0])  # [B, m]
    ny = np.ascontiguousarray(data.normals[..., 1])
    scale = data.scale[:, None]
    return _exact_components(
        ux, uy, box, nx, ny, data.offsets, scale, scale, data.tol, data.zero_ok, det_tol
    )


def _exact_components(
    ux: np.ndarray,
    uy: np.ndarray,
    box: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray],
    nx: np.ndarray,
    ny: np.ndarray,
    c: np.ndarray,
    scale_col: np.ndarray | float,
    scale_b1: np.ndarray,
    tol: float,
    zero_ok: np.ndarray,
    det_tol: float,
) -> tuple[np.ndarray, np.ndarray, dict[str, Any]]:
    """:func:`_exact_prepared` on the contiguous components (``scale_col`` may be a scalar
    for a shared box; ``scale_b1`` is the ``[B, 1]`` scale the enumeration indexes)."""
    shift = tol * (scale_col + np.abs(c)) - c  # a·u + shift ≥ 0: row holds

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
    # Chunks keep the [chunk, K] temporaries in cache (measured ~30 % faster at B = 10k).
    args = (ux, uy, *box, nx, ny, c, shift, scale_b1)
    for start in range(0, hard.size, _CHUNK):
        # All instances hard (common for small B): slices are views, no gather needed.
        chunk = slice(start, start + _CHUNK) if hard.size == batch else hard[start : start + _CHUNK]
        u[chunk], feasible[chunk], best[chunk] = _enumerate(
            *(arg[chunk] for arg in args), tol, det_tol
        )
    feasible &= zero_ok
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


def _finish(
    data: QPData,
    u: np.ndarray,
    feasible: np.ndarray,
    info: dict[str, Any],
    active_tol: float,
) -> QPResult:
    """Apply the shared conventions: box clip, infeasible fallback, active set."""
    # np.minimum(np.maximum(.)) is np.clip's arithmetic without its Python-level overhead.
    u = np.minimum(np.maximum(u, data.u_min), data.u_max)
    all_feasible = bool(np.all(feasible))
    if not all_feasible:
        fallback = np.minimum(np.maximum(data.u_nom, data.u_min), data.u_max)
        u = np.where(feasible[:, None], u, fallback)
    c = data.offsets
    gap = np.abs(data.normals[..., 0] * u[:, None, 0] + data.normals[..., 1] * u[:, None, 1] - c)
    active = gap <= active_tol * (data.scale[:, None] + np.abs(c))
    if data.zero_rows.any():
        active = np.where(data.zero_rows, np.abs(data.b_raw) <= active_tol, active)
    if not all_feasible:
        active &= feasible[:, None]
    return QPResult(u=u, feasible=np.asarray(feasible, dtype=bool), active=active, info=info)


def solve_qp(
    u_nom: np.ndarray,
    A: np.ndarray,
    b: np.ndarray,
    u_min: np.ndarray,
    u_max: np.ndarray,
    backend: str | _Backend = "exact",
    *,
    tol: float = 1e-9,
    active_tol: float = 1e-6,
    **opts: Any,
) -> QPResult:
    """Solve ``min ½‖u − u_nom‖² s.t. A u ≥ b, u_min ≤ u ≤ u_max`` for every instance.

    Args:
        u_nom: Nominal inputs, shape ``[B, 2]``.
        A: Half-plane rows, shape ``[B, m, 2]``.
        b: Half-plane bounds, shape ``[B, m]``.
        u_min: Lower input bounds, shape ``[2]`` or ``[B, 2]``.
        u_max: Upper input bounds, shape ``[2]`` or ``[B, 2]``.
        backend: ``"exact"``, ``"osqp"`` or ``"cvxpy"`` (see :func:`available_backends`), or
            a backend instance such as :class:`OSQPBackend` (reused as is).
        tol: Relative feasibility tolerance.
        active_tol: Relative tolerance of the active set.
        **opts: Backend options: ``det_tol`` for ``"exact"``; the constructor arguments of
            :class:`OSQPBackend` or :class:`CvxpyBackend` otherwise (one backend object is
            cached per name and options, so its solver set-up is reused across calls).

    Returns:
        The :class:`QPResult` ``(u [B, 2], feasible [B], active [B, m], info)``.

    Raises:
        ValueError: On invalid inputs (see :func:`prepare_qp`) or an unknown backend name.
        ImportError: If the backend's solver package is not installed.
    """
    if not np.isfinite(active_tol) or active_tol < 0:
        raise ValueError(f"active_tol must be a finite number >= 0, got {active_tol!r}")
    if isinstance(backend, str) and backend not in BACKENDS:
        valid = ", ".join(repr(name) for name in BACKENDS)
        raise ValueError(f"unknown backend {backend!r}; expected one of {valid}")
    data = prepare_qp(u_nom, A, b, u_min, u_max, tol=tol)
    if backend == "exact":
        u, feasible, info = _exact_prepared(data, **opts)
    else:
        if isinstance(backend, str):
            solver = _cached_backend(backend, opts)
        elif opts:
            raise ValueError(
                f"options {sorted(opts)} cannot be applied to a backend instance; set them "
                "in its constructor"
            )
        else:
            solver = backend
        u, feasible, info = solver.solve_prepared(data)
    return _finish(data, u, feasible, info, active_tol)


def solve_qp_exact(
    u_nom: np.ndarray,
    A: np.ndarray,
    b: np.ndarray,
    u_min: np.ndarray,
    u_max: np.ndarray,
    *,
    tol: float = 1e-9,
    active_tol: float = 1e-6,
    det_tol: float = 1e-12,
) -> QPResult:
    """:func:`solve_qp` with the exact vectorised backend (arguments as there).

    Args:
        u_nom: Nominal inputs, shape ``[B, 2]``.
        A: Half-plane rows, shape ``[B, m, 2]``.
        b: Half-plane bounds, shape ``[B, m]``.
        u_min: Lower input bounds, shape ``[2]`` or ``[B, 2]``.
        u_max: Upper input bounds, shape ``[2]`` or ``[B, 2]``.
        tol: Relative feasibility tolerance.
        active_tol: Relative tolerance of the active set.
        det_tol: Pairs of lines with ``|sin angle| ≤ det_tol`` give no vertex candidate.

    Returns:
        The :class:`QPResult`.
    """
    return solve_qp(
        u_nom, A, b, u_min, u_max, "exact", tol=tol, active_tol=active_tol, det_tol=det_tol
    )


_BACKEND_CACHE: dict[tuple[Any, ...], _Backend] = {}


def _cached_backend(name: str, opts: dict[str, Any]) -> _Backend:
    factory = OSQPBackend if name == "osqp" else CvxpyBackend
    try:
        key: tuple[Any, ...] | None = (name, tuple(sorted(opts.items())))
        hash(key)
    except TypeError:  # unhashable option values: no caching
        key = None
    if key is not None and key in _BACKEND_CACHE:
        return _BACKEND_CACHE[key]
    solver = factory(**opts)
    if key is not None:
        _BACKEND_CACHE[key] = solver
    return solver


def _require(module: str) -> Any:
    try:
        return importlib.import_module(module)
    except ImportError as err:  # pragma: no cover - both are core dependencies
        raise ImportError(
            f"the {module!r} QP backend needs the {module} package: pip install {module}"
        ) from err


class OSQPBackend:
    """OSQP used directly, one solver per number of rows ``m``, updated per instance.

    The problem ``P = I``, ``q = −u_nom``, constraint matrix ``[Â; I]`` with bounds
    ``[b̂; u_min] ≤ · ≤ [∞; u_max]`` is set up once per ``m`` (fixed sparsity pattern, zero
    entries stored explicitly) and each instance only updates ``q``, the matrix values and
    the bounds; OSQP warm-starts from the previous instance's solution. Instances are
    solved in a Python loop. Statuses ``solved`` and ``solved inaccurate`` count as feasible,
    everything else (primal infeasible, iteration limit, ...) as infeasible.

    Two set-ups per ``m`` are kept, with and without polishing: instances whose nominal input
    already satisfies every constraint by a margin of 1e-6 (relative) have no active set, and
    OSQP 1.x prints "Polishing not needed" to stdout for each of them whatever ``verbose``
    says, so those go to the unpolished solver.

    At tolerances of 1e-9 ADMM sometimes stalls: when warm-started from an unrelated instance
    with a step size (rho) adapted to it (about once in 5,000 random instances with OSQP's
    default ``adaptive_rho_interval`` of 50, less often with 25, our default), and on
    degenerate instances (a zero-width box, a nearly redundant row) where the dual residual
    stagnates. An instance that reaches ``max_iter`` is solved again from a cold start with
    the initial rho, and if that stalls too, cold with ``eps_abs = eps_rel = retry_eps`` and
    polishing (polishing recovers the exact solution once the active set is identified,
    which the loose tolerance reaches quickly). ``info["retries"]`` counts the extra solves.

    Args:
        eps_abs: Absolute tolerance.
        eps_rel: Relative tolerance.
        max_iter: Iteration limit per attempt.
        polish: Run OSQP's solution polishing (on instances with an active constraint).
        warm_start: Warm-start each instance from the previous one.
        adaptive_rho_interval: Iterations between step-size (rho) updates.
        retry_eps: Tolerance of the last, polished retry.
        **settings: Further OSQP settings (names as in osqp 1.x, e.g. ``eps_prim_inf``).

    Example:
        >>> backend = OSQPBackend()
        >>> result = solve_qp(u_nom, A, b, u_min, u_max, backend=backend)  # doctest: +SKIP
    """

    name = "osqp"

    def __init__(
        self,
        *,
        eps_abs: float = 1e-9,
        eps_rel: float = 1e-9,
        max_iter: int = 20_000,
        polish: bool = True,
        warm_start: bool = True,
        adaptive_rho_interval: int = 25,
        retry_eps: float = 1e-6,
        **settings: Any,
    ) -> None:
        self._osqp = _require("osqp")
        self._polish = polish
        self._settings = {
            "eps_abs": eps_abs,
            "eps_rel": eps_rel,
            "max_iter": max_iter,
            "warm_starting": warm_start,
            "adaptive_rho_interval": adaptive_rho_interval,
            "verbose": False,
            **settings,
        }
        rho = float(self._settings.get("rho", 0.1))
        self._retries = (
            {"rho": rho},
            {"rho": rho, "eps_abs": retry_eps, "eps_rel": retry_eps},
        )
        self._tight = {"eps_abs": eps_abs, "eps_rel": eps_rel}
        self._solvers: dict[tuple[int, bool], Any] = {}
        solved = self._osqp.SolverStatus
        self._ok_status = {int(solved.OSQP_SOLVED), int(solved.OSQP_SOLVED_INACCURATE)}
        self._stalled = int(solved.OSQP_MAX_ITER_REACHED)

    def _solver(self, m: int, polish: bool) -> Any:
        if (m, polish) not in self._solvers:
            from scipy import sparse

            pattern = np.vstack((np.ones((m, 2)), np.eye(2)))
            solver = self._osqp.OSQP()
            solver.setup(
                P=sparse.triu(sparse.eye(2), format="csc"),
                q=np.zeros(2),
                A=sparse.csc_matrix(pattern),
                l=np.full(m + 2, -np.inf),
                u=np.full(m + 2, np.inf),
                polishing=polish,
                **self._settings,
            )
            self._solvers[m, polish] = solver
        return self._solvers[m, polish]

    def solve(self, *args: Any, **kwargs: Any) -> QPResult:
        """:func:`solve_qp` with this backend (same arguments, without ``backend``)."""
        return solve_qp(*args, backend=self, **kwargs)

    def solve_prepared(self, data: QPData) -> tuple[np.ndarray, np.ndarray, dict[str, Any]]:
        """Solve a prepared batch instance by instance.

        Args:
            data: Prepared batch (:func:`prepare_qp`).

        Returns:
            ``(u [B, 2], feasible [B], info)`` with per-instance ``iterations`` (summed over
            attempts) and ``status`` (of the last attempt), and the total ``retries``.
        """
        batch, m = data.batch_size, data.num_rows
        plain = self._solver(m, False)
        polished = self._solver(m, True) if self._polish else plain
        margin = 1e-6 * (data.scale[:, None] + np.abs(data.offsets))
        u_nom_lhs = np.einsum("bmk,bk->bm", data.normals, data.u_nom)
        interior = (u_nom_lhs - data.offsets > margin).all(axis=1)
        box_margin = 2e-6 * data.scale[:, None]
        interior &= (data.u_nom - data.u_min > box_margin).all(axis=1)
        interior &= (data.u_max - data.u_nom > box_margin).all(axis=1)
        # CSC values, column by column: column 0 holds rows 0..m-1 then box row m.
        ones = np.ones((batch, 1))
        ax = np.hstack((data.normals[..., 0], ones, data.normals[..., 1], ones))
        lower = np.hstack((data.offsets, data.u_min))
        upper = np.hstack((np.full((batch, m), np.inf), data.u_max))
        q = -data.u_nom
        u = np.zeros((batch, 2))
        feasible = np.zeros(batch, dtype=bool)
        iterations = np.zeros(batch, dtype=int)
        status = np.empty(batch, dtype=object)
        retries = 0
        for k in range(batch):
            solver = plain if interior[k] else polished
            solver.update(q=q[k], l=lower[k], u=upper[k], Ax=ax[k])
            res = solver.solve(raise_error=False)
            iterations[k] = res.info.iter
            for attempt, tweak in enumerate(self._retries):
                if res.info.status_val != self._stalled:
                    break
                retries += 1
                if attempt == len(self._retries) - 1 and solver is not polished:
                    solver = polished
                    solver.update(q=q[k], l=lower[k], u=upper[k], Ax=ax[k])
                solver.update_settings(**tweak)
                solver.warm_start(x=np.zeros(2), y=np.zeros(m + 2))
                res = solver.solve(raise_error=False)
                iterations[k] += res.info.iter
                if "eps_abs" in tweak:
                    solver.update_settings(**self._tight)
            u[k] = res.x
            feasible[k] = res.info.status_val in self._ok_status
            status[k] = res.info.status
        feasible &= data.zero_ok
        info = {
            "backend": self.name,
            "iterations": iterations,
            "status": status,
            "retries": retries,
        }
        return u, feasible, info


class CvxpyBackend:
    """A DPP-parametrised cvxpy problem per number of rows ``m``, solved per instance.

    Parameters for ``u_nom``, the normalised rows and offsets and the box; the problem is
    compiled once per ``m`` and re-solved with new parameter values (cvxpy then skips the
    canonicalisation). Statuses ``optimal`` and ``optimal_inaccurate`` count as feasible.

    Args:
        solver: A cvxpy QP solver name; default CLARABEL (an interior-point method, so an
            independent reference to the OSQP backend), else OSQP.
        **solver_opts: Solver options; default tight tolerances (1e-12 for CLARABEL, which
            agrees with the exact backend to ~1e-10 on generic instances but only to ~1e-6
            where an active constraint has a zero multiplier, as interior-point methods do;
            1e-9 with polishing for OSQP).
    """

    name = "cvxpy"

    def __init__(self, solver: str | None = None, **solver_opts: Any) -> None:
        self._cp = _require("cvxpy")
        installed = self._cp.installed_solvers()
        if solver is None:
            solver = next((s for s in ("CLARABEL", "OSQP") if s in installed), None)
            if solver is None:
                raise ImportError(
                    "the cvxpy QP backend needs CLARABEL or OSQP: pip install clarabel"
                )
        elif solver not in installed:
            raise ValueError(f"solver {solver!r} is not installed; cvxpy has {installed}")
        defaults: dict[str, dict[str, Any]] = {
            "CLARABEL": {
                "tol_gap_abs": 1e-12,
                "tol_gap_rel": 1e-12,
                "tol_feas": 1e-12,
                "tol_ktratio": 1e-10,
            },
            "OSQP": {"eps_abs": 1e-9, "eps_rel": 1e-9, "max_iter": 100_000},  # cvxpy polishes
        }
        self.solver = solver
        self._solver_opts = {**defaults.get(solver, {}), **solver_opts}
        self._problems: dict[int, tuple[Any, dict[str, Any], Any]] = {}

    def _problem(self, m: int) -> tuple[Any, dict[str, Any], Any]:
        if m not in self._problems:
            cp = self._cp
            u = cp.Variable(2)
            params = {
                "u_nom": cp.Parameter(2),
                "u_min": cp.Parameter(2),
                "u_max": cp.Parameter(2),
            }
            constraints = [u >= params["u_min"], u <= params["u_max"]]
            if m:
                params["A"] = cp.Parameter((m, 2))
                params["b"] = cp.Parameter(m)
                constraints.append(params["A"] @ u >= params["b"])
            problem = cp.Problem(
                cp.Minimize(0.5 * cp.sum_squares(u - params["u_nom"])), constraints
            )
            self._problems[m] = (problem, params, u)
        return self._problems[m]

    def solve(self, *args: Any, **kwargs: Any) -> QPResult:
        """:func:`solve_qp` with this backend (same arguments, without ``backend``)."""
        return solve_qp(*args, backend=self, **kwargs)

    def solve_prepared(self, data: QPData) -> tuple[np.ndarray, np.ndarray, dict[str, Any]]:
        """Solve a prepared batch instance by instance.

        Args:
            data: Prepared batch (:func:`prepare_qp`).

        Returns:
            ``(u [B, 2], feasible [B], info)`` with per-instance ``status``.
        """
        cp = self._cp
        batch, m = data.batch_size, data.num_rows
        problem, params, var = self._problem(m)
        u = np.zeros((batch, 2))
        feasible = np.zeros(batch, dtype=bool)
        status = np.empty(batch, dtype=object)
        ok = {cp.OPTIMAL, cp.OPTIMAL_INACCURATE}
        for k in range(batch):
            params["u_nom"].value = data.u_nom[k]
            params["u_min"].value = data.u_min[k]
            params["u_max"].value = data.u_max[k]
            if m:
                params["A"].value = data.normals[k]
                params["b"].value = data.offsets[k]
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", UserWarning)  # "solution may be inaccurate"
                try:
                    problem.solve(solver=self.solver, warm_start=True, **self._solver_opts)
                    status[k] = problem.status
                except cp.error.SolverError as err:
                    status[k] = f"solver_error: {err}"
            feasible[k] = status[k] in ok and var.value is not None
            if feasible[k]:
                u[k] = var.value
        feasible &= data.zero_ok
        info = {
            "backend": self.name,
            "iterations": None,
            "status": status,
            "solver": self.solver,
        }
        return u, feasible, info
