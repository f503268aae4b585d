"""Every message class by its type byte, and decoding frames into messages.

:data:`MESSAGE_CLASSES` is the one table of the protocol's message types; it sits above
:mod:`~aracmm.link.protocol.messages`, :mod:`~aracmm.link.protocol.segments` and
:mod:`~aracmm.link.protocol.board_config` because it needs the classes of all three.
"""

from __future__ import annotations

from aracmm.link.protocol.board_config import Configure
from aracmm.link.protocol.codes import Code
from aracmm.link.protocol.messages import (
    Ack,
    AlarmEvent,
    Boot,
    Clear,
    DecodeError,
    Enable,
    Hello,
    HelloReply,
    Home,
    HomedEvent,
    Message,
    MsgType,
    Nak,
    Ping,
    Pong,
    PositionReply,
    ProbeEvent,
    ProbeReply,
    Progress,
    QueryPosition,
    QueryProbe,
    QueryStatus,
    SetPosition,
    StatusReply,
)
from aracmm.link.protocol.segments import Segments
from aracmm.link.protocol.wire import Decoder, Frame

MESSAGE_CLASSES: dict[int, type[Message]] = {
    cls.TYPE: cls
    for cls in (
        Hello,
        Ping,
        QueryStatus,
        QueryPosition,
        QueryProbe,
        Configure,
        Enable,
        Home,
        SetPosition,
        Clear,
        Segments,
        Ack,
        HelloReply,
        Pong,
        StatusReply,
        PositionReply,
        ProbeReply,
        Boot,
        Nak,
        Progress,
        ProbeEvent,
        AlarmEvent,
        HomedEvent,
    )
}
assert set(MESSAGE_CLASSES) == set(MsgType)


def decode_message(frame: Frame) -> Message:
    """Interpret a :class:`Frame`'s payload.

    Raises :class:`DecodeError` with ``code`` UNKNOWN_COMMAND (undefined type), BAD_LENGTH
    (wrong payload length for the type) or BAD_ARGUMENT (an enumerated field out of its set).
    """
    cls = MESSAGE_CLASSES.get(frame.msg_type)
    if cls is None:
        raise DecodeError(Code.UNKNOWN_COMMAND, f"unknown message type 0x{frame.msg_type:02X}")
    return cls.from_payload(frame.payload)


def decode(data: bytes) -> list[tuple[int, Message]]:
    """``(seq, message)`` for every frame in a complete byte string (DecodeError propagates)."""
    return [(it.seq, decode_message(it)) for it in Decoder().feed(data) if isinstance(it, Frame)]
