"""Pure, batched dynamics: unicycle integration, relative kinematics (docs/conventions.md §2).

``x_dot = f(x, u_leader) + g(x) u_follower`` with the corrected third row of the paper's
eq:dynamic_system (``paper_phi_row=True`` gives the paper's, for comparison only).
Arguments follow the policy :mod:`lf_env.geometry` states.
"""

from __future__ import annotations

import math

import numpy as np

from lf_env import checks as check
from lf_env.geometry import wrap
from lf_env.jit import as_rows, jit

__all__ = [
    "arc",
    "arc_from",
    "drift",
    "f",
    "g",
    "input_matrix",
    "integrate_unicycle",
    "relative_dynamics",
    "unicycle_velocity",
]


@jit
def drift(dist: float, alpha: float, v_l: float, w_l: float):
    """``(L_dot, alpha_dot, phi_dot)`` of f(x, u_leader) (the formula of :func:`f`)."""
    phi_dot = math.sin(alpha) / dist * v_l
    return math.cos(alpha) * v_l, w_l - phi_dot, phi_dot


@jit
def input_matrix(dist: float, phi: float, d: float, omega_phi: float):
    """``(g00, g01, g10, g11, g20, g21)`` of g(x), row-major (the formula of :func:`g`);
    ``omega_phi`` is 1 for the corrected third row, 0 for the paper's."""
    sin_phi, cos_phi = math.sin(phi), math.cos(phi)
    g20 = sin_phi / dist
    g11 = d * cos_phi / dist
    return -cos_phi, -d * sin_phi, -g20, g11, g20, -omega_phi - g11


@jit
def arc(px: float, py: float, theta: float, v: float, omega: float, dt: float):
    """One unicycle's pose after ``dt`` under a held ``(v, omega)`` (the formula of
    :func:`integrate_unicycle`)."""
    return arc_from(px, py, theta, math.sin(theta), math.cos(theta), v, omega, dt)


@jit
def arc_from(px, py, theta, sin_t, cos_t, v, omega, dt):
    """:func:`arc` of a heading ``theta`` whose sine and cosine ``sin_t``, ``cos_t`` are
    known (the world keeps them from the relative states of the last step)."""
    dth = omega * dt
    # (sin(th + dth) - sin th) / dth = cos th S + sin th C and (cos th - cos(th + dth)) / dth
    # = sin th S - cos th C, with S = sin(dth) / dth and C = (cos(dth) - 1) / dth
    # = -2 sin^2(dth / 2) / dth (no cancellation); their series for tiny dth.
    if abs(dth) < 1e-6:
        big_s = 1.0 - dth * dth / 6.0
        big_c = -0.5 * dth
    else:
        big_s = math.sin(dth) / dth
        half = math.sin(0.5 * dth)
        big_c = -2.0 * (half * half) / dth
    step = v * dt
    return (
        px + step * (cos_t * big_s + sin_t * big_c),
        py + step * (sin_t * big_s - cos_t * big_c),
        wrap(theta + dth),
    )


@jit
def _drift_rows(x: np.ndarray, u: np.ndarray, out: np.ndarray) -> None:
    for i in range(out.shape[0]):
        out[i, 0], out[i, 1], out[i, 2] = drift(x[i, 0], x[i, 1], u[i, 0], u[i, 1])


@jit
def _input_rows(x: np.ndarray, d: float, omega_phi: float, out: np.ndarray) -> None:
    for i in range(out.shape[0]):
        row = input_matrix(x[i, 0], x[i, 2], d, omega_phi)
        for k in range(6):
            out[i, k] = row[k]


@jit
def _arc_rows(pose: np.ndarray, u: np.ndarray, dt: float, out: np.ndarray) -> None:
    for i in range(out.shape[0]):
        out[i, 0], out[i, 1], out[i, 2] = arc(
            pose[i, 0], pose[i, 1], pose[i, 2], u[i, 0], u[i, 1], dt
        )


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
    lead, (xr, ur) = as_rows(x, u_leader)
    out = np.empty((xr.shape[0], 3))
    _drift_rows(xr, ur, out)
    return out.reshape(lead + (3,))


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
    lead, (xr,) = as_rows(x)
    out = np.empty((xr.shape[0], 6))
    _input_rows(xr, d, omega_phi, out)
    return out.reshape(lead + (3, 2))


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
    lead, (pr, ur) = as_rows(pose, u)
    out = np.empty((pr.shape[0], 3))
    _arc_rows(pr, ur, dt_s, out)
    return out.reshape(lead + (3,))
