"""Jogging the arm (``aracmm jog``): key events in, small checked moves out.

:class:`Jogger` takes one key at a time (names such as ``"d"``, ``"right"``, ``"pgup"``) and a
:class:`~aracmm.machine.Machine` with joint moves (:class:`~aracmm.machine.ArmMachine`), and
keeps the jog's state: the mode (Cartesian in the base frame, Cartesian in the tool frame, or
joints), the step (0.1, 1 or 10 mm or degrees), the speed level, continuous motion. The
terminal front end (:mod:`aracmm.cli.jog`) reads keys and draws :meth:`Jogger.screen`.

Every step is checked before anything moves: a Cartesian target must be within reach and the
joint limits with the tool's present orientation (IK), and its straight line must pass the
planner's checks (reach, limits, singularities, branch jumps along the path); a joint target
must be inside its joint's limits. A refused step moves nothing and says why. The probe watches
every move: a contact halts the board at once (PROBE_UNEXPECTED, its step counters latched);
the jogger says where the tip stopped and clears the board, so jogging on (away from the
contact: the board lets a move start with the stylus deflected) works at once.

Continuous motion: with it on, each key event moves one chunk of :data:`CHUNK_S` seconds at
the speed level instead of one step; the front end keeps sending the key while the terminal
repeats it (the key held) and stops when the repeats stop. The arm stops between chunks (each
is its own move), so a held key moves in short, even strides.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from aracmm import kinematics as K
from aracmm import transforms as tf
from aracmm.errors import AracmmError
from aracmm.machine import ProbeUnexpected, check_reachable
from aracmm.motion import MoveRefusedError

F64 = NDArray[np.float64]

#: Step sizes (mm in the Cartesian modes, degrees in joint mode).
STEPS = (0.1, 1.0, 10.0)
#: Tip speeds of the speed levels (mm/s) ...
SPEEDS_MM_S = (2.0, 10.0, 30.0, 60.0)
#: ... and the fraction of each joint's speed limit in joint mode.
JOINT_FRACTIONS = (0.02, 0.1, 0.3, 0.6)
#: The modes, in the order ``m`` cycles through them.
MODES = ("base", "tool", "joint")
#: One chunk of continuous motion lasts this long at the speed level (s).
CHUNK_S = 0.25
#: A Cartesian step starts from the last one's aim if the tip is this close to it (mm).
AIM_MM = 0.5

#: Cartesian keys: (axis, sign); in joint mode the X pair moves the selected joint.
AXIS_KEYS: dict[str, tuple[int, int]] = {
    "d": (0, 1),
    "right": (0, 1),
    "a": (0, -1),
    "left": (0, -1),
    "w": (1, 1),
    "up": (1, 1),
    "s": (1, -1),
    "down": (1, -1),
    "r": (2, 1),
    "pgup": (2, 1),
    "f": (2, -1),
    "pgdn": (2, -1),
}
#: The key list shown on screen and in docs/first-run.md.
HELP = (
    "d/a or right/left: +X/-X    w/s or up/down: +Y/-Y    r/f or PgUp/PgDn: +Z/-Z",
    "joint mode: 1-6 choose the joint, d/a (right/left) turn it +/-",
    "m: mode (base, tool, joint)   [ ]: step 0.1 / 1 / 10   , .: speed   c: continuous",
    "q: quit (the arm stays where it is, the board ready)",
)


@dataclass
class JogState:
    """What the keys have set."""

    mode: str = "base"
    step_index: int = 1  # 1 mm / 1 deg
    speed_index: int = 1  # 10 mm/s
    joint: int = 0  # 0..5: J1..J6
    continuous: bool = False

    @property
    def step(self) -> float:
        return STEPS[self.step_index]

    @property
    def speed_mm_s(self) -> float:
        return SPEEDS_MM_S[self.speed_index]

    @property
    def joint_fraction(self) -> float:
        return JOINT_FRACTIONS[self.speed_index]


@dataclass
class JogEvent:
    """What one key did: ``kind`` is ``"moved"``, ``"refused"`` (nothing moved), ``"contact"``
    (the probe touched: the arm stopped there), ``"fault"`` (another halt), ``"set"`` (a setting
    changed), ``"quit"`` or ``"unknown"``; ``message`` says it in one line."""

    kind: str
    message: str
    where: tuple[float, ...] | None = None

    def to_dict(self) -> dict[str, Any]:
        return {"kind": self.kind, "message": self.message, "where": self.where}


@dataclass
class Jogger:
    """The jog of ``machine`` (an :class:`~aracmm.machine.ArmMachine`: it needs
    ``move_joints``) for the arm ``model`` (see the module docstring)."""

    machine: Any
    model: Any
    state: JogState = field(default_factory=JogState)
    events: list[JogEvent] = field(default_factory=list)
    #: where the last Cartesian step aimed: the next one starts from there (while the tip is
    #: within :data:`AIM_MM` of it), so that steps do not add up their step-quantization errors
    aim: F64 | None = None

    # ------------------------------------------------------------------ readout

    def readout(self) -> tuple[F64, F64, F64]:
        """The ball centre (mm), the tool's X-Y-Z angles (deg) and the joints (deg) now."""
        q = self.machine.joints()
        _, rpy = tf.pose_to_xyz_rpy(K.fk(self.model.kinematics, q[None]))
        return self.machine.position(), np.degrees(rpy[0]), np.degrees(q)

    def screen(self) -> list[str]:
        """The lines of the jog screen: the pose, the joints, the settings, the last event,
        the keys."""
        xyz, rpy, q = self.readout()
        s = self.state
        unit = "deg" if s.mode == "joint" else "mm"
        if s.mode == "joint":
            speed = f"{s.joint_fraction * 100:g} % of the joint speed limits"
        else:
            speed = f"{s.speed_mm_s:g} mm/s"
        mode = {"base": "Cartesian, base frame", "tool": "Cartesian, tool frame"}.get(
            s.mode, f"joints (J{s.joint + 1} selected)"
        )
        last = self.events[-1].message if self.events else "ready"
        z = 0.0  # no -0.000 on screen
        return [
            "aracmm jog",
            f"tip     X {xyz[0] + z:9.3f}  Y {xyz[1] + z:9.3f}  Z {xyz[2] + z:9.3f}  mm",
            f"tool    RX {rpy[0] + z:8.3f}  RY {rpy[1] + z:8.3f}  RZ {rpy[2] + z:8.3f}  deg",
            "joints  " + "  ".join(f"J{j + 1} {v + z:8.3f}" for j, v in enumerate(q)) + "  deg",
            f"mode    {mode}   step {s.step:g} {unit}   speed {s.speed_index + 1}/"
            f"{len(SPEEDS_MM_S)}: {speed}   continuous {'on' if s.continuous else 'off'}",
            f"last    {last}",
            "",
            *HELP,
        ]

    # ------------------------------------------------------------------ keys

    def press(self, key: str, *, chunk: bool = False) -> JogEvent:
        """Act on one key; ``chunk``: a motion key moves one continuous-motion chunk
        (:data:`CHUNK_S` at the speed level) instead of one step."""
        ev = self._press(key, chunk)
        self.events.append(ev)
        return ev

    def _press(self, key: str, chunk: bool) -> JogEvent:
        s = self.state
        if key == "q":
            return JogEvent("quit", "quit")
        if key == "m":
            s.mode = MODES[(MODES.index(s.mode) + 1) % len(MODES)]
            return JogEvent("set", f"mode {s.mode}")
        if key in ("[", "]"):
            s.step_index = min(max(s.step_index + (1 if key == "]" else -1), 0), len(STEPS) - 1)
            return JogEvent("set", f"step {s.step:g}")
        if key in (",", "."):
            n = len(SPEEDS_MM_S)
            s.speed_index = min(max(s.speed_index + (1 if key == "." else -1), 0), n - 1)
            return JogEvent("set", f"speed level {s.speed_index + 1}")
        if key == "c":
            s.continuous = not s.continuous
            return JogEvent("set", f"continuous {'on' if s.continuous else 'off'}")
        if key in "123456" and len(key) == 1:
            s.joint = int(key) - 1
            if s.mode != "joint":
                s.mode = "joint"
            return JogEvent("set", f"joint mode, J{s.joint + 1}")
        if key in AXIS_KEYS:
            axis, sign = AXIS_KEYS[key]
            if s.mode == "joint":
                if axis != 0:
                    return JogEvent("refused", "joint mode: d/a (right/left) turn the joint")
                return self._jog_joint(sign, chunk)
            return self._jog_cartesian(axis, sign, chunk)
        return JogEvent("unknown", f"key {key!r} does nothing (the keys are listed below)")

    # ------------------------------------------------------------------ motion

    def _jog_cartesian(self, axis: int, sign: int, chunk: bool) -> JogEvent:
        s = self.state
        dist = s.speed_mm_s * CHUNK_S if chunk else s.step
        q = self.machine.joints()
        pose = K.fk(self.model.kinematics, q[None])[0]
        here = self.machine.position()
        if self.aim is not None and float(np.linalg.norm(self.aim - here)) <= AIM_MM:
            here = self.aim
        direction = np.eye(3)[axis] if s.mode == "base" else pose[:3, axis]
        target = here + sign * dist * direction
        name = f"{'+' if sign > 0 else '-'}{'XYZ'[axis]}{' (tool)' if s.mode == 'tool' else ''}"
        what = f"{name} {dist:g} mm"
        try:
            check_reachable(
                self.model,
                target[None],
                "the step",
                rotation=pose[:3, :3],
                template="{what} is out of reach: {why}",
            )
        except AracmmError as exc:
            return JogEvent("refused", f"{what} refused, nothing moved: {exc}")
        ev = self._move(what, lambda: self.machine.move(target, s.speed_mm_s))
        self.aim = target if ev.kind == "moved" else None
        return ev

    def _jog_joint(self, sign: int, chunk: bool) -> JogEvent:
        s = self.state
        j = s.joint
        joint = self.model.joints[j]
        deg = joint.max_speed_deg_s * s.joint_fraction * CHUNK_S if chunk else s.step
        q = self.machine.joints()
        target = q.copy()
        target[j] += sign * np.radians(deg)
        lo, hi = joint.min_deg, joint.max_deg
        what = f"J{j + 1} {'+' if sign > 0 else '-'}{deg:g} deg"
        t = float(np.degrees(target[j]))
        if not lo <= t <= hi:
            return JogEvent(
                "refused",
                f"{what} refused, nothing moved: J{j + 1} would be at {t:.2f} deg, outside its"
                f" limits {lo:g}..{hi:g} deg",
            )
        self.aim = None
        return self._move(what, lambda: self.machine.move_joints(target, s.joint_fraction))

    def _move(self, what: str, move: Any) -> JogEvent:
        try:
            move()
        except MoveRefusedError as exc:
            return JogEvent("refused", f"{what} refused, nothing moved: {exc}")
        except ProbeUnexpected:
            xyz = tuple(float(v) for v in self.machine.position())
            self.machine.recover()
            return JogEvent(
                "contact",
                f"{what}: PROBE CONTACT, the arm stopped at X {xyz[0]:.3f} Y {xyz[1]:.3f}"
                f" Z {xyz[2]:.3f} mm; the board is cleared: jog away",
                xyz,
            )
        except AracmmError as exc:
            self.machine.recover()
            return JogEvent("fault", f"{what}: stopped: {exc}; the board is cleared")
        xyz = tuple(float(v) for v in self.machine.position())
        return JogEvent("moved", f"{what}", xyz)
