"""The aracmm link protocol: pure encoding and decoding, no serial I/O.

This module is the executable form of ``docs/protocol.md``; every test vector in that document is
produced by this code. A frame on the wire is::

    7E | escaped( LEN  SEQ  TYPE  PAYLOAD[LEN]  CRC_lo  CRC_hi ) | 7E

- ``7E`` (:data:`FLAG`) opens and closes every frame and never occurs inside one;
- ``LEN`` is the payload length in bytes (0..:data:`MAX_PAYLOAD`), ``SEQ`` the sequence number,
  ``TYPE`` the message type (:class:`MsgType`);
- ``CRC`` is CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF, no reflection, no final xor) over
  ``LEN SEQ TYPE PAYLOAD`` before escaping, sent little-endian;
- escaping: each of ``7E``, ``7D`` (:data:`ESC`) and ``18`` (:data:`STOP`) inside the frame is
  sent as ``7D`` followed by the byte xor ``20``; so a bare ``18`` is always the out-of-band STOP.

All multi-byte fields are little-endian. Messages are frozen dataclasses; host-to-board commands
(:class:`Command`) have types ``0x01..0x3F``, board replies (:class:`Reply`) ``0x80..0xBF`` and
board events (:class:`Event`) ``0xC0..0xFF``. Every board message starts with the 8-byte
:class:`Status` block that carries the flow control (free queue slots, consumed receive bytes,
segments done).

Units: durations in microseconds (``_us``), times in milliseconds (``_ms``), rates in steps per
second (``_rate``), positions and distances in motor steps.
"""

from __future__ import annotations

import binascii
import struct
import zlib
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from enum import IntEnum, IntFlag
from typing import Any, ClassVar, TypeAlias

import numpy as np
from numpy.typing import ArrayLike, NDArray

# --------------------------------------------------------------------------------------------
# constants

PROTOCOL_VERSION = 1
N_JOINTS = 6

FLAG = 0x7E  #: opens and closes every frame
ESC = 0x7D  #: escape: the next byte is xored with ESC_XOR
STOP = 0x18  #: the out-of-band STOP byte (ASCII CAN, Ctrl-X); never appears inside a frame
ESC_XOR = 0x20
SPECIAL_BYTES = (FLAG, ESC, STOP)

HEADER_SIZE = 3  #: LEN, SEQ, TYPE
CRC_SIZE = 2
MAX_PAYLOAD = 64  #: largest payload (bytes) a receiver must accept
#: Largest frame on the wire: both flags plus every body byte escaped (2 bytes each).
MAX_WIRE_FRAME = 2 + 2 * (HEADER_SIZE + MAX_PAYLOAD + CRC_SIZE)

SEGMENT_SIZE = 15  #: bytes per segment record
MAX_SEGMENTS_PER_FRAME = 4  #: protocol upper bound (payload 2 + 4 x 15 = 62 bytes)
MAX_DELTA = 32767  #: largest |step delta| of one joint in one segment
DEDUP_WINDOW = 16  #: frames the host may have unanswered; the board remembers this many results
CONFIG_PART_SIZE = 21  #: bytes of one configuration part (a joint, or the global part)
N_CONFIG_PARTS = N_JOINTS + 1  #: parts 0..5 are joints J1..J6, part 6 is the global part
GLOBAL_PART = N_JOINTS

#: Segment record on the wire and in the board's queue: 15 bytes, packed, little-endian.
SEGMENT_DTYPE = np.dtype(
    [("steps", "<i2", (N_JOINTS,)), ("duration_us", "<u2"), ("flags", "u1")], align=False
)
assert SEGMENT_DTYPE.itemsize == SEGMENT_SIZE


# --------------------------------------------------------------------------------------------
# enumerations


class MsgType(IntEnum):
    """Message types. Commands 0x01-0x0F are queries (re-executed when repeated), commands
    0x10-0x3F are actions (executed at most once per sequence number)."""

    # host -> board: queries
    HELLO = 0x01
    PING = 0x02
    QUERY_STATUS = 0x03
    QUERY_POSITION = 0x04
    QUERY_PROBE = 0x05
    # host -> board: actions
    CONFIG = 0x10
    ENABLE = 0x11
    HOME = 0x12
    SET_POSITION = 0x13
    CLEAR = 0x14
    SEGMENTS = 0x15
    # board -> host: replies (SEQ = the command's SEQ)
    ACK = 0x80
    HELLO_REPLY = 0x81
    PONG = 0x82
    STATUS_REPLY = 0x83
    POSITION_REPLY = 0x84
    PROBE_REPLY = 0x85
    # board -> host: events (SEQ = the board's event counter)
    BOOT = 0xC0
    NAK = 0xC1
    PROGRESS = 0xC2
    PROBE = 0xC3
    ALARM = 0xC4
    HOMED = 0xC5


def is_query(msg_type: int) -> bool:
    """True for commands that the board re-executes when a duplicate arrives (0x01..0x0F)."""
    return 0x01 <= msg_type <= 0x0F


def is_command(msg_type: int) -> bool:
    return 0x01 <= msg_type <= 0x3F


def is_reply(msg_type: int) -> bool:
    return 0x80 <= msg_type <= 0xBF


def is_event(msg_type: int) -> bool:
    return 0xC0 <= msg_type <= 0xFF


class CodeKind(IntEnum):
    """What a :class:`Code` means for the board's state."""

    OK = 0
    LINK = 1  #: transport problem: NAK reason or a decoder statistic; nothing executed
    COMMAND = 2  #: per-command error in an ACK: the command was not executed, state unchanged
    HALT = 3  #: motion stopped on purpose, queue flushed, state HALTED until CLEAR
    ALARM = 4  #: a fault stopped motion, queue flushed, state HALTED until CLEAR


class Code(IntEnum):
    """Result, error and alarm codes (one byte). See :data:`CODE_INFO` for kinds and messages."""

    OK = 0x00
    # link (NAK reasons)
    BAD_CRC = 0x01
    BAD_FRAME = 0x02
    OUT_OF_ORDER = 0x03
    RX_OVERFLOW = 0x04
    # per-command errors (ACK code)
    UNKNOWN_COMMAND = 0x10
    BAD_LENGTH = 0x11
    BAD_ARGUMENT = 0x12
    NO_SESSION = 0x13
    PROTOCOL_MISMATCH = 0x14
    NOT_CONFIGURED = 0x15
    CONFIG_MISMATCH = 0x16
    MOTORS_DISABLED = 0x17
    NOT_HOMED = 0x18
    BAD_STATE = 0x19
    HALTED = 0x1A
    QUEUE_FULL = 0x1B
    SEGMENT_INDEX = 0x1C
    SOFT_LIMIT = 0x1D
    TOO_FAST = 0x1E
    CLEAR_REFUSED = 0x1F
    # halts (HALTED state, no fault)
    STOPPED = 0x40
    PROBE_CONTACT = 0x41
    # alarms (HALTED state, fault)
    PROBE_ALREADY_TRIGGERED = 0x42
    PROBE_NO_CONTACT = 0x43
    PROBE_UNEXPECTED = 0x44
    LIMIT_HIT = 0x45
    ESTOP = 0x46
    HOMING_FAILED = 0x47
    QUEUE_UNDERRUN = 0x48
    WATCHDOG = 0x49
    DISABLED_WHILE_MOVING = 0x4A
    INTERNAL = 0x4B

    @property
    def kind(self) -> CodeKind:
        return CODE_INFO[self][0]

    @property
    def message(self) -> str:
        """A plain one-line message for a user."""
        return CODE_INFO[self][1]

    @property
    def is_halt(self) -> bool:
        """True if this code puts the board into HALTED (a halt or an alarm)."""
        return self.kind in (CodeKind.HALT, CodeKind.ALARM)


#: code -> (kind, plain message). docs/protocol.md has the same table (a test checks it).
CODE_INFO: dict[Code, tuple[CodeKind, str]] = {
    Code.OK: (CodeKind.OK, "ok"),
    Code.BAD_CRC: (CodeKind.LINK, "a frame arrived with a bad CRC (line noise); it is resent"),
    Code.BAD_FRAME: (
        CodeKind.LINK,
        "a malformed frame arrived (bad length, bad escape, truncated or too long); it is resent",
    ),
    Code.OUT_OF_ORDER: (
        CodeKind.LINK,
        "a frame arrived out of order (an earlier one was lost); frames are resent from the"
        " expected one",
    ),
    Code.RX_OVERFLOW: (
        CodeKind.LINK,
        "the board's receive buffer overflowed and bytes were lost (host sent too fast)",
    ),
    Code.UNKNOWN_COMMAND: (CodeKind.COMMAND, "the board does not know this command"),
    Code.BAD_LENGTH: (CodeKind.COMMAND, "the command's payload has the wrong length"),
    Code.BAD_ARGUMENT: (CodeKind.COMMAND, "a command argument is out of range"),
    Code.NO_SESSION: (
        CodeKind.COMMAND,
        "no session: the board has not been greeted since it started (was it reset?)",
    ),
    Code.PROTOCOL_MISMATCH: (
        CodeKind.COMMAND,
        "the board speaks a different protocol version; update the firmware or aracmm",
    ),
    Code.NOT_CONFIGURED: (
        CodeKind.COMMAND,
        "the board has no joint configuration yet; send the configuration first",
    ),
    Code.CONFIG_MISMATCH: (
        CodeKind.COMMAND,
        "the board's joint configuration differs from the host's (configuration hash mismatch)",
    ),
    Code.MOTORS_DISABLED: (CodeKind.COMMAND, "the motors are disabled; enable them first"),
    Code.NOT_HOMED: (
        CodeKind.COMMAND,
        "a joint has no reference position; home the arm (or set the position) first",
    ),
    Code.BAD_STATE: (
        CodeKind.COMMAND,
        "the command is not allowed in the board's current state (moving, homing or enabled)",
    ),
    Code.HALTED: (
        CodeKind.COMMAND,
        "motion is halted after a stop, probe contact or alarm; clear it first",
    ),
    Code.QUEUE_FULL: (
        CodeKind.COMMAND,
        "queue overflow: the segment queue has no room for these segments; nothing was queued",
    ),
    Code.SEGMENT_INDEX: (
        CodeKind.COMMAND,
        "the segments' index does not follow the last queued segment; nothing was queued",
    ),
    Code.SOFT_LIMIT: (
        CodeKind.COMMAND,
        "a segment would move a joint outside its step range; nothing was queued",
    ),
    Code.TOO_FAST: (
        CodeKind.COMMAND,
        "a segment exceeds a joint's maximum step rate; nothing was queued",
    ),
    Code.CLEAR_REFUSED: (
        CodeKind.COMMAND,
        "the halt cannot be cleared while its cause persists (E-stop still pressed)",
    ),
    Code.STOPPED: (CodeKind.HALT, "motion stopped by the STOP byte"),
    Code.PROBE_CONTACT: (CodeKind.HALT, "the probe touched; motion stopped and counts latched"),
    Code.PROBE_ALREADY_TRIGGERED: (
        CodeKind.ALARM,
        "the probe was already triggered before the probing move started (stylus touching or"
        " stuck?)",
    ),
    Code.PROBE_NO_CONTACT: (
        CodeKind.ALARM,
        "no contact within the allowed travel: the probing move ended without a trigger",
    ),
    Code.PROBE_UNEXPECTED: (
        CodeKind.ALARM,
        "the probe triggered during a non-probing move (collision?); motion stopped",
    ),
    Code.LIMIT_HIT: (CodeKind.ALARM, "a limit switch was hit during a move; motion stopped"),
    Code.ESTOP: (CodeKind.ALARM, "the emergency stop input is active; motion stopped"),
    Code.HOMING_FAILED: (
        CodeKind.ALARM,
        "homing failed: a limit switch was not found within the allowed travel, or stuck",
    ),
    Code.QUEUE_UNDERRUN: (
        CodeKind.ALARM,
        "the segment queue ran empty in the middle of a move (host too slow); motion stopped",
    ),
    Code.WATCHDOG: (
        CodeKind.ALARM,
        "no frame from the host within the watchdog time; motion stopped",
    ),
    Code.DISABLED_WHILE_MOVING: (
        CodeKind.HALT,
        "the motors were disabled while moving; motion stopped and the position is lost",
    ),
    Code.INTERNAL: (CodeKind.ALARM, "internal firmware fault; motion stopped"),
}


class State(IntEnum):
    """The board's motion state (status block byte 0)."""

    IDLE = 0  #: not moving, queue empty
    RUNNING = 1  #: executing queued segments
    HOMING = 2  #: running a HOME command
    HALTED = 3  #: motion stopped by a halt or an alarm, queue flushed; CLEAR needed


class StatusFlags(IntFlag):
    """Status block byte 1."""

    SESSION = 0x01  #: a HELLO was accepted since the board started
    CONFIGURED = 0x02  #: all configuration parts have been received
    ENABLED = 0x04  #: the motor drivers are enabled
    HOMED = 0x08  #: all six joints have a reference position
    PROBE = 0x10  #: the probe input is active (stylus deflected) right now
    ESTOP = 0x20  #: the E-stop input is active right now
    LIMIT = 0x40  #: some limit switch input is active (debounced) right now


class SegFlags(IntFlag):
    """Per-segment flags (segment record byte 14). Bits 2-7 are reserved and must be 0."""

    PROBE = 0x01  #: probe armed: stop everything on the trigger edge and latch all counters
    CHAIN = 0x02  #: another segment follows without a stop: an empty queue after it is an underrun


class JointFlags(IntFlag):
    """Joint configuration flags (joint part byte 20). Bits 3-7 are reserved and must be 0."""

    HOME_TO_MAX = 0x01  #: the home switch is at the positive end (else at the negative end)
    INVERT_DIR = 0x02  #: invert the direction pin (positive steps drive the pin low)
    LIMIT_ACTIVE_LOW = 0x04  #: the limit switch reads active when the pin is low


class GlobalFlags(IntFlag):
    """Global configuration flags (global part byte 0). Bits 4-7 are reserved and must be 0."""

    PROBE_ACTIVE_LOW = 0x01  #: the probe reads triggered when its pin is low
    ESTOP_PRESENT = 0x02  #: an E-stop input is wired and monitored
    ESTOP_ACTIVE_LOW = 0x04  #: the E-stop reads active when its pin is low
    ENABLE_ACTIVE_HIGH = 0x08  #: drive the drivers' enable pin high to enable (else low)


_SEG_RESERVED = 0xFF & ~int(SegFlags.PROBE | SegFlags.CHAIN)
_JOINT_RESERVED = 0xFF & ~int(
    JointFlags.HOME_TO_MAX | JointFlags.INVERT_DIR | JointFlags.LIMIT_ACTIVE_LOW
)
_GLOBAL_RESERVED = 0xFF & ~int(
    GlobalFlags.PROBE_ACTIVE_LOW
    | GlobalFlags.ESTOP_PRESENT
    | GlobalFlags.ESTOP_ACTIVE_LOW
    | GlobalFlags.ENABLE_ACTIVE_HIGH
)

_NO_STATUS_FLAGS = StatusFlags(0)
_NO_JOINT_FLAGS = JointFlags(0)
_NO_GLOBAL_FLAGS = GlobalFlags(0)


# --------------------------------------------------------------------------------------------
# checksums


def crc16(data: bytes | bytearray | memoryview, crc: int = 0xFFFF) -> int:
    """CRC-16/CCITT-FALSE: poly 0x1021, init 0xFFFF, MSB first, no final xor.

    ``crc16(b"123456789") == 0x29B1``. On AVR this is ``_crc_xmodem_update`` from
    ``<util/crc16.h>`` started at 0xFFFF. Pass ``crc`` to continue a running CRC.
    """
    return binascii.crc_hqx(data, crc)


def crc32(data: bytes | bytearray | memoryview) -> int:
    """CRC-32/ISO-HDLC (zlib, Ethernet): reflected poly 0xEDB88320, init and final xor
    0xFFFFFFFF. ``crc32(b"123456789") == 0xCBF43926``. Used for the configuration hash."""
    return zlib.crc32(data) & 0xFFFFFFFF


# --------------------------------------------------------------------------------------------
# framing


def escape(body: bytes) -> bytes:
    """Escape FLAG, ESC and STOP as ``ESC, byte ^ 0x20`` (ESC first, so nothing is doubled)."""
    return (
        body.replace(b"\x7d", b"\x7d\x5d")
        .replace(b"\x7e", b"\x7d\x5e")
        .replace(b"\x18", b"\x7d\x38")
    )


def encode_frame(seq: int, msg_type: int, payload: bytes = b"") -> bytes:
    """A complete wire frame: ``7E esc(LEN SEQ TYPE PAYLOAD CRC16le) 7E``.

    Raw on purpose: any type and payload up to :data:`MAX_PAYLOAD` bytes can be framed (tests
    use it to send unknown commands or wrong lengths). ``seq`` and ``msg_type`` are 0..255.
    """
    if not 0 <= seq <= 0xFF:
        raise ValueError(f"seq must be 0..255, got {seq}")
    if not 0 <= msg_type <= 0xFF:
        raise ValueError(f"msg_type must be 0..255, got {msg_type}")
    n = len(payload)
    if n > MAX_PAYLOAD:
        raise ValueError(f"payload of {n} bytes exceeds MAX_PAYLOAD = {MAX_PAYLOAD}")
    body = bytes((n, seq, msg_type)) + bytes(payload)
    body += crc16(body).to_bytes(2, "little")
    return b"\x7e" + escape(body) + b"\x7e"


@dataclass(frozen=True)
class Frame:
    """A frame that passed the framing and CRC checks (its payload is not interpreted yet)."""

    seq: int
    msg_type: int
    payload: bytes
    wire_size: int = field(default=0, compare=False)  #: bytes on the wire, both flags included

    def message(self) -> Message:
        """Interpret the payload: see :func:`decode_message`."""
        return decode_message(self)


class StopByte:
    """The out-of-band STOP byte, as an item of :meth:`Decoder.feed`'s output."""

    _instance: ClassVar[StopByte | None] = None

    def __new__(cls) -> StopByte:
        if cls._instance is None:
            cls._instance = super().__new__(cls)
        return cls._instance

    def __repr__(self) -> str:
        return "STOP_BYTE"


#: The single :class:`StopByte` instance.
STOP_BYTE = StopByte()

Item: TypeAlias = "Frame | StopByte"


@dataclass
class DecoderStats:
    """Counters of a :class:`Decoder` (mutable: they grow as bytes are fed)."""

    frames: int = 0  #: frames accepted (CRC and framing good)
    crc_errors: int = 0  #: complete frames whose CRC did not match
    frame_errors: int = 0  #: bad length, bad escape, truncated or over-long frames
    dropped_bytes: int = 0  #: bytes not part of an accepted frame (flags and STOP not counted)
    stop_bytes: int = 0  #: out-of-band STOP bytes seen
    bytes_in: int = 0  #: every byte fed


class Decoder:
    """Incremental frame decoder: feed it arbitrary chunks, it returns what they completed.

    The rules are the firmware's (docs/protocol.md, "Receiving"): a FLAG always ends the frame in
    progress and starts a new one; a bare STOP byte is reported as :data:`STOP_BYTE` in stream
    order and does not disturb the frame around it; a frame is accepted only if its LEN byte is
    <= ``max_payload``, every escape is valid, exactly ``LEN + 5`` bytes sit between its flags
    and the CRC matches. Anything else is counted (:attr:`stats`) and dropped, and decoding
    resumes at the next FLAG. The decoder never raises on input.
    """

    def __init__(self, max_payload: int = MAX_PAYLOAD) -> None:
        if not 0 <= max_payload <= 255:
            raise ValueError("max_payload must be 0..255")
        self.max_payload = max_payload
        self.stats = DecoderStats()
        self._open = False  # a FLAG has been seen: bytes belong to a frame candidate
        self._buf = bytearray()  # unescaped candidate bytes
        self._raw = 0  # wire bytes of the candidate (without flags)
        self._esc = False
        self._bad = False  # candidate already invalid: skip to the next FLAG

    def reset(self) -> None:
        """Forget any partial frame (counters are kept)."""
        self._open = False
        self._buf.clear()
        self._raw = 0
        self._esc = False
        self._bad = False

    def feed(self, data: bytes | bytearray | memoryview) -> list[Item]:
        """Decode ``data`` and return the frames (and STOP bytes) it completed, in order."""
        out: list[Item] = []
        stats = self.stats
        data = bytes(data)
        stats.bytes_in += len(data)
        buf = self._buf
        is_open, raw, esc, bad = self._open, self._raw, self._esc, self._bad
        max_payload = self.max_payload
        dropped = 0
        for b in data:
            if b == 0x18:  # STOP
                stats.stop_bytes += 1
                out.append(STOP_BYTE)
            elif b == 0x7E:  # FLAG: ends the candidate, starts the next
                if is_open and (raw or bad):
                    if not bad and not esc:
                        frame = self._check(buf, raw)
                        if frame is not None:
                            out.append(frame)
                    else:
                        stats.frame_errors += 1
                        stats.dropped_bytes += raw
                is_open = True
                buf.clear()
                raw = 0
                esc = bad = False
            elif not is_open:
                dropped += 1
            else:
                raw += 1
                if bad:
                    continue
                if esc:
                    esc = False
                    if b != 0x5E and b != 0x5D and b != 0x38:
                        bad = True
                        continue
                    b ^= ESC_XOR
                elif b == 0x7D:
                    esc = True
                    continue
                buf.append(b)
                n = len(buf)
                if n == 1:
                    if b > max_payload:
                        bad = True
                elif n > buf[0] + HEADER_SIZE + CRC_SIZE:
                    bad = True  # more bytes than LEN announces
        stats.dropped_bytes += dropped
        self._open, self._raw, self._esc, self._bad = is_open, raw, esc, bad
        return out

    def _check(self, buf: bytearray, raw: int) -> Frame | None:
        """A complete candidate between two flags: length and CRC checks."""
        stats = self.stats
        if len(buf) < HEADER_SIZE + CRC_SIZE or len(buf) != buf[0] + HEADER_SIZE + CRC_SIZE:
            stats.frame_errors += 1
            stats.dropped_bytes += raw
            return None
        body = bytes(buf)
        if crc16(body[:-2]) != int.from_bytes(body[-2:], "little"):
            stats.crc_errors += 1
            stats.dropped_bytes += raw
            return None
        stats.frames += 1
        return Frame(body[1], body[2], body[3:-2], wire_size=raw + 2)


def decode_stream(data: bytes) -> list[Item]:
    """Decode a complete byte string in one go (convenience for tests and tools)."""
    return Decoder().feed(data)


# --------------------------------------------------------------------------------------------
# messages


class DecodeError(ValueError):
    """A frame with a good CRC whose content cannot be interpreted.

    ``code`` is what the board answers in its ACK: UNKNOWN_COMMAND, BAD_LENGTH or
    BAD_ARGUMENT (an enumerated field holds an undefined value); ``detail`` is the payload byte
    offset of the bad field (0 otherwise).
    """

    def __init__(self, code: Code, message: str, detail: int = 0) -> None:
        super().__init__(message)
        self.code = code
        self.detail = detail


_RANGES = {
    "B": (0, 0xFF),
    "H": (0, 0xFFFF),
    "I": (0, 0xFFFFFFFF),
    "h": (-0x8000, 0x7FFF),
    "i": (-0x80000000, 0x7FFFFFFF),
}


def _parse_spec(spec: str) -> tuple[int, str]:
    """``"6i"`` -> (6, "i"); ``"B"`` -> (0, "B") (0: a scalar); ``"21s"`` -> (21, "s")."""
    count = spec[:-1]
    return (int(count) if count else 0), spec[-1]


class Message:
    """Base of every message. Subclasses are frozen dataclasses that declare ``TYPE`` and
    ``_FIELDS``: ``(name, struct code[, converter])`` in wire order, where the code is ``B H I
    h i`` (u8 u16 u32 i16 i32), ``6i`` (a tuple of six) or ``21s`` (bytes)."""

    TYPE: ClassVar[MsgType]
    _FIELDS: ClassVar[tuple[tuple[Any, ...], ...]] = ()
    _STRUCT: ClassVar[struct.Struct]
    _HAS_STATUS: ClassVar[bool] = False
    #: HELLO and HELLO_REPLY: later protocol versions may append fields, which are ignored.
    _ALLOW_EXTRA: ClassVar[bool] = False

    def __init_subclass__(cls, **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)
        cls._STRUCT = struct.Struct("<" + "".join(f[1] for f in cls._FIELDS))

    # -- validation (runs from each dataclass's __post_init__)
    def __post_init__(self) -> None:
        for spec in self._FIELDS:
            name, code = spec[0], spec[1]
            conv = spec[2] if len(spec) > 2 else None
            value = getattr(self, name)
            count, kind = _parse_spec(code)
            if kind == "s":
                if not isinstance(value, bytes | bytearray) or len(value) != count:
                    raise ValueError(f"{type(self).__name__}.{name}: need {count} bytes")
                object.__setattr__(self, name, bytes(value))
                continue
            lo, hi = _RANGES[kind]
            if count:
                vals = tuple(int(v) for v in value)
                if len(vals) != count:
                    raise ValueError(f"{type(self).__name__}.{name}: need {count} values")
                for v in vals:
                    if not lo <= v <= hi:
                        raise ValueError(f"{type(self).__name__}.{name}: {v} not in {lo}..{hi}")
                object.__setattr__(self, name, vals)
            else:
                v = int(value)
                if not lo <= v <= hi:
                    raise ValueError(f"{type(self).__name__}.{name}: {v} not in {lo}..{hi}")
                object.__setattr__(self, name, conv(v) if conv is not None else v)

    # -- wire form
    def _values(self) -> list[Any]:
        vals: list[Any] = []
        for spec in self._FIELDS:
            v = getattr(self, spec[0])
            if isinstance(v, tuple):
                vals.extend(v)
            else:
                vals.append(v)
        return vals

    def payload(self) -> bytes:
        """The payload bytes (without LEN, SEQ, TYPE and CRC)."""
        body = self._STRUCT.pack(*self._values())
        if self._HAS_STATUS:
            return self.status.payload() + body  # type: ignore[attr-defined]
        return body

    @classmethod
    def _unpack(cls, payload: bytes, offset: int = 0) -> dict[str, Any]:
        n = len(payload) - offset
        if n != cls._STRUCT.size and not (cls._ALLOW_EXTRA and n > cls._STRUCT.size):
            raise DecodeError(
                Code.BAD_LENGTH,
                f"{cls.__name__}: payload of {len(payload)} bytes, expected"
                f" {offset + cls._STRUCT.size}",
            )
        raw = cls._STRUCT.unpack_from(payload, offset)
        out: dict[str, Any] = {}
        i = 0
        pos = offset
        for spec in cls._FIELDS:
            name, code = spec[0], spec[1]
            conv = spec[2] if len(spec) > 2 else None
            count, kind = _parse_spec(code)
            if kind == "s" or not count:
                v = raw[i]
                i += 1
                if conv is not None:
                    try:
                        v = conv(v)
                    except ValueError:
                        raise DecodeError(
                            Code.BAD_ARGUMENT, f"{cls.__name__}.{name}: bad value {v}", pos
                        ) from None
                out[name] = v
            else:
                out[name] = tuple(raw[i : i + count])
                i += count
            pos += struct.calcsize("<" + code)
        return out

    @classmethod
    def from_payload(cls, payload: bytes) -> Message:
        """Parse a payload; raises :class:`DecodeError` (BAD_LENGTH, BAD_ARGUMENT)."""
        if cls._HAS_STATUS:
            if len(payload) < STATUS_SIZE:
                raise DecodeError(Code.BAD_LENGTH, f"{cls.__name__}: payload too short")
            status = Status.from_bytes(payload[:STATUS_SIZE])
            return cls(status=status, **cls._unpack(payload, STATUS_SIZE))  # type: ignore[call-arg]
        return cls(**cls._unpack(payload))

    @classmethod
    def payload_size(cls) -> int:
        """Fixed payload size in bytes (:class:`Segments` overrides this: it is variable)."""
        return cls._STRUCT.size + (STATUS_SIZE if cls._HAS_STATUS else 0)


def _bool01(v: int) -> bool:
    if v not in (0, 1):
        raise ValueError(v)
    return bool(v)


# -- the status block


STATUS_SIZE = 8
_STATUS_STRUCT = struct.Struct("<BBBBHH")


@dataclass(frozen=True)
class Status:
    """The 8-byte block that starts every board message: state and flow control.

    ``queue_free``: free segment slots right now. ``rx_count``: bytes the board has taken from
    its receive buffer since the last HELLO (mod 2**16; STOP bytes not counted). ``done``:
    segments retired since boot (finished or flushed, mod 2**16); it is also the index of the
    next segment to start. ``halt_code``: why the board is HALTED (:data:`Code.OK` otherwise).
    """

    state: State = State.IDLE
    flags: StatusFlags = _NO_STATUS_FLAGS
    queue_free: int = 0
    halt_code: Code = Code.OK
    rx_count: int = 0
    done: int = 0

    def __post_init__(self) -> None:
        for name, hi in (("queue_free", 0xFF), ("rx_count", 0xFFFF), ("done", 0xFFFF)):
            v = int(getattr(self, name))
            if not 0 <= v <= hi:
                raise ValueError(f"Status.{name}: {v} not in 0..{hi}")
            object.__setattr__(self, name, v)
        object.__setattr__(self, "state", State(int(self.state)))
        f = int(self.flags)
        if not 0 <= f <= 0xFF:
            raise ValueError(f"Status.flags: {f} not in 0..255")
        object.__setattr__(self, "flags", StatusFlags(f))
        object.__setattr__(self, "halt_code", Code(int(self.halt_code)))

    def payload(self) -> bytes:
        return _STATUS_STRUCT.pack(
            int(self.state),
            int(self.flags),
            self.queue_free,
            int(self.halt_code),
            self.rx_count,
            self.done,
        )

    @classmethod
    def from_bytes(cls, data: bytes) -> Status:
        state, flags, free, halt, rx, done = _STATUS_STRUCT.unpack(data[:STATUS_SIZE])
        try:
            return cls(State(state), StatusFlags(flags), free, Code(halt), rx, done)
        except ValueError:
            bad = 0 if state not in State._value2member_map_ else 3
            raise DecodeError(
                Code.BAD_ARGUMENT, "status block: undefined state or code", bad
            ) from None


class Command(Message):
    """Host -> board."""


class BoardMessage(Message):
    """Board -> host: every payload starts with a :class:`Status` block."""

    _HAS_STATUS: ClassVar[bool] = True

    def __post_init__(self) -> None:
        if not isinstance(getattr(self, "status", None), Status):
            raise TypeError(f"{type(self).__name__}.status must be a Status")
        super().__post_init__()


class Reply(BoardMessage):
    """Board -> host, answering the command with the same SEQ."""


class Event(BoardMessage):
    """Board -> host, unsolicited; SEQ is the board's event counter."""


# -- host -> board: queries


@dataclass(frozen=True)
class Hello(Command):
    """Start a session: the board answers :class:`HelloReply`. Layout frozen in all versions."""

    TYPE = MsgType.HELLO
    _FIELDS = (("version", "B"),)
    _ALLOW_EXTRA = True
    version: int = PROTOCOL_VERSION  #: protocol version the host speaks


@dataclass(frozen=True)
class Ping(Command):
    """Heartbeat; the board echoes ``token`` in :class:`Pong` (e.g. a host timestamp)."""

    TYPE = MsgType.PING
    _FIELDS = (("token", "I"),)
    token: int = 0


@dataclass(frozen=True)
class QueryStatus(Command):
    TYPE = MsgType.QUERY_STATUS


@dataclass(frozen=True)
class QueryPosition(Command):
    TYPE = MsgType.QUERY_POSITION


@dataclass(frozen=True)
class QueryProbe(Command):
    TYPE = MsgType.QUERY_PROBE


# -- host -> board: actions


@dataclass(frozen=True)
class Configure(Command):
    """Write configuration part ``part`` (0..5: joint J1..J6, 6: global), 21 bytes.

    Build it with :meth:`BoardConfig.messages`, or :meth:`joint_config` / :meth:`global_config`
    to read it back.
    """

    TYPE = MsgType.CONFIG
    _FIELDS = (("part", "B"), ("data", f"{CONFIG_PART_SIZE}s"))
    part: int
    data: bytes

    def joint_config(self) -> JointConfig:
        return JointConfig.from_bytes(self.data)

    def global_config(self) -> GlobalConfig:
        return GlobalConfig.from_bytes(self.data)


@dataclass(frozen=True)
class Enable(Command):
    """Enable (``on``) or disable the motor drivers. Enabling requires ``config_hash`` to equal
    the board's configuration hash; disabling ignores it (send 0)."""

    TYPE = MsgType.ENABLE
    _FIELDS = (("on", "B", _bool01), ("config_hash", "I"))
    on: bool
    config_hash: int = 0


@dataclass(frozen=True)
class Home(Command):
    """Home joints against their limit switches in stages: ``stages[k]`` is a joint bitmask
    (bit j = joint J(j+1)); joints of one stage home together, stages run in order, the first 0
    ends the list. E.g. ``(0x3F, 0, 0, 0, 0, 0)`` all at once."""

    TYPE = MsgType.HOME
    _FIELDS = (("stages", f"{N_JOINTS}B"),)
    stages: tuple[int, ...]

    @classmethod
    def sequence(cls, *masks: int) -> Home:
        """``Home.sequence(0x01, 0x02, ...)``: pad the stage list with zeros."""
        if len(masks) > N_JOINTS:
            raise ValueError(f"at most {N_JOINTS} stages")
        return cls(tuple(masks) + (0,) * (N_JOINTS - len(masks)))


@dataclass(frozen=True)
class SetPosition(Command):
    """Set the absolute step count of the joints in ``mask`` (bit j = J(j+1)) and mark them
    referenced; the other entries of ``steps`` are ignored."""

    TYPE = MsgType.SET_POSITION
    _FIELDS = (("mask", "B"), ("steps", f"{N_JOINTS}i"))
    mask: int
    steps: tuple[int, ...]


@dataclass(frozen=True)
class Clear(Command):
    """Clear a halt or alarm (HALTED -> IDLE)."""

    TYPE = MsgType.CLEAR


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


@dataclass(frozen=True)
class Ack(Reply):
    """The reply to an action (and to any command that failed): ``code`` OK or an error,
    ``detail`` says where (see docs/protocol.md, "Error detail")."""

    TYPE = MsgType.ACK
    _FIELDS = (("code", "B", Code), ("detail", "B"))
    status: Status
    code: Code = Code.OK
    detail: int = 0


@dataclass(frozen=True)
class HelloReply(Reply):
    """The board's identity and limits. The layout is frozen across protocol versions (later
    versions may only append fields). ``result`` is OK or PROTOCOL_MISMATCH."""

    TYPE = MsgType.HELLO_REPLY
    _ALLOW_EXTRA = True
    _FIELDS = (
        ("protocol_version", "B"),
        ("result", "B", Code),
        ("fw_version", "3B"),
        ("n_joints", "B"),
        ("queue_size", "B"),
        ("max_segments_per_frame", "B"),
        ("dedup_window", "B"),
        ("rx_window", "H"),
        ("boot_id", "H"),
        ("next_index", "H"),
        ("max_step_rate", "H"),
        ("config_hash", "I"),
        ("uptime_ms", "I"),
    )
    status: Status
    protocol_version: int
    result: Code
    fw_version: tuple[int, ...]  #: (major, minor, patch)
    n_joints: int
    queue_size: int  #: segment slots
    max_segments_per_frame: int
    dedup_window: int
    rx_window: int  #: bytes the host may have in flight (the receive ring size)
    boot_id: int
    next_index: int  #: index the next queued segment must carry
    max_step_rate: int  #: steps/s, the firmware's limit per joint
    config_hash: int  #: CRC-32 of the stored configuration, 0 if not configured
    uptime_ms: int


@dataclass(frozen=True)
class Pong(Reply):
    TYPE = MsgType.PONG
    _FIELDS = (("token", "I"), ("uptime_ms", "I"))
    status: Status
    token: int
    uptime_ms: int


@dataclass(frozen=True)
class StatusReply(Reply):
    """Everything about the board's state except positions (see :class:`PositionReply`)."""

    TYPE = MsgType.STATUS_REPLY
    _FIELDS = (
        ("halt_detail", "B"),
        ("referenced", "B"),
        ("limits", "B"),
        ("halt_index", "H"),
        ("next_index", "H"),
        ("uptime_ms", "I"),
        ("config_hash", "I"),
        ("crc_errors", "H"),
        ("frame_errors", "H"),
        ("rx_overflows", "H"),
        ("duplicates", "H"),
    )
    status: Status
    halt_detail: int  #: detail byte of the current halt (0 if none)
    referenced: int  #: bit j: joint J(j+1) has a reference position
    limits: int  #: bit j: limit switch of J(j+1) active (debounced)
    halt_index: int  #: segment active at the last halt (or the next index if none was)
    next_index: int  #: index the next queued segment must carry
    uptime_ms: int
    config_hash: int
    crc_errors: int  #: counters since boot, saturating at 65535
    frame_errors: int
    rx_overflows: int
    duplicates: int


@dataclass(frozen=True)
class PositionReply(Reply):
    TYPE = MsgType.POSITION_REPLY
    _FIELDS = (("referenced", "B"), ("steps", f"{N_JOINTS}i"))
    status: Status
    referenced: int
    steps: tuple[int, ...]  #: absolute step counts J1..J6


@dataclass(frozen=True)
class ProbeReply(Reply):
    """The last probe record (``count`` 0 and ``result`` OK: none since boot).

    ``result`` is PROBE_CONTACT, PROBE_ALREADY_TRIGGERED, PROBE_NO_CONTACT or
    PROBE_UNEXPECTED; ``count`` increments (mod 256) with every new record; ``segment_index`` is
    the segment during which it happened; ``steps`` the six counters latched at that moment.
    """

    TYPE = MsgType.PROBE_REPLY
    _FIELDS = (
        ("result", "B", Code),
        ("count", "B"),
        ("segment_index", "H"),
        ("steps", f"{N_JOINTS}i"),
    )
    status: Status
    result: Code
    count: int
    segment_index: int
    steps: tuple[int, ...]


# -- board -> host: events


@dataclass(frozen=True)
class Boot(Event):
    """Sent once when the firmware starts. ``reset_cause`` is the AVR's MCUSR (1 power-on,
    2 external/DTR, 4 brown-out, 8 watchdog, 16 JTAG)."""

    TYPE = MsgType.BOOT
    _FIELDS = (("protocol_version", "B"), ("reset_cause", "B"), ("boot_id", "H"))
    status: Status
    protocol_version: int
    reset_cause: int
    boot_id: int


@dataclass(frozen=True)
class Nak(Event):
    """A frame was lost or damaged: resend everything from ``expected`` (the seq the board
    waits for). ``reason`` is a LINK code."""

    TYPE = MsgType.NAK
    _FIELDS = (("expected", "B"), ("reason", "B", Code))
    status: Status
    expected: int
    reason: Code


@dataclass(frozen=True)
class Progress(Event):
    """Only the status block: segments done and free slots, while moving."""

    TYPE = MsgType.PROGRESS
    status: Status


@dataclass(frozen=True)
class ProbeEvent(Event):
    """A new probe record (same fields as :class:`ProbeReply`)."""

    TYPE = MsgType.PROBE
    _FIELDS = ProbeReply._FIELDS
    status: Status
    result: Code
    count: int
    segment_index: int
    steps: tuple[int, ...]


@dataclass(frozen=True)
class AlarmEvent(Event):
    """Motion halted for ``code`` (any HALT or ALARM code except the probe ones, which come as
    :class:`ProbeEvent`); ``steps`` is the position where motion stopped."""

    TYPE = MsgType.ALARM
    _FIELDS = (
        ("code", "B", Code),
        ("detail", "B"),
        ("segment_index", "H"),
        ("steps", f"{N_JOINTS}i"),
    )
    status: Status
    code: Code
    detail: int
    segment_index: int
    steps: tuple[int, ...]


@dataclass(frozen=True)
class HomedEvent(Event):
    """A HOME command finished successfully; ``referenced`` is the referenced-joints mask."""

    TYPE = MsgType.HOMED
    _FIELDS = (("referenced", "B"),)
    status: Status
    referenced: int


MESSAGE_CLASSES: dict[int, type[Message]] = {
    cls.TYPE: cls
    for cls in (
        Hello,
        Ping,
        QueryStatus,
        QueryPosition,
        QueryProbe,
        Configure,
        Enable,
        Home,
        SetPosition,
        Clear,
        Segments,
        Ack,
        HelloReply,
        Pong,
        StatusReply,
        PositionReply,
        ProbeReply,
        Boot,
        Nak,
        Progress,
        ProbeEvent,
        AlarmEvent,
        HomedEvent,
    )
}
assert set(MESSAGE_CLASSES) == set(MsgType)


def encode(msg: Message, seq: int) -> bytes:
    """The wire bytes of ``msg`` with sequence number ``seq`` (0..255)."""
    return encode_frame(seq, msg.TYPE, msg.payload())


def decode_message(frame: Frame) -> Message:
    """Interpret a :class:`Frame`'s payload.

    Raises :class:`DecodeError` with ``code`` UNKNOWN_COMMAND (undefined type), BAD_LENGTH
    (wrong payload length for the type) or BAD_ARGUMENT (an enumerated field out of its set).
    """
    cls = MESSAGE_CLASSES.get(frame.msg_type)
    if cls is None:
        raise DecodeError(Code.UNKNOWN_COMMAND, f"unknown message type 0x{frame.msg_type:02X}")
    return cls.from_payload(frame.payload)


def decode(data: bytes) -> list[tuple[int, Message]]:
    """``(seq, message)`` for every frame in a complete byte string (DecodeError propagates)."""
    return [(it.seq, decode_message(it)) for it in Decoder().feed(data) if isinstance(it, Frame)]


# --------------------------------------------------------------------------------------------
# segments from arrays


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
            if d64.min() < 1 or d64.max() > 0xFFFF:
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


# --------------------------------------------------------------------------------------------
# the joint configuration and its hash

_JOINT_STRUCT = struct.Struct("<iiHHHHIB")
_GLOBAL_STRUCT = struct.Struct("<BBHB16x")
assert _JOINT_STRUCT.size == CONFIG_PART_SIZE == _GLOBAL_STRUCT.size


@dataclass(frozen=True)
class JointConfig:
    """Configuration part of one joint (21 bytes). Positions in steps, rates in steps/s.

    The joint's soft range is ``0..max_steps``. Homing (docs/protocol.md, "Homing") drives
    towards the switch at ``home_fast_rate``, backs off ``home_backoff`` steps, re-approaches at
    ``home_slow_rate``, sets the position to ``home_steps`` where the switch trips and backs off
    again; each approach gives up after ``home_max_travel`` steps.
    """

    max_steps: int
    home_steps: int
    max_rate: int
    home_fast_rate: int
    home_slow_rate: int
    home_backoff: int
    home_max_travel: int
    flags: JointFlags = _NO_JOINT_FLAGS

    def __post_init__(self) -> None:
        for name, (lo, hi) in (
            ("max_steps", _RANGES["i"]),
            ("home_steps", _RANGES["i"]),
            ("max_rate", _RANGES["H"]),
            ("home_fast_rate", _RANGES["H"]),
            ("home_slow_rate", _RANGES["H"]),
            ("home_backoff", _RANGES["H"]),
            ("home_max_travel", _RANGES["I"]),
            ("flags", _RANGES["B"]),
        ):
            v = int(getattr(self, name))
            if not lo <= v <= hi:
                raise ValueError(f"JointConfig.{name}: {v} not in {lo}..{hi}")
            object.__setattr__(self, name, v)
        object.__setattr__(self, "flags", JointFlags(int(self.flags)))

    def to_bytes(self) -> bytes:
        return _JOINT_STRUCT.pack(
            self.max_steps,
            self.home_steps,
            self.max_rate,
            self.home_fast_rate,
            self.home_slow_rate,
            self.home_backoff,
            self.home_max_travel,
            int(self.flags),
        )

    @classmethod
    def from_bytes(cls, data: bytes) -> JointConfig:
        return cls(*_JOINT_STRUCT.unpack(data))

    @property
    def home_to_max(self) -> bool:
        return bool(self.flags & JointFlags.HOME_TO_MAX)


@dataclass(frozen=True)
class GlobalConfig:
    """The global configuration part (21 bytes; bytes 5..20 are reserved and must be 0).

    ``limit_debounce_ms``: a limit switch changes state after this many consecutive 1 ms
    samples agree (1..50). ``watchdog_ms``: halt with WATCHDOG if the arm is moving and no
    valid frame arrived for this long (0: off). ``probe_rearm_ms``: a probe edge during a
    non-probing move is an alarm only if the probe had been released for at least this long
    (kinematic probes chatter while they reseat after a contact).
    """

    flags: GlobalFlags = _NO_GLOBAL_FLAGS
    limit_debounce_ms: int = 3
    watchdog_ms: int = 0
    probe_rearm_ms: int = 20

    def __post_init__(self) -> None:
        for name, hi in (
            ("flags", 0xFF),
            ("limit_debounce_ms", 0xFF),
            ("watchdog_ms", 0xFFFF),
            ("probe_rearm_ms", 0xFF),
        ):
            v = int(getattr(self, name))
            if not 0 <= v <= hi:
                raise ValueError(f"GlobalConfig.{name}: {v} not in 0..{hi}")
            object.__setattr__(self, name, v)
        object.__setattr__(self, "flags", GlobalFlags(int(self.flags)))

    def to_bytes(self) -> bytes:
        return _GLOBAL_STRUCT.pack(
            int(self.flags), self.limit_debounce_ms, self.watchdog_ms, self.probe_rearm_ms
        )

    @classmethod
    def from_bytes(cls, data: bytes) -> GlobalConfig:
        if len(data) != CONFIG_PART_SIZE or any(data[5:]):
            raise ValueError("global part: need 21 bytes with bytes 5..20 zero")
        return cls(*_GLOBAL_STRUCT.unpack(data))


@dataclass(frozen=True)
class BoardConfig:
    """Everything the board is configured with: six :class:`JointConfig` and a
    :class:`GlobalConfig`. :meth:`hash` is what the board reports as ``config_hash``."""

    joints: tuple[JointConfig, ...]
    global_: GlobalConfig = field(default_factory=GlobalConfig)

    def __post_init__(self) -> None:
        if len(self.joints) != N_JOINTS:
            raise ValueError(f"need {N_JOINTS} joint configurations, got {len(self.joints)}")
        object.__setattr__(self, "joints", tuple(self.joints))

    def parts(self) -> tuple[bytes, ...]:
        """The seven 21-byte parts, in part order (J1..J6, global)."""
        return (*(j.to_bytes() for j in self.joints), self.global_.to_bytes())

    def blob(self) -> bytes:
        """The 147 hashed bytes: the parts concatenated in part order."""
        return b"".join(self.parts())

    def hash(self) -> int:
        """CRC-32 of :meth:`blob`; see :func:`config_hash`."""
        return config_hash(self.blob())

    def messages(self) -> list[Configure]:
        """The seven CONFIG commands that load this configuration into the board."""
        return [Configure(i, p) for i, p in enumerate(self.parts())]

    @classmethod
    def from_parts(cls, parts: Sequence[bytes]) -> BoardConfig:
        if len(parts) != N_CONFIG_PARTS:
            raise ValueError(f"need {N_CONFIG_PARTS} parts")
        return cls(
            tuple(JointConfig.from_bytes(p) for p in parts[:N_JOINTS]),
            GlobalConfig.from_bytes(parts[GLOBAL_PART]),
        )

    @classmethod
    def from_model(
        cls,
        model: Any,
        *,
        rate_margin: float = 1.25,
        home_fast_fraction: float = 0.5,
        home_slow_fraction: float = 0.05,
        home_backoff: int = 500,
        invert_dir: Sequence[bool] = (False,) * N_JOINTS,
        global_: GlobalConfig | None = None,
    ) -> BoardConfig:
        """Derive the board configuration from an :class:`aracmm.config.ArmModel`.

        ``max_steps = steps_over_range``; ``home_steps`` is 0 for ``home = "min"`` and
        ``steps_over_range`` for ``"max"`` (the switch defines the limit, as in ARCS);
        ``max_rate`` is the joint's speed limit in steps/s times ``rate_margin`` (the board's
        check is a safety net above the planner's limit); homing runs at
        ``home_fast_fraction`` and ``home_slow_fraction`` of the speed limit with a
        ``home_backoff``-step back-off (500 steps, as ARCS), and gives up after the range plus
        10 % plus two back-offs.
        """
        joints = []
        for j, inv in zip(model.joints, invert_dir, strict=True):
            nominal = j.max_speed_deg_s * j.steps_per_deg  # steps/s
            fast = max(1, round(nominal * home_fast_fraction))
            slow = max(1, round(nominal * home_slow_fraction))
            flags = JointFlags(0)
            if j.home == "max":
                flags |= JointFlags.HOME_TO_MAX
            if inv:
                flags |= JointFlags.INVERT_DIR
            joints.append(
                JointConfig(
                    max_steps=j.steps_over_range,
                    home_steps=j.steps_over_range if j.home == "max" else 0,
                    max_rate=min(0xFFFF, int(np.ceil(nominal * rate_margin))),
                    home_fast_rate=fast,
                    home_slow_rate=slow,
                    home_backoff=home_backoff,
                    home_max_travel=j.steps_over_range
                    + j.steps_over_range // 10
                    + 2 * home_backoff,
                    flags=flags,
                )
            )
        return cls(tuple(joints), global_ if global_ is not None else GlobalConfig())


def config_hash(config: BoardConfig | bytes) -> int:
    """The configuration hash: CRC-32/ISO-HDLC of the 147-byte blob (parts J1..J6, global)."""
    blob = config.blob() if isinstance(config, BoardConfig) else bytes(config)
    if len(blob) != N_CONFIG_PARTS * CONFIG_PART_SIZE:
        raise ValueError(f"the configuration blob is {N_CONFIG_PARTS * CONFIG_PART_SIZE} bytes")
    return crc32(blob)


def validate_config_part(part: int, data: bytes, max_step_rate: int) -> tuple[Code, int]:
    """The board's check of a CONFIG command: ``(code, detail)``, ``(OK, 0)`` if accepted.

    ``detail`` is the payload offset of the first offending byte (``part`` is payload byte 0,
    the part data starts at offset 1). ``max_step_rate`` is the firmware's limit (steps/s).
    """
    if not 0 <= part < N_CONFIG_PARTS:
        return Code.BAD_ARGUMENT, 0
    if part == GLOBAL_PART:
        flags, debounce, _watchdog, _rearm = _GLOBAL_STRUCT.unpack(data)
        if flags & _GLOBAL_RESERVED:
            return Code.BAD_ARGUMENT, 1
        if not 1 <= debounce <= 50:
            return Code.BAD_ARGUMENT, 2
        for k in range(5, CONFIG_PART_SIZE):
            if data[k]:
                return Code.BAD_ARGUMENT, 1 + k
        return Code.OK, 0
    mx, _home, rate, fast, slow, backoff, travel, flags = _JOINT_STRUCT.unpack(data)
    if mx < 1:
        return Code.BAD_ARGUMENT, 1
    if not 1 <= rate <= max_step_rate:
        return Code.BAD_ARGUMENT, 9
    if not 1 <= fast <= rate:
        return Code.BAD_ARGUMENT, 11
    if not 1 <= slow <= fast:
        return Code.BAD_ARGUMENT, 13
    if backoff < 1:
        return Code.BAD_ARGUMENT, 15
    if travel < 1:
        return Code.BAD_ARGUMENT, 17
    if flags & _JOINT_RESERVED:
        return Code.BAD_ARGUMENT, 21
    return Code.OK, 0


def validate_segments(
    records: NDArray[Any],
    planned: ArrayLike,
    max_steps: ArrayLike,
    max_rate: ArrayLike,
) -> tuple[Code, int, NDArray[np.int64]]:
    """The board's per-segment checks of a SEGMENTS command (after the state checks).

    ``records`` a :data:`SEGMENT_DTYPE` array; ``planned (6,)`` the position at the end of the
    queue (steps); ``max_steps``, ``max_rate`` per joint from the configuration. Checks segment
    by segment, in order: reserved flags or zero duration (BAD_ARGUMENT), a joint's rate
    ``|d| * 1e6 > max_rate * duration_us`` (TOO_FAST), an end position outside
    ``0..max_steps`` (SOFT_LIMIT). Returns ``(code, detail, planned_after)`` with
    ``detail = (k << 4) | j`` (segment k of the frame, joint j, j = 15 for a non-joint field).
    """
    pos = np.asarray(planned, dtype=np.int64).copy()
    mx = np.asarray(max_steps, dtype=np.int64)
    rate = np.asarray(max_rate, dtype=np.int64)
    for k, rec in enumerate(records):
        dur = int(rec["duration_us"])
        if int(rec["flags"]) & _SEG_RESERVED or dur == 0:
            return Code.BAD_ARGUMENT, (k << 4) | 0x0F, pos
        d = rec["steps"].astype(np.int64)
        fast = np.abs(d) * 1_000_000 > rate * dur
        if fast.any():
            return Code.TOO_FAST, (k << 4) | int(np.argmax(fast)), pos
        end = pos + d
        out = (end < 0) | (end > mx)
        if out.any():
            return Code.SOFT_LIMIT, (k << 4) | int(np.argmax(out)), pos
        pos = end
    return Code.OK, 0, pos


# --------------------------------------------------------------------------------------------
# sequence numbers and flow control (pure helpers shared by the driver and the simulator)


class SeqClass(IntEnum):
    NEW = 0  #: the expected frame: execute it
    DUPLICATE = 1  #: one of the last DEDUP_WINDOW frames: do not re-execute actions
    AHEAD = 2  #: a frame before it was lost: discard and NAK


def classify_seq(expected: int, seq: int, window: int = DEDUP_WINDOW) -> SeqClass:
    """How the board treats a frame with ``seq`` when it expects ``expected`` (both mod 256)."""
    d = (expected - seq) & 0xFF
    if d == 0:
        return SeqClass.NEW
    if d <= window:
        return SeqClass.DUPLICATE
    return SeqClass.AHEAD


def bytes_in_flight(tx_count: int, rx_count: int) -> int:
    """Bytes sent by the host that the board has not yet taken from its receive buffer.

    ``tx_count``: host's count of bytes written since the HELLO (mod 2**16), STOP bytes
    excluded; ``rx_count``: the latest status block's. A negative difference (the board saw more
    bytes than were sent: line noise) counts as 0.
    """
    d = (tx_count - rx_count) & 0xFFFF
    return d if d < 0x8000 else 0


def wire_bytes(frames: Iterable[bytes]) -> int:
    return sum(len(f) for f in frames)
