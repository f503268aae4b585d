"""Homogeneous transforms and the Euler-angle convention used at the human-facing edge.

Pure numpy, batched: a pose is a ``(N, 4, 4)`` array (base_T_tool), lengths in mm, angles in
radians unless a name says ``_deg``.

Euler convention (CLI ``RX RY RZ`` and JSON ``rx``, ``ry``, ``rz``): fixed-axis (extrinsic)
X-Y-Z, i.e. ``R = Rz(rz) @ Ry(ry) @ Rx(rx)``: rotate about the base X axis by rx, then about the
base Y axis by ry, then about the base Z axis by rz. ``(180, 0, 0)`` turns the tool's z axis to
point straight down, which is the probe's default orientation. At ry = +-90 deg (gimbal lock) only
rx - rz (or rx + rz) is defined; the conversion then reports rz = 0.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

F64 = NDArray[np.float64]


def rot_x(angle: ArrayLike) -> F64:
    """Rotations about x, ``(N, 3, 3)`` for ``N`` angles (rad)."""
    t = np.atleast_1d(np.asarray(angle, dtype=float))
    c, s = np.cos(t), np.sin(t)
    out = np.zeros((*t.shape, 3, 3))
    out[..., 0, 0] = 1.0
    out[..., 1, 1] = c
    out[..., 1, 2] = -s
    out[..., 2, 1] = s
    out[..., 2, 2] = c
    return out


def rot_y(angle: ArrayLike) -> F64:
    """Rotations about y, ``(N, 3, 3)`` for ``N`` angles (rad)."""
    t = np.atleast_1d(np.asarray(angle, dtype=float))
    c, s = np.cos(t), np.sin(t)
    out = np.zeros((*t.shape, 3, 3))
    out[..., 1, 1] = 1.0
    out[..., 0, 0] = c
    out[..., 0, 2] = s
    out[..., 2, 0] = -s
    out[..., 2, 2] = c
    return out


def rot_z(angle: ArrayLike) -> F64:
    """Rotations about z, ``(N, 3, 3)`` for ``N`` angles (rad)."""
    t = np.atleast_1d(np.asarray(angle, dtype=float))
    c, s = np.cos(t), np.sin(t)
    out = np.zeros((*t.shape, 3, 3))
    out[..., 2, 2] = 1.0
    out[..., 0, 0] = c
    out[..., 0, 1] = -s
    out[..., 1, 0] = s
    out[..., 1, 1] = c
    return out


def euler_xyz_to_matrix(rpy: ArrayLike) -> F64:
    """``(N, 3)`` fixed-axis X-Y-Z angles (rad) to ``(N, 3, 3)`` rotations ``Rz @ Ry @ Rx``."""
    a = np.atleast_2d(np.asarray(rpy, dtype=float))
    return rot_z(a[:, 2]) @ rot_y(a[:, 1]) @ rot_x(a[:, 0])


def matrix_to_euler_xyz(rot: ArrayLike) -> F64:
    """``(N, 3, 3)`` rotations to ``(N, 3)`` fixed-axis X-Y-Z angles (rad), each in [-pi, pi].

    ry is in [-pi/2, pi/2]. At gimbal lock (|cos ry| < 1e-12) rz is set to 0 and rx carries the
    remaining rotation.
    """
    r = np.asarray(rot, dtype=float).reshape(-1, 3, 3)
    cy = np.hypot(r[:, 0, 0], r[:, 1, 0])
    ry = np.arctan2(-r[:, 2, 0], cy)
    rz = np.arctan2(r[:, 1, 0], r[:, 0, 0])
    rx = np.arctan2(r[:, 2, 1], r[:, 2, 2])
    lock = cy < 1e-12
    if np.any(lock):
        rz = np.where(lock, 0.0, rz)
        # R = Ry(+-90) Rx(rx): r01 = sin(ry) sin(rx) ... use r[0,1], r[1,1]
        rx_lock = np.arctan2(-r[:, 1, 2], r[:, 1, 1])
        rx = np.where(lock, rx_lock, rx)
    return np.stack([rx, ry, rz], axis=-1)


def pose(xyz: ArrayLike, rpy: ArrayLike) -> F64:
    """``(N, 3)`` positions (mm) and ``(N, 3)`` X-Y-Z angles (rad) to ``(N, 4, 4)`` poses."""
    p = np.atleast_2d(np.asarray(xyz, dtype=float))
    rot = euler_xyz_to_matrix(rpy)
    n = max(p.shape[0], rot.shape[0])
    out = np.zeros((n, 4, 4))
    out[:, :3, :3] = rot
    out[:, :3, 3] = p
    out[:, 3, 3] = 1.0
    return out


def pose_to_xyz_rpy(poses: ArrayLike) -> tuple[F64, F64]:
    """``(N, 4, 4)`` poses to ``(N, 3)`` positions (mm) and ``(N, 3)`` X-Y-Z angles (rad)."""
    t = np.asarray(poses, dtype=float).reshape(-1, 4, 4)
    return t[:, :3, 3].copy(), matrix_to_euler_xyz(t[:, :3, :3])


def rotation_angle_between(rot_a: ArrayLike, rot_b: ArrayLike) -> F64:
    """Angle (rad) of ``rot_a.T @ rot_b`` for ``(N, 3, 3)`` rotations, accurate near zero."""
    a = np.asarray(rot_a, dtype=float).reshape(-1, 3, 3)
    b = np.asarray(rot_b, dtype=float).reshape(-1, 3, 3)
    d = np.swapaxes(a, -1, -2) @ b
    # sin from the skew part, cos from the trace: atan2 keeps precision at small angles
    sx = d[:, 2, 1] - d[:, 1, 2]
    sy = d[:, 0, 2] - d[:, 2, 0]
    sz = d[:, 1, 0] - d[:, 0, 1]
    s = 0.5 * np.sqrt(sx * sx + sy * sy + sz * sz)
    c = 0.5 * (d[:, 0, 0] + d[:, 1, 1] + d[:, 2, 2] - 1.0)
    return np.arctan2(s, c)


def oriented_poses(points: ArrayLike, rotation: ArrayLike) -> F64:
    """Tool poses ``(N, 4, 4)`` at ``(N, 3)`` points (mm), all with one ``(3, 3)`` rotation."""
    p = np.atleast_2d(np.asarray(points, dtype=float))
    out = np.broadcast_to(np.eye(4), (p.shape[0], 4, 4)).copy()
    out[:, :3, :3] = np.asarray(rotation, dtype=float).reshape(3, 3)
    out[:, :3, 3] = p
    return out


def approach_poses(points: ArrayLike, directions: ArrayLike) -> F64:
    """Tool poses ``(N, 4, 4)`` at ``(N, 3)`` points (mm) with the tool z axis along
    ``(N, 3)`` approach directions (normalised here).

    The spin about the approach axis is chosen so that the tool x axis points back towards the
    arm's base axis (the component of ``-(x, y, 0)`` orthogonal to the direction; world +z where
    that is degenerate). For a probe pointing straight down this is ``RX RY RZ = 180, 0,
    atan2(y, x) + 180``, the orientation the AR3 reaches with J4 = J6 = 0, far from their limits.
    """
    p = np.atleast_2d(np.asarray(points, dtype=float))
    d = np.atleast_2d(np.asarray(directions, dtype=float))
    p, d = np.broadcast_arrays(p, d)
    norm = np.linalg.norm(d, axis=1, keepdims=True)
    if np.any(norm < 1e-12) or not np.all(np.isfinite(d)):
        raise ValueError("approach directions must be finite and non-zero")
    z = d / norm
    inward = np.zeros_like(p)
    inward[:, 0] = -p[:, 0]
    inward[:, 1] = -p[:, 1]
    x = inward - np.sum(inward * z, axis=1, keepdims=True) * z
    xn = np.linalg.norm(x, axis=1)
    bad = xn < 1e-9 * np.maximum(1.0, np.linalg.norm(inward, axis=1))
    if np.any(bad):
        up = np.array([0.0, 0.0, 1.0])
        alt = up - np.sum(up * z, axis=1, keepdims=True) * z
        alt_n = np.linalg.norm(alt, axis=1)
        # direction vertical and point on the axis: any x works; take world x projected
        alt = np.where((alt_n < 1e-9)[:, None], np.array([1.0, 0.0, 0.0]), alt)
        x = np.where(bad[:, None], alt, x)
        xn = np.linalg.norm(x, axis=1)
    x = x / xn[:, None]
    y = np.cross(z, x)
    out = np.zeros((p.shape[0], 4, 4))
    out[:, :3, 0] = x
    out[:, :3, 1] = y
    out[:, :3, 2] = z
    out[:, :3, 3] = p
    out[:, 3, 3] = 1.0
    return out
