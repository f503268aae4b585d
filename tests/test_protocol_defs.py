"""The firmware's protocol constants (firmware/aracmm_mega/protocol_defs.h) against the host's
(aracmm.link.protocol), value by value, in both directions.

The header is parsed as text (``#define NAME VALUE``); every define must equal the Python
constant it stands for, every Python wire constant (message types, codes, states, flags,
limits, frame bytes) must have its define, and the few names on only one side are listed here
with the reason. So a change on either side alone fails with one line per mismatch; the last
tests show that on edited copies.
"""

from __future__ import annotations

import inspect
import re
from enum import Enum
from pathlib import Path

import pytest

from aracmm.link import protocol as P
from aracmm.sim import board as sim_board

HEADER = Path(__file__).resolve().parent.parent / "firmware" / "aracmm_mega" / "protocol_defs.h"
HEADER_TEXT = HEADER.read_text(encoding="utf-8")

#: header prefix -> the Python enumeration whose members it names (``T_HELLO`` = MsgType.HELLO)
ENUMS: dict[str, type[Enum]] = {
    "T_": P.MsgType,
    "C_": P.Code,
    "S_": P.State,
    "F_": P.StatusFlags,
    "SEG_": P.SegFlags,
    "JF_": P.JointFlags,
    "GF_": P.GlobalFlags,
}

#: header name -> the Python constant of aracmm.link.protocol with the same meaning
SCALARS = {
    "PROTOCOL_VERSION": "PROTOCOL_VERSION",
    "N_JOINTS": "N_JOINTS",
    "MAX_SEGMENTS_PER_FRAME": "MAX_SEGMENTS_PER_FRAME",
    "DEDUP_WINDOW": "DEDUP_WINDOW",
    "MAX_PAYLOAD": "MAX_PAYLOAD",
    "CONFIG_PART_SIZE": "CONFIG_PART_SIZE",
    "N_CONFIG_PARTS": "N_CONFIG_PARTS",
    "B_FLAG": "FLAG",
    "B_ESC": "ESC",
    "B_STOP": "STOP",
    "SEG_RESERVED": "SEG_RESERVED",
    "JF_RESERVED": "JOINT_RESERVED",
    "GF_RESERVED": "GLOBAL_RESERVED",
}

_SIM_DEFAULTS = inspect.signature(sim_board.SimBoard).parameters

#: firmware build values the simulated board advertises the same way (HELLO_REPLY)
SIMULATOR = {
    "FW_MAJOR": ("aracmm.sim.board.FW_VERSION[0]", sim_board.FW_VERSION[0]),
    "FW_MINOR": ("aracmm.sim.board.FW_VERSION[1]", sim_board.FW_VERSION[1]),
    "FW_PATCH": ("aracmm.sim.board.FW_VERSION[2]", sim_board.FW_VERSION[2]),
    "MAX_STEP_RATE": ("aracmm.sim.board.MAX_STEP_RATE", sim_board.MAX_STEP_RATE),
    "QUEUE_SIZE": ("SimBoard(queue_size=) default", _SIM_DEFAULTS["queue_size"].default),
    "RX_RING": ("SimBoard(rx_window=) default", _SIM_DEFAULTS["rx_window"].default),
}

#: defines with no Python counterpart, and why
FIRMWARE_ONLY = {
    "ARACMM_PROTOCOL_DEFS_H": "the include guard",
    "TX_RING": "the firmware's transmit buffer size; not on the wire",
}

#: codes only the simulator sends (the firmware cannot detect them), and why
SIMULATOR_ONLY_CODES = {
    "C_CRASH": "the probe body hit something: the simulator sees it, a real arm has no sensor",
}

#: Python constants of the wire the header does not define, and why
PYTHON_ONLY = {
    "HEADER_SIZE": "the frame layout (LEN SEQ TYPE); the firmware indexes the bytes",
    "CRC_SIZE": "the frame layout; the firmware uses _crc_xmodem_update",
    "ESC_XOR": "the escaping rule; the firmware xors with a literal",
    "MAX_WIRE_FRAME": "derived from MAX_PAYLOAD, HEADER_SIZE and CRC_SIZE",
    "SEGMENT_SIZE": "the segment record layout (the firmware's packed struct)",
    "MAX_SEGMENT_STEPS": "int16 of the segment record",
    "MAX_DELTA": "int16 of the segment record (MAX_SEGMENT_STEPS)",
    "MAX_SEGMENT_US": "uint16 of the segment record",
    "STATUS_SIZE": "the status block layout (the firmware's packed struct)",
    "GLOBAL_PART": "N_JOINTS: the part after the joints",
}

_DEFINE = re.compile(r"^[ \t]*#[ \t]*define[ \t]+(\w+)(?:[ \t]+(\S+))?", re.M)


def header_defines(text: str) -> dict[str, int | None]:
    """``NAME -> value`` of every ``#define`` (``None`` for a define without a value; C
    integer suffixes ``u``/``l`` dropped; a value that is not an integer is a test error)."""
    out: dict[str, int | None] = {}
    for m in _DEFINE.finditer(text):
        name, raw = m.group(1), m.group(2)
        if raw is None or raw.startswith("//"):
            out[name] = None
            continue
        out[name] = int(raw.rstrip("uUlL"), 0)
    return out


def python_side() -> dict[str, tuple[str, int]]:
    """Header name -> (where the Python value is, the value), for every constant the header
    should define."""
    out: dict[str, tuple[str, int]] = {}
    for prefix, enum in ENUMS.items():
        for member in enum:
            if prefix + str(member.name) in SIMULATOR_ONLY_CODES:
                continue
            out[prefix + str(member.name)] = (f"{enum.__name__}.{member.name}", int(member.value))
    for name, py in SCALARS.items():
        out[name] = (f"aracmm.link.protocol.{py}", int(getattr(P, py)))
    out.update(SIMULATOR)
    return out


def mismatches(header: dict[str, int | None], python: dict[str, tuple[str, int]]) -> list[str]:
    """One plain line per disagreement between the header and the Python side."""
    out = []
    for name, value in header.items():
        if name in FIRMWARE_ONLY:
            continue
        if name not in python:
            out.append(
                f"protocol_defs.h defines {name} = {value}, which has no Python counterpart"
                " (add it to aracmm.link.protocol, or to FIRMWARE_ONLY with the reason)"
            )
        elif value != python[name][1]:
            where, want = python[name]
            out.append(
                f"{name}: protocol_defs.h says {value}, {where} says {want}"
                f" (0x{value or 0:X} vs 0x{want:X})"
            )
    for name, (where, want) in python.items():
        if name not in header:
            out.append(f"{where} = {want} (0x{want:X}) has no #define {name} in protocol_defs.h")
    return out


# ------------------------------------------------------------------------------ the real files


def test_header_and_python_agree():
    problems = mismatches(header_defines(HEADER_TEXT), python_side())
    assert not problems, "\n".join(problems)


def test_every_python_wire_constant_is_checked_or_explained():
    """A new integer constant in aracmm.link.protocol must be compared with the header (or say
    why not): otherwise the two could drift without this test noticing."""
    checked = set(SCALARS.values())
    ints = {
        n
        for n in P.__all__
        if n.isupper() and isinstance(getattr(P, n), int) and not isinstance(getattr(P, n), Enum)
    }
    unexplained = sorted(ints - checked - set(PYTHON_ONLY))
    assert not unexplained, (
        f"constants neither compared with protocol_defs.h nor explained: {unexplained}"
    )
    stale = sorted((checked | set(PYTHON_ONLY)) - ints)
    assert not stale, f"listed here but not constants of aracmm.link.protocol: {stale}"


def test_the_header_parses_completely():
    defines = header_defines(HEADER_TEXT)
    # every #define line was understood (none hides behind an unusual spelling)
    assert len(defines) == len(re.findall(r"^\s*#\s*define\b", HEADER_TEXT, re.M))
    assert defines["MAX_STEP_RATE"] == 20000 and defines["ARACMM_PROTOCOL_DEFS_H"] is None


# ------------------------------------------------------------------------------ either side alone


def _edit(pattern: str, repl: str) -> dict[str, int | None]:
    text, n = re.subn(pattern, repl, HEADER_TEXT, flags=re.M)
    assert n == 1, pattern
    return header_defines(text)


@pytest.mark.parametrize(
    ("pattern", "repl", "expected"),
    [
        # a value changed in the header only
        (
            r"^#define C_TOO_FAST 0x1E$",
            "#define C_TOO_FAST 0x1F",
            "C_TOO_FAST: protocol_defs.h says 31, Code.TOO_FAST says 30",
        ),
        (
            r"^#define PROTOCOL_VERSION 1$",
            "#define PROTOCOL_VERSION 2",
            "PROTOCOL_VERSION: protocol_defs.h says 2",
        ),
        (
            r"^#define SEG_RESERVED 0xFC$",
            "#define SEG_RESERVED 0xF8",
            "SEG_RESERVED: protocol_defs.h says 248",
        ),
        (
            r"^#define B_STOP 0x18$",
            "#define B_STOP 0x19",
            "B_STOP: protocol_defs.h says 25, aracmm.link.protocol.STOP says 24",
        ),
        # a define removed from the header only
        (r"^#define T_HOMED 0xC5\n", "", "MsgType.HOMED = 197 (0xC5) has no #define T_HOMED"),
        (r"^#define F_LIMIT 0x40\n", "", "StatusFlags.LIMIT = 64 (0x40) has no #define F_LIMIT"),
        # a define added to the header only
        (
            r"^#define C_INTERNAL 0x4B$",
            "#define C_INTERNAL 0x4B\n#define C_OVERHEAT 0x4C",
            "defines C_OVERHEAT = 76, which has no Python counterpart",
        ),
        # a firmware build value the simulator mirrors
        (
            r"^#define QUEUE_SIZE 64",
            "#define QUEUE_SIZE 32",
            "QUEUE_SIZE: protocol_defs.h says 32, SimBoard(queue_size=) default says 64",
        ),
    ],
)
def test_a_header_edited_alone_is_reported(pattern, repl, expected):
    problems = mismatches(_edit(pattern, repl), python_side())
    assert len(problems) == 1, problems
    assert expected in problems[0]


def test_a_python_side_changed_alone_is_reported():
    header = header_defines(HEADER_TEXT)
    python = python_side()
    # a value changed on the Python side only
    changed = dict(python, C_QUEUE_FULL=("Code.QUEUE_FULL", 0x2B))
    assert mismatches(header, changed) == [
        "C_QUEUE_FULL: protocol_defs.h says 27, Code.QUEUE_FULL says 43 (0x1B vs 0x2B)"
    ]
    # a constant added on the Python side only
    added = dict(python, T_REBOOT=("MsgType.REBOOT", 0x16))
    assert mismatches(header, added) == [
        "MsgType.REBOOT = 22 (0x16) has no #define T_REBOOT in protocol_defs.h"
    ]
    # a constant removed on the Python side only
    removed = {k: v for k, v in python.items() if k != "C_WATCHDOG"}
    (line,) = mismatches(header, removed)
    assert line.startswith("protocol_defs.h defines C_WATCHDOG = 73, which has no Python")
