"""Pure geometry: world poses <-> relative state x = [L, alpha, phi] (SPEC section 2).

Conventions (batched over leading axes, angles in rad, lengths in m):

* a pose is ``[..., 3] = [x, y, theta]`` in the world frame;
* the camera sits ``camera_offset_m`` = d ahead of the follower's centre:
  ``c = p_f + d [cos theta_f, sin theta_f]``;
* beta is the world bearing of the leader's centre seen from the camera;
* ``L = |p_l - c|``, ``phi = wrap(beta - theta_f)`` (where the leader is in the image,
  positive to the left of the optical axis), ``alpha = wrap(theta_l - beta)``,
  so that ``alpha + phi = theta_l - theta_f`` (mod 2 pi).
"""

from __future__ import annotations

import numpy as np

__all__ = ["follower_pose_from_relative", "relative_state", "wrap_angle"]

_TWO_PI = 2.0 * np.pi


def wrap_angle(angle: np.ndarray | float) -> np.ndarray:
    """Wrap angles to [-pi, pi).

    Args:
        angle: Any shape, rad.

    Returns:
        Same shape, rad, in [-pi, pi).
    """
    angle = np.asarray(angle, dtype=float)
    # floor instead of %: the same result, an order of magnitude faster on large arrays.
    return angle - _TWO_PI * np.floor((angle + np.pi) * (1.0 / _TWO_PI))


def relative_state(
    leader_pose: np.ndarray, follower_pose: np.ndarray, camera_offset_m: float
) -> np.ndarray:
    """Relative state of a follower with respect to its predecessor.

    Args:
        leader_pose: ``[..., 3]`` predecessor pose ``[x, y, theta]``.
        follower_pose: ``[..., 3]`` follower pose, broadcastable against ``leader_pose``.
        camera_offset_m: Camera offset d ahead of the follower's centre, m.

    Returns:
        ``[..., 3]`` array ``[L, alpha, phi]`` (m, rad, rad).
    """
    leader_pose = np.asarray(leader_pose, dtype=float)
    follower_pose = np.asarray(follower_pose, dtype=float)
    if leader_pose.shape[-1] != 3 or follower_pose.shape[-1] != 3:
        raise ValueError(
            "poses must have a last axis of size 3 [x, y, theta], got shapes "
            f"{leader_pose.shape} and {follower_pose.shape}"
        )
    theta_f = follower_pose[..., 2]
    cx = follower_pose[..., 0] + camera_offset_m * np.cos(theta_f)
    cy = follower_pose[..., 1] + camera_offset_m * np.sin(theta_f)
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
        leader_pose: ``[..., 3]`` predecessor pose.
        x: ``[..., 3]`` relative state ``[L, alpha, phi]`` with L > 0.
        camera_offset_m: Camera offset d, m.

    Returns:
        ``[..., 3]`` follower pose with theta wrapped to [-pi, pi).
    """
    leader_pose = np.asarray(leader_pose, dtype=float)
    x = np.asarray(x, dtype=float)
    beta = leader_pose[..., 2] - x[..., 1]
    cx = leader_pose[..., 0] - x[..., 0] * np.cos(beta)
    cy = leader_pose[..., 1] - x[..., 0] * np.sin(beta)
    theta_f = beta - x[..., 2]
    px = cx - camera_offset_m * np.cos(theta_f)
    py = cy - camera_offset_m * np.sin(theta_f)
    return np.stack([px, py, wrap_angle(theta_f)], axis=-1)
