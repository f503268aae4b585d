"""The arm's joint speed and acceleration limits as the planner uses them, and how close a plan
comes to them (recomputed from its emitted segments)."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from aracmm import kinematics as K
from aracmm import transforms as tf
from aracmm.config import ArmModel
from aracmm.motion.line import Line
from aracmm.motion.plan import SegmentPlan

F64 = NDArray[np.float64]

#: The planner aims at this fraction of every speed and acceleration limit, so that sampling
#: between check points and µs rounding do not push a recomputed rate over the limit.
LIMIT_MARGIN = 0.95
#: The tool's speed and acceleration along a line are exact functions of the time law (no
#: sampling), so its limits get only these margins, which absorb the µs rounding of durations
#: (1 µs in a 10 ms segment is 1e-4 of a rate, and up to ~1e-3 of a rate difference).
TOOL_SPEED_MARGIN = 0.999
TOOL_ACCEL_MARGIN = 0.99


@dataclass(frozen=True)
class JointLimits:
    """Per-joint speed and acceleration limits (rad/s, rad/s^2), the arm's and the planner's."""

    vmax: F64  # (6,) rad/s, the arm's
    amax: F64  # (6,) rad/s^2
    vplan: F64  # (6,) what the planner aims at (LIMIT_MARGIN of the arm's)
    aplan: F64
    steps_per_rad: F64


def joint_limits(model: ArmModel) -> JointLimits:
    """The ``[joint]`` limits of ``model`` in rad, and :data:`LIMIT_MARGIN` of them to plan at."""
    kin = model.kinematics
    vmax = np.radians([j.max_speed_deg_s for j in model.joints])
    amax = np.radians([j.max_accel_deg_s2 for j in model.joints])
    # Rounding to whole steps can add one step to a segment: for a joint at 2,000 steps/s in a
    # 10 ms segment that is 5 %, inside the margin. Slow joints (a few steps per segment) can
    # overshoot more; the final check of the emitted integers then slows the whole move.
    return JointLimits(vmax, amax, LIMIT_MARGIN * vmax, LIMIT_MARGIN * amax, kin.steps_per_rad)


def limit_ratios(
    plan: SegmentPlan, model: ArmModel, *, line: Line | None = None
) -> dict[str, float]:
    """How close a plan comes to the limits, recomputed from its segments (1.0 = at a limit).

    ``joint_speed``: largest ``|steps| / duration`` over ``max_speed`` (the emitted integers).
    ``joint_speed_exact`` and ``joint_accel``: the same from the exact (unrounded) segment ends
    ``ends_q``; accelerations are differences of consecutive segment rates over the time between
    segment midpoints, from rest before the first segment and to rest after the last.
    ``tool_speed``, ``tool_accel``, ``tool_rot_speed`` (only with ``line``): the tip's chord
    speeds against the ``[motion]`` tool limits. The integer rates' accelerations are not bounded
    this way: one step of rounding in a 10 ms segment is a rate change of 100 steps/s (see
    docs/motion.md).
    """
    return segment_ratios(model, plan.steps, plan.duration_us, plan.ends_q, line)


def _discrete_accel(rate: F64, dt: F64) -> F64:
    """``(N+1, k)`` rate changes over the time between segment midpoints, rest at both ends."""
    z = np.zeros((1, rate.shape[1]))
    r = np.concatenate([z, rate, z])
    gap = np.concatenate([[0.5 * dt[0]], 0.5 * (dt[:-1] + dt[1:]), [0.5 * dt[-1]]])
    return np.diff(r, axis=0) / gap[:, None]


def segment_ratios(
    model: ArmModel,
    steps: NDArray[np.integer[Any]],
    dur_us: NDArray[Any],
    q: F64 | None,
    line: Line | None,
    p: F64 | None = None,
) -> dict[str, float]:
    """:func:`limit_ratios` from the raw arrays: ``steps`` ``(N, 6)``, ``dur_us`` ``(N,)``,
    the exact segment ends ``q`` ``(N+1, 6)`` rad (or ``None``) and their tool poses ``p``
    ``(N+1, 4, 4)`` if already computed (else from ``q`` by FK when ``line`` is given)."""
    lim = joint_limits(model)
    out = {"joint_speed": 0.0, "joint_speed_exact": 0.0, "joint_accel": 0.0}
    if not steps.shape[0]:
        return out
    dt = dur_us.astype(float) * 1e-6
    rate = np.abs(steps) / dt[:, None] / lim.steps_per_rad
    out["joint_speed"] = float((rate / lim.vmax).max())
    if q is None:
        return out
    r = np.diff(q, axis=0) / dt[:, None]
    out["joint_speed_exact"] = float((np.abs(r) / lim.vmax).max())
    out["joint_accel"] = float((np.abs(_discrete_accel(r, dt)) / lim.amax).max())
    if line is not None:
        mot = model.motion
        if p is None:
            p = K.fk(model.kinematics, q)
        vel = np.diff(p[:, :3, 3], axis=0) / dt[:, None]
        out["tool_speed"] = float(np.linalg.norm(vel, axis=1).max() / mot.tool_max_speed_mm_s)
        out["tool_accel"] = float(
            np.linalg.norm(_discrete_accel(vel, dt), axis=1).max() / mot.tool_max_accel_mm_s2
        )
        ang = tf.rotation_angle_between(p[:-1, :3, :3], p[1:, :3, :3]) / dt
        out["tool_rot_speed"] = float(ang.max() / math.radians(mot.tool_max_rot_speed_deg_s))
    return out
