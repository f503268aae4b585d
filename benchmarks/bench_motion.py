"""Benchmark: planning and segmenting straight lines (aracmm.motion).

Two workloads, each planned with adaptive segmentation (the default) and with the uniform 1 mm
baseline at the same tolerance, alternating in the same process; medians of repeats:

1. one 500 mm line across the front of the arm, probe down (X 320, Y -250 -> 250, Z 150);
2. the moves of a 500-point grid scan (20 x 25 points at 6 mm pitch, X 280..394, Y -72..72)
   over a wavy surface (Z about 95..145), probe down: per point a travel line over at Z 200,
   a fast line down to 5 mm above the surface, a probing line at 10 mm/s to 3 mm below it,
   and a line back up: 1,999 lines (the arm starts above the first point), chained as the arm
   would run them, each from the previous one's rounded end steps.

Prints segment counts, planning times and their ratios, and ends with one JSON line with
``plan_lines_per_s`` (grid lines planned per second, adaptive), ``segments_per_line_adaptive``
and ``segments_per_line_uniform`` (mean over the grid's lines), plus details.

Run: python benchmarks/bench_motion.py [--repeats N]
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

import numpy as np

from aracmm import kinematics as K
from aracmm import motion as M
from aracmm import transforms as tf
from aracmm.config import load_model


def down(xyz: tuple[float, float, float]) -> np.ndarray:
    return tf.approach_poses(np.array([xyz], dtype=float), np.array([0.0, 0.0, -1.0]))[0]


def grid_moves() -> tuple[np.ndarray, list[M.Move]]:
    xs = 280.0 + 6.0 * np.arange(20)
    ys = -72.0 + 6.0 * np.arange(25)
    travel_z = 200.0
    moves: list[M.Move] = []
    for i, x in enumerate(xs):
        for y in ys if i % 2 == 0 else ys[::-1]:
            zs = 120.0 + 25.0 * np.sin(x / 25.0) * np.cos(y / 35.0)
            moves += [
                M.LineTo(down((x, y, travel_z))),
                M.LineTo(down((x, y, zs + 5.0))),
                M.LineTo(down((x, y, zs - 3.0)), probe=True, speed_mm_s=10.0),
                M.LineTo(down((x, y, travel_z))),
            ]
    model = load_model()
    q0 = K.ik(model.kinematics, down((xs[0], ys[0], travel_z))[None]).joints[0]
    return q0, moves[1:]  # the arm starts above the first point


def plan_seq(model, q0, moves, segmentation: str) -> list[M.SegmentPlan]:
    kin = model.kinematics
    q = q0
    out = []
    for m in moves:
        p = M.plan_line(
            model, q, m.pose, speed_mm_s=m.speed_mm_s, probe=m.probe, segmentation=segmentation
        )
        out.append(p)
        q = K.steps_to_angles(kin, p.end_steps[None])[0]
    return out


def timed(fn, *args):
    t = time.perf_counter()
    out = fn(*args)
    return time.perf_counter() - t, out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--repeats", type=int, default=5, help="repeats of each measurement")
    args = ap.parse_args()
    model = load_model()
    kin = model.kinematics
    tol = model.motion.line_tolerance_mm
    print(f"aracmm motion benchmark: tolerance {tol} mm, median of {args.repeats} repeats")

    # 1. the 500 mm line
    q0 = K.ik(kin, down((320.0, -250.0, 150.0))[None]).joints[0]
    target = down((320.0, 250.0, 150.0))
    t_line: dict[str, list[float]] = {"adaptive": [], "uniform": []}
    line_plans: dict[str, M.SegmentPlan] = {}
    for seg in ("adaptive", "uniform"):  # warm up
        M.plan_line(model, q0, target, segmentation=seg)
    for _ in range(max(args.repeats, 5) * 4):
        for seg in ("adaptive", "uniform"):
            dt, line_plans[seg] = timed(
                lambda s=seg: M.plan_line(model, q0, target, segmentation=s)
            )
            t_line[seg].append(dt)
    la, lu = line_plans["adaptive"], line_plans["uniform"]
    ta, tu = statistics.median(t_line["adaptive"]), statistics.median(t_line["uniform"])
    print("\n500 mm line, probe down, X 320 Y -250 -> 250 Z 150:")
    for name, p, t in (("adaptive", la, ta), ("uniform 1 mm", lu, tu)):
        print(
            f"  {name:<13} {p.n_segments:>5} segments  plan {t * 1e3:7.2f} ms  "
            f"move {p.total_duration_s:.3f} s  deviation {p.line_deviation_mm:.4f} mm  "
            f"quantization {p.quantization_mm:.3f} mm"
        )
    print(
        f"  uniform / adaptive: segments x{lu.n_segments / la.n_segments:.2f}, "
        f"planning time x{tu / ta:.2f}"
    )

    # 2. the grid scan
    q0g, moves = grid_moves()
    n_lines = len(moves)
    t_grid: dict[str, list[float]] = {"adaptive": [], "uniform": []}
    grid_plans: dict[str, list[M.SegmentPlan]] = {}
    for _ in range(args.repeats):
        for seg in ("adaptive", "uniform"):
            dt, grid_plans[seg] = timed(plan_seq, model, q0g, moves, seg)
            t_grid[seg].append(dt)
    t_est = []
    for _ in range(args.repeats):
        dt, est = timed(M.estimate_moves, model, q0g, moves)
        t_est.append(dt)
    ga, gu = grid_plans["adaptive"], grid_plans["uniform"]
    sa = sum(p.n_segments for p in ga) / n_lines
    su = sum(p.n_segments for p in gu) / n_lines
    tga, tgu = statistics.median(t_grid["adaptive"]), statistics.median(t_grid["uniform"])
    dur = M.plan_duration_s(ga)
    dev = max(p.line_deviation_mm for p in ga)
    devu = max(p.line_deviation_mm for p in gu)
    print(f"\ngrid scan, 20 x 25 points at 6 mm, {n_lines} lines (travel, approach, probe, up):")
    print(
        f"  adaptive      {sa:7.2f} segments/line  plan {tga:6.3f} s = {n_lines / tga:6.0f} "
        f"lines/s  largest deviation {dev:.4f} mm"
    )
    print(
        f"  uniform 1 mm  {su:7.2f} segments/line  plan {tgu:6.3f} s = {n_lines / tgu:6.0f} "
        f"lines/s  largest deviation {devu:.4f} mm"
    )
    print(
        f"  uniform / adaptive: segments x{su / sa:.2f}, planning time x{tgu / tga:.2f}; "
        f"scan motion {dur:.1f} s, estimate {est.total_s:.1f} s "
        f"({statistics.median(t_est):.3f} s to estimate)"
    )
    print(
        json.dumps(
            {
                "plan_lines_per_s": round(n_lines / tga, 1),
                "segments_per_line_adaptive": round(sa, 2),
                "segments_per_line_uniform": round(su, 2),
                "grid_lines": n_lines,
                "grid_plan_s_adaptive": round(tga, 4),
                "grid_plan_s_uniform": round(tgu, 4),
                "grid_motion_s": round(dur, 2),
                "grid_estimate_s": round(est.total_s, 2),
                "estimate_lines_per_s": round(n_lines / statistics.median(t_est), 1),
                "line500_segments_adaptive": la.n_segments,
                "line500_segments_uniform": lu.n_segments,
                "line500_plan_ms_adaptive": round(ta * 1e3, 3),
                "line500_plan_ms_uniform": round(tu * 1e3, 3),
                "repeats": args.repeats,
            }
        )
    )


if __name__ == "__main__":
    main()
