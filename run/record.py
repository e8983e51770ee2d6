"""The run record: ``runs/<timestamp>/``, written as the run goes.

Everything a person needs to understand, reproduce or resume a drawing run, each file
written atomically the moment it exists, so an abort keeps everything up to the abort:

- ``request.json``: the command line and the cell config (as JSON);
- ``events.log``: one line per step, flushed as written;
- ``exploration_<sauce>.npz``: each exploration (t_s, angle_rad, torque_nm, total_mass_g;
  with ``--calibrate`` also ``exploration_<sauce>_after_calibration.npz``);
  ``trial_<sauce>.h5`` when the run squeezed once over the scale (``--calibrate``): a
  complete ``ka.dataset/1`` trial that can be appended to a training set;
  ``test_line_<sauce>.npz``, ``test_line_<sauce>.json`` (its label, the factor) and
  ``test_line_<sauce>_plan.json`` with ``--test-line``;
- ``predictions.json``: ``ka.predictions/1`` for every explored sauce;
- ``plan.json`` (``ka.plan/1``), ``preview.png``, ``preview_speed.png``;
- ``cycles/cycle_NNN.npz``: per squeeze cycle the commanded poses and fingers and the
  measured finger position and wrist force;
- ``progress.json``: the cycles finished so far (what ``--resume`` continues from);
- ``outcome.json``: status (completed / aborted / refused), the one-line reason, loop
  statistics, and ``plate.png`` (simulated cell: the plate after drawing).

A run folder is never overwritten: a new run gets a new folder.
"""

from __future__ import annotations

import datetime as dt
import json
import os
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from ka.cell import Motion
from ka.dataset_records import Exploration, Squeeze
from ka.files import atomic_write, atomic_write_json

RUNS_DIR = Path("runs")
# Exit statuses of python -m run.draw: done; bad input (nothing moved, nothing drawn); aborted
# by a fault or Ctrl-C (arm stopped, fingers open, record saved); refused by a check.
EXIT_OK, EXIT_BAD_INPUT, EXIT_ABORTED, EXIT_REFUSED = 0, 2, 3, 4


class RecordError(RuntimeError):
    """A run folder that cannot be created, read or resumed."""


def _command_arrays(motion: Motion) -> dict[str, npt.ArrayLike]:
    """A cycle's commanded path (and fingers, where commanded) as the record's arrays."""
    arrays: dict[str, npt.ArrayLike] = dict(
        command_t_s=motion.t_s, command_x_mm=motion.x_mm, command_y_mm=motion.y_mm, command_z_mm=motion.z_mm
    )
    if motion.gripper_mm is not None:
        arrays["command_gripper_mm"] = motion.gripper_mm
    return arrays


class RunRecord:
    """One run's folder. Use :meth:`create` for a new run, :meth:`open` to resume one."""

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        (self.path / "cycles").mkdir(parents=True, exist_ok=True)

    @classmethod
    def create(cls, root: Path = RUNS_DIR, now: dt.datetime | None = None) -> RunRecord:
        """A fresh folder ``root/<YYYYmmdd-HHMMSS>[-k]`` (created exclusively)."""
        stamp = (now or dt.datetime.now()).strftime("%Y%m%d-%H%M%S")
        root.mkdir(parents=True, exist_ok=True)
        for k in range(1000):
            path = root / (stamp if k == 0 else f"{stamp}-{k}")
            try:
                path.mkdir()
            except FileExistsError:
                continue
            return cls(path)
        raise RecordError(f"{root}: cannot create a new run folder for {stamp}; clean up {root}")

    @classmethod
    def open(cls, path: Path) -> RunRecord:
        """An existing run folder, to resume it."""
        path = Path(path)
        if not (path / "plan.json").is_file() or not (path / "request.json").is_file():
            raise RecordError(
                f"{path}: not a run folder with a plan (request.json and plan.json); "
                f"pass a folder under runs/ written by python -m run.draw"
            )
        return cls(path)

    # -- writing ---------------------------------------------------------------------------
    def log(self, line: str) -> None:
        """Append one timestamped line to ``events.log`` (flushed, fsynced)."""
        stamp = dt.datetime.now().isoformat(timespec="milliseconds")
        with open(self.path / "events.log", "a") as fh:
            fh.write(f"{stamp} {line}\n")
            fh.flush()
            os.fsync(fh.fileno())

    def write_json(self, name: str, doc: Any) -> Path:
        atomic_write_json(self.path / name, doc, indent=1)
        return self.path / name

    def read_json(self, name: str) -> Any:
        try:
            return json.loads((self.path / name).read_text())
        except (OSError, json.JSONDecodeError) as exc:
            raise RecordError(f"{self.path / name}: unreadable ({exc})") from None

    def _write_npz(self, name: str, **arrays: npt.ArrayLike) -> Path:
        path = self.path / name
        named: dict[str, Any] = dict(arrays)  # (numpy's stub reads any keyword as its allow_pickle)

        def write(tmp: str) -> None:
            with open(tmp, "wb") as fh:
                np.savez_compressed(fh, **named)

        atomic_write(path, write)
        return path

    def write_exploration(self, name: str, explore: Exploration, total_mass_g: float) -> Path:
        """``exploration_<name>.npz``; a name already recorded is refused (never overwritten)."""
        if (self.path / f"exploration_{name}.npz").exists():
            raise RecordError(
                f"{self.path}: exploration_{name}.npz is already recorded; explorations are never overwritten"
            )
        return self._write_npz(
            f"exploration_{name}.npz",
            t_s=explore.t_s,
            angle_rad=explore.angle_rad,
            torque_nm=explore.torque_nm,
            total_mass_g=np.float64(total_mass_g),
        )

    def write_cycle(self, index: int, motion: Motion, squeeze: Squeeze | None) -> Path:
        """Commanded path and fingers of cycle ``index``, and what was measured (None when
        the cycle was cut short before a record came back)."""
        arrays = _command_arrays(motion)
        if squeeze is not None:
            arrays.update(t_s=squeeze.t_s, gripper_mm=squeeze.gripper_mm, wrist_force_n=squeeze.wrist_force_n)
        return self._write_npz(f"cycles/cycle_{index:03d}.npz", **arrays)

    def write_test_line(self, sauce: str, motion: Motion, squeeze: Squeeze, widths_mm: npt.ArrayLike) -> Path:
        """``test_line_<sauce>.npz``: a calibration's test line (``ka.testline``), its
        commanded path and fingers, the cycle's measured fingers, wrist force and scale, and
        the widths read along it (mm, one per mm of path); never overwritten."""
        name = f"test_line_{sauce}.npz"
        if (self.path / name).exists():
            raise RecordError(f"{self.path}: {name} is already recorded; records are never overwritten")
        return self._write_npz(
            name,
            **_command_arrays(motion),
            t_s=squeeze.t_s,
            gripper_mm=squeeze.gripper_mm,
            wrist_force_n=squeeze.wrist_force_n,
            scale_t_s=squeeze.scale_t_s,
            scale_mass_g=squeeze.scale_mass_g,
            widths_mm=widths_mm,
        )

    def mark_cycle_done(self, index: int) -> None:
        done = sorted(set(self.cycles_done()) | {index})
        self.write_json("progress.json", {"cycles_done": done})

    def cycles_done(self) -> list[int]:
        if not (self.path / "progress.json").is_file():
            return []
        return [int(i) for i in self.read_json("progress.json").get("cycles_done", [])]

    def write_outcome(self, status: str, reason: str, **extra: Any) -> Path:
        return self.write_json("outcome.json", {"status": status, "reason": reason, **extra})
