"""The whole swarm on one machine: leader, agents and simulated vehicles as processes.

    async with LocalSwarm(SwarmOptions(scenario=Path("examples/paper-2d.yaml"),
                                       out_dir=Path("out/paper"), time_scale=5)) as swarm:
        code = await swarm.wait_leader(timeout_s=120)
        report = await swarm.finish()

Processes (each `sys.executable -m agent.cli ...`, each in a process group of its own so
that a Ctrl-C reaches this process only, and it stops them in order):

- `skein sim SCENARIO`: one point-mass MAVLink vehicle per UAV, on consecutive free UDP
  ports; each agent's MAVSDK listens on its port (`udpin://127.0.0.1:PORT`). At exit
  it writes what each vehicle saw to OUT/logs/sim-stats.json (`--stats`), which the
  summary reads.
- `skein agent --config OUT/config/<uav>.yaml` per UAV (config written here).
- `skein leader SCENARIO` (its summary written to OUT/leader.json, its journal to
  OUT/leader-journal.jsonl: a leader started again resumes from it).
- `skein ctl ACTION` (the operator, on its own certificate): `go` once every UAV is ready
  (or, after the fleet timeout, those that are) unless
  `go=False`, then `pause`/`resume`/`abort` at `pause_at_s`/`resume_at_s`/`abort_at_s`
  wall seconds after the first assignment; each one's output in OUT/logs/ctl-N-ACTION.log,
  each outcome in `operator_log`, every CommandAck the hub sees in `acks`.

Zenoh on loopback: this process is the hub (it outlives every child, so a leader can be
killed and restarted, and it watches the mission for the display and the summary).
Secure by default: the hub is a zenoh router with mutual TLS and the swarm's access
control (comms.acl), on certificates made for this run only (OUT/config/tls, by
comms.certs); the leader and every agent connect to it as clients with their own
certificate, so each UAV may write only its own keys and only the leader assignments.
With `secure=False` (`skein swarm --insecure`) the hub is a plain TCP peer and the
others peers connecting to it and then to each other, and anyone on loopback may
publish anything.

Children never outlive this process: they are stopped on exit, on error, on Ctrl-C or
SIGTERM (SIGINT, then SIGTERM, then SIGKILL to each process group, with timeouts), and a
small reaper process kills every group still registered with it if this process dies
without doing so (even by SIGKILL: the reaper sees its pipe close).
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import math
import os
import random
import signal
import socket
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from types import MappingProxyType
from typing import IO, Any

import yaml

from agent.agent_config import MAX_TIME_SCALE
from agent.cli.swarm_monitor import SwarmMonitor
from agent.cli.swarm_report import (
    SwarmReport,
    VehicleFigures,
    build_report,
    offline_mission_time,
    plot_tracks,
    read_vehicle_figures,
)
from comms.acl import swarm_access_control
from comms.certs import OPERATOR_CN, write_swarm_certs
from comms.config import free_local_port, loopback_settings, merge_settings, mtls_settings
from comms.keys import KeyKind
from comms.messages import AgentMode, CommandAck, ControlAction, FlightOrder
from comms.session import Received, SwarmSession
from planner.scenario import Scenario, load_scenario
from replay.sim.stats import StatsFileError

DEFAULT_SWARM = "local"
STOP_TIMEOUT_S = 8.0
"""How long each stop signal (SIGINT, then SIGTERM) is given before the next."""
LOG_TAIL_LINES = 40
"""How much of the leader's log a mission that did not complete reports."""

# The reaper: a process of its own that outlives a killed launcher. It reads "add PGID" /
# "del PGID" (process groups), "ns NAME" and "link NAME" (network namespaces and links of
# a namespace swarm) and "done"; if its input closes without "done", it kills every group
# still registered, then every process left in the namespaces, and deletes them.
REAPER = """
import os, signal, subprocess, sys, time
groups, spaces, links = set(), [], []
for line in sys.stdin:
    word = line.split()
    if len(word) == 2 and word[0] == "add":
        groups.add(int(word[1]))
    elif len(word) == 2 and word[0] == "del":
        groups.discard(int(word[1]))
    elif len(word) == 2 and word[0] == "ns":
        spaces.append(word[1])
    elif len(word) == 2 and word[0] == "link":
        links.append(word[1])
    elif word == ["done"]:
        sys.exit(0)
for sig in (signal.SIGTERM, signal.SIGKILL):
    for g in groups:
        try:
            os.killpg(g, sig)
        except (ProcessLookupError, PermissionError):
            pass
    if groups and sig == signal.SIGTERM:
        time.sleep(2.0)
for ns in spaces:
    pids = subprocess.run(["ip", "netns", "pids", ns], capture_output=True, text=True)
    for pid in pids.stdout.split():
        try:
            os.kill(int(pid), signal.SIGKILL)
        except (ProcessLookupError, ValueError):
            pass
for ns in reversed(spaces):
    subprocess.run(["ip", "netns", "del", ns], capture_output=True)
for link in reversed(links):
    subprocess.run(["ip", "link", "del", link], capture_output=True)
"""


class SwarmError(RuntimeError):
    """The local swarm could not start or run (a child died, a timeout passed)."""


@dataclass(frozen=True)
class SwarmOptions:
    """How `skein swarm` runs. Times are wall seconds."""

    scenario: Path
    out_dir: Path
    time_scale: float = 1.0
    """The vehicles' physics and the agents' steps run this many times faster (> 0)."""
    swarm: str = DEFAULT_SWARM
    land: bool = False
    """Land at the end instead of holding."""
    fleet_timeout_s: float = 60.0
    record: bool = True
    """Every agent records its solves to OUT/<uav>.mcap."""
    leader_args: tuple[str, ...] = ()
    """Extra arguments for `skein leader` (e.g. ("--stale-after", "2"))."""
    sim_args: tuple[str, ...] = ()
    """Extra arguments for `skein sim` (e.g. ("--shared-origin",) or ("--home", "uav1=...")."""
    agent_settings: Mapping[str, Any] = field(default_factory=lambda: MappingProxyType({}))
    """Extra keys for every agent's config file (agent.agent_config)."""
    python: str = sys.executable
    secure: bool = True
    """mTLS and access control with certificates made for the run (else plain TCP)."""
    go: bool = True
    """Send the operator's `go` (`skein ctl go`) at the start; False: the swarm waits for
    an operator's `skein ctl go` (with OUT/config/zenoh-operator.json5)."""
    pause_at_s: float | None = None
    """`skein ctl pause` this many wall seconds after the first assignment."""
    resume_at_s: float | None = None
    """`skein ctl resume` this many wall seconds after the first assignment."""
    abort_at_s: float | None = None
    """`skein ctl abort` this many wall seconds after the first assignment."""
    journal: bool = True
    """The leader journals to OUT/leader-journal.jsonl (and a restarted one resumes)."""

    def __post_init__(self) -> None:
        if not (math.isfinite(self.time_scale) and 0 < self.time_scale <= MAX_TIME_SCALE):
            raise SwarmError(f"time scale must be > 0 and <= {MAX_TIME_SCALE:g}, "
                             f"got {self.time_scale}")
        if not (math.isfinite(self.fleet_timeout_s) and self.fleet_timeout_s > 0):
            raise SwarmError(f"fleet timeout must be > 0, got {self.fleet_timeout_s}")
        for name in ("pause_at_s", "resume_at_s", "abort_at_s"):
            value = getattr(self, name)
            if value is not None and not (math.isfinite(value) and value >= 0):
                raise SwarmError(f"{name.removesuffix('_s').replace('_', '-')} must be a "
                                 f"time >= 0, got {value}")
        if self.resume_at_s is not None and (self.pause_at_s is None or
                                             self.resume_at_s <= self.pause_at_s):
            raise SwarmError("resume-at needs a pause-at before it")

    def operator_schedule(self) -> list[tuple[float, ControlAction]]:
        """(seconds after the first assignment, action) of the scripted commands."""
        plan = [(t, a) for t, a in ((self.pause_at_s, ControlAction.PAUSE),
                                    (self.resume_at_s, ControlAction.RESUME),
                                    (self.abort_at_s, ControlAction.ABORT)) if t is not None]
        return sorted(plan, key=lambda p: p[0])


@dataclass(frozen=True)
class OperatorRun:
    """One `skein ctl` child: what it was asked and what it said."""

    action: str
    started_s: float
    """Wall seconds after the swarm started."""
    exit_code: int
    output: tuple[str, ...]
    duration_s: float


def _ephemeral_range() -> tuple[int, int]:
    try:
        low, high = Path("/proc/sys/net/ipv4/ip_local_port_range").read_text().split()
        return int(low), int(high)
    except (OSError, ValueError):
        return 32768, 60999


def free_udp_ports(count: int, host: str = "127.0.0.1", attempts: int = 200) -> int:
    """The first of `count` consecutive UDP ports free on `host` right now, below the
    system's ephemeral range: the vehicles' own sockets (ephemeral, bound while the agents
    start) can then never take an agent's port."""
    low, _ = _ephemeral_range()
    top = low - count if low - count > 10_000 else 65535 - count
    rng = random.Random()
    for _ in range(attempts):
        base = rng.randint(10_000, top)
        sockets: list[socket.socket] = []
        try:
            for port in range(base, base + count):
                s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                sockets.append(s)
                s.bind((host, port))
        except OSError:
            continue
        finally:
            for s in sockets:
                s.close()
        return base
    raise SwarmError(f"found no {count} consecutive free UDP ports on {host}")


class Child:
    """One child process in a process group of its own, its output in a log file."""

    def __init__(self, name: str, argv: Sequence[str], log_path: Path) -> None:
        self.name = name
        self.argv = list(argv)
        self.log_path = log_path
        self.process: asyncio.subprocess.Process | None = None
        self._log: IO[bytes] | None = None
        self._stopped = False

    async def start(self) -> None:
        self._log = self.log_path.open("ab")
        env = {**os.environ, "PYTHONUNBUFFERED": "1"}
        self.process = await asyncio.create_subprocess_exec(
            *self.argv, stdin=asyncio.subprocess.DEVNULL, stdout=self._log,
            stderr=asyncio.subprocess.STDOUT, env=env, process_group=0)

    @property
    def pid(self) -> int | None:
        return None if self.process is None else self.process.pid

    @property
    def running(self) -> bool:
        return self.process is not None and self.process.returncode is None

    @property
    def returncode(self) -> int | None:
        return None if self.process is None else self.process.returncode

    def send_signal(self, sig: int) -> None:
        """Send `sig` to the child's whole process group."""
        if self.running and self.pid is not None:
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.killpg(self.pid, sig)

    async def wait(self, timeout_s: float | None = None) -> int | None:
        if self.process is None:
            return None
        try:
            return await asyncio.wait_for(self.process.wait(), timeout_s)
        except TimeoutError:
            return None

    async def stop(self, first: int = signal.SIGINT, timeout_s: float = STOP_TIMEOUT_S) -> int:
        """Stop the group: `first`, then SIGTERM, then SIGKILL, each given `timeout_s`.
        Idempotent."""
        if self._stopped or self.process is None:
            self.close_log()
            return int(self.returncode if self.returncode is not None else 0)
        self._stopped = True
        exited_before = not self.running
        for sig in (first, signal.SIGTERM, signal.SIGKILL):
            if not self.running:
                break
            self.send_signal(sig)
            await self.wait(timeout_s)
        if self.process is not None and self.process.returncode is None:
            await self.process.wait()
        # members of the group that outlived the child itself (only right after its
        # exit: the group id of a child reaped long ago may belong to another by now)
        if self.pid is not None and not exited_before:
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.killpg(self.pid, signal.SIGKILL)
        self.close_log()
        return int(self.returncode if self.returncode is not None else -signal.SIGKILL)

    def close_log(self) -> None:
        if self._log is not None:
            self._log.close()
            self._log = None

    def log_text(self) -> str:
        try:
            return self.log_path.read_text(errors="replace")
        except FileNotFoundError:
            return ""


class LocalSwarm:
    """Leader, agents and simulated vehicles of one scenario, as child processes."""

    def __init__(self, options: SwarmOptions, *, log: Callable[[str], None] = print) -> None:
        self.options = options
        self.scenario: Scenario = load_scenario(options.scenario)
        self.scenario_path = options.scenario.resolve()
        self.out = options.out_dir
        self.log = log
        self.uav_ids = tuple(v.id for v in self.scenario.vehicles)
        self.monitor = SwarmMonitor(self.uav_ids, tuple(w.id for w in self.scenario.waypoints))
        self.hub: SwarmSession | None = None
        self.sim: Child | None = None
        self.agents: dict[str, Child] = {}
        self.leader: Child | None = None
        """The latest leader started."""
        self.leaders: list[Child] = []
        self.agent_runs: list[Child] = []
        """Every agent process started (restarts included)."""
        self.operator_log: list[OperatorRun] = []
        """Every `skein ctl` child, in order."""
        self.acks: list[CommandAck] = []
        """Every CommandAck seen on the swarm's keys."""
        self.orders: dict[str, FlightOrder | None] = dict.fromkeys(self.uav_ids)
        """The latest FlightOrder the leader sent each UAV."""
        self.first_assigned_at: float | None = None
        self._operator_task: asyncio.Task[None] | None = None
        self._ctl_count = 0
        self._ctl_children: list[Child] = []
        self._agent_starts: dict[str, int] = {}
        self.started_at: float | None = None
        self._reaper: asyncio.subprocess.Process | None = None
        self._zenoh_file = self.out / "config" / "zenoh-peer.json5"
        self._sim_stats = self.out / "logs" / "sim-stats.json"
        self._tls_dir = self.out / "config" / "tls"
        self._handles: list[Any] = []
        self._registered: set[int] = set()
        self.base_port = 0
        self.hub_port = 0

    # --- lifetime -------------------------------------------------------------------

    async def __aenter__(self) -> LocalSwarm:
        try:
            await self.start()
        except BaseException:
            await self.close()
            raise
        return self

    async def __aexit__(self, *exc_info: object) -> None:
        await self.close()

    async def start(self) -> None:
        """Write the configs, open the hub, start the vehicles, the agents, the leader."""
        loop = asyncio.get_running_loop()
        for sub in ("config", "logs"):
            (self.out / sub).mkdir(parents=True, exist_ok=True)
        self.hub_port = free_local_port()
        self.base_port = free_udp_ports(len(self.uav_ids))
        self.hub = SwarmSession.open(self._hub_settings(), self.options.swarm)
        self._watch(self.hub, loop)
        self._reaper = await asyncio.create_subprocess_exec(
            self.options.python, "-c", REAPER, stdin=asyncio.subprocess.PIPE,
            stdout=asyncio.subprocess.DEVNULL, stderr=asyncio.subprocess.DEVNULL,
            process_group=0)
        self.started_at = time.monotonic()
        self.sim = await self._spawn("sim", [
            "sim", str(self.scenario_path), "--base-port", str(self.base_port),
            "--time-scale", f"{self.options.time_scale:g}", "--stats", str(self._sim_stats),
            *self.options.sim_args])
        for i, uav_id in enumerate(self.uav_ids):
            self._write_agent_config(uav_id, self.base_port + i)
            await self.start_agent(uav_id)
        await self.start_leader()
        self._operator_task = asyncio.create_task(self._operate())

    async def start_agent(self, uav_id: str) -> Child:
        """Start `uav_id`'s agent (again, after `kill_agent`: on the same config)."""
        current = self.agents.get(uav_id)
        if current is not None and current.running:
            raise SwarmError(f"the agent of {uav_id} is already running")
        n = self._agent_starts.get(uav_id, 0) + 1
        self._agent_starts[uav_id] = n
        config = self.out / "config" / f"{uav_id}.yaml"
        child = await self._spawn(uav_id if n == 1 else f"{uav_id}-{n}",
                                  ["agent", "--config", str(config), *self._insecure()])
        self.agents[uav_id] = child
        self.agent_runs.append(child)
        return child

    async def restart_agent(self, uav_id: str, sig: int = signal.SIGKILL) -> Child:
        """Kill `uav_id`'s agent (SIGKILL by default), wait for it to exit, start it again."""
        child = self.agents[uav_id]
        child.send_signal(sig)
        await child.wait(STOP_TIMEOUT_S)
        return await self.start_agent(uav_id)

    async def ctl(self, action: ControlAction | str, uav_id: str | None = None,
                  wait_s: float = 30.0) -> OperatorRun:
        """Run `skein ctl ACTION [UAV]` with the operator's config; its outcome."""
        action = ControlAction(action)
        self._ctl_count += 1
        name = f"ctl-{self._ctl_count}-{action.value}"
        args = ["ctl", "--zenoh", str(self._zenoh_path(OPERATOR_CN).resolve()),
                *self._insecure(), "--swarm", self.options.swarm, "--wait", f"{wait_s:g}",
                action.value, *([uav_id] if uav_id is not None else [])]
        t0 = time.monotonic()
        started = t0 - (self.started_at or t0)
        child = await self._spawn(name, args)
        self._ctl_children.append(child)
        try:
            code = await child.wait()
        finally:
            if child.running:  # cancelled: the swarm is stopping
                await child.stop(signal.SIGTERM, timeout_s=2.0)
            child.close_log()
            self._forget_exited()
        lines = tuple(line for line in child.log_text().splitlines() if line.strip())
        run = OperatorRun(action.value + (f" {uav_id}" if uav_id else ""), round(started, 3),
                          int(code if code is not None else -1), lines,
                          round(time.monotonic() - t0, 3))
        self.operator_log.append(run)
        for line in lines:
            self.log(f"operator: {line}")
        return run

    async def _wait_ready(self) -> None:
        """Until every UAV reports `ready` (or, after `fleet_timeout_s`, at least one does),
        as an operator waits before the go: an agent takes a go heard before it is ready
        as one already in force, and waits for a new one."""
        deadline = time.monotonic() + self.options.fleet_timeout_s
        while True:
            ready = [u for u, t in self.monitor.uavs.items()
                     if t.state is not None and t.state.mode is AgentMode.READY]
            if len(ready) == len(self.uav_ids) or (ready and time.monotonic() >= deadline):
                return
            await asyncio.sleep(0.1)

    async def _operate(self) -> None:
        """The scripted operator: go at the start, then the timed commands, each a `skein
        ctl` of its own started on time (one still waiting for its ack does not delay the
        next)."""
        runs: list[asyncio.Task[OperatorRun]] = []
        try:
            if self.options.go:
                await self._wait_ready()
                runs.append(asyncio.create_task(self.ctl(ControlAction.GO, wait_s=60.0)))
            schedule = self.options.operator_schedule()
            while schedule and self.first_assigned_at is None:
                if self.monitor.epoch >= 1:
                    self.first_assigned_at = time.monotonic()
                else:
                    await asyncio.sleep(0.05)
            for at, action in schedule:
                assert self.first_assigned_at is not None
                delay = self.first_assigned_at + at - time.monotonic()
                if delay > 0:
                    await asyncio.sleep(delay)
                runs.append(asyncio.create_task(self.ctl(action)))
                await asyncio.sleep(0.01)  # each its own command_id (time_ns), in order
            await asyncio.gather(*runs)
        finally:
            for task in runs:
                task.cancel()
            await asyncio.gather(*runs, return_exceptions=True)

    def _hub_settings(self) -> dict[str, Any]:
        """The hub's zenoh settings; writes every child's zenoh file (and, secure, the
        run's certificates)."""
        if not self.options.secure:
            self._zenoh_file.write_text(
                json.dumps(loopback_settings(self.hub_port, hub=False), indent=1) + "\n")
            return loopback_settings(self.hub_port, hub=True)
        certs = write_swarm_certs(self._tls_dir, self.options.swarm, self.uav_ids,
                                  days=2, overwrite=True)
        endpoint = f"tls/127.0.0.1:{self.hub_port}"
        for name in (*self.uav_ids, "leader", OPERATOR_CN):
            settings = mtls_settings(certs.ca, certs.certificate(name).resolve(),
                                     certs.key(name).resolve(), connect=[endpoint])
            settings["transport"]["link"]["tls"]["root_ca_certificate"] = \
                str(certs.ca.resolve())
            self._zenoh_path(name).write_text(json.dumps(settings, indent=1) + "\n")
        router = mtls_settings(certs.ca, certs.certificate("router"), certs.key("router"),
                               mode="router", listen=[endpoint])
        return merge_settings(router, {"access_control": swarm_access_control(
            self.options.swarm, self.uav_ids, operator_cn=OPERATOR_CN)})

    def _zenoh_path(self, name: str) -> Path:
        """The zenoh config file of child `name` (a UAV id, "leader" or the operator)."""
        if not self.options.secure:
            return self._zenoh_file
        return self.out / "config" / f"zenoh-{name}.json5"

    def _watch(self, hub: SwarmSession, loop: asyncio.AbstractEventLoop) -> None:
        keys = hub.keys
        monitor = self.monitor

        def on_message(received: Received) -> None:
            monitor.on_message(received.message, time.monotonic())

        def on_token(event: Any) -> None:
            if event.uav_id is not None:
                monitor.on_token(event.uav_id, event.alive)

        def on_ack(received: Received) -> None:
            if isinstance(received.message, CommandAck) and len(self.acks) < 10_000:
                self.acks.append(received.message)

        def on_order(received: Received) -> None:
            order = received.message
            if isinstance(order, FlightOrder) and order.uav_id in self.orders:
                self.orders[order.uav_id] = order

        self._handles.append(hub.subscribe(keys.command_ack(), on_ack, loop=loop))
        self._handles.append(hub.subscribe(keys.all_flight_orders(), on_order, loop=loop))
        for kind in (KeyKind.UAV_STATE, KeyKind.UAV_STATUS, KeyKind.UAV_VISIT):
            self._handles.append(hub.subscribe(keys.all_uavs(kind), on_message, loop=loop))
        self._handles.append(hub.subscribe(keys.all_assignments(), on_message, loop=loop))
        self._handles.append(hub.watch_liveliness(on_token, pattern=keys.alive_uavs(),
                                                  loop=loop))

    def _write_agent_config(self, uav_id: str, port: int) -> Path:
        config: dict[str, Any] = {
            "uav_id": uav_id,
            "scenario": str(self.scenario_path),
            "mavlink_url": f"udpin://127.0.0.1:{port}",
            "zenoh": str(self._zenoh_path(uav_id).resolve()),
            "swarm": self.options.swarm,
            "time_scale": self.options.time_scale,
        }
        if self.options.record:
            config["recording"] = str((self.out / f"{uav_id}.mcap").resolve())
        config.update(self.options.agent_settings)
        path = self.out / "config" / f"{uav_id}.yaml"
        path.write_text(yaml.safe_dump(config, sort_keys=False))
        return path

    def _exec_prefix(self, name: str) -> list[str]:
        """What runs child `name`'s command line (the namespace swarm: in its host)."""
        return []

    async def _spawn(self, name: str, args: Sequence[str]) -> Child:
        child = Child(name, [*self._exec_prefix(name), self.options.python, "-m", "agent.cli",
                             *args], self.out / "logs" / f"{name}.log")
        await child.start()
        if self._reaper is not None and self._reaper.stdin is not None and child.pid:
            self._registered.add(child.pid)
            self._reaper.stdin.write(f"add {child.pid}\n".encode())
            with contextlib.suppress(ConnectionError):
                await self._reaper.stdin.drain()
        return child

    def _forget_exited(self) -> None:
        reaper = self._reaper
        for child in self._children():
            if not child.running and child.pid is not None and child.pid in self._registered:
                self._registered.discard(child.pid)
                if reaper is not None and reaper.stdin is not None:
                    with contextlib.suppress(ConnectionError, RuntimeError):
                        reaper.stdin.write(f"del {child.pid}\n".encode())

    async def start_leader(self) -> Child:
        """Start a leader (again, after `kill_leader`: it rebuilds its view)."""
        if self.leader is not None and self.leader.running:
            raise SwarmError("a leader is already running")
        n = len(self.leaders) + 1
        name = "leader" if n == 1 else f"leader-{n}"
        args = ["leader", str(self.scenario_path), "--zenoh",
                str(self._zenoh_path("leader").resolve()), *self._insecure(),
                "--swarm", self.options.swarm, "--fleet-timeout",
                f"{self.options.fleet_timeout_s:g}",
                "--summary", str((self.out / "leader.json").resolve()),
                "--time-scale", f"{self.options.time_scale:g}",
                *(["--journal", str(self.journal_path.resolve())] if self.options.journal
                  else []),
                *self.options.leader_args]
        if self.options.land:
            args.append("--land")
        self.leader = await self._spawn(name, args)
        self.leaders.append(self.leader)
        return self.leader

    @property
    def journal_path(self) -> Path:
        return self.out / "leader-journal.jsonl"

    def _insecure(self) -> list[str]:
        return [] if self.options.secure else ["--insecure"]

    def kill_leader(self, sig: int = signal.SIGKILL) -> None:
        if self.leader is not None:
            self.leader.send_signal(sig)

    def kill_agent(self, uav_id: str, sig: int = signal.SIGKILL) -> None:
        self.agents[uav_id].send_signal(sig)

    # --- waiting --------------------------------------------------------------------

    def check_children(self) -> None:
        """Raise SwarmError if the vehicles died (nothing can fly without them). Children
        that exited are struck off the reaper's list."""
        self._forget_exited()
        if self.sim is not None and not self.sim.running:
            raise SwarmError(f"the simulated vehicles exited (code {self.sim.returncode}); "
                             f"see {self.sim.log_path}")

    async def wait_for(self, condition: Callable[[SwarmMonitor], bool], timeout_s: float,
                       what: str = "condition") -> None:
        """Wait until `condition(monitor)` holds."""
        deadline = time.monotonic() + timeout_s
        while not condition(self.monitor):
            self.check_children()
            if time.monotonic() >= deadline:
                raise SwarmError(f"timed out after {timeout_s:g} s waiting for {what}")
            await asyncio.sleep(0.05)

    async def wait_leader(self, timeout_s: float) -> int:
        """Wait for the (current) leader to exit; its exit code (0: mission complete)."""
        deadline = time.monotonic() + timeout_s
        while True:
            leader = self.leader
            if leader is None:
                raise SwarmError("no leader was started")
            code = await leader.wait(0.1)
            if code is not None:
                return code
            self.check_children()
            if time.monotonic() >= deadline:
                tail = "\n".join(leader.log_text().splitlines()[-LOG_TAIL_LINES:])
                raise SwarmError(f"the mission did not complete within {timeout_s:g} s; "
                                 f"the leader's last lines:\n{tail}")

    # --- the end --------------------------------------------------------------------

    async def stop_children(self, settle_s: float = 0.0) -> None:
        """Stop the leaders, then the agents (after `settle_s`; each publishes a last
        status as it stops), then the vehicles; each by SIGINT, SIGTERM, SIGKILL."""
        operator, self._operator_task = self._operator_task, None
        if operator is not None:
            operator.cancel()
            await asyncio.gather(operator, return_exceptions=True)
        await asyncio.gather(*(c.stop(signal.SIGTERM) for c in self.leaders))
        running = [c for c in self.agents.values() if c.running]
        if running and settle_s > 0:
            await asyncio.sleep(settle_s)
        await asyncio.gather(*(c.stop() for c in self.agent_runs))
        if self.sim is not None:
            await self.sim.stop()
        for child in self._children():
            child.close_log()

    def _children(self) -> list[Child]:
        children = [*self.agent_runs, *self.leaders, *self._ctl_children]
        if self.sim is not None:
            children.append(self.sim)
        return children

    async def close(self) -> None:
        """Stop everything still running (idempotent), close the hub, dismiss the reaper."""
        try:
            await self.stop_children(settle_s=0.0)
        finally:
            for handle in self._handles:
                handle.close()
            self._handles = []
            if self.hub is not None:
                self.hub.close()
                self.hub = None
            await self._tear_down()
            await self._dismiss_reaper()

    async def _tear_down(self) -> None:
        """What is left once the children and the hub are gone (the namespace swarm's
        routers and network); nothing on one host."""

    async def _dismiss_reaper(self) -> None:
        reaper, self._reaper = self._reaper, None
        if reaper is None or reaper.stdin is None:
            return
        with contextlib.suppress(ConnectionError):
            reaper.stdin.write(b"done\n")
            await reaper.stdin.drain()
            reaper.stdin.close()
        with contextlib.suppress(TimeoutError):
            await asyncio.wait_for(reaper.wait(), 5.0)
        if reaper.returncode is None:
            reaper.kill()
            await reaper.wait()

    def leader_summary(self) -> dict[str, Any] | None:
        path = self.out / "leader.json"
        try:
            data = json.loads(path.read_text())
        except (FileNotFoundError, json.JSONDecodeError):
            return None
        return data if isinstance(data, dict) else None

    async def finish(self, *, offline: bool = True, plot: bool = True,
                     leader_exit: int | None = None) -> SwarmReport:
        """Stop every child, then build the report (offline comparison, plot, JSON).
        The offline plan is computed while the children stop."""
        wall = None if self.started_at is None else time.monotonic() - self.started_at
        routes = self.monitor.first_routes()
        offline_task = None
        if offline and routes is not None:
            offline_task = asyncio.create_task(
                asyncio.to_thread(offline_mission_time, self.scenario, routes))
        try:
            await self.stop_children()
        except BaseException:
            if offline_task is not None:
                offline_task.cancel()
                await asyncio.gather(offline_task, return_exceptions=True)
            raise
        notes: list[str] = []
        vehicles: dict[str, VehicleFigures] = {}
        if self.sim is not None:
            try:
                vehicles = read_vehicle_figures(self._sim_stats)
            except (OSError, StatsFileError) as exc:
                notes.append(f"no vehicle figures: {exc} (log: {self.sim.log_path})")
        plot_path = None
        if plot and any(t.positions for t in self.monitor.uavs.values()):
            plot_path = self.out / "trajectories.png"
            try:
                await asyncio.to_thread(plot_tracks, self.monitor, self.scenario, plot_path,
                                        f"{self.scenario.name}: flown live "
                                        f"(time scale {self.options.time_scale:g})")
            except (ValueError, OSError) as exc:  # a drawing problem must not lose the summary
                notes.append(f"plot failed: {type(exc).__name__}: {exc}")
                plot_path = None
        offline_time = None
        if offline_task is not None:
            offline_time = await offline_task
            if offline_time is None:
                notes.append("the offline plan of the first assignment did not complete")
        for uav_id, child in self.agents.items():
            if child.returncode not in (0, None, 130, -signal.SIGINT, 143, -signal.SIGTERM):
                notes.append(f"agent {uav_id} exited with code {child.returncode} "
                             f"(log: {child.log_path})")
        report = build_report(
            self.monitor, self.scenario, self.options.time_scale,
            offline_mission_time_s=offline_time, leader_summary=self.leader_summary(),
            vehicles=vehicles, wall_time_s=wall, leader_exit=leader_exit,
            plot=None if plot_path is None else str(plot_path), notes=notes)
        document = report.to_json()
        document["operator"] = [
            {"action": r.action, "t_s": r.started_s, "exit_code": r.exit_code,
             "duration_s": r.duration_s, "output": list(r.output)} for r in self.operator_log]
        document["acks"] = [
            {"command_id": a.command_id, "action": a.action.value, "uav_id": a.uav_id,
             "result": a.result.value, "detail": a.detail,
             "applied_uav_ids": list(a.applied_uav_ids)} for a in self.acks]
        (self.out / "summary.json").write_text(json.dumps(document, indent=1) + "\n")
        return report


__all__ = [
    "DEFAULT_SWARM",
    "Child",
    "LocalSwarm",
    "OperatorRun",
    "SwarmError",
    "SwarmOptions",
    "free_udp_ports",
]
