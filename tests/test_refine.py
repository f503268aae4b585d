"""Adaptive refinement (``aracmm scan --refine TOL``): the plan, the triangulation, the journal.

The plan and the surface are pure functions of the records, so most of this runs without an
arm: records of an analytic surface are made on the lattice, round after round, as the
executor would measure them. One small scan on the simulator checks the command end to end,
with an interruption in the middle of the refinement and a resume (the records before it kept
as they were, the same points planned and measured after it).
"""

from __future__ import annotations

import json
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from aracmm.cli import main_group
from aracmm.planning import ScanGrid
from aracmm.procedures import refine as R
from aracmm.procedures.scan_files import Journal, PointRecord, ScanError, build_surface

GRID = ScanGrid((0.0, 0.0, 50.0), 5, 6, 12.0, 12.0, max_travel=40.0)
LAT = R.lattice(GRID)


def measure(fn, latest: dict, missing: frozenset = frozenset()) -> dict:
    """Records of every planned point not yet measured, on the surface ``z = fn(x, y)``."""
    starts = LAT.starts()
    for _ in range(R.ROUNDS + 1):
        plan = R.full_plan(LAT, REF, latest)
        new = [p for p in plan.all_points if p not in latest]
        if not new:
            return latest
        for p in new:
            x, y, _ = starts[p]
            st = "missing" if p in missing else "ok"
            c = None if p in missing else (float(x), float(y), float(fn(x, y)))
            latest[p] = PointRecord(p[0], p[1], st, c)
    raise AssertionError("the plan did not settle")


REF = R.RefineSettings(0.02, 200, GRID.rows, GRID.cols)


def bump(x: float, y: float) -> float:
    """Curved along the rows near x = 10 mm, flat along the columns."""
    return 10.0 + 4.0 * np.exp(-(((x - 10.0) / 6.0) ** 2))


def check_triangulation(faces: np.ndarray, valid: np.ndarray, full: bool) -> None:
    """Faces over the flattened lattice: every measured point used, every triangle of positive
    area and wound the same way in the (row, col) plane, every edge in at most two triangles
    (and, for a full grid, the triangles' areas sum to the grid's rectangle: no overlap, no
    gap)."""
    cols = valid.shape[1]
    ij = np.stack(np.divmod(faces, cols), axis=-1).astype(float)  # (F, 3, 2)
    e1, e2 = ij[:, 1] - ij[:, 0], ij[:, 2] - ij[:, 0]
    area2 = e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]
    assert np.all(area2 > 0)  # GRID's row x col faces up: counter-clockwise in (row, col)
    used = set(faces.ravel().tolist())
    assert used == set(np.flatnonzero(valid.ravel()).tolist())
    edges = Counter(
        tuple(sorted(e)) for f in faces.tolist() for e in ((f[0], f[1]), (f[1], f[2]), (f[2], f[0]))
    )
    assert max(edges.values()) <= 2
    if full:
        assert area2.sum() / 2 == pytest.approx((valid.shape[0] - 1) * (cols - 1))
        # an edge used once lies on the rectangle's border
        for e, n in edges.items():
            if n == 1:
                (i0, k0), (i1, k1) = divmod(e[0], cols), divmod(e[1], cols)
                on = {i0, i1} <= {0, valid.shape[0] - 1} and i0 == i1
                on |= {k0, k1} <= {0, cols - 1} and k0 == k1
                assert on, e


def test_refines_where_the_surface_bends_along_the_bend_only() -> None:
    latest = measure(bump, {})
    plan = R.full_plan(LAT, REF, latest)
    added = [p for level in plan.points[1:] for p in level]
    assert 0 < len(added) <= REF.budget
    # split along the rows only: no added point off the grid's columns, all near the bend
    assert all(k % REF.step == 0 for _, k in added)
    assert all(abs(LAT.starts()[p][0] - 10.0) < 30.0 for p in added)
    surf, _ = R.refined_surface(LAT, REF, latest, 2.0)
    valid = np.all(np.isfinite(surf.points), axis=2)
    check_triangulation(surf.faces, valid, full=True)
    assert (surf.status != "skipped").sum() == len(plan.all_points)


def test_the_triangles_follow_the_surface_closer_than_the_grids() -> None:
    """Linear interpolation over the refined triangles departs from the true surface less
    than over the grid's, at the points of the lattice inside every triangle."""
    latest = measure(bump, {})
    surf, _ = R.refined_surface(LAT, REF, latest, 0.0)

    def worst(faces: np.ndarray, pts: np.ndarray) -> float:
        xy = np.array([[x, y] for x in np.arange(0, 48.1, 0.75) for y in np.arange(0, 60.1, 3)])
        out = 0.0
        for f in faces:
            t = pts[f]
            m = np.column_stack([t[1, :2] - t[0, :2], t[2, :2] - t[0, :2]])
            w = np.linalg.solve(m, (xy - t[0, :2]).T).T
            inside = (w >= -1e-9).all(axis=1) & (w.sum(axis=1) <= 1 + 1e-9)
            z = t[0, 2] + w[inside] @ (t[1:, 2] - t[0, 2])
            truth = np.array([bump(x, y) for x, y in xy[inside]])
            out = max(out, float(np.abs(z - truth).max(initial=0.0)))
        return out

    grid_only = {p: r for p, r in latest.items() if p[0] % 4 == 0 and p[1] % 4 == 0}
    coarse = build_surface(
        GRID, {(i // 4, k // 4): r for (i, k), r in grid_only.items()}, tip_radius=0.0
    )
    refined = worst(surf.faces, surf.points.reshape(-1, 3))
    # (at the lattice's 3 mm the bump's chords still sag 0.25 mm: the levels, not TOL, limit)
    assert refined < 0.25 * worst(coarse.faces, coarse.points.reshape(-1, 3))


def test_without_refinement_the_outputs_are_the_grids() -> None:
    """A tolerance nothing exceeds: the same normals, points and triangles as the grid scan."""
    latest = measure(bump, {})
    big = R.RefineSettings(1e3, 200, GRID.rows, GRID.cols)
    grid_recs = {p: r for p, r in latest.items() if p[0] % 4 == 0 and p[1] % 4 == 0}
    surf, plan = R.refined_surface(LAT, big, grid_recs, 2.0)
    assert [len(x) for x in plan.points] == [30, 0]
    coarse = build_surface(GRID, {(i // 4, k // 4): r for (i, k), r in grid_recs.items()}, 2.0)
    valid = np.all(np.isfinite(surf.points), axis=2)
    assert np.array_equal(surf.points[valid], coarse.points.reshape(-1, 3))
    remap = np.cumsum(valid.ravel()) - 1
    assert np.array_equal(remap[surf.faces], coarse.faces)


def test_missing_points_and_later_records_do_not_break_the_plan() -> None:
    first = measure(bump, {})
    plan = R.full_plan(LAT, REF, first)
    gone = frozenset(plan.points[1][:3])
    latest = measure(bump, {}, missing=gone)
    surf, plan2 = R.refined_surface(LAT, REF, latest, 2.0)
    assert plan2.points[:2] == plan.points[:2]  # a miss changes only what comes after it
    valid = np.all(np.isfinite(surf.points), axis=2)
    assert not valid[tuple(np.array(sorted(gone)).T)].any()
    check_triangulation(surf.faces, valid, full=False)
    # records of points no round planned change nothing (a plan reads its rounds' points only)
    extra = dict(latest)
    extra[(1, 1)] = PointRecord(1, 1, "ok", (3.0, 3.0, 99.0))
    assert R.full_plan(LAT, REF, extra) == plan2


def test_budget_caps_the_added_points() -> None:
    small = R.RefineSettings(0.02, 7, GRID.rows, GRID.cols)
    latest: dict = {}
    for _ in range(R.ROUNDS + 1):
        plan = R.full_plan(LAT, small, latest)
        for p in plan.all_points:
            x, y, _ = LAT.starts()[p]
            latest.setdefault(p, PointRecord(p[0], p[1], "ok", (float(x), float(y), bump(x, y))))
    assert len(R.full_plan(LAT, small, latest).all_points) - 30 <= 7


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [({"tol_mm": 0.0}, "--refine"), ({"budget": -1}, "--budget"), ({"levels": 9}, "levels")],
)
def test_bad_settings_are_one_clear_error(kwargs: dict, message: str) -> None:
    args = {"tol_mm": 0.05, "budget": 10, "rows": 3, "cols": 3, **kwargs}
    with pytest.raises(ScanError, match=message):
        R.RefineSettings(**args)


def run(*args: str):
    r = CliRunner().invoke(main_group, list(args))
    return r.exit_code, r.stdout, r.stderr


SCAN = ["scan", "--corner", "263", "-40", "40", "--rows", "3", "--cols", "3", "--pitch", "12",
        "--max-travel", "40", "--refine", "0.03", "--budget", "8",
        "--port", "sim://?world=wing&errors=ideal"]  # fmt: skip


def test_refined_scan_on_the_simulator_resumes_after_a_crash(tmp_path: Path) -> None:
    code, out, err = run(*SCAN, "-o", str(tmp_path / "full.stl"), "--json")
    assert code == 0, err
    summary = json.loads(out)
    report = json.loads((tmp_path / "full.report.json").read_text())
    assert report["refine"]["tol_mm"] == 0.03
    added = sum(report["refine"]["added_per_round"])
    assert 0 < added <= 8 and summary["points"] == 9 + added == summary["ok"]
    lines = (tmp_path / "full.journal.jsonl").read_text().splitlines()
    assert len(lines) == 1 + 9 + added
    # a crash in the middle of the refinement: the journal holds what was measured until then
    part = tmp_path / "part.journal.jsonl"
    part.write_text("\n".join(lines[: 1 + 9 + added // 2]) + "\n")
    code, out, err = run("scan", "--resume", str(part), "--json")
    assert code == 0, err
    done = part.read_text().splitlines()
    assert done[: 1 + 9 + added // 2] == lines[: 1 + 9 + added // 2]  # nothing lost or redone
    assert len(done) == len(lines)
    # the points measured again after the resume are the same points, measured again: equal
    # to the arm's step resolution (the arm arrives from elsewhere), so the same triangles
    full = {(r["i"], r["k"]): r["centre"] for r in map(json.loads, lines[1:])}
    again = {(r["i"], r["k"]): r["centre"] for r in map(json.loads, done[1:])}
    assert max(np.abs(np.subtract(full[p], again[p])).max() for p in full) < 0.05
    rep2 = json.loads((tmp_path / "part.report.json").read_text())
    assert rep2["triangles"] == report["triangles"] and rep2["refine"] == report["refine"]
    assert Journal.open(part, writable=False).params["refine"]["budget"] == 8
    code, _, err = run("scan", "--resume", str(part), "--refine", "0.1")
    assert code == 2 and "come from the journal" in err
