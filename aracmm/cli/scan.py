"""``aracmm scan`` and ``aracmm probe-point``."""

from __future__ import annotations

import math
import sys
import time
from pathlib import Path
from typing import Any

import click
import numpy as np

from aracmm import kinematics as K
from aracmm import transforms as tf
from aracmm.cli._common import NUMBERS, echo_json, main_group, usage_error
from aracmm.cli.kin import config_option
from aracmm.cli.link import port_option
from aracmm.config import load_model
from aracmm.errors import AracmmError
from aracmm.machine import ArmMachine, ensure_ready, open_arm
from aracmm.planning import ProbeCycle, RetractPolicy, ScanGrid, touch_statistics
from aracmm.scan import (
    EstimatingMachine,
    Journal,
    ScanError,
    ScanProgress,
    ScanSettings,
    build_surface,
    check_grid,
    describe_problems,
    journal_params,
    output_paths,
    run_scan,
    write_outputs,
)

_CYCLE = ProbeCycle()  # the defaults, one source: aracmm.planning
_RETRACT = RetractPolicy()
_SETTINGS_TRAVEL = ScanSettings.__dataclass_fields__["travel_speed"].default


class _Progress:
    """points done of total, rate and time left, on a terminal only (quiet in a pipe)."""

    def __init__(self, enabled: bool) -> None:
        self.enabled = enabled
        self.last = 0.0

    def __call__(self, p: ScanProgress) -> None:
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
    type=float,
    metavar="X Y Z",
    help="The first grid point (mm); its Z is where approaches start.",
)
@click.option("--rows", type=int, help="Points along each column (along +X).")
@click.option("--cols", type=int, help="Number of columns (along +Y).")
@click.option("--pitch", type=float, help="Grid pitch in both directions (mm).")
@click.option("--pitch-row", type=float, help="Pitch between rows, along +X (mm).")
@click.option("--pitch-col", type=float, help="Pitch between columns, along +Y (mm).")
@click.option(
    "--max-travel",
    type=float,
    default=30.0,
    show_default=True,
    help="How far below the corner height the probe searches before a point counts"
    " as no contact (mm).",
)
@click.option(
    "--approach",
    nargs=3,
    type=float,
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
    "--fast-speed",
    type=float,
    default=_CYCLE.fast_speed,
    show_default=True,
    help="First (searching) touch speed of a double touch (mm/s).",
)
@click.option(
    "--touch-speed",
    type=float,
    default=_CYCLE.touch_speed,
    show_default=True,
    help="Measuring touch speed (mm/s).",
)
@click.option(
    "--backoff",
    type=float,
    default=_CYCLE.backoff,
    show_default=True,
    help="Back-off before the slow touch (mm).",
)
@click.option(
    "--travel-speed",
    type=float,
    default=_SETTINGS_TRAVEL,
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
    type=float,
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
    type=float,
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
    help="Complete an interrupted scan from its journal (other grid options ignored).",
)
@click.option(
    "--dry-run",
    is_flag=True,
    help="Check and estimate the plan (a flat part at --expect-z); move nothing.",
)
@click.option(
    "--expect-z",
    type=float,
    default=None,
    help="Height of the part for --dry-run's estimate (default: half the search).",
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

    Example (the paper's wing on the simulator):
    aracmm scan --corner 263 -72 40 --rows 20 --cols 25 --pitch 6 --max-travel 40 -o wing.stl
    """
    model = load_model(o["config_path"])
    if o["resume"]:
        journal = Journal.open(o["resume"])
        settings = ScanSettings.from_params(journal.params)
        stl = journal.params.get("output", str(Path(o["resume"]).with_suffix("")) + ".stl")
        # the journal's port unless one was given on the command line or in $ARACMM_PORT
        given = click.get_current_context().get_parameter_source("port")
        explicit = given is not None and given.name != "DEFAULT"
        port = o["port"] if explicit else journal.params.get("port", o["port"])
        ascii_stl = bool(journal.params.get("ascii", False))
        if journal.params.get("config") != str(model.source):
            raise ScanError(
                f"{o['resume']}: the journal was made with {journal.params.get('config')}, not "
                f"{model.source}; pass --config {journal.params.get('config')}"
            )
    else:
        settings = _settings_from_options(o)
        stl, port, ascii_stl = o["output"], o["port"], o["ascii_stl"]
        journal = None
    grid = settings.grid
    problems = check_grid(model, grid)
    if problems:
        raise AracmmError(describe_problems(problems))
    tip_r = model.probe.effective_tip_radius_mm
    if o["dry_run"]:
        _dry_run(model, settings, tip_r, o["expect_z"], o["as_json"])
        return
    paths = output_paths(stl)
    if journal is None:
        Path(paths["stl"]).parent.mkdir(parents=True, exist_ok=True)
        extra = {
            "output": str(stl),
            "port": port,
            "ascii": ascii_stl,
            "config": str(model.source),
            "tip_radius_mm": tip_r,
        }
        journal = Journal.create(paths["journal"], journal_params(settings, extra))

    wall0 = time.monotonic()
    try:
        with open_arm(port, model) as arm:
            ensure_ready(arm)
            machine = ArmMachine(arm, grid.approach_unit)
            machine.travel(grid.starts()[0, 0], settings.travel_speed)
            m0 = machine.elapsed_s()
            progress = _Progress(sys.stderr.isatty() and not o["as_json"])
            latest = run_scan(machine, settings, journal, tip_r, progress)
            arm_s = machine.elapsed_s() - m0
            link = arm.stats.as_dict() if hasattr(arm.stats, "as_dict") else {}
            info = arm.info
            moves = {
                "lines": machine.lines,
                "segments": machine.segments,
                "joint_fallbacks": machine.joint_fallbacks,
                "split_searches": machine.split_searches,
            }
    except AracmmError as exc:
        done = len(journal.latest())
        raise ScanError(
            f"{exc} ({done} of {grid.n_points} points are in {journal.path}; "
            f"resume with aracmm scan --resume {journal.path})"
        ) from None
    surf = build_surface(grid, latest, tip_r)
    counts = {s: int(np.sum(surf.status == s)) for s in ("ok", "missing", "failed")}
    report = {
        "kind": "aracmm-scan-report",
        "parameters": journal.params,
        "counts": counts,
        "triangles": len(surf.faces),
        "tip_radius_mm": tip_r,
        "arm_time_s": arm_s,
        "arm_clock_start_s": m0,
        "wall_time_s": time.monotonic() - wall0,
        "link": link,
        "moves": moves,
        "firmware": getattr(info, "firmware", None) if info is not None else None,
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
    written = write_outputs(surf, stl, ascii_stl=ascii_stl, report=report)
    summary = {
        "points": grid.n_points,
        **counts,
        "triangles": len(surf.faces),
        "arm_time_s": round(arm_s, 3),
        "files": {k: str(v) for k, v in written.items()},
    }
    if o["as_json"]:
        echo_json(summary)
        return
    click.echo(
        f"scanned {grid.n_points} points: {counts['ok']} ok, {counts['missing']} missing,"
        f" {counts['failed']} failed; {len(surf.faces)} triangles; arm time {arm_s:.1f} s"
    )
    for k in ("stl", "ply", "centres_ply", "csv", "report"):
        click.echo(f"  {written[k]}")


def _settings_from_options(o: dict[str, Any]) -> ScanSettings:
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
    cycle = ProbeCycle(
        double_touch=not o["single_touch"], fast_speed=o["fast_speed"],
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
    return ScanSettings(grid, cycle, retract, o["travel_speed"], o["stop_on_miss"])


def _dry_run(
    model: Any, settings: ScanSettings, tip_r: float, expect_z: float | None, as_json: bool
) -> None:
    import tempfile

    grid = settings.grid
    h = (grid.corner_height - grid.max_travel / 2) if expect_z is None else expect_z
    start = grid.starts()[0, 0]
    q0 = K.ik(model.kinematics, tf.approach_poses(start[None], grid.approach_unit)).joints[0]
    est = EstimatingMachine(model, grid.approach_unit, q0, h, tip_r)
    with tempfile.TemporaryDirectory() as d:
        j = Journal.create(Path(d) / "dry.journal.jsonl", journal_params(settings, {}))
        latest = run_scan(est, settings, j, tip_r)
    out = {
        "points": grid.n_points,
        "reachable": True,
        "estimated_arm_time_s": round(est.clock, 2),
        "travel_distance_mm": round(est.travel_mm, 1),
        "lines": est.lines,
        "assumed_part_height_mm": float(h),
        "corner_height_mm": float(grid.corner_height),
        "search_end_height_mm": float(grid.corner_height - grid.max_travel),
        "missing_in_estimate": sum(r.status != "ok" for r in latest.values()),
        "double_touch": settings.cycle.double_touch,
    }
    if as_json:
        echo_json(out)
        return
    click.echo(
        f"plan: {grid.rows} x {grid.cols} = {grid.n_points} points, every approach start and"
        f" search end reachable"
    )
    click.echo(
        f"estimate (a flat part at height {h:g} mm): arm time {est.clock:.1f} s"
        f" ({est.clock / 60:.1f} min), travel {est.travel_mm / 1000:.2f} m, {est.lines} lines"
    )
    click.echo("dry run: nothing moved")


@main_group.command("probe-point", context_settings=NUMBERS)
@click.option(
    "--at",
    "at",
    nargs=3,
    type=float,
    required=True,
    metavar="X Y Z",
    help="The expected surface point (mm).",
)
@click.option(
    "--direction",
    nargs=3,
    type=float,
    default=(0.0, 0.0, -1.0),
    show_default=True,
    metavar="DX DY DZ",
    help="Approach direction.",
)
@click.option("--repeat", type=int, default=1, show_default=True, help="Number of touches.")
@click.option(
    "--standoff",
    type=float,
    default=_CYCLE.touch_speed,
    show_default=True,
    help="Start this far before the expected point (mm).",
)
@click.option(
    "--max-travel",
    type=float,
    default=10.0,
    show_default=True,
    help="Search this far past the expected point (mm).",
)
@click.option(
    "--speed",
    type=float,
    default=_CYCLE.touch_speed,
    show_default=True,
    help="Measuring touch speed (mm/s).",
)
@click.option("--single-touch", is_flag=True, help="No fast first touch.")
@click.option("--json", "as_json", is_flag=True, help="Machine-readable output.")
@port_option
@config_option
def probe_point_cmd(**o: Any) -> None:
    """Measure one point: approach along --direction to a contact, report it.

    Reports the ball centre and the touched point (the centre moved by the tip radius along the
    approach: a single point has no neighbours to estimate the surface normal from). With
    --repeat N, the statistics of the N touches along the approach and per axis.

    Example: aracmm probe-point --at 300 0 16 --repeat 10
    """
    model = load_model(o["config_path"])
    d = np.asarray(o["direction"], dtype=float)
    if not np.all(np.isfinite(d)) or np.linalg.norm(d) < 1e-9:
        raise usage_error("--direction must be a non-zero vector")
    d /= np.linalg.norm(d)
    if o["repeat"] < 1:
        raise usage_error(f"--repeat must be at least 1, got {o['repeat']}")
    for name in ("standoff", "max_travel", "speed"):
        if not o[name] > 0:
            raise usage_error(f"--{name.replace('_', '-')} must be positive, got {o[name]:g}")
    at = np.asarray(o["at"], dtype=float)
    r = model.probe.effective_tip_radius_mm
    start = at - (o["standoff"] + r) * d
    end = at + (o["max_travel"] - r) * d
    for where, p in (("start", start), ("end", end)):
        res = K.ik(model.kinematics, tf.approach_poses(p[None], d))
        if not res.ok[0]:
            raise AracmmError(
                f"unreachable: the approach {where} "
                + K.explain_failure(model.kinematics, res, 0, list(map(float, p)))
            )

    cycle = ProbeCycle(double_touch=not o["single_touch"], touch_speed=o["speed"])
    centres = []
    with open_arm(o["port"], model) as arm:
        ensure_ready(arm)
        m = ArmMachine(arm, d)
        m.travel_to_start(start, 60.0)
        for _ in range(o["repeat"]):
            first = m.probe(end, cycle.fast_speed if cycle.double_touch else cycle.touch_speed)
            c = first
            if cycle.double_touch:
                m.move(first - cycle.backoff * d, cycle.touch_speed)
                c = m.probe(first + cycle.backoff * d, cycle.touch_speed)
            centres.append(c)
            m.move(c - (o["standoff"]) * d, 60.0)
    cs = np.array(centres)
    pts = cs + r * d
    along = pts @ d
    out: dict[str, Any] = {
        "centre": cs.mean(axis=0) if len(cs) > 1 else cs[0],
        "point": pts.mean(axis=0) if len(pts) > 1 else pts[0],
        "direction": d,
        "n": len(cs),
        "touches": pts,
    }
    if len(cs) > 1:
        out["along_direction"] = touch_statistics(along - float(at @ d))
        out["per_axis"] = {ax: touch_statistics(pts[:, i]) for i, ax in enumerate("xyz")}
    if o["as_json"]:
        echo_json(out)
        return
    p = out["point"]
    click.echo(f"point: X {p[0]:.4f}  Y {p[1]:.4f}  Z {p[2]:.4f} mm  ({len(cs)} touch(es))")
    c = out["centre"]
    click.echo(f"ball centre: X {c[0]:.4f}  Y {c[1]:.4f}  Z {c[2]:.4f} mm")
    if len(cs) > 1:
        s = out["along_direction"]
        click.echo(
            f"along the approach (from --at): mean {s['mean']:+.4f}  median {s['median']:+.4f}"
            f"  std {s['std']:.4f}  range {s['range']:.4f}  min {s['min']:+.4f}"
            f"  max {s['max']:+.4f} mm"
        )
