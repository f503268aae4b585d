"""``aracmm inspect`` through the command line on the simulator: the report's files and
figures, bad input refused before motion, and nothing lost when the run stops."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from click.testing import CliRunner

from aracmm.cli import main_group

ROOT = Path(__file__).resolve().parent.parent
PART = str(ROOT / "configs/sim/meshes/inspection_part.stl")
PLAN = str(ROOT / "examples/inspect/part.toml")
ALIGN = str(ROOT / "examples/inspect/part_321.toml")
WORLD = "sim://?world=part&errors=ideal"


def _run(args, **kw):
    return CliRunner().invoke(main_group, args, catch_exceptions=False, **kw)


@pytest.fixture(scope="module")
def frame(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("frame") / "part.frame.json"
    r = _run(["align", ALIGN, "-o", str(out), "--port", WORLD])
    assert r.exit_code == 0, r.output
    return out


def test_inspect_writes_the_report_and_meets_the_ideal_figures(frame, tmp_path):
    prefix = tmp_path / "insp"
    r = _run([
        "inspect", PART, "--part-frame", str(frame), "--plan", PLAN, "-o", str(prefix),
        "--port", WORLD, "--json",
    ])  # fmt: skip
    assert r.exit_code == 0, r.output
    out = json.loads(r.output)
    files = {k: Path(v) for k, v in out["files"].items()}
    assert all(p.is_file() and p.stat().st_size > 0 for p in files.values())
    on_disk = json.loads(files["json"].read_text())
    assert on_disk["points"] == out["points"] and on_disk["summary"]["completed"] == "yes"
    assert out["arm"]["world"] == "part" and "not calibrated" in out["arm"]["calibration"]
    assert out["alignment"]["method"] == "3-2-1" and len(out["alignment"]["residuals_mm"]) == 6
    rows = {(f["name"], f["quantity"]): f for f in out["features"]}
    # through an alignment of the part (the frame 0.015 mm off at its corners)
    assert abs(rows["hole", "diameter"]["deviation"]) <= 0.05
    assert rows["hole", "position"]["measured"] <= 0.1
    assert abs(rows["step-height", "step"]["deviation"]) <= 0.05
    assert out["summary"]["ok"] + out["summary"]["out"] == out["summary"]["points"] == 50
    csv_rows = files["csv"].read_text().splitlines()
    assert len(csv_rows) == 51 and csv_rows[0].startswith("id,feature,")
    assert "<table" in files["html"].read_text()


def _fails(args, needle):
    r = CliRunner().invoke(main_group, args)
    assert r.exit_code == 2, (r.exit_code, r.output)
    assert needle in r.stderr and "Traceback" not in r.stderr, r.stderr
    assert len(r.stderr.strip().splitlines()) == 1, r.stderr


def test_bad_input_is_one_line_and_exit_2(frame, tmp_path):
    base = ["inspect", PART, "--part-frame", str(frame), "--port", WORLD, "-o", str(tmp_path / "x")]
    _fails(base, "give --plan PLAN.toml or --points N")
    _fails([*base, "--plan", PLAN, "--points", "5"], "one of them")
    _fails([*base, "--plan", str(tmp_path / "none.toml")], "no such plan file")
    block = str(ROOT / "configs/sim/meshes/block80x50x40.stl")
    _fails(["inspect", block, "--part-frame", str(frame), "--plan", PLAN, "--port", WORLD],
           "mm from the part's CAD surface")  # fmt: skip
    _fails(["inspect", PART, "--part-frame", str(tmp_path / "no.json"), "--plan", PLAN],
           "no such part-frame file")  # fmt: skip
    _fails([*base, "--plan", PLAN, "--speed", "0"], "--speed must be positive")
    (tmp_path / "x.json").write_text("{}")
    _fails([*base, "--plan", PLAN], "exists: give --force")
    assert (tmp_path / "x.json").read_text() == "{}"  # nothing overwritten
    bad = tmp_path / "bad.toml"
    bad.write_text(Path(PLAN).read_text().replace("tolerance_mm = 0.1", "tolerance_mm = -1", 1))
    _fails([*base, "--plan", str(bad)], "tolerance_mm")


def test_dry_run_plans_everything_and_moves_nothing(frame, tmp_path):
    r = _run(["inspect", PART, "--part-frame", str(frame), "--plan", PLAN, "--dry-run",
              "-o", str(tmp_path / "d")])  # fmt: skip
    assert r.exit_code == 0, r.output
    assert "50 touches planned" in r.output and "nothing moved" in r.output
    assert not list(tmp_path.iterdir())


def test_automatic_points(frame, tmp_path):
    r = _run(["inspect", PART, "--part-frame", str(frame), "--points", "12", "--port", WORLD,
              "-o", str(tmp_path / "a"), "--json"])  # fmt: skip
    assert r.exit_code == 0, r.output
    out = json.loads(r.output)
    assert len(out["points"]) == 12
    assert out["summary"]["ok"] + out["summary"]["out"] + out["summary"]["skipped"] == 12
    assert out["summary"]["ok"] >= 8


def test_a_run_stopped_by_an_unknown_obstacle_keeps_its_files(frame, tmp_path):
    """In the world part_obstacle a clamp stands where the plan's first point starts: the
    board stops the arm (the probe meets the clamp on a move), the command says where and
    exits 2, and the report's files say what was and was not measured."""
    prefix = tmp_path / "stopped"
    r = CliRunner().invoke(main_group, [
        "inspect", PART, "--part-frame", str(frame), "--plan", PLAN, "-o", str(prefix),
        "--port", "sim://?world=part_obstacle&errors=ideal",
    ])  # fmt: skip
    assert r.exit_code == 2, r.output
    assert "stopped at point 'front'" in r.stderr and "PROBE_UNEXPECTED" in r.stderr
    assert "Traceback" not in r.stderr
    report = json.loads(prefix.with_suffix(".json").read_text())
    assert report["summary"]["completed"] == "no (interrupted)"
    assert {p["status"] for p in report["points"]} == {"skipped"}
    assert prefix.with_suffix(".html").stat().st_size > 0
