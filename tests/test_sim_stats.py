"""The simulator's end-of-run figures: one printer, one JSON file, read back by `skein swarm`."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import pytest

from agent.cli.swarm_report import VehicleFigures, read_vehicle_figures
from replay.sim.mavlink_vehicle import VehicleStats
from replay.sim.stats import STATS_FORMAT, StatsFileError, read_stats, report_stats


def _stats(received: int, gap_s: float, failsafes: int) -> VehicleStats:
    return VehicleStats(setpoints_received=received, setpoints_refused=1,
                        setpoints_unsupported=0, setpoint_times_s=(0.0, 0.1),
                        max_offboard_gap_s=gap_s, failsafe_count=failsafes,
                        commands={}, messages={}, handler_errors=2)


def test_the_figures_are_printed_once_and_written_as_json(tmp_path: Path) -> None:
    lines: list[str] = []
    path = tmp_path / "logs" / "sim-stats.json"
    u2 = replace(_stats(12, 1.5, 2), battery_remaining=0.37, operator_mode_changes=1)
    report_stats({"u1": _stats(443, 0.0734, 0), "u2": u2}, path=path, out=lines.append)
    assert lines == ["u1: 443 setpoints, largest offboard gap 73 ms, 0 failsafes, battery 100 %",
                     "u2: 12 setpoints, largest offboard gap 1500 ms, 2 failsafes, "
                     "battery 37 %, 1 operator mode changes"]
    doc = json.loads(path.read_text())
    assert doc["format"] == STATS_FORMAT and doc["vehicles"]["u2"]["handler_errors"] == 2
    assert not list(path.parent.glob("*.part"))
    back = read_stats(path)
    assert back["u1"].max_offboard_gap_s == 0.0734 and back["u2"].setpoints_refused == 1
    assert back["u2"].battery_remaining == 0.37 and back["u2"].operator_mode_changes == 1
    assert back["u1"].battery_remaining == 1.0
    figures = read_vehicle_figures(path)
    assert figures == {"u1": VehicleFigures(443, 0.0734, 0), "u2": VehicleFigures(12, 1.5, 2)}


@pytest.mark.parametrize(("text", "message"), [
    ("{", "not JSON"),
    ('{"format": 99, "vehicles": {}}', "format: must be 1"),
    ('{"format": 1, "vehicles": []}', "vehicles: must be an object"),
    ('{"format": 1, "vehicles": {"u1": 3}}', "vehicles.u1: must be an object"),
    ('{"format": 1, "vehicles": {"u1": {"setpoints_received": 1.5}}}',
     "vehicles.u1.setpoints_received: must be a number >= 0"),
])
def test_a_wrong_stats_file_is_one_line_naming_the_field(tmp_path: Path, text: str,
                                                         message: str) -> None:
    path = tmp_path / "s.json"
    path.write_text(text)
    with pytest.raises(StatsFileError, match=message):
        read_stats(path)
    with pytest.raises(OSError):
        read_stats(tmp_path / "missing.json")
