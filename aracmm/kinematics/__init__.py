"""Forward and closed-form inverse kinematics of the AR3 (standard DH, spherical wrist).

Pure math, no I/O. Angles in radians, lengths in mm. Batched: joint angles are ``(N, 6)``, poses
``(N, 4, 4)`` (``base_T_tool``, or ``base_T_flange`` with ``tool=False``). Each link is
``Rz(theta_offset + q) Tz(d) Tx(a) Rx(alpha)``; IK branch ``b = 4 * shoulder + 2 * elbow +
wrist`` (:data:`BRANCH_NAMES` spells them out). See docs/kinematics.md.

The package, by concern (each module imports only those above it):

- :mod:`~aracmm.kinematics.arm`: :class:`Kinematics` (the DH table, limits, tool frame and step
  scale), the branch names, the DH structure the closed form needs, angles <-> motor steps;
- :mod:`~aracmm.kinematics.forward`: :func:`fk`, :func:`jacobian`, the conditioning measures
  and :func:`singularity`;
- :mod:`~aracmm.kinematics.inverse`: the closed-form :func:`ik` (batched, threaded for large
  batches), its scalar twin :func:`ik_one`, :class:`IKResult` and :func:`explain_failure`;
  its docstring derives the closed form and lists the special cases.

Everything a caller needs is importable from ``aracmm.kinematics`` itself
(``from aracmm import kinematics as K``).
"""

from aracmm.kinematics.arm import (
    BRANCH_NAMES,
    LIMIT_EPS_RAD,
    N_BRANCHES,
    REACH_EPS,
    SHOULDER_EPS_MM,
    TWO_PI,
    WRIST_EPS,
    Kinematics,
    angles_to_steps,
    branch_index,
    steps_to_angles,
    structure_problems,
)
from aracmm.kinematics.forward import (
    Singularity,
    arm_conditioning,
    fk,
    fk_frames,
    inverse_condition,
    jacobian,
    link_transforms,
    singularity,
)
from aracmm.kinematics.inverse import IKResult, explain_failure, ik, ik_one

__all__ = [
    "BRANCH_NAMES",
    "LIMIT_EPS_RAD",
    "N_BRANCHES",
    "REACH_EPS",
    "SHOULDER_EPS_MM",
    "TWO_PI",
    "WRIST_EPS",
    "IKResult",
    "Kinematics",
    "Singularity",
    "angles_to_steps",
    "arm_conditioning",
    "branch_index",
    "explain_failure",
    "fk",
    "fk_frames",
    "ik",
    "ik_one",
    "inverse_condition",
    "jacobian",
    "link_transforms",
    "singularity",
    "steps_to_angles",
    "structure_problems",
]
