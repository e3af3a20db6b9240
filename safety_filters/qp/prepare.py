"""QP data assembly apart from solving: validation, row normalisation and the shared finish.

:func:`prepare_qp` turns the caller's arrays into a :class:`QPData` batch, with every check
(``validate=True``) or, for a caller that has already guaranteed them, none; the
normalisation is the same either way, so both give the same numbers. :func:`finish` applies
the conventions every backend shares to a raw solution: the box clip, the fallback of an
infeasible instance and the active set (see :mod:`safety_filters.qp`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np

from safety_filters.jit import jit, row_jit

__all__ = [
    "ACTIVE_TOL",
    "TOL",
    "QPData",
    "QPResult",
    "checked_batch",
    "cbf_residual",
    "clip",
    "finish",
    "finish_row",
    "holds_at",
    "is_active",
    "normalise_row",
    "offset_cap",
    "prepare_qp",
    "row_norm",
    "row_shift",
    "squares_norm",
    "unit_row",
]

_OFFSET_CLIP = 10.0  # normalised offsets are clipped to ±_OFFSET_CLIP · s (see the package doc)
#: The default relative feasibility tolerance of every backend (``tol`` of :func:`prepare_qp`).
TOL = 1e-9
#: The default relative tolerance of the active set (``active_tol`` of ``solve_qp``).
ACTIVE_TOL = 1e-6


class QPResult(NamedTuple):
    """Solution of a batch of QPs.

    A NamedTuple, so ``u, feasible = result[:2]`` and ``u, feasible, active, info = result``
    both work, as do the attribute names.

    Attributes:
        u: Solutions, shape ``[B, 2]``. For an infeasible instance, the fallback
            ``clip(u_nom, u_min, u_max)``.
        feasible: Shape ``[B]``, bool. False iff the instance has no feasible point (within
            the tolerance) or, for the iterative backends, the solver did not report success.
        active: Shape ``[B, m]``, bool. Half-plane constraints active at ``u`` (see the package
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
            ``(0, 0)``. Each component ``normals[..., k]`` is a contiguous ``[B, m]`` array.
        offsets: Normalised offsets ``b̂_i = b_i / ‖a_i‖`` clipped to ``±10 s``, shape
            ``[B, m]``; zero rows hold −1, so that ``0 · u ≥ −1`` never binds.
        u_min: Lower box bounds, shape ``[B, 2]``.
        u_max: Upper box bounds, shape ``[B, 2]``.
        scale: ``s = 1 + max |box bound|`` per instance, shape ``[B]``.
        b_raw: The caller's ``b``, shape ``[B, m]`` (used for zero rows).
        zero_rows: Shape ``[B, m]``, bool, rows with ``‖a_i‖ = 0``.
        zero_ok: Shape ``[B]``, bool, every zero row of the instance has ``b_i ≤ tol``.
        tol: Feasibility tolerance used.
        shared_scale: The one scale of a box shared by the batch (given as ``[2]``), else
            None; the solvers then broadcast it as a number (the same values, fewer
            broadcasts over a short axis).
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
    shared_scale: float | None = None

    @property
    def batch_size(self) -> int:
        """Number of instances ``B``."""
        return self.u_nom.shape[0]

    @property
    def num_rows(self) -> int:
        """Number of half-plane rows ``m``."""
        return self.offsets.shape[1]

    @property
    def scale_col(self) -> np.ndarray | float:
        """The scale to broadcast against ``[B, m]`` arrays: ``scale[:, None]`` or a number."""
        return self.scale[:, None] if self.shared_scale is None else self.shared_scale

    @property
    def normal_components(self) -> np.ndarray:
        """``[2, B, m]`` the x and y components of the normals (the block they view)."""
        return self.normals.transpose(2, 0, 1)

    @property
    def box_rows(self) -> tuple[np.ndarray, np.ndarray]:
        """``(u_min, u_max)`` as ``[1, 2]`` rows of a shared box, else ``[B, 2]``."""
        if self.shared_scale is None:
            return np.ascontiguousarray(self.u_min), np.ascontiguousarray(self.u_max)
        return self.u_min[:1], self.u_max[:1]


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


def _check_box(value: Any, name: str, batch: int) -> np.ndarray:
    """A finite box bound of shape ``[2]`` (shared) or ``[B, 2]``, as a float array."""
    arr = np.asarray(value, dtype=float)
    if arr.shape != (2,) and arr.shape != (batch, 2):
        raise ValueError(
            f"{name} must have shape [2] (shared box) or [B, 2] = [{batch}, 2] (per-instance "
            f"box), got {arr.shape}"
        )
    if batch and not np.isfinite(arr).all():  # an empty batch has no box to check
        full = np.broadcast_to(arr, (batch, 2))
        bad = _first_bad(full)
        raise ValueError(
            f"{name} must be finite (the box keeps the feasible set bounded); got "
            f"{full[bad].tolist()} at instance {bad}"
        )
    return arr


def _validated(
    u_nom: Any, A: Any, b: Any, u_min: Any, u_max: Any
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The arrays of :func:`prepare_qp`, checked (ValueError naming argument and instance)."""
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
    lo = _check_box(u_min, "u_min", batch)
    hi = _check_box(u_max, "u_max", batch)
    order = np.broadcast_to(lo > hi, (batch, 2)).any(axis=1)
    if order.any():
        i = int(np.argmax(order))
        lo_i, hi_i = np.broadcast_to(lo, (batch, 2))[i], np.broadcast_to(hi, (batch, 2))[i]
        raise ValueError(
            f"u_min must be <= u_max elementwise, got u_min = {lo_i.tolist()} and "
            f"u_max = {hi_i.tolist()} at instance {i}"
        )
    return u_nom, A, b, lo, hi


def checked_batch(
    u_nom: Any, A: Any, b: Any, u_min: Any, u_max: Any, *, tol: float, validate: bool
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, float | None]:
    """The arrays of a QP batch, checked as :func:`prepare_qp` says, and the box's scale.

    Returns:
        ``(u_nom, A, b, u_min, u_max, scale [B], shared_scale)``: C-contiguous float arrays
        (the box as given, ``[2]`` or ``[B, 2]``); ``shared_scale`` is the one scale of a
        shared box, else None.
    """
    if not np.isfinite(tol) or tol < 0:
        raise ValueError(f"tol must be a finite number >= 0, got {tol!r}")
    if validate:
        u_nom, A, b, u_min, u_max = _validated(u_nom, A, b, u_min, u_max)
    else:
        u_min, u_max = np.asarray(u_min, dtype=float), np.asarray(u_max, dtype=float)
    batch = u_nom.shape[0]
    if u_min.ndim == 1 and u_max.ndim == 1:
        # One box for the batch: one scale, broadcast as a number (in Python floats, the
        # same value as the per-instance reduction below, at a fraction of its cost).
        shared_scale = 1.0 + max(map(abs, u_min.tolist() + u_max.tolist()))
        scale = np.full(batch, shared_scale)
    else:
        shared_scale = None
        bound = np.broadcast_to(np.maximum(np.abs(u_min), np.abs(u_max)), (batch, 2))
        scale = 1.0 + bound.max(axis=1, initial=0.0)  # [B]
    arrays = (np.ascontiguousarray(a, dtype=float) for a in (u_nom, A, b, u_min, u_max))
    return (*arrays, scale, shared_scale)


def prepare_qp(
    u_nom: np.ndarray,
    A: np.ndarray,
    b: np.ndarray,
    u_min: np.ndarray,
    u_max: np.ndarray,
    *,
    tol: float = TOL,
    validate: bool = True,
) -> QPData:
    """Validate a QP batch and normalise its rows (QP data assembly, apart from solving).

    Args:
        u_nom: Nominal inputs, shape ``[B, 2]`` (one instance is ``u_nom[None]``).
        A: Half-plane rows, shape ``[B, m, 2]``.
        b: Half-plane bounds, shape ``[B, m]``; the constraints are ``A_b u ≥ b_b``.
        u_min: Lower input bounds, shape ``[2]`` or ``[B, 2]``, finite.
        u_max: Upper input bounds, shape ``[2]`` or ``[B, 2]``, finite, ``≥ u_min``.
        tol: Relative feasibility tolerance (see the package docstring), ``≥ 0``.
        validate: Check the arrays. ``False`` is for callers that guarantee what is checked
            (float arrays of these shapes, all finite, ``u_min ≤ u_max``), such as the
            shield, which has checked its inputs already; the numbers are the same, and
            arrays that break the guarantee give undefined results instead of an error.

    Returns:
        The normalised batch.

    Raises:
        ValueError: On a wrong shape, a NaN/inf (naming the argument and the instance),
            ``u_min > u_max`` or a negative ``tol``.
    """
    u_nom, A, b, u_min, u_max, scale, shared_scale = checked_batch(
        u_nom, A, b, u_min, u_max, tol=tol, validate=validate
    )
    batch = u_nom.shape[0]
    lo = np.broadcast_to(u_min, (batch, 2))
    hi = np.broadcast_to(u_max, (batch, 2))
    m = A.shape[1]
    # Both components in one [2, B, m] block, so that normals[..., k] is a contiguous
    # [B, m] array.
    components = np.empty((2, batch, m))
    offsets = np.empty((batch, m))
    zero_rows = np.empty((batch, m), dtype=bool)
    zero_ok = np.empty(batch, dtype=bool)
    _normalise_rows(A, b, scale, float(tol), components, offsets, zero_rows, zero_ok)
    return QPData(
        u_nom=u_nom,
        normals=components.transpose(1, 2, 0),
        offsets=offsets,
        u_min=lo,
        u_max=hi,
        scale=scale,
        b_raw=b,
        zero_rows=zero_rows,
        zero_ok=zero_ok,
        tol=float(tol),
        shared_scale=shared_scale,
    )


@jit
def squares_norm(ax: float, ay: float) -> tuple[float, bool]:
    """``‖(ax, ay)‖`` as the square root of the sum of squares, and whether that is exact
    (False where the squares could overflow or underflow; :func:`row_norm` then calls
    ``math.hypot``). Branch-free, so a loop of it over many rows compiles to vector code."""
    big = max(abs(ax), abs(ay))
    return math.sqrt(ax * ax + ay * ay), 1e-150 < big < 1e150


@jit
def row_norm(ax: float, ay: float) -> float:
    """``‖(ax, ay)‖``: :func:`squares_norm`, or ``math.hypot`` (a library call many times
    slower) where the squares could overflow or underflow."""
    norm, exact = squares_norm(ax, ay)
    return norm if exact else math.hypot(ax, ay)


@jit
def unit_row(ax: float, ay: float, bound: float, norm: float, cap: float, tol: float):
    """One row ``a · u ≥ bound`` with ``‖a‖ = norm``, normalised: ``(nx, ny, c, zero, holds)``,
    the unit normal, the offset clipped to ``±cap``, whether the row is zero (normal (0, 0),
    offset −1) and whether it holds as a zero row (``bound ≤ tol``; True for a non-zero row).
    Branch-free, like :func:`squares_norm`."""
    zero = norm == 0.0
    d = 1.0 if zero else norm
    c = -1.0 if zero else clip(bound / d, -cap, cap)
    return ax / d, ay / d, c, zero, not (zero and bound > tol)


@jit
def clip(v: float, lo: float, hi: float) -> float:
    """``v`` clipped to ``[lo, hi]``."""
    return min(max(v, lo), hi)


@jit
def row_shift(c: float, s: float, tol: float) -> float:
    """The shift of a normalised row's feasibility test, ``tol · (s + |c|) − c``: the row
    holds at u iff ``â · u + shift ≥ 0`` (:func:`holds_at`)."""
    return tol * (s + abs(c)) - c


@jit
def holds_at(x: float, y: float, nx: float, ny: float, shift: float) -> bool:
    """A normalised row holds at (x, y), within the tolerance its ``shift`` carries."""
    return x * nx + y * ny + shift >= 0.0


@jit
def is_active(x, y, nx, ny, c, zero, bound, s, tol) -> bool:
    """A row is active at (x, y): ``|â · u − c| ≤ tol · (s + |c|)``, a zero row
    ``|bound| ≤ tol``."""
    if zero:
        return abs(bound) <= tol
    return abs(nx * x + ny * y - c) <= tol * (s + abs(c))


@jit
def offset_cap(s: float) -> float:
    """The bound ``±cap`` of the normalised offsets of an instance of scale ``s``."""
    return _OFFSET_CLIP * s


# The row functions take whole arrays and an instance index: a slice in a kernel costs a
# reference count, many times the arithmetic of a row.


@row_jit
def normalise_row(A, b, k, s, tol, nx, ny, c, zero) -> bool:
    """Instance ``k``'s rows ``A[k] [m, 2]``, ``b[k] [m]``: unit normals ``nx, ny``, offsets
    ``c`` clipped to ``±_OFFSET_CLIP · s`` and the zero rows ``zero`` (normal (0, 0), offset
    −1), written to these ``[m]`` arrays; returns whether every zero row holds
    (``b ≤ tol``)."""
    cap = offset_cap(s)
    zero_ok = True
    for i in range(b.shape[1]):
        ax, ay = A[k, i, 0], A[k, i, 1]
        nx[i], ny[i], c[i], zero[i], holds = unit_row(ax, ay, b[k, i], row_norm(ax, ay), cap, tol)
        zero_ok = zero_ok and holds
    return zero_ok


@jit
def _normalise_rows(A, b, scale, tol, normals, offsets, zero_rows, zero_ok) -> None:
    m = b.shape[1]
    nx, ny, c, zero = np.empty(m), np.empty(m), np.empty(m), np.empty(m, dtype=np.bool_)
    for k in range(b.shape[0]):
        zero_ok[k] = normalise_row(A, b, k, scale[k], tol, nx, ny, c, zero)
        for i in range(m):
            normals[0, k, i], normals[1, k, i] = nx[i], ny[i]
            offsets[k, i], zero_rows[k, i] = c[i], zero[i]


@row_jit
def finish_row(x, y, feasible, ux, uy, lox, loy, hix, hiy, nx, ny, c, s, zero, b, k, tol, active):
    """Instance ``k``'s applied ``u``: the raw solution ``(x, y)`` clipped to the box, or
    ``u_nom = (ux, uy)`` clipped if infeasible; its active rows are written to
    ``active[k]`` (``nx, ny, c, zero`` its normalised rows, ``b[k]`` its bounds)."""
    if not feasible:
        x, y = ux, uy
    x = clip(x, lox, hix)
    y = clip(y, loy, hiy)
    for i in range(c.shape[0]):
        active[k, i] = feasible and is_active(x, y, nx[i], ny[i], c[i], zero[i], b[k, i], s, tol)
    return x, y


@jit
def _finish_rows(
    u, u_nom, lo, hi, feasible, normals, offsets, scale, zero_rows, b_raw, tol, active
):
    """Box clip, the fallback of an infeasible instance and the active set, in place."""
    batch, m = offsets.shape
    shared_box = lo.shape[0] == 1
    nx, ny, c, zero = np.empty(m), np.empty(m), np.empty(m), np.empty(m, dtype=np.bool_)
    for k in range(batch):
        j = 0 if shared_box else k
        for i in range(m):
            nx[i], ny[i], c[i], zero[i] = (
                normals[0, k, i],
                normals[1, k, i],
                offsets[k, i],
                zero_rows[k, i],
            )
        u[k, 0], u[k, 1] = finish_row(
            u[k, 0], u[k, 1], feasible[k], u_nom[k, 0], u_nom[k, 1], lo[j, 0], lo[j, 1],
            hi[j, 0], hi[j, 1], nx, ny, c, scale[k], zero, b_raw, k, tol, active,
        )  # fmt: skip


def finish(
    data: QPData,
    u: np.ndarray,
    feasible: np.ndarray,
    info: dict[str, Any],
    active_tol: float,
) -> QPResult:
    """Apply the shared conventions to a raw solution: box clip, infeasible fallback, active set.

    Args:
        data: The prepared batch.
        u: Raw solutions of the backend, ``[B, 2]``.
        feasible: ``[B]`` bool, the backend's verdict.
        info: The backend's diagnostics, passed through.
        active_tol: Relative tolerance of the active set.

    Returns:
        The :class:`QPResult`.
    """
    feasible = np.asarray(feasible, dtype=bool)
    u = np.array(u, dtype=float, order="C")
    active = np.empty(data.offsets.shape, dtype=bool)
    lo, hi = data.box_rows
    _finish_rows(
        u, np.ascontiguousarray(data.u_nom), lo, hi, feasible, data.normal_components,
        data.offsets, data.scale, data.zero_rows, np.ascontiguousarray(data.b_raw),
        float(active_tol), active,
    )  # fmt: skip
    return QPResult(u=u, feasible=feasible, active=active, info=info)
