"""Link benchmark: simulated probe moves per wall-clock second, host CPU time per segment, and
encoded bytes per segment.

- ``sim_probes_per_s``: probe cycles (a 10 mm approach line, the probing line at 5 mm/s into the
  table until contact, the retract) per wall-clock second, through ``sim://`` in-process, host
  and simulated board together; the planning of the lines is not counted (it is the motion
  module's, reported separately).
- ``host_us_per_segment``: CPU time of the host thread alone per streamed segment (the board
  runs in the pty server's thread, so ``time.thread_time`` of the host thread excludes it),
  for a 2,000-segment plan of 10 ms segments.
- ``bytes_per_segment``: bytes the host wrote during that plan per segment (SEGMENTS frames,
  escapes and everything else), against 17.25 for four segments per frame (docs/protocol.md
  section 15).

Run: ``python benchmarks/bench_link.py``; the last line is JSON.
"""

from __future__ import annotations

import json
import time

import numpy as np
import serial

from aracmm import kinematics as K
from aracmm import motion
from aracmm import transforms as tf
from aracmm.link.arm import Arm
from aracmm.sim.port import make_link, parse_sim_url, register
from aracmm.sim.pty import PtyServer

DOWN = np.array([0.0, 0.0, -1.0])


def pose(p):
    return tf.approach_poses(np.asarray(p, float)[None], DOWN[None])[0]


def ready(arm: Arm) -> None:
    arm.enable()
    arm.home()
    r = K.ik(arm.kin, pose((300.0, 0.0, 20.0))[None], near=arm.kin.q_rest)
    arm.run(motion.plan_joint_move(arm.model, arm.joints_rad(), r.joints[0]))


def bench_probes(n: int = 30) -> tuple[float, float, int]:
    register()  # pyserial learns sim://
    arm = Arm("sim://?world=table")
    ready(arm)
    link_s = plan_s = 0.0
    segs = 0
    for _ in range(n):
        t0 = time.perf_counter()
        down = motion.plan_line(arm.model, arm.joints_rad(), pose((300, 0, 10.0)))
        t1 = time.perf_counter()
        arm.run(down)
        t2 = time.perf_counter()
        probe = motion.plan_line(
            arm.model, arm.joints_rad(), pose((300, 0, -4.0)), probe=True, speed_mm_s=5.0
        )
        t3 = time.perf_counter()
        arm.probe(probe)
        t4 = time.perf_counter()
        up = motion.plan_line(arm.model, arm.joints_rad(), pose((300, 0, 20.0)))
        t5 = time.perf_counter()
        arm.run(up)
        t6 = time.perf_counter()
        link_s += (t2 - t1) + (t4 - t3) + (t6 - t5)
        plan_s += (t1 - t0) + (t3 - t2) + (t5 - t4)
        segs += down.n_segments + probe.n_segments + up.n_segments
    arm.close()
    return n / link_s, plan_s / n, segs // n


def bench_stream(n: int = 2000) -> tuple[float, float, float]:
    link = make_link(parse_sim_url("sim://?world=table"))
    server = PtyServer(link)
    path = server.start()
    port = serial.Serial(path, 115200, timeout=0.01)
    arm = Arm(port)
    ready(arm)
    rng = np.random.default_rng(0)
    steps = rng.integers(-8, 9, (n, 6))
    plan = motion.SegmentPlan(arm.position(), steps, np.full(n, 10_000), np.zeros(n, np.uint8))
    b0 = arm.stats.bytes_sent
    c0 = time.thread_time()
    w0 = time.perf_counter()
    arm.run(plan)
    wall = time.perf_counter() - w0
    cpu = time.thread_time() - c0
    bytes_per_seg = (arm.stats.bytes_sent - b0) / n
    arm.close()
    server.stop()
    return cpu / n * 1e6, bytes_per_seg, n / wall


def main() -> None:
    probes_per_s, plan_s, segs = bench_probes()
    us_per_seg, bytes_per_seg, segs_per_s = bench_stream()
    print(f"probe cycles (approach, probe, retract; {segs} segments each), sim:// in-process:")
    print(f"  {probes_per_s:8.1f} probe moves per wall-clock second (link + simulated board)")
    print(f"  {plan_s * 1e3:8.1f} ms planning per cycle (motion.plan_line, not counted above)")
    print("streaming 2,000 segments of 10 ms over a pseudo-terminal (pyserial Serial):")
    print(f"  {us_per_seg:8.1f} us host CPU per segment (host thread only)")
    print(f"  {bytes_per_seg:8.2f} bytes written per segment (4 per frame: 17.25 nominal)")
    print(f"  {segs_per_s:8.0f} segments per wall-clock second (simulated time runs ahead)")
    print(
        json.dumps(
            {
                "sim_probes_per_s": round(probes_per_s, 2),
                "host_us_per_segment": round(us_per_seg, 2),
                "bytes_per_segment": round(bytes_per_seg, 3),
            }
        )
    )


if __name__ == "__main__":
    main()
