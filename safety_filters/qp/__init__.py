"""Batched two-input CBF-QP: ``min ½‖u − u_nom‖² s.t. A u ≥ b, u_min ≤ u ≤ u_max``.

:func:`solve_qp` solves a batch with the exact enumeration solver (a compiled kernel over the
batch) or with the OSQP / cvxpy reference backends; its docstring states the conventions
every backend shares. Speeds: ``benchmarks/bench_qp.py``.

Example:
    >>> import numpy as np
    >>> u, feasible, active, info = solve_qp(
    ...     np.array([[1.0, 0.0]]), np.array([[[-1.0, 0.0]]]), np.array([[-0.5]]),
    ...     np.array([-1.0, -1.0]), np.array([1.0, 1.0]))
    >>> u, feasible
    (array([[0.5, 0. ]]), array([ True]))
"""

from __future__ import annotations

from safety_filters.qp.backend import QPBackend
from safety_filters.qp.cvxpy import CvxpyBackend
from safety_filters.qp.osqp import OSQPBackend
from safety_filters.qp.prepare import QPData, QPResult, cbf_residual, prepare_qp
from safety_filters.qp.solve import BACKENDS, available_backends, make_backend, solve_qp

__all__ = [
    "BACKENDS",
    "CvxpyBackend",
    "OSQPBackend",
    "QPBackend",
    "QPData",
    "QPResult",
    "available_backends",
    "cbf_residual",
    "make_backend",
    "prepare_qp",
    "solve_qp",
]
