"""The arm model file: loading, validation errors that name file, key and problem."""

from __future__ import annotations

import json
import math
import re
from pathlib import Path

import pytest
from click.testing import CliRunner
from hypothesis import given, settings
from hypothesis import strategies as st

from aracmm.cli import main_group
from aracmm.config import load_model
from aracmm.errors import ConfigError

ROOT = Path(__file__).resolve().parent.parent
AR3 = (ROOT / "configs" / "ar3.toml").read_text()


def write(tmp_path: Path, text: str) -> Path:
    p = tmp_path / "arm.toml"
    p.write_text(text)
    return p


def test_default_model_matches_reference_facts():
    m = load_model(ROOT / "configs" / "ar3.toml")
    assert m.name == "AR3"
    assert [j.name for j in m.joints] == ["J1", "J2", "J3", "J4", "J5", "J6"]
    # ../shared/reference/ar3.md: steps per degree derived from steps over range
    expect = [44.44, 55.54, 55.95, 42.72, 21.89, 21.34]
    assert [round(j.steps_per_deg, 2) for j in m.joints] == expect
    assert [j.home for j in m.joints] == ["min", "min", "max", "min", "min", "max"]
    assert m.rest_deg.tolist() == [0, -90, 1.05, 0, 0, 0]
    assert m.probe.tip_radius_mm == 2.0
    t = m.probe.flange_T_tool()
    assert t[2, 3] == -m.probe.length_mm


def test_default_path_is_found_from_anywhere(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    monkeypatch.delenv("ARACMM_CONFIG", raising=False)
    assert load_model().name == "AR3"


@pytest.mark.parametrize(
    ("old", "new", "key", "problem"),
    [
        ('name = "J3"\n', 'name = "J3"\nbogus = 1\n', "joint[3].bogus", "unknown key"),
        ("a_mm = 305.0", 'a_mm = "305"', "joint[2].a_mm", "must be a number"),
        ("max_deg = 143.7", "max_deg = -5.0", "joint[3].max_deg", "greater than min_deg"),
        (
            "steps_over_range = 7198",
            "steps_over_range = 7198.5",
            "joint[2].steps_over_range",
            "must be an integer",
        ),
        ("steps_over_range = 7198", "steps_over_range = 0", "joint[2].steps_over_range", "between"),
        ('home = "max"', 'home = "up"', "joint[3].home", "must be one of"),
        ("rest_deg = 1.05", "rest_deg = 0.5", "joint[3].rest_deg", "within"),
        ("tip_diameter_mm = 4.0", "tip_diameter_mm = 0.0", "probe.tip_diameter_mm", "> 0"),
        ("offset_mm = [0.0, 0.0, 0.0]", "offset_mm = [0.0, 0.0]", "probe.offset_mm", "list of 3"),
        ("max_speed_deg_s = 45.0", "max_speed_deg_s = -1.0", "joint[1].max_speed_deg_s", "> 0"),
        ("alpha_deg = 90.0", "alpha_deg = 80.0", "joint[3].alpha_deg", "closed-form IK"),
        ("length_mm = 80.0\n", "", "probe.length_mm", "missing"),
    ],
)
def test_validation_errors_name_file_key_problem(tmp_path, old, new, key, problem):
    assert old in AR3
    p = write(tmp_path, AR3.replace(old, new, 1))
    with pytest.raises(ConfigError) as err:
        load_model(p)
    msg = str(err.value)
    assert msg.startswith(f"{p}: {key}: "), msg
    assert problem in msg
    assert "\n" not in msg


def test_wrong_joint_count(tmp_path):
    head, _, _ = AR3.partition('[[joint]]\nname = "J6"')
    p = write(tmp_path, head + "[probe]\nlength_mm = 80.0\ntip_diameter_mm = 4.0\n")
    with pytest.raises(ConfigError, match=r"joint: need exactly 6"):
        load_model(p)


def test_syntax_error_missing_file_and_binary(tmp_path):
    with pytest.raises(ConfigError, match="TOML syntax error"):
        load_model(write(tmp_path, "name = \n"))
    with pytest.raises(ConfigError, match="no such config file"):
        load_model(tmp_path / "nope.toml")
    b = tmp_path / "bin.toml"
    b.write_bytes(b"\xff\xfe\x00\x01")
    with pytest.raises(ConfigError, match="not a text file"):
        load_model(b)


@settings(max_examples=60, deadline=None)
@given(st.one_of(st.floats(allow_nan=True), st.integers(), st.text(max_size=5), st.booleans()))
def test_any_value_for_a_length_is_accepted_or_rejected_cleanly(value):
    """Parser property: whatever TOML value sits in d_mm, loading either succeeds with that
    value or fails with a one-line ConfigError naming joint[1].d_mm."""
    if isinstance(value, str):
        # a valid TOML basic string: JSON escapes, plus DEL, which TOML forbids raw
        lit = json.dumps(value, ensure_ascii=False).replace("\x7f", "\\u007f")
    elif isinstance(value, bool):
        lit = "true" if value else "false"
    elif isinstance(value, float) and math.isnan(value):
        lit = "nan"
    elif isinstance(value, float) and math.isinf(value):
        lit = "inf" if value > 0 else "-inf"
    else:
        lit = repr(value)
    text = AR3.replace("d_mm = 169.77", f"d_mm = {lit}", 1)
    import tempfile

    with tempfile.TemporaryDirectory() as d:
        p = Path(d) / "a.toml"
        p.write_text(text, encoding="utf-8")
        try:
            m = load_model(p)
        except ConfigError as exc:
            assert re.match(rf"^{re.escape(str(p))}: joint\[1\]\.d_mm: ", str(exc)), str(exc)
            assert "\n" not in str(exc)
        else:
            assert m.joints[0].d_mm == float(value)
            assert abs(float(value)) <= 5000


def test_cli_config_check(tmp_path):
    r = CliRunner().invoke(main_group, ["config", "check", str(ROOT / "configs" / "ar3.toml")])
    assert r.exit_code == 0, r.output
    assert "ok, arm 'AR3'" in r.output and "J6" in r.output
    bad = write(tmp_path, AR3.replace("a_mm = 305.0", "a_mm = true", 1))
    r = CliRunner().invoke(main_group, ["config", "check", str(bad)])
    assert r.exit_code == 2
    lines = [ln for ln in r.output.splitlines() if ln.strip()]
    assert lines == [f"aracmm: {bad}: joint[2].a_mm: must be a number, got bool True"]
    assert "Traceback" not in r.output
