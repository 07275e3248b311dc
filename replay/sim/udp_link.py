"""One non-blocking UDP socket for a simulated vehicle, addressed like pymavlink.

- `udpout:HOST:PORT` (the default for the simulator): send to HOST:PORT, where
  MAVSDK listens (`udpin://HOST:PORT`), from an ephemeral port on the same
  host; MAVSDK answers to that source address, so replies come back on this
  socket.
- `udpin:HOST:PORT`: listen on HOST:PORT and answer whoever sent last (for a
  MAVSDK connected with `udpout://HOST:PORT`). Nothing is sent until a first
  datagram arrives.

`corked()` gathers what is sent inside it into as few datagrams as fit `MAX_BATCH_BYTES`
(MAVLink over UDP may carry several messages a datagram; MAVSDK and pymavlink parse them
all, in order): the simulator's telemetry of one round (position, global position,
attitude ... due at the same tick) goes out in one system call instead of one each,
which halves the sends of the simulator and the wake-ups of every receiver.
"""

from __future__ import annotations

import contextlib
import socket
from collections.abc import Iterator
from dataclasses import dataclass

_MAX_DATAGRAM = 65535
MAX_BATCH_BYTES = 1200
"""Largest datagram `corked()` makes of several messages [bytes]: under the 1500-byte MTU
of a real link, and within MAVSDK's receive buffer. A message alone is sent as it is."""


class LinkUrlError(ValueError):
    """A link address is not `udpin:HOST:PORT` or `udpout:HOST:PORT`."""


@dataclass(frozen=True)
class LinkAddress:
    """A parsed `udpin:` / `udpout:` address."""

    direction: str  # "udpin" or "udpout"
    host: str
    port: int

    @classmethod
    def parse(cls, url: str) -> LinkAddress:
        scheme, sep, rest = url.partition(":")
        host, sep2, port_text = rest.rpartition(":")
        if scheme not in ("udpin", "udpout") or not sep or not sep2 or not host:
            raise LinkUrlError(f"link address must be udpin:HOST:PORT or udpout:HOST:PORT: {url!r}")
        try:
            port = int(port_text)
        except ValueError:
            raise LinkUrlError(f"port in {url!r} is not a number") from None
        if not 0 <= port <= 65535 or (scheme == "udpout" and port == 0):
            raise LinkUrlError(f"port in {url!r} is out of range")
        return cls(scheme, host, port)

    def __str__(self) -> str:
        return f"{self.direction}:{self.host}:{self.port}"


class UdpLink:
    """A UDP socket with a peer: fixed for `udpout`, the last sender for `udpin`."""

    def __init__(self, url: str) -> None:
        self.address = LinkAddress.parse(url)
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._sock.setblocking(False)
        self.send_errors = 0
        self.datagrams_sent = 0
        self._batch: list[bytes] | None = None
        self._batch_bytes = 0
        if self.address.direction == "udpout":
            self._sock.bind((self.address.host, 0))
            self.peer: tuple[str, int] | None = (self.address.host, self.address.port)
        else:
            self._sock.bind((self.address.host, self.address.port))
            self.peer = None

    @property
    def local_address(self) -> tuple[str, int]:
        host, port = self._sock.getsockname()[:2]
        return (str(host), int(port))

    def fileno(self) -> int:
        return self._sock.fileno()

    def receive_all(self) -> list[bytes]:
        """Every datagram waiting on the socket, without blocking."""
        out: list[bytes] = []
        while True:
            try:
                data, sender = self._sock.recvfrom(_MAX_DATAGRAM)
            except (BlockingIOError, InterruptedError):
                return out
            except ConnectionRefusedError:  # an ICMP error from an earlier send
                continue
            if self.address.direction == "udpin":
                self.peer = (sender[0], sender[1])
            out.append(data)

    def send(self, data: bytes) -> bool:
        """Send to the peer (corked: queue it for the batch); False if there is no peer yet
        or the send failed."""
        if self.peer is None:
            return False
        batch = self._batch
        if batch is None:
            return self._sendto(data)
        if batch and self._batch_bytes + len(data) > MAX_BATCH_BYTES:
            self._flush()
        self._batch_bytes += len(data)
        batch.append(data)
        return True

    @contextlib.contextmanager
    def corked(self) -> Iterator[None]:
        """Inside it, `send` queues; on leaving, the queue goes out in as few datagrams as
        fit `MAX_BATCH_BYTES`, in order. Not re-entrant (an inner one is a no-op)."""
        if self._batch is not None:
            yield
            return
        self._batch, self._batch_bytes = [], 0
        try:
            yield
        finally:
            self._flush()
            self._batch = None

    def _flush(self) -> None:
        batch = self._batch
        if batch:
            data = batch[0] if len(batch) == 1 else b"".join(batch)
            batch.clear()
            self._batch_bytes = 0
            self._sendto(data)

    def _sendto(self, data: bytes) -> bool:
        peer = self.peer
        if peer is None:
            return False
        try:
            self._sock.sendto(data, peer)
        except OSError:
            self.send_errors += 1
            return False
        self.datagrams_sent += 1
        return True

    def close(self) -> None:
        self._sock.close()
