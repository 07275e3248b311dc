"""Recording solves to MCAP and replaying them: verdicts, divergences named, the recorded
environment, plots."""

from __future__ import annotations

import dataclasses
import os
import shutil
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest

import replay.replayer as replayer
from planner.horizon import PlanStatus
from replay import environment
from replay.golden import record_mission
from replay.reader import RecordedMessage, Recording
from replay.recorder import RECORDING_METADATA_NAME, IfExists, Recorder
from replay.replayer import Outcome
from replay.solve_log import TOPIC_COSTMAP, TOPIC_OBSTACLES, TOPIC_SOLVE

EXAMPLES = Path(__file__).resolve().parent.parent / "examples"


@pytest.fixture(scope="module")
def recording(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("rec") / "unknown.mcap"
    record_mission(EXAMPLES / "unknown-obstacle.yaml", out)
    return out


def test_a_recording_holds_every_solve_with_its_inputs(recording: Path) -> None:
    rec = Recording(recording)
    assert rec.complete
    counts: dict[str, int] = {}
    for m in rec.messages():
        counts[m.topic] = counts.get(m.topic, 0) + 1
    assert counts[TOPIC_SOLVE] >= 20
    # The obstacle set changes once (the wall is discovered): two sets, written once each.
    assert counts[TOPIC_OBSTACLES] == 2
    assert counts[TOPIC_COSTMAP] >= 2
    solves = list(replayer.recorded_solves(recording))
    assert [s.step for s in solves] == list(range(len(solves)))
    assert {len(s.inp.obstacles) for s in solves} == {1, 2}


def rewrite(src: Path, dst: Path, edit: Callable[[RecordedMessage], dict[str, Any]],
            drop_metadata: tuple[str, ...] = ()) -> None:
    """Copy a recording message by message, ``edit`` giving each payload; the metadata
    records named in ``drop_metadata`` are left out (a recording made before they were)."""
    rec = Recording(src)
    skip = {RECORDING_METADATA_NAME, *drop_metadata}
    meta = {k: v for k, v in rec.metadata().items() if k not in skip}
    schemas = rec.schemas()
    with Recorder(dst, metadata=meta, if_exists=IfExists.OVERWRITE) as out:
        for topic, name in rec.topics().items():
            out.register(topic, name, schemas[name])
        for m in rec.messages():
            out.write(m.topic, m.log_time_ns, edit(m))


def _with_plan_value(result: dict[str, Any], index: int, delta: float) -> dict[str, Any]:
    pos = dict(result["positions"])
    values = list(pos["values"])
    values[index] += delta
    return {**result, "positions": {**pos, "values": values}}


def test_replay_reproduces_every_optimal_solve_bit_for_bit(recording: Path) -> None:
    summary = replayer.replay_file(recording, exact=True)
    assert summary.ok, [f"{v.solve.name}: {v.detail}" for v in summary.divergences]
    assert summary.counts() == {"identical": len(summary.verdicts), "equivalent": 0,
                                "diverged": 0}


def test_a_recorded_plan_value_moved_by_a_tenth_diverges_naming_the_step(
        recording: Path, tmp_path: Path) -> None:
    victim = 7
    doctored = tmp_path / "doctored.mcap"

    def edit(m: RecordedMessage) -> dict[str, Any]:
        p = m.payload
        if m.topic == TOPIC_SOLVE and p["step"] == victim:
            return {**p, "result": _with_plan_value(p["result"], 6, 0.1)}  # p_3, x
        return p

    rewrite(recording, doctored, edit)
    summary = replayer.replay_file(doctored)
    assert not summary.ok
    (bad,) = summary.divergences
    assert bad.solve.step == victim and bad.solve.name.startswith(f"uav1 step {victim} ")
    assert bad.outcome is Outcome.DIVERGED
    assert "not a solution of the re-built model" in bad.detail and "p_3[x]" in bad.detail
    assert summary.counts()["identical"] == len(summary.verdicts) - 1


def test_a_recorded_resort_changed_diverges(recording: Path) -> None:
    solve = next(s for s in replayer.recorded_solves(recording) if s.step == 5)
    assert solve.result["status"] == "optimal"
    v = replayer.check_solve(dataclasses.replace(
        solve, result={**solve.result, "status": PlanStatus.CORRIDOR.value}))
    assert v.outcome is Outcome.DIVERGED
    assert v.detail.startswith("resort: recorded corridor, re-solved optimal"), v.detail


def test_last_digit_differences_are_equivalent_and_a_worse_objective_is_not(
        recording: Path) -> None:
    solve = next(s for s in replayer.recorded_solves(recording) if s.step == 5)
    # What another BLAS kernel does: the same plan but for the last digits.
    wobble = dataclasses.replace(solve, result=_with_plan_value(solve.result, 2, 1e-12))
    v = replayer.check_solve(wobble)
    assert v.outcome is Outcome.EQUIVALENT and not v.alternative_optimum, v.detail
    assert "positions" in v.detail
    # A recorded objective off by more than the gaps allow.
    obj = solve.result["objective"]
    off = dataclasses.replace(solve, result={**solve.result, "objective": obj + 0.05 * obj})
    v = replayer.check_solve(off)
    assert v.outcome is Outcome.DIVERGED and "worth" in v.detail, v.detail


def test_another_command_as_good_is_reported_as_an_alternative_optimum(
        recording: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    solve = next(s for s in replayer.recorded_solves(recording) if s.step == 5)
    real = replayer.plan_step

    def other_optimum(inp, clock=None):  # type: ignore[no-untyped-def]
        res = real(inp, clock)  # as if HiGHS had found another plan of the same objective
        moved = dataclasses.replace(res.setpoint, velocity=res.setpoint.velocity + 0.3)
        return dataclasses.replace(res, setpoint=moved)

    monkeypatch.setattr(replayer, "plan_step", other_optimum)
    v = replayer.check_solve(solve)
    assert v.outcome is Outcome.EQUIVALENT and v.alternative_optimum
    assert v.detail.startswith("alternative optimum: command differs by 0.3"), v.detail


def test_a_changed_planner_is_caught_and_the_step_named(recording: Path,
                                                        monkeypatch: pytest.MonkeyPatch) -> None:
    real = replayer.plan_step

    def changed(inp, clock=None):  # type: ignore[no-untyped-def]
        res = real(inp, clock)
        if abs(inp.position[0] - 50.0) < 10.0 and res.objective is not None:
            # behaves differently near the wall: a plan 0.5 s better than the recorded one
            return dataclasses.replace(res, objective=res.objective - 0.5)
        return res

    monkeypatch.setattr(replayer, "plan_step", changed)
    summary = replayer.replay_file(recording)
    assert not summary.ok
    first = summary.divergences[0]
    assert first.outcome is Outcome.DIVERGED
    assert first.solve.name.startswith("uav1 step ")
    assert first.detail.startswith("objective: recorded ")


def test_an_incumbent_is_checked_feasible_and_not_beaten_by_less_time(recording: Path) -> None:
    solve = next(s for s in replayer.recorded_solves(recording) if s.step == 10)
    doctored = dataclasses.replace(solve, result={**solve.result, "status": "incumbent"})
    v = replayer.check_solve(doctored)
    assert v.ok and v.outcome is Outcome.EQUIVALENT and v.detail.startswith("incumbent"), \
        v.detail
    # A recorded plan that breaks its own dynamics is reported.
    bad = dict(solve.result)
    pos = np.array(bad["positions"]["values"], dtype=float)
    pos[4] += 3.0
    bad["positions"] = {**bad["positions"], "values": pos.tolist()}
    bad["status"] = PlanStatus.INCUMBENT.value
    v = replayer.check_solve(dataclasses.replace(solve, result=bad))
    assert not v.ok and v.detail.startswith("recorded plan: "), v.detail


def test_the_recording_holds_its_environment(recording: Path) -> None:
    env = Recording(recording).metadata()[environment.METADATA_NAME]
    for key in ("skein", "highs", "numpy", "osqp", "python", "platform", "cpu_flags", "blas",
                "numpy_simd"):
        assert env[key] and env[key] != "not installed", key
    here = environment.environment()
    assert environment.differences(env, here) == []  # recorded by this very process
    assert environment.differences(None, here) == ["environment: not recorded"]
    moved = {**env, "numpy": "0.0", "cpu_flags": env["cpu_flags"] + " neon"}
    lines = environment.differences(moved, here)
    assert any(line.startswith("numpy: 0.0 recorded, ") for line in lines), lines
    assert any(line.startswith("cpu flags: 1 (neon) only where recorded") for line in lines)


@pytest.mark.integration
def test_cli_replay_prints_where_the_environment_differs(recording: Path,
                                                         tmp_path: Path) -> None:
    # Another OpenBLAS kernel than the one this process (which recorded) runs.
    ours = os.environ.get("OPENBLAS_CORETYPE")
    kernel = "Haswell" if ours == "Sandybridge" else "Sandybridge"
    env = {**os.environ, "OPENBLAS_CORETYPE": kernel}
    proc = subprocess.run([sys.executable, "-m", "agent.cli", "replay", str(recording),
                           "--quiet", "--jobs", "2"], capture_output=True, text=True,
                          timeout=300, env=env)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "environment differs from the recording's:" in proc.stdout
    recorded = "unset" if ours is None else ours
    assert f"env.OPENBLAS_CORETYPE: {recorded} recorded, {kernel} here" in proc.stdout
    assert any(line.strip().startswith("blas: ") and kernel in line
               for line in proc.stdout.splitlines()), proc.stdout
    # A recording made before environments were recorded still replays, and says so.
    old = tmp_path / "old.mcap"
    rewrite(recording, old, lambda m: m.payload, drop_metadata=(environment.METADATA_NAME,))
    proc = subprocess.run([sys.executable, "-m", "agent.cli", "replay", str(old), "--quiet",
                           "--jobs", "2", "--exact"], capture_output=True, text=True,
                          timeout=300)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "environment of the recording: not recorded" in proc.stdout


def test_a_cut_recording_replays_its_complete_chunks(recording: Path, tmp_path: Path) -> None:
    cut = tmp_path / "cut.mcap"
    data = recording.read_bytes()
    cut.write_bytes(data[: len(data) // 3])
    summary = replayer.replay_file(cut)
    assert not summary.complete_file
    assert summary.ok
    assert 0 < len(summary.verdicts) < len(list(replayer.recorded_solves(recording)))


@pytest.mark.integration
def test_cli_replay_and_plot(recording: Path, tmp_path: Path) -> None:
    local = tmp_path / "r.mcap"
    shutil.copy(recording, local)
    proc = subprocess.run([sys.executable, "-m", "agent.cli", "replay", str(local), "--quiet",
                           "--jobs", "2"], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "identical" in proc.stdout and "faster than real time" in proc.stdout
    png = tmp_path / "r.png"
    proc = subprocess.run([sys.executable, "-m", "agent.cli", "plot", str(local), "--out",
                           str(png)], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 20_000
    missing = subprocess.run([sys.executable, "-m", "agent.cli", "replay",
                              str(tmp_path / "none.mcap")], capture_output=True, text=True,
                             timeout=120)
    assert missing.returncode == 2 and missing.stderr.startswith("error: ")
