"""What to measure and in which order: scan grids, adaptive retract heights, probe cycles.

Pure math, no I/O. Lengths in mm, speeds in mm/s.

A grid scan (the paper's): the corner is the first point Q(0, 0) and its height is where every
approach of the naive plan starts; row index i steps along ``row_dir`` (default +x) by
``pitch_row``, column index k along ``col_dir`` (default +y) by ``pitch_col``. The probe
approaches along ``approach`` (default straight down) and searches ``max_travel`` past the
corner's height before a point counts as "no contact". "Height" below is the coordinate along
``-approach`` (z for a downward approach).

Order: column by column (the paper's Fig. 4), serpentine by default (every other column runs
backwards, so the probe never flies back across the part).

Retract: between points the probe rises only as far as it must: to the highest surface measured
so far near the path and the next point, plus a clearance and a slope allowance, never above
the corner's height (see :func:`next_approach_height`).
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from aracmm.errors import PlanError

F64 = NDArray[np.float64]


def _unit(v: ArrayLike, what: str) -> F64:
    a = np.asarray(v, dtype=float).reshape(3)
    n = float(np.linalg.norm(a))
    if not math.isfinite(n) or n < 1e-9:
        raise PlanError(f"{what} must be a finite non-zero vector, got {a.tolist()}")
    return a / n


@dataclass(frozen=True)
class ScanGrid:
    """A rows x cols grid of probe points (see the module docstring)."""

    corner: tuple[float, float, float]
    rows: int
    cols: int
    pitch_row: float
    pitch_col: float
    max_travel: float = 30.0
    row_dir: tuple[float, float, float] = (1.0, 0.0, 0.0)
    col_dir: tuple[float, float, float] = (0.0, 1.0, 0.0)
    approach: tuple[float, float, float] = (0.0, 0.0, -1.0)
    serpentine: bool = True

    def __post_init__(self) -> None:
        v: float
        if not all(math.isfinite(c) for c in self.corner):
            raise PlanError("--corner must be three finite numbers (mm)")
        for name, n in (("--rows", self.rows), ("--cols", self.cols)):
            if not isinstance(n, int) or isinstance(n, bool) or n < 1:
                raise PlanError(f"{name} must be a positive whole number, got {n}")
        for name, v in (("--pitch-row", self.pitch_row), ("--pitch-col", self.pitch_col)):
            if not math.isfinite(v) or v <= 0:
                raise PlanError(f"{name} must be a positive length in mm, got {v:g}")
        if not math.isfinite(self.max_travel) or self.max_travel <= 0:
            raise PlanError(
                f"--max-travel must be a positive length in mm, got {self.max_travel:g}"
            )
        a = _unit(self.approach, "the approach direction")
        r = _unit(self.row_dir, "the row direction")
        c = _unit(self.col_dir, "the column direction")
        if abs(r @ c) > 1e-9 or abs(r @ a) > 1e-9 or abs(c @ a) > 1e-9:
            raise PlanError("row, column and approach directions must be mutually orthogonal")

    @property
    def approach_unit(self) -> F64:
        return _unit(self.approach, "the approach direction")

    @property
    def n_points(self) -> int:
        return self.rows * self.cols

    def starts(self) -> F64:
        """``(rows, cols, 3)``: each point at the corner's height (where naive approaches start)."""
        r = _unit(self.row_dir, "row")
        c = _unit(self.col_dir, "col")
        i = np.arange(self.rows)[:, None, None]
        k = np.arange(self.cols)[None, :, None]
        return np.asarray(self.corner) + i * self.pitch_row * r + k * self.pitch_col * c

    def ends(self) -> F64:
        """``(rows, cols, 3)``: where each search ends (``max_travel`` past the corner height)."""
        return self.starts() + self.max_travel * self.approach_unit

    def order(self) -> list[tuple[int, int]]:
        """The measuring order: column by column, serpentine unless disabled."""
        out: list[tuple[int, int]] = []
        for k in range(self.cols):
            rows = range(self.rows)
            if self.serpentine and k % 2 == 1:
                rows = range(self.rows - 1, -1, -1)
            out.extend((i, k) for i in rows)
        return out

    def height(self, p: ArrayLike) -> F64:
        """Height of points along ``-approach`` (mm)."""
        return np.asarray(p, dtype=float) @ (-self.approach_unit)

    @property
    def corner_height(self) -> float:
        return float(self.height(np.asarray(self.corner)))


@dataclass(frozen=True)
class RetractPolicy:
    """How far the probe rises between points (mm).

    ``clearance``: above the highest surface expected near the path (the ball's bottom clears it
    by this much); ``slope_factor``: times the largest height change between two neighbouring
    measured points nearby (one pitch), added for surface that may rise again over the next
    pitch; ``fixed``:
    always go back to the corner's height (the paper's naive plan).
    """

    clearance: float = 2.0
    slope_factor: float = 1.0
    fixed: bool = False
    #: first move off a contact: straight up this far before a hop (mm)
    lift: float = 1.0


def next_approach_height(
    grid: ScanGrid,
    heights: F64,
    target: tuple[int, int],
    previous: tuple[int, int] | None,
    policy: RetractPolicy,
    tip_radius: float = 0.0,
) -> float:
    """Height (along -approach, ball centre) at which the approach to ``target`` starts.

    ``heights`` ``(rows, cols)``: measured ball-centre heights so far (NaN where unknown or
    missing). The neighbourhood considered is the 3 x 3 block around the target and around the
    previous point; with nothing measured there, the corner's height (a full retract). The
    result never exceeds the corner's height and is at least ``clearance`` above every
    measured height considered.
    """
    top = grid.corner_height
    if policy.fixed:
        return top
    i, k = target
    blocks = [heights[max(0, i - 1) : i + 2, max(0, k - 1) : k + 2]]
    if previous is not None:
        pi, pk = previous
        blocks.append(heights[max(0, pi - 1) : pi + 2, max(0, pk - 1) : pk + 2])
    vals = np.concatenate([b.ravel() for b in blocks])
    known = vals[np.isfinite(vals)]
    # the target itself unknown: a full retract unless two or more neighbours are known
    if known.size < 2:
        return top
    # slope allowance: the largest height change between grid neighbours seen around here (the
    # surface may rise that much again over the next pitch)
    step = 0.0
    for b in blocks:
        for d in (np.diff(b, axis=0), np.diff(b, axis=1)):
            d = d[np.isfinite(d)]
            if d.size:
                step = max(step, float(np.max(np.abs(d))))
    want = float(np.max(known)) + policy.clearance + policy.slope_factor * step
    return min(top, want)


@dataclass(frozen=True)
class ProbeCycle:
    """How one point is touched.

    Single touch: approach at ``touch_speed`` to the trigger. Double touch (default): approach
    at ``fast_speed``, back off ``backoff`` mm, touch again at ``touch_speed``: the second touch
    is the measurement. Each point is touched ``repeats`` times (statistic ``median`` or
    ``mean``); if their spread (max - min) exceeds ``spread_tol`` the point is measured again,
    up to ``retries`` times. ``vernier``: each measuring touch is then located finer than one
    joint step (:meth:`aracmm.machine.ArmMachine.refine_contact`).
    """

    double_touch: bool = True
    fast_speed: float = 30.0
    touch_speed: float = 5.0
    backoff: float = 0.5
    repeats: int = 1
    statistic: str = "median"
    spread_tol: float = math.inf
    retries: int = 0
    vernier: bool = False

    def __post_init__(self) -> None:
        for name, v in (
            ("fast speed", self.fast_speed),
            ("touch speed", self.touch_speed),
            ("back-off", self.backoff),
        ):
            if not math.isfinite(v) or v <= 0:
                raise PlanError(f"the probe {name} must be positive, got {v:g}")
        if self.repeats < 1:
            raise PlanError(f"--repeat must be at least 1, got {self.repeats}")
        if self.retries < 0:
            raise PlanError(f"--retries must not be negative, got {self.retries}")
        if self.statistic not in ("median", "mean"):
            raise PlanError(f"--stat must be median or mean, got {self.statistic!r}")
        if not self.spread_tol > 0:
            raise PlanError(f"--spread-tol must be positive, got {self.spread_tol:g}")

    def combine(self, centres: F64) -> F64:
        """One centre from repeated touches ``(n, 3)``."""
        if self.statistic == "median":
            return np.median(centres, axis=0)
        return centres.mean(axis=0)


def touch_statistics(values: ArrayLike) -> dict[str, float]:
    """What probe-accuracy tools report for repeated touches (mm): mean, median, standard
    deviation (sample, n - 1), range, min, max, n."""
    v = np.asarray(values, dtype=float)
    n = int(v.size)
    return {
        "n": n,
        "mean": float(v.mean()),
        "median": float(np.median(v)),
        "std": float(v.std(ddof=1)) if n > 1 else 0.0,
        "range": float(np.ptp(v)),
        "min": float(v.min()),
        "max": float(v.max()),
    }


def iter_points(grid: ScanGrid, done: set[tuple[int, int]]) -> Iterator[tuple[int, int]]:
    """The grid's order, skipping points already done (for resuming)."""
    for p in grid.order():
        if p not in done:
            yield p


#: How a scan touches its points: ``double`` (the default), ``single`` or ``fast``.
TOUCH_MODES = ("double", "single", "fast")


def choose_cycle(mode: str, lag_qualified: bool, **kw: object) -> ProbeCycle:
    """The scan's probe cycle for ``mode`` (:data:`TOUCH_MODES`); ``kw``: the other fields of
    :class:`ProbeCycle` (``fast_speed``, ``touch_speed``, ...).

    ``double``: fast search, back-off, slow measuring touch. ``single``: one touch at
    ``touch_speed``. ``fast``: one touch at ``fast_speed``, which the probe's trigger lag
    correction (:mod:`aracmm.trigger`) brings to the slow touch's depth, in about three
    quarters of the double touch's arm time; it needs the lag measured (``aracmm qualify``),
    since without the correction a touch at 30 mm/s lands 0.01-0.02 mm deep. Not the default:
    on the realistic simulated arms it still lands 0.002-0.007 mm above the double touch (the
    joints' play under the trigger force, which follows the touch's history: a hop before it,
    or the double touch's back-off; docs/scanning.md)."""
    if mode not in TOUCH_MODES:
        raise PlanError(f"the touch mode must be one of {', '.join(TOUCH_MODES)}, got {mode!r}")
    if mode == "double":
        return ProbeCycle(double_touch=True, **kw)  # type: ignore[arg-type]
    if mode == "fast":
        if not lag_qualified:
            raise PlanError(
                "--fast-touch needs the probe's trigger lag: measure it with aracmm qualify"
                " (its --lag-speeds), or use --single-touch --touch-speed for an uncorrected"
                " touch"
            )
        kw = {**kw, "touch_speed": kw.get("fast_speed", ProbeCycle.fast_speed)}
    return ProbeCycle(double_touch=False, **kw)  # type: ignore[arg-type]
