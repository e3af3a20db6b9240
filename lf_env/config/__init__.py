"""Configuration of the leader-follower world as frozen, validated dataclasses.

Each class checks its values in ``__post_init__`` (ValueError saying what was received and
what is allowed); defaults are the paper's where it gives them (:mod:`lf_env.paper`).
:func:`override` applies ``"part.field"`` overrides; :data:`SENSOR_PRESETS` names the
surrogate's fitted error models; :func:`world_fingerprint` names a world as JSON data.
"""

from __future__ import annotations

from lf_env.config.camera import CameraConfig, SafeSetConfig
from lf_env.config.faults import FaultConfig
from lf_env.config.fingerprint import FINGERPRINT_PARTS, world_fingerprint
from lf_env.config.robot import ControllerGains, RobotLimits
from lf_env.config.scenario import ScenarioConfig, Segment
from lf_env.config.sensor import (
    SENSOR_PRESET_PROVENANCE,
    SENSOR_PRESETS,
    SENSOR_PRESETS_FILE,
    SensorConfig,
)
from lf_env.config.timing import TimingConfig
from lf_env.config.world import WorldConfig, override

__all__ = [
    "CameraConfig",
    "ControllerGains",
    "FINGERPRINT_PARTS",
    "FaultConfig",
    "RobotLimits",
    "SafeSetConfig",
    "ScenarioConfig",
    "SensorConfig",
    "SENSOR_PRESETS_FILE",
    "SENSOR_PRESETS",
    "SENSOR_PRESET_PROVENANCE",
    "Segment",
    "TimingConfig",
    "WorldConfig",
    "override",
    "world_fingerprint",
]
