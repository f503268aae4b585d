"""The volumetric test (``aracmm asme-test volumetric``): a ball bar in many positions, its
length errors.

Each ball is located with 5 touches, the probe pointing down; the length is the distance of the
two centres. :func:`check_volumetric` checks the positions and every route before any motion
(each ball's pattern, the travel height over the bar, the room on each hop between balls);
:func:`run_volumetric` measures, writing each position's result to the :class:`BarLog` (a CSV
file, fsynced) as soon as it is measured. The evaluation is
:func:`aracmm.metrology.evaluate_ballbar`. Lengths in mm.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

import numpy as np
from numpy.typing import NDArray

from aracmm import kinematics as K
from aracmm import transforms as tf
from aracmm.errors import AracmmError
from aracmm.inspection.collision import ProbeBody
from aracmm.machine import DOWN, TRAVEL_SPEED_MM_S, Machine, ProbeMissed, check_reachable
from aracmm.metrology import (
    METHOD_NOTE,
    VolumetricResult,
    evaluate_ballbar,
    joint_path_probe_clearance,
    parse_bar_positions,
    sphere_pattern,
    sphere_route,
)
from aracmm.procedures.artefacts import TOUCH_SPEED_MM_S, locate_sphere, sphere_missed, travel_over
from aracmm.procedures.point import POINTS_PER_CENTRE, TURN_CLEARANCE_MM

F64 = NDArray[np.float64]

#: The travel height over the bar: this far (mm) above the highest ball's top and the tip.
OVER_BAR_MM = 30.0
CSV_HEADER = "position,ax,ay,az,bx,by,bz,length,error\n"


def read_positions(path: str) -> F64:
    """The bar's positions from a CSV file (:func:`aracmm.metrology.parse_bar_positions`),
    ``(m, 2, 3)`` mm."""
    try:
        text = Path(path).read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise AracmmError(f"{path}: cannot read: {exc}") from None
    return parse_bar_positions(text, path)


@dataclass(frozen=True)
class VolumetricSettings:
    """The bar: its positions (``(m, 2, 3)`` nominal ball centres, mm, from ``source``), the
    calibrated length and ball diameter (mm), the MPE (mm), the tip radius (mm), the touch
    speed (mm/s), whether to find each ball first, and whether the measuring touches are
    vernier touches."""

    model: Any
    bars: F64
    source: str
    length_mm: float
    diameter_mm: float
    mpe_mm: float
    tip_radius_mm: float
    touch_speed_mm_s: float = TOUCH_SPEED_MM_S
    find: bool = False
    vernier: bool = False

    @classmethod
    def from_file(
        cls,
        model: Any,
        path: str,
        *,
        length_mm: float,
        diameter_mm: float,
        mpe_mm: float,
        tip_radius_mm: float,
        touch_speed_mm_s: float = TOUCH_SPEED_MM_S,
        find: bool = False,
        vernier: bool = False,
    ) -> VolumetricSettings:
        """The settings with the positions read from ``path`` (the sizes checked first)."""
        _check_sizes(diameter_mm, length_mm, mpe_mm, touch_speed_mm_s)
        return cls(model, read_positions(path), path, length_mm, diameter_mm, mpe_mm,
                   tip_radius_mm, touch_speed_mm_s, find, vernier)  # fmt: skip

    @property
    def safe_z(self) -> float:
        """The travel height (mm) between balls: clear of them all."""
        balls = self.bars.reshape(-1, 3)
        return float(balls[:, 2].max()) + self.diameter_mm / 2 + self.tip_radius_mm + OVER_BAR_MM


def _check_sizes(diameter: float, length: float, mpe: float, touch_speed: float) -> None:
    for name, v in (("diameter", diameter), ("length", length), ("mpe", mpe),
                    ("touch-speed", touch_speed)):  # fmt: skip
        if not v > 0:
            raise AracmmError(f"--{name} must be positive, got {v:g}")


def check_volumetric(s: VolumetricSettings) -> None:
    """Positive sizes, positions as long as the bar, every ball's pattern and the travel over
    the bar reachable, every hop clear of the balls; or an error, before any motion."""
    _check_sizes(s.diameter_mm, s.length_mm, s.mpe_mm, s.touch_speed_mm_s)
    kin = s.model.kinematics
    d, r, length = s.diameter_mm, s.tip_radius_mm, s.length_mm
    for k, (a, b) in enumerate(s.bars, 1):
        nominal = float(np.linalg.norm(b - a))
        if abs(nominal - length) > max(5.0, 0.05 * length):
            raise AracmmError(
                f"{s.source}: position {k}: the nominal centres are {nominal:.1f} mm apart, but"
                f" --length is {length:g} mm"
            )
    balls = s.bars.reshape(-1, 3)
    for i, c in enumerate(balls):
        pts = sphere_pattern(c, d, r, "5")
        route = sphere_route(pts, c, d, r, find=s.find)
        check_reachable(s.model, route, f"position {i // 2 + 1} ball {'ab'[i % 2]}")
    # between balls: up to a height clear of them all, across, down
    over = np.column_stack([balls[:, :2], np.full(len(balls), s.safe_z)])
    check_reachable(s.model, over, "the travel height over the bar")
    q_over = K.ik(kin, tf.approach_poses(over, DOWN)).joints
    spheres = np.column_stack([balls, np.full(len(balls), d / 2)])
    body = ProbeBody.from_probe(s.model.probe)
    for i in range(1, len(balls)):
        room = joint_path_probe_clearance(kin, q_over[i - 1], q_over[i], spheres, body)
        if room < TURN_CLEARANCE_MM:
            raise AracmmError(
                f"the travel to position {i // 2 + 1} would bring the probe within"
                f" {room:.1f} mm of a ball: space the positions out or lower them"
            )


def measurable_positions(s: VolumetricSettings) -> NDArray[np.bool_]:
    """Per position of ``s.bars``: whether :func:`check_volumetric` passes it on its own (its
    balls' patterns, with ``s.find`` the finding searches too, reachable). For choosing the
    positions an arm can take before a run; the test itself refuses a file with any position
    it cannot measure."""
    from dataclasses import replace

    ok = np.zeros(len(s.bars), dtype=bool)
    for k, bar in enumerate(s.bars):
        try:
            check_volumetric(replace(s, bars=bar[None]))
        except AracmmError:
            continue
        ok[k] = True
    return ok


class BarLog:
    """The positions measured so far, and (with a path) the CSV file they are written to, one
    fsynced line per position as soon as it is measured; never overwrites a file."""

    def __init__(self, n_positions: int, path: str | None = None) -> None:
        self.n_positions = n_positions
        self.path = path
        self.measured = 0
        self._file: IO[str] | None = None
        if path:
            try:
                self._file = open(path, "x", encoding="utf-8")
            except FileExistsError:
                raise AracmmError(
                    f"{path}: already exists; give another --output (nothing is overwritten)"
                ) from None
            except OSError as exc:
                raise AracmmError(f"{path}: cannot write: {exc}") from None
            self._file.write(CSV_HEADER)
            self._file.flush()

    def add(self, k: int, pair: F64, length: float, error: float) -> None:
        """Position ``k`` (from 1): the two centres, the length and its error (mm)."""
        self.measured += 1
        if self._file:
            vals = ",".join(f"{v:.6f}" for v in (*pair[0], *pair[1], length, error))
            self._file.write(f"{k},{vals}\n")
            self._file.flush()
            os.fsync(self._file.fileno())

    def stopped(self, exc: Exception) -> AracmmError:
        """The error to raise when ``exc`` stops the test: how many positions are kept."""
        saved = f" (saved in {self.path})" if self._file else ""
        return AracmmError(
            f"{exc}; {self.measured} of {self.n_positions} positions measured{saved}"
        )

    def close(self) -> None:
        if self._file:
            self._file.close()


@dataclass(frozen=True)
class BarResult:
    """The test: the measured centres ``(m, 2, 3)``, the touches per ball, the evaluation
    (``to_dict``: the command's JSON)."""

    settings: VolumetricSettings
    pairs: F64
    touches: tuple[tuple[F64, F64], ...]
    evaluation: VolumetricResult

    def table(self) -> list[dict[str, Any]]:
        """Per position: nominal and measured centres, length and error (mm), touches."""
        bars = self.settings.bars
        return [
            {"position": k + 1, "nominal_a": bars[k, 0], "nominal_b": bars[k, 1], "a": p[0],
             "b": p[1], "length": float(np.linalg.norm(p[1] - p[0])), "error": float(e),
             "touches_a": t[0], "touches_b": t[1]}
            for k, (p, e, t) in enumerate(
                zip(self.pairs, self.evaluation.errors, self.touches, strict=True)
            )
        ]  # fmt: skip

    def to_dict(self) -> dict[str, Any]:
        s, res = self.settings, self.evaluation
        return {
            "method": METHOD_NOTE,
            "artefact": {"calibrated_length": s.length_mm, "ball_diameter": s.diameter_mm},
            "tip_radius_mm": s.tip_radius_mm,
            "vernier": s.vernier,
            "points_per_ball": POINTS_PER_CENTRE,
            "n_positions": len(s.bars),
            "max_abs_error": res.max_abs,
            "range": res.range,
            "two_rms": res.two_rms,
            "mpe": res.mpe,
            "passed": res.passed,
            "positions": self.table(),
            "statistic": "e = L_measured - L_cal per position; max |e| against the MPE; range ="
            " max e - min e; 2 RMS = 2 sqrt(mean e^2)",
        }


def run_volumetric(
    machine: Machine,
    s: VolumetricSettings,
    log: BarLog,
    *,
    before_position: Callable[[int, int, F64, F64], None] | None = None,
    progress: Callable[[int, int, float, float], None] | None = None,
) -> BarResult:
    """The test (checked first: :func:`check_volumetric`). ``before_position(k, n, a, b)``
    before each position (k from 1; e.g. to wait while someone moves the bar);
    ``progress(k, n, length, error)`` after each. Errors propagate; ``log.stopped`` says how
    many positions are kept."""
    check_volumetric(s)
    d, r, length = s.diameter_mm, s.tip_radius_mm, s.length_mm
    safe_z = s.safe_z
    n = len(s.bars)
    measured: list[F64] = []
    touches: list[tuple[F64, F64]] = []
    for k, (a, b) in enumerate(s.bars, 1):
        if before_position is not None:
            before_position(k, n, a, b)
        pair, touched = [], []
        for c in (a, b):
            # over the ball at the travel height, or higher if the arm is (e.g. at rest):
            # then straight down, so that the joint move never sweeps down through the
            # volume, where balls of other positions (and their stands) may be
            z = max(safe_z, float(machine.position()[2]))
            travel_over(machine, np.array([c[0], c[1], z]), only_up=True)
            if z > safe_z:
                machine.move(np.array([c[0], c[1], safe_z]), TRAVEL_SPEED_MM_S)
            try:
                centre, balls_touched = locate_sphere(
                    machine,
                    c,
                    d,
                    r,
                    touch_speed=s.touch_speed_mm_s,
                    find=s.find,
                    vernier=s.vernier,
                )
            except ProbeMissed as exc:
                raise sphere_missed(exc, "the positions file", s.find, d) from None
            pair.append(centre)
            touched.append(balls_touched)
        measured.append(np.array(pair))
        touches.append((touched[0], touched[1]))
        got = float(np.linalg.norm(pair[1] - pair[0]))
        log.add(k, measured[-1], got, got - length)
        if progress is not None:
            progress(k, n, got, got - length)
    pairs = np.array(measured)
    res = evaluate_ballbar(pairs[:, 0], pairs[:, 1], length, s.mpe_mm)
    return BarResult(s, pairs, tuple(touches), res)
