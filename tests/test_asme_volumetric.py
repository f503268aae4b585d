"""``aracmm asme-test volumetric``: the ball bar in the simulator's 20 positions."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner
from quantization import centre_error_bound

from aracmm import transforms as tf
from aracmm.cli import main_group
from aracmm.config import load_model
from aracmm.metrology import parse_bar_positions

ROOT = Path(__file__).resolve().parent.parent
KIN = load_model().kinematics
POSITIONS = ROOT / "examples" / "ballbar" / "positions.csv"
BARS = parse_bar_positions(POSITIONS.read_text())
FACETING = 0.009  # 15 mm icosphere, subdivision 4: 0.0085 mm (tests/test_world.py)
ARGS = ["asme-test", "volumetric", "--positions", str(POSITIONS), "--length", "200",
        "--diameter", "15"]  # fmt: skip


def test_ideal_world_length_errors_within_their_quantization_bound(tmp_path):
    out = tmp_path / "bar.csv"
    r = CliRunner().invoke(
        main_group,
        [*ARGS, "--mpe", "0.5", "--output", str(out), "--port", "sim://?world=ballbar", "--json"],
    )
    assert r.exit_code == 0, r.stderr
    d = json.loads(r.stdout)
    assert d["n_positions"] == len(BARS) >= 20 and "by agreement" in d["method"]
    assert d["passed"] and d["mpe"] == 0.5
    for row, (a, b) in zip(d["positions"], BARS, strict=True):
        bounds = []
        for key, true in (("a", a), ("b", b)):
            rot = tf.approach_poses(true[None], (0, 0, -1))[0, :3, :3]
            beta = centre_error_bound(KIN, rot, row[f"touches_{key}"], true, FACETING)
            assert np.all(np.abs(np.array(row[key]) - true) <= beta + 1e-3), (row, beta)
            bounds.append(float(np.linalg.norm(beta)))
        assert abs(row["error"]) <= sum(bounds) + 1e-3
    e = np.array([row["error"] for row in d["positions"]])
    assert d["max_abs_error"] == np.abs(e).max()
    assert abs(d["two_rms"] - 2 * np.sqrt(np.mean(e**2))) < 1e-12
    # the file has the same numbers, written position by position
    rows = np.loadtxt(out, delimiter=",", skiprows=1)
    assert rows.shape == (len(BARS), 9)
    assert np.allclose(rows[:, 8], e, atol=1e-6)


def test_a_lost_link_keeps_the_positions_measured(tmp_path):
    out = tmp_path / "bar.csv"
    r = CliRunner().invoke(
        main_group,
        [*ARGS, "--mpe", "0.5", "--output", str(out),
         "--port", "sim://?world=ballbar&lose_after_s=200"],
    )  # fmt: skip
    assert r.exit_code == 2 and "Traceback" not in r.stderr
    assert "positions measured (saved in" in r.stderr
    k = int(r.stderr.split(" of ")[0].split()[-1])
    assert 0 < k < len(BARS)
    rows = np.loadtxt(out, delimiter=",", skiprows=1, ndmin=2)
    assert len(rows) == k and list(rows[:, 0]) == list(range(1, k + 1))
    # and a second run does not overwrite them
    again = CliRunner().invoke(main_group, [*ARGS, "--mpe", "0.5", "--output", str(out)])
    assert again.exit_code == 2 and "already exists" in again.stderr
    assert len(np.loadtxt(out, delimiter=",", skiprows=1, ndmin=2)) == k


def test_bad_input_before_motion(tmp_path):
    bad = tmp_path / "bad.csv"
    bad.write_text("ax,ay,az,bx,by,bz\n300,0,60,500,0,60\n1,2,3\n")
    far = tmp_path / "far.csv"
    far.write_text("900,0,60,1100,0,60\n")
    short = tmp_path / "short.csv"
    short.write_text("300,0,60,400,0,60\n")
    cases = [
        (["--positions", str(tmp_path / "none.csv")], "cannot read"),
        (["--positions", str(bad)], "line 3: need 6 numbers"),
        (["--positions", str(far)], "position 1 ball a cannot be probed"),
        (["--positions", str(short)], "100.0 mm apart"),
        (["--positions", str(POSITIONS), "--mpe", "0"], "--mpe"),
        (["--positions", str(POSITIONS), "--length", "-200"], "--length"),
    ]
    for extra, needle in cases:
        args = ["asme-test", "volumetric", "--length", "200", "--diameter", "15", "--mpe", "0.5"]
        r = CliRunner().invoke(main_group, [*args, *extra, "--port", "sim://?world=ballbar"])
        assert r.exit_code == 2 and needle in r.stderr and "Traceback" not in r.stderr, (
            extra,
            r.stderr,
        )


def test_pausing_without_anyone_at_the_keyboard_stops_cleanly(tmp_path):
    """--pause waits for Enter before each position (to move the bar); end of input stops the
    test with one line, the positions measured so far kept."""
    out = tmp_path / "bar.csv"
    # every position of the world (it holds them all at once: with fewer in the file, the
    # travel height would not clear the others' balls, which the probe body then hits)
    r = CliRunner().invoke(
        main_group,
        [*ARGS, "--mpe", "0.5", "--pause", "--output", str(out),
         "--port", "sim://?world=ballbar"],
        input="\n",  # Enter once: position 1 is measured, then the input ends
    )  # fmt: skip
    assert r.exit_code == 2 and "stopped before position 2" in r.stderr, r.stderr
    assert "1 of 20 positions measured" in r.stderr
    assert len(np.loadtxt(out, delimiter=",", skiprows=1, ndmin=2)) == 1


def test_find_copes_with_positions_a_few_millimetres_off(tmp_path):
    """Positions typed by hand, each ball 4.5 mm off in some direction: the plain test misses
    (and says to add --find); with --find the length errors meet the same bound."""
    bars = BARS[[5, 14]]  # mid-volume: find's longer searches reach farther than the pattern
    rng = np.random.default_rng(4)
    off = bars + rng.normal(size=(2, 2, 3))
    off = bars + 4.5 * (off - bars) / np.linalg.norm(off - bars, axis=2)[..., None]
    rough = tmp_path / "rough.csv"
    rough.write_text("".join(",".join(f"{v:.3f}" for v in row) + "\n" for row in off.reshape(2, 6)))
    args = [*ARGS[:3], str(rough), *ARGS[4:], "--mpe", "0.5", "--port", "sim://?world=ballbar"]
    r = CliRunner().invoke(main_group, args)
    assert r.exit_code == 2 and "add --find" in r.stderr and "the positions file" in r.stderr
    r = CliRunner().invoke(main_group, [*args, "--find", "--json"])
    assert r.exit_code == 0, r.stderr
    for row, (a, b) in zip(json.loads(r.stdout)["positions"], bars, strict=True):
        room = 0.0
        for key, true in (("a", a), ("b", b)):
            rot = tf.approach_poses(true[None], (0, 0, -1))[0, :3, :3]
            beta = centre_error_bound(KIN, rot, row[f"touches_{key}"], true, FACETING)
            assert np.all(np.abs(np.array(row[key]) - true) <= beta + 1e-3)
            room += float(np.linalg.norm(beta))
        assert abs(row["error"]) <= room + 1e-3


def test_measurable_positions_names_what_a_find_route_cannot_reach():
    """The example's positions all pass as they are; with --find the finding searches wait
    farther out and position 1 (low, near the base) needs J3 past its limit: that one alone
    is left out, and the whole file is still refused by the test itself."""
    from aracmm.config import load_model
    from aracmm.errors import AracmmError
    from aracmm.procedures.volumetric import (
        VolumetricSettings,
        check_volumetric,
        measurable_positions,
    )

    model = load_model()
    path = str(Path(__file__).resolve().parent.parent / "examples" / "ballbar" / "positions.csv")
    kw = {"length_mm": 200.0, "diameter_mm": 15.0, "mpe_mm": 0.5, "tip_radius_mm": 2.0}
    plain = VolumetricSettings.from_file(model, path, **kw)
    assert measurable_positions(plain).all() and len(plain.bars) == 20
    find = VolumetricSettings.from_file(model, path, **kw, find=True)
    ok = measurable_positions(find)
    assert not ok[0] and ok[1:].all()
    with pytest.raises(AracmmError, match="position 1 ball a cannot be probed"):
        check_volumetric(find)
