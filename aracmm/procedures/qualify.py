"""Probe qualification on a reference sphere (``aracmm qualify``): the effective tip diameter,
the tool offset and the trigger lag, written into the config's ``[probe]`` table.

The sphere's pattern is touched with the nominal tip (:func:`~aracmm.procedures.sphere.
touch_sphere`); the effective tip radius is ``R_fit - D_cal / 2``. Then the sphere's centre is
located (5 touches) with the probe spun about its axis to each of the spins: a ball off the J6
axis moves the centre with the spin, which :func:`aracmm.metrology.fit_tool_offset` turns into
the ball's position in the flange frame across the axis. Between the two, with ``lag``, the
trigger lag (:mod:`aracmm.procedures.lag`): how much farther a faster touch goes before the
probe reports it, so that touches at other speeds than the qualification's are corrected to
it. Lengths in mm, angles in degrees.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from aracmm import kinematics as K
from aracmm.errors import AracmmError
from aracmm.fitting import fit_sphere
from aracmm.machine import Machine, ProbeMissed, check_reachable
from aracmm.metrology import (
    METHOD_NOTE,
    ToolQualification,
    fit_tool_offset,
    orientation_rotation,
    sphere_pattern,
    sphere_route,
    travel_top,
)
from aracmm.procedures.artefacts import locate_sphere, sphere_missed, travel_over
from aracmm.procedures.lag import LagResult, LagSettings, check_lag, measure_lag
from aracmm.procedures.sphere import SphereSettings, check_sphere, touch_sphere

F64 = NDArray[np.float64]

#: The largest tool correction (mm) qualification accepts: more means a mounting problem.
MAX_TOOL_CORRECTION_MM = 5.0


def parse_spins(text: str) -> tuple[float, ...]:
    """``--spins``: J6 spins (deg) separated by commas, two or more, or ``none`` (empty)."""
    if text.strip().lower() == "none":
        return ()
    try:
        spins = [float(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise AracmmError(f"--spins must be numbers separated by commas, got {text!r}") from None
    if len(spins) < 2 or not all(math.isfinite(s) for s in spins):
        raise AracmmError("--spins needs 2 or more finite angles (deg), or 'none'")
    return tuple(spins)


@dataclass(frozen=True)
class QualifySettings:
    """Qualification: the sphere (``sphere``, planned with the nominal tip radius), the J6
    spins (deg; empty: the tip diameter only), the config file to write (``path``; not written
    with ``write`` false), the trigger lag's measurement (None: not measured). The machine's
    model must carry no trigger lag (:func:`without_lag`): qualification measures raw touches,
    and the diameter it writes is the one at ``sphere.touch_speed_mm_s``."""

    sphere: SphereSettings
    spins_deg: tuple[float, ...]
    path: str
    write: bool = True
    #: the trigger lag's measurement (:mod:`~aracmm.procedures.lag`); None: not measured
    lag: LagSettings | None = None

    def rotations(self) -> list[F64]:
        """The tool rotation (base frame) of each spin, probe pointing down."""
        c = np.asarray(self.sphere.center_mm, dtype=float)
        return [orientation_rotation(c, -1, 0.0, s) for s in self.spins_deg]


def without_lag(model: Any) -> Any:
    """``model`` with its probe's trigger lag taken out (touches as the board latched them)."""
    from dataclasses import replace

    probe = replace(model.probe, trigger_lag_s=0.0, lag_reference_speed_mm_s=0.0)
    return replace(model, probe=probe)


def check_qualify(s: QualifySettings) -> None:
    """Every spin's 5-point route, then the sphere's pattern (:func:`check_sphere`),
    reachable; or an error, before any motion. A calibrated config is not written: its
    ``[calibration]`` identified the ball's position and diameter together with the arm and
    supersedes ``[probe]`` (docs/calibration.md), so a qualification written there would
    change nothing, or worse, move the ball the calibration already placed."""
    sp = s.sphere
    if s.write and getattr(sp.model, "calibration", None) is not None:
        raise AracmmError(
            f"{s.path}: this config is calibrated, and its [calibration] holds the probe"
            " ball's position and diameter identified with the arm; after changing the stylus"
            " calibrate again (aracmm calibrate), or add --no-write to only measure"
        )
    c = np.asarray(sp.center_mm, dtype=float)
    d, r = sp.diameter_mm, sp.tip_radius_mm
    if s.spins_deg:
        route = sphere_route(sphere_pattern(c, d, r, "5"), c, d, r)
        for spin, rot in zip(s.spins_deg, s.rotations(), strict=True):
            check_reachable(sp.model, route, f"spin {spin:g}: the sphere", rotation=rot)
    check_sphere(sp)
    if s.lag is not None:
        check_lag(sp.model, c, d, r, s.lag)


@dataclass(frozen=True)
class QualifyResult:
    """What qualification found and wrote (``to_dict``: the command's JSON)."""

    settings: QualifySettings
    effective_tip_radius_mm: float
    sphere_center: F64
    form_mm: float
    n_points: int
    spin_centres: F64
    tool_before_mm: F64
    tool_mm: F64 | None
    tool: ToolQualification | None
    backup: Path | None
    lag: LagResult | None = None

    @property
    def lag_written_s(self) -> float | None:
        """The trigger lag written (s): the fitted one, a negative one (the noise about a lag
        too small to measure) as 0."""
        return None if self.lag is None else max(self.lag.fit.lag_s, 0.0)

    def to_dict(self) -> dict[str, Any]:
        s, tq = self.settings, self.tool
        return {
            "method": METHOD_NOTE,
            "config": s.path,
            "nominal_tip_diameter_mm": 2.0 * s.sphere.tip_radius_mm,
            "effective_tip_diameter_mm": 2.0 * self.effective_tip_radius_mm,
            "sphere_center": self.sphere_center,
            "form_mm": self.form_mm,
            "n_points": self.n_points,
            "touch_speed_mm_s": s.sphere.touch_speed_mm_s,
            "spins_deg": list(s.spins_deg),
            "spin_centres": self.spin_centres if s.spins_deg else [],
            "tool_mm_before": self.tool_before_mm,
            "qualified_tool_mm": self.tool_mm,
            "tool_correction_mm": tq.delta if tq else None,
            "tool_axes_qualified": ["xyz"[i] for i in range(3) if tq and tq.observable[i]],
            "tool_residual_mm": self.tool_residual_mm,
            "trigger_lag": (
                None
                if self.lag is None
                else {
                    **self.lag.to_dict(),
                    "written_s": self.lag_written_s,
                    "reference_speed_mm_s": s.sphere.touch_speed_mm_s,
                }
            ),
            "backup": str(self.backup) if self.backup else None,
        }

    def lines_of_text(self) -> list[str]:
        """What ``aracmm qualify`` prints."""
        s, out = self.settings, self.to_dict()
        r_eff, r_nom, v = (
            self.effective_tip_radius_mm,
            s.sphere.tip_radius_mm,
            s.sphere.touch_speed_mm_s,
        )
        lines = [
            f"effective tip diameter {2 * r_eff:.4f} mm (nominal {2 * r_nom:g} mm), from"
            f" {self.n_points} touches at {v:g} mm/s; form {self.form_mm:.4f} mm"
        ]
        tq, tool = self.tool, self.tool_mm
        if tq is not None and tool is not None:
            lines.append(
                f"tool (ball centre in the flange frame) {tool[0]:.4f} {tool[1]:.4f}"
                f" {tool[2]:.4f} mm: moved {tq.delta[0]:+.4f} {tq.delta[1]:+.4f}"
                f" {tq.delta[2]:+.4f} mm (qualified along {', '.join(out['tool_axes_qualified'])};"
                f" {len(s.spins_deg)} spins, centres agree to {out['tool_residual_mm']:.4f} mm"
                " after)"
            )
        if self.lag is not None and s.lag is not None:
            f = self.lag.fit
            lines.append(
                f"trigger lag {f.lag_s * 1e3:.3f} ms (+- {f.lag_sd_s * 1e3:.3f}): a touch at 30"
                f" mm/s goes {f.lag_s * (30.0 - v) * 1e3:+.1f} um farther than one at {v:g}"
                f" mm/s; from {f.n} searches at {', '.join(f'{x:g}' for x in s.lag.speeds_mm_s)}"
                " mm/s"
            )
        if self.backup:
            lines.append(f"written to {s.path} (backup {self.backup})")
        return lines

    @property
    def tool_residual_mm(self) -> float | None:
        """The largest scatter of the spins' centres left after the tool correction (mm)."""
        return float(np.abs(self.tool.residuals).max()) if self.tool else None


def _spin_centres(machine: Machine, s: QualifySettings, c: F64) -> tuple[F64, F64]:
    """The sphere's centre found at each spin, and the flange's rotation at each."""
    sp = s.sphere
    kin = sp.model.kinematics
    d, r = sp.diameter_mm, sp.tip_radius_mm
    to_flange = kin.flange_T_tool[:3, :3].T
    found, flange = [], []
    top = travel_top(c, d, r)
    for rot in s.rotations():
        travel_over(machine, top, rotation=rot)
        flange.append(K.fk(kin, machine.joints()[None])[0, :3, :3] @ to_flange)
        found.append(
            locate_sphere(machine, c, d, r, touch_speed=sp.touch_speed_mm_s, vernier=sp.vernier)[0]
        )
    return np.array(found), np.array(flange)


def run_qualify(machine: Machine, s: QualifySettings) -> QualifyResult:
    """Qualify (checked first: :func:`check_qualify`) and, with ``write``, write the result
    into the config (a timestamped backup kept)."""
    from aracmm.config import write_probe_qualification

    check_qualify(s)
    sp = s.sphere
    d, r_nom = sp.diameter_mm, sp.tip_radius_mm
    _, centres, c = touch_sphere(machine, sp)
    fit = fit_sphere(centres)
    lag = None
    try:
        if s.lag is not None:  # in the pattern's orientation, before the spins turn the probe
            lag = measure_lag(machine, fit.center, d, r_nom, s.lag, sp.model)
        spin_centres, flange_rots = _spin_centres(machine, s, c)
    except ProbeMissed as exc:
        raise sphere_missed(exc) from None
    r_eff = fit.radius - d / 2.0
    if not 0.0 < r_eff < 2.0 * r_nom:
        raise AracmmError(
            f"qualification gave an effective tip radius of {r_eff:.4f} mm for a {r_nom:g} mm"
            " ball: check --center, --diameter and the sphere"
        )
    old_tool = sp.model.probe.tool_mm()
    tool = None
    tq = None
    if s.spins_deg:
        tq = fit_tool_offset(spin_centres, flange_rots)
        if float(np.linalg.norm(tq.delta)) > MAX_TOOL_CORRECTION_MM:
            raise AracmmError(
                f"qualification moved the tool by {np.linalg.norm(tq.delta):.2f} mm: check the"
                " probe's mounting and the config's [probe] length_mm and offset_mm"
            )
        tool = old_tool + tq.delta
    lag_w = None if lag is None else (max(lag.fit.lag_s, 0.0), sp.touch_speed_mm_s)
    backup = (
        write_probe_qualification(s.path, 2.0 * r_eff, tool_mm=tool, trigger_lag=lag_w)
        if s.write
        else None
    )
    return QualifyResult(
        s,
        r_eff,
        fit.center,
        fit.form,
        len(centres),
        spin_centres,
        old_tool,
        tool,
        tq,
        backup,
        lag,
    )
