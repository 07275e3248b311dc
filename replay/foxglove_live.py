"""Sinks of the live scene (replay.live_scene): foxglove-sdk's WebSocket server for the
Foxglove app, and an MCAP file with the same topics, schemas and payloads.

    server = SceneServer(host="127.0.0.1", port=8765)   # Foxglove: ws://localhost:8765
    server.publish(scene.frame(time.time_ns()), time.time_ns())
    server.close()

Both carry JSON payloads under the published Foxglove JSON schemas (vendored in
replay/schemas/foxglove, built by replay.foxglove), so a recording and the live view
open in the same layout. The server runs in its own foxglove-sdk `Context` (its
channels are its own, not the SDK's global ones) and binds to loopback unless told
otherwise: the scene is readable by anyone who can reach the port, with no
authentication (put it behind an SSH tunnel to watch from another host).
"""

from __future__ import annotations

import os
from collections.abc import Iterable
from pathlib import Path
from typing import Protocol

import foxglove

from replay.live_scene import SceneMessage, schema_bytes
from replay.recorder import IfExists, Recorder

DEFAULT_HOST = "127.0.0.1"
DEFAULT_PORT = 8765
SUBPROTOCOL = "foxglove.sdk.v1"
"""The WebSocket subprotocol foxglove-sdk's server speaks (the Foxglove WebSocket protocol)."""


class SceneServerError(RuntimeError):
    """The WebSocket server could not start (port taken, bad host)."""


class SceneSink(Protocol):
    def publish(self, messages: Iterable[SceneMessage], log_time_ns: int) -> None: ...

    def idle(self) -> bool:
        """Nobody would see a frame now (a server with no subscriber)."""
        ...

    def close(self) -> None: ...


class SceneServer:
    """foxglove-sdk's WebSocket server with one JSON channel per scene topic."""

    def __init__(self, *, host: str = DEFAULT_HOST, port: int = DEFAULT_PORT,
                 name: str = "skein") -> None:
        self._context = foxglove.Context()
        try:
            self._server = foxglove.start_server(name=name, host=host, port=port,
                                                 context=self._context)
        except Exception as exc:  # the SDK raises its own error types (RuntimeError, ...)
            raise SceneServerError(f"cannot serve the live scene on {host}:{port}: "
                                   f"{exc}") from None
        self.host = host
        self._channels: dict[str, foxglove.Channel] = {}
        self._closed = False

    @property
    def port(self) -> int:
        """The port listened on (the system's choice when asked for port 0)."""
        return int(self._server.port)

    @property
    def url(self) -> str:
        return f"ws://{self.host}:{self.port}"

    def _channel(self, topic: str, schema_name: str) -> foxglove.Channel:
        channel = self._channels.get(topic)
        if channel is None:
            schema = foxglove.Schema(name=schema_name, encoding="jsonschema",
                                     data=schema_bytes(schema_name))
            channel = foxglove.Channel(topic, schema=schema, message_encoding="json",
                                       context=self._context)
            self._channels[topic] = channel
        return channel

    def idle(self) -> bool:
        """No client subscribes to any channel (channels exist once a frame was sent)."""
        return bool(self._channels) and not any(c.has_sinks() for c in self._channels.values())

    def publish(self, messages: Iterable[SceneMessage], log_time_ns: int) -> None:
        """Send the messages to every client subscribed to their topics."""
        if self._closed:
            return
        for m in messages:
            self._channel(m.topic, m.schema_name).log(m.payload, log_time=log_time_ns)

    def close(self) -> None:
        """Stop the server (idempotent)."""
        if self._closed:
            return
        self._closed = True
        for channel in self._channels.values():
            channel.close()
        self._server.stop()


class SceneRecording:
    """The live scene written to an MCAP file (replay.recorder), topics registered as
    they first appear."""

    def __init__(self, path: str | os.PathLike[str], *, source: str = "skein monitor",
                 if_exists: IfExists = IfExists.NEW_NAME) -> None:
        self._recorder = Recorder(Path(path), metadata={"skein.scene": {"source": source}},
                                  if_exists=if_exists, background_flush=True,
                                  chunk_size=64 * 1024)
        self._topics: set[str] = set()

    @property
    def path(self) -> Path:
        return self._recorder.path

    def idle(self) -> bool:
        return False

    def publish(self, messages: Iterable[SceneMessage], log_time_ns: int) -> None:
        for m in messages:
            if m.topic not in self._topics:
                self._recorder.register(m.topic, m.schema_name, schema_bytes(m.schema_name))
                self._topics.add(m.topic)
            self._recorder.write(m.topic, log_time_ns, m.payload)

    def close(self) -> None:
        self._recorder.close()


__all__ = [
    "DEFAULT_HOST",
    "DEFAULT_PORT",
    "SUBPROTOCOL",
    "SceneRecording",
    "SceneServer",
    "SceneServerError",
    "SceneSink",
]
