"""Closed-form inverse kinematics of the AR3 (standard DH, spherical wrist): :func:`ik`, batched
(and threaded for large batches), its scalar twin :func:`ik_one`, and :func:`explain_failure`.

Pure math, no I/O. Angles in radians, lengths in mm. Poses are ``(N, 4, 4)`` (``base_T_tool``,
or ``base_T_flange`` with ``tool=False``), joint angles ``(N, 6)``.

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
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from aracmm.kinematics.arm import (
    BRANCH_NAMES,
    LIMIT_EPS_RAD,
    N_BRANCHES,
    REACH_EPS,
    SHOULDER_EPS_MM,
    TWO_PI,
    WRIST_EPS,
    Kinematics,
    branch_index,
)

F64 = NDArray[np.float64]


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


def run_in_chunks(n: int, chunk: int, work: Callable[[int, int], None]) -> None:
    """``work(start, end)`` over ``0..n`` in chunks of ``chunk``, on :func:`_threads` threads
    when there is more than one chunk (numpy releases the GIL inside its loops; the chunks
    must write disjoint slices)."""
    starts = range(0, n, chunk)
    workers = min(_threads(), len(starts))
    if workers > 1:
        from concurrent.futures import ThreadPoolExecutor  # only here: start-up cost

        with ThreadPoolExecutor(max_workers=workers) as pool:
            list(pool.map(lambda s: work(s, min(n, s + chunk)), starts))
    else:
        for s in starts:
            work(s, min(n, s + chunk))


def ik(
    kin: Kinematics,
    poses: ArrayLike,
    *,
    near: ArrayLike | None = None,
    branch: int | str | None = None,
    tool: bool = True,
    chunk: int = 4096,
    small: int = 8,
) -> IKResult:
    """Every IK branch of ``(N, 4, 4)`` poses, the validity masks, and a pick per pose.

    ``near`` ``(6,)`` or ``(N, 6)`` (rad, default the rest pose) is the reference configuration:
    the pick is the valid branch nearest to it (least sum of squared joint differences), and it
    resolves the free angles at the shoulder and wrist singularities. ``branch`` (index or name)
    picks that branch instead, where it is valid. ``tool=False`` takes flange poses.

    Batches of at most ``small`` poses take the scalar path (:func:`ik_one`, no numpy
    overhead: the planners call IK on a handful of poses very often); larger ones are solved in
    chunks of ``chunk`` poses (sized to stay in cache) on
    :func:`_threads` threads. ``solutions``, ``reachable`` and ``within_limits`` are
    transposed views of branch-major arrays (``(8, 6, N)`` underneath), which is what makes the
    solver fast; index them as usual, or ``np.ascontiguousarray`` them if that matters.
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
    if n <= small:
        return _ik_small(kin, t, ref, b_fixed, tool)
    sol = np.empty((N_BRANCHES, 6, n))
    reach = np.empty((N_BRANCHES, n), dtype=bool)
    lim = np.empty((N_BRANCHES, n), dtype=bool)
    pick = np.empty((n, 6))
    ok = np.empty(n, dtype=bool)
    br = np.empty(n, dtype=np.int8)
    if tool:
        tf_ = kin.tool_T_flange
    else:
        tf_ = np.eye(4)
    consts = _consts(kin)

    def work(s: int, e: int) -> None:
        _solve_chunk(
            consts,
            t[s:e],
            tf_,
            ref[s:e],
            b_fixed,
            sol[:, :, s:e],
            reach[:, s:e],
            lim[:, s:e],
            pick[s:e],
            ok[s:e],
            br[s:e],
        )

    run_in_chunks(n, chunk, work)
    return IKResult(sol.transpose(2, 0, 1), reach.T, lim.T, pick, ok, br)


def _singular_split(sum46: F64, ref4: F64, q_min: Sequence[float], q_max: Sequence[float]) -> F64:
    """At the wrist singularity only q4 + q6 (``sum46``) is defined: the q4 nearest to the
    reference's such that q4 and ``q6 = sum46 - q4`` (mod 2 pi) are both inside their limits;
    the reference's q4 where no split fits."""
    best = np.array(ref4, dtype=float, copy=True)
    best_d = np.full(best.shape, np.inf)
    for m in range(-2, 3):
        lo = np.maximum(q_min[3], sum46 + TWO_PI * m - q_max[5])
        hi = np.minimum(q_max[3], sum46 + TWO_PI * m - q_min[5])
        cand = np.clip(ref4, lo, np.maximum(lo, hi))
        d = np.abs(cand - ref4)
        better = (lo <= hi) & (d < best_d)
        best = np.where(better, cand, best)
        best_d = np.where(better, d, best_d)
    return best


def _ik_small(kin: Kinematics, t: F64, ref: F64, b_fixed: int, tool: bool) -> IKResult:
    n = t.shape[0]
    sol = np.empty((n, N_BRANCHES, 6))
    reach = np.empty((n, N_BRANCHES), dtype=bool)
    lim = np.empty((n, N_BRANCHES), dtype=bool)
    pick = np.empty((n, 6))
    ok = np.empty(n, dtype=bool)
    br = np.empty(n, dtype=np.int8)
    refs = ref.tolist()
    for i in range(n):
        s_, r_, l_, best = ik_one(kin, t[i], refs[i], tool=tool)
        sol[i], reach[i], lim[i] = s_, r_, l_
        if b_fixed >= 0:
            best = b_fixed if (r_[b_fixed] and l_[b_fixed]) else -1
        ok[i] = best >= 0
        br[i] = best
        pick[i] = sol[i, best] if best >= 0 else ref[i]
    return IKResult(sol, reach, lim, pick, ok, br)


_CONSTS: dict[int, tuple[Kinematics, _Consts]] = {}


def _consts(kin: Kinematics) -> _Consts:
    hit = _CONSTS.get(id(kin))
    if hit is None or hit[0] is not kin:
        hit = (kin, _Consts.of(kin))
        _CONSTS[id(kin)] = hit
    return hit[1]


@dataclass(frozen=True)
class _Consts:
    """Per-arm constants of the batched solver, as Python floats."""

    off: tuple[float, ...]
    d1: float
    a1: float
    a2: float
    el: float
    d6: float
    lo_theta: tuple[float, ...]  # wrap window start in DH-angle space
    wrap_low: tuple[float, ...]
    q_min: tuple[float, ...]
    q_max: tuple[float, ...]
    split_min: tuple[float, ...]  # the true limits: a split lands inside the slack, not on it
    split_max: tuple[float, ...]

    @classmethod
    def of(cls, kin: Kinematics) -> _Consts:
        return cls(
            off=tuple(kin.theta_offset.tolist()),
            d1=float(kin.d[0]),
            a1=float(kin.a[0]),
            a2=float(kin.a[1]),
            el=float(-kin.d[3]),
            d6=float(kin.d[5]),
            lo_theta=tuple((kin.wrap_low + kin.theta_offset).tolist()),
            wrap_low=tuple(kin.wrap_low.tolist()),
            q_min=tuple((kin.q_min - LIMIT_EPS_RAD).tolist()),
            q_max=tuple((kin.q_max + LIMIT_EPS_RAD).tolist()),
            split_min=tuple(kin.q_min.tolist()),
            split_max=tuple(kin.q_max.tolist()),
        )


def _solve_chunk(
    c: _Consts,
    t: F64,
    tool_T_flange: F64,
    ref: F64,
    b_fixed: int,
    sol: F64,
    reach_out: NDArray[np.bool_],
    lim_out: NDArray[np.bool_],
    pick: F64,
    ok: NDArray[np.bool_],
    br: NDArray[np.int8],
) -> None:
    """Closed-form IK of one chunk of tool poses, written into ``(8, 6, n)`` outputs."""
    n = t.shape[0]
    pi = math.pi
    # flange frame: only its x (n) and z (a) axes and its origin are needed; one matmul gives
    # them, transposed to contiguous rows so that every later operation streams
    m = np.zeros((4, 3))
    m[:3, 0] = tool_T_flange[:3, 0]
    m[:3, 1] = tool_T_flange[:3, 2]
    m[:, 2] = tool_T_flange[:, 3]
    rows_ = np.ascontiguousarray((t @ m).reshape(n, 12).T)  # row 3*i + k: component i of col k
    nx, ny, nz = rows_[0], rows_[3], rows_[6]
    ax, ay, az = rows_[1], rows_[4], rows_[7]
    px, py, pz = rows_[2], rows_[5], rows_[8]
    cx = px - c.d6 * ax
    cy = py - c.d6 * ay
    cz = pz - c.d6 * az

    # J1: azimuth of the wrist centre (front); on the J1 axis keep the reference
    rho = np.sqrt(cx * cx + cy * cy)
    th1 = np.arctan2(cy, cx)
    on_axis = rho < SHOULDER_EPS_MM
    if on_axis.any():
        th1 = np.where(on_axis, ref[:, 0] + c.off[0], th1)
        c1, s1 = np.cos(th1), np.sin(th1)
    else:
        c1, s1 = cx / rho, cy / rho
    radial = cx * c1 + cy * s1
    v = c.d1 - cz  # frame 1's y axis is world -z

    # planar two-link problem, shoulder front (row 0) and back (row 1)
    u = np.empty((2, n))
    np.subtract(radial, c.a1, out=u[0])
    np.subtract(-radial, c.a1, out=u[1])
    r2 = u * u + v * v
    cphi = (r2 - (c.a2 * c.a2 + c.el * c.el)) * (1.0 / (2.0 * c.a2 * c.el))
    reach2 = np.abs(cphi) <= 1.0 + REACH_EPS
    np.clip(cphi, -1.0, 1.0, out=cphi)
    sphi = np.sqrt(1.0 - cphi * cphi)
    phi = np.arctan2(sphi, cphi)
    sg = 1.0 if c.a2 * c.el > 0 else -1.0
    # arm solutions a = 2*shoulder + elbow: front-up, front-down, back-up, back-down;
    # elbow up is +phi for the front shoulder and -phi for the back one
    sgn4 = np.array([sg, -sg, -sg, sg])[:, None]
    rows = [0, 0, 1, 1]
    sphi4 = sgn4 * sphi[rows]
    cphi4 = cphi[rows]
    phi3 = sgn4 * phi[rows]
    u4 = u[rows]
    r24 = np.maximum(r2[rows], 1e-300)
    k1 = c.a2 + c.el * cphi4
    k2 = c.el * sphi4
    th2 = np.arctan2(v, u4) - np.arctan2(k2, k1)
    th3 = phi3 - 0.5 * pi
    # cos/sin of psi = th2 + th3 without trig: the forearm direction is (u - a2 c2, v - a2 s2)/L
    inv = 1.0 / r24
    c2 = (u4 * k1 + v * k2) * inv
    s2 = (v * k1 - u4 * k2) * inv
    cpsi = (v - c.a2 * s2) * (1.0 / c.el)
    spsi = (c.a2 * c2 - u4) * (1.0 / c.el)

    # entries of R3_6 = R0_3^T R0_6 (Z-Y-Z Euler angles of the wrist); back negates J1 terms
    sh = np.array([1.0, 1.0, -1.0, -1.0])[:, None]
    ka = sh * (c1 * ax + s1 * ay)
    r23 = sh * (c1 * ay - s1 * ax)
    kn = sh * (c1 * nx + s1 * ny)
    r21 = sh * (c1 * ny - s1 * nx)
    r13 = cpsi * ka - spsi * az
    r33 = spsi * ka + cpsi * az
    r31 = spsi * kn + cpsi * nz
    r11 = cpsi * kn - spsi * nz
    s5sq = r13 * r13 + r23 * r23
    s5 = np.sqrt(s5sq)
    th5 = np.arctan2(s5, r33)
    th4 = np.arctan2(r23, r13)
    # theta6 from the rest of the rotation given theta4, theta5 (absorbs rounding in theta4)
    th6 = np.arctan2(r13 * r21 - r23 * r11, r33 * (r13 * r11 + r23 * r21) - s5sq * r31)
    sing = s5 < WRIST_EPS
    if sing.any():
        idx = np.nonzero(sing)
        a11, a21 = r11[idx], r21[idx]
        q4 = _singular_split(
            np.arctan2(a21, a11) - c.off[3] - c.off[5], ref[idx[1], 3], c.split_min, c.split_max
        )
        t4 = np.where(r33[idx] > 0.0, q4, ref[idx[1], 3]) + c.off[3]
        c4, s4 = np.cos(t4), np.sin(t4)
        c5, s5s = np.cos(th5[idx]), np.sin(th5[idx])
        a31 = r31[idx]
        th4[idx] = t4
        th6[idx] = np.arctan2(c4 * a21 - s4 * a11, c5 * (c4 * a11 + s4 * a21) - s5s * a31)

    # joint angles: wrap each distinct value once into its window, check limits, select
    def wrap(theta: F64, j: int) -> F64:
        x = theta - c.lo_theta[j]
        x -= np.floor(x * (1.0 / TWO_PI)) * TWO_PI
        x += c.wrap_low[j]
        return x

    def inside(q: F64, j: int) -> NDArray[np.bool_]:
        return (q >= c.q_min[j]) & (q <= c.q_max[j])

    q1 = wrap(np.stack([th1, th1 + pi]), 0)  # (2, n) by shoulder
    q2, q3 = wrap(th2, 1), wrap(th3, 2)  # (4, n) by arm solution
    q4 = wrap(np.stack([th4, th4 + pi]), 3)  # (2, 4, n) by wrist, arm solution
    q5 = wrap(np.stack([th5, -th5]), 4)
    q6 = wrap(np.stack([th6, th6 + pi]), 5)
    in1 = inside(q1, 0)
    in23 = inside(q2, 1) & inside(q3, 2)
    in456 = inside(q4, 3) & inside(q5, 4) & inside(q6, 5)
    rf = ref.T
    d1 = (q1 - rf[0]) ** 2
    d23 = (q2 - rf[1]) ** 2 + (q3 - rf[2]) ** 2
    d456 = (q4 - rf[3]) ** 2 + (q5 - rf[4]) ** 2 + (q6 - rf[5]) ** 2
    cost = np.empty((N_BRANCHES, n))
    for a in range(4):
        s_ = a // 2
        for w in range(2):
            b = 2 * a + w
            sol[b, 0] = q1[s_]
            sol[b, 1] = q2[a]
            sol[b, 2] = q3[a]
            sol[b, 3] = q4[w, a]
            sol[b, 4] = q5[w, a]
            sol[b, 5] = q6[w, a]
            reach_out[b] = reach2[s_]
            lim_out[b] = in1[s_] & in23[a] & in456[w, a]
            np.add(d1[s_], d23[a], out=cost[b])
            cost[b] += d456[w, a]
    valid = reach_out & lim_out
    if b_fixed >= 0:
        good = valid[b_fixed]
        best = np.full(n, b_fixed, dtype=np.intp)
    else:
        cost[~valid] = np.inf
        best = np.argmin(cost, axis=0)
        good = valid.any(axis=0)
    # gather the picked branch from the distinct values (flat indices are the cheapest gather)
    ar = np.arange(n)
    i_sh, i_arm, i_wa = (
        (best // 4) * n + ar,
        (best // 2) * n + ar,
        ((best % 2) * 4 + best // 2) * n + ar,
    )
    pick[:, 0] = np.take(q1.reshape(-1), i_sh)
    pick[:, 1] = np.take(q2.reshape(-1), i_arm)
    pick[:, 2] = np.take(q3.reshape(-1), i_arm)
    pick[:, 3] = np.take(q4.reshape(-1), i_wa)
    pick[:, 4] = np.take(q5.reshape(-1), i_wa)
    pick[:, 5] = np.take(q6.reshape(-1), i_wa)
    pick[~good] = ref[~good]
    ok[:] = good
    br[:] = np.where(good, best, -1)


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
    (m0, m1, m2) = m[0], m[1], m[2]
    if tool:
        # flange x axis (n), z axis (a) and origin (p) from the tool pose: m @ tool_T_flange
        (t00, t10, t20), (t02, t12, t22), (t03, t13, t23) = cache["tf_cols"]
        nx = m0[0] * t00 + m0[1] * t10 + m0[2] * t20
        ny = m1[0] * t00 + m1[1] * t10 + m1[2] * t20
        nz = m2[0] * t00 + m2[1] * t10 + m2[2] * t20
        ax = m0[0] * t02 + m0[1] * t12 + m0[2] * t22
        ay = m1[0] * t02 + m1[1] * t12 + m1[2] * t22
        az = m2[0] * t02 + m2[1] * t12 + m2[2] * t22
        px = m0[0] * t03 + m0[1] * t13 + m0[2] * t23 + m0[3]
        py = m1[0] * t03 + m1[1] * t13 + m1[2] * t23 + m1[3]
        pz = m2[0] * t03 + m2[1] * t13 + m2[2] * t23 + m2[3]
    else:
        nx, ny, nz = m0[0], m1[0], m2[0]
        ax, ay, az = m0[2], m1[2], m2[2]
        px, py, pz = m0[3], m1[3], m2[3]
    off = cache["off"]
    d1, a1, a2, el, d6 = cache["d1"], cache["a1"], cache["a2"], cache["el"], cache["d6"]
    qmin, qmax, wlo, lot = cache["qmin"], cache["qmax"], cache["wlo"], cache["lot"]
    cx, cy, cz = px - d6 * ax, py - d6 * ay, pz - d6 * az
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
                q4 = ref[3]
                if r33 > 0.0:
                    q4 = float(
                        _singular_split(
                            np.array([math.atan2(r21, r11) - off[3] - off[5]]),
                            np.array([ref[3]]),
                            cache["smin"],
                            cache["smax"],
                        )[0]
                    )
                th4 = q4 + off[3]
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
                q = [wlo[j] + (th[j] - lot[j]) % TWO_PI for j in range(6)]
                sols.append(q)
                reach.append(ok_reach)
                lims.append(all(qmin[j] <= q[j] <= qmax[j] for j in range(6)))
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
            "tf_cols": (tf[:3, 0].tolist(), tf[:3, 2].tolist(), tf[:3, 3].tolist()),
            "off": kin.theta_offset.tolist(),
            "d1": float(kin.d[0]),
            "a1": float(kin.a[0]),
            "a2": float(kin.a[1]),
            "el": float(-kin.d[3]),
            "d6": float(kin.d[5]),
            "wlo": kin.wrap_low.tolist(),
            "lot": (kin.wrap_low + kin.theta_offset).tolist(),
            "qmin": (kin.q_min - LIMIT_EPS_RAD).tolist(),
            "qmax": (kin.q_max + LIMIT_EPS_RAD).tolist(),
            "smin": kin.q_min.tolist(),
            "smax": kin.q_max.tolist(),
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
