"""``aracmm doctor`` against the simulator's fault parameters: each problem named, with its fix."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from click.testing import CliRunner

from aracmm.cli import main_group
from aracmm.config import data_path
from aracmm.link.protocol import StatusFlags

ANSWERS = ["--directions", "yyyyyy", "--at-rest", "--json"]


def doctor(port: str, *args: str) -> tuple[int, dict[str, Any]]:
    r = CliRunner().invoke(main_group, ["doctor", "--port", port, *args])
    assert r.exception is None or isinstance(r.exception, SystemExit), r.output
    return r.exit_code, json.loads(r.stdout)


def by_check(out: dict[str, Any]) -> dict[str, dict[str, Any]]:
    return {f["check"]: f for f in out["findings"]}


def failures(out: dict[str, Any]) -> dict[str, dict[str, Any]]:
    return {f["check"]: f for f in out["findings"] if f["severity"] == "fail"}


def test_a_sound_installation_passes_every_check() -> None:
    code, out = doctor("sim://", *ANSWERS)
    assert code == 0 and out["ok"] and not failures(out)
    checks = by_check(out)
    for name in ("port", "firmware", "protocol", "config", "e-stop", "probe", "link"):
        assert name in checks
    for j in range(1, 7):
        assert checks[f"switch J{j}"]["severity"] == "ok"
        assert checks[f"direction J{j}"]["severity"] == "ok"
        assert checks[f"homing J{j}"]["severity"] == "ok"
    assert "no errors" in checks["link"]["message"]


@pytest.mark.parametrize(
    ("fault", "check", "words", "fix"),
    [
        ("broken_switch=J3", "homing J3", "never triggered", "check the switch, its cable"),
        ("stuck_switch=J2", "switch J2", "reads active now", "check its cable, connector and pin"),
        ("stuck_probe=1", "probe", "reads triggered with the stylus free", "free the stylus"),
        ("estop=1", "e-stop", "E-stop input is active", "release the E-stop"),
    ],
)
def test_each_fault_is_named_with_its_fix(fault: str, check: str, words: str, fix: str) -> None:
    code, out = doctor(f"sim://?{fault}", *ANSWERS)
    assert code == 1 and not out["ok"]
    bad = failures(out)
    assert list(bad) == [check], bad  # that problem, and no other
    assert words in bad[check]["message"] and fix in bad[check]["fix"]
    checks = by_check(out)
    if fault.startswith("stuck_switch"):
        # the stuck joint is not homed (it would run away from a switch it cannot leave)
        assert checks["homing J2"]["severity"] == "info"
        assert checks["homing J1"]["severity"] == "ok"
    if fault.startswith("estop"):
        assert "not run" in checks["directions"]["message"]


def test_a_config_mismatch_is_named_with_its_fix(tmp_path: Path) -> None:
    other = tmp_path / "other-arm.toml"
    text = data_path("ar3.toml").read_text()
    assert "max_speed_deg_s = 45.0" in text
    other.write_text(text.replace("max_speed_deg_s = 45.0", "max_speed_deg_s = 40.0", 1))
    code, out = doctor(f"sim://?board_config={other}", *ANSWERS)
    assert code == 1
    bad = failures(out)
    assert list(bad) == ["config"]
    assert "another arm model" in bad["config"]["message"]
    assert "--allow-disable --config" in bad["config"]["fix"]
    checks = by_check(out)
    assert "not run" in checks["directions"]["message"]  # nothing moves on a mismatch
    # the same file on both sides: no mismatch
    code, out = doctor(f"sim://?board_config={other}", *ANSWERS[:-1], "--config", str(other),
                       "--json")  # fmt: skip
    assert code == 0 and by_check(out)["config"]["severity"] == "ok"


def test_a_wrong_direction_stops_before_homing_and_says_so() -> None:
    code, out = doctor("sim://", "--directions", "ynyyyy", "--at-rest", "--json")
    assert code == 1
    bad = failures(out)
    assert list(bad) == ["direction J2"]
    assert "swap one coil pair of J2" in bad["direction J2"]["fix"]
    checks = by_check(out)
    assert "wrong way" in checks["homing check"]["message"]
    assert not any(c.startswith("homing J") for c in checks)
    # the rest pose was declared and is still the board's belief: said, with the fix
    assert checks["reference"]["severity"] == "warn"
    assert "run aracmm home" in checks["reference"]["fix"]


def test_without_answers_or_a_terminal_nothing_is_declared_or_recorded() -> None:
    code, out = doctor("sim://", "--json")
    checks = by_check(out)
    assert code == 0
    assert "pose is unknown" in checks["directions"]["message"]
    # not declared at rest: homing still runs and homes every joint
    assert all(checks[f"homing J{j}"]["severity"] == "ok" for j in range(1, 7))
    r = CliRunner().invoke(main_group, ["doctor", "--directions", "yy"])
    assert r.exit_code == 2 and "six letters" in r.stderr


def test_a_port_that_is_not_there_is_a_finding() -> None:
    code, out = doctor("/dev/does-not-exist", "--json")
    assert code == 1
    bad = failures(out)
    assert list(bad) == ["port"] and "dialout" in bad["port"]["fix"]


def test_the_stuck_probe_fault_of_the_simulator() -> None:
    """A stuck probe reads active at rest, makes every search start already triggered, and
    never sees a collision (its input never changes)."""
    from aracmm.config import load_model
    from aracmm.machine import ArmMachine, ProbeAlreadyTriggered, ensure_ready, open_arm

    with open_arm("sim://?world=wing&stuck_probe=1", load_model()) as arm:
        ensure_ready(arm)
        m = ArmMachine(arm)
        m.travel(np.array([300.0, 0.0, 40.0]), 60.0)
        assert arm.status().flags & StatusFlags.PROBE
        with pytest.raises(ProbeAlreadyTriggered):
            m.probe(np.array([300.0, 0.0, 0.0]), 5.0)
        m.recover()
        m.move(np.array([300.0, 0.0, 5.0]), 20.0)  # through the wing: no edge, no halt
        assert arm.port.board.tip_now()[2] == pytest.approx(5.0, abs=0.15)
