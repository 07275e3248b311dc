"""The shifted warm start (formulation.md §3, receding horizon).

The previous plan is shifted by ``N_E = 1`` step: ``a_1 .. a_{N-1}`` and a last
step with zero acceleration, rolled out again from the *measured* state (so the
positions are those the vehicle can really fly). Its binaries are then set
consistently with that plan for *this* step's model (whose pruned pairs and
faces differ from the last one's):

- obstacle faces: the previous plan's face for the same obstacle one segment
  later (the last segment repeats the last face) when the shifted plan is
  beyond it, else the face the shifted plan is farthest beyond;
- goal reached: the first step where the shifted plan is within ``ε`` of w1;
- cost point: the previous one when its map is still in use and its line of
  sight (as this model tests it) is free, else the visible candidate of least
  ``|x - p_N| + c``;
- line-of-sight faces: from the chosen cost point.

Only the integer columns are given to HiGHS; it completes the start with one LP
(fixing the binaries), so small differences between the shifted plan and the
new state do not make the start useless, and an impossible one is dropped.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from planner.horizon.brake import safe_rollout
from planner.horizon.model import KIND_LOS, KIND_TRAJ, StepMode, StepModel
from planner.horizon.reference import Reference
from planner.horizon.types import StepInput, WarmStart

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

_TOL = 1e-6


def aimed_plan(inp: StepInput, model: StepModel) -> Reference:
    """A start for a step without a previous plan: fly straight at the best cost point.

    The candidate with the least ``|x - p_0| + c`` whose segment from ``p_0`` this model's
    line-of-sight test accepts (or the goal), full acceleration towards it and cruise,
    braking in time to stop there. The binaries then follow from its geometry; when the
    completion LP fails, HiGHS simply starts cold.
    """
    o = inp.options
    p0 = inp.position
    cands = np.flatnonzero(model.lam_map == 0)
    target = model.w1
    if cands.size:
        ok = los_ok(model, p0, cands)
        value = np.linalg.norm(model.lam_x[cands] - p0, axis=1) + model.lam_c[cands]
        pool = np.flatnonzero(ok) if ok.any() else np.arange(cands.size)
        target = model.lam_x[cands[pool[np.argmin(value[pool])]]]
    n, d = o.horizon, inp.dim
    lim = inp.limits
    acc = np.zeros((n, d))
    p = p0.copy()
    v = inp.velocity.copy()
    a_lim = 0.95 * lim.a_max
    for k in range(n):
        off = target - p
        dist = float(np.linalg.norm(off))
        speed = min(lim.v_max * 0.95, float(np.sqrt(max(0.0, 2.0 * a_lim * dist))))
        v_want = off * (speed / dist) if dist > 1e-9 else np.zeros(d)
        a = (v_want - v) / o.dt
        na = float(np.linalg.norm(a))
        if na > a_lim:
            a *= a_lim / na
        acc[k] = a
        p = p + o.dt * v + 0.5 * o.dt * o.dt * a
        v = v + o.dt * a
    pos, vel, acc = safe_rollout(p0, inp.velocity, acc, lim, o.dt, inp.floor_z)
    return Reference(pos, vel, acc)


def previous_faces(w: WarmStart, keys: tuple[str, ...], horizon: int) -> IntArray:
    """``(N, n_obstacles)``: the previous plan's face per (segment of *this* step,
    obstacle), shifted by one segment; -1 where there is none.

    The new last segment has no previous face: it gets the face its extrapolated
    geometry is farthest beyond (repeating the last face would keep the plan in the
    same half-space and make it slow down when the MILP cannot improve on the start).
    """
    table = -np.ones((horizon, len(keys)), dtype=np.int64)
    if w.traj_k.size == 0:
        return table
    index = {k: i for i, k in enumerate(keys)}
    obs = np.array([index.get(k, -1) for k in w.traj_key], dtype=np.int64)
    k = w.traj_k - 1
    use = (k >= 0) & (k < horizon) & (obs >= 0)
    table[k[use], obs[use]] = w.traj_face[use]
    return table


def pick_faces(model: StepModel, ref_pos: FloatArray, x_opt: FloatArray | None,
               prefer: IntArray | None) -> IntArray:
    """Per pair of ``model.sep``, the row of ``sep.f_*`` to use with plan ``ref_pos``.

    Trajectory and UAV pairs use segment ``p_k -> p_{k+1}`` of the plan; line-of-sight
    pairs use the pieces of ``p_N -> x_opt`` (``x_opt`` None: the pieces are skipped).
    ``prefer`` (from :func:`previous_faces`) wins over the geometry: the previous plan
    was feasible with those faces, and the completion LP can move the positions.
    """
    sep = model.sep
    n = model.horizon
    choice = -np.ones(sep.n_pairs, dtype=np.int64)
    if sep.f_pair.size == 0:
        return choice
    kind = sep.kind[sep.f_pair]
    slot = sep.slot[sep.f_pair]
    e0 = np.empty((sep.f_pair.size, model.dim))
    e1 = np.empty_like(e0)
    tr = kind != KIND_LOS
    e0[tr] = ref_pos[slot[tr]]
    e1[tr] = ref_pos[slot[tr] + 1]
    los = ~tr
    if los.any():
        target = ref_pos[n] if x_opt is None else x_opt
        s0 = slot[los] / model.los_tests
        s1 = (slot[los] + 1) / model.los_tests
        e0[los] = ref_pos[n] + s0[:, None] * (target - ref_pos[n])
        e1[los] = ref_pos[n] + s1[:, None] * (target - ref_pos[n])
    score = np.minimum(np.einsum("ij,ij->i", sep.f_a, e0) - sep.f_b0,
                       np.einsum("ij,ij->i", sep.f_a, e1) - sep.f_b1)
    if prefer is not None:
        rows = np.flatnonzero(kind == KIND_TRAJ)
        prev = prefer[slot[rows], sep.item[sep.f_pair[rows]]]
        score[rows[prev == sep.f_local[rows]]] += 1e9
    order = np.lexsort((-score, sep.f_pair))
    first = np.concatenate([[True], sep.f_pair[order][1:] != sep.f_pair[order][:-1]])
    choice[sep.f_pair[order][first]] = order[first]
    return choice


def los_ok(model: StepModel, p_n: FloatArray, cands: IntArray) -> NDArray[np.bool_]:
    """For each candidate row, whether this model's line-of-sight test passes from ``p_n``."""
    sep = model.sep
    out = np.ones(cands.size, dtype=bool)
    rows = np.flatnonzero(sep.kind[sep.f_pair] == KIND_LOS)
    if rows.size == 0 or cands.size == 0:
        return out
    x = model.lam_x[cands]  # (c, d)
    t = model.los_tests
    m = sep.slot[sep.f_pair[rows]]
    a = sep.f_a[rows]
    b = sep.f_b0[rows]
    ap = a @ p_n  # (r,)
    ax = x @ a.T  # (c, r)
    q0 = ap[None, :] + (m / t)[None, :] * (ax - ap[None, :])
    q1 = ap[None, :] + ((m + 1) / t)[None, :] * (ax - ap[None, :])
    face_ok = (q0 >= b - _TOL) & (q1 >= b - _TOL)  # (c, r)
    pairs = sep.f_pair[rows]  # sorted: faces are grouped by pair
    starts = np.flatnonzero(np.concatenate([[True], pairs[1:] != pairs[:-1]]))
    pair_ok = np.logical_or.reduceat(face_ok, starts, axis=1)
    return np.asarray(np.all(pair_ok, axis=1))


def choose_cost_point(model: StepModel, inp: StepInput, ref_pos: FloatArray, reached: bool
                      ) -> int:
    """Row of ``model.lam_*`` for the warm start (-1: none, i.e. arrived at a final w1)."""
    if model.mode == StepMode.FINAL and reached:
        return -1
    want_map = 1 if (model.mode == StepMode.SWITCH and reached) else 0
    cands = np.flatnonzero(model.lam_map == want_map)
    if cands.size == 0:
        return -1
    p_n = ref_pos[model.horizon]
    ok = los_ok(model, p_n, cands)
    value = np.linalg.norm(model.lam_x[cands] - p_n, axis=1) + model.lam_c[cands]
    # The previous point if its line is free from the reference, else the best free one,
    # else the best one (the completion LP may still move p_N into its view).
    same = np.zeros(cands.size, dtype=bool)
    w = inp.warm
    if w is not None and w.cost_point >= 0:
        digest = inp.goals[want_map].cost_map.digest
        if digest and digest == w.cost_digest:
            same = model.lam_point[cands] == w.cost_point
    for pool in (np.flatnonzero(same & ok), np.flatnonzero(ok)):
        if pool.size:
            return int(cands[pool[np.argmin(value[pool])]])
    return int(cands[np.argmin(value)])


def reach_choice(model: StepModel, ref_pos: FloatArray, eps: float,
                 warm: WarmStart | None = None, goal_digest: str = "") -> int:
    """Step at which the start reaches w1 (-1 none).

    The first step where the reference plan is within ``ε`` of w1; failing that, the
    previous plan's reach step shifted by one (the completion LP moves the positions
    the few centimetres the measured state differs by), when it was for the same w1.
    """
    if model.mode == StepMode.SINGLE:
        return -1
    ks = np.flatnonzero(model.g >= 0)
    if ks.size == 0:
        return -1
    close = np.max(np.abs(ref_pos[ks] - model.w1), axis=1) <= eps
    if close.any():
        return int(ks[np.argmax(close)])
    dist = np.max(np.abs(ref_pos[ks] - model.w1), axis=1)
    if warm is not None and warm.reach_step >= 2 and warm.goal_digest == goal_digest:
        k = warm.reach_step - 1
        if model.g[k] >= 0 and np.max(np.abs(ref_pos[k] - model.w1)) <= 3.0 * eps:
            return int(k)
    # w1 has just come within reach: try the closest approach if the LP can bend to it.
    best = int(np.argmin(dist))
    if dist[best] <= 2.0 * eps + 0.5 * model.reach_accel * model.dt ** 2:
        return int(ks[best])
    return -1


def warm_start_values(model: StepModel, inp: StepInput, ref: Reference
                      ) -> tuple[IntArray, FloatArray, int, int]:
    """Values of every integer column for the MIP start.

    Returns ``(columns, values, reach_step, cost_row)``.
    """
    milp = model.milp
    if milp is None:
        return np.zeros(0, dtype=np.int64), np.zeros(0), -1, -1
    pos = ref.positions
    k_reach = reach_choice(model, pos, inp.options.planning_tolerance(inp.limits.a_max), inp.warm,
                           inp.goals[0].cost_map.digest)
    lam = choose_cost_point(model, inp, pos, k_reach >= 1)
    x_opt = (model.lam_x[lam] if lam >= 0
             else (model.w1 if model.mode == StepMode.FINAL else None))
    prefer = None if inp.warm is None else previous_faces(inp.warm, inp.obstacles.keys,
                                                           model.horizon)
    faces = pick_faces(model, pos, x_opt, prefer)
    values = np.zeros(milp.n_cols)
    if k_reach >= 1:
        values[model.g[k_reach]] = 1.0
    if lam >= 0:
        values[model.lam_col[lam]] = 1.0
    chosen = faces[faces >= 0]
    cols = model.sep.f_col[chosen]
    values[cols[cols >= 0]] = 1.0
    idx = np.flatnonzero(milp.integer).astype(np.int64)
    return idx, values[idx], k_reach, lam
