"""``aracmm asme-test point`` (single-point articulation) and the tool-offset qualification."""

from __future__ import annotations

import json
import shutil
import tomllib
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner
from quantization import centre_error_bound, touch_bound

from aracmm import kinematics as K
from aracmm import transforms as tf
from aracmm.cli import main_group
from aracmm.config import load_model

ROOT = Path(__file__).resolve().parent.parent
KIN = load_model().kinematics
POINTS = tomllib.loads((ROOT / "configs/sim/points.toml").read_text())["sphere"]
FACETING = 0.006  # 10 mm icosphere, subdivision 4: 0.0057 mm (tests/test_world.py)


def run(*args: str) -> dict:
    r = CliRunner().invoke(main_group, [*args, "--json"])
    assert r.exit_code == 0, r.stderr
    return json.loads(r.stdout)


@pytest.mark.parametrize("sphere", POINTS, ids=[s["name"] for s in POINTS])
def test_ideal_world_centres_within_their_quantization_bound(sphere):
    """Every configuration's centre lies within the bound its touches' step quantization gives
    (tests/quantization.py), so L_Dia, 2 sigma and the largest deviation are all explained."""
    c = np.array(sphere["center_mm"])
    d = run("asme-test", "point", "--center", *map(str, c), "--diameter", "10",
            "--port", "sim://?world=points")  # fmt: skip
    assert "by agreement" in d["method"] and d["points_per_centre"] == 5
    assert d["n_configurations"] == 8  # every shipped sphere is reachable in 8 ways
    assert len({row["configuration"] for row in d["configurations"]}) == 8
    assert abs(d["distance_from_base_mm"] - np.hypot(c[0], c[1])) < 1e-9
    j6 = [row["joints_deg"][5] for row in d["configurations"]]
    assert max(j6) - min(j6) > 150  # the wrist really turns between configurations
    worst = 0.0
    for row in d["configurations"]:
        rot = np.array(row["rotation"])
        near = np.radians(row["joints_deg"])
        for t in np.array(row["touches"]):  # each touch: within half a step event
            n = (t - c) / np.linalg.norm(t - c)
            radial = np.linalg.norm(t - c) - (5.0 + 2.0)
            b = touch_bound(KIN, rot, t, n, near)
            assert -b / 2 - FACETING - 1e-3 <= radial <= b / 2 + 1e-3, (row["configuration"], b)
        beta = centre_error_bound(KIN, rot, row["touches"], c, FACETING, near)
        err = np.abs(np.array(row["centre"]) - c)
        assert np.all(err <= beta + 1e-3), (row["configuration"], err, beta)
        worst = max(worst, float(np.linalg.norm(beta)))
    assert d["max_deviation"] <= 2 * worst + 1e-3
    assert d["l_dia"] <= 2 * worst + 1e-3
    assert 0 < d["l_dia"] <= 2 * d["max_deviation"] + 1e-12


def test_point_test_bad_input_before_motion():
    for args, needle in [
        (["--center", "300", "0", "160", "--diameter", "-1"], "--diameter"),
        (["--center", "900", "0", "60", "--diameter", "10"], "probed from 0 configuration"),
        (["--center", "300", "0", "160", "--diameter", "10", "--configs", "1"], "--configs"),
        (["--center", "300", "0", "160", "--diameter", "10", "--touch-speed", "0"], "touch"),
    ]:
        r = CliRunner().invoke(
            main_group, ["asme-test", "point", *args, "--port", "sim://?world=points"]
        )
        assert r.exit_code == 2 and needle in r.stderr and "Traceback" not in r.stderr, r.stderr


def test_tool_offset_qualification_shrinks_the_spin_scatter(tmp_path):
    """Realistic arm (its last links' DH errors put the ball off the J6 axis): the centre found
    with the probe spun to J6 0, -90, +90 scatters; after `aracmm qualify` (spins -120, 0, 120:
    other angles than the test's) it scatters less than half as much."""
    cfg = tmp_path / "arm.toml"
    shutil.copy(ROOT / "configs" / "ar3.toml", cfg)
    port = "sim://?world=sphere&errors=realistic&seed=3&homing_seed=3"
    args = ["asme-test", "point", "--center", "300", "0", "60", "--diameter", "25",
            "--configs", "3", "--config", str(cfg), "--port", port]  # fmt: skip
    before = run(*args)
    assert [r["configuration"] for r in before["configurations"]] == [
        "down", "down, J6 -90", "down, J6 +90"
    ]  # fmt: skip
    q = run("qualify", "--center", "300", "0", "60", "--diameter", "25", "--config", str(cfg),
            "--port", port)  # fmt: skip
    assert q["tool_axes_qualified"] == ["x", "y"]  # along the probe axis it cannot be seen
    assert q["qualified_tool_mm"][2] == pytest.approx(-80.0, abs=1e-9)
    assert 0.01 < np.hypot(*q["tool_correction_mm"][:2]) < 1.0
    probe = load_model(cfg).probe
    assert np.allclose(probe.qualified_tool_mm, q["qualified_tool_mm"], atol=1e-6)
    assert np.allclose(probe.flange_T_tool(physical=True)[:3, 3], [0, 0, -80])  # as built
    after = run(*args)
    assert after["l_dia"] < 0.5 * before["l_dia"], (before["l_dia"], after["l_dia"])


def test_qualify_refuses_bad_spins():
    for spins in ["0", "a,b", "0,nan"]:
        r = CliRunner().invoke(
            main_group,
            ["qualify", "--center", "300", "0", "60", "--diameter", "25", "--spins", spins,
             "--no-write"],
        )  # fmt: skip
        assert r.exit_code == 2 and "--spins" in r.stderr and "Traceback" not in r.stderr


def test_joint_fallback_for_travel_stays_near_the_line():
    """The documented bound behind machine.SHORT_TRAVEL_MM: 30 mm moves with the probe
    pointing down, made as joint moves, stay within 0.75 mm of the straight line."""
    rng = np.random.default_rng(0)
    worst, tried = 0.0, 0
    for _ in range(300):
        a = np.array([rng.uniform(220, 450), rng.uniform(-200, 200), rng.uniform(10, 120)])
        d = rng.normal(size=3)
        d /= np.linalg.norm(d)
        b = a + 30 * d
        ra = K.ik(KIN, tf.approach_poses(a[None], (0, 0, -1)))
        rb = K.ik(KIN, tf.approach_poses(b[None], (0, 0, -1)), near=ra.joints[0])
        if not (ra.ok[0] and rb.ok[0]):
            continue
        tried += 1
        s = np.linspace(0, 1, 60)[:, None]
        p = K.fk(KIN, ra.joints[0] + s * (rb.joints[0] - ra.joints[0]))[:, :3, 3]
        worst = max(worst, float(np.linalg.norm(np.cross(p - a, d), axis=1).max()))
    assert tried > 200
    assert 0.1 < worst <= 0.75


class _StillArm:
    """Just enough of link.arm.Arm for ArmMachine's planning: a model and step counters."""

    def __init__(self, model, q):
        self.model = model
        self._steps = K.angles_to_steps(model.kinematics, np.asarray(q)[None])[0]

    def position(self):
        return self._steps


@pytest.mark.parametrize("speed", [5.0, 30.0])
def test_a_touch_made_as_a_joint_move_never_exceeds_its_speed(speed):
    """Next to the wrist singularity a short touch may be made as a joint move; the tip's peak
    speed along it (from the plan's own segments) must stay within the touch speed, or the arm
    cannot stop within the probe's overtravel."""
    from aracmm.machine import ArmMachine

    model = load_model()
    rng = np.random.default_rng(1)
    worst = 0.0
    for _ in range(20):
        a = np.array([rng.uniform(220, 450), rng.uniform(-200, 200), rng.uniform(10, 120)])
        ra = K.ik(KIN, tf.approach_poses(a[None], (0, 0, -1)))
        if not ra.ok[0]:
            continue
        m = ArmMachine(_StillArm(model, ra.joints[0]))
        d = rng.normal(size=3)
        target = m.position() + 8.0 * d / np.linalg.norm(d)
        plan = m._joint_plan(target, speed, probe=True)
        steps = plan.start_steps + np.cumsum(plan.steps, axis=0)
        q = K.steps_to_angles(KIN, np.vstack([plan.start_steps, steps]))
        p = K.fk(KIN, q)[:, :3, 3]
        # over windows of 8 segments: single segments carry the steps' quantization (one step
        # is about 0.1 mm at the tip, a 10 ms segment at 5 mm/s only 0.05 mm)
        k = min(8, len(plan.duration_us))
        t = np.concatenate([[0.0], np.cumsum(plan.duration_us * 1e-6)])
        v = np.linalg.norm(p[k:] - p[:-k], axis=1) / (t[k:] - t[:-k])
        worst = max(worst, float(v.max()) / speed)
    assert 0.5 < worst <= 1.05


class _ProbingArm(_StillArm):
    """A still arm whose probe moves go to their plan's end; contact below z = ``surface``."""

    def __init__(self, model, q, surface):
        super().__init__(model, q)
        self.surface = surface
        self.clears = 0

    def probe(self, plan):
        from types import SimpleNamespace

        from aracmm.link.errors import ProbeNoContactError

        end = plan.start_steps + plan.steps.sum(axis=0)
        p = K.fk(self.model.kinematics, K.steps_to_angles(self.model.kinematics, end[None]))[0]
        self._steps = end
        if p[2, 3] > self.surface:
            raise ProbeNoContactError(0, "probing")
        return SimpleNamespace(steps=end)

    def clear(self):
        self.clears += 1


def test_a_refused_search_is_searched_in_halves(monkeypatch):
    """Where the planner refuses a long search line at the wrist singularity, the machine
    searches it in halves (stopping in between) down to joint moves, and still finds the
    surface; a plain refusal of another kind is passed on."""
    from aracmm import motion
    from aracmm.machine import ArmMachine

    model = load_model()
    start = np.array([300.0, 0.0, 40.0])
    q = K.ik(KIN, tf.approach_poses(start[None], (0, 0, -1))).joints[0]
    arm = _ProbingArm(model, q, surface=3.0)
    m = ArmMachine(arm)
    real = motion.plan_line

    def refusing(model_, q0, pose, **kw):
        here = K.fk(KIN, np.asarray(q0)[None])[0, :3, 3]
        if np.linalg.norm(pose[:3, 3] - here) > 12.0:
            raise motion.MoveRefusedError("too close to the wrist singularity", kind="singularity")
        return real(model_, q0, pose, **kw)

    monkeypatch.setattr(motion, "plan_line", refusing)
    hit = m.probe(np.array([300.0, 0.0, 0.0]), 5.0)
    assert m.split_searches >= 2 and arm.clears >= 1
    assert hit[2] <= 3.0 and abs(hit[0] - 300.0) < 0.2 and abs(hit[1]) < 0.2

    def other(model_, q0, pose, **kw):
        raise motion.MoveRefusedError("outside the joint limits", kind="limit")

    monkeypatch.setattr(motion, "plan_line", other)
    with pytest.raises(motion.MoveRefusedError, match="joint limits"):
        m.probe(np.array([300.0, 0.0, 0.0]), 5.0)


def test_moves_are_planned_with_the_probe_as_built(tmp_path):
    from aracmm.config import write_probe_qualification
    from aracmm.machine import ArmMachine, planning_model

    cfg = tmp_path / "arm.toml"
    shutil.copy(ROOT / "configs" / "ar3.toml", cfg)
    write_probe_qualification(cfg, 3.8, tool_mm=[0.2, -0.1, -80.05])
    model = load_model(cfg)
    assert np.allclose(model.kinematics.flange_T_tool[:3, 3], [0.2, -0.1, -80.05])
    plan = planning_model(model)
    assert np.allclose(plan.kinematics.flange_T_tool[:3, 3], [0.0, 0.0, -80.0])
    assert plan.probe.effective_tip_diameter_mm == 3.8  # only the tool position is dropped
    m = ArmMachine(_StillArm(model, KIN.q_rest))
    assert m.model is not model and m.arm.model is model
    plain = load_model()
    assert planning_model(plain) is plain  # nothing qualified: the model itself


def test_find_locates_a_sphere_that_is_not_where_it_was_said():
    """4 mm off in x: the 3 mm searches miss, and the error says what to do; --find locates
    it first, and the centres then meet the same quantization bound as from the right place."""
    true = np.array([300.0, 0.0, 160.0])  # configs/sim/points.toml "mid"
    told = ["--center", "304", "-1", "161", "--diameter", "10", "--configs", "3"]
    port = ["--port", "sim://?world=points"]
    r = CliRunner().invoke(main_group, ["asme-test", "point", *told, *port])
    assert r.exit_code == 2 and "add --find" in r.stderr and "Traceback" not in r.stderr
    # 9 mm off, past the find's 5 mm for a 10 mm sphere: --find says it searched, not "add"
    far = ["--center", "309", "0", "160", "--diameter", "10", "--configs", "3", "--find"]
    r = CliRunner().invoke(main_group, ["asme-test", "point", *far, *port])
    assert r.exit_code == 2 and "Traceback" not in r.stderr, r.stderr
    assert "even searching 5 mm past" in r.stderr and "add --find" not in r.stderr, r.stderr
    d = run("asme-test", "point", *told, "--find", *port)
    for row in d["configurations"]:
        beta = centre_error_bound(KIN, np.array(row["rotation"]), row["touches"], true,
                                  FACETING, np.radians(row["joints_deg"]))  # fmt: skip
        assert np.all(np.abs(np.array(row["centre"]) - true) <= beta + 1e-3)
    # the sphere test and its bound (tests/test_asme_sphere.py) from 5 mm off, with --find
    s = run("asme-test", "sphere", "--center", "304", "-3", "62", "--diameter", "25", "--find",
            "--port", "sim://?world=sphere")  # fmt: skip
    c = np.array([300.0, 0.0, 60.0])
    bounds = []
    for p in s["points"]:
        t = np.array(p["centre"])
        n = (t - c) / np.linalg.norm(t - c)
        bounds.append(touch_bound(KIN, tf.approach_poses(t[None], (0, 0, -1))[0, :3, :3], t, n))
        b = bounds[-1]
        assert -b / 2 - 0.015 - 1e-3 <= np.linalg.norm(t - c) - 14.5 <= b / 2 + 1e-3
    assert -max(bounds) - 0.03 <= s["p_size"] <= max(bounds) + 1e-3


def test_find_range_and_route():
    from aracmm.metrology import find_range, sphere_pattern, sphere_route

    assert find_range(10) == 5.0 and find_range(4) == 3.0 and find_range(25) == 8.0
    c = np.array([300.0, 0.0, 160.0])
    plain = sphere_route(sphere_pattern(c, 10, 2, "5"), c, 10, 2)
    found = sphere_route(sphere_pattern(c, 10, 2, "5"), c, 10, 2, find=True)
    assert len(found) > len(plain)
    assert all(np.min(np.linalg.norm(found - p, axis=1)) < 1e-12 for p in plain)
    # (the last row of both is the travel point high over the sphere)
    far = np.linalg.norm(found[:-1] - c, axis=1).max()
    assert far > np.linalg.norm(plain[:-1] - c, axis=1).max() + 4.0


def test_contact_center_is_what_the_link_computes(tmp_path):
    """machine.contact_center: the latched steps with the measurement model (the qualified
    tool: the flange pose applied to the qualified ball position, computed here on its own);
    check_reachable explains the first miss."""
    from aracmm.config import write_probe_qualification
    from aracmm.machine import RouteUnreachableError, check_reachable, contact_center

    cfg = tmp_path / "arm.toml"
    shutil.copy(ROOT / "configs" / "ar3.toml", cfg)
    write_probe_qualification(cfg, 3.8, tool_mm=[0.2, -0.1, -80.05])
    model = load_model(cfg)
    rng = np.random.default_rng(2)
    for _ in range(5):
        q = KIN.q_rest + rng.uniform(-0.5, 0.5, 6)
        steps = K.angles_to_steps(model.kinematics, q[None])[0]
        flange = K.fk(KIN, K.steps_to_angles(KIN, steps[None]), tool=False)[0]
        ball = flange[:3, :3] @ np.array([0.2, -0.1, -80.05]) + flange[:3, 3]
        assert np.allclose(contact_center(model, steps), ball, atol=1e-9)
    good = np.array([[300.0, 0.0, 60.0]])
    check_reachable(model, good, "a point")
    with pytest.raises(RouteUnreachableError, match=r"^two points cannot be probed: X 900 "):
        check_reachable(model, np.vstack([good, [[900.0, 0.0, 60.0]]]), "two points")


class _MovingArm(_StillArm):
    """A still arm whose moves go to their plan's end."""

    def run(self, plan):
        self._steps = plan.start_steps + plan.steps.sum(axis=0)
        return self._steps


def test_a_refused_move_is_made_in_halves(monkeypatch):
    """A long line the planner refuses at the wrist singularity is made in halves (down to
    joint moves once short) and ends where it was asked to; a refusal of another kind is
    passed on, and so is a short one."""
    from aracmm import motion
    from aracmm.machine import ArmMachine

    model = load_model()
    start = np.array([300.0, 0.0, 120.0])
    q = K.ik(KIN, tf.approach_poses(start[None], (0, 0, -1))).joints[0]
    m = ArmMachine(_MovingArm(model, q))
    real = motion.plan_line

    def refusing(model_, q0, pose, **kw):
        here = K.fk(KIN, np.asarray(q0)[None])[0, :3, 3]
        if np.linalg.norm(pose[:3, 3] - here) > 25.0:
            raise motion.MoveRefusedError("too close to the wrist singularity", kind="singularity")
        return real(model_, q0, pose, **kw)

    monkeypatch.setattr(motion, "plan_line", refusing)
    target = np.array([300.0, 0.0, 40.0])
    m.move(target, 30.0)
    assert m.split_moves >= 2
    assert np.linalg.norm(m.position() - target) < 0.2

    def other(model_, q0, pose, **kw):
        raise motion.MoveRefusedError("outside the joint limits", kind="limit")

    monkeypatch.setattr(motion, "plan_line", other)
    with pytest.raises(motion.MoveRefusedError, match="joint limits"):
        m.move(np.array([300.0, 0.0, 120.0]), 30.0)


def test_vernier_touches_shrink_the_spread_below_the_step_bound():
    """With --vernier each touch is located finer than a joint step: on the ideal arm every
    touch then lies within 0.02 mm of the true sphere (the vernier's advance, 0.01 mm, and the
    10 mm icosphere's faceting), well inside what the ordinary touches' step bound allows, and
    L_Dia comes out well below the ordinary touches' in the same configurations."""
    args = ["asme-test", "point", "--center", "300", "0", "160", "--diameter", "10",
            "--configs", "4", "--port", "sim://?world=points"]  # fmt: skip
    plain, fine = run(*args), run(*args, "--vernier")
    assert plain["vernier"] is False and fine["vernier"] is True
    assert [r["configuration"] for r in fine["configurations"]] == [
        r["configuration"] for r in plain["configurations"]
    ]
    c = np.array([300.0, 0.0, 160.0])
    radial = [np.linalg.norm(t - c) - 7.0 for r in fine["configurations"] for t in r["touches"]]
    assert max(np.abs(radial)) <= 0.02 + FACETING, radial
    coarse = [np.linalg.norm(t - c) - 7.0 for r in plain["configurations"] for t in r["touches"]]
    assert max(np.abs(coarse)) > max(np.abs(radial))
    assert fine["l_dia"] < 0.7 * plain["l_dia"], (fine["l_dia"], plain["l_dia"])
