"""The simavr test rig from Python: the compiled aracmm_mega firmware on a simulated ATmega2560.

``SimavrBoard`` builds the firmware and the rig if needed (``make -C firmware`` and
``make -C firmware/rig``), starts ``firmware/rig/rig FIRMWARE.elf``, and gives:

- ``.port``: the pseudo-terminal of the board's UART0, a plain serial device path for
  ``serial.Serial(port, 115200)`` (or any host driver that opens a port by name);
- the rig's control channel (docs/firmware.md): ``.steps()`` (pin-counted positions),
  ``.set_probe(level)``, ``.probe_at(joint, count)``, ``.set_limit(joint, level)``,
  ``.limit_below(joint, count)`` / ``.limit_above(joint, count)`` (virtual switches),
  ``.set_estop(level)``, ``.cycles()``, ``.speed()`` and a few diagnostics.

Joints are 1..6 (J1..J6) in this API. Input levels are pin levels (True = high): with the AR3
defaults (active-high switches and probe) high means active.

``tools_missing()`` says why the rig cannot run here (None if it can). Outside CI a test suite
skips with that reason; with ``CI`` set it must fail instead (see ``require_tools``).
"""

from __future__ import annotations

import os
import select
import shutil
import subprocess
import time
from pathlib import Path
from types import TracebackType

ROOT = Path(__file__).resolve().parent.parent
FIRMWARE_DIR = ROOT / "firmware"
#: the firmware image; $ARACMM_FIRMWARE_ELF runs the tests against another build (e.g. an
#: older firmware, to see which conformance tests it fails)
ELF = Path(os.environ.get("ARACMM_FIRMWARE_ELF") or FIRMWARE_DIR / "build-mega" / "aracmm_mega.elf")
RIG = FIRMWARE_DIR / "rig" / "rig"
#: the Arduino Mega 2560's stk500v2 bootloader as Debian's arduino-core-avr ships it
STK500V2_HEX = Path(
    "/usr/share/arduino/hardware/arduino/avr/bootloaders/stk500v2/stk500boot_v2_mega2560.hex"
)
SIM_HZ = 16_000_000

_REQUIRED = {
    "make": "make",
    "avr-gcc": "gcc-avr",
    "avr-size": "binutils-avr",
    "cc": "gcc",
}
_FILES = {
    "/usr/share/arduino/Arduino.mk": "arduino-mk",
    "/usr/share/arduino/hardware/arduino/avr/cores/arduino/main.cpp": "arduino-core-avr",
    "/usr/include/simavr/sim_avr.h": "libsimavr-dev",
    "/usr/include/simavr/parts/uart_pty.h": "libsimavr-dev",
    "/usr/lib/avr/include/avr/io.h": "avr-libc",
}


def tools_missing() -> str | None:
    """Why the firmware cannot be built and run in simavr here, or None."""
    missing = [pkg for tool, pkg in _REQUIRED.items() if shutil.which(tool) is None]
    missing += [pkg for path, pkg in _FILES.items() if not Path(path).exists()]
    if missing:
        pkgs = " ".join(sorted(set(missing)))
        return f"simavr firmware rig needs Debian packages: {pkgs} (apt-get install {pkgs})"
    return None


def require_tools() -> None:
    """Skip (pytest) when the tools are missing, but fail when running in CI."""
    import pytest

    why = tools_missing()
    if why is None:
        return
    if os.environ.get("CI"):
        pytest.fail(f"CI must run the firmware tests: {why}")
    pytest.skip(why)


def build(quiet: bool = True) -> Path:
    """Build the firmware ELF and the rig (make is incremental). Returns the ELF path."""
    out = subprocess.DEVNULL if quiet else None
    for d in (FIRMWARE_DIR, FIRMWARE_DIR / "rig"):
        r = subprocess.run(["make", "-C", str(d)], stdout=out, stderr=subprocess.PIPE, text=True)
        if r.returncode != 0:
            raise RuntimeError(f"make -C {d} failed:\n{r.stderr[-4000:]}")
    return ELF


def build_rx_stall() -> Path:
    """The test build whose main loop stops reading the receive ring while the rig's
    ``rx_stall`` is on (``make -C firmware rxstall``). Returns its ELF."""
    _build_once()
    r = subprocess.run(
        ["make", "-C", str(FIRMWARE_DIR), "rxstall"],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )
    if r.returncode != 0:
        raise RuntimeError(f"make rxstall failed:\n{r.stderr[-4000:]}")
    return FIRMWARE_DIR / "build-rxstall" / "aracmm_mega.elf"


_built: Path | None = None


def _build_once() -> Path:
    """:func:`build` once per process: the sources do not change during a test run, and
    even an up-to-date ``make`` of the Arduino core takes a second on a loaded machine, for
    every board a test starts."""
    global _built
    if _built is None:
        _built = build()
    return _built


class RigError(RuntimeError):
    pass


class SimavrBoard:
    """Context manager: the firmware running in the simavr rig.

    ``realtime=True`` throttles the simulation to wall-clock speed (it otherwise runs as fast as
    the host CPU allows, several times real time here); use it for host code whose timeouts
    assume real time. ``elf`` overrides the firmware image.

    ``bootloader`` (an Intel HEX file, e.g. :data:`STK500V2_HEX`) puts the Mega's bootloader in
    the boot section and starts there, as a real Mega after a reset; ``app=False`` leaves the
    application flash erased (to flash it through the bootloader).

    ``home_switches=True`` installs a virtual limit switch on every joint at pin count 0 (the
    rig's start), active beyond it toward the joint's home end: ``count <= 0`` for joints that
    home to min, ``count >= 0`` for those in ``home_to_max`` (AR3: J3 and J6). A HOME then
    succeeds (it starts on the switch: phase 1 moves off it first) and afterwards the firmware's
    position is the pin count plus ``home_steps``. Use it for a host driver that homes.
    """

    def __init__(
        self,
        *,
        realtime: bool = False,
        elf: Path | None = None,
        build_first: bool = True,
        home_switches: bool = False,
        home_to_max: tuple[bool, ...] = (False, False, True, False, False, True),
        bootloader: Path | None = None,
        app: bool = True,
    ) -> None:
        self.realtime = realtime
        self.home_switches = home_switches
        self.home_to_max = home_to_max
        self.elf = elf if elf is not None else ELF
        self.build_first = build_first
        self.bootloader = bootloader
        self.app = app
        self.port = ""
        self._proc: subprocess.Popen[str] | None = None
        self._buf = ""

    # -- lifetime
    def __enter__(self) -> SimavrBoard:
        self.start()
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.stop()

    def start(self) -> None:
        if self.build_first:
            _build_once()
        args = [str(RIG), str(self.elf) if self.app else "-"]
        if self.realtime:
            args.append("--realtime")
        if self.bootloader is not None:
            args += ["--bootloader", str(self.bootloader)]
        self._proc = subprocess.Popen(
            args,
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=subprocess.DEVNULL,
            text=True,
            bufsize=1,
        )
        line = self._expect("pty ", timeout=10.0)
        self.port = line.split(None, 1)[1].strip()
        self._expect("ready", timeout=10.0)
        if self.home_switches:
            for j, to_max in enumerate(self.home_to_max, start=1):
                if to_max:
                    self.limit_above(j, 0)
                else:
                    self.limit_below(j, 0)

    def stop(self) -> None:
        proc = self._proc
        self._proc = None
        if proc is None:
            return
        try:
            if proc.poll() is None and proc.stdin is not None:
                proc.stdin.write("quit\n")
                proc.stdin.flush()
            proc.wait(timeout=3)
        except (OSError, subprocess.TimeoutExpired):
            proc.kill()
            proc.wait(timeout=3)

    # -- control channel
    def _readline(self, timeout: float) -> str:
        proc = self._proc
        if proc is None or proc.stdout is None:
            raise RigError("rig not running")
        deadline = time.monotonic() + timeout
        fd = proc.stdout.fileno()
        while "\n" not in self._buf:
            left = deadline - time.monotonic()
            if left <= 0:
                raise RigError("rig did not answer")
            r, _, _ = select.select([fd], [], [], left)
            if r:
                chunk = os.read(fd, 4096).decode(errors="replace")
                if not chunk:
                    raise RigError(f"rig exited (code {proc.poll()})")
                self._buf += chunk
        line, self._buf = self._buf.split("\n", 1)
        return line

    def _expect(self, prefix: str, timeout: float = 5.0) -> str:
        deadline = time.monotonic() + timeout
        while True:
            line = self._readline(max(0.01, deadline - time.monotonic()))
            if line.startswith(prefix):
                return line
            if line.startswith("err"):
                raise RigError(line)

    def command(self, cmd: str, reply: str = "ok", timeout: float = 5.0) -> str:
        """Send one control line and return the reply line that starts with ``reply``."""
        proc = self._proc
        if proc is None or proc.stdin is None:
            raise RigError("rig not running")
        proc.stdin.write(cmd + "\n")
        proc.stdin.flush()
        return self._expect(reply, timeout)

    def _ints(self, cmd: str, name: str) -> list[int]:
        return [int(v) for v in self.command(cmd, name).split()[1:]]

    def steps(self) -> list[int]:
        """Pin-counted positions J1..J6 (steps since the rig started or ``zero()``)."""
        return self._ints("steps?", "steps")

    def zero(self) -> None:
        self.command("zero")

    def cycles(self) -> int:
        """The AVR cycle counter (16 MHz)."""
        return self._ints("cycles?", "cycles")[0]

    def sim_seconds(self) -> float:
        return self.cycles() / SIM_HZ

    def speed(self) -> float:
        """Simulated seconds per wall-clock second since the rig started."""
        return float(self.command("speed?", "speed").split()[1])

    def set_probe(self, level: bool) -> None:
        self.command(f"probe {int(bool(level))}")

    def probe_at(self, joint: int, count: int) -> None:
        """Raise the probe pin at the step edge where joint ``joint``'s pin count becomes
        ``count`` (in the same simulated instant)."""
        self.command(f"probe_at J{joint} {count}")

    def probe_at_result(self) -> tuple[int, list[int]] | None:
        """``(cycle, counts J1..J6)`` when ``probe_at`` fired, else None."""
        parts = self.command("probe_at?", "probe_at").split()
        if parts[1] != "fired":
            return None
        return int(parts[2]), [int(v) for v in parts[3:]]

    def set_limit(self, joint: int, level: bool) -> None:
        self.command(f"limit J{joint} {int(bool(level))}")

    def limit_below(self, joint: int, count: int) -> None:
        """Virtual switch: the limit pin of ``joint`` is high while its count is <= ``count``."""
        self.command(f"limit_below J{joint} {count}")

    def limit_above(self, joint: int, count: int) -> None:
        """Virtual switch: the limit pin of ``joint`` is high while its count is >= ``count``."""
        self.command(f"limit_above J{joint} {count}")

    def limit_glitch(self, joint: int, cycles: int) -> None:
        """A noise pulse: the limit pin of ``joint`` is high for ``cycles`` AVR cycles."""
        self.command(f"limit_glitch J{joint} {cycles}")

    def set_estop(self, level: bool) -> None:
        self.command(f"estop {int(bool(level))}")

    def latch(self) -> tuple[int, int]:
        """``(cycle of the last probe rising edge, cycle of the latch LED rising edge)``."""
        a, b = self._ints("latch?", "latch")
        return a, b

    def latch_reset(self) -> None:
        self.command("latch_reset")

    def isr_stats(self) -> dict[str, int]:
        """Step-interrupt statistics from the ISR-busy pin and the step pins."""
        v = self._ints("isr?", "isr")
        keys = ("isr_count", "isr_cycles", "isr_max", "steps", "first_step", "last_step")
        return dict(zip(keys, v, strict=True))

    def isr_reset(self) -> None:
        self.command("isr_reset")

    def timing(self) -> dict[str, int]:
        """Shortest and longest step pulse, shortest direction setup before a step (cycles)."""
        a, b, c = self._ints("timing?", "timing")
        return {"min_pulse": a, "max_pulse": b, "min_dir_setup": c}

    def enable_pin(self) -> int:
        return self._ints("enable?", "enable")[0]

    def enable_high_cycle(self) -> int:
        """The first AVR cycle at which the enable pin read high (0: never)."""
        return self._ints("enable_high?", "enable_high")[0]

    def at(self, joint: int, count: int, cmd: str) -> None:
        """Run the control command ``cmd`` (no reply) at the step edge where joint ``joint``'s
        pin count becomes ``count`` (e.g. ``"probe_glitch 16"``, ``"limit_glitch J2 80"``)."""
        self.command(f"at J{joint} {count} {cmd}")

    def probe_glitch(self, cycles: int) -> None:
        """A noise pulse: the probe pin is high for ``cycles`` AVR cycles."""
        self.command(f"probe_glitch {cycles}")

    def estop_glitch(self, cycles: int) -> None:
        """A noise pulse: the E-stop pin is high for ``cycles`` AVR cycles."""
        self.command(f"estop_glitch {cycles}")

    def last_intervals(self) -> list[int]:
        """Per joint, the AVR cycles between its last two step pulses (its final step rate)."""
        return self._ints("last_iv?", "last_iv")

    def irq_stats(self) -> dict[int, tuple[int, int, int]]:
        """Per interrupt vector that ran: ``(count, longest run, longest latency)`` in cycles
        (run: entry to RETI; latency: the flag raised to the entry). Vectors of the 2560:
        5 INT4, 12 WDT, 13 TIMER2_COMPA, 17 TIMER1_COMPA, 18 TIMER1_COMPB, 23 TIMER0_OVF,
        25 USART0_RX, 26 USART0_UDRE."""
        out: dict[int, tuple[int, int, int]] = {}
        for item in self.command("irq?", "irq").split()[1:]:
            v, n, run, lat = (int(x) for x in item.split(":"))
            out[v] = (n, run, lat)
        return out

    def rx_stall(self, on: bool) -> None:
        """Stall the firmware's reads of its receive ring (only a RIG_RX_STALL build, see
        :func:`build_rx_stall`, honours it)."""
        self.command(f"rx_stall {int(bool(on))}")

    def irq_reset(self) -> None:
        self.command("irq_reset")

    def min_sp(self) -> int:
        """The lowest stack pointer seen since the start (the stack's high-water mark)."""
        return self._ints("sp?", "sp")[0]
