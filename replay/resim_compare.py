"""A re-flight judged against its recording (:mod:`replay.resim`)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from planner.geometry import FloatArray
from replay.resim_flight import FlownUav
from replay.resim_recording import TIME_EPS_S, RecordedUav


@dataclass(frozen=True)
class VisitCheck:
    waypoint: str
    recorded_s: float | None
    flown_s: float | None
    ok: bool
    note: str = ""


@dataclass
class UavResim:
    """One UAV's re-flight compared with its recording."""

    flown: FlownUav
    recorded_t0_s: float
    recorded_end_s: float
    recorded_completed: bool
    compared: int
    """Recorded states compared with the re-flight."""
    max_deviation_m: float
    max_deviation_t_s: float | None
    first_over_t_s: float | None
    """First time the deviation exceeded the tolerance (None: never)."""
    first_over_m: float
    visits: list[VisitCheck]
    problems: list[str]
    recorded_solves: int = 0
    recorded_cut_short: int = 0
    """Recorded solves stopped by their budget: the re-flight's may choose otherwise."""
    recorded_fallbacks: int = 0

    @property
    def uav_id(self) -> str:
        return self.flown.uav_id

    @property
    def ok(self) -> bool:
        return not self.problems

    @property
    def recorded_mission_s(self) -> float | None:
        rec = [v.recorded_s for v in self.visits if v.recorded_s is not None]
        return max(rec) if self.recorded_completed and rec else None

    @property
    def flown_mission_s(self) -> float | None:
        return max(self.flown.visits.values()) if self.flown.done and self.flown.visits else None


def trajectory_at(t: FloatArray, ts: FloatArray, P: FloatArray, V: FloatArray) -> FloatArray:
    """Positions at times ``t`` of a trajectory sampled at ``ts`` (cubic Hermite on p, v:
    exact for the double integrator's quadratic pieces; a sample time gives its sample)."""
    t = np.asarray(t, dtype=np.float64)
    if ts.shape[0] == 1:
        return np.repeat(P[:1], t.shape[0], axis=0)
    i = np.clip(np.searchsorted(ts, t, side="right") - 1, 0, ts.shape[0] - 2)
    h = ts[i + 1] - ts[i]
    s = ((t - ts[i]) / h)[:, None]
    hh = h[:, None]
    out = ((2 * s**3 - 3 * s**2 + 1) * P[i] + (s**3 - 2 * s**2 + s) * hh * V[i]
           + (-2 * s**3 + 3 * s**2) * P[i + 1] + (s**3 - s**2) * hh * V[i + 1])
    j = np.searchsorted(ts, t)
    for col, (tk, jk) in enumerate(zip(t, j, strict=True)):
        for cand in (jk - 1, jk):
            if 0 <= cand < ts.shape[0] and abs(ts[cand] - tk) <= TIME_EPS_S:
                out[col] = P[cand]
    return np.asarray(out)


def compare(uav: RecordedUav, flown: FlownUav, tolerance_m: float,
            time_tolerance_s: float) -> UavResim:
    """Judge one re-flight against its recording (see :mod:`replay.resim`)."""
    problems: list[str] = []
    if flown.planner_error:
        problems.append(flown.ended)
    ts = np.array(flown.t)
    P = np.array(flown.position)
    V = np.array(flown.velocity)
    lo, hi = ts[0] - TIME_EPS_S, ts[-1] + TIME_EPS_S
    rec = [(t, p) for t, p in uav.states if lo <= t <= hi]
    max_dev, max_t, first_t, first_m = 0.0, None, None, 0.0
    if rec:
        t_rec = np.array([t for t, _ in rec])
        p_rec = np.array([p for _, p in rec])
        dev = np.linalg.norm(p_rec - trajectory_at(t_rec, ts, P, V), axis=1)
        k = int(np.argmax(dev))
        max_dev = float(dev[k])
        max_t = float(t_rec[k]) if max_dev > 0.0 else None
        over = np.nonzero(dev > tolerance_m)[0]
        if over.size:
            first_t, first_m = float(t_rec[over[0]]), float(dev[over[0]])
            problems.append(f"position {first_m:.3g} m from the recording at t = {first_t:g} s "
                            f"(max {max_dev:.3g} m at t = {max_t:g} s; tolerance "
                            f"{tolerance_m:g} m)")
    visits: list[VisitCheck] = []
    order = list(uav.visits) + [w for w in flown.visits if w not in uav.visits]
    for w in order:
        r, f = uav.visits.get(w), flown.visits.get(w)
        if r is not None and f is not None:
            ok = abs(f - r) <= time_tolerance_s
            visits.append(VisitCheck(w, r, f, ok))
            if not ok:
                problems.append(f"{w} reached at t = {f:g} s, recorded at t = {r:g} s "
                                f"({f - r:+.3g} s; tolerance {time_tolerance_s:g} s)")
        elif r is not None:
            visits.append(VisitCheck(w, r, None, False, "not reached in the re-flight"))
            problems.append(f"{w} visited at t = {r:g} s in the recording, not in the re-flight "
                            f"(it ended at t = {flown.end_s:g} s: {flown.ended})")
        else:
            visits.append(VisitCheck(w, None, f, True, "not in the recording"))
    return UavResim(flown, uav.t0_s, uav.end_s, uav.completed, len(rec), max_dev, max_t,
                    first_t, first_m, visits, problems, len(uav.solves), uav.cut_short,
                    uav.fallbacks)
