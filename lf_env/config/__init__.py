"""Configuration of the leader-follower world as frozen, validated dataclasses.

Every class checks its values in ``__post_init__`` and raises :class:`ValueError`
saying what was received and what is allowed. Defaults are the paper's where it gives them
(:mod:`lf_env.paper`: camera offset d = 0.254 m, D_min = 0.3 m, D_max = 3.0 m,
2 psi_max = 1.52 rad, K_L = 3.0, K_alpha = 1.85, 21 bearing classes, tau = (0.1, 0.45));
control at 20 Hz is lf-env's. :func:`override` applies ``"part.field"`` overrides, and
:data:`SENSOR_PRESETS` names the surrogate's fitted error models. One module per part of
the world (camera and safe set, robot, scenario, sensor, timing, faults, the whole world).
"""

from __future__ import annotations

from lf_env.config.camera import CameraConfig, SafeSetConfig
from lf_env.config.faults import FaultConfig
from lf_env.config.robot import ControllerGains, RobotLimits
from lf_env.config.scenario import ScenarioConfig, Segment
from lf_env.config.sensor import SENSOR_PRESETS, SensorConfig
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
    "SENSOR_PRESETS",
    "Segment",
    "TimingConfig",
    "WorldConfig",
    "override",
]
