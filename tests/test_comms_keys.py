"""Key expressions of a swarm: builders, patterns, parsing, id validation."""

from __future__ import annotations

import pytest
import zenoh
from hypothesis import given, settings
from hypothesis import strategies as st

from comms.keys import KeyExprError, KeyInfo, KeyKind, SwarmKeys, parse_key, validate_id
from comms.messages import AgentMode, UavState, WaypointVisited

KEYS = SwarmKeys("demo")

ids = st.from_regex(r"[A-Za-z0-9][A-Za-z0-9_.-]{0,63}", fullmatch=True)
UAV_KINDS = [k for k in KeyKind if k.name.startswith("UAV_")]


def test_the_layout_of_every_key() -> None:
    assert KEYS.prefix == "skein/demo"
    assert KEYS.uav_state("uav1") == "skein/demo/uav/uav1/state"
    assert KEYS.uav_plan("uav1") == "skein/demo/uav/uav1/plan"
    assert KEYS.uav_visit("uav1") == "skein/demo/uav/uav1/visit"
    assert KEYS.uav_status("uav1") == "skein/demo/uav/uav1/status"
    assert KEYS.uav_obstacle("uav1") == "skein/demo/uav/uav1/obstacle"
    assert KEYS.assignment("uav1") == "skein/demo/leader/assignment/uav1"
    assert KEYS.obstacle_map() == "skein/demo/leader/obstacles"
    assert KEYS.alive_uav("uav1") == "skein/demo/alive/uav/uav1"
    assert KEYS.alive_leader() == "skein/demo/alive/leader"


@settings(max_examples=100, deadline=None)
@given(swarm=ids, uav_id=ids, kind=st.sampled_from(UAV_KINDS))
def test_uav_keys_parse_back(swarm: str, uav_id: str, kind: KeyKind) -> None:
    keys = SwarmKeys(swarm)
    key = keys.uav(kind, uav_id)
    assert parse_key(key) == KeyInfo(swarm, kind, uav_id)
    zenoh.KeyExpr(key)  # a valid zenoh key expression
    assert zenoh.KeyExpr(keys.all_uavs(kind)).includes(key)
    assert zenoh.KeyExpr(keys.all_of_uav(uav_id)).includes(key)
    assert zenoh.KeyExpr(keys.everything()).includes(key)


@settings(max_examples=50, deadline=None)
@given(uav_id=ids)
def test_leader_and_liveliness_keys_parse_back(uav_id: str) -> None:
    assert parse_key(KEYS.assignment(uav_id)) == KeyInfo("demo", KeyKind.ASSIGNMENT, uav_id)
    assert parse_key(KEYS.alive_uav(uav_id)) == KeyInfo("demo", KeyKind.ALIVE_UAV, uav_id)
    assert zenoh.KeyExpr(KEYS.all_assignments()).includes(KEYS.assignment(uav_id))
    assert zenoh.KeyExpr(KEYS.alive_uavs()).includes(KEYS.alive_uav(uav_id))
    assert zenoh.KeyExpr(KEYS.alive_all()).includes(KEYS.alive_uav(uav_id))
    assert not zenoh.KeyExpr(KEYS.alive_uavs()).includes(KEYS.alive_leader())
    assert parse_key(KEYS.obstacle_map()) == KeyInfo("demo", KeyKind.OBSTACLE_MAP)
    assert parse_key(KEYS.alive_leader()) == KeyInfo("demo", KeyKind.ALIVE_LEADER)


def test_kinds_name_their_message_types() -> None:
    assert KeyKind.UAV_STATE.message_type is UavState
    assert KeyKind.UAV_VISIT.message_type is WaypointVisited
    assert KeyKind.ALIVE_UAV.message_type is None
    assert parse_key(KEYS.uav_state("u")).message_type is UavState


@pytest.mark.parametrize(
    "bad",
    [
        "",
        "*",
        "**",
        "a/b",
        "a*",
        "$a",
        "a$*",
        "a?",
        "a#",
        " a",
        "a b",
        "a\n",
        "a\t",
        "-a",
        ".a",
        "é",
        "a" * 65,
        None,
        3,
    ],
)
def test_ids_that_could_break_a_key_are_refused(bad: object) -> None:
    with pytest.raises(KeyExprError):
        validate_id(bad)
    with pytest.raises(KeyExprError):
        SwarmKeys(bad)  # type: ignore[arg-type]
    with pytest.raises(KeyExprError):
        KEYS.uav_state(bad)  # type: ignore[arg-type]


@pytest.mark.parametrize(
    "key",
    [
        "",
        "skein",
        "skein/demo",
        "other/demo/uav/u1/state",
        "skein/demo/uav/u1",
        "skein/demo/uav/u1/state/extra",
        "skein/demo/uav/*/state",
        "skein/demo/uav/u1/telemetry",
        "skein/demo/leader/assignment",
        "skein/demo/leader/assignment/*",
        "skein/demo/leader/obstacles/x",
        "skein/demo/alive/uav",
        "skein/demo/alive/**",
        "skein/de*mo/uav/u1/state",
    ],
)
def test_keys_outside_the_layout_do_not_parse(key: str) -> None:
    with pytest.raises(KeyExprError):
        parse_key(key)


def test_default_key_of_a_message_is_its_senders() -> None:
    state = UavState(
        uav_id="uav7",
        stamp_ns=0,
        mission_epoch=0,
        mode=AgentMode.IDLE,
        position_enu_m=(0, 0),
        velocity_enu_m_s=(0, 0),
        next_waypoint_index=0,
        next_waypoint_id=None,
        visited_waypoint_ids=(),
    )
    assert KEYS.for_message(state) == "skein/demo/uav/uav7/state"
    with pytest.raises(KeyExprError):
        KEYS.uav(KeyKind.ASSIGNMENT, "uav7")
    with pytest.raises(KeyExprError):
        KEYS.all_uavs(KeyKind.ALIVE_UAV)
