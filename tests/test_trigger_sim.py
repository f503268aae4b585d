"""The trigger lag on the simulator: qualification measures the lag the simulated probe has
(a test may ask the simulator; aracmm never does), the machine corrects each touch by it
exactly, and a scan's fast single touch (--fast-touch) then lands where the slow double touch
does."""

from __future__ import annotations

import json
import shutil
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from aracmm.cli import main_group
from aracmm.config import data_path, load_model
from aracmm.machine import ArmMachine, open_arm
from aracmm.sim.physics import PRESETS

ROOT = Path(__file__).resolve().parent.parent
SPHERE = ["--center", "300", "0", "60", "--diameter", "25", "--spins", "none"]
DELAY_S = 0.002  # four times the realistic preset's, so that the effect stands out of the steps


def world(tmp_path: Path, name: str, delay_s: float = DELAY_S) -> str:
    """The shipped world ``name`` with every error off but a trigger delay of ``delay_s``."""
    text = data_path("sim", f"{name}.toml").read_text()
    text = text.replace('mesh = "meshes/', f'mesh = "{data_path("sim", "meshes")}/')
    path = tmp_path / f"{name}_lag.toml"
    path.write_text(text + f"\n[error_overrides]\ntrigger_delay_s = {delay_s}\n")
    return f"sim://?world={path}"


def run(*args: str) -> dict:
    r = CliRunner().invoke(main_group, [*args, "--json"])
    assert r.exit_code == 0, r.output
    return json.loads(r.stdout)


@pytest.mark.parametrize(
    "case",
    [
        "delay",
        "realistic",
    ],
)
def test_qualification_measures_the_simulated_probes_lag(tmp_path, case):
    if case == "delay":
        port, truth = world(tmp_path, "sphere"), DELAY_S
    else:
        port = "sim://?world=sphere&errors=realistic&seed=2&homing_seed=5"
        truth = PRESETS["realistic"].trigger_delay_s
    q = run("qualify", *SPHERE, "--no-write", "--port", port)
    lag = q["trigger_lag"]
    assert lag["searches"] == 120 and lag["inconsistent"] <= 2
    assert 0 < lag["trigger_lag_sd_s"] < 0.0004
    assert abs(lag["trigger_lag_s"] - truth) < max(3.0 * lag["trigger_lag_sd_s"], 1e-4)
    assert lag["reference_speed_mm_s"] == 5.0


def test_qualification_writes_the_lag_and_the_scan_then_touches_once(tmp_path):
    cfg = tmp_path / "arm.toml"
    shutil.copy(ROOT / "configs" / "ar3.toml", cfg)
    run("qualify", *SPHERE, "--config", str(cfg), "--lag-touches", "4", "--lag-places", "3",
        "--pattern", "9",
        "--port", world(tmp_path, "sphere"))  # fmt: skip
    probe = load_model(cfg).probe
    assert probe.lag_qualified and probe.lag_reference_speed_mm_s == 5.0
    assert 0.0 <= probe.trigger_lag_s < 0.01
    text = cfg.read_text()
    assert text.count("trigger_lag_s =") == 1
    # qualified again: the keys are replaced, not repeated
    run("qualify", *SPHERE, "--config", str(cfg), "--lag-touches", "4", "--lag-places", "3",
        "--pattern", "9",
        "--port", world(tmp_path, "sphere"))  # fmt: skip
    assert cfg.read_text().count("trigger_lag_s =") == 1
    grid = ["--corner", "300", "-15", "60", "--rows", "2", "--cols", "2", "--pitch", "5",
            "--max-travel", "40", "--port", world(tmp_path, "block")]  # fmt: skip
    out = tmp_path / "s.stl"
    run("scan", *grid, "-o", str(out), "--config", str(cfg), "--fast-touch")
    head = json.loads(out.with_suffix(".journal.jsonl").read_text().splitlines()[0])
    params = head.get("params", head)
    assert params["cycle"]["double_touch"] is False
    assert params["cycle"]["touch_speed"] == params["cycle"]["fast_speed"] == 30.0
    assert params["trigger_lag_s"] == pytest.approx(probe.trigger_lag_s)
    # the default stays the double touch; without the lag the journal says nothing of it
    plain = tmp_path / "p.stl"
    run("scan", *grid, "-o", str(plain))
    head = json.loads(plain.with_suffix(".journal.jsonl").read_text().splitlines()[0])
    params = head.get("params", head)
    assert params["cycle"]["double_touch"] is True and "trigger_lag_s" not in params
    # --fast-touch without a measured lag is refused before anything moves
    r = CliRunner().invoke(main_group, ["scan", *grid, "-o", str(tmp_path / "f.stl"),
                                        "--fast-touch"])  # fmt: skip
    assert r.exit_code == 2 and "trigger lag" in r.output and "Traceback" not in r.output
    assert not (tmp_path / "f.journal.jsonl").exists()


def test_both_touch_flags_at_once_are_one_line(tmp_path):
    r = CliRunner().invoke(main_group, [
        "scan", "--corner", "300", "-15", "60", "--rows", "2", "--cols", "2", "--pitch", "5",
        "--single-touch", "--fast-touch", "-o", str(tmp_path / "s.stl"),
    ])  # fmt: skip
    assert r.exit_code == 2 and "exclude each other" in r.output
    assert "Traceback" not in r.output


@pytest.mark.parametrize("bad", ["5", "5,5.5", "5,abc", "0,30", "5,90"])
def test_bad_lag_speeds_are_one_line(bad):
    r = CliRunner().invoke(main_group, ["qualify", *SPHERE, "--no-write", "--lag-speeds", bad])
    assert r.exit_code == 2 and "--lag-speeds" in r.output and "Traceback" not in r.output


def test_the_machine_moves_each_contact_back_by_the_lag_exactly(tmp_path):
    """The same searches on the same simulated arm with and without a lag in the config: the
    contacts differ by ``lag * (speed at the latch - reference)`` along the way, no more."""
    port = "sim://?world=block&errors=ideal"
    base = load_model()
    lagged = replace(base, probe=replace(base.probe, trigger_lag_s=0.001,
                                         lag_reference_speed_mm_s=5.0))  # fmt: skip
    found = []
    for model in (base, lagged):
        with open_arm(port, model) as arm:
            arm.enable()
            arm.home()
            m = ArmMachine(arm, np.array([0.0, 0.0, -1.0]))
            got = []
            for xy, v in (((300.0, -15.0), 30.0), ((305.0, -10.0), 5.0), ((310.0, -12.0), 20.0)):
                m.travel(np.array([*xy, 45.0]), 60.0)
                c = m.probe(np.array([*xy, 30.0]), v)
                _, _, way = m.contact_bracket()
                got.append((c, m.contact_speed_mm_s, way))
            found.append(got)
    for (c0, v0, w0), (c1, v1, w1) in zip(*found, strict=True):
        assert v0 == v1 and np.array_equal(w0, w1)
        assert np.allclose(c0 - c1, 0.001 * (v0 - 5.0) * w0, atol=1e-12)
    assert found[0][0][1] == pytest.approx(30.0, rel=0.02)


def test_a_compensated_fast_touch_lands_where_the_slow_one_does(tmp_path):
    """On the block's flat top with a large trigger delay: the fast single touch without the
    lag lands ``25 mm/s * delay`` too deep, with it (--fast-touch) where the double touch's
    slow one does."""
    port = world(tmp_path, "block")
    cfg = tmp_path / "lag.toml"
    text = (ROOT / "configs" / "ar3.toml").read_text()
    cfg.write_text(text.replace(
        "offset_mm = [0.0, 0.0, 0.0]",
        f"offset_mm = [0.0, 0.0, 0.0]\ntrigger_lag_s = {DELAY_S}\nlag_reference_speed_mm_s = 5.0",
    ))  # fmt: skip
    grid = ["--corner", "300", "-15", "60", "--rows", "4", "--cols", "5", "--pitch", "3",
            "--max-travel", "40", "--port", port]  # fmt: skip
    z = {}
    for key, extra in (
        ("default", ["--config", str(cfg), "--fast-touch"]),
        ("double", ["--config", str(cfg)]),
        ("uncompensated", ["--single-touch", "--touch-speed", "30"]),
    ):
        out = tmp_path / f"{key}.stl"
        run("scan", *grid, *extra, "-o", str(out))
        rows = np.genfromtxt(out.with_suffix(".csv"), delimiter=",", names=True, dtype=None,
                             encoding="utf-8")  # fmt: skip
        assert np.all(rows["status"] == "ok")
        z[key] = float(np.mean(rows["z"]))
    assert z["uncompensated"] - z["double"] < -0.6 * 25 * DELAY_S
    assert abs(z["default"] - z["double"]) < 0.3 * 25 * DELAY_S
