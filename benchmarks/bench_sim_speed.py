"""Benchmark: the wall time of the default simulated scan (issue 20, part 3), this tree against
another.

Runs the default scan of ``benchmarks/bench_scan.py`` (``sim://?world=wing&errors=ideal``, the
20 x 25 grid at 6 mm from corner (263, -72, 40), default ScanSettings; the timed part is
``run_scan`` alone, as bench_scan's ``wall_s_default``) in a fresh process per run. With
``--before DIR`` the same scan also runs on another tree of the package (``DIR/aracmm``: e.g.
``git archive 73b0e1c | tar -x -C DIR``), run by run in turn with this one, so that the shared
machine's load falls on both alike; both run from an empty directory with ``PYTHONPATH`` naming
their tree. Each run also prints a sha256 of every point's centre and status (``repr`` of the
floats), so that the two trees' scans can be compared as well as timed.

Prints one line per run, the medians, the load average, then one JSON line:
``wall_s_default`` (median, this tree), ``cpu_s_default``, and with ``--before``
``before_wall_s_default``, ``before_cpu_s_default``, ``speedup`` (before / this) and
``same_points`` (whether every run of both trees gave the same digest).

    python benchmarks/bench_sim_speed.py [--runs 3] [--rows 20 --cols 25] [--before DIR]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

#: the child: one default scan, its wall and CPU time and a digest of its points (JSON)
CHILD = r"""
import hashlib, json, sys, tempfile, time
from pathlib import Path
from aracmm.config import load_model
from aracmm.machine import ArmMachine, open_arm
from aracmm.planning import ScanGrid
from aracmm.procedures.scan import Journal, ScanSettings, journal_params, run_scan

rows, cols = int(sys.argv[1]), int(sys.argv[2])
settings = ScanSettings(ScanGrid((263.0, -72.0, 40.0), rows, cols, 6.0, 6.0, max_travel=40.0))
model = load_model()
with tempfile.TemporaryDirectory() as d, open_arm("sim://?world=wing&errors=ideal", model) as arm:
    arm.enable()
    arm.home()
    m = ArmMachine(arm, settings.grid.approach_unit)
    m.travel(settings.grid.starts()[0, 0], settings.travel_speed)
    j = Journal.create(Path(d) / "j.jsonl", journal_params(settings, {}))
    t0, w0, c0 = m.elapsed_s(), time.perf_counter(), time.process_time()
    latest = run_scan(m, settings, j, model.probe.tip_radius_mm)
    wall, cpu, arm_s = time.perf_counter() - w0, time.process_time() - c0, m.elapsed_s() - t0
h = hashlib.sha256()
for p in settings.grid.order():
    r = latest[p]
    c = None if r.centre is None else [repr(float(v)) for v in r.centre]
    h.update(repr((p, c, getattr(r, "status", None))).encode())
print(json.dumps({"wall_s": wall, "cpu_s": cpu, "arm_s": arm_s, "digest": h.hexdigest()}))
"""


def run_once(tree: Path, rows: int, cols: int) -> dict:
    env = dict(os.environ, PYTHONPATH=str(tree))
    env.pop("ARACMM_PORT", None)
    with tempfile.TemporaryDirectory() as cwd:
        out = subprocess.run(
            [sys.executable, "-c", CHILD, str(rows), str(cols)],
            env=env,
            cwd=cwd,
            check=True,
            capture_output=True,
            text=True,
        ).stdout
    return json.loads(out.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--rows", type=int, default=20)
    ap.add_argument("--cols", type=int, default=25)
    ap.add_argument("--before", metavar="DIR", help="also time the package tree DIR/aracmm")
    args = ap.parse_args()
    here = Path(__file__).resolve().parent.parent
    trees = {"this": here}
    if args.before:
        before = Path(args.before).resolve()
        if not (before / "aracmm").is_dir():
            sys.exit(f"bench_sim_speed: {before} has no aracmm/ package tree")
        trees["before"] = before
    runs: dict[str, list[dict]] = {k: [] for k in trees}
    for i in range(args.runs):
        for name, tree in trees.items():
            r = run_once(tree, args.rows, args.cols)
            runs[name].append(r)
            print(
                f"run {i + 1} {name:<6} wall {r['wall_s']:6.2f} s  cpu {r['cpu_s']:6.2f} s"
                f"  arm {r['arm_s']:7.1f} s  points {r['digest'][:12]}",
                flush=True,
            )
    load = os.getloadavg()
    out: dict[str, object] = {}
    for name, rs in runs.items():
        prefix = "" if name == "this" else "before_"
        out[f"{prefix}wall_s_default"] = round(statistics.median(r["wall_s"] for r in rs), 2)
        out[f"{prefix}cpu_s_default"] = round(statistics.median(r["cpu_s"] for r in rs), 2)
    if "before" in runs:
        out["speedup"] = round(
            float(out["before_wall_s_default"]) / float(out["wall_s_default"]),  # type: ignore[arg-type]
            2,
        )
        out["speedup_cpu"] = round(
            float(out["before_cpu_s_default"]) / float(out["cpu_s_default"]),  # type: ignore[arg-type]
            2,
        )
        out["same_points"] = len({r["digest"] for rs in runs.values() for r in rs}) == 1
    out["load_avg_1m"] = round(load[0], 2)
    out["grid"] = f"{args.rows}x{args.cols}"
    print(
        f"medians of {args.runs}: "
        + ", ".join(f"{k} {v}" for k, v in out.items() if k not in ("grid", "load_avg_1m"))
        + f"; load average {load[0]:.2f} {load[1]:.2f} {load[2]:.2f}"
    )
    print(json.dumps(out))


if __name__ == "__main__":
    main()
