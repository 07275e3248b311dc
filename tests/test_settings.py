"""One name and one default per setting (declared once, validated once, unknown keys
refused); one HiGHS wrapper; statuses and methods as enums."""

from __future__ import annotations

import copy
import dataclasses
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import scipy.sparse as sp

from planner.assignment import (
    AssignmentInputError,
    AssignmentMethod,
    AssignmentStatus,
    euclidean_problem,
    solve_assignment,
)
from planner.highs import Assembled, MilpStatus, run_highs, solve_milp
from planner.horizon import FixedStatus, StepInput, StepInputError, StepOptions
from planner.navigator import NavigatorSettings
from planner.scenario import STEP_KEYS, PlanningSettings, ScenarioError, scenario_from_dict
from planner.settings import spec_of
from replay.replayer import recorded_solves
from replay.solve_log import upgrade_input
from tests.test_horizon_types import _input
from tests.test_scenario import base_2d, base_3d

DATA = Path(__file__).resolve().parent / "data"


def _with_planning(base: dict[str, Any], **planning: Any) -> dict[str, Any]:
    d = copy.deepcopy(base)
    d["planning"] = planning
    return d


def test_every_setting_is_declared_with_unit_and_range() -> None:
    for f in dataclasses.fields(StepOptions):
        assert spec_of(StepOptions, f.name) is not None, f.name
    for name in ("execution_horizon", "max_steps", "altitude_reference"):
        assert spec_of(PlanningSettings, name) is not None, name
    assert spec_of(StepOptions, "budget_s").unit == "s"  # type: ignore[union-attr]
    # Every file key names a declared step setting, each once.
    assert set(STEP_KEYS.values()) <= {f.name for f in dataclasses.fields(StepOptions)}
    assert len(set(STEP_KEYS.values())) == len(STEP_KEYS)


def test_one_default_per_setting() -> None:
    assert PlanningSettings().step == StepOptions()
    s = scenario_from_dict(base_2d())
    assert s.planning.step == StepOptions()
    assert s.planning.budget_s == StepOptions().budget_s == 0.5
    assert NavigatorSettings.of_scenario(s, "a").options.budget_s == 0.5
    assert NavigatorSettings.of_scenario(s, "a", budget_s=7.0).options.budget_s == 7.0
    # With a shorter step the default budget is capped at dt.
    short = scenario_from_dict(_with_planning(base_2d(), dt=0.25))
    assert short.planning.budget_s == 0.25


def test_the_file_key_budget_is_the_step_setting_budget_s() -> None:
    s = scenario_from_dict(_with_planning(base_2d(), budget=0.3, speed_sides=8))
    assert s.planning.step.budget_s == 0.3
    assert StepOptions.from_scenario(s).budget_s == 0.3
    assert StepOptions.from_scenario(s).speed_sides == 8
    with pytest.raises(ScenarioError, match=r"^planning\.budget_s: unknown field$"):
        scenario_from_dict(_with_planning(base_2d(), budget_s=0.3))


@pytest.mark.parametrize(("planning", "message"), [
    ({"budget": 0}, "planning.budget: must be > 0, got 0"),
    ({"budget": 0.8, "dt": 0.5}, "planning.budget: must be <= dt (0.5 s), got 0.8"),
    ({"accel_sides": 2}, "planning.accel_sides: must be >= 4, got 2"),
    ({"waypoint_tolerance": 0}, "planning.waypoint_tolerance: must be > 0, got 0"),
    ({"smoothing": -1}, "planning.smoothing: must be >= 0, got -1"),
    ({"max_steps": 0}, "planning.max_steps: must be >= 1, got 0"),
    ({"execution_horizon": 0}, "planning.execution_horizon: must be >= 1, got 0"),
])
def test_ranges_come_from_the_declaration(planning: dict[str, Any], message: str) -> None:
    with pytest.raises(ScenarioError) as err:
        scenario_from_dict(_with_planning(base_2d(), **planning))
    assert str(err.value) == message


def test_3d_sides_must_be_even() -> None:
    with pytest.raises(ScenarioError, match=r"^planning\.speed_sides: must be even in 3D, got 5$"):
        scenario_from_dict(_with_planning(base_3d(), speed_sides=5))
    assert scenario_from_dict(_with_planning(base_2d(), speed_sides=5)).planning.step \
        .speed_sides == 5


@pytest.mark.parametrize(("kw", "message"), [
    ({"speed_sides": 3}, "options.speed_sides: must be >= 4, got 3"),
    ({"horizon": 2.5}, "options.horizon: must be an integer, got 2.5"),
    ({"dt": True}, "options.dt: must be a number, got True"),
    ({"budget_s": float("nan")}, "options.budget_s: must be finite, got nan"),
    ({"budget_s": -0.1}, "options.budget_s: must be >= 0, got -0.1"),
    ({"prune": 1}, "options.prune: must be true or false, got 1"),
    ({"waypoint_margin": 1.0}, "options.waypoint_margin: must be < waypoint_tolerance (1), "
                               "got 1"),
])
def test_step_options_are_validated_when_built(kw: dict[str, Any], message: str) -> None:
    with pytest.raises(StepInputError) as err:
        StepOptions(**kw)
    assert str(err.value) == message


def test_unknown_keys_are_refused() -> None:
    d = StepOptions().to_dict()
    assert StepOptions.from_dict(d) == StepOptions()
    with pytest.raises(StepInputError, match=r"^options\.budget: unknown setting$"):
        StepOptions.from_dict({**d, "budget": 0.5})
    inp = _input()
    assert set(inp.to_dict()) == set(StepInput.from_dict(inp.to_dict()).to_dict())
    with pytest.raises(StepInputError, match=r"^budget: unknown field of a step input$"):
        StepInput.from_dict({**inp.to_dict(), "budget": 0.5})


def test_format_1_recordings_are_read_with_their_budget() -> None:
    old = {"options": {"dt": 1.0}, "budget": 0.25, "final": False}
    assert upgrade_input(old) == {"options": {"dt": 1.0, "budget_s": 0.25}, "final": False}
    assert upgrade_input(upgrade_input(old)) == upgrade_input(old)
    first = next(iter(recorded_solves(DATA / "paper-2d.mcap")))  # written as format 1
    assert first.inp.options.budget_s == 30.0
    assert first.inp.options.dt == 1.0


def _tiny_milp() -> Assembled:
    # min -x - y  s.t.  x + y <= 1.5,  x, y in {0, 1}  (optimum -1)
    return Assembled(cost=np.array([-1.0, -1.0]), col_lo=np.zeros(2), col_hi=np.ones(2),
                     integer=np.array([True, True]), offset=0.0,
                     matrix=sp.csc_matrix(np.array([[1.0, 1.0]])), row_lo=np.array([-np.inf]),
                     row_hi=np.array([1.5]))


def test_one_highs_wrapper_for_both_callers() -> None:
    m = _tiny_milp()
    a = solve_milp(m.cost, m.matrix, m.row_lo, m.row_hi, m.col_lo, m.col_hi, m.integer,
                   seed=0, time_limit_s=10.0)
    b = run_highs(m, time_limit_s=10.0, mip_rel_gap=0.0, seed=0)
    for run in (a, b):
        assert run.status is MilpStatus.OPTIMAL and run.optimal and not run.infeasible
        assert run.objective == pytest.approx(-1.0) and run.highs_status == "Optimal"
        assert run.x is not None and run.x.sum() == pytest.approx(1.0)
    bad = dataclasses.replace(m, row_lo=np.array([3.0]), row_hi=np.array([np.inf]))
    c = run_highs(bad, time_limit_s=10.0, mip_rel_gap=0.0, seed=0)
    assert c.status is MilpStatus.INFEASIBLE and c.infeasible and c.x is None


def test_statuses_and_methods_are_enums_with_their_serialised_values() -> None:
    pr = euclidean_problem([[0.0, 0.0], [0.0, 10.0]], [[5.0, 0.0], [5.0, 10.0], [9.0, 5.0]],
                           2.0)
    exact = solve_assignment(pr, method="enumeration")
    assert exact.method is AssignmentMethod.ENUMERATION
    assert exact.status is AssignmentStatus.OPTIMAL
    # The scalable method is "scalable" in files and on the command line, "ils" in results.
    scalable = solve_assignment(pr, method="scalable", iterations=20)
    assert scalable.method is AssignmentMethod.ILS and scalable.method.value == "ils"
    assert isinstance(scalable.status, AssignmentStatus)
    with pytest.raises(AssignmentInputError, match="method: must be one of auto, enumeration, "
                                                   "ils, got 'fast'"):
        solve_assignment(pr, method="fast")
    s = scenario_from_dict({**base_2d(), "assignment": {"method": "scalable"}})
    assert s.assignment.method is AssignmentMethod.ILS
    assert {m.value for m in FixedStatus} == {"optimal", "incumbent", "infeasible",
                                              "no_solution"}
