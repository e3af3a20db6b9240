"""Pure, batched barriers of the perception-safe set and its risk groups (docs/conventions.md
§3-4).

``h_1 = L - D_min``, ``h_2 = D_max - L``, ``h_3 = phi + psi_max``, ``h_4 = psi_max - phi``,
on phi wrapped to [-pi, pi); each is affine with a unit gradient (L_h = 1). Arguments follow
the policy :mod:`lf_env.geometry` states.
"""

from __future__ import annotations

import numpy as np

from lf_env import checks as check
from lf_env.config import SafeSetConfig
from lf_env.geometry import wrap
from lf_env.jit import as_grid, jit, minimum

__all__ = [
    "BARRIER_NAMES",
    "barrier_gradients",
    "barrier_values",
    "barrier_values_and_min",
    "barriers",
    "barriers_and_min",
    "group_of",
    "is_safe",
    "lipschitz_constants",
    "min_barrier",
    "risk_group",
]

BARRIER_NAMES = ("range_min", "range_max", "fov_right", "fov_left")

# Rows: d h_l / d [L, alpha, phi].
_GRADIENTS = np.array(
    [[1.0, 0.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, 0.0, -1.0]], dtype=float
)
_GRADIENTS.setflags(write=False)


@jit
def barrier_values(dist: float, phi: float, d_min: float, d_max: float, psi: float):
    """``(h_1, h_2, h_3, h_4)`` of one state (the formula of :func:`barriers`; phi wrapped)."""
    phi = wrap(phi)
    return dist - d_min, d_max - dist, phi + psi, psi - phi


@jit
def barrier_values_and_min(dist: float, phi: float, d_min: float, d_max: float, psi: float):
    """``(h_1, h_2, h_3, h_4, h)``: :func:`barrier_values` and their minimum h (the formula
    of :func:`barriers_and_min`)."""
    h1, h2, h3, h4 = barrier_values(dist, phi, d_min, d_max, psi)
    return h1, h2, h3, h4, minimum(minimum(minimum(h1, h2), h3), h4)


@jit
def _barrier_grid(x, d_min, d_max, psi, hb, h) -> None:
    for a in range(x.shape[0]):
        for i in range(x.shape[1]):
            hb[a, i, 0], hb[a, i, 1], hb[a, i, 2], hb[a, i, 3], h[a, i] = barrier_values_and_min(
                x[a, i, 0], x[a, i, 2], d_min, d_max, psi
            )


def barriers(x: np.ndarray, safe_set: SafeSetConfig, *, check_values: bool = True) -> np.ndarray:
    """Barrier values h(x).

    Args:
        x: ``[..., 3]`` relative state [L (m), alpha (rad), phi (rad)], L > 0.
        safe_set: Limits of the safe set.
        check_values: False: check dtypes and shapes only.

    Returns:
        ``[..., 4]`` values [h_1, h_2, h_3, h_4] (m, m, rad, rad); all >= 0 iff x is in C.

    Raises:
        ValueError: see the module docstring.
    """
    return barriers_and_min(x, safe_set, check_values=check_values)[0]


def barriers_and_min(
    x: np.ndarray, safe_set: SafeSetConfig, *, check_values: bool = True
) -> tuple[np.ndarray, np.ndarray]:
    """:func:`barriers` and their minimum h(x) = min_l h_l(x) in one pass.

    Returns:
        ``(h_l [..., 4], h [...])``.

    Raises:
        ValueError: see the module docstring.
    """
    x = check.state("x", x, check_values)
    check.instance_of("safe_set", safe_set, SafeSetConfig)
    grid = as_grid(x)  # [A, B, 3], read in place
    hb = np.empty(grid.shape[:2] + (4,))
    h = np.empty(grid.shape[:2])
    d_min, d_max, psi = safe_set.d_min_m, safe_set.d_max_m, safe_set.psi_max_rad
    _barrier_grid(grid, float(d_min), float(d_max), float(psi), hb, h)
    return hb.reshape(x.shape[:-1] + (4,)), h.reshape(x.shape[:-1])


def barrier_gradients(x: np.ndarray, *, check_values: bool = True) -> np.ndarray:
    """Gradients of the barriers with respect to x.

    Args:
        x: ``[..., 3]`` relative state (checked like :func:`barriers`'s; the gradients are
            constant, only its leading shape matters).
        check_values: False: check the dtype and shape only.

    Returns:
        ``[..., 4, 3]`` Jacobian d h / d x (a read-only broadcast view).

    Raises:
        ValueError: see the module docstring.
    """
    x = check.state("x", x, check_values)
    return np.broadcast_to(_GRADIENTS, x.shape[:-1] + _GRADIENTS.shape)


def lipschitz_constants() -> np.ndarray:
    """Lipschitz constants of the four barriers in the Euclidean norm of x, ``[4]`` (all 1)."""
    return np.linalg.norm(_GRADIENTS, axis=1)


def min_barrier(x: np.ndarray, safe_set: SafeSetConfig) -> tuple[np.ndarray, np.ndarray]:
    """The scalar risk indicator h(x) = min_l h_l(x) and the minimising barrier index.

    Args:
        x: ``[..., 3]`` relative state, L > 0.
        safe_set: Limits of the safe set.

    Returns:
        ``(h [...], index [...])``; ties go to the lowest index.

    Raises:
        ValueError: see the module docstring.
    """
    hs = barriers(x, safe_set)
    idx = np.argmin(hs, axis=-1)
    return np.take_along_axis(hs, idx[..., None], axis=-1)[..., 0], idx


def is_safe(x: np.ndarray, safe_set: SafeSetConfig) -> np.ndarray:
    """Whether x lies in the safe set C, ``[...]`` bool (x ``[..., 3]``, L > 0).

    Raises:
        ValueError: see the module docstring.
    """
    return np.all(barriers(x, safe_set) >= 0.0, axis=-1)


def risk_group(h: np.ndarray, thresholds, *, check_values: bool = True) -> np.ndarray:
    """The Mondrian risk group of the scalar risk h (docs/conventions.md §4).

    Group 0 is ``h < tau_1`` (highest risk; an estimate outside the safe set included),
    group r is ``tau_r <= h < tau_{r+1}`` and group R-1 is ``h >= tau_{R-1}``: a value at a
    threshold belongs to the upper (lower-risk) group.

    Args:
        h: Risk values of any shape (a scalar included), as from :func:`min_barrier`.
        thresholds: ``[R-1]`` strictly increasing finite thresholds tau.
        check_values: False: trust the thresholds and h (a float array), as the world does
            with its own checked thresholds and finite states.

    Returns:
        Integer groups in ``0 .. R-1``, the shape of ``h``.

    Raises:
        ValueError: thresholds that are not a non-empty, strictly increasing sequence of
            finite numbers, or an ``h`` that is not real and finite.
    """
    tau = np.asarray(thresholds, dtype=float)
    if not check_values:
        return _groups(np.asarray(h, dtype=float), tau)
    if tau.ndim != 1 or tau.size == 0 or not np.all(np.isfinite(tau)) or np.any(np.diff(tau) <= 0):
        raise ValueError(
            f"thresholds must be a non-empty, strictly increasing sequence of finite numbers, "
            f"got {thresholds!r}"
        )
    h = np.asarray(h)
    if h.dtype.kind not in "iuf" or not np.isfinite(h.sum()):
        raise ValueError(f"h must be real and finite, got dtype {h.dtype} with values {h!r}")
    return _groups(h, tau)


def _groups(h: np.ndarray, tau: np.ndarray) -> np.ndarray:
    out = np.empty(h.shape, dtype=np.intp)
    _group_rows(np.ascontiguousarray(h, dtype=float).reshape(-1), tau, out.reshape(-1))
    return out if out.ndim else out[()]


@jit
def group_of(h: float, tau: np.ndarray) -> int:
    """The risk group of one h (the formula of :func:`risk_group`): the number of thresholds
    at or below it (a value at a threshold is in the upper group)."""
    g = 0
    while g < tau.shape[0] and tau[g] <= h:
        g += 1
    return g


@jit
def _group_rows(h: np.ndarray, tau: np.ndarray, out: np.ndarray) -> None:
    for i in range(h.shape[0]):
        out[i] = group_of(h[i], tau)
