"""Straight-line and joint-interpolated moves as timed joint-step segments.

Pure math, no I/O. Angles in radians and lengths in mm inside; times in seconds, except the
emitted segment durations, which are integer microseconds. See docs/motion.md for the whole
story; in short:

- **Segments** (:class:`SegmentPlan`, the contract with the link and the firmware): per segment
  an integer step delta per joint, a duration in µs and flag bits. The firmware moves every joint
  at a constant rate within a segment (Bresenham), i.e. *linearly in joint space*. Plans are
  built from absolute step targets (each segment end's exact joint angles are rounded to whole
  steps and then differenced), so rounding never accumulates and the deltas sum exactly to
  target minus start.
- **Straight lines** (:func:`plan_line`): the probe tip moves on the segment from the start pose to
  the target (position linear, orientation by slerp) under a symmetric trapezoidal time law of the
  path parameter ``u`` in [0, 1]. One law for the whole move: where any joint binds (speed,
  acceleration, including the ``q''(u) u'^2`` term of a curved joint path) the *whole* move is
  slowed, so the tip speed stays constant over the cruise, which is what a probe wants.
- **Adaptive segmentation**: segment ends are spread by equidistributing the predicted chord
  deviation (it grows with the square of the segment length), then every segment is checked by
  sampling the joint-linear motion between its ends and split where the tip would leave the line
  by more than the tolerance (``motion.line_tolerance_mm``, 0.02 mm by default). The error of
  rounding to whole motor steps is reported separately (:attr:`SegmentPlan.quantization_mm`): it
  is a property of the arm, not of the plan.
- **Checks before anything is emitted**: the start inside the limits; every check sample along the
  line reachable on the start's IK branch (its wrist may pass to the flip partner where the line
  crosses the wrist singularity), inside the joint limits and above the arm's conditioning
  threshold (:func:`aracmm.kinematics.arm_conditioning`: the elbow and shoulder
  singularities); no joint jumping by more than ``max_joint_step_deg`` between neighbouring
  samples (samples are refined where joints move fast, so a jump that survives is a branch
  switch or a flip). A failing move raises :class:`MoveRefusedError` saying where (mm along the
  line, the pose) and why (which joint and limit, which singularity); nothing is returned.
- The planner finally recomputes every joint's rate and acceleration *from the emitted segments*
  and slows the whole move if one exceeds its limit. It plans at :data:`LIMIT_MARGIN` of them,
  so for fast joints this is a safety net; for slow joints (a few steps per segment, where one
  step of rounding is a large part of the rate) it is what keeps the integers within limits.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from aracmm import kinematics as K
from aracmm import transforms as tf
from aracmm.config import ArmModel
from aracmm.errors import AracmmError

F64 = NDArray[np.float64]

#: Flag bit: probe armed. The firmware stops all joints and latches the six step counters when the
#: probe triggers during such a segment (a trigger in a segment without it is an error).
FLAG_PROBE = 0x01
#: Longest segment the compact wire format holds (µs, uint16).
MAX_SEGMENT_US = 65_535
#: Largest step delta of one joint in one segment the compact wire format holds (int16).
MAX_SEGMENT_STEPS = 32_767
#: The planner aims at this fraction of every speed and acceleration limit, so that sampling
#: between check points and µs rounding do not push a recomputed rate over the limit.
LIMIT_MARGIN = 0.95
#: The tool's speed and acceleration along a line are exact functions of the time law (no
#: sampling), so its limits get only these margins, which absorb the µs rounding of durations
#: (1 µs in a 10 ms segment is 1e-4 of a rate, and up to ~1e-3 of a rate difference).
TOOL_SPEED_MARGIN = 0.999
TOOL_ACCEL_MARGIN = 0.99
#: A line shorter than this that also turns by less than :data:`ZERO_ANGLE_RAD` is no move at all.
ZERO_LENGTH_MM = 1e-9
ZERO_ANGLE_RAD = 1e-12
#: Fraction of the tolerance the equidistribution aims each segment's deviation at.
_DEV_TARGET = 0.9
#: Interior points sampled per segment to measure its deviation from the line.
_DEV_SAMPLES = 7
#: Candidate cruise rates tried by the time law (the best total duration is kept).
_LAW_CANDIDATES = 48
#: Levels of midpoint refinement where a joint moves faster than max_joint_step between samples.
_REFINE_LEVELS = 40
_REFINE_MIN_DU = 1e-12
_MAX_PLAN_ITERATIONS = 12

Kind = Literal["line", "joint", "empty", "sequence"]


# --------------------------------------------------------------------------------------------
# errors


class MoveRefusedError(AracmmError):
    """A move that fails a pre-send check; nothing was planned or emitted.

    Attributes say where and why: ``kind`` is one of ``"start"`` (the start joints are outside
    the limits), ``"reach"``, ``"limit"``, ``"singularity"`` or ``"branch"`` (a joint would jump:
    a flip or a change of IK branch); ``fraction`` is the position along the move in [0, 1],
    ``distance_mm`` / ``angle_deg`` the distance along the line and the rotation done so far,
    ``xyz_mm`` the tip position there; ``joint`` (1-based) and ``limit_deg`` name the joint and
    the limit it would pass, ``conditioning`` the Jacobian conditioning at a singularity,
    ``target_reachable`` whether the target pose has any valid IK solution at all, and ``move``
    the index of the move in :func:`plan_moves`.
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
        #: Index of the refused move when it came from :func:`plan_moves`.
        self.move: int | None = None

    def __str__(self) -> str:
        return f"move refused: {self.args[0]}"


# --------------------------------------------------------------------------------------------
# the segment contract


def _readonly(a: NDArray[Any]) -> NDArray[Any]:
    a.setflags(write=False)
    return a


@dataclass(frozen=True, eq=False)
class SegmentPlan:
    """Timed joint-step segments: what the host sends and the firmware executes.

    Wire fields (checked on construction, stored read-only):

    - ``start_steps`` int64 ``(6,)``: absolute step counts at the start (step 0 at each joint's
      negative limit, as :func:`aracmm.kinematics.angles_to_steps`);
    - ``steps`` int32 ``(N, 6)``: step deltas per joint and segment, ``|delta| <= 32767``;
      the firmware spreads them evenly over the segment (constant rate, Bresenham);
    - ``duration_us`` uint32 ``(N,)``: duration of each segment, 1..65535 µs;
    - ``flags`` uint8 ``(N,)``: bit flags, :data:`FLAG_PROBE`.

    Metadata (not sent): ``kind`` (``"line"``, ``"joint"``, ``"empty"``, ``"sequence"``),
    ``ends_q`` ``(N+1, 6)`` the exact joint angles (rad) at the segment ends before rounding to
    steps (``None`` after :meth:`concat`), ``line_deviation_mm`` the largest planned distance of
    the tip from the line inside any segment (before quantization; NaN for joint moves),
    ``quantization_mm`` the largest tip displacement at a segment end caused by rounding to whole
    steps, ``tolerance_mm``, ``length_mm`` and ``rotation_deg`` of the move, and
    ``peak_tool_speed_mm_s`` (chord length over duration, largest over the segments).
    """

    start_steps: NDArray[np.int64]
    steps: NDArray[np.int32]
    duration_us: NDArray[np.uint32]
    flags: NDArray[np.uint8]
    kind: Kind = "line"
    ends_q: F64 | None = None
    line_deviation_mm: float = math.nan
    quantization_mm: float = 0.0
    tolerance_mm: float = math.nan
    length_mm: float = 0.0
    rotation_deg: float = 0.0
    peak_tool_speed_mm_s: float = 0.0

    def __post_init__(self) -> None:
        start = np.asarray(self.start_steps)
        steps = np.asarray(self.steps)
        dur = np.asarray(self.duration_us)
        flags = np.asarray(self.flags)
        if start.shape != (6,) or not np.issubdtype(start.dtype, np.integer):
            raise ValueError(f"start_steps must be 6 integers, got {start.dtype} {start.shape}")
        n = steps.shape[0] if steps.ndim == 2 else -1
        if steps.shape != (n, 6) or (n and not np.issubdtype(steps.dtype, np.integer)):
            raise ValueError(f"steps must be integers of shape (N, 6), got {steps.shape}")
        if dur.shape != (n,) or flags.shape != (n,):
            raise ValueError(
                f"duration_us and flags must have shape ({n},), got {dur.shape}, {flags.shape}"
            )
        if n and not (
            np.issubdtype(dur.dtype, np.integer) and np.issubdtype(flags.dtype, np.integer)
        ):
            raise ValueError(
                f"duration_us and flags must be integers, got {dur.dtype}, {flags.dtype}"
            )
        if n and np.abs(steps.astype(np.int64)).max() > MAX_SEGMENT_STEPS:
            raise ValueError(f"a segment moves a joint by more than {MAX_SEGMENT_STEPS} steps")
        if n and (dur.astype(np.int64).min() < 1 or dur.astype(np.int64).max() > MAX_SEGMENT_US):
            raise ValueError(f"segment durations must be 1..{MAX_SEGMENT_US} us")
        if n and (flags.astype(np.int64).min() < 0 or flags.astype(np.int64).max() > 255):
            raise ValueError("flags must fit in a byte")
        object.__setattr__(self, "start_steps", _readonly(start.astype(np.int64)))
        object.__setattr__(self, "steps", _readonly(steps.astype(np.int32).reshape(n, 6)))
        object.__setattr__(self, "duration_us", _readonly(dur.astype(np.uint32)))
        object.__setattr__(self, "flags", _readonly(flags.astype(np.uint8)))
        if self.ends_q is not None:
            q = np.array(self.ends_q, dtype=float)
            if q.shape != (n + 1, 6):
                raise ValueError(f"ends_q must have shape ({n + 1}, 6), got {q.shape}")
            object.__setattr__(self, "ends_q", _readonly(q))

    @classmethod
    def empty(cls, start_steps: ArrayLike) -> SegmentPlan:
        """A plan with no segments (the arm stays where it is)."""
        return cls(
            np.asarray(start_steps, dtype=np.int64),
            np.zeros((0, 6), np.int32),
            np.zeros(0, np.uint32),
            np.zeros(0, np.uint8),
            kind="empty",
            line_deviation_mm=0.0,
        )

    @property
    def n_segments(self) -> int:
        return int(self.steps.shape[0])

    def __len__(self) -> int:
        return self.n_segments

    @property
    def end_steps(self) -> NDArray[np.int64]:
        """Absolute step counts after the last segment: ``start_steps + steps.sum(0)``."""
        return self.start_steps + self.steps.sum(axis=0, dtype=np.int64)

    @property
    def total_duration_us(self) -> int:
        return int(self.duration_us.sum(dtype=np.int64))

    @property
    def total_duration_s(self) -> float:
        return self.total_duration_us * 1e-6

    def segment_rates_steps_s(self) -> F64:
        """``(N, 6)`` signed step rates of every joint in every segment (steps/s)."""
        return self.steps / (self.duration_us.astype(float)[:, None] * 1e-6)

    def peak_rates_steps_s(self) -> F64:
        """``(6,)`` largest |step rate| of each joint over the plan (steps/s); zeros if empty."""
        if not self.n_segments:
            return np.zeros(6)
        return np.abs(self.segment_rates_steps_s()).max(axis=0)

    @classmethod
    def concat(cls, plans: Sequence[SegmentPlan]) -> SegmentPlan:
        """One plan running ``plans`` back to back; each must start where the previous ends."""
        if not plans:
            raise ValueError("concat needs at least one plan")
        for i in range(1, len(plans)):
            if not np.array_equal(plans[i].start_steps, plans[i - 1].end_steps):
                raise ValueError(
                    f"plan {i} starts at steps {plans[i].start_steps.tolist()}, "
                    f"but plan {i - 1} ends at {plans[i - 1].end_steps.tolist()}"
                )
        devs = [p.line_deviation_mm for p in plans if not math.isnan(p.line_deviation_mm)]
        tols = [p.tolerance_mm for p in plans if not math.isnan(p.tolerance_mm)]
        return cls(
            plans[0].start_steps,
            np.concatenate([p.steps for p in plans]),
            np.concatenate([p.duration_us for p in plans]),
            np.concatenate([p.flags for p in plans]),
            kind="sequence",
            line_deviation_mm=max(devs) if devs else math.nan,
            quantization_mm=max(p.quantization_mm for p in plans),
            tolerance_mm=min(tols) if tols else math.nan,
            length_mm=sum(p.length_mm for p in plans),
            rotation_deg=sum(p.rotation_deg for p in plans),
            peak_tool_speed_mm_s=max(p.peak_tool_speed_mm_s for p in plans),
        )


def plan_duration_s(plans: Sequence[SegmentPlan]) -> float:
    """Total duration (s) of a sequence of plans, run back to back."""
    return sum(p.total_duration_us for p in plans) * 1e-6


# --------------------------------------------------------------------------------------------
# geometry of a straight line


def _skew(v: F64) -> F64:
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def rotation_log(rot: ArrayLike) -> tuple[F64, float]:
    """Axis (unit ``(3,)``) and angle (rad, in [0, pi]) of a rotation matrix.

    Accurate at small angles (from the skew part) and near pi (from the symmetric part).
    At zero rotation the axis is x.
    """
    r = np.asarray(rot, dtype=float)
    angle = float(tf.rotation_angle_between(np.eye(3), r)[0])
    w = 0.5 * np.array([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]])  # sin * axis
    if angle < 1e-15:
        return np.array([1.0, 0.0, 0.0]), 0.0
    if angle < 0.5 * math.pi:
        return w / np.linalg.norm(w), angle
    c = math.cos(angle)
    b = (0.5 * (r + r.T) - c * np.eye(3)) / (1.0 - c)  # = axis axis^T
    j = int(np.argmax(np.diag(b)))
    axis = b[:, j] / math.sqrt(b[j, j])
    if float(axis @ w) < 0.0:
        axis = -axis
    return axis / np.linalg.norm(axis), angle


@dataclass(frozen=True, eq=False)
class Line:
    """A straight tool move from ``start`` to ``end`` (``(4, 4)`` base_T_tool poses).

    ``u`` in [0, 1] runs along it: the position is ``p0 + u (p1 - p0)`` (mm), the orientation
    ``R0 Rot(axis, u angle)`` (slerp; ``axis`` in the start tool frame, ``angle`` in [0, pi]).
    """

    start: F64
    end: F64
    axis: F64
    angle_rad: float

    @classmethod
    def between(cls, start: ArrayLike, end: ArrayLike) -> Line:
        a = np.array(start, dtype=float).reshape(4, 4)
        b = np.array(end, dtype=float).reshape(4, 4)
        if not (np.all(np.isfinite(a)) and np.all(np.isfinite(b))):
            raise AracmmError("a move's start and target poses must be finite numbers")
        axis, angle = rotation_log(a[:3, :3].T @ b[:3, :3])
        return cls(a, b, axis, angle)

    @property
    def delta_mm(self) -> F64:
        return self.end[:3, 3] - self.start[:3, 3]

    @property
    def length_mm(self) -> float:
        return float(np.linalg.norm(self.delta_mm))

    @property
    def is_zero(self) -> bool:
        return self.length_mm < ZERO_LENGTH_MM and self.angle_rad < ZERO_ANGLE_RAD

    def positions(self, u: ArrayLike) -> F64:
        """``(n, 3)`` tip positions (mm) at path parameters ``u``."""
        ua = np.atleast_1d(np.asarray(u, dtype=float))
        return self.start[:3, 3] + ua[:, None] * self.delta_mm

    def poses(self, u: ArrayLike) -> F64:
        """``(n, 4, 4)`` poses at path parameters ``u`` (``u == 1`` gives ``end`` exactly)."""
        ua = np.atleast_1d(np.asarray(u, dtype=float))
        a = ua * self.angle_rad
        kx = _skew(self.axis)
        rel = (
            np.eye(3) + np.sin(a)[:, None, None] * kx + (1.0 - np.cos(a))[:, None, None] * (kx @ kx)
        )
        out = np.zeros((ua.shape[0], 4, 4))
        out[:, :3, :3] = self.start[:3, :3] @ rel
        out[:, :3, 3] = self.positions(ua)
        out[:, 3, 3] = 1.0
        out[ua == 1.0] = self.end
        return out

    def twist(self) -> F64:
        """``(6,)`` derivative with respect to u: tip velocity (mm) and angular velocity (rad),
        both in the base frame and constant along the line."""
        return np.concatenate([self.delta_mm, self.start[:3, :3] @ self.axis * self.angle_rad])

    def distance_mm(self, points: ArrayLike) -> F64:
        """``(n,)`` distances (mm) of ``(n, 3)`` points from the segment p0-p1 (a point if the
        line has no length)."""
        p = np.asarray(points, dtype=float).reshape(-1, 3) - self.start[:3, 3]
        d = self.delta_mm
        dd = float(d @ d)
        if dd < ZERO_LENGTH_MM**2:
            return np.linalg.norm(p, axis=1)
        t = np.clip(p @ d / dd, 0.0, 1.0)
        return np.linalg.norm(p - t[:, None] * d, axis=1)

    def where(self, u: float) -> str:
        """Human text for a place on the line: mm (or deg of rotation) from the start, X Y Z."""
        x, y, z = self.positions(u)[0]
        xyz = f"X {x:.2f} Y {y:.2f} Z {z:.2f}"
        if self.length_mm >= 1e-6:
            return f"{u * self.length_mm:.2f} mm along the {self.length_mm:.2f} mm line ({xyz})"
        return (
            f"{math.degrees(u * self.angle_rad):.2f} deg into the "
            f"{math.degrees(self.angle_rad):.2f} deg rotation about {xyz}"
        )


# --------------------------------------------------------------------------------------------
# the time law


@dataclass(frozen=True)
class TimeLaw:
    """Symmetric trapezoidal law of the path parameter: ``u(0) = 0``, ``u(T) = 1``, at rest at
    both ends, constant acceleration ``a`` (1/s^2) up to the rate ``v`` (1/s), then cruise.

    Use :meth:`make`, which lowers ``v`` to the triangle's peak when the move is too short to
    reach it.
    """

    v: float
    a: float

    @classmethod
    def make(cls, v: float, a: float) -> TimeLaw:
        if not (v > 0 and a > 0 and math.isfinite(v) and math.isfinite(a)):
            raise ValueError(f"time law needs positive finite rate and acceleration, got {v}, {a}")
        return cls(min(v, math.sqrt(a)), a)

    @property
    def t_acc(self) -> float:
        return self.v / self.a

    @property
    def u_acc(self) -> float:
        return 0.5 * self.v * self.t_acc

    @property
    def duration_s(self) -> float:
        return 2.0 * self.t_acc + (1.0 - 2.0 * self.u_acc) / self.v

    def scaled(self, k: float) -> TimeLaw:
        """The same motion ``k`` times slower (rates / k, accelerations / k^2)."""
        return TimeLaw.make(self.v / k, self.a / (k * k))

    def time_at(self, u: ArrayLike) -> F64:
        ua = np.clip(np.asarray(u, dtype=float), 0.0, 1.0)
        ta, ua_, tt = self.t_acc, self.u_acc, self.duration_s
        return np.where(
            ua < ua_,
            np.sqrt(2.0 * ua / self.a),
            np.where(
                ua <= 1.0 - ua_,
                ta + (ua - ua_) / self.v,
                tt - np.sqrt(np.maximum(2.0 * (1.0 - ua) / self.a, 0.0)),
            ),
        )

    def position_at(self, t: ArrayLike) -> F64:
        tt = self.duration_s
        ta = np.clip(np.asarray(t, dtype=float), 0.0, tt)
        r = tt - ta
        return np.where(
            ta < self.t_acc,
            0.5 * self.a * ta * ta,
            np.where(
                r > self.t_acc,
                self.u_acc + (ta - self.t_acc) * self.v,
                1.0 - 0.5 * self.a * r * r,
            ),
        )


def _trapezoid_duration(v: F64, a: F64) -> F64:
    """Vectorised :attr:`TimeLaw.duration_s` for candidate (v, a) pairs (inf where a <= 0)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        vp = np.minimum(v, np.sqrt(np.maximum(a, 0.0)))
        t = vp / a + 1.0 / vp
    return np.where(a > 0, t, np.inf)


def _fit_law(dq: F64, ddq: F64, vj: F64, aj: F64, v_cap: float, a_cap: float) -> TimeLaw:
    """The fastest symmetric trapezoid in u with ``|q'| u' <= vj`` and
    ``|q''| u'^2 + |q'| |u''| <= aj`` at every sample (plus ``u' <= v_cap``, ``|u''| <= a_cap``).

    ``dq``, ``ddq`` ``(K, 6)`` are dq/du and d2q/du2 at the samples; ``vj``, ``aj`` ``(6,)``.
    The acceleration term bounds ``q'' u'^2 + q' u''`` for every rate up to the cruise rate, so
    it holds on the ramps as well as on the cruise.
    """
    absd = np.abs(dq)
    absdd = np.abs(ddq)
    with np.errstate(divide="ignore"):
        v_joint = float(np.min(np.where(absd > 0, vj / np.where(absd > 0, absd, 1.0), np.inf)))
        v_curve = float(
            np.min(np.where(absdd > 0, np.sqrt(aj / np.where(absdd > 0, absdd, 1.0)), np.inf))
        )
    v_hi = min(v_cap, v_joint, v_curve)
    if not math.isfinite(v_hi):
        raise ValueError("a move that moves nothing has no time law")
    v = v_hi * np.linspace(1.0 / _LAW_CANDIDATES, 1.0, _LAW_CANDIDATES)
    # the binding samples: only those with the largest |q'| or |q''| per joint can bind
    num = aj[None, None, :] - absdd[None] * (v * v)[:, None, None]
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = np.where(absd[None] > 0, num / absd[None], np.where(num >= 0, np.inf, -np.inf))
    a = np.minimum(a_cap, ratio.reshape(v.shape[0], -1).min(axis=1))
    dur = _trapezoid_duration(v, a)
    best = int(np.argmin(dur))
    return TimeLaw.make(float(v[best]), float(a[best]))


# --------------------------------------------------------------------------------------------
# limits


@dataclass(frozen=True)
class _Limits:
    vmax: F64  # (6,) rad/s, the arm's
    amax: F64  # (6,) rad/s^2
    vplan: F64  # (6,) what the planner aims at (LIMIT_MARGIN of the arm's)
    aplan: F64
    steps_per_rad: F64


def _limits(model: ArmModel) -> _Limits:
    kin = model.kinematics
    vmax = np.radians([j.max_speed_deg_s for j in model.joints])
    amax = np.radians([j.max_accel_deg_s2 for j in model.joints])
    # Rounding to whole steps can add one step to a segment: for a joint at 2,000 steps/s in a
    # 10 ms segment that is 5 %, inside the margin. Slow joints (a few steps per segment) can
    # overshoot more; the final check of the emitted integers then slows the whole move.
    return _Limits(vmax, amax, LIMIT_MARGIN * vmax, LIMIT_MARGIN * amax, kin.steps_per_rad)


def limit_ratios(
    plan: SegmentPlan, model: ArmModel, *, line: Line | None = None
) -> dict[str, float]:
    """How close a plan comes to the limits, recomputed from its segments (1.0 = at a limit).

    ``joint_speed``: largest ``|steps| / duration`` over ``max_speed`` (the emitted integers).
    ``joint_speed_exact`` and ``joint_accel``: the same from the exact (unrounded) segment ends
    ``ends_q``; accelerations are differences of consecutive segment rates over the time between
    segment midpoints, from rest before the first segment and to rest after the last.
    ``tool_speed``, ``tool_accel``, ``tool_rot_speed`` (only with ``line``): the tip's chord
    speeds against the ``[motion]`` tool limits. The integer rates' accelerations are not bounded
    this way: one step of rounding in a 10 ms segment is a rate change of 100 steps/s (see
    docs/motion.md).
    """
    return _ratios(model, plan.steps, plan.duration_us, plan.ends_q, line)


def _discrete_accel(rate: F64, dt: F64) -> F64:
    """``(N+1, k)`` rate changes over the time between segment midpoints, rest at both ends."""
    z = np.zeros((1, rate.shape[1]))
    r = np.concatenate([z, rate, z])
    gap = np.concatenate([[0.5 * dt[0]], 0.5 * (dt[:-1] + dt[1:]), [0.5 * dt[-1]]])
    return np.diff(r, axis=0) / gap[:, None]


# --------------------------------------------------------------------------------------------
# pre-send checks along a line


@dataclass(frozen=True)
class _Samples:
    u: F64  # (K,)
    q: F64  # (K, 6)


def _start_branch(r: K.IKResult, q0: F64) -> int:
    """The IK branch of sample 0 (the start pose) that reproduces the start joints."""
    d = np.abs(r.solutions[0] - q0).max(axis=1)
    d[~r.reachable[0]] = np.inf
    b = int(np.argmin(d))
    if d[b] > 1e-6:  # pragma: no cover - FK and IK disagree: a bug, not an input error
        raise RuntimeError(f"no IK branch reproduces the start joints (closest {d[b]:.3g} rad)")
    return b


def _check_start(model: ArmModel, q0: ArrayLike) -> F64:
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


def _solve(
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
    model: ArmModel, q: F64, reach: NDArray[np.bool_], lim: NDArray[np.bool_], cond: F64
) -> NDArray[np.bool_]:
    return ~reach | ~lim | (cond < model.motion.min_conditioning)


def _check_line(model: ArmModel, line: Line, q0: F64) -> tuple[_Samples, int]:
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
        qm, rm, lm = _solve(kin, line, um, 0.5 * (q[bad] + q[bad + 1]), branch)
        u = np.insert(u, bad + 1, um)
        q = np.insert(q, bad + 1, qm, axis=0)
        ok = np.insert(ok, bad + 1, rm & lm)
        reach = np.insert(reach, bad + 1, rm)
        lim = np.insert(lim, bad + 1, lm)
    cond = K.arm_conditioning(kin, q)
    problem = _point_problem(model, q, reach, lim, cond)
    jump = np.abs(np.diff(q, axis=0)).max(axis=1)
    jumps = np.nonzero((jump > step) & ok[:-1] & ok[1:])[0]
    first_point = int(np.argmax(problem)) if problem.any() else None
    first_jump = int(jumps[0]) if jumps.size else None
    if first_point is None and first_jump is None:
        return _Samples(u, q), branch
    if first_jump is not None and (first_point is None or u[first_jump] < u[first_point]):
        i = first_jump
        d = np.abs(q[i + 1] - q[i])
        j = int(np.argmax(d))
        uu = float(u[i])
        raise _refusal(model, line, branch, uu, _jump_text(j, d[j]), kind="branch", joint=j + 1)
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
            raise _refusal(model, line, branch, uu, _jump_text(j, d[j]), kind="branch", joint=j + 1)
    raise _point_refusal(model, line, branch, uu, qf, rf, lf, cf)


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
        q, reach, lim = _solve(kin, line, uu, qa, branch)
        cond = K.arm_conditioning(kin, q)
        bad = _point_problem(model, q, reach, lim, cond)
        if not bad.any():  # not reproducible in between (IK noise at ub): keep ub
            break
        i = int(np.argmax(bad))
        ub = float(uu[i])
        if i > 0:
            ua, qa = float(uu[i - 1]), q[i - 1]
    q, reach, lim = _solve(kin, line, np.array([ub]), qa, branch)
    return ub, q[0], bool(reach[0]), bool(lim[0]), float(K.arm_conditioning(kin, q)[0]), qa


def _singularity_name(kin: K.Kinematics, q: F64) -> str:
    """Which arm singularity ``arm_conditioning`` is low for (the wrist one it ignores)."""
    s = K.singularity(kin, q[None])
    elbow = float(s.elbow[0])
    shoulder = float(s.shoulder_mm[0]) / kin.characteristic_length_mm
    if elbow <= shoulder:
        return f"an elbow singularity (J3 at {math.degrees(q[2]):.2f} deg: arm stretched or folded)"
    return "a shoulder singularity (the wrist centre near the J1 axis)"


def _point_refusal(
    model: ArmModel,
    line: Line,
    branch: int,
    u: float,
    q: F64,
    reach: bool,
    lim: bool,
    cond: float,
) -> MoveRefusedError:
    kin = model.kinematics
    if not reach:
        return _refusal(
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
        return _refusal(
            model,
            line,
            branch,
            u,
            f"J{j + 1} would pass its {side} limit {math.degrees(limit):g} deg{needs}",
            kind="limit",
            joint=j + 1,
            limit_deg=math.degrees(limit),
        )
    return _refusal(
        model,
        line,
        branch,
        u,
        f"too close to {_singularity_name(kin, q)}: conditioning {cond:.4f}, minimum "
        f"{model.motion.min_conditioning:g} (motion.min_conditioning)",
        kind="singularity",
        conditioning=cond,
    )


def _refusal(
    model: ArmModel, line: Line, branch: int, u: float, reason: str, **kw: Any
) -> MoveRefusedError:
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


# --------------------------------------------------------------------------------------------
# paths: how joint angles follow the path parameter


class _Path:
    kind: Kind

    def joints(self, u: F64, near: F64) -> F64:
        raise NotImplementedError


class _LinePath(_Path):
    kind: Kind = "line"

    def __init__(self, model: ArmModel, line: Line, branch: int) -> None:
        self.model, self.line, self.branch = model, line, branch

    def joints(self, u: F64, near: F64) -> F64:
        q, reach, lim = _solve(self.model.kinematics, self.line, u, near, self.branch)
        bad = ~(reach & lim)
        if bad.any():  # between two check samples that passed: refuse here all the same
            i = int(np.argmax(bad))
            cond = float(K.arm_conditioning(self.model.kinematics, q[i : i + 1])[0])
            raise _point_refusal(
                self.model, self.line, self.branch, float(u[i]), q[i], bool(reach[i]),
                bool(lim[i]), cond,
            )  # fmt: skip
        return q


class _JointPath(_Path):
    kind: Kind = "joint"

    def __init__(self, q0: F64, q1: F64) -> None:
        self.q0, self.dq = q0, q1 - q0

    def joints(self, u: F64, near: F64) -> F64:
        return self.q0 + u[:, None] * self.dq


def _interp_q(u: F64, us: F64, qs: F64) -> F64:
    return np.stack([np.interp(u, us, qs[:, j]) for j in range(6)], axis=1)


def _derivatives(kin: K.Kinematics, line: Line, s: _Samples) -> tuple[F64, F64]:
    """dq/du from the Jacobian (exact at each sample) and d2q/du2 by differences of it.

    Near the wrist singularity (``inverse_condition`` below :data:`_FD_CONDITION`) solving the
    Jacobian amplifies rounding into huge J4/J6 rates that the line does not need (a probe line
    through the singular height keeps J4 and J6 still); there the rate is taken from the sampled
    joint path itself (central differences), which is what the arm will follow.
    """
    jac = K.jacobian(kin, s.q)
    rhs = np.broadcast_to(line.twist(), (s.u.shape[0], 6))[..., None]
    try:
        dq: F64 = np.asarray(np.linalg.solve(jac, rhs)[..., 0], dtype=np.float64)
    except np.linalg.LinAlgError:
        dq = np.asarray((np.linalg.pinv(jac) @ rhs)[..., 0], dtype=np.float64)
    ic = K.inverse_condition(kin, s.q)
    weak = ic < _FD_CONDITION
    if weak.any() and s.u.shape[0] >= 2:
        fd = (
            np.gradient(s.q, s.u, axis=0)
            if s.u.shape[0] > 2
            else np.repeat(((s.q[1] - s.q[0]) / (s.u[1] - s.u[0]))[None], 2, axis=0)
        )
        dq = np.where(weak[:, None], fd, dq)
    ddq: F64 = np.empty_like(dq)
    if s.u.shape[0] == 2:
        ddq[:] = (dq[1] - dq[0]) / (s.u[1] - s.u[0])
    else:
        ddq[1:-1] = (dq[2:] - dq[:-2]) / (s.u[2:] - s.u[:-2])[:, None]
        ddq[0] = (dq[1] - dq[0]) / (s.u[1] - s.u[0])
        ddq[-1] = (dq[-1] - dq[-2]) / (s.u[-1] - s.u[-2])
    return dq, ddq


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


# --------------------------------------------------------------------------------------------
# segmentation


def _adaptive_breaks(model: ArmModel, line: Line, s: _Samples, tol: float) -> F64:
    """Segment ends (u, with 0 and 1) spread so each segment's deviation is about
    ``_DEV_TARGET * tol`` and no joint moves more than ``max_joint_step_deg`` in one.

    The deviation of a joint-linear chord grows with the square of its length, so each check
    interval k gives a coefficient ``c_k = dev_k / h_k^2`` from its own midpoint and a density of
    ``sqrt(c_k / target)`` segments per unit u; the joint-step bound adds
    ``max |dq| / h / max_step``. Ends are placed at equal steps of the integrated density.
    """
    kin = model.kinematics
    h = np.diff(s.u)
    qm = 0.5 * (s.q[1:] + s.q[:-1])
    dev = line.distance_mm(K.fk(kin, qm)[:, :3, 3])
    rho_dev = np.sqrt(dev / (h * h) / (_DEV_TARGET * tol))
    step = math.radians(model.motion.max_joint_step_deg)
    rho_step = np.abs(np.diff(s.q, axis=0)).max(axis=1) / h / (0.95 * step)
    cum = np.concatenate([[0.0], np.cumsum(np.maximum(rho_dev, rho_step) * h)])
    n = max(1, math.ceil(cum[-1]))
    u = np.interp(np.linspace(0.0, cum[-1], n + 1), cum, s.u)
    u[0], u[-1] = 0.0, 1.0
    return u


def _uniform_breaks(line: Line, spacing_mm: float, spacing_deg: float) -> F64:
    n = max(
        1,
        math.ceil(line.length_mm / spacing_mm - 1e-9),
        math.ceil(math.degrees(line.angle_rad) / spacing_deg - 1e-9),
    )
    return np.linspace(0.0, 1.0, n + 1)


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

    def __init__(self, path: _Path, near: _Samples, q0: F64, q1: F64) -> None:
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


def _segment_deviation(kin: K.Kinematics, line: Line, q: F64) -> F64:
    """``(M,)`` largest distance (mm) of the tip from the line while the joints move linearly
    between consecutive ends ``q`` ``(M+1, 6)`` (sampled at interior points)."""
    lam = np.arange(1, _DEV_SAMPLES + 1) / (_DEV_SAMPLES + 1)
    pts = q[:-1, None, :] + lam[None, :, None] * np.diff(q, axis=0)[:, None, :]
    p = K.fk(kin, pts.reshape(-1, 6))[:, :3, 3]
    return line.distance_mm(p).reshape(-1, _DEV_SAMPLES).max(axis=1)


def _ratios(
    model: ArmModel,
    steps: NDArray[np.integer[Any]],
    dur_us: NDArray[Any],
    q: F64 | None,
    line: Line | None,
    p: F64 | None = None,
) -> dict[str, float]:
    lim = _limits(model)
    out = {"joint_speed": 0.0, "joint_speed_exact": 0.0, "joint_accel": 0.0}
    if not steps.shape[0]:
        return out
    dt = dur_us.astype(float) * 1e-6
    rate = np.abs(steps) / dt[:, None] / lim.steps_per_rad
    out["joint_speed"] = float((rate / lim.vmax).max())
    if q is None:
        return out
    r = np.diff(q, axis=0) / dt[:, None]
    out["joint_speed_exact"] = float((np.abs(r) / lim.vmax).max())
    out["joint_accel"] = float((np.abs(_discrete_accel(r, dt)) / lim.amax).max())
    if line is not None:
        mot = model.motion
        if p is None:
            p = K.fk(model.kinematics, q)
        vel = np.diff(p[:, :3, 3], axis=0) / dt[:, None]
        out["tool_speed"] = float(np.linalg.norm(vel, axis=1).max() / mot.tool_max_speed_mm_s)
        out["tool_accel"] = float(
            np.linalg.norm(_discrete_accel(vel, dt), axis=1).max() / mot.tool_max_accel_mm_s2
        )
        ang = tf.rotation_angle_between(p[:-1, :3, :3], p[1:, :3, :3]) / dt
        out["tool_rot_speed"] = float(ang.max() / math.radians(mot.tool_max_rot_speed_deg_s))
    return out


#: Below this conditioning the joint rates of a line come from its sampled joint path, not from
#: the Jacobian (see :func:`_derivatives`).
_FD_CONDITION = 1e-4
#: Spatial samples beyond which a line is refused instead of split further (a line that needs
#: this many is passing a singularity where some joint must turn faster than any segment allows).
_MAX_SPATIAL_SAMPLES = 4_000
#: Shortest piece of a line (mm) that may still need splitting.
_MIN_SPLIT_MM = 1e-3


def _check_splittable(
    model: ArmModel,
    path: _Path,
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
    if line is None or not isinstance(path, _LinePath):
        return
    du = u_all[idx + 1] - u_all[idx]
    tiny = du * max(line.length_mm, 1e-9) < _MIN_SPLIT_MM
    if not tiny.any() and n_samples <= _MAX_SPATIAL_SAMPLES:
        return
    i = int(idx[np.argmax(tiny)]) if tiny.any() else int(idx[0])
    d = np.abs(q_all[i + 1] - q_all[i])
    j = int(np.argmax(d))
    raise _refusal(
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
    model: ArmModel, path: _Path, line: Line | None, duration_s: float, u_s: F64, dq: F64
) -> None:
    j = int(np.argmax(np.abs(dq).max(axis=0)))
    i = int(np.argmax(np.abs(dq[:, j])))
    reason = (
        f"too close to a singularity: J{j + 1} would have to turn so fast that the move would "
        f"take {duration_s:.0f} s"
    )
    if line is not None and isinstance(path, _LinePath):
        u = float(np.interp(i, np.arange(len(dq)), np.linspace(0.0, 1.0, len(dq))))
        raise _refusal(model, path.line, path.branch, u, reason, kind="singularity", joint=j + 1)
    raise MoveRefusedError(f"move refused: {reason}", kind="singularity", joint=j + 1)


def _plan_path(
    model: ArmModel,
    path: _Path,
    q0: F64,
    near: _Samples,
    dq: F64,
    ddq: F64,
    u_s: F64,
    v_cap: float,
    a_cap: float,
    flags: int,
    line: Line | None,
    tol: float,
) -> SegmentPlan:
    """Time law, temporal splitting, final checks and rounding, for any path."""
    kin = model.kinematics
    mot = model.motion
    lim = _limits(model)
    t_min = mot.min_segment_ms * 1e-3
    t_ramp = mot.accel_segment_ms * 1e-3
    step = math.radians(mot.max_joint_step_deg)
    joints = _JointCache(path, near, q0, near.q[-1])
    start_steps = K.angles_to_steps(kin, q0[None])[0]
    scale = 1.0
    base = _fit_law(dq, ddq, lim.vplan, lim.aplan, v_cap, a_cap)
    for _ in range(_MAX_PLAN_ITERATIONS):
        law = base.scaled(scale) if scale != 1.0 else base
        # no spatial segment may be shorter than min_segment_ms: slow the whole move (time
        # scaling stretches every segment by the same factor, so one correction is exact)
        shortest = float(np.diff(law.time_at(u_s)).min())
        if shortest < t_min * (1.0 - 1e-9):
            scale *= t_min / shortest * (1.0 + 1e-6)
            law = base.scaled(scale)
        if law.duration_s > _MAX_MOVE_S:
            _refuse_too_slow(model, path, line, law.duration_s, u_s, dq)
        u_all, t_all = _temporal_split(law, u_s, t_min, t_ramp)
        q_all = joints(u_all)
        # geometry of the final segments: tolerance and joint step
        jstep = np.abs(np.diff(q_all, axis=0)).max(axis=1)
        dev = _segment_deviation(kin, line, q_all) if line is not None else np.zeros(len(jstep))
        fail = (jstep > step) | (dev > 0.99 * tol)
        if fail.any():
            idx = np.nonzero(fail)[0]
            _check_splittable(model, path, line, u_all, idx, q_all, len(u_s))
            k = np.maximum(
                2,
                np.maximum(
                    np.ceil(np.sqrt(dev[idx] / (_DEV_TARGET * tol))),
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
        ratios = _ratios(model, steps, dur, q_all, line, p)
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


# --------------------------------------------------------------------------------------------
# public API: straight lines


@dataclass(frozen=True)
class _LineSetup:
    line: Line
    branch: int
    samples: _Samples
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
    q0 = _check_start(model, q_start)
    kin = model.kinematics
    t = np.asarray(target, dtype=float)
    if t.shape == (1, 4, 4):
        t = t[0]
    if t.shape != (4, 4):
        raise AracmmError(f"the target must be a (4, 4) pose, got shape {t.shape}")
    line = Line.between(K.fk(kin, q0[None])[0], t)
    if line.is_zero:
        return q0, None
    samples, branch = _check_line(model, line, q0)
    dq, ddq = _derivatives(kin, line, samples)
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
        u_s = _adaptive_breaks(model, setup.line, setup.samples, tol)
    else:
        if not (uniform_mm > 0 and uniform_deg > 0):
            raise AracmmError("uniform segment length and angle must be positive")
        u_s = _uniform_breaks(setup.line, uniform_mm, uniform_deg)
    path = _LinePath(model, setup.line, setup.branch)
    plan = _plan_path(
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
    lim = _limits(model)
    law = _fit_law(setup.dq, setup.ddq, lim.vplan, lim.aplan, setup.v_cap, setup.a_cap)
    return max(law.duration_s, model.motion.min_segment_ms * 1e-3)


# --------------------------------------------------------------------------------------------
# public API: joint-interpolated moves


def _setup_joint(
    model: ArmModel, q_start: ArrayLike, q_end: ArrayLike, speed_fraction: float
) -> tuple[F64, F64, float]:
    if not (math.isfinite(speed_fraction) and 0 < speed_fraction <= 1):
        raise AracmmError(f"speed fraction must be in (0, 1], got {speed_fraction:g}")
    q0 = _check_start(model, q_start)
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
    lim = _limits(model)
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
    return _plan_path(
        model,
        _JointPath(q0, q1),
        q0,
        _Samples(np.array([0.0, 1.0]), np.stack([q0, q1])),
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
    lim = _limits(model)
    dq = (q1 - q0)[None]
    law = _fit_law(dq, np.zeros_like(dq), lim.vplan, lim.aplan, v_cap, math.inf)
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


__all__ = [
    "FLAG_PROBE",
    "LIMIT_MARGIN",
    "MAX_SEGMENT_STEPS",
    "MAX_SEGMENT_US",
    "TOOL_ACCEL_MARGIN",
    "TOOL_SPEED_MARGIN",
    "JointTo",
    "Line",
    "LineTo",
    "Move",
    "MoveRefusedError",
    "SegmentPlan",
    "SequenceEstimate",
    "TimeLaw",
    "estimate_joint_move_s",
    "estimate_line_s",
    "estimate_moves",
    "limit_ratios",
    "plan_duration_s",
    "plan_joint_move",
    "plan_line",
    "plan_moves",
    "rotation_log",
]
