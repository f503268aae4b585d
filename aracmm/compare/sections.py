"""Cross-sections and what the deviation plots and coloured outputs are drawn from.

:func:`section_polylines` cuts a mesh by a plane; :func:`deviation_plot` gathers the arrays of
``aracmm chamfer --png-out`` (the deviation map seen along the approach, the first and last grid
column against the reference's section) so that the command only draws them;
:func:`deviation_colors` colours signed deviations for ``--ply-out``. Lengths in mm.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial import cKDTree

from aracmm.compare.options import unit_direction
from aracmm.compare.report import ChamferReport
from aracmm.geometry import plane_basis
from aracmm.shapes import Mesh

F64 = NDArray[np.float64]
U8 = NDArray[np.uint8]


def section_polylines(mesh: Mesh, origin: ArrayLike, normal: ArrayLike) -> F64:
    """The cut of the mesh by a plane: ``(S, 2, 3)`` line segments (for cross-section plots)."""
    n = unit_direction(normal)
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


def deviation_colors(signed: ArrayLike, limit: float | None = None) -> U8:
    """``(N, 3)`` uint8 RGB: blue (inside the material, -limit) through white (0) to red
    (outside, +limit). ``limit`` (mm) defaults to the largest absolute deviation."""
    s = np.asarray(signed, dtype=np.float64)
    lim = float(np.abs(s).max()) if limit is None and len(s) else (limit or 0.0)
    t = np.clip(s / lim, -1.0, 1.0) if lim > 0 else np.zeros_like(s)
    pos, neg = np.clip(t, 0, 1), np.clip(-t, 0, 1)
    r = 1.0 - neg
    g = 1.0 - np.maximum(pos, neg)
    b = 1.0 - pos
    return np.rint(np.column_stack([r, g, b]) * 255).astype(np.uint8)


def plot_axes(approach: ArrayLike) -> tuple[F64, F64, str, str]:
    """Horizontal plot axes seen against the approach, with their labels: x and y for a
    vertical approach, else the plane basis of ``-approach``."""
    a = np.asarray(approach, dtype=np.float64)
    if abs(abs(a[2]) - 1.0) < 1e-9:
        return np.array([1.0, 0.0, 0.0]), np.array([0.0, 1.0, 0.0]), "x (mm)", "y (mm)"
    e1, e2 = plane_basis(-a)
    return e1, e2, "e1 (mm)", "e2 (mm)"


def grid_columns(q: F64) -> tuple[NDArray[np.bool_], NDArray[np.bool_], float]:
    """Masks of the first and last grid column (the points at the smallest and the largest
    second coordinate, within half the grid pitch) of 2D points ``q``, and the pitch (the
    median nearest-neighbour distance)."""
    if len(q) < 2:
        ones = np.ones(len(q), dtype=bool)
        return ones, ones, 0.0
    d, _ = cKDTree(q).query(q, k=2)
    pitch = float(np.median(d[:, 1]))
    y = q[:, 1]
    return y <= y.min() + 0.5 * pitch, y >= y.max() - 0.5 * pitch, pitch


@dataclass(frozen=True)
class ColumnSection:
    """One grid column of the scan against the reference's section through it: ``level`` (mm)
    the column's second plot coordinate, ``segments`` ``(S, 2, 2)`` the reference's section
    (along, height), ``along`` and ``height`` ``(K,)`` the column's scan points in order."""

    name: str
    level: float
    segments: F64
    along: F64
    height: F64


@dataclass(frozen=True)
class DeviationPlot:
    """What the deviation figure shows: the scan's points ``q`` ``(N, 2)`` seen along the
    approach (axes labelled ``labels``), their signed deviations ``signed`` ``(N,)`` (colour
    scale up to ``limit``, mm) and the first and last grid column's sections."""

    q: F64
    signed: F64
    limit: float
    labels: tuple[str, str]
    columns: tuple[ColumnSection, ...]


def deviation_plot(report: ChamferReport, reference: Mesh) -> DeviationPlot:
    """The arrays of the deviation figure of a report computed with ``signed=True``."""
    if report.scan_signed is None:
        raise ValueError("the report has no signed deviations (compare with signed=True)")
    p, s = report.scan_points, report.scan_signed
    e1, e2, l1, l2 = plot_axes(report.approach)
    up = -np.asarray(report.approach)
    q = np.column_stack([p @ e1, p @ e2])
    lim = float(np.abs(s).max()) or 1e-3
    first, last, _pitch = grid_columns(q)
    columns = []
    for mask, name in ((first, "first"), (last, "last")):
        level = float(np.median(q[mask, 1]))
        segs = section_polylines(reference, e2 * level, e2)
        order = np.argsort(q[mask, 0])
        columns.append(
            ColumnSection(
                name=name,
                level=level,
                segments=np.stack([segs @ e1, segs @ up], axis=-1).reshape(-1, 2, 2),
                along=q[mask, 0][order],
                height=(p[mask] @ up)[order],
            )
        )
    return DeviationPlot(q, s, lim, (l1, l2), tuple(columns))
