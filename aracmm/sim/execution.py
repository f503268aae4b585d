"""The simulated board's motion: segment execution, the lookahead, time.

:class:`SegmentExecution` is the half of :class:`~aracmm.sim.board.SimBoard` that moves: it runs
the queued segments on the virtual clock (:meth:`~SegmentExecution.advance`,
:meth:`~SegmentExecution.idle`), step state by step state on the Bresenham schedule, and finds
the first event among them in one batch (the *lookahead*: vectorised FK of the true arm and
one contact query per run of probing or non-probing segments; limit switches with their
debounce); it also waits out a HOME command planned by :func:`aracmm.sim.homing.plan_homing`.
The board's module docstring describes the rules; the message handling, the state and the
halts are :mod:`aracmm.sim.board`'s.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field
from functools import cached_property
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from aracmm.link import protocol as P
from aracmm.link.protocol import Code, SegFlags, State
from aracmm.sim.contact import _closest_points

if TYPE_CHECKING:
    from aracmm.sim.board import BoardStats
    from aracmm.sim.body import ProbeShape
    from aracmm.sim.homing import HomingPlan
    from aracmm.sim.physics import TrueArm
    from aracmm.sim.world import World

I64 = NDArray[np.int64]
F64 = NDArray[np.float64]

#: PROGRESS when ``done`` changed and no board frame was sent for this long (us), section 5
PROGRESS_GAP_US = 10_000


@dataclass
class QueuedSegment:
    """A queued segment with its lookahead: the step states and the first event in it."""

    index: int
    delta: I64  # (6,)
    dur_us: int
    flags: int
    checked: bool = False
    states: I64 = field(default_factory=lambda: np.zeros((0, 6), np.int64))  # (n, 6) absolute
    dirs: F64 = field(default_factory=lambda: np.zeros((0, 6)))  # (n, 6) held directions
    tip0: F64 = field(default_factory=lambda: np.zeros(3))
    tip1: F64 = field(default_factory=lambda: np.zeros(3))
    pose1: F64 = field(default_factory=lambda: np.eye(4))  # the true tool pose at the end
    shaft1: bool | None = None  # whether the stylus shaft touches there (None: not checked)
    #: (radius, whether the ball of that radius touches at the end; None: not checked)
    ball1: tuple[float, bool] | None = None
    #: (tick 0..n, code, detail): halt after ``tick`` steps of this segment
    event: tuple[int, Code, int] | None = None
    #: the part of the probe the event's contact is made with: "ball", "stylus" or "body"
    event_part: str = "ball"
    run_dir: F64 | None = None  # approach direction of the probe run (world, unit)

    @property
    def probe(self) -> bool:
        return bool(self.flags & SegFlags.PROBE)

    @property
    def chain(self) -> bool:
        return bool(self.flags & SegFlags.CHAIN)

    @cached_property
    def n_ticks(self) -> int:  # the delta of a queued segment never changes
        return int(np.abs(self.delta).max())


class SegmentExecution:
    """The motion half of :class:`~aracmm.sim.board.SimBoard` (a mixin: the board's state
    below is set by :class:`~aracmm.sim.board.SimBoard`; the lookahead's own is ``la_*``)."""

    # the board's state this half reads and moves
    now_us: float  #: simulated time (us)
    state: State
    cfg: P.BoardConfig | None
    queue: deque[QueuedSegment]
    tick: int  #: ticks done in ``queue[0]``
    seg_t0: float  #: start time of ``queue[0]``
    pos: I64  #: the step counters
    offset: I64  #: counters - true motor position
    planned: I64  #: the counters at the end of the queue
    referenced: int
    done: int
    next_index: int
    progress_pending: bool
    last_tx_us: float
    last_rx_us: float
    seg_running: QueuedSegment | None  #: the segment stepping (or that just ended)
    #: the link watchdog runs on simulated time (lockstep with an in-process host whose
    #: keep-alive follows the same clock); False where the server runs it on the wall clock
    #: instead (:mod:`aracmm.sim.pty`, whose hosts ping on their wall clock)
    watchdog_on_sim_time: bool = True
    homing: HomingPlan | None
    out: list[bytes]
    stats: BoardStats
    world: World
    true_arm: TrueArm
    r_tip: float
    shape: ProbeShape
    contact_log: list[tuple[Code, str]]
    max_steps: I64
    home_max: NDArray[np.bool_]
    _r_active: float
    _active_cache: tuple[Any, bool] | None
    _tip_cache: tuple[Any, F64] | None
    _pose_cache: tuple[Any, F64] | None
    _shaft_cache: tuple[Any, bool | None] | None
    # the lookahead's
    la_pos: I64
    la_dir: F64
    #: the run the last checked segment belongs to: (probe?, radius, direction, chained?)
    la_run: tuple[bool, float, F64 | None, bool] | None
    #: non-probe runs: the ball touches, or touched until this time (us, relative)
    la_touching: bool | None

    if TYPE_CHECKING:  # the board's methods this half calls

        def centers(self, counters: I64, dirs: F64 | None = None) -> F64: ...
        def tool_poses(self, counters: I64, dirs: F64 | None = None) -> F64: ...
        def motor(self, counters: I64) -> I64: ...
        def phys(self, counters: I64) -> I64: ...
        def _switch_active(self, phys: I64) -> NDArray[np.bool_]: ...
        def _status(self) -> P.Status: ...
        def _event(self, msg: P.Message) -> None: ...
        def _halt(
            self,
            code: Code,
            detail: int = 0,
            *,
            seg_index: int | None = None,
            latched: I64 | None = None,
            defer: list[P.Message] | None = None,
        ) -> None: ...

    def idle(self, dt_us: float) -> None:
        """Wall time passing: the clock moves only while nothing moves (else see advance)."""
        if self.state not in (State.RUNNING, State.HOMING) and dt_us > 0:
            self.now_us += dt_us
            self.stats.sim_time_us += dt_us

    @property
    def moving(self) -> bool:
        return self.state in (State.RUNNING, State.HOMING)

    def advance(self, budget_us: float = math.inf, *, until_output: bool = True) -> None:
        """Run motion for at most ``budget_us`` of simulated time, stopping as soon as a frame
        has been produced (``until_output``) or nothing moves any more."""
        t_end = self.now_us + budget_us
        n_out = len(self.out)
        wd = self.watchdog_us if self.watchdog_on_sim_time else 0.0
        while self.moving and self.now_us < t_end:
            if wd and self.now_us >= self.last_rx_us + wd:
                self._halt(Code.WATCHDOG)
                break
            if wd:
                t_end = min(t_end, max(self.now_us, self.last_rx_us + wd))
            if self.state is State.HOMING:
                self._advance_homing(t_end)
            else:
                self._advance_segment(t_end)
            if until_output and len(self.out) > n_out:
                break
            if wd and self.moving and self.now_us >= self.last_rx_us + wd:
                self._halt(Code.WATCHDOG)
                break

    def references_lost(self, code: Code) -> int:
        """The joints whose reference a halt with ``code`` now clears (section 11.1), as the
        firmware decides it: those stepping faster than their ``home_fast_rate`` in the segment
        that runs, unless the halt decelerates (STOP and WATCHDOG with a ``stop_ramp_ms``; the
        simulated arm stops where the ramp starts)."""
        seg = self.seg_running
        if self.state is not State.RUNNING or seg is None or self.cfg is None:
            return 0
        if code in (Code.STOPPED, Code.WATCHDOG) and self.cfg.global_.stop_ramp_ms:
            return 0
        rate = np.abs(seg.delta) * 1e6 / max(seg.dur_us, 1)
        fast = np.array([j.home_fast_rate for j in self.cfg.joints])
        return int(sum(1 << j for j in range(6) if rate[j] > fast[j]))

    @property
    def awaiting_successor(self) -> bool:
        """The running segment is the last one queued and chained: the host owes the next
        one, and a real board gives it the segment's real duration to send it."""
        return self.state is State.RUNNING and len(self.queue) == 1 and self.queue[0].chain

    @property
    def watchdog_us(self) -> float:
        """The configured link watchdog (us; 0: off)."""
        return self.cfg.global_.watchdog_ms * 1000.0 if self.cfg is not None else 0.0

    def watchdog_expired(self) -> None:
        """The host has been silent for the watchdog time (the wall-clock watchdog of a
        server, :mod:`aracmm.sim.pty`): stop as the firmware does (WATCHDOG)."""
        if self.moving:
            self._halt(Code.WATCHDOG)

    def _clock(self, t_us: float) -> None:
        self.stats.sim_time_us += t_us - self.now_us
        self.now_us = t_us

    def _advance_segment(self, t_end: float) -> None:
        seg = self.queue[0]
        self.seg_running = seg
        if not seg.checked:
            with np.errstate(invalid="ignore", divide="ignore"):
                self._lookahead()
        n = seg.n_ticks
        ev = seg.event
        t_tick = seg.dur_us / n if n else 0.0
        stop_tick = ev[0] if ev is not None else n
        t_stop = self.seg_t0 + (stop_tick * t_tick if ev is not None else seg.dur_us)
        if t_end < t_stop:  # the budget ends first
            k = math.floor((t_end - self.seg_t0) / t_tick + 1e-9) if n else 0
            self._move_to(seg, max(self.tick, min(stop_tick, k)))
            self._clock(t_end)
            return
        self._move_to(seg, stop_tick)
        self._clock(t_stop)
        if ev is not None:
            _, code, detail = ev
            if code is Code.PROBE_CONTACT:
                self._overshoot(seg)
                self.stats.probe_contacts += 1
            if seg.event_part == "stylus":
                self.stats.shaft_contacts += 1
            if code is Code.CRASH:
                self.stats.crashes += 1
            self.contact_log.append((code, seg.event_part))
            self._halt(code, detail, seg_index=seg.index, latched=self.pos.copy())
            return
        # the segment ends
        self.queue.popleft()
        self.done = (self.done + 1) & 0xFFFF
        self.stats.segments_executed += 1
        self.tick = 0
        self.seg_t0 = t_stop
        nxt = self.queue[0] if self.queue else None
        if seg.probe and (not seg.chain or (nxt is not None and not nxt.probe)):
            self._halt(Code.PROBE_NO_CONTACT, seg_index=seg.index)
            return
        if nxt is None:
            if seg.chain:
                self._halt(Code.QUEUE_UNDERRUN, seg_index=self.next_index)
                return
            self.state = State.IDLE
            self.seg_running = None
            self.progress_pending = False
            self._event(P.Progress(self._status()))
            return
        if self.now_us - self.last_tx_us >= PROGRESS_GAP_US:
            self.progress_pending = False
            self._event(P.Progress(self._status()))
        else:
            self.progress_pending = True

    def _move_to(self, seg: QueuedSegment, k: int) -> None:
        if k <= self.tick:
            return
        self.stats.steps_issued += int(np.abs(seg.states[k - 1] - self.pos).sum())
        self.pos = seg.states[k - 1].copy()
        if np.any(self.true_arm.backlash):
            self.true_arm.direction = seg.dirs[k - 1].copy()
        self.tick = k
        if k == seg.n_ticks:  # the lookahead knows the centre there
            key = (self.pos.tobytes(), self.true_arm.lost.tobytes(), self.offset.tobytes())
            self._tip_cache = (key, seg.tip1)
            self._pose_cache = (key, seg.pose1)
            self._shaft_cache = (key, seg.shaft1)
            if seg.ball1 is not None:  # and the probe input there, if it is known
                r1, ball = seg.ball1
                body = getattr(self, "probe_body", True)
                act = True if ball else (seg.shaft1 if body else False)
                if act is not None:
                    self._active_cache = ((*key, r1), act)

    def _overshoot(self, seg: QueuedSegment) -> None:
        if seg.run_dir is None:
            return
        speed = float(np.linalg.norm(seg.tip1 - seg.tip0)) / (seg.dur_us * 1e-6)
        q = self.true_arm.joint_angles(self.motor(self.pos[None]))[0]
        self.true_arm.overshoot_lost_steps(q, speed, seg.run_dir)

    # ---------------------------------------------------------------- the lookahead

    def _la_reset(self) -> None:
        self.la_pos = self.pos.copy()
        self.la_dir = self.true_arm.direction.copy()
        #: the run the last checked segment belongs to: (probe?, radius, direction, chained?)
        self.la_run: tuple[bool, float, F64 | None, bool] | None = None
        #: non-probe runs: the ball touches, or touched until this time (us, relative)
        self.la_touching: bool | None = None
        for s in getattr(self, "queue", ()):
            s.checked = False

    def _lookahead(self) -> None:
        """Compute the step states of every unchecked queued segment and find the first event
        among them (one batch: FK of all states at once, one contact query per run)."""
        segs = [s for s in self.queue if not s.checked]
        if not segs:
            return
        owner = [s.n_ticks for s in segs]
        states = _step_states(self.la_pos, np.array([s.delta for s in segs]), np.array(owner))
        prev = np.vstack([self.la_pos[None], states])  # index 0 = before the batch
        dirs: F64 | None = None
        all_dirs = np.zeros((len(states), 6))
        if np.any(self.true_arm.backlash) and len(states):
            raw = np.sign(np.diff(prev, axis=0)).astype(float)
            all_dirs = _ffill(raw, self.la_dir)
            dirs = np.vstack([self.la_dir[None], all_dirs])
        poses = self.tool_poses(prev, dirs)
        centers = poses[:, :3, 3]
        self.stats.states_checked += len(prev)
        offs = np.concatenate([[0], np.cumsum(owner)]).astype(np.int64)
        for i, s in enumerate(segs):
            a, b = int(offs[i]), int(offs[i + 1])
            s.states = states[a:b]
            s.dirs = all_dirs[a:b]
            s.tip0, s.tip1 = centers[a], centers[b]
            s.pose1 = poses[b]
            s.checked = True
        # the first contact event, run by run
        # (batch state index, segment, code, part of the probe)
        best: tuple[int, int, Code, str] | None = None
        i = 0
        while i < len(segs):
            kind = segs[i].probe
            j = i
            while j + 1 < len(segs) and segs[j + 1].probe == kind and (not kind or segs[j].chain):
                j += 1
            a, b = int(offs[i]), int(offs[j + 1])
            cont = (
                i == 0
                and self.la_run is not None
                and self.la_run[0] == kind
                and (not kind or self.la_run[3])
            )
            run = segs[i : j + 1]
            ball = self._check_run(run, centers[a : b + 1], prev[a], kind, cont)
            hit = self._check_body(run, poses[a : b + 1], kind, cont, ball)
            if hit is not None:
                rel, code, part = hit
                if rel == 0:  # at the start of the run (already triggered)
                    best = (a, i, code, part)
                else:
                    idx = a + rel
                    best = (idx, int(np.searchsorted(offs, idx, side="left")) - 1, code, part)
                break
            i = j + 1
        # limit switches along the path (only the debounced change to active counts)
        active = self._switch_active(self.phys(prev))
        edges = active[1:] & ~active[:-1]
        if edges.any():
            e = int(np.argmax(edges.any(axis=1)))  # transition prev[e] -> prev[e + 1]
            deb = (self.cfg.global_.limit_debounce_ms if self.cfg is not None else 3) * 1000.0
            times = self._run_times(segs)
            later = np.nonzero(times >= times[e + 1] + deb)[0]
            idx = int(later[0]) if later.size else len(times) - 1
            idx = max(idx, 1)
            if best is None or idx < best[0] or (idx == best[0] and best[0] == 0):
                seg_i = int(np.searchsorted(offs, idx, side="left")) - 1
                segs[seg_i].event = (
                    idx - int(offs[seg_i]),
                    Code.LIMIT_HIT,
                    int(np.argmax(edges[e])),
                )
                best = None
        if best is not None:
            idx, seg_i, code, part = best
            tick = 0 if code is Code.PROBE_ALREADY_TRIGGERED else idx - int(offs[seg_i])
            segs[seg_i].event = (tick, code, 0)
            segs[seg_i].event_part = part
        # the probe input's ball at the end of each segment that will be reached, in one
        # query (probe_active asks for it at nearly every segment end, in the status blocks)
        last = len(segs) if best is None else best[1] + 1
        for s in segs:
            if s.event is not None:
                last = min(last, segs.index(s) + 1)
                break
        if not getattr(self, "stuck_probe", False) and last:
            r_act = self._r_active
            with np.errstate(invalid="ignore"):
                balls = self.world.contact.touches_many(centers[offs[1 : last + 1]], r_act)
            for s, ball in zip(segs[:last], balls, strict=True):
                s.ball1 = (r_act, bool(ball))
        self.la_pos = states[-1].copy() if len(states) else self.la_pos
        if dirs is not None:
            self.la_dir = all_dirs[-1].copy()

    def _check_run(
        self, segs: list[QueuedSegment], centers: F64, start: I64, probe: bool, cont: bool
    ) -> tuple[int, Code] | None:
        """First event of one run of the batch. ``centers[0]`` is the state before the run
        (counters ``start``), ``centers[k]`` its k-th step state. Returns ``(k, code)``: the
        event happens on reaching state k (0: before the run moves)."""
        contact = self.world.contact
        if getattr(self, "stuck_probe", False):  # the input never changes: no edge, ever
            self.la_run = (probe, self.r_tip, None, segs[-1].chain)
            return None if (not probe or cont) else (0, Code.PROBE_ALREADY_TRIGGERED)
        if probe:
            if cont and self.la_run is not None:
                radius, run_dir = self.la_run[1], self.la_run[2]
            else:
                d = centers[-1] - centers[0]
                nd = float(np.linalg.norm(d))
                run_dir = d / nd if nd > 1e-12 else np.array([0.0, 0.0, -1.0])
                q0 = self.true_arm.joint_angles(self.motor(start[None]))[0]
                # the ball of the switch (pre-travel, yield, noise); the trigger delay's travel
                # is taken off per segment below, at the speed the arm goes there
                radius = self.true_arm.trigger_radius(self.r_tip, q0, run_dir, 0.0)
                self._r_active = radius
                self._active_cache = None
            for s in segs:
                s.run_dir = run_dir
            self.la_run = (True, radius, run_dir, segs[-1].chain)
            delay = self.true_arm.errors.trigger_delay_s
            if delay == 0.0:
                with np.errstate(invalid="ignore"):
                    hit = contact.first_contact(centers, radius)
                if hit is None:
                    return None
                if hit.already_touching and not cont:
                    return 0, Code.PROBE_ALREADY_TRIGGERED
                return hit.piece + 1, Code.PROBE_CONTACT
            return self._delayed_contact(segs, centers, radius, delay, cont)
        # non-probe run: a touch is a collision, unless the stylus was already deflected
        self.la_run = (False, self.r_tip, None, segs[-1].chain)
        r = self.r_tip
        rearm_us = (self.cfg.global_.probe_rearm_ms if self.cfg is not None else 20) * 1000.0
        times = self._run_times(segs)
        touching = self.la_touching if cont else None
        base = 0
        for _ in range(16):
            c = centers[base:]
            if touching is None:
                touching = bool(_touching(contact, c[:1], r)[0])
            if not touching:
                hit = contact.first_contact(c, r)
                if hit is None:
                    self.la_touching = False
                    return None
                return base + hit.piece + 1, Code.PROBE_UNEXPECTED
            free = _first_free(contact, c, r)
            if free is None:
                self.la_touching = True
                return None
            base += free
            hit = contact.first_contact(centers[base:], r)
            if hit is None:
                self.la_touching = False
                return None
            k = base + hit.piece + 1
            if times[k] - times[base] >= rearm_us:
                return k, Code.PROBE_UNEXPECTED
            base = k  # chatter within probe_rearm_ms: ignored, still deflected
            touching = True
        return None  # pragma: no cover

    def _delayed_contact(
        self, segs: list[QueuedSegment], centers: F64, radius: float, delay: float, cont: bool
    ) -> tuple[int, Code] | None:
        """The first event of a probe run whose probe reports ``delay`` s late: the arm goes
        ``v * delay`` past the switch's contact (``radius``: the switch's ball), ``v`` the
        speed of the segment it is in when the switch opens (a touch during the acceleration
        comes slower than the run's cruise). That is the first contact of a ball smaller by
        ``v * delay``, piece by piece; found from the largest ball's contact (no smaller one
        touches earlier) onwards."""
        contact = self.world.contact
        speed = np.array(
            [float(np.linalg.norm(sg.tip1 - sg.tip0)) / max(sg.dur_us * 1e-6, 1e-9) for sg in segs]
        )
        owner = np.repeat(np.arange(len(segs)), [sg.n_ticks for sg in segs])
        radii = np.maximum(radius - speed[owner] * delay, 1e-6)  # piece k ends at state k + 1
        if not len(radii):
            return None
        with np.errstate(invalid="ignore"):
            first = contact.first_contact(centers, float(radii.max()))
            if first is None:
                return None
            if first.already_touching and first.piece == 0 and not cont:
                if contact.first_contact(centers[:2], float(radii[0])) is not None:
                    self._r_active = float(radii[0])
                    return 0, Code.PROBE_ALREADY_TRIGGERED
            for k in range(first.piece, len(radii)):
                hit = contact.first_contact(centers[k : k + 2], float(radii[k]))
                if hit is not None:  # on piece k, or at its start (a bigger ball there)
                    self._r_active = float(radii[k])
                    return (k if hit.already_touching and k else k + 1), Code.PROBE_CONTACT
        return None

    def _check_body(
        self,
        segs: list[QueuedSegment],
        poses: F64,
        probe: bool,
        cont: bool,
        ball: tuple[int, Code] | None,
    ) -> tuple[int, Code, str] | None:
        """The stylus shaft and the probe body over one run, up to the ball's event ``ball``
        (``(k, code)`` of :meth:`_check_run`, or None): the first of the three wins, the ball
        on a tie with the shaft, the body (CRASH) on a tie with either.

        The shaft: on a probing run a touch is PROBE_CONTACT (PROBE_ALREADY_TRIGGERED when it
        touches as a new run starts); on another it is PROBE_UNEXPECTED. The body: a touch is
        CRASH. A part touching as the run starts (a retract from a shaft contact, a move off
        after a crash) is followed until it is free; a touch after that counts (the shaft's
        only after ``probe_rearm_ms`` free)."""
        last = len(poses) - 1 if ball is None else ball[0]
        out: tuple[int, Code, str] | None = None if ball is None else (ball[0], ball[1], "ball")
        if not getattr(self, "probe_body", True):  # the ball alone (sim://?body=0)
            for s in segs:
                s.shaft1 = False
            return out
        shaft, body = self.shape.touching(poses[: last + 1])
        end = 0
        for s in segs:  # the probe input at each segment's end, for probe_active
            end += s.n_ticks
            s.shaft1 = bool(shaft[end]) if end <= last else None
        if getattr(self, "stuck_probe", False):  # the input never changes; the body still hits
            shaft[:] = False
        if not (shaft.any() or body.any()):
            return out
        times = self._run_times(segs)
        rearm_us = (self.cfg.global_.probe_rearm_ms if self.cfg is not None else 20) * 1000.0
        if probe and shaft[0] and not cont:
            k_s: int | None = 0
        else:
            k_s = _first_touch(shaft, times, rearm_us if not probe else 0.0)
        k_b = _first_touch(body, times, 0.0)
        if k_s is not None and (out is None or k_s < out[0]):
            if k_s == 0:
                out = (0, Code.PROBE_ALREADY_TRIGGERED, "stylus")
            else:
                out = (k_s, Code.PROBE_CONTACT if probe else Code.PROBE_UNEXPECTED, "stylus")
        if k_b is not None and (out is None or k_b <= out[0]):
            out = (k_b, Code.CRASH, "body")
        return out

    @staticmethod
    def _run_times(segs: list[QueuedSegment]) -> F64:
        """Times (us, from the run start) of state 0 (start) and every step state."""
        out: list[F64] = [np.zeros(1)]
        t = 0.0
        for s in segs:
            n = s.n_ticks
            if n:
                out.append(t + np.arange(1, n + 1, dtype=np.float64) * (s.dur_us / n))
            t += s.dur_us
        return np.concatenate(out)

    def _advance_homing(self, t_end: float) -> None:
        h = self.homing
        assert h is not None
        if t_end < h.t_end_us:
            self._clock(t_end)
            return
        self._clock(h.t_end_us)
        if h.fail is not None:
            phase, j = h.fail
            self._halt(Code.HOMING_FAILED, (phase << 4) | j)
            return
        self.true_arm.home(h.directions)
        assert self.cfg is not None
        for j in range(6):
            if h.mask & (1 << j):
                # the switch defines the reference: counters = home_steps where it trips
                trip = int(self.max_steps[j]) if self.home_max[j] else 0
                self.offset[j] = self.cfg.joints[j].home_steps - trip
                self.pos[j] = h.final[j]
        self.true_arm.lost[:] = 0
        self.referenced |= h.mask
        self.planned = self.pos.copy()
        self.homing = None
        self.state = State.IDLE
        self._la_reset()
        self._active_cache = None
        self._event(P.HomedEvent(self._status(), self.referenced))


# ------------------------------------------------------------------------------ helpers


def _step_states(start: I64, deltas: I64, ticks: I64) -> I64:
    """The step states ``(sum(ticks), 6)`` of segments ``deltas`` ``(S, 6)`` run one after the
    other from the counters ``start``: each segment's
    :func:`~aracmm.link.protocol.bresenham_offsets` at ticks 1..n (``ticks`` ``(S,)``, n =
    max |delta|) from where the one before ended (its start plus its delta: the schedule ends
    on it exactly), all segments at once (integers: exact)."""
    total = int(ticks.sum())
    if total == 0:
        return np.zeros((0, 6), np.int64)
    deltas = deltas.astype(np.int64)
    seg = np.repeat(np.arange(len(ticks)), ticks)
    tick = np.arange(1, total + 1) - np.repeat(np.cumsum(ticks) - ticks, ticks)
    d = deltas[seg]
    n = ticks[seg].astype(np.int64)[:, None]
    offsets = np.sign(d) * ((tick[:, None] * np.abs(d) + n // 2) // n)
    starts = start + np.cumsum(deltas, axis=0) - deltas
    return starts[seg] + offsets


def _ffill(raw: F64, initial: F64) -> F64:
    """Replace zeros (joint not moving) by the last non-zero direction before them."""
    k = raw.shape[0]
    idx = np.where(raw != 0.0, np.arange(k)[:, None], -1)
    np.maximum.accumulate(idx, axis=0, out=idx)
    return np.where(idx >= 0, raw[np.maximum(idx, 0), np.arange(raw.shape[1])], initial)


def _first_touch(touch: NDArray[np.bool_], times: F64, rearm_us: float) -> int | None:
    """The first state (>= 1) at which a part comes into contact: where ``touch`` turns true
    after being false (and, if it was touching at the start, after it has been free for
    ``rearm_us``: chatter while a deflected stylus leaves is not a new touch), or None."""
    on = np.flatnonzero(touch[1:] & ~touch[:-1]) + 1
    if not on.size:
        return None
    if not touch[0]:
        return int(on[0])
    free = int(np.argmin(touch))  # the first free state (touch[0] is True, on.size > 0)
    later = on[(on > free) & (times[on] - times[free] >= rearm_us)]
    return int(later[0]) if later.size else None


def _touching(contact: Any, centers: F64, r: float) -> NDArray[np.bool_]:
    """Whether a ball of radius r at each centre ``(K, 3)`` touches the world (vectorised)."""
    out = np.zeros(len(centers), dtype=bool)
    for p, n in contact.planes:
        out |= (centers - p) @ n <= r
    if len(contact.triangles) and len(centers):
        lo = centers.min(axis=0) - r
        hi = centers.max(axis=0) + r
        cand = contact.candidates(lo, hi)
        todo = np.nonzero(~out)[0]
        if cand.size and todo.size:
            # every (centre, candidate) pair at once; row by row the same arithmetic as one
            # centre against its candidates
            m = cand.size
            tri = np.tile(contact.triangles[cand], (todo.size, 1, 1))
            pts = np.repeat(centers[todo], m, axis=0)
            q = _closest_points(pts, tri)
            d2 = np.sum((q - pts) ** 2, axis=1).reshape(todo.size, m)
            out[todo] = d2.min(axis=1) <= r * r
    return out


def _first_free(contact: Any, centers: F64, r: float, block: int = 16) -> int | None:
    """Index of the first centre at which the ball no longer touches the world, or None."""
    for s in range(0, len(centers), block):
        t = _touching(contact, centers[s : s + block], r)
        free = np.nonzero(~t)[0]
        if free.size:
            return s + int(free[0])
    return None
