"""Opening an arm's port: :func:`open_arm`, the one way to open one (re-exported by
:mod:`aracmm.machine`, the machine contract's module, where the procedures' callers find it).

It lives apart from :mod:`aracmm.machine` so that a command that only talks to the board
(``aracmm status``, ``aracmm clear``) does not import the motion planning the machine contract
needs: this module imports nothing at the top but the errors; the driver and, for ``sim://``,
the simulator are imported when a port is opened.
"""

from __future__ import annotations

from typing import Any

from aracmm.errors import AracmmError


def _register_sim() -> None:
    from aracmm.sim.port import register

    register()


def check_port(port: str) -> str:
    """``port`` if it names a port; an empty or blank one (an unset variable in a script) is an
    error, never the simulator (which is only ever chosen by name: ``sim://``)."""
    if not isinstance(port, str) or not port.strip():
        raise AracmmError(
            "the port is empty (is $ARACMM_PORT set to an empty string?): give --port with a"
            " device (/dev/ttyACM0), a pyserial URL, or sim:// for the simulator"
        )
    return port


def open_arm(port: str, model: Any, **options: Any) -> Any:
    """A connected :class:`aracmm.link.arm.Arm` on ``port`` (a device, a pyserial URL or
    ``sim://...``, whose handler is registered here; an empty one is an error:
    :func:`check_port`) for ``model``; ``options`` go to the Arm (``configure``,
    ``allow_disable``). The one way to open an arm."""
    check_port(port)
    if port.startswith("sim://"):
        _register_sim()
    from aracmm.link.arm import Arm

    return Arm(port, model, **options)


__all__ = ["check_port", "open_arm"]
