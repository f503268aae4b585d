"""``aracmm scan`` and ``aracmm probe-point`` end to end on the simulated arm."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import trimesh
from click.testing import CliRunner

from aracmm import kinematics as K
from aracmm import transforms as tf
from aracmm.cli import main_group
from aracmm.config import load_model
from aracmm.machine import ArmMachine, open_arm
from aracmm.planning import ScanGrid
from aracmm.procedures.scan import Journal, ScanSettings, build_surface, journal_params, run_scan
from aracmm.sim.contact import _closest_points
from aracmm.sim.world import load_world

ROOT = Path(__file__).resolve().parent.parent
WING = load_world(ROOT / "configs" / "sim" / "wing.toml")
MODEL = load_model()
KIN = MODEL.kinematics


def run(*args: str):
    r = CliRunner().invoke(main_group, list(args))
    return r.exit_code, r.stdout, r.stderr


def wing_distance(p: np.ndarray) -> float:
    tri = WING.objects[0].triangles
    near = tri[np.linalg.norm(tri.mean(axis=1) - p, axis=1) < 15]
    q = _closest_points(np.repeat(p[None], len(near), axis=0), near)
    return float(np.min(np.linalg.norm(q - p, axis=1)))


def test_cli_scan_writes_every_output(tmp_path):
    out = tmp_path / "w.stl"
    code, stdout, stderr = run(
        "scan", "--corner", "300", "-20", "40", "--rows", "4", "--cols", "5", "--pitch", "6",
        "-o", str(out), "--json",
    )  # fmt: skip
    assert code == 0, stderr
    summary = json.loads(stdout)
    assert summary["ok"] == 20 and summary["triangles"] == 2 * 3 * 4
    mesh = trimesh.load(out, force="mesh")
    assert len(mesh.faces) == 24 and np.all(mesh.face_normals[:, 2] > 0)
    assert trimesh.load(tmp_path / "w.ply").vertices.shape == (20, 3)
    assert trimesh.load(tmp_path / "w_centres.ply").vertices.shape == (20, 3)
    rows = (tmp_path / "w.csv").read_text().splitlines()
    assert len(rows) == 21 and rows[1].startswith("0,0,ok,")
    report = json.loads((tmp_path / "w.report.json").read_text())
    assert report["counts"]["ok"] == 20 and len(report["points"]) == 20
    assert report["link"] and report["arm_time_s"] > 0
    assert len((tmp_path / "w.journal.jsonl").read_text().splitlines()) == 21


def test_ideal_world_points_within_the_step_quantization_bound():
    """Each compensated point is within the quantization bound (+1 um) of the true wing.

    Bound, per point: the probe latches at the first step event whose ball touches, so the
    ball penetrates by less than that event's displacement along the surface normal n; one
    event moves every joint by at most one step, so the penetration is below
    sum_j |n . J_j(q)| / steps_per_rad_j (J_j: the tip's translational Jacobian column)."""
    grid = ScanGrid(
        (263.0, -72.0, 40.0), rows=6, cols=7, pitch_row=6.0, pitch_col=6.0, max_travel=40.0
    )
    st = ScanSettings(grid)
    import tempfile

    with (
        tempfile.TemporaryDirectory() as d,
        open_arm("sim://?world=wing&errors=ideal", MODEL) as arm,
    ):
        arm.enable()
        arm.home()
        m = ArmMachine(arm, grid.approach_unit)
        m.travel(grid.starts()[0, 0], 60.0)
        j = Journal.create(Path(d) / "j.jsonl", journal_params(st, {}))
        latest = run_scan(m, st, j, MODEL.probe.tip_radius_mm)
    surf = build_surface(grid, latest, MODEL.probe.tip_radius_mm)
    tri = WING.objects[0].triangles
    rad_per_step = 1.0 / KIN.steps_per_rad
    worst = -np.inf
    for c, p in zip(surf.centres.reshape(-1, 3), surf.points.reshape(-1, 3), strict=True):
        near = tri[np.linalg.norm(tri.mean(axis=1) - c, axis=1) < 15]
        qc = _closest_points(np.repeat(c[None], len(near), axis=0), near)
        dc = np.linalg.norm(qc - c, axis=1)
        n = (c - qc[np.argmin(dc)]) / dc.min()
        q = K.ik(KIN, tf.approach_poses(c[None], [0, 0, -1])).joints
        jac = K.jacobian(KIN, q)[0, :3, :]
        bound = float(np.sum(np.abs(n @ jac) * rad_per_step))
        err = wing_distance(p)
        worst = max(worst, err - bound)
        assert err <= bound + 1e-3, (c, err, bound)
    assert worst < 0.0


def test_resume_after_link_loss_gives_identical_outputs(tmp_path):
    common = ["--corner", "300", "-20", "40", "--rows", "4", "--cols", "4", "--pitch", "6"]
    code, _, err = run("scan", *common, "-o", str(tmp_path / "full.stl"))
    assert code == 0, err
    lost = tmp_path / "part.stl"
    rep = json.loads((tmp_path / "full.report.json").read_text())
    rng = np.random.default_rng(22)  # seeded: the same moment of the scan on every run
    # the board's clock at a random moment of the scan (after homing and the first travel)
    t_loss = rep["arm_clock_start_s"] + float(rng.uniform(0.15, 0.85)) * rep["arm_time_s"]
    code, _, err = run(
        "scan", *common, "-o", str(lost), "--port", f"sim://?world=wing&lose_after_s={t_loss:.3f}"
    )
    assert code == 2
    assert "resume with aracmm scan --resume" in err and "Traceback" not in err
    journal = tmp_path / "part.journal.jsonl"
    n_done = len(Journal.open(journal).records)
    assert 0 < n_done < 16, (t_loss, n_done)
    code, _, err = run("scan", "--resume", str(journal), "--port", "sim://?world=wing")
    assert code == 0, err
    for ext in ("stl", "ply", "csv"):
        assert (tmp_path / f"full.{ext}").read_bytes() == (tmp_path / f"part.{ext}").read_bytes()
    assert len(Journal.open(journal).records) == 16


GOOD = ["--corner", "300", "-20", "40", "--rows", "3", "--cols", "3", "--pitch", "6"]


def _with(**over: list[str]) -> list[str]:
    """GOOD with some options replaced (by name, without the dashes) or added."""
    args, out, i = list(GOOD), [], 0
    while i < len(args):
        name = args[i][2:]
        n = 3 if name == "corner" else 1
        out += [args[i], *over.pop(name, args[i + 1 : i + 1 + n])]
        i += 1 + n
    for name, vals in over.items():
        out += [f"--{name}", *vals]
    return out


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (_with(rows=["0"]), "--rows must be a positive"),
        (_with(pitch=["-2"]), "--pitch-row must be a positive"),
        (_with(corner=["900", "0", "40"]), "cannot be probed"),
        (_with(config=["/nonexistent.toml"]), "no such config file"),
        (_with(port=["sim://?bogus=1"]), "bogus"),
        (_with(port=["/dev/does-not-exist"]), "does-not-exist"),
    ],
)
def test_bad_input_is_one_line_before_any_motion(tmp_path, args, needle):
    code, stdout, err = run("scan", *args, "-o", str(tmp_path / "bad.stl"))
    assert code == 2, (stdout, err)
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1 and needle in lines[0], err
    assert "Traceback" not in err
    if "--port" not in args:
        assert not (tmp_path / "bad.journal.jsonl").exists()


def test_dry_run_moves_nothing_and_estimates(tmp_path):
    code, stdout, err = run(
        "scan", "--corner", "263", "-72", "40", "--rows", "20", "--cols", "25", "--pitch", "6",
        "--dry-run", "--json", "-o", str(tmp_path / "d.stl"),
    )  # fmt: skip
    assert code == 0, err
    d = json.loads(stdout)
    assert d["points"] == 500 and d["estimated_arm_time_s"] > 60 and d["travel_distance_mm"] > 0
    assert not list(tmp_path.iterdir())


def test_probe_point_statistics():
    code, stdout, err = run("probe-point", "--at", "300", "0", "16", "--repeat", "4", "--json")
    assert code == 0, err
    d = json.loads(stdout)
    assert d["n"] == 4 and {"mean", "median", "std", "range", "min", "max"} <= set(
        d["along_direction"]
    )
    assert wing_distance(np.array(d["point"])) < 0.2
    assert math.isclose(np.linalg.norm(d["direction"]), 1.0)


def test_readme_main_command_scans_the_paper_grid(tmp_path, monkeypatch):
    """The README's install-and-run command: the paper's 20 x 25 grid at 6 mm over the wing on
    the default simulator gives 2*19*24 = 912 triangles, 500 points, a CSV and a report."""
    readme = (ROOT / "README.md").read_text()
    line = next(ln for ln in readme.splitlines() if "aracmm scan --corner" in ln and "&&" in ln)
    cmd = line.split("&&")[-1].split()
    assert cmd[:2] == ["aracmm", "scan"]
    monkeypatch.chdir(tmp_path)
    code, _, err = run(*cmd[1:])
    assert code == 0, err
    out = tmp_path / cmd[cmd.index("-o") + 1]
    mesh = trimesh.load(out, force="mesh")
    assert len(mesh.faces) == 912
    assert trimesh.load(out.with_suffix(".ply")).vertices.shape == (500, 3)
    assert len(out.with_suffix(".csv").read_text().splitlines()) == 501
    report = json.loads(Path(str(out.with_suffix("")) + ".report.json").read_text())
    assert report["counts"] == {"ok": 500, "missing": 0, "failed": 0}
    # every compensated point near the true wing (quantization ~0.1 mm, normals at the edges)
    pts = trimesh.load(out.with_suffix(".ply")).vertices
    assert max(wing_distance(p) for p in pts[::7]) < 0.3
