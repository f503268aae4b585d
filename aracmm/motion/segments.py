"""Turning a joint path into timed segments: int32 step deltas and µs durations.

:func:`plan_path` takes any path of the joints over the path parameter (a :class:`LinePath`,
IK along a checked line, or a :class:`JointPath`, joint-linear), fits the time law, splits the
spatial segments in time (short ones while the speed changes), splits further where a segment
leaves the line by more than the tolerance or moves a joint by more than
``max_joint_step_deg``, rounds each segment end to whole steps (absolute targets, differenced,
so rounding never accumulates) and durations to whole µs, and finally recomputes every joint's
rate and acceleration from the emitted integers, slowing the whole move if one exceeds its limit.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from aracmm import kinematics as K
from aracmm import transforms as tf
from aracmm.config import ArmModel
from aracmm.motion.checks import MoveRefusedError, point_refusal, refusal, solve
from aracmm.motion.limits import joint_limits, segment_ratios
from aracmm.motion.line import DEV_TARGET, Line, Samples, segment_deviation
from aracmm.motion.plan import MAX_SEGMENT_US, Kind, SegmentPlan
from aracmm.motion.timelaw import TimeLaw, fit_law

F64 = NDArray[np.float64]

_MAX_PLAN_ITERATIONS = 12


class MovePath:
    """How the joint angles follow the path parameter ``u`` in [0, 1] of a move."""

    kind: Kind

    def joints(self, u: F64, near: F64) -> F64:
        """``(n, 6)`` joint angles (rad) at ``u`` ``(n,)``; ``near`` ``(n, 6)`` are estimates
        (interpolated from the checked samples) that pick the continuous solution."""
        raise NotImplementedError


class LinePath(MovePath):
    """The joints along a checked :class:`~aracmm.motion.line.Line`: IK on the start's branch
    (or its wrist partner), refused where a point between the check samples fails."""

    kind: Kind = "line"

    def __init__(self, model: ArmModel, line: Line, branch: int) -> None:
        self.model, self.line, self.branch = model, line, branch

    def joints(self, u: F64, near: F64) -> F64:
        q, reach, lim = solve(self.model.kinematics, self.line, u, near, self.branch)
        bad = ~(reach & lim)
        if bad.any():  # between two check samples that passed: refuse here all the same
            i = int(np.argmax(bad))
            cond = float(K.arm_conditioning(self.model.kinematics, q[i : i + 1])[0])
            raise point_refusal(
                self.model, self.line, self.branch, float(u[i]), q[i], bool(reach[i]),
                bool(lim[i]), cond,
            )  # fmt: skip
        return q


class JointPath(MovePath):
    """Joint-linear interpolation from ``q0`` to ``q1`` (rad)."""

    kind: Kind = "joint"

    def __init__(self, q0: F64, q1: F64) -> None:
        self.q0, self.dq = q0, q1 - q0

    def joints(self, u: F64, near: F64) -> F64:
        return self.q0 + u[:, None] * self.dq


def _interp_q(u: F64, us: F64, qs: F64) -> F64:
    return np.stack([np.interp(u, us, qs[:, j]) for j in range(6)], axis=1)


def _temporal_split(law: TimeLaw, u_s: F64, t_min: float, t_ramp: float) -> tuple[F64, F64]:
    """Split the spatial segments ``u_s`` in time: at most ``t_ramp`` long while the speed
    changes, at most the wire format's maximum while cruising, never shorter than ``t_min``
    (unless the spatial segment itself is). Returns the segment ends' ``u`` and times (s)."""
    tt = law.duration_s
    t_s = law.time_at(u_s)
    t_s[0], t_s[-1] = 0.0, tt
    d = np.diff(t_s)
    ramp = (t_s[:-1] < law.t_acc * (1 - 1e-12)) | (t_s[1:] > tt - law.t_acc * (1 - 1e-12))
    cap = np.where(ramp, t_ramp, (MAX_SEGMENT_US - 2) * 1e-6)
    k = np.ceil(d / cap - 1e-9)
    k = np.maximum(1, np.minimum(k, np.floor(d / t_min + 1e-9))).astype(np.int64)
    seg = np.repeat(np.arange(d.shape[0]), k)
    j = np.arange(seg.shape[0]) - np.repeat(np.cumsum(k) - k, k)
    t_all = t_s[seg] + d[seg] * (j / k[seg])
    u_all = u_s[seg].copy()
    new = j > 0
    if new.any():
        u_all[new] = law.position_at(t_all[new])
    return np.append(u_all, 1.0), np.append(t_all, tt)


class _JointCache:
    """Joint angles at path parameters, solved once each (IK for lines), in one batch per call."""

    def __init__(self, path: MovePath, near: Samples, q0: F64, q1: F64) -> None:
        self.path, self.near = path, near
        self.u = np.array([0.0, 1.0])
        self.q = np.stack([q0, q1])

    def __call__(self, u: F64) -> F64:
        i = np.minimum(np.searchsorted(self.u, u), self.u.shape[0] - 1)
        have = self.u[i] == u
        out = np.empty((u.shape[0], 6))
        out[have] = self.q[i[have]]
        if not have.all():
            un = u[~have]
            qn = self.path.joints(un, _interp_q(un, self.near.u, self.near.q))
            out[~have] = qn
            uc = np.concatenate([self.u, un])
            qc = np.concatenate([self.q, qn])
            self.u, first = np.unique(uc, return_index=True)
            self.q = qc[first]
        return out


#: Spatial samples beyond which a line is refused instead of split further (a line that needs
#: this many is passing a singularity where some joint must turn faster than any segment allows).
_MAX_SPATIAL_SAMPLES = 4_000
#: Shortest piece of a line (mm) that may still need splitting.
_MIN_SPLIT_MM = 1e-3


def _check_splittable(
    model: ArmModel,
    path: MovePath,
    line: Line | None,
    u_all: F64,
    idx: NDArray[np.intp],
    q_all: F64,
    n_samples: int,
) -> None:
    """Refuse a line whose segments cannot be made to hold the tolerance by splitting.

    Near the wrist singularity a line whose orientation needs a turn about the (nearly) aligned
    axes 4 and 6 makes J4 and J6 swing by up to half a turn over a vanishing distance; splitting
    such a segment converges nowhere. Refused as a singularity, where it happens.
    """
    if line is None or not isinstance(path, LinePath):
        return
    du = u_all[idx + 1] - u_all[idx]
    tiny = du * max(line.length_mm, 1e-9) < _MIN_SPLIT_MM
    if not tiny.any() and n_samples <= _MAX_SPATIAL_SAMPLES:
        return
    i = int(idx[np.argmax(tiny)]) if tiny.any() else int(idx[0])
    d = np.abs(q_all[i + 1] - q_all[i])
    j = int(np.argmax(d))
    raise refusal(
        model,
        path.line,
        path.branch,
        float(u_all[i]),
        f"too close to the wrist singularity: J{j + 1} would have to turn "
        f"{math.degrees(d[j]):.1f} deg within {du[np.argmax(tiny)] * line.length_mm:.2g} mm "
        "(the line's orientation turns about the aligned axes 4 and 6); move the probe with a "
        "joint move there, or keep its orientation constant",
        kind="singularity",
        joint=j + 1,
    )


#: A move planned to take longer than this (s) is refused: some joint would have to turn so
#: fast that the whole line crawls (a singularity), which is never what was meant.
_MAX_MOVE_S = 600.0


def _refuse_too_slow(
    model: ArmModel, path: MovePath, line: Line | None, duration_s: float, dq: F64
) -> None:
    """Refuse a move whose time law would take longer than :data:`_MAX_MOVE_S`, naming the
    joint with the largest dq/du ``(K, 6)`` and, on a line, about where it peaks."""
    j = int(np.argmax(np.abs(dq).max(axis=0)))
    i = int(np.argmax(np.abs(dq[:, j])))
    reason = (
        f"too close to a singularity: J{j + 1} would have to turn so fast that the move would "
        f"take {duration_s:.0f} s"
    )
    if line is not None and isinstance(path, LinePath):
        u = float(np.interp(i, np.arange(len(dq)), np.linspace(0.0, 1.0, len(dq))))
        raise refusal(model, path.line, path.branch, u, reason, kind="singularity", joint=j + 1)
    raise MoveRefusedError(f"move refused: {reason}", kind="singularity", joint=j + 1)


def plan_path(
    model: ArmModel,
    path: MovePath,
    q0: F64,
    near: Samples,
    dq: F64,
    ddq: F64,
    u_s: F64,
    v_cap: float,
    a_cap: float,
    flags: int,
    line: Line | None,
    tol: float,
) -> SegmentPlan:
    """Time law, temporal splitting, final checks and rounding, for any path.

    ``path`` starts at ``q0`` (rad); ``near`` are its checked samples (their joints guide the
    IK), ``dq`` and ``ddq`` ``(K, 6)`` the joint derivatives at them, ``u_s`` the spatial
    segment ends to start from, ``v_cap`` / ``a_cap`` caps on u' and u'' and ``flags`` the bits
    of every segment; ``line`` and ``tol`` (mm) for a straight line, ``None`` and NaN for a
    joint move. Raises :class:`MoveRefusedError` where the segments cannot be made to hold.
    """
    kin = model.kinematics
    mot = model.motion
    lim = joint_limits(model)
    t_min = mot.min_segment_ms * 1e-3
    t_ramp = mot.accel_segment_ms * 1e-3
    step = math.radians(mot.max_joint_step_deg)
    joints = _JointCache(path, near, q0, near.q[-1])
    start_steps = K.angles_to_steps(kin, q0[None])[0]
    scale = 1.0
    base = fit_law(dq, ddq, lim.vplan, lim.aplan, v_cap, a_cap)
    for _ in range(_MAX_PLAN_ITERATIONS):
        law = base.scaled(scale) if scale != 1.0 else base
        # no spatial segment may be shorter than min_segment_ms: slow the whole move (time
        # scaling stretches every segment by the same factor, so one correction is exact)
        shortest = float(np.diff(law.time_at(u_s)).min())
        if shortest < t_min * (1.0 - 1e-9):
            scale *= t_min / shortest * (1.0 + 1e-6)
            law = base.scaled(scale)
        if law.duration_s > _MAX_MOVE_S:
            _refuse_too_slow(model, path, line, law.duration_s, dq)
        u_all, t_all = _temporal_split(law, u_s, t_min, t_ramp)
        q_all = joints(u_all)
        # geometry of the final segments: tolerance and joint step
        jstep = np.abs(np.diff(q_all, axis=0)).max(axis=1)
        dev = segment_deviation(kin, line, q_all) if line is not None else np.zeros(len(jstep))
        fail = (jstep > step) | (dev > 0.99 * tol)
        if fail.any():
            idx = np.nonzero(fail)[0]
            _check_splittable(model, path, line, u_all, idx, q_all, len(u_s))
            k = np.maximum(
                2,
                np.maximum(
                    np.ceil(np.sqrt(dev[idx] / (DEV_TARGET * tol))),
                    np.ceil(jstep[idx] / (0.95 * step)),
                ),
            ).astype(np.int64)
            seg = np.repeat(idx, k - 1)
            frac = np.arange(seg.shape[0]) - np.repeat(np.cumsum(k - 1) - (k - 1), k - 1) + 1
            u_new = u_all[seg] + (u_all[seg + 1] - u_all[seg]) * frac / np.repeat(k, k - 1)
            u_s = np.unique(np.concatenate([u_s, u_all[idx], u_all[idx + 1], u_new]))
            continue
        t_us = np.rint(t_all * 1e6).astype(np.int64)
        dur = np.diff(t_us)
        abs_steps = K.angles_to_steps(kin, q_all)
        abs_steps[0] = start_steps
        steps = np.diff(abs_steps, axis=0)
        p = K.fk(kin, q_all)
        ratios = segment_ratios(model, steps, dur, q_all, line, p)
        worst_v = max(v for key, v in ratios.items() if "speed" in key)
        worst_a = max(v for key, v in ratios.items() if "accel" in key)
        k_slow = max(worst_v, math.sqrt(worst_a))
        if k_slow > 1.0:
            scale *= k_slow * 1.002
            continue
        pq = K.fk(kin, K.steps_to_angles(kin, abs_steps))
        quant = float(np.linalg.norm(pq[:, :3, 3] - p[:, :3, 3], axis=1).max())
        chord = np.linalg.norm(np.diff(p[:, :3, 3], axis=0), axis=1) / (dur * 1e-6)
        rot = tf.rotation_angle_between(p[0, :3, :3], p[-1, :3, :3])[0]
        return SegmentPlan(
            start_steps,
            steps.astype(np.int32),
            dur.astype(np.uint32),
            np.full(dur.shape[0], flags, np.uint8),
            kind=path.kind,
            ends_q=q_all,
            line_deviation_mm=float(dev.max()) if line is not None else math.nan,
            quantization_mm=quant,
            tolerance_mm=tol if line is not None else math.nan,
            length_mm=float(np.linalg.norm(p[-1, :3, 3] - p[0, :3, 3])),
            rotation_deg=math.degrees(float(rot)),
            peak_tool_speed_mm_s=float(chord.max()),
        )
    # it converges in two or three rounds except where a joint cannot follow the line (a
    # singularity crossed with a turn it cannot make): refuse, never hang or crash
    raise MoveRefusedError(
        "move refused: the segments could not be made to follow the line within the tolerance"
        " and the joint limits (a singularity near the path?); use a joint move",
        kind="singularity",
    )
