"""Benchmark: scan-to-reference comparison and large STL reading.

    python benchmarks/bench_chamfer.py [--repeats 3] [--fallback]

Reference: the NACA 6409 wing with 1,003,996 faces. Scans of 1e4, 1e5 and 1e6 points, uniform
on the upper surface with 0.05 mm normal noise (seeded). In the same process, per size:

- ``aracmm default``: :func:`aracmm.compare.compare_scan`, exact both ways, crop auto, density
  4 /mm² (end to end: the BVH build, crop, sampling, both directions);
- ``aracmm points``: the same call with ``mode="points"``;
- ``trimesh``: the same two-sided exact comparison with ``trimesh.proximity.closest_point`` for
  scan -> reference (1e4 and 1e5 only; needs rtree) and a KD-tree for the other side;
- ``scipy cKDTree``: the plain point-set Chamfer distance between the scan and 1e6 uniform
  samples of the reference's upper (facing) surface (two trees, two queries). Against samples of
  the whole closed wing it is far slower (the underside's samples are 10-16 mm from any scan
  point, and KD-tree searches from far off visit many cells): run with ``--uncropped-kdtree``.

- ``open3d``, when it is importable (it is no dependency of aracmm): Open3D's
  ``RaycastingScene``, building its scene from the reference and computing the unsigned
  distances of the 1e6 scan points (one side only, float32, as Open3D computes): the time to
  beat for the exact two-sided comparison. The output says so when Open3D is not installed.

Then reading a 2,003,996-triangle binary STL (100 MB) with :func:`aracmm.io.read_stl`
(``merge=False``, float64 arrays) against ``trimesh.load``. Medians of ``--repeats`` runs; the
last line is one JSON object.
"""

from __future__ import annotations

import argparse
import json
import statistics
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial import cKDTree

from aracmm import compare as C
from aracmm import io
from aracmm import shapes as S


def median_time(fn: Callable[[], Any], repeats: int) -> tuple[float, Any]:
    times, out = [], None
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times), out


def scan_points(ref: S.Mesh, n: int, seed: int) -> np.ndarray:
    up = C.facing_mask(ref, (0, 0, -1))
    area = float(ref.face_areas[up].sum())
    pts, face = C.sample_surface(ref, n / area, seed=seed, face_mask=up)
    pts = pts[:n]
    noise = np.random.default_rng(seed).normal(scale=0.05, size=len(pts))
    return pts + noise[:, None] * ref.face_normals[face[: len(pts)]]


def trimesh_default(ref: S.Mesh, pts: np.ndarray, samples: np.ndarray) -> float:
    import trimesh

    t = trimesh.Trimesh(ref.vertices, ref.faces, process=False)
    _, d_scan, _ = trimesh.proximity.closest_point(t, pts)
    d_ref, _ = cKDTree(pts).query(samples, workers=-1)
    return float(np.mean(d_scan) + np.mean(d_ref))


def open3d_one_sided(ref: S.Mesh, pts: np.ndarray) -> float:
    """Open3D's one-sided exact distances (scan -> reference), scene build included: the
    mean distance (mm)."""
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(
        o3d.core.Tensor(ref.vertices.astype(np.float32)),
        o3d.core.Tensor(ref.faces.astype(np.uint32)),
    )
    d = scene.compute_distance(o3d.core.Tensor(pts.astype(np.float32))).numpy()
    return float(d.mean())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--fallback", action="store_true", help="also time the numpy backend")
    ap.add_argument(
        "--uncropped-kdtree", action="store_true", help="KD-tree CD against the whole wing"
    )
    args = ap.parse_args()
    rep = max(1, args.repeats)

    ref = S.naca4_wing(n_chord=1000, n_span=250)
    print(f"reference: NACA 6409 wing, {len(ref.faces)} faces; backend {C.default_backend()}")
    up = C.facing_mask(ref, (0, 0, -1))
    area = ref.area if args.uncropped_kdtree else float(ref.face_areas[up].sum())
    mask = None if args.uncropped_kdtree else up
    ref_cloud, _ = C.sample_surface(ref, 1_000_000 / area, seed=99, face_mask=mask)
    try:
        import rtree  # noqa: F401

        have_rtree = True
    except ImportError:
        have_rtree = False
        print("trimesh.proximity needs rtree (pip install rtree): trimesh baseline skipped")

    try:
        import open3d  # noqa: F401

        have_open3d = True
    except ImportError:
        have_open3d = False
        print("open3d is not installed (pip install open3d): its one-sided timing is skipped")

    results: dict[str, Any] = {}
    for n in (10_000, 100_000, 1_000_000):
        pts = scan_points(ref, n, seed=n)
        t_exact, r = median_time(lambda p=pts: C.compare_scan(p, ref), rep)
        t_points, rp = median_time(
            lambda p=pts: C.compare_scan(p, ref, options=C.CompareOptions(mode="points")), rep
        )
        t_kd, cd_kd = median_time(lambda p=pts: sum(C.point_set_chamfer(p, ref_cloud)), rep)
        line = (
            f"n={n:>9,}: aracmm default {t_exact:7.3f} s (CD {r.chamfer:.4f} mm, "
            f"{r.n_ref_samples} samples; {', '.join(f'{k} {v:.2f}' for k, v in r.timings.items())})"
            f"\n{'':13}aracmm points  {t_points:7.3f} s (CD {rp.chamfer:.4f} mm)"
            f"\n{'':13}scipy cKDTree  {t_kd:7.3f} s (point-set CD vs 1e6 samples {cd_kd:.4f} mm)"
        )
        results[n] = {"exact": t_exact, "points": t_points, "kdtree": t_kd}
        if n <= 100_000 and have_rtree:
            t_tm, cd_tm = median_time(
                lambda p=pts, s=r.ref_samples: trimesh_default(ref, p, s), 1 if n > 10_000 else rep
            )
            results[n]["trimesh"] = t_tm
            line += (
                f"\n{'':13}trimesh        {t_tm:7.3f} s (CD {cd_tm:.4f} mm, same samples): "
                f"aracmm is {t_tm / t_exact:.1f}x faster"
            )
            assert abs(cd_tm - r.chamfer) < 1e-9, "trimesh and aracmm disagree"
        if args.fallback and n <= 100_000:
            t_np, rn = median_time(
                lambda p=pts: C.compare_scan(p, ref, options=C.CompareOptions(backend="numpy")), 1
            )
            results[n]["numpy_backend"] = t_np
            line += f"\n{'':13}numpy backend  {t_np:7.3f} s (CD {rn.chamfer:.4f} mm)"
            assert abs(rn.chamfer - r.chamfer) < 1e-9
        if n == 1_000_000 and have_open3d:
            t_o3d, mean_o3d = median_time(lambda p=pts: open3d_one_sided(ref, p), rep)
            results[n]["open3d"] = t_o3d
            line += (
                f"\n{'':13}open3d         {t_o3d:7.3f} s (one side only, scan -> reference, mean"
                f" {mean_o3d:.4f} mm against aracmm's {r.scan_to_ref.mean:.4f} mm): aracmm's"
                f" both sides take {t_exact / t_o3d:.2f}x its time"
            )
            assert abs(mean_o3d - r.scan_to_ref.mean) < 1e-4, "open3d and aracmm disagree"
        line += f"\n{'':13}ratio cKDTree / aracmm default: {t_kd / t_exact:.2f}"
        print(line, flush=True)

    with tempfile.TemporaryDirectory() as d:
        big = S.naca4_wing(n_chord=1000, n_span=500)
        path = Path(d) / "wing_2m.stl"
        io.write_stl(path, big.vertices, big.faces)
        path.read_bytes()  # warm the page cache for both readers
        t_read, m = median_time(lambda: io.read_stl(path, merge=False), max(rep, 5))
        t_raw, _ = median_time(lambda: io.read_stl_triangles(path), max(rep, 5))
        t_merge, _ = median_time(lambda: io.read_stl(path), 1)
        import trimesh

        t_tm, tm = median_time(lambda: trimesh.load(path), 1)
        assert len(m.faces) == len(tm.faces) == len(big.faces)
        print(
            f"STL read, {len(big.faces):,} triangles ({path.stat().st_size / 1e6:.0f} MB): "
            f"aracmm {t_read:.3f} s (raw float32 {t_raw:.3f} s, with vertex merging "
            f"{t_merge:.3f} s), trimesh.load {t_tm:.3f} s ({t_tm / t_read:.0f}x)"
        )
    speedup = (
        results[100_000]["trimesh"] / results[100_000]["exact"]
        if "trimesh" in results[100_000]
        else None
    )
    out = {
        "chamfer_exact_1e6_s": round(results[1_000_000]["exact"], 4),
        "chamfer_points_1e6_s": round(results[1_000_000]["points"], 4),
        "speedup_vs_trimesh_1e5": None if speedup is None else round(speedup, 2),
        "stl_read_2m_s": round(t_read, 4),
        "kdtree_cd_1e6_s": round(results[1_000_000]["kdtree"], 4),
        "open3d_one_sided_1e6_s": round(results[1_000_000]["open3d"], 4)
        if "open3d" in results[1_000_000]
        else None,
        "backend": C.default_backend(),
        "ref_faces": len(ref.faces),
        "repeats": rep,
    }
    print(json.dumps(out))


if __name__ == "__main__":
    main()
