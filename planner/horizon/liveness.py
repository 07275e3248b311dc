"""Liveness: why a UAV cannot hover for ever below its waypoint.

**The stall.** The step objective (formulation.md §3, eq. 21 made consistent) prices
the route left after the horizon from ``p_N`` only: ``(l_line + c_opt)/v_max``, or
the arrival time once w1 is within the horizon. Two plans that end at the same
``p_N`` cost the same time whatever they do before, and the plan "hold one step,
then fly what the previous plan flew" ends where that plan ends whenever ``p_N`` is
held in place: by w1's ε-box, by a terrain floor (:mod:`planner.horizon.floors`),
by the end of the search tube. With ``α = 0`` it ties; with an altitude penalty
``α Σ_k (z_k - z_ref)`` it is *cheaper* (one more step low, ``α (z_N - z_0)``
less), and more generally any climb the route needs is cheaper just beyond the
horizon, where it costs nothing. Optimal at every step, such a plan never starts:
random missions over hills stalled in one case in ten at ``α = 0.02-0.1`` and in
most at ``α = 1``. Three rules, each a row or a column of the step MILP, close it.

**1. The penalty is time-consistent** (:func:`planner.horizon.model.altitude_cap`).
Only the metres above the altitude the route in view needs are penalised,
``α Σ_k max(0, z_k - z_α)`` with ``z_α = max(z_ref, z_w1, z_w2)``. Every plan whose
samples stay at or below ``z_α`` then costs its time-to-go alone, the α = 0
objective, so no climb the route needs is worth deferring; and a hill taller than
the route is still flown around when ``α`` is large (paper Figure 9, where the goal
is low and the hill is not).

**2. A promised arrival never slips** (:func:`promised_step`, :func:`with_promise`).
Let ``k*`` be the step at which the shifted previous plan (the *witness*,
:func:`planner.horizon.reference.shifted_plan`) is inside w1's ε-box,
``|p_k - w1|_∞ <= ε``. The step gets one row and one slack column

    Σ_{k <= k*} g_k + s >= 1,     s >= 0,  cost W s                      (promise)

with ``g_k`` the reach binaries of eqs. 19-20, and ``W`` (:func:`promise_weight`)
larger than the spread of every other term of the objective over the step's search
boxes. Suppose the plan flown at time ``t`` reaches w1 at step ``k ≥ 1``. At
``t + Δt`` the witness reaches it at ``k - 1`` and is feasible: it lies in the search
tube, which is centred on it (:func:`planner.horizon.reach.tube_boxes`), and keeps
the faces the previous plan kept. So ``s = 0`` is attainable, every plan with
``s > 0`` costs more than the witness, and the new optimum (or any incumbent better
than the witness, which is HiGHS's MIP start) reaches w1 by ``k - 1``. By induction
the promise counts down ``k, k - 1, …, 1``: w1 is reached within ``k`` steps of the
first plan that reaches it, and the navigator moves on to the next waypoint.

**3. An idle first step is not accepted as it is** (:func:`is_idle`,
:func:`with_earliness`). Before w1 is within the horizon a held ``p_N`` (a terrain
floor over a low waypoint, say) still ties every departure time. A plan whose first
step leaves the vehicle where it is, away from w1, is solved again without terrain
floors (the floors only ever remove plans: without them the held ``p_N`` is free
again) and with the time-to-go of sample ``N - 1`` priced as well,
``l' >= u_m . (x_opt - p_{N-1})`` at ``1/v_max``: of two plans ending at the same
``p_N`` the one that gets there a step sooner is strictly cheaper, so "go now" wins
the tie that "wait" used to win. A plan that must wait (another UAV in the way) still
waits: the rule changes the price of waiting, not what is feasible.

**Why the vehicle cannot stall.** Far from w1, ``p_N`` is not held, and a deferred plan
ends a step short of the undeferred one, ``Δt |v_N| / v_max`` more time-to-go for no
gain below ``z_α`` (rule 1); where ``p_N`` is held, rule 3 makes the deferral cost
that step; once a plan reaches w1, rule 2 brings the vehicle there in at most ``N``
steps. So from every state the planner accepts, each waypoint is reached and the
route completes. The property test (tests/test_horizon_liveness.py: 104 random
missions over random DEMs, α = 0, 0.02, 0.1 and 1) and ``bench/horizon.py`` measure
it; without the three rules 48 of the test's 104 missions do not complete.

**Limits, honestly.** Rule 2 holds only as far as the witness is feasible: the measured
state must be the planned one (in simulation it is; a real vehicle's few centimetres
are absorbed by the slack, which then lets the promise slip by a step rather than fail
the MILP), and the witness's last, extended segment must be clear. Rule 3's price is
one time-to-go against the altitude above ``z_α``, so with a large ``α`` a climb
*above* the route (a ridge with no way round) can still be deferred while its
penalty exceeds the step it saves. Rules 2 and 3 are enforced lazily
(:mod:`planner.horizon.step`): a step whose optimum keeps the promise and moves is
solved once, exactly as without them (an optimum of the relaxation that satisfies
the extra rows is an optimum with them); only the others are solved again, from the
same MIP start, in what is left of the budget, and a step cut short by its budget
keeps what HiGHS found.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import scipy.sparse as sp
from numpy.typing import NDArray

from planner.horizon.limits import directions
from planner.horizon.model import StepMode, StepModel
from planner.horizon.reference import Reference
from planner.horizon.sparse import INF, Assembled
from planner.horizon.types import MilpSize, StepInput

FloatArray = NDArray[np.float64]


def promised_step(inp: StepInput, model: StepModel, ref: Reference | None) -> int:
    """``k*``: the step by which the new plan must reach w1 (-1: no promise).

    The first step ``k >= 1`` at which the witness ``ref`` is within the planning
    tolerance of w1; failing that, the previous plan's reach step less one when it
    was for the same w1 and the witness passes within ``3 ε`` then (the measured state
    differs from the planned one by centimetres). Only where ``g_k`` columns exist.
    """
    if model.milp is None or model.mode == StepMode.SINGLE or ref is None:
        return -1
    ks = np.flatnonzero(model.g >= 0)
    if ks.size == 0:
        return -1
    eps = inp.options.planning_tolerance(inp.limits.a_max)
    dist = np.max(np.abs(ref.positions[1:] - model.w1), axis=1)
    inside = np.flatnonzero(dist <= eps) + 1
    k = int(inside[0]) if inside.size else -1
    w = inp.warm
    if (k < 0 and w is not None and w.reach_step >= 2
            and w.goal_digest == inp.goals[0].cost_map.digest
            and dist[w.reach_step - 2] <= 3.0 * eps):
        k = w.reach_step - 1
    if k < 1 or not np.any(ks <= k):
        return -1
    return k


def keeps_promise(reach_step: int, k: int) -> bool:
    """Whether a plan that reaches w1 at ``reach_step`` (-1: not) keeps promise ``k``."""
    return k < 1 or 1 <= reach_step <= k


def promise_weight(inp: StepInput, model: StepModel) -> float:
    """``W``: more than the spread of every other objective term over the search boxes.

    Time: at most ``N Δt + v_max/(2 a_max)`` plus twice the terminal line across the
    hull of ``p_N``'s box and the cost points (once more for :func:`with_earliness`),
    their largest cost and the route after w1, over ``v_max``; altitude:
    ``α Σ_k (z_hi - z_lo)``; smoothing: ``ρ N d a_max``; plus the recovery weight (a
    slack's price is never worth a broken promise either).
    """
    o = inp.options
    lim = inp.limits
    r = model.reach
    n = model.horizon
    x = model.lam_x if model.lam_x.size else model.w1[None, :]
    hull = np.maximum(r.p_hi[n], x.max(axis=0)) - np.minimum(r.p_lo[n], x.min(axis=0))
    c_max = float(model.lam_c.max()) if model.lam_c.size else 0.0
    time = (n * o.dt + lim.v_max / (2.0 * lim.a_max)
            + (2.0 * float(np.linalg.norm(hull)) + c_max + inp.route_distance) / lim.v_max)
    alt = 0.0
    if model.dim == 3:
        alt = o.altitude_weight * float(np.sum(r.p_hi[1:, 2] - r.p_lo[1:, 2]))
    smooth = o.smoothing * n * model.dim * lim.a_max
    return o.recovery_weight + time + alt + smooth + 1.0


def with_promise(model: StepModel, k: int, weight: float) -> StepModel:
    """``model`` with the promise row ``Σ_{j <= k} g_j + s >= 1`` and its slack ``s``
    (cost ``weight``) appended last, so every column and row index stays valid."""
    milp = model.milp
    assert milp is not None
    ks = np.flatnonzero(model.g >= 0)
    g_cols = model.g[ks[ks <= k]]
    n_cols = milp.n_cols + 1
    row = sp.csr_matrix((np.ones(g_cols.size + 1), (np.zeros(g_cols.size + 1, dtype=np.int64),
                                                    np.append(g_cols, milp.n_cols))),
                        shape=(1, n_cols))
    mat = sp.vstack([sp.hstack([milp.matrix, sp.csc_matrix((milp.n_rows, 1))]), row],
                    format="csc")
    mat.sort_indices()
    out = Assembled(
        cost=np.append(milp.cost, weight), col_lo=np.append(milp.col_lo, 0.0),
        col_hi=np.append(milp.col_hi, INF), integer=np.append(milp.integer, False),
        offset=milp.offset, matrix=mat, row_lo=np.append(milp.row_lo, 1.0),
        row_hi=np.append(milp.row_hi, INF),
    )
    size = MilpSize(out.n_cols, int(out.integer.sum()), out.n_rows, int(out.matrix.nnz))
    return replace(model, milp=out, size=size)


def is_idle(inp: StepInput, positions: FloatArray) -> bool:
    """The plan's first step leaves the vehicle where it is (less than a twentieth of
    the ``a_max Δt²/2`` a step from rest can move it) while w1 is not reached."""
    o = inp.options
    if np.max(np.abs(inp.position - inp.goals[0].position)) <= o.waypoint_tolerance:
        return False
    moved = float(np.max(np.abs(positions[1] - positions[0])))
    return moved <= 0.025 * inp.limits.a_max * o.dt * o.dt


def with_earliness(model: StepModel, v_max: float, weight: float = 1.0) -> StepModel:
    """``model`` with the time-to-go of sample ``N - 1`` priced too: a column
    ``l' >= u_m . (x_opt - p_{N-1})`` (the terminal line's polygonal norm, eq. 17)
    of cost ``weight / v_max``, appended last.

    Of two plans that end at the same ``p_N`` the one that gets there sooner is then
    the cheaper: the tie that lets a held ``p_N`` (a terrain floor, the end of the
    search tube) make "hold now, go later" optimal at every step is broken.
    """
    milp = model.milp
    assert milp is not None and model.X.size
    n, d = model.horizon, model.dim
    U = directions(d, model.speed_sides)
    nu = U.shape[0]
    col = milp.n_cols
    cols = np.column_stack([np.full(nu, col), np.broadcast_to(model.P[n - 1], (nu, d)),
                            np.broadcast_to(model.X, (nu, d))]) if n > 1 else None
    if cols is None:  # N = 1: p_0 is data
        return model
    vals = np.column_stack([np.ones(nu), U, -U])
    rows = np.repeat(np.arange(nu), 2 * d + 1)
    mask = vals.ravel() != 0.0
    block = sp.csr_matrix((vals.ravel()[mask], (rows[mask], cols.ravel()[mask])),
                          shape=(nu, col + 1))
    mat = sp.vstack([sp.hstack([milp.matrix, sp.csc_matrix((milp.n_rows, 1))]), block],
                    format="csc")
    mat.sort_indices()
    out = Assembled(
        cost=np.append(milp.cost, weight / v_max), col_lo=np.append(milp.col_lo, 0.0),
        col_hi=np.append(milp.col_hi, INF), integer=np.append(milp.integer, False),
        offset=milp.offset, matrix=mat, row_lo=np.append(milp.row_lo, np.zeros(nu)),
        row_hi=np.append(milp.row_hi, np.full(nu, INF)),
    )
    size = MilpSize(out.n_cols, int(out.integer.sum()), out.n_rows, int(out.matrix.nnz))
    return replace(model, milp=out, size=size)
