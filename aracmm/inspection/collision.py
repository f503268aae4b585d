"""The probe's collision geometry against a part's mesh: exact distances, poses and sweeps.

Pure, vectorised numpy; lengths in mm; every pose and mesh in one frame (the part's or the
arm's base frame: the caller's, as long as both agree).

The probe is three convex parts (:class:`ProbeBody`), each a *capsule* (the points within a
radius of a segment; a ball is a capsule whose segment is a point), in the tool frame, whose
origin is the ball centre and whose z axis points out of the probe along the approach:

- ``ball``: the tip ball, radius ``tip_diameter_mm / 2``, at the origin;
- ``stylus``: the shaft, from the ball centre back along ``-z`` for ``stylus_length_mm``,
  radius ``stylus_diameter_mm / 2`` (its part inside the ball is the ball's);
- ``body``: the probe body, from the stylus end back to the flange (``length_mm`` from the
  ball centre), radius ``body_diameter_mm / 2``. A capsule contains the real cylinder (its
  rounded ends stand out by one radius): conservative for planning.

The *clearance* of a part is the distance from its segment to the mesh minus its radius (mm):
the gap between the part's surface and the nearest triangle; zero or less when they touch or
overlap (then it is not a penetration depth, only a sign).

Distances are exact: a segment's distance to a triangle is the smallest of its endpoints'
distances to the triangle, its distances to the three edges, and zero where it crosses the face
(:func:`segment_triangle_distance`). Triangles are stored in Z-order (Morton) in blocks with a
box each (:class:`MeshIndex`); a query keeps the blocks and then the triangles whose box is
within its current bound of the segment's box, which is exact (a triangle outside the grown
box cannot be nearer). For an unbounded query the bound is first the exact distance to the
triangles of the nearest block.

A straight move of the ball centre at fixed orientation is **swept exactly**, not sampled: a
segment translated by ``d`` sweeps the parallelogram ``(a, b, b + d, a + d)`` and the capsule
the points within its radius of it, so the move's clearance is the distance from the mesh to
that parallelogram (two triangles, each against each mesh triangle by their edges, exact) minus
the radius (:func:`sweep_clearance`). Nothing between two samples can be missed, whatever the
margin.

The ball touching the part at the end of an approach is the measurement, not a collision:
every check takes ``ball`` (a bool, or one per pose or move) to leave the ball out, and
``margin`` either one number or one per part (a stylus stands only ``r_ball - r_stylus`` off a
surface the ball touches square on, 1 mm with the defaults).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import ArrayLike, NDArray

from aracmm.errors import PlanError
from aracmm.geometry import closest_points, closest_points_on_triangles, morton_order

if TYPE_CHECKING:
    from aracmm.config import Probe

F64 = NDArray[np.float64]
I64 = NDArray[np.int64]

#: The parts of the probe, in the order of every ``(..., 3)`` result.
PARTS = ("ball", "stylus", "body")

#: Triangles per block of the broad phase.
_BLOCK = 64
#: Segments per query chunk and (segment, triangle) pairs per narrow-phase batch (memory).
_CHUNK = 1024
_PAIRS = 1 << 17

__all__ = [
    "PARTS",
    "Capsule",
    "Collision",
    "MeshIndex",
    "ProbeBody",
    "brute_force_distances",
    "clearance",
    "first_collision",
    "first_collision_sweep",
    "probe_sphere_clearance",
    "segment_segment_closest",
    "segment_triangle_distance",
    "sweep_clearance",
]


# --------------------------------------------------------------------------------------------
# The probe


@dataclass(frozen=True)
class Capsule:
    """The points within ``radius`` (mm) of the segment ``a`` - ``b`` (``(3,)`` each, mm)."""

    name: str
    a: F64
    b: F64
    radius: float


@dataclass(frozen=True)
class ProbeBody:
    """The ball, the stylus and the body as capsules in the tool frame (module docstring)."""

    ball: Capsule
    stylus: Capsule
    body: Capsule

    @classmethod
    def from_probe(cls, probe: Probe) -> ProbeBody:
        """From a :class:`aracmm.config.Probe` (its nominal geometry; ``offset_mm`` and a
        qualification move the ball centre, not the shape behind it)."""
        o = np.zeros(3)
        s_end = np.array([0.0, 0.0, -float(probe.stylus_length_mm)])
        flange = np.array([0.0, 0.0, -float(probe.length_mm)])
        return cls(
            Capsule("ball", o, o.copy(), float(probe.tip_diameter_mm) / 2.0),
            Capsule("stylus", o.copy(), s_end, float(probe.stylus_diameter_mm) / 2.0),
            Capsule("body", s_end.copy(), flange, float(probe.body_diameter_mm) / 2.0),
        )

    @property
    def parts(self) -> tuple[Capsule, Capsule, Capsule]:
        return (self.ball, self.stylus, self.body)

    @property
    def radii(self) -> F64:
        """``(3,)`` radii (mm) in :data:`PARTS` order."""
        return np.array([c.radius for c in self.parts])

    def segments_at(self, tool_poses: ArrayLike) -> tuple[F64, F64]:
        """The parts' segment ends ``(a, b)``, each ``(N, 3, 3)`` (pose, part, xyz; mm), for
        ``(N, 4, 4)`` (or one ``(4, 4)``) tool poses in the mesh's frame."""
        t = _poses(tool_poses)
        ends_a = np.stack([c.a for c in self.parts])  # (3, 3) tool frame
        ends_b = np.stack([c.b for c in self.parts])
        rot, pos = t[:, :3, :3], t[:, :3, 3]
        a = np.einsum("nij,pj->npi", rot, ends_a) + pos[:, None]
        b = np.einsum("nij,pj->npi", rot, ends_b) + pos[:, None]
        return a, b

    def capsules_at(self, tool_pose: ArrayLike) -> tuple[Capsule, Capsule, Capsule]:
        """The three capsules at one ``(4, 4)`` tool pose, in the mesh's frame."""
        a, b = self.segments_at(np.asarray(tool_pose, dtype=float).reshape(4, 4))
        c = self.parts
        return (
            Capsule(c[0].name, a[0, 0], b[0, 0], c[0].radius),
            Capsule(c[1].name, a[0, 1], b[0, 1], c[1].radius),
            Capsule(c[2].name, a[0, 2], b[0, 2], c[2].radius),
        )


@dataclass(frozen=True)
class Collision:
    """Where a part comes within the margin of the mesh.

    ``index``: the pose (or move) index; ``part``: ``"ball"``, ``"stylus"`` or ``"body"``;
    ``clearance_mm``: the part's clearance there; ``point``: the nearest point of the mesh
    (mm, the mesh's frame); ``body_point``: the nearest point of the part's axis (for a move,
    of the surface its axis sweeps); ``triangle``: the caller's index of that triangle; ``t``:
    for a move, the fraction along it at which the part comes nearest (not necessarily the
    first touch), None for a pose."""

    index: int
    part: str
    clearance_mm: float
    point: F64
    body_point: F64
    triangle: int
    t: float | None = None


# --------------------------------------------------------------------------------------------
# Exact narrow phase


def segment_segment_closest(p1: F64, q1: F64, p2: F64, q2: F64) -> tuple[F64, F64]:
    """Parameters ``(s, t)`` in [0, 1] of the closest points ``p1 + s (q1 - p1)`` and
    ``p2 + t (q2 - p2)`` of segment pairs (rows of ``(K, 3)`` arrays; Ericson, Real-Time
    Collision Detection 5.1.9, vectorised; a zero-length segment is a point)."""
    d1 = q1 - p1
    d2 = q2 - p2
    r = p1 - p2
    a = np.einsum("ij,ij->i", d1, d1)
    e = np.einsum("ij,ij->i", d2, d2)
    f = np.einsum("ij,ij->i", d2, r)
    c = np.einsum("ij,ij->i", d1, r)
    b = np.einsum("ij,ij->i", d1, d2)
    tiny = 1e-24
    pa = a > tiny
    pe = e > tiny
    a_ = np.where(pa, a, 1.0)
    e_ = np.where(pe, e, 1.0)
    denom = a * e - b * b
    general = pa & pe
    ok = general & (denom > 1e-12 * np.maximum(a * e, tiny))
    s = np.where(ok, np.clip((b * f - c * e) / np.where(ok, denom, 1.0), 0.0, 1.0), 0.0)
    t = (b * s + f) / e_
    lo = general & (t < 0.0)
    hi = general & (t > 1.0)
    s = np.where(lo, np.clip(-c / a_, 0.0, 1.0), s)
    s = np.where(hi, np.clip((b - c) / a_, 0.0, 1.0), s)
    t = np.clip(t, 0.0, 1.0)
    # one or both segments degenerate
    only1 = pa & ~pe  # the second is a point
    s = np.where(only1, np.clip(-c / a_, 0.0, 1.0), s)
    t = np.where(only1, 0.0, t)
    only2 = ~pa & pe  # the first is a point
    s = np.where(only2, 0.0, s)
    t = np.where(only2, np.clip(f / e_, 0.0, 1.0), t)
    both = ~pa & ~pe
    s = np.where(both, 0.0, s)
    t = np.where(both, 0.0, t)
    return s, t


def segment_triangle_distance(p: ArrayLike, q: ArrayLike, tri: ArrayLike) -> tuple[F64, F64, F64]:
    """Exact distance (mm) from segments ``p`` - ``q`` (``(K, 3)``) to triangles ``(K, 3, 3)``,
    rows paired, with the closest points on the segment and on the triangle (``(K, 3)`` each).

    The smallest of: each endpoint to the triangle, the segment to each edge, and zero where the
    segment crosses the face (one of these realises the distance of a segment and a triangle).
    Degenerate triangles (zero area) and segments (a point) are allowed."""
    p = np.asarray(p, dtype=np.float64).reshape(-1, 3)
    q = np.asarray(q, dtype=np.float64).reshape(-1, 3)
    t3 = np.asarray(tri, dtype=np.float64).reshape(-1, 3, 3)
    v0, v1, v2 = t3[:, 0], t3[:, 1], t3[:, 2]
    cp, _ = closest_points_on_triangles(p, v0, v1, v2)
    cq, _ = closest_points_on_triangles(q, v0, v1, v2)
    best = np.einsum("ij,ij->i", p - cp, p - cp)
    on_s, on_t = p.copy(), cp
    dq = np.einsum("ij,ij->i", q - cq, q - cq)
    better = dq < best
    best = np.where(better, dq, best)
    on_s = np.where(better[:, None], q, on_s)
    on_t = np.where(better[:, None], cq, on_t)
    d = q - p
    for e0, e1 in ((v0, v1), (v1, v2), (v2, v0)):
        s, t = segment_segment_closest(p, q, e0, e1)
        x = p + s[:, None] * d
        y = e0 + t[:, None] * (e1 - e0)
        dd = np.einsum("ij,ij->i", x - y, x - y)
        better = dd < best
        best = np.where(better, dd, best)
        on_s = np.where(better[:, None], x, on_s)
        on_t = np.where(better[:, None], y, on_t)
    # the segment crossing the face
    n = np.cross(v1 - v0, v2 - v0)
    nn = np.einsum("ij,ij->i", n, n)
    valid = nn > 1e-24
    s0 = np.einsum("ij,ij->i", p - v0, n)
    s1 = np.einsum("ij,ij->i", q - v0, n)
    cross = valid & (s0 * s1 <= 0.0) & (s0 != s1)
    if cross.any():
        i = np.flatnonzero(cross)
        lam = s0[i] / (s0[i] - s1[i])
        x = p[i] + lam[:, None] * d[i]
        inside = _inside(x, v0[i], v1[i], v2[i], n[i])
        j = i[inside]
        best[j] = 0.0
        on_s[j] = x[inside]
        on_t[j] = x[inside]
    return np.sqrt(best), on_s, on_t


def _inside(x: F64, p0: F64, p1: F64, p2: F64, n: F64) -> NDArray[np.bool_]:
    """Points x in each triangle's plane inside the triangle (edges included)."""
    scale = np.einsum("ij,ij->i", n, n)
    tol = -1e-12 * scale
    c0 = np.einsum("ij,ij->i", np.cross(p1 - p0, x - p0), n)
    c1 = np.einsum("ij,ij->i", np.cross(p2 - p1, x - p1), n)
    c2 = np.einsum("ij,ij->i", np.cross(p0 - p2, x - p2), n)
    return (c0 >= tol) & (c1 >= tol) & (c2 >= tol)


def _quad_triangle_distance(quad: F64, tri: F64) -> tuple[F64, F64, F64]:
    """Exact distance from parallelograms ``(K, 4, 3)`` (corners in order) to triangles
    ``(K, 3, 3)``, rows paired, with the closest points (on the quad, on the triangle).

    Two convex polygons that do not meet are nearest at a point of one's boundary: the quad's
    four edges against the triangle, the triangle's three edges against the quad's two halves."""
    halves = (quad[:, [0, 1, 2]], quad[:, [0, 2, 3]])
    best = np.full(len(quad), np.inf)
    on_q = np.zeros((len(quad), 3))
    on_t = np.zeros((len(quad), 3))
    for k in range(4):
        d, x, y = segment_triangle_distance(quad[:, k], quad[:, (k + 1) % 4], tri)
        better = d < best
        best = np.where(better, d, best)
        on_q = np.where(better[:, None], x, on_q)
        on_t = np.where(better[:, None], y, on_t)
    for k in range(3):
        for h in halves:
            d, y, x = segment_triangle_distance(tri[:, k], tri[:, (k + 1) % 3], h)
            better = d < best
            best = np.where(better, d, best)
            on_q = np.where(better[:, None], x, on_q)
            on_t = np.where(better[:, None], y, on_t)
    return best, on_q, on_t


# --------------------------------------------------------------------------------------------
# The broad phase


class MeshIndex:
    """Triangles ``(M, 3, 3)`` (mm) in Z-order, in blocks of 64 with a box each, for the
    queries below (build it once for many queries; every function also takes the raw array)."""

    def __init__(self, triangles: ArrayLike) -> None:
        tri = np.asarray(triangles, dtype=np.float64)
        if tri.ndim != 3 or tri.shape[1:] != (3, 3):
            raise PlanError(f"a mesh is (M, 3, 3) triangles, got shape {tri.shape}")
        if not np.all(np.isfinite(tri)):
            raise PlanError("the mesh has NaN or infinite coordinates")
        order = morton_order(tri.mean(axis=1), bits=10, per_axis=True) if len(tri) else None
        self.index: I64 = order if order is not None else np.zeros(0, dtype=np.int64)
        self.triangles: F64 = tri[self.index]
        self.lo: F64 = self.triangles.min(axis=1) if len(tri) else np.zeros((0, 3))
        self.hi: F64 = self.triangles.max(axis=1) if len(tri) else np.zeros((0, 3))
        #: a bounding sphere of each triangle (the centroid, the farthest corner): a second,
        #: tighter prune than the boxes for long or slanted shapes
        self.centre: F64 = self.triangles.mean(axis=1) if len(tri) else np.zeros((0, 3))
        self.radius: F64 = (
            np.linalg.norm(self.triangles - self.centre[:, None], axis=2).max(axis=1)
            if len(tri)
            else np.zeros(0)
        )
        starts = np.arange(0, len(tri), _BLOCK)
        if len(tri):
            self.block_lo: F64 = np.minimum.reduceat(self.lo, starts, axis=0)
            self.block_hi: F64 = np.maximum.reduceat(self.hi, starts, axis=0)
            #: a point of the mesh in each block (its middle triangle's centroid)
            self.block_rep: F64 = self.centre[np.minimum(starts + _BLOCK // 2, len(tri) - 1)]
        else:
            self.block_lo = np.zeros((0, 3))
            self.block_hi = np.zeros((0, 3))
            self.block_rep = np.zeros((0, 3))

    def __len__(self) -> int:
        return len(self.triangles)


def _as_index(mesh: MeshIndex | ArrayLike) -> MeshIndex:
    return mesh if isinstance(mesh, MeshIndex) else MeshIndex(mesh)


def _gap2(lo: F64, hi: F64, blo: F64, bhi: F64) -> F64:
    """Squared distance between boxes, broadcasting (a lower bound of any two points')."""
    g = np.maximum(np.maximum(blo - hi, lo - bhi), 0.0)
    return np.sum(g * g, axis=-1)


def _point_gap(shape: F64, x: F64) -> F64:
    """Distance from points ``x`` to segments ``(K, 2, 3)`` or quads ``(K, 4, 3)``, paired."""
    if shape.shape[1] == 2:
        d = shape[:, 1] - shape[:, 0]
        dd = np.einsum("ij,ij->i", d, d)
        lam = np.einsum("ij,ij->i", x - shape[:, 0], d) / np.where(dd > 0, dd, 1.0)
        q = shape[:, 0] + np.clip(lam, 0.0, 1.0)[:, None] * d
        return np.asarray(np.linalg.norm(x - q, axis=1))
    out = np.full(len(x), np.inf)
    for i, j, k in ((0, 1, 2), (0, 2, 3)):
        q, _ = closest_points_on_triangles(x, shape[:, i], shape[:, j], shape[:, k])
        out = np.minimum(out, np.linalg.norm(x - q, axis=1))
    return out


def probe_sphere_clearance(body: ProbeBody, tool_poses: ArrayLike, spheres: ArrayLike) -> F64:
    """``(N,)`` least clearance (mm) of the probe's parts from any of ``spheres`` ``(m, 4)``
    (centre, the sphere's own radius) at each of ``(N, 4, 4)`` tool poses: the gap between the
    nearest part's surface and the sphere's, exact for capsules (zero or less where they touch
    or overlap)."""
    a, b = body.segments_at(tool_poses)  # (N, 3, 3): pose, part, xyz
    sph = np.atleast_2d(np.asarray(spheres, dtype=float))
    n, m = a.shape[0], sph.shape[0]
    seg = np.broadcast_to(np.stack([a, b], axis=2)[:, :, None], (n, 3, m, 2, 3))
    x = np.broadcast_to(sph[:, :3], (n, 3, m, 3))
    d = _point_gap(seg.reshape(-1, 2, 3), x.reshape(-1, 3)).reshape(n, 3, m)
    d = d - body.radii[None, :, None] - sph[None, None, :, 3]
    return np.asarray(d.min(axis=(1, 2)), dtype=float)


def _narrow(shape: F64, tri: F64) -> tuple[F64, F64, F64]:
    """Distance of segments ``(K, 2, 3)`` or quads ``(K, 4, 3)`` to triangles, paired."""
    if shape.shape[1] == 2:
        return segment_triangle_distance(shape[:, 0], shape[:, 1], tri)
    return _quad_triangle_distance(shape, tri)


def _query(mi: MeshIndex, shapes: F64, limit: F64) -> tuple[F64, I64, F64, F64]:
    """Nearest triangle of each shape (``(S, V, 3)``: V = 2 segments, 4 quads) within
    ``limit`` (``(S,)`` mm, inf: unbounded). Returns (distance (inf: none within the limit),
    stored triangle index (-1), point on the shape, point on the mesh)."""
    n_s = len(shapes)
    dist = np.full(n_s, np.inf)
    tri_i = np.full(n_s, -1, dtype=np.int64)
    on_s = np.zeros((n_s, 3))
    on_m = np.zeros((n_s, 3))
    m = len(mi)
    if m == 0 or n_s == 0:
        return dist, tri_i, on_s, on_m
    for c0 in range(0, n_s, _CHUNK):
        c1 = min(n_s, c0 + _CHUNK)
        sh = shapes[c0:c1]
        lo, hi = sh.min(axis=1), sh.max(axis=1)
        bound = limit[c0:c1].copy()
        gb = _gap2(lo[:, None], hi[:, None], mi.block_lo[None], mi.block_hi[None])  # (c, B)
        unb = np.flatnonzero(~np.isfinite(bound))
        if unb.size:  # an upper bound: the distance to a point of the mesh in each block
            rep = mi.block_rep[None]
            pg = _point_gap(
                np.repeat(sh[unb], len(mi.block_rep), axis=0),
                np.broadcast_to(rep, (unb.size, *mi.block_rep.shape)).reshape(-1, 3),
            ).reshape(unb.size, -1)
            bound[unb] = pg.min(axis=1)
        bound2 = bound * bound * (1 + 1e-9) + 1e-18
        si, bi = np.nonzero(gb <= bound2[:, None])
        if si.size == 0:
            continue
        rows = np.repeat(si, _BLOCK)
        tris = (bi[:, None] * _BLOCK + np.arange(_BLOCK)[None]).ravel()
        keep = tris < m
        rows, tris = rows[keep], tris[keep]
        keep = _gap2(lo[rows], hi[rows], mi.lo[tris], mi.hi[tris]) <= bound2[rows]
        rows, tris = rows[keep], tris[keep]
        # a triangle's centroid is one of its points: its distance bounds the shape's from
        # above, and less the triangle's radius from below
        pg = _point_gap(sh[rows], mi.centre[tris])
        ub = bound.copy()
        np.minimum.at(ub, rows, pg)
        keep = pg - mi.radius[tris] <= ub[rows] * (1 + 1e-9) + 1e-9
        rows, tris = rows[keep], tris[keep]
        for p0 in range(0, len(rows), _PAIRS):
            r = rows[p0 : p0 + _PAIRS]
            t = tris[p0 : p0 + _PAIRS]
            d, xs, xm = _narrow(sh[r], mi.triangles[t])
            order = np.lexsort((d, r))
            first = np.ones(len(order), dtype=bool)
            first[1:] = r[order][1:] != r[order][:-1]
            pick = order[first]
            g = c0 + r[pick]
            better = (d[pick] < dist[g]) & (d[pick] <= limit[g] + 1e-12)
            g, pick = g[better], pick[better]
            dist[g] = d[pick]
            tri_i[g] = t[pick]
            on_s[g] = xs[pick]
            on_m[g] = xm[pick]
    return dist, tri_i, on_s, on_m


# --------------------------------------------------------------------------------------------
# Poses


def _poses(tool_poses: ArrayLike) -> F64:
    t = np.asarray(tool_poses, dtype=np.float64)
    if t.shape == (4, 4):
        t = t[None]
    if t.ndim != 3 or t.shape[1:] != (4, 4):
        raise PlanError(f"tool poses are (N, 4, 4), got shape {t.shape}")
    if not np.all(np.isfinite(t)):
        raise PlanError("a tool pose has NaN or infinite values")
    return t


def _margins(margin: float | Mapping[str, float]) -> F64:
    if isinstance(margin, Mapping):
        bad = sorted(set(margin) - set(PARTS))
        if bad:
            raise PlanError(f"margin: unknown part {bad[0]!r}; the parts are {', '.join(PARTS)}")
        out = np.array([float(margin.get(p, 0.0)) for p in PARTS])
    else:
        out = np.full(3, float(margin))
    if not np.all(np.isfinite(out)) or np.any(out < 0):
        raise PlanError(f"margin: must be finite and >= 0 mm, got {margin!r}")
    return out


def _ball_mask(ball: bool | ArrayLike, n: int) -> NDArray[np.bool_]:
    if isinstance(ball, bool | np.bool_):
        return np.full(n, bool(ball))
    m = np.asarray(ball, dtype=bool).reshape(-1)
    if m.shape != (n,):
        raise PlanError(f"ball: one flag per pose or move ({n}), got {m.shape[0]}")
    return m


def clearance(
    mesh: MeshIndex | ArrayLike,
    tool_poses: ArrayLike,
    body: ProbeBody,
    *,
    cutoff: float = np.inf,
) -> F64:
    """Clearance (mm) of each part at each pose: ``(N, 3)`` in :data:`PARTS` order, the
    distance from the part's segment to the nearest triangle minus its radius; ``inf`` where
    nothing is within ``cutoff`` mm of the part's surface (exact below it; the default: exact
    everywhere, inf only for an empty mesh)."""
    mi = _as_index(mesh)
    a, b = body.segments_at(tool_poses)
    n = len(a)
    shapes = np.stack([a.reshape(-1, 3), b.reshape(-1, 3)], axis=1)
    radii = np.tile(body.radii, n)
    dist, _, _, _ = _query(mi, shapes, radii + float(cutoff))
    return (dist - radii).reshape(n, 3)


def first_collision(
    mesh: MeshIndex | ArrayLike,
    tool_poses: ArrayLike,
    body: ProbeBody,
    *,
    margin: float | Mapping[str, float] = 0.0,
    ball: bool | ArrayLike = True,
    ball_margin: ArrayLike | None = None,
) -> Collision | None:
    """The first pose (in order) at which a part's clearance is at most its margin (mm), or
    None. ``ball``: check the ball (a bool, or ``(N,)``: per pose); ``ball_margin``: ``(N,)``
    the ball's margin per pose instead of ``margin``'s (mm; ``-inf``: not checked there, as
    where a search goes into the surface). At that pose the part with the smallest clearance
    is reported."""
    mi = _as_index(mesh)
    marg = _margins(margin)
    a, b = body.segments_at(tool_poses)
    n = len(a)
    per = np.broadcast_to(marg, (n, 3)).copy()
    use = np.ones((n, 3), dtype=bool)
    use[:, 0] = _ball_mask(ball, n)
    if ball_margin is not None:
        bm = np.asarray(ball_margin, dtype=np.float64).reshape(-1)
        if bm.shape != (n,) or np.any(np.isnan(bm)) or np.any(bm == np.inf):
            raise PlanError(f"ball_margin: one finite margin (mm) or -inf per pose ({n})")
        use[:, 0] &= np.isfinite(bm)
        per[:, 0] = np.where(np.isfinite(bm), bm, 0.0)
    shapes = np.stack([a[use], b[use]], axis=1)
    radii = np.broadcast_to(body.radii, (n, 3))[use]
    lim = radii + per[use]
    dist, tri, xs, xm = _query(mi, shapes, lim)
    return _first(mi, use, dist, radii, lim, tri, xs, xm, None)


def _first(
    mi: MeshIndex,
    use: NDArray[np.bool_],
    dist: F64,
    radii: F64,
    lim: F64,
    tri: I64,
    xs: F64,
    xm: F64,
    t: F64 | None,
) -> Collision | None:
    hit = dist <= lim + 1e-12
    if not hit.any():
        return None
    pose_of = np.nonzero(use)[0]
    part_of = np.nonzero(use)[1]
    first_pose = int(pose_of[hit].min())
    rows = np.flatnonzero(hit & (pose_of == first_pose))
    k = int(rows[np.argmin(dist[rows] - radii[rows])])
    return Collision(
        first_pose,
        PARTS[int(part_of[k])],
        float(dist[k] - radii[k]),
        xm[k].copy(),
        xs[k].copy(),
        int(mi.index[tri[k]]),
        None if t is None else float(t[k]),
    )


# --------------------------------------------------------------------------------------------
# Straight moves, swept exactly


def _sweep_shapes(
    body: ProbeBody, start_poses: ArrayLike, end_centers: ArrayLike
) -> tuple[F64, F64, F64]:
    """Per move and part the swept shape as a quad ``(N, 3, 4, 3)`` (a segment's quad is
    degenerate), the part's start segment ``(N, 3, 2, 3)`` and the moves ``d`` ``(N, 3)``."""
    t = _poses(start_poses)
    c1 = np.asarray(end_centers, dtype=np.float64).reshape(-1, 3)
    if len(c1) != len(t):
        raise PlanError(f"one end centre per start pose: {len(t)} poses, {len(c1)} centres")
    if not np.all(np.isfinite(c1)):
        raise PlanError("an end centre has NaN or infinite values")
    a, b = body.segments_at(t)
    d = c1 - t[:, :3, 3]
    quad = np.stack([a, b, b + d[:, None], a + d[:, None]], axis=2)
    return quad, np.stack([a, b], axis=2), d


def _sweep_query(
    mi: MeshIndex, quad: F64, use: NDArray[np.bool_], lim: F64
) -> tuple[F64, I64, F64, F64]:
    """The ball's sweep is a segment (a capsule), the others' a quad."""
    n = len(quad)
    is_ball = np.zeros((n, 3), dtype=bool)
    is_ball[:, 0] = True
    k = int(use.sum())
    dist = np.full(k, np.inf)
    tri = np.full(k, -1, dtype=np.int64)
    xs = np.zeros((k, 3))
    xm = np.zeros((k, 3))
    sel = is_ball[use]
    q = quad[use]
    if sel.any():
        r = _query(mi, q[sel][:, [0, 3]], lim[sel])
        dist[sel], tri[sel], xs[sel], xm[sel] = r
    if (~sel).any():
        r = _query(mi, q[~sel], lim[~sel])
        dist[~sel], tri[~sel], xs[~sel], xm[~sel] = r
    return dist, tri, xs, xm


def sweep_clearance(
    mesh: MeshIndex | ArrayLike,
    start_poses: ArrayLike,
    end_centers: ArrayLike,
    body: ProbeBody,
    *,
    cutoff: float = np.inf,
) -> F64:
    """Clearance (mm) of each part over each straight move: ``(N, 3)``; move i takes the ball
    centre from ``start_poses[i]``'s origin to ``end_centers[i]`` at that pose's orientation.
    Exact (module docstring): the smallest clearance at any instant of the move; ``inf`` where
    nothing comes within ``cutoff`` mm (much faster for long moves)."""
    mi = _as_index(mesh)
    quad, _, _ = _sweep_shapes(body, start_poses, end_centers)
    n = len(quad)
    use = np.ones((n, 3), dtype=bool)
    lim = np.tile(body.radii, n) + float(cutoff)
    dist, _, _, _ = _sweep_query(mi, quad, use, lim)
    return dist.reshape(n, 3) - body.radii


def first_collision_sweep(
    mesh: MeshIndex | ArrayLike,
    start_poses: ArrayLike,
    end_centers: ArrayLike,
    body: ProbeBody,
    *,
    margin: float | Mapping[str, float] = 0.0,
    ball: bool | ArrayLike = True,
) -> Collision | None:
    """The first move (in order) during which a part comes within its margin (mm) of the mesh,
    exactly (:func:`sweep_clearance`), or None; ``ball`` as in :func:`first_collision` (per
    move: leave it out of an approach's last move, whose end is the touch)."""
    mi = _as_index(mesh)
    marg = _margins(margin)
    quad, _, d = _sweep_shapes(body, start_poses, end_centers)
    n = len(quad)
    use = np.ones((n, 3), dtype=bool)
    use[:, 0] = _ball_mask(ball, n)
    radii = np.broadcast_to(body.radii, (n, 3))[use]
    lim = radii + np.broadcast_to(marg, (n, 3))[use]
    dist, tri, xs, xm = _sweep_query(mi, quad, use, lim)
    # the fraction along the move of the nearest point: x = a + u (b - a) + t d
    rows_d = np.broadcast_to(d[:, None], (n, 3, 3))[use]
    rows_a = quad[use][:, 0]
    rows_ab = quad[use][:, 1] - rows_a
    t = np.zeros(len(dist))
    hit = np.flatnonzero(dist <= lim + 1e-12)
    for k in hit:
        m = np.column_stack([rows_ab[k], rows_d[k]])
        sol = np.linalg.lstsq(m, xs[k] - rows_a[k], rcond=None)[0]
        t[k] = float(np.clip(sol[1], 0.0, 1.0)) if np.dot(rows_d[k], rows_d[k]) > 0 else 0.0
    return _first(mi, use, dist, radii, lim, tri, xs, xm, t)


# --------------------------------------------------------------------------------------------
# The reference


def brute_force_distances(
    segments_a: ArrayLike, segments_b: ArrayLike, triangles: ArrayLike
) -> F64:
    """Distance (mm) from each segment ``(S, 3)``-``(S, 3)`` to the nearest of all triangles
    ``(M, 3, 3)``: every pair, no broad phase (the reference of the tests and the benchmark)."""
    a = np.asarray(segments_a, dtype=np.float64).reshape(-1, 3)
    b = np.asarray(segments_b, dtype=np.float64).reshape(-1, 3)
    tri = np.asarray(triangles, dtype=np.float64).reshape(-1, 3, 3)
    out = np.full(len(a), np.inf)
    if not len(tri):
        return out
    per = max(1, _PAIRS // len(tri))
    for s in range(0, len(a), per):
        e = min(len(a), s + per)
        k = e - s
        rows = np.repeat(np.arange(s, e), len(tri))
        d, _, _ = segment_triangle_distance(a[rows], b[rows], np.tile(tri, (k, 1, 1)))
        out[s:e] = d.reshape(k, len(tri)).min(axis=1)
    return out


def cylinder_hits(a: F64, b: F64, r: float, tri: F64) -> NDArray[np.bool_]:
    """Whether the solid flat-ended cylinders (axis ``a`` - ``b``, radius r; rows) meet the
    triangles (rows): exact, for the probe body as it is (the simulator's truth, and the
    planner's second look where the body's capsule comes too near).

    Within the slab between the end planes the distance to the axis segment is the radial
    distance, which is convex on the part of the triangle in the slab: its minimum is the
    triangle's nearest point to the axis line if that lies in the slab, else on one of the two
    cross-sections of the triangle by the end planes."""
    axis = b - a
    h = np.linalg.norm(axis, axis=1)
    u = axis / h[:, None]
    z = np.einsum("kvj,kj->kv", tri - a[:, None], u)  # (K, 3) heights of the vertices
    best = np.full(len(a), np.inf)
    # the axis line (a segment longer than the triangle's span) against the triangle
    z_lo = np.minimum(z.min(axis=1), 0.0) - 1.0
    z_hi = np.maximum(z.max(axis=1), h) + 1.0
    d, _, on_t = segment_triangle_distance(a + z_lo[:, None] * u, a + z_hi[:, None] * u, tri)
    zt = np.einsum("kj,kj->k", on_t - a, u)
    inside = (zt >= 0.0) & (zt <= h)
    best = np.where(inside, d, best)
    # the cross-sections by the end planes
    for c in (np.zeros(len(a)), h):
        centre = a + c[:, None] * u
        rel = z - c[:, None]
        flat = np.all(np.abs(rel) <= 1e-12 * np.maximum(1.0, h[:, None]), axis=1)
        if flat.any():  # the triangle lies in the end plane
            q = closest_points(centre[flat], tri[flat])
            best[flat] = np.minimum(best[flat], np.linalg.norm(centre[flat] - q, axis=1))
        pts = np.zeros((len(a), 3, 3))
        ok = np.zeros((len(a), 3), dtype=bool)
        for e, (i, j) in enumerate(((0, 1), (1, 2), (2, 0))):
            zi, zj = rel[:, i], rel[:, j]
            cross = (zi * zj <= 0.0) & (zi != zj)
            lam = np.where(cross, zi / np.where(cross, zi - zj, 1.0), 0.0)
            pts[:, e] = tri[:, i] + lam[:, None] * (tri[:, j] - tri[:, i])
            ok[:, e] = cross
        for e0, e1 in ((0, 1), (1, 2), (2, 0)):
            both = ok[:, e0] & ok[:, e1]
            one0 = ok[:, e0] & ~ok[:, e1]
            p0 = pts[:, e0]
            p1 = np.where(both[:, None], pts[:, e1], p0)
            seg = p1 - p0
            ss = np.einsum("kj,kj->k", seg, seg)
            lam = np.clip(
                np.einsum("kj,kj->k", centre - p0, seg) / np.where(ss > 0, ss, 1.0), 0.0, 1.0
            )
            dd = np.linalg.norm(centre - (p0 + lam[:, None] * seg), axis=1)
            best = np.where(both | one0, np.minimum(best, dd), best)
    return np.asarray(best <= r)


def body_cylinder_hits(
    mesh: MeshIndex | ArrayLike, tool_poses: ArrayLike, body: ProbeBody, margin: float
) -> NDArray[np.bool_]:
    """``(N,)`` whether the probe body as a flat-ended cylinder (its capsule's axis and
    radius), grown by ``margin`` (mm: the radius and both ends), meets the mesh at each pose.
    The grown cylinder contains every point within ``margin`` of the body, so "no" is safe;
    it is exact where the capsule (which stands out one radius below the body's flat end) is
    too cautious, e.g. beside a wall the ball touches sideways."""
    mi = _as_index(mesh)
    a, b = body.segments_at(tool_poses)
    a, b = a[:, 2], b[:, 2]
    n = len(a)
    out = np.zeros(n, dtype=bool)
    if n == 0 or len(mi) == 0:
        return out
    u = (b - a) / np.linalg.norm(b - a, axis=1, keepdims=True)
    a, b = a - margin * u, b + margin * u
    r = body.body.radius + margin
    lo, hi = np.minimum(a, b) - r, np.maximum(a, b) + r
    ov = np.all((mi.hi[None] >= lo[:, None]) & (mi.lo[None] <= hi[:, None]), axis=2)
    rows, tris = np.nonzero(ov)
    for p0 in range(0, len(rows), _PAIRS):
        rr, tt = rows[p0 : p0 + _PAIRS], tris[p0 : p0 + _PAIRS]
        hit = cylinder_hits(a[rr], b[rr], r, mi.triangles[tt])
        out[rr[hit]] = True
    return out
