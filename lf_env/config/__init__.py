"""Configuration of the leader-follower world as frozen, validated dataclasses.

Every class checks its values in ``__post_init__`` and raises :class:`ValueError`
saying what was received and what is allowed. Defaults are the paper's where it gives them
(:mod:`lf_env.paper`: camera offset d = 0.254 m, D_min = 0.3 m, D_max = 3.0 m,
2 psi_max = 1.52 rad, K_L = 3.0, K_alpha = 1.85, 21 bearing classes, tau = (0.1, 0.45));
control at 20 Hz is lf-env's. :func:`override` applies ``"part.field"`` overrides, and
:data:`SENSOR_PRESETS` names the surrogate's fitted error models.

Modules, one part each: :mod:`~lf_env.config.camera` (the camera and the safe set),
:mod:`~lf_env.config.robot` (control box, acceleration limits, controller gains),
:mod:`~lf_env.config.scenario` (the leader's script), :mod:`~lf_env.config.sensor` (the
surrogate's error model and presets), :mod:`~lf_env.config.timing` (frame rate, latency),
:mod:`~lf_env.config.faults` (injected faults), :mod:`~lf_env.config.world` (the whole
world and :func:`override`).
"""

from __future__ import annotations

from dataclasses import replace

from lf_env.config.camera import CameraConfig, SafeSetConfig
from lf_env.config.faults import FaultConfig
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
    "replace",
]
