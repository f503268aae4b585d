"""Cartesian straight lines: geometry, slerp, joint rates along them, adaptive segmentation.

A :class:`Line` runs from a start pose to an end pose with the path parameter ``u`` in [0, 1]:
position linear, orientation by slerp. Along it, :func:`joint_derivatives` gives dq/du and
d2q/du2 at checked joint samples (for the time law), :func:`adaptive_breaks` spreads segment
ends by equidistributing the predicted chord deviation, :func:`uniform_breaks` gives the fixed
spacing baseline, and :func:`segment_deviation` measures how far the tip leaves the line while
the joints move linearly between segment ends. Angles in radians, lengths in mm.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from aracmm import kinematics as K
from aracmm import transforms as tf
from aracmm.config import ArmModel
from aracmm.errors import AracmmError

F64 = NDArray[np.float64]

#: A line shorter than this that also turns by less than :data:`ZERO_ANGLE_RAD` is no move at all.
ZERO_LENGTH_MM = 1e-9
ZERO_ANGLE_RAD = 1e-12
#: Fraction of the tolerance the equidistribution aims each segment's deviation at.
DEV_TARGET = 0.9
#: Interior points sampled per segment to measure its deviation from the line.
_DEV_SAMPLES = 7
#: Below this conditioning the joint rates of a line come from its sampled joint path, not from
#: the Jacobian (see :func:`joint_derivatives`).
_FD_CONDITION = 1e-4


def _skew(v: F64) -> F64:
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def rotation_log(rot: ArrayLike) -> tuple[F64, float]:
    """Axis (unit ``(3,)``) and angle (rad, in [0, pi]) of a rotation matrix.

    Accurate at small angles (from the skew part) and near pi (from the symmetric part).
    At zero rotation the axis is x.
    """
    r = np.asarray(rot, dtype=float)
    angle = float(tf.rotation_angle_between(np.eye(3), r)[0])
    w = 0.5 * np.array([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]])  # sin * axis
    if angle < 1e-15:
        return np.array([1.0, 0.0, 0.0]), 0.0
    if angle < 0.5 * math.pi:
        return w / np.linalg.norm(w), angle
    c = math.cos(angle)
    b = (0.5 * (r + r.T) - c * np.eye(3)) / (1.0 - c)  # = axis axis^T
    j = int(np.argmax(np.diag(b)))
    axis = b[:, j] / math.sqrt(b[j, j])
    if float(axis @ w) < 0.0:
        axis = -axis
    return axis / np.linalg.norm(axis), angle


@dataclass(frozen=True, eq=False)
class Line:
    """A straight tool move from ``start`` to ``end`` (``(4, 4)`` base_T_tool poses).

    ``u`` in [0, 1] runs along it: the position is ``p0 + u (p1 - p0)`` (mm), the orientation
    ``R0 Rot(axis, u angle)`` (slerp; ``axis`` in the start tool frame, ``angle`` in [0, pi]).
    """

    start: F64
    end: F64
    axis: F64
    angle_rad: float

    @classmethod
    def between(cls, start: ArrayLike, end: ArrayLike) -> Line:
        a = np.array(start, dtype=float).reshape(4, 4)
        b = np.array(end, dtype=float).reshape(4, 4)
        if not (np.all(np.isfinite(a)) and np.all(np.isfinite(b))):
            raise AracmmError("a move's start and target poses must be finite numbers")
        axis, angle = rotation_log(a[:3, :3].T @ b[:3, :3])
        return cls(a, b, axis, angle)

    @property
    def delta_mm(self) -> F64:
        return self.end[:3, 3] - self.start[:3, 3]

    @property
    def length_mm(self) -> float:
        return float(np.linalg.norm(self.delta_mm))

    @property
    def is_zero(self) -> bool:
        return self.length_mm < ZERO_LENGTH_MM and self.angle_rad < ZERO_ANGLE_RAD

    def positions(self, u: ArrayLike) -> F64:
        """``(n, 3)`` tip positions (mm) at path parameters ``u``."""
        ua = np.atleast_1d(np.asarray(u, dtype=float))
        return self.start[:3, 3] + ua[:, None] * self.delta_mm

    def poses(self, u: ArrayLike) -> F64:
        """``(n, 4, 4)`` poses at path parameters ``u`` (``u == 1`` gives ``end`` exactly)."""
        ua = np.atleast_1d(np.asarray(u, dtype=float))
        a = ua * self.angle_rad
        kx = _skew(self.axis)
        rel = (
            np.eye(3) + np.sin(a)[:, None, None] * kx + (1.0 - np.cos(a))[:, None, None] * (kx @ kx)
        )
        out = np.zeros((ua.shape[0], 4, 4))
        out[:, :3, :3] = self.start[:3, :3] @ rel
        out[:, :3, 3] = self.positions(ua)
        out[:, 3, 3] = 1.0
        out[ua == 1.0] = self.end
        return out

    def twist(self) -> F64:
        """``(6,)`` derivative with respect to u: tip velocity (mm) and angular velocity (rad),
        both in the base frame and constant along the line."""
        return np.concatenate([self.delta_mm, self.start[:3, :3] @ self.axis * self.angle_rad])

    def distance_mm(self, points: ArrayLike) -> F64:
        """``(n,)`` distances (mm) of ``(n, 3)`` points from the segment p0-p1 (a point if the
        line has no length)."""
        p = np.asarray(points, dtype=float).reshape(-1, 3) - self.start[:3, 3]
        d = self.delta_mm
        dd = float(d @ d)
        if dd < ZERO_LENGTH_MM**2:
            return np.linalg.norm(p, axis=1)
        t = np.clip(p @ d / dd, 0.0, 1.0)
        return np.linalg.norm(p - t[:, None] * d, axis=1)

    def where(self, u: float) -> str:
        """Human text for a place on the line: mm (or deg of rotation) from the start, X Y Z."""
        x, y, z = self.positions(u)[0]
        xyz = f"X {x:.2f} Y {y:.2f} Z {z:.2f}"
        if self.length_mm >= 1e-6:
            return f"{u * self.length_mm:.2f} mm along the {self.length_mm:.2f} mm line ({xyz})"
        return (
            f"{math.degrees(u * self.angle_rad):.2f} deg into the "
            f"{math.degrees(self.angle_rad):.2f} deg rotation about {xyz}"
        )


@dataclass(frozen=True)
class Samples:
    """Joint angles ``q`` ``(K, 6)`` (rad) at path parameters ``u`` ``(K,)`` along a move."""

    u: F64  # (K,)
    q: F64  # (K, 6)


def joint_derivatives(kin: K.Kinematics, line: Line, s: Samples) -> tuple[F64, F64]:
    """dq/du from the Jacobian (exact at each sample) and d2q/du2 by differences of it.

    Near the wrist singularity (``inverse_condition`` below :data:`_FD_CONDITION`) solving the
    Jacobian amplifies rounding into huge J4/J6 rates that the line does not need (a probe line
    through the singular height keeps J4 and J6 still); there the rate is taken from the sampled
    joint path itself (central differences), which is what the arm will follow.
    """
    jac = K.jacobian(kin, s.q)
    rhs = np.broadcast_to(line.twist(), (s.u.shape[0], 6))[..., None]
    try:
        dq: F64 = np.asarray(np.linalg.solve(jac, rhs)[..., 0], dtype=np.float64)
    except np.linalg.LinAlgError:
        dq = np.asarray((np.linalg.pinv(jac) @ rhs)[..., 0], dtype=np.float64)
    ic = K.inverse_condition(kin, s.q)
    weak = ic < _FD_CONDITION
    if weak.any() and s.u.shape[0] >= 2:
        fd = (
            np.gradient(s.q, s.u, axis=0)
            if s.u.shape[0] > 2
            else np.repeat(((s.q[1] - s.q[0]) / (s.u[1] - s.u[0]))[None], 2, axis=0)
        )
        dq = np.where(weak[:, None], fd, dq)
    ddq: F64 = np.empty_like(dq)
    if s.u.shape[0] == 2:
        ddq[:] = (dq[1] - dq[0]) / (s.u[1] - s.u[0])
    else:
        ddq[1:-1] = (dq[2:] - dq[:-2]) / (s.u[2:] - s.u[:-2])[:, None]
        ddq[0] = (dq[1] - dq[0]) / (s.u[1] - s.u[0])
        ddq[-1] = (dq[-1] - dq[-2]) / (s.u[-1] - s.u[-2])
    return dq, ddq


def adaptive_breaks(model: ArmModel, line: Line, s: Samples, tol: float) -> F64:
    """Segment ends (u, with 0 and 1) spread so each segment's deviation is about
    ``DEV_TARGET * tol`` and no joint moves more than ``max_joint_step_deg`` in one.

    The deviation of a joint-linear chord grows with the square of its length, so each check
    interval k gives a coefficient ``c_k = dev_k / h_k^2`` from its own midpoint and a density of
    ``sqrt(c_k / target)`` segments per unit u; the joint-step bound adds
    ``max |dq| / h / max_step``. Ends are placed at equal steps of the integrated density.
    """
    kin = model.kinematics
    h = np.diff(s.u)
    qm = 0.5 * (s.q[1:] + s.q[:-1])
    dev = line.distance_mm(K.fk(kin, qm)[:, :3, 3])
    rho_dev = np.sqrt(dev / (h * h) / (DEV_TARGET * tol))
    step = math.radians(model.motion.max_joint_step_deg)
    rho_step = np.abs(np.diff(s.q, axis=0)).max(axis=1) / h / (0.95 * step)
    cum = np.concatenate([[0.0], np.cumsum(np.maximum(rho_dev, rho_step) * h)])
    n = max(1, math.ceil(cum[-1]))
    u = np.interp(np.linspace(0.0, cum[-1], n + 1), cum, s.u)
    u[0], u[-1] = 0.0, 1.0
    return u


def uniform_breaks(line: Line, spacing_mm: float, spacing_deg: float) -> F64:
    n = max(
        1,
        math.ceil(line.length_mm / spacing_mm - 1e-9),
        math.ceil(math.degrees(line.angle_rad) / spacing_deg - 1e-9),
    )
    return np.linspace(0.0, 1.0, n + 1)


def segment_deviation(kin: K.Kinematics, line: Line, q: F64) -> F64:
    """``(M,)`` largest distance (mm) of the tip from the line while the joints move linearly
    between consecutive ends ``q`` ``(M+1, 6)`` (sampled at interior points)."""
    lam = np.arange(1, _DEV_SAMPLES + 1) / (_DEV_SAMPLES + 1)
    pts = q[:-1, None, :] + lam[None, :, None] * np.diff(q, axis=0)[:, None, :]
    p = K.fk(kin, pts.reshape(-1, 6))[:, :3, 3]
    return line.distance_mm(p).reshape(-1, _DEV_SAMPLES).max(axis=1)
