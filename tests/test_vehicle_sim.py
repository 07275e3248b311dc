"""The simulated PX4-like vehicle: the model alone, then over real UDP with a pymavlink client."""

from __future__ import annotations

import itertools
import math
import os
import select
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink

from replay.sim.autopilot import (
    CommandResult,
    LandedState,
    Mode,
    PointMassAutopilot,
    VehicleLimits,
    VehicleModelError,
)
from replay.sim.clock import LockStepClock, RealTimeClock
from replay.sim.fleet import SimSpecError, VehicleSpec, numbered_specs, start_vehicles
from replay.sim.geodesy import DEFAULT_ORIGIN, GeoPoint, geodetic_to_ned, ned_to_geodetic
from replay.sim.mavlink_vehicle import MavlinkVehicle
from replay.sim.udp_link import LinkUrlError, UdpLink

REPO = Path(__file__).resolve().parents[1]
VELOCITY_YAW_MASK = 2503  # what MAVSDK sends for set_velocity_ned
A_MAX = 2.0
V_MAX = 4.0


# ---- the model alone ---------------------------------------------------------------


def flying_model(**params: float) -> PointMassAutopilot:
    model = PointMassAutopilot((0.0, 0.0, 0.0), VehicleLimits(V_MAX, A_MAX), params)
    assert model.arm() is CommandResult.ACCEPTED
    assert model.takeoff() is CommandResult.ACCEPTED
    model.advance_to(model.sim_s + 10.0)
    return model


def test_custom_mode_round_trip() -> None:
    for mode in Mode:
        assert Mode.from_custom_mode(mode.custom_mode) is mode
    assert Mode.OFFBOARD.custom_mode == 6 << 16
    assert Mode.LOITER.custom_mode == (4 << 16) | (3 << 24)
    assert Mode.from_px4(1, 0) is None  # MANUAL is not flown


def test_takeoff_climbs_to_mis_takeoff_alt_then_holds() -> None:
    model = flying_model(MIS_TAKEOFF_ALT=4.0)
    assert model.mode is Mode.LOITER
    assert model.landed_state is LandedState.IN_AIR
    assert model.position == pytest.approx([0.0, 0.0, -4.0], abs=0.1)


def test_disarm_in_air_denied_unless_forced_then_falls() -> None:
    model = flying_model()
    assert model.disarm() is CommandResult.DENIED
    assert model.disarm(force=True) is CommandResult.ACCEPTED
    model.advance_to(model.sim_s + 0.3)
    assert model.velocity[2] > 2.0  # falling
    model.advance_to(model.sim_s + 2.0)
    assert model.on_ground and model.landed_state is LandedState.ON_GROUND


def test_armed_on_ground_disarms_after_com_disarm_prflt() -> None:
    model = PointMassAutopilot((0.0, 0.0, 0.0), params={"COM_DISARM_PRFLT": 3.0})
    model.arm()
    model.advance_to(2.9)
    assert model.armed
    model.advance_to(3.1)
    assert not model.armed


def test_rtl_returns_home_and_lands() -> None:
    model = flying_model(COM_DISARM_LAND=0.5)
    assert model.reposition((6.0, -3.0, math.nan)) is CommandResult.ACCEPTED
    model.advance_to(model.sim_s + 10.0)
    assert model.position == pytest.approx([6.0, -3.0, -2.5], abs=0.05)
    assert model.return_to_launch() is CommandResult.ACCEPTED
    model.advance_to(model.sim_s + 20.0)
    assert not model.armed
    assert model.position == pytest.approx([0.0, 0.0, 0.0], abs=0.35)


def test_offboard_denied_without_stream_and_limits_respected() -> None:
    model = flying_model()
    assert model.set_mode(Mode.OFFBOARD, link_s=100.0) is CommandResult.DENIED
    assert model.offboard_velocity((30.0, 0.0, -30.0), None, link_s=100.0)
    assert model.set_mode(Mode.OFFBOARD, link_s=100.5) is CommandResult.ACCEPTED
    model.advance_to(model.sim_s + 0.5)
    assert model.check_offboard_loss(100.9) is False
    v_prev = model.velocity.copy()
    for _ in range(100):  # 2 s
        model.advance_to(model.sim_s + 0.02)
        assert np.linalg.norm(model.velocity - v_prev) <= A_MAX * 0.02 + 1e-9
        assert np.linalg.norm(model.velocity) <= V_MAX + 1e-9
        v_prev = model.velocity.copy()
    assert model.check_offboard_loss(101.6) is True
    assert model.mode is Mode.LOITER and model.failsafe_count == 1


def test_model_refuses_non_finite_setpoints() -> None:
    model = flying_model()
    assert not model.offboard_velocity((math.nan, 0.0, 0.0), None, 1.0)
    assert not model.offboard_velocity((0.0, 0.0, 0.0), math.inf, 1.0)
    assert not model.offboard_position((0.0, -math.inf, 0.0), None, 1.0)
    assert model.last_setpoint_link_s is None


@pytest.mark.parametrize(
    "kwargs",
    [{"v_max_m_s": 0.0}, {"a_max_m_s2": math.nan}, {"vz_up_max_m_s": -1.0}],
)
def test_bad_limits_raise(kwargs) -> None:
    with pytest.raises(VehicleModelError):
        VehicleLimits(**kwargs)


def test_bad_param_override_raises() -> None:
    with pytest.raises(VehicleModelError):
        PointMassAutopilot((0.0, 0.0, 0.0), params={"MIS_TAKEOFF_ALT": -3.0})
    with pytest.raises(VehicleModelError):
        PointMassAutopilot((0.0, 0.0, 0.0), params={"NO_SUCH_PARAM": 1.0})


def test_geodesy_round_trip_and_scale() -> None:
    north = ned_to_geodetic((1000.0, 0.0, 0.0), DEFAULT_ORIGIN)
    # 1 km north on the WGS-84 meridian at 47.4 deg: 1000 / M rad, M = 6 370 054 m.
    dlat = north.latitude_deg - DEFAULT_ORIGIN.latitude_deg
    assert dlat == pytest.approx(math.degrees(1000 / 6_370_054), rel=1e-4)
    assert north.longitude_deg == pytest.approx(DEFAULT_ORIGIN.longitude_deg, abs=1e-12)
    point = ned_to_geodetic((1000.0, -250.0, -30.0), DEFAULT_ORIGIN)
    assert point.altitude_m == pytest.approx(DEFAULT_ORIGIN.altitude_m + 30.0, abs=0.1)
    back = geodetic_to_ned(point, DEFAULT_ORIGIN)
    assert back == pytest.approx((1000.0, -250.0, -30.0), abs=1e-6)
    assert geodetic_to_ned(DEFAULT_ORIGIN, DEFAULT_ORIGIN) == pytest.approx((0.0, 0.0, 0.0))


def test_link_url_parsing() -> None:
    for bad in ("udp:127.0.0.1:5", "udpout:127.0.0.1", "udpout:127.0.0.1:0", "udpin:h:x"):
        with pytest.raises(LinkUrlError):
            UdpLink(bad)
    with pytest.raises(ValueError):
        GeoPoint(95.0, 0.0, 0.0)


# ---- over real UDP, lock-step ------------------------------------------------------


class Client:
    """A ground-station-like pymavlink endpoint on its own UDP socket."""

    def __init__(self) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.setblocking(False)
        self.mav = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
        self.peer: tuple[str, int] | None = None

    @property
    def port(self) -> int:
        return int(self.sock.getsockname()[1])

    def send(self, msg: mavlink.MAVLink_message) -> None:
        assert self.peer is not None
        self.sock.sendto(msg.pack(self.mav), self.peer)

    def send_raw(self, data: bytes) -> None:
        assert self.peer is not None
        self.sock.sendto(data, self.peer)

    def drain(self, wait_s: float = 0.0) -> list[mavlink.MAVLink_message]:
        out: list[mavlink.MAVLink_message] = []
        if wait_s > 0:
            select.select([self.sock], [], [], wait_s)
        while True:
            try:
                data, sender = self.sock.recvfrom(65535)
            except BlockingIOError:
                return out
            self.peer = sender
            out.extend(self.mav.parse_buffer(data) or [])

    def close(self) -> None:
        self.sock.close()


class Rig:
    """A lock-step vehicle and a client; `run` steps the vehicle and collects what it sent."""

    def __init__(self, udp_direction: str = "udpout", **params: float) -> None:
        self.client = Client()
        self.model = PointMassAutopilot((0.0, 0.0, 0.0), VehicleLimits(V_MAX, A_MAX), params)
        if udp_direction == "udpout":
            link = UdpLink(f"udpout:127.0.0.1:{self.client.port}")
            self.client.peer = link.local_address
        else:
            link = UdpLink("udpin:127.0.0.1:0")
            self.client.peer = link.local_address
        self.vehicle = MavlinkVehicle(self.model, link, LockStepClock())
        self.log: list[mavlink.MAVLink_message] = []

    def run(self, seconds: float, dt: float = 0.05) -> list[mavlink.MAVLink_message]:
        got: list[mavlink.MAVLink_message] = []
        for _ in range(round(seconds / dt)):
            self.vehicle.step(dt)
            got.extend(self.client.drain())
        self.log.extend(got)
        return got

    def command(self, command: int, *params: float) -> mavlink.MAVLink_message:
        p = [*params, *([0.0] * (7 - len(params)))]
        self.client.send(self.client.mav.command_long_encode(1, 1, command, 0, *p))
        for _ in range(5):
            for msg in self.run(0.05):
                if msg.get_type() == "COMMAND_ACK" and msg.command == command:
                    return msg
        raise AssertionError(f"no COMMAND_ACK for {command}")

    def setpoint(
        self,
        vn: float,
        ve: float,
        vd: float,
        yaw: float = 0.0,
        mask: int = VELOCITY_YAW_MASK,
        frame: int = mavlink.MAV_FRAME_LOCAL_NED,
    ) -> None:
        self.client.send(
            self.client.mav.set_position_target_local_ned_encode(
                0, 1, 1, frame, mask, 0.0, 0.0, 0.0, vn, ve, vd, 0.0, 0.0, 0.0, yaw, 0.0
            )
        )

    def last_heartbeat(self) -> mavlink.MAVLink_message:
        """The latest HEARTBEAT already received (one is sent at once on a mode change)."""
        return of_type(self.log, "HEARTBEAT")[-1]

    def heartbeat(self) -> mavlink.MAVLink_message:
        for _ in range(40):
            beats = [m for m in self.run(0.05) if m.get_type() == "HEARTBEAT"]
            if beats:
                return beats[-1]
        raise AssertionError("no HEARTBEAT")

    def take_off(self) -> None:
        assert self.command(400, 1).result == CommandResult.ACCEPTED
        takeoff = self.command(22, *([math.nan] * 7))
        assert takeoff.result == CommandResult.ACCEPTED
        self.run(8.0)
        assert self.model.mode is Mode.LOITER

    def fly_offboard(self, vn: float, seconds: float, rate_hz: float = 20.0) -> None:
        dt = 1.0 / rate_hz
        for _ in range(round(seconds * rate_hz)):
            self.setpoint(vn, 0.0, 0.0)
            self.run(dt, dt)

    def close(self) -> None:
        self.vehicle.close()
        self.client.close()


@pytest.fixture
def rig() -> Iterator[Rig]:
    r = Rig()
    yield r
    r.close()


def of_type(msgs: list[mavlink.MAVLink_message], kind: str) -> list[mavlink.MAVLink_message]:
    return [m for m in msgs if m.get_type() == kind]


@pytest.mark.integration
def test_heartbeat_is_px4_with_custom_modes(rig: Rig) -> None:
    hb = rig.heartbeat()
    assert hb.autopilot == mavlink.MAV_AUTOPILOT_PX4
    assert hb.type == mavlink.MAV_TYPE_QUADROTOR
    assert hb.base_mode & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    assert not hb.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED
    assert Mode.from_custom_mode(hb.custom_mode) is Mode.LOITER
    assert hb.get_srcSystem() == 1 and hb.get_srcComponent() == 1
    assert hb.get_msgbuf()[0] == 0xFD  # MAVLink 2


@pytest.mark.integration
def test_telemetry_rates(rig: Rig) -> None:
    got = rig.run(4.0, dt=0.01)
    counts = {
        k: len(of_type(got, k))
        for k in (
            "HEARTBEAT",
            "LOCAL_POSITION_NED",
            "GLOBAL_POSITION_INT",
            "ATTITUDE",
            "EXTENDED_SYS_STATE",
            "SYS_STATUS",
            "HOME_POSITION",
        )
    }
    assert counts["HEARTBEAT"] in (4, 5)
    assert abs(counts["LOCAL_POSITION_NED"] - 120) <= 2
    assert abs(counts["GLOBAL_POSITION_INT"] - 40) <= 2
    assert abs(counts["ATTITUDE"] - 40) <= 2
    assert abs(counts["EXTENDED_SYS_STATE"] - 16) <= 2
    assert counts["SYS_STATUS"] >= 4 and counts["HOME_POSITION"] >= 2
    gpi = of_type(got, "GLOBAL_POSITION_INT")[-1]
    assert gpi.lat == round(DEFAULT_ORIGIN.latitude_deg * 1e7)
    assert gpi.alt == round(DEFAULT_ORIGIN.altitude_m * 1000) and gpi.relative_alt == 0


@pytest.mark.integration
def test_every_command_is_acked(rig: Rig) -> None:
    rig.heartbeat()
    arm = rig.command(400, 1)
    assert arm.result == mavlink.MAV_RESULT_ACCEPTED
    assert arm.target_system == 255 and arm.target_component == 190
    assert rig.heartbeat().base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED
    assert rig.command(31000, 1).result == mavlink.MAV_RESULT_UNSUPPORTED
    assert rig.command(400, math.nan).result == mavlink.MAV_RESULT_DENIED
    assert rig.command(176, 1, 1, 0).result == mavlink.MAV_RESULT_DENIED  # MANUAL: no RC
    assert rig.command(400, 0).result == mavlink.MAV_RESULT_ACCEPTED
    assert not rig.heartbeat().base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED
    # COMMAND_INT is answered too.
    rig.client.send(
        rig.client.mav.command_int_encode(
            1, 1, 0, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 0, 1, 0, 0, 0, 0, 0, 0.0
        )
    )
    acks = of_type(rig.run(0.1), "COMMAND_ACK")
    assert [a.result for a in acks] == [mavlink.MAV_RESULT_ACCEPTED]
    assert rig.model.armed
    assert rig.vehicle.stats.commands[400] == 4


@pytest.mark.integration
def test_parameter_protocol(rig: Rig) -> None:
    rig.heartbeat()
    c = rig.client
    c.send(c.mav.param_request_read_encode(1, 1, b"MIS_TAKEOFF_ALT", -1))
    (value,) = of_type(rig.run(0.1), "PARAM_VALUE")
    assert value.param_id == "MIS_TAKEOFF_ALT" and value.param_value == pytest.approx(2.5)
    assert value.param_type == mavlink.MAV_PARAM_TYPE_REAL32
    c.send(c.mav.param_request_list_encode(1, 1))
    listed = of_type(rig.run(0.1), "PARAM_VALUE")
    names = {m.param_id for m in listed}
    assert {"MIS_TAKEOFF_ALT", "COM_OF_LOSS_T"} <= names
    assert len(listed) == listed[0].param_count
    assert sorted(m.param_index for m in listed) == list(range(len(listed)))
    by_index = listed[1].param_index
    c.send(c.mav.param_request_read_encode(1, 1, b"", by_index))
    assert of_type(rig.run(0.1), "PARAM_VALUE")[0].param_id == listed[1].param_id
    c.send(c.mav.param_set_encode(1, 1, b"COM_OF_LOSS_T", 0.5, mavlink.MAV_PARAM_TYPE_REAL32))
    (echo,) = of_type(rig.run(0.1), "PARAM_VALUE")
    assert echo.param_id == "COM_OF_LOSS_T" and echo.param_value == pytest.approx(0.5)
    assert rig.model.params["COM_OF_LOSS_T"] == pytest.approx(0.5)
    c.send(c.mav.param_set_encode(1, 1, b"MIS_TAKEOFF_ALT", -5.0, mavlink.MAV_PARAM_TYPE_REAL32))
    (kept,) = of_type(rig.run(0.1), "PARAM_VALUE")
    assert kept.param_value == pytest.approx(2.5)  # out of range: unchanged, says so
    c.send(c.mav.param_request_read_encode(1, 1, b"NO_SUCH_PARAM", -1))
    assert of_type(rig.run(0.2), "PARAM_VALUE") == []


@pytest.mark.integration
def test_takeoff_to_parameter_altitude(rig: Rig) -> None:
    c = rig.client
    rig.heartbeat()
    assert rig.command(22, *([math.nan] * 7)).result == mavlink.MAV_RESULT_DENIED  # disarmed
    c.send(c.mav.param_set_encode(1, 1, b"MIS_TAKEOFF_ALT", 4.0, mavlink.MAV_PARAM_TYPE_REAL32))
    rig.take_off()
    landed_states = {m.landed_state for m in of_type(rig.log, "EXTENDED_SYS_STATE")}
    assert {
        mavlink.MAV_LANDED_STATE_ON_GROUND,
        mavlink.MAV_LANDED_STATE_TAKEOFF,
        mavlink.MAV_LANDED_STATE_IN_AIR,
    } <= landed_states
    got = rig.run(0.5)
    local = of_type(got, "LOCAL_POSITION_NED")[-1]
    assert local.z == pytest.approx(-4.0, abs=0.1)
    assert of_type(got, "GLOBAL_POSITION_INT")[-1].relative_alt == pytest.approx(4000, abs=100)
    assert Mode.from_custom_mode(rig.heartbeat().custom_mode) is Mode.LOITER


@pytest.mark.integration
def test_offboard_needs_stream_then_tracks_velocity_within_a_max(rig: Rig) -> None:
    rig.take_off()
    assert rig.command(176, 1, 6, 0).result == mavlink.MAV_RESULT_DENIED  # no setpoints yet
    rig.setpoint(0.0, 0.0, 0.0)
    assert rig.command(176, 1, 6, 0).result == mavlink.MAV_RESULT_ACCEPTED
    assert Mode.from_custom_mode(rig.last_heartbeat().custom_mode) is Mode.OFFBOARD
    start = len(rig.log)
    rig.fly_offboard(3.0, seconds=3.0)
    local = of_type(rig.log[start:], "LOCAL_POSITION_NED")
    for a, b in itertools.pairwise(local):
        dt = (b.time_boot_ms - a.time_boot_ms) / 1000.0
        dv = math.dist((a.vx, a.vy, a.vz), (b.vx, b.vy, b.vz))
        assert dv <= A_MAX * dt + 1e-3
    assert local[-1].vx == pytest.approx(3.0, abs=1e-3)
    # 1.5 s accelerating (3.375 m... from rest at 2 m/s²: 2.25 m) then cruising.
    assert local[-1].x > 5.0
    assert rig.vehicle.stats.max_offboard_gap_s == pytest.approx(0.05, abs=1e-9)


@pytest.mark.integration
def test_failsafe_after_setpoint_loss(rig: Rig) -> None:
    rig.take_off()
    rig.setpoint(2.0, 0.0, 0.0)
    rig.command(176, 1, 6, 0)
    rig.fly_offboard(2.0, seconds=2.0, rate_hz=10.0)
    last = rig.vehicle.stats.setpoint_times_s[-1]
    rig.run(0.8)  # 0.85 s after the last setpoint
    assert rig.model.mode is Mode.OFFBOARD
    rig.run(0.3)
    assert rig.model.mode is Mode.LOITER
    assert Mode.from_custom_mode(rig.heartbeat().custom_mode) is Mode.LOITER
    stats = rig.vehicle.stats
    assert stats.failsafe_count == 1
    assert 1.0 < stats.max_offboard_gap_s <= 1.05
    assert stats.setpoint_times_s[-1] == last
    rig.run(3.0)
    assert np.linalg.norm(rig.model.velocity) < 0.05  # it stopped and holds
    # Setpoints alone do not bring it back: PX4 needs a new mode switch.
    rig.fly_offboard(1.0, seconds=0.5)
    assert rig.model.mode is Mode.LOITER


@pytest.mark.integration
def test_non_finite_setpoints_are_refused(rig: Rig) -> None:
    rig.take_off()
    rig.setpoint(1.0, 0.0, 0.0)
    rig.command(176, 1, 6, 0)
    rig.fly_offboard(1.0, seconds=2.0)
    received = rig.vehicle.stats.setpoints_received
    for bad in ((math.nan, 0.0, 0.0), (0.0, math.inf, 0.0), (0.0, 0.0, -math.inf)):
        rig.setpoint(*bad)
        rig.run(0.05)
        assert rig.model.velocity == pytest.approx([1.0, 0.0, 0.0])
    rig.setpoint(1.0, 0.0, 0.0, yaw=math.nan)
    rig.run(0.05)
    # An ignored field may be anything: NaN in the position of a velocity setpoint is fine.
    rig.client.send(
        rig.client.mav.set_position_target_local_ned_encode(
            0,
            1,
            1,
            1,
            VELOCITY_YAW_MASK,
            math.nan,
            math.nan,
            math.nan,
            1.0,
            0.0,
            0.0,
            math.nan,
            math.nan,
            math.nan,
            0.0,
            math.nan,
        )
    )
    rig.run(0.05)
    stats = rig.vehicle.stats
    assert stats.setpoints_refused == 4
    assert stats.setpoints_received == received + 1
    # A stream of refused setpoints is no stream: the failsafe still comes.
    for _ in range(30):
        rig.setpoint(math.nan, 0.0, 0.0)
        rig.run(0.05)
    assert rig.model.mode is Mode.LOITER and rig.vehicle.stats.failsafe_count == 1
    assert np.all(np.isfinite(rig.model.position))


@pytest.mark.integration
def test_body_frame_and_position_setpoints(rig: Rig) -> None:
    rig.take_off()
    rig.model.yaw_rad = math.pi / 2  # facing east
    body_mask = VELOCITY_YAW_MASK | mavlink.POSITION_TARGET_TYPEMASK_YAW_IGNORE
    rig.setpoint(1.0, 0.0, 0.0, mask=body_mask, frame=mavlink.MAV_FRAME_BODY_NED)
    rig.command(176, 1, 6, 0)
    for _ in range(10):
        rig.setpoint(1.0, 0.0, 0.0, mask=body_mask, frame=mavlink.MAV_FRAME_BODY_NED)
        rig.run(0.1)
    assert rig.model.velocity == pytest.approx([0.0, 1.0, 0.0], abs=1e-9)  # forward = east
    for _ in range(100):  # position setpoint (MAVSDK's mask 3576: position + yaw)
        rig.client.send(
            rig.client.mav.set_position_target_local_ned_encode(
                0, 1, 1, 1, 3576, 5.0, 5.0, -3.0, 0, 0, 0, 0, 0, 0, 0.0, 0
            )
        )
        rig.run(0.1)
    assert rig.model.position == pytest.approx([5.0, 5.0, -3.0], abs=0.02)
    rig.setpoint(1.0, 0.0, 0.0, frame=mavlink.MAV_FRAME_GLOBAL_INT)
    rig.run(0.05)
    assert rig.vehicle.stats.setpoints_unsupported == 1


@pytest.mark.integration
def test_request_message_and_message_interval(rig: Rig) -> None:
    rig.heartbeat()
    ack = rig.command(512, mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION)
    assert ack.result == mavlink.MAV_RESULT_ACCEPTED
    (version,) = of_type(rig.log, "AUTOPILOT_VERSION")
    assert version.capabilities & mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    assert rig.command(520, 1).result == mavlink.MAV_RESULT_ACCEPTED  # legacy request
    assert len(of_type(rig.log, "AUTOPILOT_VERSION")) == 2
    before = len(of_type(rig.log, "HOME_POSITION"))
    assert rig.command(512, mavlink.MAVLINK_MSG_ID_HOME_POSITION).result == 0
    assert len(of_type(rig.log, "HOME_POSITION")) == before + 1
    assert rig.command(512, 12345).result == mavlink.MAV_RESULT_UNSUPPORTED
    ack = rig.command(511, mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 200_000)
    assert ack.result == mavlink.MAV_RESULT_ACCEPTED
    got = rig.run(4.0, dt=0.01)
    assert abs(len(of_type(got, "LOCAL_POSITION_NED")) - 20) <= 1
    rig.command(511, mavlink.MAVLINK_MSG_ID_ATTITUDE, -1)
    assert of_type(rig.run(1.0), "ATTITUDE") == []
    rig.command(510, mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED)
    (interval,) = of_type(rig.log, "MESSAGE_INTERVAL")
    assert interval.interval_us == 200_000


@pytest.mark.integration
def test_land_descends_and_disarms(rig: Rig) -> None:
    rig.take_off()
    assert rig.command(21).result == mavlink.MAV_RESULT_ACCEPTED
    got = rig.run(1.0)
    assert of_type(got, "EXTENDED_SYS_STATE")[-1].landed_state == mavlink.MAV_LANDED_STATE_LANDING
    assert Mode.from_custom_mode(of_type(got, "HEARTBEAT")[-1].custom_mode) is Mode.LAND
    rig.run(4.0)  # 2.5 m at 0.7 m/s
    assert rig.model.landed_state is LandedState.ON_GROUND and rig.model.armed
    rig.run(2.2)  # COM_DISARM_LAND = 2 s
    assert not rig.model.armed
    assert not rig.heartbeat().base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED


@pytest.mark.integration
def test_set_mode_message(rig: Rig) -> None:
    rig.take_off()
    rig.client.send(
        rig.client.mav.set_mode_encode(
            1, mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, Mode.LAND.custom_mode
        )
    )
    rig.run(0.1)
    assert rig.model.mode is Mode.LAND


@pytest.mark.integration
def test_garbage_and_foreign_messages_are_harmless(rig: Rig) -> None:
    rig.heartbeat()
    rig.client.send_raw(b"\xfd\x09garbage" + bytes(range(40)))
    rig.client.send(rig.client.mav.command_long_encode(7, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0))
    rig.run(0.2)
    assert not rig.model.armed  # addressed to system 7
    assert rig.command(511, mavlink.MAVLINK_MSG_ID_ATTITUDE, 1e30).result == 0
    rig.command(510, mavlink.MAVLINK_MSG_ID_ATTITUDE)  # 1e30 µs does not fit the reply
    assert rig.vehicle.stats.handler_errors == 1
    assert rig.command(400, 1).result == mavlink.MAV_RESULT_ACCEPTED


@pytest.mark.integration
def test_udpin_direction() -> None:
    r = Rig(udp_direction="udpin")
    try:
        assert r.run(1.5) == []  # no peer yet: nothing sent
        r.client.send(r.client.mav.heartbeat_encode(6, 8, 0, 0, 0))
        assert of_type(r.run(1.5), "HEARTBEAT")
    finally:
        r.close()


@pytest.mark.integration
def test_lock_step_is_deterministic() -> None:
    finals = []
    for _ in range(2):
        r = Rig()
        try:
            r.take_off()
            r.setpoint(1.5, -0.5, -0.2, yaw=1.0)
            r.command(176, 1, 6, 0)
            r.fly_offboard(2.0, seconds=1.5)
            r.run(2.0)
            finals.append((r.vehicle.snapshot(), r.vehicle.stats.setpoint_times_s))
        finally:
            r.close()
    (snap_a, times_a), (snap_b, times_b) = finals
    assert snap_a == snap_b and times_a == times_b
    assert snap_a.mode is Mode.LOITER  # the stream stopped: failsafe


# ---- several vehicles in real time --------------------------------------------------


def test_specs() -> None:
    specs = numbered_specs({"a": (0, 0, 0), "b": (1, 2, 0)}, 5.0, 3.0, base_port=15000)
    assert [(s.uav_id, s.port) for s in specs] == [("a", 15000), ("b", 15001)]
    assert specs[1].mavsdk_url == "udpin://127.0.0.1:15001"
    assert specs[1].vehicle_url == "udpout:127.0.0.1:15001"
    with pytest.raises(SimSpecError):
        VehicleSpec("x", 0, (0.0, 0.0, 0.0), 5.0, 3.0)
    with pytest.raises(SimSpecError):
        VehicleSpec("x", 1, (0.0, math.nan, 0.0), 5.0, 3.0)
    with pytest.raises(SimSpecError):
        start_vehicles([specs[0], specs[0]])
    with pytest.raises(SimSpecError):
        start_vehicles([VehicleSpec("x", 15002, (0.0, 0.0, 0.0), -1.0, 3.0)])


@pytest.mark.integration
def test_many_vehicles_on_numbered_ports() -> None:
    clients = [Client() for _ in range(3)]
    specs = [
        VehicleSpec(f"uav{i}", c.port, (float(i), 0.0, 0.0), 5.0, 3.0, system_id=i + 1)
        for i, c in enumerate(clients)
    ]
    try:
        with start_vehicles(specs, time_scale=5.0) as running:
            deadline = time.monotonic() + 3.0
            systems: dict[int, set[int]] = {i: set() for i in range(3)}
            positions: dict[int, list[float]] = {i: [] for i in range(3)}
            while time.monotonic() < deadline and not all(positions.values()):
                for i, c in enumerate(clients):
                    for m in c.drain(wait_s=0.01):
                        if m.get_type() == "LOCAL_POSITION_NED":
                            positions[i].append(m.x)
                        systems[i].add(m.get_srcSystem())
            for i in range(3):
                assert systems[i] == {i + 1}
                assert positions[i] and set(positions[i]) == {float(i)}
            assert set(running.vehicles) == {"uav0", "uav1", "uav2"}
            snap = running.vehicles["uav1"].snapshot()
            assert snap.sim_s == pytest.approx(snap.link_s * 5.0, rel=0.05, abs=0.1)
    finally:
        for c in clients:
            c.close()


@pytest.mark.integration
def test_real_time_clock_scale() -> None:
    clock = RealTimeClock(time_scale=3.0)
    time.sleep(0.05)
    assert clock.sim_s() == pytest.approx(3.0 * clock.link_s(), rel=0.05)


@pytest.mark.integration
def test_sim_main_stops_cleanly_on_sigterm() -> None:
    client = Client()
    port = client.port
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    proc = subprocess.Popen(
        [sys.executable, "-m", "replay.sim.fleet", "--count", "2", "--base-port", str(client.port)],
        cwd=REPO,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        got = []
        deadline = time.monotonic() + 10.0
        while time.monotonic() < deadline and not of_type(got, "HEARTBEAT"):
            got.extend(client.drain(wait_s=0.1))
        assert of_type(got, "HEARTBEAT"), "no heartbeat from the simulator"
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
        client.close()
    assert proc.returncode == 0, err
    assert f"uav0: MAVSDK udpin://127.0.0.1:{port}" in out
    assert "uav1: 0 setpoints" in out
