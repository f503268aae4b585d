"""PLY: ``ascii``, ``binary_little_endian`` (and ``binary_big_endian`` for reading):
:func:`parse_ply` and :func:`ply_bytes` between bytes and arrays, and the path wrappers
:func:`read_ply` and :func:`write_ply`.

A vertex element with ``x y z`` and optional ``red green blue`` (uchar) and a face element with
a list property (polygons are fanned into triangles). Lengths in mm.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from aracmm.io.arrays import PointData, as_colors, as_faces, as_points
from aracmm.io.files import Source, fail, read_bytes, write_bytes

F64 = NDArray[np.float64]
I64 = NDArray[np.int64]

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


def _parse_ply_header(data: bytes, source: Source) -> tuple[str, list[_PlyElement], int]:
    if not data.startswith(b"ply"):
        raise fail(source, "not a PLY file (does not start with 'ply')")
    end = data.find(b"end_header")
    if end < 0:
        raise fail(source, "malformed PLY: no 'end_header'")
    nl = data.find(b"\n", end)
    if nl < 0:
        if data[end:].strip() != b"end_header":
            raise fail(source, "malformed PLY: no line end after 'end_header'")
        body_start = len(data)
    else:
        body_start = nl + 1
    try:
        header = data[:end].decode("ascii")
    except UnicodeDecodeError:
        raise fail(source, "malformed PLY: non-ASCII header") from None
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
                raise fail(source, f"PLY header line {lineno}: unsupported format {line!r}")
            fmt = words[1]
        elif words[0] == "element":
            if len(words) != 3 or not words[2].isdigit():
                raise fail(source, f"PLY header line {lineno}: malformed {line!r}")
            elements.append(_PlyElement(words[1], int(words[2]), []))
        elif words[0] == "property":
            if not elements:
                raise fail(source, f"PLY header line {lineno}: property before any element")
            if len(words) == 5 and words[1] == "list":
                if words[2] not in _PLY_TYPES or words[3] not in _PLY_TYPES:
                    raise fail(source, f"PLY header line {lineno}: unknown type in {line!r}")
                elements[-1].props.append((words[4], _PLY_TYPES[words[3]], _PLY_TYPES[words[2]]))
            elif len(words) == 3 and words[1] in _PLY_TYPES:
                elements[-1].props.append((words[2], _PLY_TYPES[words[1]], None))
            else:
                raise fail(source, f"PLY header line {lineno}: malformed {line!r}")
        else:
            raise fail(source, f"PLY header line {lineno}: unknown keyword {words[0]!r}")
    if not fmt:
        raise fail(source, "malformed PLY: no 'format' line")
    return fmt, elements, body_start


def parse_ply(data: bytes, source: Source = "<bytes>") -> PointData:
    """Parse PLY ``data``: vertices (``x y z``), optional per-vertex ``red green blue`` and faces
    (``vertex_indices`` or ``vertex_index``; polygons are fanned into triangles). ``faces`` is
    ``None`` when there is no face element (a point cloud); ``source`` names the data in
    errors."""
    fmt, elements, pos = _parse_ply_header(data, source)
    names = [e.name for e in elements]
    if "vertex" not in names:
        raise fail(source, "PLY has no vertex element")
    values: dict[str, dict[str, Any]] = {}
    if fmt == "ascii":
        try:
            text = data[pos:].decode("ascii")
        except UnicodeDecodeError:
            raise fail(source, "ASCII PLY body contains non-ASCII bytes") from None
        if text and not text[-1].isspace():
            raise fail(source, "truncated ASCII PLY: the last line has no line end")
        tokens = text.split()
        at = 0
        for el in elements:
            values[el.name], at = _ply_ascii_element(tokens, at, el, source)
        if at != len(tokens):
            raise fail(
                source, f"malformed ASCII PLY: {len(tokens) - at} values after the last element"
            )
    else:
        order = "<" if fmt == "binary_little_endian" else ">"
        for el in elements:
            values[el.name], pos = _ply_binary_element(data, pos, el, order, source)
        if pos != len(data):
            raise fail(source, f"malformed PLY: {len(data) - pos} bytes after the last element")
    vert = values["vertex"]
    for axis in "xyz":
        if axis not in vert:
            raise fail(source, f"PLY vertex element has no {axis!r} property")
    points = np.column_stack([np.asarray(vert[a], dtype=np.float64) for a in "xyz"])
    if not len(points):
        raise fail(source, "PLY has no vertices")
    if not np.isfinite(points).all():
        bad = int(np.flatnonzero(~np.isfinite(points).all(axis=1))[0])
        raise fail(source, f"PLY vertex {bad} has a NaN or infinite coordinate")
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
            raise fail(source, "PLY face element has no vertex_indices list")
        faces = _fan(face_lists, len(points), source)
    return PointData(points=points, colors=colors, faces=faces, format=f"ply-{fmt}")


def _fan(lists: Any, n_vertices: int, source: Source) -> I64:
    if isinstance(lists, np.ndarray) and lists.ndim == 2:
        if lists.shape[1] < 3:
            raise fail(source, "PLY face with fewer than 3 vertices")
        idx = lists.astype(np.int64)
        k = idx.shape[1]
        faces = np.stack(
            [np.repeat(idx[:, :1], k - 2, axis=1), idx[:, 1:-1], idx[:, 2:]], axis=2
        ).reshape(-1, 3)
    else:
        out = []
        for i, poly in enumerate(lists):
            if len(poly) < 3:
                raise fail(source, f"PLY face {i} has {len(poly)} vertices (needs 3 or more)")
            p = np.asarray(poly, dtype=np.int64)
            out.append(np.column_stack([np.full(len(p) - 2, p[0]), p[1:-1], p[2:]]))
        faces = np.concatenate(out) if out else np.zeros((0, 3), dtype=np.int64)
    if faces.size and (faces.min() < 0 or faces.max() >= n_vertices):
        raise fail(source, f"PLY face index out of range [0, {n_vertices})")
    return faces


def _ply_ascii_element(
    tokens: list[str], at: int, el: _PlyElement, source: Source
) -> tuple[dict[str, Any], int]:
    out: dict[str, Any] = {}
    if all(lt is None for _, _, lt in el.props):
        width = len(el.props)
        need = width * el.count
        if at + need > len(tokens):
            raise fail(source, f"truncated ASCII PLY: {el.name} element needs {el.count} rows")
        try:
            block = np.array(tokens[at : at + need], dtype=np.float64).reshape(el.count, width)
        except ValueError:
            raise fail(
                source, f"malformed ASCII PLY: non-number in the {el.name} element"
            ) from None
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
            raise fail(source, f"truncated ASCII PLY: {el.name} element") from None
        need = (k + 1) * el.count
        if 0 <= k <= 64 and at + need <= len(tokens):
            lists: F64 | None
            try:
                lists = np.array(tokens[at : at + need], dtype=np.float64).reshape(el.count, k + 1)
            except ValueError:
                lists = None
            if lists is not None and (lists[:, 0] == k).all():
                if not (np.isfinite(lists).all() and (lists == np.rint(lists)).all()):
                    raise fail(source, f"malformed ASCII PLY: non-integer in {el.name} lists")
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
        raise fail(source, f"truncated ASCII PLY: {el.name} element") from None
    except (ValueError, OverflowError):
        raise fail(source, f"malformed ASCII PLY: bad value in the {el.name} element") from None
    for name, _, lt in el.props:
        out[name] = rows[name] if lt is not None else np.asarray(rows[name])
    return out, at


def _ply_binary_element(
    data: bytes, pos: int, el: _PlyElement, order: str, source: Source
) -> tuple[dict[str, Any], int]:
    out: dict[str, Any] = {}
    if all(lt is None for _, _, lt in el.props):
        dt = np.dtype([(name, order + typ) for name, typ, _ in el.props])
        need = dt.itemsize * el.count
        if pos + need > len(data):
            raise fail(source, f"truncated binary PLY: {el.name} element needs {need} bytes")
        rec = np.frombuffer(data, dtype=dt, count=el.count, offset=pos)
        for name, _, _ in el.props:
            out[name] = rec[name]
        return out, pos + need
    if len(el.props) == 1 and el.count > 0:  # fast path: one list of constant length
        name, typ, lt = el.props[0]
        assert lt is not None
        if pos + np.dtype(lt).itemsize > len(data):
            raise fail(source, f"truncated binary PLY: {el.name} element")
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
                    raise fail(source, f"truncated binary PLY: {el.name} element")
                rows[name].append(np.frombuffer(data, order + typ, 1, pos)[0])
                pos += w
            else:
                w = np.dtype(lt).itemsize
                if pos + w > size:
                    raise fail(source, f"truncated binary PLY: {el.name} element")
                k = int(np.frombuffer(data, order + lt, 1, pos)[0])
                pos += w
                wi = np.dtype(typ).itemsize * k
                if k < 0 or pos + wi > size:
                    raise fail(source, f"truncated binary PLY: {el.name} element")
                rows[name].append(np.frombuffer(data, order + typ, k, pos).tolist())
                pos += wi
    for name, _, lt in el.props:
        out[name] = rows[name] if lt is not None else np.asarray(rows[name])
    return out, pos


def ply_bytes(
    vertices: ArrayLike,
    faces: ArrayLike | None = None,
    *,
    colors: ArrayLike | None = None,
    scalars: dict[str, ArrayLike] | None = None,
    ascii: bool = False,
    double: bool = True,
    comment: str = "written by aracmm",
) -> bytes:
    """The bytes of a PLY file of vertices (mm), optional ``(V, 3)`` RGB colours (uint8 or
    0..255 floats), optional per-vertex float scalars (e.g. ``{"deviation": d}``, stored as
    ``float`` properties that CloudCompare and MeshLab show as scalar fields) and optional
    ``(F, 3)`` triangles. ``double=False`` stores float32 coordinates; the default float64
    loses nothing. Binary files are ``binary_little_endian``."""
    v = as_points(vertices, "vertices")
    f = as_faces(faces, len(v)) if faces is not None else None
    c = as_colors(colors, len(v))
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
    return payload


# --------------------------------------------------------------------------------------------
# Files


def read_ply(path: Source) -> PointData:
    """Read a PLY file (see :func:`parse_ply`)."""
    return parse_ply(read_bytes(path), path)


def write_ply(
    path: Source,
    vertices: ArrayLike,
    faces: ArrayLike | None = None,
    *,
    colors: ArrayLike | None = None,
    scalars: dict[str, ArrayLike] | None = None,
    ascii: bool = False,
    double: bool = True,
    comment: str = "written by aracmm",
) -> None:
    """Write a PLY file atomically (see :func:`ply_bytes` for the arguments)."""
    payload = ply_bytes(
        vertices, faces, colors=colors, scalars=scalars, ascii=ascii, double=double,
        comment=comment,
    )  # fmt: skip
    write_bytes(path, payload)
