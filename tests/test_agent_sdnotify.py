"""sd_notify over a real AF_UNIX datagram socket: path and abstract addresses, and no-op."""

from __future__ import annotations

import os
import socket
import uuid

import pytest

from agent.sdnotify import SdNotifier, socket_address, watchdog_interval_s


def _listener(address: str | bytes) -> socket.socket:
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(address)
    sock.settimeout(2.0)
    return sock


def test_notifications_reach_a_filesystem_socket(tmp_path) -> None:
    path = tmp_path / "notify"
    with _listener(str(path)) as sock:
        notifier = SdNotifier.from_environ({"NOTIFY_SOCKET": str(path)})
        assert notifier.enabled
        assert notifier.ready("up and running")
        assert sock.recv(4096) == b"READY=1\nSTATUS=up and running"
        assert notifier.watchdog()
        assert sock.recv(4096) == b"WATCHDOG=1"
        assert notifier.status("flying,\n  epoch 3")
        assert sock.recv(4096) == b"STATUS=flying, epoch 3"  # one line
        assert notifier.stopping()
        assert sock.recv(4096) == b"STOPPING=1"
        assert notifier.sent == 4 and notifier.errors == 0
        notifier.close()


def test_notifications_reach_an_abstract_socket() -> None:
    name = f"skein-test-{uuid.uuid4().hex}"
    assert socket_address(f"@{name}") == b"\0" + name.encode()
    with _listener(b"\0" + name.encode()) as sock:
        notifier = SdNotifier(f"@{name}")
        assert notifier.ready()
        assert sock.recv(4096) == b"READY=1"
        notifier.close()


def test_without_notify_socket_everything_is_a_no_op() -> None:
    notifier = SdNotifier.from_environ({})
    assert not notifier.enabled
    assert not notifier.ready() and not notifier.watchdog() and not notifier.stopping()
    assert notifier.sent == 0 and notifier.errors == 0
    assert notifier.watchdog_s is None


def test_a_vanished_socket_is_counted_not_raised(tmp_path) -> None:
    notifier = SdNotifier(str(tmp_path / "nobody-listens"))
    assert not notifier.ready()
    assert not notifier.watchdog()
    assert notifier.errors == 2 and notifier.sent == 0
    notifier.close()


@pytest.mark.parametrize(
    ("env", "expected"),
    [
        ({"WATCHDOG_USEC": "5000000"}, 5.0),
        ({"WATCHDOG_USEC": "5000000", "WATCHDOG_PID": str(os.getpid())}, 5.0),
        ({"WATCHDOG_USEC": "5000000", "WATCHDOG_PID": "1"}, None),  # another process's
        ({"WATCHDOG_USEC": "0"}, None),
        ({"WATCHDOG_USEC": "soon"}, None),
        ({}, None),
    ],
)
def test_watchdog_interval(env, expected) -> None:
    assert watchdog_interval_s(env) == expected
