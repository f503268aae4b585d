"""Measuring the probe's trigger lag on the reference sphere (``aracmm qualify --lag-speeds``).

At a few places on the sphere's upper cap, the ball searches along the normal at each of the
speeds, several times from starts a fraction of a step apart (:func:`dither`). Each search's
trigger lies between the step states before and at its latch: an interval of the trigger's
offset along the approach, at the speed the tip was going (its speed in the latch's segment).
At one place the offset differs between speeds by the lag's extra travel only, and the
intervals of its searches fall differently against the step grid, so together they pin it
down far closer than a step; :func:`aracmm.trigger.fit_lag` fits the lag to all the places'
intervals (the method, and why it beats averaging: :mod:`aracmm.trigger`). Lengths in mm,
speeds in mm/s.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from aracmm.errors import AracmmError
from aracmm.machine import TRAVEL_SPEED_MM_S, Machine, check_reachable
from aracmm.metrology import ProbePoint, plan_sphere_waypoints
from aracmm.procedures.artefacts import travel_over
from aracmm.trigger import LagFit, TriggerLagError, fit_lag

F64 = NDArray[np.float64]

#: The fastest search a lag measurement makes (mm/s): faster, the arm's stop after the
#: trigger may outrun a touch probe's overtravel (docs/simulator.md: 2 mm, 400 mm/s^2 brake).
MAX_LAG_SPEED_MM_S = 40.0
#: The lag (s) beyond which a probe is not believed: 10 ms is 0.3 mm at 30 mm/s.
MAX_LAG_S = 0.01
#: How far (mm) each search runs at its full speed before it can meet the surface: the lag
#: wanted is the one at a steady speed.
RUN_UP_MM = 2.0


def parse_speeds(text: str) -> tuple[float, ...]:
    """``--lag-speeds``: two or more different speeds (mm/s) separated by commas, or
    ``none`` (empty: no lag measured)."""
    if text.strip().lower() == "none":
        return ()
    try:
        v = tuple(float(x) for x in text.split(",") if x.strip())
    except ValueError:
        raise AracmmError(
            f"--lag-speeds must be speeds in mm/s separated by commas, got {text!r}"
        ) from None
    if len(v) < 2 or not all(math.isfinite(x) and 0 < x <= MAX_LAG_SPEED_MM_S for x in v):
        raise AracmmError(
            f"--lag-speeds needs 2 or more speeds between 0 and {MAX_LAG_SPEED_MM_S:g} mm/s,"
            f" or 'none'; got {text!r}"
        )
    if max(v) - min(v) < 5.0:
        raise AracmmError("--lag-speeds: the speeds must span 5 mm/s or more")
    return v


def lag_places(center: ArrayLike, diameter: float, tip_radius: float, n: int) -> list[ProbePoint]:
    """``n`` places on the sphere's cap between 40 and 80 degrees of latitude, spread by the
    golden angle, each approached along its normal (an oblique approach moves several joints,
    whose steps interleave, so the states fall closer together along it than straight down),
    searching 2 mm past the surface; ``start`` is where the standoff is measured from (the
    ball touching)."""
    c = np.asarray(center, dtype=float).reshape(3)
    r = diameter / 2.0
    out = []
    z_lo, z_hi = math.sin(math.radians(40.0)), math.sin(math.radians(80.0))
    for i in range(n):
        z = z_hi - (z_hi - z_lo) * (i + 0.5) / n  # equal areas of the band
        lat = math.asin(z)
        lon = i * math.pi * (3.0 - math.sqrt(5.0))
        nrm = np.array([math.cos(lat) * math.cos(lon), math.cos(lat) * math.sin(lon), z])
        surf = c + r * nrm
        out.append(
            ProbePoint(
                math.degrees(lat), math.degrees(lon) % 360.0, surf, nrm,
                surf + tip_radius * nrm, surf + (tip_radius - 2.0) * nrm,
            )
        )  # fmt: skip
    return out


def dither(k: int, n: int) -> tuple[float, float, float]:
    """The ``k``-th of ``n`` start offsets (a low-discrepancy sequence): along the approach
    0-0.3 mm farther off, and across it -0.05-+0.05 mm both ways, so that each search's step
    states fall differently against the contact."""
    g1, g2 = 0.7548776662466927, 0.5698402909980532  # the plastic number's sequence
    return (
        0.3 * (k + 0.5) / n,
        0.1 * (((k + 1) * g1) % 1.0 - 0.5),
        0.1 * (((k + 1) * g2) % 1.0 - 0.5),
    )


@dataclass(frozen=True)
class LagSettings:
    """The lag measurement: the speeds (mm/s), the places on the cap, and the searches per
    speed at each place."""

    speeds_mm_s: tuple[float, ...]
    places: int = 6
    touches: int = 10

    def __post_init__(self) -> None:
        if not 1 <= self.places <= 50:
            raise AracmmError(f"--lag-places must be between 1 and 50, got {self.places}")
        if not 3 <= self.touches <= 100:
            raise AracmmError(f"--lag-touches must be between 3 and 100, got {self.touches}")

    def standoff(self, model: Any, speed: float, k: int) -> float:
        """Where the ``k``-th search at ``speed`` starts off the surface (mm): room to reach
        the speed at the tool's acceleration, :data:`RUN_UP_MM` more, and the dither."""
        accel = float(model.motion.tool_max_accel_mm_s2)
        return speed**2 / (2.0 * accel) + RUN_UP_MM + dither(k, self.touches)[0]


def _starts(p: ProbePoint, s: LagSettings, model: Any, speed: float) -> F64:
    """``(touches, 3)`` the searches' starts at place ``p`` and ``speed``."""
    n = p.normal
    e1 = np.cross(n, [0.0, 0.0, 1.0])
    e1 = e1 / np.linalg.norm(e1) if np.linalg.norm(e1) > 1e-9 else np.array([1.0, 0.0, 0.0])
    e2 = np.cross(n, e1)
    out = []
    for k in range(s.touches):
        _, a, b = dither(k, s.touches)
        out.append(p.start + s.standoff(model, speed, k) * n + a * e1 + b * e2)
    return np.array(out)


def check_lag(model: Any, center: ArrayLike, diameter: float, tip_radius: float,
              s: LagSettings) -> None:  # fmt: skip
    """Every place the lag touches go, reachable with the probe pointing down."""
    pts = lag_places(center, diameter, tip_radius, s.places)
    ways = plan_sphere_waypoints(pts, center, diameter, tip_radius)
    where = [w for p, way in zip(pts, ways, strict=True) for w in (*way, p.end)]
    where += [x for p in pts for v in s.speeds_mm_s for x in _starts(p, s, model, v)]
    check_reachable(model, np.array(where), "the trigger-lag touches")


@dataclass(frozen=True)
class LagResult:
    """The intervals measured and the fit: per search the offset's interval ``(lo, hi)`` (mm,
    from the place's start along the approach), the tip's speed at the latch (mm/s) and the
    place."""

    lo: F64
    hi: F64
    speed: F64
    place: F64
    fit: LagFit

    def to_dict(self) -> dict[str, Any]:
        f = self.fit
        return {
            "trigger_lag_s": f.lag_s,
            "trigger_lag_sd_s": f.lag_sd_s,
            "searches": f.n,
            "inconsistent": f.inconsistent,
            "noise_sigma_mm": f.sigma_mm,
            "speeds_mm_s": sorted({round(float(x), 1) for x in self.speed}),
            "median_bracket_mm": float(np.median(self.hi - self.lo)),
        }


def measure_lag(
    machine: Machine, center: ArrayLike, diameter: float, tip_radius: float, s: LagSettings,
    model: Any,
) -> LagResult:  # fmt: skip
    """Search each place at every speed from dithered starts and fit the lag (checked by
    :func:`check_lag` first, by the caller). Needs a machine that tells the states around a
    contact (:meth:`~aracmm.machine.ArmMachine.contact_bracket`)."""
    bracket = getattr(machine, "contact_bracket", None)
    if bracket is None:
        raise AracmmError("the trigger lag needs a machine that reports its step states")
    c = np.asarray(center, dtype=float)
    pts = lag_places(c, diameter, tip_radius, s.places)
    ways = plan_sphere_waypoints(pts, c, diameter, tip_radius)
    lo, hi, speed, place = [], [], [], []
    for j, (p, (above, outside, _)) in enumerate(zip(pts, ways, strict=True)):
        travel_over(machine, above, only_up=True, tol_mm=1e-9)
        if above[2] - outside[2] > 1e-9:
            machine.move(outside, TRAVEL_SPEED_MM_S)
        for v in s.speeds_mm_s:
            for start in _starts(p, s, model, v):
                machine.move(start, TRAVEL_SPEED_MM_S)
                machine.probe(p.end, v)
                x_before, x_latched, way = bracket()
                lo.append(float(way @ (x_before - p.start)))
                hi.append(float(way @ (x_latched - p.start)))
                speed.append(float(getattr(machine, "contact_speed_mm_s", v)))
                place.append(j)
        machine.move(p.start + 5.0 * p.normal, TRAVEL_SPEED_MM_S)
    try:
        fit = fit_lag(lo, hi, speed, place)
    except TriggerLagError as exc:
        raise AracmmError(str(exc)) from None
    if not -MAX_LAG_S < fit.lag_s < MAX_LAG_S:
        raise AracmmError(
            f"the trigger lag came out at {fit.lag_s * 1e3:.2f} ms, beyond what a touch probe"
            " does: check that the sphere is fixed and the probe's stylus tight"
        )
    return LagResult(np.array(lo), np.array(hi), np.array(speed), np.array(place), fit)
