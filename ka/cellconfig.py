"""The cell configuration: everything about one dispensing cell that the planner, the
safety checks and the hardware adapters need, read from a TOML file
(``data/cells/*.toml``) and validated on load.

Frames. The *plate frame* has its origin at the plate centre on the plate surface, x and
y in the plate plane, z up (mm). Plans (``ka.plan/1``) are in the plate frame. The plate
frame's pose in the robot base frame is ``plate.origin_m`` (m) and ``plate.yaw_deg`` (a
rotation about the base z axis, the plate lying level); the runner converts plate-frame
nozzle positions to TCP poses with it.

Every error is a :class:`ka.config.ConfigError` naming the file, the key and the fix.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
from pathlib import Path
from typing import Any

import numpy as np

from ka.config import DEFAULT_BOTTLE, DEFAULT_SQUEEZE, Bottle, ConfigError, SqueezeProfile

CELLS_DIR = Path(__file__).resolve().parent.parent / "data" / "cells"


@dataclasses.dataclass(frozen=True)
class Plate:
    """The plate the drawing goes on, in the plate frame.

    Attributes:
      shape: "circle" or "rectangle".
      diameter_mm: circle diameter, mm (circle only).
      width_mm, height_mm: rectangle extent along x and y, mm (rectangle only).
      margin_mm: nothing is drawn closer than this to the rim, mm.
      origin_m: plate-frame origin in the robot base frame, m. Shape [3].
      yaw_deg: plate-frame x axis, rotated about base z from base x, degrees.
    """

    shape: str = "circle"
    diameter_mm: float = 270.0
    width_mm: float = 0.0
    height_mm: float = 0.0
    margin_mm: float = 15.0
    origin_m: tuple[float, float, float] = (0.45, 0.0, 0.02)
    yaw_deg: float = 0.0

    def drawable_half_extent_mm(self) -> tuple[float, float]:
        """Half width and half height of the box a drawing is fitted into, mm (for a
        circle: the square inscribed in the drawable disc is NOT used; the drawing's own
        bounding circle is checked by :meth:`contains`)."""
        if self.shape == "circle":
            r = self.diameter_mm / 2.0 - self.margin_mm
            return r, r
        return self.width_mm / 2.0 - self.margin_mm, self.height_mm / 2.0 - self.margin_mm

    def contains(self, x_mm: np.ndarray, y_mm: np.ndarray) -> np.ndarray:
        """Whether each point lies on the plate inside the margin. Shapes as inputs."""
        x, y = np.asarray(x_mm, float), np.asarray(y_mm, float)
        hx, hy = self.drawable_half_extent_mm()
        if self.shape == "circle":
            return np.hypot(x, y) <= hx + 1e-9
        return (np.abs(x) <= hx + 1e-9) & (np.abs(y) <= hy + 1e-9)


@dataclasses.dataclass(frozen=True)
class Limits:
    """Motion, force and workspace limits, checked on the whole plan before any motion.

    Attributes:
      speed_mm_s: largest nozzle speed, mm/s.
      accel_mm_s2: largest nozzle acceleration along the path, mm/s².
      gripper_force_n: grip force limit sent to the gripper, N.
      workspace_min_mm, workspace_max_mm: box the nozzle must stay inside, plate frame, mm.
        Shape [3] each.
    """

    speed_mm_s: float = 250.0
    accel_mm_s2: float = 2000.0
    gripper_force_n: float = 60.0
    workspace_min_mm: tuple[float, float, float] = (-200.0, -200.0, 2.0)
    workspace_max_mm: tuple[float, float, float] = (200.0, 200.0, 150.0)

    def inside(self, x_mm: np.ndarray, y_mm: np.ndarray, z_mm: np.ndarray) -> np.ndarray:
        """Whether each point lies inside the workspace box. Shapes as inputs."""
        lo, hi = self.workspace_min_mm, self.workspace_max_mm
        x, y, z = (np.asarray(a, float) for a in (x_mm, y_mm, z_mm))
        return (x >= lo[0]) & (x <= hi[0]) & (y >= lo[1]) & (y <= hi[1]) & (z >= lo[2]) & (z <= hi[2])


@dataclasses.dataclass(frozen=True)
class Robot:
    """The arm (UR5e through ur_rtde) and where things are.

    Attributes:
      host: controller address ("" on the simulated cell).
      frequency_hz: control-loop rate, Hz (500 on e-series).
      tcp_offset_m_rad: TCP = nozzle tip in the flange frame, [x, y, z, rx, ry, rz] (m, rad).
      payload_kg: bottle + gripper + liquid at full fill, kg.
      payload_cog_m: payload centre of gravity in the flange frame, m. Shape [3].
      home_joints_rad: the dispensing pose above the scale, joint angles, rad. Shape [6].
      explore_joint: index of the joint rotated by the exploration (5 = wrist 3).
      explore_angle_deg, explore_rotation_s, explore_pause_s: the exploration motion.
    """

    host: str = ""
    frequency_hz: float = 500.0
    tcp_offset_m_rad: tuple[float, ...] = (0.0, 0.0, 0.21, 0.0, 0.0, 0.0)
    payload_kg: float = 1.4
    payload_cog_m: tuple[float, float, float] = (0.0, 0.0, 0.09)
    home_joints_rad: tuple[float, ...] = (2.681, -2.010, 2.480, -2.041, -1.571, 2.681)
    explore_joint: int = 5
    explore_angle_deg: float = 90.0
    explore_rotation_s: float = 1.0
    explore_pause_s: float = 10.0


@dataclasses.dataclass(frozen=True)
class Gripper:
    """The Weiss WSG50 (GCL text interface).

    Attributes:
      host, port: the gripper's TCP endpoint (port 1000 for GCL).
      open_mm: separation when released, mm.
      speed_mm_s: finger speed for releases and re-grips, mm/s.
      min_speed_mm_s: slowest finger speed the gripper accepts, mm/s (slower profile
        phases are stepped, see ``run/wsg50.py``).
    """

    host: str = ""
    port: int = 1000
    open_mm: float = 68.0
    speed_mm_s: float = 60.0
    min_speed_mm_s: float = 5.0


@dataclasses.dataclass(frozen=True)
class ForceTorque:
    """The wrist F/T sensor: "ur" (built in, via RTDE) or "nordbo" (NRS-6050 over TCP).

    Attributes:
      source: "ur" or "nordbo".
      host, port: the Nordbo endpoint (port 2001); unused for "ur".
      saturation_nm: torque above which a reading counts as saturated, N·m.
    """

    source: str = "ur"
    host: str = ""
    port: int = 2001
    saturation_nm: float = 10.0


@dataclasses.dataclass(frozen=True)
class CellConfig:
    """One cell. ``name`` is the TOML file's stem.

    Attributes:
      nozzle_height_mm: nozzle height above the plate while drawing, mm.
      travel_height_mm: nozzle height for travel moves between strokes, mm.
      scale_xy_mm: the scale's position beside the plate, plate frame, mm.
    """

    name: str = "sim"
    robot: Robot = Robot()
    gripper: Gripper = Gripper()
    ft: ForceTorque = ForceTorque()
    plate: Plate = Plate()
    limits: Limits = Limits()
    bottle: Bottle = DEFAULT_BOTTLE
    squeeze_profile: SqueezeProfile = DEFAULT_SQUEEZE
    nozzle_height_mm: float = 15.0
    travel_height_mm: float = 40.0
    scale_xy_mm: tuple[float, float] = (-150.0, 0.0)


# -- loading ------------------------------------------------------------------------------


def _number(table: dict, key: str, where: str, default: float, *, positive: bool = False) -> float:
    value = table.get(key, default)
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise ConfigError(f"{where}: '{key}' must be a finite number, got {value!r}")
    if positive and value <= 0:
        raise ConfigError(f"{where}: '{key}' must be positive, got {value}")
    return float(value)


def _vector(table: dict, key: str, where: str, default: tuple, size: int) -> tuple[float, ...]:
    value = table.get(key, default)
    if (
        not isinstance(value, (list, tuple))
        or len(value) != size
        or not all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in value)
    ):
        raise ConfigError(f"{where}: '{key}' must be a list of {size} finite numbers, got {value!r}")
    return tuple(float(v) for v in value)


def _xyz(table: dict, key: str, where: str, default: tuple[float, float, float]) -> tuple[float, float, float]:
    """A vector of 3 finite numbers (:func:`_vector`)."""
    x, y, z = _vector(table, key, where, default, 3)
    return x, y, z


def _xy(table: dict, key: str, where: str, default: tuple[float, float]) -> tuple[float, float]:
    """A vector of 2 finite numbers (:func:`_vector`)."""
    x, y = _vector(table, key, where, default, 2)
    return x, y


def _text(table: dict, key: str, where: str, default: str, choices: tuple[str, ...] = ()) -> str:
    value = table.get(key, default)
    if not isinstance(value, str):
        raise ConfigError(f"{where}: '{key}' must be a string, got {value!r}")
    if choices and value not in choices:
        raise ConfigError(f"{where}: '{key}' must be one of {', '.join(choices)}, got {value!r}")
    return value


def _table(doc: dict, key: str, where: str) -> dict:
    value = doc.get(key, {})
    if not isinstance(value, dict):
        raise ConfigError(f"{where}: [{key}] must be a table")
    return value


def _known(table: dict, allowed: set[str], where: str) -> None:
    unknown = sorted(set(table) - allowed)
    if unknown:
        raise ConfigError(f"{where}: unknown key(s) {', '.join(unknown)}; allowed: {', '.join(sorted(allowed))}")


def _section(doc: dict, key: str, cls: type, where: str, build) -> Any:
    table = _table(doc, key, where)
    _known(table, {f.name for f in dataclasses.fields(cls)}, f"{where} [{key}]")
    return build(table, f"{where} [{key}]", cls())


def _plate(t: dict, w: str, d: Plate) -> Plate:
    plate = Plate(
        shape=_text(t, "shape", w, d.shape, ("circle", "rectangle")),
        diameter_mm=_number(t, "diameter_mm", w, d.diameter_mm, positive=True),
        width_mm=_number(t, "width_mm", w, d.width_mm),
        height_mm=_number(t, "height_mm", w, d.height_mm),
        margin_mm=_number(t, "margin_mm", w, d.margin_mm),
        origin_m=_xyz(t, "origin_m", w, d.origin_m),
        yaw_deg=_number(t, "yaw_deg", w, d.yaw_deg),
    )
    hx, hy = plate.drawable_half_extent_mm()
    if plate.margin_mm < 0 or hx <= 0 or hy <= 0:
        raise ConfigError(
            f"{w}: the margin leaves no drawable area; give a positive size larger than twice 'margin_mm'"
        )
    return plate


def _limits(t: dict, w: str, d: Limits) -> Limits:
    lim = Limits(
        speed_mm_s=_number(t, "speed_mm_s", w, d.speed_mm_s, positive=True),
        accel_mm_s2=_number(t, "accel_mm_s2", w, d.accel_mm_s2, positive=True),
        gripper_force_n=_number(t, "gripper_force_n", w, d.gripper_force_n, positive=True),
        workspace_min_mm=_xyz(t, "workspace_min_mm", w, d.workspace_min_mm),
        workspace_max_mm=_xyz(t, "workspace_max_mm", w, d.workspace_max_mm),
    )
    if any(lo >= hi for lo, hi in zip(lim.workspace_min_mm, lim.workspace_max_mm)):
        raise ConfigError(f"{w}: 'workspace_min_mm' must be below 'workspace_max_mm' on every axis")
    return lim


def _robot(t: dict, w: str, d: Robot) -> Robot:
    joint = t.get("explore_joint", d.explore_joint)
    if isinstance(joint, bool) or not isinstance(joint, int) or not 0 <= joint <= 5:
        raise ConfigError(f"{w}: 'explore_joint' must be a joint index 0..5, got {joint!r}")
    return Robot(
        host=_text(t, "host", w, d.host),
        frequency_hz=_number(t, "frequency_hz", w, d.frequency_hz, positive=True),
        tcp_offset_m_rad=_vector(t, "tcp_offset_m_rad", w, d.tcp_offset_m_rad, 6),
        payload_kg=_number(t, "payload_kg", w, d.payload_kg, positive=True),
        payload_cog_m=_xyz(t, "payload_cog_m", w, d.payload_cog_m),
        home_joints_rad=_vector(t, "home_joints_rad", w, d.home_joints_rad, 6),
        explore_joint=joint,
        explore_angle_deg=_number(t, "explore_angle_deg", w, d.explore_angle_deg, positive=True),
        explore_rotation_s=_number(t, "explore_rotation_s", w, d.explore_rotation_s, positive=True),
        explore_pause_s=_number(t, "explore_pause_s", w, d.explore_pause_s, positive=True),
    )


def _port(t: dict, w: str, default: int) -> int:
    port = t.get("port", default)
    if isinstance(port, bool) or not isinstance(port, int) or not 0 < port < 65536:
        raise ConfigError(f"{w}: 'port' must be a TCP port 1..65535, got {port!r}")
    return port


def _gripper(t: dict, w: str, d: Gripper) -> Gripper:
    return Gripper(
        host=_text(t, "host", w, d.host),
        port=_port(t, w, d.port),
        open_mm=_number(t, "open_mm", w, d.open_mm, positive=True),
        speed_mm_s=_number(t, "speed_mm_s", w, d.speed_mm_s, positive=True),
        min_speed_mm_s=_number(t, "min_speed_mm_s", w, d.min_speed_mm_s, positive=True),
    )


def _ft(t: dict, w: str, d: ForceTorque) -> ForceTorque:
    return ForceTorque(
        source=_text(t, "source", w, d.source, ("ur", "nordbo")),
        host=_text(t, "host", w, d.host),
        port=_port(t, w, d.port),
        saturation_nm=_number(t, "saturation_nm", w, d.saturation_nm, positive=True),
    )


_TOP_KEYS = {
    "name",
    "robot",
    "gripper",
    "ft",
    "plate",
    "limits",
    "bottle",
    "squeeze_profile",
    "nozzle_height_mm",
    "travel_height_mm",
    "scale_xy_mm",
}


def cell_config_from_dict(doc: dict, where: str = "cell config", name: str = "cell") -> CellConfig:
    """A validated :class:`CellConfig` from a parsed TOML document (missing keys take the
    simulated cell's defaults)."""
    _known(doc, _TOP_KEYS - {"name"}, where)
    d = CellConfig()
    bottle = Bottle.from_dict(_table(doc, "bottle", where), f"{where} [bottle]") if "bottle" in doc else d.bottle
    profile = (
        SqueezeProfile.from_dict(_table(doc, "squeeze_profile", where), f"{where} [squeeze_profile]")
        if "squeeze_profile" in doc
        else d.squeeze_profile
    )
    cfg = CellConfig(
        name=name,
        robot=_section(doc, "robot", Robot, where, _robot),
        gripper=_section(doc, "gripper", Gripper, where, _gripper),
        ft=_section(doc, "ft", ForceTorque, where, _ft),
        plate=_section(doc, "plate", Plate, where, _plate),
        limits=_section(doc, "limits", Limits, where, _limits),
        bottle=bottle,
        squeeze_profile=profile,
        nozzle_height_mm=_number(doc, "nozzle_height_mm", where, d.nozzle_height_mm, positive=True),
        travel_height_mm=_number(doc, "travel_height_mm", where, d.travel_height_mm, positive=True),
        scale_xy_mm=_xy(doc, "scale_xy_mm", where, d.scale_xy_mm),
    )
    if cfg.travel_height_mm <= cfg.nozzle_height_mm:
        raise ConfigError(
            f"{where}: 'travel_height_mm' ({cfg.travel_height_mm}) must be above "
            f"'nozzle_height_mm' ({cfg.nozzle_height_mm})"
        )
    lo, hi = cfg.limits.workspace_min_mm, cfg.limits.workspace_max_mm
    for key, z in (("nozzle_height_mm", cfg.nozzle_height_mm), ("travel_height_mm", cfg.travel_height_mm)):
        if not lo[2] <= z <= hi[2]:
            raise ConfigError(
                f"{where}: '{key}' = {z} mm is outside the workspace z range {lo[2]}..{hi[2]} mm; change one of them"
            )
    if cfg.gripper.open_mm <= max(cfg.squeeze_profile.gripper_mm):
        raise ConfigError(
            f"{where}: [gripper] 'open_mm' must be wider than the squeeze profile's widest "
            f"separation {max(cfg.squeeze_profile.gripper_mm)} mm"
        )
    return cfg


def load_cell_config(path: str | Path) -> CellConfig:
    """Read and validate a cell TOML file; a bare name (``sim``) means ``data/cells/<name>.toml``."""
    path = Path(path)
    if path.suffix != ".toml" and not path.is_file():
        path = CELLS_DIR / f"{path}.toml"
    try:
        doc = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise ConfigError(
            f"{path}: no such cell config; pass a TOML file or one of "
            f"{', '.join(sorted(p.stem for p in CELLS_DIR.glob('*.toml')))}"
        ) from None
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as exc:
        raise ConfigError(f"{path}: not readable TOML ({exc}); fix the file") from None
    return cell_config_from_dict(doc, str(path), path.stem)


SIM_CELL = CellConfig()
