"""Scan-to-reference comparison: exactness, the analytic cases of issue 8, crop, ICP, CLI."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import trimesh
from click.testing import CliRunner

from aracmm import compare as C
from aracmm import io
from aracmm import shapes as S
from aracmm.cli import main_group
from aracmm.geometry import closest_points_on_triangles

BACKENDS = ["numpy"] + (["igl"] if C.default_backend() == "igl" else [])


@np.errstate(divide="ignore", invalid="ignore")
def brute_distance(p: np.ndarray, tri: np.ndarray) -> np.ndarray:
    """Independent reference: min over faces of (plane distance if the projection falls inside,
    else the nearest of the three edges), by brute force."""
    best = np.full(len(p), np.inf)
    for a, b, c in tri:
        cands = []
        for s, e in ((a, b), (b, c), (c, a)):
            ee = e - s
            lam = np.clip(((p - s) @ ee) / (ee @ ee), 0, 1) if ee @ ee > 0 else np.zeros(len(p))
            cands.append(np.linalg.norm(p - (s + lam[:, None] * ee), axis=1))
        n = np.cross(b - a, c - a)
        if np.linalg.norm(n) > 1e-9:
            n = n / np.linalg.norm(n)
            h = (p - a) @ n
            q = p - h[:, None] * n
            v0, v1, v2 = b - a, c - a, q - a
            d00, d01, d11 = v0 @ v0, v0 @ v1, v1 @ v1
            den = d00 * d11 - d01 * d01
            v = (d11 * (v2 @ v0) - d01 * (v2 @ v1)) / den
            w = (d00 * (v2 @ v1) - d01 * (v2 @ v0)) / den
            cands.append(np.where((v >= 0) & (w >= 0) & (v + w <= 1), np.abs(h), np.inf))
        best = np.minimum(best, np.min(cands, axis=0))
    return best


def on_wing(x: np.ndarray, n_chord: int) -> np.ndarray:
    """Height of the upper surface of ``naca4_wing(n_chord=...)`` at chord stations ``x``
    (exact on the mesh: it is ruled along the span and linear between the stations)."""
    up, lo = S.naca4_profile("6409", 140.0, n_chord)
    return np.interp(x, up[:, 0], up[:, 1]) - lo[:, 1].min()


def grid_scan(nx: int, ny: int, pitch: float, z=None, x0: float = 0.0, y0: float = 0.0) -> S.Mesh:
    xs = x0 + pitch * np.arange(nx)
    ys = y0 + pitch * np.arange(ny)
    gx, gy = np.meshgrid(xs, ys)
    zz = np.zeros_like(gx) if z is None else z(gx, gy)
    return S.grid_mesh(xs, ys, zz)


# --------------------------------------------------------------------------------------------
# Exact distances


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("seed", range(4))
def test_point_mesh_distance_matches_brute_force(backend: str, seed: int) -> None:
    rng = np.random.default_rng(seed)
    v = rng.normal(size=(40, 3)) * rng.uniform(0.1, 10, size=(40, 1))
    f = rng.integers(0, 40, size=(80, 3))
    f[0] = [1, 1, 2]  # a segment
    f[1] = [3, 3, 3]  # a point
    v[5] = v[6] + 1e-9 * (v[7] - v[6])
    f[2] = [5, 6, 7]  # a sliver
    mesh = S.Mesh(v, f)
    p = rng.normal(size=(600, 3)) * 6
    got = C.MeshIndex(mesh, backend).closest(p)
    want = brute_distance(p, mesh.triangles)
    np.testing.assert_allclose(got.distance, want, rtol=0, atol=1e-9)
    # the closest point is on the reported face, at the reported distance
    np.testing.assert_allclose(np.linalg.norm(got.point - p, axis=1), got.distance, atol=1e-9)
    t = mesh.triangles[got.face]
    np.testing.assert_allclose(brute_rowwise(got.point, t), 0.0, atol=1e-9)


def brute_rowwise(p: np.ndarray, tri: np.ndarray) -> np.ndarray:
    return np.array([brute_distance(p[i : i + 1], tri[i : i + 1])[0] for i in range(len(p))])


def test_closest_points_regions_against_trimesh() -> None:
    rng = np.random.default_rng(7)
    tri = rng.normal(size=(2000, 3, 3))
    p = rng.normal(size=(2000, 3)) * 2
    cp, bary = closest_points_on_triangles(p, tri[:, 0], tri[:, 1], tri[:, 2])
    ref = trimesh.triangles.closest_point(tri, p)
    np.testing.assert_allclose(cp, ref, atol=1e-9)
    assert (bary >= -1e-12).all() and np.allclose(bary.sum(axis=1), 1.0)


def test_backends_agree_on_a_wing() -> None:
    if len(BACKENDS) < 2:
        pytest.skip("libigl is not installed")
    wing = S.naca4_wing(n_chord=60, n_span=8)
    rng = np.random.default_rng(3)
    p = rng.uniform(wing.bounds[0] - 5, wing.bounds[1] + 5, size=(20000, 3))
    a = C.MeshIndex(wing, "igl").closest(p).distance
    b = C.MeshIndex(wing, "numpy").closest(p).distance
    np.testing.assert_allclose(a, b, atol=1e-9)


# --------------------------------------------------------------------------------------------
# The analytic cases of the issue


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("d", [0.05, 0.7, 3.0])
def test_parallel_planes_give_exactly_d_each_way(backend: str, d: float) -> None:
    ref = S.plane_mesh(100, 80, 20, 16)
    scan = S.plane_mesh(100, 80, 37, 23, z=d)  # a different triangulation, the same extent
    for crop in ("auto", "none"):
        r = C.compare_scan(
            scan.vertices, ref, scan.faces, C.CompareOptions(crop=crop, backend=backend)
        )
        assert abs(r.scan_to_ref.mean - d) < 1e-12
        assert abs(r.ref_to_scan.mean - d) < 1e-12
        assert abs(r.chamfer - 2 * d) < 1e-12
        assert abs(r.hausdorff - d) < 1e-12 and abs(r.rms - d) < 1e-12
        assert r.n_ref_samples == round(C.DEFAULT_DENSITY * 8000)


def test_sampled_sphere_against_a_fine_sphere_mesh() -> None:
    radius, n = 20.0, 20000
    ref = S.icosphere(radius, 5)  # 20480 faces, vertices on the sphere
    rng = np.random.default_rng(11)
    u = rng.normal(size=(n, 3))
    pts = radius * u / np.linalg.norm(u, axis=1)[:, None]
    r = C.compare_scan(pts, ref, options=C.CompareOptions(crop="none", density=2.0, seed=5))
    # scan -> reference: the chordal gap between the sphere and its inscribed polyhedron
    h = np.abs(np.einsum("ij,ij->i", ref.face_normals, ref.triangles[:, 0]))
    sagitta = radius - float(h.min())
    assert 0 < r.scan_to_ref.mean < sagitta and r.scan_to_ref.max <= sagitta + 1e-9
    # independent check of the distances: trimesh's point-triangle routine, all pairs
    tri = ref.triangles
    for i in range(0, 60):
        q = np.repeat(pts[i : i + 1], len(tri), axis=0)
        d = np.linalg.norm(trimesh.triangles.closest_point(tri, q) - q, axis=1).min()
        assert r.scan_distances[i] == pytest.approx(d, abs=1e-9)
    # reference -> scan points: the nearest-neighbour floor of n uniform points on the sphere,
    # 1 / (2 sqrt(rho)) with rho = n / (4 pi R^2) (docs/compare.md)
    floor = 0.5 / math.sqrt(n / (4 * math.pi * radius**2))
    assert r.ref_to_scan.mean == pytest.approx(floor, rel=0.05)
    print(f"sphere: scan->ref {r.scan_to_ref.mean:.5f} (sagitta {sagitta:.5f}), "
          f"ref->scan {r.ref_to_scan.mean:.4f} (floor {floor:.4f})")  # fmt: skip


def test_identical_scan_gives_zero() -> None:
    wing = S.naca4_wing(n_chord=40, n_span=5)
    for crop in ("auto", "none"):
        r = C.compare_scan(wing.vertices, wing, wing.faces, C.CompareOptions(crop=crop))
        assert r.chamfer < 1e-9 and r.hausdorff < 1e-9
    # the same surface, tessellated differently: about zero, up to the tessellation
    fine = S.naca4_wing(n_chord=160, n_span=20)
    r = C.compare_scan(fine.vertices, wing, fine.faces)
    assert 0 < r.chamfer < 2 * S.naca4_chordal_error(n_chord=40) + 1e-6


def test_dent_is_visible_in_the_default_mode_and_not_in_point_mode() -> None:
    """A 0.2 mm deep dent (a spherical cap, 4 mm radius) in a 1 mm pitch grid scan of a
    plate."""
    depth, rad = 0.2, 4.0

    def dent(x: np.ndarray, y: np.ndarray) -> np.ndarray:
        r2 = (x - 20.0) ** 2 + (y - 20.0) ** 2
        return -depth * np.clip(1.0 - r2 / rad**2, 0.0, None)

    ref = S.plane_mesh(40, 40, 8, 8, center=(20, 20))
    clean = grid_scan(41, 41, 1.0)
    dented = grid_scan(41, 41, 1.0, z=dent)
    out = {}
    for mode in ("exact", "points"):
        for name, scan in (("clean", clean), ("dented", dented)):
            runs = [
                C.compare_scan(scan.vertices, ref, scan.faces, C.CompareOptions(mode=mode, seed=s))
                for s in range(5)
            ]
            out[mode, name] = (
                np.array([r.chamfer for r in runs]),
                np.array([r.scan_to_ref.max for r in runs]),
            )
    e_clean, e_dent = out["exact", "clean"], out["exact", "dented"]
    p_clean, p_dent = out["points", "clean"], out["points", "dented"]
    print(
        f"\ndefault mode: CD clean {e_clean[0].mean():.4f}, dented {e_dent[0].mean():.4f} mm; "
        f"max deviation clean {e_clean[1].mean():.4f}, dented {e_dent[1].mean():.4f} mm\n"
        f"point mode:   CD clean {p_clean[0].mean():.4f} +- {p_clean[0].std():.4f}, "
        f"dented {p_dent[0].mean():.4f} +- {p_dent[0].std():.4f} mm; max deviation clean "
        f"{p_clean[1].mean():.4f}, dented {p_dent[1].mean():.4f} mm"
    )
    # default mode: the clean scan is exactly on the plate, the dent shows at its full depth
    assert e_clean[1].max() < 1e-12 and e_clean[0].max() < 1e-12
    assert e_dent[1].min() == pytest.approx(depth, abs=1e-12)
    assert e_dent[0].min() > 1e-3  # a clear signal against an exact zero
    # point mode: the dent's effect is below the seed-to-seed scatter of the sampling floor
    # and the maximum deviation is the floor's, not the dent's
    spread = max(p_clean[0].std(), p_dent[0].std())
    assert abs(p_dent[0].mean() - p_clean[0].mean()) < 3 * spread + 0.01 * p_clean[0].mean()
    assert p_clean[0].mean() > 0.5  # the floor 1/(2 sqrt(4)) + 0.383 * 1 mm dominates
    assert p_clean[1].mean() > depth  # the floor alone already exceeds the dent's depth


def test_point_mode_floor_matches_the_derivation() -> None:
    """A perfect 2 mm grid on a plane: reference -> scan = 0.3826 * pitch (the mean distance
    from a uniform point of a square cell to its nearest corner), scan -> reference =
    1 / (2 sqrt(density)) (nearest of a uniform random sample), see docs/compare.md."""
    pitch, density = 2.0, 3.0
    ref = S.plane_mesh(120, 120, 10, 10, center=(60, 60))
    scan = grid_scan(61, 61, pitch)
    r = C.compare_scan(
        scan.vertices, ref, options=C.CompareOptions(mode="points", density=density, seed=1)
    )
    square = (math.sqrt(2) + math.log(1 + math.sqrt(2))) / 6  # 0.38260
    assert r.ref_to_scan.mean == pytest.approx(square * pitch, rel=0.01)
    assert r.scan_to_ref.mean == pytest.approx(0.5 / math.sqrt(density), rel=0.04)


# --------------------------------------------------------------------------------------------
# The crop rule


def test_crop_keeps_only_what_a_top_scan_could_see() -> None:
    box = S.box_mesh((40, 30, 10), center=(0, 0, 5))
    scan = grid_scan(41, 31, 1.0, z=lambda x, y: np.full_like(x, 10.0), x0=-20, y0=-15)
    auto = C.compare_scan(scan.vertices, box, scan.faces)
    none = C.compare_scan(scan.vertices, box, scan.faces, C.CompareOptions(crop="none"))
    assert auto.chamfer < 1e-12  # only the top face is expected to be covered
    assert auto.n_ref_samples == pytest.approx(C.DEFAULT_DENSITY * 40 * 30, rel=0.03)
    assert auto.n_ref_faces_facing == 2
    assert none.ref_to_scan.mean > 3.0  # the sides and the bottom dominate without the crop


def test_footprint_limits_the_compared_reference() -> None:
    ref = S.plane_mesh(100, 100, 10, 10, center=(50, 50))
    half = grid_scan(51, 101, 1.0)  # x from 0 to 50 only
    r = C.compare_scan(half.vertices, ref, half.faces, C.CompareOptions(density=2.0))
    assert r.footprint_area_mm2 == pytest.approx(50 * 100)
    assert r.n_ref_samples == pytest.approx(2.0 * 50 * 100, rel=0.03)
    assert r.n_samples_outside_footprint > 0 and r.chamfer < 1e-12


def test_missing_material_inside_the_footprint_is_not_hidden() -> None:
    ref = S.plane_mesh(40, 40, 4, 4, center=(20, 20))
    z = np.zeros((41, 41))
    z[15:26, 15:26] = np.nan  # a patch the scan lost (no contact)
    holed = S.grid_mesh(np.arange(41.0), np.arange(41.0), z)
    r = C.compare_scan(holed.vertices, ref)  # as points
    full = C.compare_scan(grid_scan(41, 41, 1.0).vertices, ref)
    assert r.ref_to_scan.max > 4.0 and full.ref_to_scan.max < 1.0
    assert r.n_ref_samples == full.n_ref_samples  # the hole is inside the footprint: kept


@pytest.mark.parametrize("backend", BACKENDS)
def test_occluded_reference_under_an_overhang_is_cropped(backend: str) -> None:
    base = S.box_mesh((60, 20, 4), center=(0, 0, 2))  # top at z = 4
    shelf = S.box_mesh((20, 20, 2), center=(-20, 0, 11))  # floats above the left third
    ref = S.Mesh(
        np.concatenate([base.vertices, shelf.vertices]),
        np.concatenate([base.faces, shelf.faces + len(base.vertices)]),
    )
    scan = grid_scan(61, 21, 1.0, z=lambda x, y: np.where(x < -10, 12.0, 4.0), x0=-30, y0=-10)
    r = C.compare_scan(scan.vertices, ref, options=C.CompareOptions(density=4.0, backend=backend))
    # the base's top under the shelf (20 x 20 mm) is hidden: about density * 400 samples
    assert r.n_samples_occluded == pytest.approx(4.0 * 400, rel=0.08)
    assert r.ref_to_scan.max < 1.5  # not the 8 mm to the hidden base top


def test_no_overlap_is_an_error() -> None:
    ref = S.plane_mesh(20, 20, 2, 2)
    far = grid_scan(5, 5, 1.0, x0=500, y0=500)
    with pytest.raises(C.NoOverlapError, match="does not overlap"):
        C.compare_scan(far.vertices, ref)
    with pytest.raises(C.NoOverlapError, match="bounding boxes"):
        C.compare_scan(far.vertices, ref, options=C.CompareOptions(crop="none"))
    below = grid_scan(5, 5, 1.0, x0=-2, y0=-2)  # overlaps, but the probe comes from below
    with pytest.raises(C.NoOverlapError):
        C.compare_scan(below.vertices, ref, options=C.CompareOptions(approach=(0, 0, 1)))
    with pytest.raises(C.CompareInputError, match="collinear"):
        C.compare_scan(np.array([[0, 0, 0], [1, 0, 0], [2, 0, 0.0]]), ref)


# --------------------------------------------------------------------------------------------
# Signed deviations, sampling, ICP


def test_signed_deviation_is_positive_outside_even_at_a_sharp_trailing_edge() -> None:
    wing = S.naca4_wing(n_chord=50, n_span=4)
    rng = np.random.default_rng(2)
    base, _ = C.sample_surface(wing, 0.5, seed=3)
    closest = C.MeshIndex(wing).closest(base)
    normals = wing.face_normals[closest.face]
    off = rng.uniform(0.01, 0.05, size=len(base))
    sign = rng.choice([-1.0, 1.0], size=len(base))
    pts = base + (sign * off)[:, None] * normals
    c = C.MeshIndex(wing).closest(pts)
    s = C.signed_distances(wing, pts, c)
    inside = S.Mesh(wing.vertices, wing.faces)
    t = trimesh.Trimesh(inside.vertices, inside.faces, process=False)
    truth = np.where(t.contains(pts), -1.0, 1.0)
    agree = np.mean(np.sign(s) == truth)
    assert agree > 0.999
    # beyond the trailing edge (x > chord), every point is outside
    te = np.array([[140.0 + d, 70.0, 1.67758 + e] for d in (0.01, 0.1, 1.0) for e in (-0.3, 0.3)])
    s_te = C.signed_distances(wing, te, C.MeshIndex(wing).closest(te))
    assert (s_te > 0).all()


def test_sampling_is_uniform_seeded_and_on_the_surface() -> None:
    mesh = S.box_mesh((10, 20, 30))
    a, fa = C.sample_surface(mesh, 5.0, seed=9)
    b, _ = C.sample_surface(mesh, 5.0, seed=9)
    np.testing.assert_array_equal(a, b)
    assert len(a) == round(5.0 * mesh.area)
    assert C.MeshIndex(mesh).closest(a).distance.max() < 1e-12
    # samples per face proportional to area (chi-square-ish check)
    counts = np.bincount(fa, minlength=12)
    expect = len(a) * mesh.face_areas / mesh.area
    assert np.all(np.abs(counts - expect) < 5 * np.sqrt(expect))


def test_kabsch_is_proper_and_icp_recovers_a_known_motion() -> None:
    wing = S.naca4_wing(n_chord=60, n_span=10)
    idx = C.MeshIndex(wing)
    pts = grid_scan(18, 24, 6.0, z=lambda x, y: on_wing(x, 60), x0=10, y0=5).vertices
    assert idx.closest(pts).distance.max() < 1e-9
    truth = np.eye(4)
    ang = np.radians(2.0)
    rot = np.array([[np.cos(ang), -np.sin(ang), 0], [np.sin(ang), np.cos(ang), 0], [0, 0, 1]])
    truth[:3, :3] = rot
    truth[:3, 3] = [1.5, -1.0, 0.8]
    moved = C.apply_transform(np.linalg.inv(truth), pts)  # the scan in a displaced frame
    a = C.icp(moved, idx, np.eye(4))
    assert np.linalg.det(a.transform[:3, :3]) == pytest.approx(1.0)
    assert a.converged and a.rms < 1e-6
    assert idx.closest(C.apply_transform(a.transform, moved)).distance.max() < 1e-5
    # what a top scan of an extrusion can fix, ICP recovers: the x and z of every point (a
    # slide along the span, y, is invisible to the data and is not invented)
    err = C.apply_transform(a.transform, moved) - pts
    assert np.abs(err[:, [0, 2]]).max() < 1e-4
    # a mirrored point set never gives a reflection
    mirror = pts * [1, 1, -1]
    k = C.kabsch(pts, mirror)
    assert np.linalg.det(k[:3, :3]) == pytest.approx(1.0)


def test_icp_from_principal_axes_aligns_a_full_scan() -> None:
    wing = S.naca4_wing(n_chord=40, n_span=6)
    pts, _ = C.sample_surface(wing, 0.2, seed=4)
    rot = np.array([[0.0, -1, 0], [1, 0, 0], [0, 0, 1]])  # 90 deg about z, then a shift
    t = np.eye(4)
    t[:3, :3] = rot
    t[:3, 3] = [300.0, -20.0, 5.0]
    moved = C.apply_transform(t, pts)
    r = C.compare_scan(moved, wing, options=C.CompareOptions(align="icp", crop="none"))
    assert r.alignment is not None and r.alignment.start == "principal-axes"
    assert r.alignment.rms < 1e-3 and r.scan_to_ref.mean < 1e-3


# --------------------------------------------------------------------------------------------
# Command line


@pytest.fixture
def files(tmp_path: Path) -> dict[str, Path]:
    wing = S.naca4_wing(n_chord=40, n_span=6)
    ref = tmp_path / "wing.stl"
    io.write_stl(ref, wing.vertices, wing.faces)
    grid = grid_scan(15, 20, 6.0, z=lambda x, y: on_wing(x, 40) + 0.02 * np.sin(x), x0=20, y0=10)
    out = {"ref": ref, "stl": tmp_path / "scan.stl", "csv": tmp_path / "scan.csv"}
    io.write_stl(out["stl"], grid.vertices, grid.faces)
    io.write_csv_points(out["csv"], grid.vertices)
    return out


def run(*args: str) -> tuple[int, str, str]:
    res = CliRunner().invoke(main_group, list(args))
    return res.exit_code, res.stdout, res.stderr


@pytest.mark.parametrize("scan_kind", ["stl", "csv"])
@pytest.mark.parametrize("mode", ["exact", "points"])
def test_cli_json(files: dict[str, Path], scan_kind: str, mode: str) -> None:
    code, out, err = run(
        "chamfer", str(files[scan_kind]), str(files["ref"]), "--mode", mode, "--json",
        "--density", "2", "--seed", "3",
    )  # fmt: skip
    assert code == 0, err
    data = json.loads(out)
    for key in ("scan_to_ref_mean", "ref_to_scan_mean", "chamfer", "rms", "hausdorff"):
        assert isinstance(data[key], float) and data[key] >= 0
    assert data["chamfer"] == pytest.approx(data["scan_to_ref_mean"] + data["ref_to_scan_mean"])
    assert data["density_per_mm2"] == 2.0 and data["seed"] == 3 and data["mode"] == mode
    assert data["counts"]["scan_points"] == 300
    assert data["counts"]["ref_samples"] > 0
    # the command prints the library's figures for the same files and options
    scan = io.read_points(files[scan_kind])
    faces = scan.faces if scan.faces is not None and len(scan.faces) else None
    ref = io.read_mesh(files["ref"], merge=False)
    lib = C.compare_scan(
        scan.points, S.Mesh(ref.vertices, ref.faces), faces,
        C.CompareOptions(mode=mode, density=2.0, seed=3),
    ).to_dict()  # fmt: skip
    for key in ("scan_to_ref_mean", "ref_to_scan_mean", "chamfer", "rms", "hausdorff",
                "scan_to_ref_max", "ref_to_scan_max", "scan_to_ref_std"):  # fmt: skip
        assert data[key] == pytest.approx(lib[key], rel=1e-12, abs=1e-15), key
    assert data["counts"] == lib["counts"]
    if mode == "exact":
        # and the scan's side is its points' distances to the reference surface (brute force
        # over the triangles as read back: STL stores float32)
        d = brute_distance(scan.points, ref.vertices[ref.faces])
        assert data["scan_to_ref_mean"] == pytest.approx(float(d.mean()), rel=1e-6, abs=1e-9)
        assert data["scan_to_ref_max"] == pytest.approx(float(d.max()), rel=1e-6, abs=1e-9)


def test_cli_human_output_and_outputs(files: dict[str, Path], tmp_path: Path) -> None:
    ply = tmp_path / "dev.ply"
    code, out, err = run("chamfer", str(files["stl"]), str(files["ref"]), "--ply-out", str(ply))
    assert code == 0, err
    assert "Chamfer distance" in out and "scan -> reference" in out
    back = io.read_ply(ply)
    assert len(back.points) == 300 and back.colors is not None and back.faces is not None
    assert "property float deviation" in ply.read_bytes()[:1000].decode("ascii", "replace")
    t = trimesh.load(ply, process=False)
    assert len(t.vertices) == 300


def test_cli_png(files: dict[str, Path], tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    png = tmp_path / "map.png"
    import importlib.util

    real = importlib.util.find_spec
    monkeypatch.setattr(
        importlib.util, "find_spec", lambda n, *a: None if n == "matplotlib" else real(n, *a)
    )
    code, _, err = run("chamfer", str(files["stl"]), str(files["ref"]), "--png-out", str(png))
    assert code == 2 and "matplotlib" in err and "aracmm[plot]" in err
    assert err.count("\n") == 1 and not png.exists()
    monkeypatch.undo()
    if real("matplotlib") is None:
        pytest.skip("matplotlib (the plot extra) is not installed")
    code, _, err = run("chamfer", str(files["stl"]), str(files["ref"]), "--png-out", str(png))
    assert code == 0, err
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_cli_align_and_init_transform(files: dict[str, Path]) -> None:
    code, out, err = run(
        "chamfer", str(files["stl"]), str(files["ref"]), "--align", "icp",
        "--init-transform", "0,0,0,0,0,0", "--json",
    )  # fmt: skip
    assert code == 0, err
    data = json.loads(out)
    assert data["alignment"]["start"] == "given"
    assert np.asarray(data["alignment"]["transform"]).shape == (4, 4)
    # a shift applied as is moves the scan off the wing: a larger distance
    code, out2, _ = run(
        "chamfer", str(files["stl"]), str(files["ref"]), "--init-transform", "0 0 2 0 0 0",
        "--json",
    )  # fmt: skip
    assert code == 0 and json.loads(out2)["scan_to_ref_mean"] > 1.5


@pytest.mark.parametrize(
    ("setup", "message"),
    [
        ("missing", "no such file"),
        ("empty", "empty"),
        ("truncated", "truncated binary STL"),
        ("ref_not_mesh", "not a mesh"),
        ("far", "does not overlap"),
        ("bad_transform", "--init-transform"),
        ("bad_density", "--density"),
    ],
)
def test_cli_bad_input_is_one_line_and_exit_2(
    files: dict[str, Path], tmp_path: Path, setup: str, message: str
) -> None:
    scan, ref, extra = str(files["stl"]), str(files["ref"]), []
    if setup == "missing":
        scan = str(tmp_path / "nothing.stl")
    elif setup == "empty":
        (tmp_path / "empty.stl").write_bytes(b"")
        scan = str(tmp_path / "empty.stl")
    elif setup == "truncated":
        data = files["ref"].read_bytes()
        (tmp_path / "cut.stl").write_bytes(data[: len(data) // 2])
        ref = str(tmp_path / "cut.stl")
    elif setup == "ref_not_mesh":
        ref = str(files["csv"])
    elif setup == "far":
        pts = io.read_csv_points(files["csv"]) + [1000.0, 0, 0]
        io.write_csv_points(tmp_path / "far.csv", pts)
        scan = str(tmp_path / "far.csv")
    elif setup == "bad_transform":
        extra = ["--init-transform", "1,2,3"]
    elif setup == "bad_density":
        extra = ["--density", "-1"]
    code, out, err = run("chamfer", scan, ref, *extra)
    assert code == 2
    assert message in err and err.startswith("aracmm: ") and err.count("\n") == 1
    assert "Traceback" not in err and out == ""
