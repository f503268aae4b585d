"""The planners: straight lines, joint-interpolated moves, and sequences of them.

:func:`plan_line` and :func:`plan_joint_move` check a move (see :mod:`aracmm.motion.checks`) and
return its :class:`~aracmm.motion.plan.SegmentPlan`; :func:`estimate_line_s` and
:func:`estimate_joint_move_s` give its duration from the time law alone; :func:`plan_moves` and
:func:`estimate_moves` chain :class:`LineTo` / :class:`JointTo` moves.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from aracmm import kinematics as K
from aracmm.config import ArmModel
from aracmm.errors import AracmmError
from aracmm.motion.checks import MoveRefusedError, check_line, check_start
from aracmm.motion.limits import TOOL_ACCEL_MARGIN, TOOL_SPEED_MARGIN, joint_limits
from aracmm.motion.line import Line, Samples, adaptive_breaks, joint_derivatives, uniform_breaks
from aracmm.motion.plan import FLAG_PROBE, SegmentPlan
from aracmm.motion.segments import JointPath, LinePath, plan_path
from aracmm.motion.timelaw import fit_law

F64 = NDArray[np.float64]


# --------------------------------------------------------------------------------------------
# straight lines


def _tool_caps(
    model: ArmModel,
    line: Line,
    speed_mm_s: float | None,
    accel_mm_s2: float | None,
) -> tuple[float, float]:
    """Caps on u' and u'' from the tool's linear and angular limits."""
    mot = model.motion
    v_lin = mot.tool_max_speed_mm_s if speed_mm_s is None else speed_mm_s
    a_lin = mot.tool_max_accel_mm_s2 if accel_mm_s2 is None else accel_mm_s2
    v_cap = a_cap = math.inf
    length, angle = line.length_mm, line.angle_rad
    if length > 0:
        v_cap = TOOL_SPEED_MARGIN * v_lin / length
        a_cap = TOOL_ACCEL_MARGIN * a_lin / length
    if angle > 0:
        v_rot = math.radians(mot.tool_max_rot_speed_deg_s)
        a_rot = math.radians(mot.tool_max_rot_accel_deg_s2)
        v_cap = min(v_cap, TOOL_SPEED_MARGIN * v_rot / angle)
        a_cap = min(a_cap, TOOL_ACCEL_MARGIN * a_rot / angle)
    return v_cap, a_cap


def _check_override(name: str, value: float | None, key: str, hi: float, unit: str) -> None:
    if value is None:
        return
    if not (math.isfinite(value) and value > 0):
        raise AracmmError(f"{name} must be a positive number, got {value:g}")
    if value > hi:
        raise AracmmError(
            f"{name} {value:g} {unit} exceeds the configured limit motion.{key} = {hi:g} {unit}"
        )


@dataclass(frozen=True)
class _LineSetup:
    line: Line
    branch: int
    samples: Samples
    dq: F64
    ddq: F64
    v_cap: float
    a_cap: float


def _setup_line(
    model: ArmModel,
    q_start: ArrayLike,
    target: ArrayLike,
    speed_mm_s: float | None,
    accel_mm_s2: float | None,
) -> tuple[F64, _LineSetup | None]:
    mot = model.motion
    _check_override("speed", speed_mm_s, "tool_max_speed_mm_s", mot.tool_max_speed_mm_s, "mm/s")
    _check_override(
        "acceleration", accel_mm_s2, "tool_max_accel_mm_s2", mot.tool_max_accel_mm_s2, "mm/s^2"
    )
    q0 = check_start(model, q_start)
    kin = model.kinematics
    t = np.asarray(target, dtype=float)
    if t.shape == (1, 4, 4):
        t = t[0]
    if t.shape != (4, 4):
        raise AracmmError(f"the target must be a (4, 4) pose, got shape {t.shape}")
    line = Line.between(K.fk(kin, q0[None])[0], t)
    if line.is_zero:
        return q0, None
    samples, branch = check_line(model, line, q0)
    dq, ddq = joint_derivatives(kin, line, samples)
    v_cap, a_cap = _tool_caps(model, line, speed_mm_s, accel_mm_s2)
    return q0, _LineSetup(line, branch, samples, dq, ddq, v_cap, a_cap)


def plan_line(
    model: ArmModel,
    q_start: ArrayLike,
    target: ArrayLike,
    *,
    speed_mm_s: float | None = None,
    accel_mm_s2: float | None = None,
    tolerance_mm: float | None = None,
    probe: bool = False,
    segmentation: Literal["adaptive", "uniform"] = "adaptive",
    uniform_mm: float = 1.0,
    uniform_deg: float = 1.0,
) -> SegmentPlan:
    """Plan a straight line of the probe tip from joints ``q_start`` ``(6,)`` (rad) to the pose
    ``target`` ``(4, 4)`` (base_T_tool, mm).

    The tip moves on the segment between the two positions while the orientation turns by slerp,
    under one trapezoidal time law (tool limits ``speed_mm_s`` / ``accel_mm_s2``, default the
    ``[motion]`` maxima, and every joint's limits). The IK branch of ``q_start`` is kept along the
    whole line. ``segmentation="uniform"`` starts from segments ``uniform_mm`` long (and
    ``uniform_deg`` of rotation) instead of the adaptive spread (a baseline); either way every
    segment is checked against ``tolerance_mm`` (default ``motion.line_tolerance_mm``) and split
    until it holds. ``probe`` sets :data:`FLAG_PROBE` on every segment.

    Raises :class:`MoveRefusedError` (where and why) when a check fails; a line that moves
    nothing gives an empty plan.
    """
    tol = model.motion.line_tolerance_mm if tolerance_mm is None else float(tolerance_mm)
    if not (math.isfinite(tol) and 1e-4 <= tol <= 10.0):
        raise AracmmError(f"tolerance must be between 0.0001 and 10 mm, got {tol:g}")
    if segmentation not in ("adaptive", "uniform"):
        raise AracmmError(f"segmentation must be 'adaptive' or 'uniform', got {segmentation!r}")
    q0, setup = _setup_line(model, q_start, target, speed_mm_s, accel_mm_s2)
    kin = model.kinematics
    if setup is None:
        return SegmentPlan.empty(K.angles_to_steps(kin, q0[None])[0])
    if segmentation == "adaptive":
        u_s = adaptive_breaks(model, setup.line, setup.samples, tol)
    else:
        if not (uniform_mm > 0 and uniform_deg > 0):
            raise AracmmError("uniform segment length and angle must be positive")
        u_s = uniform_breaks(setup.line, uniform_mm, uniform_deg)
    path = LinePath(model, setup.line, setup.branch)
    plan = plan_path(
        model,
        path,
        q0,
        setup.samples,
        setup.dq,
        setup.ddq,
        u_s,
        setup.v_cap,
        setup.a_cap,
        FLAG_PROBE if probe else 0,
        setup.line,
        tol,
    )
    return plan


def estimate_line_s(
    model: ArmModel,
    q_start: ArrayLike,
    target: ArrayLike,
    *,
    speed_mm_s: float | None = None,
    accel_mm_s2: float | None = None,
) -> float:
    """Duration (s) of :func:`plan_line` for the same move, from its time law alone.

    Runs the same checks (and raises the same :class:`MoveRefusedError`) but does not segment,
    so it is a few times cheaper; it agrees with the planned duration except where the
    shortest-segment rule or the final check of the emitted segments slows the plan down.
    """
    _, setup = _setup_line(model, q_start, target, speed_mm_s, accel_mm_s2)
    if setup is None:
        return 0.0
    lim = joint_limits(model)
    law = fit_law(setup.dq, setup.ddq, lim.vplan, lim.aplan, setup.v_cap, setup.a_cap)
    return max(law.duration_s, model.motion.min_segment_ms * 1e-3)


# --------------------------------------------------------------------------------------------
# joint-interpolated moves


def _setup_joint(
    model: ArmModel, q_start: ArrayLike, q_end: ArrayLike, speed_fraction: float
) -> tuple[F64, F64, float]:
    if not (math.isfinite(speed_fraction) and 0 < speed_fraction <= 1):
        raise AracmmError(f"speed fraction must be in (0, 1], got {speed_fraction:g}")
    q0 = check_start(model, q_start)
    q1 = np.asarray(q_end, dtype=float)
    if q1.shape != (6,) or not np.all(np.isfinite(q1)):
        raise AracmmError(f"target joints must be 6 finite angles, got {q1.tolist()}")
    kin = model.kinematics
    for j in range(6):
        if q1[j] < kin.q_min[j] - K.LIMIT_EPS_RAD or q1[j] > kin.q_max[j] + K.LIMIT_EPS_RAD:
            side, limit = (
                ("lower", kin.q_min[j])
                if q1[j] < kin.q_min[j]
                else (
                    "upper",
                    kin.q_max[j],
                )
            )
            raise MoveRefusedError(
                f"at the target: J{j + 1} = {math.degrees(q1[j]):.3f} deg is beyond its {side}"
                f" limit {math.degrees(limit):g} deg",
                kind="limit",
                fraction=1.0,
                joint=j + 1,
                limit_deg=math.degrees(limit),
            )
    q1 = np.clip(q1, kin.q_min, kin.q_max)
    dq = q1 - q0
    lim = joint_limits(model)
    with np.errstate(divide="ignore"):
        v_cap = speed_fraction * float(np.min(np.where(dq != 0, lim.vplan / np.abs(dq), np.inf)))
    return q0, q1, v_cap


def plan_joint_move(
    model: ArmModel,
    q_start: ArrayLike,
    q_end: ArrayLike,
    *,
    speed_fraction: float = 1.0,
    probe: bool = False,
) -> SegmentPlan:
    """Plan a joint-interpolated move from ``q_start`` to ``q_end`` (``(6,)`` rad each).

    All joints start and stop together (the slowest one sets the pace, at ``speed_fraction`` of
    its speed limit); the tool does not move on a straight line. Both ends must lie inside the
    joint limits (everything between them then does too). ``probe`` sets :data:`FLAG_PROBE`.
    """
    q0, q1, v_cap = _setup_joint(model, q_start, q_end, speed_fraction)
    kin = model.kinematics
    start = K.angles_to_steps(kin, q0[None])[0]
    if not math.isfinite(v_cap):  # the joints do not move
        return SegmentPlan.empty(start)
    step = math.radians(model.motion.max_joint_step_deg)
    n = max(1, math.ceil(float(np.abs(q1 - q0).max()) / (0.95 * step)))
    u_s = np.linspace(0.0, 1.0, n + 1)
    dq = (q1 - q0)[None]
    return plan_path(
        model,
        JointPath(q0, q1),
        q0,
        Samples(np.array([0.0, 1.0]), np.stack([q0, q1])),
        dq,
        np.zeros_like(dq),
        u_s,
        v_cap,
        math.inf,
        FLAG_PROBE if probe else 0,
        None,
        math.nan,
    )


def estimate_joint_move_s(
    model: ArmModel, q_start: ArrayLike, q_end: ArrayLike, *, speed_fraction: float = 1.0
) -> float:
    """Duration (s) of :func:`plan_joint_move` for the same move, from its time law alone."""
    q0, q1, v_cap = _setup_joint(model, q_start, q_end, speed_fraction)
    if not math.isfinite(v_cap):
        return 0.0
    lim = joint_limits(model)
    dq = (q1 - q0)[None]
    law = fit_law(dq, np.zeros_like(dq), lim.vplan, lim.aplan, v_cap, math.inf)
    return max(law.duration_s, model.motion.min_segment_ms * 1e-3)


# --------------------------------------------------------------------------------------------
# sequences of moves


@dataclass(frozen=True, eq=False)
class LineTo:
    """A straight line to ``pose`` ``(4, 4)`` (see :func:`plan_line`)."""

    pose: F64
    probe: bool = False
    speed_mm_s: float | None = None


@dataclass(frozen=True, eq=False)
class JointTo:
    """A joint-interpolated move to ``q`` ``(6,)`` rad (see :func:`plan_joint_move`)."""

    q: F64
    probe: bool = False
    speed_fraction: float = 1.0


Move = LineTo | JointTo


@dataclass(frozen=True)
class SequenceEstimate:
    """Durations (s) of the moves of a sequence, their total, and the joints at the end."""

    durations_s: F64 = field(repr=False)
    end_q: F64 = field(repr=False)

    @property
    def total_s(self) -> float:
        return float(self.durations_s.sum())


def plan_moves(model: ArmModel, q_start: ArrayLike, moves: Sequence[Move]) -> list[SegmentPlan]:
    """Plan ``moves`` one after the other; each starts where the previous one's steps end.

    A refused move raises :class:`MoveRefusedError` (with ``move`` set to its index) and
    nothing is returned.
    """
    kin = model.kinematics
    q = np.asarray(q_start, dtype=float)
    out: list[SegmentPlan] = []
    for i, m in enumerate(moves):
        try:
            if isinstance(m, LineTo):
                p = plan_line(model, q, m.pose, speed_mm_s=m.speed_mm_s, probe=m.probe)
            else:
                p = plan_joint_move(model, q, m.q, speed_fraction=m.speed_fraction, probe=m.probe)
        except MoveRefusedError as exc:
            exc.args = (f"move {i + 1} of {len(moves)}: {exc.args[0]}",)
            exc.move = i
            raise
        out.append(p)
        q = K.steps_to_angles(kin, p.end_steps[None])[0]
    return out


def estimate_moves(model: ArmModel, q_start: ArrayLike, moves: Sequence[Move]) -> SequenceEstimate:
    """Duration estimates for a sequence of moves (an ETA), without segmenting any of them."""
    q = np.asarray(q_start, dtype=float)
    kin = model.kinematics
    durations = np.zeros(len(moves))
    for i, m in enumerate(moves):
        if isinstance(m, LineTo):
            durations[i] = estimate_line_s(model, q, m.pose, speed_mm_s=m.speed_mm_s)
            r = K.ik(kin, np.asarray(m.pose, dtype=float)[None], near=q)
            if not r.ok[0]:  # pragma: no cover - estimate_line_s has refused it already
                raise AracmmError(f"move {i + 1}: the target is unreachable")
            q = r.joints[0]
        else:
            durations[i] = estimate_joint_move_s(model, q, m.q, speed_fraction=m.speed_fraction)
            q = np.asarray(m.q, dtype=float)
    return SequenceEstimate(durations, q)
