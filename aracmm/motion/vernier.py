"""The vernier touch: a contact located finer than one joint step.

A touch latches the first step state at which the probe reads active, so the contact lies
between that state and the one before it: up to one joint step apart along the surface normal
(0.04-0.2 mm at the tip for the AR3's J1-J3 steps). Halving the bracket (taking the ball half
way) leaves an error of up to half a step. No single joint moves the ball by less than its step,
several can: steps of some joints that move the ball *towards* the surface, after steps of
others that move it *away*, advance it by the difference, a fraction of a step (a vernier:
``k`` steps of the joints, ``delta = sum k_j p_j`` with ``p_j`` joint j's advance per step,
chosen with little motion across the normal). Repeating
that increment from a state behind the surface, the probe triggers in the first increment that
reaches it, and the contact lies between the ends of that increment and of the one before:
``delta`` apart instead of a step (:func:`choose_increment`, :func:`increment_plan`).

Within an increment the joints that move the ball back go first (one segment), then those
that move it forward (a segment of their own): no state inside an increment lies farther along
the normal than its end, so the bracket holds on a flat face; the increment's sideways motion is
kept small (it is the part of the displacement off the normal) so that it also holds, to the
surface's curvature over that distance, on a curved one.

Pure (no I/O): linear in the joints (the increments move the joints by a few steps; the ball's
positions are computed from the states themselves, not from this linearisation).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from aracmm import kinematics as K
from aracmm.motion.plan import FLAG_PROBE, SegmentPlan
from aracmm.motion.states import locate, previous_step_state

F64 = NDArray[np.float64]
I64 = NDArray[np.int64]

#: The advance (mm) per increment :meth:`aracmm.machine.ArmMachine.refine_contact` asks for,
#: in rounds of at most CHUNK increments, each chosen afresh, at most ROUNDS of them, stopped
#: once any joint is REACH_STEPS steps from where it began (the increments are chosen for the
#: pose they start from).
ADVANCE_MM = 0.01
CHUNK = 12
ROUNDS = 4
REACH_STEPS = 40
#: Most steps of one joint in one increment.
MAX_STEPS = 3
#: What one step more in an increment counts against it (mm of advance or sideways motion).
STEP_COST_MM = 0.0005
#: Every increment of up to MAX_STEPS steps a joint (the zero increment left out), in the order
#: of ``itertools.product(range(-MAX_STEPS, MAX_STEPS + 1), repeat=6)``; built by numpy (a Python
#: loop over the 7**6 tuples cost 0.1 s at every import of the machine contract).
_COMBOS = np.indices((2 * MAX_STEPS + 1,) * 6, dtype=np.int64).reshape(6, -1).T - MAX_STEPS
_COMBOS = _COMBOS[_COMBOS.any(axis=1)]
_STEPS = np.abs(_COMBOS).sum(axis=1)


@dataclass(frozen=True)
class Increment:
    """One vernier increment: ``away`` (6,) steps of the joints that move the ball back or only
    sideways (run first), then ``toward`` (6,) those of the joints that move it forward;
    ``advance_mm`` the ball's advance along the approach, ``lateral_mm`` its motion across it
    (both linearised), ``away_mm`` / ``toward_mm`` how far it moves in each segment."""

    away: I64
    toward: I64
    advance_mm: float
    lateral_mm: float
    #: how far the ball moves in each of the two segments (mm; linearised)
    away_mm: float = 0.0
    toward_mm: float = 0.0


def step_displacements(jac_pos: ArrayLike, steps_per_rad: ArrayLike) -> F64:
    """``(6, 3)`` the ball's displacement (mm) for one step of each joint (positional Jacobian
    ``(3, 6)`` mm/rad over steps per rad)."""
    j = np.asarray(jac_pos, dtype=float).reshape(3, 6)
    return np.asarray((j / np.asarray(steps_per_rad, dtype=float)).T, dtype=float)


def choose_increment(
    jac_pos: ArrayLike,
    steps_per_rad: ArrayLike,
    approach: ArrayLike,
    *,
    target_mm: float = 0.01,
    max_lateral_mm: float = 0.03,
) -> Increment | None:
    """The increment (up to :data:`MAX_STEPS` steps of each joint) whose advance along
    ``approach`` (unit: the direction of travel into the surface) lies within a factor of two
    of ``target_mm`` and whose sideways motion is at most ``max_lateral_mm``, with the least
    ``|advance - target| + sideways motion``, plus a little for every step and for the way
    forward within it; None when no combination makes one (then a touch
    cannot be made finer than a step there: e.g. straight down with the forearm level, where
    J2 alone moves the ball vertically)."""
    v = step_displacements(jac_pos, steps_per_rad)
    n = np.asarray(approach, dtype=float)
    n = n / np.linalg.norm(n)
    k = _COMBOS
    disp = k @ v  # (M, 3)
    adv = disp @ n
    lateral = np.linalg.norm(disp - adv[:, None] * n, axis=1)
    ok = (adv >= 0.5 * target_mm) & (adv <= 2.0 * target_mm) & (lateral <= max_lateral_mm)
    if not ok.any():
        return None
    # fewer steps first among equals (the increments are linear in the joints), and a short
    # way there and back within the increment (its segments run at the touch speed)
    fwd = (k * (v @ n)) > 0.0
    there = np.linalg.norm(np.where(fwd, k, 0) @ v, axis=1)
    cost = np.abs(adv - target_mm) + lateral + STEP_COST_MM * _STEPS + 0.1 * there
    score = np.where(ok, cost, np.inf)
    i = int(np.argmin(score))
    away = np.where(fwd[i], 0, k[i]).astype(np.int64)
    toward = np.where(fwd[i], k[i], 0).astype(np.int64)
    return Increment(
        away, toward, float(adv[i]), float(lateral[i]),
        float(np.linalg.norm(away @ v)), float(np.linalg.norm(toward @ v)),
    )  # fmt: skip


def increment_plan(
    start_steps: ArrayLike,
    inc: Increment,
    count: int,
    speed_mm_s: float = 5.0,
    min_segment_us: int = 4000,
) -> SegmentPlan:
    """``count`` increments from ``start_steps``, the probe armed throughout: per increment a
    segment of ``inc.away`` (when it moves anything) and one of ``inc.toward``, each long
    enough for the ball to move at most ``speed_mm_s`` (at least ``min_segment_us``): a
    segment that moves the ball 0.2 mm back and another that brings it 0.21 mm forward would
    otherwise touch at 50 mm/s, beyond what the probe's overtravel can stop."""
    if count < 1:
        raise ValueError(f"count must be at least 1, got {count}")

    def us(mm: float) -> int:
        return int(min(max(min_segment_us, math.ceil(mm / speed_mm_s * 1e6)), 65535))

    per = [(inc.away, us(inc.away_mm)), (inc.toward, us(inc.toward_mm))]
    per = [p for p in per if np.any(p[0])]
    steps = np.tile(np.stack([p[0] for p in per]), (count, 1)).astype(np.int32)
    dur = np.tile(np.array([p[1] for p in per], dtype=np.uint32), count)
    return SegmentPlan(
        start_steps=np.asarray(start_steps, dtype=np.int64).reshape(6),
        steps=steps,
        duration_us=dur,
        flags=np.full(steps.shape[0], FLAG_PROBE, dtype=np.uint8),
        kind="sequence",
    )


def segments_per_increment(inc: Increment) -> int:
    """1 or 2: the segments :func:`increment_plan` gives each increment."""
    return 2 if np.any(inc.away) else 1


def previous_increment_end(
    plan: SegmentPlan, inc: Increment, at: tuple[int, int] | None
) -> NDArray[np.int64] | None:
    """The end of the increment before the one whose forward segment holds the state ``at``
    (``(segment, tick)`` on ``plan``, :func:`aracmm.motion.states.locate`), or None when ``at``
    is not in a forward segment."""
    per = segments_per_increment(inc)
    if at is None or at[0] % per != per - 1:
        return None
    done = np.asarray(plan.steps[: at[0] - per + 1], dtype=np.int64).sum(axis=0)
    return np.asarray(plan.start_steps, dtype=np.int64) + done


def lower_state(
    kin: K.Kinematics, plan: SegmentPlan, inc: Increment, latched: ArrayLike, way: ArrayLike
) -> NDArray[np.int64] | None:
    """The untriggered state farthest along ``way`` before the contact latched at ``latched``
    on the increments' ``plan``: the one before the latch, or the end of the increment before
    when that is farther (None when the latch is not on the plan)."""
    lower = previous_step_state(plan, latched)
    prev = previous_increment_end(plan, inc, locate(plan, latched))
    if lower is None or prev is None:
        return lower
    x = K.fk(kin, K.steps_to_angles(kin, np.stack([lower, prev])))[:, :3, 3]
    return prev if float(np.asarray(way, dtype=float) @ (x[1] - x[0])) > 0.0 else lower


def step_plan(here: ArrayLike, target: ArrayLike, step_us: int = 20_000) -> SegmentPlan:
    """A slow move from the step state ``here`` to ``target``, not armed: segments of at most
    3 steps of any joint, ``step_us`` per step of the joint that moves most (empty when
    ``here`` is ``target``). Slow, because it starts and ends next to a surface: a step that
    touches it stops the arm at once, which at 20 ms a step (a joint step moves the ball 0.2 mm
    at most: 10 mm/s) stays within the probe's overtravel."""
    start = np.asarray(here, dtype=np.int64).reshape(6)
    delta = np.asarray(target, dtype=np.int64).reshape(6) - start
    n = int(np.abs(delta).max())
    if n == 0:
        return SegmentPlan.empty(start)
    parts = math.ceil(n / 3)
    ends = np.rint(np.outer(np.arange(1, parts + 1) / parts, delta)).astype(np.int64)
    steps = np.diff(np.vstack([np.zeros(6, np.int64), ends]), axis=0)
    dur = np.maximum(np.abs(steps).max(axis=1), 1) * step_us
    return SegmentPlan(
        start_steps=start, steps=steps.astype(np.int32), duration_us=dur.astype(np.uint32),
        flags=np.zeros(parts, np.uint8), kind="sequence",
    )  # fmt: skip
