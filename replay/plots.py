"""Mission pictures: the map with obstacles, terrain, waypoints, starts and routes.

Drawing only: every function takes plain data (the scenario and arrays) and
writes one PNG. Uses matplotlib's non-interactive Agg backend.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
from matplotlib.axes import Axes
from matplotlib.patches import Polygon

from planner.geometry import Polytope
from planner.scenario import Scenario


def colour(i: int) -> str:
    """The i-th colour of matplotlib's default cycle."""
    return f"C{i % 10}"


def _footprint(o: Polytope) -> np.ndarray:
    """The obstacle's outline seen from above (its vertices' 2D convex hull, in order)."""
    pts = o.vertices[:, :2]
    centre = pts.mean(axis=0)
    ang = np.arctan2(pts[:, 1] - centre[1], pts[:, 0] - centre[0])
    pts = pts[np.argsort(ang)]
    keep = np.ones(len(pts), dtype=bool)
    keep[1:] = np.linalg.norm(np.diff(pts, axis=0), axis=1) > 1e-9
    return pts[keep]


def draw_map(ax: Axes, scenario: Scenario, *, show_margin: bool = True) -> None:
    """Terrain (as a height image), obstacles with their margins, waypoints and starts, top view."""
    if scenario.terrain is not None:
        t = scenario.terrain
        h = np.asarray(t.dem.heights)
        x_min, y_min, x_max, y_max = t.extent
        extent = (x_min, x_max, y_min, y_max)
        im = ax.imshow(h, origin="lower", extent=extent, cmap="terrain", alpha=0.75)
        plt.colorbar(im, ax=ax, label="ground height [m]", shrink=0.8)
    for o in scenario.obstacles:
        fp = _footprint(o)
        ax.add_patch(Polygon(fp, closed=True, facecolor="0.45" if o.known else "none",
                             edgecolor="0.2", hatch=None if o.known else "//", lw=1.0))
        if show_margin and scenario.safety_margin > 0:
            ax.add_patch(Polygon(_footprint(o.enlarged(scenario.safety_margin)), closed=True,
                                 fill=False, edgecolor="0.5", ls=":", lw=0.8))
        c = fp.mean(axis=0)
        ax.annotate(o.id, (float(c[0]), float(c[1])), ha="center", va="center", fontsize=7,
                    color="w" if o.known else "k")
    for w in scenario.waypoints:
        ax.plot(w.position[0], w.position[1], marker="*", ms=11, color="gold", mec="k", zorder=5)
        ax.annotate(w.id, (w.position[0], w.position[1]), xytext=(4, 4),
                    textcoords="offset points", fontsize=8)
    for i, v in enumerate(scenario.vehicles):
        ax.plot(v.start[0], v.start[1], marker="^", ms=9, color=colour(i), mec="k", zorder=5)
        ax.annotate(v.id, (v.start[0], v.start[1]), xytext=(4, -10),
                    textcoords="offset points", fontsize=8)
    ax.set_aspect("equal")
    ax.set_xlabel("x east [m]")
    ax.set_ylabel("y north [m]")
    ax.autoscale_view()


def plot_assignment(
    scenario: Scenario,
    paths: Mapping[str, np.ndarray],
    labels: Mapping[str, str],
    out: str | Path,
    *,
    title: str = "",
) -> None:
    """Figure 4 of the paper: each UAV's route drawn along its visibility-graph path."""
    fig, ax = plt.subplots(figsize=(9, 7), dpi=110)
    draw_map(ax, scenario)
    for i, v in enumerate(scenario.vehicles):
        path = paths.get(v.id)
        if path is None or len(path) < 2:
            continue
        ax.plot(path[:, 0], path[:, 1], "-", color=colour(i), lw=2.0,
                label=f"{v.id}: {labels.get(v.id, '')}")
    ax.legend(loc="best", fontsize=8)
    ax.set_title(title or f"{scenario.name}: task assignment")
    fig.tight_layout()
    fig.savefig(out)
    plt.close(fig)


def plot_trajectories(
    scenario: Scenario,
    trajectories: Mapping[str, np.ndarray],
    out: str | Path,
    *,
    title: str = "",
    planned: Mapping[str, Sequence[np.ndarray]] | None = None,
) -> None:
    """Figure 8 (2D) or Figure 9 (3D: a top view and the altitude profile over the ground)."""
    if scenario.dim == 2:
        fig, ax = plt.subplots(figsize=(9, 7), dpi=110)
        draw_map(ax, scenario)
        for i, v in enumerate(scenario.vehicles):
            traj = trajectories.get(v.id)
            if traj is None or len(traj) == 0:
                continue
            ax.plot(traj[:, 0], traj[:, 1], ".-", color=colour(i), lw=1.5, ms=3, label=v.id)
        ax.legend(loc="best", fontsize=8)
        ax.set_title(title or f"{scenario.name}: flown trajectories")
    else:
        fig = plt.figure(figsize=(13, 6), dpi=110)
        ax = fig.add_subplot(1, 2, 1)
        draw_map(ax, scenario, show_margin=False)
        prof = fig.add_subplot(1, 2, 2)
        for i, v in enumerate(scenario.vehicles):
            traj = trajectories.get(v.id)
            if traj is None or len(traj) == 0:
                continue
            ax.plot(traj[:, 0], traj[:, 1], ".-", color=colour(i), lw=1.5, ms=3, label=v.id)
            s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(traj[:, :2], axis=0),
                                                                axis=1))])
            prof.plot(s, traj[:, 2], "-", color=colour(i), label=f"{v.id} altitude")
            if scenario.terrain is not None:
                t = scenario.terrain
                g = [t.height_at(p[0], p[1]) if t.contains_xy(p[0], p[1]) else t.dem.heights.min()
                     for p in traj]
                prof.fill_between(s, float(t.dem.heights.min()), g, color=colour(i), alpha=0.2,
                                  label=f"ground under {v.id}")
        prof.set_xlabel("distance flown over ground [m]")
        prof.set_ylabel("altitude z [m]")
        prof.legend(fontsize=8)
        prof.grid(alpha=0.3)
        ax.legend(loc="best", fontsize=8)
        ax.set_title(title or f"{scenario.name}: flown trajectories")
    fig.tight_layout()
    fig.savefig(out)
    plt.close(fig)
