"""``aracmm asme-test sphere`` on the simulated reference sphere."""

from __future__ import annotations

import numpy as np
import pytest
from click.testing import CliRunner

from aracmm import kinematics as K
from aracmm import transforms as tf
from aracmm.cli import main_group
from aracmm.config import load_model
from aracmm.machine import machine_session
from aracmm.procedures.sphere import SphereSettings, run_sphere

KIN = load_model().kinematics
CENTER = np.array([300.0, 0.0, 60.0])  # configs/sim/sphere.toml: 25 mm, faceting 0.014 mm
FACETING = 0.015


@pytest.mark.parametrize("pattern", ["9", "25"])
def test_ideal_world_touches_within_quantization_and_faceting(pattern):
    """Each touch latches at the first step event whose ball touches, so its centre lies
    between the true offset sphere (R + r) and that minus the event's displacement along the
    normal, sum_j |n . J_j| / steps_per_rad_j, less the mesh's faceting."""
    model = load_model()
    settings = SphereSettings(model, tuple(CENTER), 25.0, model.probe.effective_tip_radius_mm,
                              pattern)  # fmt: skip
    with machine_session("sim://?world=sphere&errors=ideal", model) as machine:
        d = run_sphere(machine, settings).to_dict()
    assert d["n_points"] == int(pattern) and "by agreement" in d["method"]
    bounds = []
    for row in d["points"]:
        c = np.array(row["centre"])
        n = (c - CENTER) / np.linalg.norm(c - CENTER)
        q = K.ik(KIN, tf.approach_poses(c[None], [0, 0, -1])).joints
        b = float(np.sum(np.abs(n @ K.jacobian(KIN, q)[0, :3, :]) / KIN.steps_per_rad))
        bounds.append(b)
        radial = np.linalg.norm(c - CENTER) - (12.5 + 2.0)
        assert -b / 2 - FACETING - 1e-3 <= radial <= b / 2 + 1e-3, (row, b)
    assert -max(bounds) - 2 * FACETING <= d["p_size"] <= max(bounds) + 1e-3
    assert d["p_form"] <= max(bounds) + FACETING + 1e-3


def test_bad_sphere_input():
    for args, needle in [
        (["--center", "300", "0", "60", "--diameter", "-1"], "--diameter"),
        (["--center", "900", "0", "60", "--diameter", "25"], "cannot be probed"),
    ]:
        r = CliRunner().invoke(main_group, ["asme-test", "sphere", *args])
        assert r.exit_code == 2 and needle in r.stderr and "Traceback" not in r.stderr
