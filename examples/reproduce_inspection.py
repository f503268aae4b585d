"""The test part inspected on the simulator's arms (docs/inspection.md, "Measured"): the ideal
arm, and realistic arms with the nominal model, with the tip qualified, and calibrated
(re-referenced after the homing of the measurements).

For each realistic seed, every measurement runs after one homing (``homing_seed = 1000 +
seed``) as on one connection to a real board: ``aracmm qualify`` on the reference sphere (a
copy of the model with the qualified tip), ``aracmm calibrate`` on the calibration world (its
own homing) and ``aracmm home --rezero``, then for each model ``aracmm align`` on the part and
``aracmm inspect`` with the example plan. Everything runs through the command line.

Run:  python examples/reproduce_inspection.py [--seeds N] [--first-seed S] [--no-calibrate]
      [--out DIR]
The table is printed and written to OUT/inspection_results.md and .json.
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
PART = ROOT / "configs" / "sim" / "meshes" / "inspection_part.stl"
PLAN = ROOT / "examples" / "inspect" / "part.toml"
ALIGN = ROOT / "examples" / "inspect" / "part_321.toml"
CAL_PLAN = ROOT / "examples" / "calibration" / "plan.toml"
#: (feature, quantity) -> column; the deviation from nominal (position: the measured offset)
COLUMNS = {
    ("hole", "diameter"): "hole Ø",
    ("hole", "position"): "hole pos.",
    ("boss", "diameter"): "boss Ø",
    ("step-height", "step"): "step",
    ("pocket-depth", "step"): "pocket depth",
    ("hole-to-boss", "distance"): "hole-boss",
    ("slant-angle", "angle"): "slant (deg)",
}


def aracmm(*args: Any, cwd: Path) -> dict[str, Any]:
    cmd = [sys.executable, "-m", "aracmm", *map(str, args), "--json"]
    r = subprocess.run(cmd, capture_output=True, text=True, cwd=cwd)
    if r.returncode != 0:
        last = (r.stderr.strip().splitlines() or ["?"])[-1]
        raise RuntimeError(f"aracmm {args[0]}: {last}")
    return dict(json.loads(r.stdout))


def port(world: str, preset: str, seed: int, homing: int) -> str:
    return f"sim://?world={world}&errors={preset}&seed={seed}&homing_seed={homing}"


def inspect(cfg: Path, sim: str, folder: Path, tag: str) -> dict[str, Any]:
    """Align the part and inspect it: the features' deviations and the points' figures."""
    frame = folder / f"{tag}.frame.json"
    aracmm("align", ALIGN, "-o", frame, "--force", "--config", cfg, "--port", sim, cwd=folder)
    out = aracmm("inspect", PART, "--part-frame", frame, "--plan", PLAN, "-o", folder / tag,
                 "--force", "--config", cfg, "--port", sim, cwd=folder)  # fmt: skip
    row: dict[str, Any] = {}
    for f in out["features"]:
        key = (f["name"], f["quantity"])
        if key in COLUMNS and f["measured"] is not None:
            row[COLUMNS[key]] = f["measured"] if f["quantity"] == "position" else f["deviation"]
    devs = [abs(p["deviation_mm"]) for p in out["points"] if p["deviation_mm"] is not None]
    row["max |point|"] = max(devs) if devs else None
    row["out"] = out["summary"]["out"]
    return row


def one_seed(seed: int, out: Path, calibrate: bool) -> dict[str, dict[str, Any]]:
    folder = out / f"seed{seed}"
    folder.mkdir(parents=True, exist_ok=True)
    homing = 1000 + seed
    nominal = folder / "nominal.toml"
    shutil.copy(ROOT / "aracmm" / "data" / "ar3.toml", nominal)
    rows: dict[str, dict[str, Any]] = {}
    part = port("part", "realistic", seed, homing)
    rows["nominal"] = inspect(nominal, part, folder, "nominal")
    qualified = folder / "qualified.toml"
    shutil.copy(nominal, qualified)
    aracmm("qualify", "--center", 300, 0, 60, "--diameter", 25, "--config", qualified,
           "--port", port("sphere", "realistic", seed, homing), cwd=folder)  # fmt: skip
    rows["qualified"] = inspect(qualified, part, folder, "qualified")
    if calibrate:
        cal = folder / "calibrated.toml"
        shutil.copy(nominal, cal)
        journal = folder / "calibration.journal.jsonl"
        journal.unlink(missing_ok=True)
        sim = port("calibration", "realistic", seed, seed)
        aracmm("calibrate", "--plan", CAL_PLAN, "--config", cal, "--write", "--journal",
               journal, "--port", sim, cwd=folder)  # fmt: skip
        aracmm("home", "--rezero", "--config", cal,
               "--port", port("calibration", "realistic", seed, homing), cwd=folder)  # fmt: skip
        rows["calibrated + re-referenced"] = inspect(cal, part, folder, "calibrated")
    return rows


def _fmt(v: Any) -> str:
    return "-" if v is None else f"{v:+.3f}" if isinstance(v, float) else str(v)


def table(results: dict[str, dict[str, dict[str, Any]]]) -> str:
    cols = [*COLUMNS.values(), "max |point|", "out"]
    lines = [
        "| arm | model | " + " | ".join(cols) + " |",
        "|---|---|" + "---|" * len(cols),
    ]
    for arm, rows in results.items():
        for model, row in rows.items():
            lines.append(
                f"| {arm} | {model} | " + " | ".join(_fmt(row.get(c)) for c in cols) + " |"
            )
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", type=int, default=3, help="realistic arms (default 3)")
    ap.add_argument("--first-seed", type=int, default=1)
    ap.add_argument("--no-calibrate", action="store_true", help="skip the calibration (minutes)")
    ap.add_argument("--out", type=Path, default=None, help="folder (default: a temporary one)")
    a = ap.parse_args(argv)
    out = a.out or Path(tempfile.mkdtemp(prefix="aracmm-inspection-"))
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    results: dict[str, dict[str, dict[str, Any]]] = {}
    ideal = out / "ideal"
    ideal.mkdir(exist_ok=True)
    cfg = ideal / "nominal.toml"
    shutil.copy(ROOT / "aracmm" / "data" / "ar3.toml", cfg)
    results["ideal"] = {"nominal": inspect(cfg, "sim://?world=part&errors=ideal", ideal, "ideal")}
    for seed in range(a.first_seed, a.first_seed + a.seeds):
        try:
            results[f"realistic seed {seed}"] = one_seed(seed, out, not a.no_calibrate)
        except RuntimeError as exc:
            print(f"seed {seed}: {exc}", file=sys.stderr)
            results[f"realistic seed {seed}"] = {"failed": {"out": str(exc)}}
    text = table(results)
    (out / "inspection_results.md").write_text(text, encoding="utf-8")
    (out / "inspection_results.json").write_text(json.dumps(results, indent=1), encoding="utf-8")
    print(text)
    print(f"{out}; {time.perf_counter() - t0:.0f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
