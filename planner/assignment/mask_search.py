"""Local search over assignments in the column table: an upper bound for the MILP.

With every column's best route known (Held-Karp), an assignment is just a
subset per UAV, and its flight times are table look-ups. Relocating one
waypoint or swapping two between UAVs is evaluated for all candidates at once.
A good upper bound lets the set-partitioning MILP drop every column that is
too long to be part of an optimal assignment, which is what makes it fast.
"""

from __future__ import annotations

import numpy as np

from planner.assignment.columns import Columns

#: Weight on total flight time that breaks makespan ties.
_TIE_WEIGHT = 1e-6


def search_masks(
    columns: Columns, *, seed: int = 0, restarts: int = 1, kicks: int = 0
) -> tuple[int, ...] | None:
    """Best assignment (one subset mask per UAV) found, or None if none is feasible."""
    pr = columns.problem
    n, m = pr.n_wp, pr.n_uav
    if n == 0:
        return (0,) * m
    time = columns.time
    finite = time[np.isfinite(time)]
    big = 1e6 * (float(np.max(finite, initial=1.0)) + 1.0)
    table = np.where(np.isfinite(time), time, big)
    weight = pr.alpha / m + _TIE_WEIGHT
    rng = np.random.default_rng(seed)
    bits = 1 << np.arange(n)
    best_owner: np.ndarray | None = None
    best_score = np.inf
    for r in range(max(1, restarts)):
        owner = _greedy(table, n, m, weight) if r == 0 else rng.integers(m, size=n)
        score = _descend(table, owner, bits, weight)
        for _ in range(kicks):
            trial = owner.copy()
            moved = rng.choice(n, size=min(n, int(rng.integers(1, 4))), replace=False)
            trial[moved] = rng.integers(m, size=moved.size)
            s = _descend(table, trial, bits, weight)
            if s <= score:
                owner, score = trial, s
        if score < best_score:
            best_owner, best_score = owner.copy(), score
    assert best_owner is not None
    masks = _masks(best_owner, bits, m)
    if not np.all(np.isfinite(time[np.arange(m), masks])):
        return None
    return tuple(int(s) for s in masks)


def _masks(owner: np.ndarray, bits: np.ndarray, m: int) -> np.ndarray:
    return np.bincount(owner, weights=bits, minlength=m).astype(np.int64)


def _score(loads: np.ndarray, weight: float) -> float:
    return float(np.max(loads) + weight * np.sum(loads))


def _greedy(table: np.ndarray, n: int, m: int, weight: float) -> np.ndarray:
    """Waypoints in order of decreasing best single-visit time, each to the cheapest UAV."""
    order = np.argsort(-np.min(table[:, 1 << np.arange(n)], axis=0), kind="stable")
    masks = np.zeros(m, dtype=np.int64)
    owner = np.zeros(n, dtype=np.int64)
    uav = np.arange(m)
    for i in order:
        loads = table[uav, masks]
        trial = table[uav, masks | (1 << int(i))]
        new_max = np.maximum(trial, _max_except(loads))
        score = new_max + weight * (np.sum(loads) - loads + trial)
        p = int(np.argmin(score))
        masks[p] |= 1 << int(i)
        owner[i] = p
    return owner


def _max_except(loads: np.ndarray) -> np.ndarray:
    """For each UAV, the largest load of the others."""
    m = loads.size
    if m == 1:
        return np.zeros(1)
    order = np.argsort(-loads, kind="stable")
    out = np.full(m, loads[order[0]])
    out[order[0]] = loads[order[1]]
    return out


def _scored(
    new_max: np.ndarray, new_total: np.ndarray, weight: float, cap: float | None
) -> np.ndarray:
    if cap is None:
        return np.asarray(new_max + weight * new_total)
    return np.where(new_max <= cap, new_total, np.inf)


def _descend(
    table: np.ndarray,
    owner: np.ndarray,
    bits: np.ndarray,
    weight: float,
    cap: float | None = None,
) -> float:
    """Best-improvement relocate / swap until neither improves; `owner` is updated in place.

    Score: max load + weight * total load; with `cap`, the total load alone, and
    any assignment with a load above `cap` is out.
    """
    m = table.shape[0]
    n = owner.size
    uav = np.arange(m)
    while True:
        masks = _masks(owner, bits, m)
        loads = table[uav, masks]
        total = float(np.sum(loads))
        current = _score(loads, weight) if cap is None else total
        # max load of the UAVs other than p and q, for every pair (p, q)
        others = np.where(
            (uav[None, None, :] != uav[:, None, None]) & (uav[None, None, :] != uav[None, :, None]),
            loads[None, None, :],
            0.0,
        ).max(axis=2)
        p = owner
        # relocate waypoint i from its UAV p to UAV q
        lp = table[p, masks[p] ^ bits]  # (n,)
        lq = table[uav[None, :], masks[None, :] | bits[:, None]]  # (n, m)
        new = np.maximum(np.maximum(lp[:, None], lq), others[p])
        rel_total = total - loads[p][:, None] - loads[None, :] + lp[:, None] + lq
        rel = _scored(new, rel_total, weight, cap)
        rel[np.arange(n), p] = np.inf
        # swap waypoints i (UAV p) and k (UAV q)
        q = owner
        diff = p[:, None] != q[None, :]
        mp = masks[p][:, None] ^ bits[:, None] ^ bits[None, :]
        mq = masks[q][None, :] ^ bits[None, :] ^ bits[:, None]
        sp = table[p[:, None], np.where(diff, mp, 0)]
        sq = table[q[None, :], np.where(diff, mq, 0)]
        new_s = np.maximum(np.maximum(sp, sq), others[p[:, None], q[None, :]])
        swp_total = total - loads[p][:, None] - loads[q][None, :] + sp + sq
        swp = _scored(new_s, swp_total, weight, cap)
        swp[~diff] = np.inf
        swp[np.tril_indices(n)] = np.inf
        i_rel = int(np.argmin(rel))
        i_swp = int(np.argmin(swp))
        best = min(float(rel.flat[i_rel]), float(swp.flat[i_swp]))
        if best >= current - 1e-12 * max(1.0, current):
            return current
        if rel.flat[i_rel] <= swp.flat[i_swp]:
            i, to = divmod(i_rel, m)
            owner[i] = to
        else:
            i, k = divmod(i_swp, n)
            owner[i], owner[k] = owner[k], owner[i]


def least_total_search(columns: Columns, masks: list[int], cap: float) -> list[int]:
    """Lower the total flight time of `masks` by local search, keeping every load <= cap."""
    pr = columns.problem
    n, m = pr.n_wp, pr.n_uav
    bits = 1 << np.arange(n)
    owner = np.zeros(n, dtype=np.int64)
    for p, s in enumerate(masks):
        owner[(s & bits) != 0] = p
    time = columns.time
    table = np.where(np.isfinite(time), time, np.inf)
    _descend(table, owner, bits, 0.0, cap=cap)
    out = [int(s) for s in _masks(owner, bits, m)]
    loads = time[np.arange(m), out]
    if np.max(loads) > cap or np.sum(loads) > np.sum(time[np.arange(m), masks]):
        return list(masks)
    return out
