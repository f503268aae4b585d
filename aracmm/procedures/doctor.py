"""``aracmm doctor``: what a new installation gets wrong, found before it crashes the arm.

Three parts, each a list of :class:`Finding` (what was seen, and the fix in one line):

1. :func:`diagnose`: a :class:`BoardSnapshot` read from the board without moving or changing
   anything (port, firmware and protocol versions, the configuration hash against the host's,
   homing state, each limit switch and the probe input read live, the E-stop, the link's
   counters and round trips);
2. :func:`run_direction_check`: a short joint move in the positive direction of each joint in
   turn, described as what to look for (which way the joint turns, where the tip goes), which
   the user confirms by eye (``confirm``; for scripts the answers can be given in advance);
3. :func:`homing_finding`: homing joint by joint, a failure decoded by its phase (protocol
   section 10) into what is wrong with that switch.

A broken switch reads inactive like a good one, so only homing (part 3) can find it; a stuck
switch, a stuck or unwired probe and an E-stop read active at rest (part 1).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from aracmm import kinematics as K
from aracmm.machine import ProbeUnexpected

#: The direction check turns each joint by this much (deg) and back.
DIRECTION_STEP_DEG = 5.0
#: ... at this fraction of its speed limit.
DIRECTION_SPEED_FRACTION = 0.1
#: Link thresholds: a mean round trip above this (ms) is slow ...
SLOW_RTT_MS = 25.0

SEVERITIES = ("ok", "info", "warn", "fail")


@dataclass(frozen=True)
class Finding:
    """One check: ``severity`` is ``ok``, ``info``, ``warn`` or ``fail``; ``fix`` the one-line
    remedy (None when there is nothing to do)."""

    check: str
    severity: str
    message: str
    fix: str | None = None

    def to_dict(self) -> dict[str, Any]:
        return {
            "check": self.check,
            "severity": self.severity,
            "message": self.message,
            "fix": self.fix,
        }


@dataclass(frozen=True)
class BoardSnapshot:
    """What the board said, read live (several status reads: ``limits`` and ``probe`` are
    what each read saw)."""

    port: str
    firmware: str
    protocol_version: int
    host_protocol_version: int
    reset_on_open: bool
    configured: bool
    config_hash: int
    host_config_hash: int
    config_path: str
    state: str
    halt: str | None
    enabled: bool
    homed: bool
    referenced: int
    limits: tuple[int, ...]  # joint masks, one per read
    probe: tuple[bool, ...]
    estop: bool
    rtt_ms: tuple[float, ...]
    link: dict[str, Any] = field(default_factory=dict)


def _joints(mask: int) -> list[int]:
    return [j for j in range(6) if mask >> j & 1]


def diagnose(snap: BoardSnapshot, model: Any) -> list[Finding]:
    """The findings of a snapshot (see the module docstring)."""
    out: list[Finding] = []
    add = out.append
    add(Finding("port", "ok", f"{snap.port} opened; the board answered"))
    if snap.reset_on_open and not snap.port.startswith("sim:"):
        add(
            Finding(
                "port",
                "warn",
                "opening the port reset the board (DTR auto-reset): every command starts"
                " on an unhomed board and homes again",
                f"run `stty -F {snap.port} -hupcl` once after plugging in (docs/link.md)",
            )
        )
    add(Finding("firmware", "ok", f"firmware {snap.firmware}"))
    if snap.protocol_version != snap.host_protocol_version:  # pragma: no cover - Arm refuses
        add(
            Finding(
                "protocol",
                "fail",
                f"the board speaks protocol {snap.protocol_version}, the host"
                f" {snap.host_protocol_version}",
                "flash the firmware of this checkout: aracmm firmware flash --port PORT",
            )
        )
    else:
        add(Finding("protocol", "ok", f"protocol version {snap.protocol_version}"))
    host = f"0x{snap.host_config_hash:08X}"
    if not snap.configured:
        add(
            Finding(
                "config",
                "info",
                f"the board has no configuration yet (normal after a reset); the host's"
                f" ({snap.config_path}) hashes to {host}",
                "none: aracmm home (and the checks below) load the host's",
            )
        )
    elif snap.config_hash != snap.host_config_hash:
        add(
            Finding(
                "config",
                "fail",
                f"the board is configured with hash 0x{snap.config_hash:08X}, the host's"
                f" config ({snap.config_path}) hashes to {host}: the board was set up for"
                " another arm model (another --config, or the file was edited since)",
                "give the --config the board was set up with, or load this one:"
                " aracmm home --allow-disable --config " + snap.config_path,
            )
        )
    else:
        add(Finding("config", "ok", f"the board's configuration matches the host's ({host})"))
    if snap.estop:
        add(
            Finding(
                "e-stop",
                "fail",
                "the E-stop input is active: nothing can move",
                "release the E-stop (if none is fitted, check the E-stop pin's wiring and"
                " the ESTOP_PRESENT flag of the board configuration)",
            )
        )
    else:
        add(Finding("e-stop", "ok", "the E-stop input is inactive"))
    if snap.halt:
        add(
            Finding(
                "state",
                "info",
                f"the board is halted: {snap.halt}",
                "aracmm clear (aracmm home clears it too)",
            )
        )
    if snap.homed:
        add(Finding("homing", "ok", "all six joints are referenced (homed)"))
    else:
        missing = [f"J{j + 1}" for j in range(6) if not snap.referenced >> j & 1]
        add(
            Finding(
                "homing",
                "info",
                f"not homed ({', '.join(missing)} not referenced)",
                "after the direction check: aracmm home",
            )
        )
    always = snap.limits[0] if snap.limits else 0
    ever = 0
    for m in snap.limits:
        always &= m
        ever |= m
    for j in range(6):
        name = model.joints[j].name
        end = model.joints[j].home
        if always >> j & 1:
            add(
                Finding(
                    f"switch {name}",
                    "fail" if not snap.homed else "warn",
                    f"{name}'s limit switch reads active now: either {name} sits on its"
                    f" {end} switch, or its circuit is open: a broken wire or connector (AR3"
                    " switches are normally closed to GND, open when hit), a stuck switch",
                    f"if {name} is off its switch: check its cable, connector and pin"
                    f" ({name} limit input, docs/firmware.md); homing cannot start on it",
                )
            )
        elif ever >> j & 1:
            add(
                Finding(
                    f"switch {name}",
                    "warn",
                    f"{name}'s limit switch flickers (active in some reads, not in others)",
                    "check the switch's wiring and ground; a shielded cable or a 100 nF"
                    " capacitor across the input quiets it",
                )
            )
        else:
            add(
                Finding(
                    f"switch {name}",
                    "ok",
                    f"{name}'s limit switch reads inactive (a switch that never closes"
                    " reads so too: homing below tests it)",
                )
            )
    if snap.probe and all(snap.probe):
        add(
            Finding(
                "probe",
                "fail",
                "the probe input reads triggered with the stylus free: a stuck stylus, an"
                " unplugged or broken probe cable (the probe is normally closed: open reads"
                " triggered), or the wrong polarity",
                "free the stylus, check the probe cable and its connector on D2; a normally"
                " open probe needs the PROBE_ACTIVE_LOW flag (docs/firmware.md)",
            )
        )
    elif any(snap.probe):
        add(
            Finding(
                "probe",
                "warn",
                "the probe input flickers with the stylus free",
                "check the probe cable and its connector; reseat the stylus",
            )
        )
    else:
        add(
            Finding(
                "probe",
                "ok",
                "the probe input reads free (deflect the stylus by hand and run `aracmm"
                " status` to see it trigger)",
            )
        )
    out.extend(_link_findings(snap))
    return out


def _link_findings(snap: BoardSnapshot) -> list[Finding]:
    link = snap.link
    bad = {
        k: int(link.get(k, 0))
        for k in (
            "resends",
            "timeouts",
            "naks",
            "crc_errors",
            "frame_errors",
            "board_crc_errors",
            "board_frame_errors",
            "board_rx_overflows",
        )
    }
    rtt = np.array(snap.rtt_ms) if snap.rtt_ms else np.array([np.nan])
    mean, worst = float(np.mean(rtt)), float(np.max(rtt))
    text = f"{len(snap.rtt_ms)} round trips, {mean:.2f} ms mean, {worst:.2f} ms worst"
    errors = {k: v for k, v in bad.items() if v}
    if errors:
        what = ", ".join(f"{v} {k.replace('_', ' ')}" for k, v in errors.items())
        return [
            Finding(
                "link",
                "warn",
                f"{text}; errors: {what}",
                "a shorter or better USB cable, a ferrite, the motor cables away from"
                " it, no unpowered hub",
            )
        ]
    if mean > SLOW_RTT_MS:
        return [
            Finding(
                "link",
                "warn",
                f"{text}: slow",
                "connect the Mega directly (no hub, no virtual machine's USB bridge)",
            )
        ]
    return [Finding("link", "ok", f"{text}, no errors")]


# -------------------------------------------------------------------- direction check


def _seen_from(axis: np.ndarray) -> str:
    """Where to look from to see a positive turn about ``axis`` as counter-clockwise (the
    right-hand rule: from the point the axis points to)."""
    k = int(np.argmax(np.abs(axis)))
    sign = "+" if axis[k] > 0 else "-"
    if k == 2:
        return "above" if axis[2] > 0 else "below"
    return f"the {sign}{'XY'[k]} side"


def describe_positive(model: Any, q: np.ndarray, j: int, deg: float) -> str:
    """What a +``deg`` turn of joint ``j`` at joints ``q`` (rad) looks like: the sense of
    rotation and where the tip goes."""
    jac = K.jacobian(model.kinematics, q[None])[0]
    axis = jac[3:, j]
    move = jac[:3, j] * np.radians(deg)
    text = (
        f"{model.joints[j].name} turns +{deg:g} deg: counter-clockwise seen from {_seen_from(axis)}"
    )
    dist = float(np.linalg.norm(move))
    if dist > 1.0:
        k = int(np.argmax(np.abs(move)))
        word = {
            0: ("forward (+X)", "back (-X)"),
            1: ("left (+Y)", "right (-Y)"),
            2: ("up", "down"),
        }[k][0 if move[k] > 0 else 1]
        text += f"; the tip moves {dist:.0f} mm, mostly {word}"
    else:
        text += "; the tip stays (the flange turns)"
    return text


def run_direction_check(
    machine: Any,
    model: Any,
    confirm: Callable[[int, str], bool | None],
    *,
    step_deg: float = DIRECTION_STEP_DEG,
    joints: tuple[int, ...] = tuple(range(6)),
) -> list[Finding]:
    """Turn each joint by +``step_deg``, ask ``confirm(j, description)`` whether it went that
    way (True / False; None: not watched), turn it back. ``machine`` needs ``move_joints``
    (:class:`~aracmm.machine.ArmMachine`)."""
    out: list[Finding] = []
    for j in joints:
        name = model.joints[j].name
        q0 = machine.joints()
        target = q0.copy()
        target[j] += np.radians(step_deg)
        if np.degrees(target[j]) > model.joints[j].max_deg:
            target[j] = q0[j] - np.radians(step_deg)  # at its upper limit: go down instead
        desc = describe_positive(model, q0, j, float(np.degrees(target[j] - q0[j])))
        try:
            machine.move_joints(target, DIRECTION_SPEED_FRACTION)
            answer = confirm(j, desc)
            machine.move_joints(q0, DIRECTION_SPEED_FRACTION)
        except ProbeUnexpected:
            machine.recover()
            out.append(
                Finding(
                    f"direction {name}",
                    "fail",
                    f"the probe touched something while {name} turned",
                    "give the arm room (nothing within 50 mm of the probe) and run the check again",
                )
            )
            break
        if answer is None:
            out.append(
                Finding(
                    f"direction {name}",
                    "info",
                    f"{desc}: not confirmed",
                    "watch it: aracmm doctor on a terminal, or --directions",
                )
            )
        elif answer:
            out.append(Finding(f"direction {name}", "ok", f"{desc}: confirmed"))
        else:
            out.append(
                Finding(
                    f"direction {name}",
                    "fail",
                    f"{name} turns the wrong way ({desc} was expected)",
                    f"swap one coil pair of {name}'s motor cable (A+ with A-), or"
                    " invert its driver's DIR input; do not home until it is right",
                )
            )
    return out


# ------------------------------------------------------------------------------- homing

#: What a failed homing phase (protocol section 10) means for the switch, and its fix.
HOMING_PHASES = {
    1: (
        "the switch stayed active while the joint moved away from it: a stuck switch or an"
        " open circuit (a broken wire reads hit on the AR3's normally closed switches)",
        "check that switch: it must read inactive when released (`aracmm status` shows it)",
    ),
    2: (
        "the switch never triggered within the homing travel: a broken switch (contacts"
        " welded or shorted), the wrong pin, a normally open switch where the configuration"
        " expects a normally closed one, or the joint turns away from it",
        "check the switch, its cable and its pin (docs/first-run.md, wiring), and the"
        " direction check",
    ),
    3: (
        "the switch stayed active after backing off: stuck, or the back-off is too short",
        "free the switch's lever; check it opens within the back-off",
    ),
    4: (
        "the switch was not found again on the slow approach: it is intermittent",
        "replace or re-wire the switch (a loose contact or a noisy line)",
    ),
}


def homing_finding(model: Any, j: int, phase: int | None, message: str = "") -> Finding:
    """The finding of homing joint ``j``: done (``phase`` None) or failed in ``phase``."""
    name = model.joints[j].name
    if phase is None:
        return Finding(f"homing {name}", "ok", f"{name} homed against its switch")
    what, fix = HOMING_PHASES.get(phase, (message or f"failed in phase {phase}", "see the message"))
    return Finding(f"homing {name}", "fail", f"{name} failed to home: {what}", fix)


def worst(findings: list[Finding]) -> str:
    """The worst severity among ``findings``."""
    return max((f.severity for f in findings), key=SEVERITIES.index, default="ok")
