"""The segment contract: :class:`SegmentPlan`, what the host sends and the firmware executes.

Per segment an integer step delta per joint, a duration in µs and flag bits, checked against the
wire format on construction (its limits come from :mod:`aracmm.link.protocol`, the one place
that defines them), plus metadata about the move that is not sent.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from aracmm.link.protocol import MAX_DELTA, SEGMENT_DTYPE, SegFlags

F64 = NDArray[np.float64]

#: Flag bit: probe armed. The firmware stops all joints and latches the six step counters when the
#: probe triggers during such a segment (a trigger in a segment without it is an error).
FLAG_PROBE = int(SegFlags.PROBE)
#: Longest segment the compact wire format holds (µs: its uint16 duration field).
MAX_SEGMENT_US = int(np.iinfo(SEGMENT_DTYPE["duration_us"]).max)
#: Largest step delta of one joint in one segment the compact wire format holds (int16).
MAX_SEGMENT_STEPS = MAX_DELTA

Kind = Literal["line", "joint", "empty", "sequence"]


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
