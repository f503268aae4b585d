"""The simulated board on its own: conformance with the spec's worked example, the virtual
clock, stepping, the error model's lost steps, the faults only the simulator can provoke, the
``sim://`` URL and ``aracmm sim --pty``."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import serial
from click.testing import CliRunner

from aracmm import kinematics as K
from aracmm import motion
from aracmm.cli import main_group
from aracmm.config import load_model
from aracmm.errors import AracmmError, ConfigError
from aracmm.link import errors as E
from aracmm.link import protocol as P
from aracmm.link.arm import Arm
from aracmm.link.protocol import Code, State
from aracmm.sim.board import SimBoard
from aracmm.sim.port import SimPortError, parse_sim_url, register
from aracmm.sim.world import empty_world

ROOT = Path(__file__).resolve().parent.parent
DOC = (ROOT / "docs" / "protocol.md").read_text()


def vector(name: str) -> bytes:
    m = re.search(rf"<!-- vector: {name} -->\s*```\s*([0-9A-F ]+?)\s*```", DOC)
    assert m, name
    return bytes.fromhex(m.group(1))


def frames(board: SimBoard) -> list[bytes]:
    return board.take_output()


# ------------------------------------------------------------------------------ conformance


def test_worked_example_byte_for_byte():
    """Section 17, steps 1-9, replayed against the simulator: every board frame must be the
    document's vector exactly (status blocks, counters, detail bytes)."""
    board = SimBoard(load_model(), empty_world(), boot_id=7, reset_cause=2)
    assert frames(board) == [vector("boot")]
    board.idle(1_523_000)
    board.receive(vector("hello"))
    assert frames(board) == [vector("hello_reply")]
    board.receive(vector("config0"))
    assert frames(board) == [vector("config0_ack")]
    # parts 1..5 as BoardConfig.from_model encodes them (the vectors show 1 and 5)
    msgs = P.BoardConfig.from_model(load_model()).messages()
    for seq, m in zip(range(2, 7), msgs[1:6], strict=True):
        wire = P.encode(m, seq)
        if seq == 2:
            assert wire == vector("config1")
        if seq == 6:
            assert wire == vector("config5")
        board.receive(wire)
        (ack,) = frames(board)
        assert P.decode(ack)[0][1].code is Code.OK  # type: ignore[attr-defined]
    board.receive(vector("config6"))
    assert frames(board) == [vector("config6_ack")]
    board.receive(vector("enable"))
    assert frames(board) == [vector("enable_ack")]
    board.receive(vector("home"))
    assert frames(board) == [vector("home_ack")]
    board.advance()
    assert frames(board) == [vector("homed")]
    assert tuple(board.pos) == (500, 500, 7484, 500, 500, 5820)
    board.receive(vector("segments"))
    assert frames(board) == [vector("segments_ack")]


def test_nak_reasons_and_rx_overflow():
    board = SimBoard(load_model(), empty_world())
    frames(board)
    board.receive(P.encode(P.Hello(), 0))
    frames(board)
    good = P.encode(P.QueryStatus(), 1)
    bad_crc = good[:-3] + bytes([good[-3] ^ 0x01]) + good[-2:]
    board.receive(bad_crc)
    (nak,) = frames(board)
    msg = P.decode(nak)[0][1]
    assert isinstance(msg, P.Nak) and msg.reason is Code.BAD_CRC and msg.expected == 1
    board.receive(good)  # re-arms the NAK
    frames(board)
    board.receive(b"\x7e\x05\x02\x03\x7e")  # LEN does not match: malformed
    msg = P.decode(frames(board)[0])[0][1]
    assert isinstance(msg, P.Nak) and msg.reason is Code.BAD_FRAME
    board.receive(P.encode(P.QueryStatus(), 2))
    frames(board)
    board.receive(P.encode(P.QueryStatus(), 9))  # 3..8 lost: ahead
    msg = P.decode(frames(board)[0])[0][1]
    assert isinstance(msg, P.Nak) and msg.reason is Code.OUT_OF_ORDER and msg.expected == 3
    # more than the 256-byte receive ring in one go: the excess is lost and reported
    board.receive(P.encode(P.QueryStatus(), 3))
    frames(board)
    blob = b"".join(P.encode(P.Ping(k), 4 + k) for k in range(30))  # 330 bytes
    board.receive(blob)
    board.receive(P.encode(P.Ping(99), 40))  # closes the truncated frame: dropped, NAKed
    out = [P.decode(f)[0][1] for f in frames(board)]
    naks = [m for m in out if isinstance(m, P.Nak)]
    assert naks and naks[0].reason is Code.RX_OVERFLOW
    assert board.rx_overflows == len(blob) - 256
    for code in (Code.BAD_CRC, Code.BAD_FRAME, Code.OUT_OF_ORDER, Code.RX_OVERFLOW):
        exc = E.error_for(code)
        assert isinstance(exc, E.FrameError) and code.message in str(exc)


# ------------------------------------------------------------------------------ motion


def _homed_arm(url: str = "sim://?world=table") -> Arm:
    arm = Arm(url)
    arm.enable()
    arm.home()
    return arm


def test_virtual_clock_and_bresenham_steps():
    arm = _homed_arm()
    board = arm.port.board  # type: ignore[attr-defined]
    start = arm.position()
    n = 500
    steps = np.tile([[7, 3, -5, 0, 2, -1]], (n, 1))
    plan = motion.SegmentPlan(start, steps, np.full(n, 20_000), np.zeros(n, np.uint8))
    # the clock also runs with the wall clock while nothing moves (before the first segment
    # is queued, after the last): that part, however long a loaded host takes, is counted
    # apart
    waited = [0.0]
    idle = board.idle

    def counting(dt_us: float) -> None:
        if not board.moving and dt_us > 0:
            waited[0] += dt_us * 1e-6
        idle(dt_us)

    board.idle = counting
    t0 = board.stats.sim_time_us
    arm.run(plan)
    sim = (board.stats.sim_time_us - t0) * 1e-6
    del board.idle
    # 500 x 20 ms of simulated motion (how much faster than real time that runs is
    # benchmarks/bench_wallclock.py's figure, not a test's)
    assert sim - waited[0] == pytest.approx(10.0, abs=1e-6)
    assert board.stats.steps_issued >= n * 18
    # the step states of a queued segment are the reference Bresenham schedule
    seg_steps = np.array([[9, -4, 0, 3, 0, 1]])
    board.queue.clear()
    board.receive(b"")
    nxt = arm.status().next_index
    pos = arm.position()
    arm.transact(P.Segments.from_arrays(nxt, seg_steps, 60_000))
    seg = board.queue[0]
    board._lookahead()
    ref = pos + P.bresenham_offsets(seg_steps[0], np.arange(1, 10))
    assert np.array_equal(seg.states, ref)
    arm._next_index = (nxt + 1) & 0xFFFF
    arm.wait_idle()
    assert np.array_equal(arm.position(), pos + seg_steps[0])


def test_hard_probe_loses_steps_in_the_realistic_world():
    arm = _homed_arm("sim://?world=table&errors=realistic&seed=3&homing_seed=3")
    board = arm.port.board  # type: ignore[attr-defined]

    def pose(z):
        from aracmm import transforms as tf

        return tf.approach_poses(np.array([[300.0, 0.0, z]]), np.array([[0.0, 0.0, -1.0]]))[0]

    r = K.ik(arm.kin, pose(20.0)[None], near=arm.kin.q_rest)
    arm.run(motion.plan_joint_move(arm.model, arm.joints_rad(), r.joints[0]))
    slow = motion.plan_line(arm.model, arm.joints_rad(), pose(-4.0), probe=True, speed_mm_s=5.0)
    arm.probe(slow)
    assert not board.true_arm.lost.any()  # 5 mm/s stops within the overtravel
    arm.run(motion.plan_line(arm.model, arm.joints_rad(), pose(20.0)))
    fast = motion.plan_line(arm.model, arm.joints_rad(), pose(-4.0), probe=True, speed_mm_s=80.0)
    arm.probe(fast)
    assert board.true_arm.lost.any()  # 80 mm/s: v^2 / 2a = 8 mm > 2 mm of overtravel
    # the board's counters still say where it thinks it is; the true tip is elsewhere
    nominal = K.fk(arm.kin, arm.joints_rad()[None])[0][:3, 3]
    assert np.linalg.norm(board.tip_now() - nominal) > 0.5


def test_estop_clear_refused_and_internal_alarm():
    arm = _homed_arm()
    board = arm.port.board  # type: ignore[attr-defined]
    board.set_estop(True)
    with pytest.raises(E.ClearRefusedError) as ei:
        arm.clear()
    assert Code.CLEAR_REFUSED.message in str(ei.value)
    assert arm.status().halt_code is Code.ESTOP
    assert arm.alarms[-1].code is Code.ESTOP
    assert Code.ESTOP.message in str(E.error_for(Code.ESTOP))
    board.set_estop(False)
    arm.clear()
    assert not arm.status().homed  # the E-stop cleared every reference
    arm.enable()
    arm.home()

    def fault(done: int, total: int) -> None:
        if done >= 3 and board.state is State.RUNNING:
            board.inject_alarm(Code.INTERNAL)  # e.g. a step-timer overrun, mid-plan

    plan = motion.SegmentPlan(
        arm.position(), np.ones((40, 6), int), np.full(40, 10_000), np.zeros(40, np.uint8)
    )
    with pytest.raises(E.FirmwareInternalError) as ei2:
        arm.run(plan, progress=fault)
    assert Code.INTERNAL.message in str(ei2.value) and "0x4B" in str(ei2.value)
    with pytest.raises(E.HaltedError):  # a halt from before the plan: refused, not ignored
        arm.run(motion.SegmentPlan(arm.position(), [[1, 0, 0, 0, 0, 0]], [10_000], [0]))


def test_dtr_reset_is_detected():
    arm = _homed_arm()
    arm.port.dtr = False
    arm.port.dtr = True  # the Mega's auto-reset
    with pytest.raises(E.BoardResetError, match="restarted"):
        arm.status()
    with Arm("sim://?world=table") as fresh:
        assert fresh.info is not None and fresh.info.reset_seen


# ------------------------------------------------------------------------------ the URL


@pytest.mark.parametrize(
    ("url", "exc", "text"),
    [
        ("sim://?bogus=1", SimPortError, "no parameter 'bogus'"),
        ("sim://?drop=2", SimPortError, "not in 0..1"),
        ("sim://?seed=x", SimPortError, "not a number"),
        ("sim://?broken_switch=J9", SimPortError, "joint list"),
        ("sim://?world=nowhere", ConfigError, "no such world file"),
        ("sim://?errors=awful", ConfigError, "unknown error preset"),
    ],
)
def test_bad_sim_urls(url, exc, text):
    with pytest.raises(exc, match=text):
        Arm(url)
    result = CliRunner().invoke(main_group, ["status", "--port", url])
    assert result.exit_code == 2
    assert text in result.output and "Traceback" not in result.output
    assert issubclass(exc, AracmmError)


def test_url_options_and_serial_for_url():
    o = parse_sim_url("sim://sphere?errors=realistic&seed=4&corrupt=0.5&queue=8")
    assert (o.world, o.errors, o.seed, o.queue, o.faults.corrupt) == (
        "sphere",
        "realistic",
        4,
        8,
        0.5,
    )
    port = serial.serial_for_url("sim://?world=table")
    assert port.read(64).startswith(b"\x7e\x0c\x00\xc0")  # BOOT on open
    port.close()


def test_register_is_idempotent_and_the_link_imports_no_simulator():
    register()
    register()  # conftest registered already: still one entry
    assert serial.protocol_handler_packages.count("aracmm.sim") == 1
    code = (
        "import sys, aracmm.link, aracmm.link.arm, aracmm.link.transport\n"
        "print(sorted(m for m in sys.modules if m.startswith('aracmm.sim')))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"


def test_an_unregistered_sim_url_says_how_to_register():
    code = (
        "from aracmm.link.arm import Arm, PortOpenError\n"
        "try:\n    Arm('sim://?world=table')\n"
        "except PortOpenError as exc:\n    print(exc)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert "aracmm.sim.port.register()" in out.stdout


def test_unknown_device_is_one_line():
    result = CliRunner().invoke(main_group, ["status", "--port", "/dev/nonexistent-tty"])
    assert result.exit_code == 2
    assert "cannot open port" in result.output and len(result.output.strip().splitlines()) == 1


# ------------------------------------------------------------------------------ the CLI


def test_cli_status_and_home_json():
    import json

    r = CliRunner().invoke(main_group, ["status", "--port", "sim://?world=table", "--json"])
    assert r.exit_code == 0, r.output
    d = json.loads(r.output)
    assert d["firmware"] == "1.0.0" and d["state"] == "IDLE" and not d["homed"]
    assert set(d["link"]) >= {"frames_sent", "resends", "crc_errors", "rtt_mean_ms"}
    r = CliRunner().invoke(main_group, ["home", "--port", "sim://?world=table", "--json"])
    assert r.exit_code == 0, r.output
    d = json.loads(r.output)
    rest = np.degrees(load_model().kinematics.q_rest)
    assert np.allclose(d["joints_deg"], rest, atol=0.05)


def test_spy_url_traces_a_pty(tmp_path, monkeypatch):
    from aracmm.sim.port import make_link
    from aracmm.sim.pty import PtyServer

    waits: list[float] = []
    real_wait = Arm._wait_boot

    def wait_boot(self, timeout_s):
        waits.append(timeout_s)
        return real_wait(self, timeout_s)

    monkeypatch.setattr(Arm, "_wait_boot", wait_boot)
    trace = tmp_path / "spy.txt"
    with PtyServer(make_link(parse_sim_url("sim://table"))) as server:
        with Arm(f"spy://{server.path}?file={trace}") as arm:
            assert arm.status().state is State.IDLE
    assert waits == [0.0]  # a pty cannot reset the board: no BOOT wait
    assert "7E" in trace.read_text().upper()


def test_cli_port_from_environment():
    r = CliRunner().invoke(main_group, ["status"], env={"ARACMM_PORT": "sim://?world=nowhere"})
    assert r.exit_code == 2 and "nowhere.toml: no such world file" in r.output
    r = CliRunner().invoke(main_group, ["status"], env={"ARACMM_PORT": "sim://?world=sphere"})
    assert r.exit_code == 0 and "port       sim://?world=sphere" in r.output


def test_cli_sim_pty_serves_a_real_terminal():
    proc = subprocess.Popen(
        [sys.executable, "-m", "aracmm", "sim", "--pty", "--world", "table"],
        stdout=subprocess.PIPE,
        text=True,
        cwd=ROOT,
    )
    try:
        assert proc.stdout is not None
        path = proc.stdout.readline().strip()
        assert path.startswith("/dev/pts/")
        with Arm(serial.Serial(path, 115200, timeout=0.01)) as arm:
            arm.enable()
            assert tuple(arm.home()) == (500, 500, 7484, 500, 500, 5820)
        # a second host process finds the board homed (the pty server keeps it)
        with Arm(path) as again:
            st = again.status()
            assert st.homed and st.state is State.IDLE
    finally:
        proc.terminate()
        proc.wait(timeout=10)
