"""Comparing a scan with its reference: exact distances, Chamfer distance, deviations, ICP.

Pure math on arrays (mm): no files, no printing. The entry point is :func:`compare_scan`
(arrays in, a :class:`ChamferReport` out); ``aracmm chamfer`` is a thin layer over it.

Method (see ``docs/compare.md`` for the derivations):

- **scan -> reference**: for every measured point, the exact Euclidean distance to the nearest
  point of the reference *surface* (point-to-triangle, not point-to-vertex), against the whole
  reference mesh.
- **reference -> scan**: the reference is sampled uniformly by area (``density`` points per
  mm², seeded), on the part of it the scan could see (the *crop*, below); every sample's exact
  distance to the scan's surface when the scan is a mesh, else to the nearest scan point.
- **crop** (``crop="auto"``), with ``u = -approach`` the direction the probe comes from:
  a reference sample is kept when (1) its triangle faces the probe, ``n . u > facing_min_cos``
  (default 0: any front-facing triangle; vertical and down-facing ones are out), (2) it lies
  inside the scan's *footprint*, the convex hull of the scan points projected along the
  approach direction, and (3) it is not occluded, i.e. the ray from it towards ``u`` hits no
  reference triangle. Nothing in the rule looks at where the scan points are in depth, so
  missing material inside the footprint is never hidden. ``crop="none"`` samples the whole
  reference.
- **report**: both one-sided means, their sum (the paper's eq. 12 with plain, not squared,
  Euclidean distances), RMS and maximum (one-sided Hausdorff) of each side, percentiles,
  counts, the density and seed.
- ``mode="points"``: the plain point-set Chamfer distance between the scan's points and the
  same reference samples, with a KD-tree, for comparison with published numbers. Its floor on a
  perfect scan is about ``1 / (2 sqrt(density)) + 0.383 * pitch`` (see the docs).

Exact point-to-mesh distances come from :class:`MeshIndex`: libigl's AABB tree when the
``libigl`` package is installed, else a pure numpy/scipy method that is exact too (a KD-tree over
triangle centroids, candidates pruned with a bound that cannot miss the nearest triangle).
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial import ConvexHull, QhullError, cKDTree

from aracmm.errors import AracmmError
from aracmm.shapes import Mesh, face_normals, weld

F64 = NDArray[np.float64]
I64 = NDArray[np.int64]

#: Default reference sampling density, points per mm² (a sample every 0.5 mm on average).
DEFAULT_DENSITY = 4.0
#: Default approach direction of the probe: straight down.
DEFAULT_APPROACH = (0.0, 0.0, -1.0)
PERCENTILES = (50.0, 90.0, 95.0, 99.0)

Backend = Literal["auto", "igl", "numpy"]


class NoOverlapError(AracmmError):
    """The scan and the reference do not overlap (wrong frame, wrong file, wrong approach)."""


class CompareInputError(AracmmError):
    """Arrays handed to the comparison are unusable (empty, non-finite, degenerate)."""


# --------------------------------------------------------------------------------------------
# Point-to-triangle distances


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


def morton_order(points: F64, bits: int = 21) -> I64:
    """A permutation that sorts ``(N, 3)`` points along a Z-order (Morton) curve: queries in this
    order hit the same tree nodes one after another (3-10x faster on large inputs)."""
    p = np.asarray(points, dtype=np.float64)
    if len(p) < 2:
        return np.arange(len(p), dtype=np.int64)
    lo = p.min(axis=0)
    span = float((p.max(axis=0) - lo).max()) or 1.0
    q = ((p - lo) * ((2**bits - 1) / span)).astype(np.uint64)

    def spread(x: NDArray[np.uint64]) -> NDArray[np.uint64]:
        x = x & np.uint64(0x1FFFFF)
        x = (x | (x << np.uint64(32))) & np.uint64(0x1F00000000FFFF)
        x = (x | (x << np.uint64(16))) & np.uint64(0x1F0000FF0000FF)
        x = (x | (x << np.uint64(8))) & np.uint64(0x100F00F00F00F00F)
        x = (x | (x << np.uint64(4))) & np.uint64(0x10C30C30C30C30C3)
        x = (x | (x << np.uint64(2))) & np.uint64(0x1249249249249249)
        return x

    code = spread(q[:, 0]) | (spread(q[:, 1]) << np.uint64(1)) | (spread(q[:, 2]) << np.uint64(2))
    return np.argsort(code, kind="stable").astype(np.int64)


def _have_igl() -> bool:
    try:
        import igl  # noqa: F401
    except ImportError:
        return False
    return True


def default_backend() -> str:
    """``"igl"`` when libigl is installed, else ``"numpy"``."""
    return "igl" if _have_igl() else "numpy"


@dataclass(frozen=True)
class Closest:
    """Result of a closest-point query: ``distance`` ``(N,)`` mm, ``face`` ``(N,)`` index of
    the nearest face of the mesh, ``point`` ``(N, 3)`` the nearest surface point."""

    distance: F64
    face: I64
    point: F64


class MeshIndex:
    """A triangle mesh prepared for exact closest-point and ray queries.

    ``backend="igl"`` uses libigl's AABB tree; ``"numpy"`` an exact pure numpy/scipy method;
    ``"auto"`` takes igl when it is installed. Both give the same distances (to rounding)."""

    def __init__(self, mesh: Mesh, backend: Backend = "auto") -> None:
        if len(mesh.faces) == 0:
            raise CompareInputError("the mesh has no triangles")
        self.mesh = mesh
        name = default_backend() if backend == "auto" else backend
        if name == "igl" and not _have_igl():
            raise CompareInputError("backend 'igl' needs the libigl package (pip install libigl)")
        self.backend = name
        tri = mesh.triangles
        # faces in Morton order of their centroids: better locality for either backend
        self._perm = morton_order(tri.mean(axis=1))
        self._faces = np.ascontiguousarray(mesh.faces[self._perm])
        self._v = np.ascontiguousarray(mesh.vertices)
        self._tree: Any = None
        self._classes: list[tuple[I64, cKDTree, F64]] | None = None
        self._ray_cache: dict[tuple[float, float, float], Any] = {}
        if name == "igl":
            import igl

            self._tree = igl.AABB()
            self._tree.init(self._v, self._faces)
        else:
            self._classes = _size_classes(self._v[self._faces])

    # -- closest points ----------------------------------------------------------------------

    def closest(self, points: ArrayLike, *, presorted: bool = False) -> Closest:
        """Exact nearest surface points of ``(N, 3)`` query points. The queries are run in
        Morton order (``presorted=True``: the caller already sorted them spatially)."""
        p = np.ascontiguousarray(points, dtype=np.float64).reshape(-1, 3)
        n = len(p)
        if n == 0:
            return Closest(np.zeros(0), np.zeros(0, dtype=np.int64), np.zeros((0, 3)))
        order = np.arange(n) if presorted else morton_order(p)
        ps = p if presorted else np.ascontiguousarray(p[order])
        if self.backend == "igl":
            sq, fi, cp = self._tree.squared_distance(self._v, self._faces, ps)
            d = np.sqrt(np.maximum(sq, 0.0))
            fi = np.asarray(fi, dtype=np.int64)
        else:
            d, fi, cp = self._closest_numpy(ps)
        dist = np.empty(n)
        face = np.empty(n, dtype=np.int64)
        pt = np.empty((n, 3))
        dist[order], face[order], pt[order] = d, self._perm[fi], cp
        return Closest(dist, face, pt)

    def _closest_numpy(self, ps: F64, chunk: int = 65536) -> tuple[F64, I64, F64]:
        """Exact nearest triangles without a BVH. For a triangle T with centroid c_T and
        radius r_T (farthest corner from c_T), ``dist(p, T) >= |p - c_T| - r_T``. Per size
        class (radius within a factor of 2, largest ``rmax``), the k nearest centroids are
        evaluated exactly, and k grows until the k-th centroid is farther than
        ``best + rmax``: no unseen triangle of the class can then be nearer than the best."""
        assert self._classes is not None
        n = len(ps)
        best_d = np.full(n, np.inf)
        best_f = np.zeros(n, dtype=np.int64)
        best_p = np.zeros((n, 3))
        tri = self._v[self._faces]

        def evaluate(qi: I64, cand: I64) -> None:
            # rows qi (M,) against candidate faces cand (M, k), tree order; keep the best
            k = cand.shape[1]
            if k == 0:
                return
            rows = np.repeat(qi, k)
            f = cand.reshape(-1)
            t = tri[f]
            q = ps[rows]
            cp, _ = closest_points_on_triangles(q, t[:, 0], t[:, 1], t[:, 2])
            diff = q - cp
            d = np.sqrt(np.einsum("ij,ij->i", diff, diff)).reshape(-1, k)
            j = np.argmin(d, axis=1)
            dj = d[np.arange(len(qi)), j]
            better = dj < best_d[qi]
            sel = qi[better]
            best_d[sel] = dj[better]
            pick = np.flatnonzero(better) * k + j[better]
            best_f[sel] = f[pick]
            best_p[sel] = cp[pick]

        def evaluate_pairs(qi: I64, f: I64) -> None:
            # pairs (query row qi[j], face f[j]); a row may repeat: keep its nearest face
            if len(qi) == 0:
                return
            t = tri[f]
            q = ps[qi]
            cp, _ = closest_points_on_triangles(q, t[:, 0], t[:, 1], t[:, 2])
            diff = q - cp
            d = np.sqrt(np.einsum("ij,ij->i", diff, diff))
            o = np.lexsort((d, qi))
            first = np.ones(len(o), dtype=bool)
            first[1:] = qi[o[1:]] != qi[o[:-1]]
            o = o[first]
            better = d[o] < best_d[qi[o]]
            o = o[better]
            best_d[qi[o]] = d[o]
            best_f[qi[o]] = f[o]
            best_p[qi[o]] = cp[o]

        def query(tree: cKDTree, rows: I64, k: int, rmax: float | None) -> tuple[F64, I64]:
            # k nearest centres; with rmax, only those within best + rmax (spatially sorted
            # rows go in blocks that share one bound: a far bound makes KD-trees slow)
            if rmax is None:
                dd, ii = tree.query(ps[rows], k=k, workers=-1 if len(rows) > 20000 else 1)
                return dd.reshape(len(rows), k), ii.reshape(len(rows), k)
            dd = np.empty((len(rows), k))
            ii = np.empty((len(rows), k), dtype=np.int64)
            block = 4096
            for s in range(0, len(rows), block):
                r = rows[s : s + block]
                ub = float((best_d[r].max() + rmax) * (1 + 1e-9) + 1e-12)
                d, i = tree.query(ps[r], k=k, distance_upper_bound=ub)
                dd[s : s + block], ii[s : s + block] = d.reshape(len(r), k), i.reshape(len(r), k)
            return dd, ii

        for number, (ids, tree, radii) in enumerate(self._classes):
            m = len(ids)
            rmax = float(radii.max())
            if number == 0:
                pending = np.arange(n)
            else:  # can this class beat the best so far at all?
                d1, _ = query(tree, np.arange(n), 1, rmax)
                pending = np.flatnonzero(d1[:, 0] <= (best_d + rmax) * (1 + 1e-12) + 1e-12)
            k, prev = min(16 if number == 0 else 4, m), 0
            while pending.size:
                dd, ii = query(tree, pending, k, None if number == 0 and prev == 0 else rmax)
                if number == 0 and prev == 0:  # the 4 nearest first: a good bound at once
                    head = min(4, k)
                    step = max(1, chunk // head)
                    for s in range(0, len(pending), step):
                        evaluate(pending[s : s + step], ids[ii[s : s + step, :head]])
                    prev = head
                new_d, new_i = dd[:, prev:], np.minimum(ii[:, prev:], m - 1)
                # only the spheres that reach closer than the best so far (inf: none there)
                useful = new_d - radii[new_i] <= best_d[pending, None] * (1 + 1e-12) + 1e-12
                rows, cols = np.nonzero(useful)
                cand = ids[new_i[rows, cols]]
                for s in range(0, len(rows), chunk):
                    evaluate_pairs(pending[rows[s : s + chunk]], cand[s : s + chunk])
                bound = (best_d[pending] + rmax) * (1 + 1e-12) + 1e-12
                pending = pending[(k < m) & (dd[:, -1] <= bound)]
                prev, k = k, min(m, 2 * k)
        return best_d, best_f, best_p

    # -- rays --------------------------------------------------------------------------------

    def hits(self, origins: ArrayLike, direction: ArrayLike) -> NDArray[np.bool_]:
        """``(N,)`` True where the ray from ``origins[i]`` along the unit ``direction`` hits a
        triangle at a positive distance (origins on the surface should be nudged first)."""
        o = np.ascontiguousarray(origins, dtype=np.float64).reshape(-1, 3)
        u = np.asarray(direction, dtype=np.float64).reshape(3)
        u = u / np.linalg.norm(u)
        if len(o) == 0:
            return np.zeros(0, dtype=bool)
        order = morton_order(o)
        os_ = np.ascontiguousarray(o[order])
        if self.backend == "igl":
            dirs = np.ascontiguousarray(np.broadcast_to(u, os_.shape))
            fi, t, _ = self._tree.intersect_ray_first(self._v, self._faces, os_, dirs)
            t = np.asarray(t)
            hit_sorted = (np.asarray(fi) >= 0) & np.isfinite(t) & (t > 0)
        else:
            hit_sorted = self._hits_numpy(os_, u)
        hit = np.empty(len(o), dtype=bool)
        hit[order] = hit_sorted
        return hit

    def _hits_numpy(self, o: F64, u: F64, chunk: int = 32768) -> NDArray[np.bool_]:
        key = (float(u[0]), float(u[1]), float(u[2]))
        if key not in self._ray_cache:
            e1, e2 = _plane_basis(u)
            tri = self._v[self._faces]
            t2 = np.stack([tri @ e1, tri @ e2], axis=-1)  # (F, 3, 2)
            h = tri @ u  # (F, 3) heights along u
            area2 = (t2[:, 1, 0] - t2[:, 0, 0]) * (t2[:, 2, 1] - t2[:, 0, 1]) - (
                t2[:, 2, 0] - t2[:, 0, 0]
            ) * (t2[:, 1, 1] - t2[:, 0, 1])
            ok = np.abs(area2) > 1e-14 * max(1.0, float(np.abs(t2).max()) ** 2)
            ids = np.flatnonzero(ok)
            self._ray_cache[key] = (e1, e2, t2, h, area2, _classes_2d(ids, t2[ids]))
        e1, e2, t2, h, area2, classes = self._ray_cache[key]
        q2 = np.column_stack([o @ e1, o @ e2])
        qh = o @ u
        hit = np.zeros(len(o), dtype=bool)
        for ids, tree, radii in classes:
            rmax = float(radii.max())
            k = min(8, len(ids))
            pending = np.arange(len(o))
            prev = 0
            ub = rmax * (1 + 1e-9) + 1e-12
            while pending.size:
                dd, ii = tree.query(q2[pending], k=k, distance_upper_bound=ub, workers=-1)
                dd, ii = dd.reshape(len(pending), k), ii.reshape(len(pending), k)
                d_new, cand = dd[:, prev:], ii[:, prev:]
                r_idx, c_idx = np.nonzero(d_new - radii[np.minimum(cand, len(ids) - 1)] <= 1e-12)
                rows = pending[r_idx]
                f = ids[cand[r_idx, c_idx]]
                inside, height = _point_in_tri_2d(q2[rows], t2[f], h[f], area2[f])
                above = inside & (height > qh[rows])
                hit[rows[above]] = True
                more = (k < len(ids)) & (dd[:, -1] <= rmax * (1 + 1e-12) + 1e-12)
                pending = pending[more & ~hit[pending]]
                prev, k = k, min(len(ids), k * 4)
        return hit


def _proxies(tri: F64, max_level: int = 12) -> tuple[F64, F64, I64]:
    """Bounding spheres that cover every triangle: ``(centers, radii, owner)``.

    A well-shaped triangle is covered by the sphere about its centroid through its farthest
    corner. A sliver (radius more than twice the square root of its area) is cut in two at the
    midpoint of its longest edge, again and again, so that long thin triangles are covered by
    a chain of small spheres instead of one large one: the pruning bound stays tight. Works for
    ``(F, 3, D)`` triangles in 2D or 3D."""
    owner = np.arange(len(tri), dtype=np.int64)
    t = tri
    centers: list[F64] = []
    radii: list[F64] = []
    owners: list[I64] = []
    budget = 4 * len(tri)
    for level in range(max_level + 1):
        c = t.mean(axis=1)
        r = np.sqrt(((t - c[:, None, :]) ** 2).sum(axis=2)).max(axis=1)
        e1, e2 = t[:, 1] - t[:, 0], t[:, 2] - t[:, 0]
        if t.shape[2] == 3:
            area = 0.5 * np.linalg.norm(np.cross(e1, e2), axis=1)
        else:
            area = 0.5 * np.abs(e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0])
        split = (r > 4.0 * np.sqrt(area)) & (area > 0)
        total = int(sum(len(x) for x in centers)) + len(t) + int(split.sum())
        if level == max_level or total > budget:
            split[:] = False
        keep = ~split
        centers.append(c[keep])
        radii.append(r[keep])
        owners.append(owner[keep])
        if not split.any():
            break
        t, owner = t[split], owner[split]
        # cut at the midpoint of the longest edge
        lengths = np.stack(
            [((t[:, (k + 1) % 3] - t[:, k]) ** 2).sum(axis=1) for k in range(3)], axis=1
        )
        k = np.argmax(lengths, axis=1)
        rows = np.arange(len(t))
        vi, vj, vk = t[rows, k], t[rows, (k + 1) % 3], t[rows, (k + 2) % 3]
        mid = 0.5 * (vi + vj)
        t = np.concatenate([np.stack([vi, mid, vk], axis=1), np.stack([mid, vj, vk], axis=1)])
        owner = np.concatenate([owner, owner])
    return np.concatenate(centers), np.concatenate(radii), np.concatenate(owners)


def _size_classes(tri: F64) -> list[tuple[I64, cKDTree, F64]]:
    """Covering spheres of the triangles grouped by radius, with a KD-tree over their centres:
    see :func:`_proxies` and :func:`_classes_from`."""
    c, r, owner = _proxies(tri)
    return _classes_from(owner, c, r)


def _classes_2d(ids: I64, t2: F64) -> list[tuple[I64, cKDTree, F64]]:
    c, r, owner = _proxies(t2)
    return _classes_from(ids[owner], c, r)


def _classes_from(ids: I64, c: F64, r: F64) -> list[tuple[I64, cKDTree, F64]]:
    """Items (``ids``, centres ``c``, radii ``r``) grouped by radius within a factor of 2 (a
    group of fewer than 1% of the items joins the next larger one), the most populous first,
    each with a KD-tree over its centres and its largest radius."""
    if len(ids) == 0:
        return []
    rpos = np.maximum(r, float(r.max()) * 1e-6 + 1e-300)
    bins = np.maximum(np.floor(np.log2(rpos / rpos.max())).astype(np.int64), -20)
    levels = np.unique(bins)
    groups: list[I64] = []
    carry = np.zeros(0, dtype=np.int64)
    for b in levels:  # from small radii to large
        sel = np.concatenate([carry, np.flatnonzero(bins == b)])
        if len(sel) < 0.01 * len(ids) and b != levels[-1]:
            carry = sel
            continue
        groups.append(sel)
        carry = np.zeros(0, dtype=np.int64)
    groups.sort(key=len, reverse=True)
    return [(ids[g], cKDTree(c[g], balanced_tree=False, compact_nodes=False), r[g]) for g in groups]


def _point_in_tri_2d(q: F64, t2: F64, h: F64, area2: F64) -> tuple[NDArray[np.bool_], F64]:
    """Is 2D point ``q`` inside the projected triangle ``t2`` (closed, with a relative
    tolerance), and the height (along the projection) of the triangle's plane at ``q``."""
    a, b, c = t2[:, 0], t2[:, 1], t2[:, 2]

    def cross(o: F64, p: F64, r: F64) -> F64:
        return (p[:, 0] - o[:, 0]) * (r[:, 1] - o[:, 1]) - (r[:, 0] - o[:, 0]) * (p[:, 1] - o[:, 1])

    w0 = cross(b, c, q) / area2
    w1 = cross(c, a, q) / area2
    w2 = 1.0 - w0 - w1
    tol = 1e-12
    inside = (w0 >= -tol) & (w1 >= -tol) & (w2 >= -tol)
    height = w0 * h[:, 0] + w1 * h[:, 1] + w2 * h[:, 2]
    return inside, height


def _plane_basis(u: F64) -> tuple[F64, F64]:
    """Two unit vectors that make a right-handed frame ``(e1, e2, u)``."""
    u = u / np.linalg.norm(u)
    helper = np.array([1.0, 0.0, 0.0]) if abs(u[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = np.cross(helper, u)
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(u, e1)
    return e1, e2


def point_mesh_distance(points: ArrayLike, mesh: Mesh, backend: Backend = "auto") -> Closest:
    """Exact distances from ``(N, 3)`` points to the surface of ``mesh`` (a one-off query;
    build a :class:`MeshIndex` to query one mesh many times)."""
    return MeshIndex(mesh, backend).closest(points)


# --------------------------------------------------------------------------------------------
# Signed deviations


def signed_distances(mesh: Mesh, points: F64, closest: Closest) -> F64:
    """Distances with a sign: positive outside the material (above the surface, against its
    normals), negative inside. The sign comes from the angle-weighted pseudonormal of the
    closest feature (face, edge or vertex), which is right for every point near a closed,
    consistently oriented mesh (Baerentzen & Aanaes 2005), including near sharp edges where a
    face normal would flip it. The mesh's vertices are welded first, so a soup works too."""
    v, inv = weld(mesh.vertices)
    f = inv[mesh.faces]
    tri = v[f]
    fn = face_normals(tri)
    # angle-weighted vertex normals
    vn = np.zeros((len(v), 3))
    for k in range(3):
        e1 = tri[:, (k + 1) % 3] - tri[:, k]
        e2 = tri[:, (k + 2) % 3] - tri[:, k]
        n1 = np.linalg.norm(e1, axis=1)
        n2 = np.linalg.norm(e2, axis=1)
        with np.errstate(invalid="ignore", divide="ignore"):
            cosang = np.einsum("ij,ij->i", e1, e2) / (n1 * n2)
        ang = np.arccos(np.clip(np.nan_to_num(cosang, nan=1.0), -1.0, 1.0))
        for j in range(3):
            vn[:, j] += np.bincount(f[:, k], weights=ang * fn[:, j], minlength=len(v))
    # edge normals: sum of the adjacent face normals
    e = np.concatenate([f[:, [1, 2]], f[:, [2, 0]], f[:, [0, 1]]])  # edge opposite corner k
    e.sort(axis=1)
    ekey = e[:, 0] * len(v) + e[:, 1]
    uk, einv = np.unique(ekey, return_inverse=True)
    en = np.zeros((len(uk), 3))
    fn3 = np.concatenate([fn, fn, fn])
    for j in range(3):
        en[:, j] = np.bincount(einv, weights=fn3[:, j], minlength=len(uk))
    edge_of = einv.reshape(3, -1).T  # (F, 3): edge opposite corner k

    fi = closest.face
    t = tri[fi]
    _, bary = closest_points_on_triangles(closest.point, t[:, 0], t[:, 1], t[:, 2])
    eps = 1e-9
    small = bary <= eps
    nsmall = small.sum(axis=1)
    normal = fn[fi].copy()
    at_edge = nsmall == 1
    if at_edge.any():
        k = np.argmax(small[at_edge], axis=1)
        normal[at_edge] = en[edge_of[fi[at_edge], k]]
    at_vertex = nsmall >= 2
    if at_vertex.any():
        k = np.argmax(bary[at_vertex], axis=1)
        normal[at_vertex] = vn[f[fi[at_vertex], k]]
    s = np.einsum("ij,ij->i", np.asarray(points) - closest.point, normal)
    return np.where(s < 0, -closest.distance, closest.distance)


# --------------------------------------------------------------------------------------------
# Sampling and cropping


def sample_surface(
    mesh: Mesh, density: float, seed: int = 0, face_mask: NDArray[np.bool_] | None = None
) -> tuple[F64, I64]:
    """Uniform, area-weighted random points on the faces selected by ``face_mask`` (all by
    default): ``round(density * area)`` points (at least 1 when the area is positive), with
    ``numpy.random.default_rng(seed)``. Returns ``(points (M, 3), face index (M,))``."""
    if not density > 0 or not math.isfinite(density):
        raise CompareInputError(f"sampling density must be positive, got {density}")
    ids = np.arange(len(mesh.faces)) if face_mask is None else np.flatnonzero(face_mask)
    areas = mesh.face_areas[ids]
    total = float(areas.sum())
    if total <= 0:
        return np.zeros((0, 3)), np.zeros(0, dtype=np.int64)
    m = max(1, round(density * total))
    rng = np.random.default_rng(seed)
    cdf = np.cumsum(areas)
    pick = np.searchsorted(cdf, rng.random(m) * cdf[-1], side="right")
    pick = np.minimum(pick, len(ids) - 1)
    face = ids[pick]
    uv = rng.random((m, 2))
    flip = uv.sum(axis=1) > 1.0
    uv[flip] = 1.0 - uv[flip]
    t = mesh.triangles[face]
    pts = t[:, 0] + uv[:, :1] * (t[:, 1] - t[:, 0]) + uv[:, 1:] * (t[:, 2] - t[:, 0])
    return pts, face.astype(np.int64)


@dataclass(frozen=True)
class Footprint:
    """The scan's footprint: the convex hull of its points projected along the approach
    direction, in the plane basis ``(e1, e2)`` (``hull`` ``(K, 2)`` counter-clockwise)."""

    e1: F64
    e2: F64
    hull: F64
    area_mm2: float

    def contains(self, points: F64, tol: float = 1e-9) -> NDArray[np.bool_]:
        q = np.column_stack([points @ self.e1, points @ self.e2])
        inside = np.ones(len(q), dtype=bool)
        h = self.hull
        scale = max(1.0, float(np.abs(h).max()))
        for i in range(len(h)):
            a, b = h[i], h[(i + 1) % len(h)]
            cross = (b[0] - a[0]) * (q[:, 1] - a[1]) - (b[1] - a[1]) * (q[:, 0] - a[0])
            inside &= cross >= -tol * scale * np.hypot(*(b - a))
        return inside


def footprint(points: F64, approach: ArrayLike) -> Footprint:
    """The convex hull of ``points`` projected on the plane normal to ``approach``."""
    u = -_unit(approach)
    e1, e2 = _plane_basis(u)
    q = np.column_stack([points @ e1, points @ e2])
    if len(q) < 3:
        raise CompareInputError(
            f"the scan has {len(q)} points: a footprint needs at least 3 (use --crop none)"
        )
    q = _hull_candidates(q)
    try:
        hull = ConvexHull(q)
    except QhullError:
        raise CompareInputError(
            "the scan's points are collinear seen along the approach direction: no footprint "
            "(use --crop none or check --approach)"
        ) from None
    return Footprint(e1, e2, q[hull.vertices], float(hull.volume))


def _hull_candidates(q: F64) -> F64:
    """Drop points strictly inside the polygon of the extreme points in 8 directions
    (Akl-Toussaint): they cannot be hull vertices, and most of a scan's points are such."""
    if len(q) < 256:
        return q
    x, y = q[:, 0], q[:, 1]
    projections = (x, x + y, y, y - x)
    # extreme points counter-clockwise: +x, +(x+y), +y, +(y-x), -x, -(x+y), -y, -(y-x)
    idx = [int(np.argmax(p)) for p in projections] + [int(np.argmin(p)) for p in projections]
    ext = q[idx]
    inside = np.ones(len(q), dtype=bool)
    scale = 1e-9 * (1.0 + float(np.abs(ext).max()))
    m = 0
    for i in range(8):
        a, b = ext[i], ext[(i + 1) % 8]
        if (a == b).all():
            continue
        m += 1
        inside &= (b[0] - a[0]) * (y - a[1]) - (b[1] - a[1]) * (x - a[0]) > scale * float(
            np.hypot(*(b - a))
        )
    if m < 3:
        return q
    return q[~inside]


def facing_mask(mesh: Mesh, approach: ArrayLike, min_cos: float = 0.0) -> NDArray[np.bool_]:
    """Faces whose outward normal points back towards the probe: ``n . (-approach) > min_cos``
    (and positive area)."""
    u = -_unit(approach)
    return (mesh.face_normals @ u > min_cos) & (mesh.face_areas > 0)


def _unit(v: ArrayLike) -> F64:
    a = np.asarray(v, dtype=np.float64).reshape(3)
    n = float(np.linalg.norm(a))
    if not n > 0 or not math.isfinite(n):
        raise CompareInputError(f"the approach direction must be a non-zero vector, got {a}")
    return a / n


# --------------------------------------------------------------------------------------------
# Alignment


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
        _check_rigid(t0)
        t, rms, it, ok = run(t0, max_iter)
        return Alignment(t, rms, it, ok, "given")
    trials = [run(g, 8) for g in principal_axes_guesses(p, index.mesh, seed)]
    best = min(trials, key=lambda r: r[1])
    t, rms, it, ok = run(best[0], max_iter)
    return Alignment(t, rms, it + best[2], ok, "principal-axes")


def _check_rigid(t: F64) -> None:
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


# --------------------------------------------------------------------------------------------
# The report


@dataclass(frozen=True)
class SideStats:
    """Statistics of one side's unsigned distances (mm)."""

    mean: float
    rms: float
    max: float
    std: float
    percentiles: dict[str, float]
    count: int

    @classmethod
    def of(cls, d: F64, percentiles: Sequence[float] = PERCENTILES) -> SideStats:
        if len(d) == 0:
            nan = float("nan")
            return cls(nan, nan, nan, nan, {f"p{q:g}": nan for q in percentiles}, 0)
        pv = np.percentile(d, list(percentiles))
        return cls(
            mean=float(d.mean()),
            rms=float(np.sqrt(np.mean(d * d))),
            max=float(d.max()),
            std=float(d.std()),
            percentiles={f"p{q:g}": float(v) for q, v in zip(percentiles, pv, strict=True)},
            count=len(d),
        )


@dataclass(frozen=True)
class ChamferReport:
    """The comparison of a scan with its reference (all lengths mm, areas mm²).

    ``chamfer`` = ``scan_to_ref.mean + ref_to_scan.mean`` (the paper's eq. 12, plain Euclidean
    distances); ``rms`` is the RMS of the scan-to-reference distances (the scan's deviation);
    ``hausdorff`` = the larger of the two one-sided maxima. ``scan_distances`` (and
    ``scan_signed``, when asked) are per scan point, in the scan's order; ``scan_points`` are the
    scan's points in the reference frame (after alignment)."""

    mode: str
    crop: str
    scan_to_ref: SideStats
    ref_to_scan: SideStats
    chamfer: float
    rms: float
    hausdorff: float
    density_per_mm2: float
    seed: int
    approach: tuple[float, float, float]
    backend: str
    ref_to_scan_target: str
    n_scan_points: int
    n_scan_faces: int
    n_ref_faces: int
    n_ref_faces_facing: int
    n_ref_samples: int
    ref_area_mm2: float
    facing_area_mm2: float
    footprint_area_mm2: float | None
    n_samples_outside_footprint: int
    n_samples_occluded: int
    alignment: Alignment | None
    scan_points: F64 = field(repr=False)
    scan_distances: F64 = field(repr=False)
    scan_signed: F64 | None = field(repr=False, default=None)
    ref_samples: F64 = field(repr=False, default_factory=lambda: np.zeros((0, 3)))
    ref_distances: F64 = field(repr=False, default_factory=lambda: np.zeros(0))
    timings: dict[str, float] = field(repr=False, default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        """A JSON-ready summary (no per-point arrays)."""
        out: dict[str, Any] = {
            "mode": self.mode,
            "crop": self.crop,
            "scan_to_ref_mean": self.scan_to_ref.mean,
            "ref_to_scan_mean": self.ref_to_scan.mean,
            "chamfer": self.chamfer,
            "rms": self.rms,
            "hausdorff": self.hausdorff,
            "scan_to_ref_rms": self.scan_to_ref.rms,
            "ref_to_scan_rms": self.ref_to_scan.rms,
            "scan_to_ref_max": self.scan_to_ref.max,
            "ref_to_scan_max": self.ref_to_scan.max,
            "scan_to_ref_std": self.scan_to_ref.std,
            "ref_to_scan_std": self.ref_to_scan.std,
            "scan_to_ref_percentiles": self.scan_to_ref.percentiles,
            "ref_to_scan_percentiles": self.ref_to_scan.percentiles,
            "density_per_mm2": self.density_per_mm2,
            "seed": self.seed,
            "approach": list(self.approach),
            "backend": self.backend,
            "ref_to_scan_target": self.ref_to_scan_target,
            "counts": {
                "scan_points": self.n_scan_points,
                "scan_faces": self.n_scan_faces,
                "ref_faces": self.n_ref_faces,
                "ref_faces_facing": self.n_ref_faces_facing,
                "ref_samples": self.n_ref_samples,
                "ref_samples_outside_footprint": self.n_samples_outside_footprint,
                "ref_samples_occluded": self.n_samples_occluded,
            },
            "areas_mm2": {
                "ref": self.ref_area_mm2,
                "ref_facing": self.facing_area_mm2,
                "footprint": self.footprint_area_mm2,
                "ref_compared": self.n_ref_samples / self.density_per_mm2,
            },
            "units": "mm",
        }
        if self.scan_signed is not None and len(self.scan_signed):
            s = self.scan_signed
            out["signed"] = {
                "mean": float(s.mean()),
                "min": float(s.min()),
                "max": float(s.max()),
                "std": float(s.std()),
            }
        if self.alignment is not None:
            a = self.alignment
            out["alignment"] = {
                "method": "icp",
                "start": a.start,
                "transform": a.transform.tolist(),
                "rms": a.rms,
                "iterations": a.iterations,
                "converged": a.converged,
            }
        return out


def compare_scan(
    scan_points: ArrayLike,
    reference: Mesh,
    scan_faces: ArrayLike | None = None,
    *,
    mode: Literal["exact", "points"] = "exact",
    crop: Literal["auto", "none"] = "auto",
    approach: ArrayLike = DEFAULT_APPROACH,
    density: float = DEFAULT_DENSITY,
    seed: int = 0,
    align: Literal["none", "icp"] = "none",
    init_transform: ArrayLike | None = None,
    signed: bool = False,
    facing_min_cos: float = 0.0,
    percentiles: Sequence[float] = PERCENTILES,
    backend: Backend = "auto",
    ref_index: MeshIndex | None = None,
) -> ChamferReport:
    """Compare a scan with its reference surface (see the module docstring for the method).

    ``scan_points`` ``(N, 3)`` mm in the scan's frame; ``scan_faces`` ``(F, 3)`` when the scan
    is a mesh (its points are then the vertices, and reference samples are measured to its
    surface). ``approach`` is the probe's direction of travel in the scan's frame. With
    ``align="icp"`` the scan is first moved onto the reference (from ``init_transform`` or a
    principal-axes guess); without it, ``init_transform`` (if given) is applied as is.
    ``signed=True`` also computes signed deviations per scan point. Raises
    :class:`NoOverlapError` when nothing of the reference is left to compare with."""
    p = np.asarray(scan_points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3 or len(p) == 0:
        raise CompareInputError(f"scan points must be a non-empty (N, 3) array, got {p.shape}")
    if not np.isfinite(p).all():
        raise CompareInputError("scan points contain NaN or infinite values")
    sf = None
    if scan_faces is not None:
        sf = np.asarray(scan_faces, dtype=np.int64).reshape(-1, 3)
        if len(sf) == 0:
            sf = None
    if mode not in ("exact", "points"):
        raise CompareInputError(f"mode must be 'exact' or 'points', got {mode!r}")
    if crop not in ("auto", "none"):
        raise CompareInputError(f"crop must be 'auto' or 'none', got {crop!r}")
    if not density > 0 or not math.isfinite(density):
        raise CompareInputError(f"sampling density must be positive, got {density}")
    a = _unit(approach)
    clock = time.perf_counter
    timings: dict[str, float] = {}
    t_start = clock()
    mark = [t_start]

    def lap(name: str) -> None:
        now = clock()
        timings[name] = now - mark[0]
        mark[0] = now

    need_scan_tree = mode == "points" or sf is None
    pool = ThreadPoolExecutor(max_workers=1)
    try:
        tree_job: Future[cKDTree] | None = None
        order = morton_order(p)
        ps = np.ascontiguousarray(p[order])  # scan points in Morton order (faster queries)
        if need_scan_tree and align == "none" and init_transform is None:
            # scipy builds KD-trees without the GIL: overlap it with the mesh index build
            tree_job = pool.submit(cKDTree, ps, balanced_tree=False, compact_nodes=False)
        index = ref_index if ref_index is not None else MeshIndex(reference, backend)
        ref = index.mesh
        lap("index_s")

        alignment = None
        if align == "icp":
            alignment = icp(ps, index, init_transform, seed=seed)
            t = alignment.transform
        elif init_transform is not None:
            t = np.asarray(init_transform, dtype=np.float64).reshape(4, 4)
            _check_rigid(t)
        else:
            t = np.eye(4)
        if not np.array_equal(t, np.eye(4)):
            ps = apply_transform(t, ps)
            a = t[:3, :3] @ a
        if need_scan_tree and tree_job is None:
            tree_job = pool.submit(cKDTree, ps, balanced_tree=False, compact_nodes=False)
        lap("align_s")

        samples, crop_info = _crop_samples(ref, index, ps, a, crop, density, seed, facing_min_cos)
        lap("crop_s")

        need_exact = mode == "exact" or signed
        closest = index.closest(ps, presorted=True) if need_exact else None
        lap("scan_to_ref_s")
        if mode == "exact":
            assert closest is not None
            d_scan = closest.distance
            if sf is not None:
                inv = np.empty_like(order)
                inv[order] = np.arange(len(order))
                scan_mesh = Mesh(ps, inv[sf])
                sub: Backend = "igl" if index.backend == "igl" else "numpy"
                d_ref = MeshIndex(scan_mesh, sub).closest(samples).distance
                target = "scan surface (exact)"
            else:
                assert tree_job is not None
                d_ref, _ = tree_job.result().query(samples, workers=-1)
                target = "scan points"
        else:
            assert tree_job is not None
            d_scan, _ = cKDTree(samples, balanced_tree=False, compact_nodes=False).query(
                ps, workers=-1
            )
            d_ref, _ = tree_job.result().query(samples, workers=-1)
            target = "scan points"
        lap("ref_to_scan_s")
    finally:
        pool.shutdown(wait=True)
    d_scan = np.asarray(d_scan, dtype=np.float64)
    d_ref = np.asarray(d_ref, dtype=np.float64)
    sgn = signed_distances(ref, ps, closest) if signed and closest is not None else None
    lap("signed_s")
    timings["total_s"] = clock() - t_start

    s2r = SideStats.of(d_scan, percentiles)
    r2s = SideStats.of(d_ref, percentiles)
    return ChamferReport(
        mode=mode,
        crop=crop,
        scan_to_ref=s2r,
        ref_to_scan=r2s,
        chamfer=s2r.mean + r2s.mean,
        rms=s2r.rms,
        hausdorff=max(s2r.max, r2s.max),
        density_per_mm2=float(density),
        seed=int(seed),
        approach=(float(a[0]), float(a[1]), float(a[2])),
        backend=index.backend,
        ref_to_scan_target=target,
        n_scan_points=len(ps),
        n_scan_faces=0 if sf is None else len(sf),
        n_ref_faces=len(ref.faces),
        n_ref_faces_facing=crop_info["facing"],
        n_ref_samples=len(samples),
        ref_area_mm2=ref.area,
        facing_area_mm2=crop_info["facing_area"],
        footprint_area_mm2=crop_info["footprint_area"],
        n_samples_outside_footprint=crop_info["outside"],
        n_samples_occluded=crop_info["occluded"],
        alignment=alignment,
        scan_points=_unsort(ps, order),
        scan_distances=_unsort(d_scan, order),
        scan_signed=None if sgn is None else _unsort(sgn, order),
        ref_samples=samples,
        ref_distances=d_ref,
        timings=timings,
    )


def _crop_samples(
    ref: Mesh,
    index: MeshIndex,
    scan: F64,
    approach: F64,
    crop: str,
    density: float,
    seed: int,
    facing_min_cos: float,
) -> tuple[F64, dict[str, Any]]:
    """The reference samples the scan is compared against, and counts for the report."""
    info: dict[str, Any] = {"outside": 0, "occluded": 0, "footprint_area": None}
    if crop == "none":
        lo_r, hi_r = ref.bounds
        lo_s, hi_s = scan.min(axis=0), scan.max(axis=0)
        margin = 0.05 * float(np.linalg.norm(hi_r - lo_r))
        if ((lo_s > hi_r + margin) | (hi_s < lo_r - margin)).any():
            raise NoOverlapError(
                "the scan does not overlap the reference: their bounding boxes are apart "
                "(check the frames or use --align icp)"
            )
        samples, _ = sample_surface(ref, density, seed)
        info.update(facing=len(ref.faces), facing_area=ref.area)
        return samples, info
    fmask = facing_mask(ref, approach, facing_min_cos)
    fp = footprint(scan, approach)
    info.update(
        facing=int(fmask.sum()),
        facing_area=float(ref.face_areas[fmask].sum()),
        footprint_area=fp.area_mm2,
    )
    # skip faces wholly outside the footprint's bounding box before sampling: this changes
    # nothing inside the footprint, where samples are kept
    cand = np.flatnonzero(fmask)
    fc = ref.faces[cand]
    lo, hi = fp.hull.min(axis=0), fp.hull.max(axis=0)
    for axis, e in enumerate((fp.e1, fp.e2)):
        t = (ref.vertices @ e)[fc]
        keep = (t.max(axis=1) >= lo[axis]) & (t.min(axis=1) <= hi[axis])
        cand, fc = cand[keep], fc[keep]
    near = np.zeros(len(ref.faces), dtype=bool)
    near[cand] = True
    samples, _ = sample_surface(ref, density, seed, near)
    inside = fp.contains(samples)
    info["outside"] = int((~inside).sum())
    samples = samples[inside]
    if len(samples):
        u = -approach
        scale = float(np.linalg.norm(ref.bounds[1] - ref.bounds[0]))
        occluded = index.hits(samples + u * (1e-7 * scale), u)
        info["occluded"] = int(occluded.sum())
        samples = samples[~occluded]
    if len(samples) == 0:
        raise NoOverlapError(
            "the scan does not overlap the reference: no reference surface facing the "
            f"approach direction {np.round(approach, 6).tolist()} lies inside the scan's "
            "footprint (check the frames, --approach, or use --align icp)"
        )
    return samples, info


def _unsort(values: F64, order: I64) -> F64:
    out = np.empty_like(values)
    out[order] = values
    return out


def point_set_chamfer(a: ArrayLike, b: ArrayLike) -> tuple[float, float]:
    """The two one-sided mean nearest-neighbour distances between point sets ``a`` and ``b``
    (``(mean a->b, mean b->a)``, mm); their sum is eq. 12 of the paper."""
    pa = np.asarray(a, dtype=np.float64).reshape(-1, 3)
    pb = np.asarray(b, dtype=np.float64).reshape(-1, 3)
    dab, _ = cKDTree(pb).query(pa, workers=-1)
    dba, _ = cKDTree(pa).query(pb, workers=-1)
    return float(np.mean(dab)), float(np.mean(dba))


def section_polylines(mesh: Mesh, origin: ArrayLike, normal: ArrayLike) -> F64:
    """The cut of the mesh by a plane: ``(S, 2, 3)`` line segments (for cross-section plots)."""
    n = _unit(normal)
    o = np.asarray(origin, dtype=np.float64).reshape(3)
    tri = mesh.triangles
    s = (tri - o) @ n  # signed heights of the corners
    segs = []
    for i, j in ((0, 1), (1, 2), (2, 0)):
        si, sj = s[:, i], s[:, j]
        cross = (si * sj < 0) | ((si == 0) & (sj != 0))
        with np.errstate(divide="ignore", invalid="ignore"):
            lam = si / (si - sj)
            pts = tri[:, i] + lam[:, None] * (tri[:, j] - tri[:, i])
        segs.append(np.where(cross[:, None], pts, np.nan))
    p = np.stack(segs, axis=1)  # (F, 3, 3): up to two crossing points per face
    ok = np.isfinite(p).all(axis=2)
    two = ok.sum(axis=1) >= 2
    out = []
    for f in np.flatnonzero(two):
        q = p[f][ok[f]][:2]
        out.append(q)
    return np.array(out).reshape(-1, 2, 3)
