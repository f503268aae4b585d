"""What a scan keeps on disk: the journal (every point, fsynced before the next motion) and
the outputs computed from it (STL, PLY, CSV, the JSON report), each written atomically.

The outputs are computed from the journal's records alone, so a resumed scan writes the same
STL, PLY and CSV as an uninterrupted one of the same points.
"""

from __future__ import annotations

import contextlib
import fcntl
import hashlib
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
        """A record from its JSON form, every field checked (:func:`check_record`); a
        ``ValueError`` says what is wrong."""
        check_record(d)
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


#: The statuses a record may have.
STATUSES = ("ok", "missing", "failed")


def _is_int(v: Any) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _is_number(v: Any) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)


def _is_xyz(v: Any) -> bool:
    return isinstance(v, list | tuple) and len(v) == 3 and all(_is_number(x) for x in v)


def check_record(d: Any) -> None:
    """A journal record's JSON form: whole row and column numbers (not 1.7, not ``true``), a
    known status, an ``ok`` record with a finite centre (no NaN, no inf), finite touches, a
    whole number of attempts, a finite time, a text note. Raises ``ValueError`` (what is
    wrong); the grid's bounds are checked by the caller, who knows the grid."""
    if not isinstance(d, dict):
        raise ValueError(f"a record must be a JSON object, got {type(d).__name__}")
    for key in ("i", "k"):
        if key not in d:
            raise ValueError(f"no {key!r}")
        if not _is_int(d[key]) or d[key] < 0:
            raise ValueError(f"{key!r} must be a whole number >= 0, got {d[key]!r}")
    if d.get("status") not in STATUSES:
        raise ValueError(f"status must be one of {', '.join(STATUSES)}, got {d.get('status')!r}")
    c = d.get("centre")
    if c is not None and not _is_xyz(c):
        raise ValueError(f"centre must be three finite numbers or null, got {c!r}")
    if d["status"] == "ok" and c is None:
        raise ValueError("an ok record needs its centre")
    touches = d.get("touches", [])
    if not isinstance(touches, list) or not all(_is_xyz(t) for t in touches):
        raise ValueError("touches must be a list of three finite numbers each")
    attempts = d.get("attempts", 1)
    if not _is_int(attempts) or not 0 <= attempts <= 1_000_000:
        raise ValueError(f"attempts must be a whole number >= 0, got {attempts!r}")
    if not _is_number(d.get("time_s", 0.0)):
        raise ValueError(f"time_s must be a finite number, got {d.get('time_s')!r}")
    if not isinstance(d.get("note", ""), str):
        raise ValueError("note must be text")


def _lock(fd: int, p: Path) -> None:
    """An exclusive lock on the journal while a command uses it (released when closed)."""
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        os.close(fd)
        raise ScanError(
            f"{p}: the journal is in use by another aracmm command (a scan or a resume);"
            " wait for it to finish"
        ) from None
    except OSError:  # a file system without locks: go on unlocked
        pass


@dataclass
class Journal:
    """An append-only JSON-lines file: a header with the scan's parameters, then one line per
    measured point, each flushed and fsynced before the scan moves on.

    Opened or created with ``lock=True`` (as a scan does), the journal stays open and
    exclusively locked (``flock``) until :meth:`close`: a second command on the same journal
    is refused instead of measuring the same points twice."""

    path: Path
    params: dict[str, Any]
    records: list[PointRecord] = field(default_factory=list)
    truncated_tail: bool = False
    fd: int | None = field(default=None, repr=False, compare=False)

    @classmethod
    def create(
        cls, path: str | os.PathLike[str], params: dict[str, Any], *, lock: bool = False
    ) -> Journal:
        p = Path(path)
        header = {"kind": JOURNAL_KIND, "version": JOURNAL_VERSION, "params": params}
        line = (json.dumps(header, separators=(",", ":")) + "\n").encode()
        try:
            fd = os.open(p, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_APPEND, 0o666)
        except FileExistsError:
            raise ScanError(
                f"{p}: a journal already exists; resume it with --resume {p}, or remove it"
            ) from None
        except OSError as exc:
            raise ScanError(f"{p}: cannot create the journal: {exc.strerror or exc}") from None
        try:
            if lock:
                _lock(fd, p)
            _write_all(fd, line, p)
        except BaseException:
            with contextlib.suppress(OSError):
                os.close(fd)
            with contextlib.suppress(OSError):
                p.unlink()
            raise
        if not lock:
            os.close(fd)
            return cls(p, params)
        return cls(p, params, fd=fd)

    @classmethod
    def open(
        cls, path: str | os.PathLike[str], *, lock: bool = False, writable: bool = True
    ) -> Journal:
        """Read and check the journal at ``path``, record by record (a line that is not a valid
        record is an error naming it; a torn last line, from a crash in the middle of a write,
        is dropped). ``lock``: keep it open and locked (see the class); ``writable``: it will
        be appended to (a read-only journal is refused now, before anything moves)."""
        p = Path(path)
        fd: int | None = None
        try:
            if p.is_dir():
                raise ScanError(f"{p}: is a directory, not a journal")
            if lock:
                fd = os.open(p, (os.O_RDWR | os.O_APPEND) if writable else os.O_RDONLY)
                _lock(fd, p)
            elif writable and not os.access(p, os.W_OK) and p.exists():
                raise PermissionError(13, "Permission denied", str(p))
            raw = p.read_bytes()
        except FileNotFoundError:
            raise ScanError(f"{p}: no such journal") from None
        except PermissionError:
            if fd is not None:
                os.close(fd)
            hint = " (to write its outputs only: --outputs-only)" if writable else ""
            raise ScanError(
                f"{p}: cannot open the journal for writing: permission denied{hint}"
            ) from None
        except OSError as exc:
            if fd is not None:
                os.close(fd)
            raise ScanError(f"{p}: cannot read: {exc.strerror or exc}") from None
        try:
            j = cls._parse(p, raw, fd)
        except BaseException:
            if fd is not None:
                os.close(fd)
            raise
        if j.truncated_tail and writable:
            # drop the torn line so that the next append starts on a clean line
            keep = len(raw) - len(raw.split(b"\n")[-1])
            try:
                if fd is not None:
                    os.ftruncate(fd, keep)
                else:
                    with open(p, "r+b") as f:
                        f.truncate(keep)
            except OSError as exc:
                j.close()
                raise ScanError(f"{p}: cannot repair the torn last line: {exc.strerror}") from None
        return j

    @classmethod
    def _parse(cls, p: Path, raw: bytes, fd: int | None) -> Journal:
        lines = raw.split(b"\n")
        truncated = bool(lines and lines[-1].strip())  # a last line without its newline
        lines = lines[:-1]  # the torn line, or the empty string after the last newline
        try:
            header = json.loads(lines[0]) if lines and lines[0].strip() else None
        except (ValueError, RecursionError):
            header = None
        if not isinstance(header, dict) or header.get("kind") != JOURNAL_KIND:
            raise ScanError(f"{p}: not an aracmm scan journal")
        if header.get("version") != JOURNAL_VERSION:
            raise ScanError(f"{p}: journal version {header.get('version')!r} is not supported")
        if not isinstance(header.get("params"), dict):
            raise ScanError(f"{p}: line 1 (the header) is damaged: no parameters")
        records = []
        for n, line in enumerate(lines[1:], start=2):
            if not line.strip():
                continue
            try:
                records.append(PointRecord.from_dict(json.loads(line)))
            except (ValueError, RecursionError, TypeError) as exc:
                why = (
                    "not JSON"
                    if isinstance(exc, json.JSONDecodeError | UnicodeDecodeError)
                    else exc
                )
                raise ScanError(
                    f"{p}: line {n} is corrupt ({why}); remove that line to measure its point again"
                ) from None
        return cls(p, header["params"], records, truncated, fd)

    def check_grid(self, rows: int, cols: int) -> None:
        """Every record's row and column inside a ``rows`` x ``cols`` grid, or an error."""
        for r in self.records:
            if not (r.i < rows and r.k < cols):
                raise ScanError(
                    f"{self.path}: a record for row {r.i} col {r.k} is outside the journal's"
                    f" {rows} x {cols} grid (damaged or edited)"
                )

    def append(self, rec: PointRecord) -> None:
        """Write ``rec`` as one line and fsync it (an OS error, e.g. a full disk, is raised as
        is: the caller stops the arm first)."""
        line = (rec.to_json() + "\n").encode()
        if self.fd is not None:
            _write_all(self.fd, line, self.path)
        else:
            fd = os.open(self.path, os.O_WRONLY | os.O_APPEND)
            try:
                _write_all(fd, line, self.path)
            finally:
                os.close(fd)
        self.records.append(rec)

    def close(self) -> None:
        """Release the lock and close the file (if this journal holds it open)."""
        if self.fd is not None:
            with contextlib.suppress(OSError):
                os.close(self.fd)
            self.fd = None

    def latest(self) -> dict[tuple[int, int], PointRecord]:
        """The last record of every point (a point re-measured after a resume wins)."""
        out: dict[tuple[int, int], PointRecord] = {}
        for r in self.records:
            out[(r.i, r.k)] = r
        return out


def _write_all(fd: int, data: bytes, p: Path) -> None:
    view = memoryview(data)
    while view:
        n = os.write(fd, view)
        view = view[n:]
    os.fsync(fd)


# -------------------------------------------------------------------------------- checks


#: The most points a grid may have (a 300 x 300 grid: days of arm time already).
MAX_POINTS = 90_000
#: The slowest probing speed (mm/s). Far below it the arm does not move at the speed asked for
#: (at 0.001 mm/s a 2 x 2 scan's dry run says 2005 s, the simulated arm takes 18 s); from 0.05
#: to 5 mm/s the dry run and the arm agree within 0.3 s (of 4 to 44 s).
MIN_PROBE_SPEED_MM_S = 0.05


def check_settings(model: Any, settings: Any) -> None:
    """Every value of a scan (:class:`~aracmm.procedures.scan.ScanSettings`) checked before
    the port is opened: the grid's size, speeds
    within the arm's straight-line limit (``motion.tool_max_speed_mm_s``) and above
    :data:`MIN_PROBE_SPEED_MM_S`, a back-off inside the search, a finite clearance, sane
    repeats. Raises :class:`ScanError` (one line); a resumed journal's values are checked the
    same way."""
    g, c, r = settings.grid, settings.cycle, settings.retract
    if g.n_points > MAX_POINTS:
        raise ScanError(
            f"--rows {g.rows} x --cols {g.cols} = {g.n_points} points: at most {MAX_POINTS}"
            " points per scan (split the part into several scans)"
        )
    vmax = float(model.motion.tool_max_speed_mm_s)
    speeds = [("--travel-speed", settings.travel_speed), ("--touch-speed", c.touch_speed)]
    if c.double_touch:
        speeds.append(("--fast-speed", c.fast_speed))
    for name, v in speeds:
        if not (math.isfinite(v) and v > 0):
            raise ScanError(f"{name} must be a positive number of mm/s, got {v:g}")
        if v > vmax:
            raise ScanError(
                f"{name} {v:g} mm/s is faster than the arm's straight-line limit {vmax:g} mm/s"
                f" (motion.tool_max_speed_mm_s in {model.source})"
            )
    for name, v in (("--touch-speed", c.touch_speed), ("--fast-speed", c.fast_speed)):
        if (name == "--touch-speed" or c.double_touch) and v < MIN_PROBE_SPEED_MM_S:
            raise ScanError(
                f"{name} {v:g} mm/s is slower than the arm can probe at a steady speed (at"
                f" least {MIN_PROBE_SPEED_MM_S:g} mm/s)"
            )
    if c.double_touch and not (math.isfinite(c.backoff) and 0 < c.backoff <= g.max_travel):
        raise ScanError(
            f"--backoff must be positive and at most --max-travel ({g.max_travel:g} mm),"
            f" got {c.backoff:g}"
        )
    if not (math.isfinite(r.clearance) and 0 < r.clearance <= 1000.0):
        raise ScanError(f"--clearance must be between 0 and 1000 mm, got {r.clearance:g}")
    for name, v in (("slope_factor", r.slope_factor), ("lift", r.lift)):
        if not (math.isfinite(v) and 0 <= v <= 1000.0):
            raise ScanError(f"the retract's {name} must be between 0 and 1000, got {v:g}")
    if not 1 <= c.repeats <= 1000:
        raise ScanError(f"--repeat must be between 1 and 1000, got {c.repeats}")
    if not 0 <= c.retries <= 100:
        raise ScanError(f"--retries must be between 0 and 100, got {c.retries}")
    if not (c.spread_tol > 0):
        raise ScanError(f"--spread-tol must be positive, got {c.spread_tol:g}")


def file_digest(path: str | os.PathLike[str] | None) -> str | None:
    """The SHA-256 of a file's bytes (hex), or None when there is no such file."""
    if path is None:
        return None
    try:
        return hashlib.sha256(Path(path).read_bytes()).hexdigest()
    except OSError:
        return None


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


#: The output files of a scan, in the order they are written (the journal comes first).
OUTPUT_KINDS = ("stl", "ply", "centres_ply", "csv", "report")


def output_stem(stl: str | os.PathLike[str]) -> str:
    """The name the outputs share: ``stl`` without its ``.stl`` (any case); dots before it
    stay (``part.v1.stl`` -> ``part.v1``, ``wing_0.5mm.stl`` -> ``wing_0.5mm``). Anything else
    is an error: a name that does not end in ``.stl`` (``x.ply`` would have the STL and the
    point cloud write the same file), an empty one, a directory."""
    text = os.fspath(stl)
    name = Path(text).name
    if not text.strip() or not name:
        raise ScanError(f"-o {text!r}: give the STL file to write, e.g. -o scan.stl")
    if not name.lower().endswith(".stl") or len(name) <= 4:
        raise ScanError(
            f"-o {text}: the scan's output must be an STL file name ending in .stl"
            " (its .ply, .csv, report and journal go beside it)"
        )
    return text[: len(text) - 4]


def output_paths(stl: str | os.PathLike[str]) -> dict[str, Path]:
    """Every file of a scan that writes ``stl``: the STL, the surface and centres PLY, the CSV,
    the JSON report and the journal, named from :func:`output_stem`."""
    stem = output_stem(stl)
    return {
        "stl": Path(stl),
        "ply": Path(f"{stem}.ply"),
        "centres_ply": Path(f"{stem}_centres.ply"),
        "csv": Path(f"{stem}.csv"),
        "report": Path(f"{stem}.report.json"),
        "journal": Path(f"{stem}.journal.jsonl"),
    }


def check_outputs(stl: str | os.PathLike[str], *, overwrite: bool) -> dict[str, Path]:
    """Before anything moves: the outputs' names (:func:`output_paths`), their folder a folder
    that exists or can be made and can be written, and none of the outputs already there
    unless ``overwrite`` (the error names those that are). Returns the paths."""
    paths = output_paths(stl)
    folder = paths["stl"].parent
    try:
        for kind, q in paths.items():
            if q.is_dir():
                raise ScanError(f"{q}: is a directory (the scan's {kind} would go there)")
        if folder.exists() and not folder.is_dir():
            raise ScanError(f"{folder}: is not a folder")
        existing = [str(paths[k]) for k in OUTPUT_KINDS if paths[k].exists()]
        here = folder
        while not here.exists() and here != here.parent:
            here = here.parent
        if not os.access(here, os.W_OK | os.X_OK):
            raise ScanError(f"{here}: cannot write there (permission denied)")
    except OSError as exc:  # a name too long, a loop of links, ...
        raise ScanError(f"{os.fspath(stl)}: {exc.strerror or exc}") from None
    if existing and not overwrite:
        raise ScanError(
            f"{', '.join(existing)} already exist{'s' if len(existing) == 1 else ''}: pass"
            " --force to overwrite, or choose another -o"
        )
    return paths


def write_outputs(
    surf: ScanSurface,
    stl: str | os.PathLike[str],
    *,
    ascii_stl: bool = False,
    report: dict[str, Any] | None = None,
) -> dict[str, Path]:
    """STL (the paper's triangles, compensated points), PLY of the surface points and of the
    raw centres, CSV of every point with status, and the JSON report; each written atomically.
    Fewer than 2 x 2 neighbouring points make no triangle: then there is no STL (the others
    are written all the same; the returned paths lack ``stl``)."""
    from aracmm import io

    paths = output_paths(stl)
    flat = surf.points.reshape(-1, 3)
    valid = np.all(np.isfinite(flat), axis=1)
    remap = np.cumsum(valid) - 1
    verts = flat[valid]
    faces = remap[surf.faces] if len(surf.faces) else surf.faces
    written = dict(paths)
    del written["journal"]
    if len(faces):
        io.write_stl(paths["stl"], verts, faces, ascii=ascii_stl, name="aracmm_scan")
    else:
        del written["stl"]
    io.write_ply(paths["ply"], verts)
    io.write_ply(paths["centres_ply"], surf.centres.reshape(-1, 3)[valid])
    io.atomic_write(paths["csv"], _writer(_csv_bytes(surf)))
    if report is not None:
        body = json.dumps(report, indent=2, default=_json_default).encode()
        io.atomic_write(paths["report"], _writer(body + b"\n"))
    else:
        del written["report"]
    return {**written, "journal": paths["journal"]}


def _writer(data: bytes) -> Callable[[Any], None]:
    def write(f: Any) -> None:
        f.write(data)

    return write


def _csv_bytes(surf: ScanSurface) -> bytes:
    rows, cols = surf.status.shape
    out = ["row,col,status,x,y,z,centre_x,centre_y,centre_z,nx,ny,nz,normal_method"]
    for i in range(rows):
        for k in range(cols):
            if surf.status[i, k] == "skipped":  # a refined scan's lattice point not measured
                continue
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
