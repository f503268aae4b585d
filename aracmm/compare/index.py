"""Exact closest points and rays against a triangle mesh: :class:`MeshIndex` and its backends.

``MeshIndex(mesh, backend)`` prepares a reference mesh once for many queries:
:meth:`MeshIndex.closest` (exact nearest surface points, distances in mm) and
:meth:`MeshIndex.hits` (does a ray hit the mesh). The ``"igl"`` backend is libigl's AABB tree;
``"numpy"`` is exact too, without a BVH: KD-trees over bounding spheres of the triangles, grouped
by size, with a bound that cannot miss the nearest triangle. :func:`signed_distances` gives the
distances a sign from the closest feature's pseudonormal.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial import cKDTree

from aracmm.compare.options import Backend, CompareInputError
from aracmm.geometry import closest_points_on_triangles, morton_order, plane_basis
from aracmm.shapes import Mesh, face_normals, weld

F64 = NDArray[np.float64]
I64 = NDArray[np.int64]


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
        v, f = mesh.vertices, mesh.faces
        # faces in Morton order of their centroids: better locality for either backend (the
        # sum of the corners orders them as the centroids do, and is cheaper than a mean)
        self._perm = morton_order(v[f[:, 0]] + v[f[:, 1]] + v[f[:, 2]])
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
            e1, e2 = plane_basis(u)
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
