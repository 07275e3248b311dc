"""The point-mass vehicle model (formulation.md §3).

Pure functions on numpy arrays: state and `dt` in, new state out. No clocks.
They work in any Cartesian frame and any dimension (2 or 3), as long as all
vectors share it.

- `double_integrator_step`: the planner's discrete model, corrected eq. (9).
- `track_velocity`: how the simulated autopilot follows a velocity setpoint:
  accelerate straight towards it at no more than `a_max` (Euclidean), and cruise
  once it is reached. Exact for a setpoint held constant over `dt`.
- `approach_velocity`: a velocity command that brings the vehicle to rest at a
  target point without overshoot (used for take-off, hold and landing).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray

FloatArray = NDArray[np.float64]


class PointMassError(ValueError):
    """An argument to the point-mass model is not finite or out of range."""


class PointMassState(NamedTuple):
    """Position and velocity, in the same frame (m, m/s)."""

    position: FloatArray
    velocity: FloatArray


def _vector(name: str, value: ArrayLike) -> FloatArray:
    arr = np.array(value, dtype=np.float64)
    if arr.ndim != 1:
        raise PointMassError(f"{name} must be a 1-D vector, got shape {arr.shape}")
    if not all(map(math.isfinite, arr.tolist())):  # faster than numpy for 2-3 components
        raise PointMassError(f"{name} must be finite, got {arr.tolist()}")
    return arr


def _scalar(name: str, value: float, *, positive: bool) -> float:
    x = float(value)
    if not math.isfinite(x) or x < 0.0 or (positive and x == 0.0):
        bound = "> 0" if positive else ">= 0"
        raise PointMassError(f"{name} must be finite and {bound}, got {value!r}")
    return x


def _norm(vector: FloatArray) -> float:
    return math.sqrt(float(np.dot(vector, vector)))


def _same_shape(**vectors: FloatArray) -> None:
    shapes = {v.shape for v in vectors.values()}
    if len(shapes) > 1:
        detail = ", ".join(f"{k}{v.shape}" for k, v in vectors.items())
        raise PointMassError(f"vectors must have the same length: {detail}")


def clip_norm(vector: ArrayLike, limit: float) -> FloatArray:
    """`vector` scaled down, if needed, so that its Euclidean norm is at most `limit`."""
    vec = _vector("vector", vector)
    lim = _scalar("limit", limit, positive=False)
    norm = _norm(vec)
    if norm <= lim:
        return vec
    return vec * (lim / norm)


def double_integrator_step(
    position: ArrayLike, velocity: ArrayLike, acceleration: ArrayLike, dt: float
) -> PointMassState:
    """One step of the discrete double integrator, eq. (9) as corrected in formulation.md §3:

        p_{k+1} = p_k + Δt v_k + (Δt²/2) a_k
        v_{k+1} = v_k + Δt a_k
    """
    p = _vector("position", position)
    v = _vector("velocity", velocity)
    a = _vector("acceleration", acceleration)
    _same_shape(position=p, velocity=v, acceleration=a)
    h = _scalar("dt", dt, positive=False)
    return PointMassState(p + h * v + 0.5 * h * h * a, v + h * a)


def track_velocity(
    position: ArrayLike,
    velocity: ArrayLike,
    velocity_setpoint: ArrayLike,
    a_max: float,
    dt: float,
    v_max: float | None = None,
) -> PointMassState:
    """Follow a velocity setpoint for `dt` with at most `a_max` of acceleration.

    The setpoint is first clipped to `v_max` (if given). The vehicle accelerates at
    `a_max` along `setpoint - velocity`, a fixed direction, so its velocity moves
    on a straight line towards the setpoint; if it gets there within `dt` it
    cruises at the setpoint for the rest of the step. Both phases are integrated
    exactly, so the result does not depend on how `dt` is subdivided.
    """
    p = _vector("position", position)
    v = _vector("velocity", velocity)
    target = _vector("velocity_setpoint", velocity_setpoint)
    _same_shape(position=p, velocity=v, velocity_setpoint=target)
    a_lim = _scalar("a_max", a_max, positive=True)
    h = _scalar("dt", dt, positive=False)
    if v_max is not None:
        target = clip_norm(target, _scalar("v_max", v_max, positive=False))

    dv = target - v
    gap = _norm(dv)
    if gap <= a_lim * h:
        # Reach the setpoint after t1 <= dt, then cruise.
        t1 = gap / a_lim
        accel = dv / t1 if t1 > 0.0 else np.zeros_like(v)
        p_new = p + t1 * v + 0.5 * t1 * t1 * accel + (h - t1) * target
        return PointMassState(p_new, target.copy())
    accel = dv * (a_lim / gap)
    return double_integrator_step(p, v, accel, h)


def approach_velocity(
    position: ArrayLike,
    target: ArrayLike,
    v_max: float,
    a_max: float,
    gain: float = 2.0,
) -> FloatArray:
    """Velocity command towards `target` that stops there without overshoot.

    Its magnitude is `min(v_max, sqrt(a_max d), gain d)` at distance `d`:
    `sqrt(2 a d)` would be the time-optimal braking curve; half of that deceleration
    is kept as margin so a vehicle tracking the command with `a_max` always brakes
    in time, and the linear term gives an exponential, chatter-free final approach
    (stable for `gain * dt < 1`).
    """
    p = _vector("position", position)
    goal = _vector("target", target)
    _same_shape(position=p, target=goal)
    speed_lim = _scalar("v_max", v_max, positive=False)
    a_lim = _scalar("a_max", a_max, positive=True)
    k = _scalar("gain", gain, positive=True)
    offset = goal - p
    dist = _norm(offset)
    if dist == 0.0:
        return np.zeros_like(p)
    speed = min(speed_lim, math.sqrt(a_lim * dist), k * dist)
    return offset * (speed / dist)


def stopping_point(position: ArrayLike, velocity: ArrayLike, a_max: float) -> FloatArray:
    """Where the vehicle comes to rest braking straight at `a_max`: p + v|v| / (2 a_max)."""
    p = _vector("position", position)
    v = _vector("velocity", velocity)
    _same_shape(position=p, velocity=v)
    a_lim = _scalar("a_max", a_max, positive=True)
    return p + v * (_norm(v) / (2.0 * a_lim))
