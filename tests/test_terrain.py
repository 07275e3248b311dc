"""Terrain: ESRI ASCII grids, height arrays, and their merge into conservative boxes."""

from __future__ import annotations

import importlib.util
import itertools
from pathlib import Path
from types import ModuleType

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from planner.terrain import (
    TerrainError,
    TerrainModel,
    build_terrain,
    dem_from_array,
    parse_esri_ascii,
    read_esri_ascii,
)

ROOT = Path(__file__).resolve().parents[1]
HILLS = ROOT / "examples" / "terrain" / "hills.asc"

GRID = """ncols 3
nrows 2
{x} 100.0
{y} 200.0
cellsize 10
NODATA_value -9999
1 2 3
4 5 6
"""


def _write(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "dem.asc"
    path.write_text(text, encoding="ascii")
    return path


def test_corner_grid_is_read_with_rows_flipped_to_south_first(tmp_path: Path) -> None:
    dem = read_esri_ascii(_write(tmp_path, GRID.format(x="xllcorner", y="yllcorner")))
    assert dem.shape == (2, 3)
    # The file lists the northern row first; row 0 of the array is the southern one.
    assert dem.heights.tolist() == [[4, 5, 6], [1, 2, 3]]
    assert dem.origin == (100.0, 200.0) and dem.cellsize == 10.0
    assert dem.extent == (100.0, 200.0, 130.0, 220.0)


def test_center_grid_origin_is_half_a_cell_south_west(tmp_path: Path) -> None:
    dem = read_esri_ascii(_write(tmp_path, GRID.format(x="XLLCENTER", y="yllcenter")))
    assert dem.origin == (95.0, 195.0)
    model = build_terrain(dem, clearance=0.0, height_step=0.0)
    # The north-west cell (file row 1, column 1) is centred on (100, 210).
    assert model.height_at(100.0, 210.0) == 1.0


def test_corner_and_centre_may_be_mixed_between_axes(tmp_path: Path) -> None:
    dem = read_esri_ascii(_write(tmp_path, GRID.format(x="xllcorner", y="yllcenter")))
    assert dem.origin == (100.0, 195.0)


def test_nodata_is_an_error_unless_filled(tmp_path: Path) -> None:
    text = GRID.format(x="xllcorner", y="yllcorner").replace("5 6", "-9999 6")
    path = _write(tmp_path, text)
    with pytest.raises(
        TerrainError,
        match=r"1 cells are NODATA \(-9999\), first at data row 2, "
        r"column 2",
    ):
        read_esri_ascii(path)
    dem = read_esri_ascii(path, nodata_fill=0.0)
    assert dem.heights[0].tolist() == [4, 0, 6]


@pytest.mark.parametrize(
    ("text", "message"),
    [
        (GRID.format(x="xllcorner", y="yllcorner").replace("ncols 3\n", ""), "missing ncols"),
        (
            GRID.format(x="xllcorner", y="yllcorner").replace("cellsize 10", "cellsize -1"),
            "cellsize: must be > 0",
        ),
        (
            GRID.format(x="xllcorner", y="yllcorner").replace("ncols 3", "ncols 2.5"),
            "ncols: must be a positive integer",
        ),
        (
            GRID.format(x="xllcorner", y="yllcorner").replace("nrows 2", "nrows two"),
            "nrows: not a number",
        ),
        (
            GRID.format(x="xllcorner", y="yllcorner").replace("ncols 3", "ncols 3\nbands 1"),
            "unknown header key 'bands'",
        ),
        (
            GRID.format(x="xllcorner", y="yllcorner").replace("ncols 3", "ncols 3\nncols 3"),
            "duplicate header key",
        ),
        (
            "ncols 3\nnrows 2\nxllcorner 0\nxllcenter 0\nyllcorner 0\ncellsize 1\n1 2 3\n4 5 6\n",
            "exactly one of xllcorner and xllcenter",
        ),
        (
            GRID.format(x="xllcorner", y="yllcorner").replace("4 5 6\n", ""),
            "expected nrows = 2 data rows, got 1",
        ),
        (GRID.format(x="xllcorner", y="yllcorner") + "7 8 9\n", "more than nrows = 2"),
        (
            GRID.format(x="xllcorner", y="yllcorner").replace("4 5 6", "4 5"),
            "data row 2 has 2 values, expected ncols = 3",
        ),
        (GRID.format(x="xllcorner", y="yllcorner").replace("4 5 6", "4 x 6"), "not a number: 'x'"),
        (
            GRID.format(x="xllcorner", y="yllcorner").replace("4 5 6", "4 nan 6"),
            "1 values are NaN or infinite, first at data row 2, column 2",
        ),
    ],
)
def test_grid_errors_are_one_clear_line(tmp_path: Path, text: str, message: str) -> None:
    path = _write(tmp_path, text)
    with pytest.raises(TerrainError, match=message) as info:
        read_esri_ascii(path)
    assert "\n" not in str(info.value) and str(path) in str(info.value)


def test_missing_and_unreadable_files(tmp_path: Path) -> None:
    with pytest.raises(TerrainError, match="DEM file not found"):
        read_esri_ascii(tmp_path / "nope.asc")
    path = tmp_path / "bin.asc"
    path.write_bytes(b"ncols \xff\n")
    with pytest.raises(TerrainError, match="non-ASCII"):
        read_esri_ascii(path)


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"heights": [[1.0, float("nan")]]}, "NaN or infinite, first at row 0, column 1"),
        ({"heights": [1.0, 2.0]}, "non-empty 2-D grid"),
        ({"heights": [["a"]]}, "not a numeric grid"),
        ({"heights": [[1.0]], "cellsize": 0.0}, "cellsize: must be > 0"),
        ({"heights": [[1.0]], "cellsize": float("inf")}, "cellsize: must be finite"),
        ({"heights": [[1.0]], "origin": (0.0, float("nan"))}, r"origin\[1\]: must be finite"),
    ],
)
def test_array_errors(kwargs: dict[str, object], message: str) -> None:
    args = {"cellsize": 1.0, "origin": (0.0, 0.0), **kwargs}
    with pytest.raises(TerrainError, match=message):
        dem_from_array(args["heights"], args["cellsize"], args["origin"])  # type: ignore[arg-type]


def test_array_row_order() -> None:
    south_first = dem_from_array([[1, 2], [3, 4]], 1.0)
    north_first = dem_from_array([[3, 4], [1, 2]], 1.0, row_order="north_to_south")
    assert np.array_equal(south_first.heights, north_first.heights)
    assert (
        parse_esri_ascii(
            "ncols 2\nnrows 2\nxllcorner 0\nyllcorner 0\ncellsize 1\n3 4\n1 2\n"
        ).heights.tolist()
        == south_first.heights.tolist()
    )


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"clearance": -1.0, "height_step": 1.0}, "clearance: must be >= 0"),
        ({"clearance": 1.0, "height_step": -1.0}, "height_step: must be >= 0"),
        ({"clearance": 1.0, "height_step": 1.0, "method": "octree"}, "method: must be"),
    ],
)
def test_build_errors(kwargs: dict[str, object], message: str) -> None:
    with pytest.raises(TerrainError, match=message):
        build_terrain(dem_from_array([[1.0]], 1.0), **kwargs)  # type: ignore[arg-type]


def test_heights_and_tops_at_points() -> None:
    dem = dem_from_array([[0.0, 10.0], [3.0, 0.0]], 10.0, (100.0, 0.0))
    model = build_terrain(dem, clearance=5.0, height_step=4.0)
    assert model.floor_z == 5.0
    assert model.height_at(105.0, 5.0) == 0.0
    assert model.height_at(115.0, 5.0) == 10.0
    assert model.height_at(110.0, 5.0) == 10.0  # on the border: the higher cell
    assert model.height_at(110.0, 10.0) == 10.0  # the corner of all four
    assert model.top_at(105.0, 15.0) == 9.0  # 3 + 5 = 8, rounded up to 5 + 4
    assert model.top_at(115.0, 5.0) == 17.0  # 10 + 5 = 15 -> 5 + 3 * 4
    assert model.top_at(105.0, 5.0) == 5.0  # the lowest cell: the floor, no box
    assert model.top_at(0.0, 0.0) == 5.0  # outside: only the floor
    with pytest.raises(TerrainError, match=r"outside the terrain grid \[100, 120\] x \[0, 20\]"):
        model.height_at(99.0, 5.0)
    assert model.box_count == 2 and model.cell_count == 4
    assert [b.id for b in model.boxes] == ["terrain-0", "terrain-1"]


def _check_model(model: TerrainModel) -> None:
    """Every cell covered from the base up to exactly its quantised top, no two boxes overlap."""
    dem = model.dem
    ny, nx = dem.shape
    c = dem.cellsize
    true_top = dem.heights + model.clearance
    lo = np.array([b.lo for b in model.boxes]).reshape(-1, 3)
    hi = np.array([b.hi for b in model.boxes]).reshape(-1, 3)
    for iy in range(ny):
        for ix in range(nx):
            x = dem.origin[0] + (ix + 0.5) * c
            y = dem.origin[1] + (iy + 0.5) * c
            over = (lo[:, 0] < x) & (x < hi[:, 0]) & (lo[:, 1] < y) & (y < hi[:, 1])
            top = model.cell_tops[iy, ix]
            step = model.height_step
            assert top >= true_top[iy, ix]
            assert top - true_top[iy, ix] <= (step if step > 0 else 0.0) + 1e-9
            if not np.any(over):
                assert top == model.floor_z  # needs no box: the floor bounds it
                continue
            # The boxes over the cell stack from the base to its top without gaps.
            spans = sorted(zip(lo[over, 2], hi[over, 2], strict=True))
            assert spans[0][0] == model.base_z < model.floor_z
            for (_, a_hi), (b_lo, _) in itertools.pairwise(spans):
                assert a_hi == b_lo
            assert spans[-1][1] == top > model.floor_z
    overlap = np.all((lo[:, None, :] < hi[None, :, :]) & (lo[None, :, :] < hi[:, None, :]), axis=2)
    np.fill_diagonal(overlap, False)
    assert not np.any(overlap)


@settings(max_examples=40, deadline=None)
@given(
    heights=st.integers(1, 9).flatmap(
        lambda ny: st.integers(1, 9).flatmap(
            lambda nx: st.lists(
                st.lists(
                    st.sampled_from([0.0, 0.5, 3.0, 7.25, 12.0, 12.1, 30.0]),
                    min_size=nx,
                    max_size=nx,
                ),
                min_size=ny,
                max_size=ny,
            )
        )
    ),
    clearance=st.sampled_from([0.0, 2.0, 5.5]),
    step=st.sampled_from([0.0, 0.5, 4.0, 10.0]),
    method=st.sampled_from(["greedy", "quadtree", "layered"]),
)
def test_boxes_cover_every_cell_conservatively_without_overlap(
    heights: list[list[float]], clearance: float, step: float, method: str
) -> None:
    dem = dem_from_array(heights, 2.5, (-3.0, 7.0))
    model = build_terrain(dem, clearance=clearance, height_step=step, method=method)  # type: ignore[arg-type]
    _check_model(model)


def test_merging_needs_far_fewer_boxes_than_cells() -> None:
    dem = read_esri_ascii(HILLS)
    counts = {
        m: build_terrain(dem, clearance=5.0, height_step=4.0, method=m).box_count
        for m in ("greedy", "quadtree", "layered")
    }
    assert counts["greedy"] < dem.cell_count / 5
    assert counts["layered"] < counts["greedy"] < counts["quadtree"]


def _load_make_dem() -> ModuleType:
    spec = importlib.util.spec_from_file_location("make_dem", HILLS.with_name("make_dem.py"))
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_committed_dem_is_what_the_script_generates(tmp_path: Path) -> None:
    make_dem = _load_make_dem()
    out = tmp_path / "hills.asc"
    make_dem.write_esri_ascii(out, make_dem.hills())
    assert out.read_bytes() == HILLS.read_bytes()
    dem = read_esri_ascii(HILLS)
    assert dem.shape == (100, 120) and dem.cell_count >= 100 * 100
    assert dem.heights.min() == 0.0 and dem.heights.max() == 60.0
    model = build_terrain(dem, clearance=5.0, height_step=4.0)
    _check_model(model)
