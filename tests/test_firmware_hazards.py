"""Signal-level conformance of the aracmm_mega firmware in simavr: the hazards of issue 16.

Noise on the probe, switch and E-stop inputs (pulses of 1, 5, 20 and 100 us placed at exact
step counts by the rig's ``at`` trigger), a stuck probe, a stuck switch, moves toward an active
switch, the host vanishing mid-move, the E-stop mid-move, decelerating stops, references lost
after an abrupt stop at speed, and a safe boot. Positions are the rig's pin counts.

``ARACMM_FIRMWARE_ELF=/path/to/older.elf ARACMM_FW_BASELINE=1`` runs the module against an
older firmware with the older configuration defaults (global bytes 5..7 zero, no E-stop, no
watchdog), to see which hazards it had: every test here but the glitch tests of the switches
and the E-stop fails there (docs/firmware.md).
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Iterator

import numpy as np
import pytest
from simavr_rig import SimavrBoard, require_tools
from test_firmware import (
    HANG_S,
    MID,
    Link,
    make_config,
    moved,
    segs,
    send_segments,
    wait_moving,
    wait_sim,
)

from aracmm.link import protocol as P
from aracmm.link.protocol import Code, SegFlags, State, StatusFlags

BASELINE = bool(os.environ.get("ARACMM_FW_BASELINE"))
US = 16  # AVR cycles per microsecond
GLITCHES_US = (1, 5, 20, 100)
FAST = 4000  # make_config's home_fast_rate: the rate a joint may stop from at once


def config(**glob: object) -> P.BoardConfig:
    """make_config's joints with the host's default global part (plus ``glob``)."""
    g = dataclasses.replace(P.GlobalConfig(), **glob)  # type: ignore[arg-type]
    if BASELINE:  # what the older host sent: no E-stop, no watchdog, bytes 5..7 zero
        g = dataclasses.replace(g, probe_confirm_us=0, stop_ramp_ms=0, watchdog_ms=0)
        if "flags" not in glob:
            g = dataclasses.replace(g, flags=P.GlobalFlags(0))
    return P.BoardConfig(make_config().joints, g)


@pytest.fixture(scope="module", autouse=True)
def _tools() -> None:
    require_tools()


@pytest.fixture
def board() -> Iterator[SimavrBoard]:
    with SimavrBoard() as b:
        yield b


@pytest.fixture
def link(board: SimavrBoard) -> Iterator[Link]:
    lk = Link(board.port)
    lk.event(P.Boot, timeout=HANG_S)
    yield lk
    lk.close()


def alarms(link: Link) -> list[P.Message]:
    link.pump(0.01)
    return [e for e in link.events if isinstance(e, P.AlarmEvent | P.ProbeEvent)]


def idle(link: Link) -> None:
    link.event(P.Progress, timeout=HANG_S, pred=lambda e: e.status.state == State.IDLE)


# --------------------------------------------------------------------------------------------
# the probe


def test_probe_glitches_are_not_contacts(board: SimavrBoard, link: Link) -> None:
    """1, 5 and 20 us pulses during a probing move are discarded (the move goes on, its steps
    exact); a 100 us one is a contact, latched at its edge, no pulse after it."""
    link.ready(config())
    s0 = board.steps()[0]
    for k, us in enumerate(GLITCHES_US[:3]):
        board.at(1, s0 + 40 * (k + 1), f"probe_glitch {us * US}")
    board.at(1, s0 + 250, f"probe_glitch {100 * US}")
    rows = [([200, 0, 0, 0, 0, 0], 40_000, SegFlags.PROBE | SegFlags.CHAIN)] * 2
    send_segments(link, 0, [*rows, ([200, 0, 0, 0, 0, 0], 40_000, SegFlags.PROBE)])
    ev = link.event(P.ProbeEvent, timeout=HANG_S)
    assert ev.result == Code.PROBE_CONTACT and ev.segment_index == 1
    assert ev.steps[0] - MID == 250 == moved(board, [s0, 0, 0, 0, 0, 0])[0]


def test_probe_glitches_in_a_normal_move(board: SimavrBoard, link: Link) -> None:
    """Noise during an ordinary move is no collision; a 100 us pulse is (PROBE_UNEXPECTED)."""
    link.ready(config())
    before = board.steps()
    for k, us in enumerate(GLITCHES_US[:3]):
        board.at(2, before[1] - 30 * (k + 1), f"probe_glitch {us * US}")
    send_segments(link, 0, [([0, -300, 0, 0, 0, 0], 60_000, 0)])
    idle(link)
    assert moved(board, before)[1] == -300 and not alarms(link)
    board.at(2, before[1] - 300 - 150, f"probe_glitch {100 * US}")
    send_segments(link, 1, [([0, -300, 0, 0, 0, 0], 60_000, 0)])
    ev = link.event(P.ProbeEvent, timeout=HANG_S)
    assert ev.result == Code.PROBE_UNEXPECTED and ev.steps[1] == MID - 450


def test_stuck_probe(board: SimavrBoard, link: Link) -> None:
    """A probe that reads active all the time: a probing move is refused at its start
    (ALREADY_TRIGGERED, nothing moved); an ordinary move sees no edge and runs."""
    link.ready(config())
    board.set_probe(True)
    before = board.steps()
    send_segments(link, 0, [([0, 0, 50, 0, 0, 0], 20_000, 0)])
    idle(link)
    send_segments(link, 1, [([0, 0, 50, 0, 0, 0], 20_000, SegFlags.PROBE)])
    ev = link.event(P.ProbeEvent, timeout=HANG_S)
    assert ev.result == Code.PROBE_ALREADY_TRIGGERED and ev.segment_index == 1
    assert moved(board, before) == [0, 0, 50, 0, 0, 0]


# --------------------------------------------------------------------------------------------
# limit switches and the E-stop


def test_switch_and_estop_glitches(board: SimavrBoard, link: Link) -> None:
    """Pulses of 1..100 us on every limit switch and on the E-stop during a six-joint move are
    filtered (1 ms sampling, limit_debounce_ms and two samples): no alarm, exact steps."""
    link.ready(config())
    before = board.steps()
    for j in range(1, 7):
        for k, us in enumerate(GLITCHES_US):
            board.at(1, before[0] + 20 * (4 * (j - 1) + k + 1), f"limit_glitch J{j} {us * US}")
    for k, us in enumerate(GLITCHES_US):
        board.at(1, before[0] + 530 + 10 * k, f"estop_glitch {us * US}")
    send_segments(link, 0, [([600, -600, 600, -600, 600, -600], 60_000, 0)])
    idle(link)
    assert moved(board, before) == [600, -600, 600, -600, 600, -600]
    assert not alarms(link)


def test_no_motion_toward_an_active_switch(board: SimavrBoard, link: Link) -> None:
    """With a switch held active (stuck, or the arm on it after a LIMIT_HIT), a move toward it
    is refused with LIMIT_ACTIVE; a move away from it runs."""
    link.ready(config())
    board.set_limit(2, True)  # J2 homes to min: its switch is at the negative end
    board.set_limit(3, True)  # J3 homes to max: at the positive end
    wait_sim(board, 0.01)

    def seg(first: int, *rows: list[int]) -> P.Message:
        return P.pack_segments(first, np.array(rows), np.array([20_000] * len(rows)), 0)[0]

    a = link.ack(seg(0, [0, -100, 0, 0, 0, 0]))
    assert (a.code, a.detail) == (Code.LIMIT_ACTIVE, 0x01)
    a = link.ack(seg(0, [0, 0, 100, 0, 0, 0]))
    assert (a.code, a.detail) == (Code.LIMIT_ACTIVE, 0x02)
    # a frame whose second segment moves toward the switch is refused as a whole
    a = link.ack(seg(0, [0, 50, 0, 0, 0, 0], [0, -60, 0, 0, 0, 0]))
    assert (a.code, a.detail) == (Code.LIMIT_ACTIVE, 0x11)
    before = board.steps()
    link.ok(seg(0, [0, 100, -100, 0, 0, 0]))
    idle(link)
    assert moved(board, before) == [0, 100, -100, 0, 0, 0]
    # after a LIMIT_HIT and a CLEAR, the arm cannot be driven further into the switch
    board.set_limit(2, False)
    board.limit_below(4, board.steps()[3] - 50)
    send_segments(link, 1, [([0, 0, 0, -200, 0, 0], 60_000, 0)])
    alarm = link.event(P.AlarmEvent, timeout=HANG_S)
    assert (alarm.code, alarm.detail) == (Code.LIMIT_HIT, 3)
    link.ok(P.Clear())
    link.ok(P.SetPosition(0x3F, (MID,) * 6))
    a = link.ack(seg(2, [0, 0, 0, -10, 0, 0]))
    assert (a.code, a.detail) == (Code.LIMIT_ACTIVE, 0x03)
    link.ok(seg(2, [0, 0, 0, 10, 0, 0]))  # away from it


def test_abrupt_stop_at_speed_clears_the_reference(board: SimavrBoard, link: Link) -> None:
    """A LIMIT_HIT at 10 k steps/s (above J4's home_fast_rate) may have lost steps: J4's
    reference is cleared and said so (no HOMED flag in the ALARM's status); the next move is
    refused NOT_HOMED. The same stop at 2.5 k steps/s keeps it."""
    link.ready(config())
    start = board.steps()
    board.limit_above(4, start[3] + 100)  # a switch where the firmware expects none
    send_segments(link, 0, [([0, 0, 0, 400, 0, 0], 40_000, 0)])
    alarm = link.event(P.AlarmEvent, timeout=HANG_S)
    assert alarm.code == Code.LIMIT_HIT
    assert not alarm.status.flags & StatusFlags.HOMED
    assert link.status().referenced == 0x3F & ~0x08
    link.ok(P.Clear())
    one = P.pack_segments(1, np.array([[0, 0, 0, -10, 0, 0]]), np.array([5000]), 0)[0]
    a = link.ack(one)
    assert (a.code, a.detail) == (Code.NOT_HOMED, 0x08)
    link.ok(P.SetPosition(0x3F, (MID,) * 6))
    link.ok(P.Clear())
    board.limit_above(5, board.steps()[4] + 100)
    send_segments(link, 1, [([0, 0, 0, 0, 150, 0], 60_000, 0)])
    alarm = link.event(P.AlarmEvent, timeout=HANG_S)
    assert alarm.code == Code.LIMIT_HIT and alarm.status.flags & StatusFlags.HOMED


def test_estop_is_on_by_default(board: SimavrBoard, link: Link) -> None:
    """The host's default configuration monitors the E-stop: pressed mid-move, it halts at
    once, disables the drivers and clears the references."""
    link.ready(config())
    before = board.steps()
    board.at(1, before[0] + 150, "estop 1")
    send_segments(link, 0, [([500, 0, 0, 0, 0, 0], 50_000, 0)])
    alarm = link.event(P.AlarmEvent, timeout=HANG_S)
    assert alarm.code == Code.ESTOP
    assert 150 <= moved(board, before)[0] < 200  # within 2 ms at 10 k steps/s
    assert board.enable_pin() == 1 and link.status().referenced == 0


# --------------------------------------------------------------------------------------------
# stops


def test_stop_decelerates_and_keeps_the_references(board: SimavrBoard, link: Link) -> None:
    """The STOP byte at 15 k steps/s: the board slows down to J1's home_fast_rate before it
    halts (the rig's last step interval), within the ramp, and the references stay."""
    link.ready(config())
    before = board.steps()
    rows = [([975, 0, 0, -975, 0, 0], 65_000, SegFlags.CHAIN)] * 10
    send_segments(link, 0, [*rows, ([0] * 6, 1000, 0)])
    wait_moving(board, before, 0)
    link.write(b"\x18")
    alarm = link.event(P.AlarmEvent, timeout=HANG_S)
    assert alarm.code == Code.STOPPED and alarm.status.flags & StatusFlags.HOMED
    m = moved(board, before)
    assert 0 < m[0] < 975 * 10 and m[3] == -m[0]
    assert list(alarm.steps) == [MID + d for d in m]
    iv = board.last_intervals()
    assert iv[0] >= 16_000_000 // FAST * 0.98, iv  # stopped from <= home_fast_rate
    wait_sim(board, 0.05)
    assert moved(board, before) == m


def test_host_vanishes_mid_move(board: SimavrBoard, link: Link) -> None:
    """The host closes the port with 4 s of motion queued: the host's default configuration
    (a 1000 ms link watchdog) stops the arm about a second later (WATCHDOG, decelerating: the
    references stay)."""
    assert P.GlobalConfig().watchdog_ms == 1000
    link.ready(config())
    board.isr_reset()
    back_and_forth = [([650, 0, 0, 0, 0, 0], 65_000, SegFlags.CHAIN)]
    back_and_forth.append(([-650, 0, 0, 0, 0, 0], 65_000, SegFlags.CHAIN))
    link.stream(*segs(back_and_forth * 31 + [([0] * 6, 1000, 0)]))
    link.close()
    wait_sim(board, 1.6)
    m = board.isr_stats()["steps"]
    wait_sim(board, 0.1)
    assert 0 < board.isr_stats()["steps"] == m < 650 * 62 // 2  # stopped before half of it ran
    lk = Link(board.port)
    lk.hello()
    st = lk.status()
    assert st.status.state == State.HALTED and st.status.halt_code == Code.WATCHDOG
    assert st.status.flags & StatusFlags.HOMED
    lk.close()


# --------------------------------------------------------------------------------------------
# boot


def test_boot_is_safe(board: SimavrBoard) -> None:
    """The driver enable pin is at its disabled level within the first instructions (not after
    the C runtime and the Arduino core's start-up), and BOOT reports a power-on reset (simavr
    starts with MCUSR = 0 and no RAM content, as a board behind the bootloader after power-up).
    A CONFIG whose enable polarity disagrees with the build is refused."""
    lk = Link(board.port)
    try:
        boot = lk.event(P.Boot, timeout=HANG_S)
        assert boot.reset_cause == 0x01
        assert 0 < board.enable_high_cycle() < 64
        assert board.enable_pin() == 1
        lk.hello()
        g = P.GlobalConfig(flags=P.GlobalFlags.ENABLE_ACTIVE_HIGH).to_bytes()
        a = lk.ack(P.Configure(6, g))
        assert (a.code, a.detail) == (Code.BAD_ARGUMENT, 1)
    finally:
        lk.close()
