"""``aracmm asme-test sphere``: the effective-diameter test on a reference sphere."""

from __future__ import annotations

from typing import Any

import click
import numpy as np

from aracmm import kinematics as K
from aracmm import transforms as tf
from aracmm.cli._common import NUMBERS, echo_json, main_group
from aracmm.cli.kin import config_option
from aracmm.cli.link import port_option
from aracmm.config import load_model
from aracmm.errors import AracmmError
from aracmm.machine import ArmMachine, ensure_ready, open_arm
from aracmm.metrology import (
    METHOD_NOTE,
    evaluate_sphere,
    plan_sphere_waypoints,
    run_sphere_pattern,
    sphere_pattern,
)

DOWN = (0.0, 0.0, -1.0)


def _sphere_options(f: Any) -> Any:
    f = click.option("--diameter", type=float, required=True, help="Calibrated diameter (mm).")(f)
    return click.option(
        "--center",
        nargs=3,
        type=float,
        required=True,
        metavar="X Y Z",
        help="Nominal centre of the reference sphere (mm).",
    )(f)


def _touch_sphere(
    model: Any,
    port: str,
    center: Any,
    diameter: float,
    tip_radius: float,
    pattern: str,
    azimuth_deg: float,
    touch_speed: float,
) -> tuple[list[Any], np.ndarray]:
    """Check every place the ball will go (probe pointing down), then touch the pattern:
    ``(points, ball centres)``. Bad input is an AracmmError before any motion."""
    c = np.asarray(center, dtype=float)
    pts = sphere_pattern(c, diameter, tip_radius, pattern, azimuth_deg=azimuth_deg)
    if not touch_speed > 0:
        raise AracmmError(f"--touch-speed must be positive, got {touch_speed:g}")
    kin = model.kinematics
    ways = plan_sphere_waypoints(pts, c, diameter, tip_radius)
    bad = []
    for p, way in zip(pts, ways, strict=True):
        where = np.array([*way, p.end])
        ik = K.ik(kin, tf.approach_poses(where, DOWN))
        if not ik.ok.all():
            i = int(np.argmin(ik.ok))
            bad.append(
                f"lat {p.lat_deg:g} lon {p.lon_deg:g}: "
                + K.explain_failure(kin, ik, i, list(map(float, where[i])))
            )
    if bad:
        more = f" (and {len(bad) - 1} more)" if len(bad) > 1 else ""
        raise AracmmError(f"the pattern cannot be probed: {bad[0]}{more}")
    with open_arm(port, model) as arm:
        ensure_ready(arm)
        m = ArmMachine(arm, DOWN)
        m.travel(ways[0][0], 60.0)
        centres = run_sphere_pattern(m, pts, c, diameter, tip_radius, touch_speed=touch_speed)
    return pts, centres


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
    type=float,
    default=0.0,
    show_default=True,
    help="Longitude 0 of the pattern, from the base +X axis (deg).",
)
@click.option(
    "--touch-speed",
    type=float,
    default=5.0,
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
    r = model.probe.effective_tip_radius_mm
    pts, centres = _touch_sphere(
        model, o["port"], o["center"], o["diameter"], r, o["pattern"], o["azimuth"],
        o["touch_speed"],
    )  # fmt: skip
    res = evaluate_sphere(centres, o["diameter"], r)
    table = [
        {"latitude_deg": p.lat_deg, "longitude_deg": p.lon_deg, "diameter_diff_mm": float(dd),
         "centre": cc}
        for p, dd, cc in zip(pts, res.point_diameter_diff, centres, strict=True)
    ]  # fmt: skip
    out = {
        "method": METHOD_NOTE,
        "artefact": {"nominal_center": o["center"], "calibrated_diameter": o["diameter"]},
        "tip_radius_mm": r,
        "pattern": o["pattern"],
        "n_points": res.n_points,
        "center": res.center,
        "diameter": res.diameter,
        "p_size": res.p_size,
        "p_form": res.p_form,
        "rms": res.rms,
        "points": table,
        "statistic": "P_Size = D_fit - 2 r_tip - D_cal; P_Form = max - min radial residual;"
        " per point: 2 x radial deviation from the calibrated sphere at the fitted centre",
    }
    if o["as_json"]:
        echo_json(out)
        return
    click.echo(f"sphere test ({METHOD_NOTE})")
    click.echo(
        f"artefact: diameter {o['diameter']:g} mm (calibrated); tip radius {r:g} mm;"
        f" {res.n_points} points"
    )
    click.echo(f"{'latitude':>9} {'longitude':>10} {'diameter difference (mm)':>26}")
    for row in table:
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
    type=float,
    default=5.0,
    show_default=True,
    help="Measuring touch speed (mm/s): qualify at the speed you will measure at.",
)
@click.option("--no-write", is_flag=True, help="Report only; leave the config file alone.")
@click.option("--json", "as_json", is_flag=True, help="Machine-readable output.")
@port_option
@config_option
def qualify_cmd(**o: Any) -> None:
    """Probe qualification on a reference sphere: the effective tip diameter.

    Touches the sphere like `aracmm asme-test sphere` with the nominal tip, fits the ball
    centres, and takes the effective tip radius as R_fit - D_cal / 2 (it absorbs the mean
    pre-travel, the trigger delay at this speed and the arm's mean yield). Writes
    effective_tip_diameter_mm into the config's [probe] table, keeping a timestamped backup.

    Example: aracmm qualify --center 300 0 60 --diameter 25 --port "sim://?world=sphere"
    """
    from aracmm.config import default_config_path, write_probe_qualification
    from aracmm.fitting import fit_sphere

    path = o["config_path"] or str(default_config_path())
    model = load_model(path)
    r_nom = model.probe.tip_radius_mm
    _, centres = _touch_sphere(
        model, o["port"], o["center"], o["diameter"], r_nom, o["pattern"], 0.0, o["touch_speed"]
    )
    fit = fit_sphere(centres)
    r_eff = fit.radius - o["diameter"] / 2.0
    if not 0.0 < r_eff < 2.0 * r_nom:
        raise AracmmError(
            f"qualification gave an effective tip radius of {r_eff:.4f} mm for a {r_nom:g} mm"
            " ball: check --center, --diameter and the sphere"
        )
    backup = None if o["no_write"] else write_probe_qualification(path, 2.0 * r_eff)
    out = {
        "method": METHOD_NOTE,
        "config": path,
        "nominal_tip_diameter_mm": 2.0 * r_nom,
        "effective_tip_diameter_mm": 2.0 * r_eff,
        "sphere_center": fit.center,
        "form_mm": fit.form,
        "n_points": len(centres),
        "touch_speed_mm_s": o["touch_speed"],
        "backup": str(backup) if backup else None,
    }
    if o["as_json"]:
        echo_json(out)
        return
    click.echo(
        f"effective tip diameter {2 * r_eff:.4f} mm (nominal {2 * r_nom:g} mm), from"
        f" {len(centres)} touches at {o['touch_speed']:g} mm/s; form {fit.form:.4f} mm"
    )
    if backup:
        click.echo(f"written to {path} (backup {backup})")
