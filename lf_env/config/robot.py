"""The robots' control box and acceleration limits, and the formation controller's gains."""

from __future__ import annotations

import math
from dataclasses import dataclass

from lf_env import checks as check
from lf_env import paper

__all__ = ["ControllerGains", "RobotLimits"]


@dataclass(frozen=True)
class RobotLimits:
    """Box limits U on a unicycle's control u = [v, omega], and how fast it can change.

    The box is what the safety filter's QP knows (the paper's plain control box). The
    acceleration limits model the robot's velocity controller: the applied control moves
    toward the command by at most ``limit * dt_s`` per step and component; the robot is at
    rest after a reset. Stock values of the paper's robots: docs/estimation.md.

    Attributes:
        v_min_mps: Lowest forward speed, m/s.
        v_max_mps: Highest forward speed, m/s.
        omega_max_radps: Largest absolute yaw rate, rad/s (the box is symmetric in omega).
        accel_max_mps2: Largest |dv/dt|, m/s^2; ``None`` (default): instant response.
        yaw_accel_max_radps2: Largest |domega/dt|, rad/s^2; ``None`` (default): instant.
    """

    v_min_mps: float = -0.5
    v_max_mps: float = 2.0
    omega_max_radps: float = 2.5
    accel_max_mps2: float | None = None
    yaw_accel_max_radps2: float | None = None

    def __post_init__(self) -> None:
        check.finite("v_min_mps", self.v_min_mps)
        check.finite("v_max_mps", self.v_max_mps)
        if self.v_min_mps >= self.v_max_mps:
            raise ValueError(
                f"v_min_mps must be < v_max_mps, got {self.v_min_mps!r} >= {self.v_max_mps!r}"
            )
        check.positive("omega_max_radps", self.omega_max_radps)
        for name in ("accel_max_mps2", "yaw_accel_max_radps2"):
            value = getattr(self, name)
            if value is not None:
                check.positive_or_none(name, value)

    @property
    def lower(self) -> tuple[float, float]:
        """Lower corner of the box, ``(v_min, -omega_max)``."""
        return (self.v_min_mps, -self.omega_max_radps)

    @property
    def upper(self) -> tuple[float, float]:
        """Upper corner of the box, ``(v_max, omega_max)``."""
        return (self.v_max_mps, self.omega_max_radps)

    @property
    def rate_limited(self) -> bool:
        """Whether either acceleration limit is set."""
        return self.accel_max_mps2 is not None or self.yaw_accel_max_radps2 is not None

    def max_change(self, dt_s: float) -> tuple[float, float]:
        """Largest change of ``(v, omega)`` in one step of ``dt_s`` (``inf`` where unlimited)."""
        lim = (self.accel_max_mps2, self.yaw_accel_max_radps2)
        return tuple(math.inf if a is None else a * dt_s for a in lim)  # type: ignore[return-value]


@dataclass(frozen=True)
class ControllerGains:
    """Gains of the feedback-linearising formation controller (eq:controller).

    Attributes:
        k_l: Distance gain K_L (> 0).
        k_alpha: Leader-bearing gain K_alpha (> 0).
    """

    k_l: float = paper.K_L
    k_alpha: float = paper.K_ALPHA

    def __post_init__(self) -> None:
        check.positive("k_l", self.k_l)
        check.positive("k_alpha", self.k_alpha)
