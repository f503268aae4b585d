"""``[[sphere]]`` objects of simulator world files, and the points and ball-bar worlds."""

from __future__ import annotations

import functools
import importlib.util
import itertools
import math
from pathlib import Path

import numpy as np
import pytest

from aracmm import kinematics as K
from aracmm import transforms as tf
from aracmm.config import load_model
from aracmm.errors import ConfigError
from aracmm.metrology import plan_sphere_waypoints, sphere_pattern
from aracmm.shapes import icosphere
from aracmm.sim.contact import closest_points
from aracmm.sim.world import SPHERE_MESH, load_world

ROOT = Path(__file__).resolve().parents[1]
POINTS = ROOT / "configs" / "sim" / "points.toml"
BALLBAR = ROOT / "configs" / "sim" / "ballbar.toml"
POSITIONS = ROOT / "examples" / "ballbar" / "positions.csv"
KIN = load_model(None).kinematics
TIP_RADIUS = 2.0  # the 4 mm tip ball of configs/ar3.toml

HEAD = 'name = "w"\nerrors = "ideal"\nseed = 1\n'


def _world(tmp_path: Path, text: str) -> Path:
    p = tmp_path / "w.toml"
    p.write_text(HEAD + text, encoding="utf-8")
    return p


def _sphere(name: str, center: str = "[300, 0, 50]", extra: str = "") -> str:
    return f'[[sphere]]\nname = "{name}"\ncenter_mm = {center}\ndiameter_mm = 10.0\n{extra}'


@functools.cache  # three tests ask for (5.0, 4)
def faceting_bound(radius: float, subdivisions: int) -> tuple[float, float]:
    """The largest radial gap between an icosphere and its sphere: (measured, derived bound).

    Measured: for every face, ``radius`` minus the distance from the centre to the face's
    closest point (the foot of the perpendicular where it falls inside the face, else a point
    of its boundary). Derived: the vertices lie on the sphere, so the foot is the face's
    circumcentre, at ``sqrt(R**2 - rho**2)`` from the centre (rho the circumradius); an acute
    triangle's largest angle is 60..90 deg, so rho = e_max / (2 sin A) <= e_max / sqrt(3); an
    obtuse face's closest point lies on its longest edge, less deep. Hence
    gap <= R - sqrt(R**2 - e_max**2 / 3).
    """
    mesh = icosphere(radius, subdivisions)
    tri = mesh.triangles
    # every face at once (the same Ericson closest point as one face at a time, 20480 faces)
    closest = closest_points(np.zeros((len(tri), 3)), tri)
    measured = radius - float(np.linalg.norm(closest, axis=1).min())
    e_max = float(np.linalg.norm(tri - np.roll(tri, 1, axis=1), axis=2).max())
    return measured, radius - math.sqrt(radius**2 - e_max**2 / 3.0)


def pattern_reachable(center: np.ndarray, diameter: float) -> bool:
    """The probe pointing down reaches the 9-point pattern's touch starts, ends and travel
    waypoints, and a travel point 40 mm over the centre."""
    c = np.asarray(center, dtype=float)
    pts = sphere_pattern(c, diameter, TIP_RADIUS, "9")
    ways = plan_sphere_waypoints(pts, c, diameter, TIP_RADIUS)
    where = [w for p, way in zip(pts, ways, strict=True) for w in (*way, p.start, p.end)]
    where.append(c + [0.0, 0.0, 40.0])
    return bool(K.ik(KIN, tf.approach_poses(np.array(where), (0, 0, -1))).ok.all())


# -- [[sphere]] in world files -------------------------------------------------------------------


def test_spheres_load_as_icospheres(tmp_path):
    p = _world(
        tmp_path,
        _sphere("a", "[300, 0, 50]")
        + _sphere("b", "[250.5, -40, 120]", "subdivisions = 2\n").replace("10.0", "25.0"),
    )
    w = load_world(p)
    assert [o.name for o in w.objects] == ["a", "b"]
    assert all(o.mesh_path == SPHERE_MESH for o in w.objects)
    a, b = w.objects
    assert a.triangles.shape == (20 * 4**4, 3, 3)  # default subdivisions 4
    assert b.triangles.shape == (20 * 4**2, 3, 3)
    assert np.array_equal(a.base_T_object[:3, :3], np.eye(3))
    assert np.array_equal(b.base_T_object[:3, 3], [250.5, -40, 120])
    for o, c, r in ((a, [300, 0, 50], 5.0), (b, [250.5, -40, 120], 12.5)):
        dist = np.linalg.norm(o.triangles.reshape(-1, 3) - c, axis=1)
        assert np.all(np.abs(dist - r) < 1e-9)
    names = [s.name for s in w.spheres]
    assert names == ["a", "b"]
    name, center, diameter = w.spheres[1]
    assert name == "b" and diameter == 25.0 and np.array_equal(center, [250.5, -40, 120])
    assert len(w.with_errors("realistic", 3).spheres) == 2  # kept by with_errors
    assert len(w.contact.triangles) == 5120 + 320


def test_spheres_and_meshes_together(tmp_path):
    from aracmm.io import write_stl

    m = icosphere(5.0, 1)
    write_stl(tmp_path / "ball.stl", m.vertices, m.faces)
    p = _world(
        tmp_path,
        '[[object]]\nname = "mesh"\nmesh = "ball.stl"\nposition_mm = [200, 0, 10]\n'
        + _sphere("ref"),
    )
    w = load_world(p)
    assert [o.name for o in w.objects] == ["mesh", "ref"]
    assert w.objects[0].sphere is None
    assert [s.name for s in w.spheres] == ["ref"]


@pytest.mark.parametrize(
    ("text", "needle"),
    [
        (_sphere("a", extra="colour = 1\n"), "sphere[1].colour: unknown key"),
        (_sphere("a") + _sphere("b", extra="size = 1\n"), "sphere[2].size: unknown key"),
        (_sphere("a") + _sphere("b").replace("10.0", "0.0"), "sphere[2].diameter_mm: must be >"),
        (_sphere("a").replace("10.0", "-3"), "sphere[1].diameter_mm: must be >"),
        (_sphere("a").replace("10.0", "500.5"), "sphere[1].diameter_mm: must be > 0 and <= 500"),
        (_sphere("a").replace("10.0", '"ten"'), "sphere[1].diameter_mm: must be a number"),
        (_sphere("a").replace("10.0", "true"), "sphere[1].diameter_mm: must be a number"),
        (_sphere("a").replace("diameter_mm = 10.0\n", ""), "sphere[1].diameter_mm: missing"),
        (_sphere("a", "[1, 2]"), "sphere[1].center_mm: must be a list of 3 numbers"),
        (_sphere("a", '"x"'), "sphere[1].center_mm: must be a list of 3 numbers"),
        (_sphere("a", "[1, 2, 1e9]"), "sphere[1].center_mm: each component"),
        ('[[sphere]]\nname = "a"\ndiameter_mm = 10.0\n', "sphere[1].center_mm: missing"),
        ("[[sphere]]\ncenter_mm = [0, 0, 0]\ndiameter_mm = 10.0\n", "sphere[1].name: missing"),
        (_sphere("a").replace('"a"', "3"), "sphere[1].name: must be a non-empty string"),
        (_sphere("a", extra="subdivisions = 0\n"), "sphere[1].subdivisions: must be between 1"),
        (_sphere("a", extra="subdivisions = 7\n"), "sphere[1].subdivisions: must be between 1"),
        (_sphere("a", extra="subdivisions = 2.0\n"), "sphere[1].subdivisions: must be an integer"),
        (_sphere("a") + _sphere("a"), "sphere[2].name: 'a' is used twice"),
        ("sphere = 3\n", "sphere: must be an array of [[sphere]] tables"),
        ("sphere = [1]\n", "sphere[1]: must be a table"),
    ],
)
def test_sphere_errors_name_the_file_and_key(tmp_path, text, needle):
    p = _world(tmp_path, text)
    with pytest.raises(ConfigError) as err:
        load_world(p)
    msg = str(err.value)
    assert needle in msg
    assert msg.startswith(str(p) + ": ") and "\n" not in msg


# -- faceting and contact ------------------------------------------------------------------------


@pytest.mark.parametrize("subdivisions", [1, 2, 3, 4, 5])
def test_faceting_error_is_below_the_derived_bound(subdivisions):
    r = 5.0
    measured, bound = faceting_bound(r, subdivisions)
    assert 0.0 < measured <= bound + 1e-12
    # the edges shrink by about 2 per subdivision (e_max ~= 1.323 R / 2**s): the gap is
    # ~0.29 R / 4**s (the docstring of aracmm.sim.world)
    assert measured <= 0.30 * r / 4**subdivisions
    assert measured >= 0.25 * r / 4**subdivisions


def test_faceting_error_of_the_default_balls():
    m10, b10 = faceting_bound(5.0, 4)
    m15, b15 = faceting_bound(7.5, 4)
    assert m10 == pytest.approx(0.00569, abs=1e-5) and m10 <= b10 + 1e-12
    assert m15 == pytest.approx(0.00853, abs=1e-5) and m15 <= b15 + 1e-12


def test_contact_finds_the_sphere(tmp_path):
    c = np.array([300.0, 20.0, 50.0])
    w = load_world(_world(tmp_path, _sphere("s", "[300, 20, 50]")))
    gap, _ = faceting_bound(5.0, 4)
    top = c[2] + 5.0
    # straight down onto the pole: touches at z = top + r within the faceting error
    hit = w.contact.first_contact([c + [0, 0, 40], c + [0, 0, 2]], radius=TIP_RADIUS)
    assert hit is not None and hit.source >= 0
    assert top + TIP_RADIUS - gap - 1e-9 <= hit.center[2] <= top + TIP_RADIUS + 1e-9
    assert np.allclose(hit.center[:2], c[:2])
    # sideways onto the equator, along -x
    hit = w.contact.first_contact([c + [30, 0, 0], c], radius=TIP_RADIUS)
    assert hit is not None and hit.source >= 0
    assert c[0] + 5 + TIP_RADIUS - gap - 1e-9 <= hit.center[0] <= c[0] + 5 + TIP_RADIUS + 1e-9
    assert np.dot(hit.normal, [1, 0, 0]) > 0.99
    # along every touch of the 25-point pattern: the ball stops at R + r from the centre
    for p in sphere_pattern(c, 10.0, TIP_RADIUS, "25"):
        hit = w.contact.first_contact([p.start, p.end], radius=TIP_RADIUS)
        assert hit is not None and hit.source >= 0
        d = float(np.linalg.norm(hit.center - c))
        assert 5.0 + TIP_RADIUS - gap - 1e-9 <= d <= 5.0 + TIP_RADIUS + 1e-9
    # a path past the ball misses it and meets the table
    hit = w.contact.first_contact([c + [0, 10, 40], c + [0, 10, -60]], radius=TIP_RADIUS)
    assert hit is not None and hit.source == -1 and hit.center[2] == pytest.approx(2.0)


# -- the points world ----------------------------------------------------------------------------


def test_points_world():
    w = load_world(POINTS)
    assert w.name == "points" and w.error_preset == "ideal" and w.seed == 1
    assert w.table_z_mm == 0.0
    spheres = {s.name: s for s in w.spheres}
    assert list(spheres) == ["near", "mid", "far"]
    for name, rho in (("near", 120.0), ("mid", 300.0), ("far", 500.0)):
        s = spheres[name]
        assert s.diameter == 10.0
        assert math.hypot(s.center[0], s.center[1]) == pytest.approx(rho, abs=0.01)
        assert s.center[2] - 5.0 >= 5.0
        assert pattern_reachable(s.center, s.diameter), name
    az = [math.degrees(math.atan2(s.center[1], s.center[0])) for s in w.spheres]
    assert len({round(a) for a in az}) == 3
    for a, b in itertools.combinations(w.spheres, 2):
        assert np.linalg.norm(a.center[:2] - b.center[:2]) >= 100.0


def test_near_base_cannot_be_reached_low():
    """Why the near sphere stands tall: at 120 mm from the J1 axis the pattern is out of reach
    low down."""
    near = load_world(POINTS).spheres[0]
    low = near.center.copy()
    low[2] = 150.0
    assert not pattern_reachable(low, 10.0)


# -- the ball-bar world --------------------------------------------------------------------------


def _positions() -> np.ndarray:
    lines = POSITIONS.read_text(encoding="utf-8").splitlines()
    assert lines[0] == "ax,ay,az,bx,by,bz"
    return np.array([[float(v) for v in line.split(",")] for line in lines[1:]])


def test_ballbar_world_matches_positions_csv():
    w = load_world(BALLBAR)
    assert w.error_preset == "ideal" and w.seed == 1 and w.table_z_mm == 0.0
    pos = _positions()
    assert len(pos) >= 20
    spheres = w.spheres
    assert len(spheres) == 2 * len(pos)
    for n, row in enumerate(pos, start=1):
        a, b = spheres[2 * n - 2], spheres[2 * n - 1]
        assert (a.name, b.name) == (f"bar{n:02d}_a", f"bar{n:02d}_b")
        assert a.diameter == b.diameter == 15.0
        assert np.allclose(a.center, row[:3], rtol=0, atol=1e-6)
        assert np.allclose(b.center, row[3:], rtol=0, atol=1e-6)
        assert abs(float(np.linalg.norm(b.center - a.center)) - 200.0) <= 1e-6


def test_ballbar_layout_constraints():
    w = load_world(BALLBAR)
    balls = np.array([s.center for s in w.spheres])
    i, j = np.triu_indices(len(balls), 1)
    assert np.linalg.norm(balls[i] - balls[j], axis=1).min() >= 45.0
    assert np.linalg.norm(balls[i, :2] - balls[j, :2], axis=1).min() >= 40.0
    assert np.all(balls[:, 2] - 7.5 >= 5.0)
    for s in w.spheres:
        assert pattern_reachable(s.center, s.diameter), s.name
    # a mix of orientations: horizontal and inclined 20..40 deg
    pos = _positions()
    inc = np.degrees(np.arcsin(np.abs(pos[:, 5] - pos[:, 2]) / 200.0))
    horizontal = inc < 1e-3
    assert horizontal.sum() >= 4 and (~horizontal).sum() >= 8
    assert np.all((inc[~horizontal] >= 20.0 - 1e-6) & (inc[~horizontal] <= 40.0 + 1e-6))


def test_ballbar_generator_is_deterministic_and_up_to_date():
    """make_ballbar.py regenerates exactly what is checked in (without writing anything)."""
    path = ROOT / "examples" / "ballbar" / "make_ballbar.py"
    spec = importlib.util.spec_from_file_location("make_ballbar", path)
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    bars = mod.generate()
    mod.check(bars)
    got = np.array([[*a, *b] for _, a, b in bars])
    assert np.allclose(got, _positions(), rtol=0, atol=5e-7)
