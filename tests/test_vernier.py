"""The vernier touch (aracmm.motion.vernier, ArmMachine.refine_contact): increments of a
fraction of a joint step along the approach, and a contact located to that fraction."""

from __future__ import annotations

import numpy as np
import pytest

from aracmm import transforms as tf
from aracmm.config import load_model
from aracmm.machine import machine_session
from aracmm.motion import vernier as V
from aracmm.motion.plan import FLAG_PROBE
from aracmm.procedures.probe_point import ProbePointSettings, run_probe_point

KIN = load_model().kinematics


def _jac(v: np.ndarray, spr: np.ndarray) -> np.ndarray:
    """The positional Jacobian (3, 6) whose steps move the ball by the rows of ``v``."""
    return np.asarray((v * spr[:, None]).T)


def test_the_increment_advances_a_fraction_of_a_step_with_little_sideways_motion() -> None:
    rng = np.random.default_rng(7)
    spr = KIN.steps_per_rad
    found = 0
    for _ in range(40):
        v = rng.normal(0.0, 0.06, (6, 3))
        n = rng.normal(size=3)
        n /= np.linalg.norm(n)
        inc = V.choose_increment(_jac(v, spr), spr, n, target_mm=0.01)
        if inc is None:
            continue
        found += 1
        d = (inc.away + inc.toward) @ v  # an independent sum of the steps' displacements
        assert 0.005 <= d @ n <= 0.02 and d @ n == pytest.approx(inc.advance_mm)
        assert np.linalg.norm(d - (d @ n) * n) <= 0.03 + 1e-12
        assert np.all((inc.away @ np.diag(v @ n)) <= 1e-12)  # the first segment never advances
        assert np.all((inc.toward @ np.diag(v @ n)) >= -1e-12)
        assert np.abs(inc.away + inc.toward).max() <= V.MAX_STEPS
        assert not np.any(inc.away * inc.toward)  # each joint in one segment only
    assert found >= 20


def test_no_increment_where_one_joint_alone_moves_the_ball_along_the_approach() -> None:
    """Straight down with the other joints' steps all sideways (the forearm level): every
    combination advances by whole steps of that one joint, so there is no vernier."""
    v = np.zeros((6, 3))
    v[1] = [0.0, 0.0, -0.07]
    v[0], v[2], v[4] = [0.0, 0.11, 0.0], [-0.105, 0.0, 0.0], [-0.092, 0.0, 0.0]
    spr = KIN.steps_per_rad
    assert V.choose_increment(_jac(v, spr), spr, [0.0, 0.0, -1.0]) is None
    # the same with J3 and J5 a little off the horizontal makes one (J3 + J5 nearly cancel)
    v[2, 2], v[4, 2] = -0.004, 0.0106
    inc = V.choose_increment(_jac(v, spr), spr, [0.0, 0.0, -1.0])
    assert inc is not None and inc.toward[1] == 0 and inc.away[1] == 0


def test_the_increment_plan_repeats_back_then_forward_with_the_probe_armed() -> None:
    inc = V.Increment(np.array([0, 0, 0, 0, 0, -3]), np.array([0, 0, -2, 0, 2, 0]), 0.006, 0.02)
    start = np.arange(6, dtype=np.int64) * 1000
    plan = V.increment_plan(start, inc, 5)
    assert plan.n_segments == 10 and V.segments_per_increment(inc) == 2
    assert np.array_equal(plan.steps[0], inc.away) and np.array_equal(plan.steps[1], inc.toward)
    assert np.array_equal(plan.steps.sum(axis=0), 5 * (inc.away + inc.toward))
    assert np.all(plan.flags & FLAG_PROBE)
    only = V.Increment(np.zeros(6, np.int64), np.array([0, 0, 1, 0, -1, -3]), 0.01, 0.01)
    assert V.increment_plan(start, only, 4).n_segments == 4
    with pytest.raises(ValueError):
        V.increment_plan(start, inc, 0)


@pytest.mark.parametrize(
    ("at", "direction", "normal_axis"),
    [((300.0, -10.0, 40.0), (0.0, 0.0, -1.0), 2), ((330.0, -26.0, 15.0), (0.0, 1.0, 0.0), None)],
)
def test_a_vernier_touch_on_the_ideal_block_is_within_half_its_advance(
    at: tuple[float, float, float], direction: tuple[float, float, float], normal_axis: int | None
) -> None:
    """The simulated block (configs/sim/block.toml: its top at z = 40, its long side the plane
    through (280, -40) turned 15 deg about z): the refined ball centre lies within half the
    largest advance an increment may have (0.02 mm) of the face offset by the tip radius, where
    the ordinary contact is off by up to half a joint step (0.03 mm at both places here). The
    side is touched 15 mm up: the probe is level there, and its body (25 mm across) lower
    would meet the table."""
    model = load_model()
    r = model.probe.effective_tip_radius_mm
    block = tf.pose(np.array([280.0, -40.0, 0.0]), np.radians([0.0, 0.0, 15.0]))[0]
    errs = []
    for fine in (False, True):
        s = ProbePointSettings(model, at, direction, vernier=fine, tip_radius_mm=r)
        with machine_session("sim://?world=block", model, approach=direction) as m:
            centre = run_probe_point(m, s).centres[0]
            assert m.vernier_kept == 0  # the vernier was used here
        if normal_axis == 2:
            errs.append(centre[2] - (40.0 + r))
        else:
            n_side = block[:3, :3] @ np.array([0.0, -1.0, 0.0])
            errs.append(float(n_side @ (centre - block[:3, 3])) - r)
    plain, err = errs
    assert abs(err) <= 0.5 * 0.02 + 1e-3, err  # the increment advances at most 0.02 mm
    assert abs(plain) > 0.02 > abs(err)  # the ordinary contact is off by more here


def test_refine_without_a_contact_is_refused() -> None:
    from aracmm.machine import MachineProbeError

    model = load_model()
    with machine_session("sim://?world=block", model) as m:
        with pytest.raises(MachineProbeError):
            m.refine_contact()


def test_the_step_plan_reaches_its_target_in_short_slow_segments() -> None:
    here = np.array([100, 200, 300, 400, 500, 600], dtype=np.int64)
    target = here + np.array([-40, 3, 0, 17, -1, 0])
    plan = V.step_plan(here, target)
    assert np.array_equal(plan.start_steps + plan.steps.sum(axis=0), target)
    assert np.abs(plan.steps).max() <= 3 and not np.any(plan.flags & FLAG_PROBE)
    assert np.all(plan.duration_us == np.abs(plan.steps).max(axis=1) * 20_000)
    assert V.step_plan(here, here).n_segments == 0


def test_the_increment_before_a_latch_in_a_forward_segment() -> None:
    inc = V.Increment(np.array([0, 0, 0, 0, 0, -3]), np.array([0, 0, -2, 0, 2, 0]), 0.006, 0.02)
    start = np.full(6, 1000, dtype=np.int64)
    plan = V.increment_plan(start, inc, 6)
    # segment 5 is the third increment's forward segment: the second increment ended before it
    end2 = V.previous_increment_end(plan, inc, (5, 1))
    assert end2 is not None and np.array_equal(end2, start + 2 * (inc.away + inc.toward))
    assert V.previous_increment_end(plan, inc, (4, 2)) is None  # a backward segment
    assert V.previous_increment_end(plan, inc, None) is None
    first = V.previous_increment_end(plan, inc, (1, 1))
    assert first is not None and np.array_equal(first, start)
