"""Input and output of the task assignment (formulation.md §2), as plain data.

The assignment works on travel distances only: whoever builds the visibility
graph hands over the shortest-path distances between starts and waypoints.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from enum import StrEnum

import numpy as np

#: Relative tolerance for the symmetry check of `waypoint_to_waypoint`.
_SYMMETRY_RTOL = 1e-9


class AssignmentMethod(StrEnum):
    """How the waypoints are assigned (formulation.md §2)."""

    AUTO = "auto"
    """Enumeration up to ``AUTO_ENUMERATION_MAX`` waypoints, else the scalable method."""
    ENUMERATION = "enumeration"
    """Held-Karp columns + set-partitioning MILP: exact."""
    ILS = "ils"
    """The scalable method: iterated local search with a Lagrangian lower bound. Scenario
    files and the command line call it ``scalable`` (accepted here too)."""

    @classmethod
    def _missing_(cls, value: object) -> AssignmentMethod | None:
        return cls.ILS if value == "scalable" else None


class AssignmentStatus(StrEnum):
    OPTIMAL = "optimal"
    """The gap is closed."""
    FEASIBLE = "feasible"
    """A valid assignment, gap > 0."""


class AssignmentInputError(ValueError):
    """An assignment problem whose data is malformed (shape, sign, NaN ...)."""


class InfeasibleError(RuntimeError):
    """No assignment visits every waypoint within the limits (reachability, endurance)."""


@dataclass(frozen=True, eq=False)
class AssignmentProblem:
    """Distances and fleet data for one assignment.

    Distances are in metres, speeds in m/s, times in s. `inf` marks an
    unreachable pair. Flight time of UAV `p` over a distance is `D / speeds[p]`.
    Arrays are copied and made read-only; validation errors name the field.
    (Compared by identity: the fields are arrays.)
    """

    #: (n_uav, n_wp) shortest-path distance [m] from UAV p's start to waypoint i.
    start_to_waypoint: np.ndarray
    #: (n_wp, n_wp) symmetric shortest-path distances [m] between waypoints.
    waypoint_to_waypoint: np.ndarray
    #: (n_uav,) maximum speed v_max [m/s] of each UAV; heterogeneous allowed.
    speeds: np.ndarray
    #: (n_wp, n_uav) distance [m] from waypoint i back to UAV p's start; only used
    #: when `return_to_start`. None means the transpose of `start_to_waypoint`.
    waypoint_to_start: np.ndarray | None = None
    #: Weight α of the summed flight time in the objective (formulation.md §2, eq. 8
    #: objective: t_max + α / N_V Σ c_j b_j). 0 = pure makespan.
    alpha: float = 0.0
    #: Each UAV flies back to its start after its last waypoint.
    return_to_start: bool = False
    #: (n_uav,) maximum flight time [s] per UAV (inf = no limit); None = no limits.
    endurance: np.ndarray | None = None
    #: Names for reporting; empty = "0", "1", ...
    uav_ids: tuple[str, ...] = ()
    waypoint_ids: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        s2w = _as_float_array("start_to_waypoint", self.start_to_waypoint, ndim=2)
        n_uav, n_wp = s2w.shape
        if n_uav == 0:
            raise AssignmentInputError("start_to_waypoint: needs at least one UAV (row)")
        w2w = _as_float_array("waypoint_to_waypoint", self.waypoint_to_waypoint, ndim=2)
        if w2w.shape != (n_wp, n_wp):
            raise AssignmentInputError(
                f"waypoint_to_waypoint: shape must be ({n_wp}, {n_wp}), got {w2w.shape}"
            )
        finite = np.isfinite(w2w) & np.isfinite(w2w.T)
        scale = max(1.0, float(np.max(np.abs(w2w[finite]), initial=0.0)))
        if np.any(np.isfinite(w2w) != np.isfinite(w2w.T)) or np.any(
            np.abs(w2w[finite] - w2w.T[finite]) > _SYMMETRY_RTOL * scale
        ):
            raise AssignmentInputError("waypoint_to_waypoint: must be symmetric")
        w2w = np.where(finite, 0.5 * (w2w + w2w.T), np.inf)
        np.fill_diagonal(w2w, 0.0)
        if self.waypoint_to_start is None:
            w2s = s2w.T.copy()
        else:
            w2s = _as_float_array("waypoint_to_start", self.waypoint_to_start, ndim=2)
            if w2s.shape != (n_wp, n_uav):
                raise AssignmentInputError(
                    f"waypoint_to_start: shape must be ({n_wp}, {n_uav}), got {w2s.shape}"
                )
        speeds = _as_float_array("speeds", self.speeds, ndim=1)
        if speeds.shape != (n_uav,):
            raise AssignmentInputError(f"speeds: shape must be ({n_uav},), got {speeds.shape}")
        if not np.all(np.isfinite(speeds)) or np.any(speeds <= 0):
            raise AssignmentInputError(f"speeds: must be finite and > 0, got {speeds.tolist()}")
        alpha = float(self.alpha)
        if not np.isfinite(alpha) or alpha < 0:
            raise AssignmentInputError(f"alpha: must be finite and >= 0, got {self.alpha}")
        if self.endurance is None:
            endurance = np.full(n_uav, np.inf)
        else:
            endurance = _as_float_array("endurance", self.endurance, ndim=1)
            if endurance.shape != (n_uav,):
                raise AssignmentInputError(
                    f"endurance: shape must be ({n_uav},), got {endurance.shape}"
                )
            if np.any(endurance <= 0):
                raise AssignmentInputError(
                    f"endurance: must be > 0 (inf = no limit), got {endurance.tolist()}"
                )
        uav_ids = tuple(self.uav_ids) or tuple(str(p) for p in range(n_uav))
        wp_ids = tuple(self.waypoint_ids) or tuple(str(i) for i in range(n_wp))
        if len(uav_ids) != n_uav:
            raise AssignmentInputError(f"uav_ids: needs {n_uav} names, got {len(uav_ids)}")
        if len(wp_ids) != n_wp:
            raise AssignmentInputError(f"waypoint_ids: needs {n_wp} names, got {len(wp_ids)}")
        for name, arr in (
            ("start_to_waypoint", s2w),
            ("waypoint_to_waypoint", w2w),
            ("waypoint_to_start", w2s),
            ("speeds", speeds),
            ("endurance", endurance),
        ):
            arr.setflags(write=False)
            object.__setattr__(self, name, arr)
        object.__setattr__(self, "alpha", alpha)
        object.__setattr__(self, "return_to_start", bool(self.return_to_start))
        object.__setattr__(self, "uav_ids", uav_ids)
        object.__setattr__(self, "waypoint_ids", wp_ids)

    @property
    def n_uav(self) -> int:
        return int(self.start_to_waypoint.shape[0])

    @property
    def n_wp(self) -> int:
        return int(self.start_to_waypoint.shape[1])

    @property
    def home_distance(self) -> np.ndarray:
        """(n_wp, n_uav) distance from waypoint i back to UAV p's start (always set)."""
        return _filled(self.waypoint_to_start)

    @property
    def endurance_limits(self) -> np.ndarray:
        """(n_uav,) maximum flight time [s] per UAV, inf = none (always set)."""
        return _filled(self.endurance)

    @property
    def back_distance(self) -> np.ndarray:
        """(n_wp, n_uav) distance charged after the last waypoint: home or nothing."""
        if self.return_to_start:
            return self.home_distance
        return np.zeros((self.n_wp, self.n_uav))


@dataclass(frozen=True)
class AssignmentResult:
    """An assignment: each UAV's ordered route and its timing.

    `lower_bound` is a proven lower bound on the optimal objective and
    `mip_gap = (objective - lower_bound) / objective` the proven relative gap
    (0 when the assignment is optimal).
    """

    #: Per UAV, the waypoint indices in visiting order (empty = stays home).
    routes: tuple[tuple[int, ...], ...]
    #: Per UAV, the flight time [s] at which each waypoint of its route is reached.
    visit_times: tuple[tuple[float, ...], ...]
    #: Per UAV, its flight time [s] (including the flight home if return_to_start).
    route_times: tuple[float, ...]
    #: max(route_times) [s].
    makespan: float
    #: sum(route_times) [s].
    total_time: float
    #: makespan + alpha / n_uav * total_time [s] (formulation.md §2).
    objective: float
    #: Proven lower bound on the optimal objective [s].
    lower_bound: float
    #: Proven relative optimality gap, (objective - lower_bound) / objective.
    mip_gap: float
    #: The method that ran: ENUMERATION or ILS (never AUTO).
    method: AssignmentMethod
    status: AssignmentStatus
    #: Where `lower_bound` comes from: "milp", "lagrangian", "waypoint", "trivial".
    bound_source: str
    #: Number of set-partitioning columns given to HiGHS (0 if none).
    n_columns: int
    #: HiGHS's own reported run time [s], summed over its solves (0 if HiGHS was
    #: not used). Column generation and heuristics are not included: measure wall
    #: time around `solve_assignment` for the full cost.
    milp_time_s: float
    #: Local-search iterations run by the scalable method (0 for enumeration).
    iterations: int = 0
    uav_ids: tuple[str, ...] = field(default=())
    waypoint_ids: tuple[str, ...] = field(default=())

    def named_routes(self) -> dict[str, list[str]]:
        """UAV id -> ordered waypoint ids."""
        return {
            self.uav_ids[p]: [self.waypoint_ids[i] for i in route]
            for p, route in enumerate(self.routes)
        }

    def as_dict(self) -> dict[str, object]:
        """Plain-JSON form: per UAV id its ordered visits and flight time, and the proof."""
        return {
            "method": self.method,
            "status": self.status,
            "objective_s": self.objective,
            "makespan_s": self.makespan,
            "total_time_s": self.total_time,
            "lower_bound_s": self.lower_bound,
            "mip_gap": self.mip_gap,
            "bound_source": self.bound_source,
            "n_columns": self.n_columns,
            "milp_time_s": self.milp_time_s,
            "iterations": self.iterations,
            "routes": {
                self.uav_ids[p]: {
                    "waypoints": [self.waypoint_ids[i] for i in route],
                    "visit_times_s": list(self.visit_times[p]),
                    "flight_time_s": self.route_times[p],
                }
                for p, route in enumerate(self.routes)
            },
        }


def metric_closure(problem: AssignmentProblem) -> AssignmentProblem:
    """The same problem with every leg replaced by the shortest path through waypoints.

    No route is longer on the closure than on the original, so any lower bound
    computed on the closure holds for the original (and the closure obeys the
    triangle inequality, which the bounds need).
    """
    if problem.n_wp == 0:
        return problem
    w = np.array(problem.waypoint_to_waypoint)
    for k in range(w.shape[0]):
        w = np.minimum(w, w[:, k, None] + w[None, k, :])
    s2w = np.min(problem.start_to_waypoint[:, :, None] + w[None, :, :], axis=1)
    w2s = np.min(w[:, :, None] + problem.home_distance[None, :, :], axis=1)
    return AssignmentProblem(
        start_to_waypoint=s2w,
        waypoint_to_waypoint=w,
        speeds=problem.speeds,
        waypoint_to_start=w2s,
        alpha=problem.alpha,
        return_to_start=problem.return_to_start,
        endurance=problem.endurance_limits,
        uav_ids=problem.uav_ids,
        waypoint_ids=problem.waypoint_ids,
    )


def euclidean_problem(
    starts: np.ndarray | Sequence[Sequence[float]],
    waypoints: np.ndarray | Sequence[Sequence[float]],
    speeds: np.ndarray | Sequence[float] | float,
    **options: object,
) -> AssignmentProblem:
    """An `AssignmentProblem` with straight-line distances (no obstacles).

    `starts` is (n_uav, d), `waypoints` (n_wp, d); `speeds` a scalar or (n_uav,).
    Other keyword arguments go to `AssignmentProblem`.
    """
    s = np.asarray(starts, dtype=float)
    w = np.asarray(waypoints, dtype=float)
    if s.ndim != 2 or w.ndim != 2 or (w.shape[0] > 0 and s.shape[1] != w.shape[1]):
        raise AssignmentInputError(
            f"starts {s.shape} and waypoints {w.shape}: must be (n, d) with the same d"
        )
    if w.shape[0] == 0:
        w = w.reshape(0, s.shape[1])
    s2w = np.linalg.norm(s[:, None, :] - w[None, :, :], axis=2)
    w2w = np.linalg.norm(w[:, None, :] - w[None, :, :], axis=2)
    v = np.broadcast_to(np.asarray(speeds, dtype=float), (s.shape[0],)).copy()
    return AssignmentProblem(
        start_to_waypoint=s2w,
        waypoint_to_waypoint=w2w,
        speeds=v,
        **options,  # type: ignore[arg-type]
    )


def _filled(value: np.ndarray | None) -> np.ndarray:
    if value is None:  # never after AssignmentProblem.__post_init__
        raise AssignmentInputError("problem field was not normalised")
    return value


def _as_float_array(name: str, value: object, *, ndim: int) -> np.ndarray:
    try:
        arr = np.array(value, dtype=float)
    except (TypeError, ValueError) as exc:
        raise AssignmentInputError(f"{name}: not a numeric array ({exc})") from None
    if arr.ndim != ndim:
        raise AssignmentInputError(f"{name}: must have {ndim} dimension(s), got {arr.ndim}")
    if np.any(np.isnan(arr)):
        raise AssignmentInputError(f"{name}: contains NaN")
    if np.any(arr < 0):
        raise AssignmentInputError(f"{name}: must be >= 0")
    return arr
