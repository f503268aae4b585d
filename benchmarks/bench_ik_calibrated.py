"""Benchmark: IK on a calibrated model (aracmm.calibration.model.ik, the picked branch, 1e5
poses) with the Newton solver of aracmm.calibration.ik_newton against that solver as it was
before its second-order step (commit 3f86f0d, kept below, frozen, as the baseline), in the same
process on the same poses; the nominal closed form for scale.

    python benchmarks/bench_ik_calibrated.py [--quick] [--rounds N]

Rounds are interleaved (each round times the baseline, the candidate and the nominal closed form
once, in turn: the machine is shared); rates are medians over the rounds and the ratio is the
median of the per-round ratios. It checks that the picks, ``ok`` and the masks equal the
baseline's and measures max |FK(IK(T)) - T|. Prints the figures, then one JSON line
(``ik_calibrated_poses_per_s``: the candidate's median rate).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import statistics
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from aracmm import kinematics as K
from aracmm.calibration import identify as I
from aracmm.calibration import model as M
from aracmm.calibration.ik_newton import Chain
from aracmm.config import load_model
from aracmm.kinematics.inverse import run_in_chunks

F64 = NDArray[np.float64]

# --------------------------------------------------------------------------------------------
# the baseline: aracmm/calibration/ik_newton.py as of commit 3f86f0d (docstrings dropped; its
# Chain is the current one, unchanged)


def _chain_frames(ch: Chain, cs: F64) -> tuple[F64, F64, F64]:
    c, s = cs
    m = c.shape[1]
    z = np.empty((6, 3, m))
    o = np.empty((6, 3, m))
    rot = np.zeros((4, 3, m))
    rot[0, 0], rot[0, 1], rot[1, 0], rot[1, 1], rot[2, 2] = c[0], s[0], -s[0], c[0], 1.0
    z[0] = rot[2]
    o[0] = 0.0
    cols = (ch.ct[0] @ rot.reshape(4, -1)).reshape(4, 3, m)
    for i in range(1, 6):
        z[i] = cols[2]
        o[i] = cols[3]
        np.multiply(cols[0], c[i], out=rot[0])
        rot[0] += s[i] * cols[1]
        np.multiply(cols[1], c[i], out=rot[1])
        rot[1] -= s[i] * cols[0]
        rot[2:] = cols[2:]
        # columns of (T Rz) C: new_j = sum_k C[k, j] col_k
        cols = (ch.ct[i] @ rot.reshape(4, -1)).reshape(4, 3, m)
    return cols, z, o


def _turn(cs: F64, q: F64, off: F64, dq: F64) -> F64:
    x2 = dq * dq
    sd = dq * (1.0 - x2 / 6.0 * (1.0 - x2 / 20.0 * (1.0 - x2 / 42.0)))
    cd = 1.0 - x2 / 2.0 * (1.0 - x2 / 12.0 * (1.0 - x2 / 30.0 * (1.0 - x2 / 56.0)))
    out = np.empty_like(cs)
    np.subtract(cs[0] * cd, cs[1] * sd, out=out[0])
    np.add(cs[1] * cd, cs[0] * sd, out=out[1])
    big = np.nonzero(np.abs(dq) >= 0.01)
    if big[0].size:
        t = q[big] + off[big[0], 0] + dq[big]
        out[0][big], out[1][big] = np.cos(t), np.sin(t)
    return out


def _rot_err(r: F64, rd: F64) -> F64:
    v = np.empty((3, r.shape[2]))
    v[0] = np.sum(r[:, 1] * rd[:, 2] - r[:, 2] * rd[:, 1], axis=0)
    v[1] = np.sum(r[:, 2] * rd[:, 0] - r[:, 0] * rd[:, 2], axis=0)
    v[2] = np.sum(r[:, 0] * rd[:, 1] - r[:, 1] * rd[:, 0], axis=0)
    v *= 0.5
    sn = np.sqrt(np.sum(v * v, axis=0))
    cs = 0.5 * (np.sum(r * rd, axis=(0, 1)) - 1.0)
    x2 = sn * sn  # angle / sin(angle) by its series below 0.01 rad (to 1e-18), else arctan2
    scale = 1.0 + x2 * (1.0 / 6.0 + x2 * (3.0 / 40.0 + x2 * (5.0 / 112.0)))
    big = np.nonzero((sn >= 0.01) | (cs <= 0.0))[0]
    if big.size:
        sb = sn[big]
        scale[big] = np.where(sb > 1e-12, np.arctan2(sb, cs[big]) / np.maximum(sb, 1e-300), 1.0)
    v *= scale
    return v


def _cross(a: F64, b: F64) -> F64:
    return np.stack(
        [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]
    )


def _inv3(m: F64) -> F64:
    cof = _cross(m[:, [1, 2, 0]], m[:, [2, 0, 1]])  # (component, row of the inverse, M)
    return cof.transpose(1, 0, 2) / np.sum(m[:, 0] * cof[:, 0], axis=0)


def _mm(a: F64, b: F64) -> F64:
    if b.ndim == 2:
        return a[:, 0] * b[0] + a[:, 1] * b[1] + a[:, 2] * b[2]
    return a[:, 0, None] * b[0] + a[:, 1, None] * b[1] + a[:, 2, None] * b[2]


def _solve6(jac: F64, rhs: F64, u: F64) -> F64:
    w = jac[3:]
    a = jac[:3] + _cross(w, u[:, None])
    ev = rhs[:3] + _cross(rhs[3:], u)
    with np.errstate(divide="ignore", invalid="ignore"):
        dinv = _inv3(w[:, 3:])
        g = _mm(dinv, w[:, :3])
        h = _mm(dinv, rhs[3:])
        x1 = _mm(_inv3(a[:, :3] - _mm(a[:, 3:], g)), ev - _mm(a[:, 3:], h))
    return np.concatenate([x1, h - _mm(g, x1)])


@dataclass
class _Newton:
    idx: NDArray[np.intp]
    tg: F64
    q: F64
    cs: F64
    best: F64
    csb: F64
    err: F64
    lam: F64
    jac: F64
    rhs: F64

    @classmethod
    def start(cls, ch: Chain, idx: NDArray[np.intp], tg: F64, q0: F64) -> _Newton:
        m = idx.size
        th = q0 + ch.off
        cs = np.stack([np.cos(th), np.sin(th)])
        inf, z = np.full(m, np.inf), np.zeros(m)
        return cls(idx, tg, q0, cs, q0.copy(), cs.copy(), inf, z, np.zeros((6, 6, m)), q0 * 0)

    def take(self, sel: Any) -> _Newton:
        return _Newton(*(getattr(self, f)[..., sel] for f in self.__dataclass_fields__))


def _newton(
    ch: Chain,
    st: _Newton,
    its: range,
    length: float,
    tol_mm: float,
    max_iter: int,
    out_q: F64,
    out_err: F64,
) -> _Newton:
    for it in its:
        cols, z, o = _chain_frames(ch, st.cs)
        ep = st.tg[3] - cols[3]
        er = _rot_err(cols[:3], st.tg[:3])
        er *= length
        e = np.sqrt(np.sum(ep * ep, axis=0)) + np.sqrt(np.sum(er * er, axis=0))
        act = st.err > tol_mm
        better = (e < st.err) & act
        rej = act & ~better
        np.copyto(st.err, e, where=better)
        np.copyto(st.best, st.q, where=better)
        np.copyto(st.csb, st.cs, where=better)
        st.lam[better] = 0.0
        any_rej = bool(rej.any())
        if any_rej:
            st.lam[rej] = np.maximum(st.lam[rej] * 10.0, 1e-6)
        keep = st.err > tol_mm
        n_done = keep.size - int(np.count_nonzero(keep))
        if it == max_iter or n_done == keep.size:
            out_q[:, st.idx], out_err[st.idx] = st.best, st.err
            return st.take(slice(0, 0))
        p = cols[3]
        if 8 * n_done >= keep.size:
            done = ~keep
            out_q[:, st.idx[done]], out_err[st.idx[done]] = st.best[:, done], st.err[done]
            st = st.take(keep)
            z, o, p, ep, er, rej = (x[..., keep] for x in (z, o, p, ep, er, rej))
            keep = keep[keep]
            n_done = 0
        # the Jacobian and the error at the new best (the rejected rows keep theirs)
        d = p[None] - o
        jac = np.empty((6, 6, st.idx.size))
        jac[0] = z[:, 1] * d[:, 2] - z[:, 2] * d[:, 1]
        jac[1] = z[:, 2] * d[:, 0] - z[:, 0] * d[:, 2]
        jac[2] = z[:, 0] * d[:, 1] - z[:, 1] * d[:, 0]
        np.multiply(z.transpose(1, 0, 2), length, out=jac[3:])
        rhs = np.concatenate([ep, er])
        if any_rej:
            np.copyto(jac, st.jac, where=rej)
            np.copyto(rhs, st.rhs, where=rej)
        st.jac, st.rhs = jac, rhs
        dq = _solve6(jac, rhs, (o[4] - p) / length)
        if n_done:
            dq[:, ~keep] = 0.0
        big = np.max(np.abs(dq), axis=0)  # NaN where the solve was singular
        singular = ~np.isfinite(big) & (st.lam == 0.0)
        st.lam[singular] = 1e-9  # an exactly singular Jacobian: damp these rows
        damped = np.nonzero((st.lam > 0.0) & keep)[0]
        if damped.size:
            jd = np.transpose(jac[:, :, damped], (2, 0, 1))
            jt = np.swapaxes(jd, 1, 2)
            jtj = jt @ jd
            scale = np.trace(jtj, axis1=1, axis2=2)[:, None, None] / 6.0
            g = jt @ rhs[:, damped].T[..., None]
            a_ = jtj + (st.lam[damped, None, None] * scale) * np.eye(6)
            dq[:, damped] = np.linalg.solve(a_, g)[..., 0].T
            big[damped] = np.max(np.abs(dq[:, damped]), axis=0)
        dq *= np.minimum(1.0, 0.5 / np.maximum(big, 1e-300))
        st.q = st.best + dq
        st.cs = _turn(st.csb, st.best, ch.off, dq)
    done = st.err <= tol_mm
    out_q[:, st.idx[done]], out_err[st.idx[done]] = st.best[:, done], st.err[done]
    return st.take(~done)


#: Newton iterations run chunk by chunk; the few rows still going after them are gathered
#: from every chunk and finished together (a chunk of a few stragglers costs as much per
#: iteration as a full one).
_FIRST_ITERATIONS = 5
#: Rows per chunk: the solver's arrays of a chunk stay in cache.
BASELINE_CHUNK = 4096


def baseline_refine(
    ch: Chain,
    flange: F64,
    pose_of: NDArray[np.intp] | None,
    q0: F64,
    length: float,
    tol_mm: float,
    max_iter: int,
    chunk: int,
) -> tuple[F64, NDArray[np.bool_], F64]:
    n = q0.shape[1]
    out_q = np.empty((6, n))
    out_err = np.empty(n)
    rest: list[_Newton] = []
    first = range(min(_FIRST_ITERATIONS, max_iter + 1))

    def work(s: int, e: int) -> None:
        t = flange[s:e] if pose_of is None else flange[pose_of[s:e]]
        tg = np.ascontiguousarray(np.transpose(t[:, :3, :], (2, 1, 0)))
        st = _Newton.start(ch, np.arange(s, e), tg, q0[:, s:e])
        st = _newton(ch, st, first, length, tol_mm, max_iter, out_q, out_err)
        if st.idx.size:
            rest.append(st)

    run_in_chunks(n, chunk, work)
    if rest:
        late = _Newton(
            *(
                np.concatenate([getattr(r, f) for r in rest], -1)
                for f in _Newton.__dataclass_fields__
            )
        )
        more = range(first.stop, max_iter + 1)

        def finish(s: int, e: int) -> None:
            _newton(ch, late.take(slice(s, e)), more, length, tol_mm, max_iter, out_q, out_err)

        run_in_chunks(late.idx.size, chunk, finish)
    return out_q, out_err <= tol_mm, out_err


@contextlib.contextmanager
def baseline() -> Iterator[None]:
    """Within: aracmm.calibration.model's IK runs on the baseline solver (and its chunk)."""
    saved = M.refine, M.CHUNK
    M.refine, M.CHUNK = baseline_refine, BASELINE_CHUNK  # type: ignore[assignment]
    try:
        yield
    finally:
        M.refine, M.CHUNK = saved


# --------------------------------------------------------------------------------------------


def realistic(seed: int) -> M.CalibrationParams:
    """A seeded calibrated arm: 0.15 mm and 0.03 deg errors on every term (no backlash)."""
    rng = np.random.default_rng(seed)
    v = np.where(M.IS_ANGLE, math.radians(0.03), 0.15) * rng.normal(size=M.N_PARAMS)
    for j in range(1, 7):
        v[M.param_index(f"J{j}.play")] = 0.0
    return M.CalibrationParams.from_vector(v)


def timed(fn: Callable[[], Any]) -> tuple[float, Any]:
    t = time.perf_counter()
    out = fn()
    return time.perf_counter() - t, out


def same(a: K.IKResult, b: K.IKResult) -> bool:
    return bool(
        np.array_equal(a.ok, b.ok)
        and np.array_equal(a.branch, b.branch)
        and np.array_equal(a.reachable, b.reachable)
        and np.array_equal(a.within_limits, b.within_limits)
    )


def roundtrip_mm(kin: K.Kinematics, params: M.CalibrationParams, poses: F64, r: K.IKResult):
    """Max position error (mm) and rotation angle times the characteristic length (mm) of the
    picks that are ok (the angle from the antisymmetric part and the trace of ``R' R^T``)."""
    back = M.fk(kin, params, r.joints[r.ok])
    dp = np.linalg.norm(back[:, :3, 3] - poses[r.ok, :3, 3], axis=1)
    d = back[:, :3, :3] @ np.swapaxes(poses[r.ok, :3, :3], 1, 2)
    sn = np.linalg.norm(d - np.swapaxes(d, 1, 2), axis=(1, 2)) / (2.0 * math.sqrt(2.0))
    ang = np.arctan2(sn, (np.trace(d, axis1=1, axis2=2) - 1.0) / 2.0)
    return float(dp.max()), float(ang.max() * kin.characteristic_length_mm)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="1e4 poses, 3 rounds (smoke test)")
    ap.add_argument("--rounds", type=int, default=7, help="interleaved rounds (default 7)")
    args = ap.parse_args()
    n = 10_000 if args.quick else 100_000
    rounds = 3 if args.quick else args.rounds
    kin = load_model().kinematics
    params = realistic(3)
    poses = K.fk(kin, I.random_configurations(kin, n, 3))  # as bench_calibrate.py's figure
    load0 = os.getloadavg()[0]

    def old() -> K.IKResult:
        with baseline():
            return M.ik(kin, params, poses, all_branches=False)

    def new() -> K.IKResult:
        return M.ik(kin, params, poses, all_branches=False)

    old(), new(), K.ik(kin, poses)  # warm up
    t_old, t_new, t_nom, ratio = [], [], [], []
    for _ in range(rounds):
        a, r_old = timed(old)
        b, r_new = timed(new)
        c, _ = timed(lambda: K.ik(kin, poses))
        t_old.append(a)
        t_new.append(b)
        t_nom.append(c)
        ratio.append(a / b)
    rate_old, rate_new = n / statistics.median(t_old), n / statistics.median(t_new)
    rate_nom = n / statistics.median(t_nom)
    speedup = statistics.median(ratio)
    equal = same(r_old, r_new)
    dp, dr = roundtrip_mm(kin, params, poses, r_new)

    # every branch, on fewer poses (the out-of-reach branches take all 12 iterations)
    m = n // 10
    sub = poses[:m]
    ta, tb, eq_all = [], [], True
    for _ in range(max(3, rounds // 2)):
        with baseline():
            a, ra = timed(lambda: M.ik(kin, params, sub))
        b, rb = timed(lambda: M.ik(kin, params, sub))
        ta.append(a)
        tb.append(b)
        eq_all &= same(ra, rb)
    all_old, all_new = m / statistics.median(ta), m / statistics.median(tb)
    load1 = os.getloadavg()[0]

    print(f"calibrated IK, picked branch, {n:,} poses, medians of {rounds} interleaved rounds")
    print(f"  baseline (3f86f0d): {statistics.median(t_old) * 1e3:8.1f} ms  {rate_old:>10,.0f}/s")
    print(f"  candidate:          {statistics.median(t_new) * 1e3:8.1f} ms  {rate_new:>10,.0f}/s")
    print(f"  ratio (median of rounds): {speedup:.2f}x; candidate / nominal closed form "
          f"({rate_nom:,.0f}/s): {rate_new / rate_nom:.2f}")  # fmt: skip
    print(f"  same picks, ok and masks as the baseline: {equal}; ok {r_new.ok.mean():.4f}; "
          f"max |FK(IK(T)) - T| {dp:.1e} mm, rotation {dr:.1e} rad x L (mm)")  # fmt: skip
    print(f"calibrated IK, every branch, {m:,} poses: baseline {all_old:,.0f}/s, candidate "
          f"{all_new:,.0f}/s ({all_new / all_old:.2f}x); same: {eq_all}")  # fmt: skip
    print(f"load average {load0:.1f} -> {load1:.1f} (2 cores)")
    print(
        json.dumps(
            {
                "ik_calibrated_poses_per_s": round(rate_new),
                "ik_calibrated_baseline_poses_per_s": round(rate_old),
                "ik_calibrated_speedup": round(speedup, 3),
                "ik_calibrated_all_branches_poses_per_s": round(all_new),
                "ik_calibrated_all_branches_baseline_poses_per_s": round(all_old),
                "ik_nominal_poses_per_s": round(rate_nom),
                "ik_calibrated_same_as_baseline": equal and eq_all,
                "ik_calibrated_roundtrip_max_mm": dp,
                "ik_calibrated_roundtrip_rot_max_mm": dr,
                "poses": n,
                "rounds": rounds,
                "load_average": [round(load0, 2), round(load1, 2)],
            }
        )
    )


if __name__ == "__main__":
    main()
