"""Visibility graphs, distance tables and cost maps (paper §3.2, §4.5.1)."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial import ConvexHull

from planner.costmap import CostMap, cost_map, cost_maps
from planner.geometry import Polytope, box, polytope, segment_is_free
from planner.terrain import build_terrain, dem_from_array
from planner.visibility import (
    ObstacleTree,
    VisibilityError,
    VisibilityGraph,
    add_obstacles,
    build_visibility_graph,
    distance_tables,
)

SQRT5 = float(np.sqrt(5.0))
SQRT6 = float(np.sqrt(6.0))


# ---------------------------------------------------------------------------------------
# Independent checks


def _max_depth(o: Polytope, p: np.ndarray, q: np.ndarray) -> float:
    """Deepest penetration of the segment into ``o``: ``max_t min_f (b_f - A_f x(t))``.

    The function is concave and piecewise linear in ``t``, so its maximum over
    ``[0, 1]`` is at an end or where two faces' lines cross.
    """
    c = o.b - o.A @ p
    s = o.A @ (q - p)
    ts = [0.0, 1.0]
    for f, g in itertools.combinations(range(len(c)), 2):
        if s[f] != s[g]:
            t = (c[f] - c[g]) / (s[f] - s[g])
            if 0.0 < t < 1.0:
                ts.append(t)
    return max(float(np.min(c - t * s)) for t in ts)


def _inside_any(obstacles: list[Polytope], pts: np.ndarray, depth: float) -> np.ndarray:
    out = np.zeros(len(pts), dtype=bool)
    for o in obstacles:
        out |= np.max(pts @ o.A.T - o.b, axis=1) < -depth
    return out


def _check_edges(graph: VisibilityGraph, obstacles: list[Polytope]) -> None:
    """No edge enters an obstacle: by dense sampling and by the exact depth above."""
    i, j = graph.edges()
    p, q = graph.nodes[i], graph.nodes[j]
    t = np.linspace(0.0, 1.0, 65)
    samples = p[:, None, :] + t[None, :, None] * (q - p)[:, None, :]
    bad = _inside_any(obstacles, samples.reshape(-1, graph.dim), 1e-6)
    assert not np.any(bad), "an edge sample lies inside an obstacle"
    for a, b in zip(p, q, strict=True):
        for o in obstacles:
            if np.all(np.minimum(a, b) < o.hi) and np.all(np.maximum(a, b) > o.lo):
                assert _max_depth(o, a, b) <= 1e-6


def _check_distances(graph: VisibilityGraph) -> np.ndarray:
    """All-pairs distances among the given points: triangle inequality, >= straight line,
    and every path is made of graph edges and as long as its distance."""
    n = graph.n_fixed
    dist, _ = graph.distances_from(range(n))
    d = dist[:, :n]
    pts = graph.fixed_points
    straight = np.linalg.norm(pts[:, None, :] - pts[None, :, :], axis=2)
    finite = np.isfinite(d)
    assert np.all(d[finite] >= straight[finite] - 1e-9)
    assert np.allclose(d, d.T, equal_nan=True)
    for a, b, c in itertools.product(range(n), repeat=3):
        if np.isfinite(d[a, b]) and np.isfinite(d[b, c]):
            assert d[a, c] <= d[a, b] + d[b, c] + 1e-9
    adj = graph.adjacency.tocsr()
    for a, b in itertools.product(range(n), repeat=2):
        if not np.isfinite(d[a, b]):
            continue
        path = graph.shortest_path(a, b)
        assert path[0] == a and path[-1] == b
        length = sum(adj[u, v] for u, v in itertools.pairwise(path))
        direct = sum(np.linalg.norm(graph.nodes[u] - graph.nodes[v])
                     for u, v in itertools.pairwise(path))
        assert length == pytest.approx(d[a, b]) and direct == pytest.approx(d[a, b])
    return d


# ---------------------------------------------------------------------------------------
# Random scenes


def _random_polytope(rng: np.random.Generator, d: int) -> Polytope:
    centre = rng.uniform(-4.0, 4.0, d)
    pts = centre + rng.normal(0.0, 1.2, (rng.integers(d + 2, 9), d))
    hull = ConvexHull(pts)
    return polytope(hull.equations[:, :d], -hull.equations[:, d])


def _random_box(rng: np.random.Generator, d: int, integer: bool) -> Polytope:
    if integer:
        lo = rng.integers(-3, 3, d).astype(float)
        return box(lo, lo + rng.integers(1, 4, d))
    lo = rng.uniform(-5.0, 3.0, d)
    return box(lo, lo + rng.uniform(0.3, 3.0, d))


def _scene(seed: int, d: int, kind: str) -> tuple[np.ndarray, list[Polytope]]:
    rng = np.random.default_rng(seed)
    n_obs = int(rng.integers(1, 5 if d == 2 else 4))
    obs = []
    for _ in range(n_obs):
        if kind == "polytope" or (kind == "mixed" and rng.random() < 0.5):
            obs.append(_random_polytope(rng, d))
        else:
            obs.append(_random_box(rng, d, integer=kind == "grid"))
    n_pts = int(rng.integers(2, 5))
    if kind == "grid":  # lattice points: edges often lie in shared faces
        pts = rng.integers(-4, 5, (n_pts, d)).astype(float)
    else:
        pts = rng.uniform(-6.0, 6.0, (n_pts, d))
    return pts, obs


def _union_interior(obs: list[Polytope], pts: np.ndarray) -> np.ndarray:
    """For boxes with integer corners: is the point inside the union's interior?

    Exact and independent of the graph code: a point is interior when every
    unit lattice cell whose closure contains it is covered by some box.
    """
    out = np.ones(len(pts), dtype=bool)
    for k, p in enumerate(pts):
        choices = [[np.floor(x)] if x != np.floor(x) else [x - 1.0, x] for x in p]
        for corner in itertools.product(*choices):
            centre = np.array(corner) + 0.5
            if not any(np.all((o.lo < centre) & (centre < o.hi)) for o in obs):
                out[k] = False
                break
    return out


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), d=st.sampled_from([2, 3]),
       kind=st.sampled_from(["box", "polytope", "mixed"]))
def test_no_edge_enters_an_obstacle(seed: int, d: int, kind: str) -> None:
    pts, obs = _scene(seed, d, kind)
    graph = build_visibility_graph(pts, obs)
    _check_edges(graph, obs)
    _check_distances(graph)


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), d=st.sampled_from([2, 3]))
def test_no_edge_runs_inside_touching_boxes(seed: int, d: int) -> None:
    """Boxes on a unit lattice touch and share faces; edges must not slip between them."""
    pts, obs = _scene(seed, d, "grid")
    graph = build_visibility_graph(pts, obs)
    _check_edges(graph, obs)
    i, j = graph.edges()
    t = (np.arange(40) + 0.5) / 40
    samples = graph.nodes[i][:, None, :] + t[None, :, None] * (
        graph.nodes[j] - graph.nodes[i])[:, None, :]
    assert not np.any(_union_interior(obs, samples.reshape(-1, d)))
    _check_distances(graph)


@settings(max_examples=15, deadline=None)
@given(seed=st.integers(0, 2**32 - 1))
def test_2d_pruning_never_changes_a_distance(seed: int) -> None:
    pts, obs = _scene(seed, 2, "box")
    full = build_visibility_graph(pts, obs, prune=False)
    pruned = build_visibility_graph(pts, obs)
    assert pruned.n_nodes <= full.n_nodes
    a = full.distances_from(range(full.n_fixed))[0][:, : full.n_fixed]
    b = pruned.distances_from(range(pruned.n_fixed))[0][:, : pruned.n_fixed]
    assert np.allclose(a, b, equal_nan=True)


@settings(max_examples=15, deadline=None)
@given(seed=st.integers(0, 2**32 - 1))
def test_3d_steiner_points_never_lengthen_a_path(seed: int) -> None:
    pts, obs = _scene(seed, 3, "box")
    plain = build_visibility_graph(pts, obs)
    steiner = build_visibility_graph(pts, obs, steiner_per_edge=2)
    assert steiner.n_nodes > plain.n_nodes
    a = plain.distances_from(range(plain.n_fixed))[0][:, : plain.n_fixed]
    b = steiner.distances_from(range(steiner.n_fixed))[0][:, : steiner.n_fixed]
    finite = np.isfinite(a)
    assert np.all(b[finite] <= a[finite] + 1e-9)
    _check_edges(steiner, obs)


@settings(max_examples=15, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), d=st.sampled_from([2, 3]))
def test_adding_obstacles_equals_a_rebuild(seed: int, d: int) -> None:
    pts, obs = _scene(seed, d, "mixed")
    rng = np.random.default_rng(seed + 1)
    extra = [_random_box(rng, d, integer=False)]
    floor = -2.0 if d == 3 else None
    grown = add_obstacles(build_visibility_graph(pts, obs, floor_z=floor), extra)
    rebuilt = build_visibility_graph(pts, obs + extra, floor_z=floor)
    assert np.array_equal(grown.nodes, rebuilt.nodes)
    assert (grown.adjacency != rebuilt.adjacency).nnz == 0


@settings(max_examples=20, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), d=st.sampled_from([2, 3]))
def test_tree_agrees_with_the_plain_segment_test(seed: int, d: int) -> None:
    rng = np.random.default_rng(seed)
    obs = [_random_box(rng, d, integer=True) for _ in range(12)] + [_random_polytope(rng, d)]
    p = rng.integers(-5, 6, (200, d)).astype(float)
    q = rng.integers(-5, 6, (200, d)).astype(float)
    q[:10] = p[:10]  # points as zero-length segments
    got = ObstacleTree.build(obs, leaf_size=3).segments_blocked(p, q)
    want = [not segment_is_free(obs, a, b) for a, b in zip(p, q, strict=True)]
    assert got.tolist() == want


# ---------------------------------------------------------------------------------------
# Known answers


def test_square_between_two_points() -> None:
    graph = build_visibility_graph([[-3, 0], [3, 0]], [box([-1, -1], [1, 1])])
    tables = distance_tables(graph, 1, 1)
    # Over a corner, along the top side, down past the other corner: sqrt(5) + 2 + sqrt(5).
    assert tables.start_to_waypoint[0, 0] == pytest.approx(2 * SQRT5 + 2)
    assert tables.waypoint_to_start[0, 0] == pytest.approx(2 * SQRT5 + 2)
    assert tables.waypoint_to_waypoint[0, 0] == 0.0
    path = tables.path_points(tables.start(0), tables.waypoint(0))
    assert len(path) == 4 and np.allclose(np.abs(path[1:3]), 1.0)


def test_two_touching_squares_block_the_gap_between_them() -> None:
    # The points sit on the line x = 1 where the squares meet: no way through.
    graph = build_visibility_graph([[1, -1], [1, 2]], [box([0, 0], [1, 1]), box([1, 0], [2, 1])])
    d = distance_tables(graph, 1, 1).start_to_waypoint[0, 0]
    assert d == pytest.approx(np.sqrt(2) + 1 + np.sqrt(2))
    # (1, 0) and (1, 1) are no corners of the union: dropped.
    assert graph.n_nodes == 2 + 4


def test_tables_have_the_assignment_shapes() -> None:
    starts = [[-5, -5], [5, 5], [-5, 5]]
    wps = [[0, 3], [3, 0], [-3, 0], [0, -3], [4, -4]]
    graph = build_visibility_graph(starts + wps, [box([-1, -1], [1, 1])])
    t = distance_tables(graph, 3, 5)
    assert t.start_to_waypoint.shape == (3, 5)
    assert t.waypoint_to_waypoint.shape == (5, 5)
    assert t.waypoint_to_start.shape == (5, 3)
    assert np.allclose(t.start_to_waypoint, t.waypoint_to_start.T)
    assert t.waypoint_to_waypoint[1, 2] == pytest.approx(2 * np.sqrt(4 + 1) + 2)
    with pytest.raises(VisibilityError, match="not 2 starts"):
        distance_tables(graph, 2, 5)


def test_cube_vertex_graph_is_an_upper_bound_tightened_by_steiner_points() -> None:
    cube = [box([-1, -1, -1], [1, 1, 1])]
    pts = [[-3, 0, 0], [3, 0, 0]]
    plain = distance_tables(build_visibility_graph(pts, cube), 1, 1).start_to_waypoint[0, 0]
    mid = distance_tables(build_visibility_graph(pts, cube, steiner_per_edge=1),
                          1, 1).start_to_waypoint[0, 0]
    assert plain == pytest.approx(2 * SQRT6 + 2)  # via two cube corners
    assert mid == pytest.approx(2 * SQRT5 + 2)  # via edge midpoints: the true shortest path


def test_floor_crossings_let_a_path_hug_the_ground() -> None:
    tower = [box([-1, -1, -5], [1, 1, 2])]
    pts = [[-3, 0, 0], [3, 0, 0]]
    low = build_visibility_graph(pts, tower, floor_z=0.0)
    high = build_visibility_graph(pts, tower, floor_z=0.0, floor_crossings=False)
    assert distance_tables(low, 1, 1).start_to_waypoint[0, 0] == pytest.approx(2 * SQRT5 + 2)
    assert distance_tables(high, 1, 1).start_to_waypoint[0, 0] == pytest.approx(8.0)
    assert np.all(low.nodes[:, 2] >= 0.0) and np.all(high.nodes[:, 2] >= 0.0)


def test_vertices_inside_other_obstacles_are_dropped() -> None:
    big = box([0, 0], [4, 4])
    small = box([1, 1], [2, 2])  # entirely inside
    graph = build_visibility_graph([[-1, -1]], [big, small])
    assert graph.n_vertex == 4
    assert not np.any(big.contains_points(graph.nodes))


def test_terrain_edges_never_pass_below_the_ground() -> None:
    rng = np.random.default_rng(7)
    heights = np.round(rng.uniform(0.0, 20.0, (9, 11)) * (rng.random((9, 11)) < 0.6), 1)
    model = build_terrain(dem_from_array(heights, 5.0), clearance=2.0, height_step=4.0)
    pts = [[-1.0, -1.0, 3.0], [56.0, 46.0, 3.0], [20.0, 20.0, 40.0]]
    graph = build_visibility_graph(pts, model.boxes, floor_z=model.floor_z)
    i, j = graph.edges()
    t = np.linspace(0.0, 1.0, 201)
    s = graph.nodes[i][:, None, :] + t[None, :, None] * (graph.nodes[j] - graph.nodes[i])[:, None]
    s = s.reshape(-1, 3)
    x0, y0, x1, y1 = model.extent
    over = (s[:, 0] > x0) & (s[:, 0] < x1) & (s[:, 1] > y0) & (s[:, 1] < y1)
    # Lowest top among the cells a point touches: below it the point is inside the ground.
    u = (s[over, 0] - x0) / 5.0
    v = (s[over, 1] - y0) / 5.0
    ny, nx = heights.shape
    low = np.full(u.size, np.inf)
    for du, dv in itertools.product([-1e-9, 1e-9], repeat=2):
        iu = np.clip(np.floor(u + du), 0, nx - 1).astype(int)
        iv = np.clip(np.floor(v + dv), 0, ny - 1).astype(int)
        low = np.minimum(low, model.cell_tops[iv, iu])
    assert np.all(s[over, 2] >= low - 1e-6)
    assert np.all(s[:, 2] >= model.floor_z - 1e-9)
    assert graph.n_edges > 0


def test_node_spacing_thins_the_graph_and_keeps_an_upper_bound() -> None:
    rng = np.random.default_rng(3)
    heights = np.round(rng.uniform(0.0, 30.0, (12, 12)), 0)
    model = build_terrain(dem_from_array(heights, 10.0), clearance=5.0, height_step=5.0)
    pts = [[-5.0, -5.0, 20.0], [125.0, 125.0, 20.0], [60.0, -5.0, 10.0]]
    full = build_visibility_graph(pts, model.boxes, floor_z=model.floor_z)
    thin = build_visibility_graph(pts, model.boxes, floor_z=model.floor_z, node_spacing=25.0)
    assert thin.n_nodes < full.n_nodes / 2
    a = full.distances_from(range(3))[0][:, :3]
    b = thin.distances_from(range(3))[0][:, :3]
    assert np.all(b >= a - 1e-9) and np.all(np.isfinite(b))
    _check_edges(thin, list(model.boxes))


def test_building_is_deterministic() -> None:
    pts, obs = _scene(11, 3, "mixed")
    a = build_visibility_graph(pts, obs, steiner_per_edge=1)
    b = build_visibility_graph(pts, obs, steiner_per_edge=1)
    assert np.array_equal(a.nodes, b.nodes) and (a.adjacency != b.adjacency).nnz == 0


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"points": [[0, 0, 0]], "obstacles": [box([0, 0], [1, 1])]}, "is 2D but the points"),
        ({"points": [[0, float("nan")]]}, "NaN or infinite"),
        ({"points": [0, 1]}, r"\(n, 2\) or \(n, 3\)"),
        ({"points": [[0, 0]], "steiner_per_edge": -1}, "steiner_per_edge must be >= 0"),
        ({"points": [[0, 0]], "floor_z": 0.0}, "only meaningful in 3D"),
        ({"points": [[0, 0]], "node_spacing": 0.0}, "node_spacing must be > 0"),
    ],
)
def test_bad_inputs(kwargs: dict[str, object], message: str) -> None:
    args = {"obstacles": [], **kwargs}
    with pytest.raises(VisibilityError, match=message):
        build_visibility_graph(args.pop("points"), args.pop("obstacles"), **args)  # type: ignore[arg-type]


# ---------------------------------------------------------------------------------------
# Cost maps


def test_cost_map_of_a_waypoint_matches_dijkstra() -> None:
    obs = [box([-1, -1], [1, 1]), box([2, -3], [3, 0])]
    graph = build_visibility_graph([[-3, 0], [5, 0]], obs)
    cm = cost_map(graph, [5, 0])
    assert np.array_equal(cm.points[0], [5, 0]) and cm.costs[0] == 0.0
    dist = graph.distances_from([1])[0][0]
    for point, cost in zip(cm.points[1:], cm.costs[1:], strict=True):
        k = int(np.nonzero(np.all(graph.nodes == point, axis=1))[0][0])
        assert k >= graph.n_fixed  # only obstacle vertices, no other given points
        assert cost == pytest.approx(dist[k])
    assert len(cm) == 1 + graph.n_nodes - graph.n_fixed


def test_cost_map_of_a_new_goal_equals_one_built_with_it() -> None:
    obs = [box([-1, -1], [1, 1]), box([2, -3], [3, 0])]
    graph = build_visibility_graph([[-3, 0]], obs)
    goal = [4.0, 2.0]
    joined = cost_map(graph, goal)
    direct = cost_map(obs, goal)
    assert np.allclose(joined.costs, direct.costs) and np.allclose(joined.points, direct.points)
    assert joined == direct and joined.digest == direct.digest
    several = cost_maps(graph, [goal, [-3.0, 0.0]])
    assert several[0] == joined and several[1] != joined


def test_unreachable_points_are_dropped() -> None:
    # A closed ring of four boxes around the goal and a small box: the ring's outer corners
    # cannot reach the goal (its inner corners are concave, no nodes at all).
    ring = [box([-3, -3], [3, -2]), box([-3, 2], [3, 3]), box([-3, -2], [-2, 2]),
            box([2, -2], [3, 2])]
    cm = cost_map([*ring, box([0.5, 0.5], [1.0, 1.0])], [0.0, 0.0])
    graph = build_visibility_graph([[0.0, 0.0]], ring)
    assert graph.n_vertex == 4  # the outer corners exist as nodes
    assert np.all(np.isfinite(cm.costs))
    assert np.all(np.abs(cm.points).max(axis=1) <= 1.0)
    assert len(cm) == 1 + 4  # the goal and the small box's corners


def test_cost_map_digest_names_the_content() -> None:
    a = CostMap(np.array([0.0, 0.0]), np.array([[0.0, 0.0], [1.0, 2.0]]), np.array([0.0, 2.5]))
    b = CostMap(np.array([0.0, 0.0]), np.array([[0.0, 0.0], [1.0, 2.0]]), np.array([0.0, 2.5]))
    c = CostMap(np.array([0.0, 0.0]), np.array([[0.0, 0.0], [1.0, 2.0]]), np.array([0.0, 2.6]))
    assert a == b and hash(a) == hash(b) and len(a.digest) == 64
    assert a != c and a.digest != c.digest
    assert not a.costs.flags.writeable
    with pytest.raises(VisibilityError, match="shapes disagree"):
        CostMap(np.zeros(2), np.zeros((2, 2)), np.zeros(3))
    with pytest.raises(VisibilityError, match="NaN or infinite"):
        CostMap(np.zeros(2), np.zeros((1, 2)), np.array([np.inf]))


@settings(max_examples=15, deadline=None)
@given(seed=st.integers(0, 2**32 - 1))
def test_graph_segment_test_agrees_with_the_plain_one_over_columns(seed: int) -> None:
    """Columns standing below the floor switch the raster prefilter on: same answers."""
    rng = np.random.default_rng(seed)
    obs = []
    for _ in range(30):
        lo = np.append(rng.uniform(0.0, 50.0, 2), -2.0)
        obs.append(box(lo, lo + np.append(rng.uniform(1.0, 12.0, 2), rng.uniform(3.0, 20.0))))
    graph = build_visibility_graph([[0.0, 0.0, 0.0]], obs, floor_z=0.0)
    assert graph._raster is not None
    p = rng.uniform([-5, -5, 0], [65, 65, 25], (300, 3))
    q = rng.uniform([-5, -5, 0], [65, 65, 25], (300, 3))
    want = [segment_is_free(obs, a, b) for a, b in zip(p, q, strict=True)]
    assert graph.segments_free(p, q).tolist() == want
    assert 0 < sum(want) < len(want)


def test_coinciding_points_are_zero_apart() -> None:
    graph = build_visibility_graph([[0, 0], [0, 0], [5, 0]], [box([2, -1], [3, 1])])
    t = distance_tables(graph, 1, 2)
    assert t.start_to_waypoint[0, 0] == 0.0 and t.node_path(0, 1) == [0, 1]
    assert t.start_to_waypoint[0, 1] == pytest.approx(SQRT5 + 1 + SQRT5)
