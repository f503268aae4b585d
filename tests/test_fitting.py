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


def _noisy_sphere(seed: int = 11, n: int = 12):
    rng = np.random.default_rng(seed)
    pattern = rng.uniform([-20, -180], [90, 180], (n, 2))
    return exact_sphere_points([10, 20, 30], 15.0, pattern) + rng.normal(0, 0.01, (n, 3))


def test_sphere_covariance_is_sigma2_inverse_normal_matrix_with_n_minus_k():
    """The covariance against an independent computation: the sphere's Jacobian written here
    (d r_i / d(c, R) = (-(p_i - c) / |p_i - c|, -1)), sigma^2 = sum r^2 / (n - 4)."""
    for n in (5, 8, 12, 40):  # few points: n - k and n differ a lot
        pts = _noisy_sphere(n, n)
        fit = F.fit_sphere(pts)
        d = pts - fit.center
        dist = np.linalg.norm(d, axis=1)
        r = dist - fit.radius
        np.testing.assert_allclose(fit.residuals, r, atol=1e-12)
        jac = np.column_stack([-d / dist[:, None], -np.ones(n)])
        expected = np.linalg.inv(jac.T @ jac) * (r @ r) / (n - 4)
        np.testing.assert_allclose(fit.covariance, expected, rtol=1e-6, atol=1e-18)
        np.testing.assert_allclose(fit.sigma_center, np.sqrt(np.diag(expected)[:3]), rtol=1e-6)
        assert fit.sigma_diameter == pytest.approx(2 * np.sqrt(expected[3, 3]), rel=1e-6)
    # no redundancy: no covariance
    exact = exact_sphere_points([0, 0, 0], 5.0, [(0, 0), (0, 90), (0, 180), (90, 0)])
    assert np.isnan(F.fit_sphere(exact).covariance).all()


def test_plane_covariance_offset_variance_is_sigma2_over_n():
    """For the plane through the centroid, the offset's variance is sigma^2 / n exactly (the
    tilt columns are orthogonal to it), sigma^2 = sum r^2 / (n - 3)."""
    rng = np.random.default_rng(5)
    for n in (4, 7, 30):
        pts = np.column_stack([rng.uniform(-20, 20, (n, 2)), rng.normal(0, 0.05, n)])
        fit = F.fit_plane(pts)
        r = (pts - fit.point) @ fit.normal
        s2 = float(r @ r) / (n - 3)
        assert fit.covariance[0, 0] == pytest.approx(s2 / n, rel=1e-9)
        # the tilts: sigma^2 (Q^T Q)^-1 over the in-plane coordinates, any in-plane basis
        q = pts - fit.point
        e1, e2 = F.perp_basis(fit.normal)
        jac = np.column_stack([np.ones(n), -(q @ e1), -(q @ e2)])
        tr = np.trace(np.linalg.inv(jac.T @ jac)[1:, 1:]) * s2
        assert np.trace(fit.covariance[1:, 1:]) == pytest.approx(tr, rel=1e-9)


def test_circle_covariance_centre_and_radius_with_2n_minus_6():
    """The circle's residuals are the pairs (h, rho - r) per point (2n of them, 6 parameters).
    The centre and radius block of sigma^2 (J^T J)^-1 does not depend on how the normal's two
    tilts are parametrised, so it is recomputed here with a normal of our own (rotation
    vectors) and a finite-difference Jacobian."""
    rng = np.random.default_rng(7)
    n = 9
    t = rng.uniform(0, 2 * np.pi, n)
    pts = np.stack([20 * np.cos(t), 20 * np.sin(t), rng.normal(0, 0.05, n)], axis=1)
    pts = pts @ Rotation.from_rotvec([0.3, -0.2, 0.1]).as_matrix().T + [100, 50, 20]
    pts[:, :2] += rng.normal(0, 0.05, (n, 2))
    fit = F.fit_circle(pts)

    def parts(x):
        c, r = x[:3], x[5]
        nn = Rotation.from_rotvec([x[3], x[4], 0.0]).apply(fit.normal)
        d = pts - c
        h = d @ nn
        rho = np.linalg.norm(d - h[:, None] * nn, axis=1)
        return np.concatenate([h, rho - r])

    x = np.array([*fit.center, 0.0, 0.0, fit.radius])
    res = parts(x)
    jac = np.empty((2 * n, 6))
    for k in range(6):
        e = np.zeros(6)
        e[k] = 1e-6
        jac[:, k] = (parts(x + e) - parts(x - e)) / 2e-6
    cov = np.linalg.inv(jac.T @ jac) * float(res @ res) / (2 * n - 6)
    keep = [0, 1, 2, 5]
    np.testing.assert_allclose(fit.covariance[np.ix_(keep, keep)], cov[np.ix_(keep, keep)],
                               rtol=1e-4)  # fmt: skip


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


def test_sphere_fit_from_a_far_start_converges_to_the_same_optimum():
    """Levenberg-Marquardt iterates to the optimum, not one Gauss-Newton step from the start:
    from a centre 6 mm off (radius 15) it lands where the algebraic start does."""
    pts = _noisy_sphere(13, 20)
    base = F.fit_sphere(pts)
    far = F.fit_sphere(pts, center0=base.center + [4.0, -3.0, 3.0])
    assert far.iterations > 2
    np.testing.assert_allclose(far.center, base.center, atol=1e-9)
    assert far.radius == pytest.approx(base.radius, abs=1e-9)
    # the optimum: residuals orthogonal to the Jacobian's columns
    d = pts - far.center
    u = d / np.linalg.norm(d, axis=1, keepdims=True)
    assert np.max(np.abs(u.T @ far.residuals)) < 1e-12 and abs(far.residuals.sum()) < 1e-12


def test_algebraic_sphere_of_coincident_points_is_an_error():
    with pytest.raises(F.FitError, match="degenerate"):
        F.sphere_algebraic(np.full((5, 3), 7.0))
