"""The oval race track, the leader's script on it, setpoints and initial states.

The script's segments induce the paper's low-, medium- and high-risk regimes
(docs/conventions.md §8, "The scenario"); a per-episode speed factor rescales time, not the
path. Pure and batched.
"""

from __future__ import annotations

import math

import numpy as np

from lf_env.config import ScenarioConfig, Segment
from lf_env.jit import jit

__all__ = [
    "REGIMES",
    "Script",
    "oval_segments",
    "script_at",
    "segment_at",
    "track_centerline",
]

REGIMES = ("low", "medium", "high")


def oval_segments(cfg: ScenarioConfig) -> tuple[Segment, ...]:
    """The default four-segment script on the oval (see the module docstring)."""
    if cfg.segments is not None:
        return cfg.segments
    v = cfg.speed_mps
    t_straight = cfg.straight_m / v
    t_turn = math.pi * cfg.radius_m / v
    w = v / cfg.radius_m
    return (
        Segment(t_straight, v, 0.0, cfg.l_d_m, 0.0, "low"),
        Segment(t_turn, v, w, cfg.l_d_m, cfg.alpha_d_turn_rad, "medium"),
        Segment(t_straight, v, 0.0, cfg.l_d_m, cfg.alpha_d_high_rad, "high"),
        Segment(t_turn, v, w, cfg.l_d_m, 0.0, "low"),
    )


class Script:
    """Lookup of the leader's command and the setpoint at given times, batched.

    Args:
        cfg: Scenario configuration.
    """

    def __init__(self, cfg: ScenarioConfig) -> None:
        self.segments = oval_segments(cfg)
        durations = np.array([s.duration_s for s in self.segments])
        self.ends_s = np.cumsum(durations)
        self.duration_s = float(self.ends_s[-1])
        #: ``[S, 4]`` each segment's leader command at unit speed and setpoint:
        #: [v (m/s), omega (rad/s), L_d (m), alpha_d (rad)].
        self.table = np.array(
            [[s.v_mps, s.omega_radps, s.l_d_m, s.alpha_d_rad] for s in self.segments], dtype=float
        )
        #: ``[S]`` each segment's intended regime (index into :data:`REGIMES`).
        self.regimes = np.array([REGIMES.index(s.regime) for s in self.segments], dtype=np.intp)
        for arr in (self.ends_s, self.table, self.regimes):
            arr.setflags(write=False)

    def segment_index(self, t_s: np.ndarray, speed_scale: np.ndarray) -> np.ndarray:
        """Index of the active segment at times ``t_s [B]`` for speed factors ``[B]``.

        After the last segment the last one stays active.
        """
        t_path = np.asarray(np.asarray(t_s) * np.asarray(speed_scale), dtype=float)
        idx = np.empty(t_path.shape, dtype=np.intp)
        _segment_rows(np.ascontiguousarray(t_path).reshape(-1), self.ends_s, idx.reshape(-1))
        return idx if idx.ndim else idx[()]

    def leader_command(self, t_s: np.ndarray, speed_scale: np.ndarray) -> np.ndarray:
        """Leader control ``[B, 2]`` = [v, omega] at times ``t_s [B]``."""
        return self.lookup(t_s, speed_scale)[0]

    def setpoint(self, t_s: np.ndarray, speed_scale: np.ndarray) -> np.ndarray:
        """Formation setpoint ``[B, 2]`` = [L_d, alpha_d] at times ``t_s [B]``."""
        return self.lookup(t_s, speed_scale)[1]

    def lookup(
        self, t_s: np.ndarray, speed_scale: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(leader_command [B, 2], setpoint [B, 2], regime [B])`` with one segment search.

        ``t_s`` and ``speed_scale`` broadcast against each other (``[B]`` each, or any
        shapes that broadcast); the results have their broadcast shape in place of ``B``.
        """
        t_s, speed = np.broadcast_arrays(
            np.asarray(t_s, dtype=float), np.asarray(speed_scale, dtype=float)
        )
        shape = t_s.shape
        cmd, setpoint = np.empty(shape + (2,)), np.empty(shape + (2,))
        regime = np.empty(shape, dtype=np.intp)
        _lookup_rows(
            np.ascontiguousarray(t_s).reshape(-1),
            np.ascontiguousarray(speed).reshape(-1),
            self.ends_s,
            self.table,
            self.regimes,
            cmd.reshape(-1, 2),
            setpoint.reshape(-1, 2),
            regime.reshape(-1),
        )
        return cmd, setpoint, (regime if regime.ndim else regime[()])

    def regime(self, t_s: np.ndarray, speed_scale: np.ndarray) -> np.ndarray:
        """Intended regime index ``[B]`` (0 low, 1 medium, 2 high) at times ``t_s``."""
        return self.regimes[self.segment_index(t_s, speed_scale)]


@jit
def segment_at(t_path: float, ends_s: np.ndarray) -> int:
    """The segment active at path time ``t_path``: the first whose end is after it (the last
    segment after the end, and for NaN)."""
    last = ends_s.shape[0] - 1
    if np.isnan(t_path):
        return last
    k = 0
    while k < last and ends_s[k] <= t_path:
        k += 1
    return k


@jit
def script_at(t_s: float, speed: float, ends_s: np.ndarray, table: np.ndarray, regimes):
    """``(v, omega, L_d, alpha_d, regime)``: the script at time ``t_s`` of a world with speed
    factor ``speed`` (the formula of :meth:`Script.lookup`; ``table``, ``regimes`` as
    :class:`Script` holds them)."""
    k = segment_at(t_s * speed, ends_s)
    return table[k, 0] * speed, table[k, 1] * speed, table[k, 2], table[k, 3], regimes[k]


@jit
def _lookup_rows(t_s, speed, ends_s, table, regimes, cmd, setpoint, regime) -> None:
    for i in range(t_s.shape[0]):
        cmd[i, 0], cmd[i, 1], setpoint[i, 0], setpoint[i, 1], regime[i] = script_at(
            t_s[i], speed[i], ends_s, table, regimes
        )


@jit
def _segment_rows(t_path: np.ndarray, ends_s: np.ndarray, out: np.ndarray) -> None:
    for i in range(t_path.shape[0]):
        out[i] = segment_at(t_path[i], ends_s)


def track_centerline(cfg: ScenarioConfig, num: int = 400) -> np.ndarray:
    """Points ``[num, 2]`` along the oval's centre line (for drawing), starting at the origin.

    The leader starts at the origin heading +x; the first half circle turns left around
    ``(straight_m, radius_m)``.
    """
    s, r = cfg.straight_m, cfg.radius_m
    lap = 2 * s + 2 * math.pi * r
    arc = np.linspace(0.0, lap, num)
    pts = np.empty((num, 2))
    for k, a in enumerate(arc):
        if a < s:
            pts[k] = (a, 0.0)
        elif a < s + math.pi * r:
            ang = (a - s) / r
            pts[k] = (s + r * math.sin(ang), r - r * math.cos(ang))
        elif a < 2 * s + math.pi * r:
            pts[k] = (s - (a - s - math.pi * r), 2 * r)
        else:
            ang = (a - 2 * s - math.pi * r) / r
            pts[k] = (-r * math.sin(ang), r + r * math.cos(ang))
    return pts
