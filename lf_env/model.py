"""The leader-follower model as the control-affine system a safety filter works with.

:class:`LeaderFollowerModel` satisfies the small protocol of
:class:`safety_filters.shield.ControlAffineModel` (``f``, ``g``, ``barriers``,
``barrier_jacobian``, ``lipschitz``, ``u_min``, ``u_max``) without importing
safety_filters: the filter knows nothing of this environment beyond that protocol.
"""

from __future__ import annotations

import numpy as np

from lf_env import dynamics, safe_set
from lf_env.config import RobotLimits, SafeSetConfig, WorldConfig

__all__ = ["LeaderFollowerModel", "ProvidesControlAffineModel"]


class LeaderFollowerModel:
    """Relative kinematics, barriers and the follower's control box.

    Args:
        camera_offset_m: Camera offset d, m.
        safe_set: Limits of the perception-safe set.
        limits: The follower's control box U.
        paper_phi_row: Use the paper's (incorrect) third row of g; only for comparison.
    """

    state_dim = 3
    control_dim = 2
    barrier_names = safe_set.BARRIER_NAMES

    def __init__(
        self,
        camera_offset_m: float = 0.254,
        safe_set_config: SafeSetConfig | None = None,
        limits: RobotLimits | None = None,
        *,
        paper_phi_row: bool = False,
    ) -> None:
        self.camera_offset_m = float(camera_offset_m)
        self.safe_set = safe_set_config or SafeSetConfig()
        self.limits = limits or RobotLimits()
        self.paper_phi_row = paper_phi_row
        self.lipschitz = safe_set.lipschitz_constants()
        self.u_min = np.asarray(self.limits.lower, dtype=float)
        self.u_max = np.asarray(self.limits.upper, dtype=float)

    @classmethod
    def from_config(cls, config: WorldConfig, **kwargs) -> LeaderFollowerModel:
        """The model of a world configuration's followers."""
        return cls(config.camera.offset_m, config.safe_set, config.follower_limits, **kwargs)

    def f(self, x: np.ndarray, u_lead: np.ndarray) -> np.ndarray:
        """Drift ``[..., 3]`` for states ``[..., 3]`` and predecessor controls ``[..., 2]``."""
        return dynamics.f(x, u_lead)

    def g(self, x: np.ndarray) -> np.ndarray:
        """Input matrix ``[..., 3, 2]``."""
        return dynamics.g(x, self.camera_offset_m, paper_phi_row=self.paper_phi_row)

    def barriers(self, x: np.ndarray) -> np.ndarray:
        """Barrier values ``[..., 4]``."""
        return safe_set.barriers(x, self.safe_set)

    def barrier_jacobian(self, x: np.ndarray) -> np.ndarray:
        """Barrier gradients ``[..., 4, 3]``."""
        return safe_set.barrier_gradients(x)

    def lie_derivatives(self, x: np.ndarray, u_lead: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Analytic L_f h ``[B, 4]`` and L_g h ``[B, 4, 2]`` (the shield's fast path).

        The barriers are +-L and +-phi, so their Lie derivatives are +-rows 0 and 2 of f and g.
        """
        fx = self.f(x, u_lead)
        gx = self.g(x)
        lf = np.empty(fx.shape[:-1] + (4,))
        lf[..., 0] = fx[..., 0]
        np.negative(fx[..., 0], out=lf[..., 1])
        lf[..., 2] = fx[..., 2]
        np.negative(fx[..., 2], out=lf[..., 3])
        lg = np.empty(gx.shape[:-2] + (4, gx.shape[-1]))
        lg[..., 0, :] = gx[..., 0, :]
        np.negative(gx[..., 0, :], out=lg[..., 1, :])
        lg[..., 2, :] = gx[..., 2, :]
        np.negative(gx[..., 2, :], out=lg[..., 3, :])
        return lf, lg


class ProvidesControlAffineModel:
    """Mixin of the environments: the documented ``control_affine_model`` attribute that
    safety-filter wrappers read (the followers' model of the env's ``config``)."""

    config: WorldConfig

    @property
    def control_affine_model(self) -> LeaderFollowerModel:
        """The follower's model for safety filters (f, g, barriers, box)."""
        return LeaderFollowerModel.from_config(self.config)
