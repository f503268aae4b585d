"""From probed ball centres on a grid to a surface: tip compensation and the paper's triangles.

Pure math. Grids are ``(rows, cols, 3)`` arrays in mm with NaN rows for missing points.

Tip compensation. The probe reports the centre of its tip ball. The centres of a ball rolling
over a surface form the surface's offset by the ball radius r, and the offset surface's normal
at a centre is the part's normal at the touched point; so the touched point is
``centre - r * n`` with n the outward normal of the centres' surface. n is estimated per point
from its measured 3 x 3 neighbourhood, in the grid's local frame (u along the rows, v along the
columns, w the height along -approach):

- measured neighbours in three rows and three columns (6 points or more, the point itself
  included): least-squares quadric ``w = a + b u + c v + d u^2 + e u v + f v^2``, normal from its
  gradient at the point (second-order accurate: exact on planes, spheres to O(pitch^2) of the
  curvature);
- neighbours in at least two rows and two columns (borders, corners, next to holes):
  least-squares plane;
- otherwise (isolated points, a single row or column): the approach direction is taken as the
  normal (the touch is then assumed head-on, which is what the ball saw if the surface there
  faces the probe).

Which fit is possible is decided from the grid indices, never from the numerical rank of the
measured coordinates: these jitter by the arm's step resolution (tens of micrometres), which
would make a 2 x 3 block look as if it determined a quadric, with a wild normal.

The normal is oriented towards -approach (away from the part, towards the probe). The method used
per point is reported (2 quadric, 1 plane, 0 approach) so that reports can flag weak points.

Triangulation (the paper's): for i >= 1, k >= 1 the two triangles
``Q(i,k) -> Q(i-1,k) -> Q(i-1,k-1)`` and ``Q(i,k) -> Q(i-1,k-1) -> Q(i,k-1)``, wound so that
their normals point away from the part (towards -approach); a triangle with a missing corner is
left out.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

F64 = NDArray[np.float64]
I64 = NDArray[np.int64]

NORMAL_APPROACH, NORMAL_PLANE, NORMAL_QUADRIC = 0, 1, 2


def _frame(row_dir: ArrayLike, approach: ArrayLike) -> F64:
    r = np.asarray(row_dir, dtype=float)
    r = r / np.linalg.norm(r)
    up = -np.asarray(approach, dtype=float)
    up = up / np.linalg.norm(up)
    c = np.cross(up, r)  # right-handed (u, v, w) frame with w = up
    return np.stack([r, c, up])  # rows: u, v, w axes


def estimate_normals(
    centres: ArrayLike,
    approach: ArrayLike = (0.0, 0.0, -1.0),
    row_dir: ArrayLike = (1.0, 0.0, 0.0),
) -> tuple[F64, NDArray[np.int8]]:
    """Outward unit normals ``(rows, cols, 3)`` of the centres' surface and the method per point."""
    c = np.asarray(centres, dtype=float)
    rows, cols = c.shape[:2]
    axes = _frame(row_dir, approach)
    up = axes[2]
    valid = np.all(np.isfinite(c), axis=2)
    normals = np.full(c.shape, np.nan)
    method = np.full((rows, cols), -1, dtype=np.int8)
    for i in range(rows):
        for k in range(cols):
            if not valid[i, k]:
                continue
            i0, k0 = max(0, i - 1), max(0, k - 1)
            ok = valid[i0 : i + 2, k0 : k + 2]
            ii, kk = np.nonzero(ok)
            blk = c[i0 : i + 2, k0 : k + 2][ok]
            local = (blk - c[i, k]) @ axes.T  # (m, 3): u, v, w around the point
            u, v, w = local[:, 0], local[:, 1], local[:, 2]
            # what can be fitted is decided by the grid structure, not by numerical rank: the
            # measured u, v jitter by the arm's step resolution, which would make a 2 x 3
            # block look like it determines a quadric
            n_rows, n_cols = len(set(ii.tolist())), len(set(kk.tolist()))
            if n_rows >= 3 and n_cols >= 3 and len(blk) >= 6:
                a = np.column_stack([np.ones_like(u), u, v, u * u, u * v, v * v])
                coef = np.linalg.lstsq(a, w, rcond=None)[0]
                method[i, k] = NORMAL_QUADRIC
            elif n_rows >= 2 and n_cols >= 2 and len(blk) >= 3:
                a = np.column_stack([np.ones_like(u), u, v])
                coef = np.linalg.lstsq(a, w, rcond=None)[0]
                method[i, k] = NORMAL_PLANE
            else:
                normals[i, k] = up
                method[i, k] = NORMAL_APPROACH
                continue
            n = np.array([-coef[1], -coef[2], 1.0]) @ axes
            normals[i, k] = n / np.linalg.norm(n)
    return normals, method


def compensate(centres: ArrayLike, normals: ArrayLike, tip_radius: float) -> F64:
    """Touched surface points ``centre - r * n`` (NaN stays NaN)."""
    return np.asarray(centres, dtype=float) - tip_radius * np.asarray(normals, dtype=float)


def grid_faces(
    valid: ArrayLike,
    approach: ArrayLike = (0.0, 0.0, -1.0),
    row_dir: ArrayLike = (1.0, 0.0, 0.0),
    col_dir: ArrayLike = (0.0, 1.0, 0.0),
) -> I64:
    """``(F, 3)`` vertex indices into the flattened ``(rows * cols)`` grid (index i*cols + k),
    in the paper's order, skipping triangles with a missing corner."""
    ok = np.asarray(valid, dtype=bool)
    rows, cols = ok.shape
    r = np.asarray(row_dir, dtype=float)
    c = np.asarray(col_dir, dtype=float)
    # the paper's first triangle has normal row x col: flip the winding if that faces the part
    flip = float(np.cross(r, c) @ (-np.asarray(approach, dtype=float))) < 0.0
    faces = []
    for k in range(1, cols):
        for i in range(1, rows):
            q, qr, qrc, qc = (
                i * cols + k,
                (i - 1) * cols + k,
                (i - 1) * cols + k - 1,
                i * cols + k - 1,
            )
            for tri in ((q, qr, qrc), (q, qrc, qc)):
                if all(ok.flat[t] for t in tri):
                    faces.append((tri[0], tri[2], tri[1]) if flip else tri)
    return np.array(faces, dtype=np.int64).reshape(-1, 3)
