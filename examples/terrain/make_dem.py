"""Generate ``hills.asc``: the rolling-hills DEM of the terrain-3d example.

Deterministic (fixed seed): running it again rewrites the same file byte for
byte. 120 columns x 100 rows of 10 m cells (1.2 km east x 1 km north), a flat
plain at 0 m with smooth hills up to 60 m, written as an ESRI ASCII grid
(rows from north to south, heights to 0.1 m).

    python examples/terrain/make_dem.py [OUT.asc]
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

SEED = 20240611
NCOLS, NROWS, CELLSIZE = 120, 100, 10.0
PEAK_M = 60.0
N_HILLS = 7


def hills() -> np.ndarray:
    """Heights ``[iy, ix]``, row 0 southernmost: Gaussian hills on a plain, clipped at 0."""
    rng = np.random.default_rng(SEED)
    x = (np.arange(NCOLS) + 0.5) * CELLSIZE
    y = (np.arange(NROWS) + 0.5) * CELLSIZE
    xx, yy = np.meshgrid(x, y)
    z = np.zeros_like(xx)
    for _ in range(N_HILLS):
        cx = rng.uniform(0.1, 0.9) * NCOLS * CELLSIZE
        cy = rng.uniform(0.1, 0.9) * NROWS * CELLSIZE
        sx, sy = rng.uniform(60.0, 140.0, size=2)
        theta = rng.uniform(0.0, np.pi)
        u = np.cos(theta) * (xx - cx) + np.sin(theta) * (yy - cy)
        v = -np.sin(theta) * (xx - cx) + np.cos(theta) * (yy - cy)
        z += rng.uniform(0.4, 1.0) * np.exp(-0.5 * ((u / sx) ** 2 + (v / sy) ** 2))
    z = np.clip(z - 0.12, 0.0, None)
    return np.round(z * (PEAK_M / z.max()), 1)


def write_esri_ascii(path: Path, heights: np.ndarray) -> None:
    rows = [" ".join(f"{h:.1f}" for h in row) for row in heights[::-1]]  # north first
    header = [f"ncols {NCOLS}", f"nrows {NROWS}", "xllcorner 0.0", "yllcorner 0.0",
              f"cellsize {CELLSIZE:g}", "NODATA_value -9999"]
    path.write_text("\n".join(header + rows) + "\n", encoding="ascii")


def main() -> None:
    out = Path(sys.argv[1]) if len(sys.argv) > 1 else Path(__file__).with_name("hills.asc")
    write_esri_ascii(out, hills())
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
