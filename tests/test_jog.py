"""``aracmm jog`` driven through a pseudo-terminal, keys in and screen out, against the simulator
served on another pseudo-terminal (its board in this process, so the tests see the true arm)."""

from __future__ import annotations

import os
import re
import select
import subprocess
import sys
import time
from collections.abc import Iterator

import numpy as np
import pytest

from aracmm import kinematics as K
from aracmm import transforms as tf
from aracmm.config import load_model
from aracmm.link.protocol import Code, State
from aracmm.procedures.jog import Jogger, JogState
from aracmm.sim.port import make_link, parse_sim_url
from aracmm.sim.pty import PtyServer

pytestmark = pytest.mark.skipif(sys.platform == "win32", reason="pseudo-terminals")

#: a guard against a hung child, not a timing assertion
GUARD_S = 120.0
#: the simulator on the pty runs when the host has been quiet this long (s): longer than the
#: default 1 ms, so that a host slowed down by a loaded machine still keeps the queue fed
IDLE_S = 0.02
TIP = re.compile(r"tip\s+X\s+(-?[\d.]+)\s+Y\s+(-?[\d.]+)\s+Z\s+(-?[\d.]+)")


@pytest.fixture
def sim() -> Iterator[PtyServer]:
    server = PtyServer(make_link(parse_sim_url("sim://?world=wing")), idle_s=IDLE_S)
    server.start()
    yield server
    server.stop()


def aracmm(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "aracmm", *args], capture_output=True, text=True, timeout=GUARD_S
    )


class JogSession:
    """``aracmm jog`` on a pseudo-terminal of its own."""

    def __init__(self, port: str) -> None:
        master, slave = os.openpty()
        self.fd = master
        env = {**os.environ, "TERM": "xterm", "COLUMNS": "120"}
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "aracmm", "jog", "--port", port],
            stdin=slave,
            stdout=slave,
            stderr=slave,
            env=env,
            start_new_session=True,
        )
        os.close(slave)
        self.out = ""

    def read_until(self, pattern: str) -> str:
        """Everything printed, once ``pattern`` (a regex) appears in what came after the last
        call."""
        start = len(self.out)
        deadline = time.monotonic() + GUARD_S
        while not re.search(pattern, self.out[start:]):
            if time.monotonic() > deadline:
                raise AssertionError(f"no {pattern!r} on the screen:\n{self.out[-2000:]}")
            ready, _, _ = select.select([self.fd], [], [], 0.5)
            if ready:
                try:
                    data = os.read(self.fd, 65536)
                except OSError:  # the child closed the terminal
                    data = b""
                if not data and self.proc.poll() is not None:
                    raise AssertionError(f"jog ended before {pattern!r}:\n{self.out[-2000:]}")
                self.out += data.decode("utf-8", "replace")
        return self.out[start:]

    def key(self, keys: str, expect: str) -> str:
        os.write(self.fd, keys.encode())
        return self.read_until(expect)

    def screen_tip(self, text: str) -> np.ndarray:
        """The last tip readout of ``text``."""
        found = TIP.findall(text)
        assert found, text
        return np.array([float(v) for v in found[-1]])

    def quit(self) -> str:
        tail = self.key("q", r"jog ended: .*board (\w+)")
        assert self.proc.wait(timeout=GUARD_S) == 0
        os.close(self.fd)
        return tail


def _start_at(sim: PtyServer, x: float, y: float, z: float) -> None:
    r = aracmm("move", "--to", str(x), str(y), str(z), "--joint", "--port", sim.path)
    assert r.returncode == 0, r.stderr


def test_a_10_mm_jog_moves_the_tip_10_mm_and_q_leaves_the_board_idle(sim: PtyServer) -> None:
    _start_at(sim, 300, 0, 60)
    board = sim.board
    true0 = board.tip_now().copy()
    jog = JogSession(sim.path)
    screen0 = jog.screen_tip(jog.read_until(r"last\s+ready"))
    jog.key("]", r"step 10 mm")
    after = jog.key("\x1b[C", r"last\s+\+X 10 mm")  # the right arrow
    screen1 = jog.screen_tip(after)
    # the true tip (the simulated arm, ideal world) went 10 mm along +X, to a step's resolution
    np.testing.assert_allclose(board.tip_now() - true0, [10.0, 0.0, 0.0], atol=0.1)
    np.testing.assert_allclose(screen1 - screen0, [10.0, 0.0, 0.0], atol=0.1)
    # base frame along -Y, then the tool frame: its Z points down (probe down), so +Z(tool)
    # goes down in the base frame
    jog.key("s", r"last\s+-Y 10 mm")
    jog.key("m", r"mode tool")
    before = board.tip_now().copy()
    jog.key("r", r"last\s+\+Z \(tool\) 10 mm")
    np.testing.assert_allclose(board.tip_now() - before, [0.0, 0.0, -10.0], atol=0.1)
    # continuous motion: three repeats of a held key are three chunks of 0.25 s at 10 mm/s,
    # and the arm stops when the repeats stop
    jog.key("m", r"mode joint")
    jog.key("m", r"mode base")
    jog.key("c", r"continuous on")
    before = board.tip_now().copy()
    jog.key("www", r"last\s+\+Y 2.5 mm")
    jog.key(",", r"speed level 1")  # a key after the repeats: every chunk was done before it
    # (each chunk aims from the last one's aim: no error adds up; two or four chunks would be
    # 2.5 mm off)
    np.testing.assert_allclose(board.tip_now() - before, [0.0, 7.5, 0.0], atol=0.1)
    tail = jog.quit()
    assert "board IDLE" in tail
    assert board.state is State.IDLE and not board.queue and board.enabled
    np.testing.assert_allclose(board.tip_now() - true0, [10.0, -2.5, -10.0], atol=0.1)


def test_a_jog_into_the_part_stops_at_the_contact_and_reports_it(sim: PtyServer) -> None:
    _start_at(sim, 300, 0, 40)
    board = sim.board
    jog = JogSession(sim.path)
    jog.read_until(r"last\s+ready")
    jog.key("]", r"step 10 mm")
    jog.key("f", r"last\s+-Z 10 mm")  # Z 30: free
    jog.key("f", r"last\s+-Z 10 mm")  # Z 20: free (the wing's top is below)
    text = jog.key("f", r"PROBE CONTACT.*jog away")  # Z 10 would be inside the wing
    m = re.search(r"stopped at X (-?[\d.]+) Y (-?[\d.]+) Z (-?[\d.]+)", text)
    assert m is not None
    reported = np.array([float(v) for v in m.groups()])
    true = board.tip_now()
    # it stopped on the surface, between the last free step and the step's target
    assert 10.0 < true[2] < 20.0
    np.testing.assert_allclose(reported, true, atol=0.05)
    # the ball touches the wing there: the contact query of the world at the tip radius
    assert board.world.contact.first_contact(true[None], board.r_tip + 0.05) is not None
    assert board.probe_record[0] is Code.PROBE_UNEXPECTED
    assert board.state is State.IDLE  # cleared: jogging away works at once
    jog.key("r", r"last\s+\+Z 10 mm")
    assert board.tip_now()[2] == pytest.approx(true[2] + 10.0, abs=0.1)
    assert "board IDLE" in jog.quit()
    assert board.state is State.IDLE


def _max_reach_x(y: float, z: float) -> float:
    """The largest X the probe-down tip reaches at (y, z), to 0.1 mm."""
    kin = load_model().kinematics
    lo, hi = 300.0, 900.0
    while hi - lo > 0.1:
        mid = 0.5 * (lo + hi)
        ok = K.ik(kin, tf.approach_poses(np.array([[mid, y, z]]), np.array([0, 0, -1.0]))).ok[0]
        lo, hi = (mid, hi) if ok else (lo, mid)
    return lo


def test_an_unreachable_jog_is_refused_before_any_motion(sim: PtyServer) -> None:
    x = _max_reach_x(0.0, 100.0) - 4.0  # 10 mm further is out of reach
    _start_at(sim, x, 0, 100)
    board = sim.board
    jog = JogSession(sim.path)
    jog.read_until(r"last\s+ready")
    jog.key("]", r"step 10 mm")
    pos, index, segs = board.pos.copy(), board.next_index, board.stats.segments_executed
    text = jog.key("d", r"last\s+\+X 10 mm refused, nothing moved")
    assert "out of reach" in text
    # nothing was sent: no segment queued or run, the counters where they were
    assert board.next_index == index and board.stats.segments_executed == segs
    np.testing.assert_array_equal(board.pos, pos)
    # a joint step past its limit: refused too (J2 is at about -11 deg here, its limit is 0)
    jog.key("2", r"joint mode, J2")
    jog.key("d", r"last\s+J2 \+10 deg\s")
    pos = board.pos.copy()
    jog.key("d", r"J2 \+10 deg refused, nothing moved: J2 would be at [\d.]+ deg, outside")
    np.testing.assert_array_equal(board.pos, pos)
    assert "board IDLE" in jog.quit()
    assert board.state is State.IDLE


class _FakeMachine:
    """Enough of a machine for the key handling (no arm)."""

    def __init__(self) -> None:
        self.q = np.radians([0.0, -43.0, 130.0, 0.0, 3.0, 0.0])
        self.kin = load_model().kinematics

    def joints(self) -> np.ndarray:
        return self.q.copy()

    def position(self) -> np.ndarray:
        return K.fk(self.kin, self.q[None])[0, :3, 3]


def test_keys_change_the_settings_within_their_ranges() -> None:
    jog = Jogger(_FakeMachine(), load_model())
    for k in "[[[[":
        jog.press(k)
    assert jog.state.step == 0.1
    for k in "]]]]]":
        jog.press(k)
    assert jog.state.step == 10.0
    for k in "......":
        jog.press(k)
    assert jog.state.speed_index == 3
    jog.press("c")
    assert jog.state.continuous
    assert [jog.press("m").message for _ in range(3)] == ["mode tool", "mode joint", "mode base"]
    assert jog.press("4").kind == "set" and jog.state == JogState(
        mode="joint", step_index=2, speed_index=3, joint=3, continuous=True
    )
    assert jog.press("w").kind == "refused"  # joint mode: only the X pair turns the joint
    assert jog.press("z").kind == "unknown"
    assert jog.press("q").kind == "quit"
    screen = "\n".join(jog.screen())
    assert "J4 selected" in screen and "continuous on" in screen and "q: quit" in screen


def test_keys_and_escape_sequences_are_split() -> None:
    from aracmm.cli.jog import _partial_escape, split_keys

    assert split_keys("\x1b[Ad\x1b[5~\x1bOB[\x1b") == ["up", "d", "pgup", "down", "[", "q"]
    assert split_keys("\x04") == ["q"]
    assert _partial_escape(b"d\x1b") and _partial_escape(b"\x1b[") and _partial_escape(b"\x1b[6")
    assert not _partial_escape(b"\x1b[B") and not _partial_escape(b"dd")
