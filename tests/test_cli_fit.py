"""``aracmm fit``: the NIST sets from a file through the command line, and bad files."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from aracmm.cli import main_group

NIST = Path(__file__).parent / "data" / "nist-spheres"


@pytest.mark.parametrize("name", ["sph11", "sph14", "sph16", "sph20"])
def test_fit_sphere_json_matches_nist(name):
    r = CliRunner().invoke(main_group, ["fit", "sphere", str(NIST / f"{name}.ds"), "--json"])
    assert r.exit_code == 0, r.stderr
    d = json.loads(r.stdout)
    cert = np.array([float(v) for v in (NIST / f"{name}.fit").read_text().split()])
    assert {"center", "diameter", "rms", "form"} <= d.keys()
    assert np.allclose(d["center"], cert[:3], atol=1e-9)
    assert abs(d["diameter"] - cert[3]) < 1e-9
    # the uncertainties, recomputed here: sigma^2 (J^T J)^-1 with n - 4 degrees of freedom
    lines = (NIST / f"{name}.ds").read_text().split("\n")[1 : int(d["n"]) + 1]
    pts = np.array([[float(v) for v in ln.split()] for ln in lines])
    diff = pts - np.array(d["center"])
    dist = np.linalg.norm(diff, axis=1)
    r = dist - d["radius"]
    jac = np.column_stack([-diff / dist[:, None], -np.ones(len(pts))])
    cov = np.linalg.inv(jac.T @ jac) * (r @ r) / (len(pts) - 4)
    np.testing.assert_allclose(d["sigma_center"], np.sqrt(np.diag(cov)[:3]), rtol=1e-6)
    assert d["sigma_diameter"] == pytest.approx(2 * np.sqrt(cov[3, 3]), rel=1e-6)
    assert d["rms"] == pytest.approx(np.sqrt(np.mean(r**2)), rel=1e-6)
    assert d["form"] == pytest.approx(np.ptp(r), rel=1e-6)


def test_fit_plane_and_circle_from_csv(tmp_path):
    t = np.linspace(0, 2 * np.pi, 13)[:-1]
    pts = np.stack([10 + 5 * np.cos(t), -3 + 5 * np.sin(t), np.full_like(t, 7.0)], axis=1)
    f = tmp_path / "c.csv"
    f.write_text("x,y,z\n" + "\n".join(",".join(f"{v:.12f}" for v in p) for p in pts) + "\n")
    r = CliRunner().invoke(main_group, ["fit", "circle", str(f), "--json"])
    assert r.exit_code == 0, r.stderr
    d = json.loads(r.stdout)
    assert np.allclose(d["center"], [10, -3, 7], atol=1e-9) and abs(d["diameter"] - 10) < 1e-9
    r = CliRunner().invoke(main_group, ["fit", "plane", str(f), "--json"])
    assert np.allclose(np.abs(json.loads(r.stdout)["normal"]), [0, 0, 1], atol=1e-12)


def test_fit_bad_input(tmp_path):
    bad = tmp_path / "flat.xyz"
    bad.write_text("0 0 0\n1 0 0\n0 1 0\n1 1 0\n")
    for args, needle in [
        (["fit", "sphere", str(bad)], "coplanar"),
        (["fit", "sphere", str(tmp_path / "none.csv")], "none.csv"),
    ]:
        r = CliRunner().invoke(main_group, args)
        assert r.exit_code == 2 and needle in r.stderr and "Traceback" not in r.stderr
