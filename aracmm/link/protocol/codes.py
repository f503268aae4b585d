"""The numbered result, error and alarm codes of the link protocol, and what each means.

:class:`Code` is the one-byte code of ACKs, NAKs, halts and alarms (docs/protocol.md, section
12); :class:`CodeKind` says what a code does to the board's state; :data:`CODE_INFO` gives
each code its kind and the plain one-line message shown to a user.
"""

from __future__ import annotations

from enum import IntEnum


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
    LIMIT_ACTIVE = 0x20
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
    #: the simulator's only: a real arm has no sensor for it (docs/protocol.md, 12.1)
    CRASH = 0x4C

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
        "motion is halted after a stop, probe contact or alarm; clear it first (aracmm clear)",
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
    Code.LIMIT_ACTIVE: (
        CodeKind.COMMAND,
        "a segment would move a joint toward its limit switch, which is active (on the switch"
        " or stuck?); nothing was queued",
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
    Code.CRASH: (
        CodeKind.ALARM,
        "the probe body hit something (simulator only: a real arm has no sensor for this);"
        " motion stopped",
    ),
}
