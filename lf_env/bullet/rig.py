"""A scene and one RGB-D camera per follower: everything the camera environments render."""

from __future__ import annotations

import math

import numpy as np

from lf_env.bullet.camera import look_at, perspective
from lf_env.bullet.config import RenderConfig
from lf_env.bullet.noise import Appearance, sample_appearance
from lf_env.bullet.scene import Scene
from lf_env.bullet.sensor import Frame, RGBDSensor
from lf_env.config import WorldConfig

__all__ = ["CameraRig"]


class CameraRig:
    """The rendered world of one chain, with follower i's camera looking at robot i-1.

    Args:
        world: World configuration.
        render: Appearance and noise of the camera world.
        gui: Show the scene in a pybullet GUI window.
    """

    def __init__(
        self, world: WorldConfig, render: RenderConfig | None = None, gui: bool = False
    ) -> None:
        self.world_config = world
        self.render_config = render or RenderConfig()
        self.scene = Scene(world, self.render_config, gui=gui)
        self.sensor = RGBDSensor(world.camera, self.render_config)
        self.appearance: Appearance = sample_appearance(
            None, self.render_config.scene, self.render_config.image, world.num_followers
        )
        self.scene.apply_appearance(self.appearance)

    @property
    def camera(self):
        """The (shared) :class:`~lf_env.bullet.camera.CameraModel` of every follower."""
        return self.sensor.model

    def new_episode(self, rng: np.random.Generator | None) -> Appearance:
        """Draw and apply a new appearance (``rng=None``: the default one)."""
        cfg = self.render_config
        self.appearance = sample_appearance(
            rng, cfg.scene, cfg.image, self.world_config.num_followers
        )
        self.scene.apply_appearance(self.appearance)
        return self.appearance

    def capture(
        self,
        poses: np.ndarray,
        rng: np.random.Generator | None,
        masks: bool = False,
        followers: list[int] | None = None,
        segmentation: bool = False,
    ) -> list[Frame]:
        """Place the robots and render the followers' frames.

        Args:
            poses: ``[N+1, 3]`` world poses, index 0 the leader.
            rng: Noise source (``None``: exact images).
            masks: Also return each follower's predecessor mask (segmentation).
            followers: 0-based follower indices to render (default all).
            segmentation: Also return each frame's body id per pixel
                (:attr:`Frame.segmentation`; :attr:`Scene.robot_ids` says whose).

        Returns:
            One :class:`Frame` per rendered follower, in order.
        """
        self.scene.set_poses(poses)
        idx = range(self.world_config.num_followers) if followers is None else followers
        ids = self.scene.robot_ids
        # The realistic robots' camera housings sit just behind their cameras (see
        # Scene.render); the primitive scene keeps its images of before, bit for bit.
        own = self.scene.style == "realistic"
        return [
            self.sensor.capture(
                self.scene,
                poses[i + 1],
                self.appearance,
                rng,
                ids[i] if masks else None,
                hide=(ids[i + 1],) if own else (),
                segmentation=segmentation,
            )
            for i in idx
        ]

    def chase_view(
        self, poses: np.ndarray, follower: int = 0, width: int = 320, height: int = 240
    ) -> np.ndarray:
        """A third-person view from behind and above a follower, ``[height, width, 3]`` uint8."""
        self.scene.set_poses(poses)
        x, y, th = (float(v) for v in poses[follower + 1])
        fwd = np.array([math.cos(th), math.sin(th), 0.0])
        eye = np.array([x, y, 0.0]) - 2.2 * fwd + np.array([0.0, 0.0, 1.6])
        target = np.array([x, y, 0.0]) + 1.5 * fwd
        view = look_at(eye, target, np.array([0.0, 0.0, 1.0]))
        proj = perspective(math.radians(60.0), width / height, 0.05, 60.0)
        rgb, _, _ = self.scene.render(view, proj, width, height, self.appearance)
        return rgb.copy()

    def close(self) -> None:
        """Release the physics client."""
        self.scene.close()
