"""Pure geometry: triangle meshes of test objects (NACA 4-digit wing, spheres, planes, boxes).

Every mesh here is a :class:`Mesh`: ``vertices`` ``(V, 3)`` float64 in mm and ``faces``
``(F, 3)`` int64, counter-clockwise seen from outside, so the right-hand-rule normal of every
face points out of the solid. The closed shapes (wing, spheres, box) are watertight: every edge
is shared by exactly two faces that traverse it in opposite directions.

The wing's frame (see :func:`naca4_wing`), for whoever places it in a world:

- ``x`` along the chord, from the leading edge at ``x = 0`` to the trailing edge at
  ``x = chord``;
- ``y`` along the span, from ``y = 0`` to ``y = span`` (the section is the same at every y);
- ``z`` up: the upper (suction) surface faces ``+z``, and the lowest point of the section lies at
  ``z = 0``, so the wing rests on a table at ``z = 0`` (default ``base="table"``). With
  ``base="chord"`` the chord line is at ``z = 0`` instead (the NACA coordinates as printed).

A probe approaching along ``-z`` (from above) sees the upper surface and the top of the leading
edge's nose; the lower surface, the end faces at ``y = 0`` and ``y = span`` and the underside of
the nose cannot be touched from above.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np
from numpy.typing import ArrayLike, NDArray

F64 = NDArray[np.float64]
I64 = NDArray[np.int64]


def face_normals(triangles: F64) -> F64:
    """Unit normals ``(F, 3)`` of ``(F, 3, 3)`` triangles by the right-hand rule; zero for
    degenerate (zero-area) triangles."""
    t = np.asarray(triangles, dtype=np.float64)
    n = np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0])
    length = np.linalg.norm(n, axis=1)
    out = np.zeros_like(n)
    ok = length > 0
    out[ok] = n[ok] / length[ok, None]
    return out


def _mix64(x: NDArray[np.uint64]) -> NDArray[np.uint64]:
    """The splitmix64 finaliser: a bijective scramble of 64-bit words."""
    x = x ^ (x >> np.uint64(30))
    x = x * np.uint64(0xBF58476D1CE4E5B9)
    x = x ^ (x >> np.uint64(27))
    x = x * np.uint64(0x94D049BB133111EB)
    return x ^ (x >> np.uint64(31))


def weld(soup: ArrayLike) -> tuple[F64, I64]:
    """Merge bit-identical rows of ``(M, 3)`` points: ``(vertices, inverse)`` with
    ``soup == vertices[inverse]``, vertices in first-seen order. ``-0.0`` equals ``0.0``."""
    s = np.ascontiguousarray(soup, dtype=np.float64).reshape(-1, 3) + 0.0
    if len(s) == 0:
        return s, np.zeros(0, dtype=np.int64)
    bits = s.view(np.uint64)
    key = _mix64(_mix64(_mix64(bits[:, 0]) ^ bits[:, 1]) ^ bits[:, 2])
    order = np.argsort(key)
    ks = key[order]
    new = np.empty(len(ks), dtype=bool)
    new[0] = True
    np.not_equal(ks[1:], ks[:-1], out=new[1:])
    starts = np.flatnonzero(new)
    first = np.minimum.reduceat(order, starts)  # first occurrence of every distinct key
    group = np.cumsum(new) - 1
    inverse = np.empty(len(s), dtype=np.int64)
    inverse[order] = group
    if not np.array_equal(s[first][inverse], s):  # a hash collision: the slow, exact way
        _, first, inverse = np.unique(s, axis=0, return_index=True, return_inverse=True)
        inverse = inverse.reshape(-1)
    rank = np.empty(len(first), dtype=np.int64)  # renumber groups in first-seen order
    rank[np.argsort(first)] = np.arange(len(first))
    return s[np.sort(first)], rank[inverse]


@dataclass(frozen=True, eq=False)
class Mesh:
    """A triangle mesh: ``vertices`` ``(V, 3)`` float64 mm, ``faces`` ``(F, 3)`` int64."""

    vertices: F64
    faces: I64

    def __post_init__(self) -> None:
        v = np.ascontiguousarray(self.vertices, dtype=np.float64)
        f = np.ascontiguousarray(self.faces, dtype=np.int64)
        if v.ndim != 2 or v.shape[1] != 3:
            raise ValueError(f"vertices must have shape (V, 3), got {v.shape}")
        if f.ndim != 2 or f.shape[1] != 3:
            raise ValueError(f"faces must have shape (F, 3), got {f.shape}")
        if f.size and (f.min() < 0 or f.max() >= len(v)):
            raise ValueError(f"face indices out of range [0, {len(v)})")
        object.__setattr__(self, "vertices", v)
        object.__setattr__(self, "faces", f)

    @cached_property
    def triangles(self) -> F64:
        """``(F, 3, 3)`` corner coordinates (computed once; do not modify)."""
        return self.vertices[self.faces]

    @cached_property
    def face_normals(self) -> F64:
        """``(F, 3)`` outward unit normals (zero for degenerate faces)."""
        return face_normals(self.triangles)

    @cached_property
    def face_areas(self) -> F64:
        """``(F,)`` areas in mm²."""
        t = self.triangles
        return 0.5 * np.linalg.norm(np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0]), axis=1)

    @property
    def area(self) -> float:
        """Total surface area, mm²."""
        return float(self.face_areas.sum())

    @property
    def volume(self) -> float:
        """Signed enclosed volume, mm³ (positive for a closed, outward-oriented mesh)."""
        t = self.triangles
        return float(np.einsum("ij,ij->i", t[:, 0], np.cross(t[:, 1], t[:, 2])).sum() / 6.0)

    @property
    def bounds(self) -> F64:
        """``(2, 3)``: the minimum and maximum corner of the bounding box."""
        return np.stack([self.vertices.min(axis=0), self.vertices.max(axis=0)])

    def is_watertight(self) -> bool:
        """Every directed edge appears once and its reverse once: closed and consistently
        oriented (a two-manifold without boundary)."""
        f = self.faces
        e = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
        n = len(self.vertices)
        key = e[:, 0] * n + e[:, 1]
        rkey = e[:, 1] * n + e[:, 0]
        uk = np.unique(key)
        if len(uk) != len(key):
            return False
        return bool(np.isin(rkey, uk, assume_unique=False).all())


# --------------------------------------------------------------------------------------------
# NACA 4-digit wing


@dataclass(frozen=True)
class Naca4:
    """A NACA 4-digit section ``MPTT``: max camber ``m = M/100`` (of chord) at ``p = P/10``
    (of chord), thickness ``t = TT/100``. Closed trailing edge: the last thickness coefficient is
    -0.1036 (instead of -0.1015), so the thickness is exactly zero at ``x = chord``."""

    m: float
    p: float
    t: float

    @classmethod
    def from_code(cls, code: str) -> Naca4:
        if len(code) != 4 or not code.isdigit():
            raise ValueError(f"a NACA 4-digit code is four digits, got {code!r}")
        m, p, t = int(code[0]) / 100.0, int(code[1]) / 10.0, int(code[2:]) / 100.0
        if t <= 0:
            raise ValueError(f"NACA {code}: thickness must be positive")
        if m > 0 and not 0 < p < 1:
            raise ValueError(f"NACA {code}: a cambered section needs 1 <= P <= 9")
        return cls(m, p, t)

    def thickness(self, xc: F64) -> F64:
        """Half-thickness ``y_t / c`` at chord fraction ``xc`` (0..1)."""
        x = np.asarray(xc, dtype=np.float64)
        return (
            5.0
            * self.t
            * (0.2969 * np.sqrt(x) - 0.1260 * x - 0.3516 * x**2 + 0.2843 * x**3 - 0.1036 * x**4)
        )

    def camber(self, xc: F64) -> tuple[F64, F64]:
        """Camber line ``y_c / c`` and its slope ``dy_c / dx`` at chord fraction ``xc``."""
        x = np.asarray(xc, dtype=np.float64)
        m, p = self.m, self.p
        if m == 0:
            return np.zeros_like(x), np.zeros_like(x)
        front = x < p
        yc = np.where(
            front, m / p**2 * (2 * p * x - x**2), m / (1 - p) ** 2 * (1 - 2 * p + 2 * p * x - x**2)
        )
        dyc = np.where(front, 2 * m / p**2 * (p - x), 2 * m / (1 - p) ** 2 * (p - x))
        return yc, dyc

    def surfaces(self, xc: F64) -> tuple[F64, F64]:
        """Upper and lower surface points ``(N, 2)`` as ``(x / c, z / c)`` at the chord
        stations ``xc``, offset perpendicular to the camber line (the standard construction)."""
        x = np.asarray(xc, dtype=np.float64)
        yt = self.thickness(x)
        yc, dyc = self.camber(x)
        theta = np.arctan(dyc)
        s, c = np.sin(theta), np.cos(theta)
        upper = np.column_stack([x - yt * s, yc + yt * c])
        lower = np.column_stack([x + yt * s, yc - yt * c])
        return upper, lower


def cosine_stations(n: int) -> F64:
    """``n + 1`` chord fractions from 0 to 1 with cosine spacing (dense at both edges)."""
    if n < 2:
        raise ValueError("need at least 2 chord intervals")
    beta = np.linspace(0.0, np.pi, n + 1)
    x = 0.5 * (1.0 - np.cos(beta))
    x[0], x[-1] = 0.0, 1.0
    return x


def naca4_profile(code: str = "6409", chord: float = 140.0, n_chord: int = 120) -> tuple[F64, F64]:
    """The section in mm, chord line on ``z = 0``: ``(upper, lower)``, each ``(n_chord + 1, 2)``
    ``(x, z)`` from the leading edge (shared point) to the trailing edge (shared point)."""
    sec = Naca4.from_code(code)
    x = cosine_stations(n_chord)
    upper, lower = sec.surfaces(x)
    upper, lower = upper * chord, lower * chord
    lower[0], lower[-1] = upper[0], upper[-1]  # the same points, bit for bit
    return upper, lower


def naca4_wing(
    code: str = "6409",
    chord: float = 140.0,
    span: float = 150.0,
    n_chord: int = 120,
    n_span: int = 10,
    base: str = "table",
) -> Mesh:
    """A closed, watertight, outward-oriented straight wing of a NACA 4-digit section.

    Frame (mm): chord along ``+x`` from the leading edge at ``x = 0``; span along ``+y`` from 0
    to ``span``; upper surface facing ``+z``. ``base="table"`` (default) puts the lowest point
    of the section at ``z = 0``; ``base="chord"`` keeps the chord line at ``z = 0``.

    ``n_chord`` intervals per surface (cosine spacing), ``n_span`` intervals along the span.
    Triangles: ``4 * n_chord * n_span`` on the skin and ``2 * (2 * n_chord - 2)`` on the two end
    caps. The skin is exact along the span (a ruled surface), so ``n_span`` only limits the
    triangles' aspect ratio; the chordal (faceting) error of the section is at most
    :func:`naca4_chordal_error`.
    """
    if chord <= 0 or span <= 0:
        raise ValueError("chord and span must be positive (mm)")
    if n_span < 1:
        raise ValueError("n_span must be at least 1")
    if base not in ("table", "chord"):
        raise ValueError("base must be 'table' or 'chord'")
    upper, lower = naca4_profile(code, chord, n_chord)
    n = n_chord
    if base == "table":
        dz = -min(float(upper[:, 1].min()), float(lower[:, 1].min()))
        upper = upper + [0.0, dz]
        lower = lower + [0.0, dz]
    # the section loop: upper LE -> TE, then lower back towards the LE (2n distinct points)
    loop = np.concatenate([upper, lower[-2:0:-1]])
    m = len(loop)
    ys = np.linspace(0.0, span, n_span + 1)
    ys[-1] = span
    vx = np.tile(loop[:, 0], n_span + 1)
    vz = np.tile(loop[:, 1], n_span + 1)
    vy = np.repeat(ys, m)
    vertices = np.column_stack([vx, vy, vz])

    i = np.arange(m)
    i1 = (i + 1) % m
    j = np.arange(n_span)
    a = (j[:, None] * m + i[None, :]).reshape(-1)
    b = (j[:, None] * m + i1[None, :]).reshape(-1)
    c = b + m
    d = a + m
    skin = np.concatenate([np.column_stack([a, b, c]), np.column_stack([a, c, d])])

    # caps: strips between upper point k and lower point k (perpendicular to the camber line)
    def up(k: I64) -> I64:
        return k

    def lo(k: I64) -> I64:
        # lower point k (0 < k < n) sits at loop index 2n - k; k = 0 and k = n are shared
        return np.where(k == 0, 0, np.where(k == n, n, m - k))

    k = np.arange(n)
    t1 = np.column_stack([up(k), up(k + 1), lo(k + 1)])  # faces +y
    t2 = np.column_stack([up(k), lo(k + 1), lo(k)])
    cap = np.concatenate([t1[:-1], t2[1:]])  # drop the two degenerate ones at LE and TE
    top = cap + n_span * m  # at y = span, facing +y
    bottom = cap[:, ::-1]  # at y = 0, facing -y
    faces = np.concatenate([skin, top, bottom]).astype(np.int64)
    return Mesh(vertices, faces)


def naca4_chordal_error(code: str = "6409", chord: float = 140.0, n_chord: int = 120) -> float:
    """Largest distance (mm) between the true section and its polygon with ``n_chord``
    cosine-spaced intervals per surface, estimated on 64 points inside every segment."""
    sec = Naca4.from_code(code)
    x = cosine_stations(n_chord)
    worst = 0.0
    for side in (0, 1):
        poly = sec.surfaces(x)[side] * chord
        s = np.linspace(0.0, 1.0, 66)[1:-1]
        xf = (x[:-1, None] * (1 - s) + x[1:, None] * s).reshape(-1)
        true = sec.surfaces(np.clip(xf, 0, 1))[side] * chord
        seg = np.repeat(np.arange(n_chord), len(s))
        p0, p1 = poly[seg], poly[seg + 1]
        # distance from the true points to their polygon segment's line (upper bound check)
        d = p1 - p0
        nrm = np.column_stack([-d[:, 1], d[:, 0]]) / np.linalg.norm(d, axis=1)[:, None]
        worst = max(worst, float(np.abs(((true - p0) * nrm).sum(axis=1)).max()))
    return worst


# --------------------------------------------------------------------------------------------
# Spheres, planes, boxes


def icosphere(radius: float = 10.0, subdivisions: int = 3, center: ArrayLike = (0, 0, 0)) -> Mesh:
    """A closed geodesic sphere: an icosahedron subdivided ``subdivisions`` times (each time
    every face into four) with vertices projected onto the sphere; ``20 * 4**s`` faces."""
    if radius <= 0 or subdivisions < 0:
        raise ValueError("need radius > 0 and subdivisions >= 0")
    g = (1.0 + 5**0.5) / 2.0
    v = np.array(
        [[-1, g, 0], [1, g, 0], [-1, -g, 0], [1, -g, 0], [0, -1, g], [0, 1, g],
         [0, -1, -g], [0, 1, -g], [g, 0, -1], [g, 0, 1], [-g, 0, -1], [-g, 0, 1]],
        dtype=np.float64,
    )  # fmt: skip
    f = np.array(
        [[0, 11, 5], [0, 5, 1], [0, 1, 7], [0, 7, 10], [0, 10, 11], [1, 5, 9], [5, 11, 4],
         [11, 10, 2], [10, 7, 6], [7, 1, 8], [3, 9, 4], [3, 4, 2], [3, 2, 6], [3, 6, 8],
         [3, 8, 9], [4, 9, 5], [2, 4, 11], [6, 2, 10], [8, 6, 7], [9, 8, 1]],
        dtype=np.int64,
    )  # fmt: skip
    v /= np.linalg.norm(v, axis=1)[:, None]
    for _ in range(subdivisions):
        e = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
        e.sort(axis=1)
        uniq, inv = np.unique(e, axis=0, return_inverse=True)
        inv = inv.reshape(-1)
        mid = v[uniq[:, 0]] + v[uniq[:, 1]]
        mid /= np.linalg.norm(mid, axis=1)[:, None]
        m = len(v) + inv.reshape(3, -1)  # midpoint index of edges 01, 12, 20 of every face
        v = np.concatenate([v, mid])
        a, b, c = f[:, 0], f[:, 1], f[:, 2]
        m01, m12, m20 = m[0], m[1], m[2]
        f = np.concatenate(
            [
                np.column_stack([a, m01, m20]),
                np.column_stack([b, m12, m01]),
                np.column_stack([c, m20, m12]),
                np.column_stack([m01, m12, m20]),
            ]
        )
    return Mesh(v * radius + np.asarray(center, dtype=np.float64), f)


def grid_mesh(x: ArrayLike, y: ArrayLike, z: ArrayLike) -> Mesh:
    """A height-field surface over the grid ``x`` ``(nx,)`` by ``y`` ``(ny,)`` with heights
    ``z`` ``(ny, nx)`` (mm); grid point ``(i, k)`` is ``(x[k], y[i], z[i, k])``. Two triangles
    per cell, normals facing ``+z``. A NaN height (a missing point) removes every triangle that
    uses it, as a grid scan's STL does."""
    xs, ys = np.asarray(x, dtype=np.float64), np.asarray(y, dtype=np.float64)
    zz = np.asarray(z, dtype=np.float64)
    if xs.ndim != 1 or ys.ndim != 1 or zz.shape != (len(ys), len(xs)):
        raise ValueError("need x (nx,), y (ny,) and z (ny, nx)")
    if len(xs) < 2 or len(ys) < 2:
        raise ValueError("a grid needs at least 2 x 2 points")
    gx, gy = np.meshgrid(xs, ys)
    v = np.column_stack([gx.ravel(), gy.ravel(), zz.ravel()])
    nx = len(xs)
    idx = np.arange(len(v)).reshape(len(ys), nx)
    a, b = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel()
    c, d = idx[1:, 1:].ravel(), idx[1:, :-1].ravel()
    f = np.concatenate([np.column_stack([a, b, c]), np.column_stack([a, c, d])])
    if np.linalg.det(np.array([[xs[1] - xs[0], 0], [0, ys[1] - ys[0]]])) < 0:
        f = f[:, ::-1]  # decreasing x or y: keep the normals up
    ok = np.isfinite(v[:, 2])
    f = f[ok[f].all(axis=1)]
    used = np.zeros(len(v), dtype=bool)
    used[f.ravel()] = True
    remap = np.cumsum(used) - 1
    return Mesh(v[used], remap[f])


def plane_mesh(
    size_x: float = 100.0,
    size_y: float = 100.0,
    nx: int = 10,
    ny: int = 10,
    z: float = 0.0,
    center: tuple[float, float] = (0.0, 0.0),
) -> Mesh:
    """A flat rectangle ``size_x`` by ``size_y`` (mm) at height ``z``, ``nx`` by ``ny`` cells,
    centred on ``center`` (x, y), normal ``+z``. Open (it has a boundary)."""
    xs = center[0] + np.linspace(-size_x / 2, size_x / 2, nx + 1)
    ys = center[1] + np.linspace(-size_y / 2, size_y / 2, ny + 1)
    return grid_mesh(xs, ys, np.full((ny + 1, nx + 1), float(z)))


def box_mesh(extents: ArrayLike = (10.0, 10.0, 10.0), center: ArrayLike = (0, 0, 0)) -> Mesh:
    """A closed axis-aligned box with side lengths ``extents`` (mm), 12 outward faces."""
    e = np.asarray(extents, dtype=np.float64) / 2.0
    if e.shape != (3,) or (e <= 0).any():
        raise ValueError("extents must be three positive lengths")
    corners = np.array(
        [[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], dtype=np.float64
    )
    faces = np.array(
        [[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
         [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]],
        dtype=np.int64,
    )  # fmt: skip
    return Mesh(corners * e + np.asarray(center, dtype=np.float64), faces)
