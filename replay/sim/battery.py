"""The simulated vehicle's battery: charge drained by flight, voltage and current from it.

No sockets and no clocks: `Battery.step` is given the time step and the flight state
(`replay.sim.autopilot` calls it from each physics step). The model, deliberately simple:

- **Capacity** is stated as *endurance*: seconds of flight at full speed from a full
  battery (the scenario vehicle's ``endurance``; :data:`DEFAULT_ENDURANCE_S` when it has
  none). The charge is a fraction of full, 0 … 1, never below 0.
- **Drain** per second, as a fraction of full:
  in the air ``(1 / endurance) · (0.7 + 0.3 · min(1, |v| / v_max)²)`` (hovering costs
  :data:`HOVER_SHARE` = 70 % of full-speed flight, the rest grows with the square of the
  speed); armed on the ground :data:`IDLE_SHARE` = 10 % of full-speed flight (motors at
  idle); disarmed nothing.
- **Voltage** is a 4S LiPo's open-circuit curve over the charge (:data:`CELL_CURVE`,
  piecewise linear, 3.50 V a cell empty to 4.20 V full: 14.0 → 16.8 V a pack), no sag.
- **Current** is what drains the charge: ``drain · capacity`` with a nominal
  :data:`CAPACITY_AH` (5 Ah: 15 A at full speed for a 1200 s endurance).
- **Time remaining** is the charge over the drain rate, smoothed over
  :data:`RATE_TIME_CONSTANT_S` so a speed change does not make it jump; None (MAVLink's
  "unknown", 0) when nothing drains.
- **Charge state** follows PX4's default thresholds (``BAT_LOW_THR`` 15 %,
  ``BAT_CRIT_THR`` 7 %, ``BAT_EMERGEN_THR`` 5 %); at 0 % the autopilot lands, as PX4's
  emergency battery failsafe does.

Times are simulation seconds (the physics' time base).
"""

from __future__ import annotations

import math
from enum import IntEnum
from itertools import pairwise

DEFAULT_ENDURANCE_S = 1200.0
"""Full-speed flight time of a vehicle whose scenario gives no ``endurance`` [s]."""
HOVER_SHARE = 0.7
"""Drain hovering, as a share of the drain at full speed."""
IDLE_SHARE = 0.1
"""Drain armed on the ground, as a share of the drain at full speed."""
CAPACITY_AH = 5.0
"""Nominal capacity, for the current [Ah]."""
CELLS = 4
CELL_CURVE: tuple[tuple[float, float], ...] = (
    (0.0, 3.50), (0.05, 3.60), (0.10, 3.68), (0.20, 3.74), (0.50, 3.85), (0.80, 4.00),
    (1.0, 4.20),
)
"""(charge, cell voltage [V]) of a LiPo at rest, increasing in both."""
RATE_TIME_CONSTANT_S = 10.0
"""Smoothing of the drain rate behind the time-remaining estimate [s]."""
LOW_THRESHOLD = 0.15
CRITICAL_THRESHOLD = 0.07
EMERGENCY_THRESHOLD = 0.05


class BatteryModelError(ValueError):
    """A battery setting or start charge is out of range."""


class ChargeState(IntEnum):
    """MAVLink MAV_BATTERY_CHARGE_STATE (the values the model reports)."""

    OK = 1
    LOW = 2
    CRITICAL = 3
    EMERGENCY = 4


def drain_per_s(endurance_s: float, *, armed: bool, in_air: bool, speed_m_s: float,
                v_max_m_s: float) -> float:
    """The drain rate [fraction of full per second] in a given flight state."""
    if not armed:
        return 0.0
    full = 1.0 / endurance_s
    if not in_air:
        return IDLE_SHARE * full
    ratio = min(1.0, abs(speed_m_s) / v_max_m_s) if math.isfinite(speed_m_s) else 1.0
    return full * (HOVER_SHARE + (1.0 - HOVER_SHARE) * ratio * ratio)


def cell_voltage(charge: float) -> float:
    """A cell's voltage at `charge` (clamped to 0 … 1), from :data:`CELL_CURVE`."""
    c = min(max(charge, 0.0), 1.0) if math.isfinite(charge) else 0.0
    for (c0, v0), (c1, v1) in pairwise(CELL_CURVE):
        if c <= c1:
            return v0 + (v1 - v0) * (c - c0) / (c1 - c0)
    return CELL_CURVE[-1][1]


def charge_state(charge: float) -> ChargeState:
    if charge <= EMERGENCY_THRESHOLD:
        return ChargeState.EMERGENCY
    if charge <= CRITICAL_THRESHOLD:
        return ChargeState.CRITICAL
    if charge <= LOW_THRESHOLD:
        return ChargeState.LOW
    return ChargeState.OK


class Battery:
    """One battery: `step` drains it; the properties read it. All values finite."""

    def __init__(self, endurance_s: float | None = None, charge: float = 1.0) -> None:
        endurance = DEFAULT_ENDURANCE_S if endurance_s is None else endurance_s
        if not isinstance(endurance, int | float) or not math.isfinite(endurance) \
                or endurance <= 0.0:
            raise BatteryModelError(f"endurance must be a finite number > 0 s, got "
                                    f"{endurance_s!r}")
        if not isinstance(charge, int | float) or not math.isfinite(charge) \
                or not 0.0 <= charge <= 1.0:
            raise BatteryModelError(f"start charge must be within 0 … 1, got {charge!r}")
        self.endurance_s = float(endurance)
        self.charge = float(charge)
        self.rate_per_s = 0.0
        """The drain at the latest step [fraction of full / s]."""
        self._smoothed_rate = 0.0

    def step(self, dt_s: float, *, armed: bool, in_air: bool, speed_m_s: float,
             v_max_m_s: float) -> None:
        """Drain for `dt_s` seconds in the given flight state."""
        if not math.isfinite(dt_s) or dt_s <= 0.0:
            return
        rate = drain_per_s(self.endurance_s, armed=armed, in_air=in_air,
                           speed_m_s=speed_m_s, v_max_m_s=v_max_m_s)
        self.rate_per_s = rate
        self.charge = max(0.0, self.charge - rate * dt_s)
        if rate == 0.0 or self._smoothed_rate == 0.0:
            self._smoothed_rate = rate
        else:
            alpha = min(1.0, dt_s / RATE_TIME_CONSTANT_S)
            self._smoothed_rate += (rate - self._smoothed_rate) * alpha

    @property
    def empty(self) -> bool:
        return self.charge <= 0.0

    @property
    def voltage_v(self) -> float:
        return CELLS * cell_voltage(self.charge)

    @property
    def current_a(self) -> float:
        return self.rate_per_s * CAPACITY_AH * 3600.0

    @property
    def consumed_mah(self) -> float:
        """Charge used from full [mAh] (what a full battery would have given so far)."""
        return (1.0 - self.charge) * CAPACITY_AH * 1000.0

    @property
    def time_remaining_s(self) -> float | None:
        """Seconds left at the (smoothed) drain rate; None when nothing drains."""
        if self._smoothed_rate <= 0.0:
            return None
        return self.charge / self._smoothed_rate

    @property
    def state(self) -> ChargeState:
        return charge_state(self.charge)
