"""Performance tests after ASME B89.4.22 / ISO 10360-12, applied to a motorised arm by agreement.

Pure math: probing patterns (where to touch an artefact, from which direction, by which
route), the arm configurations of the single-point test, the tool-offset fit, and the
evaluation of what was measured; no I/O and no machine (the procedures that touch the artefacts
are in :mod:`aracmm.procedures`). B89.4.22 itself covers manually operated articulated arms; the
same artefacts and statistics are applied here to an automated one, which every report states.

Sphere test (effective diameter, B89.4.22 test A / ISO 10360-5 style): the ball centres of the
touches lie on a sphere of radius R + r (R the artefact's, r the probe's effective tip radius), so
the fitted sphere of the centres gives ``D = D_fit - 2 r``; ``P_Size = D - D_cal`` and
``P_Form`` is the range of the radial residuals. Per point, the paper's Table 2 "diameter
difference" is read as ``2 (|c_i - centre| - (R_cal + r))``: twice the point's radial deviation
from the calibrated sphere placed at the fitted centre.

Single-point articulation test (B89.4.22 test B): the same point measured from several arm
configurations. A touch probe cannot sit in a cone, so each measurement is the centre of a small
sphere (5 touches). Reported: L_Dia (diameter of the smallest sphere enclosing the centres),
``2 sigma`` (twice the sample standard deviation of the distances from the mean centre), the
largest deviation from the mean, and per-axis half ranges ``(max - min) / 2``. The paper's "+-"
figures are taken to be the largest deviation from the mean (a radius), see docs/metrology.md.

Volumetric test (B89.4.22 test C): a ball bar measured in many positions; length errors
``e = L_meas - L_cal``; reported: max |e|, range, ``2 RMS``; pass when max |e| <= MPE.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from aracmm import transforms as tf
from aracmm.errors import AracmmError
from aracmm.fitting import fit_sphere, min_enclosing_sphere

if TYPE_CHECKING:
    from aracmm.inspection.collision import ProbeBody

F64 = NDArray[np.float64]

METHOD_NOTE = (
    "ASME B89.4.22 covers manually operated articulated arm CMMs; its artefacts and statistics "
    "are applied here to an automated arm by agreement"
)

#: The paper's 9-point sphere pattern (Table 2), (latitude, longitude) in degrees. The table
#: prints the fourth 45-degree longitude as 90 again; -90 is meant (four points 90 deg apart).
PAPER_9: tuple[tuple[float, float], ...] = (
    (0, 0), (0, 90), (0, 180), (0, -90),
    (45, 0), (45, 90), (45, 180), (45, -90),
    (90, 0),
)  # fmt: skip

#: 25 points after ISO 10360-5: the pole, 4 at 67.5 deg, 8 at 45 deg, 4 at 22.5 deg, 8 on the
#: equator, each ring turned against the one above.
ISO_25: tuple[tuple[float, float], ...] = (
    ((90.0, 0.0),)
    + tuple((67.5, 45.0 + 90.0 * i) for i in range(4))
    + tuple((45.0, 22.5 + 45.0 * i) for i in range(8))
    + tuple((22.5, 90.0 * i) for i in range(4))
    + tuple((0.0, 22.5 + 45.0 * i) for i in range(8))
)

#: 5 points for locating a small sphere's centre (single-point and ball-bar tests): the pole and
#: four on the equator, 90 degrees apart.
CENTRE_5: tuple[tuple[float, float], ...] = ((90, 0), (0, 0), (0, 90), (0, 180), (0, -90))

PATTERNS = {"9": PAPER_9, "25": ISO_25, "5": CENTRE_5}


class MetrologyError(AracmmError):
    """Bad artefact parameters or too few measurements for a test."""


@dataclass(frozen=True)
class ProbePoint:
    """One touch of a pattern: the surface point, the unit outward normal there, the ball centre
    where the approach starts and where the search ends (mm)."""

    lat_deg: float
    lon_deg: float
    surface: F64
    normal: F64
    start: F64
    end: F64

    @property
    def approach(self) -> F64:
        return -self.normal


def sphere_pattern(
    center: ArrayLike,
    diameter: float,
    tip_radius: float,
    pattern: str = "9",
    *,
    azimuth_deg: float = 0.0,
    standoff: float = 5.0,
    overtravel: float = 3.0,
) -> list[ProbePoint]:
    """Touches on a sphere, each approached along the surface normal towards the centre.

    Latitude 90 is the top (+z); longitude 0 points along ``azimuth_deg`` from the base +x axis.
    The approach starts with the ball ``standoff`` mm off the surface and searches ``overtravel``
    mm past it.
    """
    if not math.isfinite(diameter) or diameter <= 0:
        raise MetrologyError(f"--diameter must be a positive length in mm, got {diameter:g}")
    if pattern not in PATTERNS:
        raise MetrologyError(f"--pattern must be one of {', '.join(PATTERNS)}, got {pattern!r}")
    if standoff <= 0 or overtravel <= 0:
        raise MetrologyError("standoff and overtravel must be positive (mm)")
    c = np.asarray(center, dtype=float).reshape(3)
    if not np.all(np.isfinite(c)):
        raise MetrologyError("--center must be three finite numbers (mm)")
    r_sph = diameter / 2.0
    out = []
    for lat, lon in PATTERNS[pattern]:
        la, lo = math.radians(lat), math.radians(lon + azimuth_deg)
        n = np.array([math.cos(la) * math.cos(lo), math.cos(la) * math.sin(lo), math.sin(la)])
        surf = c + r_sph * n
        start = surf + (tip_radius + standoff) * n
        end = surf + (tip_radius - overtravel) * n
        out.append(ProbePoint(lat, lon, surf, n, start, end))
    return out


@dataclass(frozen=True)
class SphereTestResult:
    center: F64
    diameter: float  # tip-compensated, mm
    p_size: float  # D - D_cal
    p_form: float  # range of radial residuals
    rms: float
    point_diameter_diff: F64  # per touch: 2 * radial deviation from the calibrated sphere
    n_points: int
    tip_radius: float
    calibrated_diameter: float


def evaluate_sphere(
    centres: ArrayLike, calibrated_diameter: float, tip_radius: float
) -> SphereTestResult:
    """The sphere test from the ball centres of the touches ``(n, 3)`` (n >= 4)."""
    c = np.asarray(centres, dtype=float)
    if c.ndim != 2 or c.shape[0] < 4:
        raise MetrologyError(f"the sphere test needs at least 4 touches, got {len(c)}")
    fit = fit_sphere(c)
    d = fit.diameter - 2.0 * tip_radius
    radial = np.linalg.norm(c - fit.center, axis=1) - (calibrated_diameter / 2.0 + tip_radius)
    return SphereTestResult(
        fit.center,
        d,
        d - calibrated_diameter,
        fit.form,
        fit.rms,
        2.0 * radial,
        len(c),
        tip_radius,
        calibrated_diameter,
    )


@dataclass(frozen=True)
class PointTestResult:
    mean: F64
    l_dia: float
    two_sigma: float
    max_dev: float
    half_range_xyz: F64
    n: int


def evaluate_point(centres: ArrayLike) -> PointTestResult:
    """The single-point articulation test from ``(n, 3)`` measured centres (n >= 2)."""
    c = np.asarray(centres, dtype=float)
    if c.ndim != 2 or c.shape[0] < 2:
        raise MetrologyError(f"the single-point test needs at least 2 measurements, got {len(c)}")
    mean = c.mean(axis=0)
    dev = np.linalg.norm(c - mean, axis=1)
    _, r_enc = min_enclosing_sphere(c)
    two_sigma = 2.0 * math.sqrt(float(np.sum(dev**2)) / (len(c) - 1))
    return PointTestResult(
        mean, 2.0 * r_enc, two_sigma, float(dev.max()), 0.5 * np.ptp(c, axis=0), len(c)
    )


@dataclass(frozen=True)
class VolumetricResult:
    errors: F64  # L_meas - L_cal per position, mm
    max_abs: float
    range: float
    two_rms: float
    mpe: float
    passed: bool


def evaluate_ballbar(
    centres_a: ArrayLike, centres_b: ArrayLike, calibrated_length: float, mpe: float
) -> VolumetricResult:
    """Length errors of a ball bar from the two spheres' centres ``(m, 3)`` each."""
    a = np.asarray(centres_a, dtype=float)
    b = np.asarray(centres_b, dtype=float)
    if a.shape != b.shape or a.ndim != 2 or len(a) < 1:
        raise MetrologyError("the ball bar test needs matching pairs of sphere centres")
    if not calibrated_length > 0 or not mpe > 0:
        raise MetrologyError("the calibrated length and the MPE must be positive (mm)")
    e = np.linalg.norm(b - a, axis=1) - calibrated_length
    max_abs = float(np.max(np.abs(e)))
    return VolumetricResult(
        e, max_abs, float(np.ptp(e)), 2.0 * math.sqrt(float(np.mean(e**2))), mpe, max_abs <= mpe
    )


def parse_bar_positions(text: str, source: str = "<positions>") -> F64:
    """Ball-bar positions from CSV text: one row per position, ``ax, ay, az, bx, by, bz`` (mm,
    the nominal centres of the bar's two balls), comma or white-space separated; ``#`` starts a
    comment; a first row that is not numbers is a header. Returns ``(m, 2, 3)``."""
    rows: list[list[float]] = []
    seen_data = False
    for n, raw in enumerate(text.splitlines(), 1):
        line = raw.split("#", 1)[0].strip()
        if not line:
            continue
        fields = [f for f in line.replace(",", " ").split() if f]
        try:
            values = [float(f) for f in fields]
        except ValueError:
            if not seen_data and not rows:
                seen_data = True  # the header
                continue
            raise MetrologyError(f"{source}: line {n}: not numbers: {raw.strip()[:60]!r}") from None
        seen_data = True
        if len(values) != 6:
            raise MetrologyError(
                f"{source}: line {n}: need 6 numbers (ax ay az bx by bz), got {len(values)}"
            )
        if not all(math.isfinite(v) for v in values):
            raise MetrologyError(f"{source}: line {n}: numbers must be finite")
        rows.append(values)
    if not rows:
        raise MetrologyError(f"{source}: no ball-bar positions")
    return np.array(rows, dtype=float).reshape(-1, 2, 3)


def format_bar_positions(bars: ArrayLike) -> str:
    """``(m, 2, 3)`` ball-bar positions as the CSV :func:`parse_bar_positions` reads (a header,
    then ``ax,ay,az,bx,by,bz`` per row, mm to 6 decimals)."""
    rows = np.asarray(bars, dtype=float).reshape(-1, 6)
    return "ax,ay,az,bx,by,bz\n" + "".join(",".join(f"{v:.6f}" for v in r) + "\n" for r in rows)


# ------------------------------------------------------------ tool offset, configurations, routes


@dataclass(frozen=True)
class ToolQualification:
    """The ball centre's correction in the flange frame from sphere centres measured at several
    tool orientations: ``delta`` (mm) is to be added to the tool position the host used."""

    delta: F64
    center: F64  # the sphere centre consistent with the corrected tool, base frame
    residuals: F64  # (k, 3) what is left of the centres' scatter after the correction
    observable: NDArray[np.bool_]  # (3,) flange axes the orientations could resolve
    rank: int


def fit_tool_offset(centres: ArrayLike, flange_rotations: ArrayLike) -> ToolQualification:
    """Solve ``c_k = c - R_k delta`` for the tool correction ``delta`` (flange frame).

    A sphere centre measured with the tool thought to be at ``t`` while it really is at
    ``t + delta`` comes out shifted by ``-R_k delta`` (``R_k`` the flange's rotation while
    measuring). Orientations that differ only by turns about one axis (J6 spins with the probe
    pointing down) cannot see ``delta`` along that axis: it moves every measurement alike. That
    component is left at zero (the minimum-norm solution of the differences) and reported as not
    observable.
    """
    c = np.asarray(centres, dtype=float)
    r = np.asarray(flange_rotations, dtype=float)
    if c.ndim != 2 or c.shape[1] != 3 or r.shape != (len(c), 3, 3) or len(c) < 2:
        raise MetrologyError("the tool offset needs sphere centres at two or more orientations")
    d = (r[1:] - r[0]).reshape(-1, 3)  # (c_k - c_0) = -(R_k - R_0) delta
    rhs = -(c[1:] - c[0]).reshape(-1)
    u, sv, vt = np.linalg.svd(d, full_matrices=False)
    keep = sv > 1e-3 * max(float(sv[0]), 1e-12)
    delta = vt[keep].T @ ((u[:, keep].T @ rhs) / sv[keep])
    observable = np.abs(vt[keep]).max(axis=0) > 0.5 if keep.any() else np.zeros(3, dtype=bool)
    centre_k = c + np.einsum("kij,j->ki", r, delta)
    centre = centre_k.mean(axis=0)
    return ToolQualification(delta, centre, centre_k - centre, observable, int(keep.sum()))


def _rot(axis: int, deg: float) -> F64:
    a = math.radians(deg)
    c, s = math.cos(a), math.sin(a)
    i, j = [(1, 2), (2, 0), (0, 1)][axis]
    m = np.eye(3)
    m[i, i], m[i, j], m[j, i], m[j, j] = c, -s, s, c
    return m


@dataclass(frozen=True)
class ArmConfiguration:
    """One way of holding the probe for the single-point test: the tool orientation (base
    frame), the IK branch, and a name saying what is different about it."""

    name: str
    rotation: F64
    branch: int


#: (name, tilt axis in the probe-down frame (0 x, 1 y) or -1, tilt deg, spin about the probe
#: axis deg), in the order they are picked. The probe-down frame's x axis points back at the
#: base, so a turn about y tips the probe's tip towards or away from the base; the probe axis
#: points down, against the flange's z, so a spin s turns J6 by -s.
ORIENTATIONS: tuple[tuple[str, int, float, float], ...] = (
    ("down", -1, 0.0, 0.0),
    ("down, J6 -90", -1, 0.0, 90.0),
    ("down, J6 +90", -1, 0.0, -90.0),
    ("tilted 20, tip towards the base", 1, 20.0, 0.0),
    ("tilted 20, tip away from the base", 1, -20.0, 0.0),
    ("tilted 20, tip to the left", 0, 20.0, 0.0),
    ("tilted 20, tip to the right", 0, -20.0, 0.0),
    ("down, J6 -135", -1, 0.0, 135.0),
    ("down, J6 +135", -1, 0.0, -135.0),
    ("tilted 20, tip towards the base, J6 -90", 1, 20.0, 90.0),
)


def orientation_rotation(
    position: ArrayLike, tilt_axis: int, tilt_deg: float, spin_deg: float
) -> F64:
    """The tool rotation (base frame) for an :data:`ORIENTATIONS` entry at ``position``."""
    base = tf.approach_poses(np.asarray(position, dtype=float)[None], (0.0, 0.0, -1.0))[0, :3, :3]
    tilt = np.eye(3) if tilt_axis < 0 else _rot(tilt_axis, tilt_deg)
    return base @ tilt @ _rot(2, spin_deg)


def sphere_route(
    points: list[ProbePoint],
    center: ArrayLike,
    diameter: float,
    tip_radius: float,
    *,
    find: bool = False,
) -> F64:
    """Every ball-centre position a pattern visits, ``(m, 3)``: the waypoints, each approach's
    start and end, and the point high over the sphere the tests travel between; with ``find``
    also those of :func:`aracmm.procedures.artefacts.find_sphere` (the pattern then measured
    around the centre found is checked as it goes: it is up to :func:`find_range` away)."""
    ways = plan_sphere_waypoints(points, center, diameter, tip_radius)
    where = [w for p, way in zip(points, ways, strict=True) for w in (*way, p.end)]
    if find:
        rng = find_range(diameter)
        c = np.asarray(center, dtype=float)
        rough = sphere_pattern(c, diameter, tip_radius, "5", standoff=rng, overtravel=rng)
        ways = plan_sphere_waypoints(rough, c, diameter, tip_radius, 5.0 + rng)
        where += [w for p, way in zip(rough, ways, strict=True) for w in (*way, p.end)]
    return np.array([*where, travel_top(center, diameter, tip_radius)])


def find_range(diameter: float) -> float:
    """How far (mm) :func:`aracmm.procedures.artefacts.find_sphere` finds a sphere from where
    it was said to be."""
    return min(max(diameter / 2.0, 3.0), 8.0)


def travel_top(
    center: ArrayLike, diameter: float, tip_radius: float, clearance: float = 30.0
) -> F64:
    """The ball centre high over a sphere, where the tests change orientation or leave."""
    return np.asarray(center, dtype=float) + [0.0, 0.0, diameter / 2 + tip_radius + clearance]


def point_test_configurations(
    kin: Any,
    center: ArrayLike,
    diameter: float,
    tip_radius: float,
    n: int = 8,
    pattern: str = "5",
) -> tuple[list[ArmConfiguration], list[str]]:
    """Up to ``n`` arm configurations that can each probe the whole ``pattern`` on a sphere:
    first every :data:`ORIENTATIONS` entry with the branch nearest the rest pose, then the
    same orientations on their other valid branches. Returns the configurations and, for
    the orientations that cannot, why not (one line each)."""
    from aracmm import kinematics as K

    c = np.asarray(center, dtype=float)
    pts = sphere_pattern(c, diameter, tip_radius, pattern)
    where = sphere_route(pts, c, diameter, tip_radius)
    first: list[ArmConfiguration] = []
    more: list[ArmConfiguration] = []
    why: list[str] = []
    for name, axis, tilt, spin in ORIENTATIONS:
        rot = orientation_rotation(c, axis, tilt, spin)
        poses = tf.oriented_poses(where, rot)
        res = K.ik(kin, poses)
        valid = np.asarray(res.valid.all(axis=0), dtype=bool)
        if not valid.any():
            i = int(np.argmin(res.ok))
            why.append(f"{name}: " + K.explain_failure(kin, res, i, list(map(float, where[i]))))
            continue
        top = K.ik(kin, poses[-1:])
        pick = (
            int(top.branch[0]) if top.ok[0] and valid[int(top.branch[0])] else int(np.argmax(valid))
        )
        first.append(ArmConfiguration(name, rot, pick))
        for b in np.flatnonzero(valid):
            if b != pick:
                more.append(ArmConfiguration(f"{name}, {K.BRANCH_NAMES[b]}", rot, int(b)))
    return (first + more)[:n], why


def plan_sphere_waypoints(
    points: list[ProbePoint],
    center: ArrayLike,
    diameter: float,
    tip_radius: float,
    clearance: float = 5.0,
) -> list[tuple[F64, F64, F64]]:
    """Per touch, where the ball travels before its approach: ``(above, outside, start)``.

    The probe keeps pointing down and touches along the normal (a lateral touch on the equator,
    as a touch-trigger probe allows). It travels at a safe height over the sphere (``above``),
    descends outside the sphere's silhouette (``outside``: the start pushed out horizontally to
    the silhouette's radius plus the ball and ``clearance``; a vertical descent straight onto a
    45-degree start would hit the sphere), then goes in to the approach start.
    """
    c = np.asarray(center, dtype=float)
    r_sph = diameter / 2.0
    safe_z = c[2] + r_sph + tip_radius + clearance
    ring = r_sph + tip_radius + clearance
    out = []
    for p in points:
        nh = np.array([p.normal[0], p.normal[1], 0.0])
        nn = float(np.linalg.norm(nh))
        if nn < 1e-9:
            xy = p.start[:2]
        else:
            xy = c[:2] + max(ring, float(np.linalg.norm(p.start[:2] - c[:2]))) * nh[:2] / nn
        outside = np.array([xy[0], xy[1], max(p.start[2], c[2])])
        above = np.array([xy[0], xy[1], max(safe_z, p.start[2])])
        out.append((above, outside, p.start.copy()))
    return out


def joint_path_probe_clearance(
    kin: Any,
    q_from: ArrayLike,
    q_to: ArrayLike,
    spheres: ArrayLike,
    body: ProbeBody,
    *,
    spacing_mm: float = 2.0,
    max_samples: int = 4096,
) -> float:
    """Least clearance (mm) of the whole probe
    (:func:`aracmm.inspection.collision.probe_sphere_clearance`) from any of
    ``spheres`` along the joint-interpolated move ``q_from -> q_to``, sampled so that no point
    of the probe's axes moves more than ``spacing_mm`` between two samples (at most
    ``max_samples``): what a move can miss lies within half that of a sample."""
    from aracmm import kinematics as K
    from aracmm.inspection.collision import probe_sphere_clearance

    a = np.asarray(q_from, dtype=float)
    b = np.asarray(q_to, dtype=float)

    def poses(n: int) -> F64:
        s = np.linspace(0.0, 1.0, n)[:, None]
        return np.asarray(K.fk(kin, a + s * (b - a)), dtype=float)

    n = 33
    p = poses(n)
    ea, eb = body.segments_at(p)
    ends = np.concatenate([ea, eb], axis=1)  # (n, 6, 3)
    step = float(np.linalg.norm(np.diff(ends, axis=0), axis=-1).max()) if n > 1 else 0.0
    want = int(min(max_samples, max(n, math.ceil((n - 1) * step / spacing_mm) + 1)))
    if want > n:
        p = poses(want)
    return float(probe_sphere_clearance(body, p, spheres).min())
