"""Configuration of the camera world: scene appearance, RGB-D noise and randomisation.

The world itself (robots' dynamics, scenario, camera mount and field of view) is configured
by :class:`lf_env.config.WorldConfig`; these classes only say how it looks and how the
simulated RGB-D sensor degrades the image. Every class checks its values in
``__post_init__`` and raises :class:`ValueError` naming what it received.

Default colours: the leader (ROSbot 2 PRO) is a saturated red, the only strongly saturated
red in the scene, and every follower (a Jackal) has the Jackal's yellow (fenders in the
realistic style, the body box in the primitive one), the only strongly saturated yellow, so
that a colour detector can find either type; the ground is a muted green, the track dark
asphalt with white edge lines, the arena walls a light beige. Props (realistic style) keep
away from both robots' hues.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from lf_env import checks as check

__all__ = [
    "ROBOT_TYPES",
    "SCENE_STYLES",
    "DepthNoiseConfig",
    "ImageNoiseConfig",
    "RenderConfig",
    "SceneConfig",
    "check_camera_arguments",
]

RGB = tuple[float, float, float]


def _rgb(name: str, value: object) -> None:
    check.tuple_of(name, value, 3, check.probability, "(red, green, blue) in [0, 1]")


#: Values of :attr:`SceneConfig.style`.
SCENE_STYLES = ("realistic", "primitive")
#: The robots' looks, by type index: 0 the leader's (ROSbot 2 PRO), 1 a follower's (Jackal).
#: Follower 1's camera sees type 0, follower k >= 2's sees type 1.
ROBOT_TYPES = ("rosbot", "jackal")


@dataclass(frozen=True)
class SceneConfig:
    """Geometry and base colours of the rendered world (all sizes in metres).

    ``style`` chooses the look (:mod:`lf_env.bullet.robots`, :mod:`lf_env.bullet.surroundings`):

    * ``"realistic"`` (default): a ROSbot 2 PRO leader and Jackal followers built from
      compound primitives with their datasheets' sizes (chassis, wheels, fenders or cover,
      sensor mast), textured grass, asphalt, lines and concrete walls, a sky, and with
      ``props`` crates, bollards, trees and buildings;
    * ``"primitive"``: a coloured box per robot (``leader_size_m``, ``follower_size_m``) on a
      flat-coloured track, cheaper to render (the surrogate presets,
      :data:`lf_env.config.SENSOR_PRESETS`, are fitted on the realistic scene).

    Attributes:
        style: ``"realistic"`` or ``"primitive"`` (:data:`SCENE_STYLES`).
        leader_size_m: Leader body length, width, height (primitive style; the realistic
            ROSbot has its datasheet's 0.200 x 0.235 x 0.220).
        follower_size_m: Follower body length, width, height (primitive style; the
            realistic Jackal has 0.508 x 0.430 x 0.250, plus its sensor mast).
        leader_rgb: Base colour of the leader's body (realistic: chassis and cover).
        follower_rgb: Body colours of followers 1, 2, ... (cycled for longer chains;
            realistic: the fenders). Every follower is a Jackal: one colour by default.
        ground_rgb: Colour of the ground.
        track_rgb: Colour of the track's surface.
        line_rgb: Colour of the track's edge lines (and, realistic, its dashed centre line).
        wall_rgb: Colour of the arena walls.
        sky_rgb: Colour of the sky at the horizon (realistic; the primitive scene's
            background stays the renderer's white).
        track_width_m: Width of the drawn track (the leader drives its centre line).
        line_width_m: Width of each edge line.
        arena_margin_m: Ground extends this far beyond the track on every side; walls stand
            at its border.
        wall_height_m: Height of the arena walls.
        track_points: Points along the track's centre line used to draw it.
        texture_tile_m: Size of one texture tile on the ground, track and walls (realistic).
        props: Place the props (realistic).
        props_seed: Seed of the props' layout (fixed per scene, not per episode).
        num_crates: Wooden crates between the track and the walls.
        num_bollards: Bollards between the track and the walls.
        num_trees: Trees beyond the walls.
        num_buildings: Brick buildings beyond the trees.
    """

    style: str = "realistic"
    leader_size_m: tuple[float, float, float] = (0.24, 0.20, 0.15)
    follower_size_m: tuple[float, float, float] = (0.51, 0.43, 0.25)
    leader_rgb: RGB = (0.85, 0.06, 0.06)
    follower_rgb: tuple[RGB, ...] = ((0.95, 0.75, 0.05),)
    ground_rgb: RGB = (0.42, 0.48, 0.38)
    track_rgb: RGB = (0.22, 0.22, 0.24)
    line_rgb: RGB = (0.92, 0.92, 0.92)
    wall_rgb: RGB = (0.78, 0.74, 0.66)
    sky_rgb: RGB = (0.72, 0.80, 0.90)
    track_width_m: float = 1.8
    line_width_m: float = 0.06
    arena_margin_m: float = 6.0
    wall_height_m: float = 0.8
    track_points: int = 80
    texture_tile_m: float = 2.0
    props: bool = True
    props_seed: int = 0
    num_crates: int = 8
    num_bollards: int = 10
    num_trees: int = 16
    num_buildings: int = 4

    def __post_init__(self) -> None:
        check.choice("style", self.style, SCENE_STYLES)
        for name in ("leader_size_m", "follower_size_m"):
            check.tuple_of(name, getattr(self, name), 3, check.positive, "(length, width, height)")
        for name in ("leader_rgb", "ground_rgb", "track_rgb", "line_rgb", "wall_rgb", "sky_rgb"):
            _rgb(name, getattr(self, name))
        if not isinstance(self.follower_rgb, tuple) or len(self.follower_rgb) == 0:
            raise ValueError(
                f"follower_rgb must be a non-empty tuple of RGB, got {self.follower_rgb!r}"
            )
        for colour in self.follower_rgb:
            _rgb("follower_rgb", colour)
        for name in (
            "track_width_m",
            "line_width_m",
            "arena_margin_m",
            "wall_height_m",
            "texture_tile_m",
        ):
            check.positive(name, getattr(self, name))
        if self.line_width_m * 2 >= self.track_width_m:
            raise ValueError(
                f"line_width_m must be < track_width_m / 2, got {self.line_width_m!r} "
                f"with track_width_m={self.track_width_m!r}"
            )
        check.int_at_least("track_points", self.track_points, 16)
        check.flag("props", self.props)
        for name in ("props_seed", "num_crates", "num_bollards", "num_trees", "num_buildings"):
            check.int_at_least(name, getattr(self, name), 0)


@dataclass(frozen=True)
class DepthNoiseConfig:
    """Degradation of the metric depth image (an active-stereo RGB-D sensor's error model).

    A stereo sensor measures disparity; a disparity error maps to a depth error that grows
    with the square of the depth z. Noise is therefore ``z^2`` times the sum of a per-pixel
    component and a spatially smooth one (a coarse grid of normals, bilinearly upsampled,
    drawn anew each frame), plus a small constant floor. Pixels outside
    ``[min_range_m, max_range_m]`` (including those that see no surface), a random fraction
    of the rest, and a fraction of the pixels at depth discontinuities ("flying pixels")
    have no measurement and are set to **0.0**, as RealSense / Kinect drivers do.

    Attributes:
        enabled: Apply noise (False: exact depth, still with out-of-range pixels set to 0).
        floor_std_m: Constant per-pixel std, m.
        pixel_std_quad: Per-pixel std coefficient, 1/m (std = coeff * z^2).
        smooth_std_quad: Std coefficient of the spatially smooth component, 1/m.
        smooth_grid: Rows and columns of the smooth component's coarse grid.
        min_range_m: Closest measurable depth, m.
        max_range_m: Farthest measurable depth, m.
        dropout_prob: Probability that a valid pixel is missing.
        edge_dropout_prob: Probability that a pixel at a depth discontinuity is missing.
        edge_jump_rel: A pixel is at a discontinuity when a 4-neighbour's depth differs by
            more than this fraction of its own depth.
    """

    enabled: bool = True
    floor_std_m: float = 0.002
    pixel_std_quad: float = 0.008
    smooth_std_quad: float = 0.004
    smooth_grid: tuple[int, int] = (3, 4)
    min_range_m: float = 0.15
    max_range_m: float = 8.0
    dropout_prob: float = 0.01
    edge_dropout_prob: float = 0.35
    edge_jump_rel: float = 0.1

    def __post_init__(self) -> None:
        check.flag("enabled", self.enabled)
        for name in ("floor_std_m", "pixel_std_quad", "smooth_std_quad"):
            check.non_negative(name, getattr(self, name))
        check.tuple_of("smooth_grid", self.smooth_grid, 2, _grid_size, "(rows, cols)")
        check.positive("min_range_m", self.min_range_m)
        check.positive("max_range_m", self.max_range_m)
        if self.min_range_m >= self.max_range_m:
            raise ValueError(
                f"min_range_m must be < max_range_m, got {self.min_range_m!r} >= "
                f"{self.max_range_m!r}"
            )
        check.probability("dropout_prob", self.dropout_prob)
        check.probability("edge_dropout_prob", self.edge_dropout_prob)
        check.positive("edge_jump_rel", self.edge_jump_rel)


def _grid_size(name: str, value: object) -> None:
    check.int_at_least(name, value, 2)


@dataclass(frozen=True)
class ImageNoiseConfig:
    """Degradation and randomisation of the RGB image.

    Per episode (on reset), when ``randomize`` is True: the light's direction, the ambient,
    diffuse and specular coefficients, and every object's colour (a per-channel gain of
    ``1 +- colour_jitter``; the leader's hue is kept within ``leader_hue_jitter``) are
    drawn anew. Per frame: a global exposure gain ``1 +- exposure_jitter`` and Gaussian
    pixel noise of std ``pixel_std`` (intensity levels out of 255).

    Attributes:
        randomize: Draw lighting and colours per episode (False: the defaults, fixed).
        pixel_std: Std of the per-pixel RGB noise, intensity levels.
        exposure_jitter: Half width of the per-frame global gain.
        colour_jitter: Half width of the per-episode per-channel colour gain.
        leader_hue_jitter: Half width of the leader's per-channel gain (kept small so its
            colour stays distinctive).
        light_elevation_deg: Range of the light's elevation above the horizon, degrees.
        ambient_range: Range of the ambient coefficient.
        diffuse_range: Range of the diffuse coefficient.
        specular_range: Range of the specular coefficient.
        shadows: Let the tiny renderer cast shadows (slower, about 2x).
    """

    randomize: bool = True
    pixel_std: float = 2.0
    exposure_jitter: float = 0.05
    colour_jitter: float = 0.12
    leader_hue_jitter: float = 0.06
    light_elevation_deg: tuple[float, float] = (25.0, 85.0)
    ambient_range: tuple[float, float] = (0.45, 0.75)
    diffuse_range: tuple[float, float] = (0.3, 0.6)
    specular_range: tuple[float, float] = (0.0, 0.15)
    shadows: bool = False

    def __post_init__(self) -> None:
        for name in ("randomize", "shadows"):
            check.flag(name, getattr(self, name))
        check.non_negative("pixel_std", self.pixel_std)
        for name in ("exposure_jitter", "colour_jitter", "leader_hue_jitter"):
            value = getattr(self, name)
            check.non_negative(name, value)
            if value >= 1:
                raise ValueError(f"{name} must be < 1, got {value!r}")
        check.interval("light_elevation_deg", self.light_elevation_deg, 0.0, 90.0)
        for name in ("ambient_range", "diffuse_range", "specular_range"):
            check.interval(name, getattr(self, name), 0.0, 2.0)


@dataclass(frozen=True)
class RenderConfig:
    """Everything the camera world adds to a :class:`~lf_env.config.WorldConfig`.

    Attributes:
        scene: Geometry and colours.
        depth: Depth-image degradation.
        image: RGB degradation and randomisation.
        near_m: Near clipping plane of the projection, m.
        far_m: Far clipping plane, m (pixels beyond it see no surface).
    """

    scene: SceneConfig = field(default_factory=SceneConfig)
    depth: DepthNoiseConfig = field(default_factory=DepthNoiseConfig)
    image: ImageNoiseConfig = field(default_factory=ImageNoiseConfig)
    near_m: float = 0.05
    far_m: float = 30.0

    def __post_init__(self) -> None:
        for name, cls in (
            ("scene", SceneConfig),
            ("depth", DepthNoiseConfig),
            ("image", ImageNoiseConfig),
        ):
            check.instance_of(name, getattr(self, name), cls)
        check.positive("near_m", self.near_m)
        check.positive("far_m", self.far_m)
        if self.near_m >= self.far_m:
            raise ValueError(f"near_m must be < far_m, got {self.near_m!r} >= {self.far_m!r}")
        if self.depth.max_range_m > self.far_m:
            raise ValueError(
                f"depth.max_range_m ({self.depth.max_range_m!r}) must be <= far_m ({self.far_m!r})"
            )

    @classmethod
    def clean(cls) -> RenderConfig:
        """No noise and no randomisation (exact images, for tests and debugging)."""
        return cls(
            depth=DepthNoiseConfig(enabled=False, dropout_prob=0.0, edge_dropout_prob=0.0),
            image=ImageNoiseConfig(randomize=False, pixel_std=0.0, exposure_jitter=0.0),
        )


def check_camera_arguments(render_mode: str | None, render_config: object) -> None:
    """Validate the arguments the camera envs share (a clear ValueError otherwise)."""
    check.choice("render_mode", render_mode, (None, "rgb_array", "human"))
    if render_config is not None:
        check.instance_of("render_config", render_config, RenderConfig)
