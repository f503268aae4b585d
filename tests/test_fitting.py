"""Geometric fits against NIST certified data, analytic cases, brute force and invariances."""

from __future__ import annotations

import itertools
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from aracmm import fitting as F

NIST = Path(__file__).parent / "data" / "nist-spheres"
SETS = ["sph11", "sph14", "sph16", "sph20"]


def load_nist(name: str) -> tuple[np.ndarray, np.ndarray]:
    lines = (NIST / f"{name}.ds").read_text().split("\n")
    n = int(lines[0])
    pts = np.array([[float(v) for v in ln.split()] for ln in lines[1 : n + 1]])
    assert pts.shape == (n, 3)
    cert = np.array([float(v) for v in (NIST / f"{name}.fit").read_text().split()])
    return pts, cert


@pytest.mark.parametrize("name", SETS)
def test_sphere_fit_reproduces_nist_certified_values(name):
    pts, cert = load_nist(name)
    fit = F.fit_sphere(pts)
    assert np.max(np.abs(fit.center - cert[:3])) < 1e-9
    assert abs(fit.diameter - cert[3]) < 1e-9
    # the least-squares optimum: the residuals are orthogonal to the Jacobian's columns
    d = pts - fit.center
    u = d / np.linalg.norm(d, axis=1, keepdims=True)
    assert np.max(np.abs(u.T @ fit.residuals)) < 1e-10
    assert abs(fit.residuals.sum()) < 1e-10


def test_algebraic_fit_alone_is_not_good_enough():
    worst = 0.0
    for name in SETS:
        pts, cert = load_nist(name)
        c, r = F.sphere_algebraic(pts)
        worst = max(worst, float(np.max(np.abs(c - cert[:3]))), abs(2 * r - cert[3]))
    assert worst > 1e-5  # the algebraic (Kasa) fit is off by ~1e-4 mm on these sets


def exact_sphere_points(center, radius, lat_lon_deg):
    lat, lon = np.radians(np.asarray(lat_lon_deg, dtype=float)).T
    d = np.stack([np.cos(lat) * np.cos(lon), np.cos(lat) * np.sin(lon), np.sin(lat)], axis=1)
    return np.asarray(center) + radius * d


PAPER_9 = [(0, 0), (0, 90), (0, 180), (0, -90), (45, 0), (45, 90), (45, 180), (45, -90), (90, 0)]
ISO_25 = (
    [(90, 0)]
    + [(60, lon) for lon in range(0, 360, 90)]
    + [(30, lon) for lon in range(45, 360, 45)]
    + [(30, 0)]
    + [(0, lon) for lon in range(0, 360, 45)]
    + [(-30, lon) for lon in range(30, 360, 90)]
)


@pytest.mark.parametrize("pattern", [PAPER_9, ISO_25], ids=["9-point", "25-point"])
@pytest.mark.parametrize("radius", [5.0, 12.7, 25.0])
def test_exact_sphere_patterns(pattern, radius):
    center = np.array([321.5, -87.25, 41.0])
    pts = exact_sphere_points(center, radius, pattern)
    fit = F.fit_sphere(pts)
    assert np.max(np.abs(fit.center - center)) < 1e-9
    assert abs(fit.radius - radius) < 1e-9
    assert fit.form < 1e-9


@settings(max_examples=60, deadline=None)
@given(
    st.integers(0, 2**32 - 1),
    st.floats(-500, 500),
    st.floats(1.0, 50.0),
)
def test_sphere_fit_is_rigid_invariant(seed, shift, radius):
    rng = np.random.default_rng(seed)
    pts = exact_sphere_points([0, 0, 0], radius, rng.uniform([-60, -180], [90, 180], (12, 2)))
    pts += rng.normal(0, 0.01, pts.shape)
    base = F.fit_sphere(pts)
    rot = Rotation.random(random_state=seed).as_matrix()
    moved = pts @ rot.T + shift
    fit = F.fit_sphere(moved)
    assert abs(fit.radius - base.radius) < 1e-9 * radius
    assert np.allclose(fit.center, rot @ base.center + shift, atol=1e-8)


def test_sphere_covariance_matches_scatter():
    rng = np.random.default_rng(1)
    pattern = rng.uniform([-20, -180], [90, 180], (30, 2))
    clean = exact_sphere_points([10, 20, 30], 15.0, pattern)
    sigma = 0.005
    fits = [F.fit_sphere(clean + rng.normal(0, sigma, clean.shape)) for _ in range(400)]
    radii = np.array([f.radius for f in fits])
    predicted = np.median([np.sqrt(f.covariance[3, 3]) for f in fits])
    assert 0.8 < radii.std() / predicted < 1.25


def test_plane_fit_exact_and_noisy():
    rng = np.random.default_rng(2)
    n = np.array([0.2, -0.3, 0.93])
    n /= np.linalg.norm(n)
    u = np.cross(n, [1.0, 0, 0])
    u /= np.linalg.norm(u)
    w = np.cross(n, u)
    ab = rng.uniform(-50, 50, (40, 2))
    pts = np.array([5.0, 6.0, 7.0]) + ab[:, :1] * u + ab[:, 1:] * w
    fit = F.fit_plane(pts)
    assert np.allclose(fit.normal, n, atol=1e-12)
    assert fit.form < 1e-10
    off = rng.normal(0, 0.02, 40)
    noisy = F.fit_plane(pts + off[:, None] * n)
    # the residuals are the offsets minus their mean (minus the fitted tilt)
    assert noisy.rms <= np.sqrt(np.mean((off - off.mean()) ** 2)) + 1e-12
    with pytest.raises(F.FitError, match="collinear"):
        F.fit_plane(np.outer(np.arange(5.0), [1, 2, 3]))


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 2**32 - 1), st.floats(2.0, 80.0), st.floats(20.0, 350.0))
def test_circle_fit_exact(seed, radius, arc_deg):
    rng = np.random.default_rng(seed)
    n = Rotation.random(random_state=seed).as_matrix()[:, 2]
    u, w = F.perp_basis(n)
    t = np.radians(rng.uniform(0, arc_deg, 12))
    c = rng.uniform(-300, 300, 3)
    pts = c + radius * (np.cos(t)[:, None] * u + np.sin(t)[:, None] * w)
    fit = F.fit_circle(pts)
    assert abs(fit.radius - radius) < 1e-9 * max(1.0, radius)
    assert np.allclose(fit.center, c, atol=1e-8)
    assert abs(abs(fit.normal @ n) - 1.0) < 1e-12
    assert fit.form < 1e-8


def test_circle_fit_minimises_3d_distance():
    """Points off the plane: the fit's cost is no larger than at nearby perturbed circles."""
    rng = np.random.default_rng(3)
    t = rng.uniform(0, 2 * np.pi, 25)
    pts = np.stack([20 * np.cos(t), 20 * np.sin(t), rng.normal(0, 0.05, 25)], axis=1)
    pts[:, :2] += rng.normal(0, 0.05, (25, 2))
    fit = F.fit_circle(pts)

    def cost(c, n, r):
        d = pts - c
        h = d @ n
        rho = np.linalg.norm(d - h[:, None] * n, axis=1)
        return np.sum(h**2 + (rho - r) ** 2)

    best = cost(fit.center, fit.normal, fit.radius)
    assert best == pytest.approx(np.sum(fit.residuals**2), rel=1e-9)
    for _ in range(200):
        dn = fit.normal + rng.normal(0, 1e-3, 3)
        assert (
            cost(
                fit.center + rng.normal(0, 1e-3, 3),
                dn / np.linalg.norm(dn),
                fit.radius + rng.normal(0, 1e-3),
            )
            >= best
        )


def brute_enclosing(pts):
    best = (None, np.inf)
    for k in (1, 2, 3, 4):
        for sub in itertools.combinations(range(len(pts)), k):
            s = pts[list(sub)]
            if k == 1:
                c = s[0]
            else:
                m = s[1:] - s[0]
                g = m @ m.T
                if abs(np.linalg.det(g)) < 1e-9:
                    continue
                c = s[0] + m.T @ np.linalg.solve(g, 0.5 * np.sum(m * m, axis=1))
            r = np.max(np.linalg.norm(pts - c, axis=1))
            if r < best[1]:
                best = (c, r)
    return best


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 2**32 - 1), st.integers(1, 9))
def test_min_enclosing_sphere_equals_brute_force(seed, n):
    pts = np.random.default_rng(seed).normal(0, 0.05, (n, 3)) + [300, 0, 100]
    c, r = F.min_enclosing_sphere(pts)
    assert np.all(np.linalg.norm(pts - c, axis=1) <= r + 1e-9)
    _, rb = brute_enclosing(pts)
    assert r == pytest.approx(rb, abs=1e-9)


def test_fit_errors_are_clean():
    with pytest.raises(F.FitError, match="at least 4 points"):
        F.fit_sphere(np.zeros((3, 3)))
    with pytest.raises(F.FitError, match="coplanar"):
        F.fit_sphere(np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0], [2, 3, 0.0]]))
    with pytest.raises(F.FitError, match="NaN"):
        F.fit_sphere(np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [np.nan, 1, 0.0]]))
    with pytest.raises(F.FitError, match=r"shape \(N, 3\)"):
        F.fit_circle(np.zeros((5, 2)))
