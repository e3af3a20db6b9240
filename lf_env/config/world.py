"""The whole world's configuration and :func:`override`, its ``"part.field"`` overrides."""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

from lf_env import checks as check
from lf_env import paper
from lf_env.config.camera import CameraConfig, SafeSetConfig
from lf_env.config.faults import FaultConfig
from lf_env.config.robot import ControllerGains, RobotLimits
from lf_env.config.scenario import ScenarioConfig
from lf_env.config.sensor import SENSOR_PRESETS, SensorConfig
from lf_env.config.timing import TimingConfig

__all__ = ["WorldConfig", "override"]


@dataclass(frozen=True)
class WorldConfig:
    """Everything that defines a batched leader-follower world.

    Attributes:
        num_followers: Followers in the chain (follower i sees i-1, follower 1 the leader).
        dt_s: Control period in seconds (20 Hz by default).
        horizon_s: Episode length in seconds (truncation); ``None`` = the scenario script's
            duration at nominal speed (one lap of the oval by default).
        risk_thresholds: Mondrian thresholds tau on h(x) used to label the true risk group
            in ``info`` (the calibration has its own; these only label).
        terminate_on_violation: End the episode when the true state leaves the safe set.
        camera, safe_set, follower_limits, leader_limits, gains, scenario, sensor, timing,
            faults: parts (``timing``: the estimate's frame rate and latency,
            :class:`TimingConfig`; ``faults``: injected perception faults,
            :class:`FaultConfig`).
    """

    num_followers: int = 1
    dt_s: float = 0.05
    horizon_s: float | None = None
    risk_thresholds: tuple[float, ...] = paper.RISK_THRESHOLDS
    terminate_on_violation: bool = True
    camera: CameraConfig = field(default_factory=CameraConfig)
    safe_set: SafeSetConfig = field(default_factory=SafeSetConfig)
    follower_limits: RobotLimits = field(default_factory=RobotLimits)
    leader_limits: RobotLimits = field(
        default_factory=lambda: RobotLimits(v_min_mps=-0.5, v_max_mps=1.5, omega_max_radps=2.0)
    )
    gains: ControllerGains = field(default_factory=ControllerGains)
    scenario: ScenarioConfig = field(default_factory=ScenarioConfig)
    sensor: SensorConfig = field(default_factory=SensorConfig)
    timing: TimingConfig = field(default_factory=TimingConfig)
    faults: FaultConfig = field(default_factory=FaultConfig)

    def __post_init__(self) -> None:
        check.int_at_least("num_followers", self.num_followers, 1)
        check.positive("dt_s", self.dt_s)
        if self.horizon_s is not None:
            check.positive("horizon_s", self.horizon_s)
        if self.horizon_s is not None and self.horizon_s < self.dt_s:
            raise ValueError(
                f"horizon_s must be >= dt_s, got horizon_s={self.horizon_s!r}, dt_s={self.dt_s!r}"
            )
        taus = self.risk_thresholds
        if not isinstance(taus, tuple) or any(
            not isinstance(t, (int, float)) or not math.isfinite(t) for t in taus
        ):
            raise ValueError(f"risk_thresholds must be a tuple of finite numbers, got {taus!r}")
        if any(b <= a for a, b in zip(taus, taus[1:], strict=False)):
            raise ValueError(f"risk_thresholds must be strictly increasing, got {taus!r}")
        if abs(self.camera.fov_rad / 2 - self.safe_set.psi_max_rad) > 1e-9:
            raise ValueError(
                "safe_set.psi_max_rad must be half of camera.fov_rad, got "
                f"psi_max_rad={self.safe_set.psi_max_rad!r}, fov_rad={self.camera.fov_rad!r}"
            )
        parts = {
            "camera": CameraConfig, "safe_set": SafeSetConfig, "follower_limits": RobotLimits,
            "leader_limits": RobotLimits, "gains": ControllerGains, "scenario": ScenarioConfig,
            "sensor": SensorConfig, "timing": TimingConfig, "faults": FaultConfig,
        }  # fmt: skip
        for name, expected in parts.items():
            if not isinstance(getattr(self, name), expected):
                raise ValueError(
                    f"{name} must be a {expected.__name__}, got {getattr(self, name)!r}"
                )


def override(config, overrides: dict):
    """A configuration with ``{"part.field": value}`` (or ``{"field": value}``) overrides.

    Works for any configuration dataclass (``WorldConfig``, the camera world's
    ``RenderConfig``, ...). On a ``WorldConfig``, a ``sensor`` given a string names a
    preset: ``{"sensor": "paper"}`` is ``SENSOR_PRESETS["paper"]``. Overrides apply in order,
    so a preset can be refined by later field overrides (``{"sensor": "paper",
    "sensor.correlation": 0.5}``).

    Raises:
        ValueError: an unknown part, field or preset (the message lists the valid ones), or
            a value the part rejects.
    """
    from dataclasses import fields, is_dataclass

    if not isinstance(overrides, dict):
        raise ValueError(f"overrides must be a dict of 'part.field' -> value, got {overrides!r}")
    kind = type(config).__name__
    for key, value in overrides.items():
        if not isinstance(key, str) or not key:
            raise ValueError(f"override keys must be 'part.field' strings, got {key!r}")
        path = key.split(".")
        names = {f.name for f in fields(config)}
        if path[0] not in names:
            raise ValueError(
                f"unknown {kind} field {path[0]!r} in {key!r}; expected one of {sorted(names)}"
            )
        part = getattr(config, path[0])
        if len(path) == 1:
            if isinstance(config, WorldConfig) and path[0] == "sensor" and isinstance(value, str):
                if value not in SENSOR_PRESETS:
                    raise ValueError(
                        f"unknown sensor preset {value!r}; expected one of {sorted(SENSOR_PRESETS)}"
                    )
                value = SENSOR_PRESETS[value]
            config = replace(config, **{path[0]: value})
        elif len(path) == 2 and is_dataclass(part):
            sub = {f.name for f in fields(part)}
            if path[1] not in sub:
                raise ValueError(
                    f"{path[0]} has no field {path[1]!r}; expected one of {sorted(sub)}"
                )
            config = replace(config, **{path[0]: replace(part, **{path[1]: value})})
        else:
            raise ValueError(f"override keys are 'part.field' or 'field', got {key!r}")
    return config
