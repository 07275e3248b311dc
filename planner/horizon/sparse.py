"""A small column/row accumulator for building sparse MILPs block by block.

Blocks of rows are added as dense ``(R, m)`` arrays of column indices and
values (``-1`` marks an unused slot), so each constraint family is one numpy
call instead of a Python loop per row. :meth:`SparseBuilder.matrix` assembles
the CSC matrix once at the end.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import scipy.sparse as sp
from numpy.typing import ArrayLike, NDArray

from planner.highs import Assembled as Assembled  # the MILP form HiGHS takes

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

INF = float("inf")


def full(shape: tuple[int, ...], value: ArrayLike, dtype: type = np.float64) -> NDArray[Any]:
    """A new array of ``shape`` filled by broadcasting ``value`` (much cheaper than
    ``np.broadcast_to(...).copy()`` for the small arrays built here)."""
    out: NDArray[Any] = np.empty(shape, dtype=dtype)
    out[...] = value
    return out


class SparseBuilder:
    """Columns and row blocks of one MILP."""

    def __init__(self) -> None:
        self._lo: list[FloatArray] = []
        self._hi: list[FloatArray] = []
        self._cost: list[FloatArray] = []
        self._int: list[NDArray[np.bool_]] = []
        self.n_cols = 0
        self._r_rows: list[IntArray] = []
        self._r_cols: list[IntArray] = []
        self._r_vals: list[FloatArray] = []
        self._r_lo: list[FloatArray] = []
        self._r_hi: list[FloatArray] = []
        self.n_rows = 0
        self.offset = 0.0

    def add_cols(self, count: int, lo: ArrayLike, hi: ArrayLike, cost: ArrayLike = 0.0,
                 integer: bool = False) -> IntArray:
        """``count`` new columns; returns their indices."""
        idx = np.arange(self.n_cols, self.n_cols + count, dtype=np.int64)
        self._lo.append(full((count,), lo))
        self._hi.append(full((count,), hi))
        self._cost.append(full((count,), cost))
        self._int.append(np.full(count, integer, dtype=bool))
        self.n_cols += count
        return idx

    def add_cost(self, cols: IntArray, cost: ArrayLike) -> None:
        """Add to the objective coefficients of existing columns."""
        all_cost = np.concatenate(self._cost) if len(self._cost) > 1 else self._cost[0]
        np.add.at(all_cost, np.asarray(cols, dtype=np.int64), np.asarray(cost, dtype=float))
        self._cost = [all_cost]

    def add_rows(self, cols: ArrayLike, vals: ArrayLike, lo: ArrayLike, hi: ArrayLike
                 ) -> IntArray:
        """Rows ``lo <= sum_j vals[r, j] x[cols[r, j]] <= hi``; ``cols < 0`` are unused."""
        c = np.atleast_2d(np.asarray(cols, dtype=np.int64))
        v = full(c.shape, vals)
        n = c.shape[0]
        if n == 0:
            return np.zeros(0, dtype=np.int64)
        ids = np.arange(self.n_rows, self.n_rows + n, dtype=np.int64)
        mask = (c >= 0) & (v != 0.0)
        self._r_rows.append(np.nonzero(mask)[0] + self.n_rows)
        self._r_cols.append(c[mask])
        self._r_vals.append(v[mask])
        self._r_lo.append(full((n,), lo))
        self._r_hi.append(full((n,), hi))
        self.n_rows += n
        return ids

    def assemble(self) -> Assembled:
        def cat(xs: list[NDArray[Any]], dtype: type) -> NDArray[Any]:
            return np.concatenate(xs).astype(dtype) if xs else np.zeros(0, dtype=dtype)

        rows = cat(self._r_rows, np.int64)
        cols = cat(self._r_cols, np.int64)
        vals = cat(self._r_vals, np.float64)
        mat = sp.csc_matrix((vals, (rows, cols)), shape=(self.n_rows, self.n_cols))
        mat.sum_duplicates()
        mat.sort_indices()
        return Assembled(
            cost=cat(self._cost, np.float64), col_lo=cat(self._lo, np.float64),
            col_hi=cat(self._hi, np.float64), integer=cat(self._int, np.bool_),
            offset=float(self.offset), matrix=mat, row_lo=cat(self._r_lo, np.float64),
            row_hi=cat(self._r_hi, np.float64),
        )
