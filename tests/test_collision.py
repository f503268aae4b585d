"""aracmm.inspection.collision: exact segment-triangle distances, the probe's capsules against a
mesh at poses and over straight moves, and the [probe] keys they come from.

References: brute force (every pair, dense sampling of both the segment and the triangle),
analytic cases, rigid-motion invariance (hypothesis), dense sampling of a swept move.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from aracmm import transforms as tf
from aracmm.config import load_model
from aracmm.errors import ConfigError, PlanError
from aracmm.geometry import closest_points_on_triangles
from aracmm.inspection import collision as C
from aracmm.shapes import box_mesh, grid_mesh

MODEL = load_model()
BODY = C.ProbeBody.from_probe(MODEL.probe)
R_TIP, R_STY, R_BODY = BODY.radii


def _down(xyz) -> np.ndarray:
    """Tool poses pointing straight down at ball centres ``(N, 3)``."""
    p = np.atleast_2d(np.asarray(xyz, dtype=float))
    return tf.pose(p, np.radians(np.tile([180.0, 0.0, 0.0], (len(p), 1))))


def _sampled(p, q, tri, n_seg=400, n_tri=80) -> float:
    """Distance by dense sampling of both the segment and the triangle."""
    s = np.linspace(0.0, 1.0, n_seg)[:, None]
    seg = p + s * (q - p)
    w = np.array([(i / n_tri, j / n_tri) for i in range(n_tri + 1) for j in range(n_tri + 1 - i)])
    pts = tri[0] + w[:, :1] * (tri[1] - tri[0]) + w[:, 1:] * (tri[2] - tri[0])
    d2 = np.sum(seg * seg, 1)[:, None] + np.sum(pts * pts, 1)[None] - 2 * seg @ pts.T
    return float(np.sqrt(max(d2.min(), 0.0)))


def _seg_point_exact(p, q, tri, n_seg=4000) -> float:
    """The segment sampled densely, each sample's exact distance to the triangle."""
    s = np.linspace(0.0, 1.0, n_seg)[:, None]
    seg = p + s * (q - p)
    t = np.broadcast_to(tri, (n_seg, 3, 3))
    c, _ = closest_points_on_triangles(seg, t[:, 0], t[:, 1], t[:, 2])
    return float(np.linalg.norm(seg - c, axis=1).min())


# --------------------------------------------------------------------------------------------
# segment - triangle


def test_segment_triangle_against_dense_sampling() -> None:
    rng = np.random.default_rng(11)
    k = 120
    p = rng.normal(size=(k, 3)) * 3
    q = p + rng.normal(size=(k, 3)) * 3
    tri = rng.normal(size=(k, 3, 3)) * 3
    d, on_s, on_t = C.segment_triangle_distance(p, q, tri)
    # the returned points realise the distance
    assert np.allclose(np.linalg.norm(on_s - on_t, axis=1), d, atol=1e-9)
    for i in range(k):
        sampled = _sampled(p[i], q[i], tri[i])
        exact_seg = _seg_point_exact(p[i], q[i], tri[i])
        # never above a realised distance; within the samplings' resolution of them
        assert d[i] <= exact_seg + 1e-9 and d[i] <= sampled + 1e-9
        seg_h = np.linalg.norm(q[i] - p[i]) / 3999
        assert exact_seg - d[i] <= seg_h + 1e-9
        tri_h = max(np.linalg.norm(tri[i][a] - tri[i][b]) for a, b in ((0, 1), (1, 2), (2, 0)))
        assert sampled - d[i] <= np.linalg.norm(q[i] - p[i]) / 399 + tri_h / 80 + 1e-9
        # the point on the segment is on it, the point on the triangle in it
        assert _seg_point_exact(on_t[i], on_t[i], tri[i], 1) <= 1e-9
    assert (d == 0).sum() > 5 and (d > 0).sum() > 50  # crossings and gaps both exercised


TRI = np.array([[0.0, 0.0, 0.0], [10.0, 0.0, 0.0], [0.0, 10.0, 0.0]])


@pytest.mark.parametrize(
    ("p", "q", "expected"),
    [
        ((1, 1, 3), (4, 2, 3), 3.0),  # parallel to the face, above it
        ((1, 1, 3), (2, 2, -3), 0.0),  # crossing the face
        ((1, 1, 0), (1, 1, 5), 0.0),  # touching: an end on the face
        ((2, 2, 1.5), (2, 2, 9), 1.5),  # the near end over the inside
        ((-3, -4, 0), (-3, -4, 7), 5.0),  # beside vertex 0, in its plane at one end
        ((5, -2, 0), (5, -2, 0), 2.0),  # a point beside the edge 0-1
        ((-1, 5, -1), (-1, 8, -1), np.sqrt(2.0)),  # parallel to the edge 0-2, off its corner
        ((20, 20, 0), (-20, -20, 0), 0.0),  # in the plane, through the triangle
        ((6, 6, 0), (20, 20, 0), np.sqrt(2.0)),  # in the plane, beyond the hypotenuse
        ((-5, 7, 2), (7, -5, 2), 2.0),  # parallel, over the corner, crossing its shadow
        ((-5, 3, 2), (3, -5, 2), np.sqrt(6.0)),  # parallel, passing the corner outside
    ],
)
def test_segment_triangle_analytic(p, q, expected) -> None:
    d, _, _ = C.segment_triangle_distance(np.array([p], float), np.array([q], float), TRI[None])
    assert d[0] == pytest.approx(expected, abs=1e-12)


def test_segment_segment_degenerate_and_parallel() -> None:
    z = np.zeros((1, 3))
    s, t = C.segment_segment_closest(z, z, np.array([[1.0, -1, 0]]), np.array([[1.0, 1, 0]]))
    assert (s[0], t[0]) == (0.0, 0.5)
    p1, q1 = np.array([[0.0, 0, 0]]), np.array([[4.0, 0, 0]])
    p2, q2 = np.array([[1.0, 1, 0]]), np.array([[3.0, 1, 0]])  # parallel, overlapping
    s, t = C.segment_segment_closest(p1, q1, p2, q2)
    x = p1 + s[:, None] * (q1 - p1)
    y = p2 + t[:, None] * (q2 - p2)
    assert np.linalg.norm(x - y) == pytest.approx(1.0)


finite = st.floats(-20, 20, allow_nan=False, allow_infinity=False)
vec = st.tuples(finite, finite, finite)


@settings(max_examples=150, deadline=None, derandomize=True)
@given(p=vec, q=vec, a=vec, b=vec, c=vec, rot=vec, shift=vec)
def test_segment_triangle_properties(p, q, a, b, c, rot, shift) -> None:
    p_, q_ = np.array([p]), np.array([q])
    tri = np.array([[a, b, c]])
    d, on_s, on_t = C.segment_triangle_distance(p_, q_, tri)
    # symmetric in the segment's ends and in the order of the triangle's corners
    d2, _, _ = C.segment_triangle_distance(q_, p_, tri[:, [2, 0, 1]])
    assert d2[0] == pytest.approx(d[0], abs=1e-9 * (1 + d[0]))
    # invariant under a rigid motion
    r = tf.pose(np.array(shift), np.radians(np.array(rot) * 9))[0]

    def move(x):
        return x @ r[:3, :3].T + r[:3, 3]

    d3, _, _ = C.segment_triangle_distance(move(p_), move(q_), move(tri))
    assert d3[0] == pytest.approx(d[0], abs=1e-7 * (1 + d[0]))
    # no farther than either end's exact distance, and realised by its points
    for e in (p_, q_):
        t = tri[0]
        ce, _ = closest_points_on_triangles(e, t[None, 0], t[None, 1], t[None, 2])
        assert d[0] <= np.linalg.norm(e - ce) + 1e-9
    assert np.linalg.norm(on_s - on_t) == pytest.approx(d[0], abs=1e-9)


# --------------------------------------------------------------------------------------------
# the mesh: broad phase against brute force


def test_query_equals_brute_force() -> None:
    rng = np.random.default_rng(5)
    centres = rng.uniform(-60, 60, size=(1500, 1, 3))
    mesh = centres + rng.normal(size=(1500, 3, 3)) * 2.0
    a = rng.uniform(-70, 70, size=(300, 3))
    b = a + rng.normal(size=(300, 3)) * 8.0
    ref = C.brute_force_distances(a, b, mesh)
    poses = np.repeat(np.eye(4)[None], 300, axis=0)
    poses[:, :3, 3] = a
    mi = C.MeshIndex(mesh)
    got, tri, _, on_m = C._query(mi, np.stack([a, b], axis=1), np.full(300, np.inf))
    assert np.allclose(got, ref, atol=1e-12)
    # the reported triangle holds the reported point
    t = mi.triangles[tri]
    c, _ = closest_points_on_triangles(on_m, t[:, 0], t[:, 1], t[:, 2])
    assert np.abs(c - on_m).max() < 1e-9
    # bounded: the same below the bound, inf above it
    lim = np.full(300, 5.0)
    got5, _, _, _ = C._query(mi, np.stack([a, b], axis=1), lim)
    assert np.array_equal(np.isfinite(got5), ref <= 5.0)
    assert np.allclose(got5[ref <= 5.0], ref[ref <= 5.0])


def test_clearance_against_brute_force_and_cutoff() -> None:
    rng = np.random.default_rng(8)
    m = box_mesh((40.0, 30.0, 20.0), (300.0, 0.0, 10.0))
    mesh = m.vertices[m.faces]
    centres = rng.uniform([260, -40, 5], [340, 40, 90], size=(200, 3))
    poses = _down(centres)
    got = C.clearance(mesh, poses, BODY)
    a, b = BODY.segments_at(poses)
    for j in range(3):
        ref = C.brute_force_distances(a[:, j], b[:, j], mesh) - BODY.radii[j]
        assert np.allclose(got[:, j], ref, atol=1e-12)
    cut = C.clearance(mesh, poses, BODY, cutoff=3.0)
    near = got <= 3.0
    assert np.allclose(cut[near], got[near]) and np.all(np.isinf(cut[~near]))


def test_ball_clearance_is_the_distance_to_the_box() -> None:
    m = box_mesh((40.0, 30.0, 20.0), (300.0, 0.0, 10.0))  # top face at z = 20
    got = C.clearance(m.vertices[m.faces], _down([[300.0, 0.0, 30.0]]), BODY)
    assert got[0, 0] == pytest.approx(10.0 - R_TIP)
    assert got[0, 1] == pytest.approx(10.0 - R_STY)  # the stylus' lower end is the ball centre
    assert got[0, 2] == pytest.approx(10.0 + 30.0 - R_BODY)  # the capsule's rounded end


# --------------------------------------------------------------------------------------------
# scenes


def _plate_with_hole(hole: float = 6.0, size: float = 60.0, z: float = 10.0, t: float = 0.0):
    """A square plate (z = const, a square hole of side ``hole`` at the origin)."""
    xs = np.array([-size / 2, -hole / 2, hole / 2, size / 2])
    tris = []
    for i in range(3):
        for j in range(3):
            if i == 1 and j == 1:
                continue
            x0, x1, y0, y1 = xs[i], xs[i + 1], xs[j], xs[j + 1]
            tris += [
                [[x0, y0, z], [x1, y0, z], [x1, y1, z]],
                [[x0, y0, z], [x1, y1, z], [x0, y1, z]],
            ]
    return np.array(tris)


def test_stylus_through_a_hole_clear_and_hitting_the_rim() -> None:
    plate = _plate_with_hole(hole=6.0, z=10.0)
    # the ball below the plate, the stylus up through the hole (centred: 3 - 1 = 2 mm gap)
    centred = _down([[0.0, 0.0, 0.0]])
    c = C.clearance(plate, centred, BODY)
    assert c[0, 1] == pytest.approx(3.0 - R_STY)
    assert c[0, 0] == pytest.approx(np.hypot(3.0, 10.0) - R_TIP)  # to the hole's edge
    assert C.first_collision(plate, centred, BODY, ball=False, margin={"stylus": 1.5}) is None
    # 2.5 mm off centre: the shaft meets the rim (0.5 mm to the edge, less than its radius)
    off = _down([[2.5, 0.0, 0.0]])
    hit = C.first_collision(plate, off, BODY)
    assert hit is not None and hit.part == "stylus" and hit.index == 0
    assert hit.clearance_mm == pytest.approx(0.5 - R_STY)
    assert hit.point[0] == pytest.approx(3.0) and hit.point[2] == pytest.approx(10.0)
    # the body's axis ends 20 mm above the plate, over the hole: the nearest is the hole's edge
    assert C.clearance(plate, off, BODY)[0, 2] == pytest.approx(np.hypot(0.5, 20.0) - R_BODY)


def test_body_hits_a_tall_wall_while_the_ball_is_clear() -> None:
    w = box_mesh((2.0, 40.0, 150.0), (10.0, 0.0, 75.0))  # face at x = 9, z 0..150
    wall = w.vertices[w.faces]
    centres = np.array([[x, 0.0, 40.0] for x in np.linspace(-20.0, 4.0, 25)])
    poses = _down(centres)
    c = C.clearance(wall, poses, BODY)
    assert np.all(c[:, 0] > 0) and np.all(c[:, 1] > 0)  # the ball and the stylus clear
    hit = C.first_collision(wall, poses, BODY)
    assert hit is not None and hit.part == "body"
    # the body axis comes within R of the face at x = 9 - 12.5 = -3.5: the first pose past it
    first = int(np.argmax(centres[:, 0] >= 9.0 - R_BODY - 1e-9))
    assert hit.index == first
    assert hit.point[0] == pytest.approx(9.0)
    # a margin makes it earlier, by the margin
    hit2 = C.first_collision(wall, poses, BODY, margin=2.0)
    assert hit2 is not None and hit2.index == int(np.argmax(centres[:, 0] >= 9.0 - R_BODY - 2.0))


def test_ball_left_out_at_the_end_of_an_approach() -> None:
    m = grid_mesh(np.linspace(250, 350, 11), np.linspace(-50, 50, 11), np.zeros((11, 11)))
    floor = m.vertices[m.faces]
    z = np.linspace(30.0, R_TIP, 15)  # down to the touch
    poses = _down(np.column_stack([np.full(15, 300.0), np.zeros(15), z]))
    hit = C.first_collision(floor, poses, BODY, margin=0.5)
    assert hit is not None and hit.part == "ball"
    mask = z > R_TIP + 1.0  # the ball checked except over the last millimetre
    assert C.first_collision(floor, poses, BODY, margin=0.5, ball=mask) is None
    # the same per pose: the ball's margin 0.5 mm on the way, not checked over the last mm
    bm = np.where(mask, 0.5, -np.inf)
    assert C.first_collision(floor, poses, BODY, margin=0.5, ball_margin=bm) is None
    bm[12] = 5.0  # a margin larger than the ball's 4 mm clearance at pose 12: found there
    hit = C.first_collision(floor, poses, BODY, margin=0.5, ball_margin=bm)
    assert hit is not None and hit.part == "ball" and hit.index == 12
    assert hit.clearance_mm == pytest.approx(z[12] - R_TIP)
    # the stylus stands r_tip - r_stylus off the surface at the touch: a margin above it hits
    hit = C.first_collision(floor, poses, BODY, margin={"stylus": 1.5}, ball=False)
    assert hit is not None and hit.part == "stylus" and hit.index == 14


# --------------------------------------------------------------------------------------------
# straight moves, swept exactly


def test_sweep_equals_the_limit_of_dense_sampling() -> None:
    rng = np.random.default_rng(3)
    w = box_mesh((2.0, 40.0, 150.0), (10.0, 0.0, 75.0))
    post = box_mesh((6.0, 6.0, 30.0), (-5.0, 20.0, 15.0))
    mesh = np.concatenate([w.vertices[w.faces], post.vertices[post.faces]])
    n = 40
    start = rng.uniform([-40, -30, 20], [0, 30, 80], size=(n, 3))
    end = start + rng.normal(size=(n, 3)) * 15
    tilt = rng.uniform(-30, 30, size=(n, 3))
    poses = tf.pose(start, np.radians(tilt + [180.0, 0.0, 0.0]))
    swept = C.sweep_clearance(mesh, poses, end, BODY)
    cut = C.sweep_clearance(mesh, poses, end, BODY, cutoff=4.0)
    near = swept <= 4.0
    assert np.allclose(cut[near], swept[near]) and np.all(np.isinf(cut[~near]))
    s = np.linspace(0.0, 1.0, 801)
    for i in range(n):
        p = np.repeat(poses[i][None], len(s), axis=0)
        p[:, :3, 3] = start[i] + s[:, None] * (end[i] - start[i])
        sampled = C.clearance(mesh, p, BODY).min(axis=0)
        assert np.all(swept[i] <= sampled + 1e-9)
        step = np.linalg.norm(end[i] - start[i]) / 800
        assert np.all(sampled - swept[i] <= step / 2 + 1e-9), (i, sampled, swept[i])


def test_sweep_catches_a_thin_wall_between_samples() -> None:
    w = box_mesh((0.2, 40.0, 150.0), (10.0, 0.0, 75.0))  # 0.2 mm thick
    wall = w.vertices[w.faces]
    pose = _down([[-30.0, 0.0, 40.0]])
    end = np.array([[50.0, 0.0, 40.0]])
    # the two ends are clear ...
    both = np.concatenate([pose, _down(end)])
    assert C.first_collision(wall, both, BODY) is None
    # ... the move is not: the ball goes through first, and without it the stylus
    hit = C.first_collision_sweep(wall, pose, end, BODY)
    assert hit is not None and hit.index == 0 and hit.part in ("ball", "stylus", "body")
    assert hit.t is not None and 0.0 < hit.t < 1.0
    hit = C.first_collision_sweep(wall, pose, end, BODY, ball=False)
    assert hit is not None and hit.part in ("stylus", "body")
    # a move along the probe axis, clear of the wall
    down = C.first_collision_sweep(wall, _down([[-20.0, 0.0, 80.0]]), [[-20.0, 0.0, 5.0]], BODY)
    assert down is None


def test_bad_input_is_a_plan_error() -> None:
    with pytest.raises(PlanError, match="tool poses"):
        C.clearance(np.zeros((0, 3, 3)), np.eye(3), BODY)
    with pytest.raises(PlanError, match="margin"):
        C.first_collision(np.zeros((1, 3, 3)), np.eye(4), BODY, margin=-1.0)
    with pytest.raises(PlanError, match="unknown part"):
        C.first_collision(np.zeros((1, 3, 3)), np.eye(4), BODY, margin={"shank": 1.0})
    with pytest.raises(PlanError, match="one flag per pose"):
        C.first_collision(np.zeros((1, 3, 3)), np.eye(4), BODY, ball=[True, False])
    with pytest.raises(PlanError, match="ball_margin"):
        C.first_collision(np.zeros((1, 3, 3)), np.eye(4), BODY, ball_margin=[np.nan])
    with pytest.raises(PlanError, match="mesh"):
        C.MeshIndex(np.zeros((4, 3)))


# --------------------------------------------------------------------------------------------
# the [probe] keys


def test_probe_body_from_the_config() -> None:
    p = MODEL.probe
    assert (p.stylus_diameter_mm, p.stylus_length_mm, p.body_diameter_mm) == (2.0, 30.0, 25.0)
    caps = BODY.capsules_at(_down([[300.0, 0.0, 50.0]])[0])
    assert [c.name for c in caps] == list(C.PARTS)
    assert np.allclose(caps[1].b, [300.0, 0.0, 80.0])  # the stylus goes up from the ball
    assert np.allclose(caps[2].b, [300.0, 0.0, 50.0 + p.length_mm])  # the body to the flange


def _config(tmp_path: Path, extra: str) -> Path:
    text = Path(MODEL.source).read_text(encoding="utf-8")
    text = text.replace("offset_mm = [0.0, 0.0, 0.0]\n", "offset_mm = [0.0, 0.0, 0.0]\n" + extra, 1)
    for key in ("stylus_diameter_mm", "stylus_length_mm", "body_diameter_mm"):
        if key in extra:
            lines = text.splitlines(keepends=True)
            first = next(i for i, ln in enumerate(lines) if ln.startswith(key))
            second = next(i for i, ln in enumerate(lines) if ln.startswith(key) and i != first)
            del lines[second]
            text = "".join(lines)
    out = tmp_path / "arm.toml"
    out.write_text(text, encoding="utf-8")
    return out


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        ("stylus_diameter_mm = 4.0\n", "must be smaller than tip_diameter_mm"),
        ("stylus_length_mm = 80.0\n", "must be shorter than length_mm"),
        ("body_diameter_mm = 0.0\n", "probe.body_diameter_mm: must be > 0"),
        ("stylus_diameter_mm = -1.0\n", "probe.stylus_diameter_mm: must be > 0"),
    ],
)
def test_probe_keys_are_validated(tmp_path: Path, extra: str, message: str) -> None:
    with pytest.raises(ConfigError, match=message) as info:
        load_model(_config(tmp_path, extra))
    assert "\n" not in str(info.value)


def test_probe_keys_read(tmp_path: Path) -> None:
    m = load_model(_config(tmp_path, "stylus_length_mm = 50.0\nbody_diameter_mm = 18.0\n"))
    assert (m.probe.stylus_length_mm, m.probe.body_diameter_mm) == (50.0, 18.0)
