"""Point files: CSV and XYZ. :func:`parse_csv_points`, :func:`parse_xyz`, :func:`csv_bytes` and
:func:`xyz_bytes` between bytes and arrays, and the path wrappers ``read_*`` / ``write_*``.

CSV: comma, semicolon or tab; an optional header; columns named ``x y z`` are used when
present, else the first three. XYZ: whitespace, optional header, ``#`` comments, extra columns
ignored. Coordinates in mm, written with 17 significant digits (float64 survives).
"""

from __future__ import annotations

import re
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from aracmm.io.arrays import as_points
from aracmm.io.files import Source, fail, read_bytes, write_bytes

F64 = NDArray[np.float64]

_NUMBER = re.compile(r"^[+-]?(\d+\.?\d*|\.\d+)([eE][+-]?\d+)?$|^[+-]?(nan|inf|infinity)$", re.I)


def _is_number(token: str) -> bool:
    return bool(_NUMBER.match(token.strip()))


def _split(line: str, delimiter: str | None) -> list[str]:
    return [t.strip() for t in (line.split(delimiter) if delimiter else line.split())]


def _parse_table(data: bytes, source: Source, *, kind: str, delimiter: str | None) -> F64:
    try:
        text = data.decode("utf-8-sig")
    except UnicodeDecodeError:
        raise fail(source, f"not a {kind} file: contains non-text bytes") from None
    if "\x00" in text:
        raise fail(source, f"not a {kind} file: contains NUL bytes")
    lines = [
        (i, ln) for i, ln in enumerate(text.splitlines(), start=1)
        if ln.strip() and not ln.lstrip().startswith("#")
    ]  # fmt: skip
    if not lines:
        raise fail(source, f"{kind} file has no data")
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
            raise fail(source, f"{kind} file has a header but no data")
    ncol = max(columns) + 1
    out = np.empty((len(lines), 3))
    try:
        block = [_split(ln, delimiter) for _, ln in lines]
        widths = np.fromiter((len(r) for r in block), dtype=np.int64, count=len(block))
        short = np.flatnonzero(widths < ncol)
        if short.size:
            i = int(short[0])
            raise fail(
                source, f"line {lines[i][0]}: {widths[i]} columns, need at least {ncol} (x y z)"
            )
        cols = [[r[c] for r in block] for c in columns]
        for j in range(3):
            out[:, j] = np.array(cols[j], dtype=np.float64)
    except ValueError:
        for i, row in enumerate(block):
            for c in columns:
                if not _is_number(row[c]):
                    raise fail(source, f"line {lines[i][0]}: {row[c]!r} is not a number") from None
        raise fail(source, f"malformed {kind} file") from None
    return out


def check_finite(source: Source, points: F64, drop_nonfinite: bool) -> F64:
    """``points`` when all are finite; else without the non-finite rows (``drop_nonfinite``)
    or a :class:`FileFormatError` naming the first one."""
    ok = np.isfinite(points).all(axis=1)
    if ok.all():
        return points
    if drop_nonfinite:
        points = points[ok]
        if not len(points):
            raise fail(source, "no finite points")
        return points
    raise fail(
        source,
        f"point {int(np.flatnonzero(~ok)[0])} is NaN or infinite ({int((~ok).sum())} such points)",
    )


def parse_csv_points(
    data: bytes, source: Source = "<bytes>", *, drop_nonfinite: bool = False
) -> F64:
    """Points ``(N, 3)`` from CSV ``data`` (``,`` ``;`` or tab; optional header; columns named
    ``x y z`` used when present, else the first three). NaN rows (missing points) raise unless
    ``drop_nonfinite``."""
    table = _parse_table(data, source, kind="CSV", delimiter=None)
    return check_finite(source, table, drop_nonfinite)


def parse_xyz(data: bytes, source: Source = "<bytes>", *, drop_nonfinite: bool = False) -> F64:
    """Points ``(N, 3)`` from whitespace-separated XYZ ``data`` (optional header, ``#``
    comments; columns after the third, e.g. normals or colours, are ignored)."""
    table = _parse_table(data, source, kind="XYZ", delimiter=None)
    return check_finite(source, table, drop_nonfinite)


def csv_bytes(
    points: ArrayLike, *, header: bool = True, extra: dict[str, ArrayLike] | None = None
) -> bytes:
    """``(N, 3)`` points (mm) as CSV ``x,y,z`` (17 significant digits), with a header line by
    default; ``extra`` adds named columns after ``z``."""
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
    return text.encode("utf-8")


def xyz_bytes(points: ArrayLike, *, header: bool = False) -> bytes:
    """``(N, 3)`` points as whitespace-separated ``x y z`` lines (17 significant digits)."""
    p = as_points(points)
    text = ("x y z\n" if header else "") + ("%.17g %.17g %.17g\n" * len(p)) % tuple(
        p.reshape(-1).tolist()
    )
    return text.encode("ascii")


def _fmt(x: Any) -> str:
    if isinstance(x, float):
        return "nan" if x != x else f"{x:.17g}"
    return str(x)


# --------------------------------------------------------------------------------------------
# Files


def read_csv_points(path: Source, *, drop_nonfinite: bool = False) -> F64:
    """Points ``(N, 3)`` from a CSV file (see :func:`parse_csv_points`)."""
    return parse_csv_points(read_bytes(path), path, drop_nonfinite=drop_nonfinite)


def read_xyz(path: Source, *, drop_nonfinite: bool = False) -> F64:
    """Points ``(N, 3)`` from an XYZ file (see :func:`parse_xyz`)."""
    return parse_xyz(read_bytes(path), path, drop_nonfinite=drop_nonfinite)


def write_csv_points(
    path: Source,
    points: ArrayLike,
    *,
    header: bool = True,
    extra: dict[str, ArrayLike] | None = None,
) -> None:
    """Write points as CSV, atomically (see :func:`csv_bytes`)."""
    write_bytes(path, csv_bytes(points, header=header, extra=extra))


def write_xyz(path: Source, points: ArrayLike, *, header: bool = False) -> None:
    """Write points as XYZ, atomically (see :func:`xyz_bytes`)."""
    write_bytes(path, xyz_bytes(points, header=header))
