"""File formats: pure functions between files and numpy arrays, in one place.

Formats (lengths in mm, coordinates as ``(N, 3)`` float64 arrays, faces as ``(F, 3)`` int64
indices into the vertices):

- STL, binary and ASCII. Binary records are the numpy structured dtype :data:`STL_RECORD` with
  explicit little-endian byte order (normal, three vertices as ``<f4``, attribute ``<u2``).
  Binary or ASCII is told from the content, not the first word: a binary file may start with
  ``solid``; it is binary when its size is exactly ``84 + 50 * count``.
- PLY, ``ascii``, ``binary_little_endian`` (and ``binary_big_endian`` for reading): a vertex
  element with ``x y z`` and optional ``red green blue`` (uchar) and a face element with a list
  property (polygons are fanned into triangles).
- Point files: CSV (comma, semicolon or tab; an optional header; columns named ``x y z`` are
  used when present, else the first three), XYZ (whitespace, optional header, ``#`` comments,
  extra columns ignored), and the NIST ``.ds`` format (first line N, then N lines ``x y z``).

Readers raise :class:`FileFormatError` (an :class:`~aracmm.errors.AracmmError`) with one line
naming the file and the problem for a missing, empty, truncated, malformed or non-finite file;
they never return a silently wrong result. Writers are atomic: the data goes to a temporary file
in the same directory, is flushed and fsynced, then replaces the target with :func:`os.replace`,
so a reader never sees a half-written file.

STL files are triangle soups; :func:`read_stl` merges bit-identical vertices (``merge=True``,
the default) so that the mesh has connectivity, or returns the soup with ``merge=False`` (the
fast path: a 2,000,000-triangle binary STL in about 0.1 s).
"""

from __future__ import annotations

import contextlib
import math
import os
import re
import tempfile
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from aracmm.errors import AracmmError
from aracmm.shapes import face_normals, weld

F64 = NDArray[np.float64]
I64 = NDArray[np.int64]
U8 = NDArray[np.uint8]

#: One binary STL triangle record (50 bytes), little-endian whatever the machine.
STL_RECORD = np.dtype(
    [("normal", "<f4", (3,)), ("vertices", "<f4", (3, 3)), ("attr", "<u2")], align=False
)
STL_HEADER_BYTES = 80

MESH_EXTENSIONS = (".stl", ".ply")
POINT_EXTENSIONS = (".csv", ".xyz", ".txt", ".ds", ".pts")


class FileFormatError(AracmmError):
    """A file is missing, empty, truncated, malformed or of the wrong kind (names the file)."""


@dataclass(frozen=True)
class MeshData:
    """A triangle mesh read from or written to a file.

    ``vertices``: ``(V, 3)`` float64, mm. ``faces``: ``(F, 3)`` int64 vertex indices, counter-
    clockwise seen from outside (right-hand rule normal points out). ``colors``: optional
    ``(V, 3)`` uint8 per-vertex RGB (PLY only). ``format``: what was read (``"stl-binary"``...).
    """

    vertices: F64
    faces: I64
    colors: U8 | None = None
    format: str = ""

    @property
    def triangles(self) -> F64:
        """``(F, 3, 3)`` vertex coordinates of every face."""
        return self.vertices[self.faces]


@dataclass(frozen=True)
class PointData:
    """Points read from a file: ``points`` ``(N, 3)`` float64 mm, optional ``(N, 3)`` uint8 RGB,
    and ``faces`` ``(F, 3)`` when the file was a mesh (the points are then its vertices)."""

    points: F64
    colors: U8 | None = None
    faces: I64 | None = None
    format: str = ""


# --------------------------------------------------------------------------------------------
# Helpers


def _fail(path: str | os.PathLike[str], problem: str) -> FileFormatError:
    return FileFormatError(f"{os.fspath(path)}: {problem}")


def _read_bytes(path: str | os.PathLike[str]) -> bytes:
    p = Path(path)
    try:
        if p.is_dir():
            raise _fail(path, "is a directory, not a file")
        data = p.read_bytes()
    except FileNotFoundError:
        raise _fail(path, "no such file") from None
    except PermissionError:
        raise _fail(path, "permission denied") from None
    except OSError as exc:
        raise _fail(path, f"cannot read ({exc.strerror or exc})") from None
    if not data:
        raise _fail(path, "file is empty")
    return data


def atomic_write(path: str | os.PathLike[str], write: Callable[[IO[bytes]], None]) -> None:
    """Call ``write(f)`` on a temporary file beside ``path``, fsync it, then rename it over
    ``path``. On any error the temporary file is removed and ``path`` is left untouched."""
    target = Path(path)
    directory = target.parent if str(target.parent) else Path(".")
    if not directory.is_dir():
        raise _fail(path, f"cannot write: directory {os.fspath(directory)!r} does not exist")
    fd, tmp = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".tmp", dir=directory)
    try:
        with os.fdopen(fd, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, target)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise
    with contextlib.suppress(OSError):  # make the rename itself durable (not on every OS)
        dfd = os.open(directory, os.O_RDONLY)
        try:
            os.fsync(dfd)
        finally:
            os.close(dfd)


def write_bytes(path: str | os.PathLike[str], payload: bytes) -> None:
    """Write ``payload`` to ``path`` atomically (see :func:`atomic_write`)."""
    atomic_write(path, _payload_writer(payload))


def _payload_writer(payload: bytes) -> Callable[[IO[bytes]], None]:
    def write(f: IO[bytes]) -> None:
        f.write(payload)

    return write


def _as_points(points: ArrayLike, what: str = "points") -> F64:
    p = np.asarray(points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"{what} must have shape (N, 3), got {p.shape}")
    if not np.isfinite(p).all():
        raise ValueError(f"{what} contain NaN or infinite values")
    return p


def _as_faces(faces: ArrayLike, n_vertices: int) -> I64:
    f = np.asarray(faces)
    if f.ndim != 2 or f.shape[1] != 3:
        raise ValueError(f"faces must have shape (F, 3), got {f.shape}")
    if f.size and not np.issubdtype(f.dtype, np.integer):
        raise ValueError("faces must be integer vertex indices")
    f = f.astype(np.int64, copy=False)
    if f.size and (f.min() < 0 or f.max() >= n_vertices):
        raise ValueError(f"face indices out of range [0, {n_vertices})")
    return f


def _as_colors(colors: ArrayLike | None, n: int) -> U8 | None:
    if colors is None:
        return None
    c = np.asarray(colors)
    if c.shape != (n, 3):
        raise ValueError(f"colors must have shape ({n}, 3), got {c.shape}")
    if np.issubdtype(c.dtype, np.floating):
        if not np.isfinite(c).all():
            raise ValueError("colors contain NaN or infinite values")
        c = np.rint(np.clip(c, 0, 255))
    return np.asarray(c, dtype=np.uint8)


# --------------------------------------------------------------------------------------------
# STL

_STL_KEYWORDS = ("facet", "normal", "outer", "loop", "vertex", "endloop", "endfacet")
# token layout of one ASCII facet: 21 tokens
_FACET_WORDS = {
    0: b"facet",
    1: b"normal",
    5: b"outer",
    6: b"loop",
    7: b"vertex",
    11: b"vertex",
    15: b"vertex",
    19: b"endloop",
    20: b"endfacet",
}
_FACET_NUMBERS = [2, 3, 4, 8, 9, 10, 12, 13, 14, 16, 17, 18]


def _looks_ascii_stl(data: bytes) -> bool:
    """True when the file starts with ``solid`` and its first 4 KiB are printable ASCII."""
    head = data[:4096]
    if head.lstrip()[:5].lower() != b"solid":
        return False
    arr = np.frombuffer(head, dtype=np.uint8)
    return bool((((arr >= 32) & (arr <= 126)) | ((arr >= 9) & (arr <= 13))).all())


def read_stl_triangles(path: str | os.PathLike[str]) -> tuple[NDArray[np.float32] | F64, str]:
    """The raw triangles of an STL file, ``(F, 3, 3)`` (float32 from binary files, float64 from
    ASCII ones), and ``"stl-binary"`` or ``"stl-ascii"``. The fast path: no copying beyond the
    read, no merging."""
    data = _read_bytes(path)
    return _parse_stl(data, path)


def _parse_stl(data: bytes, path: str | os.PathLike[str]) -> tuple[Any, str]:
    size = len(data)
    binary_ok = False
    count = -1
    if size >= STL_HEADER_BYTES + 4:
        count = int(np.frombuffer(data, dtype="<u4", count=1, offset=STL_HEADER_BYTES)[0])
        binary_ok = size == STL_HEADER_BYTES + 4 + 50 * count
    if binary_ok and not (_looks_ascii_stl(data) and b"endsolid" in data[-1024:].lower()):
        if count == 0:
            raise _fail(path, "binary STL has no triangles")
        rec = np.frombuffer(data, dtype=STL_RECORD, count=count, offset=STL_HEADER_BYTES + 4)
        tri = rec["vertices"]
        if not np.isfinite(tri).all():
            bad = int(np.flatnonzero(~np.isfinite(tri).reshape(count, -1).all(axis=1))[0])
            raise _fail(path, f"binary STL triangle {bad} has a NaN or infinite coordinate")
        return tri, "stl-binary"
    if _looks_ascii_stl(data):
        return _parse_ascii_stl(data, path), "stl-ascii"
    if size < STL_HEADER_BYTES + 4:
        raise _fail(path, f"not an STL file: {size} bytes, too short for a binary STL header")
    expected = STL_HEADER_BYTES + 4 + 50 * count
    if size < expected:
        raise _fail(
            path,
            f"truncated binary STL: header says {count} triangles ({expected} bytes), "
            f"file has {size} bytes",
        )
    raise _fail(
        path,
        f"not an STL file: size {size} bytes does not match the binary header's {count} "
        f"triangles ({expected} bytes) and it is not ASCII STL",
    )


def _parse_ascii_stl(data: bytes, path: str | os.PathLike[str]) -> F64:
    try:
        text = data.decode("ascii")
    except UnicodeDecodeError:
        raise _fail(path, "ASCII STL contains non-ASCII bytes") from None
    tokens = text.split()
    low = [t.lower() for t in tokens]
    if not low or low[0] != "solid":
        raise _fail(path, "ASCII STL does not start with 'solid'")
    try:
        start = low.index("facet")
    except ValueError:
        if "endsolid" in low:
            raise _fail(path, "ASCII STL has no triangles") from None
        raise _fail(path, "truncated ASCII STL: no 'facet' and no 'endsolid'") from None
    try:
        end = len(low) - 1 - low[::-1].index("endsolid")
    except ValueError:
        raise _fail(path, "truncated ASCII STL: no closing 'endsolid'") from None
    body = low[start:end]
    if len(body) % 21:
        raise _fail(
            path, f"malformed ASCII STL: {len(body)} tokens between the first facet and "
            "endsolid, not a whole number of facets",
        )  # fmt: skip
    n = len(body) // 21
    arr = np.array(body).reshape(n, 21)
    for col, word in _FACET_WORDS.items():
        bad = np.flatnonzero(arr[:, col] != word.decode())
        if bad.size:
            f = int(bad[0])
            raise _fail(
                path,
                f"malformed ASCII STL: facet {f} has {arr[f, col]!r} where "
                f"{word.decode()!r} belongs",
            )
    try:
        nums = arr[:, _FACET_NUMBERS].astype(np.float64)
    except ValueError as exc:
        raise _fail(path, f"malformed ASCII STL: a number is not a number ({exc})") from None
    if not np.isfinite(nums).all():
        first_bad = int(np.flatnonzero(~np.isfinite(nums).all(axis=1))[0])
        raise _fail(path, f"ASCII STL facet {first_bad} has a NaN or infinite value")
    return nums[:, 3:].reshape(n, 3, 3)


def read_stl(path: str | os.PathLike[str], *, merge: bool = True) -> MeshData:
    """Read a binary or ASCII STL file into a :class:`MeshData` (float64 vertices).

    ``merge=True`` merges bit-identical vertices (gives connectivity); ``merge=False`` keeps the
    soup (vertex ``3 * i + j`` is corner ``j`` of triangle ``i``)."""
    tri, fmt = read_stl_triangles(path)
    soup = np.asarray(tri, dtype=np.float64).reshape(-1, 3)
    if merge:
        vertices, inverse = weld(soup)
        faces = inverse.reshape(-1, 3)
    else:
        vertices = soup
        faces = np.arange(len(soup), dtype=np.int64).reshape(-1, 3)
    return MeshData(vertices=vertices, faces=faces, format=fmt)


def write_stl(
    path: str | os.PathLike[str],
    vertices: ArrayLike,
    faces: ArrayLike | None = None,
    *,
    ascii: bool = False,
    name: str = "aracmm",
) -> None:
    """Write triangles as an STL file (atomic).

    ``vertices`` ``(V, 3)`` with ``faces`` ``(F, 3)``, or ``(F, 3, 3)`` triangles with
    ``faces=None``. Normals are computed by the right-hand rule (zero for degenerate triangles).
    Binary STL stores float32; ASCII writes 17 significant digits, so float64 survives."""
    v = np.asarray(vertices, dtype=np.float64)
    if faces is None:
        if v.ndim != 3 or v.shape[1:] != (3, 3):
            raise ValueError(f"triangles must have shape (F, 3, 3), got {v.shape}")
        tri = v
    else:
        v = _as_points(v, "vertices")
        tri = v[_as_faces(faces, len(v))]
    if not np.isfinite(tri).all():
        raise ValueError("triangles contain NaN or infinite values")
    normals = face_normals(tri)
    if ascii:
        clean = re.sub(r"\s+", "_", name.strip()) or "aracmm"
        body = np.concatenate([normals[:, None, :], tri], axis=1).reshape(-1)
        facet = (
            "facet normal %.9g %.9g %.9g\n outer loop\n"
            "  vertex %.17g %.17g %.17g\n  vertex %.17g %.17g %.17g\n  vertex %.17g %.17g %.17g\n"
            " endloop\nendfacet\n"
        )
        text = (facet * len(tri)) % tuple(body.tolist())
        payload = f"solid {clean}\n{text}endsolid {clean}\n".encode("ascii")
        atomic_write(path, _payload_writer(payload))
        return
    rec = np.zeros(len(tri), dtype=STL_RECORD)
    rec["normal"] = normals
    rec["vertices"] = tri
    header = f"binary STL written by aracmm: {name}".encode("ascii", "replace")[:80]
    if header.lower().startswith(b"solid"):
        header = b"_" + header[:79]  # keep binary files from looking like ASCII ones
    header = header.ljust(STL_HEADER_BYTES, b" ")

    def write_binary(f: IO[bytes]) -> None:
        f.write(header)
        f.write(np.array([len(tri)], dtype="<u4").tobytes())
        f.write(rec.tobytes())

    atomic_write(path, write_binary)


# --------------------------------------------------------------------------------------------
# PLY

_PLY_TYPES = {
    "char": "i1",
    "int8": "i1",
    "uchar": "u1",
    "uint8": "u1",
    "short": "i2",
    "int16": "i2",
    "ushort": "u2",
    "uint16": "u2",
    "int": "i4",
    "int32": "i4",
    "uint": "u4",
    "uint32": "u4",
    "float": "f4",
    "float32": "f4",
    "double": "f8",
    "float64": "f8",
}


@dataclass
class _PlyElement:
    name: str
    count: int
    props: list[tuple[str, str, str | None]]  # (name, type, list count type or None)


def _parse_ply_header(
    data: bytes, path: str | os.PathLike[str]
) -> tuple[str, list[_PlyElement], int]:
    if not data.startswith(b"ply"):
        raise _fail(path, "not a PLY file (does not start with 'ply')")
    end = data.find(b"end_header")
    if end < 0:
        raise _fail(path, "malformed PLY: no 'end_header'")
    nl = data.find(b"\n", end)
    if nl < 0:
        if data[end:].strip() != b"end_header":
            raise _fail(path, "malformed PLY: no line end after 'end_header'")
        body_start = len(data)
    else:
        body_start = nl + 1
    try:
        header = data[:end].decode("ascii")
    except UnicodeDecodeError:
        raise _fail(path, "malformed PLY: non-ASCII header") from None
    fmt = ""
    elements: list[_PlyElement] = []
    for lineno, line in enumerate(header.splitlines()[1:], start=2):
        words = line.split()
        if not words or words[0] in ("comment", "obj_info"):
            continue
        if words[0] == "format":
            if len(words) != 3 or words[1] not in (
                "ascii",
                "binary_little_endian",
                "binary_big_endian",
            ):
                raise _fail(path, f"PLY header line {lineno}: unsupported format {line!r}")
            fmt = words[1]
        elif words[0] == "element":
            if len(words) != 3 or not words[2].isdigit():
                raise _fail(path, f"PLY header line {lineno}: malformed {line!r}")
            elements.append(_PlyElement(words[1], int(words[2]), []))
        elif words[0] == "property":
            if not elements:
                raise _fail(path, f"PLY header line {lineno}: property before any element")
            if len(words) == 5 and words[1] == "list":
                if words[2] not in _PLY_TYPES or words[3] not in _PLY_TYPES:
                    raise _fail(path, f"PLY header line {lineno}: unknown type in {line!r}")
                elements[-1].props.append((words[4], _PLY_TYPES[words[3]], _PLY_TYPES[words[2]]))
            elif len(words) == 3 and words[1] in _PLY_TYPES:
                elements[-1].props.append((words[2], _PLY_TYPES[words[1]], None))
            else:
                raise _fail(path, f"PLY header line {lineno}: malformed {line!r}")
        else:
            raise _fail(path, f"PLY header line {lineno}: unknown keyword {words[0]!r}")
    if not fmt:
        raise _fail(path, "malformed PLY: no 'format' line")
    return fmt, elements, body_start


def read_ply(path: str | os.PathLike[str]) -> PointData:
    """Read a PLY file: vertices (``x y z``), optional per-vertex ``red green blue`` and faces
    (``vertex_indices`` or ``vertex_index``; polygons are fanned into triangles). ``faces`` is
    ``None`` when the file has no face element (a point cloud)."""
    data = _read_bytes(path)
    fmt, elements, pos = _parse_ply_header(data, path)
    names = [e.name for e in elements]
    if "vertex" not in names:
        raise _fail(path, "PLY has no vertex element")
    values: dict[str, dict[str, Any]] = {}
    if fmt == "ascii":
        try:
            text = data[pos:].decode("ascii")
        except UnicodeDecodeError:
            raise _fail(path, "ASCII PLY body contains non-ASCII bytes") from None
        if text and not text[-1].isspace():
            raise _fail(path, "truncated ASCII PLY: the last line has no line end")
        tokens = text.split()
        at = 0
        for el in elements:
            values[el.name], at = _ply_ascii_element(tokens, at, el, path)
        if at != len(tokens):
            raise _fail(
                path, f"malformed ASCII PLY: {len(tokens) - at} values after the last element"
            )
    else:
        order = "<" if fmt == "binary_little_endian" else ">"
        for el in elements:
            values[el.name], pos = _ply_binary_element(data, pos, el, order, path)
        if pos != len(data):
            raise _fail(path, f"malformed PLY: {len(data) - pos} bytes after the last element")
    vert = values["vertex"]
    for axis in "xyz":
        if axis not in vert:
            raise _fail(path, f"PLY vertex element has no {axis!r} property")
    points = np.column_stack([np.asarray(vert[a], dtype=np.float64) for a in "xyz"])
    if not len(points):
        raise _fail(path, "PLY has no vertices")
    if not np.isfinite(points).all():
        bad = int(np.flatnonzero(~np.isfinite(points).all(axis=1))[0])
        raise _fail(path, f"PLY vertex {bad} has a NaN or infinite coordinate")
    colors = None
    if all(c in vert for c in ("red", "green", "blue")):
        cols = np.column_stack([np.asarray(vert[c]) for c in ("red", "green", "blue")])
        if np.issubdtype(cols.dtype, np.floating):  # some writers store 0..1 floats
            cols = np.rint(np.clip(cols * (255.0 if cols.max(initial=0) <= 1.0 else 1.0), 0, 255))
        colors = cols.astype(np.uint8)
    faces = None
    if "face" in values:
        face_lists = values["face"].get("vertex_indices", values["face"].get("vertex_index"))
        if face_lists is None:
            raise _fail(path, "PLY face element has no vertex_indices list")
        faces = _fan(face_lists, len(points), path)
    return PointData(points=points, colors=colors, faces=faces, format=f"ply-{fmt}")


def _fan(lists: Any, n_vertices: int, path: str | os.PathLike[str]) -> I64:
    if isinstance(lists, np.ndarray) and lists.ndim == 2:
        if lists.shape[1] < 3:
            raise _fail(path, "PLY face with fewer than 3 vertices")
        idx = lists.astype(np.int64)
        k = idx.shape[1]
        faces = np.stack(
            [np.repeat(idx[:, :1], k - 2, axis=1), idx[:, 1:-1], idx[:, 2:]], axis=2
        ).reshape(-1, 3)
    else:
        out = []
        for i, poly in enumerate(lists):
            if len(poly) < 3:
                raise _fail(path, f"PLY face {i} has {len(poly)} vertices (needs 3 or more)")
            p = np.asarray(poly, dtype=np.int64)
            out.append(np.column_stack([np.full(len(p) - 2, p[0]), p[1:-1], p[2:]]))
        faces = np.concatenate(out) if out else np.zeros((0, 3), dtype=np.int64)
    if faces.size and (faces.min() < 0 or faces.max() >= n_vertices):
        raise _fail(path, f"PLY face index out of range [0, {n_vertices})")
    return faces


def _ply_ascii_element(
    tokens: list[str], at: int, el: _PlyElement, path: str | os.PathLike[str]
) -> tuple[dict[str, Any], int]:
    out: dict[str, Any] = {}
    if all(lt is None for _, _, lt in el.props):
        width = len(el.props)
        need = width * el.count
        if at + need > len(tokens):
            raise _fail(path, f"truncated ASCII PLY: {el.name} element needs {el.count} rows")
        try:
            block = np.array(tokens[at : at + need], dtype=np.float64).reshape(el.count, width)
        except ValueError:
            raise _fail(path, f"malformed ASCII PLY: non-number in the {el.name} element") from None
        for j, (name, typ, _) in enumerate(el.props):
            col = block[:, j]
            out[name] = col.astype(typ) if typ[0] == "f" else col.astype(np.int64)
        return out, at + need
    # rows with list properties: fast path for a single list of constant length
    if len(el.props) == 1 and el.count > 0:
        name = el.props[0][0]
        try:
            k = int(tokens[at])
        except (IndexError, ValueError):
            raise _fail(path, f"truncated ASCII PLY: {el.name} element") from None
        need = (k + 1) * el.count
        if 0 <= k <= 64 and at + need <= len(tokens):
            lists: F64 | None
            try:
                lists = np.array(tokens[at : at + need], dtype=np.float64).reshape(el.count, k + 1)
            except ValueError:
                lists = None
            if lists is not None and (lists[:, 0] == k).all():
                if not (np.isfinite(lists).all() and (lists == np.rint(lists)).all()):
                    raise _fail(path, f"malformed ASCII PLY: non-integer in {el.name} lists")
                out[name] = lists[:, 1:].astype(np.int64)
                return out, at + need
    rows: dict[str, list[Any]] = {name: [] for name, _, _ in el.props}
    try:
        for _ in range(el.count):
            for name, _typ, lt in el.props:
                if lt is None:
                    rows[name].append(float(tokens[at]))
                    at += 1
                else:
                    k = int(tokens[at])
                    if k < 0:
                        raise ValueError("negative list length")
                    vals = [float(t) for t in tokens[at + 1 : at + 1 + k]]
                    if len(vals) != k:
                        raise IndexError
                    if not all(math.isfinite(v) and v == int(v) for v in vals):
                        raise ValueError("non-integer list entry")
                    rows[name].append([int(v) for v in vals])
                    at += 1 + k
    except IndexError:
        raise _fail(path, f"truncated ASCII PLY: {el.name} element") from None
    except (ValueError, OverflowError):
        raise _fail(path, f"malformed ASCII PLY: bad value in the {el.name} element") from None
    for name, _, lt in el.props:
        out[name] = rows[name] if lt is not None else np.asarray(rows[name])
    return out, at


def _ply_binary_element(
    data: bytes, pos: int, el: _PlyElement, order: str, path: str | os.PathLike[str]
) -> tuple[dict[str, Any], int]:
    out: dict[str, Any] = {}
    if all(lt is None for _, _, lt in el.props):
        dt = np.dtype([(name, order + typ) for name, typ, _ in el.props])
        need = dt.itemsize * el.count
        if pos + need > len(data):
            raise _fail(path, f"truncated binary PLY: {el.name} element needs {need} bytes")
        rec = np.frombuffer(data, dtype=dt, count=el.count, offset=pos)
        for name, _, _ in el.props:
            out[name] = rec[name]
        return out, pos + need
    if len(el.props) == 1 and el.count > 0:  # fast path: one list of constant length
        name, typ, lt = el.props[0]
        assert lt is not None
        if pos + np.dtype(lt).itemsize > len(data):
            raise _fail(path, f"truncated binary PLY: {el.name} element")
        k = int(np.frombuffer(data, dtype=order + lt, count=1, offset=pos)[0])
        if 0 <= k <= 64:
            dt = np.dtype([("n", order + lt), ("i", order + typ, (k,))])
            need = dt.itemsize * el.count
            if pos + need <= len(data):
                rec = np.frombuffer(data, dtype=dt, count=el.count, offset=pos)
                if (rec["n"] == k).all():
                    out[name] = rec["i"].reshape(el.count, k)
                    return out, pos + need
    rows: dict[str, list[Any]] = {name: [] for name, _, _ in el.props}
    size = len(data)
    for _ in range(el.count):
        for name, typ, lt in el.props:
            if lt is None:
                w = np.dtype(typ).itemsize
                if pos + w > size:
                    raise _fail(path, f"truncated binary PLY: {el.name} element")
                rows[name].append(np.frombuffer(data, order + typ, 1, pos)[0])
                pos += w
            else:
                w = np.dtype(lt).itemsize
                if pos + w > size:
                    raise _fail(path, f"truncated binary PLY: {el.name} element")
                k = int(np.frombuffer(data, order + lt, 1, pos)[0])
                pos += w
                wi = np.dtype(typ).itemsize * k
                if k < 0 or pos + wi > size:
                    raise _fail(path, f"truncated binary PLY: {el.name} element")
                rows[name].append(np.frombuffer(data, order + typ, k, pos).tolist())
                pos += wi
    for name, _, lt in el.props:
        out[name] = rows[name] if lt is not None else np.asarray(rows[name])
    return out, pos


def write_ply(
    path: str | os.PathLike[str],
    vertices: ArrayLike,
    faces: ArrayLike | None = None,
    *,
    colors: ArrayLike | None = None,
    scalars: dict[str, ArrayLike] | None = None,
    ascii: bool = False,
    double: bool = True,
    comment: str = "written by aracmm",
) -> None:
    """Write vertices (mm), optional ``(V, 3)`` RGB colours (uint8 or 0..255 floats), optional
    per-vertex float scalars (e.g. ``{"deviation": d}``, stored as ``float`` properties that
    CloudCompare and MeshLab show as scalar fields) and optional ``(F, 3)`` triangles as PLY
    (atomic). ``double=False`` stores float32 coordinates; the default float64 loses nothing.
    Binary files are ``binary_little_endian``."""
    v = _as_points(vertices, "vertices")
    f = _as_faces(faces, len(v)) if faces is not None else None
    c = _as_colors(colors, len(v))
    extra: dict[str, NDArray[np.float32]] = {}
    for key, val in (scalars or {}).items():
        arr = np.asarray(val, dtype=np.float32)
        if arr.shape != (len(v),) or not re.fullmatch(r"[A-Za-z_][A-Za-z0-9_]*", key):
            raise ValueError(f"scalar {key!r} must be a name and have shape ({len(v)},)")
        if key in ("x", "y", "z", "red", "green", "blue"):
            raise ValueError(f"scalar name {key!r} is taken")
        extra[key] = arr
    ftype = "double" if double else "float"
    lines = ["ply", f"format {'ascii' if ascii else 'binary_little_endian'} 1.0"]
    lines += [f"comment {line}" for line in comment.splitlines() if line.strip()]
    lines += [f"element vertex {len(v)}"] + [f"property {ftype} {a}" for a in "xyz"]
    if c is not None:
        lines += ["property uchar red", "property uchar green", "property uchar blue"]
    lines += [f"property float {key}" for key in extra]
    if f is not None:
        lines += [f"element face {len(f)}", "property list uchar int vertex_indices"]
    lines.append("end_header")
    header = ("\n".join(lines) + "\n").encode("ascii")
    if ascii:
        fmt_v = "%.17g %.17g %.17g" if double else "%.9g %.9g %.9g"
        cols: list[F64] = [v if double else v.astype(np.float32).astype(np.float64)]
        if c is not None:
            fmt_v += " %d %d %d"
            cols.append(c.astype(np.float64))
        for arr in extra.values():
            fmt_v += " %.9g"
            cols.append(arr.astype(np.float64)[:, None])
        table = np.concatenate(cols, axis=1)
        vtxt = ((fmt_v + "\n") * len(v)) % tuple(table.reshape(-1).tolist())
        ftxt = ("3 %d %d %d\n" * len(f)) % tuple(f.reshape(-1).tolist()) if f is not None else ""
        payload = header + vtxt.encode("ascii") + ftxt.encode("ascii")
    else:
        vdt = [(a, "<f8" if double else "<f4") for a in "xyz"]
        if c is not None:
            vdt += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
        vdt += [(key, "<f4") for key in extra]
        rec = np.zeros(len(v), dtype=np.dtype(vdt))
        for j, a in enumerate("xyz"):
            rec[a] = v[:, j]
        if c is not None:
            for j, a in enumerate(("red", "green", "blue")):
                rec[a] = c[:, j]
        for key, arr in extra.items():
            rec[key] = arr
        payload = header + rec.tobytes()
        if f is not None:
            if f.size and f.max() > np.iinfo(np.int32).max:
                raise ValueError("too many vertices for PLY int indices")
            frec = np.zeros(len(f), dtype=np.dtype([("n", "u1"), ("i", "<i4", (3,))]))
            frec["n"] = 3
            frec["i"] = f
            payload += frec.tobytes()

    atomic_write(path, _payload_writer(payload))


# --------------------------------------------------------------------------------------------
# Point files: CSV, XYZ, NIST .ds

_NUMBER = re.compile(r"^[+-]?(\d+\.?\d*|\.\d+)([eE][+-]?\d+)?$|^[+-]?(nan|inf|infinity)$", re.I)


def _is_number(token: str) -> bool:
    return bool(_NUMBER.match(token.strip()))


def _split(line: str, delimiter: str | None) -> list[str]:
    return [t.strip() for t in (line.split(delimiter) if delimiter else line.split())]


def _read_table(path: str | os.PathLike[str], *, kind: str, delimiter: str | None) -> F64:
    data = _read_bytes(path)
    try:
        text = data.decode("utf-8-sig")
    except UnicodeDecodeError:
        raise _fail(path, f"not a {kind} file: contains non-text bytes") from None
    if "\x00" in text:
        raise _fail(path, f"not a {kind} file: contains NUL bytes")
    lines = [
        (i, ln) for i, ln in enumerate(text.splitlines(), start=1)
        if ln.strip() and not ln.lstrip().startswith("#")
    ]  # fmt: skip
    if not lines:
        raise _fail(path, f"{kind} file has no data")
    if kind == "CSV" and delimiter is None:
        first = lines[0][1]
        delimiter = max((",", ";", "\t"), key=first.count)
        if first.count(delimiter) == 0:
            delimiter = None  # a single column or whitespace-separated
    head = _split(lines[0][1], delimiter)
    columns = [0, 1, 2]
    if not all(_is_number(t) for t in head if t):  # a header line
        names = [t.strip().strip('"').strip("'").lower() for t in head]
        for want in (("x", "y", "z"), ("x_mm", "y_mm", "z_mm")):
            if all(w in names for w in want):
                columns = [names.index(w) for w in want]
                break
        lines = lines[1:]
        if not lines:
            raise _fail(path, f"{kind} file has a header but no data")
    ncol = max(columns) + 1
    out = np.empty((len(lines), 3))
    try:
        block = [_split(ln, delimiter) for _, ln in lines]
        widths = np.fromiter((len(r) for r in block), dtype=np.int64, count=len(block))
        short = np.flatnonzero(widths < ncol)
        if short.size:
            i = int(short[0])
            raise _fail(
                path, f"line {lines[i][0]}: {widths[i]} columns, need at least {ncol} (x y z)"
            )
        cols = [[r[c] for r in block] for c in columns]
        for j in range(3):
            out[:, j] = np.array(cols[j], dtype=np.float64)
    except ValueError:
        for i, row in enumerate(block):
            for c in columns:
                if not _is_number(row[c]):
                    raise _fail(path, f"line {lines[i][0]}: {row[c]!r} is not a number") from None
        raise _fail(path, f"malformed {kind} file") from None
    return out


def _check_finite(path: str | os.PathLike[str], points: F64, drop_nonfinite: bool) -> F64:
    ok = np.isfinite(points).all(axis=1)
    if ok.all():
        return points
    if drop_nonfinite:
        points = points[ok]
        if not len(points):
            raise _fail(path, "no finite points")
        return points
    raise _fail(
        path,
        f"point {int(np.flatnonzero(~ok)[0])} is NaN or infinite ({int((~ok).sum())} such points)",
    )


def read_csv_points(path: str | os.PathLike[str], *, drop_nonfinite: bool = False) -> F64:
    """Points ``(N, 3)`` from a CSV file (``,`` ``;`` or tab; optional header; columns named
    ``x y z`` used when present, else the first three). NaN rows (missing points) raise unless
    ``drop_nonfinite``."""
    return _check_finite(path, _read_table(path, kind="CSV", delimiter=None), drop_nonfinite)


def read_xyz(path: str | os.PathLike[str], *, drop_nonfinite: bool = False) -> F64:
    """Points ``(N, 3)`` from a whitespace-separated XYZ file (optional header, ``#`` comments;
    columns after the third, e.g. normals or colours, are ignored)."""
    return _check_finite(path, _read_table(path, kind="XYZ", delimiter=None), drop_nonfinite)


def read_ds(path: str | os.PathLike[str]) -> F64:
    """Points from a NIST ``.ds`` file: the first line is N, then N lines ``x y z``."""
    data = _read_bytes(path)
    try:
        text = data.decode("ascii")
    except UnicodeDecodeError:
        raise _fail(path, "not a .ds file: contains non-ASCII bytes") from None
    lines = [ln for ln in text.splitlines() if ln.strip()]
    first = lines[0].split() if lines else []
    if len(first) != 1 or not first[0].isdigit():
        raise _fail(path, "not a .ds file: the first line must be the point count N")
    n = int(first[0])
    rows = lines[1:]
    if len(rows) != n:
        raise _fail(path, f".ds header says {n} points but the file has {len(rows)} lines")
    if n == 0:
        raise _fail(path, ".ds file has no points")
    try:
        vals = [r.split() for r in rows]
        bad = [i for i, v in enumerate(vals) if len(v) != 3]
        if bad:
            raise _fail(path, f"line {bad[0] + 2}: expected 3 numbers x y z")
        pts = np.array(vals, dtype=np.float64)
    except ValueError:
        raise _fail(path, "malformed .ds file: a value is not a number") from None
    return _check_finite(path, pts, False)


def write_csv_points(
    path: str | os.PathLike[str],
    points: ArrayLike,
    *,
    header: bool = True,
    extra: dict[str, ArrayLike] | None = None,
) -> None:
    """Write ``(N, 3)`` points (mm) as CSV ``x,y,z`` (17 significant digits), with a header
    line by default; ``extra`` adds named columns after ``z`` (atomic)."""
    p = np.asarray(points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"points must have shape (N, 3), got {p.shape}")
    cols = [p[:, 0], p[:, 1], p[:, 2]]
    names = ["x", "y", "z"]
    for k, v in (extra or {}).items():
        a = np.asarray(v)
        if a.shape != (len(p),):
            raise ValueError(f"extra column {k!r} must have shape ({len(p)},)")
        names.append(k)
        cols.append(a)
    rows = [
        ",".join(_fmt(x) for x in row)
        for row in zip(*[c.tolist() for c in cols], strict=True)
    ]  # fmt: skip
    text = (",".join(names) + "\n" if header else "") + "".join(r + "\n" for r in rows)
    payload = text.encode("utf-8")
    atomic_write(path, _payload_writer(payload))


def write_xyz(path: str | os.PathLike[str], points: ArrayLike, *, header: bool = False) -> None:
    """Write ``(N, 3)`` points as whitespace-separated ``x y z`` lines (atomic)."""
    p = _as_points(points)
    text = ("x y z\n" if header else "") + ("%.17g %.17g %.17g\n" * len(p)) % tuple(
        p.reshape(-1).tolist()
    )
    payload = text.encode("ascii")
    atomic_write(path, _payload_writer(payload))


def write_ds(path: str | os.PathLike[str], points: ArrayLike) -> None:
    """Write ``(N, 3)`` points in the NIST ``.ds`` format (atomic)."""
    p = _as_points(points)
    text = f"{len(p)}\n" + ("%.17g\t%.17g\t%.17g\n" * len(p)) % tuple(p.reshape(-1).tolist())
    payload = text.encode("ascii")
    atomic_write(path, _payload_writer(payload))


def _fmt(x: Any) -> str:
    if isinstance(x, float):
        return "nan" if x != x else f"{x:.17g}"
    return str(x)


# --------------------------------------------------------------------------------------------
# Dispatch


def _kind(path: str | os.PathLike[str]) -> str:
    """``stl``, ``ply``, ``csv``, ``xyz`` or ``ds``: by extension, else by content."""
    ext = Path(path).suffix.lower()
    if ext in (".stl", ".ply", ".csv", ".xyz", ".ds"):
        return ext[1:]
    if ext in (".txt", ".pts", ".asc"):
        return "xyz"
    data = _read_bytes(path)
    if data.startswith(b"ply"):
        return "ply"
    if _looks_ascii_stl(data):
        return "stl"
    if len(data) >= 84:
        count = int(np.frombuffer(data, dtype="<u4", count=1, offset=STL_HEADER_BYTES)[0])
        if len(data) == STL_HEADER_BYTES + 4 + 50 * count:
            return "stl"
    return "xyz"


def read_mesh(path: str | os.PathLike[str], *, merge: bool = True) -> MeshData:
    """A triangle mesh from an STL (binary or ASCII) or a PLY with faces; anything else (a
    point file, a PLY without faces) is a :class:`FileFormatError`. ``merge=False`` keeps an
    STL's triangle soup (faster; see :func:`read_stl`)."""
    kind = _kind(path)
    if kind == "stl":
        return read_stl(path, merge=merge)
    if kind == "ply":
        ply = read_ply(path)
        if ply.faces is None or not len(ply.faces):
            raise _fail(path, "not a mesh: the PLY file has no faces")
        return MeshData(ply.points, ply.faces, ply.colors, ply.format)
    raise _fail(path, f"not a mesh file (a .{kind} point file); use an STL or a PLY with faces")


def read_points(path: str | os.PathLike[str], *, drop_nonfinite: bool = False) -> PointData:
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


def write_mesh(
    path: str | os.PathLike[str], vertices: ArrayLike, faces: ArrayLike, **kw: Any
) -> None:
    """Write a mesh by extension: ``.stl`` (binary; ``ascii=True`` for text) or ``.ply``."""
    ext = Path(path).suffix.lower()
    if ext == ".stl":
        write_stl(path, vertices, faces, **kw)
    elif ext == ".ply":
        write_ply(path, vertices, faces, **kw)
    else:
        raise _fail(path, f"cannot write a mesh as {ext or 'a file without extension'!r}")


def write_points(path: str | os.PathLike[str], points: ArrayLike, **kw: Any) -> None:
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
        raise _fail(path, f"cannot write points as {ext or 'a file without extension'!r}")
