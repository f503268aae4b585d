"""Exceptions of the link: one class per board code, plus the link's own failures.

Every board code except OK (docs/protocol.md, "Codes") has a :class:`BoardError` subclass that
carries the code, the detail byte and a plain message; :func:`error_for` builds the right one
from a code. The class tree says what happened to the board:

- :class:`CommandError`: the command was refused and not executed; nothing changed;
- :class:`HaltError`: motion stopped and the queue was flushed; the board is HALTED until
  CLEAR (:class:`AlarmError` for faults, plain :class:`HaltError` for intended stops);
- :class:`FrameError`: a transport problem the board reported in a NAK (normally handled by
  resending, raised only when resending gave up).

The link's own failures are :class:`LinkError` subclasses: :class:`LinkTimeoutError`,
:class:`LinkLostError`, :class:`BoardResetError`, :class:`ProtocolMismatchError`.
"""

from __future__ import annotations

from collections.abc import Sequence

from aracmm.errors import AracmmError
from aracmm.link.protocol import Code, CodeKind, MsgType

# --------------------------------------------------------------------------------------------
# the link's own failures


class LinkError(AracmmError):
    """A problem with the connection to the board (as opposed to a refused command)."""


class LinkTimeoutError(LinkError):
    """The board did not answer in time (after the allowed resends)."""


class LinkLostError(LinkError):
    """The connection is gone: the port closed or the board stopped answering entirely."""


class BoardResetError(LinkError):
    """The board restarted during the session (boot id changed, BOOT event, or NO_SESSION):
    its positions, queue and configuration are lost; reconnect and home again."""


class ProtocolMismatchError(LinkError):
    """The board speaks another protocol version, has another joint count, or sent a message
    that cannot be decoded."""


# --------------------------------------------------------------------------------------------
# board codes

_JOINT_DETAIL = {Code.LIMIT_HIT}
_SEGMENT_DETAIL = {Code.TOO_FAST, Code.SOFT_LIMIT, Code.LIMIT_ACTIVE}
_HOMING_PHASES = {
    1: "moving off the switch",
    2: "fast approach",
    3: "back-off",
    4: "slow approach",
}


def describe_detail(code: Code, detail: int, command: int | None = None) -> str:
    """The detail byte in words, following docs/protocol.md ("Error detail"); "" if none.

    ``command`` is the refused command's type (BAD_ARGUMENT's detail depends on it).
    """
    if code in _JOINT_DETAIL and detail < 6:
        return f"J{detail + 1}"
    if code in _SEGMENT_DETAIL or (code is Code.BAD_ARGUMENT and command == MsgType.SEGMENTS):
        k, j = detail >> 4, detail & 0x0F
        where = "duration or flags" if j == 0x0F else f"J{j + 1}"
        return f"segment {k} of the frame, {where}"
    if code is Code.HOMING_FAILED:
        phase, j = detail >> 4, detail & 0x0F
        return f"J{j + 1}, {_HOMING_PHASES.get(phase, f'phase {phase}')}"
    if code is Code.NOT_HOMED and detail:
        joints = ", ".join(f"J{j + 1}" for j in range(6) if detail & (1 << j))
        return f"not referenced: {joints}"
    if code is Code.UNKNOWN_COMMAND:
        return f"type 0x{detail:02X}"
    if code is Code.BAD_LENGTH:
        return f"payload of {detail} bytes"
    if code is Code.BAD_ARGUMENT:
        return f"payload byte {detail}"
    if code is Code.QUEUE_FULL:
        return f"{detail} slots free"
    if code is Code.PROTOCOL_MISMATCH:
        return f"board speaks version {detail}"
    return ""


class BoardError(AracmmError):
    """An error code reported by the board (or the simulator).

    Attributes: ``code`` (:class:`~aracmm.link.protocol.Code`), ``detail`` (the detail byte),
    ``context`` (what the host was doing, may be empty), ``command`` (type of the refused
    command, if known), ``segment_index`` and ``steps`` (where motion stopped, for halts; None
    otherwise).
    """

    code: Code = Code.INTERNAL

    def __init__(
        self,
        detail: int = 0,
        context: str = "",
        *,
        command: int | None = None,
        segment_index: int | None = None,
        steps: Sequence[int] | None = None,
    ) -> None:
        self.detail = int(detail)
        self.context = context
        self.command = command
        self.segment_index = segment_index
        self.steps = tuple(int(s) for s in steps) if steps is not None else None
        super().__init__(str(self))

    @property
    def plain(self) -> str:
        """The code's plain message."""
        return self.code.message

    def __str__(self) -> str:
        words = describe_detail(self.code, self.detail, self.command)
        msg = f"{self.code.message}" + (f" ({words})" if words else "")
        if self.segment_index is not None:
            msg += f" at segment {self.segment_index}"
        if self.context:
            msg = f"{self.context}: {msg}"
        return f"{msg} [board code 0x{int(self.code):02X} {self.code.name}]"


class FrameError(BoardError, LinkError):
    """A transport problem the board reported (NAK reason)."""


class CommandError(BoardError):
    """The board refused a command; it was not executed and nothing changed."""


class HaltError(BoardError):
    """Motion stopped and the queue was flushed; the board is HALTED until CLEAR."""


class AlarmError(HaltError):
    """A fault stopped motion (HALTED until CLEAR)."""


# link codes
class BadCrcError(FrameError):
    code = Code.BAD_CRC


class BadFrameError(FrameError):
    code = Code.BAD_FRAME


class OutOfOrderError(FrameError):
    code = Code.OUT_OF_ORDER


class RxOverflowError(FrameError):
    code = Code.RX_OVERFLOW


# per-command errors
class UnknownCommandError(CommandError):
    code = Code.UNKNOWN_COMMAND


class BadLengthError(CommandError):
    code = Code.BAD_LENGTH


class BadArgumentError(CommandError):
    code = Code.BAD_ARGUMENT


class NoSessionError(CommandError):
    """The board has not been greeted since it started: it was probably reset."""

    code = Code.NO_SESSION


class ProtocolVersionError(CommandError, ProtocolMismatchError):
    code = Code.PROTOCOL_MISMATCH


class NotConfiguredError(CommandError):
    code = Code.NOT_CONFIGURED


class ConfigMismatchError(CommandError):
    """The board's configuration hash differs from the host's (raised by the board on ENABLE,
    or by the host when it compares the hashes itself)."""

    code = Code.CONFIG_MISMATCH


class MotorsDisabledError(CommandError):
    code = Code.MOTORS_DISABLED


class NotHomedError(CommandError):
    code = Code.NOT_HOMED


class BadStateError(CommandError):
    code = Code.BAD_STATE


class HaltedError(CommandError):
    code = Code.HALTED


class QueueFullError(CommandError):
    """Queue overflow: the segments did not fit the board's queue."""

    code = Code.QUEUE_FULL


class SegmentIndexError(CommandError):
    code = Code.SEGMENT_INDEX


class SoftLimitError(CommandError):
    code = Code.SOFT_LIMIT


class TooFastError(CommandError):
    code = Code.TOO_FAST


class ClearRefusedError(CommandError):
    code = Code.CLEAR_REFUSED


class LimitActiveError(CommandError):
    """A segment moves a joint toward its limit switch while that switch is active."""

    code = Code.LIMIT_ACTIVE


# halts
class StoppedError(HaltError):
    """Motion was stopped by the out-of-band STOP byte."""

    code = Code.STOPPED


class ProbeContactHalt(HaltError):
    """A probe contact halted a move that did not expect one. A probing move reports its
    contact as a result, not as this exception."""

    code = Code.PROBE_CONTACT


class DisabledWhileMovingError(HaltError):
    code = Code.DISABLED_WHILE_MOVING


# alarms
class ProbeError(AlarmError):
    """Base of the three probe alarms."""


class ProbeAlreadyTriggeredError(ProbeError):
    code = Code.PROBE_ALREADY_TRIGGERED


class ProbeNoContactError(ProbeError):
    code = Code.PROBE_NO_CONTACT


class ProbeUnexpectedError(ProbeError):
    code = Code.PROBE_UNEXPECTED


class LimitHitError(AlarmError):
    code = Code.LIMIT_HIT


class EStopError(AlarmError):
    code = Code.ESTOP


class HomingFailedError(AlarmError):
    code = Code.HOMING_FAILED


class QueueUnderrunError(AlarmError):
    code = Code.QUEUE_UNDERRUN


class WatchdogError(AlarmError):
    code = Code.WATCHDOG


class FirmwareInternalError(AlarmError):
    code = Code.INTERNAL


class CrashError(AlarmError):
    """The probe body hit something: the simulator's CRASH (the firmware never sends it)."""

    code = Code.CRASH


#: Code -> exception class, for every code except OK.
ERROR_CLASSES: dict[Code, type[BoardError]] = {
    cls.code: cls
    for cls in (
        BadCrcError,
        BadFrameError,
        OutOfOrderError,
        RxOverflowError,
        UnknownCommandError,
        BadLengthError,
        BadArgumentError,
        NoSessionError,
        ProtocolVersionError,
        NotConfiguredError,
        ConfigMismatchError,
        MotorsDisabledError,
        NotHomedError,
        BadStateError,
        HaltedError,
        QueueFullError,
        SegmentIndexError,
        SoftLimitError,
        TooFastError,
        ClearRefusedError,
        LimitActiveError,
        StoppedError,
        ProbeContactHalt,
        DisabledWhileMovingError,
        ProbeAlreadyTriggeredError,
        ProbeNoContactError,
        ProbeUnexpectedError,
        LimitHitError,
        EStopError,
        HomingFailedError,
        QueueUnderrunError,
        WatchdogError,
        FirmwareInternalError,
        CrashError,
    )
}

#: The base class of each code kind (the class of every code derives from its kind's).
BASE_FOR_KIND: dict[CodeKind, type[BoardError]] = {
    CodeKind.LINK: FrameError,
    CodeKind.COMMAND: CommandError,
    CodeKind.HALT: HaltError,
    CodeKind.ALARM: AlarmError,
}


def error_for(
    code: int,
    detail: int = 0,
    context: str = "",
    *,
    command: int | None = None,
    segment_index: int | None = None,
    steps: Sequence[int] | None = None,
) -> BoardError:
    """The exception for a board code (``code`` must not be OK).

    An undefined code (a newer firmware?) gives a :class:`FirmwareInternalError` whose context
    names the raw value.
    """
    try:
        c = Code(code)
    except ValueError:
        note = f"undefined board code 0x{int(code) & 0xFF:02X}"
        return FirmwareInternalError(
            detail,
            f"{context}: {note}" if context else note,
            command=command,
            segment_index=segment_index,
            steps=steps,
        )
    if c is Code.OK:
        raise ValueError("Code.OK is not an error")
    return ERROR_CLASSES[c](
        detail, context, command=command, segment_index=segment_index, steps=steps
    )


__all__ = [
    "BASE_FOR_KIND",
    "ERROR_CLASSES",
    "AlarmError",
    "BoardError",
    "BoardResetError",
    "CommandError",
    "FrameError",
    "HaltError",
    "LinkError",
    "LinkLostError",
    "LinkTimeoutError",
    "ProtocolMismatchError",
    "describe_detail",
    "error_for",
    *(c.__name__ for c in ERROR_CLASSES.values()),
]
