"""``aracmm probe-point``: options to :mod:`aracmm.procedures.probe_point` settings, the
measurement on the arm, the point and its statistics printed."""

from __future__ import annotations

from typing import Any

import click

from aracmm.cli._common import FINITE, NUMBERS, echo_json, main_group
from aracmm.cli.kin import config_option
from aracmm.cli.link import port_option
from aracmm.config import load_model
from aracmm.machine import machine_session
from aracmm.planning import ProbeCycle
from aracmm.procedures import align as A
from aracmm.procedures import probe_point as P

_TOUCH_SPEED = ProbeCycle().touch_speed  # the default, one source: aracmm.planning


@main_group.command("probe-point", context_settings=NUMBERS)
@click.option(
    "--at",
    "at",
    nargs=3,
    type=FINITE,
    required=True,
    metavar="X Y Z",
    help="The expected surface point (mm).",
)
@click.option(
    "--direction",
    nargs=3,
    type=FINITE,
    default=(0.0, 0.0, -1.0),
    show_default=True,
    metavar="DX DY DZ",
    help="Approach direction.",
)
@click.option("--repeat", type=int, default=1, show_default=True, help="Number of touches.")
@click.option(
    "--standoff",
    type=FINITE,
    default=P.STANDOFF_MM,
    show_default=True,
    help="Start this far before the expected point (mm).",
)
@click.option(
    "--max-travel",
    type=FINITE,
    default=P.MAX_TRAVEL_MM,
    show_default=True,
    help="Search this far past the expected point (mm).",
)
@click.option(
    "--speed",
    type=FINITE,
    default=_TOUCH_SPEED,
    show_default=True,
    help="Measuring touch speed (mm/s).",
)
@click.option("--single-touch", is_flag=True, help="No fast first touch.")
@click.option(
    "--vernier",
    is_flag=True,
    help="Locate each touch finer than one joint step (about 0.01 mm along the approach) by "
    "increments of several joints; where the arm's pose allows none, the touch is as usual.",
)
@click.option(
    "--part-frame",
    type=click.Path(dir_okay=False),
    default=None,
    metavar="FILE",
    help="A part-frame file from aracmm align: --at and --direction are in the part's frame "
    "and the point is reported in it (and in the base frame).",
)
@click.option("--json", "as_json", is_flag=True, help="Machine-readable output.")
@port_option
@config_option
def probe_point_cmd(**o: Any) -> None:
    """Measure one point: approach along --direction to a contact, report it.

    Reports the ball centre and the touched point (the centre moved by the tip radius along the
    approach: a single point has no neighbours to estimate the surface normal from). With
    --repeat N, the statistics of the N touches along the approach and per axis.

    With --part-frame FILE (from aracmm align) --at and --direction are in the part's frame
    and the point is also reported in it ("point" stays in the base frame).

    Example: aracmm probe-point --at 300 0 16 --repeat 10
    """
    model = load_model(o["config_path"])
    at, direction = tuple(o["at"]), tuple(o["direction"])
    frame = None if o["part_frame"] is None else A.load_part_frame(o["part_frame"])
    if frame is not None:
        at_b, dir_b = A.to_base(frame, at, direction)
        at, direction = tuple(map(float, at_b)), tuple(map(float, dir_b))
    settings = P.ProbePointSettings(
        model, at, direction, o["repeat"], o["standoff"],
        o["max_travel"], o["speed"], o["single_touch"], model.probe.effective_tip_radius_mm,
        o["vernier"],
    )  # fmt: skip
    P.check_probe_point(settings)
    with machine_session(o["port"], model, settings.direction_unit) as machine:
        result = P.run_probe_point(machine, settings)
    out = result.to_dict()
    if frame is not None:
        out["part_frame"] = {
            "file": o["part_frame"],
            "point": A.to_part(frame, out["point"])[0],
            "centre": A.to_part(frame, out["centre"])[0],
            "touches": A.to_part(frame, out["touches"]),
        }
    if o["as_json"]:
        echo_json(out)
        return
    n = out["n"]
    p = out["point"]
    click.echo(f"point: X {p[0]:.4f}  Y {p[1]:.4f}  Z {p[2]:.4f} mm  ({n} touch(es))")
    c = out["centre"]
    click.echo(f"ball centre: X {c[0]:.4f}  Y {c[1]:.4f}  Z {c[2]:.4f} mm")
    if frame is not None:
        q = out["part_frame"]["point"]
        click.echo(f"point in the part frame: X {q[0]:.4f}  Y {q[1]:.4f}  Z {q[2]:.4f} mm")
    if n > 1:
        s = out["along_direction"]
        click.echo(
            f"along the approach (from --at): mean {s['mean']:+.4f}  median {s['median']:+.4f}"
            f"  std {s['std']:.4f}  range {s['range']:.4f}  min {s['min']:+.4f}"
            f"  max {s['max']:+.4f} mm"
        )
