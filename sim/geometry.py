"""Geometry of the simulated bottle: where the liquid's centre of mass sits when the
bottle is tilted, and how much volume the fingers take away.

Bottle frame: axial coordinate ``xi`` (m) from the nozzle end (0) to the base (L);
lateral coordinate ``u`` (m) in the rotation plane, from the bottle axis. At tilt angle
``theta`` = 0 the bottle hangs nozzle down (the drawing pose); at pi/2 it lies on its side.
"""

from __future__ import annotations

import functools

import numpy as np

# Resolution of the point cloud that fills the cylinder (axial x radial x angular). The
# centre of mass converges to < 0.2 mm at this resolution (checked against the analytic
# upright and horizontal cases in tests/sim/test_geometry.py).
_N_AXIAL = 120
_N_RADIAL = 14
_N_ANGULAR = 36
FILL_GRID = np.linspace(0.0, 1.0, 41)
THETA_GRID_RAD = np.linspace(0.0, np.pi / 2, 46)


def _unit_cylinder_points() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Equal-volume sample points of a cylinder of radius 1 and length 1: (xi, u, weight)."""
    xi = (np.arange(_N_AXIAL) + 0.5) / _N_AXIAL
    # Equal-area radial rings: r_k = sqrt((k + 0.5) / N).
    r = np.sqrt((np.arange(_N_RADIAL) + 0.5) / _N_RADIAL)
    phi = (np.arange(_N_ANGULAR) + 0.5) * 2 * np.pi / _N_ANGULAR
    xi3, r3, phi3 = np.meshgrid(xi, r, phi, indexing="ij")
    return xi3.ravel(), (r3 * np.cos(phi3)).ravel(), np.ones(xi3.size)


@functools.lru_cache(maxsize=8)
def liquid_com_table(radius_m: float, length_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Static centre of mass of the liquid for every (fill fraction, tilt) on the grid.

    The liquid occupies the points lowest along gravity, which in the bottle frame
    points along (-cos theta, -sin theta) in (xi, u).

    Returns:
      (xi_com_m, u_com_m), each shape [len(FILL_GRID), len(THETA_GRID_RAD)].
    """
    xi1, u1, _ = _unit_cylinder_points()
    xi, u = xi1 * length_m, u1 * radius_m
    n = xi.size
    xi_com = np.empty((FILL_GRID.size, THETA_GRID_RAD.size))
    u_com = np.empty_like(xi_com)
    for j, theta in enumerate(THETA_GRID_RAD):
        height = xi * np.cos(theta) + u * np.sin(theta)
        order = np.argsort(height, kind="stable")
        cum_xi = np.cumsum(xi[order])
        cum_u = np.cumsum(u[order])
        for i, fill in enumerate(FILL_GRID):
            k = max(1, int(round(fill * n)))
            xi_com[i, j] = cum_xi[k - 1] / k
            u_com[i, j] = cum_u[k - 1] / k
    return xi_com, u_com


def liquid_com_at(fill_fraction: float, theta_rad: float, table: tuple[np.ndarray, np.ndarray]) -> tuple[float, float]:
    """Bilinear read of :func:`liquid_com_table` at one fill fraction and tilt, m."""
    f = min(max(fill_fraction, 0.0), 1.0) * (FILL_GRID.size - 1)
    th = min(max(theta_rad, 0.0), np.pi / 2) / (np.pi / 2) * (THETA_GRID_RAD.size - 1)
    i0, j0 = min(int(f), FILL_GRID.size - 2), min(int(th), THETA_GRID_RAD.size - 2)
    a, b = f - i0, th - j0
    out = []
    for tab in table:
        out.append(
            (1 - a) * (1 - b) * tab[i0, j0]
            + a * (1 - b) * tab[i0 + 1, j0]
            + (1 - a) * b * tab[i0, j0 + 1]
            + a * b * tab[i0 + 1, j0 + 1]
        )
    return out[0], out[1]


def stadium_area_loss_m2(gap_m: float, radius_m: float) -> float:
    """Cross-section area lost when a circular tube of ``radius_m`` is pressed between
    two flat fingers to an inner gap ``gap_m``, keeping its perimeter (a stadium), m².

    Perimeter 2 pi R = 2 a + pi d gives the flat length a = pi (R - d/2); area
    a d + pi d²/4. Zero when the gap is at least the diameter.
    """
    d = min(max(gap_m, 0.0), 2.0 * radius_m)
    flat = np.pi * (radius_m - d / 2.0)
    return float(np.pi * radius_m**2 - (flat * d + np.pi * d**2 / 4.0))
