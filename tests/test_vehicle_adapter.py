"""The MAVSDK adapter: limits, and real MAVSDK over real UDP to the simulated vehicle."""

from __future__ import annotations

import asyncio
import math
import socket
import threading

import pytest

from agent.vehicle import (
    MavsdkVehicle,
    SetpointOutcome,
    SpeedLimits,
    VehicleConnectionError,
    limit_velocity,
)
from planner.frames import ned_to_enu
from replay.sim.autopilot import Mode, PointMassAutopilot
from replay.sim.clock import RealTimeClock
from replay.sim.fleet import VehicleRunner, VehicleSpec, start_vehicles
from replay.sim.mavlink_vehicle import MavlinkVehicle
from replay.sim.udp_link import UdpLink

TIME_SCALE = 4.0


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


# ---- limits ------------------------------------------------------------------------


def test_limit_velocity_scales_to_v_max() -> None:
    out, clipped = limit_velocity((6.0, 8.0, 0.0), SpeedLimits(5.0))
    assert clipped and out == pytest.approx((3.0, 4.0, 0.0))
    out, clipped = limit_velocity((1.0, -2.0), SpeedLimits(5.0))
    assert not clipped and out == (1.0, -2.0, 0.0)


def test_limit_velocity_vertical_limits_first() -> None:
    limits = SpeedLimits(5.0, climb_max_m_s=1.0, descent_max_m_s=0.5)
    out, clipped = limit_velocity((0.0, 0.0, 3.0), limits)
    assert clipped and out == pytest.approx((0.0, 0.0, 1.0))
    out, clipped = limit_velocity((4.0, 3.0, -2.0), limits)
    assert clipped
    assert out[2] >= -0.5 - 1e-12
    assert math.hypot(*out) <= 5.0 + 1e-12


@pytest.mark.parametrize(
    "kwargs",
    [{"v_max_m_s": 0.0}, {"v_max_m_s": math.inf}, {"v_max_m_s": 1.0, "climb_max_m_s": -1.0}],
)
def test_bad_speed_limits_raise(kwargs) -> None:
    with pytest.raises(ValueError):
        SpeedLimits(**kwargs)


# ---- real MAVSDK -------------------------------------------------------------------


@pytest.mark.integration
def test_no_autopilot_is_a_clear_error() -> None:
    async def main() -> None:
        url = f"udpin://127.0.0.1:{free_udp_port()}"
        with pytest.raises(VehicleConnectionError, match="no autopilot"):
            async with MavsdkVehicle(url, SpeedLimits(3.0), connect_timeout_s=1.0):
                pass
        with pytest.raises(VehicleConnectionError, match="cannot open"):
            async with MavsdkVehicle("udpin://:14540", SpeedLimits(3.0), connect_timeout_s=1.0):
                pass

    asyncio.run(main())


async def _stream(vehicle: MavsdkVehicle, velocity_enu, seconds: float, **kw) -> list:
    outcomes = []
    for _ in range(round(seconds * 10)):
        outcomes.append(await vehicle.set_velocity_enu(velocity_enu, **kw))
        await asyncio.sleep(0.1)
    return outcomes


@pytest.mark.integration
@pytest.mark.slow
def test_mavsdk_flies_the_simulated_vehicle(capfd) -> None:
    start_ned = (2.0, 1.0, 0.0)
    spec = VehicleSpec(
        "uav0",
        free_udp_port(),
        start_ned,
        v_max_m_s=5.0,
        a_max_m_s2=3.0,
        params={"MPC_LAND_SPEED": 1.5, "COM_DISARM_LAND": 1.0},
    )
    limits = SpeedLimits(3.0, climb_max_m_s=1.0, descent_max_m_s=1.0)

    async def main() -> None:
        with start_vehicles([spec], time_scale=TIME_SCALE) as running:
            sim = running.vehicles["uav0"]
            async with MavsdkVehicle(spec.mavsdk_url, limits) as vehicle:
                t = await vehicle.wait_for(lambda t: t.position_enu_m is not None, 5.0, "pos")
                assert t.position_enu_m == pytest.approx(ned_to_enu(start_ned), abs=1e-3)
                await vehicle.wait_for(lambda t: t.connected and t.armed is False, 5.0, "link")

                await vehicle.arm()
                assert sim.snapshot().armed
                assert await vehicle.takeoff(altitude_m=3.0) == pytest.approx(3.0)
                assert sim.model.params["MIS_TAKEOFF_ALT"] == pytest.approx(3.0)
                assert sim.snapshot().position_ned_m[2] == pytest.approx(-3.0, abs=0.2)

                await vehicle.start_offboard()
                assert sim.snapshot().mode is Mode.OFFBOARD
                assert await vehicle.offboard_is_active()

                # 2 m/s east for 1.5 s wall (6 s of flight): NED east grows, north does not.
                await _stream(vehicle, (2.0, 0.0, 0.0), 1.5)
                snap = sim.snapshot()
                assert snap.velocity_ned_m_s == pytest.approx((0.0, 2.0, 0.0), abs=1e-6)
                assert snap.position_ned_m[1] > start_ned[1] + 8.0
                assert snap.position_ned_m[0] == pytest.approx(start_ned[0], abs=1e-6)
                east, north, up = vehicle.telemetry.velocity_enu_m_s or (0, 0, 0)
                assert (east, north, up) == pytest.approx((2.0, 0.0, 0.0), abs=0.05)

                # Non-finite: refused by the adapter, nothing reaches the vehicle.
                assert (
                    await vehicle.set_velocity_enu((math.nan, 0.0, 0.0)) is SetpointOutcome.REFUSED
                )
                assert (
                    await vehicle.set_velocity_enu((1.0, 0.0), math.inf) is SetpointOutcome.REFUSED
                )
                assert vehicle.counters.refused == 2
                assert sim.stats.setpoints_refused == 0

                # Over the limits: clipped before it is sent.
                peak_speed, peak_climb = 0.0, 0.0
                for outcome in await _stream(vehicle, (10.0, 10.0, 5.0), 1.0):
                    assert outcome is SetpointOutcome.CLIPPED
                for _ in range(10):
                    await vehicle.set_velocity_enu((10.0, 10.0, 5.0))
                    await asyncio.sleep(0.1)
                    v = sim.snapshot().velocity_ned_m_s
                    peak_speed = max(peak_speed, math.hypot(*v))
                    peak_climb = max(peak_climb, -v[2])
                assert peak_speed <= 3.0 * (1 + 1e-6)  # float32 on the wire
                assert peak_climb <= 1.0 * (1 + 1e-6)
                assert peak_speed == pytest.approx(3.0, abs=1e-6)  # it did get there

                # Heading: ENU yaw 0 (east) is NED yaw π/2.
                await _stream(vehicle, (0.0, 0.0, 0.0), 0.5, yaw_enu_rad=0.0)
                assert sim.snapshot().yaw_rad == pytest.approx(math.pi / 2, abs=1e-3)

                await vehicle.hold()
                assert sim.snapshot().mode is Mode.LOITER
                count = sim.stats.setpoints_received
                await asyncio.sleep(0.5)
                assert sim.stats.setpoints_received == count  # MAVSDK stopped streaming

                await vehicle.land()
                snap = sim.snapshot()
                assert not snap.armed and snap.position_ned_m[2] == pytest.approx(0.0)
                assert vehicle.telemetry.landed_state == "ON_GROUND"
                assert vehicle.link_age_s() < 0.5

                stats = running.stop()["uav0"]
                await asyncio.sleep(0.6)
                assert vehicle.link_age_s() > 0.5  # the link went quiet and it shows

            assert stats.failsafe_count == 0
            assert stats.setpoints_received > 50
            # 1 to start offboard, 15 + 10 + 10 streamed, 5 for the heading; 20 over the limits.
            assert vehicle.counters.sent == 41 and vehicle.counters.clipped == 20

    asyncio.run(main())
    out = capfd.readouterr().out
    assert "MAVSDK" not in out and "[" not in out  # MAVSDK's log lines went to logging


@pytest.mark.integration
def test_other_direction_vehicle_listens_mavsdk_sends() -> None:
    """The vehicle can also listen (`udpin:`) for a MAVSDK that sends (`udpout://`)."""
    port = free_udp_port()
    clock = RealTimeClock()
    sim = MavlinkVehicle(
        PointMassAutopilot((0.0, 0.0, 0.0)), UdpLink(f"udpin:127.0.0.1:{port}"), clock
    )
    runner = VehicleRunner({"uav0": sim}, clock)
    stop = threading.Event()
    thread = threading.Thread(target=runner.run, args=(stop,), daemon=True)
    thread.start()

    async def main() -> None:
        url = f"udpout://127.0.0.1:{port}"
        async with MavsdkVehicle(url, SpeedLimits(3.0), connect_timeout_s=5.0) as vehicle:
            await vehicle.arm()
            await vehicle.wait_for(lambda t: t.armed is True, 3.0, "armed telemetry")

    try:
        asyncio.run(main())
    finally:
        stop.set()
        thread.join()
        runner.close()
    assert sim.snapshot().armed
    assert sim.stats.commands[400] >= 1
