"""Benchmark: how long a user waits for the quick commands, each a fresh process.

Runs ``aracmm --help``, ``aracmm fk 0 -90 1.05 0 0 0`` and ``aracmm status`` (on the simulator,
its default world) as subprocesses of this interpreter (``python -m aracmm``), several times
each after one warm-up run, and takes the median wall time of each. Python writes its bytecode
caches as an installed package would (``PYTHONDONTWRITEBYTECODE`` is removed from the
environment, and the warm-up run writes them), so the figure is what a user sees from the
second run on. ``cli_start_s`` is the slowest of the three medians.

Prints one line per command, then one JSON line.

    python benchmarks/bench_startup.py [--runs 7]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time

COMMANDS = {
    "help": ["--help"],
    "fk": ["fk", "0", "-90", "1.05", "0", "0", "0"],
    "status": ["status"],
}


def once(argv: list[str], env: dict[str, str]) -> float:
    """Wall time (s) of one process ``argv``."""
    t0 = time.perf_counter()
    subprocess.run(
        argv,
        env=env,
        check=True,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    return time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=7, help="timed runs of each command")
    args = ap.parse_args()
    env = {k: v for k, v in os.environ.items() if k != "PYTHONDONTWRITEBYTECODE"}
    env.pop("ARACMM_PORT", None)  # status on the simulator
    bare = statistics.median([once([sys.executable, "-c", "pass"], env) for _ in range(3)])
    out: dict[str, float] = {}
    for key, cmd in COMMANDS.items():
        argv = [sys.executable, "-m", "aracmm", *cmd]
        once(argv, env)  # warm-up: bytecode caches
        times = [once(argv, env) for _ in range(args.runs)]
        out[key] = statistics.median(times)
        print(
            f"aracmm {' '.join(cmd):<28} median {out[key]:.3f} s"
            f" (min {min(times):.3f}, max {max(times):.3f}, {args.runs} runs)"
        )
    print(f"python -c pass (the interpreter alone)  median {bare:.3f} s")
    print(
        json.dumps(
            {
                "cli_start_s": round(max(out.values()), 3),
                "cli_help_s": round(out["help"], 3),
                "cli_fk_s": round(out["fk"], 3),
                "cli_status_s": round(out["status"], 3),
                "python_bare_s": round(bare, 3),
                "runs": args.runs,
            }
        )
    )


if __name__ == "__main__":
    main()
