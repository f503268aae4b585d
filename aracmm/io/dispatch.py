"""Reading and writing by file kind: :func:`read_mesh`, :func:`read_points` and
:func:`write_points` pick the format from the extension (then, for reading, the content)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from aracmm.io.arrays import MeshData, PointData
from aracmm.io.ds import read_ds, write_ds
from aracmm.io.files import Source, fail, read_bytes
from aracmm.io.ply import read_ply, write_ply
from aracmm.io.points import read_csv_points, read_xyz, write_csv_points, write_xyz
from aracmm.io.stl import STL_HEADER_BYTES, looks_ascii_stl, read_stl

#: The extensions of mesh files, and of point files.
MESH_EXTENSIONS = (".stl", ".ply")
POINT_EXTENSIONS = (".csv", ".xyz", ".txt", ".ds", ".pts")


def _kind(path: Source) -> str:
    """``stl``, ``ply``, ``csv``, ``xyz`` or ``ds``: by extension, else by content."""
    ext = Path(path).suffix.lower()
    if ext in (".stl", ".ply", ".csv", ".xyz", ".ds"):
        return ext[1:]
    if ext in (".txt", ".pts", ".asc"):
        return "xyz"
    data = read_bytes(path)
    if data.startswith(b"ply"):
        return "ply"
    if looks_ascii_stl(data):
        return "stl"
    if len(data) >= 84:
        count = int(np.frombuffer(data, dtype="<u4", count=1, offset=STL_HEADER_BYTES)[0])
        if len(data) == STL_HEADER_BYTES + 4 + 50 * count:
            return "stl"
    return "xyz"


def read_mesh(path: Source, *, merge: bool = True) -> MeshData:
    """A triangle mesh from an STL (binary or ASCII) or a PLY with faces; anything else (a
    point file, a PLY without faces) is a :class:`FileFormatError`. ``merge=False`` keeps an
    STL's triangle soup (faster; see :func:`read_stl`)."""
    kind = _kind(path)
    if kind == "stl":
        return read_stl(path, merge=merge)
    if kind == "ply":
        ply = read_ply(path)
        if ply.faces is None or not len(ply.faces):
            raise fail(path, "not a mesh: the PLY file has no faces")
        return MeshData(ply.points, ply.faces, ply.colors, ply.format)
    raise fail(path, f"not a mesh file (a .{kind} point file); use an STL or a PLY with faces")


def read_points(path: Source, *, drop_nonfinite: bool = False) -> PointData:
    """Points from any supported file, by extension (then content): STL and PLY give their
    vertices (and faces), CSV / XYZ / TXT / DS give points. ``drop_nonfinite`` drops NaN rows
    of point files (missing grid points) instead of raising."""
    kind = _kind(path)
    if kind == "stl":
        m = read_stl(path)
        return PointData(m.vertices, None, m.faces, m.format)
    if kind == "ply":
        ply = read_ply(path)
        return ply
    if kind == "csv":
        return PointData(read_csv_points(path, drop_nonfinite=drop_nonfinite), format="csv")
    if kind == "ds":
        return PointData(read_ds(path), format="ds")
    return PointData(read_xyz(path, drop_nonfinite=drop_nonfinite), format="xyz")


def write_points(path: Source, points: ArrayLike, **kw: Any) -> None:
    """Write points by extension: ``.csv``, ``.xyz`` / ``.txt``, ``.ds`` or ``.ply``."""
    ext = Path(path).suffix.lower()
    if ext == ".csv":
        write_csv_points(path, points, **kw)
    elif ext in (".xyz", ".txt"):
        write_xyz(path, points, **kw)
    elif ext == ".ds":
        write_ds(path, points)
    elif ext == ".ply":
        write_ply(path, points, **kw)
    else:
        raise fail(path, f"cannot write points as {ext or 'a file without extension'!r}")
