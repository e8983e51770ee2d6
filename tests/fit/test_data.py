"""Training labels read from the raw records (fit.data)."""

from __future__ import annotations

import numpy as np

from fit.data import VOLUME_T_S, measured_volume_ml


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
