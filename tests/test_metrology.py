"""Sphere, single-point and ball-bar evaluations against analytic cases."""

from __future__ import annotations

import math

import numpy as np
import pytest

from aracmm.metrology import (
    ISO_25,
    PAPER_9,
    MetrologyError,
    evaluate_ballbar,
    evaluate_point,
    evaluate_sphere,
    sphere_pattern,
)


def test_patterns_have_the_right_points():
    """The paper's 9 points (4 on the equator, 4 at 45 deg, the pole; 90 deg apart) and ISO
    10360-5's 25 (the pole, rings of 4, 8, 4, 8 at 67.5, 45, 22.5 and 0 deg, evenly spaced,
    each ring turned against the one above), written out here."""
    assert sorted(PAPER_9) == sorted(
        [(0, 0), (0, 90), (0, 180), (0, -90), (45, 0), (45, 90), (45, 180), (45, -90), (90, 0)]
    )
    assert len(ISO_25) == 25 and len(set(ISO_25)) == 25
    rings: dict[float, list[float]] = {}
    for lat, lon in ISO_25:
        rings.setdefault(float(lat), []).append(float(lon) % 360.0)
    assert {lat: len(v) for lat, v in rings.items()} == {90.0: 1, 67.5: 4, 45.0: 8, 22.5: 4, 0.0: 8}
    first = {}
    for lat, lons in rings.items():
        if lat == 90.0:
            continue
        lons = sorted(lons)
        step = 360.0 / len(lons)
        assert np.allclose(np.diff(lons), step), lat  # evenly spaced around the ring
        first[lat] = lons[0]
    # neighbouring rings are turned against each other (no point right below one above)
    for upper, lower in ((67.5, 45.0), (45.0, 22.5), (22.5, 0.0)):
        assert not set(rings[upper]) & set(rings[lower]), (upper, lower)
    # and the touches are where the latitudes say, on a sphere of any size
    c, d = np.array([1.0, 2.0, 3.0]), 20.0
    for pattern, name in ((PAPER_9, "9"), (ISO_25, "25")):
        pts = sphere_pattern(c, d, 2.0, name)
        lat = np.degrees(np.arcsin([(p.surface - c)[2] / (d / 2) for p in pts]))
        assert sorted(lat.round(9).tolist()) == sorted(float(a) for a, _ in pattern)


@pytest.mark.parametrize("pattern", ["9", "25"])
def test_exact_touches_give_exact_diameter(pattern):
    c, d, r = np.array([320.0, 40.0, 60.0]), 25.0, 2.0
    pts = sphere_pattern(c, d, r, pattern, azimuth_deg=30.0)
    for p in pts:
        assert np.linalg.norm(p.surface - c) == pytest.approx(d / 2, abs=1e-12)
        assert np.allclose(p.approach, (c - p.surface) / (d / 2), atol=1e-12)
        assert (p.start - p.end) @ p.normal > 0  # the search runs towards the centre
    centres = np.array([p.surface + r * p.normal for p in pts])  # where the ball touches
    res = evaluate_sphere(centres, d, r)
    assert abs(res.p_size) < 1e-9 and res.p_form < 1e-9
    assert np.allclose(res.center, c, atol=1e-9)
    assert np.all(np.abs(res.point_diameter_diff) < 1e-9)


def test_pre_travel_shows_as_size_error_and_per_point_differences():
    c, d, r = np.zeros(3), 20.0, 1.5
    pts = sphere_pattern(c, d, r, "25")
    pre = 0.01  # every touch 10 um late: the centres sit 10 um inside
    centres = np.array([p.surface + (r - pre) * p.normal for p in pts])
    res = evaluate_sphere(centres, d, r)
    assert res.p_size == pytest.approx(-2 * pre, abs=1e-12)
    assert np.allclose(res.point_diameter_diff, -2 * pre, atol=1e-12)
    # with the effective tip radius r - pre the size error vanishes (what qualification does)
    assert evaluate_sphere(centres, d, r - pre).p_size == pytest.approx(0.0, abs=1e-12)


def test_point_test_statistics():
    c = np.array([[0, 0, 0], [0.02, 0, 0], [0, 0.04, 0], [0, 0, -0.02]])
    res = evaluate_point(c)
    mean = c.mean(axis=0)
    dev = np.linalg.norm(c - mean, axis=1)
    assert res.max_dev == pytest.approx(dev.max())
    assert res.two_sigma == pytest.approx(2 * math.sqrt(np.sum(dev**2) / 3))
    assert np.allclose(res.half_range_xyz, [0.01, 0.02, 0.01])
    # the enclosing sphere of these four points is not larger than twice the max deviation
    assert np.max(np.linalg.norm(c - c.mean(0), axis=1)) <= res.l_dia <= 2 * res.max_dev + 1e-12


def test_ballbar_errors_and_verdict():
    a = np.array([[0.0, 0, 0], [100, 0, 0], [0, 100, 0]])
    b = a + np.array([[200.01, 0, 0], [0, 199.98, 0], [0, 0, 200.0]])
    res = evaluate_ballbar(a, b, 200.0, mpe=0.03)
    assert np.allclose(res.errors, [0.01, -0.02, 0.0], atol=1e-9)
    assert res.max_abs == pytest.approx(0.02) and res.range == pytest.approx(0.03)
    assert res.passed and not evaluate_ballbar(a, b, 200.0, mpe=0.015).passed


@pytest.mark.parametrize(
    ("kw", "needle"),
    [({"diameter": 0.0}, "--diameter"), ({"pattern": "7"}, "--pattern")],
)
def test_bad_parameters(kw, needle):
    args = {"center": (0, 0, 0), "diameter": 10.0, "tip_radius": 1.0, "pattern": "9", **kw}
    with pytest.raises(MetrologyError, match=needle):
        sphere_pattern(**args)


# ------------------------------------------------------------------ tool offset, positions

from hypothesis import given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

from aracmm.metrology import (  # noqa: E402
    CENTRE_5,
    ORIENTATIONS,
    fit_tool_offset,
    format_bar_positions,
    orientation_rotation,
    parse_bar_positions,
    point_test_configurations,
    sphere_route,
)

finite = st.floats(-1.0, 1.0, allow_nan=False)


@settings(max_examples=60, deadline=None)
@given(st.tuples(finite, finite, finite), st.tuples(finite, finite, finite), st.booleans())
def test_tool_offset_recovered_from_synthetic_centres(delta, centre, tilted):
    """c_k = c - R_k delta, built forwards: spins only about the probe axis recover delta
    across it (along it: reported unobservable and left 0); tilts as well recover all of it."""
    delta = np.array(delta)
    c = np.array([300.0, 0.0, 60.0]) + np.array(centre)
    to_flange = np.diag([1.0, -1.0, -1.0])  # config.Probe: tool z = -flange z
    entries = [(-1, 0.0, s) for s in (-120.0, 0.0, 120.0)]
    if tilted:
        entries += [(1, 20.0, 0.0), (0, -20.0, 45.0)]
    rots = np.array([orientation_rotation(c, *e) @ to_flange.T for e in entries])
    centres = np.array([c - r @ delta for r in rots])
    q = fit_tool_offset(centres, rots)
    if tilted:
        assert q.rank == 3 and q.observable.all()
        assert np.allclose(q.delta, delta, atol=1e-9)
    else:
        assert q.rank == 2 and list(q.observable) == [True, True, False]
        assert np.allclose(q.delta[:2], delta[:2], atol=1e-9) and abs(q.delta[2]) < 1e-9
        # what cannot be seen moves every centre alike: the fitted centre takes it
        assert np.allclose(q.center[2], c[2] - delta[2], atol=1e-9)  # flange z points up
    assert np.abs(q.residuals).max() < 1e-9


def test_tool_offset_needs_two_orientations():
    with pytest.raises(MetrologyError, match="two or more"):
        fit_tool_offset(np.zeros((1, 3)), np.eye(3)[None])


rows = st.lists(
    st.lists(st.floats(-2000, 2000, allow_nan=False, width=32), min_size=6, max_size=6),
    min_size=1,
    max_size=30,
)


@settings(max_examples=80, deadline=None)
@given(rows, st.booleans(), st.sampled_from([",", " ", "\t", ", "]), st.booleans())
def test_bar_positions_round_trip(data, header, sep, comments):
    lines = ["ax,ay,az,bx,by,bz"] if header else []
    for row in data:
        lines.append(sep.join(repr(v) for v in row) + ("  # a note" if comments else ""))
        if comments:
            lines.append("# a comment line")
            lines.append("")
    got = parse_bar_positions("\n".join(lines) + "\n", "p.csv")
    assert got.shape == (len(data), 2, 3)
    assert np.array_equal(got.reshape(len(data), 6), np.array(data, dtype=float))


@pytest.mark.parametrize(
    "text, needle",
    [
        ("", "no ball-bar positions"),
        ("ax,ay,az,bx,by,bz\n", "no ball-bar positions"),
        ("1,2,3,4,5\n", "line 1: need 6 numbers"),
        ("1,2,3,4,5,6\nx,2,3,4,5,6\n", "line 2: not numbers"),
        ("1,2,3,4,5,inf\n", "line 1: numbers must be finite"),
    ],
)
def test_bar_positions_errors(text, needle):
    with pytest.raises(MetrologyError, match=needle) as exc:
        parse_bar_positions(text, "p.csv")
    assert str(exc.value).startswith("p.csv: ") and "\n" not in str(exc.value)


def test_point_test_configurations_are_reachable_and_distinct():
    from aracmm import kinematics as K
    from aracmm.config import load_model

    kin = load_model().kinematics
    c, d, r = np.array([300.0, 0.0, 60.0]), 10.0, 2.0  # low: the wrist flips here too
    configs, why = point_test_configurations(kin, c, d, r, n=len(ORIENTATIONS) + 5)
    assert len(configs) > len(ORIENTATIONS) - len(why)  # other branches were added too
    assert any("flip" in cf.name for cf in configs)
    assert len({(cf.name) for cf in configs}) == len(configs)
    where = sphere_route(sphere_pattern(c, d, r, "5"), c, d, r)
    assert len(where) == 4 * len(CENTRE_5) + 1
    for cf in configs:
        assert np.allclose(cf.rotation.T @ cf.rotation, np.eye(3), atol=1e-12)
        poses = np.broadcast_to(np.eye(4), (len(where), 4, 4)).copy()
        poses[:, :3, :3], poses[:, :3, 3] = cf.rotation, where
        res = K.ik(kin, poses, branch=cf.branch)
        assert res.valid[:, cf.branch].all(), cf.name
    few, _ = point_test_configurations(kin, c, d, r, n=3)
    assert [f.name for f in few] == [f.name for f in configs[:3]]
    none, why = point_test_configurations(kin, [900.0, 0.0, 60.0], d, r)
    assert none == [] and len(why) == len(ORIENTATIONS)


def _point_probe():
    """A probe that is its ball centre alone (every part a point)."""
    from aracmm.inspection.collision import Capsule, ProbeBody

    o = np.zeros(3)
    return ProbeBody(Capsule("ball", o, o, 0.0), Capsule("stylus", o, o, 0.0),
                     Capsule("body", o, o, 0.0))  # fmt: skip


def test_joint_path_probe_clearance_analytic():
    from aracmm import kinematics as K
    from aracmm.config import load_model
    from aracmm.metrology import joint_path_probe_clearance

    kin, body = load_model().kinematics, _point_probe()
    q = kin.q_rest
    p = K.fk(kin, q[None])[0, :3, 3]
    sph = [[*(p + [30.0, 40.0, 0.0]), 10.0]]  # 50 mm away, radius 10
    assert joint_path_probe_clearance(kin, q, q, sph, body) == pytest.approx(40.0, abs=1e-9)
    # turning J1 only swings the ball centre on a level arc about the base's z axis: a sphere
    # 25 mm above the arc's middle is nearest it there, 25 mm; samples 2 mm apart come within
    # 25 + 1^2 / (2 * 25) mm of it
    q2 = q + np.radians([20.0, 0, 0, 0, 0, 0])
    mid = K.fk(kin, (0.5 * (q + q2))[None])[0, :3, 3]
    got = joint_path_probe_clearance(kin, q, q2, [[*(mid + [0.0, 0.0, 25.0]), 5.0]], body)
    assert 20.0 - 1e-9 <= got <= 20.0 + 0.02
    # of several spheres, the nearest counts
    both = [[*(p + [30.0, 40.0, 0.0]), 10.0], [*(mid + [0.0, 0.0, 25.0]), 5.0]]
    assert joint_path_probe_clearance(kin, q, q2, both, body) == pytest.approx(got, abs=1e-12)


def _brute_probe_clearance(body, poses, spheres, n=4001):
    """A second implementation: points along each part's axis, densely."""
    a, b = body.segments_at(poses)
    u = np.linspace(0.0, 1.0, n)
    out = []
    for k in range(len(poses)):
        best = np.inf
        for part in range(3):
            pts = a[k, part] + u[:, None] * (b[k, part] - a[k, part])
            for c in np.atleast_2d(spheres):
                d = np.linalg.norm(pts - c[:3], axis=1).min() - body.radii[part] - c[3]
                best = min(best, d)
        out.append(best)
    return np.array(out)


def test_probe_sphere_clearance_against_dense_sampling_and_a_known_case():
    from aracmm.config import load_model
    from aracmm.inspection.collision import ProbeBody, probe_sphere_clearance

    probe = load_model().probe
    body = ProbeBody.from_probe(probe)
    rng = np.random.default_rng(4)
    poses = np.stack([np.eye(4)] * 12)
    for k in range(12):
        q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
        poses[k, :3, :3] = q * np.sign(np.linalg.det(q))
        poses[k, :3, 3] = rng.uniform(-30, 30, 3)
    spheres = np.column_stack([rng.uniform(-60, 60, (5, 3)), rng.uniform(3, 15, 5)])
    got = probe_sphere_clearance(body, poses, spheres)
    brute = _brute_probe_clearance(body, poses, spheres)
    # the exact distance is never above the sampled one, and the sampling is fine enough
    assert np.all(got <= brute + 1e-9)
    assert np.allclose(got, brute, atol=0.01)
    # a sphere on the body's axis, 40 mm behind the ball: inside the body by its radius
    t = np.eye(4)
    sph = [[0.0, 0.0, -40.0, 5.0]]
    assert probe_sphere_clearance(body, t[None], sph)[0] == pytest.approx(
        -5.0 - probe.body_diameter_mm / 2.0
    )
    # beside the ball, 20 mm off the axis at the ball's height: the ball is nearest
    sph = [[20.0, 0.0, 0.0, 5.0]]
    assert probe_sphere_clearance(body, t[None], sph)[0] == pytest.approx(
        15.0 - probe.tip_diameter_mm / 2.0
    )


def test_joint_path_probe_clearance_sees_the_body_the_ball_alone_misses():
    """A sphere behind the ball on the tool axis (where the probe body is): the ball's own
    clearance says 33 mm of room, the whole probe's that the body is in it; on a J1 swing it
    agrees with a dense second sampling within half its 2 mm spacing."""
    from aracmm import kinematics as K
    from aracmm.config import load_model
    from aracmm.inspection.collision import ProbeBody
    from aracmm.metrology import joint_path_probe_clearance

    model = load_model()
    kin, body = model.kinematics, ProbeBody.from_probe(model.probe)
    q = kin.q_rest
    t = K.fk(kin, q[None])[0]
    behind = t[:3, 3] - 40.0 * t[:3, 2]
    sph = [[*behind, 5.0]]
    ball_only = joint_path_probe_clearance(kin, q, q, sph, _point_probe())
    assert ball_only - model.probe.tip_diameter_mm / 2.0 == pytest.approx(33.0, abs=1e-9)
    assert joint_path_probe_clearance(kin, q, q, sph, body) < 0.0
    # a J1 swing of 60 deg, a small sphere 12 mm ahead of the ball part of the way: the whole
    # probe's clearance equals the dense second implementation's
    q2 = q + np.radians([60.0, 0, 0, 0, 0, 0])
    mid = K.fk(kin, (q + 0.37 * (q2 - q))[None])[0]
    sph = [[*(mid[:3, 3] + 12.0 * mid[:3, 2]), 2.0]]
    got = joint_path_probe_clearance(kin, q, q2, sph, body)
    dense = K.fk(kin, q + np.linspace(0, 1, 20001)[:, None] * (q2 - q))
    from aracmm.inspection.collision import probe_sphere_clearance

    ref = float(probe_sphere_clearance(body, dense, sph).min())
    assert ref <= got <= ref + 1.0
    assert ref == pytest.approx(12.0 - 2.0 - model.probe.tip_diameter_mm / 2.0, abs=0.05)


@settings(max_examples=50, deadline=None)
@given(st.lists(st.lists(st.floats(-1e4, 1e4, allow_nan=False), min_size=6, max_size=6),
                min_size=1, max_size=30))  # fmt: skip
def test_format_bar_positions_round_trips_through_the_parser(rows):
    bars = np.array(rows, dtype=float).reshape(-1, 2, 3)
    back = parse_bar_positions(format_bar_positions(bars))
    assert back.shape == bars.shape
    assert np.allclose(back, bars, atol=5e-7, rtol=0)
