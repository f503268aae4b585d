"""The identifiable kinematic error model: parameters, forward kinematics, Jacobians and IK.

Pure math, no I/O. Angles in radians, lengths in mm; batched (joint angles ``(N, 6)``, poses
``(N, 4, 4)``). A calibrated arm is the nominal :class:`aracmm.kinematics.Kinematics` plus a
:class:`CalibrationParams` of small corrections::

    base_T_tool(q) = B · A_1(q_1) · ... · A_6(q_6) · flange_T_tool'
    B   = Trans(tx, ty, tz) · Rz(rz) · Ry(ry) · Rx(rx)        (base correction, before J1)
    A_i = Rz(theta_off_i + dtheta_i + q_i') · Tz(d_i + dd_i) · Tx(a_i + da_i)
          · Rx(alpha_i + dalpha_i) · Ry(dbeta_i)
    q_i' = q_i - play_i · s_i    (backlash: s_i = +1 / -1 the direction joint i last moved in,
                                  0 when unknown: the middle of the play)
    flange_T_tool' = the nominal tool frame with its origin (the probe's ball centre) moved by
                     ``tool`` (mm, flange frame)

``Ry(dbeta)`` is Hayati's extra rotation: for consecutive parallel axes (the AR3's J2 and J3,
alpha2 = 0) the common normal of standard DH is not unique, so a small tilt of J3 about the
upper arm's y axis would need a huge change of d2; ``dbeta2`` describes that tilt with a small
number. Elsewhere ``dbeta`` is redundant and the identification leaves it at zero.

``play_i`` is half of joint i's backlash: its output lags the motor by that much behind the
direction it was driven in last, so the same step count puts the joint ``2 play_i`` apart
when reached from either side. Touches made while moving (:class:`aracmm.machine.ArmMachine`
knows each joint's direction at a contact) tell it from the joint's zero ``dtheta_i`` when
each joint arrives from both sides in some of them.

The flattened parameter vector (:data:`PARAM_NAMES`, ``P = 45``) is the base (6), the joints
row by row (6 x 6: dtheta, dd, da, dalpha, dbeta, play) and the tool (3). With every parameter
zero, :func:`fk` equals :func:`aracmm.kinematics.fk` exactly (same operations, same order).

IK on a calibrated model (:func:`ik`, :func:`refine_ik`): the nominal closed form gives a start
on every branch, damped Newton on the calibrated chain takes it to ``tol_mm`` (1e-9 mm, rotation
at the characteristic length), batched and threaded like :func:`aracmm.kinematics.ik`.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from aracmm import kinematics as K
from aracmm.calibration.ik_newton import CHUNK, Chain, refine

F64 = NDArray[np.float64]

JOINT_TERMS: tuple[str, ...] = ("dtheta", "dd", "da", "dalpha", "dbeta", "play")
N_TERMS = len(JOINT_TERMS)
BASE_TERMS: tuple[str, ...] = ("tx", "ty", "tz", "rx", "ry", "rz")
TOOL_TERMS: tuple[str, ...] = ("x", "y", "z")
#: Names of the flattened parameters, in order: ``base.tx`` .. ``J1.dtheta`` .. ``tool.z``.
PARAM_NAMES: tuple[str, ...] = (
    tuple(f"base.{t}" for t in BASE_TERMS)
    + tuple(f"J{i + 1}.{t}" for i in range(6) for t in JOINT_TERMS)
    + tuple(f"tool.{t}" for t in TOOL_TERMS)
)
N_PARAMS = len(PARAM_NAMES)
#: True where a flattened parameter is an angle (rad), False where it is a length (mm).
IS_ANGLE: NDArray[np.bool_] = np.array(
    [
        n.split(".")[1] in ("rx", "ry", "rz", "dtheta", "dalpha", "dbeta", "play")
        for n in PARAM_NAMES
    ]
)


@dataclass(frozen=True)
class CalibrationParams:
    """Small corrections to the nominal arm (see the module docstring for the chain).

    ``base`` ``(6,)``: tx, ty, tz (mm) and rx, ry, rz (rad, fixed-axis X-Y-Z as in
    :mod:`aracmm.transforms`), the base frame's pose in the world. ``joints`` ``(6, 6)``: per
    joint dtheta (the joint zero, rad), dd, da (mm), dalpha, dbeta, play (half the backlash,
    rad). ``tool`` ``(3,)``: the
    ball centre's correction in the flange frame (mm).
    """

    base: F64 = field(default_factory=lambda: np.zeros(6))
    joints: F64 = field(default_factory=lambda: np.zeros((6, N_TERMS)))
    tool: F64 = field(default_factory=lambda: np.zeros(3))

    def __post_init__(self) -> None:
        for name, shape in (("base", (6,)), ("joints", (6, N_TERMS)), ("tool", (3,))):
            v = np.array(getattr(self, name), dtype=float)
            if v.shape != shape:
                raise ValueError(f"CalibrationParams.{name} must have shape {shape}, got {v.shape}")
            if not np.all(np.isfinite(v)):
                raise ValueError(f"CalibrationParams.{name} contains NaN or infinite values")
            v.setflags(write=False)
            object.__setattr__(self, name, v)

    @classmethod
    def nominal(cls) -> CalibrationParams:
        """All corrections zero: the nominal arm."""
        return cls()

    @classmethod
    def from_vector(cls, x: ArrayLike) -> CalibrationParams:
        """From the flattened ``(45,)`` vector (order :data:`PARAM_NAMES`; mm and rad)."""
        v = np.asarray(x, dtype=float)
        if v.shape != (N_PARAMS,):
            raise ValueError(f"parameter vector must have shape ({N_PARAMS},), got {v.shape}")
        n = 6 + 6 * N_TERMS
        return cls(v[:6].copy(), v[6:n].reshape(6, N_TERMS).copy(), v[n:].copy())

    def vector(self) -> F64:
        """The flattened ``(45,)`` vector (order :data:`PARAM_NAMES`; mm and rad)."""
        return np.concatenate([self.base, self.joints.ravel(), self.tool])

    @property
    def is_nominal(self) -> bool:
        return not np.any(self.vector())

    def replace(self, **values: float) -> CalibrationParams:
        """A copy with some flattened parameters set, by name (``{"J2.dbeta": 1e-3}``, mm/rad)."""
        v = self.vector()
        for k, val in values.items():
            v[param_index(k.replace("__", "."))] = val
        return CalibrationParams.from_vector(v)

    def to_dict(self) -> dict[str, Any]:
        """Plain lists of floats for TOML/JSON: lengths in mm, angles in degrees."""
        b = self.base.tolist()
        return {
            "base_mm": b[:3],
            "base_deg": np.degrees(self.base[3:]).tolist(),
            "joints": [
                {
                    "dtheta_deg": math.degrees(j[0]),
                    "dd_mm": float(j[1]),
                    "da_mm": float(j[2]),
                    "dalpha_deg": math.degrees(j[3]),
                    "dbeta_deg": math.degrees(j[4]),
                    "play_deg": math.degrees(j[5]),
                }
                for j in self.joints
            ],
            "tool_mm": self.tool.tolist(),
        }

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> CalibrationParams:
        """Inverse of :meth:`to_dict`; missing keys are zero."""
        base = np.zeros(6)
        base[:3] = np.asarray(data.get("base_mm", [0.0, 0.0, 0.0]), dtype=float)
        base[3:] = np.radians(np.asarray(data.get("base_deg", [0.0, 0.0, 0.0]), dtype=float))
        joints = np.zeros((6, N_TERMS))
        rows = data.get("joints", [])
        if len(rows) not in (0, 6):
            raise ValueError(f"calibration 'joints' must list 6 joints, got {len(rows)}")
        for i, row in enumerate(rows):
            joints[i] = [
                math.radians(float(row.get("dtheta_deg", 0.0))),
                float(row.get("dd_mm", 0.0)),
                float(row.get("da_mm", 0.0)),
                math.radians(float(row.get("dalpha_deg", 0.0))),
                math.radians(float(row.get("dbeta_deg", 0.0))),
                math.radians(float(row.get("play_deg", 0.0))),
            ]
        tool = np.asarray(data.get("tool_mm", [0.0, 0.0, 0.0]), dtype=float)
        return cls(base, joints, tool)


def param_index(name: str) -> int:
    """Index of a flattened parameter by name (``"J3.dd"``, ``"tool.z"``, ``"base.rz"``)."""
    try:
        return PARAM_NAMES.index(name)
    except ValueError:
        raise ValueError(f"unknown calibration parameter {name!r}") from None


def nominal(kin: K.Kinematics) -> CalibrationParams:
    """The zero correction for ``kin`` (the parameters are relative to the nominal model)."""
    del kin
    return CalibrationParams.nominal()


# --------------------------------------------------------------------------------------------
# forward kinematics


def base_transform(params: CalibrationParams) -> F64:
    """``(4, 4)`` world_T_base: ``Trans(tx, ty, tz) · Rz(rz) · Ry(ry) · Rx(rx)``."""
    tx, ty, tz, rx, ry, rz = params.base.tolist()
    cx, sx, cy, sy, cz, sz = (
        math.cos(rx),
        math.sin(rx),
        math.cos(ry),
        math.sin(ry),
        math.cos(rz),
        math.sin(rz),
    )
    return np.array(
        [
            [cz * cy, cz * sy * sx - sz * cx, cz * sy * cx + sz * sx, tx],
            [sz * cy, sz * sy * sx + cz * cx, sz * sy * cx - cz * sx, ty],
            [-sy, cy * sx, cy * cx, tz],
            [0.0, 0.0, 0.0, 1.0],
        ]
    )


def base_params_from_transform(world_T_base: ArrayLike) -> F64:
    """``(6,)`` base parameters (mm, rad) of a ``(4, 4)`` rigid transform (inverse of
    :func:`base_transform`; ``ry`` in (-90, 90) deg)."""
    t = np.asarray(world_T_base, dtype=float)
    r = t[:3, :3]
    ry = math.atan2(-r[2, 0], math.hypot(r[0, 0], r[1, 0]))
    rz = math.atan2(r[1, 0], r[0, 0])
    rx = math.atan2(r[2, 1], r[2, 2])
    return np.array([t[0, 3], t[1, 3], t[2, 3], rx, ry, rz])


def tool_transform(kin: K.Kinematics, params: CalibrationParams) -> F64:
    """``(4, 4)`` flange_T_tool of the calibrated model (the ball centre moved by ``tool``)."""
    t = np.array(kin.flange_T_tool, dtype=float)
    t[:3, 3] = t[:3, 3] + params.tool
    return t


def link_transforms(kin: K.Kinematics, params: CalibrationParams, q: ArrayLike) -> F64:
    """``(N, 6, 4, 4)`` calibrated link transforms ``A_i`` for ``(N, 6)`` joint angles (rad).

    Entry by entry the same expressions as :func:`aracmm.kinematics.link_transforms` when the
    corrections are zero (``cos 0 = 1`` and ``sin 0 = 0`` leave every product exact).
    """
    qa = np.atleast_2d(np.asarray(q, dtype=float))
    if qa.shape[-1] != 6:
        raise ValueError(f"joint angles must have shape (N, 6), got {qa.shape}")
    dj = params.joints
    th = qa + kin.theta_offset + dj[:, 0]
    d = kin.d + dj[:, 1]
    a = kin.a + dj[:, 2]
    al = kin.alpha + dj[:, 3]
    be = dj[:, 4]
    ct, st = np.cos(th), np.sin(th)
    ca, sa = np.cos(al), np.sin(al)
    cb, sb = np.cos(be), np.sin(be)
    # Rx(alpha) Ry(beta) = [[cb, 0, sb], [sa sb, ca, -sa cb], [-ca sb, sa, ca cb]]
    out = np.zeros((*qa.shape, 4, 4))
    out[..., 0, 0] = ct * cb - st * (sa * sb)
    out[..., 0, 1] = -st * ca
    out[..., 0, 2] = ct * sb + st * (sa * cb)
    out[..., 0, 3] = a * ct
    out[..., 1, 0] = st * cb + ct * (sa * sb)
    out[..., 1, 1] = ct * ca
    out[..., 1, 2] = st * sb - ct * (sa * cb)
    out[..., 1, 3] = a * st
    out[..., 2, 0] = -ca * sb
    out[..., 2, 1] = sa
    out[..., 2, 2] = ca * cb
    out[..., 2, 3] = d
    out[..., 3, 3] = 1.0
    return out


def driven_joints(params: CalibrationParams, q: ArrayLike, dirs: ArrayLike | None = None) -> F64:
    """``(N, 6)`` the joints' real angles (rad) at step-count angles ``q`` ``(N, 6)`` when each
    joint was last driven in direction ``dirs`` (``(N, 6)`` or ``(6,)``: +1, -1, or 0 when
    unknown): ``q - play * dirs`` (the module docstring). ``dirs`` None: ``q``."""
    qa = np.atleast_2d(np.asarray(q, dtype=float))
    play = params.joints[:, 5]
    if dirs is None or not play.any():
        return qa
    s = np.broadcast_to(np.asarray(dirs, dtype=float), qa.shape)
    return qa - play * s


def fk_frames(
    kin: K.Kinematics, params: CalibrationParams, q: ArrayLike, dirs: ArrayLike | None = None
) -> F64:
    """``(N, 8, 4, 4)`` world frames: base (after the base correction), frames 1..6 (6 is the
    flange) and the calibrated tool frame (its origin is the ball centre); ``dirs`` as in
    :func:`driven_joints`."""
    a = link_transforms(kin, params, driven_joints(params, q, dirs))
    n = a.shape[0]
    out = np.empty((n, 8, 4, 4))
    out[:, 0] = base_transform(params)
    for i in range(6):
        out[:, i + 1] = out[:, i] @ a[:, i]
    out[:, 7] = out[:, 6] @ tool_transform(kin, params)
    return out


def fk(
    kin: K.Kinematics,
    params: CalibrationParams,
    q: ArrayLike,
    *,
    tool: bool = True,
    dirs: ArrayLike | None = None,
) -> F64:
    """``(N, 4, 4)`` world_T_tool (``tool=False``: world_T_flange) of the calibrated arm at
    ``(N, 6)`` joint angles (rad), each joint last driven in ``dirs`` (:func:`driven_joints`;
    None: the step counts' angles). Equal to :func:`aracmm.kinematics.fk` bit for bit when
    every parameter is zero."""
    a = link_transforms(kin, params, driven_joints(params, q, dirs))
    if params.base.any():
        t = base_transform(params) @ a[:, 0]
    else:
        t = a[:, 0]
    for i in range(1, 6):
        t = t @ a[:, i]
    if tool:
        t = t @ tool_transform(kin, params)
    return t


def ball(
    kin: K.Kinematics, params: CalibrationParams, q: ArrayLike, dirs: ArrayLike | None = None
) -> F64:
    """``(N, 3)`` ball centre (mm, world frame) at ``(N, 6)`` joint angles (rad), each joint
    last driven in ``dirs`` (:func:`driven_joints`)."""
    return fk(kin, params, q, dirs=dirs)[:, :3, 3]


def ball_jacobian(
    kin: K.Kinematics, params: CalibrationParams, q: ArrayLike, dirs: ArrayLike | None = None
) -> F64:
    """``(N, 3, 45)``: derivative of the ball centre (mm, world) w.r.t. the flattened parameters
    (per mm or per rad, order :data:`PARAM_NAMES`), analytic; ``dirs`` as in :func:`ball`.

    Every parameter is one elementary motion of the chain: a translation along a unit axis u
    (column u) or a rotation about an axis u through a point o (column ``u x (p - o)``); a
    joint's play turns it like its zero does, by ``-dirs`` (zero where no direction is given).
    """
    qd = driven_joints(params, q, dirs)
    fr = fk_frames(kin, params, qd)
    n = fr.shape[0]
    p = fr[:, 7, :3, 3]
    out = np.zeros((n, 3, N_PARAMS))
    # base: Trans(t) Rz Ry Rx; the rotations are about axes through t
    tx, ty, tz, rx, ry, rz = params.base.tolist()
    del rx
    t0 = np.array([tx, ty, tz])
    ez = np.array([0.0, 0.0, 1.0])
    ey = np.array([-math.sin(rz), math.cos(rz), 0.0])
    ex = fr[0, 0, :3, 0]
    out[:, :, 0:3] = np.eye(3)
    rel = p - t0
    out[:, :, 3] = np.cross(ex, rel)
    out[:, :, 4] = np.cross(ey, rel)
    out[:, :, 5] = np.cross(ez, rel)
    del ty, tz, ry
    th = qd + kin.theta_offset + params.joints[:, 0]
    ct, st = np.cos(th), np.sin(th)
    s = np.zeros_like(qd) if dirs is None else np.broadcast_to(np.asarray(dirs, float), qd.shape)
    for i in range(6):
        f, g = fr[:, i], fr[:, i + 1]
        zf, of = f[:, :3, 2], f[:, :3, 3]
        xg = ct[:, i, None] * f[:, :3, 0] + st[:, i, None] * f[:, :3, 1]
        og, yg = g[:, :3, 3], g[:, :3, 1]
        c = 6 + N_TERMS * i
        out[:, :, c] = np.cross(zf, p - of)
        out[:, :, c + 1] = zf
        out[:, :, c + 2] = xg
        out[:, :, c + 3] = np.cross(xg, p - og)
        out[:, :, c + 4] = np.cross(yg, p - og)
        out[:, :, c + 5] = -s[:, i, None] * out[:, :, c]
    out[:, :, N_PARAMS - 3 :] = fr[:, 6, :3, :3]
    return out


def jacobian(
    kin: K.Kinematics, params: CalibrationParams, q: ArrayLike, *, tool: bool = True
) -> F64:
    """Geometric joint Jacobian ``(N, 6, 6)`` of the calibrated arm in the world frame: rows vx,
    vy, vz (mm/rad), wx, wy, wz; like :func:`aracmm.kinematics.jacobian`."""
    fr = fk_frames(kin, params, q)
    p = fr[:, 7 if tool else 6, :3, 3]
    z = fr[:, :6, :3, 2]
    o = fr[:, :6, :3, 3]
    jv = np.cross(z, p[:, None, :] - o)
    return np.concatenate([np.swapaxes(jv, 1, 2), np.swapaxes(z, 1, 2)], axis=1)


# --------------------------------------------------------------------------------------------
# IK on the calibrated model (the solver: aracmm.calibration.ik_newton; arrays under ik()
# are component-major, (6, M) joints, (8, 6, N) branches)


def _chain(kin: K.Kinematics, params: CalibrationParams) -> Chain:
    """The joints' part of the calibrated chain (:class:`aracmm.calibration.ik_newton.Chain`)."""
    a = link_transforms(kin, params, -(kin.theta_offset + params.joints[:, 0])[None])[0]
    off = kin.theta_offset + params.joints[:, 0]
    return Chain(off[:, None], np.ascontiguousarray(np.swapaxes(a, 1, 2)))


def _flange_targets(kin: K.Kinematics, params: CalibrationParams, poses: F64, tool: bool) -> F64:
    """Tool (or flange) poses in the world to flange poses in the calibrated base frame."""
    out = poses
    if tool:
        out = out @ np.linalg.inv(tool_transform(kin, params))
    if params.base.any():
        out = np.linalg.inv(base_transform(params)) @ out
    return out


def _wrap(kin: K.Kinematics, q: F64) -> F64:
    """Joints ``(6, M)`` into each joint's 360 deg window."""
    lo = kin.wrap_low[:, None]
    return lo + np.mod(q - lo, 2.0 * math.pi)


def _within(kin: K.Kinematics, q: F64) -> NDArray[np.bool_]:
    """``(M,)`` joints ``(6, M)`` inside the limits (with the nominal IK's slack)."""
    lo, hi = kin.q_min[:, None] - K.LIMIT_EPS_RAD, kin.q_max[:, None] + K.LIMIT_EPS_RAD
    return np.all((q >= lo) & (q <= hi), axis=0)


@dataclass(frozen=True)
class Refined:
    """Result of :func:`refine_ik`: ``joints`` ``(N, 6)`` rad (wrapped into each joint's window
    like the nominal IK), ``ok`` ``(N,)`` where the pose is met to ``tol_mm``, and ``error_mm``
    ``(N,)``: position error plus rotation error at the characteristic length (mm)."""

    joints: F64
    ok: NDArray[np.bool_]
    error_mm: F64


def refine_ik(
    kin: K.Kinematics,
    params: CalibrationParams,
    poses: ArrayLike,
    q0: ArrayLike,
    *,
    tol_mm: float = 1e-9,
    tool: bool = True,
    max_iter: int = 12,
    chunk: int = CHUNK,
) -> Refined:
    """Batched damped Newton: joints that put the calibrated arm at ``(N, 4, 4)`` world poses
    (``tool=False``: flange poses), starting from ``(N, 6)`` ``q0`` (rad), e.g. the nominal
    closed form's solution on the wanted branch. Converges quadratically from the nominal
    solution (a few iterations); ``ok`` is False where it did not reach ``tol_mm`` in
    ``max_iter`` iterations (out of reach, or a start on another branch's basin)."""
    t = np.asarray(poses, dtype=float)
    if t.shape == (4, 4):
        t = t[None]
    qs = np.atleast_2d(np.asarray(q0, dtype=float))
    if t.ndim != 3 or t.shape[1:] != (4, 4) or qs.shape != (t.shape[0], 6):
        raise ValueError(f"poses (N, 4, 4) and q0 (N, 6) expected, got {t.shape}, {qs.shape}")
    target = _flange_targets(kin, params, t, tool)
    q, ok, err = refine(
        _chain(kin, params),
        target,
        None,
        np.ascontiguousarray(qs.T),
        kin.characteristic_length_mm,
        tol_mm,
        max_iter,
        chunk,
    )
    return Refined(np.ascontiguousarray(_wrap(kin, q).T), ok, err)


def ik(
    kin: K.Kinematics,
    params: CalibrationParams,
    poses: ArrayLike,
    *,
    near: ArrayLike | None = None,
    branch: int | str | None = None,
    tool: bool = True,
    all_branches: bool = True,
    tol_mm: float = 1e-9,
) -> K.IKResult:
    """IK of the calibrated arm with the semantics of :func:`aracmm.kinematics.ik`.

    ``near`` ``(6,)`` or ``(N, 6)`` rad (default the rest pose) picks the valid branch nearest
    to it, ``branch`` (index or name) picks that branch; ``tool=False`` takes flange poses.
    Returns an :class:`aracmm.kinematics.IKResult` whose ``reachable`` means "Newton met the
    pose to ``tol_mm``" and ``within_limits`` is checked on the refined angles.

    The start of every branch is the nominal closed form on the pose with the base and tool
    corrections taken off exactly (they are a fixed left and right factor). With
    ``all_branches=False`` only the branch picked on those starts is refined (about 8 times
    faster): the other rows of ``solutions`` are then the unrefined starts (off by the joint
    corrections' effect, up to a few mm) with the nominal masks, and where the refined pick
    falls outside the limits or is not met the pose's other branches are refined too (where
    no start is valid, branch 0, or ``branch``, is tried first). ``ok`` is then the same as
    with ``all_branches=True``; the pick differs where the calibration changes the order of
    the branches' distances to ``near`` (near ties; J4/J6 near the wrist singularity; a start
    just outside a limit), a few % of random poses. Like the nominal IK's, ``solutions``,
    ``reachable`` and ``within_limits`` are transposed views of branch-major arrays.
    """
    t = np.asarray(poses, dtype=float)
    if t.shape == (4, 4):
        t = t[None]
    if t.ndim != 3 or t.shape[1:] != (4, 4):
        raise ValueError(f"poses must have shape (N, 4, 4), got {t.shape}")
    if not np.all(np.isfinite(t)):
        raise ValueError("poses contain NaN or infinite values")
    n = t.shape[0]
    b_fixed = -1
    if branch is not None:
        b_fixed = K.branch_index(branch) if isinstance(branch, str) else int(branch)
        if not 0 <= b_fixed < K.N_BRANCHES:
            raise ValueError(f"branch index must be 0..7, got {b_fixed}")
    ref = np.broadcast_to(kin.q_rest if near is None else np.asarray(near, float), (n, 6))
    flange = _flange_targets(kin, params, t, tool)
    start = K.ik(kin, flange, near=ref, branch=branch, tool=False)
    # the branch-major arrays under the nominal result: (8, 6, N) and (8, N), refined in place
    sol = start.solutions.transpose(1, 2, 0)
    reach = start.reachable.T
    lim = start.within_limits.T
    _nudge_stretched(kin, sol, reach)
    ar = np.arange(n)
    if all_branches:
        rows = (np.repeat(np.arange(K.N_BRANCHES), n), np.tile(ar, K.N_BRANCHES))
        _refine_rows(kin, params, flange, sol, reach, lim, rows, tol_mm)
        ok, best = _pick(sol, reach & lim, ref, b_fixed)
    else:
        best = np.where(start.ok, start.branch, max(b_fixed, 0)).astype(np.intp)
        _refine_rows(kin, params, flange, sol, reach, lim, (best, ar), tol_mm)
        ok = reach[best, ar] & lim[best, ar]
        bad = np.nonzero(~ok)[0]
        if bad.size:  # the refined pick is out of the limits or not met: try the others
            b_all = np.tile(np.arange(K.N_BRANCHES), bad.size)
            p_all = np.repeat(bad, K.N_BRANCHES)
            other = b_all != best[p_all]
            _refine_rows(kin, params, flange, sol, reach, lim, (b_all[other], p_all[other]), tol_mm)
            v = reach[:, bad] & lim[:, bad]
            ok[bad], best[bad] = _pick(sol[:, :, bad], v, ref[bad], b_fixed)
    joints = np.where(ok[:, None], sol[best, :, ar], ref)
    return K.IKResult(
        sol.transpose(2, 0, 1),
        reach.T,
        lim.T,
        joints,
        ok,
        np.where(ok, best, -1).astype(np.int8),
    )


def _pick(
    sol: F64, valid: NDArray[np.bool_], ref: F64, b_fixed: int
) -> tuple[NDArray[np.bool_], NDArray[np.intp]]:
    """``ok`` and the branch per pose of ``(8, 6, n)`` solutions and ``(8, n)`` masks: branch
    ``b_fixed`` if >= 0, else the valid one nearest to ``ref`` ``(n, 6)``."""
    n = valid.shape[1]
    if b_fixed >= 0:
        return valid[b_fixed].copy(), np.full(n, b_fixed, dtype=np.intp)
    cost = np.sum((sol - ref.T[None]) ** 2, axis=1)
    cost[~valid] = np.inf
    return np.asarray(valid.any(axis=0)), np.argmin(cost, axis=0)


#: How far (rad) a start at the nominal edge of reach is bent off the stretched elbow.
STRETCH_NUDGE_RAD = 0.05


def _nudge_stretched(kin: K.Kinematics, sol: F64, reach: NDArray[np.bool_]) -> None:
    """Where the nominal closed form found a branch out of reach (its angles are the arm
    stretched towards the point: the elbow singularity), bend the start's elbow by
    :data:`STRETCH_NUDGE_RAD` towards the branch's side, so that Newton starts from a regular
    Jacobian; the calibrated arm may reach a little further than the nominal one. ``sol``
    ``(8, 6, N)``, ``reach`` ``(8, N)``."""
    if reach.all():
        return
    sg = 1.0 if kin.a[1] * -kin.d[3] > 0 else -1.0
    side = np.array(
        [sg if (b // 2 % 2 == 0) == (b // 4 == 0) else -sg for b in range(K.N_BRANCHES)]
    )
    sol[:, 2] += np.where(reach, 0.0, side[:, None] * STRETCH_NUDGE_RAD)


def _refine_rows(
    kin: K.Kinematics,
    params: CalibrationParams,
    flange: F64,
    sol: F64,
    reach: NDArray[np.bool_],
    lim: NDArray[np.bool_],
    rows: tuple[NDArray[np.intp], NDArray[np.intp]],
    tol_mm: float,
) -> None:
    """Refine the (branch, pose) ``rows`` of ``sol`` ``(8, 6, N)`` in place (flange targets,
    base already off) and update the masks ``(8, N)``."""
    b, p = rows
    if b.size == 0:
        return
    q0 = np.ascontiguousarray(sol[b, :, p].T)
    ch = _chain(kin, params)  # the joints' corrections only: base and tool are off
    q, ok, _ = refine(ch, flange, p, q0, kin.characteristic_length_mm, tol_mm, 12, CHUNK)
    q = _wrap(kin, q)
    sol[b, :, p] = q.T
    reach[b, p] = ok
    lim[b, p] = _within(kin, q)
