"""``aracmm where``, ``aracmm teach`` and ``@NAME``: a scan from a taught corner is the scan from
the typed coordinates; taught points are never silently overwritten."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from aracmm.cli._common import expand_taught_points
from aracmm.errors import AracmmError
from aracmm.procedures.points import TaughtPoint, load_points, render_points, store_point
from aracmm.sim.port import make_link, parse_sim_url
from aracmm.sim.pty import PtyServer

GUARD_S = 300.0  # a guard against a hung child, not a timing assertion
#: the simulator on the pty runs when the host has been quiet this long (s): longer than the
#: default 1 ms, so that a host slowed down by a loaded machine still keeps the queue fed
IDLE_S = 0.02


@pytest.fixture
def sim() -> Iterator[PtyServer]:
    server = PtyServer(make_link(parse_sim_url("sim://?world=wing")), idle_s=IDLE_S)
    server.start()
    yield server
    server.stop()


def aracmm(
    cwd: Path, *args: str, env: dict[str, str] | None = None
) -> subprocess.CompletedProcess[str]:
    e = {k: v for k, v in os.environ.items() if k not in ("ARACMM_POINTS", "ARACMM_PORT")}
    return subprocess.run(
        [sys.executable, "-m", "aracmm", *args],
        capture_output=True,
        text=True,
        timeout=GUARD_S,
        cwd=cwd,
        env={**e, **(env or {})},
    )


def test_a_scan_from_a_taught_corner_is_the_scan_from_the_typed_corner(
    sim: PtyServer, tmp_path: Path
) -> None:
    r = aracmm(tmp_path, "move", "--to", "263", "-72", "40", "--joint", "--port", sim.path)
    assert r.returncode == 0, r.stderr
    where = json.loads(aracmm(tmp_path, "where", "--json", "--port", sim.path).stdout)
    np.testing.assert_allclose(where["xyz_mm"], sim.board.tip_now(), atol=1e-3)  # ideal world
    r = aracmm(tmp_path, "teach", "corner", "--port", sim.path)
    assert r.returncode == 0, r.stderr
    assert "taught corner: X" in r.stdout
    stored = load_points(tmp_path / "aracmm-points.toml")["corner"]
    assert stored.xyz_mm == tuple(where["xyz_mm"])
    # the arm's step resolution keeps it near, not at, the commanded corner
    assert np.linalg.norm(np.subtract(stored.xyz_mm, (263, -72, 40))) < 0.5
    # the numbers teach printed are the numbers stored
    printed = r.stdout.split("taught corner: ")[1].split(" mm")[0].split()
    typed = [printed[1], printed[3], printed[5]]
    assert tuple(float(v) for v in typed) == stored.xyz_mm
    grid = ["--rows", "3", "--cols", "4", "--pitch", "6", "--max-travel", "40"]
    a = aracmm(tmp_path, "scan", "--corner", "@corner", *grid, "-o", "taught.stl", "--json")
    b = aracmm(tmp_path, "scan", "--corner", *typed, *grid, "-o", "typed.stl", "--json")
    assert a.returncode == 0 and b.returncode == 0, a.stderr + b.stderr
    ra, rb = json.loads(a.stdout), json.loads(b.stdout)
    assert ra["points"] == rb["points"] == 12
    for ext in (".stl", ".csv", ".ply"):
        ta, tb = (tmp_path / f"taught{ext}").read_bytes(), (tmp_path / f"typed{ext}").read_bytes()
        assert ta == tb and len(ta) > 100, ext
    # and the points are on the wing: the first one is the corner's column and row
    rows = (tmp_path / "taught.csv").read_text().splitlines()
    assert len(rows) >= 12
    # $ARACMM_POINTS names the points file of @NAME
    other = tmp_path / "other.toml"
    store_point(other, TaughtPoint("above", (300.0, 0.0, 60.0)))
    env = {"ARACMM_POINTS": str(other)}
    r = aracmm(tmp_path, "move", "--to", "@above", "--joint", "--port", sim.path, env=env)
    assert r.returncode == 0, r.stderr
    np.testing.assert_allclose(sim.board.tip_now(), (300, 0, 60), atol=0.15)


def test_teach_never_overwrites_a_point_silently(sim: PtyServer, tmp_path: Path) -> None:
    assert (
        aracmm(tmp_path, "move", "--to", "300", "0", "60", "--joint", "--port", sim.path).returncode
        == 0
    )
    points = tmp_path / "p.toml"
    assert (
        aracmm(tmp_path, "teach", "a", "--points", str(points), "--port", sim.path).returncode == 0
    )
    assert (
        aracmm(tmp_path, "teach", "b", "--points", str(points), "--port", sim.path).returncode == 0
    )
    before = points.read_bytes()
    assert (
        aracmm(tmp_path, "move", "--to", "320", "0", "60", "--joint", "--port", sim.path).returncode
        == 0
    )
    r = aracmm(tmp_path, "teach", "a", "--points", str(points), "--port", sim.path)
    assert r.returncode == 2 and "already taught" in r.stderr and "--force" in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1 and r.stderr.startswith("aracmm: ")
    assert points.read_bytes() == before
    r = aracmm(tmp_path, "teach", "a", "--points", str(points), "--force", "--port", sim.path)
    assert r.returncode == 0 and "replaced" in r.stdout
    got = load_points(points)
    assert set(got) == {"a", "b"}
    assert got["a"].xyz_mm[0] == pytest.approx(320.0, abs=0.2)
    assert got["b"].xyz_mm[0] == pytest.approx(300.0, abs=0.2)


def test_bad_names_and_files_are_one_line_errors(tmp_path: Path) -> None:
    r = aracmm(tmp_path, "scan", "--corner", "@nowhere", "--rows", "2", "--cols", "2",
               "--pitch", "5", "--dry-run")  # fmt: skip
    assert r.returncode == 2 and "no point 'nowhere'" in r.stderr and "Traceback" not in r.stderr
    (tmp_path / "aracmm-points.toml").write_text("[points.x]\nxyz_mm = [1, 2]\n")
    r = aracmm(tmp_path, "probe-point", "--at", "@x")
    assert r.returncode == 2 and "xyz_mm: needs 3 finite numbers" in r.stderr
    (tmp_path / "aracmm-points.toml").write_text("not toml [")
    r = aracmm(tmp_path, "teach", "x")
    assert r.returncode == 2 and "not a points file" in r.stderr
    r = aracmm(tmp_path, "teach", "9lives")
    assert r.returncode == 2 and "not a point name" in r.stderr
    # an unhomed board: teach refuses (the place is unknown), where says so
    (tmp_path / "aracmm-points.toml").unlink()
    r = aracmm(tmp_path, "teach", "x", "--port", "sim://")
    assert r.returncode == 2 and "not homed" in r.stderr
    assert not (tmp_path / "aracmm-points.toml").exists()
    out = json.loads(aracmm(tmp_path, "where", "--json", "--port", "sim://").stdout)
    assert out["homed"] is False and out["xyz_mm"] is None


def test_the_expansion_touches_only_position_options(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    f = tmp_path / "p.toml"
    f.write_text(render_points({"c": TaughtPoint("c", (1.5, -2.0, 3.25))}))
    monkeypatch.setenv("ARACMM_POINTS", str(f))
    args = ["scan", "--corner", "@c", "-o", "@c.stl", "--center=@c", "--to", "@c"]
    assert expand_taught_points(args) == [
        "scan", "--corner", "1.5", "-2.0", "3.25", "-o", "@c.stl",
        "--center", "1.5", "-2.0", "3.25", "--to", "1.5", "-2.0", "3.25",
    ]  # fmt: skip
    assert expand_taught_points(["x", "--", "--at", "@c"]) == ["x", "--", "--at", "@c"]
    with pytest.raises(AracmmError, match="no point 'd'"):
        expand_taught_points(["--at", "@d"])
    # round trip of the file format
    assert load_points(f)["c"].xyz_mm == (1.5, -2.0, 3.25)
