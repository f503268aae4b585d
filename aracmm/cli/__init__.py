"""The ``aracmm`` command line: a thin click layer over the library.

Each command parses its arguments, calls one library function (for what the arm does: one
procedure of :mod:`aracmm.procedures`) and prints the result (``--json`` for machines). Errors
a user can cause are :class:`~aracmm.errors.AracmmError`; they are turned into one line on
stderr and exit code 2 in one place (:class:`AracmmGroup`, in :mod:`aracmm.cli._common`).

The commands are registered lazily (:data:`COMMANDS`): ``aracmm fk`` imports the kinematics,
not the comparison code, its libraries or the procedures; ``aracmm --help`` imports none of the
command modules. ``tests/test_startup.py`` checks that the table matches the commands.
"""

from __future__ import annotations

import sys

from aracmm.cli._common import AracmmGroup, main_group

#: Every top-level command: name -> (the module that registers it, its short help as click
#: makes it from the help text, at most 80 characters: ``aracmm --help`` shows it, at click's
#: width of at most 80 columns, without importing the module).
COMMANDS: dict[str, tuple[str, str]] = {
    "align": (
        "aracmm.cli.align",
        "Find where the part is: touch its datum features as PLAN says, fit the part...",
    ),
    "asme-test": (
        "aracmm.cli.metrology",
        "Performance tests after ASME B89.4.22 / ISO 10360 (applied to a motorised arm...",
    ),
    "calibrate": ("aracmm.cli.calibrate", "Calibrate the arm's kinematics with its own probe."),
    "chamfer": (
        "aracmm.cli.compare",
        "Compare SCAN (STL, PLY, CSV or XYZ, mm) with the reference REF (STL or PLY...",
    ),
    "clear": (
        "aracmm.cli.link",
        "Clear a halted board so that it accepts motion again; moves nothing.",
    ),
    "config": ("aracmm.cli.kin", "Inspect and check arm model files."),
    "doctor": (
        "aracmm.cli.doctor",
        "Check an installation: the port, the firmware and protocol versions, the...",
    ),
    "firmware": ("aracmm.cli.firmware", "Build and upload the Arduino Mega 2560 firmware."),
    "fit": ("aracmm.cli.fit", "Fit a sphere, plane or circle to points by orthogonal distances."),
    "fk": (
        "aracmm.cli.kin",
        "Forward kinematics: joint angles (deg) to the probe tip's pose (mm, deg).",
    ),
    "home": (
        "aracmm.cli.link",
        "Configure the board if needed, clear it if it is halted, enable the motors,...",
    ),
    "ik": (
        "aracmm.cli.kin",
        "Inverse kinematics: a probe-tip pose (mm, deg) to joint angles (deg).",
    ),
    "inspect": (
        "aracmm.cli.inspect",
        "Inspect PART (its CAD model, STL or PLY, mm) along its surface normals.",
    ),
    "jog": (
        "aracmm.cli.jog",
        "Jog the arm from the keyboard, with a live readout of the tip pose and the...",
    ),
    "move": (
        "aracmm.cli.motion",
        "Move the probe tip to X Y Z [RX RY RZ] (or @NAME, a taught point): a straight...",
    ),
    "probe-point": (
        "aracmm.cli.probe_point",
        "Measure one point: approach along --direction to a contact, report it.",
    ),
    "qualify": (
        "aracmm.cli.metrology",
        "Probe qualification on a reference sphere: the effective tip diameter and the...",
    ),
    "scan": (
        "aracmm.cli.scan",
        "Scan a part on a grid: probe every point, write STL, PLY, CSV and a report.",
    ),
    "sim": ("aracmm.cli.link", "Serve the simulated board on a pseudo-terminal until interrupted."),
    "status": (
        "aracmm.cli.link",
        "Show the board: firmware, state, joint positions, alarms and link statistics.",
    ),
    "teach": (
        "aracmm.cli.teach",
        "Store where the probe tip is now as the point NAME in the points file; then...",
    ),
    "where": (
        "aracmm.cli.teach",
        "Print where the probe tip is: the ball centre X Y Z (mm, base frame,...",
    ),
}

main_group.lazy.update(COMMANDS)

__all__ = ["COMMANDS", "AracmmGroup", "main", "main_group"]


def main() -> None:
    """The ``aracmm`` program. Once the command has ended (its message printed, its exit code
    set), a further Ctrl-C or SIGTERM is ignored: a second interrupt sent while the first was
    being handled would otherwise land in the interpreter's exit and kill the process by the
    signal (exit -2) after everything had been saved and said. One that lands before the
    command's own handler has run is reported as an interruption (exit 2)."""
    import signal

    from aracmm.signals import TERMINATING

    def quiet() -> None:
        for sig in TERMINATING:
            signal.signal(sig, signal.SIG_IGN)

    try:
        main_group(prog_name="aracmm")
    except SystemExit:
        quiet()
        raise
    except KeyboardInterrupt:
        quiet()
        print("aracmm: interrupted", file=sys.stderr)
        sys.exit(2)
