"""Polyline geometry in plate millimetres: arc length, points along a path, turning angles,
where to break a stroke into squeeze cycles, and the speed a path allows at its corners.

Polylines are [P, 2] arrays of (x, y) vertices, mm; arc lengths are cumulative from the
first vertex, mm. :func:`choose_break_mm` ends a cycle at the sharpest corner in reach,
else where the curvature changes least; :class:`PathSpeedCap` holds the fastest the nozzle
may pass each point so that turning at a vertex stays within an acceleration limit, and
:func:`sampled_acceleration_mm_s2` reads that acceleration back from sampled positions
(the planner and ``run.safety`` read it the same way).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

# A vertex turning by at least this much is a corner, where a cycle break hides best, deg.
CORNER_MIN_DEG = 30.0
# Arc-length step on which the curvature change is read for cycle breaks, mm, and the
# half window (steps) over which it is read: a break keeps 3 mm from a change of curvature.
CUT_STEP_MM = 1.0
CUT_WINDOW_STEPS = 3
# Curvature changes closer than this to the least are ties, rad per step (0.01 rad/mm:
# a radius change from 100 mm to infinity, invisible in a stroke).
CURVATURE_TIE_RAD = 0.01
# Arc-length step of the corner speed cap's grid, mm: far finer than the 2.5 mm a 250 mm/s
# move covers in one 10 ms plan sample.
CORNER_GRID_MM = 0.1
# Numerical slack on lengths, mm.
LENGTH_EPS_MM = 1e-6


def arc_length_mm(xy_mm: np.ndarray) -> np.ndarray:
    """Cumulative arc length at each vertex of a polyline, mm. [P, 2] -> [P], 0 first."""
    xy = np.asarray(xy_mm, float)
    out = np.zeros(xy.shape[0])
    out[1:] = np.cumsum(np.hypot(*np.diff(xy, axis=0).T))
    return out


def dedupe_vertices(xy_mm: np.ndarray) -> np.ndarray:
    """Drop consecutive repeated vertices (zero-length segments). [P, 2] -> [P', 2]."""
    xy = np.asarray(xy_mm, float)
    keep = np.ones(xy.shape[0], bool)
    keep[1:] = np.hypot(*np.diff(xy, axis=0).T) > 1e-9
    return xy[keep]


def point_at(xy_mm: np.ndarray, s_vertex_mm: np.ndarray, s_mm: np.ndarray) -> np.ndarray:
    """Points at arc lengths ``s_mm`` [Q] along a polyline [P, 2] with vertex arc lengths [P]. -> [Q, 2]."""
    return np.stack([np.interp(s_mm, s_vertex_mm, xy_mm[:, 0]), np.interp(s_mm, s_vertex_mm, xy_mm[:, 1])], -1)


def sub_path(xy_mm: np.ndarray, s_vertex_mm: np.ndarray, s0_mm: float, s1_mm: float) -> np.ndarray:
    """The part of a polyline between arc lengths s0 < s1, its vertices kept. -> [Q, 2]."""
    inner = (s_vertex_mm > s0_mm + LENGTH_EPS_MM) & (s_vertex_mm < s1_mm - LENGTH_EPS_MM)
    ends = point_at(xy_mm, s_vertex_mm, np.array([s0_mm, s1_mm]))
    return np.concatenate([ends[:1], xy_mm[inner], ends[1:]])


def turning_deg(xy_mm: np.ndarray) -> np.ndarray:
    """Turning angle at each vertex of a polyline, degrees (0 at the ends). [P, 2] -> [P]."""
    d = np.diff(np.asarray(xy_mm, float), axis=0)
    heading = np.arctan2(d[:, 1], d[:, 0])
    turn = np.zeros(len(xy_mm))
    turn[1:-1] = np.degrees(np.abs((np.diff(heading) + np.pi) % (2 * np.pi) - np.pi))
    return turn


def choose_break_mm(xy_mm: np.ndarray, s_vertex_mm: np.ndarray, s0_mm: float, reach_mm: float) -> float:
    """Where to end a cycle that starts at arc length ``s0_mm`` and can cover ``reach_mm``.

    The rest of the path needs at least n = ceil(rest / reach) cycles; the break keeps
    that number (what is left after it must fit n - 1 cycles of the same reach) and
    leaves no cycle shorter than half the balanced rest / n: it lies in
    [max(total - (n - 1)·reach, s0 + rest / 2n), s0 + reach]. Inside that window: the
    sharpest corner (turn >= CORNER_MIN_DEG) if there is one, else the point of least
    curvature change (read on a 1 mm resampling), ties going to the point nearest
    s0 + rest / n. Returns the break's arc length, mm.
    """
    total = float(s_vertex_mm[-1])
    rest = total - s0_mm
    n = math.ceil(rest / reach_mm - 1e-9)
    balanced = rest / n
    lo, hi = max(total - (n - 1) * reach_mm, s0_mm + 0.5 * balanced), s0_mm + reach_mm
    turn = turning_deg(xy_mm)
    corners = np.flatnonzero((turn >= CORNER_MIN_DEG) & (s_vertex_mm >= lo) & (s_vertex_mm <= hi))
    if corners.size:
        return float(s_vertex_mm[corners[np.argmax(turn[corners])]])
    s_grid = np.arange(lo, hi + LENGTH_EPS_MM, CUT_STEP_MM)
    if s_grid.size < 1:
        return hi
    # Curvature change at each candidate: the spread (max - min) of the turn per step
    # (rad per CUT_STEP_MM) within ±CUT_WINDOW_STEPS steps, read on points CUT_STEP_MM apart.
    pad = (CUT_WINDOW_STEPS + 1) * CUT_STEP_MM
    s_read = np.concatenate(
        [
            s_grid[0] - pad + CUT_STEP_MM * np.arange(CUT_WINDOW_STEPS + 1),
            s_grid,
            s_grid[-1] + CUT_STEP_MM * np.arange(1, CUT_WINDOW_STEPS + 2),
        ]
    )
    turn = np.radians(turning_deg(point_at(xy_mm, s_vertex_mm, s_read)))[1:-1]
    windows = np.lib.stride_tricks.sliding_window_view(turn, 2 * CUT_WINDOW_STEPS + 1)
    change = windows.max(axis=1) - windows.min(axis=1)  # one per s_grid point
    best = change <= np.min(change) + CURVATURE_TIE_RAD
    target = s0_mm + balanced
    choice = s_grid[best][np.argmin(np.abs(s_grid[best] - target))]
    return float(min(choice, hi))


@dataclasses.dataclass(frozen=True, eq=False)
class PathSpeedCap:
    """The fastest the nozzle may pass each point of a path: at a vertex turning by θ the
    direction changes within one plan sample, an acceleration of 2·v·sin(θ/2)/dt, so
    v ≤ a·dt / (2 sin(θ/2)) there; between vertices the cap rises as sqrt(v_c² + 2·a·|Δs|),
    the speed from which the nozzle can brake to v_c at ``a``.

    Attributes:
      s_mm: grid of arc length, mm, CORNER_GRID_MM apart. Shape [G].
      v_mm_s: the cap on the grid, mm/s (inf on a straight path). Shape [G].
    """

    s_mm: np.ndarray
    v_mm_s: np.ndarray

    @classmethod
    def of_path(
        cls, xy_mm: np.ndarray, accel_mm_s2: float, dt_s: float, v_max_mm_s: float, brake_mm_s2: float | None = None
    ) -> PathSpeedCap:
        """The cap for polyline ``xy_mm`` [P, 2]: corners at ``accel_mm_s2``, braking towards
        them at ``brake_mm_s2`` (default the same; lower leaves headroom for the discrete
        forward pass of :meth:`follow`); corners that allow ``v_max_mm_s`` are ignored."""
        brake = accel_mm_s2 if brake_mm_s2 is None else brake_mm_s2
        arc = arc_length_mm(xy_mm)
        turn = np.radians(turning_deg(xy_mm))
        # Only corners that limit the speed below v_max: 2 sin(θ/2) > a·dt / v_max.
        corners = np.flatnonzero(2.0 * np.sin(turn / 2.0) > accel_mm_s2 * dt_s / v_max_mm_s)
        grid = np.arange(0.0, arc[-1] + CORNER_GRID_MM, CORNER_GRID_MM)
        if corners.size == 0:
            return cls(grid, np.full(grid.size, np.inf))
        v_c = accel_mm_s2 * dt_s / (2.0 * np.sin(turn[corners] / 2.0))
        cap = np.full(grid.size, np.inf)
        # Running minimum over the corners (a [grid × corners] matrix can be 10⁸ on a spiral).
        for s_c, v in zip(arc[corners], v_c):
            reach = (v_max_mm_s**2 - v**2) / (2.0 * brake)  # beyond it the cap is above v_max
            lo, hi = np.searchsorted(grid, [s_c - reach, s_c + reach])
            cap[lo:hi] = np.minimum(cap[lo:hi], np.sqrt(v**2 + 2.0 * brake * np.abs(grid[lo:hi] - s_c)))
            # The grid cells either side of the corner hold the corner's own speed exactly.
            k = min(int(s_c / CORNER_GRID_MM), grid.size - 1)
            cap[k : k + 2] = np.minimum(cap[k : k + 2], v)
        return cls(grid, cap)

    def follow(self, speed_mm_s: np.ndarray, dt_s: float, accel_mm_s2: float) -> np.ndarray:
        """``speed_mm_s`` [P] (already within ``accel`` in time) lowered to the cap at the
        position each sample reaches — a forward pass in time, since where the nozzle is
        depends on how fast it went."""
        out = np.array(speed_mm_s, float)
        if not np.isfinite(self.v_mm_s).any():
            return out
        s, grid, cap, step = 0.0, self.s_mm, self.v_mm_s, CORNER_GRID_MM
        last = grid.size - 1
        for i in range(1, out.size):
            ahead = s + out[i - 1] * dt_s  # where this sample will be, about
            j = min(int(ahead / step), last)
            out[i] = min(out[i], float(cap[j]), out[i - 1] + accel_mm_s2 * dt_s)
            s += 0.5 * (out[i] + out[i - 1]) * dt_s
        return out


def sampled_acceleration_mm_s2(t_s: np.ndarray, pos_mm: np.ndarray) -> np.ndarray:
    """Magnitude of the nozzle's acceleration from sampled positions (second differences;
    ``run.safety`` reads plans with it too), mm/s², at each sample; 0 at both ends. Shapes:
    t_s [P], pos_mm [P, D] (D = 2 or 3) -> [P]."""
    out = np.zeros(t_s.size)
    if t_s.size > 2:
        v = np.diff(pos_mm, axis=0) / np.diff(t_s)[:, None]
        mid = 0.5 * (t_s[1:] + t_s[:-1])
        out[1:-1] = np.linalg.norm(np.diff(v, axis=0) / np.diff(mid)[:, None], axis=1)
    return out
