"""A tiny ground station for tests and demos: the operator's side of a vehicle's GCS link.

    with GroundStation(port) as gcs:          # where `skein sim --gcs-base-port` sends
        gcs.wait_heartbeat()
        assert gcs.set_mode(OperatorMode.HOLD) is CommandResult.ACCEPTED

It listens on ``udp 127.0.0.1:PORT`` (as QGroundControl on 14550), learns the vehicle from
its heartbeats and answers to it, speaking MAVLink 2 as system 255 (QGroundControl's, a
default commander of the simulated vehicle: `replay.sim.commanders`), component 190
(MAV_COMP_ID_MISSIONPLANNER). A mode change is ``MAV_CMD_DO_SET_MODE`` with PX4's custom
main / sub mode, answered by a COMMAND_ACK. Blocking, with timeouts; one thread.
"""

from __future__ import annotations

import select
import time
from types import TracebackType

from pymavlink.dialects.v20 import common as mavlink

from replay.sim.autopilot import CommandResult, Mode
from replay.sim.commanders import DEFAULT_GCS_SYSTEM_ID
from replay.sim.operator import OperatorMode
from replay.sim.udp_link import UdpLink

GCS_COMPONENT_ID = mavlink.MAV_COMP_ID_MISSIONPLANNER


class GroundStationError(RuntimeError):
    """No vehicle heard, or no answer in time."""


class GroundStation:
    """One ground-station link, listening on `port` (loopback by default)."""

    def __init__(self, port: int, host: str = "127.0.0.1",
                 system_id: int = DEFAULT_GCS_SYSTEM_ID) -> None:
        self.link = UdpLink(f"udpin:{host}:{port}")
        self._mav = mavlink.MAVLink(None, srcSystem=system_id, srcComponent=GCS_COMPONENT_ID)
        self._mav.robust_parsing = True
        self.vehicle_system: int | None = None
        self.last_heartbeat: mavlink.MAVLink_heartbeat_message | None = None
        self.status_texts: list[str] = []

    @property
    def system_id(self) -> int:
        """The MAVLink system id it sends as."""
        return int(self._mav.srcSystem)

    @system_id.setter
    def system_id(self, value: int) -> None:
        if not 1 <= value <= 255:
            raise ValueError(f"system_id must be in 1..255, got {value}")
        self._mav.srcSystem = value

    def __enter__(self) -> GroundStation:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()

    def close(self) -> None:
        self.link.close()

    def _read(self, timeout_s: float) -> list[mavlink.MAVLink_message]:
        ready, _, _ = select.select([self.link], [], [], max(timeout_s, 0.0))
        out: list[mavlink.MAVLink_message] = []
        if not ready:
            return out
        for data in self.link.receive_all():
            for msg in self._mav.parse_buffer(data) or []:
                kind = msg.get_type()
                if kind == "HEARTBEAT" and msg.autopilot == mavlink.MAV_AUTOPILOT_PX4:
                    self.vehicle_system = msg.get_srcSystem()
                    self.last_heartbeat = msg
                elif kind == "STATUSTEXT":
                    self.status_texts.append(str(msg.text).rstrip("\x00"))
                out.append(msg)
        return out

    def wait_for(self, kind: str, timeout_s: float) -> mavlink.MAVLink_message:
        """The next message of type `kind`; GroundStationError after `timeout_s`."""
        deadline = time.monotonic() + timeout_s
        while (left := deadline - time.monotonic()) > 0:
            for msg in self._read(min(left, 0.1)):
                if msg.get_type() == kind:
                    return msg
        raise GroundStationError(f"no {kind} within {timeout_s:g} s")

    def wait_heartbeat(self, timeout_s: float = 5.0) -> int:
        """Wait for the vehicle's heartbeat; its system id."""
        deadline = time.monotonic() + timeout_s
        while self.vehicle_system is None and time.monotonic() < deadline:
            self.wait_for("HEARTBEAT", deadline - time.monotonic())
        if self.vehicle_system is None:
            raise GroundStationError(f"no PX4 heartbeat within {timeout_s:g} s")
        return self.vehicle_system

    def mode(self) -> Mode | None:
        """The vehicle's mode in its latest heartbeat (None before one, or unknown)."""
        hb = self.last_heartbeat
        return None if hb is None else Mode.from_custom_mode(hb.custom_mode)

    def command(self, command: int, *params: float, timeout_s: float = 3.0) -> CommandResult:
        """Send COMMAND_LONG `command` (up to 7 params) and wait for its COMMAND_ACK."""
        if len(params) > 7:
            raise ValueError("COMMAND_LONG has 7 parameters")
        target = self.wait_heartbeat(timeout_s)
        p = [*params, *([0.0] * (7 - len(params)))]
        msg = self._mav.command_long_encode(target, 1, command, 0, *p)
        self.link.send(msg.pack(self._mav))
        deadline = time.monotonic() + timeout_s
        while (left := deadline - time.monotonic()) > 0:
            for reply in self._read(min(left, 0.1)):
                if reply.get_type() == "COMMAND_ACK" and reply.command == command:
                    return CommandResult(reply.result)
        raise GroundStationError(f"no COMMAND_ACK for command {command} within {timeout_s:g} s")

    def set_mode(self, mode: OperatorMode | Mode, timeout_s: float = 3.0) -> CommandResult:
        """MAV_CMD_DO_SET_MODE to PX4's custom mode for `mode`; the vehicle's answer."""
        target = mode.autopilot_mode if isinstance(mode, OperatorMode) else mode
        main, sub = target.value
        return self.command(mavlink.MAV_CMD_DO_SET_MODE,
                            float(mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED), float(main),
                            float(sub), timeout_s=timeout_s)
