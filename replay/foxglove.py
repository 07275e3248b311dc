"""Builders for Foxglove messages, so a recording opens as a 3D scene.

Each builder takes plain data (numpy arrays or sequences, positions in metres in
the ENU frame `map`, times in integer nanoseconds) and returns a dict that
validates against the vendored Foxglove JSON schema of its type (see
`replay/schemas/foxglove/`). 2D inputs are placed at z = 0.

- obstacles and terrain boxes: `boxes_entity` (one `CubePrimitive` per box);
- convex polytopes: `polytope_entity` (their convex hull as a `TriangleListPrimitive`
  with outward-facing triangles, plus its edges as a `LinePrimitive`);
- waypoints: `waypoints_entity` (`SpherePrimitive`s, optional labels);
- a planned horizon: `horizon_entity` (`LinePrimitive` strip and knot spheres);
- velocities or headings: `arrow_entity` (`ArrowPrimitive`);
- vehicles: `frame_transform` / `frame_transforms` (frame `uav/<id>` in `map`),
  `vehicles_entity` (a sphere and a label each) and `poses_in_frame` (a flown or planned
  path); a flown trail: `trail_entity` (`LinePrimitive` strip);
- a geodetic position (for the Map panel): `location_fix` (`foxglove.LocationFix`).

The same builders serve the recordings (replay.solve_log, through replay.recorder) and
the live view (replay.foxglove_live, through foxglove-sdk's WebSocket server, JSON
encoding with these schemas).

Entities go into a `scene_update`. Every number is checked finite: Foxglove's JSON
cannot carry NaN, so a bad input fails here rather than in the viewer.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterable, Mapping, Sequence
from functools import cache
from importlib import resources
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import ArrayLike
from scipy.spatial import ConvexHull, QhullError

if TYPE_CHECKING:
    from replay.recorder import Recorder

__all__ = [
    "COLORS",
    "FRAME_ID",
    "FRAME_TRANSFORM",
    "FRAME_TRANSFORMS",
    "LOCATION_FIX",
    "POSES_IN_FRAME",
    "SCENE_UPDATE",
    "SCHEMA_NAMES",
    "FoxgloveInputError",
    "arrow_entity",
    "boxes_entity",
    "deletion",
    "entity",
    "frame_transform",
    "frame_transforms",
    "horizon_entity",
    "hull_mesh",
    "load_schema",
    "location_fix",
    "polytope_entity",
    "poses_in_frame",
    "quaternion_x_to",
    "quaternion_yaw",
    "register_channel",
    "scene_update",
    "schema_bytes",
    "timestamp",
    "trail_entity",
    "vehicle_frame_id",
    "vehicles_entity",
    "waypoints_entity",
]

FRAME_ID = "map"
"""The world frame: ENU, metres."""

SCENE_UPDATE = "foxglove.SceneUpdate"
FRAME_TRANSFORM = "foxglove.FrameTransform"
FRAME_TRANSFORMS = "foxglove.FrameTransforms"
POSES_IN_FRAME = "foxglove.PosesInFrame"
LOCATION_FIX = "foxglove.LocationFix"
SCHEMA_NAMES = (SCENE_UPDATE, FRAME_TRANSFORM, FRAME_TRANSFORMS, POSES_IN_FRAME, LOCATION_FIX)

Color = tuple[float, float, float, float]

COLORS: dict[str, Color] = {
    "obstacle": (0.85, 0.25, 0.2, 0.6),
    "obstacle_edge": (0.5, 0.1, 0.1, 1.0),
    "terrain": (0.55, 0.42, 0.28, 0.9),
    "waypoint": (0.1, 0.7, 0.3, 0.9),
    "waypoint_visited": (0.55, 0.55, 0.55, 0.6),
    "horizon": (0.15, 0.45, 0.95, 1.0),
    "trail": (0.95, 0.55, 0.1, 0.9),
    "vehicle": (0.95, 0.95, 0.2, 1.0),
    "discovered": (0.85, 0.2, 0.75, 0.6),
    "arrow": (0.95, 0.75, 0.1, 1.0),
    "label": (1.0, 1.0, 1.0, 1.0),
}

_IDENTITY = {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}
_LINE_STRIP, _LINE_LOOP, _LINE_LIST = 0, 1, 2
_DELETE_MATCHING_ID, _DELETE_ALL = 0, 1


class FoxgloveInputError(ValueError):
    """An input to a builder has the wrong shape or a non-finite value."""


# ----------------------------------------------------------------------------- schemas


@cache
def schema_bytes(name: str) -> bytes:
    """The vendored JSON schema of `name` (e.g. ``"foxglove.SceneUpdate"``), byte-exact."""
    if name not in SCHEMA_NAMES:
        raise KeyError(f"no vendored Foxglove schema {name!r}; have {', '.join(SCHEMA_NAMES)}")
    file = name.removeprefix("foxglove.") + ".json"
    return resources.files("replay.schemas.foxglove").joinpath(file).read_bytes()


def load_schema(name: str) -> dict[str, Any]:
    """The vendored JSON schema of `name`, parsed."""
    schema: dict[str, Any] = json.loads(schema_bytes(name))
    return schema


def register_channel(recorder: Recorder, topic: str, schema_name: str) -> int:
    """Register `topic` on `recorder` with the vendored Foxglove schema `schema_name`."""
    return recorder.register(topic, schema_name, schema_bytes(schema_name))


# ----------------------------------------------------------------------------- basics


def _finite(value: ArrayLike, what: str) -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise FoxgloveInputError(f"{what} must be numeric") from None
    if not np.isfinite(arr).all():
        raise FoxgloveInputError(f"{what} must be finite, got {arr.tolist()!r}")
    return arr


def _point(value: ArrayLike, what: str) -> np.ndarray:
    """A 2D or 3D point as a length-3 float array (z = 0 for 2D)."""
    p = _finite(value, what)
    if p.shape == (2,):
        return np.array([p[0], p[1], 0.0])
    if p.shape != (3,):
        raise FoxgloveInputError(f"{what} must have 2 or 3 coordinates, got shape {p.shape}")
    return p


def _points(value: ArrayLike, what: str, *, min_count: int = 0) -> np.ndarray:
    """(K, 2) or (K, 3) points as a (K, 3) float array (z = 0 for 2D)."""
    p = _finite(value, what)
    if p.ndim != 2 or p.shape[1] not in (2, 3):
        raise FoxgloveInputError(f"{what} must be a (K, 2) or (K, 3) array, got shape {p.shape}")
    if p.shape[0] < min_count:
        raise FoxgloveInputError(f"{what} needs at least {min_count} points, got {p.shape[0]}")
    if p.shape[1] == 2:
        p = np.column_stack([p, np.zeros(p.shape[0])])
    return p


def _positive(value: float, what: str) -> float:
    v = float(value)
    if not (math.isfinite(v) and v > 0):
        raise FoxgloveInputError(f"{what} must be finite and > 0, got {value!r}")
    return v


def _vec(p: np.ndarray) -> dict[str, float]:
    return {"x": float(p[0]), "y": float(p[1]), "z": float(p[2])}


def _color(c: Sequence[float]) -> dict[str, float]:
    arr = _finite(c, "color")
    if arr.shape != (4,) or (arr < 0).any() or (arr > 1).any():
        raise FoxgloveInputError(f"color must be (r, g, b, a) in [0, 1], got {list(c)!r}")
    return {"r": float(arr[0]), "g": float(arr[1]), "b": float(arr[2]), "a": float(arr[3])}


def _pose(position: np.ndarray, orientation: Mapping[str, float] | None = None) -> dict[str, Any]:
    return {"position": _vec(position), "orientation": dict(orientation or _IDENTITY)}


def _time_ns(t_ns: int, what: str) -> int:
    if isinstance(t_ns, bool) or not isinstance(t_ns, int | np.integer):
        raise FoxgloveInputError(f"{what} must be integer nanoseconds, got {t_ns!r}")
    t = int(t_ns)
    if t < 0:
        raise FoxgloveInputError(f"{what} must be >= 0, got {t}")
    return t


def timestamp(t_ns: int) -> dict[str, int]:
    """Foxglove `time` ``{sec, nsec}`` of a non-negative time in nanoseconds."""
    sec, nsec = divmod(_time_ns(t_ns, "time"), 1_000_000_000)
    return {"sec": sec, "nsec": nsec}


def _duration(d_ns: int) -> dict[str, int]:
    sec, nsec = divmod(_time_ns(d_ns, "lifetime"), 1_000_000_000)
    return {"sec": sec, "nsec": nsec}


def quaternion_yaw(yaw_rad: float) -> dict[str, float]:
    """Rotation by `yaw_rad` about +z (ENU: 0 = east, counter-clockwise positive)."""
    yaw = float(yaw_rad)
    if not math.isfinite(yaw):
        raise FoxgloveInputError(f"yaw must be finite, got {yaw_rad!r}")
    return {"x": 0.0, "y": 0.0, "z": math.sin(yaw / 2.0), "w": math.cos(yaw / 2.0)}


def quaternion_x_to(direction: ArrayLike) -> dict[str, float]:
    """The shortest rotation taking +x onto `direction` (2D or 3D, non-zero)."""
    d = _point(direction, "direction")
    norm = float(np.linalg.norm(d))
    if norm == 0.0:
        raise FoxgloveInputError("direction must be non-zero")
    v = d / norm
    # axis-angle form, accurate down to directions next to -x: axis = x × v, angle from atan2
    axis = np.array([0.0, -v[2], v[1]])
    sin_angle = float(np.linalg.norm(axis))
    angle = math.atan2(sin_angle, float(v[0]))
    axis = axis / sin_angle if sin_angle > 0.0 else np.array([0.0, 0.0, 1.0])
    half = angle / 2.0
    q = np.append(axis * math.sin(half), math.cos(half))
    return {"x": float(q[0]), "y": float(q[1]), "z": float(q[2]), "w": float(q[3])}


def vehicle_frame_id(uav_id: str) -> str:
    """The frame of a vehicle's body: ``uav/<id>``."""
    return f"uav/{uav_id}"


# ----------------------------------------------------------------------------- geometry


def hull_mesh(vertices: ArrayLike) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Triangulate the convex hull of 2D or 3D points.

    Returns ``(points, triangles, edges)``: the hull's corner points as a (M, 3)
    array (z = 0 for 2D), (K, 3) vertex indices of triangles whose normals point
    out of the hull (counter-clockwise seen from above for 2D), and (E, 2) indices
    of the hull's real edges (diagonals inside a flat face left out).
    """
    raw = _finite(vertices, "polytope vertices")
    if raw.ndim != 2 or raw.shape[1] not in (2, 3):
        raise FoxgloveInputError(f"polytope vertices must be (K, 2) or (K, 3), got {raw.shape}")
    dim = raw.shape[1]
    try:
        hull = ConvexHull(raw)
    except (QhullError, ValueError) as e:
        raise FoxgloveInputError(f"polytope vertices span no {dim}D volume: {e}") from None
    if dim == 2:
        ring = hull.vertices  # counter-clockwise
        points = np.column_stack([raw[ring], np.zeros(len(ring))])
        m = len(ring)
        triangles = np.array([[0, k, k + 1] for k in range(1, m - 1)], dtype=np.int64)
        edges = np.array([[k, (k + 1) % m] for k in range(m)], dtype=np.int64)
        return points, triangles, edges
    used = np.unique(hull.simplices)
    remap = {int(v): i for i, v in enumerate(used)}
    points = raw[used]
    tri_list: list[list[int]] = []
    for simplex, equation in zip(hull.simplices, hull.equations, strict=True):
        a, b, c = (raw[i] for i in simplex)
        tri = [remap[int(i)] for i in simplex]
        if float(np.dot(np.cross(b - a, c - a), equation[:3])) < 0.0:
            tri[1], tri[2] = tri[2], tri[1]
        tri_list.append(tri)
    edge_set: set[tuple[int, int]] = set()
    for i, (simplex, neighbours) in enumerate(zip(hull.simplices, hull.neighbors, strict=True)):
        for k, j in enumerate(neighbours):
            if j < i or np.allclose(hull.equations[i], hull.equations[j], atol=1e-9):
                continue  # each edge once; no edge between two triangles of one face
            u, v = (remap[int(simplex[m])] for m in range(3) if m != k)
            edge_set.add((min(u, v), max(u, v)))
    return points, np.array(tri_list, dtype=np.int64), np.array(sorted(edge_set), dtype=np.int64)


# ----------------------------------------------------------------------------- primitives


def _cube(lo: ArrayLike, hi: ArrayLike, color: Color, thickness_2d: float) -> dict[str, Any]:
    lo_a = _finite(lo, "box min corner")
    hi_a = _finite(hi, "box max corner")
    if lo_a.shape != hi_a.shape or lo_a.shape not in ((2,), (3,)):
        raise FoxgloveInputError(
            f"box corners must both have 2 or 3 coordinates, got {lo_a.shape} and {hi_a.shape}"
        )
    if (hi_a < lo_a).any():
        raise FoxgloveInputError(f"box max corner {hi_a.tolist()} below min corner {lo_a.tolist()}")
    center = (lo_a + hi_a) / 2.0
    size = hi_a - lo_a
    if lo_a.shape == (2,):
        center = np.array([center[0], center[1], 0.0])
        size = np.array([size[0], size[1], thickness_2d])
    return {"pose": _pose(center), "size": _vec(size), "color": _color(color)}


def _sphere(center: np.ndarray, diameter: float, color: Color) -> dict[str, Any]:
    return {
        "pose": _pose(center),
        "size": {"x": diameter, "y": diameter, "z": diameter},
        "color": _color(color),
    }


def _line(
    points: np.ndarray, color: Color, thickness: float, line_type: int, indices: Iterable[int] = ()
) -> dict[str, Any]:
    return {
        "type": line_type,
        "pose": _pose(np.zeros(3)),
        "thickness": thickness,
        "scale_invariant": False,
        "points": [_vec(p) for p in points],
        "color": _color(color),
        "colors": [],
        "indices": [int(i) for i in indices],
    }


def _text(position: np.ndarray, text: str, color: Color, font_size: float) -> dict[str, Any]:
    return {
        "pose": _pose(position),
        "billboard": True,
        "font_size": font_size,
        "scale_invariant": True,
        "color": _color(color),
        "text": text,
    }


# ----------------------------------------------------------------------------- entities


def entity(
    entity_id: str,
    t_ns: int,
    *,
    frame_id: str = FRAME_ID,
    lifetime_ns: int = 0,
    frame_locked: bool = False,
    metadata: Mapping[str, str] | None = None,
    arrows: Sequence[dict[str, Any]] = (),
    cubes: Sequence[dict[str, Any]] = (),
    spheres: Sequence[dict[str, Any]] = (),
    lines: Sequence[dict[str, Any]] = (),
    triangles: Sequence[dict[str, Any]] = (),
    texts: Sequence[dict[str, Any]] = (),
) -> dict[str, Any]:
    """A `foxglove.SceneEntity` holding the given primitives (lifetime 0 = until replaced)."""
    return {
        "timestamp": timestamp(t_ns),
        "frame_id": frame_id,
        "id": entity_id,
        "lifetime": _duration(lifetime_ns),
        "frame_locked": frame_locked,
        "metadata": [{"key": str(k), "value": str(v)} for k, v in (metadata or {}).items()],
        "arrows": list(arrows),
        "cubes": list(cubes),
        "spheres": list(spheres),
        "cylinders": [],
        "lines": list(lines),
        "triangles": list(triangles),
        "texts": list(texts),
        "models": [],
    }


def boxes_entity(
    entity_id: str,
    t_ns: int,
    boxes: Iterable[tuple[ArrayLike, ArrayLike]],
    *,
    color: Color = COLORS["obstacle"],
    thickness_2d: float = 0.5,
    frame_id: str = FRAME_ID,
    metadata: Mapping[str, str] | None = None,
) -> dict[str, Any]:
    """Axis-aligned boxes given as (min corner, max corner), one cube each.

    For obstacles and terrain boxes alike. A 2D box becomes a slab centred on z = 0,
    `thickness_2d` metres thick.
    """
    thickness = _positive(thickness_2d, "thickness_2d")
    cubes = [_cube(lo, hi, color, thickness) for lo, hi in boxes]
    return entity(entity_id, t_ns, frame_id=frame_id, metadata=metadata, cubes=cubes)


def polytope_entity(
    entity_id: str,
    t_ns: int,
    vertices: ArrayLike,
    *,
    color: Color = COLORS["obstacle"],
    edge_color: Color = COLORS["obstacle_edge"],
    edge_thickness: float = 0.05,
    frame_id: str = FRAME_ID,
    metadata: Mapping[str, str] | None = None,
) -> dict[str, Any]:
    """A convex polytope from its vertices: hull faces as triangles, hull edges as lines.

    A 2D polygon lies at z = 0: filled by a triangle fan, outlined by a closed loop.
    """
    points, tris, edges = hull_mesh(vertices)
    thickness = _positive(edge_thickness, "edge_thickness")
    triangle_list = {
        "pose": _pose(np.zeros(3)),
        "points": [_vec(p) for p in points],
        "color": _color(color),
        "colors": [],
        "indices": [int(i) for i in tris.ravel()],
    }
    if _is_2d(vertices):
        outline = _line(points, edge_color, thickness, _LINE_LOOP)
    else:
        outline = _line(points, edge_color, thickness, _LINE_LIST, edges.ravel())
    return entity(
        entity_id,
        t_ns,
        frame_id=frame_id,
        metadata=metadata,
        triangles=[triangle_list],
        lines=[outline],
    )


def _is_2d(vertices: ArrayLike) -> bool:
    return bool(np.asarray(vertices).shape[-1] == 2)


def waypoints_entity(
    entity_id: str,
    t_ns: int,
    positions: ArrayLike,
    *,
    labels: Sequence[str] | None = None,
    visited: Sequence[bool] | None = None,
    diameter: float = 1.0,
    color: Color = COLORS["waypoint"],
    visited_color: Color = COLORS["waypoint_visited"],
    font_size: float = 14.0,
    frame_id: str = FRAME_ID,
) -> dict[str, Any]:
    """Waypoints as spheres (greyed once visited), with text labels if given."""
    pts = _points(positions, "waypoint positions")
    d = _positive(diameter, "diameter")
    n = pts.shape[0]
    if labels is not None and len(labels) != n:
        raise FoxgloveInputError(f"{len(labels)} labels for {n} waypoints")
    if visited is not None and len(visited) != n:
        raise FoxgloveInputError(f"{len(visited)} visited flags for {n} waypoints")
    spheres = [
        _sphere(p, d, visited_color if visited is not None and visited[i] else color)
        for i, p in enumerate(pts)
    ]
    texts = []
    if labels is not None:
        size = _positive(font_size, "font_size")
        offset = np.array([0.0, 0.0, d])
        texts = [
            _text(p + offset, str(label), COLORS["label"], size)
            for p, label in zip(pts, labels, strict=True)
        ]
    return entity(entity_id, t_ns, frame_id=frame_id, spheres=spheres, texts=texts)


def horizon_entity(
    entity_id: str,
    t_ns: int,
    points: ArrayLike,
    *,
    color: Color = COLORS["horizon"],
    thickness: float = 0.1,
    knot_diameter: float | None = 0.3,
    frame_id: str = FRAME_ID,
    metadata: Mapping[str, str] | None = None,
) -> dict[str, Any]:
    """A planned horizon, (N + 1, 2 or 3) positions, as a line strip with a sphere per knot."""
    pts = _points(points, "horizon points", min_count=1)
    line = _line(pts, color, _positive(thickness, "thickness"), _LINE_STRIP)
    spheres = []
    if knot_diameter is not None:
        d = _positive(knot_diameter, "knot_diameter")
        spheres = [_sphere(p, d, color) for p in pts]
    return entity(
        entity_id, t_ns, frame_id=frame_id, metadata=metadata, lines=[line], spheres=spheres
    )


def arrow_entity(
    entity_id: str,
    t_ns: int,
    tails: ArrayLike,
    vectors: ArrayLike,
    *,
    color: Color = COLORS["arrow"],
    shaft_diameter: float = 0.1,
    head_diameter: float = 0.3,
    head_length: float = 0.3,
    frame_id: str = FRAME_ID,
) -> dict[str, Any]:
    """Arrows from each tail along its vector (e.g. velocities), length = |vector|.

    A zero vector gives no arrow.
    """
    tail_pts = _points(tails, "arrow tails")
    vec_pts = _points(vectors, "arrow vectors")
    if tail_pts.shape != vec_pts.shape:
        raise FoxgloveInputError(f"{tail_pts.shape[0]} tails for {vec_pts.shape[0]} vectors")
    shaft_d = _positive(shaft_diameter, "shaft_diameter")
    head_d = _positive(head_diameter, "head_diameter")
    head_l = _positive(head_length, "head_length")
    arrows = []
    for tail, vec in zip(tail_pts, vec_pts, strict=True):
        length = float(np.linalg.norm(vec))
        if length == 0.0:
            continue
        head = min(head_l, length)
        arrows.append(
            {
                "pose": _pose(tail, quaternion_x_to(vec)),
                "shaft_length": length - head,
                "shaft_diameter": shaft_d,
                "head_length": head,
                "head_diameter": head_d,
                "color": _color(color),
            }
        )
    return entity(entity_id, t_ns, frame_id=frame_id, arrows=arrows)


def deletion(t_ns: int, entity_id: str | None = None) -> dict[str, Any]:
    """A `foxglove.SceneEntityDeletion`: of one entity, or of all (``entity_id=None``)."""
    return {
        "timestamp": timestamp(t_ns),
        "type": _DELETE_ALL if entity_id is None else _DELETE_MATCHING_ID,
        "id": "" if entity_id is None else entity_id,
    }


def scene_update(
    entities: Iterable[dict[str, Any]], deletions: Iterable[dict[str, Any]] = ()
) -> dict[str, Any]:
    """A `foxglove.SceneUpdate` message."""
    return {"deletions": list(deletions), "entities": list(entities)}


# ----------------------------------------------------------------------------- vehicles


def frame_transform(
    t_ns: int,
    child_frame_id: str,
    position: ArrayLike,
    *,
    yaw_rad: float = 0.0,
    parent_frame_id: str = FRAME_ID,
) -> dict[str, Any]:
    """A `foxglove.FrameTransform` placing `child_frame_id` at `position`, turned by yaw."""
    return {
        "timestamp": timestamp(t_ns),
        "parent_frame_id": parent_frame_id,
        "child_frame_id": child_frame_id,
        "translation": _vec(_point(position, "position")),
        "rotation": quaternion_yaw(yaw_rad),
    }


def frame_transforms(transforms: Iterable[dict[str, Any]]) -> dict[str, Any]:
    """A `foxglove.FrameTransforms` message bundling several `frame_transform`s."""
    return {"transforms": list(transforms)}


def poses_in_frame(
    t_ns: int,
    positions: ArrayLike,
    *,
    yaws_rad: ArrayLike | None = None,
    frame_id: str = FRAME_ID,
) -> dict[str, Any]:
    """A `foxglove.PosesInFrame` (a path) from (K, 2 or 3) positions and optional yaws."""
    pts = _points(positions, "positions")
    if yaws_rad is None:
        yaws = np.zeros(pts.shape[0])
    else:
        yaws = _finite(yaws_rad, "yaws_rad")
        if yaws.shape != (pts.shape[0],):
            raise FoxgloveInputError(f"{yaws.shape} yaws for {pts.shape[0]} positions")
    return {
        "timestamp": timestamp(t_ns),
        "frame_id": frame_id,
        "poses": [_pose(p, quaternion_yaw(y)) for p, y in zip(pts, yaws, strict=True)],
    }


def vehicles_entity(
    entity_id: str,
    t_ns: int,
    positions: ArrayLike,
    labels: Sequence[str],
    *,
    diameter: float = 1.5,
    color: Color = COLORS["vehicle"],
    font_size: float = 14.0,
    frame_id: str = FRAME_ID,
) -> dict[str, Any]:
    """Vehicles as spheres at their (K, 2 or 3) positions, each labelled (e.g. its id and
    mode) just above it."""
    pts = _points(positions, "vehicle positions")
    if len(labels) != pts.shape[0]:
        raise FoxgloveInputError(f"{len(labels)} labels for {pts.shape[0]} vehicles")
    d = _positive(diameter, "diameter")
    size = _positive(font_size, "font_size")
    offset = np.array([0.0, 0.0, d])
    return entity(
        entity_id, t_ns, frame_id=frame_id,
        spheres=[_sphere(p, d, color) for p in pts],
        texts=[_text(p + offset, str(label), COLORS["label"], size)
               for p, label in zip(pts, labels, strict=True)],
    )


def trail_entity(
    entity_id: str,
    t_ns: int,
    points: ArrayLike,
    *,
    color: Color = COLORS["trail"],
    thickness: float = 0.15,
    frame_id: str = FRAME_ID,
    metadata: Mapping[str, str] | None = None,
) -> dict[str, Any]:
    """A flown trail, (K, 2 or 3) positions oldest first, as a line strip."""
    pts = _points(points, "trail points", min_count=1)
    line = _line(pts, color, _positive(thickness, "thickness"), _LINE_STRIP)
    return entity(entity_id, t_ns, frame_id=frame_id, metadata=metadata, lines=[line])


def location_fix(
    t_ns: int,
    frame_id: str,
    latitude_deg: float,
    longitude_deg: float,
    altitude_m: float,
    *,
    color: Color | None = None,
) -> dict[str, Any]:
    """A `foxglove.LocationFix` (WGS-84; altitude above the ellipsoid as the schema says:
    the caller passes what it has, e.g. above mean sea level) without covariance."""
    lat = float(_finite(latitude_deg, "latitude"))
    lon = float(_finite(longitude_deg, "longitude"))
    alt = float(_finite(altitude_m, "altitude"))
    if not (-90.0 <= lat <= 90.0 and -180.0 <= lon <= 180.0):
        raise FoxgloveInputError(f"latitude/longitude out of range: {lat}, {lon}")
    fix: dict[str, Any] = {
        "timestamp": timestamp(t_ns),
        "frame_id": str(frame_id),
        "latitude": lat,
        "longitude": lon,
        "altitude": alt,
        "position_covariance": [0.0] * 9,
        "position_covariance_type": 0,
    }
    if color is not None:
        fix["color"] = _color(color)
    return fix
