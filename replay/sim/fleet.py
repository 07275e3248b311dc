"""Run N simulated vehicles in one process, each on its own numbered UDP port.

Each vehicle sends from an ephemeral port to where MAVSDK listens (the vehicle
side is `udpout:127.0.0.1:PORT`, the agent connects with
`udpin://127.0.0.1:PORT`), so vehicles can be started before or after their
agents. One thread serves every vehicle: it sleeps in `select` until a socket is
readable or a telemetry message is due.

Specs are plain data; :func:`vehicle_specs` makes them from a scenario. As on PX4, each
vehicle has by default its own EKF origin at its home (where it stands at start, its local
position (0, 0, 0)): the geodetic point of its scenario start (ground below it) in the
scenario's frame (its ``origin``, else `planner.geo.DEFAULT_ORIGIN`, PX4 SITL's home), or a
home given per vehicle. ``shared_origin`` gives them all the scenario's origin instead, their
local positions then being the scenario frame's (in NED), as before per-vehicle origins.

Each vehicle has a battery (`replay.sim.battery`) sized by its scenario ``endurance``
(`replay.sim.battery.DEFAULT_ENDURANCE_S` without one) and, with a ``gcs_port``, a second
MAVLink link for a ground station: it sends to ``udpout:HOST:GCS_PORT``, where the ground
station listens (as PX4 SITL's second instance sends to QGroundControl on 14550). The
runner applies an operator's scripted mode changes (`replay.sim.operator`) at their sim
times.
"""

from __future__ import annotations

import argparse
import math
import selectors
import signal
import threading
import types
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import TYPE_CHECKING

from planner.frames import enu_to_ned
from planner.geo import enu_to_geodetic, geodetic_to_enu, geodetic_to_ned
from replay.sim.autopilot import CommandResult, PointMassAutopilot, VehicleLimits
from replay.sim.battery import Battery
from replay.sim.clock import Clock, RealTimeClock
from replay.sim.commanders import DEFAULT_COMMANDERS
from replay.sim.geodesy import DEFAULT_ORIGIN, GeoPoint
from replay.sim.mavlink_vehicle import MavlinkVehicle, VehicleStats
from replay.sim.operator import OperatorEvent, OperatorScript
from replay.sim.udp_link import UdpLink

if TYPE_CHECKING:
    from planner.scenario import Scenario

DEFAULT_BASE_PORT = 14540
_MAX_WAIT_S = 0.05  # how often the loop looks at the stop flag


class SimSpecError(ValueError):
    """A vehicle spec is malformed (bad port, start or limits, duplicate id or port)."""


@dataclass(frozen=True)
class VehicleSpec:
    """One simulated vehicle.

    uav_id: the UAV's name (for logs and the returned stats).
    port: the UDP port the agent's MAVSDK listens on (`udpin://HOST:PORT`).
    start_ned_m: where it stands, local NED (m) about the origin; its `down` is the ground.
    v_max_m_s, a_max_m_s2: speed and acceleration limits (Euclidean, > 0).
    host: loopback by default.
    system_id: its MAVLink system id.
    params: PX4 parameter overrides (`replay.sim.autopilot.PARAMS`).
    """

    uav_id: str
    port: int
    start_ned_m: tuple[float, float, float]
    v_max_m_s: float
    a_max_m_s2: float
    host: str = "127.0.0.1"
    system_id: int = 1
    params: Mapping[str, float] = field(default_factory=lambda: MappingProxyType({}))
    commanders: tuple[int, ...] = DEFAULT_COMMANDERS
    """System ids whose commands it obeys besides its own (`replay.sim.commanders`)."""
    origin: GeoPoint | None = None
    """Its EKF origin (local NED (0, 0, 0)); None: the fleet's origin."""
    publish_origin: bool = True
    """False: a vehicle without a global origin (no GPS_GLOBAL_ORIGIN)."""
    endurance_s: float | None = None
    """Full-speed flight time of a full battery [s]; None: the battery model's default."""
    battery: float = 1.0
    """Start charge, fraction of full, 0 … 1."""
    gcs_port: int | None = None
    """Where a ground station listens for this vehicle's second link; None: no such link."""

    def __post_init__(self) -> None:
        if not 0 < self.port < 65536:
            raise SimSpecError(f"{self.uav_id}: port must be in 1..65535, got {self.port}")
        if len(self.start_ned_m) != 3 or not all(math.isfinite(x) for x in self.start_ned_m):
            raise SimSpecError(f"{self.uav_id}: start_ned_m must be 3 finite numbers")
        if not 1 <= self.system_id <= 255:
            raise SimSpecError(f"{self.uav_id}: system_id must be in 1..255")
        if not self.commanders or not all(1 <= s <= 255 for s in self.commanders):
            raise SimSpecError(f"{self.uav_id}: commanders must be system ids in 1..255")
        if not math.isfinite(self.battery) or not 0.0 <= self.battery <= 1.0:
            raise SimSpecError(f"{self.uav_id}: battery must be within 0 … 1, got "
                               f"{self.battery!r}")
        if self.endurance_s is not None and (not math.isfinite(self.endurance_s)
                                             or self.endurance_s <= 0.0):
            raise SimSpecError(f"{self.uav_id}: endurance_s must be finite and > 0")
        if self.gcs_port is not None and not 0 < self.gcs_port < 65536:
            raise SimSpecError(f"{self.uav_id}: gcs_port must be in 1..65535, got "
                               f"{self.gcs_port}")

    @property
    def vehicle_url(self) -> str:
        """The vehicle's side of the link."""
        return f"udpout:{self.host}:{self.port}"

    @property
    def mavsdk_url(self) -> str:
        """What the agent passes to MAVSDK to fly this vehicle."""
        return f"udpin://{self.host}:{self.port}"


def numbered_specs(
    starts_ned_m: Mapping[str, Sequence[float]],
    v_max_m_s: float,
    a_max_m_s2: float,
    base_port: int = DEFAULT_BASE_PORT,
) -> list[VehicleSpec]:
    """One spec per UAV, on ports `base_port + i` in the mapping's order."""
    return [
        VehicleSpec(uav_id, base_port + i, (float(s[0]), float(s[1]), float(s[2])),
                    v_max_m_s, a_max_m_s2)
        for i, (uav_id, s) in enumerate(starts_ned_m.items())
    ]


def build_vehicle(
    spec: VehicleSpec,
    clock: Clock,
    origin: GeoPoint = DEFAULT_ORIGIN,
    physics_dt_s: float = 0.02,
) -> MavlinkVehicle:
    """A vehicle for `spec` on its own UDP socket."""
    try:
        limits = VehicleLimits(v_max_m_s=spec.v_max_m_s, a_max_m_s2=spec.a_max_m_s2)
        battery = Battery(spec.endurance_s, spec.battery)
        model = PointMassAutopilot(spec.start_ned_m, limits, spec.params, physics_dt_s,
                                   battery=battery)
    except ValueError as exc:
        raise SimSpecError(f"{spec.uav_id}: {exc}") from exc
    link = UdpLink(spec.vehicle_url)
    try:
        gcs = None if spec.gcs_port is None else UdpLink(f"udpout:{spec.host}:{spec.gcs_port}")
    except BaseException:
        link.close()
        raise
    return MavlinkVehicle(
        model, link, clock, system_id=spec.system_id,
        origin=spec.origin if spec.origin is not None else origin,
        commanders=spec.commanders, publish_origin=spec.publish_origin, gcs_link=gcs,
    )


def _check_unique(specs: Sequence[VehicleSpec]) -> None:
    ids = [s.uav_id for s in specs]
    ports = [(s.host, s.port) for s in specs]
    ports += [(s.host, s.gcs_port) for s in specs if s.gcs_port is not None]
    if len(set(ids)) != len(ids):
        raise SimSpecError(f"duplicate uav_id in {ids}")
    if len(set(ports)) != len(ports):
        raise SimSpecError(f"duplicate port in {[p for _, p in ports]} (MAVSDK and "
                           f"ground-station ports must all differ)")


COALESCE_S = 0.002
"""A vehicle's telemetry is sent up to this late [s, link time]: the streams due within it
(30 Hz position, 10 Hz global position and attitude ... fall due together, within float
rounding) go out in one round, one datagram (`_update`), rather than one wake-up each."""


def _update(vehicle: MavlinkVehicle) -> float:
    """One round of a vehicle, its sends gathered into as few datagrams as fit
    (`UdpLink.corked`)."""
    with vehicle.link.corked():
        return vehicle.update()


class VehicleRunner:
    """Serves several vehicles from one thread until a stop event is set, applying the
    operator's scripted mode changes (`replay.sim.operator`) as their times come; each
    applied event is told to `say` (one line)."""

    def __init__(
        self,
        vehicles: Mapping[str, MavlinkVehicle],
        clock: Clock,
        operator_events: Sequence[OperatorEvent] = (),
        say: Callable[[str], None] | None = None,
    ) -> None:
        self.vehicles = dict(vehicles)
        self.clock = clock
        unknown = {e.uav for e in operator_events} - set(self.vehicles)
        if unknown:
            raise SimSpecError(f"operator event for unknown UAV {sorted(unknown)[0]!r}")
        self._script = OperatorScript(operator_events)
        self._say = say if say is not None else (lambda line: print(line, flush=True))

    def _apply_operator_events(self) -> None:
        if not len(self._script):
            return
        for event in self._script.due(self.clock.sim_s()):
            vehicle = self.vehicles[event.uav]
            before = vehicle.snapshot().mode
            result = vehicle.operator_set_mode(event.mode.autopilot_mode)
            outcome = "" if result is CommandResult.ACCEPTED else f": {result.name}"
            self._say(f"{event.uav}: operator mode {event.mode.value} at {event.at_s:g} s "
                      f"(was {before.name}){outcome}")

    def run(self, stop: threading.Event) -> None:
        with selectors.DefaultSelector() as selector:
            for vehicle in self.vehicles.values():
                selector.register(vehicle.link, selectors.EVENT_READ, vehicle)
                if vehicle.gcs_link is not None:
                    selector.register(vehicle.gcs_link, selectors.EVENT_READ, vehicle)
            wake = {id(v): _update(v) for v in self.vehicles.values()}
            while not stop.is_set():
                now = self.clock.link_s()
                timeout = min(max(min(wake.values(), default=now) + COALESCE_S - now, 0.0),
                              _MAX_WAIT_S)
                ready = {id(key.data) for key, _ in selector.select(timeout)}
                self._apply_operator_events()
                now = self.clock.link_s()
                for vehicle in self.vehicles.values():
                    if id(vehicle) in ready or wake[id(vehicle)] <= now:
                        wake[id(vehicle)] = _update(vehicle)

    def close(self) -> None:
        for vehicle in self.vehicles.values():
            vehicle.close()


class RunningVehicles:
    """Vehicles served from a background thread; a context manager that stops them."""

    def __init__(self, runner: VehicleRunner) -> None:
        self.runner = runner
        self._stop = threading.Event()
        self._thread = threading.Thread(
            target=runner.run, args=(self._stop,), name="skein-vehicles", daemon=True
        )
        self._thread.start()

    @property
    def vehicles(self) -> dict[str, MavlinkVehicle]:
        return self.runner.vehicles

    def stop(self) -> dict[str, VehicleStats]:
        """Stop serving, close the sockets and return each vehicle's stats."""
        self._stop.set()
        self._thread.join()
        stats = {uav_id: v.stats for uav_id, v in self.vehicles.items()}
        self.runner.close()
        return stats

    def __enter__(self) -> RunningVehicles:
        return self

    def __exit__(self, *exc: object) -> None:
        if self._thread.is_alive():
            self.stop()


def _build_all(
    specs: Iterable[VehicleSpec], clock: Clock, origin: GeoPoint,
    operator_events: Sequence[OperatorEvent] = (), say: Callable[[str], None] | None = None,
) -> VehicleRunner:
    spec_list = list(specs)
    _check_unique(spec_list)
    vehicles: dict[str, MavlinkVehicle] = {}
    try:
        for spec in spec_list:
            vehicles[spec.uav_id] = build_vehicle(spec, clock, origin)
    except BaseException:
        for vehicle in vehicles.values():
            vehicle.close()
        raise
    try:
        return VehicleRunner(vehicles, clock, operator_events, say)
    except BaseException:
        for vehicle in vehicles.values():
            vehicle.close()
        raise


def start_vehicles(
    specs: Iterable[VehicleSpec],
    time_scale: float = 1.0,
    origin: GeoPoint = DEFAULT_ORIGIN,
    *,
    operator_events: Sequence[OperatorEvent] = (),
    say: Callable[[str], None] | None = None,
) -> RunningVehicles:
    """Start the vehicles in a background thread (real time × `time_scale` for the physics)."""
    return RunningVehicles(_build_all(specs, RealTimeClock(time_scale), origin,
                                      operator_events, say))


def run_vehicles(
    specs: Iterable[VehicleSpec],
    time_scale: float = 1.0,
    *,
    origin: GeoPoint = DEFAULT_ORIGIN,
    stop: threading.Event | None = None,
    on_ready: Callable[[Mapping[str, MavlinkVehicle]], None] | None = None,
    operator_events: Sequence[OperatorEvent] = (),
    say: Callable[[str], None] | None = None,
) -> dict[str, VehicleStats]:
    """Serve the vehicles in this thread until `stop` is set or SIGINT / SIGTERM arrives.

    Signal handlers are installed only when called from the main thread, and the
    previous ones are restored on return. Returns each vehicle's stats.
    """
    stop_event = stop if stop is not None else threading.Event()
    runner = _build_all(specs, RealTimeClock(time_scale), origin, operator_events, say)
    previous: dict[signal.Signals,
                   Callable[[int, types.FrameType | None], object] | int | None] = {}

    def _on_signal(signum: int, frame: types.FrameType | None) -> None:
        stop_event.set()

    try:
        if threading.current_thread() is threading.main_thread():
            for signum in (signal.SIGINT, signal.SIGTERM):
                previous[signum] = signal.signal(signum, _on_signal)
        if on_ready is not None:
            on_ready(runner.vehicles)
        runner.run(stop_event)
        return {uav_id: v.stats for uav_id, v in runner.vehicles.items()}
    finally:
        for signum, handler in previous.items():
            signal.signal(signum, handler)
        runner.close()


def scenario_origin(scenario: Scenario) -> GeoPoint:
    """The geodetic point of the scenario frame's (0, 0, 0): its ``origin`` or the default."""
    return scenario.origin if scenario.origin is not None else DEFAULT_ORIGIN


def vehicle_specs(
    scenario: Scenario,
    base_port: int,
    altitude_2d: float | None = None,
    *,
    shared_origin: bool = False,
    homes: Mapping[str, GeoPoint] | None = None,
    origins: Mapping[str, GeoPoint] | None = None,
    without_origin: Iterable[str] = (),
) -> list[VehicleSpec]:
    """One :class:`VehicleSpec` per UAV, standing on the ground below its start.

    By default each has its EKF origin at its home: ``homes[uav]`` if given (it then stands
    there, wherever its scenario start is), else the ground below its scenario start. With
    ``shared_origin`` all share the scenario's origin (``homes`` is then refused).
    ``origins[uav]`` puts its EKF origin there instead, away from its home (an EKF that
    started elsewhere): it still stands at its home, which its local position then shows.
    UAVs in ``without_origin`` publish no global origin. 2D take-off (``MIS_TAKEOFF_ALT``):
    ``altitude_2d`` if given, else the scenario's ``cruise_altitude_m``.
    """
    homes = dict(homes or {})
    origins = dict(origins or {})
    unknown = set(homes) | set(origins) | set(without_origin)
    unknown -= {v.id for v in scenario.vehicles}
    if unknown:
        raise SimSpecError(f"no UAV {sorted(unknown)[0]!r} in the scenario")
    if shared_origin and (homes or origins):
        raise SimSpecError("a home or origin per vehicle needs per-vehicle origins "
                           "(not --shared-origin)")
    origin = scenario_origin(scenario)
    withheld = set(without_origin)
    if altitude_2d is None:
        altitude_2d = scenario.cruise_altitude_m
    specs = []
    for i, v in enumerate(scenario.vehicles):
        x, y = v.start[0], v.start[1]
        t = scenario.terrain
        ground = t.height_at(x, y) if t is not None and t.contains_xy(x, y) else 0.0
        takeoff = altitude_2d if scenario.dim == 2 else max(1.0, v.start[2] - ground)
        home = origin
        if shared_origin:
            north, east, down = enu_to_ned((x, y, ground))
        else:
            north, east, down = 0.0, 0.0, 0.0
            given = homes.get(v.id)
            if given is None:
                home = enu_to_geodetic((x, y, ground), origin)
            else:
                home = given
                hx, hy, _ = geodetic_to_enu(home, origin)
                if t is not None and t.contains_xy(hx, hy):
                    ground = t.height_at(hx, hy)
                    takeoff = altitude_2d if scenario.dim == 2 else max(1.0, v.start[2] - ground)
            ekf = origins.get(v.id)
            if ekf is not None:  # it stands at its home, seen from an origin elsewhere
                north, east, down = geodetic_to_ned(home, ekf)
                home = ekf
        specs.append(VehicleSpec(v.id, base_port + i, (float(north), float(east), float(down)),
                                 v.v_max, v.a_max, system_id=1 + i,
                                 params={"MIS_TAKEOFF_ALT": float(takeoff)}, origin=home,
                                 publish_origin=v.id not in withheld,
                                 endurance_s=v.endurance if math.isfinite(v.endurance)
                                 else None))
    return specs


def main(argv: Sequence[str] | None = None) -> int:
    """`python -m replay.sim.fleet --count 4`: vehicles on a line 5 m apart, for manual runs."""
    parser = argparse.ArgumentParser(description="Simulated PX4-like point-mass vehicles.")
    parser.add_argument("--count", type=int, default=1, help="number of vehicles")
    parser.add_argument("--base-port", type=int, default=DEFAULT_BASE_PORT,
                        help="MAVSDK port of the first vehicle (udpin://127.0.0.1:PORT)")
    parser.add_argument("--time-scale", type=float, default=1.0, help="physics speed-up")
    parser.add_argument("--v-max", type=float, default=5.0, help="speed limit, m/s")
    parser.add_argument("--a-max", type=float, default=3.0, help="acceleration limit, m/s²")
    args = parser.parse_args(argv)
    starts = {f"uav{i}": (0.0, 5.0 * i, 0.0) for i in range(args.count)}
    specs = numbered_specs(starts, args.v_max, args.a_max, args.base_port)
    for spec in specs:
        print(f"{spec.uav_id}: MAVSDK {spec.mavsdk_url}")
    from replay.sim.stats import report_stats

    report_stats(run_vehicles(specs, args.time_scale))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
