"""Exact swept-ball contact against triangles and planes (the simulator's probe trigger)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from aracmm.geometry import closest_point_on_triangle, closest_points
from aracmm.sim.contact import ContactWorld

TRI = np.array([[[0.0, 0.0, 0.0], [10.0, 0.0, 0.0], [0.0, 10.0, 0.0]]])


def dist_to_triangle(x, tri):
    return float(np.linalg.norm(x - closest_point_on_triangle(x, tri)))


def test_ball_down_onto_face():
    w = ContactWorld(TRI)
    c = w.first_contact([[2.0, 2.0, 5.0], [2.0, 2.0, -5.0]], radius=2.0)
    assert c is not None
    assert c.piece == 0 and c.t == pytest.approx(0.3, abs=1e-12)  # centre at z = 2
    assert np.allclose(c.center, [2, 2, 2]) and np.allclose(c.point, [2, 2, 0])
    assert np.allclose(c.normal, [0, 0, 1]) and c.source == 0


def test_ball_onto_edge_and_vertex():
    w = ContactWorld(TRI)
    # beside the hypotenuse-free edge y = 0, coming down at y = -1: touches the edge when
    # the centre is at height sqrt(r^2 - 1)
    c = w.first_contact([[5.0, -1.0, 5.0], [5.0, -1.0, -5.0]], radius=2.0)
    assert c.center[2] == pytest.approx(np.sqrt(3.0), abs=1e-12)
    assert np.allclose(c.point, [5, 0, 0], atol=1e-12)
    # past the corner at the origin, diagonally
    c = w.first_contact([[-1.0, -1.0, 5.0], [-1.0, -1.0, -5.0]], radius=2.0)
    assert c.center[2] == pytest.approx(np.sqrt(2.0), abs=1e-12)
    assert np.allclose(c.point, [0, 0, 0], atol=1e-12)
    # far outside: no contact
    assert w.first_contact([[-5.0, -5.0, 5.0], [-5.0, -5.0, -5.0]], radius=2.0) is None


def test_already_touching_and_plane():
    w = ContactWorld(TRI, planes=[([0, 0, -3.0], [0, 0, 1.0])])
    c = w.first_contact([[1.0, 1.0, 1.0], [1.0, 1.0, 3.0]], radius=2.0)
    assert c.already_touching and c.source == 0
    # beside the triangle, the table at z = -3 is hit when the centre reaches z = -1
    c = w.first_contact([[20.0, 20.0, 5.0], [20.0, 20.0, 0.0], [20.0, 20.0, -5.0]], radius=2.0)
    assert c.source == -1 and c.piece == 1
    assert c.center[2] == pytest.approx(-1.0) and c.t == pytest.approx(0.2)


def test_first_piece_wins_over_later_closer_surface():
    far = TRI + [0, 0, -20.0]
    w = ContactWorld(np.concatenate([TRI + [0, 0, 0.0], far]))
    path = np.array([[2.0, 2.0, 10.0], [2.0, 2.0, 3.0], [2.0, 2.0, 1.0], [2.0, 2.0, -30.0]])
    c = w.first_contact(path, radius=1.0)
    assert c.piece == 1 and c.source == 0 and c.center[2] == pytest.approx(1.0)


def test_long_stepped_path_batches():
    zs = np.linspace(50.0, -50.0, 5001)  # 20 um steps, more pieces than one batch
    path = np.column_stack([np.full_like(zs, 3.0), np.full_like(zs, 3.0), zs])
    c = ContactWorld(TRI).first_contact(path, radius=2.0)
    assert c.center[2] == pytest.approx(2.0, abs=1e-12)
    assert path[c.piece, 2] >= 2.0 >= path[c.piece + 1, 2]


@settings(max_examples=150, deadline=None)
@given(st.integers(0, 2**32 - 1))
def test_sweep_matches_dense_sampling(seed):
    rng = np.random.default_rng(seed)
    tri = rng.uniform(-5, 5, (1, 3, 3))
    a = rng.uniform(-8, 8, 3)
    b = rng.uniform(-8, 8, 3)
    r = rng.uniform(0.2, 2.0)
    c = ContactWorld(tri).first_contact([a, b], radius=r)
    ts = np.linspace(0.0, 1.0, 20001)
    pts = a + ts[:, None] * (b - a)
    d = np.linalg.norm(pts - closest_points(pts, np.repeat(tri, len(ts), axis=0)), axis=1)
    hit = np.nonzero(d <= r)[0]
    if hit.size == 0:
        # no sample within r: any contact must be a graze between samples
        assert c is None or np.min(d) - r < np.linalg.norm(b - a) / 20000
        return
    assert c is not None
    t_dense = ts[hit[0]]
    assert t_dense - 1.0 / 20000 - 1e-9 <= c.t <= t_dense + 1e-9
    if c.t > 0:
        assert dist_to_triangle(c.center, tri[0]) == pytest.approx(r, abs=1e-9)


@settings(max_examples=200, deadline=None)
@given(st.integers(0, 2**32 - 1))
def test_closest_point_against_barycentric_search(seed):
    rng = np.random.default_rng(seed)
    tri = rng.uniform(-5, 5, (3, 3))
    x = rng.uniform(-10, 10, 3)
    q = closest_point_on_triangle(x, tri)
    u, v = np.meshgrid(np.linspace(0, 1, 301), np.linspace(0, 1, 301))
    m = (u + v) <= 1.0
    samples = tri[0] + u[m, None] * (tri[1] - tri[0]) + v[m, None] * (tri[2] - tri[0])
    dmin = np.min(np.linalg.norm(samples - x, axis=1))
    dq = np.linalg.norm(q - x)
    assert dq <= dmin + 1e-9
    assert dq >= dmin - 0.05  # the grid's own resolution


@pytest.mark.parametrize("seed", range(5))
def test_block_broad_phase_finds_exactly_the_brute_force_candidates(seed):
    """The spatially sorted blocks only prune: every triangle whose box meets the query box is
    returned, and nothing else (also across block borders and for many scattered objects)."""
    rng = np.random.default_rng(seed)
    centres = rng.uniform(-300, 300, (40, 3))
    tri = (centres[:, None, None, :] + rng.normal(0, 8, (40, 50, 3, 3))).reshape(-1, 3, 3)
    world = ContactWorld(tri)
    assert sorted(world.index) == list(range(len(tri)))  # all kept, each once
    assert np.array_equal(world.triangles, tri[world.index])
    for _ in range(50):
        lo = rng.uniform(-320, 300, 3)
        hi = lo + rng.uniform(0, 120, 3)
        brute = np.nonzero(np.all((world.hi >= lo) & (world.lo <= hi), axis=1))[0]
        assert np.array_equal(np.sort(world.candidates(lo, hi)), brute)
