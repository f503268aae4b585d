"""``aracmm chamfer --align icp`` finds the part by itself (issue 18): the multi-start trimmed ICP
of aracmm.compare.alignment on synthetic partial scans and on simulated scans of the wing (the
README's grid, realistic seeds 1-3, the turned-and-moved wing), and a symmetric part refused.

The simulated scans here use the README's grid region at a 12 mm pitch instead of 6 mm (130
points instead of 500, a quarter of the time): what is checked, that the search lands in the
same pose as ICP started at the true placement, does not depend on the pitch. The full 6 mm
grids run with ``ARACMM_SLOW=1`` (figures in docs/alignment.md)."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from aracmm import compare as C
from aracmm import shapes as S
from aracmm import transforms as tf
from aracmm.cli import main_group
from aracmm.compare.alignment import AmbiguousAlignmentError, pose_distance

ROOT = Path(__file__).resolve().parent.parent
WING = ROOT / "examples" / "wing" / "naca6409.stl"
BLOCK = ROOT / "aracmm" / "data" / "sim" / "meshes" / "block80x50x40.stl"
#: ref_T_scan of the worlds' wings: the inverse of the wing's pose on the table.
WING_TRUE = "-250,75,0,0,0,0"
TURNED_T = tf.pose(np.array([400.0, 40.0, 0.0]), np.radians([0.0, 0.0, 155.0]))[0]
SLOW = os.environ.get("ARACMM_SLOW") == "1"


def run(*args: str) -> tuple[int, str, str]:
    r = CliRunner().invoke(main_group, list(args), catch_exceptions=False)
    return r.exit_code, r.stdout, r.stderr


def chamfer(scan: Path, *extra: str) -> dict:
    code, out, err = run("chamfer", str(scan), str(WING), "--json", *extra)
    assert code == 0, err
    return json.loads(out)


def _matrix_arg(t: np.ndarray) -> str:
    return ",".join(f"{v:.12g}" for v in t.reshape(-1))


# ------------------------------------------------------------------------------ synthetic


def _top_patch(mesh: S.Mesh, lo: tuple[float, float], hi: tuple[float, float]) -> np.ndarray:
    """Points on the surface of ``mesh`` seen from above in an x-y window: the upper surface."""
    pts, face = C.sample_surface(mesh, 0.03, seed=2)
    up = mesh.face_normals[face][:, 2] > 0.2
    inside = (pts[:, 0] > lo[0]) & (pts[:, 0] < hi[0]) & (pts[:, 1] > lo[1]) & (pts[:, 1] < hi[1])
    return pts[up & inside]


@pytest.mark.parametrize("seed", [0, 1])
def test_search_finds_a_partial_scan_turned_anywhere_on_the_table(seed: int) -> None:
    """A partial top scan of the wing (no noise), turned about the vertical by any angle and
    moved: the search puts it back (what a top scan of an extrusion can fix: every point
    within 1e-3 mm of the surface, the pose within 0.1 mm away from a slide along the span),
    and the runner-up, another pose, fits visibly worse."""
    wing = S.naca4_wing(n_chord=60, n_span=10)
    pts = _top_patch(wing, (15.0, 5.0), (125.0, 140.0))
    rng = np.random.default_rng(seed)
    base_T_part = tf.pose(
        np.array([rng.uniform(200, 400), rng.uniform(-100, 100), 0.0]),
        np.radians([0.0, 0.0, rng.uniform(-180, 180)]),
    )[0]
    scan = C.apply_transform(base_T_part, pts)
    idx = C.MeshIndex(wing)
    a = C.icp(scan, idx, seed=seed)
    assert a.start == "principal-axes" and a.n_starts == 48
    assert idx.closest(C.apply_transform(a.transform, scan)).distance.max() < 1e-3
    err = C.apply_transform(a.transform, scan) - pts
    assert np.abs(err[:, [0, 2]]).max() < 0.1
    assert a.runner_up_score is not None and a.score is not None
    # a point cloud: the reference -> scan side is measured along the reference's normals,
    # so the cloud's spacing adds no floor and a wrong pose is far worse
    assert a.runner_up_score > 10 * a.score + 0.1
    assert not a.ambiguous


def test_a_symmetric_part_is_refused_not_guessed() -> None:
    """The whole top face of a block, scanned: turned by 180 deg about the vertical it is the
    same points, so two different poses fit equally well: refused, with both residuals."""
    block = S.box_mesh((80.0, 50.0, 40.0), (40.0, 25.0, 20.0))
    x, y = np.meshgrid(np.linspace(0, 80, 17), np.linspace(0, 50, 11))
    top = np.column_stack([x.ravel(), y.ravel(), np.full(x.size, 40.0)])
    scan = C.apply_transform(tf.pose(np.array([300.0, 0, 0]), np.radians([0, 0, 20.0]))[0], top)
    with pytest.raises(AmbiguousAlignmentError, match="two different poses fit equally well"):
        C.compare_scan(scan, block, options=C.CompareOptions(align="icp"))
    # told where to start, the comparison runs (the user chose the pose)
    start = np.linalg.inv(tf.pose(np.array([300.0, 0, 0]), np.radians([0, 0, 20.0]))[0])
    r = C.compare_scan(scan, block, options=C.CompareOptions(align="icp", init_transform=start))
    assert r.scan_to_ref.max < 1e-6


def test_pose_distance_and_trim_errors() -> None:
    pts = np.array([[0, 0, 0], [10, 0, 0], [0, 10, 0.0]])
    shift = np.eye(4)
    shift[:3, 3] = [3.0, 4.0, 0.0]
    assert pose_distance(np.eye(4), shift, pts) == pytest.approx(5.0)
    idx = C.MeshIndex(S.box_mesh((10.0, 10.0, 10.0)))
    with pytest.raises(C.CompareInputError, match="trimmed share"):
        C.icp(pts, idx, trim=0.0)


def test_trimmed_search_ignores_false_touches() -> None:
    """One point in twenty is a false touch 10-30 mm above the surface (seeded): the trimmed
    search and the polish leave them out, and the part's points fit as if they were not
    there; without trimming (``trim=1``) the search is pulled off."""
    wing = S.naca4_wing(n_chord=60, n_span=10)
    pts = _top_patch(wing, (15.0, 5.0), (125.0, 140.0))
    rng = np.random.default_rng(5)
    n = len(pts) // 20
    spikes = pts[rng.choice(len(pts), n, replace=False)] + np.outer(
        rng.uniform(10, 30, n), [0, 0, 1]
    )
    base_T_part = tf.pose(np.array([300.0, -40.0, 0.0]), np.radians([0.0, 0.0, 70.0]))[0]
    scan = C.apply_transform(base_T_part, np.vstack([pts, spikes]))
    idx = C.MeshIndex(wing)
    a = C.icp(scan, idx)
    fitted = C.apply_transform(a.transform, scan[: len(pts)])
    assert idx.closest(fitted).distance.max() < 1e-6
    assert idx.closest(C.apply_transform(a.transform, scan[len(pts) :])).distance.min() > 9.0


# ------------------------------------------------------------------------------ simulated


@pytest.fixture(scope="module")
def scans(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """The README's grid region at a 12 mm pitch on the default world, on realistic seeds
    1-3, and the turned-and-moved wing's grid at 12 mm."""
    d = tmp_path_factory.mktemp("icp_scans")
    readme = ["--corner", "263", "-72", "40", "--rows", "10", "--cols", "13", "--pitch", "12"]
    turned = ["--corner", "252", "-52", "40", "--rows", "7", "--cols", "8", "--pitch", "12"]
    jobs = {
        "readme": (readme, "sim://?homing_seed=1"),
        "seed1": (readme, "sim://?world=wing&errors=realistic&seed=1&homing_seed=1"),
        "seed2": (readme, "sim://?world=wing&errors=realistic&seed=2&homing_seed=1"),
        "seed3": (readme, "sim://?world=wing&errors=realistic&seed=3&homing_seed=1"),
        "turned": (turned, "sim://?world=wing_turned&homing_seed=1"),
    }
    out = {}
    for name, (grid, port) in jobs.items():
        stl = d / f"{name}.stl"
        code, _, err = run("scan", *grid, "--max-travel", "40", "-o", str(stl), "--port", port)
        assert code == 0, err
        out[name] = stl
    return out


def _check_found(scan: Path, truth: str, ideal: bool) -> dict:
    found = chamfer(scan, "--align", "icp")
    from_truth = chamfer(scan, "--align", "icp", f"--init-transform={truth}")
    placed = chamfer(scan, f"--init-transform={truth}")
    a = found["alignment"]
    assert a["start"] == "principal-axes" and a["starts"] == 48
    # the must-show: the Chamfer distance of the pose found = that of the true placement's
    # basin (ICP started there), within 0.005 mm
    assert abs(found["chamfer"] - from_truth["chamfer"]) <= 0.005
    if ideal:  # no arm error to fit away: the placed comparison is the same too
        assert abs(found["chamfer"] - placed["chamfer"]) <= 0.005
    else:  # the best fit takes up part of the arm's kinematic error: never worse than placed
        assert found["chamfer"] <= placed["chamfer"] + 0.005
    # the runner-up is another pose and fits far worse: the fit is not ambiguous
    assert a["runner_up_cropped_residual"] > 5 * a["cropped_residual"]
    assert a["runner_up_distance_mm"] > 5.0
    return found


def test_readme_scan_found_without_a_placement(scans: dict[str, Path]) -> None:
    _check_found(scans["readme"], WING_TRUE, ideal=True)


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_realistic_scans_found_without_a_placement(scans: dict[str, Path], seed: int) -> None:
    _check_found(scans[f"seed{seed}"], WING_TRUE, ideal=False)


def test_turned_wing_found_without_a_placement(scans: dict[str, Path]) -> None:
    truth = _matrix_arg(np.linalg.inv(TURNED_T))
    found = _check_found(scans["turned"], truth, ideal=True)
    t = np.asarray(found["alignment"]["transform"])
    # the rotation is the world's: 155 deg about the vertical (less than 0.5 deg off)
    ang = np.degrees(tf.rotation_angle_between(t[:3, :3], np.linalg.inv(TURNED_T)[:3, :3]))
    assert float(np.max(ang)) < 0.5


def test_symmetric_block_scan_refused_in_one_line(tmp_path: Path) -> None:
    """A scan of the top of the simulator's block, compared with the block's model: its top
    fits turned by 180 deg as well, so chamfer --align icp refuses (exit 2, one line) and the
    scan on disk is untouched."""
    stl = tmp_path / "top.stl"
    code, _, err = run(
        "scan", "--corner", "300", "-25", "60", "--rows", "4", "--cols", "4", "--pitch", "8",
        "--max-travel", "30", "-o", str(stl), "--port", "sim://?world=block",
    )  # fmt: skip
    assert code == 0, err
    before = stl.read_bytes()
    code, out, err = run("chamfer", str(stl), str(BLOCK), "--align", "icp")
    assert code == 2 and out == ""
    assert err.startswith("aracmm: two different poses fit equally well") and err.count("\n") == 1
    assert stl.read_bytes() == before


@pytest.mark.skipif(not SLOW, reason="the full 6 mm grids: set ARACMM_SLOW=1 (minutes)")
def test_full_grids_found_without_a_placement(tmp_path: Path) -> None:
    grid = ["--corner", "263", "-72", "40", "--rows", "20", "--cols", "25", "--pitch", "6"]
    for name, port, ideal in (
        ("readme", "sim://", True),
        ("seed1", "sim://?world=wing&errors=realistic&seed=1", False),
        ("seed2", "sim://?world=wing&errors=realistic&seed=2", False),
        ("seed3", "sim://?world=wing&errors=realistic&seed=3", False),
    ):
        stl = tmp_path / f"{name}.stl"
        code, _, err = run("scan", *grid, "--max-travel", "40", "-o", str(stl), "--port", port)
        assert code == 0, err
        _check_found(stl, WING_TRUE, ideal)
    stl = tmp_path / "turned.stl"
    turned = ["--corner", "252", "-52", "40", "--rows", "14", "--cols", "16", "--pitch", "6"]
    code, _, err = run("scan", *turned, "--max-travel", "40", "-o", str(stl), "--port",
                       "sim://?world=wing_turned")  # fmt: skip
    assert code == 0, err
    _check_found(stl, _matrix_arg(np.linalg.inv(TURNED_T)), True)
