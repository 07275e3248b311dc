"""The operator's lifecycle in the leader's core (no sockets): commands and their trust
rules, standing orders and acks, the fleet rules for paused / taken-over / returning
UAVs, the link grace, abort, and the battery (budgets, shortfall, reserve)."""

from __future__ import annotations

from dataclasses import replace

import pytest

from agent.leader import LeaderSettings, Phase
from agent.leader_routes import solve_request
from comms.messages import (
    AckResult,
    AgentMode,
    Command,
    CommandAck,
    ControlAction,
    FlightOrder,
    FlightPhase,
    OperatorCommand,
    UavState,
)
from planner.scenario import scenario_from_dict
from planner.tasking import greedy_routes
from tests.test_leader import (
    NO_LINK_GRACE,
    POS,
    SCENARIO,
    SMALL,
    UAVS,
    Driver,
    arrive,
    state,
)

NOW_NS = 1_700_000_000 * 10**9


class Ops(Driver):
    """A driver that also keeps the orders and acks the core publishes."""

    def __init__(self, settings: LeaderSettings | None = None) -> None:
        super().__init__(settings)
        self.orders: list[FlightOrder] = []
        self.acks: list[CommandAck] = []
        self.next_id = 1

    def tick(self, dt: float = 0.1, *, solve: bool = True):  # type: ignore[no-untyped-def]
        out = super().tick(dt, solve=solve)
        self.orders += out.orders
        self.acks += out.acks
        return out

    def command(self, action: ControlAction, uav: str | None = None, *,
                operator: str = "operator", command_id: int | None = None,
                stamp_ns: int = NOW_NS) -> OperatorCommand:
        cid = self.next_id if command_id is None else command_id
        self.next_id = max(self.next_id, cid) + 1
        cmd = OperatorCommand(operator_id=operator, command_id=cid, action=action,
                              uav_id=uav, stamp_ns=stamp_ns)
        self.core.on_command(cmd, self.now, NOW_NS)
        self.tick()
        return cmd

    def results(self, command_id: int) -> list[AckResult]:
        return [a.result for a in self.acks if a.command_id == command_id]

    def order(self, uav: str) -> FlightOrder:
        return [o for o in self.orders if o.uav_id == uav][-1]

    def report_orders(self, uavs: tuple[str, ...] = UAVS, **modes: AgentMode) -> None:
        """Each UAV's state says it applied its current order."""
        for u in uavs:
            s = self.core.views[u].state
            assert s is not None
            self.core.on_state(replace(s, order_seq=self.core.orders.orders[u].seq,
                                       mode=modes.get(u, s.mode)), self.now)


def flying(settings: LeaderSettings | None = None) -> Ops:
    d = Ops(settings or NO_LINK_GRACE)
    d.join()
    d.tick()
    for u in UAVS:
        d.core.on_state(state(u, epoch=d.core.epoch, mode=AgentMode.FLYING), d.now)
    return d


# --- orders and acks ------------------------------------------------------------------


def test_orders_start_wait_and_the_first_assignment_is_made_before_go() -> None:
    d = Ops(NO_LINK_GRACE)
    d.join()
    out = d.tick()
    assert d.core.epoch == 1 and out.assignments, "routes are known before go"
    assert {o.uav_id for o in d.orders} == set(UAVS)
    assert all(o.phase is FlightPhase.WAIT and o.order_seq == 0 for o in d.orders)


def test_go_orders_fly_acks_accepted_then_applied() -> None:
    d = Ops(NO_LINK_GRACE)
    d.join()
    d.tick()
    cmd = d.command(ControlAction.GO)
    assert d.results(cmd.command_id) == [AckResult.ACCEPTED]
    assert all(d.order(u).phase is FlightPhase.FLY and d.order(u).order_seq == 1
               for u in UAVS)
    d.report_orders(("u1", "u2"))
    d.tick()
    assert d.results(cmd.command_id) == [AckResult.ACCEPTED], "u3 has not applied it yet"
    d.report_orders(("u3",))
    d.tick()
    assert d.results(cmd.command_id) == [AckResult.ACCEPTED, AckResult.APPLIED]
    applied = next(a for a in d.acks if a.result is AckResult.APPLIED)
    assert set(applied.applied_uav_ids) == set(UAVS)


def test_orders_are_resent_at_1_hz_to_every_uav_with_a_token() -> None:
    d = Ops(NO_LINK_GRACE)
    d.join()
    d.tick()
    d.orders.clear()
    for _ in range(5):
        d.refresh()
        d.tick(0.25)
    per_uav = {u: sum(1 for o in d.orders if o.uav_id == u) for u in UAVS}
    assert all(n == 1 for n in per_uav.values()), per_uav


def test_a_command_not_applied_in_time_times_out_saying_by_whom() -> None:
    d = Ops(replace(NO_LINK_GRACE, command_ack_timeout_s=1.0, stale_after_s=5.0))
    d.join()
    d.tick()
    cmd = d.command(ControlAction.PAUSE, "u2")
    assert d.order("u2").phase is FlightPhase.PAUSE
    assert d.order("u1").phase is FlightPhase.WAIT, "only u2 is paused"
    for _ in range(12):
        d.refresh()
        d.tick()
    assert d.results(cmd.command_id) == [AckResult.ACCEPTED, AckResult.TIMED_OUT]
    late = next(a for a in d.acks if a.result is AckResult.TIMED_OUT)
    assert "u2" in late.detail


@pytest.mark.parametrize(("kwargs", "reason"), [
    ({"operator": "mallory"}, "unknown_operator"),
    ({"stamp_ns": NOW_NS + 60 * 10**9}, "future_stamp"),
    ({"stamp_ns": NOW_NS - 600 * 10**9}, "stale_stamp"),
    ({"uav": "u9"}, "unknown_uav"),
])
def test_a_forged_command_is_refused_counted_and_changes_nothing(
        kwargs: dict[str, object], reason: str) -> None:
    d = Ops(NO_LINK_GRACE)
    d.join()
    d.tick()
    uav = kwargs.pop("uav", None)
    cmd = d.command(ControlAction.GO, uav, **kwargs)  # type: ignore[arg-type]
    assert d.results(cmd.command_id) == [AckResult.REFUSED]
    refusal = next(a for a in d.acks if a.result is AckResult.REFUSED)
    assert refusal.detail.startswith(reason)
    assert d.core.rejections.by_reason() == {reason: 1}
    assert all(o.phase is FlightPhase.WAIT for o in d.orders)


def test_a_replayed_command_id_is_refused() -> None:
    d = Ops(NO_LINK_GRACE)
    d.join()
    d.tick()
    first = d.command(ControlAction.GO, command_id=100)
    d.command(ControlAction.PAUSE, command_id=100)
    d.command(ControlAction.PAUSE, command_id=50)
    assert d.results(first.command_id)[0] is AckResult.ACCEPTED
    assert [a.result for a in d.acks if a.action is ControlAction.PAUSE] == \
        [AckResult.REFUSED, AckResult.REFUSED]
    assert d.core.rejections.by_reason() == {"command_replay": 2}
    assert all(d.order(u).phase is FlightPhase.FLY for u in UAVS)
    d.command(ControlAction.PAUSE, command_id=101)
    assert all(d.order(u).phase is FlightPhase.PAUSE for u in UAVS)


def test_a_second_operator_id_is_taken_when_configured() -> None:
    d = Ops(replace(NO_LINK_GRACE, operator_ids=("operator", "backup")))
    d.join()
    d.tick()
    cmd = d.command(ControlAction.GO, operator="backup")
    assert d.results(cmd.command_id) == [AckResult.ACCEPTED]


def test_every_change_takes_the_next_order_seq() -> None:
    d = flying()
    seqs = []
    for action, uav in [(ControlAction.GO, None), (ControlAction.PAUSE, "u1"),
                        (ControlAction.RESUME, "u1"), (ControlAction.PAUSE, None)]:
        d.command(action, uav)
        seqs.append(d.core.orders.seq)
    assert seqs == [1, 2, 3, 4]
    assert d.order("u1").order_seq == 4 and d.order("u1").phase is FlightPhase.PAUSE


# --- fleet rules ----------------------------------------------------------------------


def test_idle_is_not_ready_a_uav_that_refused_to_fly_is_not_assigned() -> None:
    d = Ops(replace(NO_LINK_GRACE, fleet_timeout_s=1.0))
    d.join(("u1", "u2"))
    d.join(("u3",), mode=AgentMode.IDLE)
    for _ in range(12):
        d.refresh()
        d.tick()
    assert d.core.epoch == 1 and set(d.core.fleet) == {"u1", "u2"}


def test_a_paused_uav_keeps_its_route() -> None:
    d = flying()
    d.command(ControlAction.GO)
    routes = dict(d.core.routes)
    d.command(ControlAction.PAUSE, "u2")
    for _ in range(10):
        d.refresh({u: state(u, epoch=d.core.epoch, mode=AgentMode.PAUSED if u == "u2" else
                            AgentMode.FLYING) for u in UAVS})  # type: ignore[arg-type]
        d.tick()
    assert d.core.routes == routes and d.core.epoch == 1


def test_a_uav_taken_over_is_lost_at_once_and_rejoins_when_released() -> None:
    d = flying()
    d.command(ControlAction.GO)
    held = set(d.core.routes["u2"])
    d.core.on_state(state("u2", epoch=d.core.epoch, mode=AgentMode.OPERATOR), d.now)
    d.tick()
    assert d.core.epoch == 2 and "u2" not in d.core.fleet
    assert any("u2 lost (taken over by the operator)" in line for line in d.log)
    assert held <= {w for r in d.core.routes.values() for w in r}, "its waypoints reassigned"
    release = d.command(ControlAction.RELEASE, "u2")
    assert d.order("u2").release_seq == 1 and d.order("u2").phase is FlightPhase.FLY
    d.tick()
    assert "u2" not in d.core.fleet, "not before its agent takes control back"
    d.core.on_state(replace(state("u2", epoch=d.core.epoch, mode=AgentMode.HOLDING),
                            order_seq=d.core.orders.orders["u2"].seq), d.now)
    d.refresh(["u1", "u3"])
    d.tick()
    assert "u2" in d.core.fleet
    assert any("u2 released by the operator" in line for line in d.log)
    assert AckResult.APPLIED in d.results(release.command_id)


def test_resume_of_a_uav_taken_over_counts_as_a_release() -> None:
    d = flying()
    d.command(ControlAction.GO)
    d.core.on_state(state("u3", epoch=d.core.epoch, mode=AgentMode.OPERATOR), d.now)
    d.tick()
    d.command(ControlAction.RESUME, "u3")
    assert d.order("u3").release_seq == 1
    d.command(ControlAction.RESUME, "u1")
    assert d.order("u1").release_seq == 0, "u1 was not taken over"


@pytest.mark.parametrize("mode", [AgentMode.RETURNING, AgentMode.LANDING, AgentMode.LANDED])
def test_a_uav_on_its_way_down_is_lost(mode: AgentMode) -> None:
    d = flying()
    d.core.on_state(state("u1", epoch=d.core.epoch, mode=mode), d.now)
    d.tick()
    assert "u1" not in d.core.fleet and d.core.epoch == 2


def test_link_grace_a_token_loss_costs_nothing_until_the_state_is_old() -> None:
    d = flying(replace(NO_LINK_GRACE, link_grace_s=2.0))
    d.core.on_token("u2", False, d.now)
    for _ in range(15):
        d.refresh(["u1", "u3"])
        d.tick()
    assert "u2" in d.core.fleet, "1.5 s: within the grace"
    for _ in range(6):
        d.refresh(["u1", "u3"])
        d.tick()
    assert "u2" not in d.core.fleet
    assert any("u2 lost (liveliness token gone)" in line for line in d.log)


def test_link_grace_zero_keeps_a_token_loss_immediate() -> None:
    d = flying()
    d.core.on_token("u2", False, d.now)
    d.refresh(["u1", "u3"])
    d.tick()
    assert "u2" not in d.core.fleet


# --- abort ----------------------------------------------------------------------------


def test_abort_orders_rtl_then_ends_once_every_uav_reports_it() -> None:
    d = flying()
    d.command(ControlAction.GO)
    cmd = d.command(ControlAction.ABORT)
    assert d.core.phase is Phase.ABORTED
    assert all(d.order(u).phase is FlightPhase.RTL for u in UAVS)  # the default on_abort
    assert all(a.command is Command.HOLD for a in d.published[-3:])
    d.command(ControlAction.GO)
    assert d.acks[-1].result is AckResult.REFUSED and "aborted" in d.acks[-1].detail
    d.report_orders(("u1", "u2"), u1=AgentMode.RETURNING, u2=AgentMode.RETURNING)
    assert not d.tick().done
    d.report_orders(("u3",))
    assert d.tick().done
    summary = d.core.summary()
    assert summary.aborted and not summary.complete
    assert AckResult.APPLIED in d.results(cmd.command_id)


def test_abort_lands_when_the_scenario_says_so_and_times_out() -> None:
    scenario = scenario_from_dict({**SMALL, "on_abort": "land"})
    d = Ops(replace(NO_LINK_GRACE, abort_timeout_s=1.0, stale_after_s=10.0))
    d.core = type(d.core)(scenario, d.core.settings, d.now)
    d.join()
    d.tick()
    d.command(ControlAction.ABORT)
    assert all(d.order(u).phase is FlightPhase.LAND for u in UAVS)
    assert d.published[-1].command is Command.LAND
    done = False
    for _ in range(15):
        d.refresh()
        done = d.tick().done
        if done:
            break
    assert done and any("not reported by every UAV" in line for line in d.log)


def test_abort_of_one_uav_sends_it_home_and_reassigns_its_waypoints() -> None:
    d = flying()
    d.command(ControlAction.GO)
    d.command(ControlAction.ABORT, "u1")
    assert d.order("u1").phase is FlightPhase.RTL and d.order("u2").phase is FlightPhase.FLY
    d.refresh()
    d.tick()
    assert "u1" not in d.core.fleet and d.core.phase is Phase.FLYING
    assert sorted(w for r in d.core.routes.values() for w in r) == sorted(POS)
    d.command(ControlAction.RESUME, "u1")
    assert d.acks[-1].result is AckResult.REFUSED and "sent home" in d.acks[-1].detail


# --- battery --------------------------------------------------------------------------


def with_battery(s: UavState, seconds: float | None) -> UavState:
    return replace(s, flight_time_left_s=seconds, battery_remaining=None)


def test_the_request_carries_each_uavs_battery_budget() -> None:
    d = Ops(NO_LINK_GRACE)
    for u, t in (("u1", 100.0), ("u2", None), ("u3", 500.0)):
        d.core.on_token(u, True, d.now)
        d.core.on_state(with_battery(state(u), t), d.now)
    out = d.tick(solve=False)
    assert out.request is not None
    reserve = SCENARIO.reserve_s
    assert dict(out.request.budgets) == {"u1": 100.0 - reserve, "u3": 500.0 - reserve}


def test_the_assignment_keeps_each_route_within_its_battery() -> None:
    d = Ops(NO_LINK_GRACE)
    d.join()
    request = d.tick(solve=False).request
    assert request is not None
    free, _ = solve_request(SCENARIO, request)
    tight = replace(request, budgets={"u1": 10.0})  # u1 can fly to w1 (40 m at 5 m/s)
    routes, _ = solve_request(SCENARIO, tight)
    assert len(free["u1"]) >= 1
    assert routes["u1"] in ([], ["w1"]), routes
    assert sorted(w for r in routes.values() for w in r) == sorted(POS)


def test_waypoints_beyond_every_battery_are_left_unassigned_and_end_the_mission() -> None:
    d = Ops(NO_LINK_GRACE)
    for u in UAVS:
        d.core.on_token(u, True, d.now)
        d.core.on_state(with_battery(state(u), SCENARIO.reserve_s + 10.0), d.now)
    d.tick()
    # 10 s at 5 m/s: 50 m, enough for the near row (40 m), not for the far one (80 m)
    assert d.core.unflyable == {"w2", "w4", "w6"}
    assert d.core.routes == {"u1": ("w1",), "u2": ("w3",), "u3": ("w5",)}
    assert any("w2, w4, w6 are beyond every UAV's battery" in line for line in d.log)
    for u, w in (("u1", "w1"), ("u2", "w3")):
        arrive(d, u, w)
    d.refresh()
    d.tick()
    assert d.core.phase is Phase.FLYING, "u3 has w5 left"
    arrive(d, "u3", "w5")
    d.refresh()
    d.tick()
    assert d.core.phase in (Phase.FINISHING, Phase.DONE)
    summary = d.core.summary()
    assert not summary.complete and summary.unflyable == ("w2", "w4", "w6")
    assert any("mission incomplete" in line for line in d.log)


def test_greedy_fallback_respects_the_budgets() -> None:
    starts = {"a": (0.0, 0.0), "b": (100.0, 0.0)}
    wps = {"w1": (10.0, 0.0), "w2": (20.0, 0.0), "w3": (90.0, 0.0)}
    routes = greedy_routes(starts, wps, {"a": 1.0, "b": 1.0}, budgets={"a": 15.0})
    assert routes["a"] == ["w1"] and sorted(routes["b"]) == ["w2", "w3"]
    left = greedy_routes(starts, wps, {"a": 1.0, "b": 1.0}, budgets={"a": 5.0, "b": 5.0})
    assert left == {"a": [], "b": []}


def test_a_uav_at_its_reserve_is_sent_home_and_its_waypoints_reassigned() -> None:
    d = flying()
    d.command(ControlAction.GO)
    held = set(d.core.routes["u3"])
    d.core.on_state(with_battery(state("u3", epoch=d.core.epoch, mode=AgentMode.FLYING),
                                 SCENARIO.reserve_s - 1.0), d.now)
    d.refresh(["u1", "u2"])
    d.tick()
    assert d.order("u3").phase is FlightPhase.RTL
    assert "u3" not in d.core.fleet and "u3" in d.core.sent_home
    assert held <= {w for r in d.core.routes.values() for w in r}
    assert any("u3: battery at its reserve" in line for line in d.log)


def test_a_battery_short_of_its_route_reassigns_once() -> None:
    d = flying()
    d.command(ControlAction.GO)
    route = d.core.routes["u1"]
    assert route
    need = d.core.route_need_s("u1")
    short = with_battery(state("u1", epoch=d.core.epoch, mode=AgentMode.FLYING),
                         SCENARIO.reserve_s + need / 2)
    d.core.on_state(short, d.now)
    d.refresh(["u2", "u3"])
    d.tick()
    assert d.core.epoch == 2
    assert any("u1 battery short" in line for line in d.log)
    assert d.core.route_need_s("u1") <= need / 2 + 1e-6
    for _ in range(5):
        d.refresh()
        d.tick()
    assert d.core.epoch == 2, "no reassignment loop"


def test_a_leader_restarted_without_journal_takes_the_orders_back_from_the_states() -> None:
    d = Ops(NO_LINK_GRACE)
    for u, mode in (("u1", AgentMode.FLYING), ("u2", AgentMode.PAUSED),
                    ("u3", AgentMode.FLYING)):
        d.core.on_token(u, True, d.now)
        d.core.on_state(replace(state(u, epoch=4, mode=mode), order_seq=7), d.now)
    d.tick()
    assert {o.uav_id: (o.phase, o.order_seq) for o in d.orders} == {
        "u1": (FlightPhase.FLY, 7), "u2": (FlightPhase.PAUSE, 7), "u3": (FlightPhase.FLY, 7)}
    cmd = d.command(ControlAction.RESUME, "u2")
    assert d.order("u2").order_seq == 8, "above every order_seq the UAVs applied"
    d.report_orders(("u2",))
    d.tick()
    assert AckResult.APPLIED in d.results(cmd.command_id)
