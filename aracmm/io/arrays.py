"""The arrays :mod:`aracmm.io` reads and writes: :class:`MeshData`, :class:`PointData`, and the
checks every writer applies to the arrays it is given (``ValueError`` for a wrong shape, a
non-finite value or an index out of range)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

F64 = NDArray[np.float64]
I64 = NDArray[np.int64]
U8 = NDArray[np.uint8]


@dataclass(frozen=True)
class MeshData:
    """A triangle mesh read from or written to a file.

    ``vertices``: ``(V, 3)`` float64, mm. ``faces``: ``(F, 3)`` int64 vertex indices, counter-
    clockwise seen from outside (right-hand rule normal points out). ``colors``: optional
    ``(V, 3)`` uint8 per-vertex RGB (PLY only). ``format``: what was read (``"stl-binary"``...).
    """

    vertices: F64
    faces: I64
    colors: U8 | None = None
    format: str = ""

    @property
    def triangles(self) -> F64:
        """``(F, 3, 3)`` vertex coordinates of every face."""
        return self.vertices[self.faces]


@dataclass(frozen=True)
class PointData:
    """Points read from a file: ``points`` ``(N, 3)`` float64 mm, optional ``(N, 3)`` uint8 RGB,
    and ``faces`` ``(F, 3)`` when the file was a mesh (the points are then its vertices)."""

    points: F64
    colors: U8 | None = None
    faces: I64 | None = None
    format: str = ""


def as_points(points: ArrayLike, what: str = "points") -> F64:
    """``points`` as a finite ``(N, 3)`` float64 array (``what`` names them in errors)."""
    p = np.asarray(points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"{what} must have shape (N, 3), got {p.shape}")
    if not np.isfinite(p).all():
        raise ValueError(f"{what} contain NaN or infinite values")
    return p


def as_faces(faces: ArrayLike, n_vertices: int) -> I64:
    """``faces`` as ``(F, 3)`` int64 indices into ``n_vertices`` vertices."""
    f = np.asarray(faces)
    if f.ndim != 2 or f.shape[1] != 3:
        raise ValueError(f"faces must have shape (F, 3), got {f.shape}")
    if f.size and not np.issubdtype(f.dtype, np.integer):
        raise ValueError("faces must be integer vertex indices")
    f = f.astype(np.int64, copy=False)
    if f.size and (f.min() < 0 or f.max() >= n_vertices):
        raise ValueError(f"face indices out of range [0, {n_vertices})")
    return f


def as_colors(colors: ArrayLike | None, n: int) -> U8 | None:
    """``colors`` as ``(n, 3)`` uint8 RGB (0..255 floats are rounded), or None."""
    if colors is None:
        return None
    c = np.asarray(colors)
    if c.shape != (n, 3):
        raise ValueError(f"colors must have shape ({n}, 3), got {c.shape}")
    if np.issubdtype(c.dtype, np.floating):
        if not np.isfinite(c).all():
            raise ValueError("colors contain NaN or infinite values")
        c = np.rint(np.clip(c, 0, 255))
    return np.asarray(c, dtype=np.uint8)
