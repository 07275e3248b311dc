"""The operator's mode changes from a second source: an `--operator-events` script applied by
`skein sim` (a real process, flown by real MAVSDK) and a ground-station MAVLink link driven
by `replay.sim.gcs.GroundStation` (real UDP sockets)."""

from __future__ import annotations

import asyncio
import json
import math
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from agent.cli.main import main as skein
from agent.vehicle import MavsdkVehicle, SpeedLimits, VehicleTelemetry
from planner.fields import ScenarioError
from replay.sim.autopilot import CommandResult, Mode
from replay.sim.fleet import SimSpecError, VehicleRunner, VehicleSpec, start_vehicles
from replay.sim.gcs import GroundStation
from replay.sim.operator import (
    OperatorEvent,
    OperatorMode,
    OperatorScript,
    load_operator_events,
    parse_operator_events,
)
from replay.sim.stats import read_stats
from tests.test_vehicle_adapter import free_udp_port
from tests.test_vehicle_sim import REPO

SCENARIO = """\
dimensions: 2
cruise_altitude_m: 3.0
vehicles:
  - {id: uav1, start: [0, 0], v_max: 5.0, a_max: 3.0, endurance: 600}
waypoints:
  - {id: wp1, position: [50, 0]}
"""


# ---- the script --------------------------------------------------------------------


def test_events_are_read_in_time_order_and_handed_out_once(tmp_path: Path) -> None:
    path = tmp_path / "ev.yaml"
    path.write_text("- {at_s: 20, uav: u2, mode: rtl}\n- {at_s: 5.5, uav: u1, mode: hold}\n"
                    "- {at_s: 20, uav: u1, mode: position}\n")
    events = load_operator_events(path, {"u1", "u2"})
    assert events == (OperatorEvent(5.5, "u1", OperatorMode.HOLD),
                      OperatorEvent(20.0, "u2", OperatorMode.RTL),
                      OperatorEvent(20.0, "u1", OperatorMode.POSITION))
    script = OperatorScript(events)
    assert script.due(5.0) == [] and script.due(5.5) == [events[0]]
    assert script.due(100.0) == list(events[1:]) and script.due(200.0) == [] and not len(script)
    assert [m.autopilot_mode for m in OperatorMode] == [Mode.LOITER, Mode.POSCTL, Mode.RTL,
                                                       Mode.LAND]
    json_path = tmp_path / "ev.json"
    json_path.write_text(json.dumps([{"at_s": 1, "uav": "u1", "mode": "land"}]))
    assert load_operator_events(json_path, {"u1"})[0].mode is OperatorMode.LAND


@pytest.mark.parametrize(("data", "message"), [
    ({"at_s": 1}, "ev: must be a list"),
    ([{"at_s": 1, "uav": "u1"}], "ev[0].mode: missing required field"),
    ([{"at_s": 1, "uav": "u1", "mode": "manual"}],
     "ev[0].mode: must be one of hold|position|rtl|land, got 'manual'"),
    ([{"at_s": -1, "uav": "u1", "mode": "hold"}], "ev[0].at_s: must be >= 0"),
    ([{"at_s": math.nan, "uav": "u1", "mode": "hold"}], "ev[0].at_s: must be finite"),
    ([{"at_s": 1, "uav": "u9", "mode": "hold"}], "ev[0].uav: no UAV 'u9' in the scenario"),
    ([{"at_s": 1, "uav": "u1", "mode": "hold", "when": 3}], "ev[0].when: unknown field"),
])
def test_a_wrong_event_is_one_error_naming_its_field(data: object, message: str) -> None:
    with pytest.raises(ScenarioError) as err:
        parse_operator_events(data, {"u1"}, source="ev")
    assert message in str(err.value) and "\n" not in str(err.value)


def test_a_bad_operator_events_file_or_gcs_port_is_one_line_exit_2(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    scenario = tmp_path / "s.yaml"
    scenario.write_text(SCENARIO)
    events = tmp_path / "ev.yaml"
    events.write_text("- {at_s: 3, uav: uav1, mode: loiter}\n")
    assert skein(["sim", str(scenario), "--operator-events", str(events)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and f"{events}[0].mode: must be one of" in err
    assert skein(["sim", str(scenario), "--base-port", "15000", "--gcs-base-port",
                  "15000"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "--gcs-base-port: ports 15000..15000 overlap" in err
    with pytest.raises(SimSpecError, match="unknown UAV 'u9'"):
        VehicleRunner({}, clock=None,  # type: ignore[arg-type]  # never reached
                      operator_events=[OperatorEvent(1.0, "u9", OperatorMode.HOLD)])


# ---- flying in offboard, the operator takes over -----------------------------------


async def _stream_until(vehicle: MavsdkVehicle, velocity_enu: tuple[float, float, float],
                        done: object, timeout_s: float) -> VehicleTelemetry:
    """Stream `velocity_enu` at 20 Hz (as an agent would) until `done(telemetry)`."""
    assert callable(done)
    loop = asyncio.get_running_loop()
    deadline = loop.time() + timeout_s
    while not done(vehicle.telemetry):
        if loop.time() > deadline:
            raise AssertionError(f"not reached in {timeout_s} s: {vehicle.telemetry}")
        await vehicle.set_velocity_enu(velocity_enu)
        await asyncio.sleep(0.05)
    return vehicle.telemetry


async def _fly_east_in_offboard(vehicle: MavsdkVehicle) -> None:
    await vehicle.wait_for(lambda t: t.connected and t.armed is False, 10.0, "link")
    await vehicle.arm()
    await vehicle.takeoff()
    await vehicle.start_offboard()
    await _stream_until(vehicle, (2.0, 0.0, 0.0),
                        lambda t: t.flight_mode == "OFFBOARD" and t.velocity_enu_m_s is not None
                        and t.velocity_enu_m_s[0] > 1.9, 10.0)


async def _setpoints_are_not_flown(vehicle: MavsdkVehicle, mode: str) -> None:
    """Keep streaming 2 m/s east for 1 s wall: the vehicle stays in `mode` and stops."""
    for _ in range(20):
        await vehicle.set_velocity_enu((2.0, 0.0, 0.0))
        await asyncio.sleep(0.05)
    t = vehicle.telemetry
    assert t.flight_mode == mode
    assert t.velocity_enu_m_s is not None and math.hypot(*t.velocity_enu_m_s) < 0.2
    # (MAVSDK's own `offboard.is_active()` says True again once setpoints are sent: only the
    # reported flight mode tells who is in command.)


@pytest.mark.integration
@pytest.mark.slow
def test_an_operator_event_takes_a_vehicle_out_of_offboard(tmp_path: Path) -> None:
    """`skein sim --operator-events` as a process, time scale 4; the event at 48 s sim
    (12 s wall) finds the vehicle flying east in offboard (reached about 6 s after the start
    on an idle machine; about 20 s in all)."""
    scenario = tmp_path / "s.yaml"
    scenario.write_text(SCENARIO)
    events = tmp_path / "ev.yaml"
    events.write_text("- {at_s: 48, uav: uav1, mode: hold}\n")
    stats_path = tmp_path / "stats.json"
    port = free_udp_port()
    proc = subprocess.Popen(
        [sys.executable, "-m", "agent.cli.main", "sim", str(scenario), "--base-port", str(port),
         "--time-scale", "4", "--operator-events", str(events), "--battery", "uav1=0.8",
         "--stats", str(stats_path)],
        cwd=REPO, env={**os.environ, "PYTHONPATH": str(REPO)}, stdout=subprocess.PIPE,
        stderr=subprocess.PIPE, text=True)

    async def main() -> float:
        async with MavsdkVehicle(f"udpin://127.0.0.1:{port}", SpeedLimits(3.0),
                                 connect_timeout_s=15.0) as vehicle:
            await _fly_east_in_offboard(vehicle)
            t = await _stream_until(vehicle, (2.0, 0.0, 0.0),
                                    lambda t: t.flight_mode != "OFFBOARD", 30.0)
            assert t.flight_mode == "HOLD"
            await _setpoints_are_not_flown(vehicle, "HOLD")
            assert vehicle.telemetry.battery_remaining is not None
            return vehicle.telemetry.battery_remaining

    try:
        remaining = asyncio.run(main())
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 0, err
    assert "uav1: operator mode hold at 48 s (was OFFBOARD)" in out
    stats = read_stats(stats_path)["uav1"]
    assert stats.operator_mode_changes == 1 and stats.failsafe_count == 0
    assert stats.setpoints_ignored >= 20  # streamed on, not flown
    assert 0.5 < stats.battery_remaining <= remaining + 0.01 < 0.8


@pytest.mark.integration
@pytest.mark.slow
def test_a_ground_station_switches_modes_over_its_own_link() -> None:
    """Real UDP: MAVSDK flies in offboard on the first link; a `GroundStation` (system 255)
    on the second picks Hold, then Position, then (after the companion's offboard again and
    its RTL) Return and Land (about 7 s)."""
    spec = VehicleSpec("uav0", free_udp_port(), (0.0, 0.0, 0.0), 5.0, 3.0,
                       params={"MIS_TAKEOFF_ALT": 3.0}, gcs_port=free_udp_port())
    assert spec.gcs_port is not None

    async def main() -> None:
        with GroundStation(spec.gcs_port) as gcs, \
                start_vehicles([spec], time_scale=4.0) as running:
            sim = running.vehicles["uav0"]
            assert gcs.wait_heartbeat() == 1 and gcs.mode() is Mode.LOITER
            async with MavsdkVehicle(spec.mavsdk_url, SpeedLimits(3.0)) as vehicle:
                await _fly_east_in_offboard(vehicle)
                gcs.system_id = 77  # not a commander: refused, as on the first link
                assert await asyncio.to_thread(gcs.set_mode, OperatorMode.HOLD) \
                    is CommandResult.DENIED
                gcs.system_id = 255
                assert sim.snapshot().mode is Mode.OFFBOARD
                assert await asyncio.to_thread(gcs.set_mode, OperatorMode.HOLD) \
                    is CommandResult.ACCEPTED
                assert sim.snapshot().mode is Mode.LOITER  # out of offboard at once
                await _setpoints_are_not_flown(vehicle, "HOLD")
                assert await asyncio.to_thread(gcs.set_mode, OperatorMode.POSITION) \
                    is CommandResult.ACCEPTED
                await vehicle.wait_for(lambda t: t.flight_mode == "POSCTL", 3.0, "POSCTL")
                await _setpoints_are_not_flown(vehicle, "POSCTL")
                # Offboard requested again by the companion: accepted, setpoints flown again
                # (15 m east: the return home takes a few seconds of sim time).
                await vehicle.start_offboard((3.0, 0.0, 0.0))
                await _stream_until(vehicle, (3.0, 0.0, 0.0),
                                    lambda t: t.position_enu_m is not None
                                    and t.position_enu_m[0] > 15.0, 10.0)
                await vehicle.return_to_launch()
                await vehicle.wait_for(lambda t: t.flight_mode == "RETURN_TO_LAUNCH", 3.0,
                                       "RTL by the companion")
                assert await asyncio.to_thread(gcs.set_mode, OperatorMode.RTL) \
                    is CommandResult.ACCEPTED
                assert await asyncio.to_thread(gcs.set_mode, OperatorMode.LAND) \
                    is CommandResult.ACCEPTED
                await vehicle.wait_for(lambda t: t.flight_mode == "LAND", 3.0, "LAND")
                for _ in range(3):  # the GCS link's heartbeats show it
                    if gcs.mode() is Mode.LAND:
                        break
                    await asyncio.to_thread(gcs.wait_for, "HEARTBEAT", 2.0)
                assert gcs.mode() is Mode.LAND
            stats = running.stop()["uav0"]
        # Hold, Position, Return, Land; the companion's RTL is not the operator's.
        assert stats.operator_mode_changes == 4
        assert stats.foreign_commands == {77: 1}

    asyncio.run(main())
