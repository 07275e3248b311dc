"""The live scene over real parts: a real zenoh session publishes real messages, the
monitor's ground view serves them through foxglove-sdk's WebSocket server on loopback,
and a WebSocket client speaking the Foxglove protocol subscribes to every advertised
channel and receives the vehicles where they are; the same frames written to MCAP
validate against the same schemas. Also the scene alone: learnt without a scenario,
LocationFix from the geodetic origin, hostile obstacles dropped and counted."""

from __future__ import annotations

import asyncio
import json
import struct
import time
from pathlib import Path
from typing import Any

import jsonschema
import pytest
import websockets
from mcap.reader import make_reader

from agent.cli.monitor_view import GroundView
from comms.config import free_local_port, loopback_config
from comms.messages import (
    AgentMode,
    AssignedWaypoint,
    Assignment,
    BoxGeometry,
    Command,
    HalfSpace,
    ObstacleDiscovered,
    PlannedHorizon,
    PlanStatus,
    PolytopeGeometry,
    UavState,
)
from comms.session import SwarmSession
from planner.geo import enu_to_geodetic
from planner.scenario import Scenario, load_scenario
from replay import foxglove as fx
from replay import live_scene as ls
from replay import solve_log
from replay.foxglove_live import SUBPROTOCOL, SceneRecording, SceneServer
from replay.live_scene import LiveScene

SWARM = "fx"
ORIGIN = {"latitude_deg": 47.0, "longitude_deg": 8.0, "altitude_m": 400.0}
POSITIONS = {"uav1": (10.0, 5.0), "uav2": (-20.0, 30.0)}


def scenario_file(tmp_path: Path) -> Path:
    path = tmp_path / "mission.yaml"
    path.write_text(json.dumps({
        "name": "live", "dimensions": 2, "safety_margin": 1.0, "sensor_range": 20.0,
        "origin": ORIGIN,
        "vehicles": [{"id": u, "start": list(p), "v_max": 5.0, "a_max": 2.5}
                     for u, p in POSITIONS.items()],
        "waypoints": [{"id": "w1", "position": [40, 0]}, {"id": "w2", "position": [0, 40]}],
        "obstacles": [{"id": "rock", "min": [20, 15], "max": [25, 20]},
                      {"id": "wall", "min": [50, -5], "max": [52, 5], "known": False}],
    }))
    return path


def state(uav: str, pos: tuple[float, ...], mode: AgentMode = AgentMode.FLYING,
          visited: tuple[str, ...] = ()) -> UavState:
    return UavState(uav_id=uav, stamp_ns=time.time_ns(), mission_epoch=1, mode=mode,
                    position_enu_m=pos, velocity_enu_m_s=(0.0, 2.0, 0.0)[:len(pos)],
                    next_waypoint_index=0,
                    next_waypoint_id="w1", visited_waypoint_ids=visited)


def horizon(uav: str, start: tuple[float, float]) -> PlannedHorizon:
    return PlannedHorizon.from_arrays(
        positions_enu_m=[[start[0], start[1] + k] for k in range(4)],
        velocities_enu_m_s=[[0.0, 2.0]] * 4, uav_id=uav, stamp_ns=time.time_ns(),
        mission_epoch=1, plan_step=3, dt_s=0.5, status=PlanStatus.OPTIMAL)


def wall_report() -> ObstacleDiscovered:
    return ObstacleDiscovered(reporter_id="uav1", obstacle_id="wall", obstacle_map_version=0,
                              stamp_ns=1, geometry=BoxGeometry(min_enu_m=(49.0, -6.0),
                                                               max_enu_m=(53.0, 6.0)))


async def foxglove_client(url: str, want: Any, timeout_s: float
                          ) -> tuple[dict[int, dict[str, Any]], list[tuple[str, Any]]]:
    """Connect, subscribe to every channel as it is advertised, collect (topic, payload)
    until `want(received)` holds. Returns the advertised channels and what came."""
    channels: dict[int, dict[str, Any]] = {}
    by_subscription: dict[int, int] = {}
    received: list[tuple[str, Any]] = []
    async with websockets.connect(url, subprotocols=[websockets.Subprotocol(SUBPROTOCOL)],
                                  max_size=None) as ws:
        assert ws.subprotocol == SUBPROTOCOL
        deadline = time.monotonic() + timeout_s
        while not want(received):
            assert time.monotonic() < deadline, f"only got {sorted({t for t, _ in received})}"
            frame = await asyncio.wait_for(ws.recv(), deadline - time.monotonic())
            if isinstance(frame, str):
                op = json.loads(frame)
                if op["op"] == "advertise":
                    subs = []
                    for ch in op["channels"]:
                        channels[ch["id"]] = ch
                        sub_id = len(by_subscription) + 1
                        by_subscription[sub_id] = ch["id"]
                        subs.append({"id": sub_id, "channelId": ch["id"]})
                    await ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
                continue
            opcode, sub_id, _log_time = struct.unpack_from("<BIQ", frame, 0)
            assert opcode == 1  # message data
            channel = channels[by_subscription[sub_id]]
            received.append((channel["topic"], json.loads(frame[13:])))
    return channels, received


def latest(received: list[tuple[str, Any]], topic: str) -> list[Any]:
    return [p for t, p in received if t == topic]


def positions_in_tf(received: list[tuple[str, Any]]) -> dict[str, tuple[float, float]]:
    out = {}
    for payload in latest(received, ls.TOPIC_TF):
        t = payload["translation"]
        out[payload["child_frame_id"]] = (t["x"], t["y"])
    return out


@pytest.mark.integration
def test_a_foxglove_client_receives_the_vehicles_over_the_live_server(tmp_path: Path) -> None:
    scenario = load_scenario(scenario_file(tmp_path))
    record = tmp_path / "scene.mcap"

    async def body() -> tuple[dict[int, dict[str, Any]], list[tuple[str, Any]]]:
        port = free_local_port()
        hub = SwarmSession.open(loopback_config(port, hub=True), SWARM)
        uavs = SwarmSession.open(loopback_config(port, hub=False), SWARM)
        server = SceneServer(port=0)
        view = GroundView(hub, scenario, sinks=[server, SceneRecording(record)])
        try:
            assert await uavs.wait_for_peers(1)
            view.start()
            assert await uavs.wait_for_subscribers(hub.keys.uav_state("uav1"))

            async def fly() -> None:
                k = 0
                while True:
                    for u, (x, y) in POSITIONS.items():
                        uavs.publish(state(u, (x, y + 0.01 * k),
                                           AgentMode.PAUSED if u == "uav2" else AgentMode.FLYING,
                                           visited=("w1",) if u == "uav1" else ()))
                        uavs.publish(horizon(u, (x, y)))
                    uavs.publish(wall_report())
                    uavs.put_raw(hub.keys.uav_state("uav1"), b'{"schema": "lies"')  # dropped
                    view.publish_scene()
                    k += 1
                    await asyncio.sleep(0.1)

            flying = asyncio.create_task(fly())

            def want(received: list[tuple[str, Any]]) -> bool:
                topics = {t for t, _ in received}
                scenes = latest(received, ls.TOPIC_SCENE)
                return (len(positions_in_tf(received)) == 2
                        and {ls.TOPIC_VEHICLES, ls.TOPIC_HORIZON, ls.TOPIC_FLEET,
                             ls.TOPIC_FIX_PREFIX + "uav1", ls.TOPIC_FIX_PREFIX + "uav2"} <= topics
                        and any(e["id"] == "discovered" for s in scenes for e in s["entities"]))

            try:
                result = await foxglove_client(server.url, want, timeout_s=15.0)
            finally:
                flying.cancel()
                await asyncio.gather(flying, return_exceptions=True)
            assert view.dropped >= 1 and view.handler_errors == 0 and view.sink_errors == 0
            return result
        finally:
            view.close()
            uavs.close()
            hub.close()

    channels, received = asyncio.run(body())
    # the vehicles are where the UAVs said they were (frame uav/<id> in map)
    tf = positions_in_tf(received)
    for u, (x, y) in POSITIONS.items():
        assert tf[fx.vehicle_frame_id(u)][0] == pytest.approx(x)
        assert tf[fx.vehicle_frame_id(u)][1] == pytest.approx(y, abs=5.0)
    # every payload validates against the schema its channel advertised, named as Foxglove's
    by_topic = {ch["topic"]: ch for ch in channels.values()}
    assert by_topic[ls.TOPIC_TF]["schemaName"] == "foxglove.FrameTransform"
    assert by_topic[ls.TOPIC_SCENE]["schemaName"] == "foxglove.SceneUpdate"
    assert all(ch["encoding"] == "json" and ch["schemaEncoding"] == "jsonschema"
               for ch in channels.values())
    validators = {t: jsonschema.Draft202012Validator(json.loads(ch["schema"]))
                  for t, ch in by_topic.items()}
    for topic, payload in received:
        validators[topic].validate(payload)
    # the same topics as the agents' recordings, where they overlap
    assert (ls.TOPIC_TF, ls.TOPIC_HORIZON, ls.TOPIC_SCENE) == \
        (solve_log.TOPIC_TF, solve_log.TOPIC_HORIZON, solve_log.TOPIC_SCENE)
    # the table: modes, the paused UAV
    fleet = latest(received, ls.TOPIC_FLEET)[-1]
    assert {r["uav_id"]: r["mode"] for r in fleet["uavs"]} == {"uav1": "flying", "uav2": "paused"}
    assert fleet["visited"] == 1 and fleet["waypoints"] == 2
    # waypoints greyed once visited; scenario obstacle and the discovered wall
    scene = latest(received, ls.TOPIC_SCENE)[-1]
    entities = {e["id"]: e for e in scene["entities"]}
    colors = [s["color"] for s in entities["waypoints"]["spheres"]]
    assert colors[0] != colors[1]
    assert len(entities["obstacles"]["cubes"]) == 1  # rock; the wall only once discovered
    assert entities["discovered"]["cubes"][0]["size"]["x"] == pytest.approx(2.0)  # scenario's
    # LocationFix: the ENU position through pymap3d at the origin, 2D at the cruise altitude
    fix = latest(received, ls.TOPIC_FIX_PREFIX + "uav1")[-1]
    geo = enu_to_geodetic((10.0, 5.0, scenario.cruise_altitude_m), scenario.origin)  # type: ignore[arg-type]
    assert fix["latitude"] == pytest.approx(geo.latitude_deg, abs=1e-6)
    assert fix["longitude"] == pytest.approx(geo.longitude_deg, abs=1e-9)
    # the same frames in the MCAP file, under the same schema names, validating
    with record.open("rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None
        names = {ch.topic: summary.schemas[ch.schema_id].name
                 for ch in summary.channels.values()}
        assert names[ls.TOPIC_TF] == "foxglove.FrameTransform"
        assert names[ls.TOPIC_FIX_PREFIX + "uav2"] == "foxglove.LocationFix"
        count = 0
        for schema, channel, message in reader.iter_messages():
            assert schema is not None
            jsonschema.validate(json.loads(message.data), json.loads(schema.data))
            count += 1
            assert channel.message_encoding == "json"
        assert count > 5


def test_scene_without_a_scenario_learns_from_the_messages() -> None:
    scene = LiveScene()
    waypoint = AssignedWaypoint(waypoint_id="p", position_enu_m=(5.0, 6.0))
    scene.on_message(Assignment(mission_epoch=2, leader_id="leader", uav_id="a",
                                command=Command.FLY, waypoints=(waypoint,),
                                obstacle_map_version=0, stamp_ns=0), 0.0)
    for k in range(5):
        scene.on_message(state("a", (float(k), 0.0, 10.0)), k * 1.0)
    frame = scene.frame(1_000_000_000)
    topics = ls.topics(frame)
    assert ls.TOPIC_TF in topics and ls.TOPIC_TRAILS in topics
    assert not any(t.startswith(ls.TOPIC_FIX_PREFIX) for t in topics)  # no origin
    trail = next(m for m in frame if m.topic == ls.TOPIC_TRAILS).payload
    assert len(trail["entities"][0]["lines"][0]["points"]) == 5
    scene_msg = next(m for m in frame if m.topic == ls.TOPIC_SCENE).payload
    assert scene_msg["entities"][0]["spheres"][0]["pose"]["position"]["x"] == 5.0
    assert scene.fleet(0)["epoch"] == 2
    assert [m.topic for m in scene.frame(0, full=False)] == [ls.TOPIC_TF, ls.TOPIC_VEHICLES]
    validators = {n: jsonschema.Draft202012Validator(json.loads(ls.schema_bytes(n)))
                  for n in (*fx.SCHEMA_NAMES, ls.FLEET_SCHEMA_NAME)}
    for m in frame:
        validators[m.schema_name].validate(m.payload)


def test_scene_drops_and_counts_what_it_cannot_draw(tmp_path: Path) -> None:
    scenario: Scenario = load_scenario(scenario_file(tmp_path))
    scene = LiveScene(scenario)
    # a 3D box in a 2D mission, an unbounded polytope (open towards -y)
    scene.on_message(ObstacleDiscovered(reporter_id="uav1", obstacle_id="x",
                                        obstacle_map_version=0, stamp_ns=1,
                                        geometry=BoxGeometry(min_enu_m=(0.0, 0.0, 0.0),
                                                             max_enu_m=(1.0, 1.0, 1.0))), 0.0)
    scene.on_message(ObstacleDiscovered(
        reporter_id="uav1", obstacle_id="y", obstacle_map_version=0, stamp_ns=1,
        geometry=PolytopeGeometry(halfspaces=tuple(
            HalfSpace(normal_enu=n, offset_m=1.0) for n in ((1.0, 0.0), (-1.0, 0.0), (0.0, 1.0))))),
        0.0)
    scene.on_message(state("stranger", (0.0, 0.0)), 0.0)  # not in the scenario's fleet
    assert scene.dropped == 2 and scene.discovered == {} and "stranger" not in scene.uavs
    # past MAX_UAVS, a learning scene refuses new UAVs
    learning = LiveScene()
    for k in range(ls.MAX_UAVS + 3):
        learning.on_message(state(f"u{k}", (0.0, 0.0)), 0.0)
    assert len(learning.uavs) == ls.MAX_UAVS and learning.dropped == 3


@pytest.mark.integration
def test_the_scene_server_refuses_a_port_in_use() -> None:
    first = SceneServer(port=0)
    try:
        from replay.foxglove_live import SceneServerError

        with pytest.raises(SceneServerError, match="cannot serve"):
            SceneServer(port=first.port)
    finally:
        first.close()


def test_the_layout_file_is_the_generated_one_and_shows_every_scene_topic(tmp_path: Path
                                                                        ) -> None:
    from replay.foxglove_layout import SCENE_TOPICS, layout_text

    repo = Path(__file__).resolve().parents[1]
    text = (repo / "examples" / "foxglove" / "skein.json").read_text()
    assert text == layout_text(), "regenerate: python -m replay.foxglove_layout"
    scene = LiveScene(load_scenario(scenario_file(tmp_path)))
    scene.on_message(state("uav1", (1.0, 2.0)), 0.0)
    scene.on_message(state("uav1", (1.0, 3.0)), 1.0)
    scene.on_message(horizon("uav1", (1.0, 3.0)), 1.0)
    updates = {m.topic for m in scene.frame(1) if m.schema_name == fx.SCENE_UPDATE}
    assert updates == set(SCENE_TOPICS)
    doc = json.loads(text)
    assert f'"topicPath": "{ls.TOPIC_FLEET}.uavs"' in json.dumps(doc)
    assert all(f'"{t}"' in text for t in SCENE_TOPICS) and '"followTf": "map"' in text


@pytest.mark.integration
def test_with_nobody_watching_only_full_frames_are_built(tmp_path: Path) -> None:
    session = SwarmSession.open(loopback_config(free_local_port(), hub=True), SWARM)
    server = SceneServer(port=0)
    view = GroundView(session, load_scenario(scenario_file(tmp_path)), sinks=[server])
    try:
        view.scene.on_message(state("uav1", (1.0, 2.0)), 0.0)
        assert not server.idle()  # no channel yet: the first frame advertises them
        assert view.publish_scene(1_000, full=None) > 0  # the first frame is a full one
        assert server.idle()
        assert view.publish_scene(2_000) == 0  # fast frame, no subscriber: not built
        assert view.publish_scene(3_000, full=True) > 0
        view.sinks.append(SceneRecording(tmp_path / "s.mcap"))
        assert view.publish_scene(4_000, full=False) > 0  # a recording always takes them
    finally:
        view.close()
        session.close()
