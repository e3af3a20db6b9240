"""Predecessor detection on the RGB image: colour segmentation in HSV and the largest blob.

The fast baseline (numpy + scipy, batched ``[B, H, W, 3]`` uint8): a pixel is a candidate
when its hue is near the predecessor type's colour (:data:`TYPE_TARGETS`) and it is
saturated and bright enough; the box is that of the largest 8-connected blob. Boxes are
``(u0, v0, u1, v1)`` in pixels, ``u`` the column, ``u1``/``v1`` exclusive, in the image
coordinates of :mod:`lf_env.bullet.camera`. A leader cut by the image border gives a box
whose centre is biased toward the image centre (docs/conventions.md §9).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from lf_env import checks as check

__all__ = [
    "JACKAL_YELLOW",
    "LEADER_RED",
    "PREDECESSOR_TYPES",
    "TYPE_TARGETS",
    "ColourTarget",
    "Detections",
    "colour_mask",
    "detect",
    "detect_mask",
    "detect_types",
    "predecessor_types",
]


@dataclass(frozen=True)
class ColourTarget:
    """An HSV colour window.

    Attributes:
        hue_deg: Hue at the window's centre, degrees in [0, 360).
        hue_tol_deg: Half width of the hue window, degrees.
        min_saturation: Lowest saturation (max - min) / max, in [0, 1].
        min_value: Lowest value max / 255, in [0, 1].
    """

    hue_deg: float = 0.0
    hue_tol_deg: float = 20.0
    min_saturation: float = 0.55
    min_value: float = 0.10

    def __post_init__(self) -> None:
        check.finite("hue_deg", self.hue_deg)
        if not 0.0 <= self.hue_deg < 360.0:
            raise ValueError(f"hue_deg must be in [0, 360), got {self.hue_deg!r}")
        check.positive("hue_tol_deg", self.hue_tol_deg)
        if self.hue_tol_deg > 180.0:
            raise ValueError(f"hue_tol_deg must be in (0, 180], got {self.hue_tol_deg!r}")
        check.probability("min_saturation", self.min_saturation)
        check.probability("min_value", self.min_value)


#: The leader's default colour window (the camera world's saturated-red ROSbot).
LEADER_RED = ColourTarget()
#: The followers' colour window (the Jackal's yellow fenders, or the primitive scene's body).
JACKAL_YELLOW = ColourTarget(hue_deg=48.0, hue_tol_deg=14.0, min_saturation=0.6, min_value=0.25)

#: The predecessor types, by index: 0 the leader's look (ROSbot), 1 a follower's (Jackal);
#: the same order as :data:`lf_env.bullet.config.ROBOT_TYPES`.
PREDECESSOR_TYPES = ("rosbot", "jackal")
#: The default colour window of each predecessor type.
TYPE_TARGETS = (LEADER_RED, JACKAL_YELLOW)


def predecessor_types(num_followers: int) -> np.ndarray:
    """``[N]`` the type each follower's camera looks for: 0 (the leader) for follower 1,
    1 (a Jackal) for follower k >= 2."""
    return (np.arange(num_followers) > 0).astype(np.int64)


# 8-connectivity inside each image, never across the batch axis.
_STRUCTURE = np.zeros((3, 3, 3), dtype=bool)
_STRUCTURE[1] = True


@dataclass
class Detections:
    """Detector output for a batch.

    Attributes:
        boxes: ``[B, 4]`` float (u0, v0, u1, v1) px; -1 where nothing was found.
        found: ``[B]`` bool.
        area_px: ``[B]`` int, pixels of the chosen blob (0 when not found).
        mask: ``[B, H, W]`` bool, pixels of the chosen blob.
    """

    boxes: np.ndarray
    found: np.ndarray
    area_px: np.ndarray
    mask: np.ndarray

    @property
    def centers(self) -> np.ndarray:
        """``[B, 2]`` continuous box centres (u, v) px (NaN where not found)."""
        c = np.stack(
            [
                0.5 * (self.boxes[:, 0] + self.boxes[:, 2]),
                0.5 * (self.boxes[:, 1] + self.boxes[:, 3]),
            ],
            axis=-1,
        )
        return np.where(self.found[:, None], c, np.nan)


def colour_mask(rgb: np.ndarray, target: ColourTarget = LEADER_RED) -> np.ndarray:
    """Pixels inside the HSV window.

    Args:
        rgb: ``[..., H, W, 3]`` uint8 images.
        target: Colour window.

    Returns:
        ``[..., H, W]`` bool.
    """
    rgb = np.asarray(rgb)
    if rgb.dtype != np.uint8 or rgb.shape[-1] != 3:
        raise ValueError(f"rgb must be uint8 [..., H, W, 3], got {rgb.dtype} {rgb.shape}")
    img = rgb.astype(np.int16)
    r, g, b = img[..., 0], img[..., 1], img[..., 2]
    mx = np.maximum(np.maximum(r, g), b)
    mn = np.minimum(np.minimum(r, g), b)
    chroma = mx - mn
    ok = (mx >= target.min_value * 255.0) & (chroma >= target.min_saturation * mx) & (chroma > 0)
    safe = np.where(chroma > 0, chroma, 1).astype(np.float32)
    # Hue in degrees, the usual piecewise formula.
    hue = np.where(
        mx == r,
        np.mod((g - b) / safe, 6.0),
        np.where(mx == g, (b - r) / safe + 2.0, (r - g) / safe + 4.0),
    ) * np.float32(60.0)
    diff = np.abs(np.mod(hue - target.hue_deg + 180.0, 360.0) - 180.0)
    return ok & (diff <= target.hue_tol_deg)


def detect(rgb: np.ndarray, target: ColourTarget = LEADER_RED, min_area_px: int = 3) -> Detections:
    """Detect the target in a batch of images.

    Args:
        rgb: ``[B, H, W, 3]`` (or one ``[H, W, 3]``) uint8 images.
        target: Colour window of the target.
        min_area_px: Smallest blob accepted as a detection, px.

    Returns:
        The detections (batched even for a single image).
    """
    rgb = np.asarray(rgb)
    if rgb.ndim == 3:
        rgb = rgb[None]
    if rgb.ndim != 4:
        raise ValueError(f"rgb must be [B, H, W, 3] or [H, W, 3], got shape {rgb.shape}")
    return detect_mask(colour_mask(rgb, target), min_area_px)


def detect_types(
    rgb: np.ndarray,
    types: np.ndarray,
    targets: tuple[ColourTarget, ...] = TYPE_TARGETS,
    min_area_px: int = 3,
) -> Detections:
    """Detect each image's predecessor by the colour window of its type.

    Args:
        rgb: ``[B, H, W, 3]`` uint8 images.
        types: ``[B]`` predecessor type of each image (index into ``targets``).
        targets: Colour window per type.
        min_area_px: Smallest blob accepted as a detection, px.
    """
    rgb = np.asarray(rgb)
    types = np.asarray(types).reshape(-1)
    if rgb.ndim != 4 or types.shape[0] != rgb.shape[0]:
        raise ValueError(f"need rgb [B, H, W, 3] and types [B], got {rgb.shape} and {types.shape}")
    if types.size and (types.min() < 0 or types.max() >= len(targets)):
        raise ValueError(f"types must be in [0, {len(targets)}), got {np.unique(types).tolist()}")
    cand = np.zeros(rgb.shape[:3], dtype=bool)
    for k, target in enumerate(targets):
        rows = types == k
        if rows.any():
            cand[rows] = colour_mask(rgb[rows], target)
    return detect_mask(cand, min_area_px)


def detect_mask(candidates: np.ndarray, min_area_px: int = 3) -> Detections:
    """The largest 8-connected blob of candidate pixels in each image.

    Args:
        candidates: ``[B, H, W]`` bool candidate pixels.
        min_area_px: Smallest blob accepted as a detection, px.

    Returns:
        The detections.
    """
    from scipy import ndimage  # on first use: lf-bench reads this package's presets without it

    cand = np.asarray(candidates, dtype=bool)
    b = cand.shape[0]
    labels, num = ndimage.label(cand, structure=_STRUCTURE)
    boxes = np.full((b, 4), -1.0)
    found = np.zeros(b, dtype=bool)
    area = np.zeros(b, dtype=np.int64)
    chosen = np.zeros(b, dtype=np.int64)
    if num > 0:
        sizes = np.bincount(labels.ravel(), minlength=num + 1)
        slices = ndimage.find_objects(labels)
        for lab, sl in enumerate(slices, start=1):
            i = sl[0].start
            if sizes[lab] > area[i]:
                area[i], chosen[i] = sizes[lab], lab
                boxes[i] = (sl[2].start, sl[1].start, sl[2].stop, sl[1].stop)
        found = area >= min_area_px
        boxes[~found] = -1.0
        area[~found] = 0
        chosen[~found] = 0
    mask = (labels == chosen[:, None, None]) & (chosen[:, None, None] > 0)
    return Detections(boxes=boxes, found=found, area_px=area, mask=mask)
