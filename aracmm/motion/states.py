"""Step states along a plan: where a latched state lies on it, the state just before it, and
the direction each joint was last driven in. Pure (no I/O): a plan's segments are stepped as the
firmware's Bresenham steps them (:func:`aracmm.link.protocol.bresenham_offsets`)."""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray


def locate(plan: Any, steps: ArrayLike) -> tuple[int, int] | None:
    """``(k, i)``: the step state ``steps`` is the ``i``-th (1-based) of ``plan``'s segment
    ``k`` as the firmware's Bresenham steps it, or None when it is not on the plan."""
    from aracmm.link.protocol import bresenham_offsets

    target = np.asarray(steps, dtype=np.int64).reshape(6)
    start = np.asarray(plan.start_steps, dtype=np.int64).reshape(6)
    deltas = np.asarray(plan.steps, dtype=np.int64)
    for k in range(deltas.shape[0]):
        d = deltas[k]
        end = start + d
        lo, hi = np.minimum(start, end), np.maximum(start, end)
        n = int(np.abs(d).max())
        if n and np.all(target >= lo) and np.all(target <= hi):
            j = int(np.argmax(np.abs(d)))  # the leading joint steps at every tick
            i = abs(int(target[j] - start[j]))
            if 0 < i <= n and np.array_equal(start + bresenham_offsets(d, [i])[0], target):
                return k, i
        start = end
    return None


def drive_directions(
    plan: Any, before: ArrayLike, steps: ArrayLike | None = None
) -> NDArray[np.float64]:
    """``(6,)`` the direction each joint was last driven in (+1 / -1; 0 unknown) after
    ``plan`` ran up to the step state ``steps`` (None: to its end), the joints having been
    driven in ``before`` until it started. A joint's steps within one segment all go one way,
    so its direction is the sign of the last segment that stepped it (in the segment of
    ``steps``: only if it has stepped there yet). A state not on the plan (a halt the plan
    does not explain) leaves every joint the plan moves unknown."""
    out = np.array(before, dtype=float).reshape(6)
    deltas = np.asarray(plan.steps, dtype=np.int64).reshape(-1, 6)
    if steps is None:
        upto, part = deltas.shape[0], None
    else:
        at = locate(plan, steps)
        if at is None:
            out[np.any(deltas != 0, axis=0)] = 0.0
            return out
        upto = at[0]
        start = np.asarray(plan.start_steps, dtype=np.int64).reshape(6) + deltas[:upto].sum(0)
        part = np.asarray(steps, dtype=np.int64).reshape(6) - start
    for d in deltas[:upto]:
        out = np.where(d != 0, np.sign(d), out)
    if part is not None:
        out = np.where(part != 0, np.sign(part), out)
    return out


def previous_step_state(plan: Any, steps: ArrayLike) -> NDArray[np.int64] | None:
    """The step state just before the latched ``steps`` along ``plan`` (its segments stepped
    the way the firmware's Bresenham steps them), or None when the latch is not on the plan
    (or is its first state).

    The trigger happened between that state and the latched one: the board latches the first
    state at which the probe reads active. Taking the contact half way between the two
    (:meth:`ArmMachine.probe`) halves the step quantization of a touch and removes its bias
    (the latched ball is always past the contact, by up to one joint step at the tip:
    0.1-0.2 mm for a J1 or J2 step)."""
    from aracmm.link.protocol import bresenham_offsets

    at = locate(plan, steps)
    if at is None:
        return None
    k, i = at
    deltas = np.asarray(plan.steps, dtype=np.int64)
    start = np.asarray(plan.start_steps, dtype=np.int64).reshape(6) + deltas[:k].sum(axis=0)
    return start + bresenham_offsets(deltas[k], [i - 1])[0]
