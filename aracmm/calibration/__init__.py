"""Kinematic calibration of the arm: the identifiable error model, pose planning, identification.

Pure math, no I/O (see docs/calibration.md). :mod:`.model` holds the parameters, the calibrated
forward kinematics, Jacobians and IK; :mod:`.identify` estimates the parameters from probe
touches on reference spheres and ball bars; :mod:`.plan` chooses observable calibration poses.
"""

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

__all__ = [
    "PARAM_NAMES",
    "CalibrationParams",
    "Refined",
    "ball",
    "ball_jacobian",
    "fk",
    "ik",
    "jacobian",
    "nominal",
    "refine_ik",
]
