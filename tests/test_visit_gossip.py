"""Known visits: the message field, its limits and versions, and the agent's VisitBook
(what lets a restarted leader learn the visits of a UAV that died before it)."""

from __future__ import annotations

import json

import pytest

from agent.visit_book import VisitBook
from comms.codec import MAX_PAYLOAD_BYTES, Decoder, DropReason, decode_or_raise, encode
from comms.fields import SchemaError, SemanticError
from comms.keys import SwarmKeys
from comms.messages import (
    MAX_VISITED,
    MAX_VISITORS,
    MAX_WAYPOINTS,
    AgentMode,
    AgentStatus,
    AssignedWaypoint,
    Assignment,
    Command,
    UavState,
    UavVisits,
    WaypointVisited,
    group_visits,
    visit_pairs,
)

UAVS = ("u1", "u2", "u3")
WAYPOINTS = ("w1", "w2", "w3", "w4")


def state(uav: str = "u1", visited: tuple[str, ...] = (),
          known: tuple[UavVisits, ...] = ()) -> UavState:
    return UavState(uav_id=uav, stamp_ns=1, mission_epoch=2, mode=AgentMode.FLYING,
                    position_enu_m=(0.0, 0.0), velocity_enu_m_s=(0.0, 0.0),
                    next_waypoint_index=0, next_waypoint_id=None,
                    visited_waypoint_ids=visited, known_visits=known)


def assignment(known: tuple[UavVisits, ...] = ()) -> Assignment:
    return Assignment(mission_epoch=3, leader_id="leader", uav_id="u1", command=Command.FLY,
                      waypoints=(AssignedWaypoint(waypoint_id="w4", position_enu_m=(1.0, 2.0)),),
                      obstacle_map_version=0, stamp_ns=1, known_visits=known)


# --- the field ---------------------------------------------------------------------------


def test_group_visits_groups_by_uav_in_first_seen_order_without_repeats() -> None:
    pairs = [("u2", "w3"), ("u1", "w1"), ("u2", "w4"), ("u2", "w3"), ("u1", "w2")]
    groups = group_visits(pairs)
    assert [(g.uav_id, g.waypoint_ids) for g in groups] == \
        [("u2", ("w3", "w4")), ("u1", ("w1", "w2"))]
    assert list(visit_pairs(groups)) == [("u2", "w3"), ("u2", "w4"), ("u1", "w1"), ("u1", "w2")]
    assert group_visits([]) == ()


def test_known_visits_round_trip_in_states_and_assignments() -> None:
    known = group_visits([("u3", "w2"), ("u1", "w1")])
    for message in (state(visited=("w1",), known=known), assignment(known)):
        payload = encode(message)
        back = decode_or_raise(payload, type(message))
        assert back == message and back.known_visits == known  # type: ignore[attr-defined]
        assert json.loads(payload)["known_visits"] == [
            {"uav_id": "u3", "waypoint_ids": ["w2"]}, {"uav_id": "u1", "waypoint_ids": ["w1"]}]
    # Built in Python without the field, a message knows of no visit (it still goes out).
    bare = UavState(uav_id="u1", stamp_ns=1, mission_epoch=0, mode=AgentMode.IDLE,
                    position_enu_m=(0.0, 0.0), velocity_enu_m_s=(0.0, 0.0),
                    next_waypoint_index=0, next_waypoint_id=None, visited_waypoint_ids=())
    assert bare.known_visits == () and '"known_visits":[]' in encode(bare).decode()


def _doc(**changes: object) -> bytes:
    doc = json.loads(encode(state(known=group_visits([("u2", "w1")]))))
    doc.update(changes)
    return json.dumps(doc).encode()


@pytest.mark.parametrize(("doc", "reason"), [
    (_doc(known_visits=[{"uav_id": "u2", "waypoint_ids": []}]), DropReason.BAD_LENGTH),
    (_doc(known_visits=[{"uav_id": "u2", "waypoint_ids": ["w1", "w1"]}]), DropReason.SEMANTIC),
    (_doc(known_visits=[{"uav_id": "u2", "waypoint_ids": ["w1"]},
                        {"uav_id": "u2", "waypoint_ids": ["w2"]}]), DropReason.SEMANTIC),
    (_doc(known_visits=[{"uav_id": "u2", "waypoint_ids": ["w1"], "epoch": 1}]),
     DropReason.UNKNOWN_FIELD),
    (_doc(known_visits=[{"uav_id": "u 2", "waypoint_ids": ["w1"]}]), DropReason.BAD_VALUE),
    (_doc(known_visits=None), DropReason.BAD_TYPE),
])
def test_malformed_known_visits_are_refused(doc: bytes, reason: DropReason) -> None:
    decoder = Decoder(swarm="demo")
    assert decoder.decode(SwarmKeys("demo").uav_state("u1"), doc) is None
    assert decoder.dropped_by_reason == {reason.value: 1}


def test_a_missing_known_visits_field_is_refused_strictly() -> None:
    doc = json.loads(_doc())
    del doc["known_visits"]
    with pytest.raises(SchemaError) as error:
        decode_or_raise(json.dumps(doc).encode())
    assert error.value.reason == DropReason.MISSING_FIELD


def status() -> AgentStatus:
    return AgentStatus(uav_id="u1", stamp_ns=1, mode=AgentMode.STALLED, mission_epoch=2,
                       plan_step=3, last_plan_status=None, last_solve_s=None,
                       max_solve_s=None, max_setpoint_gap_s=None, fallback_count=0,
                       consecutive_overruns=2, dropped_message_count=0,
                       detail="planning stalled: holding")


@pytest.mark.parametrize("message", [state(), assignment(), status()],
                         ids=["state", "assignment", "status"])
def test_a_peer_of_the_previous_version_is_dropped_as_bad_version(
        message: UavState | Assignment | AgentStatus) -> None:
    """Version 1 peers (without known visits, or the stalled mode) are not misread."""
    assert message.SCHEMA_VERSION >= 2
    doc = json.loads(encode(message))
    doc["version"] = message.SCHEMA_VERSION - 1
    doc.pop("known_visits", None)
    decoder = Decoder(swarm="demo")
    key = SwarmKeys("demo").for_message(message)
    assert decoder.decode(key, encode(message)) == message
    assert decoder.decode(key, json.dumps(doc).encode()) is None
    assert decoder.dropped_by_reason == {DropReason.BAD_VERSION.value: 1}


def test_too_many_known_visits_in_all_are_refused() -> None:
    half = MAX_VISITED // 2 + 1
    groups = (UavVisits(uav_id="a", waypoint_ids=tuple(f"w{i}" for i in range(half))),
              UavVisits(uav_id="b", waypoint_ids=tuple(f"w{i}" for i in range(half))))
    with pytest.raises(SemanticError, match="visits in all"):
        state(known=groups)


def test_the_largest_state_and_assignment_fit_the_payload_limit() -> None:
    ids = [f"w{i:063d}" for i in range(MAX_VISITED)]
    per = MAX_VISITED // MAX_VISITORS
    known = tuple(UavVisits(uav_id=f"u{k:063d}", waypoint_ids=tuple(ids[k * per:(k + 1) * per]))
                  for k in range(MAX_VISITORS))
    big_state = UavState(uav_id=f"u{0:063d}", stamp_ns=1, mission_epoch=2,
                         mode=AgentMode.STALLED, position_enu_m=(-1e7 / 3, 1e7 / 7, 1.0),
                         velocity_enu_m_s=(-999.123456789, 1.0, 2.0),
                         next_waypoint_index=MAX_VISITED, next_waypoint_id=None,
                         visited_waypoint_ids=tuple(ids), known_visits=known)
    big_assignment = Assignment(
        mission_epoch=1, leader_id="leader", uav_id="u1", command=Command.FLY,
        waypoints=tuple(AssignedWaypoint(waypoint_id=ids[i],
                                         position_enu_m=(-1e7 / 3, 1e7 / 7, 1.0))
                        for i in range(MAX_WAYPOINTS)),
        obstacle_map_version=0, stamp_ns=1, known_visits=known)
    for message in (big_state, big_assignment):
        payload = encode(message)
        assert len(payload) < MAX_PAYLOAD_BYTES, len(payload)
        assert decode_or_raise(payload) == message


# --- the agent's book --------------------------------------------------------------------


def test_the_book_learns_from_every_source_and_only_grows() -> None:
    book = VisitBook(UAVS, WAYPOINTS)
    assert book.groups() == () and len(book) == 0
    assert book.note("u1", "w1") and not book.note("u1", "w1")
    report = WaypointVisited(uav_id="u2", waypoint_id="w2", mission_epoch=1, stamp_ns=0,
                             position_enu_m=(0.0, 0.0))
    assert book.note_report(report) == 1
    # a peer's state: its own visits and what it heard of (a dead UAV's, here u3's)
    peer = state("u2", visited=("w2",), known=group_visits([("u3", "w3"), ("u2", "w2")]))
    assert book.note_state(peer) == 1
    assert book.note_assignment(assignment(group_visits([("u3", "w3"), ("u1", "w4")]))) == 1
    assert book.waypoints == frozenset(WAYPOINTS) and book.visited("w3")
    assert set(visit_pairs(book.groups())) == \
        {("u1", "w1"), ("u2", "w2"), ("u3", "w3"), ("u1", "w4")}
    # the same UAV of the book published and heard back: nothing new
    echo = state("u1", known=book.groups())
    assert book.note_state(echo) == 0 and len(book) == 4


def test_the_book_keeps_both_visitors_of_a_waypoint_visited_twice() -> None:
    book = VisitBook(UAVS, WAYPOINTS)
    book.note("u1", "w1")
    book.note("u2", "w1")
    assert set(visit_pairs(book.groups())) == {("u1", "w1"), ("u2", "w1")}
    assert book.waypoints == {"w1"}
    state(known=book.groups())  # a valid field


def test_the_book_ignores_ids_outside_the_scenario_and_caches_its_groups() -> None:
    book = VisitBook(UAVS, WAYPOINTS)
    assert not book.note("stranger", "w1") and not book.note("u1", "nowhere")
    assert book.ignored == 2 and len(book) == 0
    book.note("u1", "w1")
    first = book.groups()
    assert book.groups() is first  # not rebuilt at every state
    book.note("u1", "w2")
    assert book.groups() is not first and len(list(visit_pairs(book.groups()))) == 2
