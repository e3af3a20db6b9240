"""The pybullet scene: ground, oval track, arena walls, a leader and N followers.

Bodies are kinematic: they carry no collision shapes and no mass, and they are placed with
``resetBasePositionAndOrientation`` from the batched core's poses each step, so the camera
world shares the batched core's dynamics, scenarios and seeds exactly. Everything is
built from primitives and small meshes (:mod:`lf_env.bullet.robots`,
:mod:`lf_env.bullet.surroundings`) so that pybullet's CPU tiny renderer draws a frame in a
few milliseconds at 96 x 72, in one of two styles (:attr:`SceneConfig.style
<lf_env.bullet.config.SceneConfig.style>`): ``"realistic"`` (ROSbot 2 PRO and Jackals,
textures, props, sky) or ``"primitive"`` (coloured boxes on a flat track).

Each :class:`Scene` owns one physics client (``p.DIRECT``, or ``p.GUI`` for a window) and
passes ``physicsClientId`` on every call, so several scenes live side by side in a process.
"""

from __future__ import annotations

import math
import os
import sys

import numpy as np
import pybullet as p

from lf_env.bullet import robots, surroundings
from lf_env.bullet.config import RenderConfig
from lf_env.bullet.noise import Appearance
from lf_env.config import WorldConfig

__all__ = ["Scene", "display_available"]

# Textures are detail maps of mean brightness about 0.8: their surfaces' colours are
# raised by this gain so that a textured surface is as bright as its base colour says.
_TEXTURE_GAIN = 1.25
_TEXTURED = ("ground", "track", "wall")
_CLEAR = [0.0, 0.0, 0.0, 0.0]  # a transparent object is skipped by the tiny renderer


def display_available() -> bool:
    """Whether a window can be opened (Linux/BSD: ``DISPLAY`` or ``WAYLAND_DISPLAY`` is set)."""
    if sys.platform.startswith(("win", "darwin")):
        return True
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


class Scene:
    """The rendered world of one leader-follower chain.

    Args:
        world: World configuration (track, number of followers).
        render: Geometry and colours (``render.scene``).
        gui: Open a pybullet GUI window instead of a headless ``DIRECT`` client.

    Raises:
        RuntimeError: ``gui`` is True but no display is available, or pybullet cannot
            connect.
    """

    def __init__(self, world: WorldConfig, render: RenderConfig, gui: bool = False) -> None:
        if gui and not display_available():
            raise RuntimeError(
                "render_mode='human' opens a pybullet GUI window, but no display is available "
                "(DISPLAY is not set). Use render_mode='rgb_array' (or None), or run under a "
                "virtual display such as `xvfb-run`."
            )
        self.world_config = world
        self.render_config = render
        self.gui = gui
        self.client = p.connect(p.GUI if gui else p.DIRECT)
        if self.client < 0:
            raise RuntimeError("pybullet could not connect a physics client")
        cid = self.client
        if gui:
            p.configureDebugVisualizer(p.COV_ENABLE_GUI, 0, physicsClientId=cid)
        sc = render.scene
        self.style = sc.style
        if sc.style == "primitive":
            self._static = surroundings.build_primitive(cid, world, sc)
            self.leader_id = robots.build_primitive_robot(
                cid, sc.leader_size_m, sc.leader_rgb, leader=True
            )
            self.follower_ids = [
                robots.build_primitive_robot(
                    cid, sc.follower_size_m, sc.follower_rgb[i % len(sc.follower_rgb)], False
                )
                for i in range(world.num_followers)
            ]
        else:
            # Robots first: the tiny renderer draws in creation order and skips shading
            # what something nearer already covers (see surroundings.build_realistic).
            self.leader_id = robots.build_compound_robot(cid, robots.ROSBOT_2_PRO, sc.leader_rgb)
            self.follower_ids = [
                robots.build_compound_robot(
                    cid, robots.JACKAL, sc.follower_rgb[i % len(sc.follower_rgb)]
                )
                for i in range(world.num_followers)
            ]
            self._static = surroundings.build_realistic(cid, world, sc)
        self.robot_ids = [self.leader_id, *self.follower_ids]
        self._sky: np.ndarray | None = None
        self._sky_key: tuple | None = None
        self._placed: dict[int, tuple[list[float], list[float]]] = {}
        # The colour of each (body, link) a hidden body is restored to: a realistic robot is
        # hidden by making it transparent (the tiny renderer skips a transparent object
        # whole, where a moved one is still transformed and clipped triangle by triangle).
        self._rgba: dict[tuple[int, int], list[float]] = {}
        self._hide_by_alpha = sc.style == "realistic"
        if self._hide_by_alpha:
            for body in self.robot_ids:
                self._rgba[(body, 0)] = list(robots.DARK_RGBA)
                self._rgba[(body, 1)] = list(robots.GREY_RGBA)

    @property
    def robot_types(self) -> list[int]:
        """Type of every robot (:data:`lf_env.bullet.config.ROBOT_TYPES`): 0 for the
        leader, 1 for each follower; follower i's camera sees robot i-1."""
        return [0] + [1] * len(self.follower_ids)

    # ------------------------------------------------------------ per step
    def set_poses(self, poses: np.ndarray) -> None:
        """Place every robot.

        Args:
            poses: ``[N+1, 3]`` world poses [x, y, theta], index 0 the leader.
        """
        poses = np.asarray(poses, dtype=float)
        if poses.shape != (len(self.robot_ids), 3):
            raise ValueError(f"poses must have shape ({len(self.robot_ids)}, 3), got {poses.shape}")
        half = 0.5 * poses[:, 2]
        sz, cz = np.sin(half), np.cos(half)
        for body, (x, y, _), s, c in zip(self.robot_ids, poses, sz, cz, strict=True):
            placed = ([float(x), float(y), 0.0], [0.0, 0.0, float(s), float(c)])
            self._placed[body] = placed
            p.resetBasePositionAndOrientation(body, *placed, physicsClientId=self.client)

    def apply_appearance(self, appearance: Appearance) -> None:
        """Recolour every body (the lighting is passed to :meth:`render`)."""
        cid = self.client

        def paint(body: int, rgb) -> None:
            rgba = [*map(float, rgb), 1.0]
            p.changeVisualShape(body, -1, rgbaColor=rgba, physicsClientId=cid)
            if self._hide_by_alpha:
                self._rgba[(body, -1)] = rgba

        paint(self.leader_id, appearance.leader_rgb)
        for body, rgb in zip(self.follower_ids, appearance.follower_rgb, strict=True):
            paint(body, rgb)
        gain = _TEXTURE_GAIN if self.style == "realistic" else 1.0
        for name, rgb in (
            ("ground", appearance.ground_rgb),
            ("wall", appearance.wall_rgb),
            ("track", appearance.track_rgb),
            ("line", appearance.line_rgb),
        ):
            if name in _TEXTURED:
                rgb = np.minimum(np.asarray(rgb) * gain, 1.0)
            for body in self._static[name]:
                paint(body, rgb)

    def render(
        self,
        view: list[float],
        projection: list[float],
        width: int,
        height: int,
        appearance: Appearance,
        segmentation: bool = False,
        hide: tuple[int, ...] = (),
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        """Render one frame with pybullet's CPU tiny renderer.

        Args:
            view: OpenGL view matrix (16 floats, column-major).
            projection: OpenGL projection matrix (16 floats, column-major).
            width: Image width W, px.
            height: Image height H, px.
            appearance: Lighting of the frame.
            segmentation: Also return the segmentation buffer.
            hide: Robot bodies to leave out of this frame (the camera's own robot: it is
                never in its own view, and the tiny renderer's cost explodes for
                triangles just behind the camera, such as those of its own camera
                housing). Realistic robots are made transparent and repainted, others
                moved away and put back; the images are the same either way.

        Returns:
            ``(rgb [H, W, 3] uint8, zbuffer [H, W] float32 in [0, 1],
            seg [H, W] int32 body ids (-1 none) or None)``.
        """
        cid = self.client
        by_alpha = [b for b in hide if self._hide_by_alpha and (b, -1) in self._rgba]
        moved = [b for b in hide if b not in by_alpha]
        for body in by_alpha:
            for link in (-1, 0, 1):
                p.changeVisualShape(body, link, rgbaColor=_CLEAR, physicsClientId=cid)
        for body in moved:
            p.resetBasePositionAndOrientation(
                body, [0.0, 0.0, -100.0], [0.0, 0.0, 0.0, 1.0], physicsClientId=cid
            )
        try:
            out = self._render(view, projection, width, height, appearance, segmentation)
        finally:
            for body in by_alpha:
                for link in (-1, 0, 1):
                    rgba = self._rgba[(body, link)]
                    p.changeVisualShape(body, link, rgbaColor=rgba, physicsClientId=cid)
            for body in moved:
                pos, orn = self._placed.get(body, ([0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0]))
                p.resetBasePositionAndOrientation(body, pos, orn, physicsClientId=cid)
        return out

    def _render(self, view, projection, width, height, appearance, segmentation):
        flags = 0 if segmentation else p.ER_NO_SEGMENTATION_MASK
        _, _, rgba, zbuf, seg = p.getCameraImage(
            width,
            height,
            viewMatrix=view,
            projectionMatrix=projection,
            lightDirection=[float(v) for v in appearance.light_direction],
            lightColor=[1.0, 1.0, 1.0],
            lightDistance=10.0,
            shadow=int(self.render_config.image.shadows),
            lightAmbientCoeff=appearance.ambient,
            lightDiffuseCoeff=appearance.diffuse,
            lightSpecularCoeff=appearance.specular,
            renderer=p.ER_TINY_RENDERER,
            flags=flags,
            physicsClientId=self.client,
        )
        rgb = np.asarray(rgba, dtype=np.uint8).reshape(height, width, 4)[..., :3]
        zbuf = np.asarray(zbuf, dtype=np.float32).reshape(height, width)
        if appearance.sky_rgb is not None:
            # The depth buffer's clear value (no surface): just below 1.0 in float32.
            sky = zbuf[..., None] > np.float32(0.9999995)
            rgb = np.where(sky, self._sky_image(appearance, height, width), rgb)
        mask = np.asarray(seg, dtype=np.int32).reshape(height, width) if segmentation else None
        return rgb, zbuf, mask

    def _sky_image(self, appearance: Appearance, height: int, width: int) -> np.ndarray:
        """``[H, W, 3]`` uint8 sky: the horizon colour, deepening toward the zenith (the
        cameras look horizontally, so the horizon is the middle row)."""
        key = (height, width, *np.asarray(appearance.sky_rgb).tolist())
        if self._sky is None or self._sky_key != key:
            rows = np.linspace(1.0, 0.0, height)[:, None]  # 1 at the top row
            top = np.asarray(appearance.sky_rgb) * np.array([0.72, 0.82, 1.0])
            col = (1 - rows) * np.asarray(appearance.sky_rgb) + rows * top
            img = np.clip(255.0 * col + 0.5, 0, 255).astype(np.uint8)
            self._sky = np.broadcast_to(img[:, None, :], (height, width, 3))
            self._sky_key = key
        return self._sky

    def follow_in_gui(self, pose: np.ndarray) -> None:
        """Point the GUI's camera at a robot pose ``[3]`` (no-op without a GUI)."""
        if not self.gui:
            return
        p.resetDebugVisualizerCamera(
            cameraDistance=3.0,
            cameraYaw=math.degrees(float(pose[2])) - 90.0,
            cameraPitch=-30.0,
            cameraTargetPosition=[float(pose[0]), float(pose[1]), 0.0],
            physicsClientId=self.client,
        )

    def close(self) -> None:
        """Disconnect the physics client (idempotent)."""
        if self.client is not None and self.client >= 0:
            try:
                p.disconnect(physicsClientId=self.client)
            except p.error:
                pass
            self.client = -1

    def __del__(self) -> None:
        # Interpreter shutdown may already have torn pybullet down.
        try:
            self.close()
        except Exception:  # noqa: BLE001
            pass
