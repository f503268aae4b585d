"""Forward and closed-form inverse kinematics of the AR3 (standard DH, spherical wrist).

Pure math, no I/O. Angles in radians, lengths in mm. Batched: joint angles are ``(N, 6)``, poses
``(N, 4, 4)`` (``base_T_tool``, or ``base_T_flange`` with ``tool=False``).

Each link is ``Rz(theta_offset + q) Tz(d) Tx(a) Rx(alpha)``; ``theta = q + theta_offset`` is the
DH angle. The AR3 has a shoulder offset ``a1``, no lateral offsets and a spherical wrist (axes 4,
5, 6 meet at the wrist centre), so Pieper's decoupling gives every solution in closed form:

1. wrist centre ``c = p_flange - d6 * z_flange``;
2. J1 from the wrist centre's azimuth: ``theta1 = atan2(cy, cx)`` (shoulder *front*) or that
   plus 180 deg (shoulder *back*);
3. J2, J3 from the planar two-link problem in the arm plane (law of cosines with atan2, both
   elbow signs: *up* and *down*, named by where the elbow sits relative to the line from the J2
   axis to the wrist centre);
4. J4, J5, J6 from ``R3_6 = R0_3^T R0_6``, which for this DH table is ``Rz(t4) Ry(t5) Rz(t6)``
   (Z-Y-Z Euler angles): ``t5 = atan2(+-sqrt(r13^2 + r23^2), r33)`` (*noflip* / *flip*),
   ``t4 = atan2(r23, r13)`` and t6 from the remaining rotation given t4 and t5, so that any
   rounding in t4 is absorbed by t6 and the pose is met to machine precision.

Branch ``b = 4 * shoulder + 2 * elbow + wrist`` with shoulder 0 front / 1 back, elbow 0 up /
1 down, wrist 0 noflip (theta5 >= 0) / 1 flip; :data:`BRANCH_NAMES` spells them out.

Special cases (documented in docs/kinematics.md and tested):

- wrist centre on the J1 axis (``hypot(cx, cy) < SHOULDER_EPS_MM``): J1 is free; the reference
  configuration's J1 is kept (front) and that plus 180 deg (back).
- wrist singularity (``sin(theta5) < WRIST_EPS``): only theta4 + theta6 is defined; theta4 is
  kept equal to the reference configuration's and theta6 takes the rest.
- edge of reach: the law-of-cosines argument is clipped to [-1, 1] within ``REACH_EPS``; up and
  down elbows then coincide.
- out of reach: ``reachable`` is False; the angles are still finite (the arm stretched towards
  the point), never NaN.
- joint limits: every angle is wrapped into the 360 deg window centred on its range and checked
  against both limits (with ``LIMIT_EPS_RAD`` slack for poses exactly on a limit).
"""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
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


# --------------------------------------------------------------------------------------------
# forward kinematics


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


# --------------------------------------------------------------------------------------------
# inverse kinematics, batched


@dataclass(frozen=True)
class IKResult:
    """All eight branches per pose and the one picked.

    ``solutions`` ``(N, 8, 6)`` rad (finite everywhere), ``reachable`` and ``within_limits``
    ``(N, 8)``; ``valid = reachable & within_limits``. ``joints`` ``(N, 6)`` is the picked valid
    solution (the reference configuration where ``ok`` is False), ``branch`` ``(N,)`` its index
    (-1 where none is valid).
    """

    solutions: F64
    reachable: NDArray[np.bool_]
    within_limits: NDArray[np.bool_]
    joints: F64
    ok: NDArray[np.bool_]
    branch: NDArray[np.int8]

    @property
    def valid(self) -> NDArray[np.bool_]:
        return self.reachable & self.within_limits


def _as_poses(poses: ArrayLike) -> F64:
    t = np.asarray(poses, dtype=float)
    if t.shape == (4, 4):
        t = t[None]
    if t.ndim != 3 or t.shape[1:] != (4, 4):
        raise ValueError(f"poses must have shape (N, 4, 4), got {t.shape}")
    return t


def _reference(kin: Kinematics, near: ArrayLike | None, n: int) -> F64:
    if near is None:
        return np.broadcast_to(kin.q_rest, (n, 6))
    r = np.asarray(near, dtype=float)
    if r.shape == (6,):
        return np.broadcast_to(r, (n, 6))
    if r.shape != (n, 6):
        raise ValueError(f"reference joints must have shape (6,) or ({n}, 6), got {r.shape}")
    return r


def _threads() -> int:
    """Worker threads for large batches: ``$ARACMM_THREADS``, else the usable cores (max 8)."""
    env = os.environ.get("ARACMM_THREADS")
    if env:
        return max(1, int(env))
    try:
        return max(1, min(8, len(os.sched_getaffinity(0))))
    except AttributeError:  # pragma: no cover - not Linux
        return max(1, min(8, os.cpu_count() or 1))


def ik(
    kin: Kinematics,
    poses: ArrayLike,
    *,
    near: ArrayLike | None = None,
    branch: int | str | None = None,
    tool: bool = True,
    chunk: int = 4096,
) -> IKResult:
    """Every IK branch of ``(N, 4, 4)`` poses, the validity masks, and a pick per pose.

    ``near`` ``(6,)`` or ``(N, 6)`` (rad, default the rest pose) is the reference configuration:
    the pick is the valid branch nearest to it (least sum of squared joint differences), and it
    resolves the free angles at the shoulder and wrist singularities. ``branch`` (index or name)
    picks that branch instead, where it is valid. ``tool=False`` takes flange poses.
    """
    t = _as_poses(poses)
    n = t.shape[0]
    ref = _reference(kin, near, n)
    if branch is not None:
        b_fixed = branch_index(branch) if isinstance(branch, str) else int(branch)
        if not 0 <= b_fixed < N_BRANCHES:
            raise ValueError(f"branch index must be 0..7, got {b_fixed}")
    else:
        b_fixed = -1
    if not np.all(np.isfinite(t)):
        raise ValueError("poses contain NaN or infinite values")
    sol = np.empty((n, N_BRANCHES, 6))
    reach = np.empty((n, N_BRANCHES), dtype=bool)
    lim = np.empty((n, N_BRANCHES), dtype=bool)
    pick = np.empty((n, 6))
    ok = np.empty(n, dtype=bool)
    br = np.empty(n, dtype=np.int8)
    if tool:
        tool_T_flange = kin.tool_T_flange
        rot_tf = tool_T_flange[:3, :3]
        p_tf = tool_T_flange[:3, 3]

    def work(s: int) -> None:
        e = min(n, s + chunk)
        tc = t[s:e]
        if tool:
            rot = tc[:, :3, :3] @ rot_tf
            pos = tc[:, :3, 3] + tc[:, :3, :3] @ p_tf
        else:
            rot = tc[:, :3, :3]
            pos = tc[:, :3, 3]
        _solve_chunk(kin, rot, pos, ref[s:e], sol[s:e], reach[s:e], lim[s:e])
        _pick_chunk(sol[s:e], reach[s:e] & lim[s:e], ref[s:e], b_fixed, pick[s:e], ok[s:e], br[s:e])

    starts = range(0, n, chunk)
    workers = min(_threads(), len(starts))
    if workers > 1:
        # numpy releases the GIL inside its loops; chunks write disjoint slices
        with ThreadPoolExecutor(max_workers=workers) as pool:
            list(pool.map(work, starts))
    else:
        for s in starts:
            work(s)
    return IKResult(sol, reach, lim, pick, ok, br)


def _pick_chunk(
    sol: F64,
    valid: NDArray[np.bool_],
    ref: F64,
    b_fixed: int,
    pick: F64,
    ok: NDArray[np.bool_],
    br: NDArray[np.int8],
) -> None:
    if b_fixed >= 0:
        good = valid[:, b_fixed]
        pick[:] = np.where(good[:, None], sol[:, b_fixed], ref)
        ok[:] = good
        br[:] = np.where(good, b_fixed, -1)
        return
    diff = sol - ref[:, None, :]
    cost = np.einsum("nbj,nbj->nb", diff, diff)
    cost[~valid] = np.inf
    best = np.argmin(cost, axis=1)
    rows = np.arange(sol.shape[0])
    good = valid[rows, best]
    pick[:] = np.where(good[:, None], sol[rows, best], ref)
    ok[:] = good
    br[:] = np.where(good, best, -1)


def _solve_chunk(
    kin: Kinematics,
    rot: F64,
    pos: F64,
    ref: F64,
    out: F64,
    reach_out: NDArray[np.bool_],
    lim_out: NDArray[np.bool_],
) -> None:
    """Closed-form IK of one chunk of flange poses into preallocated outputs."""
    off = kin.theta_offset
    d1, a1, a2 = kin.d[0], kin.a[0], kin.a[1]
    el = -kin.d[3]  # forearm length along the elbow's z axis (positive for the AR3)
    d6 = kin.d[5]
    nx, ny, nz = rot[:, 0, 0], rot[:, 1, 0], rot[:, 2, 0]
    ox, oy, oz = rot[:, 0, 1], rot[:, 1, 1], rot[:, 2, 1]
    ax, ay, az = rot[:, 0, 2], rot[:, 1, 2], rot[:, 2, 2]
    cx = pos[:, 0] - d6 * ax
    cy = pos[:, 1] - d6 * ay
    cz = pos[:, 2] - d6 * az

    # J1 (front); on the J1 axis keep the reference
    rho = np.hypot(cx, cy)
    th1 = np.arctan2(cy, cx)
    on_axis = rho < SHOULDER_EPS_MM
    if on_axis.any():
        th1 = np.where(on_axis, ref[:, 0] + off[0], th1)
    c1, s1 = np.cos(th1), np.sin(th1)
    radial = cx * c1 + cy * s1
    v = d1 - cz  # down the arm plane's second axis (frame 1's y axis is world -z)

    # the planar two-link problem for shoulder front (sign +1) and back (-1)
    n = pos.shape[0]
    u = np.empty((2, n))
    u[0] = radial - a1
    u[1] = -radial - a1
    r2 = u * u + v * v
    cphi = (r2 - (a2 * a2 + el * el)) / (2.0 * a2 * el)
    reach2 = np.abs(cphi) <= 1.0 + REACH_EPS
    np.clip(cphi, -1.0, 1.0, out=cphi)
    sphi = np.sqrt(1.0 - cphi * cphi)
    sgn = 1.0 if a2 * el > 0 else -1.0
    # elbow up: +sphi for the front shoulder, -sphi for the back one (see module docstring)
    sphi4 = np.empty((4, n))  # order: front-up, front-down, back-up, back-down
    sphi4[0] = sgn * sphi[0]
    sphi4[1] = -sgn * sphi[0]
    sphi4[2] = -sgn * sphi[1]
    sphi4[3] = sgn * sphi[1]
    cphi4 = cphi[[0, 0, 1, 1]]
    u4 = u[[0, 0, 1, 1]]
    th2 = np.arctan2(v, u4) - np.arctan2(el * sphi4, a2 + el * cphi4)
    phi3 = np.arctan2(sphi4, cphi4)
    th3 = phi3 - 0.5 * math.pi
    psi = th2 + th3
    cpsi, spsi = np.cos(psi), np.sin(psi)

    # entries of R3_6 = R0_3^T R0_6 that the wrist needs; back shoulder negates the J1 terms
    k1 = c1 * ax + s1 * ay
    b1 = c1 * ay - s1 * ax
    m1 = c1 * nx + s1 * ny
    nb = c1 * ny - s1 * nx
    p1 = c1 * ox + s1 * oy
    sh_sign = np.array([1.0, 1.0, -1.0, -1.0])[:, None]
    k4 = sh_sign * k1
    r23 = sh_sign * b1
    m4 = sh_sign * m1
    r21 = sh_sign * nb
    p4 = sh_sign * p1
    r13 = cpsi * k4 - spsi * az
    r33 = spsi * k4 + cpsi * az
    r31 = spsi * m4 + cpsi * nz
    r32 = spsi * p4 + cpsi * oz
    r11 = cpsi * m4 - spsi * nz
    del r32  # theta6 comes from the consistent formula below, which needs r11, r21, r31
    s5 = np.hypot(r13, r23)
    th5 = np.arctan2(s5, r33)
    th4 = np.arctan2(r23, r13)
    th6 = np.arctan2(
        r13 * r21 - r23 * r11,
        r33 * (r13 * r11 + r23 * r21) - s5 * s5 * r31,
    )
    sing = s5 < WRIST_EPS
    if sing.any():
        idx = np.nonzero(sing)
        t4 = (ref[:, 3] + off[3])[idx[1]]
        c4, s4 = np.cos(t4), np.sin(t4)
        c5, s5s = np.cos(th5[idx]), np.sin(th5[idx])
        a11, a21, a31 = r11[idx], r21[idx], r31[idx]
        th4[idx] = t4
        th6[idx] = np.arctan2(c4 * a21 - s4 * a11, c5 * (c4 * a11 + s4 * a21) - s5s * a31)

    # assemble theta (4 arm solutions x 2 wrists, 6 joints, n) then joint angles
    theta = np.empty((4, 2, 6, n))
    theta[:, :, 0, :] = th1
    theta[2:, :, 0, :] += math.pi
    theta[:, :, 1, :] = th2[:, None, :]
    theta[:, :, 2, :] = th3[:, None, :]
    theta[:, 0, 3, :] = th4
    theta[:, 1, 3, :] = th4 + math.pi
    theta[:, 0, 4, :] = th5
    theta[:, 1, 4, :] = -th5
    theta[:, 0, 5, :] = th6
    theta[:, 1, 5, :] = th6 + math.pi
    # wrap into [min, min + 2 pi): floor is several times cheaper than np.mod here
    lo = (kin.wrap_low + kin.theta_offset)[None, None, :, None]
    theta -= lo
    turns = np.floor(theta * (1.0 / TWO_PI))
    theta -= turns * TWO_PI
    theta += lo - kin.theta_offset[None, None, :, None]
    inside = np.all(
        (theta <= (kin.q_max + LIMIT_EPS_RAD)[None, None, :, None])
        & (theta >= (kin.q_min - LIMIT_EPS_RAD)[None, None, :, None]),
        axis=2,
    )
    out[:] = theta.reshape(8, 6, n).transpose(2, 0, 1)
    lim_out[:] = inside.reshape(8, n).T
    reach_out[:] = np.repeat(reach2, 4, axis=0).T


# --------------------------------------------------------------------------------------------
# inverse kinematics, one pose, no numpy (the latency path)


def ik_one(
    kin: Kinematics,
    base_T_tool: Sequence[Sequence[float]] | F64,
    near: Sequence[float] | None = None,
    *,
    tool: bool = True,
) -> tuple[list[list[float]], list[bool], list[bool], int]:
    """The scalar twin of :func:`ik` for a single ``(4, 4)`` pose, in plain Python floats.

    Returns ``(solutions, reachable, within_limits, best)``: eight joint vectors (rad), their
    masks, and the index of the valid branch nearest to ``near`` (-1 if none). The math is the
    same as the batched path, written independently; the tests check that they agree.
    """
    m = base_T_tool.tolist() if isinstance(base_T_tool, np.ndarray) else base_T_tool
    cache = _scalar_cache(kin)
    ref = list(near) if near is not None else cache["rest"]
    if tool:
        rtf, ptf = cache["rot_tf"], cache["p_tf"]
        r = [[sum(m[i][k] * rtf[k][j] for k in range(3)) for j in range(3)] for i in range(3)]
        p = [m[i][3] + sum(m[i][k] * ptf[k] for k in range(3)) for i in range(3)]
    else:
        r = [[m[i][j] for j in range(3)] for i in range(3)]
        p = [m[i][3] for i in range(3)]
    off = cache["off"]
    d1, a1, a2, el, d6 = cache["d1"], cache["a1"], cache["a2"], cache["el"], cache["d6"]
    qmin, qmax, wlo = cache["qmin"], cache["qmax"], cache["wlo"]
    nx, ny, nz = r[0][0], r[1][0], r[2][0]
    ax, ay, az = r[0][2], r[1][2], r[2][2]
    cx, cy, cz = p[0] - d6 * ax, p[1] - d6 * ay, p[2] - d6 * az
    if math.hypot(cx, cy) < SHOULDER_EPS_MM:
        th1f = ref[0] + off[0]
    else:
        th1f = math.atan2(cy, cx)
    v = d1 - cz
    sols: list[list[float]] = []
    reach: list[bool] = []
    lims: list[bool] = []
    sgn = 1.0 if a2 * el > 0 else -1.0
    for sh in (0, 1):
        th1 = th1f + math.pi * sh
        c1, s1 = math.cos(th1), math.sin(th1)
        u = cx * c1 + cy * s1 - a1
        cphi = (u * u + v * v - a2 * a2 - el * el) / (2.0 * a2 * el)
        ok_reach = abs(cphi) <= 1.0 + REACH_EPS
        cphi = min(1.0, max(-1.0, cphi))
        sphi_abs = math.sqrt(1.0 - cphi * cphi)
        k1 = c1 * ax + s1 * ay
        r23 = c1 * ay - s1 * ax
        m1 = c1 * nx + s1 * ny
        r21 = c1 * ny - s1 * nx
        for elb in (0, 1):
            up = (elb == 0) == (sh == 0)
            sphi = sgn * sphi_abs if up else -sgn * sphi_abs
            th2 = math.atan2(v, u) - math.atan2(el * sphi, a2 + el * cphi)
            th3 = math.atan2(sphi, cphi) - 0.5 * math.pi
            psi = th2 + th3
            cp, sp = math.cos(psi), math.sin(psi)
            r13 = cp * k1 - sp * az
            r33 = sp * k1 + cp * az
            r31 = sp * m1 + cp * nz
            r11 = cp * m1 - sp * nz
            s5 = math.hypot(r13, r23)
            th5 = math.atan2(s5, r33)
            if s5 < WRIST_EPS:
                th4 = ref[3] + off[3]
                c4, s4 = math.cos(th4), math.sin(th4)
                c5, s5_ = math.cos(th5), math.sin(th5)
                th6 = math.atan2(c4 * r21 - s4 * r11, c5 * (c4 * r11 + s4 * r21) - s5_ * r31)
            else:
                th4 = math.atan2(r23, r13)
                th6 = math.atan2(
                    r13 * r21 - r23 * r11, r33 * (r13 * r11 + r23 * r21) - s5 * s5 * r31
                )
            for wr in (0, 1):
                if wr == 0:
                    th = (th1, th2, th3, th4, th5, th6)
                else:
                    th = (th1, th2, th3, th4 + math.pi, -th5, th6 + math.pi)
                q = []
                inside = True
                for j in range(6):
                    lo = wlo[j]
                    x = lo + (th[j] - off[j] - lo) % TWO_PI
                    inside = inside and qmin[j] - LIMIT_EPS_RAD <= x <= qmax[j] + LIMIT_EPS_RAD
                    q.append(x)
                sols.append(q)
                reach.append(ok_reach)
                lims.append(inside)
    best, best_cost = -1, math.inf
    for b in range(N_BRANCHES):
        if reach[b] and lims[b]:
            c = sum((sols[b][j] - ref[j]) ** 2 for j in range(6))
            if c < best_cost:
                best, best_cost = b, c
    return sols, reach, lims, best


_SCALAR_CACHE: dict[int, dict[str, Any]] = {}


def _scalar_cache(kin: Kinematics) -> dict[str, Any]:
    key = id(kin)
    c = _SCALAR_CACHE.get(key)
    if c is None or c["kin"] is not kin:
        tf = kin.tool_T_flange
        c = {
            "kin": kin,
            "rot_tf": tf[:3, :3].tolist(),
            "p_tf": tf[:3, 3].tolist(),
            "off": kin.theta_offset.tolist(),
            "d1": float(kin.d[0]),
            "a1": float(kin.a[0]),
            "a2": float(kin.a[1]),
            "el": float(-kin.d[3]),
            "d6": float(kin.d[5]),
            "wlo": kin.wrap_low.tolist(),
            "qmin": kin.q_min.tolist(),
            "qmax": kin.q_max.tolist(),
            "rest": kin.q_rest.tolist(),
        }
        _SCALAR_CACHE[key] = c
    return c


def explain_failure(
    kin: Kinematics,
    result: IKResult,
    i: int,
    pose_xyz: Sequence[float] | None = None,
    branch: int | str | None = None,
) -> str:
    """One line saying why pose ``i`` of an :class:`IKResult` has no valid solution."""
    where = ""
    if pose_xyz is not None:
        where = f"X {pose_xyz[0]:g} Y {pose_xyz[1]:g} Z {pose_xyz[2]:g}: "
    if branch is not None:
        b = branch_index(branch) if isinstance(branch, str) else int(branch)
        name = BRANCH_NAMES[b]
        if not result.reachable[i, b]:
            return f"{where}out of the arm's reach on branch {name}"
        if not result.within_limits[i, b]:
            return f"{where}branch {name} {_limit_text(kin, result.solutions[i, b])}"
        return f"{where}branch {name} is valid"  # pragma: no cover - caller checks ok first
    if not result.reachable[i].any():
        return (
            f"{where}the wrist centre is out of the arm's reach "
            f"(upper arm {abs(kin.a[1]):g} mm + forearm {abs(kin.d[3]):g} mm)"
        )
    # reachable but every branch breaks a limit: report the branch that is closest to valid
    best, best_excess = 0, math.inf
    for b in range(N_BRANCHES):
        if not result.reachable[i, b]:
            continue
        q = result.solutions[i, b]
        excess = float(np.sum(np.maximum(kin.q_min - q, 0) + np.maximum(q - kin.q_max, 0)))
        if excess < best_excess:
            best, best_excess = b, excess
    return (
        f"{where}reachable only outside the joint limits; nearest branch "
        f"{BRANCH_NAMES[best]} {_limit_text(kin, result.solutions[i, best])}"
    )


def _limit_text(kin: Kinematics, q: F64) -> str:
    parts = []
    for j in range(6):
        if q[j] < kin.q_min[j] - LIMIT_EPS_RAD or q[j] > kin.q_max[j] + LIMIT_EPS_RAD:
            parts.append(
                f"needs J{j + 1} = {math.degrees(q[j]):.2f} deg, limits "
                f"[{math.degrees(kin.q_min[j]):g}, {math.degrees(kin.q_max[j]):g}]"
            )
    return "; ".join(parts)
