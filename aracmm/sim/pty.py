"""The simulated board on a pseudo-terminal (``aracmm sim --pty``).

:class:`PtyServer` opens a pty pair, puts the slave side in raw mode (and keeps it open, so the
line settings survive hosts coming and going) and serves a
:class:`~aracmm.sim.port.SimLink` on the master side. Any program that opens the
slave path (pyserial's real ``Serial``, a terminal program) talks to the simulated board as to
a Mega on ``/dev/ttyACM0``.

Lockstep: while the board moves, it runs whenever the host has sent nothing for ``idle_s``
(1 ms), until it has something to say, so simulated motion runs much faster than real time.
Two things follow the wall clock instead, as on a real board, because the host does:

- the last queued segment of a chained move runs no faster than real time (the host owes the
  next segment, and a real board would give it that segment's duration to send it: a host
  thread that loses the processor for a few milliseconds does not starve the queue);
- the link watchdog (``watchdog_ms``, docs/protocol.md 11.5) counts the wall time without a
  valid frame from the host, leaving out the time the board itself spends simulating, since
  the host's keep-alive PINGs follow its wall clock.

The board sends BOOT once, when the server starts. pyserial flushes the input when it opens a
port, so a host that connects later does not see it (as with a board that was not reset on
open); the driver then greets the board without waiting for BOOT (pty ports cannot reset it).
"""

from __future__ import annotations

import math
import os
import select
import threading
import time
import tty
from typing import Any


class PtyServer:
    """Serve ``link`` on a new pseudo-terminal; :attr:`path` is the slave's path."""

    def __init__(self, link: Any, *, idle_s: float = 0.001) -> None:
        self.link = link
        self.idle_s = idle_s
        self.master, self.slave = os.openpty()
        tty.setraw(self.slave)
        self.path = os.ttyname(self.slave)
        self._stop_r, self._stop_w = os.pipe()
        self._running = False
        self._thread: threading.Thread | None = None
        self.error: BaseException | None = None

    @property
    def board(self) -> Any:
        return self.link.board

    def start(self) -> str:
        """Serve in a background thread; returns the slave path."""
        self._running = True
        self._thread = threading.Thread(target=self._serve_safe, name="aracmm-sim-pty", daemon=True)
        self._thread.start()
        return self.path

    def _serve_safe(self) -> None:
        try:
            self.serve()
        except BaseException as exc:  # pragma: no cover - reported to the owner
            self.error = exc

    def serve(self) -> None:
        """Serve until :meth:`stop` (or KeyboardInterrupt when run in the foreground)."""
        self._running = True
        link = self.link
        board = link.board
        board.watchdog_on_sim_time = False  # the wall clock's, below
        last = t_step = time.monotonic()
        quiet = 0.0  # wall seconds without a valid frame from the host (not counting steps)
        frames_in = board.stats.frames_in
        while self._running:
            now = time.monotonic()
            link.idle(now - last)
            quiet += now - last
            last = now
            wd = board.watchdog_us * 1e-6
            if wd and board.moving and quiet >= wd:
                board.watchdog_expired()
            link.pump()
            data = link.host_read(1 << 16)
            if data:
                self._write_all(data)
            nxt = link.next_release()
            if link.board.moving and not link.counters.lost:
                timeout = self.idle_s
            else:
                timeout = 0.05
            if nxt is not None:
                timeout = max(0.0, min(timeout, nxt - time.monotonic()))
            r, _, _ = select.select([self.master, self._stop_r], [], [], timeout)
            if self._stop_r in r:
                break
            if self.master in r:
                try:
                    chunk = os.read(self.master, 4096)
                except OSError:
                    chunk = b""
                if chunk:
                    link.host_write(chunk)
                    if board.stats.frames_in != frames_in:
                        frames_in = board.stats.frames_in
                        quiet = 0.0
                continue
            if nxt is None or nxt > time.monotonic():
                now = time.monotonic()
                budget = (now - t_step) * 1e6 if board.awaiting_successor else math.inf
                link.step(budget)
                t_step = time.monotonic()
                last += t_step - now  # the board's own computing is no host silence

    def _write_all(self, data: bytes) -> None:
        view = memoryview(data)
        while view:
            try:
                n = os.write(self.master, view)
            except BlockingIOError:  # pragma: no cover
                time.sleep(0.001)
                continue
            view = view[n:]

    def stop(self) -> None:
        self._running = False
        try:
            os.write(self._stop_w, b"x")
        except OSError:  # pragma: no cover
            pass
        if self._thread is not None:
            self._thread.join(timeout=5)
        for fd in (self.master, self.slave, self._stop_r, self._stop_w):
            try:
                os.close(fd)
            except OSError:
                pass

    def __enter__(self) -> PtyServer:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()
