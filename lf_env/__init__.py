"""lf_env: the leader-follower world (pure math core, batched world, Gymnasium/PettingZoo faces).

``import lf_env`` registers ``LeaderFollower-v0`` with Gymnasium, so
``gym.make("lf_env:LeaderFollower-v0")`` works. It imports neither torch nor cvxpy.
"""

from __future__ import annotations

from importlib.metadata import PackageNotFoundError
from importlib.metadata import version as _version

from lf_env import paper
from lf_env.config import (
    CameraConfig,
    ControllerGains,
    FaultConfig,
    RobotLimits,
    SafeSetConfig,
    ScenarioConfig,
    Segment,
    SensorConfig,
    TimingConfig,
    WorldConfig,
)
from lf_env.controllers import FormationController
from lf_env.core import World
from lf_env.model import LeaderFollowerModel
from lf_env.registration import ENV_IDS, register_envs
from lf_env.views import ResetNeeded

register_envs()

from lf_env import leader_follower_v0  # noqa: E402

try:
    __version__ = _version("lf-env")
except PackageNotFoundError:  # the source tree, not installed
    __version__ = "0+unknown"

__all__ = [
    "CameraConfig",
    "ControllerGains",
    "ENV_IDS",
    "FaultConfig",
    "FormationController",
    "LeaderFollowerModel",
    "ResetNeeded",
    "RobotLimits",
    "SafeSetConfig",
    "ScenarioConfig",
    "Segment",
    "SensorConfig",
    "TimingConfig",
    "World",
    "WorldConfig",
    "leader_follower_v0",
    "paper",
]
