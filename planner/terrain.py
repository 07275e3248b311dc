"""Terrain from a height grid (DEM) as a few conservative boxes (formulation.md §1, paper §2).

A DEM is a grid of ground heights. Every cell becomes a column from below the
ground up to ``height + clearance``; columns are merged into as few boxes as
the heights allow after quantising the tops *upwards* to multiples of
``height_step`` above the floor, so a box is never lower than the true
``height + clearance`` anywhere over its footprint and never more than one step
above it. The ground itself is the bound ``z >= floor_z = ground_min +
clearance``; cells whose top does not rise above the floor need no box.

Grid convention: ``heights[iy, ix]`` with row ``iy = 0`` the *southernmost*
row, so that ``y`` grows with the row index (ENU). Cell ``(iy, ix)`` covers
``x in [x0 + ix c, x0 + (ix + 1) c]``, ``y in [y0 + iy c, y0 + (iy + 1) c]``
where ``(x0, y0)`` is the south-west corner of the grid. ESRI ASCII grids list
rows from north to south; :func:`read_esri_ascii` flips them.
"""

from __future__ import annotations

import math
import os
import stat
from dataclasses import dataclass, replace
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from planner.geometry import FloatArray, Polytope, box

MergeMethod = Literal["greedy", "quadtree", "layered"]
RowOrder = Literal["south_to_north", "north_to_south"]

BASE_DEPTH = 1.0
"""Boxes start this far (m) below the lowest ground, so nothing can pass under them."""


class TerrainError(ValueError):
    """A DEM that cannot be read or used (one line naming what is wrong).

    Where the message quotes the file's text, the quote is kept apart:
    :attr:`without_quote` is the message with no byte of the file in it (what a
    scenario error may show when the file is not the user's own to read).
    """

    def __init__(self, message: str, *, quoted: str | None = None) -> None:
        self.without_quote = message
        if quoted is not None:
            text = repr(quoted)
            message = f"{message} {text if len(text) <= 60 else text[:57] + '...'}"
        super().__init__(message)


@dataclass(frozen=True, eq=False)
class Dem:
    """A height grid: ``heights[iy, ix]`` in metres, row 0 southernmost, square cells.

    ``origin`` is the south-west corner ``(x0, y0)`` of cell ``(0, 0)``.
    """

    heights: FloatArray
    cellsize: float
    origin: tuple[float, float]

    @property
    def shape(self) -> tuple[int, int]:
        """``(ny, nx)``: rows (south to north) and columns (west to east)."""
        return (int(self.heights.shape[0]), int(self.heights.shape[1]))

    @property
    def cell_count(self) -> int:
        return int(self.heights.size)

    @property
    def extent(self) -> tuple[float, float, float, float]:
        """``(x_min, y_min, x_max, y_max)`` of the grid's footprint."""
        ny, nx = self.shape
        x0, y0 = self.origin
        return (x0, y0, x0 + nx * self.cellsize, y0 + ny * self.cellsize)


def dem_from_array(
    heights: ArrayLike,
    cellsize: float,
    origin: tuple[float, float] = (0.0, 0.0),
    *,
    row_order: RowOrder = "south_to_north",
) -> Dem:
    """A :class:`Dem` from a 2-D array of heights (``row_order`` says which row is first)."""
    try:
        arr = np.array(heights, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise TerrainError(f"terrain heights: not a numeric grid ({exc})") from None
    if arr.ndim != 2 or arr.shape[0] < 1 or arr.shape[1] < 1:
        raise TerrainError(f"terrain heights: must be a non-empty 2-D grid, got shape {arr.shape}")
    if row_order == "north_to_south":
        arr = arr[::-1]
    elif row_order != "south_to_north":
        raise TerrainError(f"terrain row_order: must be 'south_to_north' or 'north_to_south', "
                           f"got {row_order!r}")
    bad = ~np.isfinite(arr)
    if np.any(bad):
        iy, ix = (int(v) for v in np.argwhere(bad)[0])
        raise TerrainError(f"terrain heights: {int(bad.sum())} values are NaN or infinite, "
                           f"first at row {iy}, column {ix} (south-first)")
    c = _finite_float(cellsize, "terrain cellsize")
    if c <= 0.0:
        raise TerrainError(f"terrain cellsize: must be > 0, got {c:g}")
    if len(origin) != 2:
        raise TerrainError(f"terrain origin: must be (x, y), got {origin!r}")
    ox = _finite_float(origin[0], "terrain origin[0]")
    oy = _finite_float(origin[1], "terrain origin[1]")
    arr = np.ascontiguousarray(arr)
    arr.flags.writeable = False
    return Dem(arr, c, (ox, oy))


def _finite_float(value: object, what: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise TerrainError(f"{what}: must be a number, got {value!r}")
    v = float(value)
    if not math.isfinite(v):
        raise TerrainError(f"{what}: must be finite, got {v}")
    return v


_HEADER_KEYS = ("ncols", "nrows", "xllcorner", "xllcenter", "yllcorner", "yllcenter",
                "cellsize", "nodata_value")


def read_esri_ascii(path: str | os.PathLike[str], *, nodata_fill: float | None = None,
                    max_cells: int | None = None, max_bytes: int | None = None) -> Dem:
    """Read an ESRI ASCII grid (``.asc``).

    Header: ``ncols``, ``nrows``, ``xllcorner``/``xllcenter``, ``yllcorner``/
    ``yllcenter``, ``cellsize``, optional ``NODATA_value`` (keys in any case);
    then ``nrows`` lines of ``ncols`` values, the northernmost row first.
    Cells equal to ``NODATA_value`` are an error unless ``nodata_fill`` gives
    the height to use for them. ``max_cells`` caps ``ncols × nrows`` (checked from the
    header, before any row is read); ``max_bytes`` caps the file's size, and the file
    must then be a regular file (not a device or a pipe).
    """
    name = os.fspath(path)
    try:
        with open(name, encoding="ascii") as f:
            if max_bytes is not None:
                if not stat.S_ISREG(os.fstat(f.fileno()).st_mode):
                    raise TerrainError(f"{name}: not a regular file")
                text = f.read(max_bytes + 1)
                if len(text) > max_bytes:
                    raise TerrainError(f"{name}: DEM file larger than {max_bytes} bytes")
            else:
                text = f.read()
    except FileNotFoundError:
        raise TerrainError(f"{name}: DEM file not found") from None
    except UnicodeDecodeError:
        raise TerrainError(f"{name}: not an ESRI ASCII grid (non-ASCII bytes)") from None
    except OSError as exc:
        raise TerrainError(f"{name}: cannot read DEM file ({exc.strerror})") from None
    return parse_esri_ascii(text, source=name, nodata_fill=nodata_fill, max_cells=max_cells)


def parse_esri_ascii(text: str, *, source: str = "<grid>", nodata_fill: float | None = None,
                     max_cells: int | None = None) -> Dem:
    """Parse the text of an ESRI ASCII grid; see :func:`read_esri_ascii`."""
    lines = text.splitlines()
    header: dict[str, str] = {}
    n_header = 0
    for lineno, raw in enumerate(lines, start=1):
        parts = raw.split()
        if not parts:
            n_header = lineno
            continue
        key = parts[0].lower()
        if key[0].isdigit() or key[0] in "+-.":
            break
        if key not in _HEADER_KEYS:
            raise TerrainError(f"{source}:{lineno}: unknown header key", quoted=parts[0])
        if len(parts) != 2:
            raise TerrainError(f"{source}:{lineno}: header line must be 'key value', got",
                               quoted=raw)
        if key in header:
            raise TerrainError(f"{source}:{lineno}: duplicate header key", quoted=parts[0])
        header[key] = parts[1]
        n_header = lineno

    def number(key: str) -> float:
        try:
            v = float(header[key])
        except ValueError:
            raise TerrainError(f"{source}: header {key}: not a number:",
                               quoted=header[key]) from None
        if not math.isfinite(v):
            raise TerrainError(f"{source}: header {key}: must be finite, got",
                               quoted=header[key])
        return v

    def count(key: str) -> int:
        if key not in header:
            raise TerrainError(f"{source}: header is missing {key}")
        v = number(key)
        if v != int(v) or v < 1:
            raise TerrainError(f"{source}: header {key}: must be a positive integer, "
                               "got", quoted=header[key])
        return int(v)

    ncols = count("ncols")
    nrows = count("nrows")
    if max_cells is not None and ncols * nrows > max_cells:
        raise TerrainError(f"{source}: {ncols} × {nrows} cells, at most {max_cells} allowed")
    if "cellsize" not in header:
        raise TerrainError(f"{source}: header is missing cellsize")
    cellsize = number("cellsize")
    if cellsize <= 0.0:
        raise TerrainError(f"{source}: header cellsize: must be > 0, got",
                           quoted=header["cellsize"])
    corner = []
    for axis in ("x", "y"):
        has_corner = f"{axis}llcorner" in header
        has_center = f"{axis}llcenter" in header
        if has_corner == has_center:
            raise TerrainError(f"{source}: header needs exactly one of {axis}llcorner and "
                               f"{axis}llcenter")
        corner.append(number(f"{axis}llcorner") if has_corner
                      else number(f"{axis}llcenter") - 0.5 * cellsize)
    nodata = number("nodata_value") if "nodata_value" in header else None

    rows: list[list[float]] = []
    for lineno in range(n_header + 1, len(lines) + 1):
        raw = lines[lineno - 1]
        parts = raw.split()
        if not parts:
            continue
        if len(rows) == nrows:
            raise TerrainError(f"{source}:{lineno}: more than nrows = {nrows} data rows")
        if len(parts) != ncols:
            raise TerrainError(f"{source}:{lineno}: data row {len(rows) + 1} has {len(parts)} "
                               f"values, expected ncols = {ncols}")
        try:
            rows.append([float(p) for p in parts])
        except ValueError:
            word = next(p for p in parts if not _is_float(p))
            raise TerrainError(f"{source}:{lineno}: not a number:", quoted=word) from None
    if len(rows) != nrows:
        raise TerrainError(f"{source}: expected nrows = {nrows} data rows, got {len(rows)}")
    grid = np.array(rows, dtype=np.float64)[::-1]  # file is north-first
    if nodata is not None:
        missing = grid == nodata
        if np.any(missing):
            if nodata_fill is None:
                iy, ix = (int(v) for v in np.argwhere(missing[::-1])[0])
                raise TerrainError(f"{source}: {int(missing.sum())} cells are NODATA "
                                   f"({header['nodata_value']}), first at data row {iy + 1}, "
                                   f"column {ix + 1}; give nodata_fill to replace them")
            grid = np.where(missing, float(nodata_fill), grid)
    bad = ~np.isfinite(grid)
    if np.any(bad):
        iy, ix = (int(v) for v in np.argwhere(bad[::-1])[0])
        raise TerrainError(f"{source}: {int(bad.sum())} values are NaN or infinite, first at "
                           f"data row {iy + 1}, column {ix + 1}")
    return dem_from_array(grid, cellsize, (corner[0], corner[1]))


def _is_float(s: str) -> bool:
    try:
        float(s)
    except ValueError:
        return False
    return True


@dataclass(frozen=True, eq=False)
class TerrainModel:
    """Terrain as conservative boxes plus the floor bound ``z >= floor_z``.

    ``cell_tops[iy, ix]`` is the quantised top over each cell (``floor_z`` where
    the cell needs no box): the lowest altitude the planner may fly there.
    """

    dem: Dem
    clearance: float
    height_step: float
    method: MergeMethod
    floor_z: float
    base_z: float
    cell_tops: FloatArray
    boxes: tuple[Polytope, ...]

    @property
    def cell_count(self) -> int:
        return self.dem.cell_count

    @property
    def box_count(self) -> int:
        return len(self.boxes)

    @property
    def extent(self) -> tuple[float, float, float, float]:
        """``(x_min, y_min, x_max, y_max)`` of the grid."""
        return self.dem.extent

    def contains_xy(self, x: float, y: float) -> bool:
        """True when ``(x, y)`` lies over the grid (boundary included)."""
        x0, y0, x1, y1 = self.extent
        return bool(x0 <= x <= x1 and y0 <= y <= y1)

    def height_at(self, x: float, y: float) -> float:
        """Ground height at ``(x, y)``: the cell's height, the highest cell where cells meet.

        Raises :class:`TerrainError` outside the grid.
        """
        return float(self._max_over_cells(self.dem.heights, x, y))

    def top_at(self, x: float, y: float) -> float:
        """Lowest altitude allowed at ``(x, y)``: the box top (or the floor), highest where cells
        meet; ``floor_z`` outside the grid."""
        if not self.contains_xy(x, y):
            return self.floor_z
        return float(self._max_over_cells(self.cell_tops, x, y))

    def _max_over_cells(self, grid: FloatArray, x: float, y: float) -> float:
        if not (math.isfinite(x) and math.isfinite(y)) or not self.contains_xy(x, y):
            x0, y0, x1, y1 = self.extent
            raise TerrainError(f"point ({x:g}, {y:g}) is outside the terrain grid "
                               f"[{x0:g}, {x1:g}] x [{y0:g}, {y1:g}]")
        ny, nx = self.dem.shape
        c = self.dem.cellsize
        ix = _cells_touching((x - self.dem.origin[0]) / c, nx)
        iy = _cells_touching((y - self.dem.origin[1]) / c, ny)
        return float(np.max(grid[np.ix_(iy, ix)]))


def _cells_touching(u: float, n: int) -> list[int]:
    """Indices of the cells whose closed interval ``[i, i + 1]`` contains ``u``."""
    i = math.floor(u)
    cells = [i] if u != i else [i - 1, i]
    return [k for k in cells if 0 <= k < n]


def build_terrain(
    dem: Dem,
    *,
    clearance: float,
    height_step: float,
    method: MergeMethod = "greedy",
    id_prefix: str = "terrain",
    max_boxes: int | None = None,
) -> TerrainModel:
    """Conservative boxes for ``dem`` (formulation.md §1).

    ``clearance`` (m, >= 0) is added to every height; tops are rounded up to
    ``floor_z + k height_step`` (``height_step`` > 0, or 0 to merge only equal
    tops). ``method``: ``"greedy"`` rectangle merging of equal-top cells (each
    cell in exactly one box, from ``base_z`` to its top), ``"quadtree"``
    (uniform quadtree blocks) or ``"layered"`` (stacked slabs, one per step,
    each over the rectangles of the region at least that high). Boxes are
    named ``{id_prefix}-0``, ``{id_prefix}-1``, ... More than ``max_boxes`` (when
    given) is an error, raised before any box is built.
    """
    clearance = _finite_float(clearance, "terrain clearance")
    height_step = _finite_float(height_step, "terrain height_step")
    if clearance < 0.0:
        raise TerrainError(f"terrain clearance: must be >= 0, got {clearance:g}")
    if height_step < 0.0:
        raise TerrainError(f"terrain height_step: must be >= 0, got {height_step:g}")
    if method not in ("greedy", "quadtree", "layered"):
        raise TerrainError(f"terrain method: must be 'greedy', 'quadtree' or 'layered', "
                           f"got {method!r}")
    heights = dem.heights
    ground_min = float(np.min(heights))
    floor_z = ground_min + clearance
    base_z = ground_min - BASE_DEPTH
    true_tops = heights + clearance
    levels, tops_of_level = _quantise(true_tops, floor_z, height_step)
    cell_tops = tops_of_level[levels]
    cell_tops.flags.writeable = False

    if method == "layered":
        rects = _layered_rectangles(levels)
    else:
        merge = _greedy_rectangles if method == "greedy" else _quadtree_rectangles
        rects = [(iy0, ix0, iy1, ix1, 0, lev) for iy0, ix0, iy1, ix1, lev in merge(levels)]
    if max_boxes is not None and len(rects) > max_boxes:
        raise TerrainError(f"terrain: {len(rects)} boxes after merging, at most {max_boxes} "
                           f"allowed (a smoother or coarser grid, or a larger height_step)")
    c = dem.cellsize
    x0, y0 = dem.origin
    boxes = []
    for k, (iy0, ix0, iy1, ix1, lev_lo, lev_hi) in enumerate(rects):
        z_lo = base_z if lev_lo == 0 else float(tops_of_level[lev_lo])
        lo = (x0 + ix0 * c, y0 + iy0 * c, z_lo)
        hi = (x0 + ix1 * c, y0 + iy1 * c, float(tops_of_level[lev_hi]))
        boxes.append(replace(box(lo, hi, id=f"{id_prefix}-{k}"), ground=True))
    return TerrainModel(dem, clearance, height_step, method, floor_z, base_z, cell_tops,
                        tuple(boxes))


def _quantise(
    true_tops: FloatArray, floor_z: float, step: float
) -> tuple[NDArray[np.int64], FloatArray]:
    """Integer levels per cell (0 = no box) and the top of each level, rounded *up*."""
    if step == 0.0:
        above = true_tops > floor_z
        values = np.unique(true_tops[above])
        levels = np.where(above, np.searchsorted(values, true_tops) + 1, 0)
        return levels.astype(np.int64), np.concatenate([[floor_z], values])
    k = np.ceil((true_tops - floor_z) / step)
    k = np.maximum(k, 0.0)
    # Guard against rounding: the quantised top must never be below the true top.
    k = np.where(floor_z + k * step < true_tops, k + 1.0, k)
    levels = k.astype(np.int64)
    tops = floor_z + step * np.arange(int(levels.max()) + 1, dtype=np.float64)
    return levels, tops


def _greedy_rectangles(levels: NDArray[np.int64]) -> list[tuple[int, int, int, int, int]]:
    """Greedy merge of equal non-zero levels, trying rows-first and columns-first, fewer wins.

    Returns ``(iy0, ix0, iy1, ix1, level)`` with exclusive upper indices.
    """
    by_rows = _greedy_scan(levels)
    by_cols = [(b0, a0, b1, a1, lev) for a0, b0, a1, b1, lev in _greedy_scan(levels.T)]
    return by_rows if len(by_rows) <= len(by_cols) else by_cols


def _greedy_scan(levels: NDArray[np.int64]) -> list[tuple[int, int, int, int, int]]:
    ny, nx = levels.shape
    grid = levels.tolist()
    used = [[lev == 0 for lev in row] for row in grid]
    rects = []
    for iy in range(ny):
        row_used = used[iy]
        row = grid[iy]
        for ix in range(nx):
            if row_used[ix]:
                continue
            lev = row[ix]
            ix1 = ix + 1
            while ix1 < nx and not row_used[ix1] and row[ix1] == lev:
                ix1 += 1
            iy1 = iy + 1
            while iy1 < ny and all(not used[iy1][j] and grid[iy1][j] == lev
                                   for j in range(ix, ix1)):
                iy1 += 1
            for jy in range(iy, iy1):
                used[jy][ix:ix1] = [True] * (ix1 - ix)
            rects.append((iy, ix, iy1, ix1, lev))
    return rects


def _quadtree_rectangles(levels: NDArray[np.int64]) -> list[tuple[int, int, int, int, int]]:
    """Blocks of a quadtree over the grid that are uniform in level (level 0 dropped)."""
    rects: list[tuple[int, int, int, int, int]] = []
    ny, nx = levels.shape

    def visit(iy0: int, ix0: int, iy1: int, ix1: int) -> None:
        block = levels[iy0:iy1, ix0:ix1]
        lev = int(block.flat[0])
        if np.all(block == lev):
            if lev != 0:
                rects.append((iy0, ix0, iy1, ix1, lev))
            return
        my = (iy0 + iy1 + 1) // 2 if iy1 - iy0 > 1 else iy1
        mx = (ix0 + ix1 + 1) // 2 if ix1 - ix0 > 1 else ix1
        for a0, a1 in ((iy0, my), (my, iy1)):
            for b0, b1 in ((ix0, mx), (mx, ix1)):
                if a1 > a0 and b1 > b0:
                    visit(a0, b0, a1, b1)

    visit(0, 0, ny, nx)
    return rects


def _layered_rectangles(levels: NDArray[np.int64]) -> list[tuple[int, int, int, int, int, int]]:
    """Slabs: for each level k the rectangles of ``{level >= k}``, from level k-1 to k.

    A rectangle repeated on consecutive levels becomes one taller slab.
    Returns ``(iy0, ix0, iy1, ix1, level_lo, level_hi)``.
    """
    open_slabs: dict[tuple[int, int, int, int], int] = {}
    done: list[tuple[int, int, int, int, int, int]] = []
    for k in range(1, int(levels.max()) + 1):
        region = (levels >= k).astype(np.int64)
        current = {r[:4] for r in _greedy_rectangles(region)}
        for rect, start in list(open_slabs.items()):
            if rect not in current:
                done.append((*rect, start, k - 1))
                del open_slabs[rect]
        for rect in sorted(current):
            open_slabs.setdefault(rect, k - 1)
    top = int(levels.max())
    done.extend((*rect, start, top) for rect, start in open_slabs.items())
    done.sort(key=lambda r: (r[4], r[0], r[1]))
    return done
