"""The fallback: an OSQP QP on the corridor fixed by the shifted previous binaries.

With every obstacle's face fixed per segment (the binaries of the shifted
previous plan, or the face the reference plan is farthest beyond) the feasible
set is convex. The QP, in the accelerations ``a_0 .. a_{N-1}`` only (positions
and velocities are linear in them through eq. 9):

    min  w_track Σ_k |p_k - p̂_k|² + w_goal |p_N - x_goal|² + w_acc Σ|a_k|²
         + w_jerk Σ|a_{k+1} - a_k|² + W Σ s + w_s Σ s²
    s.t. inscribed speed and acceleration polytopes, climb and descent (hard),
         a_f . p_k + s_pair >= b_f + δ on both ends of each segment (soft),
         z_k + s_k >= floor_z (soft), s >= 0

``p̂`` is the reference plan (shifted previous plan or a brake plan), ``x_goal``
the cost point to reach towards. Slack makes it always feasible unless the
initial velocity itself cannot be brought within the limits; then the caller
brakes. The result is rolled out again with :func:`~planner.horizon.brake.safe_rollout`
so dynamics and limits hold exactly whatever OSQP's tolerance.

What the corridor plan guarantees is checked on those rolled-out positions, not
taken from the slack (:func:`plan_conflict`): every segment stays out of every
(enlarged) obstacle the vehicle is not already inside, and the relative segment
to every other UAV stays out of its ``d_sep`` box (between samples too). When the
soft faces had to give (no such plan in this corridor: a vehicle too fast to stop
before a wall, a peer it cannot dodge), the plan says what it would hit in
``CorridorPlan.conflict`` and the caller brakes instead.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import osqp
import scipy.sparse as sp
from numpy.typing import NDArray

from planner.geometry import EPS
from planner.horizon.brake import safe_rollout
from planner.horizon.keep_in import corridor_rows
from planner.horizon.limits import polygon_rows
from planner.horizon.prune import boxes_overlap, inside_depth, segments_hit
from planner.horizon.types import StepInput

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

W_TRACK = 1.0
W_TRACK_BRAKE = 0.01
W_GOAL = 0.3
W_ACC = 0.05
W_JERK = 0.2
W_SLACK_SQ = 100.0


@dataclass(frozen=True, eq=False)
class CorridorFaces:
    """Which half-space each (segment, item) must stay in: ``a . p >= b`` at both ends."""

    k: IntArray
    """Segment index (ends ``p_k`` and ``p_{k+1}``)."""
    a: FloatArray
    b0: FloatArray
    b1: FloatArray


@dataclass(frozen=True, eq=False)
class CorridorPlan:
    positions: FloatArray
    velocities: FloatArray
    accelerations: FloatArray
    slack: float
    """Total slack [m] the QP needed (0: the corridor was respected)."""
    status: str
    run_time: float
    """OSQP's own setup + solve time [s]."""
    conflict: str = ""
    """What the rolled-out plan would hit (:func:`plan_conflict`); empty when it is safe."""


def _floors(inp: StepInput, z_floor: FloatArray | None, n: int) -> FloatArray | None:
    """Floor of samples 1..N: the ground floor and the terrain floors, None without any."""
    if inp.dim != 3 or (inp.floor_z is None and z_floor is None):
        return None
    floor = np.full(n, -np.inf if inp.floor_z is None else float(inp.floor_z))
    if z_floor is not None:
        floor = np.maximum(floor, z_floor[1:])
    return floor


def _condensed(n: int, d: int, dt: float) -> tuple[FloatArray, FloatArray]:
    """``v_k = v0 + Mv[k] a`` (k = 1..N) and ``p_k = p0 + k dt v0 + Mp[k] a``."""
    mv = np.zeros((n, n))
    mp = np.zeros((n, n))
    for k in range(1, n + 1):
        j = np.arange(k)
        mv[k - 1, j] = dt
        mp[k - 1, j] = dt * dt * (k - j - 0.5)
    eye = np.eye(d)
    kv = np.asarray(np.kron(mv, eye), dtype=np.float64)
    kp = np.asarray(np.kron(mp, eye), dtype=np.float64)
    return kv, kp


def corridor_plan(inp: StepInput, ref_pos: FloatArray, faces: CorridorFaces,
                  x_goal: FloatArray, track_weight: float = W_TRACK,
                  z_floor: FloatArray | None = None) -> CorridorPlan | None:
    """Solve the corridor QP; None when OSQP finds it infeasible or returns no number.

    ``track_weight``: how much the reference counts (small when it is only a brake plan).
    ``z_floor``: (N+1,) per-sample floors (the model's terrain floors, -inf where none),
    kept like the ground floor: softly, on top of ``floor_z``.
    """
    o = inp.options
    n = o.horizon
    d = inp.dim
    h = o.dt
    lim = inp.limits
    p0 = inp.position
    v0 = inp.velocity
    nv = n * d
    mv, mp = _condensed(n, d, h)
    kk = np.repeat(np.arange(1, n + 1), d)
    base_p = np.tile(p0, n) + kk * h * np.tile(v0, n)
    base_v = np.tile(v0, n)
    n_s = faces.k.size
    floor = _floors(inp, z_floor, n)
    n_f = n if floor is not None else 0
    nx = nv + n_s + n_f

    # Objective.
    w = np.full(nv, track_weight)
    w[-d:] += W_GOAL
    target = np.where(np.arange(nv) >= nv - d,
                      (track_weight * ref_pos[1:].ravel() + W_GOAL * np.tile(x_goal, n)) / w,
                      ref_pos[1:].ravel())
    hp = mp.T @ (w[:, None] * mp)
    qp = mp.T @ (w * (base_p - target))
    dmat = np.zeros((nv - d, nv))
    if n > 1:
        dmat[:, :nv - d] -= np.eye(nv - d)
        dmat[:, d:] += np.eye(nv - d)
    ha = W_ACC * np.eye(nv) + W_JERK * dmat.T @ dmat
    P = np.zeros((nx, nx))
    P[:nv, :nv] = hp + ha
    P[nv:, nv:] = W_SLACK_SQ * np.eye(n_s + n_f)
    q = np.zeros(nx)
    q[:nv] = qp
    q[nv:] = o.corridor_slack_weight

    # Constraints.
    blocks: list[FloatArray] = []
    lo: list[FloatArray] = []
    hi: list[FloatArray] = []
    U, vr = polygon_rows(d, o.speed_sides, lim.v_max)
    for k in range(n):
        rows = np.zeros((U.shape[0], nx))
        rows[:, :nv] = U @ mv[k * d:(k + 1) * d]
        blocks.append(rows)
        lo.append(np.full(U.shape[0], -np.inf))
        hi.append(vr - U @ v0)
    Ua, ar = polygon_rows(d, o.accel_sides, lim.a_max)
    for k in range(n):
        rows = np.zeros((Ua.shape[0], nx))
        rows[:, k * d:(k + 1) * d] = Ua
        blocks.append(rows)
        lo.append(np.full(Ua.shape[0], -np.inf))
        hi.append(np.full(Ua.shape[0], ar))
    if d == 3:
        rows = np.zeros((n, nx))
        rows[:, :nv] = mv[2::3]
        blocks.append(rows)
        lo.append(-lim.descent - base_v[2::3])
        hi.append(lim.climb - base_v[2::3])
    for end in (0, 1):
        step = faces.k + end
        use = step >= 1
        if not use.any():
            continue
        r = np.flatnonzero(use)
        rows = np.zeros((r.size, nx))
        for j, (si, ai) in enumerate(zip(step[r], faces.a[r], strict=True)):
            sl = slice((si - 1) * d, si * d)
            rows[j, :nv] = ai @ mp[sl]
        rows[np.arange(r.size), nv + r] = 1.0
        b = faces.b0[r] if end == 0 else faces.b1[r]
        const = np.array([ai @ base_p[(si - 1) * d:si * d]
                          for si, ai in zip(step[r], faces.a[r], strict=True)])
        blocks.append(rows)
        lo.append(b + o.numeric_margin - const)
        hi.append(np.full(r.size, np.inf))
    if floor is not None:
        rows = np.zeros((n, nx))
        rows[:, :nv] = mp[2::3]
        rows[np.arange(n), nv + n_s + np.arange(n)] = 1.0
        blocks.append(rows)
        lo.append(floor - base_p[2::3])
        hi.append(np.full(n, np.inf))
    if inp.keep_in is not None:  # every sample inside the keep-in
        rows, top = corridor_rows(inp.keep_in, p0, base_p, mp, n, d, nx)
        blocks.append(rows)
        lo.append(np.full(top.size, -np.inf))
        hi.append(top)
    if n_s + n_f:
        rows = np.zeros((n_s + n_f, nx))
        rows[:, nv:] = np.eye(n_s + n_f)
        blocks.append(rows)
        lo.append(np.zeros(n_s + n_f))
        hi.append(np.full(n_s + n_f, np.inf))
    A = np.vstack(blocks)
    solver = osqp.OSQP()
    solver.setup(sp.triu(sp.csc_matrix(P), format="csc"), q, sp.csc_matrix(A),
                 np.concatenate(lo), np.concatenate(hi), verbose=False,
                 max_iter=int(o.corridor_max_iter), eps_abs=1e-5, eps_rel=1e-5,
                 polishing=False)
    res = solver.solve(raise_error=False)
    status = str(res.info.status)
    x = res.x
    if x is None or not np.all(np.isfinite(x)) or "infeasible" in status.lower():
        return None
    acc = x[:nv].reshape(n, d)
    pos, vel, acc = safe_rollout(p0, v0, acc, lim, h)
    slack = float(np.sum(np.maximum(x[nv:], 0.0)))
    run_time = float(getattr(res.info, "setup_time", 0.0) + getattr(res.info, "solve_time", 0.0))
    return CorridorPlan(pos, vel, acc, slack, status, run_time, plan_conflict(inp, pos))


def plan_conflict(inp: StepInput, pos: FloatArray, tol: float = EPS) -> str:
    """What the plan ``pos`` (N+1, d) runs into; empty when nothing.

    A segment ``p_k -> p_{k+1}`` entering the interior of an obstacle the vehicle is
    not already inside, or the relative segment ``p - q`` to another UAV's plan
    entering the open box ``|.|_∞ < d_sep`` (both move linearly between samples),
    unless that UAV is already that close at ``k = 0``.
    """
    obs = inp.obstacles
    if len(obs):
        inside = inside_depth(obs, pos[0]) > tol
        seg_lo = np.minimum(pos[:-1], pos[1:])
        seg_hi = np.maximum(pos[:-1], pos[1:])
        si, oi = np.nonzero(boxes_overlap(seg_lo, seg_hi, obs.lo, obs.hi) & ~inside[None, :])
        hit = segments_hit(obs, oi, pos[si], pos[si + 1], tol)
        if hit.any():
            j = int(np.flatnonzero(hit)[0])
            return f"enters obstacle {obs.keys[int(oi[j])]!r} on segment {int(si[j])}"
    if inp.d_sep > 0.0:
        for other in inp.others:
            m = min(pos.shape[0], other.positions.shape[0])
            rel = pos[:m] - other.positions[:m]
            if m < 2 or float(np.max(np.abs(rel[0]))) < inp.d_sep:
                continue
            k = _first_box_entry(rel[:-1], rel[1:], inp.d_sep - tol)
            if k >= 0:
                return f"comes within d_sep of {other.id!r} on segment {k}"
    return ""


def _first_box_entry(p: FloatArray, q: FloatArray, r: float) -> int:
    """First ``s`` whose segment ``p[s] -> q[s]`` meets the open box ``|x|_∞ < r``; else -1."""
    d = q - p
    with np.errstate(divide="ignore", invalid="ignore"):
        t1 = (-r - p) / d
        t2 = (r - p) / d
    moving = d != 0.0
    lo = np.where(moving, np.minimum(t1, t2), np.where(np.abs(p) < r, -np.inf, np.inf))
    hi = np.where(moving, np.maximum(t1, t2), np.where(np.abs(p) < r, np.inf, -np.inf))
    t_lo = np.maximum(np.max(lo, axis=1), 0.0)
    t_hi = np.minimum(np.min(hi, axis=1), 1.0)
    hit = np.flatnonzero(t_lo < t_hi)
    return int(hit[0]) if hit.size else -1
