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
import os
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
from aracmm.machine import TRAVEL_SPEED_MM_S, Machine, ProbeUnexpected
from aracmm.motion import MoveRefusedError
from aracmm.planning import ProbeCycle, RetractPolicy, ScanGrid, iter_points, next_approach_height
from aracmm.procedures.cycle import measure_point
from aracmm.procedures.refine import (
    RefineSettings,
    is_complete,
    planned_count,
    refine_from_params,
    refine_settings,
    refined_surface,
    report_part,
    run_refine,
)
from aracmm.procedures.scan_files import (
    MAX_POINTS,
    MIN_PROBE_SPEED_MM_S,
    OUTPUT_KINDS,
    Journal,
    PointRecord,
    ScanError,
    ScanSurface,
    build_surface,
    check_outputs,
    check_settings,
    file_digest,
    output_paths,
    write_outputs,
)
from aracmm.signals import deferred_interrupts

__all__ = [
    "MAX_POINTS", "MIN_PROBE_SPEED_MM_S", "OUTPUT_KINDS", "DryRunResult", "Journal",
    "PointProblem", "PointRecord", "RefineSettings", "ScanError", "ScanJob", "ScanProgress",
    "ScanResult", "ScanRun", "ScanSettings", "ScanStopped", "ScanSurface", "build_surface",
    "check_grid", "check_job", "check_outputs", "check_settings", "create_journal",
    "describe_problems", "dry_run", "file_digest", "journal_params", "measure_at", "new_job",
    "output_paths", "outputs_only_run", "resume_job", "run_job", "run_scan", "write_outputs",
    "write_results",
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
        c = {k: v for k, v in c.items() if k != "vernier" or v}  # absent: off (older journals)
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


def measure_at(
    machine: Machine,
    settings: ScanSettings,
    journal: Journal,
    point: tuple[int, int],
    start: F64,
    end: F64,
    done_of: tuple[int, int],
    *,
    over: tuple[float, float] | None = None,
) -> PointRecord:
    """Travel to ``start`` (grid point ``point``'s approach start; ``over``: see
    :func:`_travel`), search towards ``end``, measure, append the record to the journal (on
    disk before the next motion). A trigger during travel clears the alarm, rises to the
    corner's height and approaches from there. ``done_of`` (points done, total): for the
    message when the journal cannot be written (the arm retracts, :class:`ScanStopped`)."""
    grid = settings.grid
    i, k = point
    top = grid.corner_height
    note = ""
    try:
        _travel(machine, grid, start, settings.travel_speed, settings.retract.lift, over)
    except ProbeUnexpected:
        machine.recover()
        note = "contact during travel; approached from the corner height"
        here = machine.position()
        machine.move(_at_height(grid, here, top), settings.travel_speed)
        start = _at_height(grid, start, top)
        _travel(machine, grid, start, settings.travel_speed, settings.retract.lift)
    res = measure_point(machine, end, grid.approach_unit, settings.cycle, note)
    rec = PointRecord(
        i, k, res.status,
        tuple(float(v) for v in res.centre) if res.centre is not None else None,  # type: ignore[arg-type]
        tuple(tuple(float(v) for v in t) for t in res.touches),  # type: ignore[misc]
        res.attempts, machine.elapsed_s(), res.note,
    )  # fmt: skip
    try:
        journal.append(rec)  # on disk before the next motion
    except OSError as exc:
        _retract(machine, grid, top, settings.travel_speed)
        done, total = done_of
        raise ScanStopped(
            f"cannot write the journal {journal.path}: {exc.strerror or exc}; the arm"
            f" retracted and the point row {i} col {k} was not saved. {done} of"
            f" {total} points are in {journal.path}: fix that and resume with aracmm"
            f" scan --resume {journal.path}"
        ) from None
    return rec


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
            rec = measure_at(
                machine, settings, journal, (i, k), start, ends[i, k], (len(done), total)
            )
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
        raise stopped(machine, settings, f"{len(done)} of {total} points", journal) from None
    return latest


def stopped(machine: Machine, settings: ScanSettings, saved: str, journal: Journal) -> ScanStopped:
    """After Ctrl-C: stop the arm, clear it and retract (a second Ctrl-C or SIGTERM meanwhile
    waits for the retract); the error that says what is saved and how to resume."""
    grid = settings.grid
    with deferred_interrupts("stopping and retracting the probe"):
        problem = ""
        try:
            machine.stop()
            machine.recover()
            _retract(machine, grid, grid.corner_height, settings.travel_speed)
        except AracmmError as exc:
            problem = f" (the arm could not retract: {exc}; clear it with aracmm clear)"
    return ScanStopped(
        f"interrupted{problem}; {saved} are in {journal.path}: "
        f"resume with aracmm scan --resume {journal.path}"
    )


def _retract(machine: Machine, grid: ScanGrid, top: float, speed: float) -> None:
    """Up along the approach to the corner's height (or stay, if higher already)."""
    here = machine.position()
    up = -grid.approach_unit
    machine.move(_at_height(grid, here, max(top, float(here @ up))), speed)


def _travel(
    machine: Machine,
    grid: ScanGrid,
    start: F64,
    speed: float,
    lift: float,
    over: tuple[float, float] | None = None,
) -> None:
    """From here to the next approach start, clear of the part.

    Up by ``lift`` (or to the start's height if that is lower), then a joint-interpolated hop
    straight to the start when it is short (:data:`JOINT_HOP_MM`): both ends of the hop are at
    least the retract clearance above every surface measured around them and a grid pitch
    apart, and the hop climbs or descends monotonically between them. Longer travel goes up to
    the higher of the two heights, across and down, in straight lines; so does travel farther
    than ``over[0]`` mm, at the height ``over[1]`` at least (the refinement's far hops).
    """
    here = machine.position()
    up = -grid.approach_unit
    h_here = float(here @ up)
    h_to = float(start @ up)
    hop = float(np.linalg.norm((start - here) - ((start - here) @ up) * up))
    far = over is not None and hop > over[0]
    if hop <= JOINT_HOP_MM and not far:
        h_lift = min(h_here + lift, max(h_to, h_here))
        if h_lift > h_here + 1e-9:
            machine.move(_at_height(grid, here, h_lift), speed)
        if np.linalg.norm(start - machine.position()) > 1e-9:
            machine.travel(start, speed)
        return
    h_travel = max(h_here, h_to, over[1] if over is not None and far else h_to)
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
    port, binary or ASCII STL, the tip radius (mm), the config file, the digests of the config
    and of the simulator's world file (None: not a simulator's port) and, once created or
    opened, its journal. ``overwrite``: existing outputs may be replaced."""

    settings: ScanSettings
    stl: str
    port: str
    ascii_stl: bool
    tip_radius_mm: float
    config: str
    journal: Journal | None = None
    config_sha256: str | None = None
    world_sha256: str | None = None
    overwrite: bool = False
    refine: RefineSettings | None = None
    #: the probe's trigger lag (s) and its reference speed (mm/s) the touches are corrected
    #: with (:mod:`aracmm.trigger`); None: the config has none
    trigger_lag: tuple[float, float] | None = None

    @property
    def planned_points(self) -> int:
        """The points the job measures: the grid's, or a refined scan's planned so far."""
        latest = self.journal.latest() if self.journal is not None else {}
        return planned_count(self.settings.grid, self.refine, latest)

    def complete(self) -> bool:
        """Every point is in the journal, ok or missing (a refined scan: every level's)."""
        assert self.journal is not None
        return is_complete(self.settings.grid, self.refine, self.journal.latest())

    @property
    def journal_path(self) -> Path:
        return self.journal.path if self.journal is not None else output_paths(self.stl)["journal"]

    def interrupted(self, exc: BaseException) -> AracmmError:
        """The error to raise when ``exc`` stops the job: how much is in the journal and how to
        resume (or, before the journal was created, that nothing was measured)."""
        if isinstance(exc, ScanStopped):
            return exc  # says how much is saved and how to resume already
        what = str(exc) if not isinstance(exc, KeyboardInterrupt) else "interrupted"
        if self.journal is None:
            return ScanError(
                f"{what} (before the first point: nothing was measured; run the command again"
                " once that is fixed)"
            )
        done = len(self.journal.latest())
        return ScanError(
            f"{what} ({done} of {self.planned_points} points are in {self.journal.path};"
            f" resume with aracmm scan --resume {self.journal.path})"
        )

    def close(self) -> None:
        """Release the journal (its lock)."""
        if self.journal is not None:
            self.journal.close()


def new_job(
    model: Any,
    settings: ScanSettings,
    output: str,
    port: str,
    ascii_stl: bool,
    *,
    overwrite: bool = False,
    world_sha256: str | None = None,
    dry_run: bool = False,
    refine: float | None = None,
    budget: int | None = None,
) -> ScanJob:
    """A new scan writing ``output`` (its journal not created yet: :func:`create_journal`):
    the settings checked (:func:`check_settings`), the outputs' names and folder checked, no
    output overwritten unless ``overwrite``, no journal of that name already there (``dry_run``:
    only the names, a dry run writes nothing). ``refine`` (mm) and ``budget`` (points, default
    the grid's count): an adaptively refined scan (:mod:`aracmm.procedures.refine`) on the
    lattice over the grid."""
    lattice_settings, ref = refine_settings(settings, refine, budget)
    if not dry_run:  # a dry run estimates the grid (the refinement depends on the surface)
        settings = lattice_settings
    check_settings(model, settings)
    paths = output_paths(output) if dry_run else check_outputs(output, overwrite=overwrite)
    if dry_run:
        return ScanJob(
            settings, str(output), port, ascii_stl, model.probe.effective_tip_radius_mm,
            str(model.source), refine=ref,
        )  # fmt: skip
    if paths["journal"].exists():
        j = paths["journal"]
        raise ScanError(
            f"{j}: a journal already exists: resume it with aracmm scan --resume {j}"
            " (--port to use another port), or remove it to start over"
        )
    pr = model.probe
    lag = (pr.trigger_lag_s, pr.lag_reference_speed_mm_s) if pr.lag_qualified else None
    return ScanJob(
        settings, str(output), port, ascii_stl, pr.effective_tip_radius_mm, str(model.source),
        None, file_digest(model.source), world_sha256, overwrite, ref, lag,
    )  # fmt: skip


def _stl_beside(journal_path: Path, params: dict[str, Any]) -> str:
    """Where a resumed scan's outputs go: beside its journal, named as the journal is."""
    name = journal_path.name
    if name.endswith(".journal.jsonl") and len(name) > len(".journal.jsonl"):
        return str(journal_path.with_name(name[: -len(".journal.jsonl")] + ".stl"))
    out = params.get("output")
    base = Path(out).name if isinstance(out, str) and out.lower().endswith(".stl") else "scan.stl"
    return str(journal_path.with_name(base))


def journal_config(journal_path: str | os.PathLike[str]) -> str | None:
    """The config file a journal's scan began with, if it still exists (a resume from another
    folder then finds the same one); None otherwise (opening the journal says what is wrong)."""
    try:
        cfg = Journal.open(journal_path, writable=False).params.get("config")
    except AracmmError:
        return None
    return cfg if isinstance(cfg, str) and Path(cfg).is_file() else None


def _header_settings(path: Path, params: dict[str, Any]) -> ScanSettings:
    try:
        return ScanSettings.from_params(params)
    except (KeyError, TypeError, ValueError, AttributeError, AracmmError) as exc:
        why = f"no {exc}" if isinstance(exc, KeyError) else str(exc)
        raise ScanError(f"{path}: line 1 (the header) is damaged: {why}") from None


def resume_job(
    model: Any,
    journal_path: str,
    port: str,
    port_explicit: bool,
    *,
    output: str | None = None,
    overwrite: bool = False,
    outputs_only: bool = False,
    world_digest: Callable[[str], str | None] | None = None,
) -> ScanJob:
    """The interrupted scan of the journal at ``journal_path``, opened, checked record by
    record and locked (:class:`Journal`): its settings (checked as a new scan's are), its
    format, its port unless ``port_explicit`` (given on the command line or in
    ``$ARACMM_PORT``). The outputs go beside the journal unless ``output`` names them. The
    journal must have been made with ``model``'s config file, and with the same content of it
    and of the simulator's world (``world_sha256``, for the journal's own port) when the
    journal recorded them (``world_digest(port)``: the digest of a port's world file).
    ``outputs_only``: only the outputs will be written (the journal may be read-only)."""
    jp = Path(journal_path)
    journal = Journal.open(jp, lock=True, writable=not outputs_only)
    try:
        return _resumed(
            model, journal, port, port_explicit, output, overwrite, outputs_only, world_digest
        )
    except BaseException:
        journal.close()
        raise


def _resumed(
    model: Any,
    journal: Journal,
    port: str,
    port_explicit: bool,
    output: str | None,
    overwrite: bool,
    outputs_only: bool,
    world_digest: Callable[[str], str | None] | None,
) -> ScanJob:
    jp, params = journal.path, journal.params
    settings = _header_settings(jp, params)
    try:
        check_settings(model, settings)
    except ScanError as exc:
        raise ScanError(f"{jp}: the journal's scan cannot run: {exc}") from None
    journal.check_grid(settings.grid.rows, settings.grid.cols)
    for key, kind in (("port", str), ("config", str), ("ascii", bool), ("output", str)):
        if key in params and not isinstance(params[key], kind):
            raise ScanError(f"{jp}: line 1 (the header) is damaged: {key} {params[key]!r}")
    if params.get("config") != str(model.source):
        raise ScanError(
            f"{jp}: the journal was made with {params.get('config')}, not "
            f"{model.source}; pass --config {params.get('config')}"
        )
    digest = file_digest(model.source)
    if not outputs_only and params.get("config_sha256") not in (None, digest):
        raise ScanError(
            f"{jp}: {model.source} has changed since the scan began (its arm model would"
            " not match the points measured): put the old file back to resume"
        )
    journal_port = params.get("port", port)
    port = port if port_explicit else journal_port
    world_sha256 = world_digest(port) if world_digest is not None else None
    if (
        not outputs_only
        and port == journal_port
        and params.get("world_sha256") not in (None, world_sha256)
    ):
        raise ScanError(
            f"{jp}: the simulator's world of {port} has changed since the scan began: put the"
            " old world file back to resume"
        )
    stl = output if output is not None else _stl_beside(jp, params)
    check_outputs(stl, overwrite=overwrite)
    ascii_stl = bool(params.get("ascii", False))
    ref = refine_from_params(jp, params.get("refine"), settings.grid)
    return ScanJob(
        settings, stl, port, ascii_stl, model.probe.effective_tip_radius_mm, str(model.source),
        journal, digest, world_sha256, overwrite, ref,
    )  # fmt: skip


def check_job(model: Any, job: ScanJob) -> None:
    """Every approach start and search end probeable (:func:`check_grid`), or one error."""
    problems = check_grid(model, job.settings.grid)
    if problems:
        raise AracmmError(describe_problems(problems))


def create_journal(job: ScanJob) -> ScanJob:
    """The job with its journal: a resumed job's, or a new, locked one beside the STL (its
    folder made), whose header holds what a resume needs. Called once the port is open."""
    if job.journal is not None:
        return job
    paths = output_paths(job.stl)
    try:
        Path(paths["stl"]).parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ScanError(f"{paths['stl'].parent}: cannot make the folder: {exc.strerror}") from None
    extra = {
        "output": str(job.stl),
        "port": job.port,
        "ascii": job.ascii_stl,
        "config": job.config,
        "config_sha256": job.config_sha256,
        "world_sha256": job.world_sha256,
        "tip_radius_mm": job.tip_radius_mm,
    }
    if job.refine is not None:
        extra["refine"] = job.refine.to_params()
    if job.trigger_lag is not None:  # only then: a journal without it reads as before
        extra["trigger_lag_s"], extra["lag_reference_speed_mm_s"] = job.trigger_lag
    journal = Journal.create(paths["journal"], journal_params(job.settings, extra), lock=True)
    return replace(job, journal=journal)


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
    if job.refine is not None:
        latest = run_refine(machine, settings, job.refine, job.journal, job.tip_radius_mm, progress)
    else:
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


def outputs_only_run(job: ScanJob) -> ScanRun:
    """A :class:`ScanRun` from the journal alone (``--outputs-only``: no arm, no link)."""
    assert job.journal is not None
    now = time.monotonic()
    stats = {"link": None, "moves": None, "firmware": None, "outputs_only": True}
    return ScanRun(job.journal.latest(), math.nan, math.nan, now, stats)


def write_results(job: ScanJob, run: ScanRun) -> ScanResult:
    """The surface from the journal's records, the report (with this session's port), and
    every output file (:func:`write_outputs`; outputs that exist are replaced only when the
    job may overwrite: checked again here, after the scan)."""
    assert job.journal is not None
    check_outputs(job.stl, overwrite=job.overwrite)
    grid = job.settings.grid
    latest = run.latest
    points = grid.n_points
    refined: dict[str, Any] | None = None
    if job.refine is not None:
        surf, plan = refined_surface(grid, job.refine, latest, job.tip_radius_mm)
        points, refined = len(plan.all_points), report_part(grid, job.refine, plan)
    else:
        surf = build_surface(grid, latest, job.tip_radius_mm)
    counts = {s: int(np.sum(surf.status == s)) for s in ("ok", "missing", "failed")}
    report = {
        "kind": "aracmm-scan-report",
        "parameters": job.journal.params,
        "journal": str(job.journal.path),
        "port": job.port,
        "outputs_only": bool(run.stats.get("outputs_only", False)),
        "counts": counts,
        "triangles": len(surf.faces),
        "tip_radius_mm": job.tip_radius_mm,
        "arm_time_s": run.arm_time_s,
        "arm_clock_start_s": run.arm_clock_start_s,
        "wall_time_s": time.monotonic() - run.wall_start,
        "link": run.stats.get("link"),
        "moves": run.stats.get("moves"),
        "firmware": run.stats.get("firmware"),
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
    if refined is not None:
        report["refine"] = refined
    written = write_outputs(surf, job.stl, ascii_stl=job.ascii_stl, report=report)
    return ScanResult(points, counts, len(surf.faces), run.arm_time_s, written, report)


# the dry run lives in scan_estimate.py (re-exported here)
from aracmm.procedures.scan_estimate import DryRunResult, dry_run  # noqa: E402
