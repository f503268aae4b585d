"""Re-referencing after homing (``aracmm home --rezero``, ``aracmm calibrate --rezero``):
the joint zeros identified again on the reference sphere, repeating the calibration's own
reference poses (docs/calibration.md, "Re-referencing")."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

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
    measure_poses,
    planned_pose,
    routes_reachable,
)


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
    q, dirs, arm_time = measure_poses(machine, s, planned, None, progress)
    t = ident.Touches(
        np.zeros(len(planned.poses) * TOUCHES_PER_POSE, dtype=np.int64),
        q.reshape(-1, 6),
        dirs.reshape(-1, 6),
    )
    params = CM.CalibrationParams.from_dict(cal.params_dict())
    res = ident.rezero(
        kinematics_of(s.model), params, t, np.array([cal.reference_center_mm]),
        np.array([cal.reference_diameter_mm / 2.0]), probe_radius_mm=s.tip_radius_mm,
        joints=(0, 1, 2, 3, 4), target_mm=cal.reference_residuals_mm,
    )  # fmt: skip
    new = cal.with_params(res.params.to_dict())
    return RezeroRun(res, new, len(planned.poses), arm_time)


__all__ = ["RezeroRun", "plan_rezero", "rezero_settings", "run_rezero"]
