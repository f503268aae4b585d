"""The inspection's math: the cylinder fit, the plan's parser and its rings, and the
evaluation of features, against analytic cases and a second implementation (scipy)."""

from __future__ import annotations

import math
import re

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.optimize import least_squares

from aracmm.errors import ConfigError
from aracmm.fitting import FitError, fit_cylinder
from aracmm.inspection.evaluate import (
    evaluate_features,
    nominal_relations,
    point_result,
    summary,
)
from aracmm.inspection.plan import Tolerance, parse_plan, ring_points, spread_points


def _unit(v):
    v = np.asarray(v, dtype=float)
    return v / np.linalg.norm(v)


def _cylinder_points(c, a, r, n_per=8, heights=(-5.0, 0.0, 7.0), phase=0.3):
    a = _unit(a)
    u = np.cross(a, [1.0, 0.0, 0.0] if abs(a[0]) < 0.9 else [0.0, 1.0, 0.0])
    u = _unit(u)
    v = np.cross(a, u)
    t = phase + 2 * np.pi * np.arange(n_per) / n_per
    return np.vstack(
        [c + h * a + r * (np.cos(t)[:, None] * u + np.sin(t)[:, None] * v) for h in heights]
    )


# ----------------------------------------------------------------------------- cylinder fit


@settings(max_examples=40, deadline=None)
@given(
    theta=st.floats(0.0, 1.2),
    phi=st.floats(-math.pi, math.pi),
    r=st.floats(1.0, 60.0),
    cx=st.floats(-300.0, 300.0),
)
def test_cylinder_fit_recovers_an_exact_cylinder(theta, phi, r, cx):
    a = np.array(
        [math.sin(theta) * math.cos(phi), math.sin(theta) * math.sin(phi), math.cos(theta)]
    )
    c = np.array([cx, 40.0, -12.0])
    p = _cylinder_points(c, a, r)
    # start from a nominal axis a few degrees off, as a plan's nominal is
    fit = fit_cylinder(p, axis0=_unit(a + [0.03, -0.02, 0.01]))
    assert fit.radius == pytest.approx(r, abs=1e-7 * max(1.0, r))
    assert abs(abs(fit.axis @ a) - 1.0) < 1e-10
    d = fit.point - c
    assert np.linalg.norm(d - (d @ a) * a) < 1e-7 * max(1.0, r)
    assert fit.form < 1e-7


def test_cylinder_fit_matches_scipy_on_noisy_points():
    rng = np.random.default_rng(7)
    a = _unit([0.1, -0.05, 1.0])
    c = np.array([10.0, -3.0, 5.0])
    p = _cylinder_points(c, a, 6.0, n_per=10, heights=(-8, -3, 2)) + rng.normal(0, 0.01, (30, 3))
    fit = fit_cylinder(p, axis0=[0, 0, 1])

    # the second implementation: axis through (x0, y0, 0) with direction (tx, ty, 1), radius
    def res(x):
        d = _unit([x[2], x[3], 1.0])
        q = p - np.array([x[0], x[1], 0.0])
        return np.linalg.norm(np.cross(q, d), axis=1) - x[4]

    ref = least_squares(res, [9.0, -2.0, 0.0, 0.0, 5.0], xtol=1e-15, ftol=1e-15, gtol=1e-15)
    d_ref = _unit([ref.x[2], ref.x[3], 1.0])
    assert fit.radius == pytest.approx(ref.x[4], abs=1e-8)
    assert abs(fit.axis @ d_ref) == pytest.approx(1.0, abs=1e-12)
    assert np.sort(fit.residuals) == pytest.approx(np.sort(res(ref.x)), abs=1e-8)
    assert fit.covariance.shape == (5, 5)


def test_cylinder_fit_refuses_a_single_circle():
    p = _cylinder_points(np.zeros(3), [0, 0, 1], 5.0, heights=(0.0,))
    with pytest.raises(FitError, match="one circle"):
        fit_cylinder(p, axis0=[0, 0, 1])


# ------------------------------------------------------------------------------------ plan


@settings(max_examples=30, deadline=None)
@given(
    theta=st.floats(0.0, 3.0),
    dia=st.floats(2.0, 80.0),
    count=st.integers(3, 24),
    start=st.floats(-180.0, 180.0),
    kind=st.sampled_from(["hole", "boss"]),
)
def test_ring_points_lie_on_the_nominal_cylinder(theta, dia, count, start, kind):
    axis = np.array([math.sin(theta), 0.0, math.cos(theta)])
    centre = np.array([5.0, 6.0, 7.0])
    pts, normals = ring_points(centre, axis, dia, [2.0, 9.0], count, start, kind)
    assert pts.shape == (2 * count, 3)
    d = pts - centre
    radial = d - (d @ axis)[:, None] * axis
    assert np.linalg.norm(radial, axis=1) == pytest.approx(np.full(2 * count, dia / 2), rel=1e-12)
    assert sorted(set(np.round(-(d @ axis), 9))) == [2.0, 9.0]
    # outward normals of the material: towards the axis in a hole, away from it on a boss
    sign = -1.0 if kind == "hole" else 1.0
    assert np.einsum("ij,ij->i", normals, radial) == pytest.approx(
        sign * dia / 2 * np.ones(2 * count)
    )


PLAN = """
tolerance_mm = 0.1
[[point]]
name = "side"
at = [0.0, 10.0, 5.0]
normal = [0.0, -1.0, 0.0]
[[feature]]
name = "top"
type = "plane"
points = [[10, 10, 20], [50, 10, 20], [30, 40, 20]]
normal = [0, 0, 1]
flatness_tol_mm = 0.02
[[feature]]
name = "floor"
type = "plane"
points = [[60, 10, 12], [90, 10, 12], [75, 40, 12]]
normal = [0, 0, 1]
[[feature]]
name = "hole"
type = "cylinder"
kind = "hole"
center = [30.0, 25.0, 20.0]
diameter_mm = 12.0
depths_mm = [4.0, 12.0]
count = 6
diameter_tol_mm = 0.05
position_tol_mm = 0.1
form_tol_mm = 0.03
[[feature]]
name = "boss"
type = "circle"
kind = "boss"
center = [70.0, 25.0, 22.0]
diameter_mm = 16.0
depths_mm = [5.0]
[[feature]]
name = "step"
type = "step"
between = ["top", "floor"]
nominal_mm = 8.0
tol_mm = 0.05
[[feature]]
name = "spacing"
type = "distance"
between = ["hole", "boss"]
nominal_mm = 40.0
[[feature]]
name = "parallel"
type = "angle"
between = ["top", "floor"]
nominal_deg = 0.0
tol_deg = 0.1
"""


def test_the_plan_parses_into_touches_and_features():
    plan = parse_plan(PLAN, "plan.toml")
    names = [p.name for p in plan.points]
    assert names[0] == "side" and len(names) == 1 + 3 + 3 + 12 + 8
    assert plan.points[0].tolerance == Tolerance(-0.1, 0.1)
    hole = plan.feature("hole")
    assert hole.tolerances["diameter"] == Tolerance(-0.05, 0.05)
    assert hole.tolerances["position"] == Tolerance(0.0, 0.1)
    assert plan.feature("top").tolerances["form"] == Tolerance(0.0, 0.02)
    assert nominal_relations(plan) == pytest.approx({"step": 8.0, "spacing": 40.0, "parallel": 0.0})


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (("flatness_tol_mm = 0.02", "flatnes_tol_mm = 0.02"), "unknown key"),
        (
            ('between = ["top", "floor"]\nnominal_mm', 'between = ["top", "nope"]\nnominal_mm'),
            "not a feature",
        ),
        (('between = ["hole", "boss"]', 'between = ["hole", "top"]'), "needs a circle or cylinder"),
        (("depths_mm = [4.0, 12.0]", "depths_mm = [4.0]"), "2 different depth"),
        (('name = "floor"', 'name = "top"'), "two features"),
        (("normal = [0.0, -1.0, 0.0]", ""), "give its normal"),
        (("count = 6", "count = 2.5"), "integer"),
        (("tolerance_mm = 0.1", "tolerance_mm = [0.1, -0.1]"), "lo < hi"),
        (("diameter_mm = 12.0", "diameter_mm = -12.0"), "diameter_mm"),
    ],
)
def test_a_bad_plan_is_one_clear_error(edit, message):
    text = PLAN.replace(*edit, 1)
    assert text != PLAN
    with pytest.raises(ConfigError, match=message) as info:
        parse_plan(text, "plan.toml")
    assert str(info.value).startswith("plan.toml")
    assert "\n" not in str(info.value)


def test_points_off_the_cad_surface_are_refused():
    def query(pts):  # the surface is the plane z = 20
        cp = pts.copy()
        cp[:, 2] = 20.0
        return cp, np.tile([0.0, 0.0, 1.0], (len(pts), 1))

    text = "[[point]]\nname = 'a'\nat = [1, 2, 20.01]\n[[point]]\nname = 'b'\nat = [1, 2, 20.3]\n"
    with pytest.raises(ConfigError, match=re.escape("'b' at [1, 2, 20.3] is 0.300 mm from")):
        parse_plan(text, "p.toml", query)
    plan = parse_plan(text.replace("20.3", "20.02"), "p.toml", query)
    assert plan.points[1].normal == pytest.approx([0, 0, 1])  # taken from the mesh


# ------------------------------------------------------------------------------ evaluation


def _measure(plan, truth, r=2.0):
    """Ball centres touching the true surface ``truth(point) -> (surface point, normal)``."""
    out = {}
    for p in plan.points:
        s, n = truth(p)
        out[p.name] = point_result(p, s + r * n, r)
    return out


def test_features_of_a_known_deviated_part():
    plan = parse_plan(PLAN, "plan.toml")
    r = 2.0
    hole_c = np.array([30.03, 24.96, 20.0])  # the hole moved by (0.03, -0.04): 0.05 mm
    hole_d = 12.04
    boss_c = np.array([70.0, 25.0, 22.0])
    tilt = math.radians(0.05)  # the floor tilted 0.05 deg about x and 0.02 mm lower
    n_floor = np.array([0.0, -math.sin(tilt), math.cos(tilt)])

    def truth(p):
        if p.feature == "hole":
            d = p.at - hole_c
            d[2] = 0.0
            e = d / np.linalg.norm(d)
            return np.array([*(hole_c[:2] + hole_d / 2 * e[:2]), p.at[2]]), -e
        if p.feature == "floor":
            # the point of the tilted plane through (75, 25, 11.98) above p.at
            z = 11.98 - ((p.at[:2] - [75.0, 25.0]) @ n_floor[:2]) / n_floor[2]
            return np.array([p.at[0], p.at[1], z]), n_floor
        if p.name == "side":
            return p.at + [0.0, -0.15, 0.0], p.normal  # 0.15 mm proud: out of +-0.1
        return p.at, p.normal

    res = _measure(plan, truth, r)
    assert res["side"].deviation == pytest.approx(0.15)
    assert res["side"].status == "out"
    assert res["top-1"].deviation == pytest.approx(0.0, abs=1e-12)
    rows = {(x.feature, x.quantity): x for x in evaluate_features(plan, res, r)}
    assert rows["hole", "diameter"].measured == pytest.approx(hole_d, abs=1e-7)
    assert rows["hole", "diameter"].passed is True  # 0.04 within +-0.05
    assert rows["hole", "position"].measured == pytest.approx(0.05, abs=1e-7)
    assert rows["hole", "cylindricity"].measured == pytest.approx(0.0, abs=1e-7)
    assert rows["boss", "diameter"].measured == pytest.approx(16.0, abs=1e-7)
    assert rows["top", "flatness"].measured == pytest.approx(0.0, abs=1e-9)
    assert rows["parallel", "angle"].measured == pytest.approx(0.05, abs=1e-6)
    assert rows["parallel", "angle"].passed is True
    # the floor's centroid (75, 20, z) is 0.02 + 5 tan(0.05 deg) lower than nominal
    step = 8.0 + 0.02 + 5.0 * math.tan(tilt)
    assert rows["step", "step"].measured == pytest.approx(step, abs=1e-6)
    d = boss_c[:2] - hole_c[:2]
    assert rows["spacing", "distance"].measured == pytest.approx(np.linalg.norm(d), abs=1e-6)
    s = summary(list(res.values()), list(rows.values()))
    assert s["out"] == 1 and s["ok"] == len(res) - 1
    assert s["features_fail"] == 0


def test_missing_points_leave_a_feature_unmeasured_not_wrong():
    plan = parse_plan(PLAN, "plan.toml")
    res = _measure(plan, lambda p: (p.at, p.normal))
    for k in range(1, 12):  # 11 of the 12 hole touches lost: 1 left, 5 needed
        p = res[f"hole-{k}"].point
        res[p.name] = point_result(p, None, 2.0, "missing")
    rows = evaluate_features(plan, res, 2.0)
    hole = [x for x in rows if x.feature == "hole"]
    assert [x.quantity for x in hole] == ["diameter", "position", "cylindricity"]
    assert all(x.measured is None and x.passed is None for x in hole)
    assert "1 of 12 points measured" in hole[0].note
    spacing = next(x for x in rows if x.feature == "spacing")
    assert spacing.measured is None and "hole" in spacing.note
    with pytest.raises(ValueError):
        point_result(plan.points[0], None, 2.0, "ok")


def test_spread_points_are_spread_and_seeded():
    rng = np.random.default_rng(3)
    cand = rng.random((2000, 3)) * [100, 60, 0]
    a = spread_points(cand, 20, seed=1)
    assert np.array_equal(a, spread_points(cand, 20, seed=1))
    assert len(set(a.tolist())) == 20
    chosen = cand[a]
    gaps = np.linalg.norm(chosen[:, None] - chosen[None], axis=2) + np.eye(20) * 1e9
    # farthest-point sampling: no two closer than the covering radius it leaves behind
    cover = np.linalg.norm(cand[:, None] - chosen[None], axis=2).min(axis=1).max()
    assert gaps.min() >= cover - 1e-9
    assert np.array_equal(spread_points(cand[:5], 20), np.arange(5))
