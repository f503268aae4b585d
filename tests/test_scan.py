"""The scan executor, journal, resume and outputs, against a fake machine over exact geometry."""

from __future__ import annotations

import json

import numpy as np
import pytest
import trimesh

from aracmm.link.errors import LinkLostError
from aracmm.machine import Machine, ProbeAlreadyTriggered, ProbeMissed, ProbeUnexpected
from aracmm.planning import (
    PlanError,
    ProbeCycle,
    RetractPolicy,
    ScanGrid,
    next_approach_height,
    touch_statistics,
)
from aracmm.procedures.cycle import measure_point
from aracmm.procedures.scan import (
    Journal,
    PointRecord,
    ScanError,
    ScanSettings,
    ScanStopped,
    build_surface,
    journal_params,
    output_paths,
    run_scan,
    write_outputs,
)
from aracmm.shapes import box_mesh, icosphere
from aracmm.sim.contact import ContactWorld, closest_point_on_triangle
from aracmm.surface import NORMAL_QUADRIC, estimate_normals, grid_faces

R_TIP = 2.0


class FakeMachine:
    """Exact, continuous motion over a ContactWorld (no steps, no errors)."""

    def __init__(self, world: ContactWorld, start, *, fail_after_probes: int | None = None):
        self.world = world
        self.pos = np.asarray(start, dtype=float)
        self.clock = 0.0
        self.travelled = 0.0
        self.probes = 0
        self.fail_after = fail_after_probes
        self.stopped = 0
        self.alarm = False

    def position(self):
        return self.pos.copy()

    def _go(self, target, speed):
        d = float(np.linalg.norm(np.asarray(target) - self.pos))
        self.clock += d / speed
        self.travelled += d

    def _contact(self, target):
        c = self.world.first_contact([self.pos, target], R_TIP)
        if c is not None and c.already_touching:
            # touching already (just after a contact): only a new, deeper contact triggers
            c = self.world.first_contact([self.pos, target], R_TIP - 1e-6)
        return c

    def move(self, target, speed):
        assert not self.alarm
        c = self._contact(target)
        if c is not None:
            self._go(c.center, speed)
            self.pos = c.center
            self.alarm = True
            raise ProbeUnexpected("triggered during a move (test)")
        self._go(target, speed)
        self.pos = np.asarray(target, dtype=float)

    def probe(self, target, speed):
        assert not self.alarm
        self.probes += 1
        if self.fail_after is not None and self.probes > self.fail_after:
            raise LinkLostError("link lost (test)")
        c = self._contact(target)
        if c is None:
            self._go(target, speed)
            self.pos = np.asarray(target, dtype=float)
            self.alarm = True
            raise ProbeMissed("no contact (test)")
        if c.already_touching:
            self.alarm = True
            raise ProbeAlreadyTriggered("already triggered (test)")
        self._go(c.center, speed)
        self.pos = c.center.copy()
        return c.center.copy()

    def travel(self, target, speed):
        # a joint move, as exact as a line on this fake
        self.move(target, speed)

    def joints(self):
        return np.zeros(6)

    def contact_joints(self):
        return np.zeros(6)

    def contact_directions(self):
        return np.zeros(6)

    def set_orientation(self, rotation, branch=None):
        pass

    def stats(self):
        return {"moves": {}, "link": {}, "firmware": None}

    def recover(self):
        self.alarm = False

    def stop(self):
        self.stopped += 1

    def elapsed_s(self):
        return self.clock


def plane_world(tilt=(0.1, -0.05), z0=10.0):
    s = 400.0
    xy = np.array([[-s, -s], [s, -s], [s, s], [-s, s]])
    z = z0 + tilt[0] * xy[:, 0] / 100 + tilt[1] * xy[:, 1] / 100
    v = np.column_stack([xy, z]) + [300, 0, 0]
    tri = np.array([[v[0], v[1], v[2]], [v[0], v[2], v[3]]])
    return ContactWorld(tri), v


def dist_to_mesh(p, tri):
    return min(np.linalg.norm(p - closest_point_on_triangle(p, t)) for t in tri)


def settings_for(grid, **kw):
    return ScanSettings(grid=grid, **kw)


def scan(world, grid, tmp_path, name="s", **kw):
    st = settings_for(grid, **kw)
    j = Journal.create(tmp_path / f"{name}.journal.jsonl", journal_params(st, {}))
    m = FakeMachine(world, [*grid.corner[:2], grid.corner[2] + 20])
    latest = run_scan(m, st, j, R_TIP)
    return latest, m, j


def test_tilted_plane_is_recovered_exactly(tmp_path):
    world, _ = plane_world()
    grid = ScanGrid((280.0, -20.0, 40.0), rows=5, cols=6, pitch_row=5.0, pitch_col=4.0)
    latest, _, _ = scan(world, grid, tmp_path)
    assert all(r.status == "ok" for r in latest.values()) and len(latest) == 30
    surf = build_surface(grid, latest, R_TIP)
    tri = world.triangles
    err = max(dist_to_mesh(p, tri) for p in surf.points.reshape(-1, 3))
    assert err < 1e-9
    assert np.all(surf.method[1:-1, 1:-1] == NORMAL_QUADRIC)  # borders: plane fits
    paths = write_outputs(surf, tmp_path / "plane.stl", report={"ok": True})
    mesh = trimesh.load(paths["stl"], force="mesh")
    assert len(mesh.faces) == 2 * 4 * 5
    assert np.all(mesh.face_normals[:, 2] > 0.99)  # away from the part (up)
    assert trimesh.load(paths["ply"]).vertices.shape == (30, 3)


def test_sphere_cap_within_normal_estimation_bound(tmp_path):
    ball = icosphere(radius=40.0, subdivisions=5, center=(300.0, 0.0, -10.0))
    world = ContactWorld(ball.vertices[ball.faces])
    grid = ScanGrid(
        (285.0, -15.0, 60.0), rows=7, cols=7, pitch_row=5.0, pitch_col=5.0, max_travel=60.0
    )
    latest, _, _ = scan(world, grid, tmp_path)
    surf = build_surface(grid, latest, R_TIP)
    tri = world.triangles
    near = tri[np.linalg.norm(tri.mean(axis=1) - [300, 0, 30], axis=1) < 25]
    errs = np.array([dist_to_mesh(p, near) for p in surf.points.reshape(-1, 3)])
    # interior points (quadric normals) are second-order exact; the tessellation of the
    # icosphere (edge ~1.2 mm on R 40, sagitta ~5 um) is ~1 um; edges use plane fits
    inner = surf.method.reshape(-1) == NORMAL_QUADRIC
    assert errs[inner].max() < 5e-3
    assert errs.max() < 0.05


def test_adaptive_retract_travels_less_than_fixed(tmp_path):
    world, _ = plane_world(tilt=(0.0, 0.0), z0=5.0)
    grid = ScanGrid(
        (280.0, -20.0, 60.0), rows=6, cols=6, pitch_row=6.0, pitch_col=6.0, max_travel=80.0
    )
    _, m_adapt, _ = scan(world, grid, tmp_path, "a")
    _, m_fixed, _ = scan(
        world,
        grid,
        tmp_path,
        "b",
        retract=RetractPolicy(fixed=True),
        cycle=ProbeCycle(double_touch=False),
    )
    assert m_adapt.travelled < 0.5 * m_fixed.travelled
    assert m_adapt.clock < m_fixed.clock


def test_next_approach_height_rules():
    grid = ScanGrid((0.0, 0.0, 50.0), rows=3, cols=3, pitch_row=5.0, pitch_col=5.0)
    h = np.full((3, 3), np.nan)
    pol = RetractPolicy(clearance=2.0, slope_factor=1.0)
    assert next_approach_height(grid, h, (0, 0), None, pol) == 50.0  # nothing known: full
    h[0, 0], h[1, 0] = 10.0, 12.0
    assert next_approach_height(grid, h, (0, 1), (1, 0), pol) == pytest.approx(12 + 2 + 2)
    h[2, 0] = 49.0
    assert next_approach_height(grid, h, (1, 1), (2, 0), pol) == 50.0  # capped at the corner
    assert next_approach_height(grid, h, (1, 1), None, RetractPolicy(fixed=True)) == 50.0


def test_missing_points_leave_holes_not_bad_triangles(tmp_path):
    box = box_mesh(extents=(20.0, 40.0, 10.0), center=(300.0, 0.0, 5.0))
    world = ContactWorld(box.vertices[box.faces])
    grid = ScanGrid(
        (285.0, -10.0, 30.0), rows=6, cols=3, pitch_row=6.0, pitch_col=10.0, max_travel=20.0
    )  # rows 0 and 5 are off the box, and the floor is z = 10
    latest, _, _ = scan(world, grid, tmp_path)
    miss = {p for p, r in latest.items() if r.status == "missing"}
    assert miss == {(0, 0), (0, 1), (0, 2), (5, 0), (5, 1), (5, 2)}
    surf = build_surface(grid, latest, R_TIP)
    assert len(surf.faces) == 2 * 3 * 2
    valid = np.all(np.isfinite(surf.points), axis=2).reshape(-1)
    assert valid[surf.faces].all()
    paths = write_outputs(surf, tmp_path / "box.stl")
    rows = (tmp_path / "box.csv").read_text().splitlines()
    assert rows[0].startswith("row,col,status") and sum(",missing," in r for r in rows) == 6
    for r in rows[1:]:  # a missing point's coordinates are empty cells, an ok one's numbers
        cells = r.split(",")[3:12]
        if ",missing," in r:
            assert cells == [""] * 9, r
        else:
            assert all(np.isfinite(float(c)) for c in cells), r
    assert paths["centres_ply"].exists()


def test_contact_during_travel_recovers(tmp_path):
    world, _ = plane_world(tilt=(0.0, 0.0), z0=0.0)
    post = box_mesh(extents=(3.0, 3.0, 30.0), center=(309.0, 0.0, 15.0))  # between two points
    tri = np.concatenate([world.triangles, post.vertices[post.faces]])
    world = ContactWorld(tri)
    grid = ScanGrid(
        (300.0, 0.0, 45.0), rows=4, cols=1, pitch_row=6.0, pitch_col=6.0, max_travel=60.0
    )
    latest, _, _ = scan(world, grid, tmp_path, cycle=ProbeCycle(double_touch=False))
    assert all(r.status == "ok" for r in latest.values())
    assert any("contact during travel" in r.note for r in latest.values())


def test_journal_resume_gives_identical_outputs(tmp_path):
    ball = icosphere(radius=30.0, subdivisions=5, center=(300.0, 0.0, -5.0))
    world = ContactWorld(ball.vertices[ball.faces])
    grid = ScanGrid((290.0, -10.0, 50.0), rows=5, cols=5, pitch_row=5.0, pitch_col=5.0)
    st = settings_for(grid)
    # uninterrupted
    j1 = Journal.create(tmp_path / "full.journal.jsonl", journal_params(st, {}))
    full = run_scan(FakeMachine(world, [290, -10, 70]), st, j1, R_TIP)
    write_outputs(build_surface(grid, full, R_TIP), tmp_path / "full.stl")
    # interrupted by a lost link after 11 probes (some points done), then resumed
    jp = tmp_path / "part.journal.jsonl"
    j2 = Journal.create(jp, journal_params(st, {}))
    with pytest.raises(LinkLostError):
        run_scan(FakeMachine(world, [290, -10, 70], fail_after_probes=11), st, j2, R_TIP)
    n_before = len(Journal.open(jp).records)
    assert 0 < n_before < 25
    # a crash mid-write leaves half a line: it is dropped, the point measured again
    with open(jp, "a") as f:
        f.write('{"i": 4, "k"')
    j3 = Journal.open(jp)
    assert j3.truncated_tail and len(j3.records) == n_before
    resumed_machine = FakeMachine(world, [250, 40, 90])
    res = run_scan(resumed_machine, ScanSettings.from_params(j3.params), j3, R_TIP)
    assert len(res) == 25
    write_outputs(build_surface(grid, res, R_TIP), tmp_path / "part.stl")
    for ext in ("stl", "ply", "csv"):
        assert (tmp_path / f"full.{ext}").read_bytes() == (tmp_path / f"part.{ext}").read_bytes()
    assert (tmp_path / "full_centres.ply").read_bytes() == (
        tmp_path / "part_centres.ply"
    ).read_bytes()
    # the journal is valid JSON lines, one record per point, nothing measured twice
    lines = jp.read_text().splitlines()
    assert len(lines) == 1 + 25 and all(json.loads(ln) for ln in lines)


def test_journal_errors(tmp_path):
    st = settings_for(ScanGrid((0.0, 0.0, 0.0), 2, 2, 1.0, 1.0))
    p = tmp_path / "j.jsonl"
    Journal.create(p, journal_params(st, {}))
    with pytest.raises(ScanError, match="already exists"):
        Journal.create(p, journal_params(st, {}))
    (tmp_path / "x.jsonl").write_text("hello\n")
    with pytest.raises(ScanError, match="not an aracmm scan journal"):
        Journal.open(tmp_path / "x.jsonl")
    with pytest.raises(ScanError, match="no such journal"):
        Journal.open(tmp_path / "none.jsonl")
    with open(p, "a") as f:
        f.write("{broken}\n")
    with pytest.raises(ScanError, match="line 2 is corrupt"):
        Journal.open(p)


def test_stop_on_miss_and_ctrl_c(tmp_path):
    world, _ = plane_world(tilt=(0.0, 0.0), z0=-100.0)  # far below: every search misses
    grid = ScanGrid((300.0, 0.0, 20.0), rows=3, cols=1, pitch_row=5.0, pitch_col=5.0)
    with pytest.raises(ScanStopped, match="stop-on-miss"):
        scan(world, grid, tmp_path, "m", stop_on_miss=True)
    recs = Journal.open(tmp_path / "m.journal.jsonl").records
    assert [r.status for r in recs] == ["missing"]

    class Interrupting(FakeMachine):
        def probe(self, target, speed):
            if self.probes >= 2:
                raise KeyboardInterrupt
            return super().probe(target, speed)

    world2, _ = plane_world(tilt=(0.0, 0.0), z0=0.0)
    st = settings_for(grid, cycle=ProbeCycle(double_touch=False))
    j = Journal.create(tmp_path / "c.journal.jsonl", journal_params(st, {}))
    m = Interrupting(world2, [300, 0, 40])
    with pytest.raises(ScanStopped, match="resume with aracmm scan --resume"):
        run_scan(m, st, j, R_TIP)
    assert m.stopped == 1 and m.pos[2] >= 20.0  # stopped, then retracted
    assert len(Journal.open(j.path).records) == 2


def test_repeats_statistics_and_spread():
    assert touch_statistics([1.0, 2.0, 4.0]) == {
        "n": 3,
        "mean": pytest.approx(7 / 3),
        "median": 2.0,
        "std": pytest.approx(np.std([1, 2, 4], ddof=1)),
        "range": 3.0,
        "min": 1.0,
        "max": 4.0,
    }
    c = ProbeCycle(repeats=3, statistic="mean")
    assert np.allclose(c.combine(np.array([[0, 0, 1.0], [0, 0, 2], [0, 0, 6]])), [0, 0, 3])


@pytest.mark.parametrize(
    ("kw", "needle"),
    [
        ({"rows": 0}, "--rows must be a positive"),
        ({"pitch_row": -1.0}, "--pitch-row must be a positive"),
        ({"max_travel": 0.0}, "--max-travel"),
        ({"approach": (0.0, 0.0, 0.0)}, "approach direction"),
        ({"row_dir": (1.0, 0.0, 1.0)}, "mutually orthogonal"),
    ],
)
def test_grid_validation(kw, needle):
    base = {"corner": (0.0, 0.0, 0.0), "rows": 2, "cols": 2, "pitch_row": 1.0, "pitch_col": 1.0}
    with pytest.raises(PlanError, match=needle):
        ScanGrid(**{**base, **kw})


def test_serpentine_order_and_faces_orientation():
    g = ScanGrid((0.0, 0.0, 0.0), rows=3, cols=3, pitch_row=1.0, pitch_col=1.0)
    assert g.order() == [(0, 0), (1, 0), (2, 0), (2, 1), (1, 1), (0, 1), (0, 2), (1, 2), (2, 2)]
    ok = np.ones((20, 25), dtype=bool)
    assert len(grid_faces(ok)) == 2 * 19 * 24  # the paper's 912
    # a left-handed grid (columns along -y) is rewound so that normals still face the probe
    pts = np.stack(np.meshgrid(np.arange(3.0), -np.arange(3.0), indexing="ij"), axis=-1)
    pts = np.concatenate([pts, np.zeros((3, 3, 1))], axis=2).reshape(-1, 3)
    f = grid_faces(np.ones((3, 3), bool), col_dir=(0, -1, 0))
    n = np.cross(pts[f[:, 1]] - pts[f[:, 0]], pts[f[:, 2]] - pts[f[:, 0]])
    assert np.all(n[:, 2] > 0)


def test_normals_fall_back_for_sparse_points():
    c = np.full((3, 3, 3), np.nan)
    c[1, 1] = [0, 0, 5.0]
    n, m = estimate_normals(c)
    assert m[1, 1] == 0 and np.allclose(n[1, 1], [0, 0, 1])
    c[0, 1] = [-1, 0, 5.0]
    c[1, 2] = [0, 1, 5.1]
    n, m = estimate_normals(c)
    assert m[1, 1] == 1 and n[1, 1, 2] > 0.99


def test_output_paths():
    p = output_paths("out/scan.stl")
    assert str(p["journal"]) == "out/scan.journal.jsonl" and str(p["csv"]) == "out/scan.csv"


def test_every_machine_satisfies_the_contract():
    """The executor's fake, the dry run's estimate and the arm's machine are all a Machine."""
    from types import SimpleNamespace

    from aracmm.config import load_model
    from aracmm.machine import ArmMachine, EstimatingMachine

    model = load_model()
    world, _ = plane_world()
    assert isinstance(FakeMachine(world, [300.0, 0.0, 50.0]), Machine)
    est = EstimatingMachine(model, np.array([0.0, 0.0, -1.0]), model.kinematics.q_rest, 0.0, 2.0)
    assert isinstance(est, Machine)
    assert isinstance(ArmMachine(SimpleNamespace(model=model)), Machine)
    assert not isinstance(SimpleNamespace(position=lambda: None), Machine)


# -------------------------------------------------------------------------------- journal and cycle


def test_journal_latest_record_of_a_point_wins(tmp_path):
    """A point measured again (a resume re-measures the point that was in progress) has two
    records: the last one counts, in memory, after reopening, and in the surface built."""
    grid = ScanGrid((0.0, 0.0, 20.0), rows=2, cols=2, pitch_row=1.0, pitch_col=1.0)
    st = settings_for(grid)
    j = Journal.create(tmp_path / "j.jsonl", journal_params(st, {}))
    recs = [
        PointRecord(0, 0, "ok", (0.0, 0.0, 1.0)),
        PointRecord(0, 1, "failed", None, note="spread"),
        PointRecord(0, 0, "ok", (0.0, 0.0, 3.0), attempts=2),
        PointRecord(0, 1, "ok", (0.0, 1.0, 2.0)),
        PointRecord(1, 1, "ok", (1.0, 1.0, 2.0)),
        PointRecord(1, 1, "missing", None),
    ]
    for r in recs:
        j.append(r)
    for journal in (j, Journal.open(j.path)):
        latest = journal.latest()
        assert latest == {(0, 0): recs[2], (0, 1): recs[3], (1, 1): recs[5]}
    surf = build_surface(grid, Journal.open(j.path).latest(), R_TIP)
    assert surf.centres[0, 0].tolist() == [0.0, 0.0, 3.0]
    assert surf.status.tolist() == [["ok", "ok"], ["pending", "missing"]]


class ScriptedMachine:
    """A machine whose probe moves return a scripted sequence: a contact (ball centre) or an
    exception to raise; it records the moves asked of it."""

    def __init__(self, script):
        self.script = list(script)
        self.probes: list[tuple[np.ndarray, float]] = []
        self.moves: list[tuple[np.ndarray, float]] = []
        self.recovered = 0

    def probe(self, target, speed):
        self.probes.append((np.asarray(target, float), speed))
        item = self.script.pop(0)
        if isinstance(item, type) and issubclass(item, Exception):
            raise item("scripted")
        return np.asarray(item, dtype=float)

    def move(self, target, speed):
        self.moves.append((np.asarray(target, float), speed))

    def recover(self):
        self.recovered += 1


DOWN = np.array([0.0, 0.0, -1.0])
END = np.array([300.0, 0.0, 0.0])


def test_measure_point_repeats_and_median():
    """Three measuring touches after the search; the centre is their median (not the mean, not
    the search's contact), per coordinate."""
    script = [[300, 0, 10.7], [300.0, 0, 10.0], [300.3, 0, 10.02], [299.9, 0, 10.5]]
    m = ScriptedMachine(script)
    cyc = ProbeCycle(repeats=3, spread_tol=1.0)
    res = measure_point(m, END, DOWN, cyc)
    assert res.status == "ok" and res.attempts == 1 and not m.script
    np.testing.assert_array_equal(res.centre, [300.0, 0.0, 10.02])
    np.testing.assert_array_equal(res.touches, script[1:])
    assert [s for _, s in m.probes] == [cyc.fast_speed] + [cyc.touch_speed] * 3
    # every repeat backs off from the first contact, against the approach, and touches again
    for target, _ in m.moves:
        np.testing.assert_allclose(target, [300, 0, 10.7 + cyc.backoff])
    for target, _ in m.probes[1:]:
        np.testing.assert_allclose(target, [300, 0, 10.7 - cyc.backoff])
    mean = measure_point(
        ScriptedMachine(script), END, DOWN, ProbeCycle(repeats=3, statistic="mean")
    )
    np.testing.assert_allclose(mean.centre, np.mean(script[1:], axis=0))


def test_measure_point_spread_is_rejected_and_retried():
    """Touches 0.5 mm apart along the approach: ok with --spread-tol 0.5 (the bound is
    inclusive), measured again with 0.4, and failed once the retries are used up; a lateral
    spread does not count."""
    wide = [[300, 0, 11.0], [300, 0, 10.0], [300, 0, 10.25], [300, 0, 10.5]]
    tight = [[300, 0, 11.0], [300, 0, 10.0], [300, 0, 10.125], [300, 0, 10.25]]
    res = measure_point(ScriptedMachine(wide), END, DOWN, ProbeCycle(repeats=3, spread_tol=0.5))
    assert res.status == "ok" and res.attempts == 1
    m = ScriptedMachine(wide + tight)
    res = measure_point(m, END, DOWN, ProbeCycle(repeats=3, spread_tol=0.4, retries=1))
    assert res.status == "ok" and res.attempts == 2 and not m.script
    np.testing.assert_array_equal(res.centre, [300, 0, 10.125])
    np.testing.assert_array_equal(res.touches, tight[1:])
    m = ScriptedMachine(wide + wide + wide)
    res = measure_point(m, END, DOWN, ProbeCycle(repeats=3, spread_tol=0.4, retries=2))
    assert res.status == "failed" and res.attempts == 3 and res.centre is None and not m.script
    assert "--spread-tol 0.4 mm after 3 attempts" in res.note
    np.testing.assert_array_equal(res.touches, wide[1:])
    lateral = [[300, 0, 11.0], [300, 0, 10.0], [302, 0, 10.0], [300, -3, 10.0]]
    res = measure_point(ScriptedMachine(lateral), END, DOWN, ProbeCycle(repeats=3, spread_tol=0.01))
    assert res.status == "ok"


def test_measure_point_single_touch_misses_and_early_triggers():
    """A single touch: the search's contact is the first measurement; a lost repeat is skipped;
    a miss is "missing" and an early trigger "failed", both recovered from."""
    m = ScriptedMachine([[300, 0, 10.0], [300, 0, 10.2]])
    res = measure_point(m, END, DOWN, ProbeCycle(double_touch=False, repeats=2))
    assert res.status == "ok" and res.touches.tolist() == [[300, 0, 10.0], [300, 0, 10.2]]
    assert [s for _, s in m.probes] == [5.0, 5.0]  # touch speed, both
    m = ScriptedMachine([[300, 0, 10.0], ProbeMissed, [300, 0, 10.1]])
    res = measure_point(m, END, DOWN, ProbeCycle(repeats=2))
    assert res.status == "ok" and m.recovered == 1 and res.touches.tolist() == [[300, 0, 10.1]]
    m = ScriptedMachine([ProbeMissed])
    res = measure_point(m, END, DOWN, ProbeCycle(), note="kept")
    assert res.status == "missing" and res.note == "kept" and m.recovered == 1
    assert res.touches.shape == (0, 3) and res.centre is None
    assert measure_point(ScriptedMachine([ProbeMissed]), END, DOWN, ProbeCycle()).note == (
        "no contact within --max-travel"
    )
    m = ScriptedMachine([ProbeAlreadyTriggered])
    res = measure_point(m, END, DOWN, ProbeCycle(retries=3))
    assert res.status == "failed" and res.attempts == 1 and m.recovered == 1
    assert "already triggered" in res.note and res.touches.shape == (0, 3)
    # every repeat lost: the point is measured again, then failed
    m = ScriptedMachine([[300, 0, 10.0], ProbeMissed, [300, 0, 10.0], ProbeMissed])
    res = measure_point(m, END, DOWN, ProbeCycle(retries=1))
    assert res.status == "failed" and res.attempts == 2 and len(res.touches) == 0


def test_touch_is_the_second_contact_of_a_double_touch():
    """``touch``: a double touch searches fast, backs off and returns the slow second contact;
    a single touch returns the search's contact at the touch speed."""
    from aracmm.procedures.cycle import touch

    m = ScriptedMachine([[300, 0, 10.4], [300, 0, 10.1]])
    c = touch(m, END, DOWN, ProbeCycle())
    np.testing.assert_array_equal(c, [300, 0, 10.1])
    assert [s for _, s in m.probes] == [30.0, 5.0] and len(m.moves) == 1
    m = ScriptedMachine([[300, 0, 10.4]])
    c = touch(m, END, DOWN, ProbeCycle(double_touch=False))
    np.testing.assert_array_equal(c, [300, 0, 10.4])
    assert [s for _, s in m.probes] == [5.0] and not m.moves


def test_outputs_report_json_and_binary_stl(tmp_path):
    """The report's numpy arrays, numpy scalars and paths become JSON lists, numbers and
    strings; the STL is binary unless ASCII is asked for."""
    world, _ = plane_world()
    grid = ScanGrid((280.0, -20.0, 40.0), rows=3, cols=3, pitch_row=5.0, pitch_col=4.0)
    latest, _, _ = scan(world, grid, tmp_path)
    surf = build_surface(grid, latest, R_TIP)
    report = {"a": np.array([1.5, 2.0]), "n": np.int64(3), "x": np.float64(0.25),
              "p": tmp_path / "x.stl"}  # fmt: skip
    paths = write_outputs(surf, tmp_path / "o.stl", report=report)
    back = json.loads(paths["report"].read_text())
    assert back == {"a": [1.5, 2.0], "n": 3, "x": 0.25, "p": str(tmp_path / "x.stl")}
    n_faces = 2 * 2 * 2
    data = paths["stl"].read_bytes()
    assert len(data) == 84 + 50 * n_faces and int.from_bytes(data[80:84], "little") == n_faces
    paths = write_outputs(surf, tmp_path / "a.stl", ascii_stl=True)
    assert paths["stl"].read_text().startswith("solid ")
    with pytest.raises(TypeError):
        write_outputs(surf, tmp_path / "b.stl", report={"bad": object()})


def test_two_touches_are_checked_for_spread_too():
    two = [[300, 0, 11.0], [300, 0, 10.0], [300, 0, 10.5]]
    res = measure_point(ScriptedMachine(two), END, DOWN, ProbeCycle(repeats=2, spread_tol=0.4))
    assert res.status == "failed" and len(res.touches) == 2
    res = measure_point(ScriptedMachine(two), END, DOWN, ProbeCycle(repeats=2, spread_tol=0.5))
    assert res.status == "ok"
    np.testing.assert_array_equal(res.centre, [300, 0, 10.25])  # the median of two


def test_point_record_defaults_and_round_trip():
    """A record written without the optional fields (an older journal) reads with the
    dataclass's defaults; a full one round-trips through its JSON line."""
    bare = PointRecord.from_dict({"i": 2, "k": 3, "status": "missing", "centre": None})
    assert bare == PointRecord(2, 3, "missing", None, (), 1, 0.0, "")
    assert PointRecord(2, 3, "missing", None) == bare  # the same defaults in the dataclass
    full = PointRecord(1, 0, "ok", (1.0, 2.0, 3.5), ((1.0, 2.0, 3.5),), 2, 0.75, "retried")
    assert PointRecord.from_dict(json.loads(full.to_json())) == full
