"""The calibrated IK's Newton solver with its second-order step (aracmm.calibration.ik_newton):
the same answers as the solver before it (kept frozen in benchmarks/bench_ik_calibrated.py,
loaded here as the reference), the round trip FK(IK(T)) = T to 1e-9 mm on random calibrated
arms (hypothesis), the second-order term against finite differences, and the iteration it saves.
"""

from __future__ import annotations

import importlib.util
import math
import sys
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from aracmm import kinematics as K
from aracmm.calibration import ik_newton as N
from aracmm.calibration import model as M
from aracmm.config import load_model

KIN = load_model().kinematics
L = KIN.characteristic_length_mm
BENCH = Path(__file__).resolve().parents[1] / "benchmarks" / "bench_ik_calibrated.py"


def _bench():
    spec = importlib.util.spec_from_file_location("bench_ik_calibrated", BENCH)
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod  # its dataclasses look their module up
    spec.loader.exec_module(mod)
    return mod


BENCH_MOD = _bench()


def arm(seed: int, *, scale: float = 1.0, base: bool = True) -> M.CalibrationParams:
    """A seeded calibrated arm: ``scale`` times 0.15 mm and 0.03 deg errors on every term."""
    rng = np.random.default_rng(seed)
    v = scale * np.where(M.IS_ANGLE, math.radians(0.03), 0.15) * rng.normal(size=M.N_PARAMS)
    if not base:
        v[:6] = 0.0
    for j in range(1, 7):
        v[M.param_index(f"J{j}.play")] = 0.0
    return M.CalibrationParams.from_vector(v)


def starts(params: M.CalibrationParams, poses: np.ndarray):
    """Flange targets and every branch's nominal start ``(6, 8 N)`` with the pose of each row,
    as :func:`aracmm.calibration.model.ik` builds them."""
    flange = M._flange_targets(KIN, params, poses, True)
    start = K.ik(KIN, flange, tool=False)
    sol = start.solutions.transpose(1, 2, 0)
    M._nudge_stretched(KIN, sol, start.reachable.T)
    q0 = np.ascontiguousarray(sol.transpose(1, 0, 2).reshape(6, -1))
    return flange, q0, np.tile(np.arange(poses.shape[0]), K.N_BRANCHES)


def rotation_mm(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Angle (rad) of ``b a^T`` times the characteristic length, for ``(M, 3, 3)`` stacks: the
    antisymmetric part gives the sine (exact for small angles), the trace the cosine."""
    d = b @ np.swapaxes(a, 1, 2)
    s = np.linalg.norm(d - np.swapaxes(d, 1, 2), axis=(1, 2)) / (2.0 * math.sqrt(2.0))
    c = (np.trace(d, axis1=1, axis2=2) - 1.0) / 2.0
    return np.arctan2(s, c) * L


def test_same_picks_and_masks_as_the_frozen_solver():
    params = arm(21)
    poses = K.fk(KIN, np.random.default_rng(22).uniform(KIN.q_min, KIN.q_max, (20_000, 6)))
    new = M.ik(KIN, params, poses, all_branches=False)
    with BENCH_MOD.baseline():
        assert M.refine is BENCH_MOD.baseline_refine
        old = M.ik(KIN, params, poses, all_branches=False)
    assert M.refine is N.refine
    assert BENCH_MOD.same(new, old)
    assert 0.95 < new.ok.mean() < 1.0  # some poses out of reach: both must say so
    assert np.abs(new.joints - old.joints)[new.ok].max() < 1e-9
    dp, dr = BENCH_MOD.roundtrip_mm(KIN, params, poses, new)
    assert dp <= 1e-9 and dr <= 1e-9 + 1e-12


def test_every_branch_converges_where_the_frozen_solver_does():
    params = arm(23)
    q = np.random.default_rng(24).uniform(KIN.q_min, KIN.q_max, (4000, 6))
    flange, q0, pose_of = starts(params, M.fk(KIN, params, q))
    args = (L, 1e-9, 12, N.CHUNK)
    qn, okn, en = N.refine(M._chain(KIN, params), flange, pose_of, q0.copy(), *args)
    qo, oko, eo = BENCH_MOD.baseline_refine(M._chain(KIN, params), flange, pose_of, q0, *args)
    assert np.array_equal(okn, oko)
    assert 0.6 < okn.mean() < 0.95  # out-of-reach branches fail in both
    assert np.all(en[okn] <= 1e-9) and np.all(eo[oko] <= 1e-9)
    d = np.abs(M._wrap(KIN, qn) - M._wrap(KIN, qo))[:, okn]
    assert np.minimum(d, 2 * math.pi - d).max() < 1e-8  # the same solutions (near-singular
    # rows are fixed only to ~1e-8 rad by a 1e-9 mm pose)


def test_as_built_arm_converges_at_least_where_the_frozen_solver_does():
    # errors ten times the realistic ones: a few rows that the old solver leaves unfinished
    # after 12 slow iterations (near a singularity) may converge now; none may be lost
    params = arm(25, scale=10.0)
    q = np.random.default_rng(26).uniform(KIN.q_min, KIN.q_max, (3000, 6))
    flange, q0, pose_of = starts(params, M.fk(KIN, params, q))
    args = (L, 1e-9, 12, N.CHUNK)
    _, okn, en = N.refine(M._chain(KIN, params), flange, pose_of, q0.copy(), *args)
    _, oko, _ = BENCH_MOD.baseline_refine(M._chain(KIN, params), flange, pose_of, q0, *args)
    assert not np.any(oko & ~okn)
    assert np.count_nonzero(okn & ~oko) <= 1e-3 * okn.size
    assert np.all(en[okn] <= 1e-9)
    assert okn.mean() > 0.6


def test_the_second_order_step_saves_an_iteration():
    params = arm(27)
    q = np.random.default_rng(28).uniform(KIN.q_min, KIN.q_max, (3000, 6))
    poses = M.fk(KIN, params, q)
    flange = M._flange_targets(KIN, params, poses, True)
    q0 = np.ascontiguousarray(K.ik(KIN, flange, tool=False).joints.T)
    ch = M._chain(KIN, params)
    # two steps from the nominal closed form: converged on almost every row now, on few before
    _, ok2, _ = N.refine(ch, flange, None, q0.copy(), L, 1e-9, 2, N.CHUNK)
    _, old2, _ = BENCH_MOD.baseline_refine(ch, flange, None, q0.copy(), L, 1e-9, 2, N.CHUNK)
    assert ok2.mean() > 0.85
    assert old2.mean() < 0.1
    # and one step: the error is cubic, not quadratic, in the start's (median, mm)
    _, _, e1 = N.refine(ch, flange, None, q0.copy(), L, 1e-9, 1, N.CHUNK)
    _, _, o1 = BENCH_MOD.baseline_refine(ch, flange, None, q0.copy(), L, 1e-9, 1, N.CHUNK)
    assert np.median(e1) < 0.02 * np.median(o1)


def _frames(ch: N.Chain, q: np.ndarray):
    th = q + ch.off
    return N._chain_frames(ch, np.stack([np.cos(th), np.sin(th)]))


def _jacobian(cols: np.ndarray, z: np.ndarray, o: np.ndarray) -> np.ndarray:
    jv = np.cross(z, cols[3][None] - o, axis=1)
    return np.concatenate([jv, z * L], axis=1).transpose(1, 0, 2)  # (rows, joints, M)


def test_second_order_term_matches_finite_differences():
    ch = M._chain(KIN, arm(29, scale=5.0))
    rng = np.random.default_rng(30)
    q = rng.uniform(KIN.q_min, KIN.q_max, (200, 6)).T.copy()
    dq = rng.normal(size=(6, 200))
    cols, z, o = _frames(ch, q)
    jac = _jacobian(cols, z, o)
    h = N._second_order(jac, dq, L)

    def second(eps: float) -> np.ndarray:
        c2, _, _ = _frames(ch, q + eps * dq)
        dp = c2[3] - cols[3]
        dr = N._rot_err(cols[:3], c2[:3]) * L
        lin = np.einsum("ijm,jm->im", jac, dq) * eps
        return (np.concatenate([dp, dr]) - lin) / eps**2

    # steps of +eps and -eps: the third-order terms cancel, the rest is O(eps^2)
    est = 0.5 * (second(1e-3) + second(-1e-3))
    assert np.abs(est - h).max() < 1e-5 * np.abs(h).max()
    assert np.abs(second(1e-3) - h).max() > 1e-3 * np.abs(h).max()  # eps is not too small
    assert np.abs(h).max() > 10.0  # a real term (mm per rad^2 for unit steps)


def test_factors_serve_several_right_hand_sides():
    ch = M._chain(KIN, arm(31))
    rng = np.random.default_rng(32)
    q = rng.uniform(KIN.q_min, KIN.q_max, (300, 6)).T.copy()
    cols, z, o = _frames(ch, q)
    jac = _jacobian(cols, z, o)
    fac = N._factor6(jac, (o[4] - cols[3]) / L)
    jm = jac.transpose(2, 0, 1)
    fine = np.linalg.cond(jm) < 1e4
    assert fine.sum() > 250
    for _ in range(2):
        rhs = rng.normal(size=(6, 300))
        ref = np.linalg.solve(jm, rhs.T[..., None])[..., 0].T
        got = N._apply6(fac, rhs)
        assert np.abs(got - ref)[:, fine].max() < 1e-10 * np.abs(ref)[:, fine].max()
    # the determinants of the wrist block and of the Schur complement multiply to det(J)
    assert np.allclose(fac[5] * fac[6], np.linalg.det(jm), rtol=1e-9)
    inv, det = N._inv3_det(jac[3:, 3:])
    assert np.allclose(det, np.linalg.det(jac[3:, 3:].transpose(2, 0, 1)), rtol=1e-12)
    assert np.allclose(np.einsum("ikm,kjm->ijm", inv, jac[3:, 3:]), np.eye(3)[..., None])


@settings(max_examples=15, deadline=None)
@given(
    seed=st.integers(0, 2**31 - 1),
    scale=st.floats(0.2, 5.0),
    base=st.booleans(),
    all_branches=st.booleans(),
)
def test_roundtrip_on_random_calibrated_arms(seed, scale, base, all_branches):
    params = arm(seed, scale=scale, base=base)
    rng = np.random.default_rng(seed + 1)
    q = rng.uniform(KIN.q_min, KIN.q_max, (50, 6))
    poses = M.fk(KIN, params, q)  # reachable: the calibrated arm made them
    res = M.ik(KIN, params, poses, near=q, all_branches=all_branches)
    if all_branches:
        sol, valid = res.solutions.reshape(-1, 6), res.valid.reshape(-1)
        target = np.repeat(poses, K.N_BRANCHES, axis=0)
    else:
        sol, valid, target = res.joints, res.ok, poses
    back = M.fk(KIN, params, sol[valid])
    dp = np.linalg.norm(back[:, :3, 3] - target[valid, :3, 3], axis=1)
    dr = rotation_mm(target[valid, :3, :3], back[:, :3, :3])
    assert valid.sum() >= 40
    assert dp.max() <= 1e-9
    assert dr.max() <= 1e-9 + 1e-12  # the rotation at the characteristic length, mm
    # regular rows away from the limits: the configuration that made the pose
    s = K.singularity(KIN, q)
    margin = np.min(np.minimum(q - KIN.q_min, KIN.q_max - q), axis=1)
    regular = (s.wrist > 0.05) & (s.elbow > 0.05) & (s.shoulder_mm > 20) & (margin > 0.1)
    assert res.ok[regular].all()
    assert np.abs(res.joints - q)[regular].max(initial=0.0) < 1e-9


@pytest.mark.parametrize("m", [1, 7, 9000])
def test_any_batch_size(m):
    # one row, a few, and more than a chunk: the same answers as the frozen solver
    params = arm(33)
    q = np.random.default_rng(34).uniform(KIN.q_min, KIN.q_max, (m, 6))
    poses = M.fk(KIN, params, q)
    new = M.refine_ik(KIN, params, poses, q + 0.01)
    with BENCH_MOD.baseline():
        old = M.refine_ik(KIN, params, poses, q + 0.01)
    assert np.array_equal(new.ok, old.ok)
    assert np.abs(new.joints - old.joints)[new.ok].max(initial=0.0) < 1e-9
    assert np.all(new.error_mm[new.ok] <= 1e-9)
