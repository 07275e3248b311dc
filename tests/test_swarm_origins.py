"""`skein swarm` on the geo-referenced paper mission (`examples/paper-2d.plan`, imported
with `skein import`), with every vehicle's EKF origin hundreds of metres from its home and
from the others' (as PX4s whose EKFs started elsewhere): it flies the metric mission's
routes and mission time (the agents map each vehicle's local frame to the scenario's),
and the command's own outputs are all there (summary, plot, logs, configs, recordings
that replay).

"The metric one" is `examples/paper-2d.yaml` flown offline (assignment, then every UAV in
closed loop on the planner's model): deterministic, so the live flight is compared with
one fixed reference, not with a second live flight and its own spread. The example file
itself flies live across namespaces (tests/test_netns_swarm.py) and under attack
(tests/test_hostile.py).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest
import yaml

from planner.geo import DEFAULT_ORIGIN, enu_to_geodetic, geodetic_to_enu
from planner.mission import fly_mission
from planner.scenario import load_scenario
from planner.tasking import assign_mission

pytestmark = pytest.mark.integration

REPO = Path(__file__).resolve().parents[1]
PAPER = REPO / "examples" / "paper-2d.yaml"
PLAN = REPO / "examples" / "paper-2d.plan"
FLEET = REPO / "examples" / "paper-2d-fleet.yaml"
TIME_SCALE = 4.0
MISSION_TIME_REL = 0.05
"""The live mission time may differ from the metric offline one by this much."""
# Where each vehicle's EKF origin lies in the scenario frame [m]: 360 to 570 m from the
# scenario's origin, 430 to 1000 m from each other; 5 m higher than the field.
OFFSETS_ENU_M = {"uav1": (-300.0, 200.0), "uav2": (250.0, -350.0), "uav3": (400.0, 400.0),
                 "uav4": (-200.0, -450.0)}


def _cli(*args: str, cwd: Path, timeout: float) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "agent.cli", *args], cwd=cwd,
                          capture_output=True, text=True, timeout=timeout,
                          env={**os.environ, "PYTHONUNBUFFERED": "1"})


def test_the_command_flies_the_geo_referenced_paper_mission_with_origins_apart(
        tmp_path: Path) -> None:
    scenario_file = tmp_path / "paper-2d-geo.yaml"
    imported = _cli("import", str(PLAN), "--fleet", str(FLEET), "--out", str(scenario_file),
                    cwd=tmp_path, timeout=60)
    assert imported.returncode == 0, imported.stderr
    flags = []
    for uav, (east, north) in OFFSETS_ENU_M.items():
        p = enu_to_geodetic((east, north, 5.0), DEFAULT_ORIGIN)
        flags += ["--origin", f"{uav}={p.latitude_deg:.9f},{p.longitude_deg:.9f},"
                              f"{p.altitude_m:.3f}"]
    out = tmp_path / "swarm"
    proc = _cli("swarm", str(scenario_file), "--time-scale", f"{TIME_SCALE:g}", "--out",
                str(out), "--swarm", "orig", *flags, cwd=tmp_path, timeout=240)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    live: dict[str, Any] = json.loads((out / "summary.json").read_text())
    assert live["complete"] is True and live["visited"] == 8
    assert live["repeated_visits"] == {}

    metric = load_scenario(PAPER)
    routes = {u: list(r) for u, r in assign_mission(metric).routes().items()}
    offline = fly_mission(metric, routes)
    assert offline.completed
    assert live["first_routes"] == {u: r for u, r in routes.items() if r}
    assert live["visits"] == {w: u for u, r in routes.items() for w in r}  # each once, same UAV
    print(f"mission time: live, origins apart {live['mission_time_s']} s; metric offline "
          f"{offline.mission_time} s")
    assert live["mission_time_s"] == pytest.approx(offline.mission_time, rel=MISSION_TIME_REL)
    for uav, (east, north) in OFFSETS_ENU_M.items():  # each agent mapped its own origin
        log = (out / "logs" / f"{uav}.log").read_text()
        assert f"is at ({east:.1f}, {north:.1f}, 5.0) in the scenario frame" in log
    # The origins really are hundreds of metres apart.
    o1 = enu_to_geodetic((*OFFSETS_ENU_M["uav1"], 0.0), DEFAULT_ORIGIN)
    assert geodetic_to_enu(o1, DEFAULT_ORIGIN)[0] == pytest.approx(-300.0, abs=1e-6)
    # The command's own outputs: the summary against its offline plan, the progress
    # display, the plot, every child's log and config.
    assert live["offline_mission_time_s"] > 0 and live["mission_time_s"] > 0
    assert live["ratio_to_offline"] == pytest.approx(
        live["mission_time_s"] / live["offline_mission_time_s"], rel=1e-3)
    assert set(live["max_setpoint_gap_s"]) == set(OFFSETS_ENU_M)
    assert set(live["vehicles"]) == set(OFFSETS_ENU_M)
    assert live["plot"] is not None and Path(live["plot"]).stat().st_size > 10_000
    assert "each exactly once" in proc.stdout and "against the offline plan" in proc.stdout
    assert "visited 8/8" in proc.stdout
    for name in ("sim", "leader", *OFFSETS_ENU_M):
        assert (out / "logs" / f"{name}.log").is_file()
    for uav in OFFSETS_ENU_M:
        config = yaml.safe_load((out / "config" / f"{uav}.yaml").read_text())
        assert config["uav_id"] == uav and config["time_scale"] == TIME_SCALE
        assert config["mavlink_url"].startswith("udpin://127.0.0.1:")
    # The agents' recordings of this very run replay: every solve checked against its inputs.
    rep = _cli("replay", str(out / "uav1.mcap"), "--quiet", "--jobs", "2", cwd=tmp_path,
               timeout=300)
    assert rep.returncode == 0, rep.stdout + rep.stderr
    assert "solves:" in rep.stdout and "DIVERGED" not in rep.stdout
