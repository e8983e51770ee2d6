"""``python -m fit.predict --model MODEL_DIR --data DATA.h5 --out PRED.json``: predictions
(``ka.predictions/1``, DATA_FORMAT.md §2) for every trial of a dataset.

``--calibrate`` calibrates each trial's sauce on a squeeze over the scale before predicting
(issue 15 §1; a grey-box model): on the trial's own squeeze (``--calibrate-with own``), or
— the honest test of what a calibration carries — on another trial of the same liquid at
another fill (``--calibrate-with other-fill``, :func:`calibration_partners`). Each trial's
entry then says ``"calibrated": true`` and holds a ``calibration`` object (the trial it was
calibrated on and the sauce's properties before and after; readers ignore keys they do not
know, DATA_FORMAT.md §3)."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from fit.model import BAND_LEVEL, PROPERTY_KEYS, ModelError, Prediction, load_model
from ka.curves import FLOW_T_S, STACKING_WIDTHS_MM
from ka.dataset import load_dataset
from ka.dataset_records import DatasetError, Trial
from ka.features import features_of
from ka.files import atomic_write_json
from ka.predictions import FLOW_BAND_KEY, PREDICTIONS_FORMAT, STACKING_BAND_KEY


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="python -m fit.predict", description=__doc__.splitlines()[0])
    p.add_argument("--model", type=Path, required=True, help="MODEL_DIR written by fit.train")
    p.add_argument("--data", type=Path, required=True, help="dataset (ka.dataset/1)")
    p.add_argument("--out", type=Path, required=True, help="predictions JSON to write")
    p.add_argument(
        "--allow-mismatch",
        action="store_true",
        help="predict although the dataset's bottle or squeeze profile differs from the model's",
    )
    p.add_argument(
        "--refine",
        action="store_true",
        help="refine each sauce's parameters by fitting the torque model to its exploration "
        "(slower than the encoder alone; its cost and effect are in docs/benchmarks.md)",
    )
    p.add_argument(
        "--calibrate",
        action="store_true",
        help="calibrate each sauce on a squeeze over the scale (its exploration and measured flow) "
        "before predicting; greybox models",
    )
    p.add_argument(
        "--calibrate-with",
        choices=CALIBRATE_WITH,
        default=None,
        help="with --calibrate: each trial's own squeeze (own, the default) or another trial of the "
        "same liquid at another fill (other-fill: the nearest larger fill, else the nearest smaller)",
    )
    p.add_argument("--overwrite", action="store_true", help="replace an existing --out")
    args = p.parse_args(argv)
    if args.calibrate_with is not None and not args.calibrate:
        p.error("--calibrate-with needs --calibrate; add --calibrate or drop --calibrate-with")
    if args.calibrate and args.refine:
        p.error("--calibrate and --refine are two ways to fit the sauce; choose one")
    args.calibrate_with = args.calibrate_with or "own"
    return args


CALIBRATE_WITH = ("own", "other-fill")


def calibration_partners(trials: Sequence[Trial]) -> list[int | None]:
    """For each trial, the index of the trial it is calibrated on with ``--calibrate-with
    other-fill``: of the other trials of its liquid at another fill, the one with the nearest
    larger fill (a calibration squeeze comes before the drawing, which has less left), else
    the nearest smaller; None where the liquid has no trial at another fill."""
    out: list[int | None] = []
    for t in trials:
        others = [j for j, o in enumerate(trials) if o.liquid == t.liquid and o.fill_ml != t.fill_ml]
        larger = [j for j in others if trials[j].fill_ml > t.fill_ml]
        pool = larger or others
        out.append(min(pool, key=lambda j: (abs(trials[j].fill_ml - t.fill_ml), j)) if pool else None)
    return out


def calibrated_predictions(model, ds, trials: list[Trial], calibrate_with: str = "own") -> list:
    """Predictions for ``trials`` with each sauce calibrated on a squeeze (:data:`CALIBRATE_WITH`):
    its own, or its :func:`calibration_partners` trial's (every partner is calibrated once).
    The measured flow divides the scale mass by the liquid's known density (the dataset's,
    DATA_FORMAT.md §1). A trial with no partner is a ModelError naming it and the fix."""
    if calibrate_with == "own":
        picked: list[int | None] = list(range(len(trials)))
    else:
        picked = calibration_partners(trials)
    missing = [trials[i].id for i, j in enumerate(picked) if j is None]
    if missing:
        raise ModelError(
            f"trial {missing[0]}: no other trial of liquid {trials[int(picked.index(None))].liquid!r} at another fill "
            f"to calibrate on ({len(missing)} such trial(s)); use --calibrate-with own"
        )
    sources = sorted({j for j in picked if j is not None})
    cals = model.calibrate([trials[j] for j in sources], [ds.liquids[trials[j].liquid].density_g_ml for j in sources])
    by_index = dict(zip(sources, cals))
    return model.predict_calibrated(features_of(trials), [by_index[j] for j in picked if j is not None])


def band_entry(band: np.ndarray | None, curve: np.ndarray, what: str) -> dict | None:
    """A prediction's band [2, n] (rows low, high) of ``curve`` [n] as the optional
    ``ka.predictions/1`` entry ``{"level", "low", "high"}``, None without one.

    The band is widened where needed to hold the curve (the contract's low <= prediction <=
    high): a band clipped at a physical bound (flow >= 0 ml/s) can leave out a prediction a
    float rounding below it. A band of another shape or with a non-finite value is a
    ModelError (``what`` names it): the file would not read back."""
    if band is None:
        return None
    b = np.asarray(band, dtype=float)
    c = np.asarray(curve, dtype=float)
    if b.shape != (2,) + c.shape or not np.all(np.isfinite(b)):
        raise ModelError(
            f"{what}: the model's uncertainty band has shape {b.shape} or non-finite values, not 2 x {c.size} "
            f"finite numbers; train the model again"
        )
    low, high = np.fmin(b[0], c), np.fmax(b[1], c)  # fmin/fmax: an unknown (NaN) curve point leaves the band
    return {"level": BAND_LEVEL, "low": low.tolist(), "high": high.tolist()}


def predictions_document(model_name: str, trial_ids: list[str], predictions: list[Prediction]) -> dict:
    """The ``ka.predictions/1`` document; a property the model cannot estimate is null.

    A curve value that is not finite is written as null too: the +GT stacking entries of
    ``simple`` and ``wf`` for a liquid without stacking measurements (JSON has no NaN). A
    prediction with uncertainty bands adds the optional ``flow_band_ml_s`` and
    ``stacking_band_volume_per_length_ml_cm`` entries (DATA_FORMAT.md §2; absent without)."""

    def number(v):
        return None if v is None or not np.isfinite(v) else float(v)

    def entry(tid: str, p: Prediction) -> dict:
        doc: dict = {
            "flow_ml_s": [number(v) for v in p.flow_ml_s],
            "stacking_volume_per_length_ml_cm": [number(v) for v in p.stacking_ml_cm],
            "properties": {k: number(p.properties.get(k)) for k in PROPERTY_KEYS},
        }
        for key, band, curve in (
            (FLOW_BAND_KEY, p.flow_band_ml_s, p.flow_ml_s),
            (STACKING_BAND_KEY, p.stacking_band_ml_cm, p.stacking_ml_cm),
        ):
            value = band_entry(band, curve, f"trial {tid} {key}")
            if value is not None:
                doc[key] = value
        if p.calibration is not None:
            doc["calibrated"] = True
            c = p.calibration.to_json()
            for side in ("before", "after"):
                c[side] = {k: number(c[side].get(k)) for k in PROPERTY_KEYS}
            for key in ("flow_error_before_ml_s", "flow_error_after_ml_s"):
                c[key] = number(c[key])
            doc["calibration"] = c
        return doc

    return {
        "format": PREDICTIONS_FORMAT,
        "model": model_name,
        "flow_t_s": FLOW_T_S.tolist(),
        "stacking_thickness_mm": [round(float(w), 6) for w in STACKING_WIDTHS_MM],
        "trials": {tid: entry(tid, p) for tid, p in zip(trial_ids, predictions)},
    }


def predict_trials(model, ds, trials, *, refine: bool = False) -> list:
    """Predictions for ``trials`` of ``ds``: batched from the features for the methods that
    need only the exploration, otherwise one trial at a time with its liquid's record."""
    if refine:
        return model.predict_refined(trials)
    if model.from_exploration:
        return model.predict_features(features_of(trials))
    return [model.predict(t, ds.liquids[t.liquid]) for t in trials]


def main(args: argparse.Namespace) -> int:
    if args.out.exists() and not args.overwrite:
        print(f"error: {args.out} exists; pass --overwrite to replace it or choose another --out", file=sys.stderr)
        return 2
    try:
        model = load_model(args.model)
        ds = load_dataset(args.data)
        model.check_cell(ds.bottle, ds.squeeze_profile, args.allow_mismatch)
        trials = list(ds.trials.values())
        if not trials:
            raise DatasetError(f"{args.data}: no trials to predict")
        for flag, wanted in (("--refine", args.refine), ("--calibrate", args.calibrate)):
            if wanted and model.method != "greybox":
                raise ModelError(f"{flag} needs a greybox model, {args.model} is {model.method}; drop {flag}")
        if args.calibrate:
            predictions = calibrated_predictions(model, ds, trials, args.calibrate_with)
        else:
            predictions = predict_trials(model, ds, trials, refine=args.refine)
        name = f"{model.description} [{args.model.name}]"
        if args.refine:
            name = name.replace("encoder only", "encoder + test-time refinement on the exploration")
        if args.calibrate:
            how = "its own squeeze" if args.calibrate_with == "own" else "a squeeze at another fill"
            name = name.replace("encoder only", f"encoder + calibration on {how}")
        document = predictions_document(name, [t.id for t in trials], predictions)
    except (ModelError, DatasetError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    args.out.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_json(args.out, document)
    print(f"wrote {args.out}: predictions for {len(trials)} trials")
    return 0


if __name__ == "__main__":
    from ka.jax_cache import enable_compilation_cache

    enable_compilation_cache()  # the second run on this machine skips compilation
    sys.exit(main(parse_args()))
