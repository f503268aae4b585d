"""Geometric (orthogonal-distance) least-squares fits: sphere, plane, 3D circle; and the minimum
enclosing sphere of a few points.

Pure math, no I/O. Points are ``(N, 3)`` arrays in mm. Every fit returns a frozen result with its
parameters, the signed residuals (mm, outward / along the normal positive), their RMS, the form
error (range of the residuals, max - min) and the parameters' covariance (``sigma^2 (J^T J)^-1``
with ``sigma^2 = sum(r^2) / (N - p)``; NaN where the fit has no redundancy).

Method (after ASME B89.4.10 / ISO 10360-6 practice): the data are centred first (which keeps the
normal equations well conditioned for parts far from the origin), an algebraic fit gives the
start, then Gauss-Newton with Levenberg-Marquardt damping minimises the true orthogonal
distances. The algebraic start alone is not a least-squares fit of distances and is measurably
biased (tests/test_fitting.py shows it on the NIST sets).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from aracmm.errors import AracmmError

F64 = NDArray[np.float64]


class FitError(AracmmError):
    """Too few or degenerate points for the requested fit."""


class _Residuals:
    """RMS and form (range) of a fit's ``residuals`` (mm)."""

    residuals: F64

    @property
    def rms(self) -> float:
        return float(np.sqrt(np.mean(self.residuals**2)))

    @property
    def form(self) -> float:
        """Form error: max - min of the residuals (mm); flatness for a plane."""
        return float(np.ptp(self.residuals))


@dataclass(frozen=True)
class SphereFit(_Residuals):
    center: F64  # (3,) mm
    radius: float  # mm
    residuals: F64  # (N,) |p - c| - r, mm
    covariance: F64  # (4, 4): cx, cy, cz, r
    iterations: int

    @property
    def diameter(self) -> float:
        return 2.0 * self.radius

    @property
    def sigma_center(self) -> F64:
        """``(3,)`` standard uncertainties of the centre coordinates (mm), from the covariance."""
        return np.sqrt(np.diag(self.covariance)[:3])

    @property
    def sigma_diameter(self) -> float:
        """Standard uncertainty of the diameter (mm), from the covariance."""
        return 2 * float(np.sqrt(self.covariance[3, 3]))


@dataclass(frozen=True)
class PlaneFit(_Residuals):
    point: F64  # (3,) the centroid, on the plane
    normal: F64  # (3,) unit
    residuals: F64  # (N,) signed distances along the normal
    covariance: F64  # (3, 3): offset along the normal and two tilts (rad)


@dataclass(frozen=True)
class CircleFit(_Residuals):
    center: F64  # (3,)
    normal: F64  # (3,) unit, the circle's axis
    radius: float
    residuals: F64  # (N,) signed: radial part's sign, orthogonal distance to the circle
    covariance: F64  # (6, 6): centre (3), two tilts of the normal (rad), radius
    iterations: int

    @property
    def diameter(self) -> float:
        return 2.0 * self.radius


def _points(points: ArrayLike, need: int, what: str) -> F64:
    p = np.asarray(points, dtype=float)
    if p.ndim != 2 or p.shape[1] != 3:
        raise FitError(f"{what} fit needs points of shape (N, 3), got {p.shape}")
    if p.shape[0] < need:
        raise FitError(f"{what} fit needs at least {need} points, got {p.shape[0]}")
    if not np.all(np.isfinite(p)):
        raise FitError(f"{what} fit: the points contain NaN or infinite values")
    return p


def _covariance(jac: F64, residuals: F64) -> F64:
    n, k = jac.shape
    jtj = jac.T @ jac
    try:
        inv = np.linalg.inv(jtj)
    except np.linalg.LinAlgError:
        return np.full((k, k), np.nan)
    if n <= k:
        return np.full((k, k), np.nan)
    return inv * (float(residuals @ residuals) / (n - k))


def _levenberg_marquardt(residual_jac, x0: F64, max_iter: int = 200) -> tuple[F64, int]:
    """Minimise ``|r(x)|^2`` for ``residual_jac(x) -> (r, J)``; returns ``(x, iterations)``.

    Gauss-Newton steps solved by least squares on J (not the normal equations), with LM damping
    only when a step does not reduce the cost. Stops when the step no longer changes x in
    floating point (relative 1e-15) or the cost stops decreasing.
    """
    x = x0.copy()
    r, j = residual_jac(x)
    cost = float(r @ r)
    lam = 0.0
    it = 0
    for it in range(1, max_iter + 1):  # noqa: B007 - returned
        if lam == 0.0:
            step = np.linalg.lstsq(j, -r, rcond=None)[0]
        else:
            k = j.shape[1]
            aug = np.vstack([j, math.sqrt(lam) * np.eye(k)])
            step = np.linalg.lstsq(aug, np.concatenate([-r, np.zeros(k)]), rcond=None)[0]
        xn = x + step
        rn, jn = residual_jac(xn)
        cn = float(rn @ rn)
        if cn <= cost:
            converged = np.all(np.abs(step) <= 1e-15 * np.maximum(1.0, np.abs(x)))
            x, r, j = xn, rn, jn
            small_gain = cost - cn <= 1e-30 * max(cost, 1e-300)
            cost = cn
            lam = 0.0 if lam < 1e-12 else lam / 10.0
            if converged or small_gain:
                break
        else:
            lam = 1e-6 if lam == 0.0 else lam * 10.0
            if lam > 1e12:
                break
    return x, it


# -------------------------------------------------------------------------------- sphere


def sphere_algebraic(points: ArrayLike) -> tuple[F64, float]:
    """Algebraic (Kasa) sphere on centred data: least squares of ``|p|^2 = 2 c.p + k``.

    Only a starting point: it minimises an algebraic error, not the distances.
    """
    p = _points(points, 4, "sphere")
    mean = p.mean(axis=0)
    q = p - mean
    a = np.column_stack([2.0 * q, np.ones(len(q))])
    b = np.sum(q * q, axis=1)
    sol, *_ = np.linalg.lstsq(a, b, rcond=None)
    c = sol[:3]
    r2 = sol[3] + c @ c
    if not np.isfinite(r2) or r2 <= 0:
        raise FitError("sphere fit: the points are degenerate (coplanar or collinear)")
    return c + mean, math.sqrt(r2)


def fit_sphere(points: ArrayLike, *, center0: ArrayLike | None = None) -> SphereFit:
    """Least-squares sphere by orthogonal distances (at least 4 points, not coplanar)."""
    p = _points(points, 4, "sphere")
    mean = p.mean(axis=0)
    q = p - mean
    if np.linalg.matrix_rank(q, tol=1e-9 * max(1.0, float(np.abs(q).max()))) < 3:
        raise FitError("sphere fit: the points are coplanar or collinear")
    if center0 is None:
        c0, r0 = sphere_algebraic(p)
    else:
        c0 = np.asarray(center0, dtype=float)
        r0 = float(np.mean(np.linalg.norm(p - c0, axis=1)))
    x0 = np.concatenate([c0 - mean, [r0]])

    def rj(x: F64) -> tuple[F64, F64]:
        d = q - x[:3]
        dist = np.linalg.norm(d, axis=1)
        dist = np.where(dist == 0.0, 1e-300, dist)
        r = dist - x[3]
        jac = np.column_stack([-d / dist[:, None], -np.ones(len(q))])
        return r, jac

    x, it = _levenberg_marquardt(rj, x0)
    r, jac = rj(x)
    return SphereFit(x[:3] + mean, float(x[3]), r, _covariance(jac, r), it)


# -------------------------------------------------------------------------------- plane


def fit_plane(points: ArrayLike) -> PlaneFit:
    """Total least-squares plane: the smallest principal axis of the centred points (exact).

    The normal's sign is chosen so that it points towards +z where that is defined (else +y,
    else +x), so results are reproducible.
    """
    p = _points(points, 3, "plane")
    centroid = p.mean(axis=0)
    q = p - centroid
    _, s, vt = np.linalg.svd(q, full_matrices=False)
    if s[1] <= 1e-12 * max(1.0, s[0]):
        raise FitError("plane fit: the points are collinear")
    normal = vt[2]
    for axis in (2, 1, 0):
        if abs(normal[axis]) > 1e-12:
            if normal[axis] < 0:
                normal = -normal
            break
    res = q @ normal
    # parameters: offset along the normal, tilts about the two in-plane axes
    e1, e2 = vt[0], vt[1]
    jac = np.column_stack([np.ones(len(q)), -(q @ e1), -(q @ e2)])
    return PlaneFit(centroid, normal, res, _covariance(jac, res))


# -------------------------------------------------------------------------------- 3D circle


def perp_basis(n: F64) -> tuple[F64, F64]:
    """Two unit vectors ``(u, v)`` perpendicular to the unit normal ``n`` ``(3,)``, with
    ``v = n x u``: the in-plane axes of the circle fit."""
    helper = np.array([1.0, 0.0, 0.0]) if abs(n[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    u = np.cross(n, helper)
    u /= np.linalg.norm(u)
    return u, np.cross(n, u)


def fit_circle(points: ArrayLike) -> CircleFit:
    """Least-squares circle in space by orthogonal distances (at least 3 points, not collinear).

    Start: the least-squares plane, then an algebraic circle in it. Then all six parameters
    (centre, axis direction, radius) are refined on the true 3D distance of each point to the
    circle, ``sqrt(h^2 + (rho - r)^2)`` (h: height above the circle's plane, rho: distance
    from its axis).
    """
    p = _points(points, 3, "circle")
    plane = fit_plane(p)
    mean = plane.point
    q = p - mean
    u, w = perp_basis(plane.normal)
    xy = np.column_stack([q @ u, q @ w])
    a = np.column_stack([2.0 * xy, np.ones(len(xy))])
    b = np.sum(xy * xy, axis=1)
    sol, *_ = np.linalg.lstsq(a, b, rcond=None)
    c2 = sol[:2]
    r0 = math.sqrt(max(sol[2] + c2 @ c2, 1e-300))
    n0 = plane.normal

    def unpack(x: F64) -> tuple[F64, F64]:
        c = x[:3]
        nn = n0 + x[3] * u + x[4] * w
        return c, nn / np.linalg.norm(nn)

    def parts(x: F64) -> tuple[F64, F64]:
        """Height above the circle's plane and radial error, per point: (h, rho - r)."""
        c, nn = unpack(x)
        d = q - c
        h = d @ nn
        rho = np.linalg.norm(d - h[:, None] * nn, axis=1)
        return h, rho - x[5]

    def rj(x: F64) -> tuple[F64, F64]:
        # residual pairs (h, e): their squares add up to the squared 3D distance, and unlike
        # the distance itself they are smooth where a point lies on the circle
        h, e = parts(x)
        r = np.concatenate([h, e])
        jac = np.empty((r.size, 6))
        for k in range(6):
            step = 1e-6 * max(1.0, abs(x[k])) if k != 3 and k != 4 else 1e-7
            xp, xm = x.copy(), x.copy()
            xp[k] += step
            xm[k] -= step
            jac[:, k] = (np.concatenate(parts(xp)) - np.concatenate(parts(xm))) / (2 * step)
        return r, jac

    x0 = np.array([*(c2[0] * u + c2[1] * w), 0.0, 0.0, r0])
    x, it = _levenberg_marquardt(rj, x0)
    r2, jac = rj(x)
    h, e = parts(x)
    r = np.where(e < 0.0, -1.0, 1.0) * np.sqrt(h * h + e * e)
    c, nn = unpack(x)
    for axis in (2, 1, 0):
        if abs(nn[axis]) > 1e-12:
            if nn[axis] < 0:
                nn = -nn
            break
    return CircleFit(c + mean, nn, float(x[5]), r, _covariance(jac, r2), it)


# -------------------------------------------------------------------------------- cylinder


@dataclass(frozen=True)
class CylinderFit(_Residuals):
    point: F64  # (3,) on the axis, nearest the points' centroid
    axis: F64  # (3,) unit
    radius: float
    residuals: F64  # (N,) distance from the axis minus the radius, mm
    covariance: F64  # (5, 5): two shifts of the axis, two tilts (rad), radius
    iterations: int

    @property
    def diameter(self) -> float:
        return 2.0 * self.radius


def fit_cylinder(points: ArrayLike, axis0: ArrayLike | None = None) -> CylinderFit:
    """Least-squares cylinder by orthogonal distances (at least 5 points, not all on one
    circle). ``axis0``: the nominal axis to start from (default: the points' largest
    principal axis, which holds for a cylinder longer than it is wide).

    Start: the axis direction ``axis0`` through the least-squares circle of the points
    projected on the plane normal to it. Then the five parameters (the axis point's two
    shifts and the direction's two tilts, in the start's frame, and the radius) are refined on
    the distances ``|(p - c) x a| - r``. The axis point returned is the one nearest the
    centroid of the points; the axis's sign is that of ``axis0`` (or +z, +y, +x)."""
    p = _points(points, 5, "cylinder")
    mean = p.mean(axis=0)
    q = p - mean
    if axis0 is None:
        a0 = np.linalg.svd(q, full_matrices=False)[2][0]
    else:
        a0 = np.asarray(axis0, dtype=float).reshape(3)
        if not np.all(np.isfinite(a0)) or np.linalg.norm(a0) < 1e-12:
            raise FitError("cylinder fit: the start axis must be a non-zero vector")
        a0 = a0 / np.linalg.norm(a0)
    u, w = perp_basis(a0)
    xy = np.column_stack([q @ u, q @ w])
    heights = q @ a0
    if np.ptp(heights) <= 1e-9 * max(1.0, float(np.abs(xy).max())):
        raise FitError("cylinder fit: the points lie on one circle (touch two or more heights)")
    a = np.column_stack([2.0 * xy, np.ones(len(xy))])
    sol, *_ = np.linalg.lstsq(a, np.sum(xy * xy, axis=1), rcond=None)
    r0 = math.sqrt(max(sol[2] + sol[:2] @ sol[:2], 1e-300))

    def unpack(x: F64) -> tuple[F64, F64]:
        c = x[0] * u + x[1] * w
        aa = a0 + x[2] * u + x[3] * w
        return c, aa / np.linalg.norm(aa)

    def resid(x: F64) -> F64:
        c, aa = unpack(x)
        return np.linalg.norm(np.cross(q - c, aa), axis=1) - x[4]

    def rj(x: F64) -> tuple[F64, F64]:
        r = resid(x)
        jac = np.empty((r.size, 5))
        for k in range(5):
            step = 1e-7 if k in (2, 3) else 1e-6 * max(1.0, abs(x[k]))
            xp, xm = x.copy(), x.copy()
            xp[k] += step
            xm[k] -= step
            jac[:, k] = (resid(xp) - resid(xm)) / (2 * step)
        return r, jac

    x0 = np.array([sol[0], sol[1], 0.0, 0.0, r0])
    x, it = _levenberg_marquardt(rj, x0)
    r, jac = rj(x)
    c, aa = unpack(x)
    if axis0 is None:
        for k in (2, 1, 0):
            if abs(aa[k]) > 1e-12:
                if aa[k] < 0:
                    aa = -aa
                break
    elif aa @ a0 < 0:
        aa = -aa
    c = c + ((0.0 - c) @ aa) * aa  # the axis point nearest the centroid (the origin of q)
    return CylinderFit(c + mean, aa, float(x[4]), r, _covariance(jac, r), it)


# -------------------------------------------------------------------------------- enclosing


def min_enclosing_sphere(points: ArrayLike) -> tuple[F64, float]:
    """Smallest sphere containing all points: ``(center (3,), radius)``, exact (Welzl).

    Meant for a few points (the centres of a single-point articulation test, L_Dia is twice the
    radius); iterative move-to-front Welzl, expected linear time, deterministic order.
    """
    p = _points(points, 1, "enclosing sphere")
    pts = [row for row in np.unique(p, axis=0)]
    tol = 1e-12 * max(1.0, float(np.abs(p).max()))

    def inside(c: F64, r: float, x: F64) -> bool:
        return float(np.linalg.norm(x - c)) <= r + tol

    def from_support(s: list[F64]) -> tuple[F64, float]:
        if not s:
            return np.zeros(3), -1.0
        if len(s) == 1:
            return s[0].copy(), 0.0
        a = s[0]
        m = np.array([b - a for b in s[1:]])  # (k, 3), k = 1..3
        # centre c = a + m^T lam with |c - a|^2 = |c - s_i|^2  =>  m m^T lam = |m_i|^2 / 2
        g = m @ m.T
        rhs = 0.5 * np.sum(m * m, axis=1)
        try:
            lam = np.linalg.solve(g, rhs)
        except np.linalg.LinAlgError:
            lam = np.linalg.lstsq(g, rhs, rcond=None)[0]
        c = a + m.T @ lam
        return c, float(np.linalg.norm(c - a))

    def welzl(n: int, support: list[F64]) -> tuple[F64, float]:
        c, r = from_support(support)
        if len(support) == 4:
            return c, r
        for i in range(n):
            if r < 0 or not inside(c, r, pts[i]):
                c, r = welzl(i, [*support, pts[i]])
                # move to front speeds up later calls
                pts.insert(0, pts.pop(i))
        return c, r

    c, r = welzl(len(pts), [])
    return c, max(r, 0.0)
