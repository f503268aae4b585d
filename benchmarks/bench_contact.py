"""Benchmark: the simulator's first-contact query, block broad phase against brute force.

    python benchmarks/bench_contact.py [--repeats 5]

World: configs/sim/ballbar.toml (40 balls, 204,800 triangles) and configs/sim/wing.toml (the
wing's mesh). Queries, seeded: stepped probe paths (50 centres, 0.05 mm apart, a 2 mm ball) that
start 1-8 mm from a ball or the wing and head for it, as the probe's searches do; and single
positions anywhere over the work volume, as the board's probe-input check during travel. In
the same process: ``brute`` tests every triangle's box against the query's box (the candidate
filter before the block broad phase), ``blocks`` the Z-ordered blocks of 128 first
(:meth:`aracmm.sim.contact.ContactWorld.candidates`). Both must give the same contacts. Then
end to end: ``aracmm asme-test volumetric`` on the first 3 ball-bar positions, with
``candidates`` swapped for the brute-force filter and without. Medians of ``--repeats`` runs
(the end-to-end run: of 3); the last line is one JSON object.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from pathlib import Path

import numpy as np

from aracmm.sim.contact import ContactWorld
from aracmm.sim.world import load_world

ROOT = Path(__file__).resolve().parent.parent


class BruteWorld(ContactWorld):
    def candidates(self, lo, hi):
        return np.nonzero(np.all((self.hi >= lo) & (self.lo <= hi), axis=1))[0]


def paths(world, n: int, seed: int) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    tri = world.contact.triangles
    out = []
    for _ in range(n):
        target = tri[rng.integers(len(tri))].mean(axis=0)
        d = rng.normal(size=3)
        d /= np.linalg.norm(d)
        start = target + (2.0 + rng.uniform(1.0, 8.0)) * d
        out.append(start - np.arange(50)[:, None] * 0.05 * d)
    return out


def positions(n: int, seed: int) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    r, phi = rng.uniform(200, 550, n), rng.uniform(-1.2, 1.2, n)
    z = rng.uniform(0, 250, n)
    return [
        np.array([[a * np.cos(b), a * np.sin(b), c]]) for a, b, c in zip(r, phi, z, strict=True)
    ]


def end_to_end(brute: bool) -> float:
    import tempfile

    from click.testing import CliRunner

    from aracmm.cli import main_group

    rows = (ROOT / "examples" / "ballbar" / "positions.csv").read_text().splitlines(True)[:4]
    with tempfile.TemporaryDirectory() as d:
        pos = Path(d) / "p.csv"
        pos.write_text("".join(rows))
        saved = ContactWorld.candidates
        if brute:
            ContactWorld.candidates = BruteWorld.candidates  # type: ignore[method-assign,assignment]
        try:
            t = time.perf_counter()
            r = CliRunner().invoke(
                main_group,
                ["asme-test", "volumetric", "--positions", str(pos), "--length", "200",
                 "--diameter", "15", "--mpe", "0.5", "--port", "sim://?world=ballbar"],
            )  # fmt: skip
            took = time.perf_counter() - t
        finally:
            ContactWorld.candidates = saved  # type: ignore[method-assign]
    assert r.exit_code == 0, r.output
    return took


def timed(w: ContactWorld, queries: list[np.ndarray]) -> tuple[float, list]:
    t = time.perf_counter()
    hits = [w.first_contact(q, 2.0) for q in queries]
    return time.perf_counter() - t, hits


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--queries", type=int, default=400)
    a = ap.parse_args()
    figures = {}
    for name in ("ballbar", "wing"):
        world = load_world(ROOT / "configs" / "sim" / f"{name}.toml")
        tris = np.concatenate([o.triangles for o in world.objects])
        fast, brute = ContactWorld(tris), BruteWorld(tris)
        queries = paths(world, a.queries, 1) + positions(a.queries, 2)
        tf, tb = [], []
        for _ in range(a.repeats):
            t1, h1 = timed(fast, queries)
            t2, h2 = timed(brute, queries)
            tf.append(t1)
            tb.append(t2)
        same = all((x is None) == (y is None) and (x is None or np.allclose(x.center, y.center))
                   for x, y in zip(h1, h2, strict=True))  # fmt: skip
        assert same, "the block broad phase changed a contact"
        mf, mb = statistics.median(tf), statistics.median(tb)
        hits = sum(h is not None for h in h1)
        print(f"{name}: {len(tris)} triangles, {len(queries)} queries ({hits} touch): brute"
              f" {1e6 * mb / len(queries):.0f} us/query, blocks {1e6 * mf / len(queries):.0f}"
              f" us/query, {mb / mf:.1f}x")  # fmt: skip
        figures[f"{name}_us_per_query_brute"] = round(1e6 * mb / len(queries), 1)
        figures[f"{name}_us_per_query_blocks"] = round(1e6 * mf / len(queries), 1)
        figures[f"{name}_speedup"] = round(mb / mf, 2)
    e2e = {k: statistics.median(end_to_end(k) for _ in range(3)) for k in (True, False)}
    print(f"asme-test volumetric, 3 positions: brute {e2e[True]:.1f} s, blocks {e2e[False]:.1f} s,"
          f" {e2e[True] / e2e[False]:.1f}x")  # fmt: skip
    figures["volumetric_3_positions_s_brute"] = round(e2e[True], 2)
    figures["volumetric_3_positions_s_blocks"] = round(e2e[False], 2)
    figures["volumetric_speedup"] = round(e2e[True] / e2e[False], 2)
    print(json.dumps(figures))


if __name__ == "__main__":
    main()
