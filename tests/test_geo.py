"""planner.geo: the one geodetic module (pymap3d underneath) and the scenario's origin."""

from __future__ import annotations

import math
from pathlib import Path

import pymap3d
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from planner.fields import ScenarioError
from planner.geo import (
    GeoError,
    GeoPoint,
    enu_to_geodetic,
    geodetic_to_enu,
    geodetic_to_ned,
    local_to_scenario,
    origin_offset_enu,
    scenario_to_local,
)
from planner.scenario import scenario_from_dict

ZURICH = GeoPoint(47.397742, 8.545594, 488.0)


def test_enu_agrees_with_pymap3d_and_ned_is_its_swap() -> None:
    p = GeoPoint(47.3990, 8.5480, 510.0)
    e, n, u = geodetic_to_enu(p, ZURICH)
    ref = pymap3d.geodetic2enu(p.latitude_deg, p.longitude_deg, p.altitude_m,
                               ZURICH.latitude_deg, ZURICH.longitude_deg, ZURICH.altitude_m)
    assert (e, n, u) == pytest.approx(tuple(float(x) for x in ref), abs=1e-9)
    assert 150.0 < e < 200.0 and 130.0 < n < 150.0 and 21.0 < u < 22.5
    assert geodetic_to_ned(p, ZURICH) == pytest.approx((n, e, -u), abs=1e-9)


@settings(max_examples=60, deadline=None)
@given(st.floats(-2000, 2000), st.floats(-2000, 2000), st.floats(-100, 300))
def test_enu_round_trips_within_a_micrometre(e: float, n: float, u: float) -> None:
    back = geodetic_to_enu(enu_to_geodetic((e, n, u), ZURICH), ZURICH)
    assert back == pytest.approx((e, n, u), abs=1e-6)


def test_a_vehicle_origin_elsewhere_maps_its_local_frame_into_the_scenario_frame() -> None:
    home = enu_to_geodetic((400.0, -300.0, 5.0), ZURICH)  # the vehicle's EKF origin
    offset = origin_offset_enu(home, ZURICH)
    assert offset == pytest.approx((400.0, -300.0, 5.0), abs=1e-6)
    ned = (20.0, 10.0, -15.0)  # 20 m north, 10 m east, 15 m up of its origin
    enu = local_to_scenario(ned, home, ZURICH)
    # exact map against the offset approximation: they differ by the tangent planes'
    # angle (500 m apart: 500 / 6.4e6 rad), here well under a centimetre
    assert enu == pytest.approx((410.0, -280.0, 20.0), abs=0.01)
    assert scenario_to_local(enu, home, ZURICH) == pytest.approx(ned, abs=1e-6)


@pytest.mark.parametrize(("lat", "lon", "alt", "field"), [
    (123.0, 8.0, 0.0, "latitude"), (47.0, 190.0, 0.0, "longitude"),
    (47.0, 8.0, math.nan, "altitude"), (90.0, 0.0, 0.0, "latitude"),
])
def test_out_of_range_points_name_the_component(lat: float, lon: float, alt: float,
                                                 field: str) -> None:
    with pytest.raises(GeoError) as err:
        GeoPoint(lat, lon, alt)
    assert err.value.field == field


def _doc(origin: object) -> dict[str, object]:
    return {"dimensions": 2, "origin": origin,
            "vehicles": [{"id": "a", "start": [0, 0], "v_max": 5, "a_max": 2}],
            "waypoints": [{"id": "w", "position": [10, 0]}]}


def test_a_scenario_origin_is_read_and_checked(tmp_path: Path) -> None:
    s = scenario_from_dict(_doc({"latitude_deg": 47.4, "longitude_deg": 8.5,
                                 "altitude_m": 400}))
    assert s.origin == GeoPoint(47.4, 8.5, 400.0)
    without = {k: v for k, v in _doc(None).items() if k != "origin"}
    assert scenario_from_dict(without).origin is None
    with pytest.raises(ScenarioError, match=r"^origin\.latitude_deg: must be in \[-90, 90\]"):
        scenario_from_dict(_doc({"latitude_deg": 123, "longitude_deg": 8.5, "altitude_m": 0}))
    with pytest.raises(ScenarioError, match=r"^origin\.height"):
        scenario_from_dict(_doc({"latitude_deg": 1, "longitude_deg": 2, "altitude_m": 0,
                                 "height": 3}))
