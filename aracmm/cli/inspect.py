"""``aracmm inspect``: a part's CAD model, its part frame and a plan (or automatic points) to
:mod:`aracmm.procedures.inspect`; the report written as it goes."""

from __future__ import annotations

import sys
from typing import Any

import click

from aracmm.cli._common import FINITE, echo_json, main_group, usage_error
from aracmm.cli.kin import config_option
from aracmm.cli.link import port_option
from aracmm.config import load_model
from aracmm.machine import machine_session


@main_group.command("inspect")
@click.argument("part", type=click.Path(dir_okay=False))
@click.option(
    "--part-frame",
    "part_frame",
    type=click.Path(dir_okay=False),
    required=True,
    help="Where the part is: a part-frame file from aracmm align.",
)
@click.option(
    "--plan",
    type=click.Path(dir_okay=False),
    help="The inspection plan (TOML, docs/inspection.md): points and features, part frame.",
)
@click.option(
    "--points",
    "n_points",
    type=click.IntRange(1, 5000),
    help="Instead of a plan: this many points spread over every face the probe can reach.",
)
@click.option(
    "--tolerance",
    type=FINITE,
    default=0.1,
    show_default=True,
    help="With --points: the +- tolerance (mm) of each point's deviation.",
)
@click.option("--seed", type=int, default=0, show_default=True, help="With --points: the sample.")
@click.option(
    "-o",
    "--output",
    default="inspection",
    show_default=True,
    help="The report's files: OUTPUT.json, OUTPUT.csv (rewritten after every point) and "
    "OUTPUT.html (at the end).",
)
@click.option("--force", is_flag=True, help="Overwrite the report's files if they exist.")
@click.option(
    "--speed",
    type=FINITE,
    default=5.0,
    show_default=True,
    help="The measuring touch speed (mm/s).",
)
@click.option("--single-touch", is_flag=True, help="One touch per point (default: double).")
@click.option("--vernier", is_flag=True, help="Locate each contact finer than a joint step.")
@click.option(
    "--clearance",
    type=FINITE,
    default=10.0,
    show_default=True,
    help="How far (mm) the probe stays above the part between touches.",
)
@click.option("--dry-run", is_flag=True, help="Plan and check every touch; move nothing.")
@click.option("--json", "as_json", is_flag=True, help="Machine-readable output.")
@port_option
@config_option
def inspect_cmd(**o: Any) -> None:
    """Inspect PART (its CAD model, STL or PLY, mm) along its surface normals.

    Each point is approached along its CAD normal with the probe tilted as far as needed
    (straight down where it can), every approach, retract and transition checked against the
    CAD mesh before anything moves. The report gives each point's deviation along its normal
    and the plan's features (planes, circles, cylinders, steps, distances, angles) against
    their nominals.

    \b
    Example (the test part of the simulator's world "part"):
      aracmm align examples/inspect/part_321.toml -o part.frame.json --port "sim://?world=part"
      aracmm inspect configs/sim/meshes/inspection_part.stl --part-frame part.frame.json \\
          --plan examples/inspect/part.toml --port "sim://?world=part"
    """
    from aracmm.procedures import inspect as I
    from aracmm.procedures import inspect_files as F

    if (o["plan"] is None) == (o["n_points"] is None):
        raise usage_error("give --plan PLAN.toml or --points N (one of them)")
    for name in ("speed", "clearance", "tolerance"):
        if not o[name] > 0:
            raise usage_error(f"--{name} must be positive, got {o[name]:g}")
    model = load_model(o["config_path"])
    mesh = F.load_part(o["part"])
    part_T_base, alignment = F.load_alignment(o["part_frame"])
    if o["plan"] is not None:
        plan = F.load_plan(o["plan"], mesh)
    else:
        from aracmm.inspection.plan import InspectionPlan

        plan = InspectionPlan(points=(), source="--points")
    settings = I.InspectSettings(
        model, mesh, part_T_base, plan,
        tip_radius=model.probe.tip_radius_mm,
        effective_tip_radius=model.probe.effective_tip_radius_mm,
        touch_speed=o["speed"], single_touch=o["single_touch"], vernier=o["vernier"],
        clearance=o["clearance"],
    )  # fmt: skip
    points = None
    if o["n_points"] is not None:
        from aracmm.inspection.plan import Tolerance

        tol = Tolerance.symmetric(o["tolerance"])
        points = I.auto_points(settings, o["n_points"], tol, o["seed"])
    prep = I.prepare(settings, points, skip_unreachable=points is not None)
    n_go = sum(p is not None for p in prep.paths)
    tilted = sum(1 for p in prep.paths if p is not None and p.tilt_deg > 0)
    if o["dry_run"]:
        msg = (
            f"{n_go} touches planned, clear of the part ({tilted} with the probe tilted),"
            f" {len(prep.skipped)} skipped; dry run: nothing moved"
        )
        click.echo(msg)
        for name, why in prep.skipped.items():
            click.echo(f"  skipped {name}: {why}")
        return
    files = F.check_outputs(o["output"], o["force"])
    arm = F.arm_block(model, o["port"], o["config_path"])
    tty = sys.stderr.isatty() and not o["as_json"]

    def save(run: Any) -> None:
        arm["elapsed_s"] = round(run.elapsed_s, 1)
        report = I.report_dict(run, mesh_path=o["part"], alignment=alignment, arm=arm)
        F.write_json(files["json"], report)
        F.write_csv(files["csv"], report)
        if tty:
            done = sum(r.status != "skipped" for r in run.results)
            click.echo(f"\r  {done}/{n_go} points", nl=False, err=True)

    run = I.InspectRun(prep, I.initial_results(prep))
    try:
        with machine_session(o["port"], model) as machine:
            run = I.run_inspect(machine, prep, on_point=save, run=run)
    except BaseException:
        done = sum(r.status != "skipped" for r in run.results)
        lead = "\n" if tty else ""
        click.echo(
            f"{lead}inspection stopped at point {run.current!r}: {done} of {n_go} points"
            f" measured, saved in {files['json']} and {files['csv']}",
            err=True,
        )
        raise
    finally:
        save(run)
        report = I.report_dict(run, mesh_path=o["part"], alignment=alignment, arm=arm)
        F.write_html(files["html"], report, mesh)
        if tty and run.completed:
            click.echo("", err=True)
    if o["as_json"]:
        echo_json({"files": {k: str(v) for k, v in files.items()}, **report})
        return
    _print(report, files)


def _print(report: dict[str, Any], files: dict[str, Any]) -> None:
    s = report["summary"]
    worst = s.get("max_abs_deviation_mm")
    click.echo(
        f"{s['points']} points: {s['ok']} ok, {s['out']} out of tolerance, {s['missing']}"
        f" missing, {s['failed']} failed, {s['skipped']} skipped; largest deviation"
        f" {'-' if worst is None else f'{worst:.4f} mm'}; arm time {s['elapsed_s']:.1f} s"
    )
    for f in report["features"]:
        meas = "-" if f["measured"] is None else f"{f['measured']:.4f}"
        nom = "-" if f["nominal"] is None else f"{f['nominal']:.4f}"
        verdict = {True: "pass", False: "FAIL", None: ""}[f["pass"]]
        note = f"  ({f['note']})" if f["note"] and f["measured"] is None else ""
        click.echo(
            f"  {f['name']:<16}{f['quantity']:<14}{nom:>11}{meas:>11} {f['unit']:<4}{verdict}{note}"
        )
    click.echo("  " + "  ".join(str(v) for v in files.values()))
