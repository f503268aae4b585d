"""The single-point articulation test (``aracmm asme-test point``): one small sphere's centre
located (5 touches) from several arm configurations.

:func:`check_point` picks the configurations (:func:`aracmm.metrology.point_test_configurations`)
and checks, before any motion, that the turns between them high over the sphere keep the ball
clear of it; :func:`run_point` measures; the evaluation is
:func:`aracmm.metrology.evaluate_point`. Lengths in mm.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from aracmm import kinematics as K
from aracmm import transforms as tf
from aracmm.errors import AracmmError
from aracmm.inspection.collision import ProbeBody
from aracmm.machine import Machine, ProbeMissed, check_reachable
from aracmm.metrology import (
    METHOD_NOTE,
    ArmConfiguration,
    PointTestResult,
    evaluate_point,
    joint_path_probe_clearance,
    point_test_configurations,
    sphere_pattern,
    sphere_route,
    travel_top,
)
from aracmm.procedures.artefacts import (
    TOUCH_SPEED_MM_S,
    find_sphere,
    locate_sphere,
    sphere_missed,
    travel_over,
)

F64 = NDArray[np.float64]

#: The room (mm) the ball must keep from a sphere beyond its own radius on a joint move.
TURN_CLEARANCE_MM = 1.0
#: Touches per located centre.
POINTS_PER_CENTRE = 5


@dataclass(frozen=True)
class PointSettings:
    """The sphere (nominal centre and calibrated diameter, mm), the tip radius (mm), how many
    configurations (2 or more), the touch speed (mm/s), whether to find the sphere first, and
    whether the measuring touches are vernier touches."""

    model: Any
    center_mm: tuple[float, float, float]
    diameter_mm: float
    tip_radius_mm: float
    n_configs: int = 8
    touch_speed_mm_s: float = TOUCH_SPEED_MM_S
    find: bool = False
    vernier: bool = False


@dataclass(frozen=True)
class PointPlan:
    """The configurations to measure from, and why the others cannot (one line each)."""

    configurations: tuple[ArmConfiguration, ...]
    not_reachable: tuple[str, ...]


def check_point(s: PointSettings) -> PointPlan:
    """The configurations (2 or more), the search's route (with ``find``), and room for every
    turn between configurations over the sphere; or an error, before any motion."""
    kin = s.model.kinematics
    c = np.asarray(s.center_mm, dtype=float)
    d, r = s.diameter_mm, s.tip_radius_mm
    if not s.n_configs >= 2:
        raise AracmmError(f"--configs must be 2 or more, got {s.n_configs}")
    if not s.touch_speed_mm_s > 0:
        raise AracmmError(f"--touch-speed must be positive, got {s.touch_speed_mm_s:g}")
    configs, why = point_test_configurations(kin, c, d, r, s.n_configs)
    if len(configs) < 2:
        reason = f": {why[0]}" if why else ""
        raise AracmmError(
            f"the sphere at {c[0]:g} {c[1]:g} {c[2]:g} can be probed from {len(configs)}"
            f" configuration(s), the test needs 2{reason}"
        )
    if s.find:
        route = sphere_route(sphere_pattern(c, d, r, "5"), c, d, r, find=True)
        check_reachable(s.model, route, "the search for the sphere (--find)")
    # the orientation changes happen high over the sphere: check they keep clear of it
    top = travel_top(c, d, r)
    q_top = []
    for cfg in configs:
        pose = tf.oriented_poses(top, cfg.rotation)
        q_top.append(K.ik(kin, pose, branch=cfg.branch).joints[0])
    body = ProbeBody.from_probe(s.model.probe)
    for a, b, cfg in zip(q_top, q_top[1:], configs[1:], strict=False):
        room = joint_path_probe_clearance(kin, a, b, [[*c, d / 2]], body)
        if room < TURN_CLEARANCE_MM:
            raise AracmmError(
                f"turning to '{cfg.name}' over the sphere would bring the probe within"
                f" {room:.1f} mm of it"
            )
    return PointPlan(tuple(configs), tuple(why))


@dataclass(frozen=True)
class PointResult:
    """The test: per configuration its row (name, branch, joints (deg), rotation, centre,
    touches, deviation from the mean), the evaluation (``to_dict``: the command's JSON)."""

    settings: PointSettings
    plan: PointPlan
    rows: tuple[dict[str, Any], ...]
    evaluation: PointTestResult

    @property
    def distance_from_base_mm(self) -> float:
        c = self.settings.center_mm
        return float(np.hypot(c[0], c[1]))

    def to_dict(self) -> dict[str, Any]:
        s, res = self.settings, self.evaluation
        return {
            "method": METHOD_NOTE,
            "artefact": {
                "nominal_center": np.asarray(s.center_mm, dtype=float),
                "calibrated_diameter": s.diameter_mm,
            },
            "distance_from_base_mm": self.distance_from_base_mm,
            "tip_radius_mm": s.tip_radius_mm,
            "vernier": s.vernier,
            "points_per_centre": POINTS_PER_CENTRE,
            "n_configurations": res.n,
            "mean": res.mean,
            "l_dia": res.l_dia,
            "two_sigma": res.two_sigma,
            "max_deviation": res.max_dev,
            "half_range_xyz": res.half_range_xyz,
            "configurations": list(self.rows),
            "not_reachable": list(self.plan.not_reachable),
            "statistic": "L_Dia = diameter of the smallest sphere enclosing the centres; 2 sigma ="
            " twice the sample standard deviation of their distances from the mean; the paper's"
            " '+-' figure is read as max_deviation, the largest distance from the mean",
        }


def run_point(
    machine: Machine,
    s: PointSettings,
    progress: Callable[[int, int, str, F64], None] | None = None,
) -> PointResult:
    """The test (checked first: :func:`check_point`); ``progress(k, n, configuration,
    centre)`` after each configuration (k from 1)."""
    plan = check_point(s)
    c = np.asarray(s.center_mm, dtype=float)
    d, r = s.diameter_mm, s.tip_radius_mm
    top = travel_top(c, d, r)
    centres: list[F64] = []
    rows: list[dict[str, Any]] = []
    found = c
    configs = plan.configurations
    for k, cfg in enumerate(configs):
        travel_over(machine, top, rotation=cfg.rotation, branch=cfg.branch, rise=bool(k))
        q = np.degrees(machine.joints())
        try:
            if s.find and not k:
                found = find_sphere(machine, c, d, r)
                top = travel_top(found, d, r)
            centre, balls = locate_sphere(
                machine, found, d, r, touch_speed=s.touch_speed_mm_s, vernier=s.vernier
            )
        except ProbeMissed as exc:
            raise sphere_missed(exc, find=s.find, diameter=d) from None
        centres.append(centre)
        rows.append({"configuration": cfg.name, "branch": K.BRANCH_NAMES[cfg.branch],
                     "joints_deg": q, "rotation": cfg.rotation, "centre": centre,
                     "touches": balls})  # fmt: skip
        if progress is not None:
            progress(k + 1, len(configs), cfg.name, centre)
    res = evaluate_point(np.array(centres))
    for row, cc in zip(rows, centres, strict=True):
        row["deviation_mm"] = float(np.linalg.norm(cc - res.mean))
    return PointResult(s, plan, tuple(rows), res)
