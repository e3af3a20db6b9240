"""The simulated RGB-D sensor: render a follower's view and degrade it like a real camera."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from lf_env.bullet.camera import CameraModel
from lf_env.bullet.config import RenderConfig
from lf_env.bullet.noise import Appearance, degrade_depth, degrade_rgb
from lf_env.bullet.scene import Scene
from lf_env.config import CameraConfig

__all__ = ["Frame", "RGBDSensor"]


@dataclass
class Frame:
    """One RGB-D frame.

    Attributes:
        rgb: ``[H, W, 3]`` uint8 colour image.
        depth: ``[H, W]`` float32 measured z-depth, m; 0.0 where there is no measurement.
        exact_depth: ``[H, W]`` float32 exact z-depth, m (the far plane where no surface).
        mask: ``[H, W]`` bool, pixels showing the target body (the predecessor), or None
            when not requested. From the renderer's segmentation buffer: ground truth, never
            an input of the perception pipeline.
    """

    rgb: np.ndarray
    depth: np.ndarray
    exact_depth: np.ndarray
    mask: np.ndarray | None = None


class RGBDSensor:
    """A follower-mounted RGB-D camera.

    Args:
        camera: Mount, field of view and resolution.
        render: Noise and clipping planes.
    """

    def __init__(self, camera: CameraConfig, render: RenderConfig) -> None:
        self.render_config = render
        self.model = CameraModel(camera, render.near_m, render.far_m)

    def capture(
        self,
        scene: Scene,
        pose: np.ndarray,
        appearance: Appearance,
        rng: np.random.Generator | None,
        target_body: int | None = None,
    ) -> Frame:
        """Render and degrade the view of a follower at ``pose``.

        Args:
            scene: The scene (robots already placed).
            pose: ``[3]`` the follower's pose [x, y, theta].
            appearance: The episode's colours and lighting.
            rng: Noise source; ``None`` gives the exact images.
            target_body: Body id whose mask to return (None: no mask).

        Returns:
            The frame.
        """
        m = self.model
        rgb, zbuf, seg = scene.render(
            m.view_matrix(pose),
            m.projection_matrix,
            m.width,
            m.height,
            appearance,
            segmentation=target_body is not None,
        )
        exact = m.linearize_depth(zbuf)
        cfg = self.render_config
        frame = Frame(
            rgb=degrade_rgb(rgb, rng, cfg.image),
            depth=degrade_depth(exact, rng, cfg.depth),
            exact_depth=exact,
        )
        if seg is not None:
            # Without ER_SEGMENTATION_MASK_OBJECT_AND_LINKINDEX the buffer holds body ids.
            frame.mask = seg == target_body
        return frame
