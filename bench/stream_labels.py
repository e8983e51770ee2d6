"""How far a stacking label is from the bead it names: each world's train liquids' streams
against the noise-free stacking curve.

    python bench/stream_labels.py [--worlds reference,springback,meniscus] [--data-dir data/worlds]

A stacking label (DATA_FORMAT.md §1) pairs a whole 10 cm stream's dispensed volume over its
length with the width read in its middle. For every labelled stream of a world's *train*
liquids in its benchmark dataset (``data/worlds/WORLD-seed0.h5``, collected by ``bench/worlds.py``
or ``python -m run.collect --sim --world WORLD``), the world's true stacking curve at the
label's width (``sim.oracle.stacking_ml_cm`` of the shelf row, read as the oracle reads it)
says what the middle's bead holds; the difference times the stream's 10 cm is the stream's
*excess*, ml: what landed beyond the middle's share (the onset before the nozzle moves, the drip
while the fingers open, a tail past the end), which ``fit.greybox_fit.FitConfig.stream_excess``
reads as a nuisance of the labels. Writes ``bench/results/stream_labels.json``.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import benchmeta
import numpy as np

from ka.cellconfig import SIM_CELL
from ka.dataset import load_dataset
from sim.deposit import BeadLiquid
from sim.oracle import age_when_read_s, stacking_ml_cm
from sim.world import WORLD_NAMES, world_by_name

STREAM_LENGTH_CM = 10.0  # the protocol's stream (DATA_FORMAT.md §1)


def label_excess_ml(world_name: str, data_dir: Path) -> dict[str, np.ndarray]:
    """Each labelled train liquid's stream excesses, ml [k]: (label's volume per length − the
    true curve at the label's width) × 10 cm."""
    world = world_by_name(world_name)
    ds = load_dataset(data_dir / f"{world_name}-seed0.h5")
    age_s = age_when_read_s(SIM_CELL.squeeze_profile, world)
    shelf = {s.name: s for s in world.train_sauces}
    out = {}
    for name, liquid in ds.liquids.items():
        if liquid.split != "train" or liquid.stacking is None or name not in shelf:
            continue
        s = shelf[name]
        bead = BeadLiquid.of_row(s)
        st = liquid.stacking
        truth = stacking_ml_cm(world, bead, age_s, np.asarray(st.thickness_mm, float))
        out[name] = (np.asarray(st.volume_per_length_ml_cm, float) - truth) * STREAM_LENGTH_CM
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--worlds", default=",".join(WORLD_NAMES), help="comma-separated world names")
    p.add_argument("--data-dir", type=Path, default=Path("data/worlds"), help="where the worlds' datasets are")
    args = p.parse_args(argv)
    header = benchmeta.start(
        "stream_labels",
        "How far a stacking label is from the bead it names",
        "Every labelled stream of each world's train liquids against the world's noise-free stacking curve "
        "at the label's width: the stream's excess, ml (what landed beyond the middle's share), per world.",
        argv=None if argv is None else ["bench/stream_labels.py", *argv],
    )
    rows, details = [], {}
    for name in [w.strip() for w in args.worlds.split(",") if w.strip()]:
        excess = label_excess_ml(name, args.data_dir)
        if not excess:
            raise SystemExit(f"{args.data_dir}/{name}-seed0.h5 has no labelled train liquid; collect it first")
        every = np.concatenate(list(excess.values()))
        means = {k: float(v.mean()) for k, v in excess.items()}
        top = max(means, key=lambda k: means[k])
        rows.append(
            [
                name,
                len(excess),
                every.size,
                round(float(every.mean()), 2),
                round(float(every.std()), 2),
                round(float(np.mean([v.std() for v in excess.values()])), 2),
                f"{top} {means[top]:.2f}",
                round(float(np.mean(every > 0)), 2),
            ]
        )
        details[name] = {k: [round(float(x), 3) for x in v] for k, v in excess.items()}
        print(f"[{name}] excess {every.mean():.2f} ± {every.std():.2f} ml over {every.size} streams", flush=True)
    columns = [
        "world",
        "labelled train liquids",
        "streams",
        "excess, ml (mean)",
        "excess, ml (sd over streams)",
        "excess, ml (sd within a liquid, mean)",
        "largest liquid mean, ml",
        "share of streams with excess > 0",
    ]
    table = benchmeta.table("A stream's label against the true curve at its width: its excess volume", columns, rows)
    benchmeta.write(header, [table], details)
    return 0


if __name__ == "__main__":
    sys.exit(main())
