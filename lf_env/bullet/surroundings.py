"""The static world around the robots: ground, oval track, edge lines, walls and props.

Two styles (:attr:`lf_env.bullet.config.SceneConfig.style`):

* ``"primitive"``: flat-coloured boxes and strips (the first camera world's, kept bit for
  bit);
* ``"realistic"``: textured meshes (procedural detail maps of
  :mod:`lf_env.bullet.textures`, tiled every ``texture_tile_m``): grass, asphalt with white
  edge lines and a dashed centre line, concrete walls, and, with ``props``, crates and
  bollards between the track and the walls, trees and brick buildings beyond them.

Every builder returns a :class:`Built`: the bodies by group and each body's bounding box
(the scene makes a body transparent for a frame that cannot see it,
:class:`lf_env.bullet.scene.Scene`); the groups ``ground``, ``track``, ``line`` and ``wall``
are recoloured per episode (:meth:`lf_env.bullet.scene.Scene.apply_appearance`), the props
keep their colours (the lighting still changes). The long bands (track, lines) are cut into
pieces of :data:`PIECE_QUADS` quads and each prop (crate, bollard, trunk, crown, building)
is a body of its own, in the order the whole would have been drawn, so that what a camera
cannot see can be left out; the tiny renderer draws triangle by triangle, so the images are
those of one body per group.
Geometry is triangulated counter-clockwise seen from outside: the tiny renderer culls back
faces.
"""

from __future__ import annotations

import math

import numpy as np
import pybullet as p

from lf_env.bullet.config import SceneConfig
from lf_env.bullet.textures import texture_path
from lf_env.config import WorldConfig
from lf_env.scenarios import track_centerline

__all__ = ["PIECE_QUADS", "Built", "arena_bounds", "build_primitive", "build_realistic"]

#: Quads of a track or line band per body (about 8.8 m of the default track).
PIECE_QUADS = 20
# Added to every body's bounding box: a primitive box is meshed from its convex hull,
# within its nominal size; this keeps the bounds conservative whatever its rounding.
_BOUNDS_PAD_M = 0.002


class Built:
    """Bodies of the static world, by group, with each body's bounding box.

    Attributes:
        groups: ``{group: [body ids]}`` in creation (= drawing) order.
        bounds: ``{body id: [2, 3]}`` corners ``(lo, hi)`` of an axis-aligned box (world, m)
            that contains the body.
        colours: ``{body id: [4]}`` the RGBA it was created with.
    """

    def __init__(self) -> None:
        self.groups: dict[str, list[int]] = {}
        self.bounds: dict[int, np.ndarray] = {}
        self.colours: dict[int, list[float]] = {}

    def add(self, group: str, body: int, lo, hi, rgb) -> None:
        """Record ``body`` in ``group``, lying in the box ``[lo, hi]``, created with ``rgb``."""
        self.groups.setdefault(group, []).append(body)
        self.bounds[body] = np.stack([np.asarray(lo, float), np.asarray(hi, float)])
        self.bounds[body] += np.array([[-_BOUNDS_PAD_M], [_BOUNDS_PAD_M]])
        self.colours[body] = [*map(float, rgb), 1.0]

    def add_box(self, group: str, body: int, centre, half, rgb) -> None:
        """:meth:`add` for a box of half extents ``half`` around ``centre``."""
        c, h = np.asarray(centre, float), np.asarray(half, float)
        self.add(group, body, c - h, c + h, rgb)


def arena_bounds(world: WorldConfig, scene: SceneConfig) -> tuple[np.ndarray, np.ndarray]:
    """``(lo [2], hi [2])`` corners of the ground; the walls stand on its border."""
    track = track_centerline(world.scenario, scene.track_points)
    lo = track.min(axis=0) - scene.track_width_m / 2 - scene.arena_margin_m
    hi = track.max(axis=0) + scene.track_width_m / 2 + scene.arena_margin_m
    return lo, hi


def _body(client: int, visual: int, position=(0.0, 0.0, 0.0)) -> int:
    return p.createMultiBody(
        baseMass=0.0,
        baseCollisionShapeIndex=-1,
        baseVisualShapeIndex=visual,
        basePosition=list(position),
        physicsClientId=client,
    )


def _normals_of(centre: np.ndarray) -> np.ndarray:
    """Unit left normals ``[n, 2]`` of a closed polyline (first point = last point)."""
    tangent = np.gradient(centre, axis=0)
    tangent[0] = tangent[-1] = centre[1] - centre[-2]
    tangent /= np.linalg.norm(tangent, axis=1, keepdims=True)
    return np.stack([-tangent[:, 1], tangent[:, 0]], axis=1)


def _strip(
    client: int, built: Built, group: str, centre: np.ndarray, left: float, right: float, z, rgb
) -> None:
    """A flat band between lateral offsets ``left`` and ``right`` of a closed polyline, in
    bodies of :data:`PIECE_QUADS` quads."""
    normal = _normals_of(centre)
    a = centre + left * normal
    b = centre + right * normal
    n = centre.shape[0]
    verts = np.empty((2 * n, 3))
    verts[0::2, :2], verts[1::2, :2] = a, b
    verts[:, 2] = z
    for first in range(0, n - 1, PIECE_QUADS):
        last = min(first + PIECE_QUADS, n - 1)  # quads [first, last)
        idx = []
        for i in range(first, last):
            q0, q1, q2, q3 = 2 * i, 2 * i + 1, 2 * i + 2, 2 * i + 3
            # Counter-clockwise seen from above: the tiny renderer culls back faces.
            idx += [q0, q2, q1, q1, q2, q3]
        piece = verts[2 * first : 2 * last + 2]
        vis = p.createVisualShape(
            p.GEOM_MESH,
            vertices=piece.tolist(),
            indices=[k - 2 * first for k in idx],
            normals=[[0.0, 0.0, 1.0]] * len(piece),
            rgbaColor=[*rgb, 1.0],
            physicsClientId=client,
        )
        built.add(group, _body(client, vis), piece.min(axis=0), piece.max(axis=0), rgb)


def build_primitive(client: int, world: WorldConfig, sc: SceneConfig) -> Built:
    """Ground box, four wall boxes, the track and its two edge lines, flat colours."""
    track = track_centerline(world.scenario, sc.track_points)
    lo, hi = arena_bounds(world, sc)
    centre = (lo + hi) / 2
    half = (hi - lo) / 2
    built = Built()
    ground = p.createVisualShape(
        p.GEOM_BOX,
        halfExtents=[half[0], half[1], 0.01],
        rgbaColor=[*sc.ground_rgb, 1.0],
        physicsClientId=client,
    )
    at = (centre[0], centre[1], -0.01)
    built.add_box("ground", _body(client, ground, at), at, (half[0], half[1], 0.01), sc.ground_rgb)
    t, hh = 0.1, sc.wall_height_m / 2
    for axis in (0, 1):
        for sign in (-1.0, 1.0):
            ext = [t, half[1] + t, hh] if axis == 0 else [half[0] + t, t, hh]
            pos = [centre[0], centre[1], hh]
            pos[axis] += sign * (half[axis] + t)
            vis = p.createVisualShape(
                p.GEOM_BOX, halfExtents=ext, rgbaColor=[*sc.wall_rgb, 1.0], physicsClientId=client
            )
            built.add_box("wall", _body(client, vis, pos), pos, ext, sc.wall_rgb)
    w, lw = sc.track_width_m / 2, sc.line_width_m
    _strip(client, built, "track", track, -w, w, 0.002, sc.track_rgb)
    _strip(client, built, "line", track, w - lw, w, 0.004, sc.line_rgb)
    _strip(client, built, "line", track, -w, -w + lw, 0.004, sc.line_rgb)
    return built


# ------------------------------------------------------------------ realistic meshes
class _Mesh:
    """Triangles being collected for one visual shape (vertices, uvs, normals, indices)."""

    def __init__(self) -> None:
        self.verts: list[list[float]] = []
        self.uvs: list[list[float]] = []
        self.normals: list[list[float]] = []
        self.idx: list[int] = []

    def quad(self, corners: np.ndarray, uvs: np.ndarray, normal) -> None:
        """Corners ``[4, 3]`` counter-clockwise seen from the side ``normal`` points to."""
        k = len(self.verts)
        self.verts += np.asarray(corners, float).tolist()
        self.uvs += np.asarray(uvs, float).tolist()
        self.normals += [list(map(float, normal))] * 4
        self.idx += [k, k + 1, k + 2, k, k + 2, k + 3]

    def box(self, centre, half, tile_m: float, top: bool = True) -> None:
        """The sides (and top) of an axis-aligned box, texture tiled every ``tile_m``."""
        c, h = np.asarray(centre, float), np.asarray(half, float)
        faces = [(0, 1), (0, -1), (1, 1), (1, -1)] + ([(2, 1)] if top else [])
        for axis, sign in faces:
            n = np.zeros(3)
            n[axis] = sign
            # (u, v) axes with u x v = n, so the corners below run counter-clockwise.
            v_axis = 2 if axis != 2 else 1
            v = np.zeros(3)
            v[v_axis] = 1.0
            u = np.cross(v, n)
            fc = c + n * h[axis]
            hu, hv = float(np.abs(u) @ h), float(h[v_axis])
            corners = [fc + su * hu * u + sv * hv * v for su, sv in ((-1, -1), (1, -1), (1, 1))]
            corners.append(fc - hu * u + hv * v)
            su, sv = 2 * hu / tile_m, 2 * hv / tile_m
            self.quad(np.array(corners), np.array([[0, 0], [su, 0], [su, sv], [0, sv]]), n)

    def cone(self, base_centre, radius: float, height: float, sides: int = 8) -> None:
        """A low-poly cone (its sides only), apex up."""
        c = np.asarray(base_centre, float)
        apex = c + [0.0, 0.0, height]
        for k in range(sides):
            a0, a1 = 2 * math.pi * k / sides, 2 * math.pi * (k + 1) / sides
            p0 = c + radius * np.array([math.cos(a0), math.sin(a0), 0.0])
            p1 = c + radius * np.array([math.cos(a1), math.sin(a1), 0.0])
            mid = 0.5 * (a0 + a1)
            n = np.array([math.cos(mid), math.sin(mid), radius / height])
            n /= np.linalg.norm(n)
            j = len(self.verts)
            self.verts += [p0.tolist(), p1.tolist(), apex.tolist()]
            self.uvs += [[0.0, 0.0], [1.0, 0.0], [0.5, 1.0]]
            self.normals += [n.tolist()] * 3
            self.idx += [j, j + 1, j + 2]

    def prism(self, base_centre, radius: float, height: float, sides: int = 8) -> None:
        """A low-poly upright cylinder (sides and top)."""
        c = np.asarray(base_centre, float)
        top = c + [0.0, 0.0, height]
        for k in range(sides):
            a0, a1 = 2 * math.pi * k / sides, 2 * math.pi * (k + 1) / sides
            d0 = np.array([math.cos(a0), math.sin(a0), 0.0])
            d1 = np.array([math.cos(a1), math.sin(a1), 0.0])
            mid = 0.5 * (a0 + a1)
            n = [math.cos(mid), math.sin(mid), 0.0]
            quad = [c + radius * d0, c + radius * d1, top + radius * d1, top + radius * d0]
            self.quad(np.array(quad), np.array([[0, 0], [1, 0], [1, 1], [0, 1]]), n)
            j = len(self.verts)
            self.verts += [top.tolist(), (top + radius * d0).tolist(), (top + radius * d1).tolist()]
            self.uvs += [[0.5, 0.5], [0.0, 0.0], [1.0, 0.0]]
            self.normals += [[0.0, 0.0, 1.0]] * 3
            self.idx += [j, j + 1, j + 2]

    def split(self, triangles: int) -> list[_Mesh]:
        """The same triangles, in order, as meshes of at most ``triangles`` each."""
        tris = np.asarray(self.idx).reshape(-1, 3)
        out = []
        for first in range(0, len(tris), triangles):
            piece = tris[first : first + triangles]
            used = np.unique(piece)
            mesh = _Mesh()
            mesh.verts = [self.verts[v] for v in used]
            mesh.uvs = [self.uvs[v] for v in used]
            mesh.normals = [self.normals[v] for v in used]
            mesh.idx = np.searchsorted(used, piece.ravel()).tolist()
            out.append(mesh)
        return out

    def add_to(self, built: Built, group: str, client: int, rgb, texture=None) -> None:
        """Create the body (:meth:`body`) and record it with its bounding box."""
        verts = np.asarray(self.verts)
        body = self.body(client, rgb, texture)
        built.add(group, body, verts.min(axis=0), verts.max(axis=0), rgb)

    def body(self, client: int, rgb, texture: int | None = None) -> int:
        vis = p.createVisualShape(
            p.GEOM_MESH,
            vertices=self.verts,
            indices=self.idx,
            uvs=self.uvs,
            normals=self.normals,
            rgbaColor=[*map(float, rgb), 1.0],
            physicsClientId=client,
        )
        body = _body(client, vis)
        if texture is not None:
            p.changeVisualShape(body, -1, textureUniqueId=texture, physicsClientId=client)
        return body


def _band(centre: np.ndarray, left: float, right: float, z: float, tile_m: float) -> _Mesh:
    """A textured band along a closed polyline: u along the arc, v across."""
    normal = _normals_of(centre)
    a, b = centre + left * normal, centre + right * normal
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(centre, axis=0), axis=1))])
    mesh = _Mesh()
    for i in range(centre.shape[0] - 1):
        corners = np.array([[*a[i], z], [*b[i], z], [*b[i + 1], z], [*a[i + 1], z]])
        u0, u1 = arc[i] / tile_m, arc[i + 1] / tile_m
        v0, v1 = left / tile_m, right / tile_m
        uv = np.array([[u0, v0], [u0, v1], [u1, v1], [u1, v0]])
        # a -> b -> b' -> a' runs clockwise seen from above when b is right of a.
        if right > left:
            corners, uv = corners[::-1], uv[::-1]
        mesh.quad(corners, uv, (0.0, 0.0, 1.0))
    return mesh


def _dashes(centre: np.ndarray, every_m: float, length_m: float, width_m: float) -> _Mesh:
    """Dashes of the centre line: ``length_m`` long, one every ``every_m`` of arc."""
    seg = np.linalg.norm(np.diff(centre, axis=0), axis=1)
    arc = np.concatenate([[0.0], np.cumsum(seg)])
    normal = _normals_of(centre)
    mesh = _Mesh()
    hw = width_m / 2
    for s0 in np.arange(0.0, arc[-1] - length_m, every_m):
        ss = np.array([s0, s0 + length_m])
        pts = np.stack([np.interp(ss, arc, centre[:, k]) for k in (0, 1)], axis=1)
        nrm = np.stack([np.interp(ss, arc, normal[:, k]) for k in (0, 1)], axis=1)
        nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
        corners = [
            [*(pts[0] - hw * nrm[0]), 0.004],
            [*(pts[1] - hw * nrm[1]), 0.004],
            [*(pts[1] + hw * nrm[1]), 0.004],
            [*(pts[0] + hw * nrm[0]), 0.004],
        ]
        mesh.quad(np.array(corners), np.zeros((4, 2)), (0.0, 0.0, 1.0))
    return mesh


def _scatter(
    rng: np.random.Generator,
    n: int,
    lo: np.ndarray,
    hi: np.ndarray,
    keep,
    spacing_m: float,
) -> np.ndarray:
    """Up to ``n`` points ``[k, 2]`` in the box [lo, hi] where ``keep(point)`` holds, at
    least ``spacing_m`` apart (rejection sampling, deterministic for the generator)."""
    out: list[np.ndarray] = []
    for _ in range(50 * n):
        if len(out) == n:
            break
        q = rng.uniform(lo, hi)
        if keep(q) and all(np.linalg.norm(q - o) >= spacing_m for o in out):
            out.append(q)
    return np.array(out).reshape(-1, 2)


def build_realistic(client: int, world: WorldConfig, sc: SceneConfig) -> Built:
    """Textured grass, asphalt track with edge and centre lines, concrete walls, props.

    Bodies are created nearest-first (lines, track, props beside the track, ground, walls,
    trees, buildings): the tiny renderer draws in creation order and skips the shading of a
    pixel already covered by something nearer, so the ground under the track and the track
    under its lines cost little.
    """
    tex = {
        name: p.loadTexture(str(texture_path(name)), physicsClientId=client)
        for name in ("grass", "asphalt", "concrete", "wood", "brick")
    }
    track = track_centerline(world.scenario, sc.track_points)
    lo, hi = arena_bounds(world, sc)
    tile = sc.texture_tile_m
    w, lw = sc.track_width_m / 2, sc.line_width_m
    built = Built()
    lines = [_band(track, w - lw, w, 0.004, tile), _band(track, -w, -w + lw, 0.004, tile)]
    lines.append(_dashes(track, 1.2, 0.6, 0.05))
    for mesh in lines:
        for piece in mesh.split(2 * PIECE_QUADS):
            piece.add_to(built, "line", client, sc.line_rgb)
    for piece in _band(track, -w, w, 0.002, tile).split(2 * PIECE_QUADS):
        piece.add_to(built, "track", client, sc.track_rgb, tex["asphalt"])
    rng = np.random.default_rng(sc.props_seed)
    if sc.props:
        _props_inside(client, built, sc, track, lo, hi, tex, rng)
    ground = _Mesh()
    # A grid of cells (the tiny renderer interpolates uvs per triangle, so small cells
    # keep the texture's scale right in perspective).
    nx = max(1, int(math.ceil((hi[0] - lo[0]) / (2 * tile))))
    ny = max(1, int(math.ceil((hi[1] - lo[1]) / (2 * tile))))
    xs, ys = np.linspace(lo[0], hi[0], nx + 1), np.linspace(lo[1], hi[1], ny + 1)
    for i in range(nx):
        for j in range(ny):
            x0, x1, y0, y1 = xs[i], xs[i + 1], ys[j], ys[j + 1]
            corners = np.array([[x0, y0, 0.0], [x1, y0, 0.0], [x1, y1, 0.0], [x0, y1, 0.0]])
            ground.quad(corners, corners[:, :2] / tile, (0.0, 0.0, 1.0))
    ground.add_to(built, "ground", client, sc.ground_rgb, tex["grass"])
    walls = _Mesh()
    t, hh = 0.1, sc.wall_height_m / 2
    centre, half = (lo + hi) / 2, (hi - lo) / 2
    for axis in (0, 1):
        for sign in (-1.0, 1.0):
            ext = [t, half[1] + t, hh] if axis == 0 else [half[0] + t, t, hh]
            pos = [centre[0], centre[1], hh]
            pos[axis] += sign * (half[axis] + t)
            walls.box(pos, ext, tile)
    walls.add_to(built, "wall", client, sc.wall_rgb, tex["concrete"])
    if sc.props:
        _props_outside(client, built, sc, lo, hi, tex, rng)
    return built


def _props_inside(client, built, sc, track, lo, hi, tex, rng) -> None:
    """Crates and bollards between the track (at least 1 m off its edge) and the walls, a
    body each."""
    clear = sc.track_width_m / 2 + 1.0

    def off_track(q) -> bool:
        return bool(np.min(np.linalg.norm(track - q, axis=1)) > clear)

    inner_lo, inner_hi = lo + 0.6, hi - 0.6
    for q in _scatter(rng, sc.num_crates, inner_lo, inner_hi, off_track, 1.5):
        s = float(rng.uniform(0.2, 0.3))
        crate = _Mesh()
        crate.box((q[0], q[1], s), (s, s, s), 2 * s)
        crate.add_to(built, "crate", client, (0.62, 0.55, 0.45), tex["wood"])
    for q in _scatter(rng, sc.num_bollards, inner_lo, inner_hi, off_track, 1.0):
        bollard = _Mesh()
        bollard.prism((q[0], q[1], 0.0), 0.06, 0.75)
        bollard.add_to(built, "bollard", client, (0.30, 0.31, 0.33))


def _props_outside(client, built, sc, lo, hi, tex, rng) -> None:
    """Trees beyond the walls, brick buildings beyond the trees, a body each (a tree's
    trunk and crown two: all trunks are drawn before all crowns)."""

    def outside(q) -> bool:
        return bool(np.any(q < lo - 0.8) or np.any(q > hi + 0.8))

    trunks, crowns = [], []
    for q in _scatter(rng, sc.num_trees, lo - 5.0, hi + 5.0, outside, 2.5):
        height = float(rng.uniform(2.5, 4.5))
        trunk, crown = _Mesh(), _Mesh()
        trunk.prism((q[0], q[1], 0.0), 0.12, 0.35 * height, sides=6)
        crown.cone((q[0], q[1], 0.3 * height), 0.35 * height, 0.55 * height)
        crown.cone((q[0], q[1], 0.55 * height), 0.25 * height, 0.45 * height)
        trunks.append(trunk)
        crowns.append(crown)
    for trunk in trunks:
        trunk.add_to(built, "trunk", client, (0.36, 0.30, 0.24))
    for crown in crowns:
        crown.add_to(built, "crown", client, (0.18, 0.36, 0.17))

    def far(q) -> bool:
        return bool(np.any(q < lo - 6.0) or np.any(q > hi + 6.0))

    for q in _scatter(rng, sc.num_buildings, lo - 12.0, hi + 12.0, far, 9.0):
        half = rng.uniform([2.0, 2.0, 1.5], [4.0, 4.0, 3.5])
        building = _Mesh()
        building.box((q[0], q[1], half[2]), half, 2.0)
        building.add_to(built, "building", client, (0.66, 0.42, 0.34), tex["brick"])
