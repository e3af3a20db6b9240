"""When an estimate was measured: the camera's frame rate and the pipeline's latency."""

from __future__ import annotations

import math
from dataclasses import dataclass

from lf_env.checks import positive_or_none as _positive_or_none

__all__ = ["TimingConfig"]


@dataclass(frozen=True)
class TimingConfig:
    """When the estimate was measured: the camera's frame rate and the pipeline's latency.

    A real camera stack hands the controller an estimate some time after its frame was
    exposed (exposure, transfer, inference and transport: 50-150 ms is common), and takes
    frames at the camera's rate, not the controller's. lf_env models both
    (:mod:`lf_env.estimation`):

    * **Frames** are taken at ``frame_rate_hz`` (``None``: at every control step). The
      world exists only at control instants, so a frame is taken at the first control step
      at or after each tick ``k / frame_rate_hz`` of the camera clock (frame times jitter
      by up to ``dt_s``); a rate at or above the control rate gives a frame every step.
    * **Latency**: the estimate available at step t comes from the latest frame taken at or
      before ``t * dt_s - latency_s``. As frames lie on control steps, a latency that is
      not a multiple of ``dt_s`` acts as ``ceil(latency_s / dt_s)`` steps (rounded UP, to
      within 1e-9 of a step: an estimate is never fresher than the latency allows; 0.1 s
      at 20 Hz is exactly 2 steps, 0.07 s is 2 steps too).
    * Everything in one estimate comes from one frame: the camera's L_hat and phi_hat,
      and the IMU heading and the predecessor's broadcast heading alpha_hat is built from.
    * Before the first frame is old enough (the first ``ceil(latency_s / dt_s)`` steps of
      an episode) the estimate is frame 0's: the robots stand still at their initial
      poses before an episode starts, so an earlier frame would show the same scene.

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
            _positive_or_none("frame_rate_hz", self.frame_rate_hz)

    def delay_steps(self, dt_s: float) -> int:
        """The latency in control steps, ``ceil(latency_s / dt_s)`` (within 1e-9)."""
        return max(0, math.ceil(self.latency_s / dt_s - 1e-9))

    def every_step(self, dt_s: float) -> bool:
        """Whether a frame is taken at every control step."""
        return self.frame_rate_hz is None or self.frame_rate_hz * dt_s >= 1.0 - 1e-9
