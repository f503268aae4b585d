"""Forward and inverse kinematics against independent references, round trips and edge cases."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from aracmm import kinematics as K
from aracmm import transforms as tf
from aracmm.config import load_model

MODEL = load_model()
KIN = MODEL.kinematics
FLANGE = KIN.with_tool(np.eye(4))


# ------------------------------------------------------------------ independent formulations


def fk_scipy(model, q_deg: np.ndarray, tool: bool = True) -> np.ndarray:
    """FK written separately: scipy rotations and explicit point/axis composition (degrees in)."""
    rot = Rotation.identity()
    pos = np.zeros(3)
    for j, qj in zip(model.joints, q_deg, strict=True):
        theta = j.theta_offset_deg + qj
        rz = Rotation.from_euler("z", theta, degrees=True)
        # Tz(d) then Tx(a), expressed in the frame after Rz
        pos = pos + rot.apply([0.0, 0.0, j.d_mm]) + (rot * rz).apply([j.a_mm, 0.0, 0.0])
        rot = rot * rz * Rotation.from_euler("x", j.alpha_deg, degrees=True)
    out = np.eye(4)
    out[:3, :3] = rot.as_matrix()
    out[:3, 3] = pos
    if tool:
        out = out @ model.probe.flange_T_tool()
    return out


def wrist_centre_analytic(q_deg: np.ndarray) -> np.ndarray:
    """The AR3 wrist centre from the planar geometry of the arm (derived by hand, see docs)."""
    j = MODEL.joints
    q1, q2, q3 = np.radians(q_deg[:3])
    forearm = -j[3].d_mm
    radial = j[0].a_mm + j[1].a_mm * math.cos(q2) + forearm * math.cos(q2 + q3)
    z = j[0].d_mm - j[1].a_mm * math.sin(q2) - forearm * math.sin(q2 + q3)
    return np.array([radial * math.cos(q1), radial * math.sin(q1), z])


def random_joints(rng: np.random.Generator, n: int) -> np.ndarray:
    return rng.uniform(KIN.q_min, KIN.q_max, size=(n, 6))


def pose_errors(a: np.ndarray, b: np.ndarray) -> tuple[float, float]:
    dp = float(np.max(np.linalg.norm(a[:, :3, 3] - b[:, :3, 3], axis=1)))
    dr = float(np.max(tf.rotation_angle_between(a[:, :3, :3], b[:, :3, :3])))
    return dp, dr


# ------------------------------------------------------------------ forward kinematics


def test_arcs_rest_pose_flange():
    t = K.fk(KIN, np.radians([[0, -90, 1.05, 0, 0, 0]]), tool=False)[0]
    assert t[:3, 3] == pytest.approx([68.944, 0.0, 733.607], abs=1e-3)


def test_fk_matches_independent_formulation():
    rng = np.random.default_rng(1)
    q = random_joints(rng, 300)
    batched = K.fk(KIN, q)
    for i in range(q.shape[0]):
        ref = fk_scipy(MODEL, np.degrees(q[i]))
        assert np.max(np.abs(batched[i, :3, 3] - ref[:3, 3])) < 1e-12 * 1e3  # 1e-12 mm relative
        assert np.max(np.abs(batched[i, :3, :3] - ref[:3, :3])) < 1e-13


def test_fk_wrist_centre_matches_planar_geometry():
    rng = np.random.default_rng(2)
    q = random_joints(rng, 200)
    t = K.fk(FLANGE, q, tool=False)
    wc = t[:, :3, 3] - KIN.d[5] * t[:, :3, 2]
    for i in range(q.shape[0]):
        assert np.max(np.abs(wc[i] - wrist_centre_analytic(np.degrees(q[i])))) < 1e-11


def test_tool_frame_is_flange_plus_probe():
    q = np.radians([[10, -60, 70, 20, 30, 40]])
    flange = K.fk(KIN, q, tool=False)[0]
    tool = K.fk(KIN, q)[0]
    # the ball centre lies on the flange axis, length_mm out of the flange face
    expect = flange[:3, 3] - MODEL.probe.length_mm * flange[:3, 2]
    assert np.allclose(tool[:3, 3], expect, atol=1e-12)
    assert np.allclose(tool[:3, 2], -flange[:3, 2], atol=1e-15)


# ------------------------------------------------------------------ inverse kinematics


def check_round_trip(kin: K.Kinematics, poses: np.ndarray, tool: bool = True) -> K.IKResult:
    res = K.ik(kin, poses, tool=tool)
    assert np.all(np.isfinite(res.solutions))
    v = res.valid
    idx = np.nonzero(v)
    back = K.fk(kin, res.solutions[idx], tool=tool)
    dp, dr = pose_errors(back, poses[idx[0]])
    assert dp < 1e-9, dp
    assert dr < 1e-9, dr
    # within_limits really means within the limits (recomputed here)
    q = res.solutions
    inside = np.all((q >= kin.q_min - 1e-9) & (q <= kin.q_max + 1e-9), axis=2)
    assert np.array_equal(inside, res.within_limits)
    return res


def test_fk_ik_round_trip_random_configurations():
    rng = np.random.default_rng(3)
    q = random_joints(rng, 10_000)
    poses = K.fk(KIN, q)
    res = check_round_trip(KIN, poses)
    # IK(FK(q)) contains q, for every q drawn inside the limits
    d = np.max(np.abs(res.solutions - q[:, None, :]), axis=2)
    assert np.all(np.min(d, axis=1) < 1e-8)
    assert res.ok.all()


def test_fk_ik_round_trip_random_poses_in_space():
    """Random positions and orientations, most unreachable or outside limits: every branch
    that claims to be valid must reproduce the pose."""
    rng = np.random.default_rng(4)
    n = 10_000
    pts = rng.uniform([-600, -600, -300], [600, 600, 800], size=(n, 3))
    rot = Rotation.random(n, random_state=5).as_matrix()
    poses = np.tile(np.eye(4), (n, 1, 1))
    poses[:, :3, :3] = rot
    poses[:, :3, 3] = pts
    res = check_round_trip(KIN, poses)
    assert 0.01 < res.ok.mean() < 0.9  # the sample really mixes both kinds
    # reachable but outside limits branches also reproduce the pose (the math is exact)
    idx = np.nonzero(res.reachable & ~res.within_limits)
    back = K.fk(KIN, res.solutions[idx])
    dp, dr = pose_errors(back, poses[idx[0]])
    assert dp < 1e-9 and dr < 1e-9


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    st.lists(st.floats(0.0, 1.0, allow_nan=False), min_size=6, max_size=6),
    st.booleans(),
)
# J5 = 0 (u = 0.5: the limits are symmetric) with J4 + J6 beyond 180 deg, where the sum is
# met modulo 360 deg (hypothesis found it; it is kept as an example)
@example(u=[0.6369616873214543, 0.2697867137638703, 0.04097352393619469, 1.0, 0.5,
            0.9127555772777217], flange=False)  # fmt: skip
def test_round_trip_property(u, flange):
    q = KIN.q_min + np.array(u) * (KIN.q_max - KIN.q_min)
    kin = FLANGE if flange else KIN
    pose = K.fk(kin, q[None])
    res = check_round_trip(kin, pose)
    assert res.ok[0]
    if abs(math.sin(q[4])) < K.WRIST_EPS:
        # wrist singularity: only J4 + J6 is defined; J4 comes from the reference (rest)
        sols = res.solutions[0]
        same = np.max(np.abs(sols[:, [0, 1, 2, 4]] - q[[0, 1, 2, 4]]), axis=1) < 1e-7
        # the sum as an angle: J4 + J6 = 286.8 deg is met by J4 = 0, J6 = -73.2 deg
        sums = np.abs(np.angle(np.exp(1j * (sols[:, 3] + sols[:, 5] - (q[3] + q[5]))))) < 1e-7
        assert np.any(same & sums)
    else:
        assert np.min(np.max(np.abs(res.solutions[0] - q), axis=1)) < 1e-7


@settings(max_examples=200, deadline=None)
@given(
    st.tuples(st.floats(-600, 600), st.floats(-600, 600), st.floats(-300, 800)),
    st.tuples(st.floats(-math.pi, math.pi), st.floats(-1.5, 1.5), st.floats(-math.pi, math.pi)),
)
def test_scalar_path_agrees_with_batched(xyz, rpy):
    pose = tf.pose(np.array(xyz), np.array(rpy))
    res = K.ik(KIN, pose, small=0)  # force the batched path for one pose
    sols, reach, lims, best = K.ik_one(KIN, pose[0])
    # equal as angles (a value right on the +-180 deg window edge may land on either side);
    # out of reach the angles are only "finite", so compare the reachable branches
    r = np.array(reach)
    diff = np.array(sols)[r] - res.solutions[0][r]
    assert np.all(np.abs(np.angle(np.exp(1j * diff))) < 1e-9)
    assert reach == res.reachable[0].tolist()
    assert lims == res.within_limits[0].tolist()
    assert best == res.branch[0]


def test_nearest_pick_and_named_branch():
    rng = np.random.default_rng(6)
    q = random_joints(rng, 2000)
    poses = K.fk(KIN, q)
    res = K.ik(KIN, poses, near=q)
    # the nearest valid branch to the configuration that made the pose is that configuration
    assert np.allclose(res.joints, q, atol=1e-8)
    for b in range(K.N_BRANCHES):
        rb = K.ik(KIN, poses, branch=K.BRANCH_NAMES[b])
        assert np.array_equal(rb.ok, res.valid[:, b])
        assert np.allclose(rb.joints[rb.ok], res.solutions[rb.ok, b])
        assert np.all(rb.branch[rb.ok] == b) and np.all(rb.branch[~rb.ok] == -1)
    # the pick really is the cheapest valid branch
    cost = np.sum((res.solutions - q[:, None, :]) ** 2, axis=2)
    cost[~res.valid] = np.inf
    assert np.array_equal(np.argmin(cost, axis=1), res.branch)


def test_branch_names_are_geometric():
    rng = np.random.default_rng(7)
    pts = rng.uniform([200, -200, -100], [450, 200, 300], size=(3000, 3))
    poses = tf.approach_poses(pts, [0, 0, -1])
    res = K.ik(KIN, poses)
    for b, name in enumerate(K.BRANCH_NAMES):
        sh, el, wr = name.split("-")
        ok = res.reachable[:, b]
        if not ok.any():
            continue
        q = res.solutions[ok, b]
        frames = K.fk_frames(FLANGE, q)
        shoulder = frames[:, 1, :3, 3]  # on the J2 axis
        elbow = frames[:, 2, :3, 3]  # on the J3 axis
        wc = frames[:, 4, :3, 3]
        # signed area in the arm plane, seen with world z up and the radial axis pointing at
        # the wrist centre: positive when the elbow is above the shoulder-wrist line
        radial = wc[:, :2] / np.linalg.norm(wc[:, :2], axis=1, keepdims=True)
        e_r = np.sum((elbow[:, :2] - shoulder[:, :2]) * radial, axis=1)
        w_r = np.sum((wc[:, :2] - shoulder[:, :2]) * radial, axis=1)
        e_z = elbow[:, 2] - shoulder[:, 2]
        w_z = wc[:, 2] - shoulder[:, 2]
        above = w_r * e_z - w_z * e_r > 0
        assert np.all(above == (el == "up")), name
        # the shoulder branch: front means J1 faces the wrist centre
        facing = np.cos(q[:, 0]) * wc[:, 0] + np.sin(q[:, 0]) * wc[:, 1] > 0
        assert np.all(facing == (sh == "front")), name
        assert np.all((q[:, 4] >= 0) == (wr == "noflip")), name


def test_wrist_centre_on_j1_axis_keeps_reference_j1():
    # choose J2 and solve J3 so that the radial coordinate of the wrist centre is zero
    a1, a2, fa = KIN.a[0], KIN.a[1], -KIN.d[3]
    q2 = math.radians(-110.0)
    c23 = -(a1 + a2 * math.cos(q2)) / fa
    q3 = -math.acos(c23) - q2
    q = np.array([0.3, q2, q3, 0.2, 0.5, -0.4])
    assert KIN.q_min[2] <= q3 <= KIN.q_max[2]
    pose = K.fk(KIN, q[None])
    fl = K.fk(KIN, q[None], tool=False)[0]
    wc = fl[:3, 3] - KIN.d[5] * fl[:3, 2]
    assert math.hypot(wc[0], wc[1]) < 1e-9
    for j1 in (-1.0, 0.0, 0.7, 2.5):
        ref = np.array([j1, -1.5, 1.5, 0.0, 0.0, 0.0])
        res = check_round_trip(KIN, pose)
        res = K.ik(KIN, pose, near=ref)
        assert res.ok[0]
        front = [b for b in range(8) if K.BRANCH_NAMES[b].startswith("front")]
        assert np.allclose(res.solutions[0, front, 0], j1, atol=1e-12)
        back = K.fk(KIN, res.solutions[0][res.valid[0]])
        dp, dr = pose_errors(back, np.repeat(pose, back.shape[0], axis=0))
        assert dp < 1e-9 and dr < 1e-9


def test_wrist_singularity_keeps_reference_j4():
    q = np.radians([20.0, -70.0, 100.0, 35.0, 0.0, -50.0])
    pose = K.fk(KIN, q[None])
    for j4 in (-1.0, 0.3, 1.2):
        ref = np.array([q[0], q[1], q[2], j4, 0.0, 0.0])
        res = K.ik(KIN, pose, near=ref)
        assert res.ok[0]
        j = res.joints[0]
        assert j[3] == pytest.approx(j4, abs=1e-12)
        assert j[4] == pytest.approx(0.0, abs=1e-9)
        # only J4 + J6 is defined there, and it is preserved
        assert j[3] + j[5] == pytest.approx(q[3] + q[5], abs=1e-9)
        dp, dr = pose_errors(K.fk(KIN, j[None]), pose)
        assert dp < 1e-9 and dr < 1e-9


def test_near_wrist_singularity_is_still_exact():
    for q5 in (1e-6, 1e-8, 1e-9, 3e-10):
        q = np.array([0.1, -1.2, 1.7, 0.4, q5, 0.2])
        check_round_trip(KIN, K.fk(KIN, q[None]))


def test_edge_of_reach_and_beyond():
    # wrist centre exactly at full stretch in the arm plane (elbow angle phi3 = 0)
    a1, a2, fa, d1 = KIN.a[0], KIN.a[1], -KIN.d[3], KIN.d[0]
    for extra, reachable in ((0.0, True), (-1e-3, True), (1e-6, False), (50.0, False)):
        r = a2 + fa + extra
        ang = math.radians(-30.0)
        wc = np.array([a1 + r * math.cos(ang), 0.0, d1 - r * math.sin(ang)])
        pose = np.eye(4)
        pose[:3, 3] = wc + KIN.d[5] * np.array([0.0, 0.0, -1.0])  # flange axis along -z
        pose[:3, :3] = np.diag([1.0, -1.0, -1.0])
        res = K.ik(FLANGE, pose[None], tool=False)
        assert np.all(np.isfinite(res.solutions)) and np.all(np.isfinite(res.joints))
        front = [0, 1, 2, 3]
        assert bool(res.reachable[0, 0]) is reachable
        if reachable:
            back = K.fk(FLANGE, res.solutions[0, front], tool=False)
            dp, _ = pose_errors(back, np.repeat(pose[None], 4, axis=0))
            assert dp < 1e-6
            if extra == 0.0:  # up and down elbows coincide at the edge
                assert np.allclose(res.solutions[0, 0, :3], res.solutions[0, 2, :3], atol=1e-6)
        else:
            assert not res.ok[0]
            assert np.array_equal(res.joints[0], KIN.q_rest)


def test_unreachable_poses_are_masked_not_nan():
    poses = tf.pose(np.array([[2000.0, 0, 0], [0, 0, -2000.0], [1e6, 1e6, 1e6]]), np.zeros((3, 3)))
    res = K.ik(KIN, poses)
    assert not res.reachable.any() and not res.ok.any()
    assert np.all(np.isfinite(res.solutions)) and np.all(np.isfinite(res.joints))
    assert np.all(res.branch == -1)
    msg = K.explain_failure(KIN, res, 0, [2000, 0, 0])
    assert "out of the arm's reach" in msg and "X 2000" in msg


def test_angles_wrapped_into_window_centred_on_range():
    rng = np.random.default_rng(8)
    q = random_joints(rng, 2000)
    res = K.ik(KIN, K.fk(KIN, q))
    lo = KIN.wrap_low
    assert np.all(res.solutions >= lo - 1e-12)
    assert np.all(res.solutions < lo + 2 * math.pi + 1e-12)


def test_pose_exactly_on_a_joint_limit_is_valid():
    q = KIN.q_min.copy()
    q[1] = -1.0  # J2 stays off its limit so the pose is unambiguous
    q[4] = 0.3
    res = K.ik(KIN, K.fk(KIN, q[None]), near=q)
    assert res.ok[0]
    assert np.allclose(res.joints[0], q, atol=1e-8)


def test_bad_shapes_and_values_raise():
    with pytest.raises(ValueError):
        K.ik(KIN, np.zeros((3, 3)))
    bad = np.eye(4)
    bad[0, 3] = np.nan
    with pytest.raises(ValueError):
        K.ik(KIN, bad)
    with pytest.raises(ValueError):
        K.ik(KIN, np.eye(4), branch="sideways")
    with pytest.raises(ValueError):
        K.fk(KIN, np.zeros((2, 5)))


def test_small_batches_take_the_scalar_path_with_the_same_results():
    rng = np.random.default_rng(12)
    poses = K.fk(KIN, random_joints(rng, 8))
    near = random_joints(rng, 8)
    a = K.ik(KIN, poses, near=near)  # scalar path
    b = K.ik(KIN, poses, near=near, small=0)  # batched path
    r = a.reachable
    diff = np.angle(np.exp(1j * (a.solutions[r] - b.solutions[r])))
    assert np.max(np.abs(diff)) < 1e-9
    assert np.array_equal(a.valid, b.valid) and np.array_equal(a.branch, b.branch)
    assert np.allclose(a.joints, b.joints, atol=1e-9)
    for br in range(8):
        fa = K.ik(KIN, poses, branch=br)
        fb = K.ik(KIN, poses, branch=br, small=0)
        assert np.array_equal(fa.ok, fb.ok) and np.array_equal(fa.branch, fb.branch)


def test_large_batch_threaded_equals_single_chunk():
    rng = np.random.default_rng(9)
    poses = K.fk(KIN, random_joints(rng, 20_000))
    a = K.ik(KIN, poses)
    b = K.ik(KIN, poses, chunk=20_000)
    assert np.array_equal(a.solutions, b.solutions)
    assert np.array_equal(a.branch, b.branch)


# ------------------------------------------------------------------ Jacobian and conditioning


def test_jacobian_matches_finite_differences():
    rng = np.random.default_rng(10)
    q = random_joints(rng, 20)
    j = K.jacobian(KIN, q)
    h = 1e-6
    for i in range(q.shape[0]):
        t0 = K.fk(KIN, q[i][None])[0]
        for k in range(6):
            dq = np.zeros(6)
            dq[k] = h
            tp = K.fk(KIN, (q[i] + dq)[None])[0]
            tm = K.fk(KIN, (q[i] - dq)[None])[0]
            v = (tp[:3, 3] - tm[:3, 3]) / (2 * h)
            dr = (tp[:3, :3] - tm[:3, :3]) / (2 * h) @ t0[:3, :3].T
            w = np.array([dr[2, 1], dr[0, 2], dr[1, 0]])
            assert np.allclose(j[i, :3, k], v, atol=1e-5)
            assert np.allclose(j[i, 3:, k], w, atol=1e-8)


def test_conditioning_detects_each_singularity():
    good = np.radians([[0.0, -60.0, 90.0, 0.0, 40.0, 0.0]])
    wrist = np.radians([[0.0, -60.0, 90.0, 0.0, 0.0, 0.0]])
    elbow = np.radians([[0.0, -60.0, 0.0, 0.0, 40.0, 0.0]])  # stretched (outside J3 limit)
    ic = K.inverse_condition(KIN, np.vstack([good, wrist, elbow]))
    assert 0.05 < ic[0] <= 1.0
    assert ic[1] < 1e-9 and ic[2] < 1e-9
    s = K.singularity(KIN, np.vstack([good, wrist, elbow]))
    assert s.wrist[1] < 1e-12 and s.elbow[2] < 1e-12 and s.wrist[0] > 0.5


# ------------------------------------------------------------------ steps, transforms


def test_steps_round_trip_and_rest():
    rng = np.random.default_rng(11)
    steps = rng.integers(0, [j.steps_over_range for j in MODEL.joints], size=(1000, 6))
    assert np.array_equal(K.angles_to_steps(KIN, K.steps_to_angles(KIN, steps)), steps)
    full = K.angles_to_steps(KIN, KIN.q_max[None])[0]
    assert full.tolist() == [j.steps_over_range for j in MODEL.joints]
    assert K.angles_to_steps(KIN, KIN.q_min[None]).tolist() == [[0] * 6]


@settings(max_examples=200, deadline=None)
@given(st.floats(-math.pi, math.pi), st.floats(-1.5707, 1.5707), st.floats(-math.pi, math.pi))
def test_euler_round_trip(rx, ry, rz):
    r = tf.euler_xyz_to_matrix([rx, ry, rz])
    ref = Rotation.from_euler("xyz", [rx, ry, rz]).as_matrix()  # extrinsic x, y, z
    assert np.allclose(r[0], ref, atol=1e-14)
    back = tf.euler_xyz_to_matrix(tf.matrix_to_euler_xyz(r))
    assert np.allclose(back, r, atol=1e-12)


def test_approach_poses_point_the_probe_and_keep_wrist_centred():
    pts = np.array([[300.0, 100.0, 150.0], [350.0, -120.0, 20.0], [0.0, 0.0, 100.0]])
    poses = tf.approach_poses(pts, [0, 0, -1])
    assert np.allclose(poses[:, :3, 2], [0, 0, -1])
    assert np.allclose(poses[:, :3, 3], pts)
    for p in poses:
        assert np.allclose(p[:3, :3].T @ p[:3, :3], np.eye(3), atol=1e-14)
        assert np.linalg.det(p[:3, :3]) == pytest.approx(1.0)
    _, rpy = tf.pose_to_xyz_rpy(poses[:2])
    az = np.arctan2(pts[:2, 1], pts[:2, 0])
    expect = np.stack([np.full(2, math.pi), np.zeros(2), az + math.pi], axis=1)
    r_expect = tf.euler_xyz_to_matrix(expect)
    assert np.allclose(tf.euler_xyz_to_matrix(rpy), r_expect, atol=1e-12)
    res = K.ik(KIN, poses[:2])
    assert res.ok.all()
    assert np.allclose(res.joints[:, [3, 5]], 0.0, atol=1e-9)
    # any direction: the tool z axis follows it
    d = np.array([[1.0, 0.0, 0.0], [0.0, 0.6, -0.8], [0.0, 0.0, 1.0]])
    p2 = tf.approach_poses(pts, d)
    assert np.allclose(p2[:, :3, 2], d / np.linalg.norm(d, axis=1, keepdims=True))


def test_arm_conditioning_ignores_the_wrist_and_sees_elbow_and_shoulder():
    base = np.radians([10.0, -60.0, 90.0, 20.0, 40.0, 0.0])
    wrist0 = base.copy()
    wrist0[4] = 0.0
    ac = K.arm_conditioning(KIN, np.vstack([base, wrist0]))
    assert ac[0] == pytest.approx(ac[1], rel=1e-12)  # J5 does not enter
    assert K.inverse_condition(KIN, wrist0[None])[0] < 1e-9 < ac[1]
    stretched = base.copy()
    stretched[2] = 0.0  # phi3 = 0: upper arm and forearm aligned
    assert K.arm_conditioning(KIN, stretched[None])[0] < 1e-12
    # wrist centre on the J1 axis (as in test_wrist_centre_on_j1_axis_keeps_reference_j1)
    a1, a2, fa = KIN.a[0], KIN.a[1], -KIN.d[3]
    q2 = math.radians(-110.0)
    q3 = -math.acos(-(a1 + a2 * math.cos(q2)) / fa) - q2
    on_axis = np.array([0.3, q2, q3, 0.2, 0.5, -0.4])
    assert K.arm_conditioning(KIN, on_axis[None])[0] < 1e-9


def test_wrist_singularity_split_respects_the_limits():
    """J4 + J6 = -164.5 deg at J5 = 0: keeping the reference's J4 = 0 would need J6 = -164.5,
    outside its +-148.1 limits; the solver moves J4 just enough instead."""
    q = np.radians([-30.0, -60.0, 100.0, -164.5, 0.0, 0.0])
    res = K.ik(KIN, K.fk(KIN, q[None]))  # reference: the rest pose, J4 = 0
    assert res.ok[0]
    j = np.degrees(res.joints[0])
    assert j[5] == pytest.approx(-148.1, abs=1e-6)  # J6 at its limit, J4 as near 0 as allowed
    assert j[3] + j[5] == pytest.approx(-164.5, abs=1e-6)
    sols, _, _, best = K.ik_one(KIN, K.fk(KIN, q[None])[0])
    assert best >= 0 and np.allclose(sols[best], res.joints[0], atol=1e-9)


def _special_case_batch() -> tuple[np.ndarray, np.ndarray]:
    """Poses at every special case of the closed form, each with several references, in one
    batch larger than the scalar threshold (``ik``'s ``small``): the wrist singularity with
    the reference's J4 kept, with J4 moved for the split limits, and the wrist centre on the
    J1 axis; ``(N, 4, 4)`` poses and ``(N, 6)`` references (rad)."""
    poses, refs = [], []
    singular = np.radians(
        [
            [20.0, -70.0, 100.0, 35.0, 0.0, -50.0],
            [-30.0, -60.0, 100.0, -164.5, 0.0, 0.0],  # J4 + J6 beyond J6's range: split
            [75.0, -95.0, 60.0, 120.0, 0.0, 100.0],  # split the other way
            [-100.0, -40.0, 130.0, -20.0, 0.0, 140.0],
        ]
    )
    for q in singular:
        pose = K.fk(KIN, q[None])[0]
        for j4 in (-1.0, 0.0, 0.3, 1.2, 2.9):
            poses.append(pose)
            refs.append([q[0], q[1], q[2], j4, 0.2, -0.7])
    a1, a2, fa = KIN.a[0], KIN.a[1], -KIN.d[3]
    for q2_deg, wrist in ((-110.0, (0.2, 0.5, -0.4)), (-100.0, (-1.0, -0.8, 2.0))):
        q2 = math.radians(q2_deg)
        q3 = -math.acos(-(a1 + a2 * math.cos(q2)) / fa) - q2
        pose = K.fk(KIN, np.array([[0.3, q2, q3, *wrist]]))[0]
        for j1 in (-1.0, 0.0, 0.7, 2.5):
            poses.append(pose)
            refs.append([j1, -1.5, 1.5, 0.0, 0.0, 0.0])
    return np.array(poses), np.array(refs)


@pytest.mark.parametrize("chunk", [4096, 5])
def test_batched_ik_special_cases_agree_with_the_scalar_path(chunk):
    """Batched IK (more than ``small`` poses: ``_solve_chunk``, in one chunk or many threaded
    ones) at the wrist singularity, with split limits and on the J1 axis: every branch equals
    :func:`ik_one`'s for the same pose and reference, the pick is the same, and every valid
    branch reproduces the pose by FK."""
    poses, refs = _special_case_batch()
    n = len(poses)
    assert n > 8  # the scalar threshold: this is the batched path
    res = K.ik(KIN, poses, near=refs, chunk=chunk)
    for i in range(n):
        sols, reach, lims, best = K.ik_one(KIN, poses[i], refs[i].tolist())
        r = np.array(reach)
        diff = np.array(sols)[r] - res.solutions[i][r]
        assert np.all(np.abs(np.angle(np.exp(1j * diff))) < 1e-9), i
        assert reach == res.reachable[i].tolist(), i
        assert lims == res.within_limits[i].tolist(), i
        assert best == res.branch[i], i
        assert best >= 0
        assert np.allclose(res.joints[i], sols[best], atol=1e-9), i
    idx = np.nonzero(res.valid)
    back = K.fk(KIN, res.solutions[idx])
    dp, dr = pose_errors(back, poses[idx[0]])
    assert dp < 1e-9 and dr < 1e-9
    # the picks themselves: the pose, the reference's free angle where the split allows it
    dp, dr = pose_errors(K.fk(KIN, res.joints), poses)
    assert dp < 1e-9 and dr < 1e-9
    sing = np.abs(np.sin(res.joints[:, 4])) < K.WRIST_EPS
    assert sing.sum() == 20  # the four singular wrists, five references each
    # a split puts J6 on its true limit, well inside the check's slack (LIMIT_EPS_RAD), so that
    # rounding cannot make the two paths disagree about it
    assert np.all(res.joints >= KIN.q_min - 1e-12) and np.all(res.joints <= KIN.q_max + 1e-12)


def test_batched_ik_at_the_singularity_keeps_reference_j4_and_the_sum():
    """The singular wrist in a batch: J4 is the reference's where J6 = sum - J4 fits its
    limits, and J4 + J6 is the pose's (a wrong sign in the batched J6 breaks both)."""
    q = np.radians([20.0, -70.0, 100.0, 35.0, 0.0, -50.0])
    j4s = np.linspace(-1.0, 1.2, 12)
    poses = np.repeat(K.fk(KIN, q[None]), len(j4s), axis=0)
    refs = np.tile(q, (len(j4s), 1))
    refs[:, 3] = j4s
    res = K.ik(KIN, poses, near=refs)
    assert res.ok.all()
    np.testing.assert_allclose(res.joints[:, 3], j4s, atol=1e-12)
    np.testing.assert_allclose(res.joints[:, 3] + res.joints[:, 5], q[3] + q[5], atol=1e-9)


def test_explain_failure_names_the_branch_nearest_to_its_limits():
    """Poses reachable only outside the limits: the message names the branch whose angles
    exceed the limits least in total (recomputed here), with the joints it needs."""
    rng = np.random.default_rng(31)
    q = rng.uniform(-math.pi, math.pi, (4000, 6))
    poses = K.fk(KIN, q)
    res = K.ik(KIN, poses)
    idx = np.nonzero(~res.ok & res.reachable.any(axis=1))[0]
    assert len(idx) > 50
    for i in idx[:60]:
        msg = K.explain_failure(KIN, res, int(i))
        excess = [
            np.sum(np.maximum(KIN.q_min - s, 0) + np.maximum(s - KIN.q_max, 0))
            if res.reachable[i, b]
            else np.inf
            for b, s in enumerate(res.solutions[i])
        ]
        best = int(np.argmin(excess))
        assert f"nearest branch {K.BRANCH_NAMES[best]} needs J" in msg, (msg, excess)
        broken = [j for j in range(6) if not (KIN.q_min[j] - 1e-9 <= res.solutions[i, best, j]
                                              <= KIN.q_max[j] + 1e-9)]  # fmt: skip
        assert [f"J{j + 1} =" in msg for j in range(6)] == [j in broken for j in range(6)]
    # a named branch: its own reason
    b = int(np.nonzero(res.reachable[idx[0]])[0][0])
    msg = K.explain_failure(KIN, res, int(idx[0]), branch=b)
    assert msg.startswith(f"branch {K.BRANCH_NAMES[b]} needs J")


def test_constant_caches_ignore_a_stale_entry_of_a_reused_id():
    """The batched and scalar solvers cache per-arm constants by ``id(kin)``; an entry left by
    another (since freed) arm under the same id must not be used."""
    import dataclasses

    from aracmm.kinematics import inverse as inv

    a = KIN.a.copy()
    a[1] += 40.0  # another arm: a longer upper arm
    other = dataclasses.replace(KIN, a=a)
    inv._consts(other)
    inv._scalar_cache(other)
    q = np.radians([[10.0, -60.0, 90.0, 20.0, 40.0, -30.0]] * 12)
    poses = K.fk(KIN, q)
    try:
        inv._CONSTS[id(KIN)] = inv._CONSTS[id(other)]  # as if KIN's id had been other's
        inv._SCALAR_CACHE[id(KIN)] = inv._SCALAR_CACHE[id(other)]
        for n in (12, 1):  # batched, scalar
            res = K.ik(KIN, poses[:n])
            assert res.ok.all()
            dp, dr = pose_errors(K.fk(KIN, res.joints), poses[:n])
            assert dp < 1e-9 and dr < 1e-9
    finally:
        inv._CONSTS.pop(id(KIN), None)
        inv._SCALAR_CACHE.pop(id(KIN), None)


def test_singularity_measures_against_geometry():
    """The three distances recomputed from FK's frames: |sin| of the angle between axes 4 and
    6, |sin| of the angle between the upper arm (J2 axis to J3 axis) and the forearm (J3 axis
    to the wrist centre), and the wrist centre's distance from the J1 axis (from the hand-derived
    planar geometry)."""
    rng = np.random.default_rng(41)
    q = random_joints(rng, 50)
    s = K.singularity(KIN, q)
    fr = K.fk_frames(KIN, q)  # (N, 7, 4, 4): base, then after each joint
    z4, z6 = fr[:, 3, :3, 2], fr[:, 5, :3, 2]
    np.testing.assert_allclose(s.wrist, np.linalg.norm(np.cross(z4, z6), axis=1), atol=1e-12)
    o2, o3 = fr[:, 1, :3, 3], fr[:, 2, :3, 3]
    wc = np.array([wrist_centre_analytic(np.degrees(qi)) for qi in q])
    upper, fore = o3 - o2, wc - o3
    sin_phi = np.linalg.norm(np.cross(upper, fore), axis=1) / (
        np.linalg.norm(upper, axis=1) * np.linalg.norm(fore, axis=1)
    )
    np.testing.assert_allclose(s.elbow, sin_phi, atol=1e-12)
    np.testing.assert_allclose(s.shoulder_mm, np.hypot(wc[:, 0], wc[:, 1]), atol=1e-9)


def test_a_single_pose_is_a_batch_of_one():
    q = np.radians([15.0, -70.0, 95.0, 10.0, 30.0, -20.0])
    pose = K.fk(KIN, q[None])[0]
    one, batch = K.ik(KIN, pose), K.ik(KIN, pose[None])
    assert one.solutions.shape == (1, 8, 6) and one.ok.tolist() == [True]
    np.testing.assert_array_equal(one.joints, batch.joints)
    np.testing.assert_allclose(one.joints[0], q, atol=1e-9)


def test_scalar_and_batched_paths_agree_with_a_tilted_offset_tool():
    """A tool frame turned and offset in every axis (the default probe's is only a translation
    along the flange's z): the scalar path's hand-written tool product must match the
    batched matmul, and both reproduce the poses."""
    flange_T_tool = np.eye(4)
    flange_T_tool[:3, :3] = Rotation.from_rotvec([0.3, -0.5, 0.8]).as_matrix()
    flange_T_tool[:3, 3] = [12.0, -7.0, 95.0]
    kin = KIN.with_tool(flange_T_tool)
    rng = np.random.default_rng(43)
    q = random_joints(rng, 200)
    poses = K.fk(kin, q)
    res = K.ik(kin, poses, small=0)
    for i in range(len(q)):
        sols, reach, lims, best = K.ik_one(kin, poses[i])
        r = np.array(reach)
        diff = np.array(sols)[r] - res.solutions[i][r]
        assert np.all(np.abs(np.angle(np.exp(1j * diff))) < 1e-9), i
        assert lims == res.within_limits[i].tolist(), i
        assert best == res.branch[i], i
    assert res.ok.all()
    dp, dr = pose_errors(K.fk(kin, res.joints), poses)
    assert dp < 1e-9 and dr < 1e-9
