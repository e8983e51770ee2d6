"""``python -m run.draw``: explore a bottle, predict the sauce, plan the drawing, check it,
preview it and draw it — on the simulated cell (``--sim``), on the real one
(``--robot HOST``), or only plan it from a recorded exploration (``--plan-only``).

Examples::

    python -m run.draw --sim --drawing data/drawings/heart.svg --yes
    python -m run.draw --sim --line-mm 100 --width-mm 10 --sauces maple_syrup --yes
    python -m run.draw --model MODEL_DIR --explore-from data/bench.h5:t00420 \\
        --line-mm 100 --width-mm 10 --plan-only --out plan.json
    python -m run.draw --robot 192.168.1.10 --cell data/cells/ur5e_example.toml \\
        --drawing data/drawings/heart.svg --sauces ketchup

Exit status: 0 done, 2 bad input (nothing moved, nothing written), 3 aborted by a fault or
Ctrl-C (arm stopped, fingers open, record saved), 4 refused by a check or not confirmed.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import sys
from collections.abc import Iterator, Sequence
from pathlib import Path

from ka.cell import CellFault
from ka.cellconfig import CellConfig, load_cell_config
from ka.config import ConfigError
from ka.dataset import DatasetError, load_dataset
from ka.drawing import DrawingError, load_drawing, order_strokes, place_on_plate
from ka.planner import PlanError, read_plan, write_plan
from run import runner
from run.record import RUNS_DIR, RecordError, RunRecord
from run.safety import SafetyError, require_safe

DEFAULT_MODEL = Path(__file__).resolve().parent.parent / "data" / "models" / "greybox-sim"
DEFAULT_SIM_SAUCE = "chocolate_syrup"  # a test sauce: the shipped model has never seen it


class UsageError(ValueError):
    """Bad command-line input (exit status 2)."""


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(
        prog="python -m run.draw",
        description=__doc__.splitlines()[0],
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="\n".join(__doc__.splitlines()[2:]),
    )
    where = p.add_mutually_exclusive_group()
    where.add_argument("--sim", action="store_true", help="run on the simulated cell")
    where.add_argument("--robot", metavar="HOST", help="run on the real cell at this UR controller address")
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
        help="cell config: a TOML file or a name under data/cells/ (default: sim; ur5e_example with --robot)",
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
        help="squeeze once over the scale after exploring: the run record then holds a complete ka.dataset/1 trial",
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
    sim.add_argument("--seed", type=int, default=0, help="simulated cell seed")
    sim.add_argument(
        "--realtime",
        action="store_true",
        help="pace the 500 Hz loop in real time, like the robot's (default: step it as fast as the CPU allows)",
    )
    sim.add_argument(
        "--inject-fault",
        metavar="KIND[@CYCLE:SECONDS]",
        help="inject a fault (protective-stop, "
        "arm-lost, gripper-lost, gripper-error, ft-dropout, ft-nan, ft-saturation, slip, interrupt)",
    )
    return p.parse_args(argv)


# -- argument checks (all before anything connects or moves) -----------------------------------


def parse_sauces(text: str | None, default: str | None) -> tuple[tuple[str, ...], dict[str, str] | None]:
    """``--sauces`` as (sauce names in bottle order, colour → sauce or None)."""
    if not text:
        if default is None:
            raise UsageError("say which sauce is in the bottle with --sauces NAME")
        return (default,), None
    items = [item.strip() for item in text.split(",") if item.strip()]
    if all("=" in item for item in items):
        mapping = {c.strip().lower(): s.strip() for c, s in (item.split("=", 1) for item in items)}
        return tuple(dict.fromkeys(mapping.values())), mapping
    if any("=" in item for item in items):
        raise UsageError("--sauces: give either names ('a,b') or COLOUR=SAUCE pairs, not a mix")
    return tuple(dict.fromkeys(items)), None


def parse_offset(text: str | None) -> tuple[float, float] | None:
    if text is None:
        return None
    try:
        x, y = (float(v) for v in text.split(","))
    except ValueError:
        raise UsageError(f"--offset-mm {text!r}: write X,Y in mm, e.g. --offset-mm 10,-5") from None
    return x, y


def check_what(args: argparse.Namespace) -> None:
    if args.drawing is None and args.line_mm is None and args.resume is None:
        raise UsageError("say what to draw: --drawing FILE, or --line-mm L --width-mm W")
    if args.line_mm is not None and (args.width_mm is None or args.line_mm <= 0):
        raise UsageError("--line-mm needs a positive length and --width-mm W")
    if args.width_mm is not None and args.width_mm <= 0:
        raise UsageError(f"--width-mm {args.width_mm}: give a positive width in mm")


def load_request_drawing(
    args: argparse.Namespace, cfg: CellConfig, sauces: tuple[str, ...], colours: dict[str, str] | None
):
    """The drawing file, loaded, placed on the plate and ordered — before anything moves."""
    if args.drawing is None:
        return None
    drawing = load_drawing(
        args.drawing,
        colour_to_sauce=colours,
        default_sauce=sauces[0] if colours is None and len(sauces) == 1 else None,
        width_mm=args.width_mm,
    )
    placed = place_on_plate(drawing, cfg.plate, scale=args.scale, offset_mm=parse_offset(args.offset_mm))
    return order_strokes(placed)


def make_request(args: argparse.Namespace, cfg: CellConfig, default_sauce: str | None) -> runner.DrawRequest:
    check_what(args)
    sauces, colours = parse_sauces(args.sauces, default_sauce)
    if colours is None and len(sauces) > 1 and args.drawing is not None and args.drawing.suffix.lower() == ".svg":
        raise UsageError("several sauces with an SVG: map its stroke colours, e.g. --sauces '#b3261e=sriracha,...'")
    if args.line_mm is not None and len(sauces) != 1:
        raise UsageError("a straight line is drawn with one sauce; give one name in --sauces")
    drawing = load_request_drawing(args, cfg, sauces, colours)
    return runner.DrawRequest(
        sauces=sauces,
        drawing=drawing,
        line_mm=args.line_mm,
        width_mm=args.width_mm,
        fill_ml=args.fill_ml,
        dry_run=args.dry_run,
        allow_unseen=args.allow_unseen,
        allow_extrapolation=args.allow_extrapolation,
        calibrate=args.calibrate,
    )


def load_checked_model(args: argparse.Namespace, cfg: CellConfig):
    from fit.model import load_model

    model = load_model(args.model)
    model.check_cell(cfg.bottle, cfg.squeeze_profile, args.allow_mismatch)
    if not model.from_exploration:
        raise UsageError(
            f"{args.model}: a {model.config.get('method')} model cannot predict from an "
            f"exploration alone; use a greybox or paper-mlp model"
        )
    return model


# -- plan only ------------------------------------------------------------------------------------


def plan_only(args: argparse.Namespace, cfg: CellConfig) -> int:
    if args.out is None or args.explore_from is None:
        raise UsageError("--plan-only needs --explore-from DATA.h5:TRIAL_ID and --out PLAN.json")
    if args.out.exists() and not args.overwrite:
        raise UsageError(f"{args.out} exists; pass --overwrite to replace it or choose another --out")
    path, _, trial_id = args.explore_from.rpartition(":")
    if not path or not trial_id:
        raise UsageError(f"--explore-from {args.explore_from!r}: write DATA.h5:TRIAL_ID, e.g. data/bench.h5:t00420")
    ds = load_dataset(path)
    if trial_id not in ds.trials:
        raise UsageError(
            f"{path}: no trial {trial_id!r}; the file has {len(ds.trials)} trials ({next(iter(ds.trials), 'none')} …)"
        )
    trial = ds.trials[trial_id]
    model = load_checked_model(args, cfg)
    model.check_cell(ds.bottle, ds.squeeze_profile, args.allow_mismatch)
    request = make_request(args, cfg, trial.liquid)
    sauce = request.sauces[0]
    explored = {sauce: runner.predicted_sauce(model, sauce, trial.explore, trial.total_mass_g)}
    plan = runner.build_plan(request, explored, cfg, model)
    require_safe(plan, cfg, arm_reachable(cfg))
    from ka.preview import write_preview

    preview = args.out.with_suffix(".png")
    speed = args.out.with_name(args.out.stem + "_speed.png")
    write_preview(plan, cfg, preview, speed_plot_path=speed)
    write_plan(plan, args.out, overwrite=args.overwrite)
    for line in runner.summary_lines(explored, plan):
        print(line)
    print(f"wrote {args.out} ({len(plan.strokes)} cycle(s)) and the preview {preview}")
    return runner.EXIT_OK


# -- on a cell -------------------------------------------------------------------------------------


@contextlib.contextmanager
def sim_cell(
    args: argparse.Namespace, cfg: CellConfig, colours: dict[str, str] | None = None
) -> Iterator[tuple[object, runner.Hooks]]:
    from sim.cell import SimCell
    from sim.loop import Faults, PeriodicLoop
    from sim.render import write_plate_image

    try:
        faults = Faults.parse(args.inject_fault) if args.inject_fault else None
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    loop = PeriodicLoop(cfg.robot.frequency_hz, realtime=args.realtime)
    cell = SimCell(
        seed=args.seed,
        bottle=cfg.bottle,
        squeeze_profile=cfg.squeeze_profile,
        loop=loop,
        faults=faults,
        ft_saturation_nm=cfg.ft.saturation_nm,
    )

    def after(record: RunRecord) -> None:
        write_plate_image(cell, cfg, record.path / "plate.png", colours=colours)

    yield (
        cell,
        runner.Hooks(
            confirm=ask,
            reachable=arm_reachable(cfg),
            after_drawing=after,
            loop_stats=loop.stats,
            true_density_g_ml=cell.density_g_ml,
        ),
    )


@contextlib.contextmanager
def robot_cell(args: argparse.Namespace, cfg: CellConfig) -> Iterator[tuple[object, runner.Hooks]]:
    from run.robot_cell import ConsoleOperator, connect_robot_cell

    with connect_robot_cell(cfg, operator=ConsoleOperator()) as cell:
        yield cell, runner.Hooks(confirm=ask, reachable=arm_reachable(cfg))


def arm_reachable(cfg: CellConfig):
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


def on_cell(args: argparse.Namespace, cfg: CellConfig) -> int:
    if args.robot:
        cfg = dataclasses.replace(cfg, robot=dataclasses.replace(cfg.robot, host=args.robot))
    if args.inject_fault and not args.sim:
        raise UsageError("--inject-fault is for the simulated cell (--sim)")
    model = load_checked_model(args, cfg)
    resume_plan = None
    if args.resume is not None:
        record = RunRecord.open(args.resume)
        resume_plan = read_plan(record.path / "plan.json")
        request = runner.DrawRequest(
            sauces=tuple(dict.fromkeys(s.sauce for s in resume_plan.strokes)), dry_run=args.dry_run
        )
    else:
        request = make_request(args, cfg, DEFAULT_SIM_SAUCE if args.sim else None)
        record = RunRecord.create(args.runs_dir)
        record.write_json("request.json", {"argv": sys.argv[1:], "cell": dataclasses.asdict(cfg)})
    opened = sim_cell(args, cfg, sauce_colours(request.drawing)) if args.sim else robot_cell(args, cfg)
    try:
        return _run_on(opened, args, cfg, model, request, record, resume_plan)
    except CellFault as exc:
        # Connecting (or shutting down) failed: nothing ran; say so in the record too.
        record.log(f"connection failed: {exc}")
        record.write_outcome("aborted", f"{type(exc).__name__}: {exc}", cycles_done=record.cycles_done())
        print(f"error: {exc}", file=sys.stderr)
        return runner.EXIT_ABORTED


def _run_on(
    opened,
    args: argparse.Namespace,
    cfg: CellConfig,
    model,
    request: runner.DrawRequest,
    record: RunRecord,
    resume_plan,
) -> int:
    with opened as (cell, hooks):
        if args.yes:
            hooks.confirm = lambda lines: True
        if resume_plan is not None and args.sim:
            for sauce in request.sauces:  # a fresh simulated cell: put the bottles back
                cell.load_bottle(sauce, _resume_fill(resume_plan, record, sauce, args.fill_ml))
        return runner.execute(cell, cfg, model, request, record, hooks, resume_plan=resume_plan)


def sauce_colours(drawing) -> dict[str, str]:
    """Each sauce's stroke colour in the drawing (SVG), for the plate picture."""
    if drawing is None:
        return {}
    return {s.sauce: s.colour for s in drawing.strokes if s.sauce is not None and s.colour is not None}


def _resume_fill(plan, record: RunRecord, sauce: str, default_ml: float) -> float:
    """The estimated fill of ``sauce``'s bottle at its next unfinished cycle."""
    done = set(record.cycles_done())
    for i, s in enumerate(plan.strokes):
        if s.sauce == sauce and i not in done and s.fill_before_ml is not None:
            return float(s.fill_before_ml)
    return default_ml


def main(args: argparse.Namespace) -> int:
    from fit.model import ModelError

    try:
        cfg = load_cell_config(args.cell or ("ur5e_example" if args.robot else "sim"))
        if args.plan_only:
            return plan_only(args, cfg)
        if not (args.sim or args.robot):
            raise UsageError("choose where to run: --sim, --robot HOST, or --plan-only")
        return on_cell(args, cfg)
    except (UsageError, ConfigError, DatasetError, ModelError, PlanError, DrawingError, RecordError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return runner.EXIT_BAD_INPUT
    except SafetyError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return runner.EXIT_REFUSED


if __name__ == "__main__":
    sys.exit(main(parse_args()))
