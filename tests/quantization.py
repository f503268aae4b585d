"""Bounds the ideal world's measurements must meet, derived from the step quantization.

A touch latches at the first step event whose ball touches; the true contact lies between that
state and the one before it, at most one event's displacement along the normal apart,
``b = sum_j |n . J_j| / steps_per_rad_j`` (J the positional Jacobian at the touch). The machine
reports the ball half way between the two (aracmm.machine.previous_step_state), so its radial
error is within ``+- b / 2``, less the mesh's faceting (the faceted ball lies inside the true
one).

A sphere fit of touches whose radial errors are ``eps_i`` (small) moves the fitted centre by
``P eps`` with ``P`` the centre rows of the pseudo-inverse of ``[n_i, 1]`` (the linearised
fit; the radius takes the common part), so each axis of the centre error is at most
``sum_i |P_ji| (b_i / 2 + faceting)``.
"""

from __future__ import annotations

import numpy as np

from aracmm import kinematics as K


def touch_bound(kin, rotation, centre, normal, near=None) -> float:
    """One step event's displacement along ``normal`` (mm), from the joints that reach
    ``centre``: a touch is within half of it of the true offset sphere."""
    pose = np.eye(4)
    pose[:3, :3], pose[:3, 3] = rotation, centre
    q = K.ik(kin, pose[None], near=near).joints
    jac = K.jacobian(kin, q)[0, :3, :]
    return float(np.sum(np.abs(normal @ jac) / kin.steps_per_rad))


def centre_error_bound(kin, rotation, touches, true_centre, faceting, near=None) -> np.ndarray:
    """Per axis, the largest error (mm) of a sphere centre fitted to ``touches`` ``(n, 3)``."""
    t = np.asarray(touches, dtype=float)
    n = (t - true_centre) / np.linalg.norm(t - true_centre, axis=1)[:, None]
    b = np.array([touch_bound(kin, rotation, c, ni, near) for c, ni in zip(t, n, strict=True)])
    p = np.linalg.pinv(np.column_stack([n, np.ones(len(n))]))[:3]
    return np.abs(p) @ (b / 2.0 + faceting)
