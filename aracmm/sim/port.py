"""``sim://``: the simulated board as a pyserial port (and the fault-injecting link under it).

pyserial finds URL handlers as modules named ``protocol_<scheme>`` in the packages listed in
``serial.protocol_handler_packages``. :func:`register` (called where a port is opened:
:func:`aracmm.machine.open_arm`, the ``aracmm sim`` command, the test suite's conftest) appends
``"aracmm.sim"`` there, whose :mod:`~aracmm.sim.protocol_sim` is this module's :class:`Serial`;
after that ``serial.serial_for_url("sim://?world=wing&seed=1")`` (or
``aracmm.link.arm.Arm("sim://...")``) returns a :class:`Serial` whose other end is a
:class:`~aracmm.sim.board.SimBoard`. The link itself knows nothing of the simulator.

URL parameters (all optional)::

    world=PATH|NAME   world file, or a name in aracmm/data/sim (wing, table, sphere); default wing
    errors=PRESET     override the world's error preset (ideal, realistic, as-built)
    seed=N            override the world's seed (the true arm's kinematic errors)
    homing_seed=N     seed the stream the homing jitter and the trigger noise are drawn from
                      (a new draw at every homing); without it, a fresh stream every time,
                      as a real arm's switches land differently at every homing
    config=PATH       the arm model the board drives (default: the host's default model)
    queue=N rx_window=N per_frame=N     board limits advertised in HELLO_REPLY
    broken_switch=J3  a limit switch that never triggers (HOMING_FAILED); stuck_switch=J3 one
                      that is always active; several joints: J2,J5
    stuck_probe=1     the probe input reads active all the time (stuck stylus, unwired probe)
    body=0            model the ball alone: no stylus shaft trigger, no CRASH of the probe body
                      (for worlds whose artefacts of several placements are all present at once)
    estop=1           the E-stop input is active from the start
    board_config=PATH the board starts configured for this arm model (as if an earlier session
                      with another model had configured it): a config mismatch
    faults (see :class:`Faults`): drop=P corrupt=P delay_ms=MS reset_after_s=S lose_after_s=S
                      fault_seed=N

An unknown parameter or a bad value is a :class:`SimPortError` (one line).
"""

from __future__ import annotations

import math
import os
import time
import urllib.parse
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import serial
from serial.serialutil import PortNotOpenError, SerialBase, SerialException

from aracmm.config import data_path, load_model
from aracmm.errors import AracmmError
from aracmm.link.protocol import BoardConfig
from aracmm.sim.board import SimBoard
from aracmm.sim.world import load_world

DEFAULT_WORLD = "wing"


class SimPortError(AracmmError, SerialException):
    """A ``sim://`` URL that cannot be opened (unknown parameter, bad value, missing world)."""


@dataclass(frozen=True)
class Faults:
    """Faults of the simulated line, applied independently to each frame in each direction.

    ``drop``: probability that a frame loses one of its bytes; ``corrupt``: probability that one
    bit of one byte inside a frame flips (on the host-to-board side never into a STOP byte: a
    noise-created STOP halts the arm, the safe side, and is tested on its own); ``delay_ms``:
    every board frame reaches the host this much later (wall clock); ``reset_after_s``: the
    board resets (brown-out) once its clock passes this (simulated seconds since boot);
    ``lose_after_s``: the link goes dead (nothing passes either way) once the board's clock
    passes this.
    """

    drop: float = 0.0
    corrupt: float = 0.0
    delay_ms: float = 0.0
    reset_after_s: float = math.inf
    lose_after_s: float = math.inf
    seed: int = 0


@dataclass
class LinkCounters:
    frames_dropped: int = 0  #: frames that lost a byte
    frames_corrupted: int = 0
    resets: int = 0
    lost: bool = False


class SimLink:
    """The wire between the host and a :class:`SimBoard`, with :class:`Faults`.

    The host side calls :meth:`host_write` and :meth:`host_read`; :meth:`pump` moves the
    board's frames to the host side (with their wall-clock release time).
    """

    def __init__(self, board: SimBoard, faults: Faults | None = None) -> None:
        self.board = board
        self.faults = faults or Faults()
        self.rng = np.random.default_rng(self.faults.seed)
        self.counters = LinkCounters()
        self._out: list[tuple[float, bytes]] = []  # (release wall time, bytes)
        self._reset_done = False

    # -- faults
    def _check_clock(self) -> None:
        f = self.faults
        t = self.board.stats.sim_time_us * 1e-6
        if not self._reset_done and t >= f.reset_after_s:
            self._reset_done = True
            self.counters.resets += 1
            self.board.reset()
        if t >= f.lose_after_s:
            self.counters.lost = True

    def _damage(self, frame: bytes, host_to_board: bool) -> bytes:
        f = self.faults
        if len(frame) < 3:
            return frame
        if f.corrupt and self.rng.random() < f.corrupt:
            b = bytearray(frame)
            i = int(self.rng.integers(1, len(b) - 1))
            bits = self.rng.permutation(8)
            for bit in bits:
                v = b[i] ^ (1 << int(bit))
                if not (host_to_board and v == 0x18):
                    b[i] = v
                    break
            frame = bytes(b)
            self.counters.frames_corrupted += 1
        if f.drop and self.rng.random() < f.drop:
            i = int(self.rng.integers(0, len(frame)))
            frame = frame[:i] + frame[i + 1 :]
            self.counters.frames_dropped += 1
        return frame

    @staticmethod
    def _split(data: bytes) -> list[bytes]:
        """Cut a chunk into frames (``7E ... 7E``) and the bytes between them."""
        out: list[bytes] = []
        i = 0
        n = len(data)
        while i < n:
            if data[i] == 0x7E:
                j = data.find(b"\x7e", i + 1)
                if j < 0:
                    out.append(data[i:])
                    break
                if j == i + 1:
                    out.append(data[i : i + 1])
                    i += 1
                    continue
                out.append(data[i : j + 1])
                i = j + 1
            else:
                j = data.find(b"\x7e", i)
                j = n if j < 0 else j
                out.append(data[i:j])
                i = j
        return out

    # -- host side
    def host_write(self, data: bytes) -> None:
        self._check_clock()
        if self.counters.lost:
            return
        f = self.faults
        if f.drop or f.corrupt:
            data = b"".join(self._damage(p, True) for p in self._split(bytes(data)))
        self.board.receive(data)
        self.pump()

    def pump(self) -> None:
        """Move the board's new frames to the host side."""
        frames = self.board.take_output()
        if not frames or self.counters.lost:
            return
        f = self.faults
        release = time.monotonic() + f.delay_ms * 1e-3
        for fr in frames:
            if f.drop or f.corrupt:
                fr = self._damage(fr, False)
            self._out.append((release, fr))

    def released(self, now: float | None = None) -> int:
        now = time.monotonic() if now is None else now
        return sum(len(b) for t, b in self._out if t <= now)

    def next_release(self) -> float | None:
        return self._out[0][0] if self._out else None

    def host_read(self, size: int, now: float | None = None) -> bytes:
        now = time.monotonic() if now is None else now
        buf = bytearray()
        while self._out and self._out[0][0] <= now and len(buf) < size:
            t, b = self._out[0]
            take = size - len(buf)
            buf += b[:take]
            if take >= len(b):
                self._out.pop(0)
            else:
                self._out[0] = (t, b[take:])
        return bytes(buf)

    def clear_host_input(self) -> None:
        self._out.clear()

    def step(self, budget_us: float = math.inf) -> bool:
        """The host is waiting: let the board run until it says something (or for at most
        ``budget_us`` of simulated time). False if nothing moves (so waiting longer is
        pointless)."""
        self._check_clock()
        if self.counters.lost:
            return False
        if not self.board.moving:
            return False
        self.board.advance(budget_us)
        self._check_clock()
        self.pump()
        return True

    def idle(self, dt_s: float) -> None:
        self.board.idle(dt_s * 1e6)
        self._check_clock()
        self.pump()


# ------------------------------------------------------------------------------ URL parsing


@dataclass
class SimOptions:
    world: str = DEFAULT_WORLD
    errors: str | None = None
    seed: int | None = None
    homing_seed: int | None = None
    config: str | None = None
    queue: int = 64
    rx_window: int = 256
    per_frame: int = 4
    broken_switches: int = 0
    stuck_switches: int = 0
    stuck_probe: bool = False
    estop: bool = False
    body: bool = True
    board_config: str | None = None
    faults: Faults = field(default_factory=Faults)


def _joint_mask(text: str, key: str) -> int:
    mask = 0
    for part in text.split(","):
        p = part.strip().upper().removeprefix("J")
        if not p.isdigit() or not 1 <= int(p) <= 6:
            raise SimPortError(f"sim:// parameter {key}: {text!r} is not a joint list like J3,J5")
        mask |= 1 << (int(p) - 1)
    return mask


def parse_sim_url(url: str) -> SimOptions:
    """The options of a ``sim://`` URL (see the module docstring)."""
    parts = urllib.parse.urlsplit(url)
    if parts.scheme != "sim":
        raise SimPortError(f"not a sim:// URL: {url!r}")
    opts = SimOptions()
    fault_kw: dict[str, float | int] = {}
    query = urllib.parse.parse_qs(parts.query, keep_blank_values=True)
    if parts.netloc or parts.path.strip("/"):
        # sim://wing is a shorthand for sim://?world=wing
        opts.world = (parts.netloc + parts.path).strip("/")
    for key, values in query.items():
        v = values[-1]

        def num(lo: float, hi: float, key: str = key, v: str = v) -> float:
            try:
                x = float(v)
            except ValueError:
                raise SimPortError(f"sim:// parameter {key}: {v!r} is not a number") from None
            if not (lo <= x <= hi) or math.isnan(x):
                raise SimPortError(f"sim:// parameter {key}: {v} is not in {lo:g}..{hi:g}")
            return x

        def integer(lo: int, hi: int, key: str = key, v: str = v) -> int:
            x = num(lo, hi)
            if x != int(x):
                raise SimPortError(f"sim:// parameter {key}: {v} is not an integer")
            return int(x)

        if key == "world":
            opts.world = v
        elif key == "errors":
            opts.errors = v
        elif key == "seed":
            opts.seed = integer(0, 2**32 - 1)
        elif key == "config":
            opts.config = v
        elif key == "queue":
            opts.queue = integer(1, 255)
        elif key == "rx_window":
            opts.rx_window = integer(64, 65535)
        elif key == "per_frame":
            opts.per_frame = integer(1, 4)
        elif key == "broken_switch":
            opts.broken_switches = _joint_mask(v, key)
        elif key == "stuck_switch":
            opts.stuck_switches = _joint_mask(v, key)
        elif key in ("stuck_probe", "estop", "body"):
            setattr(opts, key, bool(integer(0, 1)))
        elif key == "board_config":
            opts.board_config = v
        elif key in ("drop", "corrupt"):
            fault_kw[key] = num(0.0, 1.0)
        elif key == "delay_ms":
            fault_kw[key] = num(0.0, 60_000.0)
        elif key in ("reset_after_s", "lose_after_s"):
            fault_kw[key] = num(0.0, 1e9)
        elif key == "homing_seed":
            opts.homing_seed = integer(0, 2**32 - 1)
        elif key == "fault_seed":
            fault_kw["seed"] = integer(0, 2**32 - 1)
        else:
            raise SimPortError(
                f"sim:// has no parameter {key!r}; known: world, errors, seed, homing_seed, config,"
                " queue, rx_window, per_frame, broken_switch, stuck_switch, stuck_probe, estop,"
                " body, board_config, drop, corrupt,"
                " delay_ms, reset_after_s, lose_after_s, fault_seed"
            )
    opts.faults = Faults(**fault_kw)  # type: ignore[arg-type]
    return opts


def world_path(name: str) -> Path:
    """A world file: a path, or a name in the package's worlds (``wing``:
    ``aracmm/data/sim/wing.toml``, also reachable as ``configs/sim/wing.toml``)."""
    p = Path(name)
    if p.suffix == ".toml" or os.sep in name or "/" in name:
        return p
    return data_path("sim", f"{name}.toml")


def make_link(opts: SimOptions) -> SimLink:
    """Build the world, the board and the link of a set of options."""
    world = load_world(world_path(opts.world))
    if opts.errors is not None or opts.seed is not None:
        world = world.with_errors(opts.errors, opts.seed)
    model = load_model(opts.config)
    board = SimBoard(
        model,
        world,
        queue_size=opts.queue,
        rx_window=opts.rx_window,
        max_segments_per_frame=opts.per_frame,
        broken_switches=opts.broken_switches,
        stuck_switches=opts.stuck_switches,
        homing_seed=opts.homing_seed,
        stuck_probe=opts.stuck_probe,
        estop=opts.estop,
        probe_body=opts.body,
        board_config=None
        if opts.board_config is None
        else BoardConfig.from_model(load_model(opts.board_config)),
    )
    return SimLink(board, opts.faults)


# ------------------------------------------------------------------------------ the port


class Serial(SerialBase):
    """A pyserial port whose other end is the simulated board (``sim://...``).

    Reading while the board moves runs the board (lockstep, see :mod:`aracmm.sim.board`);
    reading while it is idle waits in real time. A rising DTR edge resets the board, as on a
    Mega. ``.link`` and ``.board`` give tests access to the simulation.
    """

    link: SimLink
    is_open: bool
    _ahead_s = 0.0  # how far lockstep steps ran the board ahead of the wall clock (s)

    def open(self) -> None:
        if self._port is None:
            raise SerialException("Port must be configured before it can be used.")
        if self.is_open:
            raise SerialException("Port is already open.")
        opts = parse_sim_url(str(self._port))
        self.link = make_link(opts)
        self._wall = time.monotonic()
        self._ahead_s = 0.0
        self.is_open = True

    @property
    def board(self) -> SimBoard:
        return self.link.board

    def from_url(self, url: str) -> str:  # pragma: no cover - parse_sim_url does the work
        parse_sim_url(url)
        return url

    def _reconfigure_port(self) -> None:
        pass

    def close(self) -> None:
        self.is_open = False

    def _tick(self) -> None:
        now = time.monotonic()
        self.link.idle(now - self._wall)
        self._wall = now

    def link_clock(self) -> float:
        """The clock (s) the driver times this board by (``Transport.now``: reply timeouts,
        the keep-alive): the wall clock plus the time the board ran ahead of it in lockstep
        steps, so that a lost frame is resent, and the watchdog fed, after as much of the
        board's time as on a real arm, and time still passes while the board does not run."""
        return time.monotonic() + self._ahead_s

    def _step_budget_us(self) -> float:
        """How far one lockstep step may run the board: with its watchdog on, a quarter of
        the watchdog time, so that a waiting host gets control back (and sends its keep-alive
        PING) before the watchdog could fire; else until the board says something."""
        cfg = self.link.board.cfg
        wd = cfg.global_.watchdog_ms if cfg is not None else 0
        return wd * 250.0 if wd else math.inf

    @property
    def in_waiting(self) -> int:
        if not self.is_open:
            raise PortNotOpenError()
        self._tick()
        self.link.pump()
        return self.link.released()

    def read(self, size: int = 1) -> bytes:
        if not self.is_open:
            raise PortNotOpenError()
        timeout = self._timeout
        deadline = None if timeout is None else time.monotonic() + timeout
        buf = bytearray()
        while len(buf) < size:
            self._tick()
            buf += self.link.host_read(size - len(buf))
            if len(buf) >= size:
                break
            nxt = self.link.next_release()
            now = time.monotonic()
            if nxt is not None and nxt <= now:
                continue
            if nxt is None:
                budget = self._step_budget_us()
                t0, sim0 = now, self.link.board.now_us
                ran = self.link.step(budget)
                dt = (self.link.board.now_us - sim0) * 1e-6 - (time.monotonic() - t0)
                self._ahead_s += max(0.0, dt)
                if ran:
                    if math.isfinite(budget) and self.link.next_release() is None:
                        break  # the budget ran out in silence: the host's turn (keep-alive)
                    continue
            if deadline is not None and now >= deadline:
                break
            if buf and nxt is None:
                break  # return what arrived rather than wait for more
            wait = 0.05 if deadline is None else deadline - now
            if nxt is not None:
                wait = min(wait, nxt - now)
            time.sleep(max(0.0, wait))
        return bytes(buf)

    def write(self, data: bytes) -> int:
        if not self.is_open:
            raise PortNotOpenError()
        self._tick()
        b = bytes(data)
        self.link.host_write(b)
        return len(b)

    def reset_input_buffer(self) -> None:
        self.link.clear_host_input()

    def reset_output_buffer(self) -> None:
        pass

    def _update_dtr_state(self) -> None:
        if self.is_open and self._dtr_state:
            self.link.board.reset(reset_cause=2)
            self.link.pump()

    def _update_rts_state(self) -> None:
        pass

    def _update_break_state(self) -> None:
        pass

    @property
    def cts(self) -> bool:
        return True

    @property
    def dsr(self) -> bool:
        return True

    @property
    def ri(self) -> bool:
        return False

    @property
    def cd(self) -> bool:
        return True


def register() -> None:
    """Make ``serial.serial_for_url`` know ``sim://`` (idempotent)."""
    if "aracmm.sim" not in serial.protocol_handler_packages:
        serial.protocol_handler_packages.append("aracmm.sim")
