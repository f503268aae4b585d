"""Shared fixtures: the transports the link test suite runs against.

``transport`` is parametrised over :data:`TRANSPORTS`; each entry opens a connected
:class:`~aracmm.link.arm.Arm` to a board:

- ``sim``: ``sim://`` in-process (the pyserial URL handler :mod:`aracmm.sim.port`, registered
  once for the whole suite when this file is imported);
- ``pty``: the same simulator served on a real pseudo-terminal, opened with pyserial's real
  ``serial.Serial(path)``.

A test asks ``transport.arm(world="table", drop=0.01)``: keyword arguments that are ``sim://``
URL parameters configure the simulated board and its line; ``arm_kwargs`` go to ``Arm``.
``transport.board`` is the :class:`~aracmm.sim.board.SimBoard` of the last arm opened and
``transport.link`` its simulated line (None
where the board is not simulated in Python: tests that need it call
``transport.require_sim()``, which skips them elsewhere).

Adding the firmware in simavr is one more entry in :data:`TRANSPORTS` (and its id in
``params``): an opener that starts ``tests/simavr_rig.py``'s ``SimavrBoard()``, opens
``serial.Serial(board.port, 115200)`` and returns ``(arm, None, cleanup)`` (no SimLink); it
should skip a test that passes simulator-only parameters (faults, worlds) with
``pytest.skip``.
"""

from __future__ import annotations

import os
import urllib.parse
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import Any

import pytest
import serial
from hypothesis import settings

from aracmm.link.arm import Arm
from aracmm.sim.port import make_link, parse_sim_url, register
from aracmm.sim.pty import PtyServer

# Hypothesis draws its examples from a seed derived from each test (``derandomize``), so a
# run is repeatable like every other random draw of the suite; ARACMM_HYPOTHESIS=explore
# draws fresh examples each run (worth doing now and then: keep what it finds as @example).
settings.register_profile("repeatable", derandomize=True)
settings.register_profile("explore", derandomize=False)
settings.load_profile(os.environ.get("ARACMM_HYPOTHESIS", "repeatable"))

# pyserial learns ``sim://`` once for the whole suite (the link itself knows nothing of the
# simulator): every test that opens ``Arm("sim://...")`` relies on this.
register()

Opener = Callable[[dict[str, Any], dict[str, Any]], tuple[Arm, Any, Callable[[], None]]]


def _url(params: dict[str, Any]) -> str:
    return "sim://?" + urllib.parse.urlencode({k: str(v) for k, v in params.items()})


def _open_sim(params: dict[str, Any], kw: dict[str, Any]) -> tuple[Arm, Any, Callable[[], None]]:
    arm = Arm(_url(params), **kw)
    if kw.get("connect") is False:
        arm.open()
    return arm, arm.port.link, arm.close  # type: ignore[attr-defined]


#: Reply timeout (s) of the boards served by another thread or process (see _open_simavr).
LOADED_REPLY_TIMEOUT_S = 2.0
#: URL parameters that lose, delay or corrupt frames: their tests rely on the reply timeout
_LINK_FAULTS = {"drop", "corrupt", "delay_ms", "lose_after_s", "reset_after_s"}


def _open_pty(params: dict[str, Any], kw: dict[str, Any]) -> tuple[Arm, Any, Callable[[], None]]:
    link = make_link(parse_sim_url(_url(params)))
    faults = bool(set(params) & _LINK_FAULTS)
    server = PtyServer(link)
    path = server.start()
    if not faults:
        # the simulator serves from a thread of this process, behind the GIL and a loaded
        # machine's scheduler: without injected faults a reply is late, never lost (see
        # _open_simavr); the fault tests keep the 100 ms default their timing is made for
        kw.setdefault("reply_timeout_s", LOADED_REPLY_TIMEOUT_S)
    port = serial.Serial(path, 115200, timeout=0.01)
    try:
        arm = Arm(port, **kw)
    except BaseException:
        port.close()
        server.stop()
        raise

    def cleanup() -> None:
        arm.close()
        server.stop()

    return arm, link, cleanup


#: URL parameters that only the Python simulator understands (worlds, faults, ...).
_SIM_ONLY = {
    "world",
    "errors",
    "seed",
    "drop",
    "corrupt",
    "delay_ms",
    "reset_after_s",
    "lose_after_s",
    "fault_seed",
    "broken_switch",
    "stuck_switch",
    "queue",
    "rx_window",
    "per_frame",
    "config",
}


def _open_simavr(params: dict[str, Any], kw: dict[str, Any]) -> tuple[Arm, Any, Callable[[], None]]:
    """The real firmware, compiled for the ATmega2560, in simavr (tests/simavr_rig.py)."""
    from simavr_rig import SimavrBoard, require_tools

    require_tools()
    # an empty table is what the rig is: nothing to touch unless the test drives the probe pin
    sim_only = sorted(
        k for k in set(params) & _SIM_ONLY if not (k == "world" and params[k] == "table")
    )
    if sim_only:
        pytest.skip(f"simulator-only parameters {sim_only} (no world or faults in simavr)")
    board = SimavrBoard(home_switches=True)
    board.__enter__()
    # The rig is a process of its own that a loaded machine deschedules for a second at a time
    # (round trips of 1.25 s measured at a load of 7 on two cores, where the board answers in
    # 10 ms otherwise): with the 100 ms default, five resends of one frame ran out while the
    # board was merely behind (LinkTimeoutError in the middle of a test). The line itself
    # loses nothing and no simavr test injects faults, so a reply timeout only a hang
    # reaches costs nothing.
    kw.setdefault("reply_timeout_s", LOADED_REPLY_TIMEOUT_S)
    # The rig is not throttled to real time: on an idle machine simavr runs the firmware several
    # times faster than real time, so the link watchdog (1000 ms of the firmware's clock by
    # default) fired between keep-alives that follow the host's wall clock (250 ms apart). The
    # suite's simavr boards run without it unless a test configures one (test_watchdog,
    # tests/test_firmware_hazards.py's vanishing host); a real Mega runs in real time.
    if "board_config" not in kw:
        from aracmm.config import load_model
        from aracmm.link.protocol import BoardConfig, GlobalConfig

        kw["board_config"] = BoardConfig.from_model(
            load_model(), global_=GlobalConfig(watchdog_ms=0)
        )
    try:
        port = serial.Serial(board.port, 115200, timeout=0.01)
        arm = Arm(port, **kw)
    except BaseException:
        board.__exit__(None, None, None)
        raise

    def cleanup() -> None:
        try:
            arm.close()
        finally:
            board.__exit__(None, None, None)

    return arm, None, cleanup


#: name -> opener: the one driver suite runs against each.
TRANSPORTS: dict[str, Opener] = {"sim": _open_sim, "pty": _open_pty, "simavr": _open_simavr}


@dataclass
class Transport:
    name: str
    opener: Opener
    board: Any = None
    link: Any = None  #: the simulated line (SimLink: faults and their counters), or None
    cleanups: list[Callable[[], None]] = field(default_factory=list)

    @property
    def simulated(self) -> bool:
        return self.name in ("sim", "pty")

    def arm(self, arm_kwargs: dict[str, Any] | None = None, **params: Any) -> Arm:
        arm, link, cleanup = self.opener(params, dict(arm_kwargs or {}))
        self.link = link
        self.board = link.board if link is not None else None
        self.cleanups.append(cleanup)
        return arm

    def require_sim(self) -> Any:
        if self.board is None:
            pytest.skip(f"needs the Python simulator (transport {self.name})")
        return self.board

    def close(self) -> None:
        for c in reversed(self.cleanups):
            try:
                c()
            except Exception:  # pragma: no cover
                pass
        self.cleanups.clear()


@pytest.fixture(params=list(TRANSPORTS))
def transport(request: pytest.FixtureRequest) -> Iterator[Transport]:
    t = Transport(request.param, TRANSPORTS[request.param])
    yield t
    t.close()
