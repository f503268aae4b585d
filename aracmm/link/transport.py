"""The host's frame transport: sequence numbers, resends, the frame window, incoming frames.

:class:`Transport` sits between a pyserial port and the driver (:class:`~aracmm.link.arm.Arm`).
It numbers and writes command frames, keeps each until its reply arrives, and reads and
dispatches what the board sends: replies are matched to their frame by SEQ; events are recorded
(:attr:`Transport.probe_records`, :attr:`Transport.alarms`, :attr:`Transport.halts`) as they
arrive, before any exception is raised, so nothing received is lost.

Resending (docs/protocol.md, section 4.5): a NAK or a reply timeout resends every unanswered
frame with its original SEQ and bytes; the board's duplicate detection makes that safe for
actions (a resent SEGMENTS frame is never executed twice). A frame the board has taken from its
receive buffer without answering is resent at once (fast resend). Flow control (section 5): a
frame is written only while the bytes in flight fit the board's receive window, and at most
:attr:`Transport.window` frames are unanswered. With the board's watchdog on, a PING keeps it
fed. A board that was reset (BOOT event, lost SESSION flag, uptime going back, NO_SESSION) or
that stops answering raises the link's own errors from :mod:`aracmm.link.errors`.

What the frames mean (the handshake, the commands, streaming plans) is the driver's business.
"""

from __future__ import annotations

import math
import time
from collections import OrderedDict, deque
from dataclasses import asdict, dataclass
from typing import Any

import serial

from aracmm.link import errors as E
from aracmm.link import protocol as P
from aracmm.link.protocol import Code, MsgType, StatusFlags

BAUDRATE = 115200
#: bytes/s of the line at 115200 8N1; the reply timeout grows by one byte time per byte in flight
BYTE_TIME_S = 10.0 / BAUDRATE
REPLY_TIMEOUT_S = 0.1
MAX_RESENDS = 5
HELLO_INTERVAL_S = 0.25
HELLO_TRIES = 10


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


@dataclass
class Pending:
    """A command frame the host has queued or written and whose reply has not been taken."""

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
class Halt:
    """A halt of the board's motion: from a PROBE or ALARM event, or learnt by querying
    (``recovered``). ``count`` is the probe record number (0 for alarms)."""

    code: Code
    detail: int
    segment_index: int
    steps: tuple[int, ...]
    count: int = 0
    recovered: bool = False


@dataclass(frozen=True)
class RawMessage(P.Message):
    """A frame with any type and payload (for tests of the board's refusals)."""

    raw_type: int = 0
    raw_payload: bytes = b""
    TYPE = MsgType.PING  # placeholder: encode_message uses raw_type via P.encode_frame

    def payload(self) -> bytes:
        return self.raw_payload


def encode_message(msg: P.Message, seq: int) -> bytes:
    """The wire bytes of ``msg`` (a :class:`RawMessage` keeps its own type byte)."""
    if isinstance(msg, RawMessage):
        return P.encode_frame(seq, msg.raw_type, msg.raw_payload)
    return P.encode(msg, seq)


class Transport:
    """Frames to and from one board over ``serial_port`` (see the module docstring).

    ``serial_port`` may be attached later (:meth:`attach`); ``watchdog_ms`` is the board's
    configured watchdog (0: off), which the keepalive PINGs follow. The session limits
    (:attr:`window`, :attr:`rx_window`) come from the board's HELLO_REPLY
    (:meth:`start_session`).
    """

    def __init__(
        self,
        serial_port: serial.SerialBase | None = None,
        *,
        reply_timeout_s: float = REPLY_TIMEOUT_S,
        watchdog_ms: int = 0,
    ) -> None:
        self.serial_port = serial_port
        self.reply_timeout_s = reply_timeout_s
        self.watchdog_ms = watchdog_ms
        self.stats = LinkStats()
        self.decoder = P.Decoder()
        self.probe_records: list[P.ProbeEvent | P.ProbeReply] = []
        self.alarms: list[P.AlarmEvent] = []
        self.events: deque[P.Message] = deque(maxlen=1000)
        self.halts: list[Halt] = []  #: every halt seen, in order
        self.homed = 0  #: HOMED events received
        self.status_block = P.Status()  #: the latest status block
        self.session = False  #: a HELLO was answered (the board's SESSION is expected)
        self.boot_seen = False  #: a BOOT event arrived
        self.window = 1  #: frames that may be unanswered
        self.rx_window = 64  #: bytes that may be in flight
        #: when the last board frame arrived (the driver restarts it when it starts waiting)
        self.last_rx = self.now()
        self._seq = 0
        self._unanswered: OrderedDict[int, Pending] = OrderedDict()
        self._outbox: deque[Pending] = deque()
        self._tx_count = 0
        self._event_seq = 0
        self._fatal: BaseException | None = None
        self._nak_ignore: int | None = None
        self._silent_timeouts = 0
        self._bad_frames_in_row = 0
        self._uptime = 0
        self._hello_seq = -1
        self._resend_t = 0.0
        self._last_tx_t = 0.0
        self._in_keepalive = False

    # ------------------------------------------------------------------ the port

    @property
    def port(self) -> serial.SerialBase:
        if self.serial_port is None:
            raise E.LinkLostError("the port is not open")
        return self.serial_port

    def attach(self, serial_port: serial.SerialBase) -> None:
        self.serial_port = serial_port

    @property
    def unanswered(self) -> int:
        """Frames written or queued whose reply has not arrived."""
        return len(self._unanswered)

    # ------------------------------------------------------------------ raw I/O

    def write(self, data: bytes) -> None:
        """Write raw bytes (counted in :attr:`stats`)."""
        try:
            self.port.write(data)
        except (serial.SerialException, OSError) as exc:
            raise E.LinkLostError(f"cannot write to the port: {exc}") from None
        self.stats.bytes_sent += len(data)

    def send_stop(self) -> None:
        """The out-of-band STOP byte."""
        self.write(bytes([P.STOP]))
        self.stats.stop_bytes += 1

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

    def pump(self, wait: bool = True) -> bool:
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
            self.last_rx = self.now()
            self._silent_timeouts = 0
        self._flush()
        if self._fatal is not None:
            exc, self._fatal = self._fatal, None
            raise exc
        return got

    def _fail(self, exc: BaseException) -> None:
        if self._fatal is None:
            self._fatal = exc

    # ------------------------------------------------------------------ incoming frames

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

    def _dispatch1(self, frame: P.Frame) -> None:
        self.stats.frames_received += 1
        try:
            msg = P.decode_message(frame)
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
        if self.session and not status.flags & StatusFlags.SESSION and t != MsgType.BOOT:
            self._fail(
                E.BoardResetError("the board lost its session: it was reset (no SESSION flag)")
            )
        uptime = getattr(msg, "uptime_ms", None)
        if uptime is not None and self.session:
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
            if isinstance(msg, P.Ack) and msg.code is Code.NO_SESSION and self.session:
                self._fail(E.BoardResetError("the board answered NO_SESSION: it was reset"))
            p.reply = msg
            del self._unanswered[frame.seq]
            if p.writes == 1:
                rtt = (self.now() - p.t_sent) * 1e3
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
            self.boot_seen = True
            if self.session:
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
            self.halts.append(Halt(msg.result, 0, msg.segment_index, msg.steps, msg.count))
        elif isinstance(msg, P.AlarmEvent):
            self.alarms.append(msg)
            self.halts.append(Halt(msg.code, msg.detail, msg.segment_index, msg.steps))
        elif isinstance(msg, P.HomedEvent):
            self.homed += 1

    # ------------------------------------------------------------------ outgoing frames

    def _resend_all(self) -> None:
        self._resend_t = self.now()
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
        return inflight + size <= self.rx_window

    def _flush(self) -> None:
        while self._outbox:
            p = self._outbox[0]
            if p.seq not in self._unanswered:  # answered meanwhile
                self._outbox.popleft()
                continue
            if not self._credit_ok(len(p.wire)):
                return
            # the frame counts as written before its bytes go out: an interrupt (Ctrl-C) in the
            # write then leaves a frame the reply timeout resends, never one that is neither
            # queued nor written and holds the window shut for good
            now = self.now()
            self._last_tx_t = now
            self._tx_count = (self._tx_count + len(p.wire)) & 0xFFFF
            p.written = True
            p.tx_end = self._tx_count
            p.writes += 1
            p.t_sent = now
            if p.writes == 1:
                p.t_first = now
            self.stats.frames_sent += 1
            self._outbox.popleft()
            self.write(p.wire)

    def window_full(self) -> bool:
        """At most :attr:`window` frames unanswered, counted as a span of sequence numbers:
        the board recognises a resent frame as a duplicate only within that distance of the
        next SEQ it expects (section 4.2), so the oldest unanswered frame bounds what may be
        sent."""
        if not self._unanswered:
            return False
        oldest = next(iter(self._unanswered))
        return ((self._seq - oldest) & 0xFF) >= self.window

    def send(self, msg: P.Message) -> Pending:
        """Queue ``msg`` as a new frame (waiting for a free window slot); written as soon as
        the receive credit allows."""
        while self.window_full():
            self.service()
        seq = self._seq
        self._seq = (self._seq + 1) & 0xFF
        wire = encode_message(msg, seq)
        if len(wire) > self.rx_window:  # pragma: no cover - frames are at most 140 bytes
            raise E.ProtocolMismatchError("frame longer than the board's receive window")
        p = Pending(seq, msg, wire)
        self._unanswered[seq] = p
        self._outbox.append(p)
        self._flush()
        return p

    def service(self) -> None:
        """One round: read (briefly waiting), handle reply timeouts, keep the watchdog fed."""
        self.pump()
        self._check_timeouts()
        self._keepalive()

    def now(self) -> float:
        """Seconds on the clock the board runs on, which the link's timing (reply timeouts,
        the keep-alive, :attr:`last_rx`) follows: the port's ``link_clock`` where it has one
        (the simulator in lockstep), else the wall clock."""
        clock = getattr(self.serial_port, "link_clock", None)
        return float(clock()) if clock is not None else time.monotonic()

    def quiet_s(self) -> float:
        """Seconds (on :meth:`now`'s clock) since :attr:`last_rx`."""
        return self.now() - self.last_rx

    def _keepalive(self) -> None:
        """With the board's watchdog on (section 11.5), send a PING when no frame has been
        written for a quarter of ``watchdog_ms`` on the board's clock (:meth:`now`)."""
        wd = self.watchdog_ms
        if not wd or not self.session or self._in_keepalive or self.window_full():
            return
        if self.now() - self._last_tx_t < wd * 0.25e-3:
            return
        self._in_keepalive = True
        try:
            self.send(P.Ping(0))
        finally:
            self._in_keepalive = False

    def _check_timeouts(self) -> None:
        written = [p for p in self._unanswered.values() if p.written]
        if not written:
            return
        oldest = written[0]
        inflight = P.bytes_in_flight(self._tx_count, self.status_block.rx_count)
        limit = self.reply_timeout_s + BYTE_TIME_S * inflight
        now = self.now()
        if now - oldest.t_sent < limit:
            return
        self.stats.timeouts += 1
        if self.quiet_s() >= limit:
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

    def wait_reply(self, p: Pending, timeout_s: float = 10.0) -> P.Message:
        """Serve the link until ``p``'s reply has arrived; return it."""
        deadline = time.monotonic() + timeout_s
        while p.reply is None:
            self.service()
            if time.monotonic() > deadline:  # pragma: no cover - timeouts raise first
                raise E.LinkTimeoutError(f"no reply to {type(p.msg).__name__}")
        return p.reply

    # ------------------------------------------------------------------ the session

    def exchange_hello(self, version: int) -> P.Message:
        """Write HELLO outside the window (every ``HELLO_INTERVAL_S``, at most ``HELLO_TRIES``
        times) until the board answers; returns the answer: a HELLO_REPLY (the next frame gets
        the following SEQ) or an ACK with the board's refusal. Raises
        :class:`~aracmm.link.errors.LinkLostError` if nothing answers."""
        seq = self._seq
        self._hello_seq = seq
        wire = P.encode(P.Hello(version), seq)
        for _ in range(HELLO_TRIES):
            self.write(wire)
            self.stats.frames_sent += 1
            p = Pending(seq, P.Hello(version), wire, written=True, writes=1)
            p.t_sent = self.now()
            self._unanswered[seq] = p
            deadline = time.monotonic() + HELLO_INTERVAL_S
            while p.reply is None and time.monotonic() < deadline:
                self.pump()
            self._unanswered.pop(seq, None)
            if isinstance(p.reply, P.HelloReply):
                r = p.reply
                break
            if isinstance(p.reply, P.Ack):
                return p.reply
            self.stats.resends += 1
            self.stats.timeouts += 1
        else:
            raise E.LinkLostError(
                f"no answer to HELLO after {HELLO_TRIES} tries: is a board with the aracmm"
                " firmware on this port?"
            )
        self._seq = (seq + 1) & 0xFF
        self._hello_seq = -1
        return r

    def start_session(self, reply: P.HelloReply) -> None:
        """The board accepted the session: take its window limits, restart the byte and event
        counters, and from now on watch for resets."""
        self.window = min(reply.dedup_window, P.DEDUP_WINDOW)
        self.rx_window = reply.rx_window
        self._tx_count = 0
        self._event_seq = 0
        self.session = True
        self._uptime = reply.uptime_ms
