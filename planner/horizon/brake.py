"""The last resort and the final guard: braking plans, limit-safe rollouts, setpoint sanitising.

Everything here works on the Euclidean limits directly (not on the polygons),
so its outputs are within ``v_max`` and ``a_max`` whatever came in.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from planner.horizon.types import Setpoint, VehicleLimits

FloatArray = NDArray[np.float64]

_SHRINK = 1.0 - 1e-9
"""Clipped vectors end this fraction inside the limit, so float rounding never lands outside."""


def clip_vector(x: FloatArray, limit: float) -> FloatArray:
    """``x`` scaled down so that ``|x| <= limit``; zero when ``x`` is not finite.

    A huge finite ``x`` (its squares overflow) is clipped along itself like any other,
    through the norm of ``x / max|x_i|``, not turned into zero with a warning.
    """
    if not np.all(np.isfinite(x)):
        return np.zeros_like(x)
    with np.errstate(over="ignore"):
        n = float(np.linalg.norm(x))
    if math.isinf(n):
        unit = x / float(np.max(np.abs(x)))
        return unit * (limit * _SHRINK / float(np.linalg.norm(unit)))
    if n <= limit * _SHRINK:
        return x.copy()
    return x * (limit * _SHRINK / n)


def clip_velocity(v: FloatArray, limits: VehicleLimits) -> FloatArray:
    """Within ``v_max`` (Euclidean) and, in 3D, the climb and descent rates."""
    out = clip_vector(v, limits.v_max)
    if out.shape[0] == 3:
        out[2] = min(max(out[2], -limits.descent * _SHRINK), limits.climb * _SHRINK)
    return out


def sanitise_setpoint(velocity: FloatArray, acceleration: FloatArray, limits: VehicleLimits
                      ) -> Setpoint:
    """The final guard: a finite setpoint within every limit (architecture.md)."""
    v = clip_velocity(np.asarray(velocity, dtype=np.float64), limits)
    a = clip_vector(np.asarray(acceleration, dtype=np.float64), limits.a_max)
    return Setpoint(v, a)


def _velocity_ok(v: FloatArray, limits: VehicleLimits, scale: float = 1.0) -> bool:
    """Within the limits, each × `scale` (`_SHRINK`: a hair inside, so that a norm taken
    another way, with its own rounding, is within them too)."""
    if float(np.linalg.norm(v)) > limits.v_max * scale:
        return False
    return not (v.shape[0] == 3 and (v[2] > limits.climb * scale
                                     or v[2] < -limits.descent * scale))


def safe_rollout(p0: FloatArray, v0: FloatArray, acc: FloatArray, limits: VehicleLimits,
                 dt: float, floor_z: float | None = None
                 ) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Roll the double integrator (eq. 9) out from ``(p0, v0)`` with ``acc`` made safe.

    Each ``a_k`` is (in 3D with ``floor_z``, first raised so the next sample is not
    below the floor, as far as ``a_max`` allows, then) clipped to ``a_max`` and
    shortened (same direction) until ``v_{k+1}`` is within the speed, climb and
    descent limits; if ``v_k`` itself is beyond them (only from an initial state beyond
    them, and then for as many steps as braking at ``a_max`` takes), the vehicle
    brakes instead.
    """
    n, d = acc.shape
    pos = np.empty((n + 1, d))
    vel = np.empty((n + 1, d))
    out = np.empty((n, d))
    pos[0] = p0
    vel[0] = v0
    a_lim = limits.a_max * _SHRINK
    for k in range(n):
        v = vel[k]
        a = acc[k].copy()
        if floor_z is not None and d == 3:
            need = 2.0 * (floor_z - pos[k][2] - dt * v[2]) / (dt * dt)
            a[2] = max(a[2], min(need, a_lim))
        a = clip_vector(a, a_lim)
        if not _velocity_ok(v, limits):
            a = _brake_accel(v, a_lim, dt)
        elif not _velocity_ok(v + dt * a, limits, _SHRINK):
            lo, hi = 0.0, 1.0
            for _ in range(40):  # bisection on the step length; t = 0 is feasible
                mid = 0.5 * (lo + hi)
                # the very expression `vel[k + 1]` is computed with below, a hair inside
                # the limits: the bound that passed is the one kept, whatever the rounding
                if _velocity_ok(v + dt * (a * mid), limits, _SHRINK):
                    lo = mid
                else:
                    hi = mid
            a = a * lo
        out[k] = a
        vel[k + 1] = v + dt * a
        pos[k + 1] = pos[k] + dt * v + 0.5 * dt * dt * a
    return pos, vel, out


def _brake_accel(v: FloatArray, a_lim: float, dt: float) -> FloatArray:
    speed = float(np.linalg.norm(v))
    if speed == 0.0 or not math.isfinite(speed):
        return np.zeros_like(v)
    return -v * (min(a_lim, speed / dt) / speed)


def brake_plan(p0: FloatArray, v0: FloatArray, limits: VehicleLimits, dt: float, horizon: int
               ) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Decelerate along ``-v`` at up to ``a_max`` to a stop, then hold (the last resort)."""
    d = p0.shape[0]
    pos = np.empty((horizon + 1, d))
    vel = np.empty((horizon + 1, d))
    acc = np.empty((horizon, d))
    pos[0] = p0
    vel[0] = v0
    a_lim = limits.a_max * _SHRINK
    for k in range(horizon):
        a = _brake_accel(vel[k], a_lim, dt)
        acc[k] = a
        vel[k + 1] = vel[k] + dt * a
        pos[k + 1] = pos[k] + dt * vel[k] + 0.5 * dt * dt * a
    return pos, vel, acc
