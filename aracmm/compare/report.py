"""The comparison itself: :func:`compare_scan` (arrays in, a :class:`ChamferReport` out), the
per-side statistics, and the plain point-set Chamfer distance.

All lengths in mm, areas in mm². The method is described in :mod:`aracmm.compare` and
``docs/compare.md``.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial import cKDTree

from aracmm.compare.alignment import Alignment, apply_transform, check_rigid, icp
from aracmm.compare.index import MeshIndex, signed_distances
from aracmm.compare.options import (
    PERCENTILES,
    Backend,
    CompareInputError,
    CompareOptions,
    unit_direction,
)
from aracmm.compare.sampling import crop_samples
from aracmm.geometry import morton_order
from aracmm.shapes import Mesh

F64 = NDArray[np.float64]
I64 = NDArray[np.int64]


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
            if a.score is not None:
                out["alignment"].update(
                    start_detail=a.start_detail,
                    starts=a.n_starts,
                    cropped_residual=a.score,
                    runner_up_cropped_residual=a.runner_up_score,
                    runner_up_distance_mm=a.runner_up_distance_mm,
                    runner_up_transform=None
                    if a.runner_up_transform is None
                    else a.runner_up_transform.tolist(),
                )
        return out


def compare_scan(
    scan_points: ArrayLike,
    reference: Mesh,
    scan_faces: ArrayLike | None = None,
    options: CompareOptions | None = None,
    *,
    ref_index: MeshIndex | None = None,
) -> ChamferReport:
    """Compare a scan with its reference surface (see :mod:`aracmm.compare` for the method).

    ``scan_points`` ``(N, 3)`` mm in the scan's frame; ``scan_faces`` ``(F, 3)`` when the scan
    is a mesh (its points are then the vertices, and reference samples are measured to its
    surface). ``options`` (:class:`CompareOptions`, the defaults when None) says how: the mode,
    the crop, the probe's approach direction in the scan's frame, the sampling density and
    seed, the alignment (with ``align="icp"`` the scan is first moved onto the reference, from
    ``init_transform`` or a principal-axes guess; without it, ``init_transform``, if given, is
    applied as is), signed deviations, the percentiles and the backend. ``ref_index`` is the
    reference already prepared (a :class:`MeshIndex` of it) when it is compared many times.
    Raises :class:`NoOverlapError` when nothing of the reference is left to compare with and
    :class:`CompareInputError` for unusable arrays or options."""
    opt = CompareOptions() if options is None else options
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
    opt.check()
    mode, crop, density, seed = opt.mode, opt.crop, opt.density, opt.seed
    align, init_transform, signed = opt.align, opt.init_transform, opt.signed
    a = unit_direction(opt.approach)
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
        index = ref_index if ref_index is not None else MeshIndex(reference, opt.backend)
        ref = index.mesh
        lap("index_s")

        alignment = None
        if align == "icp":
            alignment = icp(
                ps, index, init_transform, seed=seed, approach=a, crop=crop,
                scan_faces=None if sf is None else np.argsort(order)[sf],
                facing_min_cos=opt.facing_min_cos,
            )  # fmt: skip
            t = alignment.transform
        elif init_transform is not None:
            t = np.asarray(init_transform, dtype=np.float64).reshape(4, 4)
            check_rigid(t)
        else:
            t = np.eye(4)
        if not np.array_equal(t, np.eye(4)):
            ps = apply_transform(t, ps)
            a = t[:3, :3] @ a
        if need_scan_tree and tree_job is None:
            tree_job = pool.submit(cKDTree, ps, balanced_tree=False, compact_nodes=False)
        lap("align_s")

        samples, crop_info = crop_samples(
            ref, index, ps, a, crop, density, seed, opt.facing_min_cos
        )
        lap("crop_s")

        need_exact = mode == "exact" or signed
        ref_job: Future[tuple[F64, Any]] | None = None
        if mode == "exact" and sf is None:
            # the KD-tree query runs without the GIL: overlap it with the exact queries
            assert tree_job is not None
            scan_tree = tree_job.result()
            ref_job = pool.submit(scan_tree.query, samples, workers=-1)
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
                assert ref_job is not None
                d_ref, _ = ref_job.result()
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

    s2r = SideStats.of(d_scan, opt.percentiles)
    r2s = SideStats.of(d_ref, opt.percentiles)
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
