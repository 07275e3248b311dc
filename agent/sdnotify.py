"""systemd's notify protocol (sd_notify(3)), without libsystemd.

A service with `Type=notify` gets `$NOTIFY_SOCKET`: an AF_UNIX datagram socket,
a filesystem path or, when it starts with `@`, a name in the abstract namespace.
Each datagram is newline-separated `KEY=VALUE` assignments: `READY=1` once the
service is up, `WATCHDOG=1` at least every `WatchdogSec` (systemd passes it in
microseconds as `$WATCHDOG_USEC`, for the process `$WATCHDOG_PID`), `STOPPING=1`
on the way down, `STATUS=...` a line for `systemctl status`.

Without `$NOTIFY_SOCKET` every call is a no-op. A send that fails is counted and
logged once, never raised: a service must not die because its supervisor's
socket went away.
"""

from __future__ import annotations

import logging
import os
import socket
from collections.abc import Mapping

_log = logging.getLogger(__name__)


def socket_address(value: str) -> str | bytes:
    """The `sendto` address for a `$NOTIFY_SOCKET` value (`@name` is abstract)."""
    if value.startswith("@"):
        return b"\0" + value[1:].encode()
    return value


def watchdog_interval_s(environ: Mapping[str, str], pid: int | None = None) -> float | None:
    """`$WATCHDOG_USEC` in seconds when it is meant for this process, else None."""
    usec = environ.get("WATCHDOG_USEC", "")
    owner = environ.get("WATCHDOG_PID", "")
    if not usec:
        return None
    try:
        value = int(usec)
        if owner and int(owner) != (os.getpid() if pid is None else pid):
            return None
    except ValueError:
        return None
    return value / 1e6 if value > 0 else None


class SdNotifier:
    """Sends notifications to one notify socket (or nowhere)."""

    def __init__(self, address: str | None, watchdog_s: float | None = None) -> None:
        self.address = address or None
        self.watchdog_s = watchdog_s
        self.sent = 0
        self.errors = 0
        self._socket: socket.socket | None = None

    @classmethod
    def from_environ(cls, environ: Mapping[str, str] | None = None) -> SdNotifier:
        """From `$NOTIFY_SOCKET`, `$WATCHDOG_USEC` and `$WATCHDOG_PID` (default: os.environ)."""
        env = os.environ if environ is None else environ
        return cls(env.get("NOTIFY_SOCKET") or None, watchdog_interval_s(env))

    @property
    def enabled(self) -> bool:
        return self.address is not None

    def notify(self, *assignments: str) -> bool:
        """Send `KEY=VALUE` lines in one datagram; True if sent, False if disabled or failed."""
        if self.address is None:
            return False
        payload = "\n".join(assignments).encode()
        try:
            if self._socket is None:
                self._socket = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
                self._socket.setblocking(False)
            self._socket.sendto(payload, socket_address(self.address))
        except OSError as exc:
            self.errors += 1
            if self.errors == 1:
                _log.warning("sd_notify to %s failed: %s", self.address, exc)
            return False
        self.sent += 1
        return True

    def ready(self, status: str | None = None) -> bool:
        return self.notify("READY=1", *([f"STATUS={status}"] if status else []))

    def watchdog(self) -> bool:
        return self.notify("WATCHDOG=1")

    def stopping(self, status: str | None = None) -> bool:
        return self.notify("STOPPING=1", *([f"STATUS={status}"] if status else []))

    def status(self, text: str) -> bool:
        return self.notify(f"STATUS={' '.join(text.split())}")

    def close(self) -> None:
        if self._socket is not None:
            self._socket.close()
            self._socket = None


__all__ = ["SdNotifier", "socket_address", "watchdog_interval_s"]
