"""A bounded fuzz run of the aracmm_mega firmware itself, in simavr.

Valid frames of every command (SEGMENTS with large moves, SET_POSITION, HOME, ENABLE, CONFIG,
CLEAR and the queries) are mutated (bit flips, truncations, stray ESC and FLAG bytes, wrong
LEN bytes, garbage) and sent to a configured, enabled, referenced board; the mutations the
host's own decoder would accept as a frame are left out, so everything sent is corrupt. Between
batches, valid PINGs and replays of already executed commands (old sequence numbers) go out.
Asserted: no reset (no BOOT, same boot id), no corrupt frame executed (no step on any pin,
positions, references, configuration and drivers unchanged, replays answered from the
duplicate window), the stack's high-water mark bounded, the board answering afterwards.

The seed is printed (``-s``) and in every failure message. In the suite the run is short;
``python tests/test_firmware_fuzz.py --frames 20000 --seed N`` is the longer run.
"""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Iterator

import numpy as np
import pytest
from simavr_rig import SimavrBoard, require_tools
from test_firmware import HANG_S, MID, Link, make_config

from aracmm.link import protocol as P
from aracmm.link.protocol import Code

RAMEND = 0x21FF
STACK_BOUND = 320  # bytes; the firmware peaks near 100 (docs/firmware.md)
SUITE_FRAMES = 160
SEED = int(os.environ.get("ARACMM_FUZZ_SEED", "16"))


@pytest.fixture(scope="module", autouse=True)
def _tools() -> None:
    require_tools()


def _base_messages(rng: np.random.Generator, cfg: P.BoardConfig) -> list[P.Message]:
    steps = rng.integers(-3000, 3000, size=(4, 6))
    return [
        *P.pack_segments(0, steps, np.full(4, 60_000), 0),
        P.SetPosition(0x3F, tuple(int(v) for v in rng.integers(0, 20_000, 6))),
        P.Home.sequence(0x3F),
        P.Enable(False),
        P.Clear(),
        P.Ping(int(rng.integers(0, 2**32))),
        P.QueryStatus(),
        P.QueryPosition(),
        *cfg.messages()[:2],
    ]


def _mutate(rng: np.random.Generator, wire: bytes) -> bytes:
    b = bytearray(wire)
    kind = int(rng.integers(0, 6))
    if kind == 0:  # bit flips
        for _ in range(int(rng.integers(1, 4))):
            i = int(rng.integers(1, len(b) - 1))
            b[i] ^= 1 << int(rng.integers(0, 8))
    elif kind == 1:  # truncated (the next frame's FLAG closes it)
        b = b[: int(rng.integers(2, len(b) - 1))]
    elif kind == 2:  # a stray ESC, FLAG or STOP inside (a STOP halts: the next CLEAR clears)
        i = int(rng.integers(1, len(b) - 1))
        b.insert(i, int(rng.choice([P.ESC, P.FLAG, P.STOP])))
    elif kind == 3 and b[1] != P.ESC:  # a wrong LEN byte
        b[1] = int(rng.integers(0, 256))
        if b[1] in (P.FLAG, P.ESC, P.STOP):
            b[1] = 0x41
    elif kind == 4:  # garbage between flags
        n = int(rng.integers(1, 80))
        body = bytes(int(v) for v in rng.integers(0, 256, n) if v not in (P.FLAG, P.STOP))
        b = bytearray([P.FLAG]) + body + bytearray([P.FLAG])
    else:  # bytes dropped from the middle
        i = int(rng.integers(1, len(b) - 2))
        del b[i : i + int(rng.integers(1, 4))]
    return bytes(b)


def _is_a_frame(data: bytes) -> bool:
    """Would the reference decoder take anything in ``data`` for a valid frame?"""
    dec = P.Decoder()
    items = list(dec.feed(data + bytes([P.FLAG])))
    return any(isinstance(i, P.Frame) for i in items)


def fuzz(board: SimavrBoard, link: Link, seed: int, frames: int) -> dict[str, int]:
    """Run ``frames`` corrupt frames; returns counters. Asserts as it goes."""
    rng = np.random.default_rng(seed)
    why = f"(fuzz seed {seed})"
    cfg = make_config()
    link.ready(cfg)
    boot0 = link.status()
    steps0 = board.steps()
    base = _base_messages(rng, cfg)
    replays: list[tuple[int, P.Message, P.Ack]] = []
    sent = skipped = 0
    while sent < frames:
        for _ in range(8):
            msg = base[int(rng.integers(0, len(base)))]
            seq = int(rng.integers(0, 256)) if rng.random() < 0.5 else link.seq
            wire = _mutate(rng, P.encode(msg, seq))
            if _is_a_frame(wire):
                skipped += 1
                continue
            link.write(wire)
            sent += 1
        # a valid command, and now and then a replay of an old one
        ack = link.ack(P.Clear())
        assert ack.code == Code.OK, (ack, why)
        replays.append(((link.seq - 1) & 0xFF, P.Clear(), ack))
        if len(replays) > 3 and rng.random() < 0.5:
            # within the duplicate window (16 sequence numbers: two per batch)
            seq, msg, first = replays[-int(rng.integers(2, min(len(replays), 7) + 1))]
            again = link.request(msg, seq)
            assert isinstance(again, P.Ack) and again.code == first.code, (again, why)
        ping = link.request(P.Ping(sent))
        assert isinstance(ping, P.Pong) and ping.token == sent, (ping, why)
    link.pump(0.05)
    assert not [e for e in link.events if isinstance(e, P.Boot)], f"the board reset {why}"
    st = link.status()
    assert st.uptime_ms >= boot0.uptime_ms, why
    assert board.steps() == steps0, f"a corrupt frame moved the arm {why}"
    assert link.position().steps == (MID,) * 6, why
    assert st.referenced == 0x3F and st.config_hash == cfg.hash(), why
    assert st.status.flags & P.StatusFlags.ENABLED, why
    assert st.crc_errors + st.frame_errors > 0, why
    peak = RAMEND - board.min_sp()
    assert 0 < peak < STACK_BOUND, f"stack peak {peak} B {why}"
    return {
        "sent": sent,
        "skipped": skipped,
        "stack_peak": peak,
        "crc": st.crc_errors,
        "framing": st.frame_errors,
        "duplicates": st.duplicates,
    }


@pytest.fixture
def board() -> Iterator[SimavrBoard]:
    with SimavrBoard() as b:
        yield b


def test_fuzz_corrupt_frames(board: SimavrBoard) -> None:
    print(f"firmware fuzz seed {SEED} (ARACMM_FUZZ_SEED replays it)")
    link = Link(board.port)
    try:
        link.event(P.Boot, timeout=HANG_S)
        out = fuzz(board, link, SEED, SUITE_FRAMES)
        print(out)
        assert out["sent"] >= SUITE_FRAMES
    finally:
        link.close()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description="a longer firmware fuzz run in simavr")
    ap.add_argument("--frames", type=int, default=20_000)
    ap.add_argument("--seed", type=int, default=SEED)
    a = ap.parse_args(argv)
    print(f"firmware fuzz seed {a.seed}, {a.frames} corrupt frames")
    with SimavrBoard() as b:
        link = Link(b.port)
        link.event(P.Boot, timeout=HANG_S)
        print(fuzz(b, link, a.seed, a.frames))
        link.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
