"""A PX4-like autopilot around the point-mass model: modes, arming, failsafe, physics.

No sockets and no clocks: commands come in as method calls, time as arguments
(`sim_s` for the physics, `link_s` for the offboard-loss timeout). The MAVLink
front end (`replay.sim.mavlink_vehicle`) decodes messages into these calls. Every
vector is local NED in metres (north, east, down) about the simulation origin.

The behaviour follows PX4 where it matters to an offboard companion computer:

- take-off climbs to `MIS_TAKEOFF_ALT` above the ground at `MPC_TKO_SPEED`,
  then holds (AUTO/LOITER);
- OFFBOARD can only be entered while setpoints are flowing (one received in the
  last `COM_OF_LOSS_T`); in OFFBOARD, no valid setpoint for `COM_OF_LOSS_T`
  switches to AUTO/LOITER at the braking point, and counts a failsafe;
- setpoints with NaN or infinity in a used field are refused, never applied;
- velocity setpoints are limited to the vehicle's speed limits and tracked with
  at most `a_max` of acceleration (`planner.pointmass.track_velocity`);
- landing descends at `MPC_LAND_SPEED`; on the ground it disarms after
  `COM_DISARM_LAND`; armed on the ground without taking off it disarms after
  `COM_DISARM_PRFLT` (negative disables either);
- Position (POSCTL) is flown without sticks: it holds like AUTO/LOITER;
- any mode change out of OFFBOARD leaves it at once (whoever asks), and setpoints are
  then not flown until OFFBOARD is requested again;
- with a battery (`replay.sim.battery`), each physics step drains it; at 0 % in the air
  it lands (PX4's emergency battery failsafe, counted in `battery_failsafes`); an
  empty battery cannot arm.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from enum import Enum, IntEnum

import numpy as np

from planner.pointmass import (
    FloatArray,
    approach_velocity,
    double_integrator_step,
    stopping_point,
    track_velocity,
)
from replay.sim.battery import Battery

GRAVITY_M_S2 = 9.80665
_GROUND_TOL_M = 0.02
_TAKEOFF_ACCEPT_M = 0.1
_RTL_ACCEPT_M = 0.3
_HAS_FLOWN_M = 0.1


class VehicleModelError(ValueError):
    """A vehicle setting or start state is out of range."""


class Mode(Enum):
    """PX4 flight modes the vehicle flies: value is (main mode, sub mode)."""

    POSCTL = (3, 0)
    READY = (4, 1)
    TAKEOFF = (4, 2)
    LOITER = (4, 3)
    RTL = (4, 5)
    LAND = (4, 6)
    OFFBOARD = (6, 0)

    @property
    def custom_mode(self) -> int:
        """PX4's HEARTBEAT `custom_mode`: main mode in bits 16-23, sub mode in 24-31."""
        main, sub = self.value
        return (main << 16) | (sub << 24)

    @classmethod
    def from_px4(cls, main: int, sub: int) -> Mode | None:
        """The mode for a PX4 (main, sub) pair; OFFBOARD ignores the sub mode; None if unknown."""
        if main == 6:
            return cls.OFFBOARD
        for mode in cls:
            if mode.value == (main, sub):
                return mode
        return None

    @classmethod
    def from_custom_mode(cls, custom_mode: int) -> Mode | None:
        """Inverse of `custom_mode`."""
        return cls.from_px4((custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF)


class LandedState(IntEnum):
    """MAVLink MAV_LANDED_STATE."""

    UNDEFINED = 0
    ON_GROUND = 1
    IN_AIR = 2
    TAKEOFF = 3
    LANDING = 4


class CommandResult(IntEnum):
    """MAVLink MAV_RESULT."""

    ACCEPTED = 0
    TEMPORARILY_REJECTED = 1
    DENIED = 2
    UNSUPPORTED = 3
    FAILED = 4


@dataclass(frozen=True)
class ParamSpec:
    """A REAL32 parameter: default, and the range a PARAM_SET must fall in."""

    default: float
    minimum: float
    maximum: float
    unit: str


# The parameters the vehicle serves over the parameter protocol (PX4 names and defaults).
PARAMS: Mapping[str, ParamSpec] = {
    "MIS_TAKEOFF_ALT": ParamSpec(2.5, 0.0, 80.0, "m"),
    "COM_OF_LOSS_T": ParamSpec(1.0, 0.0, 60.0, "s"),
    "MPC_TKO_SPEED": ParamSpec(1.5, 0.1, 5.0, "m/s"),
    "MPC_LAND_SPEED": ParamSpec(0.7, 0.1, 5.0, "m/s"),
    "MPC_XY_CRUISE": ParamSpec(5.0, 0.1, 20.0, "m/s"),
    "COM_DISARM_LAND": ParamSpec(2.0, -1.0, 20.0, "s"),
    "COM_DISARM_PRFLT": ParamSpec(10.0, -1.0, 30.0, "s"),
}


@dataclass(frozen=True)
class VehicleLimits:
    """The vehicle's physical limits.

    v_max_m_s: speed limit, Euclidean over all axes (m/s, > 0).
    a_max_m_s2: acceleration limit, Euclidean (m/s², > 0).
    vz_up_max_m_s / vz_down_max_m_s: climb / descent rate limits (m/s, > 0);
        None means `v_max_m_s`.
    yaw_rate_max_deg_s: how fast the heading turns to its setpoint (deg/s, > 0).
    """

    v_max_m_s: float = 5.0
    a_max_m_s2: float = 3.0
    vz_up_max_m_s: float | None = None
    vz_down_max_m_s: float | None = None
    yaw_rate_max_deg_s: float = 90.0

    def __post_init__(self) -> None:
        for name in ("v_max_m_s", "a_max_m_s2", "vz_up_max_m_s", "vz_down_max_m_s",
                     "yaw_rate_max_deg_s"):
            value = getattr(self, name)
            if value is None and name.startswith("vz_"):
                continue
            if not isinstance(value, int | float) or not math.isfinite(value) or value <= 0:
                raise VehicleModelError(f"{name} must be a finite number > 0, got {value!r}")

    @property
    def vz_up(self) -> float:
        return self.v_max_m_s if self.vz_up_max_m_s is None else self.vz_up_max_m_s

    @property
    def vz_down(self) -> float:
        return self.v_max_m_s if self.vz_down_max_m_s is None else self.vz_down_max_m_s


def _wrap_pi(angle: float) -> float:
    return (angle + math.pi) % (2.0 * math.pi) - math.pi


def _finite(values: Sequence[float]) -> bool:
    return all(math.isfinite(x) for x in values)


class PointMassAutopilot:
    """The autopilot's state machine and physics, advanced explicitly in time.

    `start_ned_m` is where the vehicle stands; its `down` is the ground level, and
    it is also the home position.
    """

    def __init__(
        self,
        start_ned_m: Sequence[float],
        limits: VehicleLimits | None = None,
        params: Mapping[str, float] | None = None,
        physics_dt_s: float = 0.01,
        battery: Battery | None = None,
    ) -> None:
        """``battery``: drained by the flight; None flies on an ideal supply (no drain)."""
        if len(start_ned_m) != 3 or not _finite(start_ned_m):
            raise VehicleModelError(f"start_ned_m must be 3 finite numbers, got {start_ned_m!r}")
        if not math.isfinite(physics_dt_s) or physics_dt_s <= 0.0:
            raise VehicleModelError(f"physics_dt_s must be finite and > 0, got {physics_dt_s!r}")
        self.limits = limits or VehicleLimits()
        self.physics_dt_s = float(physics_dt_s)
        self.params: dict[str, float] = {name: spec.default for name, spec in PARAMS.items()}
        for name, value in (params or {}).items():
            if not self.set_param(name, value):
                raise VehicleModelError(f"parameter {name}={value!r} is unknown or out of range")

        self.home_ned_m: FloatArray = np.array(start_ned_m, dtype=np.float64)
        self.ground_down_m = float(start_ned_m[2])
        self.position: FloatArray = self.home_ned_m.copy()
        self.velocity: FloatArray = np.zeros(3)
        self.acceleration: FloatArray = np.zeros(3)
        self.yaw_rad = 0.0
        self.sim_s = 0.0

        self.armed = False
        self.mode = Mode.LOITER
        self.landed_state = LandedState.ON_GROUND
        self.failsafe_count = 0
        self.offboard_lost = False
        self.battery = battery
        self.battery_failsafes = 0

        self._has_flown = False
        self._ground_since_s: float | None = None
        self._armed_at_s = 0.0
        self._target: FloatArray = self.position.copy()  # hold / take-off / RTL target
        self._land_ne: FloatArray = self.position[:2].copy()
        self._cruise_m_s: float | None = None

        self._sp_velocity: FloatArray | None = None
        self._sp_position: FloatArray | None = None
        self._sp_yaw: float | None = None
        self._yaw_target: float | None = None
        self.last_setpoint_link_s: float | None = None

    # ---- parameters ----------------------------------------------------------------

    def set_param(self, name: str, value: float) -> bool:
        """Set a parameter; False (and no change) if unknown, not finite or out of range."""
        spec = PARAMS.get(name)
        if spec is None or not math.isfinite(value):
            return False
        if not spec.minimum <= value <= spec.maximum:
            return False
        self.params[name] = float(value)
        return True

    # ---- queries -------------------------------------------------------------------

    @property
    def on_ground(self) -> bool:
        return bool(self.position[2] >= self.ground_down_m - _GROUND_TOL_M
                    and self.velocity[2] >= -0.05)

    @property
    def altitude_above_ground_m(self) -> float:
        return self.ground_down_m - float(self.position[2])

    def setpoint_fresh(self, link_s: float) -> bool:
        """Whether a valid setpoint arrived within the last COM_OF_LOSS_T (link time)."""
        last = self.last_setpoint_link_s
        return last is not None and link_s - last <= self.params["COM_OF_LOSS_T"]

    # ---- commands ------------------------------------------------------------------

    def arm(self, force: bool = False) -> CommandResult:
        if self.armed:
            return CommandResult.ACCEPTED
        if not force and not self.on_ground:
            return CommandResult.DENIED
        if not force and self.battery is not None and self.battery.empty:
            return CommandResult.DENIED
        self.armed = True
        self._armed_at_s = self.sim_s
        self._has_flown = False
        self._ground_since_s = None
        if self.mode in (Mode.LAND, Mode.RTL, Mode.TAKEOFF):
            self._enter_hold(at=self.position)
        return CommandResult.ACCEPTED

    def disarm(self, force: bool = False) -> CommandResult:
        if not self.armed:
            return CommandResult.ACCEPTED
        if not force and not self.on_ground:
            return CommandResult.DENIED
        self.armed = False
        return CommandResult.ACCEPTED

    def set_mode(self, mode: Mode, link_s: float) -> CommandResult:
        if mode is Mode.OFFBOARD:
            if not self.setpoint_fresh(link_s):
                return CommandResult.DENIED
            self.mode = Mode.OFFBOARD
            self.offboard_lost = False
            return CommandResult.ACCEPTED
        if mode in (Mode.LOITER, Mode.POSCTL):
            self._enter_hold()
            self.mode = mode
            return CommandResult.ACCEPTED
        if mode is Mode.TAKEOFF:
            return self.takeoff()
        if mode is Mode.LAND:
            return self.land()
        if mode is Mode.RTL:
            return self.return_to_launch()
        return CommandResult.DENIED

    def takeoff(self, altitude_m: float | None = None) -> CommandResult:
        """Climb to `altitude_m` above the ground (MIS_TAKEOFF_ALT if None or NaN)."""
        if not self.armed:
            return CommandResult.DENIED
        alt = self.params["MIS_TAKEOFF_ALT"]
        if altitude_m is not None and math.isfinite(altitude_m):
            if altitude_m <= 0.0:
                return CommandResult.DENIED
            alt = float(altitude_m)
        self._target = np.array(
            [self.position[0], self.position[1], self.ground_down_m - alt], dtype=np.float64
        )
        self.mode = Mode.TAKEOFF
        return CommandResult.ACCEPTED

    def land(self) -> CommandResult:
        self._land_ne = self._braking_point()[:2]
        self.mode = Mode.LAND
        return CommandResult.ACCEPTED

    def return_to_launch(self) -> CommandResult:
        if not self.armed or self.on_ground:
            return CommandResult.DENIED
        self._target = np.array(
            [self.home_ned_m[0], self.home_ned_m[1], min(self.position[2], self.ground_down_m)]
        )
        self.mode = Mode.RTL
        return CommandResult.ACCEPTED

    def reposition(self, target_ned_m: Sequence[float]) -> CommandResult:
        """Fly to `target_ned_m` and hold there (AUTO/LOITER); NaN components keep the current."""
        if not self.armed or self.on_ground or len(target_ned_m) != 3:
            return CommandResult.DENIED
        target = np.array(
            [t if math.isfinite(t) else float(p) for t, p in zip(target_ned_m, self.position,
                                                              strict=True)]
        )
        target[2] = min(target[2], self.ground_down_m)
        self.mode = Mode.LOITER
        self._target = target
        return CommandResult.ACCEPTED

    def set_cruise_speed(self, speed_m_s: float) -> CommandResult:
        if not math.isfinite(speed_m_s) or speed_m_s <= 0.0:
            return CommandResult.DENIED
        self._cruise_m_s = float(speed_m_s)
        return CommandResult.ACCEPTED

    def offboard_velocity(
        self, velocity_ned_m_s: Sequence[float], yaw_rad: float | None, link_s: float
    ) -> bool:
        """A velocity setpoint (m/s, NED), optional yaw (rad, NED). False if refused."""
        used = [*velocity_ned_m_s] + ([] if yaw_rad is None else [yaw_rad])
        if len(velocity_ned_m_s) != 3 or not _finite(used):
            return False
        self._sp_velocity = np.array(velocity_ned_m_s, dtype=np.float64)
        self._sp_position = None
        self._accept_setpoint(yaw_rad, link_s)
        return True

    def offboard_position(
        self, position_ned_m: Sequence[float], yaw_rad: float | None, link_s: float
    ) -> bool:
        """A position setpoint (m, NED), optional yaw (rad, NED). False if refused."""
        used = [*position_ned_m] + ([] if yaw_rad is None else [yaw_rad])
        if len(position_ned_m) != 3 or not _finite(used):
            return False
        self._sp_position = np.array(position_ned_m, dtype=np.float64)
        self._sp_velocity = None
        self._accept_setpoint(yaw_rad, link_s)
        return True

    def _accept_setpoint(self, yaw_rad: float | None, link_s: float) -> None:
        self._sp_yaw = yaw_rad
        self.last_setpoint_link_s = link_s

    # ---- time ----------------------------------------------------------------------

    def check_offboard_loss(self, link_s: float) -> bool:
        """PX4's offboard failsafe: True (and now holding) if the setpoint stream was lost."""
        if self.mode is Mode.OFFBOARD and not self.setpoint_fresh(link_s):
            self._enter_hold()
            self.failsafe_count += 1
            self.offboard_lost = True
            return True
        return False

    def advance_to(self, sim_s: float) -> None:
        """Integrate the physics up to `sim_s` in steps of at most `physics_dt_s`."""
        while self.sim_s < sim_s - 1e-12:
            dt = min(self.physics_dt_s, sim_s - self.sim_s)
            self._physics_step(dt)
            self.sim_s += dt

    # ---- internals -----------------------------------------------------------------

    def _braking_point(self) -> FloatArray:
        point = stopping_point(self.position, self.velocity, self.limits.a_max_m_s2)
        point[2] = min(point[2], self.ground_down_m)
        return point

    def _enter_hold(self, at: FloatArray | None = None) -> None:
        self._target = self._braking_point() if at is None else at.copy()
        self.mode = Mode.LOITER

    def _auto_speed(self) -> float:
        cruise = self._cruise_m_s if self._cruise_m_s is not None else self.params["MPC_XY_CRUISE"]
        return min(cruise, self.limits.v_max_m_s)

    def _velocity_command(self) -> FloatArray:
        a_max = self.limits.a_max_m_s2
        p = self.position
        if self.mode is Mode.OFFBOARD:
            if self._sp_velocity is not None:
                return self._sp_velocity
            if self._sp_position is not None:
                return approach_velocity(p, self._sp_position, self.limits.v_max_m_s, a_max)
            return np.zeros(3)
        if self.mode is Mode.TAKEOFF:
            return approach_velocity(p, self._target, self.params["MPC_TKO_SPEED"], a_max)
        if self.on_ground:
            return np.zeros(3)
        if self.mode is Mode.LAND:
            horizontal = approach_velocity(p[:2], self._land_ne, self._auto_speed(), a_max)
            return np.array([horizontal[0], horizontal[1], self.params["MPC_LAND_SPEED"]])
        return approach_velocity(p, self._target, self._auto_speed(), a_max)

    def _limit_vertical(self, command: FloatArray) -> FloatArray:
        limited = command.copy()
        limited[2] = min(max(limited[2], -self.limits.vz_up), self.limits.vz_down)
        return limited

    def _physics_step(self, dt: float) -> None:
        v_old = self.velocity
        if not self.armed:
            if self.on_ground:
                p, v = self.position, np.zeros(3)
            else:  # motors off in the air: it falls
                p, v = double_integrator_step(
                    self.position, self.velocity, np.array([0.0, 0.0, GRAVITY_M_S2]), dt
                )
        else:
            command = self._limit_vertical(self._velocity_command())
            p, v = track_velocity(
                self.position, self.velocity, command, self.limits.a_max_m_s2, dt,
                self.limits.v_max_m_s,
            )
        if p[2] > self.ground_down_m:  # the ground stops it
            p = p.copy()
            v = v.copy()
            p[2] = self.ground_down_m
            v[2] = min(v[2], 0.0)
        self.acceleration = (v - v_old) / dt if dt > 0.0 else np.zeros(3)
        self.position, self.velocity = p, v
        self._turn(dt)
        self._drain(dt)
        self._transitions()

    def _drain(self, dt: float) -> None:
        battery = self.battery
        if battery is None:
            return
        speed = math.sqrt(float(np.dot(self.velocity, self.velocity)))
        battery.step(dt, armed=self.armed, in_air=not self.on_ground, speed_m_s=speed,
                     v_max_m_s=self.limits.v_max_m_s)
        if battery.empty and self.armed and not self.on_ground and self.mode is not Mode.LAND:
            self.land()
            self.battery_failsafes += 1

    def _turn(self, dt: float) -> None:
        if self.mode is Mode.OFFBOARD and self._sp_yaw is not None:
            self._yaw_target = self._sp_yaw
        if self._yaw_target is None or not self.armed:
            return
        error = _wrap_pi(self._yaw_target - self.yaw_rad)
        step = math.radians(self.limits.yaw_rate_max_deg_s) * dt
        self.yaw_rad = _wrap_pi(self.yaw_rad + min(max(error, -step), step))

    def _transitions(self) -> None:
        speed = math.sqrt(float(np.dot(self.velocity, self.velocity)))
        if self.altitude_above_ground_m > _HAS_FLOWN_M:
            self._has_flown = True
        offset = self.position - self._target
        to_target = math.sqrt(float(np.dot(offset, offset)))
        if self.mode is Mode.TAKEOFF and to_target < _TAKEOFF_ACCEPT_M:
            self._enter_hold(at=self._target)
        elif self.mode is Mode.RTL and to_target < _RTL_ACCEPT_M and speed < 0.5:
            self._land_ne = self._target[:2].copy()
            self.mode = Mode.LAND
        self._update_landed_state()
        self._auto_disarm()

    def _update_landed_state(self) -> None:
        if self.on_ground:
            self.landed_state = LandedState.ON_GROUND
        elif not self.armed:
            self.landed_state = LandedState.IN_AIR
        elif self.mode is Mode.TAKEOFF:
            self.landed_state = LandedState.TAKEOFF
        elif self.mode is Mode.LAND:
            self.landed_state = LandedState.LANDING
        else:
            self.landed_state = LandedState.IN_AIR

    def _auto_disarm(self) -> None:
        if not self.armed:
            return
        if not self.on_ground or self.mode is Mode.TAKEOFF:
            self._ground_since_s = None
            return
        if self._ground_since_s is None:
            self._ground_since_s = self.sim_s
        if self._has_flown or self.mode is Mode.LAND:
            delay, since = self.params["COM_DISARM_LAND"], self._ground_since_s
        else:
            delay, since = self.params["COM_DISARM_PRFLT"], self._armed_at_s
        if delay >= 0.0 and self.sim_s - since >= delay:
            self.armed = False
