"""The arm's kinematic model: :class:`Kinematics` (DH table, limits, tool frame, step scale),
the eight IK branch names, the structure the closed form needs, and joint angles <-> steps.

Pure, no I/O. Angles in radians, lengths in mm. Each link is
``Rz(theta_offset + q) Tz(d) Tx(a) Rx(alpha)``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

F64 = NDArray[np.float64]

N_BRANCHES = 8
BRANCH_NAMES: tuple[str, ...] = tuple(
    f"{sh}-{el}-{wr}"
    for sh in ("front", "back")
    for el in ("up", "down")
    for wr in ("noflip", "flip")
)
SHOULDER_EPS_MM = 1e-9
WRIST_EPS = 1e-10
REACH_EPS = 1e-12
LIMIT_EPS_RAD = 1e-9
TWO_PI = 2.0 * math.pi

#: The DH structure the closed form is written for: (joint index 0-based, key, required value).
_STRUCTURE: tuple[tuple[int, str, float], ...] = (
    (0, "alpha_deg", -90.0),
    (1, "alpha_deg", 0.0),
    (1, "d_mm", 0.0),
    (2, "alpha_deg", 90.0),
    (2, "d_mm", 0.0),
    (2, "a_mm", 0.0),
    (3, "alpha_deg", -90.0),
    (3, "a_mm", 0.0),
    (4, "alpha_deg", 90.0),
    (4, "d_mm", 0.0),
    (4, "a_mm", 0.0),
    (5, "alpha_deg", 0.0),
    (5, "a_mm", 0.0),
)


def branch_index(name: str) -> int:
    """Index of a branch name such as ``"front-up-noflip"``."""
    try:
        return BRANCH_NAMES.index(name)
    except ValueError:
        raise ValueError(
            f"unknown branch {name!r}; choose one of {', '.join(BRANCH_NAMES)}"
        ) from None


def structure_problems(joints: Sequence[Any]) -> list[tuple[str, str]]:
    """``(key, problem)`` for each DH parameter that breaks the closed-form IK's assumptions."""
    out = []
    for i, key, want in _STRUCTURE:
        got = float(getattr(joints[i], key))
        if abs(got - want) > 1e-9:
            out.append(
                (
                    f"joint[{i + 1}].{key}",
                    f"the closed-form IK needs {want:g} here (AR3 structure: spherical wrist,"
                    f" no lateral offsets), got {got:g}",
                )
            )
    if abs(joints[1].a_mm) < 1e-6:
        out.append(("joint[2].a_mm", "the upper arm length must not be 0"))
    if abs(joints[3].d_mm) < 1e-6:
        out.append(("joint[4].d_mm", "the forearm length must not be 0"))
    return out


@dataclass(frozen=True)
class Kinematics:
    """Pure kinematic parameters (radians, mm) of a 6R arm with its tool frame."""

    theta_offset: F64  # (6,)
    alpha: F64  # (6,)
    d: F64  # (6,)
    a: F64  # (6,)
    q_min: F64  # (6,)
    q_max: F64  # (6,)
    q_rest: F64  # (6,)
    flange_T_tool: F64  # (4, 4)
    steps_per_rad: F64  # (6,) motor steps per radian of joint angle

    @classmethod
    def from_model(cls, model: Any) -> Kinematics:
        js = model.joints
        return cls(
            theta_offset=np.radians([j.theta_offset_deg for j in js]),
            alpha=np.radians([j.alpha_deg for j in js]),
            d=np.array([j.d_mm for j in js], dtype=float),
            a=np.array([j.a_mm for j in js], dtype=float),
            q_min=np.radians([j.min_deg for j in js]),
            q_max=np.radians([j.max_deg for j in js]),
            q_rest=np.radians([j.rest_deg for j in js]),
            flange_T_tool=np.asarray(model.probe.flange_T_tool(), dtype=float),
            steps_per_rad=np.array([j.steps_per_deg for j in js]) * (180.0 / math.pi),
        )

    @property
    def wrap_low(self) -> F64:
        """Joint angles are reported in ``[wrap_low, wrap_low + 2 pi)``: centred on the range."""
        return 0.5 * (self.q_min + self.q_max) - math.pi

    @property
    def characteristic_length_mm(self) -> float:
        """Upper arm plus forearm, used to make the Jacobian dimensionless."""
        return float(abs(self.a[1]) + abs(self.d[3]))

    @property
    def tool_T_flange(self) -> F64:
        t = self.flange_T_tool
        out = np.eye(4)
        out[:3, :3] = t[:3, :3].T
        out[:3, 3] = -t[:3, :3].T @ t[:3, 3]
        return out

    def with_tool(self, flange_T_tool: ArrayLike) -> Kinematics:
        """The same arm with another tool frame (``np.eye(4)`` for the bare flange)."""
        return Kinematics(
            self.theta_offset,
            self.alpha,
            self.d,
            self.a,
            self.q_min,
            self.q_max,
            self.q_rest,
            np.asarray(flange_T_tool, dtype=float),
            self.steps_per_rad,
        )


# --------------------------------------------------------------------------------------------
# joint angles <-> motor step counts


def angles_to_steps(kin: Kinematics, q: ArrayLike) -> NDArray[np.int64]:
    """``(N, 6)`` joint angles (rad) to absolute step counts (int64), rounded to nearest.

    AR3 convention: step 0 is the joint's negative limit, ``angle = min + steps / steps_per_rad``.
    """
    qa = np.asarray(q, dtype=float)
    return np.rint((qa - kin.q_min) * kin.steps_per_rad).astype(np.int64)


def steps_to_angles(kin: Kinematics, steps: ArrayLike) -> F64:
    """``(N, 6)`` absolute step counts to joint angles (rad); exact inverse of the grid."""
    return kin.q_min + np.asarray(steps, dtype=float) / kin.steps_per_rad
