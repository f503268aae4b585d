"""``aracmm move`` on the (simulated) arm: lines and joint moves, the checks before any motion,
the probe watching (an unexpected contact stops the arm and says where), searches.

The procedure runs on the lockstep simulator in this process (``sim://``); the command runs in
a child process against the simulator on a pseudo-terminal, whose board this process sees."""

from __future__ import annotations

import json
import re
import subprocess
import sys
from collections.abc import Iterator
from typing import Any

import numpy as np
import pytest
from click.testing import CliRunner

from aracmm import transforms as tf
from aracmm.cli import main_group
from aracmm.config import load_model
from aracmm.errors import AracmmError
from aracmm.link.protocol import Code, State
from aracmm.machine import ArmMachine, ensure_ready, open_arm
from aracmm.motion import MoveRefusedError
from aracmm.procedures import move as MV
from aracmm.sim.port import make_link, parse_sim_url
from aracmm.sim.pty import PtyServer

MODEL = load_model()
GUARD_S = 300.0  # a guard against a hung child, not a timing assertion
#: the simulator on the pty runs when the host has been quiet this long (s): longer than the
#: default 1 ms, so that a host slowed down by a loaded machine still keeps the queue fed
IDLE_S = 0.02


@pytest.fixture
def machine() -> Iterator[ArmMachine]:
    with open_arm("sim://?world=wing", MODEL) as arm:
        ensure_ready(arm)
        yield ArmMachine(arm)


def board(m: ArmMachine) -> Any:
    return m.arm.port.board


def go(m: ArmMachine, x: float, y: float, z: float, **kw: Any) -> MV.MoveResult:
    return MV.run_move(m, MODEL, MV.MoveSettings((x, y, z), **kw))


def test_a_joint_move_and_a_line_go_where_asked(machine: ArmMachine) -> None:
    res = go(machine, 300, 0, 60, joint=True)
    assert res.outcome == "arrived"
    np.testing.assert_allclose(board(machine).tip_now(), (300, 0, 60), atol=0.15)
    res = go(machine, 330, 20, 70, speed=20.0)
    assert res.outcome == "arrived" and res.to_dict()["error_mm"] < 0.15
    np.testing.assert_allclose(board(machine).tip_now(), (330, 20, 70), atol=0.15)
    np.testing.assert_allclose(res.xyz_mm, board(machine).tip_now(), atol=1e-6)  # ideal world
    # a joint move to a tilted tool
    rot = tf.pose(np.zeros(3), np.radians([180.0, 10.0, 180.0]))[0, :3, :3]
    go(machine, 320, 0, 80, joint=True, rotation=tuple(map(tuple, rot)))
    np.testing.assert_allclose(board(machine).tip_now(), (320, 0, 80), atol=0.15)
    assert board(machine).state is State.IDLE


def test_refused_moves_send_nothing(machine: ArmMachine) -> None:
    go(machine, 300, 0, 60, joint=True)
    b = board(machine)
    index, pos = b.next_index, b.pos.copy()
    with pytest.raises(MoveRefusedError, match="J3 would pass"):
        go(machine, 0, 300, 60)  # both ends reachable; the line in between is not
    rot = tf.pose(np.zeros(3), np.radians([180.0, 10.0, 180.0]))[0, :3, :3]
    with pytest.raises(AracmmError, match="--joint"):  # a line keeps the tool's orientation
        go(machine, 310, 0, 60, rotation=tuple(map(tuple, rot)))
    assert b.next_index == index
    np.testing.assert_array_equal(b.pos, pos)


def test_an_unexpected_contact_stops_the_arm_says_where_and_clears(machine: ArmMachine) -> None:
    go(machine, 300, 0, 40, joint=True)
    with pytest.raises(MV.UnexpectedContactError, match="unexpected probe contact") as err:
        go(machine, 300, 0, 5)  # through the wing
    b = board(machine)
    m = re.search(r"stopped at X (-?[\d.]+) Y (-?[\d.]+) Z (-?[\d.]+)", str(err.value))
    assert m is not None
    reported = np.array([float(v) for v in m.groups()])
    np.testing.assert_allclose(reported, b.tip_now(), atol=2e-3)
    assert 10.0 < reported[2] < 25.0  # on the wing's top, far above the line's end
    assert b.probe_record[0] is Code.PROBE_UNEXPECTED
    assert b.state is State.IDLE  # cleared: the next move goes
    assert go(machine, 300, 0, 40).outcome == "arrived"


def test_a_probe_search_ends_at_the_contact_or_at_the_target(machine: ArmMachine) -> None:
    go(machine, 300, 0, 40, joint=True)
    res = go(machine, 300, 0, 0, search=True, speed=5.0)
    assert res.outcome == "contact" and 10.0 < res.xyz_mm[2] < 25.0
    assert board(machine).probe_record[0] is Code.PROBE_CONTACT
    go(machine, 300, 0, 40)
    res = go(machine, 300, 0, 30, search=True, speed=5.0)
    assert res.outcome == "no_contact" and res.xyz_mm[2] == pytest.approx(30.0, abs=0.15)
    assert board(machine).state is State.IDLE


def test_the_command_moves_and_reports_a_contact() -> None:
    server = PtyServer(make_link(parse_sim_url("sim://?world=wing")), idle_s=IDLE_S)
    server.start()
    try:

        def aracmm(*args: str) -> subprocess.CompletedProcess[str]:
            return subprocess.run(
                [sys.executable, "-m", "aracmm", "move", "--to", *args, "--port", server.path],
                capture_output=True, text=True, timeout=GUARD_S,
            )  # fmt: skip

        r = aracmm("300", "0", "40", "--joint", "--json")
        assert r.returncode == 0, r.stderr
        assert json.loads(r.stdout)["outcome"] == "arrived"
        np.testing.assert_allclose(server.board.tip_now(), (300, 0, 40), atol=0.15)
        r = aracmm("300", "0", "5")
        assert r.returncode == 2 and r.stderr.startswith("aracmm: unexpected probe contact")
        assert len(r.stderr.strip().splitlines()) == 1 and "Traceback" not in r.stderr
        assert server.board.state is State.IDLE
    finally:
        server.stop()


def test_checks_come_before_the_port_is_opened() -> None:
    def move(*args: str) -> tuple[int, str]:
        r = CliRunner().invoke(main_group, ["move", "--to", *args, "--port", "/dev/no-such"])
        return r.exit_code, r.output

    code, out = move("2000", "0", "60")  # out of reach: said before the port is opened
    assert code == 2 and "cannot be reached" in out and "cannot open" not in out
    for extra, words in (
        (["--from", *"000000"], "--from is for --dry-run"),
        (["--tolerance", "0.1"], "--tolerance is for --dry-run"),
        (["--joint", "--probe"], "not with --joint"),
        (["--speed", "-1"], "--speed must be positive"),
    ):
        code, out = move("300", "0", "60", *extra)
        assert code == 2 and words in out, out
