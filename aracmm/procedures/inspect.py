"""CAD-driven inspection (``aracmm inspect``): touch points of a part along their CAD normals,
evaluate the deviations and the plan's features, and report.

:func:`prepare` does everything that can be done before motion: the plan (or the automatic
points) moved into the arm's frame with the part frame, every touch's path planned and checked
against the CAD mesh and the arm's reach (:func:`aracmm.inspection.paths.plan_touch`), and the
transitions between touches checked too; a plan that would collide is refused here, naming
the point and the body part. :func:`run_inspect` then touches the points in order, each from
the safe height and back to it, and after every point hands the results so far to a callback
(the CLI rewrites its JSON and CSV files there), so that an interrupt or an error loses
nothing already measured. Lengths in mm, base frame unless named part frame.
"""

from __future__ import annotations

import datetime as _dt
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from aracmm import kinematics as K
from aracmm.compare import MeshIndex
from aracmm.compare import datum as D
from aracmm.compare.sampling import sample_surface
from aracmm.inspection import evaluate as E
from aracmm.inspection import paths as P
from aracmm.inspection.plan import InspectionPlan, PlanPoint, Tolerance, spread_points
from aracmm.machine import TRAVEL_SPEED_MM_S, Machine
from aracmm.planning import ProbeCycle
from aracmm.procedures.cycle import measure_point

F64 = NDArray[np.float64]

#: How far (mm) the ball's lowest point stays above the part's highest point between touches.
CLEARANCE_MM = 10.0


@dataclass(frozen=True)
class InspectSettings:
    """The part (its mesh in the part frame and ``part_T_base``), the plan, the physical tip
    radius (for the paths) and the effective one (compensation), the touch speed (mm/s),
    single or double touch, the vernier touch, the clearance above the part and the margins
    (mm) the ball keeps from the part and every body part keeps on the way."""

    model: Any
    mesh: Any  # aracmm.shapes.Mesh, part frame
    part_T_base: F64
    plan: InspectionPlan
    tip_radius: float
    effective_tip_radius: float
    touch_speed: float = 5.0
    single_touch: bool = False
    vernier: bool = False
    clearance: float = CLEARANCE_MM
    margin: float = 1.0


@dataclass
class Prepared:
    """The touches to make (``paths``, in order, one per plan point; None: skipped with the
    reason in ``skipped``), the part mesh's index in the base frame, the safe height."""

    settings: InspectSettings
    points: list[PlanPoint]
    paths: list[P.TouchPath | None]
    skipped: dict[str, str] = field(default_factory=dict)
    safe_z: float = 0.0
    #: per touch, the height (base z) of the joint move that turns the probe on the way to
    #: it from the touch before, when the safe height is too low for it (None: at the safe
    #: height)
    transit_z: list[float | None] = field(default_factory=list)
    #: the clearance check the paths were planned with (for the first move, at run time)
    check: P.Clearance | None = None


def base_T_part(s: InspectSettings) -> F64:
    return D.invert(s.part_T_base)


def to_base(s: InspectSettings, points: F64, normals: F64) -> tuple[F64, F64]:
    t = base_T_part(s)
    return D.apply(t, points), normals @ t[:3, :3].T


def _distance(index: MeshIndex) -> Callable[[F64], F64]:
    def dist(p: F64) -> F64:
        return np.asarray(index.closest(np.asarray(p, dtype=float).reshape(-1, 3)).distance)

    return dist


def base_mesh(s: InspectSettings) -> Any:
    """The part's mesh moved into the base frame."""
    from aracmm.shapes import Mesh

    return Mesh(D.apply(base_T_part(s), s.mesh.vertices), s.mesh.faces)


def clearance_check(s: InspectSettings, index: MeshIndex, floor_z: float) -> P.Clearance:
    """The ball against the part and the floor (the part's lowest point), and the stylus and
    the body against both (:mod:`aracmm.inspection.collision`)."""
    return P.combine([
        P.ball_clearance(_distance(index), s.tip_radius, floor_z),
        _body_check(s, index, floor_z),
    ])  # fmt: skip


def _body_check(s: InspectSettings, index: MeshIndex, floor_z: float) -> P.Clearance:
    """The stylus and the body (capsules) against the part's mesh and the floor, each with
    half the ball's margin (the stylus beside a wall it touches sideways is only the ball's
    radius less its own from it)."""
    from aracmm.inspection import collision as C

    body = C.ProbeBody.from_probe(s.model.probe)
    tris = C.MeshIndex(index.mesh.triangles)
    margin = 0.5 * s.margin
    radii = body.radii[1:]

    def check(poses: F64, margins: F64) -> P.Collision | None:
        clear = C.clearance(tris, poses, body, cutoff=margin + 1.0)[:, 1:]  # stylus, body
        near_body = np.flatnonzero(clear[:, 1] <= margin)
        if near_body.size:  # the capsule is cautious below the body's flat end: look again
            exact = C.body_cylinder_hits(tris, poses[near_body], body, margin)
            clear[near_body[~exact], 1] = np.inf
        a, b = body.segments_at(poses)
        low = np.minimum(a[:, 1:, 2], b[:, 1:, 2]) - radii - floor_z  # on the table
        bad = (clear <= margin) | (low < margin)
        rows = np.flatnonzero(bad.any(axis=1))
        if rows.size == 0:
            return None
        i = int(rows[0])
        k = int(np.argmax(bad[i]))
        if clear[i, k] <= margin:
            return P.Collision(i, C.PARTS[1 + k], float(clear[i, k]))
        return P.Collision(i, f"{C.PARTS[1 + k]} (on the table)", float(low[i, k]))

    return check


def auto_points(
    s: InspectSettings, n: int, tolerance: Tolerance | None, seed: int = 0
) -> list[PlanPoint]:
    """``n`` points spread over the part's surface (farthest-point sampling of a dense random
    sample, ``seed``): candidates where the ball fits (no other surface within a ball radius
    of the touching ball) and above the part's lowest point (the table)."""
    mesh = s.mesh
    area = float(mesh.face_areas.sum())
    pts, face = sample_surface(mesh, max(40.0 * n / area, 1e-3), seed=seed)
    normals = mesh.face_normals[face]
    index = MeshIndex(mesh)
    r = s.tip_radius
    ball = pts + r * normals
    fits = index.closest(ball).distance >= r * (1.0 - 1e-6) - 1e-6
    bp, _ = to_base(s, ball, normals)
    low = float(D.apply(base_T_part(s), mesh.vertices)[:, 2].min())
    keep = fits & (bp[:, 2] - r >= low + s.margin)
    pts, normals = pts[keep], normals[keep]
    pick = spread_points(pts, n, seed)
    return [PlanPoint(f"auto-{k + 1}", pts[i], normals[i], tolerance) for k, i in enumerate(pick)]


def prepare(
    s: InspectSettings,
    points: list[PlanPoint] | None = None,
    *,
    skip_unreachable: bool = False,
    progress: Callable[[int, int], None] | None = None,
) -> Prepared:
    """Plan every touch (``points``: default the plan's). A point with no clear way is a
    :class:`~aracmm.inspection.paths.PathError` (the plan is refused before motion), or with
    ``skip_unreachable`` (automatic points) skipped with its reason."""
    pts = list(s.plan.points if points is None else points)
    mesh_b = base_mesh(s)
    index = MeshIndex(mesh_b)
    top = float(mesh_b.vertices[:, 2].max())
    floor_z = float(mesh_b.vertices[:, 2].min())
    body_r = _body_radius(s)
    safe_z = top + max(s.tip_radius, body_r) + s.clearance
    check = clearance_check(s, index, floor_z)
    dist = _distance(index)
    settings = P.PathSettings(
        s.tip_radius, s.plan.standoff_mm, s.plan.max_travel_mm, safe_z, margin=s.margin
    )
    kin = s.model.kinematics
    out = Prepared(s, pts, [], safe_z=safe_z, check=check)
    at_b, n_b = to_base(s, np.array([p.at for p in pts]), np.array([p.normal for p in pts]))
    q = None
    for k, p in enumerate(pts):
        try:
            path = P.plan_touch(p.name, at_b[k], n_b[k], settings, kin, check, dist, near=q)
        except P.PathError as exc:
            if not skip_unreachable:
                raise
            out.paths.append(None)
            out.skipped[p.name] = str(exc)
        else:
            out.paths.append(path)
            q = _joints_at(kin, path.above, path.rotation, q)
        if progress is not None:
            progress(k + 1, len(pts))
    if all(x is None for x in out.paths):
        raise P.PathError(
            "no point of the inspection can be touched: " + next(iter(out.skipped.values()), "")
        )
    _check_transitions(out, check)
    return out


def _body_radius(s: InspectSettings) -> float:
    return 0.5 * float(s.model.probe.body_diameter_mm)


def _joints_at(kin: K.Kinematics, p: F64, rot: F64, near: F64 | None) -> F64 | None:
    pose = P.poses_at(p[None], rot)
    res = K.ik(kin, pose, near=near)
    return res.joints[0] if res.ok[0] else near


#: Extra heights (mm above the safe height) tried for a joint move that turns the probe.
TRANSIT_RISES_MM = (0.0, 25.0, 50.0, 100.0, 150.0)


def _check_transitions(prep: Prepared, check: P.Clearance) -> None:
    """Between two touches the ball goes from one's ``above`` to the next's at the safe
    height: straight when the orientation is the same, else a joint move, made higher
    (straight up first, and straight down after) where the safe height is too low for it
    (:data:`TRANSIT_RISES_MM`). The sampled poses are checked; a transition that would sweep a
    body part through the part at every height is refused."""
    kin = prep.settings.model.kinematics
    prev: P.TouchPath | None = None
    q_prev: F64 | None = None
    prep.transit_z = [None] * len(prep.paths)
    for k, path in enumerate(prep.paths):
        if path is None:
            continue
        q = _joints_at(kin, path.above, path.rotation, q_prev)
        if prev is not None and np.allclose(prev.rotation, path.rotation):
            poses = P.poses_at(P.sample_line(prev.above, path.above, 1.0), path.rotation)
            hit = P.check_transit(poses, check, 0.0)
            if hit is not None:
                raise _transit_error(prev, path, hit)
        elif prev is not None and q_prev is not None:
            hit = None
            for rise in TRANSIT_RISES_MM:
                z = prep.safe_z + rise
                a = np.array([prev.above[0], prev.above[1], z])
                b = np.array([path.above[0], path.above[1], z])
                qa = _joints_at(kin, a, prev.rotation, q_prev)
                qb = _joints_at(kin, b, path.rotation, qa)
                if qa is None or qb is None:
                    continue
                hit = P.check_transit(P.joint_path_poses(kin, qa, qb, 64), check, 0.0)
                if hit is None:
                    prep.transit_z[k] = z if rise > 0 else None
                    q = _joints_at(kin, path.above, path.rotation, qb)
                    break
            if hit is not None:
                raise _transit_error(prev, path, hit)
        prev, q_prev = path, q


def _transit_error(a: P.TouchPath, b: P.TouchPath, hit: P.Collision) -> P.PathError:
    return P.PathError(
        f"the move from point {a.name!r} to {b.name!r} would bring the {hit.part}"
        f" {-hit.clearance:.1f} mm into the part at every height tried (raise --clearance)"
    )


# ------------------------------------------------------------------------------------ run


@dataclass
class InspectRun:
    """The run so far: a result per plan point (``skipped`` until touched)."""

    prepared: Prepared
    results: list[E.PointResult]
    elapsed_s: float = 0.0
    completed: bool = False
    #: the point being touched (or last touched)
    current: str | None = None

    def rows(self) -> list[E.FeatureRow]:
        s = self.prepared.settings
        by_name = {r.point.name: r for r in self.results}
        return E.evaluate_features(s.plan, by_name, s.effective_tip_radius)


def initial_results(prep: Prepared) -> list[E.PointResult]:
    out = []
    for p, path in zip(prep.points, prep.paths, strict=True):
        note = prep.skipped.get(p.name, "not touched yet") if path is None else "not touched yet"
        out.append(E.point_result(p, None, 0.0, "skipped", note))
    return out


def _check_first_move(machine: Machine, prep: Prepared, path: P.TouchPath) -> None:
    """The joint move from wherever the arm is to the first point above the part, checked
    like the transitions before it is made."""
    if prep.check is None:
        return
    kin = prep.settings.model.kinematics
    q0 = np.asarray(machine.joints(), dtype=float)
    q1 = _joints_at(kin, path.above, path.rotation, q0)
    if q1 is None:
        return  # unreachable from here: the move itself says so
    hit = P.check_transit(P.joint_path_poses(kin, q0, q1, 96), prep.check, 0.0)
    if hit is not None:
        raise P.PathError(
            f"the move from where the arm is to above point {path.name!r} would bring the"
            f" {hit.part} into the part: move the arm above the part first (aracmm move)"
        )


def _go(machine: Machine, target: F64) -> None:
    if float(np.linalg.norm(machine.position() - target)) > 1e-3:
        machine.move(target, TRAVEL_SPEED_MM_S)


def run_inspect(
    machine: Machine,
    prep: Prepared,
    on_point: Callable[[InspectRun], None] | None = None,
    run: InspectRun | None = None,
) -> InspectRun:
    """Touch every planned point (the probe held at its path's orientation; straight down to
    the entry, straight to the start, the probe cycle, and the same way back up), calling
    ``on_point`` with the run after each. Errors other than a miss or a failed touch (which
    are results) propagate; ``run`` (default: a new one) holds what was measured then."""
    s = prep.settings
    cycle = ProbeCycle(
        double_touch=not s.single_touch, touch_speed=s.touch_speed, vernier=s.vernier
    )
    run = InspectRun(prep, initial_results(prep)) if run is None else run
    part_T_base = s.part_T_base
    t0 = machine.elapsed_s()
    prev: P.TouchPath | None = None
    for k, path in enumerate(prep.paths):
        if path is None:
            continue
        run.current = path.name
        if prev is None or not np.allclose(prev.rotation, path.rotation):
            z = prep.transit_z[k] if prep.transit_z else None
            if z is not None and prev is not None:
                _go(machine, np.array([prev.above[0], prev.above[1], z]))
            if prev is None:
                _check_first_move(machine, prep, path)
            machine.set_orientation(path.rotation)
            machine.travel(path.above if z is None else np.array([*path.above[:2], z]),
                           TRAVEL_SPEED_MM_S)  # fmt: skip
            _go(machine, path.above)
        else:
            _go(machine, path.above)
        _go(machine, path.entry)
        _go(machine, path.start)
        res = measure_point(machine, path.end, path.approach, cycle)
        point = prep.points[k]
        centre = None if res.centre is None else D.apply(part_T_base, res.centre)[0]
        run.results[k] = E.point_result(point, centre, s.effective_tip_radius, res.status, res.note)
        _go(machine, path.start)
        _go(machine, path.entry)
        _go(machine, path.above)
        prev = path
        run.elapsed_s = machine.elapsed_s() - t0
        if on_point is not None:
            on_point(run)
    run.completed = True
    run.elapsed_s = machine.elapsed_s() - t0
    return run


# --------------------------------------------------------------------------------- report


def report_dict(
    run: InspectRun,
    *,
    mesh_path: str,
    alignment: dict[str, Any] | None,
    arm: dict[str, Any] | None,
    title: str = "Inspection",
) -> dict[str, Any]:
    """The run as the report's dictionary (docs/inspection.md)."""
    s = run.prepared.settings
    rows = run.rows()
    now = _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds")
    summ = E.summary(run.results, rows)
    summ["completed"] = "yes" if run.completed else "no (interrupted)"
    summ["elapsed_s"] = round(run.elapsed_s, 1)
    return {
        "kind": "inspection",
        "title": title,
        "created": now,
        "part": {"mesh": mesh_path, "name": mesh_path.rsplit("/", 1)[-1]},
        "units": "mm",
        "points": E.report_points(run.results, s.effective_tip_radius),
        "features": [r.to_dict() for r in rows],
        "alignment": alignment,
        "arm": arm,
        "summary": summ,
    }
