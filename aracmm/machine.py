"""The arm as the scan and the probe cycles see it: straight lines of the ball centre with a
fixed approach orientation, planned by :mod:`aracmm.motion` and run through
:class:`aracmm.link.arm.Arm`.

This is the one place that turns "move the probe to X" into plans and link calls; the scan
executor (:mod:`aracmm.scan`) and the metrology tests only see :class:`ArmMachine`'s five
methods.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from aracmm import kinematics as K
from aracmm import motion
from aracmm import transforms as tf

F64 = NDArray[np.float64]

#: Probe moves up to this long (mm) that cannot be planned straight are made as joint moves.
SHORT_MOVE_MM = 10.0
#: ... and other moves up to this long (retreats from a touch, approaches to a start): over
#: 30 mm the joint path stays within 0.75 mm of the straight one with the probe pointing down
#: (the worst of 300 random moves in the working volume; tests/test_asme_point.py).
SHORT_TRAVEL_MM = 30.0


def open_arm(port: str, model: Any) -> Any:
    """A connected :class:`aracmm.link.arm.Arm` on ``port`` (a URL or device) for ``model``."""
    from aracmm.link.arm import Arm

    return Arm(port, model)


def ensure_ready(arm: Any) -> None:
    """Motors on and homed (homing only when the board is not referenced yet)."""
    from aracmm.link.protocol import StatusFlags

    st = arm.status()
    if not st.flags & StatusFlags.ENABLED:
        arm.enable()
        st = arm.status()
    if not st.homed:
        arm.home()


def planning_model(model: Any) -> Any:
    """The model the moves are planned with: the probe as built, without the qualified tool
    position (``config.Probe.qualified_tool_mm``). Measurements (the contacts the link
    reports) keep the qualified one.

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
    from dataclasses import replace

    probe = model.probe
    if getattr(probe, "qualified_tool_mm", None) is None:
        return model
    return replace(model, probe=replace(probe, qualified_tool_mm=None))


class ArmMachine:
    """Ball-centre straight lines with the probe along ``approach`` (unit, base frame), planned
    with :func:`planning_model`."""

    def __init__(self, arm: Any, approach: ArrayLike = (0.0, 0.0, -1.0)) -> None:
        self.arm = arm
        self.model = planning_model(arm.model)
        self.kin: K.Kinematics = self.model.kinematics
        self.approach = np.asarray(approach, dtype=float) / np.linalg.norm(approach)
        #: a full tool rotation (base frame) and IK branch for joint moves, instead of the
        #: approach frame (:meth:`set_orientation`)
        self.rotation: F64 | None = None
        self.branch: int | None = None
        self.lines = 0
        self.segments = 0
        self.joint_fallbacks = 0
        self.split_searches = 0

    # the arm's joints are whatever its step counters say (after a probe: the latched stop)
    def _q(self) -> F64:
        return K.steps_to_angles(self.kin, np.asarray(self.arm.position())[None])[0]

    def set_approach(self, approach: ArrayLike) -> None:
        self.approach = np.asarray(approach, dtype=float) / np.linalg.norm(approach)
        self.rotation = self.branch = None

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
            return tf.approach_poses(np.asarray(target, dtype=float)[None], self.approach)
        pose = np.eye(4)[None].copy()
        pose[0, :3, :3] = self.rotation
        pose[0, :3, 3] = target
        return pose

    def _plan(self, target: ArrayLike, speed: float, probe: bool) -> motion.SegmentPlan:
        # a pure translation: the line keeps the tool orientation the arm has now (the approach
        # frame, up to the step resolution). Turning towards the exact approach frame instead
        # would ask for a tiny turn about the probe axis, which near the wrist singularity (in
        # the middle of the scanning volume) makes J4/J6 swing; the joint hops between points
        # (:meth:`travel`) put the exact approach frame back.
        q = self._q()
        pose = K.fk(self.kin, q[None])[0]
        pose[:3, 3] = np.asarray(target, dtype=float)
        plan = motion.plan_line(self.model, q, pose, speed_mm_s=speed, probe=probe)
        self.lines += 1
        self.segments += plan.n_segments
        return plan

    def position(self) -> F64:
        return K.fk(self.kin, self._q()[None])[0, :3, 3]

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
        q = self._q()
        pose = self._target_pose(target)
        res = K.ik(self.kin, pose, near=q, branch=self.branch)
        self.branch = None
        if not res.ok[0]:
            from aracmm.errors import UnreachableError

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
        plan = self._plan_short(target, speed, probe=False)
        if plan.n_segments:
            self.arm.run(plan)

    def probe(self, target: F64, speed: float) -> F64:
        """Search towards ``target``; the ball centre at the trigger. A search line the
        planner refuses at the wrist singularity (J5 = 0 lies on the step grid, and a line
        ending right on it can need the flip branch there) is searched in two halves, each
        again straight or, once at most SHORT_MOVE_MM long, as a joint move; between the
        halves the arm stops, so a touch just after the split comes at a lower speed."""
        from aracmm.link.errors import ProbeNoContactError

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
            except ProbeNoContactError:
                self.arm.clear()
                return self.probe(target, speed)
        contact = self.arm.probe(plan)
        return np.asarray(contact.center_mm, dtype=float)

    def recover(self) -> None:
        self.arm.clear()

    def stop(self) -> None:
        self.arm.stop()

    def elapsed_s(self) -> float:
        return float(self.arm.status().uptime_ms) / 1000.0

    def travel(self, target: F64, speed: float) -> None:
        """A joint-interpolated move to ``target`` with the approach orientation: not straight,
        but free of the wrist singularity's trouble (the approach frames keep J4 and J6 at their
        angles, so J5 just passes through 0). For short hops above the part and for getting
        from anywhere (e.g. the rest pose) to the first point. ``speed`` caps the tip's mean
        speed over the hop (mm/s)."""
        plan = self._joint_plan(target, speed, probe=False)
        if plan.n_segments:
            self.arm.run(plan)

    travel_to_start = travel
