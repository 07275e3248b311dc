"""Receding-horizon and fixed-horizon MILP trajectory planning (formulation.md §3, paper §4).

The public step::

    from planner.horizon import StepInput, plan_step
    result = plan_step(step_input, clock=time.monotonic)   # clock optional
    fly(result.setpoint.velocity)
    next_input = ...(warm=result.warm_start(step_input.obstacles.keys))

All inputs and outputs are plain dataclasses with ``to_dict`` / ``from_dict``.
"""


from planner.horizon.fixed import (
    FixedResult,
    FixedRoute,
    FixedStatus,
    fixed_horizon_length,
    plan_fixed_horizon,
)
from planner.horizon.step import plan_step
from planner.horizon.types import (
    Binaries,
    CostMapData,
    GoalSpec,
    MilpSize,
    ObstacleSet,
    OtherPlan,
    PlanStatus,
    Setpoint,
    StepInput,
    StepInputError,
    StepOptions,
    StepResult,
    Timings,
    VehicleLimits,
    WarmStart,
)

__all__ = [
    "Binaries",
    "CostMapData",
    "FixedResult",
    "FixedRoute",
    "FixedStatus",
    "GoalSpec",
    "MilpSize",
    "ObstacleSet",
    "OtherPlan",
    "PlanStatus",
    "Setpoint",
    "StepInput",
    "StepInputError",
    "StepOptions",
    "StepResult",
    "Timings",
    "VehicleLimits",
    "WarmStart",
    "fixed_horizon_length",
    "plan_fixed_horizon",
    "plan_step",
]
