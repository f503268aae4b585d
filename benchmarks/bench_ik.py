"""Benchmark: closed-form IK (every branch, limit mask, nearest pick) against a numerical solver.

Runs in one process: aracmm's batched IK at 1e3, 1e5 and 1e6 poses, its scalar single-pose path,
and a numerical baseline (scipy.optimize.least_squares on the forward kinematics, one solution per
pose from the rest configuration). Prints medians over repeats and the ratios, then one JSON line.

    python benchmarks/bench_ik.py [--quick]
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

import numpy as np
from scipy.optimize import least_squares

from aracmm import kinematics as K
from aracmm.config import load_model


def median_time(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def numeric_ik(kin: K.Kinematics, pose: np.ndarray, q0: np.ndarray) -> np.ndarray:
    """One IK solution by nonlinear least squares on FK (position mm + orientation scaled)."""
    scale = kin.characteristic_length_mm

    def residual(q: np.ndarray) -> np.ndarray:
        t = K.fk(kin, q[None])[0]
        dp = t[:3, 3] - pose[:3, 3]
        dr = (t[:3, :3] - pose[:3, :3]).ravel() * scale
        return np.concatenate([dp, dr])

    return least_squares(
        residual, q0, bounds=(kin.q_min, kin.q_max), xtol=1e-12, ftol=1e-12, gtol=1e-12
    ).x


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer repeats (smoke test)")
    args = ap.parse_args()
    reps = 3 if args.quick else 7
    kin = load_model().kinematics
    rng = np.random.default_rng(0)
    q = rng.uniform(kin.q_min, kin.q_max, size=(1_000_000, 6))
    poses = K.fk(kin, q)
    near = kin.q_rest

    rates = {}
    for n in (1_000, 100_000, 1_000_000):
        sub = poses[:n]
        K.ik(kin, sub, near=near)  # warm up
        t = median_time(lambda sub=sub: K.ik(kin, sub, near=near), reps if n < 1e6 else 5)
        rates[n] = n / t
        print(f"batched IK, {n:>9,} poses: {t * 1e3:9.2f} ms  {rates[n]:>12,.0f} poses/s (median)")

    single = poses[:2000]
    K.ik_one(kin, single[0], near)
    lat = []
    for _ in range(reps):
        t0 = time.perf_counter()
        for p in single:
            K.ik_one(kin, p, near)
        lat.append((time.perf_counter() - t0) / len(single))
    single_us = statistics.median(lat) * 1e6
    print(f"single pose (scalar path, all 8 branches + pick): {single_us:.2f} us (median)")

    nb = 40 if args.quick else 100
    ok = 0
    t0 = time.perf_counter()
    for i in range(nb):
        sol = numeric_ik(kin, poses[i], near.copy())
        err = np.linalg.norm(K.fk(kin, sol[None])[0, :3, 3] - poses[i, :3, 3])
        ok += err < 1e-6
    base_rate = nb / (time.perf_counter() - t0)
    print(
        f"numerical baseline (scipy least_squares, 1 branch): {base_rate:,.0f} poses/s, "
        f"converged {ok}/{nb}"
    )
    best = rates[1_000_000]
    print(f"ratio batched 1e6 / numerical: {best / base_rate:,.0f}x")
    print(f"ratio scalar single / numerical: {(1e6 / single_us) / base_rate:,.0f}x")
    print(
        json.dumps(
            {
                "ik_batch_poses_per_s": round(best),
                "ik_batch_1e3_poses_per_s": round(rates[1_000]),
                "ik_batch_1e5_poses_per_s": round(rates[100_000]),
                "ik_single_pose_us": round(single_us, 2),
                "numeric_baseline_poses_per_s": round(base_rate, 1),
                "speedup_vs_numeric": round(best / base_rate),
            }
        )
    )


if __name__ == "__main__":
    main()
