"""``aracmm fk`` / ``aracmm ik`` from the command line: outputs, JSON keys and bad input."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest
from click.testing import CliRunner

from aracmm import kinematics as K
from aracmm import transforms as tf
from aracmm.cli import main_group
from aracmm.config import load_model

KIN = load_model().kinematics


def run(*args: str) -> tuple[int, str, str]:
    r = CliRunner().invoke(main_group, list(args))
    return r.exit_code, r.stdout, r.stderr


def test_fk_json_rest_pose_flange():
    code, out, _ = run("fk", "0", "-90", "1.05", "0", "0", "0", "--flange", "--json")
    assert code == 0
    d = json.loads(out)
    assert {"x", "y", "z", "rx", "ry", "rz", "matrix"} <= d.keys()
    assert d["x"] == pytest.approx(68.944, abs=1e-3)
    assert d["y"] == pytest.approx(0.0, abs=1e-9)
    assert d["z"] == pytest.approx(733.607, abs=1e-3)
    m = np.array(d["matrix"])
    assert m.shape == (4, 4)
    # the Euler angles rebuild the matrix
    r = tf.euler_xyz_to_matrix(np.radians([d["rx"], d["ry"], d["rz"]]))[0]
    assert np.allclose(r, m[:3, :3], atol=1e-12)


def test_fk_human_output_and_limit_warning():
    code, out, err = run("fk", "0", "-90", "-5", "0", "0", "0")
    assert code == 0
    assert "tool: X" in out
    assert "J3 -5 outside [1, 143.7]" in err


def test_ik_json_round_trips_through_fk():
    code, out, _ = run("ik", "300", "100", "150", "--json", "--all")
    assert code == 0
    d = json.loads(out)
    q = np.radians(d["joints"])
    t = K.fk(KIN, q[None])[0]
    assert np.allclose(t[:3, 3], [300, 100, 150], atol=1e-9)
    assert np.allclose(t[:3, 2], [0, 0, -1], atol=1e-12)  # probe straight down
    assert len(d["solutions"]) == 8
    assert {s["branch"] for s in d["solutions"]} == set(K.BRANCH_NAMES)
    assert all({"joints", "branch", "valid"} <= s.keys() for s in d["solutions"])
    valid = [s for s in d["solutions"] if s["valid"]]
    assert valid and d["branch"] in {s["branch"] for s in valid}


def test_ik_with_orientation_and_near():
    q_ref = np.radians([10.0, -50.0, 80.0, 20.0, 30.0, -10.0])
    t = K.fk(KIN, q_ref[None])
    xyz, rpy = tf.pose_to_xyz_rpy(t)
    args = [f"{v:.12f}" for v in [*xyz[0], *np.degrees(rpy[0])]]
    near = [f"{v:.6f}" for v in np.degrees(q_ref)]
    code, out, _ = run("ik", *args, "--near", *near, "--json")
    assert code == 0, out
    assert np.allclose(json.loads(out)["joints"], np.degrees(q_ref), atol=1e-6)


def test_ik_unreachable_is_one_line_exit_2():
    code, out, err = run("ik", "900", "0", "0")
    assert code == 2
    assert out == ""
    assert err.strip().startswith("aracmm: unreachable: X 900 Y 0 Z 0")
    assert len(err.strip().splitlines()) == 1


def test_ik_limits_only_names_the_joint():
    # probe pointing straight down with RZ 0: the flange would need J6 (or J4) at 180 deg
    code, _, err = run("ik", "350", "0", "200", "180", "0", "0")
    assert code == 2
    assert "unreachable:" in err and "limits" in err and "J" in err


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (["fk", "1", "2", "3"], "fk needs 6 joint angles"),
        (["ik", "1", "2"], "ik needs X Y Z or X Y Z RX RY RZ"),
        (["fk", "1", "2", "3", "4", "5", "x"], "is not a valid float"),
        (["ik", "300", "0", "100", "--branch", "sideways"], "Invalid value for '--branch'"),
        (
            ["fk", "0", "0", "0", "0", "0", "0", "--config", "/nonexistent.toml"],
            "no such config file",
        ),
    ],
)
def test_bad_arguments_exit_2(args, needle):
    code, out, err = run(*args)
    assert code == 2
    assert needle in err
    assert "Traceback" not in out + err


def test_module_and_console_script_entry_points():
    r = subprocess.run(
        [sys.executable, "-m", "aracmm", "fk", "0", "-90", "1.05", "0", "0", "0", "--json"],
        capture_output=True,
        text=True,
        check=True,
    )
    assert json.loads(r.stdout)["z"] > 700
    r = subprocess.run(["aracmm", "--help"], capture_output=True, text=True, check=True)
    assert "fk" in r.stdout and "ik" in r.stdout
