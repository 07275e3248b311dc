"""``skein plot``: a mission summary picture from a result file or an MCAP recording.

Four panels: the map with the flown tracks (top view; 3D adds the altitude
profile over the ground), the solve-time histogram, and the status of every
step over time (optimal / incumbent / corridor / brake).
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from planner.fields import ScenarioError
from planner.horizon import PlanStatus
from planner.scenario import Scenario, load_scenario, scenario_from_dict
from planner.scenario_text import parse_yaml
from replay.plots import colour, draw_map

STATUS_COLOURS = {PlanStatus.OPTIMAL: "tab:green", PlanStatus.INCUMBENT: "tab:olive",
                  PlanStatus.CORRIDOR: "tab:orange", PlanStatus.BRAKE: "tab:red"}


@dataclass
class MissionTrace:
    """What the plot needs, from either source."""

    scenario: Scenario
    tracks: dict[str, np.ndarray] = field(default_factory=dict)
    """UAV id -> (n, d) flown positions."""
    steps: dict[str, list[tuple[float, str, float | None]]] = field(default_factory=dict)
    """UAV id -> [(t [s], status, solve time [s] or None)]."""
    title: str = ""


def trace_from_result(path: Path) -> MissionTrace:
    doc = json.loads(path.read_text())
    scenario_file = doc.get("scenario_file")
    if not scenario_file:
        raise ScenarioError(str(path), "result file names no scenario_file")
    scenario = load_scenario(scenario_file)
    trace = MissionTrace(scenario, title=f"{doc.get('scenario', scenario.name)}: mission time "
                                         f"{doc.get('mission_time_s')} s")
    for uav, f in doc["flights"].items():
        trace.tracks[uav] = np.array(f["position"], dtype=float)
        trace.steps[uav] = [(s["t_s"], s["status"], s.get("solve_time_s"))
                            for s in f["steps"]]
    return trace


def trace_from_recording(path: Path) -> MissionTrace:
    from replay.reader import Recording
    from replay.solve_log import TOPIC_SOLVE, TOPIC_STATE

    rec = Recording(path)
    meta = rec.metadata().get("skein.solves", {})
    scenario = _recorded_scenario(rec, meta)
    trace = MissionTrace(scenario, title=f"{scenario.name}: {path.name}")
    tracks: dict[str, list[Sequence[float]]] = {}
    t0: int | None = None
    for m in rec.messages([TOPIC_STATE, TOPIC_SOLVE]):
        p = m.payload
        if t0 is None:
            t0 = m.log_time_ns
        if m.topic == TOPIC_STATE:
            tracks.setdefault(p["uav_id"], []).append(p["position_enu_m"])
        else:
            total = p["result"].get("timings", {}).get("total_s")
            t = float(p["t_s"]) if "t_s" in p else (m.log_time_ns - t0) / 1e9
            trace.steps.setdefault(p["uav_id"], []).append(
                (t, p["result"]["status"], total if isinstance(total, float) else None))
    trace.tracks = {u: np.array(v, dtype=float) for u, v in tracks.items()}
    return trace


def _recorded_scenario(rec: Any, meta: Mapping[str, str]) -> Scenario:
    file = meta.get("scenario_file", "")
    if file and Path(file).is_file():
        return load_scenario(file)
    for a in rec.attachments():
        if a.name == "scenario":
            base = Path(file).parent if file else None
            return scenario_from_dict(parse_yaml(a.data.decode(errors="replace"), "scenario"),
                                      base_dir=base,
                                      name=meta.get("scenario", "scenario"))
    raise ScenarioError(str(rec.path) if hasattr(rec, "path") else "recording",
                        "holds no scenario (neither a scenario_file nor an attachment)")


def plot_mission(trace: MissionTrace, out: Path) -> None:
    s = trace.scenario
    fig = plt.figure(figsize=(14, 10), dpi=100)
    grid = fig.add_gridspec(2, 2, height_ratios=[1.4, 1.0])
    ax_map = fig.add_subplot(grid[0, 0])
    draw_map(ax_map, s, show_margin=s.dim == 2)
    uavs = list(trace.tracks) or list(trace.steps)
    for i, uav in enumerate(uavs):
        tr = trace.tracks.get(uav)
        if tr is not None and len(tr):
            ax_map.plot(tr[:, 0], tr[:, 1], "-", color=colour(i), lw=1.5, label=uav)
    ax_map.legend(fontsize=8, loc="best")
    ax_map.set_title(trace.title)

    ax_side = fig.add_subplot(grid[0, 1])
    if s.dim == 3:
        for i, uav in enumerate(uavs):
            tr = trace.tracks.get(uav)
            if tr is None or len(tr) < 2:
                continue
            dist = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(tr[:, :2], axis=0),
                                                                   axis=1))])
            ax_side.plot(dist, tr[:, 2], color=colour(i), label=f"{uav} altitude")
            if s.terrain is not None:
                t = s.terrain
                g = [t.height_at(p[0], p[1]) if t.contains_xy(p[0], p[1]) else 0.0 for p in tr]
                ax_side.fill_between(dist, 0.0, g, color=colour(i), alpha=0.2)
        ax_side.set_xlabel("distance over ground [m]")
        ax_side.set_ylabel("altitude [m]")
        ax_side.set_title("altitude profile over the ground")
    else:
        for i, uav in enumerate(uavs):
            tr = trace.tracks.get(uav)
            if tr is None or len(tr) < 2:
                continue
            speed = np.linalg.norm(np.diff(tr, axis=0), axis=1) / s.planning.dt
            ax_side.plot(np.arange(len(speed)) * s.planning.dt, speed, color=colour(i),
                         label=uav)
        ax_side.set_xlabel("t [s]")
        ax_side.set_ylabel("ground speed [m/s]")
        ax_side.set_title("speed")
    ax_side.legend(fontsize=8)
    ax_side.grid(alpha=0.3)

    ax_hist = fig.add_subplot(grid[1, 0])
    times = [1000 * st for steps in trace.steps.values() for _, _, st in steps if st is not None]
    if times:
        ax_hist.hist(times, bins=40, color="tab:blue")
        ax_hist.axvline(float(np.median(times)), color="k", ls="--",
                        label=f"median {np.median(times):.0f} ms")
        ax_hist.axvline(float(np.percentile(times, 95)), color="tab:red", ls=":",
                        label=f"p95 {np.percentile(times, 95):.0f} ms")
        ax_hist.legend(fontsize=8)
    else:
        ax_hist.text(0.5, 0.5, "no solve times recorded\n(skein plan --timings)",
                     ha="center", va="center", transform=ax_hist.transAxes)
    ax_hist.set_xlabel("solve time per step [ms]")
    ax_hist.set_ylabel("steps")
    ax_hist.set_title("solve time")

    ax_st = fig.add_subplot(grid[1, 1])
    for row, uav in enumerate(trace.steps):
        for status in PlanStatus:
            ts = [t for t, st, _ in trace.steps[uav] if st == status.value]
            if ts:
                ax_st.scatter(ts, [row] * len(ts), s=12, color=STATUS_COLOURS[status],
                              label=status.value if row == 0 or status is not PlanStatus.OPTIMAL
                              else None)
    ax_st.set_yticks(range(len(trace.steps)), list(trace.steps))
    ax_st.set_xlabel("t [s]")
    ax_st.set_title("resort used at each step")
    handles, labels = ax_st.get_legend_handles_labels()
    uniq = dict(zip(labels, handles, strict=True))
    ax_st.legend(uniq.values(), uniq.keys(), fontsize=8, loc="upper right")
    fig.tight_layout()
    fig.savefig(out)
    plt.close(fig)


def load_trace(path: Path) -> MissionTrace:
    if not path.is_file():
        raise ScenarioError(str(path), "file not found")
    if path.suffix.lower() == ".mcap":
        return trace_from_recording(path)
    if path.suffix.lower() == ".json":
        return trace_from_result(path)
    raise ScenarioError(str(path), "expected a result .json or a recording .mcap")
