"""The paper's data-collection protocol over any ``Cell``, and ``python -m run.collect``.

Per trial: load the bottle at a fill, weigh it, explore (90° in 1 s, 10 s pause),
squeeze the fixed profile over the scale. Per stacking liquid: one calibration squeeze
over the scale, then twelve 10 cm streams at 0.08–0.5 ml/cm drawn at
v(t) = q_cal(t)/lambda, each weighed and its width labelled.

The cell is the simulated one (``--sim``) or any a factory builds (``--cell-driver
MODULE:FACTORY``, :mod:`run.cells`) that also knows each liquid's lab measurements
(``density_g_ml(name)``, ``viscometer_cp(name)``, which the dataset records).

Results go to a :class:`ka.dataset.TrialJournal` one trial at a time, so an interrupted
collection loses at most the trial in flight; running the same command again resumes.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import multiprocessing
import multiprocessing.pool
import signal
import sys
import threading
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path

import numpy as np
from tqdm import tqdm

from ka.cell import Cell, Motion
from ka.cellconfig import SIM_CELL, Gripper
from ka.config import SqueezeProfile
from ka.curves import measured_flow_curve, stream_label
from ka.dataset import TrialJournal
from ka.dataset_records import DatasetError, Liquid, Stacking, Trial
from ka.files import atomic_write_json
from ka.timing import CycleConfig, squeeze_schedule
from run.cells import SIM_DRIVER, CellDriverError, CellOptions, build_cell
from sim.world import WORLD_NAMES, world_by_name, world_suffix

# The paper's protocol (PAPER.md, paper.tex §IV-A).
TRAIN_FILLS_ML = np.linspace(130.0, 500.0, 21)
TEST_FILLS_ML = np.array([200.0, 300.0, 400.0, 500.0])
STACKING_VPL_ML_CM = np.linspace(0.08, 0.5, 12)
STREAM_LENGTH_MM = 100.0
STACKING_FILL_ML = 500.0  # topped up before each stream: thick sauces flow best full
MIN_STREAM_MM = 20.0  # a cycle that cannot lay this much gives no label
NOZZLE_HEIGHT_MM = 15.0
SCALE_XY_MM = (-150.0, 0.0)  # the scale sits beside the plate
MAX_DRAW_SPEED_MM_S = 250.0
CALIBRATION_DT_S = 0.05


@dataclasses.dataclass(frozen=True)
class TrialTask:
    """One exploration + squeeze trial to collect."""

    id: str
    liquid: str
    split: str
    fill_ml: float


@dataclasses.dataclass(frozen=True)
class StackingTask:
    """The stacking streams of one liquid."""

    liquid: str
    split: str
    volume_per_length_ml_cm: tuple[float, ...]


def benchmark_tasks(
    train: Sequence[str],
    test: Sequence[str],
    watery: Sequence[str],
    train_fills_ml: np.ndarray = TRAIN_FILLS_ML,
    test_fills_ml: np.ndarray = TEST_FILLS_ML,
) -> list[TrialTask | StackingTask]:
    """The benchmark: every train liquid at every train fill, every test liquid at every
    test fill, and stacking streams for every liquid not in ``watery``. Ids ``t00000``…
    in that order, so the same plan always gives the same ids."""
    tasks: list[TrialTask | StackingTask] = []
    for split, names, fills in (("train", train, train_fills_ml), ("test", test, test_fills_ml)):
        for name in names:
            for fill in fills:
                tasks.append(TrialTask(f"t{len(tasks):05d}", name, split, float(fill)))
    for split, names in (("train", train), ("test", test)):
        for name in names:
            if name not in watery:
                tasks.append(StackingTask(name, split, tuple(float(v) for v in STACKING_VPL_ML_CM)))
    return tasks


def collect_trial(cell: Cell, task: TrialTask) -> Trial:
    """Run one trial of the protocol on ``cell``."""
    cell.home()
    cell.clear_plate()
    cell.load_bottle(task.liquid, task.fill_ml)
    total_mass_g = cell.weigh_bottle_g()
    exploration = cell.explore()
    over_scale = Motion.hold(*SCALE_XY_MM, NOZZLE_HEIGHT_MM, cell.squeeze_profile.duration_s)
    squeeze = cell.squeeze(over_scale)
    return Trial(
        id=task.id,
        liquid=task.liquid,
        fill_ml=task.fill_ml,
        total_mass_g=total_mass_g,
        explore=exploration,
        squeeze=squeeze,
    )


# A stacking stream may reach full speed within one calibration step, as the protocol's
# streams always have: ramping the fast thin streams at the default cell's 2000 mm/s²
# lays extra volume before the labelled middle and worsens the labels.
STREAM_ACCEL_MM_S2 = MAX_DRAW_SPEED_MM_S / CALIBRATION_DT_S


def stream_motion(
    flow_t_s: np.ndarray,
    flow_ml_s: np.ndarray,
    volume_per_length_ml_cm: float,
    open_mm: float,
    profile_t_s: Sequence[float],
    profile_mm: Sequence[float],
    length_mm: float = STREAM_LENGTH_MM,
) -> tuple[Motion, float, float]:
    """A straight stream along +x drawn at v(t) = q(t)/lambda from the calibrated flow.

    The planner's squeeze-cycle schedule (:func:`ka.timing.squeeze_schedule`, the one
    place of this timing): the nozzle waits until 0.05 ml has flowed (a stroke never starts
    before the flow), moves at q/lambda clipped to ``MAX_DRAW_SPEED_MM_S`` (reaching it
    within one calibration step, ``STREAM_ACCEL_MM_S2``) until ``length_mm`` (or the end of
    the cycle), and the fingers open there at the default gripper speed while the nozzle
    dwells for the drip.

    Returns:
      (motion, t_start_s, t_stop_s).
    """
    cycle = CycleConfig(
        SqueezeProfile(tuple(profile_t_s), tuple(profile_mm)),
        speed_max_mm_s=MAX_DRAW_SPEED_MM_S,
        accel_max_mm_s2=STREAM_ACCEL_MM_S2,
        open_mm=open_mm,
        release_speed_mm_s=Gripper().speed_mm_s,
        sample_hz=1.0 / CALIBRATION_DT_S,
    )
    sched = squeeze_schedule(flow_t_s, flow_ml_s, cycle, vpl_ml_cm=volume_per_length_ml_cm, length_mm=length_mm)
    n = sched.t_s.size
    motion = Motion(sched.t_s, sched.s_mm, np.zeros(n), np.full(n, NOZZLE_HEIGHT_MM), gripper_mm=sched.gripper_mm)
    return motion, sched.t_start_s, sched.t_stop_s


def collect_stacking(cell: Cell, task: StackingTask, density_g_ml: float) -> Stacking | None:
    """Twelve labelled streams of one liquid (paper §IV-A.3), each one squeeze cycle.

    A sauce too thick to lay a full 10 cm at a target volume per length in one cycle
    gives a shorter stream (at least ``MIN_STREAM_MM``), labelled over its middle; a
    target it cannot reach at all gives no label. None when no stream could be laid.
    """
    profile = cell.squeeze_profile
    open_mm = profile.gripper_mm[0] + 4.0
    cell.home()
    cell.clear_plate()
    cell.load_bottle(task.liquid, STACKING_FILL_ML)
    calibration = cell.squeeze(Motion.hold(*SCALE_XY_MM, NOZZLE_HEIGHT_MM, profile.duration_s))
    flow_t = np.arange(0.0, profile.duration_s + CALIBRATION_DT_S / 2, CALIBRATION_DT_S)
    flow = measured_flow_curve(calibration.scale_t_s, calibration.scale_mass_g, density_g_ml, flow_t)
    vpl, thickness = [], []
    for target in task.volume_per_length_ml_cm:
        cell.clear_plate()
        cell.load_bottle(task.liquid, STACKING_FILL_ML)
        motion, t_start, t_stop = stream_motion(flow_t, flow, target, open_mm, profile.t_s, profile.gripper_mm)
        record = cell.squeeze(motion)
        length_mm = float(motion.x_mm[-1])
        if length_mm < MIN_STREAM_MM:
            continue
        widths = cell.measure_widths_mm(motion)
        label = stream_label(record.scale_t_s, record.scale_mass_g, t_start, t_stop, length_mm, widths, density_g_ml)
        vpl.append(label[0])
        thickness.append(label[1])
    if not vpl:
        return None
    return Stacking(volume_per_length_ml_cm=np.array(vpl), thickness_mm=np.array(thickness))


# -- one fresh cell per task, so results do not depend on order ---------------------------
_SEED = 0
_DRIVER = SIM_DRIVER
_WORLD = "reference"
LAB_METHODS = ("density_g_ml", "viscometer_cp")  # what a collecting cell knows beyond ka.cell.Cell


def _init_worker(seed: int, driver: str = SIM_DRIVER, world: str = "reference") -> None:
    global _SEED, _DRIVER, _WORLD
    _SEED, _DRIVER, _WORLD = seed, driver, world


def lab_problem(cell: object, driver: str) -> str | None:
    """Why ``cell`` cannot record a liquid (it lacks a lab measurement), or None."""
    missing = [name for name in LAB_METHODS if not callable(getattr(cell, name, None))]
    if not missing:
        return None
    return (
        f"--cell-driver {driver}: its cell has no {', '.join(missing)}; a collection records each liquid's "
        f"density (g/ml) and viscosity (cP): add {', '.join(f'{m}(liquid)' for m in missing)} to the cell"
    )


def _sim_liquid(cell, name: str, split: str, stacking: Stacking | None = None) -> Liquid:
    return Liquid(
        name=name,
        split=split,
        density_g_ml=cell.density_g_ml(name),
        viscosity_cp=cell.viscometer_cp(name),
        stacking=stacking,
    )


def run_sim_task(task: TrialTask | StackingTask) -> tuple[list[Liquid], list[Trial]]:
    """Collect one task on a fresh cell of the worker's driver (worker entry point)."""
    with build_cell(_DRIVER, SIM_CELL, CellOptions(seed=_SEED, world=_WORLD)) as cell:
        if isinstance(task, TrialTask):
            return [_sim_liquid(cell, task.liquid, task.split)], [collect_trial(cell, task)]
        stacking = collect_stacking(cell, task, cell.density_g_ml(task.liquid))  # type: ignore[attr-defined]
        return [_sim_liquid(cell, task.liquid, task.split, stacking)], []


def _pending(tasks: list[TrialTask | StackingTask], journal: TrialJournal) -> list[TrialTask | StackingTask]:
    done_ids, done_liquids = journal.done_ids(), journal.done_liquids()
    return [t for t in tasks if (t.id not in done_ids if isinstance(t, TrialTask) else t.liquid not in done_liquids)]


@contextlib.contextmanager
def worker_pool(
    jobs: int, seed: int, driver: str = SIM_DRIVER, world: str = "reference"
) -> Iterator[multiprocessing.pool.Pool]:
    """``jobs`` worker processes of simulated cells that ignore SIGINT.

    Ctrl-C sends SIGINT to the whole process group: a worker that took it would print its
    own KeyboardInterrupt traceback. The workers are started while this process ignores
    SIGINT, so they inherit that from their first instruction (an initializer would leave
    their start-up exposed); only this process takes Ctrl-C, and leaving the pool stops them.
    A Ctrl-C during the milliseconds the workers are being started is lost.
    """
    previous = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        pool = multiprocessing.get_context("spawn").Pool(jobs, initializer=_init_worker, initargs=(seed, driver, world))
    finally:
        signal.signal(signal.SIGINT, previous)
    with pool:
        yield pool


@contextlib.contextmanager
def ctrl_c_remembered() -> Iterator[Callable[[], bool]]:
    """While the block runs, Ctrl-C raises KeyboardInterrupt as usual and is remembered too;
    yields ``pressed()``, true once it came.

    Python prints and drops an exception raised inside a finaliser (a ``__del__`` or a
    callback the garbage collector runs), and a Ctrl-C handled there would be lost: a loop
    that checks ``pressed()`` after each step stops at the next one all the same. Where
    SIGINT is not Python's default handler (ignored, as in a shell's background job, or
    the caller's own), or off the main thread, nothing changes and ``pressed()`` stays false.
    """
    came = threading.Event()

    def handler(signum: int, frame: object) -> None:
        came.set()
        raise KeyboardInterrupt

    if threading.current_thread() is not threading.main_thread() or (
        signal.getsignal(signal.SIGINT) is not signal.default_int_handler
    ):
        yield came.is_set
        return
    previous = signal.signal(signal.SIGINT, handler)
    previous_hook = sys.unraisablehook

    def quiet(unraisable: sys.UnraisableHookArgs) -> None:
        # Python would print the dropped KeyboardInterrupt as "Exception ignored in ...",
        # a traceback on the one-line exit; it is remembered, so it is not printed.
        if not isinstance(unraisable.exc_value, KeyboardInterrupt):
            previous_hook(unraisable)

    sys.unraisablehook = quiet
    try:
        yield came.is_set
    finally:
        signal.signal(signal.SIGINT, previous)
        sys.unraisablehook = previous_hook


def _results(
    tasks: list, jobs: int, seed: int, driver: str, world: str = "reference"
) -> Iterator[tuple[list[Liquid], list[Trial]]]:
    if jobs <= 1:
        _init_worker(seed, driver, world)
        for task in tasks:
            yield run_sim_task(task)
        return
    with worker_pool(jobs, seed, driver, world) as pool:
        yield from pool.imap_unordered(run_sim_task, tasks, chunksize=1)


# -- what a journal was collected with, so that a resume cannot mix two collections -------
OPTIONS_FILE = "collect.json"  # in the journal folder, beside its parts
_OPTIONS_FORMAT = "run.collect/1"


def collection_options(args: argparse.Namespace, liquids: Sequence[str]) -> dict[str, object]:
    """The options that decide which tasks run and what they record (not --jobs, --figure
    or --overwrite): the cell ("sim" or the --cell-driver), its world, its seed, --quick and
    the liquids collected, in plan order."""
    cell = "sim" if args.cell_driver is None else args.cell_driver
    return {
        "format": _OPTIONS_FORMAT,
        "cell": cell,
        "world": args.world,
        "seed": args.seed,
        "quick": args.quick,
        "liquids": list(liquids),
    }


# Options a journal recorded before they existed had these values.
_OPTION_DEFAULTS: dict[str, object] = {"world": "reference"}


def _as_flag(name: str, value: object, all_liquids: Sequence[str]) -> str:
    """How an option reads on the command line: ``--seed 7``, ``--quick``, ``--liquids a,b``."""
    if name == "quick":
        return "--quick" if value else "no --quick"
    if name == "liquids":
        names = [str(v) for v in value] if isinstance(value, list) else []
        return "all liquids (no --liquids)" if sorted(names) == sorted(all_liquids) else f"--liquids {','.join(names)}"
    if name == "cell":
        return "--sim" if value == "sim" else f"--cell-driver {value}"
    if name == "world":
        return f"--world {value}" if value != "reference" else "no --world (the reference world)"
    return f"--{name} {value}"


def resume_problem(
    journal: TrialJournal, options: dict[str, object], source: str, all_liquids: Sequence[str]
) -> str | None:
    """Why this command may not add to ``journal``: the first option that differs from
    those the journal was collected with, and the fix; or None. A new journal records
    ``options`` (:data:`OPTIONS_FILE`); one recorded before the options were (no file, but
    trials) is compared by its source text (seed and --quick), then records them."""
    path = Path(journal.path) / OPTIONS_FILE
    if not path.exists():
        if (journal.done_ids() or journal.done_liquids()) and journal.source != source:
            return (
                f"{journal.path} was collected as {journal.source!r}, but this command collects {source!r}; "
                f"run it again with that collection's options to finish it, or choose a new --out"
            )
        atomic_write_json(path, options, indent=1)
        return None
    try:
        recorded = json.loads(path.read_text(encoding="utf-8"))
        if not isinstance(recorded, dict) or recorded.get("format") != _OPTIONS_FORMAT:
            raise ValueError(f"'format' is not {_OPTIONS_FORMAT!r}")
    except (OSError, ValueError) as exc:  # JSONDecodeError included
        return f"{path}: unreadable collection options ({exc}); move the journal folder away to start a new collection"
    for name, value in options.items():
        if recorded.get(name, _OPTION_DEFAULTS.get(name)) != value:
            was = _as_flag(name, recorded.get(name, _OPTION_DEFAULTS.get(name)), all_liquids)
            return (
                f"{journal.path} was collected with {was}, but this command has "
                f"{_as_flag(name, value, all_liquids)}; run it again with {was} to finish that collection, "
                f"or choose a new --out"
            )
    return None


def _positive_int(text: str) -> int:
    """``--jobs``: a whole number >= 1 (argparse reports the message, exit 2)."""
    try:
        value = int(text)
    except ValueError:
        value = 0
    if value < 1:
        raise argparse.ArgumentTypeError(
            f"{text!r} is not a whole number >= 1; give how many cells run at once, e.g. 2"
        )
    return value


def _seed(text: str) -> int:
    """``--seed``: a whole number >= 0 (numpy's seeds are non-negative)."""
    try:
        value = int(text)
    except ValueError:
        value = -1
    if value < 0:
        raise argparse.ArgumentTypeError(f"{text!r} is not a whole number >= 0; give a seed such as 0 or 7")
    return value


def _liquid_names(text: str) -> tuple[str, ...]:
    """``--liquids``: at least one comma-separated name (known names are checked in main)."""
    names = tuple(dict.fromkeys(name.strip() for name in text.split(",") if name.strip()))
    if not names:
        raise argparse.ArgumentTypeError(f"{text!r} names no liquid; give comma-separated names, e.g. ketchup,honey")
    return names


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="python -m run.collect", description=__doc__.splitlines()[0])
    p.add_argument("--sim", action="store_true", help="collect on the simulated cell")
    p.add_argument("--robot", metavar="HOST", help="collect on the real cell at HOST")
    p.add_argument(
        "--cell-driver",
        metavar="MODULE:FACTORY",
        help="collect on the cell this factory builds (docs/cell.md, 'Your own cell'); it also gives "
        "each liquid's density_g_ml and viscometer_cp",
    )
    p.add_argument("--out", type=Path, default=Path("data/bench.h5"), help="dataset to write (ka.dataset/1)")
    p.add_argument("--seed", type=_seed, default=0, help="simulated cell seed (batches and noise), >= 0")
    p.add_argument(
        "--world",
        choices=WORLD_NAMES,
        default="reference",
        help="the simulated cell's physics and shelf of sauces (docs/simulated-cell.md, 'Worlds'; default: reference)",
    )
    p.add_argument(
        "--jobs",
        type=_positive_int,
        default=min(2, multiprocessing.cpu_count()),
        help="simulated cells run in parallel, >= 1 (default: 2)",
    )
    p.add_argument(
        "--quick",
        action="store_true",
        help="a small dataset: 3 fills per train liquid, 2 per test liquid, 6 streams (tests, demos)",
    )
    p.add_argument(
        "--liquids",
        type=_liquid_names,
        default=None,
        help="comma-separated subset of liquids to collect (default: all 25)",
    )
    p.add_argument("--overwrite", action="store_true", help="replace an existing --out file")
    p.add_argument(
        "--figure",
        type=Path,
        default=None,
        help="overview figure (PNG); default: <out without .h5>_overview.png; 'none' to skip",
    )
    return p.parse_args(argv)


def _interrupted(journal: TrialJournal | None) -> int:
    """The one line for Ctrl-C, and its exit status (128 + SIGINT)."""
    if journal is None:
        print("\ninterrupted before any trial was collected; nothing to resume", file=sys.stderr)
    else:
        print(
            f"\ninterrupted: the trials collected so far are kept in {journal.path}; "
            f"run the same command again to resume",
            file=sys.stderr,
        )
    return 130


def main(args: argparse.Namespace) -> int:
    """Collect (or resume) the dataset; 0 done, 2 bad input or a refused resume, 130 Ctrl-C."""
    if args.cell_driver is not None and (args.sim or args.robot):
        print("error: --cell-driver builds the cell itself; leave out --sim and --robot", file=sys.stderr)
        return 2
    if args.robot and not args.sim:
        print(
            "error: collection on the real cell needs the UR5e/WSG50 adapters, which are not "
            "built yet (issue 6); use --sim for the simulated cell",
            file=sys.stderr,
        )
        return 2
    if args.world != "reference" and not args.sim:
        print("error: --world chooses the simulated cell's physics; use it with --sim", file=sys.stderr)
        return 2
    if not args.sim and args.cell_driver is None:
        print("error: choose a cell: --sim (simulated), --robot HOST or --cell-driver MODULE:FACTORY", file=sys.stderr)
        return 2
    if args.out.exists() and not args.overwrite:
        print(f"error: {args.out} exists; pass --overwrite to replace it or choose another --out", file=sys.stderr)
        return 2
    journal: TrialJournal | None = None
    try:
        world = world_by_name(args.world)
        driver = SIM_DRIVER if args.cell_driver is None else args.cell_driver
        try:  # one cell built and checked here, before anything is written; each task gets a fresh one
            with build_cell(driver, SIM_CELL, CellOptions(seed=args.seed, world=args.world)) as cell:
                problem = lab_problem(cell, driver)
                bottle, profile = cell.bottle, cell.squeeze_profile
        except CellDriverError as exc:
            problem = str(exc)
        if problem is not None:
            print(f"error: {problem}", file=sys.stderr)
            return 2
        train = [s.name for s in world.train_sauces]
        test = [s.name for s in world.test_sauces]
        all_liquids = train + test
        if args.liquids:
            unknown = sorted(set(args.liquids) - set(all_liquids))
            if unknown:
                print(
                    f"error: unknown liquid(s) {', '.join(unknown)} in --liquids; known: {', '.join(all_liquids)}",
                    file=sys.stderr,
                )
                return 2
            train = [n for n in train if n in args.liquids]
            test = [n for n in test if n in args.liquids]
        if args.quick:
            tasks = benchmark_tasks(train, test, world.watery, np.linspace(130.0, 500.0, 3), np.array([250.0, 450.0]))
            tasks = [
                dataclasses.replace(t, volume_per_length_ml_cm=t.volume_per_length_ml_cm[::2])
                if isinstance(t, StackingTask)
                else t
                for t in tasks
            ]
        else:
            tasks = benchmark_tasks(train, test, world.watery)
        where = "simulated cell" if args.cell_driver is None else f"cell {args.cell_driver}"
        source = f"{where} seed {args.seed}" + world_suffix(args.world) + (" (quick)" if args.quick else "")
        args.out.parent.mkdir(parents=True, exist_ok=True)
        opened = TrialJournal(args.out, bottle, profile, source)
        problem = resume_problem(opened, collection_options(args, train + test), source, all_liquids)
        if problem is not None:
            print(f"error: {problem}", file=sys.stderr)
            return 2
        journal = opened
        pending = _pending(tasks, journal)
        if len(pending) < len(tasks):
            print(f"resuming: {len(tasks) - len(pending)} of {len(tasks)} tasks already in {journal.path}")
        with (
            ctrl_c_remembered() as pressed,
            tqdm(total=len(tasks), initial=len(tasks) - len(pending), unit="task", desc="collect") as bar,
        ):
            for liquids, trials in _results(pending, args.jobs, args.seed, driver, args.world):
                journal.record(liquids=liquids, trials=trials)
                bar.update(1)
                if pressed():  # its KeyboardInterrupt was dropped in a finaliser
                    raise KeyboardInterrupt
        dataset = journal.finish(overwrite=args.overwrite)
    except KeyboardInterrupt:
        return _interrupted(journal)
    except DatasetError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    n_stack = sum(1 for liq in dataset.liquids.values() if liq.stacking is not None)
    print(f"wrote {args.out}: {len(dataset.trials)} trials, {len(dataset.liquids)} liquids ({n_stack} with stacking)")
    figure = args.figure if args.figure is not None else args.out.with_name(args.out.stem + "_overview.png")
    if str(figure) != "none":
        from ka.plots import overview_figure

        try:
            overview_figure(dataset, figure)
        except KeyboardInterrupt:
            print(f"\ninterrupted: {args.out} is complete; the figure {figure} was not drawn", file=sys.stderr)
            return 130
        print(f"wrote {figure}")
    return 0


if __name__ == "__main__":
    sys.exit(main(parse_args()))
