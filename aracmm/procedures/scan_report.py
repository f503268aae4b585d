"""The HTML report of a scan (``aracmm scan --html FILE``): the scan's own surface in 3D with
its points, the arm and its calibration state, the counts (docs/inspection.md, "The report").

A scan has no reference, so its points carry no deviation (they are drawn in one colour; the
missing and failed ones grey at the grid's start above them) and there is no feature table. The
report is built from the files the scan wrote (its STL and CSV: what a user gets), so a resumed
or outputs-only scan reports the same. Coordinates in the arm's base frame, mm.
"""

from __future__ import annotations

import csv
import io as _io
import math
import urllib.parse
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np

from aracmm import io
from aracmm.config import ArmModel
from aracmm.procedures.scan import ScanError, ScanJob, ScanResult


def html_files(html: str) -> tuple[Path, Path, Path]:
    """``--html FILE``: FILE and, beside it, FILE's stem ``.inspection.json`` and
    ``.inspection.csv``."""
    p = Path(html)
    return p, p.with_suffix(".inspection.json"), p.with_suffix(".inspection.csv")


def check_html_target(html: str, stl: str, *, overwrite: bool) -> None:
    """Before the scan: the report's folder exists, no report file is one of the scan's
    outputs, and none exists unless the scan may overwrite (:class:`ScanError` otherwise)."""
    from aracmm.procedures.scan_files import output_paths

    ours = {p.resolve() for p in output_paths(stl).values()}
    for f in html_files(html):
        if not f.resolve().parent.is_dir():
            raise ScanError(f"--html {html}: cannot write {f}: its directory does not exist")
        if f.resolve() in ours:
            raise ScanError(f"--html {html}: {f} is one of the scan's own outputs")
        if f.exists() and not overwrite:
            raise ScanError(f"--html {html}: {f} exists (--force overwrites it)")


def _world(port: str) -> str | None:
    if not port.lower().startswith("sim:"):
        return None
    values = urllib.parse.parse_qs(urllib.parse.urlsplit(port).query).get("world")
    return values[0] if values else None


def _calibration(model: ArmModel) -> str:
    c = model.calibration
    if c is None:
        return f"nominal kinematics ({model.source})"
    held = f", held-out RMS {c.heldout_rms_mm:.3f} mm" if c.heldout_rms_mm is not None else ""
    return f"calibrated {c.date or '(undated)'}{held} ({model.source})"


def _cell(row: dict[str, str], keys: tuple[str, str, str]) -> list[float] | None:
    vals = [row.get(k, "") for k in keys]
    if any(v == "" for v in vals):
        return None
    out = [float(v) for v in vals]
    return out if all(math.isfinite(v) for v in out) else None


def scan_report_dict(
    model: ArmModel, job: ScanJob, result: ScanResult, created: str
) -> tuple[dict[str, Any], Any, Any]:
    """The report dict (``kind="scan"``) of a finished scan and its mesh (vertices ``(V, 3)``
    mm, faces ``(F, 3)``), read back from the STL and CSV it wrote. Points: the compensated
    surface points (measured = nominal, no deviation, normal = the scan's local normal); a
    missing or failed point sits at its grid start with the normal against the approach."""
    grid = job.settings.grid
    starts = grid.starts()
    up = [float(-v) for v in grid.approach_unit]
    table = io.read_bytes(result.files["csv"]).decode("utf-8")
    points = []
    for row in csv.DictReader(_io.StringIO(table)):
        i, k, status = int(row["row"]), int(row["col"]), row["status"]
        surface = _cell(row, ("x", "y", "z"))
        normal = _cell(row, ("nx", "ny", "nz"))
        if status not in ("ok", "missing", "failed"):
            status = "missing"  # pending: not measured yet
        if surface is None and status == "ok":
            status = "failed"
        points.append(
            {
                "id": f"r{i}c{k}",
                "feature": None,
                "nominal": surface if surface is not None else starts[i, k].tolist(),
                "normal": normal if normal is not None and surface is not None else up,
                "measured": surface,
                "deviation_mm": None,
                "tolerance_mm": None,
                "status": status,
                "note": "" if status == "ok" else row["status"],
            }
        )
    if "stl" in result.files:
        mesh = io.read_mesh(result.files["stl"], merge=False)
        vertices, faces = mesh.vertices, mesh.faces
    else:  # fewer than 2 x 2 neighbouring points: no triangle
        vertices, faces = np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64)
    report = result.report
    arm_s = result.arm_time_s if math.isfinite(result.arm_time_s) else report["wall_time_s"]
    probe = model.probe
    effective = (
        model.calibration.probe_diameter_mm
        if model.calibration is not None and model.calibration.probe_diameter_mm is not None
        else probe.effective_tip_diameter_mm
    )
    stl = str(result.files.get("stl", job.stl))
    data = {
        "kind": "scan",
        "title": f"Scan {Path(stl).name}",
        "created": created,
        "part": {"mesh": stl, "name": Path(stl).stem},
        "units": "mm",
        "points": points,
        "features": [],
        "alignment": None,
        "arm": {
            "port": str(report["port"]),
            "world": _world(str(report["port"])),
            "tip_diameter_mm": float(probe.tip_diameter_mm),
            "effective_tip_diameter_mm": None if effective is None else float(effective),
            "calibration": _calibration(model),
            "elapsed_s": float(arm_s),
        },
        "summary": {
            "grid": f"{grid.rows} x {grid.cols}, pitch {grid.pitch_row:g} x {grid.pitch_col:g} mm",
            **{f"points {k}": int(v) for k, v in result.counts.items()},
            "triangles": int(result.triangles),
            "frame": "the arm's base frame",
        },
    }
    return data, vertices, faces


def write_scan_report(html: str, model: ArmModel, job: ScanJob, result: ScanResult) -> list[str]:
    """Write the scan's HTML report and its JSON and CSV (:func:`html_files`); their paths."""
    from aracmm.io import report_html

    data, vertices, faces = scan_report_dict(
        model, job, result, datetime.now(UTC).isoformat(timespec="seconds")
    )
    page, js, table = html_files(html)
    report_html.write_report(page, data, vertices, faces)
    report_html.write_report_json(js, data)
    report_html.write_points_csv(table, data)
    return [str(page), str(js), str(table)]
