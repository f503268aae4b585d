"""``aracmm calibrate``: options to :mod:`aracmm.procedures.calibrate` settings, the
measurement on the arm (journaled), the identification and its report; ``--write`` puts the
calibrated model into the config (with a backup)."""

from __future__ import annotations

import sys
from dataclasses import replace
from pathlib import Path
from typing import Any

import click

from aracmm.calibration.planfile import load_plan
from aracmm.cli._common import echo_json, main_group
from aracmm.cli.kin import config_option
from aracmm.cli.link import port_option
from aracmm.config import default_config_path, load_model, write_calibration
from aracmm.errors import AracmmError
from aracmm.machine import machine_session
from aracmm.procedures import calibrate as C
from aracmm.procedures import rezero as RZ


def _progress(enabled: bool) -> Any:
    if not enabled:
        return None

    def show(k: int, n: int, name: str) -> None:
        click.echo(f"\r  pose {k}/{n} on {name}   ", nl=False, err=True)
        if k == n:
            click.echo("", err=True)

    return show


@main_group.command("calibrate")
@click.option(
    "--plan",
    "plan_path",
    type=click.Path(dir_okay=False),
    default=None,
    help="Calibration plan (TOML): the artefacts, their positions and sizes, the pose count"
    " (examples/calibration/plan.toml). Not needed with --rezero.",
)
@click.option(
    "--write", is_flag=True, help="Write the calibrated model into the config (with a backup)."
)
@click.option(
    "--check", is_flag=True, help="Measure the held-out poses only and report the model's fit."
)
@click.option(
    "--rezero",
    is_flag=True,
    help="Re-identify only the joint zeros on the reference sphere (after a homing).",
)
@click.option(
    "--find",
    is_flag=True,
    help="Find every sphere first (long searches): for an arm whose model is millimetres off.",
)
@click.option("--dry-run", is_flag=True, help="Plan, check and estimate; move nothing.")
@click.option(
    "--journal",
    type=click.Path(dir_okay=False),
    default=None,
    help="Where the measured poses are kept (default: beside the plan, .journal.jsonl);"
    " an interrupted run resumes from it.",
)
@click.option("--json", "as_json", is_flag=True, help="Machine-readable output.")
@port_option
@config_option
def calibrate_cmd(**o: Any) -> None:
    """Calibrate the arm's kinematics with its own probe.

    The arm touches reference spheres and a ball bar (the plan) from many poses chosen for
    observability, identifies the errors of its kinematic model (joint zeros, lengths, twists,
    the J2/J3 tilt, the base and the tool), and validates them on held-out poses. Nothing is
    written without --write. Every pose is checked before anything moves.

    Example: aracmm calibrate --plan examples/calibration/plan.toml \\
    --port "sim://?world=calibration&errors=realistic&seed=1" --config my-ar3.toml --write
    """
    config = Path(o["config_path"]) if o["config_path"] else default_config_path()
    model = load_model(config)
    if o["write"] and not o["dry_run"] and not config.is_file():
        raise AracmmError(f"{config}: --write needs a config file to write into")
    r = model.probe.effective_tip_radius_mm
    if o["rezero"]:
        _rezero(o, model, config, r)
        return
    if o["plan_path"] is None:
        raise AracmmError("calibrate needs --plan FILE (or --rezero)")
    plan = load_plan(o["plan_path"])
    settings = C.CalibrateSettings(model, plan, r, find=o["find"])
    if o["find"]:  # the ordinary touch: see docs/calibration.md, "Finding the spheres"
        settings = replace(settings, cycle=replace(settings.cycle, vernier=False))
    planned = C.plan_calibration(settings)
    if o["check"]:
        planned = C.CalibrationPlanned(
            tuple(p for p in planned.poses if p.kind == "heldout"),
            planned.names, planned.condition, planned.o1, planned.candidates,
        )  # fmt: skip
    estimate = C.estimate_arm_time_s(settings, planned)
    if o["dry_run"]:
        out = {
            "poses": planned.count("id"), "heldout_poses": planned.count("heldout"),
            "candidates": planned.candidates, "parameters": list(planned.names),
            "condition": planned.condition, "observability_o1": planned.o1,
            "estimated_arm_time_s": round(estimate, 1),
        }  # fmt: skip
        if o["as_json"]:
            echo_json(out)
        else:
            click.echo(
                f"{out['poses']} poses + {out['heldout_poses']} held out (of"
                f" {planned.candidates} reachable), {len(planned.names)} parameters,"
                f" condition {planned.condition:.3g}; about {estimate / 60:.0f} min of arm"
                " time; every pose reachable"
            )
        return
    jpath = (
        Path(o["journal"])
        if o["journal"]
        else Path(o["plan_path"]).with_suffix(
            ".check.journal.jsonl" if o["check"] else ".journal.jsonl"
        )
    )
    journal = C.CalibrationJournal(jpath, C.plan_digest(settings, planned))
    if not o["as_json"]:
        click.echo(
            f"calibrating: {len(planned.poses)} poses, about {estimate / 60:.0f} min of arm"
            f" time; journal {jpath}" + (" (resumed)" if journal.records else ""),
            err=True,
        )
    with machine_session(o["port"], model) as machine:
        got = C.measure_touches(
            machine, settings, planned, journal, _progress(sys.stderr.isatty() and not o["as_json"])
        )
    if o["check"]:
        check = C.check_calibration(settings, planned, got.q, got.arm_time_s, got.dirs)
        echo_json(check.to_dict()) if o["as_json"] else click.echo(check.summary())
        return
    run = C.identify_calibration(settings, planned, got.q, got.arm_time_s, got.dirs, got.bracket_mm)
    backup = write_calibration(config, run.calibration) if o["write"] else None
    if o["as_json"]:
        echo_json({**run.to_dict(), "written": str(config) if backup else None})
        return
    click.echo(run.summary())
    if backup is not None:
        click.echo(f"written into {config} (the old file is {backup.name})")
    else:
        click.echo("not written (add --write to use it)")


def _rezero(o: dict[str, Any], model: Any, config: Path, r: float) -> None:
    settings = RZ.rezero_settings(model, r)
    planned = RZ.plan_rezero(settings)
    if o["dry_run"]:
        est = C.estimate_arm_time_s(settings, planned)
        click.echo(f"{len(planned.poses)} poses on the reference sphere, about {est:.0f} s")
        return
    with machine_session(o["port"], model) as machine:
        run = RZ.run_rezero(machine, settings, planned)
    backup = write_calibration(config, run.calibration) if o["write"] else None
    if o["as_json"]:
        echo_json({**run.to_dict(), "written": str(config) if backup else None})
        return
    click.echo(_rezero_summary(run))
    click.echo(f"written into {config}" if backup else "not written (add --write to use it)")


def _rezero_summary(run: RZ.RezeroRun) -> str:
    d = run.to_dict()
    changes = ", ".join(
        f"J{j} {dd:+.4f}°" for j, dd in zip(d["joints"], d["delta_deg"], strict=True)
    )
    return (
        f"re-zeroed on the reference sphere ({run.poses} poses, {run.arm_time_s:.0f} s):"
        f" {changes}; residual {d['rms_before_mm']:.4f} -> {d['rms_mm']:.4f} mm RMS"
    )


def rezero_plan(model: Any, config: Path) -> tuple[C.CalibrateSettings, C.CalibrationPlanned]:
    """``aracmm home --rezero``: the re-reference planned and checked before homing (the
    config must be a file with a calibration that names its reference sphere)."""
    if not config.is_file():
        raise AracmmError(f"{config}: --rezero needs a config file to write into")
    settings = RZ.rezero_settings(model, model.probe.effective_tip_radius_mm)
    return settings, RZ.plan_rezero(settings)


def home_rezero(
    arm: Any, config: Path, planned: tuple[C.CalibrateSettings, C.CalibrationPlanned]
) -> dict[str, Any]:
    """After ``aracmm home``: re-reference on the same connection, write the config."""
    from aracmm.machine import ArmMachine

    settings, poses = planned
    run = RZ.run_rezero(ArmMachine(arm), settings, poses)
    backup = write_calibration(config, run.calibration)
    return {
        **run.to_dict(),
        "written": str(config),
        "backup": str(backup),
        "summary": _rezero_summary(run) + f"; written into {config} (old: {backup.name})",
    }
