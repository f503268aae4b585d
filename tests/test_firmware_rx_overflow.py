"""The receive-ring overflow of the aracmm_mega firmware, for real, in simavr.

simavr's USART never overruns, so the overflow path is reached by stalling the firmware's
reads: a test build (``RIG_RX_STALL``, ``make -C firmware rxstall``) stops draining its
256-byte receive ring while the rig holds its ``rx_stall`` pin. The host then sends more than
the ring holds (ignoring the credit a well-behaved host respects): the receive interrupt counts
the lost bytes, the next NAK says RX_OVERFLOW with the sequence number to resend from, and
resending from there recovers: every command answered exactly once, nothing executed twice.
"""

from __future__ import annotations

from collections.abc import Iterator

import pytest
from simavr_rig import SimavrBoard, build_rx_stall, require_tools
from test_firmware import HANG_S, Link, wait_sim

from aracmm.link import protocol as P
from aracmm.link.protocol import Code


@pytest.fixture(scope="module", autouse=True)
def _tools() -> None:
    require_tools()


@pytest.fixture
def board() -> Iterator[SimavrBoard]:
    with SimavrBoard(elf=build_rx_stall()) as b:
        yield b


def test_rx_overflow_and_recovery(board: SimavrBoard) -> None:
    link = Link(board.port)
    try:
        link.event(P.Boot, timeout=HANG_S)
        link.ready()
        first, n = link.seq, 60
        frames = [P.encode(P.Ping(1000 + k), (first + k) & 0xFF) for k in range(n)]
        assert sum(len(f) for f in frames) > 2 * 256  # twice what the ring holds
        board.rx_stall(True)
        for f in frames:
            link.write(f)
        wait_sim(board, 0.08)  # all of it has reached the USART at 115200 baud
        board.rx_stall(False)
        wait_sim(board, 0.1)  # the board parses the ring and answers (PONGs at 115200 baud)
        link.pump(0.05)
        pongs = {s: m.token for s, m in link.replies if isinstance(m, P.Pong)}
        k0 = len(pongs)
        assert 0 < k0 < n  # the frames the ring held are answered, the rest were lost
        assert pongs == {(first + k) & 0xFF: 1000 + k for k in range(k0)}
        link.replies.clear()
        # the next frame closes the cut one: NAK RX_OVERFLOW, resend from its sequence number
        tokens = []
        for k in range(k0, n):
            r = link.send_raw((first + k) & 0xFF, P.MsgType.PING, (1000 + k).to_bytes(4, "little"))
            assert isinstance(r, P.Pong)
            tokens.append(r.token)
            if k == k0:
                nak = link.event(P.Nak, timeout=HANG_S)
                assert (nak.reason, nak.expected) == (Code.RX_OVERFLOW, (first + k0) & 0xFF)
        assert tokens == [1000 + k for k in range(k0, n)]  # each answered once, in order
        link.seq = (first + n) & 0xFF
        st = link.status()
        assert st.rx_overflows > 0 and st.duplicates == 0
    finally:
        link.close()
