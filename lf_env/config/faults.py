"""Faults of the perception and communication stack that the world injects."""

from __future__ import annotations

import math
from dataclasses import dataclass

from lf_env import checks as check

__all__ = ["FaultConfig"]


def _start_prob(rate: float, mean: float) -> float:
    """Probability per step that a loss begins, for a long-run ``rate`` and mean length."""
    return rate / (mean * (1.0 - rate))


def _markov_rate(name: str, rate: float, mean_name: str, mean: float) -> None:
    """A two-state loss process: long-run ``rate`` in [0, 1), mean loss length >= 1."""
    check.finite(name, rate)
    if not 0.0 <= rate < 1.0:
        raise ValueError(f"{name} must be in [0, 1), got {rate!r}")
    check.finite(mean_name, mean)
    if mean < 1.0:
        raise ValueError(f"{mean_name} must be >= 1 (steps), got {mean!r}")
    start = _start_prob(rate, mean)
    if rate > 0 and start > 1.0:
        raise ValueError(
            f"{name}={rate!r} with {mean_name}={mean!r} needs a loss to begin with probability "
            f"{start:.3f} > 1 per step; lower the rate or lengthen the losses"
        )


@dataclass(frozen=True)
class FaultConfig:
    """Faults of the perception and communication stack, injected in the world.

    Every fault is off by default; docs/reliability.md ("The fault models") describes each
    (detection dropout and broadcast loss as two-state Markov chains, NaN measurements, IMU
    drift, broadcast delay) and what the safety filter does about it.

    Attributes:
        dropout_rate: Long-run fraction of frames whose detection is lost, in [0, 1).
        dropout_mean_frames: Mean length of a detection loss, frames (>= 1).
        nan_rate: Probability per frame of a NaN measurement, in [0, 1).
        imu_drift_radps: Magnitude of the IMU heading drift, rad/s (>= 0).
        broadcast_delay_s: Delay of the predecessor's broadcast, s (>= 0).
        broadcast_loss_rate: Long-run fraction of steps whose broadcast is lost, in [0, 1).
        broadcast_loss_mean_steps: Mean length of a broadcast loss, steps (>= 1).
    """

    dropout_rate: float = 0.0
    dropout_mean_frames: float = 1.0
    nan_rate: float = 0.0
    imu_drift_radps: float = 0.0
    broadcast_delay_s: float = 0.0
    broadcast_loss_rate: float = 0.0
    broadcast_loss_mean_steps: float = 1.0

    def __post_init__(self) -> None:
        _markov_rate("dropout_rate", self.dropout_rate, "dropout_mean_frames",
                     self.dropout_mean_frames)  # fmt: skip
        _markov_rate("broadcast_loss_rate", self.broadcast_loss_rate,
                     "broadcast_loss_mean_steps", self.broadcast_loss_mean_steps)  # fmt: skip
        check.finite("nan_rate", self.nan_rate)
        if not 0.0 <= self.nan_rate < 1.0:
            raise ValueError(f"nan_rate must be in [0, 1), got {self.nan_rate!r}")
        check.non_negative("imu_drift_radps", self.imu_drift_radps)
        check.non_negative("broadcast_delay_s", self.broadcast_delay_s)

    @property
    def dropout_start_prob(self) -> float:
        """Probability per frame that a detection loss begins (from the seen state)."""
        return _start_prob(self.dropout_rate, self.dropout_mean_frames)

    @property
    def broadcast_start_prob(self) -> float:
        """Probability per step that a broadcast loss begins."""
        return _start_prob(self.broadcast_loss_rate, self.broadcast_loss_mean_steps)

    def broadcast_delay_steps(self, dt_s: float) -> int:
        """The broadcast delay in control steps, ``ceil(delay / dt_s)`` (within 1e-9)."""
        return max(0, math.ceil(self.broadcast_delay_s / dt_s - 1e-9))

    @property
    def any(self) -> bool:
        """Whether any fault is on."""
        return bool(
            self.dropout_rate or self.nan_rate or self.imu_drift_radps
            or self.broadcast_delay_s or self.broadcast_loss_rate
        )  # fmt: skip
