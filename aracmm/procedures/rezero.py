"""Re-referencing after homing (``aracmm home --rezero``, ``aracmm calibrate --rezero``):
the joint zeros identified again on the reference sphere, repeating the calibration's own
reference poses (docs/calibration.md, "Re-referencing")."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from aracmm.calibration import identify as ident
from aracmm.calibration import model as CM
from aracmm.calibration.plan import TOUCHES_PER_POSE, candidate_poses, pose_normals, select_poses
from aracmm.calibration.planfile import CalibrationPlan
from aracmm.config import ArmModel, Calibration
from aracmm.machine import Machine
from aracmm.procedures.calibrate import (
    REZERO_NAMES,
    REZERO_POSES,
    CalibrateSettings,
    CalibrationPlanError,
    CalibrationPlanned,
    PlannedPose,
    ProgressFn,
    check_route,
    clear_hops,
    kinematics_of,
    measure_touches,
    planned_pose,
    routes_reachable,
)
from aracmm.procedures.calibrate_fit import FLOOR_MM, TOUCH_NOISE_MM

F64 = NDArray[np.float64]


@dataclass(frozen=True)
class RezeroRun:
    """:func:`run_rezero`'s answer and the updated ``[calibration]`` table."""

    result: ident.RezeroResult
    calibration: Calibration
    poses: int
    arm_time_s: float

    def to_dict(self) -> dict[str, Any]:
        return {
            "poses": self.poses,
            "arm_time_s": round(self.arm_time_s, 1),
            **self.result.to_dict(),
        }


def rezero_settings(model: ArmModel, tip_radius_mm: float) -> CalibrateSettings:
    """Settings whose plan is the one reference sphere the model's calibration measured."""
    from aracmm.calibration.planfile import Artefact

    cal = model.calibration
    if cal is None or cal.reference_center_mm is None or cal.reference_diameter_mm is None:
        raise CalibrationPlanError(
            f"{model.source}: no calibration with a reference sphere to re-zero on; run"
            " aracmm calibrate --write first"
        )
    ref = Artefact("reference", cal.reference_center_mm, cal.reference_diameter_mm, True)
    plan = CalibrationPlan(model.source, (ref,), (), 0, 0, True, 5.0, 1)
    return CalibrateSettings(model, plan, tip_radius_mm)


def plan_rezero(s: CalibrateSettings, count: int = REZERO_POSES) -> CalibrationPlanned:
    """The poses on the reference sphere (:func:`rezero_settings`): those the calibration
    measured for it (``reference_poses``), else ``count`` chosen for the observability of the
    joint zeros."""
    kin, r = kinematics_of(s.model), s.tip_radius_mm
    a = s.plan.artefacts[0]
    cal = s.model.calibration
    if cal is not None and cal.reference_poses is not None:
        rot = np.array([row[:9] for row in cal.reference_poses]).reshape(-1, 3, 3)
        normals = pose_normals(rot)
        repeat = [
            PlannedPose("id", 0, rot[i], int(row[9]), normals[i])
            for i, row in enumerate(cal.reference_poses)
        ]
        for pp in repeat:
            check_route(s, pp)
        hops = tuple(clear_hops(s, repeat))
        return CalibrationPlanned(hops, REZERO_NAMES, math.nan, math.nan, 0)
    cands = candidate_poses(kin, a.center_mm, a.diameter_mm / 2.0, r)
    cands = cands.take(np.nonzero(routes_reachable(s, cands))[0])
    names = REZERO_NAMES
    if len(cands) < count:
        raise CalibrationPlanError(
            f"the reference sphere at {list(a.center_mm)} is reachable from {len(cands)} poses only"
        )
    sel = select_poses(kin, cands, count, names=names, min_per_artefact=0)
    poses = clear_hops(s, [planned_pose(cands, int(i), "id") for i in sel.index])
    return CalibrationPlanned(tuple(poses), names, sel.condition, sel.o1, len(cands))


def run_rezero(
    machine: Machine,
    s: CalibrateSettings,
    planned: CalibrationPlanned,
    progress: ProgressFn | None = None,
) -> RezeroRun:
    """Touch the reference sphere and re-identify J1..J5's zeros (J6's cannot be seen with
    the ball on its axis); the rest of the calibration stays."""
    cal = s.model.calibration
    assert cal is not None and cal.reference_center_mm is not None
    assert cal.reference_diameter_mm is not None
    m = measure_touches(machine, s, planned, None, progress)
    params = CM.CalibrationParams.from_dict(cal.params_dict())
    res = rezero_fit(s, params, m.q, m.dirs, m.bracket_mm)
    new = cal.with_params(res.params.to_dict())
    return RezeroRun(res, new, len(planned.poses), m.arm_time_s)


def rezero_fit(
    s: CalibrateSettings,
    params: CM.CalibrationParams,
    q: F64,
    dirs: F64,
    bracket_mm: F64 | None = None,
) -> ident.RezeroResult:
    """J1..J5's zeros from the reference sphere's touches (pure): ``q``, ``dirs`` ``(P, 5, 6)``
    and ``bracket_mm`` ``(P, 5)`` as :func:`aracmm.procedures.calibrate.measure_touches` gives
    them. Each touch is weighted by its bracket as in the calibration: a first fit with the
    probe's repeatability as the floor, then the floor fitted to its residuals (about the
    calibration's own residuals on these poses) and the fit again. Without brackets (None or
    all NaN), every touch alike."""
    cal = s.model.calibration
    assert cal is not None and cal.reference_center_mm is not None
    assert cal.reference_diameter_mm is not None
    art = np.zeros(q.shape[0] * TOUCHES_PER_POSE, dtype=np.int64)
    qq, dd = q.reshape(-1, 6), dirs.reshape(-1, 6)
    centre, radius = np.array([cal.reference_center_mm]), cal.reference_diameter_mm / 2.0
    target, kin = cal.reference_residuals_mm, kinematics_of(s.model)

    def fit(sigma: F64 | None) -> ident.RezeroResult:
        return ident.rezero(
            kin, params, ident.Touches(art, qq, dd, sigma), centre, np.array([radius]),
            probe_radius_mm=s.tip_radius_mm, joints=(0, 1, 2, 3, 4), target_mm=target,
        )  # fmt: skip

    b = None if bracket_mm is None else np.asarray(bracket_mm, dtype=float).reshape(-1)
    if b is None or not np.isfinite(b).any():
        return fit(None)
    first = fit(ident.touch_sigma_mm(b, FLOOR_MM, TOUCH_NOISE_MM))
    floor = ident.fit_floor_mm(first.residuals_mm, b, FLOOR_MM, TOUCH_NOISE_MM)
    return fit(ident.touch_sigma_mm(b, floor, TOUCH_NOISE_MM))


__all__ = ["RezeroRun", "plan_rezero", "rezero_fit", "rezero_settings", "run_rezero"]
