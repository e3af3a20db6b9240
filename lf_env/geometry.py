"""Pure geometry: world poses <-> relative state x = [L, alpha, phi] (docs/conventions.md §2).

Conventions (batched over leading axes, angles in rad, lengths in m):

* a pose is ``[..., 3] = [x, y, theta]`` in the world frame;
* the camera sits ``camera_offset_m`` = d ahead of the follower's centre:
  ``c = p_f + d [cos theta_f, sin theta_f]``;
* beta is the world bearing of the leader's centre seen from the camera;
* ``L = |p_l - c|``, ``phi = wrap(beta - theta_f)`` (where the leader is in the image,
  positive to the left of the optical axis), ``alpha = wrap(theta_l - beta)``,
  so that ``alpha + phi = theta_l - theta_f`` (mod 2 pi).

Argument policy (the same in :mod:`lf_env.dynamics`, :mod:`lf_env.safe_set` and
:func:`lf_env.controllers.formation_control`): arrays may be numpy arrays or lists of ints
or floats of any precision, with zero or more leading axes that broadcast between the
arguments (one pose of shape ``(3,)`` gives what ``pose[None]`` gives, without the axis);
results are float64. A last axis of the wrong size, leading axes that do not broadcast, a
NaN or infinite entry, a state with L <= 0, and a camera offset that is not a finite number
> 0 raise ValueError naming the argument, what was expected and what was received.
:func:`relative_state` also raises when the leader's centre is exactly at the camera
(L = 0: the bearings are undefined). Input angles may be any real number; output angles
are wrapped to [-pi, pi).

:func:`wrap_angle` is the one exception: an elementwise map on angles of any shape, used on
estimates in which NaN marks a missing value, it passes NaN through (and maps +-inf to NaN)
as numpy's own trigonometric functions do.

The private twins :func:`_relative_state` and :func:`_follower_pose_from_relative` do the
same math without any check, for callers that guarantee float arrays of the right shapes
with valid values (the batched world's hot path).
"""

from __future__ import annotations

import numpy as np

from lf_env import checks as check

__all__ = ["follower_pose_from_relative", "relative_state", "wrap_angle"]

_TWO_PI = 2.0 * np.pi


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
    # floor instead of %: the same result, an order of magnitude faster on large arrays.
    return angle - _TWO_PI * np.floor((angle + np.pi) * (1.0 / _TWO_PI))


def relative_state(
    leader_pose: np.ndarray, follower_pose: np.ndarray, camera_offset_m: float
) -> np.ndarray:
    """Relative state of a follower with respect to its predecessor.

    Args:
        leader_pose: ``[..., 3]`` predecessor pose ``[x, y, theta]`` (m, m, rad).
        follower_pose: ``[..., 3]`` follower pose, leading axes broadcastable against
            ``leader_pose``'s.
        camera_offset_m: Camera offset d > 0 ahead of the follower's centre, m.

    Returns:
        ``[..., 3]`` array ``[L, alpha, phi]`` (m, rad, rad), angles in [-pi, pi).

    Raises:
        ValueError: see the module docstring; also when the leader's centre is at the
            camera (L = 0).
    """
    d = check.positive_real("camera_offset_m", camera_offset_m)
    # Every pose entry reaches x: NaN/inf are found through it (see check.through_result).
    named = [("leader_pose", leader_pose, check.pose), ("follower_pose", follower_pose, check.pose)]
    x, _ = check.through_result(_relative_state, named, d)
    if x.size and not x[..., 0].min() > 0.0:
        where = tuple(int(i) for i in np.argwhere(~(x[..., 0] > 0.0))[0])
        raise ValueError(
            f"the leader's centre is at the follower's camera at index {where} (L = 0): the "
            "bearings alpha and phi are undefined there"
        )
    return x


def _relative_state(leader_pose: np.ndarray, follower_pose: np.ndarray, d: float) -> np.ndarray:
    """:func:`relative_state` without checks (float arrays ``[..., 3]``, d > 0)."""
    theta_f = follower_pose[..., 2]
    cx = follower_pose[..., 0] + d * np.cos(theta_f)
    cy = follower_pose[..., 1] + d * np.sin(theta_f)
    dx = leader_pose[..., 0] - cx
    dy = leader_pose[..., 1] - cy
    beta = np.arctan2(dy, dx)
    dist = np.hypot(dx, dy)
    out = np.empty(dist.shape + (3,))
    out[..., 0] = dist
    out[..., 1] = wrap_angle(leader_pose[..., 2] - beta)
    out[..., 2] = wrap_angle(beta - theta_f)
    return out


def follower_pose_from_relative(
    leader_pose: np.ndarray, x: np.ndarray, camera_offset_m: float
) -> np.ndarray:
    """Place a follower so that its relative state to ``leader_pose`` is ``x``.

    The inverse of :func:`relative_state`: ``beta = theta_l - alpha``,
    ``c = p_l - L [cos beta, sin beta]``, ``theta_f = beta - phi``, ``p_f = c - d e(theta_f)``.

    Args:
        leader_pose: ``[..., 3]`` predecessor pose ``[x, y, theta]`` (m, m, rad).
        x: ``[..., 3]`` relative state ``[L, alpha, phi]`` (m, rad, rad) with L > 0, leading
            axes broadcastable against ``leader_pose``'s.
        camera_offset_m: Camera offset d > 0, m.

    Returns:
        ``[..., 3]`` follower pose with theta wrapped to [-pi, pi).

    Raises:
        ValueError: see the module docstring.
    """
    d = check.positive_real("camera_offset_m", camera_offset_m)
    # Every argument entry reaches the pose: NaN/inf are found through it.
    named = [("leader_pose", leader_pose, check.pose), ("x", x, check.state)]
    pose, (_, x) = check.through_result(_follower_pose_from_relative, named, d)
    check.positive_entries("x", x, 0, "L, m")
    return pose


def _follower_pose_from_relative(leader_pose: np.ndarray, x: np.ndarray, d: float) -> np.ndarray:
    """:func:`follower_pose_from_relative` without checks (float arrays ``[..., 3]``)."""
    beta = leader_pose[..., 2] - x[..., 1]
    cx = leader_pose[..., 0] - x[..., 0] * np.cos(beta)
    cy = leader_pose[..., 1] - x[..., 0] * np.sin(beta)
    theta_f = beta - x[..., 2]
    px = cx - d * np.cos(theta_f)
    py = cy - d * np.sin(theta_f)
    return np.stack([px, py, wrap_angle(theta_f)], axis=-1)
