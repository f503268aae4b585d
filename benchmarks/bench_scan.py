"""Benchmark: the arm's (simulated) time for the paper's 20 x 25 grid at 6 mm over the wing.

Runs in one process, on the simulator's ideal world:

- naive: the paper's plan: raster order (every column the same way), a full retract to the
  corner height between points, one touch at the measuring speed;
- default: aracmm's plan: serpentine, adaptive retract, double touch (fast search, short
  back-off, slow measuring touch), joint-interpolated hops;
- lower bound, defined as: visiting the same contact points in the same order, each hop between
  consecutive contacts a straight minimum-time move under the tool's limits
  (``motion.tool_max_speed_mm_s`` and ``tool_max_accel_mm_s2``, from rest to rest: the probe
  must stop at every point), plus, per point, the only distance that must be probed at the
  measuring speed: the retract clearance (the surface is not known closer than that before
  touching it). Joint limits, segment rules and the link are ignored, so no plan that obeys
  the tool limits can be faster. The same bound without the acceleration limit is printed too
  (``scan_sim_s_lower_bound_no_accel``), looser still.

Then adaptive refinement (``--refine``): the same area from a grid of 20 x 7 points (6 mm along
the chord, 24 mm along the span), refined with ``--refine REFINE_TOL --budget REFINE_BUDGET``,
against the default 20 x 25 scan, and the 20 x 7 grid alone: each placed on the wing's CAD
model (``aracmm chamfer ... --init-transform=-250,75,0,0,0,0``, exact both ways) and timed on
the arm; ``refine_arm_time_ratio`` is the refined scan's arm time over the 20 x 25 grid's
(skipped with other ``--rows``/``--cols``).

Prints the arm times (simulated seconds), the ratios and the wall-clock time of the default
scan, then one JSON line.

    python benchmarks/bench_scan.py [--rows 20 --cols 25] [--refine-tol 0.15]
"""

from __future__ import annotations

import argparse
import json
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np
from click.testing import CliRunner

from aracmm.cli import main_group
from aracmm.config import data_path, load_model
from aracmm.machine import ArmMachine, open_arm
from aracmm.planning import ProbeCycle, RetractPolicy, ScanGrid
from aracmm.procedures.scan import (
    Journal,
    ScanSettings,
    build_surface,
    journal_params,
    run_scan,
    write_outputs,
)

PORT = "sim://?world=wing&errors=ideal"
WING = Path(__file__).resolve().parent.parent / "examples" / "wing" / "naca6409.stl"
PLACED = "--init-transform=-250,75,0,0,0,0"


def cli(*args: str) -> dict:
    """``aracmm ARGS --json`` in this process: its JSON output."""
    r = CliRunner().invoke(main_group, [*args, "--json"])
    assert r.exit_code == 0, r.output
    return json.loads(r.stdout)


def refine_vs_grid(latest: dict, t_grid: float, tol: float, budget: int) -> dict:
    """The refined scan of the same area against the grid's points ``latest`` (arm ``t_grid``
    s): both placed on the CAD model; arm times and Chamfer distances."""
    model = load_model()
    grid = ScanGrid((263.0, -72.0, 40.0), 20, 25, 6.0, 6.0, max_travel=40.0)
    with tempfile.TemporaryDirectory() as d:
        write_outputs(build_surface(grid, latest, model.probe.tip_radius_mm), Path(d) / "g.stl")
        cd_grid = cli("chamfer", str(Path(d) / "g.stl"), str(WING), PLACED)["chamfer"]
        start = [
            "scan", "--corner", "263", "-72", "40", "--rows", "20", "--cols", "7",
            "--pitch-row", "6", "--pitch-col", "24", "--max-travel", "40", "--port", PORT,
        ]  # fmt: skip
        out = cli(*start, "--refine", repr(tol), "--budget", str(budget), "-o", f"{d}/r.stl")
        cd_ref = cli("chamfer", str(Path(d) / "r.stl"), str(WING), PLACED)["chamfer"]
        alone = cli(*start, "-o", f"{d}/s.stl")
        cd_alone = cli("chamfer", str(Path(d) / "s.stl"), str(WING), PLACED)["chamfer"]
    return {
        "refine_tol_mm": tol,
        "refine_points": out["points"],
        "refine_arm_s": out["arm_time_s"],
        "refine_arm_time_ratio": round(out["arm_time_s"] / t_grid, 3),
        "chamfer_grid_placed_mm": round(cd_grid, 5),
        "chamfer_refine_placed_mm": round(cd_ref, 5),
        "refine_chamfer_ratio": round(cd_ref / cd_grid, 4),
        "start_grid_arm_s": alone["arm_time_s"],
        "chamfer_start_grid_placed_mm": round(cd_alone, 5),
    }


SPHERE_REAL = "sim://?world=sphere&errors=realistic&seed={seed}&homing_seed={h}"
WING_REAL = "sim://?world=wing&errors=realistic&seed={seed}&homing_seed={h}"
GRID = ["--corner", "263", "-72", "40", "--rows", "20", "--cols", "25", "--pitch", "6",
        "--max-travel", "40"]  # fmt: skip


def surface_error_mm(csv_path: Path) -> float:
    """Mean |distance| (mm) of a scan's compensated points (its CSV, status ok) from the true
    wing where the simulator's world puts it (the benchmark may ask the world; aracmm never
    does)."""
    from aracmm.compare.index import MeshIndex
    from aracmm.shapes import Mesh, weld
    from aracmm.sim.world import load_world

    world = load_world(str(data_path("sim", "wing.toml")))
    v, f = weld(world.objects[0].triangles)
    rows = np.genfromtxt(csv_path, delimiter=",", names=True, dtype=None, encoding="utf-8")
    ok = rows["status"] == "ok"
    pts = np.column_stack([rows["x"][ok], rows["y"][ok], rows["z"][ok]]).astype(float)
    return float(np.mean(MeshIndex(Mesh(v, f.reshape(-1, 3))).closest(pts).distance))


def compensated_vs_double(seed: int) -> dict:
    """Realistic arm ``seed``: qualify the probe with the trigger lag on the sphere world (its
    own homing), then the README grid on the wing world (another homing) with the fast touch
    corrected by the lag (--fast-touch), with the default double touch, and with the single
    touch at the same speed uncorrected (a config qualified without the lag); arm time, mean
    surface error and height bias against the double touch of each."""
    out: dict = {}
    with tempfile.TemporaryDirectory() as d:
        for name, lag in (("lag", "5,30"), ("nolag", "none")):
            cfg = Path(d) / f"{name}.toml"
            shutil.copy(load_model().source, cfg)
            cli("qualify", "--center", "300", "0", "60", "--diameter", "25", "--spins", "none",
                "--lag-speeds", lag, "--config", str(cfg),
                "--port", SPHERE_REAL.format(seed=seed, h=101))  # fmt: skip
        runs = {
            "compensated": ("lag", ["--fast-touch"]),
            "double": ("lag", []),
            "uncompensated": ("nolag", ["--single-touch", "--touch-speed", "30"]),
        }
        for key, (cfg, extra) in runs.items():
            r = cli("scan", *GRID, *extra, "-o", f"{d}/{key}.stl", "--config", f"{d}/{cfg}.toml",
                    "--port", WING_REAL.format(seed=seed, h=202))  # fmt: skip
            out[f"arm_s_{key}"] = r["arm_time_s"]
            out[f"surface_err_mm_{key}"] = round(surface_error_mm(Path(d) / f"{key}.csv"), 5)
        for key in ("compensated", "uncompensated"):  # the bias against the double touch
            out[f"bias_mm_{key}"] = round(height_bias_mm(Path(d), key, "double"), 5)
    return out


def height_bias_mm(d: Path, key: str, ref: str) -> float:
    """Mean height difference (mm) of the ball centres of scan ``key`` and ``ref`` at the
    points both measured (the same arm, the same homing: what differs is the cycle)."""
    a, b = (np.genfromtxt(d / f"{k}.csv", delimiter=",", names=True, dtype=None,
                          encoding="utf-8") for k in (key, ref))  # fmt: skip
    ok = (a["status"] == "ok") & (b["status"] == "ok")
    return float(np.mean(a["centre_z"][ok].astype(float) - b["centre_z"][ok].astype(float)))


def scan(settings: ScanSettings) -> tuple[float, float, dict]:
    model = load_model()
    with (
        tempfile.TemporaryDirectory() as d,
        open_arm(PORT, model) as arm,
    ):
        arm.enable()
        arm.home()
        m = ArmMachine(arm, settings.grid.approach_unit)
        m.travel(settings.grid.starts()[0, 0], settings.travel_speed)
        j = Journal.create(Path(d) / "j.jsonl", journal_params(settings, {}))
        t0, w0 = m.elapsed_s(), time.perf_counter()
        latest = run_scan(m, settings, j, model.probe.tip_radius_mm)
        return m.elapsed_s() - t0, time.perf_counter() - w0, latest


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rows", type=int, default=20)
    ap.add_argument("--cols", type=int, default=25)
    ap.add_argument("--refine-tol", type=float, default=0.03, help="mm")
    ap.add_argument("--refine-budget", type=int, default=150, help="points")
    ap.add_argument("--seed", type=int, default=1, help="the realistic arm of the comparison")
    ap.add_argument("--no-compensated", action="store_true", help="skip the realistic runs")
    args = ap.parse_args()
    model = load_model()
    grid = ScanGrid((263.0, -72.0, 40.0), args.rows, args.cols, 6.0, 6.0, max_travel=40.0)
    naive = ScanSettings(
        ScanGrid(grid.corner, grid.rows, grid.cols, 6.0, 6.0, 40.0, serpentine=False),
        ProbeCycle(double_touch=False),
        RetractPolicy(fixed=True),
    )
    default = ScanSettings(grid)
    t_naive, w_naive, _ = scan(naive)
    print(
        f"naive   (raster, full retract, single touch): arm {t_naive:8.1f} s, wall {w_naive:.1f} s"
    )
    t_def, w_def, latest = scan(default)
    print(f"default (serpentine, adaptive, double touch): arm {t_def:8.1f} s, wall {w_def:.1f} s")
    order = grid.order()
    pts = np.array([latest[p].centre for p in order if latest[p].centre is not None])
    v_max = model.motion.tool_max_speed_mm_s
    a_max = model.motion.tool_max_accel_mm_s2
    d = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    # rest-to-rest minimum time: triangle below v^2/a, trapezoid above
    t_hops = np.where(d < v_max**2 / a_max, 2 * np.sqrt(d / a_max), d / v_max + v_max / a_max)
    probed = len(pts) * default.retract.clearance / default.cycle.touch_speed
    t_lb = float(t_hops.sum()) + probed
    t_lb_loose = float(d.sum()) / v_max + probed
    print(
        f"lower bound ({d.sum():.0f} mm of hops at {v_max:g} mm/s, {a_max:g} mm/s^2, + "
        f"{default.retract.clearance:g} mm at {default.cycle.touch_speed:g} mm/s per point):"
        f" {t_lb:8.1f} s (no acceleration limit: {t_lb_loose:.1f} s)"
    )
    print(f"naive / default: {t_naive / t_def:.2f}x   default / lower bound: {t_def / t_lb:.2f}x")
    comp: dict = {}
    if (args.rows, args.cols) == (20, 25) and not args.no_compensated:
        comp = compensated_vs_double(args.seed)
        print(
            f"realistic seed {args.seed}, qualified with the trigger lag: --fast-touch arm"
            f" {comp['arm_s_compensated']:.1f} s, mean |error|"
            f" {comp['surface_err_mm_compensated']:.4f} mm, {comp['bias_mm_compensated']:+.4f}"
            f" mm against the default double touch (arm {comp['arm_s_double']:.1f} s,"
            f" {comp['surface_err_mm_double']:.4f} mm); the fast touch uncorrected"
            f" {comp['arm_s_uncompensated']:.1f} s, {comp['surface_err_mm_uncompensated']:.4f}"
            f" mm, {comp['bias_mm_uncompensated']:+.4f} mm"
        )
    refined: dict = {}
    if (args.rows, args.cols) == (20, 25):
        refined = refine_vs_grid(latest, t_def, args.refine_tol, args.refine_budget)
        print(
            f"refined (20 x 7 at 6 x 24 mm, --refine {args.refine_tol:g}, --budget"
            f" {args.refine_budget}): {refined['refine_points']} points, arm"
            f" {refined['refine_arm_s']:.1f} s ({refined['refine_arm_time_ratio']:.2f} of the"
            f" grid's); placed Chamfer {refined['chamfer_refine_placed_mm']:.4f} mm against the"
            f" grid's {refined['chamfer_grid_placed_mm']:.4f} mm"
            f" ({refined['refine_chamfer_ratio']:.3f}x); the 20 x 7 grid alone: arm"
            f" {refined['start_grid_arm_s']:.1f} s,"
            f" {refined['chamfer_start_grid_placed_mm']:.4f} mm"
        )
    print(
        json.dumps(
            {
                "scan_sim_s_naive": round(t_naive, 2),
                "scan_sim_s_default": round(t_def, 2),
                "scan_sim_s_lower_bound": round(t_lb, 2),
                "scan_sim_s_lower_bound_no_accel": round(t_lb_loose, 2),
                "wall_s_default": round(w_def, 2),
                "wall_s_naive": round(w_naive, 2),
                "points": len(pts),
                **(
                    {
                        "scan_sim_s_compensated": comp["arm_s_compensated"],
                        "surface_err_mm_compensated": comp["surface_err_mm_compensated"],
                        "surface_err_mm_default": comp["surface_err_mm_double"],
                        "surface_err_mm_double": comp["surface_err_mm_double"],
                        "surface_err_mm_uncompensated": comp["surface_err_mm_uncompensated"],
                        "bias_mm_compensated": comp["bias_mm_compensated"],
                        "bias_mm_uncompensated": comp["bias_mm_uncompensated"],
                        "scan_sim_s_double_realistic": comp["arm_s_double"],
                    }
                    if comp
                    else {}
                ),
                **refined,
            }
        )
    )


if __name__ == "__main__":
    main()
