"""Evaluating an inspection: per-point deviations along the CAD normals, the plan's features
fitted with :mod:`aracmm.fitting`, and the report's dictionary. Pure math, part frame, mm.

A touch measures the ball centre ``c``; at the nominal point ``p`` with unit outward normal
``n``, the surface's deviation along the normal is ``(c - p) . n - r`` (``r``: the effective tip
radius; positive: material outside the nominal surface). Features are fitted to the ball
centres where the offset is exact for the shape (a circle or cylinder of centres has the radius
of the surface plus or minus ``r``; a plane of centres is the surface moved by ``r``), and to the
compensated points ``c - r n`` for planes (the same plane, with the nominal normals).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from aracmm.fitting import FitError, fit_circle, fit_cylinder, fit_plane
from aracmm.inspection.plan import Feature, InspectionPlan, PlanPoint, Tolerance

F64 = NDArray[np.float64]

STATUSES = ("ok", "out", "missing", "failed", "skipped")


@dataclass(frozen=True)
class PointResult:
    """One point of the plan after the run: the ball centre measured (part frame; None when
    not measured), the deviation along the normal (mm), and ``status``: ok / out (of its
    tolerance) / missing (no contact in the search) / failed / skipped (not run)."""

    point: PlanPoint
    centre: F64 | None
    deviation: float | None
    status: str
    note: str = ""


@dataclass(frozen=True)
class FeatureRow:
    """One reported quantity of a feature (a feature gives one or more rows)."""

    feature: str
    type: str
    quantity: str
    nominal: float | None
    measured: float | None
    tolerance: Tolerance | None
    unit: str = "mm"
    points: int = 0
    note: str = ""

    @property
    def deviation(self) -> float | None:
        if self.measured is None or self.nominal is None:
            return None
        return self.measured - self.nominal

    @property
    def passed(self) -> bool | None:
        dev = self.deviation
        if dev is None or self.tolerance is None:
            return None
        return self.tolerance.contains(dev)

    def to_dict(self) -> dict[str, Any]:
        return {
            "name": self.feature,
            "type": self.type,
            "quantity": self.quantity,
            "nominal": self.nominal,
            "measured": self.measured,
            "deviation": self.deviation,
            "tolerance": None if self.tolerance is None else self.tolerance.as_list(),
            "unit": self.unit,
            "pass": self.passed,
            "points": self.points,
            "note": self.note,
        }


def deviation(centre: F64, point: PlanPoint, tip_radius: float) -> float:
    """The surface's deviation along the point's outward normal (mm)."""
    return float((np.asarray(centre) - point.at) @ point.normal - tip_radius)


def point_result(
    point: PlanPoint, centre: F64 | None, tip_radius: float, status: str = "ok", note: str = ""
) -> PointResult:
    """The result of one touch: ``status`` ok becomes out when the deviation is outside the
    point's tolerance; without a centre the status is kept (missing, failed, skipped)."""
    if centre is None:
        if status == "ok":
            raise ValueError("a point measured ok needs its centre")
        return PointResult(point, None, None, status, note)
    dev = deviation(centre, point, tip_radius)
    if status == "ok" and point.tolerance is not None and not point.tolerance.contains(dev):
        status = "out"
    return PointResult(point, np.asarray(centre, dtype=float), dev, status, note)


# -------------------------------------------------------------------------------- features


@dataclass(frozen=True)
class _Fitted:
    """What a fitted feature gives its relations: a plane's point and oriented normal, or a
    circle's / cylinder's centre (on the axis, at the nominal centre's height) and axis."""

    point: F64
    direction: F64


def _measured(feature: Feature, results: dict[str, PointResult]) -> tuple[list[PlanPoint], F64]:
    rows = [results[n] for n in feature.points if n in results]
    good = [r for r in rows if r.centre is not None and r.status in ("ok", "out")]
    pts = [r.point for r in good]
    centres = np.array([r.centre for r in good], dtype=float).reshape(-1, 3)
    return pts, centres


def _row(f: Feature, quantity: str, nominal: float | None, measured: float | None, n: int,
         unit: str = "mm", note: str = "", tol_key: str | None = None) -> FeatureRow:  # fmt: skip
    tol = f.tolerances.get(tol_key or quantity)
    return FeatureRow(f.name, f.type, quantity, nominal, measured, tol, unit, n, note)


def _fit_feature(
    f: Feature, pts: list[PlanPoint], centres: F64, r: float
) -> tuple[list[FeatureRow], _Fitted | None]:
    n = len(pts)
    if f.type == "plane":
        contacts = centres - r * np.array([p.normal for p in pts]).reshape(-1, 3)
        fit = fit_plane(contacts)
        nominal_n = np.mean([p.normal for p in pts], axis=0)
        normal = fit.normal if fit.normal @ nominal_n >= 0 else -fit.normal
        rows = [_row(f, "flatness", 0.0, fit.form, n, tol_key="form")]
        return rows, _Fitted(fit.point, normal)
    assert f.center is not None and f.axis is not None and f.diameter is not None
    sign = 1.0 if f.kind == "hole" else -1.0
    axis = f.axis
    if f.type == "circle":
        circle = fit_circle(centres)
        centre, fitted_axis, radius, form = circle.center, circle.normal, circle.radius, circle.form
    else:
        cyl = fit_cylinder(centres, axis0=axis)
        centre, fitted_axis, radius, form = cyl.point, cyl.axis, cyl.radius, cyl.form
        # the axis point at the nominal centre's height
        centre = centre + ((f.center - centre) @ fitted_axis) * fitted_axis
    off = centre - f.center
    off = off - (off @ axis) * axis
    diameter = 2.0 * (radius + sign * r)
    tilt = math.degrees(math.acos(min(1.0, abs(float(fitted_axis @ axis)))))
    rows = [
        _row(f, "diameter", f.diameter, diameter, n),
        _row(f, "position", 0.0, float(np.linalg.norm(off)), n,
             note="distance of the fitted axis from the nominal one"),
        _row(f, "roundness" if f.type == "circle" else "cylindricity", 0.0, form, n,
             tol_key="form"),
        _row(f, "axis tilt", 0.0, tilt, n, unit="deg"),
    ]  # fmt: skip
    return rows, _Fitted(centre, fitted_axis if fitted_axis @ axis >= 0 else -fitted_axis)


def _nominal_fitted(f: Feature, plan: InspectionPlan) -> _Fitted | None:
    if f.type == "plane":
        pts = [p for p in plan.points if p.feature == f.name]
        return _Fitted(
            np.mean([p.at for p in pts], axis=0), np.mean([p.normal for p in pts], axis=0)
        )
    if f.center is not None and f.axis is not None:
        return _Fitted(f.center, f.axis)
    return None


def relation_value(f: Feature, a: _Fitted, b: _Fitted) -> float:
    """step: the height of ``a``'s plane over ``b``'s points along ``a``'s normal; distance:
    between the two centres, normal to ``a``'s axis; angle: between the normals (deg)."""
    if f.type == "step":
        return float((a.point - b.point) @ a.direction)
    if f.type == "distance":
        d = b.point - a.point
        return float(np.linalg.norm(d - (d @ a.direction) * a.direction))
    cos = float(a.direction @ b.direction) / float(
        np.linalg.norm(a.direction) * np.linalg.norm(b.direction)
    )
    return math.degrees(math.acos(max(-1.0, min(1.0, cos))))


def evaluate_features(
    plan: InspectionPlan, results: dict[str, PointResult], tip_radius: float
) -> list[FeatureRow]:
    """Every feature of the plan, fitted to its measured points (a feature short of points, or
    whose fit fails, gives its rows with no measured value and a note)."""
    rows: list[FeatureRow] = []
    fitted: dict[str, _Fitted | None] = {}
    for f in plan.features:
        if f.between is not None:
            continue
        pts, centres = _measured(f, results)
        need = {"plane": 3, "circle": 3, "cylinder": 5}[f.type]
        try:
            if len(pts) < need:
                raise FitError(f"{len(pts)} of {len(f.points)} points measured, {need} needed")
            got, fitted[f.name] = _fit_feature(f, pts, centres, tip_radius)
        except FitError as exc:
            fitted[f.name] = None
            note = str(exc).removeprefix("fit: ")
            form = {"plane": "flatness", "circle": "roundness"}.get(f.type, "cylindricity")
            qs = [form] if f.type == "plane" else ["diameter", "position", form]
            nominal = {"diameter": f.diameter}
            keys = {form: "form"}
            got = [
                _row(f, q, nominal.get(q, 0.0), None, len(pts), note=note, tol_key=keys.get(q, q))
                for q in qs
            ]
        rows.extend(got)
    for f in plan.features:
        if f.between is None:
            continue
        unit = "deg" if f.type == "angle" else "mm"
        a, b = (fitted.get(n) for n in f.between)
        if a is None or b is None:
            missing = [n for n in f.between if fitted.get(n) is None]
            rows.append(_row(f, f.type, f.nominal, None, 0, unit,
                             note=f"not measured: {', '.join(missing)}"))  # fmt: skip
            continue
        rows.append(_row(f, f.type, f.nominal, relation_value(f, a, b), 0, unit))
    return rows


def nominal_relations(plan: InspectionPlan) -> dict[str, float]:
    """Each relation's value on the plan's own nominal geometry (to check a plan's
    ``nominal_*`` against its points: a typo in a nominal shows as a large difference)."""
    out = {}
    for f in plan.features:
        if f.between is None:
            continue
        a, b = (_nominal_fitted(plan.feature(n), plan) for n in f.between)
        if a is not None and b is not None:
            out[f.name] = relation_value(f, a, b)
    return out


# -------------------------------------------------------------------------------- report


def _vec(v: Any) -> list[float] | None:
    return None if v is None else [float(x) for x in np.asarray(v).reshape(3)]


def report_points(results: list[PointResult], tip_radius: float) -> list[dict[str, Any]]:
    """The report's ``points`` (part frame): the measured surface point is the ball centre
    moved by the tip radius against the nominal normal."""
    out = []
    for res in results:
        p = res.point
        surf = None if res.centre is None else res.centre - tip_radius * p.normal
        out.append({
            "id": p.name,
            "feature": p.feature,
            "nominal": _vec(p.at),
            "normal": _vec(p.normal),
            "measured": _vec(surf),
            "deviation_mm": res.deviation,
            "tolerance_mm": None if p.tolerance is None else p.tolerance.as_list(),
            "status": res.status,
            "note": res.note,
        })  # fmt: skip
    return out


def summary(results: list[PointResult], rows: list[FeatureRow]) -> dict[str, Any]:
    """Counts by status, the largest deviation, and the features passed / failed."""
    out: dict[str, Any] = {s: sum(r.status == s for r in results) for s in STATUSES}
    devs = [abs(r.deviation) for r in results if r.deviation is not None]
    out["points"] = len(results)
    if devs:  # nothing measured: no largest deviation
        out["max_abs_deviation_mm"] = max(devs)
    out["features_pass"] = sum(r.passed is True for r in rows)
    out["features_fail"] = sum(r.passed is False for r in rows)
    out["features_unmeasured"] = sum(r.measured is None for r in rows)
    return out
