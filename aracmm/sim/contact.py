"""Exact first contact of a moving ball with triangles and planes (continuous collision).

Pure math for the simulator: the probe's tip ball (radius r, mm) moves through a polyline of
centre positions (one per step event of the stepped motion); :meth:`ContactWorld.first_contact`
returns the first place where the ball touches a triangle or a plane of the world, exactly:
for each piece ``c(t) = a + t d``, ``t`` in [0, 1], the earliest ``t`` at which the distance from
``c(t)`` to a triangle equals r, solved in closed form against the triangle's face (a plane
offset by r), its three edges (cylinders of radius r) and its three vertices (spheres of radius
r). A ball that already touches at the start is reported with ``piece = 0, t = 0``.

Candidates are pruned with axis-aligned boxes (the path's box, then each piece's box against each
triangle's box, both grown by r), which is exact: a triangle outside a piece's grown box cannot
be touched during that piece. Closest points on triangles and the Z-order of the stored
triangles come from :mod:`aracmm.geometry` (shared with the mesh comparison).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from aracmm.geometry import closest_point_on_triangle, closest_points, morton_order

F64 = NDArray[np.float64]

#: Pieces examined per vectorised batch (bounds memory for long paths).
_BATCH_PIECES = 256

#: Triangles per block of the broad phase (blocks of spatially sorted triangles, each with its
#: box: a path's box is tested against the blocks first, then against their triangles).
_BLOCK = 128


@dataclass(frozen=True)
class Contact:
    """The first touch along a path.

    ``piece``: index i of the piece from ``centers[i]`` to ``centers[i + 1]`` during which the
    ball first touches; ``t``: fraction of that piece; ``center``: the ball centre at the touch;
    ``point``: the touched point of the surface; ``normal``: unit surface normal there, pointing
    from the surface towards the ball centre; ``source``: index of the triangle (>= 0) or
    ``-1 - k`` for plane k.
    """

    piece: int
    t: float
    center: F64
    point: F64
    normal: F64
    source: int

    @property
    def already_touching(self) -> bool:
        return self.piece == 0 and self.t == 0.0


class ContactWorld:
    """Triangles ``(M, 3, 3)`` (mm, world frame) and planes given as (point, unit normal); a
    plane is solid on the side opposite its normal (e.g. the table top, normal +z)."""

    def __init__(
        self,
        triangles: ArrayLike,
        planes: Sequence[tuple[ArrayLike, ArrayLike]] | None = None,
    ) -> None:
        tri = np.asarray(triangles, dtype=float).reshape(-1, 3, 3)
        if not np.all(np.isfinite(tri)):
            raise ValueError("triangles contain NaN or infinite values")
        e1 = tri[:, 1] - tri[:, 0]
        e2 = tri[:, 2] - tri[:, 0]
        n = np.cross(e1, e2)
        area2 = np.linalg.norm(n, axis=1)
        keep = area2 > 1e-12  # drop degenerate triangles: their edges are other triangles' too
        index = np.nonzero(keep)[0]
        if index.size:
            index = index[morton_order(tri[index].mean(axis=1), bits=10, per_axis=True)]
        self.triangles = tri[index]
        self.index = index  # the caller's triangle index of each stored triangle
        self.normals = n[index] / area2[index, None]
        self.lo = self.triangles.min(axis=1)
        self.hi = self.triangles.max(axis=1)
        starts = np.arange(0, len(index), _BLOCK)
        self.block_lo = (
            np.minimum.reduceat(self.lo, starts, axis=0) if index.size else np.zeros((0, 3))
        )
        self.block_hi = (
            np.maximum.reduceat(self.hi, starts, axis=0) if index.size else np.zeros((0, 3))
        )
        self.planes = [
            (np.asarray(p, dtype=float), np.asarray(nn, dtype=float) / np.linalg.norm(nn))
            for p, nn in (planes or [])
        ]

    def first_contact(self, centers: ArrayLike, radius: float) -> Contact | None:
        """The first touch of a ball of ``radius`` moving through ``(K, 3)`` centres, or None."""
        c = np.asarray(centers, dtype=float).reshape(-1, 3)
        if c.shape[0] == 1:
            c = np.vstack([c, c])
        best: Contact | None = None
        best_key = np.inf
        for k, (p, nn) in enumerate(self.planes):
            hit = _plane_first(c, radius, p, nn)
            if hit is not None:
                i, t = hit
                if i + t < best_key:
                    ctr = c[i] + t * (c[i + 1] - c[i])
                    best_key = i + t
                    best = Contact(i, t, ctr, ctr - radius * nn, nn.copy(), -1 - k)
        if len(self.triangles):
            # only pieces that can still beat the best plane contact
            last = len(c) - 1 if best is None else min(len(c) - 1, best.piece + 1)
            hit_t = self._triangles_first(c[: last + 1], radius)
            if hit_t is not None and hit_t[0] + hit_t[1] < best_key:
                best = self._contact_at(c, radius, *hit_t)
        return best

    def touches(self, center: ArrayLike, radius: float) -> bool:
        """Whether a ball of ``radius`` at ``center`` ``(3,)`` touches the world: the same
        answer as ``first_contact(center[None], radius) is not None``, bit for bit (a path of
        one point reduces that query to the planes' heights and the closest points of the
        candidate triangles), without the sweep's face, edge and vertex roots."""
        c = np.asarray(center, dtype=float).reshape(1, 3)
        c2 = np.vstack([c, c])  # as first_contact pads a one-point path
        for p, nn in self.planes:
            if ((c2 - p) @ nn - radius <= 0.0).any():
                return True
        if not len(self.triangles):
            return False
        cand = self.candidates(c2.min(axis=0) - radius, c2.max(axis=0) + radius)
        if cand.size == 0:
            return False
        a = c2[np.zeros(cand.size, dtype=np.intp)]
        q = closest_points(a, self.triangles[cand])
        return bool((np.sum((a - q) ** 2, axis=1) <= radius * radius).any())

    def touches_many(self, centers: ArrayLike, radius: float) -> NDArray[np.bool_]:
        """:meth:`touches` for each of ``(K, 3)`` centres, the same answers: the planes centre
        by centre with the same expression; one broad-phase query for all of them, then each
        centre's own candidates (the same set as :meth:`candidates` of its box) and one batch
        of closest points over every (centre, candidate) pair."""
        c = np.asarray(centers, dtype=float).reshape(-1, 3)
        out = np.zeros(len(c), dtype=bool)
        for i in range(len(c)):
            c2 = np.vstack([c[i : i + 1], c[i : i + 1]])
            out[i] = any(((c2 - p) @ nn - radius <= 0.0).any() for p, nn in self.planes)
        todo = np.flatnonzero(~out)
        if not len(self.triangles) or not todo.size:
            return out
        ct = c[todo]
        lo_c, hi_c = ct - radius, ct + radius
        cand = self.candidates(lo_c.min(axis=0), hi_c.max(axis=0))
        if cand.size == 0:
            return out
        own = np.all(
            (self.hi[cand][None] >= lo_c[:, None]) & (self.lo[cand][None] <= hi_c[:, None]),
            axis=2,
        )  # (centres, candidates): each centre's candidates, in stored order
        ci, ti = np.nonzero(own)
        if ci.size == 0:
            return out
        a = ct[ci]
        q = closest_points(a, self.triangles[cand[ti]])
        hit = np.sum((a - q) ** 2, axis=1) <= radius * radius
        out[todo[np.unique(ci[hit])]] = True
        return out

    def candidates(self, lo: F64, hi: F64) -> NDArray[np.intp]:
        """Indices of the stored triangles whose boxes meet the box ``[lo, hi]`` (exact)."""
        blocks = np.all((self.block_hi >= lo) & (self.block_lo <= hi), axis=1)
        if not blocks.any():
            return np.zeros(0, dtype=np.intp)
        near = np.nonzero(np.repeat(blocks, _BLOCK)[: len(self.lo)])[0]
        return near[np.all((self.hi[near] >= lo) & (self.lo[near] <= hi), axis=1)]

    def _triangles_first(self, c: F64, r: float) -> tuple[int, float, int] | None:
        lo_path = c.min(axis=0) - r
        hi_path = c.max(axis=0) + r
        cand = self.candidates(lo_path, hi_path)
        if cand.size == 0:
            return None
        lo_t, hi_t = self.lo[cand], self.hi[cand]
        n_pieces = len(c) - 1
        for s in range(0, n_pieces, _BATCH_PIECES):
            e = min(n_pieces, s + _BATCH_PIECES)
            a, b = c[s:e], c[s + 1 : e + 1]
            plo = np.minimum(a, b) - r
            phi = np.maximum(a, b) + r
            overlap = np.all(
                (hi_t[None] >= plo[:, None]) & (lo_t[None] <= phi[:, None]), axis=2
            )  # (pieces, candidates)
            pi, ti = np.nonzero(overlap)
            if pi.size == 0:
                continue
            # a piece that stays farther than r from a triangle's plane, on one side, cannot
            # touch it (the plane distance bounds the distance to the triangle from below; a
            # margin of 1e-9 keeps every pair the sweep could find, whatever its rounding)
            n_t = self.normals[cand[ti]]
            p_t = self.triangles[cand[ti], 0]
            h0 = np.einsum("ij,ij->i", a[pi] - p_t, n_t)
            h1 = np.einsum("ij,ij->i", b[pi] - p_t, n_t)
            m = r * (1.0 + 1e-9) + 1e-9
            near = ~(((h0 > m) & (h1 > m)) | ((h0 < -m) & (h1 < -m)))
            pi, ti = pi[near], ti[near]
            if pi.size == 0:
                continue
            tri = self.triangles[cand[ti]]
            t = _sweep_sphere_triangles(a[pi], b[pi] - a[pi], r, tri, self.normals[cand[ti]])
            ok = np.isfinite(t)
            if ok.any():
                key = np.where(ok, pi + t, np.inf)
                j = int(np.argmin(key))
                return s + int(pi[j]), float(t[j]), int(cand[ti[j]])
        return None

    def _contact_at(self, c: F64, r: float, piece: int, t: float, tri_i: int) -> Contact:
        ctr = c[piece] + t * (c[piece + 1] - c[piece])
        q = closest_point_on_triangle(ctr, self.triangles[tri_i])
        d = ctr - q
        dist = float(np.linalg.norm(d))
        normal = d / dist if dist > 1e-12 else self.normals[tri_i].copy()
        return Contact(piece, t, ctr, q, normal, int(self.index[tri_i]))


def _plane_first(c: F64, r: float, p: F64, n: F64) -> tuple[int, float] | None:
    """First (piece, t) where the ball reaches the plane's solid side (signed height <= r)."""
    h = (c - p) @ n - r
    inside = np.nonzero(h <= 0.0)[0]
    if inside.size == 0:
        return None
    k = int(inside[0])
    if k == 0:
        return 0, 0.0
    h0, h1 = h[k - 1], h[k]
    return k - 1, float(h0 / (h0 - h1))


def _earliest_root(a: F64, b: F64, cc: F64) -> F64:
    """Smallest root in [0, 1] of ``a t^2 + 2 b t + cc = 0`` where the value decreases through
    zero (entering), or 0 where ``cc <= 0`` (already inside); inf where none."""
    out = np.full(a.shape, np.inf)
    inside = cc <= 0.0
    out[inside] = 0.0
    disc = b * b - a * cc
    ok = (~inside) & (a > 1e-300) & (disc >= 0.0)
    t = np.full(a.shape, np.inf)
    t[ok] = (-b[ok] - np.sqrt(disc[ok])) / a[ok]
    good = ok & (t >= 0.0) & (t <= 1.0)
    out[good] = t[good]
    return out


def _sweep_sphere_triangles(a: F64, d: F64, r: float, tri: F64, n: F64) -> F64:
    """Earliest ``t`` in [0, 1] at which a ball ``a + t d`` of radius r touches each triangle
    (rows pair up), or inf."""
    p0, p1, p2 = tri[:, 0], tri[:, 1], tri[:, 2]
    best = np.full(len(a), np.inf)

    # already touching at t = 0?
    q0 = closest_points(a, tri)
    touching = np.sum((a - q0) ** 2, axis=1) <= r * r
    best[touching] = 0.0

    # the face: the centre crosses the plane offset by r, with the foot inside the triangle
    s0 = np.sum((a - p0) * n, axis=1)
    sd = np.sum(d * n, axis=1)
    for side in (1.0, -1.0):
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (side * r - s0) / sd
        ok = (np.abs(sd) > 1e-300) & (t >= 0.0) & (t <= 1.0) & (side * s0 >= r)
        if ok.any():
            tt = np.where(ok, t, 0.0)  # where the plane is never reached t is inf or NaN
            foot = a + tt[:, None] * d - (side * r) * n
            ok &= _inside_triangle(foot, p0, p1, p2, n)
            best = np.where(ok & (t < best), t, best)

    # the edges: infinite cylinders of radius r, foot parameter within the edge
    for q, e in ((p0, p1 - p0), (p1, p2 - p1), (p2, p0 - p2)):
        ee = np.sum(e * e, axis=1)
        m = a - q
        md = np.sum(m * e, axis=1)
        nd = np.sum(d * e, axis=1)
        aq = ee * np.sum(d * d, axis=1) - nd * nd
        bq = ee * np.sum(m * d, axis=1) - md * nd
        cq = ee * (np.sum(m * m, axis=1) - r * r) - md * md
        t = _earliest_root(aq, bq, np.where(cq <= 0.0, np.inf, cq))
        foot = (md + np.where(np.isfinite(t), t, 0.0) * nd) / np.where(ee > 0, ee, 1.0)
        ok = np.isfinite(t) & (foot >= 0.0) & (foot <= 1.0)
        best = np.where(ok & (t < best), t, best)

    # the vertices: spheres of radius r
    dd = np.sum(d * d, axis=1)
    for v in (p0, p1, p2):
        m = a - v
        cq = np.sum(m * m, axis=1) - r * r
        t = _earliest_root(dd, np.sum(m * d, axis=1), np.where(cq <= 0.0, np.inf, cq))
        best = np.where(t < best, t, best)
    return best


def _inside_triangle(x: F64, p0: F64, p1: F64, p2: F64, n: F64) -> NDArray[np.bool_]:
    """Whether points x (in each triangle's plane) lie inside it, edges included."""
    tol = -1e-12
    c0 = np.sum(np.cross(p1 - p0, x - p0) * n, axis=1)
    c1 = np.sum(np.cross(p2 - p1, x - p1) * n, axis=1)
    c2 = np.sum(np.cross(p0 - p2, x - p2) * n, axis=1)
    scale = np.sum(np.cross(p1 - p0, p2 - p0) * n, axis=1)
    return (c0 >= tol * scale) & (c1 >= tol * scale) & (c2 >= tol * scale)


#: The old private name of :func:`aracmm.geometry.closest_points`, kept while callers move to it.
_closest_points = closest_points

__all__ = ["Contact", "ContactWorld", "closest_point_on_triangle", "closest_points"]
