"""``aracmm firmware flash`` end to end, in simavr: the Mega's own stk500v2 bootloader (the one
Debian's arduino-core-avr ships) runs in the rig's boot section with the application flash
erased; the real avrdude uploads the firmware through ``aracmm firmware flash --port PTY``
(simavr's self-programming writes the pages, avrdude verifies them); the bootloader then starts
the flashed firmware, which answers the host's handshake on the same port.
"""

from __future__ import annotations

import shutil

import pytest
import serial
from click.testing import CliRunner
from simavr_rig import ELF, STK500V2_HEX, SimavrBoard, require_tools
from test_firmware import HANG_S, Link

from aracmm.cli import main_group
from aracmm.link import protocol as P
from aracmm.link.arm import Arm


@pytest.fixture(scope="module", autouse=True)
def _tools() -> None:
    require_tools()
    missing = [p for p in ("avrdude",) if shutil.which(p) is None]
    if not STK500V2_HEX.exists():
        missing.append("arduino-core-avr (the stk500v2 bootloader)")
    if missing:
        import os

        msg = f"the flash test needs: {', '.join(missing)}"
        if os.environ.get("CI"):
            pytest.fail(msg)
        pytest.skip(msg)


def test_flash_through_the_bootloader_then_handshake() -> None:
    hexfile = ELF.with_suffix(".hex")
    # real time: the bootloader gives up waiting for avrdude after about a second, as on a Mega
    with SimavrBoard(bootloader=STK500V2_HEX, app=False, realtime=True) as board:
        # built by SimavrBoard (make is incremental); the flash command itself builds nothing
        r = CliRunner().invoke(
            main_group, ["firmware", "flash", "--port", board.port, "--hex", str(hexfile)]
        )
        assert r.exit_code == 0, r.output
        assert f"flashed {hexfile} to {board.port}" in r.output
        # the host's own handshake (HELLO, resent until answered, then CONFIG): the bootloader
        # starts the flashed firmware once avrdude has left programming mode
        port = serial.Serial(board.port, 115200, timeout=0.01)
        arm = Arm(port, reply_timeout_s=2.0)
        try:
            assert arm.info is not None and arm.info.n_joints == 6
            st = arm.status()
            assert st.state is P.State.IDLE and st.config_hash == arm.config.hash()
        finally:
            arm.close()
        assert board.steps() == [0] * 6


def test_no_application_no_answer() -> None:
    """Without the upload, the same rig has only the bootloader: no handshake (so the test
    above shows the flashed image answering, not one loaded by the rig)."""
    with SimavrBoard(bootloader=STK500V2_HEX, app=False, realtime=True) as board:
        link = Link(board.port)
        try:
            link.write(P.encode(P.Hello(1), 0))
            with pytest.raises(TimeoutError):
                link.reply(0, timeout=min(HANG_S, 3.0))
        finally:
            link.close()
