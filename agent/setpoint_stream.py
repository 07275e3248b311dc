"""What the agent sends to the autopilot at every setpoint tick: pure helpers.

The planner gives a plan every Δt; the setpoint stream runs much faster (≥ 10 Hz)
and whatever the solve time takes, at time t, the planned velocity at t from
the latest plan (:class:`PlanTrack`): the MILP's model has a constant
acceleration over each step (formulation.md §3, the double integrator), so the
planned velocity is linear between the plan's points. Past the plan's last
point its last velocity is held (until a new plan, or the stall rule holds).

Every setpoint is sanitised last (:func:`sanitise_velocity`): non-finite → zero,
then clipped to the vehicle's limits, so nothing NaN, infinite or over the limit
can reach the autopilot (the adapter refuses NaN too, but would then leave the
previous setpoint in force: zero is the safe answer here).

In 2D missions the planner controls x, y only; :func:`altitude_hold_vz` gives the
vertical speed that keeps the take-off altitude.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from agent.vehicle import SpeedLimits, limit_velocity
from planner.frames import Vector3

FloatArray = NDArray[np.float64]

ALTITUDE_GAIN_PER_S = 1.0
"""Proportional gain of the 2D altitude hold [(m/s) per m]."""
ALTITUDE_HOLD_VZ_MAX_M_S = 1.0
"""Largest vertical speed the 2D altitude hold asks for [m/s]."""

ZERO3: Vector3 = (0.0, 0.0, 0.0)


@dataclass(frozen=True, eq=False)
class PlanTrack:
    """A plan's velocities on the agent's clock: point k at `t0_s + k dt_s` (wall seconds)."""

    t0_s: float
    dt_s: float
    velocities: FloatArray
    """(N + 1, d) planned velocities [m/s]."""

    def __post_init__(self) -> None:
        v = np.array(self.velocities, dtype=np.float64)
        if v.ndim != 2 or v.shape[0] < 1:
            raise ValueError(f"velocities must be (N + 1, d), got shape {v.shape}")
        if not (math.isfinite(self.dt_s) and self.dt_s > 0.0):
            raise ValueError(f"dt_s must be finite and > 0, got {self.dt_s!r}")
        v.setflags(write=False)
        object.__setattr__(self, "velocities", v)

    @property
    def end_s(self) -> float:
        """Time of the plan's last point."""
        return self.t0_s + float(self.velocities.shape[0] - 1) * self.dt_s

    def velocity_at(self, t_s: float) -> FloatArray:
        """The planned velocity at `t_s`: linear between points; the first before t0, the
        last after the end."""
        v = self.velocities
        u = (t_s - self.t0_s) / self.dt_s
        if not math.isfinite(u) or u <= 0.0:
            return np.array(v[0])
        last = v.shape[0] - 1
        if u >= last:
            return np.array(v[last])
        k = math.floor(u)
        w = u - k
        return np.asarray((1.0 - w) * v[k] + w * v[k + 1])


def sanitise_velocity(velocity_enu: ArrayLike, limits: SpeedLimits) -> tuple[Vector3, str]:
    """A setpoint safe to send (3 components, ENU) and what was done: "" (nothing),
    "clipped", or "zeroed" (it was not finite or had the wrong length)."""
    try:
        v = [float(x) for x in np.asarray(velocity_enu, dtype=np.float64).ravel()]
    except (TypeError, ValueError):
        return ZERO3, "zeroed"
    if len(v) not in (2, 3) or not all(math.isfinite(x) for x in v):
        return ZERO3, "zeroed"
    limited, clipped = limit_velocity(v, limits)
    return limited, "clipped" if clipped else ""


def altitude_hold_vz(up_m: float | None, target_up_m: float | None,
                     vz_max_m_s: float = ALTITUDE_HOLD_VZ_MAX_M_S,
                     gain_per_s: float = ALTITUDE_GAIN_PER_S) -> float:
    """Vertical speed [m/s, up] that brings `up_m` back to `target_up_m` (0 if either is
    unknown)."""
    if up_m is None or target_up_m is None or not (math.isfinite(up_m)
                                                    and math.isfinite(target_up_m)):
        return 0.0
    vz = gain_per_s * (target_up_m - up_m)
    return max(-vz_max_m_s, min(vz_max_m_s, vz))


def compose_setpoint(planned: Sequence[float] | FloatArray | None, dim: int,
                     up_m: float | None, hold_up_m: float | None) -> Vector3:
    """The 3-component ENU velocity for a planned velocity (`dim` components; None: hold).

    In 2D the vertical speed holds `hold_up_m`; in 3D it is the plan's.
    """
    if planned is None:
        horizontal: tuple[float, ...] = (0.0,) * dim
    else:
        horizontal = tuple(float(x) for x in np.asarray(planned, dtype=np.float64).ravel())
    if dim == 2:
        return (horizontal[0], horizontal[1], altitude_hold_vz(up_m, hold_up_m))
    return (horizontal[0], horizontal[1], horizontal[2])


class GapMeter:
    """The largest gap between successive events (setpoints sent), on one clock."""

    def __init__(self) -> None:
        self.last_s: float | None = None
        self.max_gap_s: float | None = None
        self.count = 0

    def mark(self, t_s: float) -> float | None:
        """Record an event at `t_s`; returns the gap to the previous one (None for the first)."""
        gap = None if self.last_s is None else t_s - self.last_s
        if gap is not None:
            self.max_gap_s = gap if self.max_gap_s is None else max(self.max_gap_s, gap)
        self.last_s = t_s
        self.count += 1
        return gap

    def pause(self) -> None:
        """Forget the previous event: a deliberate pause is not a gap."""
        self.last_s = None


__all__ = [
    "ALTITUDE_GAIN_PER_S",
    "ALTITUDE_HOLD_VZ_MAX_M_S",
    "GapMeter",
    "PlanTrack",
    "altitude_hold_vz",
    "compose_setpoint",
    "sanitise_velocity",
]
