"""The squeeze cycle's timing: the path it covers, the volume it lays per length, the start
rule, the release, and the cycle's configuration."""

from __future__ import annotations

import math

import numpy as np
import pytest

from ka.cellconfig import CellConfig
from ka.plan import PlanError
from ka.timing import START_VOLUME_ML, CycleConfig, squeeze_schedule
from tests.ka.test_planner import curves

CELL = CellConfig()
DT_S = 0.01


def test_schedule_integrates_to_length_and_volume_per_length():
    c = curves()
    lam = c.vpl_for_width(10.0)
    sched = squeeze_schedule(
        c.flow_t_s,
        c.flow_ml_s,
        CycleConfig(
            CELL.squeeze_profile, speed_max_mm_s=1e4, accel_max_mm_s2=1e7, open_mm=68.0, release_speed_mm_s=60.0
        ),
        vpl_ml_cm=lam,
        length_mm=120.0,
    )
    # Path: the trapezoid of the speeds is the arc length, and it ends exactly at 120 mm.
    assert sched.s_mm[-1] == pytest.approx(120.0, abs=1e-9)
    ds = 0.5 * (sched.speed_mm_s[1:] + sched.speed_mm_s[:-1]) * DT_S
    assert np.cumsum(ds)[-1] == pytest.approx(120.0, abs=1e-6)
    # Volume per length: ∫ q dt over the moving part / length = λ(w). Only the first moving
    # step differs (the nozzle starts at rest while q > 0): q·dt/2 ≈ 0.003 ml of ~2.6 ml,
    # and the one braking sample likewise, so 0.5 % bounds it.
    moving = (sched.t_s >= sched.t_start_s - 1e-9) & (sched.t_s <= sched.t_stop_s + 1e-9)
    q = sched.flow_ml_s[moving]
    volume = np.sum(0.5 * (q[1:] + q[:-1]) * DT_S)
    assert volume / (120.0 / 10.0) == pytest.approx(lam, rel=5e-3)


def test_schedule_waits_for_the_flow_and_releases_at_the_end():
    c = curves()
    sched = squeeze_schedule(
        c.flow_t_s,
        c.flow_ml_s,
        CycleConfig(
            CELL.squeeze_profile, speed_max_mm_s=250.0, accel_max_mm_s2=2000.0, open_mm=68.0, release_speed_mm_s=60.0
        ),
        vpl_ml_cm=c.vpl_for_width(8.0),
        length_mm=60.0,
    )
    volume = np.concatenate([[0.0], np.cumsum(0.5 * (sched.flow_ml_s[1:] + sched.flow_ml_s[:-1]) * DT_S)])
    first_move = int(np.argmax(sched.speed_mm_s > 0))
    # No motion before START_VOLUME_ML has flowed (at the sample before the first moving one).
    assert volume[first_move - 1] >= START_VOLUME_ML
    assert volume[first_move - 2] < START_VOLUME_ML
    # Fingers: the fixed profile until the stop, then opening at 60 mm/s to 68 mm, never closing again.
    before = sched.t_s <= sched.t_stop_s
    np.testing.assert_allclose(sched.gripper_mm[before], CELL.squeeze_profile.gripper_at(sched.t_s[before]))
    after = sched.gripper_mm[~before]
    assert np.all(np.diff(after) >= 0) and after[-1] == 68.0
    assert np.max(np.diff(after)) <= 60.0 * DT_S + 1e-9
    assert np.all(sched.speed_mm_s[~before] == 0.0)


def test_cycle_config_of_cell_takes_the_cells_profile_limits_and_release():
    config = CycleConfig.of_cell(CELL, sample_hz=50.0)
    assert config.profile == CELL.squeeze_profile
    assert (config.speed_max_mm_s, config.accel_max_mm_s2) == (CELL.limits.speed_mm_s, CELL.limits.accel_mm_s2)
    assert (config.open_mm, config.release_speed_mm_s) == (CELL.gripper.open_mm, CELL.gripper.speed_mm_s)
    # The 17 s profile on a 50 Hz clock: samples at 0, 0.02, ..., 17 s.
    assert config.profile_samples == math.floor(CELL.squeeze_profile.duration_s * 50.0) + 1
    c = curves()
    sched = squeeze_schedule(c.flow_t_s, c.flow_ml_s, config, vpl_ml_cm=c.vpl_for_width(10.0), length_mm=math.inf)
    np.testing.assert_allclose(np.diff(sched.t_s), 0.02)
    assert sched.t_stop_s == pytest.approx(CELL.squeeze_profile.duration_s) and not sched.complete


@pytest.mark.parametrize(
    "field, value, message",
    [
        ("speed_max_mm_s", 0.0, "speed_max_mm_s must be a finite number > 0, got 0.0"),
        ("accel_max_mm_s2", -1.0, "accel_max_mm_s2 must be a finite number > 0, got -1.0"),
        ("sample_hz", math.nan, "sample_hz must be a finite number > 0, got nan"),
        ("dwell_s", -0.5, "dwell_s must be a finite number >= 0, got -0.5"),
        ("open_mm", math.inf, "open_mm must be a finite number >= 0, got inf"),
    ],
)
def test_cycle_config_refuses_bad_values(field, value, message):
    good = dict(speed_max_mm_s=250.0, accel_max_mm_s2=2000.0, open_mm=68.0, release_speed_mm_s=60.0)
    with pytest.raises(PlanError) as exc:
        CycleConfig(CELL.squeeze_profile, **{**good, field: value})
    assert str(exc.value) == f"squeeze cycle: {message}"


@pytest.mark.parametrize("vpl", [0.0, -0.077, math.nan])
def test_schedule_refuses_a_volume_per_length_that_is_not_positive(vpl):
    c = curves()
    with pytest.raises(PlanError, match="volume per length must be positive"):
        squeeze_schedule(c.flow_t_s, c.flow_ml_s, CycleConfig.of_cell(CELL), vpl_ml_cm=vpl, length_mm=50.0)


def test_the_stop_lands_on_the_length_at_the_first_sample_it_can_within_the_limit():
    from ka.timing import LENGTH_EPS_MM, _accel_limited, _ramp_path_mm, _stop_at, trapezoid_cumulative

    rng = np.random.default_rng(3)
    accel = 500.0
    for _ in range(200):
        n = int(rng.integers(20, 1700))
        t = np.arange(n) * DT_S
        cap = np.maximum(60.0 * np.sin(t * rng.uniform(0.1, 3.0)) ** 2 + rng.uniform(0, 40, n), 0.0)
        cap[: int(rng.integers(0, n // 3))] = 0.0
        cap[-1] = 0.0
        speed = _accel_limited(cap, t, accel)
        s = trapezoid_cumulative(speed, DT_S)
        length = float(rng.uniform(0.3, 1.0) * s[-1])
        out, k = _stop_at(speed, s, length, accel, DT_S)
        assert trapezoid_cumulative(out, DT_S)[-1] == pytest.approx(length, abs=1e-9)
        assert np.all(np.abs(np.diff(out)) <= accel * DT_S * (1 + 1e-9)) and np.all(out <= speed + 1e-12)
        assert np.all(out[k:] == 0.0)
        # k is the first stop sample a full-limit ramp still reaches the length from.
        assert k == 0 or _ramp_path_mm(speed, k - 1, accel * DT_S, DT_S)[0] < length - LENGTH_EPS_MM
