"""The vehicle adapter: one autopilot flown through MAVSDK 4 (asyncio), in ENU.

    async with MavsdkVehicle("udpin://127.0.0.1:14540", SpeedLimits(5.0)) as vehicle:
        await vehicle.arm()
        await vehicle.takeoff(altitude_m=3.0)
        await vehicle.start_offboard()
        await vehicle.set_velocity_enu((1.0, 0.0, 0.0))   # 1 m/s east
        ...
        await vehicle.hold()
        await vehicle.land()

Everything the caller sees is in the planner's ENU frame (x east, y north,
z up); `planner.frames` converts to and from MAVLink's NED. Positions are the
autopilot's local ones until `set_frame_map` gives the map from its local frame
(at its EKF origin, `read_global_origin`) to the scenario's (`agent.frame_map`);
from then on every position in and out goes through it. `upload_fence` gives the
autopilot a fence (MAVSDK's geofence plugin). Nothing non-finite
or beyond `SpeedLimits` reaches the autopilot: a setpoint with NaN or infinity
is refused (and the last valid one stays in force, MAVSDK re-sends it at 20 Hz,
so the caller should brake or hold), an over-limit one is scaled down; both are
counted.

Telemetry is kept current by subscription tasks that live exactly as long as
the `async with` block (started on entry, cancelled and awaited on exit; an
exception in the block comes out unchanged). `telemetry` is a snapshot of the
latest values and `link_age_s` how long ago any of them arrived (event-loop
time). A subscription that fails is logged and counted in `feed_errors`; its
field then goes stale.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
from collections.abc import AsyncIterator, Callable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from enum import Enum
from typing import Any

import mavsdk
from mavsdk.asyncio import ComponentType, Configuration, Mavsdk, MavsdkConnectionError
from mavsdk.asyncio.plugins.action import ActionAsync, ActionError
from mavsdk.asyncio.plugins.geofence import (
    FenceType,
    GeofenceAsync,
    GeofenceData,
    GeofenceError,
    Point,
    Polygon,
)
from mavsdk.asyncio.plugins.offboard import OffboardAsync, OffboardError, VelocityNedYaw
from mavsdk.asyncio.plugins.telemetry import TelemetryAsync, TelemetryError

from agent.frame_map import FrameMap
from comms.autopilot_reports import parse_refusal
from planner.frames import Vector3, enu_to_ned, ned_to_enu, yaw_enu_to_ned
from planner.geo import GeoError, GeoPoint

_log = logging.getLogger(__name__)
_mavsdk_log = logging.getLogger("mavsdk")


class VehicleError(RuntimeError):
    """The autopilot refused or failed a request."""


class VehicleConnectionError(VehicleError, ConnectionError):
    """No autopilot could be reached on the link."""


class VehicleTimeoutError(VehicleError, TimeoutError):
    """The autopilot did not reach the awaited state in time."""


class SetpointOutcome(Enum):
    """What happened to one velocity setpoint."""

    SENT = "sent"
    CLIPPED = "clipped"  # sent, scaled down to the limits
    REFUSED = "refused"  # not sent: NaN or infinity in it


@dataclass(frozen=True)
class SpeedLimits:
    """Speed limits applied before anything is sent (m/s, finite, > 0).

    v_max_m_s: Euclidean speed limit over all axes.
    climb_max_m_s / descent_max_m_s: vertical limits; None means `v_max_m_s`.
    """

    v_max_m_s: float
    climb_max_m_s: float | None = None
    descent_max_m_s: float | None = None

    def __post_init__(self) -> None:
        for name in ("v_max_m_s", "climb_max_m_s", "descent_max_m_s"):
            value = getattr(self, name)
            if value is None and name != "v_max_m_s":
                continue
            if not isinstance(value, int | float) or not math.isfinite(value) or value <= 0:
                raise ValueError(f"{name} must be a finite number > 0, got {value!r}")


def limit_velocity(velocity_enu: Sequence[float], limits: SpeedLimits) -> tuple[Vector3, bool]:
    """`velocity_enu` (2 or 3 components, finite) within `limits`, and whether it was changed.

    The vertical component is clipped to the climb / descent limits first, then
    the whole vector is scaled down to `v_max_m_s` if it is longer.
    """
    if len(velocity_enu) not in (2, 3):
        raise ValueError(f"velocity_enu must have 2 or 3 components, got {len(velocity_enu)}")
    east, north = float(velocity_enu[0]), float(velocity_enu[1])
    up = float(velocity_enu[2]) if len(velocity_enu) == 3 else 0.0
    climb = limits.climb_max_m_s if limits.climb_max_m_s is not None else limits.v_max_m_s
    descent = limits.descent_max_m_s if limits.descent_max_m_s is not None else limits.v_max_m_s
    up_limited = min(max(up, -descent), climb)
    speed = math.sqrt(east * east + north * north + up_limited * up_limited)
    scale = limits.v_max_m_s / speed if speed > limits.v_max_m_s else 1.0
    out = (east * scale, north * scale, up_limited * scale)
    return out, (scale != 1.0 or up_limited != up)


@dataclass(frozen=True)
class VehicleTelemetry:
    """The latest telemetry; None (or "UNKNOWN") until the first value arrives.

    position_enu_m / velocity_enu_m_s: position and velocity, ENU: in the scenario frame
        once a frame map is set (`MavsdkVehicle.set_frame_map`), the autopilot's local
        frame before.
    heading_ned_deg: compass heading (clockwise from north).
    flight_mode / landed_state: MAVSDK's enum names, e.g. "OFFBOARD", "HOLD"; "IN_AIR".
    connected: MAVSDK's view of the link (heartbeats).
    stamp_s: event-loop time of the latest update of any field.
    foreign_commands: commands the autopilot reported refusing, by the sender's system id
        (a second commander on the vehicle's link; from its STATUSTEXT, see
        `comms.autopilot_reports`).
    battery_remaining: the battery's charge, fraction 0 … 1 (MAVSDK's `remaining_percent`,
        which MAVSDK 4 gives in percent, 0 … 100); None until known.
    battery_time_left_s: the autopilot's estimate of the battery's time left [s] (MAVSDK's
        `time_remaining_s`); None when it gives none (0, negative or not finite).
    """

    position_enu_m: Vector3 | None = None
    velocity_enu_m_s: Vector3 | None = None
    heading_ned_deg: float | None = None
    armed: bool | None = None
    in_air: bool | None = None
    flight_mode: str = "UNKNOWN"
    landed_state: str = "UNKNOWN"
    connected: bool = False
    stamp_s: float | None = None
    foreign_commands: Mapping[int, int] = field(default_factory=dict)
    battery_remaining: float | None = None
    """Charge left, fraction 0..1 (BATTERY_STATUS); None: unknown."""
    battery_time_left_s: float | None = None
    """The autopilot's estimate of the flight time left [s]; None: unknown."""


def battery_fields(battery: Any) -> dict[str, float | None]:
    """`VehicleTelemetry`'s battery fields from a MAVSDK `Battery`: a fraction 0 … 1 and a
    time left > 0, or None for what is missing, not finite or out of range."""
    try:
        percent = float(battery.remaining_percent)
    except (AttributeError, TypeError, ValueError):
        percent = math.nan
    try:
        left = float(battery.time_remaining_s)
    except (AttributeError, TypeError, ValueError):
        left = math.nan
    remaining = min(max(percent / 100.0, 0.0), 1.0) if math.isfinite(percent) \
        and percent >= 0.0 else None
    return {"battery_remaining": remaining,
            "battery_time_left_s": left if math.isfinite(left) and left > 0.0 else None}


@dataclass(frozen=True)
class SetpointCounters:
    """Velocity setpoints handled by the adapter since it connected."""

    sent: int = 0
    clipped: int = 0
    refused: int = 0


def quiet_mavsdk_logs() -> None:
    """Route MAVSDK's own log lines (stdout by default) to the `mavsdk` logger."""
    levels = {
        mavsdk.LogLevel.DEBUG: logging.DEBUG,
        mavsdk.LogLevel.INFO: logging.DEBUG,
        mavsdk.LogLevel.WARN: logging.WARNING,
        mavsdk.LogLevel.ERROR: logging.ERROR,
    }

    def _route(level: mavsdk.LogLevel, message: str, file: str | None, line: int) -> bool:
        _mavsdk_log.log(levels.get(level, logging.INFO), "%s", message)
        return True  # handled: MAVSDK prints nothing

    mavsdk.log_subscribe(_route)


def _is_finite(values: Sequence[float]) -> bool:
    try:
        return all(math.isfinite(float(x)) for x in values)
    except (TypeError, ValueError):
        return False


class MavsdkVehicle:
    """One autopilot over MAVSDK 4: `async with MavsdkVehicle(url, limits) as v`, or
    `connect()` ... `close()`. The URL is MAVSDK's, e.g. `udpin://127.0.0.1:14540`."""

    def __init__(
        self,
        url: str,
        limits: SpeedLimits,
        *,
        connect_timeout_s: float = 10.0,
        position_rate_hz: float | None = None,
        battery_rate_hz: float | None = None,
    ) -> None:
        """``position_rate_hz`` / ``battery_rate_hz``: ask the autopilot for these telemetry
        rates at connect (None: its defaults; PX4 sends BATTERY_STATUS at 0.5 Hz)."""
        self.url = url
        self.limits = limits
        self.connect_timeout_s = connect_timeout_s
        self.position_rate_hz = position_rate_hz
        self.battery_rate_hz = battery_rate_hz
        self._telemetry = VehicleTelemetry()
        self._counters = SetpointCounters()
        self._yaw_ned_deg: float | None = None
        self._changed: asyncio.Condition | None = None
        self._stack: contextlib.AsyncExitStack | None = None
        self._tasks: list[asyncio.Task[None]] = []
        self.feed_errors = 0
        self._action: ActionAsync | None = None
        self._offboard: OffboardAsync | None = None
        self._telemetry_plugin: TelemetryAsync | None = None
        self._geofence: GeofenceAsync | None = None
        self._frame_map: FrameMap | None = None
        self._last_ned: Vector3 | None = None

    # ---- lifetime ------------------------------------------------------------------

    async def __aenter__(self) -> MavsdkVehicle:
        if self._stack is not None:
            raise VehicleError("already connected")
        quiet_mavsdk_logs()
        self._changed = asyncio.Condition()
        stack = contextlib.AsyncExitStack()
        await stack.__aenter__()
        try:
            config = Configuration.create_with_component_type(ComponentType.COMPANION_COMPUTER)
            sdk = await stack.enter_async_context(Mavsdk(config))
            try:
                await sdk.add_any_connection(self.url)
            except MavsdkConnectionError as exc:
                raise VehicleConnectionError(f"cannot open {self.url}: {exc}") from exc
            system = await sdk.first_autopilot(timeout_s=self.connect_timeout_s)
            if system is None:
                raise VehicleConnectionError(
                    f"no autopilot on {self.url} within {self.connect_timeout_s:g} s"
                )
            self._action = ActionAsync(system)
            self._offboard = OffboardAsync(system)
            self._telemetry_plugin = TelemetryAsync(system)
            self._geofence = GeofenceAsync(system)
            stack.callback(self._destroy_plugins)
            stack.push_async_callback(self._stop_subscriptions)
            self._telemetry = replace(self._telemetry, connected=await system.is_connected())
            self._subscribe(system, self._telemetry_plugin, self._changed)
            if self.position_rate_hz is not None:
                await self._telemetry_plugin.set_rate_position_velocity_ned(self.position_rate_hz)
            if self.battery_rate_hz is not None:
                try:
                    await self._telemetry_plugin.set_rate_battery(self.battery_rate_hz)
                except TelemetryError as exc:  # its default rate stays: not a reason to stop
                    _log.warning("battery rate %g Hz refused: %s", self.battery_rate_hz, exc)
        except BaseException:
            await stack.aclose()
            raise
        self._stack = stack
        return self

    async def __aexit__(self, *exc_info: Any) -> bool | None:
        stack, self._stack = self._stack, None
        if stack is None:
            return None
        return await stack.__aexit__(*exc_info)

    async def connect(self) -> None:
        """Connect without `async with`; pair with `close()`."""
        await self.__aenter__()

    async def close(self) -> None:
        """Stop the telemetry subscriptions and release MAVSDK. Idempotent."""
        await self.__aexit__(None, None, None)

    async def _stop_subscriptions(self) -> None:
        # The subscriptions are endless loops: ending the session is what stops them.
        tasks, self._tasks = self._tasks, []
        for task in tasks:
            task.cancel()
        await asyncio.gather(*tasks, return_exceptions=True)

    def _feed_done(self, task: asyncio.Task[None]) -> None:
        if not task.cancelled() and task.exception() is not None:
            self.feed_errors += 1
            _log.error("telemetry feed %s failed: %r", task.get_name(), task.exception())

    def _destroy_plugins(self) -> None:
        for plugin in (self._action, self._offboard, self._telemetry_plugin, self._geofence):
            if plugin is not None:
                plugin.destroy()
        self._action = self._offboard = self._telemetry_plugin = self._geofence = None

    def _subscribe(
        self,
        system: Any,
        tel: TelemetryAsync,
        changed: asyncio.Condition,
    ) -> None:
        def pv(data: Any) -> dict[str, Any]:
            p, v = data.position, data.velocity
            self._last_ned = (float(p.north_m), float(p.east_m), float(p.down_m))
            return {
                "position_enu_m": self._to_scenario(self._last_ned),
                "velocity_enu_m_s": FrameMap.velocity_to_scenario(
                    (v.north_m_s, v.east_m_s, v.down_m_s)),
            }

        feeds: list[tuple[Callable[[], AsyncIterator[Any]], Callable[[Any], dict[str, Any]]]] = [
            (tel.subscribe_position_velocity_ned, pv),
            (tel.subscribe_armed, lambda x: {"armed": bool(x)}),
            (tel.subscribe_in_air, lambda x: {"in_air": bool(x)}),
            (tel.subscribe_flight_mode, lambda x: {"flight_mode": x.name}),
            (tel.subscribe_landed_state, lambda x: {"landed_state": x.name}),
            (tel.subscribe_heading, lambda x: {"heading_ned_deg": float(x.heading_deg)}),
            (tel.subscribe_battery, battery_fields),
        ]
        for source, convert in feeds:
            self._spawn(self._follow(source, convert, changed, stamp=True), source)
        # MAVSDK's own link verdict is not vehicle telemetry: it leaves `stamp_s` alone.
        # What the autopilot says it refused (a second commander): not a vehicle state.
        self._spawn(self._follow(tel.subscribe_status_text, self._status_text, changed,
                                 stamp=False), tel.subscribe_status_text)
        connection = system.is_connected_state
        self._spawn(
            self._follow(connection, lambda x: {"connected": bool(x)}, changed, stamp=False),
            connection,
        )

    def _spawn(self, coro: Any, source: Any) -> None:
        name = f"mavsdk-{getattr(source, '__name__', 'feed')}"
        task = asyncio.create_task(coro, name=name)
        task.add_done_callback(self._feed_done)
        self._tasks.append(task)

    async def _follow(
        self,
        source: Callable[[], AsyncIterator[Any]],
        convert: Callable[[Any], dict[str, Any]],
        changed: asyncio.Condition,
        stamp: bool,
    ) -> None:
        loop = asyncio.get_running_loop()
        async for item in source():
            fields = convert(item)
            if stamp:
                fields["stamp_s"] = loop.time()
            self._telemetry = replace(self._telemetry, **fields)
            async with changed:
                changed.notify_all()

    def _status_text(self, item: Any) -> dict[str, Any]:
        refusal = parse_refusal(str(getattr(item, "text", "")))
        if refusal is None:
            return {}
        system_id, count = refusal
        known = self._telemetry.foreign_commands
        if count <= known.get(system_id, 0):
            return {}
        _log.warning("autopilot refused %d commands from system %d: a second commander on "
                     "the link", count, system_id)
        return {"foreign_commands": {**known, system_id: count}}

    # ---- frames --------------------------------------------------------------------

    def _to_scenario(self, ned_m: Vector3) -> Vector3:
        fm = self._frame_map
        return ned_to_enu(ned_m) if fm is None else fm.position_to_scenario(ned_m)

    @property
    def frame_map(self) -> FrameMap | None:
        return self._frame_map

    async def read_global_origin(self, timeout_s: float = 10.0) -> GeoPoint | None:
        """The autopilot's EKF origin (GPS_GLOBAL_ORIGIN, through MAVSDK's telemetry), or
        None if it has none (a refused request, no answer within `timeout_s`, or values
        out of range)."""
        tel = self._require(self._telemetry_plugin)
        try:
            async with asyncio.timeout(timeout_s):
                origin = await tel.get_gps_global_origin()
            return GeoPoint(float(origin.latitude_deg), float(origin.longitude_deg),
                            float(origin.altitude_m))
        except (TelemetryError, TimeoutError, GeoError) as exc:
            _log.warning("no global origin from the autopilot: %s", exc)
            return None

    def set_frame_map(self, frame_map: FrameMap) -> None:
        """From now on, positions are in the scenario frame through `frame_map`."""
        self._frame_map = frame_map
        if self._last_ned is not None:
            self._telemetry = replace(self._telemetry,
                                      position_enu_m=self._to_scenario(self._last_ned))

    async def upload_fence(
        self, polygons: Sequence[tuple[bool, Sequence[tuple[float, float]]]]
    ) -> None:
        """Give the autopilot its fence: (inclusion, [(latitude, longitude) deg, ...]) per
        polygon (MAVSDK's geofence plugin; an empty list clears the fence)."""
        geofence = self._require(self._geofence)
        for _, vertices in polygons:
            if len(vertices) < 3 or not all(_is_finite(v) for v in vertices):
                raise ValueError("a fence polygon needs at least 3 finite vertices")
        data = GeofenceData(polygons=[
            Polygon([Point(lat, lon) for lat, lon in vertices],
                    FenceType.INCLUSION if inclusion else FenceType.EXCLUSION)
            for inclusion, vertices in polygons])
        try:
            if polygons:
                await geofence.upload_geofence(data)
            else:
                await geofence.clear_geofence()
        except GeofenceError as exc:
            raise VehicleError(f"fence upload failed: {exc.result.name}") from exc

    # ---- state ---------------------------------------------------------------------

    @property
    def telemetry(self) -> VehicleTelemetry:
        return self._telemetry

    @property
    def counters(self) -> SetpointCounters:
        return self._counters

    def link_age_s(self, now: float | None = None) -> float:
        """Seconds since the latest telemetry (infinite before any), on the event-loop clock."""
        stamp = self._telemetry.stamp_s
        if stamp is None:
            return math.inf
        current = asyncio.get_running_loop().time() if now is None else now
        return max(0.0, current - stamp)

    async def offboard_is_active(self) -> bool:
        """MAVSDK's own view: in OFFBOARD and streaming setpoints."""
        return bool(await self._require(self._offboard).is_active())

    async def wait_for(
        self, predicate: Callable[[VehicleTelemetry], bool], timeout_s: float, what: str
    ) -> VehicleTelemetry:
        """Wait until `predicate(telemetry)` holds; VehicleTimeoutError after `timeout_s`."""
        changed = self._require(self._changed)
        try:
            async with asyncio.timeout(timeout_s), changed:
                await changed.wait_for(lambda: predicate(self._telemetry))
        except TimeoutError:
            raise VehicleTimeoutError(
                f"{what}: not reached within {timeout_s:g} s ({self._telemetry})"
            ) from None
        return self._telemetry

    # ---- commands ------------------------------------------------------------------

    @staticmethod
    def _require(plugin: Any) -> Any:
        if plugin is None:
            raise VehicleError("not connected: use `async with MavsdkVehicle(...)`")
        return plugin

    async def _act(self, what: str, call: Callable[[], Any]) -> None:
        try:
            await call()
        except (ActionError, OffboardError) as exc:
            raise VehicleError(f"{what} failed: {exc.result.name}") from exc

    async def arm(self) -> None:
        action = self._require(self._action)
        await self._act("arm", action.arm)

    async def disarm(self) -> None:
        action = self._require(self._action)
        await self._act("disarm", action.disarm)

    async def takeoff(
        self, altitude_m: float | None = None, timeout_s: float = 60.0, tolerance_m: float = 0.2
    ) -> float:
        """Take off to `altitude_m` above the ground (the autopilot's MIS_TAKEOFF_ALT if None).

        Returns once in the air within `tolerance_m` of that altitude; returns the altitude.
        """
        action = self._require(self._action)
        if altitude_m is not None:
            if not math.isfinite(altitude_m) or altitude_m <= 0.0:
                raise ValueError(f"altitude_m must be finite and > 0, got {altitude_m!r}")
            await self._act(
                "set take-off altitude", lambda: action.set_takeoff_altitude(altitude_m)
            )
        try:
            target = float(await action.get_takeoff_altitude())
        except ActionError as exc:
            raise VehicleError(f"read take-off altitude failed: {exc.result.name}") from exc
        start = await self.wait_for(lambda t: t.position_enu_m is not None, 5.0, "position")
        ground_up = start.position_enu_m[2] if start.position_enu_m is not None else 0.0
        await self._act("take-off", action.takeoff)

        def at_altitude(t: VehicleTelemetry) -> bool:
            return (
                t.landed_state == "IN_AIR"
                and t.position_enu_m is not None
                and t.position_enu_m[2] - ground_up >= target - tolerance_m
            )

        await self.wait_for(at_altitude, timeout_s, f"take-off to {target:g} m")
        return target

    async def start_offboard(self, initial_velocity_enu: Sequence[float] = (0.0, 0.0, 0.0)) -> None:
        """Send a first setpoint, then switch to OFFBOARD (PX4 needs the stream first)."""
        offboard = self._require(self._offboard)
        if await self.set_velocity_enu(initial_velocity_enu) is SetpointOutcome.REFUSED:
            raise ValueError(f"initial_velocity_enu must be finite, got {initial_velocity_enu!r}")
        await self._act("start offboard", offboard.start)

    async def set_velocity_enu(
        self, velocity_enu: Sequence[float], yaw_enu_rad: float | None = None
    ) -> SetpointOutcome:
        """Send a velocity setpoint (m/s, ENU; 2 components mean no vertical speed).

        `yaw_enu_rad` (counter-clockwise from east) sets the heading; None keeps the
        previous one (at first, the current heading).
        """
        offboard = self._require(self._offboard)
        if len(velocity_enu) not in (2, 3):
            raise ValueError(f"velocity_enu must have 2 or 3 components, got {len(velocity_enu)}")
        yaw_ok = yaw_enu_rad is None or _is_finite([yaw_enu_rad])
        if not yaw_ok or not _is_finite(velocity_enu):
            self._counters = replace(self._counters, refused=self._counters.refused + 1)
            return SetpointOutcome.REFUSED
        limited, clipped = limit_velocity(velocity_enu, self.limits)
        north, east, down = enu_to_ned(limited)
        if yaw_enu_rad is not None:
            self._yaw_ned_deg = math.degrees(yaw_enu_to_ned(yaw_enu_rad))
        elif self._yaw_ned_deg is None:
            heading = self._telemetry.heading_ned_deg
            self._yaw_ned_deg = heading if heading is not None and math.isfinite(heading) else 0.0
        setpoint = VelocityNedYaw(north, east, down, self._yaw_ned_deg)
        # MAVSDK's call only stores the setpoint and queues its message: made on the loop,
        # not through the binding's executor (a thread round trip per setpoint, 20 Hz).
        sync = getattr(offboard, "_plugin", None)
        if sync is not None:
            try:
                sync.set_velocity_ned(setpoint)
            except OffboardError as exc:
                raise VehicleError(f"velocity setpoint failed: {exc.result.name}") from exc
        else:
            await self._act("velocity setpoint", lambda: offboard.set_velocity_ned(setpoint))
        self._counters = replace(
            self._counters,
            sent=self._counters.sent + 1,
            clipped=self._counters.clipped + int(clipped),
        )
        return SetpointOutcome.CLIPPED if clipped else SetpointOutcome.SENT

    async def hold(self, wait: bool = True, timeout_s: float = 5.0) -> None:
        """Stop and hold position: leave offboard (to AUTO/LOITER) or switch to hold.

        With `wait`, return once the autopilot reports HOLD.
        """
        offboard = self._require(self._offboard)
        if await offboard.is_active():
            await self._act("stop offboard", offboard.stop)
        else:
            action = self._require(self._action)
            await self._act("hold", action.hold)
        if wait:
            await self.wait_for(lambda t: t.flight_mode == "HOLD", timeout_s, "hold")

    async def return_to_launch(self) -> None:
        """Fly home and land there (the autopilot's RTL); returns once it accepted."""
        action = self._require(self._action)
        await self._act("return to launch", action.return_to_launch)

    async def land(self, wait: bool = True, timeout_s: float = 120.0) -> None:
        """Land where it is; with `wait`, return once on the ground and disarmed."""
        action = self._require(self._action)
        await self._act("land", action.land)
        if wait:
            await self.wait_for(
                lambda t: t.armed is False and t.landed_state == "ON_GROUND", timeout_s, "landing"
            )
