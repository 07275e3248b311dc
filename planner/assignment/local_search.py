"""Iterated local search over routes: the primal side of the scalable method.

Routes are stored with their end points: `[S_p, w_1, ..., w_k, E_p]`, where
`S_p` is UAV p's start and `E_p` its end (home when returning to start, else a
free end at distance 0). One distance matrix over waypoints, starts and ends
makes every move a matter of edges:

- inside a route: 2-opt and or-opt (segments of 1-3 waypoints, both directions);
- between two routes: or-opt moves of segments, 1-1 swaps, and both kinds of
  2-opt* (tail exchange, and head exchange with reversal);
- perturbation: ruin and recreate (remove waypoints near a random one, put them
  back one by one where the objective, plus a little noise, grows least),
  accepted by a simulated-annealing rule; restarts from several constructions.
  The random generator is seeded: a seed gives one result.

Every move is evaluated on the objective t_max + α/N_V Σ t_p (plus a tiny weight
on Σ t_p that breaks ties, and a penalty on flight time beyond endurance), with
numpy over all positions at once. Iteration counts, never clocks, bound the
search, so a seed gives one result.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from planner.assignment.problem import AssignmentInputError, AssignmentProblem

#: Weight on total flight time that breaks makespan ties (relative to t_max).
_TIE_WEIGHT = 1e-5
#: Objective penalty per second of flight beyond a UAV's endurance.
_ENDURANCE_PENALTY = 1e3


@dataclass(frozen=True)
class SearchSettings:
    """Effort of the iterated local search (counts, not seconds)."""

    #: Ruin-and-recreate iterations in all.
    iterations: int = 2000
    #: Independent starts the iterations are split over.
    restarts: int = 1
    #: Fewest and most waypoints removed per ruin step (capped by the problem size).
    ruin_min: int = 4
    ruin_max: int = 20
    #: ... and at most this fraction of the waypoints (but never fewer than ruin_min).
    ruin_fraction: float = 0.7
    #: Random extra cost, as a fraction of the current score, added per route when
    #: a waypoint is re-inserted: diversifies the recreate step (without it the
    #: search stayed in a local optimum 8 % above the optimum on a 12 x 3 case).
    insertion_noise: float = 0.05
    #: Simulated-annealing temperature at the start and the end, relative to the
    #: objective of the first local optimum.
    temperature_start: float = 0.01
    temperature_end: float = 0.0002


@dataclass(frozen=True)
class SearchResult:
    routes: tuple[tuple[int, ...], ...]
    iterations: int


class _Routes:
    """Mutable route set with distances and cached edge arrays, for one local search."""

    def __init__(self, problem: AssignmentProblem) -> None:
        n, m = problem.n_wp, problem.n_uav
        self.n, self.m = n, m
        size = n + 2 * m
        finite = [
            problem.start_to_waypoint,
            problem.waypoint_to_waypoint,
            problem.back_distance,
        ]
        scale = max([float(np.max(a[np.isfinite(a)], initial=0.0)) for a in finite] + [1.0])
        #: Stands for an infinite (unreachable) distance; a route using it is infeasible.
        self.big = 1e6 * scale * (n + 1)
        d = np.full((size, size), self.big)
        d[:n, :n] = problem.waypoint_to_waypoint
        starts = n + np.arange(m)
        ends = n + m + np.arange(m)
        d[starts, :n] = problem.start_to_waypoint
        d[:n, ends] = problem.back_distance
        d[starts, ends] = 0.0
        d[~np.isfinite(d)] = self.big
        self.d = d
        self.inv_v = 1.0 / problem.speeds
        self.endurance = problem.endurance_limits
        self.limited = bool(np.any(np.isfinite(problem.endurance_limits)))
        self.weight = problem.alpha / m + _TIE_WEIGHT
        self.eps = 1e-12 * scale * (n + 1)
        self.routes: list[list[int]] = [[n + p, n + m + p] for p in range(m)]
        self.dist = np.zeros(m)
        self._cache: list[tuple[np.ndarray, np.ndarray, np.ndarray] | None] = [None] * m
        #: Route p is 2-opt / or-opt optimal; pair (p, q) has no improving move.
        self.route_clean = np.zeros(m, dtype=bool)
        self.pair_clean = np.zeros((m, m), dtype=bool)
        self.neighbours = np.argsort(problem.waypoint_to_waypoint, axis=1, kind="stable")

    # ---- bookkeeping -------------------------------------------------------
    def arrays(self, p: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(nodes, edge lengths, prefix distances) of route p."""
        c = self._cache[p]
        if c is None:
            a = np.asarray(self.routes[p])
            e = self.d[a[:-1], a[1:]]
            pre = np.concatenate(([0.0], np.cumsum(e)))
            c = (a, e, pre)
            self._cache[p] = c
        return c

    def set_route(self, p: int, r: list[int]) -> None:
        self.routes[p] = r
        self._cache[p] = None
        self.dist[p] = self.arrays(p)[2][-1]
        self.route_clean[p] = False
        self.pair_clean[p, :] = False
        self.pair_clean[:, p] = False

    def snapshot(self) -> tuple[list[list[int]], np.ndarray, np.ndarray]:
        return [list(r) for r in self.routes], self.route_clean.copy(), self.pair_clean.copy()

    def restore(self, snap: tuple[list[list[int]], np.ndarray, np.ndarray]) -> None:
        routes, route_clean, pair_clean = snap
        for p, r in enumerate(routes):
            if self.routes[p] != r:
                self.set_route(p, list(r))
        self.route_clean[:] = route_clean
        self.pair_clean[:] = pair_clean

    def load(self, routes: list[list[int]]) -> None:
        for p, r in enumerate(routes):
            self.set_route(p, list(r))

    def waypoint_routes(self) -> tuple[tuple[int, ...], ...]:
        return tuple(tuple(r[1:-1]) for r in self.routes)

    # ---- objective -------------------------------------------------------
    def times(self) -> np.ndarray:
        return self.dist * self.inv_v

    def score_of(self, t: np.ndarray) -> float:
        s = float(np.max(t)) + self.weight * float(np.sum(t))
        if self.limited:
            s += _ENDURANCE_PENALTY * float(np.sum(np.maximum(t - self.endurance, 0.0)))
        return s

    def score(self) -> float:
        return self.score_of(self.times())

    def _pair_context(self, p: int, q: int) -> tuple[float, float]:
        """(max, constant part of the score) of every route except p and q."""
        t = self.times()
        keep = np.ones(self.m, dtype=bool)
        keep[[p, q]] = False
        rest = t[keep]
        const = self.weight * float(np.sum(rest))
        if self.limited:
            const += _ENDURANCE_PENALTY * float(
                np.sum(np.maximum(rest - self.endurance[keep], 0.0))
            )
        return float(np.max(rest, initial=0.0)), const

    def _pair_score(
        self, ctx: tuple[float, float], p: int, q: int, dp: np.ndarray, dq: np.ndarray
    ) -> np.ndarray:
        """Score once routes p and q have distances dp and dq (broadcast together)."""
        tp = dp * self.inv_v[p]
        tq = dq * self.inv_v[q]
        s = np.maximum(np.maximum(tp, tq), ctx[0]) + (self.weight * (tp + tq) + ctx[1])
        if self.limited:
            s = s + _ENDURANCE_PENALTY * (
                np.maximum(tp - self.endurance[p], 0.0) + np.maximum(tq - self.endurance[q], 0.0)
            )
        return np.asarray(s)

    # ---- moves inside one route -------------------------------------------
    def improve_route(self, p: int) -> bool:
        """2-opt and or-opt on route p until neither improves; True if it changed."""
        changed = False
        while self._two_opt(p) or self._or_opt(p):
            changed = True
        return changed

    def _two_opt(self, p: int) -> bool:
        a, e, _ = self.arrays(p)
        n_edges = a.size - 1
        if n_edges < 3:
            return False
        head, tail = a[:-1], a[1:]
        delta = self.d[head[:, None], head] + self.d[tail[:, None], tail] - (e[:, None] + e)
        delta[_lower(n_edges)] = np.inf
        k = int(np.argmin(delta))
        if delta.flat[k] >= -self.eps:
            return False
        i, j = divmod(k, n_edges)
        r = self.routes[p]
        self.set_route(p, r[: i + 1] + r[i + 1 : j + 1][::-1] + r[j + 1 :])
        return True

    def _or_opt(self, p: int) -> bool:
        a, e, _ = self.arrays(p)
        size = a.size
        if size < 4:
            return False
        i, k = _segments(size)
        first, last = a[i], a[i + k - 1]
        gain = e[i - 1] + e[i + k - 1] - self.d[a[i - 1], a[i + k]]
        head, tail = a[:-1], a[1:]
        edge = np.arange(size - 1)
        bad = (edge >= (i - 1)[:, None]) & (edge <= (i + k - 1)[:, None])
        fwd = self.d[head, first[:, None]] + self.d[last[:, None], tail] - (e + gain[:, None])
        rev = self.d[head, last[:, None]] + self.d[first[:, None], tail] - (e + gain[:, None])
        fwd[bad] = np.inf
        rev[bad] = np.inf
        jf = int(np.argmin(fwd))
        jr = int(np.argmin(rev))
        reverse = rev.flat[jr] < fwd.flat[jf]
        best = rev.flat[jr] if reverse else fwd.flat[jf]
        if best >= -self.eps:
            return False
        row, edge_at = divmod(jr if reverse else jf, size - 1)
        i0, k0 = int(i[row]), int(k[row])
        r = self.routes[p]
        seg = r[i0 : i0 + k0]
        if reverse:
            seg = seg[::-1]
        if edge_at < i0 - 1:
            new = r[: edge_at + 1] + seg + r[edge_at + 1 : i0] + r[i0 + k0 :]
        else:
            new = r[:i0] + r[i0 + k0 : edge_at + 1] + seg + r[edge_at + 1 :]
        self.set_route(p, new)
        return True

    # ---- moves between two routes -----------------------------------------
    def improve_pair(self, p: int, q: int) -> bool:
        """Best improving inter-route move between p and q, applied; True if one was."""
        current = self.score()
        best = current - 1e-12 * max(1.0, abs(current))
        ctx = self._pair_context(p, q)
        choice: tuple[float, list[int], list[int]] | None = None
        back = self._segment_move(ctx, q, p)
        for cand in (
            self._segment_move(ctx, p, q),
            None if back is None else (back[0], back[2], back[1]),
            self._swap(ctx, p, q),
            self._tails(ctx, p, q),
        ):
            if cand is not None and cand[0] < best:
                best = cand[0]
                choice = cand
        if choice is None:
            return False
        _, rp, rq = choice
        self.set_route(p, rp)
        self.set_route(q, rq)
        return True

    def _segment_move(
        self, ctx: tuple[float, float], p: int, q: int
    ) -> tuple[float, list[int], list[int]] | None:
        """Move a segment of 1-3 waypoints from route p into route q (either direction)."""
        a, ea, pre_a = self.arrays(p)
        b, eb, _ = self.arrays(q)
        if a.size <= 2:
            return None
        i, k = _segments(a.size)
        first, last = a[i], a[i + k - 1]
        seg_len = pre_a[i + k - 1] - pre_a[i]
        new_p = self.dist[p] - ea[i - 1] - ea[i + k - 1] - seg_len + self.d[a[i - 1], a[i + k]]
        bh, bt = b[:-1], b[1:]
        base_q = (self.dist[q] - eb) + seg_len[:, None]
        fwd = self._pair_score(
            ctx, p, q, new_p[:, None],
            base_q + self.d[bh, first[:, None]] + self.d[last[:, None], bt],
        )
        rev = self._pair_score(
            ctx, p, q, new_p[:, None],
            base_q + self.d[bh, last[:, None]] + self.d[first[:, None], bt],
        )
        jf = int(np.argmin(fwd))
        jr = int(np.argmin(rev))
        reverse = bool(rev.flat[jr] < fwd.flat[jf])
        val = float(rev.flat[jr] if reverse else fwd.flat[jf])
        row, col = divmod(jr if reverse else jf, bh.size)
        i0, k0 = int(i[row]), int(k[row])
        ra, rb = self.routes[p], self.routes[q]
        seg = ra[i0 : i0 + k0]
        if reverse:
            seg = seg[::-1]
        return val, ra[:i0] + ra[i0 + k0 :], rb[: col + 1] + seg + rb[col + 1 :]

    def _swap(
        self, ctx: tuple[float, float], p: int, q: int
    ) -> tuple[float, list[int], list[int]] | None:
        """Exchange one waypoint of p with one of q, each taking the other's place."""
        a, ea, _ = self.arrays(p)
        b, eb, _ = self.arrays(q)
        if a.size <= 2 or b.size <= 2:
            return None
        u, x = a[1:-1], b[1:-1]
        ap, an = a[:-2], a[2:]
        bp, bn = b[:-2], b[2:]
        old_a = ea[:-1] + ea[1:]
        old_b = eb[:-1] + eb[1:]
        new_a = self.d[ap[:, None], x] + self.d[x, an[:, None]] - old_a[:, None]
        new_b = self.d[bp, u[:, None]] + self.d[u[:, None], bn] - old_b
        score = self._pair_score(ctx, p, q, self.dist[p] + new_a, self.dist[q] + new_b)
        idx = int(np.argmin(score))
        i, j = divmod(idx, x.size)
        ra, rb = list(self.routes[p]), list(self.routes[q])
        ra[i + 1], rb[j + 1] = rb[j + 1], ra[i + 1]
        return float(score.flat[idx]), ra, rb

    def _tails(
        self, ctx: tuple[float, float], p: int, q: int
    ) -> tuple[float, list[int], list[int]] | None:
        """2-opt* between p and q: swap tails, or swap a head for the other's reversed head."""
        a, _, pre_a = self.arrays(p)
        b, _, pre_b = self.arrays(q)
        ka, kb = a.size - 2, b.size - 2
        d = self.d
        end_a, sb, end_b = int(a[-1]), int(b[0]), int(b[-1])
        ca = np.arange(ka + 1)  # cut after position c: head = a[1..c], tail = a[c+1..ka]
        cb = np.arange(kb + 1)
        tail_a = _tail_costs(d, a, pre_a, ka)  # (first node, inner length) of a's tails
        tail_b = _tail_costs(d, b, pre_b, kb)

        def via_tail(u: np.ndarray, tail: tuple[np.ndarray, np.ndarray, int, int],
                     end: int) -> np.ndarray:
            """From node(s) u through each tail of a route to `end`; u broadcasts with cuts."""
            first, inner, last, k = tail
            cuts = np.arange(first.size)
            body = d[u, first] + inner + d[last, end]
            costs: np.ndarray = np.where(cuts < k, body, d[u, end])
            return costs

        # Variant 1: A' = S_a + head_a(c) + tail_b(e) + E_a ; B' = S_b + head_b(e) + tail_a(c) + E_b
        new_a1 = pre_a[ca][:, None] + via_tail(a[ca][:, None], tail_b, end_a)
        new_b1 = (pre_b[cb][:, None] + via_tail(b[cb][:, None], tail_a, end_b)).T
        s1 = self._pair_score(ctx, p, q, new_a1, new_b1)
        # Variant 2: A' = S_a + head_a(c) + rev(head_b(e)) + E_a ;
        #            B' = S_b + rev(tail_a(c)) + tail_b(e) + E_b
        b1 = int(b[1]) if kb else end_b
        rev_head = np.where(
            cb >= 1,
            d[a[ca][:, None], b[cb]] + (pre_b[cb] - pre_b[1 if kb else 0]) + d[b1, end_a],
            d[a[ca], end_a][:, None],
        )
        new_a2 = pre_a[ca][:, None] + rev_head
        last_a = int(a[ka])
        nxt = a[np.minimum(ca + 1, ka)]
        rev_tail = d[sb, last_a] + pre_a[ka] - pre_a[np.minimum(ca + 1, ka)]
        from_tail = rev_tail[:, None] + via_tail(nxt[:, None], tail_b, end_b)
        no_tail = via_tail(np.full((1, 1), sb), tail_b, end_b)
        new_b2 = np.where((ca < ka)[:, None], from_tail, no_tail)
        s2 = self._pair_score(ctx, p, q, new_a2, new_b2)
        i1 = int(np.argmin(s1))
        i2 = int(np.argmin(s2))
        ra, rb = self.routes[p], self.routes[q]
        if s1.flat[i1] <= s2.flat[i2]:
            c, e = divmod(i1, kb + 1)
            return float(s1.flat[i1]), ra[: c + 1] + rb[e + 1 : -1] + [end_a], (
                rb[: e + 1] + ra[c + 1 : -1] + [end_b]
            )
        c, e = divmod(i2, kb + 1)
        return float(s2.flat[i2]), ra[: c + 1] + rb[1 : e + 1][::-1] + [end_a], (
            [sb, *ra[c + 1 : -1][::-1], *rb[e + 1 :]]
        )

    # ---- whole local search -----------------------------------------------
    def local_search(self) -> None:
        """Apply improving moves until none is left (a local optimum).

        Only routes and pairs changed since they were last found clean are searched.
        """
        m = self.m
        while True:
            for p in range(m):
                if not self.route_clean[p]:
                    self.improve_route(p)
                    self.route_clean[p] = True
            moved = False
            for p in range(m):
                for q in range(p + 1, m):
                    if self.pair_clean[p, q]:
                        continue
                    if self.improve_pair(p, q):
                        moved = True
                    else:
                        self.pair_clean[p, q] = True
            if not moved:
                return

    # ---- construction, ruin and recreate -----------------------------------
    def insert(self, u: int, noise: np.ndarray | None = None) -> None:
        """Put waypoint u where the score grows least (plus `noise[p]` for route p)."""
        m = self.m
        parts = [self.arrays(p) for p in range(m)]
        heads = np.concatenate([a[:-1] for a, _, _ in parts])
        tails = np.concatenate([a[1:] for a, _, _ in parts])
        edges = np.concatenate([e for _, e, _ in parts])
        sizes = np.array([e.size for _, e, _ in parts])
        offsets = np.concatenate(([0], np.cumsum(sizes)[:-1]))
        ins = self.d[heads, u] + self.d[u, tails] - edges
        cheapest = np.minimum.reduceat(ins, offsets)
        t = self.times()
        t_new = (self.dist + cheapest) * self.inv_v
        # score with route p lengthened, for every p at once
        if m > 1:
            order = np.argsort(-t, kind="stable")
            others = np.full(m, t[order[0]])
            others[order[0]] = t[order[1]]
        else:
            others = np.zeros(1)
        score = np.maximum(others, t_new) + self.weight * (float(np.sum(t)) - t + t_new)
        if self.limited:
            over = np.maximum(t - self.endurance, 0.0)
            over_new = np.maximum(t_new - self.endurance, 0.0)
            score = score + _ENDURANCE_PENALTY * (float(np.sum(over)) - over + over_new)
        if noise is not None:
            score = score + noise
        p = int(np.argmin(score))
        j = int(np.argmin(ins[offsets[p] : offsets[p] + sizes[p]]))
        r = self.routes[p]
        self.set_route(p, [*r[: j + 1], u, *r[j + 1 :]])

    def remove(self, nodes: set[int]) -> None:
        for p in range(self.m):
            r = self.routes[p]
            if any(v in nodes for v in r[1:-1]):
                self.set_route(p, [v for v in r if v not in nodes])


def _tail_costs(
    d: np.ndarray, x: np.ndarray, pre: np.ndarray, k: int
) -> tuple[np.ndarray, np.ndarray, int, int]:
    """For each cut c = 0..k of route x: first node and inner length of its tail x[c+1..k]."""
    cuts = np.arange(k + 1)
    nxt = np.minimum(cuts + 1, k)
    return x[nxt], pre[k] - pre[nxt], int(x[k]), k


@lru_cache(maxsize=256)
def _segments(size: int) -> tuple[np.ndarray, np.ndarray]:
    """Start index i and length k of every segment of 1-3 waypoints in a route of `size`."""
    i_all, k_all = [], []
    for k in (1, 2, 3):
        if size - 2 < k:
            break
        i = np.arange(1, size - k)
        i_all.append(i)
        k_all.append(np.full(i.size, k))
    if not i_all:
        return np.zeros(0, dtype=int), np.zeros(0, dtype=int)
    return np.concatenate(i_all), np.concatenate(k_all)


@lru_cache(maxsize=256)
def _lower(n: int) -> tuple[np.ndarray, np.ndarray]:
    return np.tril_indices(n, 1)


def iterated_local_search(
    problem: AssignmentProblem,
    settings: SearchSettings,
    *,
    seed: int = 0,
    start: tuple[tuple[int, ...], ...] | None = None,
) -> SearchResult:
    """Best routes found by ruin-and-recreate iterated local search.

    `start` (one ordered waypoint tuple per UAV) seeds the first restart.
    """
    n = problem.n_wp
    if start is not None:
        _check_partition(problem, start)
    rs = _Routes(problem)
    if n == 0:
        return SearchResult(routes=rs.waypoint_routes(), iterations=0)
    rng = np.random.default_rng(seed)
    best_routes: list[list[int]] | None = None
    best_score = np.inf
    restarts = max(1, settings.restarts)
    total = max(0, settings.iterations)
    done = 0
    ruin_max = min(settings.ruin_max, int(np.ceil(settings.ruin_fraction * n)))
    ruin_max = max(1, min(n, max(ruin_max, settings.ruin_min)))
    ruin_min = max(1, min(settings.ruin_min, ruin_max))
    for r in range(restarts):
        if r == 0 and start is not None:
            rs.load([[n + p, *route, n + problem.n_uav + p] for p, route in enumerate(start)])
        else:
            rs.load([[n + p, n + problem.n_uav + p] for p in range(problem.n_uav)])
            order = _construction_order(problem, rng, first=(r == 0))
            for u in order:
                rs.insert(int(u))
        rs.local_search()
        current = rs.score()
        current_snap = rs.snapshot()
        if current < best_score:
            best_score, best_routes = current, current_snap[0]
        t0 = settings.temperature_start * current
        t1 = settings.temperature_end * current
        per_start = total // restarts + (1 if r < total % restarts else 0)
        for it in range(per_start):
            frac = it / max(1, per_start - 1)
            temperature = t0 * (t1 / t0) ** frac if t0 > 0 and t1 > 0 else 0.0
            _ruin_recreate(rs, rng, ruin_min, ruin_max, settings.insertion_noise * current)
            rs.local_search()
            new = rs.score()
            done += 1
            accept = new < current - 1e-12 * abs(current)
            if not accept and temperature > 0:
                accept = new < current - temperature * np.log(rng.random())
            if accept:
                current, current_snap = new, rs.snapshot()
                if new < best_score - 1e-12 * abs(best_score):
                    best_score, best_routes = new, current_snap[0]
            else:
                rs.restore(current_snap)
    assert best_routes is not None
    rs.load(best_routes)
    return SearchResult(routes=rs.waypoint_routes(), iterations=done)


def _check_partition(problem: AssignmentProblem, routes: tuple[tuple[int, ...], ...]) -> None:
    if len(routes) != problem.n_uav or sorted(i for r in routes for i in r) != list(
        range(problem.n_wp)
    ):
        raise AssignmentInputError(
            "start: must give one route per UAV, visiting every waypoint once"
        )


def _construction_order(
    problem: AssignmentProblem, rng: np.random.Generator, *, first: bool
) -> np.ndarray:
    """Farthest-first insertion order (first start), random orders after."""
    if first:
        reach = np.min(problem.start_to_waypoint / problem.speeds[:, None], axis=0)
        return np.argsort(-reach, kind="stable")
    return rng.permutation(problem.n_wp)


def _ruin_recreate(
    rs: _Routes, rng: np.random.Generator, q_min: int, q_max: int, noise: float
) -> None:
    n = rs.n
    q = int(rng.integers(q_min, q_max + 1))
    seed_node = int(rng.integers(n))
    removed = [int(v) for v in rs.neighbours[seed_node, :q]]
    rs.remove(set(removed))
    mode = int(rng.integers(3))
    if mode == 0:
        order = rng.permutation(len(removed))
        removed = [removed[i] for i in order]
    elif mode == 1:
        removed = removed[::-1]
    for u in removed:
        rs.insert(u, noise * rng.random(rs.m) if noise > 0 else None)
