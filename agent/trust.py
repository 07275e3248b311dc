"""Trust rules for what a well-formed message says: pure checks, each returning the reason
it refuses a message (a `Rejection`) or None.

The codec (comms.codec) already refuses what is malformed, and a message on a UAV's key
must name that UAV (`key_mismatch`); with mTLS and the access control of comms.acl only
a UAV's certificate may write its keys and only the leader's the leader's. What a
message may *claim* is checked here:

- flight orders only from the configured leader id, for this UAV, their order_seq and
  release_seq within `TrustLimits.epoch_window` of the last applied and never above
  `EPOCH_LIMIT`, their stamp not from the future (`check_flight_order`; the order of
  sequence numbers, equal a re-send and lower refused as `order_seq_old`, is
  agent.agent_core's);
- assignments only from the configured leader id (`check_assignment`); a new epoch
  only within `TrustLimits.epoch_window` of the one flown, and never above `EPOCH_LIMIT`
  (an epoch never overflows the schema's int64: `next_epoch`);
- stamps no further in the future than `TrustLimits.clock_skew_s` (`check_stamp`);
- a visit only from the UAV that holds the waypoint in the epoch it names, when its own
  states put it within the waypoint tolerance plus slack (`trail_passes_near`, used by
  agent.leader);
- second-hand visits (`known_visits`) only to fill the gaps of a restarted leader, when
  corroborated (`gossip_corroborated`), never for the last unvisited waypoint;
- obstacle reports capped in count and rate per UAV (`ObstacleGate`), in size, and
  within the reporter's sensor range of where its state puts it (`check_obstacle`).

Every refusal is counted by reason (`RejectionCounter`, shown in AgentStatus and the
leader's summary), and `guarded` wraps a message handler so that no payload can end the
process: an exception is counted as `handler_error` and logged once per type.
No clocks here: every `now` is an argument.
"""

from __future__ import annotations

import logging
import math
import threading
from collections import Counter
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from enum import StrEnum
from typing import Any, TypeVar

import numpy as np
from numpy.typing import ArrayLike

from comms.messages import Assignment, FlightOrder, ObstacleDiscovered

_log = logging.getLogger(__name__)

#: Highest epoch accepted or issued: far below the schema's int64 limit (2^63 - 1), so
#: that `epoch + 1` never overflows, and out of reach of any real mission (an epoch a
#: millisecond for 285 000 years).
EPOCH_LIMIT = 2**53

T = TypeVar("T")


class Rejection(StrEnum):
    """Why a well-formed message was refused."""

    NOT_LEADER = "not_leader"  # an assignment or order whose leader_id is not the configured one
    NOT_FOR_THIS_UAV = "not_for_this_uav"  # a flight order naming another UAV
    ORDER_SEQ_OLD = "order_seq_old"  # a flight order older than the one applied
    ORDER_SEQ_OUT_OF_WINDOW = "order_seq_out_of_window"  # order_seq / release_seq too far ahead
    EPOCH_OUT_OF_WINDOW = "epoch_out_of_window"  # epoch too far ahead, or above EPOCH_LIMIT
    FUTURE_STAMP = "future_stamp"  # stamped further in the future than the clock skew
    VISIT_NOT_HELD = "visit_not_held"  # a visit of a waypoint its UAV did not hold
    VISIT_FAR = "visit_far"  # a visit its UAV's own states do not put it near
    GOSSIP_UNCORROBORATED = "gossip_uncorroborated"  # a second-hand visit nobody confirms
    OBSTACLE_RATE = "obstacle_rate"  # more reports a second than a UAV may send
    OBSTACLE_COUNT = "obstacle_count"  # more obstacles than a UAV may report in a mission
    OBSTACLE_TOO_LARGE = "obstacle_too_large"  # wider than `obstacle_max_extent_m`
    OBSTACLE_OUT_OF_RANGE = "obstacle_out_of_range"  # beyond the reporter's sensor range
    OBSTACLE_BAD_SHAPE = "obstacle_bad_shape"  # wrong dimension, empty or unbounded
    UNKNOWN_OPERATOR = "unknown_operator"  # an operator's command from an id not configured
    COMMAND_REPLAY = "command_replay"  # a command_id not above the last one accepted
    STALE_STAMP = "stale_stamp"  # an operator's command stamped too long ago
    UNKNOWN_UAV = "unknown_uav"  # an operator's command for a UAV not in the scenario
    COMMAND_NOT_APPLICABLE = "command_not_applicable"  # e.g. anything but abort after one
    HANDLER_ERROR = "handler_error"  # handling the message raised: counted, loop goes on


@dataclass(frozen=True)
class TrustLimits:
    """The bounds of the rules (one name and one default each)."""

    epoch_window: int = 10_000
    """A new epoch more than this above the current one is refused (> 0)."""
    clock_skew_s: float = 2.0
    """Largest difference between two processes' clocks: a stamp later than the
    receiver's clock by more is refused (> 0)."""
    visit_slack_m: float = 3.0
    """Added to the waypoint tolerance when a visit is checked against the visitor's
    states: they sample its path at the state rate (10 Hz: 2 m apart at 20 m/s, e.g. a
    5 m/s vehicle simulated 4 times faster) (>= 0)."""
    obstacle_rate_per_s: float = 1.0
    """Obstacle reports a UAV may send a second, on average (> 0)."""
    obstacle_burst: int = 5
    """... and in a burst (>= 1)."""
    obstacles_per_uav: int = 32
    """Distinct obstacles one UAV may report in a mission (>= 1)."""
    obstacle_max_extent_m: float = 250.0
    """Widest obstacle (along any axis) a UAV may report (> 0)."""
    sensor_slack_m: float = 10.0
    """Added to the sensor range for the reporter's motion since its last state (>= 0)."""

    def __post_init__(self) -> None:
        if not 0 < self.epoch_window < EPOCH_LIMIT:
            raise ValueError(f"epoch_window must be in 1..{EPOCH_LIMIT - 1}")
        for name in ("clock_skew_s", "obstacle_rate_per_s", "obstacle_max_extent_m"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be a finite number > 0, got {value!r}")
        for name in ("visit_slack_m", "sensor_slack_m"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"{name} must be a finite number >= 0, got {value!r}")
        if self.obstacle_burst < 1 or self.obstacles_per_uav < 1:
            raise ValueError("obstacle_burst and obstacles_per_uav must be >= 1")


DEFAULT_LIMITS = TrustLimits()


# --- epochs and stamps ---------------------------------------------------------------


def check_epoch(epoch: int, current: int | None, limits: TrustLimits = DEFAULT_LIMITS
                ) -> Rejection | None:
    """An epoch within the window above `current` (None: no epoch yet, any up to the
    limit), never above EPOCH_LIMIT."""
    if epoch < 0 or epoch > EPOCH_LIMIT:
        return Rejection.EPOCH_OUT_OF_WINDOW
    if current is not None and epoch > current + limits.epoch_window:
        return Rejection.EPOCH_OUT_OF_WINDOW
    return None


def next_epoch(*epochs: int) -> int:
    """One above the highest of `epochs`, checked: never above EPOCH_LIMIT."""
    top = max(epochs, default=0)
    if not 0 <= top < EPOCH_LIMIT:
        raise OverflowError(f"epoch {top} is at or beyond the limit {EPOCH_LIMIT}")
    return top + 1


def rebuild_epoch(epochs: Iterable[int], limits: TrustLimits = DEFAULT_LIMITS) -> int:
    """The highest epoch of a mission in progress, from the epochs the UAVs report: those
    within the window above the lowest one reported (> 0), so that one UAV claiming an
    epoch far ahead cannot push the others' out of their window."""
    positive = sorted(e for e in epochs if 0 < e <= EPOCH_LIMIT)
    if not positive:
        return 0
    floor = positive[0]
    return max(e for e in positive if e <= floor + limits.epoch_window)


def check_stamp(stamp_ns: int, now_ns: int, limits: TrustLimits = DEFAULT_LIMITS
                ) -> Rejection | None:
    """A stamp no later than the receiver's clock plus the clock skew."""
    if stamp_ns > now_ns + round(limits.clock_skew_s * 1e9):
        return Rejection.FUTURE_STAMP
    return None


def prescreen(document: Mapping[str, Any], now_ns: int, *, leader_id: str | None = None,
              current_epoch: int | None = None, limits: TrustLimits = DEFAULT_LIMITS
              ) -> Rejection | None:
    """The stamp, epoch and leader rules on a parsed wire document, before the codec
    builds the message (a hostile plan costs ~10 µs to parse, ~70 µs to validate):
    refuse cheaply what the full rules would refuse anyway. Fields of the wrong type
    are left to the codec. `leader_id`: refuse assignments of another leader."""
    stamp = document.get("stamp_ns")
    if type(stamp) is int and check_stamp(stamp, now_ns, limits) is not None:
        return Rejection.FUTURE_STAMP
    epoch = document.get("mission_epoch")
    if type(epoch) is int and check_epoch(epoch, current_epoch, limits) is not None:
        return Rejection.EPOCH_OUT_OF_WINDOW
    if leader_id is not None and document.get("schema") in _LEADER_SCHEMAS and \
            document.get("leader_id") != leader_id:
        return Rejection.NOT_LEADER
    return None


_LEADER_SCHEMAS = frozenset({Assignment.SCHEMA_NAME, FlightOrder.SCHEMA_NAME})


def check_flight_order(order: FlightOrder, *, leader_id: str, uav_id: str,
                       current_seq: int | None, now_ns: int,
                       limits: TrustLimits = DEFAULT_LIMITS) -> Rejection | None:
    """A flight order an agent may apply: from the configured leader, for this UAV, its
    order_seq within the window above the last applied (`current_seq`, None before any)
    and its release_seq within the limit, not from the future. Whether its order_seq is
    above the last applied is the caller's (a re-send is not a refusal)."""
    if order.leader_id != leader_id:
        return Rejection.NOT_LEADER
    if order.uav_id != uav_id:
        return Rejection.NOT_FOR_THIS_UAV
    seq = order.order_seq
    if not (0 <= seq <= EPOCH_LIMIT and 0 <= order.release_seq <= EPOCH_LIMIT) or \
            (current_seq is not None and seq > current_seq + limits.epoch_window):
        return Rejection.ORDER_SEQ_OUT_OF_WINDOW
    return check_stamp(order.stamp_ns, now_ns, limits)


def check_assignment(assignment: Assignment, *, leader_id: str, current_epoch: int | None,
                     now_ns: int, limits: TrustLimits = DEFAULT_LIMITS) -> Rejection | None:
    """An assignment an agent may follow: from the configured leader, its epoch within
    the window above the one flown (`current_epoch`, None before any), not from the
    future."""
    if assignment.leader_id != leader_id:
        return Rejection.NOT_LEADER
    return check_epoch(assignment.mission_epoch, current_epoch, limits) or \
        check_stamp(assignment.stamp_ns, now_ns, limits)


# --- visits --------------------------------------------------------------------------


def gap_reaches(before: Sequence[float], after: Sequence[float], dt_s: float,
                point: Sequence[float], v_max: float, radius_m: float) -> bool:
    """Whether a UAV that was at `before` and, `dt_s` later, at `after` (a leg between
    two of its states: consecutive, or either side of a silence) could have passed
    within `radius_m` of `point` meanwhile: the way before → point → after, less the
    radius at the point, within `v_max` × `dt_s`. A visit made while the link was down is
    credited; one no vehicle could have flown is not (the time bounds the claim)."""
    if not (len(before) == len(after) == len(point)) or not (dt_s >= 0 and math.isfinite(dt_s)):
        return False
    way = math.dist(point, before) + math.dist(after, point) - 2.0 * radius_m
    return way <= v_max * dt_s


def visit_radius_m(tolerance_m: float, dim: int, limits: TrustLimits = DEFAULT_LIMITS) -> float:
    """How near (Euclidean) a visitor's states must pass: the ∞-norm tolerance's ball
    (× √dim) plus the slack."""
    return tolerance_m * math.sqrt(dim) + limits.visit_slack_m


def gossip_corroborated(reporters: Iterable[str], present_others: int) -> bool:
    """A second-hand visit of a UAV that cannot confirm it itself (gone before this
    leader started) counts when as many distinct reporters as possible, up to two,
    say so: one UAV alone cannot make it up while others are there to contradict it."""
    return len(set(reporters)) >= max(1, min(2, present_others))


# --- obstacles -----------------------------------------------------------------------


@dataclass
class _Bucket:
    tokens: float
    at: float
    ids: set[str] = field(default_factory=set)


class ObstacleGate:
    """Per-UAV caps on obstacle reports: a token bucket (rate and burst) that every new
    report draws on, and a count of the distinct obstacles accepted from it. State, but
    no clock: `now` is passed in (seconds)."""

    def __init__(self, limits: TrustLimits = DEFAULT_LIMITS) -> None:
        self.limits = limits
        self._buckets: dict[str, _Bucket] = {}

    def admit(self, reporter_id: str, obstacle_id: str, now: float) -> Rejection | None:
        """May this report be looked at (None) or not? A repeat of an obstacle accepted
        from this reporter costs nothing; `accept` it once it passed the other checks."""
        limits = self.limits
        bucket = self._buckets.get(reporter_id)
        if bucket is None:
            if len(self._buckets) >= 4096:  # reporter ids are checked before: a bound anyway
                return Rejection.OBSTACLE_COUNT
            bucket = self._buckets[reporter_id] = _Bucket(float(limits.obstacle_burst), now)
        if obstacle_id in bucket.ids:
            return None
        elapsed = max(0.0, now - bucket.at)
        bucket.tokens = min(float(limits.obstacle_burst),
                            bucket.tokens + elapsed * limits.obstacle_rate_per_s)
        bucket.at = now
        if len(bucket.ids) >= limits.obstacles_per_uav:
            return Rejection.OBSTACLE_COUNT
        if bucket.tokens < 1.0:
            return Rejection.OBSTACLE_RATE
        bucket.tokens -= 1.0
        return None

    def accept(self, reporter_id: str, obstacle_id: str) -> None:
        """Count an admitted report that passed the other checks."""
        bucket = self._buckets.get(reporter_id)
        if bucket is not None:
            bucket.ids.add(obstacle_id)


def check_obstacle_bounds(lo: ArrayLike, hi: ArrayLike,
                          reporter_position: Sequence[float] | None, sensor_range_m: float,
                          limits: TrustLimits = DEFAULT_LIMITS) -> Rejection | None:
    """An obstacle's bounding box [lo, hi]: no wider than the limit along any axis, and
    (with the reporter's position known) within its sensor range plus slack."""
    low = np.asarray(lo, dtype=np.float64)
    high = np.asarray(hi, dtype=np.float64)
    if low.shape != high.shape or not (np.all(np.isfinite(low)) and np.all(np.isfinite(high))):
        return Rejection.OBSTACLE_BAD_SHAPE
    if float(np.max(high - low)) > limits.obstacle_max_extent_m:
        return Rejection.OBSTACLE_TOO_LARGE
    if reporter_position is None:
        return Rejection.OBSTACLE_OUT_OF_RANGE
    p = np.asarray(reporter_position, dtype=np.float64)
    if p.shape != low.shape:
        return Rejection.OBSTACLE_BAD_SHAPE
    nearest = np.clip(p, low, high)
    reach = sensor_range_m + limits.sensor_slack_m
    if math.isfinite(reach) and float(np.linalg.norm(nearest - p)) > reach:
        return Rejection.OBSTACLE_OUT_OF_RANGE
    return None


def check_obstacle(report: ObstacleDiscovered, dim: int, reporter_position: Sequence[float]
                   | None, sensor_range_m: float, limits: TrustLimits = DEFAULT_LIMITS
                   ) -> Rejection | None:
    """A UAV's obstacle report: its shape (dimension, bounded), size and range. The
    bounding box of a polytope comes from comms.obstacles (an LP per axis)."""
    from comms.obstacles import ObstacleMessageError, polytope_of

    try:
        shape = polytope_of(report, dim, 0.0, {})
    except (ObstacleMessageError, ValueError, ArithmeticError):
        return Rejection.OBSTACLE_BAD_SHAPE
    return check_obstacle_bounds(shape.lo, shape.hi, reporter_position, sensor_range_m, limits)


# --- counting, and handlers that never raise ---------------------------------------------


class RejectionCounter:
    """Refusals by reason; the first of each reason is logged (with `log`), the others
    only counted. Thread-safe."""

    def __init__(self, log: Callable[[str], None] | None = None) -> None:
        self._log = log if log is not None else _log.warning
        self._counts: Counter[str] = Counter()
        self._lock = threading.Lock()

    def count(self, reason: Rejection | str, detail: str = "") -> None:
        key = str(reason)
        with self._lock:
            self._counts[key] += 1
            first = self._counts[key] == 1
        if first:
            self._log(f"refused a message ({key}{': ' + detail if detail else ''}); "
                      "further ones counted")

    @property
    def total(self) -> int:
        with self._lock:
            return sum(self._counts.values())

    def by_reason(self) -> dict[str, int]:
        with self._lock:
            return dict(sorted(self._counts.items()))


def guarded(handler: Callable[[T], object], counter: RejectionCounter
            ) -> Callable[[T], None]:
    """`handler` that never raises: an exception is counted as `handler_error` (its type
    logged the first time) and the caller's loop goes on."""

    def safe(item: T) -> None:
        try:
            handler(item)
        except Exception as exc:
            counter.count(f"{Rejection.HANDLER_ERROR}", f"{type(exc).__name__}: {exc}"[:200])

    return safe


def make_prescreen(counter: RejectionCounter, clock_ns: Callable[[], int], *,
                   current_epoch: Callable[[], int | None], leader_id: str | None = None,
                   limits: TrustLimits = DEFAULT_LIMITS
                   ) -> Callable[[str, Mapping[str, Any]], bool]:
    """A `comms.codec.Decoder` prescreen applying `prescreen`, counting its refusals."""

    def screen(key: str, document: Mapping[str, Any]) -> bool:
        reason = prescreen(document, clock_ns(), leader_id=leader_id,
                           current_epoch=current_epoch(), limits=limits)
        if reason is None:
            return True
        counter.count(reason, f"on {key}")
        return False

    return screen


__all__ = [
    "DEFAULT_LIMITS",
    "EPOCH_LIMIT",
    "ObstacleGate",
    "Rejection",
    "RejectionCounter",
    "TrustLimits",
    "check_assignment",
    "check_epoch",
    "check_flight_order",
    "check_obstacle",
    "check_obstacle_bounds",
    "check_stamp",
    "gap_reaches",
    "gossip_corroborated",
    "guarded",
    "make_prescreen",
    "next_epoch",
    "prescreen",
    "rebuild_epoch",
    "visit_radius_m",
]
