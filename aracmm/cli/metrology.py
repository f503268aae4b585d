"""``aracmm asme-test sphere | point | volumetric`` and ``aracmm qualify``: options to the
settings of :mod:`aracmm.procedures` (sphere, point, volumetric, qualify), the procedure run on
the arm, its table printed."""

from __future__ import annotations

from typing import Any

import click
import numpy as np

from aracmm.cli._common import FINITE, NUMBERS, echo_json, main_group, usage_error
from aracmm.cli.kin import config_option
from aracmm.cli.link import port_option
from aracmm.config import load_model
from aracmm.errors import AracmmError
from aracmm.machine import machine_session
from aracmm.metrology import METHOD_NOTE
from aracmm.procedures import lag as LAG
from aracmm.procedures import point as PT
from aracmm.procedures import qualify as Q
from aracmm.procedures import sphere as SP
from aracmm.procedures import volumetric as V


def _find_option(f: Any) -> Any:
    f = click.option(
        "--vernier",
        is_flag=True,
        help="Locate each measuring touch finer than a joint step (about 0.01 mm along the"
        " approach, docs/motion.md); slower. Where a pose allows none, the touch is as usual.",
    )(f)
    return click.option(
        "--find",
        is_flag=True,
        help="Find the sphere first (5 long searches: it may be up to its radius, at most 8 mm,"
        " from where it is said to be), then measure around what was found.",
    )(f)


def _sphere_options(f: Any) -> Any:
    f = _find_option(f)
    f = click.option("--diameter", type=FINITE, required=True, help="Calibrated diameter (mm).")(f)
    return click.option(
        "--center",
        nargs=3,
        type=FINITE,
        required=True,
        metavar="X Y Z",
        help="Nominal centre of the reference sphere (mm).",
    )(f)


def _progress(msg: str) -> None:
    click.echo(msg, err=True)


@main_group.group("asme-test")
def asme_group() -> None:
    """Performance tests after ASME B89.4.22 / ISO 10360 (applied to a motorised arm by
    agreement)."""


@asme_group.command("sphere", context_settings=NUMBERS)
@_sphere_options
@click.option(
    "--pattern",
    type=click.Choice(["9", "25"]),
    default="9",
    show_default=True,
    help="9: the paper's points (Table 2); 25: after ISO 10360-5.",
)
@click.option(
    "--azimuth",
    type=FINITE,
    default=0.0,
    show_default=True,
    help="Longitude 0 of the pattern, from the base +X axis (deg).",
)
@click.option(
    "--touch-speed",
    type=FINITE,
    default=SP.TOUCH_SPEED_MM_S,
    show_default=True,
    help="Measuring touch speed (mm/s).",
)
@click.option("--json", "as_json", is_flag=True, help="Machine-readable output.")
@port_option
@config_option
def asme_sphere_cmd(**o: Any) -> None:
    """The sphere test: touch a reference sphere along its normals, fit, report the size and
    form errors with a per-point table like the paper's Table 2.

    The probe keeps pointing down and is moved along each point's normal (lateral touches on
    the equator, as a touch-trigger probe allows). D = D_fit - 2 r_tip; P_Size = D - D_cal;
    P_Form = range of the radial residuals.

    Example (the simulator's sphere world):
    aracmm asme-test sphere --center 300 0 60 --diameter 25 --port "sim://?world=sphere"
    """
    model = load_model(o["config_path"])
    settings = SP.SphereSettings(
        model, o["center"], o["diameter"], model.probe.effective_tip_radius_mm, o["pattern"],
        o["azimuth"], o["touch_speed"], o["find"], o["vernier"],
    )  # fmt: skip
    SP.check_sphere(settings)
    with machine_session(o["port"], model) as machine:
        result = SP.run_sphere(machine, settings)
    if o["as_json"]:
        echo_json(result.to_dict())
        return
    res, r = result.evaluation, settings.tip_radius_mm
    click.echo(f"sphere test ({METHOD_NOTE})")
    click.echo(
        f"artefact: diameter {o['diameter']:g} mm (calibrated); tip radius {r:g} mm;"
        f" {res.n_points} points"
    )
    click.echo(f"{'latitude':>9} {'longitude':>10} {'diameter difference (mm)':>26}")
    for row in result.table():
        click.echo(
            f"{row['latitude_deg']:>9g} {row['longitude_deg']:>10g}"
            f" {row['diameter_diff_mm']:>26.4f}"
        )
    click.echo(
        f"fitted diameter {res.diameter:.4f} mm: P_Size {res.p_size:+.4f} mm, P_Form"
        f" {res.p_form:.4f} mm (RMS {res.rms:.4f} mm)"
    )


@main_group.command("qualify", context_settings=NUMBERS)
@_sphere_options
@click.option("--pattern", type=click.Choice(["9", "25"]), default="25", show_default=True)
@click.option(
    "--touch-speed",
    type=FINITE,
    default=SP.TOUCH_SPEED_MM_S,
    show_default=True,
    help="Measuring touch speed (mm/s): the diameter is the one at this speed; touches at"
    " other speeds are corrected to it by the trigger lag.",
)
@click.option(
    "--lag-speeds",
    default="5,30",
    show_default=True,
    help="Search speeds (mm/s, 2 or more, 5 mm/s apart or more) at which the trigger lag is"
    " measured: how much farther a faster touch goes before the probe reports it (the scan's"
    " fast single touch is corrected by it); 'none' measures no lag.",
)
@click.option(
    "--lag-places",
    type=int,
    default=6,
    show_default=True,
    help="Places on the sphere's cap the lag is measured at.",
)
@click.option(
    "--lag-touches",
    type=int,
    default=10,
    show_default=True,
    help="Searches per speed at each place (from starts a fraction of a step apart).",
)
@click.option(
    "--spins",
    default="-120,0,120",
    show_default=True,
    help="J6 spins (deg, comma-separated, 2 or more) at which the sphere's centre is located to"
    " qualify the tool offset; 'none' qualifies only the tip diameter.",
)
@click.option("--no-write", is_flag=True, help="Report only; leave the config file alone.")
@click.option("--json", "as_json", is_flag=True, help="Machine-readable output.")
@port_option
@config_option
def qualify_cmd(**o: Any) -> None:
    """Probe qualification on a reference sphere: the effective tip diameter and the tool
    offset.

    Touches the sphere like `aracmm asme-test sphere` with the nominal tip, fits the ball
    centres, and takes the effective tip radius as R_fit - D_cal / 2 (it absorbs the mean
    pre-travel, the trigger delay at this speed and the arm's mean yield). Then it locates the
    sphere's centre (5 touches) with the probe spun about its axis to each of --spins: a ball
    off the J6 axis moves the centre with the spin, which gives the ball's position in the
    flange frame across the axis (along the axis, with the probe pointing down, it shifts every
    measurement alike and is left as it is). Then, unless --lag-speeds none, the trigger lag: at
    a few places on the sphere's cap it searches at each speed from starts a fraction of a step
    apart; the step states around each trigger bound how far past the contact it came, which
    gives how much farther a faster touch goes (docs/metrology.md, "Trigger lag"). Writes
    effective_tip_diameter_mm, qualified_tool_mm, trigger_lag_s and lag_reference_speed_mm_s
    into the config's [probe] table, keeping a timestamped backup.

    Example: aracmm qualify --center 300 0 60 --diameter 25 --port "sim://?world=sphere"
    """
    from aracmm.config import default_config_path

    path = o["config_path"] or str(default_config_path())
    model = Q.without_lag(load_model(path))  # raw touches: the lag is measured here
    spins = Q.parse_spins(o["spins"])
    speeds = LAG.parse_speeds(o["lag_speeds"])
    lag = LAG.LagSettings(speeds, o["lag_places"], o["lag_touches"]) if speeds else None
    if spins and len({round(v % 360.0, 6) for v in spins}) < 2:
        raise usage_error(
            f"--spins {o['spins']}: needs 2 or more different angles (the same spin twice"
            " cannot locate the ball off the J6 axis)"
        )
    sphere = SP.SphereSettings(
        model, o["center"], o["diameter"], model.probe.tip_radius_mm, o["pattern"], 0.0,
        o["touch_speed"], o["find"], o["vernier"],
    )  # fmt: skip
    settings = Q.QualifySettings(sphere, spins, path, write=not o["no_write"], lag=lag)
    Q.check_qualify(settings)
    with machine_session(o["port"], model) as machine:
        result = Q.run_qualify(machine, settings)
    out = result.to_dict()
    if o["as_json"]:
        echo_json(out)
        return
    for line in result.lines_of_text():
        click.echo(line)


# ----------------------------------------------------------------------- single-point test


@asme_group.command("point", context_settings=NUMBERS)
@_sphere_options
@click.option(
    "--configs",
    "n_configs",
    type=int,
    default=8,
    show_default=True,
    help="How many arm configurations to measure the sphere from (2 or more).",
)
@click.option(
    "--touch-speed", type=FINITE, default=SP.TOUCH_SPEED_MM_S, show_default=True, help="mm/s."
)
@click.option("--json", "as_json", is_flag=True, help="Machine-readable output.")
@port_option
@config_option
def asme_point_cmd(**o: Any) -> None:
    """The single-point articulation test: one point measured from several arm configurations.

    A touch probe cannot sit in a cone, so the "point" is the centre of a small reference
    sphere, located with 5 touches (the pole and four on the equator) from each configuration:
    the probe pointing down and spun about its axis (J6), tilted 20 degrees four ways, and the
    other IK branches where they reach. Reports L_Dia (the smallest sphere enclosing the
    centres), 2 sigma, the largest deviation from the mean (read as the paper's "+-" figure) and
    the per-axis half ranges.

    Example (the simulator's small spheres at 120, 300 and 500 mm from the base):
    aracmm asme-test point --center 300 0 160 --diameter 10 --port "sim://?world=points"
    """

    model = load_model(o["config_path"])
    settings = PT.PointSettings(
        model, o["center"], o["diameter"], model.probe.effective_tip_radius_mm, o["n_configs"],
        o["touch_speed"], o["find"], o["vernier"],
    )  # fmt: skip
    plan = PT.check_point(settings)
    if len(plan.configurations) < o["n_configs"]:
        raise usage_error(
            f"--configs {o['n_configs']}: only {len(plan.configurations)} arm configurations"
            f" reach the sphere; ask for at most {len(plan.configurations)}"
        )

    def progress(k: int, n: int, name: str, centre: np.ndarray) -> None:
        _progress(f"[{k}/{n}] {name}: centre {centre[0]:.4f} {centre[1]:.4f} {centre[2]:.4f}")

    with machine_session(o["port"], model) as machine:
        result = PT.run_point(machine, settings, progress)
    if o["as_json"]:
        echo_json(result.to_dict())
        return
    res, d = result.evaluation, o["diameter"]
    click.echo(f"single-point test ({METHOD_NOTE})")
    click.echo(
        f"artefact: {d:g} mm sphere, {result.distance_from_base_mm:.0f} mm from the base axis;"
        f" 5 touches per centre; {res.n} configurations"
    )
    click.echo(f"{'configuration':<40} {'J4':>8} {'J5':>8} {'J6':>8} {'deviation (mm)':>15}")
    for row in result.rows:
        j = row["joints_deg"]
        click.echo(
            f"{row['configuration']:<40} {j[3]:>8.2f} {j[4]:>8.2f} {j[5]:>8.2f}"
            f" {row['deviation_mm']:>15.4f}"
        )
    hr = res.half_range_xyz
    click.echo(
        f"mean centre {res.mean[0]:.4f} {res.mean[1]:.4f} {res.mean[2]:.4f}: repeatability"
        f" +/- {res.max_dev:.4f} mm (largest deviation from the mean), L_Dia {res.l_dia:.4f} mm,"
        f" 2 sigma {res.two_sigma:.4f} mm, half ranges x {hr[0]:.4f} y {hr[1]:.4f}"
        f" z {hr[2]:.4f} mm"
    )


# ------------------------------------------------------------------------- volumetric test


@asme_group.command("volumetric", context_settings=NUMBERS)
@click.option(
    "--positions",
    "positions_path",
    type=click.Path(dir_okay=False),
    required=True,
    help="CSV of the bar's positions: ax ay az bx by bz per row (nominal ball centres, mm).",
)
@click.option("--length", type=FINITE, required=True, help="Calibrated ball-centre distance (mm).")
@click.option("--diameter", type=FINITE, required=True, help="Diameter of the bar's balls (mm).")
@click.option(
    "--mpe", type=FINITE, required=True, help="Maximum permissible length error (mm), by agreement."
)
@click.option(
    "--output",
    "output_path",
    type=click.Path(dir_okay=False),
    default=None,
    help="New CSV file to write each position's result to as soon as it is measured.",
)
@click.option(
    "--pause/--no-pause",
    default=None,
    help="Wait for Enter before each position, to move the bar (default: on a real arm; not on"
    " the simulator, whose world holds every position at once).",
)
@click.option(
    "--touch-speed", type=FINITE, default=SP.TOUCH_SPEED_MM_S, show_default=True, help="mm/s."
)
@_find_option
@click.option("--json", "as_json", is_flag=True, help="Machine-readable output.")
@port_option
@config_option
def asme_volumetric_cmd(**o: Any) -> None:
    """The volumetric test: a ball bar in many positions, its length errors.

    Each ball is located with 5 touches (probe pointing down); the length is the distance of the
    two centres. Reports e = L - L_cal per position, max |e|, the range and 2 RMS, and passes
    when max |e| <= --mpe. ASME B89.4.22 asks for 20 or more positions and orientations.

    Example (the simulator's ball bar, all 20 positions present at once):
    aracmm asme-test volumetric --positions examples/ballbar/positions.csv --length 200
    --diameter 15 --mpe 0.5 --port "sim://?world=ballbar"
    """
    model = load_model(o["config_path"])
    settings = V.VolumetricSettings.from_file(
        model, o["positions_path"], length_mm=o["length"], diameter_mm=o["diameter"],
        mpe_mm=o["mpe"], tip_radius_mm=model.probe.effective_tip_radius_mm,
        touch_speed_mm_s=o["touch_speed"], find=o["find"], vernier=o["vernier"],
    )  # fmt: skip
    V.check_volumetric(settings)
    pause = o["pause"] if o["pause"] is not None else not o["port"].startswith("sim://")

    def before(k: int, n: int, a: np.ndarray, b: np.ndarray) -> None:
        if not pause:
            return
        try:
            click.prompt(
                f"place the bar at position {k}/{n} (A {a[0]:g} {a[1]:g} {a[2]:g},"
                f" B {b[0]:g} {b[1]:g} {b[2]:g}), then press Enter",
                default="",
                show_default=False,
                err=True,
            )
        except click.Abort:
            raise AracmmError(
                f"stopped before position {k}: no Enter on the input (use --no-pause when the"
                " positions need no one to move the bar)"
            ) from None

    def progress(k: int, n: int, length: float, error: float) -> None:
        _progress(f"[{k}/{n}] length {length:.4f} mm, error {error:+.4f} mm")

    log = V.BarLog(len(settings.bars), o["output_path"])
    try:
        with machine_session(o["port"], model) as machine:
            result = V.run_volumetric(
                machine, settings, log, before_position=before, progress=progress
            )
    except AracmmError as exc:
        raise log.stopped(exc) from None
    finally:
        log.close()
    if o["as_json"]:
        echo_json(result.to_dict())
        return
    res, n = result.evaluation, len(settings.bars)
    click.echo(f"volumetric test ({METHOD_NOTE})")
    click.echo(
        f"artefact: ball bar {o['length']:g} mm (calibrated), balls {o['diameter']:g} mm;"
        f" 5 touches per ball; {n} positions"
    )
    click.echo(f"{'position':>8} {'length (mm)':>12} {'error (mm)':>11}")
    for row in result.table():
        click.echo(f"{row['position']:>8} {row['length']:>12.4f} {row['error']:>+11.4f}")
    verdict = "PASS" if res.passed else "FAIL"
    click.echo(
        f"max |e| {res.max_abs:.4f} mm, range {res.range:.4f} mm, 2 RMS {res.two_rms:.4f} mm:"
        f" {verdict} against MPE {res.mpe:g} mm"
    )
