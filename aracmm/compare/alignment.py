"""Rigid alignment of a scan onto its reference: Kabsch, principal-axes guesses, ICP.

Transforms are ``(4, 4)`` ``ref_T_scan`` (reference-frame points = ``R @ scan + t``, mm); proper
rotations only (no scale, no reflection).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from aracmm.compare.index import Closest, MeshIndex
from aracmm.compare.options import CompareInputError
from aracmm.compare.sampling import sample_surface
from aracmm.shapes import Mesh

F64 = NDArray[np.float64]


@dataclass(frozen=True)
class Alignment:
    """A rigid alignment of the scan onto the reference: ``transform`` ``(4, 4)`` is
    ``ref_T_scan`` (reference-frame points = ``R @ scan + t``), ``rms`` the RMS point-to-surface
    residual after alignment (mm), ``iterations``, ``converged`` and how it was started."""

    transform: F64
    rms: float
    iterations: int
    converged: bool
    start: str


def kabsch(src: F64, dst: F64, weights: F64 | None = None) -> F64:
    """The proper rigid transform ``(4, 4)`` (rotation, no reflection, no scale) minimising
    ``sum w |R src + t - dst|^2``."""
    w = np.ones(len(src)) if weights is None else np.asarray(weights, dtype=np.float64)
    ws = w / w.sum()
    cs = ws @ src
    cd = ws @ dst
    h = (src - cs).T @ ((dst - cd) * ws[:, None])
    u, _, vt = np.linalg.svd(h)
    d = np.sign(np.linalg.det(vt.T @ u.T)) or 1.0
    r = vt.T @ np.diag([1.0, 1.0, d]) @ u.T
    t = np.eye(4)
    t[:3, :3] = r
    t[:3, 3] = cd - r @ cs
    return t


def apply_transform(t: F64, points: F64) -> F64:
    """``(N, 3)`` points moved by the ``(4, 4)`` transform."""
    return points @ t[:3, :3].T + t[:3, 3]


def principal_axes_guesses(points: F64, reference: Mesh, seed: int = 0) -> list[F64]:
    """The four proper rotations that map the scan's principal axes (and centroid) onto those of
    the reference surface (area-weighted samples): starting guesses for ICP."""
    ref_pts, _ = sample_surface(reference, density=max(1e-9, 20000.0 / reference.area), seed=seed)

    def axes(p: F64) -> tuple[F64, F64]:
        c = p.mean(axis=0)
        _, vec = np.linalg.eigh(np.cov((p - c).T))
        vec = vec[:, ::-1]  # major axis first
        if np.linalg.det(vec) < 0:
            vec[:, 2] = -vec[:, 2]
        return c, vec

    cs, a_s = axes(points)
    cr, a_r = axes(ref_pts)
    out = []
    for flip in ((1, 1, 1), (1, -1, -1), (-1, 1, -1), (-1, -1, 1)):
        r = a_r @ np.diag(flip) @ a_s.T
        t = np.eye(4)
        t[:3, :3] = r
        t[:3, 3] = cr - r @ cs
        out.append(t)
    return out


def icp(
    points: ArrayLike,
    index: MeshIndex,
    init: ArrayLike | None = None,
    *,
    max_iter: int = 60,
    tol: float = 1e-9,
    seed: int = 0,
) -> Alignment:
    """Rigid ICP of scan points onto the reference surface: every iteration pairs each point
    with its exact closest surface point and solves the best rigid motion, point-to-plane
    (linearised, then made an exact rotation by Rodrigues' formula; point-to-point with
    :func:`kabsch` while far away). Proper rotations only: no scale, no reflection. Starts from
    ``init`` (``ref_T_scan``) or, without one, from the best of the four principal-axes
    guesses after a few iterations each. Stops when the RMS residual no longer drops by more
    than ``tol`` (relative)."""
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if len(p) < 3:
        raise CompareInputError("ICP needs at least 3 scan points")

    normals = index.mesh.face_normals

    def step(q: F64, c: Closest) -> F64:
        # point-to-plane: min sum(((R q + t) - c) . n)^2, linearised about the centroid; the
        # least-squares solution has minimum norm, so directions the data cannot fix (sliding
        # along a plane or an extrusion) are left alone
        n = normals[c.face]
        m = q.mean(axis=0)
        qc = q - m
        a = np.hstack([np.cross(qc, n), n])
        b = np.einsum("ij,ij->i", c.point - q, n)
        x, *_ = np.linalg.lstsq(a, b, rcond=1e-10)
        w, tr = x[:3], x[3:]
        ang = float(np.linalg.norm(w))
        r = np.eye(3)
        if ang > 0:
            k = w / ang
            kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
            r = np.eye(3) + math.sin(ang) * kx + (1 - math.cos(ang)) * kx @ kx
        out = np.eye(4)
        out[:3, :3] = r
        out[:3, 3] = m + tr - r @ m
        return out

    def run(t0: F64, n_iter: int) -> tuple[F64, float, int, bool]:
        t = t0.copy()
        prev = math.inf
        rms = math.inf
        for it in range(1, n_iter + 1):
            q = apply_transform(t, p)
            c = index.closest(q)
            rms = float(np.sqrt(np.mean(c.distance**2)))
            if prev - rms <= tol * (1.0 + rms):
                return t, rms, it, True
            prev = rms
            # a point-to-point (Kabsch) step far from the surface, point-to-plane close to it
            far = rms > 0.1 * float(np.linalg.norm(index.mesh.bounds[1] - index.mesh.bounds[0]))
            t = (kabsch(q, c.point) if far else step(q, c)) @ t
        q = apply_transform(t, p)
        rms = float(np.sqrt(np.mean(index.closest(q).distance ** 2)))
        return t, rms, n_iter, False

    if init is not None:
        t0 = np.asarray(init, dtype=np.float64).reshape(4, 4)
        check_rigid(t0)
        t, rms, it, ok = run(t0, max_iter)
        return Alignment(t, rms, it, ok, "given")
    trials = [run(g, 8) for g in principal_axes_guesses(p, index.mesh, seed)]
    best = min(trials, key=lambda r: r[1])
    t, rms, it, ok = run(best[0], max_iter)
    return Alignment(t, rms, it + best[2], ok, "principal-axes")


def check_rigid(t: F64) -> None:
    """Raise :class:`CompareInputError` unless ``t`` ``(4, 4)`` is a rigid transform."""
    r = t[:3, :3]
    if not (
        np.isfinite(t).all()
        and np.allclose(r @ r.T, np.eye(3), atol=1e-6)
        and np.linalg.det(r) > 0
        and np.allclose(t[3], [0, 0, 0, 1])
    ):
        raise CompareInputError(
            "the initial transform must be rigid: a proper rotation (no scale, no reflection) "
            "and a translation, last row 0 0 0 1"
        )
