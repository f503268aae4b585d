"""The calibration math (aracmm.calibration) against references written here, fast.

Issue 22's mutation testing (tools/mutate.py --module calibration) runs this file first, then
test_calibration_math.py. The references are independent of the code under test: the chain as
explicit products of elementary matrices, Jacobian columns by central differences, a known
perturbation recovered exactly from noise-free synthetic touches, the covariance as
sigma^2 (J^T J)^-1 with J by finite differences, the greedy D-optimal pick by brute force, the
plan file's documented defaults. Every random draw is seeded.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from aracmm import kinematics as K
from aracmm.calibration import identify as I
from aracmm.calibration import model as M
from aracmm.calibration import plan as PL
from aracmm.calibration.planfile import DOC, MIN_POSES, load_plan, parse_plan
from aracmm.config import load_model
from aracmm.errors import ConfigError

KIN = load_model().kinematics
R_SPHERE = 12.7
R_PROBE = 2.0
# four spheres, two ball bars (300 mm and 250 mm centre distances)
CENTRES = np.array([(350, -150, 80), (350, 150, 80), (300, -100, 250), (300, 150, 250)], float)
BARS = ((0, 1, 300.0), (2, 3, 250.0))


def _rx(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[1, 0, 0, 0], [0, c, -s, 0], [0, s, c, 0], [0, 0, 0, 1.0]])


def _ry(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0, s, 0], [0, 1, 0, 0], [-s, 0, c, 0], [0, 0, 0, 1.0]])


def _rz(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0, 0], [s, c, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1.0]])


def _tr(x: float, y: float, z: float) -> np.ndarray:
    t = np.eye(4)
    t[:3, 3] = (x, y, z)
    return t


def chain_reference(
    p: M.CalibrationParams, q: np.ndarray, s: np.ndarray | None = None
) -> list[np.ndarray]:
    """The module docstring's chain, one elementary matrix at a time: the 8 world frames
    (base, 1..6, tool) at one joint vector, each joint last driven in ``s`` (its play)."""
    tx, ty, tz, rx, ry, rz = p.base
    t = _tr(tx, ty, tz) @ _rz(rz) @ _ry(ry) @ _rx(rx)
    out = [t]
    for i in range(6):
        dth, dd, da, dal, dbe, play = p.joints[i]
        qi = q[i] - (0.0 if s is None else play * s[i])
        a_i = (
            _rz(KIN.theta_offset[i] + dth + qi)
            @ _tr(0, 0, KIN.d[i] + dd)
            @ _tr(KIN.a[i] + da, 0, 0)
            @ _rx(KIN.alpha[i] + dal)
            @ _ry(dbe)
        )
        t = t @ a_i
        out.append(t)
    tool = np.array(KIN.flange_T_tool, float)
    tool[:3, 3] += p.tool
    out.append(t @ tool)
    return out


def random_params(seed: int, *, base: bool = True, scale: float = 1.0) -> M.CalibrationParams:
    """Every parameter nonzero (1 mm, 0.5 deg scale); ``base=False`` keeps the base zero."""
    rng = np.random.default_rng(seed)
    v = scale * np.where(M.IS_ANGLE, math.radians(0.5), 1.0) * rng.normal(size=M.N_PARAMS)
    if base:
        v[3:6] = (0.2, -0.3, 0.7)  # rx, ry, rz large enough that a wrong axis shows
    else:
        v[:6] = 0.0
    return M.CalibrationParams.from_vector(v)


def joints(seed: int, n: int) -> np.ndarray:
    return np.random.default_rng(seed).uniform(KIN.q_min, KIN.q_max, (n, 6))


# --------------------------------------------------------------------------------------------
# the model


def test_forward_kinematics_against_explicit_products():
    p = random_params(1)
    q = joints(2, 6)
    frames = M.fk_frames(KIN, p, q)
    links = M.link_transforms(KIN, p, q)
    for n in range(q.shape[0]):
        ref = chain_reference(p, q[n])
        for f in range(8):
            assert np.allclose(frames[n, f], ref[f], atol=1e-10), f
        for i in range(6):
            a_ref = np.linalg.inv(ref[i]) @ ref[i + 1]
            assert np.allclose(links[n, i], a_ref, atol=1e-10), i
    assert np.allclose(M.fk(KIN, p, q), frames[:, 7], atol=1e-10)
    assert np.allclose(M.fk(KIN, p, q, tool=False), frames[:, 6], atol=1e-10)
    assert np.allclose(M.ball(KIN, p, q), frames[:, 7, :3, 3], atol=1e-10)
    assert np.allclose(M.base_transform(p), chain_reference(p, q[0])[0], atol=1e-15)
    tool = M.tool_transform(KIN, p)
    assert np.allclose(tool[:3, 3], np.asarray(KIN.flange_T_tool)[:3, 3] + p.tool)
    assert np.array_equal(tool[:3, :3], np.asarray(KIN.flange_T_tool)[:3, :3])
    # without a base correction fk takes the other branch of its base product
    p0 = random_params(1, base=False)
    assert np.allclose(M.fk(KIN, p0, q), M.fk_frames(KIN, p0, q)[:, 7], atol=1e-10)
    assert np.allclose(M.fk(KIN, p0, q)[0], chain_reference(p0, q[0])[7], atol=1e-10)
    # the joints' play, each joint driven either way (0: the middle of the play)
    s = np.random.default_rng(3).choice([-1.0, 0.0, 1.0], q.shape)
    for n in range(q.shape[0]):
        ref = chain_reference(p, q[n], s[n])
        assert np.allclose(M.fk(KIN, p, q[n : n + 1], dirs=s[n])[0], ref[7], atol=1e-10)
        assert np.allclose(M.ball(KIN, p, q[n : n + 1], s[n])[0], ref[7][:3, 3], atol=1e-10)
    with pytest.raises(ValueError, match=r"\(N, 6\)"):
        M.link_transforms(KIN, p, np.zeros((2, 5)))


def test_base_parameters_round_trip_on_every_axis():
    rng = np.random.default_rng(3)
    for _ in range(20):
        b = np.concatenate(
            [rng.uniform(-50, 50, 3), rng.uniform(-3.0, 3.0, 1), rng.uniform(-1.4, 1.4, 1)]
        )
        b = np.concatenate([b, rng.uniform(-3.0, 3.0, 1)])
        p = M.CalibrationParams(base=b)
        back = M.base_params_from_transform(M.base_transform(p))
        assert np.allclose(back, b, atol=1e-12)


def test_parameter_jacobian_columns_against_finite_differences():
    p = random_params(4)
    q = joints(5, 12)
    jac = M.ball_jacobian(KIN, p, q)
    v = p.vector()
    h = 1e-6
    for k in range(M.N_PARAMS):
        e = np.zeros(M.N_PARAMS)
        e[k] = h
        fd = (
            M.ball(KIN, M.CalibrationParams.from_vector(v + e), q)
            - M.ball(KIN, M.CalibrationParams.from_vector(v - e), q)
        ) / (2 * h)
        assert np.abs(jac[:, :, k] - fd).max() < 1e-5, M.PARAM_NAMES[k]


@pytest.mark.parametrize("tool", [True, False])
def test_joint_jacobian_against_finite_differences(tool):
    p = random_params(6)
    q = joints(7, 8)
    jq = M.jacobian(KIN, p, q, tool=tool)
    h = 1e-6
    for j in range(6):
        e = np.zeros(6)
        e[j] = h
        ta, tb = M.fk(KIN, p, q + e, tool=tool), M.fk(KIN, p, q - e, tool=tool)
        fd_v = (ta[:, :3, 3] - tb[:, :3, 3]) / (2 * h)
        d = ta[:, :3, :3] @ np.swapaxes(tb[:, :3, :3], 1, 2)
        fd_w = np.stack([d[:, 2, 1] - d[:, 1, 2], d[:, 0, 2] - d[:, 2, 0], d[:, 1, 0] - d[:, 0, 1]])
        fd_w = fd_w.T / (4 * h)
        assert np.abs(jq[:, :3, j] - fd_v).max() < 1e-5
        assert np.abs(jq[:, 3:, j] - fd_w).max() < 1e-8


def test_parameters_as_dict_vector_and_by_name():
    v = np.arange(M.N_PARAMS, dtype=float) * 0.01 + 0.005
    p = M.CalibrationParams.from_vector(v)
    assert np.array_equal(p.vector(), v)
    assert np.array_equal(p.base, v[:6]) and np.array_equal(p.tool, v[42:])
    assert np.array_equal(p.joints, v[6:42].reshape(6, 6))
    d = p.to_dict()
    assert d["base_mm"] == pytest.approx(v[:3].tolist())
    assert d["base_deg"] == pytest.approx(np.degrees(v[3:6]).tolist())
    assert d["tool_mm"] == pytest.approx(v[42:].tolist())
    assert len(d["joints"]) == 6
    for i, row in enumerate(d["joints"]):
        dth, dd, da, dal, dbe, play = v[6 + 6 * i : 12 + 6 * i]
        assert row == pytest.approx(
            {
                "dtheta_deg": math.degrees(dth),
                "dd_mm": dd,
                "da_mm": da,
                "dalpha_deg": math.degrees(dal),
                "dbeta_deg": math.degrees(dbe),
                "play_deg": math.degrees(play),
            }
        )
    assert np.allclose(M.CalibrationParams.from_dict(d).vector(), v, atol=1e-15)
    # missing keys are zero; a joints table must have all six
    only = M.CalibrationParams.from_dict({"tool_mm": [1.0, 2.0, 3.0]})
    assert np.array_equal(only.tool, [1.0, 2.0, 3.0]) and not only.base.any()
    part = M.CalibrationParams.from_dict({"joints": [{"dd_mm": 1.0}] * 6})
    assert np.array_equal(part.joints[:, 1], np.ones(6))
    assert part.joints[:, [0, 2, 3, 4, 5]].sum() == 0
    with pytest.raises(ValueError, match="6 joints"):
        M.CalibrationParams.from_dict({"joints": [{}] * 5})
    assert M.CalibrationParams().is_nominal and M.nominal(KIN).is_nominal
    assert not M.CalibrationParams().replace(**{"tool.z": 1e-9}).is_nominal
    r = M.CalibrationParams().replace(**{"J3.dd": 7.0, "J2__dbeta": 0.1})
    assert r.joints[2, 1] == 7.0 and r.joints[1, 4] == 0.1 and r.vector().sum() == 7.1
    assert M.param_index("base.tx") == 0 and M.param_index("J1.dtheta") == 6
    assert M.param_index("J6.dbeta") == 40 and M.param_index("J6.play") == 41
    assert M.param_index("tool.z") == 44
    assert int(M.IS_ANGLE.sum()) == 3 + 6 * 4
    with pytest.raises(ValueError, match="unknown calibration parameter"):
        M.param_index("J7.dd")
    with pytest.raises(ValueError, match="shape"):
        M.CalibrationParams.from_vector(np.zeros(38))
    with pytest.raises(ValueError, match="shape"):
        M.CalibrationParams(tool=np.zeros(4))
    with pytest.raises(ValueError, match="NaN"):
        M.CalibrationParams(base=np.array([0, 0, 0, 0, 0, np.nan]))


# --------------------------------------------------------------------------------------------
# IK on the calibrated model


def test_refine_ik_error_is_position_plus_rotation_at_the_characteristic_length():
    p = random_params(8)
    q = joints(9, 5)
    poses = M.fk(KIN, p, q)
    length = KIN.characteristic_length_mm
    # max_iter = 0: the error of the start itself. A start exactly on the pose: zero
    r0 = M.refine_ik(KIN, p, poses, q, max_iter=0)
    assert np.all(r0.error_mm < 1e-9) and r0.ok.all()
    # the flange target turned by known angles about its own z axis, and shifted by 0.3 mm
    flange = M.fk(KIN, p, q, tool=False)
    for ang in (0.01, 0.4, 2.5):
        moved = flange @ _rz(ang)
        moved[:, :3, 3] += (0.3, 0.0, 0.0)
        r = M.refine_ik(KIN, p, moved, q, max_iter=0, tool=False)
        assert np.allclose(r.error_mm, 0.3 + ang * length, rtol=1e-9), ang
        assert not r.ok.any()
    # from a start 0.05 rad off, Newton gets there (joints wrapped like the nominal IK)
    start = q + 0.05
    r = M.refine_ik(KIN, p, poses, start)
    assert r.ok.all() and np.all(r.error_mm <= 1e-9)
    assert np.allclose(M.fk(KIN, p, r.joints), poses, atol=1e-9)
    # a start a turn away on J1, J4 and J6 reaches the same pose: the joints come back
    # wrapped into each joint's window [wrap_low, wrap_low + 2 pi)
    turned = q + 2 * math.pi * np.array([1, 0, 0, -1, 0, 1])
    rw = M.refine_ik(KIN, p, poses, turned)
    assert rw.ok.all() and np.allclose(rw.joints, q, atol=1e-9)
    assert np.all((rw.joints >= KIN.wrap_low) & (rw.joints < KIN.wrap_low + 2 * math.pi))
    # flange poses with tool=False; one pose as (4, 4)
    fl = M.fk(KIN, p, q, tool=False)
    rf = M.refine_ik(KIN, p, fl[0], start[0], tool=False)
    assert rf.ok[0] and np.allclose(M.fk(KIN, p, rf.joints, tool=False)[0], fl[0], atol=1e-9)
    with pytest.raises(ValueError, match=r"q0 \(N, 6\)"):
        M.refine_ik(KIN, p, poses, q[:2])


def test_calibrated_ik_branches_and_refusals():
    p = random_params(10, scale=0.3)
    q = np.random.default_rng(11).uniform(KIN.q_min + 0.3, KIN.q_max - 0.3, (30, 6))
    poses = M.fk(KIN, p, q)
    res = M.ik(KIN, p, poses, near=q)
    assert res.ok.all()
    back = M.fk(KIN, p, res.joints)
    assert np.allclose(back, poses, atol=1e-8)
    # every valid branch solution is a solution, and inside the limits
    sols = res.solutions[res.valid]
    assert np.all((sols >= KIN.q_min - 1e-9) & (sols <= KIN.q_max + 1e-9))
    rows = np.nonzero(res.valid)[0]
    assert np.allclose(M.fk(KIN, p, sols), poses[rows], atol=1e-8)
    # the pick is the valid branch nearest to `near`
    cost = np.sum((res.solutions - q[:, None]) ** 2, axis=2)
    cost[~res.valid] = np.inf
    assert np.array_equal(res.branch, np.argmin(cost, axis=1))
    # a branch by index and by name; one pose as (4, 4)
    b = int(res.branch[0])
    one = M.ik(KIN, p, poses[0], branch=b)
    named = M.ik(KIN, p, poses[0], branch=K.BRANCH_NAMES[b])
    assert one.ok[0] and named.ok[0] and one.branch[0] == b
    assert np.allclose(one.joints[0], res.joints[0], atol=1e-9)
    assert np.allclose(named.joints[0], res.joints[0], atol=1e-9)
    for bad in (8, -1):
        with pytest.raises(ValueError, match="branch index"):
            M.ik(KIN, p, poses, branch=bad)
    with pytest.raises(ValueError, match="NaN"):
        M.ik(KIN, p, np.full((1, 4, 4), np.nan))
    with pytest.raises(ValueError, match=r"\(N, 4, 4\)"):
        M.ik(KIN, p, np.zeros((2, 3, 4)))
    # out of reach: not ok, branch -1, joints the reference
    far = np.eye(4)
    far[:3, 3] = (3000.0, 0.0, 0.0)
    r = M.ik(KIN, p, far, near=KIN.q_rest, all_branches=False)
    assert not r.ok[0] and r.branch[0] == -1 and np.array_equal(r.joints[0], KIN.q_rest)
    # the fast path (only the pick refined) gives the same joints where it picks the same
    fast = M.ik(KIN, p, poses, near=q, all_branches=False)
    assert fast.ok.all()
    assert np.allclose(M.fk(KIN, p, fast.joints), poses, atol=1e-8)
    # tool=False takes flange poses
    fl = M.ik(KIN, p, M.fk(KIN, p, q, tool=False), near=q, tool=False)
    assert fl.ok.all() and np.allclose(fl.joints, res.joints, atol=1e-8)


def test_calibrated_ik_reaches_beyond_the_nominal_reach():
    """A calibrated arm a few mm longer reaches points the nominal one cannot: the start on
    the stretched elbow is bent (STRETCH_NUDGE_RAD) and Newton finds the pose."""
    p = M.CalibrationParams().replace(**{"J2.da": 3.0})
    # the arm stretched out: J3 such that the nominal elbow is straight
    sing = K.singularity(KIN, KIN.q_rest[None])
    assert sing.elbow.shape == (1,)
    best = None
    for j3 in np.linspace(KIN.q_min[2], KIN.q_max[2], 4001):
        qq = KIN.q_rest.copy()
        qq[2] = j3
        e = float(K.singularity(KIN, qq[None]).elbow[0])
        if best is None or e < best[0]:
            best = (e, qq)
    assert best is not None
    q = best[1]
    target = M.fk(KIN, p, q[None])
    nominal = K.ik(KIN, target)
    assert not nominal.ok[0]  # the nominal arm is too short
    r = M.ik(KIN, p, target, near=q)
    assert r.ok[0]
    assert np.allclose(M.fk(KIN, p, r.joints), target, atol=1e-8)


# --------------------------------------------------------------------------------------------
# identification


@pytest.fixture(scope="module")
def cands():
    return PL.Poses.concat(
        [PL.candidate_poses(KIN, c, R_SPHERE, R_PROBE, artefact=k) for k, c in enumerate(CENTRES)]
    )


@pytest.fixture(scope="module")
def sel(cands):
    return PL.select_poses(KIN, cands, 30)


def true_model(sel, seed: int = 1, *, base=(0.0,) * 6) -> M.CalibrationParams:
    """A perturbation of the observable parameters (J2.dbeta left zero: with it d2 and d3
    separate weakly and the split between them is ill-determined)."""
    rng = np.random.default_rng(seed)
    v = np.zeros(M.N_PARAMS)
    idx = [M.param_index(n) for n in sel.names if n != "J2.dbeta"]
    v[idx] = np.where(M.IS_ANGLE[idx], 1e-3, 0.3) * rng.normal(size=len(idx))
    v[:6] = base
    return M.CalibrationParams.from_vector(v)


def touches_of(true, poses, *, noise_mm=0.0, seed=0, probe=R_PROBE, shift=None):
    rng = np.random.default_rng(seed)
    targets = poses.ball_poses.reshape(-1, 4, 4).copy()
    n = poses.normals.reshape(-1, 3)
    # ball centre at c + (R + r + noise) n
    targets[:, :3, 3] += ((probe - R_PROBE) + noise_mm * rng.normal(size=len(targets)))[:, None] * n
    if shift is not None:
        targets[:, :3, 3] += shift
    r = M.refine_ik(KIN, true, targets, poses.joints.reshape(-1, 6))
    assert r.ok.all()
    return I.Touches(poses.touch_artefacts(), r.joints)


def test_identify_recovers_a_known_perturbation_from_noise_free_touches(sel):
    base = (1.5, -0.8, 0.4, 0.002, -0.001, 0.01)
    true = true_model(sel, base=base)
    world = (M.base_transform(true) @ np.c_[CENTRES, np.ones(4)].T).T[:, :3]
    # the poses' targets are around CENTRES in the base frame; the spheres stand at `world`
    t = touches_of(M.CalibrationParams(np.zeros(6), true.joints, true.tool), sel.poses)
    arts = I.Artefacts(np.full(4, R_SPHERE), world, BARS)
    # the candidates: the parameters perturbed (the others would only re-split the same motion)
    want = tuple(n for n in sel.names if n != "J2.dbeta")
    res = I.identify(KIN, t, arts, probe_radius_mm=R_PROBE, noise_mm=0.003, candidates=want)
    assert res.identified == want
    idx = [M.param_index(n) for n in res.identified]
    assert np.allclose(res.estimate, true.vector()[idx], atol=1e-7)
    assert np.allclose(res.params.vector(), true.vector(), atol=1e-7)
    assert np.allclose(res.centres_mm, world, atol=1e-7)
    assert res.rms_mm < 1e-8 and res.max_mm < 1e-8 and res.sigma_mm < 1e-8
    assert np.all(np.abs(res.residuals_mm) < 1e-8) and res.residuals_mm.shape == (len(t),)
    assert res.outliers.size == 0 and res.datum_rms_mm < 1e-7
    assert np.all(np.abs(res.bar_errors_mm) < 1e-7) and res.bar_errors_mm.shape == (2,)
    assert res.dof == len(t) + len(BARS) - (len(res.identified) + 12)
    assert res.probe_radius_mm == R_PROBE and res.probe_radius_std_mm == 0.0
    assert res.condition > 1 and np.isfinite(res.condition)
    assert res.dropped == ()
    # to_dict: angles in degrees, lengths in mm
    d = res.to_dict()
    for row, n, e, s in zip(d["identified"], res.identified, res.estimate, res.std, strict=True):
        ang = M.IS_ANGLE[M.param_index(n)]
        assert row["name"] == n and row["unit"] == ("deg" if ang else "mm")
        assert row["estimate"] == pytest.approx(math.degrees(e) if ang else e)
        assert row["std"] == pytest.approx(math.degrees(s) if ang else s)
    assert d["touches"] == len(t) and d["dof"] == res.dof and d["outliers"] == []
    assert d["rms_mm"] == res.rms_mm and d["condition"] == res.condition
    assert d["centres_mm"] == res.centres_mm.tolist()
    assert [x["name"] for x in d["dropped"]] == [n for n, _ in res.dropped]
    # without a datum the base stays as started; the model agrees up to a rigid motion
    free = I.identify(
        KIN, t, I.Artefacts(np.full(4, R_SPHERE), None, BARS), probe_radius_mm=2.0, candidates=want
    )
    assert not free.params.base.any() and math.isnan(free.datum_rms_mm)
    q = I.random_configurations(KIN, 50, 3)
    assert I.heldout_errors(KIN, free.params, true, q, align=True).max() < 1e-6
    assert I.heldout_errors(KIN, free.params, true, q).max() > 0.5


def test_identify_fits_the_probe_radius(sel):
    true = true_model(sel, 2)
    t = touches_of(true, sel.poses, probe=2.0)
    arts = I.Artefacts(np.full(4, R_SPHERE), CENTRES, BARS)
    res = I.identify(KIN, t, arts, probe_radius_mm=2.04, fit_probe_radius=True)
    assert abs(res.probe_radius_mm - 2.0) < 1e-7 and res.probe_radius_std_mm >= 0.0
    assert res.rms_mm < 1e-8
    assert res.dof == len(t) + 2 - (len(res.identified) + 12 + 1)


def _fd_jacobian(fun, x0, idx_angle):
    r0 = fun(x0)
    jac = np.empty((r0.size, x0.size))
    for k in range(x0.size):
        h = 1e-7 if idx_angle[k] else 1e-5
        e = np.zeros(x0.size)
        e[k] = h
        jac[:, k] = (fun(x0 + e) - fun(x0 - e)) / (2 * h)
    return r0, jac


@pytest.mark.parametrize("prior_mm", [None, 0.05])
def test_covariance_is_sigma2_inverse_information(sel, prior_mm):
    noise = 0.003
    true = true_model(sel, 3)
    t = touches_of(true, sel.poses, noise_mm=noise, seed=4)
    arts = I.Artefacts(np.full(4, R_SPHERE), None, BARS)
    res = I.identify(KIN, t, arts, probe_radius_mm=R_PROBE, noise_mm=noise, prior_mm=prior_mm)
    idx = [M.param_index(n) for n in res.identified]
    k = len(idx)
    x0 = np.concatenate([res.params.vector()[idx], res.centres_mm.ravel()])
    w_bar = noise / 0.002
    length = KIN.characteristic_length_mm
    sig_prior = (
        np.array([prior_mm / length if M.IS_ANGLE[i] else prior_mm for i in idx])
        if (prior_mm)
        else None
    )

    def resid(x):
        v = res.params.vector()
        v[idx] = x[:k]
        c = x[k:].reshape(-1, 3)
        p = M.ball(KIN, M.CalibrationParams.from_vector(v), t.q)
        d = np.linalg.norm(p - c[t.artefact], axis=1) - (R_SPHERE + R_PROBE)
        b = [w_bar * (np.linalg.norm(c[i] - c[j]) - length_) for i, j, length_ in BARS]
        pr = [] if sig_prior is None else noise / sig_prior * x[:k]
        return np.concatenate([d, b, pr])

    r0, jac = _fd_jacobian(resid, x0, [M.IS_ANGLE[i] for i in idx] + [False] * 12)
    dof = r0.size - x0.size
    assert dof == res.dof
    sigma2 = float(r0 @ r0) / dof
    assert math.isclose(math.sqrt(sigma2), res.sigma_mm, rel_tol=1e-5)
    cov = sigma2 * np.linalg.pinv(jac.T @ jac, rcond=1e-15, hermitian=True)
    std = np.sqrt(np.diag(cov))
    assert np.allclose(std[:k], res.std, rtol=3e-3)
    assert np.allclose(std[k:].reshape(-1, 3), res.centre_std_mm, rtol=3e-3)
    assert np.allclose(cov[:k, :k], res.covariance, rtol=3e-2, atol=1e-3 * std[:k].max() ** 2)
    # the estimate is the least-squares optimum: the gradient J^T r vanishes
    g = jac.T @ r0
    assert np.abs(g).max() < 1e-6 * np.abs(jac).max() * np.sqrt(r0 @ r0)
    s_ = np.linalg.svd(jac * np.r_[I.param_scales(KIN, res.identified), np.ones(12)], 0, 0)
    assert math.isclose(res.condition, s_[0] / s_[-1], rel_tol=1e-3)
    if prior_mm is not None:
        # a prior far stronger than the touches pins every estimate near zero
        tight = I.identify(
            KIN,
            t,
            arts,
            probe_radius_mm=R_PROBE,
            noise_mm=noise,
            prior_mm=1e-6,
            max_noise_factor=1e9,
            max_outlier_fraction=1.0,
        )
        assert np.abs(tight.estimate * I.param_scales(KIN, tight.identified)).max() < 1e-3


def test_outliers_are_left_out_and_too_many_refused(sel):
    true = true_model(sel, 5)
    t = touches_of(true, sel.poses, noise_mm=0.003, seed=6)
    arts = I.Artefacts(np.full(4, R_SPHERE), CENTRES, BARS)
    clean = I.identify(KIN, t, arts, probe_radius_mm=R_PROBE, noise_mm=0.003)
    # one touch 0.2 mm long along its normal (~70 sigma): an outlier, left out of the fit
    bad = 17
    n = sel.poses.normals.reshape(-1, 3)[bad]
    pose = sel.poses.ball_poses.reshape(-1, 4, 4)[bad].copy()
    pose[:3, 3] += 0.2 * n
    q = t.q.copy()
    q[bad] = M.refine_ik(KIN, true, pose[None], q[bad][None]).joints[0]
    one = I.identify(KIN, I.Touches(t.artefact, q), arts, probe_radius_mm=R_PROBE, noise_mm=0.003)
    assert one.outliers.tolist() == [bad]
    assert abs(one.residuals_mm[bad]) > 0.15
    assert one.dof == clean.dof - 1
    assert np.allclose(one.estimate, clean.estimate, atol=5 * clean.std + 1e-9)
    keep = np.ones(len(t), dtype=bool)
    keep[bad] = False
    assert one.rms_mm == pytest.approx(float(np.sqrt(np.mean(one.residuals_mm[keep] ** 2))))
    assert one.max_mm == pytest.approx(float(np.abs(one.residuals_mm[keep]).max()))
    assert one.max_mm < 0.05
    # 10 of 150 touches on sphere 2 long by 0.2 mm: more than 5 %, refused naming sphere 2
    many = np.nonzero(t.artefact == 2)[0][:10]
    q2 = t.q.copy()
    poses = sel.poses.ball_poses.reshape(-1, 4, 4)[many].copy()
    poses[:, :3, 3] += 0.2 * sel.poses.normals.reshape(-1, 3)[many]
    q2[many] = M.refine_ik(KIN, true, poses, q2[many]).joints
    with pytest.raises(I.CalibrationError, match=r"10 of 150 touches are outliers.*sphere 2"):
        I.identify(KIN, I.Touches(t.artefact, q2), arts, probe_radius_mm=R_PROBE, noise_mm=0.003)
    # allowed with a larger outlier fraction
    ok = I.identify(
        KIN,
        I.Touches(t.artefact, q2),
        arts,
        probe_radius_mm=R_PROBE,
        noise_mm=0.003,
        max_outlier_fraction=0.1,
    )
    assert sorted(ok.outliers.tolist()) == sorted(many.tolist())


def test_identify_refusals(sel):
    true = true_model(sel, 7)
    t = touches_of(true, sel.poses)
    arts = I.Artefacts(np.full(4, R_SPHERE), CENTRES, BARS)
    # touches scattering 0.02 mm where 0.003 mm is expected: refused
    noisy = touches_of(true, sel.poses, noise_mm=0.02, seed=8)
    with pytest.raises(I.CalibrationError, match=r"scatter 0\.0\d+ mm about the model"):
        I.identify(KIN, noisy, arts, probe_radius_mm=R_PROBE, noise_mm=0.003)
    assert I.identify(KIN, noisy, arts, probe_radius_mm=R_PROBE, noise_mm=0.02).outliers.size < 8
    with pytest.raises(I.CalibrationError, match="ill-conditioned"):
        I.identify(KIN, t, arts, probe_radius_mm=R_PROBE, max_condition=10.0)
    with pytest.raises(ValueError, match=r"0\.\.2"):
        I.identify(KIN, t, I.Artefacts(np.full(3, R_SPHERE)), probe_radius_mm=R_PROBE)
    # a sphere with 3 touches: refused, naming it
    keep = np.ones(len(t), dtype=bool)
    keep[np.nonzero(t.artefact == 1)[0][3:]] = False
    few = I.Touches(t.artefact[keep], t.q[keep])
    with pytest.raises(I.CalibrationError, match="sphere 1 has 3"):
        I.identify(KIN, few, arts, probe_radius_mm=R_PROBE)
    # 4 per sphere (16 touches) for 31 unknowns
    keep = np.concatenate([np.nonzero(t.artefact == k)[0][:4] for k in range(4)])
    with pytest.raises(I.CalibrationError, match="16 touches for"):
        I.identify(KIN, I.Touches(t.artefact[keep], t.q[keep]), arts, probe_radius_mm=R_PROBE)


def test_touches_and_artefacts_are_checked():
    with pytest.raises(ValueError, match="2 artefact indices for 3"):
        I.Touches(np.zeros(2), np.zeros((3, 6)))
    assert len(I.Touches(np.zeros(3), np.zeros((3, 6)))) == 3
    with pytest.raises(ValueError, match="2 nominal centres for 3"):
        I.Artefacts(np.ones(3), np.zeros((2, 3)))
    for bar in ((0, 0, 1.0), (0, 3, 1.0), (-1, 1, 1.0)):
        with pytest.raises(ValueError, match="two different spheres"):
            I.Artefacts(np.ones(3), None, (bar,))
    a = I.Artefacts(np.ones(3), None, ((0, 2, 5), (2, 0, 6)))
    assert a.count == 3 and a.bars == ((0, 2, 5.0), (2, 0, 6.0))


def test_parameter_scales():
    s = I.param_scales(KIN, ("J2.dd", "J2.dtheta", "tool.x", "base.rz"))
    length = KIN.characteristic_length_mm
    assert s.tolist() == [1.0, length, 1.0, length]


def test_subset_selection_on_a_matrix_with_known_redundancies():
    rng = np.random.default_rng(8)
    a, b, c = rng.normal(size=(3, 40))
    nuis = rng.normal(size=(40, 2))
    # columns: a, b, a + b (redundant), 0 (no effect), c, nuisance[:, 0] (in the nuisance span)
    jac = np.column_stack([a, b, a + b, np.zeros(40), c, nuis[:, 0]])
    names = ("J2.da", "J4.dd", "J3.da", "J5.dalpha", "tool.x", "J4.da")
    kept, dropped = I.select_subset(jac, names, nuisance=nuis)
    # preference: tool.x first, then J2..J4 in PREFERENCE order: J2.da, J3.da kept, J4.dd is
    # a + b - a: dropped (J4.dd comes after J3.da in PREFERENCE)
    assert [names[k] for k in kept] == ["J2.da", "J3.da", "tool.x"]
    why = dict(dropped)
    assert set(why) == {"J4.dd", "J5.dalpha", "J4.da"}
    assert why["J5.dalpha"] == "no effect on the ball centre in these configurations"
    assert why["J4.dd"].startswith("indistinguishable from a combination of kept parameters")
    assert "J2.da" in why["J4.dd"] and "J3.da" in why["J4.dd"]
    assert "tool.x" not in why["J4.dd"]
    # without the nuisance, its column is kept
    kept2, _ = I.select_subset(jac, names)
    assert [names[k] for k in kept2] == ["J2.da", "J3.da", "tool.x", "J4.da"]
    # a tiny but independent column is kept at rel_tol 1e-9, dropped at 1e-3
    tiny = np.column_stack([a, 1e-6 * b])
    assert I.select_subset(tiny, ("J2.da", "J3.da"))[0] == [0, 1]
    assert I.select_subset(tiny, ("J2.da", "J3.da"), rel_tol=1e-3)[0] == [0]
    # the hints of the structural redundancies, and the J6 / dbeta wording
    j = np.column_stack([a, a, b, b, c, c])
    nm = ("J2.dd", "J3.dd", "tool.y", "J6.da", "J2.dbeta", "J4.dbeta")
    kept3, dropped3 = I.select_subset(j, nm)
    assert [nm[k] for k in kept3] == ["J3.dd", "tool.y", "J2.dbeta"]
    why3 = dict(dropped3)
    assert "only their sum is identifiable" in why3["J2.dd"]
    assert why3["J6.da"].startswith("the last link's terms only move the ball like the tool")
    assert why3["J4.dbeta"].startswith("beta is redundant where consecutive axes")
    assert "+1 J2.dbeta" in why3["J4.dbeta"]


def test_rezero_recovers_a_known_shift_exactly(sel):
    calibrated = true_model(sel, 9)
    on_ref = sel.poses.take(np.nonzero(sel.poses.artefact == 0)[0][:6])
    assert len(on_ref) >= 4
    shift = np.radians([0.05, -0.04, 0.03, 0.08, -0.06, 0.1])
    v = calibrated.vector()
    for j in range(6):
        v[M.param_index(f"J{j + 1}.dtheta")] += shift[j]
    after = M.CalibrationParams.from_vector(v)
    t = touches_of(after, on_ref)
    t = I.Touches(np.zeros(len(t), dtype=np.int64), t.q)
    r = I.rezero(KIN, calibrated, t, CENTRES[:1], R_SPHERE, probe_radius_mm=R_PROBE)
    assert np.allclose(r.delta_rad, shift, atol=1e-10)
    assert np.allclose(r.params.vector(), v, atol=1e-10)
    assert r.rms_mm < 1e-9 and r.rms_before_mm > 0.1 and r.joints == (0, 1, 2, 3, 4, 5)
    assert np.all(r.std_rad < 1e-9) and r.condition >= 1
    d = r.to_dict()
    assert d["joints"] == [1, 2, 3, 4, 5, 6]
    assert d["delta_deg"] == pytest.approx(np.degrees(shift).tolist(), abs=1e-8)
    assert d["rms_mm"] == r.rms_mm and d["rms_before_mm"] == r.rms_before_mm
    # rms before: the shifted touches measured on the calibrated model
    p = M.ball(KIN, calibrated, t.q)
    before = np.linalg.norm(p - CENTRES[0], axis=1) - (R_SPHERE + R_PROBE)
    assert r.rms_before_mm == pytest.approx(float(np.sqrt(np.mean(before**2))), rel=1e-12)
    # touches on two spheres, a radius each (an array); and on four with one radius for all
    two = sel.poses.take(np.nonzero(sel.poses.artefact <= 1)[0][:8])
    t2 = touches_of(after, two)
    r2 = I.rezero(KIN, calibrated, t2, CENTRES[:2], [R_SPHERE, R_SPHERE], probe_radius_mm=2.0)
    assert np.allclose(r2.delta_rad, shift, atol=1e-10)
    t4 = touches_of(after, sel.poses.take(np.arange(12)))
    r4 = I.rezero(KIN, calibrated, t4, CENTRES, R_SPHERE, probe_radius_mm=R_PROBE)
    assert np.allclose(r4.delta_rad, shift, atol=1e-10)
    # a subset of joints; the others stay
    r3 = I.rezero(KIN, calibrated, t, CENTRES[:1], R_SPHERE, probe_radius_mm=R_PROBE, joints=[1])
    assert r3.delta_rad.shape == (1,) and r3.rms_mm > 1e-3
    j2 = M.param_index("J2.dtheta")
    assert np.array_equal(np.delete(r3.params.vector(), j2), np.delete(calibrated.vector(), j2))
    # with noise the standard deviation is the least-squares one (sigma^2 (J^T J)^-1)
    tn = touches_of(after, on_ref, noise_mm=0.002, seed=3)
    tn = I.Touches(np.zeros(len(tn), dtype=np.int64), tn.q)
    rn = I.rezero(KIN, calibrated, tn, CENTRES[:1], R_SPHERE, probe_radius_mm=R_PROBE)

    def fun(x):
        w = calibrated.vector()
        for j in range(6):
            w[M.param_index(f"J{j + 1}.dtheta")] += x[j]
        pp = M.ball(KIN, M.CalibrationParams.from_vector(w), tn.q)
        return np.linalg.norm(pp - CENTRES[0], axis=1) - (R_SPHERE + R_PROBE)

    r0, jac = _fd_jacobian(fun, rn.delta_rad, [True] * 6)
    s2 = float(r0 @ r0) / (r0.size - 6)
    std = np.sqrt(np.diag(s2 * np.linalg.inv(jac.T @ jac)))
    assert np.allclose(rn.std_rad, std, rtol=1e-3)
    assert rn.rms_mm == pytest.approx(float(np.sqrt(np.mean(r0**2))), rel=1e-6)
    sv = np.linalg.svd(jac, compute_uv=False)
    assert rn.condition == pytest.approx(sv[0] / sv[-1], rel=1e-3)
    # refusals: too few touches; the same orientation only (J1..J6 not separable)
    with pytest.raises(I.CalibrationError, match="too few touches to re-zero 6 joints: 7"):
        I.rezero(KIN, calibrated, I.Touches(t.artefact[:7], t.q[:7]), CENTRES[:1], R_SPHERE,
                 probe_radius_mm=R_PROBE)  # fmt: skip
    with pytest.raises(I.CalibrationError, match="do not separate"):
        I.rezero(KIN, calibrated, I.Touches(t.artefact[:10], t.q[:10]), CENTRES[:1], R_SPHERE,
                 probe_radius_mm=R_PROBE, max_condition=1.0)  # fmt: skip
    # a target residual per touch: the touches as they are then read as no shift at all
    meas = np.linalg.norm(M.ball(KIN, calibrated, t.q) - CENTRES[0], axis=1) - (R_SPHERE + 2.0)
    rt = I.rezero(KIN, calibrated, t, CENTRES[:1], R_SPHERE, probe_radius_mm=R_PROBE,
                  target_mm=meas)  # fmt: skip
    assert np.abs(rt.delta_rad).max() < 1e-10 and rt.rms_before_mm < 1e-9


def test_heldout_errors_and_random_configurations():
    q = I.random_configurations(KIN, 300, 4, margin_rad=0.1)
    assert q.shape == (300, 6)
    assert np.all(q >= KIN.q_min + 0.1) and np.all(q <= KIN.q_max - 0.1)
    assert np.array_equal(q, I.random_configurations(KIN, 300, 4, margin_rad=0.1))
    p = random_params(12, base=False)
    moved = p.replace(**{"base.tx": 2.0, "base.rz": 0.01})
    e = I.heldout_errors(KIN, moved, p, q)
    ref = np.linalg.norm(M.ball(KIN, moved, q) - M.ball(KIN, p, q), axis=1)
    assert np.allclose(e, ref, atol=1e-12) and e.max() > 1.9
    assert I.heldout_errors(KIN, moved, p, q, align=True).max() < 1e-9


# --------------------------------------------------------------------------------------------
# planning


def test_pose_normals_geometry():
    rot = M.fk(KIN, M.CalibrationParams(), joints(13, 7))[:, :3, :3]
    for ring in (50.0, 30.0):
        n = PL.pose_normals(rot, ring)
        assert n.shape == (7, 5, 3)
        assert np.allclose(n[:, 0], -rot[:, :, 2])
        assert np.allclose(np.linalg.norm(n, axis=-1), 1.0)
        cosines = np.einsum("pki,pi->pk", n[:, 1:], n[:, 0])
        assert np.allclose(cosines, math.cos(math.radians(ring)))
        # towards tool x, y, -x, -y in that order
        for k, (axis, sign) in enumerate(((0, 1), (1, 1), (0, -1), (1, -1)), start=1):
            side = np.einsum("pi,pi->p", n[:, k], rot[:, :, axis]) * sign
            assert np.allclose(side, math.sin(math.radians(ring)))


def test_candidate_poses_are_what_the_docstring_says(cands):
    c0 = PL.candidate_poses(KIN, CENTRES[0], R_SPHERE, R_PROBE, artefact=3)
    assert len(c0) > 50 and np.all(c0.artefact == 3)
    assert len(cands) == sum(len(PL.candidate_poses(KIN, c, R_SPHERE, R_PROBE)) for c in CENTRES)
    tilts = np.degrees(c0.tilt_rad)
    assert set(np.round(tilts, 9)) <= {0.0, 12.0, 24.0, 35.0}
    assert np.all(c0.azimuth_rad[tilts == 0] == 0.0)
    k = c0.azimuth_rad / (2 * math.pi / 8)
    assert np.allclose(k, np.round(k)) and set(np.round(k).astype(int)) <= set(range(8))
    assert set(np.round(np.degrees(c0.spin_rad), 9)) <= {-120.0, -60.0, 0.0, 60.0, 120.0}
    # several tilts, azimuths and spins are present
    assert len(set(np.round(tilts))) >= 3 and len(set(np.round(k))) >= 4
    assert len(set(np.round(np.degrees(c0.spin_rad)))) >= 3
    q = c0.joints
    margin = math.radians(5.0)
    assert np.all((q >= KIN.q_min + margin) & (q <= KIN.q_max - margin))
    assert np.all(np.ptp(q, axis=1).max(axis=1) < math.radians(60.0))
    cond = K.inverse_condition(KIN, q.reshape(-1, 6)).reshape(-1, 5).min(axis=1)
    assert np.allclose(cond, c0.conditioning) and np.all(cond >= 0.02)
    # the joints are the named branch's IK of the ball poses, at c + (R + r) n
    t = K.fk(KIN, q.reshape(-1, 6)).reshape(-1, 5, 4, 4)
    assert np.allclose(t, c0.ball_poses, atol=1e-9)
    assert np.allclose(c0.ball_poses[..., :3, 3], CENTRES[0] + (R_SPHERE + R_PROBE) * c0.normals)
    assert np.allclose(c0.touch_mm, CENTRES[0] + R_SPHERE * c0.normals)
    assert np.allclose(c0.normals, PL.pose_normals(c0.ball_poses[:, 0, :3, :3]))
    # probe axis: tilt from straight down towards the azimuth
    z = c0.ball_poses[:, 0, :3, 2]
    assert np.allclose(-z[:, 2], np.cos(c0.tilt_rad))
    horiz = np.stack([np.cos(c0.azimuth_rad), np.sin(c0.azimuth_rad)], axis=1)
    assert np.allclose(z[:, :2], np.sin(c0.tilt_rad)[:, None] * horiz, atol=1e-12)
    for i in range(len(c0)):
        sols = K.ik(KIN, c0.ball_poses[i]).solutions[:, c0.branch[i]]
        assert np.allclose(sols, q[i], atol=1e-9)
    # the filters: a larger margin or conditioning keeps fewer, none at all 0
    tight = PL.candidate_poses(KIN, CENTRES[0], R_SPHERE, R_PROBE, margin_deg=20.0)
    loose = PL.candidate_poses(KIN, CENTRES[0], R_SPHERE, R_PROBE, margin_deg=0.0)
    assert len(tight) < len(c0) < len(loose)
    strict = PL.candidate_poses(KIN, CENTRES[0], R_SPHERE, R_PROBE, min_conditioning=0.1)
    assert 0 < len(strict) < len(c0) and np.all(strict.conditioning >= 0.1)
    one = PL.candidate_poses(KIN, CENTRES[0], R_SPHERE, R_PROBE, tilts_deg=(24.0,), azimuths=3,
                             spins_deg=(0.0,))  # fmt: skip
    assert set(np.round(np.degrees(one.azimuth_rad), 9)) <= {0.0, 120.0, 240.0}
    assert len(one) >= 1 and np.all(one.spin_rad == 0.0)


def test_poses_take_and_concat(cands):
    a = cands.take([0, 5])
    b = cands.take([7])
    both = PL.Poses.concat([a, b])
    assert len(both) == 3
    assert np.array_equal(both.joints, cands.joints[[0, 5, 7]])
    assert np.array_equal(both.touch_artefacts(), np.repeat(cands.artefact[[0, 5, 7]], 5))


def _eliminated_information(kin, cand, names):
    """sum over spheres of A - B C^-1 B^T, built row by row from the full Jacobian."""
    idx = [M.param_index(n) for n in names]
    q = cand.joints.reshape(-1, 6)
    jb = M.ball_jacobian(kin, M.CalibrationParams(), q)[:, :, idx]
    jb = jb * I.param_scales(kin, names)
    nrm = cand.normals.reshape(-1, 3)
    jp = np.einsum("mi,mik->mk", nrm, jb)
    art = cand.touch_artefacts()
    total = np.zeros((len(idx), len(idx)))
    for s in np.unique(art):
        rows = art == s
        full = np.column_stack([jp[rows], -nrm[rows]])
        # eliminate the centre: project the parameter columns off the centre's span
        qc, _ = np.linalg.qr(full[:, len(idx) :])
        a = full[:, : len(idx)]
        a = a - qc @ (qc.T @ a)
        total += a.T @ a
    return total


def test_pose_selection_is_greedy_d_optimal_by_brute_force(cands, sel):
    names = sel.names
    k = len(names)
    # the final information and its figures
    # (a ridge of 1e-9 times the candidates' mean information keeps log det finite)
    ridge = 1e-9 * float(np.mean(np.trace(_pose_information(KIN, cands, names), axis1=1, axis2=2)))
    info = _eliminated_information(KIN, sel.poses, names)
    ev = np.linalg.eigvalsh(info)
    assert sel.log_det[-1] == pytest.approx(float(np.sum(np.log(ev + ridge))) / k, abs=1e-6)
    assert sel.condition == pytest.approx(math.sqrt(ev[-1] / ev[0]), rel=1e-3)
    o1 = float(np.exp(np.mean(np.log(np.sqrt(ev))))) / math.sqrt(5 * len(sel.poses))
    assert sel.o1 == pytest.approx(o1, rel=1e-3)
    assert sel.log_det.shape == (30,) and np.all(np.diff(sel.log_det) > -1e-9)
    assert sel.names == PL.observable_parameters(KIN, cands)[0]
    assert np.array_equal(sel.poses.joints, cands.joints[sel.index])
    # every sphere has at least 3 poses, picked before any sphere gets more
    counts = np.bincount(sel.poses.artefact, minlength=4)
    assert np.all(counts >= 3) and counts.sum() == 30
    early = np.bincount(sel.poses.artefact[:12], minlength=4)
    assert np.all(early == 3)
    # the pick after the forced ones: the candidate whose addition gives the largest log det
    chosen = list(sel.index[:12])
    rest = [i for i in range(len(cands)) if i not in chosen]
    scores = []
    for i in rest:
        inf = _eliminated_information(KIN, cands.take(chosen + [i]), names)
        scores.append(np.linalg.slogdet(inf + ridge * np.eye(k))[1])
    assert rest[int(np.argmax(scores))] == sel.index[12]
    # forced first picks and the min_per_artefact policy
    forced = PL.select_poses(KIN, cands, 8, first=[3, 2], min_per_artefact=0, names=names)
    assert forced.index[:2].tolist() == [3, 2] and len(forced.poses) == 8
    single = PL.select_poses(KIN, cands, 1, min_per_artefact=0, names=names)
    assert len(single.poses) == 1 and single.log_det.shape == (1,)
    lone = PL.select_poses(KIN, cands, 4, min_per_artefact=1, names=names)
    assert sorted(lone.poses.artefact.tolist()) == [0, 1, 2, 3]
    for bad in (0, len(cands) + 1):
        with pytest.raises(ValueError, match="cannot choose"):
            PL.select_poses(KIN, cands, bad, names=names)


def _pose_information(kin, cand, names):
    """Per candidate pose: A = J_p^T J_p of its 5 touches (scaled columns)."""
    idx = [M.param_index(n) for n in names]
    jb = M.ball_jacobian(kin, M.CalibrationParams(), cand.joints.reshape(-1, 6))[:, :, idx]
    jp = np.einsum("mi,mik->mk", cand.normals.reshape(-1, 3), jb * I.param_scales(kin, names))
    jp = jp.reshape(len(cand), 5, -1)
    return np.einsum("pti,ptj->pij", jp, jp)


def test_observable_parameters_match_identify_at_nominal(cands):
    kept, dropped = PL.observable_parameters(KIN, cands)
    assert set(kept) | {n for n, _ in dropped} == set(I.DEFAULT_CANDIDATES)
    assert {"J1.dtheta", "J1.dd"} <= {n for n, _ in dropped}
    assert {"tool.x", "tool.y", "tool.z", "J2.dbeta"} <= set(kept)
    only = PL.observable_parameters(KIN, cands, candidates=("tool.x", "J6.da", "J2.da"))
    assert only[0] == ("tool.x", "J2.da") and [n for n, _ in only[1]] == ["J6.da"]


def test_calibrated_volume():
    c = np.array([[300.0, 0.0, 50.0], [0.0, 200.0, 150.0], [100.0, 100.0, 100.0]])
    v = PL.calibrated_volume(c, margin_mm=10.0, margin_deg=2.0)
    assert v.azimuth_deg == pytest.approx((-2.0, 92.0))
    assert v.radius_mm == pytest.approx((math.hypot(100, 100) - 10.0, 310.0))
    assert v.z_mm == pytest.approx((40.0, 160.0))
    assert PL.calibrated_volume(c, margin_mm=500.0).radius_mm[0] == 0.0
    inside = v.contains(c)
    assert inside.all()
    edge = np.array(
        [
            [310.0, 0.0, 100.0],  # on the outer radius: inside
            [310.1, 0.0, 100.0],
            [200.0, 0.0, 160.0],  # on the top
            [200.0, 0.0, 160.1],
            [200.0, 0.0, 39.9],
            [50.0, 50.0, 100.0],  # inside the inner radius
        ]
    )
    assert v.contains(edge).tolist() == [True, False, True, False, False, False]
    back = np.array([[200 * math.cos(math.radians(-2.5)), 200 * math.sin(math.radians(-2.5)), 99]])
    assert not v.contains(back)[0]
    assert v.contains(back @ np.diag([1, -1, 1]))[0]
    d = PL.calibrated_volume(c, margin_mm=10.06).to_dict()
    assert d["z_mm"] == [39.9, 160.1] and d["radius_mm"][1] == 310.1
    assert set(d) == {"azimuth_deg", "radius_mm", "z_mm"}


# --------------------------------------------------------------------------------------------
# the plan file


def _plan_data():
    return {
        "poses": 20,
        "heldout": 3,
        "datum": True,
        "touch_speed_mm_s": 2.5,
        "seed": 9,
        "sphere": [
            {"name": "ref", "center_mm": [1.0, 2.0, 3.0], "diameter_mm": 25.0},
            {"name": "a", "center_mm": [4.0, 5.0, 6.0], "diameter_mm": 15.0, "reference": True},
            {"name": "b", "center_mm": [7.0, 8.0, 9.0], "diameter_mm": 15.0},
        ],
        "bar": [{"a": "b", "b": "a", "length_mm": 200.0}, {"a": "ref", "b": "b", "length_mm": 9}],
    }


def test_plan_file_values_and_defaults():
    p = parse_plan(_plan_data(), "p.toml")
    assert (p.poses, p.heldout, p.datum, p.touch_speed_mm_s, p.seed) == (20, 3, True, 2.5, 9)
    assert [a.name for a in p.artefacts] == ["ref", "a", "b"]
    assert [(b.a, b.b, b.length_mm) for b in p.bars] == [(2, 1, 200.0), (0, 2, 9.0)]
    assert p.centers.tolist() == [[1.0, 2.0, 3.0], [4.0, 5.0, 6.0], [7.0, 8.0, 9.0]]
    assert p.radii.tolist() == [12.5, 7.5, 7.5] and p.reference == 1 and p.source == "p.toml"
    d = {"sphere": [{"name": "x", "center_mm": [0, 0, 0], "diameter_mm": 10}]}
    q = parse_plan(d, "q.toml")
    assert (q.poses, q.heldout, q.datum, q.touch_speed_mm_s, q.seed) == (48, 12, False, 5.0, 1)
    assert q.bars == () and q.reference == 0 and not q.artefacts[0].reference
    ex = load_plan(DOC)
    assert ex.poses == 48 and ex.datum and ex.artefacts[ex.reference].name == "ref"
    assert len(ex.bars) >= 1


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (lambda d: d.update(poses=MIN_POSES - 1), "poses"),
        (lambda d: d.update(heldout=0), "heldout"),
        (lambda d: d.update(touch_speed_mm_s=0.0), "touch_speed_mm_s"),
        (lambda d: d.update(seed=-1), "seed"),
        (lambda d: d.update(colour="red"), "colour"),
        (lambda d: d.update(sphere=[]), "at least one"),
        (lambda d: d.update(sphere={"name": "x"}), "at least one"),
        (lambda d: d["sphere"].append("ref"), r"sphere\[4\]: must be a table"),
        (lambda d: d["sphere"].append(dict(d["sphere"][0])), "'ref' is used twice"),
        (lambda d: d["sphere"][1].pop("center_mm"), "center_mm"),
        (lambda d: d["sphere"][1].update(diameter_mm=0.5), "diameter_mm"),
        (lambda d: d["sphere"][1].update(size=1), "size"),
        (lambda d: d.update(bar={"a": "ref"}), r"\[\[bar\]\]"),
        (lambda d: d["bar"].append(3), r"bar\[3\]: must be a table"),
        (lambda d: d["bar"][0].update(a="nope"), "no \\[\\[sphere\\]\\] is named 'nope'"),
        (lambda d: d["bar"][0].update(b="b"), "two different spheres"),
        (lambda d: d["bar"][1].update(length_mm=0.5), "length_mm"),
    ],
)
def test_plan_file_refusals(edit, message):
    d = _plan_data()
    edit(d)
    with pytest.raises(ConfigError, match=message):
        parse_plan(d, "p.toml")


@pytest.mark.parametrize(("lift_mm", "datum"), [(3.0, True), (1.0, False)])
def test_the_datum_needs_centres_off_a_line(sel, lift_mm, datum):
    """The base is set from the centres only when they span more than 1 mm off their best
    line (second singular value of the centred positions): 1.64 mm with the last sphere lifted
    3 mm, 0.55 mm with it lifted 1 mm."""
    centres = np.array([(300, -150, 150), (300, -50, 150), (300, 50, 150), (300, 150, 150)], float)
    centres[3, 2] += lift_mm
    spread = np.linalg.svd(centres - centres.mean(axis=0), compute_uv=False)[1]
    assert (spread > 1.0) == datum and spread < 2.0
    cand = PL.Poses.concat(
        [PL.candidate_poses(KIN, c, R_SPHERE, R_PROBE, artefact=k) for k, c in enumerate(centres)]
    )
    want = tuple(n for n in sel.names if n != "J2.dbeta")
    pick = PL.select_poses(KIN, cand, 30, names=want)
    base = (1.5, -0.8, 0.4, 0.002, -0.001, 0.01)
    true = true_model(sel, base=base)
    world = (M.base_transform(true) @ np.c_[centres, np.ones(4)].T).T[:, :3]
    t = touches_of(M.CalibrationParams(np.zeros(6), true.joints, true.tool), pick.poses)
    arts = I.Artefacts(
        np.full(4, R_SPHERE), world, ((0, 3, float(np.linalg.norm(world[3] - world[0]))),)
    )
    res = I.identify(KIN, t, arts, probe_radius_mm=R_PROBE, candidates=want, max_condition=1e12)
    if datum:
        assert res.datum_rms_mm < 1e-6
        assert np.allclose(res.params.base, base, atol=1e-6)
        assert np.allclose(res.centres_mm, world, atol=1e-6)
    else:
        assert math.isnan(res.datum_rms_mm) and not res.params.base.any()
