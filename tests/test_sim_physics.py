"""The simulated arm's error model and world files."""

from __future__ import annotations

import math
import re

import numpy as np
import pytest

from aracmm import kinematics as K
from aracmm.config import load_model
from aracmm.errors import AracmmError, ConfigError
from aracmm.io import write_stl
from aracmm.io.files import FileFormatError
from aracmm.shapes import icosphere
from aracmm.sim.physics import PRESETS, TrueArm, _held_directions
from aracmm.sim.world import load_world

KIN = load_model().kinematics
Q = np.radians([10.0, -60.0, 100.0, 5.0, 40.0, -5.0])


def test_ideal_arm_is_the_nominal_model():
    arm = TrueArm(KIN, PRESETS["ideal"], seed=3)
    steps = K.angles_to_steps(KIN, Q[None])
    q = arm.joint_angles(steps)
    assert np.array_equal(q, K.steps_to_angles(KIN, steps))
    assert np.array_equal(arm.tool_poses(q), K.fk(KIN, q))
    assert arm.trigger_radius(2.0, q[0], [0, 0, -1]) == 2.0
    assert not arm.overshoot_lost_steps(q[0], 500.0, [0, 0, -1]).any()


def test_realistic_arm_differs_deterministically():
    a = TrueArm(KIN, PRESETS["realistic"], seed=7)
    b = TrueArm(KIN, PRESETS["realistic"], seed=7)
    c = TrueArm(KIN, PRESETS["realistic"], seed=8)
    assert np.array_equal(a.true_kin.d, b.true_kin.d)
    assert not np.array_equal(a.true_kin.d, c.true_kin.d)
    dp = np.linalg.norm(K.fk(a.true_kin, Q[None])[0, :3, 3] - K.fk(KIN, Q[None])[0, :3, 3])
    assert 0.01 < dp < 3.0  # a few tenths of a mm, as a printed arm


def test_backlash_switches_side_on_reversal():
    e = PRESETS["ideal"].with_overrides(backlash_deg=(0.1, 0, 0, 0, 0, 0))
    arm = TrueArm(KIN, e)
    s0 = K.angles_to_steps(KIN, Q[None])[0]
    path = s0 + np.array([[1, 0, 0, 0, 0, 0], [2, 0, 0, 0, 0, 0], [1, 0, 0, 0, 0, 0]])
    dirs = arm.path_directions(s0, path)
    q = arm.joint_angles(path, dirs)
    nominal = K.steps_to_angles(KIN, path)
    half = math.radians(0.05)
    assert q[0, 0] == pytest.approx(nominal[0, 0] - half)  # driven positive: lags below
    assert q[2, 0] == pytest.approx(nominal[2, 0] + half)  # reversed: lags above
    assert np.allclose(q[:, 1:], nominal[:, 1:])
    arm.commit_directions(dirs)
    assert arm.direction[0] == -1.0


def test_held_directions_fill_forward():
    d = np.array([[0, 1.0], [1, 0], [0, 0], [-1, 0]])
    out = _held_directions(d, np.array([-1.0, -1.0]))
    assert out.tolist() == [[-1, 1], [1, 1], [1, 1], [-1, 1]]


def test_pretravel_is_three_lobed_and_axial():
    e = PRESETS["realistic"]
    arm = TrueArm(KIN, e)
    assert arm.pretravel_mm([0, 0, 1]) == pytest.approx(e.pretravel_axial_mm)
    for phi in np.radians([0.0, 17.0, 50.0]):
        p = [
            arm.pretravel_mm(
                [math.cos(phi + k * 2 * math.pi / 3), math.sin(phi + k * 2 * math.pi / 3), 0]
            )
            for k in range(3)
        ]
        assert p[0] == pytest.approx(p[1]) == pytest.approx(p[2])
    lo = arm.pretravel_mm([1, 0, 0])
    hi = arm.pretravel_mm([math.cos(math.pi / 3), math.sin(math.pi / 3), 0])
    assert hi - lo == pytest.approx(e.lobing_mm)


def test_compliance_yield_is_positive_and_linear_in_force():
    e = PRESETS["realistic"]
    arm1 = TrueArm(KIN, e.with_overrides(dh_sigma_mm=0.0, dh_sigma_deg=0.0))
    arm2 = TrueArm(
        KIN,
        e.with_overrides(dh_sigma_mm=0.0, dh_sigma_deg=0.0, trigger_force_n=2 * e.trigger_force_n),
    )
    y1 = arm1.compliance_mm(Q, [0, 0, -1])
    y2 = arm2.compliance_mm(Q, [0, 0, -1])
    assert 0.001 < y1 < 0.5
    assert y2 == pytest.approx(2 * y1)


def test_overshoot_loses_steps_only_past_the_overtravel():
    e = PRESETS["realistic"].with_overrides(
        dh_sigma_mm=0.0, dh_sigma_deg=0.0, backlash_deg=(0.0,) * 6
    )
    arm = TrueArm(KIN, e)
    v_ok = math.sqrt(2 * e.brake_decel_mm_s2 * e.overtravel_mm) * 0.99
    assert not arm.overshoot_lost_steps(Q, v_ok, [0, 0, -1]).any()
    lost = arm.overshoot_lost_steps(Q, 50.0, [0, 0, -1])
    excess = 50.0**2 / (2 * e.brake_decel_mm_s2) - e.overtravel_mm
    assert lost.any() and np.array_equal(arm.lost, lost)
    # the real tip now sits short of where the motor counts say, along the approach, by excess
    steps = K.angles_to_steps(KIN, Q[None])
    tip_true = arm.tool_poses(arm.joint_angles(steps))[0, :3, 3]
    tip_cmd = K.fk(KIN, K.steps_to_angles(KIN, steps))[0, :3, 3]
    # within the rounding of the loss to whole steps (~0.1 mm at this reach)
    gap = tip_cmd - tip_true
    assert np.linalg.norm(gap - np.array([0, 0, -excess])) < 0.15
    assert -gap[2] > 0.9 * excess


def test_world_file_places_meshes_and_validates(tmp_path):
    sphere = icosphere(radius=10.0, subdivisions=2)
    write_stl(tmp_path / "ball.stl", sphere.vertices, sphere.faces)
    good = tmp_path / "w.toml"
    good.write_text(
        'name = "ball"\nerrors = "realistic"\nseed = 5\n'
        '[[object]]\nname = "ball"\nmesh = "ball.stl"\nposition_mm = [300, 0, 10]\n'
        "[error_overrides]\ntrigger_noise_mm = 0.0\n"
    )
    w = load_world(good)
    assert w.errors.trigger_noise_mm == 0.0 and w.error_preset == "realistic" and w.seed == 5
    tri = w.objects[0].triangles
    assert np.allclose(tri.reshape(-1, 3).mean(axis=0), [300, 0, 10], atol=0.5)
    hit = w.contact.first_contact([[300, 0, 60], [300, 0, 0]], radius=2.0)
    assert hit is not None and hit.source >= 0
    assert hit.center[2] == pytest.approx(22.0, abs=0.2)  # top of the ball at z = 20, r = 2
    for text, needle, kind in [
        ('name = "x"\nerrors = "bogus"\n', "errors: must be one of", ConfigError),
        ('name = "x"\nerrors = "ideal"\ncolour = 1\n', "colour: unknown key", ConfigError),
        (
            'name = "x"\nerrors = "ideal"\n[error_overrides]\nbacklash_deg = 1\n',
            "error_overrides.backlash_deg: must be a list of 6",
            ConfigError,
        ),
        (
            'name = "x"\nerrors = "ideal"\n[[object]]\nname = "b"\nmesh = "nope.stl"\n',
            "nope.stl: no such file",
            FileFormatError,
        ),
    ]:
        bad = tmp_path / "bad.toml"
        bad.write_text(text)
        with pytest.raises(kind, match=re.escape(needle)) as err:
            load_world(bad)
        # one of ours (the CLI turns it into one line and exit code 2), naming the file
        assert isinstance(err.value, AracmmError)
        assert str(tmp_path) in str(err.value)


def test_trigger_delay_shrinks_the_trigger_ball_with_speed():
    e = PRESETS["ideal"].with_overrides(trigger_delay_s=0.001)
    arm = TrueArm(KIN, e)
    r0 = arm.trigger_radius(2.0, Q, [0, 0, -1], speed_mm_s=0.0)
    r5 = arm.trigger_radius(2.0, Q, [0, 0, -1], speed_mm_s=5.0)
    r20 = arm.trigger_radius(2.0, Q, [0, 0, -1], speed_mm_s=20.0)
    assert r0 == 2.0
    assert r0 - r5 == pytest.approx(0.005) and r0 - r20 == pytest.approx(0.020)
