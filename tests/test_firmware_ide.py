"""The Arduino IDE's route (issue 16): the sketch built by arduino-builder, the IDE's engine
(``make -C firmware ide-build``, docs/firmware.md), is a Mega 2560 image of the same firmware
as the Makefile's build.

"The same firmware" is checked two ways. Statically: the two ELFs hold the same data objects
(every variable of the sketch and of the core it links, by name and size; the IDE's full LTO only
renames file-local ones ``NAME.lto_priv.N``), so the same sources with the same configuration
(queue, rings, buffers) went into both; the code itself is not compared, since the IDE's flags
(``-flto`` on every object, ``-fno-threadsafe-statics``) make ``.text`` about 300 bytes smaller
than the Makefile's. Dynamically: the IDE's image boots in the simavr rig and answers HELLO with
the same identity and limits as the Makefile's image (protocol and firmware versions, joints,
queue, windows, step rate).

Skips only when arduino-builder is absent, and fails instead in CI (.ci/run installs it).
"""

from __future__ import annotations

import dataclasses
import os
import re
import shlex
import shutil
import struct
import subprocess
from pathlib import Path

import pytest
from doc_commands import document_blocks
from simavr_rig import FIRMWARE_DIR, SimavrBoard, build, tools_missing
from test_firmware import HANG_S, Link

from aracmm.link import protocol as P

EM_AVR = 83
EF_AVR_ARCH_MASK = 0x7F
AVR6 = 6  # the architecture of the 256 KB parts (ATmega2560/2561): 3-byte program counter
#: the ATmega2560's 256 KB of flash minus the 8 KB boot section the stk500v2 bootloader takes
#: (high fuse 0xD8: BOOTSZ = 4096 words); what the IDE calls "Maximum is 253952 bytes"
APP_FLASH = 256 * 1024 - 8 * 1024


@pytest.fixture(scope="module", autouse=True)
def _arduino_builder() -> None:
    """Skip without arduino-builder, except in CI, which must run these tests; anything else
    missing (the Makefile build's tools, the simavr rig) fails the test that needs it."""
    if shutil.which("arduino-builder") is None:
        why = "the IDE build needs arduino-builder (apt-get install arduino-builder)"
        if os.environ.get("CI"):
            pytest.fail(f"CI must run the IDE build test: {why}")
        pytest.skip(why)


@pytest.fixture(scope="module")
def ide_elf(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """``make -C firmware ide-build`` into a fresh folder; the ELF it wrote."""
    out = tmp_path_factory.mktemp("build-ide")
    r = subprocess.run(
        ["make", "-C", str(FIRMWARE_DIR), "ide-build", f"IDE_BUILD={out}"],
        capture_output=True,
        text=True,
    )
    assert r.returncode == 0, f"make ide-build failed:\n{r.stdout[-3000:]}\n{r.stderr[-3000:]}"
    elf = out / "aracmm_mega.ino.elf"
    assert elf.is_file() and elf.with_suffix(".hex").is_file(), sorted(os.listdir(out))
    return elf


@pytest.fixture(scope="module")
def make_elf() -> Path:
    """The Makefile's build and the simavr rig (``make -C firmware``, ``make -C firmware/rig``:
    what the firmware tests run)."""
    why = tools_missing()
    if why is not None:
        pytest.fail(f"the comparison with the Makefile build cannot run: {why}")
    return build()


def elf_sections(path: Path) -> tuple[int, int, dict[str, bytes | int]]:
    """(e_machine, e_flags, {section name: its bytes, or its size if it has none in the
    file}) of a 32-bit little-endian ELF."""
    data = path.read_bytes()
    assert data[:4] == b"\x7fELF" and data[4] == 1 and data[5] == 1, "not an ELF32 LE file"
    (_, _, machine, _, _, _, shoff, flags, _, _, _, shentsize, shnum, shstrndx) = (
        struct.unpack_from("<16sHHIIIIIHHHHHH", data)
    )
    heads = [struct.unpack_from("<10I", data, shoff + k * shentsize) for k in range(shnum)]
    names = heads[shstrndx]
    out: dict[str, bytes | int] = {}
    for name, kind, _, _, offset, size, *_ in heads[1:]:
        start = names[4] + name
        label = data[start : data.index(b"\0", start)].decode()
        out[label] = size if kind == 8 else data[offset : offset + size]  # 8: SHT_NOBITS
    return machine, flags, out


def hex_image(path: Path) -> tuple[dict[int, int], bool]:
    """The bytes an Intel HEX file programs ({address: byte}), and whether it ended with an
    EOF record; every record's checksum is checked."""
    image: dict[int, int] = {}
    base = 0
    eof = False
    for n, line in enumerate(path.read_text().split(), 1):
        assert line.startswith(":") and not eof, f"{path.name}:{n}: {line[:20]!r}"
        rec = bytes.fromhex(line[1:])
        assert sum(rec) & 0xFF == 0, f"{path.name}:{n}: bad checksum"
        length, addr, kind, body = rec[0], int.from_bytes(rec[1:3], "big"), rec[3], rec[4:-1]
        assert len(body) == length, f"{path.name}:{n}: length"
        if kind == 0:
            for k, b in enumerate(body):
                assert base + addr + k not in image, f"{path.name}:{n}: address written twice"
                image[base + addr + k] = b
        elif kind == 1:
            eof = True
        elif kind == 2:
            base = int.from_bytes(body, "big") << 4
        elif kind == 4:
            base = int.from_bytes(body, "big") << 16
    return image, eof


def data_objects(elf: Path) -> dict[str, int]:
    """The ELF's variables (``avr-nm`` types b, B, d, D) by name, ``.lto_priv.N`` dropped: their
    sizes."""
    r = subprocess.run(["avr-nm", "-S", str(elf)], capture_output=True, text=True, check=True)
    out: dict[str, int] = {}
    for line in r.stdout.splitlines():
        parts = line.split()
        if len(parts) == 4 and parts[2] in "bBdD":
            name = re.sub(r"\.lto_priv\.\d+$", "", parts[3])
            assert name not in out, f"{name} twice in {elf.name}"
            out[name] = int(parts[1], 16)
    return out


def test_ide_build_is_an_atmega2560_image(ide_elf: Path) -> None:
    machine, flags, sections = elf_sections(ide_elf)
    assert machine == EM_AVR
    assert flags & EF_AVR_ARCH_MASK == AVR6, hex(flags)
    # avr-libc's device note records the -mmcu the image was linked for
    note = sections[".note.gnu.avr.deviceinfo"]
    assert isinstance(note, bytes)
    namesz, descsz, _ = struct.unpack_from("<3I", note)
    desc = note[12 + (namesz + 3) // 4 * 4 :][:descsz]
    flash_start, flash_size, _, ram_size = struct.unpack_from("<4I", desc)
    assert b"\0atmega2560\0" in desc
    assert (flash_start, flash_size, ram_size) == (0, 256 * 1024, 8 * 1024)

    text, data = sections[".text"], sections[".data"]
    assert isinstance(text, bytes) and isinstance(data, bytes)
    image, eof = hex_image(ide_elf.with_suffix(".hex"))
    assert eof
    # the HEX programs exactly this ELF's code then its initialised data, from address 0, and
    # leaves the boot section to the bootloader
    assert len(image) == len(text) + len(data) > 10_000
    assert sorted(image) == list(range(len(image)))
    assert bytes(image[a] for a in range(len(text))) == text
    assert max(image) < APP_FLASH


def test_ide_build_holds_the_same_variables_as_the_makefile_build(
    ide_elf: Path, make_elf: Path
) -> None:
    ide, make = data_objects(ide_elf), data_objects(make_elf)
    assert ide == make, {k: (ide.get(k), make.get(k)) for k in ide.keys() ^ make.keys()}
    # the firmware's own state is there, not only the core's: the segment queue and the rings
    assert ide["_ZL5queue"] == 64 * 24 and ide["_ZL6rx_buf"] == 256
    for name in (".data", ".bss", ".noinit"):
        a, b = elf_sections(ide_elf)[2][name], elf_sections(make_elf)[2][name]
        assert (a if isinstance(a, int) else len(a)) == (b if isinstance(b, int) else len(b)), name


def _hello(elf: Path) -> dict[str, object]:
    """What the image answers to HELLO in the rig (its status block included), less the
    per-boot fields."""
    with SimavrBoard(elf=elf, build_first=False) as board:
        link = Link(board.port)
        try:
            link.event(P.Boot, timeout=HANG_S)
            r = link.request(P.Hello(P.PROTOCOL_VERSION))
        finally:
            link.close()
    assert isinstance(r, P.HelloReply), r
    fields = {f.name: getattr(r, f.name) for f in dataclasses.fields(r)}
    del fields["boot_id"], fields["uptime_ms"]
    return fields


def test_ide_build_answers_hello_as_the_makefile_build(ide_elf: Path, make_elf: Path) -> None:
    ide = _hello(ide_elf)
    assert ide["result"] == P.Code.OK and ide["protocol_version"] == P.PROTOCOL_VERSION
    assert ide["n_joints"] == 6
    assert ide == _hello(make_elf)


def test_docs_show_the_command_make_ide_build_runs() -> None:
    """docs/firmware.md's arduino-builder command by hand is the one the make target (the one
    the tests above run) runs."""
    r = subprocess.run(
        ["make", "-n", "--no-print-directory", "-C", str(FIRMWARE_DIR), "ide-build"],
        capture_output=True,
        text=True,
        check=True,
    )
    recipe = r.stdout.split("-------------------------\n")[-1]  # after arduino-mk's banner
    recipe = recipe.replace("\\\n", " ").replace(str(FIRMWARE_DIR), "firmware")
    make_runs = [shlex.split(line) for line in recipe.splitlines() if line.strip()]
    (block,) = [b for b in document_blocks("docs/firmware.md") if "arduino-builder -c" in b.text]
    documented = [shlex.split(c.text) for c in block.commands()]
    assert documented[0] == ["make", "-C", "firmware", "ide-build"]
    assert documented[1:] == make_runs
    assert make_runs[-1][0] == "arduino-builder" and "-DDECIMAL_DIG=17" in make_runs[-1][-2]
