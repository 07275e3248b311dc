"""One receding-horizon step: MILP → incumbent at budget → corridor QP → brake.

:func:`plan_step` is a pure function of its :class:`~planner.horizon.types.StepInput`
(and of the wall clock only through the optional ``clock`` and HiGHS's time
time_limit_s): call it once per ``Δt`` with the measured state and the previous result's
:meth:`~planner.horizon.types.StepResult.warm_start`, fly ``result.setpoint``.

Order of resort (architecture.md):

1. HiGHS on the step MILP (:mod:`planner.horizon.model`), with the shifted previous
   solution as MIP start, time limit = ``options.budget_s`` less build time. Solved to its gap:
   ``OPTIMAL``; stopped at the limit with a solution: ``INCUMBENT``. With terrain
   floors (:mod:`planner.horizon.floors`), a model HiGHS proves infeasible is built
   and solved again without them, in what is left of the budget. A plan that breaks
   its arrival promise or whose first step is idle is solved again under the
   liveness rules (:mod:`planner.horizon.liveness`), also in what is left.
2. No solution (infeasible, or nothing by the time limit): the OSQP QP on the corridor
   of the shifted previous binaries (:mod:`planner.horizon.corridor`): ``CORRIDOR``,
   only when its rolled-out plan keeps out of every obstacle and every other UAV's
   ``d_sep`` box (:func:`~planner.horizon.corridor.plan_conflict`).
3. That fails too, or the corridor plan would hit something: brake along ``-v`` at
   ``a_max`` to a stop: ``BRAKE``; the note says why.

Whatever the resort, the plan is checked finite and the setpoint is clipped to
the limits last (:func:`~planner.horizon.brake.sanitise_setpoint`).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import NDArray

from planner.geometry import EPS
from planner.highs import MilpRun, run_highs
from planner.horizon.brake import brake_plan, sanitise_setpoint
from planner.horizon.corridor import W_TRACK, W_TRACK_BRAKE, CorridorFaces, corridor_plan
from planner.horizon.liveness import (
    is_idle,
    keeps_promise,
    promise_weight,
    promised_step,
    with_earliness,
    with_promise,
)
from planner.horizon.model import (
    KIND_LOS,
    KIND_TRAJ,
    KIND_UAV,
    Decoded,
    StepModel,
    build_step_model,
    decode,
)
from planner.horizon.prune import boxes_overlap, expand_faces, inside_depth, segments_hit
from planner.horizon.reference import Reference, shifted_plan
from planner.horizon.separation import box_faces, box_offsets
from planner.horizon.types import (
    Binaries,
    PlanStatus,
    StepInput,
    StepResult,
    Timings,
)
from planner.horizon.warm import (
    aimed_plan,
    choose_cost_point,
    pick_faces,
    previous_faces,
    reach_choice,
    warm_start_values,
)

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

Clock = Callable[[], float]


def plan_step(inp: StepInput, clock: Clock | None = None) -> StepResult:
    """Plan one step. ``clock`` (seconds, monotonic) only measures build time and totals.

    Without a clock HiGHS gets the whole budget and only solver-reported times are
    filled in. The result's ``to_dict(include_timings=False)`` is then a pure
    function of ``inp`` whenever the MILP was not cut short by its time limit.
    """
    t0 = clock() if clock is not None else None
    ref = shifted_plan(inp)
    tried = _try_milp(inp, ref, clock, t0)
    if (tried.result is None and tried.model.z_floor is not None
            and (tried.run is None or tried.run.infeasible)):
        # The terrain floors only ever remove plans (planner.horizon.floors): when they
        # leave none, the exact model decides, in what is left of the budget.
        inp = replace(inp, options=replace(inp.options, terrain_exact_segments=None))
        tried = _try_milp(inp, ref, clock, t0)
    if tried.result is not None:
        return tried.result
    return _fallback(inp, tried.model, ref, tried.run, tried.note, tried.warm_given, clock,
                     t0, tried.build_s, tried.time_limit_s)


@dataclass(frozen=True)
class _Tried:
    """One build and solve of the step MILP: a result when it gave a usable plan."""

    result: StepResult | None
    model: StepModel
    run: MilpRun | None
    note: str
    warm_given: bool
    build_s: float | None
    time_limit_s: float


def _try_milp(inp: StepInput, ref: Reference | None, clock: Clock | None,
              t0: float | None) -> _Tried:
    o = inp.options
    model = build_step_model(inp, ref)
    start_idx = start_val = None
    if model.milp is not None and o.use_warm_start:
        start_ref = ref if ref is not None else aimed_plan(inp, model)
        start_idx, start_val, _, _ = warm_start_values(model, inp, start_ref)
    warm_given = start_idx is not None
    t_built = clock() if clock is not None else None
    build_s = None if t0 is None or t_built is None else t_built - t0
    time_limit_s = o.budget_s - (build_s or 0.0)
    run: MilpRun | None = None
    note = model.infeasible
    if model.milp is not None:
        run = run_highs(model.milp, time_limit_s=time_limit_s, mip_rel_gap=o.mip_rel_gap,
                        seed=o.seed, start_idx=start_idx, start_val=start_val)
        if run.x is not None:
            dec = decode(model, run.x)
            model, run, dec = _keep_live(inp, model, ref, run, dec, time_limit_s, start_idx,
                                         start_val)
            if _plan_ok(inp, dec.positions):
                return _Tried(_milp_result(inp, model, run, dec, warm_given, clock, t0,
                                           build_s, time_limit_s),
                              model, run, "", warm_given, build_s, time_limit_s)
            note = "MILP plan failed the final collision check"
        else:
            note = f"MILP: {run.highs_status}"
    return _Tried(None, model, run, note, warm_given, build_s, time_limit_s)


# ----------------------------------------------------------------------------- MILP


def _keep_live(inp: StepInput, model: StepModel, ref: Reference | None, run: MilpRun,
               dec: Decoded, time_limit_s: float, start_idx: IntArray | None,
               start_val: FloatArray | None) -> tuple[StepModel, MilpRun, Decoded]:
    """The liveness rules (:mod:`planner.horizon.liveness`), lazily. A plan that reaches
    w1 later than the shifted previous plan does, or whose first step is idle, is
    solved again in what is left of the budget: with the promise row; and, when idle,
    with sample ``N - 1``'s time-to-go priced and without terrain floors."""
    k = promised_step(inp, model, ref)
    idle = is_idle(inp, dec.positions)
    left = time_limit_s - run.run_time_s
    if (keeps_promise(dec.reach_step, k) and not idle) or left <= 0.0:
        return model, run, dec
    again_inp, again = inp, model
    if idle and model.z_floor is not None:
        exact = replace(inp, options=replace(inp.options, terrain_exact_segments=None))
        rebuilt = build_step_model(exact, ref)
        if rebuilt.milp is not None:
            again_inp, again = exact, rebuilt
            start_idx = start_val = None
            if ref is not None and inp.options.use_warm_start:
                start_idx, start_val, _, _ = warm_start_values(again, exact, ref)
            k = promised_step(exact, again, ref)
    if idle and again.X.size:
        again = with_earliness(again, inp.limits.v_max)
    if k >= 1:
        again = with_promise(again, k, promise_weight(again_inp, again))
    assert again.milp is not None
    o = inp.options
    res = run_highs(again.milp, time_limit_s=left, mip_rel_gap=o.mip_rel_gap, seed=o.seed,
                    start_idx=start_idx, start_val=start_val)
    x = res.x
    if x is None:
        return model, run, dec
    return again, replace(res, run_time_s=run.run_time_s + res.run_time_s), decode(again, x)


def _milp_result(inp: StepInput, model: StepModel, run: MilpRun, dec: Decoded,
                 warm_given: bool, clock: Clock | None, t0: float | None,
                 build_s: float | None, time_limit_s: float) -> StepResult:
    sep = model.sep
    rows = dec.pair_face
    has = rows >= 0
    kind = sep.kind[has]
    slot = sep.slot[has]
    item = sep.item[has]
    face = sep.f_local[rows[has]]
    tr = kind == KIND_TRAJ
    lo = kind == KIND_LOS
    ua = kind == KIND_UAV
    cmap = cpt = -1
    cost_digest = ""
    if dec.lam_index >= 0:
        cmap = int(model.lam_map[dec.lam_index])
        cpt = int(model.lam_point[dec.lam_index])
        cost_digest = inp.goals[cmap].cost_map.digest
    binaries = Binaries(
        traj_k=slot[tr], traj_obstacle=item[tr], traj_face=face[tr],
        los_m=slot[lo], los_obstacle=item[lo], los_face=face[lo],
        uav_k=slot[ua], uav_other=item[ua], uav_face=face[ua],
        reach_step=dec.reach_step, cost_map=cmap, cost_point=cpt,
    )
    status = PlanStatus.OPTIMAL if run.optimal else PlanStatus.INCUMBENT
    setpoint = sanitise_setpoint(dec.velocities[1], dec.accelerations[0], inp.limits)
    return StepResult(
        status=status, positions=dec.positions, velocities=dec.velocities,
        accelerations=dec.accelerations, setpoint=setpoint, dt=inp.options.dt,
        objective=run.objective, mip_gap=run.gap, mip_status=run.highs_status, nodes=run.nodes,
        binaries=binaries, reach_step=dec.reach_step, cost_point=dec.cost_point,
        goal_digest=inp.goals[0].cost_map.digest, cost_digest=cost_digest,
        size=model.size, size_unpruned=model.size_unpruned, warm_start_given=warm_given,
        warm_start_accepted=run.start_accepted,
        recovery=dec.recovery, note="" if run.optimal else "stopped at the time limit",
        timings=_timings(clock, t0, build_s, run.run_time_s, None, time_limit_s),
    )


def _plan_ok(inp: StepInput, pos: FloatArray) -> bool:
    """Finite, and no planned segment enters an obstacle the vehicle is not already inside."""
    if not np.all(np.isfinite(pos)):
        return False
    obs = inp.obstacles
    if len(obs) == 0:
        return True
    inside = inside_depth(obs, inp.position) > EPS
    seg_lo = np.minimum(pos[:-1], pos[1:])
    seg_hi = np.maximum(pos[:-1], pos[1:])
    near = boxes_overlap(seg_lo, seg_hi, obs.lo, obs.hi) & ~inside[None, :]
    si, oi = np.nonzero(near)
    if si.size == 0:
        return True
    return not bool(np.any(segments_hit(obs, oi, pos[si], pos[si + 1])))


# ----------------------------------------------------------------------------- fallback


def _fallback(inp: StepInput, model: StepModel, ref: Reference | None, run: MilpRun | None,
              note: str, warm_given: bool, clock: Clock | None, t0: float | None,
              build_s: float | None, time_limit_s: float) -> StepResult:
    o = inp.options
    lim = inp.limits
    track = W_TRACK
    if ref is None:
        ref = Reference(*brake_plan(inp.position, inp.velocity, lim, o.dt, o.horizon))
        track = W_TRACK_BRAKE
    prefer = None if inp.warm is None else previous_faces(inp.warm, inp.obstacles.keys,
                                                           o.horizon)
    if model.milp is not None:
        faces, pairs = _model_faces(model, ref, prefer)
        k_reach = reach_choice(model, ref.positions, o.planning_tolerance(lim.a_max), inp.warm,
                               inp.goals[0].cost_map.digest)
        lam = choose_cost_point(model, inp, ref.positions, k_reach >= 1)
        x_goal = model.lam_x[lam] if lam >= 0 else model.w1
    else:
        faces, pairs = _geometric_faces(inp, ref.positions, prefer)
        lam = -1
        x_goal = inp.goals[0].position
    cp = corridor_plan(inp, ref.positions, faces, x_goal, track, model.z_floor)
    qp_s = None
    if cp is not None and cp.conflict:
        # No plan in this corridor keeps clear from here: say so, and brake.
        qp_s = cp.run_time
        note = f"{note}; corridor plan {cp.conflict}" if note else f"corridor plan {cp.conflict}"
        cp = None
    if cp is not None and np.all(np.isfinite(cp.positions)):
        status = PlanStatus.CORRIDOR
        pos, vel, acc = cp.positions, cp.velocities, cp.accelerations
        recovery = cp.slack
        qp_s = cp.run_time
        note = f"{note}; corridor QP {cp.status}" if note else f"corridor QP {cp.status}"
    else:
        status = PlanStatus.BRAKE
        pos, vel, acc = brake_plan(inp.position, inp.velocity, lim, o.dt, o.horizon)
        recovery = 0.0
        if qp_s is None:
            note = f"{note}; corridor QP failed" if note else "corridor QP failed"
        note = f"{note}: braking"
    kind, slot, item, face = pairs
    tr = kind == KIND_TRAJ
    ua = kind == KIND_UAV
    reach = -1
    d_inf = np.max(np.abs(pos[1:] - inp.goals[0].position), axis=1)
    if not (inp.final is False and len(inp.goals) == 1) and np.any(d_inf <= o.waypoint_tolerance):
        reach = int(np.argmax(d_inf <= o.waypoint_tolerance)) + 1
    cmap = cpt = -1
    cost_digest = ""
    if lam >= 0 and status == PlanStatus.CORRIDOR:
        cmap = int(model.lam_map[lam])
        cpt = int(model.lam_point[lam])
        cost_digest = inp.goals[cmap].cost_map.digest
    binaries = Binaries(traj_k=slot[tr], traj_obstacle=item[tr], traj_face=face[tr],
                        uav_k=slot[ua], uav_other=item[ua], uav_face=face[ua],
                        reach_step=reach, cost_map=cmap, cost_point=cpt)
    setpoint = sanitise_setpoint(vel[1], acc[0], lim)
    return StepResult(
        status=status, positions=pos, velocities=vel, accelerations=acc, setpoint=setpoint,
        dt=o.dt, objective=None, mip_gap=None, mip_status="" if run is None else run.highs_status,
        nodes=0 if run is None else run.nodes, binaries=binaries, reach_step=reach,
        cost_point=x_goal.copy() if status == PlanStatus.CORRIDOR else None,
        goal_digest=inp.goals[0].cost_map.digest, cost_digest=cost_digest,
        size=model.size, size_unpruned=model.size_unpruned, warm_start_given=warm_given,
        warm_start_accepted=run is not None and run.start_accepted,
        recovery=recovery, note=note,
        timings=_timings(clock, t0, build_s, None if run is None else run.run_time_s, qp_s,
                         time_limit_s if model.milp is not None else None),
    )


def _model_faces(model: StepModel, ref: Reference, prefer: IntArray | None
                 ) -> tuple[CorridorFaces, tuple[IntArray, ...]]:
    sep = model.sep
    choice = pick_faces(model, ref.positions, None, prefer)
    use = (choice >= 0) & (sep.kind != KIND_LOS)
    rows = choice[use]
    faces = CorridorFaces(sep.slot[use], sep.f_a[rows], sep.f_b0[rows], sep.f_b1[rows])
    return faces, (sep.kind[use], sep.slot[use], sep.item[use], sep.f_local[rows])


def _geometric_faces(inp: StepInput, pos: FloatArray, prefer: IntArray | None
                     ) -> tuple[CorridorFaces, tuple[IntArray, ...]]:
    """Faces for the corridor when no model could be built: from the reference plan alone."""
    o = inp.options
    n = o.horizon
    d = inp.dim
    r = o.dt * inp.limits.v_max
    seg_lo = np.minimum(pos[:-1], pos[1:]) - r
    seg_hi = np.maximum(pos[:-1], pos[1:]) + r
    ks: list[IntArray] = []
    a_l: list[FloatArray] = []
    b0_l: list[FloatArray] = []
    b1_l: list[FloatArray] = []
    kind_l: list[IntArray] = []
    item_l: list[IntArray] = []
    face_l: list[IntArray] = []
    obs = inp.obstacles
    if len(obs):
        si, oi = np.nonzero(boxes_overlap(seg_lo, seg_hi, obs.lo, obs.hi))
        owner, fidx, local = expand_faces(obs, oi)
        a = obs.A[fidx]
        b = obs.b[fidx]
        k_f = si[owner]
        score = np.minimum(np.einsum("ij,ij->i", a, pos[k_f]) - b,
                           np.einsum("ij,ij->i", a, pos[k_f + 1]) - b)
        if prefer is not None:
            score[prefer[k_f, oi[owner]] == local] += 1e9
        best = _best_per_owner(owner, score, si.size)
        ks.append(si)
        a_l.append(a[best])
        b0_l.append(b[best])
        b1_l.append(b[best])
        kind_l.append(np.full(si.size, KIND_TRAJ))
        item_l.append(oi)
        face_l.append(local[best])
    if inp.d_sep > 0.0:
        eye = box_faces(d)
        for j, other in enumerate(inp.others):
            q = other.positions
            n_seg = min(n, q.shape[0] - 1)
            if n_seg <= 0:
                continue
            b = box_offsets(q[:n_seg + 1], inp.d_sep)
            own = pos[:n_seg + 1] @ eye.T
            f = np.argmax(np.minimum(own[:-1] - b[:-1], own[1:] - b[1:]), axis=1)
            k = np.arange(n_seg)
            ks.append(k)
            a_l.append(eye[f])
            b0_l.append(b[k, f])
            b1_l.append(b[k + 1, f])
            kind_l.append(np.full(n_seg, KIND_UAV))
            item_l.append(np.full(n_seg, j))
            face_l.append(f)
    if not ks:
        e = np.zeros(0, dtype=np.int64)
        return CorridorFaces(e, np.zeros((0, d)), np.zeros(0), np.zeros(0)), (e, e, e, e)
    k_all = np.concatenate(ks).astype(np.int64)
    faces = CorridorFaces(k_all, np.vstack(a_l), np.concatenate(b0_l), np.concatenate(b1_l))
    return faces, (np.concatenate(kind_l).astype(np.int64), k_all,
                   np.concatenate(item_l).astype(np.int64),
                   np.concatenate(face_l).astype(np.int64))


def _best_per_owner(owner: IntArray, score: FloatArray, n: int) -> IntArray:
    if n == 0:
        return np.zeros(0, dtype=np.int64)
    order = np.lexsort((-score, owner))
    first = np.concatenate([[True], owner[order][1:] != owner[order][:-1]])
    best = np.empty(n, dtype=np.int64)
    best[owner[order][first]] = order[first]
    return best


def _timings(clock: Clock | None, t0: float | None, build_s: float | None,
             milp_s: float | None, qp_s: float | None, time_limit_s: float | None) -> Timings:
    total = None
    if clock is not None and t0 is not None:
        total = clock() - t0
    return Timings(build_s=build_s, milp_s=milp_s, corridor_s=qp_s, total_s=total,
                   time_limit_s=time_limit_s)
