"""``python -m run.draw``: explore a bottle, predict the sauce, plan the drawing, check it,
preview it and draw it — on the simulated cell (``--sim``), on the real one
(``--robot HOST``), on any cell a factory builds (``--cell-driver MODULE:FACTORY``,
:mod:`run.cells`), or only plan it from a recorded exploration (``--plan-only``).

Examples::

    python -m run.draw --sim --drawing data/drawings/heart.svg --yes
    python -m run.draw --sim --line-mm 100 --width-mm 10 --sauces maple_syrup --yes
    python -m run.draw --model MODEL_DIR --explore-from data/bench.h5:t00420 \\
        --line-mm 100 --width-mm 10 --plan-only --out plan.json
    python -m run.draw --robot 192.168.1.10 --cell data/cells/ur5e_example.toml \\
        --drawing data/drawings/heart.svg --sauces ketchup

Exit status: 0 done, 2 bad input (nothing moved, nothing drawn), 3 aborted by a fault,
Ctrl-C or SIGTERM (arm stopped, fingers open, record saved), 4 refused by a check or not
confirmed.

The command line is parsed and checked once, into :class:`DrawOptions`, before anything is
loaded or moves; JAX and the model are imported only after that, so bad input is refused at
once.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import math
import signal
import sys
import types
from collections.abc import Callable, Iterator, Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from ka.cellconfig import CellConfig, load_cell_config
from ka.config import Bottle, ConfigError, SqueezeProfile
from run.cells import ROBOT_DRIVER, SIM_DRIVER, CellDriverError, CellOptions, build_cell, resolve_factory
from run.record import EXIT_ABORTED, EXIT_BAD_INPUT, EXIT_OK, EXIT_REFUSED, RUNS_DIR, RecordError, RunRecord
from sim.loop import FAULT_KINDS, Faults

if TYPE_CHECKING:  # the runner and the model import the planner and JAX: after the options are checked
    from fit.model import Model
    from ka.cell import Cell
    from ka.dataset_records import Dataset
    from ka.drawing import Drawing
    from ka.plan import Plan
    from ka.testline import CalibrationLine
    from run import runner
    from run.runner import ExploredSauce
    from run.safety import Reachable

DEFAULT_MODEL = Path(__file__).resolve().parent.parent / "data" / "models" / "greybox-sim"
DEFAULT_SIM_SAUCE = "chocolate_syrup"  # a test sauce: the shipped model has never seen it
MODES = ("sim", "robot", "driver", "plan-only")  # "driver": --cell-driver MODULE:FACTORY


class UsageError(ValueError):
    """Bad command-line input (exit status 2)."""


class Terminated(KeyboardInterrupt):
    """SIGTERM, raised where the program is so that a run stops as after Ctrl-C."""


@dataclasses.dataclass(frozen=True)
class DrawOptions:
    """``python -m run.draw``'s command line, parsed and checked once (:func:`parse_args`).

    Attributes:
      mode: where to run, one of :data:`MODES`.
      cell: the cell config (``--cell``; with ``--robot`` its host is the one given).
      cell_from_data: ``--plan-only`` without ``--cell``: the bottle and squeeze profile are
        taken from the recording's dataset, not from ``cell``.
      cell_driver: the cell factory ``MODULE:FACTORY`` (``--cell-driver``, :mod:`run.cells`),
        or None for the built-in one of ``mode`` (``--sim``, ``--robot``).
      model_dir: the model directory.
      drawing: the drawing file, or None (a straight line, or a resumed run's own plan).
      line_mm, width_mm: the straight line's length and the target width, mm (finite, > 0).
      sauces: the sauce names in bottle order; empty for the recorded trial's liquid
        (``--plan-only``) or a resumed run's plan.
      colour_to_sauce: stroke colour -> sauce of a multi-colour SVG, or None.
      scale: the drawing's scale, mm per drawing unit (finite, > 0), or None to fit the plate.
      offset_mm: the drawing's offset (x, y) on the plate, mm, or None.
      explore_from: (dataset file, trial id) to plan from (``--plan-only``), or None.
      test_line_from: a recorded test line's label (``--plan-only --test-line-from``) the
        sauce's stacking curve is put through (``ka.testline``), or None.
      calibrate_from: (dataset file, trial id) whose exploration and squeeze over the scale
        calibrate the sauce before planning (``--plan-only --calibrate-from``; it may be the
        ``explore_from`` trial itself), or None.
      out: the plan file to write (``--plan-only``); overwrite: replace it.
      resume: the run folder to continue, or None.
      runs_dir: where run records go.
      fill_ml: each bottle's fill, ml (0 < fill < the bottle's capacity).
      seed: the simulated cell's seed (≥ 0).
      world: the simulated cell's physics (``--world``, ``sim.world.WORLD_NAMES``).
      fault: the fault to inject (``--sim``), or None; a template: each cell gets a copy.
      argv: the command line as given (kept in the run record).
      jax_cache: use JAX's persistent compilation cache (``ka.jax_cache``), as
        ``python -m run.draw`` does; in-process callers (the tests) leave it off.
      yes, dry_run, calibrate, test_line, adapt, read_widths, allow_unseen, allow_extrapolation,
        allow_mismatch, realtime:
        the flags of the same names.
    """

    mode: str
    cell: CellConfig
    cell_from_data: bool = False
    cell_driver: str | None = None
    model_dir: Path = DEFAULT_MODEL
    drawing: Path | None = None
    line_mm: float | None = None
    width_mm: float | None = None
    sauces: tuple[str, ...] = ()
    colour_to_sauce: Mapping[str, str] | None = None
    scale: float | None = None
    offset_mm: tuple[float, float] | None = None
    explore_from: tuple[Path, str] | None = None
    calibrate_from: tuple[Path, str] | None = None
    test_line_from: CalibrationLine | None = None
    out: Path | None = None
    overwrite: bool = False
    resume: Path | None = None
    runs_dir: Path = RUNS_DIR
    fill_ml: float = 400.0
    seed: int = 0
    world: str = "reference"
    fault: Faults | None = None
    argv: tuple[str, ...] = ()
    jax_cache: bool = False
    yes: bool = False
    dry_run: bool = False
    calibrate: bool = False
    test_line: bool = False
    adapt: bool = False
    read_widths: bool = False
    allow_unseen: bool = False
    allow_extrapolation: bool = False
    allow_mismatch: bool = False
    realtime: bool = False

    @property
    def driver(self) -> str:
        """The cell factory this run builds its cell with (``MODULE:FACTORY``)."""
        return self.cell_driver or (ROBOT_DRIVER if self.mode == "robot" else SIM_DRIVER)


def build_parser() -> argparse.ArgumentParser:
    doc = (__doc__ or "").split("\n\n")
    p = argparse.ArgumentParser(
        prog="python -m run.draw",
        description=doc[0],
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="\n\n".join(doc[1:4]),
    )
    where = p.add_mutually_exclusive_group()
    where.add_argument("--sim", action="store_true", help="run on the simulated cell")
    where.add_argument("--robot", metavar="HOST", help="run on the real cell at this UR controller address")
    where.add_argument(
        "--cell-driver",
        metavar="MODULE:FACTORY",
        help="run on the cell this factory builds from the cell config (docs/cell.md, 'Your own cell')",
    )
    where.add_argument("--plan-only", action="store_true", help="plan from --explore-from, move nothing")
    p.add_argument(
        "--model",
        type=Path,
        default=DEFAULT_MODEL,
        help="model directory (default: the shipped grey-box model for the simulated cell, data/models/greybox-sim)",
    )
    p.add_argument(
        "--cell",
        default=None,
        help="cell config: a TOML file or a name under data/cells/ (default: sim; ur5e_example with --robot; "
        "with --plan-only the recording's bottle and squeeze profile)",
    )
    what = p.add_mutually_exclusive_group()
    what.add_argument("--drawing", type=Path, help="an SVG, PNG or JPEG drawing")
    what.add_argument("--line-mm", type=float, help="draw one straight line of this length, mm")
    p.add_argument(
        "--width-mm",
        type=float,
        help="target stroke width, mm (required with --line-mm; overrides the drawing's widths)",
    )
    p.add_argument(
        "--sauces",
        help="the sauces, in bottle order: 'ketchup' or 'ketchup,mayo', or for a "
        "multi-colour SVG 'COLOUR=SAUCE,...' (e.g. '#b3261e=sriracha,#5a2d0c=chocolate_syrup')",
    )
    p.add_argument("--scale", type=float, help="drawing scale, mm per drawing unit (default: fit the plate)")
    p.add_argument("--offset-mm", help="drawing offset X,Y on the plate, mm")
    p.add_argument("--explore-from", metavar="DATA.h5:TRIAL_ID", help="plan from this recorded exploration")
    p.add_argument(
        "--calibrate-from",
        metavar="DATA.h5:TRIAL_ID",
        help="--plan-only: calibrate the sauce on this recorded trial's squeeze over the scale first "
        "(the --explore-from trial itself, or another of the same sauce; a greybox model)",
    )
    p.add_argument("--out", type=Path, help="--plan-only: the plan file to write (a preview PNG goes beside it)")
    p.add_argument("--overwrite", action="store_true", help="--plan-only: replace an existing --out")
    p.add_argument("--yes", action="store_true", help="draw without asking for confirmation")
    p.add_argument("--dry-run", action="store_true", help="every motion, fingers open (no sauce)")
    p.add_argument(
        "--resume", type=Path, metavar="RUN_DIR", help="continue an aborted run from its next unfinished cycle"
    )
    p.add_argument(
        "--calibrate",
        action="store_true",
        help="squeeze once over the scale after exploring and calibrate the sauce on it (a greybox model); "
        "the run record also keeps it as a complete ka.dataset/1 trial",
    )
    p.add_argument(
        "--test-line",
        action="store_true",
        help="with --calibrate: then draw one 10 cm test line on the plate, read its width (camera or operator) "
        "and put the sauce's stacking curve through it (docs/model.md, 'A test line on the plate')",
    )
    p.add_argument(
        "--test-line-from",
        type=Path,
        metavar="RUN/test_line_SAUCE.json",
        help="--plan-only: put the sauce's stacking curve through the test line a run recorded "
        "(run.draw --calibrate --test-line)",
    )
    p.add_argument(
        "--adapt",
        action="store_true",
        help="weigh the bottle at rest around every squeeze cycle and plan the rest of the drawing again "
        "with the sauce's measured flow and fill (docs/running.md, 'Adapting between cycles')",
    )
    p.add_argument(
        "--read-widths",
        action="store_true",
        help="with --adapt: also read the widths of every cycle just drawn (a camera, or the operator on "
        "the real cell) and put the sauce's stacking curve through them before the rest is planned again",
    )
    p.add_argument(
        "--allow-unseen", action="store_true", help="draw even when the sauce is far outside the training data"
    )
    p.add_argument("--allow-extrapolation", action="store_true", help="allow widths outside the stacking curve's range")
    p.add_argument(
        "--allow-mismatch", action="store_true", help="use a model fitted on another bottle or squeeze profile"
    )
    p.add_argument("--runs-dir", type=Path, default=RUNS_DIR, help="where run records go (default runs/)")
    sim = p.add_argument_group("simulated cell")
    sim.add_argument("--fill-ml", type=float, default=400.0, help="fill of each bottle, ml (default 400)")
    sim.add_argument("--seed", type=int, default=0, help="simulated cell seed, a non-negative integer")
    sim.add_argument(
        "--world",
        default="reference",
        help="the simulated cell's physics and shelf of sauces (docs/simulated-cell.md, 'Worlds'; default: reference)",
    )
    sim.add_argument(
        "--realtime",
        action="store_true",
        help="pace the 500 Hz loop in real time, like the robot's (default: step it as fast as the CPU allows)",
    )
    sim.add_argument(
        "--inject-fault",
        metavar="KIND[@CYCLE:SECONDS]",
        help=f"inject a fault ({', '.join(FAULT_KINDS)}) SECONDS into squeeze cycle CYCLE "
        f"(1 is the first; 0 the exploration, where the F/T and slip faults go by default)",
    )
    return p


# -- the command line, checked once (nothing is loaded or moves before) ---------------------------


def parse_args(argv: Sequence[str] | None = None) -> DrawOptions:
    """Parse and check the command line. Raises :class:`UsageError` naming the first bad
    option and its fix (argparse itself exits 2 on a malformed one)."""
    argv = list(sys.argv[1:] if argv is None else argv)
    ns = build_parser().parse_args(argv)
    mode = (
        "sim"
        if ns.sim
        else "robot"
        if ns.robot
        else "driver"
        if ns.cell_driver
        else "plan-only"
        if ns.plan_only
        else None
    )
    if mode is None:
        raise UsageError("choose where to run: --sim, --robot HOST, --cell-driver MODULE:FACTORY, or --plan-only")
    if ns.cell_driver is not None:
        try:
            resolve_factory(ns.cell_driver)  # imported now: a bad one is refused before anything is loaded
        except CellDriverError as exc:
            raise UsageError(str(exc)) from None
    cell = _cell_config(ns.cell or ("ur5e_example" if mode == "robot" else "sim"), ns.robot)
    _check_numbers(ns, cell)
    sauces, colours = parse_sauces(ns.sauces)
    if not sauces and mode == "sim" and ns.resume is None:
        sauces = (DEFAULT_SIM_SAUCE,)
    _check_what(ns, mode, sauces, colours)
    _check_world(ns.world, mode)
    if mode == "sim":
        require_known_sauces(sauces, "--sauces", ns.world)
    return DrawOptions(
        mode=mode,
        cell=cell,
        cell_from_data=mode == "plan-only" and ns.cell is None,
        cell_driver=ns.cell_driver,
        model_dir=ns.model,
        drawing=ns.drawing,
        line_mm=ns.line_mm,
        width_mm=ns.width_mm,
        sauces=sauces,
        colour_to_sauce=types.MappingProxyType(colours) if colours is not None else None,
        scale=ns.scale,
        offset_mm=parse_offset(ns.offset_mm),
        explore_from=_plan_only_io(ns) if mode == "plan-only" else None,
        calibrate_from=_calibrate_from(ns, mode),
        out=ns.out,
        overwrite=ns.overwrite,
        resume=ns.resume,
        runs_dir=ns.runs_dir,
        fill_ml=ns.fill_ml,
        seed=ns.seed,
        world=ns.world,
        fault=parse_fault(ns.inject_fault, mode, cell),
        argv=tuple(argv),
        yes=ns.yes,
        dry_run=ns.dry_run,
        calibrate=ns.calibrate,
        test_line=_check_test_line(ns, mode),
        test_line_from=_test_line_from(ns, mode),
        adapt=_check_adapt(ns, mode),
        read_widths=_check_read_widths(ns),
        allow_unseen=ns.allow_unseen,
        allow_extrapolation=ns.allow_extrapolation,
        allow_mismatch=ns.allow_mismatch,
        realtime=ns.realtime,
    )


def _cell_config(name: str, robot_host: str | None) -> CellConfig:
    try:
        cfg = load_cell_config(name)
    except ConfigError as exc:
        raise UsageError(str(exc)) from None
    if robot_host:
        cfg = dataclasses.replace(cfg, robot=dataclasses.replace(cfg.robot, host=robot_host))
    return cfg


def _positive(value: float | None) -> bool:
    return value is None or (math.isfinite(value) and value > 0)


def _check_numbers(ns: argparse.Namespace, cell: CellConfig) -> None:
    """Every number finite and in its range (NaN and inf pass argparse's float())."""
    if not _positive(ns.line_mm):
        raise UsageError(f"--line-mm {ns.line_mm}: give a positive length in mm")
    if not _positive(ns.width_mm):
        raise UsageError(f"--width-mm {ns.width_mm}: give a positive width in mm")
    if not _positive(ns.scale):
        raise UsageError(f"--scale {ns.scale}: give a positive scale in mm per drawing unit, or leave it out to fit")
    capacity = cell.bottle.capacity_ml
    if not (math.isfinite(ns.fill_ml) and 0.0 < ns.fill_ml < capacity):
        raise UsageError(f"--fill-ml {ns.fill_ml:g}: give a fill between 0 and the bottle's capacity, {capacity:g} ml")
    if ns.seed < 0:
        raise UsageError(f"--seed {ns.seed}: give a non-negative integer")


def parse_sauces(text: str | None) -> tuple[tuple[str, ...], dict[str, str] | None]:
    """``--sauces`` as (sauce names in bottle order, colour → sauce or None); ((), None)
    when not given."""
    if text is None:
        return (), None
    items = [item.strip() for item in text.split(",") if item.strip()]
    if not items:
        raise UsageError(f"--sauces {text!r} names no sauce; give one or more names, e.g. --sauces ketchup")
    if all("=" in item for item in items):
        pairs = [tuple(part.strip() for part in item.split("=", 1)) for item in items]
        if not all(colour and sauce for colour, sauce in pairs):
            raise UsageError(f"--sauces {text!r}: write COLOUR=SAUCE pairs, e.g. '#b3261e=sriracha'")
        mapping = {colour.lower(): sauce for colour, sauce in pairs}
        return tuple(dict.fromkeys(mapping.values())), mapping
    if any("=" in item for item in items):
        raise UsageError("--sauces: give either names ('a,b') or COLOUR=SAUCE pairs, not a mix")
    return tuple(dict.fromkeys(items)), None


def _check_world(name: str, mode: str) -> None:
    """``--world``: a known world, and only for the simulated cell."""
    if name == "reference":  # the default, valid with any cell: no need to import the worlds (~0.1 s)
        return
    from sim.world import WORLD_NAMES

    if name not in WORLD_NAMES:
        raise UsageError(f"--world {name!r}: unknown world; choose one of {', '.join(WORLD_NAMES)}")
    if name != "reference" and mode != "sim":
        raise UsageError("--world chooses the simulated cell's physics; use it with --sim")


def require_known_sauces(sauces: Sequence[str], where: str, world: str = "reference") -> None:
    """The simulated cell holds only the sauces of its world's shelf (``sim/world.py``)."""
    from sim.world import world_by_name

    w = world_by_name(world)
    known = [s.name for s in (*w.train_sauces, *w.test_sauces)]
    unknown = [s for s in sauces if s not in known]
    if unknown:
        in_world = "" if world == "reference" else f" (world {world})"
        raise UsageError(
            f"{where}: unknown sauce(s) {', '.join(unknown)} for the simulated cell{in_world}; "
            f"known sauces: {', '.join(known)}"
        )


def parse_offset(text: str | None) -> tuple[float, float] | None:
    if text is None:
        return None
    try:
        x, y = (float(v) for v in text.split(","))
    except ValueError:
        x = y = math.nan
    if not (math.isfinite(x) and math.isfinite(y)):
        raise UsageError(f"--offset-mm {text!r}: write X,Y in mm, e.g. --offset-mm 10,-5")
    return x, y


def _check_what(ns: argparse.Namespace, mode: str, sauces: tuple[str, ...], colours: dict | None) -> None:
    """What to draw, and with which sauces."""
    if ns.resume is not None:
        if mode == "plan-only":
            raise UsageError("--resume continues a run on a cell; use it with --sim, --robot or --cell-driver")
        if ns.drawing is not None or ns.line_mm is not None:
            raise UsageError("--resume draws the run's own plan; leave out --drawing and --line-mm")
        return
    if ns.drawing is None and ns.line_mm is None:
        raise UsageError("say what to draw: --drawing FILE, or --line-mm L --width-mm W")
    if ns.line_mm is not None and ns.width_mm is None:
        raise UsageError("--line-mm needs the target width: add --width-mm W")
    if ns.drawing is not None and ns.drawing.is_dir():
        raise UsageError(f"--drawing {ns.drawing} is a directory; give an SVG, PNG or JPEG file")
    if not sauces and mode in ("robot", "driver"):
        raise UsageError("say which sauce is in the bottle with --sauces NAME")
    if colours is None and len(sauces) > 1 and ns.drawing is not None and ns.drawing.suffix.lower() == ".svg":
        raise UsageError("several sauces with an SVG: map its stroke colours, e.g. --sauces '#b3261e=sriracha,...'")
    if ns.line_mm is not None and len(sauces) > 1:
        raise UsageError("a straight line is drawn with one sauce; give one name in --sauces")


def trial_ref(text: str, flag: str) -> tuple[Path, str]:
    """``DATA.h5:TRIAL_ID`` as (dataset file, trial id); ``flag`` names the option in the error."""
    path, _, trial_id = text.rpartition(":")
    if not path or not trial_id:
        raise UsageError(f"{flag} {text!r}: write DATA.h5:TRIAL_ID, e.g. data/bench.h5:t00420")
    return Path(path), trial_id


def _check_adapt(ns: argparse.Namespace, mode: str) -> bool:
    if not ns.adapt:
        return False
    if mode == "plan-only":
        raise UsageError("--adapt weighs the bottle between cycles on a cell; drop it with --plan-only")
    if ns.resume is not None:
        raise UsageError("--resume draws the run's last plan as it is; drop --adapt")
    return True


def _check_read_widths(ns: argparse.Namespace) -> bool:
    if not ns.read_widths:
        return False
    if not ns.adapt:
        raise UsageError("--read-widths reads the widths between the cycles --adapt weighs; add --adapt")
    if ns.dry_run:
        raise UsageError("--read-widths reads the widths a cycle drew; a --dry-run draws nothing: drop one")
    return True


def _check_test_line(ns: argparse.Namespace, mode: str) -> bool:
    if not ns.test_line:
        return False
    if mode == "plan-only":
        raise UsageError("--test-line draws a line on a cell; drop it with --plan-only")
    if not ns.calibrate:
        raise UsageError("--test-line follows the calibration squeeze: add --calibrate")
    if ns.dry_run:
        raise UsageError("--test-line is read from the sauce it lays; drop it with --dry-run")
    if ns.resume is not None:
        raise UsageError("--resume draws the run's last plan as it is; drop --test-line")
    return True


def _test_line_from(ns: argparse.Namespace, mode: str) -> CalibrationLine | None:
    if ns.test_line_from is None:
        return None
    if mode != "plan-only":
        raise UsageError("--test-line-from plans from a recording (--plan-only); on a cell use --calibrate --test-line")
    from ka.testline import read_test_line

    try:
        return read_test_line(ns.test_line_from)
    except ValueError as exc:
        raise UsageError(str(exc)) from None


def _calibrate_from(ns: argparse.Namespace, mode: str) -> tuple[Path, str] | None:
    if ns.calibrate_from is None:
        return None
    if mode != "plan-only":
        raise UsageError("--calibrate-from plans from a recording (--plan-only); on a cell use --calibrate")
    if ns.calibrate:
        raise UsageError("--calibrate squeezes on a cell; with --plan-only give the recorded squeeze --calibrate-from")
    return trial_ref(ns.calibrate_from, "--calibrate-from")


def _plan_only_io(ns: argparse.Namespace) -> tuple[Path, str]:
    """``--explore-from`` as (dataset file, trial id), and ``--out`` a file that may be written."""
    if ns.out is None or ns.explore_from is None:
        raise UsageError("--plan-only needs --explore-from DATA.h5:TRIAL_ID and --out PLAN.json")
    ref = trial_ref(ns.explore_from, "--explore-from")
    out: Path = ns.out
    if out.is_dir():
        raise UsageError(f"--out {out} is a directory; give the plan's file name, e.g. {out / 'plan.json'}")
    if out.exists() and not ns.overwrite:
        raise UsageError(f"{out} exists; pass --overwrite to replace it or choose another --out")
    if not out.parent.is_dir():
        raise UsageError(f"--out {out}: no folder {out.parent}; create it or choose another --out")
    return ref


def parse_fault(text: str | None, mode: str, cell: CellConfig) -> Faults | None:
    """``--inject-fault`` as a :class:`Faults`, its time within its motion: the exploration
    (cycle 0) or a squeeze cycle, which lasts the squeeze profile (the plan's own cycles are
    checked once it is known, :func:`fault_problem`)."""
    if text is None:
        return None
    if mode != "sim":
        why = "; --plan-only moves nothing" if mode == "plan-only" else ""
        raise UsageError(f"--inject-fault is for the simulated cell (--sim){why}")
    try:
        fault = Faults.parse(text)
    except ValueError as exc:
        raise UsageError(f"--inject-fault: {exc}") from None
    if fault.motion == 0:
        what, duration_s = "the exploration", cell.robot.explore_rotation_s + cell.robot.explore_pause_s
    else:
        what, duration_s = f"squeeze cycle {fault.motion}", cell.squeeze_profile.duration_s
    if fault.at_s > duration_s:
        raise UsageError(
            f"--inject-fault {text}: {what} lasts {duration_s:g} s; give a time from 0 to {duration_s:g} s into it"
        )
    return fault


def fault_problem(fault: Faults, squeeze_durations_s: Sequence[float]) -> str | None:
    """Why ``fault`` cannot fire in a run whose squeeze cycles last ``squeeze_durations_s``
    (s, in the order they run), or None when it can."""
    if fault.motion == 0:
        return None
    n = len(squeeze_durations_s)
    if fault.motion > n:
        return (
            f"--inject-fault {fault.kind}@{fault.motion}:{fault.at_s:g}: the run has {n} squeeze cycle(s); "
            f"choose a cycle from 1 to {n}"
        )
    duration_s = squeeze_durations_s[fault.motion - 1]
    if fault.at_s > duration_s:
        return (
            f"--inject-fault {fault.kind}@{fault.motion}:{fault.at_s:g}: cycle {fault.motion} lasts "
            f"{duration_s:.1f} s; choose a time within it"
        )
    return None


# -- loading (after the options are checked, before anything moves) ----------------------------


def load_request_drawing(options: DrawOptions, sauces: tuple[str, ...]) -> Drawing | None:
    """The drawing file, loaded, placed on the plate and ordered — before anything moves."""
    if options.drawing is None:
        return None
    from ka.drawing import load_drawing, order_strokes, place_on_plate

    drawing = load_drawing(
        options.drawing,
        colour_to_sauce=options.colour_to_sauce,
        default_sauce=sauces[0] if options.colour_to_sauce is None and len(sauces) == 1 else None,
        width_mm=options.width_mm,
    )
    placed = place_on_plate(drawing, options.cell.plate, scale=options.scale, offset_mm=options.offset_mm)
    return order_strokes(placed)


def make_request(options: DrawOptions, sauces: tuple[str, ...]) -> runner.DrawRequest:
    from run import runner

    return runner.DrawRequest(
        sauces=sauces,
        drawing=load_request_drawing(options, sauces),
        line_mm=options.line_mm,
        width_mm=options.width_mm,
        fill_ml=options.fill_ml,
        dry_run=options.dry_run,
        allow_unseen=options.allow_unseen,
        allow_extrapolation=options.allow_extrapolation,
        calibrate=options.calibrate,
        test_line=options.test_line,
        adapt=options.adapt,
        read_widths=options.read_widths,
    )


def load_checked_model(options: DrawOptions) -> Model:
    """The model, loaded and checked before anything moves: tied to this cell's bottle and
    squeeze profile, able to predict from an exploration alone, and reading the features
    this version computes (its feature normaliser's length)."""
    from ka.features import FEATURE_DIM

    if options.jax_cache:
        from ka.jax_cache import enable_compilation_cache

        enable_compilation_cache()  # a second run on this machine loads the compiled programs
    from fit.model import ModelError, load_model

    try:
        model = load_model(options.model_dir)
        model.check_cell(options.cell.bottle, options.cell.squeeze_profile, options.allow_mismatch)
        if not model.from_exploration:
            raise UsageError(
                f"{options.model_dir}: a {model.method} model cannot predict from an exploration alone; "
                f"use a model fitted with --method greybox or paper-mlp"
            )
        model.feature_distance(np.zeros((1, FEATURE_DIM)))
    except ModelError as exc:
        raise UsageError(str(exc)) from None
    return model


# -- plan only ------------------------------------------------------------------------------------


def plan_only(options: DrawOptions) -> int:
    from ka.dataset import load_dataset
    from ka.plan import write_plan
    from ka.preview import write_preview
    from run import runner
    from run.safety import require_safe

    assert options.explore_from is not None and options.out is not None  # parse_args checked both
    (path, trial_id), out = options.explore_from, options.out
    ds = load_dataset(path, [trial_id])  # one trial: the file may hold hundreds
    trial = ds.trials[trial_id]
    if options.cell_from_data:  # no --cell: plan for the cell that made the recording
        cfg = dataclasses.replace(options.cell, bottle=ds.bottle, squeeze_profile=ds.squeeze_profile)
        options = dataclasses.replace(options, cell=cfg)
    request = make_request(options, options.sauces or (trial.liquid,))
    model = load_checked_model(options)
    _check_model_cell(model, ds.bottle, ds.squeeze_profile, options.allow_mismatch)
    sauce = request.sauces[0]
    explored = {sauce: runner.predicted_sauce(model, sauce, trial.explore, trial.total_mass_g)}
    runner.refuse_unseen(sauce, explored[sauce].distance, options.allow_unseen)
    if options.calibrate_from is not None:
        explored[sauce] = calibrated_from_recording(model, explored[sauce], options.calibrate_from, ds)
    if options.test_line_from is not None:
        explored[sauce] = through_recorded_line(explored[sauce], options.test_line_from)
    plan = runner.build_plan(request, explored, options.cell, model)
    require_safe(plan, options.cell, arm_reachable(options.cell))
    preview = out.with_suffix(".png")
    speed = out.with_name(out.stem + "_speed.png")
    write_preview(plan, options.cell, preview, speed_plot_path=speed)
    write_plan(plan, out, overwrite=options.overwrite)
    for line in runner.summary_lines(explored, plan):
        print(line)
    print(f"wrote {out} ({len(plan.strokes)} cycle(s)) and the preview {preview}")
    return EXIT_OK


def through_recorded_line(sauce: ExploredSauce, line: CalibrationLine) -> ExploredSauce:
    """``sauce`` with its stacking curve through a recorded test ``line``
    (``runner.sauce_through_line``); an implausible one is refused (:class:`UsageError`)."""
    from run import runner

    try:
        return runner.sauce_through_line(sauce, line)
    except ValueError as exc:
        raise UsageError(f"--test-line-from: {exc}") from None


def calibrated_from_recording(
    model: Model, sauce: ExploredSauce, ref: tuple[Path, str], explored_ds: Dataset
) -> ExploredSauce:
    """``sauce`` (a ``runner.ExploredSauce``) calibrated on the recorded trial ``ref``
    (``--calibrate-from``): the measured flow divides its scale mass by its liquid's density
    in that file. A recording from another bottle or squeeze profile than the exploration's,
    or a model that cannot calibrate, is refused (:class:`UsageError`)."""
    from ka.dataset import load_dataset
    from run import runner

    path, trial_id = ref
    ds = load_dataset(path, [trial_id])
    if (ds.bottle, ds.squeeze_profile) != (explored_ds.bottle, explored_ds.squeeze_profile):
        raise UsageError(
            f"--calibrate-from {path}:{trial_id} was recorded with another bottle or squeeze profile than "
            f"--explore-from; calibrate on a squeeze of the same cell"
        )
    trial = ds.trials[trial_id]
    if not runner.can_calibrate(model):
        raise UsageError(f"--calibrate-from: a {model.method} model cannot calibrate a sauce; use a greybox model")
    try:
        return runner.calibrated_sauce(model, sauce, trial, ds.liquids[trial.liquid].density_g_ml)
    except runner.RunRefused as exc:
        raise UsageError(str(exc)) from None


def _check_model_cell(model: Model, bottle: Bottle, profile: SqueezeProfile, allow_mismatch: bool) -> None:
    from fit.model import ModelError

    try:
        model.check_cell(bottle, profile, allow_mismatch)
    except ModelError as exc:
        raise UsageError(str(exc)) from None


# -- on a cell -------------------------------------------------------------------------------------


def cell_hooks(cell: Cell, cfg: CellConfig, colours: dict[str, str]) -> runner.Hooks:
    """The runner's hooks for ``cell``: the terminal's confirmation and the arm's
    reachability check for every cell; a simulated cell (``SimCell`` or a subclass) also
    renders the plate after drawing, reports its loop's period statistics and knows each
    sauce's true density (for a calibration trial)."""
    from run import runner
    from sim.cell import SimCell

    hooks = runner.Hooks(confirm=ask, reachable=arm_reachable(cfg))
    if isinstance(cell, SimCell):
        from sim.render import write_plate_image

        sim: SimCell = cell

        def after(record: RunRecord) -> None:
            write_plate_image(sim, cfg, record.path / "plate.png", colours=colours)

        hooks.after_drawing = after
        hooks.loop_stats = sim.loop.stats
        hooks.true_density_g_ml = sim.density_g_ml
    return hooks


def arm_reachable(cfg: CellConfig) -> Reachable:
    """The UR5e's inverse-kinematics check on plate-frame nozzle positions (the simulated
    cell has the same arm and plate pose as the real one's config)."""
    from run.kinematics import reachable

    return lambda x_mm, y_mm, z_mm: reachable(x_mm, y_mm, z_mm, cfg)[0]


def ask(lines: list[str]) -> bool:
    """Ask on the terminal; no terminal (EOF) means no."""
    try:
        return input("draw now? [y/N] ").strip().lower() in ("y", "yes")
    except EOFError:
        return False


def resume_check(options: DrawOptions, record: RunRecord, plan: Plan) -> list[int]:
    """The cycles ``--resume`` has left to draw, checked before anything moves: some are
    left, the simulated cell knows the plan's sauces, an injected fault falls in them."""
    done = set(record.cycles_done())
    todo = [i for i in range(len(plan.strokes)) if i not in done]
    if not todo:
        raise UsageError(
            f"{record.path}: all {len(plan.strokes)} cycle(s) are drawn already; nothing to resume "
            f"(the record is left as it is)"
        )
    if options.mode == "sim":
        require_known_sauces(
            list(dict.fromkeys(s.sauce for s in plan.strokes)), f"{record.path / 'plan.json'}", options.world
        )
    if options.fault is not None and options.fault.motion == 0:
        # Cycle 0 is the exploration, and a resumed run explores nothing: it would never fire.
        raise UsageError(
            f"--inject-fault {options.fault.kind}@0: a resumed run explores no bottle; give a drawing "
            f"cycle, KIND@CYCLE:T (1 is the first cycle left to draw)"
        )
    if options.fault is not None:
        problem = fault_problem(options.fault, [float(plan.strokes[i].t_s[-1]) for i in todo])
        if problem is not None:
            raise UsageError(problem)
    return todo


def fault_check(options: DrawOptions, request: runner.DrawRequest) -> Callable[[Plan], None] | None:
    """The check of a fresh run's plan against the injected fault (:func:`fault_problem`):
    the calibration squeezes (and test lines, each at least the profile's length) come first,
    then the plan's cycles."""
    fault = options.fault
    if fault is None:
        return None
    from run import runner

    def check(plan: Plan) -> None:
        durations = [options.cell.squeeze_profile.duration_s] * request.calibration_cycles
        problem = fault_problem(fault, durations + [float(s.t_s[-1]) for s in plan.strokes])
        if problem is not None:
            raise runner.BadRequest(problem + "; nothing was drawn")

    return check


def open_cell(options: DrawOptions) -> contextlib.AbstractContextManager[Cell]:
    """The cell of this run, built by its factory (:func:`run.cells.build_cell`); a factory
    that gives no cell is bad input (exit status 2)."""
    try:
        return build_cell(
            options.driver, options.cell, CellOptions(options.seed, options.realtime, options.fault, options.world)
        )
    except CellDriverError as exc:
        raise UsageError(str(exc)) from None


def on_cell(options: DrawOptions) -> int:
    from ka.cell import CellFault
    from ka.plan import read_plan
    from run import runner

    resume_plan = None
    if options.resume is not None:
        record = RunRecord.open(options.resume)
        resume_plan = read_plan(record.path / "plan.json")
        resume_check(options, record, resume_plan)
        request = runner.DrawRequest(
            sauces=tuple(dict.fromkeys(s.sauce for s in resume_plan.strokes)), dry_run=options.dry_run
        )
        model = load_checked_model(options)
    else:
        request = make_request(options, options.sauces)
        model = load_checked_model(options)
    opened = open_cell(options)  # before the record: a factory that gives no cell leaves nothing behind
    if options.resume is None:
        record = RunRecord.create(options.runs_dir)
        record.write_json("request.json", {"argv": list(options.argv), "cell": dataclasses.asdict(options.cell)})
    try:
        return _run_on(opened, options, model, request, record, resume_plan)
    except CellFault as exc:
        # Connecting (or shutting down) failed: nothing ran; say so in the record too.
        record.log(f"connection failed: {exc}")
        record.write_outcome("aborted", f"{type(exc).__name__}: {exc}", cycles_done=record.cycles_done())
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_ABORTED
    except CellDriverError as exc:  # a connected cell without the protocol: nothing moved
        record.write_outcome("aborted", str(exc), cycles_done=record.cycles_done())
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT


def _run_on(
    opened: contextlib.AbstractContextManager[Cell],
    options: DrawOptions,
    model: Model,
    request: runner.DrawRequest,
    record: RunRecord,
    resume_plan: Plan | None,
) -> int:
    from run import runner

    with opened as cell:
        hooks = cell_hooks(cell, options.cell, sauce_colours(request.drawing))
        if options.yes:
            hooks.confirm = lambda lines: True
        hooks.check_plan = fault_check(options, request)
        if resume_plan is not None and options.mode != "robot":
            for sauce in request.sauces:  # a freshly built cell: put the bottles back (the arm's are in place)
                cell.load_bottle(sauce, _resume_fill(resume_plan, record, sauce, options.fill_ml))
        return runner.execute(cell, options.cell, model, request, record, hooks, resume_plan=resume_plan)


def sauce_colours(drawing: Drawing | None) -> dict[str, str]:
    """Each sauce's stroke colour in the drawing (SVG), for the plate picture."""
    if drawing is None:
        return {}
    return {s.sauce: s.colour for s in drawing.strokes if s.sauce is not None and s.colour is not None}


def _resume_fill(plan: Plan, record: RunRecord, sauce: str, default_ml: float) -> float:
    """The estimated fill of ``sauce``'s bottle at its next unfinished cycle."""
    done = set(record.cycles_done())
    for i, s in enumerate(plan.strokes):
        if s.sauce == sauce and i not in done and s.fill_before_ml is not None:
            return float(s.fill_before_ml)
    return default_ml


# -- the program -----------------------------------------------------------------------------------


@contextlib.contextmanager
def sigterm_as_ctrl_c() -> Iterator[None]:
    """While the block runs, SIGTERM raises :class:`Terminated` (a KeyboardInterrupt) where
    the program is: a run then stops the arm, opens the fingers and writes its outcome, as
    after Ctrl-C. A second SIGTERM is ignored so that it cannot cut that stop short."""

    def handler(signum: int, frame: object) -> None:
        signal.signal(signal.SIGTERM, signal.SIG_IGN)
        raise Terminated("terminated by SIGTERM (handled like Ctrl-C)")

    try:
        previous = signal.signal(signal.SIGTERM, handler)
    except ValueError:  # not the main thread, where signals cannot be caught
        yield
        return
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def exit_status_of(exc: Exception) -> int | None:
    """The exit status of an expected error — 2 bad input, 4 refused by a check — or None
    for a bug (shown with its traceback). The cheap types first: a bad drawing file is
    told without importing the planner or JAX."""
    from ka.dataset_records import DatasetError
    from ka.drawing import DrawingError
    from ka.plan import PlanError

    if isinstance(exc, (UsageError, ConfigError, DatasetError, DrawingError, PlanError, RecordError)):
        return EXIT_BAD_INPUT
    from run.runner import RunRefused
    from run.safety import SafetyError

    if isinstance(exc, (SafetyError, RunRefused)):
        return EXIT_REFUSED
    from fit.model import ModelError

    return EXIT_BAD_INPUT if isinstance(exc, ModelError) else None


def main(options: DrawOptions) -> int:
    """Run the checked command line; returns the exit status (see the module docstring)."""
    with sigterm_as_ctrl_c():
        try:
            return plan_only(options) if options.mode == "plan-only" else on_cell(options)
        except KeyboardInterrupt as exc:  # before a run began (a run handles its own)
            print(f"error: {str(exc) or 'interrupted (Ctrl-C)'}; nothing moved", file=sys.stderr)
            return EXIT_ABORTED
        except Exception as exc:
            code = exit_status_of(exc)
            if code is None:
                raise
            print(f"error: {exc}", file=sys.stderr)
            return code


def cli(argv: Sequence[str] | None = None, *, jax_cache: bool = False) -> int:
    """``python -m run.draw ARGS``: parse, check, run; returns the exit status."""
    try:
        options = parse_args(argv)
    except UsageError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    return main(dataclasses.replace(options, jax_cache=jax_cache))


if __name__ == "__main__":
    sys.exit(cli(jax_cache=True))
