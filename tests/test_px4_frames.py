"""Frames and fences as on PX4: per-vehicle EKF origins in the simulator, the agent's map to
the scenario frame, its pre-arm refusals, and the fence uploaded through MAVSDK and held."""

from __future__ import annotations

import asyncio
import logging
import math
from dataclasses import replace

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink

from agent.agent_config import config_from_dict
from agent.frame_map import FrameMap, scenario_origin, start_error
from agent.geofence import fence_areas, footprint
from agent.uav_agent import UavAgent
from agent.vehicle import MavsdkVehicle, SpeedLimits, VehicleError
from comms.messages import AgentMode, AgentStatus
from planner.geo import (
    DEFAULT_ORIGIN,
    GeoPoint,
    enu_to_geodetic,
    geodetic_to_enu,
    ned_to_geodetic,
)
from planner.geometry import box
from planner.scenario import load_scenario
from replay.sim.autopilot import Mode
from replay.sim.fence import (
    CIRCLE_OUT,
    POLYGON_IN,
    POLYGON_OUT,
    FenceItem,
    FenceItemError,
    build_fence,
)
from replay.sim.fleet import SimSpecError, VehicleSpec, start_vehicles, vehicle_specs
from tests.agent_harness import eventually, flight, free_udp_port, run, write_scenario

ORIGIN = GeoPoint(47.3977, 8.5456, 488.0)


# ---- the frame map ------------------------------------------------------------------


def test_frame_map_through_the_two_origins() -> None:
    vehicle_origin = enu_to_geodetic((300.0, -400.0, 2.0), ORIGIN)  # 500 m away
    fm = FrameMap(vehicle_origin, ORIGIN)
    assert not fm.shared
    assert fm.offset_enu_m == pytest.approx((300.0, -400.0, 2.0), abs=1e-6)
    # The vehicle's origin is where the offset says; 100 m north of it, 100 m farther north.
    assert fm.position_to_scenario((0.0, 0.0, 0.0)) == pytest.approx((300, -400, 2), abs=1e-6)
    e, n, u = fm.position_to_scenario((100.0, 0.0, -10.0))
    assert (e, n) == pytest.approx((300.0, -300.0), abs=0.02)  # d/R: 8e-5 rad
    assert u == pytest.approx(12.0, abs=0.02)
    for ned in [(0.0, 0.0, 0.0), (123.4, -56.7, -8.9), (-900.0, 700.0, -50.0)]:
        back = fm.position_to_local(fm.position_to_scenario(ned))
        assert back == pytest.approx(ned, abs=1e-6)
    # The exact map agrees with pymap3d through the geodetic point.
    geo = ned_to_geodetic((250.0, 80.0, -5.0), vehicle_origin)
    assert fm.position_to_scenario((250.0, 80.0, -5.0)) == pytest.approx(
        geodetic_to_enu(geo, ORIGIN), abs=1e-9)
    assert FrameMap.velocity_to_scenario((1.0, 2.0, -3.0)) == (2.0, 1.0, 3.0)


def test_one_shared_origin_is_the_plain_swap_bit_for_bit() -> None:
    fm = FrameMap(ORIGIN, ORIGIN)
    assert fm.shared
    assert fm.offset_enu_m == (0.0, 0.0, 0.0)
    assert fm.position_to_scenario((1.25, -3.5, -2.0)) == (-3.5, 1.25, 2.0)
    assert fm.position_to_local((-3.5, 1.25)) == (1.25, -3.5, 0.0)
    # The origin as MAVLink carries it (1e-7 deg, mm) is the same origin.
    sent = GeoPoint(round(ORIGIN.latitude_deg * 1e7) / 1e7 + 4e-8,
                    round(ORIGIN.longitude_deg * 1e7) / 1e7, 488.0004)
    assert FrameMap(sent, ORIGIN).shared
    assert not FrameMap(GeoPoint(ORIGIN.latitude_deg + 3e-7, ORIGIN.longitude_deg, 488.0),
                        ORIGIN).shared
    assert scenario_origin(None) == DEFAULT_ORIGIN and scenario_origin(ORIGIN) == ORIGIN


def test_start_error() -> None:
    assert start_error((3.0, 4.0, 0.0), (0.0, 0.0), 5.0) is None
    why = start_error((50.0, 0.0, 0.0), (0.0, 0.0), 5.0)
    assert why is not None and "50.0 m from its start" in why and "refusing to arm" in why
    assert start_error((math.nan, 0.0), (0.0, 0.0), 5.0) is not None


# ---- the fence, pure ------------------------------------------------------------------


def _items(command: int, corners_ned: list[tuple[float, float]],
           origin: GeoPoint = ORIGIN) -> list[FenceItem]:
    out = []
    for north, east in corners_ned:
        p = ned_to_geodetic((north, east, 0.0), origin)
        out.append(FenceItem(command, mavlink.MAV_FRAME_GLOBAL, float(len(corners_ned)), 0.0,
                             round(p.latitude_deg * 1e7), round(p.longitude_deg * 1e7), 0.0))
    return out


def test_fence_breach_inclusion_exclusion_and_circles() -> None:
    keep_in = _items(POLYGON_IN, [(-50, -50), (-50, 50), (50, 50), (50, -50)])
    keep_out = _items(POLYGON_OUT, [(10, -5), (10, 5), (20, 5), (20, -5)])
    centre = ned_to_geodetic((-30.0, 0.0, 0.0), ORIGIN)
    circle = FenceItem(CIRCLE_OUT, 0, 5.0, 0.0, round(centre.latitude_deg * 1e7),
                       round(centre.longitude_deg * 1e7), 0.0)
    fence = build_fence([*keep_in, *keep_out, circle], ORIGIN)
    assert fence.breach(0.0, 0.0) is None
    assert fence.breach(15.0, 0.0) == "inside an exclusion polygon"
    assert fence.breach(-30.0, 3.0) == "inside an exclusion circle"
    assert fence.breach(0.0, 60.0) == "outside the inclusion area"
    assert build_fence([], ORIGIN).breach(1e4, 1e4) is None


@pytest.mark.parametrize(("items", "code"), [
    (_items(POLYGON_OUT, [(0, 0), (0, 1)]), mavlink.MAV_MISSION_INVALID_PARAM1),
    (_items(POLYGON_OUT, [(0, 0), (0, 1), (1, 1)])[:2], mavlink.MAV_MISSION_INVALID_PARAM1),
    ([FenceItem(mavlink.MAV_CMD_NAV_WAYPOINT, 0, 0, 0, 0, 0, 0)], mavlink.MAV_MISSION_UNSUPPORTED),
    ([FenceItem(CIRCLE_OUT, 0, math.nan, 0, 0, 0, 0)], mavlink.MAV_MISSION_INVALID_PARAM1),
    ([FenceItem(CIRCLE_OUT, 0, 5.0, 0, 95 * 10**7, 0, 0)], mavlink.MAV_MISSION_INVALID_PARAM5_X),
])
def test_malformed_fence_items_are_refused(items: list[FenceItem], code: int) -> None:
    with pytest.raises(FenceItemError) as err:
        build_fence(items, ORIGIN)
    assert err.value.code == code


def test_the_scenario_fence(tmp_path) -> None:
    scenario = load_scenario(write_scenario(tmp_path))
    areas = fence_areas(scenario)
    assert [(a.inclusion, a.name) for a in areas] == [(False, "box1")]  # "hidden" is unknown
    assert sorted(areas[0].vertices_enu_m) == [(8, -4), (8, 5), (12, -4), (12, 5)]
    with_keep_in = replace(scenario, keep_in=box([-10.0, -10.0], [60.0, 50.0]))
    areas = fence_areas(with_keep_in)
    assert areas[0].inclusion and areas[0].name == "keep_in"
    assert len(footprint(box([0.0, 0.0, 0.0], [1.0, 2.0, 3.0]))) == 4
    corners = areas[0].geodetic(ORIGIN)
    assert geodetic_to_enu(GeoPoint(*corners[0], ORIGIN.altitude_m), ORIGIN)[:2] == \
        pytest.approx(areas[0].vertices_enu_m[0], abs=1e-6)


# ---- the simulator's origins ------------------------------------------------------------


def test_vehicle_specs_origins(tmp_path) -> None:
    scenario = load_scenario(write_scenario(tmp_path))  # uav2 starts at (0, 40)
    own = {s.uav_id: s for s in vehicle_specs(scenario, 20000, 3.0)}
    assert own["uav2"].start_ned_m == (0.0, 0.0, 0.0)
    assert own["uav2"].origin is not None
    assert geodetic_to_enu(own["uav2"].origin, DEFAULT_ORIGIN) == pytest.approx(
        (0.0, 40.0, 0.0), abs=1e-6)
    shared = {s.uav_id: s for s in vehicle_specs(scenario, 20000, 3.0, shared_origin=True)}
    assert shared["uav2"].start_ned_m == (40.0, 0.0, 0.0)
    assert shared["uav2"].origin == DEFAULT_ORIGIN
    away = enu_to_geodetic((300.0, 300.0, 0.0), DEFAULT_ORIGIN)
    moved = {s.uav_id: s for s in vehicle_specs(scenario, 20000, 3.0, origins={"uav2": away})}
    assert moved["uav2"].origin == away  # it stands at its start, seen from 300 m away
    assert moved["uav2"].start_ned_m == pytest.approx((-260.0, -300.0, 0.0), abs=0.05)
    with pytest.raises(SimSpecError, match="no UAV 'uav9'"):
        vehicle_specs(scenario, 20000, 3.0, homes={"uav9": away})
    with pytest.raises(SimSpecError, match="shared-origin"):
        vehicle_specs(scenario, 20000, 3.0, shared_origin=True, homes={"uav2": away})


# ---- over MAVSDK ----------------------------------------------------------------------

V_MAX, A_MAX = 4.0, 2.0


def _spec(port: int, **kw: object) -> VehicleSpec:
    return VehicleSpec("uav1", port, (0.0, 0.0, 0.0), V_MAX, A_MAX,
                       params={"MIS_TAKEOFF_ALT": 3.0}, origin=ORIGIN, **kw)  # type: ignore[arg-type]


def _corners(north: tuple[float, float], east: tuple[float, float]) -> list[tuple[float, float]]:
    out = []
    for n, e in [(north[0], east[0]), (north[0], east[1]), (north[1], east[1]),
                 (north[1], east[0])]:
        p = ned_to_geodetic((n, e, 0.0), ORIGIN)
        out.append((p.latitude_deg, p.longitude_deg))
    return out


@pytest.mark.integration
def test_origin_home_and_fence_over_mavsdk_and_a_breach_holds() -> None:
    """GPS_GLOBAL_ORIGIN and HOME_POSITION as MAVSDK reads them; a fence uploaded with
    MAVSDK's geofence plugin lands in the simulator item for item; flying north into an
    exclusion zone, the vehicle holds (GF_ACTION hold) within its braking distance."""
    keep_in = _corners((-100.0, 100.0), (-100.0, 100.0))
    keep_out = _corners((12.0, 30.0), (-10.0, 10.0))

    async def body() -> None:
        port = free_udp_port()
        with start_vehicles([_spec(port)], time_scale=4.0) as running:
            sim = running.vehicles["uav1"]
            async with MavsdkVehicle(f"udpin://127.0.0.1:{port}", SpeedLimits(V_MAX)) as v:
                origin = await v.read_global_origin(5.0)
                assert origin is not None
                assert origin.latitude_deg == pytest.approx(ORIGIN.latitude_deg, abs=1e-7)
                assert origin.longitude_deg == pytest.approx(ORIGIN.longitude_deg, abs=1e-7)
                assert origin.altitude_m == pytest.approx(ORIGIN.altitude_m, abs=1e-3)
                tel = v._require(v._telemetry_plugin)
                home = await tel.home()
                assert home.latitude_deg == pytest.approx(ORIGIN.latitude_deg, abs=1e-7)
                assert home.absolute_altitude_m == pytest.approx(ORIGIN.altitude_m, abs=1e-3)

                # Standing inside an exclusion zone: arming is denied, as PX4's pre-arm check.
                await v.upload_fence([(False, _corners((-5.0, 5.0), (-5.0, 5.0)))])
                with pytest.raises(VehicleError, match="arm failed"):
                    await v.arm()
                await v.upload_fence([(True, keep_in), (False, keep_out)])
                items = sim.fence_service.fence.items
                assert [i.command for i in items] == [POLYGON_IN] * 4 + [POLYGON_OUT] * 4
                assert [(i.x, i.y) for i in items] == [
                    (round(lat * 1e7), round(lon * 1e7)) for lat, lon in keep_in + keep_out]
                assert all(i.param1 == 4 for i in items)
                fence = sim.fence_service.fence
                assert fence.breach(20.0, 0.0) is not None and fence.breach(0.0, 0.0) is None

                await v.arm()
                await v.takeoff(altitude_m=3.0)
                await v.start_offboard((0.0, 0.0, 0.0))
                await v.set_velocity_enu((0.0, 3.0, 0.0))  # north, into the exclusion zone
                await eventually(lambda: sim.snapshot().mode is Mode.LOITER, 20.0,
                                 "held at the fence")
                await eventually(lambda: math.hypot(*sim.snapshot().velocity_ned_m_s) < 0.05,
                                 10.0, "stopped")
                north = sim.snapshot().position_ned_m[0]
                assert 12.0 <= north <= 12.0 + 3.0 ** 2 / (2 * A_MAX) + 0.5
                assert sim.stats.fence_breaches == 1
                await v.wait_for(lambda t: t.flight_mode == "HOLD", 5.0, "HOLD reported")
                await asyncio.sleep(1.0)  # it stays held, setpoints or not
                assert sim.snapshot().mode is Mode.LOITER
                await v.upload_fence([])
                assert sim.fence_service.fence.empty

    run(body, 90.0)


@pytest.mark.integration
def test_a_vehicle_without_global_origin_says_so_fast() -> None:
    async def body() -> None:
        port = free_udp_port()
        with start_vehicles([_spec(port, publish_origin=False)], time_scale=4.0):
            async with MavsdkVehicle(f"udpin://127.0.0.1:{port}", SpeedLimits(V_MAX)) as v:
                t0 = asyncio.get_running_loop().time()
                assert await v.read_global_origin(5.0) is None
                assert asyncio.get_running_loop().time() - t0 < 5.0

    run(body, 60.0)


# ---- the agent's refusals -------------------------------------------------------------


def _refusal(tmp_path, caplog, change, expected: str) -> None:
    async def body() -> None:
        async with flight(tmp_path, vehicle=change, wait_holding=False) as f:
            await eventually(lambda: f.agent.core.refused or bool(f.task and f.task.done()),
                             30.0, "the agent refuses")
            assert f.agent.core.refused
            assert f.agent.mode is AgentMode.IDLE and expected in f.agent.core.detail
            await eventually(lambda: any(isinstance(m, AgentStatus) and expected in m.detail
                                         for m in f.messages("status")), 5.0, "status says so")
            assert not f.sim.snapshot().armed
            assert f.sim.stats.commands.get(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0) == 0

    with caplog.at_level(logging.ERROR, logger="agent.uav_agent"):
        run(body, 60.0)
    lines = [r.getMessage() for r in caplog.records if expected in r.getMessage()]
    assert len(lines) == 1, caplog.text


@pytest.mark.integration
def test_an_agent_50_m_from_its_start_refuses_to_arm(tmp_path, caplog) -> None:
    def fifty_m_east(spec: VehicleSpec) -> VehicleSpec:
        assert spec.origin is not None  # its home: where uav1 stands
        return replace(spec, origin=enu_to_geodetic((50.0, 0.0, 0.0), spec.origin))

    _refusal(tmp_path, caplog, fifty_m_east, "50.0 m from its start")


@pytest.mark.integration
def test_an_agent_without_global_origin_refuses(tmp_path, caplog) -> None:
    _refusal(tmp_path, caplog, lambda s: replace(s, publish_origin=False), "no global origin")


# ---- the command line -----------------------------------------------------------------


@pytest.mark.parametrize(("flag", "value", "expected"), [
    ("--home", "uav1=95,8.5,400", "--home uav1: latitude must be in [-90, 90], got 95"),
    ("--home", "uav1=47.4,8.5", "--home: must be UAV=LAT,LON,ALT, got 'uav1=47.4,8.5'"),
    ("--origin", "uav1=a,b,c", "--origin uav1: must be numbers, got 'a,b,c'"),
    ("--home", "uav9=47.4,8.5,400", "no UAV 'uav9' in the scenario"),
])
def test_bad_origin_flags_are_one_line_exit_2(tmp_path, capsys, flag: str, value: str,
                                             expected: str) -> None:
    from agent.cli.main import main

    scenario = write_scenario(tmp_path)
    assert main(["sim", str(scenario), "--base-port", "20000", flag, value]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and expected in err, err


def test_no_state_goes_out_before_the_frames_are_aligned(tmp_path) -> None:
    """uav2 starts at (0, 40) with its EKF origin at its home, so its local position there
    is (0, 0): every state it publishes or records is in the scenario frame, from the
    first one on (none is sent while its frame is still the local one)."""

    async def body() -> None:
        async with flight(tmp_path, uav_id="uav2") as f:
            await asyncio.sleep(0.5)
            states = [m for _, m in f.received.get("state", [])]
            assert states, "no state heard"
            start = np.array(f.scenario.vehicles[1].start)
            far = [s.position_enu_m for s in states
                   if np.linalg.norm(np.array(s.position_enu_m[:2]) - start) > 2.0]
            assert far == []

    run(body)


def test_a_2d_take_off_climbs_to_the_scenario_cruise_altitude(tmp_path) -> None:
    """`cruise_altitude_m` is the one 2D take-off altitude: the simulator's MIS_TAKEOFF_ALT
    and the agent's take-off (unless its config sets `takeoff_altitude_m`)."""
    text = write_scenario(tmp_path).read_text().replace("cruise_altitude_m: 3.0",
                                                        "cruise_altitude_m: 7.5")
    (tmp_path / "cruise.yaml").write_text(text)
    scenario = load_scenario(tmp_path / "cruise.yaml")
    assert scenario.cruise_altitude_m == 7.5
    assert {s.params["MIS_TAKEOFF_ALT"] for s in vehicle_specs(scenario, 20000)} == {7.5}
    assert {s.params["MIS_TAKEOFF_ALT"] for s in vehicle_specs(scenario, 20000, 2.0)} == {2.0}
    base = {"uav_id": "uav1", "scenario": "cruise.yaml", "mavlink_url": "udpin://127.0.0.1:1",
            "zenoh": {"mode": "peer"}, "swarm": "s"}
    agent = UavAgent(config_from_dict(base, base_dir=tmp_path), scenario)
    assert agent._takeoff_altitude_m() == 7.5
    agent = UavAgent(config_from_dict({**base, "takeoff_altitude_m": 4.0}, base_dir=tmp_path),
                     scenario)
    assert agent._takeoff_altitude_m() == 4.0
