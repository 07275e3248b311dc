"""The geo-referenced paper mission (`examples/paper-2d.plan`, imported with
`skein import`) flown by `skein swarm` with every vehicle's EKF origin hundreds of metres
from its home and from the others' (as PX4s whose EKFs started elsewhere) flies the metric
mission's routes and mission time: the agents map each vehicle's local frame to the
scenario's.

"The metric one" is `examples/paper-2d.yaml` flown offline (assignment, then every UAV in
closed loop on the planner's model): deterministic, so the live flight is compared with
one fixed reference, not with a second live flight and its own spread.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

from planner.geo import DEFAULT_ORIGIN, enu_to_geodetic, geodetic_to_enu
from planner.mission import fly_mission
from planner.scenario import load_scenario
from planner.tasking import assign_mission

pytestmark = pytest.mark.integration

REPO = Path(__file__).resolve().parents[1]
PAPER = REPO / "examples" / "paper-2d.yaml"
PLAN = REPO / "examples" / "paper-2d.plan"
FLEET = REPO / "examples" / "paper-2d-fleet.yaml"
TIME_SCALE = 3.0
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


def test_the_geo_referenced_paper_mission_with_origins_hundreds_of_metres_apart(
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
                str(out), "--swarm", "orig", "--no-plot", "--no-record", "--no-offline", *flags,
                cwd=tmp_path, timeout=240)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    live: dict[str, Any] = json.loads((out / "summary.json").read_text())
    assert live["complete"] is True and live["repeated_visits"] == {}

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
