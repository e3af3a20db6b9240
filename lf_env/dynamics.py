"""Pure, batched dynamics: unicycle integration, relative kinematics (docs/conventions.md §2).

``x_dot = f(x, u_leader) + g(x) u_follower`` with the corrected third row of the paper's
eq:dynamic_system (``paper_phi_row=True`` gives the paper's, for comparison only).
Arguments follow the policy :mod:`lf_env.geometry` states.
"""

from __future__ import annotations

import numpy as np

from lf_env import checks as check
from lf_env.geometry import wrap_angle

__all__ = ["f", "g", "integrate_unicycle", "relative_dynamics", "unicycle_velocity"]


def f(x: np.ndarray, u_leader: np.ndarray, *, check_values: bool = True) -> np.ndarray:
    """Drift term f(x, u_leader) of the relative kinematics.

    Args:
        x: ``[..., 3]`` relative state [L (m), alpha (rad), phi (rad)], L > 0.
        u_leader: ``[..., 2]`` predecessor control [v (m/s), omega (rad/s)].
        check_values: False: check dtypes and shapes only.

    Returns:
        ``[..., 3]`` drift [L_dot, alpha_dot, phi_dot].

    Raises:
        ValueError: see the module docstring.
    """
    x, u_leader = check.batch(
        ("x", x, check.state), ("u_leader", u_leader, check.control), values=check_values
    )
    dist, alpha = x[..., 0], x[..., 1]
    v_l, w_l = u_leader[..., 0], u_leader[..., 1]
    out = np.empty(np.broadcast_shapes(x.shape, u_leader.shape[:-1] + (3,)))
    out[..., 0] = np.cos(alpha) * v_l
    out[..., 2] = np.sin(alpha) / dist * v_l
    out[..., 1] = w_l - out[..., 2]
    return out


def g(
    x: np.ndarray, camera_offset_m: float, paper_phi_row: bool = False, *, check_values: bool = True
) -> np.ndarray:
    """Input matrix g(x) of the relative kinematics.

    Args:
        x: ``[..., 3]`` relative state [L, alpha, phi], L > 0.
        camera_offset_m: Camera offset d > 0, m.
        paper_phi_row: Use the paper's (incorrect) third row ``[sin phi / L, -d cos phi / L]``
            instead of the corrected ``[sin phi / L, -d cos phi / L - 1]``. Only for comparison.
        check_values: False: check dtypes and shapes only.

    Returns:
        ``[..., 3, 2]`` matrix mapping [v, omega] of the follower to x_dot.

    Raises:
        ValueError: see the module docstring.
    """
    x = check.state("x", x, check_values)
    d = check.positive_real("camera_offset_m", camera_offset_m)
    omega_phi = 0.0 if check.flag("paper_phi_row", paper_phi_row) else 1.0
    dist, sin_phi, cos_phi = x[..., 0], np.sin(x[..., 2]), np.cos(x[..., 2])
    out = np.empty(x.shape[:-1] + (3, 2))
    out[..., 0, 0] = -cos_phi
    out[..., 0, 1] = -d * sin_phi
    out[..., 2, 0] = sin_phi / dist
    np.negative(out[..., 2, 0], out=out[..., 1, 0])
    out[..., 1, 1] = d * cos_phi / dist
    np.subtract(-omega_phi, out[..., 1, 1], out=out[..., 2, 1])
    return out


def relative_dynamics(
    x: np.ndarray,
    u_follower: np.ndarray,
    u_leader: np.ndarray,
    camera_offset_m: float,
    paper_phi_row: bool = False,
    *,
    check_values: bool = True,
) -> np.ndarray:
    """x_dot = f(x, u_leader) + g(x) u_follower.

    Args:
        x: ``[..., 3]`` relative state.
        u_follower: ``[..., 2]`` follower control [v, omega].
        u_leader: ``[..., 2]`` predecessor control [v, omega].
        camera_offset_m: Camera offset d > 0, m.
        paper_phi_row: See :func:`g`.
        check_values: False: check dtypes and shapes only.

    Returns:
        ``[..., 3]`` time derivative of x.

    Raises:
        ValueError: see the module docstring.
    """
    x, u_follower, u_leader = check.batch(
        ("x", x, check.state),
        ("u_follower", u_follower, check.control),
        ("u_leader", u_leader, check.control),
        values=check_values,
    )
    gx = g(x, camera_offset_m, paper_phi_row, check_values=False)
    return f(x, u_leader, check_values=False) + np.einsum("...ij,...j->...i", gx, u_follower)


def unicycle_velocity(pose: np.ndarray, u: np.ndarray, *, check_values: bool = True) -> np.ndarray:
    """World-frame pose derivative of a unicycle.

    Args:
        pose: ``[..., 3]`` [x, y, theta].
        u: ``[..., 2]`` [v, omega].
        check_values: False: check dtypes and shapes only.

    Returns:
        ``[..., 3]`` [x_dot, y_dot, theta_dot].

    Raises:
        ValueError: see the module docstring.
    """
    pose, u = check.batch(("pose", pose, check.pose), ("u", u, check.control), values=check_values)
    theta, v = pose[..., 2], u[..., 0]
    out = np.empty(np.broadcast_shapes(pose.shape, u.shape[:-1] + (3,)))
    out[..., 0] = v * np.cos(theta)
    out[..., 1] = v * np.sin(theta)
    out[..., 2] = u[..., 1]
    return out


def integrate_unicycle(
    pose: np.ndarray, u: np.ndarray, dt_s: float, *, check_values: bool = True
) -> np.ndarray:
    """Integrate unicycles exactly over ``dt_s`` under a zero-order hold of ``u`` (arcs).

    For |omega dt| below 1e-6 the arc formulas are replaced by their Taylor series, so the
    result is smooth in omega through zero.

    Args:
        pose: ``[..., 3]`` [x, y, theta].
        u: ``[..., 2]`` [v, omega], held constant over the step.
        dt_s: Step length, s.
        check_values: False: check dtypes and shapes only.

    Returns:
        ``[..., 3]`` new pose, theta wrapped to [-pi, pi).

    Raises:
        ValueError: see the module docstring.
    """
    dt_s = check.positive_real("dt_s", dt_s)
    pose, u = check.batch(("pose", pose, check.pose), ("u", u, check.control), values=check_values)
    theta = pose[..., 2]
    v, dth = u[..., 0], u[..., 1] * dt_s
    # (sin(th + dth) - sin th) / dth = cos th S + sin th C and (cos th - cos(th + dth)) / dth
    # = sin th S - cos th C, with S = sin(dth) / dth and C = (cos(dth) - 1) / dth
    # = -2 sin^2(dth / 2) / dth (no cancellation); their series for tiny dth.
    small = np.abs(dth) < 1e-6
    safe = np.where(small, 1.0, dth)
    big_s = np.where(small, 1.0 - dth * dth / 6.0, np.sin(dth) / safe)
    big_c = np.where(small, -0.5 * dth, -2.0 * np.sin(0.5 * dth) ** 2 / safe)
    sin_t, cos_t = np.sin(theta), np.cos(theta)
    step = v * dt_s
    out = np.empty(np.broadcast_shapes(pose.shape, u.shape[:-1] + (3,)))
    out[..., 0] = pose[..., 0] + step * (cos_t * big_s + sin_t * big_c)
    out[..., 1] = pose[..., 1] + step * (sin_t * big_s - cos_t * big_c)
    out[..., 2] = wrap_angle(theta + dth)
    return out
