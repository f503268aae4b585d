"""The simulated world: the table, the objects on it (real STL meshes placed by a pose, and
primitive reference spheres), and which error model the simulated arm has.

A world is a TOML file (``configs/sim/*.toml``)::

    name = "wing"
    table_z_mm = 0.0          # the table top in the arm's base frame (optional, default 0)
    errors = "ideal"          # an error preset of aracmm.sim.physics (ideal, realistic)
    seed = 1                  # seeds the true arm's kinematic errors and the trigger noise

    [[object]]
    name = "wing"
    mesh = "../../examples/wing/naca6409.stl"   # relative to this file
    position_mm = [250.0, -75.0, 0.0]
    rotation_deg = [0.0, 0.0, 0.0]              # RX RY RZ, fixed-axis X-Y-Z

    [[sphere]]                # a primitive reference sphere (a ball of a ball bar, ...)
    name = "near"
    center_mm = [120.0, 0.0, 250.0]
    diameter_mm = 10.0        # > 0 and <= 500
    subdivisions = 4          # optional, 1..6: an icosphere with 20 * 4**s faces

    [error_overrides]         # optional: any ErrorModel field, e.g.
    trigger_noise_mm = 0.001

Validated like the arm model: an unknown key, a wrong type or a bad value is one line naming the
file, the key and the problem (``sphere[2].diameter_mm: ...``). Names must be unique.

A ``[[sphere]]`` is only the ball: its post or stand (and a ball bar's rod) is not modelled, so
nothing holds it up and nothing but the ball can be touched. It is the icosphere of
:func:`aracmm.shapes.icosphere` (vertices on the sphere), so the faceted ball lies inside the
true one; the radial gap is largest at the centres of the largest faces (near-equilateral, edge
e_max ~= 1.323 R / 2**s): ``R - sqrt(R**2 - e_max**2 / 3)`` ~= ``0.29 R / 4**s``, i.e. 0.0057 mm
for a 10 mm ball and 0.0085 mm for a 15 mm ball at the default s = 4 (0.0014 / 0.0021 mm at
s = 5). A touch therefore lands up to that much inside the nominal sphere (measured in
tests/test_world.py).
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
from numpy.typing import NDArray

from aracmm import transforms as tf
from aracmm.config import TomlTable
from aracmm.errors import ConfigError
from aracmm.sim.contact import ContactWorld
from aracmm.sim.physics import PRESETS, ErrorModel

F64 = NDArray[np.float64]


#: Where the keys of a world file are documented (named when a key is unknown).
WORLD_DOC = "docs/simulator.md"

#: ``WorldObject.mesh_path`` of a ``[[sphere]]`` (an icosphere made in memory, no file).
SPHERE_MESH = "<sphere>"

#: Faces of a ``[[sphere]]``'s icosphere: 20 * 4**s.
DEFAULT_SUBDIVISIONS = 4


class Sphere(NamedTuple):
    """A ``[[sphere]]`` of a world: its name, centre ``(3,)`` and diameter (mm)."""

    name: str
    center: F64
    diameter: float


@dataclass(frozen=True)
class WorldObject:
    name: str
    mesh_path: str
    base_T_object: F64  # (4, 4)
    triangles: F64  # (M, 3, 3) in the base frame, mm
    sphere_diameter_mm: float | None = None  # set for a [[sphere]], centred at base_T_object

    @property
    def sphere(self) -> Sphere | None:
        """The nominal sphere of a ``[[sphere]]`` object, None for a mesh."""
        if self.sphere_diameter_mm is None:
            return None
        return Sphere(self.name, self.base_T_object[:3, 3].copy(), self.sphere_diameter_mm)


@dataclass(frozen=True)
class World:
    name: str
    table_z_mm: float
    objects: tuple[WorldObject, ...]
    errors: ErrorModel
    error_preset: str
    seed: int
    source: str = "<memory>"
    contact: ContactWorld = field(init=False, compare=False, repr=False)

    def __post_init__(self) -> None:
        tris = (
            np.concatenate([o.triangles for o in self.objects])
            if self.objects
            else np.zeros((0, 3, 3))
        )
        planes = [(np.array([0.0, 0.0, self.table_z_mm]), np.array([0.0, 0.0, 1.0]))]
        object.__setattr__(self, "contact", ContactWorld(tris, planes))

    @property
    def spheres(self) -> tuple[Sphere, ...]:
        """``(name, center (3,), diameter)`` of every ``[[sphere]]``, in file order."""
        return tuple(o.sphere for o in self.objects if o.sphere is not None)

    def with_errors(self, preset: str | None = None, seed: int | None = None) -> World:
        """The same objects with another error preset and/or seed."""
        errors = self.errors
        name = self.error_preset
        if preset is not None:
            if preset not in PRESETS:
                raise ConfigError(
                    f"unknown error preset {preset!r}; choose one of {', '.join(PRESETS)}"
                )
            errors, name = PRESETS[preset], preset
        return World(
            self.name,
            self.table_z_mm,
            self.objects,
            errors,
            name,
            self.seed if seed is None else seed,
            self.source,
        )


def empty_world(errors: str = "ideal", seed: int = 0) -> World:
    """Just the table at z = 0."""
    return World("empty", 0.0, (), PRESETS[errors], errors, seed)


def load_world(path: str | Path) -> World:
    """Read and validate a world file; meshes are read with :func:`aracmm.io.read_stl`."""
    from aracmm.io import read_mesh

    p = Path(path)
    shown = str(p)
    try:
        data = tomllib.loads(p.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ConfigError(f"{shown}: no such world file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{shown}: cannot read: {exc}") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{shown}: TOML syntax error: {exc}") from None
    top = TomlTable(data, shown, "", WORLD_DOC)
    name = top.string("name")
    table_z = top.number("table_z_mm", -2000.0, 2000.0, default=0.0)
    preset = top.string("errors", tuple(PRESETS))
    seed = int(top.number("seed", 0, 2**32 - 1, default=0))
    raw_objects = top.data.pop("object", [])
    raw_spheres = top.data.pop("sphere", [])
    overrides_raw = top.data.pop("error_overrides", {})
    top.finish()
    if not isinstance(raw_objects, list):
        raise ConfigError(f"{shown}: object: must be an array of [[object]] tables")
    if not isinstance(raw_spheres, list):
        raise ConfigError(f"{shown}: sphere: must be an array of [[sphere]] tables")
    objects = []
    for i, raw in enumerate(raw_objects):
        if not isinstance(raw, dict):
            raise ConfigError(f"{shown}: object[{i + 1}]: must be a table")
        t = TomlTable(raw, shown, f"object[{i + 1}]", WORLD_DOC)
        oname = t.string("name")
        mesh_rel = t.string("mesh")
        pos = t.vector3("position_mm", 5000.0, (0.0, 0.0, 0.0))
        rot = t.vector3("rotation_deg", 360.0, (0.0, 0.0, 0.0))
        t.finish()
        mesh_path = (p.parent / mesh_rel).resolve()
        mesh = read_mesh(mesh_path)
        pose = tf.pose(np.array(pos), np.radians(np.array(rot)))[0]
        tri = mesh.triangles @ pose[:3, :3].T + pose[:3, 3]
        objects.append(WorldObject(oname, str(mesh_path), pose, tri))
    names = {o.name for o in objects}
    for i, raw in enumerate(raw_spheres):
        sphere = _parse_sphere(raw, shown, i + 1)
        if sphere.name in names:
            raise ConfigError(f"{shown}: sphere[{i + 1}].name: {sphere.name!r} is used twice")
        names.add(sphere.name)
        objects.append(sphere)
    errors = PRESETS[preset]
    if not isinstance(overrides_raw, dict):
        raise ConfigError(f"{shown}: error_overrides: must be a table")
    if overrides_raw:
        errors = _apply_overrides(errors, overrides_raw, shown)
    return World(name, table_z, tuple(objects), errors, preset, seed, shown)


def _parse_sphere(raw: Any, path: str, index: int) -> WorldObject:
    """One ``[[sphere]]`` table: an icosphere object centred at ``center_mm``."""
    from aracmm.shapes import icosphere

    where = f"sphere[{index}]"
    if not isinstance(raw, dict):
        raise ConfigError(f"{path}: {where}: must be a table")
    t = TomlTable(raw, path, where, WORLD_DOC)
    name = t.string("name")
    if "center_mm" not in t.data:
        raise t.fail("center_mm", "missing (required)")
    center = np.array(t.vector3("center_mm", 5000.0, (0.0, 0.0, 0.0)))
    diameter = t.number("diameter_mm", 0.0, 500.0, lo_open=True)
    subdivisions = (
        t.integer("subdivisions", 1, 6) if "subdivisions" in t.data else DEFAULT_SUBDIVISIONS
    )
    t.finish()
    pose = np.eye(4)
    pose[:3, 3] = center
    tri = icosphere(diameter / 2.0, subdivisions, center).triangles
    return WorldObject(name, SPHERE_MESH, pose, tri, diameter)


def _apply_overrides(errors: ErrorModel, raw: dict[str, Any], path: str) -> ErrorModel:
    kw: dict[str, Any] = {}
    for key, value in raw.items():
        where = f"{path}: error_overrides.{key}"
        if not hasattr(errors, key):
            raise ConfigError(f"{where}: unknown error term")
        current = getattr(errors, key)
        if isinstance(current, tuple):
            if (
                not isinstance(value, list)
                or len(value) != len(current)
                or any(isinstance(v, bool) or not isinstance(v, int | float) for v in value)
            ):
                raise ConfigError(f"{where}: must be a list of {len(current)} numbers")
            if any(v < 0 or (isinstance(v, float) and math.isnan(v)) for v in value):
                raise ConfigError(f"{where}: values must not be negative")
            kw[key] = tuple(float(v) for v in value)
        elif isinstance(current, int) and not isinstance(current, bool):
            if isinstance(value, bool) or not isinstance(value, int) or value < 0:
                raise ConfigError(f"{where}: must be a non-negative integer")
            kw[key] = value
        else:
            if isinstance(value, bool) or not isinstance(value, int | float) or value < 0:
                raise ConfigError(f"{where}: must be a non-negative number")
            kw[key] = float(value)
    return errors.with_overrides(**kw)
