"""``aracmm chamfer``: compare a scan with its reference (Chamfer distance, deviations).

Parses the options into one :class:`aracmm.compare.CompareOptions`, calls
:func:`aracmm.compare.compare_scan`, prints the report and draws the optional outputs; the
numbers (deviation colours, plot axes, grid columns, sections) come from
:mod:`aracmm.compare`."""

from __future__ import annotations

import importlib.util
import json
from io import BytesIO
from pathlib import Path

import click
import numpy as np

from aracmm import compare as cmp
from aracmm import io
from aracmm import transforms as tf
from aracmm.cli._common import FINITE, NUMBERS, echo_json, main_group, usage_error
from aracmm.compare.options import Align, Crop, Mode
from aracmm.shapes import Mesh

PLOT_HINT = "pip install 'aracmm[plot]' (matplotlib)"


def parse_transform(text: str) -> np.ndarray:
    """``--init-transform``: a file (JSON ``[[..4..]x4]`` or 16 numbers), 16 numbers (a 4x4
    matrix, row by row) or 6 numbers ``X Y Z RX RY RZ`` (mm, deg, fixed-axis X-Y-Z as in
    ``aracmm fk``), separated by commas or spaces. Returns ``ref_T_scan`` ``(4, 4)``."""
    source = text
    p = Path(text)
    if p.suffix and p.is_file():
        try:
            source = p.read_text()
        except (OSError, UnicodeDecodeError) as exc:
            raise usage_error(f"--init-transform: cannot read {text}: {exc}") from None
        try:
            data = json.loads(source)
        except json.JSONDecodeError:
            data = None
        if data is not None:
            if isinstance(data, dict):
                data = data.get("transform", data.get("matrix"))
            try:
                m = np.asarray(data, dtype=np.float64)
            except (TypeError, ValueError):
                raise usage_error(f"--init-transform: {text} holds no 4x4 matrix") from None
            if m.shape != (4, 4):
                raise usage_error(f"--init-transform: {text} holds shape {m.shape}, need 4x4")
            return m
    try:
        vals = [float(v) for v in source.replace(",", " ").replace(";", " ").split()]
    except ValueError:
        raise usage_error(
            f"--init-transform {text!r}: give 6 numbers X,Y,Z,RX,RY,RZ (mm, deg), 16 numbers "
            "(a 4x4 matrix row by row) or a file"
        ) from None
    if len(vals) == 6:
        return tf.pose(np.array(vals[:3]), np.radians(np.array(vals[3:])))[0]
    if len(vals) == 16:
        return np.array(vals).reshape(4, 4)
    raise usage_error(
        f"--init-transform: got {len(vals)} numbers; give 6 (X,Y,Z,RX,RY,RZ in mm and deg) "
        "or 16 (a 4x4 matrix row by row)"
    )


def _read_scan(path: str) -> tuple[np.ndarray, np.ndarray | None, str]:
    data = io.read_points(path, drop_nonfinite=True)
    faces = data.faces if data.faces is not None and len(data.faces) else None
    if len(data.points) == 0:
        raise io.FileFormatError(f"{path}: no points")
    return data.points, faces, data.format


#: The densest reference sampling (points per mm²): 0.03 mm apart; beyond, memory runs out.
MAX_DENSITY = 1000.0


@main_group.command("chamfer", context_settings=NUMBERS)
@click.argument("scan", type=click.Path(dir_okay=False))
@click.argument("ref", type=click.Path(dir_okay=False))
@click.option(
    "--mode",
    type=click.Choice(["exact", "points"]),
    default="exact",
    show_default=True,
    help="exact: point-to-surface distances both ways; points: plain point-set CD (KD-tree).",
)
@click.option(
    "--crop",
    type=click.Choice(["auto", "none"]),
    default="auto",
    show_default=True,
    help="auto: compare only reference surface the scan could see (facing the probe, inside "
    "the scan's footprint, not occluded); none: the whole reference.",
)
@click.option(
    "--align",
    type=click.Choice(["none", "icp"]),
    default="none",
    show_default=True,
    help="icp: rigid ICP of the scan onto the reference first (no scale, no reflection); "
    "without a start it searches (principal axes, turns about the approach) and refuses an "
    "ambiguous fit.",
)
@click.option(
    "--init-transform",
    default=None,
    metavar="T",
    help="Initial ref_T_scan: X,Y,Z,RX,RY,RZ (mm, deg), 16 numbers or a JSON/text file. "
    "With --align none it is applied as is; with icp it is the only start (default: search).",
)
@click.option(
    "--part-frame",
    type=click.Path(dir_okay=False),
    default=None,
    metavar="FILE",
    help="A part-frame file from aracmm align: the scan (in the arm's base frame) is moved "
    "into the part's frame, the model's, with its part_T_base (as --init-transform).",
)
@click.option(
    "--approach",
    nargs=3,
    type=FINITE,
    default=cmp.DEFAULT_APPROACH,
    show_default=True,
    metavar="DX DY DZ",
    help="The probe's direction of travel in the scan's frame (straight down by default).",
)
@click.option(
    "--density",
    type=FINITE,
    default=cmp.DEFAULT_DENSITY,
    show_default=True,
    metavar="PTS_PER_MM2",
    help="Reference sampling density (uniform by area).",
)
@click.option("--seed", type=int, default=0, show_default=True, help="Seed of the sampling.")
@click.option(
    "--ply-out",
    type=click.Path(dir_okay=False),
    default=None,
    help="Write the scan coloured by signed deviation (blue inside, red outside) as PLY, with a "
    "'deviation' scalar (mm).",
)
@click.option(
    "--png-out",
    type=click.Path(dir_okay=False),
    default=None,
    help="Deviation map from above and cross-sections of the first and last grid column "
    "(needs the plot extra: matplotlib).",
)
@click.option(
    "--html",
    "html_out",
    type=click.Path(dir_okay=False),
    default=None,
    metavar="FILE",
    help="Write the self-contained HTML report (the reference in 3D, the scan coloured by "
    "signed deviation, the statistics; opens offline), with FILE's stem .inspection.json and "
    ".inspection.csv (every point) beside it.",
)
@click.option("--json", "as_json", is_flag=True, help="Machine-readable output.")
def chamfer_cmd(
    scan: str,
    ref: str,
    mode: Mode,
    crop: Crop,
    align: Align,
    init_transform: str | None,
    part_frame: str | None,
    approach: tuple[float, float, float],
    density: float,
    seed: int,
    ply_out: str | None,
    png_out: str | None,
    html_out: str | None,
    as_json: bool,
) -> None:
    """Compare SCAN (STL, PLY, CSV or XYZ, mm) with the reference REF (STL or PLY mesh).

    The default is exact and fair: every scan point's distance to the reference surface, and
    uniform samples of the visible reference (--density per mm², --seed) to the scan's surface
    (a mesh) or points. Reports both one-sided means, their sum (the Chamfer distance of the
    paper's eq. 12), RMS, Hausdorff and percentiles, in mm.

    The scan is in the arm's base frame, the model in its own (the part's): --align icp finds
    the part by itself (several starts, the best cropped residual wins; refused when two
    different poses fit equally well), --part-frame FILE (from aracmm align) or
    --init-transform says where it is.

    \b
    Examples (wing.stl, .csv, .ply from `aracmm scan --help`'s example; the simulator's wing
    sits at X 250, Y -75, so --init-transform brings the scan into the model's frame, and
    starts ICP there):
      aracmm chamfer wing.stl examples/wing/naca6409.stl --align icp --json
      aracmm chamfer wing.stl examples/wing/naca6409.stl --init-transform=-250,75,0,0,0,0 --json
      aracmm chamfer wing.csv examples/wing/naca6409.stl --init-transform=-250,75,0,0,0,0 \\
          --mode points --density 10
      aracmm chamfer wing.ply examples/wing/naca6409.stl --init-transform=-250,75,0,0,0,0 \\
          --align icp --ply-out dev.ply --png-out dev.png --html dev.html
    """
    if not 0 < density <= MAX_DENSITY:
        raise usage_error(
            f"--density must be a positive number of points per mm², at most {MAX_DENSITY:g},"
            f" got {density:g}"
        )
    if png_out is not None and importlib.util.find_spec("matplotlib") is None:
        raise usage_error(f"--png-out needs matplotlib, which is not installed: {PLOT_HINT}")
    html_files = report_files(html_out, (scan, ref)) if html_out is not None else None
    for out in (ply_out, png_out, html_out):
        if out is not None and not Path(out).resolve().parent.is_dir():
            raise usage_error(f"cannot write {out}: its directory does not exist")
    if part_frame is not None and init_transform is not None:
        raise usage_error("give --part-frame or --init-transform, not both")
    init = parse_transform(init_transform) if init_transform is not None else None
    if part_frame is not None:
        from aracmm.procedures.align import load_part_frame

        init = load_part_frame(part_frame)
    points, faces, scan_format = _read_scan(scan)
    ref_data = io.read_mesh(ref, merge=False)
    reference = Mesh(ref_data.vertices, ref_data.faces)
    options = cmp.CompareOptions(
        mode=mode,
        crop=crop,
        approach=approach,
        density=density,
        seed=seed,
        align=align,
        init_transform=init,
        signed=ply_out is not None or png_out is not None or html_out is not None,
    )
    report = cmp.compare_scan(points, reference, faces, options)
    if ply_out is not None:
        assert report.scan_signed is not None
        io.write_ply(
            ply_out,
            report.scan_points,
            faces,
            colors=cmp.deviation_colors(report.scan_signed),
            scalars={"deviation": report.scan_signed},
            comment="aracmm chamfer: scan in the reference frame, coloured by signed deviation "
            "(mm; red outside the material, blue inside)",
        )
    if png_out is not None:
        write_png(png_out, report, reference)
    if html_files is not None:
        source = part_frame or (init_transform and "--init-transform")
        write_html(html_files, report, reference, scan, ref, source)
    summary = report.to_dict()
    summary["scan"] = {"file": scan, "format": scan_format}
    summary["ref"] = {"file": ref, "format": ref_data.format}
    summary["outputs"] = {"ply": ply_out, "png": png_out, "html": html_out}
    if html_files is not None:
        summary["outputs"].update(report_json=html_files[1], points_csv=html_files[2])
    summary["part_frame"] = part_frame
    summary["timings_s"] = report.timings
    if as_json:
        echo_json(summary)
        return
    _print_human(report, scan, ref)
    if html_files is not None:
        click.echo(f"report: {', '.join(html_files)}")


def report_files(html: str, inputs: tuple[str, ...]) -> tuple[str, str, str]:
    """``--html FILE``: FILE, and the report's JSON and CSV beside it (FILE's stem
    ``.inspection.json`` / ``.inspection.csv``); none of them may be an input file."""
    p = Path(html)
    files = (html, str(p.with_suffix(".inspection.json")), str(p.with_suffix(".inspection.csv")))
    given = {Path(i).resolve() for i in inputs}
    for f in files:
        if Path(f).resolve() in given:
            raise usage_error(f"--html {html}: would overwrite the input {f}")
    return files


def write_html(
    files: tuple[str, str, str],
    report: cmp.ChamferReport,
    reference: Mesh,
    scan: str,
    ref: str,
    source: str | None,
) -> None:
    """Write the comparison's HTML report, its JSON and its per-point CSV."""
    from datetime import UTC, datetime

    from aracmm.compare.inspection_report import chamfer_report_dict
    from aracmm.io import report_html

    data = chamfer_report_dict(
        report,
        reference,
        scan_file=scan,
        ref_file=ref,
        created=datetime.now(UTC).isoformat(timespec="seconds"),
        alignment_source=source,
    )
    report_html.write_report(files[0], data, reference.vertices, reference.faces)
    report_html.write_report_json(files[1], data)
    report_html.write_points_csv(files[2], data)


def _print_human(r: cmp.ChamferReport, scan: str, ref: str) -> None:
    faces = f", {r.n_scan_faces} faces" if r.n_scan_faces else ""
    click.echo(f"scan: {scan} ({r.n_scan_points} points{faces})")
    click.echo(f"reference: {ref} ({r.n_ref_faces} faces, {r.ref_area_mm2:.1f} mm²)")
    crop = (
        f"crop auto (approach {' '.join(f'{v:g}' for v in np.round(r.approach, 6))}, "
        f"footprint {r.footprint_area_mm2:.1f} mm²)"
        if r.crop == "auto"
        else "crop none"
    )
    click.echo(
        f"mode {r.mode}, {crop}: {r.n_ref_samples} reference samples "
        f"({r.n_ref_samples / r.density_per_mm2:.1f} mm² at {r.density_per_mm2:g}/mm², "
        f"seed {r.seed}), reference -> {r.ref_to_scan_target}"
    )
    if r.alignment is not None:
        a = r.alignment
        xyz, rpy = tf.pose_to_xyz_rpy(a.transform[None])
        click.echo(
            f"ICP ({a.start}, {a.iterations} iterations, "
            f"{'converged' if a.converged else 'NOT converged'}): residual RMS {a.rms:.4f} mm, "
            f"X {xyz[0, 0]:.4f} Y {xyz[0, 1]:.4f} Z {xyz[0, 2]:.4f} mm, "
            f"RX {np.degrees(rpy[0, 0]):.4f} RY {np.degrees(rpy[0, 1]):.4f} "
            f"RZ {np.degrees(rpy[0, 2]):.4f} deg"
        )
        if a.score is not None:
            ru = (
                f"runner-up {a.runner_up_score:.4f} mm, {a.runner_up_distance_mm:.1f} mm away"
                if a.runner_up_score is not None and a.runner_up_distance_mm is not None
                else "no other pose found"
            )
            click.echo(
                f"  search: {a.n_starts} starts, best {a.start_detail}: cropped residual "
                f"{a.score:.4f} mm; {ru}"
            )
    keys = list(r.scan_to_ref.percentiles)
    click.echo(f"{'(mm)':<20}{'mean':>9}{'rms':>9}{'max':>9}" + "".join(f"{k:>9}" for k in keys))
    for name, s in (("scan -> reference", r.scan_to_ref), ("reference -> scan", r.ref_to_scan)):
        click.echo(
            f"{name:<20}{s.mean:>9.4f}{s.rms:>9.4f}{s.max:>9.4f}"
            + "".join(f"{s.percentiles[k]:>9.4f}" for k in keys)
        )
    click.echo(f"Chamfer distance (eq. 12, sum of the means): {r.chamfer:.4f} mm")
    click.echo(f"Hausdorff distance: {r.hausdorff:.4f} mm")
    if r.scan_signed is not None:
        dev = r.scan_signed
        click.echo(
            f"signed deviation (+ outside): mean {dev.mean():+.4f}, min {dev.min():+.4f}, "
            f"max {dev.max():+.4f} mm"
        )


def write_png(path: str, report: cmp.ChamferReport, reference: Mesh) -> None:
    """The deviation map seen along the approach direction and the cross-sections of the first
    and last grid column against the reference's section (like the paper's Fig. 8)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    plot = cmp.deviation_plot(report, reference)
    q, s, lim = plot.q, plot.signed, plot.limit
    l1, l2 = plot.labels
    fig = Figure(figsize=(13, 5.5), constrained_layout=True)
    FigureCanvasAgg(fig)
    grid = fig.add_gridspec(2, 2, width_ratios=[1.15, 1.0])
    ax = fig.add_subplot(grid[:, 0])
    sc = ax.scatter(q[:, 0], q[:, 1], c=s, cmap="coolwarm", vmin=-lim, vmax=lim, s=12)
    ax.set_aspect("equal")
    ax.set_xlabel(l1)
    ax.set_ylabel(l2)
    ax.set_title(
        f"signed deviation, CD {report.chamfer:.3f} mm ({report.mode}), RMS {report.rms:.3f} mm"
    )
    fig.colorbar(sc, ax=ax, label="deviation (mm), + outside the material")
    for row, col in enumerate(plot.columns):
        axs = fig.add_subplot(grid[row, 1])
        for seg in col.segments:
            axs.plot(seg[:, 0], seg[:, 1], color="0.3", lw=1.0)
        axs.plot(col.along, col.height, "o-", color="tab:red", ms=3, lw=0.8, label="scan")
        axs.plot([], [], color="0.3", label="reference section")
        axs.set_xlabel(l1)
        axs.set_ylabel("height (mm)")
        axs.set_title(f"{col.name} column ({l2[0]} = {col.level:.2f} mm)")
        axs.legend(loc="best", fontsize="small")
    buf = BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    io.write_bytes(path, buf.getvalue())
