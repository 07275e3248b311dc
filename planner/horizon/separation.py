"""Separation rows of the step MILP: obstacles, line-of-sight pieces and other UAVs.

formulation.md §1: a point is outside a polytope when it is beyond at least one face,
``A_f p >= b_f + r - M_f (1 - β_f)``, ``Σ_f β_f >= 1``; inter-sample avoidance uses the
same ``β`` for both ends of a segment; ``M_f`` is tight over the end's search box.

The rows are built for *slots*: the ``N`` trajectory segments ``p_k -> p_{k+1}`` and
the ``N_test`` pieces of the terminal line of sight ``p_N -> x_opt`` (eqs. 17-18).
Each item (obstacle, or other UAV's box along one of its segments) a slot meets is a
*pair*; its faces come in a :class:`FaceBatch`; :func:`separation` prunes and adds
the binaries and rows of every batch at once and returns a :class:`SepTable`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import lru_cache

import numpy as np
from numpy.typing import NDArray

from planner.geometry import EPS
from planner.horizon.prune import boxes_overlap, expand_faces, inside_depth, silhouette_planes
from planner.horizon.reach import ReachBoxes, box_max_dot, box_min_dot
from planner.horizon.sparse import INF, SparseBuilder
from planner.horizon.types import ObstacleSet, OtherPlan

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]
BoolArray = NDArray[np.bool_]

KIND_TRAJ = 0
KIND_LOS = 1
KIND_UAV = 2


def _ints() -> IntArray:
    return np.zeros(0, dtype=np.int64)


@dataclass
class SepTable:
    """All separation constraints of a model, flattened.

    Pairs are (segment or piece, item); faces are the usable faces of each pair.
    """

    kind: IntArray = field(default_factory=_ints)
    slot: IntArray = field(default_factory=_ints)
    item: IntArray = field(default_factory=_ints)
    sigma: IntArray = field(default_factory=_ints)
    f_pair: IntArray = field(default_factory=_ints)
    f_local: IntArray = field(default_factory=_ints)
    f_col: IntArray = field(default_factory=_ints)
    """β column of the face, -1 for the only usable face of its pair (no binary)."""
    f_a: FloatArray = field(default_factory=lambda: np.zeros((0, 2)))
    f_b0: FloatArray = field(default_factory=lambda: np.zeros(0))
    f_b1: FloatArray = field(default_factory=lambda: np.zeros(0))

    @property
    def n_pairs(self) -> int:
        return int(self.kind.shape[0])


@dataclass(frozen=True)
class SlotBoxes:
    """Search boxes of both ends of every slot: ``N`` segments, then the line's pieces."""

    lo0: FloatArray
    hi0: FloatArray
    lo1: FloatArray
    hi1: FloatArray
    kind: IntArray
    """KIND_TRAJ or KIND_LOS per slot."""
    index: IntArray
    """Segment ``k`` or piece ``m`` of each slot."""
    s_grid: FloatArray
    """Fractions ``m / N_test`` of the line's test points, ``m = 0..N_test``."""

    @classmethod
    def of_plan(cls, reach: ReachBoxes, n: int, n_test: int, x_lo: FloatArray,
                x_hi: FloatArray) -> SlotBoxes:
        """Segments over ``reach``; pieces of the line from ``p_N``'s box to ``[x_lo, x_hi]``."""
        s = np.arange(n_test + 1) / n_test
        e_lo = (1.0 - s)[:, None] * reach.p_lo[n] + s[:, None] * x_lo
        e_hi = (1.0 - s)[:, None] * reach.p_hi[n] + s[:, None] * x_hi
        return cls(
            lo0=np.vstack([reach.p_lo[:n], e_lo[:n_test]]),
            hi0=np.vstack([reach.p_hi[:n], e_hi[:n_test]]),
            lo1=np.vstack([reach.p_lo[1:], e_lo[1:]]),
            hi1=np.vstack([reach.p_hi[1:], e_hi[1:]]),
            kind=np.concatenate([np.full(n, KIND_TRAJ), np.full(n_test, KIND_LOS)]),
            index=np.concatenate([np.arange(n), np.arange(n_test)]),
            s_grid=s,
        )

    @classmethod
    def of_segments(cls, reach: ReachBoxes, n: int) -> SlotBoxes:
        """The ``N`` trajectory segments only (no line of sight)."""
        return cls(lo0=reach.p_lo[:n], hi0=reach.p_hi[:n], lo1=reach.p_lo[1:],
                   hi1=reach.p_hi[1:], kind=np.full(n, KIND_TRAJ), index=np.arange(n),
                   s_grid=np.zeros(2))


@dataclass(frozen=True)
class FaceBatch:
    """Pairs (slot, item) and their candidate faces ``a . p >= b`` at each end."""

    kind: IntArray
    slot: IntArray
    """Segment or piece index of each pair."""
    sslot: IntArray
    """Row of :class:`SlotBoxes` of each pair."""
    item: IntArray
    """Obstacle index, or other UAV's index."""
    rec: BoolArray
    """Pairs the vehicle is already inside of at ``p_0`` (recovery slack)."""
    owner: IntArray
    """Pair of each face: within this batch, or across all batches (``extends``)."""
    local: IntArray
    """Face number within its item (what the binaries record)."""
    a: FloatArray
    b0: FloatArray
    b1: FloatArray
    extends: bool = False
    """Extra faces for pairs listed by earlier batches (``owner`` indexes them globally)."""


@dataclass(frozen=True)
class SepColumns:
    """The model's columns the separation rows use: ``p_k`` (row 0 = -1, data ``p0``)
    and ``x_opt`` (all -1 when there is no line of sight)."""

    P: IntArray
    X: IntArray
    p0: FloatArray


@lru_cache(maxsize=4)
def box_faces(d: int) -> FloatArray:
    """The ``2d`` outward normals ``[I; -I]`` of an axis-aligned box (read-only)."""
    eye = np.vstack([np.eye(d), -np.eye(d)])
    eye.setflags(write=False)
    return eye


def box_offsets(q: FloatArray, half: float) -> FloatArray:
    """``(len(q), 2d)``: ``b`` of the faces of ``box_faces(d)`` around each row of ``q``
    enlarged by ``half`` (the separation box ``|p - q|_∞ >= half``)."""
    out: FloatArray = np.einsum("ij,kj->ki", box_faces(q.shape[1]), q) + half
    return out


def obstacle_batch(obs: ObstacleSet, p0: FloatArray, boxes: SlotBoxes, prune: bool,
                   los_obstacle: BoolArray, skip: BoolArray | None = None) -> FaceBatch:
    """(slot, obstacle) pairs whose slot box meets the obstacle's box, with their faces.

    Line-of-sight slots only pair with the obstacles of ``los_obstacle``; ``skip``
    ``(slots, obstacles)`` leaves out pairs kept clear otherwise (terrain floors).
    """
    if prune:
        hit = boxes_overlap(np.minimum(boxes.lo0, boxes.lo1), np.maximum(boxes.hi0, boxes.hi1),
                            obs.lo, obs.hi)
    else:
        hit = np.ones((boxes.lo0.shape[0], len(obs)), dtype=bool)
    hit &= (boxes.kind != KIND_LOS)[:, None] | los_obstacle[None, :]
    if skip is not None:
        hit &= ~skip
    rec_obs = inside_depth(obs, p0) > EPS
    ps, po = np.nonzero(hit)
    owner, face, local = expand_faces(obs, po)
    return FaceBatch(
        kind=boxes.kind[ps], slot=boxes.index[ps], sslot=ps, item=po,
        rec=rec_obs[po] & (boxes.kind[ps] == KIND_TRAJ), owner=owner, local=local,
        a=obs.A[face], b0=obs.b[face], b1=obs.b[face],
    )


def first_segment_silhouettes(obs: ObstacleSet, p0: FloatArray, batch: FaceBatch
                              ) -> FaceBatch | None:
    """Extra faces for segment 0: the planes through ``p0`` tangent to each obstacle.

    They share the pair of the obstacle's own faces on segment 0 (one Σβ >= 1 over
    both), and make the first segment's test exact (see
    :func:`planner.horizon.prune.silhouette_planes`). Their local index continues
    after the obstacle's faces.
    """
    first = np.flatnonzero((batch.slot == 0) & (batch.kind == KIND_TRAJ) & ~batch.rec)
    if first.size == 0:
        return None
    owner, local, a_l = [], [], []
    for p in first.tolist():
        o = int(batch.item[p])
        a, _ = silhouette_planes(obs.polytopes[o], p0)
        if a.shape[0] == 0:
            continue
        owner.append(np.full(a.shape[0], p))
        local.append(obs.polytopes[o].n_faces + np.arange(a.shape[0]))
        a_l.append(a)
    if not owner:
        return None
    a = np.vstack(a_l)
    b = a @ p0
    e = _ints()
    return FaceBatch(kind=e, slot=e, sslot=e, item=e, rec=np.zeros(0, dtype=bool),
                     owner=np.concatenate(owner), local=np.concatenate(local), a=a, b0=b,
                     b1=b, extends=True)


def uav_batches(others: tuple[OtherPlan, ...] | list[OtherPlan], d_sep: float,
                p0: FloatArray, boxes: SlotBoxes, n: int, prune: bool) -> list[FaceBatch]:
    """One batch per other UAV: ``|p - q|_∞ >= d_sep`` on each of its published segments
    (the faces of :func:`box_faces`, the same binaries at both ends of a segment)."""
    d = p0.shape[0]
    faces = box_faces(d)
    nf = 2 * d
    out: list[FaceBatch] = []
    for j_other, other in enumerate(others):
        q = other.positions
        n_seg = min(n, q.shape[0] - 1)
        if n_seg <= 0:
            continue
        ks = np.arange(n_seg)
        o_lo = np.minimum(q[ks], q[ks + 1]) - d_sep
        o_hi = np.maximum(q[ks], q[ks + 1]) + d_sep
        if prune:
            near = np.all((np.minimum(boxes.lo0[ks], boxes.lo1[ks]) < o_hi - EPS)
                          & (np.maximum(boxes.hi0[ks], boxes.hi1[ks]) > o_lo + EPS), axis=1)
            ks = ks[near]
        if ks.size == 0:
            continue
        rec = bool(np.max(np.abs(p0 - q[0])) < d_sep - EPS)
        b = box_offsets(q[:n_seg + 1], d_sep)
        out.append(FaceBatch(
            kind=np.full(ks.size, KIND_UAV), slot=ks, sslot=ks, item=np.full(ks.size, j_other),
            rec=np.full(ks.size, rec), owner=np.repeat(np.arange(ks.size), nf),
            local=np.tile(np.arange(nf), ks.size), a=np.tile(faces, (ks.size, 1)),
            b0=b[ks].ravel(), b1=b[ks + 1].ravel(),
        ))
    return out


@dataclass(frozen=True)
class _Pairs:
    """The batches concatenated: one pair table and one face table (faces by pair)."""

    kind: IntArray
    slot: IntArray
    sslot: IntArray
    item: IntArray
    rec: BoolArray
    fp: IntArray
    fl: IntArray
    a: FloatArray
    b0: FloatArray
    b1: FloatArray

    @classmethod
    def of(cls, batches: list[FaceBatch]) -> _Pairs:
        f_pair = []
        base = 0
        for bt in batches:
            f_pair.append(bt.owner if bt.extends else bt.owner + base)
            base += bt.kind.shape[0]
        fp = np.concatenate(f_pair)
        order = np.argsort(fp, kind="stable")  # faces grouped by pair (extra faces last)
        return cls(
            kind=np.concatenate([bt.kind for bt in batches]),
            slot=np.concatenate([bt.slot for bt in batches]),
            sslot=np.concatenate([bt.sslot for bt in batches]),
            item=np.concatenate([bt.item for bt in batches]),
            rec=np.concatenate([bt.rec for bt in batches]).astype(bool),
            fp=fp[order], fl=np.concatenate([bt.local for bt in batches])[order],
            a=np.vstack([bt.a for bt in batches])[order],
            b0=np.concatenate([bt.b0 for bt in batches])[order],
            b1=np.concatenate([bt.b1 for bt in batches])[order],
        )


def separation(B: SparseBuilder, batches: list[FaceBatch], boxes: SlotBoxes,
               cols: SepColumns, *, margin: float, prune: bool, recovery_weight: float
               ) -> tuple[SepTable, str]:
    """Add the big-M rows of every (slot, item) pair; formulation.md §1.

    ``margin`` (the numeric margin) is added to every trajectory face; recovery pairs
    get a slack of cost ``recovery_weight``. Returns the table, or an empty table and
    why no plan can exist (an item with no usable face on some slot).
    """
    d = cols.P.shape[1]
    if not batches:
        return SepTable(f_a=np.zeros((0, d))), ""
    pr = _Pairs.of(batches)
    n_pairs = pr.kind.size
    if n_pairs == 0:
        return SepTable(f_a=np.zeros((0, d))), ""
    fp, a, b0, b1 = pr.fp, pr.a, pr.b0, pr.b1
    fs = pr.sslot[fp]
    is_los = pr.kind[fp] == KIND_LOS
    const0 = (~is_los) & (pr.slot[fp] == 0)
    min0 = box_min_dot(a, boxes.lo0[fs], boxes.hi0[fs])
    max0 = box_max_dot(a, boxes.lo0[fs], boxes.hi0[fs])
    min1 = box_min_dot(a, boxes.lo1[fs], boxes.hi1[fs])
    max1 = box_max_dot(a, boxes.lo1[fs], boxes.hi1[fs])
    f_rec = pr.rec[fp]
    # Recovery pairs: the slack makes every face usable (the plan leaves by the cheapest).
    valid = ((max1 >= b1 - EPS) & (max0 >= b0 - EPS)) | f_rec
    pair_rows_start = np.concatenate([[0], np.cumsum(np.bincount(fp, minlength=n_pairs))[:-1]])
    if prune:
        apart = (min0 >= b0) & (min1 >= b1) & ~f_rec
        keep_pair = ~np.logical_or.reduceat(apart, pair_rows_start)
        n_valid = np.add.reduceat(valid.astype(np.int64), pair_rows_start)
        bad = keep_pair & (n_valid == 0)
        if bad.any():
            p = int(np.flatnonzero(bad)[0])
            what = ("the line of sight" if pr.kind[p] == KIND_LOS else "segment")
            return SepTable(), (f"no face of item {int(pr.item[p])} can be used on "
                                f"{what} {int(pr.slot[p])}")
        keep_face = valid & keep_pair[fp]
    else:
        keep_pair = np.ones(n_pairs, dtype=bool)
        keep_face = np.ones(fp.size, dtype=bool)
    # Renumber kept pairs and faces.
    pair_new = -np.ones(n_pairs, dtype=np.int64)
    pair_new[keep_pair] = np.arange(int(keep_pair.sum()))
    kf = np.flatnonzero(keep_face)
    fp_k = pair_new[fp[kf]]
    npk = int(keep_pair.sum())
    counts = np.bincount(fp_k, minlength=npk)
    multi = counts[fp_k] > 1 if prune else np.ones(kf.size, dtype=bool)
    f_col = -np.ones(kf.size, dtype=np.int64)
    f_col[multi] = B.add_cols(int(multi.sum()), 0.0, 1.0, integer=True)
    sigma = -np.ones(npk, dtype=np.int64)
    rec_k = pr.rec[keep_pair]
    if rec_k.any():
        sigma[rec_k] = B.add_cols(int(rec_k.sum()), 0.0, INF, cost=recovery_weight)
    _add_one_face_rows(B, fp_k, f_col, multi, counts, npk)
    faces = _KeptFaces(
        a=a[kf], b=(b0[kf], b1[kf]), mins=(min0[kf], min1[kf]), los=is_los[kf],
        const0=const0[kf], rec=f_rec[kf], slot=pr.slot[fp[kf]], sigma=sigma[fp_k], col=f_col)
    for end in (0, 1):
        _add_end_rows(B, faces, end, boxes, cols, margin, prune)
    table = SepTable(
        kind=pr.kind[keep_pair], slot=pr.slot[keep_pair], item=pr.item[keep_pair],
        sigma=sigma, f_pair=fp_k, f_local=pr.fl[kf], f_col=f_col, f_a=faces.a,
        f_b0=faces.b[0], f_b1=faces.b[1],
    )
    return table, ""


def _add_one_face_rows(B: SparseBuilder, fp_k: IntArray, f_col: IntArray, multi: BoolArray,
                       counts: IntArray, npk: int) -> None:
    """``Σ β >= 1`` for every pair with several usable faces."""
    mp = np.flatnonzero(np.bincount(fp_k[multi], minlength=npk) > 0)
    if not mp.size:
        return
    order = np.argsort(fp_k[multi], kind="stable")
    beta_sorted = f_col[multi][order]
    pair_sorted = fp_k[multi][order]
    width = int(np.max(counts[mp]))
    pos = np.arange(beta_sorted.size) - np.searchsorted(pair_sorted, pair_sorted)
    grid = -np.ones((npk, width), dtype=np.int64)
    grid[pair_sorted, pos] = beta_sorted
    B.add_rows(grid[mp], 1.0, 1.0, INF)


@dataclass(frozen=True)
class _KeptFaces:
    """The usable faces, with what their rows at each end need."""

    a: FloatArray
    b: tuple[FloatArray, FloatArray]
    mins: tuple[FloatArray, FloatArray]
    """Least ``a . p`` over each end's search box."""
    los: BoolArray
    const0: BoolArray
    """Trajectory faces of segment 0, whose first end is the data ``p_0``."""
    rec: BoolArray
    slot: IntArray
    sigma: IntArray
    col: IntArray


def _add_end_rows(B: SparseBuilder, f: _KeptFaces, end: int, boxes: SlotBoxes,
                  cols: SepColumns, margin: float, prune: bool) -> None:
    """``a . p_end >= b + margin - M (1 - β) - σ`` for one end of every kept face."""
    P, X, p0 = cols.P, cols.X, cols.p0
    n = P.shape[0] - 1
    d = P.shape[1]
    # Margin: none on the line of sight (it ends on an obstacle vertex), and at a
    # constant p_0 only the tolerance of the validity test.
    mg = np.where(f.los, 0.0, margin)
    if end == 0:
        mg = np.where(f.const0 & ~f.rec, -EPS, mg)
    b = f.b[end]
    mins = f.mins[end]
    Mv = np.maximum(b + mg - mins, 0.0)
    Mv = np.where(f.col >= 0, Mv, 0.0)
    need = np.ones(f.col.size, dtype=bool)
    if prune:
        if end == 0:
            need &= ~f.const0 | f.rec
        need &= (mins < b + mg) | ((end == 0) & f.const0 & f.rec)
    tr = need & ~f.los
    if tr.any():
        step = f.slot[tr] + end
        const = np.where(step == 0, f.a[tr] @ p0, 0.0)
        c = np.column_stack([P[step], f.col[tr], f.sigma[tr]])
        vals = np.column_stack([f.a[tr], -Mv[tr], np.ones(int(tr.sum()))])
        B.add_rows(c, vals, b[tr] + mg[tr] - Mv[tr] - const, INF)
    lr = need & f.los
    if lr.any():
        s = boxes.s_grid[f.slot[lr] + end]
        al = f.a[lr]
        c = np.column_stack([np.broadcast_to(P[n], (lr.sum(), d)),
                             np.broadcast_to(X, (lr.sum(), d)), f.col[lr]])
        vals = np.column_stack([(1.0 - s)[:, None] * al, s[:, None] * al, -Mv[lr]])
        B.add_rows(c, vals, b[lr] - Mv[lr], INF)
