"""Drawings: SVG or PNG/JPEG line art -> ordered polylines in plate millimetres.

- SVG (parsed by ``svgelements``, which applies transforms and the viewBox and knows
  paths, lines, polylines, polygons, rects, circles, ellipses, arcs and Béziers): every
  *stroked* element, split into its subpaths, is flattened to a polyline whose chords stay
  within ``tolerance_mm`` of the curve. The stroke colour chooses the sauce; an explicit
  ``stroke-width`` sets the target width (after the transforms, in mm).
- PNG/JPEG line art (``scikit-image``): grey levels, Otsu threshold (the lines are the
  darker class), skeleton, traced into polylines between end points and junctions (closed
  loops as closed polylines), simplified with Douglas–Peucker; the width is the line
  thickness from the distance transform along the skeleton. One pixel is one drawing mm.

Limits (``MAX_*``): a file too large to load and order in seconds is refused with one
line naming the limit, an SVG before it is parsed (its size, shapes and numbers), an image
before it is decoded (its size from the header); path data svgelements would read only up
to a bad token (NaN, stray text) is refused naming the element, not drawn in part.

Frames: a drawing's own units are mm with y up (SVG and image rows point down, so y is
flipped); :func:`place_on_plate` scales and moves it into the plate frame, keeping the
aspect ratio. Widths scale with the drawing (what the preview shows is the drawing).
"""

from __future__ import annotations

import dataclasses
import math
import os
import re
from collections.abc import Mapping
from pathlib import Path

import numpy as np

from ka.cellconfig import Plate

# svgelements works in CSS pixels, 96 per inch, converting mm with its own rounded
# 0.0393701 in/mm (svgelements.Length.to_px): mm per px, its exact inverse.
MM_PER_PX = 1.0 / (96.0 * 0.0393701)
# Deepest subdivision when flattening a curve: 2^12 chords per segment bounds the work
# on a pathological path while reaching 0.01 mm on a 1 m arc.
_MAX_FLATTEN_DEPTH = 12
# Traced image polylines are simplified to at least this tolerance, px: below one pixel the
# skeleton's staircase would survive as a zigzag.
IMAGE_MIN_TOLERANCE_PX = 1.0
# Skeleton branches shorter than this many pixels are spurs of the thinning, dropped.
IMAGE_MIN_BRANCH_PX = 4
SUFFIXES = (".svg", ".png", ".jpg", ".jpeg")
# Bisection steps of the fitting scale: 2^-50 relative, far below a micrometre.
_FIT_BISECTION_STEPS = 50

# Limits on a drawing, so that a huge or hostile file is refused at once instead of filling
# the memory or planning for hours. A plate holds a few hundred strokes of sauce; these are
# far above any drawing the cell can draw and below what loads and orders in seconds.
MAX_DRAWING_BYTES = 20 * 2**20  # the file, checked before it is read
MAX_STROKES = 10_000  # SVG shape elements (counted before they are parsed) and strokes
MAX_SVG_NUMBERS = 100_000  # numbers in the SVG's path data and point lists (before parsing)
MAX_VERTICES = 1_000_000  # polyline vertices of the whole drawing once flattened
MAX_IMAGE_PIXELS = 4096 * 4096  # an image's size, read from its header before decoding
# No drawing spans a kilometre: a coordinate beyond this, mm, is a unit or export error
# (and the fit to the plate would scale its details below float resolution).
MAX_COORDINATE_MM = 1e6
_LIMIT_FIX = "simplify the drawing (fewer or simpler paths) or split it into several drawings"


class DrawingError(ValueError):
    """A drawing that cannot be used; the message names the problem and the fix."""


@dataclasses.dataclass(frozen=True, eq=False)
class DrawingStroke:
    """One continuous stroke.

    Attributes:
      xy_mm: polyline vertices, mm. Shape [P, 2], P >= 2.
      sauce: the sauce it is drawn with, or None (the planner's only sauce).
      width_mm: target width, mm, or None (the planner's --width-mm).
      colour: its stroke colour as ``#rrggbb`` (SVG) or None.
    """

    xy_mm: np.ndarray
    sauce: str | None = None
    width_mm: float | None = None
    colour: str | None = None

    @property
    def length_mm(self) -> float:
        d = np.diff(np.asarray(self.xy_mm, float), axis=0)
        return float(np.sum(np.hypot(d[:, 0], d[:, 1])))


@dataclasses.dataclass(frozen=True, eq=False)
class Drawing:
    """An ordered set of strokes."""

    strokes: tuple[DrawingStroke, ...]

    def bounds_mm(self) -> tuple[np.ndarray, np.ndarray]:
        """(min [2], max [2]) over every vertex, mm."""
        pts = np.concatenate([s.xy_mm for s in self.strokes])
        return pts.min(axis=0), pts.max(axis=0)


# ---------------------------------------------------------------------------------------
# Polylines


def resample_polyline(xy_mm: np.ndarray, step_mm: float) -> np.ndarray:
    """Points at uniform arc length along a polyline, the ends kept.

    n = ceil(L / step) equal arc-length intervals of L / n <= step_mm, every point on the
    input polyline (linear interpolation in arc length).

    Args:
      xy_mm: vertices, mm. Shape [P, 2], P >= 2.
      step_mm: largest arc-length spacing, mm, > 0.
    Returns:
      [n + 1, 2] points, mm.
    """
    xy = np.asarray(xy_mm, float)
    if xy.ndim != 2 or xy.shape[1] != 2 or xy.shape[0] < 2:
        raise ValueError(f"xy_mm must have shape [P, 2] with P >= 2, got {xy.shape}")
    if not step_mm > 0:
        raise ValueError(f"step_mm must be positive, got {step_mm}")
    seg = np.hypot(*np.diff(xy, axis=0).T)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    if s[-1] <= 0:
        return xy[[0, -1]]
    keep = np.concatenate([[True], seg > 0])  # np.interp needs increasing arc lengths
    n = max(1, math.ceil(s[-1] / step_mm - 1e-9))
    q = np.linspace(0.0, s[-1], n + 1)
    return np.stack([np.interp(q, s[keep], xy[keep, 0]), np.interp(q, s[keep], xy[keep, 1])], -1)


def _travel_mm(strokes: list[np.ndarray], start: np.ndarray) -> float:
    """Travel from ``start`` through the strokes in order (end of one to start of next), mm."""
    pos, total = start, 0.0
    for xy in strokes:
        total += float(np.hypot(*(xy[0] - pos)))
        pos = xy[-1]
    return total


def travel_length_mm(drawing: Drawing, start_xy_mm=(0.0, 0.0)) -> float:
    """Length of the pen-up moves to draw ``drawing`` in its order from ``start_xy_mm``, mm."""
    return _travel_mm([np.asarray(s.xy_mm, float) for s in drawing.strokes], np.asarray(start_xy_mm, float))


# Neighbour lists: the nearest stroke ends of each end. Improving 2-opt moves almost
# always join ends that are near each other; longer lists cost time and rarely gain.
_NEAREST_ENDS = 12
# At most this many improving 2-opt moves per stroke: a bound on the work whatever the
# input (a local optimum from the nearest-neighbour tour needs far fewer).
_TWO_OPT_MOVES_PER_STROKE = 20
# Distances closer than this tie, mm, and a move must gain more: round-off cannot cycle.
_TIE_MM = 1e-9


@dataclasses.dataclass(frozen=True, eq=False)
class _Ends:
    """The stroke ends of one ordering problem. End 2i is stroke i's start, 2i + 1 its end,
    end 2N the pen's start.

    Attributes:
      n: the number of strokes, N.
      xy_mm: every end, mm. Shape [2N + 1, 2].
      near: the ends of strokes nearest to each end, nearest first (an end of a stroke is
        its own nearest). Shape [2N + 1, K], K = min(``_NEAREST_ENDS``, 2N).
      near_mm: their distances, mm. Shape [2N + 1, K].
    """

    n: int
    xy_mm: np.ndarray
    near: np.ndarray
    near_mm: np.ndarray


def _stroke_ends(ends: np.ndarray, start: np.ndarray) -> _Ends:
    """The ends [N, 2, 2] (each stroke's start and end, mm) and the start [2], mm, with
    their neighbour lists (one KD-tree query for all)."""
    from scipy.spatial import cKDTree

    n = ends.shape[0]
    pts = np.concatenate([ends.reshape(-1, 2), np.asarray(start, float)[None]])
    k = min(_NEAREST_ENDS, 2 * n)
    near_mm, near = cKDTree(pts[:-1]).query(pts, k=k)
    return _Ends(n, pts, np.asarray(near).reshape(-1, k), np.asarray(near_mm).reshape(-1, k))


def _nearest_neighbour_tour(e: _Ends) -> list[tuple[int, bool]]:
    """Nearest-neighbour tour over the strokes, entering each at its nearer end.

    Ends within ``_TIE_MM`` of the nearest tie; ties go to the lower stroke index, then to
    its start. The nearest ends are looked up in the neighbour lists; when every end in a
    list is used, in a KD-tree over the ends left, rebuilt once a quarter of it is used.

    Returns:
      (stroke index, reversed) per step, N steps.
    """
    from scipy.spatial import cKDTree

    n, near, near_mm = e.n, e.near.tolist(), e.near_mm.tolist()  # read one at a time: lists
    alive = [True] * n
    tree, ids, used = None, [], 0  # the fallback tree, its point -> end id, ends used since built
    order, cur = [], 2 * n
    for _ in range(n):
        best, best_d, complete = -1, math.inf, False
        for q, d in zip(near[cur], near_mm[cur]):
            if d > best_d + _TIE_MM:
                complete = True  # nearest first: nothing after this ties
                break
            if alive[q // 2] and (best < 0 or q < best):
                best, best_d = q, min(best_d, d)
        k = 2 * _NEAREST_ENDS
        while not complete:
            if tree is None or 4 * used >= len(ids):
                ids = [p for p in range(2 * n) if alive[p // 2]]
                tree, used = cKDTree(e.xy_mm[ids]), 0
            k = min(k, len(ids))
            dk, jk = tree.query(e.xy_mm[cur], k=k)
            best, best_d = -1, math.inf
            for d, j in zip(np.atleast_1d(dk).tolist(), np.atleast_1d(jk).tolist()):
                if d > best_d + _TIE_MM:
                    complete = True
                    break
                q = ids[j]
                if alive[q // 2] and (best < 0 or q < best):
                    best, best_d = q, min(best_d, d)
            complete = complete or k == len(ids)
            k *= 2
        i = best // 2
        order.append((i, best % 2 == 1))
        alive[i] = False
        used += 2
        cur = best ^ 1  # the pen leaves at the other end
    return order


class _TwoOpt:
    """2-opt over oriented strokes with neighbour lists; never lengthens the travel.

    The pen's path is start, h0 t0, h1 t1, ... (the head and tail of each oriented stroke).
    Reversing the run of positions a..b also reverses each stroke in it: the pen-up moves
    (t[a-1], h[a]) and (t[b], h[b+1]) become (t[a-1], t[b]) and (h[a], h[b+1]). A move
    that shortens the travel makes at least one new move shorter than the old one at the
    same end, so it is searched from each end only among its neighbours. :meth:`run` ends
    when no pen-up move has a move that gains (a 2-opt optimum over the neighbour lists)
    or the budget (``_TWO_OPT_MOVES_PER_STROKE`` moves per stroke) is spent.

    Args:
      order: (stroke index, reversed) per position, the starting tour.
      e: the ends and their neighbour lists.
    """

    def __init__(self, order: list[tuple[int, bool]], e: _Ends) -> None:
        self.n, self.e = e.n, e
        # hd[a]: the end at the head of position a (its tail is hd[a] ^ 1, its stroke
        # hd[a] // 2); at[i]: the position of stroke i. Arrays: a reversal is a slice.
        self.hd = np.array([2 * i + rev for i, rev in order], np.int64)
        self.at = np.empty(self.n, np.int64)
        self.at[self.hd // 2] = np.arange(self.n)
        self.x, self.y = e.xy_mm[:, 0].tolist(), e.xy_mm[:, 1].tolist()  # read one at a time
        self.near, self.near_mm = e.near.tolist(), e.near_mm.tolist()
        self.budget = _TWO_OPT_MOVES_PER_STROKE * self.n

    def dist(self, p: int, q: int) -> float:
        return math.hypot(self.x[p] - self.x[q], self.y[p] - self.y[q])

    def before(self, a: int) -> int:
        """The end the pen comes from into position a."""
        return 2 * self.n if a == 0 else self.hd.item(a - 1) ^ 1

    def gain(self, a: int, b: int) -> float:
        """What reversing positions a..b shortens the travel by, mm."""
        x, y, hypot, hd = self.x, self.y, math.hypot, self.hd.item
        prev, h, t = self.before(a), hd(a), hd(b) ^ 1
        old = hypot(x[prev] - x[h], y[prev] - y[h]) - hypot(x[prev] - x[t], y[prev] - y[t])
        if b + 1 < self.n:
            after = hd(b + 1)
            old += hypot(x[t] - x[after], y[t] - y[after]) - hypot(x[h] - x[after], y[h] - y[after])
        return old

    def reverse(self, a: int, b: int) -> None:
        self.hd[a : b + 1] = self.hd[a : b + 1][::-1] ^ 1
        self.at[self.hd[a : b + 1] // 2] = np.arange(a, b + 1)

    def moves(self, a: int) -> list[tuple[int, int]]:
        """The runs (a', b') whose reversal replaces the pen-up move into position a by a
        shorter one at the same end."""
        at, hd = self.at.item, self.hd.item  # bound once: this is the inner loop
        prev, h = self.before(a), hd(a)
        d_in = self.dist(prev, h)
        runs = []
        for q, d in zip(self.near[prev], self.near_mm[prev]):  # new move (prev, q), q = t[m]
            if d >= d_in:
                break
            m = at(q // 2)
            if q != hd(m):
                if m >= a:
                    runs.append((a, m))
                elif m < a - 1:
                    runs.append((m + 1, a - 1))
        for q, d in zip(self.near[h], self.near_mm[h]):  # new move (h, q), q = h[m]
            if d >= d_in:
                break
            m = at(q // 2)
            if q == hd(m):
                if m > a:
                    runs.append((a, m - 1))
                elif m < a:
                    runs.append((m, a - 1))
        return runs

    def improvable(self) -> list[int]:
        """The strokes at the positions whose pen-up move has a move that gains: the
        candidates of :meth:`moves` and the gains of :meth:`gain`, for all positions at
        once (numpy)."""
        n, hd, at, e = self.n, self.hd, self.at, self.e

        def to(p: np.ndarray, q: np.ndarray) -> np.ndarray:
            return np.hypot(*(e.xy_mm[p] - e.xy_mm[q]).T)

        col = np.arange(n)[:, None]
        prev = np.concatenate([[2 * n], hd[:-1] ^ 1])
        d_in = to(prev, hd)
        found = []
        for ends_from, tails in ((prev, True), (hd, False)):
            q, dq = e.near[ends_from], e.near_mm[ends_from]  # [n, K]
            m = at[q // 2]
            ok = (dq < d_in[:, None]) & ((q != hd[m]) if tails else (q == hd[m]))
            if tails:  # runs (a, m) for m >= a, (m + 1, a - 1) for m < a - 1
                lo, hi = np.where(m >= col, col, m + 1), np.where(m >= col, m, col - 1)
                ok &= (m >= col) | (m < col - 1)
            else:  # runs (a, m - 1) for m > a, (m, a - 1) for m < a
                lo, hi = np.where(m > col, col, m), np.where(m > col, m - 1, col - 1)
                ok &= m != col
            found.append((np.broadcast_to(col, m.shape)[ok], lo[ok], hi[ok]))
        pos, lo, hi = (np.concatenate(f) for f in zip(*found))
        into_lo = np.where(lo == 0, 2 * n, hd[np.maximum(lo - 1, 0)] ^ 1)
        after = hd[np.minimum(hi + 1, n - 1)]
        gain = to(into_lo, hd[lo]) - to(into_lo, hd[hi] ^ 1)
        gain += np.where(hi + 1 < n, to(hd[hi] ^ 1, after) - to(hd[lo], after), 0.0)
        return sorted(set((hd[pos[gain > _TIE_MM]] // 2).tolist()))

    def sweep(self, strokes: list[int]) -> int:
        """Make the best move at each stroke's pen-up moves (in and out) while one gains,
        examining again the strokes at the moves a reversal changes; the moves made."""
        made, queue, queued = 0, strokes[::-1], [False] * self.n
        for i in strokes:
            queued[i] = True
        while queue and made < self.budget:
            i = queue.pop()
            queued[i] = False
            for a in (self.at.item(i), self.at.item(i) + 1):
                if a >= self.n:
                    continue
                best, move = _TIE_MM, None
                for run in self.moves(a):
                    g = self.gain(*run)
                    if g > best:
                        best, move = g, run
                if move is None:
                    continue
                lo, hi = move
                touched = {self.hd.item(c) // 2 for c in (lo - 1, lo, hi, hi + 1) if 0 <= c < self.n}
                self.reverse(lo, hi)
                made += 1
                for j in sorted(touched):
                    if not queued[j]:
                        queue.append(j)
                        queued[j] = True
                break
        self.budget -= made
        return made

    def run(self) -> list[tuple[int, bool]]:
        """The improved tour: (stroke index, reversed) per position."""
        # A reversal turns strokes round elsewhere too, which may open moves where it
        # touched nothing: each sweep starts from every stroke with a move that gains.
        while self.budget > 0:
            todo = self.improvable()
            if not todo or not self.sweep(todo):
                break
        return [(h // 2, h % 2 == 1) for h in self.hd.tolist()]


def _order_group(strokes: list[DrawingStroke], start: np.ndarray) -> tuple[list[DrawingStroke], np.ndarray]:
    """One sauce's strokes ordered and oriented from ``start`` [2], mm; and where the pen ends."""
    e = _stroke_ends(np.array([[s.xy_mm[0], s.xy_mm[-1]] for s in strokes], float), start)
    best: tuple[float, list[np.ndarray], list[tuple[int, bool]]] | None = None
    for seed in (_nearest_neighbour_tour(e), [(i, False) for i in range(len(strokes))]):
        order = _TwoOpt(seed, e).run()
        oriented = [strokes[i].xy_mm[::-1] if rev else strokes[i].xy_mm for i, rev in order]
        cost = _travel_mm(oriented, start)
        if best is None or cost < best[0] - _TIE_MM:
            best = (cost, oriented, order)
    assert best is not None  # strokes is not empty
    _, oriented, order = best
    out = [dataclasses.replace(strokes[i], xy_mm=np.ascontiguousarray(xy)) for (i, _), xy in zip(order, oriented)]
    return out, np.asarray(out[-1].xy_mm[-1], float)


def order_strokes(drawing: Drawing, start_xy_mm=(0.0, 0.0)) -> Drawing:
    """Order and orient strokes to shorten the pen-up travel from ``start_xy_mm``.

    Strokes of one sauce stay together (a bottle change costs far more than any travel),
    the sauces in the order they first appear. Within a sauce: nearest neighbour (entering
    each stroke at its nearer end), then 2-opt with stroke reversal from both that tour and
    the input order, keeping the shorter — so the travel is never longer than in the input
    order (for one sauce; with several, within each sauce's strokes). Both searches look at
    the nearest ends of each end only (KD-tree neighbour lists), not at every stroke, and
    the 2-opt makes at most ``_TWO_OPT_MOVES_PER_STROKE`` moves per stroke; up to 6 strokes
    the lists hold every end and the result is a full 2-opt optimum.
    """
    if not drawing.strokes:
        return drawing
    groups: dict[str | None, list[DrawingStroke]] = {}
    for s in drawing.strokes:
        groups.setdefault(s.sauce, []).append(s)
    pos, out = np.asarray(start_xy_mm, float), []
    for strokes in groups.values():
        ordered, pos = _order_group(strokes, pos)
        out.extend(ordered)
    return Drawing(tuple(out))


# ---------------------------------------------------------------------------------------
# Placement


def _scaled(drawing: Drawing, scale: float, centre: np.ndarray, offset: np.ndarray) -> Drawing:
    return Drawing(
        tuple(
            dataclasses.replace(
                s,
                xy_mm=(np.asarray(s.xy_mm, float) - centre) * scale + offset,
                width_mm=None if s.width_mm is None else s.width_mm * scale,
            )
            for s in drawing.strokes
        )
    )


def _fits_circle(pts: np.ndarray, offset: np.ndarray, half_w: float, scale: float, radius: float) -> bool:
    return bool(np.max(np.hypot(*(scale * pts + offset).T)) + scale * half_w <= radius)


def _check_strokes(drawing: Drawing) -> None:
    """Every vertex finite and within ``MAX_COORDINATE_MM``, every width None or > 0."""
    for i, s in enumerate(drawing.strokes):
        xy = np.asarray(s.xy_mm, float)
        if not np.all(np.isfinite(xy)):
            raise DrawingError(f"stroke {i} has a non-finite coordinate; give finite coordinates (mm)")
        reach = float(np.max(np.abs(xy)))
        if reach > MAX_COORDINATE_MM:
            raise DrawingError(
                f"the drawing's coordinates are out of range: stroke {i} reaches {reach:.3g} mm, beyond "
                f"±{MAX_COORDINATE_MM:g} mm; check its coordinates and units"
            )
        if s.width_mm is not None and not (math.isfinite(s.width_mm) and s.width_mm > 0):
            raise DrawingError(f"stroke {i} has width {s.width_mm:g} mm, but a stroke width must be > 0")


def place_on_plate(
    drawing: Drawing, plate: Plate, *, scale: float | None = None, offset_mm: tuple[float, float] | None = None
) -> Drawing:
    """Scale and move a drawing into the plate frame, keeping its aspect ratio.

    The drawing's bounding-box centre goes to ``offset_mm`` (default: the plate centre).
    Without ``scale``, the largest scale at which every stroke, half its width included,
    lies inside the plate's drawable area (plate minus margin). Widths scale too.

    Raises:
      DrawingError: no strokes, a non-finite or out-of-range coordinate, a width that is
        not > 0, a bad scale or offset, or a drawing that leaves the drawable area.
    """
    if not drawing.strokes:
        raise DrawingError("the drawing has no strokes to place; give a drawing with at least one path")
    _check_strokes(drawing)
    lo, hi = drawing.bounds_mm()
    centre = 0.5 * (lo + hi)
    offset = np.zeros(2) if offset_mm is None else np.asarray(offset_mm, float)
    if offset.shape != (2,) or not np.all(np.isfinite(offset)):
        raise DrawingError(f"offset must be two finite numbers (x, y in mm), got {offset_mm!r}")
    half_w = max((s.width_mm or 0.0) for s in drawing.strokes) / 2.0
    hx, hy = plate.drawable_half_extent_mm()
    circle = plate.shape == "circle"
    area = f"the drawable radius {hx:g} mm" if circle else f"the drawable {2 * hx:g} × {2 * hy:g} mm"
    if scale is None:
        pts = np.concatenate([s.xy_mm for s in drawing.strokes]) - centre
        reach = float(np.max(np.hypot(*pts.T))) + half_w  # from the centre, half a width included, mm
        if reach <= 0:
            raise DrawingError("the drawing has no extent (all its points coincide); give strokes of some length")
        outside = float(np.hypot(*offset)) >= hx if circle else abs(offset[0]) >= hx or abs(offset[1]) >= hy
        if outside:
            raise DrawingError(
                f"the offset ({offset[0]:g}, {offset[1]:g}) mm leaves no room: it is outside {area}; "
                f"choose an offset nearer the plate centre"
            )
        if circle:
            # |s·p + o| + s·half_w lies between s·reach - |o| and s·reach + |o|: every scale
            # up to (R - |o|) / reach fits, none beyond (R + |o|) / reach; the fit is convex
            # in s, so bisection between the two finds the largest.
            lo_s, hi_s = (hx - float(np.hypot(*offset))) / reach, (hx + float(np.hypot(*offset))) / reach
            for _ in range(_FIT_BISECTION_STEPS):
                mid = 0.5 * (lo_s + hi_s)
                lo_s, hi_s = (mid, hi_s) if _fits_circle(pts, offset, half_w, mid, hx) else (lo_s, mid)
            scale = lo_s
        else:
            ext = np.max(np.abs(pts), axis=0) + half_w
            room = np.array([hx - abs(offset[0]), hy - abs(offset[1])])
            with np.errstate(divide="ignore"):  # a straight line has no extent across: no limit there
                scale = float(np.min(room / ext))
    elif not (math.isfinite(scale) and scale > 0):
        raise DrawingError(f"scale must be a positive number, got {scale}")
    placed = _scaled(drawing, scale, centre, offset)
    for i, s in enumerate(placed.strokes):
        inside = plate.contains(s.xy_mm[:, 0], s.xy_mm[:, 1])
        if not inside.all():
            p = s.xy_mm[int(np.argmin(inside))]
            raise DrawingError(
                f"the drawing does not fit the plate at scale {scale:g}: stroke {i} reaches "
                f"({p[0]:.0f}, {p[1]:.0f}) mm, outside {area}; choose a smaller --scale, another "
                f"--offset-mm, or leave --scale out to fit it automatically"
            )
    return placed


# ---------------------------------------------------------------------------------------
# SVG


def _flatten_segment(seg, tol_px: float) -> np.ndarray:
    """Points along one svgelements segment (Line, Arc, QuadraticBezier, CubicBezier),
    chords within ``tol_px`` of the curve (midpoint test, recursive halving). [K, 2], start
    included."""
    import svgelements as se

    if isinstance(seg, (se.Line, se.Close)):
        return np.array([[seg.start.x, seg.start.y], [seg.end.x, seg.end.y]], float)
    t = np.linspace(0.0, 1.0, 5)
    for _ in range(_MAX_FLATTEN_DEPTH):
        mid = 0.5 * (t[1:] + t[:-1])
        p, m = np.asarray(seg.npoint(t), float), np.asarray(seg.npoint(mid), float)
        chord_mid = 0.5 * (p[1:] + p[:-1])
        bad = np.hypot(*(m - chord_mid).T) > tol_px
        if not bad.any():
            return p
        t = np.sort(np.concatenate([t, mid[bad]]))
    return np.asarray(seg.npoint(t), float)


def _colour_key(colour: str, where: str) -> str:
    import svgelements as se

    text = str(colour).strip().lower()
    try:
        c = se.Color(text)
    except (ValueError, TypeError):
        c = None
    # svgelements reads any unknown text as opaque black (value 255): only black may give it.
    black = text in ("black", "#000", "#000000", "#000f", "#000000ff") or text.replace(" ", "") == "rgb(0,0,0)"
    if c is None or c.value is None or (c.value == 255 and not black):
        raise DrawingError(f"{where}: {colour!r} is not a colour; use a name (red) or #rrggbb")
    return c.hex[:7].lower()


# Path data and point lists are read with svgelements' own number syntax. Its reader stops
# silently at the first token it does not know (the SVG rule "render up to the error"),
# dropping the rest of the path, so such data is refused here instead.
_SVG_NUMBER = re.compile(r"[-+]?[0-9]*\.?[0-9]+(?:[eE][-+]?[0-9]+)?")  # svgelements.PATTERN_FLOAT
_NOT_PATH_DATA = re.compile(r"[^MmZzLlHhVvCcSsQqTtAa\s,]")  # once the numbers are taken out
_NOT_POINT_LIST = re.compile(r"[^\s,]")
_LENGTH = re.compile(rf"\s*{_SVG_NUMBER.pattern}\s*(?:cm|mm|Q|in|pt|pc|px|em|ex|ch|rem|vw|vh|vmin|vmax|%)?\s*")
_NON_FINITE = re.compile(r"[-+]?(?:nan|inf(?:inity)?)", re.IGNORECASE)
_SHAPE_TAGS = ("path", "line", "polyline", "polygon", "rect", "circle", "ellipse")
_LENGTH_ATTRS = ("x", "y", "x1", "y1", "x2", "y2", "cx", "cy", "r", "rx", "ry", "width", "height", "stroke-width")


def _element_name(tag: str, element_id: str | None, ordinal: int) -> str:
    """``<path id="wave">``, or ``<path> #3`` (the third <path>) when it has no id."""
    return f'<{tag} id="{element_id}">' if element_id else f"<{tag}> #{ordinal}"


def _read_numbers(text: str, other: re.Pattern[str]) -> tuple[int, str | None]:
    """(how many numbers ``text`` holds, the first word that is neither a number nor
    allowed around them — ``other`` matches a character that is not — or None)."""
    rest, count = _SVG_NUMBER.subn(" ", text)
    bad = other.search(rest)
    return count, None if bad is None else re.split(r"[\s,]", rest[bad.start() :], maxsplit=1)[0][:24]


def _check_shape(path: Path, tag: str, where: str, attrib: Mapping[str, str]) -> int:
    """Check one shape element's geometry (path data, point list, lengths); its number of
    path-data and point-list numbers.

    Raises:
      DrawingError: a non-finite or unreadable number, an odd number of point coordinates,
        a <path> without data; naming the element.
    """
    if tag == "path" and "d" not in attrib:  # svgelements fails on it with a TypeError
        raise DrawingError(f"{path}: {where} has no path data (no 'd'); give it one or remove the element")
    numbers = 0
    for attr, other, what in (("d", _NOT_PATH_DATA, "path data"), ("points", _NOT_POINT_LIST, "points")):
        text = attrib.get(attr)
        if text is None:
            continue
        count, bad = _read_numbers(text, other)
        if bad is not None and _NON_FINITE.fullmatch(bad):
            raise DrawingError(
                f"{path}: {where} has a non-finite coordinate ({bad!r}) in its {what}; fix or remove the element"
            )
        if bad is not None:
            raise DrawingError(f"{path}: {where} has unreadable {what} at {bad!r}; fix or remove the element")
        if attr == "points" and count % 2:
            raise DrawingError(
                f"{path}: {where} has an odd number of coordinates ({count}) in its points; give x,y pairs"
            )
        numbers += count
    for attr in _LENGTH_ATTRS:
        text = attrib.get(attr)
        if text is not None and not _LENGTH.fullmatch(text):
            raise DrawingError(f"{path}: {where} has {attr}={text!r}, which is not a number; fix or remove the element")
    return numbers


def _scan_svg(path: Path) -> None:
    """Check an SVG before it is parsed: at most ``MAX_STROKES`` shapes and
    ``MAX_SVG_NUMBERS`` numbers, and every shape's geometry readable (:func:`_check_shape`).
    Streams the XML, one element in memory at a time.

    Raises:
      DrawingError: naming the element or the limit, and the fix.
    """
    from xml.etree.ElementTree import ParseError, iterparse

    numbers, per_tag = 0, dict.fromkeys(_SHAPE_TAGS, 0)
    try:
        for _, element in iterparse(path, events=("end",)):
            tag = element.tag.rpartition("}")[2]
            if tag in per_tag:
                per_tag[tag] += 1
                if sum(per_tag.values()) > MAX_STROKES:
                    raise DrawingError(f"{path}: more than {MAX_STROKES} shapes, the limit for a drawing; {_LIMIT_FIX}")
                where = _element_name(tag, element.get("id"), per_tag[tag])
                numbers += _check_shape(path, tag, where, element.attrib)
                if numbers > MAX_SVG_NUMBERS:
                    raise DrawingError(
                        f"{path}: more than {MAX_SVG_NUMBERS} numbers in its path data and point lists, the "
                        f"limit for a drawing; {_LIMIT_FIX}"
                    )
            element.clear()
    except ParseError as exc:
        raise DrawingError(f"{path}: not a readable SVG (ParseError: {exc}); check the file") from None


def _malformed_path(path: Path) -> str:
    """The first <path> whose data svgelements cannot read, named (for the error message)."""
    from xml.etree.ElementTree import iterparse

    import svgelements as se

    ordinal = 0
    for _, element in iterparse(path, events=("end",)):
        if element.tag.rpartition("}")[2] == "path":
            ordinal += 1
            try:
                se.Path(element.get("d", ""))
            except ValueError:
                return _element_name("path", element.get("id"), ordinal)
        element.clear()
    return "a shape"


def _polyline_px(subpath, tol_px: float) -> np.ndarray:
    """One svgelements subpath flattened, px: the start, then each segment's points after
    its start (lines and closes add their end; curves are flattened). [K, 2]."""
    import svgelements as se

    pts: list[np.ndarray] = []
    for seg in se.Path(subpath):
        if isinstance(seg, se.Move):
            continue
        if not pts:
            pts.append(np.array([[seg.start.x, seg.start.y]], float))
        if isinstance(seg, (se.Line, se.Close)):
            pts.append(np.array([[seg.end.x, seg.end.y]], float))
        else:
            pts.append(_flatten_segment(seg, tol_px)[1:])
    return np.concatenate(pts) if pts else np.empty((0, 2))


# A stroke read from a file: polyline [P, 2] in mm with y up, colour '#rrggbb' or None,
# the file's width for it in mm (SVG stroke-width, image line thickness) or None, and the
# element it came from (for messages).
_RawStroke = tuple[np.ndarray, str | None, float | None, str]


def _svg_strokes(path: Path, tol_mm: float) -> list[_RawStroke]:
    """The stroked subpaths of an SVG, checked by :func:`_scan_svg` first and flattened.

    Raises:
      DrawingError: unreadable file or element, a non-finite or out-of-range coordinate,
        more than ``MAX_STROKES`` strokes or ``MAX_VERTICES`` vertices.
    """
    import svgelements as se

    _scan_svg(path)
    try:
        # on_error="raise": a shape svgelements cannot read is an error, not left out.
        doc = se.SVG.parse(str(path), on_error="raise")
    except ValueError:
        where = _malformed_path(path)
        raise DrawingError(
            f"{path}: {where} has malformed path data (a command with a number missing); fix or remove the element"
        ) from None
    except Exception as exc:  # svgelements raises ElementTree and its own errors alike
        raise DrawingError(f"{path}: not a readable SVG ({type(exc).__name__}: {exc}); check the file") from None
    out: list[_RawStroke] = []
    tol_px = tol_mm / MM_PER_PX
    vertices, per_tag = 0, dict.fromkeys(_SHAPE_TAGS, 0)
    for element in doc.elements():
        if not isinstance(element, se.Shape):
            continue
        tag = str(element.values.get("tag", "shape"))
        per_tag[tag] = per_tag.get(tag, 0) + 1
        if element.stroke is None or element.stroke.value is None:
            continue  # fill-only shapes and unstroked elements draw nothing
        if element.values.get("visibility") == "hidden" or element.values.get("display") == "none":
            continue
        where = _element_name(tag, element.id, per_tag[tag])
        colour = element.stroke.hex[:7].lower()
        width = float(element.stroke_width) * MM_PER_PX if element.values.get("stroke-width") is not None else None
        for sub in se.Path(element).as_subpaths():
            xy = _polyline_px(sub, tol_px) * MM_PER_PX
            if xy.shape[0] < 2:
                continue
            if not np.all(np.isfinite(xy)):
                raise DrawingError(
                    f"{path}: {where} has a non-finite coordinate (a number too large, or a transform "
                    f"that is not finite); fix or remove the element"
                )
            reach = float(np.max(np.abs(xy)))
            if reach > MAX_COORDINATE_MM:
                raise DrawingError(
                    f"{path}: the drawing's coordinates are out of range: {where} reaches {reach:.3g} mm, "
                    f"beyond ±{MAX_COORDINATE_MM:g} mm; check its coordinates, units and viewBox"
                )
            xy[:, 1] = -xy[:, 1]
            if np.sum(np.hypot(*np.diff(xy, axis=0).T)) <= 0:
                continue
            out.append((xy, colour, width, where))
            vertices += xy.shape[0]
            if len(out) > MAX_STROKES:
                raise DrawingError(f"{path}: more than {MAX_STROKES} strokes, the limit for a drawing; {_LIMIT_FIX}")
            if vertices > MAX_VERTICES:
                raise DrawingError(
                    f"{path}: more than {MAX_VERTICES} vertices once its curves are flattened at "
                    f"{tol_mm:g} mm, the limit for a drawing; {_LIMIT_FIX}, or flatten with a larger tolerance"
                )
    return out


# ---------------------------------------------------------------------------------------
# Images


_NEIGHBOURS = [(-1, -1), (-1, 0), (-1, 1), (0, -1), (0, 1), (1, -1), (1, 0), (1, 1)]


@dataclasses.dataclass(frozen=True, eq=False)
class Branch:
    """A traced skeleton branch: pixel path [K, 2] (row, col) and the nodes at its ends
    (a junction cluster's label, or a free end's own negative id)."""

    rc: np.ndarray
    start: int
    end: int

    @property
    def length_px(self) -> float:
        return float(np.sum(np.hypot(*np.diff(self.rc, axis=0).T)))


def trace_skeleton(skeleton: np.ndarray) -> list[Branch]:
    """Branches of a one-pixel-wide skeleton (8-connected), as pixel paths between nodes.

    Nodes are free ends (one neighbour) and junctions (three or more); adjacent junction
    pixels form one node (thinning leaves 2×2 clumps at crossings). Loops with no node are
    traced from their first pixel back to it (start == end).

    Args:
      skeleton: boolean image [H, W].
    Returns:
      the branches; a branch inside one junction clump is left out.
    """
    from scipy import ndimage

    sk = np.pad(np.asarray(skeleton, bool), 1)
    on = set(zip(*(a.tolist() for a in np.nonzero(sk))))

    def neighbours(p):
        return [(p[0] + dr, p[1] + dc) for dr, dc in _NEIGHBOURS if (p[0] + dr, p[1] + dc) in on]

    degree = {p: len(neighbours(p)) for p in on}
    junction = np.zeros(sk.shape, bool)
    for p, d in degree.items():
        junction[p] = d >= 3
    labels, _ = ndimage.label(junction, structure=np.ones((3, 3)))
    free_ids: dict = {}

    def node(p) -> int | None:
        if labels[p]:
            return int(labels[p])
        if degree[p] <= 1:
            return free_ids.setdefault(p, -1 - len(free_ids))
        return None

    used: set[frozenset] = set()
    branches = []

    def walk(a, b):
        line = [a, b]
        used.add(frozenset((a, b)))
        while node(line[-1]) is None and line[-1] != line[0]:
            step = [n for n in neighbours(line[-1]) if frozenset((line[-1], n)) not in used]
            if not step:
                break
            # Prefer 4-connected steps so that a diagonal shortcut does not skip a pixel.
            step.sort(key=lambda n: abs(n[0] - line[-1][0]) + abs(n[1] - line[-1][1]))
            used.add(frozenset((line[-1], step[0])))
            line.append(step[0])
        return line

    starts = sorted(p for p in on if node(p) is not None)
    for a in starts + sorted(on):  # then loops without any node
        for b in neighbours(a):
            if frozenset((a, b)) in used:
                continue
            line = walk(a, b)
            ka, kb = node(line[0]), node(line[-1])
            if ka is None:  # a loop: its first pixel is its node
                ka = kb = free_ids.setdefault(line[0], -1 - len(free_ids))
            if ka is not None and ka == kb and ka > 0 and all(labels[p] for p in line):
                continue  # inside one junction clump
            branches.append(Branch(np.array(line, float) - 1.0, ka, kb if kb is not None else ka))
    return branches


def _node_ends(branches: list[Branch]) -> dict[int, list[tuple[int, int]]]:
    """Node -> [(branch index, 0 at its start / -1 at its end)], loops left out."""
    ends: dict[int, list[tuple[int, int]]] = {}
    for i, br in enumerate(branches):
        if br.start == br.end and np.array_equal(br.rc[0], br.rc[-1]):
            continue
        ends.setdefault(br.start, []).append((i, 0))
        ends.setdefault(br.end, []).append((i, -1))
    return ends


def prune_spurs(branches: list[Branch], thickness_px: np.ndarray) -> list[Branch]:
    """Drop skeleton spurs: branches from a free end to a junction no longer than the line
    is thick there (thinning leaves them at a thick line's corners and tips)."""
    keep = []
    for br in branches:
        free = (br.start < 0, br.end < 0)
        local = float(np.max(thickness_px[br.rc[:, 0].astype(int), br.rc[:, 1].astype(int)]))
        if free[0] != free[1] and br.length_px <= max(local, IMAGE_MIN_BRANCH_PX):
            continue
        keep.append(br)
    return keep


def merge_branches(branches: list[Branch]) -> list[np.ndarray]:
    """Join branches that meet at a node where exactly two branch ends are left (after
    pruning: the former junctions along one line); returns the pixel paths [K, 2]."""
    branches = list(branches)
    while True:
        pair = next((v for v in _node_ends(branches).values() if len(v) == 2), None)
        if pair is None:
            return [br.rc for br in branches]
        (i, ei), (j, ej) = pair
        a = branches[i] if ei == -1 else Branch(branches[i].rc[::-1], branches[i].end, branches[i].start)
        if i == j:  # both ends of one branch: it closes into a loop
            rc = np.concatenate([a.rc, a.rc[:1]])
            branches[i] = Branch(rc, a.start, a.start)
            continue
        b = branches[j] if ej == 0 else Branch(branches[j].rc[::-1], branches[j].end, branches[j].start)
        joined = Branch(np.concatenate([a.rc, b.rc]), a.start, b.end)
        branches = [br for k, br in enumerate(branches) if k not in (i, j)] + [joined]


def _image_strokes(path: Path, tol_mm: float) -> list[_RawStroke]:
    """(polyline [P, 2] in px with y up, None, line thickness px, "line i") per traced branch.

    Raises:
      DrawingError: an unreadable image, one over ``MAX_IMAGE_PIXELS``, or no lines.
    """
    import imageio.v3 as iio  # scikit-image's own reader; Pillow decodes PNG and JPEG
    from scipy import ndimage
    from skimage import color, filters, measure, morphology

    try:
        shape = iio.improps(str(path), plugin="pillow").shape  # from the header, not decoded
        if math.prod(shape[:2]) > MAX_IMAGE_PIXELS:
            raise DrawingError(
                f"{path}: the image is {shape[1]} × {shape[0]} pixels, above the limit of "
                f"{MAX_IMAGE_PIXELS} pixels for a drawing; scale it down"
            )
        img = np.asarray(iio.imread(str(path), plugin="pillow"), float)
    except DrawingError:
        raise
    except Exception as exc:  # imageio / PIL raise many types on a bad file
        raise DrawingError(f"{path}: not a readable image ({type(exc).__name__}); give a PNG or JPEG") from None
    if img.ndim == 3 and img.shape[-1] == 4:  # transparent background reads as white
        alpha = img[..., 3:] / (255.0 if img.max() > 1 else 1.0)
        img = img[..., :3] * alpha + (255.0 if img.max() > 1 else 1.0) * (1 - alpha)
    if img.ndim == 3:
        img = color.rgb2gray(img[..., :3] / (255.0 if img.max() > 1 else 1.0))
    if img.ndim != 2 or min(img.shape) < 3 or np.ptp(img) == 0:
        raise DrawingError(f"{path}: the image has no lines (a single grey level); give line art on a plain background")
    ink = img < filters.threshold_otsu(img)
    if ink.mean() > 0.5:  # light lines on a dark background
        ink = ~ink
    ink = morphology.remove_small_objects(ink, max_size=8)  # specks of up to 8 px
    skeleton = morphology.skeletonize(ink)
    depth = ndimage.distance_transform_edt(ink)
    out: list[_RawStroke] = []
    tol = max(tol_mm, IMAGE_MIN_TOLERANCE_PX)
    thickness_px = 2.0 * depth - 1.0  # EDT at a centre pixel of a T-pixel line: (T + 1) / 2
    for rc in merge_branches(prune_spurs(trace_skeleton(skeleton), thickness_px)):
        thickness = float(np.median(thickness_px[rc[:, 0].astype(int), rc[:, 1].astype(int)]))
        if len(rc) < IMAGE_MIN_BRANCH_PX or np.sum(np.hypot(*np.diff(rc, axis=0).T)) <= thickness:
            continue  # a stub no longer than the line is thick: a crossing's core
        rc = measure.approximate_polygon(rc, tol)
        xy = np.stack([rc[:, 1], -rc[:, 0]], -1)
        out.append((xy, None, max(thickness, 1.0), f"line {len(out)}"))
    if len(out) > MAX_STROKES:
        raise DrawingError(f"{path}: more than {MAX_STROKES} lines, the limit for a drawing; {_LIMIT_FIX}")
    return out


# ---------------------------------------------------------------------------------------
# Loading


def load_drawing(
    path: str | os.PathLike[str],
    *,
    colour_to_sauce: Mapping[str, str] | None = None,
    default_sauce: str | None = None,
    width_mm: float | None = None,
    tolerance_mm: float = 0.2,
) -> Drawing:
    """Read a drawing (``.svg``, ``.png``, ``.jpg``/``.jpeg`` by suffix) into polylines, mm.

    Args:
      path: the drawing file.
      colour_to_sauce: stroke colour (name or #rrggbb) -> sauce (SVG).
      default_sauce: sauce of strokes whose colour is not in the map (or of every stroke
        when there is no map); None leaves them to the planner's only sauce.
      width_mm: target width of every stroke, mm (overrides SVG widths and image thickness).
      tolerance_mm: largest distance of a flattened chord from the curve, in the drawing's
        own mm (before placement scales it); images: at least one pixel.
    Raises:
      DrawingError: missing, unreadable or too large a file (the ``MAX_*`` limits), unknown
        suffix, nothing drawable, a non-finite or out-of-range coordinate, a stroke width
        that is not > 0 (unless ``width_mm`` replaces it), a colour with no sauce.
    """
    path = Path(path)
    if path.is_dir():
        raise DrawingError(f"{path}: is a directory, not a drawing file; give the path of an SVG, PNG or JPEG file")
    suffix = path.suffix.lower()
    if suffix not in SUFFIXES:
        raise DrawingError(f"{path}: unknown drawing type {path.suffix!r}; give one of {', '.join(SUFFIXES)}")
    if not path.is_file():
        raise DrawingError(f"{path}: no such drawing file; check the path")
    size = path.stat().st_size
    if size > MAX_DRAWING_BYTES:
        raise DrawingError(
            f"{path}: {size / 2**20:.1f} MiB, above the limit of {MAX_DRAWING_BYTES / 2**20:g} MiB for a "
            f"drawing; {_LIMIT_FIX}"
        )
    if not tolerance_mm > 0:
        raise DrawingError(f"tolerance must be positive, got {tolerance_mm} mm")
    if width_mm is not None and not (math.isfinite(width_mm) and width_mm > 0):
        raise DrawingError(f"width must be a positive number of mm, got {width_mm}")
    mapping = {_colour_key(k, "colour map"): v for k, v in (colour_to_sauce or {}).items()}
    raw = _svg_strokes(path, tolerance_mm) if suffix == ".svg" else _image_strokes(path, tolerance_mm)
    if not raw:
        what = "stroked paths (fill-only shapes are not drawn)" if suffix == ".svg" else "lines"
        raise DrawingError(f"{path}: no drawable {what}; give a drawing with at least one stroked line")
    if width_mm is None:
        for _, _, width, where in raw:
            if width is not None and not (math.isfinite(width) and width > 0):
                raise DrawingError(
                    f"{path}: {where} has stroke-width {width:g} mm, but a stroke width must be > 0; "
                    f"set a positive stroke-width or give one width for every stroke (--width-mm)"
                )
    colours = sorted({colour for _, colour, _, _ in raw if colour is not None})
    if mapping and default_sauce is None and colours and not set(colours) & set(mapping):
        known = ", ".join(f"{k}={v}" for k, v in mapping.items())
        raise DrawingError(
            f"{path}: the colour map ({known}) names none of the drawing's stroke colours "
            f"({', '.join(colours)}); map those (--sauces '{colours[0]}=SAUCE,...')"
        )
    strokes = []
    for i, (xy, colour, width, where) in enumerate(raw):
        sauce = default_sauce
        if mapping and colour is not None:
            if colour in mapping:
                sauce = mapping[colour]
            elif default_sauce is None:
                known = ", ".join(f"{k}={v}" for k, v in mapping.items())
                raise DrawingError(
                    f"{path}: stroke {i} ({where}) has colour {colour}, which the colour map ({known}) does "
                    f"not name; add it (--sauces '...,{colour}=SAUCE') or give a default sauce"
                )
        strokes.append(
            DrawingStroke(xy_mm=xy, sauce=sauce, width_mm=width_mm if width_mm is not None else width, colour=colour)
        )
    return Drawing(tuple(strokes))
