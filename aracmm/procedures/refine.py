"""Adaptive refinement of a grid scan (``aracmm scan ... --refine TOL [--budget N]``).

The scan starts from the grid, then adds points where the surface between the measured points
departs from the triangles by more than ``TOL`` mm, round by round, until nothing departs that
much, the budget of added points is spent, or the pitch is halved :data:`LEVELS` times each way.

The lattice. A refined scan lives on the grid's pitch divided by ``s = 2**LEVELS``: the grid's
points are the lattice points whose indices are multiples of ``s``. A cell (a rectangle of the
lattice) is split along the rows (the midpoints of its two edges along them: two new points),
along the columns (two), or both (its centre and four midpoints), those not measured already.
The journal records lattice indices (its header's grid is the lattice, with the refinement's
settings beside it), so a crash loses nothing and ``--resume`` works as for a grid.

Which cells are split. For each measured corner of a cell, a least-squares quadric of the
ball centres' surface around it (the smallest window of the measured neighbourhood that holds
three rows and three columns) gives its second derivatives; the chord of a quadric of Hessian
``H`` along a vector ``d`` (mm) departs from it by ``|d^T H d| / 8`` at its middle. A cell's
error is the largest of these over its measured corners for its two edge directions and both
diagonals; cells above ``TOL`` are split (:func:`_decide` says which way), the largest error
first, while the budget lasts (a cell whose new points do not fit is left as it is). A round
is a function of the records of the points planned in the rounds before it only, so a resumed
scan plans what the uninterrupted one did from the same records.

The surface. Normals as the grid's (:mod:`aracmm.surface`), with the neighbourhood the
smallest window around the point that holds three rows and three columns of measured points
(on an unrefined grid: its 3 x 3 block, the grid's own rule). The triangles: every leaf cell's
measured corners and the measured points on its edges (added by finer neighbours), in order
around it, cut into triangles ear by ear (a convex polygon: no triangle overlaps another, and
no measured point is left out or lies inside a triangle); a leaf without points on its edges
gets the grid's two triangles. Oriented away from the part.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
from numpy.typing import NDArray

from aracmm.errors import AracmmError
from aracmm.machine import Machine
from aracmm.planning import ScanGrid, next_approach_height
from aracmm.procedures.scan_files import Journal, PointRecord, ScanError, ScanSurface
from aracmm.surface import NORMAL_APPROACH, NORMAL_PLANE, NORMAL_QUADRIC, compensate

F64 = NDArray[np.float64]
Point = tuple[int, int]
#: (row, col, rows, cols) in lattice units: the corner with the least indices and the extent
Cell = tuple[int, int, int, int]

#: Halvings of the grid's pitch the refinement may make (in each direction).
LEVELS = 2
#: At most this many rounds: the grid, then each round's splits (a cell is halved along the
#: rows, the columns or both in a round).
ROUNDS = 2 * LEVELS + 1


@dataclass(frozen=True)
class RefineSettings:
    """``tol_mm``: the largest departure of the surface from its triangles that is left as it
    is (mm); ``budget``: at most this many points added to the grid's; ``levels``: halvings of
    the pitch; ``rows`` x ``cols``: the grid the scan starts from."""

    tol_mm: float
    budget: int
    rows: int
    cols: int
    levels: int = LEVELS

    def __post_init__(self) -> None:
        if not (math.isfinite(self.tol_mm) and self.tol_mm > 0):
            raise ScanError(f"--refine must be a positive tolerance in mm, got {self.tol_mm:g}")
        if not 0 <= self.budget <= 1_000_000:
            raise ScanError(f"--budget must be between 0 and 1000000 points, got {self.budget}")
        if not 1 <= self.levels <= 4:
            raise ScanError(f"the refinement's levels must be 1 to 4, got {self.levels}")

    @property
    def step(self) -> int:
        """The grid's pitch in lattice units."""
        return 2**self.levels

    def to_params(self) -> dict[str, Any]:
        return {
            "tol_mm": self.tol_mm,
            "budget": self.budget,
            "rows": self.rows,
            "cols": self.cols,
            "levels": self.levels,
        }

    @classmethod
    def from_params(cls, d: dict[str, Any]) -> RefineSettings:
        return cls(
            float(d["tol_mm"]), int(d["budget"]), int(d["rows"]), int(d["cols"]), int(d["levels"])
        )


def lattice(grid: ScanGrid, levels: int = LEVELS) -> ScanGrid:
    """The refinement's lattice over ``grid``: the same corner and directions, the pitch
    divided by ``2**levels``."""
    s = 2**levels
    return replace(
        grid,
        rows=(grid.rows - 1) * s + 1,
        cols=(grid.cols - 1) * s + 1,
        pitch_row=grid.pitch_row / s,
        pitch_col=grid.pitch_col / s,
    )


def refine_settings(
    settings: Any, tol_mm: float | None, budget: int | None
) -> tuple[Any, RefineSettings | None]:
    """A new scan's settings on the lattice and its refinement (``budget`` default: the grid's
    count of points), or the settings as they are without ``tol_mm``."""
    if tol_mm is None:
        if budget is not None:
            raise ScanError("--budget needs --refine TOL")
        return settings, None
    g = settings.grid
    if g.rows < 2 or g.cols < 2:
        raise ScanError("--refine needs a grid of at least 2 x 2 points")
    ref = RefineSettings(tol_mm, g.n_points if budget is None else budget, g.rows, g.cols)
    return replace(settings, grid=lattice(g, ref.levels)), ref


def refine_from_params(path: Any, d: Any, lat: ScanGrid) -> RefineSettings | None:
    """A journal header's refinement (None: a grid scan), checked against its lattice."""
    if d is None:
        return None
    try:
        ref = RefineSettings.from_params(d)
        s = ref.step
        grid = replace(
            lat,
            rows=ref.rows,
            cols=ref.cols,
            pitch_row=lat.pitch_row * s,
            pitch_col=lat.pitch_col * s,
        )
        ok = lattice(grid, ref.levels) == lat
    except (KeyError, TypeError, ValueError, AracmmError) as exc:
        raise ScanError(f"{path}: line 1 (the header) is damaged: refine {exc}") from None
    if not ok:
        raise ScanError(f"{path}: line 1 (the header) is damaged: the refinement's grid")
    return ref


def planned_count(grid: ScanGrid, refine: RefineSettings | None, latest: dict[Point, Any]) -> int:
    """The points a scan measures: the grid's, or a refined scan's planned so far."""
    if refine is None:
        return grid.n_points
    return len(full_plan(grid, refine, latest).all_points)


def is_complete(grid: ScanGrid, refine: RefineSettings | None, latest: dict[Point, Any]) -> bool:
    """Every point in the journal, ok or missing (a refined scan: no level left to plan)."""
    done = {p for p, r in latest.items() if r.status in ("ok", "missing")}
    if refine is None:
        return len(done) == grid.n_points
    plan = full_plan(grid, refine, latest)
    last = len(plan.points) == ROUNDS or not plan.points[-1]
    return set(plan.all_points) <= done and last


def report_part(grid: ScanGrid, refine: RefineSettings, plan: Plan) -> dict[str, Any]:
    """The report's ``refine`` entry."""
    return {
        **refine.to_params(),
        "lattice_pitch_mm": [grid.pitch_row, grid.pitch_col],
        "added_per_round": [len(p) for p in plan.points[1:]],
        "cells_split_per_round": [len(c) for c in plan.split[1:]],
    }


# -------------------------------------------------------------------------------- local fits


def _axes(grid: ScanGrid) -> F64:
    r = np.asarray(grid.row_dir, dtype=float)
    r = r / np.linalg.norm(r)
    up = -grid.approach_unit
    return np.stack([r, np.cross(up, r), up])


def _fit(
    centres: F64, valid: NDArray[np.bool_], p: Point, wi: int, wk: int, axes: F64
) -> tuple[int, F64, int, int]:
    """The fit of the measured points within ``wi`` rows and ``wk`` columns (lattice units)
    of ``p``: (method, coefficients, distinct rows, distinct columns) with method 2 (quadric
    ``a + b u + c v + d u^2 + e u v + f v^2``), 1 (plane ``a + b u + c v``) or -1 (too few rows
    and columns for either)."""
    i, k = p
    rows, cols = valid.shape
    i0, i1, k0, k1 = max(0, i - wi), min(rows, i + wi + 1), max(0, k - wk), min(cols, k + wk + 1)
    ok = valid[i0:i1, k0:k1]
    ii, kk = np.nonzero(ok)
    blk = centres[i0:i1, k0:k1][ok]
    local = (blk - centres[i, k]) @ axes.T
    u, v, h = local[:, 0], local[:, 1], local[:, 2]
    n_rows, n_cols = len(set(ii.tolist())), len(set(kk.tolist()))
    if n_rows >= 3 and n_cols >= 3 and len(blk) >= 6:
        a = np.column_stack([np.ones_like(u), u, v, u * u, u * v, v * v])
        return NORMAL_QUADRIC, np.linalg.lstsq(a, h, rcond=None)[0], n_rows, n_cols
    if n_rows >= 2 and n_cols >= 2 and len(blk) >= 3:
        a = np.column_stack([np.ones_like(u), u, v])
        return NORMAL_PLANE, np.linalg.lstsq(a, h, rcond=None)[0], n_rows, n_cols
    return -1, np.zeros(0), n_rows, n_cols


def _smallest_quadric(
    centres: F64, valid: NDArray[np.bool_], p: Point, w_min: int, w_max: int, axes: F64
) -> tuple[int, F64]:
    """The fit over the smallest window that holds a quadric: from ``w_min`` lattice units
    each way, the rows' and the columns' reach doubled (each while it has fewer than three)
    up to ``w_max``; else the plane (or nothing) of the largest window."""
    wi = wk = w_min
    while True:
        method, coef, n_rows, n_cols = _fit(centres, valid, p, wi, wk, axes)
        if method == NORMAL_QUADRIC or (wi >= w_max and wk >= w_max):
            return method, coef
        grow_i = (n_rows < 3 or n_cols >= 3) and wi < w_max
        grow_k = (n_cols < 3 or n_rows >= 3) and wk < w_max
        if not (grow_i or grow_k):  # what lacks cannot grow: widen the other way
            grow_i, grow_k = wi < w_max, wk < w_max
        wi = min(2 * wi, w_max) if grow_i else wi
        wk = min(2 * wk, w_max) if grow_k else wk


# -------------------------------------------------------------------------------- the plan


@dataclass(frozen=True)
class Plan:
    """The points of each round in measuring order (round 0: the grid) and the cells split
    in each round, with how (``(cell, along_rows, along_cols)``)."""

    points: list[list[Point]]
    split: list[list[tuple[Cell, bool, bool]]]

    @property
    def all_points(self) -> list[Point]:
        return [p for level in self.points for p in level]


def _serpentine(points: set[Point]) -> list[Point]:
    """``points`` column by column, every other column (of those present) reversed."""
    cols = sorted({k for _, k in points})
    parity = {k: n % 2 for n, k in enumerate(cols)}
    return sorted(points, key=lambda p: (p[1], -p[0] if parity[p[1]] else p[0]))


def _chord(coef: F64, du: float, dv: float) -> float:
    """The largest departure (mm) of the quadric ``coef`` from the chords of a ``du`` x ``dv``
    mm cell: its two edge directions and both diagonals."""
    d, e, f = coef[3], coef[4], coef[5]
    return max(
        abs(d * x * x + e * x * y + f * y * y) / 4.0
        for x, y in ((du, 0.0), (0.0, dv), (du, dv), (du, -dv))
    )


def _decide(
    cell: Cell, fits: list[F64], grid: ScanGrid, tol: float
) -> tuple[float, bool, bool] | None:
    """How to split a cell: (its error, along rows, along columns), or None to leave it. A
    direction is split when halving it alone takes a quarter or more off the error (the
    surface bends that way); of two such, one alone when that brings the cell within ``tol``
    (two new points instead of five); both when neither alone helps (a twist), and not at all
    when the only way left would not help."""
    _, _, ni, nk = cell
    du, dv = ni * grid.pitch_row, nk * grid.pitch_col
    err = max((_chord(c, du, dv) for c in fits), default=0.0)
    if err <= tol:
        return None
    half_i = max(_chord(c, du / 2, dv) for c in fits) if ni > 1 else err
    half_k = max(_chord(c, du, dv / 2) for c in fits) if nk > 1 else err
    helps_i, helps_k = half_i <= 0.75 * err, half_k <= 0.75 * err
    if helps_i and helps_k:
        if min(half_i, half_k) <= tol:
            return (err, True, False) if half_i <= half_k else (err, False, True)
        return err, True, True
    if helps_i or helps_k:
        return err, helps_i, helps_k
    if ni > 1 and nk > 1:
        return err, True, True
    return None  # the way it could be split would not help


def _new_points(cell: Cell, along_i: bool, along_k: bool) -> set[Point]:
    i, k, ni, nk = cell
    hi, hk = ni // 2, nk // 2
    if along_i and along_k:
        return {(i + hi, k), (i, k + hk), (i + hi, k + hk), (i + ni, k + hk), (i + hi, k + nk)}
    if along_i:
        return {(i + hi, k), (i + hi, k + nk)}
    return {(i, k + hk), (i + ni, k + hk)}


def _children(cell: Cell, along_i: bool, along_k: bool) -> list[Cell]:
    i, k, ni, nk = cell
    si, sk = (ni // 2 if along_i else ni), (nk // 2 if along_k else nk)
    return [(i + a, k + b, si, sk) for a in range(0, ni, si) for b in range(0, nk, sk)]


def _grid_cells(grid: ScanGrid, step: int) -> list[Cell]:
    return [
        (i, k, step, step)
        for i in range(0, grid.rows - 1, step)
        for k in range(0, grid.cols - 1, step)
    ]


def plan_level(
    grid: ScanGrid,
    refine: RefineSettings,
    latest: dict[Point, PointRecord],
    plan: Plan,
) -> tuple[list[Point], list[tuple[Cell, bool, bool]]]:
    """The points and split cells of the next round, from the records of the points planned
    so far (every one of them measured): nothing measured later changes it."""
    step = refine.step
    if not plan.points:
        pts = {(i, k) for i in range(0, grid.rows, step) for k in range(0, grid.cols, step)}
        return _serpentine(pts), []
    cells = (
        _grid_cells(grid, step)
        if len(plan.points) == 1
        else [ch for c, a, b in plan.split[-1] for ch in _children(c, a, b)]
    )
    planned = set(plan.all_points)
    centres, valid = _centres(grid, {p: r for p, r in latest.items() if p in planned})
    axes = _axes(grid)
    remaining = refine.budget - (len(planned) - len(plan.points[0]))
    fits: dict[Point, F64 | None] = {}
    scored = []
    for c in cells:
        i, k, ni, nk = c
        if ni == 1 and nk == 1:
            continue
        corners = [(i, k), (i + ni, k), (i, k + nk), (i + ni, k + nk)]
        if sum(bool(valid[p]) for p in corners) < 3:
            continue
        for p in corners:
            if p not in fits and valid[p]:
                m, coef = _smallest_quadric(centres, valid, p, min(ni, nk), step, axes)
                fits[p] = coef if m == NORMAL_QUADRIC else None
        got = [f for p in corners if (f := fits.get(p)) is not None]
        how = _decide(c, got, grid, refine.tol_mm)
        if how is not None:
            scored.append((-how[0], i, k, c, how[1], how[2]))
    scored.sort()
    new: set[Point] = set()
    split: list[tuple[Cell, bool, bool]] = []
    for _, _, _, c, along_i, along_k in scored:
        add = _new_points(c, along_i, along_k) - planned - new
        if len(add) > remaining:
            continue
        remaining -= len(add)
        new |= add
        split.append((c, along_i, along_k))
    return _serpentine(new), sorted(split)


def _centres(grid: ScanGrid, latest: dict[Point, PointRecord]) -> tuple[F64, NDArray[np.bool_]]:
    centres = np.full((grid.rows, grid.cols, 3), np.nan)
    for (i, k), r in latest.items():
        if r.status == "ok" and r.centre is not None:
            centres[i, k] = r.centre
    return centres, np.all(np.isfinite(centres), axis=2)


def full_plan(grid: ScanGrid, refine: RefineSettings, latest: dict[Point, PointRecord]) -> Plan:
    """Every level's points and splits as far as the records reach: a level is planned only
    once every point of the levels before it is measured (ok or missing)."""
    plan = Plan([], [])
    done = {p for p, r in latest.items() if r.status in ("ok", "missing")}
    for _ in range(ROUNDS):
        if not set(plan.all_points) <= done:
            break
        pts, split = plan_level(grid, refine, latest, plan)
        plan = Plan([*plan.points, pts], [*plan.split, split])
        if not pts:
            break
    return plan


# -------------------------------------------------------------------------------- executor


def run_refine(
    machine: Machine,
    settings: Any,
    refine: RefineSettings,
    journal: Journal,
    tip_radius: float,
    progress: Callable[[Any], None] | None = None,
) -> dict[Point, PointRecord]:
    """Measure the grid, then each round's added points (every point in the journal before
    the next motion), skipping what the journal holds; the latest record per point.
    ``progress`` gets a :class:`~aracmm.procedures.scan.ScanProgress` of the points planned
    so far. Travel as the grid scan's (:func:`~aracmm.procedures.scan.run_scan`), each
    approach's start height from the measured neighbours on the point's own spacing
    (:func:`_start_height`), and hops longer than a cell's diagonal of the grid made in
    straight lines above what was measured near the way (:func:`_over`). Ctrl-C stops the
    arm, retracts and raises ``ScanStopped``."""
    from aracmm.procedures import scan as S

    grid: ScanGrid = settings.grid
    a = grid.approach_unit
    starts, ends = grid.starts(), grid.ends()
    latest = journal.latest()
    done = {p for p, r in latest.items() if r.status in ("ok", "missing")}
    heights = np.full((grid.rows, grid.cols), np.nan)
    for p, r in latest.items():
        if r.status == "ok" and r.centre is not None:
            heights[p] = float(np.asarray(r.centre) @ (-a))
    hop_limit = 1.01 * math.hypot(grid.pitch_row, grid.pitch_col) * refine.step
    clear = settings.retract.clearance
    t0, m0 = time.monotonic(), machine.elapsed_s()
    plan = Plan([], [])
    try:
        for level in range(ROUNDS):
            pts, split = plan_level(grid, refine, latest, plan)
            plan = Plan([*plan.points, pts], [*plan.split, split])
            total = len(plan.all_points)
            before: Point | None = None
            for p in pts:
                if p in done:
                    before = p
                    continue
                h = _start_height(grid, heights, p, before, refine.step, settings, tip_radius)
                start = S._at_height(grid, starts[p], h)
                over = None
                if level:
                    over = (hop_limit, _over(grid, heights, p, before, clear, refine.step))
                rec = S.measure_at(
                    machine, settings, journal, p, start, ends[p], (len(done), total), over=over
                )
                latest[p] = rec
                if rec.status == "ok" and rec.centre is not None:
                    heights[p] = float(np.asarray(rec.centre) @ (-a))
                done.add(p)
                before = p
                if progress is not None:
                    progress(
                        S.ScanProgress(
                            len(done), total, machine.elapsed_s() - m0, time.monotonic() - t0
                        )
                    )
                if rec.status == "missing" and settings.stop_on_miss:
                    raise S.ScanStopped(
                        f"no contact at lattice point row {p[0]} col {p[1]} within --max-travel;"
                        f" stopped (--stop-on-miss). {len(done)} points are in {journal.path}"
                    )
            if not pts:
                break
        here = machine.position()
        machine.move(S._at_height(grid, here, grid.corner_height), settings.travel_speed)
    except KeyboardInterrupt:
        raise S.stopped(machine, settings, f"{len(done)} points", journal) from None
    return latest


def _over(
    grid: ScanGrid, heights: F64, p: Point, before: Point | None, clear: float, step: int
) -> float:
    """The height (mm, ball centre, along -approach) to hop over at from ``before`` to ``p``:
    ``clear`` above every height measured within a grid pitch of the way (in the plane; on a
    part whose chords between measured points sag less than ``clear``, nothing in between is
    higher); the corner's height with nothing measured there or no point before."""
    ii, kk = np.nonzero(np.isfinite(heights))
    if before is None or len(ii) == 0:
        return grid.corner_height
    xy = np.column_stack([ii * grid.pitch_row, kk * grid.pitch_col])
    a = np.array([before[0] * grid.pitch_row, before[1] * grid.pitch_col])
    b = np.array([p[0] * grid.pitch_row, p[1] * grid.pitch_col])
    d = b - a
    t = np.clip((xy - a) @ d / max(float(d @ d), 1e-12), 0.0, 1.0)
    dist = np.linalg.norm(xy - (a + t[:, None] * d), axis=1)
    near = dist <= step * max(grid.pitch_row, grid.pitch_col)
    if not near.any():
        return grid.corner_height
    return min(grid.corner_height, float(heights[ii[near], kk[near]].max()) + clear)


def _spacing(n: int, step: int) -> int:
    """The largest power of two up to ``step`` that divides the lattice index ``n``."""
    return step if n == 0 else min(step, n & -n)


def _start_height(
    grid: ScanGrid,
    heights: F64,
    p: Point,
    before: Point | None,
    step: int,
    settings: Any,
    tip_radius: float,
) -> float:
    """:func:`~aracmm.planning.next_approach_height` on the sub-lattice of the point's own
    spacing (its neighbours there are the corners of the cell it splits, measured), with the
    point before when that lies on the same sub-lattice."""
    ti, tk = _spacing(p[0], step), _spacing(p[1], step)
    sub = replace(grid, rows=(grid.rows - 1) // ti + 1, cols=(grid.cols - 1) // tk + 1)
    prev = None
    if before is not None and before[0] % ti == 0 and before[1] % tk == 0:
        prev = (before[0] // ti, before[1] // tk)
    view = heights[::ti, ::tk]
    return next_approach_height(
        sub, view, (p[0] // ti, p[1] // tk), prev, settings.retract, tip_radius
    )


# -------------------------------------------------------------------------------- surface


def _polygon(cell: Cell, valid: NDArray[np.bool_]) -> list[Point]:
    """The measured lattice points on the cell's boundary, counter-clockwise in (row, col)."""
    i, k, ni, nk = cell
    walk = (
        [(i + d, k) for d in range(ni)]
        + [(i + ni, k + d) for d in range(nk)]
        + [(i + ni - d, k + nk) for d in range(ni)]
        + [(i, k + nk - d) for d in range(nk)]
    )
    return [p for p in walk if valid[p]]


def _ears(poly: list[Point]) -> list[tuple[Point, Point, Point]]:
    """A convex polygon (counter-clockwise, collinear points allowed) cut into triangles of
    positive area, ear by ear."""
    out = []
    poly = list(poly)
    while len(poly) >= 3:
        n = len(poly)
        for j in range(n):
            p0, p1, p2 = poly[j - 1], poly[j], poly[(j + 1) % n]
            if (p1[0] - p0[0]) * (p2[1] - p0[1]) - (p1[1] - p0[1]) * (p2[0] - p0[0]) > 0:
                out.append((p0, p1, p2))
                del poly[j]
                break
        else:
            break  # what is left is collinear
    return out


def leaf_cells(grid: ScanGrid, refine: RefineSettings, plan: Plan) -> list[Cell]:
    """The cells of the plan that were not split, the grid's cells' order (column by column)
    within each round's."""
    cells = set(_grid_cells(grid, refine.step))
    for level in plan.split:
        for c, along_i, along_k in level:
            cells.discard(c)
            cells |= set(_children(c, along_i, along_k))
    return sorted(cells, key=lambda c: (-c[2] * c[3], c[1], c[0]))


def refined_faces(
    grid: ScanGrid, refine: RefineSettings, plan: Plan, valid: NDArray[np.bool_]
) -> NDArray[np.int64]:
    """``(F, 3)`` vertex indices into the flattened lattice (index ``i * cols + k``): see the
    module docstring."""
    r = np.asarray(grid.row_dir, dtype=float)
    c = np.asarray(grid.col_dir, dtype=float)
    flip = float(np.cross(r, c) @ (-grid.approach_unit)) < 0.0
    cols = grid.cols
    faces: list[tuple[int, int, int]] = []
    for cell in leaf_cells(grid, refine, plan):
        i, k, ni, nk = cell
        poly = _polygon(cell, valid)
        if poly == [(i, k), (i + ni, k), (i + ni, k + nk), (i, k + nk)]:
            # the grid's two triangles (aracmm.surface.grid_faces), counter-clockwise as _ears'
            q, qr, qrc, qc = (i + ni, k + nk), (i, k + nk), (i, k), (i + ni, k)
            tris = [(q, qr, qrc), (q, qrc, qc)]
        else:
            tris = _ears(poly)
        for a, b, d in tris:
            if flip:
                b, d = d, b
            faces.append((a[0] * cols + a[1], b[0] * cols + b[1], d[0] * cols + d[1]))
    return np.array(faces, dtype=np.int64).reshape(-1, 3)


def refined_surface(
    grid: ScanGrid, refine: RefineSettings, latest: dict[Point, PointRecord], tip_radius: float
) -> tuple[ScanSurface, Plan]:
    """The refined scan as arrays over the lattice (NaN where not measured; status "skipped"
    for lattice points the plan did not measure, "pending" for planned points not measured
    yet) and its plan."""
    plan = full_plan(grid, refine, latest)
    centres, valid = _centres(grid, latest)
    status = np.full((grid.rows, grid.cols), "skipped", dtype="<U8")
    for p in plan.all_points:
        status[p] = "pending"
    for p, rec in latest.items():
        status[p] = rec.status
    axes = _axes(grid)
    up = axes[2]
    normals = np.full(centres.shape, np.nan)
    method = np.full((grid.rows, grid.cols), -1, dtype=np.int8)
    for p in zip(*np.nonzero(valid), strict=True):
        m, coef = _smallest_quadric(centres, valid, p, 1, refine.step, axes)
        if m < 0:
            normals[p], method[p] = up, NORMAL_APPROACH
            continue
        n = np.array([-coef[1], -coef[2], 1.0]) @ axes
        normals[p], method[p] = n / np.linalg.norm(n), m
    points = compensate(centres, normals, tip_radius)
    faces = refined_faces(grid, refine, plan, np.all(np.isfinite(points), axis=2))
    return ScanSurface(centres, normals, points, method, faces, status), plan
