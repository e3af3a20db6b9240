"""The follower's pinhole camera: intrinsics, extrinsics, OpenGL matrices, depth linearisation.

Pure numpy (no pybullet). Conventions:

* the camera sits ``offset_m`` = d ahead of the follower's centre at ``height_m`` above the
  ground and looks horizontally along the follower's heading;
* image coordinates are continuous pixels, ``u`` to the right in ``[0, W]``, ``v`` down in
  ``[0, H]``; pixel ``[row, col]`` covers ``[col, col + 1] x [row, row + 1]``, so its centre is
  ``(col + 0.5, row + 0.5)``; the principal point is the image centre ``(W / 2, H / 2)``;
* the camera frame is OpenCV's: x right, y down, z forward (the optical axis);
* a point at camera-frame ``(X, Y, Z)`` projects to ``u = fx X / Z + cx``,
  ``v = fy Y / Z + cy``; its bearing is ``phi = atan2(-X, Z) = -atan((u - cx) / fx)``
  (positive to the left, as in docs/conventions.md §2);
* the horizontal field of view is ``fov_rad`` = 2 psi_max; the vertical one follows from the
  aspect ratio with square pixels: ``fov_v = 2 atan(tan(fov_h / 2) H / W)``, so fx = fy;
* depth images hold **z-depth** (distance along the optical axis), not the Euclidean
  distance to the camera centre: a point at bearing phi and horizontal distance r has
  ``z = r cos(phi)``.
"""

from __future__ import annotations

import functools
import math

import numpy as np

from lf_env.config import CameraConfig

__all__ = ["CameraModel", "look_at", "outside_view", "perspective", "view_volume"]


class CameraModel:
    """Geometry of one follower-mounted camera.

    Args:
        camera: Mount, field of view and resolution.
        near_m: Near clipping plane, m.
        far_m: Far clipping plane, m.
    """

    def __init__(self, camera: CameraConfig, near_m: float = 0.05, far_m: float = 30.0) -> None:
        if not 0 < near_m < far_m:
            raise ValueError(f"need 0 < near_m < far_m, got near_m={near_m!r}, far_m={far_m!r}")
        self.config = camera
        self.width = camera.width_px
        self.height = camera.height_px
        self.near_m = float(near_m)
        self.far_m = float(far_m)
        self.fov_h_rad = camera.fov_rad
        self.fov_v_rad = 2.0 * math.atan(math.tan(camera.fov_rad / 2.0) * self.height / self.width)
        self.fx = (self.width / 2.0) / math.tan(self.fov_h_rad / 2.0)
        self.fy = (self.height / 2.0) / math.tan(self.fov_v_rad / 2.0)
        self.cx = self.width / 2.0
        self.cy = self.height / 2.0
        self._projection = perspective(self.fov_v_rad, self.width / self.height, near_m, far_m)

    # ------------------------------------------------------------- intrinsics
    @property
    def intrinsics(self) -> np.ndarray:
        """``[4]`` ``(fx, fy, cx, cy)`` in pixels."""
        return np.array([self.fx, self.fy, self.cx, self.cy])

    @property
    def k_matrix(self) -> np.ndarray:
        """``[3, 3]`` camera matrix K."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def projection_matrix(self) -> list[float]:
        """OpenGL projection matrix, 16 floats in column-major order (pybullet's layout)."""
        return self._projection

    def bearing_of_column(self, u: np.ndarray | float) -> np.ndarray:
        """Bearing phi (rad, positive left) of the image column at continuous ``u`` (px)."""
        return -np.arctan((np.asarray(u, dtype=float) - self.cx) / self.fx)

    def column_of_bearing(self, phi: np.ndarray | float) -> np.ndarray:
        """Continuous column ``u`` (px) where bearing ``phi`` (rad) appears."""
        return self.cx - self.fx * np.tan(np.asarray(phi, dtype=float))

    # ------------------------------------------------------------- extrinsics
    def eye(self, pose: np.ndarray) -> np.ndarray:
        """Camera centre ``[3]`` in the world for follower pose ``[3]`` = [x, y, theta]."""
        x, y, th = (float(v) for v in pose)
        d = self.config.offset_m
        return np.array([x + d * math.cos(th), y + d * math.sin(th), self.config.height_m])

    def base_to_camera(self) -> np.ndarray:
        """``[4, 4]`` pose of the camera frame (OpenCV axes) in the follower's body frame.

        Body frame: x forward, y left, z up, origin at the follower's centre on the ground.
        """
        t = np.eye(4)
        t[:3, :3] = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
        t[:3, 3] = (self.config.offset_m, 0.0, self.config.height_m)
        return t

    def world_to_camera(self, pose: np.ndarray) -> np.ndarray:
        """``[4, 4]`` pose of the camera frame in the world (maps camera points to world)."""
        th = float(pose[2])
        c, s = math.cos(th), math.sin(th)
        t = np.eye(4)
        # Columns: the camera's x (right), y (down), z (forward) axes in world coordinates.
        t[:3, 0] = (s, -c, 0.0)
        t[:3, 1] = (0.0, 0.0, -1.0)
        t[:3, 2] = (c, s, 0.0)
        t[:3, 3] = self.eye(pose)
        return t

    def view_matrix(self, pose: np.ndarray) -> list[float]:
        """OpenGL view matrix for follower pose ``[3]``, 16 floats column-major."""
        th = float(pose[2])
        eye = self.eye(pose)
        forward = np.array([math.cos(th), math.sin(th), 0.0])
        return look_at(eye, eye + forward, np.array([0.0, 0.0, 1.0]))

    def project(self, points_world: np.ndarray, pose: np.ndarray) -> np.ndarray:
        """Project world points into the image.

        Args:
            points_world: ``[..., 3]`` points, m.
            pose: ``[3]`` follower pose.

        Returns:
            ``[..., 3]`` ``(u, v, z)``: continuous pixel coordinates and z-depth (m).
        """
        t = self.world_to_camera(pose)
        rel = np.asarray(points_world, dtype=float) - t[:3, 3]
        cam = rel @ t[:3, :3]
        z = cam[..., 2]
        return np.stack(
            [self.fx * cam[..., 0] / z + self.cx, self.fy * cam[..., 1] / z + self.cy, z], axis=-1
        )

    # ------------------------------------------------------------------ depth
    def linearize_depth(self, zbuffer: np.ndarray) -> np.ndarray:
        """Metric z-depth from the OpenGL depth buffer.

        Args:
            zbuffer: ``[H, W]`` non-linear depth-buffer values in [0, 1].

        Returns:
            ``[H, W]`` float32 z-depth along the optical axis, m (``far_m`` where no surface).
        """
        n, f = self.near_m, self.far_m
        out = np.float32(f - n) * np.asarray(zbuffer, dtype=np.float32)
        np.subtract(np.float32(f), out, out=out)
        return np.divide(np.float32(f * n), out, out=out)

    def z_to_range(self, z: np.ndarray, phi: np.ndarray) -> np.ndarray:
        """Horizontal distance from the camera of a point at z-depth ``z`` and bearing ``phi``.

        ``r = z / cos(phi)`` (broadcasting, m).
        """
        return np.asarray(z) / np.cos(np.asarray(phi))


def perspective(fov_v_rad: float, aspect: float, near: float, far: float) -> list[float]:
    """OpenGL perspective projection (gluPerspective), 16 floats column-major."""
    f = 1.0 / math.tan(fov_v_rad / 2.0)
    m = np.array(
        [
            [f / aspect, 0.0, 0.0, 0.0],
            [0.0, f, 0.0, 0.0],
            [0.0, 0.0, (far + near) / (near - far), 2.0 * far * near / (near - far)],
            [0.0, 0.0, -1.0, 0.0],
        ]
    )
    return m.T.reshape(-1).tolist()


def look_at(eye: np.ndarray, target: np.ndarray, up: np.ndarray) -> list[float]:
    """OpenGL view matrix (gluLookAt) from ``eye`` to ``target`` (``[3]`` each, m).

    In scalar float arithmetic (one call per rendered frame: numpy's small-array overhead
    was most of its cost), the same operations in the same order as the vector form
    ``f = (target - eye) / |target - eye|``, ``s = f x up / |f x up|``, ``u = s x f``, so
    the same floats (``tests/test_camera_world.py`` checks it bit for bit).
    """
    ex, ey, ez = (float(v) for v in eye)
    tx, ty, tz = (float(v) for v in target)
    ux, uy, uz = (float(v) for v in up)
    fx, fy, fz = tx - ex, ty - ey, tz - ez
    norm = math.sqrt(fx * fx + fy * fy + fz * fz)
    fx, fy, fz = fx / norm, fy / norm, fz / norm
    sx, sy, sz = fy * uz - fz * uy, fz * ux - fx * uz, fx * uy - fy * ux
    norm = math.sqrt(sx * sx + sy * sy + sz * sz)
    sx, sy, sz = sx / norm, sy / norm, sz / norm
    vx, vy, vz = sy * fz - sz * fy, sz * fx - sx * fz, sx * fy - sy * fx
    return [
        sx, vx, -fx, 0.0,
        sy, vy, -fy, 0.0,
        sz, vz, -fz, 0.0,
        -(sx * ex + sy * ey + sz * ez), -(vx * ex + vy * ey + vz * ez),
        fx * ex + fy * ey + fz * ez, 1.0,
    ]  # fmt: skip


def view_volume(view: list[float], projection: list[float], margin: float = 0.05) -> np.ndarray:
    """The planes bounding the view volume of pybullet's tiny renderer, in world coordinates.

    The renderer keeps a fragment only where a point of a triangle projects inside the image
    and lies beyond the near plane (a triangle crossing it is clipped there; one wholly in
    front of it has its fragments beyond the far plane discarded too). Whatever lies wholly
    on the far side of one of these planes therefore puts no pixel in the image, its depth
    buffer or its segmentation. The planes are widened to keep that conservative: the four
    side planes by ``margin`` in normalised image coordinates (0.05 is 2.4 px at 96 px), the
    near and far planes by 1 mm and 0.1 %.

    Args:
        view: OpenGL view matrix, 16 floats column-major (:func:`look_at`).
        projection: OpenGL perspective projection, 16 floats column-major
            (:func:`perspective`).
        margin: Widening of the side planes, normalised image coordinates.

    Returns:
        ``[4, 6]`` planes g (columns): a point P is beyond plane k when
        ``g[:3, k] . P + g[3, k] > 0``. In another frame, with T ``[4, 4]`` mapping its
        points to the world, the planes are ``T.T @ g``.
    """
    # A column-major view matrix read row by row is its transpose.
    return np.reshape(view, (4, 4)) @ _eye_planes(tuple(projection), float(margin))


@functools.lru_cache(maxsize=8)
def _eye_planes(projection: tuple[float, ...], margin: float) -> np.ndarray:
    """:func:`view_volume` in the camera's (OpenGL eye) coordinates, ``[4, 6]``."""
    proj = np.asarray(projection, dtype=float).reshape(4, 4).T  # row-major
    if not np.array_equal(proj[3], [0.0, 0.0, -1.0, 0.0]):
        raise ValueError(f"projection must be a perspective one (last row 0 0 -1 0), got {proj}")
    near = proj[2, 3] / (proj[2, 2] - 1.0)
    far = proj[2, 3] / (proj[2, 2] + 1.0)
    x, y, w = proj[0], proj[1], proj[3]  # clip coordinates; w the depth along the axis
    one = np.array([0.0, 0.0, 0.0, 1.0])
    s = 1.0 + margin
    planes = [x - s * w, -x - s * w, y - s * w, -y - s * w]  # the sides of the image
    planes += [(near - 1e-3) * one - w, w - 1.001 * far * one]  # before near, beyond far
    return np.stack(planes, axis=1)


def outside_view(centre: np.ndarray, half: np.ndarray, planes: np.ndarray) -> np.ndarray:
    """Which axis-aligned boxes lie wholly beyond one of a view volume's planes.

    Args:
        centre: ``[..., 3]`` box centres, m, in the frame of ``planes``.
        half: ``[..., 3]`` their half extents along that frame's axes, m.
        planes: ``[4, 6]`` planes of :func:`view_volume` (or moved to the boxes' frame).

    Returns:
        ``[...]`` bool, True where the box cannot be seen: its nearest point to some plane
        is beyond it.
    """
    normals = planes[:3]
    lowest = centre @ normals - half @ np.abs(normals) + planes[3]
    return (lowest > 0).any(axis=-1)
