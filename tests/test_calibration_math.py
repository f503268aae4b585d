"""The kinematic calibration math (aracmm.calibration), checked synthetically.

A "true" arm is drawn (seeded) with realistic errors (0.15 mm on every length, 0.03 deg on every
angle and joint zero) or as-built ones (1 mm, 0.15 deg, a 0.1 deg J2/J3 tilt, d3 = 7 mm); touches
are made on the TRUE model (refine_ik puts the true ball centre at c + (R + r) n), with probe
noise along the normal and optionally the joint angles rounded to the AR3's steps; the model is
identified from the nominal start and compared with the truth on held-out configurations after
the datum (stage-2 base) fit.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from aracmm import kinematics as K
from aracmm.calibration import identify as I
from aracmm.calibration import model as M
from aracmm.calibration import plan as PL
from aracmm.config import load_model

KIN = load_model().kinematics
R_SPHERE = 12.7  # mm, a 1" reference ball
R_PROBE = 2.0  # mm
BAR_MM = 300.0


def true_params(seed: int, *, as_built: bool = False) -> M.CalibrationParams:
    rng = np.random.default_rng(seed)
    sl, sa = (1.0, 0.15) if as_built else (0.15, 0.03)
    v = np.where(M.IS_ANGLE, math.radians(sa), sl) * rng.normal(size=M.N_PARAMS)
    v[:6] = 0.0  # the base: the world is the artefacts' (datum fit)
    for j in (1, 3, 4, 5, 6):
        v[M.param_index(f"J{j}.dbeta")] = 0.0
    beta = math.radians(0.1) if as_built else math.radians(0.03) * rng.normal()
    v[M.param_index("J2.dbeta")] = beta
    if as_built:
        v[M.param_index("J3.dd")] = 7.0
    for j in range(1, 7):  # backlash: only where a test asks for it (play_deg)
        v[M.param_index(f"J{j}.play")] = 0.0
    return M.CalibrationParams.from_vector(v)


#: half the backlash of each joint (deg): the realistic simulated arm's (docs/simulator.md)
PLAY_DEG = (0.01, 0.01, 0.01, 0.02, 0.02, 0.02)


def with_play(p: M.CalibrationParams, play_deg=PLAY_DEG) -> M.CalibrationParams:
    return p.replace(**{f"J{j + 1}.play": math.radians(v) for j, v in enumerate(play_deg)})


def ballbar_layout() -> tuple[np.ndarray, tuple[tuple[int, int, float], ...]]:
    """Five placements of a 300 mm ball bar across the workspace: 10 spheres, 5 distances."""
    mids = [(350, 0, 80), (300, -150, 250), (300, 150, 250), (350, 0, 220), (330, 0, 250)]
    dirs = [(0, 1, 0), (1, 0, 0.3), (1, 0.5, -0.3), (0, 1, -0.5), (0.3, 0.3, 0.9)]
    centres, bars = [], []
    for k, (m, d) in enumerate(zip(mids, dirs, strict=True)):
        dv = np.array(d, float) / np.linalg.norm(d)
        centres += [np.array(m, float) - dv * BAR_MM / 2, np.array(m, float) + dv * BAR_MM / 2]
        bars.append((2 * k, 2 * k + 1, BAR_MM))
    return np.array(centres), tuple(bars)


@pytest.fixture(scope="module")
def layout():
    centres, bars = ballbar_layout()
    cands = PL.Poses.concat(
        [PL.candidate_poses(KIN, c, R_SPHERE, R_PROBE, artefact=k) for k, c in enumerate(centres)]
    )
    return centres, bars, cands


@pytest.fixture(scope="module")
def selection(layout):
    _, _, cands = layout
    return PL.select_poses(KIN, cands, 60)


def make_touches(
    true: M.CalibrationParams,
    poses: PL.Poses,
    seed: int,
    *,
    noise_mm: float = 0.003,
    quantize: bool = False,
) -> I.Touches:
    """Touches of the TRUE arm: ball centre at c + (R + r + noise) n, joints from refine_ik."""
    rng = np.random.default_rng(seed)
    targets = poses.ball_poses.reshape(-1, 4, 4).copy()
    targets[:, :3, 3] += (noise_mm * rng.normal(size=len(targets)))[:, None] * (
        poses.normals.reshape(-1, 3)
    )
    r = M.refine_ik(KIN, true, targets, poses.joints.reshape(-1, 6))
    assert r.ok.all()
    q = r.joints
    dirs = None
    if true.joints[:, 5].any():  # the joints' play: the steps say q + play * dirs
        dirs = rng.choice([-1.0, 1.0], size=q.shape)
        q = q + true.joints[:, 5] * dirs
    if quantize:
        q = K.steps_to_angles(KIN, K.angles_to_steps(KIN, q))
    return I.Touches(poses.touch_artefacts(), q, dirs)


def heldout(true, params, *, volume=None, n=200, seed=5):
    if volume is None:
        q = I.random_configurations(KIN, n, seed)
    else:
        lo, hi = volume
        qq = I.random_configurations(KIN, 40 * n, seed)
        p = M.ball(KIN, M.CalibrationParams(), qq)
        q = qq[np.all((p > lo) & (p < hi), axis=1)][:n]
        assert q.shape[0] == n
    e = I.heldout_errors(KIN, params, true, q)
    return float(np.sqrt(np.mean(e**2))), float(e.max())


# --------------------------------------------------------------------------------------------
# the model


def test_zero_params_fk_equals_nominal_exactly():
    q = np.random.default_rng(0).uniform(KIN.q_min, KIN.q_max, (500, 6))
    p0 = M.nominal(KIN)
    assert np.array_equal(M.fk(KIN, p0, q), K.fk(KIN, q))
    assert np.array_equal(M.fk(KIN, p0, q, tool=False), K.fk(KIN, q, tool=False))
    assert np.allclose(M.jacobian(KIN, p0, q), K.jacobian(KIN, q), atol=1e-12)


def test_params_round_trip():
    p = true_params(3, as_built=True).replace(**{"base.rz": 1e-3, "base.tx": 0.5})
    assert np.array_equal(M.CalibrationParams.from_vector(p.vector()).vector(), p.vector())
    back = M.CalibrationParams.from_dict(p.to_dict())
    assert np.allclose(back.vector(), p.vector(), rtol=0, atol=1e-15)
    d = p.to_dict()
    assert math.isclose(d["joints"][1]["dbeta_deg"], 0.1)
    assert math.isclose(d["joints"][2]["dd_mm"], 7.0)
    g = M.base_transform(p)
    assert np.allclose(M.base_params_from_transform(g), p.base, atol=1e-15)


def test_ball_jacobian_matches_finite_differences():
    p = true_params(4, as_built=True).replace(**{"base.rx": 0.01, "base.ry": -0.02, "base.rz": 0.3})
    q = np.random.default_rng(1).uniform(KIN.q_min, KIN.q_max, (30, 6))
    jac = M.ball_jacobian(KIN, p, q)
    v = p.vector()
    h = 1e-6
    num = np.empty_like(jac)
    for k in range(M.N_PARAMS):
        e = np.zeros(M.N_PARAMS)
        e[k] = h
        num[:, :, k] = (
            M.ball(KIN, M.CalibrationParams.from_vector(v + e), q)
            - M.ball(KIN, M.CalibrationParams.from_vector(v - e), q)
        ) / (2 * h)
    assert np.abs(jac - num).max() < 1e-5
    # the joints' play: a turn like the zero's, by -dirs (a direction 0: no effect)
    pp = with_play(p)
    dirs = np.random.default_rng(2).choice([-1.0, 0.0, 1.0], size=q.shape)
    jac = M.ball_jacobian(KIN, pp, q, dirs)
    v = pp.vector()
    for k in range(M.N_PARAMS):
        e = np.zeros(M.N_PARAMS)
        e[k] = h
        num[:, :, k] = (
            M.ball(KIN, M.CalibrationParams.from_vector(v + e), q, dirs)
            - M.ball(KIN, M.CalibrationParams.from_vector(v - e), q, dirs)
        ) / (2 * h)
    assert np.abs(jac - num).max() < 1e-5
    play = [M.param_index(f"J{j}.play") for j in range(1, 7)]
    assert np.all(np.abs(jac[:, :, play]).max(axis=1)[dirs == 0] == 0.0)
    assert np.abs(jac[:, :, play]).max() > 100.0  # mm/rad: the columns are not all zero
    # the play puts the joint where a step count of q - play * dirs would without it
    assert np.allclose(
        M.ball(KIN, pp, q, dirs), M.ball(KIN, p, q - pp.joints[:, 5] * dirs), atol=1e-12
    )
    jq = M.jacobian(KIN, p, q)
    for j in range(6):
        e = np.zeros(6)
        e[j] = h
        fd = (M.ball(KIN, p, q + e) - M.ball(KIN, p, q - e)) / (2 * h)
        assert np.abs(jq[:, :3, j] - fd).max() < 1e-5


# --------------------------------------------------------------------------------------------
# IK on the calibrated model


def _check_roundtrip(params, q, *, tol_mm=1e-9):
    poses = M.fk(KIN, params, q)
    res = M.ik(KIN, params, poses, near=q)
    n = q.shape[0]
    sols = res.solutions.reshape(-1, 6)
    back = M.fk(KIN, params, sols).reshape(n, K.N_BRANCHES, 4, 4)
    dp = np.linalg.norm(back[..., :3, 3] - poses[:, None, :3, 3], axis=-1)
    dr = np.linalg.norm(back[..., :3, :3] - poses[:, None, :3, :3], axis=(-1, -2))
    ok = res.valid
    assert np.all(dp[ok] <= tol_mm)
    assert np.all(dr[ok] * KIN.characteristic_length_mm <= 1e-8)
    # away from singularities and limits the configuration itself is found, on its branch
    s = K.singularity(KIN, q)
    margin = np.min(np.minimum(q - KIN.q_min, KIN.q_max - q), axis=1)
    regular = (s.wrist > 0.05) & (s.elbow > 0.05) & (s.shoulder_mm > 20) & (margin > 0.02)
    assert res.ok[regular].all()
    dq = np.abs(res.joints - q)[regular]
    assert np.all(dq < 1e-9)
    return res


def test_ik_every_branch_seeded_batch():
    params = true_params(7, as_built=True)
    q = np.random.default_rng(2).uniform(KIN.q_min, KIN.q_max, (400, 6))
    res = _check_roundtrip(params, q)
    assert res.valid.sum() > 400  # several branches per pose on average
    # every branch index appears among the valid solutions of the batch
    assert set(np.nonzero(res.valid)[1].tolist()) >= {0, 1, 6, 7}
    # a named branch: the same solution as in the all-branch answer
    poses = M.fk(KIN, params, q[:50])
    for b in (0, 7):
        rb = M.ik(KIN, params, poses, branch=K.BRANCH_NAMES[b])
        full = M.ik(KIN, params, poses)
        both = rb.ok & full.valid[:, b]
        assert np.array_equal(rb.ok, full.valid[:, b])
        assert np.allclose(rb.joints[both], full.solutions[both, b], atol=1e-9)
    # the fast path refines only the pick; where it picks the same branch it agrees
    fast = M.ik(KIN, params, M.fk(KIN, params, q), near=KIN.q_rest, all_branches=False)
    full = M.ik(KIN, params, M.fk(KIN, params, q), near=KIN.q_rest)
    same = fast.branch == full.branch
    assert same.mean() > 0.97
    assert np.allclose(fast.joints[same], full.joints[same], atol=1e-9)


@settings(max_examples=25, deadline=None)
@given(
    seed=st.integers(0, 2**31 - 1),
    u=st.lists(st.floats(0.0, 1.0), min_size=6, max_size=6),
    as_built=st.booleans(),
)
def test_ik_roundtrip_property(seed, u, as_built):
    params = true_params(seed, as_built=as_built)
    q = (KIN.q_min + np.array(u) * (KIN.q_max - KIN.q_min))[None]
    _check_roundtrip(params, q)


def test_refine_ik_reports_failure():
    params = true_params(1)
    far = np.eye(4)
    far[:3, 3] = (2000.0, 0.0, 0.0)
    r = M.refine_ik(KIN, params, far[None], KIN.q_rest[None])
    assert not r.ok[0] and r.error_mm[0] > 1.0
    res = M.ik(KIN, params, far[None])
    assert not res.ok[0] and res.branch[0] == -1


# --------------------------------------------------------------------------------------------
# planning and subset selection


def test_candidates_are_reachable_touch_poses(layout):
    centres, _, cands = layout
    assert len(cands) > 500
    q = cands.joints.reshape(-1, 6)
    assert np.all((q >= KIN.q_min) & (q <= KIN.q_max))
    t = K.fk(KIN, q).reshape(-1, 5, 4, 4)
    assert np.allclose(t, cands.ball_poses, atol=1e-9)
    c = centres[cands.artefact][:, None, :]
    dist = np.linalg.norm(cands.ball_poses[..., :3, 3] - c, axis=-1)
    assert np.allclose(dist, R_SPHERE + R_PROBE)
    assert np.allclose(np.linalg.norm(cands.touch_mm - c, axis=-1), R_SPHERE)
    # tilt 0..35 deg: the probe axis (tool z) is within 35 deg of straight down
    z = cands.ball_poses[:, 0, :3, 2]
    assert np.all(-z[:, 2] >= math.cos(math.radians(35.0)) - 1e-12)


def test_subset_drops_the_unidentifiable_combinations(layout):
    _, _, cands = layout
    kept, dropped = PL.observable_parameters(KIN, cands)
    why = dict(dropped)
    assert {"J1.dtheta", "J1.dd"} <= set(why)  # the base gauge
    assert "gauge" in why["J1.dtheta"]
    assert ("J2.dd" in why) != ("J3.dd" in why)  # exactly one of the parallel pair
    assert "parallel" in why.get("J2.dd", why.get("J3.dd", ""))
    assert {"tool.x", "tool.y", "tool.z", "J2.dbeta"} <= set(kept)
    for t in M.JOINT_TERMS:
        assert f"J6.{t}" in why  # the probe is on the J6 axis: the tool offset absorbs link 6
    for j in (1, 3, 4, 5):
        assert f"J{j}.dbeta" in why
    # the probe on the J6 axis: 5 revolute joints for a point, 4 * 5 + 3 - 6 (gauge) = 17,
    # plus the scale the ball bars add on top of the free-centre problem
    assert len(kept) in (17, 18, 19)


def test_selection_is_greedy_d_optimal(layout, selection):
    _, _, cands = layout
    sel = selection
    assert len(sel.poses) == 60 and len(set(sel.index.tolist())) == 60
    assert np.all(np.diff(sel.log_det) > -1e-9)  # information only grows
    assert np.all(np.bincount(sel.poses.artefact, minlength=10) >= 3)
    assert np.isfinite(sel.condition) and sel.o1 > 0
    # better than a random choice of the same size
    rng = np.random.default_rng(0)
    rand = PL.select_poses(
        KIN, cands, 60, names=sel.names, first=rng.choice(len(cands), 60, replace=False)
    )
    assert sel.log_det[-1] > rand.log_det[-1]


# --------------------------------------------------------------------------------------------
# identification


@pytest.mark.parametrize("as_built", [False, True])
def test_identification_meets_the_heldout_target(layout, selection, as_built):
    centres, bars, _ = layout
    true = true_params(11, as_built=as_built)
    touches = make_touches(true, selection.poses, 21, noise_mm=0.004)
    arts = I.Artefacts(np.full(len(centres), R_SPHERE), centres, bars)
    res = I.identify(KIN, touches, arts, probe_radius_mm=R_PROBE, noise_mm=0.004)
    assert res.outliers.size == 0
    assert res.rms_mm < 0.006
    rms, mx = heldout(true, res.params)
    assert rms <= 0.03 and mx <= 0.08, (rms, mx)
    rms0, _ = heldout(true, M.CalibrationParams())
    assert rms0 > 10 * rms
    assert np.all(np.abs(res.bar_errors_mm) < 0.01)
    assert res.condition > 1 and np.all(res.std > 0)
    d = res.to_dict()
    assert d["touches"] == len(touches) and len(d["identified"]) == len(res.identified)


def test_the_joints_play_is_identified_from_the_drive_directions(layout, selection):
    """Touches of an arm with backlash, each joint arriving from either side: given the
    directions, identification finds every joint's play (to a few thousandths of a degree) and
    the model meets the geometric target; without them the play is a bias no term absorbs."""
    centres, bars, _ = layout
    true = with_play(true_params(14))
    touches = make_touches(true, selection.poses, 24, noise_mm=0.004)
    arts = I.Artefacts(np.full(len(centres), R_SPHERE), centres, bars)
    res = I.identify(KIN, touches, arts, probe_radius_mm=R_PROBE, noise_mm=0.004)
    play = np.degrees(res.params.joints[:, 5])
    # J6's play turns the ball about J6's axis, which it is off by a millimetre only: weak
    assert np.allclose(play[:5], PLAY_DEG[:5], atol=0.004), play
    rms, mx = heldout(true, res.params)
    assert rms <= 0.03 and mx <= 0.08, (rms, mx)
    blind = I.Touches(touches.artefact, touches.q)  # the same touches, directions unknown
    res0 = I.identify(
        KIN, blind, arts, probe_radius_mm=R_PROBE, noise_mm=0.004, max_noise_factor=100.0
    )
    assert not res0.params.joints[:, 5].any()  # nothing to tell the play by
    assert res0.rms_mm > 3 * res.rms_mm, (res0.rms_mm, res.rms_mm)


def test_identification_with_step_quantization(layout):
    """The joint readings rounded to whole steps (about 0.03 mm RMS at the tip along the
    normal, ten times the probe's noise): 150 poses bring the working volume within 0.06 mm RMS
    (the 0.03 mm target needs more touches: see docs/calibration.md)."""
    centres, bars, cands = layout
    sel = PL.select_poses(KIN, cands, 150)
    true = true_params(12)
    touches = make_touches(true, sel.poses, 22, noise_mm=0.003, quantize=True)
    arts = I.Artefacts(np.full(len(centres), R_SPHERE), centres, bars)
    res = I.identify(KIN, touches, arts, probe_radius_mm=R_PROBE, noise_mm=0.03)
    volume = (centres.min(axis=0) - 50.0, centres.max(axis=0) + 50.0)
    rms, mx = heldout(true, res.params, volume=volume)
    rms0, _ = heldout(true, M.CalibrationParams(), volume=volume)
    assert rms <= 0.06 and mx <= 0.15, (rms, mx)
    assert rms0 > 5 * rms


def test_covariance_matches_an_independent_computation(layout, selection):
    centres, bars, _ = layout
    true = true_params(13)
    touches = make_touches(true, selection.poses, 23)
    arts = I.Artefacts(np.full(len(centres), R_SPHERE), None, bars)  # no datum: base kept
    res = I.identify(KIN, touches, arts, probe_radius_mm=R_PROBE, noise_mm=0.003)
    # residuals as functions of (identified parameters, centres) by central differences
    idx = [M.param_index(n) for n in res.identified]
    x0 = np.concatenate([res.params.vector()[idx], res.centres_mm.ravel()])
    w = 0.003 / 0.002

    def resid(x):
        v = res.params.vector()
        v[idx] = x[: len(idx)]
        c = x[len(idx) :].reshape(-1, 3)
        p = M.ball(KIN, M.CalibrationParams.from_vector(v), touches.q)
        d = np.linalg.norm(p - c[touches.artefact], axis=1) - (R_SPHERE + R_PROBE)
        b = [w * (np.linalg.norm(c[i] - c[j]) - length) for i, j, length in bars]
        return np.concatenate([d, b])

    r0 = resid(x0)
    jac = np.empty((r0.size, x0.size))
    for k in range(x0.size):
        h = 1e-7 if k < len(idx) and M.IS_ANGLE[idx[k]] else 1e-5
        e = np.zeros(x0.size)
        e[k] = h
        jac[:, k] = (resid(x0 + e) - resid(x0 - e)) / (2 * h)
    dof = r0.size - x0.size
    assert dof == res.dof
    sigma2 = float(r0 @ r0) / dof
    assert math.isclose(math.sqrt(sigma2), res.sigma_mm, rel_tol=1e-6)
    cov = sigma2 * np.linalg.pinv(jac.T @ jac, rcond=1e-15, hermitian=True)
    std = np.sqrt(np.diag(cov))[: len(idx)]
    assert np.allclose(std, res.std, rtol=2e-3)
    assert np.allclose(
        cov[: len(idx), : len(idx)], res.covariance, rtol=2e-2, atol=1e-3 * std.max() ** 2
    )


def test_refuses_too_few_touches(layout, selection):
    centres, bars, _ = layout
    touches = make_touches(true_params(1), selection.poses, 1)
    arts = I.Artefacts(np.full(len(centres), R_SPHERE), centres, bars)
    few = I.Touches(touches.artefact[:3], touches.q[:3])
    with pytest.raises(I.CalibrationError, match="too few touches"):
        I.identify(KIN, few, arts, probe_radius_mm=R_PROBE)
    one_pose = selection.poses.take(np.arange(10))
    t1 = make_touches(true_params(1), one_pose, 1)
    arts1 = I.Artefacts(np.full(len(centres), R_SPHERE))
    with pytest.raises(I.CalibrationError):
        I.identify(KIN, t1, arts1, probe_radius_mm=R_PROBE)


def test_refuses_when_an_artefact_moved(layout, selection):
    centres, bars, _ = layout
    true = true_params(2)
    poses = selection.poses
    touches = make_touches(true, poses, 2)
    # sphere 4 is knocked 0.3 mm sideways half way through its touches
    moved = poses.ball_poses.reshape(-1, 4, 4).copy()
    art = poses.touch_artefacts()
    mine = np.nonzero(art == 4)[0]
    late = mine[mine.size // 2 :]
    moved[late, :3, 3] += (0.3, 0.0, 0.0)
    q = touches.q.copy()
    q[late] = M.refine_ik(KIN, true, moved[late], poses.joints.reshape(-1, 6)[late]).joints
    arts = I.Artefacts(np.full(len(centres), R_SPHERE), centres, bars)
    with pytest.raises(I.CalibrationError, match="sphere 4"):
        I.identify(KIN, I.Touches(art, q), arts, probe_radius_mm=R_PROBE, noise_mm=0.003)


def test_rezero_recovers_the_joint_zeros(layout, selection):
    centres, _, cands = layout
    calibrated = true_params(5)
    shift = np.radians([0.05, -0.04, 0.03, 0.08, -0.06, 0.1])
    v = calibrated.vector()
    for j in range(6):
        v[M.param_index(f"J{j + 1}.dtheta")] += shift[j]
    after_homing = M.CalibrationParams.from_vector(v)
    # a handful of poses on the reference sphere (sphere 0 of the layout), its centre known
    on_ref = np.nonzero(cands.artefact == 0)[0]
    sel = PL.select_poses(KIN, cands.take(on_ref), 6, min_per_artefact=0)
    touches = make_touches(after_homing, sel.poses, 3, noise_mm=0.002)
    r = I.rezero(KIN, calibrated, touches, centres[:1], R_SPHERE, probe_radius_mm=R_PROBE)
    assert np.all(np.abs(r.delta_rad - shift) < np.maximum(4 * r.std_rad, 2e-5))
    assert r.rms_mm < 0.005 < r.rms_before_mm
    assert r.to_dict()["joints"] == [1, 2, 3, 4, 5, 6]
    with pytest.raises(I.CalibrationError, match="too few touches"):
        I.rezero(
            KIN,
            calibrated,
            I.Touches(touches.artefact[:4], touches.q[:4]),
            centres[:1],
            R_SPHERE,
            probe_radius_mm=R_PROBE,
        )


def test_rezero_against_the_calibrations_own_residuals_cancels_unmodelled_effects(
    layout, selection
):
    """Effects the model does not describe (backlash on the side the route leaves it, the
    arm's yield) bias each touch by a repeatable amount: re-zeroing to zero residuals reads
    them as zero shifts, re-zeroing to the residuals the same touches had at calibration time
    cancels them and finds the shift alone."""
    centres, _, cands = layout
    calibrated = true_params(5)
    on_ref = np.nonzero(cands.artefact == 0)[0]
    sel = PL.select_poses(KIN, cands.take(on_ref), 6, min_per_artefact=0)
    rng = np.random.default_rng(17)
    bias = rng.uniform(-0.06, 0.06, 6 * PL.TOUCHES_PER_POSE)  # mm, repeatable per touch

    def touches_of(params: M.CalibrationParams) -> I.Touches:
        targets = sel.poses.ball_poses.reshape(-1, 4, 4).copy()
        targets[:, :3, 3] += bias[:, None] * sel.poses.normals.reshape(-1, 3)
        r = M.refine_ik(KIN, params, targets, sel.poses.joints.reshape(-1, 6))
        assert r.ok.all()
        return I.Touches(np.zeros(len(targets), dtype=np.int64), r.joints)

    at_calibration = touches_of(calibrated)
    p = M.ball(KIN, calibrated, at_calibration.q)
    residuals = np.linalg.norm(p - centres[0], axis=1) - (R_SPHERE + R_PROBE)
    assert np.allclose(residuals, bias, atol=1e-9)
    shift = np.radians([0.04, -0.03, 0.02, 0.05, -0.05])
    v = calibrated.vector()
    for j in range(5):
        v[M.param_index(f"J{j + 1}.dtheta")] += shift[j]
    after_homing = touches_of(M.CalibrationParams.from_vector(v))
    args = (KIN, calibrated, after_homing, centres[:1], R_SPHERE)
    kw = {"probe_radius_mm": R_PROBE, "joints": (0, 1, 2, 3, 4)}
    plain = I.rezero(*args, **kw)
    matched = I.rezero(*args, **kw, target_mm=residuals)
    assert np.allclose(matched.delta_rad, shift, atol=1e-8)
    assert matched.rms_mm < 1e-6
    assert np.abs(plain.delta_rad - shift).max() > 100 * np.abs(matched.delta_rad - shift).max()
    with pytest.raises(I.CalibrationError, match="must repeat the calibration's reference"):
        I.rezero(*args, **kw, target_mm=residuals[:-5])


def test_rezero_weighted_by_the_touches_own_sigma_beats_every_touch_alike(layout, selection):
    """A third of the touches scatter by 0.08 mm (an ordinary touch's step bracket), the rest
    by 0.002 mm (vernier touches): weighted by their sigmas, the zeros come out within their
    reported deviations and several times closer than with every touch alike."""
    centres, _, cands = layout
    calibrated = true_params(5)
    on_ref = np.nonzero(cands.artefact == 0)[0]
    sel = PL.select_poses(KIN, cands.take(on_ref), 6, min_per_artefact=0)
    shift = np.radians([0.04, -0.03, 0.02, 0.05, -0.05])
    v = calibrated.vector()
    for j in range(5):
        v[M.param_index(f"J{j + 1}.dtheta")] += shift[j]
    after = M.CalibrationParams.from_vector(v)
    n = 6 * PL.TOUCHES_PER_POSE
    errs_w, errs_u = [], []
    for seed in range(6):
        rng = np.random.default_rng(100 + seed)
        sigma = np.where(rng.random(n) < 1 / 3, 0.08, 0.002)
        targets = sel.poses.ball_poses.reshape(-1, 4, 4).copy()
        targets[:, :3, 3] += (sigma * rng.normal(size=n))[:, None] * sel.poses.normals.reshape(
            -1, 3
        )
        r = M.refine_ik(KIN, after, targets, sel.poses.joints.reshape(-1, 6))
        assert r.ok.all()
        art = np.zeros(n, dtype=np.int64)
        kw = {"probe_radius_mm": R_PROBE, "joints": (0, 1, 2, 3, 4)}
        args = (KIN, calibrated)
        w = I.rezero(*args, I.Touches(art, r.joints, None, sigma), centres[:1], R_SPHERE, **kw)
        u = I.rezero(*args, I.Touches(art, r.joints), centres[:1], R_SPHERE, **kw)
        assert np.all(np.abs(w.delta_rad - shift) < np.maximum(5 * w.std_rad, 1e-6))
        # the residuals it reports are the unweighted ones, touch by touch
        p = M.ball(KIN, w.params, r.joints)
        raw = np.linalg.norm(p - centres[0], axis=1) - (R_SPHERE + R_PROBE)
        assert np.allclose(w.residuals_mm, raw, atol=1e-9)
        assert w.rms_mm == pytest.approx(float(np.sqrt(np.mean(raw**2))), abs=1e-12)
        errs_w.append(np.abs(w.delta_rad - shift).max())
        errs_u.append(np.abs(u.delta_rad - shift).max())
    assert np.median(errs_u) > 3 * np.median(errs_w)


def test_probe_radius_can_be_fitted_with_ball_bars(layout, selection):
    centres, bars, _ = layout
    true = true_params(11)
    touches = make_touches(true, selection.poses, 21, noise_mm=0.003)
    arts = I.Artefacts(np.full(len(centres), R_SPHERE), centres, bars)
    res = I.identify(
        KIN, touches, arts, probe_radius_mm=R_PROBE + 0.01, fit_probe_radius=True, noise_mm=0.003
    )
    assert abs(res.probe_radius_mm - R_PROBE) < max(4 * res.probe_radius_std_mm, 0.002)
    rms, mx = heldout(true, res.params)
    assert rms <= 0.03 and mx <= 0.08


def test_pose_normals_and_the_calibrated_volume(layout):
    centres, _, cands = layout
    rot = cands.ball_poses[:, 0, :3, :3]
    assert np.allclose(PL.pose_normals(rot), cands.normals, atol=1e-12)
    n = PL.pose_normals(rot)
    assert np.allclose(np.linalg.norm(n, axis=-1), 1.0)
    assert np.allclose(np.einsum("pi,pi->p", n[:, 1], -rot[:, :, 2]), np.cos(np.radians(50)))
    vol = PL.calibrated_volume(centres, margin_mm=30.0, margin_deg=5.0)
    assert vol.contains(centres).all()
    az = np.degrees(np.arctan2(centres[:, 1], centres[:, 0]))
    k = int(np.argmax(az))
    turn = np.radians(az.max() + 6.0 - az[k])  # just past the widest azimuth's margin
    c, s_ = np.cos(turn), np.sin(turn)
    outside = np.array([[c, -s_, 0], [s_, c, 0], [0, 0, 1.0]]) @ centres[k]
    assert not vol.contains(outside)[0]
    turn4 = np.radians(4.0)
    c4, s4 = np.cos(turn4), np.sin(turn4)
    inside = np.array([[c4, -s4, 0], [s4, c4, 0], [0, 0, 1.0]]) @ centres[k]
    assert vol.contains(inside)[0]
    up = centres[np.argmax(centres[:, 2])] + (0, 0, 31.0)
    assert not vol.contains(up)[0]
    assert vol.to_dict()["z_mm"][1] == round(float(centres[:, 2].max()) + 30.0, 1)


# --------------------------------------------------------------------------------------------
# touches weighted by their own brackets


def test_a_touchs_sigma_is_its_brackets_uniform_spread_and_the_probe_noise():
    """Against a Monte Carlo draw: a contact anywhere in a bracket b (uniform) plus the probe's
    normal noise."""
    rng = np.random.default_rng(4)
    b = np.array([0.0, 0.01, 0.08, 0.2])
    noise = 0.002
    draws = rng.uniform(-0.5, 0.5, (200_000, 4)) * b + rng.normal(0.0, noise, (200_000, 4))
    got = I.touch_sigma_mm(b, noise, 0.03)
    assert np.allclose(got, draws.std(axis=0), rtol=0.01)
    assert got[0] == noise  # no bracket: the probe alone
    assert I.touch_sigma_mm([np.nan, 0.1], noise, 0.03)[0] == 0.03  # not known
    with pytest.raises(ValueError):
        I.touch_sigma_mm([-0.1], noise, 0.03)
    with pytest.raises(ValueError):
        I.Touches(np.zeros(2, dtype=np.int64), np.zeros((2, 6)), None, np.array([0.01, 0.0]))


def _bracketed_touches(true, poses, seed):
    """Touches of the TRUE arm whose contacts lie anywhere in a bracket of their own: three
    quarters narrow (a vernier touch, 0.005-0.015 mm), a quarter a whole step event wide
    (0.05-0.2 mm), plus 0.002 mm of probe noise; and those brackets."""
    rng = np.random.default_rng(seed)
    n = poses.normals.reshape(-1, 3).shape[0]
    wide = rng.random(n) < 0.25
    b = np.where(wide, rng.uniform(0.05, 0.2, n), rng.uniform(0.005, 0.015, n))
    err = rng.uniform(-0.5, 0.5, n) * b + rng.normal(0.0, 0.002, n)
    targets = poses.ball_poses.reshape(-1, 4, 4).copy()
    targets[:, :3, 3] += err[:, None] * poses.normals.reshape(-1, 3)
    r = M.refine_ik(KIN, true, targets, poses.joints.reshape(-1, 6))
    assert r.ok.all()
    return r.joints, b, wide


def test_touches_weighted_by_their_brackets_meet_the_target(layout, selection):
    """Wide and narrow brackets mixed: weighted by their own spread the fit keeps every wide
    touch and meets the held-out target; alike, the wide ones read as outliers (refused) or
    cost accuracy."""
    centres, bars, cands = layout
    poses = cands.take(selection.index)
    true = true_params(1)
    q, b, wide = _bracketed_touches(true, poses, 101)
    arts = I.Artefacts(np.full(len(centres), R_SPHERE), centres, bars)
    kw = {"probe_radius_mm": R_PROBE, "noise_mm": 0.03, "prior_mm": 0.5}
    sg = I.touch_sigma_mm(b, 0.002, 0.03)
    res = I.identify(KIN, I.Touches(poses.touch_artefacts(), q, None, sg), arts, **kw)
    assert not wide[res.outliers].any()
    rms, mx = heldout(true, res.params)
    assert rms <= 0.03 and mx <= 0.08, (rms, mx)
    try:
        alike = I.identify(KIN, I.Touches(poses.touch_artefacts(), q), arts, **kw)
    except I.CalibrationError as exc:
        assert "outliers" in str(exc)
    else:
        assert heldout(true, alike.params)[0] > 1.5 * rms
    # the residuals are reported in mm, not weighted: recomputed from the result
    t = I.Touches(poses.touch_artefacts(), q)
    d = np.linalg.norm(M.ball(KIN, res.params, t.q) - res.centres_mm[t.artefact], axis=1)
    assert np.allclose(res.residuals_mm, d - (R_SPHERE + res.probe_radius_mm), atol=1e-9)


def test_touches_whose_sigma_is_the_noise_fit_as_unweighted(layout, selection):
    """Every sigma equal to ``noise_mm``: weights of one, the very same fit as without."""
    centres, bars, cands = layout
    poses = cands.take(selection.index)
    touches = make_touches(true_params(2), poses, 7, noise_mm=0.004)
    arts = I.Artefacts(np.full(len(centres), R_SPHERE), centres, bars)
    kw = {"probe_radius_mm": R_PROBE, "noise_mm": 0.004}
    plain = I.identify(KIN, touches, arts, **kw)
    sg = np.full(len(touches), 0.004)
    same = I.identify(KIN, I.Touches(touches.artefact, touches.q, None, sg), arts, **kw)
    assert np.array_equal(same.estimate, plain.estimate)
    assert same.condition == plain.condition


@pytest.mark.parametrize("true_floor", [0.002, 0.005, 0.012])
def test_the_floor_is_what_the_touches_scatter_beyond_their_brackets(true_floor):
    """Residuals drawn as a contact anywhere in its bracket plus ``true_floor`` of normal
    noise: the fitted floor comes back within a few per cent (4,000 touches), clamped to its
    bounds, brackets not known left out."""
    rng = np.random.default_rng(int(true_floor * 1e4))
    n = 4000
    b = np.where(rng.random(n) < 0.25, rng.uniform(0.05, 0.2, n), rng.uniform(0.005, 0.015, n))
    r = rng.uniform(-0.5, 0.5, n) * b + rng.normal(0.0, true_floor, n)
    got = I.fit_floor_mm(r, b, 0.001, 0.03)
    assert abs(got - true_floor) < 0.08 * true_floor, got
    assert I.fit_floor_mm(r, b, 0.02, 0.03) == 0.02  # clamped below
    assert I.fit_floor_mm(r, b, 0.0005, 0.001) == 0.001  # and above
    b_nan = b.copy()
    b_nan[::2] = np.nan
    r_nan = r.copy()
    r_nan[::2] = 10.0  # wild, but their brackets are not known: left out
    assert abs(I.fit_floor_mm(r_nan, b_nan, 0.001, 0.03) - true_floor) < 0.12 * true_floor
    assert I.fit_floor_mm(r, np.full(n, np.nan), 0.001, 0.03) == 0.03
