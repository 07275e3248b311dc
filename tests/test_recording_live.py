"""A live agent's recording: it survives a SIGKILL and replays.

A real `skein agent` process flies an assignment against a simulated vehicle over
MAVSDK (real UDP) and zenoh (loopback) while recording to MCAP. After a few seconds
of planning it is killed with SIGKILL. Every solve it published (its PlannedHorizon
messages, received by the test over zenoh) more than `FLUSH_SLACK_S` before the kill
must be in the footer-less file, and the file must replay: each solve identical or
equivalent (live solves run under a wall-clock budget: an incumbent or a fallback after
the clock is checked for what it promises).
"""

from __future__ import annotations

import asyncio
import os
import signal
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from comms.config import free_local_port, loopback_settings
from comms.messages import (
    AgentMode,
    AgentStatus,
    AssignedWaypoint,
    Assignment,
    Command,
    PlannedHorizon,
)
from comms.session import SwarmSession
from planner.horizon import StepResult
from planner.scenario import load_scenario
from replay.reader import Recording
from replay.replayer import recorded_solves, replay_file
from replay.sim.fleet import start_vehicles, vehicle_specs
from replay.solve_log import TOPIC_OBSTACLES, TOPIC_SOLVE
from tests.agent_harness import (
    ALTITUDE_2D_M,
    SWARM,
    OrderSender,
    eventually,
    flight,
    free_udp_port,
    run,
    write_agent_config,
    write_scenario,
)

pytestmark = pytest.mark.integration

REPO = Path(__file__).resolve().parents[1]
TIME_SCALE = 2.5
BUDGET_S = 0.8
"""Per-step budget [s, scenario time]: 0.32 s wall, roomy enough on a loaded machine
that most steps are back by their deadline and published."""
PLAN_BEFORE_KILL_S = 3.0
"""Wall seconds of planning (from the first published plan) before the SIGKILL."""
MIN_PLANS_BEFORE_KILL = 8
FLUSH_SLACK_S = 1.0
"""A solve older than this at the kill must be in the file (the issue allows about 1 s).
A solve's log time is the start of its step and it is written when the solve ends (up to
the 0.32 s wall budget later); the recorder then flushes within 0.25 s."""
PASSING_VERDICTS = {"identical", "equivalent"}


@dataclass(frozen=True)
class KilledFlight:
    recording: Path
    plans: tuple[PlannedHorizon, ...]
    """Every PlannedHorizon the agent published before the kill, in arrival order."""
    kill_ns: int
    """Unix time just before the SIGKILL [ns]."""
    returncode: int
    log: str


def _fly_and_kill(directory: Path) -> KilledFlight:
    scenario_path = write_scenario(directory)
    scenario = load_scenario(scenario_path)
    port = free_udp_port()
    spec = vehicle_specs(scenario, port, ALTITUDE_2D_M)[0]
    hub = free_local_port()
    config = write_agent_config(directory, scenario_path, port, hub,
                                recording="rec/{uav_id}.mcap", time_scale=TIME_SCALE,
                                budget_s=BUDGET_S)
    log_path = directory / "agent.log"
    plans: list[PlannedHorizon] = []
    statuses: list[AgentStatus] = []

    async def body(proc: subprocess.Popen[bytes]) -> int:
        loop = asyncio.get_running_loop()
        first_plan_at: list[float] = []

        def on_plan(rx) -> None:  # type: ignore[no-untyped-def]
            if not first_plan_at:
                first_plan_at.append(loop.time())
            plans.append(rx.message)

        with SwarmSession.open(loopback_settings(hub, hub=True), SWARM) as leader:
            leader.subscribe(leader.keys.uav_plan("uav1"), on_plan)
            leader.subscribe(leader.keys.uav_status("uav1"),
                             lambda rx: statuses.append(rx.message))
            orders = OrderSender(leader, "uav1")  # the operator's go once it is ready
            orders.go_when(lambda: any(s.mode is AgentMode.READY for s in statuses))
            await eventually(lambda: proc.poll() is not None
                             or any(s.mode is AgentMode.HOLDING for s in statuses),
                             30.0, "agent up and holding")
            assert proc.poll() is None, log_path.read_text()
            key = leader.keys.assignment("uav1")
            assert await leader.wait_for_subscribers(key)
            leader.publish(Assignment(
                mission_epoch=1, leader_id="leader", uav_id="uav1", command=Command.FLY,
                waypoints=tuple(AssignedWaypoint(waypoint_id=w.id, position_enu_m=w.position)
                                for w in scenario.waypoints),
                obstacle_map_version=0, stamp_ns=time.time_ns()))
            await eventually(
                lambda: proc.poll() is not None or (
                    bool(first_plan_at) and len(plans) >= MIN_PLANS_BEFORE_KILL
                    and loop.time() - first_plan_at[0] >= PLAN_BEFORE_KILL_S),
                20.0, f"{PLAN_BEFORE_KILL_S:g} s of planning")
            assert proc.poll() is None, log_path.read_text()
            kill_ns = time.time_ns()
            proc.send_signal(signal.SIGKILL)
            await orders.close()
            return kill_ns

    with start_vehicles([spec], time_scale=TIME_SCALE), log_path.open("w") as log:
        proc = subprocess.Popen(
            [sys.executable, "-m", "agent.cli", "agent", "--config", str(config), "--insecure"],
            cwd=REPO, env=os.environ.copy(), stdout=log, stderr=subprocess.STDOUT)
        try:
            kill_ns = run(lambda: body(proc), timeout_s=60.0)
            returncode = proc.wait(timeout=10.0)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
    # Plans that arrived after the kill was sent were published before it: all are kept.
    return KilledFlight(directory / "rec" / "uav1.mcap", tuple(plans), kill_ns, returncode,
                        log_path.read_text())


@pytest.fixture(scope="module")
def killed(tmp_path_factory: pytest.TempPathFactory) -> KilledFlight:
    return _fly_and_kill(tmp_path_factory.mktemp("killed"))


def test_a_sigkilled_agent_keeps_every_solve_older_than_a_second(killed: KilledFlight) -> None:
    assert killed.returncode == -signal.SIGKILL, killed.log
    rec = Recording(killed.recording)
    assert not rec.complete  # no footer: the writer never closed the file
    solves = list(recorded_solves(killed.recording))
    steps = [s.step for s in solves]
    # In order, none missing up to the last one that reached the file.
    assert steps == list(range(len(steps)))
    by_step = {s.step: s for s in solves}

    cutoff_ns = killed.kill_ns - round(FLUSH_SLACK_S * 1e9)
    old = [p for p in killed.plans if p.stamp_ns < cutoff_ns]
    recent = [p for p in killed.plans if p.stamp_ns >= cutoff_ns]
    assert len(old) >= 5, f"only {len(old)} plans older than {FLUSH_SLACK_S:g} s at the kill"
    assert recent, "the agent was not planning any more when it was killed"
    missing = sorted(p.plan_step for p in old if p.plan_step not in by_step)
    assert not missing, f"solves older than {FLUSH_SLACK_S:g} s lost by the kill: {missing}"
    # The file's record of each published plan is that very solve: same log time (the
    # plan's stamp), the same planned positions bit for bit.
    for p in killed.plans:
        s = by_step.get(p.plan_step)
        if s is None:
            continue
        assert s.uav_id == "uav1"
        assert s.log_time_ns == p.stamp_ns, p.plan_step
        planned = StepResult.from_dict(s.result).positions
        sent = np.asarray(p.positions_enu_m, dtype=np.float64)[:, : planned.shape[1]]
        assert np.array_equal(planned, sent), f"step {p.plan_step}: file and plan differ"

    lost = [p for p in killed.plans if p.plan_step not in by_step]
    oldest_lost_s = max(((killed.kill_ns - p.stamp_ns) / 1e9 for p in lost), default=0.0)
    size = killed.recording.stat().st_size
    print(f"\nkill: {len(steps)} solves in the file ({size / 1024:.0f} KiB, "
          f"{sum(1 for _ in rec.messages(TOPIC_SOLVE))} solve messages); "
          f"{len(lost)} of {len(killed.plans)} published solves not in it (the oldest "
          f"{oldest_lost_s:.2f} s old at the kill); reader stopped: {rec.stop_reason}")


def test_the_killed_recording_replays(killed: KilledFlight) -> None:
    t0 = time.perf_counter()
    summary = replay_file(killed.recording, jobs=2)
    wall = time.perf_counter() - t0
    assert not summary.complete_file
    assert len(summary.verdicts) == len(list(recorded_solves(killed.recording))) >= 5
    assert summary.ok, [f"{v.solve.name}: {v.kind}: {v.detail}" for v in summary.divergences]
    assert {k for k, n in summary.counts().items() if n} <= PASSING_VERDICTS
    print(f"\nreplay of the killed recording: {summary.counts()} in {wall:.1f} s")


def test_skein_replay_exits_0_on_a_live_agent_recording(killed: KilledFlight) -> None:
    proc = subprocess.run([sys.executable, "-m", "agent.cli", "replay", str(killed.recording),
                           "--quiet", "--jobs", "2"], cwd=REPO, capture_output=True, text=True,
                          timeout=120)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    n = len(list(recorded_solves(killed.recording)))
    assert f"{n} solves: " in proc.stdout
    assert "no footer" in proc.stdout and "DIVERGED" not in proc.stdout


def test_a_cleanly_stopped_live_recording_replays_with_skein_replay(tmp_path: Path) -> None:
    """The in-process agent flies wp1 then wp2 (discovering the hidden box on the way),
    stops as on SIGTERM (the recorder writes its footer), and `skein replay` passes."""
    recording = tmp_path / "rec" / "uav1.mcap"

    async def body() -> int:
        async with flight(tmp_path, time_scale=TIME_SCALE, budget_s=BUDGET_S,
                          recording=recording) as f:
            await f.send(f.assignment(1, ["wp1", "wp2"]))
            await eventually(lambda: len(f.messages("visit")) == 2, 30.0, "wp1 and wp2 visited")
            await f.stop_agent()
            return f.agent.counters().plan_steps

    plan_steps = run(body, timeout_s=60.0)
    rec = Recording(recording)
    assert rec.complete
    obstacle_sets = sum(1 for _ in rec.messages(TOPIC_OBSTACLES))
    assert obstacle_sets >= 2  # the solves before and after the hidden box was seen
    n = len(list(recorded_solves(recording)))
    assert n >= plan_steps >= 5
    proc = subprocess.run([sys.executable, "-m", "agent.cli", "replay", str(recording),
                           "--quiet", "--jobs", "2"], cwd=REPO, capture_output=True, text=True,
                          timeout=120)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert f"{n} solves: " in proc.stdout
    assert "no footer" not in proc.stdout and "DIVERGED" not in proc.stdout
    print(f"\nclean live recording: {n} solves, {obstacle_sets} obstacle sets, "
          f"{recording.stat().st_size / 1024:.0f} KiB; {proc.stdout.strip().splitlines()[0]}")
