"""Inscribed polygonal speed and acceleration limits (corrected eqs. 10-13).

A Euclidean bound ``|v| <= v_max`` is not linear. It is replaced by ``u_m . v <=
c v_max`` for a set of unit vectors ``u_m``. The factor ``c`` makes the polytope
*inscribed* in the ball, so the true speed never exceeds ``v_max`` (the paper's
``c = 1`` lets it exceed ``v_max`` by up to ``1 / cos(pi / n)``):

- 2D: ``u_m = (cos 2 pi m / n, sin 2 pi m / n)``, ``m = 0 .. n-1``; the polygon's
  vertices lie at ``1 / cos(pi / n)`` of its inradius, so ``c = cos(pi / n)``.
- 3D: a latitude/longitude grid of ``n`` longitudes and ``n/2 - 1`` latitude rings
  strictly between the poles, plus both poles. ``c`` is computed from the
  polytope's vertices (``1 / max |vertex|`` of ``{x : u_m . x <= 1}``), so it is
  exact for the grid actually used.

Climb and descent limits are separate bounds on ``v_z`` (column bounds in the MILP).
"""

from __future__ import annotations

import math
from functools import lru_cache

import numpy as np
from numpy.typing import NDArray
from scipy.spatial import HalfspaceIntersection

FloatArray = NDArray[np.float64]


class LimitsError(ValueError):
    """A direction set that cannot bound a vector (too few sides, wrong dimension)."""


@lru_cache(maxsize=32)
def _directions_cached(dim: int, sides: int) -> tuple[FloatArray, float]:
    if dim == 2:
        if sides < 3:
            raise LimitsError(f"a 2D polygon needs at least 3 sides, got {sides}")
        ang = 2.0 * math.pi * np.arange(sides) / sides
        u = np.column_stack([np.cos(ang), np.sin(ang)])
        # Round tiny components to exact zeros so that axis directions stay exact.
        u[np.abs(u) < 1e-15] = 0.0
        factor = math.cos(math.pi / sides)
    elif dim == 3:
        if sides < 4 or sides % 2:
            raise LimitsError(f"a 3D direction grid needs an even number >= 4 of sides, "
                              f"got {sides}")
        n_rings = sides // 2 - 1
        lat = -0.5 * math.pi + math.pi * np.arange(1, n_rings + 1) / (sides // 2)
        lon = 2.0 * math.pi * np.arange(sides) / sides
        la, lo = np.meshgrid(lat, lon, indexing="ij")
        ring = np.column_stack([
            (np.cos(la) * np.cos(lo)).ravel(),
            (np.cos(la) * np.sin(lo)).ravel(),
            np.sin(la).ravel(),
        ])
        poles = np.array([[0.0, 0.0, -1.0], [0.0, 0.0, 1.0]])
        u = np.vstack([poles[:1], ring, poles[1:]])
        u[np.abs(u) < 1e-15] = 0.0
        u /= np.linalg.norm(u, axis=1, keepdims=True)
        hs = HalfspaceIntersection(np.hstack([u, -np.ones((u.shape[0], 1))]), np.zeros(3))
        radius = float(np.max(np.linalg.norm(hs.intersections, axis=1)))
        factor = 1.0 / radius
    else:
        raise LimitsError(f"dimension must be 2 or 3, got {dim}")
    u.setflags(write=False)
    return u, factor


def directions(dim: int, sides: int) -> FloatArray:
    """The unit vectors ``u_m`` (rows) of the polygon (2D) or sphere grid (3D)."""
    return _directions_cached(int(dim), int(sides))[0]


def inscribed_factor(dim: int, sides: int) -> float:
    """``c`` such that ``{x : u_m . x <= c r}`` lies inside the ball of radius ``r``."""
    return _directions_cached(int(dim), int(sides))[1]


def polygon_rows(dim: int, sides: int, limit: float) -> tuple[FloatArray, float]:
    """``(U, rhs)`` with ``U x <= rhs`` the inscribed polytope of radius ``limit``."""
    u, c = _directions_cached(int(dim), int(sides))
    return u, c * float(limit)


def inside_polygon(x: FloatArray, dim: int, sides: int, limit: float, tol: float = 0.0) -> bool:
    """True when every row of ``x`` satisfies ``U x <= c limit + tol``."""
    u, rhs = polygon_rows(dim, sides, limit)
    return bool(np.all(np.atleast_2d(x) @ u.T <= rhs + tol))
