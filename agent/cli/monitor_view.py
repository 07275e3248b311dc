"""A read-only ground view of a swarm: zenoh in, the live table and the live scene out.

`GroundView` subscribes one session to every data key of the swarm and to the UAVs'
liveliness tokens, feeds each decoded message to a `SwarmMonitor` (the table that
`skein swarm` prints) and to a `LiveScene` (Foxglove), and `run` redraws the table
every `refresh_s` and sends the scene to its sinks (foxglove-sdk's WebSocket server,
an MCAP file) every `scene_period_s`, the slow parts (trails, obstacles, waypoints,
the fleet table) every `FULL_PERIOD_S`; while no sink would see them (a server with no
subscriber) only the full frames are built, which advertise every topic. It publishes
nothing: under the swarm's access control its certificate (the operator's, or a
monitor's) needs only to read.

Messages are taken on the event loop's thread (comms.session hands them over); a
payload the decoder refuses is counted there (`dropped`) and never reaches the view.
No message and no sink stops the view: an exception in a handler or a sink is
counted (`handler_errors`, `sink_errors`, both in `dropped`) and the view goes on.
"""

from __future__ import annotations

import asyncio
import contextlib
import time
from collections.abc import Sequence

from agent.cli.monitor_display import Display
from agent.cli.swarm_monitor import SwarmMonitor
from comms.liveliness import LivelinessEvent
from comms.session import Handle, Received, SwarmSession
from planner.scenario import Scenario
from replay.foxglove_live import SceneSink
from replay.live_scene import LiveScene

REFRESH_S = 1.0
SCENE_PERIOD_S = 0.2
FULL_PERIOD_S = 1.0


class GroundView:
    """The table and the scene of one swarm, from one session's subscriptions."""

    def __init__(self, session: SwarmSession, scenario: Scenario | None = None, *,
                 sinks: Sequence[SceneSink] = ()) -> None:
        self.session = session
        self.scenario = scenario
        if scenario is not None:
            self.monitor = SwarmMonitor(tuple(v.id for v in scenario.vehicles),
                                        tuple(w.id for w in scenario.waypoints))
        else:
            self.monitor = SwarmMonitor(learn=True)
        self.scene = LiveScene(scenario)
        self.sinks = list(sinks)
        self._handles: list[Handle] = []
        self._last_full_ns: int | None = None
        self.handler_errors = 0
        self.sink_errors = 0

    @property
    def dropped(self) -> int:
        """Messages refused by the decoder, those the scene could not draw, handler and
        sink errors."""
        return self.session.decoder.dropped + self.scene.dropped + self.handler_errors + \
            self.sink_errors

    def start(self, loop: asyncio.AbstractEventLoop | None = None) -> None:
        """Subscribe (idempotent)."""
        if self._handles:
            return
        keys = self.session.keys
        self._handles.append(self.session.subscribe(keys.everything(), self._on_message,
                                                    loop=loop))
        self._handles.append(self.session.watch_liveliness(
            self._on_token, pattern=keys.alive_uavs(), loop=loop))

    def _on_message(self, received: Received) -> None:
        now = time.monotonic()
        try:
            self.monitor.on_message(received.message, now)
            self.scene.on_message(received.message, now)
        except Exception:  # a message must never stop the view: counted
            self.handler_errors += 1

    def _on_token(self, event: LivelinessEvent) -> None:
        if event.uav_id is not None:
            self.monitor.on_token(event.uav_id, event.alive)

    def publish_scene(self, t_ns: int | None = None, *, full: bool | None = None) -> int:
        """Send one frame of the scene to every sink; how many messages it held.
        `full` defaults to: the last full frame is `FULL_PERIOD_S` old."""
        if not self.sinks:
            return 0
        t_ns = time.time_ns() if t_ns is None else t_ns
        if full is None:
            full = self._last_full_ns is None or \
                t_ns - self._last_full_ns >= FULL_PERIOD_S * 1e9
        if not full and all(sink.idle() for sink in self.sinks):
            return 0
        if full:
            self._last_full_ns = t_ns
        frame = self.scene.frame(t_ns, full=full)
        for sink in self.sinks:
            try:
                sink.publish(frame, t_ns)
            except Exception:  # a failing sink (a full disk, a closed server): counted
                self.sink_errors += 1
        return len(frame)

    async def run(self, display: Display | None, *, refresh_s: float = REFRESH_S,
                  scene_period_s: float = SCENE_PERIOD_S) -> None:
        """Redraw the table and send the scene until cancelled."""
        self.start()
        t0 = time.monotonic()
        next_table = t0
        while True:
            now = time.monotonic()
            if display is not None and now >= next_table:
                display.update(self.monitor, now - t0, [])
                next_table = now + refresh_s
            self.publish_scene()
            await asyncio.sleep(scene_period_s if self.sinks else
                                max(0.0, next_table - time.monotonic()))

    def close(self) -> None:
        """Undeclare the subscriptions and close the sinks (not the session)."""
        for handle in self._handles:
            handle.close()
        self._handles = []
        for sink in self.sinks:
            with contextlib.suppress(Exception):  # one sink failing must not keep the rest
                sink.close()
        self.sinks = []


__all__ = ["FULL_PERIOD_S", "REFRESH_S", "SCENE_PERIOD_S", "GroundView"]
