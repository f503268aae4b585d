"""Signals as interrupts: SIGTERM (and SIGHUP) end a command the way Ctrl-C does, and a
second signal while the arm is being stopped and retracted waits for that to finish.

:func:`interrupts_as_keyboard` is installed once around a command (:class:`aracmm.cli.AracmmGroup`):
inside it SIGTERM and SIGHUP raise :class:`KeyboardInterrupt` like SIGINT, so every procedure's
Ctrl-C handling (stop, retract, keep the journal, say how to resume) also answers them.
:func:`deferred_interrupts` wraps such handling: a signal arriving inside is remembered and
noted on stderr, not raised, so a double Ctrl-C cannot leave the board halted half way through
its recovery. Both do nothing outside the main thread (signal handlers live there only).
"""

from __future__ import annotations

import contextlib
import signal
import sys
import threading
from collections.abc import Iterator
from types import FrameType
from typing import Any

#: The signals that end a command like Ctrl-C does.
TERMINATING = tuple(
    s for s in (signal.SIGINT, signal.SIGTERM, getattr(signal, "SIGHUP", None)) if s is not None
)


def _main_thread() -> bool:
    return threading.current_thread() is threading.main_thread()


def _raise_interrupt(signum: int, frame: FrameType | None) -> None:
    raise KeyboardInterrupt


@contextlib.contextmanager
def interrupts_as_keyboard() -> Iterator[None]:
    """Inside: SIGTERM and SIGHUP raise :class:`KeyboardInterrupt` (as SIGINT does)."""
    if not _main_thread():
        yield
        return
    old: dict[int, Any] = {}
    for s in TERMINATING:
        if s == signal.SIGINT:
            continue
        with contextlib.suppress(OSError, ValueError):
            prev = signal.signal(s, _raise_interrupt)
            if prev is signal.SIG_IGN:  # e.g. SIGHUP under nohup: stays ignored
                signal.signal(s, prev)
            else:
                old[s] = prev
    try:
        yield
    finally:
        for s, h in old.items():
            with contextlib.suppress(OSError, ValueError, TypeError):
                signal.signal(s, h)


@contextlib.contextmanager
def deferred_interrupts(what: str = "stopping the arm") -> Iterator[list[int]]:
    """Inside: SIGINT, SIGTERM and SIGHUP are noted (on stderr, and in the list yielded), not
    raised, so that ``what`` finishes. They are restored at the end (nothing re-raised: the
    caller is already handling an interrupt)."""
    seen: list[int] = []
    if not _main_thread():
        yield seen
        return

    def note(signum: int, frame: FrameType | None) -> None:
        seen.append(signum)
        with contextlib.suppress(Exception):
            sys.stderr.write(f"\naracmm: {what} first; one moment\n")
            sys.stderr.flush()

    old: dict[int, Any] = {}
    for s in TERMINATING:
        with contextlib.suppress(OSError, ValueError):
            old[s] = signal.signal(s, note)
    try:
        yield seen
    finally:
        for s, h in old.items():
            with contextlib.suppress(OSError, ValueError, TypeError):
                signal.signal(s, h)
