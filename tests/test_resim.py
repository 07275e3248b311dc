"""``skein replay --sim``: a recorded mission re-flown in lock-step and compared.

A real ``skein plan --record`` recording of a small mission (two UAVs through one
gap in a wall, close enough that each plan deconflicts against the other's, and an
obstacle discovered mid-flight) is re-flown exactly; edited recordings are caught
and named; cut files and UAVs without solves are handled; the golden paper-2d
recording and a live agent's recording (real MAVLink, zenoh, simulated vehicle)
re-fly within their tolerances.
"""

from __future__ import annotations

import json
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest

import replay.resim as resim
import replay.resim_flight as resim_flight
from replay.golden import GOLDEN_SCENARIOS, golden_path
from replay.reader import RecordedMessage, Recording
from replay.recorder import RECORDING_METADATA_NAME, IfExists, Recorder
from replay.solve_log import TOPIC_ASSIGNMENT, TOPIC_SOLVE, TOPIC_STATE
from tests import agent_harness

REFLY_TOLERANCE_M = 1e-6
"""Largest position deviation [m] of an offline (double-integrator) re-flight from its
recording: floating point differs in the last digits between CPUs and BLAS kernels
(1e-13 m seen), a changed decision shows as metres."""
REFLY_TOLERANCE_S = 1e-6
"""Largest difference [s] of a waypoint arrival or mission time in such a re-flight."""

REPO = Path(__file__).resolve().parents[1]

SCENARIO_YAML = """\
name: resim-gap
dimensions: 2
safety_margin: 0.5
min_separation: 4.0
sensor_range: 6.0
planning: {dt: 1.0, horizon: 6, budget: 0.5, waypoint_tolerance: 1.0}
vehicles:
  - {id: uav1, start: [0, 0], v_max: 4.0, a_max: 2.5}
  - {id: uav2, start: [0, 8], v_max: 4.0, a_max: 2.5}
waypoints:
  - {id: wp1, position: [32, -1]}
  - {id: wp2, position: [32, 9]}
obstacles:
  - {id: south, min: [14, -20], max: [16, 1]}
  - {id: north, min: [14, 7], max: [16, 30]}
  - {id: hidden, min: [23, -4], max: [25, 1], known: false}
"""


def skein(*args: str, timeout: float = 120) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "agent.cli", *args], cwd=REPO,
                          capture_output=True, text=True, timeout=timeout)


@pytest.fixture(scope="module")
def planned(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[str, Any]]:
    """A real `skein plan --record` recording, and the result file of the same run."""
    d = tmp_path_factory.mktemp("plan")
    (d / "gap.yaml").write_text(SCENARIO_YAML)
    proc = skein("plan", str(d / "gap.yaml"), "--out", str(d / "result.json"),
                 "--record", str(d / "gap.mcap"))
    assert proc.returncode == 0, proc.stdout + proc.stderr
    return d / "gap.mcap", json.loads((d / "result.json").read_text())


def rewrite(src: Path, dst: Path, edit: Callable[[RecordedMessage], dict[str, Any] | None],
            extra: tuple[tuple[str, int, dict[str, Any]], ...] = ()) -> None:
    """Copy a recording message by message; ``edit`` returns the payload to write (None:
    leave the message out), ``extra`` (topic, log time, payload) are added at the end.
    Metadata, schemas and attachments are copied as they are."""
    rec = Recording(src)
    meta = {k: v for k, v in rec.metadata().items() if k != RECORDING_METADATA_NAME}
    schemas = rec.schemas()
    with Recorder(dst, metadata=meta, if_exists=IfExists.OVERWRITE) as out:
        for a in rec.attachments():
            out.add_attachment(a.name, a.data, log_time_ns=a.log_time_ns,
                               media_type=a.media_type)
        for topic, name in rec.topics().items():
            out.register(topic, name, schemas[name])
        for m in rec.messages():
            payload = edit(m)
            if payload is not None:
                out.write(m.topic, m.log_time_ns, payload)
        for topic, log_time_ns, payload in extra:
            out.write(topic, log_time_ns, payload)


def test_a_skein_plan_recording_is_reflown_exactly(planned: tuple[Path, dict[str, Any]]) -> None:
    recording, result = planned
    report = resim.refly_file(recording)
    assert report.ok, resim.report_lines(report)
    assert report.dynamics is resim.Dynamics.INTEGRATOR
    assert report.tolerance_m == resim.EXACT_TOLERANCE_M
    assert {u.uav_id for u in report.uavs} == set(result["flights"]) == {"uav1", "uav2"}
    (discovery,) = result["discoveries"]
    for u in report.uavs:
        flight_ = result["flights"][u.uav_id]
        # Every recorded state compared, and reproduced within the re-flight tolerance.
        assert u.compared == len(flight_["steps"]) > 5
        assert u.max_deviation_m <= REFLY_TOLERANCE_M
        assert u.flown.visits.keys() == flight_["visits_s"].keys()
        for w, t in flight_["visits_s"].items():
            assert u.flown.visits[w] == pytest.approx(t, abs=REFLY_TOLERANCE_S)
        assert u.flown.steps == len(flight_["steps"])
        assert np.allclose(np.array(u.flown.position), np.array(flight_["position"]), rtol=0.0,
                           atol=REFLY_TOLERANCE_M)
        # The hidden obstacle enters the re-flight when it entered the flight, not before.
        assert u.flown.obstacle_changes_s == [discovery["t_s"]] and discovery["t_s"] > 0
    assert report.mission_s == pytest.approx((result["mission_time_s"],) * 2,
                                             abs=REFLY_TOLERANCE_S)


def test_the_reflight_deconflicts_against_the_recorded_horizons(
        planned: tuple[Path, dict[str, Any]], monkeypatch: pytest.MonkeyPatch) -> None:
    recording, _ = planned
    monkeypatch.setattr(resim_flight, "others_at", lambda base, t: ())
    report = resim.refly_file(recording)
    # Without the other UAV's horizons the plans through the gap change.
    assert not report.ok
    assert {u.uav_id for u in report.divergences} == {"uav1", "uav2"}
    assert all(u.first_over_t_s is not None and u.first_over_t_s > 0 for u in report.divergences)


def test_a_moved_state_is_reported_naming_the_uav_and_the_time(
        planned: tuple[Path, dict[str, Any]], tmp_path: Path) -> None:
    recording, _ = planned
    edited = tmp_path / "moved.mcap"

    def move(m: RecordedMessage) -> dict[str, Any]:
        p = m.payload
        if m.topic == TOPIC_STATE and p["uav_id"] == "uav2" and m.log_time_ns == 5_000_000_000:
            return {**p, "position_enu_m": [p["position_enu_m"][0] + 20.0,
                                            *p["position_enu_m"][1:]]}
        return p

    rewrite(recording, edited, move)
    report = resim.refly_file(edited)
    (bad,) = report.divergences
    assert bad.uav_id == "uav2" and bad.first_over_t_s == 5.0
    assert bad.first_over_m == pytest.approx(20.0, abs=1e-9)
    assert bad.max_deviation_t_s == 5.0
    proc = skein("replay", str(edited), "--sim", "--jobs", "1")
    assert proc.returncode == 1, proc.stdout + proc.stderr
    assert "DIVERGED uav2: position 20 m from the recording at t = 5 s" in proc.stdout
    assert "DIVERGED uav1" not in proc.stdout


@pytest.mark.integration
def test_cli_replay_sim_passes_and_plain_replay_is_unchanged(
        planned: tuple[Path, dict[str, Any]]) -> None:
    recording, result = planned
    proc = skein("replay", str(recording), "--sim", "--jobs", "2")
    assert proc.returncode == 0, proc.stdout + proc.stderr
    out = proc.stdout
    assert "re-flown on the integrator model" in out and "DIVERGED" not in out
    assert f"mission time: recorded {result['mission_time_s']:.1f} s" in out
    assert "uav1: wp1 reached at t = " in out and "faster than real time" in out
    plain = skein("replay", str(recording), "--quiet", "--jobs", "1")
    assert plain.returncode == 0, plain.stdout + plain.stderr
    assert "solves: identical" in plain.stdout and "re-flown" not in plain.stdout


def test_a_cut_recording_is_reflown_to_its_end(planned: tuple[Path, dict[str, Any]],
                                               tmp_path: Path) -> None:
    recording, result = planned
    cut = tmp_path / "cut.mcap"
    data = recording.read_bytes()
    n_full = sum(1 for _ in Recording(recording).messages(TOPIC_SOLVE))
    # Chunks close by time: find a cut that leaves some solves, but not all.
    for tenths in range(9, 0, -1):
        cut.write_bytes(data[: len(data) * tenths // 10])
        if 2 < sum(1 for _ in Recording(cut).messages(TOPIC_SOLVE)) < n_full:
            break
    else:
        pytest.fail("no cut leaves part of the solves")
    report = resim.refly_file(cut)
    assert not report.complete_file
    assert report.ok, resim.report_lines(report)
    assert report.uavs, "no solve left in the cut file"
    for u in report.uavs:
        full = result["flights"][u.uav_id]
        # Visits are written at the end of `skein plan`: the cut file shows none, so the
        # UAV is flown to the end of its records and compared there.
        assert u.flown.ended == "end of the recording"
        assert 0 < u.compared < len(full["steps"])
        assert u.flown.end_s <= u.recorded_end_s + 1.0 + 1e-9
        assert u.max_deviation_m <= REFLY_TOLERANCE_M
    assert any("no footer" in line for line in resim.report_lines(report))


def test_a_uav_without_solves_is_skipped_and_a_file_without_any_is_refused(
        planned: tuple[Path, dict[str, Any]], tmp_path: Path) -> None:
    recording, _ = planned
    one = tmp_path / "one.mcap"
    rewrite(recording, one, lambda m: None if m.topic == TOPIC_SOLVE
            and m.payload["uav_id"] == "uav2" else m.payload)
    report = resim.refly_file(one)
    assert [u.uav_id for u in report.uavs] == ["uav1"] and report.ok
    assert "uav2" in report.skipped
    assert any(line.startswith("uav2") and "skipped" in line
               for line in resim.report_lines(report))
    none = tmp_path / "none.mcap"
    rewrite(recording, none, lambda m: None if m.topic == TOPIC_SOLVE else m.payload)
    with pytest.raises(resim.ResimError, match="no solve"):
        resim.refly_file(none)
    proc = skein("replay", str(none), "--sim")
    assert proc.returncode == 2 and proc.stderr.startswith("error: ")


def test_a_new_assignment_is_flown_from_when_it_was_recorded(
        planned: tuple[Path, dict[str, Any]], tmp_path: Path) -> None:
    recording, result = planned
    edited = tmp_path / "reassigned.mcap"
    rewrite(recording, edited, lambda m: m.payload,
            extra=((TOPIC_ASSIGNMENT, 3_000_000_000, {"routes": {"uav2": ["wp1"]}}),))
    report = resim.refly_file(edited)
    by_id = {u.uav_id: u for u in report.uavs}
    assert by_id["uav1"].ok
    uav2 = by_id["uav2"]
    recorded = np.array(result["flights"]["uav2"]["position"])
    flown = np.array(uav2.flown.position)
    # As recorded up to the step at t = 3 s, then towards wp1 (32, -1): wp2 is not reached.
    assert np.array_equal(flown[:4], recorded[:4])
    assert not uav2.ok and uav2.first_over_t_s == 4.0
    assert "wp2" not in uav2.flown.visits
    assert [v.note for v in uav2.visits] == ["not reached in the re-flight"]
    wp1 = np.array([32.0, -1.0])
    assert np.linalg.norm(flown[-1] - wp1) < np.linalg.norm(recorded[-1] - wp1) - 1.0


def test_the_autopilot_model_flies_an_offline_recording_within_metres(
        planned: tuple[Path, dict[str, Any]]) -> None:
    recording, result = planned
    report = resim.refly_file(recording, dynamics="autopilot")
    assert report.tolerance_m == resim.LIVE_TOLERANCE_M
    assert report.ok, resim.report_lines(report)
    for u in report.uavs:
        # Another vehicle model: close, not identical.
        assert 1e-3 < u.max_deviation_m < 2.0
        assert u.flown.done
        for v in u.visits:
            assert v.flown_s == pytest.approx(result["flights"][u.uav_id]["visits_s"][v.waypoint],
                                              abs=1.0)


@pytest.mark.parametrize("name", GOLDEN_SCENARIOS)
def test_the_golden_recordings_are_reflown_within_the_tolerance(name: str) -> None:
    t0 = time.perf_counter()
    report = resim.refly_file(golden_path(name), tolerance_m=REFLY_TOLERANCE_M,
                              time_tolerance_s=REFLY_TOLERANCE_S)
    wall = time.perf_counter() - t0
    assert report.ok, resim.report_lines(report)
    mission = resim.read_mission(golden_path(name))
    assert len(report.uavs) == len(mission.uavs)
    worst = max(u.max_deviation_m for u in report.uavs)
    assert worst <= REFLY_TOLERANCE_M
    recorded = {w: t for u in mission.uavs.values() for w, t in u.visits.items()}
    flown = {w: t for u in report.uavs for w, t in u.flown.visits.items()}
    assert recorded and flown.keys() == recorded.keys()
    for w, t in recorded.items():
        assert flown[w] == pytest.approx(t, abs=REFLY_TOLERANCE_S), w
    print(f"\ngolden {name} re-flown: {report.flown_s:.0f} s of flight in {wall:.1f} s "
          f"({report.flown_s / wall:.1f}x real time), largest deviation {worst:.2g} m")


LIVE_SCENARIO_YAML = """\
name: resim-live
dimensions: 2
safety_margin: 0.5
min_separation: 3.0
sensor_range: 8.0
planning: {dt: 1.0, horizon: 8, budget: 0.5, waypoint_tolerance: 1.0}
vehicles:
  - {id: uav1, start: [0, 0], v_max: 4.0, a_max: 2.5}
  - {id: uav2, start: [0, 40], v_max: 4.0, a_max: 2.5}
waypoints:
  - {id: wp1, position: [24, 0]}
  - {id: wp2, position: [24, 20]}
obstacles:
  - {id: hidden, min: [28, 4], max: [32, 10], known: false}
"""
"""Open space (solves in tens of ms, well within the live budget) and an obstacle beside
the route that the agent discovers near wp1."""


@pytest.mark.integration
def test_a_live_agent_recording_is_reflown_within_metres(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """The in-process agent (real MAVLink to the simulated vehicle, zenoh loopback) flies
    two waypoints, discovering the hidden box on the way; its recording re-flies on the
    autopilot model within the live tolerances."""
    monkeypatch.setattr(agent_harness, "SCENARIO_YAML", LIVE_SCENARIO_YAML)
    recording = tmp_path / "rec" / "uav1.mcap"

    async def body() -> None:
        async with agent_harness.flight(tmp_path, time_scale=2.5, budget_s=0.8,
                                        recording=recording) as f:
            await f.send(f.assignment(1, ["wp1", "wp2"]))
            await agent_harness.eventually(lambda: len(f.messages("visit")) == 2, 40.0,
                                           "both visits")
            await f.stop_agent()

    agent_harness.run(body, timeout_s=90.0)
    report = resim.refly_file(recording)
    assert report.source == "skein agent"
    assert report.dynamics is resim.Dynamics.AUTOPILOT
    assert report.tolerance_m == resim.LIVE_TOLERANCE_M
    assert report.ok, resim.report_lines(report)
    (u,) = report.uavs
    assert u.compared >= 50  # the agent's 10 Hz states
    assert u.flown.done and [v.waypoint for v in u.visits] == ["wp1", "wp2"]
    (seen,) = u.flown.obstacle_changes_s  # the hidden box, seen mid-flight
    assert u.recorded_t0_s < seen < u.visits[0].recorded_s + 1.0
    assert 0.0 < u.max_deviation_m < resim.LIVE_TOLERANCE_M
    for v in u.visits:
        assert v.flown_s is not None and v.recorded_s is not None
        assert abs(v.flown_s - v.recorded_s) < 2.0
    print("\n" + "\n".join(resim.report_lines(report)))
