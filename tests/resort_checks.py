"""What each resort of the receding-horizon step guarantees, as checks on its plan (no tests here).

Written against :mod:`planner.geometry` and the point-mass model, not against the
planner's own checks, so that a bug in those is not checked by itself:

- OPTIMAL, INCUMBENT, CORRIDOR: every planned segment keeps out of every (enlarged)
  obstacle the vehicle is not already inside, and the relative segment to every
  other UAV keeps out of the open box ``|.|_inf < d_sep`` (unless that UAV is
  already that close at the start): between samples too, both move linearly.
- BRAKE: the note says why; the speed falls by ``a_max dt`` every step, along the
  initial velocity's direction, until the vehicle stops, then it holds; positions
  follow the double integrator (eq. 9); and the vehicle flying the setpoint for one
  step slows down by ``a_max dt`` (or stops; by at least half that from a state
  beyond the climb or descent limit, whose setpoint is clipped off the brake's line).
"""

from __future__ import annotations

import numpy as np

from planner.geometry import box, segment_is_free
from planner.horizon import PlanStatus, StepInput, StepResult, VehicleLimits
from planner.pointmass import track_velocity

TOL = 1e-6
"""[m], [m/s]: what the checks allow for float rounding and the solvers' tolerances."""

PLANNED = (PlanStatus.OPTIMAL, PlanStatus.INCUMBENT, PlanStatus.CORRIDOR)


def obstacle_hit(inp: StepInput, pos: np.ndarray) -> str:
    """The first obstacle a planned segment enters (not counting those ``p_0`` is in)."""
    polys = [o for o in inp.obstacles.polytopes if not o.contains(pos[0])]
    for k in range(pos.shape[0] - 1):
        for o in polys:
            if not segment_is_free([o], pos[k], pos[k + 1]):
                return f"segment {k} enters {o.id}"
    return ""


def peer_hit(inp: StepInput, pos: np.ndarray, tol: float = TOL) -> str:
    """The first other UAV whose ``d_sep`` box a relative segment enters."""
    if inp.d_sep <= 0.0:
        return ""
    sep = box([-inp.d_sep] * inp.dim, [inp.d_sep] * inp.dim)
    for other in inp.others:
        m = min(pos.shape[0], other.positions.shape[0])
        rel = pos[:m] - other.positions[:m]
        if np.max(np.abs(rel[0])) < inp.d_sep:
            continue  # already too close: the plan may only get out
        for k in range(m - 1):
            if sep.segment_hits_interior(rel[k], rel[k + 1], tol=tol):
                return f"segment {k} comes within d_sep of {other.id}"
    return ""


def brake_law_error(res: StepResult, inp: StepInput) -> str:
    """Why ``res`` is not a brake at ``a_max`` to a stop from the input state; empty if it is."""
    lim: VehicleLimits = inp.limits
    dt = inp.options.dt
    v0 = inp.velocity
    s0 = float(np.linalg.norm(v0))
    step = lim.a_max * dt
    speeds = np.linalg.norm(res.velocities, axis=1)
    want = np.maximum(s0 - step * np.arange(speeds.size), 0.0)
    if not np.allclose(speeds, want, rtol=0.0, atol=TOL * max(1.0, s0)):
        return f"speeds {np.round(speeds, 4).tolist()} are not {np.round(want, 4).tolist()}"
    if s0 > 0.0:
        along = res.velocities @ (v0 / s0)
        if not np.allclose(along, speeds, rtol=0.0, atol=TOL * max(1.0, s0)):
            return "the velocity leaves the initial direction"
    pos, vel, acc = res.positions, res.velocities, res.accelerations
    if not np.allclose(pos[1:], pos[:-1] + dt * vel[:-1] + 0.5 * dt * dt * acc, atol=TOL):
        return "positions do not follow eq. 9"
    if not np.allclose(vel[1:], vel[:-1] + dt * acc, atol=TOL):
        return "velocities do not follow eq. 9"
    _, v1 = track_velocity(inp.position, v0, res.setpoint.velocity, lim.a_max, dt, lim.v_max)
    flown = float(np.linalg.norm(v1))
    if np.allclose(res.setpoint.velocity, vel[1], rtol=0.0, atol=TOL):
        want = max(s0 - step, 0.0)
    else:
        # From beyond the limits the setpoint is clipped (the climb or descent rate): the
        # vehicle turns towards it as it slows, a little less than a_max dt of speed.
        want = max(s0 - 0.5 * step, 0.0)
    if flown > want + TOL * max(1.0, s0):
        return f"flying the setpoint for {dt:g} s leaves {flown:.4f} m/s, not {want:.4f}"
    return ""


def resort_error(res: StepResult, inp: StepInput) -> str:
    """Why ``res`` breaks what its resort guarantees; empty when it keeps it."""
    if res.status in PLANNED:
        return obstacle_hit(inp, res.positions) or peer_hit(inp, res.positions)
    if res.status is PlanStatus.BRAKE:
        if not res.note.endswith("braking"):
            return f"a brake that does not say so: {res.note!r}"
        return brake_law_error(res, inp)
    return f"unknown status {res.status!r}"
