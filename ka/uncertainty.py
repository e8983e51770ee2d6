"""What a prediction's uncertainty band means for the width a stroke will have (issue 13).

A model with calibrated uncertainty gives, besides its curves, the central
:data:`BAND_LEVEL` band of each: the flow q(t) between a low and a high curve (ml/s) and the
stacking curve λ(w) between two (ml/cm). The planner moves at v = 10·q(t)/λ(w), so a sauce
whose true flow is q'(t) lays λ(w)·q'/q per length, and the width drawn is the w' where the
true stacking curve λ' reaches it:

    λ'(w') = λ(w) · q'/q

:func:`width_band_mm` takes the extreme combinations inside the bands — most flow on the
lowest stacking curve (widest), least flow on the highest (narrowest) — and inverts them
with :func:`ka.curves.width_at`. :func:`width_band_warning` is the planner's note when that
band is wider than ±:data:`WIDTH_BAND_WARN_FRACTION` of the target. Pure functions of the
curves: no model, no cell.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from ka.curves import flow_at, width_at

if TYPE_CHECKING:  # ka.planner imports this module
    from ka.plan import Plan
    from ka.planner import SauceCurves

# The level of a prediction's band: the share of held-out curve points it is calibrated to
# hold (fit.bands.BAND_LEVEL; tests/ka/test_uncertainty.py keeps the two equal).
BAND_LEVEL = 0.8
# A stroke whose width band's half-width exceeds this fraction of the target is warned
# about: ±15 % is about what a person sees as "not the width I asked for" on a 10 mm line.
WIDTH_BAND_WARN_FRACTION = 0.15
# Samples of the flow over a stroke's time window when weighting the flow band (PCHIP
# between the curve's knots): 0.03 s apart over the 17 s squeeze, finer than the 0.05 s
# plan grid, so the weighting follows the flow's onset.
_WEIGHT_SAMPLES = 513
# How much of the curve itself a non-increasing band edge is blended with, so that it
# increases strictly and can be inverted (far below any width that matters).
_INCREASING_BLEND = 1e-6


def band_problem(
    band: np.ndarray, curve: np.ndarray, *, positive: bool = False, contains_tol: float | None = None
) -> str | None:
    """What is wrong with a band of ``curve`` [n], as a phrase, or None when it is sound.

    A band is [2, n] (rows low, high), finite, with low ≤ high; ``positive``: low > 0 (a
    stacking band); ``contains_tol``: the curve lies within [low − tol, high + tol] where it
    is finite (a curve with unknown, NaN, points is not checked there).
    """
    b = np.asarray(band, dtype=float)
    c = np.asarray(curve, dtype=float)
    if b.shape != (2,) + c.shape:
        return f"has shape {b.shape}, not {(2,) + c.shape} (rows low, high)"
    if not np.all(np.isfinite(b)):
        return "contains NaN or infinite values"
    bad = np.flatnonzero(b[0] > b[1])
    if bad.size:
        return f"has low above high at index {int(bad[0])} ({b[0, bad[0]]:.6g} > {b[1, bad[0]]:.6g})"
    if positive and np.any(b[0] <= 0):
        return f"must be positive, but its low row reaches {float(np.min(b[0])):.6g}"
    if contains_tol is not None:
        outside = np.isfinite(c) & ((c < b[0] - contains_tol) | (c > b[1] + contains_tol))
        if outside.any():
            i = int(np.flatnonzero(outside)[0])
            return f"does not hold the prediction at index {i} ({c[i]:.6g} outside {b[0, i]:.6g}–{b[1, i]:.6g})"
    return None


def flow_ratio_band(curves: SauceCurves, during_s: tuple[float, float] | None = None) -> tuple[float, float]:
    """The extreme ratios q'/q of the true to the predicted flow inside the flow band,
    weighted by the predicted flow over ``during_s`` (s, the stroke's time with the nozzle
    moving; None: the whole curve): (∫ low⁺ dt / ∫ q⁺ dt, ∫ high⁺ dt / ∫ q⁺ dt), ⁺ = max(·, 0).

    Why flow-weighted rather than the pointwise min/max of low/q and high/q: the nozzle
    covers path in proportion to q (v = 10 q/λ), so the flow-weighted ratio is the ratio of
    the volume laid to the volume planned over the stroke's whole length — the width the
    line has on average. Pointwise extremes would come from the flow's onset, where q is
    near 0 and the ratio unbounded, and would describe a few mm of the line, not the line.
    For a model whose error is a level error (the whole curve too high or too low, the
    common case of an unseen sauce) the weighted ratio is exact; for an error that changes
    sign along the squeeze it overstates the band, never understates it.

    Returns (1, 1) without a flow band. Raises ValueError when nothing flows in the window.
    """
    if curves.flow_band_ml_s is None:
        return 1.0, 1.0
    t_knots = curves.flow_t_s
    t0, t1 = (float(t_knots[0]), float(t_knots[-1])) if during_s is None else during_s
    if not t1 > t0:  # a stroke of one sample: the whole curve
        t0, t1 = float(t_knots[0]), float(t_knots[-1])
    t = np.linspace(t0, t1, _WEIGHT_SAMPLES)
    rows = np.vstack([curves.flow_ml_s[None], curves.flow_band_ml_s])
    q, low, high = np.maximum(flow_at(t, t_knots, rows, extrapolate=True), 0.0)
    planned = np.trapezoid(q, t)
    if not planned > 0:
        raise ValueError(f"no flow predicted over {t0:g}–{t1:g} s; a width band needs a flowing squeeze")
    return float(np.trapezoid(low, t) / planned), float(np.trapezoid(high, t) / planned)


def _increasing_edge(edge: np.ndarray, curve: np.ndarray, *, low: bool) -> np.ndarray:
    """A stacking band edge [W] as a strictly increasing curve that stays inside the band
    (true stacking curves increase with width, so only such a curve can be the truth): the
    low edge's running maximum, the high edge's running minimum from the wide end, each
    blended with :data:`_INCREASING_BLEND` of the (strictly increasing) curve. [W]"""
    monotone = np.maximum.accumulate(edge) if low else np.minimum.accumulate(edge[::-1])[::-1]
    return (1.0 - _INCREASING_BLEND) * monotone + _INCREASING_BLEND * curve


# The width band's ceiling, in units of the stacking curve's widest width.
WIDTH_BAND_CEILING = 2.0


# How the flow's and the stacking curve's bands combine into the width's (width_band_mm).
# On held-out train liquids of the three worlds the extremes' band held 0.77 / 1.00 / 0.86 of
# the drawn lines' mean widths, quadrature's 0.67 / 0.94 / 0.83 (bench/worlds.py --validate;
# worlds_selection.json): neither nearer 80 % on every world, so the planner keeps extremes.
WIDTH_BAND_RULES = ("extremes", "quadrature")
WIDTH_BAND_RULE = "extremes"
# Widths below this are read as this in the quadrature rule's logarithms, mm (a linear
# reading far below the curve can reach 0).
_WIDTH_FLOOR_MM = 0.1


def width_band_mm(
    curves: SauceCurves,
    target_width_mm: float,
    *,
    during_s: tuple[float, float] | None = None,
    rule: str = WIDTH_BAND_RULE,
) -> tuple[float, float] | None:
    """The :data:`BAND_LEVEL` band of the width drawn at ``target_width_mm``, mm, as (low,
    high) mm; None when the curves have no band.

    The stroke is planned with the predicted curves, laying λ(w) per length. The true flow
    is taken anywhere in the flow band (its ratio to the prediction from
    :func:`flow_ratio_band` over ``during_s``) and the true stacking curve anywhere in the
    stacking band; the drawn width solves λ'(w') = λ(w)·q'/q at the extremes:

      high = width_at(λ(w) · ratio_high, stacking band low)    most sauce, spreads widest
      low  = width_at(λ(w) · ratio_low,  stacking band high)   least sauce, stacks narrowest

    (read linearly outside the 5–20 mm curve, as the planner does; low clipped at 0 mm, high
    at :data:`WIDTH_BAND_CEILING` times the curve's widest width: a nearly flat band edge read
    linearly gives widths no bead reaches). A curve without one of the two bands takes that
    one as exact.

    ``rule`` "extremes" is the above: both curves at their band's edge at once, a band that
    holds more than :data:`BAND_LEVEL` when the two errors are independent. "quadrature"
    takes each band alone (the flow's on the predicted stacking curve, the stacking curve's
    at the predicted flow) and adds their log-width deviations in quadrature, the band of a
    sum of two independent errors: w·exp(±√(d_q² + d_λ²)).
    """
    if rule not in WIDTH_BAND_RULES:
        raise ValueError(f"width band rule {rule!r}: choose one of {', '.join(WIDTH_BAND_RULES)}")
    if curves.flow_band_ml_s is None and curves.stacking_band_ml_cm is None:
        return None
    ratio_low, ratio_high = flow_ratio_band(curves, during_s)
    lam = curves.stacking_ml_cm
    if curves.stacking_band_ml_cm is None:
        lam_low = lam_high = lam
    else:
        lam_low = _increasing_edge(curves.stacking_band_ml_cm[0], lam, low=True)
        lam_high = _increasing_edge(curves.stacking_band_ml_cm[1], lam, low=False)
    laid_ml_cm = curves.vpl_for_width(target_width_mm)
    if rule == "extremes":
        widest = float(width_at(laid_ml_cm * ratio_high, curves.widths_mm, lam_low, extrapolate=True))
        narrowest = float(width_at(laid_ml_cm * ratio_low, curves.widths_mm, lam_high, extrapolate=True))
    else:

        def log_width(vpl_ml_cm: float, curve: np.ndarray) -> float:
            w = float(width_at(vpl_ml_cm, curves.widths_mm, curve, extrapolate=True))
            return float(np.log(max(w, _WIDTH_FLOOR_MM)))

        nominal = log_width(laid_ml_cm, lam)
        flow_up = log_width(laid_ml_cm * ratio_high, lam) - nominal
        flow_down = nominal - log_width(laid_ml_cm * ratio_low, lam)
        stacking_up = log_width(laid_ml_cm, lam_low) - nominal
        stacking_down = nominal - log_width(laid_ml_cm, lam_high)
        widest = float(np.exp(nominal + np.hypot(flow_up, stacking_up)))
        narrowest = float(np.exp(nominal - np.hypot(flow_down, stacking_down)))
    ceiling_mm = WIDTH_BAND_CEILING * float(curves.widths_mm[-1])
    return min(max(narrowest, 0.0), ceiling_mm), min(max(widest, 0.0), ceiling_mm)


def band_is_wide(target_width_mm: float, band_mm: tuple[float, float]) -> bool:
    """Whether a width band (low, high), mm, is wider than ±:data:`WIDTH_BAND_WARN_FRACTION`
    of the target, mm."""
    low, high = band_mm
    return (high - low) / 2.0 > WIDTH_BAND_WARN_FRACTION * target_width_mm


def width_band_text(target_width_mm: float, band_mm: tuple[float, float], level: float = BAND_LEVEL) -> str:
    """The run summary's words for a width band (low, high), mm, at a target, mm: e.g.
    "width 10 mm target: 80 % band 8.9-11.4 mm"."""
    return f"width {target_width_mm:.3g} mm target: {100 * level:.0f} % band {band_mm[0]:.1f}-{band_mm[1]:.1f} mm"


def plan_width_bands(plan: Plan) -> dict[str, dict[float, tuple[float, float]]]:
    """Per sauce and target width, mm, the band of the widths its cycles lay: the lowest
    low and highest high of their ``predicted_width_band_mm`` (mm), targets in increasing
    order; a sauce whose cycles have no band is left out (what the run summary shows)."""
    out: dict[str, dict[float, tuple[float, float]]] = {}
    for stroke in plan.strokes:
        band = stroke.predicted_width_band_mm
        if band is None:
            continue
        per_target = out.setdefault(stroke.sauce, {})
        low, high = per_target.get(stroke.target_width_mm, band)
        per_target[stroke.target_width_mm] = (min(low, band[0]), max(high, band[1]))
    return {sauce: dict(sorted(bands.items())) for sauce, bands in out.items()}


def width_band_warning(
    sauce: str, target_width_mm: float, band_mm: tuple[float, float] | None, level: float = BAND_LEVEL
) -> str | None:
    """The planner's warning for a stroke of ``sauce`` whose width band (low, high), mm, at
    ``target_width_mm``, mm, is wider than ±:data:`WIDTH_BAND_WARN_FRACTION` of it; None
    when it is not, or when there is no band."""
    if band_mm is None or not band_is_wide(target_width_mm, band_mm):
        return None
    return (
        f"sauce {sauce}: predicted width {band_mm[0]:.1f}-{band_mm[1]:.1f} mm at a {target_width_mm:.3g} mm target "
        f"({100 * level:.0f} % band wider than ±{100 * WIDTH_BAND_WARN_FRACTION:.0f} %): the model is unsure of "
        f"this sauce; draw with --calibrate --test-line (one squeeze over the scale and one line on the plate "
        f"calibrate it)"
    )
