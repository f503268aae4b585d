"""File formats: pure functions between bytes and numpy arrays, one module per format, and one
place that does the file handling.

Formats (lengths in mm, coordinates as ``(N, 3)`` float64 arrays, faces as ``(F, 3)`` int64
indices into the vertices):

- :mod:`~aracmm.io.stl`: STL, binary and ASCII. Binary records are the numpy structured dtype
  :data:`STL_RECORD` with explicit little-endian byte order (normal, three vertices as ``<f4``,
  attribute ``<u2``). Binary or ASCII is told from the content, not the first word: a binary
  file may start with ``solid``; it is binary when its size is exactly ``84 + 50 * count``.
- :mod:`~aracmm.io.ply`: PLY, ``ascii``, ``binary_little_endian`` (and ``binary_big_endian``
  for reading): a vertex element with ``x y z`` and optional ``red green blue`` (uchar) and a
  face element with a list property (polygons are fanned into triangles).
- :mod:`~aracmm.io.points`: CSV (comma, semicolon or tab; an optional header; columns named
  ``x y z`` are used when present, else the first three) and XYZ (whitespace, optional header,
  ``#`` comments, extra columns ignored).
- :mod:`~aracmm.io.ds`: the NIST ``.ds`` format (first line N, then N lines ``x y z``).

Each format module has ``parse_*(data, source)`` and ``*_bytes(...)`` (bytes in, arrays out and
back) and thin ``read_*`` / ``write_*`` wrappers over paths; :mod:`~aracmm.io.dispatch` picks the
format by extension (then content); :mod:`~aracmm.io.files` is the only module that touches
the file system.

Readers raise :class:`FileFormatError` (an :class:`~aracmm.errors.AracmmError`) with one line
naming the file and the problem for a missing, empty, truncated, malformed or non-finite file;
they never return a silently wrong result. Writers are atomic: the data goes to a temporary file
in the same directory, is flushed and fsynced, then replaces the target with :func:`os.replace`,
so a reader never sees a half-written file.

STL files are triangle soups; :func:`read_stl` merges bit-identical vertices (``merge=True``,
the default) so that the mesh has connectivity, or returns the soup with ``merge=False`` (the
fast path: a 2,000,000-triangle binary STL in about 0.1 s).
"""

from aracmm.io.arrays import MeshData, PointData
from aracmm.io.dispatch import (
    MESH_EXTENSIONS,
    POINT_EXTENSIONS,
    read_mesh,
    read_points,
    write_points,
)
from aracmm.io.ds import ds_bytes, parse_ds, read_ds, write_ds
from aracmm.io.files import FileFormatError, atomic_write, read_bytes, write_bytes
from aracmm.io.ply import parse_ply, ply_bytes, read_ply, write_ply
from aracmm.io.points import (
    csv_bytes,
    parse_csv_points,
    parse_xyz,
    read_csv_points,
    read_xyz,
    write_csv_points,
    write_xyz,
    xyz_bytes,
)
from aracmm.io.stl import (
    STL_HEADER_BYTES,
    STL_RECORD,
    parse_stl,
    read_stl,
    read_stl_triangles,
    stl_bytes,
    write_stl,
)

__all__ = [
    "MESH_EXTENSIONS",
    "POINT_EXTENSIONS",
    "STL_HEADER_BYTES",
    "STL_RECORD",
    "FileFormatError",
    "MeshData",
    "PointData",
    "atomic_write",
    "csv_bytes",
    "ds_bytes",
    "parse_csv_points",
    "parse_ds",
    "parse_ply",
    "parse_stl",
    "parse_xyz",
    "ply_bytes",
    "read_bytes",
    "read_csv_points",
    "read_ds",
    "read_mesh",
    "read_ply",
    "read_points",
    "read_stl",
    "read_stl_triangles",
    "read_xyz",
    "stl_bytes",
    "write_bytes",
    "write_csv_points",
    "write_ds",
    "write_ply",
    "write_points",
    "write_stl",
    "write_xyz",
    "xyz_bytes",
]
