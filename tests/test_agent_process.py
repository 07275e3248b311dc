"""`skein agent --config FILE` as a real process: systemd notifications, a flight, a clean stop."""

from __future__ import annotations

import asyncio
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from comms.config import free_local_port, loopback_settings
from comms.messages import AgentMode, AssignedWaypoint, Assignment, Command
from comms.session import SwarmSession
from planner.scenario import load_scenario
from replay.reader import read_messages
from replay.sim.autopilot import Mode
from replay.sim.fleet import start_vehicles, vehicle_specs
from tests.agent_harness import (
    ALTITUDE_2D_M,
    SWARM,
    OrderSender,
    eventually,
    free_udp_port,
    run,
    write_agent_config,
    write_scenario,
)

pytestmark = pytest.mark.integration

REPO = Path(__file__).resolve().parents[1]
TIME_SCALE = 5.0


class NotifyListener:
    """A real AF_UNIX datagram socket standing in for systemd's notify socket."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind(str(path))
        self.sock.settimeout(0.1)
        self.messages: list[tuple[float, str]] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                data = self.sock.recv(4096)
            except TimeoutError:
                continue
            except OSError:
                return
            self.messages.append((time.monotonic(), data.decode()))

    def lines(self) -> list[str]:
        return [line for _, m in self.messages for line in m.split("\n")]

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2.0)
        self.sock.close()


def _cpu_s(pid: int) -> float:
    """User + system CPU seconds of a running process (Linux /proc)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def test_agent_process_notifies_systemd_flies_and_stops_on_sigterm(tmp_path) -> None:
    scenario_path = write_scenario(tmp_path)
    scenario = load_scenario(scenario_path)
    port = free_udp_port()
    spec = vehicle_specs(scenario, port, ALTITUDE_2D_M)[0]
    hub = free_local_port()
    config = write_agent_config(tmp_path, scenario_path, port, hub,
                                recording="rec/uav1.mcap", time_scale=TIME_SCALE)
    listener = NotifyListener(tmp_path / "notify.sock")
    env = {**os.environ, "NOTIFY_SOCKET": str(listener.path), "WATCHDOG_USEC": "600000"}
    env.pop("WATCHDOG_PID", None)
    log = (tmp_path / "agent.log").open("w")

    async def body(proc: subprocess.Popen[bytes]) -> dict[str, float]:
        loop = asyncio.get_running_loop()
        with SwarmSession.open(loopback_settings(hub, hub=True), SWARM) as leader:
            states: list[tuple[float, object]] = []
            visits: list[object] = []
            leader.subscribe(leader.keys.uav_state("uav1"),
                             lambda rx: states.append((loop.time(), rx.message)))
            leader.subscribe(leader.keys.uav_visit("uav1"), lambda rx: visits.append(rx.message))
            await eventually(lambda: "READY=1" in listener.lines() or proc.poll() is not None,
                             30.0, "READY=1")
            assert proc.poll() is None, (tmp_path / "agent.log").read_text()
            orders = OrderSender(leader, "uav1")
            orders.go_when(lambda: any(s.mode is AgentMode.READY for _, s in states))
            await eventually(lambda: any(s.mode is AgentMode.READY for _, s in states), 15.0,
                             "ready on the ground")
            assert running.vehicles["uav1"].snapshot().armed is False  # not before the go
            await eventually(lambda: any(s.mode is AgentMode.HOLDING for _, s in states), 15.0,
                             "holding before any assignment")
            key = leader.keys.assignment("uav1")
            assert await leader.wait_for_subscribers(key)
            wp = scenario.waypoints[0]
            cpu0, t0 = _cpu_s(proc.pid), time.monotonic()
            leader.publish(Assignment(
                mission_epoch=1, leader_id="leader", uav_id="uav1", command=Command.FLY,
                waypoints=(AssignedWaypoint(waypoint_id=wp.id, position_enu_m=wp.position),),
                obstacle_map_version=0, stamp_ns=time.time_ns()))
            await eventually(lambda: len(visits) == 1, 20.0, "wp1 visited")
            cpu1, t1 = _cpu_s(proc.pid), time.monotonic()
            flying = [t for t, s in states if t >= loop.time() - (t1 - t0)]
            rate = (len(flying) - 1) / (flying[-1] - flying[0])
            await orders.close()
        return {"cpu": (cpu1 - cpu0) / (t1 - t0), "rate": rate}

    with start_vehicles([spec], time_scale=TIME_SCALE) as running:
        proc = subprocess.Popen(
            [sys.executable, "-m", "agent.cli", "agent", "--config", str(config), "--insecure"],
            cwd=REPO, env=env, stdout=log, stderr=subprocess.STDOUT)
        try:
            figures = run(lambda: body(proc), timeout_s=60.0)
            ready_at = len(listener.messages)
            proc.send_signal(signal.SIGTERM)
            assert proc.wait(timeout=15.0) == 0, (tmp_path / "agent.log").read_text()
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
            log.close()
            listener.close()
        snap = running.vehicles["uav1"].snapshot()

    lines = listener.lines()
    assert lines.count("READY=1") == 1
    assert lines.index("READY=1") < lines.index("WATCHDOG=1")
    assert lines.count("WATCHDOG=1") >= 5  # 0.6 s watchdog, fed every 0.2 s
    assert "STOPPING=1" in [line for _, m in listener.messages[ready_at:] for line in m.split()]
    assert any(line.startswith("STATUS=flying") for line in lines)
    assert figures["rate"] >= 5.0
    # On the way out the agent left the vehicle holding (AUTO/LOITER), not in a failsafe.
    assert snap.mode is Mode.LOITER and snap.failsafe_count == 0
    recording = tmp_path / "rec" / "uav1.mcap"
    assert sum(1 for _ in read_messages(recording, "/skein/solve")) >= 3
    print(f"\nagent process CPU while flying: {figures['cpu'] * 100:.0f} % of one core")


def test_bad_config_is_one_line_and_exit_2(tmp_path, capsys) -> None:
    from agent.cli.main import main

    config = tmp_path / "agent.yaml"
    config.write_text("uav_id: uav1\nscenario: s.yaml\nmavlink_url: udpin://127.0.0.1:1\n"
                      "zenoh: {}\nswarm: s\ntime_scael: 2\n")
    assert main(["agent", "--config", str(config)]) == 2
    err = capsys.readouterr().err.strip()
    assert err == "error: time_scael: unknown field"
    config.write_text("uav_id: uav1\nscenario: s.yaml\nmavlink_url: udpin://127.0.0.1:1\n"
                      "zenoh: {}\nswarm: s\n")
    assert main(["agent", "--config", str(config)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: ") and "s.yaml: file not found" in err and "\n" not in err
    config.write_text("uav_id: uav1\nscenario: s.yaml\nmavlink_url: udpin://127.0.0.1:1\n"
                      "zenoh: {}\nswarm: s\ntakeoff: true\n")
    assert main(["agent", "--config", str(config)]) == 2
    assert capsys.readouterr().err.strip() == \
        "error: takeoff: removed; the agent takes off on the operator's go (skein ctl go)"
