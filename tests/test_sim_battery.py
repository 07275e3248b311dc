"""The simulated battery: the model alone, on the wire (BATTERY_STATUS / SYS_STATUS), read by
real MAVSDK over UDP, and `skein sim --battery`."""

from __future__ import annotations

import asyncio
import itertools
import math
from collections.abc import Iterator

import pytest
from hypothesis import given
from hypothesis import strategies as st
from pymavlink.dialects.v20 import common as mavlink

from agent.cli.main import main as skein
from agent.vehicle import MavsdkVehicle, SpeedLimits, battery_fields
from replay.sim.autopilot import CommandResult, Mode, PointMassAutopilot, VehicleLimits
from replay.sim.battery import (
    CAPACITY_AH,
    CELL_CURVE,
    DEFAULT_ENDURANCE_S,
    Battery,
    BatteryModelError,
    ChargeState,
    cell_voltage,
    drain_per_s,
)
from replay.sim.fleet import SimSpecError, VehicleSpec, start_vehicles
from tests.test_vehicle_adapter import free_udp_port
from tests.test_vehicle_sim import REPO, Rig, of_type

V_MAX = 5.0


# ---- the model alone ---------------------------------------------------------------


def test_drain_hover_costs_70_percent_of_full_speed() -> None:
    full = drain_per_s(100.0, armed=True, in_air=True, speed_m_s=V_MAX, v_max_m_s=V_MAX)
    hover = drain_per_s(100.0, armed=True, in_air=True, speed_m_s=0.0, v_max_m_s=V_MAX)
    half = drain_per_s(100.0, armed=True, in_air=True, speed_m_s=V_MAX / 2, v_max_m_s=V_MAX)
    assert full == pytest.approx(1.0 / 100.0)
    assert hover == pytest.approx(0.7 / 100.0)
    assert half == pytest.approx((0.7 + 0.3 * 0.25) / 100.0)
    assert drain_per_s(100.0, armed=True, in_air=True, speed_m_s=3 * V_MAX,
                       v_max_m_s=V_MAX) == pytest.approx(full)  # over the limit: full
    idle = drain_per_s(100.0, armed=True, in_air=False, speed_m_s=0.0, v_max_m_s=V_MAX)
    assert 0.0 < idle < hover
    assert drain_per_s(100.0, armed=False, in_air=True, speed_m_s=V_MAX, v_max_m_s=V_MAX) == 0


def test_a_full_battery_lasts_its_endurance_at_full_speed() -> None:
    battery = Battery(120.0)
    for _ in range(1190):
        battery.step(0.1, armed=True, in_air=True, speed_m_s=V_MAX, v_max_m_s=V_MAX)
    assert battery.charge == pytest.approx(1.0 / 120.0, abs=1e-9)  # 1 s left
    assert battery.time_remaining_s == pytest.approx(1.0, rel=1e-6)
    assert battery.current_a == pytest.approx(CAPACITY_AH * 3600.0 / 120.0)
    assert battery.state is ChargeState.EMERGENCY
    for _ in range(20):
        battery.step(0.1, armed=True, in_air=True, speed_m_s=V_MAX, v_max_m_s=V_MAX)
    assert battery.charge == 0.0 and battery.empty  # never negative
    assert battery.voltage_v == pytest.approx(14.0)


def test_time_remaining_from_the_smoothed_drain() -> None:
    battery = Battery(100.0, charge=0.5)
    assert battery.time_remaining_s is None  # disarmed: nothing drains, unknown
    for _ in range(600):  # a minute hovering
        battery.step(0.1, armed=True, in_air=True, speed_m_s=0.0, v_max_m_s=V_MAX)
    assert battery.charge == pytest.approx(0.5 - 60 * 0.007)
    assert battery.time_remaining_s == pytest.approx(battery.charge / 0.007, rel=1e-6)
    battery.step(0.1, armed=True, in_air=True, speed_m_s=V_MAX, v_max_m_s=V_MAX)
    hover_estimate = battery.charge / 0.007
    left = battery.time_remaining_s
    assert left is not None and 0.9 * hover_estimate < left < hover_estimate  # no jump
    battery.step(0.1, armed=False, in_air=False, speed_m_s=0.0, v_max_m_s=V_MAX)
    assert battery.time_remaining_s is None and battery.current_a == 0.0


def test_voltage_rises_with_the_charge_from_14_to_16_8_volts() -> None:
    volts = [4 * cell_voltage(i / 1000) for i in range(1001)]
    assert volts[0] == pytest.approx(14.0) and volts[-1] == pytest.approx(16.8)
    assert all(b > a for a, b in itertools.pairwise(volts))
    assert [c for c, _ in CELL_CURVE] == sorted(c for c, _ in CELL_CURVE)
    assert cell_voltage(math.nan) == cell_voltage(0.0) and cell_voltage(2.0) == 4.2


@given(
    endurance=st.floats(1.0, 1e5),
    charge=st.floats(0.0, 1.0),
    steps=st.lists(st.tuples(st.floats(0.0, 100.0), st.booleans(), st.booleans(),
                             st.floats(allow_nan=True, allow_infinity=True)), max_size=30),
)
def test_never_negative_never_nan(endurance: float, charge: float,
                                  steps: list[tuple[float, bool, bool, float]]) -> None:
    battery = Battery(endurance, charge)
    last = battery.charge
    for dt, armed, in_air, speed in steps:
        battery.step(dt, armed=armed, in_air=in_air, speed_m_s=speed, v_max_m_s=V_MAX)
        assert 0.0 <= battery.charge <= last  # it only drains
        last = battery.charge
        for value in (battery.voltage_v, battery.current_a, battery.consumed_mah):
            assert math.isfinite(value) and value >= 0.0
        left = battery.time_remaining_s
        assert left is None or (math.isfinite(left) and left >= 0.0)


@pytest.mark.parametrize(("endurance", "charge"), [
    (0.0, 1.0), (-5.0, 1.0), (math.inf, 1.0), (math.nan, 1.0), (100.0, 1.5), (100.0, -0.1),
    (100.0, math.nan)])
def test_bad_battery_settings_raise(endurance: float, charge: float) -> None:
    with pytest.raises(BatteryModelError):
        Battery(endurance, charge)
    assert Battery(None).endurance_s == DEFAULT_ENDURANCE_S


# ---- the autopilot: drain with flight, PX4's emergency landing ---------------------


def test_an_empty_battery_lands_the_vehicle_and_cannot_arm() -> None:
    battery = Battery(60.0, charge=0.05)  # 3 s of full-speed flight, ~4.3 s hovering
    model = PointMassAutopilot((0.0, 0.0, 0.0), VehicleLimits(V_MAX, 3.0),
                               {"MIS_TAKEOFF_ALT": 3.0}, battery=battery)
    assert model.arm() is CommandResult.ACCEPTED and model.takeoff() is CommandResult.ACCEPTED
    model.advance_to(2.0)
    assert 0.0 < battery.charge < 0.05 and model.mode is Mode.TAKEOFF
    model.advance_to(8.0)
    assert battery.empty and model.battery_failsafes == 1
    assert model.mode is Mode.LAND
    model.advance_to(20.0)
    assert model.on_ground and not model.armed  # landed, disarmed after COM_DISARM_LAND
    assert model.battery_failsafes == 1
    assert model.arm() is CommandResult.DENIED  # empty: no arming


# ---- on the wire -------------------------------------------------------------------


@pytest.fixture
def battery_rig() -> Iterator[Rig]:
    r = Rig()
    r.model.battery = Battery(100.0, charge=0.5)
    yield r
    r.close()


@pytest.mark.integration
def test_battery_status_and_sys_status_as_px4(battery_rig: Rig) -> None:
    rig = battery_rig
    got = rig.run(4.1, dt=0.05)
    assert len(of_type(got, "BATTERY_STATUS")) in (2, 3)  # PX4's 0.5 Hz
    status = of_type(got, "BATTERY_STATUS")[-1]
    volts = 4 * cell_voltage(0.5)
    assert status.voltages[0] == round(volts * 1000) and set(status.voltages[1:]) == {65535}
    assert status.battery_remaining == 50 and status.time_remaining == 0  # on the ground
    assert status.current_battery == 0 and status.charge_state == ChargeState.OK
    assert status.battery_function == mavlink.MAV_BATTERY_FUNCTION_ALL
    sys_status = of_type(got, "SYS_STATUS")[-1]
    assert sys_status.voltage_battery == round(volts * 1000)
    assert sys_status.battery_remaining == 50

    rig.take_off()
    got = rig.run(30.0, dt=0.1)  # hovering: three smoothing time constants
    status = of_type(got, "BATTERY_STATUS")[-1]
    assert status.battery_remaining < 50 and status.current_battery > 0
    assert status.time_remaining == pytest.approx(rig.model.battery.charge / 0.007, rel=0.08)
    assert of_type(got, "SYS_STATUS")[-1].current_battery == status.current_battery


@pytest.mark.integration
def test_battery_levels_are_announced_and_empty_lands(battery_rig: Rig) -> None:
    rig = battery_rig
    rig.model.battery = Battery(100.0, charge=0.16)
    rig.take_off()
    rig.run(30.0, dt=0.1)
    texts = [str(m.text) for m in of_type(rig.log, "STATUSTEXT")]
    assert [t.split("!")[0] for t in texts[:3]] == [
        "Low battery level", "Critical battery level", "Emergency battery level"]
    assert any("Battery empty: emergency landing" in t for t in texts)
    assert rig.model.mode is Mode.LAND or not rig.model.armed
    assert rig.vehicle.stats.battery_failsafes == 1
    assert rig.vehicle.stats.battery_remaining == 0.0


def test_mavsdk_battery_fields_are_checked() -> None:
    class B:
        def __init__(self, percent: float, left: float) -> None:
            self.remaining_percent, self.time_remaining_s = percent, left

    assert battery_fields(B(42.0, 310.0)) == {"battery_remaining": 0.42,
                                              "battery_time_left_s": 310.0}
    assert battery_fields(B(math.nan, 0.0)) == {"battery_remaining": None,
                                                "battery_time_left_s": None}
    assert battery_fields(B(150.0, math.inf)) == {"battery_remaining": 1.0,
                                                  "battery_time_left_s": None}
    assert battery_fields(B(-1.0, -5.0)) == {"battery_remaining": None,
                                             "battery_time_left_s": None}
    assert battery_fields(object()) == {"battery_remaining": None, "battery_time_left_s": None}


# ---- real MAVSDK over UDP ----------------------------------------------------------


@pytest.mark.integration
def test_mavsdk_reads_the_battery_drain_and_the_empty_landing() -> None:
    """Endurance 60 s, 15 % at start, time scale 8: about 13 s of hover (1.6 s wall)."""
    spec = VehicleSpec("uav0", free_udp_port(), (0.0, 0.0, 0.0), V_MAX, 3.0,
                       params={"MIS_TAKEOFF_ALT": 3.0, "COM_DISARM_LAND": 1.0,
                               "MPC_LAND_SPEED": 1.5},
                       endurance_s=60.0, battery=0.15)

    async def main() -> None:
        with start_vehicles([spec], time_scale=8.0) as running:
            sim = running.vehicles["uav0"]
            async with MavsdkVehicle(spec.mavsdk_url, SpeedLimits(3.0),
                                     battery_rate_hz=10.0) as vehicle:
                t = await vehicle.wait_for(lambda t: t.battery_remaining is not None, 5.0,
                                           "battery")
                assert t.battery_remaining == pytest.approx(0.15, abs=0.006)
                assert t.battery_time_left_s is None  # disarmed: no estimate
                await vehicle.arm()
                await vehicle.takeoff()
                t = await vehicle.wait_for(
                    lambda t: t.battery_remaining is not None and t.battery_remaining < 0.10
                    and t.battery_time_left_s is not None, 10.0, "drain in flight")
                left, charge = t.battery_time_left_s, t.battery_remaining
                assert left is not None and charge is not None
                # Between full-speed and idle drain (smoothed since arming), whole % and s.
                assert (charge - 0.005) * 60.0 - 1.0 <= left <= (charge + 0.005) * 600.0 + 1.0
                await vehicle.wait_for(lambda t: t.flight_mode == "LAND", 10.0,
                                       "battery failsafe landing")
                t = await vehicle.wait_for(lambda t: t.armed is False
                                           and t.landed_state == "ON_GROUND", 15.0, "landed")
                assert t.battery_remaining == 0.0
            stats = running.stop()["uav0"]
            assert sim.snapshot().battery_remaining == 0.0
        assert stats.battery_failsafes == 1 and stats.battery_remaining == 0.0
        assert stats.commands[mavlink.MAV_CMD_SET_MESSAGE_INTERVAL] >= 1  # set_rate_battery

    asyncio.run(main())


# ---- skein sim --battery -----------------------------------------------------------


@pytest.mark.parametrize(("value", "message"), [
    ("uav1=1.5", "--battery uav1: must be a fraction within 0 … 1, got '1.5'"),
    ("uav1=nan", "--battery uav1: must be a fraction within 0 … 1"),
    ("uav1=half", "--battery uav1: must be a fraction within 0 … 1, got 'half'"),
    ("uav1", "--battery: must be UAV=FRACTION, got 'uav1'"),
    ("ghost=0.5", "--battery: no UAV 'ghost' in the scenario"),
])
def test_a_bad_battery_option_is_one_line_exit_2(
        capsys: pytest.CaptureFixture[str], value: str, message: str) -> None:
    code = skein(["sim", str(REPO / "examples" / "paper-2d.yaml"), "--battery", value])
    err = capsys.readouterr().err
    assert code == 2 and err.count("\n") == 1 and message in err


def test_a_bad_battery_spec_raises() -> None:
    with pytest.raises(SimSpecError, match="battery"):
        VehicleSpec("u", 14540, (0.0, 0.0, 0.0), 5.0, 3.0, battery=1.2)
    with pytest.raises(SimSpecError, match="endurance_s"):
        VehicleSpec("u", 14540, (0.0, 0.0, 0.0), 5.0, 3.0, endurance_s=0.0)
