"""Homing on the simulated board, in closed form (docs/protocol.md, section 10).

:func:`plan_homing` computes, per joint and stage, the distances and rates of the five phases
(move off an active switch, fast approach, back-off, slow approach, final back-off), hence when
the HOME command ends, where the counters end and which joint fails first (a switch not found
within ``home_max_travel``, a broken or a stuck one). The board only waits until then
(:class:`~aracmm.sim.execution.SegmentExecution`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from aracmm.link.protocol import BoardConfig

I64 = NDArray[np.int64]
F64 = NDArray[np.float64]


@dataclass
class HomingPlan:
    """A HOME command's outcome: it ends at ``t_end_us`` (simulated), with the counters at
    ``final`` and the joints in ``mask`` referenced, or failing (``fail = (phase, joint)``);
    ``directions`` are the joints' last directions of motion (for backlash)."""

    t_end_us: float
    final: I64  # counters at the end
    mask: int
    fail: tuple[int, int] | None  # (phase, joint)
    directions: F64


def plan_homing(
    cfg: BoardConfig,
    stages: list[int],
    *,
    pos: ArrayLike,
    phys: ArrayLike,
    now_us: float,
    directions: ArrayLike,
    max_steps: ArrayLike,
    home_max: ArrayLike,
    broken: int = 0,
    stuck: int = 0,
) -> HomingPlan:
    """Plan the HOME command's ``stages`` (joint masks, in order) from the counters ``pos`` and
    the true joint positions ``phys`` (steps) at ``now_us``. ``max_steps`` and ``home_max`` say
    where each joint's switch sits (at ``max_steps`` for a ``max`` switch, else at 0);
    ``broken`` / ``stuck`` are joint masks of switches that never / always read active."""
    max_steps = np.asarray(max_steps)
    home_max = np.asarray(home_max)
    debounce = cfg.global_.limit_debounce_ms
    final = np.array(pos, dtype=np.int64)
    phys_all = np.asarray(phys, dtype=np.int64)
    t = now_us
    mask = 0
    directions = np.array(directions, dtype=float)
    for m in stages:
        t_stage = 0.0
        fail: tuple[float, int, int] | None = None
        for j in range(6):
            if not m & (1 << j):
                continue
            jc = cfg.joints[j]
            toward = 1 if jc.home_to_max else -1
            trip = int(max_steps[j]) if home_max[j] else 0
            fast, slow, back, travel = (
                jc.home_fast_rate,
                jc.home_slow_rate,
                jc.home_backoff,
                jc.home_max_travel,
            )
            p = int(phys_all[j])
            tj = 0.0

            def active(x: int, j: int = j, trip: int = trip, toward: int = toward) -> bool:
                if (broken >> j) & 1:
                    return False
                if (stuck >> j) & 1:
                    return True
                return (x - trip) * toward >= 0

            if active(p):  # phase 1: move off
                if (stuck >> j) & 1:
                    tj += travel / fast
                    fail = fail or (t + tj * 1e6, 1, j)
                    continue
                dist = abs(p - trip) + 1 + back
                if dist > travel:
                    tj += travel / fast
                    fail = fail or (t + tj * 1e6, 1, j)
                    continue
                tj += dist / fast
                p -= toward * dist
            # phase 2: fast approach
            dist = abs(trip - p)
            if (broken >> j) & 1 or dist > travel:
                tj += travel / fast
                cand = (t + tj * 1e6, 2, j)
                fail = cand if fail is None or cand[0] < fail[0] else fail
                continue
            ovs_f = int(fast * max(0, debounce - 1) / 1000)
            tj += (dist + ovs_f) / fast
            # phase 3: back off; phase 4: slow approach
            if back <= ovs_f:
                cand = (t + tj * 1e6, 3, j)
                fail = cand if fail is None or cand[0] < fail[0] else fail
                continue
            tj += back / fast + (back - ovs_f) / slow
            ovs_s = int(slow * max(0, debounce - 1) / 1000)
            tj += (ovs_s + back) / slow
            final[j] = jc.home_steps + toward * ovs_s - toward * back
            directions[j] = -toward
            t_stage = max(t_stage, tj)
        if fail is not None:
            return HomingPlan(fail[0], final, mask, (fail[1], fail[2]), directions)
        mask |= m
        t += t_stage * 1e6
    return HomingPlan(t, final, mask, None, directions)
