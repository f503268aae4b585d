"""``aracmm jog``: the terminal front end of :mod:`aracmm.procedures.jog` (no curses: the
terminal in cbreak mode, keys read with ``select``, the screen redrawn with two ANSI codes)."""

from __future__ import annotations

import contextlib
import os
import select
import sys
from collections.abc import Iterator

import click

from aracmm.cli._common import main_group, usage_error
from aracmm.cli.kin import config_option
from aracmm.cli.link import port_option
from aracmm.config import load_model
from aracmm.machine import machine_session
from aracmm.procedures import jog as J

#: Escape sequences of the keys the jog knows, to key names.
ESCAPES = {
    "\x1b[A": "up",
    "\x1b[B": "down",
    "\x1b[C": "right",
    "\x1b[D": "left",
    "\x1bOA": "up",
    "\x1bOB": "down",
    "\x1bOC": "right",
    "\x1bOD": "left",
    "\x1b[5~": "pgup",
    "\x1b[6~": "pgdn",
}
#: How long to wait for the terminal's key repeat after the first chunk of a held key (its
#: initial delay is typically 250-600 ms) and after later ones (repeats come every 30-50 ms).
FIRST_REPEAT_S = 0.6
NEXT_REPEAT_S = 0.15


def split_keys(text: str) -> list[str]:
    """Key names of the characters and escape sequences in ``text``."""
    keys: list[str] = []
    i = 0
    while i < len(text):
        for seq, name in ESCAPES.items():
            if text.startswith(seq, i):
                keys.append(name)
                i += len(seq)
                break
        else:
            ch = text[i]
            keys.append("q" if ch in ("\x1b", "\x04") else ch)  # Esc, Ctrl-D: quit too
            i += 1
    return keys


def _partial_escape(data: bytes) -> bool:
    """``data`` ends inside an escape sequence (``ESC``, ``ESC [``, ``ESC [ 5`` ...)."""
    i = data.rfind(b"\x1b")
    if i < 0:
        return False
    tail = data[i:].decode("latin-1")
    return any(seq.startswith(tail) and seq != tail for seq in ESCAPES)


class Terminal:
    """Keys from a terminal in cbreak mode (restored at the end); the screen redrawn."""

    def __init__(self, fd: int) -> None:
        self.fd = fd
        self.pending: list[str] = []

    @contextlib.contextmanager
    def cbreak(self) -> Iterator[None]:
        import termios
        import tty

        saved = termios.tcgetattr(self.fd)
        try:
            tty.setcbreak(self.fd)
            yield
        finally:
            termios.tcsetattr(self.fd, termios.TCSADRAIN, saved)

    def read(self, timeout: float | None) -> list[str]:
        """The keys typed, waiting up to ``timeout`` s for the first (None: for ever)."""
        if self.pending:
            keys, self.pending = self.pending, []
            return keys
        ready, _, _ = select.select([self.fd], [], [], timeout)
        if not ready:
            return []
        data = os.read(self.fd, 256)
        if not data:
            return ["q"]  # end of input
        # an escape sequence cut between two reads: wait briefly for its end (a lone Esc quits)
        while _partial_escape(data) and select.select([self.fd], [], [], 0.05)[0]:
            more = os.read(self.fd, 256)
            if not more:
                break
            data += more
        return split_keys(data.decode("utf-8", "replace"))

    @staticmethod
    def draw(lines: list[str]) -> None:
        sys.stdout.write("\x1b[H\x1b[2J" + "\n".join(lines) + "\n")
        sys.stdout.flush()


def _held(term: Terminal, jogger: J.Jogger, key: str) -> None:
    """Continuous motion: one more chunk per repeat of ``key`` while the terminal repeats it."""
    wait = FIRST_REPEAT_S
    while True:
        keys = term.read(wait)
        if not keys:
            return
        if any(k != key for k in keys):
            term.pending = [k for k in keys if k != key]
            return
        ev = jogger.press(key, chunk=True)
        term.draw(jogger.screen())
        if ev.kind != "moved":
            return
        wait = NEXT_REPEAT_S


@main_group.command("jog")
@port_option
@config_option
@click.option(
    "--keys",
    default="",
    metavar="KEYS",
    help="Press these keys first (for scripts), e.g. 'm m 1 ] ] d q' (spaces are ignored);"
    " without a terminal the jog ends after them.",
)
def jog_cmd(port: str, config_path: str | None, keys: str) -> None:
    """Jog the arm from the keyboard, with a live readout of the tip pose and the joints.

    Modes (m): Cartesian in the base frame, Cartesian in the tool frame, joints. Steps ([ ]):
    0.1, 1 or 10 mm or degrees; four speed levels (, .); c: continuous motion while a key is
    held. Keys: d/a or right/left +X/-X, w/s or up/down +Y/-Y, r/f or PgUp/PgDn +Z/-Z; in joint
    mode 1-6 choose the joint and d/a turn it. Every step is checked for reach and joint limits
    before it moves (a refused step moves nothing); the probe watches every move, and a contact
    stops the arm, is reported with where the tip stopped, and the board is cleared. q quits
    with the arm still and the board ready. The board is homed first if it is not.

    Example: aracmm jog --keys "m m 1 ] ] d a q"
    """
    script = split_keys(keys.replace(" ", ""))
    interactive = sys.stdin.isatty() and sys.stdout.isatty()
    if not interactive and not script:
        raise usage_error("aracmm jog needs a terminal (or --keys for a script)")
    model = load_model(config_path)
    with machine_session(port, model) as machine:
        jogger = J.Jogger(machine, model)
        if interactive:
            term = Terminal(sys.stdin.fileno())
            term.pending = script
            with term.cbreak():
                _loop(term, jogger)
        else:
            for key in script:
                ev = jogger.press(key)
                click.echo(f"{key}: {ev.message}")
                if ev.kind == "quit":
                    break
        with contextlib.suppress(Exception):  # a halt left behind: the board ready again
            machine.recover()  # (CLEAR does nothing on a board that is not halted)
        x, y, z = (float(v) + 0.0 for v in machine.position())
        state = machine.arm.status().state.name
    click.echo(f"jog ended: tip at X {x:.3f} Y {y:.3f} Z {z:.3f} mm; board {state}")


def _loop(term: Terminal, jogger: J.Jogger) -> None:
    term.draw(jogger.screen())
    while True:
        for key in term.read(None):
            if key == " ":
                continue
            held = jogger.state.continuous and key in J.AXIS_KEYS
            ev = jogger.press(key, chunk=held)
            term.draw(jogger.screen())
            if ev.kind == "quit":
                return
            if held and ev.kind == "moved":
                _held(term, jogger, key)
