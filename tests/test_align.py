"""Datum alignment (issue 18): the pure fits of aracmm.compare.datum, the plan, the procedure on
the simulated block, the part-frame file and ``aracmm align``."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner
from quantization import touch_bound

from aracmm import transforms as tf
from aracmm.cli import main_group
from aracmm.compare import datum as D
from aracmm.config import load_model
from aracmm.errors import AracmmError
from aracmm.machine import machine_session
from aracmm.procedures import align as A

ROOT = Path(__file__).resolve().parent.parent
PLAN = ROOT / "examples" / "align" / "block_321.toml"
#: the same datums with 6, 4 and 2 touches (least squares per datum)
DENSE = ROOT / "examples" / "align" / "block_642.toml"
#: The block of configs/sim/block.toml: base_T_part, its size, its corners (part frame).
BLOCK_T = tf.pose(np.array([280.0, -40.0, 0.0]), np.radians([0.0, 0.0, 15.0]))[0]
CORNERS = np.array([[x, y, z] for x in (0, 80) for y in (0, 50) for z in (0, 40)], float)
PLANES = [
    D.ModelPlane.through([0, 0, 40], [0, 0, 1], "top"),
    D.ModelPlane.through([0, 0, 0], [0, -1, 0], "side"),
    D.ModelPlane.through([80, 0, 0], [1, 0, 0], "end"),
]
#: Touch points on the block (part frame) for the synthetic fits: 3 top, 2 side, 1 end.
TOUCHES = (
    np.array([[10, 8, 40], [72, 8, 40], [40, 44, 40]], float),
    np.array([[12, 0, 20], [68, 0, 20]], float),
    np.array([[80, 25, 25]], float),
)
TIP = 2.0


def run(*args: str) -> tuple[int, str, str]:
    r = CliRunner().invoke(main_group, list(args), catch_exceptions=False)
    return r.exit_code, r.stdout, r.stderr


def _centres(base_T_part: np.ndarray) -> list[np.ndarray]:
    """The exact ball centres of TOUCHES (offset by the tip along each outward normal)."""
    return [
        D.apply(base_T_part, pts + TIP * pl.normal) for pts, pl in zip(TOUCHES, PLANES, strict=True)
    ]


def _approaches(base_T_part: np.ndarray) -> list[np.ndarray]:
    return [-(base_T_part[:3, :3] @ pl.normal) for pl in PLANES]


# ------------------------------------------------------------------------------ pure math


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_321_recovers_any_pose_exactly(seed: int) -> None:
    rng = np.random.default_rng(seed)
    t = tf.pose(rng.uniform(-300, 300, 3), np.radians(rng.uniform(-170, 170, 3)))[0]
    fit = D.fit_321(*_centres(t), PLANES, TIP, _approaches(t))
    assert np.allclose(fit.part_T_base, D.invert(t), atol=1e-9)
    assert fit.max_abs < 1e-9 and fit.method == "3-2-1" and len(fit.residuals) == 6
    assert D.pose_error(fit.part_T_base, D.invert(t), CORNERS).max() < 1e-9


def test_321_signs_come_from_the_approach() -> None:
    """Six touches fit the planes exactly with the normals' signs flipped too; the approach
    directions pick the right one, and the residuals say which touch is off."""
    c = _centres(BLOCK_T)
    wrong = D.fit_321(*c, PLANES, TIP, [-a for a in _approaches(BLOCK_T)])
    assert D.pose_error(wrong.part_T_base, D.invert(BLOCK_T), CORNERS).max() > 10.0
    c[1] = c[1] + np.array([0.0, -0.3, 0.0])  # a side touch 0.3 mm out, and more points
    top = D.apply(BLOCK_T, np.array([[20, 30, 42.0], [60, 40, 42.0]]))
    fit = D.fit_321(np.vstack([c[0], top]), c[1], c[2], PLANES, TIP, _approaches(BLOCK_T))
    assert fit.features[5].startswith("secondary side") and len(fit.residuals) == 8
    assert np.abs(fit.residuals[:5]).max() < 1e-9  # the top fits exactly: 5 points, 3 dof


def test_321_refuses_features_that_do_not_fix_the_part() -> None:
    c = _centres(BLOCK_T)
    parallel = [PLANES[0], PLANES[1], D.ModelPlane.through([0, 50, 0], [0, 1, 0])]
    with pytest.raises(D.DatumError, match="span space"):
        D.fit_321(*c, parallel, TIP, _approaches(BLOCK_T))
    with pytest.raises(D.DatumError, match="at least 3"):
        D.fit_321(c[0][:2], c[1], c[2], PLANES, TIP, _approaches(BLOCK_T))
    line = np.array([[0, 0, 0], [10, 0, 0], [20, 0, 0.0]])
    with pytest.raises(D.DatumError, match="in a line"):
        D.fit_321(line, c[1], c[2], PLANES, TIP, _approaches(BLOCK_T))


def test_displacement_bound_holds_for_errors_inside_it() -> None:
    """Touches moved along their normals by up to b_i (seeded, 200 draws, the box's corners
    included): the fitted frame's corners move by no more than displacement_bound says, and
    the bound is reached closely by some draw (it is not loose by much)."""
    rng = np.random.default_rng(7)
    c = _centres(BLOCK_T)
    normals = [BLOCK_T[:3, :3] @ pl.normal for pl in PLANES]
    b = np.array([0.02, 0.05, 0.03, 0.04, 0.06, 0.05])
    fit0 = D.fit_321(*c, PLANES, TIP, _approaches(BLOCK_T))
    bound = D.displacement_bound(fit0, b, CORNERS)
    worst = np.zeros(len(CORNERS))
    signs = [rng.uniform(-1, 1, 6) for _ in range(190)] + [
        rng.choice([-1.0, 1.0], 6) for _ in range(10)
    ]
    for s in signs:
        e = s * b
        k = 0
        moved = []
        for pts, n in zip(c, normals, strict=True):
            moved.append(pts + e[k : k + len(pts), None] * n)
            k += len(pts)
        fit = D.fit_321(*moved, PLANES, TIP, _approaches(BLOCK_T))
        worst = np.maximum(worst, D.pose_error(fit.part_T_base, fit0.part_T_base, CORNERS))
    assert (worst <= bound * (1 + 1e-3)).all()
    assert (worst >= 0.5 * bound).all()


def test_best_fit_and_rough_start() -> None:
    rng = np.random.default_rng(3)
    t = tf.pose(np.array([300.0, 20.0, 5.0]), np.radians([2.0, -1.0, 40.0]))[0]
    pts = np.vstack([TOUCHES[0], TOUCHES[1], TOUCHES[2], [[0, 25, 10], [40, 50, 30]]])
    normals = np.array([[0, 0, 1]] * 3 + [[0, -1, 0]] * 2 + [[1, 0, 0], [-1, 0, 0], [0, 1, 0]])
    centres = D.apply(t, pts + TIP * normals)
    rough = D.apply(t, pts[:3]) + rng.normal(0, 1.0, (3, 3))  # typed to about a mm
    start = D.rough_from_three(pts[:3], rough)
    assert 0.3 < D.pose_error(start, D.invert(t), CORNERS).max() < 20
    fit = D.fit_points(centres, pts, normals, TIP, start)
    assert D.pose_error(fit.part_T_base, D.invert(t), CORNERS).max() < 1e-8
    with pytest.raises(D.DatumError, match="in a line"):
        D.rough_from_three(np.array([[0, 0, 0], [1, 0, 0], [2, 0, 0.0]]), rough)


def test_spheres_fit_and_refuse_a_line() -> None:
    t = tf.pose(np.array([100.0, -50.0, 20.0]), np.radians([0.0, 0.0, -30.0]))[0]
    model = np.array([[0, 0, 0], [200, 0, 0], [0, 150, 0], [100, 100, 50.0]])
    meas = D.apply(t, model)
    meas[3] += [0.0, 0.0, 0.1]
    fit = D.fit_spheres(meas, model)
    assert fit.method == "spheres" and fit.residuals.shape == (4,)
    assert D.pose_error(fit.part_T_base, D.invert(t), model).max() < 0.1
    assert 0.0 < fit.max_abs < 0.1
    with pytest.raises(D.DatumError, match="in a line"):
        D.fit_spheres(meas[:3] * 0 + [[0, 0, 0], [1, 0, 0], [2, 0, 0]], model[:3] * [1, 0, 0])


# ------------------------------------------------------------------------------ the plan


def test_plan_errors_are_one_line(tmp_path: Path) -> None:
    text = PLAN.read_text()
    bad = tmp_path / "bad.toml"
    for old, new, what in (
        ('method = "3-2-1"', 'method = "4-2-1"', "method: must be one of"),
        ("points = [[351.0, 5.0, 25.0]]", "points = []", "tertiary.points: needs at least 1"),
        ("plane_normal = [1.0, 0.0, 0.0]", "plane_normal = [0.0, 0.0, 0.0]", "non-zero"),
        ('method = "3-2-1"', 'method = "3-2-1"\ncolour = 1', "colour: unknown key"),
    ):
        bad.write_text(text.replace(old, new, 1))
        code, _, err = run("align", str(bad), "-o", str(tmp_path / "f.json"), "--dry-run")
        assert code == 2 and what in err and err.count("\n") == 1 and "Traceback" not in err
    code, _, err = run("align", str(tmp_path / "none.toml"), "--dry-run")
    assert code == 2 and "no such plan file" in err


def test_part_frame_file_is_checked(tmp_path: Path) -> None:
    f = tmp_path / "f.json"
    for text, what in (
        ("{", "not a part-frame file"),
        ('{"a": 1}', "no part_T_base"),
        ('{"part_T_base": [[1,0,0,0],[0,1,0,0],[0,0,-1,0],[0,0,0,1]]}', "rigid"),
    ):
        f.write_text(text)
        with pytest.raises(A.AlignError, match=what):
            A.load_part_frame(f)


# ------------------------------------------------------------------------------ on the arm


def _align(port: str, plan_file: Path = PLAN) -> A.AlignResult:
    model = load_model()
    plan = A.load_plan(plan_file)
    with machine_session(port, model) as machine:
        return A.run_align(machine, model, plan, model.probe.effective_tip_radius_mm)


@pytest.mark.parametrize("plan_file", [PLAN, DENSE])
def test_321_on_the_ideal_block_within_the_quantization_bound(plan_file: Path) -> None:
    """Issue 18's must-show: every touch's ball centre is off only by the step quantization
    along its face's normal, within +-b_i/2 (tests/quantization.py); the linearised 3-2-1
    carries those into the frame, so every corner of the block lies within
    displacement_bound of where it truly is (docs/alignment.md has the derivation)."""
    model = load_model()
    kin = model.kinematics
    res = _align("sim://?world=block", plan_file)
    plan = res.plan
    truth = D.invert(BLOCK_T)
    bounds = []
    for touch, centre in zip(A.planned_touches(plan), res.centres, strict=True):
        plane = next(f.plane for f in plan.planes if f.name == touch.feature)
        normal = BLOCK_T[:3, :3] @ plane.normal
        rot = tf.approach_poses(centre[None], touch.direction[None])[0, :3, :3]
        b = touch_bound(kin, rot, centre, normal)
        err = float(normal @ centre) - float(normal @ D.apply(BLOCK_T, [0, 0, 0])[0])
        err -= plane.offset + res.tip_radius_mm
        assert abs(err) <= b / 2 + 1e-6, (touch.feature, err, b)
        bounds.append(b / 2)
    err = D.pose_error(res.fit.part_T_base, truth, CORNERS)
    bound = D.displacement_bound(res.fit, bounds, CORNERS)
    assert (err <= bound * 1.001 + 1e-6).all(), (err, bound)
    assert err.max() > 0.005  # the steps are seen: the figures are not trivially zero
    if len(res.centres) == 6:
        assert res.fit.max_abs < 1e-9  # 6 touches, 6 dof: an exact fit
    else:  # redundant touches: residuals of the order of the steps, within their bounds
        assert 1e-4 < res.fit.max_abs <= 2.0 * max(bounds)


def test_321_on_realistic_blocks_within_twice_the_single_point_error() -> None:
    """Realistic arms (seeds 1-3): the frame puts every corner of the block within twice the
    largest error of the arm's own single touches there (each touch's distance from its true
    face, the arm's absolute single-point error at that place). The arm's absolute error is
    what moves the frame; the 3-2-1 does not amplify it beyond twice."""
    truth = D.invert(BLOCK_T)
    for seed in (1, 2, 3):
        res = _align(f"sim://?world=block&errors=realistic&seed={seed}")
        plan = res.plan
        errs = []
        for touch, centre in zip(A.planned_touches(plan), res.centres, strict=True):
            plane = next(f.plane for f in plan.planes if f.name == touch.feature)
            x = D.apply(truth, centre)[0]
            errs.append(float(plane.normal @ x) - plane.offset - res.tip_radius_mm)
        single = max(abs(e) for e in errs)
        corners = D.pose_error(res.fit.part_T_base, truth, CORNERS).max()
        assert corners <= 2.0 * single, (seed, corners, single)


def test_cli_align_writes_the_frame_once(tmp_path: Path) -> None:
    out = tmp_path / "block.frame.json"
    code, stdout, err = run("align", str(PLAN), "-o", str(out), "--port", "sim://?world=block")
    assert code == 0, err
    data = json.loads(out.read_text())
    assert data["kind"] == A.PART_FRAME_KIND and data["method"] == "3-2-1"
    assert len(data["residuals_mm"]) == 6 and data["time_utc"].endswith("+00:00")
    m = A.load_part_frame(out)
    assert D.pose_error(m, D.invert(BLOCK_T), CORNERS).max() < 0.3
    assert "the part's origin in the base frame: X 280.0" in stdout
    before = out.read_bytes()
    code, _, err = run("align", str(PLAN), "-o", str(out), "--port", "sim://?world=block")
    assert code == 2 and "--force" in err and out.read_bytes() == before
    with pytest.raises(AracmmError):
        A.check_output(tmp_path / "no" / "f.json")


def test_part_frame_on_probe_point_scan_and_chamfer(tmp_path: Path) -> None:
    """With the block's part frame: probe-point takes --at in the part frame and reports the
    point in it; scan writes STEM.part.stl in the part frame; chamfer places the base-frame
    scan on the model with it; and the two ways of placing cannot be given together."""
    frame = tmp_path / "block.frame.json"
    code, _, err = run("align", str(PLAN), "-o", str(frame), "--port", "sim://?world=block")
    assert code == 0, err
    code, out, err = run(
        "probe-point", "--at", "40", "25", "40", "--part-frame", str(frame), "--json",
        "--port", "sim://?world=block",
    )  # fmt: skip
    assert code == 0, err
    data = json.loads(out)
    assert np.allclose(data["part_frame"]["point"], [40, 25, 40], atol=0.3)
    assert np.allclose(data["point"], D.apply(BLOCK_T, [40, 25, 40])[0], atol=0.3)
    stl = tmp_path / "top.stl"
    scan = (
        "scan", "--corner", "300", "-25", "60", "--rows", "3", "--cols", "3", "--pitch", "8",
        "--max-travel", "30", "-o", str(stl), "--port", "sim://?world=block",
        "--part-frame", str(frame),
    )  # fmt: skip
    code, out, err = run(*scan)
    assert code == 0, err
    part = A.part_copy_path(stl)
    assert part.name == "top.part.stl" and str(part) in out
    from aracmm import io

    v = io.read_mesh(part, merge=False).vertices
    assert np.abs(v[:, 2] - 40.0).max() < 0.3  # the block's top, in the part frame
    assert ((v[:, 0] > 0) & (v[:, 0] < 80) & (v[:, 1] > 0) & (v[:, 1] < 50)).all()
    before = part.read_bytes()
    code, _, err = run(*scan)
    assert code == 2 and err.count("\n") == 1 and part.read_bytes() == before
    model = ROOT / "aracmm" / "data" / "sim" / "meshes" / "block80x50x40.stl"
    code, out, err = run("chamfer", str(stl), str(model), "--part-frame", str(frame), "--json")
    assert code == 0, err
    assert json.loads(out)["scan_to_ref_mean"] < 0.3
    code, _, err = run(
        "chamfer", str(stl), str(model), "--part-frame", str(frame), "--init-transform",
        "0,0,0,0,0,0",
    )  # fmt: skip
    assert code == 2 and "not both" in err and err.count("\n") == 1


def test_probe_down_touches_low_side_faces_a_level_probe_cannot():
    """The wing's best fit touches its end face 6-7 mm above the table: with the probe level
    (along the touch) its body, 25 mm across, would meet the table (the simulator halts with
    CRASH); with ``probe_down = true`` the touches are made sideways and the frame is found
    (within 0.3 mm at the wing's corners, the best fit's own accuracy on that part)."""
    import itertools

    from aracmm import io
    from aracmm.link.errors import CrashError
    from aracmm.sim.world import load_world

    model = load_model()
    plan = A.load_plan(ROOT / "examples" / "align" / "wing_bestfit.toml")
    assert plan.probe_down
    tip = model.probe.effective_tip_radius_mm
    level = dataclasses.replace(plan, probe_down=False)
    with pytest.raises(CrashError), machine_session("sim://?world=wing_turned", model) as m:
        A.run_align(m, model, level, tip)
    with machine_session("sim://?world=wing_turned", model) as m:
        res = A.run_align(m, model, plan, tip)
    truth = D.invert(load_world(ROOT / "configs/sim/wing_turned.toml").objects[0].base_T_object)
    v = io.read_mesh(ROOT / "examples/wing/naca6409.stl").vertices
    corners = np.array(list(itertools.product(*zip(v.min(0), v.max(0), strict=True))))
    assert D.pose_error(res.fit.part_T_base, truth, corners).max() < 0.3
