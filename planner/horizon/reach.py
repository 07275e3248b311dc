"""Boxes the vehicle can reach within the horizon: outer bounds for pruning and big-M.

With ``|v| <= v_max`` and ``|a| <= a_max`` (Euclidean, so also per axis) the
double integrator (corrected eq. 9) gives, per axis ``i`` and step ``k >= 1``:

- speed:  ``p_k - p_0 = Δt (v_0 / 2 + v_1 + ... + v_{k-1} + v_k / 2)``, so
  ``p_k - p_0 ∈ Δt v_0 / 2 ± Δt (k - 1/2) v_max`` (in 3D ``z`` uses the climb and
  descent rates);
- acceleration: ``p_k - p_0 - k Δt v_0 ∈ ± a_max (k Δt)² / 2``;
- velocity: ``v_k ∈ v_0 ± k Δt a_max``, and ``|v_k,i| <= v_max``.

Every bound holds for every feasible plan, so anything outside these boxes
cannot matter to the MILP (sound pruning) and ``M`` computed over them is valid.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from planner.horizon.types import VehicleLimits

FloatArray = NDArray[np.float64]


@dataclass(frozen=True, eq=False)
class ReachBoxes:
    """Per-step outer bounds, row ``k`` for step ``k = 0 .. N``."""

    p_lo: FloatArray
    p_hi: FloatArray
    v_lo: FloatArray
    v_hi: FloatArray
    empty: bool
    """Some bound is empty: no plan satisfies the limits (e.g. ``|v_0| >> v_max``)."""


def reach_boxes(
    p0: FloatArray, v0: FloatArray, limits: VehicleLimits, dt: float, horizon: int,
    floor_z: float | None = None,
) -> ReachBoxes:
    """Outer boxes of positions and velocities at steps ``0 .. N``.

    ``floor_z`` raises the lower z bound for ``k >= 1`` (only pass it when ``p_0``
    is above the floor; below it, the floor is a soft recovery constraint).
    """
    d = p0.shape[0]
    k = np.arange(horizon + 1, dtype=np.float64)[:, None]
    vmax = np.full(d, limits.v_max)
    vmin = -vmax.copy()
    if d == 3:
        vmax[2] = limits.climb
        vmin[2] = -limits.descent
    half = np.maximum(k - 0.5, 0.0)
    lo_v = p0 + dt * (0.5 * v0 * (k > 0) + half * vmin)
    hi_v = p0 + dt * (0.5 * v0 * (k > 0) + half * vmax)
    acc = 0.5 * limits.a_max * (k * dt) ** 2
    lo_a = p0 + k * dt * v0 - acc
    hi_a = p0 + k * dt * v0 + acc
    p_lo = np.maximum(lo_v, lo_a)
    p_hi = np.minimum(hi_v, hi_a)
    if floor_z is not None and d == 3:
        p_lo[1:, 2] = np.maximum(p_lo[1:, 2], floor_z)
    dv = k * dt * limits.a_max
    v_lo = np.maximum(v0 - dv, vmin)
    v_hi = np.minimum(v0 + dv, vmax)
    v_lo[0] = v0
    v_hi[0] = v0
    p_lo[0] = p0
    p_hi[0] = p0
    empty = bool(np.any(p_lo[1:] > p_hi[1:]) or np.any(v_lo[1:] > v_hi[1:]))
    return ReachBoxes(p_lo, p_hi, v_lo, v_hi, empty)


def tube_boxes(reach: ReachBoxes, ref_positions: FloatArray, half_width: float,
               a_max: float, dt: float) -> ReachBoxes:
    """``reach`` cut down to ``ref_k ± r_k``, ``r_k = max(half_width k / N, a_max Δt²)``.

    ``ref`` is a plan the vehicle can fly from ``p_0`` (the shifted previous plan), so
    ``ref_k`` lies in ``reach_k`` and every cut box is non-empty: the MILP keeps at least
    the plans near the one it flew last. An axis whose cut would be empty (only through
    rounding) keeps its reachable bounds. Velocities are not cut.
    """
    n = ref_positions.shape[0] - 1
    k = np.arange(n + 1, dtype=np.float64)[:, None]
    r = np.maximum(half_width * k / max(n, 1), a_max * dt * dt)
    lo = np.maximum(reach.p_lo, ref_positions - r)
    hi = np.minimum(reach.p_hi, ref_positions + r)
    bad = lo > hi
    lo = np.where(bad, reach.p_lo, lo)
    hi = np.where(bad, reach.p_hi, hi)
    lo[0] = reach.p_lo[0]
    hi[0] = reach.p_hi[0]
    return ReachBoxes(lo, hi, reach.v_lo, reach.v_hi, reach.empty)


def steps_near(reach: ReachBoxes, point: FloatArray, tol: float) -> NDArray[np.bool_]:
    """``(N+1,)``: step ``k``'s position box comes within ``tol`` (∞-norm) of ``point``,
    so a plan may be within ``tol`` of it at step ``k`` (eqs. 19-20 can be met there)."""
    return np.asarray(np.all((point >= reach.p_lo - tol) & (point <= reach.p_hi + tol),
                             axis=1))


def big_m_to(reach: ReachBoxes, point: FloatArray, tol: float) -> FloatArray:
    """``(N+1, d)``: how far each step's box reaches beyond ``point ± tol`` per axis, the
    tight ``M`` of ``|p_k - point|_∞ <= tol + M (1 - g_k)`` (eqs. 19-20)."""
    return np.asarray(np.maximum(np.maximum(reach.p_hi - point, point - reach.p_lo) - tol,
                                 0.0))


def box_min_dot(a: FloatArray, lo: FloatArray, hi: FloatArray) -> FloatArray:
    """Row-wise ``min over the box [lo, hi] of a . p`` for ``(n, d)`` arrays."""
    return np.asarray(np.sum(np.where(a > 0.0, a * lo, a * hi), axis=-1))


def box_max_dot(a: FloatArray, lo: FloatArray, hi: FloatArray) -> FloatArray:
    """Row-wise ``max over the box [lo, hi] of a . p``."""
    return np.asarray(np.sum(np.where(a > 0.0, a * hi, a * lo), axis=-1))
