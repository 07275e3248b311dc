"""The fixed-horizon planner (paper §4.4): one MILP over a whole route, minimum arrival time.

It is the optimal reference the receding horizon is measured against, not a
planner to fly with: its size grows with the route, and it sees every obstacle.
Same model pieces as the step (:mod:`planner.horizon.model`): the double
integrator, inscribed speed and acceleration polytopes, obstacle avoidance with
inter-sample binaries and a tight ``M`` per face over the reachable boxes, the
floor, smoothing and the altitude weight. Instead of cost points it has one
binary ``g_jk`` per waypoint ``j`` and step ``k``:

- ``Σ_k g_jk = 1`` (every waypoint reached once), in route order:
  ``Σ_k k g_{j+1,k} >= Σ_k k g_jk + 1``;
- ``|p_k - w_j|_∞ <= ε + M (1 - g_jk)``;
- at the last waypoint the vehicle stays within ``ε`` once there and is at rest at
  step ``N`` (as the step's final-waypoint form);
- objective: the arrival time ``Σ_k k Δt g_Wk`` plus ``ρ Σ|a|₁`` and ``α Σ (z_k - z_ref)``.

``ε`` is the step's planning tolerance (``StepOptions.planning_tolerance``: the
waypoint tolerance less the margin kept for tracking errors), as in the step model.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from enum import StrEnum
from typing import Any

import numpy as np
from numpy.typing import NDArray

from planner.geometry import EPS
from planner.highs import run_highs
from planner.horizon.keep_in import KeepIn, add_keep_in_rows
from planner.horizon.model import add_motion
from planner.horizon.reach import big_m_to, reach_boxes, steps_near
from planner.horizon.separation import SepColumns, SlotBoxes, obstacle_batch, separation
from planner.horizon.sparse import INF, SparseBuilder, full
from planner.horizon.types import (
    MilpSize,
    ObstacleSet,
    StepInputError,
    StepOptions,
    VehicleLimits,
    dec_float,
    dec_opt_float,
    decode_array,
    enc_float,
    encode_array,
)

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]


@dataclass(frozen=True, eq=False)
class FixedRoute:
    """One UAV, its start state and its ordered waypoints."""

    position: FloatArray
    velocity: FloatArray
    waypoints: FloatArray
    """(W, d), in visiting order."""
    limits: VehicleLimits
    obstacles: ObstacleSet
    floor_z: float | None = None
    options: StepOptions = field(default_factory=StepOptions)
    """dt, sides, ε, ρ, α, z_ref, gap and seed are used; ``horizon`` is not."""
    keep_in: KeepIn | None = None
    """Every sample inside it (hard: the start must be inside)."""

    def __post_init__(self) -> None:
        for name, nd in (("position", 1), ("velocity", 1), ("waypoints", 2)):
            arr = np.array(getattr(self, name), dtype=np.float64)
            if arr.ndim != nd or not np.all(np.isfinite(arr)):
                raise StepInputError(f"{name}: must be a finite {nd}-D array")
            object.__setattr__(self, name, arr)
        d = self.position.shape[0]
        if self.velocity.shape != (d,) or self.waypoints.shape[1:] != (d,):
            raise StepInputError("position, velocity and waypoints differ in dimension")
        if self.waypoints.shape[0] < 1:
            raise StepInputError("waypoints: at least one")
        if not isinstance(self.obstacles, ObstacleSet):
            object.__setattr__(self, "obstacles", ObstacleSet.of(self.obstacles))

    def to_dict(self) -> dict[str, Any]:
        return {"position": encode_array(self.position), "velocity": encode_array(self.velocity),
                "waypoints": encode_array(self.waypoints), "limits": self.limits.to_dict(),
                "obstacles": self.obstacles.to_dict(), "floor_z": enc_float(self.floor_z),
                "options": self.options.to_dict(),
                "keep_in": None if self.keep_in is None else self.keep_in.to_dict()}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> FixedRoute:
        return cls(decode_array(d["position"]), decode_array(d["velocity"]),
                   decode_array(d["waypoints"]), VehicleLimits.from_dict(d["limits"]),
                   ObstacleSet.from_dict(d["obstacles"]), dec_opt_float(d["floor_z"]),
                   StepOptions.from_dict(d["options"]),
                   None if d.get("keep_in") is None else KeepIn.from_dict(d["keep_in"]))


class FixedStatus(StrEnum):
    """How the fixed-horizon solve ended."""

    OPTIMAL = "optimal"
    INCUMBENT = "incumbent"
    """Stopped by the time limit with a solution."""
    INFEASIBLE = "infeasible"
    NO_SOLUTION = "no_solution"
    """Stopped without a solution and without a proof (see ``mip_status``)."""


@dataclass(frozen=True, eq=False)
class FixedResult:
    """The fixed-horizon optimum (or the best incumbent by the time limit)."""

    status: FixedStatus
    arrival_time: float | None
    """When the last waypoint is reached [s] (None without a solution)."""
    reach_steps: IntArray
    """Step at which each waypoint is reached (-1 without a solution)."""
    positions: FloatArray
    velocities: FloatArray
    accelerations: FloatArray
    dt: float
    horizon: int
    mip_gap: float | None
    objective: float | None
    nodes: int
    run_time: float
    """HiGHS's own run time [s]."""
    size: MilpSize
    mip_status: str = ""
    """HiGHS's model status text ('' when HiGHS was not run)."""

    @property
    def solved(self) -> bool:
        return self.arrival_time is not None

    def to_dict(self) -> dict[str, Any]:
        return {"status": self.status.value, "arrival_time": enc_float(self.arrival_time),
                "reach_steps": encode_array(self.reach_steps),
                "positions": encode_array(self.positions),
                "velocities": encode_array(self.velocities),
                "accelerations": encode_array(self.accelerations), "dt": self.dt,
                "horizon": self.horizon, "mip_gap": enc_float(self.mip_gap),
                "objective": enc_float(self.objective), "nodes": self.nodes,
                "run_time": self.run_time, "size": self.size.to_dict(),
                "mip_status": self.mip_status}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> FixedResult:
        return cls(FixedStatus(d["status"]), dec_opt_float(d["arrival_time"]),
                   decode_array(d["reach_steps"]), decode_array(d["positions"]),
                   decode_array(d["velocities"]), decode_array(d["accelerations"]),
                   dec_float(d["dt"]), int(d["horizon"]), dec_opt_float(d["mip_gap"]),
                   dec_opt_float(d["objective"]), int(d["nodes"]), dec_float(d["run_time"]),
                   MilpSize.from_dict(d["size"]), str(d.get("mip_status", "")))


def fixed_horizon_length(route: FixedRoute, path_length: float, slack: float = 1.3) -> int:
    """Steps enough for the route: ``slack`` times the time to fly ``path_length`` (the
    shortest path through the waypoints, e.g. from visibility distances) plus accelerating
    and braking, plus two steps."""
    lim = route.limits
    t = path_length / lim.v_max + lim.v_max / lim.a_max
    return math.ceil(slack * t / route.options.dt) + 2


def plan_fixed_horizon(route: FixedRoute, horizon: int, *, time_limit_s: float = 60.0
                       ) -> FixedResult:
    """Solve the route's fixed-horizon MILP with ``horizon`` steps (see the module doc)."""
    o = route.options
    n = int(horizon)
    if n < 1:
        raise StepInputError("horizon: must be >= 1")
    h = o.dt
    d = route.position.shape[0]
    lim = route.limits
    p0 = route.position
    v0 = route.velocity
    wps = route.waypoints
    n_w = wps.shape[0]
    # The receding-horizon step's own reach tolerance (ε less the tracking margin), so
    # that the reference is held to the same waypoints as the plans it is compared with.
    eps = o.planning_tolerance(lim.a_max)
    floor = route.floor_z if d == 3 else None
    empty = np.zeros((n + 1, d))
    reach = reach_boxes(p0, v0, lim, h, n, floor if floor is not None and p0[2] >= floor
                        else None)

    def failed(status: FixedStatus) -> FixedResult:
        return FixedResult(status, None, -np.ones(n_w, dtype=np.int64), empty, empty,
                           np.zeros((n, d)), h, n, None, None, 0, 0.0, MilpSize())

    if reach.empty:
        return failed(FixedStatus.INFEASIBLE)
    B = SparseBuilder()
    P, V, Acc, _ = add_motion(B, p0, v0, lim, reach, n, h, o.speed_sides, o.accel_sides,
                              o.smoothing)
    if d == 3 and o.altitude_weight > 0.0:
        B.add_cost(P[1:, 2], np.full(n, o.altitude_weight))
        B.offset -= o.altitude_weight * n * o.altitude_reference
    if floor is not None and p0[2] < floor - EPS:
        return failed(FixedStatus.INFEASIBLE)
    if route.keep_in is not None:
        if route.keep_in.violation(p0) > EPS:
            return failed(FixedStatus.INFEASIBLE)
        add_keep_in_rows(B, P, p0, reach.p_lo, reach.p_hi, route.keep_in, 0.0)

    # Reach binaries g[j, k], k = 1..N (columns -1 where w_j is out of reach at step k).
    ks = np.arange(1, n + 1)
    g = -np.ones((n_w, n + 1), dtype=np.int64)
    for j in range(n_w):
        ok = steps_near(reach, wps[j], eps)[1:]
        kk = ks[ok]
        if kk.size == 0:
            return failed(FixedStatus.INFEASIBLE)
        cost = kk * h if j == n_w - 1 else 0.0
        g[j, kk] = B.add_cols(kk.size, 0.0, 1.0, cost=cost, integer=True)
    for j in range(n_w):
        kk = np.flatnonzero(g[j] >= 0)
        B.add_rows(g[j, kk][None, :], 1.0, 1.0, 1.0)
        M = big_m_to(reach, wps[j], eps)
        if j < n_w - 1:
            kr = np.repeat(kk, d)
            ir = np.tile(np.arange(d), kk.size)
            m = M[kr, ir]
            c = np.column_stack([P[kr, ir], g[j, kr]])
            B.add_rows(c, np.column_stack([np.ones_like(m), m]), -INF, wps[j][ir] + eps + m)
            B.add_rows(c, np.column_stack([-np.ones_like(m), m]), -INF, -wps[j][ir] + eps + m)
            k1 = np.flatnonzero(g[j + 1] >= 0)
            cols = np.concatenate([g[j + 1, k1], g[j, kk]])[None, :]
            vals = np.concatenate([k1.astype(float), -kk.astype(float)])[None, :]
            B.add_rows(cols, vals, 1.0, INF)
        else:
            # Stay within ε once there, and be at rest at N.
            jj = np.arange(int(kk[0]), n + 1)
            jr = np.repeat(jj, d)
            ir = np.tile(np.arange(d), jj.size)
            m = M[jr, ir]
            upto = np.where(kk[None, :] <= jr[:, None], g[j, kk][None, :], -1)
            c = np.column_stack([P[jr, ir], upto])
            vals = np.column_stack([np.ones_like(m), np.repeat(m[:, None], kk.size, axis=1)])
            B.add_rows(c, vals, -INF, wps[j][ir] + eps + m)
            vals[:, 0] = -1.0
            B.add_rows(c, vals, -INF, -wps[j][ir] + eps + m)
            B.add_rows(V[n][:, None], 1.0, 0.0, 0.0)

    obs = route.obstacles
    if len(obs):
        boxes = SlotBoxes.of_segments(reach, n)
        batch = obstacle_batch(obs, p0, boxes, o.prune, np.ones(len(obs), dtype=bool))
        if bool(np.any(batch.rec)):
            return failed(FixedStatus.INFEASIBLE)
        _, reason = separation(B, [batch], boxes,
                               SepColumns(P=P, X=full((d,), -1, np.int64), p0=p0),
                               margin=o.numeric_margin, prune=o.prune,
                               recovery_weight=o.recovery_weight)
        if reason:
            return failed(FixedStatus.INFEASIBLE)
    milp = B.assemble()
    size = MilpSize(milp.n_cols, int(milp.integer.sum()), milp.n_rows, int(milp.matrix.nnz))
    run = run_highs(milp, time_limit_s=time_limit_s, mip_rel_gap=o.mip_rel_gap, seed=o.seed)
    if run.x is None:
        status = FixedStatus.INFEASIBLE if run.infeasible else FixedStatus.NO_SOLUTION
        res = failed(status)
        return FixedResult(res.status, None, res.reach_steps, empty, empty, np.zeros((n, d)),
                           h, n, None, None, run.nodes, run.run_time_s, size, run.highs_status)
    x = run.x
    pos = np.vstack([p0, x[P[1:]]])
    vel = np.vstack([v0, x[V[1:]]])
    acc = x[Acc]
    steps = -np.ones(n_w, dtype=np.int64)
    for j in range(n_w):
        kk = np.flatnonzero(g[j] >= 0)
        steps[j] = int(kk[np.argmax(x[g[j, kk]])])
    return FixedResult(
        FixedStatus.OPTIMAL if run.optimal else FixedStatus.INCUMBENT, float(steps[-1] * h),
        steps, pos, vel, acc, h, n, run.gap, run.objective, run.nodes, run.run_time_s, size,
        run.highs_status,
    )
