"""Conformance tests of the aracmm_mega firmware, compiled for the ATmega2560 and run in simavr.

Each test starts a fresh simulated board (``SimavrBoard``, tests/simavr_rig.py) and speaks the
protocol of docs/protocol.md directly with ``aracmm.link.protocol`` over pyserial on the rig's
pseudo-terminal. Step totals are counted by the rig on the step and direction pins, never taken
from the firmware's word. Without the AVR tools the module skips (outside CI) or fails (in CI).
"""

from __future__ import annotations

import json
import struct
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import serial
from simavr_rig import SimavrBoard, require_tools

from aracmm.link import protocol as P
from aracmm.link.protocol import Code, MsgType, SegFlags, State, StatusFlags

MID = 10_000  # SET_POSITION value for motion tests (well inside 0..MAX_STEPS)
MAX_STEPS = 20_000


def make_config(
    *, travel: int = 30_000, debounce: int = 3, rearm: int = 20, flags: int = 0
) -> P.BoardConfig:
    """A small, fast configuration: J3 and J6 home to max, like the AR3."""
    joints = []
    for j in range(6):
        to_max = j in (2, 5)
        joints.append(
            P.JointConfig(
                max_steps=MAX_STEPS,
                home_steps=MAX_STEPS if to_max else 0,
                max_rate=20_000,
                home_fast_rate=4000,
                home_slow_rate=1000,
                home_backoff=50,
                home_max_travel=travel,
                flags=P.JointFlags.HOME_TO_MAX if to_max else P.JointFlags(0),
            )
        )
    g = P.GlobalConfig(flags=P.GlobalFlags(flags), limit_debounce_ms=debounce, probe_rearm_ms=rearm)
    return P.BoardConfig(tuple(joints), g)


class Link:
    """A minimal host side: sequence numbers, reply matching, an event log."""

    def __init__(self, port: str) -> None:
        self.ser = serial.Serial(port, 115200, timeout=0)
        self.dec = P.Decoder()
        self.seq = 0
        self.events: list[P.Message] = []
        self.replies: list[tuple[int, P.Message]] = []
        self.tx_count = 0
        self.last_status: P.Status | None = None

    def close(self) -> None:
        self.ser.close()

    def write(self, data: bytes) -> None:
        self.ser.write(data)
        self.tx_count = (self.tx_count + sum(1 for b in data if b != 0x18)) & 0xFFFF

    def pump(self, timeout: float = 0.0) -> None:
        end = time.monotonic() + timeout
        while True:
            data = self.ser.read(4096)
            if data:
                for item in self.dec.feed(data):
                    assert isinstance(item, P.Frame), "the board never sends STOP"
                    msg = P.decode_message(item)
                    st = getattr(msg, "status", None)
                    if st is not None:
                        self.last_status = st
                    if item.msg_type >= 0xC0:
                        self.events.append(msg)
                    else:
                        self.replies.append((item.seq, msg))
            elif time.monotonic() >= end:
                return
            else:
                time.sleep(0.0005)

    def reply(self, seq: int, timeout: float = 60.0) -> P.Message:  # a hang's bound
        end = time.monotonic() + timeout
        while True:
            for k, (s, m) in enumerate(self.replies):
                if s == seq:
                    del self.replies[k]
                    return m
            if time.monotonic() > end:
                raise TimeoutError(f"no reply to SEQ {seq}")
            self.pump(0.005)

    def send_raw(self, seq: int, msg_type: int, payload: bytes = b"") -> P.Message:
        self.write(P.encode_frame(seq, msg_type, payload))
        return self.reply(seq)

    def request(self, msg: P.Message, seq: int | None = None) -> Any:
        if seq is None:
            seq = self.seq
            self.seq = (self.seq + 1) & 0xFF
        self.write(P.encode(msg, seq))
        return self.reply(seq)

    def ack(self, msg: P.Message, seq: int | None = None) -> P.Ack:
        r = self.request(msg, seq)
        assert isinstance(r, P.Ack), r
        return r

    def ok(self, msg: P.Message) -> P.Ack:
        r = self.ack(msg)
        assert r.code == Code.OK, (msg, r)
        return r

    def event(
        self, kind: type, timeout: float = 60.0, pred: Callable[[Any], bool] | None = None
    ) -> Any:
        end = time.monotonic() + timeout
        while True:
            for k, e in enumerate(self.events):
                if isinstance(e, kind) and (pred is None or pred(e)):
                    del self.events[k]
                    return e
            if time.monotonic() > end:
                raise TimeoutError(f"no {kind.__name__} event; have {self.events}")
            self.pump(0.005)

    def hello(self) -> P.HelloReply:
        self.seq = 0
        r = self.request(P.Hello(1))
        assert isinstance(r, P.HelloReply)
        self.tx_count = 0
        return r

    def configure(self, cfg: P.BoardConfig) -> None:
        for m in cfg.messages():
            self.ok(m)

    def status(self) -> P.StatusReply:
        r = self.request(P.QueryStatus())
        assert isinstance(r, P.StatusReply)
        return r

    def position(self) -> P.PositionReply:
        r = self.request(P.QueryPosition())
        assert isinstance(r, P.PositionReply)
        return r

    def wait_state(self, state: State, timeout: float = 60.0) -> P.StatusReply:
        end = time.monotonic() + timeout
        while True:
            st = self.status()
            if st.status.state == state:
                return st
            if time.monotonic() > end:
                raise TimeoutError(f"state {st.status.state!r}, want {state!r}")
            time.sleep(0.01)

    def ready(self, cfg: P.BoardConfig | None = None, at: int = MID) -> None:
        """HELLO, CONFIG, ENABLE and SET_POSITION(all joints = ``at``)."""
        self.hello()
        cfg = cfg if cfg is not None else make_config()
        self.configure(cfg)
        self.ok(P.Enable(True, cfg.hash()))
        self.ok(P.SetPosition(0x3F, (at,) * 6))

    def stream(
        self,
        steps: np.ndarray,
        durations: np.ndarray,
        flags: np.ndarray,
        first_index: int = 0,
        window: int = 256,
        queue: int = 64,
    ) -> int:
        """Send a plan obeying the three flow-control limits of section 5. Returns the frame
        count. Stops early (returns -1) if the board halts."""
        frames = P.pack_segments(first_index, steps, durations, flags)
        unanswered: dict[int, tuple[int, int]] = {}  # seq -> (wire bytes, n segments)
        nxt = first_index
        sent = 0
        for fr in frames:
            n = len(fr.records) // P.SEGMENT_SIZE
            wire = P.encode(fr, self.seq)
            while True:
                self.pump(0)
                for s, m in list(self.replies):
                    if s in unanswered:
                        self.replies.remove((s, m))
                        assert isinstance(m, P.Ack) and m.code == Code.OK, m
                        del unanswered[s]
                st = self.last_status
                if st is not None and st.state == State.HALTED:
                    return -1
                rx = st.rx_count if st is not None else 0
                done = st.done if st is not None else first_index
                if not unanswered and st is not None:
                    self.tx_count = rx
                inflight = P.bytes_in_flight(self.tx_count, rx)
                if (
                    inflight + len(wire) <= window
                    and len(unanswered) < 16
                    and ((nxt + n - done) & 0xFFFF) <= queue
                ):
                    break
                self.pump(0.0005)
            self.write(wire)
            unanswered[self.seq] = (len(wire), n)
            self.seq = (self.seq + 1) & 0xFF
            nxt = (nxt + n) & 0xFFFF
            sent += 1
        end = time.monotonic() + 10
        while unanswered and time.monotonic() < end:
            self.pump(0.005)
            for s, m in list(self.replies):
                if s in unanswered:
                    self.replies.remove((s, m))
                    assert isinstance(m, P.Ack) and m.code == Code.OK, m
                    del unanswered[s]
        assert not unanswered
        return sent


@pytest.fixture(scope="module", autouse=True)
def _tools() -> None:
    require_tools()


@pytest.fixture
def board() -> Iterator[SimavrBoard]:
    with SimavrBoard() as b:
        yield b


@pytest.fixture
def rt_board() -> Iterator[SimavrBoard]:
    """A board throttled to real time: for tests that act in the middle of a move."""
    with SimavrBoard(realtime=True) as b:
        yield b


@pytest.fixture
def rt_link(rt_board: SimavrBoard) -> Iterator[Link]:
    lk = Link(rt_board.port)
    lk.event(P.Boot, timeout=HANG_S)
    yield lk
    lk.close()


@pytest.fixture
def link(board: SimavrBoard) -> Iterator[Link]:
    lk = Link(board.port)
    lk.event(P.Boot, timeout=HANG_S)
    yield lk
    lk.close()


def segs(rows: list[tuple[list[int], int, int]]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    steps = np.array([r[0] for r in rows], dtype=np.int64)
    dur = np.array([r[1] for r in rows], dtype=np.int64)
    fl = np.array([r[2] for r in rows], dtype=np.int64)
    return steps, dur, fl


def send_segments(lk: Link, first: int, rows: list[tuple[list[int], int, int]]) -> P.Ack:
    """Queue a few segments: the frames go out back to back (pipelined, as a host streams),
    then their ACKs are collected; returns the first ACK."""
    steps, dur, fl = segs(rows)
    seqs = []
    for m in P.pack_segments(first, steps, dur, fl):
        seqs.append(lk.seq)
        lk.write(P.encode(m, lk.seq))
        lk.seq = (lk.seq + 1) & 0xFF
    acks = [lk.reply(s) for s in seqs]
    for a in acks:
        assert isinstance(a, P.Ack) and a.code == Code.OK, a
    first_ack = acks[0]
    assert isinstance(first_ack, P.Ack)
    return first_ack


def moved(board: SimavrBoard, before: list[int]) -> list[int]:
    return [a - b for a, b in zip(board.steps(), before, strict=True)]


#: Wall-clock seconds after which a wait on the board is a hang (nothing here takes more than
#: a fraction of a second of simulated time; the bound only catches a board that stopped).
HANG_S = 60.0


def wait_moving(board: SimavrBoard, before: list[int], joint: int) -> None:
    """Wait until joint ``joint`` (0-based) has moved from ``before``: the move is under way
    (the rig's pin counts), however slowly the loaded host runs the simulation."""
    end = time.monotonic() + HANG_S
    while moved(board, before)[joint] == 0:
        assert time.monotonic() < end, "the board never started the move"
        time.sleep(0.001)


def wait_sim(board: SimavrBoard, seconds: float) -> None:
    """Wait until ``seconds`` of simulated time have passed on the board (a debounce, a halt
    that must stay a halt), not wall-clock time."""
    t_end = board.sim_seconds() + seconds
    end = time.monotonic() + HANG_S
    while board.sim_seconds() < t_end:
        assert time.monotonic() < end, "the simulation stopped"
        time.sleep(0.002)


# --------------------------------------------------------------------------------------------
# handshake and sessions


def test_boot_and_hello(link: Link) -> None:
    r = link.hello()
    assert r.result == Code.OK
    assert r.protocol_version == 1 and r.fw_version == (1, 0, 0)
    assert (r.n_joints, r.queue_size, r.max_segments_per_frame, r.dedup_window) == (6, 64, 4, 16)
    assert r.rx_window == 256 and r.max_step_rate == 20000
    assert r.config_hash == 0 and r.next_index == 0
    assert r.status.flags == StatusFlags.SESSION and r.status.rx_count == 0
    assert r.uptime_ms > 0
    # a HELLO with an unsupported version ends the session
    r2 = link.request(P.Hello(2), seq=9)
    assert isinstance(r2, P.HelloReply) and r2.result == Code.PROTOCOL_MISMATCH
    a = link.ack(P.QueryStatus(), seq=10)
    assert a.code == Code.NO_SESSION


def test_worked_example_bytes(link: Link) -> None:
    """Steps 2 and 4 of the worked example (docs/protocol.md section 17), byte for byte from the
    host side: HELLO, CONFIG part 0 with its ACK counting the 29 bytes since the HELLO."""
    link.write(bytes.fromhex("7E 01 00 01 01 64 D1 7E"))
    r = link.reply(0)
    assert isinstance(r, P.HelloReply) and r.result == Code.OK
    link.write(
        bytes.fromhex(
            "7E 16 01 10 00 06 3B 00 00 00 00 00 00 C4 09 E8 03 64 00 F4 01 D5 44 00 00 00 AE 6C 7E"
        )
    )
    a = link.reply(1)
    assert isinstance(a, P.Ack) and a.code == Code.OK
    assert a.status == P.Status(State.IDLE, StatusFlags.SESSION, 64, Code.OK, 0x1D, 0)


def test_no_session_before_hello(link: Link) -> None:
    a = link.ack(P.QueryStatus(), seq=5)
    assert a.code == Code.NO_SESSION
    assert link.ack(P.Clear(), seq=6).code == Code.NO_SESSION
    assert link.send_raw(7, P.MsgType.HELLO, b"") == P.Ack(
        link.last_status or P.Status(), Code.BAD_LENGTH, 0
    )


def test_config_hash_and_enable(link: Link) -> None:
    link.hello()
    cfg = make_config()
    assert link.ack(P.Enable(True, cfg.hash())).code == Code.NOT_CONFIGURED
    msgs = cfg.messages()
    for m in msgs[:-1]:
        a = link.ok(m)
        assert not a.status.flags & StatusFlags.CONFIGURED
    a = link.ok(msgs[-1])
    assert a.status.flags & StatusFlags.CONFIGURED
    st = link.status()
    assert st.config_hash == cfg.hash()
    assert link.ack(P.Enable(True, cfg.hash() ^ 1)).code == Code.CONFIG_MISMATCH
    a = link.ok(P.Enable(True, cfg.hash()))
    assert a.status.flags & StatusFlags.ENABLED
    assert link.ack(P.Configure(0, msgs[0].data)).code == Code.BAD_STATE
    assert link.ack(P.Configure(0, msgs[0].data)).detail == 0x80
    # re-HELLO reports the hash
    assert link.hello().config_hash == cfg.hash()


def test_worked_example_config_hash(link: Link) -> None:
    """The AR3 configuration of docs/protocol.md section 16 hashes to 0x56D734DC."""
    rows = [
        (15110, 0, 2500, 1000, 100, 500, 17621, 0),
        (7198, 0, 2430, 972, 97, 500, 8917, 0),
        (7984, 7984, 2798, 1119, 112, 500, 9782, 1),
        (14056, 0, 3205, 1282, 128, 500, 16461, 0),
        (4560, 0, 2463, 985, 99, 500, 6016, 0),
        (6320, 6320, 2401, 960, 96, 500, 7952, 1),
    ]
    cfg = P.BoardConfig(
        tuple(P.JointConfig(*r[:7], flags=P.JointFlags(r[7])) for r in rows),
        P.GlobalConfig(P.GlobalFlags(0), 3, 0, 20, 0, 0),
    )
    assert cfg.hash() == 0x56D734DC
    link.hello()
    link.configure(cfg)
    assert link.status().config_hash == 0x56D734DC


def _joint_bytes(**kw: int) -> bytes:
    v = dict(mx=1000, home=0, rate=1000, fast=500, slow=100, backoff=50, travel=2000, flags=0)
    v.update(kw)
    return struct.pack("<iiHHHHIB", *v.values())


@pytest.mark.parametrize(
    ("part", "data", "detail"),
    [
        (7, _joint_bytes(), 0),
        (0, _joint_bytes(mx=0), 1),
        (0, _joint_bytes(rate=0), 9),
        (0, _joint_bytes(rate=20001, fast=500), 9),
        (1, _joint_bytes(fast=1001), 11),
        (2, _joint_bytes(slow=0), 13),
        (3, _joint_bytes(backoff=0), 15),
        (4, _joint_bytes(travel=0), 17),
        (5, _joint_bytes(flags=0x08), 21),
        (6, struct.pack("<BBHB16x", 0x10, 3, 0, 20), 1),
        (6, struct.pack("<BBHB16x", 0, 0, 0, 20), 2),
        (6, struct.pack("<BBHB16x", 0, 51, 0, 20), 2),
        (6, struct.pack("<BBHB15xB", 0, 3, 0, 20, 1), 21),
        (6, struct.pack("<BBHBBHB12x", 0, 3, 0, 20, 30, 100, 1), 9),
        (6, struct.pack("<BBHB16x", 0x08, 3, 0, 20), 1),  # the build is enable-active-low
    ],
)
def test_config_validation(link: Link, part: int, data: bytes, detail: int) -> None:
    link.hello()
    a = link.ack(P.Configure(part, data))
    assert (a.code, a.detail) == (Code.BAD_ARGUMENT, detail)


# --------------------------------------------------------------------------------------------
# framing, sequence numbers, NAK


def test_bad_frames(link: Link) -> None:
    link.hello()  # expected = 1
    bad = bytearray(P.encode(P.QueryStatus(), 1))
    bad[-2] ^= 0x01  # damage the CRC's high byte
    link.write(bytes(bad))
    nak = link.event(P.Nak, timeout=HANG_S)
    assert (nak.expected, nak.reason) == (1, Code.BAD_CRC)
    # at most one NAK per expected value: a second bad frame is silent
    link.write(bytes(bad))
    # unknown type (consumes its SEQ), wrong length
    a = link.send_raw(1, 0x30)
    assert isinstance(a, P.Ack) and (a.code, a.detail) == (Code.UNKNOWN_COMMAND, 0x30)
    a = link.send_raw(2, MsgType.QUERY_STATUS, b"\x00")
    assert isinstance(a, P.Ack) and (a.code, a.detail) == (Code.BAD_LENGTH, 1)
    a = link.send_raw(3, MsgType.SEGMENTS, bytes(16))
    assert isinstance(a, P.Ack) and (a.code, a.detail) == (Code.BAD_LENGTH, 16)
    # garbage between frames, invalid escape, LEN > 64
    link.write(b"\x7e\x01\x02\x03\x7e")
    nak = link.event(P.Nak, timeout=HANG_S)
    assert (nak.expected, nak.reason) == (4, Code.BAD_FRAME)
    link.seq = 4
    st = link.status()
    assert st.crc_errors == 2 and st.frame_errors == 1
    # AHEAD: a lost frame
    link.write(P.encode(P.QueryStatus(), 9))
    nak = link.event(P.Nak, timeout=HANG_S)
    assert (nak.expected, nak.reason) == (5, Code.OUT_OF_ORDER)
    assert link.status().status.rx_count == link.tx_count


def test_duplicate_frames_not_executed_twice(board: SimavrBoard, link: Link) -> None:
    link.ready()
    before = board.steps()
    (msg,) = P.pack_segments(0, np.array([[100, -50, 0, 0, 0, 0]]), np.array([20_000]), 0)
    seq = link.seq
    a1 = link.ack(msg, seq)
    a2 = link.ack(msg, seq)  # the same frame again: a DUPLICATE, remembered result
    assert a1.code == a2.code == Code.OK
    link.seq = (seq + 1) & 0xFF
    link.wait_state(State.IDLE)
    assert moved(board, before) == [100, -50, 0, 0, 0, 0]
    st = link.status()
    assert st.duplicates == 1 and st.next_index == 1
    # a duplicate of a refused action gets the same refusal back
    seq = link.seq
    r1 = link.ack(P.Configure(9, bytes(21)), seq)
    r2 = link.ack(P.Configure(9, bytes(21)), seq)
    assert (r1.code, r1.detail) == (r2.code, r2.detail)


# --------------------------------------------------------------------------------------------
# motion


def test_segments_exact_steps(board: SimavrBoard, link: Link) -> None:
    link.ready()
    rows = [
        ([120, -80, 40, 0, 7, -3], 20_000, SegFlags.CHAIN),
        ([-30, 200, -40, 11, 0, 3], 15_000, SegFlags.CHAIN),
        ([0, 0, 0, 0, 0, 0], 5_000, SegFlags.CHAIN),  # a dwell
        ([1, -1, 1, -1, 1, -1], 1_000, SegFlags.CHAIN),
        ([500, 499, -498, 250, -1, 0], 40_000, 0),
        ([-7, 0, 0, 0, 0, 9], 3_000, 0),
    ]
    before = board.steps()
    ack = send_segments(link, 0, rows)
    assert ack.status.state == State.RUNNING
    link.event(P.Progress, pred=lambda e: e.status.state == State.IDLE and e.status.done == 6)
    total = [sum(r[0][j] for r in rows) for j in range(6)]
    assert moved(board, before) == total
    pos = link.position()
    assert list(pos.steps) == [MID + t for t in total]
    st = link.status()
    assert st.status.done == 6 and st.next_index == 6 and st.status.state == State.IDLE
    t = board.timing()
    assert t["min_pulse"] >= 40  # >= 2.5 us at 16 MHz
    assert t["min_dir_setup"] >= 16 * 15


def test_segment_checks(link: Link) -> None:
    link.hello()
    one = P.pack_segments(0, np.array([[10, 0, 0, 0, 0, 0]]), np.array([10_000]), 0)[0]
    assert link.ack(one).code == Code.NOT_CONFIGURED
    cfg = make_config()
    link.configure(cfg)
    assert link.ack(one).code == Code.MOTORS_DISABLED
    link.ok(P.Enable(True, cfg.hash()))
    a = link.ack(one)
    assert (a.code, a.detail) == (Code.NOT_HOMED, 0x3F)
    link.ok(P.SetPosition(0x3F, (5, MID, MID, MID, MID, MAX_STEPS - 5)))
    wrong = P.pack_segments(3, np.array([[10, 0, 0, 0, 0, 0]]), np.array([10_000]), 0)[0]
    a = link.ack(wrong)
    assert (a.code, a.detail) == (Code.SEGMENT_INDEX, 0)

    def rec(steps: list[int], dur: int, flags: int) -> P.Segments:
        return P.Segments(0, struct.pack("<6hHB", *steps, dur, flags))

    cases = [
        (rec([0] * 6, 0, 0), Code.BAD_ARGUMENT, 0x0F),
        (rec([0] * 6, 100, 4), Code.BAD_ARGUMENT, 0x0F),
        (rec([0, 0, 201, 0, 0, 0], 10_000, 0), Code.TOO_FAST, 2),  # 20100 steps/s
        (rec([0, 0, 0, 0, 0, 6], 10_000, 0), Code.SOFT_LIMIT, 5),
        (rec([-6, 0, 0, 0, 0, 0], 10_000, 0), Code.SOFT_LIMIT, 0),
    ]
    for m, code, detail in cases:
        a = link.ack(m)
        assert (a.code, a.detail) == (code, detail), m
    # exactly at the rate limit is accepted
    link.ok(rec([0, 0, 200, 0, 0, 0], 10_000, 0))
    link.wait_state(State.IDLE)
    # all or nothing: segment 1 of the frame breaks the soft limit
    frame = P.Segments(
        1,
        struct.pack("<6hHB", -3, 0, 0, 0, 0, 0, 1000, 0)
        + struct.pack("<6hHB", -3, 0, 0, 0, 0, 0, 1000, 0),
    )
    a = link.ack(frame)
    assert (a.code, a.detail) == (Code.SOFT_LIMIT, 0x10)
    assert link.status().next_index == 1


def test_queue_underrun(board: SimavrBoard, link: Link) -> None:
    link.ready()
    rows = [([50, 0, -50, 0, 0, 0], 10_000, SegFlags.CHAIN)] * 3
    before = board.steps()
    send_segments(link, 0, rows)
    alarm = link.event(P.AlarmEvent)
    assert alarm.code == Code.QUEUE_UNDERRUN and alarm.segment_index == 3
    assert moved(board, before) == [150, 0, -150, 0, 0, 0]
    assert list(alarm.steps) == [MID + 150, MID, MID - 150, MID, MID, MID]
    st = link.status()
    assert st.status.state == State.HALTED and st.status.halt_code == Code.QUEUE_UNDERRUN
    one = P.pack_segments(3, np.array([[1, 0, 0, 0, 0, 0]]), np.array([1000]), 0)[0]
    assert link.ack(one).code == Code.HALTED
    link.ok(P.Clear())
    assert link.status().status.state == State.IDLE


def test_stop_byte_mid_stream(rt_board: SimavrBoard, rt_link: Link) -> None:
    board, link = rt_board, rt_link
    link.ready()
    rows = [([600, -600, 600, -600, 600, -600], 60_000, SegFlags.CHAIN)] * 8 + [
        ([1, 0, 0, 0, 0, 0], 1000, 0)
    ]
    before = board.steps()
    steps, dur, fl = segs(rows)
    frames = P.pack_segments(0, steps, dur, fl)
    # the STOP byte goes out in the middle of the second frame
    f1 = P.encode(frames[0], link.seq)
    f2 = P.encode(frames[1], link.seq + 1)
    link.write(f1)
    wait_moving(board, before, 0)  # the first frame's segments are running
    link.write(f2[:20] + b"\x18" + f2[20:])
    alarm = link.event(P.AlarmEvent)
    assert alarm.code == Code.STOPPED
    a1 = link.reply(link.seq)
    a2 = link.reply(link.seq + 1)  # the frame around the STOP byte is intact: HALTED
    link.seq += 2
    assert isinstance(a1, P.Ack) and a1.code == Code.OK
    assert isinstance(a2, P.Ack) and a2.code == Code.HALTED
    m1 = moved(board, before)
    wait_sim(board, 0.1)
    assert moved(board, before) == m1  # motion halted at once, and stays halted
    assert 0 < abs(m1[0]) < 600 * 8
    assert list(link.position().steps) == [MID + d for d in m1]
    assert list(alarm.steps) == [MID + d for d in m1]
    # a STOP while HALTED is ignored; in IDLE it halts with STOPPED
    link.write(b"\x18")
    link.ok(P.Clear())
    link.write(b"\x18")
    alarm = link.event(P.AlarmEvent)
    assert alarm.code == Code.STOPPED
    assert link.status().status.state == State.HALTED


# --------------------------------------------------------------------------------------------
# probing


def test_probe_latch(board: SimavrBoard, link: Link) -> None:
    link.ready()
    rows = [
        ([40, -20, 10, 0, 0, 0], 10_000, SegFlags.CHAIN),
        ([300, -150, 75, 30, -30, 1], 60_000, SegFlags.PROBE | SegFlags.CHAIN),
        ([300, -150, 75, 30, -30, 1], 60_000, SegFlags.PROBE),
    ]
    start = board.steps()
    board.probe_at(1, start[0] + 40 + 377)
    send_segments(link, 0, rows)
    ev = link.event(P.ProbeEvent)
    assert ev.result == Code.PROBE_CONTACT and ev.segment_index == 2
    fired = board.probe_at_result()
    assert fired is not None
    rig_at_edge = [c - s for c, s in zip(fired[1], start, strict=True)]
    assert [v - MID for v in ev.steps] == rig_at_edge
    assert rig_at_edge[0] == 40 + 377
    # no pulse after the latch: the final position equals the latched counts
    assert moved(board, start) == rig_at_edge
    assert link.position().steps == ev.steps
    probe = link.request(P.QueryProbe())
    assert isinstance(probe, P.ProbeReply) and probe.count == 1 and probe.steps == ev.steps
    edge, latch = board.latch()
    assert 0 < latch - edge < 16 * 50  # latched within 50 us of the edge
    st = link.status()
    assert st.status.state == State.HALTED and st.status.halt_code == Code.PROBE_CONTACT
    assert st.status.done == st.next_index == 3


def test_probe_already_triggered(board: SimavrBoard, link: Link) -> None:
    link.ready()
    board.set_probe(True)
    before = board.steps()
    rows = [
        ([20, 0, 0, 0, 0, 0], 5_000, SegFlags.CHAIN),
        ([50, 0, 0, 0, 0, 0], 20_000, SegFlags.PROBE),
    ]
    send_segments(link, 0, rows)
    ev = link.event(P.ProbeEvent)
    assert ev.result == Code.PROBE_ALREADY_TRIGGERED and ev.segment_index == 1
    assert moved(board, before) == [20, 0, 0, 0, 0, 0]
    assert ev.steps == (MID + 20,) + (MID,) * 5
    board.set_probe(False)


def test_probe_no_contact(board: SimavrBoard, link: Link) -> None:
    link.ready()
    before = board.steps()
    rows = [
        ([60, 0, -60, 0, 0, 0], 20_000, SegFlags.PROBE | SegFlags.CHAIN),
        ([60, 0, -60, 0, 0, 0], 20_000, SegFlags.PROBE | SegFlags.CHAIN),
        ([0, 30, 0, 0, 0, 0], 20_000, 0),  # not a PROBE segment: the run ended before it
    ]
    send_segments(link, 0, rows)
    ev = link.event(P.ProbeEvent)
    assert ev.result == Code.PROBE_NO_CONTACT and ev.segment_index == 1
    assert moved(board, before) == [120, 0, -120, 0, 0, 0]
    st = link.status()
    assert st.status.halt_code == Code.PROBE_NO_CONTACT and st.status.done == 3


def test_probe_unexpected(board: SimavrBoard, link: Link) -> None:
    link.ready()
    start = board.steps()
    board.probe_at(2, start[1] - 111)
    send_segments(link, 0, [([0, -200, 0, 0, 0, 0], 60_000, 0)])  # below home_fast_rate
    ev = link.event(P.ProbeEvent)
    assert ev.result == Code.PROBE_UNEXPECTED and ev.segment_index == 0
    fired = board.probe_at_result()
    assert fired is not None
    assert [c - s for c, s in zip(fired[1], start, strict=True)] == [v - MID for v in ev.steps]
    assert ev.steps[1] == MID - 111
    link.ok(P.Clear())
    # a move that starts with the stylus still deflected is allowed (retract)
    before = board.steps()
    link.ok(P.pack_segments(1, np.array([[0, 100, 0, 0, 0, 0]]), np.array([20_000]), 0)[0])
    link.wait_state(State.IDLE)
    assert moved(board, before) == [0, 100, 0, 0, 0, 0]


# --------------------------------------------------------------------------------------------
# homing, limits, E-stop


def test_homing(board: SimavrBoard, link: Link) -> None:
    link.hello()
    cfg = make_config()
    link.configure(cfg)
    link.ok(P.Enable(True, cfg.hash()))
    # switches 300 steps from the start: J3 and J6 at +300 (home to max), the others at -300;
    # J1's switch is already active at the start (phase 1: move off it first)
    board.limit_below(1, 0)
    for j in (2, 4, 5):
        board.limit_below(j, -300)
    for j in (3, 6):
        board.limit_above(j, 300)
    a = link.ok(P.Home.sequence(0x01, 0x3E))
    assert a.status.state == State.HOMING
    ev = link.event(P.HomedEvent, timeout=HANG_S)
    assert ev.referenced == 0x3F and ev.status.state == State.IDLE
    assert ev.status.flags & StatusFlags.HOMED
    pos = link.position().steps
    rig = board.steps()
    switch = [0, -300, 300, -300, -300, 300]
    home = [0, 0, MAX_STEPS, 0, 0, MAX_STEPS]
    for j in range(6):
        # the firmware's position is the rig's, shifted so the switch point is home_steps
        assert abs((pos[j] - rig[j]) - (home[j] - switch[j])) <= 1, (j, pos, rig)
        # ends one back-off off the switch
        off = 50 if home[j] == 0 else -50
        assert abs(pos[j] - (home[j] + off)) <= 2, (j, pos)
    st = link.status()
    assert st.limits == 0 and st.referenced == 0x3F


def test_homing_failures(board: SimavrBoard, link: Link) -> None:
    link.hello()
    cfg = make_config(travel=400)
    link.configure(cfg)
    link.ok(P.Enable(True, cfg.hash()))
    assert link.ack(P.Home((0, 1, 0, 0, 0, 0))).detail == 0
    assert link.ack(P.Home((1, 1, 0, 0, 0, 0))).detail == 1
    assert link.ack(P.Home((1, 0, 2, 0, 0, 0))).detail == 2
    assert link.ack(P.Home((0x41, 0, 0, 0, 0, 0))).code == Code.BAD_ARGUMENT
    # phase 2: no switch within home_max_travel
    before = board.steps()
    link.ok(P.Home.sequence(0x02))
    alarm = link.event(P.AlarmEvent)
    assert (alarm.code, alarm.detail) == (Code.HOMING_FAILED, 0x21)
    assert moved(board, before)[1] == -400
    link.ok(P.Clear())
    # phase 1: a stuck switch
    board.set_limit(1, True)
    wait_sim(board, 0.05)  # past the debounce
    link.ok(P.Home.sequence(0x01))
    alarm = link.event(P.AlarmEvent)
    assert (alarm.code, alarm.detail) == (Code.HOMING_FAILED, 0x10)


def test_limit_hit(board: SimavrBoard, link: Link) -> None:
    link.ready()
    start = board.steps()
    board.limit_above(4, start[3] + 100)
    send_segments(link, 0, [([0, 0, 0, 400, 0, 0], 40_000, 0)])
    alarm = link.event(P.AlarmEvent)
    assert (alarm.code, alarm.detail) == (Code.LIMIT_HIT, 3)
    d = moved(board, start)[3]
    assert 100 <= d <= 100 + 10 * 4  # stopped within the debounce time (+1 ms) at 10 k/s
    assert link.status().limits == 0x08


def test_limit_debounce(rt_board: SimavrBoard, rt_link: Link) -> None:
    """Noise shorter than limit_debounce_ms (3 ms) is ignored while moving; a longer pulse is a
    LIMIT_HIT."""
    board, link = rt_board, rt_link
    link.ready()
    before = board.steps()
    send_segments(
        link, 0, [([0, 0, 0, 0, 600, 0], 60_000, SegFlags.CHAIN)] * 3 + [([0] * 6, 100, 0)]
    )
    wait_moving(board, before, 4)
    for _ in range(3):
        board.limit_glitch(5, 16 * 1500)  # 1.5 ms
        wait_sim(board, 0.01)
    link.event(P.Progress, timeout=HANG_S, pred=lambda e: e.status.state == State.IDLE)
    assert moved(board, before)[4] == 1800
    assert not [e for e in link.events if isinstance(e, P.AlarmEvent)]
    before = board.steps()
    send_segments(
        link, 4, [([0, 0, 0, 0, -450, 0], 60_000, SegFlags.CHAIN)] * 3 + [([0] * 6, 100, 0)]
    )
    wait_moving(board, before, 4)
    board.limit_glitch(5, 16 * 6000)  # 6 ms
    alarm = link.event(P.AlarmEvent)
    assert (alarm.code, alarm.detail) == (Code.LIMIT_HIT, 4)


def test_watchdog(board: SimavrBoard, link: Link) -> None:
    cfg = make_config()
    g = P.GlobalConfig(limit_debounce_ms=3, watchdog_ms=30, probe_rearm_ms=20)
    link.ready(P.BoardConfig(cfg.joints, g))
    before = board.steps()
    send_segments(link, 0, [([300, 0, 0, 0, 0, 0], 60_000, 0)])
    alarm = link.event(P.AlarmEvent)  # no frame for 30 ms while moving
    assert alarm.code == Code.WATCHDOG
    assert 0 < moved(board, before)[0] < 300


def test_estop(rt_board: SimavrBoard, rt_link: Link) -> None:
    board, link = rt_board, rt_link
    link.ready(make_config(flags=int(P.GlobalFlags.ESTOP_PRESENT)))
    before = board.steps()
    send_segments(
        link, 0, [([500, 0, 0, 0, 0, 0], 50_000, SegFlags.CHAIN)] * 3 + [([0] * 6, 100, 0)]
    )
    wait_moving(board, before, 0)
    board.set_estop(True)
    alarm = link.event(P.AlarmEvent)
    assert alarm.code == Code.ESTOP
    assert 0 < moved(board, before)[0] < 1500  # stopped mid-move
    st = link.status()
    assert st.status.flags & StatusFlags.ESTOP and not st.status.flags & StatusFlags.ENABLED
    assert st.referenced == 0
    assert board.enable_pin() == 1  # drivers disabled (enable active low)
    assert link.ack(P.Clear()).code == Code.CLEAR_REFUSED
    board.set_estop(False)
    wait_sim(board, 0.01)  # past the debounce
    link.ok(P.Clear())


def test_disable_while_moving(rt_link: Link) -> None:
    link = rt_link
    link.ready()
    send_segments(
        link, 0, [([800, 0, 0, 0, 0, 0], 60_000, SegFlags.CHAIN)] * 3 + [([0] * 6, 100, 0)]
    )
    a = link.ok(P.Enable(False))
    assert not a.status.flags & StatusFlags.ENABLED
    alarm = link.event(P.AlarmEvent)
    assert alarm.code == Code.DISABLED_WHILE_MOVING
    assert link.status().referenced == 0


# --------------------------------------------------------------------------------------------
# streaming


def test_full_speed_stream() -> None:
    """400 short segments, 4 per frame, sent as fast as the flow control allows (the 115200 baud
    link is the bottleneck), in real time: no NAK, no receive overflow, no framing error, exact
    pin-counted step totals. The link rate of docs/protocol.md section 15 depends on how the
    host keeps up, so benchmarks/bench_firmware.py measures it, not this test.

    The segments are not chained (a host stall on this shared machine then only pauses the
    arm); chained streaming is covered by test_segments_exact_steps and the benchmark.
    """
    with SimavrBoard(realtime=True) as board:
        lk = Link(board.port)
        try:
            lk.event(P.Boot, timeout=HANG_S)
            lk.ready()
            rng = np.random.default_rng(5)
            n = 400
            steps = rng.integers(-10, 11, size=(n, 6))
            steps -= np.round(steps.mean(axis=0)).astype(np.int64)  # stay near the middle
            dur = np.full(n, 1000)
            fl = np.zeros(n, dtype=np.int64)
            before = board.steps()
            assert lk.stream(steps, dur, fl) == n // 4
            lk.event(P.Progress, timeout=HANG_S, pred=lambda e: e.status.done == n)
            assert not [e for e in lk.events if isinstance(e, P.Nak | P.AlarmEvent)]
            assert moved(board, before) == list(steps.sum(axis=0))
            st = lk.status()
            assert st.rx_overflows == 0 and st.crc_errors == 0 and st.frame_errors == 0
            assert st.status.state == State.IDLE and st.next_index == n
        finally:
            lk.close()


def test_home_switches_fixture() -> None:
    """``SimavrBoard(home_switches=True)``: a host that homes finds a switch on every joint, and
    afterwards the firmware's positions are the pin counts plus home_steps."""
    with SimavrBoard(home_switches=True) as board:
        lk = Link(board.port)
        try:
            lk.event(P.Boot, timeout=HANG_S)
            lk.hello()
            cfg = make_config()
            lk.configure(cfg)
            lk.ok(P.Enable(True, cfg.hash()))
            lk.ok(P.Home.sequence(0x3F))
            lk.event(P.HomedEvent, timeout=HANG_S)
            pos = lk.position().steps
            rig = board.steps()
            home = [0, 0, MAX_STEPS, 0, 0, MAX_STEPS]
            assert all(abs(p - r - h) <= 1 for p, r, h in zip(pos, rig, home, strict=True))
        finally:
            lk.close()


# --------------------------------------------------------------------------------------------
# the command line


def test_cli_firmware_build_reports_sizes() -> None:
    from click.testing import CliRunner

    from aracmm.cli import main_group

    r = CliRunner().invoke(main_group, ["firmware", "build", "--json"])
    assert r.exit_code == 0, r.output
    out = json.loads(r.output)
    assert out["elf"].endswith("aracmm_mega.elf") and out["hex"].endswith("aracmm_mega.hex")
    assert 0 < out["flash_bytes"] < 64 * 1024
    assert out["stack_bytes"] >= 2048 and out["ram_bytes"] + out["stack_bytes"] == 8192


def test_cli_firmware_errors(monkeypatch: pytest.MonkeyPatch) -> None:
    from click.testing import CliRunner

    from aracmm.cli import firmware as F
    from aracmm.cli import main_group

    runner = CliRunner()
    r = runner.invoke(main_group, ["firmware", "flash", "--port", "/dev/no-such-port"])
    assert r.exit_code == 2 and "/dev/no-such-port does not exist" in r.output
    real_which = F.shutil.which
    for tool in ("make", "avr-gcc", "avrdude"):
        monkeypatch.setattr(
            F.shutil, "which", lambda t, _m=tool: None if t == _m else real_which(t)
        )
        args = ["firmware", "flash", "--port", "/dev/null"] if tool == "avrdude" else []
        r = runner.invoke(main_group, args or ["firmware", "build"])
        assert r.exit_code == 2, r.output
        assert f"{tool} not found" in r.output and "apt-get install" in r.output
    monkeypatch.setattr(F, "ARDUINO_MK", Path("/nonexistent/Arduino.mk"))
    monkeypatch.setattr(F.shutil, "which", real_which)
    r = runner.invoke(main_group, ["firmware", "build"])
    assert r.exit_code == 2 and "arduino-mk not found" in r.output
