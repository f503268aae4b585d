"""The scan's dry run (``aracmm scan --dry-run``): the whole scan planned and timed on an
:class:`~aracmm.machine.EstimatingMachine` over a flat part, nothing moved, nothing written."""

from __future__ import annotations

import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from aracmm import kinematics as K
from aracmm import transforms as tf
from aracmm.machine import EstimatingMachine


@dataclass(frozen=True)
class DryRunResult:
    """The dry run's estimate: a flat part at ``part_height_mm``; arm time (s), travel (mm),
    lines planned, the points the estimate missed."""

    settings: Any
    part_height_mm: float
    arm_time_s: float
    travel_mm: float
    lines: int
    missing: int

    def lines_of_text(self, refined: bool) -> list[str]:
        """What ``aracmm scan --dry-run`` prints (``refined``: the scan has --refine)."""
        g, h, t = self.settings.grid, self.part_height_mm, self.arm_time_s
        return [
            f"plan: {g.rows} x {g.cols} = {g.n_points} points, every approach start and"
            " search end reachable",
            f"estimate (a flat part at height {h:g} mm): arm time {t:.1f} s ({t / 60:.1f} min),"
            f" travel {self.travel_mm / 1000:.2f} m, {self.lines} lines",
            *(["the refinement's added points are not in the estimate"] if refined else []),
            "dry run: nothing moved",
        ]

    def to_dict(self) -> dict[str, Any]:
        grid = self.settings.grid
        return {
            "points": grid.n_points,
            "reachable": True,
            "estimated_arm_time_s": round(self.arm_time_s, 2),
            "travel_distance_mm": round(self.travel_mm, 1),
            "lines": self.lines,
            "assumed_part_height_mm": float(self.part_height_mm),
            "corner_height_mm": float(grid.corner_height),
            "search_end_height_mm": float(grid.corner_height - grid.max_travel),
            "missing_in_estimate": self.missing,
            "double_touch": self.settings.cycle.double_touch,
        }


def dry_run(model: Any, settings: Any, tip_radius: float, expect_z: float | None) -> DryRunResult:
    """Run the scan on an :class:`~aracmm.machine.EstimatingMachine` over a flat part at
    ``expect_z`` (mm; default half the search below the corner), journal in a temporary
    folder: every move planned and timed, nothing moved, nothing written."""
    from aracmm.procedures.scan import Journal, journal_params, run_scan

    grid = settings.grid
    h = (grid.corner_height - grid.max_travel / 2) if expect_z is None else expect_z
    start = grid.starts()[0, 0]
    q0 = K.ik(model.kinematics, tf.approach_poses(start[None], grid.approach_unit)).joints[0]
    est = EstimatingMachine(model, grid.approach_unit, q0, h, tip_radius)
    with tempfile.TemporaryDirectory() as d:
        j = Journal.create(Path(d) / "dry.journal.jsonl", journal_params(settings, {}))
        latest = run_scan(est, settings, j, tip_radius)
    missing = sum(r.status != "ok" for r in latest.values())
    return DryRunResult(settings, h, est.clock, est.travel_mm, est.lines, missing)
