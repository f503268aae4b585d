"""What of the reference a scan is compared with: uniform surface samples, the scan's footprint,
faces that face the probe, and the crop that combines them (with the occlusion test).

All lengths in mm, areas in mm², densities in points per mm². The crop rule is in
:mod:`aracmm.compare` (and ``docs/compare.md``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial import ConvexHull, QhullError

from aracmm.compare.index import MeshIndex
from aracmm.compare.options import CompareInputError, NoOverlapError, unit_direction
from aracmm.geometry import plane_basis
from aracmm.shapes import Mesh

F64 = NDArray[np.float64]
I64 = NDArray[np.int64]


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
    u = -unit_direction(approach)
    e1, e2 = plane_basis(u)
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
    u = -unit_direction(approach)
    return (mesh.face_normals @ u > min_cos) & (mesh.face_areas > 0)


def crop_samples(
    ref: Mesh,
    index: MeshIndex,
    scan: F64,
    approach: F64,
    crop: str,
    density: float,
    seed: int,
    facing_min_cos: float,
) -> tuple[F64, dict[str, Any]]:
    """The reference samples ``(M, 3)`` the scan is compared against, and counts for the report
    (``facing``, ``facing_area``, ``footprint_area``, ``outside``, ``occluded``).

    ``scan`` ``(N, 3)`` are the scan's points in the reference frame, ``approach`` the unit
    direction of travel of the probe; ``crop`` is ``"auto"`` (facing, inside the footprint, not
    occluded: see :mod:`aracmm.compare`) or ``"none"`` (the whole reference). Raises
    :class:`NoOverlapError` when nothing is left."""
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
        h = ref.vertices @ e
        a, b, c = h[fc[:, 0]], h[fc[:, 1]], h[fc[:, 2]]  # (faster than reducing (F, 3) rows)
        keep = (np.maximum(np.maximum(a, b), c) >= lo[axis]) & (
            np.minimum(np.minimum(a, b), c) <= hi[axis]
        )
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
