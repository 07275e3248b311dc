"""The strict codec: round trips, and every kind of malformed payload dropped and counted."""

from __future__ import annotations

import json
import math
import threading
from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from comms.codec import (
    MAX_PAYLOAD_BYTES,
    CodecError,
    Decoder,
    DropReason,
    decode_or_raise,
    encode,
    from_json_obj,
    to_json_obj,
)
from comms.fields import (
    Array,
    Choice,
    Float,
    Int,
    Nested,
    Nullable,
    Record,
    SchemaError,
    SemanticError,
    Spec,
    Str,
    TaggedUnion,
    Vector,
    record_specs,
)
from comms.keys import SwarmKeys
from comms.messages import (
    MAX_HORIZON_POINTS,
    MAX_VISITED,
    MAX_WAYPOINTS,
    MESSAGE_TYPES,
    AgentMode,
    AgentStatus,
    AssignedWaypoint,
    Assignment,
    BoxGeometry,
    Command,
    HalfSpace,
    Message,
    ObstacleDiscovered,
    PlannedHorizon,
    PlanStatus,
    PolytopeGeometry,
    UavState,
    WaypointVisited,
)

KEYS = SwarmKeys("demo")

# --- strategies: valid messages of every type, built from the field specs -------------

ids = st.from_regex(r"[A-Za-z0-9][A-Za-z0-9_.-]{0,63}", fullmatch=True)


def values(rule: Spec, dim: int) -> st.SearchStrategy[Any]:
    """Valid Python values for one field spec, vectors of length `dim`."""
    if isinstance(rule, Int):
        return st.integers(rule.minimum, rule.maximum)
    if isinstance(rule, Float):
        return st.floats(
            rule.minimum,
            rule.maximum,
            exclude_min=rule.exclusive_minimum,
            allow_nan=False,
            allow_infinity=False,
        )
    if isinstance(rule, Str):
        return ids if rule.id_rule else st.text(max_size=rule.max_length)
    if isinstance(rule, Choice):
        return st.sampled_from(list(rule.enum))
    if isinstance(rule, Vector):
        component = st.floats(-rule.limit, rule.limit, allow_nan=False, allow_infinity=False)
        return st.tuples(*[component] * dim)
    if isinstance(rule, Nullable):
        return st.none() | values(rule.inner, dim)
    if isinstance(rule, Array):
        size = min(rule.max_items, 4)
        return st.lists(values(rule.items, dim), min_size=rule.min_items, max_size=size)
    if isinstance(rule, Nested):
        return records(rule.cls, dim)
    if isinstance(rule, TaggedUnion):
        return st.one_of([records(cls, dim) for cls in rule.members])
    raise TypeError(f"no strategy for {rule!r}")


def _unit_vectors(dim: int) -> st.SearchStrategy[tuple[float, ...]]:
    raw = st.tuples(*[st.floats(-1.0, 1.0, allow_nan=False)] * dim)
    usable = raw.filter(lambda v: math.sqrt(sum(x * x for x in v)) > 1e-3)
    return usable.map(lambda v: tuple(x / math.sqrt(sum(y * y for y in v)) for x in v))


def records(cls: type[Record], dim: int) -> st.SearchStrategy[Any]:
    """Valid records; records with cross-field rules get strategies that keep them."""
    if cls is BoxGeometry:
        corner = st.tuples(*[st.floats(-1e6, 1e6, allow_nan=False)] * dim)
        extent = st.tuples(*[st.floats(0.0, 1e3, allow_nan=False)] * dim)
        return st.builds(
            lambda low, size: BoxGeometry(
                min_enu_m=low, max_enu_m=[a + b for a, b in zip(low, size, strict=True)]
            ),
            corner,
            extent,
        )
    if cls is HalfSpace:
        return st.builds(
            lambda n, b: HalfSpace(normal_enu=n, offset_m=b),
            _unit_vectors(dim),
            st.floats(-1e6, 1e6, allow_nan=False),
        )
    if cls is PolytopeGeometry:
        return st.lists(records(HalfSpace, dim), min_size=dim + 1, max_size=dim + 3).map(
            lambda faces: PolytopeGeometry(halfspaces=faces)
        )
    fields = {name: values(rule, dim) for name, rule, _ in record_specs(cls)}

    def build(kwargs: dict[str, Any]) -> Any:
        try:
            return cls(**kwargs)
        except SemanticError:  # e.g. a repeated waypoint id: rare, filtered out
            return None

    return st.fixed_dictionaries(fields).map(build).filter(lambda r: r is not None)


def messages_of(cls: type[Message]) -> st.SearchStrategy[Message]:
    return st.sampled_from([2, 3]).flatmap(lambda dim: records(cls, dim))


any_message = st.one_of([messages_of(cls) for cls in MESSAGE_TYPES.values()])


# --- samples ----------------------------------------------------------------------------


def state(uav_id: str = "uav1", **changes: Any) -> UavState:
    fields: dict[str, Any] = {
        "uav_id": uav_id,
        "stamp_ns": 1_700_000_000_000_000_000,
        "mission_epoch": 3,
        "mode": AgentMode.FLYING,
        "position_enu_m": (10.0, -4.5, 30.0),
        "velocity_enu_m_s": (1.0, 0.5, 0.0),
        "next_waypoint_index": 1,
        "next_waypoint_id": "wp2",
        "visited_waypoint_ids": ("wp1",),
    }
    fields.update(changes)
    return UavState(**fields)


def state_doc(**changes: Any) -> dict[str, Any]:
    doc = to_json_obj(state())
    doc.update(changes)
    return doc


def raw(doc: Any) -> bytes:
    return json.dumps(doc).encode()


# --- round trips --------------------------------------------------------------------------


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(any_message)
def test_round_trip_any_message(message: Message) -> None:
    payload = encode(message)
    assert decode_or_raise(payload) == message
    assert decode_or_raise(payload, type(message)) == message
    assert encode(decode_or_raise(payload)) == payload  # deterministic bytes
    compact = json.dumps(json.loads(payload), separators=(",", ":"), ensure_ascii=True)
    assert payload == compact.encode("ascii")


@settings(max_examples=50, deadline=None)
@given(any_message)
def test_decoder_round_trip_on_the_senders_key(message: Message) -> None:
    decoder = Decoder(swarm="demo")
    key = KEYS.for_message(message)
    assert decoder.decode(key, encode(message)) == message
    assert decoder.decoded == 1 and decoder.dropped == 0


def test_wire_form_is_flat_compact_json_with_envelope_first() -> None:
    payload = encode(state())
    text = payload.decode()
    assert text.startswith('{"schema":"skein.UavState","version":3,"uav_id":"uav1",')
    assert ": " not in text and ", " not in text
    assert json.loads(text)["position_enu_m"] == [10.0, -4.5, 30.0]


def test_every_message_type_round_trips_at_its_largest() -> None:
    """The biggest messages the limits allow still fit the payload limit."""
    wp_ids = [f"w{i:063d}" for i in range(MAX_VISITED)]
    big = [
        state(visited_waypoint_ids=wp_ids, next_waypoint_id=None),
        Assignment(
            mission_epoch=1,
            leader_id="leader",
            uav_id="uav1",
            command=Command.FLY,
            waypoints=[
                AssignedWaypoint(waypoint_id=wp_ids[i], position_enu_m=(-1e7 / 3, 1e7 / 7, 1.0))
                for i in range(MAX_WAYPOINTS)
            ],
            obstacle_map_version=2,
            stamp_ns=5,
        ),
        PlannedHorizon.from_arrays(
            positions_enu_m=np.full((MAX_HORIZON_POINTS, 3), -1e7 / 3),
            velocities_enu_m_s=np.full((MAX_HORIZON_POINTS, 3), 1e3 / 7),
            uav_id="uav1",
            stamp_ns=0,
            mission_epoch=1,
            plan_step=9,
            dt_s=0.5,
            status=PlanStatus.OPTIMAL,
        ),
    ]
    for message in big:
        payload = encode(message)
        assert len(payload) < MAX_PAYLOAD_BYTES
        assert decode_or_raise(payload) == message


# --- malformed payloads: each kind dropped and counted --------------------------------

STATE_KEY = KEYS.uav_state("uav1")
valid = encode(state())
status_payload = encode(
    AgentStatus(
        uav_id="uav1",
        stamp_ns=1,
        mode=AgentMode.IDLE,
        mission_epoch=0,
        plan_step=0,
        last_plan_status=None,
        last_solve_s=None,
        max_solve_s=None,
        max_setpoint_gap_s=None,
        fallback_count=0,
        consecutive_overruns=0,
        dropped_message_count=0,
        detail="",
    )
)

without_mode = state_doc()
del without_mode["mode"]
without_schema = state_doc()
del without_schema["schema"]

MALFORMED: dict[str, tuple[bytes, DropReason]] = {
    "empty": (b"", DropReason.BAD_JSON),
    "truncated JSON": (valid[:-5], DropReason.BAD_JSON),
    "trailing data": (valid + b"{}", DropReason.BAD_JSON),
    "not UTF-8": (b'{"schema": "\xff\xfe"}', DropReason.NOT_UTF8),
    "UTF-16": (valid.decode().encode("utf-16"), DropReason.NOT_UTF8),
    "an array": (b"[1, 2, 3]", DropReason.NOT_OBJECT),
    "a string": (b'"skein.UavState"', DropReason.NOT_OBJECT),
    "duplicate key": (valid[:-1] + b',"uav_id":"uav2"}', DropReason.BAD_JSON),
    "deep nesting": (b"[" * 200_000, DropReason.BAD_JSON),
    "int with 5000 digits": (
        raw(state_doc())[:-1] + b',"x":' + b"9" * 5000 + b"}",
        DropReason.BAD_JSON,
    ),
    "NaN token": (valid.replace(b"[10.0,", b"[NaN,"), DropReason.NON_FINITE),
    "Infinity token": (valid.replace(b"[10.0,", b"[Infinity,"), DropReason.NON_FINITE),
    "-Infinity token": (valid.replace(b"[10.0,", b"[-Infinity,"), DropReason.NON_FINITE),
    "overflow to inf": (valid.replace(b"[10.0,", b"[1e999,"), DropReason.NON_FINITE),
    "wrong type tag": (status_payload, DropReason.WRONG_SCHEMA),
    "unknown type tag": (raw(state_doc(schema="skein.Nope")), DropReason.WRONG_SCHEMA),
    "type tag not a string": (raw(state_doc(schema=7)), DropReason.WRONG_SCHEMA),
    "no type tag": (raw(without_schema), DropReason.WRONG_SCHEMA),
    "other version": (raw(state_doc(version=1)), DropReason.BAD_VERSION),
    "missing field": (raw(without_mode), DropReason.MISSING_FIELD),
    "unknown field": (raw(state_doc(altitude_m=3.0)), DropReason.UNKNOWN_FIELD),
    "4 components": (raw(state_doc(position_enu_m=[1, 2, 3, 4])), DropReason.BAD_LENGTH),
    "1 component": (raw(state_doc(position_enu_m=[1])), DropReason.BAD_LENGTH),
    "mixed dimensions": (raw(state_doc(velocity_enu_m_s=[1, 2])), DropReason.BAD_LENGTH),
    "string for int": (raw(state_doc(stamp_ns="5")), DropReason.BAD_TYPE),
    "bool for int": (raw(state_doc(mission_epoch=True)), DropReason.BAD_TYPE),
    "fraction for int": (raw(state_doc(mission_epoch=1.5)), DropReason.BAD_TYPE),
    "string for vector": (raw(state_doc(position_enu_m="1,2,3")), DropReason.BAD_TYPE),
    "null component": (raw(state_doc(position_enu_m=[1, None, 3])), DropReason.BAD_TYPE),
    "object for list": (raw(state_doc(visited_waypoint_ids={})), DropReason.BAD_TYPE),
    "negative stamp": (raw(state_doc(stamp_ns=-1)), DropReason.OUT_OF_RANGE),
    "stamp past int64": (raw(state_doc(stamp_ns=2**63)), DropReason.OUT_OF_RANGE),
    "position too far": (raw(state_doc(position_enu_m=[1e8, 0, 0])), DropReason.OUT_OF_RANGE),
    "id with slash": (raw(state_doc(next_waypoint_id="a/b")), DropReason.BAD_VALUE),
    "id with star": (raw(state_doc(next_waypoint_id="*")), DropReason.BAD_VALUE),
    "id with dollar": (raw(state_doc(next_waypoint_id="a$")), DropReason.BAD_VALUE),
    "id with space": (raw(state_doc(next_waypoint_id="a b")), DropReason.BAD_VALUE),
    "id with newline": (raw(state_doc(next_waypoint_id="ab\n")), DropReason.BAD_VALUE),
    "empty id": (raw(state_doc(next_waypoint_id="")), DropReason.BAD_VALUE),
    "id too long": (raw(state_doc(next_waypoint_id="a" * 65)), DropReason.BAD_LENGTH),
    "unknown mode": (raw(state_doc(mode="cruising")), DropReason.BAD_VALUE),
    "repeated visit": (raw(state_doc(visited_waypoint_ids=["a", "a"])), DropReason.SEMANTIC),
    "huge payload": (
        valid[:-1] + b',"pad":"' + b"x" * MAX_PAYLOAD_BYTES + b'"}',
        DropReason.TOO_LARGE,
    ),
}


@pytest.mark.parametrize("case", sorted(MALFORMED))
def test_malformed_payload_is_dropped_and_counted(case: str) -> None:
    payload, reason = MALFORMED[case]
    decoder = Decoder(swarm="demo")
    assert decoder.decode(STATE_KEY, payload) is None
    assert decoder.dropped == 1 and decoder.decoded == 0
    assert decoder.dropped_by_key == {STATE_KEY: 1}
    assert decoder.dropped_by_type == {"skein.UavState": 1}
    assert decoder.dropped_by_reason == {reason: 1}
    assert decoder.stats().last_error is not None
    # and the good payload still decodes on the same decoder afterwards
    assert decoder.decode(STATE_KEY, valid) == state()
    with pytest.raises(CodecError) as raised:
        decode_or_raise(payload, UavState)
    assert raised.value.reason == reason


@pytest.mark.parametrize(
    ("key", "reason"),
    [
        (KEYS.uav_state("uav2"), DropReason.KEY_MISMATCH),  # uav1's state on uav2's key
        (KEYS.alive_uav("uav1"), DropReason.UNKNOWN_KEY),  # a liveliness key
        ("skein/other/uav/uav1/state", DropReason.UNKNOWN_KEY),  # another swarm
        ("skein/demo/uav/uav1/telemetry", DropReason.UNKNOWN_KEY),
        ("elsewhere/x", DropReason.UNKNOWN_KEY),
    ],
)
def test_payload_on_the_wrong_key_is_dropped_and_counted(key: str, reason: DropReason) -> None:
    decoder = Decoder(swarm="demo")
    assert decoder.decode(key, valid) is None
    assert decoder.dropped_by_key == {key: 1}
    assert decoder.dropped_by_reason == {reason: 1}


def test_obstacle_keys_check_the_reporter() -> None:
    report = ObstacleDiscovered(
        reporter_id="uav1",
        obstacle_id="rock",
        obstacle_map_version=4,
        stamp_ns=9,
        geometry=BoxGeometry(min_enu_m=(0, 0), max_enu_m=(1, 2)),
    )
    decoder = Decoder(swarm="demo")
    assert decoder.decode(KEYS.uav_obstacle("uav1"), encode(report)) == report
    assert decoder.decode(KEYS.obstacle_map(), encode(report)) == report  # leader re-publishes
    assert decoder.decode(KEYS.uav_obstacle("uav2"), encode(report)) is None
    assert decoder.dropped_by_reason == {DropReason.KEY_MISMATCH: 1}


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=300))
def test_decoder_never_raises_on_random_bytes(payload: bytes) -> None:
    decoder = Decoder()
    result = decoder.decode(STATE_KEY, payload)
    assert result is None or isinstance(result, UavState)
    assert decoder.dropped + decoder.decoded == 1


json_values = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats(allow_nan=False) | st.text(max_size=8),
    lambda inner: (
        st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=8), inner, max_size=4)
    ),
    max_leaves=20,
)


@settings(max_examples=100, deadline=None)
@given(st.dictionaries(st.sampled_from([*to_json_obj(state()), "x"]), json_values, max_size=12))
def test_decoder_never_raises_on_random_documents(doc: dict[str, Any]) -> None:
    decoder = Decoder()
    payload = json.dumps({"schema": "skein.UavState", **doc}).encode()
    result = decoder.decode(STATE_KEY, payload)
    assert result is None or isinstance(result, UavState)
    assert decoder.dropped + decoder.decoded == 1


def test_counters_are_exact_under_concurrent_decoding() -> None:
    decoder = Decoder()
    keys = [KEYS.uav_state(f"uav{i}") for i in range(4)]

    def work(key: str) -> None:
        for _ in range(300):
            decoder.decode(key, b"{bad")

    threads = [threading.Thread(target=work, args=(key,)) for key in keys]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    assert decoder.dropped == 1200
    assert decoder.dropped_by_key == dict.fromkeys(keys, 300)
    assert decoder.dropped_by_reason == {DropReason.BAD_JSON: 1200}


# --- building messages in Python ----------------------------------------------------------


def test_construction_normalises_numpy_and_lists() -> None:
    message = state(
        position_enu_m=np.array([1, 2, 3], dtype=np.float32),
        velocity_enu_m_s=[np.int64(1), 0.5, 0],
        stamp_ns=np.int64(7),
        mode="holding",
        visited_waypoint_ids=["a", "b"],
    )
    assert message.position_enu_m == (1.0, 2.0, 3.0)
    assert all(type(x) is float for x in message.velocity_enu_m_s)
    assert type(message.stamp_ns) is int and message.stamp_ns == 7
    assert message.mode is AgentMode.HOLDING
    assert message.visited_waypoint_ids == ("a", "b")
    hash(message)  # frozen and made of tuples: hashable


@pytest.mark.parametrize(
    ("changes", "reason"),
    [
        ({"position_enu_m": (math.nan, 0.0, 0.0)}, "non_finite"),
        ({"velocity_enu_m_s": (0.0, math.inf, 0.0)}, "non_finite"),
        ({"position_enu_m": np.array([1.0, 2.0])}, "bad_length"),
        ({"stamp_ns": math.inf}, "non_finite"),
        ({"stamp_ns": -3}, "out_of_range"),
        ({"uav_id": "uav 1"}, "bad_value"),
        ({"mode": "lost"}, "bad_value"),
        ({"visited_waypoint_ids": ("a", "b", "a")}, "semantic"),
    ],
)
def test_construction_refuses_bad_values(changes: dict[str, Any], reason: str) -> None:
    with pytest.raises(CodecError) as raised:
        state(**changes)
    assert raised.value.reason == reason
    assert isinstance(raised.value, ValueError)


def test_semantic_rules_of_geometry_and_assignment() -> None:
    with pytest.raises(SemanticError, match="above max_enu_m"):
        BoxGeometry(min_enu_m=(0, 5), max_enu_m=(1, 2))
    with pytest.raises(SemanticError, match="unit length"):
        HalfSpace(normal_enu=(0.5, 0.5), offset_m=1.0)
    face = HalfSpace(normal_enu=(1.0, 0.0, 0.0), offset_m=1.0)
    with pytest.raises(SemanticError, match="at least 4 faces"):
        PolytopeGeometry(halfspaces=[face, face, face])
    waypoint = AssignedWaypoint(waypoint_id="w1", position_enu_m=(0, 0))
    with pytest.raises(SemanticError, match="repeats"):
        Assignment(
            mission_epoch=1,
            leader_id="leader",
            uav_id="uav1",
            command=Command.FLY,
            waypoints=[waypoint, waypoint],
            obstacle_map_version=0,
            stamp_ns=0,
        )
    doc = json.loads(
        encode(
            ObstacleDiscovered(
                reporter_id="uav1",
                obstacle_id="o",
                obstacle_map_version=0,
                stamp_ns=0,
                geometry=BoxGeometry(min_enu_m=(0, 0), max_enu_m=(1, 1)),
            )
        )
    )
    doc["geometry"]["min_enu_m"] = [2, 0]
    with pytest.raises(SemanticError) as raised:
        from_json_obj(doc)
    assert raised.value.path == "geometry.min_enu_m[0]"


def test_polytope_from_a_b_normalises_rows() -> None:
    polytope = PolytopeGeometry.from_ab(
        [[2.0, 0.0], [-1.0, 0.0], [0.0, 3.0], [0.0, -1.0]], [4, 1, 3, 1]
    )
    assert polytope.halfspaces[0] == HalfSpace(normal_enu=(1.0, 0.0), offset_m=2.0)
    assert polytope.halfspaces[2] == HalfSpace(normal_enu=(0.0, 1.0), offset_m=1.0)
    with pytest.raises(SemanticError, match="zero"):
        PolytopeGeometry.from_ab([[0, 0], [1, 0], [0, 1]], [1, 1, 1])


def test_planned_horizon_arrays_and_times() -> None:
    positions = np.arange(12.0).reshape(4, 3)
    horizon = PlannedHorizon.from_arrays(
        positions_enu_m=positions,
        velocities_enu_m_s=-positions,
        uav_id="uav1",
        stamp_ns=1_000,
        mission_epoch=2,
        plan_step=5,
        dt_s=0.25,
        status="incumbent",
    )
    assert np.array_equal(np.array(horizon.positions_enu_m), positions)
    assert np.array_equal(np.array(horizon.velocities_enu_m_s), -positions)
    assert horizon.point_time_ns(2) == 1_000 + 500_000_000
    assert horizon.status is PlanStatus.INCUMBENT
    with pytest.raises(SemanticError, match="velocities"):
        PlannedHorizon.from_arrays(
            positions_enu_m=positions,
            velocities_enu_m_s=positions[:2],
            uav_id="uav1",
            stamp_ns=0,
            mission_epoch=0,
            plan_step=0,
            dt_s=0.25,
            status="brake",
        )
    with pytest.raises(SchemaError) as raised:
        PlannedHorizon.from_arrays(
            positions_enu_m=positions,
            velocities_enu_m_s=positions,
            uav_id="uav1",
            stamp_ns=0,
            mission_epoch=0,
            plan_step=0,
            dt_s=0.0,
            status="brake",
        )
    assert raised.value.reason == "out_of_range" and raised.value.path == "dt_s"


def test_encode_refuses_non_messages() -> None:
    with pytest.raises(TypeError):
        encode(AssignedWaypoint(waypoint_id="w", position_enu_m=(0, 0)))  # type: ignore[arg-type]


def test_integral_float_is_accepted_as_integer_like_json_schema_does() -> None:
    message = decode_or_raise(raw(state_doc(stamp_ns=5.0, version=3.0)))
    assert message.stamp_ns == 5 and type(message.stamp_ns) is int


def test_waypoint_visited_and_agent_status_round_trip() -> None:
    visit = WaypointVisited(
        uav_id="uav3", waypoint_id="wp7", mission_epoch=2, stamp_ns=11, position_enu_m=(1, 2)
    )
    assert decode_or_raise(encode(visit), WaypointVisited) == visit
    status = decode_or_raise(status_payload, AgentStatus)
    assert status.last_solve_s is None and status.detail == ""
