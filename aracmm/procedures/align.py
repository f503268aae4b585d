"""Where is the part? Datum alignment on the arm (``aracmm align``): touch the datum features
a plan names, fit the part frame (:mod:`aracmm.compare.datum`), write it to a part-frame file.

A plan is a TOML file (``docs/alignment.md`` has the keys). Three methods:

- ``3-2-1``: ``[primary]``, ``[secondary]``, ``[tertiary]`` tables, each a model plane
  (``plane_point`` and outward ``plane_normal`` in the part frame, mm), the probe's direction
  of travel ``approach`` (base frame) and the base-frame ``points`` to touch (typed or
  taught): at least 3, 2 and 1;
- ``best-fit``: ``model_points`` on the CAD model (part frame) with their outward
  ``model_normals`` (or a ``model`` mesh they are picked on, whose faces give the normals),
  and ``rough``, where the first three of them roughly are on the table (base frame). Every
  point is touched where the rough frame predicts it, along its normal (straight down where
  that is within 60° of it), the fit refined, and
  (``passes = 2``, the default) touched again where the refined frame predicts it;
- ``spheres``: ``model_centres`` (part frame), their ``rough`` positions (base frame) and the
  ``diameter_mm``: each sphere is found near its rough position, touched on the sphere test's
  pattern and fitted.

Every touch is one :func:`aracmm.procedures.probe_point.run_probe_point` cycle (a double touch
unless ``single_touch``), between touches the probe rises to a safe height above every touch
of the plan (``clearance_mm`` above the highest), so that it never crosses the part. Lengths in
mm; the part frame is ``part_T_base`` (part coordinates = ``R @ base + t``).
"""

from __future__ import annotations

import datetime as _dt
import json
import math
import tomllib
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from aracmm import transforms as tf
from aracmm.compare import datum as D
from aracmm.config import TomlTable
from aracmm.errors import AracmmError, ConfigError
from aracmm.fitting import fit_sphere
from aracmm.machine import TRAVEL_SPEED_MM_S, Machine, check_reachable
from aracmm.motion import MoveRefusedError
from aracmm.procedures.probe_point import ProbePointSettings, check_probe_point, run_probe_point
from aracmm.procedures.sphere import SphereSettings, check_sphere, touch_sphere

F64 = NDArray[np.float64]

METHODS = ("3-2-1", "best-fit", "spheres")
#: Where a plan's keys are documented (named when a key is unknown).
PLAN_DOC = "docs/alignment.md"
#: What a part-frame file says it is.
PART_FRAME_KIND = "aracmm part frame"
#: The largest coordinate a plan may hold (mm).
BOUND_MM = 5000.0


class AlignError(AracmmError):
    """A plan that cannot be run, or a part-frame file that cannot be used."""


@dataclass(frozen=True)
class PlaneFeature:
    """One datum plane of a 3-2-1 plan: the model plane (part frame), the probe's direction
    of travel ``approach`` ``(3,)`` and the touches ``points`` ``(n, 3)`` (base frame, mm)."""

    name: str
    plane: D.ModelPlane
    approach: F64
    points: F64


@dataclass(frozen=True)
class AlignPlan:
    """A parsed plan (see the module's docstring); lengths mm, speeds mm/s."""

    method: str
    source: str = "<memory>"
    planes: tuple[PlaneFeature, ...] = ()
    model_points: F64 = field(default_factory=lambda: np.zeros((0, 3)))
    model_normals: F64 = field(default_factory=lambda: np.zeros((0, 3)))
    rough: F64 = field(default_factory=lambda: np.zeros((0, 3)))
    passes: int = 2
    diameter_mm: float = 0.0
    standoff_mm: float = 5.0
    max_travel_mm: float = 10.0
    speed_mm_s: float = 5.0
    single_touch: bool = False
    repeat: int = 1
    clearance_mm: float = 30.0
    vernier: bool = False
    #: the probe pointing down for every touch (a horizontal touch made sideways, as the
    #: sphere test's), instead of along the touch: for low side faces, where a level probe's
    #: body would meet the table
    probe_down: bool = False


# ------------------------------------------------------------------------------- the plan


def _vectors(t: TomlTable, name: str, least: int, required: bool = True) -> F64:
    return np.asarray(t.points3(name, least, BOUND_MM, required=required), dtype=np.float64)


def _direction(t: TomlTable, name: str) -> F64:
    v = np.array(t.vector3(name, 1e6, (0.0, 0.0, 0.0)))
    if np.linalg.norm(v) < 1e-9:
        raise t.fail(name, "must be a non-zero vector")
    return v / np.linalg.norm(v)


def parse_plan(text: str, source: str = "<memory>") -> AlignPlan:
    """A plan from its TOML ``text``; a bad key is one :class:`ConfigError` line naming the
    file and the key. A ``model`` mesh (relative to the plan's folder) is read here to give
    the best-fit points their normals (the closest face's)."""
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{source}: TOML syntax error: {exc}") from None
    top = TomlTable(data, source, "", PLAN_DOC)
    method = top.string("method", METHODS)
    common: dict[str, Any] = {
        "standoff_mm": top.number("standoff_mm", 0.0, 200.0, lo_open=True, default=5.0),
        "max_travel_mm": top.number("max_travel_mm", 0.0, 200.0, lo_open=True, default=10.0),
        "speed_mm_s": top.number("speed_mm_s", 0.0, 1000.0, lo_open=True, default=5.0),
        "single_touch": top.boolean("single_touch", False),
        "vernier": top.boolean("vernier", False),
        "probe_down": top.boolean("probe_down", False),
        "repeat": int(top.number("repeat", 1, 100, default=1)),
        "clearance_mm": top.number("clearance_mm", 0.0, 500.0, lo_open=True, default=30.0),
    }
    plan = AlignPlan(method, source, **common)
    if method == "3-2-1":
        feats = []
        for name, least in (("primary", 3), ("secondary", 2), ("tertiary", 1)):
            t = TomlTable(top.subtable(name), source, name, PLAN_DOC)
            point = np.array(t.vector3("plane_point", BOUND_MM, (0.0, 0.0, 0.0)))
            normal = _direction(t, "plane_normal")
            approach = _direction(t, "approach")
            pts = _vectors(t, "points", least)
            t.finish()
            feats.append(
                PlaneFeature(name, D.ModelPlane.through(point, normal, name), approach, pts)
            )
        plan = replace(plan, planes=tuple(feats))
    elif method == "best-fit":
        mp = _vectors(top, "model_points", 6)
        mn = _vectors(top, "model_normals", 0, required=False)
        mesh = top.data.pop("model", None)
        rough = _vectors(top, "rough", 3)
        passes = int(top.number("passes", 1, 5, default=2))
        if len(rough) != 3:
            raise top.fail(
                "rough", f"give exactly 3 points (the first three model points), got {len(rough)}"
            )
        if len(mn) == 0:
            if not isinstance(mesh, str) or not mesh:
                raise top.fail(
                    "model_normals", "missing: give them, or a model mesh to take them from"
                )
            mn = _normals_from_mesh(Path(source).parent / mesh, mp, source)
        elif len(mn) != len(mp):
            raise top.fail("model_normals", f"one per model point: {len(mn)} for {len(mp)} points")
        if (np.linalg.norm(mn, axis=1) < 1e-9).any():
            raise top.fail("model_normals", "every normal must be a non-zero vector")
        mn = mn / np.linalg.norm(mn, axis=1, keepdims=True)
        plan = replace(plan, model_points=mp, model_normals=mn, rough=rough, passes=passes)
    else:
        mc = _vectors(top, "model_centres", 3)
        rough = _vectors(top, "rough", 3)
        if len(rough) != len(mc):
            raise top.fail(
                "rough", f"one rough position per model centre: {len(rough)} for {len(mc)}"
            )
        d = top.number("diameter_mm", 0.0, 500.0, lo_open=True)
        plan = replace(plan, model_points=mc, rough=rough, diameter_mm=d)
    top.finish()
    return plan


def _normals_from_mesh(path: Path, points: F64, source: str) -> F64:
    from aracmm import io
    from aracmm.compare import MeshIndex
    from aracmm.shapes import Mesh

    try:
        data = io.read_mesh(path)
    except AracmmError as exc:
        raise ConfigError(f"{source}: model: {exc}") from None
    mesh = Mesh(data.vertices, data.faces)
    c = MeshIndex(mesh).closest(points)
    far = c.distance > 0.05
    if far.any():
        i = int(np.argmax(far))
        raise ConfigError(
            f"{source}: model_points[{i + 1}] is {c.distance[i]:.3f} mm from the surface of "
            f"{path.name}: pick the points on the model"
        )
    return mesh.face_normals[c.face]


def load_plan(path: str | Path) -> AlignPlan:
    """:func:`parse_plan` of a file."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ConfigError(f"{p}: no such plan file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{p}: cannot read: {exc}") from None
    return parse_plan(text, str(p))


# ------------------------------------------------------------------------------- touches


@dataclass(frozen=True)
class Touch:
    """One planned touch: the expected surface point and the direction of travel (base frame),
    and which feature it is for."""

    feature: str
    at: F64
    direction: F64


def _xyz(v: F64) -> tuple[float, float, float]:
    return (float(v[0]), float(v[1]), float(v[2]))


def _probe_settings(model: Any, plan: AlignPlan, t: Touch, tip: float) -> ProbePointSettings:
    return ProbePointSettings(
        model, _xyz(t.at), _xyz(t.direction), plan.repeat,
        plan.standoff_mm, plan.max_travel_mm, plan.speed_mm_s, plan.single_touch, tip,
        plan.vernier,
    )  # fmt: skip


def planned_touches(plan: AlignPlan, part_T_base: F64 | None = None) -> list[Touch]:
    """The touches of a plane or best-fit plan: the 3-2-1 points as given; the best-fit model
    points where ``part_T_base`` (default: the rough start) predicts them, along their
    normals. Spheres have no single touches (empty)."""
    if plan.method == "3-2-1":
        return [Touch(f.name, p, f.approach) for f in plan.planes for p in f.points]
    if plan.method == "best-fit":
        t = rough_frame(plan) if part_T_base is None else part_T_base
        base_T_part = D.invert(t)
        at = D.apply(base_T_part, plan.model_points)
        dirs = -(plan.model_normals @ base_T_part[:3, :3].T)
        # within 60 deg of straight down, touched straight down (the AR3's wrist reaches any
        # place that way; the fit uses the ball centre, so the direction does not matter)
        down = dirs[:, 2] < -0.5
        dirs[down] = [0.0, 0.0, -1.0]
        return [
            Touch(f"point #{i + 1}", a, d) for i, (a, d) in enumerate(zip(at, dirs, strict=True))
        ]
    return []


def rough_frame(plan: AlignPlan) -> F64:
    """The rough ``part_T_base`` of a best-fit or spheres plan (three points, Kabsch)."""
    n = 3 if plan.method == "best-fit" else len(plan.rough)
    return D.rough_from_three(plan.model_points[:n], plan.rough[:n])


def safe_height(plan: AlignPlan, tip: float) -> float:
    """The height (base z, mm) the probe rises to between touches: ``clearance_mm`` above the
    highest place any touch starts or ends (ball centres)."""
    zs = [0.0]
    for t in planned_touches(plan):
        zs += [float(t.at[2]) - (plan.standoff_mm + tip) * float(t.direction[2])]
        zs += [float(t.at[2])]
    if plan.method == "spheres":
        zs += list(plan.rough[:, 2] + plan.diameter_mm / 2.0 + tip)
    return max(zs) + plan.clearance_mm


def check_plan(model: Any, plan: AlignPlan, tip: float) -> None:
    """Every touch (its start and end) and its way in from the safe height reachable; or an
    error, before any motion."""
    z = safe_height(plan, tip)
    for t in planned_touches(plan):
        s = _probe_settings(model, plan, t, tip)
        axis = _axis(plan, t)
        check_probe_point(s, axis)
        start, _ = s.ends()
        above = np.array([start[0], start[1], z])
        check_reachable(model, above[None], f"{t.feature}: the way in from above", approach=axis)
    if plan.method == "spheres":
        for c in plan.rough:
            check_sphere(_sphere_settings(model, plan, c, tip))


def _axis(plan: AlignPlan, t: Touch) -> F64:
    """The probe's axis for touch ``t``: along the touch, or straight down (``probe_down``)."""
    return np.array([0.0, 0.0, -1.0]) if plan.probe_down else t.direction


def _sphere_settings(model: Any, plan: AlignPlan, centre: F64, tip: float) -> SphereSettings:
    return SphereSettings(
        model, _xyz(centre), plan.diameter_mm, tip, pattern="9",
        touch_speed_mm_s=plan.speed_mm_s, find=True,
    )  # fmt: skip


# ------------------------------------------------------------------------------- the run


@dataclass(frozen=True)
class AlignResult:
    """The fitted part frame and what was touched: ``fit`` (:class:`~aracmm.compare.datum.
    DatumFit`), the ball centres per touch or sphere (base frame), the touches' features, the
    tip radius, the arm time (s) and when it ended (UTC, ISO 8601). ``to_dict()`` is the
    part-frame file."""

    plan: AlignPlan
    fit: D.DatumFit
    centres: F64
    features: tuple[str, ...]
    tip_radius_mm: float
    arm_time_s: float
    time_utc: str
    passes: tuple[F64, ...] = ()

    def to_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {
            "kind": PART_FRAME_KIND,
            "version": 1,
            "convention": "part_T_base: part (CAD model) coordinates = R @ base + t, mm",
            **self.fit.to_dict(),
            "time_utc": self.time_utc,
            "arm_time_s": self.arm_time_s,
            "plan": self.plan.source,
            "tip_radius_mm": self.tip_radius_mm,
            "touches": [
                {"feature": f, "ball_centre_base": c}
                for f, c in zip(self.features, self.centres, strict=True)
            ],
        }
        if self.passes:
            out["passes_part_T_base"] = list(self.passes)
        return out


def _rise(machine: Machine, z: float) -> None:
    """Straight up to the safe height ``z``; where the straight line cannot keep the tool's
    orientation (a wrist limit on the way), a joint move there (from the standoff, already
    clear of the part)."""
    here = machine.position()
    top = np.array([here[0], here[1], z])
    try:
        machine.move(top, TRAVEL_SPEED_MM_S)
    except MoveRefusedError:
        machine.travel(top, TRAVEL_SPEED_MM_S)


def _touch(machine: Machine, model: Any, plan: AlignPlan, t: Touch, tip: float, z: float) -> F64:
    """One touch from the safe height and back up to it: the mean ball centre ``(3,)``."""
    s = _probe_settings(model, plan, t, tip)
    start, _ = s.ends()
    machine.set_orientation(tf.approach_poses(start[None], _axis(plan, t)[None])[0, :3, :3])
    machine.travel(np.array([start[0], start[1], z]), TRAVEL_SPEED_MM_S)
    try:  # straight down to the start: a joint move could swing into the part
        machine.move(start, TRAVEL_SPEED_MM_S)
    except MoveRefusedError:
        pass  # run_probe_point's joint move gets there
    res = run_probe_point(machine, s, _axis(plan, t))
    _rise(machine, z)
    return np.asarray(res.centres.mean(axis=0), dtype=np.float64)


def run_align(machine: Machine, model: Any, plan: AlignPlan, tip: float) -> AlignResult:
    """Touch the plan's features and fit the part frame (checked first: :func:`check_plan`).
    ``tip``: the tip radius (mm) the centres are offset by."""
    check_plan(model, plan, tip)
    t0 = machine.elapsed_s()
    z = safe_height(plan, tip)
    passes: list[F64] = []
    fit: D.DatumFit | None = None
    if plan.method == "3-2-1":
        touches = planned_touches(plan)
        centres = np.array([_touch(machine, model, plan, t, tip, z) for t in touches])
        counts = [len(f.points) for f in plan.planes]
        split = np.split(centres, np.cumsum(counts)[:-1])
        fit = D.fit_321(
            split[0], split[1], split[2], [f.plane for f in plan.planes], tip,
            [f.approach for f in plan.planes],
        )  # fmt: skip
        features = fit.features
    elif plan.method == "best-fit":
        frame = rough_frame(plan)
        passes.append(frame)
        centres = np.zeros((0, 3))
        for _ in range(plan.passes):
            touches = planned_touches(plan, frame)
            centres = np.array([_touch(machine, model, plan, t, tip, z) for t in touches])
            fit = D.fit_points(centres, plan.model_points, plan.model_normals, tip, frame)
            frame = fit.part_T_base
            passes.append(frame)
        assert fit is not None
        features = fit.features
    else:  # spheres
        found = []
        for c in plan.rough:
            machine.travel(np.array([c[0], c[1], z]), TRAVEL_SPEED_MM_S)
            _, cs, _ = touch_sphere(machine, _sphere_settings(model, plan, c, tip))
            found.append(fit_sphere(cs).center)
            _rise(machine, z)
        centres = np.array(found)
        fit = D.fit_spheres(centres, plan.model_points)
        features = fit.features
    assert fit is not None
    now = _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds")
    return AlignResult(
        plan, fit, centres, features, tip, machine.elapsed_s() - t0, now, tuple(passes)
    )


# ------------------------------------------------------------------------------- the file


def write_part_frame(path: str | Path, result: AlignResult, overwrite: bool = False) -> None:
    """Write the part-frame file (JSON, atomically); an existing file only with
    ``overwrite``."""
    from aracmm import io

    if Path(path).exists() and not overwrite:
        raise AlignError(f"{path} exists: give --force to overwrite it")
    io.write_bytes(path, frame_json(result).encode("utf-8"))


def check_output(path: str | Path, overwrite: bool = False) -> None:
    """Before any motion: the part-frame file can be written (its folder exists, and it does
    not exist yet unless ``overwrite``)."""
    p = Path(path)
    if p.exists() and not overwrite:
        raise AlignError(f"{p} exists: give --force to overwrite it")
    if not p.resolve().parent.is_dir():
        raise AlignError(f"cannot write {p}: its directory does not exist")


def frame_json(result: AlignResult) -> str:
    """The part-frame file's text (JSON, numbers as plain lists)."""
    return json.dumps(_jsonable(result.to_dict()), indent=2) + "\n"


def _jsonable(v: Any) -> Any:
    if isinstance(v, dict):
        return {k: _jsonable(x) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [_jsonable(x) for x in v]
    if isinstance(v, np.ndarray):
        return _jsonable(v.tolist())
    if isinstance(v, np.generic):
        return _jsonable(v.item())
    if isinstance(v, float) and not math.isfinite(v):
        return None
    return v


def load_part_frame(path: str | Path) -> F64:
    """``part_T_base`` ``(4, 4)`` from a part-frame file written by ``aracmm align`` (or any
    JSON object with a rigid 4x4 ``part_T_base``); :class:`AlignError` otherwise."""
    p = Path(path)
    try:
        data = json.loads(p.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise AlignError(f"{p}: no such part-frame file (write one with aracmm align)") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise AlignError(f"{p}: cannot read: {exc}") from None
    except json.JSONDecodeError as exc:
        raise AlignError(
            f"{p}: not a part-frame file (JSON: {exc.msg}, line {exc.lineno})"
        ) from None
    if not isinstance(data, dict) or "part_T_base" not in data:
        raise AlignError(f"{p}: not a part-frame file: no part_T_base")
    try:
        m = np.asarray(data["part_T_base"], dtype=np.float64)
    except (TypeError, ValueError):
        raise AlignError(f"{p}: part_T_base is not a 4x4 matrix of numbers") from None
    r = m[:3, :3] if m.shape == (4, 4) else None
    if (
        r is None
        or not np.isfinite(m).all()
        or not np.allclose(r @ r.T, np.eye(3), atol=1e-6)
        or np.linalg.det(r) <= 0
        or not np.allclose(m[3], [0, 0, 0, 1])
    ):
        raise AlignError(f"{p}: part_T_base must be a rigid 4x4 transform (a proper rotation)")
    return m


def part_copy_path(stl: str | Path) -> Path:
    """Where ``aracmm scan --part-frame`` writes the scan moved into the part frame:
    ``STEM.part.stl`` beside the STL."""
    p = Path(stl)
    return p.with_name(p.stem + ".part.stl")


def check_part_copy(stl: str | Path, overwrite: bool = False) -> Path:
    """Before the scan: the part-frame copy of ``stl`` may be written (or an error)."""
    out = part_copy_path(stl)
    if out.exists() and not overwrite:
        raise AlignError(f"{out} exists: give --force to overwrite it")
    return out


def write_part_copy(stl: str | Path, part_T_base: F64, overwrite: bool = False) -> Path:
    """The scan's STL (base frame) moved into the part frame with ``part_T_base``, written
    atomically to :func:`part_copy_path`; returns that path."""
    from aracmm import io

    out = check_part_copy(stl, overwrite)
    data = io.read_mesh(stl, merge=False)
    io.write_stl(out, D.apply(part_T_base, data.vertices), data.faces)
    return out


def to_part(part_T_base: F64, points: Any) -> F64:
    """``(N, 3)`` base-frame points in the part frame."""
    return D.apply(part_T_base, points)


def to_base(part_T_base: F64, point: Any, direction: Any) -> tuple[F64, F64]:
    """A part-frame point ``(3,)`` and direction ``(3,)`` in the base frame."""
    base_T_part = D.invert(part_T_base)
    d = base_T_part[:3, :3] @ np.asarray(direction, dtype=np.float64).reshape(3)
    return D.apply(base_T_part, point)[0], d
