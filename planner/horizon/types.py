"""Plain inputs and outputs of the receding-horizon step, exactly serialisable.

Everything here is a frozen dataclass of numpy arrays, floats, ints, strings,
``None`` and tuples of those. ``to_dict`` gives a JSON-ready mapping (floats
written by ``json`` round-trip exactly; infinities are written as the strings
``"inf"`` / ``"-inf"``) and ``from_dict`` rebuilds an equal object, so a
recorded solve can be replayed bit for bit from its recorded inputs.

Units: metres, seconds, m/s, m/s². Frame: ENU (x east, y north, z up).
"""

from __future__ import annotations

import hashlib
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from enum import StrEnum
from typing import Any, Protocol

import numpy as np
from numpy.typing import ArrayLike, NDArray

from planner.geometry import Polytope
from planner.horizon.keep_in import KeepIn, KeepInError
from planner.settings import SettingError, Spec, check, from_mapping, setting

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]


class StepInputError(ValueError):
    """An input to the step that is malformed: wrong shape, not finite, out of range."""


class PlanStatus(StrEnum):
    """Which resort produced the plan (architecture.md: the order of resort)."""

    OPTIMAL = "optimal"
    """The MILP solved to its gap."""
    INCUMBENT = "incumbent"
    """The MILP stopped at the budget with a feasible incumbent (suboptimal)."""
    CORRIDOR = "corridor"
    """No incumbent: the OSQP QP on the corridor of the shifted previous binaries."""
    BRAKE = "brake"
    """Nothing else worked: decelerate along -v to a stop."""


# ----------------------------------------------------------------------------- encoding


def enc_float(x: float | None) -> float | str | None:
    if x is None:
        return None
    x = float(x)
    if math.isnan(x):
        return "nan"
    if math.isinf(x):
        return "inf" if x > 0 else "-inf"
    return x


def dec_float(x: object) -> float:
    if isinstance(x, str):
        return float(x)
    if isinstance(x, bool) or not isinstance(x, int | float):
        raise StepInputError(f"expected a number, got {x!r}")
    return float(x)


def dec_opt_float(x: object) -> float | None:
    return None if x is None else dec_float(x)


def encode_array(a: ArrayLike) -> dict[str, Any]:
    """An array as ``{"shape": [...], "dtype": "f8"|"i8", "values": [flat]}``."""
    arr = np.asarray(a)
    if arr.dtype.kind in "iub":
        return {"shape": list(arr.shape), "dtype": "i8",
                "values": [int(v) for v in arr.ravel()]}
    flat = arr.astype(np.float64).ravel()
    return {"shape": list(arr.shape), "dtype": "f8", "values": [enc_float(v) for v in flat]}


def decode_array(obj: Mapping[str, Any]) -> NDArray[Any]:
    shape = tuple(int(s) for s in obj["shape"])
    if obj.get("dtype", "f8") == "i8":
        return np.array([int(v) for v in obj["values"]], dtype=np.int64).reshape(shape)
    return np.array([dec_float(v) for v in obj["values"]], dtype=np.float64).reshape(shape)


def _farr(x: ArrayLike, name: str, ndim: int) -> FloatArray:
    try:
        arr = np.array(x, dtype=np.float64)
    except (TypeError, ValueError):
        raise StepInputError(f"{name}: not a numeric array") from None
    if arr.ndim != ndim:
        raise StepInputError(f"{name}: expected {ndim} dimensions, got shape {arr.shape}")
    arr.setflags(write=False)
    return arr


def _iarr(x: ArrayLike) -> IntArray:
    arr = np.array(x, dtype=np.int64).reshape(-1)
    arr.setflags(write=False)
    return arr


def polytope_to_dict(p: Polytope) -> dict[str, Any]:
    """All fields of a :class:`Polytope`, so that :func:`polytope_from_dict` is exact."""
    return {
        "id": p.id, "A": encode_array(p.A), "b": encode_array(p.b),
        "vertices": encode_array(p.vertices), "lo": encode_array(p.lo),
        "hi": encode_array(p.hi), "known": bool(p.known), "is_box": bool(p.is_box),
        "margin": enc_float(p.margin),
    } | ({"ground": True} if p.ground else {})


def polytope_from_dict(d: Mapping[str, Any]) -> Polytope:
    """Rebuild a :class:`Polytope` field by field (no re-normalisation, bit-exact)."""
    return Polytope(
        decode_array(d["A"]), decode_array(d["b"]), decode_array(d["vertices"]),
        decode_array(d["lo"]), decode_array(d["hi"]), str(d["id"]), bool(d["known"]),
        bool(d["is_box"]), dec_float(d["margin"]), ground=bool(d.get("ground", False)),
    )


# ----------------------------------------------------------------------------- inputs


@dataclass(frozen=True)
class VehicleLimits:
    """Kinematic limits of one UAV."""

    v_max: float
    """Maximum speed, Euclidean [m/s], > 0."""
    a_max: float
    """Maximum acceleration, Euclidean [m/s²], > 0."""
    climb_max: float | None = None
    """Maximum climb rate [m/s] (3D); None: only ``v_max`` applies."""
    descent_max: float | None = None
    """Maximum descent rate [m/s] (3D); None: only ``v_max`` applies."""

    def __post_init__(self) -> None:
        for name in ("v_max", "a_max"):
            x = getattr(self, name)
            if not (math.isfinite(x) and x > 0.0):
                raise StepInputError(f"limits.{name}: must be finite and > 0, got {x!r}")
        for name in ("climb_max", "descent_max"):
            x = getattr(self, name)
            if x is not None and not (math.isfinite(x) and x > 0.0):
                raise StepInputError(f"limits.{name}: must be finite and > 0, got {x!r}")

    @property
    def climb(self) -> float:
        return self.v_max if self.climb_max is None else min(self.v_max, self.climb_max)

    @property
    def descent(self) -> float:
        return self.v_max if self.descent_max is None else min(self.v_max, self.descent_max)

    @classmethod
    def of_vehicle(cls, vehicle: Any, dim: int) -> VehicleLimits:
        """From a :class:`planner.scenario.Vehicle` (climb/descent only in 3D)."""
        if dim == 3:
            return cls(float(vehicle.v_max), float(vehicle.a_max),
                       float(vehicle.climb_max), float(vehicle.descent_max))
        return cls(float(vehicle.v_max), float(vehicle.a_max))

    def to_dict(self) -> dict[str, Any]:
        return {"v_max": self.v_max, "a_max": self.a_max, "climb_max": self.climb_max,
                "descent_max": self.descent_max}

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> VehicleLimits:
        return cls(dec_float(d["v_max"]), dec_float(d["a_max"]),
                   dec_opt_float(d.get("climb_max")), dec_opt_float(d.get("descent_max")))


class CostMapLike(Protocol):
    """What the step needs of a cost map (``planner.visibility.CostMap`` has it)."""

    @property
    def goal(self) -> Any: ...
    @property
    def points(self) -> Any: ...
    @property
    def costs(self) -> Any: ...
    @property
    def digest(self) -> str: ...


@dataclass(frozen=True, eq=False)
class CostMapData:
    """A goal's cost map (§4.5.1): points and their shortest distance to the goal [m]."""

    goal: FloatArray
    points: FloatArray
    """(n, d): obstacle vertices plus the goal."""
    costs: FloatArray
    """(n,): shortest visibility distance from each point to the goal [m] (inf: none)."""
    digest: str = ""
    """Identity of the map (hash of obstacles and goal), recorded instead of the arrays."""

    def __post_init__(self) -> None:
        object.__setattr__(self, "goal", _farr(self.goal, "cost_map.goal", 1))
        object.__setattr__(self, "points", _farr(self.points, "cost_map.points", 2))
        object.__setattr__(self, "costs", _farr(self.costs, "cost_map.costs", 1))
        if self.points.shape[0] != self.costs.shape[0]:
            raise StepInputError("cost_map: points and costs have different lengths")
        if self.points.shape[1] != self.goal.shape[0]:
            raise StepInputError("cost_map: points and goal have different dimensions")

    @classmethod
    def of(cls, cost_map: CostMapLike) -> CostMapData:
        """Snapshot any object with ``goal``, ``points``, ``costs``, ``digest``."""
        if isinstance(cost_map, CostMapData):
            return cost_map
        return cls(np.asarray(cost_map.goal, dtype=np.float64),
                   np.asarray(cost_map.points, dtype=np.float64),
                   np.asarray(cost_map.costs, dtype=np.float64), str(cost_map.digest))

    @classmethod
    def goal_only(cls, goal: ArrayLike, digest: str = "") -> CostMapData:
        """The trivial map of free space: the goal alone, at cost 0."""
        g = np.asarray(goal, dtype=np.float64)
        return cls(g, g[None, :].copy(), np.zeros(1), digest)

    def to_dict(self) -> dict[str, Any]:
        return {"goal": encode_array(self.goal), "points": encode_array(self.points),
                "costs": encode_array(self.costs), "digest": self.digest}

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> CostMapData:
        return cls(decode_array(d["goal"]), decode_array(d["points"]),
                   decode_array(d["costs"]), str(d.get("digest", "")))


@dataclass(frozen=True, eq=False)
class GoalSpec:
    """One waypoint ahead on the route with its cost map."""

    position: FloatArray
    cost_map: CostMapData

    def __post_init__(self) -> None:
        object.__setattr__(self, "position", _farr(self.position, "goal.position", 1))
        if not isinstance(self.cost_map, CostMapData):
            object.__setattr__(self, "cost_map", CostMapData.of(self.cost_map))

    def to_dict(self) -> dict[str, Any]:
        return {"position": encode_array(self.position), "cost_map": self.cost_map.to_dict()}

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> GoalSpec:
        return cls(decode_array(d["position"]), CostMapData.from_dict(d["cost_map"]))


@dataclass(frozen=True, eq=False)
class ObstacleSet:
    """The obstacles known now (enlarged polytopes, terrain boxes included), stacked once.

    Build it with :meth:`of` whenever the known set changes and reuse it between
    steps: stacking hundreds of polytopes is the only per-obstacle Python loop.
    """

    polytopes: tuple[Polytope, ...]
    A: FloatArray = field(init=False, repr=False)
    """(F, d): every face of every obstacle, unit rows."""
    b: FloatArray = field(init=False, repr=False)
    face_start: IntArray = field(init=False, repr=False)
    """(n + 1,): obstacle ``i`` owns faces ``face_start[i] : face_start[i + 1]``."""
    lo: FloatArray = field(init=False, repr=False)
    hi: FloatArray = field(init=False, repr=False)
    is_box: NDArray[np.bool_] = field(init=False, repr=False)
    ground: NDArray[np.bool_] = field(init=False, repr=False)
    """Per obstacle: a terrain box (:attr:`planner.geometry.Polytope.ground`)."""
    keys: tuple[str, ...] = field(init=False, repr=False)
    """Unique key per obstacle (its id, or ``#index`` when missing or repeated)."""

    def __post_init__(self) -> None:
        polys = tuple(self.polytopes)
        object.__setattr__(self, "polytopes", polys)
        dims = {p.dim for p in polys}
        if len(dims) > 1:
            raise StepInputError("obstacles: mixed dimensions")
        d = dims.pop() if dims else 0
        if polys:
            A = np.vstack([p.A for p in polys]).astype(np.float64)
            b = np.concatenate([p.b for p in polys]).astype(np.float64)
            counts = np.array([p.n_faces for p in polys], dtype=np.int64)
            lo = np.vstack([p.lo for p in polys]).astype(np.float64)
            hi = np.vstack([p.hi for p in polys]).astype(np.float64)
        else:
            A = np.zeros((0, max(d, 1)))
            b = np.zeros(0)
            counts = np.zeros(0, dtype=np.int64)
            lo = np.zeros((0, max(d, 1)))
            hi = np.zeros((0, max(d, 1)))
        start = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
        is_box = np.array([bool(p.is_box) for p in polys], dtype=bool)
        ground = np.array([bool(p.ground) for p in polys], dtype=bool)
        seen: set[str] = set()
        keys = []
        for i, p in enumerate(polys):
            k = p.id if p.id and p.id not in seen else f"#{i}"
            seen.add(k)
            keys.append(k)
        for name, val in (("A", A), ("b", b), ("face_start", start), ("lo", lo), ("hi", hi),
                          ("is_box", is_box), ("ground", ground)):
            val.setflags(write=False)
            object.__setattr__(self, name, val)
        object.__setattr__(self, "keys", tuple(keys))

    @classmethod
    def of(cls, polytopes: Sequence[Polytope] | ObstacleSet) -> ObstacleSet:
        if isinstance(polytopes, ObstacleSet):
            return polytopes
        return cls(tuple(polytopes))

    def __len__(self) -> int:
        return len(self.polytopes)

    @property
    def n_faces(self) -> IntArray:
        return np.diff(self.face_start)

    @property
    def digest(self) -> str:
        """SHA-256 over every field of every polytope (computed once): a recorder can
        store the set once and name it by this in each solve."""
        cached = self.__dict__.get("_digest")
        if cached is None:
            h = hashlib.sha256(b"skein.obstacleset.v1")
            for p in self.polytopes:
                h.update(p.id.encode() + b"\0" + bytes([p.known, p.is_box]))
                if p.ground:  # (only then, so the digests of sets without terrain stay)
                    h.update(b"ground")
                for arr in (p.A, p.b, p.vertices, p.lo, p.hi, np.array([p.margin])):
                    h.update(np.array(arr.shape, dtype="<i8").tobytes())
                    h.update(np.ascontiguousarray(arr, dtype="<f8").tobytes())
            cached = h.hexdigest()
            object.__setattr__(self, "_digest", cached)
        return str(cached)

    def to_dict(self) -> dict[str, Any]:
        return {"polytopes": [polytope_to_dict(p) for p in self.polytopes]}

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> ObstacleSet:
        return cls(tuple(polytope_from_dict(p) for p in d["polytopes"]))


@dataclass(frozen=True, eq=False)
class OtherPlan:
    """Another UAV's latest planned horizon, resampled on *this* step's time grid.

    Row ``k`` is where it plans to be at ``t_0 + k dt`` (``k = 0 .. K-1``); only
    steps with both ends inside ``0 .. K-1`` are deconflicted.
    """

    id: str
    positions: FloatArray

    def __post_init__(self) -> None:
        object.__setattr__(self, "positions", _farr(self.positions, "other.positions", 2))

    def to_dict(self) -> dict[str, Any]:
        return {"id": self.id, "positions": encode_array(self.positions)}

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> OtherPlan:
        return cls(str(d["id"]), decode_array(d["positions"]))


class StepSettingError(StepInputError, SettingError):
    """A step setting out of its range, of the wrong type, or unknown (``options.<name>``)."""


def _options_error(name: str, reason: str) -> StepSettingError:
    return StepSettingError(name, reason, "options.")


def _decode_setting(spec: Spec, value: Any) -> Any:
    """A recorded value of a declared setting ('inf' / 'nan' strings for floats)."""
    if spec.kind is float and not (value is None and spec.optional):
        return dec_float(value)
    return value


@dataclass(frozen=True)
class StepOptions:
    """Settings of one receding-horizon step (formulation.md §3): the one declaration of
    each, with its unit, range and default (:func:`planner.settings.setting`).

    Validated once, when built; :meth:`from_dict` refuses unknown keys. A scenario's
    ``planning`` section sets the ones named in :data:`planner.scenario.STEP_KEYS`.
    """

    dt: float = setting(1.0, unit="s", lo=0.0, lo_open=True)
    """Δt [s], > 0."""
    horizon: int = setting(10, unit="steps", lo=1)
    """N [steps], >= 1."""
    budget_s: float = setting(0.5, unit="s", lo=0.0)
    """Wall-clock budget of the step [s], >= 0: HiGHS's time limit, less the build time
    when a clock is given to the step. A scenario's ``planning.budget`` (> 0, <= Δt) is
    in scenario time; an agent flying at time scale s gives its planner budget / s, and
    offline missions a safety stop no solve reaches (``planner.mission.OFFLINE_BUDGET_S``)."""
    speed_sides: int = setting(16, lo=4)
    """n of the speed polygon (2D) or sphere grid (3D, even), >= 4."""
    accel_sides: int = setting(16, lo=4)
    """n of the acceleration polygon (2D) or sphere grid (3D, even), >= 4."""
    line_of_sight_tests: int = setting(4, lo=1)
    """N_test: pieces of the terminal line p_N -> x_opt, each checked with shared
    binaries, >= 1."""
    line_of_sight_terrain: bool = setting(True)
    """Check the terminal line against terrain boxes too. False leaves them out of the
    line-of-sight test (eqs. 17-18) only: the trajectory itself still avoids them. A line
    through a hill makes the cost-to-go optimistic but cannot trap the vehicle (it can
    always climb over terrain), and over a DEM these pairs were most of the binaries."""
    waypoint_tolerance: float = setting(1.0, unit="m", lo=0.0, lo_open=True)
    """ε: w1 counts as reached within this ∞-norm distance [m], > 0."""
    waypoint_margin: float | None = setting(None, unit="m", kind=float, lo=0.0)
    """The plan aims this much inside ε [m], 0 <= margin < ε, so that tracking errors of
    the autopilot (a velocity-tracking point mass deviates up to Δt² a_max / 8 per step)
    still land the flown sample within ε. None: min(ε / 2, Δt² a_max / 8)."""
    smoothing: float = setting(1e-3, unit="s³/m", lo=0.0)
    """ρ: weight of Σ|a|₁ [s³/m], >= 0."""
    altitude_weight: float = setting(0.0, unit="s/m", lo=0.0)
    """α: time-to-go penalty per metre above ``altitude_reference`` per step [s/m] (3D),
    >= 0."""
    altitude_reference: float = setting(0.0, unit="m")
    """z_ref [m], finite."""
    mip_rel_gap: float = setting(1e-3, lo=0.0)
    """HiGHS relative MIP gap, >= 0."""
    seed: int = setting(0)
    """HiGHS random_seed (with threads=1 the solve is reproducible)."""
    prune: bool = setting(True)
    """Leave out obstacles, faces, goal binaries and cost points that cannot matter."""
    use_warm_start: bool = setting(True)
    """Give HiGHS the shifted previous solution as a MIP start."""
    first_segment_tangents: bool = setting(True)
    """Add the planes through p_0 tangent to each nearby obstacle to the faces of segment
    0, which makes its inter-sample test exact (see planner.horizon.prune)."""
    numeric_margin: float = setting(1e-3, unit="m", lo=0.0)
    """Planned samples keep this much more than the obstacle's margin [m], >= 0, so that
    solver tolerances times big-M never put a planned segment inside an obstacle."""
    recovery_weight: float = setting(100.0, unit="s/m", lo=0.0)
    """Penalty [s/m] of the slack that lets a vehicle that starts inside an obstacle's
    margin (or closer than d_sep to another UAV, or below the floor) plan its way out."""
    search_tube: float | None = setting(None, unit="m", kind=float, lo=0.0, lo_open=True)
    """Half-width [m] at step N of the box around the shifted previous plan that the new
    plan must stay in (``search_tube k / N`` at step ``k``, never less than
    ``a_max Δt²``), > 0; None: the whole reachable box. Over terrain the reachable box
    holds hundreds of terrain boxes and each brings its face binaries; the tube keeps only
    those near where the vehicle was going. It removes plans, never adds one: every plan
    is still collision-free and within the limits (see :func:`planner.horizon.reach.tube_boxes`)."""
    terrain_exact_segments: int | None = setting(None, kind=int, lo=1)
    """3D: the first this many segments (>= 1) avoid every terrain box exactly (face
    binaries); each later segment instead keeps above the highest terrain box under
    its search box, a convex bound with no binaries (see
    :mod:`planner.horizon.floors`). Conservative: plans stay collision-free. None:
    every segment exact (the paper's model). Best with ``search_tube``, which keeps
    the far search boxes small enough for the floors to stay low."""
    corridor_max_iter: int = setting(4000, lo=1)
    """OSQP iteration cap of the fallback (deterministic, no wall clock), >= 1."""
    corridor_slack_weight: float = setting(1000.0, unit="1/m", lo=0.0)
    """Linear penalty on corridor slack [1/m], >= 0 (exact penalty: slack only when
    needed)."""

    def __post_init__(self) -> None:
        check(self, _options_error)
        if self.waypoint_margin is not None and not self.waypoint_margin < self.waypoint_tolerance:
            raise _options_error("waypoint_margin", "must be < waypoint_tolerance "
                                 f"({self.waypoint_tolerance:g}), got {self.waypoint_margin:g}")

    @classmethod
    def from_scenario(cls, scenario: Any, **overrides: Any) -> StepOptions:
        """The scenario's step settings with its altitude weight (3D) and reference (its
        terrain floor, or 0, when unset); ``overrides`` win."""
        pl = scenario.planning
        z_ref = pl.altitude_reference
        if z_ref is None:
            z_ref = scenario.floor_z if scenario.floor_z is not None else 0.0
        kw: dict[str, Any] = dict(
            altitude_weight=scenario.weights.altitude if scenario.dim == 3 else 0.0,
            altitude_reference=float(z_ref),
        )
        kw.update(overrides)
        options: StepOptions = replace(pl.step, **kw)
        return options

    def planning_tolerance(self, a_max: float) -> float:
        """ε less the margin: how close to w1 the plan itself must come [m]."""
        margin = self.waypoint_margin
        if margin is None:
            margin = min(0.5 * self.waypoint_tolerance, self.dt * self.dt * a_max / 8.0)
        return self.waypoint_tolerance - margin

    def to_dict(self) -> dict[str, Any]:
        return {k: (enc_float(v) if isinstance(v, float) else v)
                for k, v in self.__dict__.items()}

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> StepOptions:
        """Inverse of :meth:`to_dict`; an unknown key is an error (``options.<key>``).
        Recordings of an older layout are mapped by their reader
        (:func:`replay.solve_log.upgrade_input`)."""
        return from_mapping(cls, d, _options_error, _decode_setting)


@dataclass(frozen=True, eq=False)
class WarmStart:
    """What the next step needs of the previous one (its plan and its binaries)."""

    positions: FloatArray
    """(N+1, d) planned positions of the previous step."""
    velocities: FloatArray
    accelerations: FloatArray
    """(N, d)."""
    dt: float
    traj_k: IntArray = field(default_factory=lambda: _iarr([]))
    """Segment index of each obstacle face choice of the previous plan."""
    traj_key: tuple[str, ...] = ()
    """Obstacle key of each choice."""
    traj_face: IntArray = field(default_factory=lambda: _iarr([]))
    """Face (row of that obstacle's A) used on segment ``traj_k``."""
    reach_step: int = -1
    """Step at which the previous plan reached its w1 (-1: not within its horizon)."""
    goal_digest: str = ""
    """Digest of the previous w1's cost map."""
    cost_digest: str = ""
    """Digest of the cost map the previous cost point was taken from ('' none)."""
    cost_point: int = -1
    """Index of the previous cost point in that map's points (-1 none)."""

    def __post_init__(self) -> None:
        for name, nd in (("positions", 2), ("velocities", 2), ("accelerations", 2)):
            object.__setattr__(self, name, _farr(getattr(self, name), f"warm.{name}", nd))
        object.__setattr__(self, "traj_k", _iarr(self.traj_k))
        object.__setattr__(self, "traj_face", _iarr(self.traj_face))
        object.__setattr__(self, "traj_key", tuple(str(k) for k in self.traj_key))
        if not (len(self.traj_k) == len(self.traj_key) == len(self.traj_face)):
            raise StepInputError("warm: traj_k, traj_key, traj_face differ in length")

    def to_dict(self) -> dict[str, Any]:
        return {
            "positions": encode_array(self.positions),
            "velocities": encode_array(self.velocities),
            "accelerations": encode_array(self.accelerations), "dt": enc_float(self.dt),
            "traj_k": encode_array(self.traj_k), "traj_key": list(self.traj_key),
            "traj_face": encode_array(self.traj_face), "reach_step": self.reach_step,
            "goal_digest": self.goal_digest, "cost_digest": self.cost_digest,
            "cost_point": self.cost_point,
        }

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> WarmStart:
        return cls(
            decode_array(d["positions"]), decode_array(d["velocities"]),
            decode_array(d["accelerations"]), dec_float(d["dt"]),
            decode_array(d["traj_k"]), tuple(d["traj_key"]), decode_array(d["traj_face"]),
            int(d["reach_step"]), str(d["goal_digest"]), str(d["cost_digest"]),
            int(d["cost_point"]),
        )


def _keep_in_of(d: Mapping[str, Any] | None) -> KeepIn | None:
    if d is None:
        return None
    try:
        return KeepIn.from_dict(d)
    except (KeyError, TypeError, ValueError) as exc:
        raise StepInputError(str(exc) if isinstance(exc, KeepInError)
                             else f"keep_in: malformed ({exc})") from None


_INPUT_KEYS = frozenset((
    "position", "velocity", "limits", "goals", "obstacles", "route_distance", "final",
    "floor_z", "others", "d_sep", "warm", "options", "keep_in"))
"""The keys of :meth:`StepInput.to_dict` (what :meth:`StepInput.from_dict` accepts)."""


@dataclass(frozen=True, eq=False)
class StepInput:
    """Everything one receding-horizon step depends on (it reads nothing else)."""

    position: FloatArray
    """p_0, ENU [m]."""
    velocity: FloatArray
    """v_0 [m/s]."""
    limits: VehicleLimits
    goals: tuple[GoalSpec, ...]
    """w1 (and w2): the next one or two waypoints of the route, with their cost maps."""
    obstacles: ObstacleSet
    """Obstacles known now: enlarged polytopes and terrain boxes."""
    route_distance: float = 0.0
    """D(w1, w2) [m]: shortest distance from w1 to w2 (unused with one goal)."""
    final: bool = False
    """w1 is the route's final waypoint: minimise arrival time and come to rest there."""
    floor_z: float | None = None
    """z >= floor_z (3D)."""
    others: tuple[OtherPlan, ...] = ()
    d_sep: float = 0.0
    """|p_k - q_k|_∞ >= d_sep against every other plan [m]."""
    warm: WarmStart | None = None
    options: StepOptions = field(default_factory=StepOptions)
    """Settings of the step, its budget (``options.budget_s``) included."""
    keep_in: KeepIn | None = None
    """Where every sample must stay (shrunk by the safety margin already); None: anywhere."""

    def __post_init__(self) -> None:
        p = _farr(self.position, "position", 1)
        v = _farr(self.velocity, "velocity", 1)
        object.__setattr__(self, "position", p)
        object.__setattr__(self, "velocity", v)
        d = p.shape[0]
        if d not in (2, 3) or v.shape != p.shape:
            raise StepInputError(f"position and velocity must both have 2 or 3 components, "
                                 f"got {p.shape} and {v.shape}")
        if not (np.all(np.isfinite(p)) and np.all(np.isfinite(v))):
            raise StepInputError("position and velocity must be finite")
        if not isinstance(self.obstacles, ObstacleSet):
            object.__setattr__(self, "obstacles", ObstacleSet.of(self.obstacles))
        if len(self.obstacles) and self.obstacles.A.shape[1] != d:
            raise StepInputError("obstacles: dimension differs from the state's")
        goals = tuple(self.goals)
        object.__setattr__(self, "goals", goals)
        if len(goals) not in (1, 2):
            raise StepInputError(f"goals: give w1 or w1 and w2, got {len(goals)}")
        if self.final and len(goals) != 1:
            raise StepInputError("goals: a final waypoint has no w2")
        for g in goals:
            if g.position.shape != (d,) or g.cost_map.points.shape[1] != d:
                raise StepInputError("goals: dimension differs from the state's")
            if not np.all(np.isfinite(g.position)):
                raise StepInputError("goals: position must be finite")
            if np.any(np.isnan(g.cost_map.costs)) or not np.all(
                    np.isfinite(g.cost_map.points)):
                raise StepInputError("goals: cost map points must be finite, costs not NaN")
        object.__setattr__(self, "others", tuple(self.others))
        for o in self.others:
            if o.positions.shape[1] != d or not np.all(np.isfinite(o.positions)):
                raise StepInputError(f"others[{o.id}]: positions must be finite (K, {d})")
        for name in ("route_distance", "d_sep"):
            x = getattr(self, name)
            if not (math.isfinite(x) and x >= 0.0):
                raise StepInputError(f"{name}: must be finite and >= 0, got {x!r}")
        if self.floor_z is not None and not math.isfinite(self.floor_z):
            raise StepInputError("floor_z: must be finite or None")
        if self.warm is not None and self.warm.positions.shape[1:] != (d,):
            raise StepInputError("warm: dimension differs from the state's")

    @property
    def dim(self) -> int:
        return int(self.position.shape[0])

    def to_dict(self, *, include_obstacles: bool = True, include_cost_maps: bool = True
                ) -> dict[str, Any]:
        """JSON-ready. Without obstacles or cost maps only their digests are written
        (a recorder stores each set and map once); :meth:`from_dict` then needs them."""
        goals = []
        for g in self.goals:
            gd = g.to_dict()
            if not include_cost_maps and g.cost_map.digest:
                gd["cost_map"] = {"digest": g.cost_map.digest}
            goals.append(gd)
        obstacles = (self.obstacles.to_dict() if include_obstacles
                     else {"digest": self.obstacles.digest})
        return {
            "position": encode_array(self.position), "velocity": encode_array(self.velocity),
            "limits": self.limits.to_dict(), "goals": goals,
            "obstacles": obstacles,
            "route_distance": enc_float(self.route_distance), "final": self.final,
            "floor_z": enc_float(self.floor_z), "others": [o.to_dict() for o in self.others],
            "d_sep": enc_float(self.d_sep),
            "warm": None if self.warm is None else self.warm.to_dict(),
            "options": self.options.to_dict(),
            "keep_in": None if self.keep_in is None else self.keep_in.to_dict(),
        }

    @classmethod
    def from_dict(cls, d: Mapping[str, Any], *, obstacles: ObstacleSet | None = None,
                  cost_maps: Mapping[str, CostMapData] | None = None) -> StepInput:
        """Rebuild an input; ``obstacles`` / ``cost_maps`` (by digest) resolve what
        :meth:`to_dict` wrote as digests only (a mismatch raises StepInputError)."""
        unknown = set(d) - _INPUT_KEYS
        if unknown:
            raise StepInputError(f"{sorted(unknown)[0]}: unknown field of a step input")
        od = d["obstacles"]
        if "polytopes" in od:
            obs = ObstacleSet.from_dict(od)
        elif obstacles is not None and obstacles.digest == od["digest"]:
            obs = obstacles
        else:
            raise StepInputError(f"obstacles: set {od['digest'][:12]} not given")
        goals = []
        for g in d["goals"]:
            cd = g["cost_map"]
            if "points" in cd:
                cm = CostMapData.from_dict(cd)
            elif cost_maps is not None and cd["digest"] in cost_maps:
                cm = CostMapData.of(cost_maps[cd["digest"]])
            else:
                raise StepInputError(f"goals: cost map {cd['digest'][:12]} not given")
            goals.append(GoalSpec(decode_array(g["position"]), cm))
        return cls(
            position=decode_array(d["position"]), velocity=decode_array(d["velocity"]),
            limits=VehicleLimits.from_dict(d["limits"]),
            goals=tuple(goals), obstacles=obs,
            route_distance=dec_float(d["route_distance"]), final=bool(d["final"]),
            floor_z=dec_opt_float(d["floor_z"]),
            others=tuple(OtherPlan.from_dict(o) for o in d["others"]),
            d_sep=dec_float(d["d_sep"]),
            warm=None if d["warm"] is None else WarmStart.from_dict(d["warm"]),
            options=StepOptions.from_dict(d["options"]),
            keep_in=_keep_in_of(d.get("keep_in")),
        )


# ----------------------------------------------------------------------------- outputs


@dataclass(frozen=True)
class MilpSize:
    """Size of one MILP."""

    variables: int = 0
    binaries: int = 0
    rows: int = 0
    nonzeros: int = 0

    def to_dict(self) -> dict[str, Any]:
        return dict(self.__dict__)

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> MilpSize:
        return cls(int(d["variables"]), int(d["binaries"]), int(d["rows"]),
                   int(d["nonzeros"]))


@dataclass(frozen=True)
class Timings:
    """Where the time went [s]. ``None`` where no clock was given to the step.

    Only these are wall-clock dependent; everything else in a result is a pure
    function of the input (when the MILP was not stopped by its time limit).
    """

    build_s: float | None = None
    """Model construction (pruning, rows, warm start), by the injected clock."""
    milp_s: float | None = None
    """HiGHS's own run time."""
    corridor_s: float | None = None
    """OSQP's own run time (setup + solve)."""
    total_s: float | None = None
    """The whole step, by the injected clock."""
    time_limit_s: float | None = None
    """The time limit HiGHS was given."""

    def to_dict(self) -> dict[str, Any]:
        return {k: enc_float(v) for k, v in self.__dict__.items()}

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> Timings:
        return cls(**{k: dec_opt_float(d.get(k)) for k in cls.__dataclass_fields__})


@dataclass(frozen=True, eq=False)
class Binaries:
    """The discrete decisions of a plan (for the next warm start, the corridor, the record)."""

    traj_k: IntArray = field(default_factory=lambda: _iarr([]))
    """Segment ``k`` (p_k -> p_{k+1}) of each obstacle face choice."""
    traj_obstacle: IntArray = field(default_factory=lambda: _iarr([]))
    """Index into the step's ObstacleSet."""
    traj_face: IntArray = field(default_factory=lambda: _iarr([]))
    """Face (row of that obstacle's A) both ends of the segment are beyond; on segment 0
    an index >= the obstacle's face count is a plane through p_0 tangent to it."""
    los_m: IntArray = field(default_factory=lambda: _iarr([]))
    """Piece ``m`` of the terminal line of sight."""
    los_obstacle: IntArray = field(default_factory=lambda: _iarr([]))
    los_face: IntArray = field(default_factory=lambda: _iarr([]))
    uav_k: IntArray = field(default_factory=lambda: _iarr([]))
    uav_other: IntArray = field(default_factory=lambda: _iarr([]))
    """Index into the step's ``others``."""
    uav_face: IntArray = field(default_factory=lambda: _iarr([]))
    """0..d-1: p above q + d_sep on that axis; d..2d-1: below."""
    reach_step: int = -1
    """Step k (1..N) at which w1 is reached (-1: not within the horizon)."""
    cost_map: int = -1
    """Which goal's map the cost point is from (0: w1, 1: w2; -1: none, e.g. arrived)."""
    cost_point: int = -1
    """Index into that map's points (-1: none)."""

    def __post_init__(self) -> None:
        for name in ("traj_k", "traj_obstacle", "traj_face", "los_m", "los_obstacle",
                     "los_face", "uav_k", "uav_other", "uav_face"):
            object.__setattr__(self, name, _iarr(getattr(self, name)))

    def to_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {}
        for k, v in self.__dict__.items():
            out[k] = encode_array(v) if isinstance(v, np.ndarray) else v
        return out

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> Binaries:
        kw: dict[str, Any] = {}
        for k in cls.__dataclass_fields__:
            v = d[k]
            kw[k] = decode_array(v) if isinstance(v, Mapping) else int(v)
        return cls(**kw)


@dataclass(frozen=True, eq=False)
class Setpoint:
    """What to send to the autopilot now: velocity v_1 and feed-forward acceleration a_0.

    Always finite, ``|velocity| <= v_max``, ``|acceleration| <= a_max`` (Euclidean) and,
    in 3D, ``-descent_max <= v_z <= climb_max``.
    """

    velocity: FloatArray
    acceleration: FloatArray

    def __post_init__(self) -> None:
        object.__setattr__(self, "velocity", _farr(self.velocity, "setpoint.velocity", 1))
        object.__setattr__(self, "acceleration",
                           _farr(self.acceleration, "setpoint.acceleration", 1))

    def to_dict(self) -> dict[str, Any]:
        return {"velocity": encode_array(self.velocity),
                "acceleration": encode_array(self.acceleration)}

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> Setpoint:
        return cls(decode_array(d["velocity"]), decode_array(d["acceleration"]))


@dataclass(frozen=True, eq=False)
class StepResult:
    """The outcome of one step."""

    status: PlanStatus
    positions: FloatArray
    """(N+1, d): p_0 .. p_N (row 0 is the input state)."""
    velocities: FloatArray
    """(N+1, d): v_0 .. v_N."""
    accelerations: FloatArray
    """(N, d): a_0 .. a_{N-1}."""
    setpoint: Setpoint
    dt: float
    objective: float | None = None
    """MILP objective (time-to-go [s] plus penalties), None when not from the MILP."""
    mip_gap: float | None = None
    mip_status: str = ""
    """HiGHS's model status ('' when the MILP was not run)."""
    nodes: int = 0
    binaries: Binaries = field(default_factory=Binaries)
    reach_step: int = -1
    """Step (1..N) at which the plan reaches w1, -1 when not within the horizon."""
    cost_point: FloatArray | None = None
    """x_opt, the cost point the terminal line aims at."""
    goal_digest: str = ""
    cost_digest: str = ""
    size: MilpSize = field(default_factory=MilpSize)
    """MILP size after pruning (what was solved)."""
    size_unpruned: MilpSize = field(default_factory=MilpSize)
    """MILP size the same step has without pruning."""
    warm_start_given: bool = False
    """A MIP start was built (shifted previous plan, or an aimed plan on a first step)."""
    warm_start_accepted: bool = False
    """Its completion LP was feasible: HiGHS started from it as incumbent."""
    recovery: float = 0.0
    """Total recovery slack [m] (> 0: the plan starts inside a margin and leaves it)."""
    note: str = ""
    """Why a fallback was used."""
    timings: Timings = field(default_factory=Timings)

    def __post_init__(self) -> None:
        for name in ("positions", "velocities", "accelerations"):
            object.__setattr__(self, name, _farr(getattr(self, name), name, 2))
        if self.cost_point is not None:
            object.__setattr__(self, "cost_point", _farr(self.cost_point, "cost_point", 1))

    @property
    def horizon(self) -> int:
        return int(self.accelerations.shape[0])

    @property
    def reached(self) -> bool:
        return self.reach_step >= 1

    def warm_start(self, keys: Sequence[str]) -> WarmStart:
        """The warm start for the next step; ``keys`` are the step's ``obstacles.keys``."""
        b = self.binaries
        return WarmStart(
            self.positions, self.velocities, self.accelerations, self.dt,
            b.traj_k, tuple(keys[i] for i in b.traj_obstacle), b.traj_face,
            self.reach_step, self.goal_digest, self.cost_digest, b.cost_point,
        )

    def to_dict(self, *, include_timings: bool = True) -> dict[str, Any]:
        """JSON-ready; without timings it is a pure function of the step's input."""
        out: dict[str, Any] = {
            "status": self.status.value,
            "positions": encode_array(self.positions),
            "velocities": encode_array(self.velocities),
            "accelerations": encode_array(self.accelerations),
            "setpoint": self.setpoint.to_dict(), "dt": enc_float(self.dt),
            "objective": enc_float(self.objective), "mip_gap": enc_float(self.mip_gap),
            "mip_status": self.mip_status, "nodes": self.nodes,
            "binaries": self.binaries.to_dict(), "reach_step": self.reach_step,
            "cost_point": None if self.cost_point is None else encode_array(self.cost_point),
            "goal_digest": self.goal_digest, "cost_digest": self.cost_digest,
            "size": self.size.to_dict(), "size_unpruned": self.size_unpruned.to_dict(),
            "warm_start_given": self.warm_start_given,
            "warm_start_accepted": self.warm_start_accepted,
            "recovery": enc_float(self.recovery),
            "note": self.note,
        }
        if include_timings:
            out["timings"] = self.timings.to_dict()
        return out

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> StepResult:
        return cls(
            status=PlanStatus(d["status"]), positions=decode_array(d["positions"]),
            velocities=decode_array(d["velocities"]),
            accelerations=decode_array(d["accelerations"]),
            setpoint=Setpoint.from_dict(d["setpoint"]), dt=dec_float(d["dt"]),
            objective=dec_opt_float(d["objective"]), mip_gap=dec_opt_float(d["mip_gap"]),
            mip_status=str(d["mip_status"]), nodes=int(d["nodes"]),
            binaries=Binaries.from_dict(d["binaries"]), reach_step=int(d["reach_step"]),
            cost_point=None if d["cost_point"] is None else decode_array(d["cost_point"]),
            goal_digest=str(d["goal_digest"]), cost_digest=str(d["cost_digest"]),
            size=MilpSize.from_dict(d["size"]),
            size_unpruned=MilpSize.from_dict(d["size_unpruned"]),
            warm_start_given=bool(d["warm_start_given"]),
            warm_start_accepted=bool(d.get("warm_start_accepted", False)),
            recovery=dec_float(d["recovery"]), note=str(d["note"]),
            timings=Timings.from_dict(d.get("timings", {})),
        )
