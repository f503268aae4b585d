"""Kinematic calibration with the arm's own probe (``aracmm calibrate``).

The plan file names the artefacts (:mod:`aracmm.calibration.planfile`); :func:`plan_calibration`
lists every reachable pose on each of them (:func:`aracmm.calibration.plan.candidate_poses`),
picks the identification poses for observability (greedy D-optimality) and, from the rest,
held-out poses spread over the artefacts, and checks every place the ball will go before
anything moves. :func:`run_calibration` measures them (five touches a pose, each a probe cycle
along the sphere's normal), journaled pose by pose (fsynced; a resumed run measures only what
is missing), identifies the error model on the identification poses
(:func:`aracmm.calibration.identify.identify`) and validates it on the held-out ones.
:mod:`aracmm.procedures.rezero` re-identifies only the joint zeros on the reference sphere.
Lengths in mm, speeds in mm/s, angles in rad inside (degrees in the reports).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from aracmm import kinematics as K
from aracmm.calibration import identify as ident
from aracmm.calibration import model as CM
from aracmm.calibration.plan import (
    TOUCHES_PER_POSE,
    Poses,
    candidate_poses,
    select_poses,
)
from aracmm.calibration.planfile import CalibrationPlan
from aracmm.config import ArmModel
from aracmm.errors import AracmmError
from aracmm.machine import (
    TRAVEL_SPEED_MM_S,
    Machine,
    ProbeMissed,
    ProbeUnexpected,
    check_reachable,
)
from aracmm.planning import ProbeCycle
from aracmm.procedures.calibrate_fit import (
    PRIOR_MM,
    TOUCH_NOISE_MM,
    CalibrationCheck,
    CalibrationRun,
    HeldOut,
    _fit_centres,
    check_calibration,
    identify_calibration,
)
from aracmm.procedures.calibration_journal import CalibrationJournal, plan_digest
from aracmm.procedures.cycle import leave, touch

F64 = NDArray[np.float64]

#: Where each touch's search starts outside the sphere and how far past it it may go (mm).
STANDOFF_MM = 3.0
OVERTRAVEL_MM = 3.0
#: With ``find``, the first pose on each sphere searches this much farther (mm).
FIND_MARGIN_MM = 8.0
#: The double touch backs off this far (mm): lateral and tilted touches reverse several joints,
#: whose backlash (a few hundredths of a degree each) eats into a 0.5 mm back-off.
BACKOFF_MM = 1.0
#: The first touch's search speed (mm/s): below the usual 30 mm/s, whose segments can run
#: faster than asked (41.9 mm/s was seen on the simulated seed-2 arm), past the 40 mm/s at
#: which the simulated arm cannot stop within the probe's overtravel and loses steps.
SEARCH_SPEED_MM_S = 20.0
#: The ball waits this far outside a sphere (along the pole) between the touches of a pose.
POLE_CLEARANCE_MM = 6.0
#: Between poses the ball waits this far outside the sphere along the pole (mm): the joint
#: moves that turn the tool from one pose to the next start and end there.
SAFE_CLEARANCE_MM = 40.0
#: The joint moves between poses keep the ball this far from every artefact (mm), going over
#: them (up this far at both ends) where the direct move would not.
HOP_CLEARANCE_MM = 4.0
LIFT_MM = 80.0
#: Every joint of a pose's route stays this far inside its limits on the nominal model (deg).
ROUTE_MARGIN_DEG = 3.0
#: Poses of a re-reference (``--rezero``), and the joint zeros it re-identifies (J6's cannot be
#: seen with the ball on its axis).
REZERO_POSES = 6
REZERO_NAMES = tuple(f"J{j}.dtheta" for j in range(1, 6))

ProgressFn = Callable[[int, int, str], None]


class CalibrationPlanError(AracmmError):
    """A plan that cannot be measured (too few reachable poses, an unreachable route)."""


@dataclass(frozen=True)
class CalibrateSettings:
    """A calibration: the arm ``model`` (its nominal kinematics and qualified probe), the
    ``plan`` file, the probe ball's effective radius, the probe cycle."""

    model: ArmModel
    plan: CalibrationPlan
    tip_radius_mm: float
    cycle: ProbeCycle = field(
        default_factory=lambda: ProbeCycle(
            fast_speed=SEARCH_SPEED_MM_S, backoff=BACKOFF_MM, vernier=True
        )
    )
    #: find every sphere first (long searches, probe down): for an arm millimetres off
    find: bool = False


@dataclass(frozen=True)
class PlannedPose:
    """One pose to measure: ``kind`` (``id``, ``heldout``, or ``reference``: the
    re-referencing poses on the reference sphere, measured last and used for the
    identification too), the artefact, the tool rotation (base frame) and IK branch, and the
    five touches (sphere normals, unit)."""

    kind: str
    artefact: int
    rotation: F64
    branch: int
    normals: F64  # (5, 3)
    #: the joint move to this pose goes over the artefacts: up this far (mm) from where the
    #: ball is, across, and down onto the pose (0: straight there)
    lift_mm: float = 0.0


@dataclass(frozen=True)
class CalibrationPlanned:
    """What :func:`plan_calibration` chose: the poses in the order they are measured, the
    parameters the identification poses make observable, the selection's condition number
    and observability index (O1), and how many candidates there were."""

    poses: tuple[PlannedPose, ...]
    names: tuple[str, ...]
    condition: float
    o1: float
    candidates: int

    def count(self, kind: str) -> int:
        return sum(1 for p in self.poses if p.kind == kind)


def kinematics_of(model: ArmModel) -> K.Kinematics:
    return model.kinematics


def plan_calibration(s: CalibrateSettings) -> CalibrationPlanned:
    """Choose and check every pose (nothing moves). Raises :class:`CalibrationPlanError`."""
    plan, kin, r = s.plan, kinematics_of(s.model), s.tip_radius_mm
    parts = [
        candidate_poses(kin, a.center_mm, a.diameter_mm / 2.0, r, artefact=k)
        for k, a in enumerate(plan.artefacts)
    ]
    for k, p in enumerate(parts):
        if len(p) < 2:
            raise CalibrationPlanError(
                f"{plan.source}: sphere {plan.artefacts[k].name!r}: the arm reaches it from"
                f" {len(p)} poses only; move it where the arm can touch it from several"
                " orientations (closer, or higher)"
            )
    if plan.poses < 3 * len(plan.artefacts):
        raise CalibrationPlanError(
            f"{plan.source}: poses: {plan.poses} identification poses for"
            f" {len(plan.artefacts)} spheres; each sphere needs at least 3, ask for"
            f" {3 * len(plan.artefacts)} or more"
        )
    cands = Poses.concat(parts)
    cands = cands.take(np.nonzero(routes_reachable(s, cands))[0])
    need = plan.poses + plan.heldout
    if len(cands) < need:
        raise CalibrationPlanError(
            f"{plan.source}: {len(cands)} reachable poses for {plan.poses} + {plan.heldout}"
            " held out; ask for fewer, or place the artefacts where more orientations reach"
        )
    sel = select_poses(kin, cands, plan.poses)
    rest = np.setdiff1d(np.arange(len(cands)), sel.index)
    rng = np.random.default_rng(plan.seed)
    held: list[int] = []
    pools = [list(rng.permutation(rest[cands.artefact[rest] == k])) for k in range(len(parts))]
    while len(held) < plan.heldout:  # round robin over the artefacts: every one is validated
        for pool in pools:
            if pool and len(held) < plan.heldout:
                held.append(int(pool.pop()))
    poses = [planned_pose(cands, int(i), "id") for i in sel.index]
    poses += [planned_pose(cands, i, "heldout") for i in held]
    # measured sphere by sphere (in the order of the plan), each sphere's poses by branch
    poses.sort(key=lambda p: (p.artefact, p.branch, p.kind != "id"))
    # last, the poses a re-reference repeats (aracmm calibrate --rezero): what they measure
    # now is the reference for what they measure after a later homing
    ref = plan.reference
    on_ref = np.nonzero(cands.artefact == ref)[0]
    pick = select_poses(
        kin, cands.take(on_ref), REZERO_POSES, names=REZERO_NAMES, min_per_artefact=0
    )
    poses += [planned_pose(cands, int(on_ref[i]), "reference") for i in pick.index]
    for pp in poses:
        check_route(s, pp)
    poses = clear_hops(s, poses)
    return CalibrationPlanned(tuple(poses), sel.names, sel.condition, sel.o1, len(cands))


def _safe_joints(s: CalibrateSettings, p: PlannedPose, lift: float = 0.0) -> F64 | None:
    """The nominal joints at a pose's safe point (raised by ``lift`` mm), on its branch."""
    safe = _route(s, p)[0] + [0.0, 0.0, lift]
    kin = kinematics_of(s.model)
    res = K.ik(kin, tf_pose(safe, p.rotation), branch=p.branch)
    if not res.ok[0]:
        return None
    q = res.joints[0]
    margin = np.radians(ROUTE_MARGIN_DEG)
    return q if np.all((q >= kin.q_min + margin) & (q <= kin.q_max - margin)) else None


def tf_pose(point: F64, rotation: F64) -> F64:
    from aracmm import transforms as tf

    return tf.oriented_poses(np.asarray(point, dtype=float)[None], rotation)


def clear_hops(s: CalibrateSettings, poses: list[PlannedPose]) -> list[PlannedPose]:
    """Check the joint move into every pose (from the rest pose, then from the previous
    pose) against every artefact: where any part of the probe (the ball, the stylus, the
    body: ``[probe]``'s geometry) would pass within ``HOP_CLEARANCE_MM`` of one, go over them
    instead (straight up ``LIFT_MM``, the joint move, straight down: each checked); a pose that
    cannot be reached either way is left out."""
    from dataclasses import replace

    from aracmm.inspection.collision import ProbeBody, probe_sphere_clearance
    from aracmm.metrology import joint_path_probe_clearance

    kin = kinematics_of(s.model)
    body = ProbeBody.from_probe(s.model.probe)
    spheres = np.array([[*a.center_mm, a.diameter_mm / 2.0] for a in s.plan.artefacts])

    def hop_clear(q0: F64, q1: F64) -> bool:
        return joint_path_probe_clearance(kin, q0, q1, spheres, body) >= HOP_CLEARANCE_MM

    def rise_clear(q: F64) -> bool:  # straight up LIFT_MM from the joints q, turned as there
        t = K.fk(kin, q[None])[0]
        n = math.ceil(LIFT_MM / 2.0) + 1
        poses = np.broadcast_to(t, (n, 4, 4)).copy()
        poses[:, 2, 3] += np.linspace(0.0, LIFT_MM, n)
        return bool(probe_sphere_clearance(body, poses, spheres).min() >= HOP_CLEARANCE_MM)

    out: list[PlannedPose] = []
    q_prev: F64 = kin.q_rest
    prev: PlannedPose | None = None
    for p in poses:
        q = _safe_joints(s, p)
        if q is None:
            continue
        if hop_clear(q_prev, q):
            out.append(p)
            q_prev, prev = q, p
            continue
        up_from = q_prev if prev is None else _safe_joints(s, prev, LIFT_MM)
        up_to = _safe_joints(s, p, LIFT_MM)
        if (
            up_from is not None
            and up_to is not None
            and (prev is None or rise_clear(q_prev))
            and rise_clear(q)
            and hop_clear(up_from, up_to)
        ):
            out.append(replace(p, lift_mm=LIFT_MM))
            q_prev, prev = q, p
    return out


def routes_reachable(s: CalibrateSettings, c: Poses) -> NDArray[np.bool_]:
    """Per candidate: every point of its route (:func:`_route`) reachable on its branch with
    its orientation, inside the joint limits."""
    routes = [_route(s, planned_pose(c, i, "id")) for i in range(len(c))]
    pts = np.array([np.vstack([sf, po, st, en]) for sf, po, st, en in routes])  # (P, 12, 3)
    n = pts.shape[1]
    poses = np.broadcast_to(np.eye(4), (len(c), n, 4, 4)).copy()
    poses[:, :, :3, :3] = c.ball_poses[:, :1, :3, :3]
    poses[:, :, :3, 3] = pts
    kin = kinematics_of(s.model)
    res = K.ik(kin, poses.reshape(-1, 4, 4))
    sol = res.solutions.reshape(len(c), n, K.N_BRANCHES, 6)[np.arange(len(c)), :, c.branch]
    valid = res.valid.reshape(len(c), n, K.N_BRANCHES)[np.arange(len(c)), :, c.branch]
    margin = np.radians(ROUTE_MARGIN_DEG)  # the real arm is not the nominal one
    inside = np.all((sol >= kin.q_min + margin) & (sol <= kin.q_max - margin), axis=-1)
    return np.asarray((valid & inside).all(axis=1))


def planned_pose(c: Poses, i: int, kind: str) -> PlannedPose:
    return PlannedPose(
        kind, int(c.artefact[i]), c.ball_poses[i, 0, :3, :3].copy(), int(c.branch[i]),
        c.normals[i].copy(),
    )  # fmt: skip


def _route(
    s: CalibrateSettings, p: PlannedPose, shift: F64 | None = None, margin: float = 0.0
) -> tuple[F64, F64, F64, F64]:
    """``(safe, pole, starts (5, 3), ends (5, 3))``: the points well outside the sphere and
    just outside it on the pole, and each touch's search start and end (around the sphere's
    centre, moved by ``shift`` mm: where the arm found it); ``margin`` (mm) widens the waiting
    points and the searches, for a sphere that may be that far from where it is said to be."""
    a = s.plan.artefacts[p.artefact]
    c = np.asarray(a.center_mm, dtype=float) + (0.0 if shift is None else shift)
    rr = a.diameter_mm / 2.0 + s.tip_radius_mm
    pole = c + (rr + POLE_CLEARANCE_MM + margin) * p.normals[0]
    safe = c + (rr + SAFE_CLEARANCE_MM) * p.normals[0]
    starts = c + (rr + STANDOFF_MM + margin) * p.normals
    return safe, pole, starts, c + (rr - OVERTRAVEL_MM - margin) * p.normals


def check_route(s: CalibrateSettings, p: PlannedPose) -> None:
    safe, pole, starts, ends = _route(s, p)
    where = np.vstack([safe, pole, starts, ends])
    name = s.plan.artefacts[p.artefact].name
    check_reachable(
        s.model, where, f"a calibration pose on {name!r}", rotation=p.rotation,
        template="{what} cannot be measured: {why}",
    )  # fmt: skip


# ------------------------------------------------------------------------------ measuring


def measure_pose(
    machine: Machine,
    s: CalibrateSettings,
    p: PlannedPose,
    shift: F64 | None = None,
    margin: float = 0.0,
) -> tuple[F64, F64, F64, F64]:
    """The five touches of a pose: ``(5, 6)`` joints (rad) at each measuring trigger, the
    ``(5, 6)`` directions the joints were last driven in there (+1 / -1; 0 unknown: for their
    play), the ``(5, 3)`` ball centres there and the ``(5,)`` brackets of the contacts (mm,
    :meth:`aracmm.machine.ArmMachine.contact_bracket_mm`; NaN: a machine without them).
    A joint move takes the ball, turned to the
    pose, to its point well outside the sphere on the pole; it goes in to the pole's waiting
    point, and touches each point along its normal from there (straight chords, outside the
    sphere).
    A search that finds nothing, or a contact on the way, is most likely a sphere that is not
    where the plan says: said in one line, with what to do."""
    try:
        return _measure_pose(machine, s, p, shift, margin)
    except (ProbeMissed, ProbeUnexpected) as exc:
        name = s.plan.artefacts[p.artefact].name
        if shift is not None:
            hint = "even where the arm found it: its model is off by more than that in this pose"
        elif margin:
            hint = "even with the longer searches of --find: check the plan's centre"
        else:
            hint = "add --find"
        what = (
            f"the searches reach {OVERTRAVEL_MM + margin:g} mm past its nominal surface"
            if isinstance(exc, ProbeMissed)
            else "the probe touched something on the way to it"
        )
        raise AracmmError(
            f"{exc}: sphere {name!r} is not where the plan says ({what}); {hint}"
        ) from None


def _measure_pose(
    machine: Machine, s: CalibrateSettings, p: PlannedPose, shift: F64 | None, margin: float
) -> tuple[F64, F64, F64, F64]:
    safe, pole, starts, ends = _route(s, p, shift, margin)
    if p.lift_mm:
        up = np.array([0.0, 0.0, p.lift_mm])
        machine.move(machine.position() + up, TRAVEL_SPEED_MM_S)
        machine.set_orientation(p.rotation, p.branch)
        machine.travel(safe + up, TRAVEL_SPEED_MM_S)
        machine.move(safe, TRAVEL_SPEED_MM_S)
    else:
        machine.set_orientation(p.rotation, p.branch)
        machine.travel(safe, TRAVEL_SPEED_MM_S)
    machine.move(pole, TRAVEL_SPEED_MM_S)
    qs, dirs, balls, brackets = [], [], [], []
    bracket = getattr(machine, "contact_bracket_mm", None)
    for n, start, end in zip(p.normals, starts, ends, strict=True):
        machine.move(start, TRAVEL_SPEED_MM_S)
        try:
            balls.append(touch(machine, end, -n, s.cycle))
        except ProbeMissed:
            if shift is None:  # the plan's sphere: say so (measure_pose)
                raise
            # aimed by a coarse model that is not good enough here yet: back out along the
            # search, and search again from farther out and to farther in (the sphere exists)
            machine.recover()
            machine.move(start, TRAVEL_SPEED_MM_S)
            machine.move(start + FIND_MARGIN_MM * n, TRAVEL_SPEED_MM_S)
            balls.append(touch(machine, end - FIND_MARGIN_MM * n, -n, s.cycle))
            start = start + FIND_MARGIN_MM * n
        qs.append(machine.contact_joints())
        dirs.append(machine.contact_directions())
        brackets.append(math.nan if bracket is None else float(bracket()))
        leave(machine, start, TRAVEL_SPEED_MM_S)
        machine.move(pole, TRAVEL_SPEED_MM_S)
    machine.move(safe, TRAVEL_SPEED_MM_S)
    return np.array(qs), np.array(dirs), np.array(balls), np.array(brackets)


def _find(machine: Machine, s: CalibrateSettings, p: PlannedPose) -> tuple[F64, F64, F64]:
    """Where pose ``p``'s sphere is to the uncalibrated arm, minus where the plan says (mm),
    and the joints of its touches and their directions: the pose with waiting points and searches
    :data:`FIND_MARGIN_MM` longer, its five ball centres fitted (the sphere's radius known).
    For an arm whose model is millimetres off (a new hand-assembled arm), before its poses are
    measured around what was found."""
    a = s.plan.artefacts[p.artefact]
    c = np.asarray(a.center_mm, dtype=float)
    qs, dirs, balls, _ = measure_pose(machine, s, p, margin=FIND_MARGIN_MM)
    r = np.full(1, a.diameter_mm / 2.0)
    found = _fit_centres(balls, np.zeros(len(balls), dtype=np.int64), r, s.tip_radius_mm, 1)[0]
    return np.asarray(found - c, dtype=float), qs, dirs


class _Aim:
    """Where to look for each sphere with ``find``: the offset the find pose measured, and
    from a coarse model of the arm, refitted on every touch so far as the measurement goes
    on, how much that offset changes from the find pose to the next one on the same sphere (a
    hand-assembled arm's nominal model is millimetres off, differently in every pose)."""

    REFIT_EVERY = 6

    def __init__(self, s: CalibrateSettings) -> None:
        self.s = s
        self.kin = kinematics_of(s.model)
        self.found: dict[int, tuple[F64, F64]] = {}  # artefact: (offset, find joints)
        self.q: list[F64] = []
        self.dirs: list[F64] = []
        self.art: list[int] = []
        self.params: CM.CalibrationParams | None = None
        self.since = 0

    def add(self, artefact: int, q: F64, dirs: F64) -> None:
        self.q.append(q)
        self.dirs.append(dirs)
        self.art.append(artefact)
        self.since += 1
        if self.since >= self.REFIT_EVERY:
            self.refit()

    def refit(self) -> None:
        self.since = 0
        plan = self.s.plan
        used = sorted(set(self.art))
        index = {a: i for i, a in enumerate(used)}
        t = ident.Touches(
            np.repeat([index[a] for a in self.art], TOUCHES_PER_POSE),
            np.concatenate(self.q),
            np.concatenate(self.dirs),
        )
        bars = tuple(
            (index[b.a], index[b.b], b.length_mm)
            for b in plan.bars
            if b.a in index and b.b in index
        )
        art = ident.Artefacts(plan.radii[used], None, bars)
        try:  # a rough aim only: no refusals on scatter
            res = ident.identify(
                self.kin, t, art, probe_radius_mm=self.s.tip_radius_mm, noise_mm=TOUCH_NOISE_MM,
                prior_mm=PRIOR_MM, max_noise_factor=1e6, max_outlier_fraction=1.0,
            )  # fmt: skip
        except ident.CalibrationError:
            return
        self.params = res.params

    def _error(self, q: F64) -> F64:
        """Mean (calibrated - nominal) ball position over joints ``q`` ``(N, 6)``."""
        assert self.params is not None
        d = CM.ball(self.kin, self.params, q) - K.fk(self.kin, q)[:, :3, 3]
        return np.asarray(d.mean(axis=0), dtype=float)

    def shift(self, p: PlannedPose) -> F64:
        offset, q_found = self.found[p.artefact]
        if self.params is None:
            return offset
        pole = _route(self.s, p, offset)[1]
        res = K.ik(self.kin, tf_pose(pole, p.rotation), branch=p.branch)
        if not res.ok[0]:
            return offset
        return offset - (self._error(res.joints[:1]) - self._error(q_found))


@dataclass(frozen=True)
class Measured:
    """What :func:`measure_touches` measured: per pose and touch the joints ``q``
    ``(P, 5, 6)`` (rad), the directions the joints were last driven in ``dirs`` ``(P, 5, 6)``
    (+1 / -1; 0 unknown), ``bracket_mm`` ``(P, 5)`` how far apart along the approach the two
    step states bracketing each contact were (mm; NaN: not known, e.g. from an older journal),
    and the arm time (s)."""

    q: F64
    dirs: F64
    bracket_mm: F64
    arm_time_s: float


def measure_touches(
    machine: Machine,
    s: CalibrateSettings,
    planned: CalibrationPlanned,
    journal: CalibrationJournal | None = None,
    progress: ProgressFn | None = None,
) -> Measured:
    """Every planned pose not in the journal. The arm time is the journal's (its last pose's,
    to the millisecond it keeps) plus what the poses measured now took until the last of
    them: a run resumed from a complete journal reports exactly the first run's."""
    t0 = machine.elapsed_s()
    out = np.zeros((len(planned.poses), TOUCHES_PER_POSE, 6))
    dirs = np.zeros_like(out)
    brackets = np.full(out.shape[:2], np.nan)
    records = journal.records if journal is not None else {}
    spent = max((float(r["elapsed_s"]) for r in records.values()), default=0.0)
    last: float | None = None  # the arm time after the last pose measured now
    aim = _Aim(s) if s.find else None
    for i, p in enumerate(planned.poses):
        if i in records:
            out[i] = records[i]["q"]
            dirs[i] = records[i]["dirs"]
            brackets[i] = records[i]["bracket_mm"]
            if aim is not None:
                aim.add(p.artefact, out[i], dirs[i])
            continue
        shift = None
        if aim is not None:
            if p.artefact not in aim.found:
                offset, q_found, d_found = _find(machine, s, p)
                aim.found[p.artefact] = (offset, q_found)
                aim.add(p.artefact, q_found, d_found)
                aim.refit()
            shift = aim.shift(p)
        out[i], dirs[i], _, brackets[i] = measure_pose(machine, s, p, shift)
        if aim is not None:
            aim.add(p.artefact, out[i], dirs[i])
        last = round(spent + machine.elapsed_s() - t0, 3)
        if journal is not None:
            journal.add(i, out[i], last, dirs[i], brackets[i])
        if progress is not None:
            progress(i + 1, len(planned.poses), s.plan.artefacts[p.artefact].name)
    return Measured(out, dirs, brackets, spent if last is None else last)


def run_calibration(
    machine: Machine,
    s: CalibrateSettings,
    planned: CalibrationPlanned | None = None,
    journal: CalibrationJournal | None = None,
    progress: ProgressFn | None = None,
) -> CalibrationRun:
    """Plan (unless given), measure (journaled), identify and validate."""
    planned = planned if planned is not None else plan_calibration(s)
    m = measure_touches(machine, s, planned, journal, progress)
    return identify_calibration(s, planned, m.q, m.arm_time_s, m.dirs, m.bracket_mm)


def estimate_arm_time_s(s: CalibrateSettings, planned: CalibrationPlanned) -> float:
    """Arm time of the measurement (s), from the motion planner's time law (nothing moves):
    the travel and the touches as planned, each search taken to the nominal surface."""
    from aracmm.machine import EstimatingMachine
    from aracmm.motion import MoveRefusedError

    kin = kinematics_of(s.model)
    m = EstimatingMachine(s.model, np.array([0.0, 0.0, -1.0]), kin.q_rest, 0.0, s.tip_radius_mm)

    def go(target: F64) -> None:  # the arm falls back to joint moves where a line cannot be
        try:
            m.move(target, TRAVEL_SPEED_MM_S)
        except MoveRefusedError:
            m.travel(target, TRAVEL_SPEED_MM_S)

    c = s.cycle
    # per touch: the search over the standoff at the fast speed, the back-off and the
    # measuring touch, and about 0.4 s of starts and stops
    per_touch = STANDOFF_MM / c.fast_speed + 2 * c.backoff / c.touch_speed + 0.4
    total = 0.0
    for p in planned.poses:
        safe, pole, starts, _ = _route(s, p)
        m.set_orientation(p.rotation, p.branch)
        m.travel(safe, TRAVEL_SPEED_MM_S)
        go(pole)
        for start in starts:
            go(start)
            total += per_touch
            go(pole)
        go(safe)
    return total + m.elapsed_s()


__all__ = [
    "CalibrateSettings",
    "CalibrationCheck",
    "CalibrationJournal",
    "CalibrationPlanError",
    "CalibrationPlanned",
    "CalibrationRun",
    "HeldOut",
    "Measured",
    "check_calibration",
    "estimate_arm_time_s",
    "identify_calibration",
    "measure_touches",
    "plan_calibration",
    "plan_digest",
    "run_calibration",
]
