"""``aracmm asme-test sphere``: the effective-diameter test on a reference sphere."""

from __future__ import annotations

import os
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
from aracmm.link.errors import ProbeNoContactError
from aracmm.machine import ArmMachine, ensure_ready, open_arm
from aracmm.metrology import (
    METHOD_NOTE,
    evaluate_ballbar,
    evaluate_point,
    evaluate_sphere,
    find_sphere,
    fit_tool_offset,
    joint_path_clearance,
    locate_sphere,
    orientation_rotation,
    parse_bar_positions,
    plan_sphere_waypoints,
    point_test_configurations,
    run_sphere_pattern,
    sphere_pattern,
    sphere_route,
    travel_top,
)

DOWN = (0.0, 0.0, -1.0)


def _find_option(f: Any) -> Any:
    return click.option(
        "--find",
        is_flag=True,
        help="Find the sphere first (5 long searches: it may be up to its radius, at most 8 mm,"
        " from where it is said to be), then measure around what was found.",
    )(f)


def _missed(exc: Exception, where: str = "--center") -> AracmmError:
    """A search that found nothing: most likely the sphere is not where it was said to be."""
    return AracmmError(
        f"{exc}: the sphere is not where {where} says (the searches reach 3 mm past its"
        " nominal surface); give its centre more closely, or add --find"
    )


def _sphere_options(f: Any) -> Any:
    f = _find_option(f)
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
    then: Any = None,
    find: bool = False,
) -> tuple[list[Any], np.ndarray, Any]:
    """Check every place the ball will go (probe pointing down), then touch the pattern
    (around the centre :func:`find_sphere` finds first, with ``find``):
    ``(points, ball centres, then(machine, centre))``; ``then`` (optional) runs in the same
    session after the pattern. Bad input is an AracmmError before any motion."""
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
    if find:
        route = sphere_route(sphere_pattern(c, diameter, tip_radius, "5"), c, diameter,
                             tip_radius, find=True)  # fmt: skip
        _check_route(kin, route, "the search for the sphere (--find)")
    with open_arm(port, model) as arm:
        ensure_ready(arm)
        m = ArmMachine(arm, DOWN)
        m.travel(ways[0][0], 60.0)
        try:
            if find:
                c = find_sphere(m, c, diameter, tip_radius)
                pts = sphere_pattern(c, diameter, tip_radius, pattern, azimuth_deg=azimuth_deg)
            centres = run_sphere_pattern(m, pts, c, diameter, tip_radius, touch_speed=touch_speed)
            extra = then(m, c) if then is not None else None
        except ProbeNoContactError as exc:
            raise _missed(exc) from None
    return pts, centres, extra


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
    pts, centres, _ = _touch_sphere(
        model, o["port"], o["center"], o["diameter"], r, o["pattern"], o["azimuth"],
        o["touch_speed"], find=o["find"],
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
    measurement alike and is left as it is). Writes effective_tip_diameter_mm and
    qualified_tool_mm into the config's [probe] table, keeping a timestamped backup.

    Example: aracmm qualify --center 300 0 60 --diameter 25 --port "sim://?world=sphere"
    """
    from aracmm.config import default_config_path, write_probe_qualification
    from aracmm.fitting import fit_sphere

    path = o["config_path"] or str(default_config_path())
    model = load_model(path)
    kin = model.kinematics
    r_nom = model.probe.tip_radius_mm
    c = np.asarray(o["center"], dtype=float)
    d = o["diameter"]
    spins: list[float] = []
    if o["spins"].strip().lower() != "none":
        try:
            spins = [float(x) for x in o["spins"].split(",") if x.strip()]
        except ValueError:
            raise AracmmError(
                f"--spins must be numbers separated by commas, got {o['spins']!r}"
            ) from None
        if len(spins) < 2 or not all(np.isfinite(spins)):
            raise AracmmError("--spins needs 2 or more finite angles (deg), or 'none'")
    rots = [orientation_rotation(c, -1, 0.0, s) for s in spins]
    if spins:
        route = sphere_route(sphere_pattern(c, d, r_nom, "5"), c, d, r_nom)
        for spin, rot in zip(spins, rots, strict=True):
            _check_route(kin, route, f"spin {spin:g}: the sphere", rot)
    to_flange = kin.flange_T_tool[:3, :3].T

    def spun(m: ArmMachine, c: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        found, flange = [], []
        top = travel_top(c, d, r_nom)
        for rot in rots:
            here = m.position()
            m.move(np.array([here[0], here[1], top[2]]), 60.0)
            m.set_orientation(rot)
            m.travel(top, 60.0)
            flange.append(K.fk(kin, m._q()[None])[0, :3, :3] @ to_flange)
            found.append(locate_sphere(m, c, d, r_nom, touch_speed=o["touch_speed"])[0])
        return np.array(found), np.array(flange)

    _, centres, (spin_centres, flange_rots) = _touch_sphere(
        model, o["port"], c, d, r_nom, o["pattern"], 0.0, o["touch_speed"], spun, o["find"]
    )
    fit = fit_sphere(centres)
    r_eff = fit.radius - d / 2.0
    if not 0.0 < r_eff < 2.0 * r_nom:
        raise AracmmError(
            f"qualification gave an effective tip radius of {r_eff:.4f} mm for a {r_nom:g} mm"
            " ball: check --center, --diameter and the sphere"
        )
    old_tool = model.probe.tool_mm()
    tool = None
    tq = None
    if spins:
        tq = fit_tool_offset(spin_centres, flange_rots)
        if float(np.linalg.norm(tq.delta)) > 5.0:
            raise AracmmError(
                f"qualification moved the tool by {np.linalg.norm(tq.delta):.2f} mm: check the"
                " probe's mounting and the config's [probe] length_mm and offset_mm"
            )
        tool = old_tool + tq.delta
    backup = None if o["no_write"] else write_probe_qualification(path, 2.0 * r_eff, tool_mm=tool)
    out = {
        "method": METHOD_NOTE,
        "config": path,
        "nominal_tip_diameter_mm": 2.0 * r_nom,
        "effective_tip_diameter_mm": 2.0 * r_eff,
        "sphere_center": fit.center,
        "form_mm": fit.form,
        "n_points": len(centres),
        "touch_speed_mm_s": o["touch_speed"],
        "spins_deg": spins,
        "spin_centres": spin_centres if spins else [],
        "tool_mm_before": old_tool,
        "qualified_tool_mm": tool,
        "tool_correction_mm": tq.delta if tq else None,
        "tool_axes_qualified": ["xyz"[i] for i in range(3) if tq and tq.observable[i]],
        "tool_residual_mm": float(np.abs(tq.residuals).max()) if tq else None,
        "backup": str(backup) if backup else None,
    }
    if o["as_json"]:
        echo_json(out)
        return
    click.echo(
        f"effective tip diameter {2 * r_eff:.4f} mm (nominal {2 * r_nom:g} mm), from"
        f" {len(centres)} touches at {o['touch_speed']:g} mm/s; form {fit.form:.4f} mm"
    )
    if tq is not None and tool is not None:
        axes = ", ".join(out["tool_axes_qualified"])
        click.echo(
            f"tool (ball centre in the flange frame) {tool[0]:.4f} {tool[1]:.4f} {tool[2]:.4f} mm:"
            f" moved {tq.delta[0]:+.4f} {tq.delta[1]:+.4f} {tq.delta[2]:+.4f} mm (qualified"
            f" along {axes}; {len(spins)} spins, centres agree to"
            f" {out['tool_residual_mm']:.4f} mm after)"
        )
    if backup:
        click.echo(f"written to {path} (backup {backup})")


# ----------------------------------------------------------------------- single-point test


def _progress(msg: str) -> None:
    click.echo(msg, err=True)


def _check_route(kin: Any, where: np.ndarray, what: str, rotation: Any = None) -> None:
    """Every ball position of ``where`` reachable with the probe pointing down (or held at
    ``rotation``), or an error."""
    poses = (
        tf.approach_poses(where, DOWN) if rotation is None else tf.oriented_poses(where, rotation)
    )
    ik = K.ik(kin, poses)
    if not ik.ok.all():
        i = int(np.argmin(ik.ok))
        raise AracmmError(
            f"{what} cannot be probed: " + K.explain_failure(kin, ik, i, list(map(float, where[i])))
        )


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
@click.option("--touch-speed", type=float, default=5.0, show_default=True, help="mm/s.")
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
    kin = model.kinematics
    r = model.probe.effective_tip_radius_mm
    c = np.asarray(o["center"], dtype=float)
    d = o["diameter"]
    if not o["n_configs"] >= 2:
        raise AracmmError(f"--configs must be 2 or more, got {o['n_configs']}")
    if not o["touch_speed"] > 0:
        raise AracmmError(f"--touch-speed must be positive, got {o['touch_speed']:g}")
    configs, why = point_test_configurations(kin, c, d, r, o["n_configs"])
    if len(configs) < 2:
        reason = f": {why[0]}" if why else ""
        raise AracmmError(
            f"the sphere at {c[0]:g} {c[1]:g} {c[2]:g} can be probed from {len(configs)}"
            f" configuration(s), the test needs 2{reason}"
        )
    if o["find"]:
        route = sphere_route(sphere_pattern(c, d, r, "5"), c, d, r, find=True)
        _check_route(kin, route, "the search for the sphere (--find)")
    # the orientation changes happen high over the sphere: check they keep clear of it
    top = travel_top(c, d, r)
    q_top = []
    for cfg in configs:
        pose = tf.oriented_poses(top, cfg.rotation)
        q_top.append(K.ik(kin, pose, branch=cfg.branch).joints[0])
    for a, b, cfg in zip(q_top, q_top[1:], configs[1:], strict=False):
        room = joint_path_clearance(kin, a, b, [[*c, d / 2]])
        if room < r + 1.0:
            raise AracmmError(
                f"turning to '{cfg.name}' over the sphere would bring the ball within"
                f" {room - r:.1f} mm of it"
            )
    centres: list[np.ndarray] = []
    rows: list[dict[str, Any]] = []
    with open_arm(o["port"], model) as arm:
        ensure_ready(arm)
        m = ArmMachine(arm, DOWN)
        found = c
        for k, cfg in enumerate(configs):
            if k:
                here = m.position()
                m.move(np.array([here[0], here[1], top[2]]), 60.0)
            m.set_orientation(cfg.rotation, cfg.branch)
            m.travel(top, 60.0)
            q = np.degrees(m._q())
            try:
                if o["find"] and not k:
                    found = find_sphere(m, c, d, r)
                    top = travel_top(found, d, r)
                centre, balls = locate_sphere(m, found, d, r, touch_speed=o["touch_speed"])
            except ProbeNoContactError as exc:
                raise _missed(exc) from None
            centres.append(centre)
            rows.append({"configuration": cfg.name, "branch": K.BRANCH_NAMES[cfg.branch],
                         "joints_deg": q, "rotation": cfg.rotation, "centre": centre,
                         "touches": balls})  # fmt: skip
            _progress(f"[{k + 1}/{len(configs)}] {cfg.name}: centre {centre[0]:.4f}"
                      f" {centre[1]:.4f} {centre[2]:.4f}")  # fmt: skip
    res = evaluate_point(np.array(centres))
    for row, cc in zip(rows, centres, strict=True):
        row["deviation_mm"] = float(np.linalg.norm(cc - res.mean))
    dist = float(np.hypot(c[0], c[1]))
    out = {
        "method": METHOD_NOTE,
        "artefact": {"nominal_center": c, "calibrated_diameter": d},
        "distance_from_base_mm": dist,
        "tip_radius_mm": r,
        "points_per_centre": 5,
        "n_configurations": res.n,
        "mean": res.mean,
        "l_dia": res.l_dia,
        "two_sigma": res.two_sigma,
        "max_deviation": res.max_dev,
        "half_range_xyz": res.half_range_xyz,
        "configurations": rows,
        "not_reachable": why,
        "statistic": "L_Dia = diameter of the smallest sphere enclosing the centres; 2 sigma ="
        " twice the sample standard deviation of their distances from the mean; the paper's"
        " '+-' figure is read as max_deviation, the largest distance from the mean",
    }
    if o["as_json"]:
        echo_json(out)
        return
    click.echo(f"single-point test ({METHOD_NOTE})")
    click.echo(
        f"artefact: {d:g} mm sphere, {dist:.0f} mm from the base axis; 5 touches per centre;"
        f" {res.n} configurations"
    )
    click.echo(f"{'configuration':<40} {'J4':>8} {'J5':>8} {'J6':>8} {'deviation (mm)':>15}")
    for row in rows:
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
@click.option("--length", type=float, required=True, help="Calibrated ball-centre distance (mm).")
@click.option("--diameter", type=float, required=True, help="Diameter of the bar's balls (mm).")
@click.option(
    "--mpe", type=float, required=True, help="Maximum permissible length error (mm), by agreement."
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
@click.option("--touch-speed", type=float, default=5.0, show_default=True, help="mm/s.")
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
    from pathlib import Path

    model = load_model(o["config_path"])
    kin = model.kinematics
    r = model.probe.effective_tip_radius_mm
    d, length = o["diameter"], o["length"]
    for name in ("diameter", "length", "mpe", "touch_speed"):
        if not o[name] > 0:
            raise AracmmError(f"--{name.replace('_', '-')} must be positive, got {o[name]:g}")
    src = o["positions_path"]
    try:
        text = Path(src).read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise AracmmError(f"{src}: cannot read: {exc}") from None
    bars = parse_bar_positions(text, src)
    for k, (a, b) in enumerate(bars, 1):
        nominal = float(np.linalg.norm(b - a))
        if abs(nominal - length) > max(5.0, 0.05 * length):
            raise AracmmError(
                f"{src}: position {k}: the nominal centres are {nominal:.1f} mm apart, but"
                f" --length is {length:g} mm"
            )
    balls = bars.reshape(-1, 3)
    for i, c in enumerate(balls):
        pts = sphere_pattern(c, d, r, "5")
        route = sphere_route(pts, c, d, r, find=o["find"])
        _check_route(kin, route, f"position {i // 2 + 1} ball {'ab'[i % 2]}")
    # between balls: up to a height clear of them all, across, down
    safe_z = float(balls[:, 2].max()) + d / 2 + r + 30.0
    over = np.column_stack([balls[:, :2], np.full(len(balls), safe_z)])
    _check_route(kin, over, "the travel height over the bar")
    q_over = K.ik(kin, tf.approach_poses(over, DOWN)).joints
    spheres = np.column_stack([balls, np.full(len(balls), d / 2)])
    for i in range(1, len(balls)):
        room = joint_path_clearance(kin, q_over[i - 1], q_over[i], spheres)
        if room < r + 1.0:
            raise AracmmError(
                f"the travel to position {i // 2 + 1} would bring the ball within"
                f" {room - r:.1f} mm of a ball: space the positions out or lower them"
            )
    pause = o["pause"] if o["pause"] is not None else not o["port"].startswith("sim://")
    out_f = None
    if o["output_path"]:
        try:
            out_f = open(o["output_path"], "x", encoding="utf-8")
        except FileExistsError:
            raise AracmmError(
                f"{o['output_path']}: already exists; give another --output (nothing is"
                " overwritten)"
            ) from None
        except OSError as exc:
            raise AracmmError(f"{o['output_path']}: cannot write: {exc}") from None
        out_f.write("position,ax,ay,az,bx,by,bz,length,error\n")
        out_f.flush()
    measured: list[np.ndarray] = []
    touches: list[list[np.ndarray]] = []
    try:
        with open_arm(o["port"], model) as arm:
            ensure_ready(arm)
            m = ArmMachine(arm, DOWN)
            for k, (a, b) in enumerate(bars, 1):
                if pause:
                    try:
                        click.prompt(
                            f"place the bar at position {k}/{len(bars)} (A {a[0]:g} {a[1]:g}"
                            f" {a[2]:g}, B {b[0]:g} {b[1]:g} {b[2]:g}), then press Enter",
                            default="",
                            show_default=False,
                            err=True,
                        )
                    except click.Abort:
                        raise AracmmError(
                            f"stopped before position {k}: no Enter on the input (use"
                            " --no-pause when the positions need no one to move the bar)"
                        ) from None
                pair, touched = [], []
                for c in (a, b):
                    here = m.position()
                    if here[2] < safe_z:
                        m.move(np.array([here[0], here[1], safe_z]), 60.0)
                    m.travel(np.array([c[0], c[1], safe_z]), 60.0)
                    try:
                        centre, balls_touched = locate_sphere(
                            m, c, d, r, touch_speed=o["touch_speed"], find=o["find"]
                        )
                    except ProbeNoContactError as exc:
                        raise _missed(exc, "the positions file") from None
                    pair.append(centre)
                    touched.append(balls_touched)
                measured.append(np.array(pair))
                touches.append(touched)
                got = float(np.linalg.norm(pair[1] - pair[0]))
                if out_f:
                    vals = ",".join(f"{v:.6f}" for v in (*pair[0], *pair[1], got, got - length))
                    out_f.write(f"{k},{vals}\n")
                    out_f.flush()
                    os.fsync(out_f.fileno())
                _progress(f"[{k}/{len(bars)}] length {got:.4f} mm, error {got - length:+.4f} mm")
    except AracmmError as exc:
        saved = f" (saved in {o['output_path']})" if out_f else ""
        raise AracmmError(
            f"{exc}; {len(measured)} of {len(bars)} positions measured{saved}"
        ) from None
    finally:
        if out_f:
            out_f.close()
    pairs = np.array(measured)
    res = evaluate_ballbar(pairs[:, 0], pairs[:, 1], length, o["mpe"])
    table = [
        {"position": k + 1, "nominal_a": bars[k, 0], "nominal_b": bars[k, 1], "a": p[0], "b": p[1],
         "length": float(np.linalg.norm(p[1] - p[0])), "error": float(e),
         "touches_a": t[0], "touches_b": t[1]}
        for k, (p, e, t) in enumerate(zip(pairs, res.errors, touches, strict=True))
    ]  # fmt: skip
    out = {
        "method": METHOD_NOTE,
        "artefact": {"calibrated_length": length, "ball_diameter": d},
        "tip_radius_mm": r,
        "points_per_ball": 5,
        "n_positions": len(bars),
        "max_abs_error": res.max_abs,
        "range": res.range,
        "two_rms": res.two_rms,
        "mpe": res.mpe,
        "passed": res.passed,
        "positions": table,
        "statistic": "e = L_measured - L_cal per position; max |e| against the MPE; range ="
        " max e - min e; 2 RMS = 2 sqrt(mean e^2)",
    }
    if o["as_json"]:
        echo_json(out)
        return
    click.echo(f"volumetric test ({METHOD_NOTE})")
    click.echo(
        f"artefact: ball bar {length:g} mm (calibrated), balls {d:g} mm; 5 touches per ball;"
        f" {len(bars)} positions"
    )
    click.echo(f"{'position':>8} {'length (mm)':>12} {'error (mm)':>11}")
    for row in table:
        click.echo(f"{row['position']:>8} {row['length']:>12.4f} {row['error']:>+11.4f}")
    verdict = "PASS" if res.passed else "FAIL"
    click.echo(
        f"max |e| {res.max_abs:.4f} mm, range {res.range:.4f} mm, 2 RMS {res.two_rms:.4f} mm:"
        f" {verdict} against MPE {res.mpe:g} mm"
    )
