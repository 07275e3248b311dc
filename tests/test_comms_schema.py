"""The JSON Schemas: valid draft 2020-12, in sync with the files, and in agreement with
the hand-written validation on valid and on mutated (mostly invalid) documents."""

from __future__ import annotations

import copy
import json
from typing import Any

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from jsonschema import Draft202012Validator

from comms.codec import encode, from_json_obj, to_json_obj
from comms.fields import CodecError, SemanticError
from comms.gen_schemas import main as gen_schemas_main
from comms.messages import MESSAGE_TYPES, Message, UavState
from comms.schema import SCHEMA_DIR, schema_for, schema_path, stale_schemas, write_schemas
from tests.test_comms_codec import any_message, json_values, state, state_doc

VALIDATORS = {name: Draft202012Validator(schema_for(cls)) for name, cls in MESSAGE_TYPES.items()}


def hand_verdict(doc: Any, expected: type[Message]) -> bool:
    """True when the codec finds nothing wrong that a schema can express."""
    try:
        from_json_obj(doc, expected)
    except SemanticError:
        return True  # cross-field rules are beyond JSON Schema by design
    except CodecError:
        return False
    return True


@pytest.mark.parametrize("name", sorted(MESSAGE_TYPES))
def test_schema_is_valid_draft_2020_12_with_units_described(name: str) -> None:
    schema = schema_for(MESSAGE_TYPES[name])
    Draft202012Validator.check_schema(schema)
    assert schema["$schema"] == "https://json-schema.org/draft/2020-12/schema"
    assert schema["title"] == name
    assert schema["properties"]["schema"]["const"] == name
    assert schema["additionalProperties"] is False
    assert set(schema["required"]) == set(schema["properties"])
    for field, sub in schema["properties"].items():
        assert sub.get("description"), f"{name}.{field} has no description"
        if field.endswith("_m") or field.endswith("_enu_m"):
            assert "metres" in sub["description"]


def test_schema_files_match_the_code(tmp_path: Any) -> None:
    assert stale_schemas() == [], "run: python -m comms.gen_schemas --write"
    written = write_schemas(tmp_path)
    assert sorted(p.name for p in written) == sorted(f"{n}.json" for n in MESSAGE_TYPES)
    for cls in MESSAGE_TYPES.values():
        assert json.loads(schema_path(cls).read_text()) == schema_for(cls)
    assert gen_schemas_main(["--dir", str(tmp_path)]) == 0
    (tmp_path / "skein.UavState.json").write_text("{}")
    assert gen_schemas_main(["--dir", str(tmp_path)]) == 1
    assert SCHEMA_DIR.name == "schemas"


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(any_message)
def test_every_valid_message_fits_its_schema(message: Message) -> None:
    doc = json.loads(encode(message))
    errors = list(VALIDATORS[message.SCHEMA_NAME].iter_errors(doc))
    assert errors == []
    assert hand_verdict(doc, type(message))


def _paths(node: Any, path: tuple[Any, ...] = ()) -> list[tuple[Any, ...]]:
    """Every location in a JSON document, the root included."""
    found = [path]
    if isinstance(node, dict):
        for key, value in node.items():
            found += _paths(value, (*path, key))
    elif isinstance(node, list):
        for i, value in enumerate(node):
            found += _paths(value, (*path, i))
    return found


def _get(doc: Any, path: tuple[Any, ...]) -> Any:
    for part in path:
        doc = doc[part]
    return doc


@st.composite
def mutated(draw: st.DrawFn) -> tuple[dict[str, Any], type[Message]]:
    """A valid document with one random change somewhere in it."""
    message = draw(any_message)
    doc = json.loads(encode(message))
    path = draw(st.sampled_from(_paths(doc)))
    target = _get(doc, path)
    action = draw(st.sampled_from(["replace", "delete", "add", "grow", "shrink", "retag", "scale"]))
    parent_path, last = path[:-1], (path[-1] if path else None)
    if action == "replace" and path:
        _get(doc, parent_path)[last] = draw(json_values)
    elif action == "delete" and path:
        del _get(doc, parent_path)[last]
    elif action == "add" and isinstance(target, dict):
        target[draw(st.text(max_size=12))] = draw(json_values)
    elif action == "grow" and isinstance(target, list):
        extra = copy.deepcopy(target[-1]) if target and draw(st.booleans()) else draw(json_values)
        target.append(extra)
    elif action == "shrink" and isinstance(target, list) and target:
        target.pop()
    elif action == "retag":
        doc["schema"] = draw(st.sampled_from([*MESSAGE_TYPES, "skein.Other", ""]))
    elif action == "scale" and isinstance(target, int | float) and not isinstance(target, bool):
        factor = draw(st.sampled_from([-1, 0.5, 1.5, 1e3, 1e12, 1e20]))
        _get(doc, parent_path)[last] = target * factor
    return doc, type(message)


@settings(max_examples=400, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(mutated())
def test_hand_validation_and_schema_agree_on_mutated_documents(
    case: tuple[dict[str, Any], type[Message]],
) -> None:
    doc, expected = case
    schema_says = VALIDATORS[expected.SCHEMA_NAME].is_valid(doc)
    assert hand_verdict(doc, expected) == schema_says


AGREEMENT_CASES: dict[str, Any] = {
    "valid": state_doc(),
    "integral float for int": state_doc(stamp_ns=5.0),
    "version 2.0": state_doc(version=2.0),
    "bool for int": state_doc(stamp_ns=True),
    "id with trailing newline": state_doc(uav_id="uav1\n"),
    "id with unicode letter": state_doc(uav_id="uäv"),
    "null where nullable": state_doc(next_waypoint_id=None),
    "null where not nullable": state_doc(uav_id=None),
    "2D everywhere": state_doc(position_enu_m=[1, 2], velocity_enu_m_s=[0, 0]),
    "mixed 2D and 3D": state_doc(position_enu_m=[1, 2], velocity_enu_m_s=[0, 0, 0]),
    "huge int for float": state_doc(position_enu_m=[10**30, 0, 0]),
    "repeated visit (semantic only)": state_doc(visited_waypoint_ids=["a", "a"]),
}


@pytest.mark.parametrize("case", sorted(AGREEMENT_CASES))
def test_hand_validation_and_schema_agree_on_edge_cases(case: str) -> None:
    doc = AGREEMENT_CASES[case]
    assert hand_verdict(doc, UavState) == VALIDATORS["skein.UavState"].is_valid(doc)


def test_schema_refuses_what_the_codec_refuses_for_every_field() -> None:
    """Replacing any one field by a wrong-typed value is refused by both."""
    doc = to_json_obj(state())
    for field in doc:
        broken = dict(doc, **{field: {"not": "valid"}})
        assert not VALIDATORS["skein.UavState"].is_valid(broken), field
        assert not hand_verdict(broken, UavState), field


def test_verdict_does_not_depend_on_field_order() -> None:
    """A nested record breaking a cross-field rule must not hide a later structural
    fault: the structural checks of the whole document come first."""
    doc = {
        "schema": "skein.ObstacleDiscovered",
        "version": 1,
        "reporter_id": "uav1",
        "obstacle_id": "o1",
        "obstacle_map_version": 0,
        "stamp_ns": 0,
        "geometry": {
            "kind": "polytope",
            "halfspaces": [
                {"normal_enu": [0.5, 0.0], "offset_m": 1.0},  # not unit length: semantic
                {"normal_enu": [1.0, 0.0, 0.0], "offset_m": 1.0},  # 3D after 2D: structural
                {"normal_enu": [0.0, 1.0, 0.0], "offset_m": 1.0},
                {"normal_enu": [0.0, 0.0, 1.0], "offset_m": 1.0},
            ],
        },
    }
    assert not VALIDATORS["skein.ObstacleDiscovered"].is_valid(doc)
    assert not hand_verdict(doc, MESSAGE_TYPES["skein.ObstacleDiscovered"])
