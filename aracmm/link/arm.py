"""The host driver: one :class:`Arm` per port, speaking docs/protocol.md.

``Arm`` opens any pyserial URL (``/dev/ttyACM0``, ``socket://host:port``, ``spy:///dev/ttyACM0``
for tracing, ``sim://...`` once the simulator's handler is registered with
:func:`aracmm.sim.port.register`, as :func:`aracmm.machine.open_arm` does) or takes an open
pyserial port, waits out the Mega's auto-reset, greets the board, checks (and loads) its joint
configuration, and then runs the commands: :meth:`Arm.enable`, :meth:`Arm.home`,
:meth:`Arm.run` (stream a :class:`~aracmm.motion.SegmentPlan`, keeping the board's queue fed),
:meth:`Arm.probe` (stream a probing plan, return the latched step counts), :meth:`Arm.status`,
:meth:`Arm.position`, :meth:`Arm.stop`, :meth:`Arm.clear`. Every refusal or alarm of the board
is raised as its exception from :mod:`aracmm.link.errors` (code, detail and a plain message);
the link's own failures are :class:`LinkTimeoutError`, :class:`LinkLostError`,
:class:`BoardResetError` and :class:`ProtocolMismatchError`.

The frames themselves (sequence numbers, resends, the frame window and the receive credit,
dispatching what the board sends) are :class:`~aracmm.link.transport.Transport`'s
(:attr:`Arm.transport`). On top of it the driver streams plans: a SEGMENTS frame is sent only
when its segments fit the board's queue (``next - done <= queue_size``), and events the host
missed (a gap in the event counter, or a halt seen in a status block without its event) are
recovered by querying. Nothing received is lost: every probe record and alarm goes to
:attr:`Arm.probe_records` and :attr:`Arm.alarms` as it arrives, before any exception is raised.

The link does no kinematics beyond the joints' step grid (:meth:`Arm.joints_rad`): a probe
contact is the six latched step counts (:class:`ProbeContact`); turning them into a position
is :func:`aracmm.machine.contact_center`'s business.

DTR and resets: opening a Mega's port asserts DTR, which resets the board; :class:`Arm` waits
for the BOOT event (at most ``boot_wait_s``, 2.5 s) before the HELLO. To reattach to a homed
board without resetting it, switch off HUPCL on the port once (``stty -F /dev/ttyACM0 -hupcl``:
DTR then stays asserted when a process closes the port, so the next open makes no edge) and
pass ``boot_wait_s=0``; compare :attr:`BoardInfo.boot_id` with the previous session's (or check
the HOMED flag) to know whether the board was reset in between. Ports that cannot reset the
board (``sim://``, which sends BOOT at once, ``socket://``, pseudo-terminals) skip the wait.
"""

from __future__ import annotations

import os
import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import serial
from numpy.typing import NDArray

from aracmm import kinematics as K
from aracmm.config import ArmModel, load_model
from aracmm.errors import AracmmError, PlanError
from aracmm.link import errors as E
from aracmm.link import protocol as P
from aracmm.link.protocol import Code, SegFlags, State, StatusFlags
from aracmm.link.transport import (
    BAUDRATE,
    REPLY_TIMEOUT_S,
    Halt,
    LinkStats,
    Pending,
    RawMessage,
    Transport,
)

F64 = NDArray[np.float64]
I64 = NDArray[np.int64]

BOOT_WAIT_S = 2.5
#: STOP bytes per stop (the board ignores a STOP while one is in progress or HALTED)
STOP_REPEAT = 3
#: with no board frame for this long while waiting for motion, ask for the status
POLL_S = 0.25
_READ_TIMEOUT_S = 0.01


class PortOpenError(E.LinkError):
    """The port could not be opened (no such device, permission, bad URL)."""


class PositionMismatchError(E.LinkError):
    """After a plan, the board's position is not the plan's end (an undetected corruption?)."""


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
    """A probe contact as the board latched it: ``steps``, the six step counters at the
    trigger (J1..J6); ``segment_index``, the board's segment index at the latch; ``count``, the
    board's probe record number. :func:`aracmm.machine.contact_center` turns the counts into
    the ball centre."""

    steps: tuple[int, ...]
    segment_index: int
    count: int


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

        with Arm("/dev/ttyACM0") as arm:  # or an open pyserial port, or a pyserial URL
            arm.enable()
            arm.home()
            arm.run(plan)

    ``port``: a URL or device path (default ``$ARACMM_PORT``, else ``sim://``, the simulator,
    which pyserial knows once :func:`aracmm.sim.port.register` has run, as
    :func:`aracmm.machine.open_arm` does), or an already open pyserial(-like) port. ``model``:
    the arm model (default: :func:`aracmm.config.load_model`). ``configure``: load the host's
    configuration when the board's hash differs (False: raise :class:`ConfigMismatchError`
    instead; None: only compare, see :attr:`config_matches`); ``allow_disable``: the board may
    be disabled to configure it.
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
        self.validate = validate
        self.info: BoardInfo | None = None
        self.config_matches = False
        self._url = port if isinstance(port, str) else None
        if port is None:
            env = os.environ.get("ARACMM_PORT")
            if env is not None and not env.strip():
                raise PortOpenError("$ARACMM_PORT is empty: set it to a port, or unset it")
            self._url = env or "sim://"
        elif isinstance(port, str) and not port.strip():
            raise PortOpenError("the port is empty: give a device, a pyserial URL or sim://")
        #: the frames to and from the board (sequence numbers, resends, window, dispatch)
        self.transport = Transport(
            None if isinstance(port, str | None) else port,
            reply_timeout_s=reply_timeout_s,
            watchdog_ms=self.config.global_.watchdog_ms,
        )
        self._per_frame = 1
        self._queue_size = 1
        self._next_index = 0
        self._boot_id: int | None = expected_boot_id
        if connect:
            self.open()
            try:
                self.connect()
            except BaseException:
                self.close()
                raise

    # ------------------------------------------------------------------ what the link saw

    @property
    def stats(self) -> LinkStats:
        return self.transport.stats

    @property
    def probe_records(self) -> list[P.ProbeEvent | P.ProbeReply]:
        """Every probe record received (events and queried records), in order."""
        return self.transport.probe_records

    @property
    def alarms(self) -> list[P.AlarmEvent]:
        """Every ALARM event received, in order."""
        return self.transport.alarms

    @property
    def events(self) -> deque[P.Message]:
        """The last 1000 board events."""
        return self.transport.events

    @property
    def status_block(self) -> P.Status:
        """The status block of the latest board frame."""
        return self.transport.status_block

    # ------------------------------------------------------------------ opening

    @property
    def port(self) -> serial.SerialBase:
        return self.transport.port

    def open(self) -> None:
        """Open the port (a URL or device path; ``sim://`` is the simulator)."""
        port = self.transport.serial_port
        if port is not None:
            if not port.is_open:
                port.open()
            port.timeout = _READ_TIMEOUT_S
            return
        url = self._url or "sim://"
        try:
            self.transport.attach(
                serial.serial_for_url(url, baudrate=BAUDRATE, timeout=_READ_TIMEOUT_S)
            )
        except AracmmError:
            raise
        except (serial.SerialException, OSError, ValueError) as exc:
            hint = ""
            if url.lower().startswith("sim:") and "not known" in str(exc):
                hint = " (register the simulator first: aracmm.sim.port.register())"
            raise PortOpenError(f"cannot open port {url!r}: {exc}{hint}") from None

    def close(self) -> None:
        """Close the port (the motors stay as they are: J2 and J3 would fall if disabled)."""
        port = self.transport.serial_port
        if port is not None:
            try:
                port.close()
            except (serial.SerialException, OSError):  # pragma: no cover
                pass

    def __enter__(self) -> Arm:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------ frames

    def transact(self, msg: P.Message, context: str = "") -> P.Message:
        """Send one command and wait for its reply; an ACK with an error code raises it."""
        reply = self.transport.wait_reply(self.transport.send(msg))
        if isinstance(reply, P.Ack) and reply.code is not Code.OK:
            raise self._error(reply.code, reply.detail, context, msg)
        return reply

    def _error(self, code: Code, detail: int, context: str, msg: P.Message | None) -> BaseException:
        if code is Code.NO_SESSION and self.transport.session:
            return E.BoardResetError("the board answered NO_SESSION: it was reset")
        return E.error_for(
            code, detail, context, command=int(msg.TYPE) if msg is not None else None
        )

    def send_raw(self, msg_type: int, payload: bytes = b"", *, check: bool = False) -> P.Message:
        """Send an arbitrary frame (tests: unknown types, wrong lengths) and return the reply;
        with ``check`` an ACK with an error code raises it."""
        msg = RawMessage(msg_type, payload)
        reply = self.transport.wait_reply(self.transport.send(msg))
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
                self.transport.serial_port, self._url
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
        self.transport.boot_seen = False
        while True:
            self.transport.pump()
            if self.transport.boot_seen:
                return True
            if time.monotonic() >= deadline:
                # the sim sends BOOT at once: give it one more read
                return self.transport.boot_seen

    def _hello(self, version: int = P.PROTOCOL_VERSION) -> P.HelloReply:
        reply = self.transport.exchange_hello(version)
        if isinstance(reply, P.Ack):
            raise E.ProtocolMismatchError(
                f"the board refused HELLO: {E.error_for(reply.code, reply.detail)}"
            )
        assert isinstance(reply, P.HelloReply)
        r = reply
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
        self._per_frame = r.max_segments_per_frame
        self._queue_size = r.queue_size
        self._next_index = r.next_index
        self.transport.start_session(r)
        if self._boot_id is not None and r.boot_id != self._boot_id:
            self.transport.session = False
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
        """Send the out-of-band STOP byte (:data:`STOP_REPEAT` times: a byte lost on the line
        cannot be resent, repeats are ignored by the board): motion stops (decelerating while
        segments run, docs/protocol.md 11.1). With ``wait``, wait until the board reports
        HALTED."""
        for _ in range(STOP_REPEAT):
            self.transport.send_stop()
        if wait:
            deadline = time.monotonic() + 2.0
            while time.monotonic() < deadline:
                self.transport.pump()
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
        n_halts = len(self.transport.halts)
        homed = self.transport.homed
        self.transact(P.Home.sequence(*stages), "home")
        deadline = time.monotonic() + timeout_s
        self.transport.last_rx = self.transport.now()
        while True:
            self.transport.service()
            if len(self.transport.halts) > n_halts:
                h = self.transport.halts[n_halts]
                raise E.error_for(h.code, h.detail, "homing", segment_index=None, steps=h.steps)
            if self.transport.homed > homed:
                return self.position()
            if self.transport.quiet_s() > POLL_S:
                st = self.transact(P.QueryStatus())
                assert isinstance(st, P.StatusReply)
                if st.status.state is State.HALTED:
                    self.stats.recoveries += 1
                    raise E.error_for(st.status.halt_code, st.halt_detail, "homing")
                if st.status.state is State.IDLE:
                    self.stats.recoveries += 1
                    return self.position()
                self.transport.last_rx = self.transport.now()
            if time.monotonic() > deadline:
                self.stop(wait=False)
                raise E.LinkTimeoutError(f"homing did not finish within {timeout_s:g} s")

    def wait_idle(self, timeout_s: float = 60.0) -> None:
        """Wait until the board is IDLE (queue run out); a halt raises its exception."""
        n_halts = len(self.transport.halts)
        deadline = time.monotonic() + timeout_s
        self.transport.last_rx = self.transport.now()
        while True:
            self.transport.service()
            if len(self.transport.halts) > n_halts:
                h = self.transport.halts[n_halts]
                raise E.error_for(h.code, h.detail, segment_index=h.segment_index, steps=h.steps)
            st = self.status_block
            if st.state is State.IDLE and not self.transport.unanswered:
                return
            if st.state is State.HALTED and not self.transport.unanswered:
                h = self._recover_halt(n_halts)
                raise E.error_for(h.code, h.detail, segment_index=h.segment_index, steps=h.steps)
            if self.transport.quiet_s() > POLL_S and not self.transport.unanswered:
                self.transact(P.QueryStatus())
                self.transport.last_rx = self.transport.now()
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
        return the contact: the step counts the board latched (:class:`ProbeContact`). The
        board is cleared afterwards (``clear``). A probe alarm raises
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
        return ProbeContact(tuple(int(v) for v in halt.steps), halt.segment_index, halt.count)

    def _stream(
        self,
        plan: Any,
        timeout_s: float | None,
        progress: Callable[[int, int], None] | None = None,
    ) -> Halt | None:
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
        n_halts = len(self.transport.halts)
        sent: list[Pending] = []  # frames whose reply has not been checked
        queued_any = False  # some segments of this plan were accepted (they may be running)
        refused = False  # some were refused because the board had halted meanwhile
        i = 0
        self.transport.last_rx = self.transport.now()
        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        start_index = self._next_index
        try:
            while True:
                halted = len(self.transport.halts) > n_halts
                while i < n and not halted:
                    k = min(per, n - i)
                    queued = (self._next_index - self.status_block.done) & 0xFFFF
                    if queued + k > self._queue_size or self.transport.window_full():
                        break
                    msg = P.Segments(self._next_index, raw[i * 15 : (i + k) * 15])
                    sent.append(self.transport.send(msg))
                    self._next_index = (self._next_index + k) & 0xFFFF
                    self.stats.segments_sent += k
                    i += k
                still: list[Pending] = []
                for p in sent:  # only frames not checked yet (at most the window)
                    r = p.reply
                    if r is None:
                        still.append(p)
                        continue
                    if not isinstance(r, P.Ack) or r.code is Code.OK:
                        queued_any = True
                        continue
                    if len(self.transport.halts) > n_halts:
                        refused = True  # refused because of the halt: the halt is the news
                        continue
                    if r.code is Code.HALTED:
                        q = self.transact(P.QueryStatus())
                        assert isinstance(q, P.StatusReply)
                        ours = (q.halt_index - start_index) & 0xFFFF
                        if ours <= (self._next_index - start_index) & 0xFFFF and queued_any:
                            self._drain(sent)  # the frames after the halt were refused too
                            self._next_index = q.next_index
                            return self._recover_halt(n_halts, q)
                        self._drain(sent)
                        self._next_index = q.next_index
                        raise self._error(r.code, r.detail, "running a plan", p.msg)
                    self._abort(sent, queued_any)
                    first = (p.msg.first_index - start_index) & 0xFFFF  # type: ignore[attr-defined]
                    raise self._error(r.code, r.detail, f"plan segments from {first}", p.msg)
                sent = still
                if len(self.transport.halts) > n_halts:
                    self._drain(sent)
                    refused = refused or any(
                        isinstance(p.reply, P.Ack) and p.reply.code is not Code.OK for p in sent
                    )
                    if refused:  # frames sent after the halt were not queued: back in step
                        self._sync_index()
                    return self.transport.halts[n_halts]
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
                self.transport.service()
                if progress is not None:
                    progress(min(n, (self.status_block.done - start_index) & 0xFFFF), n)
                if self.transport.quiet_s() > POLL_S and not self.transport.unanswered:
                    q = self.transact(P.QueryStatus())
                    assert isinstance(q, P.StatusReply)
                    self.transport.last_rx = self.transport.now()
                    if q.status.state is State.HALTED and len(self.transport.halts) == n_halts:
                        return self._recover_halt(n_halts, q)
                if deadline is not None and time.monotonic() > deadline:
                    self.stop(wait=False)
                    raise E.LinkTimeoutError(f"the plan did not finish within {timeout_s:g} s")
        except KeyboardInterrupt:
            self.transport.send_stop()
            raise

    def _sync_index(self) -> None:
        """Take the next segment index from the board (after frames it refused)."""
        st = self.transact(P.QueryStatus())
        assert isinstance(st, P.StatusReply)
        self._next_index = st.next_index

    def _drain(self, sent: list[Pending]) -> None:
        while any(p.reply is None for p in sent):
            self.transport.service()

    def _abort(self, sent: list[Pending], queued_any: bool) -> None:
        """A segment frame was refused mid-plan: stop what already runs (the plan cannot be
        completed; the board is then HALTED), keep the link in step."""
        self._drain(sent)
        if queued_any or any(isinstance(p.reply, P.Ack) and p.reply.code is Code.OK for p in sent):
            self.transport.send_stop()
        self._sync_index()

    def _recover_halt(self, n_halts: int, st: P.StatusReply | None = None) -> Halt:
        """The board is HALTED but its event never arrived: ask for it."""
        if len(self.transport.halts) > n_halts:
            return self.transport.halts[n_halts]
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
            h = Halt(rec.result, 0, rec.segment_index, rec.steps, rec.count, True)
        else:
            pos = self.position()
            h = Halt(code, st.halt_detail, st.halt_index, tuple(int(v) for v in pos), 0, True)
        self.transport.halts.append(h)
        return h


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
