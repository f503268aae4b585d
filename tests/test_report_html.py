"""The HTML inspection report (aracmm.io.report_html) and ``aracmm chamfer --html``.

Unit tests read the page back with the standard library's HTML parser and the CSV with the csv
module (independent readers), check the statistics against :mod:`statistics` (exact sums), and
the decimation against the original surface. The browser test opens the page in headless
Chromium over the DevTools protocol (``--remote-debugging-pipe``): the 3D view must render (a
screenshot of it that is not blank: the grey mesh and coloured markers), the page must log no
console error, throw no exception, make no network request, and hold the feature table. A
control page with each of those faults checks that the harness sees them. In CI (the ``CI``
environment variable set) a missing Chromium fails the test; elsewhere it is skipped.
"""

from __future__ import annotations

import base64
import csv
import html
import io
import json
import math
import os
import queue
import re
import shutil
import statistics
import subprocess
import tempfile
import threading
import time
from html.parser import HTMLParser
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from click.testing import CliRunner
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial import cKDTree

from aracmm import shapes
from aracmm.cli import main_group
from aracmm.errors import AracmmError
from aracmm.io import report_html as rh

XSS = "<script>alert(1)</script>"


# ------------------------------------------------------------------------------------ fixtures


def make_report(n: int = 120, seed: int = 0, *, name: str = "top plane") -> dict[str, Any]:
    """A report on the NACA wing: ``n`` points on its vertices with seeded deviations, some
    out of tolerance, some missing, one failed; three feature rows (pass, fail, no verdict)."""
    rng = np.random.default_rng(seed)
    wing = shapes.naca4_wing()
    v = wing.vertices
    idx = rng.integers(0, len(v), n)
    dev = rng.normal(0.0, 0.05, n)
    pts = []
    for i in range(n):
        nominal = [float(x) for x in v[idx[i]]]
        d = float(dev[i])
        status = "ok" if abs(d) <= 0.08 else "out"
        if i % 37 == 5:
            status = "missing"
        if i == 7:
            status = "failed"
        measured = None if status in ("missing", "failed") else [*nominal[:2], nominal[2] + d]
        pts.append(
            {
                "id": f"P{i:04d}",
                "feature": None if i % 3 == 0 else "top",
                "nominal": nominal,
                "normal": [0.0, 0.0, 1.0],
                "measured": measured,
                "deviation_mm": None if measured is None else d,
                "tolerance_mm": None if i % 5 == 0 else [-0.08, 0.08],
                "status": status,
                "note": "" if measured is not None else "no contact",
            }
        )
    return {
        "kind": "inspection",
        "title": "Wing inspection",
        "created": "2026-12-25T02:00:00+00:00",
        "part": {"mesh": "examples/wing/naca6409.stl", "name": "NACA 6409 wing"},
        "units": "mm",
        "points": pts,
        "features": [
            {
                "name": name,
                "type": "plane",
                "quantity": "flatness",
                "nominal": 0.0,
                "measured": 0.052,
                "deviation": 0.052,
                "tolerance": [0.0, 0.1],
                "unit": "mm",
                "pass": True,
                "points": 40,
                "note": "",
            },
            {
                "name": "bore A",
                "type": "circle",
                "quantity": "diameter",
                "nominal": 10.0,
                "measured": 10.21,
                "deviation": 0.21,
                "tolerance": [-0.1, 0.1],
                "unit": "mm",
                "pass": False,
                "points": 8,
                "note": "oversize",
            },
            {
                "name": "slope",
                "type": "angle",
                "quantity": "angle",
                "nominal": None,
                "measured": 12.5,
                "deviation": None,
                "tolerance": None,
                "unit": "deg",
                "pass": None,
                "points": 12,
                "note": "",
            },
        ],
        "alignment": {
            "method": "3-2-1",
            "source": "plan datums",
            "residuals_mm": [0.01, -0.02, 0.004],
            "rms_mm": 0.0131,
            "max_abs_mm": 0.02,
        },
        "arm": {
            "port": "sim://?world=wing",
            "world": "wing",
            "tip_diameter_mm": 2.0,
            "effective_tip_diameter_mm": 1.987,
            "calibration": "nominal kinematics",
            "elapsed_s": 95.2,
        },
        "summary": {"verdict": "FAIL", "features failed": 1},
    }


def wing_mesh() -> tuple[np.ndarray, np.ndarray]:
    w = shapes.naca4_wing()
    return w.vertices, w.faces


class Tables(HTMLParser):
    """Every ``<table>``'s rows (cell texts and the cells' classes), by the table's id."""

    def __init__(self) -> None:
        super().__init__(convert_charrefs=True)
        self.tables: dict[str, list[list[tuple[str, str]]]] = {}
        self.stack: list[str] = []
        self.cell: list[str] | None = None
        self.cls = ""
        self.title = ""
        self._in_title = False
        self.tags: list[str] = []
        self.links: list[tuple[str, str | None]] = []

    def handle_starttag(self, tag: str, attrs: list[tuple[str, str | None]]) -> None:
        a = dict(attrs)
        self.tags.append(tag)
        self.links += [(k, v) for k, v in attrs if k in ("src", "href", "srcset", "action")]
        if tag == "table":
            tid = a.get("id") or f"#{len(self.tables)}"
            self.stack.append(tid)
            self.tables[tid] = []
        elif tag == "tr" and self.stack:
            self.tables[self.stack[-1]].append([])
        elif tag in ("td", "th") and self.stack:
            self.cell, self.cls = [], a.get("class") or ""
        elif tag == "h1":
            self._in_title = True

    def handle_endtag(self, tag: str) -> None:
        if tag == "table" and self.stack:
            self.stack.pop()
        elif tag in ("td", "th") and self.cell is not None and self.stack:
            self.tables[self.stack[-1]][-1].append(("".join(self.cell), self.cls))
            self.cell = None
        elif tag == "h1":
            self._in_title = False

    def handle_data(self, data: str) -> None:
        if self.cell is not None:
            self.cell.append(data)
        if self._in_title:
            self.title += data


def parse(page: str) -> Tables:
    t = Tables()
    t.feed(page)
    return t


@pytest.fixture(scope="module")
def page() -> str:
    v, f = wing_mesh()
    return rh.render_report(make_report(), v, f)


# ------------------------------------------------------------------------------- the page


def test_feature_table_has_one_row_per_feature_with_pass_colours(page: str) -> None:
    rep = make_report()
    rows = parse(page).tables["features"]
    body = rows[1:]  # the header row first
    assert len(body) == len(rep["features"])
    for row, feat in zip(body, rep["features"], strict=True):
        assert row[0][0] == feat["name"]
        assert row[2][0] == feat["quantity"]
        verdict = row[8]
        want = {True: ("pass", "pass"), False: ("FAIL", "fail"), None: ("—", "na")}[feat["pass"]]
        assert verdict == want
        if feat["measured"] is not None:
            assert float(row[4][0]) == pytest.approx(feat["measured"], abs=5e-5)
        if feat["nominal"] is None:
            assert row[3][0] == "—"
        if feat["tolerance"] is None:
            assert row[6][0] == "—"
    assert "td.pass{background:#c8f0c8" in page and "td.fail{background:#f6c4c4" in page


def test_blocks_present_and_no_network_references(page: str) -> None:
    t = parse(page)
    assert t.title == "Wing inspection"
    for block in ('id="summary"', 'id="view"', 'id="alignment"', 'id="arm"', 'id="points"'):
        assert block in page
    assert "nominal kinematics" in page and "1.9870" in page  # the arm block
    # no external script, stylesheet, image or font: no tag (the parser skips the scripts'
    # text, plotly.js's own strings) has a src or href, no <link>, no CSS import
    assert t.links == [] and "link" not in t.tags
    assert t.tags.count("script") >= 2  # plotly.js inline, and the plot
    assert "@import" not in page and "@font-face" not in page
    assert "Plotly.newPlot" in page and len(page) > 1_000_000  # plotly.js is embedded
    assert re.search(r'"displaylogo": ?false', page)


def test_every_string_is_escaped() -> None:
    rep = make_report(n=20, name=XSS)
    rep["title"] = XSS
    rep["part"]["name"] = XSS
    rep["points"][1]["id"] = XSS
    rep["points"][2]["note"] = 'a "quoted" & <b>bold</b> note'
    rep["summary"][XSS] = XSS
    assert rep["alignment"] is not None and rep["arm"] is not None
    rep["alignment"]["source"] = XSS
    rep["arm"]["calibration"] = XSS
    v, f = wing_mesh()
    page = rh.render_report(rep, v, f)
    assert XSS not in page
    assert "<b>bold</b>" not in page
    assert "&lt;script&gt;alert(1)&lt;/script&gt;" in page
    t = parse(page)
    assert t.title == XSS  # the text reads back as written
    assert t.tables["features"][1][0][0] == XSS
    point_ids = [r[0][0] for r in t.tables["points"][1:]]
    assert XSS in point_ids


def test_none_handling_and_empty_blocks() -> None:
    rep = make_report(n=10)
    rep["alignment"] = None
    rep["arm"] = None
    rep["features"] = []
    for p in rep["points"]:
        p["measured"] = None
        p["deviation_mm"] = None
        p["tolerance_mm"] = None
        p["feature"] = None
        p["status"] = "missing"
    page = rh.render_report(rep, np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64))
    assert "no alignment" in page and "no arm" in page and "no features" in page
    t = parse(page)
    stats = {r[0][0]: r[1][0] for r in t.tables["#1"]}
    assert stats["points_missing"] == "10" and stats["deviations"] == "0"
    assert "deviation_mean_mm" not in stats
    for row in t.tables["points"][1:]:
        assert row[1][0] == "—" and row[3][0] == "—" and row[4][0] == "—"
    text = rh.points_csv(rep)
    rows = list(csv.reader(io.StringIO(text)))[1:]
    assert all(r[8:14] == [""] * 6 for r in rows)


def test_render_is_deterministic() -> None:
    v, f = wing_mesh()
    rep = make_report(n=50)
    assert rh.render_report(rep, v, f) == rh.render_report(rep, v, f)


# --------------------------------------------------------------------------------- CSV, JSON


def test_csv_round_trip() -> None:
    rep = make_report(n=200, seed=3)
    rows = list(csv.reader(io.StringIO(rh.points_csv(rep))))
    assert tuple(rows[0]) == rh.CSV_COLUMNS
    assert len(rows) == len(rep["points"]) + 1

    def back(cell: str) -> float | None:
        return None if cell == "" else float(cell)

    for row, p in zip(rows[1:], rep["points"], strict=True):
        assert row[0] == p["id"]
        assert row[1] == ("" if p["feature"] is None else p["feature"])
        assert [back(c) for c in row[2:5]] == p["nominal"]  # exact: 17 digits
        assert [back(c) for c in row[5:8]] == p["normal"]
        m = [back(c) for c in row[8:11]]
        assert m == (p["measured"] if p["measured"] is not None else [None] * 3)
        assert back(row[11]) == p["deviation_mm"]
        tol = p["tolerance_mm"]
        assert [back(row[12]), back(row[13])] == (tol if tol is not None else [None, None])
        assert row[14] == p["status"] and row[15] == p["note"]


finite = st.floats(allow_nan=False, allow_infinity=False, width=64)


@settings(max_examples=60, deadline=None, derandomize=True)
@given(
    ident=st.text(min_size=0, max_size=12),
    note=st.text(max_size=20),
    xyz=st.lists(finite, min_size=3, max_size=3),
    dev=st.none() | finite,
)
def test_csv_and_json_round_trip_any_text_and_float(
    ident: str, note: str, xyz: list[float], dev: float | None
) -> None:
    rep = make_report(n=2)
    p = rep["points"][0]
    p.update(id=ident, note=note, nominal=xyz, measured=None if dev is None else xyz)
    p["deviation_mm"] = dev
    row = list(csv.reader(io.StringIO(rh.points_csv(rep), newline="")))[1]
    assert row[0] == ident and row[15] == note
    assert [float(c) for c in row[2:5]] == xyz
    assert row[11] == ("" if dev is None else repr(dev)) and (dev is None or float(row[11]) == dev)
    assert json.loads(rh.report_json(rep)) == rep
    page = rh.render_report(rep, np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64))
    assert ident == "" or html.escape(ident) in page


def test_csv_quotes_commas_and_newlines() -> None:
    rep = make_report(n=3)
    rep["points"][0]["id"] = 'a,"b"\nc'
    rep["points"][0]["note"] = "x; y, z"
    rows = list(csv.reader(io.StringIO(rh.points_csv(rep))))
    assert rows[1][0] == 'a,"b"\nc' and rows[1][15] == "x; y, z"


def test_json_round_trip_and_files(tmp_path: Path) -> None:
    rep = make_report(n=30)
    v, f = wing_mesh()
    rh.write_report_json(tmp_path / "r.json", rep)
    rh.write_points_csv(tmp_path / "r.csv", rep)
    rh.write_report(tmp_path / "r.html", rep, v, f)
    assert json.loads((tmp_path / "r.json").read_text()) == rep
    assert (tmp_path / "r.csv").read_bytes().decode() == rh.points_csv(rep)
    assert (tmp_path / "r.html").read_text(encoding="utf-8") == rh.render_report(rep, v, f)


# -------------------------------------------------------------------------------- validation


@pytest.mark.parametrize(
    ("change", "words"),
    [
        (lambda r: r.update(kind="report"), "kind"),
        (lambda r: r.pop("title"), "title"),
        (lambda r: r.update(units="inch"), "units"),
        (lambda r: r["points"][4].update(nominal=[1.0, 2.0]), "points[4].nominal"),
        (lambda r: r["points"][4].update(normal=[1.0, float("nan"), 0.0]), "points[4].normal"),
        (lambda r: r["points"][2].update(status="bad"), "points[2].status"),
        (lambda r: r["points"][2].update(deviation_mm="0.1"), "points[2].deviation_mm"),
        (lambda r: r["points"][3].update(tolerance_mm=[0.1, -0.1]), "points[3].tolerance_mm"),
        (lambda r: r["points"][3].pop("note"), "points[3]"),
        (lambda r: r["features"][1].update(type="blob"), "features[1].type"),
        (lambda r: r["features"][1].update(unit="inch"), "features[1].unit"),
        (lambda r: r["features"][0].update({"pass": "yes"}), "features[0].pass"),
        (lambda r: r["features"][0].update(points=1.5), "features[0].points"),
        (lambda r: r["alignment"].update(residuals_mm=[0.1, None]), "alignment.residuals_mm"),
        (lambda r: r.pop("arm"), "arm"),
        (lambda r: r["arm"].update(tip_diameter_mm=float("inf")), "arm.tip_diameter_mm"),
        (lambda r: r["summary"].update(x=[1, 2]), "summary.x"),
        (lambda r: r.update(points={"a": 1}), "points"),
    ],
)
def test_bad_reports_are_refused_with_one_line(change: Any, words: str) -> None:
    rep = make_report(n=10)
    change(rep)
    v, f = wing_mesh()
    for call in (
        lambda: rh.render_report(rep, v, f),
        lambda: rh.points_csv(rep),
        lambda: rh.report_json(rep),
    ):
        with pytest.raises(rh.ReportError) as err:
            call()
        assert isinstance(err.value, AracmmError) and isinstance(err.value, ValueError)
        msg = str(err.value)
        assert words in msg and "\n" not in msg


def test_bad_meshes_are_refused() -> None:
    rep = make_report(n=5)
    v, f = wing_mesh()
    with pytest.raises(rh.ReportError, match="vertices"):
        rh.render_report(rep, v[:, :2], f)
    with pytest.raises(rh.ReportError, match="outside"):
        rh.render_report(rep, v, f + len(v))
    with pytest.raises(rh.ReportError, match="integer"):
        rh.render_report(rep, v, f.astype(np.float64))


# ---------------------------------------------------------------- big inputs: caps and exact stats


def big_report(n: int, seed: int) -> dict[str, Any]:
    rng = np.random.default_rng(seed)
    nominal = rng.uniform(-50, 50, (n, 3))
    dev = rng.normal(0.0, 0.03, n)
    out = np.abs(dev) > 0.1
    pts = [
        {
            "id": str(i),
            "feature": None,
            "nominal": nominal[i].tolist(),
            "normal": [0.0, 0.0, 1.0],
            "measured": (nominal[i] + [0, 0, dev[i]]).tolist(),
            "deviation_mm": float(dev[i]),
            "tolerance_mm": None,
            "status": "out" if out[i] else "ok",
            "note": "",
        }
        for i in range(n)
    ]
    rep = make_report(n=1)
    rep.update(kind="chamfer", points=pts, alignment=None)
    return rep


def test_markers_subsample_is_seeded_and_keeps_every_bad_point() -> None:
    rng = np.random.default_rng(5)
    status = np.where(rng.random(50_000) < 0.01, "out", "ok")
    a = rh.select_markers(status, 1000, seed=1)
    b = rh.select_markers(status, 1000, seed=1)
    c = rh.select_markers(status, 1000, seed=2)
    assert np.array_equal(a, b) and not np.array_equal(a, c)
    assert len(a) == 1000 and len(np.unique(a)) == 1000 and np.all(np.diff(a) > 0)
    assert set(np.flatnonzero(status == "out")) <= set(a.tolist())
    assert np.array_equal(rh.select_markers(status[:500], 1000), np.arange(500))
    # more bad points than the cap: a sample of them only
    d = rh.select_markers(np.array(["out"] * 300), 100, seed=0)
    assert len(d) == 100 and len(np.unique(d)) == 100


def test_big_scan_is_capped_but_its_statistics_are_exact() -> None:
    n = 30_000
    rep = big_report(n, seed=11)
    fig, notes = rh.build_figure(rep, np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64), seed=4)
    drawn = sum(len(t.x) for t in fig.data if t.type == "scatter3d")
    assert drawn == rh.MAX_MARKERS
    n_out = sum(p["status"] == "out" for p in rep["points"])
    out_trace = next(t for t in fig.data if t.name == "out of tolerance")
    assert len(out_trace.x) == n_out  # every out-of-tolerance point is drawn
    assert any(f"{rh.MAX_MARKERS} of {n} drawn" in s for s in notes)
    # the colour scale is symmetric about 0 and spans the largest deviation of all points
    devs = [p["deviation_mm"] for p in rep["points"]]
    big = max(abs(d) for d in devs)
    for t in fig.data:
        if t.type == "scatter3d" and t.marker.cmin is not None:
            assert t.marker.cmin == -t.marker.cmax == pytest.approx(-big, rel=1e-12)
    stats = rh.point_statistics(rep)
    assert stats["points"] == n and stats["points_out"] == n_out
    assert stats["deviation_mean_mm"] == pytest.approx(statistics.fmean(devs), abs=1e-15)
    assert stats["deviation_std_mm"] == pytest.approx(statistics.pstdev(devs), rel=1e-12)
    rms = math.sqrt(math.fsum(d * d for d in devs) / n)
    assert stats["deviation_rms_mm"] == pytest.approx(rms, rel=1e-12)
    assert stats["deviation_min_mm"] == min(devs) and stats["deviation_max_mm"] == max(devs)
    # the page shows the statistics of all points and caps the per-point table
    page = rh.render_report(rep, np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64), seed=4)
    t = parse(page)
    shown = {r[0][0]: r[1][0] for r in t.tables["#1"]}
    assert shown["points"] == str(n)
    assert float(shown["deviation_rms_mm"]) == pytest.approx(rms, abs=5e-5)
    assert len(t.tables["points"]) - 1 == rh.MAX_TABLE_ROWS
    assert f"{rh.MAX_TABLE_ROWS} of {n} listed" in page
    assert len(page) < 8_000_000


def test_big_mesh_is_decimated_close_to_the_surface() -> None:
    sphere = shapes.icosphere(radius=30.0, subdivisions=6)  # 81,920 faces
    v, f = sphere.vertices, sphere.faces
    assert len(f) > rh.MAX_FACES
    nv, nf, cell = rh.decimate_mesh(v, f, 20_000)
    assert cell is not None and 0 < len(nf) <= 20_000 and len(nf) > 5_000
    assert nf.min() >= 0 and nf.max() < len(nv)
    # every new vertex is the mean of original ones in one cell: within the cell's diagonal
    d, _ = cKDTree(v).query(nv)
    assert d.max() <= cell * math.sqrt(3.0)
    r = np.linalg.norm(nv, axis=1)
    assert np.abs(r - 30.0).max() < cell  # still on the sphere
    tri = nv[nf]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    assert area.sum() == pytest.approx(4 * math.pi * 30.0**2, rel=0.05)
    same = rh.decimate_mesh(v[:100], f[:10], 20_000)
    assert same[2] is None and np.array_equal(same[1], f[:10])
    # the page says so
    rep = make_report(n=5)
    _, notes = rh.build_figure(rep, v, f)
    assert any(f"of {len(f)} faces drawn (decimated" in s for s in notes)


# ------------------------------------------------------------------------------- the browser

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")


def need_chromium() -> str:
    if CHROMIUM is None:
        if os.environ.get("CI"):
            pytest.fail("chromium is not installed (CI installs it: .ci/run)")
        pytest.skip("chromium is not installed (apt-get install chromium); CI runs this test")
    return CHROMIUM


class Browser:
    """Headless Chromium driven over the DevTools protocol on a pipe (fds 3 and 4)."""

    def __init__(self, exe: str, timeout: float = 180.0) -> None:
        self.timeout = timeout
        self.profile = tempfile.mkdtemp(prefix="aracmm-chromium-")
        r_cmd, w_cmd = os.pipe()
        r_ev, w_ev = os.pipe()

        def child() -> None:  # runs in the child before exec: the pipes on fds 3 and 4
            a, b = os.dup(r_cmd), os.dup(w_ev)
            os.dup2(a, 3)
            os.dup2(b, 4)
            os.set_inheritable(3, True)
            os.set_inheritable(4, True)

        args = [
            exe, "--headless=new", "--remote-debugging-pipe", "--no-first-run",
            "--no-default-browser-check", "--disable-extensions", "--mute-audio",
            "--enable-unsafe-swiftshader", f"--user-data-dir={self.profile}",
            "--window-size=1200,900", "about:blank",
        ]  # fmt: skip
        if os.geteuid() == 0:
            args.insert(1, "--no-sandbox")
        self.proc = subprocess.Popen(
            args,
            stdin=subprocess.DEVNULL,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
            preexec_fn=child,
            close_fds=False,
        )
        os.close(r_cmd)
        os.close(w_ev)
        self.w = os.fdopen(w_cmd, "wb", buffering=0)
        self.r = os.fdopen(r_ev, "rb", buffering=0)
        self.q: queue.Queue[dict[str, Any] | None] = queue.Queue()
        self.events: list[dict[str, Any]] = []
        self.next_id = 0
        threading.Thread(target=self._read, daemon=True).start()
        page = [t for t in self.send("Target.getTargets")["targetInfos"] if t["type"] == "page"]
        self.session = self.send(
            "Target.attachToTarget", {"targetId": page[0]["targetId"], "flatten": True}
        )["sessionId"]
        for method in ("Runtime.enable", "Log.enable", "Page.enable", "Network.enable"):
            self.send(method, session=True)
        self.send(
            "Emulation.setDeviceMetricsOverride",
            {"width": 1200, "height": 900, "deviceScaleFactor": 1, "mobile": False},
            session=True,
        )

    def _read(self) -> None:
        buf = b""
        while chunk := self.r.read(1 << 16):
            buf += chunk
            *msgs, buf = buf.split(b"\0")
            for m in msgs:
                self.q.put(json.loads(m))
        self.q.put(None)

    def _get(self, deadline: float) -> dict[str, Any] | None:
        try:
            msg = self.q.get(timeout=max(0.01, deadline - time.monotonic()))
        except queue.Empty:
            return None
        if msg is None:
            raise RuntimeError("chromium closed the DevTools pipe")
        return msg

    def send(
        self, method: str, params: dict[str, Any] | None = None, *, session: bool = False
    ) -> dict[str, Any]:
        self.next_id += 1
        mid = self.next_id
        msg: dict[str, Any] = {"id": mid, "method": method, "params": params or {}}
        if session:
            msg["sessionId"] = self.session
        self.w.write(json.dumps(msg).encode() + b"\0")
        deadline = time.monotonic() + self.timeout
        while time.monotonic() < deadline:
            reply = self._get(deadline)
            if reply is None:
                continue
            if reply.get("id") == mid:
                if "error" in reply:
                    raise RuntimeError(f"{method}: {reply['error']}")
                return dict(reply.get("result", {}))
            self.events.append(reply)
        raise TimeoutError(f"chromium did not answer {method} in {self.timeout:.0f} s")

    def pump(self, seconds: float) -> None:
        deadline = time.monotonic() + seconds
        while time.monotonic() < deadline:
            msg = self._get(deadline)
            if msg is not None:
                self.events.append(msg)

    def eval(self, expression: str) -> Any:
        r = self.send(
            "Runtime.evaluate", {"expression": expression, "returnByValue": True}, session=True
        )
        return r["result"].get("value")

    def open(self, path: Path) -> None:
        self.events.clear()
        self.send("Page.navigate", {"url": path.resolve().as_uri()}, session=True)
        deadline = time.monotonic() + self.timeout
        while not any(e.get("method") == "Page.loadEventFired" for e in self.events):
            if time.monotonic() > deadline:
                raise TimeoutError(f"{path} did not load in {self.timeout:.0f} s")
            self.pump(0.2)

    def wait_for(self, expression: str) -> bool:
        deadline = time.monotonic() + self.timeout
        while time.monotonic() < deadline:
            if self.eval(expression):
                return True
            self.pump(0.25)
        return False

    def screenshot(self, element_id: str) -> np.ndarray:
        """The element, scrolled into view, as an (H, W, 3+) float array in 0..1."""
        import matplotlib.image

        self.eval(f"document.getElementById('{element_id}').scrollIntoView()")
        self.pump(1.0)
        x, y, w, h = self.eval(
            f"(() => {{const r = document.getElementById('{element_id}')"
            ".getBoundingClientRect(); return [r.x + scrollX, r.y + scrollY, r.width, "
            "Math.min(r.height, innerHeight)]})()"
        )
        shot = self.send(
            "Page.captureScreenshot",
            {"format": "png", "clip": {"x": x, "y": y, "width": w, "height": h, "scale": 1}},
            session=True,
        )
        img: np.ndarray = matplotlib.image.imread(
            io.BytesIO(base64.b64decode(shot["data"])), format="png"
        )
        return img

    def problems(self) -> list[str]:
        """Console errors, uncaught exceptions, error log entries and any request that is not
        for a local file or inline data, seen since the last :meth:`open`."""
        out = []
        for e in self.events:
            m, p = e.get("method"), e.get("params", {})
            if m == "Runtime.consoleAPICalled" and p["type"] in ("error", "assert"):
                args = " ".join(str(a.get("value", a.get("description"))) for a in p["args"])
                out.append(f"console.{p['type']}: {args}")
            elif m == "Runtime.exceptionThrown":
                d = p["exceptionDetails"]
                out.append(f"exception: {d.get('exception', {}).get('description', d['text'])}")
            elif m == "Log.entryAdded" and p["entry"]["level"] == "error":
                out.append(f"log error: {p['entry']['text']}")
            elif m == "Network.requestWillBeSent":
                url = p["request"]["url"]
                if not url.startswith(("file:", "data:", "blob:", "about:")):
                    out.append(f"network request: {url}")
        return out

    def close(self) -> None:
        try:
            self.send("Browser.close")
        except (RuntimeError, TimeoutError, OSError):
            pass
        try:
            self.proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
        self.w.close()
        self.r.close()
        shutil.rmtree(self.profile, ignore_errors=True)


@pytest.fixture(scope="module")
def browser() -> Any:
    b = Browser(need_chromium())
    try:
        yield b
    finally:
        b.close()


def test_the_page_renders_in_headless_chromium(browser: Browser, tmp_path: Path) -> None:
    rep = make_report(n=300, seed=2)
    v, f = wing_mesh()
    path = tmp_path / "wing report.html"
    rh.write_report(path, rep, v, f)
    browser.open(path)
    assert browser.wait_for("!!document.querySelector('#view-plot .gl-container canvas')")
    # the feature table, in the DOM after the scripts ran
    rows = browser.eval("document.querySelectorAll('#features tbody tr').length")
    assert rows == len(rep["features"])
    assert browser.eval("document.querySelectorAll('#features td.fail').length") == 1
    assert browser.eval("document.getElementById('view-plot').data.length") >= 3
    # WebGL draws in its own time on a busy machine: look again until the view is drawn
    deadline = time.monotonic() + browser.timeout
    while True:
        browser.pump(1.0)
        figures = view_figures(browser.screenshot("view"))
        if all(figures[k] > LEAST[k] for k in LEAST) or time.monotonic() > deadline:
            break
    for k, least in LEAST.items():
        assert figures[k] > least, (k, figures)
    assert browser.problems() == []


#: What the 3D view's screenshot must hold at least: the fraction of pixels that are not
#: white (the mesh fills a good part of it), distinct colours, the fraction of light grey (the
#: part), red and blue pixels (the markers of both signs).
LEAST = {"nonwhite": 0.10, "colours": 500, "grey": 0.03, "red": 500, "blue": 500}


def view_figures(img: np.ndarray) -> dict[str, float]:
    assert img.shape[0] > 300 and img.shape[1] > 600, img.shape
    rgb = img[..., :3]
    r, g, b = rgb[..., 0], rgb[..., 1], rgb[..., 2]
    grey = (np.abs(r - g) < 0.03) & (np.abs(g - b) < 0.03) & (r > 0.55) & (r < 0.92)
    return {
        "nonwhite": float((rgb < 0.94).any(axis=2).mean()),
        "colours": len(np.unique((rgb * 255).astype(np.uint8).reshape(-1, 3), axis=0)),
        "grey": float(grey.mean()),
        "red": int(((r - b > 0.3) & (r > 0.5)).sum()),  # markers: the axes' text is neither
        "blue": int(((b - r > 0.3) & (b > 0.5)).sum()),
    }


def test_the_harness_sees_errors(browser: Browser, tmp_path: Path) -> None:
    """A control page with a console error, an uncaught exception and a network request: the
    harness that passes the report must see all three, and a blank area must read blank."""
    path = tmp_path / "bad.html"
    path.write_text(
        '<!DOCTYPE html><html><body><div id="view" style="height:400px"></div>'
        '<img src="http://127.0.0.1:9/x.png">'
        "<script>console.error('deliberate'); undefinedFunction();</script></body></html>"
    )
    browser.open(path)
    browser.pump(2.0)
    found = " | ".join(browser.problems())
    assert "console.error: deliberate" in found
    assert "exception:" in found and "undefinedFunction" in found
    assert "network request: http://127.0.0.1:9/x.png" in found
    blank = view_figures(browser.screenshot("view"))
    assert blank["nonwhite"] < 0.01 and blank["red"] == blank["blue"] == 0


# ------------------------------------------------------------------------- aracmm chamfer --html


def test_chamfer_writes_the_html_report(tmp_path: Path) -> None:
    from aracmm import io as aio

    wing = shapes.naca4_wing()
    ref = tmp_path / "ref.stl"
    aio.write_stl(ref, wing.vertices, wing.faces)
    rng = np.random.default_rng(0)
    top = wing.vertices[wing.vertices[:, 2] > 5.0]
    scan = top + rng.normal(0.0, 0.05, top.shape)
    scan_path = tmp_path / "scan.csv"
    aio.write_csv_points(scan_path, scan)
    out = tmp_path / "dev.html"
    res = CliRunner().invoke(
        main_group,
        ["chamfer", str(scan_path), str(ref), "--density", "2", "--json", "--html", str(out)],
    )
    assert res.exit_code == 0, res.output
    summary = json.loads(res.stdout)
    assert summary["outputs"]["html"] == str(out)
    page = out.read_text(encoding="utf-8")
    t = parse(page)
    feats = {r[2][0]: r for r in t.tables["features"][1:]}
    assert float(feats["chamfer distance"][4][0]) == pytest.approx(summary["chamfer"], abs=5e-5)
    assert all(r[8] == ("—", "na") for r in t.tables["features"][1:])  # no verdicts
    stats = {r[0][0]: r[1][0] for r in t.tables["#1"]}
    assert stats["points"] == str(len(scan))
    assert float(stats["deviation_mean_mm"]) == pytest.approx(summary["signed"]["mean"], abs=5e-5)
    # the JSON and CSV beside it
    rep = json.loads(out.with_suffix(".inspection.json").read_text())
    assert rep["kind"] == "chamfer" and len(rep["points"]) == len(scan)
    rows = list(csv.reader(io.StringIO(out.with_suffix(".inspection.csv").read_text())))
    assert len(rows) == len(scan) + 1
    # measured - nominal is the signed deviation along the unit normal
    for p in rep["points"][:50]:
        d = np.subtract(p["measured"], p["nominal"])
        assert np.allclose(d, p["deviation_mm"] * np.asarray(p["normal"]), atol=1e-9)
        assert np.linalg.norm(p["normal"]) == pytest.approx(1.0)


def test_chamfer_html_bad_directory_is_one_line(tmp_path: Path) -> None:
    res = CliRunner().invoke(
        main_group, ["chamfer", "a.csv", "b.stl", "--html", str(tmp_path / "no" / "r.html")]
    )
    assert res.exit_code == 2 and "directory does not exist" in res.output


# ---------------------------------------------------------------------------- aracmm scan --html


def test_scan_writes_the_html_report(tmp_path: Path) -> None:
    """A 3 x 4 scan of the simulator's wing with --html: the page, its JSON and CSV, one point
    per grid point at the scan's own CSV coordinates, the arm block filled in."""
    out = tmp_path / "w.stl"
    page = tmp_path / "w.html"
    grid = ["--corner", "300", "-20", "40", "--rows", "3", "--cols", "4", "--pitch", "6"]
    res = CliRunner().invoke(
        main_group, ["scan", *grid, "-o", str(out), "--json", "--html", str(page)]
    )
    assert res.exit_code == 0, res.output
    summary = json.loads(res.stdout)
    assert summary["files"]["html"] == str(page)
    rep = json.loads((tmp_path / "w.inspection.json").read_text())
    assert rep["kind"] == "scan" and len(rep["points"]) == 12
    assert all(p["status"] == "ok" and p["deviation_mm"] is None for p in rep["points"])
    scan_rows = list(csv.DictReader(io.StringIO((tmp_path / "w.csv").read_text())))
    for row, p in zip(scan_rows, rep["points"], strict=True):
        assert p["id"] == f"r{row['row']}c{row['col']}"
        assert p["measured"] == [float(row[k]) for k in ("x", "y", "z")]
    assert rep["arm"]["tip_diameter_mm"] > 0 and "nominal kinematics" in rep["arm"]["calibration"]
    assert rep["arm"]["elapsed_s"] == pytest.approx(summary["arm_time_s"], abs=1e-3)
    t = parse(page.read_text(encoding="utf-8"))
    assert len(t.tables["points"]) == 13
    assert (tmp_path / "w.inspection.csv").read_bytes().decode() == rh.points_csv(rep)
    # the report is checked before the scan: an existing page is not overwritten
    res = CliRunner().invoke(main_group, ["scan", *grid, "-o", str(tmp_path / "x.stl"),
                                          "--html", str(page)])  # fmt: skip
    assert res.exit_code == 2 and "exists" in res.output
    assert not (tmp_path / "x.stl").exists()
