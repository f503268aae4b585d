"""Straight-line motion: geometry, time law, segments, pre-send checks, estimates, CLI.

Every property is recomputed here from what the planner emits (step deltas, durations, the
exact segment ends), with references written independently of aracmm.motion: point-to-segment
distances, scipy's slerp, analytic workspace boundaries of the AR3 from its DH table.
"""

from __future__ import annotations

import dataclasses
import itertools
import json
import math
import re

import numpy as np
import pytest
from click.testing import CliRunner
from hypothesis import HealthCheck, assume, event, example, given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation, Slerp

from aracmm import kinematics as K
from aracmm import motion as M
from aracmm import transforms as tf
from aracmm.cli import main_group
from aracmm.config import MotionLimits, load_model, parse_model
from aracmm.errors import AracmmError, ConfigError

MODEL = load_model()
KIN = MODEL.kinematics
VMAX = np.radians([j.max_speed_deg_s for j in MODEL.joints])  # rad/s
AMAX = np.radians([j.max_accel_deg_s2 for j in MODEL.joints])  # rad/s^2
SPR = np.array([j.steps_per_deg for j in MODEL.joints]) * 180.0 / math.pi  # steps/rad
TOL = MODEL.motion.line_tolerance_mm


# --------------------------------------------------------------------------------------------
# independent references


def down(xyz: tuple[float, float, float] | list[float]) -> np.ndarray:
    """The probe pointing straight down at ``xyz`` (mm)."""
    return tf.approach_poses(np.array([xyz], dtype=float), np.array([0.0, 0.0, -1.0]))[0]


def start_at(xyz: tuple[float, float, float] | list[float], pose: np.ndarray | None = None):
    """Joints (rad) reaching ``pose`` (default probe down at ``xyz``), nearest the rest pose."""
    t = down(xyz) if pose is None else pose
    r = K.ik(KIN, t[None])
    assert r.ok[0], f"test setup: {xyz} is not reachable"
    return r.joints[0]


def dist_to_segment(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Distances of points ``p`` (n, 3) from the segment a-b (mm), written out independently."""
    ab = b - a
    den = float(ab @ ab)
    if den == 0.0:
        return np.sqrt(((p - a) ** 2).sum(axis=1))
    t = np.clip(((p - a) @ ab) / den, 0.0, 1.0)
    closest = a + t[:, None] * ab
    return np.sqrt(((p - closest) ** 2).sum(axis=1))


def tip(q: np.ndarray) -> np.ndarray:
    return K.fk(KIN, np.atleast_2d(q))[:, :3, 3]


def interior(q_ends: np.ndarray, n: int = 31) -> np.ndarray:
    """What the firmware does: joints linear in time between segment ends, ``n`` interior points
    per segment, ``(N * n, 6)``."""
    lam = np.arange(1, n + 1) / (n + 1)
    d = np.diff(q_ends, axis=0)
    return (q_ends[:-1, None, :] + lam[None, :, None] * d[:, None, :]).reshape(-1, 6)


def discrete_accel(rate: np.ndarray, dt: np.ndarray) -> np.ndarray:
    """Accelerations from consecutive segment rates: rate difference over the time between the
    segments' midpoints, from rest before the first segment and to rest after the last."""
    padded = np.vstack([np.zeros((1, rate.shape[1])), rate, np.zeros((1, rate.shape[1]))])
    mid = np.concatenate([[0.0], np.cumsum(dt) - dt / 2, [dt.sum()]])
    return np.diff(padded, axis=0) / np.diff(mid)[:, None]


def check_plan(
    plan: M.SegmentPlan,
    q0: np.ndarray,
    target: np.ndarray,
    *,
    tol: float = TOL,
    model=MODEL,
    line: bool = True,
    tool_speed: float | None = None,
) -> None:
    """Every Must-show property of one plan, recomputed from its segments."""
    kin = model.kinematics
    vmax = np.radians([j.max_speed_deg_s for j in model.joints])
    amax = np.radians([j.max_accel_deg_s2 for j in model.joints])
    spr = kin.steps_per_rad
    n = plan.n_segments
    # the wire contract
    assert plan.start_steps.dtype == np.int64 and plan.start_steps.shape == (6,)
    assert plan.steps.dtype == np.int32 and plan.steps.shape == (n, 6)
    assert plan.duration_us.dtype == np.uint32 and plan.duration_us.shape == (n,)
    assert plan.flags.dtype == np.uint8 and plan.flags.shape == (n,)
    assert n > 0
    assert plan.duration_us.min() >= 1 and plan.duration_us.max() <= 65_535
    assert np.abs(plan.steps).max() <= 32_767
    q = plan.ends_q
    assert q is not None and q.shape == (n + 1, 6)
    np.testing.assert_array_equal(q[0], q0)
    # deltas sum exactly to target minus start, and each segment end is its own rounded target
    absolute = np.rint((q - kin.q_min) * spr).astype(np.int64)
    np.testing.assert_array_equal(plan.start_steps, absolute[0])
    np.testing.assert_array_equal(plan.end_steps, absolute[-1])
    np.testing.assert_array_equal(plan.start_steps + np.cumsum(plan.steps, axis=0), absolute[1:])
    # the plan ends at the target pose (before quantization), inside the limits all along
    end = K.fk(kin, q[-1:])[0]
    assert np.abs(end[:3, 3] - target[:3, 3]).max() < 1e-6
    assert tf.rotation_angle_between(end[:3, :3], target[:3, :3])[0] < 1e-9
    assert np.all(q >= kin.q_min - 1e-9) and np.all(q <= kin.q_max + 1e-9)
    dt = plan.duration_us.astype(float) * 1e-6
    # speed limits, from the emitted integers (strict) and from the exact ends
    assert np.all(np.abs(plan.steps) / dt[:, None] <= vmax * spr * (1 + 1e-12))
    rate = np.diff(q, axis=0) / dt[:, None]
    assert np.all(np.abs(rate) <= vmax * (1 + 1e-12))
    # acceleration limits from consecutive segment rates (exact ends) ...
    assert np.all(np.abs(discrete_accel(rate, dt)) <= amax * (1 + 1e-12))
    # ... and from the integers, up to one step of rounding at each end of each segment
    int_rate = plan.steps / dt[:, None]
    mid_gap = np.diff(np.concatenate([[0.0], np.cumsum(dt) - dt / 2, [dt.sum()]]))
    slack = np.concatenate([[1 / dt[0]], 1 / dt[:-1] + 1 / dt[1:], [1 / dt[-1]]]) / mid_gap
    assert np.all(np.abs(discrete_accel(int_rate, dt)) <= amax * spr + slack[:, None])
    if not line:
        return
    mot = model.motion
    p0, p1 = tip(q0)[0], target[:3, 3]
    # every segment end on the line within 1e-6 mm, in order along it
    ends = tip(q)
    assert dist_to_segment(ends, p0, p1).max() < 1e-6
    length = float(np.linalg.norm(p1 - p0))
    # the firmware's joint-linear motion inside the segments stays within the tolerance
    inside = tip(interior(q))
    worst = dist_to_segment(inside, p0, p1).max()
    assert worst <= tol * (1 + 1e-9)
    assert plan.line_deviation_mm <= tol
    assert plan.line_deviation_mm >= 0.9 * worst - 1e-9  # the reported figure is the real one
    # the tool's speed and acceleration along the line
    chord = np.diff(ends, axis=0) / dt[:, None]
    v_tool = mot.tool_max_speed_mm_s if tool_speed is None else tool_speed
    assert np.linalg.norm(chord, axis=1).max() <= v_tool * (1 + 1e-9)
    # the plan's own figures are the ones recomputed here
    assert plan.peak_tool_speed_mm_s == pytest.approx(np.linalg.norm(chord, axis=1).max())
    assert plan.length_mm == pytest.approx(length, abs=1e-6)
    start_rot = K.fk(kin, q0[None])[0, :3, :3]
    turn = tf.rotation_angle_between(start_rot, target[:3, :3])[0]
    assert plan.rotation_deg == pytest.approx(math.degrees(turn), abs=1e-6)
    assert plan.tolerance_mm == tol
    assert np.linalg.norm(discrete_accel(chord, dt), axis=1).max() <= mot.tool_max_accel_mm_s2
    rot = K.fk(kin, q)[:, :3, :3]
    w = tf.rotation_angle_between(rot[:-1], rot[1:]) / dt
    assert w.max() <= math.radians(mot.tool_max_rot_speed_deg_s) * (1 + 1e-9)
    if length > 1e-6:
        # orientation at every end is scipy's slerp at that end's fraction of the line
        frac = np.clip((ends - p0) @ (p1 - p0) / length**2, 0.0, 1.0)
        assert np.all(np.diff(frac) > 0)
        start_rot = K.fk(kin, q0[None])[0, :3, :3]
        ref = Slerp([0.0, 1.0], Rotation.from_matrix([start_rot, target[:3, :3]]))(frac)
        err = tf.rotation_angle_between(ref.as_matrix(), rot)
        assert err.max() < 1e-7


# --------------------------------------------------------------------------------------------
# straight lines


LINES = [
    ((300, -80, 150), (380, 60, 120)),
    ((260, 0, 200), (400, 0, 200)),  # radial
    ((320, 100, 100), (320, -100, 100)),  # across the front
    ((350, 50, 230), (350, 50, 90)),  # vertical, down
]


@pytest.mark.parametrize(("a", "b"), LINES)
def test_line_properties(a, b):
    q0 = start_at(a)
    target = down(b)
    plan = M.plan_line(MODEL, q0, target)
    check_plan(plan, q0, target)
    assert plan.kind == "line"
    np.testing.assert_allclose(plan.length_mm, np.linalg.norm(np.subtract(b, a)), atol=0.5)


def test_line_keeps_constant_tip_speed_at_the_requested_speed():
    a, b = (280, -60, 180), (380, 40, 180)
    q0 = start_at(a)
    plan = M.plan_line(MODEL, q0, down(b), speed_mm_s=25.0)
    check_plan(plan, q0, down(b), tool_speed=25.0)
    speed = np.linalg.norm(np.diff(tip(plan.ends_q), axis=0), axis=1) / (plan.duration_us * 1e-6)
    assert speed.max() == pytest.approx(25.0, rel=2e-3)
    cruise = speed[speed > 0.99 * speed.max()]
    assert cruise.size > 0.5 * plan.n_segments
    # duration: a trapezoid with the tool acceleration: T = L / v + v / a
    length = float(np.linalg.norm(np.subtract(b, a)))
    t_ref = length / 25.0 + 25.0 / MODEL.motion.tool_max_accel_mm_s2
    assert plan.total_duration_s == pytest.approx(t_ref, rel=0.02)
    assert not (plan.flags & M.FLAG_PROBE).any()


def test_probe_flag_on_every_segment():
    q0 = start_at((300, 0, 150))
    plan = M.plan_line(MODEL, q0, down((300, 0, 120)), probe=True, speed_mm_s=5.0)
    assert M.FLAG_PROBE == 0x01
    assert np.all(plan.flags == M.FLAG_PROBE)


def test_slow_joint_slows_the_whole_move():
    """Give J1 a low speed limit: a sideways line is then J1-bound; the whole move slows (one
    cruise speed over the line) and J1 runs close to, never above, its limit."""
    joints = list(MODEL.joints)
    joints[0] = dataclasses.replace(joints[0], max_speed_deg_s=4.0)
    slow = dataclasses.replace(MODEL, joints=tuple(joints))
    a, b = (330, -120, 150), (330, 120, 150)
    q0 = start_at(a)
    fast_plan = M.plan_line(MODEL, q0, down(b))
    plan = M.plan_line(slow, q0, down(b))
    check_plan(plan, q0, down(b), model=slow)
    j1_peak = np.abs(plan.steps[:, 0]).max() / 1.0
    j1 = np.abs(plan.steps[:, 0]) / (plan.duration_us * 1e-6) / slow.steps_per_deg[0]
    assert j1_peak > 0 and 0.85 * 4.0 < j1.max() <= 4.0
    speed = np.linalg.norm(np.diff(tip(plan.ends_q), axis=0), axis=1) / (plan.duration_us * 1e-6)
    assert speed.max() < 0.5 * MODEL.motion.tool_max_speed_mm_s  # the tool limit does not bind
    cruise = speed[speed > 0.98 * speed.max()]
    assert cruise.size > 0.6 * plan.n_segments  # a constant cruise, not a local slow-down
    assert plan.total_duration_s > 2 * fast_plan.total_duration_s


def test_adaptive_needs_fewer_segments_than_uniform_at_the_same_tolerance():
    a, b = (320, -150, 150), (320, 150, 150)
    q0 = start_at(a)
    target = down(b)
    adaptive = M.plan_line(MODEL, q0, target)
    uniform = M.plan_line(MODEL, q0, target, segmentation="uniform", uniform_mm=1.0)
    check_plan(adaptive, q0, target)
    check_plan(uniform, q0, target)
    assert adaptive.n_segments < uniform.n_segments / 2
    # the same move in the same time: segmentation does not change the time law
    assert adaptive.total_duration_s == pytest.approx(uniform.total_duration_s, rel=0.01)


def test_coarse_segments_are_split_until_within_tolerance():
    """Start from 40 mm segments with a tight tolerance: only the final per-segment check can
    bring the plan within it."""
    q0 = start_at((280, -120, 120))
    target = down((400, 120, 200))
    tol = 0.001
    coarse = M.plan_line(
        MODEL, q0, target, segmentation="uniform", uniform_mm=40.0, tolerance_mm=tol
    )
    check_plan(coarse, q0, target, tol=tol)
    assert coarse.line_deviation_mm > 0.5 * tol  # it was split only as far as needed


def test_tighter_tolerance_gives_more_segments_and_holds():
    q0 = start_at((280, -100, 200))
    target = down((400, 100, 120))
    counts = []
    for tol in (0.02, 0.002, 0.0005):
        plan = M.plan_line(MODEL, q0, target, tolerance_mm=tol)
        check_plan(plan, q0, target, tol=tol)
        counts.append(plan.n_segments)
    assert counts[0] <= counts[1] < counts[2]


def test_quantization_is_reported_separately_and_matches_the_steps():
    q0 = start_at((300, -50, 150))
    target = down((360, 50, 150))
    plan = M.plan_line(MODEL, q0, target)
    absolute = plan.start_steps + np.concatenate(
        [np.zeros((1, 6), np.int64), np.cumsum(plan.steps, axis=0)]
    )
    q_steps = KIN.q_min + absolute / SPR
    err = np.linalg.norm(tip(q_steps) - tip(plan.ends_q), axis=1).max()
    assert plan.quantization_mm == pytest.approx(err, rel=1e-9)
    # half a step on every joint bounds it: sum over joints of |d tip / d q| * half a step
    jac = K.jacobian(KIN, plan.ends_q)[:, :3, :]
    bound = (np.linalg.norm(jac, axis=1) * (0.5 / SPR)).sum(axis=1).max()
    assert 0 < plan.quantization_mm <= bound * 1.01
    assert plan.quantization_mm > plan.line_deviation_mm  # physics dominates the plan here


def test_zero_length_move_is_an_empty_plan():
    q0 = start_at((300, 20, 150))
    here = K.fk(KIN, q0[None])[0]
    plan = M.plan_line(MODEL, q0, here)
    assert plan.n_segments == 0 and plan.kind == "empty"
    np.testing.assert_array_equal(plan.end_steps, plan.start_steps)
    np.testing.assert_array_equal(plan.start_steps, K.angles_to_steps(KIN, q0[None])[0])
    assert plan.total_duration_s == 0.0
    assert M.estimate_line_s(MODEL, q0, here) == 0.0
    assert M.plan_joint_move(MODEL, q0, q0).n_segments == 0


@pytest.mark.parametrize(
    "axis_deg", [(0.0, 0.0, 40.0), (15.0, -10.0, 0.0), (20.0, 20.0, 30.0), (0.0, 25.0, 0.0)]
)
def test_pure_rotation_keeps_the_tip_in_place(axis_deg):
    q0 = start_at((320, 30, 160))
    here = K.fk(KIN, q0[None])[0]
    target = here.copy()
    target[:3, :3] = here[:3, :3] @ tf.euler_xyz_to_matrix(np.radians(axis_deg))[0]
    plan = M.plan_line(MODEL, q0, target)
    check_plan(plan, q0, target)
    assert plan.length_mm < 1e-6
    angle = math.degrees(tf.rotation_angle_between(here[:3, :3], target[:3, :3])[0])
    assert plan.rotation_deg == pytest.approx(angle, abs=1e-6)
    # a pure rotation is paced by the tool's angular limits: T = angle / w + w / alpha
    mot = MODEL.motion
    t_min = angle / mot.tool_max_rot_speed_deg_s + mot.tool_max_rot_speed_deg_s / (
        mot.tool_max_rot_accel_deg_s2
    )
    t_tri = 2 * math.sqrt(angle / mot.tool_max_rot_accel_deg_s2)
    assert plan.total_duration_s >= 0.999 * (t_min if angle > 11.25 else t_tri)
    # orientation of every end lies on the slerp between the two orientations
    rots = K.fk(KIN, plan.ends_q)[:, :3, :3]
    turned = tf.rotation_angle_between(np.broadcast_to(here[:3, :3], rots.shape), rots)
    ref = Slerp([0.0, 1.0], Rotation.from_matrix([here[:3, :3], target[:3, :3]]))(
        np.clip(turned / math.radians(angle), 0.0, 1.0)
    )
    assert tf.rotation_angle_between(ref.as_matrix(), rots).max() < 1e-7


reachable_xyz = st.tuples(st.floats(250, 420), st.floats(-150, 150), st.floats(90, 250)).map(
    lambda t: tuple(float(v) for v in t)
)
tilt_deg = st.tuples(st.floats(-15, 15), st.floats(-15, 15), st.floats(-30, 30))


def _pose(xyz, tilt):
    t = down(xyz)
    t[:3, :3] = t[:3, :3] @ tf.euler_xyz_to_matrix(np.radians(tilt))[0]
    return t


@settings(max_examples=120, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(a=reachable_xyz, b=reachable_xyz, ta=tilt_deg, tb=tilt_deg)
# random lines in this box are almost always planned (about 1 in 400 is refused), so the
# refusal branch gets lines known to be refused, at J6's lower and upper, J5's and J1's limits
@example(a=(270.0, -42.0, 105.0), b=(352.0, -72.0, 132.0), ta=(-6.0, -12.0, 14.5),
         tb=(4.5, 3.0, -28.0))  # fmt: skip
@example(a=(300.0, -100.0, 60.0), b=(300.0, 100.0, 60.0), ta=(0.0, 14.0, 0.0),
         tb=(0.0, -14.0, 0.0))  # fmt: skip
@example(a=(-150.0, -150.0, 400.0), b=(150.0, 150.0, 400.0), ta=(0.0, 0.0, 0.0),
         tb=(0.0, 0.0, 0.0))  # fmt: skip
@example(a=(-300.0, 100.0, 150.0), b=(-300.0, -100.0, 150.0), ta=(0.0, 0.0, 0.0),
         tb=(0.0, 0.0, 0.0))  # fmt: skip
def test_random_lines(a, b, ta, tb):
    start, target = _pose(a, ta), _pose(b, tb)
    r = K.ik(KIN, np.stack([start, target]))
    assume(r.ok.all())
    q0 = r.joints[0]
    try:
        plan = M.plan_line(MODEL, q0, target)
    except M.MoveRefusedError as exc:
        event(f"refused: {exc.kind}")
        # a refusal says where: inside the line, with a pose on it, and of a known kind
        assert exc.kind in {"reach", "limit", "singularity", "branch"}
        assert 0.0 <= exc.fraction <= 1.0
        p = tip(q0)[0] + exc.fraction * (target[:3, 3] - tip(q0)[0])
        np.testing.assert_allclose(exc.xyz_mm, p, atol=1e-6)
        if exc.kind == "limit":
            assert exc.joint in range(1, 7) and exc.limit_deg is not None
        return
    event("planned")
    if plan.n_segments == 0:  # the same pose twice
        assert np.allclose(tip(q0)[0], target[:3, 3], atol=1e-6)
        return
    check_plan(plan, q0, target)
    assert M.estimate_line_s(MODEL, q0, target) == pytest.approx(plan.total_duration_s, rel=1e-3)


# --------------------------------------------------------------------------------------------
# refusals, with where


def test_refused_at_a_joint_limit_where_the_limit_is_crossed():
    """Behind the arm, a probe-down line across y = 0 turns J1 past its 170 deg limit; with the
    probe vertical, J1 is the azimuth of the tip, so the crossing is at y = 300 tan(10 deg)."""
    a, b = (-300.0, 100.0, 150.0), (-300.0, -100.0, 150.0)
    start = down(a)
    target = start.copy()
    target[:3, 3] = b
    q0 = start_at(a, start)
    j1_max = MODEL.joints[0].max_deg
    y_cross = 300.0 * math.tan(math.radians(180.0 - j1_max))
    with pytest.raises(M.MoveRefusedError) as info:
        M.plan_line(MODEL, q0, target)
    err = info.value
    assert err.kind == "limit" and err.joint == 1 and err.limit_deg == j1_max
    assert err.distance_mm == pytest.approx(a[1] - y_cross, abs=0.01)
    assert err.xyz_mm[1] == pytest.approx(y_cross, abs=0.01)
    assert "J1" in str(err) and f"{a[1] - y_cross:.2f} mm" in str(err)
    # consistency: the same line stopped just before the crossing is fine, just after is not
    before, after = target.copy(), target.copy()
    before[:3, 3] = (a[0], y_cross + 0.05, a[2])
    after[:3, 3] = (a[0], y_cross - 0.05, a[2])
    check_plan(M.plan_line(MODEL, q0, before), q0, before)
    with pytest.raises(M.MoveRefusedError):
        M.plan_line(MODEL, q0, after)


def test_refused_out_of_reach_before_the_reach_boundary():
    """The wrist centre of a probe-down pose is L + |d6| above the tip; the arm reaches
    a2 + |d4| from the shoulder (a1, d1) in its plane, which gives the boundary on the line."""
    j = MODEL.joints
    a1, d1, a2, d4, d6 = j[0].a_mm, j[0].d_mm, j[1].a_mm, abs(j[3].d_mm), abs(j[5].d_mm)
    z = 150.0
    wz = z + MODEL.probe.length_mm + d6
    x_reach = a1 + math.sqrt((a2 + d4) ** 2 - (wz - d1) ** 2)
    q0 = start_at((300, 0, z))
    with pytest.raises(M.MoveRefusedError) as info:
        M.plan_line(MODEL, q0, down((650, 0, z)))
    err = info.value
    assert not err.target_reachable and "unreachable" in str(err)
    # the stretched elbow (J3 limit or conditioning) stops it at most a few mm before
    assert x_reach - 300 - 10 < err.distance_mm <= x_reach - 300
    assert err.kind in {"reach", "limit", "singularity"}


def _wrist_singular_z(x: float) -> float:
    """Probe down at (x, 0, z): the wrist is singular when the forearm is vertical, i.e. the
    elbow sits |d4| straight above the wrist centre, a2 from the shoulder (elbow up)."""
    j = MODEL.joints
    a1, d1, a2, d4, d6 = j[0].a_mm, j[0].d_mm, j[1].a_mm, abs(j[3].d_mm), abs(j[5].d_mm)
    z_elbow = d1 + math.sqrt(a2**2 - (x - a1) ** 2)
    return z_elbow - d4 - d6 - MODEL.probe.length_mm


def test_crosses_the_wrist_singularity_smoothly():
    """Probe down through the height where the forearm is vertical (J5 = 0): J4 and J6 keep
    their angles, J5 changes sign, and the tip stays on the line (the wrist passes from one IK
    branch to its flip partner continuously, which the planner allows)."""
    z_sing = _wrist_singular_z(300.0)
    q0 = start_at((300, 0, 100))
    plan = M.plan_line(MODEL, q0, down((300, 0, -50)))
    q = plan.ends_q
    assert np.all(np.abs(q[:, [3, 5]] - q0[[3, 5]]) < 1e-9)
    assert q[0, 4] > 0 > q[-1, 4]
    assert 100 - z_sing > 0 and np.abs(np.diff(q, axis=0)).max() < math.radians(2.0)
    tips = K.fk(KIN, q)[:, :3, 3]
    assert np.allclose(tips[:, :2], [300, 0], atol=1e-6)
    assert plan.line_deviation_mm <= MODEL.motion.line_tolerance_mm


def test_refused_at_the_elbow_singularity():
    """Stretching the arm outwards: refused where the arm's conditioning falls below the
    threshold (the elbow singularity), before the J3 limit and the edge of reach."""
    q0 = start_at((300, 0, 150))
    with pytest.raises(M.MoveRefusedError) as info:
        M.plan_line(MODEL, q0, down((700, 0, 150)))
    err = info.value
    assert err.kind == "singularity" and "elbow" in str(err)
    r = K.ik(KIN, down(err.xyz_mm)[None], near=q0)
    assert K.arm_conditioning(KIN, r.joints)[0] == pytest.approx(
        MODEL.motion.min_conditioning, rel=0.02
    )
    assert math.degrees(r.joints[0, 2]) > MODEL.joints[2].min_deg


def test_refused_from_a_singular_start_and_from_outside_the_limits():
    with pytest.raises(M.MoveRefusedError) as info:
        M.plan_line(MODEL, KIN.q_rest, down((300, 0, 150)))  # J5 = 0 at rest
    assert info.value.kind == "singularity" and info.value.distance_mm == 0.0
    assert "at the start" in str(info.value)
    q = start_at((300, 0, 150)).copy()
    q[2] = math.radians(MODEL.joints[2].min_deg - 2.0)
    with pytest.raises(M.MoveRefusedError) as info:
        M.plan_line(MODEL, q, down((300, 0, 120)))
    assert info.value.kind == "start" and info.value.joint == 3


def test_joint_move_to_outside_the_limits_is_refused():
    q0 = start_at((300, 0, 150))
    q1 = q0.copy()
    q1[4] = math.radians(MODEL.joints[4].max_deg + 1.0)
    with pytest.raises(M.MoveRefusedError) as info:
        M.plan_joint_move(MODEL, q0, q1)
    assert info.value.kind == "limit" and info.value.joint == 5 and info.value.fraction == 1.0


@pytest.mark.parametrize(
    ("kwargs", "text"),
    [
        ({"speed_mm_s": 1e4}, "exceeds the configured limit"),
        ({"speed_mm_s": -1.0}, "positive"),
        ({"tolerance_mm": 0.0}, "tolerance"),
        ({"segmentation": "random"}, "segmentation"),
    ],
)
def test_bad_arguments_are_one_line_errors(kwargs, text):
    q0 = start_at((300, 0, 150))
    with pytest.raises(AracmmError, match=text) as info:
        M.plan_line(MODEL, q0, down((320, 0, 150)), **kwargs)
    assert "\n" not in str(info.value)
    with pytest.raises(AracmmError, match="finite"):
        M.plan_line(MODEL, q0, np.full((4, 4), np.nan))


# --------------------------------------------------------------------------------------------
# joint moves, sequences, estimates


def test_joint_move_is_synchronised_and_within_limits():
    q0 = KIN.q_rest
    q1 = start_at((300, -100, 150))
    plan = M.plan_joint_move(MODEL, q0, q1)
    check_plan(plan, q0, K.fk(KIN, q1[None])[0], line=False)
    assert plan.kind == "joint" and math.isnan(plan.line_deviation_mm)
    # every segment end lies on the straight joint-space segment, in order
    d = q1 - q0
    frac = (plan.ends_q - q0) @ d / (d @ d)
    np.testing.assert_allclose(plan.ends_q, q0 + frac[:, None] * d, atol=1e-12)
    assert np.all(np.diff(frac) > 0)
    # the slowest joint (largest |dq| / vmax) sets the pace, near its limit
    lead = int(np.argmax(np.abs(d) / VMAX))
    peak = np.abs(plan.steps[:, lead]) / (plan.duration_us * 1e-6) / SPR[lead]
    assert 0.85 * VMAX[lead] < peak.max() <= VMAX[lead]
    t_est = M.estimate_joint_move_s(MODEL, q0, q1)
    assert t_est == pytest.approx(plan.total_duration_s, abs=1e-5)
    # trapezoid of the leading joint: T = |dq| / v + v / a, or the triangle 2 sqrt(|dq| / a)
    v, a = M.LIMIT_MARGIN * VMAX[lead], M.LIMIT_MARGIN * AMAX[lead]
    dq = abs(d[lead])
    t_ref = dq / v + v / a if dq > v * v / a else 2 * math.sqrt(dq / a)
    assert plan.total_duration_s == pytest.approx(t_ref, rel=0.03)


joint_fraction = st.lists(st.floats(0.0, 1.0), min_size=6, max_size=6)


@settings(max_examples=60, deadline=None)
@given(fa=joint_fraction, fb=joint_fraction, speed=st.floats(0.05, 1.0))
def test_random_joint_moves(fa, fb, speed):
    q0 = KIN.q_min + np.array(fa) * (KIN.q_max - KIN.q_min)
    q1 = KIN.q_min + np.array(fb) * (KIN.q_max - KIN.q_min)
    plan = M.plan_joint_move(MODEL, q0, q1, speed_fraction=speed)
    if np.array_equal(q0, q1):
        assert plan.n_segments == 0
        return
    check_plan(plan, q0, K.fk(KIN, q1[None])[0], line=False)
    rate = np.abs(np.diff(plan.ends_q, axis=0)) / (plan.duration_us[:, None] * 1e-6)
    assert np.all(rate <= speed * VMAX * (1 + 1e-9))  # the speed fraction holds too
    est = M.estimate_joint_move_s(MODEL, q0, q1, speed_fraction=speed)
    assert est == pytest.approx(plan.total_duration_s, rel=1e-3, abs=1e-5)


def test_sequence_of_moves_chains_steps_and_estimates():
    start = start_at((300, 0, 200))
    moves = [
        M.LineTo(down((300, 0, 130)), probe=True, speed_mm_s=10.0),
        M.LineTo(down((300, 0, 200))),
        M.LineTo(down((306, 0, 200))),
        M.JointTo(start_at((350, 60, 180))),
    ]
    plans = M.plan_moves(MODEL, start, moves)
    assert len(plans) == 4
    for prev, nxt in itertools.pairwise(plans):
        np.testing.assert_array_equal(nxt.start_steps, prev.end_steps)
    assert np.all(plans[0].flags == M.FLAG_PROBE) and not plans[1].flags.any()
    whole = M.SegmentPlan.concat(plans)
    assert whole.n_segments == sum(p.n_segments for p in plans)
    np.testing.assert_array_equal(whole.end_steps, plans[-1].end_steps)
    assert whole.total_duration_s == pytest.approx(M.plan_duration_s(plans), abs=1e-9)
    est = M.estimate_moves(MODEL, start, moves)
    assert est.durations_s.shape == (4,)
    np.testing.assert_allclose(
        est.durations_s, [p.total_duration_s for p in plans], rtol=0.01, atol=1e-3
    )
    assert est.total_s == pytest.approx(whole.total_duration_s, rel=0.01)
    with pytest.raises(ValueError, match="starts at steps"):
        M.SegmentPlan.concat([plans[2], plans[0]])


def test_refusal_in_a_sequence_names_the_move():
    start = start_at((300, 0, 200))
    moves = [M.LineTo(down((300, 0, 150))), M.LineTo(down((700, 0, 150)))]
    with pytest.raises(M.MoveRefusedError, match="move 2 of 2") as info:
        M.plan_moves(MODEL, start, moves)
    assert info.value.move == 1 and info.value.kind in {"reach", "limit", "singularity"}


# --------------------------------------------------------------------------------------------
# building blocks


def test_time_law_against_closed_forms():
    for v, a in [(0.5, 2.0), (3.0, 4.0), (0.2, 100.0)]:
        law = M.TimeLaw.make(v, a)
        if v * v / a <= 1.0:
            assert law.duration_s == pytest.approx(1.0 / v + v / a, rel=1e-12)
        else:  # triangle: peak sqrt(a), T = 2 / sqrt(a)
            assert law.v == pytest.approx(math.sqrt(a))
            assert law.duration_s == pytest.approx(2.0 / math.sqrt(a), rel=1e-12)
        t = np.linspace(0.0, law.duration_s, 1001)
        u = law.position_at(t)
        assert u[0] == 0.0 and u[-1] == pytest.approx(1.0, abs=1e-15)
        np.testing.assert_allclose(law.time_at(u), t, atol=1e-9)
        np.testing.assert_allclose(u + u[::-1], 1.0, atol=1e-12)  # symmetric
        du = np.gradient(u, t)
        assert du.max() <= law.v * (1 + 1e-6)
        assert np.abs(np.diff(du) / np.diff(t)).max() <= a * 1.01
        slow = law.scaled(2.0)
        assert slow.duration_s == pytest.approx(2.0 * law.duration_s, rel=1e-12)


def test_rotation_log_and_slerp_against_scipy():
    rng = np.random.default_rng(7)
    rots = Rotation.random(200, random_state=rng)
    # and some near the edge cases: tiny angles, exactly and nearly half a turn
    axes = rng.normal(size=(6, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    angles = np.array([1e-9, 1e-5, math.pi, math.pi - 1e-7, math.pi - 1e-3, 2.5])
    extra = Rotation.from_rotvec(axes * angles[:, None])
    for r in list(rots) + list(extra):
        axis, angle = M.rotation_log(r.as_matrix())
        ref = r.as_rotvec()
        assert angle == pytest.approx(np.linalg.norm(ref), abs=1e-9)
        back = Rotation.from_rotvec(axis * angle).as_matrix()
        assert tf.rotation_angle_between(back, r.as_matrix())[0] < 1e-9
    a = Rotation.random(random_state=1).as_matrix()
    b = Rotation.random(random_state=2).as_matrix()
    start, end = np.eye(4), np.eye(4)
    start[:3, :3], end[:3, :3] = a, b
    end[:3, 3] = (10.0, -20.0, 30.0)
    line = M.Line.between(start, end)
    u = np.linspace(0, 1, 11)
    ref = Slerp([0, 1], Rotation.from_matrix([a, b]))(u).as_matrix()
    poses = line.poses(u)
    assert tf.rotation_angle_between(ref, poses[:, :3, :3]).max() < 1e-12
    np.testing.assert_allclose(poses[:, :3, 3], u[:, None] * end[:3, 3], atol=1e-12)


def test_segment_plan_validates_the_wire_format():
    ok = {
        "start_steps": np.zeros(6, np.int64),
        "steps": np.ones((2, 6), np.int32),
        "duration_us": np.array([100, 200], np.uint32),
        "flags": np.zeros(2, np.uint8),
    }
    plan = M.SegmentPlan(**ok)
    with pytest.raises(ValueError):
        plan.steps[0, 0] = 5  # read-only
    np.testing.assert_array_equal(plan.end_steps, [2] * 6)
    assert plan.total_duration_us == 300
    for key, bad in [
        ("duration_us", np.array([0, 10])),
        ("duration_us", np.array([10, 70_000])),
        ("steps", np.full((2, 6), 40_000)),
        ("steps", np.ones((2, 5), np.int32)),
        ("flags", np.array([0, 256])),
        ("duration_us", np.array([100.5, 200.0])),
    ]:
        with pytest.raises(ValueError):
            M.SegmentPlan(**{**ok, key: bad})


# --------------------------------------------------------------------------------------------
# the [motion] config table


def _config_doc(**motion):
    import tomllib
    from pathlib import Path

    doc = tomllib.loads(Path(MODEL.source).read_text())
    doc.pop("motion", None)
    if motion:
        doc["motion"] = motion
    return doc


def test_motion_table_defaults_and_errors():
    assert parse_model(_config_doc()).motion == MotionLimits()
    assert MODEL.motion == MotionLimits()  # configs/ar3.toml spells out the defaults
    m = parse_model(_config_doc(line_tolerance_mm=0.05), "x.toml")
    assert m.motion.line_tolerance_mm == 0.05
    with pytest.raises(ConfigError, match=r"x.toml: motion.tolerance_mm: unknown key"):
        parse_model(_config_doc(tolerance_mm=0.05), "x.toml")
    with pytest.raises(ConfigError, match=r"motion.tool_max_speed_mm_s: must be > 0"):
        parse_model(_config_doc(tool_max_speed_mm_s=0), "x.toml")
    with pytest.raises(ConfigError, match=r"motion.accel_segment_ms: must be >= min_segment_ms"):
        parse_model(_config_doc(min_segment_ms=20, accel_segment_ms=10), "x.toml")


# --------------------------------------------------------------------------------------------
# the command line


def test_cli_move_dry_run_json_matches_the_library():
    runner = CliRunner()
    frm = np.degrees(start_at((300, 0, 100)))
    args = ["move", "--from", *[f"{v:.6f}" for v in frm], "--to", "350", "-40", "150"]
    res = runner.invoke(main_group, [*args, "--dry-run", "--json"])
    assert res.exit_code == 0, res.output
    out = json.loads(res.output)
    plan = M.plan_line(MODEL, np.radians(np.round(frm, 6)), down((350, -40, 150)))
    assert out["segments"] == plan.n_segments
    assert out["duration_s"] == pytest.approx(plan.total_duration_s)
    assert out["line_deviation_mm"] <= TOL
    assert len(out["peak_joint_speeds_deg_s"]) == 6
    human = runner.invoke(main_group, [*args, "--dry-run"])
    assert human.exit_code == 0 and "largest deviation from the line" in human.output


def test_cli_move_errors_are_one_line_exit_2():
    runner = CliRunner()
    res = runner.invoke(main_group, ["move", "--to", "300", "0", "150", "--from", *"000000"])
    assert res.exit_code == 2 and "--from is for --dry-run" in res.output
    res = runner.invoke(main_group, ["move", "--to", "300", "0", "150", "--dry-run"])
    assert res.exit_code == 2 and "move refused" in res.output and "--joint" in res.output
    assert len(res.output.strip().splitlines()) == 1
    res = runner.invoke(main_group, ["move", "--to", "300", "0", "--dry-run"])
    assert res.exit_code == 2 and "X Y Z" in res.output
    res = runner.invoke(main_group, ["move", "--to", "300", "0", "150", "--joint", "--dry-run"])
    assert res.exit_code == 0 and "segments" in res.output
    assert "Example" in runner.invoke(main_group, ["move", "--help"]).output


def test_line_starting_exactly_on_the_wrist_singularity():
    """J5 = 0 lies on the step grid (step 2280): a probe retract from a contact latched there
    starts on an exactly singular Jacobian; the line is still planned (least-norm rates)."""
    z_sing = _wrist_singular_z(300.0)
    q0 = K.ik(KIN, down((300, 0, z_sing))[None]).joints[0]
    q0[4] = 0.0
    tip = K.fk(KIN, q0[None])[0, :3, 3]
    target = down(tip + [0, 0, 1.0])
    plan = M.plan_line(MODEL, q0, target, speed_mm_s=5.0)
    check_plan(plan, q0, target, tool_speed=5.0)  # on the line, within every limit, at the end
    assert np.all(np.abs(plan.ends_q[:, [3, 5]] - q0[[3, 5]]) < 1e-9)


def test_line_whose_orientation_turns_at_the_wrist_singularity_is_planned_without_a_swing():
    """A horizontal line at the singular height whose probe spin follows the azimuth needs a
    tiny turn about the aligned axes just where they align. The planner splits it into a
    bounded number of segments (a split that never ends would show as thousands: the bound is
    not a timing), keeps the tip on the line and J4 and J6 still (no swing through the
    singularity); a refusal would have to be of kind singularity or branch."""
    z_sing = _wrist_singular_z(300.0)
    q0 = start_at((294, -60, z_sing))
    target = down((306, -60, z_sing))
    plan = M.plan_line(MODEL, q0, target, speed_mm_s=60.0)
    check_plan(plan, q0, target, tool_speed=60.0)
    assert plan.n_segments < 100
    assert np.ptp(plan.ends_q[:, [3, 5]], axis=0).max() < math.radians(0.1)


def test_a_long_line_cruises_at_the_speed_asked():
    """The time law is not slower than it must be: a 200 mm line at 40 mm/s cruises at 40 mm/s
    (the peak chord speed of its segments), and takes about its length over that speed plus
    the ramps."""
    q0 = start_at((280, -100, 150))
    target = down((280, 100, 150))
    plan = M.plan_line(MODEL, q0, target, speed_mm_s=40.0)
    check_plan(plan, q0, target, tool_speed=40.0)
    assert plan.peak_tool_speed_mm_s > 0.99 * 40.0
    ramps = 40.0 / MODEL.motion.tool_max_accel_mm_s2  # accelerating and braking, s
    assert plan.total_duration_s < 200.0 / 40.0 + ramps + 0.1


def test_line_that_must_flip_the_wrist_near_the_singularity_is_refused_where_it_happens():
    """A line passing 0.1 mm beside the wrist singularity whose probe tilts about its y axis:
    J5 passes within 1e-4 rad of zero, so J4 and J6 must swing by degrees over less than a
    micrometre of the line; splitting cannot make that follow the tolerance. Refused as a
    singularity at the place (J5 near zero there, on the line), naming the joint and the
    turn; the same line tilting about the probe's own axis (J6 alone) or its x axis plans."""
    from aracmm.motion.line import Line

    z_sing = _wrist_singular_z(300.0)
    q0 = start_at((294, -0.1, z_sing))
    target = down((306, 0.1, z_sing))
    target[:3, :3] = target[:3, :3] @ tf.rot_y(math.radians(10.0))
    with pytest.raises(M.MoveRefusedError) as info:
        M.plan_line(MODEL, q0, target, speed_mm_s=20.0)
    e = info.value
    m = re.search(
        r"too close to the wrist singularity: J(\d) would have to turn ([\d.]+) deg within "
        r"([\d.e+-]+) mm",
        str(e),
    )
    assert m, str(e)
    assert e.kind == "singularity" and e.joint == int(m.group(1)) and e.joint in (4, 6)
    assert 1.0 <= float(m.group(2)) < 180.0
    assert 0.0 < float(m.group(3)) < 1e-3  # a failing segment shorter than a micrometre
    line = Line.between(K.fk(KIN, q0[None])[0], target)
    assert np.allclose(e.xyz_mm, line.positions(e.fraction)[0], atol=1e-9)
    assert 0.0 < e.fraction < 1.0
    q = K.ik(KIN, line.poses([e.fraction]), near=q0).joints[0]
    assert abs(q[4]) < 1e-3  # J5 near zero: the wrist is singular there
    # the turn quoted is the joint's own over that stretch of the line (IK at both ends; the
    # stretch is printed to 2 digits)
    u1 = e.fraction + float(m.group(3)) / line.length_mm
    q1 = K.ik(KIN, line.poses([u1]), near=q).joints[0]
    turn = np.degrees(np.abs(q1 - q))
    assert turn[e.joint - 1] >= (1 - 1e-6) * turn.max()  # the joint named turns the most
    assert float(m.group(2)) == pytest.approx(turn[e.joint - 1], rel=0.15)
    for rot in (tf.rot_z(math.radians(10.0)), tf.rot_x(math.radians(10.0))):
        t = down((306, 0.1, z_sing))
        t[:3, :3] = t[:3, :3] @ rot
        plan = M.plan_line(MODEL, q0, t, speed_mm_s=20.0)
        check_plan(plan, q0, t, tool_speed=20.0)


def test_a_line_split_into_thousands_that_still_fails_is_refused_at_its_first_failure():
    """The same wrist flip cut uniformly every 2.5 um (4800 segments, none "tiny"): past 4000
    samples splitting further is not tried; refused at the first segment that fails, with the
    turn that segment needs (IK at its ends), the segment before it within the joint step."""
    from aracmm.motion.line import Line

    z_sing = _wrist_singular_z(300.0)
    q0 = start_at((294, -0.1, z_sing))
    target = down((306, 0.1, z_sing))
    target[:3, :3] = target[:3, :3] @ tf.rot_y(math.radians(10.0))
    with pytest.raises(M.MoveRefusedError) as info:
        M.plan_line(
            MODEL, q0, target, speed_mm_s=20.0, segmentation="uniform", uniform_mm=0.0025,
            uniform_deg=10.0,
        )  # fmt: skip
    e = info.value
    m = re.search(r"J(\d) would have to turn ([\d.]+) deg within ([\d.e+-]+) mm", str(e))
    assert m and e.kind == "singularity" and e.joint == int(m.group(1)), str(e)
    line = Line.between(K.fk(KIN, q0[None])[0], target)
    du = float(m.group(3)) / line.length_mm
    assert du * line.length_mm == pytest.approx(0.0025, rel=0.01)  # a uniform segment
    q = K.ik(KIN, line.poses([e.fraction]), near=q0).joints[0]
    after = K.ik(KIN, line.poses([e.fraction + du]), near=q).joints[0]
    before = K.ik(KIN, line.poses([e.fraction - du]), near=q).joints[0]
    step = MODEL.motion.max_joint_step_deg
    turn = np.degrees(np.abs(after - q))
    assert float(m.group(2)) == pytest.approx(turn[e.joint - 1], rel=0.15)
    assert turn.max() > step  # this segment fails ...
    assert np.degrees(np.abs(q - before)).max() < step  # ... the one before it does not
