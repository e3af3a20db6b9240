"""Pure RGB-D degradation and appearance randomisation (numpy only, no pybullet).

Every function takes its randomness as a :class:`numpy.random.Generator`, so the same
generator state gives the same images, bit for bit. A frame needs about 28,000 normals;
they are Box-Muller normals from the generator's raw 64-bit words
(:func:`standard_normal`), at about half the cost of numpy's float32 normals, with the
same distribution (``tests/test_bullet.py`` checks it against numpy's).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from lf_env.bullet.config import DepthNoiseConfig, ImageNoiseConfig, SceneConfig

__all__ = [
    "Appearance",
    "degrade_depth",
    "degrade_rgb",
    "sample_appearance",
    "standard_normal",
]


@dataclass(frozen=True)
class Appearance:
    """Colours and lighting of one episode.

    Attributes:
        leader_rgb: ``[3]`` leader body colour in [0, 1].
        follower_rgb: ``[N, 3]`` follower body colours.
        ground_rgb, track_rgb, line_rgb, wall_rgb: ``[3]`` colours of the static scene.
        light_direction: ``[3]`` unit vector toward the light (world frame).
        ambient: Ambient coefficient of the tiny renderer.
        diffuse: Diffuse coefficient.
        specular: Specular coefficient.
        sky_rgb: ``[3]`` colour of the sky at the horizon, or None (the primitive scene:
            the renderer's white background).
    """

    leader_rgb: np.ndarray
    follower_rgb: np.ndarray
    ground_rgb: np.ndarray
    track_rgb: np.ndarray
    line_rgb: np.ndarray
    wall_rgb: np.ndarray
    light_direction: np.ndarray
    ambient: float
    diffuse: float
    specular: float
    sky_rgb: np.ndarray | None = None


def _followers(scene: SceneConfig, num_followers: int) -> np.ndarray:
    palette = scene.follower_rgb
    return np.array([palette[i % len(palette)] for i in range(num_followers)], dtype=float)


def sample_appearance(
    rng: np.random.Generator | None,
    scene: SceneConfig,
    image: ImageNoiseConfig,
    num_followers: int,
) -> Appearance:
    """Draw one episode's colours and lighting.

    Args:
        rng: Source of randomness; ``None`` (or ``image.randomize`` False) gives the
            default appearance.
        scene: Base colours.
        image: Randomisation ranges.
        num_followers: N.

    Returns:
        The appearance.
    """
    followers = _followers(scene, num_followers)
    statics = [np.array(c, dtype=float) for c in (scene.ground_rgb, scene.track_rgb)]
    statics += [np.array(c, dtype=float) for c in (scene.line_rgb, scene.wall_rgb)]
    leader = np.array(scene.leader_rgb, dtype=float)
    sky = np.array(scene.sky_rgb, dtype=float) if scene.style == "realistic" else None
    if rng is None or not image.randomize:
        el, az = np.radians(60.0), np.radians(45.0)
        direction = np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
        return Appearance(leader, followers, *statics, direction, 0.6, 0.35, 0.05, sky)

    def gain(width: float, size: int) -> np.ndarray:
        return 1.0 + width * rng.uniform(-1.0, 1.0, size=(size, 3))

    leader = np.clip(leader * gain(image.leader_hue_jitter, 1)[0], 0.0, 1.0)
    followers = np.clip(followers * gain(image.colour_jitter, num_followers), 0.0, 1.0)
    gains = gain(image.colour_jitter, 4)
    statics = [np.clip(c * g, 0.0, 1.0) for c, g in zip(statics, gains, strict=True)]
    el = np.radians(rng.uniform(*image.light_elevation_deg))
    az = rng.uniform(-np.pi, np.pi)
    direction = np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
    ambient = float(rng.uniform(*image.ambient_range))
    diffuse = float(rng.uniform(*image.diffuse_range))
    specular = float(rng.uniform(*image.specular_range))
    if sky is not None:
        # Drawn last, and only for the realistic scene: the primitive scene's draws (and so
        # its images, for the same seed) are those of before the sky existed.
        sky = np.clip(sky * gain(image.colour_jitter, 1)[0], 0.0, 1.0)
    return Appearance(leader, followers, *statics, direction, ambient, diffuse, specular, sky)


def _words(rng: np.random.Generator, count: int) -> np.ndarray:
    """``[count]`` uint32: independent uniform 32-bit integers, two per raw 64-bit word."""
    return rng.bit_generator.random_raw((count + 1) // 2).view(np.uint32)[:count]


def standard_normal(rng: np.random.Generator, shape: int | tuple[int, ...]) -> np.ndarray:
    """Standard normal draws, float32, by the Box-Muller transform.

    A pair of independent uniforms (u1, u2) on the midpoints of a grid of 2^23 cells in
    (0, 1) (exact in float32) gives two independent normals
    ``sqrt(-2 ln u1) (cos, sin)(2 pi u2)``. The distribution is the standard normal's to
    float32 rounding, but for its tails beyond 5.77 (u1 >= 2^-24), whose probability is
    8e-9.

    Args:
        rng: Source of randomness (its raw 64-bit words: one per two normals).
        shape: Shape of the result.

    Returns:
        ``shape`` float32 array.
    """
    shape = (shape,) if isinstance(shape, (int, np.integer)) else tuple(shape)
    n = int(np.prod(shape))
    m = (n + 1) // 2
    u = (_words(rng, 2 * m) >> np.uint32(9)).astype(np.float32)  # [2m] integers < 2^23
    u += np.float32(0.5)
    u *= np.float32(2.0**-23)  # uniform in (0, 1)
    radius = np.log(u[:m])
    radius *= np.float32(-2.0)
    np.sqrt(radius, out=radius)
    angle = u[m:]
    angle *= np.float32(2.0 * np.pi)
    out = np.empty(2 * m, dtype=np.float32)
    np.multiply(radius, np.cos(angle), out=out[:m])
    np.multiply(radius, np.sin(angle), out=out[m:])
    return out[:n].reshape(shape)


def degrade_rgb(
    rgb: np.ndarray, rng: np.random.Generator | None, image: ImageNoiseConfig
) -> np.ndarray:
    """Apply the per-frame exposure gain and pixel noise.

    Args:
        rgb: ``[H, W, 3]`` uint8 clean image.
        rng: Source of randomness (``None``: returned unchanged).
        image: Noise levels.

    Returns:
        ``[H, W, 3]`` uint8 image (a new array).
    """
    if rng is None or (image.pixel_std == 0.0 and image.exposure_jitter == 0.0):
        return rgb.copy()
    out = rgb.astype(np.float32)
    if image.exposure_jitter > 0:
        out *= np.float32(1.0 + image.exposure_jitter * rng.uniform(-1.0, 1.0))
    if image.pixel_std > 0:
        noise = standard_normal(rng, out.shape)
        noise *= np.float32(image.pixel_std)
        out += noise
    np.clip(out, 0.0, 255.0, out=out)
    out += 0.5
    return out.astype(np.uint8)


def _upsample_matrix(coarse: int, fine: int) -> np.ndarray:
    """``[fine, coarse]`` bilinear interpolation weights (coarse nodes span the image)."""
    pos = np.linspace(0.0, coarse - 1.0, fine)
    lo = np.clip(np.floor(pos).astype(int), 0, coarse - 2)
    frac = pos - lo
    mat = np.zeros((fine, coarse), dtype=np.float32)
    mat[np.arange(fine), lo] = 1.0 - frac
    mat[np.arange(fine), lo + 1] += frac
    return mat


_UPSAMPLE_CACHE: dict[tuple[int, int], np.ndarray] = {}


def _upsample(coarse: int, fine: int) -> np.ndarray:
    key = (coarse, fine)
    if key not in _UPSAMPLE_CACHE:
        _UPSAMPLE_CACHE[key] = _upsample_matrix(coarse, fine)
    return _UPSAMPLE_CACHE[key]


def degrade_depth(
    depth_m: np.ndarray, rng: np.random.Generator | None, depth: DepthNoiseConfig
) -> np.ndarray:
    """Turn an exact metric depth image into an RGB-D sensor's measurement.

    Args:
        depth_m: ``[H, W]`` float32 exact z-depth along the optical axis, m (pixels that see
            no surface hold the far plane's depth).
        rng: Source of randomness (``None`` or ``depth.enabled`` False: no noise, but
            out-of-range pixels are still set to 0).
        depth: Noise model.

    Returns:
        ``[H, W]`` float32 measured depth, m; **0.0 marks a missing measurement**.
    """
    z = np.asarray(depth_m, dtype=np.float32)
    in_range = (z >= depth.min_range_m) & (z <= depth.max_range_m)
    if rng is None or not depth.enabled:
        return np.where(in_range, z, np.float32(0.0)).astype(np.float32)
    h, w = z.shape
    gh, gw = depth.smooth_grid
    draws = standard_normal(rng, gh * gw + h * w)
    coarse, pixel = draws[: gh * gw].reshape(gh, gw), draws[gh * gw :].reshape(h, w)
    smooth = _upsample(gh, h) @ coarse @ _upsample(gw, w).T
    z2 = z * z
    # z + floor * pixel + z2 * (quad * pixel) + z2 * (smooth_quad * smooth), summed left
    # to right, in place.
    noisy = np.float32(depth.floor_std_m) * pixel
    noisy += z
    pixel *= np.float32(depth.pixel_std_quad)
    pixel *= z2
    noisy += pixel
    smooth *= np.float32(depth.smooth_std_quad)
    smooth *= z2
    noisy += smooth
    missing = ~in_range
    if depth.dropout_prob > 0 or depth.edge_dropout_prob > 0:
        u = rng.random((h, w), dtype=np.float32)
        missing |= u < depth.dropout_prob
        if depth.edge_dropout_prob > 0:
            jump = np.float32(depth.edge_jump_rel) * z
            edge = np.zeros((h, w), dtype=bool)
            dv = np.abs(np.diff(z, axis=0))
            du = np.abs(np.diff(z, axis=1))
            edge[:-1] |= dv > jump[:-1]
            edge[1:] |= dv > jump[1:]
            edge[:, :-1] |= du > jump[:, :-1]
            edge[:, 1:] |= du > jump[:, 1:]
            # A second, independent uniform keeps the two dropout kinds uncorrelated.
            missing |= edge & (rng.random((h, w), dtype=np.float32) < depth.edge_dropout_prob)
    missing |= noisy < depth.min_range_m
    missing |= noisy > depth.max_range_m
    noisy[missing] = 0.0
    return noisy
