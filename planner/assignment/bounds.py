"""Proven lower bounds on the optimal assignment, for methods that do not enumerate.

Two bounds on the makespan T, both valid for any speeds, starts and endurance:

- *waypoint*: every waypoint is flown to (and home, with return) by some UAV,
  so T >= max_i min_p (d(s_p, i) [+ d(i, s_p)]) / v_p.
- *Lagrangian*: if exactly k UAVs fly, their routes are k paths (or tours)
  from a root that stands for all starts and cover every waypoint. Removing the
  last leg of each route leaves a spanning tree on waypoints + root; the last
  legs are k edges to a second root (the homes, or a free end of cost 0).
  Relaxing "every waypoint has degree 2", "the root has degree k" and "each
  UAV flies at most one route" with multipliers (Held & Karp's 1-tree bound,
  here a k-root tree) gives W_k <= total distance of any k-route cover, so
  T >= min_k W_k / (sum of the k largest speeds). Subgradient steps tighten the
  multipliers; every iterate is a valid bound.

For a candidate makespan T, legs no route of flight time <= T can use are left
out: a UAV's first leg to a waypoint it cannot reach (and leave for home) in
T, and waypoint pairs no UAV can fly in a row within T. A T whose bound exceeds
what the fleet can fly in T is proven too small (a bisection on T).

Both bounds need the triangle inequality; without it they are computed on the
metric closure of the distances, which no route is shorter on.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from planner.assignment.columns import is_metric
from planner.assignment.problem import AssignmentProblem, InfeasibleError, metric_closure


@dataclass(frozen=True)
class BoundSettings:
    """Effort of the bound computation (counts, not seconds)."""

    #: Subgradient iterations per Lagrangian bound.
    subgradient_iterations: int = 150
    #: Bisection steps on the makespan with reach-restricted start edges.
    bisection_steps: int = 8
    #: Subgradient iterations per bisection step (warm-started).
    warm_iterations: int = 40


@dataclass(frozen=True)
class LowerBound:
    #: Proven lower bound on the makespan [s].
    makespan: float
    #: Proven lower bound on the objective t_max + α/N_V Σ t_p [s].
    objective: float
    #: Which bound gave `makespan`: "waypoint" or "lagrangian".
    source: str


def _reach_time(problem: AssignmentProblem) -> np.ndarray:
    """(n_uav, n_wp) shortest flight time of UAV p to waypoint i (and home, with return)."""
    d = problem.start_to_waypoint
    if problem.return_to_start:
        d = d + problem.back_distance.T
    t = d / problem.speeds[:, None]
    return np.where(t <= problem.endurance_limits[:, None] * (1 + 1e-12), t, np.inf)


#: Multipliers of one relaxation: waypoint degrees π, root degree λ, and the
#: at-most-one-route-per-UAV rows for first legs μ and last legs ν.
_Mult = tuple[np.ndarray, float, np.ndarray, np.ndarray]


@dataclass(frozen=True)
class _Relaxation:
    """Edges of the k-route relaxation; inf marks an edge no route can use."""

    w2w: np.ndarray  # (n, n) waypoint legs
    first: np.ndarray  # (m, n) first leg of UAV p to waypoint i
    last: np.ndarray | None  # (m, n) last leg home from i, None = free end of cost 0


def _prim(cost: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """Minimum spanning tree of the complete graph with symmetric `cost`.

    Returns (length, degree of each node, parent of each node; node 0 is the root).
    """
    size = cost.shape[0]
    done = np.zeros(size, dtype=bool)
    done[0] = True
    key = cost[0].copy()
    key[0] = np.inf
    parent = np.zeros(size, dtype=np.int64)
    deg = np.zeros(size, dtype=np.int64)
    total = 0.0
    for _ in range(size - 1):
        u = int(np.argmin(key))
        total += float(key[u])
        deg[u] += 1
        deg[parent[u]] += 1
        done[u] = True
        key[u] = np.inf
        row = cost[u]
        closer = (row < key) & ~done
        key[closer] = row[closer]
        parent[closer] = u
    parent[0] = -1
    return total, deg, parent


def _k_tree_bound(
    rel: _Relaxation,
    k: int,
    upper: float,
    iterations: int,
    *,
    start: _Mult | None = None,
    stop_above: float = np.inf,
) -> tuple[float, _Mult]:
    """Lagrangian lower bound on the least total distance of a cover by exactly k routes.

    Relaxation: a spanning tree on waypoints + root (the first legs and the
    waypoint legs of the routes) plus k last legs, with every waypoint of degree
    2, the root of degree k and each UAV owning at most one first and one last
    leg, all three dualised. Returns the best bound with its multipliers (to
    warm-start a related bound); stops early once the bound exceeds `stop_above`.
    """
    n = rel.w2w.shape[0]
    m = rel.first.shape[0]
    if start is None:
        pi, lam, mu, nu = np.zeros(n), 0.0, np.zeros(m), np.zeros(m)
    else:
        pi, lam, mu, nu = start[0].copy(), float(start[1]), start[2].copy(), start[3].copy()
    if k > n:
        return np.inf, (pi, lam, mu, nu)
    finite = np.concatenate([rel.w2w[np.isfinite(rel.w2w)], rel.first[np.isfinite(rel.first)]])
    # An edge of cost `big` stands for a forbidden one: a cover avoiding them is cheaper.
    big = 1e3 * (float(np.max(np.abs(finite), initial=1.0)) + 1.0) * (n + 1)
    w2w = np.where(np.isfinite(rel.w2w), rel.w2w, big)
    first = np.where(np.isfinite(rel.first), rel.first, big)
    last = None if rel.last is None else np.where(np.isfinite(rel.last), rel.last, big)
    cols = np.arange(n)
    best = -np.inf
    best_mult: _Mult = (pi.copy(), lam, mu.copy(), nu.copy())
    step_scale = 2.0
    stall = 0
    cost = np.zeros((n + 1, n + 1))
    for _ in range(max(1, iterations)):
        out_cost = first + mu[:, None]
        p_out = np.argmin(out_cost, axis=0)
        c_out = out_cost[p_out, cols]
        if last is None:
            p_in = np.zeros(n, dtype=np.int64)
            c_in = np.zeros(n)
        else:
            in_cost_p = last + nu[:, None]
            p_in = np.argmin(in_cost_p, axis=0)
            c_in = in_cost_p[p_in, cols]
        cost[:n, :n] = w2w + pi[:, None] + pi[None, :]
        cost[n, :n] = c_out + pi + lam
        cost[:n, n] = cost[n, :n]
        tree_cost, deg, parent = _prim(cost)
        in_cost = c_in + pi
        chosen = np.argpartition(in_cost, k - 1)[:k] if k < n else cols
        value = (
            tree_cost
            + float(np.sum(in_cost[chosen]))
            - 2.0 * float(np.sum(pi))
            - lam * k
            - float(np.sum(mu))
            - (0.0 if last is None else float(np.sum(nu)))
        )
        if value >= 0.5 * big:
            return np.inf, best_mult
        if not np.isfinite(best) or value > best + 1e-12 * max(1.0, abs(best)):
            best = value
            best_mult = (pi.copy(), lam, mu.copy(), nu.copy())
            stall = 0
            if best > stop_above:
                break
        else:
            stall += 1
            if stall >= 10:
                step_scale *= 0.5
                stall = 0
        # Subgradients.
        g = deg[:n].astype(float)
        g[chosen] += 1.0
        g -= 2.0
        g_root = float(deg[n] - k)
        root_legs = np.nonzero(parent[:n] == n)[0]
        if parent[n] >= 0:
            root_legs = np.append(root_legs, parent[n])
        g_mu = np.bincount(p_out[root_legs], minlength=m).astype(float) - 1.0
        g_mu[(mu <= 0.0) & (g_mu < 0.0)] = 0.0
        if last is None:
            g_nu = np.zeros(m)
        else:
            g_nu = np.bincount(p_in[chosen], minlength=m).astype(float) - 1.0
            g_nu[(nu <= 0.0) & (g_nu < 0.0)] = 0.0
        norm = float(g @ g + g_root * g_root + g_mu @ g_mu + g_nu @ g_nu)
        if norm == 0.0 or step_scale < 1e-4:
            break
        target = upper if np.isfinite(upper) and upper > best else 1.05 * abs(best) + 1e-9
        step = step_scale * (target - value) / norm
        pi = pi + step * g
        lam += step * g_root
        mu = np.maximum(mu + step * g_mu, 0.0)
        nu = np.maximum(nu + step * g_nu, 0.0)
    return best, best_mult


def _pair_time(problem: AssignmentProblem) -> np.ndarray | None:
    """(n_uav, n_wp, n_wp) least flight time of UAV p for a route with i and j consecutive.

    With the triangle inequality a route through i then j is at least as long as
    start -> i -> j (-> home); None when the distances do not obey it.
    """
    if not is_metric(problem):
        return None
    s = problem.start_to_waypoint[:, :, None]
    w = problem.waypoint_to_waypoint[None, :, :]
    d = s + w + problem.back_distance.T[:, None, :]  # back_distance is 0 without return
    d = np.minimum(d, np.transpose(d, (0, 2, 1)))
    t = d / problem.speeds[:, None, None]
    return np.where(t <= problem.endurance_limits[:, None, None] * (1 + 1e-12), t, np.inf)


def _relaxation(
    problem: AssignmentProblem, allowed: np.ndarray, pair: np.ndarray | None, t: float
) -> _Relaxation:
    """Edges usable by some route of flight time <= t (and within endurance).

    `allowed[p, i]`: UAV p can visit i within t. Waypoint pairs that no UAV can
    fly consecutively within t are left out (needs the triangle inequality).
    """
    w2w = problem.waypoint_to_waypoint
    if pair is not None:
        ok = np.any(pair <= t * (1 + 1e-12), axis=0)
        np.fill_diagonal(ok, True)
        w2w = np.where(ok, w2w, np.inf)
    first = np.where(allowed, problem.start_to_waypoint, np.inf)
    last = np.where(allowed, problem.back_distance.T, np.inf) if problem.return_to_start else None
    return _Relaxation(w2w=w2w, first=first, last=last)


def _makespan_from_covers(w: np.ndarray, speeds: np.ndarray) -> float:
    """min_k W_k / (sum of the k largest speeds among `speeds`)."""
    top = np.cumsum(np.sort(speeds)[::-1])
    k = min(top.size, w.size)
    if k == 0:
        return np.inf
    return float(np.min(w[:k] / top[:k]))


def lower_bound(
    problem: AssignmentProblem,
    settings: BoundSettings,
    *,
    upper_makespan: float = np.inf,
    upper_distance: float = np.inf,
) -> LowerBound:
    """Proven lower bounds on makespan and objective. Raises InfeasibleError if provable.

    `upper_makespan` and `upper_distance` (of a known assignment) steer the
    subgradient steps and the bisection; they do not affect validity.
    """
    n, m = problem.n_wp, problem.n_uav
    if n == 0:
        return LowerBound(makespan=0.0, objective=0.0, source="trivial")
    if not is_metric(problem):
        problem = metric_closure(problem)  # bounds on the closure hold for the original
    reach = _reach_time(problem)
    best_reach = np.min(reach, axis=0)
    if not np.all(np.isfinite(best_reach)):
        missing = [problem.waypoint_ids[i] for i in np.nonzero(~np.isfinite(best_reach))[0]]
        raise InfeasibleError(
            f"assignment: no UAV can reach waypoint(s) {', '.join(missing)}"
            + (" and return" if problem.return_to_start else "")
            + " within its endurance"
        )
    t_wp = float(np.max(best_reach))
    allowed = np.isfinite(reach)
    pair = _pair_time(problem)
    rel = _relaxation(problem, allowed, pair, np.inf)
    w = np.full(m, np.inf)
    mults: list[_Mult | None] = [None] * m
    for k in range(1, m + 1):
        w[k - 1], mults[k - 1] = _k_tree_bound(
            rel, k, upper_distance, settings.subgradient_iterations
        )
    useful = np.any(allowed, axis=1)
    t_lag = _makespan_from_covers(w, problem.speeds[useful])
    t_lb = max(t_wp, t_lag)
    source = "lagrangian" if t_lag > t_wp else "waypoint"
    # Bisection with start edges restricted to what each UAV can fly within T.
    lo, hi = t_lb, float(upper_makespan)
    restricts = bool(np.any(allowed & (reach > lo * (1 + 1e-9))))
    if pair is not None:
        restricts = restricts or bool(np.any(np.isfinite(pair) & (pair > lo * (1 + 1e-9))))
    if np.isfinite(hi) and hi > lo and restricts:
        order = np.argsort(w / np.cumsum(np.sort(problem.speeds)[::-1]), kind="stable")
        for _ in range(settings.bisection_steps):
            mid = 0.5 * (lo + hi)
            if _too_small(problem, reach, pair, mid, upper_distance, settings, mults, order):
                lo = mid
                source = "lagrangian"
            else:
                hi = mid
            if hi - lo <= 1e-6 * hi:
                break
        t_lb = max(t_lb, lo)
    v_max = float(np.max(problem.speeds))
    # Σ_p t_p >= Σ_p dist_p / v_max >= min_k W_k / v_max, and >= t_max.
    sum_lb = max(float(np.min(w)) / v_max, t_lb)
    objective = t_lb + problem.alpha / m * sum_lb
    return LowerBound(makespan=t_lb, objective=objective, source=source)


def _too_small(
    problem: AssignmentProblem,
    reach: np.ndarray,
    pair: np.ndarray | None,
    t: float,
    upper_distance: float,
    settings: BoundSettings,
    mults: list[_Mult | None],
    order: np.ndarray,
) -> bool:
    """True when no assignment has makespan <= t (proven by the restricted relaxation)."""
    allowed = reach <= t
    if not np.all(np.any(allowed, axis=0)):
        return True
    useful = np.any(allowed, axis=1)
    top = np.cumsum(np.sort(problem.speeds[useful])[::-1])
    rel = _relaxation(problem, allowed, pair, t)
    for k0 in order:
        k = int(k0) + 1
        if k > top.size:
            continue
        capacity = float(top[k - 1]) * t
        w, _ = _k_tree_bound(
            rel, k, upper_distance, settings.warm_iterations,
            start=mults[k - 1], stop_above=capacity,
        )
        if w <= capacity:
            return False
    return True
