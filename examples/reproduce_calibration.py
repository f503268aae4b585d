"""What the kinematic calibration buys, on the simulator's arms: the ball bar, the placed wing
and single-point articulation, each measured with the nominal model, with the calibrated one
after a homing the calibration did not see, and with the calibrated one re-referenced on the
reference sphere after that homing (``aracmm home --rezero``).

For each seed: ``aracmm calibrate`` on the calibration world (its homing: ``homing_seed =
seed``); then every measurement after a homing of its own (``homing_seed = 1000 + seed``, the
same homing for the re-reference and the measurements that follow it, as on one connection to a
real board). Everything runs through the command line, as a user would.

Run:  python examples/reproduce_calibration.py [--preset realistic|as-built] [--seeds N]
      [--first-seed S] [--jobs J] [--quick] [--out DIR] [--docs] [--vernier]
      [--reuse] [--models nominal,calibrated,rezeroed] [--measure bar,wing,point,block]
``--vernier``: the ball bar's and the point test's measuring touches are vernier touches (the
block's always are). ``--reuse``: the arms calibrated and re-referenced in ``--out`` before
are measured again, nothing calibrated anew.
The table is written to OUT/calibration_results.md (and OUT/calibration_results.json); only with
``--docs`` also to docs/calibration_results.md (the published figures).
"""

from __future__ import annotations

import argparse
import json
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
import tomllib
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from reproduce_paper import BAR_POSITIONS, GRID, POINTS, QUICK_GRID, TO_MODEL, WING  # examples/

ROOT = Path(__file__).resolve().parent.parent
PLAN = ROOT / "examples" / "calibration" / "plan.toml"
BLOCK_PLAN = ROOT / "examples" / "align" / "block_642.toml"
#: The corners of configs/sim/block.toml's block, 80 x 50 x 40 mm (part frame, mm).
BLOCK_CORNERS = [[x, y, z] for x in (0.0, 80.0) for y in (0.0, 50.0) for z in (0.0, 40.0)]
POINT_300 = POINTS[300]  # configs/sim/points.toml
MODELS = ("nominal", "calibrated", "rezeroed")
MEASUREMENTS = ("bar", "wing", "point", "block")


def aracmm(*args: Any) -> dict[str, Any]:
    cmd = [sys.executable, "-m", "aracmm", *map(str, args), "--json"]
    r = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT)
    if r.returncode != 0:
        raise RuntimeError(f"{' '.join(map(str, args))}: {r.stderr.strip().splitlines()[-1:]}")
    return dict(json.loads(r.stdout))


def port(world: str, preset: str, seed: int, homing: int) -> str:
    return f"sim://?world={world}&errors={preset}&seed={seed}&homing_seed={homing}"


def findable_positions(out: Path) -> Path:
    """The ball bar's positions (BAR_POSITIONS) that ``--find`` can measure, as a CSV in
    ``out``: its searches wait farther out, and position 1, low and near the base, then needs
    J3 past its limit."""
    from aracmm.config import load_model
    from aracmm.metrology import format_bar_positions
    from aracmm.procedures.volumetric import VolumetricSettings, measurable_positions

    p = out / "positions_findable.csv"
    if not p.exists():
        model = load_model(ROOT / "aracmm" / "data" / "ar3.toml")
        s = VolumetricSettings.from_file(
            model, str(BAR_POSITIONS), length_mm=200.0, diameter_mm=15.0, mpe_mm=0.5,
            tip_radius_mm=model.probe.effective_tip_radius_mm, find=True,
        )  # fmt: skip
        p.write_text(format_bar_positions(s.bars[measurable_positions(s)]))
    return p


def block_plan(out: Path) -> Path:
    """examples/align/block_642.toml with vernier touches (docs/alignment.md)."""
    p = out / "block_642_vernier.toml"
    if not p.exists():
        p.write_text("vernier = true\n" + BLOCK_PLAN.read_text())
    return p


def block_corners_mm(frame: dict[str, Any]) -> float:
    """How far the fitted part frame puts the block's corners from where they are (mm, the
    largest of the eight): the world's true placement against ``part_T_base``."""
    import numpy as np

    from aracmm import transforms as tf
    from aracmm.compare import datum as D
    from aracmm.config import data_path

    world = tomllib.loads(data_path("sim", "block.toml").read_text())["object"][0]
    base_t_part = tf.pose(
        np.array(world["position_mm"], dtype=float), np.radians(world["rotation_deg"])
    )[0]
    fitted = np.array(frame["part_T_base"], dtype=float)
    return float(D.pose_error(fitted, D.invert(base_t_part), BLOCK_CORNERS).max())


def measure_block(cfg: Path, preset: str, seed: int, homing: int, out: Path) -> dict[str, Any]:
    """The 3-2-1 alignment of the simulator's block (6-4-2 touches, vernier) with ``cfg``."""
    frame = out / f"block_{cfg.stem}.frame.json"
    try:
        d = aracmm("align", block_plan(out), "-o", frame, "--force", "--config", cfg,
                   "--port", port("block", preset, seed, homing))  # fmt: skip
        return {"block_corners_mm": block_corners_mm(d)}
    except RuntimeError as exc:
        return {"block_error": str(exc)}


@dataclass(frozen=True)
class Run:
    """What to run: the preset, the wing's grid, the point test's configurations, whether the
    ball bar's and the point test's touches are vernier touches, whether calibrations (and
    re-references) already in the folder are reused, with which models and what is measured."""

    preset: str
    grid: list[str]
    n_configs: int
    vernier: bool = False
    reuse: bool = False
    models: tuple[str, ...] = MODELS
    measure: tuple[str, ...] = MEASUREMENTS


def measure(cfg: Path, seed: int, homing: int, out: Path, run: Run) -> dict[str, Any]:
    """Ball bar max |e|, placed wing Chamfer distance, L_Dia at 300 mm (and the point test's
    largest deviation from the mean), the 3-2-1 block's corners, with config ``cfg`` (those of
    ``run.measure``)."""
    res: dict[str, Any] = {}
    preset = run.preset
    # an as-built arm is millimetres off its nominal model: find each sphere first, on the
    # positions whose finding searches the arm reaches
    touch = (["--find"] if preset == "as-built" else []) + (["--vernier"] if run.vernier else [])
    if "bar" in run.measure:
        positions = findable_positions(out) if preset == "as-built" else BAR_POSITIONS
        try:
            bar = aracmm("asme-test", "volumetric", "--positions", positions, "--length", "200",
                         "--diameter", "15", "--mpe", "0.5", "--config", cfg, *touch,
                         "--port", port("ballbar", preset, seed, homing))  # fmt: skip
            res["ballbar_max_e_mm"] = bar["max_abs_error"]
        except RuntimeError as exc:
            res["ballbar_error"] = str(exc)
    if "wing" in run.measure:
        stem = out / f"wing_{cfg.stem}"
        for old in out.glob(f"{stem.name}.*"):
            old.unlink()
        try:
            aracmm("scan", *run.grid, "-o", f"{stem}.stl", "--config", cfg,
                   "--port", port("wing", preset, seed, homing))  # fmt: skip
            cd = aracmm("chamfer", f"{stem}.stl", WING, TO_MODEL, "--mode", "exact")
            res["wing_cd_mm"] = cd["chamfer"]
        except RuntimeError as exc:
            res["wing_error"] = str(exc)
    if "point" in run.measure:
        try:
            pt = aracmm("asme-test", "point", *POINT_300, "--configs", str(run.n_configs),
                        *touch, "--config", cfg,
                        "--port", port("points", preset, seed, homing))  # fmt: skip
            res["l_dia_300_mm"] = pt["l_dia"]
            res["point_max_dev_mm"] = pt["max_deviation"]
        except RuntimeError as exc:
            res["point_error"] = str(exc)
    if "block" in run.measure:
        res.update(measure_block(cfg, preset, seed, homing, out))
    return res


def one_seed(seed: int, out: Path, run: Run) -> dict[str, Any]:
    """One arm: calibrated (or reused), measured; its row also kept as the seed folder's
    ``row.json``, whatever happens to the other arms."""
    row = _one_seed(seed, out, run)
    (out / f"{run.preset}_seed{seed}" / "row.json").write_text(json.dumps(row, indent=1))
    return row


def _one_seed(seed: int, out: Path, run: Run) -> dict[str, Any]:
    preset = run.preset
    folder = out / f"{preset}_seed{seed}"
    folder.mkdir(parents=True, exist_ok=True)
    nominal = folder / "nominal.toml"
    shutil.copy(ROOT / "aracmm" / "data" / "ar3.toml", nominal)
    calibrated = folder / "calibrated.toml"
    rezeroed = folder / "rezeroed.toml"
    row: dict[str, Any] = {"seed": seed}
    homing = 1000 + seed
    if run.reuse and rezeroed.exists() and "[calibration]" in calibrated.read_text():
        row["reused"] = True  # as calibrated and re-referenced before, with the same seeds
        for m, cfg in zip(MODELS, (nominal, calibrated, rezeroed), strict=True):
            if m in run.models:
                row[m] = measure(cfg, seed, homing, folder, run)
        return row
    shutil.copy(nominal, calibrated)
    journal = folder / "calibration.journal.jsonl"
    journal.unlink(missing_ok=True)
    t0 = time.perf_counter()
    extra = ["--find"] if preset == "as-built" else []
    try:
        cal = aracmm("calibrate", "--plan", PLAN, "--config", calibrated, "--write",
                     "--journal", journal, *extra,
                     "--port", port("calibration", preset, seed, seed))  # fmt: skip
        row["calibration"] = {
            "heldout_rms_mm": cal["heldout_calibrated"]["rms_mm"],
            "arm_time_s": cal["arm_time_s"],
            "wall_s": round(time.perf_counter() - t0, 1),
        }
    except RuntimeError as exc:
        row["calibration_error"] = str(exc)
    if "nominal" in run.models:
        row["nominal"] = measure(nominal, seed, homing, folder, run)
    if "calibration_error" in row:
        return row
    if "calibrated" in run.models:
        row["calibrated"] = measure(calibrated, seed, homing, folder, run)
    shutil.copy(calibrated, rezeroed)
    rz = aracmm("home", "--rezero", "--config", rezeroed,
                "--port", port("calibration", preset, seed, homing))  # fmt: skip
    row["rezero_arm_time_s"] = rz["rezero"]["arm_time_s"]
    if "rezeroed" in run.models:
        row["rezeroed"] = measure(rezeroed, seed, homing, folder, run)
    return row


#: Each figure's key and the key of the error that stands in its place when it failed.
ERRORS = {"ballbar_max_e_mm": "ballbar_error", "wing_cd_mm": "wing_error",
          "l_dia_300_mm": "point_error", "block_corners_mm": "block_error"}  # fmt: skip


def _cell(row: dict[str, Any], model: str, key: str) -> str:
    got = row.get(model, {})
    v = got.get(key)
    if v is not None:
        return f"{v:.3f}"
    return "failed" if ERRORS[key] in got or "calibration_error" in row else "-"


def report(rows: list[dict[str, Any]], preset: str, quick: bool, vernier: bool = False) -> str:
    keys = (("ballbar_max_e_mm", "ball bar max \\|e\\|"), ("wing_cd_mm", "placed wing CD"),
            ("l_dia_300_mm", "L_Dia at 300 mm"),
            ("block_corners_mm", "3-2-1 block corners"))  # fmt: skip
    lines = [
        f"# Calibration on the simulator: the {preset} arms",
        "",
        "Generated by `python examples/reproduce_calibration.py --preset"
        f" {preset}{' --quick' if quick else ''}{' --vernier' if vernier else ''}`"
        " (docs/calibration.md explains the method). Each"
        " arm is calibrated once (`aracmm calibrate`, examples/calibration/plan.toml), then"
        " measured after a homing of its own with the nominal model, the calibrated model"
        " (no re-reference) and the calibrated model re-referenced after that homing"
        " (`aracmm home --rezero`). Figures in mm.",
        "",
        "| seed | " + " | ".join(f"{name}: {m}" for _, name in keys for m in MODELS) + " |",
        "|---|" + "---|" * (len(keys) * len(MODELS)),
    ]
    for r in rows:
        cells = [_cell(r, m, k) for k, _ in keys for m in MODELS]
        lines.append(f"| {r['seed']} | " + " | ".join(cells) + " |")
    summary = []
    for k, _ in keys:
        for m in MODELS:
            v = [r[m][k] for r in rows if k in r.get(m, {})]
            summary.append(f"{max(v):.3f} / {statistics.mean(v):.3f}" if v else "-")
    lines.append("| max / mean | " + " | ".join(summary) + " |")
    within = []  # issue 18: the 3-2-1 within twice the arm's single-point figure
    for m in MODELS:
        got = [r.get(m, {}) for r in rows]
        pairs = [
            (g["block_corners_mm"], g["point_max_dev_mm"])
            for g in got
            if "block_corners_mm" in g and "point_max_dev_mm" in g
        ]
        if pairs:
            ok = sum(c <= 2.0 * d for c, d in pairs)
            worst = max(c / (2.0 * d) for c, d in pairs)
            within.append(f"{m} {ok} of {len(pairs)} (worst {worst:.2f} of it)")
    if within:
        lines += [
            "",
            "3-2-1 block corners within twice the point test's largest deviation from the mean"
            " (the same homing): " + "; ".join(within) + ".",
        ]
    cal = [r["calibration"] for r in rows if "calibration" in r]
    rz = [r["rezero_arm_time_s"] for r in rows if "rezero_arm_time_s" in r]
    if cal:
        lines += [
            "",
            f"Calibration: {len(cal)} of {len(rows)} arms; arm time"
            f" {statistics.median(c['arm_time_s'] for c in cal):.0f} s (median), wall time"
            f" {statistics.median(c['wall_s'] for c in cal):.0f} s (median, this machine)"
            + (f"; re-reference arm time {statistics.median(rz):.0f} s." if rz else "."),
        ]
    failed = [
        f"seed {r['seed']}: {r['calibration_error']}" for r in rows if "calibration_error" in r
    ]
    if failed:
        lines += ["", "Calibrations that refused: " + "; ".join(failed)]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", default="realistic", choices=("realistic", "as-built"))
    ap.add_argument("--seeds", type=int, default=10, help="how many arms (seeds)")
    ap.add_argument("--first-seed", type=int, default=1, help="the first seed (default 1)")
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--quick", action="store_true", help="a smaller wing grid, 3 configurations")
    ap.add_argument("--out", type=Path, default=None, help="folder for the files (default: temp)")
    ap.add_argument("--docs", action="store_true", help="also write docs/calibration_results.md")
    ap.add_argument("--vernier", action="store_true",
                    help="vernier touches for the ball bar and the point test")  # fmt: skip
    ap.add_argument("--reuse", action="store_true",
                    help="use the calibrations and re-references already in --out")  # fmt: skip
    ap.add_argument("--models", default=",".join(MODELS), help="which models to measure with")
    ap.add_argument("--measure", default=",".join(MEASUREMENTS), help="which measurements")
    a = ap.parse_args(argv)
    models = tuple(m.strip() for m in a.models.split(","))
    what = tuple(m.strip() for m in a.measure.split(","))
    if not set(models) <= set(MODELS) or not set(what) <= set(MEASUREMENTS):
        ap.error(f"--models: of {', '.join(MODELS)}; --measure: of {', '.join(MEASUREMENTS)}")
    out = a.out or Path(tempfile.mkdtemp(prefix="aracmm_calibration_"))
    out.mkdir(parents=True, exist_ok=True)
    grid, n_configs = (QUICK_GRID, 3) if a.quick else (GRID, 8)
    run = Run(a.preset, grid, n_configs, a.vernier, a.reuse, models, what)
    seeds = list(range(a.first_seed, a.first_seed + a.seeds))
    with ThreadPoolExecutor(max_workers=max(1, a.jobs)) as pool:
        rows = list(pool.map(lambda s: one_seed(s, out, run), seeds))
    text = report(rows, a.preset, a.quick, a.vernier)
    suffix = "" if a.preset == "realistic" else "_asbuilt"
    (out / f"calibration_results{suffix}.json").write_text(json.dumps(rows, indent=1))
    (out / f"calibration_results{suffix}.md").write_text(text)
    if a.docs:
        (ROOT / "docs" / f"calibration_results{suffix}.md").write_text(text)
    print(text)
    print(f"files in {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
