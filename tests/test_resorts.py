"""The last resorts keep what they promise, on the positions they would fly.

- The corridor plan (the MILP had no solution) keeps out of every enlarged
  obstacle and every other UAV's ``d_sep`` box, between samples too; from a state
  where no such plan exists it says so and brakes.
- The brake reduces the speed by ``a_max dt`` every step, along ``-v``, until the
  vehicle stops; flying its setpoint slows the vehicle at ``a_max``.

The MILP is kept from answering with a zero budget and no MIP start: what is
left is the fallback alone (see ``tests/resort_checks.py`` for the checks).
"""

from __future__ import annotations

import math
from dataclasses import replace
from typing import Any

import numpy as np
import pytest
from hypothesis import example, given
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from planner.horizon import (
    CostMapData,
    GoalSpec,
    ObstacleSet,
    OtherPlan,
    PlanStatus,
    StepInput,
    StepOptions,
    VehicleLimits,
    plan_step,
)
from planner.horizon.brake import brake_plan, safe_rollout, sanitise_setpoint
from planner.pointmass import track_velocity
from tests.resort_checks import brake_law_error, obstacle_hit, peer_hit, resort_error
from tests.test_horizon_helpers import fly, paper2d, path_distance, wall_world

LIM = VehicleLimits(5.0, 2.5)
LIM3 = VehicleLimits(6.0, 3.0, climb_max=2.0, descent_max=1.5)
GOAL = np.array([40.0, 0.0])
COLD = StepOptions(use_warm_start=False)
"""No MIP start: with a zero budget HiGHS has nothing to return."""


def _budgeted(kw: dict[str, Any]) -> dict[str, Any]:
    """``budget`` [s] (default 30) into the step options, where the budget is set."""
    budget = float(kw.pop("budget", 30.0))
    options = kw.pop("options", StepOptions())
    return {**kw, "options": replace(options, budget_s=budget)}


def _wall_input(p0: tuple[float, float], v0: tuple[float, float], **kw: Any) -> StepInput:
    obs, goal, cm = wall_world()
    return StepInput(np.array(p0), np.array(v0), LIM, (GoalSpec(goal, cm),), obs, final=True,
                     **_budgeted(kw))


# ----------------------------------------------------------------------------- corridor


@pytest.mark.parametrize(("p0", "v0"), [((4.0, 3.0), (4.5, 0.0)), ((5.0, 0.0), (3.0, 1.0)),
                                        ((2.0, -6.0), (5.0, 0.0)), ((0.0, 0.0), (0.0, 0.0))])
def test_a_corridor_plan_keeps_out_of_the_enlarged_wall(p0: tuple[float, float],
                                                        v0: tuple[float, float]) -> None:
    """With the goal behind the wall, a plan without its faces would fly through it."""
    inp = _wall_input(p0, v0, budget=0.0, options=COLD)
    # The brake plan keeps out: so does some corridor plan, and the QP must find it.
    brake = brake_plan(inp.position, inp.velocity, LIM, 1.0, inp.options.horizon)[0]
    assert obstacle_hit(inp, brake) == ""
    res = plan_step(inp)
    assert res.status is PlanStatus.CORRIDOR, res.note
    assert resort_error(res, inp) == ""
    # ... and it is not just the brake: it makes way towards the goal (around the wall).
    polys = inp.obstacles.polytopes
    assert path_distance(res.positions[-1], GOAL, polys) < path_distance(brake[-1], GOAL, polys)


@pytest.mark.parametrize(("p0", "v0"), [((7.0, 0.0), (4.9, 0.0)), ((5.0, 3.0), (4.5, 0.0)),
                                        ((6.0, 0.0), (4.0, 0.0))])
@pytest.mark.parametrize("budget", [0.0, 30.0])
def test_no_plan_keeps_out_of_the_wall_so_it_says_so_and_brakes(
        p0: tuple[float, float], v0: tuple[float, float], budget: float) -> None:
    """Too fast to stop before the margin: the corridor plan would enter the wall."""
    inp = _wall_input(p0, v0, budget=budget, options=COLD)
    res = plan_step(inp)
    assert res.status is PlanStatus.BRAKE
    assert "corridor plan enters obstacle 'wall'" in res.note
    assert resort_error(res, inp) == ""
    # It stops within its braking distance (sampled), short of the wall's far side.
    s0 = float(np.linalg.norm(inp.velocity))
    k_stop = math.ceil(s0 / LIM.a_max)
    travel = sum(max(s0 - LIM.a_max * k, 0.0) + max(s0 - LIM.a_max * (k + 1), 0.0)
                 for k in range(k_stop)) / 2
    assert res.positions[-1, 0] == pytest.approx(p0[0] + travel, abs=1e-6)


def test_corridor_plans_on_the_shifted_previous_faces_keep_out_of_every_obstacle() -> None:
    """Along a flight of the paper's 2D mission, every step's fallback alone is safe."""
    sc, obs, wps = paper2d()
    v = sc.vehicles[0]
    lim = VehicleLimits.of_vehicle(v, 2)
    opts = StepOptions.from_scenario(sc)
    flight = fly([wps["wp8"], wps["wp4"]], np.array(v.start), lim, obs, opts, max_steps=14)
    corridors = 0
    for inp in flight.inputs[1:]:
        cut = StepInput.from_dict({**inp.to_dict(), "options": {
            **inp.options.to_dict(), "use_warm_start": False, "budget_s": 0.0}})
        res = plan_step(cut)
        assert res.status in (PlanStatus.CORRIDOR, PlanStatus.BRAKE)
        assert resort_error(res, cut) == "", res.note
        corridors += res.status is PlanStatus.CORRIDOR
    assert corridors >= len(flight.inputs) - 3  # the corridor, not the brake, almost always


def _crossing(x: float, speed: float = 5.0, t0: float = 3.0) -> OtherPlan:
    """Another UAV crossing the x axis at ``x``, at right angles, on the own time grid."""
    return OtherPlan("b", np.column_stack([np.full(11, x), speed * (np.arange(11) - t0)]))


def _free_input(p0: tuple[float, ...], v0: tuple[float, ...], others: tuple[OtherPlan, ...],
                **kw: Any) -> StepInput:
    goal = np.array([40.0, 0.0])
    cm = CostMapData.goal_only(goal, digest="free40")
    return StepInput(np.array(p0), np.array(v0), LIM, (GoalSpec(goal, cm),), ObstacleSet(()),
                     final=True, others=others, d_sep=4.0, **_budgeted(kw))


def test_a_corridor_plan_keeps_its_distance_to_a_crossing_uav() -> None:
    inp = _free_input((0.0, 0.0), (5.0, 0.0), (_crossing(13.6),), budget=0.0, options=COLD)
    res = plan_step(inp)
    assert res.status is PlanStatus.CORRIDOR, res.note
    assert resort_error(res, inp) == ""
    # The goal pulls straight through the other UAV: without its faces the plan would.
    alone = plan_step(_free_input((0.0, 0.0), (5.0, 0.0), (), budget=0.0, options=COLD))
    assert alone.status is PlanStatus.CORRIDOR
    assert peer_hit(inp, alone.positions) != ""


def test_a_corridor_plan_keeps_behind_a_uav_ahead_on_its_line() -> None:
    """Moving away or coming towards it, the other's box moves between samples: each
    segment's two ends are held to the other's positions at those two times (b0 at p_k,
    b1 at p_k+1), not the other way round."""
    away = OtherPlan("b", np.column_stack([9.0 + 2.0 * np.arange(11), np.zeros(11)]))
    towards = OtherPlan("b", np.column_stack([30.0 - 1.0 * np.arange(11), np.zeros(11)]))
    for other, v0 in ((away, (5.0, 0.0)), (towards, (0.0, 0.0))):
        inp = _free_input((0.0, 0.0), v0, (other,), budget=0.0, options=COLD)
        res = plan_step(inp)
        assert res.status is PlanStatus.CORRIDOR, res.note
        assert resort_error(res, inp) == ""


@pytest.mark.parametrize("dt", [0.5, 2.0])
def test_a_corridor_plan_keeps_out_on_any_time_step(dt: float) -> None:
    """The condensed dynamics (eq. 9) are dt-dependent: the QP's positions must be the
    rolled-out ones, whatever dt (the rest of the suite flies dt = 1 s)."""
    inp = _wall_input((3.0, 3.0), (2.0, 0.0), budget=0.0,
                      options=StepOptions(use_warm_start=False, dt=dt))
    res = plan_step(inp)
    assert res.status is PlanStatus.CORRIDOR, res.note
    assert resort_error(res, inp) == ""
    assert res.recovery == pytest.approx(0.0, abs=1e-6)  # the QP's own faces held too


def test_a_uav_it_cannot_dodge_is_said_so_and_it_brakes() -> None:
    # Head on, 6 m apart, closing at 10 m/s: 4 m of separation is lost in the first step.
    head_on = OtherPlan("b", np.column_stack([6.0 - 5.0 * np.arange(11), np.zeros(11)]))
    inp = _free_input((0.0, 0.0), (5.0, 0.0), (head_on,), budget=30.0)
    res = plan_step(inp)
    assert res.status is PlanStatus.BRAKE
    assert "comes within d_sep of 'b'" in res.note
    assert resort_error(res, inp) == ""


# ----------------------------------------------------------------------------- brake


SPEEDS = st.floats(0.0, 40.0)
ANGLES = st.floats(-math.pi, math.pi)


@given(speed=SPEEDS, heading=ANGLES, climb=st.floats(-1.0, 1.0), dim=st.sampled_from([2, 3]))
@example(speed=0.0, heading=0.0, climb=0.0, dim=2)
@example(speed=0.0, heading=0.0, climb=0.0, dim=3)
def test_the_brake_slows_at_a_max_along_minus_v_until_stopped(speed: float, heading: float,
                                                              climb: float, dim: int) -> None:
    lim = LIM if dim == 2 else LIM3
    v0 = speed * np.array([math.cos(heading), math.sin(heading)])
    if dim == 3:
        v0 = np.append(v0, climb * 3.0)
    p0 = np.arange(dim, dtype=np.float64)
    dt = 0.7
    pos, vel, acc = brake_plan(p0, v0, lim, dt, 12)
    s0 = float(np.linalg.norm(v0))
    speeds = np.linalg.norm(vel, axis=1)
    np.testing.assert_allclose(speeds, np.maximum(s0 - lim.a_max * dt * np.arange(13), 0.0),
                               atol=1e-6 * max(1.0, s0))
    assert np.all(np.linalg.norm(acc, axis=1) <= lim.a_max)
    if s0 > 0.0:
        # Against the velocity, never along it: every step's acceleration points at -v0.
        moving = speeds[:-1] > 1e-9
        assert np.all(acc[moving] @ (v0 / s0) < 0.0)
        assert np.allclose(vel @ (v0 / s0), speeds, atol=1e-6 * max(1.0, s0))
    np.testing.assert_allclose(pos[1:], pos[:-1] + dt * vel[:-1] + 0.5 * dt * dt * acc,
                               atol=1e-9 * max(1.0, s0))
    # Stopped, it holds where it stopped.
    stopped = speeds < 1e-9
    if stopped.any():
        k = int(np.argmax(stopped))
        np.testing.assert_allclose(pos[k:], np.broadcast_to(pos[k], pos[k:].shape), atol=1e-9)


@pytest.mark.parametrize(("p0", "v0"), [((-20.0, 0.0), (30.0, 0.0)), ((5.0, 3.0), (4.5, 0.0)),
                                        ((7.0, 0.0), (4.9, 0.0))])
def test_a_braking_vehicle_flown_step_by_step_slows_at_a_max(
        p0: tuple[float, float], v0: tuple[float, float]) -> None:
    """Replanned every step against the point-mass model, while it brakes it loses
    a_max dt of speed per step, and it never speeds up until it stopped."""
    p, v = np.array(p0), np.array(v0)
    brakes = 0
    for _ in range(6):
        inp = _wall_input(tuple(p), tuple(v))
        res = plan_step(inp)
        p_next, v_next = track_velocity(p, v, res.setpoint.velocity, LIM.a_max, 1.0, LIM.v_max)
        if res.status is PlanStatus.BRAKE:
            brakes += 1
            assert brake_law_error(res, inp) == ""
            assert np.linalg.norm(v_next) == pytest.approx(
                max(np.linalg.norm(v) - LIM.a_max, 0.0), abs=1e-6)
        else:
            assert resort_error(res, inp) == ""
        p, v = p_next, v_next
    assert brakes >= 1


# ----------------------------------------------------------------------------- the final guard


def _limits_error(vel: np.ndarray, lim: VehicleLimits) -> str:
    speeds = np.linalg.norm(vel, axis=1)
    if np.any(speeds > lim.v_max):
        return f"speed {speeds.max():.9f} > v_max"
    if vel.shape[1] == 3 and (np.any(vel[:, 2] > lim.climb) or np.any(vel[:, 2] < -lim.descent)):
        return "climb or descent beyond its limit"
    return ""


@given(acc=arrays(np.float64, (8, 3), elements=st.floats(-12.0, 12.0)),
       v0=arrays(np.float64, 3, elements=st.floats(-9.0, 9.0)), dim=st.sampled_from([2, 3]),
       dt=st.sampled_from([0.2, 1.0]))
@example(acc=np.array([[-3.0, 0.0, 0.0]] + [[0.0, 0.0, 0.0]] * 4 + [[0.0, 1.953125e-03, 0.0]]
                     + [[0.0, 0.0, 0.0]] * 2),
         v0=np.array([-3.625, 3.0, 3.0]), dim=2, dt=0.2)  # a bisection bound lost to rounding
def test_a_safe_rollout_keeps_every_limit_whatever_the_accelerations(
        acc: np.ndarray, v0: np.ndarray, dim: int, dt: float) -> None:
    """What the corridor's QP returns is rolled out through this guard: within a_max;
    from a state beyond the speed, climb or descent limits it brakes (at a_max along -v)
    until within them, and within them it stays, whatever came in; each a_k along the
    one asked for (or against v while braking); eq. 9."""
    lim = LIM if dim == 2 else LIM3
    a_in, v_start = acc[:, :dim], v0[:dim]
    pos, vel, a = safe_rollout(np.zeros(dim), v_start, a_in, lim, dt)
    assert np.all(np.linalg.norm(a, axis=1) <= lim.a_max)
    ok = [_limits_error(vel[k:k + 1], lim) == "" for k in range(vel.shape[0])]
    first = ok.index(True) if True in ok else vel.shape[0]
    assert all(ok[first:]), "back beyond a limit"
    speeds = np.linalg.norm(vel, axis=1)
    braking = min(first, a.shape[0])
    np.testing.assert_allclose(speeds[1:braking + 1],
                               np.maximum(speeds[:braking] - lim.a_max * dt, 0.0), atol=1e-6)
    np.testing.assert_allclose(vel[1:], vel[:-1] + dt * a, atol=1e-9)
    np.testing.assert_allclose(pos[1:], pos[:-1] + dt * vel[:-1] + 0.5 * dt * dt * a, atol=1e-9)
    for k in range(a.shape[0]):
        if np.linalg.norm(a[k]) < 1e-12:
            continue
        within = _limits_error(vel[k:k + 1], lim) == ""
        ref = a_in[k] if within else -vel[k]
        cos = float(a[k] @ ref) / (np.linalg.norm(a[k]) * np.linalg.norm(ref))
        assert cos == pytest.approx(1.0, abs=1e-9), f"step {k} turned the acceleration"


@given(acc=arrays(np.float64, (8, 3), elements=st.floats(-0.3, 0.3)),
       v0=arrays(np.float64, 3, elements=st.floats(-0.3, 0.3)), dim=st.sampled_from([2, 3]))
def test_a_safe_rollout_leaves_safe_accelerations_alone(acc: np.ndarray, v0: np.ndarray,
                                                        dim: int) -> None:
    lim = LIM if dim == 2 else LIM3
    _, _, a = safe_rollout(np.zeros(dim), v0[:dim], acc[:, :dim], lim, 0.2)
    assert np.array_equal(a, acc[:, :dim])


@pytest.mark.parametrize("dt", [0.5, 1.0])
def test_a_safe_rollout_keeps_above_the_floor_as_far_as_a_max_allows(dt: float) -> None:
    p0 = np.array([0.0, 0.0, 4.0])
    down = np.tile([0.0, 0.0, -10.0], (10, 1))
    pos, vel, acc = safe_rollout(p0, np.array([0.0, 0.0, -1.0]), down, LIM3, dt, floor_z=2.0)
    # Each next sample is kept on the floor, or the step climbs at a_max (a one-step rule:
    # with dt = 0.5 s it reaches the floor at 1 m/s and dips 0.125 m below it).
    assert np.all((pos[1:, 2] >= 2.0 - 1e-9) | (acc[:, 2] >= LIM3.a_max * (1 - 1e-6)))
    assert pos[:, 2].min() >= 2.0 - (0.125 + 1e-6 if dt == 0.5 else 1e-9)
    assert _limits_error(vel, LIM3) == ""
    # Without the floor the same accelerations take it down at the descent limit ...
    free, _, a_free = safe_rollout(p0, np.array([0.0, 0.0, -1.0]), down, LIM3, dt)
    assert free[-1, 2] < 2.0 - 2.0
    # ... and a floor far below changes nothing.
    low, _, a_low = safe_rollout(p0, np.array([0.0, 0.0, -1.0]), down, LIM3, dt, floor_z=-1e3)
    assert np.array_equal(a_low, a_free) and np.array_equal(low, free)


ANY = st.one_of(st.floats(-20.0, 20.0), st.floats(allow_nan=True, allow_infinity=True))


@given(v=arrays(np.float64, 3, elements=ANY), a=arrays(np.float64, 3, elements=ANY),
       dim=st.sampled_from([2, 3]))
@example(v=np.array([5.0 * (1 + 5e-10), 0.0, 0.0]), a=np.array([2.5 * (1 + 5e-10), 0.0, 0.0]),
         dim=2)
@example(v=np.array([0.0, 0.0, 2.0 * (1 + 5e-10)]), a=np.zeros(3), dim=3)
@example(v=np.array([0.0, 0.0, -1.5 * (1 + 5e-10)]), a=np.zeros(3), dim=3)
@example(v=np.array([0.0, 1.0, 5.0]), a=np.zeros(3), dim=3)
def test_the_sanitised_setpoint_is_finite_and_within_every_limit(
        v: np.ndarray, a: np.ndarray, dim: int) -> None:
    """The last thing before the autopilot: anything in, finite and within limits out;
    what is already within them passes untouched."""
    lim = LIM if dim == 2 else LIM3
    sp = sanitise_setpoint(v[:dim], a[:dim], lim)
    assert sp.velocity.dtype == np.float64 and sp.acceleration.dtype == np.float64
    assert np.all(np.isfinite(sp.velocity)) and np.all(np.isfinite(sp.acceleration))
    assert _limits_error(sp.velocity[None, :], lim) == ""
    assert np.linalg.norm(sp.acceleration) <= lim.a_max
    finite = bool(np.all(np.isfinite(v[:dim])))
    with np.errstate(over="ignore"):
        inside = finite and np.linalg.norm(v[:dim]) <= 0.999 * lim.v_max
        if inside and dim == 3:
            inside = -0.999 * lim.descent <= v[2] <= 0.999 * lim.climb
        if inside:
            assert np.array_equal(sp.velocity, v[:dim])
        elif finite and dim == 2:
            # Clipped along itself, to the limit.
            assert np.linalg.norm(sp.velocity) == pytest.approx(lim.v_max, rel=1e-6)
            u = v[:dim] / np.max(np.abs(v[:dim]))
            assert float(sp.velocity @ u) == pytest.approx(lim.v_max * np.linalg.norm(u), rel=1e-6)
    if not np.all(np.isfinite(v[:dim])):
        assert np.all(sp.velocity == 0.0)
