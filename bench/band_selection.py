"""The grey-box bands' widening factors, chosen on held-out *train* liquids of every world
(issue 13's rule: never on the test sauces).

    python bench/band_selection.py VALIDATION.json [VALIDATION.json ...] [--out PATH]

Each input is a ``python bench/worlds.py --validate [--fold K] --out FILE`` result of one
setting (one file per fold; the folds' held-out liquids are disjoint). A band's half-width is
the fit's own held-out quantile times ``FitConfig.band_widen_flow`` (``band_widen_stacking``
for the stacking band, in log units): scaling the factor by c scales every half-width by c,
so a point whose |truth − prediction| is r half-widths lies inside the scaled band exactly
when r ≤ c. Pooling each world's folds, this finds the factor whose band holds
:data:`fit.bands.BAND_LEVEL` of that world's points, and chooses the largest of the worlds'
(the issue asks for bands calibrated on every world, and one factor serves them all: the
smallest with which no world's band holds less than the level), with what share each world's
points the band would hold with it (exact: the curves do not change with the factor, only
their bands). Writes
``bench/results/band_selection.json`` (rendered by ``python bench/make_docs.py``).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import benchmeta
import numpy as np
from worlds import scale_for_level  # the factor whose band holds BAND_LEVEL of unit ratios

from fit.bands import BAND_LEVEL

CURVES = ("flow", "stacking")


class SelectionError(ValueError):
    """Inputs that cannot be pooled; the message names the file and the fix."""


def unit_ratios(doc: dict, where: str) -> dict[str, dict[str, np.ndarray]]:
    """Per world and curve, the held-out points' |truth − prediction| over their band's
    half-width *before* widening (the ratios a run stored, times the factor it ran with)."""
    config = doc.get("details", {}).get("config", {})
    widen = config.get("band_widen")
    if not isinstance(widen, dict) or any(c not in widen for c in CURVES):
        raise SelectionError(f"{where}: no band_widen in its config; rerun it with this commit's bench/worlds.py")
    out: dict[str, dict[str, np.ndarray]] = {}
    for world, w in doc["details"]["worlds"].items():
        scores = w["scores"].get("greybox", {})
        if any(f"band_ratios_{c}" not in scores for c in CURVES):
            raise SelectionError(f"{where}: [{world}] no band ratios; rerun it with this commit's bench/worlds.py")
        out[world] = {c: np.asarray(scores[f"band_ratios_{c}"], float) * float(widen[c]) for c in CURVES}
    return out


def setting_of(doc: dict) -> dict:
    """What must agree between the pooled runs: the fit's overrides other than the factors."""
    config = doc.get("details", {}).get("config", {})
    overrides = {k: v for k, v in (config.get("greybox") or {}).items() if not k.startswith("band_widen_")}
    return {"overrides": overrides, "label": config.get("label"), "quick": config.get("quick")}


def pool(runs: list[dict[str, dict[str, np.ndarray]]]) -> dict[str, dict[str, np.ndarray]]:
    """Every run's points per world and curve, concatenated."""
    worlds = list(dict.fromkeys(w for run in runs for w in run))
    return {w: {c: np.concatenate([run[w][c] for run in runs if w in run]) for c in CURVES} for w in worlds}


def held(ratios: np.ndarray, factor: float) -> float:
    """The share of the points a band widened by ``factor`` holds."""
    return float(np.mean(ratios <= factor))


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("runs", type=Path, nargs="+", help="bench/worlds.py --validate result files, one per fold")
    p.add_argument("--out", type=Path, default=None, help="default bench/results/band_selection.json")
    args = p.parse_args(argv)
    try:
        docs = [json.loads(path.read_text()) for path in args.runs]
        bad = [str(path) for path, d in zip(args.runs, docs) if "--validate" not in d.get("command", "")]
        if bad:
            raise SelectionError(f"not bench/worlds.py --validate results: {', '.join(bad)}")
        settings = [setting_of(d) for d in docs]
        if any(s != settings[0] for s in settings):
            raise SelectionError("the runs are of different settings; pool the folds of one setting")
        if any(
            d["details"]["config"].get("band_widen") != docs[0]["details"]["config"].get("band_widen") for d in docs
        ):
            raise SelectionError("the runs used different band_widen factors; pool runs made with the same ones")
        per_run = [unit_ratios(d, str(path)) for path, d in zip(args.runs, docs)]
    except (OSError, json.JSONDecodeError, KeyError, SelectionError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    used = [d["details"]["config"]["band_widen"] for d in docs]
    pooled = pool(per_run)
    everything = {c: np.concatenate([pooled[w][c] for w in pooled]) for c in CURVES}
    # Rounded up, so that no world's band holds less than the level with the rounded factor.
    chosen = {c: float(np.ceil(100.0 * max(scale_for_level(pooled[w][c]) for w in pooled)) / 100.0) for c in CURVES}
    header = benchmeta.start(
        "band_selection",
        "The bands' widening factors, chosen on held-out train liquids of every world",
        f"Held-out train liquids of {len(docs)} validation run(s) (bench/worlds.py --validate, one per fold), "
        "each world's folds pooled: the factor whose band holds "
        f"{BAND_LEVEL:.0%} of its curve points (FitConfig.band_widen_flow / band_widen_stacking); the chosen "
        "factor is the largest of the worlds', so that no world's band holds less. The share of each world's "
        "points the bands held with the factors the runs used and would hold with the chosen ones. "
        "The test sauces were not used.",
        argv=None if argv is None else ["bench/band_selection.py", *argv],
    )
    rows = []
    for world, curves in [*pooled.items(), ("all worlds", everything)]:
        for c in CURVES:
            r = curves[c]
            factor_used = float(used[0][c])
            rows.append(
                [
                    world,
                    c,
                    int(r.size),
                    # Three digits: the chosen factor's share is at the level, and two would
                    # not show on which side of it the runs' share fell.
                    round(held(r, factor_used), 3),
                    round(scale_for_level(r), 2),
                    round(held(r, chosen[c]), 3),
                ]
            )
    table = benchmeta.table(
        f"Band coverage of the held-out points: with the runs' factors ({', '.join(f'{c} {used[0][c]:g}' for c in CURVES)})"
        f" and the chosen ones ({', '.join(f'{c} {chosen[c]:g}' for c in CURVES)})",
        [
            "world",
            "curve",
            "points",
            "held with the runs' factor",
            f"factor for {BAND_LEVEL:.0%}",
            "held with the chosen factor",
        ],
        rows,
    )
    details = {
        "chosen": chosen,
        "runs_band_widen": used,
        "runs": [{k: d[k] for k in ("command", "machine", "run") if k in d} for d in docs],
    }
    benchmeta.write(header, [table], details, out=args.out or benchmeta.RESULTS_DIR / "band_selection.json")
    print(f"chosen: band_widen_flow={chosen['flow']:g} band_widen_stacking={chosen['stacking']:g}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
