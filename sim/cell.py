"""The simulated cell: the ``ka.cell.Cell`` protocol over the simulated physics.

Seeded and deterministic: every bottle load draws its noise from a seed sequence built
from the cell seed, the liquid, the fill and how often that pair was loaded, so a trial
comes out the same whatever order (or process) collects it. Each liquid gets one batch
per cell seed (batch-to-batch variation of yield stress and consistency, ``batch_cv``),
and each load a small temperature change.
"""

from __future__ import annotations

import dataclasses
import math
import zlib

import numpy as np

from ka.cell import Motion, Weighing
from ka.config import DEFAULT_BOTTLE, DEFAULT_SQUEEZE, Bottle, SqueezeProfile
from ka.dataset_records import Exploration, Squeeze
from sim.deposit import BeadLiquid, Stroke
from sim.explore import LiquidState
from sim.liquids import SauceRheology
from sim.loop import Faults, PeriodicLoop
from sim.squeeze import FlowLiquid
from sim.world import REFERENCE, World, sauce_in

G_M_S2 = 9.81
# Temperature sensitivity of consistency, 1/K: an Arrhenius slope typical of sugar
# syrups and sauces near 20 °C (estimated; honey is ~0.1/K, water 0.02/K).
K_PER_KELVIN = 0.04
LABEL_DELAY_S = 30.0  # an operator reads the widths this long after the stroke
# A bottle slipping in the fingers (the "slip" fault): it slides about 1 cm down before the
# fingers catch it again within a few loop periods (estimated).
SLIP_DROP_M = 0.01
SLIP_CATCH_S = 0.02
# The faults that corrupt the exploration's torque record instead of being raised.
SIGNAL_FAULTS = ("ft-nan", "ft-saturation", "slip")
# The wrist F/T weighing a bottle at rest (weigh_at_rest): white noise of one 500 Hz force
# reading, the arm's ringing after a motion (decaying, at its first mode) seen through a
# settle time, and the sensor's bias drifting as a random walk between two weighings (a
# thermal drift of ~0.005 N per squeeze cycle). Newtons; the masses follow at g = 9.81.
FT_RATE_HZ = 500.0
FT_FORCE_NOISE_N = 0.1
FT_RING_N, FT_RING_HZ, FT_RING_DECAY_S = 0.3, 9.0, 0.25
FT_SETTLE_S = 0.5
FT_DRIFT_N_PER_WEIGHING = 0.005
G_M_S2 = 9.81


def slip_jolt_n(t_s: np.ndarray, at_s: float, mass_kg: float) -> np.ndarray:
    """The wrist force the catch of a slipping bottle adds at times ``t_s`` [M], N: the bottle
    (``mass_kg`` with its liquid) slides ``SLIP_DROP_M`` down the fingers from ``at_s`` and is
    stopped within ``SLIP_CATCH_S``, a force m·√(2·g·d)/Δt over that time."""
    jolt_n = mass_kg * math.sqrt(2.0 * G_M_S2 * SLIP_DROP_M) / SLIP_CATCH_S
    return np.where((t_s >= at_s) & (t_s < at_s + SLIP_CATCH_S), jolt_n, 0.0)


def _stable_hash(text: str) -> int:
    return zlib.crc32(text.encode("utf-8"))


@dataclasses.dataclass(frozen=True)
class BottleState:
    """The liquid loaded now, with this batch's and this load's rheology."""

    sauce: SauceRheology
    yield_stress_pa: float
    consistency_pa_sn: float
    fill_ml: float
    structure: float


class SimCell:
    """A simulated UR5e + WSG50 + F/T cell with a scale and a plate.

    Args:
      seed: fixes batches and noise.
      bottle, squeeze_profile: the cell's bottle and fixed squeeze.
      world: the physics of exploration, squeeze and deposit and the shelf of sauces
        (``sim/world.py``; default the reference world).
      loop: the control loop every exploration and squeeze steps through (500 Hz; paced in
        real time when ``loop.realtime``), as the real cell streams on the UR's clock.
      faults: a fault to inject (``sim/loop.py``), or None.
      ft_saturation_nm: the F/T range, N·m (a saturated reading is pegged there).
    """

    def __init__(
        self,
        seed: int = 0,
        bottle: Bottle = DEFAULT_BOTTLE,
        squeeze_profile: SqueezeProfile = DEFAULT_SQUEEZE,
        world: World = REFERENCE,
        loop: PeriodicLoop | None = None,
        faults: Faults | None = None,
        ft_saturation_nm: float = 10.0,
    ) -> None:
        self.seed = seed
        self.loop = loop if loop is not None else PeriodicLoop()
        self.faults = faults
        self.ft_saturation_nm = ft_saturation_nm
        self._motions = 0  # squeeze cycles run so far (fault timing)
        self.bottle = bottle
        self.squeeze_profile = squeeze_profile
        self.world = world
        self._loads: dict[tuple[str, float], int] = {}
        self._state: BottleState | None = None
        self._rack: dict[str, BottleState] = {}  # bottles taken out of the gripper
        self._rng = np.random.default_rng(seed)
        # The F/T weighing's own stream: weighing at rest draws nothing from the cell's stream,
        # so every recorded trial stays as it was.
        self._ft_rng = np.random.default_rng([seed, 0xF7])
        self._ft_bias_n = 0.0
        self._scale_g = 0.0
        self._gripper_mm = float(squeeze_profile.gripper_mm[0])
        self._last_stroke: tuple[Stroke, float] | None = None
        self.last_true_flow: tuple[np.ndarray, np.ndarray] | None = None  # (t_s, ml/s) of the last squeeze
        self.strokes: list[tuple[Stroke, float, BeadLiquid]] = []
        self.stroke_liquids: list[str] = []  # the liquid of each entry of ``strokes``

    # -- batches ---------------------------------------------------------------------
    def batch_factors(self, liquid: str) -> tuple[float, float, float]:
        """This cell's batch of ``liquid``: factors on tau_y and K, and on density."""
        s = sauce_in(self.world, liquid)
        rng = np.random.default_rng([self.seed, _stable_hash(liquid), 1])
        tau_f, k_f = np.exp(s.batch_cv * rng.standard_normal(2))
        rho_f = 1.0 + 0.005 * rng.standard_normal()
        return float(tau_f), float(k_f), float(rho_f)

    def density_g_ml(self, liquid: str) -> float:
        """True density of this cell's batch of ``liquid``, g/ml."""
        return sauce_in(self.world, liquid).density_g_ml * self.batch_factors(liquid)[2]

    def viscometer_cp(self, liquid: str) -> float:
        """A viscometer reading of this batch at 10 1/s, cP (5 % reading noise)."""
        s = sauce_in(self.world, liquid)
        tau_f, k_f, _ = self.batch_factors(liquid)
        eta = s.yield_stress_pa * tau_f / 10.0 + s.consistency_pa_sn * k_f * 10.0 ** (s.flow_index - 1.0)
        rng = np.random.default_rng([self.seed, _stable_hash(liquid), 2])
        return float(eta * 1000.0 * (1.0 + 0.05 * rng.standard_normal()))

    # -- Cell protocol -----------------------------------------------------------------
    def load_bottle(self, liquid: str, fill_ml: float | None) -> None:
        """Put a bottle of ``liquid`` with ``fill_ml`` ml into the gripper; ``fill_ml=None``
        puts back the bottle of ``liquid`` used before (multi-sauce drawings swap bottles),
        as it was when it was taken out."""
        if self._state is not None:
            self._rack[self._state.sauce.name] = self._state
        if fill_ml is None:
            if liquid not in self._rack:
                raise ValueError(f"no bottle of {liquid} was loaded before; give its fill")
            self._state = self._rack[liquid]
            return
        s = sauce_in(self.world, liquid)
        capacity = self.bottle.capacity_ml
        if not 0.0 < fill_ml < capacity:
            raise ValueError(f"fill {fill_ml} ml is outside 0..{capacity} ml of the bottle")
        key = (liquid, round(float(fill_ml), 3))
        count = self._loads.get(key, 0)
        self._loads[key] = count + 1
        self._rng = np.random.default_rng([self.seed, _stable_hash(liquid), int(round(fill_ml * 1000)), count, 3])
        tau_f, k_f, _ = self.batch_factors(liquid)
        kelvin = 1.5 * self._rng.standard_normal()
        temp_f = math.exp(-K_PER_KELVIN * kelvin)
        # Shaken before the trial (PAPER.md): the structure is mostly broken down.
        structure = float(self._rng.uniform(0.1, 0.3)) if s.thixotropy > 0 else 0.0
        self._state = BottleState(
            sauce=s,
            yield_stress_pa=s.yield_stress_pa * tau_f * temp_f,
            consistency_pa_sn=s.consistency_pa_sn * k_f * temp_f,
            fill_ml=float(fill_ml),
            structure=structure,
        )

    def _require_bottle(self) -> BottleState:
        if self._state is None:
            raise RuntimeError("no bottle loaded: call load_bottle(liquid, fill_ml) first")
        return self._state

    def weigh_bottle_g(self) -> float:
        st = self._require_bottle()
        mass = self.bottle.mass_empty_g + st.fill_ml * self.density_g_ml(st.sauce.name)
        return float(np.round(mass + 0.05 * self._rng.standard_normal(), 1))

    def weigh_at_rest(self, hold_s: float = 1.0) -> Weighing:
        """The bottle weighed with the wrist F/T at rest: ``hold_s`` of 500 Hz force readings
        averaged after the arm's settle time, with the noise, ringing and drift of the
        ``FT_*`` constants; the standard error holds the samples' spread and the drift of one
        step (the sensor's spec, which the estimator cannot see in the samples)."""
        st = self._require_bottle()
        n = max(int(round(hold_s * FT_RATE_HZ)), 1)
        t = FT_SETTLE_S + np.arange(n) / FT_RATE_HZ
        self._ft_bias_n += FT_DRIFT_N_PER_WEIGHING * float(self._ft_rng.standard_normal())
        phase = float(self._ft_rng.uniform(0.0, 2.0 * math.pi))
        ring = FT_RING_N * np.exp(-t / FT_RING_DECAY_S) * np.sin(2.0 * math.pi * FT_RING_HZ * t + phase)
        mass_g = self.bottle.mass_empty_g + st.fill_ml * self.density_g_ml(st.sauce.name)
        force = mass_g * G_M_S2 / 1000.0 + self._ft_bias_n + ring + FT_FORCE_NOISE_N * self._ft_rng.standard_normal(n)
        grams = force / G_M_S2 * 1000.0
        sem = math.hypot(float(np.std(grams)) / math.sqrt(n), FT_DRIFT_N_PER_WEIGHING / G_M_S2 * 1000.0)
        return Weighing(float(np.mean(grams)), sem, n)

    def explore(self) -> Exploration:
        st = self._require_bottle()
        rise = 1.0 + st.sauce.thixotropy * st.structure
        record = self.world.explore(
            LiquidState(
                fill_ml=st.fill_ml,
                density_g_ml=self.density_g_ml(st.sauce.name),
                yield_stress_pa=st.yield_stress_pa * rise,
                consistency_pa_sn=st.consistency_pa_sn * rise,
                flow_index=st.sauce.flow_index,
            ),
            self.bottle,
            self._rng,
        )
        record = self._explore_through_loop(record)
        # 11 s at rest rebuild some structure.
        rebuilt = 1.0 - math.exp(-record.t_s[-1] / st.sauce.thixotropy_time_s)
        if st.sauce.thixotropy > 0:
            self._state = dataclasses.replace(st, structure=st.structure + (1.0 - st.structure) * rebuilt)
        return record

    def _fault_time(self, motion: int, duration_s: float) -> float | None:
        """Time at which the injected fault fires in this motion, s, or None."""
        f = self.faults
        if f is None or f.fired or f.motion != motion or f.at_s > duration_s:
            return None
        return f.at_s

    def _step_loop(self, duration_s: float, stop_at_s: float | None) -> None:
        """Step the control loop through ``duration_s`` (or up to ``stop_at_s``)."""
        end = duration_s if stop_at_s is None else stop_at_s
        self.loop.start()
        for _ in range(int(end * self.loop.frequency_hz) + 1):
            self.loop.tick()

    def _explore_through_loop(self, record: Exploration) -> Exploration:
        """Step the loop through the exploration and apply an injected fault: the F/T sending
        NaN or pegging at its range, or the bottle slipping in the fingers (the liquid's
        moment arm jumps: a torque step), corrupt the record; any other fault (the F/T
        dropping out, the arm or gripper failing, Ctrl-C) is raised where the loop is."""
        f = self.faults
        at = self._fault_time(0, float(record.t_s[-1]))
        if f is None or at is None:
            self._step_loop(float(record.t_s[-1]), None)
            return record
        raised = f.kind not in SIGNAL_FAULTS
        self._step_loop(float(record.t_s[-1]), at if raised else None)
        if raised:
            f.raise_now()
        f.fired = True
        after = record.t_s >= at
        torque = record.torque_nm.copy()
        if f.kind == "ft-nan":
            torque[after] = np.nan
        elif f.kind == "ft-saturation":
            torque[after] = self.ft_saturation_nm
        elif f.kind == "slip":
            # The bottle slides ~1 cm down the fingers: about 1.5 kg × g × 1 cm.
            torque[after] += 0.15
        return dataclasses.replace(record, torque_nm=torque)

    def _bead_liquid(self, st: BottleState) -> BeadLiquid:
        return BeadLiquid(
            density_g_ml=self.density_g_ml(st.sauce.name),
            surface_tension_n_m=st.sauce.surface_tension_n_m,
            contact_angle_deg=st.sauce.contact_angle_deg,
            yield_stress_pa=st.yield_stress_pa,
            consistency_pa_sn=st.consistency_pa_sn,
            flow_index=st.sauce.flow_index,
        )

    def _flow_liquid(self, st: BottleState) -> FlowLiquid:
        """The squeeze's view of the bottle ``st`` (the oracle's noise-free squeeze uses it too)."""
        return FlowLiquid(
            fill_ml=st.fill_ml,
            density_g_ml=self.density_g_ml(st.sauce.name),
            yield_stress_pa=st.yield_stress_pa,
            consistency_pa_sn=st.consistency_pa_sn,
            flow_index=st.sauce.flow_index,
            thixotropy=st.sauce.thixotropy,
            thixotropy_time_s=st.sauce.thixotropy_time_s,
            structure=st.structure,
            surface_tension_n_m=st.sauce.surface_tension_n_m,
        )

    def squeeze(self, motion: Motion, *, dispense: bool = True) -> Squeeze:
        st = self._require_bottle()
        if motion.gripper_mm is not None:
            cmd_t, cmd_d = np.asarray(motion.t_s, float), np.asarray(motion.gripper_mm, float)
        else:
            cmd_t, cmd_d = self.world.profile_command(self.squeeze_profile)
        if not dispense:
            cmd_d = np.full_like(cmd_d, cmd_d[0])
        self._motions += 1
        duration = float(motion.t_s[-1])
        f = self.faults
        fault_s = self._fault_time(self._motions, duration)
        slip_s = fault_s if f is not None and f.kind == "slip" else None
        abort_s = None if slip_s is not None else fault_s  # every other fault cuts the cycle short
        self._step_loop(duration, abort_s)
        if abort_s is not None:
            # Cut short: the fingers let go where the loop stopped and the nozzle stays put;
            # what flowed until then (and the drip) is on the plate before the fault is raised.
            keep = cmd_t < abort_s
            open_mm = self.squeeze_profile.gripper_mm[0] + self.world.release_open_mm
            held = float(np.interp(abort_s, cmd_t, cmd_d))
            cmd_t = np.concatenate([cmd_t[keep], [abort_s, abort_s + 0.3, max(duration, abort_s + 0.6)]])
            cmd_d = np.concatenate([cmd_d[keep], [held, open_mm, open_mm]])
            x, y, z = motion.position_at(np.minimum(motion.t_s, abort_s))
            motion = Motion(motion.t_s, x, y, z, None)
        rho = self.density_g_ml(st.sauce.name)
        out = self.world.squeeze(
            self._flow_liquid(st),
            self.bottle,
            cmd_t,
            cmd_d,
            self._rng,
        )
        self.last_true_flow = (out.t_s, out.flow_ml_s)
        # The nozzle follows the motion (the arm's own tracking error is small at these speeds).
        x, y, z = motion.position_at(out.t_s)
        fall_s = math.sqrt(2.0 * max(float(np.mean(z)), 1.0) / 1000.0 / G_M_S2)
        stroke = self.world.lay_stream(out.t_s, out.flow_ml_s, x, y, fall_s, self._rng)
        bead = self._bead_liquid(st)
        self._last_stroke = (stroke, float(out.t_s[-1]))
        self.strokes.append((stroke, float(out.t_s[-1]), bead))
        self.stroke_liquids.append(st.sauce.name)
        self._state = dataclasses.replace(st, fill_ml=st.fill_ml - float(out.dispensed_ml[-1]), structure=out.structure)
        wrist_force_n = out.wrist_force_n
        if f is not None and slip_s is not None:
            f.fired = True
            mass_kg = (self.bottle.mass_empty_g + st.fill_ml * rho) / 1000.0
            wrist_force_n = wrist_force_n + slip_jolt_n(out.t_s, slip_s, mass_kg)
        record = Squeeze(
            t_s=out.t_s,
            gripper_mm=out.gripper_mm,
            wrist_force_n=wrist_force_n,
            scale_t_s=out.scale_t_s,
            scale_mass_g=out.scale_mass_g + self._scale_g,
        )
        self._scale_g += float(out.dispensed_ml[-1] * rho)
        self._gripper_mm = float(out.gripper_mm[-1])
        if f is not None and abort_s is not None:
            f.raise_now()
        return record

    def travel(self, x_mm: np.ndarray, y_mm: np.ndarray, z_mm: np.ndarray) -> None:
        """Travel moves dispense nothing on the simulated cell (the fingers are released and
        the drip after a release lands at the stroke's end, ``sim/squeeze.py``)."""
        self._gripper_mm = float(self.squeeze_profile.gripper_mm[0] + self.world.release_open_mm)

    def read_scale_g(self) -> float:
        return float(np.round(self._scale_g + 0.03 * self._rng.standard_normal(), 1))

    def read_gripper_mm(self) -> float:
        return self._gripper_mm

    def measure_widths_mm(self, motion: Motion) -> np.ndarray:
        """Widths along the last stroke, one per mm of ``motion``'s path, as an operator
        labels them ``LABEL_DELAY_S`` after the stroke: a per-stroke bias, a relative
        misjudgement and per-reading noise."""
        if self._last_stroke is None:
            raise RuntimeError("nothing has been drawn yet")
        stroke, end_s = self._last_stroke
        st = self._require_bottle()
        true = self.world.stroke_widths_mm(stroke, end_s + LABEL_DELAY_S, self._bead_liquid(st))
        length = float(np.sum(np.hypot(np.diff(motion.x_mm), np.diff(motion.y_mm))))
        s_query = np.arange(0.0, np.floor(length) + 1.0)
        widths = np.interp(s_query, stroke.s_mm, true)
        return self.world.label_widths_mm(widths, self._rng)

    def true_widths_mm(self) -> list[np.ndarray]:
        """The deposit's true widths of each stroke drawn so far (:attr:`strokes`), one per mm
        of its path from its start, as they are ``LABEL_DELAY_S`` after it, without an
        operator's reading error, mm. One array per stroke."""
        out = []
        for stroke, end_s, bead in self.strokes:
            true = self.world.stroke_widths_mm(stroke, end_s + LABEL_DELAY_S, bead)
            out.append(np.interp(np.arange(0.0, np.floor(stroke.s_mm[-1]) + 1.0), stroke.s_mm, true))
        return out

    def clear_plate(self) -> None:
        self.strokes.clear()
        self.stroke_liquids.clear()
        self._last_stroke = None
        self._scale_g = 0.0

    def home(self) -> None:
        self._gripper_mm = float(self.squeeze_profile.gripper_mm[0])

    def stop(self) -> None:
        self._gripper_mm = float(self.squeeze_profile.gripper_mm[0] + self.world.release_open_mm)

    # -- ground truth (simulation only: scoring and oracles) -----------------------------
    @property
    def fill_ml(self) -> float:
        """Liquid now in the bottle, ml (true)."""
        return self._require_bottle().fill_ml
