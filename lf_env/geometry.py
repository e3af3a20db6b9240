"""Pure geometry: world poses <-> relative state x = [L, alpha, phi] (docs/conventions.md §2).

Argument policy of the pure math (:mod:`lf_env.dynamics`, :mod:`lf_env.safe_set`,
:func:`lf_env.controllers.formation_control`): arrays or lists of ints or floats, with zero
or more leading axes that broadcast between the arguments (a pose of shape ``(3,)`` gives
what ``pose[None]`` gives, without the axis); results are float64; input angles may be any
real number, output angles are wrapped to [-pi, pi). A last axis of the wrong size, leading
axes that do not broadcast, a NaN or inf entry, a state with L <= 0 and a camera offset that
is not a finite number > 0 raise ValueError naming the argument, what was expected and what
was received. ``check_values=False`` (the world's hot path) checks dtypes and shapes only.
:func:`wrap_angle` alone passes NaN through (NaN marks a missing estimate).
"""

from __future__ import annotations

import math

import numpy as np

from lf_env import checks as check
from lf_env.jit import as_rows, jit

__all__ = [
    "follower_pose_from_relative",
    "relative",
    "relative_from",
    "relative_state",
    "wrap",
    "wrap_angle",
]

_TWO_PI = 2.0 * np.pi


@jit
def wrap(angle: float) -> float:
    """One angle wrapped to [-pi, pi) (the kernels' and :func:`wrap_angle`'s formula)."""
    # floor instead of %: the same result, and a plain elementwise kernel.
    return angle - _TWO_PI * np.floor((angle + np.pi) * (1.0 / _TWO_PI))


@jit
def _wrap_all(angle: np.ndarray, out: np.ndarray) -> None:
    for i in range(angle.shape[0]):
        out[i] = wrap(angle[i])


def wrap_angle(angle: np.ndarray | float) -> np.ndarray:
    """Wrap angles to [-pi, pi).

    NaN stays NaN and +-inf becomes NaN (see the module docstring). An input within a few
    ulp below pi can come out a rounding error below -pi.

    Args:
        angle: Any shape (a scalar included), rad.

    Returns:
        Same shape, float64, rad, in [-pi, pi).
    """
    angle = np.asarray(angle, dtype=float)
    out = np.empty(angle.shape)
    _wrap_all(np.ascontiguousarray(angle).reshape(-1), out.reshape(-1))
    return out if out.ndim else out[()]


@jit
def relative(lx: float, ly: float, lth: float, fx: float, fy: float, fth: float, d: float):
    """``(L, alpha, phi)`` of a follower at ``(fx, fy, fth)`` behind a predecessor at
    ``(lx, ly, lth)`` with camera offset ``d`` (the formula of :func:`relative_state`)."""
    return relative_from(lx, ly, lth, fx, fy, fth, math.cos(fth), math.sin(fth), d)


@jit
def relative_from(lx, ly, lth, fx, fy, fth, cos_f, sin_f, d):
    """:func:`relative` of a follower heading ``fth`` whose cosine and sine ``cos_f``,
    ``sin_f`` are known."""
    dx = lx - (fx + d * cos_f)
    dy = ly - (fy + d * sin_f)
    beta = math.atan2(dy, dx)
    return math.hypot(dx, dy), wrap(lth - beta), wrap(beta - fth)


@jit
def _relative_rows(lead: np.ndarray, fol: np.ndarray, d: float, out: np.ndarray) -> None:
    for i in range(out.shape[0]):
        out[i, 0], out[i, 1], out[i, 2] = relative(
            lead[i, 0], lead[i, 1], lead[i, 2], fol[i, 0], fol[i, 1], fol[i, 2], d
        )


def relative_state(
    leader_pose: np.ndarray,
    follower_pose: np.ndarray,
    camera_offset_m: float,
    *,
    check_values: bool = True,
) -> np.ndarray:
    """Relative state of a follower with respect to its predecessor.

    Args:
        leader_pose: ``[..., 3]`` predecessor pose ``[x, y, theta]`` (m, m, rad).
        follower_pose: ``[..., 3]`` follower pose, leading axes broadcastable against
            ``leader_pose``'s.
        camera_offset_m: Camera offset d > 0 ahead of the follower's centre, m.
        check_values: False: check dtypes and shapes only (see the module docstring).

    Returns:
        ``[..., 3]`` array ``[L, alpha, phi]`` (m, rad, rad), angles in [-pi, pi).

    Raises:
        ValueError: see the module docstring; also when the leader's centre is at the
            camera (L = 0).
    """
    d = check.positive_real("camera_offset_m", camera_offset_m)
    leader_pose, follower_pose = check.batch(
        ("leader_pose", leader_pose, check.pose),
        ("follower_pose", follower_pose, check.pose),
        values=check_values,
    )
    lead, (lp, fp) = as_rows(leader_pose, follower_pose)
    out = np.empty((lp.shape[0], 3))
    _relative_rows(lp, fp, d, out)
    out = out.reshape(lead + (3,))
    dist = out[..., 0]
    if check_values and dist.size and not dist.min() > 0.0:
        where = tuple(int(i) for i in np.argwhere(~(dist > 0.0))[0])
        raise ValueError(
            f"the leader's centre is at the follower's camera at index {where} (L = 0): the "
            "bearings alpha and phi are undefined there"
        )
    return out


def follower_pose_from_relative(
    leader_pose: np.ndarray, x: np.ndarray, camera_offset_m: float, *, check_values: bool = True
) -> np.ndarray:
    """Place a follower so that its relative state to ``leader_pose`` is ``x``.

    The inverse of :func:`relative_state`: ``beta = theta_l - alpha``,
    ``c = p_l - L [cos beta, sin beta]``, ``theta_f = beta - phi``, ``p_f = c - d e(theta_f)``.

    Args:
        leader_pose: ``[..., 3]`` predecessor pose ``[x, y, theta]`` (m, m, rad).
        x: ``[..., 3]`` relative state ``[L, alpha, phi]`` (m, rad, rad) with L > 0, leading
            axes broadcastable against ``leader_pose``'s.
        camera_offset_m: Camera offset d > 0, m.
        check_values: False: check dtypes and shapes only (see the module docstring).

    Returns:
        ``[..., 3]`` follower pose with theta wrapped to [-pi, pi).

    Raises:
        ValueError: see the module docstring.
    """
    d = check.positive_real("camera_offset_m", camera_offset_m)
    leader_pose, x = check.batch(
        ("leader_pose", leader_pose, check.pose), ("x", x, check.state), values=check_values
    )
    beta = leader_pose[..., 2] - x[..., 1]
    theta_f = beta - x[..., 2]
    px = leader_pose[..., 0] - x[..., 0] * np.cos(beta) - d * np.cos(theta_f)
    py = leader_pose[..., 1] - x[..., 0] * np.sin(beta) - d * np.sin(theta_f)
    return np.stack([px, py, wrap_angle(theta_f)], axis=-1)
