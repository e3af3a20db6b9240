"""Detection quality: box IoU, miss and false-detection rates, by distance and |phi| band.

Pure numpy, for the learned detector and the colour baseline alike; the definitions of a
positive, a hit, a miss and a false detection are in perception/README.md ("Detection
quality").
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

__all__ = ["DISTANCE_BANDS", "PHI_BANDS", "box_iou", "detection_report", "format_detection"]

#: Distance bands (m) and |phi| bands (rad) of the reports; the last |phi| band lies beyond
#: the FOV edge (the target partly visible at best).
DISTANCE_BANDS = (0.3, 1.0, 2.0, math.inf)
PHI_BANDS = (0.0, 0.4, 0.6, 0.76, math.inf)


def box_iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """IoU ``[N]`` of boxes ``[N, 4]`` (u0, v0, u1, v1); 0 where either is absent (-1)."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    iw = np.clip(np.minimum(a[:, 2], b[:, 2]) - np.maximum(a[:, 0], b[:, 0]), 0, None)
    ih = np.clip(np.minimum(a[:, 3], b[:, 3]) - np.maximum(a[:, 1], b[:, 1]), 0, None)
    inter = iw * ih
    area_a = (a[:, 2] - a[:, 0]) * (a[:, 3] - a[:, 1])
    area_b = (b[:, 2] - b[:, 0]) * (b[:, 3] - b[:, 1])
    with np.errstate(invalid="ignore", divide="ignore"):
        iou = inter / (area_a + area_b - inter)
    present = (a[:, 0] >= 0) & (b[:, 0] >= 0)
    return np.where(present & np.isfinite(iou), iou, 0.0)


def _summary(found, iou, positive, negative, other) -> dict[str, Any]:
    pos, neg = int(positive.sum()), int(negative.sum())
    det = positive & found
    return {
        "positives": pos,
        "miss_rate": float(np.mean(~found[positive])) if pos else None,
        "hit_rate": float(np.mean(iou[positive] >= 0.5)) if pos else None,
        "iou": float(np.mean(iou[det])) if det.any() else None,
        "negatives": neg,
        "false_detection_rate": float(np.mean(found[negative])) if neg else None,
        "other_same_type": int(other.sum()),
        "other_same_type_rate": float(np.mean(found[other])) if other.any() else None,
    }


def detection_report(
    found: np.ndarray,
    boxes: np.ndarray,
    mask_box: np.ndarray,
    visible_px: np.ndarray,
    x: np.ndarray,
    min_visible_px: int = 10,
    other_px: np.ndarray | None = None,
) -> dict[str, Any]:
    """Quality of detections against the targets' ground truth (see the module docstring).

    Args:
        found: ``[N]`` bool, something was detected.
        boxes: ``[N, 4]`` detected boxes (-1 where none).
        mask_box: ``[N, 4]`` the target's mask box (-1 where not in view).
        visible_px: ``[N]`` target pixels in view.
        x: ``[N, 3]`` the target's true relative state (for the bands).
        min_visible_px: Smallest target that counts as a positive, px.
        other_px: ``[N]`` pixels of other robots of the target's type in view (None: 0).

    Returns:
        ``all`` and the lists ``by_distance`` and ``by_phi`` of
        ``{"band": [lo, hi], positives, miss_rate, hit_rate, iou, negatives,
        false_detection_rate}``.
    """
    found = np.asarray(found, bool)
    iou = box_iou(boxes, mask_box)
    visible_px = np.asarray(visible_px)
    positive = visible_px >= min_visible_px
    other_px = np.zeros_like(visible_px) if other_px is None else np.asarray(other_px)
    negative = (visible_px == 0) & (other_px == 0)
    other = (visible_px == 0) & (other_px > 0)
    out: dict[str, Any] = {
        "min_visible_px": min_visible_px,
        "all": _summary(found, iou, positive, negative, other),
    }
    for key, col, bands in (("by_distance", 0, DISTANCE_BANDS), ("by_phi", 2, PHI_BANDS)):
        value = np.abs(np.asarray(x)[:, col])
        rows = []
        for lo, hi in zip(bands[:-1], bands[1:], strict=True):
            sel = (value >= lo) & (value < hi)
            summary = _summary(found, iou, positive & sel, negative & sel, other & sel)
            rows.append({"band": [lo, hi if math.isfinite(hi) else None], **summary})
        out[key] = rows
    return out


def _fmt(v, spec: str) -> str:
    return "n/a" if v is None else format(v, spec)


def format_detection(report: dict[str, Any], title: str = "") -> str:
    """A plain-text table of :func:`detection_report`."""
    lines = [title] if title else []
    lines.append(
        "  band            positives  miss   hit@.5  IoU    negatives  false det  other Jackal"
    )
    rows = [("all", report["all"])]
    for key, unit in (("by_distance", "L m"), ("by_phi", "|phi|")):
        for r in report[key]:
            lo, hi = r["band"]
            rows.append((f"{unit} [{lo:.2f}, {'inf' if hi is None else f'{hi:.2f}'})", r))
    for name, r in rows:
        lines.append(
            f"  {name:<16}{r['positives']:>8}  {_fmt(r['miss_rate'], '.3f'):>5}  "
            f"{_fmt(r['hit_rate'], '.3f'):>6}  {_fmt(r['iou'], '.3f'):>5}  "
            f"{r['negatives']:>9}  {_fmt(r['false_detection_rate'], '.3f'):>9}  "
            f"{_fmt(r['other_same_type_rate'], '.3f'):>5} of {r['other_same_type']}"
        )
    return "\n".join(lines)
