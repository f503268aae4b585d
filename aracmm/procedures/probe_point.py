"""Measuring one point (``aracmm probe-point``): approach along a direction to a contact,
repeated, with the touches' statistics.

Each repeat is one probe cycle (:func:`aracmm.procedures.cycle.touch`) from the standoff and
back to it. The touched point is the ball centre moved by the tip radius along the approach (a
single point has no neighbours to estimate the surface normal from). Lengths in mm.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from aracmm.errors import AracmmError
from aracmm.machine import TRAVEL_SPEED_MM_S, Machine, check_reachable
from aracmm.planning import ProbeCycle, touch_statistics
from aracmm.procedures.cycle import touch

F64 = NDArray[np.float64]

#: Where the approach starts by default: this far (mm) before the expected point.
STANDOFF_MM = 5.0
#: How far (mm) past the expected point the search goes by default.
MAX_TRAVEL_MM = 10.0
#: The slowest touch (mm/s), as for a scan (:data:`aracmm.procedures.scan.MIN_PROBE_SPEED_MM_S`).
MIN_PROBE_SPEED_MM_S = 0.05


@dataclass(frozen=True)
class ProbePointSettings:
    """The expected surface point (mm), the approach direction (any length), the touches, the
    standoff and the search past the point (mm), the measuring speed (mm/s), single or double
    touch, the tip radius (mm), and whether each touch is refined by the vernier touch."""

    model: Any
    at_mm: tuple[float, float, float]
    direction: tuple[float, float, float] = (0.0, 0.0, -1.0)
    repeat: int = 1
    standoff_mm: float = STANDOFF_MM
    max_travel_mm: float = MAX_TRAVEL_MM
    speed_mm_s: float = 5.0
    single_touch: bool = False
    tip_radius_mm: float = 2.0
    vernier: bool = False

    @property
    def direction_unit(self) -> F64:
        """The approach direction, unit length (or an error)."""
        d = np.asarray(self.direction, dtype=float)
        if not np.all(np.isfinite(d)) or np.linalg.norm(d) < 1e-9:
            raise AracmmError("--direction must be a non-zero vector")
        d /= np.linalg.norm(d)
        return d

    def ends(self) -> tuple[F64, F64]:
        """The approach's start and the search's end (ball centres, mm)."""
        d = self.direction_unit
        at = np.asarray(self.at_mm, dtype=float)
        r = self.tip_radius_mm
        return at - (self.standoff_mm + r) * d, at + (self.max_travel_mm - r) * d


def check_probe_point(s: ProbePointSettings, approach: Any = None) -> None:
    """A valid direction, repeats and lengths, the start and the end reachable with the probe
    along the direction (or along ``approach``, e.g. straight down for a touch made
    sideways); or an error, before any motion."""
    d = s.direction_unit
    if s.repeat < 1:
        raise AracmmError(f"--repeat must be at least 1, got {s.repeat}")
    for name, v in (("standoff", s.standoff_mm), ("max-travel", s.max_travel_mm),
                    ("speed", s.speed_mm_s)):  # fmt: skip
        if not v > 0:
            raise AracmmError(f"--{name} must be positive, got {v:g}")
    vmax = float(s.model.motion.tool_max_speed_mm_s)
    if s.speed_mm_s > vmax:
        raise AracmmError(
            f"--speed {s.speed_mm_s:g} mm/s is faster than the arm's straight-line limit"
            f" {vmax:g} mm/s (motion.tool_max_speed_mm_s)"
        )
    if s.speed_mm_s < MIN_PROBE_SPEED_MM_S:
        raise AracmmError(
            f"--speed {s.speed_mm_s:g} mm/s is slower than the arm can probe at a steady speed"
            f" (at least {MIN_PROBE_SPEED_MM_S:g} mm/s)"
        )
    for where, p in zip(("start", "end"), s.ends(), strict=True):
        check_reachable(s.model, p[None], f"the approach {where}",
                        approach=d if approach is None else approach,
                        template="unreachable: {what} {why}")  # fmt: skip


@dataclass(frozen=True)
class ProbePointResult:
    """The ball centres ``(n, 3)`` and touched points of the repeats (``to_dict``: the
    command's JSON: means, and with repeats the statistics along the approach, from the
    expected point, and per axis)."""

    settings: ProbePointSettings
    centres: F64

    def to_dict(self) -> dict[str, Any]:
        s, cs = self.settings, self.centres
        d = s.direction_unit
        pts = cs + s.tip_radius_mm * d
        along = pts @ d
        out: dict[str, Any] = {
            "centre": cs.mean(axis=0) if len(cs) > 1 else cs[0],
            "point": pts.mean(axis=0) if len(pts) > 1 else pts[0],
            "direction": d,
            "n": len(cs),
            "touches": pts,
        }
        if len(cs) > 1:
            at = np.asarray(s.at_mm, dtype=float)
            out["along_direction"] = touch_statistics(along - float(at @ d))
            out["per_axis"] = {ax: touch_statistics(pts[:, i]) for i, ax in enumerate("xyz")}
        return out


def run_probe_point(
    machine: Machine, s: ProbePointSettings, approach: Any = None
) -> ProbePointResult:
    """Travel to the start, then ``repeat`` cycles, each back to the standoff after its
    touch (checked first: :func:`check_probe_point`). ``machine``: the probe along the
    direction (``ArmMachine(arm, s.direction_unit)``)."""
    check_probe_point(s, approach)
    d = s.direction_unit
    start, end = s.ends()
    cycle = ProbeCycle(double_touch=not s.single_touch, touch_speed=s.speed_mm_s, vernier=s.vernier)
    centres = []
    machine.travel(start, TRAVEL_SPEED_MM_S)
    for _ in range(s.repeat):
        c = touch(machine, end, d, cycle, backoff_speed=cycle.touch_speed)
        centres.append(c)
        machine.move(c - s.standoff_mm * d, TRAVEL_SPEED_MM_S)
    return ProbePointResult(s, np.array(centres))
