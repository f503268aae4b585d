"""Forward kinematics, the geometric Jacobian, conditioning and distances from the singularities.

Pure, batched: joint angles ``(N, 6)`` in radians, poses ``(N, 4, 4)`` in mm.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from aracmm.kinematics.arm import Kinematics

F64 = NDArray[np.float64]


def link_transforms(kin: Kinematics, q: ArrayLike) -> F64:
    """``(N, 6, 4, 4)`` link transforms ``A_i = (i-1)_T_i`` for ``(N, 6)`` joint angles (rad)."""
    qa = np.atleast_2d(np.asarray(q, dtype=float))
    if qa.shape[-1] != 6:
        raise ValueError(f"joint angles must have shape (N, 6), got {qa.shape}")
    th = qa + kin.theta_offset
    ct, st = np.cos(th), np.sin(th)
    ca, sa = np.cos(kin.alpha), np.sin(kin.alpha)
    out = np.zeros((*qa.shape, 4, 4))
    out[..., 0, 0] = ct
    out[..., 0, 1] = -st * ca
    out[..., 0, 2] = st * sa
    out[..., 0, 3] = kin.a * ct
    out[..., 1, 0] = st
    out[..., 1, 1] = ct * ca
    out[..., 1, 2] = -ct * sa
    out[..., 1, 3] = kin.a * st
    out[..., 2, 1] = sa
    out[..., 2, 2] = ca
    out[..., 2, 3] = kin.d
    out[..., 3, 3] = 1.0
    return out


def fk(kin: Kinematics, q: ArrayLike, *, tool: bool = True) -> F64:
    """Forward kinematics: ``(N, 6)`` joint angles (rad) to ``(N, 4, 4)`` poses in the base frame.

    ``tool=True`` gives ``base_T_tool`` (the probe's ball centre), ``tool=False`` the flange.
    """
    a = link_transforms(kin, q)
    t = a[:, 0]
    for i in range(1, 6):
        t = t @ a[:, i]
    if tool:
        t = t @ kin.flange_T_tool
    return t


def fk_frames(kin: Kinematics, q: ArrayLike) -> F64:
    """``(N, 8, 4, 4)``: base, frames 1..6 (frame 6 is the flange) and the tool frame."""
    a = link_transforms(kin, q)
    n = a.shape[0]
    out = np.empty((n, 8, 4, 4))
    out[:, 0] = np.eye(4)
    for i in range(6):
        out[:, i + 1] = out[:, i] @ a[:, i]
    out[:, 7] = out[:, 6] @ kin.flange_T_tool
    return out


def jacobian(kin: Kinematics, q: ArrayLike, *, tool: bool = True) -> F64:
    """Geometric Jacobian ``(N, 6, 6)`` in the base frame: rows vx, vy, vz (mm/rad), wx, wy, wz.

    Column i is ``[z_{i-1} x (p - o_{i-1}); z_{i-1}]`` for the tool point p (or the flange).
    """
    fr = fk_frames(kin, q)
    p = fr[:, 7 if tool else 6, :3, 3]
    z = fr[:, :6, :3, 2]
    o = fr[:, :6, :3, 3]
    jv = np.cross(z, p[:, None, :] - o)
    return np.concatenate([np.swapaxes(jv, 1, 2), np.swapaxes(z, 1, 2)], axis=1)


def inverse_condition(kin: Kinematics, q: ArrayLike, *, tool: bool = True) -> F64:
    """Conditioning in [0, 1]: ``sigma_min / sigma_max`` of the dimensionless Jacobian.

    The translational rows are divided by :attr:`Kinematics.characteristic_length_mm` so that
    millimetres and radians weigh alike. 0 is singular; the AR3 reaches about 0.3 at its best.
    Planners refuse poses below a threshold (``aracmm.motion`` uses 0.01 by default).
    """
    j = jacobian(kin, q, tool=tool)
    j[:, :3, :] /= kin.characteristic_length_mm
    s = np.linalg.svd(j, compute_uv=False)
    return s[:, -1] / s[:, 0]


def arm_conditioning(kin: Kinematics, q: ArrayLike) -> F64:
    """Conditioning in [0, 1] of the positioning arm alone: ``sigma_min / sigma_max`` of the
    ``3 x 3`` Jacobian of the wrist centre with respect to J1..J3 (all columns in mm/rad).

    0 at the shoulder singularity (wrist centre on the J1 axis) and the elbow singularity (arm
    stretched or folded), which no choice of wrist angles avoids. Unlike
    :func:`inverse_condition` it ignores the wrist singularity (J5 = 0), which a straight line
    may cross smoothly when its orientation needs no turn about the aligned axes (J4 and J6 then
    keep their angles and J5 changes sign); a line that does need such a turn shows up as J4/J6
    rates, which the planner checks separately.
    """
    fr = fk_frames(kin, q)
    wc = fr[:, 6, :3, 3] - kin.d[5] * fr[:, 6, :3, 2]
    z = fr[:, :3, :3, 2]
    o = fr[:, :3, :3, 3]
    j = np.swapaxes(np.cross(z, wc[:, None, :] - o), 1, 2)
    s = np.linalg.svd(j, compute_uv=False)
    return s[:, -1] / s[:, 0]


@dataclass(frozen=True)
class Singularity:
    """Distances from the three singularities of a Pieper arm, each ``(N,)``.

    ``wrist``: |sin theta5| (axes 4 and 6 aligned at 0). ``elbow``: |sin phi3|, phi3 the angle
    between the upper arm and the forearm (stretched or folded at 0). ``shoulder_mm``: distance
    of the wrist centre from the J1 axis.
    """

    wrist: F64
    elbow: F64
    shoulder_mm: F64


def singularity(kin: Kinematics, q: ArrayLike) -> Singularity:
    qa = np.atleast_2d(np.asarray(q, dtype=float))
    th = qa + kin.theta_offset
    wc = fk(kin, qa, tool=False)
    wc_pos = wc[:, :3, 3] - kin.d[5] * wc[:, :3, 2]
    return Singularity(
        wrist=np.abs(np.sin(th[:, 4])),
        elbow=np.abs(np.sin(th[:, 2] + math.pi / 2)),
        shoulder_mm=np.hypot(wc_pos[:, 0], wc_pos[:, 1]),
    )
