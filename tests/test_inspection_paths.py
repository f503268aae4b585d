"""Planning a touch's way in and out (aracmm.inspection.paths): analytic cases."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from aracmm.compare import MeshIndex
from aracmm.config import load_model
from aracmm.inspection import paths as P
from aracmm.shapes import Mesh, box_mesh

KIN = load_model().kinematics


def _hole_distance(radius: float):
    """Distance from points inside a vertical hole of ``radius`` about the z axis to its wall."""

    def dist(p):
        return radius - np.linalg.norm(np.asarray(p)[:, :2], axis=1)

    return dist


@pytest.mark.parametrize(
    ("dia", "standoff", "expect"),
    [(12.0, 5.0, 5.0), (12.0, 9.0, 7.0), (9.0, 5.0, 4.0), (8.0, 5.0, 3.0)],
)
def test_the_standoff_in_a_hole_stops_short_of_the_far_wall(dia, standoff, expect):
    """Touching the wall of a hole of diameter D from inside, the ball centre backs out along
    the normal; at s mm out it is D - 2r - s from the far wall, which must stay at least the
    margin (1 mm): s <= D - 2r - 1."""
    r, margin = 2.0, 1.0
    wall = np.array([dia / 2, 0.0, -5.0])
    n = np.array([-1.0, 0.0, 0.0])
    got = P.free_standoff(_hole_distance(dia / 2), wall + r * n, n, r, standoff, margin, 0.05)
    assert got == pytest.approx(min(standoff, expect), abs=0.05 + 1e-9)


def test_on_a_flat_face_the_whole_standoff_is_free():
    def dist(p):
        return np.asarray(p)[:, 2]  # the plane z = 0

    c = np.array([0.0, 0.0, 2.0])
    assert P.free_standoff(dist, c, np.array([0, 0, 1.0]), 2.0, 5.0, 1.0, 0.25) == 5.0


@settings(max_examples=50, deadline=None)
@given(ax=st.floats(-1, 1), ay=st.floats(-1, 1), az=st.floats(-1, 1))
def test_tool_axes_start_down_and_never_point_up(ax, ay, az):
    v = np.array([ax, ay, az])
    if np.linalg.norm(v) < 1e-3:
        v = np.array([0.0, 0.0, -1.0])
    axes = P.tool_axes(v / np.linalg.norm(v))
    tilts = [t for t, _ in axes]
    assert tilts[0] == 0.0 and tilts == sorted(tilts)
    for tilt, a in axes:
        assert np.linalg.norm(a) == pytest.approx(1.0)
        assert a[2] <= 1e-12  # at most horizontal: stylus and body above the ball
        assert math.degrees(math.acos(-a[2])) == pytest.approx(tilt, abs=1e-9)
    # within the first cone, the first azimuth leans towards the approach's horizontal part
    h = v[:2]
    if np.linalg.norm(h) > 1e-3:
        assert axes[1][1][:2] @ h > 0


def test_sample_line_spacing():
    a, b = np.zeros(3), np.array([3.0, 4.0, 0.0])
    s = P.sample_line(a, b, 0.3)
    steps = np.linalg.norm(np.diff(s, axis=0), axis=1)
    assert s[0] == pytest.approx(a) and s[-1] == pytest.approx(b)
    assert steps.max() <= 0.3 + 1e-12 and len(s) == 18


def _overhang() -> Mesh:
    """A base block with a lip: the lip's underside at z = 22 spans x 40..50."""
    base = box_mesh((40.0, 40.0, 30.0), (320.0, 0.0, 15.0))
    lip = box_mesh((10.0, 40.0, 8.0), (345.0, 0.0, 26.0))
    return Mesh(np.vstack([base.vertices, lip.vertices]), np.vstack([base.faces, lip.faces + 8]))


def test_under_an_overhang_the_entry_goes_around():
    mesh = _overhang()
    index = MeshIndex(mesh)

    def dist(p):
        return index.closest(p).distance

    check = P.ball_clearance(dist, 2.0, floor_z=0.0)
    s = P.PathSettings(2.0, 5.0, 10.0, safe_z=30.0 + 2.0 + 10.0)
    point = np.array([345.0, 0.0, 22.0])
    path = P.plan_touch("under", point, np.array([0.0, 0.0, -1.0]), s, KIN, check, dist)
    # straight down from above would cross the lip: the entry moved out from under it
    assert path.entry[0] >= 350.0 + 2.0
    assert path.start == pytest.approx(point - [0, 0, 2.0 + 5.0])
    assert path.approach == pytest.approx([0, 0, 1.0])
    way = np.vstack(
        [P.sample_line(path.above, path.entry, 0.2), P.sample_line(path.entry, path.start, 0.2)]
    )
    assert dist(way).min() >= 2.0 + 1.0 - 0.1
    # on the top of the base, nothing is in the way: straight down, no tilt
    top = P.plan_touch(
        "top", np.array([310.0, 0.0, 30.0]), np.array([0, 0, 1.0]), s, KIN, check, dist
    )
    assert top.tilt_deg == 0.0 and top.entry == pytest.approx(top.start)


def test_a_point_out_of_reach_is_refused():
    def dist(p):
        return np.asarray(p)[:, 2] - 0.0

    check = P.ball_clearance(dist, 2.0)
    s = P.PathSettings(2.0, 5.0, 10.0, safe_z=50.0)
    with pytest.raises(P.PathError, match=r"'far'.*reach"):
        P.plan_touch(
            "far", np.array([2000.0, 0.0, 0.0]), np.array([0, 0, 1.0]), s, KIN, check, dist
        )
