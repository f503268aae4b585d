"""Benchmark of the aracmm_mega firmware in simavr (the compiled ATmega2560 binary at 16 MHz).

Measures, all in simulated time (AVR cycles, counted by the rig):

- the highest sustained aggregate step rate with all six joints moving: a firmware build with
  the per-joint rate cap raised to 65,000 steps/s (``-DMAX_STEP_RATE=65000u``, build-bench/) runs
  six-joint segments at rising rates; a rate is sustained when every step arrives and the step
  timeline does not stretch by more than 0.5 % (the step interrupt keeps up);
- segments per second through the link at 115200 baud (4 segments per frame, flow-controlled,
  short segments so that the link, not the motion, is the bottleneck; real-time mode);
- interrupt cycles per step (the step ISR's busy pin, six joints stepping at 20 kHz each, plus
  the ISR entry/exit overhead the pin cannot see);
- cycles from the probe edge to the latch (the latch LED pin), over several probe moves.

Prints the figures, then one JSON line with max_step_rate_hz, segments_per_s,
isr_cycles_per_step, probe_latch_cycles. Run: python benchmarks/bench_firmware.py
"""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "tests"))

from simavr_rig import FIRMWARE_DIR, SimavrBoard, build, tools_missing  # noqa: E402
from test_firmware import Link, make_config, moved, send_segments  # noqa: E402

from aracmm.link import protocol as P  # noqa: E402
from aracmm.link.protocol import SegFlags, State  # noqa: E402

BENCH_ELF = FIRMWARE_DIR / "build-bench" / "aracmm_mega.elf"
#: Cycles of the step ISR outside its busy pin: interrupt response and vector jump (8),
#: 28 pushes and 28 pops (112, SREG and RAMPZ included), their in/out and eor (5), RETI (5).
ISR_HIDDEN_CYCLES = 130


def build_bench() -> Path:
    build()
    r = subprocess.run(
        [
            "make",
            "-C",
            str(FIRMWARE_DIR),
            f"OBJDIR={FIRMWARE_DIR / 'build-bench'}",
            "FW_DEFS=-DMAX_STEP_RATE=65000u",
        ],
        capture_output=True,
        text=True,
        check=False,
    )
    if r.returncode != 0:
        raise SystemExit(f"bench firmware build failed:\n{r.stderr[-2000:]}")
    return BENCH_ELF


def fast_config(rate: int) -> P.BoardConfig:
    cfg = make_config()
    joints = tuple(
        P.JointConfig(
            max_steps=200_000,
            home_steps=0,
            max_rate=rate,
            home_fast_rate=min(rate, 4000),
            home_slow_rate=1000,
            home_backoff=50,
            home_max_travel=30_000,
        )
        for _ in range(6)
    )
    return P.BoardConfig(joints, cfg.global_)


def step_rate_trial(board: SimavrBoard, lk: Link, rate: int, first: int) -> tuple[bool, float]:
    """Six joints at ``rate`` steps/s each for 3 x 40 ms. Returns (sustained, stretch)."""
    dur = 40_000
    d = rate * dur // 1_000_000
    rows = [([d, -d, d, -d, d, -d], dur, SegFlags.CHAIN)] * 2 + [([d, -d, d, -d, d, -d], dur, 0)]
    board.isr_reset()
    before = board.steps()
    send_segments(lk, first, rows)
    lk.wait_state(State.IDLE, timeout=20)
    ok_steps = moved(board, before) == [3 * d, -3 * d, 3 * d, -3 * d, 3 * d, -3 * d]
    st = board.isr_stats()
    ticks = 3 * d
    nominal = (ticks - 1) * 16e6 / rate
    actual = st["last_step"] - st["first_step"]
    stretch = actual / nominal - 1.0
    return ok_steps and abs(stretch) < 0.005, stretch


def bench_step_rate() -> tuple[int, list[tuple[int, float, bool]]]:
    elf = build_bench()
    rows = []
    best = 0
    with SimavrBoard(elf=elf, build_first=False) as board:
        lk = Link(board.port)
        lk.event(P.Boot, timeout=5)
        top = 65_000
        lk.ready(fast_config(top), at=100_000)
        first = 0
        for rate in (10_000, 20_000, 25_000, 30_000, 35_000, 40_000, 45_000, 50_000, 60_000):
            ok, stretch = step_rate_trial(board, lk, rate, first)
            first += 3
            rows.append((rate, stretch, ok))
            if ok:
                best = rate
            else:
                break
        lk.close()
    return 6 * best, rows


def bench_isr() -> dict[str, float]:
    with SimavrBoard() as board:
        lk = Link(board.port)
        lk.event(P.Boot, timeout=5)
        lk.ready()
        board.isr_reset()
        rows = [([1000, -1000, 1000, -1000, 1000, -1000], 50_000, SegFlags.CHAIN)] * 3
        rows.append(([0] * 6, 1000, 0))
        send_segments(lk, 0, rows)
        lk.wait_state(State.IDLE, timeout=20)
        st = board.isr_stats()
        timing = board.timing()
        lk.close()
    per_tick = st["isr_cycles"] / st["isr_count"] + ISR_HIDDEN_CYCLES
    per_step = per_tick * st["isr_count"] / st["steps"]
    return {
        "ticks": st["isr_count"],
        "steps": st["steps"],
        "isr_cycles_per_tick": per_tick,
        "isr_cycles_per_step": per_step,
        "isr_max_busy": st["isr_max"] + ISR_HIDDEN_CYCLES,
        "cpu_load_6x20k": per_tick * 20_000 / 16e6,
        "min_pulse_us": timing["min_pulse"] / 16,
        "min_dir_setup_us": timing["min_dir_setup"] / 16,
    }


#: the 2560's interrupt vectors the firmware uses (rig irq? numbers)
VECTORS = {
    5: "INT4",
    12: "WDT",
    13: "TIMER2_COMPA",
    17: "TIMER1_COMPA",
    18: "TIMER1_COMPB",
    23: "TIMER0_OVF",
    25: "USART0_RX",
    26: "USART0_UDRE",
}
#: a received byte may wait this long in the USART before the next one is lost (2 characters
#: at 115200 baud: the receive buffer and the shift register)
RX_BUDGET_US = 174.0
#: vectors whose flag is raised while masked: their "latency" is not one
MASKED_FLAGS = {"TIMER1_COMPA", "TIMER1_COMPB", "USART0_UDRE"}


def bench_interrupts() -> dict[str, object]:
    """Six joints at 20 kHz each (the cap) for 2 s of 50 ms segments while the host keeps the
    link busy (PINGs back to back): every interrupt's longest run (entry to RETI) and longest
    latency (flag raised to entry), from simavr's interrupt IRQs."""
    with SimavrBoard() as board:
        lk = Link(board.port)
        lk.event(P.Boot, timeout=5)
        lk.ready()
        board.irq_reset()
        n = 40
        row = [1000, -1000, 1000, -1000, 1000, -1000]
        steps = np.array([row if k % 2 == 0 else [-v for v in row] for k in range(n)])
        fl = np.full(n, int(SegFlags.CHAIN))
        fl[-1] = 0
        lk.stream(steps, np.full(n, 50_000), fl)
        k = 0
        while lk.status().status.state == State.RUNNING:
            lk.request(P.Ping(k & 0xFFFFFFFF))
            k += 1
        irq = board.irq_stats()
        lk.close()
    per = {VECTORS.get(v, str(v)): (c, run / 16, lat / 16) for v, (c, run, lat) in irq.items()}
    return {
        "per_vector": per,
        "max_isr_us": max(run for _, run, _ in per.values()),
        "max_rx_latency_us": per.get("USART0_RX", (0, 0.0, 0.0))[2],
        "pings": k,
    }


def bench_probe_latch() -> list[int]:
    out = []
    with SimavrBoard() as board:
        lk = Link(board.port)
        lk.event(P.Boot, timeout=5)
        lk.ready()
        first = 0
        for k, target in enumerate((37, 111, 173, 250, 299)):
            start = board.steps()
            board.latch_reset()
            board.probe_at(1, start[0] + target)
            d = 300 + 17 * k
            rows = [([d, -d // 2, d // 3, 5, -5, 1], 30_000, SegFlags.PROBE)]
            send_segments(lk, first, rows)
            first += 1
            lk.event(P.ProbeEvent, timeout=10)
            edge, latch = board.latch()
            out.append(latch - edge)
            board.set_probe(False)
            time.sleep(0.01)
            lk.ok(P.Clear())
            lk.ok(P.SetPosition(0x3F, (10_000,) * 6))
        lk.close()
    return out


def bench_link() -> tuple[float, float]:
    """Segments per second of simulated time through the 115200 baud link."""
    n = 400
    with SimavrBoard(realtime=True) as board:
        lk = Link(board.port)
        lk.event(P.Boot, timeout=5)
        lk.ready()
        steps = np.zeros((n, 6), dtype=np.int64)
        steps[:, 0] = np.where(np.arange(n) % 2 == 0, 1, -1)
        dur = np.full(n, 500)  # 0.5 ms: the board drains faster than the link fills
        fl = np.zeros(n, dtype=np.int64)
        c0 = board.cycles()
        lk.stream(steps, dur, fl)
        lk.event(P.Progress, timeout=20, pred=lambda e: e.status.done == n)
        c1 = board.cycles()
        speed = board.speed()
        st = lk.status()
        assert st.rx_overflows == 0 and st.crc_errors == 0 and st.frame_errors == 0
        lk.close()
    return n / ((c1 - c0) / 16e6), speed


def main() -> None:
    why = tools_missing()
    if why:
        raise SystemExit(why)
    with SimavrBoard() as board:
        board.command("go")  # start without a serial client
        time.sleep(1.0)
        free_speed = board.speed()
    isr = bench_isr()
    ints = bench_interrupts()
    latch = bench_probe_latch()
    max_rate, rows = bench_step_rate()
    seg_s, rt_speed = bench_link()
    print(f"simavr speed: {free_speed:.2f} x real time free-running, {rt_speed:.2f} throttled")
    print("six-joint step rate sweep (per joint, timeline stretch, sustained):")
    for rate, stretch, ok in rows:
        print(f"  {rate:6d} steps/s/joint  {100 * stretch:+7.3f} %  {'yes' if ok else 'NO'}")
    print(f"max sustained aggregate step rate: {max_rate} steps/s (6 joints)")
    print(
        f"step ISR: {isr['isr_cycles_per_tick']:.0f} cycles per tick with six joints stepping"
        f" ({isr['isr_cycles_per_step']:.1f} per step), max {isr['isr_max_busy']:.0f};"
        f" CPU load at 6 x 20 kHz: {100 * isr['cpu_load_6x20k']:.0f} %"
    )
    print(
        f"step pulse {isr['min_pulse_us']:.1f} us, direction setup >= "
        f"{isr['min_dir_setup_us']:.1f} us (observed)"
    )
    print(f"probe edge to latch: {latch} cycles (max {max(latch)} = {max(latch) / 16:.1f} us)")
    print(f"link: {seg_s:.0f} segments/s at 115200 baud (4 per frame)")
    print(f"interrupts, six joints at 20 kHz, {ints['pings']} PINGs (count, max run, max latency):")
    for name, (c, run, lat) in ints["per_vector"].items():  # type: ignore[attr-defined]
        # a flag raised while its interrupt is masked (the step timer between motions, UDRE
        # with nothing to send) is no latency
        late = "     -" if name in MASKED_FLAGS else f"{lat:6.1f}"
        print(f"  {name:13s} {c:8d}  {run:6.1f} us  {late} us")
    print(
        f"max_isr_us {ints['max_isr_us']:.1f}; max_rx_latency_us {ints['max_rx_latency_us']:.1f}"
        f" of the {RX_BUDGET_US:.0f} us a received byte may wait"
    )
    print(
        json.dumps(
            {
                "max_step_rate_hz": max_rate,
                "segments_per_s": round(seg_s, 1),
                "isr_cycles_per_step": round(isr["isr_cycles_per_step"], 1),
                "probe_latch_cycles": max(latch),
                # the longest interrupt, and the longest wait of a received byte for its
                # interrupt, six joints at 20 kHz with the link busy (bench_interrupts)
                "max_isr_us": round(float(ints["max_isr_us"]), 1),  # type: ignore[arg-type]
                "max_rx_latency_us": round(float(ints["max_rx_latency_us"]), 1),  # type: ignore[arg-type]
            }
        )
    )


if __name__ == "__main__":
    main()
