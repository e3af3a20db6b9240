"""Pure, batched barriers of the perception-safe set (SPEC section 3).

C = {D_min <= L <= D_max, |phi| <= psi_max}, with
``h_1 = L - D_min``, ``h_2 = D_max - L``, ``h_3 = phi + psi_max``, ``h_4 = psi_max - phi``.
Each barrier is affine in x, so its gradient is constant and its Lipschitz constant in the
Euclidean norm of x is exactly 1 (L_h = 1).
"""

from __future__ import annotations

import numpy as np

from lf_env.config import SafeSetConfig

__all__ = [
    "BARRIER_NAMES",
    "barrier_gradients",
    "barriers",
    "is_safe",
    "lipschitz_constants",
    "min_barrier",
]

BARRIER_NAMES = ("range_min", "range_max", "fov_right", "fov_left")

# Rows: d h_l / d [L, alpha, phi].
_GRADIENTS = np.array(
    [[1.0, 0.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, 0.0, -1.0]], dtype=float
)


def barriers(x: np.ndarray, safe_set: SafeSetConfig) -> np.ndarray:
    """Barrier values h(x).

    Args:
        x: ``[..., 3]`` relative state [L, alpha, phi].
        safe_set: Limits of the safe set.

    Returns:
        ``[..., 4]`` values [h_1, h_2, h_3, h_4]; all >= 0 iff x is in C.
    """
    x = np.asarray(x, dtype=float)
    dist, phi = x[..., 0], x[..., 2]
    return np.stack(
        [
            dist - safe_set.d_min_m,
            safe_set.d_max_m - dist,
            phi + safe_set.psi_max_rad,
            safe_set.psi_max_rad - phi,
        ],
        axis=-1,
    )


def barrier_gradients(x: np.ndarray) -> np.ndarray:
    """Gradients of the barriers with respect to x.

    Args:
        x: ``[..., 3]`` relative state (only its batch shape is used).

    Returns:
        ``[..., 4, 3]`` Jacobian d h / d x.
    """
    x = np.asarray(x)
    return np.broadcast_to(_GRADIENTS, x.shape[:-1] + _GRADIENTS.shape)


def lipschitz_constants() -> np.ndarray:
    """Lipschitz constants of the four barriers in the Euclidean norm of x, ``[4]`` (all 1)."""
    return np.linalg.norm(_GRADIENTS, axis=1)


def min_barrier(x: np.ndarray, safe_set: SafeSetConfig) -> tuple[np.ndarray, np.ndarray]:
    """The scalar risk indicator h(x) = min_l h_l(x) and the minimising barrier index.

    Args:
        x: ``[..., 3]`` relative state.
        safe_set: Limits of the safe set.

    Returns:
        ``(h [...], index [...])``; ties go to the lowest index.
    """
    hs = barriers(x, safe_set)
    idx = np.argmin(hs, axis=-1)
    return np.take_along_axis(hs, idx[..., None], axis=-1)[..., 0], idx


def is_safe(x: np.ndarray, safe_set: SafeSetConfig) -> np.ndarray:
    """Whether x lies in the safe set C, ``[...]`` bool."""
    return np.all(barriers(x, safe_set) >= 0.0, axis=-1)
