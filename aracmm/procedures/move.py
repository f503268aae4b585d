"""``aracmm move`` on the arm: one straight line or one joint move of the probe tip, with the
probe watching, and what happened (arrived, touched, or stopped by a contact it did not expect).

The checks are those of every move (:mod:`aracmm.motion`): reach, joint limits, singularities
and IK branch jumps along the whole path, before anything is sent; the target's reach is
checked before the port is even opened (:func:`check_move`). The probe is always watched: on an
ordinary move the board halts at the first contact (PROBE_UNEXPECTED, protocol section 9.1
rule 4) with its step counters latched there, and :func:`run_move` reports where the tip
stopped and clears the board, so the next command finds it ready; with ``search`` the move is
a probe search (PROBE segments) that ends at the contact, or at the target without one.
Lengths in mm, speeds in mm/s.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from aracmm import kinematics as K
from aracmm import transforms as tf
from aracmm.errors import AracmmError
from aracmm.machine import (
    TRAVEL_SPEED_MM_S,
    Machine,
    ProbeMissed,
    ProbeUnexpected,
    check_reachable,
)

F64 = NDArray[np.float64]

#: A line keeps the tool's orientation on the arm: a target rotation further than this (deg)
#: from it needs a joint move.
ORIENTATION_TOLERANCE_DEG = 0.05


class UnexpectedContactError(AracmmError):
    """The probe touched something during a move that was not a search; the message says where
    the tip stopped (the board is cleared)."""


@dataclass(frozen=True)
class MoveSettings:
    """One move: the tip to ``xyz`` (mm) with the tool at ``rotation`` (3 x 3, base frame;
    None: keep the arm's for a line, straight down for a joint move); ``joint``: a joint move
    instead of a line; ``speed``: the tip's speed along a line (mm/s; a joint move's mean speed
    is capped at :data:`TRAVEL_SPEED_MM_S`); ``search``: a probe search."""

    xyz: tuple[float, float, float]
    rotation: tuple[tuple[float, ...], ...] | None = None
    joint: bool = False
    speed: float = TRAVEL_SPEED_MM_S
    search: bool = False


@dataclass(frozen=True)
class MoveResult:
    """Where the move ended: ``outcome`` is ``"arrived"``, ``"contact"`` (a search touched) or
    ``"no_contact"`` (a search reached the target); the tip (mm) and the joints (deg) then."""

    outcome: str
    xyz_mm: tuple[float, ...]
    joints_deg: tuple[float, ...]
    target_mm: tuple[float, ...]

    def to_dict(self) -> dict[str, Any]:
        return {
            "outcome": self.outcome,
            "xyz_mm": list(self.xyz_mm),
            "joints_deg": list(self.joints_deg),
            "target_mm": list(self.target_mm),
            "error_mm": float(np.linalg.norm(np.subtract(self.xyz_mm, self.target_mm))),
        }


def check_move(model: Any, settings: MoveSettings) -> None:
    """The target within reach (and the joint limits) with its orientation, before any port is
    opened; :class:`aracmm.machine.RouteUnreachableError` otherwise."""
    check_reachable(
        model,
        np.array(settings.xyz)[None],
        "the target",
        rotation=None if settings.rotation is None else np.array(settings.rotation),
        template="{what} cannot be reached: {why}",
    )


def where(machine: Machine) -> tuple[tuple[float, ...], tuple[float, ...]]:
    """The tip (mm) and the joints (deg) now."""
    return (
        tuple(float(v) + 0.0 for v in np.round(machine.position(), 6)),  # + 0.0: no -0.0
        tuple(float(v) + 0.0 for v in np.round(np.degrees(machine.joints()), 6)),
    )


def contact_message(machine: Machine, what: str) -> str:
    """``what`` and where the tip stopped (after a halt: the latched position)."""
    (x, y, z), q = where(machine)
    joints = " ".join(f"{v:.2f}" for v in q)
    return f"{what} at X {x:.3f} Y {y:.3f} Z {z:.3f} mm (joints {joints} deg)"


def run_move(machine: Machine, model: Any, settings: MoveSettings) -> MoveResult:
    """Make the move (see the module docstring). An unexpected contact stops the arm: the board
    is cleared and :class:`UnexpectedContactError` says where the tip is."""
    target = np.array(settings.xyz, dtype=float)
    rot = None if settings.rotation is None else np.array(settings.rotation, dtype=float)
    outcome = "arrived"
    try:
        if settings.joint:
            if rot is None:
                rot = tf.approach_poses(target[None], np.array([0.0, 0.0, -1.0]))[0, :3, :3]
            machine.set_orientation(rot)
            machine.travel(target, min(settings.speed, TRAVEL_SPEED_MM_S))
        else:
            if rot is not None:
                now = K.fk(model.kinematics, machine.joints()[None])[0, :3, :3]
                turn = float(np.degrees(tf.rotation_angle_between(now[None], rot[None]))[0])
                if turn > ORIENTATION_TOLERANCE_DEG:
                    raise AracmmError(
                        f"a line keeps the tool's orientation, and the target turns it by"
                        f" {turn:.2f} deg: move there with --joint, or give X Y Z only"
                    )
            if settings.search:
                machine.probe(target, settings.speed)
                outcome = "contact"
            else:
                machine.move(target, settings.speed)
    except ProbeMissed:
        machine.recover()
        outcome = "no_contact"
    except ProbeUnexpected:
        message = contact_message(machine, "unexpected probe contact: the arm stopped")
        machine.recover()
        raise UnexpectedContactError(
            message + "; the board is cleared (move away, e.g. back the way it came)"
        ) from None
    xyz, q = where(machine)
    return MoveResult(outcome, xyz, q, tuple(float(v) for v in target))
