"""The camera world: a pybullet scene rendered from each follower's RGB-D camera.

This subpackage is the only place in lf_env that imports pybullet. Its bodies follow the
batched core's poses (kinematic), so the camera world shares the batched core's dynamics,
scenarios and seeds; it adds the rendered images and nothing else.

* :class:`LeaderFollowerCameraEnv` (Gymnasium, ``LeaderFollowerCamera-v0``);
* :class:`CameraParallelEnv` (PettingZoo parallel API);
* :class:`CameraRig`, :class:`Scene`, :class:`RGBDSensor`, :class:`CameraModel`: the parts
  (:mod:`lf_env.bullet.robots` the ROSbot 2 PRO and Jackal bodies,
  :mod:`lf_env.bullet.surroundings` the track and its surroundings,
  :mod:`lf_env.bullet.textures` their procedural textures);
* :class:`RenderConfig` (with :class:`SceneConfig`, :class:`DepthNoiseConfig`,
  :class:`ImageNoiseConfig`): how it looks (``SceneConfig.style``: ``"realistic"`` or
  ``"primitive"``) and how the sensor degrades the images.
"""

from __future__ import annotations

from lf_env.bullet.camera import CameraModel
from lf_env.bullet.config import (
    ROBOT_TYPES,
    SCENE_STYLES,
    DepthNoiseConfig,
    ImageNoiseConfig,
    RenderConfig,
    SceneConfig,
)
from lf_env.bullet.env import CAMERA_OBS_KEYS, LeaderFollowerCameraEnv, camera_observation_space
from lf_env.bullet.noise import Appearance, degrade_depth, degrade_rgb, sample_appearance
from lf_env.bullet.parallel import CameraParallelEnv
from lf_env.bullet.rig import CameraRig
from lf_env.bullet.scene import Scene, display_available
from lf_env.bullet.sensor import Frame, RGBDSensor

__all__ = [
    "CAMERA_OBS_KEYS",
    "ROBOT_TYPES",
    "SCENE_STYLES",
    "Appearance",
    "CameraModel",
    "CameraParallelEnv",
    "CameraRig",
    "DepthNoiseConfig",
    "Frame",
    "ImageNoiseConfig",
    "LeaderFollowerCameraEnv",
    "RGBDSensor",
    "RenderConfig",
    "Scene",
    "SceneConfig",
    "camera_observation_space",
    "degrade_depth",
    "degrade_rgb",
    "display_available",
    "sample_appearance",
]
