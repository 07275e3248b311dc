"""The simulated vehicle's geofence: PX4's fence part of the MAVLink mission protocol.

Upload (a ground station or MAVSDK's geofence plugin to the vehicle): MISSION_COUNT with
``mission_type`` FENCE, the vehicle asks for every item with MISSION_REQUEST_INT, the
sender answers each with MISSION_ITEM_INT, the vehicle ends with MISSION_ACK (ACCEPTED,
or the first error: a command other than the four fence ones, a polygon whose items
disagree on its vertex count or have fewer than 3, a circle with a radius that is not
finite and > 0, a vertex out of range). A count of 0, or MISSION_CLEAR_ALL, removes the
fence. Download: MISSION_REQUEST_LIST, then MISSION_REQUEST_INT per item, as uploaded.
Other mission types (plain missions, rally points) are not stored: an upload is acked
UNSUPPORTED, a download gets a count of 0.

Items: MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION / _EXCLUSION (5001 / 5002; param1 the
polygon's vertex count, consecutive items one polygon), MAV_CMD_NAV_FENCE_CIRCLE_INCLUSION
/ _EXCLUSION (5003 / 5004; param1 the radius [m]); x / y latitude / longitude [deg·1e7].
Vertices are placed in the vehicle's local frame at its EKF origin (``replay.sim.geodesy``).

Breach, as PX4's ``Geofence``: the vehicle must be inside at least one inclusion area
(when there is one) and inside no exclusion area, horizontally (polygons and circles are
2D; PX4's altitude limits are not simulated). What happens on a breach is the vehicle's
business (``replay.sim.mavlink_vehicle``: hold, PX4's GF_ACTION 2).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

from matplotlib.path import Path
from pymavlink.dialects.v20 import common as mavlink

from planner.geo import GeoError, GeoPoint, geodetic_to_ned

FENCE = mavlink.MAV_MISSION_TYPE_FENCE
POLYGON_IN = mavlink.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION
POLYGON_OUT = mavlink.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_EXCLUSION
CIRCLE_IN = mavlink.MAV_CMD_NAV_FENCE_CIRCLE_INCLUSION
CIRCLE_OUT = mavlink.MAV_CMD_NAV_FENCE_CIRCLE_EXCLUSION
MAX_ITEMS = 1000
"""The most fence items it stores (PX4's dataman holds a few hundred to thousands)."""


class FenceItemError(ValueError):
    """A fence item the vehicle refuses; ``code`` is the MAV_MISSION_RESULT to ack."""

    def __init__(self, code: int, why: str) -> None:
        super().__init__(why)
        self.code = code


@dataclass(frozen=True)
class FenceItem:
    """One MISSION_ITEM_INT of a fence, as received."""

    command: int
    frame: int
    param1: float
    param2: float
    x: int
    y: int
    z: float


@dataclass(frozen=True)
class Circle:
    """A circle in the vehicle's local frame: centre north, east [m], radius [m]."""

    north_m: float
    east_m: float
    radius_m: float

    def contains(self, north_m: float, east_m: float) -> bool:
        return math.hypot(north_m - self.north_m, east_m - self.east_m) <= self.radius_m


@dataclass(frozen=True)
class Fence:
    """A fence in the vehicle's local frame (north, east) [m], and the items it came from."""

    items: tuple[FenceItem, ...]
    inclusion_polygons: tuple[Path, ...] = ()
    exclusion_polygons: tuple[Path, ...] = ()
    inclusion_circles: tuple[Circle, ...] = ()
    exclusion_circles: tuple[Circle, ...] = ()

    @property
    def empty(self) -> bool:
        return not self.items

    def breach(self, north_m: float, east_m: float) -> str | None:
        """Why (north, east) breaks the fence, or None if it does not."""
        point = (north_m, east_m)
        for path in self.exclusion_polygons:
            if path.contains_point(point):
                return "inside an exclusion polygon"
        for circle in self.exclusion_circles:
            if circle.contains(north_m, east_m):
                return "inside an exclusion circle"
        if self.inclusion_polygons or self.inclusion_circles:
            inside = (any(p.contains_point(point) for p in self.inclusion_polygons)
                      or any(c.contains(north_m, east_m) for c in self.inclusion_circles))
            if not inside:
                return "outside the inclusion area"
        return None


def _local(item: FenceItem, origin: GeoPoint) -> tuple[float, float]:
    try:
        point = GeoPoint(item.x / 1e7, item.y / 1e7, origin.altitude_m)
    except GeoError as exc:
        raise FenceItemError(mavlink.MAV_MISSION_INVALID_PARAM5_X, f"vertex: {exc}") from None
    north, east, _ = geodetic_to_ned(point, origin)
    return north, east


def build_fence(items: Sequence[FenceItem], origin: GeoPoint) -> Fence:
    """The fence of `items` in the local frame at `origin`; FenceItemError if malformed."""
    polygons: dict[bool, list[Path]] = {True: [], False: []}
    circles: dict[bool, list[Circle]] = {True: [], False: []}
    i = 0
    while i < len(items):
        item = items[i]
        if item.command in (POLYGON_IN, POLYGON_OUT):
            count = item.param1
            if not math.isfinite(count) or count != round(count) or count < 3:
                raise FenceItemError(mavlink.MAV_MISSION_INVALID_PARAM1,
                                     f"item {i}: polygon vertex count {count}")
            n = round(count)
            group = items[i:i + n]
            if len(group) < n or any(g.command != item.command or g.param1 != count
                                     for g in group):
                raise FenceItemError(mavlink.MAV_MISSION_INVALID_PARAM1,
                                     f"item {i}: polygon of {n} vertices is incomplete")
            vertices = [_local(g, origin) for g in group]
            polygons[item.command == POLYGON_IN].append(Path([*vertices, vertices[0]],
                                                             closed=True))
            i += n
        elif item.command in (CIRCLE_IN, CIRCLE_OUT):
            if not math.isfinite(item.param1) or item.param1 <= 0.0:
                raise FenceItemError(mavlink.MAV_MISSION_INVALID_PARAM1,
                                     f"item {i}: circle radius {item.param1}")
            north, east = _local(item, origin)
            circles[item.command == CIRCLE_IN].append(Circle(north, east, item.param1))
            i += 1
        else:
            raise FenceItemError(mavlink.MAV_MISSION_UNSUPPORTED,
                                 f"item {i}: command {item.command} is not a fence item")
    return Fence(tuple(items), tuple(polygons[True]), tuple(polygons[False]),
                 tuple(circles[True]), tuple(circles[False]))


class FenceService:
    """The fence micro-service of one vehicle (the mission protocol with mission_type FENCE).

    ``send`` sends a message to the link; ``handle`` takes every mission-protocol message
    addressed to the vehicle and returns True if it was one."""

    MESSAGES = frozenset({"MISSION_COUNT", "MISSION_ITEM_INT", "MISSION_REQUEST_LIST",
                          "MISSION_REQUEST_INT", "MISSION_REQUEST", "MISSION_CLEAR_ALL",
                          "MISSION_ACK"})

    def __init__(self, mav: mavlink.MAVLink, send: Callable[[mavlink.MAVLink_message], None],
                 origin: GeoPoint) -> None:
        self._mav = mav
        self._send = send
        self.origin = origin
        self.fence = Fence(())
        self.uploads = 0
        self.rejected = 0
        self._incoming: list[FenceItem | None] | None = None
        self._peer = (0, 0)

    def handle(self, msg: mavlink.MAVLink_message) -> bool:
        kind = msg.get_type()
        if kind not in self.MESSAGES:
            return False
        mission_type = getattr(msg, "mission_type", 0)
        peer = (msg.get_srcSystem(), msg.get_srcComponent())
        if kind == "MISSION_COUNT":
            self._on_count(msg.count, mission_type, peer)
        elif kind == "MISSION_ITEM_INT":
            self._on_item(msg, mission_type, peer)
        elif kind == "MISSION_REQUEST_LIST":
            count = len(self.fence.items) if mission_type == FENCE else 0
            self._send(self._mav.mission_count_encode(*peer, count, mission_type))
        elif kind in ("MISSION_REQUEST_INT", "MISSION_REQUEST") and mission_type == FENCE:
            self._on_request(msg.seq, peer)
        elif kind == "MISSION_CLEAR_ALL":
            if mission_type == FENCE:
                self.fence = Fence(())
            self._ack(peer, mavlink.MAV_MISSION_ACCEPTED, mission_type)
        return True  # MISSION_ACK (end of a download) needs nothing

    def _ack(self, peer: tuple[int, int], code: int, mission_type: int = FENCE) -> None:
        self._send(self._mav.mission_ack_encode(*peer, code, mission_type))

    def _on_count(self, count: int, mission_type: int, peer: tuple[int, int]) -> None:
        if mission_type != FENCE:
            self._ack(peer, mavlink.MAV_MISSION_UNSUPPORTED, mission_type)
            return
        if count > MAX_ITEMS:
            self.rejected += 1
            self._ack(peer, mavlink.MAV_MISSION_NO_SPACE)
            return
        if count == 0:
            self.fence = Fence(())
            self.uploads += 1
            self._ack(peer, mavlink.MAV_MISSION_ACCEPTED)
            return
        self._incoming = [None] * count  # a repeated count starts the transfer again
        self._peer = peer
        self._request(0)

    def _request(self, seq: int) -> None:
        self._send(self._mav.mission_request_int_encode(*self._peer, seq, FENCE))

    def _on_item(self, msg: mavlink.MAVLink_message, mission_type: int,
                 peer: tuple[int, int]) -> None:
        incoming = self._incoming
        if mission_type != FENCE or incoming is None or peer != self._peer:
            return
        seq = msg.seq
        expected = next((i for i, item in enumerate(incoming) if item is None), None)
        if seq != expected:  # a duplicate or out of order: ask again for the one we need
            if expected is not None:
                self._request(expected)
            return
        incoming[seq] = FenceItem(msg.command, msg.frame, msg.param1, msg.param2, msg.x, msg.y,
                                  msg.z)
        if seq + 1 < len(incoming):
            self._request(seq + 1)
            return
        self._incoming = None
        items = [item for item in incoming if item is not None]
        try:
            self.fence = build_fence(items, self.origin)
        except FenceItemError as exc:
            self.rejected += 1
            self._ack(peer, exc.code)
            return
        self.uploads += 1
        self._ack(peer, mavlink.MAV_MISSION_ACCEPTED)

    def _on_request(self, seq: int, peer: tuple[int, int]) -> None:
        items = self.fence.items
        if not 0 <= seq < len(items):
            self._ack(peer, mavlink.MAV_MISSION_INVALID_SEQUENCE)
            return
        it = items[seq]
        self._send(self._mav.mission_item_int_encode(
            *peer, seq, it.frame, it.command, 0, 1, it.param1, it.param2, 0.0, 0.0, it.x, it.y,
            it.z, FENCE))
