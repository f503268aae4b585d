"""Datum alignment: where a part sits in the arm's base frame, from points probed on it.

Pure math on arrays (mm, no I/O). The result is always ``part_T_base`` ``(4, 4)``: part-frame
(CAD model) coordinates = ``R @ base + t``. Three methods, as CMM software has them:

- **3-2-1** (:func:`fit_321`): ball centres touched on three datum planes of the model, at
  least three on the primary, two on the secondary and one on the tertiary. Every touch gives
  one equation: its ball centre, moved into the part frame, lies on its model plane offset
  outward by the tip radius, ``m . (A c + b) = d + r``. Six equations fix the six degrees of
  freedom when the planes' normals span space (a block's three faces at a corner).
- **N-point best fit** (:func:`fit_points`): touches near points given on the CAD model with
  their outward normals; the same equations with each point's tangent plane, in the
  least-squares sense (``N >= 6``, normals that fix every direction). The rough start is
  :func:`rough_from_three` (three of the points against where they roughly are on the table).
- **reference spheres** (:func:`fit_spheres`): measured sphere centres against the model's,
  the closed-form least-squares rigid motion (Kabsch), at least three centres not in a line.

Every fit reports its residuals: per touch the signed distance (mm) of its ball centre from
its offset model plane after the fit (positive outside the material), or per sphere the
distance between the moved measured centre and the model's.

:func:`displacement_bound` turns bounds on the touches' errors along their normals into a
bound on how far the fitted frame moves a given part point (the linearised fit, exact to first
order): the step-quantization bound of ``docs/alignment.md``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from aracmm.compare.alignment import kabsch
from aracmm.errors import AracmmError

F64 = NDArray[np.float64]

#: Gauss-Newton stops when the update moves no part point of the touches by more than this (mm).
TOL_MM = 1e-10


class DatumError(AracmmError):
    """The datum features cannot fix the part (too few touches, planes that leave a direction
    free, collinear centres) or the inputs are unusable."""


@dataclass(frozen=True)
class ModelPlane:
    """A plane of the CAD model in the part frame: unit outward ``normal`` ``(3,)`` and
    ``offset`` (mm), the plane being ``normal . x = offset``."""

    normal: F64
    offset: float
    name: str = ""

    @classmethod
    def through(cls, point: ArrayLike, normal: ArrayLike, name: str = "") -> ModelPlane:
        """The plane through ``point`` (mm) with outward ``normal`` (any length)."""
        n = _unit(normal, f"the normal of plane {name or '?'}")
        return cls(n, float(n @ np.asarray(point, dtype=np.float64).reshape(3)), name)


@dataclass(frozen=True)
class DatumFit:
    """A datum alignment: ``part_T_base`` ``(4, 4)``, the ``method`` (``"3-2-1"``,
    ``"best-fit"``, ``"spheres"``), the ``residuals`` (mm) per touch or sphere in the order
    given, ``features`` (the name of the feature of each residual) and the iterations."""

    part_T_base: F64
    method: str
    residuals: F64
    features: tuple[str, ...]
    iterations: int = 0
    #: Gauss-Newton's normal equations' design matrix (rows per touch) at the solution, for
    #: :func:`displacement_bound`; ``None`` for spheres.
    jacobian: F64 | None = field(default=None, repr=False)

    @property
    def base_T_part(self) -> F64:
        """The inverse, ``(4, 4)``: base-frame coordinates of part points."""
        return invert(self.part_T_base)

    @property
    def rms(self) -> float:
        return float(np.sqrt(np.mean(self.residuals**2))) if len(self.residuals) else 0.0

    @property
    def max_abs(self) -> float:
        return float(np.abs(self.residuals).max()) if len(self.residuals) else 0.0

    def to_dict(self) -> dict[str, Any]:
        return {
            "method": self.method,
            "part_T_base": self.part_T_base,
            "base_T_part": self.base_T_part,
            "residuals_mm": [
                {"feature": f, "residual": float(r)}
                for f, r in zip(self.features, self.residuals, strict=True)
            ],
            "rms_mm": self.rms,
            "max_abs_mm": self.max_abs,
            "iterations": self.iterations,
        }


def invert(t: ArrayLike) -> F64:
    """The inverse of a rigid ``(4, 4)`` transform."""
    m = np.asarray(t, dtype=np.float64).reshape(4, 4)
    out = np.eye(4)
    out[:3, :3] = m[:3, :3].T
    out[:3, 3] = -m[:3, :3].T @ m[:3, 3]
    return out


def apply(t: ArrayLike, points: ArrayLike) -> F64:
    """``(N, 3)`` points moved by the ``(4, 4)`` transform."""
    m = np.asarray(t, dtype=np.float64).reshape(4, 4)
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    return p @ m[:3, :3].T + m[:3, 3]


def _unit(v: ArrayLike, what: str) -> F64:
    a = np.asarray(v, dtype=np.float64).reshape(3)
    n = float(np.linalg.norm(a))
    if not (n > 1e-12 and math.isfinite(n)):
        raise DatumError(f"{what} must be a non-zero vector")
    return a / n


def _rodrigues(w: F64) -> F64:
    ang = float(np.linalg.norm(w))
    if ang == 0.0:
        return np.eye(3)
    k = w / ang
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + math.sin(ang) * kx + (1 - math.cos(ang)) * kx @ kx


def plane_equations(
    centres: ArrayLike,
    normals: ArrayLike,
    offsets: ArrayLike,
    t0: ArrayLike,
    *,
    max_iter: int = 50,
    what: str = "the datum features",
) -> tuple[F64, F64, F64, int]:
    """Least squares of ``n_i . (A c_i + b) = o_i`` over the rigid motion ``(A, b)`` (the
    ``part_T_base``), Gauss-Newton from ``t0``: ``centres`` ``(N, 3)`` base frame, part-frame
    unit ``normals`` ``(N, 3)`` and ``offsets`` ``(N,)`` (mm). Returns ``(part_T_base,
    residuals (N,), jacobian (N, 6), iterations)``; the unknowns are a small rotation and a
    translation applied in the part frame, ``x -> x + w x x + d``. :class:`DatumError` when
    the equations leave a direction free (rank below 6)."""
    c = np.asarray(centres, dtype=np.float64).reshape(-1, 3)
    n = np.asarray(normals, dtype=np.float64).reshape(-1, 3)
    o = np.asarray(offsets, dtype=np.float64).reshape(-1)
    if len(c) < 6:
        raise DatumError(f"{what}: {len(c)} touches cannot fix 6 degrees of freedom (need 6)")
    t = np.asarray(t0, dtype=np.float64).reshape(4, 4).copy()
    jac = np.zeros((len(c), 6))
    scale = max(1.0, float(np.abs(apply(t, c)).max()))
    it = 0
    for _ in range(max_iter):
        it += 1
        x = apply(t, c)
        r = np.einsum("ij,ij->i", n, x) - o
        jac = np.hstack([np.cross(x, n), n])
        sv = np.linalg.svd(jac / np.array([scale] * 3 + [1.0] * 3), compute_uv=False)
        if sv[-1] < 1e-9 * sv[0]:
            raise DatumError(
                f"{what} leave the part free to move (their normals do not fix every "
                "direction): use three planes whose normals span space, or more points"
            )
        step, *_ = np.linalg.lstsq(jac, -r, rcond=None)
        rot = _rodrigues(step[:3])
        upd = np.eye(4)
        upd[:3, :3] = rot
        upd[:3, 3] = step[3:]
        t = upd @ t
        moved = np.abs(apply(upd, x) - x).max()
        if moved < TOL_MM * scale:
            break
    x = apply(t, c)
    r = np.einsum("ij,ij->i", n, x) - o
    return t, r, np.hstack([np.cross(x, n), n]), it


def fit_321(
    primary: ArrayLike,
    secondary: ArrayLike,
    tertiary: ArrayLike,
    planes: Sequence[ModelPlane],
    tip_radius_mm: float,
    approaches: Sequence[ArrayLike],
) -> DatumFit:
    """3-2-1 alignment from ball centres ``(n, 3)`` (base frame, mm) touched on the model's
    primary (``n >= 3``), secondary (``n >= 2``) and tertiary (``n >= 1``) planes (``planes``,
    in that order). ``approaches``: the probe's direction of travel on each feature (base
    frame), which orients the measured normals outward (against the approach) for the
    starting frame: six touches fit the planes exactly with either sign, so the sign must
    come from how they were touched.

    The start is constructive: the primary plane fitted to its centres gives the normal, the
    secondary's two centres (their direction projected into the primary plane) the second
    axis, the model's axes made orthonormal the same way, and the translation from the three
    planes' equations; then Gauss-Newton on every touch's equation (exact when the model's
    secondary plane is not perpendicular to the primary)."""
    feats = [np.asarray(f, dtype=np.float64).reshape(-1, 3) for f in (primary, secondary, tertiary)]
    need = (3, 2, 1)
    names = ("primary", "secondary", "tertiary")
    if len(planes) != 3:
        raise DatumError("3-2-1 needs three model planes: primary, secondary, tertiary")
    for f, k, name in zip(feats, need, names, strict=True):
        if len(f) < k:
            raise DatumError(f"3-2-1: the {name} plane needs at least {k} touches, got {len(f)}")
        if not np.isfinite(f).all():
            raise DatumError(f"3-2-1: the {name} touches are not finite")
    m = [p.normal for p in planes]
    if abs(float(np.cross(m[0], m[1]) @ m[2])) < 0.05:
        raise DatumError(
            "3-2-1: the three model planes' normals do not span space (two are parallel, or "
            "all three share a direction)"
        )
    # measured primary normal, oriented outward (against the approach, or like the model's
    # secondary/tertiary geometry: the touches of the other features lie on its inner side)
    p0 = feats[0]
    cen = p0.mean(axis=0)
    _, s, vt = np.linalg.svd(p0 - cen)
    if len(p0) < 3 or s[1] <= 1e-9 * max(1.0, s[0]):
        raise DatumError("3-2-1: the primary touches are in a line: they do not fix a plane")
    n1 = vt[2]
    # the secondary's direction in the primary plane; its normal is across it
    a, b = feats[1][0], feats[1][-1]
    line = (b - a) - ((b - a) @ n1) * n1
    if np.linalg.norm(line) < 1e-6:
        raise DatumError("3-2-1: the secondary's touches coincide seen along the primary normal")
    line /= np.linalg.norm(line)
    m1 = m[0]
    m2 = m[1] - (m[1] @ m1) * m1
    m2 /= np.linalg.norm(m2)
    model_frame = np.column_stack([m1, m2, np.cross(m1, m2)])
    c_all = np.vstack(feats)
    which = np.repeat([0, 1, 2], [len(f) for f in feats])
    normals = np.array([m[k] for k in which])
    offsets = np.array([planes[k].offset + tip_radius_mm for k in which])
    # the measured normals' signs: outward, i.e. against the approach on each feature
    if len(approaches) < 2:
        raise DatumError("3-2-1: the approach directions of the primary and secondary are needed")
    e1 = -n1 if float(n1 @ _unit(approaches[0], "the primary approach")) > 0 else n1
    e2 = np.cross(e1, line)
    if float(e2 @ _unit(approaches[1], "the secondary approach")) > 0:
        e2 = -e2
    # the model's secondary normal made perpendicular to the primary keeps its side
    rot = model_frame @ np.column_stack([e1, e2, np.cross(e1, e2)]).T  # part = rot base + t
    # the translation: least squares of n . (rot c + t) = o
    rhs = offsets - np.einsum("ij,ij->i", normals, c_all @ rot.T)
    t_vec, *_ = np.linalg.lstsq(normals, rhs, rcond=None)
    t0 = np.eye(4)
    t0[:3, :3] = rot
    t0[:3, 3] = t_vec
    t, r, jac, it = plane_equations(c_all, normals, offsets, t0, what="3-2-1")
    labels = tuple(
        f"{names[k]}{'' if planes[k].name in ('', names[k]) else ' ' + planes[k].name} #{i + 1}"
        for k, f in enumerate(feats)
        for i in range(len(f))
    )
    return DatumFit(t, "3-2-1", r, labels, it, jac)


def rough_from_three(model_points: ArrayLike, rough_base: ArrayLike) -> F64:
    """The rough ``part_T_base`` from three (or more) model points ``(k, 3)`` (part frame) and
    where they roughly are on the table ``(k, 3)`` (base frame, typed or taught), Kabsch."""
    mp = np.asarray(model_points, dtype=np.float64).reshape(-1, 3)
    rb = np.asarray(rough_base, dtype=np.float64).reshape(-1, 3)
    if len(mp) < 3 or len(rb) != len(mp):
        raise DatumError(
            f"a rough start needs three model points and their rough positions, got {len(mp)}"
            f" and {len(rb)}"
        )
    _check_spread(mp, "the model points of the rough start")
    return kabsch(rb, mp)


def _check_spread(p: F64, what: str) -> None:
    c = p - p.mean(axis=0)
    s = np.linalg.svd(c, compute_uv=False)
    if len(p) < 3 or s[1] <= 1e-6 * max(1.0, s[0]):
        raise DatumError(f"{what} are in a line (or the same point): they fix no frame")


def fit_points(
    centres: ArrayLike,
    model_points: ArrayLike,
    model_normals: ArrayLike,
    tip_radius_mm: float,
    start: ArrayLike,
    names: Sequence[str] | None = None,
) -> DatumFit:
    """N-point best fit: ball centres ``(N, 3)`` (base frame) touched near the model points
    ``(N, 3)`` with outward unit normals ``(N, 3)`` (part frame), from the ``start``
    ``part_T_base`` (e.g. :func:`rough_from_three`). Each centre must lie on its point's
    tangent plane offset by the tip radius (exact when the touch lands on the point: probe
    at the points the start predicts, then again at the refined prediction)."""
    c = np.asarray(centres, dtype=np.float64).reshape(-1, 3)
    mp = np.asarray(model_points, dtype=np.float64).reshape(-1, 3)
    mn = np.asarray(model_normals, dtype=np.float64).reshape(-1, 3)
    if not (len(c) == len(mp) == len(mn)):
        raise DatumError("best fit: one model point and normal per touch")
    mn = mn / np.linalg.norm(mn, axis=1, keepdims=True)
    offsets = np.einsum("ij,ij->i", mn, mp) + tip_radius_mm
    t, r, jac, it = plane_equations(c, mn, offsets, start, what="the best-fit points")
    labels = tuple(names) if names is not None else tuple(f"point #{i + 1}" for i in range(len(c)))
    return DatumFit(t, "best-fit", r, labels, it, jac)


def fit_spheres(
    measured_centres: ArrayLike, model_centres: ArrayLike, names: Sequence[str] | None = None
) -> DatumFit:
    """Reference spheres: measured centres ``(k, 3)`` (base frame) against the model's
    ``(k, 3)`` (part frame), ``k >= 3`` not in a line; residuals are the distances (mm)."""
    mc = np.asarray(measured_centres, dtype=np.float64).reshape(-1, 3)
    pc = np.asarray(model_centres, dtype=np.float64).reshape(-1, 3)
    if len(mc) != len(pc) or len(mc) < 3:
        raise DatumError(
            f"reference spheres: need at least 3 measured centres matched to the model's, got "
            f"{len(mc)} and {len(pc)}"
        )
    _check_spread(pc, "the model's sphere centres")
    t = kabsch(mc, pc)
    r = np.linalg.norm(apply(t, mc) - pc, axis=1)
    labels = (
        tuple(names) if names is not None else tuple(f"sphere #{i + 1}" for i in range(len(mc)))
    )
    return DatumFit(t, "spheres", r, labels, 1, None)


def displacement_bound(fit: DatumFit, error_bounds: ArrayLike, part_points: ArrayLike) -> F64:
    """How far (mm) the fitted frame can put each part point ``(K, 3)`` from where the exact
    touches would, when each touch's ball centre is off by at most ``error_bounds[i]`` (mm)
    along its plane's normal: to first order the fit's unknowns move by ``-J^+ e`` (``J`` the
    touches' design matrix at the solution), a part point ``x`` by ``w x x + d``, so each
    axis by at most ``sum_i |G_ki| b_i``; returned is the length of that per-axis bound
    ``(K,)``."""
    if fit.jacobian is None:
        raise DatumError("no design matrix: the bound is for plane fits (3-2-1, best fit)")
    b = np.asarray(error_bounds, dtype=np.float64).reshape(-1)
    pinv = np.linalg.pinv(fit.jacobian)  # (6, N): unknowns per unit residual
    x = np.asarray(part_points, dtype=np.float64).reshape(-1, 3)
    out = np.empty(len(x))
    for k, xk in enumerate(x):
        # displacement = w x xk + d = -[xk]_x w + d
        xx = np.array([[0, -xk[2], xk[1]], [xk[2], 0, -xk[0]], [-xk[1], xk[0], 0]])
        g = np.hstack([-xx, np.eye(3)]) @ pinv  # (3, N)
        out[k] = float(np.linalg.norm(np.abs(g) @ b))
    return out


def pose_error(a: ArrayLike, b: ArrayLike, part_points: ArrayLike) -> F64:
    """Distances (mm) between part points ``(K, 3)`` placed in the base frame by two
    ``part_T_base`` transforms (the largest over a part's corners is its pose error)."""
    return np.linalg.norm(apply(invert(a), part_points) - apply(invert(b), part_points), axis=1)
