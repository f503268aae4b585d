"""Pre-send checks along a line, and :class:`MoveRefusedError` saying where and why a move fails.

Before anything is emitted: the start inside the limits; every check sample along the line
reachable on the start's IK branch (its wrist may pass to the flip partner where the line crosses
the wrist singularity), inside the joint limits and above the arm's conditioning threshold
(:func:`aracmm.kinematics.arm_conditioning`: the elbow and shoulder singularities); no joint
jumping by more than ``max_joint_step_deg`` between neighbouring samples (samples are refined
where joints move fast, so a jump that survives is a branch switch or a flip). A failing check
raises :class:`MoveRefusedError` with the place (mm along the line, the pose) and the reason
(which joint and limit, which singularity).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from aracmm import kinematics as K
from aracmm.config import ArmModel
from aracmm.errors import AracmmError
from aracmm.motion.line import Line, Samples

F64 = NDArray[np.float64]

#: Levels of midpoint refinement where a joint moves faster than max_joint_step between samples.
_REFINE_LEVELS = 40
_REFINE_MIN_DU = 1e-12


class MoveRefusedError(AracmmError):
    """A move that fails a pre-send check; nothing was planned or emitted.

    Attributes say where and why: ``kind`` is one of ``"start"`` (the start joints are outside
    the limits), ``"reach"``, ``"limit"``, ``"singularity"`` or ``"branch"`` (a joint would jump:
    a flip or a change of IK branch); ``fraction`` is the position along the move in [0, 1],
    ``distance_mm`` / ``angle_deg`` the distance along the line and the rotation done so far,
    ``xyz_mm`` the tip position there; ``joint`` (1-based) and ``limit_deg`` name the joint and
    the limit it would pass, ``conditioning`` the Jacobian conditioning at a singularity,
    ``target_reachable`` whether the target pose has any valid IK solution at all, and ``move``
    the index of the move in :func:`~aracmm.motion.plan_moves`.
    """

    def __init__(
        self,
        message: str,
        *,
        kind: str,
        fraction: float = 0.0,
        distance_mm: float = 0.0,
        angle_deg: float = 0.0,
        xyz_mm: tuple[float, float, float] | None = None,
        joint: int | None = None,
        limit_deg: float | None = None,
        conditioning: float | None = None,
        target_reachable: bool = True,
    ) -> None:
        super().__init__(message)
        self.kind = kind
        self.fraction = fraction
        self.distance_mm = distance_mm
        self.angle_deg = angle_deg
        self.xyz_mm = xyz_mm
        self.joint = joint
        self.limit_deg = limit_deg
        self.conditioning = conditioning
        self.target_reachable = target_reachable
        #: Index of the refused move when it came from :func:`~aracmm.motion.plan_moves`.
        self.move: int | None = None

    def __str__(self) -> str:
        return f"move refused: {self.args[0]}"


def _start_branch(r: K.IKResult, q0: F64) -> int:
    """The IK branch of sample 0 (the start pose) that reproduces the start joints."""
    d = np.abs(r.solutions[0] - q0).max(axis=1)
    d[~r.reachable[0]] = np.inf
    b = int(np.argmin(d))
    if d[b] > 1e-6:  # pragma: no cover - FK and IK disagree: a bug, not an input error
        raise RuntimeError(f"no IK branch reproduces the start joints (closest {d[b]:.3g} rad)")
    return b


def check_start(model: ArmModel, q0: ArrayLike) -> F64:
    """The start joints ``(6,)`` (rad) clipped onto the limits, or :class:`MoveRefusedError`
    (kind ``"start"``) when one is outside them by more than ``LIMIT_EPS_RAD``."""
    q = np.asarray(q0, dtype=float)
    if q.shape != (6,):
        raise AracmmError(f"start joints must be 6 angles, got shape {q.shape}")
    if not np.all(np.isfinite(q)):
        raise AracmmError("start joints must be finite numbers")
    kin = model.kinematics
    for j in range(6):
        lo, hi = kin.q_min[j], kin.q_max[j]
        if q[j] < lo - K.LIMIT_EPS_RAD or q[j] > hi + K.LIMIT_EPS_RAD:
            side, lim = ("lower", lo) if q[j] < lo else ("upper", hi)
            raise MoveRefusedError(
                f"the start joints are outside the limits: J{j + 1} = {math.degrees(q[j]):.3f}"
                f" deg, {side} limit {math.degrees(lim):g} deg",
                kind="start",
                joint=j + 1,
                limit_deg=math.degrees(lim),
            )
    return np.clip(q, kin.q_min, kin.q_max)


def solve(
    kin: K.Kinematics, line: Line, u: F64, near: F64, branch: int
) -> tuple[F64, NDArray[np.bool_], NDArray[np.bool_]]:
    """Joint angles at ``u`` on ``branch`` or its wrist partner, whichever is nearer to
    ``near`` (``(6,)`` or one row per sample), and the reach and limit masks.

    A line keeps the start's shoulder and elbow, but may cross the wrist singularity: there the
    continuous solution passes from one wrist branch to the other (J5 changes sign while J4 and
    J6 keep their angles), so each sample takes the wrist variant nearest to its neighbour.
    """
    r = K.ik(kin, line.poses(u), near=near, branch=None)
    return _nearest_wrist(r, np.broadcast_to(near, (len(u), 6)), branch)


def _nearest_wrist(
    r: K.IKResult, near: F64, branch: int
) -> tuple[F64, NDArray[np.bool_], NDArray[np.bool_]]:
    b0, b1 = branch & ~1, branch | 1
    qa, qb = r.solutions[:, b0], r.solutions[:, b1]
    use_b = np.abs(qb - near).max(axis=1) < np.abs(qa - near).max(axis=1)
    q = np.where(use_b[:, None], qb, qa)
    reach = np.where(use_b, r.reachable[:, b1], r.reachable[:, b0])
    lim = np.where(use_b, r.within_limits[:, b1], r.within_limits[:, b0])
    return q, reach, lim


def _continue_wrist(
    r: K.IKResult, q0: F64, branch: int
) -> tuple[F64, NDArray[np.bool_], NDArray[np.bool_]]:
    """Walk the samples in order, each taking the wrist variant nearest to the one before."""
    n = r.solutions.shape[0]
    b0, b1 = branch & ~1, branch | 1
    qa, qb = r.solutions[:, b0], r.solutions[:, b1]
    use_b = np.zeros(n, dtype=bool)
    prev = q0
    for i in range(n):
        use_b[i] = float(np.abs(qb[i] - prev).max()) < float(np.abs(qa[i] - prev).max())
        prev = qb[i] if use_b[i] else qa[i]
    q = np.where(use_b[:, None], qb, qa)
    reach = np.where(use_b, r.reachable[:, b1], r.reachable[:, b0])
    lim = np.where(use_b, r.within_limits[:, b1], r.within_limits[:, b0])
    return q, reach, lim


def _point_problem(
    model: ArmModel, reach: NDArray[np.bool_], lim: NDArray[np.bool_], cond: F64
) -> NDArray[np.bool_]:
    return ~reach | ~lim | (cond < model.motion.min_conditioning)


def check_line(model: ArmModel, line: Line, q0: F64) -> tuple[Samples, int]:
    """Samples along the line that pass every check and the IK branch of the start (which the
    whole line keeps), or :class:`MoveRefusedError`."""
    kin = model.kinematics
    mot = model.motion
    n = 1 + max(
        1,
        math.ceil(line.length_mm / mot.check_spacing_mm),
        math.ceil(math.degrees(line.angle_rad) / mot.check_spacing_deg),
    )
    u = np.linspace(0.0, 1.0, n)
    r = K.ik(kin, line.poses(u), near=q0)
    branch = _start_branch(r, q0)
    q, reach, lim = _continue_wrist(r, q0, branch)
    q[0] = q0
    ok = reach & lim
    step = math.radians(mot.max_joint_step_deg)
    # refine where a joint moves more than `step` between neighbouring samples
    for _ in range(_REFINE_LEVELS):
        jump = np.abs(np.diff(q, axis=0)).max(axis=1)
        bad = np.nonzero((jump > step) & ok[:-1] & ok[1:] & (np.diff(u) > _REFINE_MIN_DU))[0]
        if not bad.size:
            break
        um = 0.5 * (u[bad] + u[bad + 1])
        qm, rm, lm = solve(kin, line, um, 0.5 * (q[bad] + q[bad + 1]), branch)
        u = np.insert(u, bad + 1, um)
        q = np.insert(q, bad + 1, qm, axis=0)
        ok = np.insert(ok, bad + 1, rm & lm)
        reach = np.insert(reach, bad + 1, rm)
        lim = np.insert(lim, bad + 1, lm)
    cond = K.arm_conditioning(kin, q)
    problem = _point_problem(model, reach, lim, cond)
    jump = np.abs(np.diff(q, axis=0)).max(axis=1)
    jumps = np.nonzero((jump > step) & ok[:-1] & ok[1:])[0]
    first_point = int(np.argmax(problem)) if problem.any() else None
    first_jump = int(jumps[0]) if jumps.size else None
    if first_point is None and first_jump is None:
        return Samples(u, q), branch
    if first_jump is not None and (first_point is None or u[first_jump] < u[first_point]):
        i = first_jump
        d = np.abs(q[i + 1] - q[i])
        j = int(np.argmax(d))
        uu = float(u[i])
        raise refusal(model, line, branch, uu, _jump_text(j, d[j]), kind="branch", joint=j + 1)
    assert first_point is not None
    i = first_point
    if i == 0:
        uu, qf, rf, lf, cf = 0.0, q[0], bool(reach[0]), bool(lim[0]), float(cond[0])
    else:
        ua, ub = float(u[i - 1]), float(u[i])
        uu, qf, rf, lf, cf, q_good = _locate(model, line, branch, ua, ub, q[i - 1])
        d = np.abs(qf - q_good)
        if rf and d.max() > step:  # the solution jumps there: a flip, not a slow drift
            j = int(np.argmax(d))
            raise refusal(model, line, branch, uu, _jump_text(j, d[j]), kind="branch", joint=j + 1)
    raise point_refusal(model, line, branch, uu, qf, rf, lf, cf)


def _jump_text(j: int, d: float) -> str:
    return (
        f"J{j + 1} would jump by {math.degrees(d):.1f} deg (a wrist flip or a change of IK "
        "branch: the line passes through a singularity)"
    )


def _locate(
    model: ArmModel, line: Line, branch: int, ua: float, ub: float, qa: F64
) -> tuple[float, F64, bool, bool, float, F64]:
    """Narrow down where the checks start failing between ``ua`` (passes) and ``ub`` (fails).

    Returns the first failing ``u``, its joints, reach, limit and conditioning, and the joints
    of the last passing point just before it.
    """
    kin = model.kinematics
    for _ in range(3):
        uu = np.linspace(ua, ub, 17)[1:]
        q, reach, lim = solve(kin, line, uu, qa, branch)
        cond = K.arm_conditioning(kin, q)
        bad = _point_problem(model, reach, lim, cond)
        if not bad.any():  # not reproducible in between (IK noise at ub): keep ub
            break
        i = int(np.argmax(bad))
        ub = float(uu[i])
        if i > 0:
            ua, qa = float(uu[i - 1]), q[i - 1]
    q, reach, lim = solve(kin, line, np.array([ub]), qa, branch)
    return ub, q[0], bool(reach[0]), bool(lim[0]), float(K.arm_conditioning(kin, q)[0]), qa


def _singularity_name(kin: K.Kinematics, q: F64) -> str:
    """Which arm singularity ``arm_conditioning`` is low for (the wrist one it ignores)."""
    s = K.singularity(kin, q[None])
    elbow = float(s.elbow[0])
    shoulder = float(s.shoulder_mm[0]) / kin.characteristic_length_mm
    if elbow <= shoulder:
        return f"an elbow singularity (J3 at {math.degrees(q[2]):.2f} deg: arm stretched or folded)"
    return "a shoulder singularity (the wrist centre near the J1 axis)"


def point_refusal(
    model: ArmModel,
    line: Line,
    branch: int,
    u: float,
    q: F64,
    reach: bool,
    lim: bool,
    cond: float,
) -> MoveRefusedError:
    """The refusal for a point at ``u`` with joints ``q`` that fails a check: out of reach, past
    a joint limit (which joint and limit), or too close to an arm singularity (which one)."""
    kin = model.kinematics
    if not reach:
        return refusal(
            model,
            line,
            branch,
            u,
            f"out of the arm's reach on branch {K.BRANCH_NAMES[branch]} "
            f"(upper arm {abs(kin.a[1]):g} mm + forearm {abs(kin.d[3]):g} mm)",
            kind="reach",
        )
    if not lim:
        lo = q < kin.q_min - K.LIMIT_EPS_RAD
        hi = q > kin.q_max + K.LIMIT_EPS_RAD
        excess = np.where(lo, kin.q_min - q, 0.0) + np.where(hi, q - kin.q_max, 0.0)
        j = int(np.argmax(excess))
        side, limit = ("lower", kin.q_min[j]) if lo[j] else ("upper", kin.q_max[j])
        needs = f" (needs {math.degrees(q[j]):.2f} deg)" if excess[j] > math.radians(0.01) else ""
        return refusal(
            model,
            line,
            branch,
            u,
            f"J{j + 1} would pass its {side} limit {math.degrees(limit):g} deg{needs}",
            kind="limit",
            joint=j + 1,
            limit_deg=math.degrees(limit),
        )
    return refusal(
        model,
        line,
        branch,
        u,
        f"too close to {_singularity_name(kin, q)}: conditioning {cond:.4f}, minimum "
        f"{model.motion.min_conditioning:g} (motion.min_conditioning)",
        kind="singularity",
        conditioning=cond,
    )


def refusal(
    model: ArmModel, line: Line, branch: int, u: float, reason: str, **kw: Any
) -> MoveRefusedError:
    """A :class:`MoveRefusedError` for ``reason`` at ``u`` on the line (``kw``: its attributes),
    saying also whether and on which branches the target itself is reachable."""
    kin = model.kinematics
    end = K.ik(kin, line.end[None], branch=None)
    where = "at the start" if u <= 0.0 else f"at {line.where(u)}"
    msg = f"{where}: {reason}"
    reachable = bool(end.ok[0])
    if not reachable:
        xyz = [float(v) for v in line.end[:3, 3]]
        msg += f"; the target itself is unreachable ({K.explain_failure(kin, end, 0, xyz)})"
    elif not end.valid[0, branch]:
        ok_names = [K.BRANCH_NAMES[b] for b in range(K.N_BRANCHES) if end.valid[0, b]]
        msg += (
            f"; the target is reachable only on branch {', '.join(ok_names)}, not on this "
            f"move's {K.BRANCH_NAMES[branch]}: travel there with a joint move"
        )
    x, y, z = (float(v) for v in line.positions(u)[0])
    return MoveRefusedError(
        msg,
        fraction=u,
        distance_mm=u * line.length_mm,
        angle_deg=math.degrees(u * line.angle_rad),
        xyz_mm=(x, y, z),
        target_reachable=reachable,
        **kw,
    )
