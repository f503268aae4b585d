"""Kinematic calibration as the product runs it: the plan file, the [calibration] table, the
as-built simulated arm and its homing stream, the calibrated machine, and `aracmm calibrate`
on the simulator (the math itself: tests/test_calibration_math.py)."""

from __future__ import annotations

import json
import shutil
import tomllib
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from aracmm import kinematics as K
from aracmm import motion
from aracmm.calibration import identify as ident
from aracmm.calibration import model as CM
from aracmm.calibration.plan import calibrated_volume
from aracmm.calibration.planfile import load_plan, parse_plan
from aracmm.cli import main_group
from aracmm.config import (
    Calibration,
    calibration_toml,
    data_path,
    load_model,
    parse_model,
    write_calibration,
)
from aracmm.errors import AracmmError, ConfigError
from aracmm.link.protocol import bresenham_offsets
from aracmm.machine import (
    calibration_params,
    contact_center,
    drive_directions,
    machine_session,
    previous_step_state,
)
from aracmm.procedures import calibrate as C
from aracmm.procedures import rezero as RZ
from aracmm.sim.physics import PRESETS, TrueArm

ROOT = Path(__file__).resolve().parent.parent
PLAN = ROOT / "examples" / "calibration" / "plan.toml"
MODEL = load_model(data_path("ar3.toml"))
KIN = MODEL.kinematics


def _cal(**kw: object) -> Calibration:
    base = {
        "base_mm": (0.1, -0.2, 0.05),
        "base_deg": (0.01, -0.02, 0.03),
        "joints": tuple((0.01 * i, 0.1, -0.2, 0.02, 0.03 * (i == 1), 0.01) for i in range(6)),
        "tool_mm": (0.05, -0.03, 0.2),
        "date": "2026-12-18T07:00:00",
        "reference_center_mm": (330.0, -20.0, 110.0),
        "reference_diameter_mm": 25.0,
        "heldout_rms_mm": 0.04,
    }
    base.update(kw)
    return Calibration(**base)  # type: ignore[arg-type]


# ------------------------------------------------------------------------------ files


def test_plan_file_parses_and_names_its_doc() -> None:
    plan = load_plan(PLAN)
    assert plan.datum and len(plan.bars) == 4 and plan.artefacts[plan.reference].name == "ref"
    for a, b, length in [(x.a, x.b, x.length_mm) for x in plan.bars]:
        d = np.linalg.norm(plan.centers[a] - plan.centers[b])
        assert abs(d - length) < 1e-5  # the example's balls are where the bar says
    data = tomllib.loads(PLAN.read_text())
    data["posse"] = 3
    with pytest.raises(ConfigError, match=r"posse: unknown key .*examples/calibration/plan"):
        parse_plan(data, "p.toml")
    data = tomllib.loads(PLAN.read_text())
    data["bar"][0]["a"] = "nope"
    with pytest.raises(ConfigError, match=r"bar\[1\]\.a: no \[\[sphere\]\] is named 'nope'"):
        parse_plan(data, "p.toml")


def test_calibration_table_round_trip_and_write(tmp_path: Path) -> None:
    cal = _cal()
    text = data_path("ar3.toml").read_text() + "\n" + calibration_toml(cal)
    assert parse_model(tomllib.loads(text), "x").calibration == cal
    cfg = tmp_path / "arm.toml"
    shutil.copy(data_path("ar3.toml"), cfg)
    backup = write_calibration(cfg, cal)
    again = write_calibration(cfg, _cal(heldout_rms_mm=0.03))  # replaces, never duplicates
    assert backup != again and backup.exists() and again.exists()
    body = cfg.read_text()
    assert body.count("[calibration]") == 1 and "# Annin AR3 with" in body.split("[calibration]")[0]
    assert load_model(cfg).calibration == _cal(heldout_rms_mm=0.03)
    bad = text.replace("dd_mm = [0.1, 0.1", "dd_mm = [99, 0.1")
    with pytest.raises(ConfigError, match=r"calibration\.dd_mm: each value must be finite"):
        parse_model(tomllib.loads(bad), "x")
    # the re-reference poses and their residuals: both, a rotation and a branch each
    rot = K.fk(KIN, KIN.q_rest[None])[0, :3, :3]
    rot9 = tuple(float(f"{x:.9g}") for x in rot.reshape(9))  # what the table keeps
    poses = ((*rot9, 3), (*np.eye(3).reshape(9), 0))
    res10 = tuple(0.01 * i for i in range(10))
    with_ref = _cal(reference_poses=poses, reference_residuals_mm=res10)
    write_calibration(cfg, with_ref)
    assert load_model(cfg).calibration == with_ref
    write_calibration(cfg, _cal())  # and rewritten without them: the table ends where it did
    assert load_model(cfg).calibration == _cal() and cfg.read_text().count("[calibration]") == 1
    ref_text = data_path("ar3.toml").read_text() + "\n" + calibration_toml(with_ref)
    for old, new, what in (
        (", 3]", ", 8]", "a branch 0..7"),
        ("[1, 0, 0, 0, 1, 0, 0, 0, 1,", "[1, 0, 0, 0, 1, 0, 0, 0, 2,", "a rotation"),
        ("reference_residuals_mm = [0,", "reference_residuals_mm = [", "must be 10 numbers"),
        ("reference_residuals_mm", "xreference_residuals_mm", "needs reference_residuals_mm"),
    ):
        assert old in ref_text, old
        with pytest.raises(ConfigError, match=what):
            parse_model(tomllib.loads(ref_text.replace(old, new)), "x")


# ------------------------------------------------------------------------------ the simulator


def test_as_built_arm_has_its_terms_and_realistic_is_unchanged() -> None:
    q = np.radians([[10.0, -40.0, 60.0, 5.0, 30.0, 0.0], [0.0, -90.0, 1.05, 0.0, 0.0, 0.0]])
    real = TrueArm(KIN, PRESETS["realistic"], seed=4)
    built = TrueArm(KIN, PRESETS["as-built"], seed=4)
    # realistic draws the same arm as before the as-built terms existed (same rng order)
    rng = np.random.default_rng(4)
    sd = np.radians(0.03)
    assert np.allclose(real.true_kin.theta_offset, KIN.theta_offset + rng.normal(0, sd, 6))
    assert real.beta2 == 0.0 and not np.any(real.gravity_deflection(q))
    assert abs(built.true_kin.d[2] - KIN.d[2]) > 6.0  # the ~7 mm offset along J3's axis
    assert abs(abs(np.degrees(built.beta2)) - 0.1) < 1e-12
    sag = built.gravity_deflection(q)
    # the torque about J2 of weights in front of it: the arm reaching out sags more than
    # the arm standing up (the rest pose, upper arm vertical, forearm forward a little)
    assert abs(sag[0, 1]) > abs(sag[1, 1]) > 0.0 and sag[0, 0] == 0.0
    # an independent statics check of J2's torque at the reaching pose
    fr = K.fk_frames(built.true_kin, q[:1])[0]
    z, o = fr[1, :3, 2], fr[1, :3, 3]
    elbow, wrist = fr[3, :3, 3], fr[4, :3, 3]
    m1, m2 = PRESETS["as-built"].gravity_masses_kg
    tau = (
        sum(
            float(z @ np.cross(p - o, [0.0, 0.0, -m * 9.81]))
            for p, m in (((elbow + wrist) / 2, m1), (wrist, m2))
        )
        * 1e-3
    )
    assert np.isclose(sag[0, 1], tau / PRESETS["as-built"].stiffness_nm_per_rad[1])


def test_homing_jitter_has_a_stream_of_its_own() -> None:
    e = PRESETS["realistic"]

    def zeros(homing_seed: int | None) -> list[list[int]]:
        arm = TrueArm(KIN, e, seed=1, homing_seed=homing_seed)
        out = []
        for _ in range(3):
            arm.home(np.ones(6))
            out.append(arm.zero.tolist())
        return out

    a, b = zeros(5), zeros(5)
    assert a == b  # repeatable with a homing seed
    assert a[0] != a[1] or a[1] != a[2]  # a new draw at every homing
    assert zeros(6) != a
    fresh = [zeros(None) for _ in range(3)]  # no seed: a fresh stream every time
    assert len({json.dumps(f) for f in fresh}) > 1
    # the arm itself (its kinematic errors) depends on the world's seed only
    assert np.array_equal(TrueArm(KIN, e, 1, 5).true_kin.d, TrueArm(KIN, e, 1, None).true_kin.d)


# ------------------------------------------------------------------------------ the machine


def test_previous_step_state_follows_the_firmware_stepping() -> None:
    q0 = np.radians([10.0, -60.0, 100.0, 5.0, 40.0, 3.0])
    t = K.fk(KIN, q0[None])[0].copy()
    t[:3, 3] += [0.0, 5.0, -20.0]
    plan = motion.plan_line(MODEL, q0, t, speed_mm_s=5.0, probe=True)
    start = np.asarray(plan.start_steps, dtype=np.int64).copy()
    checked = 0
    for d in np.asarray(plan.steps, dtype=np.int64):
        n = int(np.abs(d).max())
        for i in range(1, n + 1):
            state = start + bresenham_offsets(d, [i])[0]
            assert np.array_equal(
                previous_step_state(plan, state), start + bresenham_offsets(d, [i - 1])[0]
            )
            checked += 1
        start = start + d
    assert checked > 100
    assert previous_step_state(plan, start + 1000) is None  # not on the plan


def test_drive_directions_follow_the_segments() -> None:
    """Which way each joint was driven last, up to a step state of a plan: the sign of the
    last segment that stepped it, in the latched segment only once it has stepped there."""
    plan = motion.SegmentPlan(
        start_steps=np.zeros(6, dtype=np.int64),
        steps=np.array([[5, -3, 0, 0, 2, 0], [4, 0, 0, 1, -2, 0]], dtype=np.int64),
        duration_us=np.array([10_000, 10_000], dtype=np.int64),
        flags=np.zeros(2, dtype=np.int64),
    )
    before = np.array([-1.0, 1.0, -1.0, 0.0, 1.0, 1.0])
    assert drive_directions(plan, before).tolist() == [1, -1, -1, 1, -1, 1]
    # one tick into the second segment: J1 and J5 have stepped there, J4 not yet (its one
    # step comes at the second tick of four)
    mid = np.array([5, -3, 0, 0, 2, 0]) + bresenham_offsets(plan.steps[1], [1])[0]
    assert mid.tolist() == [6, -3, 0, 0, 1, 0]
    assert drive_directions(plan, before, mid).tolist() == [1, -1, -1, 0, -1, 1]
    # a state the plan does not explain: every joint it moves is unknown
    assert drive_directions(plan, before, [99, 0, 0, 0, 0, 0]).tolist() == [0, 0, -1, 0, 0, 1]


def test_the_machine_knows_which_way_each_joint_was_driven() -> None:
    """On the simulator with backlash, the host's directions after every move and at every
    contact agree with the simulated arm's own (which decide where its joints really are)."""
    with machine_session("sim://?world=table&errors=realistic&seed=1&homing_seed=1", MODEL) as m:
        true_arm = m.arm.transport.serial_port.board.true_arm  # the truth: tests only
        assert np.array_equal(m.dirs, true_arm.direction)  # after homing: the back-offs
        checked = 0
        for k, (x, y) in enumerate([(300, 20), (260, -60), (330, 90), (280, 0)]):
            m.travel(np.array([x, y, 60.0]), 60.0)
            assert np.array_equal(m.dirs, true_arm.direction)
            m.move(np.array([x + 15.0 * (-1) ** k, y - 10.0, 40.0]), 30.0)
            assert np.array_equal(m.dirs, true_arm.direction)
            here = m.position()
            m.probe(here - [0.0, 0.0, 60.0], 10.0)
            d = m.contact_directions()
            assert np.all(np.isin(d, (-1.0, 1.0)))
            assert np.array_equal(m.dirs, true_arm.direction)
            checked += int(np.sum(d != d[0]) > 0)
            m.move(m.position() + [0.0, 0.0, 5.0], 30.0)
            assert np.array_equal(m.dirs, true_arm.direction)
        assert checked >= 1  # the touches did drive joints both ways


def test_a_calibrated_model_is_used_for_contacts_and_moves(tmp_path: Path) -> None:
    cfg = tmp_path / "arm.toml"
    shutil.copy(data_path("ar3.toml"), cfg)
    write_calibration(cfg, _cal())
    model = load_model(cfg)
    params = calibration_params(model)
    assert calibration_params(MODEL) is None
    steps = K.angles_to_steps(KIN, np.radians([[5.0, -50.0, 80.0, 3.0, 40.0, 10.0]]))[0]
    q = K.steps_to_angles(KIN, steps[None])
    assert np.allclose(contact_center(model, steps), CM.ball(KIN, params, q)[0], atol=1e-12)
    assert np.linalg.norm(contact_center(model, steps) - contact_center(MODEL, steps)) > 0.1

    # the ball goes where it is asked to on the calibrated arm: moves are planned on the
    # nominal model to targets moved by the correction
    def rounding_bound(q: np.ndarray) -> float:
        """How far whole steps can put the ball from any point: half a step of every joint."""
        jac = K.jacobian(KIN, q[None])[0, :3, :]
        return float(0.5 * np.sum(np.linalg.norm(jac, axis=0) / KIN.steps_per_rad))

    with machine_session("sim://?world=table", model) as m:
        target = np.array([300.0, 20.0, 80.0])
        m.travel(target, 60.0)
        assert np.linalg.norm(m.position() - target) < rounding_bound(m.joints())
        m.move(target + [10.0, -5.0, 3.0], 30.0)
        err = np.linalg.norm(m.position() - target - [10.0, -5.0, 3.0])
        assert err < rounding_bound(m.joints())
        # position() is the calibrated ball: the nominal one is elsewhere
        nominal = K.fk(KIN, m.joints()[None])[0, :3, 3]
        assert np.linalg.norm(nominal - m.position()) > 0.1


def test_identification_refits_without_outliers() -> None:
    """A touch far off (a misfire) is left out and the refit still works."""
    rng = np.random.default_rng(3)
    plan = load_plan(PLAN)
    s = C.CalibrateSettings(MODEL, plan, 2.0)
    planned = C.plan_calibration(s)
    true = CM.CalibrationParams.nominal().replace(**{"J2.dtheta": 2e-4, "J3.da": 0.1})
    qs = []
    for p in planned.poses:
        a = plan.artefacts[p.artefact]
        c = np.asarray(a.center_mm)
        rr = a.diameter_mm / 2 + 2.0
        t = np.broadcast_to(np.eye(4), (5, 4, 4)).copy()
        t[:, :3, :3] = p.rotation
        t[:, :3, 3] = c + rr * p.normals
        res = CM.ik(KIN, true, t, branch=p.branch)
        qs.append(res.joints)
    q = np.array(qs)
    first = next(i for i, p in enumerate(planned.poses) if p.kind == "id")
    q[first, 2, 1] += np.radians(0.05)  # one identification touch 0.3 mm off
    q += rng.normal(0, 1e-6, q.shape)
    run = C.identify_calibration(s, planned, q, 0.0)
    assert run.identification.outliers.size >= 1
    assert run.after.rms_mm < 0.01 and run.identification.rms_mm < 0.01


# ------------------------------------------------------------------------------ end to end


def test_calibration_on_the_simulator_makes_the_arm_closer_to_the_truth(tmp_path: Path) -> None:
    """Geometric errors only (plus the probe's noise): at 200 configurations it never saw, in
    the calibrated volume, the calibrated model puts the ball within issue 14's 0.03 mm RMS and
    0.08 mm max of the simulator's true arm (vernier touches weighted by their brackets), in
    under 30 minutes of arm time. The whole probe is modelled: on this arm a travel between
    two poses brought the probe's body into an artefact until the hops were checked for the
    whole probe."""
    text = (
        data_path("sim", "calibration.toml")
        .read_text()
        .replace('errors = "ideal"', 'errors = "realistic"')
    )
    world = tmp_path / "geo.toml"
    world.write_text(
        text + "\n[error_overrides]\nbacklash_deg = [0, 0, 0, 0, 0, 0]\n"
        "stiffness_nm_per_rad = [inf, inf, inf, inf, inf, inf]\ntrigger_force_n = 0\n"
        "pretravel_axial_mm = 0\npretravel_lateral_mm = 0\nlobing_mm = 0\n"
        "trigger_delay_s = 0\nhoming_jitter_steps = 0\n"
    )
    plan = load_plan(PLAN)
    s = C.CalibrateSettings(MODEL, plan, MODEL.probe.effective_tip_radius_mm)
    planned = C.plan_calibration(s)
    with machine_session(f"sim://?world={world}&seed=2&homing_seed=1", MODEL) as m:
        run = C.run_calibration(m, s, planned)
        assert not np.any(m.arm.transport.serial_port.board.true_arm.lost)  # no steps lost
        true_arm = m.arm.transport.serial_port.board.true_arm  # the truth: tests only
    assert run.after.rms_mm < 0.6 * run.before.rms_mm
    # measuring configurations in the calibrated volume (outside it the model extrapolates)
    q = ident.random_configurations(KIN, 80000, 11)
    t = K.fk(KIN, q)
    keep = (-t[:, 2, 2] > np.cos(np.radians(35))) & (t[:, 2, 3] > 10)
    keep &= calibrated_volume(plan.centers).contains(t[:, :3, 3])
    assert keep.sum() >= 200
    steps = K.angles_to_steps(KIN, q[keep][:200])
    qs = K.steps_to_angles(KIN, steps)
    truth = true_arm.tool_poses(true_arm.joint_angles(steps))[:, :3, 3]
    e_cal = np.linalg.norm(CM.ball(KIN, run.identification.params, qs) - truth, axis=1)
    e_nom = np.linalg.norm(K.fk(KIN, qs)[:, :3, 3] - truth, axis=1)
    rms_cal, rms_nom = np.sqrt(np.mean(e_cal**2)), np.sqrt(np.mean(e_nom**2))
    assert rms_cal < 0.1 * rms_nom, (rms_cal, rms_nom)
    assert rms_cal <= 0.03 and e_cal.max() <= 0.08, (rms_cal, e_cal.max())
    assert run.identification.outliers.size <= 3  # the wide brackets are not outliers
    assert run.floor_mm < 0.005  # beyond the brackets, about the probe's 0.002 mm
    assert run.arm_time_s < 30 * 60


def test_calibrate_command(tmp_path: Path) -> None:
    cfg = tmp_path / "arm.toml"
    shutil.copy(data_path("ar3.toml"), cfg)
    runner = CliRunner()
    r = runner.invoke(
        main_group, ["calibrate", "--plan", str(PLAN), "--dry-run", "--config", str(cfg)]
    )
    assert r.exit_code == 0, r.output
    assert "48 poses + 12 held out" in r.output and "min of arm time" in r.output
    bad = tmp_path / "bad.toml"
    bad.write_text(PLAN.read_text().replace("poses = 48", "poses = 3"))
    r = runner.invoke(main_group, ["calibrate", "--plan", str(bad), "--config", str(cfg)])
    assert r.exit_code == 2 and "poses: must be between 12 and 1000" in r.output
    bad.write_text(PLAN.read_text().replace("poses = 48", "poses = 20"))
    r = runner.invoke(main_group, ["calibrate", "--plan", str(bad), "--config", str(cfg)])
    assert r.exit_code == 2 and "each sphere needs at least 3, ask for 27" in r.output
    r = runner.invoke(main_group, ["calibrate", "--rezero", "--config", str(cfg)])
    assert r.exit_code == 2 and "no calibration with a reference sphere" in r.output
    before = cfg.read_text()
    port = "sim://?world=calibration&errors=realistic&seed=3&homing_seed=1"
    journal = tmp_path / "cal.journal.jsonl"
    args = ["calibrate", "--plan", str(PLAN), "--port", port, "--config", str(cfg),
            "--journal", str(journal), "--json"]  # fmt: skip
    r = runner.invoke(main_group, args)
    assert r.exit_code == 0, r.output
    d = json.loads(r.output)
    assert d["written"] is None and cfg.read_text() == before  # nothing without --write
    assert d["heldout_calibrated"]["rms_mm"] < d["heldout_nominal"]["rms_mm"]
    # the journal holds every pose: --write from it measures nothing again
    r = runner.invoke(main_group, [*args, "--write"])
    assert r.exit_code == 0, r.output
    assert json.loads(r.output)["arm_time_s"] == d["arm_time_s"]
    model = load_model(cfg)
    assert model.calibration is not None and model.calibration.reference_center_mm is not None
    # re-zero after a homing of its own
    r = runner.invoke(
        main_group,
        ["calibrate", "--rezero", "--config", str(cfg), "--json", "--port",
         "sim://?world=calibration&errors=realistic&seed=3&homing_seed=2"],
    )  # fmt: skip
    assert r.exit_code == 0, r.output
    z = json.loads(r.output)
    assert z["rms_mm"] <= z["rms_before_mm"] and z["joints"] == [1, 2, 3, 4, 5]
    # the calibration measured the poses a re-reference repeats: the same rotations, branches
    cal = load_model(cfg).calibration
    assert cal is not None and cal.reference_poses is not None
    assert cal.reference_residuals_mm is not None
    assert len(cal.reference_residuals_mm) == C.TOUCHES_PER_POSE * len(cal.reference_poses)
    rz = RZ.plan_rezero(RZ.rezero_settings(load_model(cfg), 2.0))
    assert [p.branch for p in rz.poses] == [int(row[9]) for row in cal.reference_poses]
    # aracmm home --rezero: homes, re-references on the same connection, writes the config
    r = runner.invoke(
        main_group,
        ["home", "--rezero", "--config", str(cfg), "--json", "--port",
         "sim://?world=calibration&errors=realistic&seed=3&homing_seed=4"],
    )  # fmt: skip
    assert r.exit_code == 0, r.output
    h = json.loads(r.output)["rezero"]
    assert h["rms_mm"] < h["rms_before_mm"] and Path(h["backup"]).exists()
    after = load_model(cfg).calibration
    assert after is not None and after.joints != cal.joints
    assert after.reference_poses == cal.reference_poses  # only the zeros change
    plain = tmp_path / "plain.toml"
    shutil.copy(data_path("ar3.toml"), plain)
    r = runner.invoke(main_group, ["home", "--rezero", "--config", str(plain)])
    assert r.exit_code == 2 and "no calibration with a reference sphere" in r.output


def test_find_measures_a_sphere_that_is_not_where_the_plan_says(tmp_path: Path) -> None:
    """The reference sphere 4 mm from where the plan says: refused without --find (the
    searches reach 3 mm past the nominal surface), found and measured with it."""
    text = PLAN.read_text().replace(
        "center_mm = [330.000000, -20.000000, 110.000000]",
        "center_mm = [334.000000, -20.000000, 110.000000]",
    )
    text = text.replace("datum = true", "datum = false")  # these positions are not the frame
    plan = tmp_path / "plan.toml"
    plan.write_text(text.replace("poses = 48", "poses = 27").replace("heldout = 12", "heldout = 4"))
    cfg = tmp_path / "arm.toml"
    shutil.copy(data_path("ar3.toml"), cfg)
    args = ["calibrate", "--plan", str(plan), "--config", str(cfg), "--json", "--port",
            "sim://?world=calibration"]  # fmt: skip
    r = CliRunner().invoke(main_group, [*args, "--journal", str(tmp_path / "a.jsonl")])
    assert r.exit_code == 2 and "is not where the plan says" in r.output and "--find" in r.output
    r = CliRunner().invoke(main_group, [*args, "--find", "--journal", str(tmp_path / "b.jsonl")])
    assert r.exit_code == 0, r.output
    centre = json.loads(r.output)["identification"]["centres_mm"][0]
    # the real one, not the plan's 4 mm off (without the datum the frame is the nominal base
    # held fixed, so the centre carries the fit's gauge uncertainty: tenths of a millimetre)
    assert np.linalg.norm(np.array(centre) - [330.0, -20.0, 110.0]) < 0.5


def test_an_as_built_arm_calibrates_with_find(tmp_path: Path) -> None:
    """A hand-assembled arm (as-built preset) is millimetres off its nominal model: with --find
    every sphere is found first, the poses are aimed by a coarse model refitted as the
    measurement goes (a touch that still misses is searched again from farther out), and the
    calibrated model explains the held-out touches to a few hundredths of a millimetre."""
    cfg = tmp_path / "arm.toml"
    shutil.copy(data_path("ar3.toml"), cfg)
    port = "sim://?world=calibration&errors=as-built&seed=2&homing_seed=2"
    args = ["calibrate", "--plan", str(PLAN), "--config", str(cfg), "--json", "--port", port,
            "--journal", str(tmp_path / "j.jsonl")]  # fmt: skip
    r = CliRunner().invoke(main_group, args)
    assert r.exit_code == 2 and "add --find" in r.output  # the nominal model misses
    r = CliRunner().invoke(main_group, [*args[:-1], str(tmp_path / "k.jsonl"), "--find"])
    assert r.exit_code == 0, r.output
    d = json.loads(r.output)
    assert d["heldout_nominal"]["rms_mm"] > 0.5
    assert d["heldout_calibrated"]["rms_mm"] < 0.08
    assert d["arm_time_s"] < 30 * 60


def test_qualify_refuses_to_write_a_calibrated_config(tmp_path: Path) -> None:
    """The calibration identified the ball with the arm: a qualification written into [probe]
    would be overridden by it, so it is refused before anything moves (and the file kept)."""
    cfg = tmp_path / "arm.toml"
    shutil.copy(data_path("ar3.toml"), cfg)
    write_calibration(cfg, _cal(probe_diameter_mm=3.7))
    before, files = cfg.read_bytes(), sorted(tmp_path.iterdir())
    args = ["qualify", "--center", "300", "0", "60", "--diameter", "25", "--config", str(cfg),
            "--port", "sim://?world=sphere"]  # fmt: skip
    r = CliRunner().invoke(main_group, args)
    assert r.exit_code == 2, r.output
    assert "calibrated" in r.output and "--no-write" in r.output
    assert len(r.output.strip().splitlines()) == 1
    assert cfg.read_bytes() == before
    assert sorted(tmp_path.iterdir()) == files  # no backup either


def test_the_journal_keeps_the_drive_directions(tmp_path: Path) -> None:
    """A resumed calibration gets back the directions each touch was made with; a journal
    written before they were kept reads as unknown (0); damaged ones are refused."""
    path = tmp_path / "cal.journal.jsonl"
    rng = np.random.default_rng(5)
    q = rng.uniform(-1.0, 1.0, (5, 6))
    d = rng.choice([-1.0, 0.0, 1.0], (5, 6))
    j = C.CalibrationJournal(path, "digest")
    j.add(0, q, 12.5, d)
    back = C.CalibrationJournal(path, "digest").records[0]
    assert np.array_equal(back["dirs"], d) and np.allclose(back["q"], q, atol=1e-12)
    lines = path.read_text().splitlines()
    old = json.loads(lines[1])
    del old["dirs"]
    path.write_text("\n".join([lines[0], json.dumps({**old, "pose": 1})]) + "\n")
    assert not C.CalibrationJournal(path, "digest").records[1]["dirs"].any()
    bad = {**old, "pose": 2, "dirs": [[2, 0, 0, 0, 0, 0]] * 5}
    path.write_text("\n".join([lines[0], json.dumps(bad), lines[1]]) + "\n")
    with pytest.raises(AracmmError, match="directions"):
        C.CalibrationJournal(path, "digest")


def test_the_journal_keeps_the_touches_brackets(tmp_path: Path) -> None:
    """A resumed calibration gets back each contact's bracket (mm; a bracket not known, NaN,
    round trips as null); a journal written before they were kept reads as not known (NaN),
    and a negative one is refused."""
    path = tmp_path / "cal.journal.jsonl"
    rng = np.random.default_rng(6)
    q = rng.uniform(-1.0, 1.0, (5, 6))
    b = np.array([0.012, 0.15, np.nan, 0.0, 0.2])
    j = C.CalibrationJournal(path, "digest")
    j.add(0, q, 3.0, np.ones((5, 6)), b)
    back = C.CalibrationJournal(path, "digest").records[0]["bracket_mm"]
    assert np.array_equal(np.isnan(back), np.isnan(b))
    assert np.allclose(back[~np.isnan(b)], b[~np.isnan(b)], atol=1e-6)
    lines = path.read_text().splitlines()
    old = json.loads(lines[1])
    del old["bracket_mm"]
    path.write_text("\n".join([lines[0], json.dumps({**old, "pose": 1})]) + "\n")
    assert np.isnan(C.CalibrationJournal(path, "digest").records[1]["bracket_mm"]).all()
    bad = {**old, "pose": 2, "bracket_mm": [0.1, -0.1, 0.1, 0.1, 0.1]}
    path.write_text("\n".join([lines[0], json.dumps(bad), lines[1]]) + "\n")
    with pytest.raises(AracmmError, match="brackets"):
        C.CalibrationJournal(path, "digest")
