"""The NIST ``.ds`` point format (the first line is N, then N lines ``x y z``, mm):
:func:`parse_ds` and :func:`ds_bytes` between bytes and arrays, and the path wrappers
:func:`read_ds` and :func:`write_ds`.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from aracmm.io.arrays import as_points
from aracmm.io.files import Source, fail, read_bytes, write_bytes
from aracmm.io.points import check_finite

F64 = NDArray[np.float64]


def parse_ds(data: bytes, source: Source = "<bytes>") -> F64:
    """Points ``(N, 3)`` from NIST ``.ds`` ``data``: the first line is N, then N lines
    ``x y z``."""
    try:
        text = data.decode("ascii")
    except UnicodeDecodeError:
        raise fail(source, "not a .ds file: contains non-ASCII bytes") from None
    lines = [ln for ln in text.splitlines() if ln.strip()]
    first = lines[0].split() if lines else []
    if len(first) != 1 or not first[0].isdigit():
        raise fail(source, "not a .ds file: the first line must be the point count N")
    n = int(first[0])
    rows = lines[1:]
    if len(rows) != n:
        raise fail(source, f".ds header says {n} points but the file has {len(rows)} lines")
    if n == 0:
        raise fail(source, ".ds file has no points")
    try:
        vals = [r.split() for r in rows]
        bad = [i for i, v in enumerate(vals) if len(v) != 3]
        if bad:
            raise fail(source, f"line {bad[0] + 2}: expected 3 numbers x y z")
        pts = np.array(vals, dtype=np.float64)
    except ValueError:
        raise fail(source, "malformed .ds file: a value is not a number") from None
    return check_finite(source, pts, False)


def ds_bytes(points: ArrayLike) -> bytes:
    """``(N, 3)`` points in the NIST ``.ds`` format (17 significant digits, tab-separated)."""
    p = as_points(points)
    text = f"{len(p)}\n" + ("%.17g\t%.17g\t%.17g\n" * len(p)) % tuple(p.reshape(-1).tolist())
    return text.encode("ascii")


def read_ds(path: Source) -> F64:
    """Points from a NIST ``.ds`` file (see :func:`parse_ds`)."""
    return parse_ds(read_bytes(path), path)


def write_ds(path: Source, points: ArrayLike) -> None:
    """Write ``(N, 3)`` points in the NIST ``.ds`` format, atomically."""
    write_bytes(path, ds_bytes(points))
