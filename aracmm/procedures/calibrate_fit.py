"""The identification half of ``aracmm calibrate`` (:mod:`aracmm.procedures.calibrate`): the
measured touches of the identification poses to the error model, each touch weighted by its
own uncertainty (the step states that bracket its contact), validated on the held-out poses;
``--check``'s residuals. Pure (no I/O, no machine). Lengths in mm, angles in rad.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from aracmm import kinematics as K
from aracmm.calibration import identify as ident
from aracmm.calibration import model as CM
from aracmm.calibration.plan import TOUCHES_PER_POSE, calibrated_volume
from aracmm.config import Calibration

if TYPE_CHECKING:
    from aracmm.procedures.calibrate import CalibrateSettings, CalibrationPlanned

F64 = NDArray[np.float64]

#: The prior on every parameter (mm at the tip; an angle's at the characteristic length): a
#: hand-assembled AR3 is off by up to about a millimetre. Parameters the touches see only
#: weakly (J5's offsets are seen only through the ball's fraction of a millimetre off the J6
#: axis) stay near nominal instead of wandering by degrees on the touches' noise.
PRIOR_MM = 0.5

#: The expected scatter of one touch along the normal (mm): probe repeatability and the
#: distance the tip covers between two step events at the touch speed (tests/quantization.py).
TOUCH_NOISE_MM = 0.03
#: What is left of a touch's scatter along the normal once its contact is bracketed (mm): the
#: probe's repeatability and what the model does not describe, added in quadrature to the
#: bracket's own ``b / sqrt(12)`` (:func:`aracmm.calibration.identify.touch_sigma_mm`). Fitted
#: to the residuals of a first identification (:func:`aracmm.calibration.identify.fit_floor_mm`)
#: between FLOOR_MM (the probe's repeatability) and TOUCH_NOISE_MM.
FLOOR_MM = 0.002


# ------------------------------------------------------------------------------ identifying


@dataclass(frozen=True)
class HeldOut:
    """Residuals of the held-out touches (``|p - c| - (R + r)``, mm) with a model, the
    centres being the identification's (fitted anew for the nominal model)."""

    rms_mm: float
    max_mm: float
    touches: int

    def to_dict(self) -> dict[str, Any]:
        return {"rms_mm": self.rms_mm, "max_mm": self.max_mm, "touches": self.touches}


@dataclass(frozen=True)
class CalibrationRun:
    """:func:`run_calibration`'s answer: the identification, the held-out residuals before
    (nominal model) and after, the arm time, and the ``[calibration]`` table to write."""

    identification: ident.CalibrationResult
    before: HeldOut
    after: HeldOut
    identification_before: HeldOut
    arm_time_s: float
    poses: int
    heldout_poses: int
    calibration: Calibration
    planned: CalibrationPlanned
    #: what the touches scatter beyond their brackets (mm; the weights' floor: NaN, every
    #: touch weighted alike, when the brackets were not known)
    floor_mm: float = math.nan

    def summary(self) -> str:
        """The human-readable report."""
        r = self.identification
        lines = [
            f"{self.poses} poses + {self.heldout_poses} held out, {r.residuals_mm.shape[0]}"
            f" touches used, {self.arm_time_s / 60:.1f} min of arm time",
            f"identified {len(r.identified)} parameters (condition {r.condition:.3g}); left at"
            f" nominal: {len(r.dropped)}",
            f"touch residuals, identification poses: {self.identification_before.rms_mm:.4f}"
            f" -> {r.rms_mm:.4f} mm RMS (max {self.identification_before.max_mm:.4f} ->"
            f" {r.max_mm:.4f})",
            f"touch residuals, held-out poses:       {self.before.rms_mm:.4f} ->"
            f" {self.after.rms_mm:.4f} mm RMS (max {self.before.max_mm:.4f} ->"
            f" {self.after.max_mm:.4f})",
        ]
        if np.isfinite(r.datum_rms_mm):
            lines.append(
                f"artefact centres against the plan's positions: {r.datum_rms_mm:.4f} mm RMS"
            )
        if r.bar_errors_mm.size:
            lines.append(
                f"ball bar lengths: max |error| {float(np.abs(r.bar_errors_mm).max()):.4f} mm"
            )
        lines.append(f"effective probe radius {r.probe_radius_mm:.4f} mm")
        if not math.isnan(self.floor_mm):
            lines.append(
                f"touches weighted by their brackets; scatter beyond them {self.floor_mm:.4f} mm"
            )
        v = calibrated_volume(r.centres_mm).to_dict()
        lines.append(
            f"calibrated volume (measure inside it): azimuth {v['azimuth_deg'][0]:g} to"
            f" {v['azimuth_deg'][1]:g} deg, {v['radius_mm'][0]:g} to {v['radius_mm'][1]:g} mm"
            f" from the J1 axis, z {v['z_mm'][0]:g} to {v['z_mm'][1]:g} mm"
        )
        return "\n".join(lines)

    def to_dict(self) -> dict[str, Any]:
        return {
            "poses": self.poses,
            "heldout_poses": self.heldout_poses,
            "calibrated_volume": calibrated_volume(self.identification.centres_mm).to_dict(),
            "arm_time_s": round(self.arm_time_s, 1),
            "observability_o1": self.planned.o1,
            "identification": self.identification.to_dict(),
            "residuals_identification_nominal": self.identification_before.to_dict(),
            "residuals_identification_calibrated": {
                "rms_mm": self.identification.rms_mm,
                "max_mm": self.identification.max_mm,
                "touches": int(self.identification.residuals_mm.shape[0]),
            },
            "heldout_nominal": self.before.to_dict(),
            "heldout_calibrated": self.after.to_dict(),
            "touch_floor_mm": None if math.isnan(self.floor_mm) else round(self.floor_mm, 5),
        }


def _select(planned: CalibrationPlanned, per_touch: F64, *kinds: str) -> F64:
    """``per_touch`` ``(P, 5)`` of the poses of ``kinds``, flat (one value a touch)."""
    sel = [i for i, p in enumerate(planned.poses) if p.kind in kinds]
    return np.asarray(per_touch[sel], dtype=float).reshape(-1)


def _touches(
    planned: CalibrationPlanned,
    q: F64,
    dirs: F64 | None,
    *kinds: str,
    bracket_mm: F64 | None = None,
    floor_mm: float = FLOOR_MM,
) -> ident.Touches:
    """The touches of the poses of ``kinds`` (``dirs``: their joints' directions, or None;
    ``bracket_mm`` ``(P, 5)``: each contact's bracket, which weights it; None: all alike)."""
    sel = [i for i, p in enumerate(planned.poses) if p.kind in kinds]
    art = np.repeat([planned.poses[i].artefact for i in sel], TOUCHES_PER_POSE)
    d = None if dirs is None else dirs[sel].reshape(-1, 6)
    sg = None
    if bracket_mm is not None:
        sg = ident.touch_sigma_mm(bracket_mm[sel], floor_mm, TOUCH_NOISE_MM)
    return ident.Touches(art, q[sel].reshape(-1, 6), d, sg)


def _residuals(
    kin: K.Kinematics,
    params: CM.CalibrationParams,
    t: ident.Touches,
    centres: F64,
    radii: F64,
    r: float,
) -> HeldOut:
    d = np.linalg.norm(CM.ball(kin, params, t.q, t.dirs) - centres[t.artefact], axis=1)
    res = d - (radii[t.artefact] + r)
    return HeldOut(float(np.sqrt(np.mean(res**2))), float(np.max(np.abs(res))), len(t))


def _fit_centres(p: F64, artefact: NDArray[np.int64], radii: F64, r: float, n: int) -> F64:
    """Each sphere's centre fitted (its radius known) to ball centres ``p`` ``(M, 3)``."""
    from scipy.optimize import least_squares

    from aracmm.fitting import FitError, fit_sphere

    out = np.full((n, 3), np.nan)
    for k in range(n):
        pk = p[artefact == k]
        if len(pk) < 4:
            continue
        rr = radii[k] + r
        try:  # start from the free fit: the touches cover only a cap of the sphere
            c0 = fit_sphere(pk).center
        except FitError:
            continue
        sol = least_squares(lambda c, pk=pk, rr=rr: np.linalg.norm(pk - c, axis=1) - rr, c0)
        out[k] = sol.x
    return out


def identify_calibration(
    s: CalibrateSettings,
    planned: CalibrationPlanned,
    q: F64,
    arm_time_s: float,
    dirs: F64 | None = None,
    bracket_mm: F64 | None = None,
) -> CalibrationRun:
    """Identify on the identification poses, validate on the held-out ones (pure). ``dirs``
    (like ``q``): the joints' directions at each touch, which make their play identifiable
    (None: unknown, the play is not identified). ``bracket_mm`` ``(P, 5)``: how far apart
    along the approach the step states bracketing each contact were (mm; NaN not known):
    each touch is weighted by its own standard deviation, ``sqrt(b^2 / 12 + FLOOR_MM^2)``
    (None: every touch alike)."""
    kin, plan, r = s.model.kinematics, s.plan, s.tip_radius_mm
    art = ident.Artefacts(
        plan.radii,
        plan.centers if plan.datum else None,
        tuple((b.a, b.b, b.length_mm) for b in plan.bars),
    )
    kw: dict[str, Any] = {
        "probe_radius_mm": r, "noise_mm": TOUCH_NOISE_MM, "fit_probe_radius": bool(plan.bars),
        "prior_mm": PRIOR_MM,
    }  # fmt: skip
    floor = math.nan
    t_id = _touches(planned, q, dirs, "id", "reference")
    if bracket_mm is not None and np.isfinite(bracket_mm).any():
        # what the touches scatter beyond their brackets: from a first fit weighted with the
        # probe's repeatability alone (no refusals on scatter there: the second fit judges)
        t_id = _touches(planned, q, dirs, "id", "reference", bracket_mm=bracket_mm)
        first = ident.identify(kin, t_id, art, **kw, max_noise_factor=1e6, max_outlier_fraction=1.0)
        b_id = _select(planned, bracket_mm, "id", "reference")
        floor = ident.fit_floor_mm(first.residuals_mm, b_id, FLOOR_MM, TOUCH_NOISE_MM)
        t_id = _touches(planned, q, dirs, "id", "reference", bracket_mm=bracket_mm, floor_mm=floor)
    t_ho = _touches(planned, q, dirs, "heldout")
    res = ident.identify(kin, t_id, art, **kw)
    nominal = CM.CalibrationParams.nominal()
    cn = _fit_centres(K.fk(kin, t_id.q)[:, :3, 3], t_id.artefact, plan.radii, r, art.count)
    before = _residuals(kin, nominal, t_ho, cn, plan.radii, r)
    after = _residuals(kin, res.params, t_ho, res.centres_mm, plan.radii, res.probe_radius_mm)
    id_before = _residuals(kin, nominal, t_id, cn, plan.radii, r)
    d = res.params.to_dict()
    ref = plan.reference
    # the re-reference poses' residuals with the identified model: a later --rezero repeats
    # these touches and aims at the same residuals (:func:`aracmm.calibration.identify.rezero`)
    refs = [i for i, p in enumerate(planned.poses) if p.kind == "reference"]
    t_ref = _touches(planned, q, dirs, "reference")
    p_ref = CM.ball(kin, res.params, t_ref.q, t_ref.dirs)
    res_ref = np.linalg.norm(p_ref - res.centres_mm[ref], axis=1)
    # with the radius the re-reference will use: the config's after --write (probe_diameter_mm)
    res_ref -= plan.radii[ref] + (res.probe_radius_mm if plan.bars else r)
    cal = Calibration(
        date=time.strftime("%Y-%m-%dT%H:%M:%S"),
        reference_center_mm=tuple(float(x) for x in res.centres_mm[ref]),  # type: ignore[arg-type]
        reference_diameter_mm=plan.artefacts[ref].diameter_mm,
        reference_poses=tuple(
            (*(float(x) for x in planned.poses[i].rotation.reshape(9)), planned.poses[i].branch)
            for i in refs
        ),
        reference_residuals_mm=tuple(float(x) for x in res_ref),
        # the model's ball centres are consistent with this radius, not the config's
        probe_diameter_mm=2.0 * res.probe_radius_mm if plan.bars else None,
        heldout_rms_mm=after.rms_mm,
        heldout_max_mm=after.max_mm,
        condition_number=res.condition,
    ).with_params(d)
    return CalibrationRun(
        res, before, after, id_before, arm_time_s, planned.count("id"), planned.count("heldout"),
        cal, planned, floor,
    )  # fmt: skip


@dataclass(frozen=True)
class CalibrationCheck:
    """``--check``: the held-out poses measured again with the model as it is; each sphere's
    centre fitted to them (its radius known), and the touches' residuals about it."""

    residuals: HeldOut
    centres_mm: F64
    arm_time_s: float
    poses: int

    def to_dict(self) -> dict[str, Any]:
        return {
            "poses": self.poses,
            "arm_time_s": round(self.arm_time_s, 1),
            "residuals": self.residuals.to_dict(),
            "centres_mm": self.centres_mm.tolist(),
        }

    def summary(self) -> str:
        return (
            f"{self.poses} held-out poses ({self.arm_time_s / 60:.1f} min): touch residuals"
            f" {self.residuals.rms_mm:.4f} mm RMS, max {self.residuals.max_mm:.4f} mm"
        )


def check_calibration(
    s: CalibrateSettings,
    planned: CalibrationPlanned,
    q: F64,
    arm_time_s: float,
    dirs: F64 | None = None,
) -> CalibrationCheck:
    """How well the model as it is (its calibration, if any) explains touches it did not see."""
    from aracmm.machine import calibration_params

    kin, plan, r = s.model.kinematics, s.plan, s.tip_radius_mm
    t = _touches(planned, q, dirs, "heldout")
    params = calibration_params(s.model) or CM.CalibrationParams.nominal()
    balls = CM.ball(kin, params, t.q, t.dirs)
    centres = _fit_centres(balls, t.artefact, plan.radii, r, len(plan.artefacts))
    res = _residuals(kin, params, t, centres, plan.radii, r)
    return CalibrationCheck(res, centres, arm_time_s, planned.count("heldout"))
