"""``aracmm scan``: options to :mod:`aracmm.procedures.scan` settings, the job run on the arm,
the summary printed."""

from __future__ import annotations

import math
import sys
import time
from typing import Any

import click

from aracmm.cli._common import FINITE, NUMBERS, echo_json, main_group, usage_error
from aracmm.cli.kin import config_option
from aracmm.cli.link import port_option
from aracmm.config import load_model
from aracmm.errors import AracmmError
from aracmm.machine import TRAVEL_SPEED_MM_S, machine_session
from aracmm.planning import ProbeCycle, RetractPolicy, ScanGrid, choose_cycle
from aracmm.procedures import align as A
from aracmm.procedures import scan as S
from aracmm.procedures import scan_report as R

_CYCLE = ProbeCycle()  # the defaults, one source: aracmm.planning
_RETRACT = RetractPolicy()
_GRID_MAX_TRAVEL = ScanGrid.__dataclass_fields__["max_travel"].default


class _Progress:
    """points done of total, rate and time left, on a terminal only (quiet in a pipe)."""

    def __init__(self, enabled: bool) -> None:
        self.enabled = enabled
        self.last = 0.0

    def __call__(self, p: S.ScanProgress) -> None:
        if not self.enabled:
            return
        now = time.monotonic()
        if now - self.last < 0.2 and p.done < p.total:
            return
        self.last = now
        rate = p.done / p.wall_s if p.wall_s > 0 else 0.0
        left = (p.total - p.done) / rate if rate > 0 else math.inf
        eta = f"{int(left // 60)}:{int(left % 60):02d}" if math.isfinite(left) else "--:--"
        sys.stderr.write(
            f"\r  {p.done}/{p.total} points  {rate:5.1f} pt/s  arm time {p.machine_s:7.1f} s"
            f"  left {eta}   "
        )
        if p.done == p.total:
            sys.stderr.write("\n")
        sys.stderr.flush()


@main_group.command("scan", context_settings=NUMBERS)
@click.option(
    "--corner",
    nargs=3,
    type=FINITE,
    metavar="X Y Z",
    help="The first grid point (mm), or @NAME: a point taught with aracmm teach; its Z is"
    " where approaches start.",
)
@click.option("--rows", type=int, help="Points along each column (along +X).")
@click.option("--cols", type=int, help="Number of columns (along +Y).")
@click.option("--pitch", type=FINITE, help="Grid pitch in both directions (mm).")
@click.option("--pitch-row", type=FINITE, help="Pitch between rows, along +X (mm).")
@click.option("--pitch-col", type=FINITE, help="Pitch between columns, along +Y (mm).")
@click.option(
    "--max-travel",
    type=FINITE,
    default=_GRID_MAX_TRAVEL,
    show_default=True,
    help="How far below the corner height the probe searches before a point counts"
    " as no contact (mm).",
)
@click.option(
    "--approach",
    nargs=3,
    type=FINITE,
    default=(0.0, 0.0, -1.0),
    show_default=True,
    metavar="DX DY DZ",
    help="Approach direction (default straight down).",
)
@click.option(
    "--single-touch",
    is_flag=True,
    help="One touch per point at --touch-speed (default: fast touch, back off, slow touch).",
)
@click.option(
    "--fast-touch",
    is_flag=True,
    help="One touch per point at --fast-speed, corrected by the probe's trigger lag (measured"
    " by aracmm qualify): a quarter less arm time.",
)
@click.option(
    "--fast-speed",
    type=FINITE,
    default=_CYCLE.fast_speed,
    show_default=True,
    help="First (searching) touch speed of a double touch (mm/s).",
)
@click.option(
    "--touch-speed",
    type=FINITE,
    default=_CYCLE.touch_speed,
    show_default=True,
    help="Measuring touch speed (mm/s).",
)
@click.option(
    "--backoff",
    type=FINITE,
    default=_CYCLE.backoff,
    show_default=True,
    help="Back-off before the slow touch (mm).",
)
@click.option(
    "--travel-speed",
    type=FINITE,
    default=TRAVEL_SPEED_MM_S,
    show_default=True,
    help="Speed between points (mm/s).",
)
@click.option("--repeat", type=int, default=1, show_default=True, help="Touches per point.")
@click.option(
    "--stat",
    type=click.Choice(["median", "mean"]),
    default="median",
    show_default=True,
    help="How repeated touches are combined.",
)
@click.option(
    "--spread-tol",
    type=FINITE,
    default=None,
    help="Re-measure a point whose touches spread more than this (mm).",
)
@click.option(
    "--retries",
    type=int,
    default=2,
    show_default=True,
    help="Re-measurements allowed per point (with --spread-tol).",
)
@click.option("--raster", is_flag=True, help="Every column in the same direction (no serpentine).")
@click.option(
    "--fixed-retract", is_flag=True, help="Always retract to the corner height (the paper's plan)."
)
@click.option(
    "--clearance",
    type=FINITE,
    default=_RETRACT.clearance,
    show_default=True,
    help="Retract this far above the surface measured around the next point (mm).",
)
@click.option("--stop-on-miss", is_flag=True, help="Stop at the first point without contact.")
@click.option(
    "-o",
    "--output",
    type=click.Path(dir_okay=False),
    default="scan.stl",
    show_default=True,
    help="STL to write; .ply, _centres.ply, .csv, .report.json and .journal.jsonl go beside it.",
)
@click.option("--ascii", "ascii_stl", is_flag=True, help="ASCII STL instead of binary.")
@click.option(
    "--resume",
    "resume",
    type=click.Path(dir_okay=False),
    help="Complete an interrupted scan from its journal (other grid options ignored); the"
    " outputs go beside the journal unless -o is given.",
)
@click.option(
    "--outputs-only",
    is_flag=True,
    help="With --resume: write the outputs from the journal alone, without an arm (points not"
    " measured yet are 'pending' in the CSV).",
)
@click.option(
    "--force",
    "--overwrite",
    "force",
    is_flag=True,
    help="Overwrite outputs that already exist (never a journal).",
)
@click.option(
    "--dry-run",
    is_flag=True,
    help="Check and estimate the plan (a flat part at --expect-z); move nothing.",
)
@click.option(
    "--expect-z",
    type=FINITE,
    default=None,
    help="Height of the part for --dry-run's estimate (default: half the search).",
)
@click.option(
    "--part-frame",
    type=click.Path(dir_okay=False),
    default=None,
    metavar="FILE",
    help="A part-frame file from aracmm align: also write STEM.part.stl, the scan in the "
    "part's frame (the outputs and the grid stay in the arm's base frame).",
)
@click.option(
    "--refine",
    type=FINITE,
    metavar="TOL",
    help="Then add points where the surface departs from the triangles by more than TOL mm"
    " (down to a quarter of the pitch; docs/scanning.md, 'Adaptive refinement').",
)
@click.option("--budget", type=int, help="With --refine: at most this many points added.")
@click.option(
    "--html",
    type=click.Path(dir_okay=False),
    metavar="FILE",
    help="Also write the self-contained HTML report, its .inspection.json and .inspection.csv.",
)
@click.option("--json", "as_json", is_flag=True, help="Machine-readable summary.")
@port_option
@config_option
def scan_cmd(**o: Any) -> None:
    """Scan a part on a grid: probe every point, write STL, PLY, CSV and a report.

    The corner is the first point; rows step along +X by --pitch-row, columns along +Y by
    --pitch-col, column after column (serpentine). Between points the probe rises only as far
    as the surface measured around the next point requires. Every point is in the journal on
    disk before the next move: an interrupted scan is completed with --resume JOURNAL.

    \b
    Example (the first 8 x 10 points of the paper's 20 x 25 wing grid, on the simulator):
      aracmm scan --corner 263 -72 40 --rows 8 --cols 10 --pitch 6 --max-travel 40 -o wing.stl
    """
    ctx = click.get_current_context()
    config = o["config_path"]
    if o["resume"] and not _given(ctx, "config_path"):
        config = S.journal_config(o["resume"]) or config  # the one the scan began with
    model = load_model(config)
    if o["outputs_only"] and not o["resume"]:
        raise usage_error("--outputs-only needs --resume JOURNAL (the journal to write from)")
    if o["resume"] and (o["refine"] is not None or o["budget"] is not None):
        raise usage_error("--refine and --budget come from the journal with --resume")
    if o["resume"]:
        # the journal's port unless one was given on the command line or in $ARACMM_PORT
        explicit = _given(ctx, "port")
        output = o["output"] if _given(ctx, "output") else None
        job = S.resume_job(
            model, o["resume"], o["port"], explicit, output=output, overwrite=o["force"],
            outputs_only=o["outputs_only"], world_digest=_world_digest,
        )  # fmt: skip
    else:
        settings = _settings_from_options(o, model.probe.lag_qualified)
        job = S.new_job(
            model, settings, o["output"], o["port"], o["ascii_stl"], overwrite=o["force"],
            world_sha256=_world_digest(o["port"]), dry_run=o["dry_run"], refine=o["refine"],
            budget=o["budget"],
        )  # fmt: skip
    frame = None if o["part_frame"] is None else A.load_part_frame(o["part_frame"])
    if frame is not None and not o["dry_run"]:
        A.check_part_copy(job.stl, o["force"])
    try:
        if o["html"] is not None and not o["dry_run"]:
            R.check_html_target(o["html"], job.stl, overwrite=o["force"])
        if o["outputs_only"]:
            result = S.write_results(job, S.outputs_only_run(job))
        else:
            S.check_job(model, job)
            if o["dry_run"]:
                _dry_run(model, job, o["expect_z"], o["as_json"])
                return
            result = _run(model, job, o["as_json"])
    finally:
        job.close()
    part_copy = None
    if frame is not None and "stl" in result.files:
        part_copy = str(A.write_part_copy(result.files["stl"], frame, o["force"]))
    html = None if o["html"] is None else R.write_scan_report(o["html"], model, job, result)
    if o["as_json"]:
        summary = result.to_dict()
        if html is not None:
            summary["files"].update(html=html[0], html_json=html[1], html_csv=html[2])
        if part_copy is not None:
            summary["files"]["part_stl"] = part_copy
        echo_json(summary)
        return
    counts, n = result.counts, result.points
    pending = n - sum(counts.values())
    arm = f"; arm time {result.arm_time_s:.1f} s" if math.isfinite(result.arm_time_s) else ""
    click.echo(
        f"scanned {n} points: {counts['ok']} ok, {counts['missing']} missing,"
        f" {counts['failed']} failed"
        + (f", {pending} pending" if pending else "")
        + f"; {result.triangles} triangles{arm}"
    )
    if "stl" not in result.files:
        click.echo("  no STL: no triangle can be made (fewer than 2 x 2 neighbouring points)")
    for k in S.OUTPUT_KINDS:
        if k in result.files:
            click.echo(f"  {result.files[k]}")
    if part_copy is not None:
        click.echo(f"  {part_copy} (in the part frame of {o['part_frame']})")
    for f in html or ():
        click.echo(f"  {f}")


def _given(ctx: click.Context, name: str) -> bool:
    """Whether option ``name`` came from the command line or the environment."""
    source = ctx.get_parameter_source(name)
    return source is not None and source.name != "DEFAULT"


def _world_digest(port: str) -> str | None:
    """The SHA-256 of the world file a ``sim://`` port simulates (None for other ports): a
    resume notices a world changed under the same name."""
    if not port.lower().startswith("sim:"):
        return None
    from aracmm.sim.port import parse_sim_url, world_path

    try:
        return S.file_digest(world_path(parse_sim_url(port).world))
    except AracmmError:
        return None  # a bad URL: opening the port says what is wrong


def _run(model: Any, job: S.ScanJob, as_json: bool) -> S.ScanResult:
    """The job on the arm: the port opened, then the journal created (a port that cannot be
    opened leaves no journal behind), every point measured, the outputs written."""
    wall0 = time.monotonic()
    try:
        with machine_session(job.port, model, job.settings.grid.approach_unit) as machine:
            job = S.create_journal(job)
            progress = _Progress(sys.stderr.isatty() and not as_json)
            run = S.run_job(machine, job, progress, wall_start=wall0)
    except (AracmmError, KeyboardInterrupt) as exc:
        err = job.interrupted(exc)
        if job.journal is not None and job.complete():
            # every point is on disk: a failure after the last one (the final retract) must
            # not cost the outputs
            try:
                S.write_results(job, S.outputs_only_run(job))
                err = S.ScanError(f"{exc} (every point was measured; the outputs are written)")
            except AracmmError:
                pass
        job.close()
        raise err from None
    try:
        return S.write_results(job, run)
    except AracmmError as exc:
        raise S.ScanError(
            f"{exc}; every point is in {job.journal_path}: write the outputs with aracmm scan"
            f" --resume {job.journal_path} --outputs-only"
        ) from None
    finally:
        job.close()


def _settings_from_options(o: dict[str, Any], lag_qualified: bool) -> S.ScanSettings:
    if o["corner"] is None or o["rows"] is None or o["cols"] is None:
        raise usage_error("scan needs --corner X Y Z, --rows and --cols (or --resume JOURNAL)")
    pr = o["pitch_row"] if o["pitch_row"] is not None else o["pitch"]
    pc = o["pitch_col"] if o["pitch_col"] is not None else o["pitch"]
    if pr is None or pc is None:
        raise usage_error("scan needs --pitch (or --pitch-row and --pitch-col) in mm")
    grid = ScanGrid(
        tuple(o["corner"]), o["rows"], o["cols"], pr, pc, o["max_travel"],
        approach=tuple(o["approach"]), serpentine=not o["raster"],
    )  # fmt: skip
    spread = o["spread_tol"] if o["spread_tol"] is not None else math.inf
    if o["single_touch"] and o["fast_touch"]:
        raise usage_error("--single-touch and --fast-touch exclude each other")
    mode = "single" if o["single_touch"] else "fast" if o["fast_touch"] else "double"
    cycle = choose_cycle(
        mode, lag_qualified, fast_speed=o["fast_speed"],
        touch_speed=o["touch_speed"], backoff=o["backoff"], repeats=o["repeat"],
        statistic=o["stat"], spread_tol=spread,
        retries=o["retries"] if o["spread_tol"] is not None else 0,
    )  # fmt: skip
    if not o["travel_speed"] > 0:
        raise usage_error(f"--travel-speed must be positive, got {o['travel_speed']:g}")
    if not o["clearance"] > 0:
        raise usage_error(f"--clearance must be positive, got {o['clearance']:g}")
    retract = RetractPolicy(
        clearance=o["clearance"], slope_factor=_RETRACT.slope_factor, fixed=o["fixed_retract"],
        lift=_RETRACT.lift,
    )  # fmt: skip
    return S.ScanSettings(grid, cycle, retract, o["travel_speed"], o["stop_on_miss"])


def _dry_run(model: Any, job: S.ScanJob, expect_z: float | None, as_json: bool) -> None:
    est = S.dry_run(model, job.settings, job.tip_radius_mm, expect_z)
    if as_json:
        echo_json(est.to_dict())
        return
    for line in est.lines_of_text(job.refine is not None):
        click.echo(line)
