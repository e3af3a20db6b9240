"""Range from the depth image: mean depth in the predecessor's box (the paper) and variants.

Depth images hold z-depth (``z = r cos(phi)``), and a box mean measures the visible surface,
not the centre: :func:`range_from_depth` offers both corrections, :func:`mask_median_depth`
the median over the detection's own pixels (perception/README.md, "Range", measures them).
Missing depth pixels (0.0 or NaN) are ignored.
"""

from __future__ import annotations

import numpy as np

__all__ = ["box_mean_depth", "central_boxes", "mask_median_depth", "range_from_depth"]


def central_boxes(boxes: np.ndarray, fraction: float = 0.5) -> np.ndarray:
    """The central part of each box (``fraction`` of its width and height), ``[B, 4]``.

    The halved box keeps the leader's body and drops most of the background that a loose
    or cut box mixes in. Boxes keep at least one pixel; -1 rows stay -1.
    """
    if not 0.0 < fraction <= 1.0:
        raise ValueError(f"fraction must be in (0, 1], got {fraction!r}")
    boxes = np.asarray(boxes, dtype=float)
    cu = 0.5 * (boxes[:, 0] + boxes[:, 2])
    cv = 0.5 * (boxes[:, 1] + boxes[:, 3])
    hw = np.maximum(0.5 * fraction * (boxes[:, 2] - boxes[:, 0]), 0.5)
    hh = np.maximum(0.5 * fraction * (boxes[:, 3] - boxes[:, 1]), 0.5)
    out = np.stack(
        [
            np.floor(cu - hw + 0.5),
            np.floor(cv - hh + 0.5),
            np.ceil(cu + hw - 0.5),
            np.ceil(cv + hh - 0.5),
        ],
        axis=-1,
    )
    out[:, 2] = np.maximum(out[:, 2], out[:, 0] + 1)
    out[:, 3] = np.maximum(out[:, 3], out[:, 1] + 1)
    return np.where(boxes[:, :1] < 0, -1.0, out)


def box_mean_depth(depth: np.ndarray, boxes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Mean of the valid depth pixels inside each box.

    Args:
        depth: ``[B, H, W]`` depth, m; 0.0 or NaN = missing.
        boxes: ``[B, 4]`` (u0, v0, u1, v1) px, exclusive upper corners; rows with u0 < 0
            mean "no box".

    Returns:
        ``(mean_z [B], valid_px [B])``: NaN where the box is absent or has no valid pixel.
    """
    depth = np.asarray(depth, dtype=np.float64)
    if depth.ndim == 2:
        depth = depth[None]
    boxes = np.asarray(boxes, dtype=float).reshape(-1, 4)
    b, h, w = depth.shape
    if boxes.shape[0] != b:
        raise ValueError(f"need one box per image: {boxes.shape[0]} boxes for {b} images")
    valid = np.isfinite(depth) & (depth > 0)
    z = np.where(valid, depth, 0.0)
    sat_z = np.zeros((b, h + 1, w + 1))
    sat_n = np.zeros((b, h + 1, w + 1))
    sat_z[:, 1:, 1:] = z.cumsum(axis=1).cumsum(axis=2)
    sat_n[:, 1:, 1:] = valid.cumsum(axis=1).cumsum(axis=2)
    present = boxes[:, 0] >= 0
    bx = np.where(present[:, None], boxes, 0.0)
    u0 = np.clip(bx[:, 0], 0, w).astype(int)
    v0 = np.clip(bx[:, 1], 0, h).astype(int)
    u1 = np.clip(bx[:, 2], 0, w).astype(int)
    v1 = np.clip(bx[:, 3], 0, h).astype(int)
    idx = np.arange(b)

    def box_sum(sat):
        return sat[idx, v1, u1] - sat[idx, v0, u1] - sat[idx, v1, u0] + sat[idx, v0, u0]

    total, count = box_sum(sat_z), box_sum(sat_n)
    count = np.where(present, count, 0.0)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = np.where(count > 0, total / np.maximum(count, 1.0), np.nan)
    return mean, count.astype(np.int64)


def range_from_depth(
    mean_z: np.ndarray,
    phi_hat: np.ndarray,
    euclidean: bool = True,
    surface_offset_m: float = 0.0,
) -> np.ndarray:
    """Turn a box's mean z-depth into the range estimate L_hat.

    Args:
        mean_z: ``[B]`` mean z-depth in the box, m.
        phi_hat: ``[B]`` bearing estimate, rad (used when ``euclidean``).
        euclidean: Divide by cos(phi_hat) (horizontal distance along the line of sight)
            instead of using the z-depth as the paper does.
        surface_offset_m: Added after the conversion: the distance from the leader's
            visible surface to its centre.

    Returns:
        ``[B]`` L_hat, m.
    """
    mean_z = np.asarray(mean_z, dtype=float)
    out = mean_z / np.cos(np.asarray(phi_hat, dtype=float)) if euclidean else mean_z.copy()
    return out + surface_offset_m


def mask_median_depth(depth: np.ndarray, mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Median of the valid depth pixels of each image's mask.

    Args:
        depth: ``[B, H, W]`` depth, m; 0.0 or NaN = missing.
        mask: ``[B, H, W]`` bool, the detection's pixels.

    Returns:
        ``(median_z [B], valid_px [B])``: NaN where the mask has no valid pixel.
    """
    depth = np.asarray(depth, dtype=np.float64)
    mask = np.asarray(mask, dtype=bool)
    if depth.ndim == 2:
        depth, mask = depth[None], mask.reshape((1, *mask.shape[-2:]))
    if mask.shape != depth.shape:
        raise ValueError(f"mask must be {depth.shape} like depth, got {mask.shape}")
    b = depth.shape[0]
    valid = mask & np.isfinite(depth) & (depth > 0)
    flat = np.where(valid, depth, np.nan).reshape(b, -1)
    count = valid.reshape(b, -1).sum(axis=1)
    median = np.full(b, np.nan)
    some = count > 0
    if some.any():
        median[some] = np.nanmedian(flat[some], axis=1)
    return median, count
