"""Benchmark: IK on a calibrated model (every branch, and the picked branch only) and one
identification (plan, synthetic touches, identify).

    python benchmarks/bench_calibration_math.py [--quick]

Prints the rates and timings, then one JSON line.
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import time

import numpy as np

from aracmm import kinematics as K
from aracmm.calibration import identify as I
from aracmm.calibration import model as M
from aracmm.calibration import plan as PL
from aracmm.config import load_model


def median_time(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def realistic(seed: int) -> M.CalibrationParams:
    rng = np.random.default_rng(seed)
    v = np.where(M.IS_ANGLE, math.radians(0.03), 0.15) * rng.normal(size=M.N_PARAMS)
    v[:6] = 0.0
    return M.CalibrationParams.from_vector(v)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer repeats, smaller batches")
    args = ap.parse_args()
    reps = 1 if args.quick else 3
    n = 10_000 if args.quick else 100_000
    kin = load_model().kinematics
    params = realistic(0)
    rng = np.random.default_rng(1)
    q = rng.uniform(kin.q_min, kin.q_max, size=(n, 6))
    poses = M.fk(kin, params, q)
    out = {}
    for name, all_b in (("pick", False), ("all_branches", True)):
        M.ik(kin, params, poses[:1000], all_branches=all_b)
        t = median_time(lambda a=all_b: M.ik(kin, params, poses, all_branches=a), reps)
        res = M.ik(kin, params, poses, all_branches=all_b)
        back = M.fk(kin, params, res.joints)
        err = np.linalg.norm(back[:, :3, 3] - poses[:, :3, 3], axis=1)[res.ok]
        out[f"ik_{name}_poses_per_s"] = round(n / t)
        print(
            f"calibrated IK ({name}), {n:,} poses: {n / t:,.0f} poses/s, ok {res.ok.mean():.4%},"
            f" max |FK(IK(T)) - T| {err.max():.2e} mm"
        )
    t_nom = median_time(lambda: K.ik(kin, poses, near=kin.q_rest), reps)
    out["nominal_ik_poses_per_s"] = round(n / t_nom)
    print(f"nominal closed-form IK, {n:,} poses: {n / t_nom:,.0f} poses/s")

    centres = np.array([[350.0, -150.0, 80.0], [350.0, 150.0, 80.0], [300.0, 0.0, 250.0]])
    t0 = time.perf_counter()
    cands = PL.Poses.concat(
        [PL.candidate_poses(kin, c, 12.7, 2.0, artefact=k) for k, c in enumerate(centres)]
    )
    sel = PL.select_poses(kin, cands, 40)
    t_plan = time.perf_counter() - t0
    targets = sel.poses.ball_poses.reshape(-1, 4, 4)
    qt = M.refine_ik(kin, params, targets, sel.poses.joints.reshape(-1, 6)).joints
    touches = I.Touches(sel.poses.touch_artefacts(), qt)
    arts = I.Artefacts(np.full(3, 12.7), centres, ((0, 1, 300.0),))
    t0 = time.perf_counter()
    res = I.identify(kin, touches, arts, probe_radius_mm=2.0, noise_mm=0.003)
    t_id = time.perf_counter() - t0
    out |= {
        "plan_s": round(t_plan, 3),
        "identify_s": round(t_id, 3),
        "touches": len(touches),
        "identified": len(res.identified),
    }
    print(
        f"plan {len(cands)} candidates -> 40 poses: {t_plan:.2f} s; identify {len(touches)}"
        f" touches, {len(res.identified)} parameters: {t_id:.2f} s"
    )
    print(json.dumps(out))


if __name__ == "__main__":
    main()
