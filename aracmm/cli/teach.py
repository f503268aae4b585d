"""``aracmm where`` and ``aracmm teach NAME``: where the tip is, and taught points
(:mod:`aracmm.procedures.points`; ``@NAME`` is expanded by
:func:`aracmm.cli._common.expand_taught_points`)."""

from __future__ import annotations

from typing import Any

import click

from aracmm.cli._common import echo_json, main_group, usage_error
from aracmm.cli.kin import config_option
from aracmm.cli.link import port_option
from aracmm.config import load_model
from aracmm.machine import ArmMachine, open_arm
from aracmm.procedures import points as PT


def points_option(f: Any) -> Any:
    """``--points FILE`` (default ``$ARACMM_POINTS``, else ``./aracmm-points.toml``)."""
    return click.option(
        "--points",
        "points_file",
        default=None,
        metavar="FILE",
        help=f"The points file. Default: ${PT.POINTS_ENV}, else ./{PT.DEFAULT_POINTS_FILE}.",
    )(f)


def _read_only_machine(arm: Any) -> ArmMachine:
    st = arm.status()
    if not st.homed:
        raise usage_error(
            "the board is not homed: its positions are not referenced, so the tip's place is"
            " unknown; run aracmm home first"
        )
    return ArmMachine(arm)


@main_group.command("where")
@port_option
@config_option
@click.option("--json", "as_json", is_flag=True, help="Machine-readable output.")
def where_cmd(port: str, config_path: str | None, as_json: bool) -> None:
    """Print where the probe tip is: the ball centre X Y Z (mm, base frame, calibrated if the
    arm model is), the tool's orientation RX RY RZ (deg, fixed-axis X-Y-Z) and the joints (deg).

    Moves nothing and leaves the board's configuration alone. A board that is not homed has no
    reference: then only its step counters' joints are printed (JSON: "homed": false, no tip).

    Example: aracmm where --json
    """
    model = load_model(config_path)
    with open_arm(port, model, configure=None) as arm:
        homed = arm.status().homed
        here = PT.run_where(ArmMachine(arm), model)
    if not homed:
        if as_json:
            echo_json({"homed": False, "xyz_mm": None, "rpy_deg": None,
                       "joints_deg": list(here.joints_deg)})  # fmt: skip
            return
        click.echo("not homed: the positions are not referenced (run aracmm home); the step")
        click.echo(
            "counters say joints "
            + "  ".join(f"J{j + 1} {v:.3f}" for j, v in enumerate(here.joints_deg))
            + "  deg"
        )
        return
    if as_json:
        echo_json({"homed": True, **here.to_dict()})
        return
    x, y, z = here.xyz_mm
    rx, ry, rz = here.rpy_deg
    click.echo(f"tip     X {x:.3f}  Y {y:.3f}  Z {z:.3f}  mm")
    click.echo(f"tool    RX {rx:.3f}  RY {ry:.3f}  RZ {rz:.3f}  deg")
    click.echo(
        "joints  " + "  ".join(f"J{j + 1} {v:.3f}" for j, v in enumerate(here.joints_deg)) + "  deg"
    )


@main_group.command("teach")
@click.argument("name")
@points_option
@click.option("--force", is_flag=True, help="Replace a point of that name that is already taught.")
@port_option
@config_option
@click.option("--json", "as_json", is_flag=True, help="Machine-readable output.")
def teach_cmd(
    name: str,
    points_file: str | None,
    force: bool,
    port: str,
    config_path: str | None,
    as_json: bool,
) -> None:
    """Store where the probe tip is now as the point NAME in the points file; then `@NAME`
    stands for its X Y Z after --corner, --center, --at and move --to.

    The points file (TOML) is ./aracmm-points.toml unless --points or $ARACMM_POINTS say
    otherwise (@NAME is looked up in $ARACMM_POINTS, else ./aracmm-points.toml); other points
    in it are kept; a NAME already taught is refused unless --force.
    Moves nothing; the board must be homed. Jog to the place first (aracmm jog, aracmm move).

    Example: aracmm teach corner --points corner-points.toml --force
    """
    path = PT.points_path(points_file)
    PT.check_free(path, name, force=force)  # a bad file or a taught name: before the port opens
    model = load_model(config_path)
    with open_arm(port, model, configure=None) as arm:
        result = PT.run_teach(_read_only_machine(arm), model, name, path, force=force)
    if as_json:
        echo_json(result.to_dict())
        return
    x, y, z = result.point.xyz_mm
    again = " (replaced the point taught before)" if result.replaced is not None else ""
    click.echo(f"taught {name}: X {x:.3f} Y {y:.3f} Z {z:.3f} mm in {path}{again}")
    env = "" if path == PT.points_path() else f" with {PT.POINTS_ENV}={path}"
    click.echo(f"use it as @{name}{env}, e.g. aracmm scan --corner @{name} ...")
