"""The sphere test (effective diameter, ``aracmm asme-test sphere``): touch a reference sphere
along its normals with the probe pointing down, fit, report size and form.

:func:`check_sphere` checks every place the ball will go before any motion;
:func:`touch_sphere` touches the pattern (around the centre :func:`find_sphere` finds first,
with ``find``), also for :mod:`~aracmm.procedures.qualify`; :func:`run_sphere` is the test.
The evaluation is :func:`aracmm.metrology.evaluate_sphere`. Lengths in mm.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from aracmm.errors import AracmmError
from aracmm.machine import TRAVEL_SPEED_MM_S, Machine, ProbeMissed, check_reachable
from aracmm.metrology import (
    METHOD_NOTE,
    ProbePoint,
    SphereTestResult,
    evaluate_sphere,
    plan_sphere_waypoints,
    sphere_pattern,
    sphere_route,
)
from aracmm.procedures.artefacts import (
    TOUCH_SPEED_MM_S,
    find_sphere,
    run_sphere_pattern,
    sphere_missed,
)

F64 = NDArray[np.float64]

__all__ = [
    "TOUCH_SPEED_MM_S", "SphereResult", "SphereSettings", "check_sphere", "run_sphere",
    "touch_sphere",
]  # fmt: skip


@dataclass(frozen=True)
class SphereSettings:
    """A pattern on a sphere: the nominal centre and calibrated diameter (mm), the tip radius
    the touches are planned with (mm), the pattern ("9" or "25"), the pattern's longitude 0
    (deg from the base +x), the measuring touch speed (mm/s), whether to find the sphere
    first (:func:`~aracmm.procedures.artefacts.find_sphere`), and whether the measuring touches
    are vernier touches."""

    model: Any
    center_mm: tuple[float, float, float]
    diameter_mm: float
    tip_radius_mm: float
    pattern: str = "9"
    azimuth_deg: float = 0.0
    touch_speed_mm_s: float = TOUCH_SPEED_MM_S
    find: bool = False
    vernier: bool = False

    def points(self, center: Any = None) -> list[ProbePoint]:
        """The pattern's touches around ``center`` (default the nominal centre)."""
        c = np.asarray(self.center_mm if center is None else center, dtype=float)
        return sphere_pattern(
            c, self.diameter_mm, self.tip_radius_mm, self.pattern, azimuth_deg=self.azimuth_deg
        )


def check_sphere(s: SphereSettings) -> None:
    """The pattern valid, the touch speed positive, and every place the ball will go
    (waypoints and search ends; with ``find`` also the search for the sphere) reachable with
    the probe pointing down; or an error, before any motion."""
    c = np.asarray(s.center_mm, dtype=float)
    pts = s.points()
    if not s.touch_speed_mm_s > 0:
        raise AracmmError(f"--touch-speed must be positive, got {s.touch_speed_mm_s:g}")
    ways = plan_sphere_waypoints(pts, c, s.diameter_mm, s.tip_radius_mm)
    where = [w for p, way in zip(pts, ways, strict=True) for w in (*way, p.end)]
    labels = [f"lat {p.lat_deg:g} lon {p.lon_deg:g}" for p in pts for _ in range(4)]
    check_reachable(s.model, np.array(where), "the pattern", labels=labels)
    if s.find:
        d, r = s.diameter_mm, s.tip_radius_mm
        route = sphere_route(sphere_pattern(c, d, r, "5"), c, d, r, find=True)
        check_reachable(s.model, route, "the search for the sphere (--find)")


def touch_sphere(machine: Machine, s: SphereSettings) -> tuple[list[ProbePoint], F64, F64]:
    """Travel to the first touch's start (from anywhere), find the sphere if asked, touch the
    pattern: ``(points, ball centres (n, 3), the centre the pattern went around)``. A search
    that finds nothing says the sphere is not where it was said to be."""
    c = np.asarray(s.center_mm, dtype=float)
    d, r = s.diameter_mm, s.tip_radius_mm
    pts = s.points()
    ways = plan_sphere_waypoints(pts, c, d, r)
    machine.travel(ways[0][0], TRAVEL_SPEED_MM_S)
    try:
        if s.find:
            c = find_sphere(machine, c, d, r)
            pts = s.points(c)
        centres = run_sphere_pattern(
            machine, pts, c, d, r, touch_speed=s.touch_speed_mm_s, vernier=s.vernier
        )
    except ProbeMissed as exc:
        raise sphere_missed(exc, find=s.find, diameter=s.diameter_mm) from None
    return pts, centres, c


@dataclass(frozen=True)
class SphereResult:
    """The sphere test: the touches and the evaluation (``to_dict``: the command's JSON)."""

    settings: SphereSettings
    points: tuple[ProbePoint, ...]
    centres: F64
    evaluation: SphereTestResult

    def table(self) -> list[dict[str, Any]]:
        """Per touch: latitude, longitude (deg), diameter difference (mm), ball centre."""
        res = self.evaluation
        return [
            {"latitude_deg": p.lat_deg, "longitude_deg": p.lon_deg,
             "diameter_diff_mm": float(dd), "centre": cc}
            for p, dd, cc in zip(self.points, res.point_diameter_diff, self.centres, strict=True)
        ]  # fmt: skip

    def to_dict(self) -> dict[str, Any]:
        s, res = self.settings, self.evaluation
        return {
            "method": METHOD_NOTE,
            "artefact": {"nominal_center": s.center_mm, "calibrated_diameter": s.diameter_mm},
            "tip_radius_mm": s.tip_radius_mm,
            "vernier": s.vernier,
            "pattern": s.pattern,
            "n_points": res.n_points,
            "center": res.center,
            "diameter": res.diameter,
            "p_size": res.p_size,
            "p_form": res.p_form,
            "rms": res.rms,
            "points": self.table(),
            "statistic": "P_Size = D_fit - 2 r_tip - D_cal; P_Form = max - min radial residual;"
            " per point: 2 x radial deviation from the calibrated sphere at the fitted centre",
        }


def run_sphere(machine: Machine, s: SphereSettings) -> SphereResult:
    """The sphere test (checked first: :func:`check_sphere`)."""
    check_sphere(s)
    pts, centres, _ = touch_sphere(machine, s)
    res = evaluate_sphere(centres, s.diameter_mm, s.tip_radius_mm)
    return SphereResult(s, tuple(pts), centres, res)
