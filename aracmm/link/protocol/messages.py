"""The messages of the link protocol: their types, their payload layouts and the status block.

Messages are frozen dataclasses; host-to-board commands (:class:`Command`) have types
``0x01..0x3F``, board replies (:class:`Reply`) ``0x80..0xBF`` and board events (:class:`Event`)
``0xC0..0xFF``. Every board message starts with the 8-byte :class:`Status` block that carries
the flow control (free queue slots, consumed receive bytes, segments done). All multi-byte
fields are little-endian.

Two commands live next to what they carry: SEGMENTS (:class:`~aracmm.link.protocol.segments.
Segments`) and CONFIG (:class:`~aracmm.link.protocol.board_config.Configure`);
:mod:`~aracmm.link.protocol.registry` maps every type byte to its class.

Units: durations in microseconds (``_us``), times in milliseconds (``_ms``), rates in steps per
second (``_rate``), positions and distances in motor steps.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from enum import IntEnum, IntFlag
from typing import Any, ClassVar

from aracmm.link.protocol.codes import Code
from aracmm.link.protocol.wire import INT_RANGES, N_JOINTS, PROTOCOL_VERSION, encode_frame

# --------------------------------------------------------------------------------------------
# message types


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


_NO_STATUS_FLAGS = StatusFlags(0)


# --------------------------------------------------------------------------------------------
# the message base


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


def parse_field_spec(spec: str) -> tuple[int, str]:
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
            count, kind = parse_field_spec(code)
            if kind == "s":
                if not isinstance(value, bytes | bytearray) or len(value) != count:
                    raise ValueError(f"{type(self).__name__}.{name}: need {count} bytes")
                object.__setattr__(self, name, bytes(value))
                continue
            lo, hi = INT_RANGES[kind]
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
            count, kind = parse_field_spec(code)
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
        """Fixed payload size in bytes (:class:`~aracmm.link.protocol.segments.Segments` overrides
        this: it is variable)."""
        return cls._STRUCT.size + (STATUS_SIZE if cls._HAS_STATUS else 0)


def bool01(v: int) -> bool:
    """The converter of a boolean byte: 0 or 1, anything else is a ValueError."""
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
class Enable(Command):
    """Enable (``on``) or disable the motor drivers. Enabling requires ``config_hash`` to equal
    the board's configuration hash; disabling ignores it (send 0)."""

    TYPE = MsgType.ENABLE
    _FIELDS = (("on", "B", bool01), ("config_hash", "I"))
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


def encode(msg: Message, seq: int) -> bytes:
    """The wire bytes of ``msg`` with sequence number ``seq`` (0..255)."""
    return encode_frame(seq, msg.TYPE, msg.payload())
