"""Kinematic calibration on the simulator: how close the calibrated model is to the true arm,
what it does to the ball bar, and what it costs.

1. Geometric errors only (the realistic arm's DH errors, the probe's noise; no backlash,
   compliance, pre-travel or homing jitter): calibrate on the calibration world, then the
   calibrated and the nominal model against the simulator's true arm at 200 random
   configurations of the measuring kind (probe within 35 deg of down) with the ball inside the
   calibrated volume (the artefacts' azimuth, radius and height ranges, widened by 5 deg and
   30 mm: aracmm.calibration.plan.calibrated_volume), and at 200 anywhere in the work volume.
2. Realistic preset, seed 1, and as-built, seed 1: the ball bar (20 positions) with the nominal
   model and with the calibrated one, each after a homing of its own (not the calibration's),
   and with the calibrated one re-referenced after that homing (aracmm home --rezero).
3. IK on the calibrated model, batched (picked branch).

Baseline and candidate run in the same process (nominal vs calibrated); medians where
repeated. Ends with one JSON line. Run: python benchmarks/bench_calibrate.py [--quick]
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

import numpy as np

from aracmm import kinematics as K
from aracmm.calibration import identify as ident
from aracmm.calibration import model as CM
from aracmm.calibration import plan as PL
from aracmm.calibration.plan import TOUCHES_PER_POSE
from aracmm.calibration.planfile import load_plan
from aracmm.config import data_path, load_model, write_calibration
from aracmm.errors import AracmmError
from aracmm.machine import machine_session
from aracmm.procedures import calibrate as C

ROOT = Path(__file__).resolve().parent.parent
PLAN = ROOT / "examples" / "calibration" / "plan.toml"
POSITIONS = ROOT / "examples" / "ballbar" / "positions.csv"

#: The realistic preset with every term but the geometry and the probe's noise switched off.
GEOMETRIC_OVERRIDES = """
[error_overrides]
backlash_deg = [0, 0, 0, 0, 0, 0]
stiffness_nm_per_rad = [inf, inf, inf, inf, inf, inf]
trigger_force_n = 0
pretravel_axial_mm = 0
pretravel_lateral_mm = 0
lobing_mm = 0
trigger_delay_s = 0
homing_jitter_steps = 0
"""


def geometric_world(folder: Path) -> Path:
    text = data_path("sim", "calibration.toml").read_text()
    text = text.replace('errors = "ideal"', 'errors = "realistic"') + GEOMETRIC_OVERRIDES
    p = folder / "calibration_geometric.toml"
    p.write_text(text)
    return p


def measuring_configurations(
    kin: K.Kinematics, n: int, seed: int, volume: PL.Volume | None = None
) -> np.ndarray:
    """``n`` random joint vectors with the probe within 35 deg of down and the ball in
    ``volume`` (None: anywhere 180-520 mm from the J1 axis, 10-300 mm above the table)."""
    q = ident.random_configurations(kin, 400 * n, seed)
    t = K.fk(kin, q)
    p = t[:, :3, 3]
    keep = -t[:, 2, 2] > np.cos(np.radians(35))
    if volume is None:
        r = np.hypot(p[:, 0], p[:, 1])
        keep &= (p[:, 2] > 10) & (p[:, 2] < 300) & (r > 180) & (r < 520)
    else:
        keep &= volume.contains(p) & (p[:, 2] > 10)
    assert keep.sum() >= n, "not enough configurations drawn"
    return q[keep][:n]


def rezero(port: str, config: Path) -> None:
    """``aracmm home --rezero`` (writes ``config``)."""
    subprocess.run(
        [sys.executable, "-m", "aracmm", "home", "--rezero", "--config", str(config), "--port",
         port, "--json"],
        capture_output=True, text=True, check=True,
    )  # fmt: skip


def calibrate(
    port: str,
    model_path: Path,
    plan_path: Path,
    kept: list[int] | None = None,
    find: bool = False,
) -> tuple[C.CalibrationRun, Any]:
    """Calibrate on ``port``; the run and the simulator's true arm (``kept``: appended, how
    many vernier touches kept their ordinary contact; ``find``: find every sphere first, as
    ``aracmm calibrate --find``, for an arm millimetres off)."""
    model = load_model(model_path)
    s = C.CalibrateSettings(
        model, load_plan(plan_path), model.probe.effective_tip_radius_mm, find=find
    )
    planned = C.plan_calibration(s)
    with machine_session(port, model) as m:
        got = C.measure_touches(m, s, planned)
        true_arm = m.arm.transport.serial_port.board.true_arm  # the truth: benchmark only
        if kept is not None:
            kept.append(m.vernier_kept)
    run = C.identify_calibration(s, planned, got.q, got.arm_time_s, got.dirs, got.bracket_mm)
    return run, true_arm


def findable_positions(config: Path, folder: Path) -> Path:
    """The ball bar's positions whose ``--find`` routes the arm reaches (the finding searches
    wait farther out: position 1, low and near the base, needs J3 past its limit there), as a
    new CSV in ``folder``: the as-built arm's ball bar, before and after, is measured on these."""
    from aracmm.metrology import format_bar_positions
    from aracmm.procedures.volumetric import VolumetricSettings, measurable_positions

    model = load_model(config)
    s = VolumetricSettings.from_file(
        model, str(POSITIONS), length_mm=200.0, diameter_mm=15.0, mpe_mm=0.5,
        tip_radius_mm=model.probe.effective_tip_radius_mm, find=True,
    )  # fmt: skip
    keep = s.bars[measurable_positions(s)]
    out = folder / "positions_findable.csv"
    out.write_text(format_bar_positions(keep))
    print(f"as-built: {len(keep)} of {len(s.bars)} ball bar positions reachable with --find")
    return out


def ballbar_max_e(
    port: str, config: Path, find: bool = False, positions: Path = POSITIONS
) -> float:
    out = subprocess.run(
        [sys.executable, "-m", "aracmm", "asme-test", "volumetric", "--positions",
         str(positions), "--length", "200", "--diameter", "15", "--mpe", "0.5", "--port", port,
         "--config", str(config), "--json", *(["--find"] if find else [])],
        capture_output=True, text=True, check=True,
    )  # fmt: skip
    d = json.loads(out.stdout)
    return float(d["max_abs_error"])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="geometric case and IK only")
    ap.add_argument(
        "--homing-seed", type=int, default=1, help="the geometric case's noise stream (sim://)"
    )
    ap.add_argument("--seed", type=int, default=1, help="the geometric case's arm (sim://)")
    ap.add_argument(
        "--plan", type=Path, default=PLAN, help="the calibration plan (default: the example's)"
    )
    args = ap.parse_args()
    plan = args.plan.resolve()
    tmp = Path(tempfile.mkdtemp(prefix="bench_calibrate_"))
    base = tmp / "ar3.toml"
    shutil.copy(data_path("ar3.toml"), base)
    kin = load_model(base).kinematics
    figures: dict[str, float | None] = {}

    t0 = time.perf_counter()
    world = geometric_world(tmp)
    port = f"sim://?world={world}&seed={args.seed}&homing_seed={args.homing_seed}"
    kept: list[int] = []
    run, true_arm = calibrate(port, base, plan, kept)
    wall = time.perf_counter() - t0
    volume = PL.calibrated_volume(load_plan(plan).centers)
    for where, vol in (("", volume), ("anywhere_", None)):
        q = measuring_configurations(kin, 200, 7, vol)
        steps = K.angles_to_steps(kin, q)
        qs = K.steps_to_angles(kin, steps)
        truth = true_arm.tool_poses(true_arm.joint_angles(steps))[:, :3, 3]
        e_cal = np.linalg.norm(CM.ball(kin, run.identification.params, qs) - truth, axis=1)
        e_nom = np.linalg.norm(K.fk(kin, qs)[:, :3, 3] - truth, axis=1)
        name = "in the calibrated volume" if vol else "anywhere in the work volume"
        print(f"geometric errors only, {name}: nominal {np.sqrt(np.mean(e_nom**2)):.4f} mm RMS"
              f" (max {e_nom.max():.4f}), calibrated {np.sqrt(np.mean(e_cal**2)):.4f} mm RMS"
              f" (max {e_cal.max():.4f})")  # fmt: skip
        figures[f"{where}heldout_rms_mm"] = round(float(np.sqrt(np.mean(e_cal**2))), 4)
        figures[f"{where}heldout_max_mm"] = round(float(e_cal.max()), 4)
        figures[f"{where}nominal_rms_mm"] = round(float(np.sqrt(np.mean(e_nom**2))), 4)
    n_touch = TOUCHES_PER_POSE * len(run.planned.poses)
    print(f"calibrated volume {volume.to_dict()}; {run.arm_time_s:.0f} s arm, {wall:.1f} s wall;"
          f" {kept[0]} of {n_touch} vernier touches kept their ordinary contact; scatter beyond"
          f" the brackets {run.floor_mm:.4f} mm")  # fmt: skip
    figures.update(
        seed=args.seed,
        vernier_kept=kept[0],
        touches=n_touch,
        floor_mm=round(run.floor_mm, 5),
        outliers=int(run.identification.outliers.size),
        condition_number=float(f"{run.identification.condition:.4g}"),
        arm_time_s=round(run.arm_time_s, 1),
        wall_s=round(wall, 1),
    )

    if not args.quick:
        for preset, key in (("realistic", ""), ("as-built", "asbuilt_")):
            cal_cfg = tmp / f"ar3_{preset}.toml"
            shutil.copy(base, cal_cfg)
            port = f"sim://?world=calibration&errors={preset}&seed=1&homing_seed=1"
            bar = f"sim://?world=ballbar&errors={preset}&seed=1&homing_seed=2"
            find = preset == "as-built"  # millimetres off: the spheres are found first
            pos = findable_positions(base, tmp) if find else POSITIONS
            try:
                before = ballbar_max_e(bar, base, find, pos)
            except subprocess.CalledProcessError as exc:
                print(f"{preset}, seed 1: the ball bar with the nominal model failed:"
                      f" {exc.stderr.strip()}")  # fmt: skip
                before = None
            figures[f"{key}ballbar_max_e_before_mm"] = None if before is None else round(before, 4)
            try:
                run, _ = calibrate(port, base, plan, find=find)
            except AracmmError as exc:  # e.g. the nominal arm misses the artefacts
                print(f"{preset}, seed 1: calibration failed: {exc}")
                figures[f"{key}ballbar_max_e_after_mm"] = None
                continue
            write_calibration(cal_cfg, run.calibration)
            after = ballbar_max_e(bar, cal_cfg, find, pos)
            # re-referenced after the ball bar's homing (the same homing_seed: the same homing)
            rezero(f"sim://?world=calibration&errors={preset}&seed=1&homing_seed=2", cal_cfg)
            after_rz = ballbar_max_e(bar, cal_cfg, find, pos)
            print(f"{preset}, seed 1: ball bar max |e| {before} -> {after:.4f} mm calibrated,"
                  f" {after_rz:.4f} mm re-referenced")  # fmt: skip
            figures[f"{key}ballbar_max_e_after_mm"] = round(after_rz, 4)
            figures[f"{key}ballbar_max_e_calibrated_no_rezero_mm"] = round(after, 4)

    params = run.identification.params
    poses = K.fk(kin, ident.random_configurations(kin, 100_000, 3))
    rates = []
    for _ in range(3):
        t = time.perf_counter()
        res = CM.ik(kin, params, poses, all_branches=False)
        rates.append(len(poses) / (time.perf_counter() - t))
    rate = float(np.median(rates))
    nominal = []
    for _ in range(3):
        t = time.perf_counter()
        K.ik(kin, poses)
        nominal.append(len(poses) / (time.perf_counter() - t))
    print(f"IK on the calibrated model: {rate:,.0f} poses/s (nominal closed form"
          f" {np.median(nominal):,.0f}; ratio {rate / np.median(nominal):.2f}); ok"
          f" {res.ok.mean():.4f}")  # fmt: skip
    figures["ik_calibrated_poses_per_s"] = round(rate)
    shutil.rmtree(tmp, ignore_errors=True)
    print(json.dumps(figures))


if __name__ == "__main__":
    main()
