"""The entry points: :func:`solve_qp` (any backend) and the backend names and factory."""

from __future__ import annotations

import importlib.util
from typing import Any

import numpy as np

from safety_filters.qp.backend import QPBackend
from safety_filters.qp.cvxpy import CvxpyBackend
from safety_filters.qp.exact import solve_exact
from safety_filters.qp.osqp import OSQPBackend
from safety_filters.qp.prepare import ACTIVE_TOL, TOL, QPResult, finish, prepare_qp

__all__ = ["BACKENDS", "available_backends", "make_backend", "solve_qp"]

BACKENDS: tuple[str, ...] = ("exact", "osqp", "cvxpy")
"""Names accepted by :func:`solve_qp`, in order of preference."""


def available_backends() -> tuple[str, ...]:
    """Names of the backends whose dependencies are installed.

    Returns:
        A subset of :data:`BACKENDS`; ``"exact"`` (no solver package) is always present.
    """
    names = ["exact"]
    for name, module in (("osqp", "osqp"), ("cvxpy", "cvxpy")):
        if importlib.util.find_spec(module) is not None:
            names.append(name)
    return tuple(names)


def _check_backend_name(name: str) -> None:
    if name not in BACKENDS:
        valid = ", ".join(repr(b) for b in BACKENDS)
        raise ValueError(f"unknown backend {name!r}; expected one of {valid}")


def make_backend(name: str, **opts: Any) -> QPBackend:
    """A new iterative backend object by name, to keep and pass to :func:`solve_qp`.

    Args:
        name: ``"osqp"`` or ``"cvxpy"``.
        **opts: The constructor arguments of :class:`OSQPBackend` or :class:`CvxpyBackend`.

    Returns:
        The backend; its solver set-up (per number of rows) is made on first use and then
        reused by every call that is given this object.

    Raises:
        ValueError: An unknown name, or ``"exact"`` (a function, not an object).
        ImportError: The backend's solver package is not installed.
    """
    _check_backend_name(name)
    if name == "exact":
        raise ValueError("the exact backend is a function, not an object: pass backend='exact'")
    factory = OSQPBackend if name == "osqp" else CvxpyBackend
    return factory(**opts)


def solve_qp(
    u_nom: np.ndarray,
    A: np.ndarray,
    b: np.ndarray,
    u_min: np.ndarray,
    u_max: np.ndarray,
    backend: str | QPBackend = "exact",
    *,
    tol: float = TOL,
    active_tol: float = ACTIVE_TOL,
    validate: bool = True,
    **opts: Any,
) -> QPResult:
    """Solve ``min ½‖u − u_nom‖² s.t. A u ≥ b, u_min ≤ u ≤ u_max`` for every instance.

    Conventions shared by all backends (docs/conventions.md §6):

    * **Rows** are normalised by their norm (``â = a / ‖a‖``, ``b̂ = b / ‖a‖``), so scaling a
      row and its bound changes nothing; the normalised offset is clipped to ``±10 s``
      (``s = 1 + max |box bound|`` of the instance), where the line lies outside the box
      either way. A row with ``‖a‖ = 0`` exactly, ``0 · u ≥ b``, is satisfied iff
      ``b ≤ tol`` and otherwise ignored by the solvers.
    * **Feasibility**: a point satisfies row ``i`` if ``â_i · u − b̂_i ≥ −tol · (s + |b̂_i|)``
      and the box within ``2 · tol · s``. The box must be finite, which keeps the feasible
      set bounded.
    * **An infeasible instance** gets ``feasible = False`` and ``u = clip(u_nom, u_min,
      u_max)``: actuator-valid, identical for every backend, and *not* safe; the caller
      (the shield) decides what to apply and reports the failure.
    * **A feasible u** is clipped into the box (a change within the tolerance).
    * **Active set**: ``active[b, i]`` iff the instance is feasible and
      ``|â_i · u − b̂_i| ≤ active_tol · (s + |b̂_i|)`` (a zero row: ``|b_i| ≤ active_tol``),
      computed from the returned ``u`` alike for every backend.

    Args:
        u_nom: Nominal inputs, shape ``[B, 2]``.
        A: Half-plane rows, shape ``[B, m, 2]``.
        b: Half-plane bounds, shape ``[B, m]``.
        u_min: Lower input bounds, shape ``[2]`` (shared) or ``[B, 2]``.
        u_max: Upper input bounds, shape ``[2]`` or ``[B, 2]``.
        backend: ``"exact"``, ``"osqp"`` or ``"cvxpy"`` (see :func:`available_backends`), or
            a backend object such as :class:`OSQPBackend` (reused as is). A name other than
            ``"exact"`` builds a new backend object for this one call, so its solver set-up
            is not reused: to solve many batches, build one with :func:`make_backend` (or
            the class) and pass it every time.
        tol: Relative feasibility tolerance.
        active_tol: Relative tolerance of the active set.
        validate: Check the arrays (see :func:`prepare_qp`); ``False`` only where the caller
            guarantees them. The result is the same bit for bit.
        **opts: Backend options: ``det_tol`` for ``"exact"``; the constructor arguments of
            :class:`OSQPBackend` or :class:`CvxpyBackend` with their names.

    Returns:
        The :class:`QPResult` ``(u [B, 2], feasible [B], active [B, m], info)``.

    Raises:
        ValueError: On invalid inputs (see :func:`prepare_qp`) or an unknown backend name.
        ImportError: If the backend's solver package is not installed.
    """
    if not np.isfinite(active_tol) or active_tol < 0:
        raise ValueError(f"active_tol must be a finite number >= 0, got {active_tol!r}")
    if isinstance(backend, str):
        _check_backend_name(backend)
    if backend == "exact":
        return solve_exact(
            u_nom, A, b, u_min, u_max, tol=tol, active_tol=active_tol, validate=validate, **opts
        )
    data = prepare_qp(u_nom, A, b, u_min, u_max, tol=tol, validate=validate)
    if isinstance(backend, str):
        solver = make_backend(backend, **opts)
    elif opts:
        raise ValueError(
            f"options {sorted(opts)} cannot be applied to a backend instance; set them "
            "in its constructor"
        )
    else:
        solver = backend
    u, feasible, info = solver.solve_prepared(data)
    return finish(data, u, feasible, info, active_tol)
