"""Gymnasium camera environment: the follower sees the leader through a rendered RGB-D camera.

The dynamics, scenario, seeds, IMU and broadcast come from the batched core
(through :class:`lf_env.gym_env.LeaderFollowerEnv` with the ``"none"`` estimator); this
module only adds the rendered images. Perception is not part of this environment: it is
for users who bring their own. For the package's camera pipeline behind the usual
observation vector, use ``gym.make("lf_env:LeaderFollower-v0", estimator="camera")``.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from lf_env.bullet import scene
from lf_env.bullet.config import RenderConfig, check_camera_arguments
from lf_env.bullet.rig import CameraRig
from lf_env.bullet.sensor import Frame
from lf_env.config import WorldConfig
from lf_env.core import OBS_INDEX
from lf_env.gym_env import LeaderFollowerEnv, follower_observation_space
from lf_env.model import ProvidesControlAffineModel
from lf_env.views import require_reset

__all__ = [
    "CAMERA_OBS_KEYS",
    "CameraView",
    "LeaderFollowerCameraEnv",
    "RenderModesMetadata",
    "camera_observation_space",
    "render_modes",
]


def render_modes() -> list[str]:
    """Render modes of the camera envs on this machine now: ``"rgb_array"``, and ``"human"``
    (a pybullet GUI window) where a display exists (:func:`scene.display_available`)."""
    return ["rgb_array", "human"] if scene.display_available() else ["rgb_array"]


class RenderModesMetadata:
    """A camera env class's ``metadata``, made when it is read (by ``gym.make`` or a checker
    before the env exists) rather than at import: ``"human"`` is declared only where a window
    can open, so that checkers that try every declared mode pass on headless machines. Each
    env keeps the metadata of the moment it was made."""

    def __init__(self, **fixed: Any) -> None:
        self.fixed = fixed

    def __get__(self, obj: Any, owner: type) -> dict[str, Any]:
        return {"render_modes": render_modes(), **self.fixed}


#: Keys of a follower's camera observation (plus ``leader_mask`` when requested).
CAMERA_OBS_KEYS = ("rgb", "depth", "heading_imu", "heading_pred", "u_pred", "setpoint")
_VECTOR_KEYS = ("heading_imu", "heading_pred", "u_pred", "setpoint")


def camera_observation_space(
    config: WorldConfig, render: RenderConfig, with_mask: bool = False
) -> spaces.Dict:
    """The Dict space of one follower's camera observation.

    Args:
        config: World configuration (resolution, bounds of the vector fields).
        render: Camera world configuration (depth range).
        with_mask: Include ``leader_mask``.

    Returns:
        ``Dict(rgb, depth, heading_imu, heading_pred, u_pred, setpoint[, leader_mask])``.
    """
    h, w = config.camera.height_px, config.camera.width_px
    vec = follower_observation_space(config)
    items: dict[str, spaces.Space] = {
        "rgb": spaces.Box(0, 255, (h, w, 3), dtype=np.uint8),
        "depth": spaces.Box(0.0, render.depth.max_range_m, (h, w), dtype=np.float32),
    }
    for key in _VECTOR_KEYS:
        sl = OBS_INDEX[key]
        items[key] = spaces.Box(vec.low[sl], vec.high[sl], dtype=np.float32)
    if with_mask:
        items["leader_mask"] = spaces.Box(0, 1, (h, w), dtype=np.uint8)
    return spaces.Dict(items)


def camera_observation(vector: np.ndarray, frame: Frame, with_mask: bool) -> dict[str, np.ndarray]:
    """A follower's camera observation from its estimate-vector observation and its frame."""
    obs = {"rgb": frame.rgb, "depth": frame.depth}
    vector = np.asarray(vector, dtype=np.float32)
    for key in _VECTOR_KEYS:
        obs[key] = vector[OBS_INDEX[key]].copy()
    if with_mask:
        obs["leader_mask"] = frame.mask.astype(np.uint8)
    return obs


#: Info keys about an estimate: a raw camera env has none, so they are absent.
ESTIMATE_INFO_KEYS = (
    "x_hat",
    "estimate_valid",
    "steps_since_detection",
    "estimate_age_s",
    "frame_time_s",
)


def camera_info(info: dict[str, Any], rig: CameraRig, frame: Frame, with_mask: bool) -> dict:
    """Extend a follower info with the camera's data.

    The camera env has no estimate (perception is the user's), so the estimate's keys
    (:data:`ESTIMATE_INFO_KEYS`) are absent: a consumer that needs an estimate fails loudly.
    """
    out = {k: v for k, v in info.items() if k not in ESTIMATE_INFO_KEYS}
    cam = rig.camera
    out["camera_intrinsics"] = cam.intrinsics
    out["camera_extrinsics"] = cam.world_to_camera(info["pose"])
    out["camera_base_to_camera"] = cam.base_to_camera()
    if with_mask:
        out["leader_mask_bbox"] = mask_bbox(frame.mask)
    return out


def mask_bbox(mask: np.ndarray) -> np.ndarray:
    """Bounding box ``[4]`` = (u0, v0, u1, v1) of a boolean mask in continuous pixels.

    ``u1``/``v1`` are exclusive (one past the last pixel). All -1 when the mask is empty.
    """
    rows = np.flatnonzero(mask.any(axis=1))
    if rows.size == 0:
        return np.full(4, -1.0)
    cols = np.flatnonzero(mask.any(axis=0))
    return np.array([cols[0], rows[0], cols[-1] + 1, rows[-1] + 1], dtype=float)


class CameraView(ProvidesControlAffineModel):
    """What the camera envs share: their opening over a fast view (``_inner``, with no
    estimator), the rig, ``render()`` and ``close()``."""

    render_mode: str | None
    _poses: np.ndarray | None = None

    def _open(self, make_inner: Callable[[], Any], render_mode, render_config, with_mask) -> None:
        """The constructor opening: check the camera arguments, then build the fast view
        (``make_inner()``) and the rig."""
        check_camera_arguments(render_mode, render_config)
        self._inner = inner = make_inner()
        self.config = inner.config
        self.render_config = render_config or RenderConfig()
        self.render_mode = render_mode
        self.with_mask = bool(with_mask)
        self.metadata = type(self).metadata  # this machine's render modes, now
        self.rig = CameraRig(self.config, self.render_config, gui=render_mode == "human")
        self._poses = None

    @property
    def world(self):
        """The batched core (one world) this env renders."""
        return self._inner.world

    @property
    def camera(self):
        """The followers' (shared) :class:`~lf_env.bullet.camera.CameraModel`."""
        return self.rig.camera

    @property
    def info_keys(self) -> tuple[str, ...]:
        """The keys of a follower's info: the fast view's without the estimate's, and the
        camera's (so that a safety-filter wrapper refuses this env at construction)."""
        own = ("camera_intrinsics", "camera_extrinsics", "camera_base_to_camera")
        mask = ("leader_mask_bbox",) if self.with_mask else ()
        kept = tuple(k for k in self._inner.info_keys if k not in ESTIMATE_INFO_KEYS)
        return kept + own + mask

    def render(self):
        """The chase view behind follower 1 (``"rgb_array"``, 320 x 240 uint8); ``"human"``
        moves the GUI window's camera and returns None, as does ``render_mode=None``.

        Raises:
            lf_env.ResetNeeded: before the first ``reset()``.
        """
        require_reset(self._poses, "render")
        if self.render_mode is None:
            return None
        if self.render_mode == "human":
            self.rig.scene.follow_in_gui(self._poses[1])
            return None
        return self.rig.chase_view(self._poses)

    def close(self) -> None:
        self.rig.close()
        self._inner.close()


class LeaderFollowerCameraEnv(CameraView, gym.Env):
    """One follower keeps formation behind a scripted leader, seen through an RGB-D camera.

    ## Description

    The task, dynamics, scenario, rewards and episode ends of ``LeaderFollower-v0``
    (:class:`lf_env.gym_env.LeaderFollowerEnv`), with the perception estimate replaced by
    the raw sensor data: a pybullet scene (ground, oval track, a red ROSbot-size leader, a
    yellow Jackal-size follower) is posed from the batched core each step and rendered from
    the follower's camera (``offset_m`` ahead of its centre at ``height_m``, horizontal
    FOV ``fov_rad``) with pybullet's CPU tiny renderer. Both backends share dynamics,
    scenarios and seeds: the same seed gives the same trajectory under the same actions.

    ## Action Space

    ``Box(2,)`` float32 [v (m/s), omega (rad/s)], as ``LeaderFollower-v0``.

    ## Observation Space

    ``Dict``:

    | key          | space                         | meaning                                  |
    |--------------|-------------------------------|------------------------------------------|
    | rgb          | Box(0, 255, (H, W, 3), uint8) | colour image                             |
    | depth        | Box(0, max_range, (H, W), f32)| z-depth along the optical axis, m; 0.0 = |
    |              |                               | no measurement (out of range, dropout)   |
    | heading_imu  | Box(1,) f32                   | own IMU heading, rad                     |
    | heading_pred | Box(1,) f32                   | leader's broadcast heading, rad          |
    | u_pred       | Box(2,) f32                   | leader's broadcast control [v, omega]    |
    | setpoint     | Box(2,) f32                   | formation setpoint [L_d (m), alpha_d]    |
    | leader_mask  | Box(0, 1, (H, W), uint8)      | only with ``with_mask=True``: the        |
    |              |                               | renderer's segmentation of the leader    |

    H, W from ``config.camera`` (default 72 x 96). Depth noise grows with z^2; see
    :class:`lf_env.bullet.config.DepthNoiseConfig`.

    ## Rewards, Starting State, Episode End

    As ``LeaderFollower-v0``.

    ## Info

    The keys of ``LeaderFollower-v0``'s info except the estimate's (``x_hat``,
    ``estimate_valid``, ``steps_since_detection``, ``estimate_age_s``, ``frame_time_s``):
    this env has no estimate. ``gym.make("lf_env:LeaderFollower-v0", estimator="camera")``
    is the same world with the package's camera pipeline behind the usual observation
    vector and info keys. Plus ``camera_intrinsics`` ``[fx, fy, cx, cy]`` (px),
    ``camera_extrinsics`` (``[4, 4]`` camera-to-world, OpenCV axes), and
    ``camera_base_to_camera`` (``[4, 4]`` camera-to-body); with ``with_mask=True`` also
    ``leader_mask_bbox`` (u0, v0, u1, v1; all -1 when the leader is not in the image).

    ## Arguments

    ``config``: a :class:`~lf_env.config.WorldConfig` (one follower) or keyword overrides;
    ``render_config``: a :class:`~lf_env.bullet.config.RenderConfig` (colours, RGB-D noise,
    randomisation; ``RenderConfig.clean()`` for exact images); ``with_mask``: add the
    leader's segmentation mask; ``render_mode``: ``None``, ``"rgb_array"`` (a chase view
    from behind the follower, 320 x 240) or ``"human"`` (a pybullet GUI window; needs a
    display).

    ## Version History

    * v0: initial version.
    """

    metadata = RenderModesMetadata(render_fps=20)

    def __init__(
        self,
        config: WorldConfig | None = None,
        render_mode: str | None = None,
        render_config: RenderConfig | None = None,
        with_mask: bool = False,
        **overrides,
    ) -> None:
        self._open(
            lambda: LeaderFollowerEnv(config, estimator="none", **overrides),
            render_mode,
            render_config,
            with_mask,
        )
        self.metadata["render_fps"] = int(round(1.0 / self.config.dt_s))
        self.observation_space = camera_observation_space(
            self.config, self.render_config, self.with_mask
        )
        self.action_space = self._inner.action_space
        self.frame: Frame | None = None

    def check_action(self, action) -> np.ndarray:
        """:meth:`lf_env.gym_env.LeaderFollowerEnv.check_action` (the same check)."""
        return self._inner.check_action(action)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        vector, info = self._inner.reset(seed=seed, options=options)
        self.rig.new_episode(self.np_random)
        return self._observe(vector, info)

    def step(self, action):
        vector, reward, terminated, truncated, info = self._inner.step(action)
        obs, info = self._observe(vector, info)
        return obs, reward, terminated, truncated, info

    def _observe(self, vector: np.ndarray, info: dict) -> tuple[dict, dict]:
        self._poses = np.stack([info["predecessor_pose"], info["pose"]])
        self.frame = self.rig.capture(self._poses, self.np_random, masks=self.with_mask)[0]
        obs = camera_observation(vector, self.frame, self.with_mask)
        return obs, camera_info(info, self.rig, self.frame, self.with_mask)
