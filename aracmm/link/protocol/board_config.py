"""The board configuration: the seven 21-byte parts, the CONFIG command, the hash, the checks.

Parts 0..5 configure the joints J1..J6 (:class:`JointConfig`), part 6 is the global part
(:class:`GlobalConfig`); :class:`BoardConfig` is all seven, derived from the arm model with
:meth:`BoardConfig.from_model`. The CRC-32 of the 147 bytes (:func:`config_hash`) is what the
board reports and what ENABLE must quote. :func:`validate_config_part` is the board's check of a
CONFIG command.
"""

from __future__ import annotations

import struct
from collections.abc import Sequence
from dataclasses import dataclass, field
from enum import IntFlag
from typing import Any

import numpy as np

from aracmm.link.protocol.codes import Code
from aracmm.link.protocol.messages import Command, MsgType
from aracmm.link.protocol.wire import INT_RANGES, N_JOINTS, crc32

CONFIG_PART_SIZE = 21  #: bytes of one configuration part (a joint, or the global part)
N_CONFIG_PARTS = N_JOINTS + 1  #: parts 0..5 are joints J1..J6, part 6 is the global part
GLOBAL_PART = N_JOINTS


class JointFlags(IntFlag):
    """Joint configuration flags (joint part byte 20). Bits 3-7 are reserved and must be 0."""

    HOME_TO_MAX = 0x01  #: the home switch is at the positive end (else at the negative end)
    INVERT_DIR = 0x02  #: invert the direction pin (positive steps drive the pin low)
    LIMIT_ACTIVE_LOW = 0x04  #: the limit switch reads active when the pin is low


class GlobalFlags(IntFlag):
    """Global configuration flags (global part byte 0). Bits 4-7 are reserved and must be 0."""

    PROBE_ACTIVE_LOW = 0x01  #: the probe reads triggered when its pin is low
    ESTOP_PRESENT = 0x02  #: an E-stop input is wired and monitored
    ESTOP_ACTIVE_LOW = 0x04  #: the E-stop reads active when its pin is low
    ENABLE_ACTIVE_HIGH = 0x08  #: the drivers are enabled by a high level (must match the build)


#: the reserved bits of the joint and global flags (must be 0)
JOINT_RESERVED = 0xFF & ~int(
    JointFlags.HOME_TO_MAX | JointFlags.INVERT_DIR | JointFlags.LIMIT_ACTIVE_LOW
)
GLOBAL_RESERVED = 0xFF & ~int(
    GlobalFlags.PROBE_ACTIVE_LOW
    | GlobalFlags.ESTOP_PRESENT
    | GlobalFlags.ESTOP_ACTIVE_LOW
    | GlobalFlags.ENABLE_ACTIVE_HIGH
)

_NO_JOINT_FLAGS = JointFlags(0)
_NO_GLOBAL_FLAGS = GlobalFlags(0)

_JOINT_STRUCT = struct.Struct("<iiHHHHIB")
_GLOBAL_STRUCT = struct.Struct("<BBHBBH13x")
assert _JOINT_STRUCT.size == CONFIG_PART_SIZE == _GLOBAL_STRUCT.size


@dataclass(frozen=True)
class JointConfig:
    """Configuration part of one joint (21 bytes). Positions in steps, rates in steps/s.

    The joint's soft range is ``0..max_steps``. Homing (docs/protocol.md, "Homing") drives
    towards the switch at ``home_fast_rate``, backs off ``home_backoff`` steps, re-approaches at
    ``home_slow_rate``, sets the position to ``home_steps`` where the switch trips and backs off
    again; each approach gives up after ``home_max_travel`` steps.
    """

    max_steps: int
    home_steps: int
    max_rate: int
    home_fast_rate: int
    home_slow_rate: int
    home_backoff: int
    home_max_travel: int
    flags: JointFlags = _NO_JOINT_FLAGS

    def __post_init__(self) -> None:
        for name, (lo, hi) in (
            ("max_steps", INT_RANGES["i"]),
            ("home_steps", INT_RANGES["i"]),
            ("max_rate", INT_RANGES["H"]),
            ("home_fast_rate", INT_RANGES["H"]),
            ("home_slow_rate", INT_RANGES["H"]),
            ("home_backoff", INT_RANGES["H"]),
            ("home_max_travel", INT_RANGES["I"]),
            ("flags", INT_RANGES["B"]),
        ):
            v = int(getattr(self, name))
            if not lo <= v <= hi:
                raise ValueError(f"JointConfig.{name}: {v} not in {lo}..{hi}")
            object.__setattr__(self, name, v)
        object.__setattr__(self, "flags", JointFlags(int(self.flags)))

    def to_bytes(self) -> bytes:
        return _JOINT_STRUCT.pack(
            self.max_steps,
            self.home_steps,
            self.max_rate,
            self.home_fast_rate,
            self.home_slow_rate,
            self.home_backoff,
            self.home_max_travel,
            int(self.flags),
        )

    @classmethod
    def from_bytes(cls, data: bytes) -> JointConfig:
        return cls(*_JOINT_STRUCT.unpack(data))

    @property
    def home_to_max(self) -> bool:
        return bool(self.flags & JointFlags.HOME_TO_MAX)


#: the default global flags: an E-stop input is wired (active high: a normally-closed contact)
DEFAULT_GLOBAL_FLAGS = GlobalFlags.ESTOP_PRESENT


@dataclass(frozen=True)
class GlobalConfig:
    """The global configuration part (21 bytes; bytes 8..20 are reserved and must be 0).

    ``flags``: by default ESTOP_PRESENT (docs/firmware.md has the E-stop wiring).
    ``limit_debounce_ms``: a limit switch changes state after this many consecutive 1 ms
    samples agree (1..50). ``watchdog_ms``: stop (WATCHDOG) if the arm is moving and no valid
    frame arrived for this long (default 1000; 0: off; docs/protocol.md 11.5): the host's
    keep-alive PINGs every quarter of it.
    ``probe_rearm_ms``: a probe edge during a non-probing move
    is an alarm only if the probe had been released for at least this long (kinematic probes
    chatter while they reseat after a contact). ``probe_confirm_us``: a probe edge counts only
    if the input is still active this long after it (0: no filter; default 30 us).
    ``stop_ramp_ms``: a STOP or WATCHDOG stop decelerates, from a joint's ``max_rate`` to rest
    in this time at most (0: abrupt stops).
    """

    flags: GlobalFlags = DEFAULT_GLOBAL_FLAGS
    limit_debounce_ms: int = 3
    watchdog_ms: int = 1000
    probe_rearm_ms: int = 20
    probe_confirm_us: int = 30
    stop_ramp_ms: int = 100

    def __post_init__(self) -> None:
        for name, hi in (
            ("flags", 0xFF),
            ("limit_debounce_ms", 0xFF),
            ("watchdog_ms", 0xFFFF),
            ("probe_rearm_ms", 0xFF),
            ("probe_confirm_us", 0xFF),
            ("stop_ramp_ms", 0xFFFF),
        ):
            v = int(getattr(self, name))
            if not 0 <= v <= hi:
                raise ValueError(f"GlobalConfig.{name}: {v} not in 0..{hi}")
            object.__setattr__(self, name, v)
        object.__setattr__(self, "flags", GlobalFlags(int(self.flags)))

    def to_bytes(self) -> bytes:
        return _GLOBAL_STRUCT.pack(
            int(self.flags),
            self.limit_debounce_ms,
            self.watchdog_ms,
            self.probe_rearm_ms,
            self.probe_confirm_us,
            self.stop_ramp_ms,
        )

    @classmethod
    def from_bytes(cls, data: bytes) -> GlobalConfig:
        if len(data) != CONFIG_PART_SIZE or any(data[8:]):
            raise ValueError("global part: need 21 bytes with bytes 8..20 zero")
        return cls(*_GLOBAL_STRUCT.unpack(data))


@dataclass(frozen=True)
class Configure(Command):
    """Write configuration part ``part`` (0..5: joint J1..J6, 6: global), 21 bytes.

    Build it with :meth:`BoardConfig.messages`, or :meth:`joint_config` / :meth:`global_config`
    to read it back.
    """

    TYPE = MsgType.CONFIG
    _FIELDS = (("part", "B"), ("data", f"{CONFIG_PART_SIZE}s"))
    part: int
    data: bytes

    def joint_config(self) -> JointConfig:
        return JointConfig.from_bytes(self.data)

    def global_config(self) -> GlobalConfig:
        return GlobalConfig.from_bytes(self.data)


@dataclass(frozen=True)
class BoardConfig:
    """Everything the board is configured with: six :class:`JointConfig` and a
    :class:`GlobalConfig`. :meth:`hash` is what the board reports as ``config_hash``."""

    joints: tuple[JointConfig, ...]
    global_: GlobalConfig = field(default_factory=GlobalConfig)

    def __post_init__(self) -> None:
        if len(self.joints) != N_JOINTS:
            raise ValueError(f"need {N_JOINTS} joint configurations, got {len(self.joints)}")
        object.__setattr__(self, "joints", tuple(self.joints))

    def parts(self) -> tuple[bytes, ...]:
        """The seven 21-byte parts, in part order (J1..J6, global)."""
        return (*(j.to_bytes() for j in self.joints), self.global_.to_bytes())

    def blob(self) -> bytes:
        """The 147 hashed bytes: the parts concatenated in part order."""
        return b"".join(self.parts())

    def hash(self) -> int:
        """CRC-32 of :meth:`blob`; see :func:`config_hash`."""
        return config_hash(self.blob())

    def messages(self) -> list[Configure]:
        """The seven CONFIG commands that load this configuration into the board."""
        return [Configure(i, p) for i, p in enumerate(self.parts())]

    @classmethod
    def from_parts(cls, parts: Sequence[bytes]) -> BoardConfig:
        if len(parts) != N_CONFIG_PARTS:
            raise ValueError(f"need {N_CONFIG_PARTS} parts")
        return cls(
            tuple(JointConfig.from_bytes(p) for p in parts[:N_JOINTS]),
            GlobalConfig.from_bytes(parts[GLOBAL_PART]),
        )

    @classmethod
    def from_model(
        cls,
        model: Any,
        *,
        rate_margin: float = 1.25,
        home_fast_fraction: float = 0.5,
        home_slow_fraction: float = 0.05,
        home_backoff: int = 500,
        invert_dir: Sequence[bool] = (False,) * N_JOINTS,
        global_: GlobalConfig | None = None,
    ) -> BoardConfig:
        """Derive the board configuration from an :class:`aracmm.config.ArmModel`.

        ``max_steps = steps_over_range``; ``home_steps`` is 0 for ``home = "min"`` and
        ``steps_over_range`` for ``"max"`` (the switch defines the limit, as in ARCS);
        ``max_rate`` is the joint's speed limit in steps/s times ``rate_margin`` (the board's
        check is a safety net above the planner's limit); homing runs at
        ``home_fast_fraction`` and ``home_slow_fraction`` of the speed limit with a
        ``home_backoff``-step back-off (500 steps, as ARCS), and gives up after the range plus
        10 % plus two back-offs.
        """
        joints = []
        for j, inv in zip(model.joints, invert_dir, strict=True):
            nominal = j.max_speed_deg_s * j.steps_per_deg  # steps/s
            fast = max(1, round(nominal * home_fast_fraction))
            slow = max(1, round(nominal * home_slow_fraction))
            flags = JointFlags(0)
            if j.home == "max":
                flags |= JointFlags.HOME_TO_MAX
            if inv:
                flags |= JointFlags.INVERT_DIR
            joints.append(
                JointConfig(
                    max_steps=j.steps_over_range,
                    home_steps=j.steps_over_range if j.home == "max" else 0,
                    max_rate=min(0xFFFF, int(np.ceil(nominal * rate_margin))),
                    home_fast_rate=fast,
                    home_slow_rate=slow,
                    home_backoff=home_backoff,
                    home_max_travel=j.steps_over_range
                    + j.steps_over_range // 10
                    + 2 * home_backoff,
                    flags=flags,
                )
            )
        return cls(tuple(joints), global_ if global_ is not None else GlobalConfig())


def config_hash(config: BoardConfig | bytes) -> int:
    """The configuration hash: CRC-32/ISO-HDLC of the 147-byte blob (parts J1..J6, global)."""
    blob = config.blob() if isinstance(config, BoardConfig) else bytes(config)
    if len(blob) != N_CONFIG_PARTS * CONFIG_PART_SIZE:
        raise ValueError(f"the configuration blob is {N_CONFIG_PARTS * CONFIG_PART_SIZE} bytes")
    return crc32(blob)


def validate_config_part(
    part: int, data: bytes, max_step_rate: int, enable_active_high: bool = False
) -> tuple[Code, int]:
    """The board's check of a CONFIG command: ``(code, detail)``, ``(OK, 0)`` if accepted.

    ``detail`` is the payload offset of the first offending byte (``part`` is payload byte 0,
    the part data starts at offset 1). ``max_step_rate`` is the firmware's limit (steps/s);
    ``enable_active_high`` is its build setting of the enable polarity, which the global
    ENABLE_ACTIVE_HIGH flag must match.
    """
    if not 0 <= part < N_CONFIG_PARTS:
        return Code.BAD_ARGUMENT, 0
    if part == GLOBAL_PART:
        flags, debounce, _watchdog, _rearm, _confirm, _ramp = _GLOBAL_STRUCT.unpack(data)
        if flags & GLOBAL_RESERVED:
            return Code.BAD_ARGUMENT, 1
        if bool(flags & GlobalFlags.ENABLE_ACTIVE_HIGH) != enable_active_high:
            return Code.BAD_ARGUMENT, 1
        if not 1 <= debounce <= 50:
            return Code.BAD_ARGUMENT, 2
        for k in range(8, CONFIG_PART_SIZE):
            if data[k]:
                return Code.BAD_ARGUMENT, 1 + k
        return Code.OK, 0
    mx, _home, rate, fast, slow, backoff, travel, flags = _JOINT_STRUCT.unpack(data)
    if mx < 1:
        return Code.BAD_ARGUMENT, 1
    if not 1 <= rate <= max_step_rate:
        return Code.BAD_ARGUMENT, 9
    if not 1 <= fast <= rate:
        return Code.BAD_ARGUMENT, 11
    if not 1 <= slow <= fast:
        return Code.BAD_ARGUMENT, 13
    if backoff < 1:
        return Code.BAD_ARGUMENT, 15
    if travel < 1:
        return Code.BAD_ARGUMENT, 17
    if flags & JOINT_RESERVED:
        return Code.BAD_ARGUMENT, 21
    return Code.OK, 0
