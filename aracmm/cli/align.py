"""``aracmm align``: a plan of datum features to :mod:`aracmm.procedures.align`, the touches on
the arm, the part frame written and printed."""

from __future__ import annotations

from typing import Any

import click
import numpy as np

from aracmm import transforms as tf
from aracmm.cli._common import echo_json, main_group
from aracmm.cli.kin import config_option
from aracmm.cli.link import port_option
from aracmm.config import load_model
from aracmm.machine import machine_session
from aracmm.procedures import align as A


@main_group.command("align")
@click.argument("plan", type=click.Path(dir_okay=False))
@click.option(
    "-o",
    "--output",
    type=click.Path(dir_okay=False),
    default="part.frame.json",
    show_default=True,
    help="The part-frame file to write (JSON: part_T_base, the method, every residual, the "
    "time); scan, chamfer and probe-point take it as --part-frame.",
)
@click.option("--force", is_flag=True, help="Overwrite the part-frame file if it exists.")
@click.option("--dry-run", is_flag=True, help="Check the plan and every touch; move nothing.")
@click.option("--json", "as_json", is_flag=True, help="Machine-readable output.")
@port_option
@config_option
def align_cmd(**o: Any) -> None:
    """Find where the part is: touch its datum features as PLAN says, fit the part frame.

    PLAN is a TOML file (docs/alignment.md): method = "3-2-1" (model planes, 3 + 2 + 1
    points), "best-fit" (points on the CAD model, a rough start from three) or "spheres"
    (reference sphere centres). The part frame is part_T_base: part (CAD) coordinates =
    R @ base + t (mm).

    \b
    Example (the block of the simulator's world "block"):
      aracmm align examples/align/block_321.toml -o block.frame.json --port "sim://?world=block"
    """
    model = load_model(o["config_path"])
    plan = A.load_plan(o["plan"])
    tip = model.probe.effective_tip_radius_mm
    A.check_plan(model, plan, tip)
    if o["dry_run"]:
        n = len(A.planned_touches(plan)) or len(plan.rough)
        what = "spheres" if plan.method == "spheres" else "touches"
        click.echo(f"plan {plan.method}: {n} {what}, every one reachable; dry run: nothing moved")
        return
    A.check_output(o["output"], o["force"])
    with machine_session(o["port"], model) as machine:
        result = A.run_align(machine, model, plan, tip)
    A.write_part_frame(o["output"], result, o["force"])
    if o["as_json"]:
        out = result.to_dict()
        out["file"] = o["output"]
        echo_json(out)
        return
    fit = result.fit
    xyz, rpy = tf.pose_to_xyz_rpy(fit.base_T_part[None])
    click.echo(
        f"{fit.method}: {len(fit.residuals)} residuals, RMS {fit.rms:.4f} mm, "
        f"max {fit.max_abs:.4f} mm; arm time {result.arm_time_s:.1f} s"
    )
    click.echo(
        f"the part's origin in the base frame: X {xyz[0, 0]:.4f} Y {xyz[0, 1]:.4f} "
        f"Z {xyz[0, 2]:.4f} mm, RX {np.degrees(rpy[0, 0]):.4f} RY {np.degrees(rpy[0, 1]):.4f} "
        f"RZ {np.degrees(rpy[0, 2]):.4f} deg"
    )
    for f, r in zip(fit.features, fit.residuals, strict=True):
        click.echo(f"  {f:<24}{r:+.4f} mm")
    click.echo(f"  {o['output']}")
