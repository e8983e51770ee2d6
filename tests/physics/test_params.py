"""``physics.params``: the one raw ↔ physical convention of every learned parameter."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import struct

from physics import bead, nozzle, params, slosh
from physics.params import Liquid, LiquidRaw, bounds_of, learned, physical_params, to_physical

# float64 rounding of a sigmoid and an exp.
EXACT = 1e-12
# float32 (the raw cells' default dtype): a few ulps of the value.
F32_RTOL = 1e-6

# The mappings as they were before the convention was unified (physics/slosh.py's range
# constants, physics/nozzle.py's _RANGES, physics/bead.py's ranges, physics/params.py's
# liquid ranges): physical field -> (raw field, lo, hi, log-uniform). The test holds the new
# declarations to these numbers.
BEFORE = {
    slosh.SloshCellPhysical: {
        "torque_bias_nm": ("torque_bias", -0.3, 0.3, False),
        "gripper_cos_nm": ("gripper_cos", -1.0, 1.0, False),
        "gripper_sin_nm": ("gripper_sin", -1.0, 1.0, False),
        "grip_xi_m": ("grip_xi", 0.0, 0.3, False),
        "lateral_offset_m": ("lateral_offset", -0.03, 0.03, False),
        "inertia_kg_m2": ("inertia", 1e-4, 0.05, True),
        "damping_scale": ("damping_scale", 0.2, 5.0, True),
        "shear_rate_1_s": ("shear_rate", 0.05, 50.0, True),
        "base_damping": ("base_damping", 1e-4, 0.1, True),
        "creep_shear": ("creep_shear", 0.1, 100.0, True),
        "noise_nm": ("noise", 1e-7, 1e-2, True),
        "yield_scale": ("yield_scale", 0.2, 20.0, True),
    },
    nozzle.NozzleCellPhysical: {
        "squeezed_length_m": ("squeezed_length", 0.005, 0.3, True),
        "spread_m_m": ("spread", 0.0, 6.0, False),
        "wall_mm": ("wall_mm", 0.0, 4.0, False),
        "compliance_m3_pa": ("compliance", 1e-12, 2e-8, True),
        "nozzle_length_m": ("nozzle_length", 1e-3, 0.2, True),
        "polytropic": ("polytropic", 1.0, 1.4, False),
        "gripper_lag_s": ("gripper_lag", 1e-3, 0.5, True),
        "scale_lag_s": ("scale_lag", 1e-2, 2.0, True),
        "neck_m": ("neck", 1e-3, 0.1, True),
    },
    bead.BeadCellPhysical: {
        "read_time_s": ("read_time", 1.0, 600.0, True),
        "spread_prefactor": ("spread_prefactor", 0.5, 2.5, False),
        "smoothness": ("smoothness", 2.0, 8.0, False),
        "yield_exponent": ("yield_exponent", 1.0, 2.0, False),
        "yield_prefactor": ("yield_prefactor", 0.3, 12.0, True),
    },
    Liquid: {
        "yield_stress_pa": ("yield_stress", 1e-3, 300.0, True),
        "consistency_pa_sn": ("consistency", 2e-4, 500.0, True),
        "flow_index": ("flow_index", 0.15, 1.05, False),
        "density_g_ml": ("density", 0.85, 1.5, False),
        "wetting_height_mm": ("wetting_height", 0.3, 6.0, True),
    },
}
DEFAULTS_BEFORE = {
    slosh.SloshCellPhysical: dict(
        torque_bias_nm=0.0,
        gripper_cos_nm=0.08,
        gripper_sin_nm=-0.20,
        grip_xi_m=0.14,
        lateral_offset_m=-0.005,
        inertia_kg_m2=0.004,
        damping_scale=1.0,
        shear_rate_1_s=0.5,
        base_damping=0.003,
        creep_shear=5.0,
        noise_nm=5e-5,
        yield_scale=1.0,
    ),
    nozzle.NozzleCellPhysical: dict(
        squeezed_length_m=0.05,
        spread_m_m=2.0,
        wall_mm=2.0,
        compliance_m3_pa=2e-9,
        nozzle_length_m=0.02,
        polytropic=1.2,
        gripper_lag_s=0.06,
        scale_lag_s=0.3,
        neck_m=0.025,
    ),
    bead.BeadCellPhysical: dict(
        read_time_s=30.0,
        spread_prefactor=1.411 / 3.0**0.2,
        smoothness=4.0,
        yield_exponent=1.5,
        yield_prefactor=4.0 * math.sqrt(2.0) / 3.0,
    ),
}
RAW_OF = {
    slosh.SloshCellPhysical: slosh.SloshCell,
    nozzle.NozzleCellPhysical: nozzle.NozzleCell,
    bead.BeadCellPhysical: bead.BeadCell,
    Liquid: LiquidRaw,
}
MAPPING = {
    slosh.SloshCellPhysical: slosh.slosh_cell_physical,
    nozzle.NozzleCellPhysical: nozzle.nozzle_cell_physical,
    bead.BeadCellPhysical: bead.bead_cell_physical,
    Liquid: lambda raw: params.liquid_from_raw(raw, 300.0),
}
INIT = {
    slosh.SloshCellPhysical: slosh.init_slosh_cell,
    nozzle.NozzleCellPhysical: nozzle.init_nozzle_cell,
    bead.BeadCellPhysical: bead.init_bead_cell,
}
RAW_VALUES = (-60.0, -2.0, -0.3, 0.0, 0.7, 3.0, 60.0)


def old_mapping(raw: float, lo: float, hi: float, log: bool) -> float:
    """The transforms as written before: lo + (hi − lo)·σ(raw), or its log-uniform form."""
    sigma = 1.0 / (1.0 + math.exp(-raw))
    return math.exp(math.log(lo) + (math.log(hi) - math.log(lo)) * sigma) if log else lo + (hi - lo) * sigma


@pytest.fixture
def x64():
    with jax.enable_x64(True):
        yield


@pytest.mark.parametrize("physical_cls", list(BEFORE), ids=lambda c: c.__name__)
def test_declarations_keep_the_numbers_of_before(physical_cls):
    spec = bounds_of(physical_cls)
    assert {k: (b.raw, b.lo, b.hi, b.log) for k, b in spec.items()} == BEFORE[physical_cls]
    assert all(b.unit for b in spec.values())
    assert [b.raw for b in spec.values()] == [f for f in RAW_OF[physical_cls].__dataclass_fields__]


@pytest.mark.parametrize("physical_cls", list(BEFORE), ids=lambda c: c.__name__)
def test_raw_vectors_map_as_before(physical_cls, x64):
    """The block's own mapping of a raw cell whose every field is ``raw`` gives the old
    formula's value, raw values deep in the saturation included."""
    spec = BEFORE[physical_cls]
    for raw in RAW_VALUES:
        cell = RAW_OF[physical_cls](**{twin: jnp.asarray(raw, jnp.float64) for twin, *_ in spec.values()})
        phys = MAPPING[physical_cls](cell)
        for name, (_, lo, hi, log) in spec.items():
            expected = old_mapping(raw, lo, hi, log)
            assert float(getattr(phys, name)) == pytest.approx(expected, rel=EXACT, abs=EXACT * abs(hi)), (name, raw)


def test_float32_values_of_the_shipped_dtype():
    """At the default dtype (float32) a few values printed by the code before the change."""
    cell = jax.tree.map(lambda a: jnp.full_like(a, 0.7), slosh.init_slosh_cell())
    np.testing.assert_allclose(
        [float(slosh.slosh_cell_physical(cell).inertia_kg_m2), float(slosh.slosh_cell_physical(cell).noise_nm)],
        [6.3594360836e-03, 2.1924941393e-04],
        rtol=F32_RTOL,
    )
    ncell = jax.tree.map(lambda a: jnp.full_like(a, -2.0), nozzle.init_nozzle_cell())
    assert float(nozzle.nozzle_cell_physical(ncell).compliance_m3_pa) == pytest.approx(3.2560813854e-12, rel=F32_RTOL)
    assert nozzle.init_nozzle_cell().squeezed_length.dtype == jnp.float32


@pytest.mark.parametrize("physical_cls", list(DEFAULTS_BEFORE), ids=lambda c: c.__name__)
def test_defaults_round_trip_and_keyword_overrides(physical_cls, x64):
    assert {k: getattr(physical_cls(), k) for k in DEFAULTS_BEFORE[physical_cls]} == DEFAULTS_BEFORE[physical_cls]
    phys = MAPPING[physical_cls](INIT[physical_cls]())
    for name, default in DEFAULTS_BEFORE[physical_cls].items():
        assert float(getattr(phys, name)) == pytest.approx(default, rel=1e-9, abs=1e-12), name
    name, b = next(iter(bounds_of(physical_cls).items()))
    inside = b.lo + 0.37 * (b.hi - b.lo)
    assert float(getattr(MAPPING[physical_cls](INIT[physical_cls](**{name: inside})), name)) == pytest.approx(inside)


def test_liquid_round_trip_keeps_the_fill_apart(x64):
    liquid = Liquid(*(jnp.asarray(v) for v in (2.0, 3.0, 0.5, 1.1, 300.0, 1.5)))
    raw = params.liquid_to_raw(liquid)
    assert len(raw.__dataclass_fields__) == 5
    back = params.liquid_from_raw(raw, 123.0)
    assert float(back.fill_ml) == 123.0
    for name in bounds_of(Liquid):
        assert float(getattr(back, name)) == pytest.approx(float(getattr(liquid, name)), rel=1e-9)


def test_unknown_or_missing_fields_are_refused():
    with pytest.raises(TypeError, match=r"unknown field\(s\) \['inertia'\]; valid fields are \["):
        slosh.init_slosh_cell(inertia=0.01)
    with pytest.raises(TypeError, match=r"unknown field\(s\) \['compliance'\]"):
        nozzle.init_nozzle_cell(compliance=1e-12)
    with pytest.raises(TypeError, match="Liquid: yield_stress_pa has no default; give it in Pa"):
        params.raw_values(Liquid, {"flow_index": 0.5})


def test_a_physical_class_must_match_its_raw_twin():
    @struct.dataclass
    class Raw:
        a: jax.Array
        b: jax.Array

    with pytest.raises(TypeError, match=r"Phys's learned fields map to \('a', 'c'\), but Raw has \('a', 'b'\)"):

        @physical_params(raw=Raw)
        class Phys:
            a_m: jax.Array = learned("a", 0.0, 1.0, "m", default=0.5)
            c_m: jax.Array = learned("c", 0.0, 1.0, "m", default=0.5)


def test_to_physical_is_differentiable_and_jittable():
    cell = bead.init_bead_cell()
    grad = jax.grad(lambda c: to_physical(c, bead.BeadCellPhysical).read_time_s)(cell)
    assert float(grad.read_time) > 0.0 and float(grad.smoothness) == 0.0
    jitted = jax.jit(bead.bead_cell_physical)(cell)
    assert float(jitted.read_time_s) == pytest.approx(30.0, rel=F32_RTOL)
