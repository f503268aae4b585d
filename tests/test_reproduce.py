"""``examples/reproduce_paper.py --quick``: the reduced end-to-end run of the paper's experiments.

Checks the tables' structure and that every ideal-world figure sits within the bound its step
quantization gives (tests/quantization.py)."""

from __future__ import annotations

import importlib.util
import json
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from quantization import centre_error_bound, touch_bound

from aracmm import kinematics as K
from aracmm import transforms as tf
from aracmm.config import load_model
from aracmm.io import read_mesh

ROOT = Path(__file__).resolve().parent.parent
SCRIPT = ROOT / "examples" / "reproduce_paper.py"
KIN = load_model().kinematics
DOWN = (0.0, 0.0, -1.0)


@pytest.fixture(scope="module")
def quick(tmp_path_factory):
    out = tmp_path_factory.mktemp("reproduce")
    docs = out / "docs" / "results.md"
    r = subprocess.run(
        [sys.executable, str(SCRIPT), "--quick", "--out", str(out), "--docs", str(docs),
         "--jobs", "2"],
        capture_output=True, text=True, cwd=ROOT,
    )  # fmt: skip
    assert r.returncode == 0, r.stdout + r.stderr
    figures = json.loads(r.stdout.strip().splitlines()[-1])
    assert figures["quick"] and figures["seeds"] == 2
    return out, docs, json.loads((out / "results.json").read_text())


def _table(md: str, heading: str) -> list[list[str]]:
    part = md.split(heading, 1)[1].split("\n## ", 1)[0]
    rows = [ln for ln in part.splitlines() if ln.startswith("|")]
    return [[c.strip() for c in ln.strip("|").split("|")] for ln in rows[2:]]  # after header


def test_tables_have_the_papers_layout(quick):
    _, docs, res = quick
    md = docs.read_text()
    t1 = _table(md, "## Table 1")
    assert [r[0] for r in t1] == ["1 (seed 1)", "2 (seed 2)", "Average (min–max)", "ideal world"]
    assert t1[0][1] == "0.822" and all(len(r) == 8 for r in t1)
    t2 = _table(md, "## Table 2")
    assert [(r[0], r[1]) for r in t2[:9]] == [
        ("0", "0"), ("", "90"), ("", "180"), ("", "-90"),
        ("45", "0"), ("", "90"), ("", "-180"), ("", "90"), ("90", "0"),
    ]  # fmt: skip
    assert t2[9][0] == "Average" and t2[9][2] == "0.03618"
    t3 = _table(md, "## Table 3")
    assert [r[0] for r in t3] == ["120", "300", "500"]
    assert [r[1] for r in t3] == ["+/- 0.0387", "+/- 0.0544", "+/- 0.0712"]
    assert all(re.fullmatch(r"\+/- \d+\.\d{4}", r[k]) for r in t3 for k in (2, 3, 4))
    tc = _table(md, "## Test C")
    assert [r[0] for r in tc] == ["ideal", "realistic, nominal", "realistic, qualified"]
    assert "by agreement" in md
    # every experiment's command is listed, and the figures exist
    assert md.count("aracmm scan ") == 6 and md.count("aracmm qualify ") == 2
    for name in re.findall(r"\]\((img/results/[^)]+\.png)\)", md):
        assert (docs.parent / name).stat().st_size > 10_000
    # the report is a function of results.json alone (nothing else, e.g. no timings)
    spec = importlib.util.spec_from_file_location("reproduce_paper", SCRIPT)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    run = mod.Runner(Path("/nowhere"))
    run.commands = res["commands"]
    figs = [Path(n).name for n in re.findall(r"\]\((img/results/[^)]+\.png)\)", md)]
    assert mod.report(res, run, figs, "img/results", True) == md


def test_ideal_sphere_and_point_and_bar_within_quantization(quick):
    _, _, res = quick
    # Table 2 (25 mm sphere at 300 0 60, faceting 0.014): each touch within half a step
    s = res["table2"]["ideal"]
    c = np.array([300.0, 0.0, 60.0])
    bounds = []
    for p in s["points"]:
        t = np.array(p["centre"])
        n = (t - c) / np.linalg.norm(t - c)
        b = touch_bound(KIN, tf.approach_poses(t[None], DOWN)[0, :3, :3], t, n)
        bounds.append(b)
        assert -b / 2 - 0.015 - 1e-3 <= np.linalg.norm(t - c) - 14.5 <= b / 2 + 1e-3
    assert -max(bounds) - 0.03 <= s["p_size"] <= max(bounds) + 1e-3
    # Table 3: every configuration's centre within its bound
    centres = {"120": [91.925, -77.135, 250.0], "300": [300.0, 0.0, 160.0],
               "500": [409.576, 286.788, 60.0]}  # fmt: skip
    for dist, d in res["table3"]["ideal"].items():
        true = np.array(centres[dist])
        for row in d["configurations"]:
            beta = centre_error_bound(KIN, np.array(row["rotation"]), row["touches"], true, 0.006,
                                      np.radians(row["joints_deg"]))  # fmt: skip
            assert np.all(np.abs(np.array(row["centre"]) - true) <= beta + 1e-3)
    # Test C: each length error within the two balls' bounds
    pos = np.loadtxt(ROOT / "examples/ballbar/positions.csv", delimiter=",", skiprows=1)
    for row in res["test_c"]["ideal"]["positions"]:
        a, b = pos[row["position"] - 1].reshape(2, 3)
        room = 0.0
        for key, true in (("a", a), ("b", b)):
            rot = tf.approach_poses(true[None], DOWN)[0, :3, :3]
            room += np.linalg.norm(centre_error_bound(KIN, rot, row[f"touches_{key}"], true, 0.009))
        assert abs(row["error"]) <= room + 1e-3


def test_ideal_wing_scan_within_quantization(quick):
    """Every compensated point of the ideal scan lies within the normal-free step bound
    sum_j |J_j| / steps_per_rad_j of the true surface (the simulator uses the same STL), so
    the placed scan -> reference distances do too."""
    _, _, res = quick
    ideal = res["table1"]["ideal"]
    pts = read_mesh(ideal["mesh"]).vertices
    q = K.ik(KIN, tf.approach_poses(pts, DOWN)).joints
    jac = K.jacobian(KIN, q)[:, :3, :]
    bound = (np.linalg.norm(jac, axis=1) / KIN.steps_per_rad).sum(axis=1)
    assert ideal["exact"]["scan_to_ref_max"] <= bound.max() + 0.01
    assert ideal["exact"]["scan_to_ref_mean"] <= bound.mean() + 0.01
    assert ideal["scan"]["ok"] == ideal["scan"]["points"] == 80
