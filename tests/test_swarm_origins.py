"""`skein swarm examples/paper-2d.yaml` with every vehicle's EKF origin hundreds of metres
from its home (as a PX4 whose EKF started elsewhere) flies the same mission as with one
shared origin: the agents map each vehicle's local frame to the scenario's."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

from planner.geo import DEFAULT_ORIGIN, enu_to_geodetic, geodetic_to_enu

pytestmark = pytest.mark.integration

REPO = Path(__file__).resolve().parents[1]
PAPER = REPO / "examples" / "paper-2d.yaml"
TIME_SCALE = 1.5
# Where each vehicle's EKF origin lies in the scenario frame [m]: 360 to 570 m from the
# scenario's origin, 430 to 1000 m from each other; 5 m higher than the field.
OFFSETS_ENU_M = {"uav1": (-300.0, 200.0), "uav2": (250.0, -350.0), "uav3": (400.0, 400.0),
                 "uav4": (-200.0, -450.0)}


def _fly(tmp_path: Path, name: str, *flags: str) -> dict[str, Any]:
    out = tmp_path / name
    proc = subprocess.run(
        [sys.executable, "-m", "agent.cli", "swarm", str(PAPER), "--time-scale",
         f"{TIME_SCALE:g}", "--out", str(out), "--swarm", f"orig-{name}", "--no-plot",
         "--no-record", "--no-offline", *flags],
        cwd=tmp_path, capture_output=True, text=True, timeout=240,
        env={**os.environ, "PYTHONUNBUFFERED": "1"})
    assert proc.returncode == 0, proc.stdout + proc.stderr
    summary: dict[str, Any] = json.loads((out / "summary.json").read_text())
    assert summary["complete"] is True and summary["repeated_visits"] == {}
    assert sorted(summary["visits"]) == [f"wp{i}" for i in range(1, 9)]
    summary["logs"] = {u: (out / "logs" / f"{u}.log").read_text() for u in OFFSETS_ENU_M}
    return summary


def test_paper_mission_with_origins_hundreds_of_metres_apart(tmp_path: Path) -> None:
    flags = []
    for uav, (east, north) in OFFSETS_ENU_M.items():
        p = enu_to_geodetic((east, north, 5.0), DEFAULT_ORIGIN)
        flags += ["--origin", f"{uav}={p.latitude_deg:.9f},{p.longitude_deg:.9f},"
                              f"{p.altitude_m:.3f}"]
    apart = _fly(tmp_path, "apart", *flags)
    shared = _fly(tmp_path, "shared", "--shared-origin")
    assert apart["first_routes"] == shared["first_routes"]
    assert apart["visits"] == shared["visits"]  # every waypoint by the same UAV
    print(f"mission time: origins apart {apart['mission_time_s']} s, shared "
          f"{shared['mission_time_s']} s")
    assert apart["mission_time_s"] == pytest.approx(shared["mission_time_s"], rel=0.05)
    for uav, (east, north) in OFFSETS_ENU_M.items():  # each agent mapped its own origin
        assert f"is at ({east:.1f}, {north:.1f}, 5.0) in the scenario frame" in \
            apart["logs"][uav]
        assert "is at (0.0, 0.0, 0.0) in the scenario frame" in shared["logs"][uav]
    # The origins really are hundreds of metres apart.
    o1 = enu_to_geodetic((*OFFSETS_ENU_M["uav1"], 0.0), DEFAULT_ORIGIN)
    assert geodetic_to_enu(o1, DEFAULT_ORIGIN)[0] == pytest.approx(-300.0, abs=1e-6)
