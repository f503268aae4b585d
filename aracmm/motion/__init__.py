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

The package, by concern (each module imports only those above it):

- :mod:`~aracmm.motion.plan`: :class:`SegmentPlan` and its validation against the wire format
  (:data:`FLAG_PROBE`, :data:`MAX_SEGMENT_US` and :data:`MAX_SEGMENT_STEPS` come from
  :mod:`aracmm.link.protocol`);
- :mod:`~aracmm.motion.line`: :class:`Line` (straight line, slerp), joint rates along it, the
  adaptive and uniform segmentations, the deviation of joint-linear segments from the line;
- :mod:`~aracmm.motion.timelaw`: :class:`TimeLaw`, the trapezoid, and its fit to the limits;
- :mod:`~aracmm.motion.limits`: the planning margins and :func:`limit_ratios`;
- :mod:`~aracmm.motion.checks`: the pre-send checks, :class:`MoveRefusedError` and its reasons;
- :mod:`~aracmm.motion.segments`: joint paths to int32 step deltas and µs durations;
- :mod:`~aracmm.motion.moves`: the planners :func:`plan_line`, :func:`plan_joint_move`,
  :func:`plan_moves` and their estimates.

Everything a caller needs is importable from ``aracmm.motion`` itself.
"""

from aracmm.motion.checks import MoveRefusedError
from aracmm.motion.limits import (
    LIMIT_MARGIN,
    TOOL_ACCEL_MARGIN,
    TOOL_SPEED_MARGIN,
    limit_ratios,
)
from aracmm.motion.line import Line, rotation_log
from aracmm.motion.moves import (
    JointTo,
    LineTo,
    Move,
    SequenceEstimate,
    estimate_joint_move_s,
    estimate_line_s,
    estimate_moves,
    plan_joint_move,
    plan_line,
    plan_moves,
)
from aracmm.motion.plan import (
    FLAG_PROBE,
    MAX_SEGMENT_STEPS,
    MAX_SEGMENT_US,
    SegmentPlan,
    plan_duration_s,
)
from aracmm.motion.timelaw import TimeLaw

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
