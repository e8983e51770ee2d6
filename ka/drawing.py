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

Frames: a drawing's own units are mm with y up (SVG and image rows point down, so y is
flipped); :func:`place_on_plate` scales and moves it into the plate frame, keeping the
aspect ratio. Widths scale with the drawing (what the preview shows is the drawing).
"""

from __future__ import annotations

import dataclasses
import math
import os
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


def _two_opt(order: list[tuple[int, bool]], ends: np.ndarray, start: np.ndarray) -> list[tuple[int, bool]]:
    """2-opt over oriented strokes: reversing a run of the sequence also reverses each
    stroke in it. ``ends`` [N, 2, 2] holds each stroke's (start, end). Never lengthens."""
    order = list(order)
    n = len(order)

    def head(k: int) -> np.ndarray:  # where oriented stroke k starts
        i, rev = order[k]
        return ends[i, 1 if rev else 0]

    def tail(k: int) -> np.ndarray:  # where it ends
        i, rev = order[k]
        return ends[i, 0 if rev else 1]

    improved = True
    while improved:
        improved = False
        for a in range(n):
            prev = start if a == 0 else tail(a - 1)
            heads = np.array([head(k) for k in range(a, n)])
            tails = np.array([tail(k) for k in range(a, n)])
            nxt = np.array([head(k + 1) if k + 1 < n else [np.nan, np.nan] for k in range(a, n)])
            before = np.hypot(*(heads[0] - prev)) + np.nan_to_num(np.hypot(*(nxt - tails).T))
            after = np.hypot(*(tails - prev).T) + np.nan_to_num(np.hypot(*(nxt - heads[0]).T))
            gain = before - after
            b = int(np.argmax(gain))
            if gain[b] > 1e-9:
                run = order[a : a + b + 1]
                order[a : a + b + 1] = [(i, not rev) for i, rev in reversed(run)]
                improved = True
    return order


def _order_group(strokes: list[DrawingStroke], start: np.ndarray) -> tuple[list[DrawingStroke], np.ndarray]:
    ends = np.array([[s.xy_mm[0], s.xy_mm[-1]] for s in strokes], float)
    # Nearest neighbour, entering each stroke at its nearer end.
    left, pos, greedy = set(range(len(strokes))), start, []
    while left:
        cand = sorted(left)
        d = np.hypot(*(ends[cand] - pos).transpose(2, 0, 1))  # [k, 2]: to start, to end
        k, e = np.unravel_index(int(np.argmin(d)), d.shape)
        i = cand[k]
        greedy.append((i, bool(e == 1)))
        pos = ends[i, 0 if e == 1 else 1]
        left.remove(i)
    best = None
    for seed in (greedy, [(i, False) for i in range(len(strokes))]):
        order = _two_opt(seed, ends, start)
        oriented = [strokes[i].xy_mm[::-1] if rev else strokes[i].xy_mm for i, rev in order]
        cost = _travel_mm(oriented, start)
        if best is None or cost < best[0] - 1e-9:
            best = (cost, order, oriented)
    _, order, oriented = best
    out = [dataclasses.replace(strokes[i], xy_mm=np.ascontiguousarray(xy)) for (i, _), xy in zip(order, oriented)]
    return out, np.asarray(out[-1].xy_mm[-1], float)


def order_strokes(drawing: Drawing, start_xy_mm=(0.0, 0.0)) -> Drawing:
    """Order and orient strokes to shorten the pen-up travel from ``start_xy_mm``.

    Strokes of one sauce stay together (a bottle change costs far more than any travel),
    the sauces in the order they first appear. Within a sauce: nearest neighbour (entering
    each stroke at its nearer end), then 2-opt with stroke reversal from both that tour and
    the input order, keeping the shorter — so the travel is never longer than in the input
    order (for one sauce; with several, within each sauce's strokes).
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


def place_on_plate(
    drawing: Drawing, plate: Plate, *, scale: float | None = None, offset_mm: tuple[float, float] | None = None
) -> Drawing:
    """Scale and move a drawing into the plate frame, keeping its aspect ratio.

    The drawing's bounding-box centre goes to ``offset_mm`` (default: the plate centre).
    Without ``scale``, the largest scale at which every stroke, half its width included,
    lies inside the plate's drawable area (plate minus margin). Widths scale too.

    Raises:
      DrawingError: no strokes, a bad scale, or a drawing that leaves the drawable area.
    """
    if not drawing.strokes:
        raise DrawingError("the drawing has no strokes to place; give a drawing with at least one path")
    lo, hi = drawing.bounds_mm()
    centre = 0.5 * (lo + hi)
    offset = np.zeros(2) if offset_mm is None else np.asarray(offset_mm, float)
    if offset.shape != (2,) or not np.all(np.isfinite(offset)):
        raise DrawingError(f"offset must be two finite numbers (x, y in mm), got {offset_mm!r}")
    half_w = max((s.width_mm or 0.0) for s in drawing.strokes) / 2.0
    hx, hy = plate.drawable_half_extent_mm()
    if scale is None:
        pts = np.concatenate([s.xy_mm for s in drawing.strokes]) - centre
        if plate.shape == "circle":
            # |s·p + offset| + s·half_w is convex in s and below the radius at s = 0, so the
            # scales that fit form an interval [0, s_max]: bisection finds s_max.
            if float(np.hypot(*offset)) >= hx:
                scale = 0.0
            else:
                lo_s, hi_s = 0.0, 1.0
                while _fits_circle(pts, offset, half_w, hi_s, hx):
                    hi_s *= 2.0
                for _ in range(_FIT_BISECTION_STEPS):
                    mid = 0.5 * (lo_s + hi_s)
                    lo_s, hi_s = (mid, hi_s) if _fits_circle(pts, offset, half_w, mid, hx) else (lo_s, mid)
                scale = lo_s
        else:
            ext = np.max(np.abs(pts), axis=0)
            room = np.array([hx - abs(offset[0]), hy - abs(offset[1])])
            scale = float(np.min(room / (ext + half_w)))
        if not (math.isfinite(scale) and scale > 0):
            raise DrawingError(
                "the drawing cannot be fitted: its offset leaves no room on the plate; "
                "choose an offset nearer the plate centre"
            )
    elif not (math.isfinite(scale) and scale > 0):
        raise DrawingError(f"scale must be a positive number, got {scale}")
    placed = _scaled(drawing, scale, centre, offset)
    for i, s in enumerate(placed.strokes):
        inside = plate.contains(s.xy_mm[:, 0], s.xy_mm[:, 1])
        if not inside.all():
            p = s.xy_mm[int(np.argmin(inside))]
            what = (
                f"the drawable radius {hx:g} mm"
                if plate.shape == "circle"
                else f"the drawable {2 * hx:g} × {2 * hy:g} mm"
            )
            raise DrawingError(
                f"the drawing does not fit the plate at scale {scale:g}: stroke {i} reaches "
                f"({p[0]:.0f}, {p[1]:.0f}) mm, outside {what}; choose a smaller --scale, another "
                f"--offset, or leave --scale out to fit it automatically"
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


def _svg_strokes(path: Path, tol_mm: float) -> list[tuple[np.ndarray, str | None, float | None]]:
    """(polyline [P, 2] in mm with y up, colour '#rrggbb', explicit width mm or None) per subpath."""
    import svgelements as se

    try:
        doc = se.SVG.parse(str(path))
    except Exception as exc:  # svgelements raises ElementTree and its own errors alike
        raise DrawingError(f"{path}: not a readable SVG ({type(exc).__name__}: {exc}); check the file") from None
    out = []
    tol_px = tol_mm / MM_PER_PX
    for element in doc.elements():
        if not isinstance(element, se.Shape) or element.stroke is None or element.stroke.value is None:
            continue  # fill-only shapes and unstroked elements draw nothing
        if element.values.get("visibility") == "hidden" or element.values.get("display") == "none":
            continue
        colour = element.stroke.hex[:7].lower()
        width = float(element.stroke_width) * MM_PER_PX if element.values.get("stroke-width") is not None else None
        for sub in se.Path(element).as_subpaths():
            pts = [_flatten_segment(seg, tol_px) for seg in se.Path(sub) if not isinstance(seg, se.Move)]
            if not pts:
                continue
            xy = np.concatenate([pts[0]] + [p[1:] for p in pts[1:]]) * MM_PER_PX
            xy[:, 1] = -xy[:, 1]
            if xy.shape[0] >= 2 and np.sum(np.hypot(*np.diff(xy, axis=0).T)) > 0:
                out.append((xy, colour, width))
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


def _image_strokes(path: Path, tol_mm: float) -> list[tuple[np.ndarray, None, float]]:
    """(polyline [P, 2] in px with y up, None, line thickness px) per traced branch."""
    import imageio.v3 as iio  # scikit-image's own reader; Pillow decodes PNG and JPEG
    from scipy import ndimage
    from skimage import color, filters, measure, morphology

    try:
        img = np.asarray(iio.imread(str(path), plugin="pillow"), float)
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
    out = []
    tol = max(tol_mm, IMAGE_MIN_TOLERANCE_PX)
    thickness_px = 2.0 * depth - 1.0  # EDT at a centre pixel of a T-pixel line: (T + 1) / 2
    for rc in merge_branches(prune_spurs(trace_skeleton(skeleton), thickness_px)):
        thickness = float(np.median(thickness_px[rc[:, 0].astype(int), rc[:, 1].astype(int)]))
        if len(rc) < IMAGE_MIN_BRANCH_PX or np.sum(np.hypot(*np.diff(rc, axis=0).T)) <= thickness:
            continue  # a stub no longer than the line is thick: a crossing's core
        rc = measure.approximate_polygon(rc, tol)
        xy = np.stack([rc[:, 1], -rc[:, 0]], -1)
        out.append((xy, None, max(thickness, 1.0)))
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
      DrawingError: missing or unreadable file, unknown suffix, nothing drawable, a colour
        with no sauce.
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in SUFFIXES:
        raise DrawingError(f"{path}: unknown drawing type {path.suffix!r}; give one of {', '.join(SUFFIXES)}")
    if not path.is_file():
        raise DrawingError(f"{path}: no such drawing file; check the path")
    if not tolerance_mm > 0:
        raise DrawingError(f"tolerance must be positive, got {tolerance_mm} mm")
    if width_mm is not None and not (math.isfinite(width_mm) and width_mm > 0):
        raise DrawingError(f"width must be a positive number of mm, got {width_mm}")
    mapping = {_colour_key(k, "colour map"): v for k, v in (colour_to_sauce or {}).items()}
    raw = _svg_strokes(path, tolerance_mm) if suffix == ".svg" else _image_strokes(path, tolerance_mm)
    if not raw:
        what = "stroked paths (fill-only shapes are not drawn)" if suffix == ".svg" else "lines"
        raise DrawingError(f"{path}: no drawable {what}; give a drawing with at least one stroked line")
    strokes = []
    for i, (xy, colour, width) in enumerate(raw):
        sauce = default_sauce
        if mapping and colour is not None:
            if colour in mapping:
                sauce = mapping[colour]
            elif default_sauce is None:
                known = ", ".join(f"{k}={v}" for k, v in mapping.items())
                raise DrawingError(
                    f"{path}: stroke {i} has colour {colour}, which the colour map ({known}) does "
                    f"not name; add it (--colour '{colour}=SAUCE') or give a default sauce"
                )
        strokes.append(
            DrawingStroke(xy_mm=xy, sauce=sauce, width_mm=width_mm if width_mm is not None else width, colour=colour)
        )
    return Drawing(tuple(strokes))
