"""Drawings: SVG and line-art loading, placement, ordering, resampling."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from ka.cellconfig import Plate
from ka.drawing import (
    Drawing,
    DrawingError,
    DrawingStroke,
    load_drawing,
    order_strokes,
    place_on_plate,
    resample_polyline,
    travel_length_mm,
)

DRAWINGS = Path(__file__).resolve().parents[2] / "data" / "drawings"
PLATE = Plate()  # 270 mm circle, 15 mm margin: radius 120 mm drawable
RECT = Plate(shape="rectangle", width_mm=300.0, height_mm=200.0, margin_mm=10.0)


def svg(tmp_path, body: str, size: str = 'width="100mm" height="100mm" viewBox="0 0 100 100"') -> Path:
    path = tmp_path / "d.svg"
    path.write_text(f'<svg xmlns="http://www.w3.org/2000/svg" {size}>{body}</svg>')
    return path


def circle_points(xy: np.ndarray, centre, radius) -> np.ndarray:
    return np.abs(np.hypot(xy[:, 0] - centre[0], xy[:, 1] - centre[1]) - radius)


# -- resampling ---------------------------------------------------------------------------


def test_resampling_a_line_is_exact():
    xy = np.array([[0.0, 0.0], [30.0, 40.0]])  # 50 mm
    out = resample_polyline(xy, 2.0)
    assert out.shape == (26, 2)
    np.testing.assert_allclose(out, np.linspace(0, 1, 26)[:, None] * [30.0, 40.0], atol=1e-12)
    # A step that does not divide the length: 17 equal steps of 50/17 <= 3 mm.
    out = resample_polyline(xy, 3.0)
    np.testing.assert_allclose(np.hypot(*np.diff(out, axis=0).T), 50.0 / 17, rtol=1e-12)


def test_resampling_a_circle_keeps_arc_length_and_stays_on_it():
    theta = np.linspace(0, 2 * np.pi, 2001)
    xy = 40.0 * np.stack([np.cos(theta), np.sin(theta)], -1)
    poly_len = float(np.sum(np.hypot(*np.diff(xy, axis=0).T)))
    out = resample_polyline(xy, 1.0)
    # Equal arc-length spacing along the input polyline: consecutive chords of a fine
    # circle polygon differ from the arc step by the chord sag, O(step³/r²) ~ 1e-5 mm.
    steps = np.hypot(*np.diff(out, axis=0).T)
    n = math.ceil(poly_len / 1.0)
    assert out.shape[0] == n + 1
    np.testing.assert_allclose(steps, poly_len / n, atol=1e-4)
    # Every point lies on the polygon, within its sag 40·(1 − cos(π/2000)) ≈ 5e-5 mm of the circle.
    assert np.max(circle_points(out, (0, 0), 40.0)) < 5e-5
    np.testing.assert_allclose(out[0], out[-1], atol=1e-9)


# -- SVG ----------------------------------------------------------------------------------


def test_svg_circle_is_flattened_within_tolerance_in_mm(tmp_path):
    path = svg(tmp_path, '<circle cx="50" cy="50" r="30" fill="none" stroke="red" stroke-width="6"/>')
    for tol in (0.5, 0.05):
        d = load_drawing(path, tolerance_mm=tol)
        (s,) = d.strokes
        # Vertices on the circle (y flipped: centre (50, -50)), chord midpoints within tol.
        assert np.max(circle_points(s.xy_mm, (50, -50), 30.0)) < 1e-6
        mids = 0.5 * (s.xy_mm[1:] + s.xy_mm[:-1])
        assert np.max(circle_points(mids, (50, -50), 30.0)) <= tol + 1e-9
        assert s.length_mm == pytest.approx(2 * np.pi * 30.0, rel=2 * tol / 30.0)
        assert s.width_mm == pytest.approx(6.0) and s.colour == "#ff0000"


def test_svg_transforms_arcs_and_beziers(tmp_path):
    body = (
        '<g transform="translate(10 20) scale(2)">'
        '<path d="M 0 0 L 10 0 A 5 5 0 0 1 10 10 C 5 15, 0 15, 0 10" stroke="#00f" fill="none"/></g>'
    )
    (s,) = load_drawing(svg(tmp_path, body), tolerance_mm=0.01).strokes
    # Line: (10, -20) -> (30, -20); arc radius 10 mm (scaled) centred (30, -30); ends at (30, -40).
    np.testing.assert_allclose(s.xy_mm[0], [10.0, -20.0], atol=1e-6)
    arc = s.xy_mm[(s.xy_mm[:, 0] > 30.0 + 1e-6)]
    assert np.max(circle_points(arc, (30.0, -30.0), 10.0)) < 0.011
    np.testing.assert_allclose(s.xy_mm[-1], [10.0, -40.0], atol=1e-6)
    # The cubic's length: quadrature of its speed (x = 30 − 30t..., scaled by 2).
    t = np.linspace(0, 1, 20001)
    p = (
        np.stack(
            [
                (1 - t) ** 3 * 10 + 3 * (1 - t) ** 2 * t * 5,
                (1 - t) ** 3 * 10 + 3 * (1 - t) ** 2 * t * 15 + 3 * (1 - t) * t**2 * 15 + t**3 * 10,
            ],
            -1,
        )
        * 2
    )
    cubic = float(np.sum(np.hypot(*np.diff(p, axis=0).T)))
    assert s.length_mm == pytest.approx(20.0 + np.pi * 10.0 + cubic, abs=0.05)
    assert s.width_mm is None  # no explicit stroke-width


def test_colour_map_chooses_the_sauce_and_subpaths_split(tmp_path):
    body = (
        '<path d="M 0 0 L 10 0 M 20 0 L 30 0" stroke="red" fill="none"/>'
        '<line x1="0" y1="50" x2="50" y2="50" stroke="#5c3317"/>'
        '<rect x="0" y="0" width="10" height="10" fill="black"/>'
    )  # fill only: not drawn
    d = load_drawing(svg(tmp_path, body), colour_to_sauce={"red": "ketchup", "#5C3317": "chocolate"})
    assert [s.sauce for s in d.strokes] == ["ketchup", "ketchup", "chocolate"]


def test_example_drawings_load_and_fit():
    two = load_drawing(DRAWINGS / "two_sauce.svg", colour_to_sauce={"#d62828": "ketchup", "#5c3317": "chocolate_syrup"})
    assert {s.sauce for s in two.strokes} == {"ketchup", "chocolate_syrup"}
    for name in ("heart.svg", "spiral.svg", "wave_border.svg", "star.png"):
        d = load_drawing(DRAWINGS / name, default_sauce="ketchup")
        placed = place_on_plate(d, PLATE)
        assert all(np.all(PLATE.contains(*s.xy_mm.T)) for s in placed.strokes)
        assert all(5.0 <= s.width_mm <= 20.0 for s in placed.strokes), name
    assert (DRAWINGS / "star.png").stat().st_size < 50_000


def test_line_art_is_traced_with_its_thickness(tmp_path):
    from skimage import io

    img = np.full((120, 160), 255, np.uint8)
    rows, cols = np.mgrid[:120, :160]
    r = np.hypot(rows - 60, cols - 80)
    img[(r >= 42.5) & (r < 47.5)] = 0  # a ring of radius 45 px, 5 px thick
    img[40:49, 20:141] = 0  # a 9-px bar across it, 121 px long
    io.imsave(tmp_path / "art.png", img, check_contrast=False)
    d = load_drawing(tmp_path / "art.png", default_sauce="s")
    widths = sorted(s.width_mm for s in d.strokes)
    lengths = sorted(s.length_mm for s in d.strokes)
    # The bar crosses the ring: skeleton branches; every thickness is 5 or 9 px within 1.5 px.
    assert all(min(abs(w - 5.0), abs(w - 9.0)) <= 1.5 for w in widths)
    # Total skeleton length ≈ the ring's circumference + the bar (less its thinned ends).
    assert sum(lengths) == pytest.approx(2 * np.pi * 45 + 121, rel=0.08)


# -- bad input ----------------------------------------------------------------------------


def test_svg_without_drawable_paths(tmp_path):
    path = svg(tmp_path, '<rect x="0" y="0" width="10" height="10" fill="black"/>')
    with pytest.raises(DrawingError) as exc:
        load_drawing(path)
    assert str(exc.value) == (
        f"{path}: no drawable stroked paths (fill-only shapes are not drawn); "
        f"give a drawing with at least one stroked line"
    )


def test_unreadable_image(tmp_path):
    path = tmp_path / "broken.png"
    path.write_bytes(b"\x89PNG not really")
    with pytest.raises(DrawingError, match=r"broken.png: not a readable image \(.*\); give a PNG or JPEG"):
        load_drawing(path)


def test_unreadable_svg_and_missing_file(tmp_path):
    path = tmp_path / "bad.svg"
    path.write_text("<svg><path d='M 0 0 L")
    with pytest.raises(DrawingError, match="not a readable SVG"):
        load_drawing(path)
    with pytest.raises(DrawingError, match="no such drawing file"):
        load_drawing(tmp_path / "nothing.svg")
    with pytest.raises(DrawingError, match=r"unknown drawing type '.gif'"):
        load_drawing(tmp_path / "x.gif")


def test_unknown_colour(tmp_path):
    body = (
        '<line x1="0" y1="0" x2="50" y2="0" stroke="red"/><line id="g" x1="0" y1="9" x2="50" y2="9" stroke="#00ff00"/>'
    )
    path = svg(tmp_path, body)
    with pytest.raises(DrawingError) as exc:
        load_drawing(path, colour_to_sauce={"red": "ketchup"})
    assert str(exc.value) == (
        f'{path}: stroke 1 (<line id="g">) has colour #00ff00, which the colour map (#ff0000=ketchup) '
        f"does not name; add it (--sauces '...,#00ff00=SAUCE') or give a default sauce"
    )
    assert load_drawing(path, colour_to_sauce={"red": "ketchup"}, default_sauce="mayo").strokes[1].sauce == "mayo"
    with pytest.raises(DrawingError, match="'reddish' is not a colour"):
        load_drawing(path, colour_to_sauce={"reddish": "ketchup"})


def test_a_colour_map_that_names_no_stroke_colour_lists_the_drawings_colours(tmp_path):
    path = svg(tmp_path, '<line x1="0" y1="0" x2="50" y2="0" stroke="#00ff00"/>')
    with pytest.raises(DrawingError) as exc:
        load_drawing(path, colour_to_sauce={"red": "ketchup"})
    assert str(exc.value) == (
        f"{path}: the colour map (#ff0000=ketchup) names none of the drawing's stroke colours (#00ff00); "
        f"map those (--sauces '#00ff00=SAUCE,...')"
    )


def test_drawing_that_cannot_fit_the_plate():
    d = Drawing((DrawingStroke(np.array([[0.0, 0.0], [100.0, 0.0]]), width_mm=5.0),))
    with pytest.raises(DrawingError) as exc:
        place_on_plate(d, PLATE, scale=3.0)
    assert str(exc.value) == (
        "the drawing does not fit the plate at scale 3: stroke 0 reaches (-150, 0) mm, "
        "outside the drawable radius 120 mm; choose a smaller --scale, another --offset-mm, "
        "or leave --scale out to fit it automatically"
    )


@pytest.mark.parametrize(
    ("body", "message"),
    [
        # Case 17: the coordinates, not an offset nobody gave, are the problem.
        (
            '<path d="M 0 0 L 1e300 1e300" stroke="red" fill="none"/>',
            "the drawing's coordinates are out of range: <path> #1 reaches 1e+300 mm, beyond ±1e+06 mm; "
            "check its coordinates, units and viewBox",
        ),
        (
            '<path id="far" d="M 0 0 L 1e400 5" stroke="red" fill="none"/>',
            '<path id="far"> has a non-finite coordinate (a number too large, or a transform that is not '
            "finite); fix or remove the element",
        ),
        # Case 17 and 18: NaN in path data, even with drawable data before it, is refused
        # (svgelements would draw up to it and silently drop the rest).
        (
            '<path d="M 0 0 L NaN 5" stroke="red" fill="none"/>',
            "<path> #1 has a non-finite coordinate ('NaN') in its path data; fix or remove the element",
        ),
        (
            '<path d="M 9 9 L 20 20"/><path id="wave" d="M 0 0 L 10 10 L NaN 5 L 30 30" stroke="red" fill="none"/>',
            "<path id=\"wave\"> has a non-finite coordinate ('NaN') in its path data; fix or remove the element",
        ),
        (
            '<polyline points="0,0 10,10 inf,5 30,30" stroke="red" fill="none"/>',
            "<polyline> #1 has a non-finite coordinate ('inf') in its points; fix or remove the element",
        ),
        (
            '<path d="M 0 0 L 10 10 x 5 L 30 30" stroke="red" fill="none"/>',
            "<path> #1 has unreadable path data at 'x'; fix or remove the element",
        ),
        (
            '<polyline points="0,0 10,10 20" stroke="red" fill="none"/>',
            "<polyline> #1 has an odd number of coordinates (5) in its points; give x,y pairs",
        ),
        (
            '<path id="empty" stroke="red"/>',
            "<path id=\"empty\"> has no path data (no 'd'); give it one or remove the element",
        ),
        (
            '<circle cx="nan" cy="5" r="3" stroke="red" fill="none"/>',
            "<circle> #1 has cx='nan', which is not a number; fix or remove the element",
        ),
        (
            '<path d="M 0 0 L 5 5"/><path d="M 0 0 L 10 10 20" stroke="red" fill="none"/>',
            "<path> #2 has malformed path data (a command with a number missing); fix or remove the element",
        ),
        # Case 17 and 12: a width that is not > 0, at load (before any exploration).
        (
            '<path d="M 0 0 L 50 50" stroke="red" stroke-width="-5" fill="none"/>',
            "<path> #1 has stroke-width -5 mm, but a stroke width must be > 0; set a positive "
            "stroke-width or give one width for every stroke (--width-mm)",
        ),
        (
            '<line x1="0" y1="0" x2="50" y2="50" stroke="red" stroke-width="0"/>',
            "<line> #1 has stroke-width 0 mm, but a stroke width must be > 0; set a positive "
            "stroke-width or give one width for every stroke (--width-mm)",
        ),
    ],
)
def test_svg_with_bad_geometry_is_refused_naming_the_element(tmp_path, body, message):
    path = svg(tmp_path, body)
    with pytest.raises(DrawingError) as exc:
        load_drawing(path)
    assert str(exc.value) == f"{path}: {message}"
    assert "\n" not in str(exc.value)
    assert sorted(tmp_path.iterdir()) == [path]  # nothing written


def test_a_given_width_replaces_a_bad_stroke_width(tmp_path):
    path = svg(tmp_path, '<line x1="0" y1="0" x2="50" y2="0" stroke="red" stroke-width="0"/>')
    assert load_drawing(path, width_mm=8.0).strokes[0].width_mm == 8.0


def test_a_directory_is_not_a_drawing(tmp_path):
    for folder in (tmp_path / "art.svg", tmp_path / "art"):
        folder.mkdir()
        with pytest.raises(DrawingError) as exc:
            load_drawing(folder)
        assert (
            str(exc.value) == f"{folder}: is a directory, not a drawing file; give the path of an SVG, PNG or JPEG file"
        )


def test_placing_strokes_out_of_range_or_without_width():
    far = Drawing((DrawingStroke(np.array([[0.0, 0.0], [1e300, 1e300]])),))
    with pytest.raises(DrawingError) as exc:
        place_on_plate(far, PLATE)
    assert str(exc.value) == (
        "the drawing's coordinates are out of range: stroke 0 reaches 1e+300 mm, beyond ±1e+06 mm; "
        "check its coordinates and units"
    )
    thin = Drawing((DrawingStroke(np.array([[0.0, 0.0], [10.0, 0.0]]), width_mm=-5.0),))
    with pytest.raises(DrawingError, match=r"^stroke 0 has width -5 mm, but a stroke width must be > 0$"):
        place_on_plate(thin, PLATE)
    line = Drawing((DrawingStroke(np.array([[0.0, 0.0], [10.0, 0.0]])),))
    with pytest.raises(DrawingError) as exc:
        place_on_plate(line, PLATE, offset_mm=(130.0, 0.0))
    assert str(exc.value) == (
        "the offset (130, 0) mm leaves no room: it is outside the drawable radius 120 mm; "
        "choose an offset nearer the plate centre"
    )


def test_the_fit_is_exact_whatever_the_drawings_size():
    # The fit scale is bracketed by the drawing's own reach, so its precision is relative:
    # a drawing 2e6 mm across (at the coordinate limit) fits as exactly as one 10 mm across
    # (a bisection from scale 0 to 1 resolves only 2^-50 ≈ 9e-16 in scale: up to 7e-12 of
    # this one's 1.2e-4).
    for half_mm in (5.0, 1e6):
        d = Drawing((DrawingStroke(np.array([[-half_mm, 0.0], [half_mm, 0.0]])),))
        (s,) = place_on_plate(d, PLATE).strokes
        np.testing.assert_allclose(s.xy_mm, [[-120.0, 0.0], [120.0, 0.0]], rtol=1e-13)


# -- limits (case 6): refused before the file is parsed, one line naming the limit ---------


def _no_svg_parse(monkeypatch):
    """Make svgelements' parser fail the test if it is reached."""
    import svgelements

    def parse(*args, **kwargs):
        raise AssertionError("the SVG was parsed although a limit refuses it")

    monkeypatch.setattr(svgelements.SVG, "parse", parse)


def test_too_large_a_file_is_refused_before_it_is_read(tmp_path, monkeypatch):
    from ka import drawing

    monkeypatch.setattr(drawing, "MAX_DRAWING_BYTES", 2**20)
    _no_svg_parse(monkeypatch)
    path = svg(tmp_path, '<line x1="0" y1="0" x2="5" y2="0" stroke="red"/>' + " " * 2**20)
    with pytest.raises(DrawingError) as exc:
        load_drawing(path)
    assert str(exc.value) == (
        f"{path}: 1.0 MiB, above the limit of 1 MiB for a drawing; simplify the drawing (fewer or simpler "
        f"paths) or split it into several drawings"
    )


def test_too_many_shapes_or_numbers_are_refused_before_parsing(tmp_path, monkeypatch):
    from ka import drawing

    monkeypatch.setattr(drawing, "MAX_STROKES", 5)
    monkeypatch.setattr(drawing, "MAX_SVG_NUMBERS", 40)
    _no_svg_parse(monkeypatch)
    six = svg(tmp_path, '<path d="M 0 0 l 1 1" stroke="red"/>' * 6)
    with pytest.raises(DrawingError, match=r"d.svg: more than 5 shapes, the limit for a drawing; simplify the drawing"):
        load_drawing(six)
    long = svg(tmp_path, '<path d="M 0 0' + " l 1 1" * 20 + '" stroke="red"/>')
    with pytest.raises(DrawingError, match=r"d.svg: more than 40 numbers in its path data and point lists, the limit"):
        load_drawing(long)


def test_too_many_strokes_or_vertices_after_parsing(tmp_path, monkeypatch):
    from ka import drawing

    monkeypatch.setattr(drawing, "MAX_STROKES", 5)
    subpaths = svg(tmp_path, '<path d="' + " ".join(f"M {i} 0 l 1 1" for i in range(6)) + '" stroke="red"/>')
    with pytest.raises(DrawingError, match=r"d.svg: more than 5 strokes, the limit for a drawing"):
        load_drawing(subpaths)
    monkeypatch.setattr(drawing, "MAX_VERTICES", 100)
    circle = svg(tmp_path, '<circle cx="50" cy="50" r="40" stroke="red" fill="none"/>')
    with pytest.raises(DrawingError) as exc:
        load_drawing(circle, tolerance_mm=0.001)
    assert "more than 100 vertices once its curves are flattened at 0.001 mm" in str(exc.value)
    assert str(exc.value).endswith("or flatten with a larger tolerance")


def test_too_large_an_image_is_refused_from_its_header(tmp_path, monkeypatch):
    import imageio.v3 as iio
    from skimage import io

    from ka import drawing

    io.imsave(tmp_path / "big.png", np.full((30, 40), 255, np.uint8), check_contrast=False)
    monkeypatch.setattr(drawing, "MAX_IMAGE_PIXELS", 1000)
    monkeypatch.setattr(iio, "imread", lambda *a, **k: pytest.fail("decoded although the limit refuses it"))
    with pytest.raises(DrawingError) as exc:
        load_drawing(tmp_path / "big.png")
    assert str(exc.value) == (
        f"{tmp_path / 'big.png'}: the image is 40 × 30 pixels, above the limit of 1000 pixels for a drawing; "
        f"scale it down"
    )


def test_path_data_numbers_are_read_as_svgelements_reads_them():
    import svgelements

    from ka import drawing

    assert drawing._SVG_NUMBER.pattern == svgelements.PATTERN_FLOAT


# -- placement ----------------------------------------------------------------------------


def test_fit_keeps_aspect_ratio_and_touches_the_drawable_edge():
    d = Drawing((DrawingStroke(np.array([[0.0, 0.0], [40.0, 0.0], [40.0, 20.0]]), width_mm=2.0),))
    placed = place_on_plate(d, PLATE)
    s = placed.strokes[0]
    # The bounding-box centre (20, 10) goes to the plate centre; corners at radius √(20²+10²)·k.
    k = 120.0 / (math.hypot(20.0, 10.0) + 1.0)  # + half the width
    np.testing.assert_allclose(s.xy_mm, (np.array([[0, 0], [40, 0], [40, 20]]) - [20, 10]) * k, rtol=1e-9)
    assert s.width_mm == pytest.approx(2.0 * k)
    rect = place_on_plate(d, RECT, offset_mm=(20.0, 0.0)).strokes[0]
    # Rectangle 280 × 180 drawable; offset 20 mm: x room 120, y room 90 -> k = min(120/21, 90/11).
    k = min(120.0 / 21.0, 90.0 / 11.0)
    np.testing.assert_allclose(rect.xy_mm[0], [20.0 - 20.0 * k, -10.0 * k])


# -- ordering -----------------------------------------------------------------------------


def _random_drawing(rng, n: int) -> Drawing:
    strokes = []
    for _ in range(n):
        a = rng.uniform(-100, 100, 2)
        b = a + rng.uniform(-30, 30, 2)
        strokes.append(DrawingStroke(np.stack([a, (a + b) / 2, b])))
    return Drawing(tuple(strokes))


def test_ordering_shortens_travel_and_reverses_strokes():
    # Three parallel lines drawn left to right: best is a zigzag (reverse the middle one).
    lines = [np.array([[0.0, y], [100.0, y]]) for y in (0.0, 10.0, 20.0)]
    d = order_strokes(Drawing(tuple(DrawingStroke(xy) for xy in lines)), start_xy_mm=(0.0, 0.0))
    assert travel_length_mm(d) == pytest.approx(20.0)
    np.testing.assert_allclose(d.strokes[1].xy_mm[0], [100.0, 10.0])


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 10_000), n=st.integers(1, 25))
def test_ordering_never_lengthens_travel(seed, n):
    d = _random_drawing(np.random.default_rng(seed), n)
    ordered = order_strokes(d)
    assert travel_length_mm(ordered) <= travel_length_mm(d) + 1e-9
    # The same strokes, each possibly reversed.
    before = sorted(tuple(np.round(np.sort(s.xy_mm, axis=0).ravel(), 9)) for s in d.strokes)
    after = sorted(tuple(np.round(np.sort(s.xy_mm, axis=0).ravel(), 9)) for s in ordered.strokes)
    assert before == after


def test_ordering_keeps_sauces_together():
    rng = np.random.default_rng(3)
    d = _random_drawing(rng, 8)
    d = Drawing(tuple(DrawingStroke(s.xy_mm, sauce="a" if i % 2 else "b") for i, s in enumerate(d.strokes)))
    sauces = [s.sauce for s in order_strokes(d).strokes]
    assert sauces == ["b"] * 4 + ["a"] * 4


def _ends(d: Drawing) -> np.ndarray:
    return np.array([[s.xy_mm[0], s.xy_mm[-1]] for s in d.strokes])


def _reference_nearest_neighbour(ends: np.ndarray, start) -> list[tuple[int, bool]]:
    """Nearest neighbour by brute force over every end left: ties to the lower stroke
    index, then to its start (the order of a row-major argmin)."""
    left, pos, tour = list(range(len(ends))), np.asarray(start, float), []
    while left:
        d = np.hypot(*(ends[left] - pos).transpose(2, 0, 1))  # [k, 2]
        k, e = np.unravel_index(int(np.argmin(d)), d.shape)
        i = left.pop(int(k))
        tour.append((i, bool(e)))
        pos = ends[i, 1 - e]
    return tour


@pytest.mark.parametrize("n", [1, 7, 300])
def test_nearest_neighbour_tour_matches_brute_force(n):
    # 300 strokes: late in the tour every end in a neighbour list is used, and the
    # KD-tree fallback (rebuilt as ends are used) must still find the nearest one left.
    from ka.drawing import _nearest_neighbour_tour, _stroke_ends

    ends = _ends(_random_drawing(np.random.default_rng(n), n))
    start = np.array([5.0, -3.0])
    assert _nearest_neighbour_tour(_stroke_ends(ends, start)) == _reference_nearest_neighbour(ends, start)


def test_nearest_neighbour_ties_go_to_the_lower_stroke_then_its_start():
    from ka.drawing import _nearest_neighbour_tour, _stroke_ends

    # Two closed loops (start == end) at the same distance from the start, and a third
    # stroke whose two ends are equally far from the second loop's end.
    ends = np.array([[[10.0, 0.0], [10.0, 0.0]], [[-10.0, 0.0], [-10.0, 0.0]], [[-10.0, 5.0], [-10.0, -5.0]]])
    assert _nearest_neighbour_tour(_stroke_ends(ends, np.zeros(2))) == [(0, False), (1, False), (2, False)]


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 10_000), n=st.integers(2, 6))
def test_small_drawings_reach_a_full_two_opt_optimum(seed, n):
    # Up to 6 strokes (12 ends, ka.drawing._NEAREST_ENDS) the neighbour lists hold every
    # end, so no reversal of any run (each stroke in it reversed too) may shorten the
    # result: the former full 2-opt's guarantee.
    d = order_strokes(_random_drawing(np.random.default_rng(seed), n))
    xy = [s.xy_mm for s in d.strokes]
    best = travel_length_mm(d)
    for a in range(n):
        for b in range(a, n):
            moved = xy[:a] + [p[::-1] for p in reversed(xy[a : b + 1])] + xy[b + 1 :]
            assert travel_length_mm(Drawing(tuple(DrawingStroke(p) for p in moved))) >= best - 1e-9


def test_ordering_many_strokes_keeps_every_stroke_and_improves_on_nearest_neighbour():
    # Case 6: 2,000 short strokes (M x y l 1 1 each), which the former O(N²)-per-pass
    # 2-opt could not order in minutes. Every stroke is kept, and the 2-opt with neighbour
    # lists still shortens the nearest-neighbour tour (by 15 % on this drawing; 2-opt
    # typically gains 10-20 % on uniform points).
    rng = np.random.default_rng(6)
    corners = rng.uniform(-100, 100, (2000, 2))
    d = Drawing(tuple(DrawingStroke(np.stack([c, c + 1.0])) for c in corners))
    ordered = order_strokes(d)
    key = sorted(tuple(np.sort(s.xy_mm, axis=0).ravel().round(9)) for s in ordered.strokes)
    assert key == sorted(tuple(np.sort(s.xy_mm, axis=0).ravel().round(9)) for s in d.strokes)
    greedy = _reference_nearest_neighbour(_ends(d), (0.0, 0.0))
    nn = Drawing(tuple(DrawingStroke(d.strokes[i].xy_mm[::-1] if rev else d.strokes[i].xy_mm) for i, rev in greedy))
    assert travel_length_mm(ordered) < 0.9 * travel_length_mm(nn)
