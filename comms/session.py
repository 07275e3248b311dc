"""A zenoh session bound to one swarm: publish messages, receive them decoded in asyncio.

    with SwarmSession.open("zenoh.json5", swarm="demo") as comms:
        token = comms.announce_uav("uav1")
        comms.publish(state)                       # key chosen from the message
        async with comms.subscription(comms.keys.all_uavs(KeyKind.UAV_PLAN)) as plans:
            async for received in plans:           # Received(key, message, payload)
                ...

Samples are decoded on zenoh's callback thread (off the event loop); a payload the
`Decoder` refuses is counted there and never reaches the loop. Good messages are handed
to the loop with `call_soon_threadsafe`. Publishing never blocks on congestion (zenoh's
DROP policy) and nothing is cached for late joiners: senders re-send what must not be
missed (the leader its assignments, agents their state with the visited waypoints).

A subscription may be thinned (`min_interval_s`): of the good messages on one key, those
arriving sooner than that after the last one delivered are not handed to the loop
(counted in `SwarmSession.thinned`). Every payload is still decoded first, so a malformed
or lying one is dropped and counted as on any other subscription; what thinning saves
is the hand-over and the handling on the loop. An agent takes its peers' states so, at
the rate every agent must cope with anyway (the lowest state rate, 5 Hz), rather than
at each one's publication rate.

Close the session (context manager or `close()`): zenoh keeps a process with declared
callback subscribers alive at exit otherwise.
"""

from __future__ import annotations

import asyncio
import contextlib
import inspect
import os
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import zenoh

from comms.bridge import Subscription, post, running_loop
from comms.codec import Decoder, DropReason, encode
from comms.config import CommsConfigError, as_config, zenoh_error_text
from comms.keys import KeyExprError, KeyKind, SwarmKeys, parse_key
from comms.liveliness import LivelinessEvent, event_from_sample
from comms.messages import Message


class CommsError(RuntimeError):
    """A zenoh operation failed (session closed, refused declaration, ...)."""


@dataclass(frozen=True)
class Received:
    """A decoded message with the key it came on and its payload exactly as received."""

    key: str
    message: Message
    payload: bytes


THIN_TOLERANCE = 0.75
"""A thinned key takes a sample once this fraction of `min_interval_s` has passed since the
last one taken: samples published at exactly the interval, arriving with some jitter, are
all taken (at 10 Hz thinned to 5 Hz, one in two)."""
THIN_MAX_KEYS = 4096
"""Keys a thinner remembers; past that it forgets them all (a flood of made-up keys costs
memory nowhere, at worst one more sample decoded per key)."""


class Thinner:
    """Per key, whether a sample arriving now is due (`due`) and when one was last taken
    (`taken`); thread-safe (zenoh calls from its threads). Times: `time.monotonic()`."""

    def __init__(self, min_interval_s: float, clock: Callable[[], float] = time.monotonic
                 ) -> None:
        if not (min_interval_s > 0 and min_interval_s < float("inf")):
            raise ValueError(f"min_interval_s must be finite and > 0, got {min_interval_s!r}")
        self.min_interval_s = min_interval_s
        self._gap_s = THIN_TOLERANCE * min_interval_s
        self._clock = clock
        self._last: dict[str, float] = {}
        self._lock = threading.Lock()
        self.skipped = 0

    def due(self, key: str) -> bool:
        """Whether a good message on `key` arriving now is to be delivered (else counted
        skipped)."""
        now = self._clock()
        with self._lock:
            last = self._last.get(key)
            if last is not None and now - last < self._gap_s:
                self.skipped += 1
                return False
            return True

    def taken(self, key: str) -> None:
        """A message on `key` was delivered: the next one waits."""
        now = self._clock()
        with self._lock:
            if len(self._last) >= THIN_MAX_KEYS and key not in self._last:
                self._last.clear()
            self._last[key] = now


# (priority, express) per key kind; congestion control is DROP for all: never block.
_QOS: dict[KeyKind, tuple[zenoh.Priority, bool]] = {
    KeyKind.ASSIGNMENT: (zenoh.Priority.INTERACTIVE_HIGH, True),
    KeyKind.UAV_VISIT: (zenoh.Priority.INTERACTIVE_HIGH, True),
    KeyKind.UAV_STATE: (zenoh.Priority.DATA_HIGH, True),
    KeyKind.UAV_PLAN: (zenoh.Priority.DATA_HIGH, True),
    KeyKind.UAV_OBSTACLE: (zenoh.Priority.DATA, False),
    KeyKind.OBSTACLE_MAP: (zenoh.Priority.DATA, False),
    KeyKind.UAV_STATUS: (zenoh.Priority.DATA_LOW, False),
}


def _matching(publisher: zenoh.Publisher) -> bool:
    """Whether a publisher has a matching subscriber. (zenoh 1.10's type stub says
    `matching_status` is a bool; at run time it is a MatchingStatus.)"""
    status: Any = publisher.matching_status
    return bool(getattr(status, "matching", status))


class Handle:
    """A declared zenoh entity (subscriber, token, ...); `close()` undeclares it."""

    def __init__(self, entity: Any, owner: SwarmSession | None = None, key: str = "") -> None:
        self._entity = entity
        self._owner = owner
        self.key = key
        self._closed = False

    @property
    def closed(self) -> bool:
        return self._closed

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        if self._owner is not None:
            self._owner._forget(self)
        with contextlib.suppress(zenoh.ZError):  # the session closed first: nothing to undo
            self._entity.undeclare()

    def __enter__(self) -> Handle:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()


class SwarmSession:
    """One zenoh session, the key layout of one swarm, and one counting Decoder."""

    def __init__(self, session: zenoh.Session, swarm: str, *, decoder: Decoder | None = None):
        self.keys = SwarmKeys(swarm)
        self.swarm = self.keys.swarm
        self.zenoh = session
        self.decoder = decoder if decoder is not None else Decoder(swarm=self.swarm)
        self._lock = threading.Lock()
        self._handles: list[Handle] = []
        self._publishers: dict[str, zenoh.Publisher] = {}
        self._thinners: list[Thinner] = []
        self._closed = False

    @classmethod
    def open(
        cls,
        config: zenoh.Config | Mapping[str, Any] | str | os.PathLike[str],
        swarm: str,
        *,
        decoder: Decoder | None = None,
    ) -> SwarmSession:
        """Open a session from a zenoh.Config, a settings mapping or a config file path."""
        zconfig = as_config(config)
        SwarmKeys(swarm)  # check the id before opening anything
        try:
            session = zenoh.open(zconfig)
        except zenoh.ZError as error:
            raise CommsConfigError(
                f"zenoh could not open a session: {zenoh_error_text(error)}"
            ) from None
        return cls(session, swarm, decoder=decoder)

    # --- lifecycle ---

    @property
    def closed(self) -> bool:
        return self._closed

    def close(self) -> None:
        """Undeclare everything declared through this object, then close the session."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            handles, self._handles = self._handles, []
            publishers, self._publishers = list(self._publishers.values()), {}
        for handle in handles:
            handle.close()
        for publisher in publishers:
            with contextlib.suppress(zenoh.ZError):
                publisher.undeclare()  # type: ignore[no-untyped-call]  # zenoh: untyped
        self.zenoh.close()  # type: ignore[no-untyped-call]  # zenoh: untyped

    def __enter__(self) -> SwarmSession:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    def _check_open(self) -> None:
        if self._closed:
            raise CommsError("the swarm session is closed")

    def _track(self, handle: Handle) -> Handle:
        with self._lock:
            if self._closed:
                handle._owner = None
                handle.close()
                raise CommsError("the swarm session is closed")
            self._handles.append(handle)
        return handle

    def _forget(self, handle: Handle) -> None:
        with self._lock:
            if handle in self._handles:
                self._handles.remove(handle)

    # --- peers ---

    def peers(self) -> list[str]:
        """Zenoh ids of the peers this session is connected to."""
        return [str(zid) for zid in self.zenoh.info.peers_zid()]

    def routers(self) -> list[str]:
        return [str(zid) for zid in self.zenoh.info.routers_zid()]

    async def wait_for_peers(self, count: int = 1, timeout_s: float = 5.0) -> bool:
        """Wait (polling) until at least `count` peers or routers are connected."""
        deadline = time.monotonic() + timeout_s
        while len(self.peers()) + len(self.routers()) < count:
            if time.monotonic() >= deadline:
                return False
            await asyncio.sleep(0.02)
        return True

    async def wait_for_subscribers(self, key: str, timeout_s: float = 5.0) -> bool:
        """Wait (polling) until some subscriber, local or remote, matches data key `key`:
        a message published earlier would reach nobody."""
        self._check_open()
        info = parse_key(key)
        if info.message_type is None:
            raise KeyExprError(f"not a data key: {key!r}")
        publisher = self._publisher(key, info.kind, info.message_type.SCHEMA_NAME)
        deadline = time.monotonic() + timeout_s
        while not _matching(publisher):
            if time.monotonic() >= deadline:
                return False
            await asyncio.sleep(0.01)
        return True

    # --- publishing ---

    def publish(self, message: Message, *, key: str | None = None) -> str:
        """Encode and put `message` on `key` (default: `keys.for_message`). Returns the key.

        Thread-safe, never blocks on congestion. `key` must be a key of this swarm whose
        kind carries the message's type (e.g. `keys.obstacle_map()` for the leader's map).
        """
        self._check_open()
        key = self.keys.for_message(message) if key is None else key
        info = parse_key(key)
        if info.swarm != self.swarm or info.message_type is not type(message):
            raise KeyExprError(f"{type(message).__name__} cannot be published on {key!r}")
        publisher = self._publisher(key, info.kind, message.SCHEMA_NAME)
        try:
            publisher.put(encode(message))
        except zenoh.ZError as error:  # e.g. the session closed meanwhile
            raise CommsError(f"put on {key!r} failed: {zenoh_error_text(error)}") from None
        return key

    def put_raw(self, key: str, payload: bytes) -> None:
        """Put raw bytes on a key, bypassing the codec (fault injection in tests)."""
        self._check_open()
        try:
            self.zenoh.put(key, payload)
        except zenoh.ZError as error:
            raise CommsError(f"put on {key!r} failed: {zenoh_error_text(error)}") from None

    def _publisher(self, key: str, kind: KeyKind, schema_name: str) -> zenoh.Publisher:
        with self._lock:
            publisher = self._publishers.get(key)
            if publisher is None:
                priority, express = _QOS.get(kind, (zenoh.Priority.DATA, False))
                try:
                    publisher = self.zenoh.declare_publisher(
                        key,
                        encoding=zenoh.Encoding.APPLICATION_JSON.with_schema(schema_name),
                        congestion_control=zenoh.CongestionControl.DROP,
                        priority=priority,
                        express=express,
                    )
                except zenoh.ZError as error:
                    raise CommsError(
                        f"declaring a publisher on {key!r} failed: {zenoh_error_text(error)}"
                    ) from None
                self._publishers[key] = publisher
            return publisher

    # --- subscribing ---

    @property
    def thinned(self) -> int:
        """Good messages not delivered by the thinned subscriptions (`min_interval_s`)."""
        with self._lock:
            thinners = list(self._thinners)
        return sum(t.skipped for t in thinners)

    def subscribe_in_thread(self, pattern: str, callback: Callable[[Received], object], *,
                            min_interval_s: float | None = None) -> Handle:
        """Call `callback(Received)` on zenoh's thread for every good message on `pattern`
        (with `min_interval_s`, at most about one per key per that many seconds: see the
        module's docstring).

        The callback must be quick and thread-safe. Refused payloads are only counted.
        """
        self._check_open()
        decoder = self.decoder
        thinner = None if min_interval_s is None else Thinner(min_interval_s)
        if thinner is not None:
            with self._lock:
                self._thinners.append(thinner)

        def on_sample(sample: zenoh.Sample) -> None:
            if sample.kind != zenoh.SampleKind.PUT:
                return
            key = str(sample.key_expr)
            payload = sample.payload.to_bytes()
            message = decoder.decode(key, payload)  # always: a bad payload is counted
            if message is None or (thinner is not None and not thinner.due(key)):
                return
            if thinner is not None:
                thinner.taken(key)
            callback(Received(key, message, payload))

        return self._declare_subscriber(pattern, on_sample)

    def subscribe(
        self,
        pattern: str,
        callback: Callable[[Received], object],
        *,
        loop: asyncio.AbstractEventLoop | None = None,
        min_interval_s: float | None = None,
    ) -> Handle:
        """Call `callback(Received)` on the event loop's thread for every good message
        (thinned per key to about one per `min_interval_s`, if given).

        `loop` defaults to the running loop. The callback is a plain function; for
        coroutines use `subscription()` and iterate it in a task.
        """
        if inspect.iscoroutinefunction(callback):
            raise TypeError("callback must be a plain function; use subscription() for async")
        target = running_loop(loop)
        return self.subscribe_in_thread(pattern, lambda item: post(target, callback, item),
                                        min_interval_s=min_interval_s)

    def subscription(
        self, pattern: str, *, maxsize: int = 256, loop: asyncio.AbstractEventLoop | None = None
    ) -> Subscription[Received]:
        """An async iterator of the good messages on `pattern` (see bridge.Subscription)."""
        target = running_loop(loop)
        holder: list[Handle] = []
        queue: Subscription[Received] = Subscription(
            target, maxsize, on_close=lambda: holder[0].close() if holder else None
        )
        holder.append(self.subscribe_in_thread(pattern, queue.deliver_threadsafe))
        return queue

    def _declare_subscriber(
        self, pattern: str, on_sample: Callable[[zenoh.Sample], None]
    ) -> Handle:
        try:
            subscriber = self.zenoh.declare_subscriber(pattern, on_sample)
        except zenoh.ZError as error:
            raise CommsError(
                f"subscribing to {pattern!r} failed: {zenoh_error_text(error)}"
            ) from None
        return self._track(Handle(subscriber, self, pattern))

    # --- liveliness ---

    def declare_token(self, key: str) -> Handle:
        """Hold a liveliness token on `key` until the handle or the session closes."""
        self._check_open()
        try:
            token = self.zenoh.liveliness().declare_token(key)
        except zenoh.ZError as error:
            raise CommsError(f"declaring token {key!r} failed: {zenoh_error_text(error)}") from None
        return self._track(Handle(token, self, key))

    def announce_uav(self, uav_id: str) -> Handle:
        """The agent's token: `skein/<swarm>/alive/uav/<uav_id>`."""
        return self.declare_token(self.keys.alive_uav(uav_id))

    def announce_leader(self) -> Handle:
        """The leader's token: `skein/<swarm>/alive/leader`."""
        return self.declare_token(self.keys.alive_leader())

    def watch_liveliness_in_thread(
        self,
        callback: Callable[[LivelinessEvent], object],
        *,
        pattern: str | None = None,
        history: bool = True,
    ) -> Handle:
        """Call `callback(LivelinessEvent)` on zenoh's thread for every token appearing
        (with `history`, also those present now) or going, on `pattern` (default: every
        token of the swarm)."""
        self._check_open()
        decoder = self.decoder

        def on_sample(sample: zenoh.Sample) -> None:
            try:
                event = event_from_sample(sample)
            except KeyExprError as error:
                decoder.count_drop(
                    str(sample.key_expr), "liveliness", DropReason.UNKNOWN_KEY, str(error)
                )
                return
            callback(event)

        pattern = self.keys.alive_all() if pattern is None else pattern
        try:
            subscriber = self.zenoh.liveliness().declare_subscriber(
                pattern, on_sample, history=history
            )
        except zenoh.ZError as error:
            raise CommsError(
                f"watching liveliness on {pattern!r} failed: {zenoh_error_text(error)}"
            ) from None
        return self._track(Handle(subscriber, self, pattern))

    def watch_liveliness(
        self,
        callback: Callable[[LivelinessEvent], object],
        *,
        pattern: str | None = None,
        history: bool = True,
        loop: asyncio.AbstractEventLoop | None = None,
    ) -> Handle:
        """As `watch_liveliness_in_thread`, but `callback` runs on the event loop."""
        if inspect.iscoroutinefunction(callback):
            raise TypeError("callback must be a plain function; use liveliness_events()")
        target = running_loop(loop)
        return self.watch_liveliness_in_thread(
            lambda event: post(target, callback, event), pattern=pattern, history=history
        )

    def liveliness_events(
        self,
        *,
        pattern: str | None = None,
        history: bool = True,
        maxsize: int = 0,
        loop: asyncio.AbstractEventLoop | None = None,
    ) -> Subscription[LivelinessEvent]:
        """An async iterator of LivelinessEvents (see `watch_liveliness_in_thread`).
        Unbounded by default: a lost DELETE would hide a UAV's loss."""
        target = running_loop(loop)
        holder: list[Handle] = []
        queue: Subscription[LivelinessEvent] = Subscription(
            target, maxsize, on_close=lambda: holder[0].close() if holder else None
        )
        holder.append(
            self.watch_liveliness_in_thread(
                queue.deliver_threadsafe, pattern=pattern, history=history
            )
        )
        return queue


__all__ = ["THIN_MAX_KEYS", "THIN_TOLERANCE", "CommsError", "Handle", "Received", "SwarmSession",
           "Thinner"]
