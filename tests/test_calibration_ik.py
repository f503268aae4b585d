"""IK on a calibrated model (aracmm.calibration.model.ik / refine_ik and the solver behind them,
aracmm.calibration.ik_newton): the round trip FK(IK(T)) = T to 1e-9 mm on random calibrated arms
and poses, the same picks and masks as the calibrated IK before it was sped up (kept frozen in
benchmarks/bench_calibration_math.py, loaded here as the reference), the fast path's picks
against all_branches=True, rows at singularities and limits, and the solver's pieces against
numpy's own.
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
BENCH = Path(__file__).resolve().parents[1] / "benchmarks" / "bench_calibration_math.py"


def _baseline():
    spec = importlib.util.spec_from_file_location("bench_calibration_math", BENCH)
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod  # its dataclasses look their module up
    spec.loader.exec_module(mod)
    return mod.baseline_ik


BASELINE_IK = _baseline()


def params_of(seed: int, *, as_built: bool = False, base: bool = False) -> M.CalibrationParams:
    """A seeded calibrated arm: realistic (0.15 mm, 0.03 deg) or as-built (1 mm, 0.15 deg, d3
    7 mm) errors on every joint term and the tool; ``base``: a base correction too."""
    rng = np.random.default_rng(seed)
    sl, sa = (1.0, 0.15) if as_built else (0.15, 0.03)
    v = np.where(M.IS_ANGLE, math.radians(sa), sl) * rng.normal(size=M.N_PARAMS)
    if not base:
        v[:6] = 0.0
    for j in range(1, 7):
        v[M.param_index(f"J{j}.play")] = 0.0
    if as_built:
        v[M.param_index("J3.dd")] = 7.0
    return M.CalibrationParams.from_vector(v)


def roundtrip_errors(params, poses, res, all_branches=True):
    """Position (mm) and rotation (mm at the characteristic length) error against ``poses`` of
    every valid branch of ``res`` (``all_branches=False``: of the picks; the other branches
    are then the unrefined nominal starts)."""
    n = poses.shape[0]
    if not all_branches:
        back = M.fk(KIN, params, res.joints)[:, None]
        valid = res.ok[:, None]
    else:
        back = M.fk(KIN, params, res.solutions.reshape(-1, 6)).reshape(n, K.N_BRANCHES, 4, 4)
        valid = res.valid
    dp = np.linalg.norm(back[..., :3, 3] - poses[:, None, :3, 3], axis=-1)
    dr = np.linalg.norm(back[..., :3, :3] - poses[:, None, :3, :3], axis=(-1, -2)) * L
    return dp[valid], dr[valid]


def assert_same_as_baseline(params, poses, *, all_branches, near=None):
    new = M.ik(KIN, params, poses, all_branches=all_branches, near=near)
    old = BASELINE_IK(KIN, params, poses, all_branches=all_branches, near=near)
    assert np.array_equal(new.branch, old.branch)
    assert np.array_equal(new.ok, old.ok)
    assert np.array_equal(new.reachable, old.reachable)
    assert np.array_equal(new.within_limits, old.within_limits)
    both = new.valid & old.valid
    assert np.abs(new.solutions - old.solutions)[both].max(initial=0.0) < 1e-9
    assert np.abs(new.joints - old.joints).max() < 1e-9
    return new


@settings(max_examples=20, deadline=None)
@given(
    seed=st.integers(0, 2**31 - 1),
    as_built=st.booleans(),
    base=st.booleans(),
    all_branches=st.booleans(),
)
def test_roundtrip_1e9_mm_random_arms_and_poses(seed, as_built, base, all_branches):
    params = params_of(seed, as_built=as_built, base=base)
    q = np.random.default_rng(seed + 1).uniform(KIN.q_min, KIN.q_max, (60, 6))
    poses = M.fk(KIN, params, q)
    res = M.ik(KIN, params, poses, near=q, all_branches=all_branches)
    dp, dr = roundtrip_errors(params, poses, res, all_branches)
    assert dp.size >= 50
    assert dp.max() <= 1e-9
    assert dr.max() <= 1e-8
    assert np.all(np.isfinite(res.solutions))
    if as_built:  # the nominal starts can be too far: compared with the baseline elsewhere
        return
    # the configuration that made the pose is found where it is regular (the fast path picks
    # on the nominal starts: away from the limits by more than the calibration moves a joint)
    s = K.singularity(KIN, q)
    margin = np.min(np.minimum(q - KIN.q_min, KIN.q_max - q), axis=1)
    regular = (s.wrist > 0.05) & (s.elbow > 0.05) & (s.shoulder_mm > 20)
    regular &= margin > (0.02 if all_branches else 0.1)
    assert res.ok[regular].all()
    assert np.abs(res.joints - q)[regular].max(initial=0.0) < 1e-9


@pytest.mark.parametrize("as_built", [False, True])
@pytest.mark.parametrize("all_branches", [False, True])
def test_same_picks_and_masks_as_the_baseline(as_built, all_branches):
    params = params_of(3, as_built=as_built, base=True)
    n = 1500 if all_branches else 6000
    q = np.random.default_rng(4).uniform(KIN.q_min, KIN.q_max, (n, 6))
    new = assert_same_as_baseline(params, M.fk(KIN, params, q), all_branches=all_branches)
    assert new.ok.mean() > 0.97


def test_named_branch_and_flange_poses_same_as_the_baseline():
    params = params_of(5)
    q = np.random.default_rng(6).uniform(KIN.q_min, KIN.q_max, (300, 6))
    flange = M.fk(KIN, params, q, tool=False)
    for b in (0, 1, 6, 7):
        for all_b in (False, True):
            new = M.ik(KIN, params, flange, branch=b, tool=False, all_branches=all_b)
            old = BASELINE_IK(KIN, params, flange, branch=b, tool=False, all_branches=all_b)
            assert np.array_equal(new.branch, old.branch)
            assert np.array_equal(new.ok, old.ok)
            assert np.all(new.branch[new.ok] == b)
            assert 0 < new.ok.sum() < 300


def test_fast_path_picks_equal_all_branches():
    params = params_of(8, as_built=True)
    q = np.random.default_rng(9).uniform(KIN.q_min, KIN.q_max, (3000, 6))
    poses = M.fk(KIN, params, q)
    fast = M.ik(KIN, params, poses, all_branches=False)
    full = M.ik(KIN, params, poses, all_branches=True)
    # a pose fails only if every branch fails: the fast path refines them all then
    assert np.array_equal(fast.ok, full.ok)
    same = fast.branch == full.branch
    assert same.mean() > 0.95  # as-built: the calibration moves joints by up to ~10 mrad
    assert np.abs(fast.joints - full.joints)[same].max() < 1e-12
    # where they differ the full pick is the nearer one: the fast path picked on the nominal
    # starts (branch 0 first where no start was valid), whose order the calibration changed
    d = np.nonzero(~same & fast.ok)[0]
    assert d.size
    cost_fast = np.sum((fast.joints[d] - KIN.q_rest) ** 2, axis=1)
    cost_full = np.sum((full.joints[d] - KIN.q_rest) ** 2, axis=1)
    assert np.all(cost_full <= cost_fast + 1e-12)
    assert np.all(full.valid[d, fast.branch[d]])


def _edge_configurations(rng: np.random.Generator) -> np.ndarray:
    """Rows at the wrist singularity (q5 = 0 and nearly), the stretched and folded elbow, the
    wrist centre near the J1 axis, and every joint at each of its limits."""
    base = rng.uniform(KIN.q_min, KIN.q_max, (40, 6))
    rows = []
    for v in (0.0, 1e-7, 1e-4, 1e-2):
        q = base.copy()
        q[:, 4] = v
        rows.append(q)
    for dq3 in (0.0, 1e-6, 1e-3, 0.05):  # elbow: J3 at its straight-arm angle, and near it
        q = base.copy()
        q[:, 2] = -math.pi / 2 - KIN.theta_offset[2] + dq3
        rows.append(q)
    for j in range(6):
        for lim in (KIN.q_min[j], KIN.q_max[j]):
            q = base[:8].copy()
            q[:, j] = lim
            rows.append(q)
    return np.clip(np.concatenate(rows), KIN.q_min, KIN.q_max)


@pytest.mark.parametrize("all_branches", [False, True])
def test_singularities_and_limits_same_as_the_baseline(all_branches):
    params = params_of(11)
    rng = np.random.default_rng(12)
    q = _edge_configurations(rng)
    poses = M.fk(KIN, params, q)
    new = assert_same_as_baseline(params, poses, all_branches=all_branches, near=q)
    dp, dr = roundtrip_errors(params, poses, new, all_branches)
    assert dp.max() <= 1e-9 and dr.max() <= 1e-8
    assert new.ok.mean() > 0.8


def test_shoulder_singularity_and_out_of_reach():
    params = params_of(13)
    # wrist centre on the J1 axis: a flange pose straight above the base, and one out of reach
    q = np.array([[0.3, -0.4, 0.6, 0.0, 0.5, 0.2]])
    top = M.fk(KIN, params, q, tool=False)[0]
    top[:2, 3] = 0.0
    top[:3, :3] = np.eye(3)
    top[2, 3] += 30.0
    far = np.eye(4)
    far[:3, 3] = (2000.0, 0.0, 0.0)
    poses = np.stack([top, far])
    for all_b in (False, True):
        new = M.ik(KIN, params, poses, tool=False, all_branches=all_b)
        old = BASELINE_IK(KIN, params, poses, tool=False, all_branches=all_b)
        assert np.array_equal(new.ok, old.ok) and np.array_equal(new.branch, old.branch)
        assert not new.ok[1] and new.branch[1] == -1
        assert np.all(np.isfinite(new.solutions))


def test_refine_ik_leaves_its_input_alone_and_reports_errors():
    params = params_of(14)
    q = np.random.default_rng(15).uniform(KIN.q_min, KIN.q_max, (500, 6))
    poses = M.fk(KIN, params, q)
    q0 = np.asfortranarray(K.ik(KIN, poses, near=q).joints)  # the nominal solutions
    keep = q0.copy()
    r = M.refine_ik(KIN, params, poses, q0, chunk=64)  # many chunks and stragglers
    assert np.array_equal(q0, keep)
    assert r.joints.shape == (500, 6) and r.joints.flags.c_contiguous
    back = M.fk(KIN, params, r.joints)
    dp = np.linalg.norm(back[:, :3, 3] - poses[:, :3, 3], axis=1)
    assert np.all(dp[r.ok] <= 1e-9) and np.all(r.error_mm[r.ok] <= 1e-9)
    assert r.ok.mean() > 0.95
    one = M.refine_ik(KIN, params, poses[0], q0[0])
    assert np.allclose(one.joints[0], r.joints[0], atol=1e-9)
    with pytest.raises(ValueError, match="q0"):
        M.refine_ik(KIN, params, poses, q0[:3])


# --------------------------------------------------------------------------------------------
# the solver's pieces


def test_turn_matches_numpy_trigonometry():
    rng = np.random.default_rng(16)
    th = rng.uniform(-4.0, 4.0, (6, 400))
    dq = np.concatenate([rng.uniform(-0.5, 0.5, (6, 200)), rng.normal(0, 1e-3, (6, 200))], 1)
    cs = N._turn(np.stack([np.cos(th), np.sin(th)]), th - 0.25, np.full((6, 1), 0.25), dq)
    assert np.abs(cs[0] - np.cos(th + dq)).max() < 1e-15
    assert np.abs(cs[1] - np.sin(th + dq)).max() < 1e-15
    assert (np.abs(dq) >= 0.01).any() and (np.abs(dq) < 0.01).any()  # both paths ran


def _rodrigues(axis: np.ndarray, ang: np.ndarray) -> np.ndarray:
    """``(M, 3, 3)`` rotations by ``ang`` about unit ``axis`` ``(M, 3)``."""
    k = np.zeros((ang.size, 3, 3))
    k[:, 0, 1], k[:, 0, 2], k[:, 1, 2] = -axis[:, 2], axis[:, 1], -axis[:, 0]
    k -= np.swapaxes(k, 1, 2)
    s, c = np.sin(ang)[:, None, None], np.cos(ang)[:, None, None]
    return np.eye(3) + s * k + (1 - c) * (k @ k)


def test_rot_err_is_axis_times_angle():
    rng = np.random.default_rng(17)
    m = 600
    axis = rng.normal(size=(m, 3))
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    ang = np.concatenate([10.0 ** rng.uniform(-10, -2, m // 2), rng.uniform(0.01, 3.0, m // 2)])
    ax = rng.normal(size=(m, 3))
    r = _rodrigues(ax / np.linalg.norm(ax, axis=1, keepdims=True), rng.uniform(0, 3, m))
    rd = _rodrigues(axis, ang) @ r
    v = N._rot_err(np.transpose(r, (2, 1, 0)), np.transpose(rd, (2, 1, 0)))
    assert np.abs(v.T - axis * ang[:, None]).max() < 1e-12


def test_block_solve_matches_numpy_and_flags_singular_wrists():
    params = params_of(18, as_built=True)
    ch = M._chain(KIN, params)
    rng = np.random.default_rng(19)
    q = rng.uniform(KIN.q_min, KIN.q_max, (500, 6)).T.copy()
    q[4, :5] = 0.0  # the wrist singularity: J4 and J6 in line (nearly, on the calibrated arm)
    th = q + ch.off
    cols, z, o = N._chain_frames(ch, np.stack([np.cos(th), np.sin(th)]))
    jv = np.cross(z, cols[3][None] - o, axis=1)
    jac = np.concatenate([jv, z * L], axis=1).transpose(1, 0, 2)  # (rows, joints, M)
    rhs = rng.normal(size=(6, 500))
    dq = N._solve6(jac, rhs, (o[4] - cols[3]) / L)
    ref = np.linalg.solve(jac.transpose(2, 0, 1), rhs.T[..., None])[..., 0].T
    cond = np.linalg.cond(jac.transpose(2, 0, 1))
    fine = cond < 1e4
    assert fine.sum() > 400
    assert np.abs(dq - ref)[:, fine].max() / np.abs(ref)[:, fine].max() < 1e-10
    # a wrist block exactly singular: not finite (the caller damps those rows)
    jac2 = jac[..., :3].copy()
    jac2[3:, 5] = 0.0
    bad = N._solve6(jac2, rhs[:, :3], ((o[4] - cols[3]) / L)[:, :3])
    assert not np.isfinite(bad).all(axis=0).any()
    # the chain's frames are the calibrated FK's (base and tool off)
    fl = M.fk(KIN, M.CalibrationParams(np.zeros(6), params.joints, params.tool), q.T, tool=False)
    assert np.abs(np.transpose(cols, (2, 1, 0)) - fl[:, :3, :]).max() < 1e-9
