"""Top-view drawing of one world: track, robots, camera FOV cones, safe-set state."""

from __future__ import annotations

import numpy as np

from lf_env.config import WorldConfig
from lf_env.scenarios import track_centerline

__all__ = ["draw_top_view"]

_REGIME_NAMES = ("low", "medium", "high")


def draw_top_view(
    config: WorldConfig,
    poses: np.ndarray,
    safe: np.ndarray,
    h: np.ndarray,
    time_s: float,
    regime: int,
    size_px: int = 480,
) -> np.ndarray:
    """Render one world from above.

    Args:
        config: World configuration (track, camera, safe set).
        poses: ``[N+1, 3]`` world poses, index 0 the leader.
        safe: ``[N]`` whether each follower's true state is in the safe set.
        h: ``[N]`` each follower's min barrier value.
        time_s: Time since reset (for the caption).
        regime: Intended regime index of the script.
        size_px: Width and height of the image.

    Returns:
        ``[size_px, size_px, 3]`` uint8 RGB image.
    """
    import matplotlib

    matplotlib.use("Agg", force=False)
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    from matplotlib.patches import Polygon, Wedge

    dpi = 100
    fig = Figure(figsize=(size_px / dpi, size_px / dpi), dpi=dpi)
    canvas = FigureCanvasAgg(fig)
    ax = fig.add_axes((0.02, 0.02, 0.96, 0.9))
    track = track_centerline(config.scenario)
    ax.plot(track[:, 0], track[:, 1], color="0.75", lw=6, solid_capstyle="round", zorder=0)
    cam, ss = config.camera, config.safe_set
    psi_deg = np.degrees(ss.psi_max_rad)
    for i in range(1, poses.shape[0]):
        x, y, th = poses[i]
        cx, cy = x + cam.offset_m * np.cos(th), y + cam.offset_m * np.sin(th)
        colour = "tab:green" if safe[i - 1] else "tab:red"
        ax.add_patch(
            Wedge(
                (cx, cy),
                ss.d_max_m,
                np.degrees(th) - psi_deg,
                np.degrees(th) + psi_deg,
                width=ss.d_max_m - ss.d_min_m,
                alpha=0.15,
                color=colour,
                zorder=1,
            )
        )
    for i, (x, y, th) in enumerate(poses):
        length, width = (0.24, 0.2) if i == 0 else (0.51, 0.43)
        corners = np.array([[length / 2, 0], [-length / 2, width / 2], [-length / 2, -width / 2]])
        rot = np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]])
        pts = corners @ rot.T + np.array([x, y])
        ax.add_patch(
            Polygon(pts, closed=True, color="tab:orange" if i == 0 else "tab:blue", zorder=3)
        )
    centre = poses[:, :2].mean(axis=0)
    span = max(4.0, 1.3 * np.ptp(poses[:, :2], axis=0).max() + 2.0)
    ax.set_xlim(centre[0] - span / 2, centre[0] + span / 2)
    ax.set_ylim(centre[1] - span / 2, centre[1] + span / 2)
    ax.set_aspect("equal")
    ax.set_xticks([])
    ax.set_yticks([])
    status = " ".join(f"h{i + 1}={v:+.2f}" for i, v in enumerate(h))
    fig.suptitle(f"t={time_s:5.2f}s  regime={_REGIME_NAMES[int(regime)]}  {status}", fontsize=9)
    canvas.draw()
    img = np.asarray(canvas.buffer_rgba())[..., :3].copy()
    return img
