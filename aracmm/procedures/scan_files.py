"""What a scan keeps on disk: the journal (every point, fsynced before the next motion) and
the outputs computed from it (STL, PLY, CSV, the JSON report), each written atomically.

The outputs are computed from the journal's records alone, so a resumed scan writes the same
STL, PLY and CSV as an uninterrupted one of the same points.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from aracmm.errors import AracmmError
from aracmm.planning import ScanGrid
from aracmm.surface import compensate, estimate_normals, grid_faces

F64 = NDArray[np.float64]

JOURNAL_KIND = "aracmm-scan-journal"
JOURNAL_VERSION = 1


class ScanError(AracmmError):
    """A scan that cannot start or continue (bad journal, mismatched resume, ...)."""


# -------------------------------------------------------------------------------- journal


@dataclass(frozen=True)
class PointRecord:
    """One grid point's result. ``status``: ok, missing (no contact within the travel),
    failed (the touches did not agree, or the probe could not be freed)."""

    i: int
    k: int
    status: str
    centre: tuple[float, float, float] | None
    touches: tuple[tuple[float, float, float], ...] = ()
    attempts: int = 1
    time_s: float = 0.0
    note: str = ""

    def to_json(self) -> str:
        d = asdict(self)
        d["touches"] = [list(t) for t in self.touches]
        return json.dumps(d, separators=(",", ":"))

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> PointRecord:
        c = d.get("centre")
        return cls(
            int(d["i"]),
            int(d["k"]),
            str(d["status"]),
            tuple(float(v) for v in c) if c is not None else None,  # type: ignore[arg-type]
            tuple(tuple(float(v) for v in t) for t in d.get("touches", ())),  # type: ignore[misc]
            int(d.get("attempts", 1)),
            float(d.get("time_s", 0.0)),
            str(d.get("note", "")),
        )


@dataclass
class Journal:
    """An append-only JSON-lines file: a header with the scan's parameters, then one line per
    measured point, each flushed and fsynced before the scan moves on."""

    path: Path
    params: dict[str, Any]
    records: list[PointRecord] = field(default_factory=list)
    truncated_tail: bool = False

    @classmethod
    def create(cls, path: str | os.PathLike[str], params: dict[str, Any]) -> Journal:
        p = Path(path)
        if p.exists():
            raise ScanError(
                f"{p}: a journal already exists; resume it with --resume {p}, or remove it"
            )
        header = {"kind": JOURNAL_KIND, "version": JOURNAL_VERSION, "params": params}
        with open(p, "x", encoding="utf-8") as f:
            f.write(json.dumps(header, separators=(",", ":")) + "\n")
            f.flush()
            os.fsync(f.fileno())
        return cls(p, params)

    @classmethod
    def open(cls, path: str | os.PathLike[str]) -> Journal:
        p = Path(path)
        try:
            raw = p.read_bytes()
        except FileNotFoundError:
            raise ScanError(f"{p}: no such journal") from None
        except OSError as exc:
            raise ScanError(f"{p}: cannot read: {exc.strerror or exc}") from None
        lines = raw.split(b"\n")
        truncated = bool(lines and lines[-1].strip())  # a last line without its newline
        if truncated:
            lines = lines[:-1]
        try:
            header = json.loads(lines[0]) if lines and lines[0].strip() else None
        except (json.JSONDecodeError, UnicodeDecodeError):
            header = None
        if not isinstance(header, dict) or header.get("kind") != JOURNAL_KIND:
            raise ScanError(f"{p}: not an aracmm scan journal")
        if header.get("version") != JOURNAL_VERSION:
            raise ScanError(f"{p}: journal version {header.get('version')} is not supported")
        records = []
        for n, line in enumerate(lines[1:], start=2):
            if not line.strip():
                continue
            try:
                records.append(PointRecord.from_dict(json.loads(line)))
            except (json.JSONDecodeError, KeyError, TypeError, ValueError):
                raise ScanError(f"{p}: line {n} is corrupt") from None
        j = cls(p, header["params"], records, truncated)
        if truncated:
            # drop the torn line so that the next append starts on a clean line
            with open(p, "r+b") as f:
                f.truncate(len(b"\n".join(lines)) + 1)
        return j

    def append(self, rec: PointRecord) -> None:
        with open(self.path, "a", encoding="utf-8") as f:
            f.write(rec.to_json() + "\n")
            f.flush()
            os.fsync(f.fileno())
        self.records.append(rec)

    def latest(self) -> dict[tuple[int, int], PointRecord]:
        """The last record of every point (a point re-measured after a resume wins)."""
        out: dict[tuple[int, int], PointRecord] = {}
        for r in self.records:
            out[(r.i, r.k)] = r
        return out


# -------------------------------------------------------------------------------- outputs


@dataclass(frozen=True)
class ScanSurface:
    """The scan as arrays: raw centres, normals, compensated points (``(rows, cols, 3)``, NaN
    where missing), the normal method per point, and the faces over the flattened grid."""

    centres: F64
    normals: F64
    points: F64
    method: NDArray[np.int8]
    faces: NDArray[np.int64]
    status: NDArray[np.str_]


def build_surface(
    grid: ScanGrid, latest: dict[tuple[int, int], PointRecord], tip_radius: float
) -> ScanSurface:
    centres = np.full((grid.rows, grid.cols, 3), np.nan)
    status = np.full((grid.rows, grid.cols), "pending", dtype="<U8")
    for (i, k), r in latest.items():
        status[i, k] = r.status
        if r.status == "ok" and r.centre is not None:
            centres[i, k] = r.centre
    normals, method = estimate_normals(centres, grid.approach, grid.row_dir)
    points = compensate(centres, normals, tip_radius)
    valid = np.all(np.isfinite(points), axis=2)
    faces = grid_faces(valid, grid.approach, grid.row_dir, grid.col_dir)
    return ScanSurface(centres, normals, points, method, faces, status)


def output_paths(stl: str | os.PathLike[str]) -> dict[str, Path]:
    p = Path(stl)
    stem = p.with_suffix("")
    return {
        "stl": p,
        "ply": stem.with_suffix(".ply"),
        "centres_ply": Path(f"{stem}_centres.ply"),
        "csv": stem.with_suffix(".csv"),
        "report": Path(f"{stem}.report.json"),
        "journal": Path(f"{stem}.journal.jsonl"),
    }


def write_outputs(
    surf: ScanSurface,
    stl: str | os.PathLike[str],
    *,
    ascii_stl: bool = False,
    report: dict[str, Any] | None = None,
) -> dict[str, Path]:
    """STL (the paper's triangles, compensated points), PLY of the surface points and of the
    raw centres, CSV of every point with status, and the JSON report; each written atomically."""
    from aracmm import io

    paths = output_paths(stl)
    flat = surf.points.reshape(-1, 3)
    valid = np.all(np.isfinite(flat), axis=1)
    remap = np.cumsum(valid) - 1
    verts = flat[valid]
    faces = remap[surf.faces] if len(surf.faces) else surf.faces
    if len(faces) == 0:
        raise ScanError("no triangle can be made: fewer than 2 x 2 neighbouring points measured")
    io.write_stl(paths["stl"], verts, faces, ascii=ascii_stl, name="aracmm_scan")
    io.write_ply(paths["ply"], verts)
    io.write_ply(paths["centres_ply"], surf.centres.reshape(-1, 3)[valid])
    io.atomic_write(paths["csv"], _writer(_csv_bytes(surf)))
    if report is not None:
        body = json.dumps(report, indent=2, default=_json_default).encode()
        io.atomic_write(paths["report"], _writer(body + b"\n"))
    return paths


def _writer(data: bytes) -> Callable[[Any], None]:
    def write(f: Any) -> None:
        f.write(data)

    return write


def _csv_bytes(surf: ScanSurface) -> bytes:
    rows, cols = surf.status.shape
    out = ["row,col,status,x,y,z,centre_x,centre_y,centre_z,nx,ny,nz,normal_method"]
    for i in range(rows):
        for k in range(cols):
            p, c, n = surf.points[i, k], surf.centres[i, k], surf.normals[i, k]
            vals = [*p, *c, *n]
            cells = ["" if not math.isfinite(v) else f"{v:.6f}" for v in vals]
            out.append(f"{i},{k},{surf.status[i, k]}," + ",".join(cells) + f",{surf.method[i, k]}")
    return ("\n".join(out) + "\n").encode()


def _json_default(o: Any) -> Any:
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(type(o).__name__)
