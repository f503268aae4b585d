"""The grid scan: the executor, resuming, the report, the dry run.

The executor (:func:`run_scan`) talks to a :class:`~aracmm.machine.Machine` (the arm behind
the link, or the dry run's estimate), never to a serial port directly. Every measured point is
appended to the journal (:mod:`aracmm.procedures.scan_files`) and flushed to disk (``fsync``)
before the next motion starts, so an interrupted scan (Ctrl-C, link loss, crash) loses nothing:
a resumed job (:func:`resume_job`) measures only what is missing, and the outputs, computed from
the journal's records alone, are the same as an uninterrupted scan's.

A scan job, as the command line runs it: :func:`new_job` or :func:`resume_job`, :func:`check_job`
(before any motion), :func:`create_journal`, then :func:`run_job` on a machine (inside the arm's
session; :meth:`ScanJob.interrupted` says how to resume after an error) and
:func:`write_results` (surface, report, files). :func:`dry_run` estimates instead.
"""

from __future__ import annotations

import math
import tempfile
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from aracmm import __version__
from aracmm import kinematics as K
from aracmm import transforms as tf
from aracmm.errors import AracmmError
from aracmm.machine import TRAVEL_SPEED_MM_S, EstimatingMachine, Machine, ProbeUnexpected
from aracmm.motion import MoveRefusedError
from aracmm.planning import ProbeCycle, RetractPolicy, ScanGrid, iter_points, next_approach_height
from aracmm.procedures.cycle import measure_point
from aracmm.procedures.scan_files import (
    Journal,
    PointRecord,
    ScanError,
    ScanSurface,
    build_surface,
    output_paths,
    write_outputs,
)

__all__ = [
    "DryRunResult", "Journal", "PointProblem", "PointRecord", "ScanError", "ScanJob",
    "ScanProgress", "ScanResult", "ScanRun", "ScanSettings", "ScanStopped", "ScanSurface",
    "build_surface", "check_grid", "check_job", "create_journal", "describe_problems",
    "dry_run", "journal_params", "new_job", "output_paths", "resume_job", "run_job",
    "run_scan", "write_outputs", "write_results",
]  # fmt: skip

F64 = NDArray[np.float64]

#: Travel hops up to this length (mm) between points are joint-interpolated moves.
JOINT_HOP_MM = 25.0


class ScanStopped(AracmmError):
    """The scan stopped before the end (a miss with --stop-on-miss, Ctrl-C, link loss);
    everything measured is in the journal."""


# -------------------------------------------------------------------------------- executor


@dataclass(frozen=True)
class ScanSettings:
    """What a scan does: the grid, the probe cycle, the retract policy, the travel speed (mm/s)
    and whether the first miss stops it. ``to_params`` / ``from_params``: the journal's form."""

    grid: ScanGrid
    cycle: ProbeCycle = field(default_factory=ProbeCycle)
    retract: RetractPolicy = field(default_factory=RetractPolicy)
    travel_speed: float = TRAVEL_SPEED_MM_S  # mm/s, between points
    stop_on_miss: bool = False

    def to_params(self) -> dict[str, Any]:
        g = asdict(self.grid)
        c = asdict(self.cycle)
        if math.isinf(c["spread_tol"]):
            c["spread_tol"] = None
        return {
            "grid": g,
            "cycle": c,
            "retract": asdict(self.retract),
            "travel_speed": self.travel_speed,
            "stop_on_miss": self.stop_on_miss,
        }

    @classmethod
    def from_params(cls, d: dict[str, Any]) -> ScanSettings:
        g = dict(d["grid"])
        for key in ("corner", "row_dir", "col_dir", "approach"):
            g[key] = tuple(g[key])
        c = dict(d["cycle"])
        if c.get("spread_tol") is None:
            c["spread_tol"] = math.inf
        return cls(
            ScanGrid(**g),
            ProbeCycle(**c),
            RetractPolicy(**d["retract"]),
            float(d["travel_speed"]),
            bool(d["stop_on_miss"]),
        )


@dataclass
class ScanProgress:
    """Points done of total, the machine's and the wall clock's seconds since the start."""

    done: int
    total: int
    machine_s: float
    wall_s: float


def _heights(grid: ScanGrid, latest: dict[tuple[int, int], PointRecord]) -> F64:
    h = np.full((grid.rows, grid.cols), np.nan)
    up = -grid.approach_unit
    for (i, k), r in latest.items():
        if r.status == "ok" and r.centre is not None:
            h[i, k] = float(np.asarray(r.centre) @ up)
    return h


def _at_height(grid: ScanGrid, p: F64, h: float) -> F64:
    up = -grid.approach_unit
    return p + (h - float(p @ up)) * up


def run_scan(
    machine: Machine,
    settings: ScanSettings,
    journal: Journal,
    tip_radius: float,
    progress: Callable[[ScanProgress], None] | None = None,
) -> dict[tuple[int, int], PointRecord]:
    """Measure every grid point not yet in the journal; returns the latest record per point.

    Travel between points: up to the travel height (the higher of here and the next start),
    across, then down to the next start; the start height comes from
    :func:`~aracmm.planning.next_approach_height`. A trigger during travel (the surface was
    higher than expected) clears the alarm, rises to the corner's height and approaches from
    there. Ctrl-C stops the arm, retracts and raises :class:`ScanStopped`.
    """
    grid = settings.grid
    a = grid.approach_unit
    starts = grid.starts()
    ends = grid.ends()
    top = grid.corner_height
    latest = journal.latest()
    done = {p for p, r in latest.items() if r.status in ("ok", "missing")}
    heights = _heights(grid, latest)
    total = grid.n_points
    t0 = time.monotonic()
    m0 = machine.elapsed_s()
    lift = settings.retract.lift
    order = grid.order()
    before = {p: (order[n - 1] if n else None) for n, p in enumerate(order)}
    try:
        for i, k in iter_points(grid, done):
            # the neighbourhood of the point before in the grid's order, not of the last one
            # measured in this session: a resumed scan plans exactly as an uninterrupted one
            h_start = next_approach_height(
                grid, heights, (i, k), before[(i, k)], settings.retract, tip_radius
            )
            start = _at_height(grid, starts[i, k], h_start)
            note = ""
            try:
                _travel(machine, grid, start, settings.travel_speed, lift)
            except ProbeUnexpected:
                machine.recover()
                note = "contact during travel; approached from the corner height"
                here = machine.position()
                machine.move(_at_height(grid, here, top), settings.travel_speed)
                start = _at_height(grid, starts[i, k], top)
                _travel(machine, grid, start, settings.travel_speed, lift)
            res = measure_point(machine, ends[i, k], a, settings.cycle, note)
            rec = PointRecord(
                i, k, res.status,
                tuple(float(v) for v in res.centre) if res.centre is not None else None,  # type: ignore[arg-type]
                tuple(tuple(float(v) for v in t) for t in res.touches),  # type: ignore[misc]
                res.attempts, machine.elapsed_s(), res.note,
            )  # fmt: skip
            journal.append(rec)  # on disk before the next motion
            latest[(i, k)] = rec
            if rec.status == "ok" and rec.centre is not None:
                heights[i, k] = float(np.asarray(rec.centre) @ (-a))
            done.add((i, k))
            if progress is not None:
                progress(
                    ScanProgress(len(done), total, machine.elapsed_s() - m0, time.monotonic() - t0)
                )
            if rec.status == "missing" and settings.stop_on_miss:
                raise ScanStopped(
                    f"no contact at point row {i} col {k} within --max-travel; stopped "
                    f"(--stop-on-miss). {len(done)} of {total} points are in {journal.path}"
                )
        # finish clear of the part
        here = machine.position()
        machine.move(_at_height(grid, here, top), settings.travel_speed)
    except KeyboardInterrupt:
        machine.stop()
        machine.recover()
        here = machine.position()
        machine.move(_at_height(grid, here, max(top, float(here @ (-a)))), settings.travel_speed)
        raise ScanStopped(
            f"interrupted; {len(done)} of {total} points are in {journal.path}: "
            f"resume with aracmm scan --resume {journal.path}"
        ) from None
    return latest


def _travel(machine: Machine, grid: ScanGrid, start: F64, speed: float, lift: float) -> None:
    """From here to the next approach start, clear of the part.

    Up by ``lift`` (or to the start's height if that is lower), then a joint-interpolated hop
    straight to the start when it is short (:data:`JOINT_HOP_MM`): both ends of the hop are at
    least the retract clearance above every surface measured around them and a grid pitch
    apart, and the hop climbs or descends monotonically between them. Longer travel goes up to
    the higher of the two heights, across and down, in straight lines.
    """
    here = machine.position()
    up = -grid.approach_unit
    h_here = float(here @ up)
    h_to = float(start @ up)
    hop = float(np.linalg.norm((start - here) - ((start - here) @ up) * up))
    if hop <= JOINT_HOP_MM:
        h_lift = min(h_here + lift, max(h_to, h_here))
        if h_lift > h_here + 1e-9:
            machine.move(_at_height(grid, here, h_lift), speed)
        if np.linalg.norm(start - machine.position()) > 1e-9:
            machine.travel(start, speed)
        return
    h_travel = max(h_here, h_to)
    if h_travel > h_here + 1e-9:
        machine.move(_at_height(grid, here, h_travel), speed)
    across = _at_height(grid, start, h_travel)
    if np.linalg.norm(across - machine.position()) > 1e-9:
        try:
            machine.move(across, speed)
        except MoveRefusedError:
            machine.travel(across, speed)  # straightness does not matter up here: a joint move
    if h_travel > h_to + 1e-9:
        machine.move(start, speed)


def journal_params(settings: ScanSettings, extra: dict[str, Any]) -> dict[str, Any]:
    """The journal header's parameters: what a resume must match."""
    return {**settings.to_params(), **extra, "aracmm": __version__}


# -------------------------------------------------------------------------------- checks


@dataclass(frozen=True)
class PointProblem:
    """A grid point the scan cannot probe: where (row, column, start or end) and why."""

    i: int
    k: int
    where: str  # "start" (approach start at the corner height) or "end" (search end)
    xyz: tuple[float, float, float]
    reason: str


def check_grid(model: Any, grid: ScanGrid) -> list[PointProblem]:
    """Every approach start (at the corner's height) and every search end: reachable with the
    probe along the approach, inside the joint limits, and away from an arm singularity
    (``motion.min_conditioning``). Returns the problems (empty: the grid is fine)."""
    kin = model.kinematics
    out: list[PointProblem] = []
    for where, pts in (("start", grid.starts()), ("end", grid.ends())):
        flat = pts.reshape(-1, 3)
        res = K.ik(kin, tf.approach_poses(flat, grid.approach_unit))
        cond = K.arm_conditioning(kin, res.joints)
        for n in range(len(flat)):
            i, k = divmod(n, grid.cols)
            xyz = tuple(float(v) for v in flat[n])
            if not res.ok[n]:
                reason = K.explain_failure(kin, res, n)
            elif cond[n] < model.motion.min_conditioning:
                reason = (
                    f"too close to an arm singularity (conditioning {cond[n]:.4f} < "
                    f"{model.motion.min_conditioning:g})"
                )
            else:
                continue
            out.append(PointProblem(i, k, where, xyz, reason))  # type: ignore[arg-type]
    return out


def describe_problems(problems: list[PointProblem], limit: int = 3) -> str:
    """One line: how many points fail and the first few, with why."""
    pts = sorted({(p.i, p.k) for p in problems})
    first = "; ".join(
        f"row {p.i} col {p.k} {p.where} X {p.xyz[0]:.1f} Y {p.xyz[1]:.1f} Z {p.xyz[2]:.1f}: "
        f"{p.reason}"
        for p in problems[:limit]
    )
    more = f" (and {len(problems) - limit} more)" if len(problems) > limit else ""
    return f"{len(pts)} of the grid's points cannot be probed: {first}{more}"


# -------------------------------------------------------------------------------- jobs


@dataclass(frozen=True)
class ScanJob:
    """A scan to run: its settings, where its outputs go (``stl``; the rest beside it), the
    port, binary or ASCII STL, the tip radius (mm) and, once created or opened, its journal."""

    settings: ScanSettings
    stl: str
    port: str
    ascii_stl: bool
    tip_radius_mm: float
    config: str
    journal: Journal | None = None

    def interrupted(self, exc: Exception) -> ScanError:
        """The error to raise when ``exc`` stops the job: how much is in the journal and how to
        resume."""
        assert self.journal is not None
        done = len(self.journal.latest())
        return ScanError(
            f"{exc} ({done} of {self.settings.grid.n_points} points are in {self.journal.path}; "
            f"resume with aracmm scan --resume {self.journal.path})"
        )


def new_job(model: Any, settings: ScanSettings, output: str, port: str, ascii_stl: bool) -> ScanJob:
    """A new scan writing ``output`` (its journal not created yet: :func:`create_journal`)."""
    return ScanJob(
        settings, output, port, ascii_stl, model.probe.effective_tip_radius_mm, str(model.source)
    )


def resume_job(model: Any, journal_path: str, port: str, port_explicit: bool) -> ScanJob:
    """The interrupted scan of the journal at ``journal_path``: its settings, outputs and
    format; its port unless ``port_explicit`` (given on the command line or in
    ``$ARACMM_PORT``). The journal must have been made with ``model``'s config file."""
    journal = Journal.open(journal_path)
    params = journal.params
    settings = ScanSettings.from_params(params)
    stl = params.get("output", str(Path(journal_path).with_suffix("")) + ".stl")
    port = port if port_explicit else params.get("port", port)
    ascii_stl = bool(params.get("ascii", False))
    if params.get("config") != str(model.source):
        raise ScanError(
            f"{journal_path}: the journal was made with {params.get('config')}, not "
            f"{model.source}; pass --config {params.get('config')}"
        )
    return ScanJob(
        settings, stl, port, ascii_stl, model.probe.effective_tip_radius_mm, str(model.source),
        journal,
    )  # fmt: skip


def check_job(model: Any, job: ScanJob) -> None:
    """Every approach start and search end probeable (:func:`check_grid`), or one error."""
    problems = check_grid(model, job.settings.grid)
    if problems:
        raise AracmmError(describe_problems(problems))


def create_journal(job: ScanJob) -> ScanJob:
    """The job with its journal: a resumed job's, or a new one beside the STL (its folder
    made), whose header holds what a resume needs."""
    if job.journal is not None:
        return job
    paths = output_paths(job.stl)
    Path(paths["stl"]).parent.mkdir(parents=True, exist_ok=True)
    extra = {
        "output": str(job.stl),
        "port": job.port,
        "ascii": job.ascii_stl,
        "config": job.config,
        "tip_radius_mm": job.tip_radius_mm,
    }
    return replace(
        job, journal=Journal.create(paths["journal"], journal_params(job.settings, extra))
    )


@dataclass(frozen=True)
class ScanRun:
    """What :func:`run_job` measured: the latest record per point, the arm's time (s) and
    clock at the start, the wall clock (``time.monotonic``) at the start, the machine's
    statistics (:meth:`~aracmm.machine.Machine.stats`)."""

    latest: dict[tuple[int, int], PointRecord]
    arm_time_s: float
    arm_clock_start_s: float
    wall_start: float
    stats: dict[str, Any]


def run_job(
    machine: Machine,
    job: ScanJob,
    progress: Callable[[ScanProgress], None] | None = None,
    *,
    wall_start: float | None = None,
) -> ScanRun:
    """Travel to the grid's first start and measure every point not yet in the journal
    (:func:`run_scan`). ``wall_start``: when the session began (default: now)."""
    assert job.journal is not None, "create_journal first"
    w0 = time.monotonic() if wall_start is None else wall_start
    settings = job.settings
    machine.travel(settings.grid.starts()[0, 0], settings.travel_speed)
    m0 = machine.elapsed_s()
    latest = run_scan(machine, settings, job.journal, job.tip_radius_mm, progress)
    arm_s = machine.elapsed_s() - m0
    return ScanRun(latest, arm_s, m0, w0, machine.stats())


@dataclass(frozen=True)
class ScanResult:
    """A finished scan: the counts per status, the triangles, the arm's time (s), the files
    written; ``report`` is the JSON report's content. ``to_dict``: the command's summary."""

    points: int
    counts: dict[str, int]
    triangles: int
    arm_time_s: float
    files: dict[str, Path]
    report: dict[str, Any]

    def to_dict(self) -> dict[str, Any]:
        return {
            "points": self.points,
            **self.counts,
            "triangles": self.triangles,
            "arm_time_s": round(self.arm_time_s, 3),
            "files": {k: str(v) for k, v in self.files.items()},
        }


def write_results(job: ScanJob, run: ScanRun) -> ScanResult:
    """The surface from the journal's records, the report, and every output file."""
    assert job.journal is not None
    grid = job.settings.grid
    latest = run.latest
    surf = build_surface(grid, latest, job.tip_radius_mm)
    counts = {s: int(np.sum(surf.status == s)) for s in ("ok", "missing", "failed")}
    report = {
        "kind": "aracmm-scan-report",
        "parameters": job.journal.params,
        "counts": counts,
        "triangles": len(surf.faces),
        "tip_radius_mm": job.tip_radius_mm,
        "arm_time_s": run.arm_time_s,
        "arm_clock_start_s": run.arm_clock_start_s,
        "wall_time_s": time.monotonic() - run.wall_start,
        "link": run.stats["link"],
        "moves": run.stats["moves"],
        "firmware": run.stats["firmware"],
        "points": [
            {
                "row": r.i,
                "col": r.k,
                "status": r.status,
                "centre": r.centre,
                "touches": len(r.touches),
                "attempts": r.attempts,
                "note": r.note,
            }
            for r in sorted(latest.values(), key=lambda r: (r.k, r.i))
        ],
        "normal_methods": {
            "quadric": int(np.sum(surf.method == 2)),
            "plane": int(np.sum(surf.method == 1)),
            "approach": int(np.sum(surf.method == 0)),
        },
    }
    written = write_outputs(surf, job.stl, ascii_stl=job.ascii_stl, report=report)
    return ScanResult(grid.n_points, counts, len(surf.faces), run.arm_time_s, written, report)


# -------------------------------------------------------------------------------- dry run


@dataclass(frozen=True)
class DryRunResult:
    """The dry run's estimate: a flat part at ``part_height_mm``; arm time (s), travel (mm),
    lines planned, the points the estimate missed."""

    settings: ScanSettings
    part_height_mm: float
    arm_time_s: float
    travel_mm: float
    lines: int
    missing: int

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


def dry_run(
    model: Any, settings: ScanSettings, tip_radius: float, expect_z: float | None
) -> DryRunResult:
    """Run the scan on an :class:`~aracmm.machine.EstimatingMachine` over a flat part at
    ``expect_z`` (mm; default half the search below the corner), journal in a temporary
    folder: every move planned and timed, nothing moved, nothing written."""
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
