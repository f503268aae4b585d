#!/usr/bin/env python3
"""Reproduce the paper's experiments on the simulator, and show what aracmm's methods change.

    python3 examples/reproduce_paper.py --quick    # a reduced look: build/reproduce/results.md
    python3 examples/reproduce_paper.py            # everything, into build/reproduce/
    python3 examples/reproduce_paper.py --docs docs/results.md   # publish: the project's page

Nothing is written outside ``--out`` (default ``build/reproduce``) unless ``--docs`` names the
results file: its pictures go to ``img/results/`` beside it. A ``--quick`` run never writes
the published ``docs/results.md``.

Runs, through the ``aracmm`` command line (each step is a command a user can run by hand; the
exact commands are listed in the results file):

- Table 1: ten scans of the NACA 6409 wing on the paper's grid (20 x 25 at 6 mm), one per seed
  of the realistic world, compared with the wing's STL (the default exact mode and point mode),
  with aracmm's methods (probe qualification, double touch, tip compensation along the surface
  normal) and with the paper's (a single touch at 30 mm/s, the nominal tip taken off
  vertically); and the ideal world (no random term: every seed gives the same scan, so it is
  run once).
- Table 2: the sphere test with the paper's 9 points.
- Table 3: the single-point test at 120, 300 and 500 mm from the base.
- Test C, which the paper names but does not report: the ball bar in 20 positions.
- Fig. 7 and 8: the scanned wing next to the model, and the first and last columns' sections
  against the reference profile (PNG; needs matplotlib, the ``plot`` extra).
- With ``--calibrated`` (about half an hour more per seed): each realistic arm calibrated
  (``aracmm calibrate``, examples/calibration/plan.toml) and re-referenced after a homing of
  its own (``aracmm home --rezero``), then Table 1 placed, Table 3 and the ball bar measured
  with it; and as-built arms (the first three seeds, ``--find``): the ball bar and the placed
  wing with the nominal and the calibrated model (docs/calibration.md).

Deterministic for given seeds: the simulator runs on a virtual clock and every random term is
seeded. ``--quick`` is the reduced run the tests use (2 seeds, an 8 x 10 grid, fewer
configurations and bar positions).
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import subprocess
import sys
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
WING = ROOT / "examples" / "wing" / "naca6409.stl"
BAR_POSITIONS = ROOT / "examples" / "ballbar" / "positions.csv"
TO_MODEL = "--init-transform=-250,75,0,0,0,0"  # the wing sits at X 250, Y -75 in the world
#: The paper's grid on the wing (20 x 25 at 6 mm), and the reduced one of --quick
GRID = ["--corner", "263", "-72", "40", "--rows", "20", "--cols", "25", "--pitch", "6",
        "--max-travel", "40"]  # fmt: skip
QUICK_GRID = ["--corner", "263", "-72", "40", "--rows", "8", "--cols", "10", "--pitch", "6",
              "--max-travel", "40"]  # fmt: skip
PAPER_TABLE1 = (0.822, 0.887, 0.810, 0.781, 0.792, 0.803, 0.861, 0.823, 0.862, 0.824)
PAPER_TABLE2 = (  # latitude, longitude, diameter difference (mm), as printed
    (0, 0, 0.0245),
    (0, 90, 0.0311),
    (0, 180, 0.0286),
    (0, -90, 0.0320),
    (45, 0, 0.0467),
    (45, 90, 0.0481),
    (45, -180, 0.0500),
    (45, 90, 0.0460),
    (90, 0, 0.0213),
)
PAPER_TABLE3 = {120: 0.0387, 300: 0.0544, 500: 0.0712}
SPHERE = ["--center", "300", "0", "60", "--diameter", "25"]  # configs/sim/sphere.toml
CAL_PLAN = ROOT / "examples" / "calibration" / "plan.toml"
POINTS = {  # configs/sim/points.toml: 10 mm spheres
    120: ["--center", "91.925", "-77.135", "250", "--diameter", "10"],
    300: ["--center", "300", "0", "160", "--diameter", "10"],
    500: ["--center", "409.576", "286.788", "60", "--diameter", "10"],
}


class Runner:
    """Runs ``aracmm`` commands, records them (for the results file) and their JSON."""

    def __init__(self, out: Path) -> None:
        self.out = out
        self.commands: dict[str, list[str]] = {}

    def aracmm(self, key: str, *args: str) -> dict[str, Any]:
        shown = [str(a).replace(str(self.out), "$OUT").replace(str(ROOT) + "/", "") for a in args]
        self.commands[key] = shown
        cmd = [sys.executable, "-m", "aracmm", *map(str, args), "--json"]
        r = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT)
        if r.returncode != 0:
            raise SystemExit(f"reproduce: {key} failed: {' '.join(shown)}\n{r.stderr.strip()}")
        return json.loads(r.stdout)


def port(world: str, errors: str, seed: int, homing: int | None = None) -> str:
    # homing_seed: the homing jitter and trigger noise repeat too (sim.port), so the run is
    # reproducible; a calibrated arm is measured after a homing of its own (1000 + seed)
    h = seed if homing is None else homing
    return f"sim://?world={world}&errors={errors}&seed={seed}&homing_seed={h}"


# ------------------------------------------------------------------------------ experiments


def qualify(run: Runner, seed: int) -> Path:
    """A config qualified on the reference sphere with the realistic arm of ``seed``."""
    cfg = run.out / f"ar3_qualified_seed{seed}.toml"
    shutil.copy(ROOT / "configs" / "ar3.toml", cfg)
    run.aracmm(
        f"qualify_{seed}",
        "qualify",
        *SPHERE,
        "--config",
        cfg,
        "--port",
        port("sphere", "realistic", seed),
    )
    return cfg


def vertical_compensation(csv: Path, stl: Path, tip_radius: float) -> None:
    """The paper's way: each touch's ball centre minus the nominal tip radius, straight down;
    triangulated like the scan (aracmm.surface.grid_faces)."""
    from aracmm import io
    from aracmm.surface import grid_faces

    rows = np.genfromtxt(csv, delimiter=",", names=True, dtype=None, encoding="utf-8")
    n_rows, n_cols = int(rows["row"].max()) + 1, int(rows["col"].max()) + 1
    pts = np.full((n_rows * n_cols, 3), np.nan)
    for r in rows:
        if np.isfinite(r["centre_z"]):
            pts[int(r["row"]) * n_cols + int(r["col"])] = (
                r["centre_x"],
                r["centre_y"],
                r["centre_z"] - tip_radius,
            )
    ok = np.isfinite(pts).all(axis=1).reshape(n_rows, n_cols)
    io.write_stl(stl, pts, grid_faces(ok))


def wing_scan(
    run: Runner,
    grid: list[str],
    world: str,
    seed: int,
    method: str,
    cfg: Path | None,
    homing: int | None = None,
) -> dict[str, Any]:
    """One scan and its comparisons. method: 'aracmm', 'paper' or 'calibrated' (aracmm's
    with a calibrated config)."""
    stem = run.out / f"wing_{world}_{method}_seed{seed}"
    for old in run.out.glob(f"{stem.name}.*"):  # a previous run's outputs, journal included
        old.unlink()
    args = ["scan", *grid, "-o", f"{stem}.stl", "--port", port("wing", world, seed, homing)]
    if method == "paper":
        args += ["--single-touch", "--touch-speed", "30"]
    if cfg is not None:
        args += ["--config", cfg]
    key = f"scan_{world}_{method}_{seed}"
    summary = run.aracmm(key, *args)
    mesh = Path(f"{stem}.stl")
    if method == "paper":
        mesh = Path(f"{stem}_vertical.stl")
        vertical_compensation(Path(f"{stem}.csv"), mesh, 2.0)
    res = {"seed": seed, "scan": summary}
    for mode, extra in (("exact", []), ("icp", ["--align", "icp"]), ("points", [])):
        res[mode] = run.aracmm(
            f"chamfer_{world}_{method}_{seed}_{mode}",
            "chamfer",
            mesh,
            WING,
            TO_MODEL,
            "--mode",
            "points" if mode == "points" else "exact",
            *extra,
        )
    res["mesh"] = str(mesh)
    return res


def sphere_tests(run: Runner, cfg: Path | None, errors: str, tag: str) -> dict[str, Any]:
    extra = ["--config", cfg] if cfg else []
    return run.aracmm(
        f"sphere_{tag}",
        "asme-test",
        "sphere",
        *SPHERE,
        "--pattern",
        "9",
        *extra,
        "--port",
        port("sphere", errors, 1),
    )


def point_tests(
    run: Runner, cfg: Path | None, errors: str, tag: str, n: int, homing: int | None = None
) -> dict[int, Any]:
    extra = ["--config", cfg] if cfg else []
    return {
        dist: run.aracmm(
            f"point_{tag}_{dist}",
            "asme-test",
            "point",
            *args,
            "--configs",
            str(n),
            *extra,
            "--port",
            port("points", errors, 1, homing),
        )
        for dist, args in POINTS.items()
    }


def bar_test(
    run: Runner,
    cfg: Path | None,
    errors: str,
    tag: str,
    positions: Path,
    homing: int | None = None,
) -> Any:
    extra = ["--config", cfg] if cfg else []
    return run.aracmm(
        f"bar_{tag}",
        "asme-test",
        "volumetric",
        "--positions",
        positions,
        "--length",
        "200",
        "--diameter",
        "15",
        "--mpe",
        "0.5",
        *extra,
        "--port",
        port("ballbar", errors, 1, homing),
    )


# ------------------------------------------------------------------------------ calibration


def calibrate(run: Runner, seed: int, errors: str) -> Path:
    """A config calibrated on the arm of ``seed`` (its own homing), then re-referenced after a
    homing of its own (``homing_seed`` 1000 + seed: the one the measurements with it see, as
    on one connection to a real board)."""
    cfg = run.out / f"ar3_calibrated_{errors}_seed{seed}.toml"
    shutil.copy(ROOT / "configs" / "ar3.toml", cfg)
    journal = cfg.with_suffix(".journal.jsonl")
    journal.unlink(missing_ok=True)
    find = ["--find"] if errors == "as-built" else []
    run.aracmm(f"calibrate_{errors}_{seed}", "calibrate", "--plan", CAL_PLAN, "--config", cfg,
               "--write", "--journal", journal, *find,
               "--port", port("calibration", errors, seed))  # fmt: skip
    run.aracmm(f"rezero_{errors}_{seed}", "home", "--rezero", "--config", cfg,
               "--port", port("calibration", errors, seed, 1000 + seed))  # fmt: skip
    return cfg


def calibrated_seed(
    run: Runner, grid: list[str], seed: int, n_configs: int, positions: Path
) -> dict[str, Any]:
    """A realistic arm calibrated and re-referenced: the wing placed (every seed), the
    single-point test and the ball bar (seed 1)."""
    cfg = calibrate(run, seed, "realistic")
    out: dict[str, Any] = {"wing": wing_scan(run, grid, "realistic", seed, "calibrated", cfg,
                                             1000 + seed)}  # fmt: skip
    if seed == 1:
        out["table3"] = point_tests(run, cfg, "realistic", "calibrated", n_configs, 1001)
        out["test_c"] = bar_test(run, cfg, "realistic", "calibrated", positions, 1001)
    return out


def as_built_seed(run: Runner, grid: list[str], seed: int, positions: Path) -> dict[str, Any]:
    """An as-built arm: the ball bar and the placed wing with the nominal model (whose ball
    bar misses its spheres, millimetres away: None) and calibrated (``--find``)."""
    try:
        bar0 = bar_test(run, None, "as-built", f"as-built_nominal_{seed}", positions, seed)
    except SystemExit:
        bar0 = None
    wing0 = wing_scan(run, grid, "as-built", seed, "aracmm", None)
    cfg = calibrate(run, seed, "as-built")
    return {
        "seed": seed,
        "bar_nominal": bar0,
        "wing_nominal": wing0,
        "bar_calibrated": bar_test(
            run, cfg, "as-built", f"as-built_calibrated_{seed}", positions, 1000 + seed
        ),
        "wing_calibrated": wing_scan(run, grid, "as-built", seed, "calibrated", cfg, 1000 + seed),
    }


# ---------------------------------------------------------------------------------- figures


def figures(img: Path, scan_mesh: Path, scan_csv: Path) -> list[str]:
    """Fig. 7 (model and scan) and Fig. 8 (first and last column sections); [] without
    matplotlib."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        print("reproduce: matplotlib missing (pip install -e '.[plot]'): no figures")
        return []
    from aracmm import io
    from aracmm.compare import point_mesh_distance, section_polylines, signed_distances
    from aracmm.shapes import Mesh

    img.mkdir(parents=True, exist_ok=True)
    ref = io.read_mesh(WING)
    scan = io.read_mesh(scan_mesh)
    shift = np.array([-250.0, 75.0, 0.0])  # world -> model frame
    fig = plt.figure(figsize=(11, 4.2))
    for k, (mesh, title, off) in enumerate(
        [(ref, "(a) STL model of the wing", 0.0), (scan, "(b) scanned wing (simulated)", shift)]
    ):
        ax = fig.add_subplot(1, 2, k + 1, projection="3d")
        v = mesh.vertices + off
        ax.plot_trisurf(
            v[:, 0],
            v[:, 1],
            v[:, 2],
            triangles=mesh.faces,
            cmap="viridis",
            linewidth=0.1,
            edgecolor="k" if k else "none",
        )
        ax.set_title(title)
        ax.set_xlabel("x (mm)")
        ax.set_ylabel("y (mm)")
        ax.set_zlabel("z (mm)")
        ax.set_box_aspect((140, 150, 40))
        ax.view_init(28, -60)
    fig.tight_layout()
    fig.savefig(img / "fig7_wing_model_and_scan.png", dpi=110)
    plt.close(fig)

    rows = np.genfromtxt(scan_csv, delimiter=",", names=True, dtype=None, encoding="utf-8")
    cols = sorted({int(c) for c in rows["col"]})
    fig, axes = plt.subplots(
        2, 2, figsize=(11, 5.6), sharex=True, gridspec_kw={"height_ratios": [1.0, 1.3]}
    )
    ref_mesh = Mesh(ref.vertices, ref.faces)
    for k, (col, title) in enumerate(
        zip((cols[0], cols[-1]), ("(a) first column", "(b) last column"), strict=True)
    ):
        sel = rows[rows["col"] == col]
        pts = np.column_stack([sel["x"], sel["y"], sel["z"]]) + shift
        y = float(np.nanmedian(pts[:, 1]))
        ax = axes[0, k]
        for seg in section_polylines(ref_mesh, (0.0, y, 0.0), (0.0, 1.0, 0.0)):
            ax.plot(seg[:, 0], seg[:, 2], color="0.3", lw=1.2)
        ax.plot(pts[:, 0], pts[:, 2], "o", ms=4, color="tab:red", label="scan points")
        ax.plot([], [], color="0.3", label="reference profile")
        ax.set_title(f"{title} (y = {y:.1f} mm)")
        ax.set_aspect("equal")
        ax.legend(loc="lower center", fontsize=8)
        dev = signed_distances(ref_mesh, pts, point_mesh_distance(pts, ref_mesh))
        ax = axes[1, k]
        ax.axhline(0.0, color="0.3", lw=1.0)
        ax.plot(pts[:, 0], 1000.0 * dev, "o-", ms=4, color="tab:red")
        ax.set_xlabel("x (mm)")
        ax.set_ylabel("deviation (µm, + outside)")
        ax.grid(alpha=0.3)
    axes[0, 0].set_ylabel("z (mm)")
    fig.tight_layout()
    fig.savefig(img / "fig8_sections_first_last_column.png", dpi=110)
    plt.close(fig)
    return ["fig7_wing_model_and_scan.png", "fig8_sections_first_last_column.png"]


# ---------------------------------------------------------------------------------- report


def _f(x: float, nd: int = 3) -> str:
    return f"{x:.{nd}f}"


def _stats(v: list[float]) -> str:
    a = np.array(v)
    return f"{a.mean():.3f} ({a.min():.3f}–{a.max():.3f})"


def report(r: dict[str, Any], run: Runner, figs: list[str], img_rel: str, quick: bool) -> str:
    t1 = r["table1"]
    seeds = [s["seed"] for s in t1["aracmm"]]
    modes = ("exact", "icp", "points")
    cd = {m: {k: [s[k]["chamfer"] for s in t1[m]] for k in modes} for m in ("aracmm", "paper")}
    ideal, ideal_paper = t1["ideal"], t1["ideal_paper"]
    grid = " ".join(r["grid"])
    lines = [
        "# Results: the paper's experiments on the simulator",
        "",
        "Generated by `python3 examples/reproduce_paper.py"
        + (
            " --quick` (a reduced run: fewer seeds, a smaller grid)"
            if quick
            else " --docs docs/results.md`"
        )
        + " from a clean clone; every figure below comes from that run (mm throughout).",
        "The simulated AR3 runs on a virtual clock with seeded errors, so the run is",
        "deterministic. Worlds: `ideal` (only the step quantization) and `realistic` (kinematic,",
        "backlash, compliance, probe pre-travel and lobing, trigger delay and noise:",
        "docs/simulator.md); seed n of the realistic world is one simulated arm.",
        "",
        "What *aracmm's methods* means below: probe qualification on the reference sphere (the",
        "effective tip diameter and the tool offset, `aracmm qualify`, with the same seed's",
        "arm), the double touch (search at 30 mm/s, measure at 5 mm/s) and tip compensation",
        "along the locally fitted surface normal. *The paper's method*: a single touch at",
        "30 mm/s and the nominal tip radius taken off vertically.",
        "",
        "ASME B89.4.22 covers manually operated articulated arm CMMs; its artefacts and",
        "statistics are applied here to an automated arm by agreement.",
        "",
        "## Table 1: Chamfer distance of the wing scans",
        "",
        f"Grid: `{grid}`. Each scan is compared with `examples/wing/naca6409.stl` (`aracmm"
        " chamfer`) three ways: *placed*, the default exact mode (point-to-surface both ways,"
        " cropped to what the probe could reach) with the wing where the world puts it, so the"
        " arm's absolute errors count; *best fit*, the same after a rigid ICP alignment (what is"
        " left is the scan's form error, as when a part is compared with its model without a"
        " datum); and *points*, point mode (point sets, 4 samples/mm² of the reference), the"
        " closest to the paper's eq. 12.",
        "",
        "| No. | paper | aracmm: placed | aracmm: best fit | aracmm: points |"
        " paper's method: placed | paper's method: best fit | paper's method: points |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for i, seed in enumerate(seeds):
        paper = _f(PAPER_TABLE1[i]) if i < len(PAPER_TABLE1) else ""
        cells = [_f(cd[m][k][i]) for m in ("aracmm", "paper") for k in modes]
        lines.append(f"| {i + 1} (seed {seed}) | {paper} | " + " | ".join(cells) + " |")
    lines += [
        "| Average (min–max) | 0.823 as printed (0.781–0.887) | "
        + " | ".join(_stats(cd[m][k]) for m in ("aracmm", "paper") for k in modes)
        + " |",
        "| ideal world | | "
        + " | ".join(_f(w[k]["chamfer"]) for w in (ideal, ideal_paper) for k in modes)
        + " |",
        "",
        "(The paper's ten values average 0.8265; it prints 0.823.) Its CD (0.78–0.89 mm) is"
        " about what point mode gives for any 6 mm grid, even a perfect one: the sampling floor"
        " 1/(2√ρ) + 0.38·pitch is 2.5 mm here (docs/compare.md), so point mode cannot tell the"
        " methods or the worlds apart. Placed, aracmm's methods against the paper's average"
        f" {np.mean(cd['aracmm']['exact']):.3f} against {np.mean(cd['paper']['exact']):.3f} mm;"
        " most of either is the arm's absolute (kinematic) error, different for every seed,"
        " which neither method can see and calibration would remove. Best fit takes that out:"
        f" {np.mean(cd['aracmm']['icp']):.3f} against {np.mean(cd['paper']['icp']):.3f} mm. In"
        f" the ideal world, {ideal['exact']['chamfer']:.3f} mm (aracmm) against"
        f" {ideal_paper['exact']['chamfer']:.3f} mm (the paper's method) is the step"
        " quantization (a touch latches at the first step that touches, so up to a step"
        " inside) and the grid's triangulation; the paper's vertical tip offset leaves each"
        " point r (1/cos θ − 1) above a surface sloped by θ, which partly cancels the"
        " quantization's inward bias.",
        "",
    ]
    if figs:
        lines += [
            "## Fig. 7 and 8: the scan",
            "",
            f"Realistic world, seed {seeds[0]}, aracmm's methods.",
            "",
            f"![the wing's model and its scan]({img_rel}/{figs[0]})",
            "",
            f"![first and last column against the reference profile]({img_rel}/{figs[1]})",
            "",
            "The deviation (signed distance from the model, + outside) grows along the chord"
            " alike in the first and the last column: a tilt from this arm's kinematic errors,"
            " which best fit removes and calibration would. The paper saw its last column drift"
            " and put it down to joints pushed off by the stop on contact, compounding; in the"
            " simulator that happens only above 40 mm/s, where the stop no longer fits in the"
            " probe's 2 mm overtravel (docs/simulator.md), and the touches here are 30 mm/s"
            " at most.",
            "",
        ]
    t2 = r["table2"]
    lines += [
        "## Table 2: the sphere test (test A), 9 points",
        "",
        "25 mm reference sphere (configs/sim/sphere.toml, faceting 0.014 mm); the probe points"
        " down and touches along each point's normal (lateral touches on the equator). Per"
        " point: twice its radial deviation from the calibrated sphere at the fitted centre.",
        "",
        "| Latitude (degrees) | Longitude (degrees) | paper: Δd | ideal: Δd |"
        " realistic, nominal tip: Δd | realistic, qualified: Δd |",
        "|---|---|---|---|---|---|",
    ]
    for k, (lat, lon, pap) in enumerate(PAPER_TABLE2):
        cells = [t2[w]["points"][k]["diameter_diff_mm"] for w in ("ideal", "nominal", "qualified")]
        lines.append(
            f"| {lat if k in (0, 4, 8) else ''} | {lon} | {pap:.4f} |"
            + "|".join(f" {c:+.4f} " for c in cells)
            + "|"
        )
    means = [
        np.mean([p["diameter_diff_mm"] for p in t2[w]["points"]])
        for w in ("ideal", "nominal", "qualified")
    ]
    lines += [
        "| Average | | 0.03618 |" + "|".join(f" {m:+.4f} " for m in means) + "|",
        "| P_Size (D − D_cal) | | |"
        + "|".join(f" {t2[w]['p_size']:+.4f} " for w in ("ideal", "nominal", "qualified"))
        + "|",
        "| P_Form (range of residuals) | | |"
        + "|".join(f" {t2[w]['p_form']:.4f} " for w in ("ideal", "nominal", "qualified"))
        + "|",
        "",
        "The paper's fourth 45° longitude is printed as 90; −90 is meant and used. Its figures"
        " are all positive and 0.02–0.05 mm, less than one step of the AR3 at the tip (about"
        " 0.1 mm): the ideal world's −0.15 mm size error is that quantization (a touch latches"
        " at the first step that touches, so always inside), which qualification takes out"
        " with the rest of the systematic part.",
        "",
    ]
    t3 = r["table3"]
    lines += [
        "## Table 3: the single-point test (test B)",
        "",
        "A 10 mm sphere's centre (5 touches) measured from several arm configurations (the"
        " probe pointing down at three J6 angles, tilted 20° four ways, ...; configs/sim/"
        "points.toml). The paper's ± figure is read as the largest distance of a centre from"
        " their mean; L_Dia (the smallest sphere enclosing the centres) and 2σ as B89.4.22"
        " has them.",
        "",
        "| Point distance (mm) | paper: repeatability | ideal | realistic, nominal |"
        " realistic, qualified | realistic, qualified: L_Dia | 2σ | configurations |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for dist, pap in PAPER_TABLE3.items():
        i, n, q = (t3[w][str(dist)] for w in ("ideal", "nominal", "qualified"))
        lines.append(
            f"| {dist} | +/- {pap:.4f} | +/- {i['max_deviation']:.4f} |"
            f" +/- {n['max_deviation']:.4f} | +/- {q['max_deviation']:.4f} |"
            f" {q['l_dia']:.4f} | {q['two_sigma']:.4f} | {q['n_configurations']} |"
        )
    lines += [
        "",
        "In the ideal world the spread is the step quantization alone (every centre lies"
        " within the bound its touches' steps give, tests/test_asme_point.py): the AR3's"
        " steps by themselves give figures of the size the paper reports. The paper measured"
        " the same point repeatedly; a motorised arm repeats one"
        " configuration almost perfectly (its errors are systematic), so what matters is the"
        " articulation: the realistic arm's kinematic errors show as centres that move with"
        " the configuration. Qualifying the tool offset takes out the part that turns with J6;"
        " what is left is the arm's geometry, which calibration would address.",
        "",
    ]
    tc = r["test_c"]
    lines += [
        "## Test C: the ball bar (volumetric)",
        "",
        f"A 200 mm ball bar (15 mm balls) in {tc['ideal']['n_positions']} positions"
        " (configs/sim/ballbar.toml; all present at once in the simulator); the paper names"
        " this test but reports no result. MPE 0.5 mm (by agreement).",
        "",
        "| world | max \\|e\\| | range | 2 RMS | verdict |",
        "|---|---|---|---|---|",
    ]
    for w, label in (
        ("ideal", "ideal"),
        ("nominal", "realistic, nominal"),
        ("qualified", "realistic, qualified"),
    ):
        b = tc[w]
        lines.append(
            f"| {label} | {b['max_abs_error']:.4f} | {b['range']:.4f} | {b['two_rms']:.4f} |"
            f" {'pass' if b['passed'] else 'fail'} |"
        )
    if "calibrated" in r:
        lines += calibrated_section(r)
    lines += [
        "",
        "## The commands",
        "",
        "`$OUT` is the output folder (`--out`). Each qualified config starts as a copy of"
        " `configs/ar3.toml` (`cp configs/ar3.toml $OUT/ar3_qualified_seedN.toml`). The paper's"
        " vertical tip offset is applied to the scan's CSV by `vertical_compensation` in"
        " `examples/reproduce_paper.py` (the `_vertical.stl` files). In the order below each"
        " command's inputs exist when it runs.",
        "",
        "<!-- doc-test: ci, the full reproduction: tests/test_reproduce.py runs its --quick"
        " variant -->",
        "```sh",
    ]
    shown = ["aracmm " + " ".join(_quote(a) for a in args) for args in run.commands.values()]
    lines += [c + " --json" for c in sorted(shown, key=command_order)]
    lines += ["```", ""]
    return "\n".join(lines)


def calibrated_section(r: dict[str, Any]) -> list[str]:
    """``--calibrated``: Table 1 placed, Table 3 and the ball bar with the calibrated arms
    beside aracmm's qualified ones, and the as-built arms before and after."""
    c, t1 = r["calibrated"], r["table1"]
    qual = [s["exact"]["chamfer"] for s in t1["aracmm"]]
    cal = [s["exact"]["chamfer"] for s in c["table1"]]
    fit = [s["icp"]["chamfer"] for s in c["table1"]]
    lines = [
        "",
        "## Calibrated (`--calibrated`)",
        "",
        "Each realistic arm calibrated once (`aracmm calibrate --plan"
        " examples/calibration/plan.toml --write`, its own homing), then, after a homing of its"
        " own, re-referenced on the reference sphere (`aracmm home --rezero`) and measured:"
        " aracmm's methods with the calibrated model instead of a qualified one"
        " (docs/calibration.md).",
        "",
        "| No. | aracmm, qualified: placed | calibrated: placed | calibrated: best fit |",
        "|---|---|---|---|",
    ]
    for i, row in enumerate(c["table1"]):
        lines.append(f"| {i + 1} (seed {row['seed']}) | {_f(qual[i])} | {_f(cal[i])} |"
                     f" {_f(fit[i])} |")  # fmt: skip
    lines += [
        f"| Average (min–max) | {_stats(qual)} | {_stats(cal)} | {_stats(fit)} |",
        "",
        "Table 3 and the ball bar (seed 1), qualified against calibrated:",
        "",
        "| test | realistic, qualified | realistic, calibrated |",
        "|---|---|---|",
    ]
    for dist in PAPER_TABLE3:
        q, k = r["table3"]["qualified"][str(dist)], c["table3"][str(dist)]
        lines.append(f"| single point at {dist} mm: L_Dia | {q['l_dia']:.4f} | {k['l_dia']:.4f} |")
    q, k = r["test_c"]["qualified"], c["test_c"]
    lines += [
        f"| ball bar: max \\|e\\| | {q['max_abs_error']:.4f} | {k['max_abs_error']:.4f} |",
        "",
        "As-built arms (a hand-assembled AR3: docs/simulator.md), calibrated with `--find`:",
        "",
        "| seed | ball bar max \\|e\\|: nominal | calibrated | placed wing: nominal | calibrated |",
        "|---|---|---|---|---|",
    ]
    for a in c["as_built"]:
        b0 = a["bar_nominal"]
        b0s = "misses its spheres" if b0 is None else f"{b0['max_abs_error']:.4f}"
        lines.append(
            f"| {a['seed']} | {b0s} | {a['bar_calibrated']['max_abs_error']:.4f} |"
            f" {_f(a['wing_nominal']['exact']['chamfer'])} |"
            f" {_f(a['wing_calibrated']['exact']['chamfer'])} |"
        )
    return lines


#: The order the listed commands can run in: the qualifications and calibrations make the
#: configs the scans and tests read, the scans make what the comparisons read.
PHASES = ("aracmm qualify ", "aracmm calibrate ", "aracmm home ", "aracmm scan ",
          "aracmm chamfer ", "aracmm asme-test sphere ", "aracmm asme-test point ",
          "aracmm asme-test volumetric ")  # fmt: skip


def command_order(command: str) -> tuple[int, list[Any]]:
    """Sort key of a listed command: its phase (:data:`PHASES`), then its text with the numbers
    in it compared as numbers (seed 2 before seed 10)."""
    phase = next((k for k, p in enumerate(PHASES) if command.startswith(p)), len(PHASES))
    parts = re.split(r"(\d+(?:\.\d+)?)", command)
    return phase, [(0, float(t), "") if k % 2 else (1, 0.0, t) for k, t in enumerate(parts)]


def _quote(a: str) -> str:
    return f'"{a}"' if any(ch in a for ch in "?&= ") and not a.startswith("--") else a


# ------------------------------------------------------------------------------------ main


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument(
        "--out",
        type=Path,
        default=ROOT / "build" / "reproduce",
        help="folder for the scans, configs and results.json",
    )
    ap.add_argument(
        "--docs",
        type=Path,
        default=None,
        help="the results file to write, its pictures in img/results/ beside it (default:"
        " results.md in --out; `--docs docs/results.md` publishes, never with --quick)",
    )
    ap.add_argument("--quick", action="store_true", help="the reduced run of the tests")
    ap.add_argument("--seeds", type=int, default=None, help="realistic wing scans (default 10)")
    ap.add_argument("--jobs", type=int, default=min(4, os.cpu_count() or 2))
    ap.add_argument(
        "--calibrated",
        action="store_true",
        help="also calibrate every realistic arm and three as-built ones, and measure with"
        " them (about half an hour more per seed)",
    )
    a = ap.parse_args(argv)
    t0 = time.perf_counter()
    out: Path = a.out.resolve()
    docs: Path = (a.docs if a.docs is not None else out / "results.md").resolve()
    if a.quick and docs == (ROOT / "docs" / "results.md").resolve():
        ap.exit(2, "reproduce: --quick never writes the published docs/results.md; leave out"
                   " --docs (the reduced run goes to --out) or drop --quick\n")  # fmt: skip
    out.mkdir(parents=True, exist_ok=True)
    run = Runner(out)
    n_seeds = a.seeds or (2 if a.quick else 10)
    if a.quick:
        grid = QUICK_GRID
        n_configs, positions = 3, out / "positions_quick.csv"
        positions.write_text("".join(BAR_POSITIONS.read_text().splitlines(True)[:4]))
    else:
        grid = GRID
        n_configs, positions = 8, BAR_POSITIONS
    seeds = list(range(1, n_seeds + 1))

    with ThreadPoolExecutor(max_workers=max(1, a.jobs)) as pool:
        cfgs = dict(zip(seeds, pool.map(lambda s: qualify(run, s), seeds), strict=True))
        jobs: dict[str, Any] = {}

        def submit(key: str, fn: Callable[..., Any], *args: Any) -> None:
            jobs[key] = pool.submit(fn, *args)

        # the long scans first, so the short tests fill the gaps
        for s in seeds:
            submit(f"aracmm_{s}", wing_scan, run, grid, "realistic", s, "aracmm", cfgs[s])
        for s in seeds:
            submit(f"paper_{s}", wing_scan, run, grid, "realistic", s, "paper", None)
        submit("ideal", wing_scan, run, grid, "ideal", 1, "aracmm", None)
        submit("ideal_paper", wing_scan, run, grid, "ideal", 1, "paper", None)
        for w, errors, cfg in (
            ("ideal", "ideal", None),
            ("nominal", "realistic", None),
            ("qualified", "realistic", cfgs[1]),
        ):
            submit(f"t2_{w}", sphere_tests, run, cfg, errors, w)
            submit(f"t3_{w}", point_tests, run, cfg, errors, w, n_configs)
            submit(f"tc_{w}", bar_test, run, cfg, errors, w, positions)
        if a.calibrated:
            for s in seeds:
                submit(f"cal_{s}", calibrated_seed, run, grid, s, n_configs, positions)
            for s in seeds[:3]:
                submit(f"asb_{s}", as_built_seed, run, grid, s, positions)
        done = {k: f.result() for k, f in jobs.items()}

    results = {
        "quick": a.quick,
        "grid": grid,
        "table1": {
            "aracmm": [done[f"aracmm_{s}"] for s in seeds],
            "paper": [done[f"paper_{s}"] for s in seeds],
            "ideal": done["ideal"],
            "ideal_paper": done["ideal_paper"],
        },
        "table2": {w: done[f"t2_{w}"] for w in ("ideal", "nominal", "qualified")},
        "table3": {
            w: {str(k): v for k, v in done[f"t3_{w}"].items()}
            for w in ("ideal", "nominal", "qualified")
        },
        "test_c": {w: done[f"tc_{w}"] for w in ("ideal", "nominal", "qualified")},
    }
    if a.calibrated:
        results["calibrated"] = {
            "table1": [done[f"cal_{s}"]["wing"] for s in seeds],
            "table3": {str(k): v for k, v in done["cal_1"]["table3"].items()},
            "test_c": done["cal_1"]["test_c"],
            "as_built": [done[f"asb_{s}"] for s in seeds[:3]],
        }
    img = docs.parent / "img" / "results"
    first = results["table1"]["aracmm"][0]
    figs = figures(img, Path(first["mesh"]), Path(first["mesh"]).with_suffix(".csv"))
    text = report(results, run, figs, "img/results", a.quick)
    docs.parent.mkdir(parents=True, exist_ok=True)
    docs.write_text(text, encoding="utf-8")
    results["commands"] = run.commands
    (out / "results.json").write_text(json.dumps(results, indent=1), encoding="utf-8")
    took = time.perf_counter() - t0
    print(f"reproduce: wrote {docs} and {out / 'results.json'} in {took:.0f} s")
    print(
        json.dumps(
            {
                "wall_s": round(took, 1),
                "seeds": n_seeds,
                "quick": a.quick,
                "cd_aracmm_mean": float(
                    np.mean([s["exact"]["chamfer"] for s in results["table1"]["aracmm"]])
                ),
                "cd_paper_mean": float(
                    np.mean([s["exact"]["chamfer"] for s in results["table1"]["paper"]])
                ),
            }
        )
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
