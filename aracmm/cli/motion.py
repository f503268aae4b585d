"""``aracmm move``: move the probe tip on a straight line (or a joint move), or, with
``--dry-run``, plan it and print the plan (:mod:`aracmm.procedures.move` makes the move)."""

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
from aracmm.cli.link import port_option
from aracmm.config import load_model
from aracmm.errors import UnreachableError
from aracmm.machine import machine_session
from aracmm.procedures import move as MV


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
    help="Start joint angles of a --dry-run (deg). Default: the rest pose. (On the arm the move"
    " starts where the arm is.)",
)
@click.option("--joint", is_flag=True, help="Joint-interpolated move (travel) instead of a line.")
@click.option(
    "--speed",
    type=FINITE,
    default=None,
    metavar="MM_S",
    help="Tip speed along the line (mm/s). Default: 60 on the arm, motion.tool_max_speed_mm_s"
    " for a --dry-run's plan.",
)
@click.option(
    "--tolerance",
    type=FINITE,
    default=None,
    metavar="MM",
    help="Largest deviation from the line (mm; --dry-run only). Default: motion.line_tolerance_mm.",
)
@click.option(
    "--probe",
    is_flag=True,
    help="A probe search: PROBE segments, the move ends at the first contact (or at the target"
    " without one). Without it the probe still watches: a contact stops the arm.",
)
@click.option("--segments", "show_segments", is_flag=True, help="List every segment too.")
@click.option(
    "--dry-run",
    is_flag=True,
    help="Plan and print, move nothing (no port is opened).",
)
@click.option("--json", "as_json", is_flag=True, help="Machine-readable output.")
@port_option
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
    port: str,
    config_path: str | None,
) -> None:
    """Move the probe tip to X Y Z [RX RY RZ] (or @NAME, a taught point): a straight line, or a
    joint move with --joint; --dry-run plans it and prints the plan instead.

    On the arm: the target's reach is checked before the port is opened, the whole path (reach,
    joint limits, singularities, IK branch jumps) before anything is sent; the board is homed
    first if it is not. A line starts where the arm is and keeps the tool's orientation (give
    RX RY RZ only with --joint, or equal to the arm's); a joint move ends with the probe
    pointing down (or at RX RY RZ). The probe watches every move: a contact stops the arm at
    once, and the command says where the tip stopped, clears the board and exits with code 2.

    The dry run plans a straight line of the probe tip to X Y Z [RX RY RZ] as timed joint-step
    segments.

    Prints the number of segments, the duration, the largest planned deviation from the line,
    the step-quantization error (the arm's resolution, reported apart) and the peak joint
    speeds. The line keeps the start's IK branch and is refused, with where and why, if any
    pose on it is out of reach, outside the joint limits or too close to a singularity. The
    rest pose is nearly an elbow singularity (the arm straight up, J3 = 1.05 deg), so no line
    starts there: travel with --joint first, or give --from.

    \b
    Examples:
      aracmm move --to 300 0 120 --joint
      aracmm move --to 300 0 150 --joint --dry-run
      aracmm move --from 0 -57.5 128.7 0 18.8 0 --to 350 50 150 --dry-run
      aracmm move --from 0 -57.5 128.7 0 18.8 0 --to 300 0 60 --probe --speed 10 --dry-run --json
    """
    if not to_flag:
        raise usage_error("give the target as --to X Y Z [RX RY RZ] (mm, deg)")
    if len(pose) not in (3, 6):
        raise usage_error(f"--to needs X Y Z or X Y Z RX RY RZ, got {len(pose)} numbers")
    if not all(math.isfinite(v) for v in pose):
        raise usage_error("--to values must be finite numbers")
    if joint and (speed is not None or tolerance is not None):
        raise usage_error("--speed and --tolerance apply to lines, not to --joint moves")
    model = load_model(config_path)
    if not dry_run:
        _move_on_arm(model, pose, joint, speed, tolerance, probe, from_deg, as_json, port)
        return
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


def _move_on_arm(
    model: Any,
    pose: tuple[float, ...],
    joint: bool,
    speed: float | None,
    tolerance: float | None,
    probe: bool,
    from_deg: tuple[float, ...] | None,
    as_json: bool,
    port: str,
) -> None:
    if from_deg is not None:
        raise usage_error("--from is for --dry-run: on the arm the move starts where the arm is")
    if tolerance is not None:
        raise usage_error("--tolerance is for --dry-run (on the arm: motion.line_tolerance_mm)")
    if probe and joint:
        raise usage_error("--probe searches along a line: not with --joint")
    if speed is not None and speed <= 0:
        raise usage_error("--speed must be positive")
    rotation = None
    if len(pose) == 6:
        rot = tf.pose(np.zeros(3), np.radians(np.array(pose[3:])))[0, :3, :3]
        rotation = tuple(tuple(float(v) for v in row) for row in rot)
    settings = MV.MoveSettings(
        (pose[0], pose[1], pose[2]),
        rotation,
        joint=joint,
        speed=MV.TRAVEL_SPEED_MM_S if speed is None else speed,
        search=probe,
    )
    MV.check_move(model, settings)
    with machine_session(port, model) as machine:
        result = MV.run_move(machine, model, settings)
    if as_json:
        echo_json(result.to_dict())
        return
    x, y, z = result.xyz_mm
    what = {
        "arrived": "arrived",
        "contact": "probe contact",
        "no_contact": "no contact: reached the target",
    }[result.outcome]
    click.echo(
        f"{what}: tip at X {x:.3f} Y {y:.3f} Z {z:.3f} mm; joints "
        + " ".join(f"{v:.3f}" for v in result.joints_deg)
        + " deg"
    )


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
