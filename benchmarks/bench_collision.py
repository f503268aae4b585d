"""Benchmark: the probe's clearance to a mesh, broad phase against brute force.

    python benchmarks/bench_collision.py [--poses 2000] [--repeats 3]

Mesh: the NACA 6409 wing of ``examples/wing/naca6409.stl`` (the part ``aracmm inspect`` will
measure; its triangle count is printed). Poses, seeded: ball centres 2-40 mm above points of the
wing's top surface, the probe tilted up to 30 degrees from the vertical, as inspection
approaches are. In the same process:

- ``brute``: a plain numpy brute force, every (part, triangle) pair at every pose
  (:func:`aracmm.inspection.collision.brute_force_distances`);
- ``clearance``: :func:`~aracmm.inspection.collision.clearance` with its broad phase (exact,
  unbounded: must equal the brute force to 1e-9 mm);
- ``first_collision``: the planner's check, a 1 mm margin, the ball left out;
- ``sweep``: :func:`~aracmm.inspection.collision.sweep_clearance` over the moves between
  consecutive poses (unbounded, long moves across the wing: the worst case);
- ``approach_sweep``: :func:`~aracmm.inspection.collision.first_collision_sweep` of a 10 mm
  approach along each pose's probe axis, a 1 mm margin, the ball left out.

Medians of ``--repeats`` runs (the brute force: one run); the last line is one JSON object.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from pathlib import Path

import numpy as np

from aracmm import transforms as tf
from aracmm.config import load_model
from aracmm.inspection import collision as C
from aracmm.io import read_stl

ROOT = Path(__file__).resolve().parent.parent


def poses(mesh: np.ndarray, n: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    n_up = np.cross(mesh[:, 1] - mesh[:, 0], mesh[:, 2] - mesh[:, 0])
    top = np.flatnonzero(n_up[:, 2] > 0.5 * np.linalg.norm(n_up, axis=1))
    pick = rng.choice(top, n)
    w = rng.dirichlet([1.0, 1.0, 1.0], n)
    surf = np.einsum("nk,nkj->nj", w, mesh[pick])
    centres = surf + np.column_stack([np.zeros((n, 2)), rng.uniform(2.0, 40.0, n)])
    tilt = rng.uniform(-30.0, 30.0, size=(n, 2))
    rpy = np.column_stack([180.0 + tilt[:, 0], tilt[:, 1], rng.uniform(-180, 180, n)])
    return tf.pose(centres, np.radians(rpy))


def timed(fn, repeats: int) -> tuple[float, object]:
    times, out = [], None
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times), out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--poses", type=int, default=2000)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    mesh = read_stl(ROOT / "examples" / "wing" / "naca6409.stl").triangles
    body = C.ProbeBody.from_probe(load_model().probe)
    t = poses(mesh, args.poses, seed=1)
    a, b = body.segments_at(t)

    def brute() -> np.ndarray:
        d = np.column_stack([C.brute_force_distances(a[:, j], b[:, j], mesh) for j in range(3)])
        return d - body.radii

    t_brute, ref = timed(brute, 1)
    index = C.MeshIndex(mesh)
    t_index, _ = timed(lambda: C.MeshIndex(mesh), args.repeats)
    t_clear, got = timed(lambda: C.clearance(index, t, body), args.repeats)
    err = float(np.abs(np.asarray(got) - np.asarray(ref)).max())
    assert err < 1e-9, err
    t_first, _ = timed(
        lambda: C.first_collision(index, t, body, margin=1.0, ball=False), args.repeats
    )
    t_sweep, _ = timed(lambda: C.sweep_clearance(index, t[:-1], t[1:, :3, 3], body), args.repeats)
    # approaches: 10 mm along each pose's probe axis, the planner's check (1 mm margin)
    ends = t[:, :3, 3] + 10.0 * t[:, :3, 2]
    t_appr, _ = timed(
        lambda: C.first_collision_sweep(index, t, ends, body, margin=1.0, ball=False),
        args.repeats,
    )
    ratio = t_brute / t_clear
    print(
        f"wing: {len(mesh)} triangles, {args.poses} poses x 3 parts: brute {t_brute:.2f} s,"
        f" clearance {t_clear:.3f} s ({ratio:.1f}x, max difference {err:.1e} mm; index"
        f" {t_index * 1e3:.1f} ms), first_collision (1 mm margin) {t_first:.3f} s,"
        f" sweep of {args.poses - 1} moves {t_sweep:.3f} s (unbounded, across the wing),"
        f" {args.poses} 10 mm approaches swept with a 1 mm margin {t_appr:.3f} s"
    )
    print(
        json.dumps(
            {
                "triangles": len(mesh),
                "poses": args.poses,
                "brute_s": round(t_brute, 3),
                "clearance_s": round(t_clear, 4),
                "ratio": round(ratio, 1),
                "index_s": round(t_index, 4),
                "first_collision_s": round(t_first, 4),
                "sweep_s": round(t_sweep, 4),
                "approach_sweep_s": round(t_appr, 4),
                "max_difference_mm": err,
            }
        )
    )


if __name__ == "__main__":
    main()
