"""The flight's black box: every solve, state, setpoint and message, written to MCAP.

One :class:`SolveRecorder` per process (``skein plan`` or an agent). A solve
record holds the complete input of the step and its result, so that
``skein replay`` can re-solve it bit for bit. Large inputs that rarely change
are written once and referenced:

* ``/skein/obstacles``: the obstacle set a solve saw, once per distinct set
  (by content digest);
* ``/skein/costmap``: each cost map once (by its digest);
* ``/skein/solve``: one message per solve, naming both by digest.

Beside them ``/skein/state``, ``/skein/setpoint``, ``/skein/assignment``,
``/skein/visit``, ``/zenoh/<kind>`` (messages received, comms schemas) and
Foxglove channels (``/foxglove/scene``, ``/foxglove/horizon``, ``/foxglove/tf``)
so that a recording opens as a 3D scene.

The ``skein.environment`` metadata record holds the software and machine the
recording was made on (:mod:`replay.environment`).

Log times are nanoseconds: simulated mission time for ``skein plan``, the Unix
wall clock for a live agent.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from comms.codec import to_json_obj
from comms.messages import Message
from comms.schema import schema_for
from planner.horizon import ObstacleSet, PlanStatus, StepInput, StepResult
from planner.horizon.types import CostMapData
from planner.mission import SolveEvent
from planner.scenario import Scenario
from replay import environment, foxglove
from replay.recorder import IfExists, Recorder, RecorderHealth

FORMAT_VERSION = 2
"""Version of the solve messages. 2: the budget is a step option (``options.budget_s``);
1 had it beside the options as ``budget`` (:func:`upgrade_input` reads both)."""

TOPIC_SOLVE = "/skein/solve"
TOPIC_OBSTACLES = "/skein/obstacles"
TOPIC_COSTMAP = "/skein/costmap"
TOPIC_STATE = "/skein/state"
TOPIC_SETPOINT = "/skein/setpoint"
TOPIC_ASSIGNMENT = "/skein/assignment"
TOPIC_VISIT = "/skein/visit"
TOPIC_SCENE = "/foxglove/scene"
TOPIC_HORIZON = "/foxglove/horizon"
TOPIC_TF = "/foxglove/tf"


def _object_schema(title: str, description: str, required: Sequence[str],
                   properties: Mapping[str, Any]) -> dict[str, Any]:
    return {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": title,
        "description": description,
        "type": "object",
        "required": list(required),
        "properties": dict(properties),
    }


_ARRAY = {"type": "object", "required": ["shape", "dtype", "values"],
          "description": "An array: shape, dtype ('f8' or 'i8'), flat row-major values; "
                         "non-finite floats as the strings 'nan', 'inf', '-inf'."}
_VEC = {"type": "array", "items": {"type": "number"}, "minItems": 2, "maxItems": 3}

SCHEMAS: dict[str, dict[str, Any]] = {
    "skein.Solve": _object_schema(
        "skein.Solve", "One receding-horizon step: complete input and result. The input's "
        "obstacles and cost maps are given by digest (see skein.ObstacleSet, skein.CostMap).",
        ["format", "uav_id", "step", "t_s", "obstacle_map_version", "obstacles_digest",
         "input", "result"],
        {"format": {"const": FORMAT_VERSION}, "uav_id": {"type": "string"},
         "step": {"type": "integer"}, "t_s": {"type": "number"},
         "obstacle_map_version": {"type": "integer"}, "obstacles_digest": {"type": "string"},
         "input": {"type": "object", "description": "StepInput.to_dict() with 'obstacles' "
                   "removed and each goal's 'cost_map' replaced by {'digest': ...}"},
         "result": {"type": "object", "description": "StepResult.to_dict()"},
         "resort": {"enum": [s.value for s in PlanStatus]},
         "source": {"type": "string"}}),
    "skein.ObstacleSet": _object_schema(
        "skein.ObstacleSet", "The obstacles (enlarged, terrain included) a solve saw.",
        ["digest", "obstacle_map_version", "polytopes"],
        {"digest": {"type": "string"}, "obstacle_map_version": {"type": "integer"},
         "polytopes": {"type": "array", "items": {"type": "object"}}}),
    "skein.CostMap": _object_schema(
        "skein.CostMap", "A goal's cost map (§4.5.1): points and their distance to the goal.",
        ["digest", "goal", "points", "costs"],
        {"digest": {"type": "string"}, "key": {"type": "string", "description": "the name "
         "solves use for this map: its digest, or a content hash when it has none"},
         "goal": _ARRAY, "points": _ARRAY, "costs": _ARRAY}),
    "skein.VehicleState": _object_schema(
        "skein.VehicleState", "A measured vehicle state, ENU.",
        ["uav_id", "position_enu_m", "velocity_enu_m_s"],
        {"uav_id": {"type": "string"}, "position_enu_m": _VEC, "velocity_enu_m_s": _VEC}),
    "skein.Setpoint": _object_schema(
        "skein.Setpoint", "A velocity setpoint sent to the autopilot, ENU.",
        ["uav_id", "velocity_enu_m_s", "status"],
        {"uav_id": {"type": "string"}, "velocity_enu_m_s": _VEC, "status": {"type": "string"}}),
    "skein.AssignmentPlan": _object_schema(
        "skein.AssignmentPlan", "A task assignment: UAV id -> ordered waypoint ids.",
        ["routes"], {"routes": {"type": "object"}, "makespan_s": {"type": "number"},
                     "mip_gap": {"type": "number"}, "method": {"type": "string"}}),
    "skein.Visit": _object_schema(
        "skein.Visit", "A waypoint reached.", ["uav_id", "waypoint_id", "t_s"],
        {"uav_id": {"type": "string"}, "waypoint_id": {"type": "string"},
         "t_s": {"type": "number"}}),
}


def cost_map_key(cm: CostMapData) -> str:
    """The name a cost map is recorded under: its digest, or a content hash if it has none.

    A map built without a digest (``CostMapData.goal_only``) must not share a name
    with another such map, or a replay would solve with the wrong one.
    """
    if cm.digest:
        return cm.digest
    text = json.dumps(cm.to_dict(), sort_keys=True, separators=(",", ":"))
    return "content:" + hashlib.sha256(text.encode()).hexdigest()


def compact_input(inp: StepInput, obstacles_id: str) -> dict[str, Any]:
    """``inp.to_dict()`` without the bulky parts written once elsewhere."""
    d = inp.to_dict()
    del d["obstacles"]
    d["obstacles_digest"] = obstacles_id
    for g, goal in zip(d["goals"], inp.goals, strict=True):
        g["cost_map"] = {"digest": goal.cost_map.digest, "key": cost_map_key(goal.cost_map)}
    return d


def upgrade_input(d: Mapping[str, Any]) -> dict[str, Any]:
    """A recorded input in the current layout: the one place where old keys are mapped.

    Format 1 (before the budget became a step option): ``{"budget": b, "options": {...}}``
    becomes ``{"options": {..., "budget_s": b}}``.
    """
    out = dict(d)
    if "budget" in out:
        out["options"] = {**out["options"], "budget_s": out.pop("budget")}
    return out


def expand_input(d: Mapping[str, Any], obstacles: Mapping[str, Any],
                 cost_maps: Mapping[str, Mapping[str, Any]]) -> StepInput:
    """Rebuild the exact :class:`StepInput` of a recorded solve (inverse of compact_input);
    older layouts are upgraded first (:func:`upgrade_input`)."""
    full = upgrade_input(d)
    full["obstacles"] = {"polytopes": obstacles["polytopes"]}
    full.pop("obstacles_digest", None)
    full["goals"] = [{**g, "cost_map": cost_maps[g["cost_map"].get("key", g["cost_map"]["digest"])]}
                     for g in d["goals"]]
    return StepInput.from_dict(full)


class SolveRecorder:
    """Records solves and what goes with them; see the module docstring for topics."""

    def __init__(self, recorder: Recorder, *, source: str, scenario: Scenario | None) -> None:
        self._rec = recorder
        self._source = source
        self._scenario = scenario
        self._obstacle_digests: set[str] = set()
        self._cost_maps: set[str] = set()
        self._scene_version = -1
        self._received_topics: set[str] = set()
        self._part = recorder.part
        for name, schema in SCHEMAS.items():
            topic = {"skein.Solve": TOPIC_SOLVE, "skein.ObstacleSet": TOPIC_OBSTACLES,
                     "skein.CostMap": TOPIC_COSTMAP, "skein.VehicleState": TOPIC_STATE,
                     "skein.Setpoint": TOPIC_SETPOINT, "skein.AssignmentPlan": TOPIC_ASSIGNMENT,
                     "skein.Visit": TOPIC_VISIT}[name]
            recorder.register(topic, name, schema)
        foxglove.register_channel(recorder, TOPIC_SCENE, "foxglove.SceneUpdate")
        foxglove.register_channel(recorder, TOPIC_HORIZON, "foxglove.SceneUpdate")
        foxglove.register_channel(recorder, TOPIC_TF, "foxglove.FrameTransform")

    @classmethod
    def open(cls, path: str | Path, scenario: Scenario | None, *, source: str,
             uav_id: str | None = None, if_exists: IfExists = IfExists.NEW_NAME,
             max_file_bytes: int | None = None) -> SolveRecorder:
        """A new recording at ``path`` (by default beside an existing one, never over it;
        :attr:`path` is the file used), rotated every ``max_file_bytes`` when given."""
        meta = {"source": source, "format": str(FORMAT_VERSION)}
        if scenario is not None:
            meta["scenario"] = scenario.name
            meta["scenario_file"] = scenario.source
        if uav_id is not None:
            meta["uav_id"] = uav_id
        rec = Recorder(path, metadata={"skein.solves": meta,
                                       environment.METADATA_NAME: environment.environment()},
                       if_exists=if_exists, background_flush=True, chunk_size=32 * 1024,
                       max_file_bytes=max_file_bytes)
        if scenario is not None and scenario.source and Path(scenario.source).is_file():
            rec.attach_file(scenario.source, log_time_ns=0, name="scenario",
                            media_type="application/yaml")
        return cls(rec, source=source, scenario=scenario)

    @property
    def path(self) -> Path:
        """The file being written (the latest part once rotated)."""
        return self._rec.path

    @property
    def paths(self) -> tuple[Path, ...]:
        """Every file of the recording so far (more than one once rotated)."""
        return self._rec.paths

    @property
    def health(self) -> RecorderHealth:
        return self._rec.health

    def close(self) -> None:
        """Finish the recording; never raises (see :meth:`Recorder.close`)."""
        self._rec.close()

    def _part_started(self) -> None:
        """In a new part (a rotation), the obstacle sets, cost maps and the scene are
        written again before the solves that name them, so that each part replays alone."""
        if self._rec.part != self._part:
            self._part = self._rec.part
            self._obstacle_digests.clear()
            self._cost_maps.clear()
            self._scene_version = -1

    def __enter__(self) -> SolveRecorder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------ solves

    def solve(self, event: SolveEvent, *, t_ns: int | None = None) -> None:
        """One solve; ``t_ns`` defaults to the event's simulated time. The solve and the
        obstacle set and cost maps it names land in the same part of the recording."""
        log_ns = _ns(event.t) if t_ns is None else int(t_ns)
        inp, res = event.inp, event.result
        with self._rec.group():
            self._part_started()
            obs_id = self._obstacles(inp.obstacles, event.obstacle_map_version, log_ns)
            for g in inp.goals:
                self._cost_map(g.cost_map, log_ns)
            self._rec.write(TOPIC_SOLVE, log_ns, {
                "format": FORMAT_VERSION, "source": self._source, "uav_id": event.uav_id,
                "step": event.step, "t_s": event.t,
                "obstacle_map_version": event.obstacle_map_version, "obstacles_digest": obs_id,
                "resort": res.status.value,
                "input": compact_input(inp, obs_id), "result": res.to_dict(),
            })
            self._horizon(event.uav_id, res, log_ns)
            self.state(event.uav_id, log_ns, inp.position, inp.velocity)
            self.setpoint(event.uav_id, log_ns, res.setpoint.velocity, res.status.value)

    def _obstacles(self, obstacles: ObstacleSet, version: int, t_ns: int) -> str:
        # The set's own digest is computed once and cached on the set itself, so it is
        # never confused with another set (an id() cache would be, once ids are reused).
        digest = obstacles.digest
        if digest not in self._obstacle_digests:
            self._rec.write(TOPIC_OBSTACLES, t_ns, {
                "digest": digest, "obstacle_map_version": version, **obstacles.to_dict()})
            self._obstacle_digests.add(digest)
        if version != self._scene_version:
            self._scene(obstacles, t_ns)
            self._scene_version = version
        return digest

    def _cost_map(self, cm: CostMapData, t_ns: int) -> None:
        key = cost_map_key(cm)
        if key in self._cost_maps:
            return
        self._rec.write(TOPIC_COSTMAP, t_ns, {**cm.to_dict(), "key": key})
        self._cost_maps.add(key)

    # ------------------------------------------------------------------ the rest

    def state(self, uav_id: str, t_ns: int, position: Any, velocity: Any) -> None:
        p = [float(x) for x in np.asarray(position).ravel()]
        v = [float(x) for x in np.asarray(velocity).ravel()]
        self._rec.write(TOPIC_STATE, t_ns, {"uav_id": uav_id, "position_enu_m": p,
                                            "velocity_enu_m_s": v})
        if all(np.isfinite(p)):
            self._rec.write(TOPIC_TF, t_ns, foxglove.frame_transform(
                t_ns, foxglove.vehicle_frame_id(uav_id), _xyz(p)))

    def setpoint(self, uav_id: str, t_ns: int, velocity: Any, status: str) -> None:
        self._rec.write(TOPIC_SETPOINT, t_ns, {
            "uav_id": uav_id, "velocity_enu_m_s": [float(x) for x in np.asarray(velocity)],
            "status": status})

    def visit(self, uav_id: str, waypoint_id: str, t_s: float, *,
              t_ns: int | None = None) -> None:
        self._rec.write(TOPIC_VISIT, _ns(t_s) if t_ns is None else int(t_ns),
                        {"uav_id": uav_id, "waypoint_id": waypoint_id, "t_s": t_s})

    def assignment(self, routes: Mapping[str, Sequence[str]], *, t_ns: int = 0,
                   makespan_s: float | None = None, mip_gap: float | None = None,
                   method: str = "") -> None:
        payload: dict[str, Any] = {"routes": {u: list(r) for u, r in routes.items()}}
        if makespan_s is not None:
            payload["makespan_s"] = makespan_s
        if mip_gap is not None:
            payload["mip_gap"] = mip_gap
        if method:
            payload["method"] = method
        self._rec.write(TOPIC_ASSIGNMENT, t_ns, payload)

    def received(self, key: str, message: Message, t_ns: int) -> None:
        """A zenoh message received, under ``/zenoh/<its schema name>``."""
        doc = to_json_obj(message)
        schema_name = str(doc.get("schema", type(message).__name__))
        topic = f"/zenoh/{schema_name}"
        if topic not in self._received_topics:
            self._rec.register(topic, schema_name, schema_for(type(message)))
            self._received_topics.add(topic)
        self._rec.write(topic, t_ns, {"key": key, "message": doc})

    def _scene(self, obstacles: ObstacleSet, t_ns: int) -> None:
        entities = []
        boxes = [(p.lo, p.hi) for p in obstacles.polytopes if p.is_box]
        if boxes:
            entities.append(foxglove.boxes_entity("obstacles", t_ns, boxes))
        for p in obstacles.polytopes:
            if not p.is_box:
                entities.append(foxglove.polytope_entity(f"obstacle/{p.id}", t_ns, p.vertices))
        if self._scenario is not None:
            s = self._scenario
            entities.append(foxglove.waypoints_entity(
                "waypoints", t_ns, [w.position for w in s.waypoints],
                labels=[w.id for w in s.waypoints]))
        if entities:
            self._rec.write(TOPIC_SCENE, t_ns, foxglove.scene_update(entities))

    def _horizon(self, uav_id: str, res: StepResult, t_ns: int) -> None:
        if np.all(np.isfinite(res.positions)):
            self._rec.write(TOPIC_HORIZON, t_ns, foxglove.scene_update(
                [foxglove.horizon_entity(f"horizon/{uav_id}", t_ns, res.positions)]))


def _ns(t_s: float) -> int:
    return round(t_s * 1e9)


def _xyz(p: Sequence[float]) -> list[float]:
    return [p[0], p[1], p[2] if len(p) > 2 else 0.0]
