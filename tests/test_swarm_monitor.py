"""What `skein swarm` shows and reports, without processes: the monitor fed messages,
the live display, the summary, the parsing of the vehicles' figures, free UDP ports."""

from __future__ import annotations

import io
import socket
from pathlib import Path

import pytest

from agent.cli.cmd_swarm import Display, LogTail
from agent.cli.swarm import SwarmError, SwarmOptions, free_udp_ports
from agent.cli.swarm_monitor import SwarmMonitor, render_line, render_status
from agent.cli.swarm_report import build_report, offline_mission_time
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
from tests.test_leader import POS, SCENARIO, UAVS


def st(uav: str, *, epoch: int = 1, mode: AgentMode = AgentMode.FLYING,
       pos: tuple[float, ...] = (0.0, 0.0), visited: tuple[str, ...] = (),
       nxt: str | None = None) -> UavState:
    return UavState(uav_id=uav, stamp_ns=0, mission_epoch=epoch, mode=mode, position_enu_m=pos,
                    velocity_enu_m_s=(0.0, 0.0), next_waypoint_index=0, next_waypoint_id=nxt,
                    visited_waypoint_ids=visited)


def status(uav: str, *, fallbacks: int = 0, gap: float | None = 0.05, dropped: int = 0,
           solve: float | None = 0.04) -> AgentStatus:
    return AgentStatus(uav_id=uav, stamp_ns=0, mode=AgentMode.FLYING, mission_epoch=1,
                       plan_step=3, last_plan_status=PlanStatus.OPTIMAL, last_solve_s=solve,
                       max_solve_s=solve, max_setpoint_gap_s=gap, fallback_count=fallbacks,
                       consecutive_overruns=0, dropped_message_count=dropped, detail="")


def assignment(uav: str, epoch: int, wps: tuple[str, ...],
               command: Command = Command.FLY) -> Assignment:
    return Assignment(mission_epoch=epoch, leader_id="leader", uav_id=uav, command=command,
                      waypoints=tuple(AssignedWaypoint(waypoint_id=w, position_enu_m=POS[w])
                                      for w in wps), obstacle_map_version=0, stamp_ns=0)


ROUTES = {"u1": ("w1", "w2"), "u2": ("w3", "w4"), "u3": ("w5", "w6")}


def flown_monitor() -> SwarmMonitor:
    m = SwarmMonitor(UAVS, tuple(POS))
    for u in UAVS:
        m.on_token(u, True)
        m.on_message(st(u, epoch=0, mode=AgentMode.TAKING_OFF), 0.0)
    for u, r in ROUTES.items():
        m.on_message(assignment(u, 1, r), 0.5)
    m.on_message(st("u1", nxt="w1"), 1.0)  # the mission starts: first UAV flying
    t = 2.0
    for u, r in ROUTES.items():
        for i, w in enumerate(r):
            m.on_message(WaypointVisited(uav_id=u, waypoint_id=w, mission_epoch=1, stamp_ns=0,
                                         position_enu_m=POS[w]), t)
            m.on_message(st(u, pos=POS[w], visited=r[:i + 1]), t + 0.1)
            t += 1.0
    for u in UAVS:
        m.on_message(status(u, fallbacks=1 if u == "u2" else 0, gap=0.04 if u != "u3" else 0.12,
                            dropped=2), t)
        m.on_message(assignment(u, 2, (), Command.HOLD), t)
    return m


def test_monitor_follows_the_mission() -> None:
    m = flown_monitor()
    assert m.complete and m.repeated_visits == {}
    assert m.flying_since == 1.0 and m.completed_at == 7.0
    assert m.first_routes() == ROUTES and m.epoch == 2
    assert m.visited_by("u2") == 2
    assert [len(t.positions) for t in m.uavs.values()] == [4, 3, 3]
    # a second UAV reporting a visit shows as a repeat, the first visitor stays first
    m.on_message(st("u3", visited=("w5", "w6", "w1")), 8.0)
    assert m.repeated_visits == {"w1": ["u1", "u3"]} and m.visits["w1"][0].uav_id == "u1"


def test_monitor_thins_tracks_and_ignores_strangers() -> None:
    m = SwarmMonitor(UAVS, tuple(POS), track_period_s=0.5)
    for k in range(10):
        m.on_message(st("u1", pos=(float(k), 0.0)), k * 0.1)
    m.on_message(st("zz"), 0.0)
    m.on_message(status("zz"), 0.0)
    assert len(m.uavs["u1"].positions) == 2 and "zz" not in m.uavs
    assert not m.complete and m.completed_at is None and m.first_routes() is None


def test_report_compares_with_the_offline_plan() -> None:
    m = flown_monitor()
    report = build_report(m, SCENARIO, 4.0, offline_mission_time_s=20.0,
                          leader_summary={"epochs": [{}, {}], "dropped_messages": 5})
    assert report.mission_time_s == pytest.approx((7.0 - 1.0) * 4.0)
    assert report.ratio == pytest.approx(24.0 / 20.0)
    assert report.ok and report.epochs == 2
    assert report.fallbacks == {"u1": 0, "u2": 1, "u3": 0}
    assert report.dropped_messages == {"u1": 2, "u2": 2, "u3": 2, "leader": 5}
    text = "\n".join(report.lines())
    assert "each exactly once" in text and "+20.0 %" in text
    assert "largest setpoint gap 120 ms" in text and "fallbacks 1" in text
    doc = report.to_json()
    assert doc["ratio_to_offline"] == pytest.approx(1.2) and doc["visited"] == 6
    assert doc["first_routes"] == {u: list(r) for u, r in ROUTES.items()}


def test_report_of_an_incomplete_mission() -> None:
    m = SwarmMonitor(UAVS, tuple(POS))
    m.on_message(st("u1", visited=("w1",)), 1.0)
    report = build_report(m, SCENARIO, 1.0)
    assert not report.ok and report.mission_time_s is None and report.ratio is None
    assert "INCOMPLETE, 1/6" in report.lines()[0]


def test_offline_mission_time_of_the_same_routes() -> None:
    t = offline_mission_time(SCENARIO, {"u1": ["w1"], "u2": [], "u3": []})
    assert t is not None and 40.0 / 5.0 < t < 40.0 / 5.0 + 6.0  # 40 m at 5 m/s, plus braking


def test_display_redraws_on_a_terminal_and_prints_lines_otherwise() -> None:
    m = flown_monitor()
    tty = io.StringIO()
    shown = Display(tty, 4.0, tty=True)
    shown.update(m, 1.0, ["epoch 1 (fleet ready)", "Running HiGHS 1.16"])
    shown.update(m, 2.0, [])
    text = tty.getvalue()
    assert text.count("\x1b[J") == 1 and "leader: epoch 1" in text and "HiGHS" not in text
    assert "visited 6/6" in text and "u3" in text
    plain = io.StringIO()
    lines = Display(plain, 4.0, tty=False)
    for k in range(4):
        lines.update(m, float(k), [])
    assert plain.getvalue().count("\n") == 1  # nothing changed, and less than 5 s passed
    lines.update(m, 6.0, [])
    assert plain.getvalue().count("\n") == 2 and "\x1b" not in plain.getvalue()
    assert render_line(m, 6.0, 4.0) in plain.getvalue()


def test_status_table_shows_every_uav() -> None:
    m = flown_monitor()
    m.on_token("u2", False)
    table = render_status(m, 10.0, 2.0)
    assert "sim   20.0 s" in table[0] and "epoch 2" in table[0]
    assert len(table) == 2 + len(UAVS)
    assert "gone" in table[3] and "120" in table[4]


def test_log_tail_returns_only_complete_new_lines(tmp_path: Path) -> None:
    path = tmp_path / "x.log"
    tail = LogTail(path)
    assert tail.lines() == []
    path.write_text("one\ntw")
    assert tail.lines() == ["one"]
    with path.open("a") as f:
        f.write("o\nthree\n")
    assert tail.lines() == ["two", "three"]
    assert tail.lines() == []


@pytest.mark.integration
def test_free_udp_ports_are_consecutive_free_and_not_ephemeral() -> None:
    base = free_udp_ports(4)
    low = int(Path("/proc/sys/net/ipv4/ip_local_port_range").read_text().split()[0])
    assert base >= 10_000 and base + 4 <= low
    for port in range(base, base + 4):
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            s.bind(("127.0.0.1", port))


def test_swarm_options_are_checked(tmp_path: Path) -> None:
    with pytest.raises(SwarmError, match="time scale"):
        SwarmOptions(scenario=tmp_path / "s.yaml", out_dir=tmp_path, time_scale=0.0)
    with pytest.raises(SwarmError, match="fleet timeout"):
        SwarmOptions(scenario=tmp_path / "s.yaml", out_dir=tmp_path, fleet_timeout_s=-1.0)
