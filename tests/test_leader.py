"""The leader's decisions without sockets: LeaderCore fed events and `now`, with the real
task assignment (planner.tasking through agent.leader_routes) solving its requests."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence

import numpy as np
import pytest

from agent.leader import (
    PENDING_VISIT_S,
    AssignRequest,
    LeaderCore,
    LeaderSettings,
    LeaderSettingsError,
    Outbox,
    Phase,
)
from agent.leader_routes import assignment_obstacles, solve_request
from comms.messages import (
    AgentMode,
    Assignment,
    BoxGeometry,
    Command,
    ObstacleDiscovered,
    PolytopeGeometry,
    UavState,
    WaypointVisited,
    group_visits,
    visit_pairs,
)
from planner.scenario import Scenario, scenario_from_dict
from planner.tasking import greedy_routes, push_out

UAVS = ("u1", "u2", "u3")


SMALL: dict[str, object] = {
    "name": "small",
    "dimensions": 2,
    "safety_margin": 1.0,
    "vehicles": [
        {"id": "u1", "start": [0, 0], "v_max": 5.0, "a_max": 2.5},
        {"id": "u2", "start": [0, 30], "v_max": 5.0, "a_max": 2.5},
        {"id": "u3", "start": [0, 60], "v_max": 5.0, "a_max": 2.5},
    ],
    "waypoints": [
        {"id": "w1", "position": [40, 0]},
        {"id": "w2", "position": [80, 5]},
        {"id": "w3", "position": [40, 30]},
        {"id": "w4", "position": [80, 35]},
        {"id": "w5", "position": [40, 60]},
        {"id": "w6", "position": [80, 65]},
    ],
    "obstacles": [{"id": "o1", "min": [55, 10], "max": [65, 25]}],
}


def small_scenario() -> Scenario:
    return scenario_from_dict(SMALL)


SCENARIO = small_scenario()
POS = {w.id: w.position for w in SCENARIO.waypoints}
START = {v.id: v.start for v in SCENARIO.vehicles}


def state(uav: str, *, epoch: int = 0, mode: AgentMode = AgentMode.READY,
          position: Sequence[float] | None = None, next_wp: str | None = None,
          visited: Sequence[str] = (), known: Mapping[str, Sequence[str]] | None = None
          ) -> UavState:
    return UavState(
        uav_id=uav, stamp_ns=0, mission_epoch=epoch, mode=mode,
        position_enu_m=tuple(position if position is not None else START[uav]),
        velocity_enu_m_s=(0.0, 0.0), next_waypoint_index=0, next_waypoint_id=next_wp,
        visited_waypoint_ids=tuple(visited),
        known_visits=group_visits((u, w) for u, ws in (known or {}).items() for w in ws),
    )


def visit(uav: str, wp: str, epoch: int = 1) -> WaypointVisited:
    return WaypointVisited(uav_id=uav, waypoint_id=wp, mission_epoch=epoch, stamp_ns=0,
                           position_enu_m=POS[wp])


def arrive(d: Driver, uav: str, wp: str, epoch: int | None = None) -> None:
    """`uav`'s state at `wp`, then its visit report (the trust rules want both)."""
    epoch = d.core.epoch if epoch is None else epoch
    d.core.on_state(state(uav, epoch=epoch, mode=AgentMode.FLYING, position=POS[wp]), d.now)
    d.core.on_visit(visit(uav, wp, epoch), d.now)


def fly_route(d: Driver, uav: str, route: Sequence[str], epoch: int) -> None:
    """States of `uav` at each waypoint of `route` in turn, each listing those so far."""
    for i, w in enumerate(route):
        d.core.on_state(state(uav, epoch=epoch, mode=AgentMode.FLYING, position=POS[w],
                              visited=route[: i + 1]), d.now)


NO_LINK_GRACE = LeaderSettings(link_grace_s=0.0)
"""A token loss is a loss at once (the link grace has tests of its own)."""


class Driver:
    """Runs a core: solves its requests synchronously, keeps what it published."""

    def __init__(self, settings: LeaderSettings | None = None, now: float = 0.0) -> None:
        self.now = now
        self.core = LeaderCore(SCENARIO, settings or NO_LINK_GRACE, now)
        self.published: list[Assignment] = []
        self.obstacles: list[ObstacleDiscovered] = []
        self.requests: list[AssignRequest] = []
        self.log: list[str] = []

    def tick(self, dt: float = 0.1, *, solve: bool = True) -> Outbox:
        self.now += dt
        out = self.core.tick(self.now, int(self.now * 1e9))
        self._keep(out)
        if solve and out.request is not None:
            routes, error = solve_request(SCENARIO, out.request)
            self.core.on_routes(out.request, routes, self.now, error)
            again = self.core.tick(self.now, int(self.now * 1e9))
            self._keep(again)
            out.assignments += again.assignments
            out.log += again.log
            out.done = again.done
        return out

    def _keep(self, out: Outbox) -> None:
        self.published += out.assignments
        self.obstacles += out.obstacles
        self.log += out.log
        if out.request is not None:
            self.requests.append(out.request)

    def join(self, uavs: Sequence[str] = UAVS, **kwargs: object) -> None:
        for u in uavs:
            self.core.on_token(u, True, self.now)
            self.core.on_state(state(u, **kwargs), self.now)  # type: ignore[arg-type]

    def refresh(self, uavs: Sequence[str] | None = None, **states: UavState) -> None:
        """Fresh states: the given ones, else each UAV's latest again."""
        for u in uavs if uavs is not None else UAVS:
            s = states.get(u) or self.core.views[u].state
            if s is not None:
                self.core.on_state(s, self.now)


def routes_of(assignments: Sequence[Assignment]) -> dict[str, tuple[str, ...]]:
    return {a.uav_id: a.waypoint_ids for a in assignments if a.command is Command.FLY}


def assert_partition(routes: Mapping[str, Sequence[str]], waypoints: Sequence[str]) -> None:
    flat = [w for r in routes.values() for w in r]
    assert sorted(flat) == sorted(waypoints), routes


def started(settings: LeaderSettings | None = None) -> tuple[Driver, Outbox]:
    d = Driver(settings)
    d.join()
    out = d.tick()
    return d, out


# --- start ------------------------------------------------------------------------------


def test_waits_for_every_uav_then_assigns_all_waypoints_once() -> None:
    d = Driver()
    d.join(["u1", "u2"])
    assert d.tick().request is None
    d.core.on_token("u3", True, d.now)
    assert d.tick().request is None  # a token without a state is not ready
    d.core.on_state(state("u3", mode=AgentMode.STARTING), d.now)
    assert d.tick().request is None  # still connecting to its autopilot
    d.refresh()
    d.core.on_state(state("u3"), d.now)
    out = d.tick()
    assert out.request is not None and set(out.request.uav_ids) == set(UAVS)
    assert {a.uav_id for a in out.assignments} == set(UAVS)
    assert {a.mission_epoch for a in out.assignments} == {1}
    assert all(a.command is Command.FLY and a.leader_id == "leader" for a in out.assignments)
    assert_partition(routes_of(out.assignments), list(POS))
    for a in out.assignments:  # positions come from the scenario
        assert all(w.position_enu_m == POS[w.waypoint_id] for w in a.waypoints)
    assert d.core.phase is Phase.FLYING


def test_assignment_starts_from_current_positions() -> None:
    d = Driver()
    # u1 stands next to w6, far from its scenario start: it should take w6.
    d.join(["u2", "u3"])
    d.core.on_token("u1", True, d.now)
    d.core.on_state(state("u1", position=(79.0, 66.0)), d.now)
    out = d.tick()
    assert out.request is not None and out.request.starts["u1"] == (79.0, 66.0)
    assert routes_of(out.assignments)["u1"][0] == "w6"


def test_republishes_the_same_assignments_at_1_hz() -> None:
    d, first = started()
    assert len(first.assignments) == 3
    assert d.tick(0.4).assignments == []
    d.refresh()
    again = d.tick(0.7).assignments
    assert [a.waypoint_ids for a in again] == [a.waypoint_ids for a in first.assignments]
    assert {a.mission_epoch for a in again} == {1}


def test_fleet_timeout_flies_with_the_ready_uavs() -> None:
    d = Driver(LeaderSettings(fleet_timeout_s=2.0))
    d.join(["u1", "u3"])
    for _ in range(15):
        assert d.tick().request is None
        d.refresh(["u1", "u3"])
    out = d.tick(0.6)
    assert out.request is not None and set(out.request.uav_ids) == {"u1", "u3"}
    assert set(routes_of(out.assignments)) == {"u1", "u3"}
    assert_partition(routes_of(out.assignments), list(POS))
    assert any("fleet timeout" in line and "u2" in line for line in d.log)


def test_fleet_timeout_with_nobody_keeps_waiting() -> None:
    d = Driver(LeaderSettings(fleet_timeout_s=0.5))
    for _ in range(10):
        assert d.tick().request is None
    assert d.core.phase is Phase.WAITING
    d.join(["u2"])
    out = d.tick()
    assert out.request is not None and out.request.uav_ids == ("u2",)


# --- visits and completion --------------------------------------------------------------


def fly_everything(d: Driver, routes: Mapping[str, Sequence[str]], epoch: int) -> None:
    for u, route in routes.items():
        for i, w in enumerate(route):
            d.core.on_visit(visit(u, w, epoch), d.now)
            d.core.on_visit(visit(u, w, epoch), d.now)  # a repeated report changes nothing
            d.core.on_state(state(u, epoch=epoch, mode=AgentMode.FLYING, position=POS[w],
                                  visited=route[:i + 1]), d.now)


def test_completion_commands_hold_until_acknowledged() -> None:
    d, out = started(LeaderSettings(finish_timeout_s=30.0))
    routes = routes_of(out.assignments)
    fly_everything(d, routes, 1)
    assert d.core.duplicate_visits == []
    done = d.tick()
    assert done.assignments and {a.command for a in done.assignments} == {Command.HOLD}
    assert {a.mission_epoch for a in done.assignments} == {2}
    assert all(a.waypoints == () for a in done.assignments)
    assert not done.done and d.core.phase is Phase.FINISHING
    # two of three acknowledge: not done
    for u in ("u1", "u2"):
        d.core.on_state(state(u, epoch=2, mode=AgentMode.HOLDING), d.now)
    assert not d.tick(0.2).done
    assert {a.uav_id for a in d.tick(1.0).assignments} == set(UAVS)  # re-sent
    d.core.on_state(state("u3", epoch=2, mode=AgentMode.HOLDING), d.now)
    assert d.tick().done
    summary = d.core.summary()
    assert summary.complete and set(summary.visited) == set(POS)
    assert summary.mission_time_s is not None and summary.mission_time_s >= 0
    assert summary.final_epoch == 2
    assert [e["command"] for e in summary.to_json()["epochs"]] == ["fly", "hold"]  # type: ignore[index]


def test_land_option_and_finish_timeout() -> None:
    d, out = started(LeaderSettings(final_command=Command.LAND, finish_timeout_s=1.0))
    fly_everything(d, routes_of(out.assignments), 1)
    done = d.tick()
    assert {a.command for a in done.assignments} == {Command.LAND}
    assert not d.tick(0.5).done
    assert d.tick(0.6).done  # nobody acknowledged, but the timeout passed
    assert any("not acknowledged" in line for line in d.log)


def test_visits_known_from_states_alone() -> None:
    d, out = started()
    routes = routes_of(out.assignments)
    for u, route in routes.items():
        fly_route(d, u, route, 1)
    assert d.core.complete
    assert {w: v.uav_id for w, v in d.core.visits.items()} == \
        {w: u for u, r in routes.items() for w in r}


def crossed(d: Driver, routes: Mapping[str, Sequence[str]]) -> tuple[str, str, str]:
    """A reassignment crossing a visit: the UAV with the longest route is lost (token
    gone) and its last waypoint goes to another; (waypoint, old holder, new holder)."""
    owner = max(routes, key=lambda u: len(routes[u]))
    w = routes[owner][-1]
    d.core.on_token(owner, False, d.now)
    d.refresh()
    new = routes_of(d.tick().assignments)
    holder = next(u for u, r in new.items() if w in r)
    d.core.on_token(owner, True, d.now)
    return w, owner, holder


def test_a_second_uav_visiting_a_waypoint_is_reported() -> None:
    d, out = started()
    w, owner, holder = crossed(d, routes_of(out.assignments))
    arrive(d, owner, w, epoch=1)  # it held w in epoch 1
    arrive(d, holder, w, epoch=2)  # and the other in epoch 2
    assert d.core.duplicate_visits == [(w, holder)]
    assert d.core.visits[w].uav_id == owner


def test_visit_by_another_uav_strikes_the_waypoint_from_its_assignee() -> None:
    d, out = started()
    w, owner, holder = crossed(d, routes_of(out.assignments))
    before = dict(d.core.routes)
    arrive(d, owner, w, epoch=1)  # a report that crossed the reassignment
    d.refresh()
    new = d.tick()
    assert new.request is None  # no new solve, only the route trimmed
    new_routes = routes_of(new.assignments)
    assert {a.mission_epoch for a in new.assignments} == {3}
    assert new_routes[holder] == tuple(x for x in before[holder] if x != w)
    assert all(new_routes[u] == before[u] for u in before if u != holder)


def test_a_visit_of_a_waypoint_held_by_another_is_refused() -> None:
    d, out = started()
    routes = routes_of(out.assignments)
    owner = next(u for u, r in routes.items() if r)
    other = next(u for u in UAVS if u != owner)
    w = routes[owner][0]
    arrive(d, other, w)
    assert w not in d.core.visits
    assert d.core.rejections.by_reason() == {"visit_not_held": 1}
    # ... and its own claim from afar, in its states, is refused too once it has waited
    # PENDING_VISIT_S for states that show the pass (counted once)
    d.core.on_state(state(owner, epoch=1, mode=AgentMode.FLYING, visited=(w,)), d.now)
    assert d.core.rejections.by_reason() == {"visit_not_held": 1}  # waiting
    for _ in range(2):
        d.now += PENDING_VISIT_S
        d.core.on_state(state(owner, epoch=1, mode=AgentMode.FLYING, visited=(w,)), d.now)
    assert w not in d.core.visits
    assert d.core.rejections.by_reason() == {"visit_not_held": 1, "visit_far": 1}


def test_a_pass_is_kept_and_a_leg_is_timed_by_the_later_of_arrivals_and_stamps() -> None:
    """States over a congested link come late, in bursts, out of order. A pass its states
    showed counts for a claim that comes any time after (not only while the state is
    among the latest), and a leg between two states is timed by their stamps when they
    arrive together: a waypoint between them is passed if the vehicle could fly it."""
    d, out = started()
    routes = routes_of(out.assignments)
    u = next(u for u, r in routes.items() if len(r) >= 2)
    first, second = routes[u][0], routes[u][1]
    a, b = POS[first], POS[second]
    beyond = tuple(2 * q - p for p, q in zip(a, b, strict=True))  # past the second
    leg_s = 2.0 * math.dist(a, b) / 5.0  # a → b → beyond at v_max 5 m/s

    def at(position: Sequence[float], stamp_s: float, visited: Sequence[str]) -> UavState:
        return dataclasses.replace(state(u, epoch=1, mode=AgentMode.FLYING, position=position,
                                         visited=visited), stamp_ns=round(stamp_s * 1e9))

    # a burst: the state at the first waypoint and one beyond the second arrive together
    d.core.on_state(at(a, 1.0, [first]), d.now)
    d.core.on_state(at(beyond, 1.0 + leg_s, [first]), d.now + 0.01)
    # 40 states later (more than any window of latest states), the claim: credited
    for k in range(40):
        d.core.on_state(at(beyond, 2.0 + leg_s + k * 0.1, [first]), d.now + 0.02)
    d.core.on_state(at(beyond, 6.0 + leg_s, [first, second]), d.now + 0.03)
    assert d.core.visits[second].uav_id == u
    # the same burst with stamps too close for the way: no pass, the claim refused
    d2, _ = started()
    d2.core.on_state(at(a, 1.0, [first]), d2.now)
    d2.core.on_state(at(beyond, 1.5, [first, second]), d2.now + 0.01)
    d2.now += PENDING_VISIT_S + 0.1
    d2.core.on_state(at(beyond, 1.6, [first, second]), d2.now)
    assert second not in d2.core.visits
    assert d2.core.rejections.by_reason() == {"visit_far": 1}
    # the UAV's clock steps back an hour between the two states (NTP at boot): the leg is
    # timed by the arrivals, and a way that fits in them is a pass
    d3, _ = started()
    d3.core.on_state(at(a, 7200.0, [first]), d3.now)
    d3.core.on_state(at(beyond, 3600.0, [first, second]), d3.now + leg_s + 0.5)
    assert d3.core.visits[second].uav_id == u


# --- losses -----------------------------------------------------------------------------


def test_token_loss_reassigns_the_unvisited_waypoints_among_the_rest() -> None:
    d, out = started()
    routes = routes_of(out.assignments)
    lost = max(routes, key=lambda u: len(routes[u]))
    done_wp = routes[lost][0]
    arrive(d, lost, done_wp)
    d.core.on_token(lost, False, d.now)
    d.refresh()
    new = d.tick()
    assert new.request is not None and lost not in new.request.uav_ids
    new_routes = routes_of(new.assignments)
    assert set(new_routes) == set(UAVS) - {lost}
    assert {a.mission_epoch for a in new.assignments} == {2}
    assert_partition(new_routes, [w for w in POS if w != done_wp])
    assert all(a.uav_id != lost for a in new.assignments)  # no token: nothing sent to it
    assert any(f"{lost} lost (liveliness token gone)" in line for line in d.log)


def test_stale_state_loses_the_uav_and_tells_it_to_hold() -> None:
    d, _ = started(LeaderSettings(link_grace_s=0.0, stale_after_s=1.0))
    quiet = "u2"
    for _ in range(12):
        d.refresh([u for u in UAVS if u != quiet])
        new = d.tick()
    assert any(f"{quiet} lost (state stale" in line for line in d.log)
    held = [a for a in d.published if a.uav_id == quiet and a.mission_epoch == 2]
    assert held and held[0].command is Command.HOLD
    assert set(routes_of([a for a in d.published if a.mission_epoch == 2])) == {"u1", "u3"}
    assert new.assignments == [] or {a.mission_epoch for a in new.assignments} == {2}


def test_failsafe_beyond_the_grace_is_a_loss() -> None:
    d, _ = started(LeaderSettings(link_grace_s=0.0, failsafe_grace_s=0.5))
    d.core.on_state(state("u1", epoch=1, mode=AgentMode.FAILSAFE), d.now)
    d.refresh(["u2", "u3"])
    assert d.tick(0.3).request is None
    d.refresh()
    out = d.tick(0.3)
    assert out.request is not None and set(out.request.uav_ids) == {"u2", "u3"}


def fly_state(d: Driver, uav: str, mode: AgentMode = AgentMode.FLYING) -> UavState:
    """`uav` at its start under the current epoch, heading for its next waypoint."""
    route = d.core.routes.get(uav, ())
    return state(uav, epoch=d.core.epoch, mode=mode, next_wp=route[0] if route else None)


@pytest.mark.parametrize("fault", [AgentMode.FAILSAFE, AgentMode.STALLED])
def test_a_uav_holding_for_a_fault_beyond_the_grace_is_lost_for_tasking(
        fault: AgentMode) -> None:
    d, out = started(LeaderSettings(link_grace_s=0.0, failsafe_grace_s=2.0, stall_grace_s=2.0))
    routes = routes_of(out.assignments)
    victim = max(routes, key=lambda u: len(routes[u]))
    done_wp = routes[victim][0]
    arrive(d, victim, done_wp)
    healthy = [u for u in UAVS if u != victim]
    # The agent is alive and keeps publishing its state, in the fault mode.
    for _ in range(19):
        d.core.on_state(fly_state(d, victim, fault), d.now)
        d.refresh(healthy, **{u: fly_state(d, u) for u in healthy})
        assert d.tick().request is None, "lost before the grace passed"
    d.core.on_state(fly_state(d, victim, fault), d.now)
    d.refresh(healthy, **{u: fly_state(d, u) for u in healthy})
    new = d.tick(0.2)
    assert new.request is not None and set(new.request.uav_ids) == set(healthy)
    second = [a for a in new.assignments if a.mission_epoch == 2]
    assert {a.uav_id for a in second} == set(UAVS)
    new_routes = routes_of(second)
    assert set(new_routes) == set(healthy)
    assert_partition(new_routes, [w for w in POS if w != done_wp])
    held = [a for a in second if a.uav_id == victim]
    assert len(held) == 1 and held[0].command is Command.HOLD and held[0].waypoints == ()
    assert d.core.fleet == tuple(healthy) and d.core.dropped == {victim}
    assert any(f"{victim} lost ({fault.value} for 2." in line for line in d.log)


def test_a_fault_shorter_than_the_grace_changes_nothing() -> None:
    d, _ = started(LeaderSettings(link_grace_s=0.0, failsafe_grace_s=1.0))
    for _ in range(3):
        for _ in range(8):  # 0.8 s in failsafe, then flying again
            d.core.on_state(fly_state(d, "u1", AgentMode.FAILSAFE), d.now)
            d.refresh(["u2", "u3"])
            assert d.tick().request is None
        d.core.on_state(fly_state(d, "u1"), d.now)
        d.refresh(["u2", "u3"])
        assert d.tick().request is None
    assert d.core.epoch == 1 and d.core.fleet == UAVS


def test_a_stall_has_its_own_longer_grace() -> None:
    settings = LeaderSettings(failsafe_grace_s=1.0, stall_grace_s=3.0)
    assert settings.grace_s(AgentMode.STALLED) == 3.0
    assert settings.grace_s(AgentMode.FAILSAFE) == 1.0
    assert LeaderSettings().stall_grace_s > LeaderSettings().failsafe_grace_s
    d, _ = started(settings)
    for _ in range(25):  # 2.5 s stalled: past the failsafe grace, within the stall grace
        d.core.on_state(fly_state(d, "u1", AgentMode.STALLED), d.now)
        d.refresh(["u2", "u3"])
        assert d.tick().request is None
    assert d.core.fleet == UAVS
    for _ in range(8):
        d.core.on_state(fly_state(d, "u1", AgentMode.STALLED), d.now)
        d.refresh(["u2", "u3"])
        d.tick()
    assert "u1" not in d.core.fleet
    with pytest.raises(LeaderSettingsError, match="stall_grace_s"):
        LeaderSettings(stall_grace_s=-1.0)


def lose_to_failsafe(d: Driver, victim: str, grace_s: float) -> None:
    healthy = [u for u in UAVS if u != victim]
    for _ in range(int(grace_s / 0.1) + 3):
        d.core.on_state(fly_state(d, victim, AgentMode.FAILSAFE), d.now)
        d.refresh(healthy, **{u: fly_state(d, u) for u in healthy})
        d.tick()
    assert victim not in d.core.fleet


def test_a_recovered_uav_stands_by_until_the_next_reassignment() -> None:
    d, _ = started(LeaderSettings(link_grace_s=0.0, failsafe_grace_s=0.5, stale_after_s=1.0))
    lose_to_failsafe(d, "u1", 0.5)
    epoch = d.core.epoch
    routes = dict(d.core.routes)
    # Back: the agent took over again and holds (it was told to hold).
    for _ in range(30):
        d.core.on_state(state("u1", epoch=epoch, mode=AgentMode.HOLDING), d.now)
        d.refresh(["u2", "u3"])
        out = d.tick()
        assert out.request is None, "its return alone must not reassign"
    assert d.core.ready("u1", d.now) and d.core.epoch == epoch and d.core.routes == routes
    assert d.core.fleet == ("u2", "u3")
    republished = [a for a in d.published if a.uav_id == "u1" and a.mission_epoch == epoch]
    assert republished and all(a.command is Command.HOLD for a in republished)
    # u3 is lost: the next reassignment takes u1 in again.
    d.core.on_token("u3", False, d.now)
    d.core.on_state(state("u1", epoch=epoch, mode=AgentMode.HOLDING), d.now)
    d.refresh(["u2"])
    new = d.tick()
    assert new.request is not None and set(new.request.uav_ids) == {"u1", "u2"}
    assert set(routes_of(new.assignments)) == {"u1", "u2"}
    assert_partition(routes_of(new.assignments), list(POS))
    assert d.core.dropped == {"u3"}
    assert any("u1 back from standby" in line for line in d.log)


def test_a_recovered_uav_joins_at_once_when_nobody_else_is_left() -> None:
    d, _ = started(LeaderSettings(link_grace_s=0.0, failsafe_grace_s=0.5))
    d.core.on_token("u2", False, d.now)
    d.core.on_token("u3", False, d.now)
    lose_to_failsafe(d, "u1", 0.5)
    assert d.core.fleet == () and d.core.dropped == set(UAVS)
    d.core.on_state(state("u1", epoch=d.core.epoch, mode=AgentMode.HOLDING), d.now)
    back = d.tick()
    assert back.request is not None and back.request.uav_ids == ("u1",)
    assert sorted(routes_of(back.assignments)["u1"]) == sorted(POS)


def test_a_loss_during_a_solve_discards_its_result_and_solves_again() -> None:
    d, _ = started()
    d.core.on_token("u1", False, d.now)
    d.refresh()
    first = d.tick(solve=False).request
    assert first is not None and set(first.uav_ids) == {"u2", "u3"}
    routes, error = solve_request(SCENARIO, first)
    d.core.on_token("u2", False, d.now)  # lost while the solve ran
    d.core.on_routes(first, routes, d.now, error)
    d.refresh(["u3"])
    out = d.tick()
    assert any("discarding" in line for line in d.log)
    assert out.request is not None and out.request.uav_ids == ("u3",)
    assert routes_of(out.assignments) == {"u3": tuple(POS)} or \
        sorted(routes_of(out.assignments)["u3"]) == sorted(POS)


def test_keeps_the_waypoint_each_uav_flies_to() -> None:
    d, out = started()
    routes = routes_of(out.assignments)
    lost = "u3"
    for u in ("u1", "u2"):
        if routes[u]:
            d.core.on_state(state(u, epoch=1, mode=AgentMode.FLYING, next_wp=routes[u][0],
                                  position=START[u]), d.now)
    d.core.on_token(lost, False, d.now)
    new = d.tick()
    assert new.request is not None
    for u in ("u1", "u2"):
        if routes[u]:
            assert new.request.pinned[u] == routes[u][0]
            assert routes[u][0] not in new.request.waypoint_ids
            assert routes_of(new.assignments)[u][0] == routes[u][0]
    assert_partition(routes_of(new.assignments), list(POS))


def test_everyone_lost_then_one_comes_back() -> None:
    d, _ = started(LeaderSettings(link_grace_s=0.0, stale_after_s=1.0))
    for u in UAVS:
        d.core.on_token(u, False, d.now)
    out = d.tick()
    assert out.request is None
    assert any("no UAV left" in line for line in d.log)
    assert d.core.fleet == ()
    d.tick(2.0)
    d.join(["u2"], epoch=2, mode=AgentMode.HOLDING)
    back = d.tick()
    assert back.request is not None and back.request.uav_ids == ("u2",)
    assert sorted(routes_of(back.assignments)["u2"]) == sorted(POS)


def test_a_new_uav_joins_the_mission() -> None:
    d = Driver(LeaderSettings(fleet_timeout_s=0.5))
    d.join(["u1", "u2"])
    for _ in range(6):
        d.refresh(["u1", "u2"])
        d.tick()
    assert set(routes_of(d.published)) == {"u1", "u2"}
    d.join(["u3"])
    d.refresh(["u1", "u2"])
    out = d.tick()
    assert out.request is not None and set(out.request.uav_ids) == set(UAVS)
    assert set(routes_of(out.assignments)) == set(UAVS)


# --- restarted leader -------------------------------------------------------------------


def test_restarted_leader_rebuilds_from_states() -> None:
    d = Driver(LeaderSettings(rebuild_window_s=2.0))
    visited = {"u1": ("w1",), "u2": ("w3", "w4"), "u3": ()}
    for u in UAVS:
        d.core.on_token(u, True, d.now)
        d.core.on_state(state(u, epoch=3 if u != "u3" else 2, mode=AgentMode.FLYING,
                              visited=visited[u]), d.now)
    for _ in range(15):
        assert d.tick().request is None
        d.refresh()
    out = d.tick(0.6)
    assert out.request is not None
    assert set(out.request.waypoint_ids) == {"w2", "w5", "w6"}
    assert {a.mission_epoch for a in out.assignments} == {4}
    assert_partition(routes_of(out.assignments), ["w2", "w5", "w6"])
    assert any("mission in progress" in line for line in d.log)
    assert d.core.joined_in_progress
    for u, route in routes_of(out.assignments).items():
        fly_route(d, u, visited[u] + route, 4)
    d.tick()
    assert d.core.complete and d.core.mission_time_s() is None  # it did not see the start


def test_restarted_leader_learns_the_visits_of_a_dead_uav_from_a_live_one() -> None:
    """u3 visited w5 and died before the restart: only the others' known visits say so."""
    d = Driver(LeaderSettings(rebuild_window_s=1.0))
    known = {"u1": ("w1",), "u3": ("w5",), "u2": ("w3",)}
    d.core.on_token("u1", True, d.now)
    d.core.on_state(state("u1", epoch=3, mode=AgentMode.FLYING, visited=("w1",),
                          known=known), d.now)
    d.core.on_token("u2", True, d.now)
    d.core.on_state(state("u2", epoch=3, mode=AgentMode.FLYING, visited=("w3",),
                          known={"u2": ("w3",), "u3": ("w5",)}), d.now)
    for _ in range(12):
        d.refresh(["u1", "u2"])
        d.tick()
    out = [a for a in d.published if a.mission_epoch == 4]
    assert d.core.visits["w5"].uav_id == "u3" and d.core.visits["w5"].mission_epoch is None
    assert d.core.visits["w1"].mission_epoch == 3  # first hand: u1's own list
    assert d.core.duplicate_visits == []
    assert set(d.requests[0].waypoint_ids) == {"w2", "w4", "w6"}
    assert_partition(routes_of(out), ["w2", "w4", "w6"])
    # The assignments carry every visit known, by visitor.
    assert {(u, w) for a in out for u, w in visit_pairs(a.known_visits)} == \
        {("u1", "w1"), ("u2", "w3"), ("u3", "w5")}


def test_one_uav_alone_cannot_make_up_the_visits_of_a_dead_one() -> None:
    """Second-hand visits need every other present UAV (up to two) to agree, and never
    complete the mission: u1 claims that the dead u3 visited everything."""
    d = Driver(LeaderSettings(rebuild_window_s=1.0))
    d.core.on_token("u1", True, d.now)
    d.core.on_state(state("u1", epoch=3, mode=AgentMode.FLYING,
                          known={"u3": tuple(POS)}), d.now)
    d.core.on_token("u2", True, d.now)
    d.core.on_state(state("u2", epoch=3, mode=AgentMode.FLYING), d.now)
    for _ in range(12):
        d.refresh(["u1", "u2"])
        d.tick()
    assert d.core.visits == {} and not d.core.complete
    assert d.core.rejections.by_reason() == {"gossip_uncorroborated": len(POS)}
    assert set(d.requests[0].waypoint_ids) == set(POS)


def test_second_hand_visits_never_complete_the_mission() -> None:
    d = Driver(LeaderSettings(rebuild_window_s=1.0))
    d.core.on_token("u1", True, d.now)
    d.core.on_state(state("u1", epoch=3, mode=AgentMode.HOLDING, visited=("w1", "w2"),
                          known={"u3": ("w3", "w4", "w5", "w6")}), d.now)
    for _ in range(12):
        d.refresh(["u1"])
        d.tick()
    assert not d.core.complete and len(d.core.visits) == 5  # one left to fly first hand
    assert d.core.rejections.by_reason() == {"gossip_uncorroborated": 1}


def test_assignments_carry_the_known_visits_and_their_resends_catch_up() -> None:
    d, out = started()
    assert all(a.known_visits == () for a in out.assignments)
    routes = routes_of(out.assignments)
    owner = next(u for u, r in routes.items() if r)
    w = routes[owner][0]
    arrive(d, owner, w)
    d.refresh()
    again = d.tick(1.1).assignments
    assert again and {a.mission_epoch for a in again} == {1}
    assert all(list(visit_pairs(a.known_visits)) == [(owner, w)] for a in again)


def test_a_visit_known_second_hand_then_first_hand_is_one_visit() -> None:
    d, out = started()
    routes = routes_of(out.assignments)
    owner = next(u for u, r in routes.items() if r)
    other = next(u for u in UAVS if u != owner)
    w = routes[owner][0]
    d.core.on_state(state(other, epoch=1, mode=AgentMode.FLYING, known={owner: (w,)}), d.now)
    arrive(d, owner, w)
    d.core.on_state(state(owner, epoch=1, mode=AgentMode.FLYING, visited=(w,)), d.now)
    assert d.core.duplicate_visits == [] and d.core.visits[w].uav_id == owner
    d.core.on_state(state(other, epoch=1, mode=AgentMode.FLYING, known={"stranger": (w,)}),
                    d.now)
    assert d.core.unknown_reports == 1


def test_restarted_leader_puts_a_uav_in_failsafe_on_standby() -> None:
    d = Driver(LeaderSettings(link_grace_s=0.0, rebuild_window_s=1.0, failsafe_grace_s=0.5))
    for u in UAVS:
        d.core.on_token(u, True, d.now)
    for _ in range(12):
        for u in ("u1", "u2"):
            d.core.on_state(state(u, epoch=2, mode=AgentMode.HOLDING), d.now)
        d.core.on_state(state("u3", epoch=2, mode=AgentMode.FAILSAFE), d.now)
        d.tick()
    assert set(d.core.fleet) == {"u1", "u2"} and d.core.dropped == {"u3"}
    assert_partition(d.core.routes, list(POS))
    for _ in range(20):  # u3 recovers: it holds, its recovery alone reassigns nothing
        d.core.on_state(state("u3", epoch=d.core.epoch, mode=AgentMode.HOLDING), d.now)
        d.refresh(["u1", "u2"])
        assert d.tick().request is None


def test_restarted_leader_with_everything_visited_just_finishes() -> None:
    d = Driver(LeaderSettings(rebuild_window_s=0.5))
    for u, vis in zip(UAVS, (("w1", "w2"), ("w3", "w4"), ("w5", "w6")), strict=True):
        d.core.on_token(u, True, d.now)
        d.core.on_state(state(u, epoch=5, mode=AgentMode.HOLDING, visited=vis), d.now)
    d.tick()
    out = d.tick(0.5)
    assert out.request is None
    assert {a.command for a in out.assignments} == {Command.HOLD}
    assert {a.mission_epoch for a in out.assignments} == {6}


# --- obstacles, unknown senders ---------------------------------------------------------


def test_discovered_obstacles_are_republished_and_versioned() -> None:
    d, _ = started(LeaderSettings(link_grace_s=0.0, obstacle_republish_period_s=1.0))
    report = ObstacleDiscovered(
        reporter_id="u1", obstacle_id="new1", obstacle_map_version=0, stamp_ns=5,
        geometry=BoxGeometry(min_enu_m=(20.0, 40.0), max_enu_m=(25.0, 50.0)))
    d.core.on_obstacle(report, d.now)
    d.core.on_obstacle(report, d.now)  # the same id again: no new version
    out = d.tick()
    assert [o.obstacle_id for o in out.obstacles] == ["new1"]
    assert out.obstacles[0].reporter_id == "leader"
    assert out.obstacles[0].obstacle_map_version == 1 == d.core.obstacle_map_version
    d.refresh()
    assert d.tick(0.5).obstacles == []
    assert [o.obstacle_id for o in d.tick(0.6).obstacles] == ["new1"]
    d.core.on_token("u2", False, d.now)
    d.refresh(["u1", "u3"])
    d.tick()
    assert {a.obstacle_map_version for a in d.published if a.mission_epoch == 2} == {1}


def test_unknown_uavs_and_waypoints_are_ignored_and_counted() -> None:
    d, _ = started()
    d.core.on_token("stranger", True, d.now)
    d.core.on_state(UavState(
        uav_id="stranger", stamp_ns=0, mission_epoch=9, mode=AgentMode.FLYING,
        position_enu_m=(0.0, 0.0), velocity_enu_m_s=(0.0, 0.0), next_waypoint_index=0,
        next_waypoint_id=None, visited_waypoint_ids=("w1",)), d.now)
    d.core.on_visit(WaypointVisited(uav_id="u1", waypoint_id="nowhere", mission_epoch=1,
                                    stamp_ns=0, position_enu_m=(0.0, 0.0)), d.now)
    assert d.core.unknown_reports == 3
    assert "w1" not in d.core.visits and d.core.max_seen_epoch < 9


@pytest.mark.parametrize("kwargs", [
    {"stale_after_s": 0.0}, {"fleet_timeout_s": float("nan")}, {"failsafe_grace_s": -1.0},
    {"republish_period_s": float("inf")}, {"final_command": Command.FLY},
])
def test_settings_are_checked(kwargs: dict[str, object]) -> None:
    with pytest.raises(LeaderSettingsError, match=next(iter(kwargs))):
        LeaderSettings(**kwargs)  # type: ignore[arg-type]


# --- routes -----------------------------------------------------------------------------


def test_solve_request_partitions_random_subsets() -> None:
    rng = np.random.default_rng(4)
    ids = list(POS)
    for _ in range(5):
        uavs = tuple(sorted(rng.choice(UAVS, size=rng.integers(1, 4), replace=False)))
        wps = tuple(w for w in ids if rng.random() < 0.6)
        starts = {u: tuple(float(x) for x in rng.uniform(0, 90, 2)) for u in uavs}
        request = AssignRequest(uavs, starts, wps, {}, "test", 1)
        routes, error = solve_request(SCENARIO, request)
        assert error is None
        assert set(routes) == set(uavs)
        assert_partition(routes, wps)


def test_solve_request_starts_inside_an_obstacle_margin() -> None:
    # (54.5, 17) is inside o1's safety margin: the start is pushed out, not dropped.
    request = AssignRequest(("u1",), {"u1": (54.5, 17.0)}, ("w2", "w4"), {}, "test", 1)
    routes, error = solve_request(SCENARIO, request)
    assert error is None and sorted(routes["u1"]) == ["w2", "w4"]


def test_push_out_leaves_free_points_alone_and_clears_inside_points() -> None:
    obstacles = assignment_obstacles(SCENARIO, {})
    assert push_out((10.0, 10.0), obstacles) == (10.0, 10.0)
    moved = push_out((55.0, 17.0), obstacles)
    assert not any(o.contains(np.array(moved)) for o in obstacles)
    assert abs(moved[0] - 54.0) < 0.1 and moved[1] == 17.0


def test_greedy_fallback_gives_every_waypoint_once() -> None:
    routes = greedy_routes({"a": (0.0, 0.0), "b": (100.0, 0.0)},
                           {"p": (10.0, 0.0), "q": (90.0, 0.0), "r": (20.0, 0.0)},
                           {"a": 1.0, "b": 1.0})
    assert routes == {"a": ["p", "r"], "b": ["q"]}


def test_reported_obstacles_join_the_assignment_obstacles() -> None:
    tri = ObstacleDiscovered(
        reporter_id="u1", obstacle_id="t", obstacle_map_version=0, stamp_ns=0,
        geometry=PolytopeGeometry.from_ab([[-1, 0], [0, -1], [1, 1]], [0, 0, 4]))
    flat3d = ObstacleDiscovered(
        reporter_id="u1", obstacle_id="x", obstacle_map_version=0, stamp_ns=0,
        geometry=BoxGeometry(min_enu_m=(0.0, 0.0, 0.0), max_enu_m=(1.0, 1.0, 1.0)))
    both = assignment_obstacles(SCENARIO, {"t": tri, "x": flat3d})
    assert [o.id for o in both] == ["o1", "t"]  # the 3D box does not fit a 2D mission
    assert both[1].contains(np.array([1.0, 1.0])) and not both[1].contains(np.array([3.0, 3.0]))
    # the assignment uses them: one covering w1 makes it unreachable, and the
    # nearest-first fallback takes over (and says why)
    cover = ObstacleDiscovered(
        reporter_id="u1", obstacle_id="cover", obstacle_map_version=0, stamp_ns=0,
        geometry=BoxGeometry(min_enu_m=(38.0, -2.0), max_enu_m=(42.0, 2.0)))
    request = AssignRequest(("u1", "u2"), {"u1": (0.0, 0.0), "u2": (0.0, 30.0)},
                            ("w1", "w3"), {}, "test", 1)
    assert solve_request(SCENARIO, request)[1] is None
    routes, error = solve_request(SCENARIO, request, {"cover": cover})
    assert error is not None
    assert_partition(routes, ["w1", "w3"])


def test_leader_command_line_sets_the_failsafe_grace_and_rejects_a_bad_one() -> None:
    import argparse

    from agent.cli.cmd_leader import add_arguments, settings_from_args
    from planner.fields import ScenarioError

    p = argparse.ArgumentParser()
    add_arguments(p)
    s = settings_from_args(p.parse_args(["x.yaml", "--failsafe-grace", "7.5",
                                         "--stall-grace", "20"]))
    assert s.failsafe_grace_s == 7.5 and s.stall_grace_s == 20.0
    assert settings_from_args(p.parse_args(["x.yaml"])).failsafe_grace_s == 3.0
    with pytest.raises(ScenarioError, match="failsafe_grace_s"):
        settings_from_args(p.parse_args(["x.yaml", "--failsafe-grace", "-1"]))


# --- visits made while the leader did not hear the UAV ---------------------------------


def test_a_visit_made_in_a_silence_of_its_states_is_credited_if_it_could_be_flown() -> None:
    """A link cut or a router restart: the UAV's states stop, it flies on and visits a
    waypoint, its states come back listing it. The leader never saw a state near it, but
    the way from the last state before the silence by the waypoint to the first after it
    fits in the silence at v_max: credited. A claim no vehicle could have flown is not."""
    d, out = started()
    routes = routes_of(out.assignments)
    u = next(u for u, r in routes.items() if len(r) >= 2)
    first, second = routes[u][0], routes[u][1]
    fly_route(d, u, [first], 1)  # its states at its first waypoint
    d.now += 12.0  # 12 s silent: 60 m at 5 m/s
    after = tuple(float(x) + 1.0 for x in POS[second])
    d.core.on_state(state(u, epoch=1, mode=AgentMode.FLYING, position=after,
                          visited=[first, second]), d.now)
    assert d.core.visits[second].uav_id == u
    # the same claim after a silence too short to have flown it is refused
    d2, _ = started()
    fly_route(d2, u, [first], 1)
    d2.now += 1.5
    d2.core.on_state(state(u, epoch=1, mode=AgentMode.FLYING, position=START[u],
                           visited=[first, second]), d2.now)
    d2.now += PENDING_VISIT_S + 0.1  # the claim waited for states that show the pass
    d2.core.on_state(state(u, epoch=1, mode=AgentMode.FLYING, position=START[u],
                           visited=[first, second]), d2.now)
    assert second not in d2.core.visits
    assert d2.core.rejections.by_reason().get("visit_far", 0) == 1


def test_gap_reaches_bounds_the_way_by_the_silence() -> None:
    from agent.trust import gap_reaches

    assert gap_reaches((0.0, 0.0), (0.0, 0.0), 8.0, (20.0, 0.0), 5.0, 0.0)  # 40 m in 8 s
    assert not gap_reaches((0.0, 0.0), (0.0, 0.0), 7.0, (20.0, 0.0), 5.0, 0.0)
    assert gap_reaches((0.0, 0.0), (0.0, 0.0), 7.0, (20.0, 0.0), 5.0, 3.0)  # within radius
    assert not gap_reaches((0.0, 0.0), (0.0, 0.0, 0.0), 9.0, (1.0, 0.0), 5.0, 0.0)
    assert not gap_reaches((0.0, 0.0), (0.0, 0.0), float("nan"), (1.0, 0.0), 5.0, 0.0)


def test_the_silence_is_judged_at_the_vehicles_time_scale() -> None:
    """Simulated vehicles flying 8× faster than the leader's clock cover 8× the way in a
    silence: a way back to its start by the second waypoint (~120 m) in 3.5 s, refused
    at scale 1 (17.5 m of reach), is credited at scale 8 (140 m)."""
    d, out = started(LeaderSettings(link_grace_s=0.0, time_scale=8.0))
    routes = routes_of(out.assignments)
    u = next(u for u, r in routes.items() if len(r) >= 2)
    first, second = routes[u][0], routes[u][1]
    fly_route(d, u, [first], 1)
    d.now += 3.5
    d.core.on_state(state(u, epoch=1, mode=AgentMode.FLYING, position=START[u],
                          visited=[first, second]), d.now)
    assert d.core.visits[second].uav_id == u
