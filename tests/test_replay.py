"""Recording solves to MCAP and replaying them: bit-for-bit, divergences named, plots."""

from __future__ import annotations

import dataclasses
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import replay.replayer as replayer
from planner.horizon import PlanStatus
from replay.golden import record_mission
from replay.reader import Recording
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


def test_replay_reproduces_every_optimal_solve_bit_for_bit(recording: Path) -> None:
    summary = replayer.replay_file(recording)
    assert summary.ok, [f"{v.solve.name}: {v.detail}" for v in summary.divergences]
    assert summary.counts().get("identical", 0) == len(summary.verdicts)


def test_a_changed_planner_is_caught_and_the_step_named(recording: Path,
                                                        monkeypatch: pytest.MonkeyPatch) -> None:
    real = replayer.plan_step

    def changed(inp, clock=None):  # type: ignore[no-untyped-def]
        res = real(inp, clock)
        if abs(inp.position[0] - 50.0) < 10.0:  # behaves differently near the wall
            return dataclasses.replace(res, positions=res.positions + 1e-9)
        return res

    monkeypatch.setattr(replayer, "plan_step", changed)
    summary = replayer.replay_file(recording)
    assert not summary.ok
    first = summary.divergences[0]
    assert first.kind == "diverged"
    assert first.solve.name.startswith("uav1 step ")
    assert "positions" in first.detail


def test_an_incumbent_is_checked_feasible_and_not_beaten_by_less_time(recording: Path) -> None:
    solve = next(s for s in replayer.recorded_solves(recording) if s.step == 10)
    doctored = dataclasses.replace(solve, result={**solve.result, "status": "incumbent"})
    v = replayer.check_solve(doctored)
    assert v.ok and v.kind == "feasible-and-improved", v.detail
    # A recorded plan that breaks its own dynamics is reported.
    bad = dict(solve.result)
    pos = np.array(bad["positions"]["values"], dtype=float)
    pos[4] += 3.0
    bad["positions"] = {**bad["positions"], "values": pos.tolist()}
    bad["status"] = PlanStatus.INCUMBENT.value
    v = replayer.check_solve(dataclasses.replace(solve, result=bad))
    assert not v.ok and v.kind == "infeasible-record"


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
