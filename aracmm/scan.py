"""Running a grid scan: the probe cycle at every point, the journal, resuming, the outputs.

The executor talks to a :class:`Machine` (the arm behind the link, or anything with the same
four motions), never to a serial port directly. Every measured point is appended to the journal
and flushed to disk (``fsync``) before the next motion starts, so an interrupted scan (Ctrl-C,
link loss, crash) loses nothing: ``resume`` re-reads the journal and measures only what is
missing. The outputs are computed from the journal's records alone, so a resumed scan writes the
same STL, PLY and CSV as an uninterrupted one of the same points.
"""

from __future__ import annotations

import json
import math
import os
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np
from numpy.typing import NDArray

from aracmm import __version__
from aracmm.errors import AracmmError
from aracmm.link.errors import (
    ProbeAlreadyTriggeredError,
    ProbeNoContactError,
    ProbeUnexpectedError,
)
from aracmm.motion import MoveRefusedError
from aracmm.planning import ProbeCycle, RetractPolicy, ScanGrid, iter_points, next_approach_height
from aracmm.surface import compensate, estimate_normals, grid_faces

F64 = NDArray[np.float64]

JOURNAL_KIND = "aracmm-scan-journal"
#: Travel hops up to this length (mm) between points are joint-interpolated moves.
JOINT_HOP_MM = 25.0
JOURNAL_VERSION = 1


class ScanError(AracmmError):
    """A scan that cannot start or continue (bad journal, mismatched resume, ...)."""


class ScanStopped(AracmmError):
    """The scan stopped before the end (a miss with --stop-on-miss, Ctrl-C, link loss);
    everything measured is in the journal."""


class Machine(Protocol):
    """What the scan needs from an arm. Positions are ball centres in the base frame (mm);
    the probe keeps the scan's approach orientation throughout."""

    def position(self) -> F64: ...

    def move(self, target: F64, speed: float) -> None:
        """Straight line, probe not armed (a trigger raises ProbeUnexpectedError)."""

    def probe(self, target: F64, speed: float) -> F64:
        """Straight line, probe armed: the ball centre at the trigger; raises
        ProbeNoContactError (reached ``target``) or ProbeAlreadyTriggeredError."""
        ...

    def recover(self) -> None:
        """Clear an alarm (after an unexpected trigger) so that motion can go on."""

    def stop(self) -> None:
        """Stop all motion at once (the out-of-band STOP)."""

    def elapsed_s(self) -> float:
        """The machine's clock (simulated time on the simulator)."""
        ...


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


# -------------------------------------------------------------------------------- executor


@dataclass(frozen=True)
class ScanSettings:
    grid: ScanGrid
    cycle: ProbeCycle = field(default_factory=ProbeCycle)
    retract: RetractPolicy = field(default_factory=RetractPolicy)
    travel_speed: float = 60.0  # mm/s, between points
    stop_on_miss: bool = False

    def to_params(self) -> dict[str, Any]:
        g = asdict(self.grid)
        c = asdict(self.cycle)
        if math.isinf(c["spread_tol"]):
            c["spread_tol"] = None
        return {
            "grid": g,
            "cycle": c,
            "retract": asdict(self.retract),
            "travel_speed": self.travel_speed,
            "stop_on_miss": self.stop_on_miss,
        }

    @classmethod
    def from_params(cls, d: dict[str, Any]) -> ScanSettings:
        g = dict(d["grid"])
        for key in ("corner", "row_dir", "col_dir", "approach"):
            g[key] = tuple(g[key])
        c = dict(d["cycle"])
        if c.get("spread_tol") is None:
            c["spread_tol"] = math.inf
        return cls(
            ScanGrid(**g),
            ProbeCycle(**c),
            RetractPolicy(**d["retract"]),
            float(d["travel_speed"]),
            bool(d["stop_on_miss"]),
        )


@dataclass
class ScanProgress:
    done: int
    total: int
    machine_s: float
    wall_s: float


def _heights(grid: ScanGrid, latest: dict[tuple[int, int], PointRecord]) -> F64:
    h = np.full((grid.rows, grid.cols), np.nan)
    up = -grid.approach_unit
    for (i, k), r in latest.items():
        if r.status == "ok" and r.centre is not None:
            h[i, k] = float(np.asarray(r.centre) @ up)
    return h


def _at_height(grid: ScanGrid, p: F64, h: float) -> F64:
    up = -grid.approach_unit
    return p + (h - float(p @ up)) * up


def run_scan(
    machine: Machine,
    settings: ScanSettings,
    journal: Journal,
    tip_radius: float,
    progress: Callable[[ScanProgress], None] | None = None,
) -> dict[tuple[int, int], PointRecord]:
    """Measure every grid point not yet in the journal; returns the latest record per point.

    Travel between points: up to the travel height (the higher of here and the next start),
    across, then down to the next start; the start height comes from
    :func:`~aracmm.planning.next_approach_height`. A trigger during travel (the surface was
    higher than expected) clears the alarm, rises to the corner's height and approaches from
    there. Ctrl-C stops the arm, retracts and raises :class:`ScanStopped`.
    """
    grid = settings.grid
    a = grid.approach_unit
    starts = grid.starts()
    ends = grid.ends()
    top = grid.corner_height
    latest = journal.latest()
    done = {p for p, r in latest.items() if r.status in ("ok", "missing")}
    heights = _heights(grid, latest)
    total = grid.n_points
    t0 = time.monotonic()
    m0 = machine.elapsed_s()
    lift = settings.retract.lift
    order = grid.order()
    before = {p: (order[n - 1] if n else None) for n, p in enumerate(order)}
    try:
        for i, k in iter_points(grid, done):
            # the neighbourhood of the point before in the grid's order, not of the last one
            # measured in this session: a resumed scan plans exactly as an uninterrupted one
            h_start = next_approach_height(
                grid, heights, (i, k), before[(i, k)], settings.retract, tip_radius
            )
            start = _at_height(grid, starts[i, k], h_start)
            note = ""
            try:
                _travel(machine, grid, start, settings.travel_speed, lift)
            except ProbeUnexpectedError:
                machine.recover()
                note = "contact during travel; approached from the corner height"
                here = machine.position()
                machine.move(_at_height(grid, here, top), settings.travel_speed)
                start = _at_height(grid, starts[i, k], top)
                _travel(machine, grid, start, settings.travel_speed, lift)
            rec = _measure_point(machine, settings, (i, k), start, ends[i, k], note)
            journal.append(rec)  # on disk before the next motion
            latest[(i, k)] = rec
            if rec.status == "ok" and rec.centre is not None:
                heights[i, k] = float(np.asarray(rec.centre) @ (-a))
            done.add((i, k))
            if progress is not None:
                progress(
                    ScanProgress(len(done), total, machine.elapsed_s() - m0, time.monotonic() - t0)
                )
            if rec.status == "missing" and settings.stop_on_miss:
                raise ScanStopped(
                    f"no contact at point row {i} col {k} within --max-travel; stopped "
                    f"(--stop-on-miss). {len(done)} of {total} points are in {journal.path}"
                )
        # finish clear of the part
        here = machine.position()
        machine.move(_at_height(grid, here, top), settings.travel_speed)
    except KeyboardInterrupt:
        machine.stop()
        machine.recover()
        here = machine.position()
        machine.move(_at_height(grid, here, max(top, float(here @ (-a)))), settings.travel_speed)
        raise ScanStopped(
            f"interrupted; {len(done)} of {total} points are in {journal.path}: "
            f"resume with aracmm scan --resume {journal.path}"
        ) from None
    return latest


def _travel(machine: Machine, grid: ScanGrid, start: F64, speed: float, lift: float) -> None:
    """From here to the next approach start, clear of the part.

    Up by ``lift`` (or to the start's height if that is lower), then a joint-interpolated hop
    straight to the start when it is short (:data:`JOINT_HOP_MM`): both ends of the hop are at
    least the retract clearance above every surface measured around them and a grid pitch
    apart, and the hop climbs or descends monotonically between them. Longer travel goes up to
    the higher of the two heights, across and down, in straight lines.
    """
    here = machine.position()
    up = -grid.approach_unit
    h_here = float(here @ up)
    h_to = float(start @ up)
    travel = getattr(machine, "travel", None)
    hop = float(np.linalg.norm((start - here) - ((start - here) @ up) * up))
    if travel is not None and hop <= JOINT_HOP_MM:
        h_lift = min(h_here + lift, max(h_to, h_here))
        if h_lift > h_here + 1e-9:
            machine.move(_at_height(grid, here, h_lift), speed)
        if np.linalg.norm(start - machine.position()) > 1e-9:
            travel(start, speed)
        return
    h_travel = max(h_here, h_to)
    if h_travel > h_here + 1e-9:
        machine.move(_at_height(grid, here, h_travel), speed)
    across = _at_height(grid, start, h_travel)
    if np.linalg.norm(across - machine.position()) > 1e-9:
        try:
            machine.move(across, speed)
        except MoveRefusedError:
            if travel is None:
                raise
            travel(across, speed)  # straightness does not matter up here: a joint move
    if h_travel > h_to + 1e-9:
        machine.move(start, speed)


def _measure_point(
    machine: Machine,
    settings: ScanSettings,
    ik: tuple[int, int],
    start: F64,
    end: F64,
    note: str,
) -> PointRecord:
    cyc = settings.cycle
    a = settings.grid.approach_unit
    attempts = 0
    touches: list[F64] = []
    for attempt in range(cyc.retries + 1):
        attempts = attempt + 1
        touches = []
        try:
            first = _touch(
                machine, start, end, cyc.fast_speed if cyc.double_touch else cyc.touch_speed
            )
        except ProbeNoContactError:
            machine.recover()
            return PointRecord(
                ik[0],
                ik[1],
                "missing",
                None,
                (),
                attempts,
                machine.elapsed_s(),
                note or "no contact within --max-travel",
            )
        except ProbeAlreadyTriggeredError:
            machine.recover()
            return PointRecord(
                ik[0],
                ik[1],
                "failed",
                None,
                (),
                attempts,
                machine.elapsed_s(),
                "the probe was already triggered at the start of the approach",
            )
        for rep in range(cyc.repeats):
            if cyc.double_touch or rep > 0:
                back = first - cyc.backoff * a
                machine.move(back, cyc.fast_speed)  # the back-off measures nothing: fast
                try:
                    c = _touch(machine, back, first + cyc.backoff * a, cyc.touch_speed)
                except ProbeNoContactError:
                    machine.recover()
                    continue  # the surface moved away: this repeat is lost
                touches.append(c)
            else:
                touches.append(first)
        if not touches:
            continue
        arr = np.array(touches)
        spread = float(np.max(np.ptp(arr @ (-a)[:, None], axis=0))) if len(arr) > 1 else 0.0
        if spread <= cyc.spread_tol:
            centre = cyc.combine(arr)
            return PointRecord(
                ik[0],
                ik[1],
                "ok",
                tuple(float(v) for v in centre),  # type: ignore[arg-type]
                tuple(tuple(float(v) for v in t) for t in arr),  # type: ignore[misc]
                attempts,
                machine.elapsed_s(),
                note,
            )
    return PointRecord(
        ik[0],
        ik[1],
        "failed",
        None,
        tuple(tuple(float(v) for v in t) for t in touches),  # type: ignore[misc]
        attempts,
        machine.elapsed_s(),
        f"touches spread more than --spread-tol {cyc.spread_tol:g} mm after {attempts} attempts",
    )


def _touch(machine: Machine, start: F64, end: F64, speed: float) -> F64:
    del start  # the probe line runs from where the arm is
    return np.asarray(machine.probe(end, speed), dtype=float)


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


def journal_params(settings: ScanSettings, extra: dict[str, Any]) -> dict[str, Any]:
    """The journal header's parameters: what a resume must match."""
    return {**settings.to_params(), **extra, "aracmm": __version__}


# -------------------------------------------------------------------------------- checks, dry run


@dataclass(frozen=True)
class PointProblem:
    i: int
    k: int
    where: str  # "start" (approach start at the corner height) or "end" (search end)
    xyz: tuple[float, float, float]
    reason: str


def check_grid(model: Any, grid: ScanGrid) -> list[PointProblem]:
    """Every approach start (at the corner's height) and every search end: reachable with the
    probe along the approach, inside the joint limits, and away from an arm singularity
    (``motion.min_conditioning``). Returns the problems (empty: the grid is fine)."""
    from aracmm import kinematics as K
    from aracmm import transforms as tf

    kin = model.kinematics
    out: list[PointProblem] = []
    for where, pts in (("start", grid.starts()), ("end", grid.ends())):
        flat = pts.reshape(-1, 3)
        res = K.ik(kin, tf.approach_poses(flat, grid.approach_unit))
        cond = K.arm_conditioning(kin, res.joints)
        for n in range(len(flat)):
            i, k = divmod(n, grid.cols)
            xyz = tuple(float(v) for v in flat[n])
            if not res.ok[n]:
                reason = K.explain_failure(kin, res, n)
            elif cond[n] < model.motion.min_conditioning:
                reason = (
                    f"too close to an arm singularity (conditioning {cond[n]:.4f} < "
                    f"{model.motion.min_conditioning:g})"
                )
            else:
                continue
            out.append(PointProblem(i, k, where, xyz, reason))  # type: ignore[arg-type]
    return out


def describe_problems(problems: list[PointProblem], limit: int = 3) -> str:
    """One line: how many points fail and the first few, with why."""
    pts = sorted({(p.i, p.k) for p in problems})
    first = "; ".join(
        f"row {p.i} col {p.k} {p.where} X {p.xyz[0]:.1f} Y {p.xyz[1]:.1f} Z {p.xyz[2]:.1f}: "
        f"{p.reason}"
        for p in problems[:limit]
    )
    more = f" (and {len(problems) - limit} more)" if len(problems) > limit else ""
    return f"{len(pts)} of the grid's points cannot be probed: {first}{more}"


class EstimatingMachine:
    """A :class:`Machine` that moves nothing: it plans every move with the motion planner's
    checks and time law (so an impossible line is found before any motion) and pretends the part
    is a plane at height ``surface_height`` (along -approach). Used for ``--dry-run``."""

    def __init__(
        self, model: Any, approach: F64, start_q: F64, surface_height: float, tip_radius: float
    ) -> None:
        from aracmm import kinematics as K

        self.model = model
        self.kin = model.kinematics
        self.approach = np.asarray(approach, dtype=float)
        self.q = np.asarray(start_q, dtype=float)
        self.pos = K.fk(self.kin, self.q[None])[0, :3, 3]
        self.surface = surface_height
        self.r = tip_radius
        self.clock = 0.0
        self.travel_mm = 0.0
        self.lines = 0

    def _line(self, target: F64, speed: float) -> None:
        from aracmm import kinematics as K
        from aracmm import motion
        from aracmm import transforms as tf

        pose = tf.approach_poses(np.asarray(target)[None], self.approach)[0]
        self.clock += motion.estimate_line_s(self.model, self.q, pose, speed_mm_s=speed)
        self.q = K.ik(self.kin, pose[None], near=self.q).joints[0]
        self.travel_mm += float(np.linalg.norm(np.asarray(target) - self.pos))
        self.pos = np.asarray(target, dtype=float)
        self.lines += 1

    def position(self) -> F64:
        return self.pos.copy()

    def move(self, target: F64, speed: float) -> None:
        self._line(target, speed)

    def travel(self, target: F64, speed: float) -> None:
        from aracmm import kinematics as K
        from aracmm import motion
        from aracmm import transforms as tf

        pose = tf.approach_poses(np.asarray(target)[None], self.approach)
        q1 = K.ik(self.kin, pose, near=self.q).joints[0]
        t = motion.estimate_joint_move_s(self.model, self.q, q1)
        dist = float(np.linalg.norm(np.asarray(target) - self.pos))
        self.clock += max(t, dist / speed)
        self.q = q1
        self.travel_mm += dist
        self.pos = np.asarray(target, dtype=float)
        self.lines += 1

    def probe(self, target: F64, speed: float) -> F64:
        up = -self.approach
        contact_h = self.surface + self.r
        if float(np.asarray(target) @ up) > contact_h:
            self._line(target, speed)
            raise ProbeNoContactError(0)
        if float(self.pos @ up) < contact_h:
            raise ProbeAlreadyTriggeredError(0)
        hit = self.pos + (float(self.pos @ up) - contact_h) * self.approach
        self._line(hit, speed)
        return hit

    def recover(self) -> None:
        pass

    def stop(self) -> None:
        pass

    def elapsed_s(self) -> float:
        return self.clock
