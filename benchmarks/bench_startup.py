"""Benchmark: how long a user waits for the quick commands, each a fresh process.

Runs ``aracmm --help``, ``aracmm fk 0 -90 1.05 0 0 0`` and ``aracmm status`` (on the simulator,
its default world) as subprocesses of this interpreter (``python -m aracmm``), several times
each after one warm-up run, and takes the median wall time of each. Python writes its bytecode
caches as an installed package would (``PYTHONDONTWRITEBYTECODE`` is removed from the
environment, and the warm-up run writes them), so the figure is what a user sees from the
second run on. ``cli_start_s`` is the slowest of the three medians. Each line also gives the
median CPU time (user + system) of the process, which a busy machine inflates less than the
wall time (a process waiting for a core uses none).

``--before DIR`` also times another tree of the package (``DIR/aracmm``: e.g. an earlier
commit, ``git archive COMMIT aracmm | tar -x -C DIR``), run by run in turn with this one, so
that a shared machine's load falls on both alike; both run from an empty directory with
``PYTHONPATH`` naming their tree (so neither finds a ``./configs`` of a checkout), and the
JSON line gains the before medians (``before_cli_*_s``).

Prints one line per command, then one JSON line.

    python benchmarks/bench_startup.py [--runs 7] [--before DIR]
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

COMMANDS = {
    "help": ["--help"],
    "fk": ["fk", "0", "-90", "1.05", "0", "0", "0"],
    "status": ["status"],
}


def cpu_children() -> float:
    """CPU time (s, user + system) of this process's finished children so far."""
    ru = resource.getrusage(resource.RUSAGE_CHILDREN)
    return ru.ru_utime + ru.ru_stime


def once(argv: list[str], env: dict[str, str], cwd: str | None = None) -> tuple[float, float]:
    """Wall time and CPU time (s) of one process ``argv``."""
    c0 = cpu_children()
    t0 = time.perf_counter()
    subprocess.run(
        argv,
        env=env,
        cwd=cwd,
        check=True,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    return time.perf_counter() - t0, cpu_children() - c0


def line(name: str, cmd: list[str], runs: list[tuple[float, float]]) -> str:
    times = [wall for wall, _ in runs]
    return (
        f"{name:<7}aracmm {' '.join(cmd):<28} median {statistics.median(times):.3f} s"
        f" (min {min(times):.3f}, max {max(times):.3f}, {len(times)} runs),"
        f" cpu {statistics.median(cpu for _, cpu in runs):.3f} s"
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=7, help="timed runs of each command")
    ap.add_argument("--before", metavar="DIR", help="also time the package tree DIR/aracmm")
    args = ap.parse_args()
    env = {k: v for k, v in os.environ.items() if k != "PYTHONDONTWRITEBYTECODE"}
    env.pop("ARACMM_PORT", None)  # status on the simulator
    trees: dict[str, tuple[dict[str, str], str | None]] = {"": (env, None)}
    empty = None
    if args.before:
        if not (Path(args.before) / "aracmm" / "__init__.py").is_file():
            sys.exit(f"bench_startup: {args.before}/aracmm/__init__.py: no package tree there")
        here = str(Path(__file__).resolve().parent.parent)
        empty = tempfile.mkdtemp(prefix="bench_startup_")
        trees = {
            "after": ({**env, "PYTHONPATH": here}, empty),
            "before": ({**env, "PYTHONPATH": str(Path(args.before).resolve())}, empty),
        }
    bare = statistics.median([once([sys.executable, "-c", "pass"], env)[0] for _ in range(3)])
    out: dict[str, dict[str, float]] = {name: {} for name in trees}
    cpu: dict[str, dict[str, float]] = {name: {} for name in trees}
    for key, cmd in COMMANDS.items():
        argv = [sys.executable, "-m", "aracmm", *cmd]
        times: dict[str, list[tuple[float, float]]] = {name: [] for name in trees}
        for tree_env, cwd in trees.values():
            once(argv, tree_env, cwd)  # warm-up: bytecode caches
        for _ in range(args.runs):
            for name, (tree_env, cwd) in trees.items():
                times[name].append(once(argv, tree_env, cwd))
        for name in trees:
            out[name][key] = statistics.median(wall for wall, _ in times[name])
            cpu[name][key] = statistics.median(c for _, c in times[name])
            print(line(name, cmd, times[name]))
    if empty is not None:
        os.rmdir(empty)
    print(f"python -c pass (the interpreter alone)  median {bare:.3f} s")
    tree = "after" if args.before else ""
    now = out[tree]
    result = {
        "cli_start_s": round(max(now.values()), 3),
        "cli_help_s": round(now["help"], 3),
        "cli_fk_s": round(now["fk"], 3),
        "cli_status_s": round(now["status"], 3),
        **{f"cpu_{k}_s": round(v, 3) for k, v in cpu[tree].items()},
    }
    if args.before:
        result.update({f"before_cli_{k}_s": round(v, 3) for k, v in out["before"].items()})
        result.update({f"before_cpu_{k}_s": round(v, 3) for k, v in cpu["before"].items()})
    print(json.dumps({**result, "python_bare_s": round(bare, 3), "runs": args.runs}))


if __name__ == "__main__":
    main()
