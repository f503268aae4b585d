"""Kinematic calibration of the arm: the identifiable error model, pose planning, identification.

Pure math, no I/O (see docs/calibration.md). :mod:`.model` holds the parameters, the calibrated
forward kinematics, Jacobians and IK; :mod:`.identify` estimates the parameters from probe
touches on reference spheres and ball bars, and re-zeroes the joints after homing; :mod:`.plan`
lists candidate calibration poses and chooses an observable set.

The function :func:`aracmm.calibration.identify.identify` is not re-exported here: its name is
the submodule's.
"""

from aracmm.calibration.identify import (
    Artefacts,
    CalibrationError,
    CalibrationResult,
    RezeroResult,
    Touches,
    heldout_errors,
    rezero,
)
from aracmm.calibration.model import (
    PARAM_NAMES,
    CalibrationParams,
    Refined,
    ball,
    ball_jacobian,
    fk,
    ik,
    jacobian,
    nominal,
    refine_ik,
)
from aracmm.calibration.plan import Poses, Selection, candidate_poses, select_poses

__all__ = [
    "PARAM_NAMES",
    "Artefacts",
    "CalibrationError",
    "CalibrationParams",
    "CalibrationResult",
    "Poses",
    "Refined",
    "RezeroResult",
    "Selection",
    "Touches",
    "ball",
    "ball_jacobian",
    "candidate_poses",
    "fk",
    "heldout_errors",
    "ik",
    "jacobian",
    "nominal",
    "refine_ik",
    "rezero",
    "select_poses",
]
