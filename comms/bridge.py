"""Hand-off from zenoh's callback threads to an asyncio event loop.

zenoh runs subscriber callbacks on its own threads. Nothing there may touch the loop's
objects directly: items are posted with `loop.call_soon_threadsafe`, and an
`asyncio.Queue` is only ever used from the loop's thread.
"""

from __future__ import annotations

import asyncio
import threading
from collections.abc import Callable
from typing import Any, Generic, TypeVar, cast

T = TypeVar("T")


class SubscriptionClosed(RuntimeError):
    """`get()` on a subscription that was closed and has nothing left."""


def post(loop: asyncio.AbstractEventLoop, callback: Callable[..., Any], *args: Any) -> bool:
    """Run `callback(*args)` on `loop`'s thread soon; False if the loop is closed."""
    try:
        loop.call_soon_threadsafe(callback, *args)
    except RuntimeError:  # the loop was closed under us: nobody is listening
        return False
    return True


def running_loop(loop: asyncio.AbstractEventLoop | None) -> asyncio.AbstractEventLoop:
    """`loop`, or the running loop; RuntimeError with a hint when there is none."""
    if loop is not None:
        return loop
    try:
        return asyncio.get_running_loop()
    except RuntimeError:
        raise RuntimeError(
            "no running event loop: call from a coroutine or pass loop=..."
        ) from None


_CLOSED = object()


class Subscription(Generic[T]):
    """An async iterator of items delivered from other threads.

    `async for item in subscription: ...` ends when the subscription is closed and
    drained. With `maxsize` > 0, when the queue is full the oldest item is dropped and
    counted in `overflow_count` (for state-like data the latest matters most); 0 means
    unbounded.
    """

    def __init__(
        self,
        loop: asyncio.AbstractEventLoop,
        maxsize: int = 256,
        on_close: Callable[[], None] | None = None,
    ) -> None:
        if maxsize < 0:
            raise ValueError(f"maxsize must be >= 0 (0: unbounded), got {maxsize}")
        self._loop = loop
        self._queue: asyncio.Queue[Any] = asyncio.Queue(maxsize)
        self._on_close = on_close
        self._closed = False
        self._lock = threading.Lock()
        self.overflow_count = 0
        self.delivered_count = 0

    # called from zenoh threads

    def deliver_threadsafe(self, item: T) -> None:
        """Queue `item` from any thread (a no-op once closed)."""
        if not self._closed:
            post(self._loop, self._push, item)

    # loop side

    def _push(self, item: Any) -> None:
        if self._closed and item is not _CLOSED:
            return
        if self._queue.full():
            dropped = self._queue.get_nowait()
            if dropped is _CLOSED:  # keep the end marker, lose the new item instead
                self._queue.put_nowait(dropped)
                return
            self.overflow_count += 1
        self._queue.put_nowait(item)
        if item is not _CLOSED:
            self.delivered_count += 1

    async def get(self) -> T:
        """The next item; raises SubscriptionClosed once closed and drained."""
        item = await self._queue.get()
        if item is _CLOSED:
            self._queue.put_nowait(_CLOSED)  # wake any other waiter too
            raise SubscriptionClosed("subscription closed")
        return cast(T, item)  # anything but the end marker was put as a T

    def get_nowait(self) -> T:
        """The next item; asyncio.QueueEmpty if none, SubscriptionClosed if closed."""
        item = self._queue.get_nowait()
        if item is _CLOSED:
            self._queue.put_nowait(_CLOSED)
            raise SubscriptionClosed("subscription closed")
        return cast(T, item)  # anything but the end marker was put as a T

    def qsize(self) -> int:
        return self._queue.qsize()

    @property
    def closed(self) -> bool:
        return self._closed

    def __aiter__(self) -> Subscription[T]:
        return self

    async def __anext__(self) -> T:
        try:
            return await self.get()
        except SubscriptionClosed:
            raise StopAsyncIteration from None

    def close(self) -> None:
        """Stop receiving (undeclares the zenoh subscriber); items already queued stay
        readable. Safe from any thread, more than once."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
        if self._on_close is not None:
            self._on_close()
        if _on_loop_thread(self._loop):
            self._push(_CLOSED)
        else:
            post(self._loop, self._push, _CLOSED)

    async def __aenter__(self) -> Subscription[T]:
        return self

    async def __aexit__(self, *exc_info: object) -> None:
        self.close()


def _on_loop_thread(loop: asyncio.AbstractEventLoop) -> bool:
    try:
        return asyncio.get_running_loop() is loop
    except RuntimeError:
        return False


__all__ = ["Subscription", "SubscriptionClosed", "post", "running_loop"]
