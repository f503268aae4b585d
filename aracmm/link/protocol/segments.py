"""Segments: the timed joint-step records the board queues, and the SEGMENTS command.

A segment record is 15 bytes (:data:`SEGMENT_DTYPE`): six int16 step deltas, a uint16 duration
(us) and a flag byte (:class:`SegFlags`). :func:`segment_records` and :func:`pack_segments`
turn a plan's arrays into records and :class:`Segments` commands; :func:`bresenham_offsets`
is the step schedule inside one segment (what the firmware's Bresenham produces);
:func:`validate_segments` is the board's per-segment check.

The wire limits a planner must respect: :data:`MAX_SEGMENT_STEPS` (largest |step delta| of one
joint in one segment) and :data:`MAX_SEGMENT_US` (longest segment); :attr:`SegFlags.PROBE` arms
the probe for a segment.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import IntFlag
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from aracmm.link.protocol.codes import Code
from aracmm.link.protocol.messages import Command, DecodeError, MsgType
from aracmm.link.protocol.wire import N_JOINTS

SEGMENT_SIZE = 15  #: bytes per segment record
MAX_SEGMENTS_PER_FRAME = 4  #: protocol upper bound (payload 2 + 4 x 15 = 62 bytes)
MAX_SEGMENT_STEPS = 32767  #: largest |step delta| of one joint in one segment (int16, symmetric)
MAX_DELTA = MAX_SEGMENT_STEPS  #: the same limit, under the name the docs and tests use
MAX_SEGMENT_US = 0xFFFF  #: longest segment (us, uint16)

#: Segment record on the wire and in the board's queue: 15 bytes, packed, little-endian.
SEGMENT_DTYPE = np.dtype(
    [("steps", "<i2", (N_JOINTS,)), ("duration_us", "<u2"), ("flags", "u1")], align=False
)
assert SEGMENT_DTYPE.itemsize == SEGMENT_SIZE


class SegFlags(IntFlag):
    """Per-segment flags (segment record byte 14). Bits 2-7 are reserved and must be 0."""

    PROBE = 0x01  #: probe armed: stop everything on the trigger edge and latch all counters
    CHAIN = 0x02  #: another segment follows without a stop: an empty queue after it is an underrun


#: the reserved bits of the segment flags (must be 0)
SEG_RESERVED = 0xFF & ~int(SegFlags.PROBE | SegFlags.CHAIN)


def segment_records(
    steps: ArrayLike,
    duration_us: ArrayLike,
    flags: ArrayLike = 0,
    *,
    check: bool = True,
) -> NDArray[Any]:
    """Pack ``(N, 6)`` step deltas, ``(N,)`` durations (us) and ``(N,)`` flags into an
    ``(N,)`` :data:`SEGMENT_DTYPE` array (vectorised; scalars broadcast).

    With ``check`` (default) the segment contract is enforced: ``|delta| <= 32767``,
    ``1 <= duration_us <= 65535``, reserved flag bits 0. Without it, values are only required
    to fit their wire types (int16, uint16, uint8) so that tests can provoke board errors.
    """
    s = np.asarray(steps)
    if s.ndim != 2 or s.shape[1] != N_JOINTS:
        raise ValueError(f"steps must have shape (N, {N_JOINTS}), got {s.shape}")
    n = s.shape[0]
    d = np.broadcast_to(np.asarray(duration_us), (n,))
    f = np.broadcast_to(np.asarray(flags), (n,))
    for name, arr in (("steps", s), ("duration_us", d), ("flags", f)):
        if arr.size and not np.issubdtype(arr.dtype, np.integer):
            if not np.all(np.asarray(arr) == np.round(arr)):
                raise ValueError(f"{name} must be integers")
    s64 = s.astype(np.int64)
    d64 = d.astype(np.int64)
    f64 = f.astype(np.int64)
    if n:
        if check:
            if np.abs(s64).max() > MAX_DELTA:
                raise ValueError(f"a step delta exceeds +-{MAX_DELTA}")
            if d64.min() < 1 or d64.max() > MAX_SEGMENT_US:
                raise ValueError("duration_us must be 1..65535")
            if ((f64 < 0) | ((f64 & ~int(SegFlags.PROBE | SegFlags.CHAIN)) != 0)).any():
                raise ValueError("flags: only bits 0 (PROBE) and 1 (CHAIN) may be set")
        else:
            if s64.min() < -0x8000 or s64.max() > 0x7FFF:
                raise ValueError("a step delta does not fit int16")
            if d64.min() < 0 or d64.max() > 0xFFFF:
                raise ValueError("duration_us does not fit uint16")
            if f64.min() < 0 or f64.max() > 0xFF:
                raise ValueError("flags do not fit uint8")
    rec = np.empty(n, dtype=SEGMENT_DTYPE)
    rec["steps"] = s64
    rec["duration_us"] = d64
    rec["flags"] = f64
    return rec


@dataclass(frozen=True)
class Segments(Command):
    """Queue 1..4 timed joint-step segments with indices ``first_index, first_index + 1, ...``.

    ``records`` holds ``n * 15`` bytes of :data:`SEGMENT_DTYPE` (``steps`` int16[6] deltas,
    ``duration_us`` uint16, ``flags`` uint8). Build from arrays with :meth:`from_arrays` or
    :func:`pack_segments`; read back with :attr:`steps`, :attr:`duration_us`, :attr:`flags`.
    """

    TYPE = MsgType.SEGMENTS
    first_index: int
    records: bytes

    def __post_init__(self) -> None:
        if not 0 <= int(self.first_index) <= 0xFFFF:
            raise ValueError(f"Segments.first_index: {self.first_index} not in 0..65535")
        object.__setattr__(self, "first_index", int(self.first_index))
        rec = bytes(self.records)
        n, rem = divmod(len(rec), SEGMENT_SIZE)
        if rem or not 1 <= n <= MAX_SEGMENTS_PER_FRAME:
            raise ValueError(
                f"Segments.records: need 1..{MAX_SEGMENTS_PER_FRAME} records of"
                f" {SEGMENT_SIZE} bytes, got {len(rec)} bytes"
            )
        object.__setattr__(self, "records", rec)

    @classmethod
    def from_arrays(
        cls,
        first_index: int,
        steps: ArrayLike,
        duration_us: ArrayLike,
        flags: ArrayLike = 0,
        *,
        check: bool = True,
    ) -> Segments:
        """From ``steps (n, 6)`` deltas, ``duration_us (n,)`` and ``flags (n,)`` (broadcast)."""
        return cls(first_index, segment_records(steps, duration_us, flags, check=check).tobytes())

    @property
    def count(self) -> int:
        return len(self.records) // SEGMENT_SIZE

    @property
    def array(self) -> NDArray[Any]:
        """The records as a read-only ``(n,)`` :data:`SEGMENT_DTYPE` array."""
        return np.frombuffer(self.records, dtype=SEGMENT_DTYPE)

    @property
    def steps(self) -> NDArray[np.int16]:
        """``(n, 6)`` step deltas."""
        return self.array["steps"]

    @property
    def duration_us(self) -> NDArray[np.uint16]:
        return self.array["duration_us"]

    @property
    def flags(self) -> NDArray[np.uint8]:
        return self.array["flags"]

    @property
    def indices(self) -> NDArray[np.int64]:
        """Segment indices (mod 2**16)."""
        return (self.first_index + np.arange(self.count)) & 0xFFFF

    def payload(self) -> bytes:
        return self.first_index.to_bytes(2, "little") + self.records

    @classmethod
    def from_payload(cls, payload: bytes) -> Segments:
        n, rem = divmod(len(payload) - 2, SEGMENT_SIZE)
        if len(payload) < 2 or rem or not 1 <= n <= MAX_SEGMENTS_PER_FRAME:
            raise DecodeError(
                Code.BAD_LENGTH,
                f"Segments: payload of {len(payload)} bytes; need 2 + 15 n with n in"
                f" 1..{MAX_SEGMENTS_PER_FRAME}",
            )
        return cls(int.from_bytes(payload[:2], "little"), bytes(payload[2:]))

    @classmethod
    def payload_size(cls) -> int:  # the largest
        return 2 + SEGMENT_SIZE * MAX_SEGMENTS_PER_FRAME


# -- board -> host: replies


def pack_segments(
    first_index: int,
    steps: ArrayLike,
    duration_us: ArrayLike,
    flags: ArrayLike = 0,
    *,
    per_frame: int = MAX_SEGMENTS_PER_FRAME,
    check: bool = True,
) -> list[Segments]:
    """Split a plan of N segments into :class:`Segments` messages of ``per_frame`` (1..4) each.

    Indices run from ``first_index`` (mod 2**16). Vectorised: one structured array, then byte
    slices; about a microsecond per segment.
    """
    if not 1 <= per_frame <= MAX_SEGMENTS_PER_FRAME:
        raise ValueError(f"per_frame must be 1..{MAX_SEGMENTS_PER_FRAME}")
    raw = segment_records(steps, duration_us, flags, check=check).tobytes()
    step = per_frame * SEGMENT_SIZE
    out = []
    for k, off in enumerate(range(0, len(raw), step)):
        out.append(Segments((first_index + k * per_frame) & 0xFFFF, raw[off : off + step]))
    return out


def bresenham_offsets(delta: ArrayLike, ticks: ArrayLike) -> NDArray[np.int64]:
    """Reference step schedule inside one segment (what the firmware's Bresenham produces).

    ``delta (6,)`` signed step deltas; ``ticks (K,)`` tick numbers ``0..n`` with
    ``n = max|delta|``. Returns ``(K, 6)``: each joint's offset from the segment start after
    that many ticks, ``sign(d) * floor((i * |d| + n // 2) / n)``. Tick ``i`` happens at
    ``i * duration_us / n`` after the segment start.
    """
    d = np.asarray(delta, dtype=np.int64).reshape(N_JOINTS)
    i = np.asarray(ticks, dtype=np.int64).reshape(-1, 1)
    n = int(np.abs(d).max())
    if n == 0:
        return np.zeros((i.shape[0], N_JOINTS), dtype=np.int64)
    if (i < 0).any() or (i > n).any():
        raise ValueError(f"ticks must be 0..{n}")
    return np.sign(d) * ((i * np.abs(d) + n // 2) // n)


def validate_segments(
    records: NDArray[Any],
    planned: ArrayLike,
    max_steps: ArrayLike,
    max_rate: ArrayLike,
    active_limits: int = 0,
    home_to_max: ArrayLike = (False,) * 6,
) -> tuple[Code, int, NDArray[np.int64]]:
    """The board's per-segment checks of a SEGMENTS command (after the state checks).

    ``records`` a :data:`SEGMENT_DTYPE` array; ``planned (6,)`` the position at the end of the
    queue (steps); ``max_steps``, ``max_rate`` per joint from the configuration. Checks segment
    by segment, in order: reserved flags or zero duration (BAD_ARGUMENT), a joint's rate
    ``|d| * 1e6 > max_rate * duration_us`` (TOO_FAST), an end position outside
    ``0..max_steps`` (SOFT_LIMIT), a joint moving toward its limit switch while the switch is
    active (LIMIT_ACTIVE; ``active_limits`` the mask of active switches, ``home_to_max`` per
    joint: the switch is at the positive end). Returns ``(code, detail, planned_after)`` with
    ``detail = (k << 4) | j`` (segment k of the frame, joint j, j = 15 for a non-joint field).
    """
    pos = np.asarray(planned, dtype=np.int64).copy()
    mx = np.asarray(max_steps, dtype=np.int64)
    rate = np.asarray(max_rate, dtype=np.int64)
    active = ((active_limits >> np.arange(len(pos))) & 1).astype(bool)
    to_max = np.asarray(home_to_max, dtype=bool)
    if len(records) == 0:
        return Code.OK, 0, pos
    # every segment's checks at once (integers: exact); the first failing segment, and in it
    # the first failing check, is the answer segment by segment would give
    dur = records["duration_us"].astype(np.int64)
    d = records["steps"].astype(np.int64).reshape(len(records), -1)
    ends = pos + np.cumsum(d, axis=0)
    checks = (
        (Code.BAD_ARGUMENT, ((records["flags"].astype(np.int64) & SEG_RESERVED) != 0) | (dur == 0)),
        (Code.TOO_FAST, np.abs(d) * 1_000_000 > rate * dur[:, None]),
        (Code.SOFT_LIMIT, (ends < 0) | (ends > mx)),
        (Code.LIMIT_ACTIVE, active & (d != 0) & ((d > 0) == to_max)),
    )
    fails = np.column_stack([c if c.ndim == 1 else c.any(axis=1) for _, c in checks])
    bad = fails.any(axis=1)
    if not bad.any():
        return Code.OK, 0, ends[-1].copy()
    k = int(np.argmax(bad))
    before = pos if k == 0 else ends[k - 1].copy()
    which = int(np.argmax(fails[k]))
    code, c = checks[which]
    j = 0x0F if c.ndim == 1 else int(np.argmax(c[k]))
    return code, (k << 4) | j, before
