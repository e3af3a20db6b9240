"""When an estimate was measured: the camera's frame rate and the pipeline's latency."""

from __future__ import annotations

import math
from dataclasses import dataclass

from lf_env import checks as check

__all__ = ["TimingConfig"]


@dataclass(frozen=True)
class TimingConfig:
    """When the estimate was measured: the camera's frame rate and the pipeline's latency.

    Frames are taken at the first control step at or after each camera tick; a latency
    acts as ``ceil(latency_s / dt_s)`` control steps, rounded up (docs/estimation.md and
    docs/conventions.md §10 give the rules).

    Attributes:
        latency_s: Delay from a frame's capture to its estimate's availability, s (>= 0).
        frame_rate_hz: Camera frame rate, Hz (> 0), or ``None`` for every control step.
    """

    latency_s: float = 0.0
    frame_rate_hz: float | None = None

    def __post_init__(self) -> None:
        if (
            not isinstance(self.latency_s, (int, float))
            or isinstance(self.latency_s, bool)
            or not math.isfinite(self.latency_s)
            or self.latency_s < 0
        ):
            raise ValueError(
                f"latency_s must be a finite number >= 0 (seconds), got {self.latency_s!r}"
            )
        if self.frame_rate_hz is not None:
            check.positive_or_none("frame_rate_hz", self.frame_rate_hz)

    def delay_steps(self, dt_s: float) -> int:
        """The latency in control steps, ``ceil(latency_s / dt_s)`` (within 1e-9)."""
        return max(0, math.ceil(self.latency_s / dt_s - 1e-9))

    def every_step(self, dt_s: float) -> bool:
        """Whether a frame is taken at every control step."""
        return self.frame_rate_hz is None or self.frame_rate_hz * dt_s >= 1.0 - 1e-9
