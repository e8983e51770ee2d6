"""The simulated cell's fixed-period control loop and its fault injection.

The real cell streams every command on the UR's 500 Hz clock (``initPeriod`` /
``waitPeriod``); the simulated cell steps the same clock with :class:`PeriodicLoop`, paced
in real time (``realtime=True``, what ``python -m run.draw --sim`` does) or as fast as the
CPU allows (tests). ``bench/loop_bench.py`` measures its period statistics (docs/benchmarks.md).

:class:`Faults` injects the failures the runner must survive — raised from inside the loop
at a chosen time, exactly where the hardware adapters raise them.
"""

from __future__ import annotations

import dataclasses
import math
import time

import numpy as np

from ka.cell import ConnectionLost, GripperFault, ProtectiveStop, SensorFault

LOOP_HZ = 500.0

# Names accepted by ``--inject-fault`` (python -m run.draw --sim) and what each does.
FAULT_KINDS = {
    "protective-stop": "the arm's controller enters a protective stop",
    "arm-lost": "the connection to the arm drops",
    "gripper-lost": "the connection to the gripper drops",
    "gripper-error": "the gripper answers a MOVE with an error",
    "ft-dropout": "the F/T sensor stops sending data",
    "ft-nan": "the F/T sensor sends NaN",
    "ft-saturation": "the F/T sensor saturates",
    "slip": "the bottle slips in the fingers",
    "interrupt": "the operator presses Ctrl-C",
}
# The faults of the sensor and the grip, which hit the exploration (motion 0) unless a
# squeeze cycle is named; the others hit the first squeeze cycle by default.
EXPLORE_FAULTS = ("ft-dropout", "ft-nan", "ft-saturation", "slip")
DEFAULT_AT_S = 3.0


@dataclasses.dataclass
class PeriodicLoop:
    """A fixed-period loop: ``tick()`` waits for the next period boundary.

    Attributes:
      frequency_hz: loop rate, Hz.
      realtime: pace against the wall clock (else return at once).
      periods_s: measured period of every tick after the first, s (realtime only).
      overruns: ticks that started more than one period late.
    """

    frequency_hz: float = LOOP_HZ
    realtime: bool = False
    periods_s: list[float] = dataclasses.field(default_factory=list)
    overruns: int = 0
    _next: float | None = None
    _last: float | None = None

    @property
    def period_s(self) -> float:
        return 1.0 / self.frequency_hz

    def start(self) -> None:
        """Begin a new run of ticks (a motion); the first tick does not count a period."""
        self._next = time.perf_counter()
        self._last = None

    def tick(self) -> None:
        """Wait until the next period boundary (a busy-wait for the last 0.3 ms, since
        ``time.sleep`` alone overshoots by up to a scheduler slice)."""
        if not self.realtime:
            return
        if self._next is None:
            self.start()
        due = self._next if self._next is not None else time.perf_counter()  # start() set it
        now = time.perf_counter()
        if now - due > self.period_s:
            self.overruns += 1
            due = now  # re-phase instead of bursting to catch up
        else:
            while (wait := due - time.perf_counter()) > 0.0003:
                time.sleep(wait - 0.0003)
            while time.perf_counter() < due:
                pass
        now = time.perf_counter()
        if self._last is not None:
            self.periods_s.append(now - self._last)
        self._last = now
        self._next = due + self.period_s

    def stats(self) -> dict:
        """Period p50/p99/max (ms), tick count and overruns; empty without real-time ticks."""
        if not self.periods_s:
            return {"realtime": self.realtime, "frequency_hz": self.frequency_hz, "ticks": 0}
        p = np.asarray(self.periods_s) * 1000.0
        return {
            "realtime": self.realtime,
            "frequency_hz": self.frequency_hz,
            "ticks": int(p.size + 1),
            "period_p50_ms": float(np.percentile(p, 50)),
            "period_p99_ms": float(np.percentile(p, 99)),
            "period_max_ms": float(p.max()),
            "overruns": int(self.overruns),
        }


@dataclasses.dataclass
class Faults:
    """One injected fault: ``kind`` (a key of :data:`FAULT_KINDS`) at ``at_s`` seconds into
    motion number ``motion`` (0 = the exploration, 1 = the first squeeze cycle, …). Fires
    once.

    In the exploration the sensor faults corrupt the torque record (NaN, pegged at the
    range, a step where the bottle slips) and ``ft-dropout`` raises; in a squeeze cycle
    ``ft-*`` raise :class:`ka.cell.SensorFault` at ``at_s``, as the real cell's F/T check
    does on every reading, and ``slip`` jolts the wrist-force record (``sim/cell.py``).
    """

    kind: str
    motion: int = 1
    at_s: float = DEFAULT_AT_S
    fired: bool = False

    def __post_init__(self) -> None:
        if self.kind not in FAULT_KINDS:
            raise ValueError(f"unknown fault kind {self.kind!r}; choose one of {', '.join(FAULT_KINDS)}")
        if self.motion < 0 or not (math.isfinite(self.at_s) and self.at_s >= 0.0):
            raise ValueError(
                f"fault {self.kind}@{self.motion}:{self.at_s:g}: the cycle must be 0 or more "
                f"(0 is the exploration) and the time a finite number of seconds, 0 or more"
            )

    @classmethod
    def parse(cls, text: str) -> Faults:
        """``KIND`` or ``KIND@MOTION:SECONDS`` (e.g. ``protective-stop@2:4.5``); a bare sensor
        fault (:data:`EXPLORE_FAULTS`) hits the exploration, any other the first squeeze."""
        kind, _, where = text.partition("@")
        kind = kind.strip()
        if kind not in FAULT_KINDS:  # the kind first: "meteor@1:2" is an unknown kind, not bad syntax
            raise ValueError(f"unknown fault kind {kind!r}; choose one of {', '.join(FAULT_KINDS)}")
        if not where:
            return cls(kind, 0 if kind in EXPLORE_FAULTS else 1)
        motion_text, _, at_text = where.partition(":")
        try:
            motion, at_s = int(motion_text), (float(at_text) if at_text else DEFAULT_AT_S)
        except ValueError:
            raise ValueError(
                f"fault {text!r}: write KIND or KIND@CYCLE:SECONDS, e.g. protective-stop@1:4.5 "
                f"(cycle 0 is the exploration)"
            ) from None
        return cls(kind, motion, at_s)

    def due(self, motion: int, t_s: float) -> bool:
        """Whether the fault fires now (motion ``motion``, ``t_s`` into it)."""
        return not self.fired and motion == self.motion and t_s >= self.at_s

    def raise_now(self) -> None:
        """Raise the fault as the hardware would (Ctrl-C as KeyboardInterrupt)."""
        self.fired = True
        kind = self.kind
        if kind == "interrupt":
            raise KeyboardInterrupt
        if kind == "protective-stop":
            raise ProtectiveStop("arm: protective stop (safety mode PROTECTIVE_STOP) during the motion")
        if kind == "arm-lost":
            raise ConnectionLost("arm: RTDE connection lost (no data for 3 periods)")
        if kind == "gripper-lost":
            raise ConnectionLost("gripper: connection closed by the WSG50")
        if kind == "gripper-error":
            raise GripperFault("gripper: MOVE answered ERR E_AXIS_BLOCKED")
        if kind == "ft-dropout":
            raise SensorFault("F/T: no data for 50 ms")
        # The real cell checks every F/T reading of a squeeze (run.hw.nordbo.check_wrench).
        if kind == "ft-nan":
            raise SensorFault("wrist F/T: non-finite reading; check the sensor cable and restart the sensor")
        if kind == "ft-saturation":
            raise SensorFault("wrist F/T: torque at or beyond the saturation limit; the reading is not trustworthy")
        raise AssertionError(f"{kind} is injected into the signal, not raised")
