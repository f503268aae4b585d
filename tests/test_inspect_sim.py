"""``aracmm inspect`` on the simulated arm: the ideal block's points within their step
quantization bound, tilted and sideways touches, plans refused before motion."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from quantization import touch_bound

from aracmm import transforms as tf
from aracmm.compare import datum as D
from aracmm.config import load_model
from aracmm.inspection.paths import PathError
from aracmm.inspection.plan import parse_plan
from aracmm.machine import machine_session
from aracmm.procedures import inspect as I
from aracmm.procedures import inspect_files as F

MODEL = load_model()
KIN = MODEL.kinematics
BLOCK = F.load_part("configs/sim/meshes/block80x50x40.stl")
# the world "block": the model turned 15 deg about z and moved to (280, -40, 0)
BASE_T_PART = np.eye(4)
BASE_T_PART[:3, :3] = tf.rot_z(np.radians(15.0))
BASE_T_PART[:3, 3] = [280.0, -40.0, 0.0]
PART_T_BASE = D.invert(BASE_T_PART)

BLOCK_PLAN = """
tolerance_mm = 0.1
[[point]]
name = "front"
at = [40, 0, 20]
[[point]]
name = "end"
at = [80, 25, 12]
[[point]]
name = "back"
at = [30, 50, 30]
[[point]]
name = "start-end"
at = [0, 20, 25]
[[feature]]
name = "top"
type = "plane"
points = [[10, 10, 40], [70, 10, 40], [40, 40, 40], [12, 45, 40]]
flatness_tol_mm = 0.05
"""


def _settings(plan_text: str, **kw) -> I.InspectSettings:
    plan = parse_plan(plan_text, "plan.toml", F.surface_query(BLOCK))
    return I.InspectSettings(
        MODEL, BLOCK, PART_T_BASE, plan, MODEL.probe.tip_radius_mm,
        MODEL.probe.effective_tip_radius_mm, **kw,
    )  # fmt: skip


def test_the_ideal_block_is_within_the_step_quantization_bound():
    s = _settings(BLOCK_PLAN)
    prep = I.prepare(s)
    assert all(p is not None for p in prep.paths)
    seen = []
    with machine_session("sim://?world=block&errors=ideal", MODEL) as machine:
        run = I.run_inspect(machine, prep, on_point=lambda r: seen.append(len(r.results)))
    assert run.completed and len(seen) == len(prep.paths)
    for res, path in zip(run.results, prep.paths, strict=True):
        assert res.status == "ok", res
        n_base = BASE_T_PART[:3, :3] @ res.point.normal
        b = touch_bound(KIN, path.rotation, path.contact, n_base)
        # the ball stops between the touching step event and the one before: its centre is
        # within half an event's displacement along the normal of the true touch
        assert abs(res.deviation) <= b / 2 + 1e-3, (res.point.name, res.deviation, b)
    rows = {r.quantity: r for r in run.rows()}
    assert rows["flatness"].measured <= 0.05 and rows["flatness"].passed is True


def test_a_point_under_the_part_is_refused_before_motion():
    text = BLOCK_PLAN + '\n[[point]]\nname = "bottom"\nat = [40, 25, 0]\n'
    with pytest.raises(PathError, match=r"'bottom'.*(table|ball)"):
        I.prepare(_settings(text))


def test_a_wall_touch_with_no_room_is_refused():
    # a point of the front face 0.5 mm above the table: the ball (r = 2) cannot get there
    text = BLOCK_PLAN + '\n[[point]]\nname = "low"\nat = [40, 0, 0.5]\n'
    with pytest.raises(PathError, match="'low'"):
        I.prepare(_settings(text))


def test_automatic_points_cover_the_reachable_faces():
    s = _settings(BLOCK_PLAN)
    pts = I.auto_points(s, 30, None, seed=4)
    assert len(pts) == 30
    normals = np.array([p.normal for p in pts])
    # the top and all four sides are sampled, never the bottom (on the table)
    faces = {tuple(np.round(n).astype(int)) for n in normals}
    assert (0, 0, -1) not in faces
    assert {(0, 0, 1), (1, 0, 0), (-1, 0, 0), (0, 1, 0), (0, -1, 0)} <= faces
    prep = I.prepare(s, pts, skip_unreachable=True)
    assert sum(p is not None for p in prep.paths) >= 25
    assert I.auto_points(s, 30, None, seed=4)[7].at == pytest.approx(pts[7].at)


# ----------------------------------------------------------------------- the test part

PART = F.load_part("configs/sim/meshes/inspection_part.stl")
#: the mesh's faceting (docs/inspection.md, "The test part"): 128-gon hole and boss
FACETING = 0.0025


def _part_settings(**kw) -> I.InspectSettings:
    from aracmm.sim.world import load_world

    world = load_world("configs/sim/part.toml")
    base_T_part = world.objects[0].base_T_object
    plan = F.load_plan("examples/inspect/part.toml", PART)
    return I.InspectSettings(
        MODEL, PART, D.invert(base_T_part), plan, MODEL.probe.tip_radius_mm,
        MODEL.probe.effective_tip_radius_mm, **kw,
    )  # fmt: skip


def test_the_ideal_test_part_meets_its_figures():
    """Issue 19's must-show in the ideal world, the part where the world put it: every point
    within its step-quantization bound (plus the mesh's faceting) along its normal, the
    hole's diameter within 0.05 mm and its position within 0.1 mm, the step within 0.05."""
    s = _part_settings()
    prep = I.prepare(s)
    base_T_part = D.invert(s.part_T_base)
    with machine_session("sim://?world=part&errors=ideal", MODEL) as machine:
        run = I.run_inspect(machine, prep)
    assert run.completed
    for res, path in zip(run.results, prep.paths, strict=True):
        assert res.status in ("ok", "out"), res
        n_base = base_T_part[:3, :3] @ res.point.normal
        b = touch_bound(KIN, path.rotation, path.contact, n_base)
        assert abs(res.deviation) <= b / 2 + FACETING + 1e-3, (res.point.name, res.deviation, b)
    rows = {(r.feature, r.quantity): r for r in run.rows()}
    assert abs(rows["hole", "diameter"].deviation) <= 0.05
    assert rows["hole", "position"].measured <= 0.1
    assert abs(rows["step-height", "step"].deviation) <= 0.05
    assert abs(rows["pocket-depth", "step"].deviation) <= 0.05
    assert abs(rows["slant-angle", "angle"].deviation) <= 0.2
    assert abs(rows["hole-to-boss", "distance"].deviation) <= 0.1


def test_a_plan_whose_approach_would_hit_the_part_is_refused_naming_point_and_body():
    """With a 12 mm stylus the probe's body (25 mm across) would go into the hole for its
    deeper ring (18 mm down) whichever way the probe leans: refused before any motion."""
    import dataclasses

    short = dataclasses.replace(
        MODEL, probe=dataclasses.replace(MODEL.probe, stylus_length_mm=12.0)
    )
    s = dataclasses.replace(_part_settings(), model=short)
    hole = [p for p in s.plan.points if p.feature == "hole"]
    with pytest.raises(
        PathError, match=r"point 'hole-9': every way to it collides \(e.g. the body"
    ):
        I.prepare(s, hole)
    I.prepare(s, hole[:8])  # the upper ring (5 mm down) is clear


def test_the_overhang_is_touched_from_below_with_the_probe_tilted():
    s = _part_settings()
    prep = I.prepare(s)
    by_name = {p.name: p for p in prep.paths}
    for name in ("under-lip-1", "under-lip-2"):
        path = by_name[name]
        assert path.tilt_deg > 0  # straight down, the stylus would be in the lip
        assert path.approach == pytest.approx([0.0, 0.0, 1.0], abs=1e-9)
        assert not np.allclose(path.entry, path.start)  # in from the side
    assert all(by_name[n].tilt_deg == 0 for n in ("front", "top-1", "hole-1", "boss-1"))


def test_an_obstacle_the_plan_does_not_know_stops_the_run_and_nothing_is_lost():
    """The world part_obstacle has a clamp where the point 'front' starts: the run stops with
    the board's alarm when the probe meets it, and the points touched before are kept."""
    from aracmm.link.errors import LinkError
    from aracmm.machine import MachineProbeError

    s = _part_settings()
    points = list(s.plan.points)
    front = next(p for p in points if p.name == "front")
    first = [p for p in points if p.feature == "top"] + [front]
    prep = I.prepare(s, first)
    seen: list[int] = []
    run = I.InspectRun(prep, I.initial_results(prep))
    with pytest.raises((MachineProbeError, LinkError)) as info:
        with machine_session("sim://?world=part_obstacle&errors=ideal", MODEL) as machine:
            I.run_inspect(machine, prep, on_point=lambda r: seen.append(1), run=run)
    assert "PROBE_UNEXPECTED" in str(info.value) or "CRASH" in str(info.value)
    assert run.current == "front" and not run.completed and len(seen) == 5
    assert [r.status for r in run.results] == ["ok"] * 5 + ["skipped"]
    assert all(abs(r.deviation) < 0.1 for r in run.results[:5])


def test_the_vernier_touch_refines_every_inspected_point():
    """With --vernier each measuring touch is located finer than a joint step: on the ideal
    block the horizontal touches (quantized to +-0.07-0.14 mm otherwise) come within 0.02 mm,
    except where the vernier keeps the ordinary contact (counted by the machine)."""
    s = _settings(BLOCK_PLAN, vernier=True)
    prep = I.prepare(s)
    with machine_session("sim://?world=block&errors=ideal", MODEL) as machine:
        run = I.run_inspect(machine, prep)
        kept = machine.vernier_kept
    far = [r.point.name for r in run.results if abs(r.deviation) > 0.02]
    assert len(far) <= kept, (far, kept)
    by_name = {r.point.name: r for r in run.results}
    # the front face: 0.074 mm off without the vernier (the test above), a J1 step sideways
    assert abs(by_name["front"].deviation) <= 0.02


def test_the_probe_body_meeting_an_unknown_post_is_a_crash_and_nothing_is_lost(tmp_path):
    """A post on the part's top 10 mm beside the hole, 20 mm high, that the plan does not
    know: the ball and the stylus pass it (the ring's touches are down the hole, the travel
    over the top), but going down to the hole's deeper ring the probe body meets it: the
    board halts with CRASH, and the upper ring's touches are kept."""
    from aracmm.io import write_stl
    from aracmm.link.errors import CrashError
    from aracmm.shapes import box_mesh

    world = tmp_path / "post.toml"
    base_T_part = D.invert(_part_settings().part_T_base)
    post = box_mesh((8.0, 8.0, 20.0), (14.0, 48.0, 40.0))  # part frame: z 30..50
    write_stl(tmp_path / "post.stl", D.apply(base_T_part, post.vertices)[post.faces])
    part = Path(__file__).resolve().parent.parent / "configs/sim/meshes/inspection_part.stl"
    world.write_text(
        'name = "post"\ntable_z_mm = 0.0\nerrors = "ideal"\nseed = 1\n\n'
        f'[[object]]\nname = "part"\nmesh = "{part}"\nposition_mm = [275.0, -45.0, 0.0]\n'
        'rotation_deg = [0.0, 0.0, 12.0]\n\n[[object]]\nname = "post"\nmesh = "post.stl"\n',
        encoding="utf-8",
    )
    s = _part_settings()
    hole = [p for p in s.plan.points if p.feature == "hole"]
    prep = I.prepare(s, hole)
    run = I.InspectRun(prep, I.initial_results(prep))
    with pytest.raises(CrashError):
        with machine_session(f"sim://?world={world}", MODEL) as machine:
            I.run_inspect(machine, prep, run=run)
    assert run.current == "hole-9" and not run.completed
    assert [r.status for r in run.results] == ["ok"] * 8 + ["skipped"] * 8
