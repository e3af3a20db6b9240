"""The follower's camera and the perception-safe set its field of view bounds."""

from __future__ import annotations

import math
from dataclasses import dataclass

from lf_env import checks as check
from lf_env import paper

__all__ = ["CameraConfig", "SafeSetConfig"]


@dataclass(frozen=True)
class SafeSetConfig:
    """Perception-safe set C = {d_min <= L <= d_max, |phi| <= psi_max} (eq:fov-safe-set).

    Attributes:
        d_min_m: Minimum camera-to-leader distance D_min in metres.
        d_max_m: Maximum camera-to-leader distance D_max in metres.
        psi_max_rad: Half of the horizontal field of view, in (0, pi/2) rad.
    """

    d_min_m: float = paper.D_MIN_M
    d_max_m: float = paper.D_MAX_M
    psi_max_rad: float = paper.FOV_RAD / 2

    def __post_init__(self) -> None:
        check.positive("d_min_m", self.d_min_m)
        check.positive("d_max_m", self.d_max_m)
        if self.d_min_m >= self.d_max_m:
            raise ValueError(
                f"d_min_m must be < d_max_m, got d_min_m={self.d_min_m!r}, d_max_m={self.d_max_m!r}"
            )
        check.finite("psi_max_rad", self.psi_max_rad)
        if not 0.0 < self.psi_max_rad < math.pi / 2:
            raise ValueError(f"psi_max_rad must be in (0, pi/2), got {self.psi_max_rad!r}")


@dataclass(frozen=True)
class CameraConfig:
    """Onboard camera of a follower.

    Attributes:
        offset_m: Distance d of the camera ahead of the follower's centre, metres (> 0, the
            feedback-linearising controller needs d > 0).
        fov_rad: Horizontal field of view 2 psi_max in rad, in (0, pi).
        width_px: Image width in pixels (camera world).
        height_px: Image height in pixels (camera world).
        height_m: Mounting height above the ground, metres (camera world).
    """

    offset_m: float = paper.CAMERA_OFFSET_M
    fov_rad: float = paper.FOV_RAD
    width_px: int = 96
    height_px: int = 72
    height_m: float = 0.3

    def __post_init__(self) -> None:
        check.positive("offset_m", self.offset_m)
        check.finite("fov_rad", self.fov_rad)
        if not 0.0 < self.fov_rad < math.pi:
            raise ValueError(f"fov_rad must be in (0, pi), got {self.fov_rad!r}")
        for name in ("width_px", "height_px"):
            value = getattr(self, name)
            if not isinstance(value, int) or value < 8:
                raise ValueError(f"{name} must be an int >= 8, got {value!r}")
        check.positive("height_m", self.height_m)
