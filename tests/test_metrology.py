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
    joint_path_clearance,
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


def test_joint_path_clearance_analytic():
    from aracmm import kinematics as K
    from aracmm.config import load_model

    kin = load_model().kinematics
    q = kin.q_rest
    p = K.fk(kin, q[None])[0, :3, 3]
    sph = [[*(p + [30.0, 40.0, 0.0]), 10.0]]  # 50 mm away, radius 10
    assert joint_path_clearance(kin, q, q, sph) == pytest.approx(40.0, abs=1e-9)
    # turning J1 only swings the ball centre about the base's z axis: the clearance is the
    # least distance of the rotated point from the sphere's centre at the sampled angles
    q2 = q + np.radians([20.0, 0, 0, 0, 0, 0])
    samples = 24
    phi = np.radians(20.0) * np.linspace(0.0, 1.0, samples)
    cos, sin = np.cos(phi), np.sin(phi)
    rot = np.stack([cos * p[0] - sin * p[1], sin * p[0] + cos * p[1], np.full(samples, p[2])], 1)
    for centre, radius in ((p + [30.0, 40.0, 0.0], 10.0), (rot[13] + [0.0, 0.0, 25.0], 5.0)):
        expected = float(np.min(np.linalg.norm(rot - centre, axis=1))) - radius
        got = joint_path_clearance(kin, q, q2, [[*centre, radius]], samples=samples)
        assert got == pytest.approx(expected, abs=1e-9)
    # the second sphere sits 25 mm above the 14th sample: that is where the path comes closest
    assert got == pytest.approx(20.0, abs=1e-9)
    # of several spheres, the nearest counts
    both = [[*(p + [30.0, 40.0, 0.0]), 10.0], [*(rot[13] + [0.0, 0.0, 25.0]), 5.0]]
    assert joint_path_clearance(kin, q, q2, both) == pytest.approx(20.0, abs=1e-9)
