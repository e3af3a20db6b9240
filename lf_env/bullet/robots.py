"""The robots' bodies: a Husarion ROSbot 2 PRO leader and Clearpath Jackal followers.

Two styles (:attr:`lf_env.bullet.config.SceneConfig.style`):

* ``"realistic"``: compound primitives shaped and sized after the datasheets and the
  manufacturers' robot descriptions (below): chassis, wheels with hubs, fenders or cover,
  sensor mast with camera and LiDAR. Each body has three colour groups: ``accent`` (the
  ROSbot's red chassis and cover, the Jackal's yellow fenders; recoloured per episode with
  the appearance's leader/follower colour), ``dark`` (tyres, black chassis, sensors) and
  ``grey`` (hubs, plates, LiDAR heads);
* ``"primitive"``: one coloured box on four wheels (a dark top plate on the Jackal), the
  first camera world's (kept bit for bit).

Sources of the realistic sizes (metres; body frame x forward, y left, z up, origin on the
ground below the centre):

* ROSbot 2 PRO: 0.200 x 0.235 x 0.220 (L x W x H, with camera and LiDAR; Husarion
  datasheet); wheel diameter 0.085, wheel spacing 0.106 (x), tyre width 0.036, body
  0.197 x 0.150 x 0.080, camera (Orbbec Astra, 0.165 x 0.030 x 0.040) and RPLIDAR A2
  (0.076 diameter x 0.041) on top (husarion/rosbot_ros, ``rosbot_description``).
* Jackal: 0.508 x 0.430 x 0.250 (Clearpath datasheet), chassis 0.420 x 0.310 x 0.184 from
  0.0635 above the ground, wheel radius 0.098, width 0.040, wheelbase 0.262, track 0.376
  (jackal/jackal, ``jackal_description/urdf/jackal.urdf.xacro``); yellow fenders front and
  rear; a forward camera on a short post (its optical centre is the follower's camera of
  :class:`lf_env.config.CameraConfig`, 0.254 ahead at 0.30) and a LiDAR puck (VLP-16 size,
  0.103 x 0.072) on a mast at the rear mount.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import pybullet as p

__all__ = [
    "DARK_RGBA",
    "GREY_RGBA",
    "JACKAL",
    "ROSBOT_2_PRO",
    "Part",
    "ShapeBounds",
    "build_compound_robot",
    "build_primitive_robot",
]

#: Colours of the realistic robots' dark and grey groups (links 0 and 1).
DARK_RGBA = (0.06, 0.06, 0.07, 1.0)
GREY_RGBA = (0.42, 0.43, 0.45, 1.0)
# A cylinder's axis is its local z; a quarter turn about x lays a wheel on its side.
_QUAT_WHEEL = (math.sin(math.pi / 4), 0.0, 0.0, math.cos(math.pi / 4))
_QUAT_ID = (0.0, 0.0, 0.0, 1.0)
_GROUPS = ("accent", "dark", "grey")
# Added to every shape's bounding box: pybullet meshes a box or cylinder from its convex hull
# (within the nominal size); this keeps the bounds conservative whatever its rounding.
_BOUNDS_PAD_M = 0.002

#: One visual shape of a robot: its link (-1 the base), and the corners ``lo``, ``hi`` of an
#: axis-aligned box in the body frame (m) that contains it. A body's shapes are listed in
#: pybullet's order (link by link, then the shape index within the link).
ShapeBounds = tuple[int, tuple[float, float, float], tuple[float, float, float]]


@dataclass(frozen=True)
class Part:
    """One primitive of a compound robot.

    Attributes:
        shape: ``"box"`` or ``"cylinder"``.
        size: Box: half extents (x, y, z); cylinder: (radius, length).
        position: Centre in the body frame, m.
        group: ``"accent"``, ``"dark"`` or ``"grey"``.
        wheel: Cylinder lying on its side (axis along y), as a wheel.
    """

    shape: str
    size: tuple[float, ...]
    position: tuple[float, float, float]
    group: str
    wheel: bool = False


def _half_extents(shape: str, size, wheel: bool) -> tuple[float, float, float]:
    """Half extents of a box (``size`` = half extents) or a cylinder (``size`` = (radius,
    length); axis along z, or along y for a wheel) in its parent's axes."""
    if shape == "box":
        return tuple(float(v) for v in size)
    radius, half = float(size[0]), 0.5 * float(size[1])
    return (radius, half, radius) if wheel else (radius, radius, half)


def _bounds(link: int, centre, half) -> ShapeBounds:
    lo = tuple(float(c) - h - _BOUNDS_PAD_M for c, h in zip(centre, half, strict=True))
    hi = tuple(float(c) + h + _BOUNDS_PAD_M for c, h in zip(centre, half, strict=True))
    return link, lo, hi


def _wheels(x: float, y: float, radius: float, width: float, hub_radius: float) -> list[Part]:
    out = []
    for sx in (1.0, -1.0):
        for sy in (1.0, -1.0):
            pos = (sx * x, sy * y, radius)
            out.append(Part("cylinder", (radius, width), pos, "dark", wheel=True))
            out.append(Part("cylinder", (hub_radius, width + 0.004), pos, "grey", wheel=True))
    return out


#: The ROSbot 2 PRO (the leader).
ROSBOT_2_PRO: tuple[Part, ...] = (
    Part("box", (0.0985, 0.075, 0.040), (0.0, 0.0, 0.0625), "accent"),  # chassis
    Part("box", (0.100, 0.080, 0.008), (0.0, 0.0, 0.1105), "accent"),  # top cover
    Part("box", (0.003, 0.060, 0.015), (0.1005, 0.0, 0.060), "dark"),  # front sensor panel
    Part("box", (0.003, 0.060, 0.015), (-0.1005, 0.0, 0.060), "dark"),  # rear panel
    *_wheels(0.053, 0.0995, 0.0425, 0.036, 0.020),
    Part("cylinder", (0.038, 0.025), (0.02, 0.0, 0.131), "dark"),  # RPLIDAR A2 base
    Part("cylinder", (0.034, 0.016), (0.02, 0.0, 0.1515), "grey"),  # its rotating head
    Part("box", (0.005, 0.005, 0.040), (-0.065, 0.05, 0.1585), "dark"),  # mast posts
    Part("box", (0.005, 0.005, 0.040), (-0.065, -0.05, 0.1585), "dark"),
    Part("box", (0.015, 0.0825, 0.020), (-0.065, 0.0, 0.200), "dark"),  # Orbbec Astra
    Part("box", (0.002, 0.050, 0.007), (-0.0495, 0.0, 0.200), "grey"),  # its lenses
)

#: The Jackal (every follower).
JACKAL: tuple[Part, ...] = (
    Part("box", (0.210, 0.155, 0.092), (0.0, 0.0, 0.1555), "dark"),  # chassis
    *_wheels(0.131, 0.1878, 0.098, 0.040, 0.045),
    # Fenders, front and rear: top plate, end face and the arches over the wheels.
    *(
        part
        for sx in (1.0, -1.0)
        for part in (
            Part("box", (0.067, 0.215, 0.012), (sx * 0.187, 0.0, 0.238), "accent"),
            Part("box", (0.008, 0.215, 0.040), (sx * 0.246, 0.0, 0.210), "accent"),
            Part("box", (0.067, 0.010, 0.035), (sx * 0.187, 0.205, 0.200), "accent"),
            Part("box", (0.067, 0.010, 0.035), (sx * 0.187, -0.205, 0.200), "accent"),
        )
    ),
    Part("box", (0.120, 0.130, 0.004), (0.0, 0.0, 0.2515), "grey"),  # mounting plate
    Part("cylinder", (0.026, 0.016), (-0.180, 0.126, 0.2555), "dark"),  # GPS puck
    Part("box", (0.010, 0.010, 0.0225), (0.190, 0.0, 0.2725), "dark"),  # camera post
    Part("box", (0.0125, 0.045, 0.0125), (0.1925, 0.0, 0.300), "dark"),  # camera
    Part("box", (0.012, 0.012, 0.060), (-0.120, 0.0, 0.310), "dark"),  # LiDAR mast
    Part("cylinder", (0.0515, 0.072), (-0.120, 0.0, 0.406), "grey"),  # LiDAR puck
)


def _shape_array(client: int, parts: list[Part], rgba) -> int:
    shapes, radii, lengths, extents, positions, orients = [], [], [], [], [], []
    for part in parts:
        if part.shape == "box":
            shapes.append(p.GEOM_BOX)
            radii.append(0.0)
            lengths.append(0.0)
            extents.append(list(part.size))
        else:
            shapes.append(p.GEOM_CYLINDER)
            radii.append(part.size[0])
            lengths.append(part.size[1])
            extents.append([0.0, 0.0, 0.0])
        positions.append(list(part.position))
        orients.append(list(_QUAT_WHEEL if part.wheel else _QUAT_ID))
    return p.createVisualShapeArray(
        shapeTypes=shapes,
        radii=radii,
        lengths=lengths,
        halfExtents=extents,
        rgbaColors=[list(rgba)] * len(shapes),
        visualFramePositions=positions,
        visualFrameOrientations=orients,
        physicsClientId=client,
    )


def _multibody(client: int, base: int, links: list[int]) -> int:
    n = len(links)
    zero, ident = [0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0]
    return p.createMultiBody(
        baseMass=0.0,
        baseCollisionShapeIndex=-1,
        baseVisualShapeIndex=base,
        basePosition=zero,
        linkMasses=[0.0] * n,
        linkCollisionShapeIndices=[-1] * n,
        linkVisualShapeIndices=links,
        linkPositions=[zero] * n,
        linkOrientations=[ident] * n,
        linkInertialFramePositions=[zero] * n,
        linkInertialFrameOrientations=[ident] * n,
        linkParentIndices=[0] * n,
        linkJointTypes=[p.JOINT_FIXED] * n,
        linkJointAxis=[[0.0, 0.0, 1.0]] * n,
        physicsClientId=client,
    )


def build_compound_robot(
    client: int, parts: tuple[Part, ...], rgb
) -> tuple[int, list[ShapeBounds]]:
    """A kinematic body from ``parts``: the accent group is the base (recoloured per
    episode through ``changeVisualShape(body, -1, ...)``), dark and grey are links 0, 1.

    Returns:
        ``(body id, the bounds of its shapes)``.
    """
    by_group = {g: [part for part in parts if part.group == g] for g in _GROUPS}
    base = _shape_array(client, by_group["accent"], (*rgb, 1.0))
    links = [_shape_array(client, by_group["dark"], DARK_RGBA)]
    links.append(_shape_array(client, by_group["grey"], GREY_RGBA))
    shapes = [
        _bounds(link, part.position, _half_extents(part.shape, part.size, part.wheel))
        for link, group in zip((-1, 0, 1), _GROUPS, strict=True)
        for part in by_group[group]
    ]
    return _multibody(client, base, links), shapes


def build_primitive_robot(client: int, size, rgb, leader: bool) -> tuple[int, list[ShapeBounds]]:
    """The primitive style: a coloured body box on four dark wheels (and a dark top plate
    for a Jackal).

    Returns:
        ``(body id, the bounds of its shapes)``.
    """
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
        physicsClientId=client,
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
        rgbaColors=[list(DARK_RGBA)] * len(shapes),
        visualFramePositions=positions,
        visualFrameOrientations=orients,
        physicsClientId=client,
    )
    body_half = (length / 2, body_w / 2, (body_hi - body_lo) / 2)
    bounds = [_bounds(-1, (0.0, 0.0, (body_hi + body_lo) / 2), body_half)]
    for geom, pos, radius, ext in zip(shapes, positions, radii, extents, strict=True):
        if geom == p.GEOM_BOX:
            bounds.append(_bounds(0, pos, ext))
        else:
            bounds.append(_bounds(0, pos, _half_extents("cylinder", (radius, wheel_w), True)))
    return _multibody(client, body, [parts]), bounds
