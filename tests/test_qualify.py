"""``aracmm qualify``: the effective tip diameter, written back with a backup, shrinks P_Size."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
from click.testing import CliRunner

from aracmm.cli import main_group
from aracmm.config import load_model, write_probe_qualification

ROOT = Path(__file__).resolve().parent.parent
PORT = "sim://?world=sphere&errors=realistic&seed=3&homing_seed=3"
SPHERE = ["--center", "300", "0", "60", "--diameter", "25"]


def keys(text: str, name: str) -> int:
    return sum(1 for ln in text.splitlines() if ln.split("=")[0].strip() == name)


def run(*args: str) -> dict:
    r = CliRunner().invoke(main_group, [*args, "--json"])
    assert r.exit_code == 0, r.stderr
    return json.loads(r.stdout)


def test_qualification_then_sphere_test_realistic(tmp_path):
    cfg = tmp_path / "arm.toml"
    shutil.copy(ROOT / "configs" / "ar3.toml", cfg)
    before = run("asme-test", "sphere", *SPHERE, "--pattern", "25", "--config", str(cfg),
                 "--port", PORT)  # fmt: skip
    q = run("qualify", *SPHERE, "--config", str(cfg), "--port", PORT)
    assert 0 < q["effective_tip_diameter_mm"] < q["nominal_tip_diameter_mm"]  # pre-travel
    assert Path(q["backup"]).read_text() == (ROOT / "configs" / "ar3.toml").read_text()
    model = load_model(cfg)
    assert abs(2 * model.probe.effective_tip_radius_mm - q["effective_tip_diameter_mm"]) < 1e-5
    assert model.probe.tip_radius_mm == 2.0  # the physical ball is unchanged
    after = run("asme-test", "sphere", *SPHERE, "--pattern", "25", "--config", str(cfg),
                "--port", PORT)  # fmt: skip
    assert abs(after["p_size"]) < abs(before["p_size"])
    assert abs(after["p_size"]) < 0.5 * abs(before["p_size"])


def test_write_back_replaces_and_keeps_comments(tmp_path):
    cfg = tmp_path / "arm.toml"
    shutil.copy(ROOT / "configs" / "ar3.toml", cfg)
    write_probe_qualification(cfg, 3.9)
    write_probe_qualification(cfg, 3.8)
    text = cfg.read_text()
    assert keys(text, "effective_tip_diameter_mm") == 1 and "3.800000" in text
    assert "# The probe:" in text  # comments survive
    assert load_model(cfg).probe.effective_tip_diameter_mm == 3.8
    assert len(list(tmp_path.glob("arm.toml.*.bak"))) >= 1


def test_write_back_of_the_tool_keeps_every_backup(tmp_path):
    cfg = tmp_path / "arm.toml"
    original = (ROOT / "configs" / "ar3.toml").read_text()
    cfg.write_text(original)
    b1 = write_probe_qualification(cfg, 3.9, tool_mm=[0.1, -0.2, -80.0])
    b2 = write_probe_qualification(cfg, tool_mm=[0.15, -0.25, -80.0])  # same second, most likely
    assert b1 != b2 and b1.read_text() == original  # the first backup is never overwritten
    probe = load_model(cfg).probe
    assert probe.qualified_tool_mm == (0.15, -0.25, -80.0)
    assert probe.effective_tip_diameter_mm == 3.9
    assert np.allclose(load_model(cfg).kinematics.flange_T_tool[:3, 3], [0.15, -0.25, -80.0])
    assert np.allclose(probe.flange_T_tool(physical=True)[:3, 3], [0.0, 0.0, -80.0])
    text = cfg.read_text()
    assert keys(text, "qualified_tool_mm") == 1 and "# The probe:" in text


def test_a_bad_tool_in_the_config_is_one_line(tmp_path):
    cfg = tmp_path / "arm.toml"
    text = (ROOT / "configs" / "ar3.toml").read_text()
    cfg.write_text(
        text.replace(
            "offset_mm = [0.0, 0.0, 0.0]", "offset_mm = [0.0, 0.0, 0.0]\nqualified_tool_mm = [1, 2]"
        )
    )
    r = CliRunner().invoke(main_group, ["config", "check", str(cfg)])
    assert r.exit_code == 2 and "probe.qualified_tool_mm" in r.stderr, r.stderr
