"""Write the simulated ball-bar world: 20 positions of a 200 mm ball bar, all present at once.

    python3 examples/ballbar/make_ballbar.py     # configs/sim/ballbar.toml, positions.csv

A ball bar is two balls of 15 mm diameter whose centres are exactly L = 200.000 mm apart. The
volumetric test of ASME B89.4.22 (test C) measures it in at least 20 positions and orientations
across the work volume; in the simulator all 20 are present at once, as 40 ``[[sphere]]``
entries ``bar01_a``, ``bar01_b``, ... (rods and stands are not modelled, only the balls).

The mix follows B89.4.22: horizontal bars along the radial direction from the J1 axis and
across it (tangential), low and high; bars inclined 20..40 deg, rising outwards and inwards,
and in tangential and diagonal (45 deg to radial) directions. Each position is drawn from a
fixed seed (deterministic) within its kind's ranges, over the arm's reachable volume: ball
centres at 220..540 mm horizontally from the J1 axis, azimuths -60..+60 deg, z 20..200 mm; of
the candidates that satisfy every constraint, the one farthest from the balls already placed is
kept, which spreads the bars over the volume. Asserted for the result:

1. every pair of the 40 balls is >= 45 mm apart, and >= 40 mm apart horizontally, so a probe
   coming down to one ball never meets another;
2. every ball is above the table: centre z - 7.5 >= 5 mm;
3. with the probe pointing straight down and the 4 mm tip ball, the 9-point sphere pattern of
   aracmm.metrology (touch starts, ends and travel waypoints) and a travel point 40 mm over the
   centre are reachable (aracmm.kinematics.ik) for every ball;
4. every bar is 200 mm long to 1e-6 mm as written (6 decimals).

``positions.csv`` has one row per position: ``ax,ay,az,bx,by,bz`` (mm, base frame).
"""

from __future__ import annotations

import itertools
import math
from pathlib import Path

import numpy as np

from aracmm import kinematics as K
from aracmm import transforms as tf
from aracmm.config import load_model
from aracmm.metrology import format_bar_positions, plan_sphere_waypoints, sphere_pattern

HERE = Path(__file__).resolve().parent
ROOT = HERE.parents[1]
TOML = ROOT / "configs" / "sim" / "ballbar.toml"
CSV = HERE / "positions.csv"

LENGTH = 200.0  # mm, centre to centre
DIAMETER = 15.0  # mm
TIP_RADIUS = 2.0  # mm, the 4 mm tip ball of configs/ar3.toml
MIN_DIST = 45.0  # mm, any two balls
MIN_HORIZONTAL = 40.0  # mm, any two balls in plan
TABLE_CLEARANCE = 5.0  # mm, lowest point of a ball over the table (z = 0)
TRAVEL = 40.0  # mm, a safe travel height over each centre that must be reachable
RHO = (220.0, 540.0)  # mm, horizontal distance of a centre from the J1 axis
AZIMUTH = (-60.0, 60.0)  # deg
Z = (20.0, 200.0)  # mm, centre heights
SEED = 1
CANDIDATES = 12  # feasible candidates drawn per position; the most spread out is kept
MAX_TRIES = 20000

#: (kind, plan direction relative to radial (deg), inclination range (deg), z band of the lower
#: ball (mm)). Horizontal bars come first: their long footprints are the hardest to fit.
KINDS: list[tuple[str, float, tuple[float, float], tuple[float, float]]] = [
    ("horizontal radial, low", 0.0, (0.0, 0.0), (20.0, 60.0)),
    ("horizontal radial, low", 0.0, (0.0, 0.0), (20.0, 60.0)),
    ("horizontal radial, high", 0.0, (0.0, 0.0), (150.0, 200.0)),
    ("horizontal radial, high", 0.0, (0.0, 0.0), (150.0, 200.0)),
    ("horizontal tangential, low", 90.0, (0.0, 0.0), (20.0, 60.0)),
    ("horizontal tangential, low", 90.0, (0.0, 0.0), (20.0, 60.0)),
    ("horizontal tangential, high", 90.0, (0.0, 0.0), (150.0, 200.0)),
    ("horizontal tangential, high", 90.0, (0.0, 0.0), (150.0, 200.0)),
    ("inclined radial, rising outwards", 0.0, (20.0, 40.0), (20.0, 70.0)),
    ("inclined radial, rising outwards", 0.0, (20.0, 40.0), (20.0, 70.0)),
    ("inclined radial, rising outwards", 0.0, (20.0, 40.0), (20.0, 70.0)),
    ("inclined radial, rising inwards", 180.0, (20.0, 40.0), (20.0, 70.0)),
    ("inclined radial, rising inwards", 180.0, (20.0, 40.0), (20.0, 70.0)),
    ("inclined radial, rising inwards", 180.0, (20.0, 40.0), (20.0, 70.0)),
    ("inclined tangential", 90.0, (20.0, 40.0), (20.0, 70.0)),
    ("inclined tangential", -90.0, (20.0, 40.0), (20.0, 70.0)),
    ("inclined tangential", 90.0, (20.0, 40.0), (20.0, 70.0)),
    ("inclined diagonal", 45.0, (20.0, 40.0), (20.0, 70.0)),
    ("inclined diagonal", -45.0, (20.0, 40.0), (20.0, 70.0)),
    ("inclined diagonal", 135.0, (20.0, 40.0), (20.0, 70.0)),
]

_KIN = load_model(None).kinematics


def reachable(center: np.ndarray, diameter: float = DIAMETER) -> bool:
    """Constraint 3 for one ball: the probe pointing down reaches the 9-point pattern's touch
    starts, ends and travel waypoints, and a point ``TRAVEL`` mm over the centre."""
    c = np.asarray(center, dtype=float)
    pts = sphere_pattern(c, diameter, TIP_RADIUS, "9")
    ways = plan_sphere_waypoints(pts, c, diameter, TIP_RADIUS)
    where = [w for p, way in zip(pts, ways, strict=True) for w in (*way, p.start, p.end)]
    where.append(c + [0.0, 0.0, TRAVEL])
    return bool(K.ik(_KIN, tf.approach_poses(np.array(where), (0, 0, -1))).ok.all())


def _in_volume(c: np.ndarray) -> bool:
    rho = math.hypot(c[0], c[1])
    az = math.degrees(math.atan2(c[1], c[0]))
    return (
        RHO[0] <= rho <= RHO[1] and AZIMUTH[0] <= az <= AZIMUTH[1] and Z[0] <= c[2] <= Z[1] + 1e-9
    )


def _clear(c: np.ndarray, placed: list[np.ndarray]) -> float:
    """The least 3D distance to the balls placed so far, or -1 if a constraint fails."""
    if c[2] - DIAMETER / 2.0 < TABLE_CLEARANCE:
        return -1.0
    if not placed:
        return math.inf
    d = np.asarray(placed) - c
    if np.min(np.linalg.norm(d[:, :2], axis=1)) < MIN_HORIZONTAL:
        return -1.0
    least = float(np.min(np.linalg.norm(d, axis=1)))
    return least if least >= MIN_DIST else -1.0


def _round_pair(a: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Ball centres rounded to the 6 decimals written, the bar still 200 mm to ~1e-8: ``a`` is
    rounded to 1 um, then of the neighbours of the rounded ``a + L u`` in the last digit (only
    along the axes ``u`` has a component on: a horizontal bar stays horizontal) the one giving
    the length nearest to L is taken."""
    a = np.round(a, 3)
    b0 = np.round(a + LENGTH * u, 6)
    steps = [(-1, 0, 1) if abs(x) > 1e-12 else (0,) for x in u]
    best = min(
        (np.round(b0 + 1e-6 * np.array(s), 6) for s in itertools.product(*steps)),
        key=lambda b: abs(float(np.linalg.norm(b - a)) - LENGTH),
    )
    return a, best


def _inclination(a: np.ndarray, b: np.ndarray) -> float:
    return round(math.degrees(math.asin((b[2] - a[2]) / LENGTH)), 1) + 0.0  # no -0.0


def generate() -> list[tuple[str, np.ndarray, np.ndarray]]:
    rng = np.random.default_rng(SEED)
    placed: list[np.ndarray] = []
    bars = []
    for kind, plan_deg, (inc_lo, inc_hi), (z_lo, z_hi) in KINDS:
        found: list[tuple[float, np.ndarray, np.ndarray]] = []
        for _ in range(MAX_TRIES):
            rho = rng.uniform(*RHO)
            az = math.radians(rng.uniform(*AZIMUTH))
            z = rng.uniform(z_lo, z_hi)
            inc = math.radians(rng.uniform(inc_lo, inc_hi))
            a = np.array([rho * math.cos(az), rho * math.sin(az), z])
            heading = az + math.radians(plan_deg)
            u = np.array(
                [
                    math.cos(inc) * math.cos(heading),
                    math.cos(inc) * math.sin(heading),
                    math.sin(inc),
                ]
            )
            a, b = _round_pair(a, u)
            if not (_in_volume(a) and _in_volume(b)):
                continue
            ca = _clear(a, placed)
            cb = _clear(b, [*placed, a])
            if ca < 0 or cb < 0 or not reachable(a) or not reachable(b):
                continue
            found.append((min(ca, cb), a, b))
            if len(found) == CANDIDATES:
                break
        assert found, f"no room for a {kind} bar after {MAX_TRIES} tries"
        _, a, b = max(found, key=lambda f: f[0])
        placed += [a, b]
        bars.append((kind, a, b))
    return bars


def check(bars: list[tuple[str, np.ndarray, np.ndarray]]) -> tuple[float, float]:
    """Assert every constraint of the module docstring; the least 3D and plan distances."""
    assert len(bars) >= 20
    balls = np.array([c for _, a, b in bars for c in (a, b)])
    for _, a, b in bars:
        assert abs(float(np.linalg.norm(b - a)) - LENGTH) <= 1e-6, (a, b)
    i, j = np.triu_indices(len(balls), 1)
    d3 = np.linalg.norm(balls[i] - balls[j], axis=1)
    d2 = np.linalg.norm(balls[i, :2] - balls[j, :2], axis=1)
    assert d3.min() >= MIN_DIST, d3.min()
    assert d2.min() >= MIN_HORIZONTAL, d2.min()
    assert np.all(balls[:, 2] - DIAMETER / 2.0 >= TABLE_CLEARANCE)
    assert all(reachable(c) for c in balls)
    return float(d3.min()), float(d2.min())


def write(bars: list[tuple[str, np.ndarray, np.ndarray]]) -> None:
    CSV.write_text(format_bar_positions([(a, b) for _, a, b in bars]), encoding="utf-8")
    lines = [
        "# The ASME B89.4.22 volumetric test (test C) with a 200 mm ball bar: two 15 mm balls",
        "# whose centres are exactly 200.000 mm apart, in 20 positions and orientations across",
        "# the work volume, all present at once (ball k of position n is barNN_a / barNN_b).",
        "# Only the balls are modelled, not the rods or stands. Horizontal radial and tangential",
        "# bars (low and high) and bars inclined 20..40 deg (radial, tangential, diagonal);",
        "# any two balls >= 45 mm apart and >= 40 mm apart in plan (none lies under another),",
        "# every 9-point pattern reachable with the probe pointing down.",
        "# Generated by examples/ballbar/make_ballbar.py (do not edit; run it again); the same",
        "# centres are in examples/ballbar/positions.csv.",
        'name = "ballbar"',
        "table_z_mm = 0.0",
        'errors = "ideal"',
        "seed = 1",
    ]
    for n, (kind, a, b) in enumerate(bars, start=1):
        lines += ["", f"# position {n}: {kind}, inclination {_inclination(a, b):.1f} deg"]
        for end, c in (("a", a), ("b", b)):
            xyz = ", ".join(f"{v:.6f}" for v in c)
            lines += [
                "[[sphere]]",
                f'name = "bar{n:02d}_{end}"',
                f"center_mm = [{xyz}]",
                f"diameter_mm = {DIAMETER:.1f}",
            ]
    TOML.write_text("\n".join(lines) + "\n", encoding="utf-8")


def main() -> None:
    bars = generate()
    d3, d2 = check(bars)
    write(bars)
    balls = np.array([c for _, a, b in bars for c in (a, b)])
    rho = np.hypot(balls[:, 0], balls[:, 1])
    az = np.degrees(np.arctan2(balls[:, 1], balls[:, 0]))
    for n, (kind, a, b) in enumerate(bars, start=1):
        inc = _inclination(a, b)
        print(f"bar{n:02d}  {kind:34s} inclination {inc:5.1f} deg  a {a}  b {b}")
    print(
        f"{len(bars)} positions, {len(balls)} balls: horizontal distance {rho.min():.1f}.."
        f"{rho.max():.1f} mm, azimuth {az.min():.1f}..{az.max():.1f} deg, centre z "
        f"{balls[:, 2].min():.1f}..{balls[:, 2].max():.1f} mm; least distance between balls "
        f"{d3:.1f} mm, in plan {d2:.1f} mm"
    )
    print(f"wrote {TOML} and {CSV}")


if __name__ == "__main__":
    main()
