"""Re-fly a recorded mission in lock-step against the point-mass simulator (``skein replay --sim``).

``skein replay`` checks every recorded solve on its own; this checks the flight
as a whole. Each UAV of the recording is flown again from its recorded initial
conditions (its first solve's state, options, limits and separation, and the
route it was assigned) in simulated time that waits for every solve: at each
step one :func:`~planner.horizon.plan_step` from the simulated state, with no
wall-clock budget (so every solve is deterministic), its plan flown to the next
step on the point-mass model, goals advanced and warm starts kept by the
:class:`~planner.navigator.Navigator`, as :func:`planner.mission.fly_mission`
does. Steps are at the recorded solve times (every Δt for ``skein plan``; for a
live agent also its extra replans after a discovery, and its late steps), then
every Δt past the recording's last solve. What the UAV knew is taken from the
recording, at the time it knew it:

* the obstacle set of its latest recorded solve at or before the step, so an
  obstacle discovered mid-flight appears in the re-flight at the same time;
* the other UAVs' horizons that solve saw (resampled onto the step's time grid
  past the recording; once a horizon runs out, that UAV holds its last point);
* the cost maps and route distances the recording used (computed as the flight
  computes them for a goal and obstacle set the recording never met);
* a new assignment, from the time it was recorded.

The UAVs' re-flights depend on the recording only, not on each other, so they
can run in parallel processes.

Two vehicle models (:class:`Dynamics`):

* ``integrator``: the planner's double integrator (eq. 9) flying the step's first
  acceleration, what ``skein plan`` flies. An offline recording re-flown this way
  is reproduced bit for bit unless a recorded solve was cut short by its budget.
* ``autopilot``: the MAVLink simulator's vehicle
  (:class:`~replay.sim.autopilot.PointMassAutopilot` in OFFBOARD), fed the latest
  plan's velocity at the agent's setpoint rate, as a live agent flies. For a live
  recording each new plan takes over as late into its step as the recorded solve
  took (until then the previous plan is flown on), as in the flight. The
  telemetry and MAVLink delays are not modelled.

By default the model follows the recording's source (``integrator`` for
``skein plan`` and golden recordings, ``autopilot`` for agents), and so do the
tolerances: exact (:data:`EXACT_TOLERANCE_M`, :data:`EXACT_TIME_TOLERANCE_S`)
for a reproducible offline recording, metres and seconds otherwise
(:data:`LIVE_TOLERANCE_M`, :data:`LIVE_TIME_TOLERANCE_S`).

Comparison, per UAV: the distance between each recorded state (``/skein/state``)
and the re-flown trajectory at the same time (cubic Hermite between re-flown
samples, exact for the double integrator), its maximum and the first time it
exceeds the tolerance; each recorded waypoint visit against the re-flown one;
the mission time (the last visit). A divergence is a position beyond the
tolerance, or a recorded visit the re-flight misses or makes more than the
time tolerance apart. A visit only the re-flight makes is listed, not counted:
a cut file does not show it (``skein plan`` writes its visits at the end).

Cut recordings and unfinished routes: a UAV whose recording does not show its
route completed is re-flown up to the end of its recording and compared there;
one whose route was completed is flown to its last waypoint (or a time limit
past the recorded end). A UAV with no solve in the file (killed before its
first, or never flying) is reported as skipped. A file with no solve at all
cannot be re-flown: :class:`ResimError`.

This module runs a file and reports; the parts, each re-exported here:
:mod:`replay.resim_recording` reads the recording, :mod:`replay.resim_world` is
what a UAV knew at a step, :mod:`replay.resim_flight` flies one UAV, and
:mod:`replay.resim_compare` judges its re-flight against the recording.
"""

from __future__ import annotations

import math
import multiprocessing
import time
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path

from replay.highs_banner import quiet_highs_banner
from replay.resim_compare import UavResim, VisitCheck, compare, trajectory_at
from replay.resim_flight import SETPOINT_RATE_HZ, Dynamics, FlownUav, ResimEvent, fly_uav
from replay.resim_recording import (
    RecordedMaps,
    RecordedMission,
    RecordedUav,
    ResimError,
    WorldSpec,
    read_mission,
    recorded_scenario,
)
from replay.resim_world import RecordedWorld

EXACT_TOLERANCE_M = 1e-6
"""Default position tolerance [m] when the re-flight must reproduce the recording."""
EXACT_TIME_TOLERANCE_S = 1e-6
LIVE_TOLERANCE_M = 8.0
"""Default position tolerance [m] for a recording whose timing was real (or not reproducible).

Live agents' recordings re-fly within 0.5-4.3 m when every solve was optimal (the telemetry
and setpoint pipeline lags by a few tenths of a second, and in open space several plans are
equally fast, so a slightly different state can pick another); a live solve cut short by
its budget or a fallback can add a few metres more."""
LIVE_TIME_TOLERANCE_S = 5.0
OFFLINE_SOURCES = frozenset({"skein plan", "golden"})
"""Recording sources that fly the double integrator in simulated time."""


@dataclass
class ResimReport:
    path: Path
    complete_file: bool
    source: str
    dynamics: Dynamics
    tolerance_m: float
    time_tolerance_s: float
    uavs: list[UavResim]
    skipped: dict[str, str]
    wall_s: float = 0.0

    @property
    def ok(self) -> bool:
        return all(u.ok for u in self.uavs)

    @property
    def divergences(self) -> list[UavResim]:
        return [u for u in self.uavs if not u.ok]

    @property
    def flown_s(self) -> float:
        """Simulated flight time the re-flight covers (first start to last end) [s]."""
        if not self.uavs:
            return 0.0
        return max(u.flown.end_s for u in self.uavs) - min(u.flown.t[0] for u in self.uavs)

    @property
    def speed_up(self) -> float:
        """Flight time re-flown per second of wall time."""
        return self.flown_s / self.wall_s if self.wall_s > 0 else math.inf

    @property
    def mission_s(self) -> tuple[float | None, float | None]:
        """Mission time (the last visit of all) recorded and re-flown; None when unfinished."""
        return (_last([u.recorded_mission_s for u in self.uavs]),
                _last([u.flown_mission_s for u in self.uavs]))


def _last(times: Sequence[float | None]) -> float | None:
    known = [t for t in times if t is not None]
    return max(known) if known and len(known) == len(times) else None


def default_dynamics(source: str) -> Dynamics:
    return Dynamics.INTEGRATOR if source in OFFLINE_SOURCES else Dynamics.AUTOPILOT


def exact_expected(mission: RecordedMission, dynamics: Dynamics) -> bool:
    """Whether the re-flight should reproduce the recording exactly: an offline recording,
    flown on the integrator, none of whose solves was cut short by the clock."""
    return (mission.source in OFFLINE_SOURCES and dynamics is Dynamics.INTEGRATOR
            and not any(u.cut_short for u in mission.uavs.values()))


def refly_file(path: str | Path, *, dynamics: Dynamics | str | None = None,
               tolerance_m: float | None = None, time_tolerance_s: float | None = None,
               jobs: int = 1, setpoint_rate_hz: float = SETPOINT_RATE_HZ,
               progress: Callable[[ResimEvent], None] | None = None) -> ResimReport:
    """Re-fly every UAV of a recording and compare (``None`` settings: by the source).

    With ``jobs > 1`` UAVs fly in parallel processes; ``progress`` then sees each UAV's
    events when it is done, otherwise as they happen.
    """
    t_wall = time.perf_counter()
    mission = read_mission(path)
    model = default_dynamics(mission.source) if dynamics is None else Dynamics(dynamics)
    exact = exact_expected(mission, model)
    tol = tolerance_m if tolerance_m is not None else (
        EXACT_TOLERANCE_M if exact else LIVE_TOLERANCE_M)
    ttol = time_tolerance_s if time_tolerance_s is not None else (
        EXACT_TIME_TOLERANCE_S if exact else LIVE_TIME_TOLERANCE_S)
    for name, x in (("tolerance", tol), ("time tolerance", ttol), ("setpoint rate",
                                                                   setpoint_rate_hz)):
        if not (math.isfinite(x) and x >= 0):
            raise ResimError(f"{name} must be finite and >= 0, got {x!r}")
    uavs = list(mission.uavs.values())
    latency = model is Dynamics.AUTOPILOT and mission.source not in OFFLINE_SOURCES
    flown = list(_fly_all(uavs, mission, model, jobs, setpoint_rate_hz, latency, progress))
    results = [compare(u, f, tol, ttol) for u, f in zip(uavs, flown, strict=True)]
    return ResimReport(mission.path, mission.complete_file, mission.source, model, tol, ttol,
                       results, mission.skipped, time.perf_counter() - t_wall)


def _fly_task(args: tuple[RecordedUav, WorldSpec, RecordedMaps, Dynamics, float, bool]
              ) -> FlownUav:
    """One UAV's re-flight in a worker process (module level, so that it pickles)."""
    uav, spec, maps, dynamics, rate, latency = args
    return fly_uav(uav, spec, maps, dynamics, setpoint_rate_hz=rate, latency=latency)


def _fly_all(uavs: Sequence[RecordedUav], mission: RecordedMission, model: Dynamics, jobs: int,
             rate: float, latency: bool, progress: Callable[[ResimEvent], None] | None
             ) -> Iterator[FlownUav]:
    if jobs <= 1 or len(uavs) <= 1:
        for u in uavs:
            yield fly_uav(u, mission.world, mission.maps, model, setpoint_rate_hz=rate,
                          latency=latency, progress=progress)
        return
    tasks = [(u, mission.world, mission.maps, model, rate, latency) for u in uavs]
    with ProcessPoolExecutor(min(jobs, len(uavs)),
                             mp_context=multiprocessing.get_context("fork"),
                             initializer=quiet_highs_banner) as pool:
        for f in pool.map(_fly_task, tasks):
            if progress is not None:
                for e in f.events:
                    progress(e)
            yield f


def _fmt_s(x: float | None) -> str:
    return "-" if x is None else f"{x:.1f}"


def report_lines(report: ResimReport) -> list[str]:
    """The per-UAV table and the summary, as printed by ``skein replay --sim``."""
    lines = [f"re-flown on the {report.dynamics.value} model; tolerance "
             f"{report.tolerance_m:g} m, {report.time_tolerance_s:g} s",
             f"{'UAV':<10} {'from':>6} {'to':>7} {'steps':>5}  {'max dev [m]':>11} "
             f"{'at t':>6}  {'visits':>7}  {'mission rec/flown [s]':>21}  verdict"]
    for u in report.uavs:
        matched = sum(1 for v in u.visits if v.ok and v.recorded_s is not None)
        recorded = sum(1 for v in u.visits if v.recorded_s is not None)
        mission = f"{_fmt_s(u.recorded_mission_s)} / {_fmt_s(u.flown_mission_s)}"
        lines.append(f"{u.uav_id:<10} {u.flown.t[0]:>6.1f} {u.flown.end_s:>7.1f} "
                     f"{u.flown.steps:>5}  {u.max_deviation_m:>11.3g} "
                     f"{_fmt_s(u.max_deviation_t_s):>6}  {matched:>3}/{recorded:<3}  "
                     f"{mission:>21}  {'ok' if u.ok else 'DIVERGED'} ({u.flown.ended})")
    for uav, why in report.skipped.items():
        lines.append(f"{uav:<10} skipped: {why}")
    rec_m, fly_m = report.mission_s
    if rec_m is not None or fly_m is not None:
        lines.append(f"mission time: recorded {_fmt_s(rec_m)} s, re-flown {_fmt_s(fly_m)} s")
    if not report.complete_file:
        lines.append("note: the recording has no footer (its writer was killed); UAVs were "
                     "re-flown up to the end of their readable records")
    lines.append(f"re-flew {report.flown_s:.1f} s of flight ({len(report.uavs)} UAVs, "
                 f"{sum(u.flown.steps for u in report.uavs)} solves) in {report.wall_s:.1f} s: "
                 f"{report.speed_up:.1f}x faster than real time")
    for u in report.divergences:
        for p in u.problems:
            lines.append(f"DIVERGED {u.uav_id}: {p}")
        if u.recorded_cut_short or u.recorded_fallbacks:
            lines.append(f"  note: of {u.recorded_solves} recorded solves of {u.uav_id}, "
                         f"{u.recorded_cut_short} were cut short by their budget and "
                         f"{u.recorded_fallbacks} fell back (corridor, brake); the re-flight "
                         "solves without a budget, so its choices may differ")
    return lines


__all__ = [
    "EXACT_TIME_TOLERANCE_S",
    "EXACT_TOLERANCE_M",
    "LIVE_TIME_TOLERANCE_S",
    "LIVE_TOLERANCE_M",
    "Dynamics",
    "FlownUav",
    "RecordedMaps",
    "RecordedMission",
    "RecordedUav",
    "RecordedWorld",
    "ResimError",
    "ResimEvent",
    "ResimReport",
    "UavResim",
    "VisitCheck",
    "WorldSpec",
    "compare",
    "fly_uav",
    "read_mission",
    "recorded_scenario",
    "refly_file",
    "report_lines",
    "trajectory_at",
]
