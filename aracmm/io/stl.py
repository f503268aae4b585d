"""STL, binary and ASCII: :func:`parse_stl` and :func:`stl_bytes` between bytes and arrays, and
the path wrappers :func:`read_stl_triangles`, :func:`read_stl` and :func:`write_stl`.

Binary records are the numpy structured dtype :data:`STL_RECORD` with explicit little-endian
byte order (normal, three vertices as ``<f4``, attribute ``<u2``). Binary or ASCII is told from
the content, not the first word: a binary file may start with ``solid``; it is binary when its
size is exactly ``84 + 50 * count``. Lengths in mm.
"""

from __future__ import annotations

import re

import numpy as np
from numpy.typing import ArrayLike, NDArray

from aracmm.io.arrays import MeshData, as_faces, as_points
from aracmm.io.files import Source, fail, read_bytes, write_bytes
from aracmm.shapes import face_normals, weld

F64 = NDArray[np.float64]

#: One binary STL triangle record (50 bytes), little-endian whatever the machine.
STL_RECORD = np.dtype(
    [("normal", "<f4", (3,)), ("vertices", "<f4", (3, 3)), ("attr", "<u2")], align=False
)
STL_HEADER_BYTES = 80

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


def looks_ascii_stl(data: bytes) -> bool:
    """True when the file starts with ``solid`` and its first 4 KiB are printable ASCII."""
    head = data[:4096]
    if head.lstrip()[:5].lower() != b"solid":
        return False
    arr = np.frombuffer(head, dtype=np.uint8)
    return bool((((arr >= 32) & (arr <= 126)) | ((arr >= 9) & (arr <= 13))).all())


def parse_stl(data: bytes, source: Source = "<bytes>") -> tuple[NDArray[np.float32] | F64, str]:
    """The raw triangles of STL ``data``, ``(F, 3, 3)`` (float32 from binary files, float64 from
    ASCII ones), and ``"stl-binary"`` or ``"stl-ascii"``; ``source`` names the data in errors.
    Binary or ASCII is told from the content (see :mod:`aracmm.io`)."""
    size = len(data)
    binary_ok = False
    count = -1
    if size >= STL_HEADER_BYTES + 4:
        count = int(np.frombuffer(data, dtype="<u4", count=1, offset=STL_HEADER_BYTES)[0])
        binary_ok = size == STL_HEADER_BYTES + 4 + 50 * count
    if binary_ok and not (looks_ascii_stl(data) and b"endsolid" in data[-1024:].lower()):
        if count == 0:
            raise fail(source, "binary STL has no triangles")
        rec = np.frombuffer(data, dtype=STL_RECORD, count=count, offset=STL_HEADER_BYTES + 4)
        tri = rec["vertices"]
        if not np.isfinite(tri).all():
            bad = int(np.flatnonzero(~np.isfinite(tri).reshape(count, -1).all(axis=1))[0])
            raise fail(source, f"binary STL triangle {bad} has a NaN or infinite coordinate")
        return tri, "stl-binary"
    if looks_ascii_stl(data):
        return _parse_ascii_stl(data, source), "stl-ascii"
    if size < STL_HEADER_BYTES + 4:
        raise fail(source, f"not an STL file: {size} bytes, too short for a binary STL header")
    expected = STL_HEADER_BYTES + 4 + 50 * count
    if size < expected:
        raise fail(
            source,
            f"truncated binary STL: header says {count} triangles ({expected} bytes), "
            f"file has {size} bytes",
        )
    raise fail(
        source,
        f"not an STL file: size {size} bytes does not match the binary header's {count} "
        f"triangles ({expected} bytes) and it is not ASCII STL",
    )


def _parse_ascii_stl(data: bytes, source: Source) -> F64:
    try:
        text = data.decode("ascii")
    except UnicodeDecodeError:
        raise fail(source, "ASCII STL contains non-ASCII bytes") from None
    tokens = text.split()
    low = [t.lower() for t in tokens]
    if not low or low[0] != "solid":
        raise fail(source, "ASCII STL does not start with 'solid'")
    try:
        start = low.index("facet")
    except ValueError:
        if "endsolid" in low:
            raise fail(source, "ASCII STL has no triangles") from None
        raise fail(source, "truncated ASCII STL: no 'facet' and no 'endsolid'") from None
    try:
        end = len(low) - 1 - low[::-1].index("endsolid")
    except ValueError:
        raise fail(source, "truncated ASCII STL: no closing 'endsolid'") from None
    body = low[start:end]
    if len(body) % 21:
        raise fail(
            source, f"malformed ASCII STL: {len(body)} tokens between the first facet and "
            "endsolid, not a whole number of facets",
        )  # fmt: skip
    n = len(body) // 21
    arr = np.array(body).reshape(n, 21)
    for col, word in _FACET_WORDS.items():
        bad = np.flatnonzero(arr[:, col] != word.decode())
        if bad.size:
            f = int(bad[0])
            raise fail(
                source,
                f"malformed ASCII STL: facet {f} has {arr[f, col]!r} where "
                f"{word.decode()!r} belongs",
            )
    try:
        nums = arr[:, _FACET_NUMBERS].astype(np.float64)
    except ValueError as exc:
        raise fail(source, f"malformed ASCII STL: a number is not a number ({exc})") from None
    if not np.isfinite(nums).all():
        first_bad = int(np.flatnonzero(~np.isfinite(nums).all(axis=1))[0])
        raise fail(source, f"ASCII STL facet {first_bad} has a NaN or infinite value")
    return nums[:, 3:].reshape(n, 3, 3)


def stl_bytes(
    vertices: ArrayLike,
    faces: ArrayLike | None = None,
    *,
    ascii: bool = False,
    name: str = "aracmm",
) -> bytes:
    """Triangles as the bytes of an STL file.

    ``vertices`` ``(V, 3)`` with ``faces`` ``(F, 3)``, or ``(F, 3, 3)`` triangles with
    ``faces=None``. Normals are computed by the right-hand rule (zero for degenerate triangles).
    Binary STL stores float32; ASCII writes 17 significant digits, so float64 survives."""
    v = np.asarray(vertices, dtype=np.float64)
    if faces is None:
        if v.ndim != 3 or v.shape[1:] != (3, 3):
            raise ValueError(f"triangles must have shape (F, 3, 3), got {v.shape}")
        tri = v
    else:
        v = as_points(v, "vertices")
        tri = v[as_faces(faces, len(v))]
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
        return f"solid {clean}\n{text}endsolid {clean}\n".encode("ascii")
    rec = np.zeros(len(tri), dtype=STL_RECORD)
    rec["normal"] = normals
    rec["vertices"] = tri
    header = f"binary STL written by aracmm: {name}".encode("ascii", "replace")[:80]
    if header.lower().startswith(b"solid"):
        header = b"_" + header[:79]  # keep binary files from looking like ASCII ones
    header = header.ljust(STL_HEADER_BYTES, b" ")
    return b"".join([header, np.array([len(tri)], dtype="<u4").tobytes(), rec.tobytes()])


# --------------------------------------------------------------------------------------------
# Files


def read_stl_triangles(path: Source) -> tuple[NDArray[np.float32] | F64, str]:
    """The raw triangles of an STL file, ``(F, 3, 3)`` (float32 from binary files, float64 from
    ASCII ones), and ``"stl-binary"`` or ``"stl-ascii"``. The fast path: no copying beyond the
    read, no merging."""
    return parse_stl(read_bytes(path), path)


def read_stl(path: Source, *, merge: bool = True) -> MeshData:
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
    path: Source,
    vertices: ArrayLike,
    faces: ArrayLike | None = None,
    *,
    ascii: bool = False,
    name: str = "aracmm",
) -> None:
    """Write triangles as an STL file, atomically (see :func:`stl_bytes` for the arguments)."""
    write_bytes(path, stl_bytes(vertices, faces, ascii=ascii, name=name))
