"""MAVLink link hygiene: the simulated vehicle obeys only its commanders.

Lock-step: a second ground station's setpoints, mode changes and a forced disarm are
refused, acked DENIED, counted and reported in a STATUSTEXT. Live: a pymavlink "rogue
GCS" in its own process sends setpoints and a forced disarm to the running simulator
while an agent flies over MAVSDK and zenoh; the vehicle stays armed in offboard, the
rogue is counted, and the agent's AgentStatus reports it.
"""

from __future__ import annotations

import subprocess
import sys
import textwrap

import pytest
from pymavlink.dialects.v20 import common as mavlink

from comms.autopilot_reports import parse_refusal, refusal_text
from comms.messages import AgentStatus
from replay.sim.autopilot import Mode, PointMassAutopilot, VehicleLimits
from replay.sim.clock import LockStepClock
from replay.sim.commanders import DEFAULT_COMMANDERS, CommanderFilter
from replay.sim.mavlink_vehicle import MavlinkVehicle
from replay.sim.udp_link import UdpLink
from tests.agent_harness import eventually, flight, run
from tests.test_vehicle_sim import Client

ROGUE = 66
FORCE = 21196
VEL_ONLY = 2503  # velocity and yaw used: what MAVSDK's offboard velocity sends


def test_refusal_text_round_trips_and_fits_a_statustext() -> None:
    text = refusal_text(255, 123_456_789)
    assert len(text) <= 50 and parse_refusal(text) == (255, 123_456_789)
    assert parse_refusal(text + "\x00\x00") == (255, 123_456_789)
    for other in ("", "rejected commands", "rejected 1 commands from system 999",
                  "Takeoff detected", "rejected -1 commands from system 3"):
        assert parse_refusal(other) is None


def test_filter_counts_only_commands_from_others() -> None:
    f = CommanderFilter((1, 255))
    assert f.allows("COMMAND_LONG", 1) and f.allows("SET_MODE", 255)
    assert f.allows("HEARTBEAT", ROGUE) and f.allows("PARAM_REQUEST_LIST", ROGUE)
    assert not f.allows("COMMAND_LONG", ROGUE) and not f.allows("PARAM_SET", ROGUE)
    assert not f.allows("SET_POSITION_TARGET_LOCAL_NED", 7)
    assert f.refused == {ROGUE: 2, 7: 1}
    assert f.due_announcements(0.0) == [refusal_text(ROGUE, 2), refusal_text(7, 1)]
    assert f.due_announcements(0.5) == []  # nothing new
    f.allows("COMMAND_LONG", ROGUE)
    assert f.due_announcements(0.5) == []  # new, but within the period
    assert f.due_announcements(1.0) == [refusal_text(ROGUE, 3)]
    with pytest.raises(ValueError):
        CommanderFilter((0,))


class _Rig:
    def __init__(self) -> None:
        self.gcs = Client()  # system 255: the ground station, a commander by default
        self.rogue = Client()
        self.rogue.mav = mavlink.MAVLink(None, srcSystem=ROGUE, srcComponent=190)
        model = PointMassAutopilot((0.0, 0.0, 0.0), VehicleLimits(5.0, 3.0), {})
        link = UdpLink(f"udpout:127.0.0.1:{self.gcs.port}")
        self.gcs.peer = self.rogue.peer = link.local_address
        self.vehicle = MavlinkVehicle(model, link, LockStepClock())

    def run(self, seconds: float) -> list[mavlink.MAVLink_message]:
        got = []
        for _ in range(round(seconds / 0.05)):
            self.vehicle.step(0.05)
            got.extend(self.gcs.drain())
        return got

    def close(self) -> None:
        self.vehicle.close()
        self.gcs.close()
        self.rogue.close()


def _command(client: Client, command: int, *p: float) -> None:
    params = [*p, *([0.0] * (7 - len(p)))]
    client.send(client.mav.command_long_encode(1, 1, command, 0, *params))


def test_a_second_gcs_is_refused_counted_and_reported() -> None:
    rig = _Rig()
    try:
        rig.run(0.5)
        _command(rig.gcs, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)
        _command(rig.gcs, mavlink.MAV_CMD_NAV_TAKEOFF, *([float("nan")] * 7))
        rig.run(8.0)
        assert rig.vehicle.model.armed
        before = rig.vehicle.snapshot()
        got: list[mavlink.MAVLink_message] = []
        for _ in range(20):
            rig.rogue.send(rig.rogue.mav.set_position_target_local_ned_encode(
                0, 1, 1, mavlink.MAV_FRAME_LOCAL_NED, VEL_ONLY, 0, 0, 0, 5.0, 0, 0, 0, 0, 0,
                0, 0))
            _command(rig.rogue, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, FORCE)
            rig.rogue.send(rig.rogue.mav.set_mode_encode(
                1, mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, Mode.LAND.custom_mode))
            got += rig.run(0.1)
        got += rig.run(1.5)
        # The vehicle answers on its link (it does not learn the rogue's address).
        acks = [m for m in got if m.get_type() == "COMMAND_ACK" and m.target_system == ROGUE]
        snap = rig.vehicle.snapshot()
        assert snap.armed and snap.mode is before.mode  # still flying as before
        assert abs(snap.velocity_ned_m_s[0]) < 0.1  # the rogue's 5 m/s north never applied
        stats = rig.vehicle.stats
        assert stats.foreign_commands == {ROGUE: 60} and stats.setpoints_received == 0
        assert len(acks) == 20 and all(a.result == mavlink.MAV_RESULT_DENIED for a in acks)
        texts = [m.text for m in rig.run(0.1) + got if m.get_type() == "STATUSTEXT"]
        assert any(parse_refusal(t) == (ROGUE, 60) for t in texts), texts
        # The ground station still commands it.
        _command(rig.gcs, mavlink.MAV_CMD_NAV_LAND)
        rig.run(0.5)
        assert rig.vehicle.model.mode is Mode.LAND
    finally:
        rig.close()


ROGUE_SCRIPT = textwrap.dedent("""
    import sys, time
    from pymavlink import mavutil
    m = mavutil.mavlink_connection(sys.argv[1], source_system=int(sys.argv[2]),
                                   source_component=190)
    mav = m.mav
    sent = 0
    end = time.monotonic() + float(sys.argv[3])
    while time.monotonic() < end:
        mav.heartbeat_send(mavutil.mavlink.MAV_TYPE_GCS, mavutil.mavlink.MAV_AUTOPILOT_INVALID,
                           0, 0, 0)
        mav.set_position_target_local_ned_send(
            0, 1, 1, mavutil.mavlink.MAV_FRAME_LOCAL_NED, 2503,
            0, 0, 0, 0.0, 8.0, 0, 0, 0, 0, 0, 0)
        mav.command_long_send(1, 1, mavutil.mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0,
                              0, 21196, 0, 0, 0, 0, 0)
        sent += 2
        time.sleep(0.05)
    print(sent)
""")


@pytest.mark.integration
@pytest.mark.slow
def test_rogue_gcs_process_cannot_steer_or_disarm_a_flying_vehicle(tmp_path) -> None:
    assert 1 in DEFAULT_COMMANDERS  # the agent's MAVSDK (companion computer) commands it

    async def body() -> None:
        async with flight(tmp_path, time_scale=2.0) as f:
            await f.send(f.assignment(1, ["wp1", "wp2", "wp3"]))
            await eventually(lambda: f.speed() > 1.0, 15.0, "under way")
            host, port = f.sim.link.local_address
            rogue = subprocess.Popen(
                [sys.executable, "-c", ROGUE_SCRIPT, f"udpout:{host}:{port}", str(ROGUE), "3"],
                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
            try:
                await eventually(lambda: rogue.poll() is not None, 30.0, "rogue done")
            finally:
                if rogue.poll() is None:
                    rogue.kill()
            out, err = rogue.communicate()
            assert rogue.returncode == 0, err
            snap = f.sim.snapshot()
            assert snap.armed and snap.mode is Mode.OFFBOARD  # never disarmed, never left
            refused = f.sim.stats.foreign_commands.get(ROGUE, 0)
            assert refused == int(out.strip()) >= 20  # every one refused and counted

            def reported() -> bool:
                statuses = [m for m in f.messages("status") if isinstance(m, AgentStatus)]
                return bool(statuses) and statuses[-1].foreign_commands >= refused
            await eventually(reported, 10.0, "agent reports the second commander")
            assert f.agent.vehicle is not None
            assert f.agent.vehicle.telemetry.foreign_commands.get(ROGUE, 0) >= refused
            # The flight goes on: the agent still reaches its waypoints.
            await eventually(lambda: len(f.agent.route.visited) >= 1, 60.0, "a waypoint")

    run(body, timeout_s=150.0)
