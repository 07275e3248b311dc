"""Real parts for the agent's integration tests: a simulated vehicle on a free UDP port,
MAVSDK over real UDP (optionally through a relay the test can cut), a zenoh loopback
hub acting as the leader (assignments, and the FlightOrders of `OrderSender`: the
operator's go once the agent is ready, unless told not to), and the agent running as a
task of the test's event loop; `ground_station_mode`, a mode change sent to the vehicle
over MAVLink as a ground station would (system 255); and `RelayedSwarm`, the whole
local swarm (agent.cli.swarm) with a cuttable relay between every vehicle and its
agent."""

from __future__ import annotations

import asyncio
import contextlib
import json
import math
import selectors
import socket
import threading
import time
from collections.abc import AsyncIterator, Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from agent.agent_config import AgentConfig
from agent.cli.swarm import LocalSwarm, SwarmOptions
from agent.uav_agent import UavAgent
from comms.config import free_local_port, loopback_settings
from comms.messages import (
    AgentMode,
    AssignedWaypoint,
    Assignment,
    Command,
    FlightOrder,
    FlightPhase,
    Message,
)
from comms.session import Received, SwarmSession
from planner.scenario import Scenario, load_scenario
from replay.sim.autopilot import Mode
from replay.sim.fleet import RunningVehicles, VehicleSpec, start_vehicles, vehicle_specs
from replay.sim.mavlink_vehicle import MavlinkVehicle

SWARM = "agenttest"
ALTITUDE_2D_M = 3.0
"""The test scenario's cruise_altitude_m (the simulator's take-off altitude)."""

SCENARIO_YAML = """\
name: agent-test
dimensions: 2
cruise_altitude_m: 3.0
safety_margin: 0.5
min_separation: 3.0
sensor_range: 8.0
planning: {dt: 1.0, horizon: 8, budget: 0.5, waypoint_tolerance: 1.0}
vehicles:
  - {id: uav1, start: [0, 0], v_max: 4.0, a_max: 2.5}
  - {id: uav2, start: [0, 40], v_max: 4.0, a_max: 2.5}
waypoints:
  - {id: wp1, position: [20, 2]}
  - {id: wp2, position: [30, 14]}
  - {id: wp3, position: [15, 25]}
obstacles:
  - {id: box1, min: [8, -4], max: [12, 5]}
  - {id: hidden, min: [24, 6], max: [27, 10], known: false}
"""


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def write_agent_config(directory: Path, scenario_path: Path, mavlink_port: int, hub_port: int,
                       **settings: Any) -> Path:
    """An `skein agent --config` JSON file for uav1 of the test scenario, on the loopback hub."""
    config = directory / "agent.json"
    config.write_text(json.dumps({
        "uav_id": "uav1", "scenario": scenario_path.name,
        "mavlink_url": f"udpin://127.0.0.1:{mavlink_port}",
        "zenoh": loopback_settings(hub_port, hub=False), "swarm": SWARM, **settings,
    }))
    return config


def write_scenario(directory: Path) -> Path:
    path = directory / "agent-test.yaml"
    path.write_text(SCENARIO_YAML)
    return path


class UdpRelay:
    """Forwards MAVLink datagrams between a vehicle and MAVSDK; `cut()` drops them all.

    The vehicle sends to `vehicle_port` (a free one, unless given); the relay forwards to
    MAVSDK on `mavsdk_port` and MAVSDK's answers back to the vehicle.
    """

    def __init__(self, mavsdk_port: int, vehicle_port: int = 0) -> None:
        self.mavsdk_addr = ("127.0.0.1", mavsdk_port)
        self._vehicle_side = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._vehicle_side.bind(("127.0.0.1", vehicle_port))
        self._mavsdk_side = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._mavsdk_side.bind(("127.0.0.1", 0))
        self.vehicle_port = int(self._vehicle_side.getsockname()[1])
        self._vehicle_addr: tuple[str, int] | None = None
        self._cut = threading.Event()
        self._stop = threading.Event()
        self.dropped = 0
        self._thread = threading.Thread(target=self._run, name="udp-relay", daemon=True)
        self._thread.start()

    def cut(self) -> None:
        self._cut.set()

    def restore(self) -> None:
        self._cut.clear()

    def _run(self) -> None:
        with selectors.DefaultSelector() as sel:
            sel.register(self._vehicle_side, selectors.EVENT_READ)
            sel.register(self._mavsdk_side, selectors.EVENT_READ)
            while not self._stop.is_set():
                for key, _ in sel.select(0.05):
                    sock = key.fileobj
                    assert isinstance(sock, socket.socket)
                    try:
                        data, addr = sock.recvfrom(65535)
                    except OSError:
                        continue
                    if self._cut.is_set():
                        self.dropped += 1
                        continue
                    try:
                        if sock is self._vehicle_side:
                            self._vehicle_addr = addr
                            self._mavsdk_side.sendto(data, self.mavsdk_addr)
                        elif self._vehicle_addr is not None:
                            self._vehicle_side.sendto(data, self._vehicle_addr)
                    except OSError:
                        self.dropped += 1

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)
        self._vehicle_side.close()
        self._mavsdk_side.close()


ORDER_PERIOD_S = 1.0
"""The leader re-sends every standing FlightOrder this often [s]."""


class OrderSender:
    """Plays the leader's FlightOrders to one UAV: the standing order re-sent every
    `ORDER_PERIOD_S`, each change under a higher order_seq (a release also counts one
    more in release_seq)."""

    def __init__(self, session: SwarmSession, uav_id: str, leader_id: str = "leader") -> None:
        self.session = session
        self.uav_id = uav_id
        self.leader_id = leader_id
        self.order_seq = 0
        self.release_seq = 0
        self.phase: FlightPhase | None = None
        self.sent: list[tuple[float, FlightOrder]] = []
        """Every change, with its time.monotonic()."""
        self._tasks: list[asyncio.Task[None]] = []

    def current(self) -> FlightOrder:
        assert self.phase is not None
        return FlightOrder(leader_id=self.leader_id, uav_id=self.uav_id,
                           order_seq=self.order_seq, phase=self.phase,
                           release_seq=self.release_seq, stamp_ns=time.time_ns())

    def set(self, phase: FlightPhase, *, release: bool = False) -> FlightOrder:
        """A new order, published at once and then re-sent."""
        self.order_seq += 1
        self.release_seq += int(release)
        self.phase = phase
        order = self.current()
        self.sent.append((time.monotonic(), order))
        self.session.publish(order)
        if not any(t.get_name() == "orders-resend" for t in self._tasks if not t.done()):
            self._tasks.append(asyncio.create_task(self._resend(), name="orders-resend"))
        return order

    def release(self) -> FlightOrder:
        """The operator hands the UAV back (the phase stays)."""
        assert self.phase is not None
        return self.set(self.phase, release=True)

    async def _resend(self) -> None:
        while True:
            await asyncio.sleep(ORDER_PERIOD_S)
            self.session.publish(self.current())

    def go_when(self, ready: Callable[[], bool]) -> None:
        """The operator's go (FLY) once `ready()` (the agent reports READY)."""
        async def wait() -> None:
            while not ready():
                await asyncio.sleep(0.05)
            self.set(FlightPhase.FLY)

        self._tasks.append(asyncio.create_task(wait(), name="orders-go"))

    async def close(self) -> None:
        for task in self._tasks:
            task.cancel()
        await asyncio.gather(*self._tasks, return_exceptions=True)
        self._tasks = []


def ground_station_mode(sim: MavlinkVehicle, mode: Mode, system_id: int = 255) -> None:
    """Change the simulated vehicle's flight mode as a ground station would: a MAVLink
    COMMAND_LONG DO_SET_MODE from `system_id` (255: QGroundControl's), sent over UDP to
    the vehicle's own socket (its ack goes to the agent's MAVSDK, its peer)."""
    from pymavlink.dialects.v20 import common as mavlink

    mav = mavlink.MAVLink(None, srcSystem=system_id, srcComponent=190)
    main, sub = mode.value
    msg = mav.command_long_encode(sim.system_id, sim.component_id,
                                  mavlink.MAV_CMD_DO_SET_MODE, 0,
                                  mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, main, sub,
                                  0, 0, 0, 0)
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.sendto(msg.pack(mav), sim.link.local_address)


@dataclass
class Flight:
    """A running agent with its vehicle and a leader-side session."""

    scenario: Scenario
    agent: UavAgent
    leader: SwarmSession
    running: RunningVehicles
    relay: UdpRelay | None
    config: AgentConfig
    orders: OrderSender
    stop: asyncio.Event = field(default_factory=asyncio.Event)
    task: asyncio.Task[None] | None = None
    received: dict[str, list[tuple[float, Message]]] = field(default_factory=dict)

    def start_agent(self) -> None:
        """Start the agent (a fresh one when called again after `stop_agent`)."""
        self.stop = asyncio.Event()
        self.task = asyncio.create_task(self.agent.run(self.stop), name="agent")

    async def stop_agent(self) -> None:
        self.stop.set()
        if self.task is not None:
            with contextlib.suppress(asyncio.CancelledError):
                await asyncio.wait_for(self.task, 15.0)

    def go_when_ready(self) -> None:
        """The operator's go once the (current) agent reports READY."""
        self.orders.go_when(lambda: self.agent.mode is AgentMode.READY)

    async def wait_holding(self, timeout_s: float = 30.0) -> None:
        """Until the agent holds in offboard (it fails the test if the agent died)."""
        task = self.task
        assert task is not None
        await eventually(lambda: task.done() or self.agent.mode.value == "holding", timeout_s,
                         "agent up and holding")
        if task.done():
            task.result()

    async def restart_agent(self) -> UavAgent:
        """Stop the agent as systemd would (SIGTERM), then start a new process' worth."""
        await self.stop_agent()
        self.agent = UavAgent(self.config, self.scenario)
        self.start_agent()
        return self.agent

    @property
    def sim(self) -> MavlinkVehicle:
        return self.running.vehicles[self.agent.uav_id]

    def speed(self) -> float:
        return math.hypot(*self.sim.snapshot().velocity_ned_m_s)

    def messages(self, leaf: str) -> list[Message]:
        return [m for _, m in self.received.get(leaf, [])]

    def stamped(self, leaf: str) -> list[tuple[float, Message]]:
        return list(self.received.get(leaf, []))

    def assignment(self, epoch: int, waypoint_ids: list[str] | tuple[str, ...],
                   command: Command = Command.FLY) -> Assignment:
        by_id = {w.id: w for w in self.scenario.waypoints}
        return Assignment(
            mission_epoch=epoch, leader_id="leader", uav_id=self.agent.uav_id, command=command,
            waypoints=tuple(AssignedWaypoint(waypoint_id=w, position_enu_m=by_id[w].position)
                            for w in waypoint_ids),
            obstacle_map_version=0, stamp_ns=time.time_ns())

    async def send(self, message: Message, key: str | None = None) -> None:
        key = key or self.leader.keys.for_message(message)
        assert await self.leader.wait_for_subscribers(key), f"nobody subscribes to {key}"
        self.leader.publish(message, key=key)


async def eventually(check: Callable[[], bool], timeout_s: float, what: str,
                     poll_s: float = 0.02) -> float:
    """Wait until `check()`; returns the seconds it took; fails the test after `timeout_s`."""
    start = time.monotonic()
    while not check():
        assert time.monotonic() - start < timeout_s, f"{what}: not within {timeout_s:g} s"
        await asyncio.sleep(poll_s)
    return time.monotonic() - start


@contextlib.asynccontextmanager
async def flight(directory: Path, *, time_scale: float = 5.0, relay: bool = False,
                 uav_id: str = "uav1",
                 vehicle: Callable[[VehicleSpec], VehicleSpec] | None = None,
                 wait_holding: bool = True, go: bool = True,
                 **config: Any) -> AsyncIterator[Flight]:
    """Start a vehicle (optionally behind a relay; `vehicle` may change its spec), a leader
    session and the agent; with `go`, give the operator's go (a FLY order) once the agent
    is READY and wait until it holds in offboard (unless not `wait_holding`); stop
    everything on exit."""
    scenario_path = write_scenario(directory)
    scenario = load_scenario(scenario_path)
    mavsdk_port = free_udp_port()
    the_relay = UdpRelay(mavsdk_port) if relay else None
    vehicle_port = the_relay.vehicle_port if the_relay is not None else mavsdk_port
    index = scenario.vehicle_index(uav_id)
    spec = vehicle_specs(scenario, vehicle_port, ALTITUDE_2D_M)[index]
    spec = replace(spec, port=vehicle_port)
    if vehicle is not None:
        spec = vehicle(spec)
    hub = free_local_port()
    cfg = AgentConfig(uav_id=uav_id, scenario=scenario_path,
                      mavlink_url=f"udpin://127.0.0.1:{mavsdk_port}",
                      zenoh=loopback_settings(hub, hub=False), swarm=SWARM,
                      time_scale=time_scale, **config)
    with start_vehicles([spec], time_scale=time_scale) as running, \
            SwarmSession.open(loopback_settings(hub, hub=True), SWARM) as leader:
        result = Flight(scenario, UavAgent(cfg, scenario), leader, running, the_relay, cfg,
                        OrderSender(leader, uav_id))
        loop = asyncio.get_running_loop()

        def keep(rx: Received) -> None:
            leaf = rx.key.rsplit("/", 1)[-1]
            result.received.setdefault(leaf, []).append((loop.time(), rx.message))

        leader.subscribe(leader.keys.all_of_uav(uav_id), keep)
        result.start_agent()
        try:
            if go:
                result.go_when_ready()
                if wait_holding:
                    await result.wait_holding()
            yield result
        finally:
            await result.orders.close()
            await result.stop_agent()
            if the_relay is not None:
                the_relay.close()


class RelayedSwarm(LocalSwarm):
    """`skein swarm`'s processes, each agent reaching its vehicle through a `UdpRelay`
    (`relays[uav_id].cut()` cuts that vehicle's MAVLink link, both ways)."""

    def __init__(self, options: SwarmOptions, *, log: Callable[[str], None] = print) -> None:
        super().__init__(options, log=log)
        self.relays: dict[str, UdpRelay] = {}

    def _write_agent_config(self, uav_id: str, port: int) -> Path:
        # The vehicle sends to `port` (where the agent would listen): the relay takes it,
        # and the agent's MAVSDK listens behind the relay instead.
        relay = UdpRelay(free_udp_port(), vehicle_port=port)
        self.relays[uav_id] = relay
        return super()._write_agent_config(uav_id, relay.mavsdk_addr[1])

    async def close(self) -> None:
        try:
            await super().close()
        finally:
            for relay in self.relays.values():
                relay.close()
            self.relays = {}


def run(body: Callable[[], Any], timeout_s: float = 90.0) -> Any:
    async def bounded() -> Any:
        return await asyncio.wait_for(body(), timeout_s)

    return asyncio.run(bounded())


__all__ = [
    "ALTITUDE_2D_M",
    "ORDER_PERIOD_S",
    "SWARM",
    "Flight",
    "OrderSender",
    "RelayedSwarm",
    "UdpRelay",
    "eventually",
    "flight",
    "free_udp_port",
    "ground_station_mode",
    "run",
    "write_scenario",
]
