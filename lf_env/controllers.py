"""Scripted nominal policies: the feedback-linearising formation controller (eq:controller).

u = g_z(x)^{-1} (K (z_d - z) - f_z(x, u_pred)), z = [L, alpha] (docs/conventions.md §2).
:func:`formation_control` follows the pure math's argument policy (:mod:`lf_env.geometry`),
and :class:`FormationController` checks its observations like every public function: an
observation that is not finite, or whose estimate or setpoint has L <= 0, is a ValueError
that says where (lf_env's envs never produce one: the estimation seam holds the last valid
estimate).
"""

from __future__ import annotations

import numpy as np

from lf_env import checks as check
from lf_env import paper
from lf_env.config import ControllerGains, WorldConfig
from lf_env.dynamics import drift, input_matrix
from lf_env.geometry import wrap
from lf_env.jit import as_rows, jit

__all__ = ["formation_control", "formation_law", "FormationController"]


def _setpoint(name: str, value: np.ndarray, values: bool = True) -> np.ndarray:
    """A checked formation setpoint ``[..., 2]`` = [L_d, alpha_d], L_d > 0 if ``values``."""
    setpoint = check.array(name, value, 2, "[L_d, alpha_d] (m, rad)", values)
    if values:
        check.positive_entries(name, setpoint, 0, "L_d, m")
    return setpoint


@jit
def formation_law(dist, alpha, phi, v_pred, omega_pred, l_d, alpha_d, d, k_l, k_alpha):
    """``(v, omega)`` of eq:controller for one state ``(dist, alpha, phi)``, predecessor
    control ``(v_pred, omega_pred)`` and setpoint ``(l_d, alpha_d)`` (the formula of
    :func:`formation_control`)."""
    # z = [L, alpha]: g_z and f_z are the first two rows of g and f.
    a, b, c, e, _, _ = input_matrix(dist, phi, d, 1.0)
    f_l, f_a, _ = drift(dist, alpha, v_pred, omega_pred)
    rhs_l = k_l * (l_d - dist) - f_l
    rhs_a = k_alpha * wrap(alpha_d - alpha) - f_a
    # Closed-form 2x2 inverse: [[a, b], [c, e]]^-1 = [[e, -b], [-c, a]] / det.
    det = a * e - b * c
    return (e * rhs_l - b * rhs_a) / det, (a * rhs_a - c * rhs_l) / det


@jit
def _formation_rows(x, u_pred, setpoint, d, k_l, k_alpha, out) -> None:
    for i in range(out.shape[0]):
        out[i, 0], out[i, 1] = formation_law(
            x[i, 0], x[i, 1], x[i, 2], u_pred[i, 0], u_pred[i, 1], setpoint[i, 0],
            setpoint[i, 1], d, k_l, k_alpha,
        )  # fmt: skip


def formation_control(
    x: np.ndarray,
    u_pred: np.ndarray,
    setpoint: np.ndarray,
    camera_offset_m: float,
    gains: ControllerGains,
    *,
    check_values: bool = True,
) -> np.ndarray:
    """Nominal formation control.

    Args:
        x: ``[..., 3]`` (estimated) relative state [L, alpha, phi], L > 0.
        u_pred: ``[..., 2]`` predecessor control [v, omega] (as broadcast).
        setpoint: ``[..., 2]`` [L_d, alpha_d].
        camera_offset_m: Camera offset d > 0.
        gains: K_L and K_alpha.
        check_values: False: check dtypes and shapes only (L <= 0 then gives inf or NaN).

    Returns:
        ``[..., 2]`` follower control [v, omega] (not clipped to the robot's box).

    Raises:
        ValueError: see the module docstring.
    """
    x, u_pred, setpoint = check.batch(
        ("x", x, check.state),
        ("u_pred", u_pred, check.control),
        ("setpoint", setpoint, _setpoint),
        values=check_values,
    )
    check.instance_of("gains", gains, ControllerGains)
    d = check.positive_real("camera_offset_m", camera_offset_m)
    lead, (xr, ur, sr) = as_rows(x, u_pred, setpoint)
    out = np.empty((xr.shape[0], 2))
    _formation_rows(xr, ur, sr, d, float(gains.k_l), float(gains.k_alpha), out)
    return out.reshape(lead + (2,))


_OBS_LAYOUT = "(layout lf_env.core.OBS_FIELDS)"


@jit
def _observed_control_rows(obs, i_x, i_u, i_set, d, k_l, k_alpha, out) -> int:
    """:func:`formation_law` of each observation row ``obs [R, OBS_DIM]`` (its fields at
    ``i_x``, ``i_u``, ``i_set``) into ``out [R, 2]``; returns -1, or the first row with a
    non-finite entry or an L_hat or L_d that is not > 0 (rows from it on are not written)."""
    for i in range(obs.shape[0]):
        for k in range(obs.shape[1]):
            if not np.isfinite(obs[i, k]):
                return i
        if not (obs[i, i_x] > 0.0 and obs[i, i_set] > 0.0):
            return i
        out[i, 0], out[i, 1] = formation_law(
            obs[i, i_x], obs[i, i_x + 1], obs[i, i_x + 2], obs[i, i_u], obs[i, i_u + 1],
            obs[i, i_set], obs[i, i_set + 1], d, k_l, k_alpha,
        )  # fmt: skip
    return -1


def _raise_invalid(obs: np.ndarray, row: int) -> None:
    """The ValueError of observations ``obs [..., OBS_DIM]`` whose row ``row`` (of their
    flattened leading axes) is not finite or has L_hat or L_d <= 0: the checks' message,
    which names the first offending entry."""
    from lf_env.core import OBS_DIM, OBS_INDEX

    obs = check.array("obs", obs, OBS_DIM, _OBS_LAYOUT)
    for field, what in (("x_hat", "L_hat, the estimated distance (m)"),
                        ("setpoint", "L_d, the formation distance (m)")):  # fmt: skip
        check.positive_entries("obs", obs, OBS_INDEX[field].start, what)
    raise ValueError(f"obs row {row} is not finite or has L_hat or L_d <= 0")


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
            :class:`~lf_env.config.ControllerGains`; at a call, an observation that is not
            finite, whose last axis is not ``OBS_DIM`` long, or whose L_hat or L_d is <= 0.
    """

    def __init__(
        self, camera_offset_m: float = paper.CAMERA_OFFSET_M, gains: ControllerGains | None = None
    ):
        from lf_env.core import OBS_INDEX

        self.camera_offset_m = check.positive_real("camera_offset_m", camera_offset_m)
        self.gains = ControllerGains() if gains is None else gains
        check.instance_of("gains", self.gains, ControllerGains)
        # Where x_hat, u_pred and the setpoint start in an observation.
        self._fields = tuple(OBS_INDEX[f].start for f in ("x_hat", "u_pred", "setpoint"))

    @classmethod
    def from_config(cls, config: WorldConfig) -> FormationController:
        """The controller of a world: its camera offset and gains."""
        check.instance_of("config", config, WorldConfig)
        return cls(config.camera.offset_m, config.gains)

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        """Action ``[..., 2]`` for observations ``[..., OBS_DIM]``.

        Raises:
            ValueError: an observation that is not real numbers with a last axis of
                ``OBS_DIM``, a NaN or inf entry, or an estimate or setpoint with L <= 0.
        """
        from lf_env.core import OBS_DIM

        obs = check.array("obs", obs, OBS_DIM, _OBS_LAYOUT, values=False)
        lead, (rows,) = as_rows(obs)
        out = np.empty((rows.shape[0], 2))
        gains = self.gains
        bad = _observed_control_rows(
            rows, *self._fields, self.camera_offset_m, float(gains.k_l), float(gains.k_alpha), out
        )
        if bad >= 0:
            _raise_invalid(obs, bad)
        return out.reshape(lead + (2,))

    def predict(self, obs, state=None, episode_start=None, deterministic=True):
        """stable-baselines3-style ``predict``: ``(action, state)``."""
        return self(obs).astype(np.float32), state
