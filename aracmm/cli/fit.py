"""``aracmm fit sphere|plane|circle FILE``: geometric least-squares fits of measured points."""

from __future__ import annotations

from typing import Any

import click
import numpy as np

from aracmm import fitting
from aracmm.cli._common import echo_json, main_group


def _points(path: str) -> np.ndarray:
    from aracmm import io

    pts = io.read_points(path).points
    if len(pts) == 0:
        raise io.FileFormatError(f"{path}: no points")
    return pts


@main_group.group("fit")
def fit_group() -> None:
    """Fit a sphere, plane or circle to points by orthogonal distances.

    FILE: CSV, XYZ, PLY, STL (its vertices) or the NIST .ds format, in mm.
    """


def _common(f: Any) -> Any:
    f = click.option("--json", "as_json", is_flag=True, help="Machine-readable output.")(f)
    return click.argument("file", type=click.Path(dir_okay=False))(f)


@fit_group.command("sphere")
@_common
def fit_sphere_cmd(file: str, as_json: bool) -> None:
    """Least-squares sphere (algebraic start on centred data, then Levenberg-Marquardt).

    \b
    Examples (a 5 x 5 scan of the simulator's 25 mm sphere, then a NIST set in a clone):
      aracmm scan --corner 290 -10 80 --rows 5 --cols 5 --pitch 5 --max-travel 30 -o ball.stl \\
          --port "sim://?world=sphere"
      aracmm fit sphere ball.csv --json
      aracmm fit sphere tests/data/nist-spheres/sph14.ds --json
    """
    r = fitting.fit_sphere(_points(file))
    out = {
        "center": r.center,
        "diameter": r.diameter,
        "radius": r.radius,
        "rms": r.rms,
        "form": r.form,
        "n": len(r.residuals),
        "sigma_center": r.sigma_center,
        "sigma_diameter": r.sigma_diameter,
    }
    if as_json:
        echo_json(out)
        return
    c = r.center
    click.echo(
        f"sphere: centre X {c[0]:.6f} Y {c[1]:.6f} Z {c[2]:.6f}  diameter {r.diameter:.6f} mm"
    )
    click.echo(f"  {len(r.residuals)} points, RMS {r.rms:.6f} mm, form {r.form:.6f} mm")


@fit_group.command("plane")
@_common
def fit_plane_cmd(file: str, as_json: bool) -> None:
    """Total least-squares plane (exact: the smallest principal axis).

    \b
    Example (a 4 x 4 scan of the simulator's table):
      aracmm scan --corner 280 -20 20 --rows 4 --cols 4 --pitch 10 -o table.stl --port sim://table
      aracmm fit plane table.csv
    """
    r = fitting.fit_plane(_points(file))
    out = {"point": r.point, "normal": r.normal, "rms": r.rms, "form": r.form,
           "n": len(r.residuals)}  # fmt: skip
    if as_json:
        echo_json(out)
        return
    p, n = r.point, r.normal
    click.echo(
        f"plane: through X {p[0]:.6f} Y {p[1]:.6f} Z {p[2]:.6f}, normal"
        f" ({n[0]:.6f}, {n[1]:.6f}, {n[2]:.6f})"
    )
    click.echo(f"  {len(r.residuals)} points, RMS {r.rms:.6f} mm, flatness {r.form:.6f} mm")


@fit_group.command("circle")
@_common
def fit_circle_cmd(file: str, as_json: bool) -> None:
    """Least-squares circle in space (3D orthogonal distances).

    \b
    Example (the ball centres of the sphere test's 8 equator touches, examples/README.md):
      aracmm fit circle examples/fit/ring.xyz --json
    """
    r = fitting.fit_circle(_points(file))
    out = {"center": r.center, "normal": r.normal, "diameter": r.diameter, "rms": r.rms,
           "form": r.form, "n": len(r.residuals)}  # fmt: skip
    if as_json:
        echo_json(out)
        return
    c, n = r.center, r.normal
    click.echo(
        f"circle: centre X {c[0]:.6f} Y {c[1]:.6f} Z {c[2]:.6f}, axis ({n[0]:.6f}, {n[1]:.6f},"
        f" {n[2]:.6f}), diameter {r.diameter:.6f} mm"
    )
    click.echo(f"  {len(r.residuals)} points, RMS {r.rms:.6f} mm, form {r.form:.6f} mm")
