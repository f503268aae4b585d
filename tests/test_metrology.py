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
    assert len(PAPER_9) == 9 and len(ISO_25) == 25
    assert len(set(ISO_25)) == 25
    for pattern in (PAPER_9, ISO_25):
        assert all(-90 <= lat <= 90 for lat, _ in pattern)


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
