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
from lf_env.bullet.camera import outside_view, view_volume
from lf_env.bullet.config import RenderConfig
from lf_env.bullet.noise import Appearance
from lf_env.config import WorldConfig

__all__ = ["Scene", "display_available"]

# Textures are detail maps of mean brightness about 0.8: their surfaces' colours are
# raised by this gain so that a textured surface is as bright as its base colour says.
_TEXTURE_GAIN = 1.25
_TEXTURED = ("ground", "track", "wall")
_PAINTED = ("ground", "wall", "track", "line")  # the static groups an appearance recolours
_SKIES_KEPT = 4096  # sky colours kept (one per world and episode in a render worker)


def display_available() -> bool:
    """Whether a window can be opened (Linux/BSD: ``DISPLAY`` or ``WAYLAND_DISPLAY`` is set)."""
    if sys.platform.startswith(("win", "darwin")):
        return True
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


class Scene:
    """The rendered world of one leader-follower chain.

    Before each frame, every object that lies wholly outside the camera's view volume is
    made transparent (:func:`lf_env.bullet.camera.outside_view` on its bounding box): the
    tiny renderer skips a transparent object whole, where it would transform and clip each
    of its triangles only to draw none of them, so the images, depth and segmentation are
    those rendered without it, bit for bit (``tests/test_camera_world.py``). The objects are
    the robots' parts (each box and cylinder of :mod:`lf_env.bullet.robots`) and the static
    world's bodies (:class:`lf_env.bullet.surroundings.Built`). Colours are sent to pybullet
    when an object is next drawn, so a recoloured world costs only what is in view.

    Args:
        world: World configuration (track, number of followers).
        render: Geometry and colours (``render.scene``).
        gui: Open a pybullet GUI window instead of a headless ``DIRECT`` client.
        cull: Leave out what a frame cannot see (False: draw everything, the same images
            more slowly; shadows, ``render.image.shadows``, always draw everything, as an
            object out of view may cast one into it).

    Raises:
        RuntimeError: ``gui`` is True but no display is available, or pybullet cannot
            connect.
    """

    def __init__(
        self, world: WorldConfig, render: RenderConfig, gui: bool = False, cull: bool = True
    ) -> None:
        if gui and not display_available():
            raise RuntimeError(
                "render_mode='human' opens a pybullet GUI window, but no display is available "
                "(DISPLAY is not set). Use render_mode='rgb_array' (or None), or run under a "
                "virtual display such as `xvfb-run`."
            )
        self.world_config = world
        self.render_config = render
        self.gui = gui
        self.cull = bool(cull)
        self.client = p.connect(p.GUI if gui else p.DIRECT)
        if self.client < 0:
            raise RuntimeError("pybullet could not connect a physics client")
        cid = self.client
        if gui:
            p.configureDebugVisualizer(p.COV_ENABLE_GUI, 0, physicsClientId=cid)
        sc = render.scene
        self.style = sc.style
        n = world.num_followers
        accents = [sc.leader_rgb] + [sc.follower_rgb[i % len(sc.follower_rgb)] for i in range(n)]
        if sc.style == "primitive":
            static = surroundings.build_primitive(cid, world, sc)
            built = [
                robots.build_primitive_robot(
                    cid, sc.follower_size_m if r else sc.leader_size_m, rgb, leader=r == 0
                )
                for r, rgb in enumerate(accents)
            ]
        else:
            # Robots first: the tiny renderer draws in creation order and skips shading
            # what something nearer already covers (see surroundings.build_realistic).
            built = [
                robots.build_compound_robot(cid, robots.JACKAL if r else robots.ROSBOT_2_PRO, rgb)
                for r, rgb in enumerate(accents)
            ]
            static = surroundings.build_realistic(cid, world, sc)
        self.leader_id = built[0][0]
        self.follower_ids = [body for body, _ in built[1:]]
        self.robot_ids = [self.leader_id, *self.follower_ids]
        self._static = static.groups
        self._skies: dict[tuple, np.ndarray] = {}
        self._init_objects(built, accents, static)

    def _init_objects(self, built, accents, static: surroundings.Built) -> None:
        """The objects a frame may leave out: each robot shape (a box in its body's frame)
        and each static body (a box in the world), and what pybullet shows of each."""
        rows = []  # (body, link, shape index or -1 for the whole link, robot or -1, lo, hi)
        colours = []
        dark_grey = (robots.DARK_RGBA, robots.GREY_RGBA)  # links 0 and 1
        for r, ((body, shapes), rgb) in enumerate(zip(built, accents, strict=True)):
            index: dict[int, int] = {}
            for link, lo, hi in shapes:
                index[link] = index.get(link, -1) + 1
                rows.append((body, link, index[link], r, lo, hi))
                colours.append([*rgb, 1.0] if link == -1 else list(dark_grey[link]))
        for body, (lo, hi) in static.bounds.items():
            rows.append((body, -1, -1, -1, lo, hi))
            colours.append(static.colours[body])
        self._body = np.array([row[0] for row in rows])
        self._link = np.array([row[1] for row in rows])
        self._shape = np.array([row[2] for row in rows])
        self._robot = np.array([row[3] for row in rows])
        lo = np.array([row[4] for row in rows], dtype=float)
        hi = np.array([row[5] for row in rows], dtype=float)
        centre, half = 0.5 * (lo + hi), 0.5 * (hi - lo)
        # Robots' shapes: boxes in their body's frame, tested with the view volume moved
        # there; static bodies: boxes in the world.
        self._rows_of_robot = [np.flatnonzero(self._robot == r) for r in range(len(built))]
        self._robot_boxes = [(centre[rows], half[rows]) for rows in self._rows_of_robot]
        self._static_rows = np.flatnonzero(self._robot < 0)
        self._static_boxes = (centre[self._static_rows], half[self._static_rows])
        # Each robot's world-from-body transform, transposed (robots stand at the origin
        # until placed).
        self._pose_t = [np.eye(4) for _ in built]
        self._of_body = {int(b): self._body == b for b in np.unique(self._body)}
        # The colour each object takes from an appearance: its slot in apply_appearance's
        # palette (0 the leader, 1..N the followers, then ground, wall, track, line), or -1
        # (a fixed colour: the robots' dark and grey parts, the props).
        self._slot = np.full(len(rows), -1)
        for r in range(len(built)):
            self._slot[(self._robot == r) & (self._link == -1)] = r
        for k, name in enumerate(_PAINTED, start=len(built)):
            self._slot[np.isin(self._body, self._static.get(name, [])) & (self._robot < 0)] = k
        self._painted = np.flatnonzero(self._slot >= 0)
        self._slot_painted = self._slot[self._painted]
        self._texture_gain = np.array(
            [[_TEXTURE_GAIN if name in _TEXTURED else 1.0] for name in _PAINTED]
        )
        self._colour = np.array(colours, dtype=float)  # [U, 4] what each object looks like
        self._shown = np.ones(len(rows), dtype=bool)  # pybullet draws it (not transparent)
        self._stale = np.zeros(len(rows), dtype=bool)  # its colour in pybullet is not _colour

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
        for r, (body, (x, y, _), s, c) in enumerate(
            zip(self.robot_ids, poses, sz, cz, strict=True)
        ):
            pos, orn = [float(x), float(y), 0.0], [0.0, 0.0, float(s), float(c)]
            p.resetBasePositionAndOrientation(body, pos, orn, physicsClientId=self.client)
            ct, st = float(c * c - s * s), float(2.0 * s * c)  # cos and sin of theta
            self._pose_t[r] = np.array(
                [[ct, st, 0.0, 0.0], [-st, ct, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0], [x, y, 0.0, 1.0]]
            )

    def apply_appearance(self, appearance: Appearance) -> None:
        """Recolour every body (the lighting is passed to :meth:`render`)."""
        statics = np.array(
            [appearance.ground_rgb, appearance.wall_rgb, appearance.track_rgb, appearance.line_rgb]
        )  # [4, 3] in the order of _PAINTED
        if self.style == "realistic":
            statics = np.minimum(statics * self._texture_gain, 1.0)
        palette = np.concatenate([[appearance.leader_rgb], appearance.follower_rgb, statics])
        self._colour[self._painted, :3] = palette[self._slot_painted]
        self._stale[self._painted] = True
        if self.gui:
            self._show(np.ones(len(self._body), dtype=bool))

    def _show(self, visible: np.ndarray) -> None:
        """Make pybullet draw the objects ``visible`` ([U] bool) in their colours and leave
        the others transparent, sending only what changed."""
        show = visible & (~self._shown | self._stale)
        clear = ~visible & self._shown
        cid = self.client
        body, link, shape = self._body, self._link, self._shape
        for k in np.flatnonzero(show | clear).tolist():
            rgba = self._colour[k].tolist() if show[k] else [0.0, 0.0, 0.0, 0.0]
            p.changeVisualShape(
                int(body[k]), int(link[k]), int(shape[k]), rgbaColor=rgba, physicsClientId=cid
            )
        self._shown[show] = True
        self._stale[show] = False
        self._shown[clear] = False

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
            projection: OpenGL perspective projection (16 floats, column-major).
            width: Image width W, px.
            height: Image height H, px.
            appearance: Lighting of the frame.
            segmentation: Also return the segmentation buffer.
            hide: Robot bodies to leave out of this frame (the camera's own robot: it is
                never in its own view, and the tiny renderer's cost explodes for
                triangles just behind the camera, such as those of its own camera
                housing); they are made transparent, as what the camera cannot see.

        Returns:
            ``(rgb [H, W, 3] uint8, zbuffer [H, W] float32 in [0, 1],
            seg [H, W] int32 body ids (-1 none) or None)``.
        """
        visible = np.ones(len(self._body), dtype=bool)
        for body in hide:
            visible &= ~self._of_body[int(body)]
        if self.cull and not self.render_config.image.shadows:
            planes = view_volume(view, projection)
            visible[self._static_rows] &= ~outside_view(*self._static_boxes, planes)
            for r, body in enumerate(self.robot_ids):
                if body not in hide:
                    unseen = outside_view(*self._robot_boxes[r], self._pose_t[r] @ planes)
                    visible[self._rows_of_robot[r]] &= ~unseen
        self._show(visible)
        out = self._render(view, projection, width, height, appearance, segmentation)
        if self.gui:
            self._show(np.ones(len(self._body), dtype=bool))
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
        rgba = np.asarray(rgba, dtype=np.uint8).reshape(height, width, 4)
        zbuf = np.asarray(zbuf, dtype=np.float32).reshape(height, width)
        if appearance.sky_rgb is not None:
            # Each pixel's four bytes as one uint32, to copy the sky pixel by pixel. The
            # depth buffer's clear value (no surface) is just below 1.0 in float32.
            pixels = rgba.view(np.uint32)[..., 0].copy()  # [H, W]
            sky = self._sky_rows(appearance, height)  # [H, 1]
            np.copyto(pixels, sky, where=zbuf > np.float32(0.9999995))
            rgba = pixels[..., None].view(np.uint8)
        mask = np.asarray(seg, dtype=np.int32).reshape(height, width) if segmentation else None
        return rgba[..., :3], zbuf, mask

    def _sky_rows(self, appearance: Appearance, height: int) -> np.ndarray:
        """``[H, 1]`` the colour of the sky in each image row, as RGBA bytes in a uint32:
        the horizon colour, deepening toward the zenith (the cameras look horizontally, so
        the horizon is the middle row). Kept per colour: worlds rendered in turn each have
        their own."""
        key = (height, *np.asarray(appearance.sky_rgb).tolist())
        sky = self._skies.get(key)
        if sky is None:
            rows = np.linspace(1.0, 0.0, height)[:, None]  # 1 at the top row
            top = np.asarray(appearance.sky_rgb) * np.array([0.72, 0.82, 1.0])
            col = (1 - rows) * np.asarray(appearance.sky_rgb) + rows * top
            rgba = np.full((height, 4), 255, dtype=np.uint8)
            rgba[:, :3] = np.clip(255.0 * col + 0.5, 0, 255)
            if len(self._skies) >= _SKIES_KEPT:
                self._skies.clear()
            sky = self._skies[key] = rgba.view(np.uint32)  # [H, 1]
        return sky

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
