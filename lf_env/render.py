"""Top-view drawing of one world: track, robots, camera FOV cones, safe-set state, the
followers' estimates and what a safety filter did; and the window of ``render_mode="human"``.

Drawing uses a matplotlib figure on an Agg canvas of its own, so rendering never changes the
process's matplotlib backend (inline plots in a notebook keep working).
"""

from __future__ import annotations

import importlib.util
import os
import sys
from typing import Any

import numpy as np

from lf_env.config import WorldConfig
from lf_env.dynamics import integrate_unicycle
from lf_env.scenarios import track_centerline

__all__ = ["HumanWindow", "draw_top_view", "window_available"]

_REGIME_NAMES = ("low", "medium", "high")
#: Seconds of the nominal and executed controls' paths drawn where a shield intervened.
_PATH_S = 1.0
#: |u - u_nom| above which an action counts as changed by the shield.
_INTERVENED = 1e-6


def draw_top_view(
    config: WorldConfig,
    poses: np.ndarray,
    safe: np.ndarray,
    h: np.ndarray,
    time_s: float,
    regime: int,
    size_px: int = 480,
    x_hat: np.ndarray | None = None,
    shields: list[dict[str, Any] | None] | None = None,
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
        x_hat: ``[N, 3]`` each follower's estimate [L_hat, alpha_hat, phi_hat]: the
            predecessor is drawn where the estimate puts it (an outline beside the truth).
        shields: One entry per follower, None or what its safety filter did:
            ``tightening`` ``[4]`` (h1..h4 tightened by L_l q_l: the FOV and range drawn
            shrunk by it), ``u_nom`` and ``action`` ``[2]`` (their 1 s paths drawn where
            they differ) and ``label`` (a string for the caption).

    Returns:
        ``[size_px, size_px, 3]`` uint8 RGB image.
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch, Polygon, Wedge

    n = poses.shape[0] - 1
    shields = [None] * n if shields is None else list(shields)
    dpi = 100
    fig = Figure(figsize=(size_px / dpi, size_px / dpi), dpi=dpi)
    canvas = FigureCanvasAgg(fig)
    ax = fig.add_axes((0.02, 0.02, 0.96, 0.88))
    track = track_centerline(config.scenario)
    ax.plot(track[:, 0], track[:, 1], color="0.75", lw=6, solid_capstyle="round", zorder=0)
    cam, ss = config.camera, config.safe_set
    psi = ss.psi_max_rad
    legend = [Patch(color="tab:green", alpha=0.2, label="FOV and range (red: violated)")]
    notes = []
    for i in range(1, n + 1):
        x, y, th = poses[i]
        cx, cy = x + cam.offset_m * np.cos(th), y + cam.offset_m * np.sin(th)
        colour = "tab:green" if safe[i - 1] else "tab:red"
        ax.add_patch(_wedge(Wedge, (cx, cy), th, ss.d_min_m, ss.d_max_m, -psi, psi,
                            alpha=0.15, color=colour, zorder=1))  # fmt: skip
        shield = shields[i - 1]
        if shield is not None:
            t = np.asarray(shield["tightening"], dtype=float)
            if np.all(np.isfinite(t)):
                d_lo, d_hi = ss.d_min_m + t[0], ss.d_max_m - t[1]
                p_lo, p_hi = -psi + t[2], psi - t[3]
                if d_lo < d_hi and p_lo < p_hi:
                    ax.add_patch(_wedge(Wedge, (cx, cy), th, d_lo, d_hi, p_lo, p_hi,
                                        fill=False, ls="--", lw=1.2, color="tab:purple",
                                        zorder=2))  # fmt: skip
            u_nom, u = np.asarray(shield["u_nom"], float), np.asarray(shield["action"], float)
            if np.all(np.isfinite(u_nom)) and np.linalg.norm(u - u_nom) > _INTERVENED:
                for control, style in ((u_nom, ":"), (u, "-")):
                    path = _path(poses[i], control, config.dt_s)
                    ax.plot(path[:, 0], path[:, 1], ls=style, lw=2, color="black", zorder=4)
            if shield.get("label"):
                notes.append(f"f{i}: {shield['label']}")
        if x_hat is not None and np.all(np.isfinite(x_hat[i - 1])):
            dist, alpha, phi = x_hat[i - 1]
            bearing = th + phi
            px, py = cx + dist * np.cos(bearing), cy + dist * np.sin(bearing)
            pts = _triangle(px, py, bearing + alpha, 0 if i == 1 else 1)
            ax.add_patch(Polygon(pts, closed=True, fill=False, lw=1.5, ls="-",
                                 color="tab:cyan", zorder=5))  # fmt: skip
    for i, (x, y, th) in enumerate(poses):
        colour = "tab:orange" if i == 0 else "tab:blue"
        ax.add_patch(Polygon(_triangle(x, y, th, min(i, 1)), closed=True, color=colour, zorder=3))
    legend.append(Patch(color="tab:blue", label="robots (leader orange)"))
    if x_hat is not None:
        legend.append(Patch(fill=False, color="tab:cyan", label="predecessor as estimated"))
    if any(s is not None for s in shields):
        legend += [
            Patch(fill=False, ls="--", color="tab:purple", label="FOV tightened by the margin"),
            Line2D([], [], ls=":", color="black", label="nominal action, 1 s"),
            Line2D([], [], ls="-", color="black", label="shielded action, 1 s"),
        ]
    centre = poses[:, :2].mean(axis=0)
    span = max(4.0, 1.3 * np.ptp(poses[:, :2], axis=0).max() + 2.0)
    ax.set_xlim(centre[0] - span / 2, centre[0] + span / 2)
    ax.set_ylim(centre[1] - span / 2, centre[1] + span / 2)
    ax.set_aspect("equal")
    ax.set_xticks([])
    ax.set_yticks([])
    ax.legend(handles=legend, loc="lower left", fontsize=6, framealpha=0.8)
    status = " ".join(f"h{i + 1}={v:+.2f}" for i, v in enumerate(h))
    title = f"t={time_s:5.2f}s  regime={_REGIME_NAMES[int(regime)]}  {status}"
    if notes:
        title += "\n" + "  ".join(notes)
    fig.suptitle(title, fontsize=8)
    canvas.draw()
    return np.asarray(canvas.buffer_rgba())[..., :3].copy()


def _wedge(wedge_cls, centre, heading, r_in, r_out, lo, hi, **style):
    """The annulus sector between radii ``r_in``..``r_out`` and bearings ``lo``..``hi``
    (rad, relative to ``heading``)."""
    return wedge_cls(
        centre, r_out, np.degrees(heading + lo), np.degrees(heading + hi),
        width=r_out - r_in, **style,
    )  # fmt: skip


def _triangle(x: float, y: float, heading: float, kind: int) -> np.ndarray:
    """``[3, 2]`` corners of a robot's marker (kind 0: the leader's size, 1: a follower's)."""
    length, width = (0.24, 0.2) if kind == 0 else (0.51, 0.43)
    corners = np.array([[length / 2, 0], [-length / 2, width / 2], [-length / 2, -width / 2]])
    rot = np.array([[np.cos(heading), -np.sin(heading)], [np.sin(heading), np.cos(heading)]])
    return corners @ rot.T + np.array([x, y])


def _path(pose: np.ndarray, control: np.ndarray, dt_s: float) -> np.ndarray:
    """``[K, 2]`` positions of a unicycle holding ``control`` for :data:`_PATH_S` seconds."""
    steps = max(2, int(round(_PATH_S / dt_s)))
    out = [np.asarray(pose, dtype=float)]
    for _ in range(steps):
        out.append(integrate_unicycle(out[-1], control, dt_s))
    return np.array(out)[:, :2]


def window_available() -> bool:
    """Whether ``render_mode="human"`` can open its window here: pygame is installed and
    there is a display (X11 or Wayland on Linux, always on macOS and Windows) or an SDL
    video driver the user chose (``SDL_VIDEODRIVER``, e.g. ``dummy`` for tests)."""
    if importlib.util.find_spec("pygame") is None:
        return False
    if os.environ.get("SDL_VIDEODRIVER"):
        return True
    if sys.platform.startswith(("win", "darwin")):
        return True
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


class HumanWindow:
    """The window of ``render_mode="human"``: pygame, opened at the first frame.

    Args:
        title: The window's caption.

    Raises:
        ImportError: pygame is not installed (``pip install 'lf-env[render]'``).
        RuntimeError: no display is available (:func:`window_available`).
    """

    def __init__(self, title: str) -> None:
        try:
            import pygame
        except ImportError as exc:
            raise ImportError(
                'render_mode="human" needs pygame, which is not installed; install the render '
                "extra: pip install 'lf-env[render]' (or use render_mode=\"rgb_array\")"
            ) from exc
        if not window_available():
            raise RuntimeError(
                'render_mode="human" needs a display, and this machine has none (DISPLAY and '
                'WAYLAND_DISPLAY are unset); use render_mode="rgb_array" (frames as arrays, '
                "e.g. for gymnasium.wrappers.RecordVideo), or set SDL_VIDEODRIVER to a driver "
                "that works here"
            )
        self._pygame = pygame
        self._title = title
        self._screen = None
        self._clock = None

    def show(self, frame: np.ndarray, fps: float) -> None:
        """Show ``frame`` (``[H, W, 3]`` uint8) and wait to keep ``fps`` frames a second."""
        pygame = self._pygame
        if self._screen is None:
            pygame.init()
            pygame.display.set_caption(self._title)
            self._screen = pygame.display.set_mode((frame.shape[1], frame.shape[0]))
            self._clock = pygame.time.Clock()
        pygame.event.pump()
        surface = pygame.surfarray.make_surface(np.ascontiguousarray(frame.swapaxes(0, 1)))
        self._screen.blit(surface, (0, 0))
        pygame.display.flip()
        self._clock.tick(fps)

    def close(self) -> None:
        """Close the window (if it opened)."""
        if self._screen is not None:
            self._pygame.display.quit()
            self._screen = None
