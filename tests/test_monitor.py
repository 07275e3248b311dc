"""`skein monitor`: the table with the lifecycle's modes, a monitor that learns the fleet
from the messages, the refusal of an unauthenticated config, and the command as a
process against a router with mTLS and the swarm's access control (operator's
certificate), printing the table and exiting cleanly on SIGINT."""

from __future__ import annotations

import io
import os
import select
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from agent.cli.main import main
from agent.cli.monitor_display import Display
from agent.cli.swarm_monitor import MAX_LEARNED, SwarmMonitor, render_status
from comms.certs import write_swarm_certs, write_swarm_configs
from comms.config import free_local_port
from comms.messages import (
    AgentMode,
    AgentStatus,
    AssignedWaypoint,
    Assignment,
    Command,
    PlanStatus,
    UavState,
    WaypointVisited,
)
from comms.session import SwarmSession

REPO = Path(__file__).resolve().parents[1]
LIFECYCLE = (AgentMode.READY, AgentMode.PAUSED, AgentMode.OPERATOR, AgentMode.RETURNING)


def state(uav: str, mode: AgentMode, *, battery: float | None = None,
          visited: tuple[str, ...] = ()) -> UavState:
    return UavState(uav_id=uav, stamp_ns=time.time_ns(), mission_epoch=1, mode=mode,
                    position_enu_m=(12.0, -3.0), velocity_enu_m_s=(0.0, 0.0),
                    next_waypoint_index=0, next_waypoint_id="w1", visited_waypoint_ids=visited,
                    battery_remaining=battery)


def status(uav: str, resort: PlanStatus) -> AgentStatus:
    return AgentStatus(uav_id=uav, stamp_ns=0, mode=AgentMode.FLYING, mission_epoch=1,
                       plan_step=3, last_plan_status=resort, last_solve_s=0.04,
                       max_solve_s=0.05, max_setpoint_gap_s=0.087, fallback_count=2,
                       consecutive_overruns=0, dropped_message_count=0, detail="")


def test_the_table_shows_the_lifecycle_modes_resorts_and_batteries() -> None:
    uavs = [f"u{k}" for k in range(len(LIFECYCLE))]
    m = SwarmMonitor(uavs, ("w1", "w2"))
    for u, mode in zip(uavs, LIFECYCLE, strict=True):
        m.on_token(u, True)
        m.on_message(state(u, mode, battery=0.42), 1.0)
    m.on_message(status("u1", PlanStatus.CORRIDOR), 1.0)
    table = render_status(m, 3.0, 1.0)
    assert "resort" in table[1] and "batt" in table[1]
    for line, u, mode in zip(table[2:], uavs, LIFECYCLE, strict=True):
        assert line.split()[:2] == [u, mode.value]
        assert line.endswith("42%")
    assert "corridor" in table[3] and " 87 " in table[3]  # u1: its resort and gap in ms


def test_a_monitor_without_a_scenario_learns_the_fleet_and_the_waypoints() -> None:
    m = SwarmMonitor(learn=True)
    m.on_token("a", True)
    m.on_message(Assignment(mission_epoch=1, leader_id="leader", uav_id="b", command=Command.FLY,
                            waypoints=tuple(AssignedWaypoint(waypoint_id=w, position_enu_m=(0, 0))
                                            for w in ("p", "q")),
                            obstacle_map_version=0, stamp_ns=0), 0.0)
    m.on_message(state("c", AgentMode.FLYING, visited=("r",)), 1.0)
    m.on_message(WaypointVisited(uav_id="b", waypoint_id="p", mission_epoch=1, stamp_ns=0,
                                 position_enu_m=(0, 0)), 2.0)
    assert list(m.uavs) == ["a", "b", "c"] and m.waypoint_ids == ("p", "q", "r")
    assert m.visited == ("p", "r") and not m.complete and m.epoch == 1
    for k in range(MAX_LEARNED):
        m.on_token(f"x{k}", True)
    assert len(m.uavs) == MAX_LEARNED and m.refused == 3
    # a scenario's monitor still ignores strangers
    fixed = SwarmMonitor(["a"], ["p"])
    fixed.on_message(state("zz", AgentMode.FLYING), 0.0)
    assert list(fixed.uavs) == ["a"] and fixed.refused == 0


def test_off_a_terminal_tables_prints_the_whole_table_each_update() -> None:
    m = SwarmMonitor(["u1"], ["w1"])
    m.on_token("u1", True)
    m.on_message(state("u1", AgentMode.PAUSED), 0.0)
    out = io.StringIO()
    display = Display(out, 1.0, tty=False, tables=True)
    display.update(m, 1.0, [])
    display.update(m, 2.0, [])
    text = out.getvalue()
    assert "t    1.0 s" in text and "t    2.0 s" in text and "\x1b" not in text
    assert text.count("paused") == 2 and text.count("\n\n") == 2


def test_monitor_refuses_an_unauthenticated_config(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["monitor", "--zenoh", str(REPO / "examples" / "zenoh" / "client-tls.json5")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "without mutual authentication" in err and "--insecure" in err
    assert main(["monitor", "--swarm", "a/b", "--insecure"]) == 2
    assert "--swarm" in capsys.readouterr().err


def _read_until(proc: subprocess.Popen[str], predicate: object, timeout_s: float) -> str:
    """stdout of `proc` until `predicate(text)` holds (or the time is up)."""
    assert proc.stdout is not None
    text = ""
    deadline = time.monotonic() + timeout_s
    fd = proc.stdout.fileno()
    while time.monotonic() < deadline:
        ready, _, _ = select.select([fd], [], [], 0.1)
        if ready:
            chunk = os.read(fd, 65536).decode(errors="replace")
            if not chunk:
                break
            text += chunk
            if callable(predicate) and predicate(text):
                break
    return text


@pytest.mark.integration
def test_skein_monitor_shows_a_secure_swarm_and_stops_on_sigint(tmp_path: Path) -> None:
    swarm, uavs = "demo", ("uav1", "uav2")
    port = free_local_port()
    endpoint = f"tls/127.0.0.1:{port}"
    certs = write_swarm_certs(tmp_path / "tls", swarm, uavs, days=1)
    write_swarm_configs(certs, swarm, uavs, connect=[endpoint], listen=[endpoint],
                        lease_ms=1000)
    config = certs.directory
    router = SwarmSession.open(config / "zenoh-router.json5", swarm)
    agents = {u: SwarmSession.open(config / f"zenoh-{u}.json5", swarm) for u in uavs}
    tokens = [agents[u].announce_uav(u) for u in uavs]
    proc = subprocess.Popen(
        [sys.executable, "-m", "agent.cli", "monitor", "--zenoh",
         str(config / "zenoh-operator.json5"), "--swarm", swarm, "--tables", "--refresh", "0.2",
         "--foxglove", "0"],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=REPO,
        env={**os.environ, "PYTHONUNBUFFERED": "1"})
    try:
        modes = {"uav1": AgentMode.PAUSED, "uav2": AgentMode.RETURNING}

        def shown(text: str) -> bool:
            lines = text.splitlines()
            return any(line.split()[:2] == ["uav1", "paused"] for line in lines) and \
                any(line.split()[:2] == ["uav2", "returning"] for line in lines)

        text = ""
        deadline = time.monotonic() + 30.0
        while not shown(text) and time.monotonic() < deadline and proc.poll() is None:
            for u in uavs:
                agents[u].publish(state(u, modes[u], battery=0.5))
            text += _read_until(proc, shown, 0.3)
        assert shown(text), text
        assert "authenticated (read-only)" in text and "ws://127.0.0.1:" in text
        assert "Traceback" not in text
        proc.send_signal(signal.SIGINT)
        code = proc.wait(timeout=10.0)
        rest = proc.stdout.read() if proc.stdout is not None else ""
        assert code == 0, text + rest
        assert "monitor stopped:" in rest and "Traceback" not in rest
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        if proc.stdout is not None:
            proc.stdout.close()
        for token in tokens:
            token.close()
        for session in agents.values():
            session.close()
        router.close()
