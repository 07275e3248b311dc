"""The keep-in area as linear constraints on every sample position (issue #13).

A keep-in is a convex polygon ``A (x, y) <= b`` (a vertical prism in 3D), already shrunk
by the safety margin. Each sample ``p_k``, k = 1..N, of a plan must satisfy it; because
the area is convex, the straight segment between two samples inside it is inside too,
so no inter-sample binaries are needed (unlike obstacles, formulation.md §1).

A vehicle that starts a step outside (a gust) is not made infeasible: the step MILP gets
one slack column ``σ >= 0``, ``A p_k - σ <= b``, at the recovery weight (like the floor's
recovery), and the corridor QP allows no more than the present violation.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from planner.geometry import EPS, Polytope
from planner.horizon.sparse import INF, SparseBuilder

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]


class KeepInError(ValueError):
    """A keep-in that is not finite rows of two numbers."""


@dataclass(frozen=True, eq=False)
class KeepIn:
    """``A (x, y) <= b`` with unit-norm rows: where every sample must stay."""

    A: FloatArray
    """(m, 2) outward unit normals."""
    b: FloatArray
    """(m,) [m]."""

    def __post_init__(self) -> None:
        A = np.array(self.A, dtype=np.float64)
        b = np.array(self.b, dtype=np.float64)
        if A.ndim != 2 or A.shape[1] != 2 or b.shape != (A.shape[0],) or A.shape[0] < 3:
            raise KeepInError(f"keep_in: A must be (m >= 3, 2) and b (m,), got {A.shape} "
                              f"and {b.shape}")
        if not (np.all(np.isfinite(A)) and np.all(np.isfinite(b))):
            raise KeepInError("keep_in: A and b must be finite")
        norms = np.linalg.norm(A, axis=1)
        if np.any(norms <= 1e-12):
            raise KeepInError("keep_in: A has a zero row")
        object.__setattr__(self, "A", A / norms[:, None])
        object.__setattr__(self, "b", b / norms)

    @classmethod
    def of(cls, area: Polytope) -> KeepIn:
        """From a scenario's (already shrunk) 2D keep-in polytope."""
        return cls(area.A, area.b)

    def rows(self, dim: int) -> FloatArray:
        """``A`` padded with a zero z column in 3D: (m, dim)."""
        return self.A if dim == 2 else np.column_stack([self.A, np.zeros(self.A.shape[0])])

    def violation(self, p: NDArray[Any]) -> float:
        """``max_f (A_f p - b_f)`` over the horizontal part of ``p``: <= 0 inside."""
        return float(np.max(self.A @ np.asarray(p, dtype=np.float64)[:2] - self.b))

    def violations(self, points: NDArray[Any]) -> FloatArray:
        """:meth:`violation` of each row of an (n, d) array."""
        pts = np.asarray(points, dtype=np.float64)[:, :2]
        return np.asarray(np.max(pts @ self.A.T - self.b, axis=1), dtype=np.float64)

    def to_dict(self) -> dict[str, Any]:
        return {"A": [[float(x) for x in r] for r in self.A], "b": [float(x) for x in self.b]}

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> KeepIn:
        return cls(np.array(d["A"], dtype=np.float64), np.array(d["b"], dtype=np.float64))


def needed_faces(keep_in: KeepIn, lo: FloatArray, hi: FloatArray) -> NDArray[np.bool_]:
    """(K, m): face f can be crossed somewhere in box k (``max_{p in box} A_f p > b_f``)."""
    A = keep_in.A
    top = np.maximum(A, 0.0) @ hi[:, :2].T + np.minimum(A, 0.0) @ lo[:, :2].T  # (m, K)
    return np.asarray((top > keep_in.b[:, None] - EPS).T)


def add_keep_in_rows(B: SparseBuilder, P: IntArray, p0: FloatArray, lo: FloatArray,
                     hi: FloatArray, keep_in: KeepIn, recovery_weight: float,
                     prune: bool = True) -> IntArray:
    """Rows ``A_f p_k <= b_f`` for samples k = 1..N (``P[k]`` its columns, ``lo``/``hi``
    the (N+1, d) reachable boxes); faces no point of a box can cross are left out when
    ``prune``. Returns the recovery slack's column (empty when ``p0`` is inside)."""
    n = P.shape[0] - 1
    need = needed_faces(keep_in, lo[1:], hi[1:]) if prune \
        else np.ones((n, keep_in.A.shape[0]), dtype=bool)
    ks, fs = np.nonzero(need)
    if ks.size == 0:
        return np.zeros(0, dtype=np.int64)
    recovering = keep_in.violation(p0) > EPS
    sigma = B.add_cols(1, 0.0, INF, cost=recovery_weight) if recovering \
        else np.zeros(0, dtype=np.int64)
    cols = np.column_stack([P[ks + 1, 0], P[ks + 1, 1]])
    vals = keep_in.A[fs]
    if recovering:
        cols = np.column_stack([cols, np.full(ks.size, sigma[0])])
        vals = np.column_stack([vals, -np.ones(ks.size)])
    B.add_rows(cols, vals, -INF, keep_in.b[fs])
    return sigma


def corridor_rows(keep_in: KeepIn, p0: FloatArray, base_p: FloatArray, mp: FloatArray,
                  n: int, d: int, nx: int) -> tuple[FloatArray, FloatArray]:
    """The corridor QP's rows ``A_f p_k <= b_f``, ``p_k = base_p[k] + mp[k] a`` (k = 1..N,
    condensed over the accelerations, the first ``n d`` of ``nx`` variables): (rows, hi).
    From outside, the bound is the present violation (no worse than now)."""
    Ad = keep_in.rows(d)
    m = Ad.shape[0]
    slack = max(0.0, keep_in.violation(p0))
    rows = np.zeros((n * m, nx))
    hi = np.zeros(n * m)
    for k in range(n):
        sl = slice(k * d, (k + 1) * d)
        rows[k * m:(k + 1) * m, :n * d] = Ad @ mp[sl]
        hi[k * m:(k + 1) * m] = keep_in.b + slack - Ad @ base_p[sl]
    return rows, hi


__all__ = ["KeepIn", "KeepInError", "add_keep_in_rows", "corridor_rows", "needed_faces"]
