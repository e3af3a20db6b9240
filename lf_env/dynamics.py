"""Pure, batched dynamics: unicycle integration, relative kinematics (docs/conventions.md §2).

The relative kinematics are control affine, ``x_dot = f(x, u_leader) + g(x) u_follower``,
with x = [L, alpha, phi], u = [v, omega]. The third row of the paper's eq:dynamic_system
omits the ``-omega_follower`` term that differentiating ``phi = beta - theta_f`` gives; this
module uses the corrected row. The paper's row is available only through the clearly named
``paper_phi_row=True`` option, for comparison.

Argument policy (:mod:`lf_env.geometry` states it in full): states ``[..., 3]``, controls
``[..., 2]`` and poses ``[..., 3]`` may be arrays or lists of ints or floats of any
precision with zero or more leading axes, which broadcast between the arguments; results
are float64. A wrong last-axis size, leading axes that do not broadcast, NaN or inf, a
state with L <= 0, a camera offset or time step that is not a finite number > 0 raise
ValueError naming the argument. The angles alpha and phi enter only through sin and cos,
so they need no wrapping; integrated headings are wrapped to [-pi, pi).

The private twins ``_f``, ``_g``, ``_relative_dynamics``, ``_unicycle_velocity`` and
``_integrate_unicycle`` do the same math without checks, for callers that guarantee float
arrays of the right shapes with valid values (the batched world, the model the safety
filter uses).
"""

from __future__ import annotations

import numpy as np

from lf_env import checks as check
from lf_env.geometry import wrap_angle

__all__ = ["f", "g", "integrate_unicycle", "relative_dynamics", "unicycle_velocity"]


def f(x: np.ndarray, u_leader: np.ndarray) -> np.ndarray:
    """Drift term f(x, u_leader) of the relative kinematics.

    Args:
        x: ``[..., 3]`` relative state [L (m), alpha (rad), phi (rad)], L > 0.
        u_leader: ``[..., 2]`` predecessor control [v (m/s), omega (rad/s)].

    Returns:
        ``[..., 3]`` drift [L_dot, alpha_dot, phi_dot].

    Raises:
        ValueError: see the module docstring.
    """
    return _f(*check.batch(("x", x, check.state), ("u_leader", u_leader, check.control)))


def _f(x: np.ndarray, u_leader: np.ndarray) -> np.ndarray:
    """:func:`f` without checks."""
    dist, alpha = x[..., 0], x[..., 1]
    v_l, w_l = u_leader[..., 0], u_leader[..., 1]
    sa = np.sin(alpha)
    ratio = sa / dist  # (-sa) / dist is exactly -(sa / dist)
    row0 = np.cos(alpha) * v_l
    row2 = ratio * v_l
    row1 = w_l - row2  # = -sa / dist * v_l + w_l, bit for bit
    out = np.empty(np.broadcast_shapes(row0.shape, row1.shape, row2.shape) + (3,))
    out[..., 0] = row0
    out[..., 1] = row1
    out[..., 2] = row2
    return out


def g(x: np.ndarray, camera_offset_m: float, *, paper_phi_row: bool = False) -> np.ndarray:
    """Input matrix g(x) of the relative kinematics.

    Args:
        x: ``[..., 3]`` relative state [L, alpha, phi], L > 0.
        camera_offset_m: Camera offset d > 0, m.
        paper_phi_row: Use the paper's (incorrect) third row ``[sin phi / L, -d cos phi / L]``
            instead of the corrected ``[sin phi / L, -d cos phi / L - 1]``. Only for comparison.

    Returns:
        ``[..., 3, 2]`` matrix mapping [v, omega] of the follower to x_dot.

    Raises:
        ValueError: see the module docstring.
    """
    x = check.state("x", x)
    d = check.positive_real("camera_offset_m", camera_offset_m)
    return _g(x, d, check.flag("paper_phi_row", paper_phi_row))


def _g(x: np.ndarray, d: float, paper_phi_row: bool = False) -> np.ndarray:
    """:func:`g` without checks."""
    dist, phi = x[..., 0], x[..., 2]
    sp, cp = np.sin(phi), np.cos(phi)
    out = np.empty(x.shape[:-1] + (3, 2))
    # Negation is exact, so (-a) / b = -(a / b) and (-d) c / L = -(d c / L): each quotient
    # is computed once.
    s_l = sp / dist
    dc_l = d * cp / dist
    np.negative(cp, out=out[..., 0, 0])
    np.multiply(-d, sp, out=out[..., 0, 1])
    np.negative(s_l, out=out[..., 1, 0])
    out[..., 1, 1] = dc_l
    out[..., 2, 0] = s_l
    # (-1) - a is exactly (-a) - 1 (negation is exact, rounding symmetric); no temporary, and
    # no out= on the quotient, which is a numpy scalar for a single state of shape (3,).
    if paper_phi_row:
        np.negative(dc_l, out=out[..., 2, 1])
    else:
        np.subtract(-1.0, dc_l, out=out[..., 2, 1])
    return out


def relative_dynamics(
    x: np.ndarray,
    u_follower: np.ndarray,
    u_leader: np.ndarray,
    camera_offset_m: float,
    *,
    paper_phi_row: bool = False,
) -> np.ndarray:
    """x_dot = f(x, u_leader) + g(x) u_follower.

    Args:
        x: ``[..., 3]`` relative state.
        u_follower: ``[..., 2]`` follower control [v, omega].
        u_leader: ``[..., 2]`` predecessor control [v, omega].
        camera_offset_m: Camera offset d > 0, m.
        paper_phi_row: See :func:`g`.

    Returns:
        ``[..., 3]`` time derivative of x.

    Raises:
        ValueError: see the module docstring.
    """
    x, u_follower, u_leader = check.batch(
        ("x", x, check.state),
        ("u_follower", u_follower, check.control),
        ("u_leader", u_leader, check.control),
    )
    d = check.positive_real("camera_offset_m", camera_offset_m)
    return _relative_dynamics(
        x, u_follower, u_leader, d, check.flag("paper_phi_row", paper_phi_row)
    )


def _relative_dynamics(
    x: np.ndarray, u_follower: np.ndarray, u_leader: np.ndarray, d: float, paper_phi_row: bool
) -> np.ndarray:
    """:func:`relative_dynamics` without checks."""
    gx = _g(x, d, paper_phi_row)
    return _f(x, u_leader) + np.einsum("...ij,...j->...i", gx, u_follower)


def unicycle_velocity(pose: np.ndarray, u: np.ndarray) -> np.ndarray:
    """World-frame pose derivative of a unicycle.

    Args:
        pose: ``[..., 3]`` [x, y, theta].
        u: ``[..., 2]`` [v, omega].

    Returns:
        ``[..., 3]`` [x_dot, y_dot, theta_dot].

    Raises:
        ValueError: see the module docstring.
    """
    return _unicycle_velocity(*check.batch(("pose", pose, check.pose), ("u", u, check.control)))


def _unicycle_velocity(pose: np.ndarray, u: np.ndarray) -> np.ndarray:
    """:func:`unicycle_velocity` without checks."""
    theta, v = pose[..., 2], u[..., 0]
    out = np.empty(np.broadcast_shapes(theta.shape, v.shape) + (3,))
    out[..., 0] = v * np.cos(theta)
    out[..., 1] = v * np.sin(theta)
    out[..., 2] = u[..., 1]
    return out


def integrate_unicycle(pose: np.ndarray, u: np.ndarray, dt_s: float) -> np.ndarray:
    """Integrate unicycles exactly over ``dt_s`` under a zero-order hold of ``u`` (arcs).

    For |omega dt| below 1e-6 the arc formulas are replaced by their Taylor series, so the
    result is smooth in omega through zero.

    Args:
        pose: ``[..., 3]`` [x, y, theta].
        u: ``[..., 2]`` [v, omega], held constant over the step.
        dt_s: Step length, s.

    Returns:
        ``[..., 3]`` new pose, theta wrapped to [-pi, pi).

    Raises:
        ValueError: see the module docstring.
    """
    dt_s = check.positive_real("dt_s", dt_s)
    # Every pose and control entry reaches the new pose: NaN/inf are found through it.
    named = [("pose", pose, check.pose), ("u", u, check.control)]
    return check.through_result(_integrate_unicycle, named, dt_s)[0]


def _integrate_unicycle(pose: np.ndarray, u: np.ndarray, dt_s: float) -> np.ndarray:
    """:func:`integrate_unicycle` without checks."""
    theta = pose[..., 2]
    v, w = u[..., 0], u[..., 1]
    dth = w * dt_s
    small = np.abs(dth) < 1e-6
    s0, c0 = np.sin(theta), np.cos(theta)
    # (sin(th + dth) - sin th) / dth = c0 S + s0 C and (cos th - cos(th + dth)) / dth
    # = s0 S - c0 C, with S = sin(dth)/dth and C = (cos(dth) - 1)/dth, whose series are
    # used for tiny dth (no cancellation, smooth through omega = 0).
    half = np.sin(0.5 * dth)
    if small.any():
        safe = np.where(small, 1.0, dth)
        big_s = np.where(small, 1.0 - dth * dth / 6.0, np.sin(dth) / safe)
        big_c = np.where(small, -0.5 * dth, -2.0 * half * half / safe)  # (cos dth - 1) / dth
    else:  # the same numbers without the series branch
        big_s = np.sin(dth) / dth
        big_c = -2.0 * half * half / dth
    s1 = c0 * big_s + s0 * big_c
    s2 = s0 * big_s - c0 * big_c
    step = v * dt_s
    out = np.empty(np.broadcast_shapes(pose.shape[:-1], v.shape) + (3,))
    out[..., 0] = pose[..., 0] + step * s1
    out[..., 1] = pose[..., 1] + step * s2
    out[..., 2] = wrap_angle(theta + dth)
    return out
