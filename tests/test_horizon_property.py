"""Property: whatever the state, the step returns a valid status and a safe setpoint.

Random states around obstacles include states inside an obstacle's margin and
inside the obstacle itself, speeds at (and beyond) the limit heading into a
wall, plans with no feasible solution, other UAVs too close, and zero budgets.
Whatever the resort, its plan keeps what that resort guarantees
(``tests/resort_checks.py``): the MILP's and the corridor's keep out of every
obstacle and peer box, the brake slows at ``a_max``. And the fallbacks stay the
exception: with a budget no solve reaches, at most :data:`FALLBACK_CEILING` of
random states need one (a MILP that lost its obstacle avoidance hands most of its
plans to the fallback: its plans fail the final collision check).

The number of examples follows the hypothesis profile (``tests/hypothesis_profiles.py``):
random in CI, ten times as many with ``--hypothesis-profile nightly``.
"""

from __future__ import annotations

import math
from functools import lru_cache

import numpy as np
from hypothesis import Phase, given, settings
from hypothesis import strategies as st

from planner.geometry import any_contains, box, polytope
from planner.horizon import (
    GoalSpec,
    ObstacleSet,
    OtherPlan,
    PlanStatus,
    StepInput,
    StepOptions,
    VehicleLimits,
    plan_step,
)
from tests.hypothesis_profiles import examples
from tests.resort_checks import resort_error
from tests.test_horizon_helpers import cost_map, path_distance, plan_is_free

LIM2 = VehicleLimits(5.0, 2.5)
LIM3 = VehicleLimits(6.0, 3.0, climb_max=2.0, descent_max=1.5)


@lru_cache(maxsize=1)
def world2d() -> tuple[ObstacleSet, tuple[GoalSpec, GoalSpec], float]:
    obs = (box([10, -10], [14, 10], id="wall").enlarged(1.0),
           box([20, 12], [30, 18], id="blk").enlarged(1.0),
           polytope([[1, 1], [-1, 1], [0, -1]], [15.0, -35.0, 17.0], id="tri").enlarged(1.0))
    w1 = np.array([35.0, 0.0])
    w2 = np.array([5.0, 25.0])
    goals = (GoalSpec(w1, cost_map(w1, obs)), GoalSpec(w2, cost_map(w2, obs)))
    return ObstacleSet(obs), goals, path_distance(w1, w2, obs)


@lru_cache(maxsize=1)
def world3d() -> tuple[ObstacleSet, GoalSpec]:
    obs = (box([10, -10, 0], [14, 10, 12], id="wall").enlarged(1.0),
           box([20, -5, 0], [26, 5, 6], id="low").enlarged(1.0))
    goal = np.array([35.0, 0.0, 5.0])
    return ObstacleSet(obs), GoalSpec(goal, cost_map(goal, obs, floor_z=2.0))


def _unit(angle: float) -> np.ndarray:
    return np.array([math.cos(angle), math.sin(angle)])


def _check(res, inp: StepInput, lim: VehicleLimits) -> None:
    assert res.status in tuple(PlanStatus)
    sp = res.setpoint
    assert np.all(np.isfinite(sp.velocity)) and np.all(np.isfinite(sp.acceleration))
    assert np.linalg.norm(sp.velocity) <= lim.v_max
    assert np.linalg.norm(sp.acceleration) <= lim.a_max
    if inp.dim == 3:
        assert -lim.descent <= sp.velocity[2] <= lim.climb
    n = inp.options.horizon
    assert res.positions.shape == (n + 1, inp.dim)
    assert res.velocities.shape == (n + 1, inp.dim)
    assert res.accelerations.shape == (n, inp.dim)
    for arr in (res.positions, res.velocities, res.accelerations):
        assert np.all(np.isfinite(arr))
    assert np.array_equal(res.positions[0], inp.position)
    if res.status in (PlanStatus.OPTIMAL, PlanStatus.INCUMBENT):
        # From a state outside every obstacle, the plan (and so the flown first segment)
        # never enters one, between samples included.
        if not any_contains(inp.obstacles.polytopes, inp.position):
            assert plan_is_free(inp.obstacles, res.positions)
        assert res.objective is not None and math.isfinite(res.objective)
    # Every resort, the fallbacks included: what it guarantees holds on its plan.
    assert resort_error(res, inp) == "", f"{res.status.value}: {res.note}"


BUDGETS = st.sampled_from([0.0, 0.002, 0.05, 1.0])


@settings(max_examples=examples(100))
@given(x=st.floats(-5, 40), y=st.floats(-20, 25), speed=st.floats(0, 1.6),
       heading=st.floats(-math.pi, math.pi), budget=BUDGETS, final=st.booleans(),
       other=st.booleans())
def test_any_2d_state_gives_a_safe_setpoint(x: float, y: float, speed: float, heading: float,
                                            budget: float, final: bool, other: bool) -> None:
    obs, goals, d12 = world2d()
    p0 = np.array([x, y])
    v0 = speed * LIM2.v_max * _unit(heading)
    others = ()
    if other:  # another UAV passing close by, possibly already too close
        q = p0 + np.array([3.0, -2.0]) + np.outer(np.arange(11.0), [0.0, 1.5])
        others = (OtherPlan("other", q),)
    inp = StepInput(p0, v0, LIM2, goals[:1] if final else goals, obs,
                    route_distance=0.0 if final else d12, final=final, others=others,
                    d_sep=4.0, options=StepOptions(budget_s=budget))
    _check(plan_step(inp), inp, LIM2)


@settings(max_examples=examples(30))
@given(x=st.floats(0, 30), y=st.floats(-12, 12), z=st.floats(0.0, 15.0),
       speed=st.floats(0, 1.3), heading=st.floats(-math.pi, math.pi),
       climb=st.floats(-1, 1), budget=BUDGETS)
def test_any_3d_state_gives_a_safe_setpoint(x: float, y: float, z: float, speed: float,
                                            heading: float, climb: float,
                                            budget: float) -> None:
    obs, goal = world3d()
    p0 = np.array([x, y, z])
    v0 = np.append(speed * LIM3.v_max * _unit(heading), climb * 2.5)
    inp = StepInput(p0, v0, LIM3, (goal,), obs, final=True, floor_z=2.0,
                    options=StepOptions(speed_sides=8, accel_sides=8, altitude_weight=0.05,
                                        altitude_reference=2.0, waypoint_tolerance=1.5,
                                        budget_s=budget))
    res = plan_step(inp)
    _check(res, inp, LIM3)
    if res.status in (PlanStatus.OPTIMAL, PlanStatus.INCUMBENT) and z >= 2.0:
        assert np.all(res.positions[1:, 2] >= 2.0 - 1e-6)  # the floor


def test_a_wall_dead_ahead_at_full_speed() -> None:
    obs, goals, _ = world2d()
    wall = obs.polytopes[0]
    for gap in (0.5, 2.0, 4.0, 8.0):
        p0 = np.array([wall.lo[0] - gap, 0.0])
        inp = StepInput(p0, np.array([LIM2.v_max, 0.0]), LIM2, goals[:1], obs, final=True,
                        options=StepOptions(budget_s=30.0))
        res = plan_step(inp)
        _check(res, inp, LIM2)
        # The plan itself (not the sanitiser, which would clip anything) is within the
        # limits, and it never keeps charging at the wall: braking or turning from the
        # first step on.
        np.testing.assert_allclose(res.setpoint.velocity, res.velocities[1], atol=1e-6)
        assert res.velocities[1][0] <= LIM2.v_max - 0.5 * LIM2.a_max * inp.options.dt
        # Closer than the braking distance (5 m here) to the margin, nothing keeps out:
        # it says so and brakes; farther, the MILP turns away in time.
        assert (res.status is PlanStatus.BRAKE) == (gap < 5.0), res.note


FALLBACK_CEILING = 0.15
"""Of random states (at most the speed limit, anywhere around the obstacles, a peer
close by or not), the share that may need the corridor or the brake when the solve
is not cut short. Measured: about 2 % (1 of 60 with two seeds); a MILP without its
obstacle avoidance needs a fallback for most of them."""

SHARE_STATES = 30


@settings(max_examples=examples(2), phases=(Phase.explicit, Phase.reuse, Phase.generate))
@given(seed=st.integers(0, 2**32 - 1))  # a seed has nothing to shrink
def test_fallbacks_stay_the_exception(seed: int) -> None:
    """The MILP answers for all but a few states: the fallback is not doing its job."""
    obs, goals, d12 = world2d()
    rng = np.random.default_rng(seed)
    fallbacks = []
    for _ in range(SHARE_STATES):
        p0 = np.array([rng.uniform(-5, 40), rng.uniform(-20, 25)])
        v0 = rng.uniform(0.0, 1.0) * LIM2.v_max * _unit(rng.uniform(-math.pi, math.pi))
        final = bool(rng.random() < 0.5)
        others = ()
        if rng.random() < 0.5:
            q = p0 + np.array([3.0, -2.0]) + np.outer(np.arange(11.0), [0.0, 1.5])
            others = (OtherPlan("other", q),)
        # A loose gap: HiGHS stops at its first good plan, so no solve is cut short by
        # its (unreachable) budget and the count does not depend on the machine.
        inp = StepInput(p0, v0, LIM2, goals[:1] if final else goals, obs,
                        route_distance=0.0 if final else d12, final=final, others=others,
                        d_sep=4.0, options=StepOptions(mip_rel_gap=0.5, budget_s=30.0))
        res = plan_step(inp)
        _check(res, inp, LIM2)
        if res.status in (PlanStatus.CORRIDOR, PlanStatus.BRAKE):
            fallbacks.append(f"{p0.round(2).tolist()} v={v0.round(2).tolist()}: {res.note}")
    share = len(fallbacks) / SHARE_STATES
    assert share <= FALLBACK_CEILING, "\n".join(fallbacks)
