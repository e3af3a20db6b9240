"""The leader's script: its segments, the oval track and the randomised initial states."""

from __future__ import annotations

from dataclasses import dataclass

from lf_env import checks as check

__all__ = ["ScenarioConfig", "Segment"]


@dataclass(frozen=True)
class Segment:
    """One piece of the leader's script and the followers' formation setpoint during it.

    Attributes:
        duration_s: How long the segment lasts, seconds (> 0).
        v_mps: Leader forward speed, m/s.
        omega_radps: Leader yaw rate, rad/s (v / R on an arc of radius R).
        l_d_m: Formation setpoint L_d, metres.
        alpha_d_rad: Formation setpoint alpha_d, rad. In steady straight-line motion the
            follower bearing settles at phi = -alpha_d, so |alpha_d| >= psi_max puts the
            leader at or beyond the FOV edge.
        regime: Label of the intended perception-risk regime ("low", "medium", "high").
    """

    duration_s: float
    v_mps: float
    omega_radps: float
    l_d_m: float
    alpha_d_rad: float
    regime: str = "low"

    def __post_init__(self) -> None:
        check.positive("duration_s", self.duration_s)
        check.finite("v_mps", self.v_mps)
        check.finite("omega_radps", self.omega_radps)
        check.positive("l_d_m", self.l_d_m)
        check.finite("alpha_d_rad", self.alpha_d_rad)
        if self.regime not in ("low", "medium", "high"):
            raise ValueError(f"regime must be 'low', 'medium' or 'high', got {self.regime!r}")


@dataclass(frozen=True)
class ScenarioConfig:
    """The oval race track, the leader's script on it and the randomised initial states.

    The track is two straights of ``straight_m`` joined by half circles of ``radius_m``,
    driven counter-clockwise. The default script runs four segments: a low-risk straight
    (alpha_d = 0), a medium-risk sustained turn, a high-risk straight with the setpoint
    beyond the FOV edge (so the safe set binds), and a turn back to low risk.

    Attributes:
        straight_m: Length of each straight, metres.
        radius_m: Radius of the half circles, metres.
        speed_mps: Nominal leader speed, m/s.
        speed_jitter: Per-episode relative leader speed randomisation (uniform +-).
        l_d_m: Formation distance setpoint, metres.
        alpha_d_turn_rad: alpha_d during the medium-risk turn.
        alpha_d_high_rad: alpha_d during the high-risk straight (|.| >= psi_max to bind).
        init_l_range_m: Range of the initial distance L(0).
        init_alpha_range_rad: Range of alpha(0).
        init_phi_range_rad: Range of phi(0).
        segments: Explicit script; ``None`` builds the default oval script from the fields
            above (see :func:`lf_env.scenarios.oval_segments`).
    """

    straight_m: float = 8.0
    radius_m: float = 3.0
    speed_mps: float = 0.6
    speed_jitter: float = 0.1
    l_d_m: float = 1.5
    alpha_d_turn_rad: float = 0.0
    alpha_d_high_rad: float = 0.9
    init_l_range_m: tuple[float, float] = (1.2, 1.8)
    init_alpha_range_rad: tuple[float, float] = (-0.15, 0.15)
    init_phi_range_rad: tuple[float, float] = (-0.15, 0.15)
    segments: tuple[Segment, ...] | None = None

    def __post_init__(self) -> None:
        check.positive("straight_m", self.straight_m)
        check.positive("radius_m", self.radius_m)
        check.positive("speed_mps", self.speed_mps)
        check.non_negative("speed_jitter", self.speed_jitter)
        if self.speed_jitter >= 1:
            raise ValueError(f"speed_jitter must be in [0, 1), got {self.speed_jitter!r}")
        check.positive("l_d_m", self.l_d_m)
        check.finite("alpha_d_turn_rad", self.alpha_d_turn_rad)
        check.finite("alpha_d_high_rad", self.alpha_d_high_rad)
        for name in ("init_l_range_m", "init_alpha_range_rad", "init_phi_range_rad"):
            lo, hi = check.pair(name, getattr(self, name))
            if lo > hi:
                raise ValueError(f"{name} must be (low, high) with low <= high, got {(lo, hi)!r}")
        if self.init_l_range_m[0] <= 0:
            raise ValueError(f"init_l_range_m must be positive, got {self.init_l_range_m!r}")
        if self.segments is not None:
            if len(self.segments) == 0 or not all(isinstance(s, Segment) for s in self.segments):
                raise ValueError(
                    f"segments must be a non-empty tuple of Segment, got {self.segments!r}"
                )
