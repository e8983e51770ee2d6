"""Safety checks on a whole plan, before anything moves.

The robot never moves on a plan that has not passed :func:`check_plan`: every sample of
every stroke and travel move inside the cell's workspace box, strokes on the plate, the
nozzle speed and acceleration within the cell's limits, finger commands within the squeeze
profile's range (never closer than the profile's tightest separation, never wider than
open), the grip force limit within what the gripper can apply, and every pose reachable by
the arm's inverse kinematics.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from ka.cellconfig import CellConfig
from ka.paths import sampled_acceleration_mm_s2
from ka.plan import Plan

# Weiss WSG50 datasheet: grip force 5–80 N.
WSG50_MAX_FORCE_N = 80.0
# Numerical slack on the limits: the planner clips to the limit exactly, and finite
# differences of a 100 Hz plan carry rounding of ~1e-9 relative.
LIMIT_SLACK = 1.0 + 1e-6
# A pose check: plate-frame nozzle positions (mm, shape [P] each) -> reachable mask [P].
Reachable = Callable[[np.ndarray, np.ndarray, np.ndarray], np.ndarray]


class SafetyError(RuntimeError):
    """A plan that must not be executed; the message lists every problem found."""


def _first(mask: np.ndarray, t_s: np.ndarray | None = None) -> str:
    i = int(np.argmax(mask))
    return f"sample {i}" + (f" (t = {t_s[i]:.2f} s)" if t_s is not None else "")


def _check_points(
    name: str,
    x: np.ndarray,
    y: np.ndarray,
    z: np.ndarray,
    cfg: CellConfig,
    reachable: Reachable | None,
    t_s: np.ndarray | None = None,
) -> list[str]:
    problems = []
    if not (np.all(np.isfinite(x)) and np.all(np.isfinite(y)) and np.all(np.isfinite(z))):
        return [f"{name}: non-finite positions"]
    outside = ~cfg.limits.inside(x, y, z)
    if outside.any():
        problems.append(
            f"{name}: {int(outside.sum())} samples outside the workspace box "
            f"{cfg.limits.workspace_min_mm}..{cfg.limits.workspace_max_mm} mm, first at "
            f"{_first(outside, t_s)}: ({x[outside][0]:.1f}, {y[outside][0]:.1f}, {z[outside][0]:.1f}) mm"
        )
    if reachable is not None:
        unreachable = ~np.asarray(reachable(x, y, z), bool)
        if unreachable.any():
            problems.append(
                f"{name}: {int(unreachable.sum())} poses not reachable by the arm, first at "
                f"{_first(unreachable, t_s)}: ({x[unreachable][0]:.1f}, {y[unreachable][0]:.1f}, "
                f"{z[unreachable][0]:.1f}) mm"
            )
    return problems


def _kinematic_limits(
    name: str, t: np.ndarray, x: np.ndarray, y: np.ndarray, z: np.ndarray, cfg: CellConfig
) -> list[str]:
    """Speed and acceleration from the sampled positions themselves (not the plan's own
    speed column, which could disagree with the path)."""
    if np.any(np.diff(t) <= 0):
        return [f"{name}: t_s does not increase strictly"]
    pos = np.stack([x, y, z], axis=1)
    speed = np.linalg.norm(np.diff(pos, axis=0), axis=1) / np.diff(t)
    problems = []
    vmax = cfg.limits.speed_mm_s * LIMIT_SLACK
    if np.any(speed > vmax):
        problems.append(
            f"{name}: nozzle speed {speed.max():.0f} mm/s exceeds the cell's limit {cfg.limits.speed_mm_s:.0f} mm/s"
        )
    # The same reading of the sampled positions as the planner's corner limit; a 100 Hz plan
    # differentiated twice: allow one sample's rounding at the corners.
    accel = sampled_acceleration_mm_s2(t, pos)
    if np.any(accel > cfg.limits.accel_mm_s2 * 1.05):
        problems.append(
            f"{name}: nozzle acceleration {accel.max():.0f} mm/s² exceeds the cell's limit "
            f"{cfg.limits.accel_mm_s2:.0f} mm/s²"
        )
    return problems


def _gripper_limits(name: str, gripper_mm: np.ndarray, cfg: CellConfig) -> list[str]:
    closest = min(cfg.squeeze_profile.gripper_mm)
    if not np.all(np.isfinite(gripper_mm)):
        return [f"{name}: non-finite gripper commands"]
    problems = []
    if gripper_mm.min() < closest - 1e-6:
        problems.append(
            f"{name}: gripper closes to {gripper_mm.min():.2f} mm, tighter than the squeeze "
            f"profile's {closest:.2f} mm (it would crush the bottle)"
        )
    if gripper_mm.max() > cfg.gripper.open_mm + 1e-6:
        problems.append(
            f"{name}: gripper opens to {gripper_mm.max():.2f} mm, wider than open ({cfg.gripper.open_mm:.2f} mm)"
        )
    return problems


def check_plan(plan: Plan, cfg: CellConfig, reachable: Reachable | None = None) -> list[str]:
    """Every problem that makes ``plan`` unsafe on the cell ``cfg``; empty when it is safe.

    Args:
      plan: the whole plan (all strokes and travel moves).
      cfg: the cell: workspace, plate, limits, gripper, squeeze profile.
      reachable: the arm's IK check on plate-frame positions (``run.kinematics``); None
        skips it (only for plans that are not executed).
    """
    problems: list[str] = []
    if not plan.strokes:
        problems.append("the plan has no strokes")
    if cfg.limits.gripper_force_n > WSG50_MAX_FORCE_N:
        problems.append(
            f"grip force limit {cfg.limits.gripper_force_n:.0f} N exceeds the WSG50's "
            f"{WSG50_MAX_FORCE_N:.0f} N; lower [limits] gripper_force_n"
        )
    for i, s in enumerate(plan.strokes):
        name = f"stroke {i} ({s.sauce})"
        t, x, y, z = (np.asarray(a, float) for a in (s.t_s, s.x_mm, s.y_mm, s.z_mm))
        problems += _check_points(name, x, y, z, cfg, reachable, t)
        off_plate = ~cfg.plate.contains(x, y)
        if off_plate.any():
            problems.append(
                f"{name}: {int(off_plate.sum())} samples off the plate (margin "
                f"{cfg.plate.margin_mm:.0f} mm), first at {_first(off_plate, t)}"
            )
        problems += _kinematic_limits(name, t, x, y, z, cfg)
        problems += _gripper_limits(name, np.asarray(s.gripper_mm, float), cfg)
    for j, tr in enumerate(plan.travel):
        x, y, z = (np.asarray(a, float) for a in (tr.x_mm, tr.y_mm, tr.z_mm))
        problems += _check_points(f"travel {j} (after stroke {tr.after_stroke})", x, y, z, cfg, reachable)
    return problems


def require_safe(plan: Plan, cfg: CellConfig, reachable: Reachable | None = None) -> None:
    """Raise :class:`SafetyError` naming every problem unless ``plan`` is safe on ``cfg``."""
    problems = check_plan(plan, cfg, reachable)
    if problems:
        more = f" (and {len(problems) - 3} more)" if len(problems) > 3 else ""
        raise SafetyError("plan refused by the safety checks: " + "; ".join(problems[:3]) + more)
