"""The simulated probe's stylus shaft and body (aracmm/sim/body.py): a shaft touch triggers the
probe as the ball does, a body touch is a CRASH halt (docs/simulator.md, "The probe body").

On the ``sim://`` port, in small worlds written here: a tall thin wall beside a straight move
whose ball and stylus pass clear (and over a low post) but whose body does not; a post the ball
passes over with the probe held level while the body, trailing at the ball's height, hits it
(CRASH, the arm stopped at the contact, CLEAR recovers); a shelf that the stylus shaft reaches
before the ball does on a sideways search (a trigger, recorded as the shaft's). The body test of the
shapes themselves is against dense sampling of the triangles.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from aracmm import transforms as tf
from aracmm.config import load_model
from aracmm.io import write_stl
from aracmm.link import errors as E
from aracmm.link.protocol import Code, State, StatusFlags
from aracmm.machine import ArmMachine, open_arm
from aracmm.shapes import box_mesh
from aracmm.sim.body import ProbeShape, _cylinder_hits
from aracmm.sim.contact import ContactWorld

MODEL = load_model()
R_BODY = MODEL.probe.body_diameter_mm / 2.0
R_STYLUS = MODEL.probe.stylus_diameter_mm / 2.0
R_TIP = MODEL.probe.tip_radius_mm
DOWN = np.array([0.0, 0.0, -1.0])


def _world(
    tmp: Path, name: str, boxes: dict[str, tuple[tuple[float, ...], tuple[float, ...]]]
) -> str:
    """A world file with axis-aligned boxes ``name: (extents, centre)`` on the table."""
    text = [f'name = "{name}"', "table_z_mm = 0.0", 'errors = "ideal"', "seed = 1", ""]
    for obj, (ext, ctr) in boxes.items():
        m = box_mesh(ext, ctr)
        write_stl(tmp / f"{obj}.stl", m.vertices[m.faces])
        text += ["[[object]]", f'name = "{obj}"', f'mesh = "{obj}.stl"', ""]
    path = tmp / f"{name}.toml"
    path.write_text("\n".join(text), encoding="utf-8")
    return f"sim://?world={path}"


# --------------------------------------------------------------------------------------------
# on the port


# the ball moves along +x at z = 40 from x = 260 to 330; the wall's face is 8 mm beside the path
WALL_X0 = 300.0
WALL = ((30.0, 2.0, 150.0), (WALL_X0 + 15.0, 9.0, 75.0))  # y 8..10, z 0..150
POST = ((6.0, 6.0, 30.0), (285.0, 0.0, 15.0))  # under the path: its top is 10 mm below the ball


def test_body_hitting_a_wall_is_a_crash_and_clear_recovers(tmp_path: Path) -> None:
    url = _world(tmp_path, "wall", {"wall": WALL, "post": POST})
    with open_arm(url, MODEL) as arm:
        arm.enable()
        arm.home()
        board = arm.port.board  # type: ignore[attr-defined]
        m = ArmMachine(arm, DOWN)
        m.travel(np.array([260.0, 0.0, 40.0]), 60.0)
        with pytest.raises(E.CrashError) as info:
            m.move(np.array([330.0, 0.0, 40.0]), 20.0)
        assert info.value.code is Code.CRASH
        assert Code.CRASH.message in str(info.value)
        st = arm.status()
        assert st.state is State.HALTED and st.halt_code is Code.CRASH
        assert board.stats.crashes == 1 and board.contact_log[-1] == (Code.CRASH, "body")
        # stopped where the body's rim meets the wall's near edge: the axis 8 mm from the
        # face, so sqrt(R^2 - 8^2) before the edge (the ball and the stylus are clear there)
        stop = board.centers(board.pos[None])[0]
        x_contact = WALL_X0 - math.sqrt(R_BODY**2 - 8.0**2)
        assert stop[0] == pytest.approx(x_contact, abs=0.1)
        assert abs(stop[1]) < 0.1 and stop[2] == pytest.approx(40.0, abs=0.1)
        # CLEAR recovers; the move back off the wall runs (the body is followed until free)
        arm.clear()
        assert arm.status().state is State.IDLE
        if not arm.status().flags & StatusFlags.HOMED:  # the halt cleared fast joints' references
            arm.home()
            m.travel(np.array([stop[0] - 0.05, 0.0, 40.0]), 60.0)
        m.move(np.array([260.0, 0.0, 40.0]), 20.0)
        assert arm.status().state is State.IDLE and board.stats.crashes == 1


def test_the_same_move_without_the_wall_runs(tmp_path: Path) -> None:
    url = _world(tmp_path, "post", {"post": POST})
    with open_arm(url, MODEL) as arm:
        arm.enable()
        arm.home()
        board = arm.port.board  # type: ignore[attr-defined]
        m = ArmMachine(arm, DOWN)
        m.travel(np.array([260.0, 0.0, 40.0]), 60.0)
        m.move(np.array([330.0, 0.0, 40.0]), 20.0)
        assert arm.status().state is State.IDLE
        assert board.stats.crashes == 0 and board.contact_log == []
        assert np.allclose(m.position(), [330.0, 0.0, 40.0], atol=0.05)


def test_body_off_models_the_ball_alone(tmp_path: Path) -> None:
    """``sim://?body=0``: the same move past the wall runs (the ball is clear of it)."""
    url = _world(tmp_path, "wall", {"wall": WALL, "post": POST}) + "&body=0"
    with open_arm(url, MODEL) as arm:
        arm.enable()
        arm.home()
        board = arm.port.board  # type: ignore[attr-defined]
        m = ArmMachine(arm, DOWN)
        m.travel(np.array([260.0, 0.0, 40.0]), 60.0)
        m.move(np.array([330.0, 0.0, 40.0]), 20.0)
        assert arm.status().state is State.IDLE
        assert board.stats.crashes == 0 and board.contact_log == []


# a shelf whose underside is 2 mm above the ball's top: a search along +x at z = 20 passes the
# ball under it, but the stylus shaft meets its face at x = 310
SHELF = ((20.0, 30.0, 16.0), (320.0, 0.0, 20.0 + R_TIP + 2.0 + 8.0))  # z 24..40


def test_shaft_touching_a_shelf_first_is_a_trigger(tmp_path: Path) -> None:
    url = _world(tmp_path, "shelf", {"shelf": SHELF})
    with open_arm(url, MODEL) as arm:
        arm.enable()
        arm.home()
        board = arm.port.board  # type: ignore[attr-defined]
        m = ArmMachine(arm, DOWN)
        m.travel(np.array([290.0, 0.0, 20.0]), 60.0)
        c = m.probe(np.array([330.0, 0.0, 20.0]), 5.0)
        # the shaft's surface reached the face: the axis one stylus radius before it
        assert c[0] == pytest.approx(310.0 - R_STYLUS, abs=0.05)
        assert board.contact_log[-1] == (Code.PROBE_CONTACT, "stylus")
        assert board.stats.shaft_contacts == 1 and board.stats.probe_contacts == 1
        # what the host saw is an ordinary contact; the retract from it runs
        m.recover()
        m.move(np.array([290.0, 0.0, 20.0]), 20.0)
        assert arm.status().state is State.IDLE
        # a sideways move (not probing) into the shelf is PROBE_UNEXPECTED, made by the shaft
        from aracmm.machine import ProbeUnexpected

        with pytest.raises(ProbeUnexpected):
            m.move(np.array([330.0, 0.0, 20.0]), 20.0)
        assert board.contact_log[-1] == (Code.PROBE_UNEXPECTED, "stylus")


def test_a_ball_contact_is_still_the_ball(tmp_path: Path) -> None:
    url = _world(tmp_path, "table", {})
    with open_arm(url, MODEL) as arm:
        arm.enable()
        arm.home()
        board = arm.port.board  # type: ignore[attr-defined]
        m = ArmMachine(arm, DOWN)
        m.travel(np.array([300.0, 0.0, 20.0]), 60.0)
        c = m.probe(np.array([300.0, 0.0, -5.0]), 5.0)
        assert c[2] == pytest.approx(R_TIP, abs=0.05)
        assert board.contact_log == [(Code.PROBE_CONTACT, "ball")]
        assert board.stats.shaft_contacts == 0 and board.stats.crashes == 0


# --------------------------------------------------------------------------------------------
# the shapes


def _sampled_overlap(a, b, r, tri, n=50):
    """The cylinder test by dense sampling of the triangle: the smallest 'outside' measure."""
    u = (b - a) / np.linalg.norm(b - a)
    h = float(np.linalg.norm(b - a))
    w = np.array([(i / n, j / n) for i in range(n + 1) for j in range(n + 1 - i)])
    p = tri[0] + w[:, :1] * (tri[1] - tri[0]) + w[:, 1:] * (tri[2] - tri[0])
    z = (p - a) @ u
    rad = np.linalg.norm(p - a - z[:, None] * u, axis=1)
    return float(np.maximum(np.maximum(-z, z - h), rad - r).min())


def test_cylinder_against_sampling() -> None:
    rng = np.random.default_rng(7)
    k = 1500
    a = rng.normal(size=(k, 3)) * 2
    u = rng.normal(size=(k, 3))
    u /= np.linalg.norm(u, axis=1)[:, None]
    h = rng.uniform(1.0, 6.0, k)
    b = a + h[:, None] * u
    tri = rng.normal(size=(k, 3, 3)) * 2.5
    hit = _cylinder_hits(a, b, 1.5, tri)
    assert 200 < hit.sum() < k - 200  # both answers are exercised
    step = 2.5 * 6 / 50  # the sampling's resolution bounds where the two may differ
    for i in range(k):
        m = _sampled_overlap(a[i], b[i], 1.5, tri[i])
        if m <= 0:
            assert hit[i], i  # a sampled point inside: the exact test must see it
        elif m > step:
            assert not hit[i], i


def test_cylinder_flat_end_is_not_a_capsule() -> None:
    """A triangle just below the body's flat face, inside the capsule's rounded end."""
    a = np.array([[0.0, 0.0, 30.0]])
    b = np.array([[0.0, 0.0, 80.0]])
    below = np.array([[[-5.0, -5.0, 29.5], [5.0, -5.0, 29.5], [0.0, 5.0, 29.5]]])
    above = below + [0.0, 0.0, 1.0]
    beside = np.array([[[12.4, 0.0, 40.0], [20.0, 1.0, 40.0], [20.0, -1.0, 45.0]]])
    assert not _cylinder_hits(a, b, 12.5, below)[0]
    assert _cylinder_hits(a, b, 12.5, above)[0]
    assert _cylinder_hits(a, b, 12.5, beside)[0]
    assert not _cylinder_hits(a, b, 12.3, beside)[0]


def test_probe_shape_planes_and_triangles() -> None:
    # the table alone: the probe tilted 80 deg, ball centre 3 mm up: the shaft is clear
    # (its lowest point is the ball centre), the body's lower rim is at 3 + 30 cos 80 - 12.5
    # sin 80 < 0: it touches (at 60 deg it is 7.2 mm up)
    shape = ProbeShape(ContactWorld(np.zeros((0, 3, 3)), [([0, 0, 0.0], [0, 0, 1.0])]), MODEL.probe)
    for tilt, body_expected in ((0.0, False), (60.0, False), (80.0, True)):
        t = tf.pose(np.array([300.0, 0.0, 3.0]), np.radians([180.0 - tilt, 0.0, 0.0]))
        shaft, body = shape.touching(t)
        assert not shaft[0] and bool(body[0]) is body_expected
    # a box the shaft passes through at one pose and not at the other
    m = box_mesh((4.0, 4.0, 4.0), (300.0, 10.0, 15.0))
    world = ContactWorld(m.vertices[m.faces])
    shape = ProbeShape(world, MODEL.probe)
    poses = tf.pose(
        np.array([[300.0, 10.0 - 2.0 - R_STYLUS + 0.01, 5.0], [300.0, 3.0, 5.0]]),
        np.radians([[180.0, 0.0, 0.0]] * 2),
    )
    shaft, body = shape.touching(poses)
    assert shaft.tolist() == [True, False] and body.tolist() == [False, False]


# the probe held level, pointing along +y: its body trails 30-80 mm behind the ball at the
# ball's height, so it reaches lower than the ball (one body radius, 12.5 mm, below the axis)
LOW_POST = ((6.0, 6.0, 35.0), (350.0, 0.0, 17.5))  # top at z = 35, the ball passes at 40


def test_ball_passes_over_a_post_the_body_hits(tmp_path: Path) -> None:
    url = _world(tmp_path, "lowpost", {"post": LOW_POST})
    with open_arm(url, MODEL) as arm:
        arm.enable()
        arm.home()
        board = arm.port.board  # type: ignore[attr-defined]
        m = ArmMachine(arm, np.array([0.0, 1.0, 0.0]))
        m.travel(np.array([350.0, -30.0, 40.0]), 60.0)
        with pytest.raises(E.CrashError):
            m.move(np.array([350.0, 40.0, 40.0]), 20.0)
        assert board.contact_log == [(Code.CRASH, "body")]
        # the ball went over the post (3 mm clear) and on; the body's flat front face, 30 mm
        # behind the ball, met the post's near side at y = -3: the arm stopped at the first
        # step state past that (one J1 step moves the body 0.14 mm here), not before it
        stop = board.centers(board.pos[None])[0]
        y_contact = -3.0 + MODEL.probe.stylus_length_mm
        j1_step_mm = 351.0 * math.radians(MODEL.joints[0].deg_per_step)
        assert y_contact - 0.02 <= stop[1] <= y_contact + j1_step_mm + 0.02
        assert stop[0] == pytest.approx(350.0, abs=0.1) and stop[2] == pytest.approx(40.0, abs=0.1)
        arm.clear()
        assert arm.status().state is State.IDLE
