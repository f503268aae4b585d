"""Benchmark: IK on a calibrated model (the picked branch, every branch) against the nominal
closed form and the calibrated IK as it was before it was sped up (kept below, frozen, as the
baseline), all in the same process; then one identification (plan, synthetic touches, identify).

    python benchmarks/bench_calibration_math.py [--quick] [--rounds N]

The rates are medians over interleaved rounds (the machine is shared: each round times every
variant once, in turn); the ratios are medians of the per-round ratios. It also checks that the
picks and ok masks equal the baseline's and ``FK(IK(T)) = T``. Prints the rates and timings,
then one JSON line.
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import time
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from aracmm import kinematics as K
from aracmm.calibration import identify as I
from aracmm.calibration import model as M
from aracmm.calibration import plan as PL
from aracmm.config import load_model
from aracmm.kinematics.inverse import run_in_chunks

F64 = NDArray[np.float64]

# --------------------------------------------------------------------------------------------
# the baseline: aracmm.calibration.model's IK as of commit 2df08d7 (docstrings dropped)


@dataclass(frozen=True)
class _Chain:
    off: F64  # (6,)
    c: F64  # (6, 4, 4)

    @classmethod
    def of(cls, kin: K.Kinematics, params: M.CalibrationParams) -> _Chain:
        a = M.link_transforms(kin, params, -(kin.theta_offset + params.joints[:, 0])[None])[0]
        return cls(kin.theta_offset + params.joints[:, 0], a)


def _chain_frames(ch: _Chain, q: F64) -> tuple[F64, F64, F64]:
    m = q.shape[0]
    th = (q + ch.off).T
    c, s = np.cos(th), np.sin(th)
    z = np.empty((6, 3, m))
    o = np.empty((6, 3, m))
    cols = np.zeros((4, 3, m))
    cols[0, 0] = cols[1, 1] = cols[2, 2] = 1.0
    rot = np.empty((4, 3, m))
    for i in range(6):
        z[i] = cols[2]
        o[i] = cols[3]
        ci, si = c[i], s[i]
        np.multiply(cols[0], ci, out=rot[0])
        rot[0] += si * cols[1]
        np.multiply(cols[1], ci, out=rot[1])
        rot[1] -= si * cols[0]
        rot[2:] = cols[2:]
        # columns of (T Rz) C: new_j = sum_k C[k, j] col_k
        cols = (ch.c[i].T @ rot.reshape(4, -1)).reshape(4, 3, m)
    return cols, z, o


def _rot_err(r: F64, rd: F64) -> F64:
    # e = rd r^T = sum_k rd_k r_k^T (outer products of matching columns)
    e = np.einsum("kim,kjm->ijm", rd, r)
    v = 0.5 * np.stack([e[2, 1] - e[1, 2], e[0, 2] - e[2, 0], e[1, 0] - e[0, 1]])
    sn = np.sqrt(np.sum(v * v, axis=0))
    cs = 0.5 * (e[0, 0] + e[1, 1] + e[2, 2] - 1.0)
    ang = np.arctan2(sn, cs)
    scale = np.where(sn > 1e-12, ang / np.maximum(sn, 1e-300), 1.0)
    return v * scale


def _newton(
    ch: _Chain,
    target: F64,
    q0: F64,
    length: float,
    tol_mm: float,
    max_iter: int,
) -> tuple[F64, NDArray[np.bool_], F64]:
    m = q0.shape[0]
    tg = np.ascontiguousarray(np.transpose(target[:, :3, :], (2, 1, 0)))  # (4, 3, M)
    q = q0.copy()
    err = np.full(m, np.inf)
    best_q = q0.copy()
    lam = np.zeros(m)
    jac_s = np.zeros((m, 6, 6))
    rhs_s = np.zeros((m, 6))
    active = np.arange(m)
    eye = np.eye(6)
    for it in range(max_iter + 1):
        cols, z, o = _chain_frames(ch, q[active])
        t_a = tg[:, :, active]
        ep = t_a[3] - cols[3]
        er = _rot_err(cols[:3], t_a[:3]) * length
        e = np.sqrt(np.sum(ep * ep, axis=0)) + np.sqrt(np.sum(er * er, axis=0))
        better = e < err[active]
        acc = active[better]
        err[acc] = e[better]
        best_q[acc] = q[acc]
        lam[acc] = 0.0
        rej = active[~better]
        lam[rej] = np.maximum(lam[rej] * 10.0, 1e-6)
        keep = err[active] > tol_mm
        if it == max_iter or not keep.any():
            break
        fresh = better & keep
        if fresh.any():
            zb, ob, pb = z[:, :, fresh], o[:, :, fresh], cols[3][:, fresh]
            jv = np.cross(zb, pb[None] - ob, axis=1)  # (6, 3, Mb): joint, row
            jac_s[active[fresh]] = np.concatenate([jv, zb * length], axis=1).transpose(2, 1, 0)
            rhs_s[active[fresh]] = np.concatenate([ep[:, fresh], er[:, fresh]], axis=0).T
        active = active[keep]
        dq = np.empty((active.size, 6))
        plain = lam[active] == 0.0
        if plain.any():
            rows = active[plain]
            try:
                dq[plain] = np.linalg.solve(jac_s[rows], rhs_s[rows][..., None])[..., 0]
            except np.linalg.LinAlgError:  # an exactly singular Jacobian: damp these rows
                lam[rows] = 1e-9
                plain[:] = False
        if not plain.all():
            rows = active[~plain]
            jac = jac_s[rows]
            jt = np.swapaxes(jac, 1, 2)
            jtj = jt @ jac
            scale = np.trace(jtj, axis1=1, axis2=2)[:, None, None] / 6.0
            g = np.einsum("mij,mj->mi", jt, rhs_s[rows])
            a_ = jtj + (lam[rows, None, None] * scale) * eye
            dq[~plain] = np.linalg.solve(a_, g[..., None])[..., 0]
        big = np.max(np.abs(dq), axis=1)
        dq *= np.minimum(1.0, 0.5 / np.maximum(big, 1e-300))[:, None]
        q[active] = best_q[active] + dq
    return best_q, err <= tol_mm, err


def _flange_targets(kin: K.Kinematics, params: M.CalibrationParams, poses: F64, tool: bool) -> F64:
    left = np.linalg.inv(M.base_transform(params))
    right = np.linalg.inv(M.tool_transform(kin, params)) if tool else np.eye(4)
    return left @ poses @ right


def _wrap(kin: K.Kinematics, q: F64) -> F64:
    lo = kin.wrap_low
    return lo + np.mod(q - lo, 2.0 * math.pi)


def _within(kin: K.Kinematics, q: F64) -> NDArray[np.bool_]:
    return np.all((q >= kin.q_min - K.LIMIT_EPS_RAD) & (q <= kin.q_max + K.LIMIT_EPS_RAD), axis=-1)


def baseline_refine_ik(
    kin: K.Kinematics,
    params: M.CalibrationParams,
    poses: ArrayLike,
    q0: ArrayLike,
    *,
    tol_mm: float = 1e-9,
    tool: bool = True,
    max_iter: int = 12,
    chunk: int = 2048,
) -> M.Refined:
    t = np.asarray(poses, dtype=float)
    if t.shape == (4, 4):
        t = t[None]
    qs = np.atleast_2d(np.asarray(q0, dtype=float))
    if t.ndim != 3 or t.shape[1:] != (4, 4) or qs.shape != (t.shape[0], 6):
        raise ValueError(f"poses (N, 4, 4) and q0 (N, 6) expected, got {t.shape}, {qs.shape}")
    target = _flange_targets(kin, params, t, tool)
    ch = _Chain.of(kin, params)
    length = kin.characteristic_length_mm
    n = t.shape[0]
    q = np.empty((n, 6))
    ok = np.empty(n, dtype=bool)
    err = np.empty(n)

    def work(s: int, e: int) -> None:
        q[s:e], ok[s:e], err[s:e] = _newton(ch, target[s:e], qs[s:e], length, tol_mm, max_iter)

    run_in_chunks(n, chunk, work)
    return M.Refined(_wrap(kin, q), ok, err)


def baseline_ik(
    kin: K.Kinematics,
    params: M.CalibrationParams,
    poses: ArrayLike,
    *,
    near: ArrayLike | None = None,
    branch: int | str | None = None,
    tool: bool = True,
    all_branches: bool = True,
    tol_mm: float = 1e-9,
) -> K.IKResult:
    t = np.asarray(poses, dtype=float)
    if t.shape == (4, 4):
        t = t[None]
    if t.ndim != 3 or t.shape[1:] != (4, 4):
        raise ValueError(f"poses must have shape (N, 4, 4), got {t.shape}")
    if not np.all(np.isfinite(t)):
        raise ValueError("poses contain NaN or infinite values")
    n = t.shape[0]
    b_fixed = -1
    if branch is not None:
        b_fixed = K.branch_index(branch) if isinstance(branch, str) else int(branch)
        if not 0 <= b_fixed < K.N_BRANCHES:
            raise ValueError(f"branch index must be 0..7, got {b_fixed}")
    ref = np.broadcast_to(kin.q_rest if near is None else np.asarray(near, float), (n, 6))
    flange = _flange_targets(kin, params, t, tool)
    start = K.ik(kin, flange, near=ref, branch=branch, tool=False)
    sol = np.array(start.solutions)
    reach = np.array(start.reachable)
    lim = np.array(start.within_limits)
    _nudge_stretched(kin, sol, reach)
    if all_branches:
        rows = np.ones((n, K.N_BRANCHES), dtype=bool)
    else:
        rows = np.zeros((n, K.N_BRANCHES), dtype=bool)
        pick0 = np.where(start.ok, start.branch, max(b_fixed, 0)).astype(np.intp)
        rows[np.arange(n), pick0] = True
    _refine_rows(kin, params, flange, sol, reach, lim, rows, tol_mm)
    if not all_branches:
        bad = ~(reach & lim)[rows.nonzero()]
        more = np.zeros_like(rows)
        more[np.nonzero(rows)[0][bad]] = True
        more &= ~rows
        _refine_rows(kin, params, flange, sol, reach, lim, more, tol_mm)
        rows |= more
    valid = reach & lim
    if not all_branches:
        valid &= rows
    if b_fixed >= 0:
        best = np.full(n, b_fixed)
        ok = np.asarray(valid[:, b_fixed])
    else:
        cost = np.sum((sol - ref[:, None, :]) ** 2, axis=2)
        cost[~valid] = np.inf
        best = np.argmin(cost, axis=1)
        ok = np.asarray(valid.any(axis=1))
    joints = np.where(ok[:, None], sol[np.arange(n), best], ref)
    return K.IKResult(sol, reach, lim, joints, ok, np.where(ok, best, -1).astype(np.int8))


def _nudge_stretched(kin: K.Kinematics, sol: F64, reach: NDArray[np.bool_]) -> None:
    if reach.all():
        return
    sg = 1.0 if kin.a[1] * -kin.d[3] > 0 else -1.0
    side = np.array(
        [sg if (b // 2 % 2 == 0) == (b // 4 == 0) else -sg for b in range(K.N_BRANCHES)]
    )
    far = ~reach
    sol[..., 2] += np.where(far, side * M.STRETCH_NUDGE_RAD, 0.0)


def _refine_rows(
    kin: K.Kinematics,
    params: M.CalibrationParams,
    flange: F64,
    sol: F64,
    reach: NDArray[np.bool_],
    lim: NDArray[np.bool_],
    rows: NDArray[np.bool_],
    tol_mm: float,
) -> None:
    idx = np.nonzero(rows)
    if idx[0].size == 0:
        return
    no_base = M.CalibrationParams(np.zeros(6), params.joints, params.tool)
    r = baseline_refine_ik(kin, no_base, flange[idx[0]], sol[idx], tool=False, tol_mm=tol_mm)
    sol[idx] = r.joints
    reach[idx] = r.ok
    lim[idx] = _within(kin, r.joints)


# --------------------------------------------------------------------------------------------


def timed(fn: Any) -> float:
    t0 = time.perf_counter()
    fn()
    return time.perf_counter() - t0


def realistic(seed: int) -> M.CalibrationParams:
    rng = np.random.default_rng(seed)
    v = np.where(M.IS_ANGLE, math.radians(0.03), 0.15) * rng.normal(size=M.N_PARAMS)
    v[:6] = 0.0
    return M.CalibrationParams.from_vector(v)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer rounds, smaller batches")
    ap.add_argument("--rounds", type=int, default=0, help="timing rounds (default 5, quick 2)")
    args = ap.parse_args()
    rounds = args.rounds or (2 if args.quick else 5)
    n = 10_000 if args.quick else 100_000
    kin = load_model().kinematics
    params = realistic(0)
    rng = np.random.default_rng(1)
    q = rng.uniform(kin.q_min, kin.q_max, size=(n, 6))
    poses = M.fk(kin, params, q)
    # the all-branch variants are 8 times slower: timed on a tenth of the batch
    m = n // 10
    variants = {
        "nominal": lambda: K.ik(kin, poses, near=kin.q_rest),
        "pick": lambda: M.ik(kin, params, poses, all_branches=False),
        "baseline_pick": lambda: baseline_ik(kin, params, poses, all_branches=False),
        "all_branches": lambda: M.ik(kin, params, poses[:m]),
        "baseline_all_branches": lambda: baseline_ik(kin, params, poses[:m]),
    }
    size = {k: (m if "all" in k else n) for k in variants}
    for f in variants.values():
        f()  # warm up
    times: dict[str, list[float]] = {k: [] for k in variants}
    for _ in range(rounds):
        for k, f in variants.items():
            times[k].append(timed(f))
    rate = {k: size[k] / statistics.median(t) for k, t in times.items()}

    def ratio(a: str, b: str) -> float:  # per-round rate ratio a / b, median
        return statistics.median(
            (size[a] / ta) / (size[b] / tb) for ta, tb in zip(times[a], times[b], strict=True)
        )

    out: dict[str, Any] = {k + "_poses_per_s": round(v) for k, v in rate.items()}
    out |= {
        "pick_over_nominal": round(ratio("pick", "nominal"), 3),
        "pick_over_baseline": round(ratio("pick", "baseline_pick"), 2),
        "all_over_baseline": round(ratio("all_branches", "baseline_all_branches"), 2),
    }
    for k in variants:
        print(f"{k:>22}: {rate[k]:>10,.0f} poses/s (median of {rounds}, {size[k]:,} poses)")
    print(
        f"picked branch / nominal closed form {out['pick_over_nominal']:.3f}; picked branch /"
        f" baseline {out['pick_over_baseline']:.2f}; all branches / baseline"
        f" {out['all_over_baseline']:.2f} (medians of the per-round ratios)"
    )
    for name, all_b, k in (("pick", False, n), ("all_branches", True, m)):
        res = M.ik(kin, params, poses[:k], all_branches=all_b)
        old = baseline_ik(kin, params, poses[:k], all_branches=all_b)
        back = M.fk(kin, params, res.joints)
        err = np.linalg.norm(back[:, :3, 3] - poses[:k, :3, 3], axis=1)[res.ok]
        same_b = float(np.mean(res.branch == old.branch))
        same_ok = float(np.mean(res.valid == old.valid))
        out |= {f"{name}_same_branch": same_b, f"{name}_max_err_mm": float(err.max())}
        print(
            f"{name}: ok {res.ok.mean():.4%}, max |FK(IK(T)) - T| {err.max():.2e} mm; same pick"
            f" as the baseline {same_b:.4%}, same masks {same_ok:.4%}"
        )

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
    res_id = I.identify(kin, touches, arts, probe_radius_mm=2.0, noise_mm=0.003)
    t_id = time.perf_counter() - t0
    out |= {
        "plan_s": round(t_plan, 3),
        "identify_s": round(t_id, 3),
        "touches": len(touches),
        "identified": len(res_id.identified),
    }
    print(
        f"plan {len(cands)} candidates -> 40 poses: {t_plan:.2f} s; identify {len(touches)}"
        f" touches, {len(res_id.identified)} parameters: {t_id:.2f} s"
    )
    print(json.dumps(out))


if __name__ == "__main__":
    main()
