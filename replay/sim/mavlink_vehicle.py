"""The MAVLink 2 front end of the simulated vehicle: PX4 as MAVSDK sees it.

`MavlinkVehicle` owns a `UdpLink`, a pymavlink codec and a `PointMassAutopilot`.
`update()` does one round of work without blocking: integrate the physics up
to the clock's sim time, read and handle every waiting datagram (stamped with
the clock's link time), apply PX4's offboard-loss failsafe, and send whatever
telemetry is due. A runner calls it when the socket is readable or a send is
due (`next_wakeup_link_s`); a lock-step test calls `step(dt)` instead.

What it answers (MAVSDK 4 flies it unmodified):

- HEARTBEAT as a PX4 quadrotor with PX4 custom modes, 1 Hz, plus one at once
  whenever the mode or arming changes;
- COMMAND_ACK for every COMMAND_LONG and COMMAND_INT addressed to it: arm and
  disarm (400), DO_SET_MODE (176), NAV_TAKEOFF (22), NAV_LAND (21),
  NAV_RETURN_TO_LAUNCH (20), DO_REPOSITION (192), DO_CHANGE_SPEED (178),
  SET/GET_MESSAGE_INTERVAL (511/510), REQUEST_MESSAGE (512), the legacy
  REQUEST_AUTOPILOT_CAPABILITIES (520) and GET_HOME_POSITION (410); anything
  else is acked UNSUPPORTED;
- SET_MODE messages;
- the parameter protocol (PARAM_REQUEST_READ / _LIST, PARAM_SET, PARAM_VALUE)
  for the REAL32 parameters in `replay.sim.autopilot.PARAMS`;
- SET_POSITION_TARGET_LOCAL_NED in MAV_FRAME_LOCAL_NED or MAV_FRAME_BODY_NED,
  velocity (type_mask 2503: velocity + yaw) or position; NaN or infinity in a
  used field refuses the setpoint (counted), other masks or frames are counted
  as unsupported;
- TIMESYNC requests.

Only its commanders (`replay.sim.commanders`: by default the agent's MAVSDK, system 1,
the ground station 255 and its own system id) may command it; commands and
setpoints from any other system id are refused (a COMMAND_ACK DENIED for commands),
counted in `VehicleStats.foreign_commands` and reported in a STATUSTEXT warning.

Frames, as PX4's: the vehicle's local NED frame is tangent at its EKF origin `origin`
(by default its home, where it stands at start: local position (0, 0, 0)); LOCAL_POSITION_NED
is relative to it, GPS_GLOBAL_ORIGIN reports it (latitude / longitude [deg·1e7], altitude
[mm AMSL], 1 Hz as on PX4's onboard link, and on request; a vehicle built with
``publish_origin=False`` has none: no GPS_GLOBAL_ORIGIN, no GLOBAL_POSITION_INT, a
request for it fails), GLOBAL_POSITION_INT
(lat / lon [deg·1e7], alt [mm AMSL], relative_alt [mm above home], vx/vy/vz [cm/s], hdg
[cdeg], 10 Hz) and HOME_POSITION (lat / lon / alt as GLOBAL_POSITION_INT, x/y/z local [m],
0.5 Hz, and on MAV_CMD_REQUEST_MESSAGE 242 or MAV_CMD_GET_HOME_POSITION) are computed from
it through `replay.sim.geodesy`.

The geofence (`replay.sim.fence`): the fence part of the mission protocol, and PX4's
GF_ACTION 2: on entering a breach, in the air, the vehicle switches to hold (AUTO/LOITER,
braking to a stop) and says so in a STATUSTEXT; arming inside a breach is denied.

Telemetry: LOCAL_POSITION_NED, GLOBAL_POSITION_INT, GPS_GLOBAL_ORIGIN, ATTITUDE,
EXTENDED_SYS_STATE, SYS_STATUS, BATTERY_STATUS, HOME_POSITION, GPS_RAW_INT at the rates in
`DEFAULT_RATES_HZ` (changeable with SET_MESSAGE_INTERVAL), AUTOPILOT_VERSION on
request.

The battery (`replay.sim.battery`, the model's `battery`): BATTERY_STATUS at PX4's 0.5 Hz
(its onboard link's default; pack voltage in ``voltages[0]`` [mV], the other cells 65535,
current [cA], consumed [mAh], remaining [%], time remaining [s, sim; 0: unknown], charge
state) and SYS_STATUS's battery fields from the same state; a vehicle without a battery
reports a full one, time remaining unknown. A STATUSTEXT says when the charge falls to
PX4's low / critical / emergency levels, and when an empty battery makes it land.

The operator: a mode change from the pilot's RC or a ground station, not from the
companion computer, is `operator_set_mode` (an `--operator-events` script) or any
mode change commanded on the ground-station link ``gcs_link`` (PX4's second MAVLink
instance: heartbeats at 1 Hz and on each mode change, command acks and STATUSTEXTs;
commands from its commanders only, as on the first link). Either is counted in
`VehicleStats.operator_mode_changes`. Leaving OFFBOARD this way is at once, and
setpoints are then stored but not flown (`setpoints_ignored`) until OFFBOARD is
requested again.
"""

from __future__ import annotations

import logging
import math
import struct
import threading
from array import array
from collections import Counter
from collections.abc import Callable, Collection, Mapping
from dataclasses import dataclass, field

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from replay.sim.autopilot import PARAMS, CommandResult, LandedState, Mode, PointMassAutopilot
from replay.sim.battery import Battery, ChargeState
from replay.sim.clock import Clock, LockStepClock
from replay.sim.commanders import DEFAULT_COMMANDERS, CommanderFilter
from replay.sim.fence import FenceService
from replay.sim.geodesy import DEFAULT_ORIGIN, GeoPoint, geodetic_to_ned, ned_to_geodetic
from replay.sim.udp_link import UdpLink

_log = logging.getLogger(__name__)

# Telemetry streams and their default rates, Hz (link time).
DEFAULT_RATES_HZ: Mapping[int, float] = {
    mavlink.MAVLINK_MSG_ID_HEARTBEAT: 1.0,
    mavlink.MAVLINK_MSG_ID_SYS_STATUS: 1.0,
    mavlink.MAVLINK_MSG_ID_BATTERY_STATUS: 0.5,
    mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 4.0,
    mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 30.0,
    mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 10.0,
    mavlink.MAVLINK_MSG_ID_ATTITUDE: 10.0,
    mavlink.MAVLINK_MSG_ID_GPS_RAW_INT: 1.0,
    mavlink.MAVLINK_MSG_ID_HOME_POSITION: 0.5,
    mavlink.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN: 1.0,
}

_FORCE_MAGIC = 21196  # MAV_CMD_COMPONENT_ARM_DISARM param2 that forces it
_INT32_UNSET = 2**31 - 1
_PX4_VERSION = (1 << 24) | (15 << 16) | (0 << 8) | 255  # v1.15.0, official release
_CAPABILITIES = (
    mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    | mavlink.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
    | mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
    | mavlink.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
    | mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_INT
    | mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_FENCE
)
_SENSORS = (
    mavlink.MAV_SYS_STATUS_SENSOR_3D_GYRO
    | mavlink.MAV_SYS_STATUS_SENSOR_3D_ACCEL
    | mavlink.MAV_SYS_STATUS_SENSOR_3D_MAG
    | mavlink.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
    | mavlink.MAV_SYS_STATUS_SENSOR_GPS
    | mavlink.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL
    | mavlink.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
    | mavlink.MAV_SYS_STATUS_SENSOR_YAW_POSITION
    | mavlink.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL
    | mavlink.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL
    | mavlink.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
    | mavlink.MAV_SYS_STATUS_AHRS
    | mavlink.MAV_SYS_STATUS_PREARM_CHECK
)
_POS_IGNORE = 0b111
_VEL_IGNORE = 0b111 << 3
_YAW_IGNORE = mavlink.POSITION_TARGET_TYPEMASK_YAW_IGNORE
_MODE_COMMANDS = frozenset({mavlink.MAV_CMD_DO_SET_MODE, mavlink.MAV_CMD_NAV_LAND,
                            mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH})
"""Commands that change the flight mode (an operator's mode change on the GCS link)."""
_UNUSED_CELL_MV = 65535
_INT16_MAX = 2**15 - 1


@dataclass(frozen=True)
class VehicleStats:
    """What the vehicle saw, for measurement. Times are link time (s since the clock started).

    setpoints_received: valid setpoints applied (or stored, outside OFFBOARD).
    setpoints_refused: setpoints with NaN or infinity in a used field, never applied.
    setpoints_unsupported: setpoints in an unsupported frame or type_mask.
    setpoint_times_s: arrival time of every valid setpoint.
    max_offboard_gap_s: the largest gap between valid setpoints while in OFFBOARD,
        including the gap that ended in a failsafe; 0 if there was none.
    failsafe_count: offboard-loss failsafes (OFFBOARD -> AUTO/LOITER).
    commands: COMMAND_LONG / COMMAND_INT received, by command id.
    messages: messages received, by type.
    handler_errors: messages dropped because a field was out of range.
    foreign_commands: commands and setpoints refused, by sender system id (not a
        commander, see `replay.sim.commanders`).
    """

    setpoints_received: int
    setpoints_refused: int
    setpoints_unsupported: int
    setpoint_times_s: tuple[float, ...]
    max_offboard_gap_s: float
    failsafe_count: int
    commands: Mapping[int, int]
    messages: Mapping[str, int]
    handler_errors: int
    foreign_commands: Mapping[int, int] = field(default_factory=dict)
    fence_breaches: int = 0
    """Times the vehicle entered a fence breach in the air (and held)."""
    setpoints_ignored: int = 0
    """Valid setpoints received outside OFFBOARD: stored, not flown."""
    operator_mode_changes: int = 0
    """Mode changes by the operator (RC / ground station: a script event or the GCS link)."""
    battery_remaining: float = 1.0
    """The battery's charge, fraction of full (1 without a battery model)."""
    battery_failsafes: int = 0
    """Landings forced by an empty battery."""


@dataclass(frozen=True)
class VehicleSnapshot:
    """The vehicle's state at one instant (local NED about the origin)."""

    sim_s: float
    link_s: float
    position_ned_m: tuple[float, float, float]
    velocity_ned_m_s: tuple[float, float, float]
    yaw_rad: float
    armed: bool
    mode: Mode
    landed_state: LandedState
    failsafe_count: int
    battery_remaining: float = 1.0


def _int(value: float) -> int | None:
    """A command parameter as an integer; None for NaN, infinity or a non-integer value."""
    if not math.isfinite(value) or value != round(value):
        return None
    return round(value)


def _e7_mm(geo: GeoPoint) -> tuple[int, int, int]:
    """MAVLink's integer position: latitude, longitude [deg·1e7], altitude [mm AMSL]."""
    return (round(geo.latitude_deg * 1e7), round(geo.longitude_deg * 1e7),
            round(geo.altitude_m * 1000.0))


def _triple(values: np.ndarray) -> tuple[float, float, float]:
    return (float(values[0]), float(values[1]), float(values[2]))


class MavlinkVehicle:
    """A simulated PX4 on one UDP link. Thread-safe: `update` and the readers take a lock."""

    def __init__(
        self,
        model: PointMassAutopilot,
        link: UdpLink,
        clock: Clock,
        *,
        system_id: int = 1,
        component_id: int = 1,
        origin: GeoPoint = DEFAULT_ORIGIN,
        rates_hz: Mapping[int, float] | None = None,
        commanders: Collection[int] | None = None,
        publish_origin: bool = True,
        gcs_link: UdpLink | None = None,
    ) -> None:
        """``origin``: the EKF origin, where local NED (0, 0, 0) is. ``commanders``: the
        system ids whose commands and setpoints it obeys besides its own (default: the
        agent's and the ground station's, `DEFAULT_COMMANDERS`). ``publish_origin``: False
        simulates a vehicle without a global origin (no GPS_GLOBAL_ORIGIN nor
        GLOBAL_POSITION_INT). ``gcs_link``: a second link, the ground station's."""
        self.model = model
        self.link = link
        self.gcs_link = gcs_link
        self._gcs_mav = mavlink.MAVLink(None, srcSystem=system_id, srcComponent=component_id)
        self._gcs_mav.robust_parsing = True
        self._gcs_next_hb = 0.0
        self._reply_gcs = False  # while handling a ground-station message: answer there
        self._gcs_announced: tuple[bool, Mode] | None = None
        self.clock = clock
        self.system_id = system_id
        self.component_id = component_id
        self.origin = origin
        self.publish_origin = publish_origin
        self._mav = mavlink.MAVLink(None, srcSystem=system_id, srcComponent=component_id)
        self._mav.robust_parsing = True
        self._lock = threading.Lock()
        self._commanders = CommanderFilter(
            (system_id, *(DEFAULT_COMMANDERS if commanders is None else commanders)))

        rates = dict(DEFAULT_RATES_HZ)
        rates.update(rates_hz or {})
        if not publish_origin:
            for msg_id in (mavlink.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN,
                           mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT):
                rates.pop(msg_id)
        self._intervals: dict[int, float | None] = {
            msg_id: (1.0 / hz if hz > 0 else None) for msg_id, hz in rates.items()
        }
        self._next_due: dict[int, float] = {msg_id: 0.0 for msg_id in self._intervals}
        self._senders: dict[int, Callable[[], mavlink.MAVLink_message]] = {
            mavlink.MAVLINK_MSG_ID_HEARTBEAT: self._heartbeat,
            mavlink.MAVLINK_MSG_ID_SYS_STATUS: self._sys_status,
            mavlink.MAVLINK_MSG_ID_BATTERY_STATUS: self._battery_status,
            mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: self._extended_sys_state,
            mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED: self._local_position,
            mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: self._global_position,
            mavlink.MAVLINK_MSG_ID_ATTITUDE: self._attitude,
            mavlink.MAVLINK_MSG_ID_GPS_RAW_INT: self._gps_raw,
            mavlink.MAVLINK_MSG_ID_HOME_POSITION: self._home_position,
            mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION: self._autopilot_version,
        }
        if publish_origin:
            self._senders[mavlink.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN] = self._gps_global_origin
        else:
            del self._senders[mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT]
        self.fence_service = FenceService(self._mav, self._send, origin)
        self._breached = False
        self._fence_breaches = 0
        self._param_names = list(PARAMS)
        self._last_announced: tuple[bool, Mode] | None = None

        self._sp_received = 0
        self._sp_refused = 0
        self._sp_unsupported = 0
        self._sp_times = array("d")
        self._max_gap = 0.0
        self._commands: Counter[int] = Counter()
        self._messages: Counter[str] = Counter()
        self._handler_errors = 0
        self._link_now = 0.0
        self._sp_ignored = 0
        self._operator_changes = 0
        self._battery_state = self._charge_state()
        self._battery_failsafes_told = 0

    # ---- driving -------------------------------------------------------------------

    def update(self) -> float:
        """Physics to now, handle waiting messages, failsafe, due telemetry. Never blocks.

        Returns the link time at which the next telemetry message is due.
        """
        with self._lock:
            link_now = self.clock.link_s()
            self._link_now = link_now
            self.model.advance_to(self.clock.sim_s())
            self._receive(self.link, self._mav, link_now)
            if self.gcs_link is not None:
                self._reply_gcs = True
                try:
                    self._receive(self.gcs_link, self._gcs_mav, link_now)
                finally:
                    self._reply_gcs = False
            self._check_battery()
            self._check_fence(link_now)
            last_sp = self.model.last_setpoint_link_s
            if self.model.check_offboard_loss(link_now) and last_sp is not None:
                self._max_gap = max(self._max_gap, link_now - last_sp)
            for text in self._commanders.due_announcements(link_now):
                self._send(self._mav.statustext_encode(
                    mavlink.MAV_SEVERITY_WARNING, text.encode("ascii")))
            self._send_due(link_now)
            self._send_gcs_due(link_now)
            return self._next_wakeup()

    def _receive(self, link: UdpLink, codec: mavlink.MAVLink, link_now: float) -> None:
        for data in link.receive_all():
            for msg in codec.parse_buffer(data) or []:
                try:
                    self._handle(msg, link_now)
                except (ValueError, TypeError, OverflowError, struct.error) as exc:
                    # A message with out-of-range fields: drop it, keep flying.
                    self._handler_errors += 1
                    _log.warning("dropped %s: %s", msg.get_type(), exc)

    def operator_set_mode(self, mode: Mode) -> CommandResult:
        """A mode change by the operator (RC switch or ground station), now. Counted when
        accepted; thread-safe."""
        with self._lock:
            link_now = self.clock.link_s()
            self.model.advance_to(self.clock.sim_s())
            result = self.model.set_mode(mode, link_now)
            if result is CommandResult.ACCEPTED:
                self._operator_changes += 1
            return result

    def _charge_state(self) -> ChargeState:
        battery = self.model.battery
        return ChargeState.OK if battery is None else battery.state

    def _check_battery(self) -> None:
        """STATUSTEXT on a worse charge state and on each empty-battery landing."""
        state = self._charge_state()
        if state > self._battery_state:
            text = {ChargeState.LOW: "Low battery level! Return advised",
                    ChargeState.CRITICAL: "Critical battery level! Return now",
                    ChargeState.EMERGENCY: "Emergency battery level! Land now"}.get(state)
            if text is not None:
                self._broadcast_text(mavlink.MAV_SEVERITY_WARNING
                                     if state is ChargeState.LOW
                                     else mavlink.MAV_SEVERITY_CRITICAL, text)
        self._battery_state = state
        if self.model.battery_failsafes > self._battery_failsafes_told:
            self._battery_failsafes_told = self.model.battery_failsafes
            self._broadcast_text(mavlink.MAV_SEVERITY_EMERGENCY,
                                 "Battery empty: emergency landing (battery failsafe)")

    def _broadcast_text(self, severity: int, text: str) -> None:
        msg = self._mav.statustext_encode(severity, text.encode("ascii")[:50])
        self.link.send(msg.pack(self._mav))
        if self.gcs_link is not None:
            self.gcs_link.send(msg.pack(self._gcs_mav))

    def _send_gcs_due(self, link_now: float) -> None:
        if self.gcs_link is None:
            return
        state = (self.model.armed, self.model.mode)
        if state != self._gcs_announced:  # show a mode or arming change at once
            self._gcs_next_hb = link_now
        if link_now >= self._gcs_next_hb:
            self._gcs_announced = state
            self.gcs_link.send(self._heartbeat_message().pack(self._gcs_mav))
            next_due = self._gcs_next_hb + 1.0
            self._gcs_next_hb = next_due if next_due > link_now else link_now + 1.0

    def _check_fence(self, link_now: float) -> None:
        """PX4's GF_ACTION 2: hold on entering a breach in the air."""
        m = self.model
        fence = self.fence_service.fence
        if fence.empty or not m.armed or m.on_ground:
            self._breached = False
            return
        why = fence.breach(float(m.position[0]), float(m.position[1]))
        if why is not None and not self._breached:
            self._fence_breaches += 1
            m.set_mode(Mode.LOITER, link_now)
            self._send(self._mav.statustext_encode(
                mavlink.MAV_SEVERITY_CRITICAL, f"Geofence breached ({why}): holding".encode()))
        self._breached = why is not None

    def step(self, dt_s: float) -> None:
        """Lock-step: advance the clock by `dt_s`, then `update()`. Needs a `LockStepClock`."""
        if not isinstance(self.clock, LockStepClock):
            raise TypeError("step() needs a LockStepClock; a real-time vehicle uses update()")
        self.clock.advance(dt_s)
        self.update()

    def next_wakeup_link_s(self) -> float:
        """Link time at which the next telemetry message is due."""
        with self._lock:
            return self._next_wakeup()

    def _next_wakeup(self) -> float:
        due = [t for msg_id, t in self._next_due.items() if self._intervals[msg_id]]
        return min(due, default=self._link_now + 1.0)

    def close(self) -> None:
        self.link.close()
        if self.gcs_link is not None:
            self.gcs_link.close()

    # ---- readers -------------------------------------------------------------------

    @property
    def stats(self) -> VehicleStats:
        with self._lock:
            return VehicleStats(
                setpoints_received=self._sp_received,
                setpoints_refused=self._sp_refused,
                setpoints_unsupported=self._sp_unsupported,
                setpoint_times_s=tuple(self._sp_times),
                max_offboard_gap_s=self._max_gap,
                failsafe_count=self.model.failsafe_count,
                commands=dict(self._commands),
                messages=dict(self._messages),
                handler_errors=self._handler_errors,
                foreign_commands=self._commanders.refused,
                fence_breaches=self._fence_breaches,
                setpoints_ignored=self._sp_ignored,
                operator_mode_changes=self._operator_changes,
                battery_remaining=self._battery_charge(),
                battery_failsafes=self.model.battery_failsafes,
            )

    def _battery_charge(self) -> float:
        battery = self.model.battery
        return 1.0 if battery is None else battery.charge

    def snapshot(self) -> VehicleSnapshot:
        with self._lock:
            m = self.model
            return VehicleSnapshot(
                sim_s=m.sim_s,
                link_s=self._link_now,
                position_ned_m=_triple(m.position),
                velocity_ned_m_s=_triple(m.velocity),
                yaw_rad=m.yaw_rad,
                armed=m.armed,
                mode=m.mode,
                landed_state=m.landed_state,
                failsafe_count=m.failsafe_count,
                battery_remaining=self._battery_charge(),
            )

    # ---- incoming ------------------------------------------------------------------

    def _for_me(self, msg: mavlink.MAVLink_message) -> bool:
        target = getattr(msg, "target_system", 0)
        comp = getattr(msg, "target_component", 0)
        return target in (0, self.system_id) and comp in (0, self.component_id)

    def _handle(self, msg: mavlink.MAVLink_message, link_now: float) -> None:
        kind = msg.get_type()
        self._messages[kind] += 1
        if kind == "BAD_DATA" or not self._for_me(msg):
            return
        if not self._commanders.allows(kind, msg.get_srcSystem()):
            if kind in ("COMMAND_LONG", "COMMAND_INT"):
                self._send(self._mav.command_ack_encode(
                    msg.command, int(CommandResult.DENIED), 0, 0, msg.get_srcSystem(),
                    msg.get_srcComponent()))
            return
        if kind == "COMMAND_LONG":
            params = (msg.param1, msg.param2, msg.param3, msg.param4,
                      msg.param5, msg.param6, msg.param7)
            self._command(msg, msg.command, params, link_now)
        elif kind == "COMMAND_INT":
            x, y = (math.nan if v == _INT32_UNSET else v for v in (msg.x, msg.y))
            if msg.command == mavlink.MAV_CMD_DO_REPOSITION:
                x, y = x / 1e7, y / 1e7
            params = (msg.param1, msg.param2, msg.param3, msg.param4, float(x), float(y), msg.z)
            self._command(msg, msg.command, params, link_now)
        elif kind == "SET_POSITION_TARGET_LOCAL_NED":
            self._setpoint(msg, link_now)
        elif kind == "SET_MODE":
            if msg.base_mode & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
                mode = Mode.from_custom_mode(msg.custom_mode)
                if mode is not None:
                    result = self.model.set_mode(mode, link_now)
                    if self._reply_gcs and result is CommandResult.ACCEPTED:
                        self._operator_changes += 1
        elif kind == "PARAM_REQUEST_READ":
            self._param_read(msg)
        elif kind == "PARAM_REQUEST_LIST":
            for index in range(len(self._param_names)):
                self._send(self._param_value(index))
        elif kind == "PARAM_SET":
            self._param_set(msg)
        elif self.fence_service.handle(msg):
            pass
        elif kind == "TIMESYNC" and msg.tc1 == 0:
            self._send(self._mav.timesync_encode(int(link_now * 1e9), msg.ts1))

    def _setpoint(self, msg: mavlink.MAVLink_message, link_now: float) -> None:
        mask = msg.type_mask
        yaw = None if mask & _YAW_IGNORE else msg.yaw
        frame = msg.coordinate_frame
        if frame not in (mavlink.MAV_FRAME_LOCAL_NED, mavlink.MAV_FRAME_BODY_NED):
            self._sp_unsupported += 1
            return
        in_offboard = self.model.mode is Mode.OFFBOARD
        if mask & _POS_IGNORE == 0 and frame == mavlink.MAV_FRAME_LOCAL_NED:
            ok = self.model.offboard_position((msg.x, msg.y, msg.z), yaw, link_now)
        elif mask & _VEL_IGNORE == 0:
            velocity = (msg.vx, msg.vy, msg.vz)
            if frame == mavlink.MAV_FRAME_BODY_NED:  # forward-right-down, rotate by heading
                c, s = math.cos(self.model.yaw_rad), math.sin(self.model.yaw_rad)
                velocity = (c * msg.vx - s * msg.vy, s * msg.vx + c * msg.vy, msg.vz)
            ok = self.model.offboard_velocity(velocity, yaw, link_now)
        else:
            self._sp_unsupported += 1
            return
        if not ok:
            self._sp_refused += 1
            return
        if not in_offboard:
            self._sp_ignored += 1
        if in_offboard and self._sp_times:
            self._max_gap = max(self._max_gap, link_now - self._sp_times[-1])
        self._sp_received += 1
        self._sp_times.append(link_now)

    def _command(
        self,
        msg: mavlink.MAVLink_message,
        command: int,
        p: tuple[float, float, float, float, float, float, float],
        link_now: float,
    ) -> None:
        self._commands[command] += 1
        follow_up: mavlink.MAVLink_message | None = None
        m = self.model
        if command == mavlink.MAV_CMD_COMPONENT_ARM_DISARM:
            force = _int(p[1]) == _FORCE_MAGIC
            arm = _int(p[0])
            fence = self.fence_service.fence
            if arm == 1 and not force and not m.armed and fence.breach(
                    float(m.position[0]), float(m.position[1])) is not None:
                result = CommandResult.DENIED  # PX4's pre-arm check: outside the geofence
                self._send(self._mav.statustext_encode(
                    mavlink.MAV_SEVERITY_CRITICAL, b"Arming denied: geofence breached"))
            else:
                result = (m.arm(force) if arm == 1 else m.disarm(force) if arm == 0
                          else CommandResult.DENIED)
        elif command == mavlink.MAV_CMD_DO_SET_MODE:
            base, main, sub = _int(p[0]), _int(p[1]), _int(p[2])
            mode = Mode.from_px4(main, sub or 0) if main is not None else None
            custom = base is not None and base & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
            result = m.set_mode(mode, link_now) if mode and custom else CommandResult.DENIED
        elif command == mavlink.MAV_CMD_NAV_TAKEOFF:
            ground_amsl = self.origin.altitude_m - m.ground_down_m
            result = m.takeoff(p[6] - ground_amsl if math.isfinite(p[6]) else None)
        elif command == mavlink.MAV_CMD_NAV_LAND:
            result = m.land()
        elif command == mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH:
            result = m.return_to_launch()
        elif command == mavlink.MAV_CMD_DO_REPOSITION:
            result = m.reposition(self._reposition_target(p[4], p[5], p[6]))
        elif command == mavlink.MAV_CMD_DO_CHANGE_SPEED:
            result = m.set_cruise_speed(p[1])
        elif command == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL:
            result = self._set_interval(p[0], p[1], link_now)
        elif command == mavlink.MAV_CMD_GET_MESSAGE_INTERVAL:
            result, follow_up = self._get_interval(p[0])
        elif command == mavlink.MAV_CMD_REQUEST_MESSAGE:
            msg_id = _int(p[0])
            sender = self._senders.get(msg_id) if msg_id is not None else None
            result = CommandResult.ACCEPTED if sender else CommandResult.UNSUPPORTED
            if not self.publish_origin and msg_id == mavlink.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN:
                result = CommandResult.FAILED  # as PX4 before its EKF has a global origin
            follow_up = sender() if sender else None
        elif command == mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            result, follow_up = CommandResult.ACCEPTED, self._autopilot_version()
        elif command == mavlink.MAV_CMD_GET_HOME_POSITION:
            result, follow_up = CommandResult.ACCEPTED, self._home_position()
        else:
            result = CommandResult.UNSUPPORTED
        if self._reply_gcs and command in _MODE_COMMANDS and result is CommandResult.ACCEPTED:
            self._operator_changes += 1
        self._send(self._mav.command_ack_encode(
            command, int(result), 0, 0, msg.get_srcSystem(), msg.get_srcComponent()
        ))
        if follow_up is not None:
            self._send(follow_up)

    def _reposition_target(self, lat: float, lon: float, alt: float) -> tuple[float, float, float]:
        north, east, down = (float(v) for v in self.model.position)
        if math.isfinite(lat) and math.isfinite(lon):
            north, east, _ = geodetic_to_ned(GeoPoint(lat, lon, self.origin.altitude_m),
                                             self.origin)
        if math.isfinite(alt):
            down = self.origin.altitude_m - alt
        return (north, east, down)

    def _set_interval(self, msg_id: float, interval_us: float, link_now: float) -> CommandResult:
        key = _int(msg_id)
        if key is None or key not in self._intervals:
            return CommandResult.UNSUPPORTED
        if not math.isfinite(interval_us):
            return CommandResult.DENIED
        if interval_us < 0:
            self._intervals[key] = None
        elif interval_us == 0:
            hz = DEFAULT_RATES_HZ.get(key, 0.0)
            self._intervals[key] = 1.0 / hz if hz > 0 else None
        else:
            self._intervals[key] = interval_us * 1e-6
        self._next_due[key] = link_now
        return CommandResult.ACCEPTED

    def _get_interval(self, msg_id: float) -> tuple[CommandResult, mavlink.MAVLink_message | None]:
        key = _int(msg_id)
        if key is None or key not in self._intervals:
            return CommandResult.UNSUPPORTED, None
        interval = self._intervals[key]
        interval_us = -1 if interval is None else round(interval * 1e6)
        return CommandResult.ACCEPTED, self._mav.message_interval_encode(key, interval_us)

    def _param_value(self, index: int) -> mavlink.MAVLink_message:
        name = self._param_names[index]
        return self._mav.param_value_encode(
            name.encode("ascii"), self.model.params[name], mavlink.MAV_PARAM_TYPE_REAL32,
            len(self._param_names), index,
        )

    def _param_index(self, param_id: str | bytes, index: int) -> int | None:
        if 0 <= index < len(self._param_names):
            return index
        name = param_id.decode("ascii", "replace") if isinstance(param_id, bytes) else param_id
        name = name.rstrip("\x00")
        return self._param_names.index(name) if name in self._param_names else None

    def _param_read(self, msg: mavlink.MAVLink_message) -> None:
        index = self._param_index(msg.param_id, msg.param_index)
        if index is not None:  # PX4 does not answer for an unknown name
            self._send(self._param_value(index))

    def _param_set(self, msg: mavlink.MAVLink_message) -> None:
        index = self._param_index(msg.param_id, -1)
        if index is None:
            return
        self.model.set_param(self._param_names[index], float(msg.param_value))
        self._send(self._param_value(index))  # the value now in force, changed or not

    # ---- outgoing ------------------------------------------------------------------

    def _send(self, msg: mavlink.MAVLink_message) -> None:
        """To the main link, or while handling a ground-station message, back to it."""
        if self._reply_gcs and self.gcs_link is not None:
            self.gcs_link.send(msg.pack(self._gcs_mav))
        else:
            self.link.send(msg.pack(self._mav))

    def _send_due(self, link_now: float) -> None:
        state = (self.model.armed, self.model.mode)
        hb = mavlink.MAVLINK_MSG_ID_HEARTBEAT
        if state != self._last_announced:  # show a mode or arming change at once
            self._next_due[hb] = link_now
        for msg_id, interval in self._intervals.items():
            if interval is None or link_now < self._next_due[msg_id]:
                continue
            self._send(self._senders[msg_id]())
            next_due = self._next_due[msg_id] + interval
            self._next_due[msg_id] = next_due if next_due > link_now else link_now + interval

    def _boot_ms(self) -> int:
        return int(self.model.sim_s * 1000.0) & 0xFFFFFFFF

    def _heartbeat(self) -> mavlink.MAVLink_message:
        self._last_announced = (self.model.armed, self.model.mode)
        return self._heartbeat_message()

    def _heartbeat_message(self) -> mavlink.MAVLink_message:
        m = self.model
        base = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        if m.armed:
            base |= mavlink.MAV_MODE_FLAG_SAFETY_ARMED
        status = mavlink.MAV_STATE_ACTIVE if m.armed else mavlink.MAV_STATE_STANDBY
        return self._mav.heartbeat_encode(
            mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4, base, m.mode.custom_mode,
            status,
        )

    def _battery_readings(self) -> tuple[int, int, int, int, ChargeState, int]:
        """Voltage [mV], current [cA, -1 unknown], remaining [%], time remaining [s, 0
        unknown], charge state, consumed [mAh] (-1 unknown), all in MAVLink's ranges."""
        battery: Battery | None = self.model.battery
        if battery is None:
            return 16_800, -1, 100, 0, ChargeState.OK, -1
        left = battery.time_remaining_s
        return (round(battery.voltage_v * 1000.0),
                min(round(battery.current_a * 100.0), _INT16_MAX),
                round(battery.charge * 100.0),
                0 if left is None else min(round(left), _INT32_UNSET - 1),
                battery.state, round(battery.consumed_mah))

    def _sys_status(self) -> mavlink.MAVLink_message:
        mv, ca, percent, _, _, _ = self._battery_readings()
        return self._mav.sys_status_encode(
            _SENSORS, _SENSORS, _SENSORS, 100, mv, ca, percent, 0, 0, 0, 0, 0, 0
        )

    def _battery_status(self) -> mavlink.MAVLink_message:
        mv, ca, percent, left, state, consumed = self._battery_readings()
        return self._mav.battery_status_encode(
            0, mavlink.MAV_BATTERY_FUNCTION_ALL, mavlink.MAV_BATTERY_TYPE_LIPO, _INT16_MAX,
            [mv] + [_UNUSED_CELL_MV] * 9, ca, consumed, -1, percent, left, int(state),
        )

    def _extended_sys_state(self) -> mavlink.MAVLink_message:
        return self._mav.extended_sys_state_encode(
            mavlink.MAV_VTOL_STATE_UNDEFINED, int(self.model.landed_state)
        )

    def _local_position(self) -> mavlink.MAVLink_message:
        (x, y, z), (vx, vy, vz) = self.model.position, self.model.velocity
        return self._mav.local_position_ned_encode(self._boot_ms(), x, y, z, vx, vy, vz)

    def _geodetic(self) -> GeoPoint:
        n, e, d = self.model.position
        return ned_to_geodetic((float(n), float(e), float(d)), self.origin)

    def _heading_cdeg(self) -> int:
        return round(math.degrees(self.model.yaw_rad) * 100.0) % 36000

    def _global_position(self) -> mavlink.MAVLink_message:
        geo = self._geodetic()
        home_alt = self.origin.altitude_m - float(self.model.home_ned_m[2])
        vn, ve, vd = (round(v * 100.0) for v in self.model.velocity)
        return self._mav.global_position_int_encode(
            self._boot_ms(), round(geo.latitude_deg * 1e7), round(geo.longitude_deg * 1e7),
            round(geo.altitude_m * 1000.0), round((geo.altitude_m - home_alt) * 1000.0),
            vn, ve, vd, self._heading_cdeg(),
        )

    def _gps_raw(self) -> mavlink.MAVLink_message:
        geo = self._geodetic()
        vn, ve = float(self.model.velocity[0]), float(self.model.velocity[1])
        cog = round(math.degrees(math.atan2(ve, vn)) * 100.0) % 36000
        return self._mav.gps_raw_int_encode(
            int(self.model.sim_s * 1e6), mavlink.GPS_FIX_TYPE_3D_FIX,
            *_e7_mm(geo),
            70, 100, round(math.hypot(vn, ve) * 100.0), cog, 12,
        )

    def _attitude(self) -> mavlink.MAVLink_message:
        # A multirotor tilts into its acceleration: pitch forward, roll right.
        m = self.model
        c, s = math.cos(m.yaw_rad), math.sin(m.yaw_rad)
        a_n, a_e, a_d = (float(v) for v in m.acceleration)
        forward, right = c * a_n + s * a_e, -s * a_n + c * a_e
        lift = 9.80665 - a_d
        pitch = -math.atan2(forward, lift) if m.armed else 0.0
        roll = math.atan2(right, lift) if m.armed else 0.0
        return self._mav.attitude_encode(self._boot_ms(), roll, pitch, m.yaw_rad, 0.0, 0.0, 0.0)

    def _home_position(self) -> mavlink.MAVLink_message:
        n, e, d = (float(v) for v in self.model.home_ned_m)
        geo = ned_to_geodetic((n, e, d), self.origin)
        return self._mav.home_position_encode(
            *_e7_mm(geo),
            n, e, d, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0, int(self.model.sim_s * 1e6),
        )

    def _gps_global_origin(self) -> mavlink.MAVLink_message:
        return self._mav.gps_global_origin_encode(*_e7_mm(self.origin),
                                                  int(self.model.sim_s * 1e6))

    def _autopilot_version(self) -> mavlink.MAVLink_message:
        uid = 0x534B45494E000000 | self.system_id  # "SKEIN" + system id
        return self._mav.autopilot_version_encode(
            _CAPABILITIES, _PX4_VERSION, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0, 0, uid,
            [0] * 18,
        )
