"""The link between the host and the board.

- :mod:`~aracmm.link.protocol`: the codec (pure, no I/O): framing, codes, messages, segments,
  the board configuration (docs/protocol.md);
- :mod:`~aracmm.link.transport`: the frames on a pyserial port: sequence numbers, resends, the
  frame window, dispatching what the board sends;
- :mod:`~aracmm.link.arm`: the driver :class:`~aracmm.link.arm.Arm`: handshake, commands,
  streaming plans, probing (a contact is the latched step counts: the link does no FK);
- :mod:`~aracmm.link.errors`: one exception per board error code plus the link's own
  (timeout, link lost, board reset, protocol or configuration mismatch).

The link knows nothing of the simulator: ``sim://`` is :mod:`aracmm.sim.port`'s, registered
with pyserial by :func:`aracmm.sim.port.register`. The protocol names most used are
re-exported here.
"""

from aracmm.link.protocol import (
    PROTOCOL_VERSION,
    STOP,
    STOP_BYTE,
    BoardConfig,
    Code,
    CodeKind,
    DecodeError,
    Decoder,
    Frame,
    GlobalConfig,
    JointConfig,
    Message,
    MsgType,
    SegFlags,
    Segments,
    State,
    Status,
    StatusFlags,
    config_hash,
    decode_message,
    encode,
    encode_frame,
    pack_segments,
    segment_records,
)

__all__ = [
    "PROTOCOL_VERSION",
    "STOP",
    "STOP_BYTE",
    "BoardConfig",
    "Code",
    "CodeKind",
    "DecodeError",
    "Decoder",
    "Frame",
    "GlobalConfig",
    "JointConfig",
    "Message",
    "MsgType",
    "SegFlags",
    "Segments",
    "State",
    "Status",
    "StatusFlags",
    "config_hash",
    "decode_message",
    "encode",
    "encode_frame",
    "pack_segments",
    "segment_records",
]
