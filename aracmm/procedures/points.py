"""Taught points: ``aracmm where`` (the tip now) and ``aracmm teach NAME`` (store it), and the
points file that ``@NAME`` refers to wherever a position is asked for.

The points file is TOML, one table per point::

    # aracmm taught points: `aracmm teach NAME` adds one, `--corner @NAME` uses it
    [points.corner]
    xyz_mm = [263.0, -72.0, 40.0]
    joints_deg = [-14.2, -39.1, 106.2, 0.0, 22.9, -14.2]
    taught = "2026-12-18T12:00:00Z"

It lives in the current directory as ``aracmm-points.toml`` (next to the scans of the part it
belongs to: a taught corner is a fact of one set-up), or where ``$ARACMM_POINTS`` or
``--points`` say. Teaching adds a point and keeps the others; a name that is already taught is
refused unless ``force`` is given (never silently overwritten); the file is replaced atomically.
Positions are ball centres in the base frame (mm), as :meth:`aracmm.machine.Machine.position`
gives them, rounded to 1 um (far below the arm's step resolution) so that the numbers printed
and stored are exactly the numbers typed.
"""

from __future__ import annotations

import datetime as _dt
import math
import os
import re
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from aracmm import kinematics as K
from aracmm import transforms as tf
from aracmm.errors import AracmmError
from aracmm.io.files import write_bytes
from aracmm.machine import Machine

#: The points file in the current directory when neither ``--points`` nor the variable is set.
DEFAULT_POINTS_FILE = "aracmm-points.toml"
#: The environment variable naming the points file.
POINTS_ENV = "ARACMM_POINTS"
#: A point's name: a letter, then letters, digits, ``_``, ``-`` or ``.`` (at most 64).
NAME_RE = re.compile(r"[A-Za-z][A-Za-z0-9_.-]{0,63}")
#: Stored positions are rounded to this many decimals of a millimetre (1 um).
DECIMALS = 3


class PointsError(AracmmError):
    """A points file that cannot be read, a name that is not taught or not valid."""


@dataclass(frozen=True)
class TaughtPoint:
    """One taught point: the ball centre (mm, base frame), the joints then (deg), when (UTC)."""

    name: str
    xyz_mm: tuple[float, float, float]
    joints_deg: tuple[float, ...] | None = None
    taught: str | None = None

    def to_dict(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "xyz_mm": list(self.xyz_mm),
            "joints_deg": None if self.joints_deg is None else list(self.joints_deg),
            "taught": self.taught,
        }


def points_path(given: str | os.PathLike[str] | None = None) -> Path:
    """The points file: ``given``, else ``$ARACMM_POINTS``, else ``./aracmm-points.toml``."""
    if given is not None and str(given).strip():
        return Path(given)
    env = os.environ.get(POINTS_ENV, "")
    return Path(env) if env.strip() else Path(DEFAULT_POINTS_FILE)


def check_name(name: str) -> str:
    """``name`` if it is a valid point name, else :class:`PointsError`."""
    if not NAME_RE.fullmatch(name):
        raise PointsError(
            f"{name!r} is not a point name: a letter, then letters, digits, _ - or . (at most 64)"
        )
    return name


def _floats(value: Any, n: int, where: str) -> tuple[float, ...]:
    if (
        not isinstance(value, list)
        or len(value) != n
        or not all(isinstance(v, int | float) and not isinstance(v, bool) for v in value)
        or not all(math.isfinite(float(v)) for v in value)
    ):
        raise PointsError(f"{where}: needs {n} finite numbers")
    return tuple(float(v) for v in value)


def load_points(path: str | os.PathLike[str]) -> dict[str, TaughtPoint]:
    """The points of ``path`` by name (none if the file does not exist); a file that is not a
    points file is a :class:`PointsError` naming the file and the problem."""
    p = Path(path)
    if not p.exists():
        return {}
    try:
        data = tomllib.loads(p.read_text(encoding="utf-8"))
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise PointsError(f"{p}: not a points file: {exc}") from None
    table = data.get("points", {})
    if not isinstance(table, dict):
        raise PointsError(f"{p}: [points] must be a table of points")
    out: dict[str, TaughtPoint] = {}
    for name, entry in table.items():
        where = f"{p}: point {name!r}"
        if not NAME_RE.fullmatch(name) or not isinstance(entry, dict):
            raise PointsError(f"{where}: not a valid point")
        joints = entry.get("joints_deg")
        taught = entry.get("taught")
        out[name] = TaughtPoint(
            name,
            _floats(entry.get("xyz_mm"), 3, f"{where}: xyz_mm"),  # type: ignore[arg-type]
            None if joints is None else _floats(joints, 6, f"{where}: joints_deg"),
            str(taught) if taught is not None else None,
        )
    return out


def _num(v: float) -> str:
    return repr(float(v))


def render_points(points: Mapping[str, TaughtPoint]) -> str:
    """The TOML text of a points file (names sorted)."""
    lines = [
        "# aracmm taught points: `aracmm teach NAME` adds one, `--corner @NAME` (or --center,",
        "# --at, move --to) uses it. Ball centres in the base frame (mm), joints in degrees.",
    ]
    for name in sorted(points):
        pt = points[name]
        lines += ["", f"[points.{name}]", f"xyz_mm = [{', '.join(map(_num, pt.xyz_mm))}]"]
        if pt.joints_deg is not None:
            lines.append(f"joints_deg = [{', '.join(map(_num, pt.joints_deg))}]")
        if pt.taught is not None:
            lines.append(f'taught = "{pt.taught}"')
    return "\n".join(lines) + "\n"


def check_free(
    path: str | os.PathLike[str], name: str, *, force: bool = False
) -> dict[str, TaughtPoint]:
    """The points of ``path`` if ``name`` is valid and not taught there yet (or ``force``); else
    :class:`PointsError` (used before the arm is touched, and again when storing)."""
    check_name(name)
    points = load_points(path)
    old = points.get(name)
    if old is not None and not force:
        x, y, z = old.xyz_mm
        raise PointsError(
            f"point {name!r} is already taught in {path} (X {x:.3f} Y {y:.3f} Z {z:.3f}):"
            " give --force to replace it, or another name"
        )
    return points


def store_point(
    path: str | os.PathLike[str], point: TaughtPoint, *, force: bool = False
) -> TaughtPoint | None:
    """Add ``point`` to the file at ``path`` (created if missing), keeping the others; returns
    the point it replaced (only with ``force``: a taught name is refused otherwise)."""
    points = check_free(path, point.name, force=force)
    old = points.get(point.name)
    points[point.name] = point
    write_bytes(path, render_points(points).encode())
    return old


def resolve_point(name: str, path: str | os.PathLike[str] | None = None) -> tuple[float, ...]:
    """The X Y Z (mm) of the taught point ``name`` (:func:`points_path` if ``path`` is None)."""
    p = points_path(path)
    points = load_points(p)
    if name not in points:
        known = ", ".join(sorted(points)) or "none"
        raise PointsError(
            f"no point {name!r} in {p} (taught there: {known}); teach it with aracmm teach {name}"
            + ("" if p.exists() else f" (there is no {p}: set $ARACMM_POINTS to another file?)")
        )
    return points[name].xyz_mm


# ----------------------------------------------------------------------------- where, teach


@dataclass(frozen=True)
class WhereResult:
    """The tip now: the ball centre (mm), the tool's X-Y-Z angles (deg), the joints (deg)."""

    xyz_mm: tuple[float, float, float]
    rpy_deg: tuple[float, float, float]
    joints_deg: tuple[float, ...]

    def to_dict(self) -> dict[str, Any]:
        return {
            "xyz_mm": list(self.xyz_mm),
            "rpy_deg": list(self.rpy_deg),
            "joints_deg": list(self.joints_deg),
        }


def run_where(machine: Machine, model: Any) -> WhereResult:
    """Where the tip is: the machine's ball centre (calibrated, if the model is) rounded to
    1 um, the tool orientation of the nominal model at the joints, the joints."""
    q = machine.joints()
    pose = K.fk(model.kinematics, q[None])
    _, rpy = tf.pose_to_xyz_rpy(pose)
    xyz = np.round(machine.position(), DECIMALS) + 0.0  # + 0.0: no -0.0
    return WhereResult(
        (float(xyz[0]), float(xyz[1]), float(xyz[2])),
        tuple(float(v) for v in np.round(np.degrees(rpy[0]), DECIMALS) + 0.0),  # type: ignore[arg-type]
        tuple(float(v) for v in np.round(np.degrees(q), DECIMALS) + 0.0),
    )


@dataclass(frozen=True)
class TeachResult:
    point: TaughtPoint
    path: str
    replaced: TaughtPoint | None

    def to_dict(self) -> dict[str, Any]:
        return {
            "point": self.point.to_dict(),
            "file": self.path,
            "replaced": None if self.replaced is None else self.replaced.to_dict(),
        }


def run_teach(
    machine: Machine,
    model: Any,
    name: str,
    path: str | os.PathLike[str],
    *,
    force: bool = False,
    now: _dt.datetime | None = None,
) -> TeachResult:
    """Store the tip's position now as ``name`` in the points file ``path``."""
    check_name(name)
    here = run_where(machine, model)
    when = (now or _dt.datetime.now(_dt.UTC)).strftime("%Y-%m-%dT%H:%M:%SZ")
    point = TaughtPoint(name, here.xyz_mm, here.joints_deg, when)
    replaced = store_point(path, point, force=force)
    return TeachResult(point, str(path), replaced)
