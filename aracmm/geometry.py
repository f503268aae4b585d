"""Geometry shared by the mesh comparison and the simulator's contact: closest points on
triangles, Z-order (Morton) ordering, a plane basis.

Pure, vectorised numpy (lengths in mm, but nothing here depends on the unit); no files, no
printing. :mod:`aracmm.compare` measures scans with these functions and
:mod:`aracmm.sim.contact` detects the probe's touches with them, so both agree on what "the
closest point of a triangle" is.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

F64 = NDArray[np.float64]
I64 = NDArray[np.int64]

__all__ = [
    "closest_point_on_triangle",
    "closest_points",
    "closest_points_on_triangles",
    "morton_codes",
    "morton_order",
    "plane_basis",
]


# --------------------------------------------------------------------------------------------
# Closest points on triangles


def closest_points_on_triangles(p: F64, a: F64, b: F64, c: F64) -> tuple[F64, F64]:
    """Closest points of triangles ``(a, b, c)`` to points ``p`` (all ``(N, 3)``), row by row.

    Returns ``(closest (N, 3), barycentric (N, 3))``. The Voronoi-region method of Ericson
    (Real-Time Collision Detection, 5.1.5), vectorised; a degenerate triangle (a segment or a
    point) gives the closest point of its edges."""
    ab, ac, ap = b - a, c - a, p - a
    bp = p - b
    cp = p - c
    d1 = np.einsum("ij,ij->i", ab, ap)
    d2 = np.einsum("ij,ij->i", ac, ap)
    d3 = np.einsum("ij,ij->i", ab, bp)
    d4 = np.einsum("ij,ij->i", ac, bp)
    d5 = np.einsum("ij,ij->i", ab, cp)
    d6 = np.einsum("ij,ij->i", ac, cp)
    va = d3 * d6 - d5 * d4
    vb = d5 * d2 - d1 * d6
    vc = d1 * d4 - d3 * d2
    with np.errstate(divide="ignore", invalid="ignore"):
        denom = va + vb + vc
        v_in = vb / denom
        w_in = vc / denom
        e43, e56 = d4 - d3, d5 - d6
        w_bc = e43 / (e43 + e56)
        w_ac = d2 / (d2 - d6)
        v_ab = d1 / (d1 - d3)
    # regions in Ericson's order: the first that applies wins
    conds = [
        (d1 <= 0) & (d2 <= 0),  # vertex a
        (d3 >= 0) & (d4 <= d3),  # vertex b
        (vc <= 0) & (d1 >= 0) & (d3 <= 0),  # edge ab
        (d6 >= 0) & (d5 <= d6),  # vertex c
        (vb <= 0) & (d2 >= 0) & (d6 <= 0),  # edge ac
        (va <= 0) & (e43 >= 0) & (e56 >= 0),  # edge bc
    ]
    zero, one = 0.0, 1.0
    v = np.select(conds, [zero, one, v_ab, zero, zero, 1.0 - w_bc], v_in)
    w = np.select(conds, [zero, zero, zero, one, w_ac, w_bc], w_in)
    bary = np.column_stack([1.0 - v - w, v, w])
    bad = ~np.isfinite(bary).all(axis=1)
    if bad.any() or (denom == 0).any():
        # zero-area triangles (a segment or a point): the closest of the three edges
        i = np.flatnonzero(bad | (denom == 0))
        best_d = np.full(len(i), np.inf)
        best_b = np.zeros((len(i), 3))
        corners = (a[i], b[i], c[i])
        for s, t in ((0, 1), (1, 2), (2, 0)):
            e = corners[t] - corners[s]
            ee = np.einsum("ij,ij->i", e, e)
            with np.errstate(divide="ignore", invalid="ignore"):
                lam = np.einsum("ij,ij->i", p[i] - corners[s], e) / ee
            lam = np.where(ee > 0, np.clip(lam, 0.0, 1.0), 0.0)
            q = corners[s] + lam[:, None] * e
            d = np.einsum("ij,ij->i", p[i] - q, p[i] - q)
            better = d < best_d
            best_d = np.where(better, d, best_d)
            bb = np.zeros((len(i), 3))
            bb[:, s] = 1.0 - lam
            bb[:, t] += lam
            best_b[better] = bb[better]
        bary[i] = best_b
    closest = a + bary[:, 1:2] * ab + bary[:, 2:] * ac
    if bad.any():
        closest[bad] = bary[bad, :1] * a[bad] + bary[bad, 1:2] * b[bad] + bary[bad, 2:] * c[bad]
    return closest, bary


def closest_points(points: ArrayLike, triangles: ArrayLike) -> F64:
    """Closest point of each triangle ``(N, 3, 3)`` to each point ``(N, 3)``, rows paired:
    :func:`closest_points_on_triangles` without the barycentric coordinates."""
    x = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    t = np.asarray(triangles, dtype=np.float64).reshape(-1, 3, 3)
    return closest_points_on_triangles(x, t[:, 0], t[:, 1], t[:, 2])[0]


def closest_point_on_triangle(x: ArrayLike, tri: ArrayLike) -> F64:
    """Closest point of one triangle ``(3, 3)`` to one point ``(3,)``."""
    return closest_points(np.asarray(x, dtype=np.float64)[None], np.asarray(tri)[None])[0]


# --------------------------------------------------------------------------------------------
# Z-order (Morton) ordering


def morton_codes(cells: NDArray[np.uint64]) -> NDArray[np.uint64]:
    """Z-order codes of ``(N, 3)`` integer grid cells (each coordinate below ``2**21``): bit
    ``k`` of axis ``j`` becomes bit ``3 k + j`` of the code."""

    def spread(x: NDArray[np.uint64]) -> NDArray[np.uint64]:
        x = x & np.uint64(0x1FFFFF)
        x = (x | (x << np.uint64(32))) & np.uint64(0x1F00000000FFFF)
        x = (x | (x << np.uint64(16))) & np.uint64(0x1F0000FF0000FF)
        x = (x | (x << np.uint64(8))) & np.uint64(0x100F00F00F00F00F)
        x = (x | (x << np.uint64(4))) & np.uint64(0x10C30C30C30C30C3)
        x = (x | (x << np.uint64(2))) & np.uint64(0x1249249249249249)
        return x

    q = np.asarray(cells, dtype=np.uint64).reshape(-1, 3)
    return spread(q[:, 0]) | (spread(q[:, 1]) << np.uint64(1)) | (spread(q[:, 2]) << np.uint64(2))


def morton_order(points: ArrayLike, bits: int = 21, *, per_axis: bool = False) -> I64:
    """A permutation ``(N,)`` that sorts ``(N, 3)`` points along a Z-order (Morton) curve:
    neighbours in the order are near in space, so queries made in this order hit the same tree
    nodes one after another, and consecutive blocks of sorted items have small boxes.

    The points' bounding box is cut into ``2**bits`` cells per axis (``bits`` at most 21): a
    cube with the box's largest side by default, or each axis scaled on its own
    (``per_axis=True``, the simulator's blocks of triangles). Ties keep their input order."""
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if len(p) < 2:
        return np.arange(len(p), dtype=np.int64)
    top = 2**bits - 1
    lo = p.min(axis=0)
    if per_axis:
        span = np.maximum(p.max(axis=0) - lo, 1e-9)
        cells = np.minimum((p - lo) / span * float(top), float(top))
    else:
        side = float((p.max(axis=0) - lo).max()) or 1.0
        cells = (p - lo) * (top / side)
    code = morton_codes(cells.astype(np.uint64))
    return np.argsort(code, kind="stable").astype(np.int64)


# --------------------------------------------------------------------------------------------
# Frames


def plane_basis(u: ArrayLike) -> tuple[F64, F64]:
    """Two unit vectors ``(e1, e2)`` that make a right-handed frame ``(e1, e2, u)`` with the
    direction ``u`` (normalised first; ``(3,)``)."""
    u = np.asarray(u, dtype=np.float64).reshape(3)
    u = u / np.linalg.norm(u)
    helper = np.array([1.0, 0.0, 0.0]) if abs(u[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = np.cross(helper, u)
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(u, e1)
    return e1, e2
