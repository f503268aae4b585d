"""The arm model: frozen dataclasses loaded from TOML and validated eagerly with bounds.

A config file describes one arm (see ``configs/ar3.toml``): six ``[[joint]]`` tables (standard
DH parameters, joint limits, steps over the range, homing direction, rest angle, speed and
acceleration limits), a ``[probe]`` table (stylus length, tip ball, offset) and an optional
``[motion]`` table (tool speed and acceleration limits, straight-line tolerance, pre-send check
thresholds; every key of it has a default, see :class:`MotionLimits`). Every other key is
required unless marked optional below; an unknown key, a wrong type or a value out of bounds is a
:class:`~aracmm.errors.ConfigError` whose message names the file, the key and the problem, e.g.
``configs/bad.toml: joint[3].max_deg: must be greater than min_deg (1.0), got -5.0``.
Joints are numbered from 1, as J1..J6.

Units: lengths in mm, angles in degrees, speeds in deg/s (mm/s for the tool), accelerations in
deg/s^2 (mm/s^2), segment durations in ms.
"""

from __future__ import annotations

import math
import os
import tomllib
from dataclasses import dataclass, field, replace
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from aracmm.errors import ConfigError
from aracmm.tomltable import _REQUIRED, TomlTable

N_JOINTS = 6
HOME_DIRECTIONS = ("min", "max")
#: Where the default model is looked for, after ``--config`` and ``$ARACMM_CONFIG``.
DEFAULT_CONFIG_NAME = "ar3.toml"


@dataclass(frozen=True)
class Joint:
    """One revolute joint: standard DH link ``Rz(theta_offset + q) Tz(d) Tx(a) Rx(alpha)``."""

    name: str
    theta_offset_deg: float
    alpha_deg: float
    d_mm: float
    a_mm: float
    min_deg: float
    max_deg: float
    steps_over_range: int
    home: str
    rest_deg: float
    max_speed_deg_s: float
    max_accel_deg_s2: float

    @property
    def range_deg(self) -> float:
        return self.max_deg - self.min_deg

    @property
    def steps_per_deg(self) -> float:
        """Steps per degree, from ``steps_over_range / (max - min)`` (AR3 convention)."""
        return self.steps_over_range / self.range_deg

    @property
    def deg_per_step(self) -> float:
        return self.range_deg / self.steps_over_range


@dataclass(frozen=True)
class Probe:
    """A touch-trigger probe along the flange axis.

    The tool frame (``flange_T_tool``) has its origin at the centre of the tip ball and its z axis
    pointing out of the probe, along the direction of approach. ``length_mm`` is the distance from
    the flange face to the ball centre; ``offset_mm`` is an extra translation of the ball centre in
    the flange frame (zero nominally): together they describe the probe as built, which is what
    the simulator's ball follows. ``qualified_tool_mm``, written by ``aracmm qualify``, is where
    the ball centre was measured to be (flange frame); the host's kinematics use it when present.
    """

    length_mm: float
    tip_diameter_mm: float
    offset_mm: tuple[float, float, float] = (0.0, 0.0, 0.0)
    #: written by ``aracmm qualify``: the diameter the probe behaves as if it had, measuring a
    #: reference sphere at the measuring speed (it absorbs the mean pre-travel); None: nominal
    effective_tip_diameter_mm: float | None = None
    #: written by ``aracmm qualify``: the ball centre in the flange frame as measured on a
    #: reference sphere at several J6 spins; None: nominal (``length_mm`` and ``offset_mm``)
    qualified_tool_mm: tuple[float, float, float] | None = None
    #: the stylus shaft: diameter, and length from the ball centre back to the probe body (mm;
    #: absent from the file: these, cut to half the tip diameter and half ``length_mm``)
    stylus_diameter_mm: float = 2.0
    stylus_length_mm: float = 30.0
    #: the probe body: a cylinder of this diameter (mm) from the stylus end up to the flange
    #: (``length_mm`` from the ball centre); rigid, no switch (the collision model,
    #: :mod:`aracmm.inspection.collision`, and the simulator's crash)
    body_diameter_mm: float = 25.0
    #: written by ``aracmm qualify --lag-speeds``: the trigger lag (s), how much farther a
    #: touch goes per mm/s of speed before the probe reports it (:mod:`aracmm.trigger`), and
    #: the speed (mm/s) the effective diameter was qualified at; each touch is moved back along
    #: its approach by ``trigger_lag_s * (speed - lag_reference_speed_mm_s)``
    trigger_lag_s: float = 0.0
    lag_reference_speed_mm_s: float = 0.0

    @property
    def tip_radius_mm(self) -> float:
        """The ball's physical radius (what the simulator's ball has)."""
        return self.tip_diameter_mm / 2.0

    @property
    def lag_qualified(self) -> bool:
        """Whether ``aracmm qualify`` measured the trigger lag (it writes the reference speed,
        which is positive, with it)."""
        return self.lag_reference_speed_mm_s > 0.0

    @property
    def effective_tip_radius_mm(self) -> float:
        """The radius to compensate measurements with: qualified, else nominal."""
        d = self.effective_tip_diameter_mm
        return (d if d is not None else self.tip_diameter_mm) / 2.0

    def nominal_tool_mm(self) -> np.ndarray:
        """The ball centre in the flange frame as built: ``offset_mm + (0, 0, -length_mm)``."""
        return np.array(self.offset_mm) + np.array([0.0, 0.0, -self.length_mm])

    def tool_mm(self) -> np.ndarray:
        """The ball centre in the flange frame the host measures with: qualified, else nominal."""
        q = self.qualified_tool_mm
        return np.array(q, dtype=float) if q is not None else self.nominal_tool_mm()

    def flange_T_tool(self, *, physical: bool = False) -> np.ndarray:
        """The ``(4, 4)`` tool frame in the flange frame (``physical``: as built, ignoring the
        qualification; what the simulator's true arm carries).

        The AR3 flange frame's z axis points back into the flange, so the ball centre sits at
        ``z = -length``, and the tool frame is turned half a revolution about x so that its z axis
        points away from the flange.
        """
        t = np.diag([1.0, -1.0, -1.0, 1.0])
        t[:3, 3] = self.nominal_tool_mm() if physical else self.tool_mm()
        return t


@dataclass(frozen=True)
class MotionLimits:
    """The ``[motion]`` table: limits and tolerances of planned moves (see docs/motion.md).

    Tool limits bind straight lines (joint-interpolated moves obey only the joint limits);
    every joint's own ``max_speed_deg_s`` / ``max_accel_deg_s2`` always applies as well.
    """

    #: Largest speed of the probe tip along a straight line (mm/s).
    tool_max_speed_mm_s: float = 100.0
    #: Largest acceleration of the probe tip along a straight line (mm/s^2).
    tool_max_accel_mm_s2: float = 300.0
    #: Largest angular speed of the tool's orientation along a line (deg/s).
    tool_max_rot_speed_deg_s: float = 45.0
    #: Largest angular acceleration of the tool's orientation along a line (deg/s^2).
    tool_max_rot_accel_deg_s2: float = 180.0
    #: Largest planned distance of the tip from the line between segment ends (mm).
    line_tolerance_mm: float = 0.02
    #: Smallest allowed conditioning of the arm (kinematics.arm_conditioning) along a line.
    min_conditioning: float = 0.01
    #: Largest change of any joint within one segment, and between neighbouring check
    #: samples (a bigger jump there is a branch switch or a flip) (deg).
    max_joint_step_deg: float = 2.0
    #: Spacing of the pre-send check samples along a line (mm) ...
    check_spacing_mm: float = 1.0
    #: ... and along its rotation (deg).
    check_spacing_deg: float = 1.0
    #: Shortest segment (ms): bounds the segment rate the link and the board must sustain.
    min_segment_ms: float = 10.0
    #: Longest segment while the speed ramps up or down (ms): the firmware runs each segment
    #: at a constant rate, so a ramp is a staircase with steps this long.
    accel_segment_ms: float = 20.0


@dataclass(frozen=True)
class Calibration:
    """The ``[calibration]`` table ``aracmm calibrate --write`` writes: small corrections to
    the nominal arm (docs/calibration.md has the chain), with lengths in mm and angles in
    degrees; ``joints`` is ``(6, 6)``: per joint dtheta (its zero), dd, da, dalpha, dbeta and
    play (half its backlash; absent in older files: zero).
    ``reference_*``: the reference sphere as the calibration measured it (its centre in the
    calibrated frame), for ``aracmm calibrate --rezero``; ``reference_poses``: the poses a
    re-reference repeats (each the tool rotation, row-major, and the IK branch) and
    ``reference_residuals_mm`` what their touches measured with this model (one per touch,
    five a pose), so that a re-reference compares like with like. ``probe_diameter_mm``: the
    probe ball's effective diameter for touches along the probe axis, identified with the arm
    (None: the ``[probe]`` table's); when set it supersedes ``[probe]
    effective_tip_diameter_mm``, because the tool offset was identified together with it. The
    rest is what the calibration reported, kept for the record."""

    base_mm: tuple[float, float, float] = (0.0, 0.0, 0.0)
    base_deg: tuple[float, float, float] = (0.0, 0.0, 0.0)
    joints: tuple[tuple[float, ...], ...] = ((0.0,) * 6,) * 6  # CALIBRATION_JOINT_KEYS
    tool_mm: tuple[float, float, float] = (0.0, 0.0, 0.0)
    date: str = ""
    reference_center_mm: tuple[float, float, float] | None = None
    reference_diameter_mm: float | None = None
    reference_poses: tuple[tuple[float, ...], ...] | None = None
    reference_residuals_mm: tuple[float, ...] | None = None
    probe_diameter_mm: float | None = None
    heldout_rms_mm: float | None = None
    heldout_max_mm: float | None = None
    condition_number: float | None = None

    def params_dict(self) -> dict[str, Any]:
        """The corrections in the layout of ``CalibrationParams.to_dict`` / ``from_dict``."""
        return {
            "base_mm": list(self.base_mm),
            "base_deg": list(self.base_deg),
            "joints": [dict(zip(JOINT_TERMS, row, strict=True)) for row in self.joints],
            "tool_mm": list(self.tool_mm),
        }

    def with_params(self, d: dict[str, Any]) -> Calibration:
        """A copy with the corrections of ``d`` (the layout of :meth:`params_dict`)."""
        return replace(
            self,
            base_mm=tuple(float(x) for x in d["base_mm"]),  # type: ignore[arg-type]
            base_deg=tuple(float(x) for x in d["base_deg"]),  # type: ignore[arg-type]
            joints=tuple(tuple(float(j[t]) for t in JOINT_TERMS) for j in d["joints"]),
            tool_mm=tuple(float(x) for x in d["tool_mm"]),  # type: ignore[arg-type]
        )


#: ``[calibration]`` per-joint keys, their unit and bound.
CALIBRATION_JOINT_KEYS: tuple[tuple[str, float], ...] = (
    ("dtheta_deg", 10.0),
    ("dd_mm", 20.0),
    ("da_mm", 20.0),
    ("dalpha_deg", 5.0),
    ("dbeta_deg", 5.0),
    ("play_deg", 1.0),
)
#: The per-joint corrections, in the order of a ``Calibration.joints`` row.
JOINT_TERMS: tuple[str, ...] = tuple(key for key, _ in CALIBRATION_JOINT_KEYS)


@dataclass(frozen=True)
class ArmModel:
    """The whole arm: joints J1..J6, the probe, motion limits, its calibration (None: the
    nominal arm), and where it was loaded from."""

    name: str
    joints: tuple[Joint, ...]
    probe: Probe
    source: str = field(default="<memory>", compare=False)
    motion: MotionLimits = field(default_factory=MotionLimits)
    calibration: Calibration | None = None

    @property
    def rest_deg(self) -> np.ndarray:
        return np.array([j.rest_deg for j in self.joints])

    @property
    def limits_deg(self) -> np.ndarray:
        """``(6, 2)`` joint limits (deg): column 0 min, column 1 max."""
        return np.array([[j.min_deg, j.max_deg] for j in self.joints])

    @property
    def steps_per_deg(self) -> np.ndarray:
        return np.array([j.steps_per_deg for j in self.joints])

    @cached_property
    def kinematics(self) -> Any:  # -> aracmm.kinematics.Kinematics (import kept lazy)
        from aracmm.kinematics import Kinematics

        return Kinematics.from_model(self)


# --------------------------------------------------------------------------------------------
# loading and validation


def _parse_joint(data: Any, path: str, index: int) -> Joint:
    where = f"joint[{index}]"
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: {where}: must be a table")
    t = TomlTable(data, path, where)
    name = t.string("name")
    theta = t.number("theta_offset_deg", -360.0, 360.0)
    alpha = t.number("alpha_deg", -360.0, 360.0)
    d = t.number("d_mm", -5000.0, 5000.0)
    a = t.number("a_mm", -5000.0, 5000.0)
    lo = t.number("min_deg", -360.0, 360.0)
    hi = t.number("max_deg", -360.0, 360.0)
    if hi <= lo:
        raise t.fail("max_deg", f"must be greater than min_deg ({lo:g}), got {hi:g}")
    if hi - lo > 360.0:
        raise t.fail("max_deg", f"the range max_deg - min_deg must be <= 360, got {hi - lo:g}")
    steps = t.integer("steps_over_range", 1, 100_000_000)
    home = t.string("home", HOME_DIRECTIONS)
    rest = t.number("rest_deg", -360.0, 360.0)
    if not lo <= rest <= hi:
        raise t.fail("rest_deg", f"must lie within [{lo:g}, {hi:g}], got {rest:g}")
    speed = t.number("max_speed_deg_s", 0.0, 3600.0, lo_open=True, least=0.1)
    accel = t.number("max_accel_deg_s2", 0.0, 36000.0, lo_open=True, least=1.0)
    if speed * steps / (hi - lo) > 100_000:
        raise t.fail(
            "max_speed_deg_s",
            f"{speed:g} deg/s is {speed * steps / (hi - lo):.0f} steps/s; the limit is 100000",
        )
    t.finish()
    return Joint(name, theta, alpha, d, a, lo, hi, steps, home, rest, speed, accel)


def _parse_probe(data: dict[str, Any], path: str) -> Probe:
    t = TomlTable(data, path, "probe")
    length = t.number("length_mm", 0.0, 1000.0)
    tip = t.number("tip_diameter_mm", 0.0, 50.0, lo_open=True, least=0.1)
    offset = t.vector3("offset_mm", 100.0, (0.0, 0.0, 0.0))
    eff = (
        t.number("effective_tip_diameter_mm", 0.0, 50.0, lo_open=True)
        if "effective_tip_diameter_mm" in t.data
        else None
    )
    qual = (
        t.vector3("qualified_tool_mm", 1000.0, (0.0, 0.0, 0.0))
        if "qualified_tool_mm" in t.data
        else None
    )
    d = Probe(length, tip)
    # the defaults, cut down for a probe too small for them (a tiny ball, a short tool)
    stylus_d = t.number(
        "stylus_diameter_mm", 0.0, 50.0, lo_open=True, default=min(d.stylus_diameter_mm, tip / 2)
    )
    stylus_l = t.number(
        "stylus_length_mm",
        0.0,
        1000.0,
        lo_open=True,
        default=min(d.stylus_length_mm, length / 2) if length > 0 else d.stylus_length_mm,
    )
    body_d = t.number("body_diameter_mm", 0.0, 500.0, lo_open=True, default=d.body_diameter_mm)
    lag = t.number("trigger_lag_s", 0.0, 0.05, default=0.0)
    lag_ref = t.number("lag_reference_speed_mm_s", 0.0, 1000.0, default=0.0)
    t.finish()
    if stylus_d >= tip:
        raise ConfigError(
            f"{path}: probe.stylus_diameter_mm: must be smaller than tip_diameter_mm"
            f" ({tip:g}), got {stylus_d:g}"
        )
    if stylus_l >= length:
        raise ConfigError(
            f"{path}: probe.stylus_length_mm: must be shorter than length_mm ({length:g}: the"
            f" probe body runs from the stylus end to the flange), got {stylus_l:g}"
        )
    return Probe(length, tip, offset, eff, qual, stylus_d, stylus_l, body_d, lag, lag_ref)


def _parse_motion(data: Any, path: str) -> MotionLimits:
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: motion: must be a table, got {type(data).__name__}")
    t = TomlTable(data, path, "motion")
    d = MotionLimits()
    out = MotionLimits(
        tool_max_speed_mm_s=t.number(
            "tool_max_speed_mm_s",
            0.0,
            2000.0,
            lo_open=True,
            default=d.tool_max_speed_mm_s,
            least=1.0,
        ),
        tool_max_accel_mm_s2=t.number(
            "tool_max_accel_mm_s2",
            0.0,
            50_000.0,
            lo_open=True,
            default=d.tool_max_accel_mm_s2,
            least=1.0,
        ),
        tool_max_rot_speed_deg_s=t.number(
            "tool_max_rot_speed_deg_s",
            0.0,
            3600.0,
            lo_open=True,
            default=d.tool_max_rot_speed_deg_s,
            least=0.1,
        ),
        tool_max_rot_accel_deg_s2=t.number(
            "tool_max_rot_accel_deg_s2",
            0.0,
            36_000.0,
            lo_open=True,
            default=d.tool_max_rot_accel_deg_s2,
            least=1.0,
        ),
        line_tolerance_mm=t.number("line_tolerance_mm", 1e-4, 10.0, default=d.line_tolerance_mm),
        min_conditioning=t.number("min_conditioning", 0.0, 0.5, default=d.min_conditioning),
        max_joint_step_deg=t.number("max_joint_step_deg", 0.01, 30.0, default=d.max_joint_step_deg),
        check_spacing_mm=t.number("check_spacing_mm", 0.01, 50.0, default=d.check_spacing_mm),
        check_spacing_deg=t.number("check_spacing_deg", 0.01, 30.0, default=d.check_spacing_deg),
        min_segment_ms=t.number("min_segment_ms", 1.0, 65.0, default=d.min_segment_ms),
        accel_segment_ms=t.number("accel_segment_ms", 1.0, 65.0, default=d.accel_segment_ms),
    )
    if out.accel_segment_ms < out.min_segment_ms:
        raise t.fail(
            "accel_segment_ms",
            f"must be >= min_segment_ms ({out.min_segment_ms:g}), got {out.accel_segment_ms:g}",
        )
    t.finish()
    return out


def parse_model(data: dict[str, Any], path: str = "<memory>") -> ArmModel:
    """Validate a parsed TOML document and build the :class:`ArmModel`."""
    top = TomlTable(data, path, "")
    name = top.string("name")
    raw_joints = top._raw("joint", _REQUIRED)
    if not isinstance(raw_joints, list) or len(raw_joints) != N_JOINTS:
        n = len(raw_joints) if isinstance(raw_joints, list) else "not a list"
        raise ConfigError(f"{path}: joint: need exactly {N_JOINTS} [[joint]] tables, got {n}")
    joints = tuple(_parse_joint(j, path, i + 1) for i, j in enumerate(raw_joints))
    probe = _parse_probe(top.subtable("probe"), path)
    motion = _parse_motion(top._raw("motion", {}), path)
    calibration = None
    if "calibration" in top.data:
        calibration = _parse_calibration(top.subtable("calibration"), path)
        if calibration.probe_diameter_mm is not None:  # identified with the arm: it rules
            probe = replace(probe, effective_tip_diameter_mm=calibration.probe_diameter_mm)
    top.finish()
    model = ArmModel(name, joints, probe, source=path, motion=motion, calibration=calibration)
    _check_structure(model, path)
    return model


def _vector(t: TomlTable, name: str, n: int, bound: float) -> tuple[float, ...]:
    v = t._raw(name, [0.0] * n)
    if (
        not isinstance(v, list)
        or len(v) != n
        or any(isinstance(x, bool) or not isinstance(x, int | float) for x in v)
    ):
        raise t.fail(name, f"must be a list of {n} numbers, got {v!r}")
    if any(not math.isfinite(x) or abs(x) > bound for x in v):
        raise t.fail(name, f"each value must be finite and within +-{bound:g}")
    return tuple(float(x) for x in v)


def _parse_calibration(raw: dict[str, Any], path: str) -> Calibration:
    t = TomlTable(raw, path, "calibration", "docs/calibration.md")
    cols = [_vector(t, key, N_JOINTS, bound) for key, bound in CALIBRATION_JOINT_KEYS]
    date = t.data.pop("date", "")
    if not isinstance(date, str):
        raise t.fail("date", "must be a string")
    ref = None
    if "reference_center_mm" in t.data:
        ref = t.vector3("reference_center_mm", 5000.0, (0.0, 0.0, 0.0))
    ref_d = (
        t.number("reference_diameter_mm", 0.0, 500.0, lo_open=True)
        if "reference_diameter_mm" in t.data
        else None
    )
    poses, residuals = _reference_poses(t)
    probe_d = (
        t.number("probe_diameter_mm", 0.0, 100.0, lo_open=True)
        if "probe_diameter_mm" in t.data
        else None
    )
    info = {
        k: (t.number(k, 0.0, 1e12) if k in t.data else None)
        for k in ("heldout_rms_mm", "heldout_max_mm", "condition_number")
    }
    out = Calibration(
        base_mm=_vector(t, "base_mm", 3, 50.0),  # type: ignore[arg-type]
        base_deg=_vector(t, "base_deg", 3, 10.0),  # type: ignore[arg-type]
        joints=tuple(tuple(c[i] for c in cols) for i in range(N_JOINTS)),
        tool_mm=_vector(t, "tool_mm", 3, 20.0),  # type: ignore[arg-type]
        date=date,
        reference_center_mm=ref,
        reference_diameter_mm=ref_d,
        reference_poses=poses,
        reference_residuals_mm=residuals,
        probe_diameter_mm=probe_d,
        **info,
    )
    t.finish()
    return out


def _reference_poses(
    t: TomlTable,
) -> tuple[tuple[tuple[float, ...], ...] | None, tuple[float, ...] | None]:
    """``reference_poses`` (rows of 9 rotation numbers and a branch 0..7) and
    ``reference_residuals_mm`` (5 a pose), both or neither."""
    if ("reference_poses" in t.data) != ("reference_residuals_mm" in t.data):
        raise t.fail("reference_poses", "needs reference_residuals_mm with it (and back)")
    if "reference_poses" not in t.data:
        return None, None
    rows = t.data.pop("reference_poses")
    ok = isinstance(rows, list) and len(rows) > 0
    ok = ok and all(
        isinstance(r, list)
        and len(r) == 10
        and all(isinstance(x, int | float) and not isinstance(x, bool) for x in r)
        and all(math.isfinite(x) and abs(x) <= 1.0 + 1e-6 for x in r[:9])
        and r[9] in range(8)
        for r in rows
    )
    if ok:
        rot = np.array([r[:9] for r in rows], dtype=float).reshape(-1, 3, 3)
        ok = bool(np.allclose(rot @ np.swapaxes(rot, 1, 2), np.eye(3), atol=1e-6))
    if not ok:
        raise t.fail(
            "reference_poses", "must be rows of 9 rotation numbers (a rotation) and a branch 0..7"
        )
    res = t._raw("reference_residuals_mm", None)
    if (
        not isinstance(res, list)
        or len(res) != 5 * len(rows)
        or any(isinstance(x, bool) or not isinstance(x, int | float) for x in res)
        or any(not math.isfinite(x) or abs(x) > 5.0 for x in res)
    ):
        raise t.fail(
            "reference_residuals_mm",
            f"must be {5 * len(rows)} numbers (mm, 5 a pose), each finite and within +-5",
        )
    return (
        tuple(tuple(float(x) for x in r) for r in rows),
        tuple(float(x) for x in res),
    )


def calibration_toml(cal: Calibration) -> str:
    """The ``[calibration]`` table of ``cal`` as TOML text (what ``--write`` puts in a file)."""

    def vec(v: Any) -> str:
        return "[" + ", ".join(f"{float(x):.9g}" for x in v) + "]"

    lines = [
        "[calibration]              # written by aracmm calibrate (docs/calibration.md)",
        f'date = "{cal.date}"',
        f"base_mm = {vec(cal.base_mm)}",
        f"base_deg = {vec(cal.base_deg)}",
    ]
    for j, (key, _bound) in enumerate(CALIBRATION_JOINT_KEYS):
        lines.append(f"{key} = {vec(row[j] for row in cal.joints)}")
    lines.append(f"tool_mm = {vec(cal.tool_mm)}")
    if cal.reference_center_mm is not None:
        lines.append(f"reference_center_mm = {vec(cal.reference_center_mm)}")
    if cal.reference_poses is not None and cal.reference_residuals_mm is not None:
        # one line: write_calibration finds the table's end at the next line starting "["
        rows = ", ".join(vec(r[:9])[:-1] + f", {int(r[9])}]" for r in cal.reference_poses)
        lines.append(f"reference_poses = [{rows}]")
        lines.append(f"reference_residuals_mm = {vec(cal.reference_residuals_mm)}")
    keys = ("reference_diameter_mm", "probe_diameter_mm", "heldout_rms_mm", "heldout_max_mm")
    for key in (*keys, "condition_number"):
        v = getattr(cal, key)
        if v is not None:
            lines.append(f"{key} = {float(v):.9g}")
    return "\n".join(lines) + "\n"


def _backup(p: Path) -> Path:
    """Copy ``p`` to a timestamped backup beside it, never overwriting an older backup."""
    import shutil
    import time

    stamp = time.strftime("%Y%m%dT%H%M%S")
    backup = p.with_name(f"{p.name}.{stamp}.bak")
    n = 1
    while backup.exists():  # never overwrite an older backup (two runs in one second)
        backup = p.with_name(f"{p.name}.{stamp}-{n}.bak")
        n += 1
    shutil.copy2(p, backup)
    return backup


def _replace_checked(p: Path, body: bytes) -> Path:
    """Back ``p`` up, write ``body`` atomically, and check it loads; if it does not, the old
    file is put back. Returns the backup."""
    import shutil

    from aracmm.io import atomic_write

    backup = _backup(p)

    def write(f: Any) -> None:
        f.write(body)

    atomic_write(p, write)
    try:
        load_model(p)
    except ConfigError:
        shutil.copy2(backup, p)
        raise
    return backup


def write_calibration(path: str | os.PathLike[str], cal: Calibration) -> Path:
    """Write ``cal`` as the ``[calibration]`` table of a config file (replacing the one it
    has; everything else, comments included, stays as it is); returns the backup."""
    p = Path(path)
    lines = p.read_text(encoding="utf-8").splitlines(keepends=True)
    start = next((i for i, ln in enumerate(lines) if ln.strip().startswith("[calibration]")), None)
    if start is not None:
        end = next(
            (i for i in range(start + 1, len(lines)) if lines[i].lstrip().startswith("[")),
            len(lines),
        )
        del lines[start:end]
    text = "".join(lines).rstrip("\n") + "\n\n" + calibration_toml(cal)
    return _replace_checked(p, text.encode("utf-8"))


def _check_structure(model: ArmModel, path: str) -> None:
    """The closed-form IK needs the AR3's structure; say which parameter breaks it."""
    from aracmm.kinematics import structure_problems

    problems = structure_problems(model.joints)
    if problems:
        key, problem = problems[0]
        raise ConfigError(f"{path}: {key}: {problem}")


def data_path(*parts: str) -> Path:
    """A file shipped inside the package (``aracmm/data``): the default arm model, the
    simulator's worlds (``sim/*.toml``) and their meshes (``sim/meshes``)."""
    # The package's directory rather than importlib.resources: the same path for an installed
    # or an editable package (the data is read as plain files, so a zipped package was never
    # served either), without importing importlib.resources at every command's start.
    return Path(__file__).parent.joinpath("data", *parts)


def default_config_path() -> Path:
    """``$ARACMM_CONFIG``, else ``./configs/ar3.toml``, else the default shipped in the
    package (``aracmm config show`` prints it, to copy and edit)."""
    env = os.environ.get("ARACMM_CONFIG")
    if env:
        return Path(env)
    here = Path.cwd() / "configs" / DEFAULT_CONFIG_NAME
    if here.is_file():
        return here
    return data_path(DEFAULT_CONFIG_NAME)


def read_toml(path: Path, missing: str) -> dict[str, Any]:
    """A TOML file's table; a problem is one :class:`ConfigError` line (``missing``: what to
    say when the file does not exist)."""
    shown = str(path)
    try:
        raw = path.read_bytes()
    except FileNotFoundError:
        raise ConfigError(f"{shown}: {missing}") from None
    except OSError as exc:
        raise ConfigError(f"{shown}: cannot read: {exc.strerror or exc}") from None
    try:
        return tomllib.loads(raw.decode("utf-8"))
    except UnicodeDecodeError:
        raise ConfigError(f"{shown}: not a text file (expected TOML)") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{shown}: TOML syntax error: {exc}") from None


def load_model(path: str | os.PathLike[str] | None = None) -> ArmModel:
    """Load and validate an arm model from a TOML file (default: :func:`default_config_path`)."""
    p = Path(path) if path is not None else default_config_path()
    return parse_model(read_toml(p, "no such config file (pass --config FILE)"), str(p))


def write_probe_qualification(
    path: str | os.PathLike[str],
    effective_tip_diameter_mm: float | None = None,
    *,
    tool_mm: ArrayLike | None = None,
    trigger_lag: tuple[float, float] | None = None,
) -> Path:
    """Write the results of ``aracmm qualify`` into the ``[probe]`` table of a config file:
    ``effective_tip_diameter_mm`` and/or ``qualified_tool_mm`` (the ball centre in the flange
    frame) and/or ``trigger_lag`` (``trigger_lag_s``, ``lag_reference_speed_mm_s``). The rest
    of the file (comments included) stays as it is; returns the backup of the old file.

    The new file is written atomically and checked by loading it; if it does not load, the old
    file is put back.
    """
    import re

    values: dict[str, str] = {}
    if effective_tip_diameter_mm is not None:
        values["effective_tip_diameter_mm"] = f"{effective_tip_diameter_mm:.6f}"
    if tool_mm is not None:
        v = np.asarray(tool_mm, dtype=float).reshape(3)
        values["qualified_tool_mm"] = "[" + ", ".join(f"{x:.6f}" for x in v) + "]"
    if trigger_lag is not None:
        values["trigger_lag_s"] = f"{trigger_lag[0]:.7f}"
        values["lag_reference_speed_mm_s"] = f"{trigger_lag[1]:.3f}"
    if not values:
        raise ValueError("nothing to write")
    p = Path(path)
    text = p.read_text(encoding="utf-8")
    lines = text.splitlines(keepends=True)
    start = next((i for i, ln in enumerate(lines) if ln.strip() == "[probe]"), None)
    if start is None:
        raise ConfigError(f"{p}: probe: no [probe] table to write the qualification into")
    for name, value in values.items():
        end = next(
            (i for i in range(start + 1, len(lines)) if lines[i].lstrip().startswith("[")),
            len(lines),
        )
        new_line = f"{name} = {value}            # written by aracmm qualify\n"
        key = re.compile(rf"^\s*{name}\s*=")
        hit = next((i for i in range(start + 1, end) if key.match(lines[i])), None)
        if hit is not None:
            lines[hit] = new_line
            continue
        anchor = re.compile(r"^\s*(tip_diameter_mm|offset_mm|effective_tip_diameter_mm)\s*=")
        after = max((i for i in range(start + 1, end) if anchor.match(lines[i])), default=end - 1)
        lines.insert(after + 1, new_line)
    return _replace_checked(p, "".join(lines).encode("utf-8"))
