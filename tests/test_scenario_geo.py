"""Geodetic scenario positions (`geo:`), converted once at load, and `cruise_altitude_m`."""

from __future__ import annotations

import copy
from typing import Any

import numpy as np
import pymap3d
import pytest

from planner.fields import ScenarioError
from planner.scenario import DEFAULT_CRUISE_ALTITUDE_M, scenario_from_dict

ORIGIN = {"latitude_deg": 47.397742, "longitude_deg": 8.545594, "altitude_m": 488.0}
O = (47.397742, 8.545594, 488.0)
BASE3: dict[str, Any] = {
    "dimensions": 3, "origin": ORIGIN,
    "vehicles": [{"id": "u1", "start": {"geo": [47.3978, 8.5457, 498.0]}, "v_max": 5.0,
                  "a_max": 2.5}],
    "waypoints": [{"id": "w1", "position": {"geo": [47.3985, 8.5470, 520.0]}},
                  {"id": "w2", "position": [10.0, -20.0, 15.0]}],
    "obstacles": [{"id": "o1", "min": {"geo": [47.3980, 8.5460, 480.0]},
                   "max": {"geo": [47.3982, 8.5463, 530.0]}}],
}


def _enu(lat: float, lon: float, alt: float) -> np.ndarray:
    return np.array(pymap3d.geodetic2enu(lat, lon, alt, *O))


def test_geo_starts_waypoints_and_box_corners_are_enu_at_the_origin() -> None:
    s = scenario_from_dict(BASE3)
    assert np.linalg.norm(np.array(s.vehicles[0].start) - _enu(47.3978, 8.5457, 498.0)) < 1e-6
    assert np.linalg.norm(np.array(s.waypoints[0].position) - _enu(47.3985, 8.5470, 520.0)) \
        < 1e-6
    assert s.waypoints[1].position == (10.0, -20.0, 15.0)  # metres as ever, mixed freely
    np.testing.assert_allclose(s.obstacles[0].lo, _enu(47.3980, 8.5460, 480.0), atol=1e-6)
    np.testing.assert_allclose(s.obstacles[0].hi, _enu(47.3982, 8.5463, 530.0), atol=1e-6)
    assert s.vehicles[0].start[2] == pytest.approx(10.0, abs=0.01)  # 10 m above the origin


def test_2d_geo_keeps_east_north_and_flies_at_the_cruise_altitude() -> None:
    data = copy.deepcopy(BASE3)
    data["dimensions"] = 2
    data["waypoints"][1]["position"] = [10.0, -20.0]
    data["obstacles"] = []
    s = scenario_from_dict(data)
    assert len(s.vehicles[0].start) == 2
    assert np.linalg.norm(np.array(s.waypoints[0].position)
                          - _enu(47.3985, 8.5470, 520.0)[:2]) < 1e-6
    assert s.cruise_altitude_m == DEFAULT_CRUISE_ALTITUDE_M == 10.0
    assert scenario_from_dict({**data, "cruise_altitude_m": 30}).cruise_altitude_m == 30.0


@pytest.mark.parametrize(("mutate", "message"), [
    (lambda d: d.pop("origin"),
     "vehicles[0].start.geo: needs the scenario's origin (origin: {latitude_deg, "
     "longitude_deg, altitude_m})"),
    (lambda d: d["waypoints"][0].update(position={"geo": [123, 8.5, 500]}),
     "waypoints[0].position.geo: latitude must be in [-90, 90], got 123"),
    (lambda d: d["waypoints"][0].update(position={"geo": [47.3, 190, 500]}),
     "waypoints[0].position.geo: longitude must be in [-180, 180], got 190"),
    (lambda d: d["waypoints"][0].update(position={"geo": [47.3, 8.5]}),
     "waypoints[0].position.geo: must have 3 components, got 2"),
    (lambda d: d["waypoints"][0].update(position={"geo": [47.3, 8.5, 500], "x": 1}),
     "waypoints[0].position.x: unknown field"),
    (lambda d: d["obstacles"][0].update(max={"geo": [47.3982, 8.5463, ".nan"]}),
     "obstacles[0].max.geo[2]: must be a number, got a string"),
    (lambda d: d.update(cruise_altitude_m=20),
     "cruise_altitude_m: only allowed when dimensions is 2 (in 3D every start gives its "
     "altitude)"),
])
def test_geo_errors_are_one_line_naming_the_field(mutate: Any, message: str) -> None:
    data = copy.deepcopy(BASE3)
    mutate(data)
    with pytest.raises(ScenarioError) as exc:
        scenario_from_dict(data)
    assert str(exc.value) == message


def test_cruise_altitude_range() -> None:
    data = {"dimensions": 2, "vehicles": [{"id": "u", "start": [0, 0], "v_max": 1, "a_max": 1}],
            "waypoints": [{"id": "w", "position": [5, 0]}]}
    for bad in (0.5, 501):
        with pytest.raises(ScenarioError, match=r"^cruise_altitude_m: must be"):
            scenario_from_dict({**data, "cruise_altitude_m": bad})
