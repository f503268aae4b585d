"""The machine contract: what every measuring procedure may ask of an arm, and the arms.

:class:`Machine` is the contract (straight lines and joint hops of the ball centre, probe
searches, the joints, the clock, recovery); the procedures (:mod:`aracmm.procedures`) use
nothing else, so the same procedure runs on the arm behind the link (:class:`ArmMachine`,
opened with :func:`open_arm`, the one way to open a port: it lives in :mod:`aracmm.ports` and is
re-exported here) and on the dry run's estimate
(:class:`EstimatingMachine`). A probe that goes wrong raises one of the machine's own
exceptions (:class:`MachineProbeError`); :class:`ArmMachine` translates the link's alarms into
them, so no procedure imports :mod:`aracmm.link`.

Also here: :func:`check_reachable` (every place a procedure will send the ball, checked before
any motion), :func:`contact_center` (where a latched probe says the ball was, with its model's
calibration) and
:data:`TRAVEL_SPEED_MM_S`. Lengths in mm, speeds in mm/s, angles in radians.
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Iterator, Sequence
from dataclasses import replace
from typing import Any, Protocol, runtime_checkable

import numpy as np
from numpy.typing import ArrayLike, NDArray

from aracmm import kinematics as K
from aracmm import motion, trigger
from aracmm import transforms as tf
from aracmm.errors import AracmmError, UnreachableError
from aracmm.motion import vernier
from aracmm.motion.states import drive_directions, previous_step_state
from aracmm.ports import open_arm as open_arm

F64 = NDArray[np.float64]

#: The ball centre's speed (mm/s) for every move that measures nothing: between scan points,
#: around and over an artefact, to a start and back from a touch.
TRAVEL_SPEED_MM_S = 60.0
#: The probe pointing straight down (base frame): the approach of the scans and sphere tests.
DOWN = (0.0, 0.0, -1.0)
#: Probe moves up to this long (mm) that cannot be planned straight are made as joint moves.
SHORT_MOVE_MM = 10.0
#: ... and other moves up to this long (retreats from a touch, approaches to a start): over
#: 30 mm the joint path stays within 0.75 mm of the straight one with the probe pointing down
#: (the worst of 300 random moves in the working volume; tests/test_asme_point.py).
SHORT_TRAVEL_MM = 30.0


# ------------------------------------------------------------------------------- errors


class MachineProbeError(AracmmError):
    """A probe move that did not end in a fresh contact; ``str(err)`` says what happened (for
    :class:`ArmMachine`: the link's message, word for word)."""


class ProbeMissed(MachineProbeError):
    """No contact within the search: the ball reached the search's end."""


class ProbeAlreadyTriggered(MachineProbeError):
    """The probe was triggered before the search started."""


class ProbeUnexpected(MachineProbeError):
    """The probe was triggered during a move that was not a search."""


class RouteUnreachableError(UnreachableError):
    """Places a procedure would send the ball that the arm cannot reach; the message says
    which and why (it does not start with ``unreachable:`` unless the caller's wording does)."""

    def __str__(self) -> str:
        return str(self.args[0]) if self.args else "unreachable"


# ----------------------------------------------------------------------------- contract


@runtime_checkable
class Machine(Protocol):
    """What a procedure needs from an arm. Positions are ball centres in the base frame (mm),
    speeds in mm/s; the probe points along the machine's approach (or the rotation last set)."""

    def position(self) -> F64:
        """The ball centre now, ``(3,)`` mm."""
        ...

    def joints(self) -> F64:
        """The joint angles now, ``(6,)`` rad (after a probe: where it latched)."""
        ...

    def move(self, target: F64, speed: float) -> None:
        """Straight line, probe not armed (a trigger raises :class:`ProbeUnexpected`)."""

    def travel(self, target: F64, speed: float) -> None:
        """Joint-interpolated move to ``target`` (not straight); ``speed`` caps the mean."""

    def probe(self, target: F64, speed: float) -> F64:
        """Straight line, probe armed: the ball centre at the trigger; raises
        :class:`ProbeMissed` (reached ``target``) or :class:`ProbeAlreadyTriggered`."""
        ...

    def set_orientation(self, rotation: ArrayLike, branch: int | None = None) -> None:
        """Hold the tool at ``rotation`` (3 x 3, base frame) from the next joint move on."""

    def contact_joints(self) -> F64:
        """The joints (rad) the last :meth:`probe`'s ball centre was computed from."""

    def contact_directions(self) -> F64:
        """The direction (+1 / -1; 0 unknown) each joint was last driven in at that contact."""

    def recover(self) -> None:
        """Clear an alarm (after a probe error) so that motion can go on."""

    def stop(self) -> None:
        """Stop all motion at once (the out-of-band STOP)."""

    def elapsed_s(self) -> float:
        """The machine's clock (s; simulated time on the simulator)."""
        ...

    def stats(self) -> dict[str, Any]:
        """What the machine counted, for reports: ``moves`` (dict), ``link`` (dict, empty
        without a link) and ``firmware`` (str or None)."""
        ...


# ------------------------------------------------------------------------------- checks


def calibration_params(model: Any) -> Any:
    """The model's calibration as :class:`aracmm.calibration.CalibrationParams` (None for an
    uncalibrated model): corrections relative to ``model.kinematics``."""
    cal = getattr(model, "calibration", None)
    if cal is None:
        return None
    from aracmm.calibration.model import CalibrationParams

    return CalibrationParams.from_dict(cal.params_dict())


def measured_balls(model: Any, q: ArrayLike, dirs: ArrayLike | None = None) -> F64:
    """``(N, 3)`` ball centres (mm) at joints ``(N, 6)`` (rad) with the measurement model:
    ``model`` with the qualified tool, as loaded (not :func:`planning_model`'s), and its
    calibration when it has one; ``dirs`` (``(N, 6)`` or ``(6,)``: the direction each joint
    was last driven in, +1 / -1 / 0 unknown) takes the joints' identified play out."""
    kin = model.kinematics
    qa = np.atleast_2d(np.asarray(q, dtype=float))
    params = calibration_params(model)
    if params is None:
        return K.fk(kin, qa)[:, :3, 3].copy()
    from aracmm.calibration.model import ball

    return ball(kin, params, qa, dirs)


def contact_joints(
    model: Any, steps: Sequence[int] | ArrayLike, before: ArrayLike | None = None
) -> F64:
    """The joints ``(6,)`` (rad) of a contact: those of the latched step counts, or half way
    between them and the state ``before`` them (:func:`previous_step_state`)."""
    latched = np.asarray(steps, dtype=np.int64).reshape(1, 6)
    states = latched if before is None else np.vstack([np.asarray(before).reshape(1, 6), latched])
    return K.steps_to_angles(model.kinematics, states).mean(axis=0)


def contact_center(
    model: Any, steps: Sequence[int] | ArrayLike, before: ArrayLike | None = None
) -> F64:
    """The ball centre ``(3,)`` mm a contact means (:func:`contact_joints`,
    :func:`measured_balls`)."""
    return measured_balls(model, contact_joints(model, steps, before)[None])[0]


def check_reachable(
    model: Any,
    points: ArrayLike,
    what: str,
    *,
    rotation: ArrayLike | None = None,
    approach: ArrayLike = DOWN,
    labels: Sequence[str] | None = None,
    template: str = "{what} cannot be probed: {why}",
) -> None:
    """Every ball position of ``points`` ``(n, 3)`` (mm) reachable inside the joint limits with
    the probe along ``approach`` (or the tool held at ``rotation``, 3 x 3), or
    :class:`RouteUnreachableError` explaining the first that is not.

    The message is ``template`` with ``what`` and ``why`` (``why``: "X .. Y .. Z ..: reason").
    ``labels`` (one per point) group the points (e.g. the waypoints of one touch): then ``why``
    starts with the first failing group's label, and the message ends with how many more
    groups fail."""
    kin = model.kinematics
    where = np.atleast_2d(np.asarray(points, dtype=float))
    poses = (
        tf.approach_poses(where, approach)
        if rotation is None
        else tf.oriented_poses(where, rotation)
    )
    ik = K.ik(kin, poses)
    if ik.ok.all():
        return
    i = int(np.argmin(ik.ok))
    why = K.explain_failure(kin, ik, i, list(map(float, where[i])))
    more = ""
    if labels is not None:
        bad = list(dict.fromkeys(lab for lab, ok in zip(labels, ik.ok, strict=True) if not ok))
        why = f"{labels[i]}: {why}"
        more = f" (and {len(bad) - 1} more)" if len(bad) > 1 else ""
    raise RouteUnreachableError(template.format(what=what, why=why) + more)


# ------------------------------------------------------------------------------ the arm


def homing_directions(model: Any) -> F64:
    """``(6,)`` the direction each joint was last driven in after homing: away from its
    switch (homing ends with the back-off, docs/protocol.md section 10)."""
    return np.array([-1.0 if j.home == "max" else 1.0 for j in model.joints])


def ensure_ready(arm: Any) -> bool:
    """Motors on and homed (homing only when the board is not referenced yet); True when it
    homed."""
    from aracmm.link.protocol import StatusFlags

    st = arm.status()
    if not st.flags & StatusFlags.ENABLED:
        arm.enable()
        st = arm.status()
    if not st.homed:
        arm.home()
        return True
    return False


def leave_clear(arm: Any, *, stop: bool = False) -> None:
    """Best effort after a failure or an interrupt: stop the arm (``stop``) and clear a halted
    board, so that the next command finds it ready (a lost link: nothing to do)."""
    from aracmm.link.protocol import State

    with contextlib.suppress(Exception):
        if stop:
            arm.stop()
        if arm.status().state is State.HALTED:
            arm.clear()


@contextlib.contextmanager
def machine_session(port: str, model: Any, approach: ArrayLike = DOWN) -> Iterator[ArmMachine]:
    """:func:`open_arm`, :func:`ensure_ready`, and an :class:`ArmMachine` with the probe along
    ``approach``; the port is closed at the end. An error or an interrupt (Ctrl-C, SIGTERM)
    inside stops the arm and leaves the board cleared (:func:`leave_clear`), not halted."""
    from aracmm.signals import deferred_interrupts

    with open_arm(port, model) as arm:
        try:
            homed = ensure_ready(arm)
            machine = ArmMachine(arm, approach)
            if homed:
                machine.dirs = homing_directions(arm.model)
            yield machine
        except KeyboardInterrupt:
            with deferred_interrupts():
                leave_clear(arm, stop=True)
            raise
        except BaseException:
            leave_clear(arm)
            raise


def planning_model(model: Any) -> Any:
    """The model the moves are planned with: the probe as built, without the qualified tool
    position (``config.Probe.qualified_tool_mm``). Measurements (:func:`contact_center`) keep
    the qualified one.

    Why: qualification moves the ball by a fraction of a millimetre, often off the J6 axis. A
    straight line of an off-axis ball with a fixed orientation that passes the wrist singularity
    (J5 = 0, in the middle of the probe-down scanning volume) needs J4 and J6 to turn half a
    revolution within a fraction of a millimetre, which the planner rightly refuses; planned for
    the on-axis ball, the same line crosses the singularity with J4 and J6 still. The real ball
    then runs that fraction of a millimetre beside the planned line, which no touch notices:
    where it touches is computed from the latched steps with the qualified tool. (So
    :meth:`ArmMachine.position` and the targets it plans for are in the as-built frame, that
    fraction of a millimetre from the contacts' frame: harmless for back-offs of 0.5 mm and
    retracts, which is all the callers derive from contacts.)"""
    probe = model.probe
    if getattr(probe, "qualified_tool_mm", None) is None:
        return model
    return replace(model, probe=replace(probe, qualified_tool_mm=None))


def _link_probe_errors() -> dict[type, type[MachineProbeError]]:
    from aracmm.link import errors as E

    return {
        E.ProbeNoContactError: ProbeMissed,
        E.ProbeAlreadyTriggeredError: ProbeAlreadyTriggered,
        E.ProbeUnexpectedError: ProbeUnexpected,
    }


@contextlib.contextmanager
def _translated() -> Iterator[None]:
    """The link's probe alarms as the machine's exceptions (same message)."""
    from aracmm.link.errors import ProbeError

    try:
        yield
    except ProbeError as exc:
        cls = _link_probe_errors().get(type(exc), MachineProbeError)
        raise cls(str(exc)) from exc


class ArmMachine:
    """A :class:`Machine` on a connected :class:`aracmm.link.arm.Arm`: ball-centre straight
    lines with the probe along ``approach`` (unit, base frame), planned by :mod:`aracmm.motion`
    with :func:`planning_model` (to targets moved by the calibration, if any); a contact is
    half way between the latched step state and the one before it (:func:`contact_joints`)."""

    def __init__(self, arm: Any, approach: ArrayLike = DOWN) -> None:
        self.arm = arm
        self.model = planning_model(arm.model)
        self.kin: K.Kinematics = self.model.kinematics
        #: a calibrated arm: moves are still planned on the nominal model, but to targets
        #: moved by the calibration's correction there, so that the real ball goes where it
        #: is asked to (:meth:`_nominal_target`); positions are the calibrated ones
        self.calibrated = calibration_params(arm.model) is not None
        self.approach = np.asarray(approach, dtype=float) / np.linalg.norm(approach)
        #: a full tool rotation (base frame) and IK branch for joint moves, instead of the
        #: approach frame (:meth:`set_orientation`)
        self.rotation: F64 | None = None
        self.branch: int | None = None
        self.lines = 0
        self.segments = 0
        self.joint_fallbacks = 0
        self.split_searches = 0
        self.split_moves = 0
        #: vernier touches that kept the ordinary contact (no increment there, or none reached)
        self.vernier_kept = 0
        self._contact_q: F64 | None = None
        #: the direction each joint was last driven in (+1 / -1; 0 unknown), for the play of
        #: a calibrated arm (:func:`drive_directions`); at the last contact, ``_contact_dirs``
        self.dirs = np.zeros(6)
        self._contact_dirs = np.zeros(6)
        #: the last contact: latched steps, the untriggered state before them, the way (unit)
        self._touch: tuple[Any, Any, F64] | None = None
        #: the trigger lag (s) and its reference speed (mm/s), which move each search's contact
        #: back (:mod:`aracmm.trigger`); the tip speed at the last contact, and that shift (mm)
        self._lag = (arm.model.probe.trigger_lag_s, arm.model.probe.lag_reference_speed_mm_s)
        self.contact_speed_mm_s, self._lag_shift = math.nan, np.zeros(3)

    def joints(self) -> F64:
        """The joints (rad) the arm's step counters say (after a probe: the latched stop)."""
        return K.steps_to_angles(self.kin, np.asarray(self.arm.position())[None])[0]

    def set_orientation(self, rotation: ArrayLike, branch: int | None = None) -> None:
        """Hold the tool at ``rotation`` (3 x 3, base frame) from the next joint move
        (:meth:`travel`) on; straight lines keep whatever orientation the arm has. ``branch``:
        the IK branch of that next joint move (later ones take the valid branch nearest the
        joints the arm has: lines may cross the wrist singularity, which changes the branch's
        name but not the arm's configuration)."""
        self.rotation = np.asarray(rotation, dtype=float).reshape(3, 3)
        self.approach = self.rotation[:, 2].copy()
        self.branch = branch

    def _target_pose(self, target: F64) -> F64:
        if self.rotation is None:
            pose = tf.approach_poses(np.asarray(target, dtype=float)[None], self.approach)
        else:
            pose = np.eye(4)[None].copy()
            pose[0, :3, :3] = self.rotation
        pose[0, :3, 3] = self._nominal_target(np.asarray(target, dtype=float), pose[0, :3, :3])
        return pose

    def _correction(self, q: F64, dirs: F64 | None = None) -> F64:
        """``(N, 3)`` where the calibrated arm puts the ball minus where the planning model
        does, at joints ``(N, 6)`` (zero for an uncalibrated arm), the joints driven in
        ``dirs`` (None: the middle of their play, which is what a plan can know)."""
        qa = np.atleast_2d(q)
        if not self.calibrated:
            return np.zeros((qa.shape[0], 3))
        return measured_balls(self.arm.model, qa, dirs) - K.fk(self.kin, qa)[:, :3, 3]

    def _nominal_target(self, target: F64, rotation: F64) -> F64:
        """The planning model's target that puts the calibrated ball at ``target`` with the
        tool at ``rotation``: ``target`` minus the correction at the joints there (one fixed
        point step: the correction changes by about 1e-3 of a move's length, so what is left
        is a fraction of a micrometre)."""
        if not self.calibrated:
            return target
        pose = tf.oriented_poses(target[None], rotation)
        res = K.ik(self.kin, pose, near=self.joints())
        q = res.joints[0] if res.ok[0] else self.joints()
        return target - self._correction(q[None])[0]

    def _plan(self, target: ArrayLike, speed: float, probe: bool) -> motion.SegmentPlan:
        # a pure translation: the line keeps the tool orientation the arm has now (the approach
        # frame, up to the step resolution). Turning towards the exact approach frame instead
        # would ask for a tiny turn about the probe axis, which near the wrist singularity (in
        # the middle of the scanning volume) makes J4/J6 swing; the joint hops between points
        # (:meth:`travel`) put the exact approach frame back.
        q = self.joints()
        pose = K.fk(self.kin, q[None])[0]
        pose[:3, 3] = self._nominal_target(np.asarray(target, dtype=float), pose[:3, :3])
        plan = motion.plan_line(self.model, q, pose, speed_mm_s=speed, probe=probe)
        self.lines += 1
        self.segments += plan.n_segments
        return plan

    def position(self) -> F64:
        """The ball centre (mm) in the as-built frame (:func:`planning_model`), calibrated."""
        q = self.joints()[None]
        return K.fk(self.kin, q)[0, :3, 3] + self._correction(q, self.dirs)[0]

    def _plan_short(self, target: F64, speed: float, probe: bool) -> motion.SegmentPlan:
        """The straight line, or, for a short move the planner cannot make straight (one that
        starts right on the wrist singularity, where J5 = 0 lies on the step grid), the joint
        move to the same pose: over a few millimetres its path stays within micrometres of the
        straight one."""
        try:
            return self._plan(target, speed, probe)
        except motion.MoveRefusedError as exc:
            dist = float(np.linalg.norm(np.asarray(target) - self.position()))
            limit = SHORT_MOVE_MM if probe else SHORT_TRAVEL_MM
            if exc.kind not in ("singularity", "branch") or dist > limit:
                raise
            self.joint_fallbacks += 1
            return self._joint_plan(target, speed, probe)

    def _joint_plan(self, target: F64, speed: float, probe: bool) -> motion.SegmentPlan:
        q = self.joints()
        pose = self._target_pose(target)
        res = K.ik(self.kin, pose, near=q, branch=self.branch)
        self.branch = None
        if not res.ok[0]:
            raise UnreachableError(K.explain_failure(self.kin, res, 0, list(map(float, target))))
        q1 = res.joints[0]
        plan = motion.plan_joint_move(self.model, q, q1, probe=probe)
        if probe:
            # a touch: the tip's *peak* speed must stay within ``speed`` (the arm has to stop
            # within the probe's overtravel). Every joint follows one time law s(t), so the tip
            # moves at |J(q(s)) dq| ds/dt, and a trapezoid's peak ds/dt is at most 2 / T.
            s = np.linspace(0.0, 1.0, 24)[:, None]
            jac = K.jacobian(self.kin, q + s * (q1 - q))[:, :3, :]
            reach = float(np.linalg.norm(jac @ (q1 - q), axis=1).max())
            need = 2.0 * reach / speed
        else:  # a hop: ``speed`` caps the mean speed
            need = float(np.linalg.norm(np.asarray(target) - self.position())) / speed
        frac = 1.0
        for _ in range(6):  # slower until long enough (a speed limit scales T by 1 / frac)
            if not plan.n_segments or plan.total_duration_s >= 0.999 * need:
                break
            frac = max(0.001, frac * plan.total_duration_s / need)
            plan = motion.plan_joint_move(self.model, q, q1, speed_fraction=frac, probe=probe)
        self.lines += 1
        self.segments += plan.n_segments
        return plan

    def move(self, target: F64, speed: float) -> None:
        """A straight line to ``target`` (or, when short, the joint move :meth:`_plan_short`
        allows), the probe not armed. A line the planner refuses at the wrist singularity (a
        target right on it can need the flip branch there) is made in two halves, each again
        straight or, once short, a joint move."""
        try:
            plan = self._plan_short(target, speed, probe=False)
        except motion.MoveRefusedError as exc:
            here = self.position()
            far = float(np.linalg.norm(np.asarray(target) - here)) > SHORT_TRAVEL_MM
            if exc.kind not in ("singularity", "branch") or not far:
                raise
            self.split_moves += 1
            self.move(0.5 * (here + np.asarray(target, dtype=float)), speed)
            self.move(target, speed)
            return
        self._run(plan)

    def _run(self, plan: motion.SegmentPlan) -> None:
        if not plan.n_segments:
            return
        try:
            with _translated():
                self.arm.run(plan)
        except BaseException:
            self._stopped_in(plan)
            raise
        self.dirs = drive_directions(plan, self.dirs)

    def _stopped_in(self, plan: motion.SegmentPlan) -> None:
        """After a plan stopped early: the directions up to where the board is (unknown for
        the plan's joints when that cannot be told)."""
        try:
            here = self.arm.position()
        except Exception:  # the link is gone: whatever the plan moved is in doubt
            moved = np.any(np.asarray(plan.steps) != 0, axis=0)
            self.dirs = np.where(moved, 0.0, self.dirs)
        else:
            self.dirs = drive_directions(plan, self.dirs, here)

    def probe(self, target: F64, speed: float) -> F64:
        """Search towards ``target``; the ball centre at the trigger. A search line the
        planner refuses at the wrist singularity (J5 = 0 lies on the step grid, and a line
        ending right on it can need the flip branch there) is searched in two halves, each
        again straight or, once at most SHORT_MOVE_MM long, as a joint move; between the
        halves the arm stops, so a touch just after the split comes at a lower speed."""
        try:
            plan = self._plan_short(target, speed, probe=True)
        except motion.MoveRefusedError as exc:
            here = self.position()
            if (
                exc.kind not in ("singularity", "branch")
                or float(np.linalg.norm(np.asarray(target) - here)) <= SHORT_MOVE_MM
            ):
                raise
            self.split_searches += 1
            try:
                return self.probe(0.5 * (here + np.asarray(target, dtype=float)), speed)
            except ProbeMissed:
                self.arm.clear()
                return self.probe(target, speed)
        try:
            with _translated():
                contact = self.arm.probe(plan)
        except ProbeMissed:  # the whole search ran
            self.dirs = drive_directions(plan, self.dirs)
            raise
        except BaseException:
            self._stopped_in(plan)
            raise
        before = previous_step_state(plan, contact.steps)
        start = K.fk(self.kin, K.steps_to_angles(self.kin, plan.start_steps[None]))[0, :3, 3]
        ball = self._commit(plan, contact.steps, before, np.asarray(target) - start)
        v = trigger.contact_speed_mm_s(self.kin, plan, contact.steps)
        self.contact_speed_mm_s = speed if math.isnan(v) else v
        lag = trigger.lag_correction_mm(self._lag[0], self.contact_speed_mm_s, self._lag[1])
        self._lag_shift = lag * self._touch[2]  # type: ignore[index]
        return ball - self._lag_shift

    def contact_bracket(self) -> tuple[F64, F64, F64]:
        """The ball centres (mm, the measurement model, no lag correction) at the untriggered
        state before the last latch and at the latch (the trigger lies between), the way."""
        if self._touch is None or self._touch[1] is None:
            raise MachineProbeError("no contact with a state before it")
        latched, before, way = self._touch
        q = K.steps_to_angles(self.kin, np.stack([np.asarray(before), np.asarray(latched)]))
        balls = measured_balls(self.arm.model, q, self._contact_dirs)
        return balls[0], balls[1], way

    def _commit(self, plan: motion.SegmentPlan, latched: Any, before: Any, way: F64) -> F64:
        """Take the contact latched at ``latched`` on ``plan`` as half way between it and the
        untriggered state ``before`` (None: the latched state itself); ``way``: the direction
        of travel. The ball centre."""
        self._contact_q = contact_joints(self.arm.model, latched, before)
        self._contact_dirs = drive_directions(plan, self.dirs, latched)
        # the board stops within the contact's segment: later steps go the same way
        moved = np.asarray(self.arm.position()) - np.asarray(latched)
        self.dirs = np.where(moved != 0, np.sign(moved), self._contact_dirs)
        norm = float(np.linalg.norm(way))
        self._touch = (np.asarray(latched), before, way / norm if norm else way)
        return measured_balls(self.arm.model, self._contact_q[None], self._contact_dirs)[0]

    def refine_contact(self, advance_mm: float = vernier.ADVANCE_MM) -> F64:
        """The last contact again, located to ``advance_mm`` instead of a joint step (the
        vernier touch, :mod:`aracmm.motion.vernier`, docs/motion.md): from the untriggered
        state before it, increments of a fraction of a step along the approach until the probe
        triggers; the contact half way between the latch and the last untriggered state. Where
        that cannot be done, the contact as it was. The ball centre."""
        if self._touch is None or self._touch[1] is None or self._contact_q is None:
            raise MachineProbeError("no contact to refine")
        latched, before, way = self._touch
        kept = measured_balls(self.arm.model, self._contact_q[None], self._contact_dirs)[0]
        kept = kept - self._lag_shift  # the search's contact, as probe() gave it
        # back, then forward again to the untriggered state, so that every joint is driven the
        # way it was at the contact (its play taken up as it was there);
        # a joint the increments turn round has its play turned over in the first of them,
        # which the model follows (drive_directions)
        tick = latched - before
        self._goto_steps(before - 2 * tick)
        self._goto_steps(before)
        here = np.asarray(before, dtype=np.int64)
        for _ in range(vernier.ROUNDS):
            q0 = K.steps_to_angles(self.kin, here[None])
            jac = K.jacobian(self.kin, q0)[0, :3, :]
            inc = vernier.choose_increment(jac, self.kin.steps_per_rad, way, target_mm=advance_mm)
            if inc is None or np.abs(here - before).max() > vernier.REACH_STEPS:
                break
            x = K.fk(self.kin, K.steps_to_angles(self.kin, np.stack([here, latched])))[:, :3, 3]
            need = max(float(way @ (x[1] - x[0])), 0.0)
            count = min(max(math.ceil(1.2 * need / inc.advance_mm) + 2, 3), vernier.CHUNK)
            plan = vernier.increment_plan(here, inc, count)
            try:
                with _translated():
                    contact = self.arm.probe(plan)
            except ProbeMissed:  # not yet: on from where the increments ended
                self.dirs = drive_directions(plan, self.dirs)
                self.arm.clear()
                here = np.asarray(self.arm.position(), dtype=np.int64)
                continue
            except ProbeAlreadyTriggered:  # in contact where it was not: keep the contact
                self.arm.clear()
                break
            except BaseException:
                self._stopped_in(plan)
                raise
            lower = vernier.lower_state(self.kin, plan, inc, contact.steps, way)
            ball = self._commit(plan, contact.steps, lower, way)
            self._retreat(tick, before)
            return ball
        self._retreat(tick, before)
        self.vernier_kept += 1
        return kept

    def _retreat(self, tick: Any, before: Any) -> None:
        """Off the surface after a vernier, slowly (the increments stop just past the contact,
        where a fast move away could touch it again at speed): four states of the search back
        along it, which takes the ball straight away from the surface, then the increments'
        joints back to where they began."""
        self._goto_steps(np.asarray(self.arm.position(), dtype=np.int64) - 4 * tick)
        self._goto_steps(before - 4 * tick)

    def _goto_steps(self, target: Any, tries: int = 3) -> None:
        """To the step state ``target``, slowly, not armed (a retreat from a contact: a step
        sideways that touches again is cleared and the move goes on, as in a back-off)."""
        for k in range(tries):
            plan = vernier.step_plan(self.arm.position(), target)
            if not plan.n_segments:
                return
            try:
                self._run(plan)
                return
            except ProbeUnexpected:
                if k == tries - 1:
                    raise
                self.arm.clear()

    def contact_joints(self) -> F64:
        """The joints (rad) the last contact's ball centre is computed from: half way between
        the latched step state and the one before it (:func:`previous_step_state`)."""
        if self._contact_q is None:
            raise MachineProbeError("no contact yet")
        return self._contact_q.copy()

    def contact_directions(self) -> F64:
        """``(6,)`` the direction each joint was last driven in at the last contact (+1 / -1;
        0 unknown): what the play of its joints did there (:func:`drive_directions`)."""
        if self._contact_q is None:
            raise MachineProbeError("no contact yet")
        return self._contact_dirs.copy()

    def contact_bracket_mm(self) -> float:
        """How far apart along the approach (mm) the two step states are that bracket the last
        contact (:meth:`contact_bracket`; after a vernier touch, its increment's); NaN when
        the state before is not known."""
        if self._touch is None:
            raise MachineProbeError("no contact yet")
        if self._touch[1] is None:
            return math.nan
        before, latched, way = self.contact_bracket()
        return abs(float(way @ (latched - before)))

    def recover(self) -> None:
        self.arm.clear()

    def stop(self) -> None:
        self.arm.stop()

    def elapsed_s(self) -> float:
        """The board's clock (s)."""
        return float(self.arm.status().uptime_ms) / 1000.0

    def travel(self, target: F64, speed: float) -> None:
        """A joint-interpolated move to ``target`` with the approach orientation: not straight,
        but free of the wrist singularity's trouble (the approach frames keep J4 and J6 at their
        angles, so J5 just passes through 0). For short hops above the part and for getting
        from anywhere (e.g. the rest pose) to the first point. ``speed`` caps the tip's mean
        speed over the hop (mm/s)."""
        self._run(self._joint_plan(target, speed, probe=False))

    def move_joints(self, q: ArrayLike, speed_fraction: float = 1.0) -> None:
        """A joint move to the angles ``q`` (``(6,)`` rad) at ``speed_fraction`` of the joints'
        speed limits, the probe not armed (a contact raises :class:`ProbeUnexpected`); both
        ends are checked against the joint limits before anything is sent (jog, doctor)."""
        target = np.asarray(q, dtype=float).reshape(6)
        plan = motion.plan_joint_move(
            self.model, self.joints(), target, speed_fraction=speed_fraction
        )
        self.lines += 1
        self.segments += plan.n_segments
        self._run(plan)

    def stats(self) -> dict[str, Any]:
        """The moves planned (lines, segments, joint fall-backs, split searches), the link's
        statistics and the firmware's name."""
        stats = self.arm.stats
        info = self.arm.info
        return {
            "moves": {
                "lines": self.lines,
                "segments": self.segments,
                "joint_fallbacks": self.joint_fallbacks,
                "split_searches": self.split_searches,
                "split_moves": self.split_moves,
            },
            "link": stats.as_dict() if hasattr(stats, "as_dict") else {},
            "firmware": getattr(info, "firmware", None) if info is not None else None,
        }


class EstimatingMachine:
    """A :class:`Machine` that moves nothing: it plans every move with the motion planner's
    checks and time law (so an impossible line is found before any motion) and pretends the part
    is a plane at height ``surface_height`` (along -approach). Used for ``--dry-run``."""

    def __init__(
        self, model: Any, approach: F64, start_q: F64, surface_height: float, tip_radius: float
    ) -> None:
        self.model = model
        self.kin = model.kinematics
        self.approach = np.asarray(approach, dtype=float)
        self.rotation: F64 | None = None
        self.q = np.asarray(start_q, dtype=float)
        self.pos = K.fk(self.kin, self.q[None])[0, :3, 3]
        self.surface = surface_height
        self.r = tip_radius
        self.clock = 0.0
        self.travel_mm = 0.0
        self.lines = 0

    def _pose(self, target: F64) -> F64:
        p = np.asarray(target, dtype=float)[None]
        if self.rotation is None:
            return tf.approach_poses(p, self.approach)
        return tf.oriented_poses(p, self.rotation)

    def _line(self, target: F64, speed: float) -> None:
        pose = self._pose(target)[0]
        self.clock += motion.estimate_line_s(self.model, self.q, pose, speed_mm_s=speed)
        self.q = K.ik(self.kin, pose[None], near=self.q).joints[0]
        self.travel_mm += float(np.linalg.norm(np.asarray(target) - self.pos))
        self.pos = np.asarray(target, dtype=float)
        self.lines += 1

    def position(self) -> F64:
        return self.pos.copy()

    def joints(self) -> F64:
        return self.q.copy()

    def set_orientation(self, rotation: ArrayLike, branch: int | None = None) -> None:
        """Later moves hold the tool at ``rotation`` (the branch is the nearest one here)."""
        self.rotation = np.asarray(rotation, dtype=float).reshape(3, 3)
        self.approach = self.rotation[:, 2].copy()

    def move(self, target: F64, speed: float) -> None:
        self._line(target, speed)

    def travel(self, target: F64, speed: float) -> None:
        pose = self._pose(target)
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
            raise ProbeMissed("no contact within the search (estimate)")
        if float(self.pos @ up) < contact_h:
            raise ProbeAlreadyTriggered("the probe is already below the surface (estimate)")
        hit = self.pos + (float(self.pos @ up) - contact_h) * self.approach
        self._line(hit, speed)
        return hit

    def contact_joints(self) -> F64:
        return self.q.copy()

    def contact_directions(self) -> F64:
        return np.zeros(6)

    def recover(self) -> None:
        pass

    def stop(self) -> None:
        pass

    def elapsed_s(self) -> float:
        return self.clock

    def stats(self) -> dict[str, Any]:
        return {"moves": {"lines": self.lines}, "link": {}, "firmware": None}
