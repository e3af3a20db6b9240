"""The pybullet scene: ground, oval track, arena walls, a leader and N followers.

Bodies are kinematic: they carry no collision shapes and no mass, and they are placed with
``resetBasePositionAndOrientation`` from the batched core's poses each step, so the camera
backend shares the fast backend's dynamics, scenarios and seeds exactly. Every body is
built from primitives (boxes, cylinders, one flat mesh for the track) so that pybullet's
CPU tiny renderer draws a frame in about a millisecond at 96 x 72.

Each :class:`Scene` owns one physics client (``p.DIRECT``, or ``p.GUI`` for a window) and
passes ``physicsClientId`` on every call, so several scenes live side by side in a process.
"""

from __future__ import annotations

import math
import os
import sys

import numpy as np
import pybullet as p

from lf_env.bullet.config import RenderConfig
from lf_env.bullet.noise import Appearance
from lf_env.config import WorldConfig
from lf_env.scenarios import track_centerline

__all__ = ["Scene", "display_available"]

_DARK = (0.06, 0.06, 0.07, 1.0)
# A cylinder's axis is its local z; a quarter turn about x lays a wheel on its side.
_QUAT_WHEEL = (math.sin(math.pi / 4), 0.0, 0.0, math.cos(math.pi / 4))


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
        self._static: dict[str, list[int]] = {}
        self._build_static()
        sc = render.scene
        self.leader_id = self._build_robot(sc.leader_size_m, sc.leader_rgb, leader=True)
        self.follower_ids = [
            self._build_robot(
                sc.follower_size_m, sc.follower_rgb[i % len(sc.follower_rgb)], leader=False
            )
            for i in range(world.num_followers)
        ]
        self.robot_ids = [self.leader_id, *self.follower_ids]

    # ----------------------------------------------------------------- build
    def _body(self, visual: int, position=(0.0, 0.0, 0.0)) -> int:
        return p.createMultiBody(
            baseMass=0.0,
            baseCollisionShapeIndex=-1,
            baseVisualShapeIndex=visual,
            basePosition=list(position),
            physicsClientId=self.client,
        )

    def _build_static(self) -> None:
        cid, sc = self.client, self.render_config.scene
        track = track_centerline(self.world_config.scenario, sc.track_points)
        lo = track.min(axis=0) - sc.track_width_m / 2 - sc.arena_margin_m
        hi = track.max(axis=0) + sc.track_width_m / 2 + sc.arena_margin_m
        centre = (lo + hi) / 2
        half = (hi - lo) / 2
        ground = p.createVisualShape(
            p.GEOM_BOX,
            halfExtents=[half[0], half[1], 0.01],
            rgbaColor=[*sc.ground_rgb, 1.0],
            physicsClientId=cid,
        )
        self._static["ground"] = [self._body(ground, (centre[0], centre[1], -0.01))]
        walls = []
        t, hh = 0.1, sc.wall_height_m / 2
        for axis in (0, 1):
            for sign in (-1.0, 1.0):
                ext = [t, half[1] + t, hh] if axis == 0 else [half[0] + t, t, hh]
                pos = [centre[0], centre[1], hh]
                pos[axis] += sign * (half[axis] + t)
                vis = p.createVisualShape(
                    p.GEOM_BOX, halfExtents=ext, rgbaColor=[*sc.wall_rgb, 1.0], physicsClientId=cid
                )
                walls.append(self._body(vis, pos))
        self._static["wall"] = walls
        w, lw = sc.track_width_m / 2, sc.line_width_m
        self._static["track"] = [self._strip(track, -w, w, 0.002, sc.track_rgb)]
        self._static["line"] = [
            self._strip(track, w - lw, w, 0.004, sc.line_rgb),
            self._strip(track, -w, -w + lw, 0.004, sc.line_rgb),
        ]

    def _strip(self, centre: np.ndarray, left: float, right: float, z: float, rgb) -> int:
        """A flat band between lateral offsets ``left`` and ``right`` of a closed polyline."""
        tangent = np.gradient(centre, axis=0)
        tangent[0] = tangent[-1] = centre[1] - centre[-2]
        tangent /= np.linalg.norm(tangent, axis=1, keepdims=True)
        normal = np.stack([-tangent[:, 1], tangent[:, 0]], axis=1)
        a = centre + left * normal
        b = centre + right * normal
        n = centre.shape[0]
        verts = np.empty((2 * n, 3))
        verts[0::2, :2], verts[1::2, :2] = a, b
        verts[:, 2] = z
        idx = []
        for i in range(n - 1):
            q0, q1, q2, q3 = 2 * i, 2 * i + 1, 2 * i + 2, 2 * i + 3
            # Counter-clockwise seen from above: the tiny renderer culls back faces.
            idx += [q0, q2, q1, q1, q2, q3]
        vis = p.createVisualShape(
            p.GEOM_MESH,
            vertices=verts.tolist(),
            indices=idx,
            normals=[[0.0, 0.0, 1.0]] * (2 * n),
            rgbaColor=[*rgb, 1.0],
            physicsClientId=self.client,
        )
        return self._body(vis)

    def _build_robot(self, size, rgb, leader: bool) -> int:
        """A coloured body box on four dark wheels (and a dark top plate for a Jackal)."""
        cid = self.client
        length, width, height = size
        wheel_r = (0.29 if leader else 0.39) * height
        body_lo = 0.27 * height if leader else 0.28 * height
        body_hi = height if leader else 0.8 * height
        body_w = width if leader else width - 0.06
        body = p.createVisualShape(
            p.GEOM_BOX,
            halfExtents=[length / 2, body_w / 2, (body_hi - body_lo) / 2],
            rgbaColor=[*rgb, 1.0],
            visualFramePosition=[0.0, 0.0, (body_hi + body_lo) / 2],
            physicsClientId=cid,
        )
        wheel_w = 0.03 if leader else 0.05
        wy = width / 2 - (wheel_w / 2 + (0.01 if leader else 0.0))
        wx = 0.3 * length
        shapes = [p.GEOM_CYLINDER] * 4
        positions = [[sx * wx, sy * wy, wheel_r] for sx in (1, -1) for sy in (1, -1)]
        orients = [list(_QUAT_WHEEL)] * 4
        radii, lengths, extents = [wheel_r] * 4, [wheel_w] * 4, [[0.0, 0.0, 0.0]] * 4
        if not leader:
            shapes.append(p.GEOM_BOX)
            positions.append([-0.05 * length, 0.0, (body_hi + height) / 2])
            orients.append([0.0, 0.0, 0.0, 1.0])
            radii.append(0.0)
            lengths.append(0.0)
            extents.append([0.4 * length, 0.375 * width, (height - body_hi) / 2])
        parts = p.createVisualShapeArray(
            shapeTypes=shapes,
            radii=radii,
            lengths=lengths,
            halfExtents=extents,
            rgbaColors=[list(_DARK)] * len(shapes),
            visualFramePositions=positions,
            visualFrameOrientations=orients,
            physicsClientId=cid,
        )
        return p.createMultiBody(
            baseMass=0.0,
            baseCollisionShapeIndex=-1,
            baseVisualShapeIndex=body,
            basePosition=[0.0, 0.0, 0.0],
            linkMasses=[0.0],
            linkCollisionShapeIndices=[-1],
            linkVisualShapeIndices=[parts],
            linkPositions=[[0.0, 0.0, 0.0]],
            linkOrientations=[[0.0, 0.0, 0.0, 1.0]],
            linkInertialFramePositions=[[0.0, 0.0, 0.0]],
            linkInertialFrameOrientations=[[0.0, 0.0, 0.0, 1.0]],
            linkParentIndices=[0],
            linkJointTypes=[p.JOINT_FIXED],
            linkJointAxis=[[0.0, 0.0, 1.0]],
            physicsClientId=cid,
        )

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
            p.resetBasePositionAndOrientation(
                body, [x, y, 0.0], [0.0, 0.0, s, c], physicsClientId=self.client
            )

    def apply_appearance(self, appearance: Appearance) -> None:
        """Recolour every body (the lighting is passed to :meth:`render`)."""
        cid = self.client

        def paint(body: int, rgb) -> None:
            p.changeVisualShape(body, -1, rgbaColor=[*map(float, rgb), 1.0], physicsClientId=cid)

        paint(self.leader_id, appearance.leader_rgb)
        for body, rgb in zip(self.follower_ids, appearance.follower_rgb, strict=True):
            paint(body, rgb)
        for name, rgb in (
            ("ground", appearance.ground_rgb),
            ("wall", appearance.wall_rgb),
            ("track", appearance.track_rgb),
            ("line", appearance.line_rgb),
        ):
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
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        """Render one frame with pybullet's CPU tiny renderer.

        Args:
            view: OpenGL view matrix (16 floats, column-major).
            projection: OpenGL projection matrix (16 floats, column-major).
            width: Image width W, px.
            height: Image height H, px.
            appearance: Lighting of the frame.
            segmentation: Also return the segmentation buffer.

        Returns:
            ``(rgb [H, W, 3] uint8, zbuffer [H, W] float32 in [0, 1],
            seg [H, W] int32 body ids (-1 none) or None)``.
        """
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
        mask = np.asarray(seg, dtype=np.int32).reshape(height, width) if segmentation else None
        return rgb, zbuf, mask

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
