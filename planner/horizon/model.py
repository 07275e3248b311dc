"""The receding-horizon MILP of formulation.md §3, built as sparse matrices.

Variables (``k`` the step, ``d`` the dimension, ``N`` the horizon):

- ``p_k, v_k`` for ``k = 1..N`` and ``a_k`` for ``k = 0..N-1`` (``p_0, v_0`` are data);
- ``s_k >= |a_k|`` componentwise (the smoothing term ``ρ Σ|a|₁``);
- ``l_line``, the length of the terminal line ``p_N -> x_opt`` (polygonal norm);
- binaries ``g_k`` (w1 reached at step ``k``, eqs. 19-20), ``h_k`` (w2 reached at step
  ``k``), ``λ_i`` (cost point, eqs. 14-16) and ``β`` (one per usable face of each
  obstacle on each segment, and per piece of the line-of-sight test, and per face of
  each other UAV's separation box);
- recovery slacks ``σ >= 0`` only for what the vehicle is already inside of at ``p_0``.

Constraints, with the equation each implements:

- double integrator, corrected eq. 9: ``p_{k+1} = p_k + Δt v_k + Δt²/2 a_k``,
  ``v_{k+1} = v_k + Δt a_k``;
- inscribed speed and acceleration polytopes (eqs. 10-13 corrected, see
  :mod:`planner.horizon.limits`); climb/descent and reachable boxes as column bounds;
- obstacle avoidance, formulation.md §1, with inter-sample avoidance (the same ``β``
  for both ends of a segment), a tight ``M`` per face and per end computed over the
  end's reachable box, and pruning: a (segment, obstacle) pair whose reachable box
  misses the obstacle is left out, a face that no point of the box is beyond gets
  no binary, a pair with one usable face gets a plain linear row;
- the terminal line of sight (eqs. 17-18): test points
  ``q_m = p_N + (m / N_test)(x_opt - p_N)``, consecutive ones sharing face binaries;
- ``l_line >= u_m . (x_opt - p_N)`` for all ``m``;
- goal switching (eqs. 19-20 corrected): ``|p_k - w1|_∞ <= ε + M (1 - g_k)``; with a
  second goal ``Σ λ¹ = 1 - Σ g``, ``Σ λ² = Σ g``. For the final waypoint the vehicle
  must stay within ``ε`` once there and be at rest at ``N``;
- inter-UAV separation ``|p_k - q_k|_∞ >= d_sep`` (binaries per pair and step,
  inter-sample trick on the relative motion);
- floor ``z_k >= floor_z`` (3D) as a column bound;
- with ``terrain_exact_segments``, the far segments' terrain floors as column bounds in
  place of their terrain pairs (:mod:`planner.horizon.floors`).

Objective (eq. 21 made consistent, in seconds of remaining mission):

- w1 not final, w2 given: ``(l_line + c_opt)/v_max + (1 - Σ g) D(w1, w2)/v_max
  + Σ_k (k - N) Δt h_k``: ``h_k``, w2 reached at step ``k`` (after w1), exists where w2
  is within reach; without it, arriving at w2 by step ``N`` costs the same at any step;
- w1 final: ``Σ k Δt g_k + (1 - Σ g)(N Δt + v_max/(2 a_max) + (l_line + c_opt)/v_max)``
  (``l_line`` is released when ``Σ g = 1``; the braking term ``v_max / (2 a_max)``
  keeps the two branches in the same units: arrival at rest);
- plus ``α Σ_k max(0, z_k - z_α)``, ``z_α = max(z_ref, z_w1, z_w2)`` (3D: only the
  altitude above what the route in view needs, so that no needed climb is worth
  deferring; see :mod:`planner.horizon.liveness`), ``ρ Σ |a_k|₁`` and the recovery
  penalty.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import StrEnum

import numpy as np
from numpy.typing import NDArray

from planner.geometry import EPS
from planner.horizon.floors import terrain_floors
from planner.horizon.keep_in import add_keep_in_rows
from planner.horizon.limits import directions, inscribed_factor, polygon_rows
from planner.horizon.prune import (
    boxes_overlap,
    inside_depth,
    nearest_candidates,
    pieces_clear,
    prune_candidates,
)
from planner.horizon.reach import (
    ReachBoxes,
    big_m_to,
    box_max_dot,
    reach_boxes,
    steps_near,
    tube_boxes,
)
from planner.horizon.reference import Reference, shifted_plan
from planner.horizon.separation import (
    KIND_LOS,
    KIND_TRAJ,
    KIND_UAV,
    FaceBatch,
    SepColumns,
    SepTable,
    SlotBoxes,
    first_segment_silhouettes,
    obstacle_batch,
    separation,
    uav_batches,
)
from planner.horizon.sparse import INF, Assembled, SparseBuilder, full
from planner.horizon.types import (
    CostMapData,
    MilpSize,
    ObstacleSet,
    StepInput,
    StepOptions,
    VehicleLimits,
)

__all__ = ["KIND_LOS", "KIND_TRAJ", "KIND_UAV", "Decoded", "SepTable", "StepModel",
           "add_motion", "build_step_model", "decode", "step_mode", "unpruned_size"]

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]
BoolArray = NDArray[np.bool_]

CANDIDATES_3D = 8
"""In 3D, cost-point candidates kept (the least lower bounds, see
:func:`planner.horizon.prune.nearest_candidates`), plus the previous step's point.
Each candidate widens the box of the terminal line of sight, and over terrain a
map's points span every terrain box: all of them made the MILP too big to solve."""


@dataclass(kw_only=True)
class StepModel:
    """A built step MILP and the maps needed to decode its solution."""

    milp: Assembled | None
    infeasible: str
    """Why the MILP cannot have a solution (found while building), '' otherwise."""
    mode: StepMode
    """'final', 'switch' (w1 then w2) or 'single' (w1 only, not final)."""
    dim: int
    horizon: int
    dt: float
    p0: FloatArray
    v0: FloatArray
    w1: FloatArray
    reach: ReachBoxes
    P: IntArray
    V: IntArray
    Acc: IntArray
    S: IntArray
    L: int
    g: IntArray
    """(N+1,): column of g_k, -1 where w1 cannot be reached at step k."""
    lam_col: IntArray
    lam_map: IntArray
    lam_point: IntArray
    """Index into the map's points (-1: the goal itself, used when no point has a path)."""
    lam_x: FloatArray
    lam_c: FloatArray
    sep: SepTable
    sigma_cols: IntArray
    size: MilpSize
    size_unpruned: MilpSize
    los_tests: int
    reach_accel: float = 0.0
    """a_max, for heuristics that need to know how far a plan can bend in one step."""
    z_floor: FloatArray | None = None
    """(N+1,): the terrain floor each sample keeps above (-inf where its segments are
    exact; see planner.horizon.floors), None when no segment has a floor."""
    X: IntArray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    """(d,): the columns of ``x_opt`` (empty when the model has none)."""
    speed_sides: int = 8
    """Sides of the speed polygon, whose directions also measure the terminal line."""


def _infeasible(inp: StepInput, reason: str, reach: ReachBoxes,
                z_floor: FloatArray | None = None) -> StepModel:
    d = inp.dim
    n = inp.options.horizon
    e = np.zeros(0, dtype=np.int64)
    none = -np.ones((n + 1, d), dtype=np.int64)
    return StepModel(
        milp=None, infeasible=reason, mode=StepMode.SINGLE, dim=d, horizon=n, dt=inp.options.dt,
        p0=inp.position, v0=inp.velocity, w1=inp.goals[0].position, reach=reach, P=none,
        V=none.copy(), Acc=-np.ones((n, d), dtype=np.int64),
        S=-np.ones((n, d), dtype=np.int64), L=-1, g=-np.ones(n + 1, dtype=np.int64),
        lam_col=e, lam_map=e, lam_point=e, lam_x=np.zeros((0, d)), lam_c=np.zeros(0),
        sep=SepTable(f_a=np.zeros((0, d))), sigma_cols=e, size=MilpSize(),
        size_unpruned=unpruned_size(inp), los_tests=inp.options.line_of_sight_tests,
        z_floor=z_floor,
    )


class StepMode(StrEnum):
    """What the horizon aims at (formulation.md §3): one waypoint, the switch from w1 to
    w2 within the horizon, or the route's last waypoint (arrive and stop)."""

    SINGLE = "single"
    SWITCH = "switch"
    FINAL = "final"


def step_mode(inp: StepInput) -> StepMode:
    if inp.final:
        return StepMode.FINAL
    return StepMode.SWITCH if len(inp.goals) == 2 else StepMode.SINGLE


@dataclass(frozen=True)
class _Step:
    """What every section of the build reads: the input, its mode and search boxes."""

    inp: StepInput
    mode: StepMode
    eps_goal: float
    """The planning tolerance of the goals' ε-boxes."""
    reach: ReachBoxes
    """Search box of every sample (reachable, cut to the tube, terrain-floored)."""
    ref: Reference | None
    floored: BoolArray
    """(N,): segments kept above a terrain floor in place of their terrain pairs."""
    floor_rec: bool
    """The vehicle starts below the 3D floor (the floor becomes a soft row)."""

    @property
    def o(self) -> StepOptions:
        return self.inp.options

    @property
    def n(self) -> int:
        return self.inp.options.horizon

    @property
    def d(self) -> int:
        return self.inp.dim

    @property
    def w1(self) -> FloatArray:
        return self.inp.goals[0].position


@dataclass(frozen=True)
class _CostPoints:
    """The λ candidates (eqs. 14-16) and the ``x_opt``, ``c_opt`` columns."""

    col: IntArray
    map: IntArray
    point: IntArray
    x: FloatArray
    c: FloatArray
    X: IntArray
    C: int
    x_lo: FloatArray
    """Box of ``x_opt`` (with w1 for a final waypoint that may be reached)."""
    x_hi: FloatArray


def build_step_model(inp: StepInput, reference: Reference | None = None) -> StepModel:
    """The MILP of one receding-horizon step (see the module docstring).

    ``reference``: ``shifted_plan(inp)`` when the caller has it already (it is worked
    out here otherwise). Sections in the order their columns and rows are added.
    """
    st = _search_boxes(inp, reference)
    if isinstance(st, StepModel):
        return st
    B = SparseBuilder()
    P, V, Acc, S = add_motion(B, inp.position, inp.velocity, inp.limits, st.reach, st.n,
                              st.o.dt, st.o.speed_sides, st.o.accel_sides, st.o.smoothing)
    L = _add_line_column_and_altitude(B, st, P)
    sigma_cols = _add_floor_recovery(B, st, P)
    if st.inp.keep_in is not None:  # every sample inside the keep-in (planner.horizon.keep_in)
        sigma_cols.append(add_keep_in_rows(B, P, st.inp.position, st.reach.p_lo,
                                           st.reach.p_hi, st.inp.keep_in,
                                           st.o.recovery_weight, st.o.prune))
    g = _add_goal_reach(B, st, P, V)
    if st.mode == StepMode.SWITCH and (g >= 0).any():
        _add_second_arrival(B, P, g, inp.goals[1].position, st.reach, st.eps_goal, st.o.dt,
                            st.o.prune)
    cp = _add_cost_points(B, st, g)
    _add_terminal_line(B, st, L, P, g, cp)
    sep, reason = _add_separation(B, st, P, cp)
    z_floor = _sample_floors(st.reach, st.floored)
    if reason:
        return _infeasible(inp, reason, st.reach, z_floor)
    if sep.sigma.size:
        sigma_cols.append(sep.sigma[sep.sigma >= 0])
    milp = B.assemble()
    return StepModel(
        milp=milp, infeasible="", mode=st.mode, dim=st.d, horizon=st.n, dt=st.o.dt,
        p0=inp.position, v0=inp.velocity, w1=st.w1, reach=st.reach, P=P, V=V, Acc=Acc, S=S,
        L=L, g=g, lam_col=cp.col, lam_map=cp.map, lam_point=cp.point, lam_x=cp.x,
        lam_c=cp.c, sep=sep,
        sigma_cols=np.concatenate(sigma_cols) if sigma_cols else np.zeros(0, dtype=np.int64),
        size=MilpSize(milp.n_cols, int(milp.integer.sum()), milp.n_rows,
                      int(milp.matrix.nnz)),
        size_unpruned=unpruned_size(inp), los_tests=st.o.line_of_sight_tests,
        reach_accel=inp.limits.a_max, z_floor=z_floor, X=cp.X, speed_sides=st.o.speed_sides,
    )


def _search_boxes(inp: StepInput, reference: Reference | None) -> _Step | StepModel:
    """The search box of every sample: reachable from ``(p_0, v_0)`` (above the floor
    unless starting below it), cut to the tube around the shifted previous plan, and
    with terrain floors past the exact segments. An infeasible model when empty."""
    o = inp.options
    n = o.horizon
    d = inp.dim
    lim = inp.limits
    eps_goal = o.planning_tolerance(lim.a_max)
    floor = inp.floor_z if d == 3 else None
    floor_rec = floor is not None and inp.position[2] < floor - EPS
    reach = reach_boxes(inp.position, inp.velocity, lim, o.dt, n, None if floor_rec else floor)
    if reach.empty:
        return _infeasible(inp, "the initial velocity cannot be brought within the limits",
                           reach)
    # The shifted previous plan centres the search tube and, in 3D, adds a cost point the
    # warm start can aim at.
    ref = None
    if (o.search_tube is not None or d == 3) and o.prune:
        ref = reference if reference is not None else shifted_plan(inp)
    if ref is not None and o.search_tube is not None:
        reach = tube_boxes(reach, ref.positions, o.search_tube, lim.a_max, o.dt)
    floored = np.zeros(n, dtype=bool)
    if d == 3 and o.prune and o.terrain_exact_segments is not None:
        reach, floored = terrain_floors(reach, inp.obstacles, o.terrain_exact_segments,
                                        inp.goals[0].position, eps_goal, o.numeric_margin)
    return _Step(inp=inp, mode=step_mode(inp), eps_goal=eps_goal, reach=reach, ref=ref,
                 floored=floored, floor_rec=floor_rec)


def altitude_cap(inp: StepInput) -> float:
    """``z_α``: the altitude the route in view needs, ``max(z_ref, z_w1, z_w2)``; the
    altitude penalty counts only metres above it (see :func:`_add_line_column_and_altitude`)."""
    return max([inp.options.altitude_reference] + [float(g.position[2]) for g in inp.goals])


def _add_line_column_and_altitude(B: SparseBuilder, st: _Step, P: IntArray) -> int:
    """The ``l_line`` column (cost ``1/v_max``) and the altitude term
    ``α Σ_k e_k``, ``e_k >= z_k - z_α``, ``e_k >= 0`` (:func:`altitude_cap`).

    Only the altitude above what the route in view needs is penalised: below ``z_α``
    every plan costs its time-to-go alone, so no plan gains by staying low and
    climbing later (the stall of :mod:`planner.horizon.liveness`), while a hill taller
    than the route is still flown around when ``α`` is large (paper Figure 9). An
    ``e_k`` exists only where the search box reaches above ``z_α``.
    """
    o = st.o
    L = int(B.add_cols(1, 0.0, INF, cost=1.0 / st.inp.limits.v_max)[0])
    if st.d == 3 and o.altitude_weight > 0.0:
        cap = altitude_cap(st.inp)
        ks = (np.flatnonzero(st.reach.p_hi[1:, 2] > cap) + 1 if o.prune
              else np.arange(1, st.n + 1))
        e = B.add_cols(ks.size, 0.0, INF, cost=o.altitude_weight)
        B.add_rows(np.column_stack([e, P[ks, 2]]), np.array([1.0, -1.0]), -cap, INF)
    return L


def _add_floor_recovery(B: SparseBuilder, st: _Step, P: IntArray) -> list[IntArray]:
    """Below the floor at ``p_0``: ``z_k + σ_k >= floor`` with penalised slacks (the
    floor is a column bound otherwise)."""
    floor = st.inp.floor_z
    if not st.floor_rec or floor is None:
        return []
    sf = B.add_cols(st.n, 0.0, INF, cost=st.o.recovery_weight)
    B.add_rows(np.column_stack([P[1:, 2], sf]), np.array([1.0, 1.0]), floor, INF)
    return [sf]


def _add_goal_reach(B: SparseBuilder, st: _Step, P: IntArray, V: IntArray) -> IntArray:
    """Binaries ``g_k`` (w1 reached at step ``k``, eqs. 19-20), their cost, and the
    strengthened reach rows; returns the (N+1,) column of each ``g_k`` (-1: none)."""
    inp = st.inp
    lim = inp.limits
    n, h, d, w1 = st.n, st.o.dt, st.d, st.w1
    reach = st.reach
    g = -np.ones(n + 1, dtype=np.int64)
    if st.mode == StepMode.SINGLE:
        return g
    ks = np.arange(1, n + 1)
    ok = steps_near(reach, w1, st.eps_goal)[1:]
    if not st.o.prune:
        ok[:] = True
    kk = ks[ok]
    if st.mode == StepMode.SWITCH:
        gcost = np.full(kk.size, -inp.route_distance / lim.v_max)
        B.offset += inp.route_distance / lim.v_max
    else:
        brake = lim.v_max / (2.0 * lim.a_max)
        gcost = kk * h - n * h - brake
        B.offset += n * h + brake
    g[kk] = B.add_cols(kk.size, 0.0, 1.0, cost=gcost, integer=True)
    g_cols = g[g >= 0]
    n_g = g_cols.size
    if not n_g:
        return g
    # Reach rows, strengthened: if w1 is reached at step k, then at every step j the
    # vehicle is within min(|j - k| Δt v_max, M_j) of the ε-box (for a final w1 it
    # stays inside once there). With g_k = 1 at j = k this is eqs. 19-20; for
    # fractional g it keeps the LP from "reaching" w1 without going near it.
    M = big_m_to(reach, w1, st.eps_goal)
    k_of = np.flatnonzero(g >= 0)
    j = np.arange(1, n + 1)
    jr = np.repeat(j, d)
    ir = np.tile(np.arange(d), j.size)
    m = M[jr, ir]
    gap = np.abs(jr[:, None] - k_of[None, :]) * h * lim.v_max
    if st.mode == StepMode.FINAL:
        gap = np.where(k_of[None, :] <= jr[:, None], 0.0, gap)
    coef = m[:, None] - np.minimum(gap, m[:, None])  # RHS = ε + m - Σ g_k coef_k
    c = np.column_stack([P[jr, ir], full((jr.size, n_g), g_cols, np.int64)])
    vals = np.column_stack([np.ones_like(m), coef])
    B.add_rows(c, vals, -INF, w1[ir] + st.eps_goal + m)
    vals = np.column_stack([-np.ones_like(m), coef])
    B.add_rows(c, vals, -INF, -w1[ir] + st.eps_goal + m)
    if st.mode == StepMode.FINAL:  # at rest at N once there
        vbar = np.maximum(np.abs(reach.v_lo[n]), np.abs(reach.v_hi[n]))
        c = np.column_stack([V[n], full((d, n_g), g_cols, np.int64)])
        vals = np.column_stack([np.ones(d), np.repeat(vbar[:, None], n_g, axis=1)])
        B.add_rows(c, vals, -INF, vbar)
        vals[:, 0] = -1.0
        B.add_rows(c, vals, -INF, vbar)
    return g


def _los_items(inp: StepInput) -> BoolArray:
    """Obstacles the terminal line of sight is tested against (terrain optional)."""
    obs = inp.obstacles
    return np.ones(len(obs), dtype=bool) if inp.options.line_of_sight_terrain else ~obs.ground


def _add_cost_points(B: SparseBuilder, st: _Step, g: IntArray) -> _CostPoints:
    """Cost-point binaries ``λ`` (eqs. 14-16, candidates pruned, see
    :mod:`planner.horizon.prune`), ``Σλ`` tied to the goal switch, and the columns
    ``x_opt = Σ λ_i x_i`` (``+ Σ g w1`` for a final waypoint: once there, aim at w1
    itself) and ``c_opt = Σ λ_i c_i``, so later rows reference ``d + 1`` columns, not
    every ``λ``."""
    inp = st.inp
    o = st.o
    n, d, w1, reach = st.n, st.d, st.w1, st.reach
    obs = inp.obstacles
    mode = st.mode
    maps = [inp.goals[0].cost_map] if mode != StepMode.SWITCH else [g_.cost_map for g_ in inp.goals]
    all_pts = [m_.points[np.isfinite(m_.costs)] for m_ in maps] + [w1[None, :]]
    big_lo = np.minimum(reach.p_lo[n], np.min(np.vstack(all_pts), axis=0))
    big_hi = np.maximum(reach.p_hi[n], np.max(np.vstack(all_pts), axis=0))
    los_obstacle = _los_items(inp)
    if len(obs):
        pre_los = np.flatnonzero(boxes_overlap(big_lo[None], big_hi[None], obs.lo, obs.hi)[0]
                                 & los_obstacle)
    else:
        pre_los = np.zeros(0, dtype=np.int64)
    lam_map_l, lam_pt_l, lam_x_l, lam_c_l = [], [], [], []
    for mi, cm in enumerate(maps):
        if o.prune and d == 3:
            kept = _candidates_3d(inp, mi, reach, obs, pre_los,
                                  None if st.ref is None else st.ref.positions[n])
        elif o.prune:
            kept = prune_candidates(cm.points, cm.costs, reach.p_lo[n], reach.p_hi[n], obs,
                                    pre_los)
        else:
            kept = np.flatnonzero(np.isfinite(cm.costs))
        if kept.size:
            lam_pt_l.append(kept)
            lam_x_l.append(cm.points[kept])
            lam_c_l.append(cm.costs[kept])
        else:  # no point has a path: aim at the goal itself
            lam_pt_l.append(np.array([-1]))
            lam_x_l.append(cm.goal[None, :])
            lam_c_l.append(np.zeros(1))
        lam_map_l.append(np.full(lam_pt_l[-1].size, mi))
    lam_map = np.concatenate(lam_map_l)
    lam_x = np.vstack(lam_x_l)
    lam_c = np.concatenate(lam_c_l)
    n_lam = lam_c.size
    lam_col = B.add_cols(n_lam, 0.0, 1.0, integer=True)
    g_cols = g[g >= 0]
    n_g = g_cols.size
    if mode == StepMode.SWITCH:
        m1 = lam_map == 0
        B.add_rows(np.concatenate([lam_col[m1], g_cols])[None, :], 1.0, 1.0, 1.0)
        B.add_rows(np.concatenate([lam_col[~m1], g_cols])[None, :],
                   np.concatenate([np.ones((~m1).sum()), -np.ones(n_g)])[None, :], 0.0, 0.0)
    else:
        B.add_rows(np.concatenate([lam_col, g_cols])[None, :], 1.0, 1.0, 1.0)
    final_g = mode == StepMode.FINAL and n_g > 0
    x_lo = np.min(lam_x, axis=0)
    x_hi = np.max(lam_x, axis=0)
    if final_g:
        x_lo = np.minimum(x_lo, w1)
        x_hi = np.maximum(x_hi, w1)
    X = B.add_cols(d, x_lo, x_hi)
    C = int(B.add_cols(1, 0.0, float(lam_c.max()), cost=1.0 / inp.limits.v_max)[0])
    cols = np.column_stack([X, full((d, n_lam), lam_col, np.int64),
                            full((d, n_g), g_cols, np.int64) if final_g
                            else np.zeros((d, 0), dtype=np.int64)])
    vals = np.column_stack([np.ones(d), -lam_x.T,
                            np.repeat(-w1[:, None], n_g, axis=1) if final_g
                            else np.zeros((d, 0))])
    B.add_rows(cols, vals, 0.0, 0.0)
    B.add_rows(np.concatenate([[C], lam_col])[None, :],
               np.concatenate([[1.0], -lam_c])[None, :], 0.0, 0.0)
    return _CostPoints(col=lam_col, map=lam_map, point=np.concatenate(lam_pt_l), x=lam_x,
                       c=lam_c, X=X, C=C, x_lo=x_lo, x_hi=x_hi)


def _add_terminal_line(B: SparseBuilder, st: _Step, L: int, P: IntArray, g: IntArray,
                       cp: _CostPoints) -> None:
    """``l_line >= u_m . (x_opt - p_N)`` (eq. 17 and §4.5.3; released once a final w1 is
    reached), then the goal bounds of :func:`_add_goal_bounds`."""
    n, d = st.n, st.d
    g_cols = g[g >= 0]
    n_g = g_cols.size
    final_g = st.mode == StepMode.FINAL and n_g > 0
    Ul = directions(d, st.o.speed_sides)
    m_line = float(np.linalg.norm(np.maximum(cp.x_hi, st.reach.p_hi[n])
                                  - np.minimum(cp.x_lo, st.reach.p_lo[n])))
    nl = Ul.shape[0]
    cols = np.column_stack([np.full(nl, L), full((nl, d), P[n], np.int64),
                            full((nl, d), cp.X, np.int64),
                            full((nl, n_g), g_cols, np.int64) if final_g
                            else np.zeros((nl, 0), dtype=np.int64)])
    vals = np.column_stack([np.ones(nl), Ul, -Ul,
                            np.full((nl, n_g), m_line) if final_g else np.zeros((nl, 0))])
    B.add_rows(cols, vals, 0.0, INF)
    _add_goal_bounds(B, st.mode, Ul, L, cp.C, P[n], g, st.inp, st.reach)


def _add_separation(B: SparseBuilder, st: _Step, P: IntArray, cp: _CostPoints
                    ) -> tuple[SepTable, str]:
    """Obstacles on segments and line-of-sight pieces, other UAVs
    (:mod:`planner.horizon.separation`)."""
    inp = st.inp
    o = st.o
    n = st.n
    obs = inp.obstacles
    boxes = SlotBoxes.of_plan(st.reach, n, o.line_of_sight_tests, cp.x_lo, cp.x_hi)
    batches: list[FaceBatch] = []
    if len(obs):
        skip = None
        if st.floored.any():  # a floored segment needs no terrain pairs
            skip = np.zeros((boxes.kind.size, len(obs)), dtype=bool)
            skip[:n] = st.floored[:, None] & obs.ground[None, :]
        batch = obstacle_batch(obs, inp.position, boxes, o.prune, _los_items(inp), skip)
        batches.append(batch)
        extra = (first_segment_silhouettes(obs, inp.position, batch)
                 if o.first_segment_tangents else None)
        if extra is not None:
            batches.append(extra)
    if inp.d_sep > 0.0:
        batches += uav_batches(inp.others, inp.d_sep, inp.position, boxes, n, o.prune)
    return separation(B, batches, boxes, SepColumns(P=P, X=cp.X, p0=inp.position),
                      margin=o.numeric_margin, prune=o.prune,
                      recovery_weight=o.recovery_weight)


def _sample_floors(reach: ReachBoxes, floored: NDArray[np.bool_]) -> FloatArray | None:
    """Lower z bound of each sample that ends a floored segment (-inf elsewhere)."""
    if not floored.any():
        return None
    ends = np.zeros(floored.size + 1, dtype=bool)
    ends[:-1] |= floored
    ends[1:] |= floored
    return np.where(ends, reach.p_lo[:, 2], -np.inf)


def _candidates_3d(inp: StepInput, mi: int, reach: ReachBoxes, obs: ObstacleSet,
                   pre_los: IntArray, ref_end: FloatArray | None) -> IntArray:
    """Cost points of map ``mi`` kept in 3D: the sound rules of
    :func:`planner.horizon.prune.prune_candidates` on the ``4 k`` least lower bounds
    (``32 k``, then the whole map, while nothing remains), then the ``k`` least, and
    the previous step's point, so the shifted warm start stays a solution."""
    cm = inp.goals[mi].cost_map
    n = inp.options.horizon
    r_lo, r_hi = reach.p_lo[n], reach.p_hi[n]
    factor = inscribed_factor(3, inp.options.speed_sides)
    k = CANDIDATES_3D
    finite = np.flatnonzero(np.isfinite(cm.costs))
    sub = finite[:0]
    for size in (4 * k, 32 * k, finite.size):  # widen while all of them are hidden
        pool = nearest_candidates(cm.points, cm.costs, finite, r_lo, r_hi, factor, size)
        sub = pool[prune_candidates(cm.points[pool], cm.costs[pool], r_lo, r_hi, obs, pre_los)]
        if sub.size or pool.size == finite.size:
            break
    kept = nearest_candidates(cm.points, cm.costs, sub, r_lo, r_hi, factor, k)
    if ref_end is not None:
        kept = np.union1d(kept, _best_seen_from(cm, ref_end, obs, pre_los, finite,
                                                inp.options.line_of_sight_tests))
    w = inp.warm
    if (w is not None and w.cost_point >= 0 and cm.digest and w.cost_digest == cm.digest
            and w.cost_point < cm.costs.size and np.isfinite(cm.costs[w.cost_point])
            and w.cost_point not in kept):
        kept = np.sort(np.append(kept, w.cost_point))
    return kept


def _best_seen_from(cm: CostMapData, p: FloatArray, obs: ObstacleSet, items: IntArray,
                    finite: IntArray, n_test: int) -> IntArray:
    """The point of least ``|x - p| + c`` whose line from ``p`` passes the line-of-sight
    test, among the 64 (then 512) least of that sum (empty if none)."""
    value = np.linalg.norm(cm.points[finite] - p, axis=1) + cm.costs[finite]
    order = finite[np.argsort(value, kind="stable")]
    for size in (64, 512):
        head = order[:size]
        clear = pieces_clear(obs, items, p, cm.points[head], n_test)
        if clear.any():
            best: IntArray = head[np.argmax(clear)][None]
            return best
        if head.size == order.size:
            break
    return np.zeros(0, dtype=np.int64)


def add_motion(
    B: SparseBuilder, p0: FloatArray, v0: FloatArray, lim: VehicleLimits, reach: ReachBoxes,
    n: int, h: float, speed_sides: int, accel_sides: int, smoothing: float,
) -> tuple[IntArray, IntArray, IntArray, IntArray]:
    """Columns ``p, v`` (steps 1..N, row 0 = -1: data), ``a`` (0..N-1), ``s >= |a|``.

    Rows: the double integrator (corrected eq. 9), the inscribed speed and
    acceleration polytopes (eqs. 10-13 corrected) and ``s >= ±a`` when ``smoothing``.
    """
    d = p0.shape[0]
    P = -np.ones((n + 1, d), dtype=np.int64)
    V = -np.ones((n + 1, d), dtype=np.int64)
    P[1:] = B.add_cols(n * d, reach.p_lo[1:].ravel(), reach.p_hi[1:].ravel()).reshape(n, d)
    V[1:] = B.add_cols(n * d, reach.v_lo[1:].ravel(), reach.v_hi[1:].ravel()).reshape(n, d)
    Acc = B.add_cols(n * d, -lim.a_max, lim.a_max).reshape(n, d)
    S = -np.ones((n, d), dtype=np.int64)
    if smoothing > 0.0:
        S = B.add_cols(n * d, 0.0, INF, cost=smoothing).reshape(n, d)
    k = np.repeat(np.arange(n), d)
    i = np.tile(np.arange(d), n)
    first = k == 0
    cols = np.column_stack([P[k + 1, i], P[k, i], V[k, i], Acc[k, i]])
    rhs = np.where(first, p0[i] + h * v0[i], 0.0)
    B.add_rows(cols, np.array([1.0, -1.0, -h, -0.5 * h * h]), rhs, rhs)
    cols = np.column_stack([V[k + 1, i], V[k, i], Acc[k, i]])
    rhs = np.where(first, v0[i], 0.0)
    B.add_rows(cols, np.array([1.0, -1.0, -h]), rhs, rhs)
    U, vr = polygon_rows(d, speed_sides, lim.v_max)
    B.add_rows(np.repeat(V[1:], U.shape[0], axis=0), np.tile(U, (n, 1)), -INF, vr)
    Ua, ar = polygon_rows(d, accel_sides, lim.a_max)
    B.add_rows(np.repeat(Acc, Ua.shape[0], axis=0), np.tile(Ua, (n, 1)), -INF, ar)
    if smoothing > 0.0:
        sa = np.column_stack([S.ravel(), Acc.ravel()])
        B.add_rows(sa, np.array([1.0, -1.0]), 0.0, INF)
        B.add_rows(sa, np.array([1.0, 1.0]), 0.0, INF)
    return P, V, Acc, S


def _add_second_arrival(B: SparseBuilder, P: IntArray, g: IntArray, w2: FloatArray,
                        reach: ReachBoxes, eps: float, h: float, prune: bool) -> None:
    """Binaries ``h_k`` (w2 reached at step ``k``, after w1) costing ``(k - N) Δt``.

    When both goals lie within one horizon, the plan that reaches w2 by step ``N`` has
    cost-to-go 0 whenever it gets there, so the objective alone does not say "sooner";
    with an altitude penalty, waiting low and climbing late is then the optimum at every
    step, and the vehicle never leaves. Counting w2's arrival time like a final
    waypoint's (eqs. 19-20 with w2) makes the objective time-consistent again.
    """
    n = P.shape[0] - 1
    d = P.shape[1]
    ks = np.arange(1, n + 1)
    ok = steps_near(reach, w2, eps)[1:]
    if not prune:
        ok[:] = True
    first_g = int(np.flatnonzero(g >= 0)[0])
    kk = ks[ok & (ks > first_g)]  # w1 first, so w2 at least one step later
    if kk.size == 0:
        return
    hc = B.add_cols(kk.size, 0.0, 1.0, cost=(kk - n) * h, integer=True)
    big_m = big_m_to(reach, w2, eps)
    B.add_rows(hc[None, :], 1.0, -INF, 1.0)
    for col, k in zip(hc.tolist(), kk.tolist(), strict=True):
        m = big_m[k]
        for sign in (1.0, -1.0):  # ±(p_k - w2) <= ε + M (1 - h_k)
            c = np.column_stack([P[k], np.full(d, col)])
            B.add_rows(c, np.column_stack([np.full(d, sign), m]), -INF,
                       sign * w2 + eps + m)
        before = g[1:k][g[1:k] >= 0]  # h_k <= Σ_{j<k} g_j
        B.add_rows(np.concatenate([[col], before])[None, :],
                   np.concatenate([[1.0], -np.ones(before.size)])[None, :], -INF, 0.0)


def _add_goal_bounds(
    B: SparseBuilder, mode: StepMode, U: FloatArray, L: int, C: int, pn: IntArray, g: IntArray,
    inp: StepInput, reach: ReachBoxes,
) -> None:
    """Valid inequalities that make the LP relaxation see the distance still to go.

    For the chosen cost point ``x_i`` of the map of goal ``w``: ``l_line >= |x_i - p_N|``
    (polygonal norm) and ``c_i >= |w - x_i|``, so ``l_line + c_opt >= u . (w - p_N)``
    for every unit ``u``. Integer solutions satisfy it already; a fractional ``λ``
    (which can put ``x_opt`` right next to ``p_N`` at almost no cost) does not, so
    it tightens the root bound towards the straight-line distance.
    With a second goal also ``l_line + c_opt + (1 - Σg) D >= u . (w2 - p_N)``, and
    when w1 is reached at step ``k``, ``p_N`` is within ``(N - k) Δt v_max`` of it.
    """
    nu = U.shape[0]
    g_cols = g[g >= 0]
    n_g = g_cols.size
    goals = [gs.position for gs in inp.goals]
    w1 = goals[0]
    base_c = np.column_stack([np.full(nu, L), np.full(nu, C), full((nu, pn.size), pn, np.int64)])
    base_v = np.column_stack([np.ones(nu), np.ones(nu), U])
    g_c = full((nu, n_g), g_cols, np.int64)
    if n_g:
        n = inp.options.horizon
        k_of = np.flatnonzero(g >= 0)
        r = (n - k_of) * inp.options.dt * inp.limits.v_max
        m_u = box_max_dot(U, np.broadcast_to(reach.p_lo[n] - w1, U.shape),
                          np.broadcast_to(reach.p_hi[n] - w1, U.shape))
        m_u = np.maximum(m_u, 0.0)
        e_u = inp.options.planning_tolerance(inp.limits.a_max) * np.abs(U).sum(axis=1)
        cols = np.column_stack([full((nu, pn.size), pn, np.int64), g_c])
        vals = np.column_stack([U, m_u[:, None] - r[None, :]])
        B.add_rows(cols, vals, -INF, U @ w1 + e_u + m_u)
    if mode == StepMode.SWITCH:
        w2 = goals[1]
        dist = inp.route_distance
        # Σλ¹ = 1 - G, Σλ² = G: the goal of the chosen map is w1 + G (w2 - w1).
        vals = np.column_stack([base_v, np.repeat((U @ (w1 - w2))[:, None], n_g, axis=1)])
        B.add_rows(np.column_stack([base_c, g_c]), vals, U @ w1, INF)
        vals = np.column_stack([base_v, np.full((nu, n_g), -dist)])
        B.add_rows(np.column_stack([base_c, g_c]), vals, U @ w2 - dist, INF)
        return
    if mode == StepMode.FINAL and n_g:
        n = inp.options.horizon
        m_g = box_max_dot(U, np.broadcast_to(w1 - reach.p_hi[n], U.shape),
                          np.broadcast_to(w1 - reach.p_lo[n], U.shape))
        vals = np.column_stack([base_v, np.repeat(np.maximum(m_g, 0.0)[:, None], n_g, axis=1)])
        B.add_rows(np.column_stack([base_c, g_c]), vals, U @ w1, INF)
        return
    B.add_rows(base_c, base_v, U @ w1, INF)


def unpruned_size(inp: StepInput) -> MilpSize:
    """Variables, binaries and rows of the same step built with ``prune=False`` (and
    without the first segment's tangent planes, which depend on every obstacle's shape).

    (``nonzeros`` is not counted and left 0.)
    """
    o = inp.options
    n = o.horizon
    d = inp.dim
    n_test = o.line_of_sight_tests
    mode = step_mode(inp)
    p0 = inp.position
    floor_rec = d == 3 and inp.floor_z is not None and p0[2] < inp.floor_z - EPS
    obs = inp.obstacles
    n_obs = len(obs)
    faces = obs.n_faces
    sum_f = int(faces.sum())
    rec_obs = inside_depth(obs, p0) > EPS if n_obs else np.zeros(0, dtype=bool)
    maps = [inp.goals[0].cost_map] if mode != StepMode.SWITCH else [g.cost_map for g in inp.goals]
    n_lam = sum(max(1, int(np.isfinite(m.costs).sum())) for m in maps)
    n_g = 0 if mode == StepMode.SINGLE else n
    n_h = n - 1 if mode == StepMode.SWITCH else 0  # w2 arrival at steps 2..N (after w1)
    n_alt = n if d == 3 and o.altitude_weight > 0.0 else 0  # e_k >= z_k - z_α
    cont = (3 * n * d + (n * d if o.smoothing > 0 else 0) + 1 + (n if floor_rec else 0) + d + 1
            + n_alt)
    n_sig = n * int(rec_obs.sum())
    uav_bin = 0
    uav_rows = 0
    if inp.d_sep > 0.0:
        for other in inp.others:
            n_seg = max(0, min(n, other.positions.shape[0] - 1))
            uav_bin += n_seg * 2 * d
            rec = n_seg > 0 and bool(np.max(np.abs(p0 - other.positions[0])) < inp.d_sep - EPS)
            n_sig += n_seg if rec else 0
            uav_rows += n_seg * (2 * 2 * d + 1)
    binaries = n_g + n_h + n_lam + (n + n_test) * sum_f + uav_bin
    ns = polygon_rows(d, o.speed_sides, 1.0)[0].shape[0]
    na = polygon_rows(d, o.accel_sides, 1.0)[0].shape[0]
    reach_rows = {StepMode.SINGLE: 0, StepMode.SWITCH: 2 * d * n,
                 StepMode.FINAL: 2 * d * n + 2 * d}[mode]
    obs_rows = (n + n_test) * (2 * sum_f + n_obs)
    rows = (2 * n * d + n * ns + n * na + (2 * n * d if o.smoothing > 0 else 0) + reach_rows
            + (2 if mode == StepMode.SWITCH else 1) + ns * (3 if mode == StepMode.SWITCH else 2)
            + (ns if n_g else 0) + d + 1
            + (n if floor_rec else 0) + obs_rows
            + uav_rows + (1 + n_h * (2 * d + 1) if n_h else 0) + n_alt)
    return MilpSize(cont + n_sig + binaries, binaries, rows, 0)


@dataclass
class Decoded:
    """A MILP solution read back as a plan and its discrete choices."""

    positions: FloatArray
    velocities: FloatArray
    accelerations: FloatArray
    reach_step: int
    lam_index: int
    """Row of ``model.lam_*`` chosen (-1 none)."""
    cost_point: FloatArray | None
    pair_face: IntArray
    """Per pair of ``model.sep``: the row of ``sep.f_*`` chosen (-1 none)."""
    recovery: float


def decode(model: StepModel, x: FloatArray) -> Decoded:
    """Plan and choices from a column vector of ``model.milp``."""
    n, d = model.horizon, model.dim
    pos = np.empty((n + 1, d))
    vel = np.empty((n + 1, d))
    pos[0] = model.p0
    vel[0] = model.v0
    pos[1:] = x[model.P[1:]]
    vel[1:] = x[model.V[1:]]
    acc = x[model.Acc]
    reach = -1
    gk = np.flatnonzero(model.g >= 0)
    if gk.size:
        on = x[model.g[gk]] > 0.5
        if on.any():
            reach = int(gk[np.argmax(on)])
    lam_index = -1
    cp: FloatArray | None = None
    if model.lam_col.size:
        lv = x[model.lam_col]
        if lv.max() > 0.5:
            lam_index = int(np.argmax(lv))
            cp = model.lam_x[lam_index].copy()
    if model.mode == StepMode.FINAL and reach >= 1:
        lam_index = -1
        cp = model.w1.copy()
    sep = model.sep
    pair_face = -np.ones(sep.n_pairs, dtype=np.int64)
    if sep.f_pair.size:
        val = np.where(sep.f_col >= 0, x[np.maximum(sep.f_col, 0)], 1.0)
        order = np.lexsort((-val, sep.f_pair))
        first = np.concatenate([[True], sep.f_pair[order][1:] != sep.f_pair[order][:-1]])
        pair_face[sep.f_pair[order][first]] = order[first]
    rec = float(np.sum(x[model.sigma_cols])) if model.sigma_cols.size else 0.0
    return Decoded(pos, vel, acc, reach, lam_index, cp, pair_face, rec)
