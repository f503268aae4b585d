"""The host driver: one :class:`Arm` per port, speaking docs/protocol.md.

``Arm`` opens any pyserial URL (``/dev/ttyACM0``, ``sim://...``, ``socket://host:port``,
``spy:///dev/ttyACM0`` for tracing) or takes an open pyserial port, waits out the Mega's
auto-reset, greets the board, checks (and loads) its joint configuration, and then runs the
commands: :meth:`Arm.enable`, :meth:`Arm.home`, :meth:`Arm.run` (stream a
:class:`~aracmm.motion.SegmentPlan`, keeping the board's queue fed), :meth:`Arm.probe` (stream a
probing plan, return the contact), :meth:`Arm.status`, :meth:`Arm.position`, :meth:`Arm.stop`,
:meth:`Arm.clear`. Every refusal or alarm of the board is raised as its exception from
:mod:`aracmm.link.errors` (code, detail and a plain message); the link's own failures are
:class:`LinkTimeoutError`, :class:`LinkLostError`, :class:`BoardResetError` and
:class:`ProtocolMismatchError`.

Resending (section 4.5): every frame is kept until its reply arrives; a NAK or a reply timeout
resends every unanswered frame with its original SEQ and bytes; the board's duplicate detection
makes that safe for actions (a resent SEGMENTS frame is never executed twice). Flow control
(section 5): a frame is written only while the bytes in flight fit the board's receive window,
at most ``dedup_window`` frames are unanswered, and a SEGMENTS frame only when its segments fit
the board's queue (``next - done <= queue_size``). Events the host missed (a gap in the event
counter, or a halt seen in a status block without its event) are recovered by querying.

Nothing received is lost: every probe record and alarm goes to :attr:`Arm.probe_records` and
:attr:`Arm.alarms` as it arrives, before any exception is raised.

DTR and resets: opening a Mega's port asserts DTR, which resets the board; :class:`Arm` waits
for the BOOT event (at most ``boot_wait_s``, 2.5 s) before the HELLO. To reattach to a homed
board without resetting it, switch off HUPCL on the port once (``stty -F /dev/ttyACM0 -hupcl``:
DTR then stays asserted when a process closes the port, so the next open makes no edge) and
pass ``boot_wait_s=0``; compare :attr:`BoardInfo.boot_id` with the previous session's (or check
the HOMED flag) to know whether the board was reset in between. Ports that cannot reset the
board (``sim://``, which sends BOOT at once, ``socket://``, pseudo-terminals) skip the wait.
"""

from __future__ import annotations

import math
import os
import time
from collections import OrderedDict, deque
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
import serial
from numpy.typing import NDArray

from aracmm import kinematics as K
from aracmm.config import ArmModel, load_model
from aracmm.errors import AracmmError
from aracmm.link import errors as E
from aracmm.link import protocol as P
from aracmm.link.protocol import Code, MsgType, SegFlags, State, StatusFlags
from aracmm.link.protocol_sim import register

register()

F64 = NDArray[np.float64]
I64 = NDArray[np.int64]

BAUDRATE = 115200
#: bytes/s of the line at 115200 8N1; the reply timeout grows by one byte time per byte in flight
BYTE_TIME_S = 10.0 / BAUDRATE
REPLY_TIMEOUT_S = 0.1
MAX_RESENDS = 5
HELLO_INTERVAL_S = 0.25
HELLO_TRIES = 10
BOOT_WAIT_S = 2.5
#: with no board frame for this long while waiting for motion, ask for the status
POLL_S = 0.25
_READ_TIMEOUT_S = 0.01


class PortOpenError(E.LinkError):
    """The port could not be opened (no such device, permission, bad URL)."""


class PlanError(AracmmError):
    """A plan that does not fit the arm's state (it starts elsewhere, or it is empty)."""


class PositionMismatchError(E.LinkError):
    """After a plan, the board's position is not the plan's end (an undetected corruption?)."""


@dataclass
class LinkStats:
    """Counters of the link as seen by the host (for reports; :meth:`as_dict` for JSON)."""

    frames_sent: int = 0  #: frames written, resends included
    frames_received: int = 0  #: board frames that passed the CRC
    bytes_sent: int = 0
    bytes_received: int = 0
    resends: int = 0  #: frames written again (after a NAK or a timeout)
    timeouts: int = 0  #: reply timeouts
    naks: int = 0  #: NAKs received
    crc_errors: int = 0  #: board frames dropped for their CRC
    frame_errors: int = 0  #: malformed board frames
    late_replies: int = 0  #: replies to frames already answered (after a resend)
    events_missed: int = 0  #: gaps in the board's event counter
    recoveries: int = 0  #: halts or completions learnt by querying (event lost)
    protocol_errors: int = 0  #: board frames that could not be interpreted
    stop_bytes: int = 0
    segments_sent: int = 0
    rtt_count: int = 0  #: round trips measured (frames answered without a resend)
    rtt_sum_ms: float = 0.0
    rtt_min_ms: float = math.inf
    rtt_max_ms: float = 0.0
    #: the board's own counters (from the last STATUS_REPLY)
    board_crc_errors: int = 0
    board_frame_errors: int = 0
    board_rx_overflows: int = 0
    board_duplicates: int = 0

    @property
    def rtt_mean_ms(self) -> float:
        return self.rtt_sum_ms / self.rtt_count if self.rtt_count else math.nan

    def as_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["rtt_mean_ms"] = self.rtt_mean_ms
        if not self.rtt_count:
            d["rtt_min_ms"] = math.nan
        return d


@dataclass(frozen=True)
class BoardInfo:
    """What HELLO_REPLY said about the board."""

    protocol_version: int
    fw_version: tuple[int, ...]
    n_joints: int
    queue_size: int
    max_segments_per_frame: int
    dedup_window: int
    rx_window: int
    boot_id: int
    max_step_rate: int
    config_hash: int
    reset_seen: bool  #: a BOOT event arrived when the port was opened (the board was reset)

    @property
    def firmware(self) -> str:
        return ".".join(str(v) for v in self.fw_version)


@dataclass(frozen=True)
class BoardStatus:
    """The board's state, positions and counters (``aracmm status``)."""

    state: State
    flags: StatusFlags
    queue_free: int
    halt_code: Code
    halt_detail: int
    halt_index: int
    referenced: int
    limits: int
    next_index: int
    done: int
    uptime_ms: int
    config_hash: int
    steps: tuple[int, ...]
    joints_deg: tuple[float, ...]

    @property
    def homed(self) -> bool:
        return bool(self.flags & StatusFlags.HOMED)

    @property
    def halt_message(self) -> str:
        return (
            "" if self.halt_code is Code.OK else str(E.error_for(self.halt_code, self.halt_detail))
        )


@dataclass(frozen=True)
class ProbeContact:
    """A probe contact: the latched step counts and what they mean (nominal FK, mm).

    ``center_mm``: the ball centre at the latch; ``point_mm``: the estimated touched point,
    the centre moved by the tip radius along ``direction`` (the unit approach direction of the
    probing move); ``base_T_tool``: the tool pose; ``segment_index``: the board's segment index;
    ``count``: the board's probe record number.
    """

    steps: tuple[int, ...]
    joints_rad: F64
    base_T_tool: F64
    center_mm: F64
    point_mm: F64
    direction: F64
    segment_index: int
    count: int


@dataclass
class _Pending:
    seq: int
    msg: P.Message
    wire: bytes
    t_first: float = 0.0
    t_sent: float = 0.0
    writes: int = 0
    reply: P.Message | None = None
    written: bool = False
    tx_end: int = 0  #: the host's tx_count just after this frame was (last) written


@dataclass
class _Halt:
    code: Code
    detail: int
    segment_index: int
    steps: tuple[int, ...]
    count: int = 0
    recovered: bool = False


def _is_pty(port: Any, url: str | None = None) -> bool:
    """A pseudo-terminal (the simulator's, simavr's): no DTR, so no reset on open."""
    name = url or getattr(port, "port", None) or getattr(port, "portstr", None) or ""
    name = str(name).removeprefix("spy://").split("?")[0]
    try:
        return os.path.realpath(str(name)).startswith("/dev/pts/")
    except (OSError, ValueError):  # pragma: no cover
        return False


class Arm:
    """The host driver of one board (see the module docstring). Use as a context manager::

        with Arm("sim://") as arm:
            arm.enable()
            arm.home()
            arm.run(plan)

    ``port``: a URL or device path (default ``$ARACMM_PORT``, else ``sim://``), or an open
    pyserial port. ``model``: the arm model (default: :func:`aracmm.config.load_model`).
    ``configure``: load the host's configuration when the board's hash differs (False: raise
    :class:`ConfigMismatchError` instead; None: only compare, see :attr:`config_matches`);
    ``allow_disable``: the board may be disabled to configure it.
    ``boot_wait_s``: how long to wait for BOOT after opening (None: 2.5 s, or 0 for ports that
    cannot reset the board). ``validate``: check every plan against the configuration before
    sending it (tests switch it off to let the board refuse). ``board_config``: the
    configuration to load (default :meth:`BoardConfig.from_model`). ``expected_boot_id``: the
    boot id of a previous session; a different one raises :class:`BoardResetError` (the board
    was reset in between, e.g. by DTR when the port was opened).
    """

    def __init__(
        self,
        port: str | serial.SerialBase | None = None,
        model: ArmModel | None = None,
        *,
        configure: bool | None = True,
        allow_disable: bool = False,
        boot_wait_s: float | None = None,
        reply_timeout_s: float = REPLY_TIMEOUT_S,
        validate: bool = True,
        connect: bool = True,
        board_config: P.BoardConfig | None = None,
        expected_boot_id: int | None = None,
    ) -> None:
        self.model = model if model is not None else load_model()
        self.kin: K.Kinematics = self.model.kinematics
        self.config = board_config or P.BoardConfig.from_model(self.model)
        self.configure_board = configure
        self.allow_disable = allow_disable
        self.boot_wait_s = boot_wait_s
        self.reply_timeout_s = reply_timeout_s
        self.validate = validate
        self.stats = LinkStats()
        self.decoder = P.Decoder()
        self.probe_records: list[P.ProbeEvent | P.ProbeReply] = []
        self.alarms: list[P.AlarmEvent] = []
        self.events: deque[P.Message] = deque(maxlen=1000)
        self.info: BoardInfo | None = None
        self.config_matches = False
        self.status_block = P.Status()
        self._url = port if isinstance(port, str) else None
        self._port: serial.SerialBase | None = None if isinstance(port, str | None) else port
        if port is None:
            self._url = os.environ.get("ARACMM_PORT") or "sim://"
        self._seq = 0
        self._unanswered: OrderedDict[int, _Pending] = OrderedDict()
        self._outbox: deque[_Pending] = deque()
        self._tx_count = 0
        self._window = 1
        self._rx_window = 64
        self._per_frame = 1
        self._queue_size = 1
        self._next_index = 0
        self._session = False
        self._event_seq = 0
        self._boot_seen = False
        self._halts: list[_Halt] = []
        self._homed = 0
        self._fatal: BaseException | None = None
        self._nak_ignore: int | None = None
        self._last_rx = time.monotonic()
        self._silent_timeouts = 0
        self._bad_frames_in_row = 0
        self._uptime = 0
        self._boot_id: int | None = expected_boot_id
        if connect:
            self.open()
            try:
                self.connect()
            except BaseException:
                self.close()
                raise

    # ------------------------------------------------------------------ opening

    @property
    def port(self) -> serial.SerialBase:
        if self._port is None:
            raise E.LinkLostError("the port is not open")
        return self._port

    def open(self) -> None:
        """Open the port (a URL or device path; ``sim://`` is the simulator)."""
        if self._port is not None:
            if not self._port.is_open:
                self._port.open()
            self._port.timeout = _READ_TIMEOUT_S
            return
        url = self._url or "sim://"
        try:
            self._port = serial.serial_for_url(url, baudrate=BAUDRATE, timeout=_READ_TIMEOUT_S)
        except AracmmError:
            raise
        except (serial.SerialException, OSError, ValueError) as exc:
            raise PortOpenError(f"cannot open port {url!r}: {exc}") from None

    def close(self) -> None:
        """Close the port (the motors stay as they are: J2 and J3 would fall if disabled)."""
        if self._port is not None:
            try:
                self._port.close()
            except (serial.SerialException, OSError):  # pragma: no cover
                pass

    def __enter__(self) -> Arm:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------ raw I/O

    def _write(self, data: bytes) -> None:
        try:
            self.port.write(data)
        except (serial.SerialException, OSError) as exc:
            raise E.LinkLostError(f"cannot write to the port: {exc}") from None
        self.stats.bytes_sent += len(data)

    def _read(self) -> bytes:
        port = self.port
        try:
            n = port.in_waiting
            data = port.read(n if n > 0 else 1)
            if data:
                more = port.in_waiting
                if more:
                    data += port.read(more)
        except (serial.SerialException, OSError) as exc:
            raise E.LinkLostError(f"cannot read from the port: {exc}") from None
        return bytes(data)

    def _pump(self, wait: bool = True) -> bool:
        """Read what the board sent (waiting up to one read timeout if ``wait``); dispatch
        every frame; then raise the first fatal condition seen. True if a frame arrived."""
        if not wait and not self.port.in_waiting:
            return False
        data = self._read()
        got = False
        if data:
            self.stats.bytes_received += len(data)
            st = self.decoder.stats
            crc0, fe0 = st.crc_errors, st.frame_errors
            for item in self.decoder.feed(data):
                if isinstance(item, P.Frame):
                    got = True
                    self._dispatch(item)
            self.stats.crc_errors += st.crc_errors - crc0
            self.stats.frame_errors += st.frame_errors - fe0
        if got:
            self._last_rx = time.monotonic()
            self._silent_timeouts = 0
        self._flush()
        if self._fatal is not None:
            exc, self._fatal = self._fatal, None
            raise exc
        return got

    def _fail(self, exc: BaseException) -> None:
        if self._fatal is None:
            self._fatal = exc

    def _dispatch(self, frame: P.Frame) -> None:
        self._dispatch1(frame)
        self._resend_consumed()

    def _resend_consumed(self) -> None:
        """Fast resend: a frame the board has already taken from its receive buffer (its
        ``rx_count`` covers the frame) without answering it was dropped or its reply was lost;
        resend it now rather than after the reply timeout (always safe: a processed frame comes
        back as a duplicate with its remembered result)."""
        rx = self.status_block.rx_count
        late = [
            p
            for p in self._unanswered.values()
            if p.written and ((rx - p.tx_end) & 0xFFFF) < 0x8000 and p.seq != self._hello_seq
        ]
        if not late:
            return
        for p in late:
            p.written = False
            self.stats.resends += 1
        self._outbox.extendleft(reversed(late))

    _hello_seq = -1

    def _dispatch1(self, frame: P.Frame) -> None:
        self.stats.frames_received += 1
        try:
            msg = frame.message()
        except P.DecodeError as exc:
            self.stats.protocol_errors += 1
            self._bad_frames_in_row += 1
            if self._bad_frames_in_row >= 10:
                self._fail(
                    E.ProtocolMismatchError(f"the board sends frames the host cannot read: {exc}")
                )
            return
        if not isinstance(msg, P.BoardMessage):
            self.stats.protocol_errors += 1
            return
        self._bad_frames_in_row = 0
        status: P.Status = msg.status  # type: ignore[attr-defined]
        self.status_block = status
        t = frame.msg_type
        if self._session and not status.flags & StatusFlags.SESSION and t != MsgType.BOOT:
            self._fail(
                E.BoardResetError("the board lost its session: it was reset (no SESSION flag)")
            )
        uptime = getattr(msg, "uptime_ms", None)
        if uptime is not None and self._session:
            if uptime < self._uptime and self._uptime - uptime < 0x80000000:
                self._fail(
                    E.BoardResetError(
                        f"the board's uptime went back ({self._uptime} -> {uptime} ms):"
                        " it was reset"
                    )
                )
            self._uptime = uptime
        if P.is_reply(t):
            p = self._unanswered.get(frame.seq)
            if p is None or not p.written:
                self.stats.late_replies += 1
                return
            if isinstance(msg, P.Ack) and msg.code is Code.NO_SESSION and self._session:
                self._fail(E.BoardResetError("the board answered NO_SESSION: it was reset"))
            p.reply = msg
            del self._unanswered[frame.seq]
            if p.writes == 1:
                rtt = (time.monotonic() - p.t_sent) * 1e3
                s = self.stats
                s.rtt_count += 1
                s.rtt_sum_ms += rtt
                s.rtt_min_ms = min(s.rtt_min_ms, rtt)
                s.rtt_max_ms = max(s.rtt_max_ms, rtt)
            if self._nak_ignore is not None and p.t_sent >= self._resend_t:
                self._nak_ignore = None
            if isinstance(msg, P.StatusReply):
                s = self.stats
                s.board_crc_errors = msg.crc_errors
                s.board_frame_errors = msg.frame_errors
                s.board_rx_overflows = msg.rx_overflows
                s.board_duplicates = msg.duplicates
            return
        # events
        self.events.append(msg)
        if t == MsgType.BOOT:
            assert isinstance(msg, P.Boot)
            self._boot_seen = True
            if self._session:
                self._fail(
                    E.BoardResetError(
                        f"the board restarted (BOOT event, boot id {msg.boot_id}, reset cause"
                        f" {msg.reset_cause}): positions, queue and references are lost"
                    )
                )
            return
        gap = (frame.seq - self._event_seq) & 0xFF
        if gap and gap < 128:
            self.stats.events_missed += gap
        self._event_seq = (frame.seq + 1) & 0xFF
        if isinstance(msg, P.Nak):
            self.stats.naks += 1
            if self._nak_ignore == msg.expected:
                return
            self._resend_all()
            self._nak_ignore = msg.expected
        elif isinstance(msg, P.ProbeEvent):
            self.probe_records.append(msg)
            self._halts.append(_Halt(msg.result, 0, msg.segment_index, msg.steps, msg.count))
        elif isinstance(msg, P.AlarmEvent):
            self.alarms.append(msg)
            self._halts.append(_Halt(msg.code, msg.detail, msg.segment_index, msg.steps))
        elif isinstance(msg, P.HomedEvent):
            self._homed += 1

    # ------------------------------------------------------------------ frames

    _resend_t = 0.0

    def _resend_all(self) -> None:
        self._resend_t = time.monotonic()
        pend = [p for p in self._unanswered.values() if p.written and p not in self._outbox]
        for p in pend:
            p.written = False
            self.stats.resends += 1
        # oldest first, ahead of frames never written
        self._outbox.extendleft(reversed(pend))

    def _credit_ok(self, size: int) -> bool:
        if not any(p.written for p in self._unanswered.values()):
            self._tx_count = self.status_block.rx_count
        inflight = P.bytes_in_flight(self._tx_count, self.status_block.rx_count)
        return inflight + size <= self._rx_window

    def _flush(self) -> None:
        while self._outbox:
            p = self._outbox[0]
            if p.seq not in self._unanswered:  # answered meanwhile
                self._outbox.popleft()
                continue
            if not self._credit_ok(len(p.wire)):
                return
            self._outbox.popleft()
            now = time.monotonic()
            self._last_tx_t = now
            self._write(p.wire)
            self._tx_count = (self._tx_count + len(p.wire)) & 0xFFFF
            p.written = True
            p.tx_end = self._tx_count
            p.writes += 1
            p.t_sent = now
            if p.writes == 1:
                p.t_first = now
            self.stats.frames_sent += 1

    def _window_full(self) -> bool:
        """At most ``dedup_window`` frames unanswered, counted as a span of sequence numbers:
        the board recognises a resent frame as a duplicate only within that distance of the
        next SEQ it expects (section 4.2), so the oldest unanswered frame bounds what may be
        sent."""
        if not self._unanswered:
            return False
        oldest = next(iter(self._unanswered))
        return ((self._seq - oldest) & 0xFF) >= self._window

    def _send(self, msg: P.Message) -> _Pending:
        """Queue ``msg`` as a new frame (waiting for a free window slot); written as soon as
        the receive credit allows."""
        while self._window_full():
            self._service()
        seq = self._seq
        self._seq = (self._seq + 1) & 0xFF
        wire = _encode(msg, seq)
        if len(wire) > self._rx_window:  # pragma: no cover - frames are at most 140 bytes
            raise E.ProtocolMismatchError("frame longer than the board's receive window")
        p = _Pending(seq, msg, wire)
        self._unanswered[seq] = p
        self._outbox.append(p)
        self._flush()
        return p

    def _service(self) -> None:
        """One round: read (briefly waiting), handle reply timeouts, keep the watchdog fed."""
        self._pump()
        self._check_timeouts()
        self._keepalive()

    _last_tx_t = 0.0
    _in_keepalive = False

    def _keepalive(self) -> None:
        """With the board's watchdog on (section 11.5), send a PING when no frame has been
        written for a quarter of ``watchdog_ms`` (wall clock; the simulator's watchdog runs on
        its virtual clock, so there it still fires during long simulated moves)."""
        wd = self.config.global_.watchdog_ms
        if not wd or not self._session or self._in_keepalive or self._window_full():
            return
        if time.monotonic() - self._last_tx_t < wd * 0.25e-3:
            return
        self._in_keepalive = True
        try:
            self._send(P.Ping(0))
        finally:
            self._in_keepalive = False

    def _check_timeouts(self) -> None:
        written = [p for p in self._unanswered.values() if p.written]
        if not written:
            return
        oldest = written[0]
        inflight = P.bytes_in_flight(self._tx_count, self.status_block.rx_count)
        limit = self.reply_timeout_s + BYTE_TIME_S * inflight
        now = time.monotonic()
        if now - oldest.t_sent < limit:
            return
        self.stats.timeouts += 1
        if now - self._last_rx >= limit:
            self._silent_timeouts += 1
        if self._silent_timeouts >= MAX_RESENDS:
            raise E.LinkLostError(
                f"the board stopped answering: {MAX_RESENDS} reply timeouts in a row without any"
                " frame from it (cable unplugged, board powered off or crashed?)"
            )
        if oldest.writes > MAX_RESENDS:
            raise E.LinkTimeoutError(
                f"no reply to {type(oldest.msg).__name__} (SEQ {oldest.seq}) after"
                f" {MAX_RESENDS} resends, although the board is sending other frames"
            )
        self._tx_count = self.status_block.rx_count
        self._nak_ignore = None
        self._resend_all()
        self._flush()

    def _wait_reply(self, p: _Pending, timeout_s: float = 10.0) -> P.Message:
        deadline = time.monotonic() + timeout_s
        while p.reply is None:
            self._service()
            if time.monotonic() > deadline:  # pragma: no cover - timeouts raise first
                raise E.LinkTimeoutError(f"no reply to {type(p.msg).__name__}")
        return p.reply

    def transact(self, msg: P.Message, context: str = "") -> P.Message:
        """Send one command and wait for its reply; an ACK with an error code raises it."""
        reply = self._wait_reply(self._send(msg))
        if isinstance(reply, P.Ack) and reply.code is not Code.OK:
            raise self._error(reply.code, reply.detail, context, msg)
        return reply

    def _error(self, code: Code, detail: int, context: str, msg: P.Message | None) -> BaseException:
        if code is Code.NO_SESSION and self._session:
            return E.BoardResetError("the board answered NO_SESSION: it was reset")
        return E.error_for(
            code, detail, context, command=int(msg.TYPE) if msg is not None else None
        )

    def send_raw(self, msg_type: int, payload: bytes = b"", *, check: bool = False) -> P.Message:
        """Send an arbitrary frame (tests: unknown types, wrong lengths) and return the reply;
        with ``check`` an ACK with an error code raises it."""
        msg = _RawMessage(msg_type, payload)
        reply = self._wait_reply(self._send(msg))
        if check and isinstance(reply, P.Ack) and reply.code is not Code.OK:
            raise E.error_for(reply.code, reply.detail, command=msg_type)
        return reply

    # ------------------------------------------------------------------ handshake

    def connect(self) -> BoardInfo:
        """Wait for BOOT, greet the board, check and load its configuration (section 14)."""
        wait = self.boot_wait_s
        if wait is None:
            url = (self._url or "").lower()
            no_reset = url.startswith(("sim:", "socket:", "loop:")) or _is_pty(
                self._port, self._url
            )
            wait = 0.0 if no_reset else BOOT_WAIT_S
        reset_seen = self._wait_boot(wait)
        reply = self._hello()
        self.info = BoardInfo(
            reply.protocol_version,
            reply.fw_version,
            reply.n_joints,
            reply.queue_size,
            reply.max_segments_per_frame,
            reply.dedup_window,
            reply.rx_window,
            reply.boot_id,
            reply.max_step_rate,
            reply.config_hash,
            reset_seen,
        )
        self._check_config(reply)
        return self.info

    def _wait_boot(self, wait_s: float) -> bool:
        deadline = time.monotonic() + wait_s
        self._boot_seen = False
        while True:
            self._pump()
            if self._boot_seen:
                return True
            if time.monotonic() >= deadline:
                # the sim sends BOOT at once: give it one more read
                return self._boot_seen

    def _hello(self, version: int = P.PROTOCOL_VERSION) -> P.HelloReply:
        seq = self._seq
        self._hello_seq = seq
        wire = P.encode(P.Hello(version), seq)
        for _ in range(HELLO_TRIES):
            self._write(wire)
            self.stats.frames_sent += 1
            p = _Pending(seq, P.Hello(version), wire, written=True, writes=1)
            p.t_sent = time.monotonic()
            self._unanswered[seq] = p
            deadline = time.monotonic() + HELLO_INTERVAL_S
            while p.reply is None and time.monotonic() < deadline:
                self._pump()
            self._unanswered.pop(seq, None)
            if isinstance(p.reply, P.HelloReply):
                r = p.reply
                break
            if isinstance(p.reply, P.Ack):
                raise E.ProtocolMismatchError(
                    f"the board refused HELLO: {E.error_for(p.reply.code, p.reply.detail)}"
                )
            self.stats.resends += 1
            self.stats.timeouts += 1
        else:
            raise E.LinkLostError(
                f"no answer to HELLO after {HELLO_TRIES} tries: is a board with the aracmm"
                " firmware on this port?"
            )
        self._seq = (seq + 1) & 0xFF
        self._hello_seq = -1
        if r.result is not Code.OK:
            raise E.ProtocolVersionError(r.protocol_version, "the board refused the session")
        problems = []
        if r.protocol_version != P.PROTOCOL_VERSION:
            problems.append(f"protocol version {r.protocol_version}")
        if r.n_joints != 6:
            problems.append(f"{r.n_joints} joints")
        if not 1 <= r.max_segments_per_frame <= 4:
            problems.append(f"max_segments_per_frame {r.max_segments_per_frame}")
        if r.dedup_window < 1 or r.queue_size < 1 or r.rx_window < 64:
            problems.append("window, queue or receive window too small")
        if problems:
            raise E.ProtocolMismatchError("unsupported board: " + ", ".join(problems))
        self._window = min(r.dedup_window, P.DEDUP_WINDOW)
        self._rx_window = r.rx_window
        self._per_frame = r.max_segments_per_frame
        self._queue_size = r.queue_size
        self._next_index = r.next_index
        self._tx_count = 0
        self._event_seq = 0
        self._session = True
        self._uptime = r.uptime_ms
        if self._boot_id is not None and r.boot_id != self._boot_id:
            self._session = False
            raise E.BoardResetError(
                f"the board was reset since the last session (boot id {self._boot_id} ->"
                f" {r.boot_id}): positions and references are lost; home again"
            )
        self._boot_id = r.boot_id
        return r

    def _check_config(self, reply: P.HelloReply) -> None:
        want = self.config.hash()
        configured = bool(reply.status.flags & StatusFlags.CONFIGURED)
        self.config_matches = configured and reply.config_hash == want
        if self.config_matches or self.configure_board is None:
            return
        what = (
            f"the board's configuration hash 0x{reply.config_hash:08X} differs from the host's"
            f" 0x{want:08X}"
            if configured
            else "the board has no configuration"
        )
        if not self.configure_board:
            raise E.ConfigMismatchError(0, f"{what}; connect with configuration allowed")
        if reply.status.flags & StatusFlags.ENABLED:
            if not self.allow_disable:
                raise E.ConfigMismatchError(
                    0, f"{what} and its motors are enabled; allow disabling them to reconfigure"
                )
            self.transact(P.Enable(False), "disabling to configure")
        for m in self.config.messages():
            self.transact(m, f"configuration part {m.part}")
        st = self.transact(P.QueryStatus())
        assert isinstance(st, P.StatusReply)
        if st.config_hash != want:
            raise E.ConfigMismatchError(
                0,
                f"after configuring, the board's hash is 0x{st.config_hash:08X}, not 0x{want:08X}",
            )

    # ------------------------------------------------------------------ commands

    def ping(self, token: int = 0) -> float:
        """Round trip time (ms) of one PING."""
        t = time.monotonic()
        self.transact(P.Ping(token & 0xFFFFFFFF))
        return (time.monotonic() - t) * 1e3

    def enable(self) -> None:
        """Switch the motor drivers on (the board checks the configuration hash)."""
        self.transact(P.Enable(True, self.config.hash()), "enable")

    def disable(self) -> None:
        """Switch the drivers off: every joint loses its reference (and J2/J3 may fall)."""
        self.transact(P.Enable(False), "disable")

    def clear(self) -> None:
        """Leave HALTED (after a stop, a probe contact or an alarm)."""
        self.transact(P.Clear(), "clear")

    def stop(self, wait: bool = True) -> None:
        """Send the out-of-band STOP byte: all motion stops at once. With ``wait``, wait until
        the board reports HALTED."""
        self._write(bytes([P.STOP]))
        self.stats.stop_bytes += 1
        if wait:
            deadline = time.monotonic() + 2.0
            while time.monotonic() < deadline:
                self._pump()
                if self.status_block.state is State.HALTED:
                    return
                st = self.transact(P.QueryStatus())
                if st.status.state is State.HALTED:  # type: ignore[attr-defined]
                    return
            raise E.LinkTimeoutError("the board did not confirm the STOP")  # pragma: no cover

    def position(self) -> I64:
        """Absolute step counts J1..J6."""
        r = self.transact(P.QueryPosition())
        assert isinstance(r, P.PositionReply)
        return np.array(r.steps, dtype=np.int64)

    def joints_rad(self) -> F64:
        return K.steps_to_angles(self.kin, self.position()[None])[0]

    def probe_record(self) -> P.ProbeReply:
        r = self.transact(P.QueryProbe())
        assert isinstance(r, P.ProbeReply)
        return r

    def status(self) -> BoardStatus:
        """State, flags, halt, positions and the board's counters."""
        st = self.transact(P.QueryStatus())
        assert isinstance(st, P.StatusReply)
        pos = self.position()
        q = np.degrees(K.steps_to_angles(self.kin, pos[None])[0])
        return BoardStatus(
            st.status.state,
            st.status.flags,
            st.status.queue_free,
            st.status.halt_code,
            st.halt_detail,
            st.halt_index,
            st.referenced,
            st.limits,
            st.next_index,
            st.status.done,
            st.uptime_ms,
            st.config_hash,
            tuple(int(v) for v in pos),
            tuple(float(v) for v in q),
        )

    def set_position(self, steps: Sequence[int], mask: int = 0x3F) -> None:
        """Declare the joints' absolute step counts (they become referenced)."""
        self.transact(P.SetPosition(mask, tuple(int(s) for s in steps)), "set position")

    def home(self, stages: Sequence[int] = (0x3F,), timeout_s: float = 300.0) -> I64:
        """Home the joints against their switches, stage by stage (joint masks); returns the
        positions afterwards. Raises :class:`HomingFailedError` (or the halt) on failure."""
        n_halts = len(self._halts)
        homed = self._homed
        self.transact(P.Home.sequence(*stages), "home")
        deadline = time.monotonic() + timeout_s
        self._last_rx = time.monotonic()
        while True:
            self._service()
            if len(self._halts) > n_halts:
                h = self._halts[n_halts]
                raise E.error_for(h.code, h.detail, "homing", segment_index=None, steps=h.steps)
            if self._homed > homed:
                return self.position()
            if time.monotonic() - self._last_rx > POLL_S:
                st = self.transact(P.QueryStatus())
                assert isinstance(st, P.StatusReply)
                if st.status.state is State.HALTED:
                    self.stats.recoveries += 1
                    raise E.error_for(st.status.halt_code, st.halt_detail, "homing")
                if st.status.state is State.IDLE:
                    self.stats.recoveries += 1
                    return self.position()
                self._last_rx = time.monotonic()
            if time.monotonic() > deadline:
                self.stop(wait=False)
                raise E.LinkTimeoutError(f"homing did not finish within {timeout_s:g} s")

    def wait_idle(self, timeout_s: float = 60.0) -> None:
        """Wait until the board is IDLE (queue run out); a halt raises its exception."""
        n_halts = len(self._halts)
        deadline = time.monotonic() + timeout_s
        self._last_rx = time.monotonic()
        while True:
            self._service()
            if len(self._halts) > n_halts:
                h = self._halts[n_halts]
                raise E.error_for(h.code, h.detail, segment_index=h.segment_index, steps=h.steps)
            st = self.status_block
            if st.state is State.IDLE and not self._unanswered:
                return
            if st.state is State.HALTED and not self._unanswered:
                h = self._recover_halt(n_halts)
                raise E.error_for(h.code, h.detail, segment_index=h.segment_index, steps=h.steps)
            if time.monotonic() - self._last_rx > POLL_S and not self._unanswered:
                self.transact(P.QueryStatus())
                self._last_rx = time.monotonic()
            if time.monotonic() > deadline:
                raise E.LinkTimeoutError(f"the board did not become idle within {timeout_s:g} s")

    # ------------------------------------------------------------------ motion

    def _records(self, plan: Any) -> NDArray[Any]:
        n = plan.n_segments
        flags = np.asarray(plan.flags, dtype=np.int64) & int(SegFlags.PROBE)
        if n > 1:
            flags[:-1] |= int(SegFlags.CHAIN)
        return P.segment_records(plan.steps, plan.duration_us, flags)

    def _validate(self, plan: Any, rec: NDArray[Any]) -> None:
        mx = np.array([j.max_steps for j in self.config.joints], dtype=np.int64)
        rate = np.array([j.max_rate for j in self.config.joints], dtype=np.int64)
        code, detail, _ = P.validate_segments(rec, plan.start_steps, mx, rate)
        if code is Code.OK:
            return
        # locate the segment (validate_segments counts from 0 in the array)
        k, j = detail >> 4, detail & 0x0F
        pos = np.asarray(plan.start_steps, dtype=np.int64)
        for i in range(len(rec)):
            c, _, pos2 = P.validate_segments(rec[i : i + 1], pos, mx, rate)
            if c is not Code.OK:
                k = i
                break
            pos = pos2
        per = max(1, self._per_frame)
        raise E.error_for(
            code,
            ((k % per) << 4) | j,
            f"plan segment {k}, refused before sending",
        )

    def run(
        self,
        plan: Any,
        *,
        timeout_s: float | None = None,
        progress: Callable[[int, int], None] | None = None,
    ) -> I64:
        """Stream a :class:`~aracmm.motion.SegmentPlan` and wait until it has run; returns the
        final step counts (checked against the plan's end). A halt raises its exception (a
        probe contact during a probing plan is :meth:`probe`'s business). ``progress(done,
        total)`` is called as segments complete."""
        halt = self._stream(plan, timeout_s, progress)
        if halt is not None:
            raise E.error_for(
                halt.code,
                halt.detail,
                "running a plan",
                segment_index=halt.segment_index,
                steps=halt.steps,
            )
        pos = self.position()
        if not np.array_equal(pos, plan.end_steps):
            raise PositionMismatchError(
                f"after the plan the board is at {pos.tolist()}, not at the plan's end"
                f" {np.asarray(plan.end_steps).tolist()}"
            )
        return pos

    def probe(
        self, plan: Any, *, clear: bool = True, timeout_s: float | None = None
    ) -> ProbeContact:
        """Stream a probing plan (its PROBE segments, optionally after approach segments) and
        return the contact. The board is cleared afterwards (``clear``). A probe alarm raises
        :class:`ProbeAlreadyTriggeredError`, :class:`ProbeNoContactError` or
        :class:`ProbeUnexpectedError` (the board stays HALTED: call :meth:`clear`)."""
        flags = np.asarray(plan.flags)
        probing = (flags & int(SegFlags.PROBE)) != 0
        if not probing.any():
            raise PlanError("a probing plan needs PROBE segments (plan_line(..., probe=True))")
        halt = self._stream(plan, timeout_s)
        if halt is None:  # pragma: no cover - a probe run always ends in a halt
            raise E.ProbeNoContactError(0, "the probing plan ended without a probe result")
        if halt.code is not Code.PROBE_CONTACT:
            raise E.error_for(
                halt.code,
                halt.detail,
                "probing",
                segment_index=halt.segment_index,
                steps=halt.steps,
            )
        if clear:
            self.clear()
        # approach direction of the probing segments (nominal FK)
        i0 = int(np.argmax(probing))
        steps = np.asarray(plan.steps, dtype=np.int64)
        s0 = np.asarray(plan.start_steps, dtype=np.int64) + steps[:i0].sum(axis=0)
        s1 = s0 + steps[probing].sum(axis=0)
        ends_q = getattr(plan, "ends_q", None)
        if ends_q is not None and len(ends_q) == plan.n_segments + 1:
            # the planned (unrounded) ends: the direction of the commanded line
            i1 = int(np.nonzero(probing)[0][-1]) + 1
            qs = np.stack([np.asarray(ends_q[i0]), np.asarray(ends_q[i1])])
        else:
            qs = K.steps_to_angles(self.kin, np.stack([s0, s1]))
        ends = K.fk(self.kin, qs)[:, :3, 3]
        d = ends[1] - ends[0]
        direction = d / max(float(np.linalg.norm(d)), 1e-12)
        return self.contact_from_steps(halt.steps, direction, halt.segment_index, halt.count)

    def contact_from_steps(
        self, steps: Sequence[int], direction: F64, segment_index: int = 0, count: int = 0
    ) -> ProbeContact:
        """FK of latched counts: the ball centre and the touched point along ``direction``."""
        q = K.steps_to_angles(self.kin, np.asarray(steps, dtype=np.int64)[None])[0]
        t = K.fk(self.kin, q[None])[0]
        c = t[:3, 3].copy()
        r = self.model.probe.effective_tip_radius_mm
        return ProbeContact(
            tuple(int(s) for s in steps),
            q,
            t,
            c,
            c + r * direction,
            direction,
            segment_index,
            count,
        )

    def _stream(
        self,
        plan: Any,
        timeout_s: float | None,
        progress: Callable[[int, int], None] | None = None,
    ) -> _Halt | None:
        n = plan.n_segments
        if n == 0:
            return None
        rec = self._records(plan)
        if self.validate:
            self._validate(plan, rec)
        pos = self.position()
        if not np.array_equal(pos, plan.start_steps):
            raise PlanError(
                f"the plan starts at steps {np.asarray(plan.start_steps).tolist()} but the arm is"
                f" at {pos.tolist()}"
            )
        per = self._per_frame
        raw = rec.tobytes()
        n_halts = len(self._halts)
        sent: list[_Pending] = []  # frames whose reply has not been checked
        queued_any = False  # some segments of this plan were accepted (they may be running)
        i = 0
        self._last_rx = time.monotonic()
        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        start_index = self._next_index
        try:
            while True:
                halted = len(self._halts) > n_halts
                while i < n and not halted:
                    k = min(per, n - i)
                    queued = (self._next_index - self.status_block.done) & 0xFFFF
                    if queued + k > self._queue_size or self._window_full():
                        break
                    msg = P.Segments(self._next_index, raw[i * 15 : (i + k) * 15])
                    sent.append(self._send(msg))
                    self._next_index = (self._next_index + k) & 0xFFFF
                    self.stats.segments_sent += k
                    i += k
                still: list[_Pending] = []
                for p in sent:  # only frames not checked yet (at most the window)
                    r = p.reply
                    if r is None:
                        still.append(p)
                        continue
                    if not isinstance(r, P.Ack) or r.code is Code.OK:
                        queued_any = True
                        continue
                    if len(self._halts) > n_halts:
                        continue  # refused because of the halt: the halt is the news
                    if r.code is Code.HALTED:
                        q = self.transact(P.QueryStatus())
                        assert isinstance(q, P.StatusReply)
                        ours = (q.halt_index - start_index) & 0xFFFF
                        if ours <= (self._next_index - start_index) & 0xFFFF and queued_any:
                            return self._recover_halt(n_halts, q)
                        self._drain(sent)
                        self._next_index = q.next_index
                        raise self._error(r.code, r.detail, "running a plan", p.msg)
                    self._abort(sent, queued_any)
                    first = (p.msg.first_index - start_index) & 0xFFFF  # type: ignore[attr-defined]
                    raise self._error(r.code, r.detail, f"plan segments from {first}", p.msg)
                sent = still
                if len(self._halts) > n_halts:
                    self._drain(sent)
                    return self._halts[n_halts]
                st = self.status_block
                if (
                    i == n
                    and not sent
                    and ((self._next_index - st.done) & 0xFFFF) == 0
                    and st.state is not State.RUNNING
                ):
                    if st.state is State.HALTED:
                        return self._recover_halt(n_halts)
                    return None
                self._service()
                if progress is not None:
                    progress(min(n, (self.status_block.done - start_index) & 0xFFFF), n)
                if time.monotonic() - self._last_rx > POLL_S and not self._unanswered:
                    q = self.transact(P.QueryStatus())
                    assert isinstance(q, P.StatusReply)
                    self._last_rx = time.monotonic()
                    if q.status.state is State.HALTED and len(self._halts) == n_halts:
                        return self._recover_halt(n_halts, q)
                if deadline is not None and time.monotonic() > deadline:
                    self.stop(wait=False)
                    raise E.LinkTimeoutError(f"the plan did not finish within {timeout_s:g} s")
        except KeyboardInterrupt:
            self._write(bytes([P.STOP]))
            self.stats.stop_bytes += 1
            raise

    def _drain(self, sent: list[_Pending]) -> None:
        while any(p.reply is None for p in sent):
            self._service()

    def _abort(self, sent: list[_Pending], queued_any: bool) -> None:
        """A segment frame was refused mid-plan: stop what already runs (the plan cannot be
        completed; the board is then HALTED), keep the link in step."""
        self._drain(sent)
        if queued_any or any(isinstance(p.reply, P.Ack) and p.reply.code is Code.OK for p in sent):
            self._write(bytes([P.STOP]))
            self.stats.stop_bytes += 1
        st = self.transact(P.QueryStatus())
        assert isinstance(st, P.StatusReply)
        self._next_index = st.next_index

    def _recover_halt(self, n_halts: int, st: P.StatusReply | None = None) -> _Halt:
        """The board is HALTED but its event never arrived: ask for it."""
        if len(self._halts) > n_halts:
            return self._halts[n_halts]
        if st is None:
            r = self.transact(P.QueryStatus())
            assert isinstance(r, P.StatusReply)
            st = r
        self.stats.recoveries += 1
        code = st.status.halt_code
        if code in (
            Code.PROBE_CONTACT,
            Code.PROBE_ALREADY_TRIGGERED,
            Code.PROBE_NO_CONTACT,
            Code.PROBE_UNEXPECTED,
        ):
            rec = self.probe_record()
            self.probe_records.append(rec)
            h = _Halt(rec.result, 0, rec.segment_index, rec.steps, rec.count, True)
        else:
            pos = self.position()
            h = _Halt(code, st.halt_detail, st.halt_index, tuple(int(v) for v in pos), 0, True)
        self._halts.append(h)
        return h


@dataclass(frozen=True)
class _RawMessage(P.Message):
    """A frame with any type and payload (for tests of the board's refusals)."""

    raw_type: int = 0
    raw_payload: bytes = b""
    TYPE = MsgType.PING  # placeholder: encode uses raw_type via P.encode_frame below

    def payload(self) -> bytes:
        return self.raw_payload


def _encode(msg: P.Message, seq: int) -> bytes:
    if isinstance(msg, _RawMessage):
        return P.encode_frame(seq, msg.raw_type, msg.raw_payload)
    return P.encode(msg, seq)


__all__ = [
    "Arm",
    "BoardInfo",
    "BoardStatus",
    "LinkStats",
    "PlanError",
    "PortOpenError",
    "PositionMismatchError",
    "ProbeContact",
]
