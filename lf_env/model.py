"""The leader-follower model as the control-affine system a safety filter works with.

:class:`LeaderFollowerModel` satisfies :class:`safety_filters.shield.ControlAffineModel`
without importing safety_filters. Its methods are the filter's hot path: they check dtypes
and shapes but not values, so a bad estimate reaches the filter, which answers it with a
reported fallback (NaN in gives NaN out; L <= 0 gives NaN rows in ``f``, ``g`` and the Lie
derivatives). Use :mod:`lf_env.dynamics` and :mod:`lf_env.safe_set` to check values.
"""

from __future__ import annotations

import numpy as np

from lf_env import checks as check
from lf_env import dynamics, paper, safe_set
from lf_env.config import RobotLimits, SafeSetConfig, WorldConfig

__all__ = ["LeaderFollowerModel", "ProvidesControlAffineModel"]


def _nan_where_not_states(x: np.ndarray, out: np.ndarray, core: int) -> np.ndarray:
    """``out`` (``core`` axes of its own) with NaN in the rows whose state has L <= 0.

    One reduction when every L > 0 (the filter's every step); the rest only otherwise.
    """
    dist = x[..., 0]
    if dist.size and not dist.min() > 0.0:
        bad = ~(dist > 0.0)  # NaN rows are NaN already
        out = np.where(bad.reshape(bad.shape + (1,) * core), np.nan, out)
    return out


class LeaderFollowerModel:
    """Relative kinematics, barriers and the follower's control box.

    Args:
        camera_offset_m: Camera offset d > 0, m.
        safe_set_config: Limits of the perception-safe set.
        limits: The follower's control box U.
        paper_phi_row: Use the paper's (incorrect) third row of g; only for comparison.

    Raises:
        ValueError: an offset that is not a finite number > 0, or arguments of the wrong
            type.
    """

    state_dim = 3
    control_dim = 2
    barrier_names = safe_set.BARRIER_NAMES
    #: The CBF gain gamma the shield uses when it is given none (the paper's).
    default_cbf_gain = paper.CBF_GAIN

    def __init__(
        self,
        camera_offset_m: float = paper.CAMERA_OFFSET_M,
        safe_set_config: SafeSetConfig | None = None,
        limits: RobotLimits | None = None,
        *,
        paper_phi_row: bool = False,
    ) -> None:
        self.camera_offset_m = check.positive_real("camera_offset_m", camera_offset_m)
        self.safe_set = SafeSetConfig() if safe_set_config is None else safe_set_config
        check.instance_of("safe_set_config", self.safe_set, SafeSetConfig)
        self.limits = RobotLimits() if limits is None else limits
        check.instance_of("limits", self.limits, RobotLimits)
        self.paper_phi_row = check.flag("paper_phi_row", paper_phi_row)
        self.lipschitz = safe_set.lipschitz_constants()
        self.u_min = np.asarray(self.limits.lower, dtype=float)
        self.u_max = np.asarray(self.limits.upper, dtype=float)

    @classmethod
    def from_config(cls, config: WorldConfig, **kwargs) -> LeaderFollowerModel:
        """The model of a world configuration's followers."""
        check.instance_of("config", config, WorldConfig)
        return cls(config.camera.offset_m, config.safe_set, config.follower_limits, **kwargs)

    def f(self, x: np.ndarray, u_lead: np.ndarray) -> np.ndarray:
        """Drift ``[..., 3]`` for states ``[..., 3]`` and predecessor controls ``[..., 2]``
        (NaN rows where L <= 0)."""
        x, u_lead = check.batch(
            ("x", x, check.state), ("u_lead", u_lead, check.control), values=False
        )
        return _nan_where_not_states(x, dynamics.f(x, u_lead, check_values=False), 1)

    def g(self, x: np.ndarray) -> np.ndarray:
        """Input matrix ``[..., 3, 2]`` for states ``[..., 3]`` (NaN where L <= 0)."""
        x = check.state("x", x, values=False)
        gx = dynamics.g(x, self.camera_offset_m, self.paper_phi_row, check_values=False)
        return _nan_where_not_states(x, gx, 2)

    def barriers(self, x: np.ndarray) -> np.ndarray:
        """Barrier values ``[..., 4]`` for states ``[..., 3]`` (phi wrapped)."""
        return safe_set.barriers(x, self.safe_set, check_values=False)

    def barrier_jacobian(self, x: np.ndarray) -> np.ndarray:
        """Barrier gradients ``[..., 4, 3]`` (read-only view) for states ``[..., 3]``."""
        return safe_set.barrier_gradients(x, check_values=False)

    def lie_derivatives(self, x: np.ndarray, u_lead: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Analytic L_f h ``[..., 4]`` and L_g h ``[..., 4, 2]`` (the shield's fast path).

        The barriers are +-L and +-phi, so their Lie derivatives are +-rows 0 and 2 of f and g.
        Rows whose state has L <= 0 are NaN.
        """
        x, u_lead = check.batch(
            ("x", x, check.state), ("u_lead", u_lead, check.control), values=False
        )
        fx = dynamics.f(x, u_lead, check_values=False)
        gx = dynamics.g(x, self.camera_offset_m, self.paper_phi_row, check_values=False)
        lf = np.empty(fx.shape[:-1] + (4,))
        lf[..., 0::2] = fx[..., 0::2]  # [L_dot, phi_dot]
        np.negative(fx[..., 0::2], out=lf[..., 1::2])
        lg = np.empty(fx.shape[:-1] + (4, 2))  # batched like fx
        lg[..., 0::2, :] = gx[..., 0::2, :]
        np.negative(lg[..., 0::2, :], out=lg[..., 1::2, :])
        return _nan_where_not_states(x, lf, 1), _nan_where_not_states(x, lg, 2)


class ProvidesControlAffineModel:
    """Mixin of the environments: the documented attributes that safety-filter wrappers read,
    ``control_affine_model`` (the followers' model of the env's ``config``) and
    ``risk_thresholds`` (the thresholds of its true risk groups)."""

    config: WorldConfig

    @property
    def control_affine_model(self) -> LeaderFollowerModel:
        """The follower's model for safety filters (f, g, barriers, box)."""
        return LeaderFollowerModel.from_config(self.config)

    @property
    def risk_thresholds(self) -> tuple[float, ...]:
        """The Mondrian thresholds tau of the env's risk groups (``config.risk_thresholds``,
        what ``info["risk_group"]`` is labelled with); a safety-filter wrapper checks its
        calibration's thresholds against them."""
        return tuple(self.config.risk_thresholds)
