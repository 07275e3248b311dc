"""The simulator's corked sends (replay.sim.udp_link.UdpLink.corked): the messages of one
round go out in as few datagrams as fit, in order, and parse back as the same messages;
the fleet runner sends a vehicle's telemetry that way."""

from __future__ import annotations

import socket
import time

from pymavlink.dialects.v20 import common as mavlink

from replay.sim.fleet import VehicleSpec, start_vehicles
from replay.sim.udp_link import MAX_BATCH_BYTES, UdpLink


def _receiver() -> socket.socket:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    s.settimeout(2.0)
    return s


def _drain(s: socket.socket) -> list[bytes]:
    s.setblocking(False)
    out = []
    while True:
        try:
            out.append(s.recv(65535))
        except BlockingIOError:
            return out


def test_corked_sends_batch_in_order_and_split_at_the_size_limit() -> None:
    rx = _receiver()
    link = UdpLink(f"udpout:127.0.0.1:{rx.getsockname()[1]}")
    mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    try:
        packets = [mav.statustext_encode(6, f"m{i}-{'x' * 40}".encode()).pack(mav)
                   for i in range(40)]
        assert link.send(packets[0])  # uncorked: one datagram each
        with link.corked():
            with link.corked():  # an inner one changes nothing
                for p in packets[1:4]:
                    assert link.send(p)
            assert _drain(rx) == [packets[0]]  # a small batch waits for the end ...
        assert _drain(rx) == [b"".join(packets[1:4])]  # ... and goes out as one datagram
        with link.corked():  # a large one goes out whenever the next would not fit
            for p in packets[1:]:
                assert link.send(p)
        datagrams = _drain(rx)
        assert b"".join(datagrams) == b"".join(packets[1:])
        assert all(len(d) <= MAX_BATCH_BYTES for d in datagrams)
        total = sum(len(p) for p in packets[1:])
        assert total > MAX_BATCH_BYTES
        assert 2 <= len(datagrams) <= total // (MAX_BATCH_BYTES - 80) + 1
        assert link.datagrams_sent == 2 + len(datagrams)
        parser = mavlink.MAVLink(None)
        texts = [m.text for d in datagrams for m in parser.parse_buffer(d) or []]
        assert texts == [f"m{i}-{'x' * 40}" for i in range(1, 40)]
    finally:
        link.close()
        rx.close()


def test_fleet_runner_sends_each_rounds_telemetry_in_one_datagram() -> None:
    rx = _receiver()
    spec = VehicleSpec(uav_id="u1", port=rx.getsockname()[1], start_ned_m=(0.0, 0.0, 0.0),
                       v_max_m_s=5.0, a_max_m_s2=2.5)
    with start_vehicles([spec]):
        time.sleep(0.3)
        _drain(rx)
        time.sleep(2.0)
        datagrams = _drain(rx)
    parser = mavlink.MAVLink(None)
    counts: dict[str, int] = {}
    for d in datagrams:
        for m in parser.parse_buffer(d) or []:
            counts[m.get_type()] = counts.get(m.get_type(), 0) + 1
    rx.close()
    # the streams at their rates (30 Hz position, 10 Hz global position and attitude ...)
    assert 50 <= counts["LOCAL_POSITION_NED"] <= 65
    assert 17 <= counts["GLOBAL_POSITION_INT"] <= 23 and 17 <= counts["ATTITUDE"] <= 23
    messages = sum(counts.values())
    # ... in fewer datagrams than messages: those due together share one
    assert len(datagrams) < 0.75 * messages, (len(datagrams), messages)
