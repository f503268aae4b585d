"""The probe cycle: how one point is touched, for every procedure.

A cycle searches along the approach for the first contact (fast with a double touch, at the
measuring speed with a single one), and with a double touch backs off and touches again slowly:
that second touch is the measurement (:func:`touch`). The scan's points (:func:`measure_point`)
add repeats (each backing off from the first contact and touching again), a spread tolerance
with retries, and the statistic of :class:`aracmm.planning.ProbeCycle`; a search that finds
nothing is then a result ("missing"), not an error. Lengths in mm, speeds in mm/s.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from aracmm.machine import Machine, ProbeAlreadyTriggered, ProbeMissed, ProbeUnexpected
from aracmm.planning import ProbeCycle

F64 = NDArray[np.float64]


def search(machine: Machine, end: F64, cycle: ProbeCycle) -> F64:
    """The first touch: towards ``end`` at ``fast_speed`` (double touch) or ``touch_speed``;
    the ball centre at the trigger (raises :class:`~aracmm.machine.ProbeMissed` etc.)."""
    speed = cycle.fast_speed if cycle.double_touch else cycle.touch_speed
    return np.asarray(machine.probe(end, speed), dtype=float)


def leave(machine: Machine, target: F64, speed: float, tries: int = 3) -> None:
    """Move away from a touch to ``target``. Leaving a surface, the ball's path is a staircase
    of whole joint steps (a J2 step moves it 0.1-0.2 mm); while it is still within a step of
    the surface, a step sideways can touch it again after the probe has re-armed, which the
    board reports as a contact during a non-probing move. That is no collision: the board is
    cleared and the move goes on from where the arm stopped (farther out)."""
    for k in range(tries):
        try:
            machine.move(target, speed)
            return
        except ProbeUnexpected:
            if k == tries - 1:
                raise
            machine.recover()


def retouch(
    machine: Machine, first: F64, approach: F64, cycle: ProbeCycle, backoff_speed: float
) -> F64:
    """Back off ``cycle.backoff`` against ``approach`` (unit) from the contact ``first`` at
    ``backoff_speed`` and touch again at ``touch_speed``; the new ball centre."""
    leave(machine, first - cycle.backoff * approach, backoff_speed)
    return np.asarray(
        machine.probe(first + cycle.backoff * approach, cycle.touch_speed), dtype=float
    )


def touch(
    machine: Machine,
    end: F64,
    approach: F64,
    cycle: ProbeCycle,
    *,
    backoff_speed: float | None = None,
) -> F64:
    """One measurement: :func:`search` towards ``end``, then, with a double touch,
    :func:`retouch` (``backoff_speed``: default ``cycle.fast_speed``, the back-off measures
    nothing). Probe errors propagate."""
    first = search(machine, end, cycle)
    if not cycle.double_touch:
        return refine(machine, first, cycle)
    speed = cycle.fast_speed if backoff_speed is None else backoff_speed
    return refine(machine, retouch(machine, first, approach, cycle, speed), cycle)


def refine(machine: Machine, centre: F64, cycle: ProbeCycle) -> F64:
    """With ``cycle.vernier``, the contact just made located finer than a joint step (the
    vernier touch, :meth:`aracmm.machine.ArmMachine.refine_contact`); else ``centre``. A
    machine without the vernier touch (the dry run's estimate) keeps ``centre``."""
    fine = getattr(machine, "refine_contact", None) if cycle.vernier else None
    return centre if fine is None else np.asarray(fine(), dtype=float)


@dataclass(frozen=True)
class PointResult:
    """A point measured by :func:`measure_point`. ``status``: ok, missing (no contact within the
    search), failed (the touches did not agree, or the probe was triggered already)."""

    status: str
    centre: F64 | None
    touches: F64  # (n, 3) the measuring touches of the last attempt
    attempts: int
    note: str


def measure_point(
    machine: Machine, end: F64, approach: F64, cycle: ProbeCycle, note: str = ""
) -> PointResult:
    """A scan point: search towards ``end`` along ``approach`` (unit), then ``cycle.repeats``
    measuring touches (each backing off from the first contact; with a single touch the first
    one is the first measurement; with ``cycle.vernier`` each refined, :func:`refine`); their
    spread along ``-approach`` within
    ``cycle.spread_tol``, or the point again, up to ``cycle.retries`` times; the centre is the
    cycle's statistic of the touches. A miss or an early trigger is recovered from and
    returned as a status; ``note`` is kept unless the miss gives one."""
    a = approach
    attempts = 0
    touches: list[F64] = []
    for attempt in range(cycle.retries + 1):
        attempts = attempt + 1
        touches = []
        try:
            first = search(machine, end, cycle)
        except ProbeMissed:
            machine.recover()
            return PointResult(
                "missing", None, np.empty((0, 3)), attempts,
                note or "no contact within --max-travel",
            )  # fmt: skip
        except ProbeAlreadyTriggered:
            machine.recover()
            return PointResult(
                "failed", None, np.empty((0, 3)), attempts,
                "the probe was already triggered at the start of the approach",
            )  # fmt: skip
        for rep in range(cycle.repeats):
            if cycle.double_touch or rep > 0:
                try:
                    c = retouch(machine, first, a, cycle, cycle.fast_speed)
                except ProbeMissed:
                    machine.recover()
                    continue  # the surface moved away: this repeat is lost
                touches.append(refine(machine, c, cycle))
            else:
                touches.append(refine(machine, first, cycle))
        if not touches:
            continue
        arr = np.array(touches)
        spread = float(np.max(np.ptp(arr @ (-a)[:, None], axis=0))) if len(arr) > 1 else 0.0
        if spread <= cycle.spread_tol:
            return PointResult("ok", cycle.combine(arr), arr, attempts, note)
    return PointResult(
        "failed", None, np.array(touches).reshape(-1, 3), attempts,
        f"touches spread more than --spread-tol {cycle.spread_tol:g} mm after {attempts} attempts",
    )  # fmt: skip
