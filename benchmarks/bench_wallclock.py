"""Wall-clock figures that used to be assertions inside tests (issue 22 moved them here: on a
shared, loaded machine a test must not depend on how fast it runs).

- ``pack_us_per_segment``: :func:`aracmm.link.protocol.pack_segments` plus encoding, per
  segment, for a 100,000-segment plan of 4-segment frames (was test_protocol.py: < 20 us);
- ``sim_speedup``: simulated seconds per wall-clock second of the in-process simulated board
  running a 500-segment plan of 20 ms segments (was test_sim_board.py: > 5);
- ``pty_open_s``: opening an ``Arm`` on the simulator's pseudo-terminal through ``spy://``
  (no BOOT wait on a pty; was test_sim_board.py: < 2 s);
- ``singular_line_s``: planning the 12 mm line at the wrist's singular height whose probe spin
  follows the azimuth (test_motion.py; was: < 20 s).

Run: ``python benchmarks/bench_wallclock.py``; medians of ``--repeat`` runs (default 3); the
last line is JSON.
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from aracmm import kinematics as K
from aracmm import motion
from aracmm import transforms as tf
from aracmm.config import load_model
from aracmm.link import protocol as P
from aracmm.link.arm import Arm
from aracmm.sim.port import make_link, parse_sim_url, register


def median_of(fn: Callable[[], float], repeat: int) -> float:
    return statistics.median(fn() for _ in range(repeat))


def pack_us_per_segment(n: int = 100_000) -> float:
    steps = np.random.default_rng(6).integers(-20, 21, (n, 6))
    t = time.perf_counter()
    frames = P.pack_segments(0, steps, 5000, P.SegFlags.CHAIN)
    [P.encode(f, i & 0xFF) for i, f in enumerate(frames)]
    return (time.perf_counter() - t) / n * 1e6


def sim_speedup(n: int = 500) -> float:
    arm = Arm("sim://?world=table")
    try:
        arm.enable()
        arm.home()
        board = arm.port.board  # type: ignore[attr-defined]
        steps = np.tile([[7, 3, -5, 0, 2, -1]], (n, 1))
        plan = motion.SegmentPlan(arm.position(), steps, np.full(n, 20_000), np.zeros(n, np.uint8))
        t0, w0 = board.stats.sim_time_us, time.perf_counter()
        arm.run(plan)
        wall = time.perf_counter() - w0
        return (board.stats.sim_time_us - t0) * 1e-6 / wall
    finally:
        arm.close()


def pty_open_s() -> float:
    from aracmm.sim.pty import PtyServer

    with tempfile.TemporaryDirectory() as tmp:
        trace = Path(tmp) / "spy.txt"
        with PtyServer(make_link(parse_sim_url("sim://table"))) as server:
            t0 = time.perf_counter()
            with Arm(f"spy://{server.path}?file={trace}") as arm:
                arm.status()
            return time.perf_counter() - t0


def singular_line_s() -> float:
    model = load_model()
    kin = model.kinematics
    j = model.joints
    a1, d1, a2, d4, d6 = j[0].a_mm, j[0].d_mm, j[1].a_mm, abs(j[3].d_mm), abs(j[5].d_mm)
    z = d1 + math.sqrt(a2**2 - (300.0 - a1) ** 2) - d4 - d6 - model.probe.length_mm
    down = np.array([0.0, 0.0, -1.0])
    start = tf.approach_poses(np.array([[294.0, -60.0, z]]), down)[0]
    target = tf.approach_poses(np.array([[306.0, -60.0, z]]), down)[0]
    q0 = K.ik(kin, start[None]).joints[0]
    t0 = time.perf_counter()
    motion.plan_line(model, q0, target, speed_mm_s=60.0)
    return time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--repeat", type=int, default=3)
    a = ap.parse_args()
    register()
    out = {
        "pack_us_per_segment": round(median_of(pack_us_per_segment, a.repeat), 3),
        "sim_speedup": round(median_of(sim_speedup, a.repeat), 1),
        "pty_open_s": round(median_of(pty_open_s, a.repeat), 3),
        "singular_line_s": round(median_of(singular_line_s, a.repeat), 3),
    }
    print(f"pack + encode: {out['pack_us_per_segment']:.2f} us per segment")
    print(f"simulated board: {out['sim_speedup']:.0f} x real time")
    print(f"Arm on a pty (spy://): opened in {out['pty_open_s']:.3f} s")
    print(f"singular-height line planned in {out['singular_line_s']:.3f} s")
    print(json.dumps(out))


if __name__ == "__main__":
    main()
