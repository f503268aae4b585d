"""The report dict of a comparison, for :mod:`aracmm.io.report_html` (``aracmm chamfer
--html``): the scan's points with their signed deviations from the reference, the statistics of
the comparison as feature rows (no tolerance, no verdict), and the alignment.

Pure: arrays and a :class:`~aracmm.compare.ChamferReport` in, a plain JSON-able dict out. All
lengths in mm, in the reference's (the part's) frame.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from aracmm.compare.index import MeshIndex
from aracmm.compare.report import ChamferReport
from aracmm.shapes import Mesh, face_normals

#: Below this |signed deviation| (mm) the point's normal is its closest face's normal.
ON_SURFACE_MM = 1e-9


def deviation_normals(mesh: Mesh, points: np.ndarray, signed: np.ndarray) -> tuple[Any, Any]:
    """For scan points ``(N, 3)`` (reference frame, mm) and their signed deviations ``(N,)``
    (+ outside the material): the closest points on ``mesh`` ``(N, 3)`` (the nominal places)
    and unit outward normals ``(N, 3)`` such that ``point = nominal + signed * normal``
    (``(point - nominal) / signed``; the closest face's normal for a point on the surface)."""
    closest = MeshIndex(mesh).closest(points)
    nominal = closest.point
    diff = points - nominal
    on = np.abs(signed) < ON_SURFACE_MM
    normal = np.empty_like(diff)
    with np.errstate(divide="ignore", invalid="ignore"):
        normal[~on] = diff[~on] / signed[~on, None]
    if on.any():
        normal[on] = face_normals(mesh.vertices[mesh.faces[closest.face[on]]])
    return nominal, normal


def chamfer_report_dict(
    report: ChamferReport,
    reference: Mesh,
    *,
    scan_file: str,
    ref_file: str,
    created: str,
    alignment_source: str | None = None,
) -> dict[str, Any]:
    """The report dict (``kind="chamfer"``, see ``docs/inspection.md``, "The report") of a
    comparison made with signed deviations (``report.scan_signed`` set): one point per scan
    point (measured = the scan point in the reference frame, nominal = its closest point on the
    reference, deviation = the signed distance along the outward normal, status ``ok``: a
    comparison has no tolerance), the statistics as feature rows (quantity names, measured
    values, no tolerance, pass None), the ICP alignment (or the given transform,
    ``alignment_source`` naming where it came from), and a summary."""
    if report.scan_signed is None:
        raise ValueError("the comparison was made without signed deviations (signed=True)")
    p = np.asarray(report.scan_points, dtype=np.float64)
    s = np.asarray(report.scan_signed, dtype=np.float64)
    nominal, normal = deviation_normals(reference, p, s)
    pl, nl, ml, sl = nominal.tolist(), normal.tolist(), p.tolist(), s.tolist()
    points = [
        {
            "id": f"s{i}",
            "feature": None,
            "nominal": pl[i],
            "normal": nl[i],
            "measured": ml[i],
            "deviation_mm": sl[i],
            "tolerance_mm": None,
            "status": "ok",
            "note": "",
        }
        for i in range(len(p))
    ]
    n = len(p)
    s2r, r2s = report.scan_to_ref, report.ref_to_scan

    def row(quantity: str, value: float, count: int, note: str = "") -> dict[str, Any]:
        return {
            "name": "scan vs reference", "type": "distance", "quantity": quantity,
            "nominal": None, "measured": float(value), "deviation": None, "tolerance": None,
            "unit": "mm", "pass": None, "points": count, "note": note,
        }  # fmt: skip

    features = [
        row("chamfer distance", report.chamfer, n, "sum of the one-sided means (eq. 12)"),
        row("mean scan -> reference", s2r.mean, n),
        row("mean reference -> scan", r2s.mean, r2s.count, report.ref_to_scan_target),
        row("rms scan -> reference", s2r.rms, n),
        row("hausdorff", report.hausdorff, n + r2s.count, "larger one-sided maximum"),
        *(row(f"scan -> reference {k}", v, n) for k, v in s2r.percentiles.items()),
        row("signed mean", float(s.mean()), n, "+ outside the material"),
        row("signed min", float(s.min()), n),
        row("signed max", float(s.max()), n),
    ]
    alignment: dict[str, Any] | None = None
    if report.alignment is not None:
        a = report.alignment
        alignment = {
            "method": "icp",
            "source": a.start_detail or a.start,
            "residuals_mm": [],
            "rms_mm": float(a.rms),
            "max_abs_mm": float(s2r.max),
        }
    elif alignment_source is not None:
        alignment = {
            "method": "given transform",
            "source": alignment_source,
            "residuals_mm": [],
            "rms_mm": float(s2r.rms),
            "max_abs_mm": float(s2r.max),
        }
    return {
        "kind": "chamfer",
        "title": f"Comparison of {scan_file} with {ref_file}",
        "created": created,
        "part": {"mesh": ref_file, "name": ref_file},
        "units": "mm",
        "points": points,
        "features": features,
        "alignment": alignment,
        "arm": None,
        "summary": {
            "scan": scan_file,
            "reference": ref_file,
            "mode": report.mode,
            "crop": report.crop,
            "scan points": n,
            "reference samples": report.n_ref_samples,
            "chamfer distance (mm)": float(report.chamfer),
            "hausdorff (mm)": float(report.hausdorff),
        },
    }
