"""The leader's journal: events round-trip through the file into a resumed core; a torn
last line and hostile lines are dropped (counted); a journal of another scenario is
refused; a resumed core keeps its orders, visits, obstacles and epochs."""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest

from agent.leader import LeaderCore, Phase
from agent.leader_journal import (
    MAX_LINE_BYTES,
    JournalError,
    LeaderJournal,
    read_journal,
    scenario_digest,
    start_event,
)
from comms.messages import (
    AgentMode,
    BoxGeometry,
    ControlAction,
    FlightPhase,
    ObstacleDiscovered,
    OperatorCommand,
)
from planner.scenario import scenario_from_dict
from tests.test_leader import NO_LINK_GRACE, SCENARIO, SMALL, UAVS, arrive, state
from tests.test_leader_lifecycle import Ops


def journaled(tmp_path: Path) -> tuple[Ops, Path]:
    """A core that flew part of a mission (go, a visit, an obstacle, a pause), with every
    event it produced written to a journal."""
    path = tmp_path / "journal.jsonl"
    journal = LeaderJournal(path)
    journal.append([start_event(SCENARIO)])
    d = Ops(NO_LINK_GRACE)
    original_tick = d.core.tick

    def tick(now: float, stamp_ns: int):  # type: ignore[no-untyped-def]
        out = original_tick(now, stamp_ns)
        journal.append(out.journal)
        return out

    d.core.tick = tick  # type: ignore[method-assign]
    d.join()
    d.tick()
    d.command(ControlAction.GO, command_id=7)
    w = d.core.routes["u1"][0]
    arrive(d, "u1", w)
    d.core.on_obstacle(ObstacleDiscovered(
        reporter_id="u1", obstacle_id="new1", obstacle_map_version=0, stamp_ns=5,
        geometry=BoxGeometry(min_enu_m=(20.0, 40.0), max_enu_m=(25.0, 50.0))), d.now)
    d.tick()
    d.command(ControlAction.PAUSE, "u2", command_id=8)
    journal.close()
    return d, path


def test_round_trip_resumes_epochs_visits_obstacles_orders_and_command_ids(
        tmp_path: Path) -> None:
    d, path = journaled(tmp_path)
    read = read_journal(path, SCENARIO)
    assert read.dropped == 0 and not read.torn and read.resumable
    core = LeaderCore(SCENARIO, NO_LINK_GRACE, 0.0)
    core.restore(read.mission, 0.0)
    assert core.epoch == d.core.epoch
    assert set(core.visits) == set(d.core.visits) and len(core.visits) == 1
    assert set(core.obstacles) == {"new1"} and core.obstacle_map_version == 1
    assert core.orders.seq == d.core.orders.seq == 2
    assert core.orders.phase("u1") is FlightPhase.FLY
    assert core.orders.phase("u2") is FlightPhase.PAUSE
    assert core.gate.last_accepted == {"operator": 8}
    out = core.tick(0.1, 0)
    assert [o.obstacle_id for o in out.obstacles] == ["new1"], "re-published at once"
    assert all(o.phase is not FlightPhase.WAIT for o in out.orders) or not out.orders


def test_a_resumed_core_keeps_fly_refuses_replays_and_reassigns_what_is_left(
        tmp_path: Path) -> None:
    d, path = journaled(tmp_path)
    r = Ops(NO_LINK_GRACE)
    r.core.restore(read_journal(path, SCENARIO).mission, r.now)
    for u in UAVS:  # the agents carry on meanwhile, with the orders they applied
        r.core.on_token(u, True, r.now)
        r.core.on_state(state(u, epoch=d.core.epoch, mode=AgentMode.FLYING,
                              visited=d.core.routes["u1"][:1] if u == "u1" else ()), r.now)
    r.tick()
    assert {o.uav_id: o.phase for o in r.orders} == {
        "u1": FlightPhase.FLY, "u2": FlightPhase.PAUSE, "u3": FlightPhase.FLY}
    assert {o.order_seq for o in r.orders} <= {1, 2}, "the same orders: nothing re-applied"
    replay = r.command(ControlAction.ABORT, command_id=8)
    assert r.results(replay.command_id)[-1].value == "refused"
    assert r.core.phase is Phase.WAITING  # listening to the UAVs first
    for _ in range(25):
        r.refresh()
        r.tick()
    assert r.core.phase is Phase.FLYING and r.core.epoch > d.core.epoch
    left = {w for route in r.core.routes.values() for w in route}
    assert left == set(r.core.unvisited) and len(r.core.visits) == 1
    assert r.core.history[-1].reason.startswith(
        "joined a mission in progress, resumed from the journal")


def test_a_torn_last_line_is_dropped_and_the_writer_starts_afresh(tmp_path: Path) -> None:
    _, path = journaled(tmp_path)
    whole = read_journal(path, SCENARIO)
    with path.open("ab") as f:
        f.write(b'{"event":"visit","waypoint_id":"w6","uav_id":"u3","ep')  # kill -9 here
    torn = read_journal(path, SCENARIO)
    assert torn.torn and torn.dropped == 0 and torn.events == whole.events
    journal = LeaderJournal(path)
    journal.append([{"event": "visit", "waypoint_id": "w6", "uav_id": "u3", "epoch": 1}])
    journal.close()
    again = read_journal(path, SCENARIO)
    assert not again.torn and again.dropped == 1, "the torn fragment is a line of its own"
    assert ("w6", "u3", 1) in again.mission.visits


@pytest.mark.parametrize("line", [
    b"not json",
    b"[1, 2]",
    b'{"no": "event"}',
    b'{"event": "visit", "waypoint_id": "w99", "uav_id": "u1", "epoch": 1}',
    b'{"event": "visit", "waypoint_id": "w1", "uav_id": "intruder", "epoch": 1}',
    b'{"event": "epoch", "epoch": -4, "routes": {}}',
    b'{"event": "epoch", "epoch": 1e400, "routes": {}}',
    b'{"event": "epoch", "epoch": 3, "routes": {"u1": ["w1", 5]}}',
    b'{"event": "order", "seq": 9, "orders": {"u1": ["explode", 9, 0]}}',
    b'{"event": "obstacle", "message": {"schema": "skein.ObstacleDiscovered"}}',
    b'{"event": "command", "operator_id": 5, "command_id": 1}',
    b'{"event": "teleport"}',
    b"[" * 100_000,
    b'{"event": "visit", "pad": "' + b"x" * MAX_LINE_BYTES + b'"}',
])
def test_hostile_lines_are_dropped_and_counted(tmp_path: Path, line: bytes) -> None:
    _, path = journaled(tmp_path)
    clean = read_journal(path, SCENARIO)
    with path.open("ab") as f:
        f.write(line + b"\n")
    read = read_journal(path, SCENARIO)
    assert read.dropped == 1 and read.events == clean.events
    assert read.mission == clean.mission


def test_a_journal_of_another_scenario_is_refused(tmp_path: Path) -> None:
    _, path = journaled(tmp_path)
    other = scenario_from_dict({**SMALL, "name": "other"})
    assert scenario_digest(other) != scenario_digest(SCENARIO)
    with pytest.raises(JournalError, match=r"is of scenario 'small'.*not of 'other'"):
        read_journal(path, other)


def test_a_file_that_is_not_a_journal_is_refused_and_a_missing_one_is_empty(
        tmp_path: Path) -> None:
    notes = tmp_path / "notes.txt"
    notes.write_text("shopping list\n")
    with pytest.raises(JournalError, match="no start event"):
        read_journal(notes, SCENARIO)
    missing = read_journal(tmp_path / "none.jsonl", SCENARIO)
    assert missing.events == 0 and not missing.resumable


def test_events_are_synced_lines_of_json(tmp_path: Path) -> None:
    _, path = journaled(tmp_path)
    lines = path.read_bytes().split(b"\n")
    assert lines[-1] == b""
    events = [json.loads(x) for x in lines[:-1]]
    kinds = [e["event"] for e in events]
    assert kinds[0] == "start" and {"epoch", "visit", "obstacle", "order", "command"} <= \
        set(kinds)
    commands = [e for e in events if e["event"] == "command"]
    assert [(c["command_id"], c["result"]) for c in commands][:2] == [(7, "accepted"),
                                                                      (8, "accepted")]
    assert os.stat(path).st_mode & 0o777 == 0o600


def test_a_leader_restarted_during_an_abort_finishes_it(tmp_path: Path) -> None:
    d, path = journaled(tmp_path)
    journal = LeaderJournal(path)
    d.core.on_command(OperatorCommand(operator_id="operator", command_id=9,
                                      action=ControlAction.ABORT, stamp_ns=0), d.now)
    out = LeaderCore.tick(d.core, d.now + 0.1, 0)  # not the journaled() writer, closed
    journal.append(out.journal)
    journal.close()
    r = Ops(NO_LINK_GRACE)
    r.core.restore(read_journal(path, SCENARIO).mission, r.now)
    assert r.core.phase is Phase.ABORTED and r.core.aborted
    r.join()
    r.tick()
    assert {o.phase for o in r.orders} == {FlightPhase.RTL}


def test_skein_leader_refuses_a_journal_of_another_scenario_in_one_line(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from agent.cli.main import main

    _, path = journaled(tmp_path)
    other = tmp_path / "other.yaml"
    other.write_text(json.dumps({**SMALL, "name": "other"}))
    before = path.read_bytes()
    assert main(["leader", str(other), "--journal", str(path), "--insecure"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--journal" in err[0] and "not of 'other'" in err[0], err
    assert path.read_bytes() == before, "the journal is left alone"
