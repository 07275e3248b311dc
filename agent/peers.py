"""The other UAVs as this agent last heard of them: for deconfliction (formulation.md §3,
the inter-UAV separation constraints against the others' planned horizons).

Each peer's latest :class:`PlannedHorizon` is resampled onto this agent's step time
grid with :func:`planner.navigator.resample_plan` (the offline mission does the
same with the plans of the step before). A peer whose fresh state says it no longer
flies its plan is taken to stay where its state puts it, as the offline mission
keeps a holding UAV's plan at its position: its plan no longer covers the grid (it
holds, has stopped planning, or plans with another step), or a state newer than the
plan reports a mode other than flying (a stalled planner or a failsafe holds the
vehicle: its last plan would put it metres ahead of where it stopped), or puts it
more than `OFF_PLAN_M` from where its plan said it would be. A peer heard of neither
way for `stale_s` is forgotten.

Plan and grid times are Unix seconds (the messages' `stamp_ns`), the one clock shared
by the processes of a swarm; a plan's `dt_s` is in the same (wall) seconds. Receive
times (`rx_s`, `now_s`) are this agent's own clock (the event loop's), which only ages
what it heard.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from agent.agent_config import MIN_STATE_RATE_HZ
from comms.messages import AgentMode, PlannedHorizon, UavState
from planner.horizon import OtherPlan
from planner.navigator import resample_plan

DT_TOLERANCE = 1e-6
"""Relative difference of two plans' `dt_s` still taken as the same step."""

PEER_STATE_PERIOD_S = 1.0 / MIN_STATE_RATE_HZ
"""The agent takes each peer's states at most about this often [s] (the subscription is
thinned after decoding, `comms.session`: bad ones are still dropped and counted): the
lowest rate any agent may publish at, which every agent copes with anyway. What it uses of
them (the stand-in of a holding peer, the off-plan check, their visits) is read once a
step; full-rate states cost every agent's loop the handling of the swarm's N² traffic."""

OFF_PLAN_M = 3.0
"""A peer whose state is farther than this from its plan (∞-norm) [m] no longer flies
it: beyond the tracking error of a vehicle that does."""


@dataclass
class _Peer:
    plan: PlannedHorizon | None = None
    plan_rx_s: float = -np.inf
    state: UavState | None = None
    state_rx_s: float = -np.inf


class PeerTable:
    """Latest plan and state of every other UAV (fed on the event loop)."""

    def __init__(self, own_id: str, dim: int, stale_s: float = 3.0) -> None:
        self.own_id = own_id
        self.dim = dim
        self.stale_s = stale_s
        self._peers: dict[str, _Peer] = {}
        self.ignored = 0

    def __len__(self) -> int:
        return len(self._peers)

    def add_plan(self, plan: PlannedHorizon, rx_s: float) -> bool:
        """Keep a peer's plan if it is newer than the one held; False if ignored."""
        if plan.uav_id == self.own_id or len(plan.points[0].position_enu_m) != self.dim:
            self.ignored += plan.uav_id != self.own_id
            return False
        peer = self._peers.setdefault(plan.uav_id, _Peer())
        if peer.plan is not None and plan.stamp_ns < peer.plan.stamp_ns:
            return False
        peer.plan, peer.plan_rx_s = plan, rx_s
        return True

    def add_state(self, state: UavState, rx_s: float) -> bool:
        if state.uav_id == self.own_id or len(state.position_enu_m) != self.dim:
            self.ignored += state.uav_id != self.own_id
            return False
        peer = self._peers.setdefault(state.uav_id, _Peer())
        if peer.state is not None and state.stamp_ns < peer.state.stamp_ns:
            return False
        peer.state, peer.state_rx_s = state, rx_s
        return True

    def position_of(self, uav_id: str) -> tuple[float, ...] | None:
        """Where a peer's latest state puts it (None if none is held)."""
        peer = self._peers.get(uav_id)
        return None if peer is None or peer.state is None else peer.state.position_enu_m

    def forget_stale(self, now_s: float) -> list[str]:
        """Drop peers heard of neither way for `stale_s` (receive clock); their ids."""
        gone = [uav for uav, p in self._peers.items()
                if max(p.plan_rx_s, p.state_rx_s) < now_s - self.stale_s]
        for uav in gone:
            del self._peers[uav]
        return gone

    def other_plans(self, t0_s: float, dt_s: float, steps: int, now_s: float
                    ) -> list[OtherPlan]:
        """Every fresh peer on the grid `t0_s + k dt_s`, k = 0 .. steps (Unix seconds)."""
        self.forget_stale(now_s)
        out: list[OtherPlan] = []
        for uav in sorted(self._peers):
            peer = self._peers[uav]
            rows = None
            plan = peer.plan
            if plan is not None and abs(plan.dt_s - dt_s) <= DT_TOLERANCE * dt_s:
                rows = resample_plan(np.array(plan.positions_enu_m), plan.stamp_ns * 1e-9,
                                     dt_s, t0_s, steps)
            if rows is not None and plan is not None and self._off_plan(peer, plan, now_s):
                rows = None
            if (rows is None or rows.shape[0] < 2) and peer.state is not None \
                    and peer.state_rx_s >= now_s - self.stale_s:
                here = np.asarray(peer.state.position_enu_m, dtype=np.float64)
                rows = np.repeat(here[None, :], steps + 1, axis=0)
            if rows is not None and rows.shape[0] >= 2:
                out.append(OtherPlan(uav, rows))
        return out

    def _off_plan(self, peer: _Peer, plan: PlannedHorizon, now_s: float) -> bool:
        """The peer's fresh state, newer than ``plan``, says it does not fly it."""
        state = peer.state
        if state is None or peer.state_rx_s < now_s - self.stale_s \
                or state.stamp_ns <= plan.stamp_ns:
            return False
        if state.mode is not AgentMode.FLYING:
            return True
        expected = resample_plan(np.array(plan.positions_enu_m), plan.stamp_ns * 1e-9,
                                 plan.dt_s, state.stamp_ns * 1e-9, 0)
        if expected.shape[0] == 0:
            return False
        here = np.asarray(state.position_enu_m, dtype=np.float64)
        return bool(np.max(np.abs(expected[0] - here)) > OFF_PLAN_M)


__all__ = ["PEER_STATE_PERIOD_S", "PeerTable"]
