"""The host driver against every transport (conftest.py: ``sim://`` in-process and the simulator
on a real pseudo-terminal through pyserial).

References are independent of the code under test: the plan's step sums for the final
positions, the derived step-quantization bound for probe contacts, the spec's code table for
the messages, brute-force point-to-mesh distances for the true surface.
"""

from __future__ import annotations

import math
import time

import numpy as np
import pytest

from aracmm import kinematics as K
from aracmm import motion
from aracmm import transforms as tf
from aracmm.link import errors as E
from aracmm.link import protocol as P
from aracmm.link.arm import Arm, PlanError
from aracmm.link.protocol import Code, SegFlags, State
from aracmm.sim.contact import _closest_points

DOWN = np.array([0.0, 0.0, -1.0])
HOME_END = (500, 500, 7484, 500, 500, 5820)


# ------------------------------------------------------------------------------ helpers


def pose(p, d=DOWN):
    return tf.approach_poses(np.asarray(p, float)[None], np.asarray(d, float)[None])[0]


def ready(arm: Arm, at=(300.0, 0.0, 100.0), d=DOWN) -> None:
    """Enable, home and go (joint move) to a pose with the probe pointing down."""
    arm.enable()
    assert tuple(arm.home()) == HOME_END
    r = K.ik(arm.kin, pose(at, d)[None], near=arm.kin.q_rest)
    assert r.ok[0]
    arm.run(motion.plan_joint_move(arm.model, arm.joints_rad(), r.joints[0]))


def line(arm: Arm, target, d=DOWN, probe=False, speed=None):
    plan = motion.plan_line(
        arm.model, arm.joints_rad(), pose(target, d), probe=probe, speed_mm_s=speed
    )
    return arm.probe(plan) if probe else arm.run(plan)


def hop(arm: Arm, target, d=DOWN) -> None:
    """Joint-interpolated move to a pose (straight lines are used only for short approach and
    probing moves)."""
    r = K.ik(arm.kin, pose(target, d)[None], near=arm.joints_rad())
    assert r.ok[0], target
    arm.run(motion.plan_joint_move(arm.model, arm.joints_rad(), r.joints[0]))


def step_bound_mm(kin, steps, plan, normal) -> float:
    """The step-quantization bound on how far the latched ball centre can be inside the
    surface offset by the tip radius, along the surface ``normal`` (unit, out of the surface).

    The ball first touches during one Bresenham tick; the counts latched are those after that
    tick, so the centre has gone at most that tick's displacement past the touch. In a tick
    every joint j either stays or moves one step in the direction of its delta, s_j, so the
    displacement is sum over the joints that step of s_j J_j / spr_j (J: position Jacobian,
    mm/rad; spr: steps per rad), and its component into the surface is at most

        sum_j max(0, -s_j n . J_j) / spr_j

    (the worst tick steps exactly the joints that push inwards). Joints whose delta changes
    sign along the probing plan count with the worse sign; joints that do not move count 0.
    A 2 % margin covers the linearisation over one step."""
    q = K.steps_to_angles(kin, np.asarray(steps)[None])
    j = K.jacobian(kin, q)[0, :3, :]
    nj = np.asarray(normal, float) @ j  # (6,) mm/rad along the normal
    d = np.asarray(plan.steps)[(np.asarray(plan.flags) & 1) != 0]
    worst = np.zeros(6)
    for sgn in (1, -1):
        moves = (np.sign(d) == sgn).any(axis=0)
        worst = np.maximum(worst, np.where(moves, np.maximum(0.0, -sgn * nj), 0.0))
    return 1.02 * float(np.sum(worst / kin.steps_per_rad))


def loose_bound_mm(kin, steps) -> float:
    """Every joint one step, in any direction: sum_j |J_j| / spr_j (for comparison)."""
    q = K.steps_to_angles(kin, np.asarray(steps)[None])
    j = K.jacobian(kin, q)[0, :3, :]
    return float(np.sum(np.linalg.norm(j, axis=0) / kin.steps_per_rad))


def contact_geometry(arm: Arm, plan, c):
    """What a probe contact means (the link returns only the latched steps): the ball centre
    (nominal FK of ``c.steps``), the unit approach direction of the plan's probing segments
    (FK of their planned ends) and the estimated touched point, the centre moved by the
    effective tip radius along that direction."""
    kin = arm.kin
    centre = K.fk(kin, K.steps_to_angles(kin, np.asarray(c.steps, dtype=np.int64)[None]))[0]
    centre = centre[:3, 3].copy()
    probing = (np.asarray(plan.flags) & int(SegFlags.PROBE)) != 0
    i0 = int(np.argmax(probing))
    i1 = int(np.nonzero(probing)[0][-1]) + 1
    ends = K.fk(kin, np.stack([np.asarray(plan.ends_q[i0]), np.asarray(plan.ends_q[i1])]))
    d = ends[1, :3, 3] - ends[0, :3, 3]
    direction = d / max(float(np.linalg.norm(d)), 1e-12)
    return centre, centre + arm.model.probe.effective_tip_radius_mm * direction, direction


def probe_line(arm: Arm, target, d=DOWN, speed=5.0):
    plan = motion.plan_line(
        arm.model, arm.joints_rad(), pose(target, d), probe=True, speed_mm_s=speed
    )
    return plan, arm.probe(plan)


def random_plan(start, n=1000, seed=0, amp=8, dur=10_000):
    rng = np.random.default_rng(seed)
    steps = rng.integers(-amp, amp + 1, (n, 6))
    return motion.SegmentPlan(
        np.asarray(start, np.int64), steps, np.full(n, dur), np.zeros(n, np.uint8), kind="joint"
    )


def check_message(exc: BaseException, code: Code) -> None:
    assert isinstance(exc, E.BoardError)
    assert exc.code is code
    text = str(exc)
    assert code.message in text and code.name in text and f"0x{int(code):02X}" in text


# ------------------------------------------------------------------------------ handshake


def test_handshake_identity_and_status(transport):
    arm = transport.arm(world="table")
    info = arm.info
    assert info is not None
    assert (info.protocol_version, info.n_joints, info.firmware) == (1, 6, "1.0.0")
    assert info.queue_size == 64 and info.max_segments_per_frame == 4 and info.rx_window == 256
    st = arm.status()
    assert st.config_hash == arm.config.hash()
    if transport.simulated:  # the simavr boards run without the watchdog (conftest.py)
        assert arm.config.hash() == P.BoardConfig.from_model(arm.model).hash()
    assert st.flags & P.StatusFlags.CONFIGURED and not st.homed
    assert st.state is State.IDLE
    arm.enable()
    assert tuple(arm.home()) == HOME_END
    st = arm.status()
    assert st.homed and st.steps == HOME_END
    # J1 at 500 steps off its min switch
    assert st.joints_deg[0] == pytest.approx(-170.0 + 500 / (15110 / 340.0))
    assert arm.ping() > 0
    assert arm.stats.frames_sent > 0 and arm.stats.rtt_count > 0


def test_not_configured(transport):
    arm = transport.arm({"configure": None}, world="table")  # compare only
    assert not arm.config_matches
    with pytest.raises(E.NotConfiguredError) as ei:
        arm.enable()
    check_message(ei.value, Code.NOT_CONFIGURED)


def test_boot_id_tells_a_reset_between_sessions(transport):
    arm = transport.arm(world="table")
    boot_id = arm.info.boot_id
    arm.close()
    # a new session expecting another boot id: the board was reset since
    with pytest.raises(E.BoardResetError, match="reset since the last session"):
        transport.arm({"expected_boot_id": boot_id + 1}, world="table")


def test_config_mismatch_refused_without_permission(transport):
    arm = transport.arm(world="table")
    arm.close()
    # a board with no configuration, a host that may not configure it
    with pytest.raises(E.ConfigMismatchError, match="no configuration"):
        transport.arm({"configure": False}, world="table")


# ------------------------------------------------------------------------------ streaming


def test_1000_segments_with_1pct_corrupted_frames(transport):
    arm = transport.arm(world="table", corrupt=0.01, fault_seed=3)
    board = transport.require_sim()
    ready(arm)
    start = arm.position()
    plan = random_plan(start, 1000, seed=7)
    executed0 = board.stats.segments_executed
    done0 = board.done
    end = arm.run(plan)
    expected = start + plan.steps.sum(axis=0)  # independent of the board: the plan's sums
    assert np.array_equal(end, expected)
    assert np.array_equal(arm.position(), expected)
    assert board.stats.segments_executed - executed0 == 1000  # each exactly once
    assert (board.done - done0) & 0xFFFF == 1000
    # the line really damaged frames in both directions, and the driver resent
    counters = transport.link.counters
    assert counters.frames_corrupted >= 5
    assert arm.stats.crc_errors + arm.stats.frame_errors > 0  # damaged board frames seen
    assert arm.stats.naks > 0  # damaged host frames reported by the board
    assert arm.stats.resends > 0
    assert arm.status().state is State.IDLE
    print(
        f"\n{transport.name}: 1000 segments, 1% corrupted frames: resends {arm.stats.resends},"
        f" timeouts {arm.stats.timeouts}, NAKs {arm.stats.naks}, host CRC errors"
        f" {arm.stats.crc_errors}, board duplicates {arm.stats.board_duplicates},"
        f" frames damaged on the line {counters.frames_corrupted}"
    )


def test_plan_must_start_at_the_arm_position(transport):
    arm = transport.arm(world="table")
    ready(arm)
    plan = random_plan(arm.position() + 1, 4)
    with pytest.raises(PlanError, match="starts at"):
        arm.run(plan)


def test_progress_callback_and_stop_mid_plan(transport):
    arm = transport.arm(world="table")
    ready(arm)
    plan = random_plan(arm.position(), 200, amp=4)
    seen = []

    def progress(done, total):
        seen.append(done)
        if done >= 20 and arm.stats.stop_bytes == 0:
            arm.stop(wait=False)

    with pytest.raises(E.StoppedError) as ei:
        arm.run(plan, progress=progress)
    check_message(ei.value, Code.STOPPED)
    assert seen and max(seen) < 200
    st = arm.status()
    assert st.state is State.HALTED and st.halt_code is Code.STOPPED
    # positions are consistent: the alarm's steps are where the arm is
    assert tuple(arm.position()) == ei.value.steps
    with pytest.raises(E.HaltedError) as hi:
        arm.run(random_plan(arm.position(), 4))
    check_message(hi.value, Code.HALTED)
    arm.clear()
    arm.run(random_plan(arm.position(), 8))


def test_stop_while_idle_is_confirmed(transport):
    arm = transport.arm(world="table")
    arm.stop()
    assert arm.status().halt_code is Code.STOPPED
    assert arm.alarms and arm.alarms[-1].code is Code.STOPPED
    arm.clear()
    assert arm.status().state is State.IDLE


# ------------------------------------------------------------------------------ probing


def test_probe_plane_within_quantization_bound(transport):
    arm = transport.arm(world="table", errors="ideal")
    ready(arm)
    r = arm.model.probe.tip_radius_mm
    worst = loose = ratio = 0.0
    for x, y in [(300, 0), (260, -60), (340, 50), (380, -20)]:
        hop(arm, (x, y, 40.0))
        line(arm, (x, y, 10.0))
        plan, c = probe_line(arm, (x, y, -4.0))
        centre, point, direction = contact_geometry(arm, plan, c)
        bound = step_bound_mm(arm.kin, c.steps, plan, (0.0, 0.0, 1.0))
        loose = max(loose, loose_bound_mm(arm.kin, c.steps))
        pen = r - centre[2]  # the table is z = 0: ball inside the offset plane by pen
        assert -1e-9 <= pen <= bound, (pen, bound)
        assert abs(point[2]) <= bound  # the touched point: within the bound of z = 0
        # the line starts at the (quantized) position, so it leans by up to ~bound / 14 mm
        assert np.allclose(direction, DOWN, atol=2 * bound / 14.0)
        worst = max(worst, pen)
        ratio = max(ratio, pen / bound)
        line(arm, (x, y, 40.0))
    print(
        f"\nplane: worst penetration {worst * 1e3:.1f} um, largest penetration / bound"
        f" {ratio:.2f} (bounds ~{bound * 1e3:.0f} um; loose bound {loose * 1e3:.0f} um)"
    )


def test_probe_sphere_within_quantization_bound(transport):
    arm = transport.arm(world="sphere", errors="ideal")
    board = transport.require_sim()
    ready(arm)
    tri = board.world.contact.triangles
    ctr = np.array([300.0, 0.0, 60.0])
    R = 12.5
    r = arm.model.probe.tip_radius_mm
    s = math.sqrt(0.5)
    worst = ratio = 0.0
    c60, s60 = 0.5, math.sqrt(0.75)
    for u in [(0, 0, -1), (-s, 0, -s), (-s60, 0, -c60), (0, s, -s), (0, -s, -s)]:
        u = np.array(u, float)
        start = ctr - (R + r + 8.0) * u
        hop(arm, (300.0, 0.0, 100.0))
        hop(arm, ctr - (R + r + 30.0) * u, d=u)
        line(arm, start, d=u)
        plan, c = probe_line(arm, ctr - (R + r - 3.0) * u, d=u)
        # the normal of the true surface at the touch: radial (the mesh's faceting is far
        # below a step's angle)
        centre, point, _ = contact_geometry(arm, plan, c)
        bound = step_bound_mm(arm.kin, c.steps, plan, -u)
        # brute-force distance from the ball centre to the true surface (the world's mesh)
        q = _closest_points(np.broadcast_to(centre, (len(tri), 3)), tri)
        dist = float(np.sqrt(np.min(np.sum((q - centre) ** 2, axis=1))))
        pen = r - dist
        assert -1e-9 <= pen <= bound, (u, pen, bound)
        # the touched point estimated along the approach is on the sphere within the bound
        # plus the mesh's faceting (this icosphere: 0.014 mm)
        assert abs(np.linalg.norm(point - ctr) - R) <= bound + 0.015
        worst = max(worst, pen)
        ratio = max(ratio, pen / bound)
        line(arm, ctr - (R + r + 30.0) * u, d=u)
    print(
        f"\nsphere: worst penetration {worst * 1e3:.1f} um, largest penetration / bound"
        f" {ratio:.2f} (last bound {bound * 1e3:.0f} um)"
    )


def test_probe_errors(transport):
    if transport.name == "simavr":
        pytest.skip("needs the simulated table to touch (the simavr rig has no geometry)")
    arm = transport.arm(world="table")
    ready(arm)
    # no contact within the allowed travel: probing in the air
    line(arm, (300, 0, 40.0))
    with pytest.raises(E.ProbeNoContactError) as ei:
        line(arm, (300, 0, 30.0), probe=True, speed=5.0)
    check_message(ei.value, Code.PROBE_NO_CONTACT)
    arm.clear()
    # a contact, then probing again from there: already triggered
    c = line(arm, (300, 0, -4.0), probe=True, speed=5.0)
    with pytest.raises(E.ProbeAlreadyTriggeredError) as ei:
        line(arm, (300, 0, -6.0), probe=True, speed=5.0)
    check_message(ei.value, Code.PROBE_ALREADY_TRIGGERED)
    assert ei.value.steps == c.steps  # nothing moved
    arm.clear()
    # retract from the contact (the stylus starts deflected: no alarm), then a non-probing move
    # through the table: collision
    line(arm, (300, 0, 20.0))
    with pytest.raises(E.ProbeUnexpectedError) as ei:
        line(arm, (300, 0, -4.0))
    check_message(ei.value, Code.PROBE_UNEXPECTED)
    assert arm.probe_records[-1].result is Code.PROBE_UNEXPECTED
    assert [r.result for r in arm.probe_records[:2]] == [Code.PROBE_NO_CONTACT, Code.PROBE_CONTACT]
    check_message(E.error_for(Code.PROBE_CONTACT), Code.PROBE_CONTACT)
    assert len(arm.probe_records) == 4  # every record received is kept
    arm.clear()


# ------------------------------------------------------------------------------ board errors


def test_command_errors(transport):
    # a small queue fills quickly on the simulator; the firmware's is what it is (64)
    arm = transport.arm(world="table", **({} if transport.name == "simavr" else {"queue": 8}))
    # unknown command, bad length: refused, the reply carries the detail
    r = arm.send_raw(0x3E)
    assert isinstance(r, P.Ack) and r.code is Code.UNKNOWN_COMMAND and r.detail == 0x3E
    check_message(E.error_for(r.code, r.detail), Code.UNKNOWN_COMMAND)
    assert "type 0x3E" in str(E.error_for(r.code, r.detail))
    r = arm.send_raw(P.MsgType.QUERY_STATUS, b"\x00")
    assert isinstance(r, P.Ack) and r.code is Code.BAD_LENGTH and r.detail == 1
    with pytest.raises(E.BadLengthError, match="payload of 3 bytes") as ei:
        arm.send_raw(P.MsgType.CLEAR, b"abc", check=True)
    check_message(ei.value, Code.BAD_LENGTH)
    with pytest.raises(E.UnknownCommandError, match="type 0x3F"):
        arm.send_raw(0x3F, check=True)
    # motion before enable / before homing
    with pytest.raises(E.MotorsDisabledError) as ei:
        arm.home()
    check_message(ei.value, Code.MOTORS_DISABLED)
    with pytest.raises(E.ConfigMismatchError) as ei:
        arm.transact(P.Enable(True, arm.config.hash() ^ 1))
    check_message(ei.value, Code.CONFIG_MISMATCH)
    arm.enable()
    with pytest.raises(E.NotHomedError, match="J1, J2, J3, J4, J5, J6") as ei:
        arm.run(
            motion.SegmentPlan(
                np.zeros(6, np.int64),
                np.ones((2, 6), int),
                np.full(2, 10000),
                np.zeros(2, np.uint8),
            )
        )
    check_message(ei.value, Code.NOT_HOMED)
    with pytest.raises(E.BadStateError, match="0x19") as ei:
        arm.transact(arm.config.messages()[0])  # CONFIG while enabled
    assert ei.value.detail == 0x80
    with pytest.raises(E.BadArgumentError) as ei:
        arm.transact(P.Home((0x40, 0, 0, 0, 0, 0)))
    check_message(ei.value, Code.BAD_ARGUMENT)
    assert ei.value.detail == 0
    with pytest.raises(E.BadArgumentError, match="payload byte 5"):
        arm.set_position((0, 10**6, 0, 0, 0, 0), mask=0x02)
    assert tuple(arm.home()) == HOME_END
    # index, queue, limits and rates
    nxt = arm.status().next_index
    rec = P.Segments.from_arrays(nxt + 5, np.zeros((1, 6), int), 10_000)
    with pytest.raises(E.SegmentIndexError) as ei:
        arm.transact(rec)
    check_message(ei.value, Code.SEGMENT_INDEX)
    assert ei.value.detail == nxt & 0xFF
    q = arm.info.queue_size
    assert q == (64 if transport.name == "simavr" else 8)

    def frame(k):
        return P.Segments.from_arrays(nxt + 4 * k, np.zeros((4, 6), int), 60_000)

    # an empty queue takes q / 4 frames of 4 (pipelined, as the driver streams) ...
    pend = [arm.transport.send(frame(k)) for k in range(q // 4)]
    assert [arm.transport.wait_reply(p).code for p in pend] == [Code.OK] * (q // 4)  # type: ignore[attr-defined]
    # ... and then refuses more until segments have run (each takes 60 ms: a few may finish
    # while the frames go out, and make room for one more frame)
    k = q // 4
    while True:
        r = arm.transport.wait_reply(arm.transport.send(frame(k)))
        if r.code is not Code.OK:  # type: ignore[attr-defined]
            break
        k += 1
        assert k < q // 4 + 40, "the queue never filled"
    assert r.code is Code.QUEUE_FULL  # type: ignore[attr-defined]
    check_message(E.error_for(r.code, r.detail), Code.QUEUE_FULL)  # type: ignore[attr-defined]
    arm._next_index = (nxt + 4 * k) & 0xFFFF
    arm.wait_idle()
    pos = arm.position()
    too_fast = motion.SegmentPlan(pos, [[0, 0, 0, 0, 0, 500]], [10_000], [0])
    with pytest.raises(E.TooFastError, match="J6") as ei:
        arm.run(too_fast)  # checked on the host before sending
    transport.close()  # one board at a time: two simavr processes starve each other when busy
    loose = transport.arm({"validate": False}, world="table")
    loose.enable()
    loose.home()
    pos = loose.position()
    with pytest.raises(E.TooFastError) as ei:
        loose.run(motion.SegmentPlan(pos, [[0, 0, 0, 0, 0, 500]], [10_000], [0]))
    check_message(ei.value, Code.TOO_FAST)
    assert ei.value.detail == 5  # segment 0 of the frame, J6
    with pytest.raises(E.SoftLimitError) as ei:
        loose.run(motion.SegmentPlan(pos, [[-150, 0, 0, 0, 0, 0]] * 4, [65_000] * 4, [0] * 4))
    check_message(ei.value, Code.SOFT_LIMIT)
    assert ei.value.detail == 0x30 and "segment 3 of the frame, J1" in str(ei.value)


def test_limit_hit(transport):
    if transport.name == "simavr":
        pytest.skip("the rig's switches are driven by test_firmware.py's own limit tests")
    arm = transport.arm(world="table")
    arm.enable()
    arm.home()
    pos = arm.position()  # J1 500 steps off its switch at step 0
    plan = motion.SegmentPlan(
        pos, np.tile([[-50, 0, 0, 0, 0, 0]], (10, 1)), np.full(10, 50_000), np.zeros(10, np.uint8)
    )
    with pytest.raises(E.LimitHitError, match="J1") as ei:
        arm.run(plan)
    check_message(ei.value, Code.LIMIT_HIT)
    assert ei.value.steps is not None and ei.value.steps[0] <= 0 + 10


def test_homing_failed(transport):
    arm = transport.arm(world="table", broken_switch="J3")
    arm.enable()
    with pytest.raises(E.HomingFailedError, match="J3, fast approach") as ei:
        arm.home()
    check_message(ei.value, Code.HOMING_FAILED)
    assert ei.value.detail == (2 << 4) | 2


def test_queue_underrun_and_disable_while_moving(transport):
    arm = transport.arm(world="table")
    arm.enable()
    arm.home()
    nxt = arm.status().next_index
    arm.transact(P.Segments.from_arrays(nxt, [[1, 0, 0, 0, 0, 0]], 20_000, SegFlags.CHAIN))
    arm._next_index = (nxt + 1) & 0xFFFF
    with pytest.raises(E.QueueUnderrunError) as ei:
        arm.wait_idle()
    check_message(ei.value, Code.QUEUE_UNDERRUN)
    arm.clear()
    nxt = arm.status().next_index
    # 16 chained segments, 1 s of motion: on simavr, which runs on its own clock (faster than
    # real time), the DISABLE must still arrive mid-move on a loaded machine
    for k in range(4):
        seg = P.Segments.from_arrays(nxt + 4 * k, np.ones((4, 6), int), 65_000, SegFlags.CHAIN)
        arm.transact(seg)
    arm._next_index = (nxt + 16) & 0xFFFF
    arm.disable()  # while moving: halts, and every reference is lost
    with pytest.raises(E.DisabledWhileMovingError) as ei:
        arm.wait_idle()
    check_message(ei.value, Code.DISABLED_WHILE_MOVING)
    assert not arm.status().homed


def test_watchdog(transport):
    """The link watchdog, on every transport: a host that keeps servicing the link keeps it fed
    (idle, and through a long move), and a host that falls silent mid-move is stopped with
    WATCHDOG, not left to run out its queue (QUEUE_UNDERRUN). The board's clock differs (the
    Python simulator's lockstep time in-process, the wall clock behind the pty, simavr's own
    clock), and so does the host's keep-alive clock with it."""
    arm0 = transport.arm(world="table")
    joints = arm0.config.joints
    arm0.close()
    cfg = P.BoardConfig(joints, P.GlobalConfig(watchdog_ms=40))
    arm = transport.arm({"board_config": cfg}, world="table")
    arm.enable()
    arm.set_position(HOME_END)
    # idle: a PING once no frame went out for watchdog_ms / 4 (10 ms), no sooner; ten of them
    # take at least 90 ms (the 60 s bound only catches a host that stopped pinging)
    sent0 = arm.stats.frames_sent
    t0 = time.monotonic()
    while arm.stats.frames_sent - sent0 < 10:
        assert time.monotonic() - t0 < 60.0, "the host stopped feeding the watchdog"
        arm.transport.service()
    assert time.monotonic() - t0 >= 9 * 0.010
    assert arm.status().state is State.IDLE  # and the board's watchdog did not fire
    if transport.name == "sim":
        # in lockstep the keep-alive follows the board's clock: a 2 s move completes, and
        # the PINGs in it are what a real host would have sent (one per 10 ms, about 200)
        pings0 = arm.stats.frames_sent
        arm.run(random_plan(arm.position(), 40, amp=2, dur=50_000))
        assert arm.status().state is State.IDLE
        assert 150 <= arm.stats.frames_sent - pings0 - 10 <= 400
    # the host goes silent with four chained segments (260 ms) queued and owes the fifth
    arm.transport._keepalive = lambda: None  # type: ignore[method-assign]
    nxt = arm.status().next_index
    pos0 = arm.position()
    away = [-1 if j.flags & P.JointFlags.HOME_TO_MAX else 1 for j in joints]  # off the switches
    seg = P.Segments.from_arrays(nxt, np.tile(away, (4, 1)), 65_000, SegFlags.CHAIN)
    arm.transact(seg)
    arm._next_index = (nxt + 4) & 0xFFFF
    with pytest.raises(E.WatchdogError) as ei:
        arm.wait_idle()
    check_message(ei.value, Code.WATCHDOG)
    arm.clear()
    moved = np.abs(arm.position() - pos0)
    assert (moved < 4).all()  # stopped before the queue ran out


def test_a_halt_at_speed_clears_the_reference_of_the_fast_joints(transport):
    """Section 11.1 on every transport: a halt during segment motion clears the reference of
    each joint that was stepping faster than its home_fast_rate (here: the queue runs out under
    a fast J4 and a slow J1), and a STOP, which decelerates, keeps every reference."""
    arm = transport.arm(world="table")
    joints = arm.config.joints
    away = np.array([-1 if j.flags & P.JointFlags.HOME_TO_MAX else 1 for j in joints])
    arm.enable()
    arm.set_position(HOME_END)
    assert arm.status().referenced == 0x3F
    dur = 50_000  # us
    fast4 = joints[3].home_fast_rate * 2 * dur // 1_000_000  # J4 at twice its fast rate
    slow1 = joints[0].home_fast_rate // 2 * dur // 1_000_000  # J1 at half of its own
    step = away * np.array([slow1, 0, 0, fast4, 0, 0])
    nxt = arm.status().next_index
    arm.transact(P.Segments.from_arrays(nxt, np.tile(step, (2, 1)), dur, SegFlags.CHAIN))
    arm._next_index = (nxt + 2) & 0xFFFF
    with pytest.raises(E.QueueUnderrunError):
        arm.wait_idle()
    st = arm.status()
    assert st.referenced == 0x3F & ~0x08
    assert not st.homed
    arm.clear()
    arm.set_position(arm.position())
    assert arm.status().referenced == 0x3F
    # a STOP in the same fast move: it decelerates (stop_ramp_ms), every reference stays
    nxt = arm.status().next_index
    arm.transact(P.Segments.from_arrays(nxt, np.tile(step, (4, 1)), dur, SegFlags.CHAIN))
    arm._next_index = (nxt + 4) & 0xFFFF
    arm.stop()
    st = arm.status()
    assert st.state is State.HALTED and st.halt_code is Code.STOPPED
    assert st.referenced == 0x3F


def test_an_interrupt_in_the_middle_of_a_write_leaves_the_link_usable(transport):
    """Ctrl-C may land while a frame is being written (its bytes already on the wire): the
    frame must stay queued or count as written, so that its reply is taken or the reply timeout
    resends it. A frame that is neither held the window shut for good, and the next sixteen
    commands hung (a scan interrupted at the wrong moment never exited)."""
    arm = transport.arm(world="table")
    t = arm.transport
    port = t.port
    real = port.write

    def write(data):
        real(data)  # the bytes went out ...
        port.write = real
        raise KeyboardInterrupt  # ... and the interrupt came before the driver noted it

    port.write = write
    with pytest.raises(KeyboardInterrupt):
        arm.status()
    assert all(p.written or p in t._outbox for p in t._unanswered.values())
    for _ in range(2 * t.window):  # more than the window: one lost frame would hang here
        assert arm.status().state is State.IDLE
    assert not t._unanswered


def test_no_session_and_protocol_mismatch(transport):
    arm = transport.arm({"connect": False}, world="table")
    arm.open()
    arm._wait_boot(0.2)
    # before any HELLO the board answers NO_SESSION
    arm.transport.write(P.encode(P.QueryStatus(), 0))
    raw = b""
    end = time.monotonic() + 60.0  # only a board that never answers takes this long
    while time.monotonic() < end:
        raw += arm.port.read(64)
        acks = (
            [m for _, m in P.decode(raw) if isinstance(m, P.Ack)] if raw.endswith(b"\x7e") else []
        )
        if acks:
            break
    assert acks and acks[0].code is Code.NO_SESSION
    check_message(E.error_for(acks[0].code), Code.NO_SESSION)
    with pytest.raises(E.ProtocolVersionError) as ei:
        arm._hello(version=2)
    check_message(ei.value, Code.PROTOCOL_MISMATCH)
    assert "board speaks version 1" in str(ei.value)
    assert arm._hello().result is Code.OK


# ------------------------------------------------------------------------------ faults


def test_dropped_bytes_are_resent(transport):
    arm = transport.arm(world="table", drop=0.02, fault_seed=5)
    board = transport.require_sim()
    ready(arm)
    start = arm.position()
    plan = random_plan(start, 300, seed=2)
    n0 = board.stats.segments_executed
    assert np.array_equal(arm.run(plan), start + plan.steps.sum(axis=0))
    assert board.stats.segments_executed - n0 == 300
    assert arm.stats.resends > 0


def test_delayed_replies_are_resent_and_late_ones_ignored(transport):
    arm = transport.arm(world="table", delay_ms=130)
    arm.ping()
    arm.ping()
    assert arm.stats.timeouts >= 1 and arm.stats.resends >= 1
    # the first copy's reply comes after the resend's: wait for it (a state, not a time; the
    # bound only a hang reaches)
    end = time.monotonic() + 60.0
    while arm.stats.late_replies == 0 and time.monotonic() < end:
        arm.transport.pump()
    assert arm.stats.late_replies >= 1
    assert arm.status().state is State.IDLE


def test_link_loss_detected(transport):
    arm = transport.arm(world="table", lose_after_s=0.3)
    arm.enable()
    with pytest.raises(E.LinkLostError, match="stopped answering"):
        arm.home()
        for _ in range(100):
            arm.ping()


def test_huge_delay_is_link_loss(transport):
    with pytest.raises(E.LinkLostError):
        arm = transport.arm(world="table", delay_ms=5000)
        arm.ping()


def test_board_reset_mid_session_keeps_received_data(transport):
    arm = transport.arm(world="table", reset_after_s=50)  # simulated s; the probe ends at ~42
    ready(arm)
    c = line(arm, (300, 0, -4.0), probe=True, speed=5.0)
    line(arm, (300, 0, 20.0))
    n_records = len(arm.probe_records)
    with pytest.raises(E.BoardResetError, match=r"reset|restarted"):
        for _ in range(20):
            arm.run(random_plan(arm.position(), 200, amp=3, dur=20_000))
    assert len(arm.probe_records) == n_records and arm.probe_records[0].steps == c.steps


def test_a_halt_while_frames_are_in_flight_keeps_the_segment_index(monkeypatch):
    """A board that halts at once (the probe already triggered) while the host is still
    sending the plan's frames refuses those that come after the halt; the host must take the
    board's next index then, or the first plan after the clear is refused (SEGMENT_INDEX). A
    slow host on a real pty (4 ms after each segment frame, the board running after 1 ms of
    quiet) makes the frames come after the halt, as a loaded host or a real serial line does."""
    import serial

    from aracmm.link import transport as TR
    from aracmm.sim.port import make_link, parse_sim_url
    from aracmm.sim.pty import PtyServer

    slow = [False]
    real_send = TR.Transport.send

    def send(self, msg, *a, **k):
        r = real_send(self, msg, *a, **k)
        if slow[0] and isinstance(msg, P.Segments):
            time.sleep(0.004)
        return r

    monkeypatch.setattr(TR.Transport, "send", send)
    with PtyServer(make_link(parse_sim_url("sim://?world=table")), idle_s=0.001) as server:
        port = serial.Serial(server.path, 115200, timeout=0.01)
        with Arm(port, reply_timeout_s=2.0) as arm:
            ready(arm)
            line(arm, (300, 0, -4.0), probe=True, speed=5.0)  # a contact
            slow[0] = True
            with pytest.raises(E.ProbeAlreadyTriggeredError):
                line(arm, (300, 0, -40.0), probe=True, speed=2.0)  # ~180 segments
            slow[0] = False
            arm.clear()
            line(arm, (300, 0, 20.0))  # accepted and run
            assert arm.status().state is State.IDLE
