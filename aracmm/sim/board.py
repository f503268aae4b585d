"""The simulated board: the firmware side of the link protocol (docs/protocol.md) in Python.

:class:`SimBoard` is a byte-in, frames-out state machine with a **virtual clock**: it follows the
specification's check orders and detail bytes exactly (sections 4, 7, 8.3, 12.2, 13.3), so that
one conformance suite can run against it and against the real firmware. It has no I/O of its
own; :mod:`aracmm.sim.port` puts it behind pyserial (``sim://``) and
:mod:`aracmm.sim.pty` behind a pseudo-terminal. This module handles the messages (receiving,
sequence numbers, queries, actions, halts); the motion (segment execution, the lookahead, time)
is :class:`~aracmm.sim.execution.SegmentExecution`, which :class:`SimBoard` inherits.

Time. ``now_us`` is simulated time. It advances only through :meth:`SimBoard.advance` (motion
and homing) and :meth:`SimBoard.idle` (wall time passing while nothing moves). The transports
advance the board *in lockstep with the host*: whenever the host waits for bytes and the board
is moving, the board runs until it has something to say (a PROGRESS after a segment, a halt, the
end of homing). So a host that keeps the queue fed never starves it, however slow the host is,
and simulated motion runs much faster than real time (``uptime_ms`` and :attr:`stats` report
simulated time).

Motion. Joints move in whole steps, on the Bresenham schedule of section 8.2
(:func:`~aracmm.link.protocol.bresenham_offsets`). The geometry of every step state of all the
queued segments is computed in one batch (the *lookahead*, vectorised FK of the true arm) when
the board first needs it, and checked against the world:

- PROBE segments: the first contact of a ball of :meth:`TrueArm.trigger_radius` (pre-travel,
  compliance, noise; the full tip radius in the ``ideal`` world) with the world's triangles and
  table, exactly (:meth:`ContactWorld.first_contact`), along the stepped path; the counts of the
  step during which it happens are latched, motion stops there (PROBE_CONTACT); a probe run that
  starts with that ball touching halts with PROBE_ALREADY_TRIGGERED;
- other segments: the first contact of the full-radius ball is PROBE_UNEXPECTED (a collision),
  unless the ball was already touching when the move started (a retract from a contact) - then
  only a new touch after the stylus was free for ``probe_rearm_ms`` counts (section 9.1 rule 4);
- limit switches: a switch sits at each joint's homing end (active at and beyond step 0 for a
  ``min`` switch, ``max_steps`` for a ``max`` one, in the true joint position); its becoming
  active while RUNNING is LIMIT_HIT, ``limit_debounce_ms`` after the step that pressed it; a
  segment toward an active switch is refused (LIMIT_ACTIVE);

After a probe contact, the steps the arm cannot absorb within the probe's overtravel are lost
(:meth:`TrueArm.overshoot_lost_steps`) and stay lost: the board's counters no longer match the
true joints, as on a real open-loop arm.

Homing (section 10) is computed in closed form per joint (distances and rates of the five
phases, :func:`aracmm.sim.homing.plan_homing`), not step by step. ``broken_switches`` /
``stuck_switches`` (joint masks) make a switch never / always read active, to provoke
HOMING_FAILED. ``stuck_probe`` makes the probe input read active all the time (a stuck stylus, an
unwired probe on an active-low input): no edge ever comes, so every search starts
PROBE_ALREADY_TRIGGERED and no collision is ever seen. ``board_config`` starts the board
configured with that configuration (as if an earlier session with another arm model had loaded
it; a reset forgets it, as the firmware does).
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from aracmm import kinematics as K
from aracmm.config import ArmModel
from aracmm.link import protocol as P
from aracmm.link.protocol import Code, MsgType, State, StatusFlags
from aracmm.sim.body import ProbeShape
from aracmm.sim.execution import QueuedSegment, SegmentExecution
from aracmm.sim.homing import HomingPlan, plan_homing
from aracmm.sim.physics import TrueArm
from aracmm.sim.world import World

I64 = NDArray[np.int64]
F64 = NDArray[np.float64]

FW_VERSION = (1, 0, 0)
#: steps/s the simulated firmware sustains per joint (HELLO_REPLY.max_step_rate)
MAX_STEP_RATE = 20000
_PROBE_CODES = (
    Code.PROBE_CONTACT,
    Code.PROBE_ALREADY_TRIGGERED,
    Code.PROBE_NO_CONTACT,
    Code.PROBE_UNEXPECTED,
)


@dataclass
class BoardStats:
    """What the simulated board did (simulated time, work done)."""

    sim_time_us: float = 0.0  #: simulated time since the first boot
    segments_executed: int = 0  #: segments run to their end
    steps_issued: int = 0  #: step pulses, all joints
    states_checked: int = 0  #: step states put through FK and the contact check
    probe_contacts: int = 0
    shaft_contacts: int = 0  #: probe triggers made by the stylus shaft (the ball's are the rest)
    crashes: int = 0  #: CRASH halts: the probe body hit something
    frames_in: int = 0
    frames_out: int = 0
    boots: int = 0


class SimBoard(SegmentExecution):
    """The simulated firmware (see the module docstring).

    ``model``: the arm the board drives (its nominal kinematics; the true arm differs by the
    world's error model). ``world``: what the probe can touch. Feed host bytes with
    :meth:`receive`, take board frames from :attr:`out` (a list of encoded frames, each one
    ``bytes``) or :meth:`take_output`, move time with :meth:`advance` / :meth:`idle`.
    """

    def __init__(
        self,
        model: ArmModel,
        world: World,
        *,
        queue_size: int = 64,
        rx_window: int = 256,
        max_segments_per_frame: int = 4,
        dedup_window: int = P.DEDUP_WINDOW,
        boot_id: int = 1,
        reset_cause: int = 2,
        broken_switches: int = 0,
        stuck_switches: int = 0,
        homing_seed: int | None = None,
        stuck_probe: bool = False,
        board_config: P.BoardConfig | None = None,
        estop: bool = False,
        probe_body: bool = True,
    ) -> None:
        if not 1 <= queue_size <= 255:
            raise ValueError("queue_size must be 1..255")
        if not 64 <= rx_window <= 0xFFFF:
            raise ValueError("rx_window must be 64..65535")
        if not 1 <= max_segments_per_frame <= P.MAX_SEGMENTS_PER_FRAME:
            raise ValueError("max_segments_per_frame must be 1..4")
        self.model = model
        self.kin: K.Kinematics = model.kinematics
        self.world = world
        # the true arm carries the probe as built: a qualification only changes what the host
        # believes (config.Probe.qualified_tool_mm)
        physical = self.kin.with_tool(model.probe.flange_T_tool(physical=True))
        self.true_arm = TrueArm(physical, world.errors, world.seed, homing_seed)
        self.r_tip = float(model.probe.tip_radius_mm)
        self.shape = ProbeShape(world.contact, model.probe)
        #: whether the stylus shaft and the probe body are modelled (``sim://?body=0``: the
        #: ball alone, as before the body was modelled)
        self.probe_body = probe_body
        #: (code, part) of every contact event executed: part "ball", "stylus" or "body" (what
        #: the simulator knows and a real board cannot report)
        self.contact_log: list[tuple[Code, str]] = []
        self.queue_size = queue_size
        self.rx_window = rx_window
        self.max_per_frame = max_segments_per_frame
        self.dedup_window = dedup_window
        self.broken_switches = broken_switches
        self.stuck_switches = stuck_switches
        #: (the state it depends on, the mask) of :meth:`limits_mask`'s last answer
        self._limits_cache: tuple[Any, int] | None = None
        #: ((stuck, broken), stuck mask, not-broken mask) of :meth:`_switch_active`
        self._switch_masks: tuple[tuple[int, int], NDArray[np.bool_], NDArray[np.bool_]] | None = (
            None
        )
        self.stuck_probe = bool(stuck_probe)
        self.max_steps = np.array([j.steps_over_range for j in model.joints], dtype=np.int64)
        self.home_max = np.array([j.home == "max" for j in model.joints])
        self.stats = BoardStats()
        self.out: list[bytes] = []
        self.now_us = 0.0
        self.estop = False  # the E-stop input (tests set it; ``estop``: active from the start)
        # the physical arm starts at rest; the counters start at 0 (unreferenced)
        rest = K.angles_to_steps(self.kin, self.kin.q_rest[None])[0]
        self.pos = np.zeros(6, dtype=np.int64)
        self.offset = -rest  # counters - true motor position
        self._boot(boot_id, reset_cause)
        if board_config is not None:
            self.parts[:] = board_config.parts()
            self.cfg = board_config
            self.config_hash = board_config.hash()
            self.configured = True
        if estop:
            self.set_estop(True)

    # ---------------------------------------------------------------- boot and reset

    def _boot(self, boot_id: int, reset_cause: int) -> None:
        self.boot_id = boot_id & 0xFFFF
        self.reset_cause = reset_cause
        self.boot_us = self.now_us
        self.decoder = P.Decoder()
        self.session = False
        self.expected = 0
        self.results: list[tuple[int, int]] = [(0, 0)] * 16
        self.nak_armed = True
        self.overflow_pending = False
        self.rx_count = 0
        self.event_seq = 0
        self.parts: list[bytes | None] = [None] * P.N_CONFIG_PARTS
        self.configured = False
        self.config_hash = 0
        self.cfg: P.BoardConfig | None = None
        self.enabled = False
        self.state = State.IDLE
        self.halt_code = Code.OK
        self.halt_detail = 0
        self.halt_index = 0
        self.referenced = 0
        # counters restart at 0: the arm did not move, so the offset absorbs it
        self.offset = self.offset - self.pos
        self.pos = np.zeros(6, dtype=np.int64)
        self.planned = self.pos.copy()
        self.next_index = 0
        self.done = 0
        self.queue: deque[QueuedSegment] = deque()
        self.tick = 0  # ticks done in queue[0]
        self.seg_t0 = self.now_us  # start time of queue[0]
        self.progress_pending = False
        self.last_tx_us = -1e18
        self.probe_record: tuple[Code, int, int, tuple[int, ...]] = (Code.OK, 0, 0, (0,) * 6)
        self.crc_errors = self.frame_errors = self.rx_overflows = self.duplicates = 0
        self.homing: HomingPlan | None = None
        self.seg_running = None
        self.last_rx_us = self.now_us
        self._r_active = self.r_tip
        self._active_cache: tuple[Any, bool] | None = None
        self._tip_cache: tuple[Any, F64] | None = None
        self._pose_cache: tuple[Any, F64] | None = None
        self._shaft_cache: tuple[Any, bool | None] | None = None
        self._la_reset()
        self.stats.boots += 1
        self._event(P.Boot(self._status(), P.PROTOCOL_VERSION, reset_cause, self.boot_id))

    def reset(self, reset_cause: int = 4) -> None:
        """A board reset (brown-out by default): everything but the physical arm is forgotten;
        ``boot_id`` increments, a BOOT event follows."""
        self._boot(self.boot_id + 1, reset_cause)

    # ---------------------------------------------------------------- output

    def take_output(self) -> list[bytes]:
        out, self.out = self.out, []
        return out

    def _send(self, msg: P.Message, seq: int) -> None:
        self.out.append(P.encode(msg, seq))
        self.stats.frames_out += 1
        self.last_tx_us = self.now_us

    def _event(self, msg: P.Message) -> None:
        self._send(msg, self.event_seq)
        self.event_seq = (self.event_seq + 1) & 0xFF

    def _status(self) -> P.Status:
        f = StatusFlags(0)
        if self.session:
            f |= StatusFlags.SESSION
        if self.configured:
            f |= StatusFlags.CONFIGURED
        if self.enabled:
            f |= StatusFlags.ENABLED
        if self.referenced == 0x3F:
            f |= StatusFlags.HOMED
        if self.probe_active():
            f |= StatusFlags.PROBE
        if self.estop:
            f |= StatusFlags.ESTOP
        if self.limits_mask():
            f |= StatusFlags.LIMIT
        return P.Status(
            self.state,
            f,
            self.queue_size - len(self.queue),
            self.halt_code,
            self.rx_count & 0xFFFF,
            self.done & 0xFFFF,
        )

    def _ack(self, seq: int, code: int, detail: int = 0) -> None:
        self._send(P.Ack(self._status(), Code(code), detail & 0xFF), seq)

    @property
    def uptime_ms(self) -> int:
        return int((self.now_us - self.boot_us) // 1000) & 0xFFFFFFFF

    # ---------------------------------------------------------------- physical state

    def motor(self, counters: I64) -> I64:
        """True motor step positions for board counters (before lost steps and zero errors)."""
        return counters - self.offset

    def phys(self, counters: I64) -> I64:
        """True joint positions in steps (what the limit switches see)."""
        return counters - self.offset - self.true_arm.lost

    def tool_poses(self, counters: I64, dirs: F64 | None = None) -> F64:
        """``(K, 4, 4)`` true tool poses (ball centre, probe axis) for ``(K, 6)`` counters."""
        q = self.true_arm.joint_angles(self.motor(np.atleast_2d(counters)), dirs)
        return self.true_arm.tool_poses(q)

    def centers(self, counters: I64, dirs: F64 | None = None) -> F64:
        """``(K, 3)`` true ball centres for ``(K, 6)`` counters."""
        return self.tool_poses(counters, dirs)[:, :3, 3]

    def tip_now(self) -> F64:
        key = (self.pos.tobytes(), self.true_arm.lost.tobytes(), self.offset.tobytes())
        if self._tip_cache is not None and self._tip_cache[0] == key:
            return self._tip_cache[1]
        c = self.centers(self.pos[None])[0]
        self._tip_cache = (key, c)
        return c

    def _shaft_touching_now(self, c: F64) -> bool:
        """Whether the stylus shaft touches the world now (``c``: the ball centre)."""
        if not self.probe_body:
            return False
        key = (self.pos.tobytes(), self.true_arm.lost.tobytes(), self.offset.tobytes())
        known = self._shaft_cache
        if known is not None and known[0] == key and known[1] is not None:
            return known[1]  # the lookahead's answer at this segment end
        reach = self.shape.l_stylus + self.shape.r_stylus  # the shaft is within this of c
        cw = self.world.contact
        if all(float((c - p) @ n) > reach for p, n in cw.planes) and not (
            len(cw.triangles) and cw.candidates(c - reach, c + reach).size
        ):
            return False
        if self._pose_cache is not None and self._pose_cache[0] == key:
            pose = self._pose_cache[1]
        else:
            pose = self.tool_poses(self.pos[None])[0]
            self._pose_cache = (key, pose)
        s_end = c - self.shape.l_stylus * pose[:3, 2]
        r = self.shape.r_stylus
        if any(min(float((c - p) @ n), float((s_end - p) @ n)) <= r for p, n in cw.planes):
            return True
        if not (
            len(cw.triangles)
            and cw.candidates(np.minimum(c, s_end) - r, np.maximum(c, s_end) + r).size
        ):
            return False
        return bool(self.shape.touching(pose[None])[0][0])

    def _switch_active(self, phys: I64) -> NDArray[np.bool_]:
        act = np.where(self.home_max, phys >= self.max_steps, phys <= 0)
        key = (self.stuck_switches, self.broken_switches)
        masks = self._switch_masks
        if masks is None or masks[0] != key:  # the masks as arrays, built once per setting
            bits = np.arange(6)
            stuck = ((self.stuck_switches >> bits) & 1).astype(bool)
            broken = ((self.broken_switches >> bits) & 1).astype(bool)
            masks = self._switch_masks = (key, stuck, ~broken)
        return (act | masks[1]) & masks[2]

    def limits_mask(self) -> int:
        key = (
            self.pos.tobytes(),
            self.offset.tobytes(),
            self.true_arm.lost.tobytes(),
            self.stuck_switches,
            self.broken_switches,
        )
        known = self._limits_cache
        if known is not None and known[0] == key:
            return known[1]
        a = self._switch_active(self.phys(self.pos))
        mask = int(sum(1 << j for j in range(6) if a[j]))
        self._limits_cache = (key, mask)
        return mask

    def probe_active(self) -> bool:
        """The probe input: the ball of the current trigger radius touches something (always,
        with ``stuck_probe``)."""
        if self.stuck_probe:
            return True
        key = (
            self.pos.tobytes(),
            self.true_arm.lost.tobytes(),
            self.offset.tobytes(),
            self._r_active,
        )
        if self._active_cache is not None and self._active_cache[0] == key:
            return self._active_cache[1]
        c = self.tip_now()
        with np.errstate(invalid="ignore"):
            active = self.world.contact.touches(c, self._r_active)
        if not active:  # a deflected shaft opens the seat as the ball does
            active = self._shaft_touching_now(c)
        self._active_cache = (key, active)
        return active

    # ---------------------------------------------------------------- receiving

    def receive(self, data: bytes) -> None:
        """Bytes from the host, as the receive interrupt sees them: STOP bytes act at once;
        more than ``rx_window`` bytes in one call overflow the receive ring (the excess is lost,
        counted, and reported as RX_OVERFLOW in the next NAK)."""
        data = bytes(data)
        stored = len(data) - data.count(P.STOP)
        if stored > self.rx_window:
            keep = bytearray()
            n = 0
            for b in data:
                if b == P.STOP:
                    keep.append(b)
                elif n < self.rx_window:
                    keep.append(b)
                    n += 1
                else:
                    self.rx_overflows = min(0xFFFF, self.rx_overflows + 1)
                    self.overflow_pending = True
            data = bytes(keep)
        start = 0
        while start < len(data):
            end = data.find(b"\x7e", start)
            end = len(data) if end < 0 else end + 1
            self._piece(data[start:end])
            start = end

    def _piece(self, piece: bytes) -> None:
        st = self.decoder.stats
        crc0, fe0 = st.crc_errors, st.frame_errors
        items = self.decoder.feed(piece)
        # bytes taken from the ring (the STOP byte is never stored)
        for it in items:
            if it is P.STOP_BYTE:
                self.stop()
        self.rx_count = (self.rx_count + len(piece) - piece.count(P.STOP)) & 0xFFFF
        bad = None
        if st.crc_errors > crc0:
            self.crc_errors = min(0xFFFF, self.crc_errors + 1)
            bad = Code.BAD_CRC
        elif st.frame_errors > fe0:
            self.frame_errors = min(0xFFFF, self.frame_errors + 1)
            bad = Code.BAD_FRAME
        if bad is not None:
            self._nak(bad)
        for it in items:
            if isinstance(it, P.Frame):
                self.stats.frames_in += 1
                self.last_rx_us = self.now_us
                self._frame(it)

    def _nak(self, reason: Code) -> None:
        if not self.session or not self.nak_armed:
            return
        if self.overflow_pending:
            reason = Code.RX_OVERFLOW
            self.overflow_pending = False
        self.nak_armed = False
        self._event(P.Nak(self._status(), self.expected, reason))

    def _frame(self, fr: P.Frame) -> None:
        t, seq = fr.msg_type, fr.seq
        if t == MsgType.HELLO:
            if len(fr.payload) == 0:
                self._ack(seq, Code.BAD_LENGTH, 0)
                return
            version = fr.payload[0]
            ok = version == P.PROTOCOL_VERSION
            self.session = ok
            if ok:
                self.expected = (seq + 1) & 0xFF
                self.results = [(0, 0)] * 16
                self.rx_count = 0
                self.event_seq = 0
                self.nak_armed = True
            self._send(self._hello_reply(Code.OK if ok else Code.PROTOCOL_MISMATCH), seq)
            return
        if not self.session:
            self._ack(seq, Code.NO_SESSION)
            return
        cls = P.classify_seq(self.expected, seq, self.dedup_window)
        if cls is P.SeqClass.AHEAD:
            self._nak(Code.OUT_OF_ORDER)
            return
        if cls is P.SeqClass.DUPLICATE:
            self.duplicates = min(0xFFFF, self.duplicates + 1)
            if P.is_query(t):
                self._execute(fr)
            else:
                code, detail = self.results[seq % 16]
                self._ack(seq, code, detail)
            return
        self.expected = (self.expected + 1) & 0xFF
        self.nak_armed = True
        self._execute(fr)

    def _execute(self, fr: P.Frame) -> None:
        t, seq = fr.msg_type, fr.seq
        post: list[P.Message] = []
        if not P.is_command(t) or t not in P.MESSAGE_CLASSES:
            code, detail = Code.UNKNOWN_COMMAND, t
        else:
            try:
                msg = P.decode_message(fr)
            except P.DecodeError as exc:
                code = exc.code
                detail = len(fr.payload) if exc.code is Code.BAD_LENGTH else exc.detail
            else:
                if P.is_query(t):
                    self._query(msg, seq)
                    return
                code, detail = self._action(msg, post)
        if not P.is_query(t):
            self.results[seq % 16] = (int(code), detail & 0xFF)
        self._ack(seq, code, detail)
        for ev in post:
            self._event(ev)

    # ---------------------------------------------------------------- queries

    def _hello_reply(self, result: Code) -> P.HelloReply:
        return P.HelloReply(
            self._status(),
            P.PROTOCOL_VERSION,
            result,
            FW_VERSION,
            6,
            self.queue_size,
            self.max_per_frame,
            self.dedup_window,
            self.rx_window,
            self.boot_id,
            self.next_index & 0xFFFF,
            MAX_STEP_RATE,
            self.config_hash if self.configured else 0,
            self.uptime_ms,
        )

    def _query(self, msg: P.Message, seq: int) -> None:
        s = self._status()
        if isinstance(msg, P.Ping):
            self._send(P.Pong(s, msg.token, self.uptime_ms), seq)
        elif isinstance(msg, P.QueryStatus):
            self._send(
                P.StatusReply(
                    s,
                    self.halt_detail,
                    self.referenced,
                    self.limits_mask(),
                    self.halt_index & 0xFFFF,
                    self.next_index & 0xFFFF,
                    self.uptime_ms,
                    self.config_hash if self.configured else 0,
                    self.crc_errors,
                    self.frame_errors,
                    self.rx_overflows,
                    self.duplicates,
                ),
                seq,
            )
        elif isinstance(msg, P.QueryPosition):
            self._send(P.PositionReply(s, self.referenced, tuple(int(v) for v in self.pos)), seq)
        elif isinstance(msg, P.QueryProbe):
            r, count, idx, steps = self.probe_record
            self._send(P.ProbeReply(s, r, count, idx, steps), seq)

    # ---------------------------------------------------------------- actions

    def _action(self, msg: P.Message, post: list[P.Message]) -> tuple[Code, int]:
        if isinstance(msg, P.Configure):
            return self._config(msg)
        if isinstance(msg, P.Enable):
            return self._enable(msg, post)
        if isinstance(msg, P.Home):
            return self._home(msg)
        if isinstance(msg, P.SetPosition):
            return self._set_position(msg)
        if isinstance(msg, P.Clear):
            if self.state is not State.HALTED:
                return Code.OK, 0
            if self.estop:
                return Code.CLEAR_REFUSED, 0
            self.state = State.IDLE
            self.halt_code = Code.OK
            self.halt_detail = 0
            return Code.OK, 0
        if isinstance(msg, P.Segments):
            return self._segments(msg)
        return Code.UNKNOWN_COMMAND, int(msg.TYPE)  # pragma: no cover

    def _config(self, msg: P.Configure) -> tuple[Code, int]:
        if self.enabled:
            return Code.BAD_STATE, 0x80
        code, detail = P.validate_config_part(msg.part, msg.data, MAX_STEP_RATE)
        if code is not Code.OK:
            return code, detail
        self.parts[msg.part] = msg.data
        if all(p is not None for p in self.parts):
            parts = [p for p in self.parts if p is not None]
            self.configured = True
            self.config_hash = P.config_hash(b"".join(parts))
            self.cfg = P.BoardConfig.from_parts(parts)
        return Code.OK, 0

    def _enable(self, msg: P.Enable, post: list[P.Message]) -> tuple[Code, int]:
        if msg.on:
            if not self.configured:
                return Code.NOT_CONFIGURED, 0
            if self.state is State.HALTED:
                return Code.HALTED, 0
            if msg.config_hash != self.config_hash:
                return Code.CONFIG_MISMATCH, 0
            self.enabled = True
            return Code.OK, 0
        if self.state in (State.RUNNING, State.HOMING):
            self._halt(Code.DISABLED_WHILE_MOVING, defer=post)
        self.enabled = False
        self.referenced = 0
        return Code.OK, 0

    def _home(self, msg: P.Home) -> tuple[Code, int]:
        if not self.configured:
            return Code.NOT_CONFIGURED, 0
        if self.state is State.HALTED:
            return Code.HALTED, 0
        if self.state is not State.IDLE:
            return Code.BAD_STATE, int(self.state)
        if not self.enabled:
            return Code.MOTORS_DISABLED, 0
        seen = 0
        ended = False
        stages = []
        for k, m in enumerate(msg.stages):
            if m == 0:
                ended = True
                continue
            if (m & 0xC0) or (m & seen) or ended:
                return Code.BAD_ARGUMENT, k
            seen |= m
            stages.append(m)
        if msg.stages[0] == 0:
            return Code.BAD_ARGUMENT, 0
        self.referenced &= ~seen
        assert self.cfg is not None
        self.homing = plan_homing(
            self.cfg,
            stages,
            pos=self.pos,
            phys=self.phys(self.pos),
            now_us=self.now_us,
            directions=self.true_arm.direction,
            max_steps=self.max_steps,
            home_max=self.home_max,
            broken=self.broken_switches,
            stuck=self.stuck_switches,
        )
        self.state = State.HOMING
        return Code.OK, 0

    def _set_position(self, msg: P.SetPosition) -> tuple[Code, int]:
        if not self.configured:
            return Code.NOT_CONFIGURED, 0
        if self.state in (State.RUNNING, State.HOMING):
            return Code.BAD_STATE, int(self.state)
        if msg.mask & 0xC0:
            return Code.BAD_ARGUMENT, 0
        for j in range(6):
            if msg.mask & (1 << j) and not 0 <= msg.steps[j] <= self.max_steps_cfg[j]:
                return Code.BAD_ARGUMENT, 1 + 4 * j
        for j in range(6):
            if msg.mask & (1 << j):
                new = int(msg.steps[j])
                self.offset[j] += new - self.pos[j]
                self.pos[j] = new
        self.planned = self.pos.copy()
        self.referenced |= msg.mask
        self._la_reset()
        return Code.OK, 0

    @property
    def max_steps_cfg(self) -> I64:
        assert self.cfg is not None
        return np.array([j.max_steps for j in self.cfg.joints], dtype=np.int64)

    @property
    def max_rate_cfg(self) -> I64:
        assert self.cfg is not None
        return np.array([j.max_rate for j in self.cfg.joints], dtype=np.int64)

    def _segments(self, msg: P.Segments) -> tuple[Code, int]:
        if not self.configured:
            return Code.NOT_CONFIGURED, 0
        if self.state is State.HALTED:
            return Code.HALTED, 0
        if self.state is State.HOMING:
            return Code.BAD_STATE, int(self.state)
        if not self.enabled:
            return Code.MOTORS_DISABLED, 0
        if self.referenced != 0x3F:
            return Code.NOT_HOMED, 0x3F & ~self.referenced
        if msg.first_index != self.next_index & 0xFFFF:
            return Code.SEGMENT_INDEX, self.next_index & 0xFF
        free = self.queue_size - len(self.queue)
        if msg.count > free:
            return Code.QUEUE_FULL, free
        rec = msg.array
        code, detail, after = P.validate_segments(
            rec,
            self.planned,
            self.max_steps_cfg,
            self.max_rate_cfg,
            self.limits_mask(),
            self.home_max,
        )
        if code is not Code.OK:
            return code, detail
        for k in range(msg.count):
            self.queue.append(
                QueuedSegment(
                    (self.next_index + k) & 0xFFFF,
                    rec["steps"][k].astype(np.int64),
                    int(rec["duration_us"][k]),
                    int(rec["flags"][k]),
                )
            )
        self.next_index = (self.next_index + msg.count) & 0xFFFF
        self.planned = after
        if self.state is State.IDLE:
            self.state = State.RUNNING
            self.tick = 0
            self.seg_t0 = self.now_us
        return Code.OK, 0

    # ---------------------------------------------------------------- halts

    def stop(self) -> None:
        """The STOP byte (section 11.3)."""
        if self.state is State.HALTED:
            return
        self._halt(Code.STOPPED)

    def set_estop(self, active: bool) -> None:
        """The E-stop input (section 11.4; only monitored if ESTOP_PRESENT is configured, but
        the simulator always honours it)."""
        self.estop = bool(active)
        if active:
            if self.state is State.HALTED:
                self.halt_code = Code.ESTOP
                self.halt_detail = 0
                self.enabled = False
                self.referenced = 0
                self._event(
                    P.AlarmEvent(
                        self._status(), Code.ESTOP, 0, self.halt_index, tuple(self.pos.tolist())
                    )
                )
            else:
                self._halt(Code.ESTOP)

    def inject_alarm(self, code: Code, detail: int = 0) -> None:
        """Halt with any code (e.g. INTERNAL or WATCHDOG) as if the firmware had raised it."""
        self._halt(Code(code), detail)

    def _halt(
        self,
        code: Code,
        detail: int = 0,
        *,
        seg_index: int | None = None,
        latched: I64 | None = None,
        defer: list[P.Message] | None = None,
    ) -> None:
        if self.state is State.HALTED:
            return
        if seg_index is None:
            seg_index = self.queue[0].index if self.queue else self.next_index
        self.referenced &= ~self.references_lost(code)
        self.seg_running = None
        self.done = self.next_index
        self.queue.clear()
        self.homing = None
        self.planned = self.pos.copy()
        self.state = State.HALTED
        self.halt_code = code
        self.halt_detail = detail
        self.halt_index = seg_index
        self.progress_pending = False
        if code in (Code.ESTOP, Code.DISABLED_WHILE_MOVING):
            self.referenced = 0
        if code is Code.ESTOP:
            self.enabled = False
        self._la_reset()
        steps = tuple(int(v) for v in (latched if latched is not None else self.pos))
        if code in _PROBE_CODES:
            count = (self.probe_record[1] + 1) & 0xFF
            self.probe_record = (code, count, seg_index, steps)
            ev: P.Message = P.ProbeEvent(self._status(), code, count, seg_index, steps)
        else:
            ev = P.AlarmEvent(self._status(), code, detail, seg_index, steps)
        if defer is not None:
            defer.append(ev)
        else:
            self._event(ev)
