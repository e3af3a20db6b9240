"""The leader-follower model as the control-affine system a safety filter works with.

:class:`LeaderFollowerModel` satisfies :class:`safety_filters.shield.ControlAffineModel`
without importing safety_filters. Its methods are the filter's hot path: they check dtypes
and shapes but not values, so a bad estimate reaches the filter, which answers it with a
reported fallback (NaN in gives NaN out; L <= 0 gives NaN rows in ``f``, ``g`` and the Lie
derivatives). Use :mod:`lf_env.dynamics` and :mod:`lf_env.safe_set` to check values.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np

from lf_env import checks as check
from lf_env import dynamics, paper, safe_set
from lf_env.config import RobotLimits, SafeSetConfig, WorldConfig
from lf_env.jit import as_rows, jit

if TYPE_CHECKING:
    from lf_env.core import World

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


@jit
def _lie_rows(x, u_lead, d, omega_phi, d_min, d_max, psi, h, lf, lg) -> None:
    """L_f h ``[R, 4]`` and L_g h ``[R, 4, 2]`` of each row: the barriers are +-L and +-phi,
    so their Lie derivatives are +-rows 0 and 2 of f and g (NaN rows where L <= 0); and the
    barriers ``h [R, 4]`` (:func:`lf_env.safe_set.barrier_values`) unless h has no rows."""
    barriers = h.shape[0] > 0
    for i in range(lf.shape[0]):
        dist = x[i, 0]
        if barriers:
            h[i, 0], h[i, 1], h[i, 2], h[i, 3] = safe_set.barrier_values(
                dist, x[i, 2], d_min, d_max, psi
            )
        if not dist > 0.0:
            lf[i] = np.nan
            lg[i] = np.nan
            continue
        f_l, _, f_phi = dynamics.drift(dist, x[i, 1], u_lead[i, 0], u_lead[i, 1])
        g00, g01, _, _, g20, g21 = dynamics.input_matrix(dist, x[i, 2], d, omega_phi)
        lf[i, 0], lf[i, 1], lf[i, 2], lf[i, 3] = f_l, -f_l, f_phi, -f_phi
        lg[i, 0, 0], lg[i, 0, 1], lg[i, 1, 0], lg[i, 1, 1] = g00, g01, -g00, -g01
        lg[i, 2, 0], lg[i, 2, 1], lg[i, 3, 0], lg[i, 3, 1] = g20, g21, -g20, -g21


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
        """Analytic L_f h ``[..., 4]`` and L_g h ``[..., 4, 2]``.

        The barriers are +-L and +-phi, so their Lie derivatives are +-rows 0 and 2 of f and g.
        Rows whose state has L <= 0 are NaN.
        """
        return self._lie(x, u_lead, barriers=False)[1:]

    def barriers_and_lie_derivatives(
        self, x: np.ndarray, u_lead: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """:meth:`barriers` and :meth:`lie_derivatives` in one pass (the shield's fast path):
        ``(h [..., 4], L_f h [..., 4], L_g h [..., 4, 2])``, the leading axes of ``x`` and
        ``u_lead`` broadcast."""
        return self._lie(x, u_lead, barriers=True)

    def _lie(self, x, u_lead, barriers: bool):
        x, u_lead = check.batch(
            ("x", x, check.state), ("u_lead", u_lead, check.control), values=False
        )
        lead, (xr, ur) = as_rows(x, u_lead)
        n = xr.shape[0]
        h, lf, lg = np.empty((n if barriers else 0, 4)), np.empty((n, 4)), np.empty((n, 4, 2))
        cfg = self.safe_set
        _lie_rows(
            xr, ur, self.camera_offset_m, 0.0 if self.paper_phi_row else 1.0,
            float(cfg.d_min_m), float(cfg.d_max_m), float(cfg.psi_max_rad), h, lf, lg,
        )  # fmt: skip
        shaped = (lf.reshape(lead + (4,)), lg.reshape(lead + (4, 2)))
        return (h.reshape(lead + (4,)) if barriers else None, *shaped)


class ProvidesControlAffineModel:
    """Mixin of the environments: the documented attributes that safety-filter wrappers read,
    ``control_affine_model`` (the followers' model of the env's ``config``),
    ``risk_thresholds`` (the thresholds of its true risk groups) and ``world_fingerprint``
    (the world its estimates come from, of its ``world``)."""

    config: WorldConfig
    world: World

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

    @property
    def world_fingerprint(self) -> dict[str, Any]:
        """The fingerprint of the world the env's estimates come from
        (:func:`lf_env.config.world_fingerprint`: its configuration and estimator, a camera
        pipeline's provenance included), JSON data. A calibration fitted on this env's runs
        records it (``cp.fit(..., world=env.unwrapped.world_fingerprint)``) and a
        safety-filter wrapper checks a calibration's against it."""
        return self.world.world_fingerprint
