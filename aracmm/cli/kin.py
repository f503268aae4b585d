"""``aracmm config check``, ``aracmm fk`` and ``aracmm ik``."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import click
import numpy as np

from aracmm import kinematics as K
from aracmm import transforms as tf
from aracmm.cli._common import FINITE, NUMBERS, echo_json, main_group, usage_error
from aracmm.config import ArmModel, default_config_path, load_model
from aracmm.errors import UnreachableError

#: Approach direction when ``aracmm ik`` is given only X Y Z: the probe straight down.
DOWN = (0.0, 0.0, -1.0)


def config_option(f: Any) -> Any:
    return click.option(
        "--config",
        "config_path",
        type=click.Path(dir_okay=False),
        envvar="ARACMM_CONFIG",
        default=None,
        help="Arm model (TOML). Default: $ARACMM_CONFIG, else ./configs/ar3.toml, else the"
        " default that ships with aracmm (`aracmm config show`).",
    )(f)


def _model(config_path: str | None) -> ArmModel:
    return load_model(config_path)


@main_group.group("config")
def config_group() -> None:
    """Inspect and check arm model files."""


@config_group.command("show")
@click.argument("file", required=False, type=click.Path(dir_okay=False))
def config_show(file: str | None) -> None:
    """Print an arm model file as it is (default: the one aracmm would use).

    To edit the model, copy it out first and point aracmm at the copy:

    Example: aracmm config show > my-ar3.toml && aracmm config check my-ar3.toml
    """
    path = Path(file) if file is not None else default_config_path()
    load_model(path)  # a file that does not load is an error, not something to copy
    click.echo(path.read_text(encoding="utf-8"), nl=False)


@config_group.command("check")
@click.argument("file", required=False, type=click.Path(dir_okay=False))
@click.option("--json", "as_json", is_flag=True, help="Machine-readable output.")
def config_check(file: str | None, as_json: bool) -> None:
    """Validate an arm model and print a summary of it.

    FILE defaults to $ARACMM_CONFIG, else ./configs/ar3.toml, else the packaged default. A
    problem is reported as one line naming the file, the key and what is wrong, with exit
    code 2.

    Example: aracmm config check configs/ar3.toml
    """
    model = load_model(file if file is not None else default_config_path())
    joints = [
        {
            "name": j.name,
            "theta_offset_deg": j.theta_offset_deg,
            "alpha_deg": j.alpha_deg,
            "d_mm": j.d_mm,
            "a_mm": j.a_mm,
            "min_deg": j.min_deg,
            "max_deg": j.max_deg,
            "steps_per_deg": j.steps_per_deg,
            "home": j.home,
            "rest_deg": j.rest_deg,
            "max_speed_deg_s": j.max_speed_deg_s,
            "max_accel_deg_s2": j.max_accel_deg_s2,
        }
        for j in model.joints
    ]
    rest = K.fk(model.kinematics, np.radians(model.rest_deg))[0]
    probe = model.probe
    if as_json:
        echo_json(
            {
                "file": model.source,
                "name": model.name,
                "joints": joints,
                "probe": {
                    "length_mm": probe.length_mm,
                    "tip_diameter_mm": probe.tip_diameter_mm,
                    "offset_mm": list(probe.offset_mm),
                },
                "rest_tool_xyz_mm": rest[:3, 3],
                "ok": True,
            }
        )
        return
    click.echo(f"{model.source}: ok, arm {model.name!r}")
    click.echo(
        f"{'joint':<6}{'theta0':>8}{'alpha':>8}{'d':>9}{'a':>8}{'min':>9}{'max':>8}"
        f"{'steps/deg':>10}{'home':>6}{'rest':>7}{'deg/s':>7}{'deg/s2':>8}"
    )
    for j in model.joints:
        click.echo(
            f"{j.name:<6}{j.theta_offset_deg:>8.2f}{j.alpha_deg:>8.2f}{j.d_mm:>9.2f}"
            f"{j.a_mm:>8.2f}{j.min_deg:>9.2f}{j.max_deg:>8.2f}{j.steps_per_deg:>10.3f}"
            f"{j.home:>6}{j.rest_deg:>7.2f}{j.max_speed_deg_s:>7.1f}{j.max_accel_deg_s2:>8.1f}"
        )
    click.echo(
        f"probe: length {probe.length_mm:g} mm, tip ball {probe.tip_diameter_mm:g} mm, "
        f"offset {tuple(round(x, 4) for x in probe.offset_mm)} mm"
    )
    x, y, z = rest[:3, 3]
    click.echo(f"rest pose: probe tip at X {x:.3f} Y {y:.3f} Z {z:.3f} mm")


def _pose_fields(t: np.ndarray) -> dict[str, Any]:
    xyz, rpy = tf.pose_to_xyz_rpy(t)
    rx, ry, rz = np.degrees(rpy[0])
    return {
        "x": float(xyz[0, 0]),
        "y": float(xyz[0, 1]),
        "z": float(xyz[0, 2]),
        "rx": float(rx),
        "ry": float(ry),
        "rz": float(rz),
        "matrix": t.tolist(),
    }


@main_group.command("fk", context_settings=NUMBERS)
@click.argument("joints", nargs=-1, type=FINITE, metavar="J1 J2 J3 J4 J5 J6")
@click.option("--flange", is_flag=True, help="Pose of the flange instead of the probe tip.")
@click.option("--json", "as_json", is_flag=True, help="Machine-readable output.")
@config_option
def fk_cmd(joints: tuple[float, ...], flange: bool, as_json: bool, config_path: str | None) -> None:
    """Forward kinematics: joint angles (deg) to the probe tip's pose (mm, deg).

    The pose is X Y Z of the tip-ball centre and RX RY RZ, fixed-axis X-Y-Z Euler angles
    (R = Rz(rz) Ry(ry) Rx(rx)), in the base frame.

    Example: aracmm fk 0 -90 1.05 0 0 0 --flange
    """
    if len(joints) != 6:
        raise usage_error(f"fk needs 6 joint angles J1..J6 in degrees, got {len(joints)}")
    model = _model(config_path)
    q = np.radians(np.array(joints))
    t = K.fk(model.kinematics, q, tool=not flange)[0]
    lim = model.limits_deg
    outside = [
        f"{j.name} {v:g} outside [{lo:g}, {hi:g}]"
        for j, v, (lo, hi) in zip(model.joints, joints, lim, strict=True)
        if not lo <= v <= hi
    ]
    out = _pose_fields(t)
    out["frame"] = "flange" if flange else "tool"
    out["within_limits"] = not outside
    if as_json:
        echo_json(out)
        return
    if outside:
        click.echo("warning: " + "; ".join(outside), err=True)
    click.echo(
        f"{out['frame']}: X {out['x']:.4f}  Y {out['y']:.4f}  Z {out['z']:.4f} mm   "
        f"RX {out['rx']:.4f}  RY {out['ry']:.4f}  RZ {out['rz']:.4f} deg"
    )


@main_group.command("ik", context_settings=NUMBERS)
@click.argument("pose", nargs=-1, type=FINITE, metavar="X Y Z [RX RY RZ]")
@click.option(
    "--near",
    nargs=6,
    type=FINITE,
    default=None,
    metavar="J1..J6",
    help="Reference joint angles (deg); the nearest valid solution is chosen. Default: rest.",
)
@click.option(
    "--branch",
    type=click.Choice(K.BRANCH_NAMES),
    default=None,
    help="Take this branch instead of the nearest one.",
)
@click.option("--all", "show_all", is_flag=True, help="List all eight branches.")
@click.option("--flange", is_flag=True, help="The pose is the flange's, not the probe tip's.")
@click.option("--json", "as_json", is_flag=True, help="Machine-readable output.")
@config_option
def ik_cmd(
    pose: tuple[float, ...],
    near: tuple[float, ...] | None,
    branch: str | None,
    show_all: bool,
    flange: bool,
    as_json: bool,
    config_path: str | None,
) -> None:
    """Inverse kinematics: a probe-tip pose (mm, deg) to joint angles (deg).

    X Y Z is the tip-ball centre; RX RY RZ are fixed-axis X-Y-Z Euler angles
    (R = Rz(rz) Ry(ry) Rx(rx)). Without them the probe points straight down, spun so that
    J4 = J6 = 0 on the front branch (RX RY RZ = 180 0 atan2(Y, X) + 180).

    \b
    Examples:
      aracmm ik 350 0 200 --all
      aracmm ik 300 100 150 180 0 -45 --near 0 -60 60 0 30 0
    """
    if len(pose) not in (3, 6):
        raise usage_error(f"ik needs X Y Z or X Y Z RX RY RZ, got {len(pose)} numbers")
    model = _model(config_path)
    kin = model.kinematics
    rpy: tuple[float, ...]
    if len(pose) == 6:
        rpy = pose[3:]
        t = tf.pose(np.array(pose[:3]), np.radians(np.array(rpy)))
    else:
        t = tf.approach_poses(np.array(pose[:3]), np.array(DOWN))
        rpy = tuple(float(v) for v in np.degrees(tf.matrix_to_euler_xyz(t[:, :3, :3])[0]))
    ref = np.radians(np.array(near)) if near is not None else None
    res = K.ik(kin, t, near=ref, branch=branch, tool=not flange)
    sols = []
    for b in range(K.N_BRANCHES):
        sols.append(
            {
                "branch": K.BRANCH_NAMES[b],
                "joints": np.degrees(res.solutions[0, b]),
                "valid": bool(res.valid[0, b]),
                "reachable": bool(res.reachable[0, b]),
                "within_limits": bool(res.within_limits[0, b]),
            }
        )
    if not res.ok[0] and not show_all:
        raise UnreachableError(K.explain_failure(kin, res, 0, pose, branch))
    out: dict[str, Any] = {
        "joints": np.degrees(res.joints[0]) if res.ok[0] else None,
        "branch": K.BRANCH_NAMES[res.branch[0]] if res.ok[0] else None,
        "pose": {
            "x": pose[0],
            "y": pose[1],
            "z": pose[2],
            "rx": rpy[0],
            "ry": rpy[1],
            "rz": rpy[2],
        },
    }
    if show_all:
        out["solutions"] = sols
    if as_json:
        echo_json(out)
        if not res.ok[0]:
            raise UnreachableError(K.explain_failure(kin, res, 0, pose, branch))
        return
    names = "".join(f"{j.name:>10}" for j in model.joints)
    if res.ok[0]:
        vals = "".join(f"{v:>10.4f}" for v in out["joints"])
        click.echo(f"{'branch':<18}{names}")
        click.echo(f"{out['branch']:<18}{vals}")
    if show_all:
        click.echo("all branches (* valid, L outside joint limits, R out of reach):")
        for s in sols:
            mark = "*" if s["valid"] else ("R" if not s["reachable"] else "L")
            vals = "".join(f"{v:>10.4f}" for v in s["joints"])
            click.echo(f"{mark} {s['branch']:<16}{vals}")
        if not res.ok[0]:
            raise UnreachableError(K.explain_failure(kin, res, 0, pose, branch))
