"""``aracmm move``: plan a straight line (or a joint move) and print the plan."""

from __future__ import annotations

import math
from typing import Any

import click
import numpy as np

from aracmm import kinematics as K
from aracmm import motion as M
from aracmm import transforms as tf
from aracmm.cli._common import FINITE, NUMBERS, echo_json, main_group, usage_error
from aracmm.cli.kin import DOWN, config_option
from aracmm.config import load_model
from aracmm.errors import UnreachableError

NO_LINK = (
    "only --dry-run is available: aracmm move plans, it does not drive the arm yet; add "
    "--dry-run to print the plan without moving anything"
)


@main_group.command(
    "move", context_settings=NUMBERS, options_metavar="--to X Y Z [RX RY RZ] [OPTIONS]"
)
@click.argument("pose", nargs=-1, type=FINITE, metavar="")
@click.option(
    "--to",
    "to_flag",
    is_flag=True,
    help="The target follows: X Y Z of the probe tip (mm) and optionally RX RY RZ (deg, "
    "fixed-axis X-Y-Z). Without RX RY RZ the probe points straight down.",
)
@click.option(
    "--from",
    "from_deg",
    nargs=6,
    type=FINITE,
    default=None,
    metavar="J1..J6",
    help="Start joint angles (deg). Default: the rest pose.",
)
@click.option("--joint", is_flag=True, help="Joint-interpolated move (travel) instead of a line.")
@click.option(
    "--speed",
    type=FINITE,
    default=None,
    metavar="MM_S",
    help="Tip speed along the line (mm/s). Default: motion.tool_max_speed_mm_s.",
)
@click.option(
    "--tolerance",
    type=FINITE,
    default=None,
    metavar="MM",
    help="Largest deviation from the line (mm). Default: motion.line_tolerance_mm.",
)
@click.option("--probe", is_flag=True, help="Arm the probe on every segment.")
@click.option("--segments", "show_segments", is_flag=True, help="List every segment too.")
@click.option(
    "--dry-run",
    is_flag=True,
    help="Plan and print, move nothing (required: move only plans for now).",
)
@click.option("--json", "as_json", is_flag=True, help="Machine-readable output.")
@config_option
def move_cmd(
    pose: tuple[float, ...],
    to_flag: bool,
    from_deg: tuple[float, ...] | None,
    joint: bool,
    speed: float | None,
    tolerance: float | None,
    probe: bool,
    show_segments: bool,
    dry_run: bool,
    as_json: bool,
    config_path: str | None,
) -> None:
    """Plan a straight line of the probe tip to X Y Z [RX RY RZ] as timed joint-step segments.

    Prints the number of segments, the duration, the largest planned deviation from the line,
    the step-quantization error (the arm's resolution, reported apart) and the peak joint
    speeds. The line keeps the start's IK branch and is refused, with where and why, if any
    pose on it is out of reach, outside the joint limits or too close to a singularity. The
    rest pose is nearly an elbow singularity (the arm straight up, J3 = 1.05 deg), so no line
    starts there: travel with --joint first, or give --from. It only plans for now: --dry-run
    is required.

    \b
    Examples:
      aracmm move --to 300 0 150 --joint --dry-run
      aracmm move --from 0 -57.5 128.7 0 18.8 0 --to 350 50 150 --dry-run
      aracmm move --from 0 -57.5 128.7 0 18.8 0 --to 300 0 60 --probe --speed 10 --dry-run --json
    """
    if not dry_run:
        raise usage_error(NO_LINK)
    if not to_flag:
        raise usage_error("give the target as --to X Y Z [RX RY RZ] (mm, deg)")
    if len(pose) not in (3, 6):
        raise usage_error(f"--to needs X Y Z or X Y Z RX RY RZ, got {len(pose)} numbers")
    if not all(math.isfinite(v) for v in pose):
        raise usage_error("--to values must be finite numbers")
    if joint and (speed is not None or tolerance is not None):
        raise usage_error("--speed and --tolerance apply to lines, not to --joint moves")
    model = load_model(config_path)
    kin = model.kinematics
    if from_deg is None:
        q0 = kin.q_rest.copy()
    else:
        if not all(math.isfinite(v) for v in from_deg):
            raise usage_error("--from values must be finite numbers")
        q0 = np.radians(np.array(from_deg))
    xyz = np.array(pose[:3])
    if len(pose) == 6:
        target = tf.pose(xyz, np.radians(np.array(pose[3:])))[0]
    else:
        target = tf.approach_poses(xyz, np.array(DOWN))[0]
    try:
        if joint:
            res = K.ik(kin, target[None], near=q0)
            if not res.ok[0]:
                raise UnreachableError(K.explain_failure(kin, res, 0, pose[:3]))
            plan = M.plan_joint_move(model, q0, res.joints[0], probe=probe)
            estimate = M.estimate_joint_move_s(model, q0, res.joints[0])
        else:
            plan = M.plan_line(
                model, q0, target, speed_mm_s=speed, tolerance_mm=tolerance, probe=probe
            )
            estimate = M.estimate_line_s(model, q0, target, speed_mm_s=speed)
    except M.MoveRefusedError as exc:
        if from_deg is None and not joint:
            exc.args = (
                f"{exc.args[0]} (the move starts at the rest pose: travel with --joint first, "
                "or give --from)",
            )
        raise
    _print_plan(model, plan, q0, target, estimate, joint, show_segments, as_json)


def _print_plan(
    model: Any,
    plan: M.SegmentPlan,
    q0: np.ndarray,
    target: np.ndarray,
    estimate: float,
    joint: bool,
    show_segments: bool,
    as_json: bool,
) -> None:
    kin = model.kinematics
    spd = model.steps_per_deg
    peak = plan.peak_rates_steps_s() / spd
    limits = np.array([j.max_speed_deg_s for j in model.joints])
    q_end = K.steps_to_angles(kin, plan.end_steps[None])[0]
    start = K.fk(kin, q0[None])[0]
    txyz, trpy = tf.pose_to_xyz_rpy(target)
    sxyz, srpy = tf.pose_to_xyz_rpy(start)
    out: dict[str, Any] = {
        "dry_run": True,
        "kind": "joint" if joint else "line",
        "probe": bool(plan.n_segments and plan.flags[0] & M.FLAG_PROBE),
        "segments": plan.n_segments,
        "duration_s": plan.total_duration_s,
        "estimate_s": estimate,
        "line_deviation_mm": None if joint else plan.line_deviation_mm,
        "tolerance_mm": None if joint else plan.tolerance_mm,
        "quantization_mm": plan.quantization_mm,
        "length_mm": plan.length_mm,
        "rotation_deg": plan.rotation_deg,
        "peak_tool_speed_mm_s": plan.peak_tool_speed_mm_s,
        "peak_joint_speeds_deg_s": peak,
        "joint_speed_limits_deg_s": limits,
        "from": {"xyz_mm": sxyz[0], "rpy_deg": np.degrees(srpy[0])},
        "to": {"xyz_mm": txyz[0], "rpy_deg": np.degrees(trpy[0])},
        "start_joints_deg": np.degrees(q0),
        "end_joints_deg": np.degrees(q_end),
        "start_steps": plan.start_steps,
        "end_steps": plan.end_steps,
    }
    if show_segments:
        out["segment_list"] = [
            {"steps": plan.steps[i], "duration_us": plan.duration_us[i], "flags": plan.flags[i]}
            for i in range(plan.n_segments)
        ]
    if as_json:
        echo_json(out)
        return
    x0, y0, z0 = sxyz[0]
    x1, y1, z1 = txyz[0]
    what = "joint move" if joint else "line"
    click.echo(
        f"{what} from X {x0:.3f} Y {y0:.3f} Z {z0:.3f} to X {x1:.3f} Y {y1:.3f} Z {z1:.3f} mm: "
        f"{plan.length_mm:.3f} mm apart, rotation {plan.rotation_deg:.3f} deg"
        + (", probe armed" if out["probe"] else "")
    )
    click.echo(
        f"plan: {plan.n_segments} segments, {plan.total_duration_s:.3f} s "
        f"(time law estimate {estimate:.3f} s)"
    )
    if not joint:
        click.echo(
            f"largest deviation from the line: {plan.line_deviation_mm:.4f} mm "
            f"(tolerance {plan.tolerance_mm:g} mm)"
        )
    click.echo(
        f"step quantization: up to {plan.quantization_mm:.4f} mm at segment ends "
        "(the arm's step resolution, not a planning error)"
    )
    click.echo(f"peak tip speed: {plan.peak_tool_speed_mm_s:.2f} mm/s")
    names = "".join(f"{j.name:>9}" for j in model.joints)
    click.echo(f"{'':<24}{names}")
    click.echo(f"{'peak speed (deg/s)':<24}" + "".join(f"{v:>9.2f}" for v in peak))
    click.echo(f"{'speed limit (deg/s)':<24}" + "".join(f"{v:>9.2f}" for v in limits))
    click.echo(f"{'end joints (deg)':<24}" + "".join(f"{v:>9.3f}" for v in np.degrees(q_end)))
    if show_segments:
        click.echo(f"{'#':>5}{'duration us':>12}{'flags':>6}" + names)
        for i in range(plan.n_segments):
            click.echo(
                f"{i:>5}{int(plan.duration_us[i]):>12}{int(plan.flags[i]):>6}"
                + "".join(f"{int(v):>9}" for v in plan.steps[i])
            )
