"""``aracmm doctor``: check a new installation (:mod:`aracmm.procedures.doctor` decides; this
reads the board, asks the questions and prints the findings)."""

from __future__ import annotations

import sys
from typing import Any

import click

from aracmm import kinematics as K
from aracmm.cli._common import echo_json, main_group, usage_error
from aracmm.cli.kin import config_option
from aracmm.cli.link import port_option
from aracmm.config import default_config_path, load_model
from aracmm.errors import AracmmError
from aracmm.link import errors as E
from aracmm.link import protocol as P
from aracmm.link.arm import PortOpenError
from aracmm.link.protocol import Code, StatusFlags
from aracmm.machine import ArmMachine, leave_clear, open_arm
from aracmm.procedures import doctor as D

#: Status reads of the switches and the probe, and round trips of the link.
READS = 5
PINGS = 10
MARK = {"ok": "ok  ", "info": "info", "warn": "WARN", "fail": "FAIL"}


def _snapshot(arm: Any, port: str, config_path: str) -> D.BoardSnapshot:
    info = arm.info
    reads = [arm.status() for _ in range(READS)]
    st = reads[-1]
    rtt = [arm.ping(i) for i in range(PINGS)]
    arm.status()  # the board's counters into the link statistics
    halted = st.halt_code is not Code.OK
    return D.BoardSnapshot(
        port=port,
        firmware=info.firmware,
        protocol_version=info.protocol_version,
        host_protocol_version=P.PROTOCOL_VERSION,
        reset_on_open=bool(info.reset_seen),
        configured=bool(st.flags & StatusFlags.CONFIGURED),
        config_hash=st.config_hash,
        host_config_hash=arm.config.hash(),
        config_path=config_path,
        state=st.state.name,
        halt=st.halt_message if halted else None,
        enabled=bool(st.flags & StatusFlags.ENABLED),
        homed=st.homed,
        referenced=st.referenced,
        limits=tuple(int(r.limits) for r in reads),
        probe=tuple(bool(r.flags & StatusFlags.PROBE) for r in reads),
        estop=any(bool(r.flags & StatusFlags.ESTOP) for r in reads),
        rtt_ms=tuple(rtt),
        link=arm.stats.as_dict(),
    )


def _no_board(port: str, exc: Exception) -> D.Finding:
    if isinstance(exc, E.ProtocolMismatchError):
        return D.Finding(
            "protocol",
            "fail",
            f"the board on {port} refused the session: {exc}",
            f"flash this checkout's firmware: aracmm firmware flash --port {port}",
        )
    text = str(exc)
    if isinstance(exc, PortOpenError):
        return D.Finding(
            "port",
            "fail",
            text,
            "check the USB cable and --port (ls /dev/ttyACM*); permission denied:"
            " sudo usermod -aG dialout $USER, then log in again",
        )
    return D.Finding(
        "port",
        "fail",
        f"{port} opened but no aracmm board answered: {text}",
        f"flash the firmware (aracmm firmware flash --port {port}); check that"
        " nothing else (a serial monitor) holds the port",
    )


def _asker(answers: str | None, interactive: bool) -> Any:
    def confirm(j: int, desc: str) -> bool | None:
        if answers is not None:
            return answers[j] == "y"
        if not interactive:
            return None
        return click.confirm(f"  {desc}. Did it?", default=None)

    return confirm


@main_group.command("doctor")
@port_option
@config_option
@click.option(
    "--directions",
    default=None,
    metavar="ANSWERS",
    help="The direction check's answers in advance, one letter per joint J1..J6: y (it turned"
    " as described) or n, e.g. yyyyyy (for scripts; watch the arm all the same). Default: ask"
    " on the terminal; without one the check moves but records nothing.",
)
@click.option(
    "--at-rest",
    is_flag=True,
    help="Confirm in advance that the arm stands at its rest pose: the direction check of an"
    " unhomed arm declares the joints there before it moves them.",
)
@click.option("--skip-directions", is_flag=True, help="Do not move the joints to check them.")
@click.option("--no-home", is_flag=True, help="Do not home joint by joint at the end.")
@click.option("--json", "as_json", is_flag=True, help="Machine-readable output.")
def doctor_cmd(
    port: str,
    config_path: str | None,
    directions: str | None,
    at_rest: bool,
    skip_directions: bool,
    no_home: bool,
    as_json: bool,
) -> None:
    """Check an installation: the port, the firmware and protocol versions, the configuration
    hash against the host's, the homing state, every limit switch and the probe input read live,
    the E-stop and the link's quality; then a guided direction check (each joint turns +5 deg
    and back while you confirm by eye what the command says it must do), then homing joint by
    joint (a failing switch is named with what is wrong with it). Every finding comes with its
    fix in one line. Exit code 0 if nothing failed, 1 otherwise.

    Before the first homing the direction check declares the arm at its rest pose (stand it
    there by hand, confirm, or give --at-rest). Keep a hand on the E-stop: a broken switch lets
    its joint run to the end of its travel while homing.

    Example: aracmm doctor --directions yyyyyy --at-rest
    """
    if directions is not None:
        directions = directions.strip().lower()
        if len(directions) != 6 or set(directions) - {"y", "n"}:
            raise usage_error("--directions needs six letters y or n, one per joint (J1..J6)")
    config = config_path or str(default_config_path())
    model = load_model(config)
    interactive = sys.stdin.isatty()
    findings: list[D.Finding] = []
    try:
        arm = open_arm(port, model, configure=None)
    except AracmmError as exc:
        findings.append(_no_board(port, exc))
        _report(findings, as_json)
        return
    with arm:
        snap = _snapshot(arm, port, config)
        findings += D.diagnose(snap, model)
        blockers = [
            f.check
            for f in findings
            if f.severity == "fail" and f.check in ("config", "e-stop", "protocol")
        ]
        declared = False
        if skip_directions:
            findings.append(D.Finding("directions", "info", "skipped (--skip-directions)"))
        elif blockers:
            findings.append(
                D.Finding(
                    "directions", "info", f"not run: fix the {', '.join(blockers)} failure first"
                )
            )
        else:
            declared = _directions(arm, model, snap, findings, directions, at_rest, interactive)
        failed_dir = any(
            f.check.startswith("direction ") and f.severity == "fail" for f in findings
        )
        if no_home:
            findings.append(D.Finding("homing check", "info", "not run (--no-home)"))
        elif blockers or failed_dir:
            why = "a joint turns the wrong way" if failed_dir else ", ".join(blockers)
            findings.append(D.Finding("homing check", "info", f"not run: {why} (fix it first)"))
        else:
            _homing(arm, model, snap, findings)
            declared = False
        if declared:
            findings.append(
                D.Finding(
                    "reference",
                    "warn",
                    "the board counts the arm as referenced at the declared"
                    " rest pose, but it is not homed",
                    "run aracmm home before measuring (move and scan would"
                    " not home on their own now)",
                )
            )
    _report(findings, as_json)


def _directions(
    arm: Any,
    model: Any,
    snap: D.BoardSnapshot,
    findings: list[D.Finding],
    answers: str | None,
    at_rest: bool,
    interactive: bool,
) -> bool:
    """The direction check; True if it declared the rest pose on an unhomed board."""
    if not snap.configured:
        for m in arm.config.messages():  # the host's configuration: nothing moves without it
            arm.transact(m, f"configuration part {m.part}")
    declared = False
    if not snap.homed:
        rest = ", ".join(f"{j.name} {j.rest_deg:g}" for j in model.joints)
        if not at_rest and not (
            interactive
            and click.confirm(f"Is the arm standing at its rest pose ({rest} deg)?", default=False)
        ):
            findings.append(
                D.Finding(
                    "directions",
                    "info",
                    "not run: the arm's pose is unknown before homing",
                    "stand it at its rest pose and confirm (or --at-rest)",
                )
            )
            return False
        steps = K.angles_to_steps(model.kinematics, model.kinematics.q_rest[None])[0]
        arm.set_position([int(v) for v in steps])
        declared = True
    if snap.halt:
        arm.clear()
    arm.enable()
    machine = ArmMachine(arm)
    try:
        findings += D.run_direction_check(machine, model, _asker(answers, interactive))
    except AracmmError as exc:
        leave_clear(arm)
        # a move toward a limit switch that reads active is refused: the switch check says why
        limit = isinstance(exc, E.LimitActiveError)
        findings.append(
            D.Finding(
                "directions",
                "info" if limit else "fail",
                f"{'not run' if limit else 'the check stopped'}: {exc}",
                "fix the limit switch failure first"
                if limit
                else "fix what the message says, then run aracmm doctor again",
            )
        )
    return declared


def _homing(arm: Any, model: Any, snap: D.BoardSnapshot, findings: list[D.Finding]) -> None:
    """Home the joints one by one (J1 first), a failure decoded, then go to the rest pose."""
    if arm.status().state.name == "HALTED":
        arm.clear()
    arm.enable()
    stuck = snap.limits[0] if snap.limits else 0
    for m in snap.limits:
        stuck &= m
    ok = True
    for j in range(6):
        if stuck >> j & 1 and not snap.homed:
            findings.append(
                D.Finding(
                    f"homing {model.joints[j].name}",
                    "info",
                    "not homed: its switch reads active (above)",
                )
            )
            ok = False
            continue
        try:
            arm.home(stages=(1 << j,))
            findings.append(D.homing_finding(model, j, None))
        except E.HomingFailedError as exc:
            findings.append(D.homing_finding(model, j, exc.detail >> 4, str(exc)))
            leave_clear(arm)
            ok = False
    if ok:
        ArmMachine(arm).move_joints(model.kinematics.q_rest, 0.5)


def _report(findings: list[D.Finding], as_json: bool) -> None:
    worst = D.worst(findings)
    if as_json:
        echo_json(
            {"ok": worst != "fail", "worst": worst, "findings": [f.to_dict() for f in findings]}
        )
    else:
        for f in findings:
            click.echo(f"{MARK[f.severity]}  {f.check:<14} {f.message}")
            if f.fix and f.severity != "ok":
                click.echo(f"      {'':<14} fix: {f.fix}")
        n = sum(f.severity == "fail" for f in findings)
        w = sum(f.severity == "warn" for f in findings)
        click.echo(f"{n} failed, {w} warnings, {len(findings)} checks")
    if worst == "fail":
        sys.exit(1)
