"""``aracmm firmware build`` and ``aracmm firmware flash``: the Arduino Mega 2560 firmware.

``build`` runs ``make`` in ``firmware/`` (Debian's arduino-mk with avr-gcc) and reports the
ELF and HEX paths and the flash and RAM use from ``avr-size``. ``flash`` uploads the HEX through
the Mega's bootloader with avrdude (``-p atmega2560 -c wiring -b 115200 -D``). See
docs/firmware.md for the wiring and the toolchain.
"""

from __future__ import annotations

import os
import re
import shutil
import subprocess
from dataclasses import dataclass
from pathlib import Path

import click

from aracmm.cli._common import echo_json, main_group
from aracmm.errors import AracmmError

#: Debian packages that provide each tool.
PACKAGES = {
    "make": "make",
    "avr-gcc": "gcc-avr",
    "avr-size": "binutils-avr",
    "avrdude": "avrdude",
}
ARDUINO_MK = Path("/usr/share/arduino/Arduino.mk")
ARDUINO_CORE = Path("/usr/share/arduino/hardware/arduino/avr/cores/arduino/main.cpp")
MEGA_RAM = 8192
MEGA_FLASH = 256 * 1024 - 8 * 1024  # minus the 8 KB bootloader section
ELF_NAME = "build-mega/aracmm_mega.elf"
HEX_NAME = "build-mega/aracmm_mega.hex"


@dataclass(frozen=True)
class BuildResult:
    elf: Path
    hex: Path
    flash_bytes: int  #: .text + .data
    ram_bytes: int  #: .data + .bss + .noinit (static RAM)

    @property
    def stack_bytes(self) -> int:
        """RAM left for the stack."""
        return MEGA_RAM - self.ram_bytes


def firmware_dir(path: str | None = None) -> Path:
    """The ``firmware/`` folder: ``path``, else $ARACMM_FIRMWARE_DIR, else the source tree's."""
    if path is None:
        path = os.environ.get("ARACMM_FIRMWARE_DIR")
    d = Path(path) if path else Path(__file__).resolve().parents[2] / "firmware"
    if not (d / "Makefile").is_file() or not (d / "aracmm_mega").is_dir():
        raise AracmmError(
            f"no firmware sources in {d} (need Makefile and aracmm_mega/); "
            "pass --dir or set ARACMM_FIRMWARE_DIR to the repository's firmware/ folder"
        )
    return d


def require_tool(tool: str) -> str:
    """The path of ``tool``, or an error naming the Debian package to install."""
    found = shutil.which(tool)
    if found is None:
        pkg = PACKAGES.get(tool, tool)
        raise AracmmError(f"{tool} not found: install it with `sudo apt-get install {pkg}`")
    return found


def require_build_tools() -> None:
    for tool in ("make", "avr-gcc", "avr-size"):
        require_tool(tool)
    if not ARDUINO_MK.is_file():
        raise AracmmError(
            f"arduino-mk not found ({ARDUINO_MK}): install it with `sudo apt-get install "
            "arduino-mk arduino-core-avr`"
        )
    if not ARDUINO_CORE.is_file():
        raise AracmmError(
            "the Arduino AVR core is missing: install it with `sudo apt-get install "
            "arduino-core-avr`"
        )


def avr_size(elf: Path) -> tuple[int, int]:
    """``(flash, ram)`` bytes of an ELF: flash = .text + .data, RAM = .data + .bss + .noinit."""
    out = subprocess.run(
        [require_tool("avr-size"), "-A", str(elf)], capture_output=True, text=True, check=False
    )
    if out.returncode != 0:
        raise AracmmError(f"avr-size failed on {elf}: {out.stderr.strip()}")
    sizes: dict[str, int] = {}
    for line in out.stdout.splitlines():
        m = re.match(r"^(\.\w+)\s+(\d+)\s+\d+", line)
        if m:
            sizes[m.group(1)] = int(m.group(2))
    flash = sizes.get(".text", 0) + sizes.get(".data", 0)
    ram = sizes.get(".data", 0) + sizes.get(".bss", 0) + sizes.get(".noinit", 0)
    return flash, ram


def build_error(stderr: str, stdout: str = "") -> str:
    """The line of a failed build to show: the compiler's first ``error:`` (with its file and
    line), else the first line that says error, else make's last line."""
    lines = [ln.strip() for ln in (stderr + "\n" + stdout).splitlines() if ln.strip()]
    for pattern in (r"\berror:", r"(?i)\berror\b"):
        for ln in lines:
            if re.search(pattern, ln) and not ln.startswith("make"):
                return ln
    return lines[-1] if lines else "(no output)"


def build(path: str | None = None, *, clean: bool = False) -> BuildResult:
    """Build the firmware with make; returns the outputs and their size."""
    d = firmware_dir(path)
    require_build_tools()
    if clean:
        subprocess.run(["make", "-C", str(d), "clean"], capture_output=True, check=False)
    r = subprocess.run(["make", "-C", str(d)], capture_output=True, text=True, check=False)
    if r.returncode != 0:
        raise AracmmError(f"firmware build failed (make -C {d}): {build_error(r.stderr, r.stdout)}")
    elf, hexfile = d / ELF_NAME, d / HEX_NAME
    if not elf.is_file() or not hexfile.is_file():
        raise AracmmError(f"firmware build produced no {elf.name} / {hexfile.name} in {d}")
    flash, ram = avr_size(elf)
    return BuildResult(elf, hexfile, flash, ram)


def flash_command(port: str, hexfile: Path, avrdude: str = "avrdude") -> list[str]:
    """The avrdude call for the Mega 2560's stk500v2 ("wiring") bootloader."""
    return [
        avrdude,
        "-p",
        "atmega2560",
        "-c",
        "wiring",
        "-P",
        port,
        "-b",
        "115200",
        "-D",
        "-U",
        f"flash:w:{hexfile}:i",
    ]


@main_group.group("firmware")
def firmware_group() -> None:
    """Build and upload the Arduino Mega 2560 firmware."""


@firmware_group.command("build")
@click.option("--dir", "fw_dir", type=click.Path(file_okay=False), help="The firmware/ folder.")
@click.option("--clean", is_flag=True, help="Remove old build output first.")
@click.option("--json", "as_json", is_flag=True, help="Machine-readable output.")
def firmware_build(fw_dir: str | None, clean: bool, as_json: bool) -> None:
    """Compile the firmware (make in firmware/, Debian's arduino-mk and avr-gcc).

    Needs: sudo apt-get install gcc-avr avr-libc arduino-core-avr arduino-mk

    Example: aracmm firmware build
    """
    res = build(fw_dir, clean=clean)
    if as_json:
        echo_json(
            {
                "elf": str(res.elf),
                "hex": str(res.hex),
                "flash_bytes": res.flash_bytes,
                "ram_bytes": res.ram_bytes,
                "stack_bytes": res.stack_bytes,
            }
        )
        return
    click.echo(f"ELF:   {res.elf}")
    click.echo(f"HEX:   {res.hex}")
    click.echo(
        f"flash: {res.flash_bytes} bytes ({100 * res.flash_bytes / MEGA_FLASH:.1f} % of"
        f" {MEGA_FLASH})"
    )
    click.echo(
        f"RAM:   {res.ram_bytes} bytes static ({100 * res.ram_bytes / MEGA_RAM:.1f} % of"
        f" {MEGA_RAM}), {res.stack_bytes} bytes left for the stack"
    )


@firmware_group.command("flash")
@click.option("--port", required=True, help="The Mega's serial port, e.g. /dev/ttyACM0.")
@click.option("--dir", "fw_dir", type=click.Path(file_okay=False), help="The firmware/ folder.")
@click.option("--hex", "hex_path", type=click.Path(dir_okay=False), help="Upload this HEX file.")
@click.option("--no-build", is_flag=True, help="Do not (re)build before uploading.")
def firmware_flash(port: str, fw_dir: str | None, hex_path: str | None, no_build: bool) -> None:
    """Upload the firmware to an Arduino Mega 2560 through its bootloader (avrdude).

    Builds first unless --no-build or --hex is given. Needs: sudo apt-get install avrdude

    Example: aracmm firmware flash --port /dev/ttyACM0
    """
    avrdude = require_tool("avrdude")
    if not Path(port).exists():
        raise AracmmError(f"serial port {port} does not exist: is the Mega plugged in?")
    if hex_path is not None:
        hexfile = Path(hex_path)
        if not hexfile.is_file():
            raise AracmmError(f"no such HEX file: {hexfile}")
    elif no_build:
        hexfile = firmware_dir(fw_dir) / HEX_NAME
        if not hexfile.is_file():
            raise AracmmError(f"{hexfile} not built yet: run `aracmm firmware build`")
    else:
        hexfile = build(fw_dir).hex
    cmd = flash_command(port, hexfile, avrdude)
    click.echo(" ".join(cmd))
    r = subprocess.run(cmd, check=False)
    if r.returncode != 0:
        raise AracmmError(f"avrdude failed (exit code {r.returncode}) uploading to {port}")
    click.echo(f"flashed {hexfile} to {port}")
