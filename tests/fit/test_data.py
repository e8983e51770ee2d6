"""Training labels read from the raw records (fit.data)."""

from __future__ import annotations

import numpy as np

from fit.data import VOLUME_T_S, flow_grid_operator, measured_volume_ml
from ka.curves import FLOW_T_S, measured_flow_curve


def test_scale_volume_is_the_mass_since_the_start_over_the_density():
    """A scale that starts at 3 g (the tare left a cup) and reads 2 g/s from 0.5 s, sampled at
    5 Hz from 0.1 s: the volume is what came since 0 s over the density, 0 before the flow,
    and held past the record's end."""
    t = np.arange(0.1, 3.0, 0.2)
    mass = 3.0 + 2.0 * np.clip(t - 0.5, 0.0, None)
    v = measured_volume_ml(t, mass, 1.25, np.array([0.2, 0.5, 1.5, 2.9, 4.0]))
    # 2.9 s is the last sample; 4 s is held at it.
    np.testing.assert_allclose(v, np.array([0.0, 0.0, 2.0, 2 * 2.4, 2 * 2.4]) / 1.25, atol=1e-12)
    assert VOLUME_T_S[0] == 0.2 and VOLUME_T_S[-1] == 4.0 and VOLUME_T_S.size == 20


def test_the_flow_operator_reads_a_grid_flow_as_the_label_reads_the_scale():
    """A flow on the model's 0.02 s grid (a rise to 2 ml/s over 2 s, then a decay), its
    volume summed as the physics sums it and sampled at 5 Hz as a scale would: the operator
    gives that record's flow label exactly, and the blur of the spline shows (the knot at
    the peak reads below the peak)."""
    grid = np.arange(851) * 0.02
    flow = np.where(grid < 2.0, grid, 2.0 * np.exp(-(grid - 2.0) / 3.0) + 0.3)
    t = np.arange(0.07, 19.2, 0.2)  # the record runs 2 s past the grid, as the cell's does
    mass = 1.2 * np.interp(t, grid, np.cumsum(flow) * 0.02)
    op = flow_grid_operator(t, mass, grid)
    assert op.shape == (FLOW_T_S.size, grid.size)
    np.testing.assert_allclose(op @ flow, measured_flow_curve(t, mass, 1.2), atol=1e-9)
    assert (op @ flow)[2] < flow[100] - 0.1
