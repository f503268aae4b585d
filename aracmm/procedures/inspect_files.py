"""The inspection's files: the part's CAD mesh, the plan, the part frame in; the report's JSON,
CSV and HTML out (each written atomically, the JSON and CSV again after every point, so an
interrupted run leaves what it measured). Lengths in mm."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from aracmm.errors import AracmmError

F64 = NDArray[np.float64]


class InspectFileError(AracmmError):
    """An input of the inspection that cannot be used, or an output that would be lost."""


def load_part(path: str | Path) -> Any:
    """The part's CAD mesh (STL or PLY, part frame, mm) as :class:`aracmm.shapes.Mesh`."""
    from aracmm import io
    from aracmm.shapes import Mesh

    data = io.read_mesh(path)
    if len(data.faces) == 0:
        raise InspectFileError(f"{path}: the mesh has no triangles")
    return Mesh(data.vertices, data.faces)


def surface_query(mesh: Any) -> Any:
    """The mesh's closest points and face normals, for :func:`aracmm.inspection.plan.parse_plan`."""
    from aracmm.compare import MeshIndex

    index = MeshIndex(mesh)

    def query(pts: F64) -> tuple[F64, F64]:
        c = index.closest(pts)
        return c.point, mesh.face_normals[c.face]

    return query


def load_plan(path: str | Path, mesh: Any) -> Any:
    """The plan file, every point checked to lie on ``mesh``."""
    from aracmm.inspection.plan import parse_plan

    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise InspectFileError(f"{p}: no such plan file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise InspectFileError(f"{p}: cannot read: {exc}") from None
    return parse_plan(text, str(p), surface_query(mesh))


def load_alignment(path: str | Path) -> tuple[F64, dict[str, Any]]:
    """``part_T_base`` and the report's alignment block from a part-frame file."""
    from aracmm.procedures.align import load_part_frame

    m = load_part_frame(path)
    data = json.loads(Path(path).read_text(encoding="utf-8"))
    res = data.get("residuals_mm") or []
    values = [float(r["residual"]) for r in res if isinstance(r, dict) and "residual" in r]
    block = {
        "method": str(data.get("method", "given")),
        "source": str(path),
        "residuals_mm": values,
        "rms_mm": float(data["rms_mm"]) if "rms_mm" in data else None,
        "max_abs_mm": float(data["max_abs_mm"]) if "max_abs_mm" in data else None,
    }
    return m, block


def arm_block(model: Any, port: str, config_path: str | None) -> dict[str, Any]:
    """The report's arm block: the port (and the simulator's world), the tip, the model's
    calibration state."""
    from urllib.parse import parse_qs, urlsplit

    world = None
    if port.startswith("sim://"):
        world = parse_qs(urlsplit(port).query).get("world", ["table"])[0]
    cal = model.calibration
    if cal is None:
        state = "nominal kinematics (not calibrated)"
    else:
        state = f"calibrated {cal.date or '(undated)'}"
        if cal.heldout_rms_mm is not None:
            state += f", held-out RMS {cal.heldout_rms_mm:.3f} mm"
    state += f"; model {config_path or 'the default'}"
    return {
        "port": port,
        "world": world,
        "tip_diameter_mm": model.probe.tip_diameter_mm,
        "effective_tip_diameter_mm": model.probe.effective_tip_diameter_mm,
        "calibration": state,
        "elapsed_s": 0.0,
    }


def outputs(prefix: str | Path) -> dict[str, Path]:
    """The report files: ``PREFIX.json``, ``PREFIX.csv`` and ``PREFIX.html``."""
    p = Path(prefix)
    if p.suffix in (".json", ".csv", ".html"):
        p = p.with_suffix("")
    return {k: p.with_name(p.name + "." + k) for k in ("json", "csv", "html")}


def check_outputs(prefix: str | Path, overwrite: bool) -> dict[str, Path]:
    """Before any motion: the report files may be written (their folder exists, and they do
    not exist unless ``overwrite``)."""
    out = outputs(prefix)
    for path in out.values():
        if not path.parent.is_dir():
            raise InspectFileError(f"{path.parent}: no such folder for the report")
        if path.exists() and not overwrite:
            raise InspectFileError(f"{path} exists: give --force to overwrite it")
    return out


def write_json(path: Path, report: dict[str, Any]) -> None:
    """The report's JSON (:func:`aracmm.io.report_html.write_report_json`)."""
    from aracmm.io.report_html import write_report_json

    write_report_json(path, _jsonable(report))


def write_csv(path: Path, report: dict[str, Any]) -> None:
    """One row per point (:func:`aracmm.io.report_html.write_points_csv`)."""
    from aracmm.io.report_html import write_points_csv

    write_points_csv(path, _jsonable(report))


def write_html(path: Path, report: dict[str, Any], mesh: Any) -> None:
    """The self-contained HTML report (:mod:`aracmm.io.report_html`)."""
    from aracmm.io.report_html import write_report

    write_report(path, _jsonable(report), mesh.vertices, mesh.faces)


def _jsonable(v: Any) -> Any:
    if isinstance(v, dict):
        return {str(k): _jsonable(x) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [_jsonable(x) for x in v]
    if isinstance(v, np.ndarray):
        return _jsonable(v.tolist())
    if isinstance(v, np.floating | float):
        f = float(v)
        return f if np.isfinite(f) else None
    if isinstance(v, np.integer):
        return int(v)
    return v
