"""Scripted nominal policies: the feedback-linearising formation controller (eq:controller).

u = g_z(x)^{-1} (K (z_d - z) - f_z(x, u_pred)), z = [L, alpha], with g_z, f_z the first two
rows of g and f (docs/conventions.md §2). det g_z = -d / L, so g_z is invertible for d > 0, L > 0.
The angle error is wrapped.

:func:`formation_control` follows the argument policy of the pure math modules
(:mod:`lf_env.geometry` states it): zero or more broadcasting leading axes, lists, ints and
any float precision accepted; a wrong last axis, leading axes that do not broadcast, NaN or
inf, L <= 0 (in the state or the setpoint) and a camera offset that is not a finite number
> 0 raise ValueError. Its twin ``_formation_control`` is the same math without checks.
:class:`FormationController` is a policy in the loop: it checks its offset and gains once,
in ``__init__``, and the observation's shape at each call, then calls the twin, so that NaN
in an observation gives NaN actions (which the env rejects and a safety filter answers
with its ``"stop_bad_input"`` fallback) instead of an exception inside a rollout.
"""

from __future__ import annotations

import numpy as np

from lf_env import checks as check
from lf_env import paper
from lf_env.config import ControllerGains, WorldConfig
from lf_env.geometry import wrap_angle

__all__ = ["formation_control", "FormationController"]


def _setpoint(name: str, value: np.ndarray, values: bool = True) -> np.ndarray:
    """A checked formation setpoint ``[..., 2]`` = [L_d, alpha_d], L_d > 0."""
    setpoint = check.control(name, value, values, "[L_d, alpha_d] (m, rad)")
    if values:
        check.positive_entries(name, setpoint, 0, "L_d, m")
    return setpoint


def formation_control(
    x: np.ndarray,
    u_pred: np.ndarray,
    setpoint: np.ndarray,
    camera_offset_m: float,
    gains: ControllerGains,
) -> np.ndarray:
    """Nominal formation control.

    Args:
        x: ``[..., 3]`` (estimated) relative state [L, alpha, phi], L > 0.
        u_pred: ``[..., 2]`` predecessor control [v, omega] (as broadcast).
        setpoint: ``[..., 2]`` [L_d, alpha_d].
        camera_offset_m: Camera offset d > 0.
        gains: K_L and K_alpha.

    Returns:
        ``[..., 2]`` follower control [v, omega] (not clipped to the robot's box).

    Raises:
        ValueError: see the module docstring.
    """
    x, u_pred, setpoint = check.batch(
        ("x", x, check.state), ("u_pred", u_pred, check.control), ("setpoint", setpoint, _setpoint)
    )
    d = check.positive_real("camera_offset_m", camera_offset_m)
    check.instance_of("gains", gains, ControllerGains)
    return _formation_control(x, u_pred, setpoint, d, gains)


def _formation_control(
    x: np.ndarray, u_pred: np.ndarray, setpoint: np.ndarray, d: float, gains: ControllerGains
) -> np.ndarray:
    """:func:`formation_control` without checks (float arrays; L <= 0 gives inf or NaN)."""
    dist, alpha, phi = x[..., 0], x[..., 1], x[..., 2]
    # The first two rows of g and f (lf_env.dynamics) written out for z = [L, alpha], with the
    # same operations in the same order, so the numbers equal the matrix form's.
    sp, cp = np.sin(phi), np.cos(phi)
    a = -cp
    b = -d * sp
    c = -(sp / dist)
    dd = d * cp / dist
    f0 = np.cos(alpha) * u_pred[..., 0]
    f1 = u_pred[..., 1] - (np.sin(alpha) / dist) * u_pred[..., 0]
    rhs0 = gains.k_l * (setpoint[..., 0] - dist) - f0
    rhs1 = gains.k_alpha * wrap_angle(setpoint[..., 1] - alpha) - f1
    # Closed-form 2x2 inverse: [[a, b], [c, d]]^-1 = [[d, -b], [-c, a]] / det.
    det = a * dd - b * c
    v = (dd * rhs0 - b * rhs1) / det
    w = (-c * rhs0 + a * rhs1) / det
    out = np.empty(np.broadcast_shapes(v.shape, w.shape) + (2,))
    out[..., 0] = v
    out[..., 1] = w
    return out


class FormationController:
    """The formation controller as a policy on the package's observations.

    Works on the Gymnasium observation vector (``[..., OBS_DIM]``, batched or not) of
    :mod:`lf_env.gym_env` and on each follower's observation of the PettingZoo env, whose
    layout is :data:`lf_env.core.OBS_FIELDS`.

    Args:
        camera_offset_m: Camera offset d > 0.
        gains: Controller gains.

    Raises:
        ValueError: an offset that is not a finite number > 0, or gains that are not
            :class:`~lf_env.config.ControllerGains`; at a call, an observation whose last
            axis is not ``OBS_DIM`` long.
    """

    def __init__(
        self, camera_offset_m: float = paper.CAMERA_OFFSET_M, gains: ControllerGains | None = None
    ):
        self.camera_offset_m = check.positive_real("camera_offset_m", camera_offset_m)
        self.gains = ControllerGains() if gains is None else gains
        check.instance_of("gains", self.gains, ControllerGains)

    @classmethod
    def from_config(cls, config: WorldConfig) -> FormationController:
        """The controller of a world: its camera offset and gains."""
        check.instance_of("config", config, WorldConfig)
        return cls(config.camera.offset_m, config.gains)

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        """Action ``[..., 2]`` for observations ``[..., OBS_DIM]`` (values not checked)."""
        from lf_env.core import OBS_DIM, OBS_INDEX

        obs = check.shaped_array("obs", obs, OBS_DIM, "(layout lf_env.core.OBS_FIELDS)")
        x_hat = obs[..., OBS_INDEX["x_hat"]]
        u_pred = obs[..., OBS_INDEX["u_pred"]]
        setpoint = obs[..., OBS_INDEX["setpoint"]]
        return _formation_control(x_hat, u_pred, setpoint, self.camera_offset_m, self.gains)

    def predict(self, obs, state=None, episode_start=None, deterministic=True):
        """stable-baselines3-style ``predict``: ``(action, state)``."""
        return self(obs).astype(np.float32), state
