"""The inspection report: one self-contained HTML page that opens offline, plus JSON and CSV.

:func:`render_report` turns a report dict (the plain JSON-able dict that ``aracmm inspect``,
``aracmm chamfer --html`` and ``aracmm scan --html`` build; its keys are checked by
:func:`validate_report`) and the part's mesh into the HTML text; :func:`write_report`,
:func:`write_report_json` and :func:`write_points_csv` write the three files atomically
through :mod:`aracmm.io.files`.

The page holds: the title and the summary (the report's own key/values and exact statistics of
every point), a 3D view (plotly, its JavaScript embedded in the page: no CDN, no fonts, no
network request) of the part's mesh in light grey with the points as markers coloured by signed
deviation on a diverging scale symmetric about 0, out-of-tolerance points drawn larger,
unmeasured ones grey at their nominal place; the feature table (nominal / measured / deviation
/ tolerance / pass), the alignment and its residuals, the arm and its calibration state, and
the per-point table. Every string from the report is escaped (:func:`html.escape`).

Big inputs are capped so the file stays a few MB (plotly.js itself is about 4.7 MB): a mesh of
more than :data:`MAX_FACES` faces is decimated by vertex clustering, at most
:data:`MAX_MARKERS` points are drawn (a seeded subsample that keeps every out-of-tolerance,
missing and failed point first) and the per-point table lists at most :data:`MAX_TABLE_ROWS`
rows (the CSV has them all); the page says so each time. The statistics are always of every
point.

All coordinates are in the part's frame, in mm; deviations are signed along the point's unit
outward normal (+ = material outside the nominal surface).
"""

from __future__ import annotations

import csv
import html
import io as _io
import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from aracmm.errors import AracmmError
from aracmm.io.files import Source, write_bytes

F64 = NDArray[np.float64]
I64 = NDArray[np.int64]

#: The most mesh faces drawn in the 3D view; a bigger mesh is decimated (vertex clustering).
MAX_FACES = 50_000
#: The most point markers drawn in the 3D view (a seeded subsample beyond).
MAX_MARKERS = 20_000
#: The most rows of the per-point table in the page (the CSV and JSON hold every point).
MAX_TABLE_ROWS = 2_000
#: Up to this many points the JSON is indented (readable); beyond, compact.
JSON_INDENT_POINTS = 2_000
#: Above this many points the per-point table starts folded.
OPEN_TABLE_ROWS = 50

KINDS = ("inspection", "chamfer", "scan")
STATUSES = ("ok", "out", "missing", "failed", "skipped")
FEATURE_TYPES = ("plane", "circle", "cylinder", "step", "distance", "angle", "sphere")
UNITS = ("mm", "deg")
#: Statuses drawn at the nominal place in grey (nothing measured).
UNMEASURED = ("missing", "failed", "skipped")
#: The CSV's header row.
CSV_COLUMNS = (
    "id", "feature",
    "nominal_x_mm", "nominal_y_mm", "nominal_z_mm",
    "normal_x", "normal_y", "normal_z",
    "measured_x_mm", "measured_y_mm", "measured_z_mm",
    "deviation_mm", "tol_lo_mm", "tol_hi_mm", "status", "note",
)  # fmt: skip


class ReportError(AracmmError, ValueError):
    """A report dict that cannot be rendered: one line naming the key and the problem."""


# --------------------------------------------------------------------------------- validation


def _fail(where: str, problem: str) -> ReportError:
    return ReportError(f"report {where}: {problem}")


def _is_num(v: Any) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)


def _num(d: Mapping[str, Any], key: str, where: str, *, optional: bool = False) -> None:
    if key not in d:
        raise _fail(where, f"missing key {key!r}")
    v = d[key]
    if v is None and optional:
        return
    if not _is_num(v):
        raise _fail(f"{where}.{key}", f"need a finite number, got {v!r:.60}")


def _str(d: Mapping[str, Any], key: str, where: str, *, optional: bool = False) -> None:
    if key not in d:
        raise _fail(where, f"missing key {key!r}")
    v = d[key]
    if v is None and optional:
        return
    if not isinstance(v, str):
        raise _fail(f"{where}.{key}", f"need a string, got {v!r:.60}")


def _vec(d: Mapping[str, Any], key: str, where: str, n: int, *, optional: bool = False) -> None:
    if key not in d:
        raise _fail(where, f"missing key {key!r}")
    v = d[key]
    if v is None and optional:
        return
    if not isinstance(v, list | tuple) or len(v) != n or not all(_is_num(x) for x in v):
        raise _fail(f"{where}.{key}", f"need {n} finite numbers, got {v!r:.60}")


def _choice(d: Mapping[str, Any], key: str, where: str, choices: Sequence[str]) -> None:
    if d.get(key) not in choices:
        raise _fail(f"{where}.{key}", f"need one of {', '.join(choices)}, got {d.get(key)!r:.60}")


def _tolerance(d: Mapping[str, Any], key: str, where: str) -> None:
    _vec(d, key, where, 2, optional=True)
    tol = d[key]
    if tol is not None and tol[0] > tol[1]:
        raise _fail(f"{where}.{key}", f"lower limit {tol[0]} above upper limit {tol[1]}")


def _mapping(v: Any, where: str) -> Mapping[str, Any]:
    if not isinstance(v, Mapping):
        raise _fail(where, f"need a mapping, got {type(v).__name__}")
    return v


def validate_report(report: Any) -> None:
    """Check that ``report`` has every key of the report format with the right types (see
    ``docs/inspection.md``, "The report"); raise :class:`ReportError` naming the first bad
    key (``report points[3].nominal: need 3 finite numbers, got ...``)."""
    r = _mapping(report, "(the whole report)")
    _choice(r, "kind", "", KINDS)
    for key in ("title", "created", "units"):
        _str(r, key, "")
    if r["units"] != "mm":
        raise _fail("units", f"only 'mm' is supported, got {r['units']!r:.60}")
    part = _mapping(r.get("part"), "part")
    _str(part, "mesh", "part")
    _str(part, "name", "part")
    points = r.get("points")
    if not isinstance(points, list | tuple):
        raise _fail("points", "need a list of points")
    for i, p in enumerate(points):
        w = f"points[{i}]"
        p = _mapping(p, w)
        _str(p, "id", w)
        _str(p, "feature", w, optional=True)
        _vec(p, "nominal", w, 3)
        _vec(p, "normal", w, 3)
        _vec(p, "measured", w, 3, optional=True)
        _num(p, "deviation_mm", w, optional=True)
        _tolerance(p, "tolerance_mm", w)
        _choice(p, "status", w, STATUSES)
        _str(p, "note", w)
    features = r.get("features")
    if not isinstance(features, list | tuple):
        raise _fail("features", "need a list of feature rows")
    for i, f in enumerate(features):
        w = f"features[{i}]"
        f = _mapping(f, w)
        _str(f, "name", w)
        _choice(f, "type", w, FEATURE_TYPES)
        _str(f, "quantity", w)
        for key in ("nominal", "measured", "deviation"):
            _num(f, key, w, optional=True)
        _tolerance(f, "tolerance", w)
        _choice(f, "unit", w, UNITS)
        if "pass" not in f or not (f["pass"] is None or isinstance(f["pass"], bool)):
            raise _fail(f"{w}.pass", f"need true, false or null, got {f.get('pass')!r:.60}")
        if not isinstance(f.get("points"), int) or isinstance(f["points"], bool):
            raise _fail(f"{w}.points", f"need an integer count, got {f.get('points')!r:.60}")
        _str(f, "note", w)
    if "alignment" not in r:
        raise _fail("", "missing key 'alignment' (null when there is none)")
    if r["alignment"] is not None:
        a = _mapping(r["alignment"], "alignment")
        _str(a, "method", "alignment")
        _str(a, "source", "alignment")
        res = a.get("residuals_mm")
        if not isinstance(res, list | tuple) or not all(_is_num(x) for x in res):
            raise _fail("alignment.residuals_mm", "need a list of finite numbers")
        _num(a, "rms_mm", "alignment")
        _num(a, "max_abs_mm", "alignment")
    if "arm" not in r:
        raise _fail("", "missing key 'arm' (null when there is none)")
    if r["arm"] is not None:
        a = _mapping(r["arm"], "arm")
        _str(a, "port", "arm")
        _str(a, "world", "arm", optional=True)
        _num(a, "tip_diameter_mm", "arm")
        _num(a, "effective_tip_diameter_mm", "arm", optional=True)
        _str(a, "calibration", "arm", optional=True)
        _num(a, "elapsed_s", "arm")
    summary = _mapping(r.get("summary"), "summary")
    for k, v in summary.items():
        if not isinstance(k, str) or not (isinstance(v, str) or _is_num(v)):
            raise _fail(f"summary.{k}", f"need a string or a finite number, got {v!r:.60}")


# ------------------------------------------------------------------------------ the point data


@dataclass(frozen=True)
class PointArrays:
    """The report's points as columns (part frame, mm): unmeasured coordinates and missing
    deviations or tolerances are NaN."""

    ids: list[str]
    status: NDArray[np.str_]
    nominal: F64
    measured: F64
    deviation: F64
    tol_lo: F64
    tol_hi: F64

    @property
    def shown(self) -> F64:
        """Where each point is drawn: the measured place, or the nominal one when unmeasured."""
        ok = np.asarray(np.isfinite(self.measured).all(axis=1), dtype=bool)
        out: F64 = np.where(ok[:, None], self.measured, self.nominal)
        return out


def point_arrays(report: Mapping[str, Any]) -> PointArrays:
    """The points of a (validated) report as :class:`PointArrays`."""
    pts = report["points"]
    n = len(pts)
    nan3 = (math.nan, math.nan, math.nan)
    nominal = np.array([p["nominal"] for p in pts], dtype=np.float64).reshape(n, 3)
    measured = np.array(
        [nan3 if p["measured"] is None else p["measured"] for p in pts], dtype=np.float64
    ).reshape(n, 3)
    dev = np.array(
        [math.nan if p["deviation_mm"] is None else p["deviation_mm"] for p in pts],
        dtype=np.float64,
    )
    tol = np.array(
        [(math.nan, math.nan) if p["tolerance_mm"] is None else p["tolerance_mm"] for p in pts],
        dtype=np.float64,
    ).reshape(n, 2)
    return PointArrays(
        ids=[p["id"] for p in pts],
        status=np.array([p["status"] for p in pts], dtype=np.str_).reshape(n),
        nominal=nominal,
        measured=measured,
        deviation=dev,
        tol_lo=tol[:, 0],
        tol_hi=tol[:, 1],
    )


def point_statistics(report: Mapping[str, Any]) -> dict[str, float | int]:
    """Exact statistics of every point of a (validated) report: the count, the count of each
    status, and of the deviations given (mm) their count, mean, RMS, standard deviation,
    minimum, maximum and largest magnitude (absent when no point has a deviation)."""
    pa = point_arrays(report)
    out: dict[str, float | int] = {"points": len(pa.ids)}
    for s in STATUSES:
        out[f"points_{s}"] = int(np.count_nonzero(pa.status == s))
    d = pa.deviation[np.isfinite(pa.deviation)]
    out["deviations"] = len(d)
    if len(d):
        out.update(
            deviation_mean_mm=float(d.mean()),
            deviation_rms_mm=float(np.sqrt(np.mean(d * d))),
            deviation_std_mm=float(d.std()),
            deviation_min_mm=float(d.min()),
            deviation_max_mm=float(d.max()),
            deviation_max_abs_mm=float(np.abs(d).max()),
        )
    return out


def select_markers(status: ArrayLike, limit: int = MAX_MARKERS, seed: int = 0) -> I64:
    """The indices (ascending) of at most ``limit`` points to draw: all of them when they fit,
    else every point whose status is not ``ok`` first (a seeded sample of them if they alone
    are too many) and a seeded sample of the ``ok`` ones for the rest. Same input and seed,
    same selection."""
    st = np.asarray(status).reshape(-1)
    n = len(st)
    if n <= limit:
        return np.arange(n, dtype=np.int64)
    rng = np.random.default_rng(seed)
    first = np.flatnonzero(st != "ok")
    rest = np.flatnonzero(st == "ok")
    if len(first) >= limit:
        return np.sort(rng.choice(first, size=limit, replace=False)).astype(np.int64)
    pick = rng.choice(rest, size=limit - len(first), replace=False)
    return np.sort(np.concatenate([first, pick])).astype(np.int64)


# ------------------------------------------------------------------------------------ the mesh


def _cluster(v: F64, f: I64, cell: float) -> tuple[F64, I64]:
    """Vertex clustering: the vertices in one cubic cell of side ``cell`` (mm) merge into their
    mean; faces that collapse are dropped, duplicates kept once."""
    key = np.floor((v - v.min(axis=0)) / cell).astype(np.int64)
    _, inv = np.unique(key, axis=0, return_inverse=True)
    inv = np.asarray(inv, dtype=np.int64).reshape(-1)
    m = int(inv.max()) + 1
    counts = np.bincount(inv, minlength=m).astype(np.float64)
    sums = np.stack([np.bincount(inv, weights=v[:, k], minlength=m) for k in range(3)], axis=1)
    nv: F64 = sums / counts[:, None]
    nf: I64 = inv[f]
    keep = (nf[:, 0] != nf[:, 1]) & (nf[:, 1] != nf[:, 2]) & (nf[:, 0] != nf[:, 2])
    nf = nf[keep]
    if len(nf):
        # one face per vertex set, keeping the first one's winding
        _, first = np.unique(np.sort(nf, axis=1), axis=0, return_index=True)
        nf = nf[np.sort(first)]
    return nv, nf


def decimate_mesh(
    vertices: ArrayLike, faces: ArrayLike, max_faces: int = MAX_FACES
) -> tuple[F64, I64, float | None]:
    """The mesh with at most ``max_faces`` faces: unchanged when it fits, else decimated by
    vertex clustering on a cubic grid whose cell (mm) grows until it fits. Returns the
    vertices ``(V', 3)`` mm, the faces ``(F', 3)`` and the cell size (None: unchanged)."""
    v = np.asarray(vertices, dtype=np.float64).reshape(-1, 3)
    f = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    if len(f) <= max_faces:
        return v, f, None
    used = np.unique(f)
    remap = np.full(len(v), -1, dtype=np.int64)
    remap[used] = np.arange(len(used))
    v, f = v[used], remap[f]
    tri = v[f]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    extent = float(np.ptp(v, axis=0).max()) or 1.0
    # a grid of max_faces / 2 cells over the surface gives about max_faces triangles
    cell = max(math.sqrt(2.0 * float(area.sum()) / max_faces), extent * 1e-6)
    while True:
        nv, nf = _cluster(v, f, cell)
        if len(nf) <= max_faces:
            return nv, nf, cell
        cell *= 1.25


# ------------------------------------------------------------------------------------ the page


def _e(v: Any) -> str:
    return html.escape(str(v), quote=True)


def _fmt(v: Any, digits: int = 4) -> str:
    if v is None:
        return "—"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        return "—" if math.isnan(v) else f"{v:.{digits}f}"
    return _e(v)


def _signed(v: float | None, digits: int = 4) -> str:
    return "—" if v is None or math.isnan(v) else f"{v:+.{digits}f}"


def _tol(t: Sequence[float] | None) -> str:
    return "—" if t is None else f"{t[0]:+.4f} / {t[1]:+.4f}"


def _xyz(v: Sequence[float] | None) -> str:
    return "—" if v is None else " ".join(f"{x:.4f}" for x in v)


def _kv_table(rows: Sequence[tuple[str, str]], cls: str) -> str:
    body = "".join(f"<tr><th>{k}</th><td>{v}</td></tr>" for k, v in rows)
    return f'<table class="kv {cls}">{body}</table>'


CSS = """
body{font-family:sans-serif;margin:1.2em 2em;color:#222;background:#fff}
h1{font-size:1.5em;margin-bottom:.2em} h2{font-size:1.15em;margin-top:1.4em}
table{border-collapse:collapse;font-size:.9em;margin:.4em 0}
th,td{border:1px solid #ccc;padding:.2em .5em;text-align:left}
td.n{text-align:right;font-variant-numeric:tabular-nums}
table.kv th{background:#f4f4f4;font-weight:normal}
thead th{background:#eee}
td.pass{background:#c8f0c8;color:#064} td.fail{background:#f6c4c4;color:#900}
td.na{color:#888} tr.out td{background:#fde8e8}
#summary{display:flex;gap:2em;align-items:flex-start}
.meta,.note{color:#555;font-size:.9em}
#view{width:100%;height:620px;border:1px solid #ddd}
"""


def _compact(a: F64) -> NDArray[np.floating[Any]]:
    """float32 (half the bytes in the page; 0.12 µm steps at 1 m) when every finite value
    fits in it, else float64 as given."""
    finite = a[np.isfinite(a)]
    return a.astype(np.float32) if not len(finite) or np.abs(finite).max() < 1e37 else a


def build_figure(
    report: Mapping[str, Any], vertices: F64, faces: I64, seed: int = 0
) -> tuple[Any, list[str]]:
    """The plotly figure of the 3D view (the mesh, decimated past :data:`MAX_FACES`, and at
    most :data:`MAX_MARKERS` point markers, see :func:`select_markers`) and the notes saying
    what was drawn. ``report`` is validated already."""
    try:
        import plotly.graph_objects as go
    except ImportError:  # pragma: no cover - plotly is a dependency
        raise ReportError(
            "the HTML report needs plotly, which is not installed: pip install 'plotly>=5.20'"
        ) from None
    notes: list[str] = []
    traces: list[Any] = []
    if len(faces):
        n_faces = len(faces)
        v, f, cell = decimate_mesh(vertices, faces)
        if cell is not None:
            notes.append(
                f"mesh: {len(f)} of {n_faces} faces drawn (decimated by vertex clustering, "
                f"{cell:.3g} mm cells)"
            )
        else:
            notes.append(f"mesh: all {n_faces} faces drawn")
        v32 = v.astype(np.float32)
        traces.append(
            go.Mesh3d(
                x=v32[:, 0],
                y=v32[:, 1],
                z=v32[:, 2],
                i=f[:, 0].astype(np.int32),
                j=f[:, 1].astype(np.int32),
                k=f[:, 2].astype(np.int32),
                color="lightgrey",
                opacity=0.45,
                flatshading=True,
                name="part",
                hoverinfo="skip",
                showscale=False,
            )
        )
    pa = point_arrays(report)
    n = len(pa.ids)
    sel = select_markers(pa.status, MAX_MARKERS, seed)
    if n:
        if len(sel) < n:
            notes.append(
                f"points: {len(sel)} of {n} drawn (every non-ok point first, then a sample "
                f"with seed {seed}); the statistics are of all {n}"
            )
        else:
            notes.append(f"points: all {n} drawn")
    finite = pa.deviation[np.isfinite(pa.deviation)]
    lim = float(np.abs(finite).max()) if len(finite) else 1.0
    lim = max(lim, 1e-6)
    shown = _compact(pa.shown[sel])
    st = pa.status[sel]
    dev = _compact(pa.deviation[sel])
    # hover text: the id (escaped) only; the deviation comes from customdata and the status
    # is the trace's (the text is most of the markers' bytes)
    ids = np.array([_e(pa.ids[i]) for i in sel], dtype=object)
    placed = ~np.isin(st, UNMEASURED) & np.isfinite(pa.measured[sel]).all(axis=1)
    measured = placed & np.isfinite(dev)
    groups = (
        ("measured", measured & (st != "out"), 4, "circle", True, "ok"),
        ("out of tolerance", measured & (st == "out"), 8, "diamond", False, "out"),
    )
    for name, mask, size, symbol, bar, word in groups:
        if not mask.any():
            continue
        traces.append(
            go.Scatter3d(
                x=shown[mask, 0],
                y=shown[mask, 1],
                z=shown[mask, 2],
                mode="markers",
                name=name,
                text=ids[mask],
                customdata=dev[mask],
                hovertemplate=f"%{{text}}<br>deviation %{{customdata:+.4f}} mm<br>{word}"
                "<extra></extra>",
                marker=dict(
                    size=size,
                    symbol=symbol,
                    color=dev[mask],
                    colorscale="RdBu_r",
                    cmin=-lim,
                    cmax=lim,
                    showscale=bar,
                    colorbar=dict(title=dict(text="deviation (mm)")) if bar else None,
                    line=dict(color="black", width=2) if not bar else None,
                ),
            )
        )
    if not groups[0][1].any() and groups[1][1].any():
        traces[-1].marker.showscale = True
        traces[-1].marker.colorbar = dict(title=dict(text="deviation (mm)"))
    plain = placed & ~measured  # measured, without a deviation (a scan has no reference)
    if plain.any():
        traces.append(
            go.Scatter3d(
                x=shown[plain, 0],
                y=shown[plain, 1],
                z=shown[plain, 2],
                mode="markers",
                name="measured (no deviation)",
                text=ids[plain],
                hovertemplate="%{text}<br>no deviation<extra></extra>",
                marker=dict(size=3, symbol="circle", color="#335"),
            )
        )
    grey = ~placed
    if grey.any():
        words = np.array([f"{i}<br>{s}" for i, s in zip(ids[grey], st[grey], strict=True)])
        traces.append(
            go.Scatter3d(
                x=shown[grey, 0],
                y=shown[grey, 1],
                z=shown[grey, 2],
                mode="markers",
                name="not measured (at nominal)",
                text=words,
                hovertemplate="%{text}<extra></extra>",
                marker=dict(size=4, symbol="square", color="grey"),
            )
        )
    fig = go.Figure(traces)
    fig.update_layout(
        template="plotly_white",
        margin=dict(l=0, r=0, t=10, b=0),
        legend=dict(x=0.0, y=1.0),
        scene=dict(
            aspectmode="data",
            xaxis_title="X (mm)",
            yaxis_title="Y (mm)",
            zaxis_title="Z (mm)",
        ),
    )
    return fig, notes


def _figure_html(
    report: Mapping[str, Any], vertices: F64, faces: I64, seed: int
) -> tuple[str, list[str]]:
    import plotly.io as pio

    fig, notes = build_figure(report, vertices, faces, seed)
    div = pio.to_html(
        fig,
        include_plotlyjs=True,
        full_html=False,
        div_id="view-plot",
        default_width="100%",
        default_height="100%",
        config={
            "displaylogo": False,
            "responsive": True,
            "modeBarButtonsToRemove": ["sendDataToCloud"],
        },
    )
    return div, notes


def _features_html(features: Sequence[Mapping[str, Any]]) -> str:
    head = (
        "<tr><th>feature</th><th>type</th><th>quantity</th><th>nominal</th><th>measured</th>"
        "<th>deviation</th><th>tolerance (lo / hi)</th><th>unit</th><th>pass</th>"
        "<th>points</th><th>note</th></tr>"
    )
    rows = []
    for f in features:
        ok = f["pass"]
        cls, word = ("na", "—") if ok is None else (("pass", "pass") if ok else ("fail", "FAIL"))
        rows.append(
            f'<tr class="feature"><td>{_e(f["name"])}</td><td>{_e(f["type"])}</td>'
            f"<td>{_e(f['quantity'])}</td><td class=n>{_fmt(f['nominal'])}</td>"
            f"<td class=n>{_fmt(f['measured'])}</td><td class=n>{_signed(f['deviation'])}</td>"
            f"<td class=n>{_tol(f['tolerance'])}</td><td>{_e(f['unit'])}</td>"
            f'<td class="{cls}">{word}</td><td class=n>{f["points"]}</td>'
            f"<td>{_e(f['note'])}</td></tr>"
        )
    if not rows:
        return '<p class="note">no features</p>'
    return f'<table id="features"><thead>{head}</thead><tbody>{"".join(rows)}</tbody></table>'


def _points_html(report: Mapping[str, Any], seed: int) -> str:
    pts = report["points"]
    n = len(pts)
    if n == 0:
        return '<p class="note">no points</p>'
    status = np.array([p["status"] for p in pts], dtype=np.str_).reshape(n)
    rows_idx = select_markers(status, MAX_TABLE_ROWS, seed)
    head = (
        "<tr><th>id</th><th>feature</th><th>nominal (mm)</th><th>measured (mm)</th>"
        "<th>deviation (mm)</th><th>tolerance (mm)</th><th>status</th><th>note</th></tr>"
    )
    rows = []
    for i in rows_idx:
        p = pts[int(i)]
        cls = ' class="out"' if p["status"] != "ok" else ""
        rows.append(
            f"<tr{cls}><td>{_e(p['id'])}</td><td>{_fmt(p['feature'])}</td>"
            f"<td class=n>{_xyz(p['nominal'])}</td><td class=n>{_xyz(p['measured'])}</td>"
            f"<td class=n>{_signed(p['deviation_mm'])}</td>"
            f"<td class=n>{_tol(p['tolerance_mm'])}</td><td>{_e(p['status'])}</td>"
            f"<td>{_e(p['note'])}</td></tr>"
        )
    cut = (
        f" ({len(rows_idx)} of {n} listed: every non-ok point first; the CSV has them all)"
        if len(rows_idx) < n
        else ""
    )
    opened = " open" if n <= OPEN_TABLE_ROWS else ""
    return (
        f"<details{opened}><summary>{n} points{cut}</summary>"
        f'<table id="points"><thead>{head}</thead><tbody>{"".join(rows)}</tbody></table>'
        "</details>"
    )


def _alignment_html(a: Mapping[str, Any] | None) -> str:
    if a is None:
        return '<p class="note">no alignment (the points are in the part frame as given)</p>'
    res = list(a["residuals_mm"])
    shown = ", ".join(f"{x:+.4f}" for x in res[:200])
    more = f" … ({len(res)} in all)" if len(res) > 200 else ""
    return _kv_table(
        [
            ("method", _e(a["method"])),
            ("source", _e(a["source"])),
            ("residual RMS (mm)", _fmt(float(a["rms_mm"]))),
            ("largest |residual| (mm)", _fmt(float(a["max_abs_mm"]))),
            (f"residuals (mm, {len(res)})", (shown + more) or "—"),
        ],
        "alignment",
    )


def _arm_html(a: Mapping[str, Any] | None) -> str:
    if a is None:
        return '<p class="note">no arm (computed from files)</p>'
    eff = a["effective_tip_diameter_mm"]
    return _kv_table(
        [
            ("port", _e(a["port"])),
            ("simulator world", _fmt(a["world"])),
            ("tip diameter (mm)", _fmt(float(a["tip_diameter_mm"]))),
            ("effective tip diameter (mm)", _fmt(None if eff is None else float(eff))),
            ("calibration", _fmt(a["calibration"]) if a["calibration"] else "none given"),
            ("elapsed (s)", _fmt(float(a["elapsed_s"]), 1)),
        ],
        "arm",
    )


def render_report(
    report: Mapping[str, Any], vertices: ArrayLike, faces: ArrayLike, *, seed: int = 0
) -> str:
    """The self-contained HTML page of ``report`` (checked by :func:`validate_report` first)
    with the part's mesh: ``vertices`` ``(V, 3)`` float mm and ``faces`` ``(F, 3)`` int in
    the part frame (``(0, 3)`` faces: no mesh drawn). ``seed`` seeds the marker subsample.
    Raises :class:`ReportError` for a bad report or mesh."""
    validate_report(report)
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces)
    if v.ndim != 2 or v.shape[1] != 3 or not np.isfinite(v).all():
        raise ReportError(f"mesh vertices must be a finite (V, 3) array, got shape {v.shape}")
    if f.size == 0:
        f = np.zeros((0, 3), dtype=np.int64)
    if f.ndim != 2 or f.shape[1] != 3 or not np.issubdtype(f.dtype, np.integer):
        raise ReportError(f"mesh faces must be an integer (F, 3) array, got {f.dtype} {f.shape}")
    if len(f) and (f.min() < 0 or f.max() >= len(v)):
        raise ReportError(f"mesh faces index vertices outside 0..{len(v) - 1}")
    stats = point_statistics(report)
    figure, notes = _figure_html(report, v, f.astype(np.int64), seed)
    part = report["part"]
    meta = (
        f"{_e(report['kind'])} report, {_e(report['created'])}; part {_e(part['name'])} "
        f"({_e(part['mesh'])}); units {_e(report['units'])}, part frame"
    )
    summary_rows = [(_e(k), _fmt(v)) for k, v in report["summary"].items()]
    stat_rows = [(_e(k), _fmt(v)) for k, v in stats.items()]
    title = _e(report["title"])
    return (
        "<!DOCTYPE html>\n"
        f'<html lang="en"><head><meta charset="utf-8"><title>{title}</title>'
        f'<meta name="generator" content="aracmm"><style>{CSS}</style></head><body>\n'
        f'<h1 id="title">{title}</h1><p class="meta">{meta}</p>\n'
        f'<h2>Summary</h2><div id="summary"><div>{_kv_table(summary_rows, "summary")}</div>'
        f'<div><p class="note">every point (exact):</p>{_kv_table(stat_rows, "stats")}</div>'
        "</div>\n"
        "<h2>The part and the points</h2>"
        '<p class="note">deviation along the outward normal: red outside the material, blue '
        "inside; diamonds: out of tolerance; dark dots: measured, no deviation; grey squares: "
        f"not measured, at the nominal place. {'; '.join(_e(n) for n in notes)}.</p>\n"
        f'<div id="view">{figure}</div>\n'
        f"<h2>Features</h2>{_features_html(report['features'])}\n"
        f'<h2>Alignment</h2><div id="alignment">{_alignment_html(report["alignment"])}</div>\n'
        f'<h2>Arm</h2><div id="arm">{_arm_html(report["arm"])}</div>\n'
        f"<h2>Points</h2>{_points_html(report, seed)}\n"
        "</body></html>\n"
    )


# ------------------------------------------------------------------------------------ the files


def write_report(
    path: Source, report: Mapping[str, Any], vertices: ArrayLike, faces: ArrayLike, *,
    seed: int = 0,
) -> None:  # fmt: skip
    """Write :func:`render_report`'s page to ``path`` (UTF-8, atomically)."""
    write_bytes(path, render_report(report, vertices, faces, seed=seed).encode("utf-8"))


def report_json(report: Mapping[str, Any]) -> str:
    """The report as JSON text (checked first; no NaN: strict JSON), indented up to
    :data:`JSON_INDENT_POINTS` points, compact beyond (half the size)."""
    validate_report(report)
    if len(report["points"]) <= JSON_INDENT_POINTS:
        return json.dumps(report, indent=1, allow_nan=False) + "\n"
    return json.dumps(report, separators=(",", ":"), allow_nan=False) + "\n"


def write_report_json(path: Source, report: Mapping[str, Any]) -> None:
    """Write the report as JSON to ``path`` (atomically)."""
    write_bytes(path, report_json(report).encode("utf-8"))


def _cell(v: Any) -> str:
    return "" if v is None else repr(float(v)) if not isinstance(v, str) else v


def points_csv(report: Mapping[str, Any]) -> str:
    """The per-point CSV (RFC 4180: CRLF line ends, a field with a comma, quote, CR or LF
    quoted): the header :data:`CSV_COLUMNS`, then one row per point; empty cells for None;
    numbers with 17 significant digits (``repr``: float64 round-trips)."""
    validate_report(report)
    buf = _io.StringIO()
    w = csv.writer(buf, lineterminator="\r\n")  # RFC 4180: a CR or LF in a field is quoted
    w.writerow(CSV_COLUMNS)
    for p in report["points"]:
        m = p["measured"] if p["measured"] is not None else (None, None, None)
        t = p["tolerance_mm"] if p["tolerance_mm"] is not None else (None, None)
        w.writerow(
            [p["id"], "" if p["feature"] is None else p["feature"]]
            + [_cell(x) for x in (*p["nominal"], *p["normal"], *m, p["deviation_mm"], *t)]
            + [p["status"], p["note"]]
        )
    return buf.getvalue()


def write_points_csv(path: Source, report: Mapping[str, Any]) -> None:
    """Write :func:`points_csv` to ``path`` (UTF-8, atomically)."""
    write_bytes(path, points_csv(report).encode("utf-8"))
