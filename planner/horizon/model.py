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
- plus ``α Σ_k (z_k - z_ref)`` (3D), ``ρ Σ |a_k|₁`` and the recovery penalty.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from planner.geometry import EPS
from planner.horizon.floors import terrain_floors
from planner.horizon.keep_in import add_keep_in_rows
from planner.horizon.limits import directions, inscribed_factor, polygon_rows
from planner.horizon.prune import (
    boxes_overlap,
    expand_faces,
    inside_depth,
    nearest_candidates,
    pieces_clear,
    prune_candidates,
    silhouette_planes,
)
from planner.horizon.reach import (
    ReachBoxes,
    big_m_to,
    box_max_dot,
    box_min_dot,
    reach_boxes,
    steps_near,
    tube_boxes,
)
from planner.horizon.reference import Reference, shifted_plan
from planner.horizon.sparse import INF, Assembled, SparseBuilder, full
from planner.horizon.types import CostMapData, MilpSize, ObstacleSet, StepInput, VehicleLimits

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

KIND_TRAJ = 0
KIND_LOS = 1
KIND_UAV = 2

CANDIDATES_3D = 8
"""In 3D, cost-point candidates kept (the least lower bounds, see
:func:`planner.horizon.prune.nearest_candidates`), plus the previous step's point.
Each candidate widens the box of the terminal line of sight, and over terrain a
map's points span every terrain box: all of them made the MILP too big to solve."""


@dataclass
class SepTable:
    """All separation constraints of a model, flattened.

    Pairs are (segment or piece, item); faces are the usable faces of each pair.
    """

    kind: IntArray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    slot: IntArray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    item: IntArray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    sigma: IntArray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    f_pair: IntArray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    f_local: IntArray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    f_col: IntArray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    """β column of the face, -1 for the only usable face of its pair (no binary)."""
    f_a: FloatArray = field(default_factory=lambda: np.zeros((0, 2)))
    f_b0: FloatArray = field(default_factory=lambda: np.zeros(0))
    f_b1: FloatArray = field(default_factory=lambda: np.zeros(0))

    @property
    def n_pairs(self) -> int:
        return int(self.kind.shape[0])


@dataclass
class StepModel:
    """A built step MILP and the maps needed to decode its solution."""

    milp: Assembled | None
    infeasible: str
    """Why the MILP cannot have a solution (found while building), '' otherwise."""
    mode: str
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


def _infeasible(inp: StepInput, reason: str, reach: ReachBoxes,
                z_floor: FloatArray | None = None) -> StepModel:
    d = inp.dim
    n = inp.options.horizon
    e = np.zeros(0, dtype=np.int64)
    return StepModel(
        None, reason, "single", d, n, inp.options.dt, inp.position, inp.velocity,
        inp.goals[0].position, reach, -np.ones((n + 1, d), dtype=np.int64),
        -np.ones((n + 1, d), dtype=np.int64), -np.ones((n, d), dtype=np.int64),
        -np.ones((n, d), dtype=np.int64), -1, -np.ones(n + 1, dtype=np.int64), e, e, e,
        np.zeros((0, d)), np.zeros(0), SepTable(f_a=np.zeros((0, d))), e, MilpSize(),
        unpruned_size(inp), inp.options.line_of_sight_tests, z_floor=z_floor,
    )


def step_mode(inp: StepInput) -> str:
    if inp.final:
        return "final"
    return "switch" if len(inp.goals) == 2 else "single"


def build_step_model(inp: StepInput, reference: Reference | None = None) -> StepModel:
    """The MILP of one receding-horizon step (see the module docstring).

    ``reference``: ``shifted_plan(inp)`` when the caller has it already (it is worked
    out here otherwise).
    """
    o = inp.options
    n = o.horizon
    h = o.dt
    d = inp.dim
    n_test = o.line_of_sight_tests
    lim = inp.limits
    p0 = inp.position
    v0 = inp.velocity
    prune = o.prune
    delta = o.numeric_margin
    mode = step_mode(inp)
    w1 = inp.goals[0].position
    eps_goal = o.planning_tolerance(inp.limits.a_max)

    floor = inp.floor_z if d == 3 else None
    floor_rec = floor is not None and p0[2] < floor - EPS
    reach = reach_boxes(p0, v0, lim, h, n, None if floor_rec else floor)
    if reach.empty:
        return _infeasible(inp, "the initial velocity cannot be brought within the limits",
                           reach)
    # The shifted previous plan centres the search tube and, in 3D, adds a cost point the
    # warm start can aim at.
    ref = None
    if (o.search_tube is not None or d == 3) and prune:
        ref = reference if reference is not None else shifted_plan(inp)
    if ref is not None and o.search_tube is not None:
        reach = tube_boxes(reach, ref.positions, o.search_tube, lim.a_max, h)
    floored = np.zeros(n, dtype=bool)
    if d == 3 and prune and o.terrain_exact_segments is not None:
        reach, floored = terrain_floors(reach, inp.obstacles, o.terrain_exact_segments,
                                        w1, eps_goal, delta)

    B = SparseBuilder()
    P, V, Acc, S = add_motion(B, p0, v0, lim, reach, n, h, o.speed_sides, o.accel_sides,
                              o.smoothing)
    L = int(B.add_cols(1, 0.0, INF, cost=1.0 / lim.v_max)[0])
    if d == 3 and o.altitude_weight > 0.0:
        B.add_cost(P[1:, 2], np.full(n, o.altitude_weight))
        B.offset -= o.altitude_weight * n * o.altitude_reference

    # ---- floor recovery (the floor itself is a column bound)
    sigma_cols: list[IntArray] = []
    if floor_rec and floor is not None:
        sf = B.add_cols(n, 0.0, INF, cost=o.recovery_weight)
        sigma_cols.append(sf)
        B.add_rows(np.column_stack([P[1:, 2], sf]), np.array([1.0, 1.0]), floor, INF)
    if inp.keep_in is not None:  # every sample inside the keep-in (planner.horizon.keep_in)
        sigma_cols.append(add_keep_in_rows(B, P, p0, reach.p_lo, reach.p_hi, inp.keep_in,
                                           o.recovery_weight, prune))

    # ---- goal reach binaries g_k, eqs. 19-20
    g = -np.ones(n + 1, dtype=np.int64)
    if mode != "single":
        ks = np.arange(1, n + 1)
        ok = steps_near(reach, w1, eps_goal)[1:]
        if not prune:
            ok[:] = True
        kk = ks[ok]
        if mode == "switch":
            gcost = np.full(kk.size, -inp.route_distance / lim.v_max)
            B.offset += inp.route_distance / lim.v_max
        else:
            brake = lim.v_max / (2.0 * lim.a_max)
            gcost = kk * h - n * h - brake
            B.offset += n * h + brake
        g[kk] = B.add_cols(kk.size, 0.0, 1.0, cost=gcost, integer=True)
    g_cols = g[g >= 0]
    n_g = g_cols.size
    if n_g:
        # Reach rows, strengthened: if w1 is reached at step k, then at every step j the
        # vehicle is within min(|j - k| Δt v_max, M_j) of the ε-box (for a final w1 it
        # stays inside once there). With g_k = 1 at j = k this is eqs. 19-20; for
        # fractional g it keeps the LP from "reaching" w1 without going near it.
        M = big_m_to(reach, w1, eps_goal)
        k_of = np.flatnonzero(g >= 0)
        j = np.arange(1, n + 1)
        jr = np.repeat(j, d)
        ir = np.tile(np.arange(d), j.size)
        m = M[jr, ir]
        gap = np.abs(jr[:, None] - k_of[None, :]) * h * lim.v_max
        if mode == "final":
            gap = np.where(k_of[None, :] <= jr[:, None], 0.0, gap)
        coef = m[:, None] - np.minimum(gap, m[:, None])  # RHS = ε + m - Σ g_k coef_k
        c = np.column_stack([P[jr, ir], full((jr.size, n_g), g_cols, np.int64)])
        vals = np.column_stack([np.ones_like(m), coef])
        B.add_rows(c, vals, -INF, w1[ir] + eps_goal + m)
        vals = np.column_stack([-np.ones_like(m), coef])
        B.add_rows(c, vals, -INF, -w1[ir] + eps_goal + m)
        if mode == "final":
            vbar = np.maximum(np.abs(reach.v_lo[n]), np.abs(reach.v_hi[n]))
            c = np.column_stack([V[n], full((d, n_g), g_cols, np.int64)])
            vals = np.column_stack([np.ones(d), np.repeat(vbar[:, None], n_g, axis=1)])
            B.add_rows(c, vals, -INF, vbar)
            vals[:, 0] = -1.0
            B.add_rows(c, vals, -INF, vbar)

    if mode == "switch" and n_g:
        _add_second_arrival(B, P, g, inp.goals[1].position, reach, eps_goal, h, prune)

    # ---- cost-point candidates, eqs. 14-16 (pruned, see planner.horizon.prune)
    obs = inp.obstacles
    maps = [inp.goals[0].cost_map] if mode != "switch" else [g_.cost_map for g_ in inp.goals]
    all_pts = [m_.points[np.isfinite(m_.costs)] for m_ in maps] + [w1[None, :]]
    big_lo = np.minimum(reach.p_lo[n], np.min(np.vstack(all_pts), axis=0))
    big_hi = np.maximum(reach.p_hi[n], np.max(np.vstack(all_pts), axis=0))
    los_obstacle = np.ones(len(obs), dtype=bool) if o.line_of_sight_terrain else ~obs.ground
    if len(obs):
        pre_los = np.flatnonzero(boxes_overlap(big_lo[None], big_hi[None], obs.lo, obs.hi)[0]
                                 & los_obstacle)
    else:
        pre_los = np.zeros(0, dtype=np.int64)
    lam_map_l, lam_pt_l, lam_x_l, lam_c_l = [], [], [], []
    for mi, cm in enumerate(maps):
        if prune and d == 3:
            kept = _candidates_3d(inp, mi, reach, obs, pre_los,
                                  None if ref is None else ref.positions[n])
        elif prune:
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
    lam_point = np.concatenate(lam_pt_l)
    lam_x = np.vstack(lam_x_l)
    lam_c = np.concatenate(lam_c_l)
    n_lam = lam_c.size
    lam_col = B.add_cols(n_lam, 0.0, 1.0, integer=True)
    ones_g = np.ones(n_g)
    if mode == "switch":
        m1 = lam_map == 0
        B.add_rows(np.concatenate([lam_col[m1], g_cols])[None, :], 1.0, 1.0, 1.0)
        B.add_rows(np.concatenate([lam_col[~m1], g_cols])[None, :],
                   np.concatenate([np.ones((~m1).sum()), -ones_g])[None, :], 0.0, 0.0)
    else:
        B.add_rows(np.concatenate([lam_col, g_cols])[None, :], 1.0, 1.0, 1.0)
    # x_opt = Σ λ_i x_i (+ Σ g w1 for a final waypoint: once there, aim at w1 itself)
    final_g = mode == "final" and n_g > 0
    x_lo = np.min(lam_x, axis=0)
    x_hi = np.max(lam_x, axis=0)
    if final_g:
        x_lo = np.minimum(x_lo, w1)
        x_hi = np.maximum(x_hi, w1)

    # x_opt and c_opt as columns, so the rows below reference d + 1 columns, not every λ
    X = B.add_cols(d, x_lo, x_hi)
    C = int(B.add_cols(1, 0.0, float(lam_c.max()), cost=1.0 / lim.v_max)[0])
    cols = np.column_stack([X, full((d, n_lam), lam_col, np.int64),
                            full((d, n_g), g_cols, np.int64) if final_g
                            else np.zeros((d, 0), dtype=np.int64)])
    vals = np.column_stack([np.ones(d), -lam_x.T,
                            np.repeat(-w1[:, None], n_g, axis=1) if final_g
                            else np.zeros((d, 0))])
    B.add_rows(cols, vals, 0.0, 0.0)
    B.add_rows(np.concatenate([[C], lam_col])[None, :],
               np.concatenate([[1.0], -lam_c])[None, :], 0.0, 0.0)

    # ---- l_line >= u_m . (x_opt - p_N), eq. 17 and §4.5.3
    Ul = directions(d, o.speed_sides)
    m_line = float(np.linalg.norm(np.maximum(x_hi, reach.p_hi[n])
                                  - np.minimum(x_lo, reach.p_lo[n])))
    nl = Ul.shape[0]
    cols = np.column_stack([np.full(nl, L), full((nl, d), P[n], np.int64),
                            full((nl, d), X, np.int64),
                            full((nl, n_g), g_cols, np.int64) if final_g
                            else np.zeros((nl, 0), dtype=np.int64)])
    vals = np.column_stack([np.ones(nl), Ul, -Ul,
                            np.full((nl, n_g), m_line) if final_g else np.zeros((nl, 0))])
    B.add_rows(cols, vals, 0.0, INF)
    _add_goal_bounds(B, mode, Ul, L, C, P[n], g, inp, reach)

    # ---- separation: obstacles on segments and line-of-sight pieces, other UAVs
    s_grid = np.arange(n_test + 1) / n_test
    e_lo = (1.0 - s_grid)[:, None] * reach.p_lo[n] + s_grid[:, None] * x_lo
    e_hi = (1.0 - s_grid)[:, None] * reach.p_hi[n] + s_grid[:, None] * x_hi
    lo0 = np.vstack([reach.p_lo[:n], e_lo[:n_test]])
    hi0 = np.vstack([reach.p_hi[:n], e_hi[:n_test]])
    lo1 = np.vstack([reach.p_lo[1:], e_lo[1:]])
    hi1 = np.vstack([reach.p_hi[1:], e_hi[1:]])
    slot_kind = np.concatenate([np.full(n, KIND_TRAJ), np.full(n_test, KIND_LOS)])
    slot_idx = np.concatenate([np.arange(n), np.arange(n_test)])

    batches: list[dict[str, NDArray[Any]]] = []
    if len(obs):
        skip = None
        if floored.any():  # a floored segment needs no terrain pairs
            skip = np.zeros((slot_kind.size, len(obs)), dtype=bool)
            skip[:n] = floored[:, None] & obs.ground[None, :]
        batch = obstacle_batch(obs, p0, lo0, hi0, lo1, hi1, slot_kind, slot_idx, prune,
                               los_obstacle, skip)
        batches.append(batch)
        extra = first_segment_silhouettes(obs, p0, batch) if o.first_segment_tangents else None
        if extra is not None:
            batches.append(extra)
    if inp.d_sep > 0.0:
        eye = np.vstack([np.eye(d), -np.eye(d)])
        for j_other, other in enumerate(inp.others):
            q = other.positions
            n_seg = min(n, q.shape[0] - 1)
            if n_seg <= 0:
                continue
            ks = np.arange(n_seg)
            o_lo = np.minimum(q[ks], q[ks + 1]) - inp.d_sep
            o_hi = np.maximum(q[ks], q[ks + 1]) + inp.d_sep
            if prune:
                near = np.all((np.minimum(lo0[ks], lo1[ks]) < o_hi - EPS)
                              & (np.maximum(hi0[ks], hi1[ks]) > o_lo + EPS), axis=1)
                ks = ks[near]
            if ks.size == 0:
                continue
            rec = bool(np.max(np.abs(p0 - q[0])) < inp.d_sep - EPS)
            nf = 2 * d
            owner = np.repeat(np.arange(ks.size), nf)
            kf = ks[owner]
            a = np.tile(eye, (ks.size, 1))
            batches.append(dict(
                kind=np.full(ks.size, KIND_UAV), slot=ks, sslot=ks, item=np.full(ks.size, j_other),
                rec=np.full(ks.size, rec) & (ks >= 0), owner=owner,
                local=np.tile(np.arange(nf), ks.size),
                a=a, b0=np.einsum("ij,ij->i", a, q[kf]) + inp.d_sep,
                b1=np.einsum("ij,ij->i", a, q[kf + 1]) + inp.d_sep,
            ))

    sep, reason = separation(B, batches, lo0, hi0, lo1, hi1, P, p0, X, s_grid, n, delta,
                              prune, o.recovery_weight, d)
    if reason:
        return _infeasible(inp, reason, reach, _sample_floors(reach, floored))
    if sep.sigma.size:
        sigma_cols.append(sep.sigma[sep.sigma >= 0])
    milp = B.assemble()
    size = MilpSize(milp.n_cols, int(milp.integer.sum()), milp.n_rows, int(milp.matrix.nnz))
    return StepModel(
        milp, "", mode, d, n, h, p0, v0, w1, reach, P, V, Acc, S, L, g, lam_col, lam_map,
        lam_point, lam_x, lam_c, sep,
        np.concatenate(sigma_cols) if sigma_cols else np.zeros(0, dtype=np.int64),
        size, unpruned_size(inp), n_test, lim.a_max, _sample_floors(reach, floored),
    )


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


def obstacle_batch(
    obs: ObstacleSet, p0: FloatArray, lo0: FloatArray, hi0: FloatArray, lo1: FloatArray,
    hi1: FloatArray, slot_kind: IntArray, slot_idx: IntArray, prune: bool,
    los_obstacle: NDArray[np.bool_], skip: NDArray[np.bool_] | None = None,
) -> dict[str, NDArray[Any]]:
    """(slot, obstacle) pairs whose slot box meets the obstacle's box, with their faces.

    Line-of-sight slots only pair with the obstacles of ``los_obstacle``; ``skip``
    ``(slots, obstacles)`` leaves out pairs kept clear otherwise (terrain floors).
    """
    if prune:
        hit = boxes_overlap(np.minimum(lo0, lo1), np.maximum(hi0, hi1), obs.lo, obs.hi)
    else:
        hit = np.ones((lo0.shape[0], len(obs)), dtype=bool)
    hit &= (slot_kind != KIND_LOS)[:, None] | los_obstacle[None, :]
    if skip is not None:
        hit &= ~skip
    rec_obs = inside_depth(obs, p0) > EPS
    ps, po = np.nonzero(hit)
    owner, face, local = expand_faces(obs, po)
    return dict(
        kind=slot_kind[ps], slot=slot_idx[ps], sslot=ps, item=po,
        rec=rec_obs[po] & (slot_kind[ps] == KIND_TRAJ), owner=owner, local=local,
        a=obs.A[face], b0=obs.b[face], b1=obs.b[face],
    )


def first_segment_silhouettes(obs: ObstacleSet, p0: FloatArray, batch: dict[str, NDArray[Any]]
                              ) -> dict[str, NDArray[Any]] | None:
    """Extra faces for segment 0: the planes through ``p0`` tangent to each obstacle.

    They share the pair of the obstacle's own faces on segment 0 (one Σβ >= 1 over
    both), and make the first segment's test exact (see
    :func:`planner.horizon.prune.silhouette_planes`). Their local index continues
    after the obstacle's faces.
    """
    first = np.flatnonzero((batch["slot"] == 0) & (batch["kind"] == KIND_TRAJ) & ~batch["rec"])
    if first.size == 0:
        return None
    owner, local, a_l = [], [], []
    for p in first.tolist():
        o = int(batch["item"][p])
        a, _ = silhouette_planes(obs.polytopes[o], p0)
        if a.shape[0] == 0:
            continue
        owner.append(np.full(a.shape[0], p))
        local.append(obs.polytopes[o].n_faces + np.arange(a.shape[0]))
        a_l.append(a)
    if not owner:
        return None
    a = np.vstack(a_l)
    b = a @ p0
    return dict(kind=np.zeros(0, dtype=np.int64), slot=np.zeros(0, dtype=np.int64),
                sslot=np.zeros(0, dtype=np.int64), item=np.zeros(0, dtype=np.int64),
                rec=np.zeros(0, dtype=bool), owner=np.concatenate(owner),
                local=np.concatenate(local), a=a, b0=b, b1=b, owner_is_global=np.ones(1))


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
    B: SparseBuilder, mode: str, U: FloatArray, L: int, C: int, pn: IntArray, g: IntArray,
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
    if mode == "switch":
        w2 = goals[1]
        dist = inp.route_distance
        # Σλ¹ = 1 - G, Σλ² = G: the goal of the chosen map is w1 + G (w2 - w1).
        vals = np.column_stack([base_v, np.repeat((U @ (w1 - w2))[:, None], n_g, axis=1)])
        B.add_rows(np.column_stack([base_c, g_c]), vals, U @ w1, INF)
        vals = np.column_stack([base_v, np.full((nu, n_g), -dist)])
        B.add_rows(np.column_stack([base_c, g_c]), vals, U @ w2 - dist, INF)
        return
    if mode == "final" and n_g:
        n = inp.options.horizon
        m_g = box_max_dot(U, np.broadcast_to(w1 - reach.p_hi[n], U.shape),
                          np.broadcast_to(w1 - reach.p_lo[n], U.shape))
        vals = np.column_stack([base_v, np.repeat(np.maximum(m_g, 0.0)[:, None], n_g, axis=1)])
        B.add_rows(np.column_stack([base_c, g_c]), vals, U @ w1, INF)
        return
    B.add_rows(base_c, base_v, U @ w1, INF)


def separation(
    B: SparseBuilder, batches: list[dict[str, NDArray[Any]]], lo0: FloatArray, hi0: FloatArray,
    lo1: FloatArray, hi1: FloatArray, P: IntArray, p0: FloatArray, X: IntArray,
    s_grid: FloatArray, n: int, delta: float, prune: bool, w_rec: float, d: int,
) -> tuple[SepTable, str]:
    """Add the big-M rows of every (segment or piece, item) pair; formulation.md §1."""
    if not batches:
        return SepTable(f_a=np.zeros((0, d))), ""
    # Concatenate the batches into one pair table and one face table.
    kind, slot, sslot, item, rec = [], [], [], [], []
    f_pair, f_local, f_a, f_b0, f_b1 = [], [], [], [], []
    base = 0
    for bt in batches:
        kind.append(bt["kind"])
        slot.append(bt["slot"])
        sslot.append(bt["sslot"])
        item.append(bt["item"])
        rec.append(bt["rec"])
        # A batch of extra faces for pairs already listed names them by global index.
        f_pair.append(bt["owner"] if "owner_is_global" in bt else bt["owner"] + base)
        f_local.append(bt["local"])
        f_a.append(bt["a"])
        f_b0.append(bt["b0"])
        f_b1.append(bt["b1"])
        base += bt["kind"].shape[0]
    kind_a = np.concatenate(kind)
    slot_a = np.concatenate(slot)
    sslot_a = np.concatenate(sslot)
    item_a = np.concatenate(item)
    rec_a = np.concatenate(rec).astype(bool)
    fp = np.concatenate(f_pair)
    fl = np.concatenate(f_local)
    a = np.vstack(f_a)
    b0 = np.concatenate(f_b0)
    b1 = np.concatenate(f_b1)
    order = np.argsort(fp, kind="stable")  # faces grouped by pair (extra faces come last)
    fp, fl, a, b0, b1 = fp[order], fl[order], a[order], b0[order], b1[order]
    n_pairs = kind_a.size
    if n_pairs == 0:
        return SepTable(f_a=np.zeros((0, d))), ""
    fs = sslot_a[fp]
    is_los = kind_a[fp] == KIND_LOS
    const0 = (~is_los) & (slot_a[fp] == 0)
    min0 = box_min_dot(a, lo0[fs], hi0[fs])
    max0 = box_max_dot(a, lo0[fs], hi0[fs])
    min1 = box_min_dot(a, lo1[fs], hi1[fs])
    max1 = box_max_dot(a, lo1[fs], hi1[fs])
    f_rec = rec_a[fp]
    # Recovery pairs: the slack makes every face usable (the plan leaves by the cheapest).
    valid = ((max1 >= b1 - EPS) & (max0 >= b0 - EPS)) | f_rec
    pair_rows_start = np.concatenate([[0], np.cumsum(np.bincount(fp, minlength=n_pairs))[:-1]])
    if prune:
        apart = (min0 >= b0) & (min1 >= b1) & ~f_rec
        keep_pair = ~np.logical_or.reduceat(apart, pair_rows_start)
        n_valid = np.add.reduceat(valid.astype(np.int64), pair_rows_start)
        bad = keep_pair & (n_valid == 0)
        if bad.any():
            p = int(np.flatnonzero(bad)[0])
            what = ("the line of sight" if kind_a[p] == KIND_LOS else "segment")
            return SepTable(), (f"no face of item {int(item_a[p])} can be used on "
                                f"{what} {int(slot_a[p])}")
        keep_face = valid & keep_pair[fp]
    else:
        keep_pair = np.ones(n_pairs, dtype=bool)
        keep_face = np.ones(fp.size, dtype=bool)
    # Renumber kept pairs and faces.
    pair_new = -np.ones(n_pairs, dtype=np.int64)
    pair_new[keep_pair] = np.arange(int(keep_pair.sum()))
    kf = np.flatnonzero(keep_face)
    fp_k = pair_new[fp[kf]]
    npk = int(keep_pair.sum())
    counts = np.bincount(fp_k, minlength=npk)
    multi = counts[fp_k] > 1 if prune else np.ones(kf.size, dtype=bool)
    f_col = -np.ones(kf.size, dtype=np.int64)
    n_beta = int(multi.sum())
    f_col[multi] = B.add_cols(n_beta, 0.0, 1.0, integer=True)
    sigma = -np.ones(npk, dtype=np.int64)
    rec_k = rec_a[keep_pair]
    if rec_k.any():
        sigma[rec_k] = B.add_cols(int(rec_k.sum()), 0.0, INF, cost=w_rec)
    # Σ β >= 1 for pairs with several usable faces.
    mp = np.flatnonzero(np.bincount(fp_k[multi], minlength=npk) > 0)
    if mp.size:
        order = np.argsort(fp_k[multi], kind="stable")
        beta_sorted = f_col[multi][order]
        pair_sorted = fp_k[multi][order]
        width = int(np.max(counts[mp]))
        pos = np.arange(beta_sorted.size) - np.searchsorted(pair_sorted, pair_sorted)
        grid = -np.ones((npk, width), dtype=np.int64)
        grid[pair_sorted, pos] = beta_sorted
        B.add_rows(grid[mp], 1.0, 1.0, INF)
    # Rows, end by end.
    a_k = a[kf]
    bb = (b0[kf], b1[kf])
    mins = (min0[kf], min1[kf])
    los_k = is_los[kf]
    const_k = const0[kf]
    rec_f = f_rec[kf]
    slot_f = slot_a[fp[kf]]
    sig_f = sigma[fp_k]
    for end in (0, 1):
        # Margin: none on the line of sight (it ends on an obstacle vertex), and at a
        # constant p_0 only the tolerance of the validity test.
        margin = np.where(los_k, 0.0, delta)
        if end == 0:
            margin = np.where(const_k & ~rec_f, -EPS, margin)
        Mv = np.maximum(bb[end] + margin - mins[end], 0.0)
        Mv = np.where(f_col >= 0, Mv, 0.0)
        need = np.ones(kf.size, dtype=bool)
        if prune:
            if end == 0:
                need &= ~const_k | rec_f
            need &= (mins[end] < bb[end] + margin) | ((end == 0) & const_k & rec_f)
        tr = need & ~los_k
        if tr.any():
            step = slot_f[tr] + end
            pc = P[step]
            const = np.where(step == 0, a_k[tr] @ p0, 0.0)
            cols = np.column_stack([pc, f_col[tr], sig_f[tr]])
            vals = np.column_stack([a_k[tr], -Mv[tr], np.ones(int(tr.sum()))])
            B.add_rows(cols, vals, bb[end][tr] + margin[tr] - Mv[tr] - const, INF)
        lr = need & los_k
        if lr.any():
            s = s_grid[slot_f[lr] + end]
            al = a_k[lr]
            cols = np.column_stack([np.broadcast_to(P[n], (lr.sum(), d)),
                                    np.broadcast_to(X, (lr.sum(), d)), f_col[lr]])
            vals = np.column_stack([(1.0 - s)[:, None] * al, s[:, None] * al, -Mv[lr]])
            B.add_rows(cols, vals, bb[end][lr] - Mv[lr], INF)
    table = SepTable(
        kind=kind_a[keep_pair], slot=slot_a[keep_pair], item=item_a[keep_pair], sigma=sigma,
        f_pair=fp_k, f_local=fl[kf], f_col=f_col, f_a=a_k, f_b0=bb[0], f_b1=bb[1],
    )
    return table, ""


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
    maps = [inp.goals[0].cost_map] if mode != "switch" else [g.cost_map for g in inp.goals]
    n_lam = sum(max(1, int(np.isfinite(m.costs).sum())) for m in maps)
    n_g = 0 if mode == "single" else n
    n_h = n - 1 if mode == "switch" else 0  # w2 arrival at steps 2..N (after w1)
    cont = 3 * n * d + (n * d if o.smoothing > 0 else 0) + 1 + (n if floor_rec else 0) + d + 1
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
    reach_rows = {"single": 0, "switch": 2 * d * n, "final": 2 * d * n + 2 * d}[mode]
    obs_rows = (n + n_test) * (2 * sum_f + n_obs)
    rows = (2 * n * d + n * ns + n * na + (2 * n * d if o.smoothing > 0 else 0) + reach_rows
            + (2 if mode == "switch" else 1) + ns * (3 if mode == "switch" else 2)
            + (ns if n_g else 0) + d + 1
            + (n if floor_rec else 0) + obs_rows
            + uav_rows + (1 + n_h * (2 * d + 1) if n_h else 0))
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
    if model.mode == "final" and reach >= 1:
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
