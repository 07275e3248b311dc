"""Offline closed-loop missions: the assignment, then every UAV flown by the planner step."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from planner.mission import flight_violations, fly_mission, mission_report, path_length
from planner.navigator import resample_plan
from planner.scenario import load_scenario
from planner.tasking import assign_mission

EXAMPLES = Path(__file__).resolve().parent.parent / "examples"


@pytest.fixture(scope="module")
def paper_2d():
    s = load_scenario(EXAMPLES / "paper-2d.yaml")
    ma = assign_mission(s)
    return s, ma, fly_mission(s, ma.routes())


def test_paper_2d_mission_visits_every_waypoint_once(paper_2d) -> None:
    s, ma, result = paper_2d
    assert result.completed
    visited = [w for f in result.flights.values() for w in f.visits]
    assert sorted(visited) == sorted(w.id for w in s.waypoints)
    for uav, f in result.flights.items():
        assert list(f.visits) == ma.routes()[uav]  # in the assigned order


def test_paper_2d_flights_are_collision_free_and_within_limits(paper_2d) -> None:
    s, _, result = paper_2d
    for f in result.flights.values():
        assert flight_violations(s, f) == []


def test_paper_2d_mission_time_is_near_the_physical_bound(paper_2d) -> None:
    """Each UAV's last visit within 1.15 × (L*/v_max + v_max/(2 a_max)) of its route."""
    s, ma, result = paper_2d
    for p, uav in enumerate(ma.uav_ids):
        route = ma.result.routes[p]
        if not route:
            continue
        v = s.vehicles[s.vehicle_index(uav)]
        length = float(np.sum(np.linalg.norm(np.diff(ma.path(p), axis=0), axis=1)))
        bound = length / v.v_max + v.v_max / (2 * v.a_max)
        flown = max(result.flights[uav].visits.values())
        assert flown <= 1.15 * bound, (uav, flown, bound)
        assert flown >= length / v.v_max - 1e-9  # nothing flies faster than v_max


def test_the_same_scenario_gives_the_same_result() -> None:
    s = load_scenario(EXAMPLES / "unknown-obstacle.yaml")
    a = mission_report(fly_mission(s, {"uav1": ["goal"]}))
    b = mission_report(fly_mission(s, {"uav1": ["goal"]}))
    assert json.dumps(a) == json.dumps(b)


def test_an_unknown_obstacle_is_seen_and_flown_around() -> None:
    s = load_scenario(EXAMPLES / "unknown-obstacle.yaml")
    result = fly_mission(s, {"uav1": ["goal"]})
    f = result.flights["uav1"]
    assert result.completed
    assert [(u, o) for _, u, o in result.discoveries] == [("uav1", "wall")]
    t_seen = result.discoveries[0][0]
    wall = next(o for o in s.enlarged_obstacles() if o.id == "wall")
    # Seen within the sensor range, before reaching the wall.
    p_seen = f.positions()[f.t.index(t_seen)]
    assert wall.signed_distance_bound(p_seen) <= s.sensor_range
    assert p_seen[0] < wall.lo[0]
    # It went around the wall's open (north) end, and never through it.
    assert f.positions()[:, 1].max() > wall.hi[1]
    assert flight_violations(s, f) == []
    # Without the discovery the straight line would have been flown: the path is longer.
    assert path_length(f) > 120.0 + 1.0


def test_resample_plan_aligns_another_uavs_horizon() -> None:
    plan = np.array([[0.0, 0.0], [1.0, 0.0], [2.0, 0.0], [3.0, 0.0]])
    # A plan made at t = 10 s with dt = 1 s, seen at t = 11.5 s.
    out = resample_plan(plan, 10.0, 1.0, 11.5, steps=5)
    assert out[:, 0].tolist() == [1.5, 2.5]
    # Before its start, the first row is held.
    assert resample_plan(plan, 10.0, 1.0, 9.0, 2)[0, 0] == 0.0


@pytest.mark.slow
def test_figure_9_altitude_weight_decides_over_or_around_the_hill() -> None:
    """Paper Fig. 9: a high altitude weight flies around the hill, a low one over it.

    Without a wall-clock budget, so the flights are deterministic; every step solves to
    optimality (the terrain is kept out of the trajectory, not of the aim line).
    """
    s = load_scenario(EXAMPLES / "paper-3d-hill.yaml")
    assert s.terrain is not None
    hill_top = float(s.terrain.dem.heights.max()) + s.terrain.clearance
    low = fly_mission(s, {"uav1": ["goal"]}, altitude_weight=0.0)
    high = fly_mission(s, {"uav1": ["goal"]}, altitude_weight=1.0)
    for r in (low, high):
        assert r.statuses()["optimal"] == len(r.flights["uav1"].steps)
    f_low, f_high = low.flights["uav1"], high.flights["uav1"]
    assert low.completed and high.completed
    assert flight_violations(s, f_low) == [] and flight_violations(s, f_high) == []
    # Over: it climbs well above the floor, most of the way up the hill.
    assert f_low.positions()[:, 2].max() > s.floor_z + 0.5 * (hill_top - s.floor_z)
    # Around: it stays as low as its start and goal and takes the longer way round.
    low_z = max(s.vehicles[0].start[2], s.waypoints[0].position[2])
    assert f_high.positions()[:, 2].max() < low_z + 1.0
    assert path_length(f_high) > path_length(f_low)
    assert high.mission_time >= low.mission_time
