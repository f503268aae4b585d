"""The inspection plan (``aracmm inspect --plan PLAN.toml``): the points to touch on the CAD
surface and the features to evaluate from them, in the part's frame (mm).

The format is documented in docs/inspection.md. In short: ``[[point]]`` tables are single
surface points (``at``, optional ``normal``, optional ``tolerance_mm``); ``[[feature]]`` tables
are planes (their own ``points``), circles and cylinders (a ring of ``count`` touches at each of
``depths_mm`` below ``center`` along ``-axis``, from inside for a ``hole``, from outside for a
``boss``), and the relations ``step`` (two planes), ``distance`` (two centres) and ``angle``
(two planes). :func:`parse_plan` is pure: it takes the TOML text, and the mesh only as a
:class:`SurfaceQuery` callable that gives the closest surface point and normal (for the
points given without a normal, and to check that every point lies on the model).
"""

from __future__ import annotations

import math
import tomllib
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from aracmm.config import TomlTable
from aracmm.errors import ConfigError

F64 = NDArray[np.float64]

PLAN_DOC = "docs/inspection.md"
BOUND_MM = 5000.0
#: How far (mm) a plan's point may lie from the CAD surface (a typed point is rounded; more is
#: a point that is not on the part, or a plan for another part).
ON_SURFACE_MM = 0.05
FITTED = ("plane", "circle", "cylinder")
RELATIONS = ("step", "distance", "angle")

#: ``(points (N, 3)) -> (closest surface points (N, 3), unit outward normals (N, 3))``
SurfaceQuery = Callable[[F64], tuple[F64, F64]]


@dataclass(frozen=True)
class Tolerance:
    """An allowed interval ``[lo, hi]`` of a value's deviation from nominal (mm or deg)."""

    lo: float
    hi: float

    @classmethod
    def symmetric(cls, t: float) -> Tolerance:
        return cls(-abs(t), abs(t))

    def contains(self, v: float) -> bool:
        return self.lo <= v <= self.hi

    def as_list(self) -> list[float]:
        return [self.lo, self.hi]


@dataclass(frozen=True)
class PlanPoint:
    """One touch: ``at`` on the nominal surface and its unit outward ``normal`` (part frame,
    mm); the touch approaches along ``-normal``. ``feature``: the feature it belongs to."""

    name: str
    at: F64
    normal: F64
    tolerance: Tolerance | None
    feature: str | None = None


@dataclass(frozen=True)
class Feature:
    """A feature of the plan. Fitted ones (plane, circle, cylinder) own the points named in
    ``points``; relations (step, distance, angle) name two features in ``between``.
    ``tolerances``: per reported quantity (e.g. ``diameter``, ``position``, ``form``)."""

    name: str
    type: str
    points: tuple[str, ...] = ()
    kind: str = ""  # hole | boss
    center: F64 | None = None
    axis: F64 | None = None
    diameter: float | None = None
    between: tuple[str, str] | None = None
    nominal: float | None = None
    tolerances: dict[str, Tolerance] = field(default_factory=dict)


@dataclass(frozen=True)
class InspectionPlan:
    """A parsed plan: every touch in order, and the features."""

    points: tuple[PlanPoint, ...]
    features: tuple[Feature, ...] = ()
    part: str | None = None  # the plan's ``part`` mesh (relative to the plan's folder)
    source: str = "<memory>"
    standoff_mm: float = 5.0
    max_travel_mm: float = 10.0

    def feature(self, name: str) -> Feature:
        for f in self.features:
            if f.name == name:
                return f
        raise KeyError(name)


# ------------------------------------------------------------------------------- parsing


def _unit(t: TomlTable, name: str, default: Any = None) -> F64 | None:
    if default is None and name not in t.data:
        return None
    v = np.array(t.vector3(name, 1e6, default if default is not None else (0.0, 0.0, 0.0)))
    n = float(np.linalg.norm(v))
    if n < 1e-9:
        raise t.fail(name, "must be a non-zero vector")
    return v / n


def _point3(t: TomlTable, name: str) -> F64:
    if name not in t.data:
        raise t.fail(name, "missing (required)")
    return np.array(t.vector3(name, BOUND_MM, (0.0, 0.0, 0.0)))


def _finite_number(x: Any) -> bool:
    return not isinstance(x, bool) and isinstance(x, int | float) and math.isfinite(x)


def _tolerance(t: TomlTable, name: str, default: Tolerance | None = None) -> Tolerance | None:
    """``name = 0.05`` (+-) or ``name = [lo, hi]``; absent: ``default``."""
    if name not in t.data:
        return default
    v = t.data.pop(name)
    if not isinstance(v, bool) and isinstance(v, int | float):
        if not math.isfinite(v) or v <= 0:
            raise t.fail(name, f"must be a positive number or [lo, hi], got {v!r}")
        return Tolerance.symmetric(float(v))
    if (
        isinstance(v, list)
        and len(v) == 2
        and all(not isinstance(x, bool) and isinstance(x, int | float) for x in v)
        and all(math.isfinite(x) for x in v)
        and v[0] < v[1]
    ):
        return Tolerance(float(v[0]), float(v[1]))
    raise t.fail(name, f"must be a positive number (+-) or [lo, hi] with lo < hi, got {v!r}")


def _limit(t: TomlTable, name: str) -> Tolerance | None:
    """A one-sided limit (flatness, roundness, position: at most this); absent: None."""
    if name not in t.data:
        return None
    return Tolerance(0.0, t.number(name, 0.0, 1000.0, lo_open=True))


def ring_points(
    center: F64, axis: F64, diameter: float, depths: list[float], count: int, start_deg: float,
    kind: str,
) -> tuple[F64, F64]:  # fmt: skip
    """The touches of a circle or cylinder: ``count`` per depth, evenly spaced about ``axis``
    from ``start_deg`` (measured from the part's +x projected on the plane normal to the axis;
    +y where the axis is along x), each ring ``depth`` below ``center`` along ``-axis``.
    Returns the points on the nominal surface and their outward normals (towards the axis for
    a hole, away from it for a boss), ``(len(depths) * count, 3)`` each."""
    a = axis / np.linalg.norm(axis)
    ref = np.array([1.0, 0.0, 0.0]) if abs(a[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    u = ref - (ref @ a) * a
    u /= np.linalg.norm(u)
    v = np.cross(a, u)
    ang = np.radians(start_deg + 360.0 * np.arange(count) / count)
    radial = np.cos(ang)[:, None] * u + np.sin(ang)[:, None] * v
    pts, normals = [], []
    for d in depths:
        pts.append(center - d * a + 0.5 * diameter * radial)
        normals.append(-radial if kind == "hole" else radial)
    return np.vstack(pts), np.vstack(normals)


def _check_on_surface(
    query: SurfaceQuery | None, pts: F64, names: list[str], source: str
) -> F64 | None:
    """The surface normals at ``pts`` from the mesh; an error naming the first point that is
    farther than :data:`ON_SURFACE_MM` from it. None without a mesh."""
    if query is None or len(pts) == 0:
        return None
    cp, normals = query(pts)
    dist = np.linalg.norm(cp - pts, axis=1)
    bad = np.flatnonzero(dist > ON_SURFACE_MM)
    if bad.size:
        i = int(bad[0])
        p = ", ".join(f"{x:g}" for x in pts[i])
        raise ConfigError(
            f"{source}: point {names[i]!r} at [{p}] is {dist[i]:.3f} mm from the part's CAD"
            f" surface (at most {ON_SURFACE_MM:g} mm): is this the plan for this part?"
        )
    return normals


def parse_plan(
    text: str, source: str = "<memory>", query: SurfaceQuery | None = None
) -> InspectionPlan:
    """A plan from its TOML ``text``. ``query``: the CAD mesh's closest points and normals
    (part frame); with it every point is checked to lie on the surface and a point without a
    ``normal`` takes the mesh's; without it every point needs its ``normal``. A bad key or
    value is one :class:`ConfigError` line naming the file and the key."""
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{source}: TOML syntax error: {exc}") from None
    top = TomlTable(data, source, "", PLAN_DOC)
    part = top.data.pop("part", None)
    if part is not None and (not isinstance(part, str) or not part):
        raise top.fail("part", f"must be a path (string), got {part!r}")
    default_tol = _tolerance(top, "tolerance_mm")
    standoff = top.number("standoff_mm", 0.0, 200.0, lo_open=True, default=5.0)
    travel = top.number("max_travel_mm", 0.0, 200.0, lo_open=True, default=10.0)
    raw_points = top.data.pop("point", [])
    raw_features = top.data.pop("feature", [])
    top.finish()
    for key, raw in (("point", raw_points), ("feature", raw_features)):
        if not isinstance(raw, list) or not all(isinstance(x, dict) for x in raw):
            raise ConfigError(f"{source}: {key}: must be an array of tables ([[{key}]])")
    if not raw_points and not raw_features:
        raise ConfigError(f"{source}: no [[point]] and no [[feature]]: nothing to inspect")

    names: list[str] = []
    ats: list[F64] = []
    normals: list[F64 | None] = []
    tols: list[Tolerance | None] = []
    owner: list[str | None] = []
    features: list[Feature] = []

    def add(
        name: str, at: F64, normal: F64 | None, tol: Tolerance | None, feat: str | None
    ) -> None:
        if name in names:
            raise ConfigError(f"{source}: two points are named {name!r}")
        names.append(name)
        ats.append(at)
        normals.append(normal)
        tols.append(tol)
        owner.append(feat)

    for i, raw in enumerate(raw_points):
        t = TomlTable(raw, source, f"point[{i}]", PLAN_DOC)
        name = t.string("name") if "name" in t.data else f"p{i + 1}"
        at = _point3(t, "at")
        normal = _unit(t, "normal")
        tol = _tolerance(t, "tolerance_mm", default_tol)
        t.finish()
        add(name, at, normal, tol, None)

    feature_names: set[str] = set()
    for i, raw in enumerate(raw_features):
        t = TomlTable(raw, source, f"feature[{i}]", PLAN_DOC)
        name = t.string("name")
        if name in feature_names:
            raise t.fail("name", f"two features are named {name!r}")
        feature_names.add(name)
        kind = t.string("type", FITTED + RELATIONS)
        tol = _tolerance(t, "tolerance_mm", default_tol)
        if kind == "plane":
            pts = np.asarray(t.points3("points", 3, BOUND_MM), dtype=float)
            normal = _unit(t, "normal")
            lim = _limit(t, "flatness_tol_mm")
            t.finish()
            own = tuple(f"{name}-{k + 1}" for k in range(len(pts)))
            for pn, p in zip(own, pts, strict=True):
                add(pn, p, normal, tol, name)
            flat = {} if lim is None else {"form": lim}
            features.append(Feature(name, kind, own, tolerances=flat))
        elif kind in ("circle", "cylinder"):
            hole = t.string("kind", ("hole", "boss"))
            center = _point3(t, "center")
            axis = _unit(t, "axis", (0.0, 0.0, 1.0))
            assert axis is not None
            dia = t.number("diameter_mm", 0.0, 2000.0, lo_open=True)
            depths = t.data.pop("depths_mm", None)
            if (
                not isinstance(depths, list)
                or not depths
                or not all(_finite_number(d) for d in depths)
            ):
                raise t.fail("depths_mm", "must be a non-empty list of numbers (mm along -axis)")
            need = 2 if kind == "cylinder" else 1
            if len(set(depths)) < need:
                raise t.fail("depths_mm", f"a {kind} needs {need} different depth(s), got {depths}")
            count = t.integer("count", 3, 360) if "count" in t.data else 8
            start = t.number("start_deg", -360.0, 360.0, default=0.0)
            tolerances: dict[str, Tolerance] = {}
            d_tol = _tolerance(t, "diameter_tol_mm")
            if d_tol is not None:
                tolerances["diameter"] = d_tol
            for key, q in (("position_tol_mm", "position"), ("form_tol_mm", "form")):
                lim = _limit(t, key)
                if lim is not None:
                    tolerances[q] = lim
            t.finish()
            pts, nrm = ring_points(
                center, axis, dia, [float(d) for d in depths], count, start, hole
            )
            own = tuple(f"{name}-{k + 1}" for k in range(len(pts)))
            for pn, p, n in zip(own, pts, nrm, strict=True):
                add(pn, p, n, tol, name)
            features.append(
                Feature(name, kind, own, hole, center, axis, dia, tolerances=tolerances)
            )
        else:
            between = t.data.pop("between", None)
            if (
                not isinstance(between, list)
                or len(between) != 2
                or not all(isinstance(b, str) and b for b in between)
                or between[0] == between[1]
            ):
                raise t.fail("between", 'must name two different features: ["a", "b"]')
            unit = "deg" if kind == "angle" else "mm"
            nominal = t.number(f"nominal_{unit}", -1e6, 1e6)
            tolerance = _tolerance(t, f"tol_{unit}")
            t.finish()
            tolerances = {} if tolerance is None else {kind: tolerance}
            features.append(
                Feature(
                    name,
                    kind,
                    between=(between[0], between[1]),
                    nominal=nominal,
                    tolerances=tolerances,
                )
            )

    by_name = {f.name: f for f in features}
    for f in features:
        if f.between is None:
            continue
        for b in f.between:
            if b not in by_name:
                raise ConfigError(
                    f"{source}: feature {f.name!r}: between names {b!r}, not a feature of the plan"
                )
            other = by_name[b].type
            want = ("plane",) if f.type in ("step", "angle") else ("circle", "cylinder")
            if other not in want:
                raise ConfigError(
                    f"{source}: feature {f.name!r} ({f.type}): {b!r} is a {other}, it needs a"
                    f" {' or '.join(want)}"
                )

    pts_arr = np.array(ats, dtype=float).reshape(-1, 3)
    mesh_normals = _check_on_surface(query, pts_arr, names, source)
    out: list[PlanPoint] = []
    for k, name in enumerate(names):
        n = normals[k]
        if n is None:
            if mesh_normals is None:
                raise ConfigError(f"{source}: point {name!r}: give its normal (no CAD mesh here)")
            n = mesh_normals[k]
        out.append(PlanPoint(name, pts_arr[k], np.asarray(n, dtype=float), tols[k], owner[k]))
    return InspectionPlan(tuple(out), tuple(features), part, source, standoff, travel)


# ----------------------------------------------------------------------- automatic points


def spread_points(candidates: F64, n: int, seed: int = 0) -> NDArray[np.int64]:
    """Indices of ``n`` of ``candidates`` ``(M, 3)`` spread out by farthest-point sampling
    (greedy: each next point is the one farthest from those chosen; the first is drawn with
    ``seed``). All of them when ``n >= M``."""
    m = len(candidates)
    if n >= m:
        return np.arange(m, dtype=np.int64)
    rng = np.random.default_rng(seed)
    chosen = np.empty(n, dtype=np.int64)
    chosen[0] = int(rng.integers(m))
    d = np.linalg.norm(candidates - candidates[chosen[0]], axis=1)
    for k in range(1, n):
        chosen[k] = int(np.argmax(d))
        d = np.minimum(d, np.linalg.norm(candidates - candidates[chosen[k]], axis=1))
    return chosen
