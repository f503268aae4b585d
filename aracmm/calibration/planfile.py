"""The calibration plan file (TOML): the artefacts a user owns, where they stand, and how many
poses to measure. ``examples/calibration/plan.toml`` is the example for the simulator's
``calibration`` world::

    poses = 48          # identification poses, 5 touches each
    heldout = 12        # validation poses, never used for the identification
    datum = true        # the centres below are where the balls are: they define the frame

    [[sphere]]
    name = "ref"
    center_mm = [330.0, -20.0, 110.0]
    diameter_mm = 25.0
    reference = true    # the sphere `aracmm calibrate --rezero` re-measures

    [[sphere]]
    name = "bar1_a"
    ...
    [[bar]]             # two balls at a calibrated distance: fixes the scale
    a = "bar1_a"
    b = "bar1_b"
    length_mm = 200.0

Pure parsing and validation: a problem is one :class:`~aracmm.errors.ConfigError` line naming
the file, the key and what is wrong.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from aracmm.config import TomlTable, read_toml
from aracmm.errors import ConfigError

F64 = NDArray[np.float64]

#: Where the plan's keys are documented.
DOC = "examples/calibration/plan.toml"
#: Fewest poses an identification is attempted with (each gives 5 touches).
MIN_POSES = 12


@dataclass(frozen=True)
class Artefact:
    """A ball of known diameter at a nominal centre (base frame, mm)."""

    name: str
    center_mm: tuple[float, float, float]
    diameter_mm: float
    reference: bool = False


@dataclass(frozen=True)
class Bar:
    """Two artefacts (indices into :attr:`CalibrationPlan.artefacts`) whose centres are a
    calibrated ``length_mm`` apart."""

    a: int
    b: int
    length_mm: float


@dataclass(frozen=True)
class CalibrationPlan:
    """A validated plan file."""

    source: str
    artefacts: tuple[Artefact, ...]
    bars: tuple[Bar, ...]
    poses: int
    heldout: int
    datum: bool
    touch_speed_mm_s: float
    seed: int

    @property
    def centers(self) -> F64:
        """``(K, 3)`` nominal artefact centres (mm)."""
        return np.array([a.center_mm for a in self.artefacts], dtype=float)

    @property
    def radii(self) -> F64:
        """``(K,)`` artefact radii (mm)."""
        return np.array([a.diameter_mm / 2.0 for a in self.artefacts], dtype=float)

    @property
    def reference(self) -> int:
        """Index of the reference sphere (the first marked ``reference``, else the first)."""
        for i, a in enumerate(self.artefacts):
            if a.reference:
                return i
        return 0


def parse_plan(data: dict[str, Any], source: str) -> CalibrationPlan:
    """Validate a parsed plan (``data`` from TOML)."""
    top = TomlTable({k: v for k, v in data.items() if k not in ("sphere", "bar")}, source, "", DOC)
    poses = top.integer("poses", MIN_POSES, 1000) if "poses" in top.data else 48
    heldout = top.integer("heldout", 1, 1000) if "heldout" in top.data else 12
    datum = top.boolean("datum", False)
    speed = (
        top.number("touch_speed_mm_s", 0.0, 50.0, lo_open=True)
        if "touch_speed_mm_s" in top.data
        else 5.0
    )
    seed = top.integer("seed", 0, 2**31 - 1) if "seed" in top.data else 1
    top.finish()

    raw_spheres = data.get("sphere", [])
    if not isinstance(raw_spheres, list) or not raw_spheres:
        raise ConfigError(f"{source}: sphere: at least one [[sphere]] artefact is needed")
    artefacts: list[Artefact] = []
    for i, raw in enumerate(raw_spheres, start=1):
        where = f"sphere[{i}]"
        if not isinstance(raw, dict):
            raise ConfigError(f"{source}: {where}: must be a table")
        t = TomlTable(dict(raw), source, where, DOC)
        name = t.string("name")
        if any(a.name == name for a in artefacts):
            raise t.fail("name", f"{name!r} is used twice")
        if "center_mm" not in t.data:
            raise t.fail("center_mm", "missing (required)")
        center = t.vector3("center_mm", 5000.0, (0.0, 0.0, 0.0))
        diameter = t.number("diameter_mm", 1.0, 200.0)
        ref = t.boolean("reference", False)
        t.finish()
        artefacts.append(Artefact(name, tuple(map(float, center)), diameter, ref))  # type: ignore[arg-type]

    names = {a.name: i for i, a in enumerate(artefacts)}
    bars: list[Bar] = []
    raw_bars = data.get("bar", [])
    if not isinstance(raw_bars, list):
        raise ConfigError(f"{source}: bar: must be an array of tables ([[bar]])")
    for i, raw in enumerate(raw_bars, start=1):
        where = f"bar[{i}]"
        if not isinstance(raw, dict):
            raise ConfigError(f"{source}: {where}: must be a table")
        t = TomlTable(dict(raw), source, where, DOC)
        ends = []
        for key in ("a", "b"):
            n = t.string(key)
            if n not in names:
                raise t.fail(key, f"no [[sphere]] is named {n!r}")
            ends.append(names[n])
        if ends[0] == ends[1]:
            raise t.fail("b", "a bar needs two different spheres")
        length = t.number("length_mm", 1.0, 2000.0)
        t.finish()
        bars.append(Bar(ends[0], ends[1], length))
    return CalibrationPlan(
        source, tuple(artefacts), tuple(bars), poses, heldout, datum, speed, seed
    )


def load_plan(path: str | Path) -> CalibrationPlan:
    """Read and validate a plan file."""
    p = Path(path)
    return parse_plan(read_toml(p, "no such calibration plan"), str(p))
