"""The frame layer of the link protocol: framing, CRCs, escaping, the STOP byte, the decoder.

A frame on the wire is::

    7E | escaped( LEN  SEQ  TYPE  PAYLOAD[LEN]  CRC_lo  CRC_hi ) | 7E

- ``7E`` (:data:`FLAG`) opens and closes every frame and never occurs inside one;
- ``LEN`` is the payload length in bytes (0..:data:`MAX_PAYLOAD`), ``SEQ`` the sequence number,
  ``TYPE`` the message type (:class:`~aracmm.link.protocol.messages.MsgType`);
- ``CRC`` is CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF, no reflection, no final xor) over
  ``LEN SEQ TYPE PAYLOAD`` before escaping, sent little-endian;
- escaping: each of ``7E``, ``7D`` (:data:`ESC`) and ``18`` (:data:`STOP`) inside the frame is
  sent as ``7D`` followed by the byte xor ``20``; so a bare ``18`` is always the out-of-band STOP.

This layer does not interpret payloads (:mod:`~aracmm.link.protocol.registry` turns a
:class:`Frame` into its message). It also holds the sequence-number and flow-control helpers
the driver and the simulated board share, and the value ranges of the wire's integer types.
"""

from __future__ import annotations

import binascii
import zlib
from dataclasses import dataclass, field
from enum import IntEnum
from typing import ClassVar, TypeAlias

# --------------------------------------------------------------------------------------------
# constants

PROTOCOL_VERSION = 1
N_JOINTS = 6

FLAG = 0x7E  #: opens and closes every frame
ESC = 0x7D  #: escape: the next byte is xored with ESC_XOR
STOP = 0x18  #: the out-of-band STOP byte (ASCII CAN, Ctrl-X); never appears inside a frame
ESC_XOR = 0x20
SPECIAL_BYTES = (FLAG, ESC, STOP)

HEADER_SIZE = 3  #: LEN, SEQ, TYPE
CRC_SIZE = 2
MAX_PAYLOAD = 64  #: largest payload (bytes) a receiver must accept
#: Largest frame on the wire: both flags plus every body byte escaped (2 bytes each).
MAX_WIRE_FRAME = 2 + 2 * (HEADER_SIZE + MAX_PAYLOAD + CRC_SIZE)
DEDUP_WINDOW = 16  #: frames the host may have unanswered; the board remembers this many results

#: struct code -> (lowest, highest) value of that wire integer type (u8 u16 u32 i16 i32)
INT_RANGES = {
    "B": (0, 0xFF),
    "H": (0, 0xFFFF),
    "I": (0, 0xFFFFFFFF),
    "h": (-0x8000, 0x7FFF),
    "i": (-0x80000000, 0x7FFFFFFF),
}


# --------------------------------------------------------------------------------------------
# checksums


def crc16(data: bytes | bytearray | memoryview, crc: int = 0xFFFF) -> int:
    """CRC-16/CCITT-FALSE: poly 0x1021, init 0xFFFF, MSB first, no final xor.

    ``crc16(b"123456789") == 0x29B1``. On AVR this is ``_crc_xmodem_update`` from
    ``<util/crc16.h>`` started at 0xFFFF. Pass ``crc`` to continue a running CRC.
    """
    return binascii.crc_hqx(data, crc)


def crc32(data: bytes | bytearray | memoryview) -> int:
    """CRC-32/ISO-HDLC (zlib, Ethernet): reflected poly 0xEDB88320, init and final xor
    0xFFFFFFFF. ``crc32(b"123456789") == 0xCBF43926``. Used for the configuration hash."""
    return zlib.crc32(data) & 0xFFFFFFFF


# --------------------------------------------------------------------------------------------
# framing


def escape(body: bytes) -> bytes:
    """Escape FLAG, ESC and STOP as ``ESC, byte ^ 0x20`` (ESC first, so nothing is doubled)."""
    return (
        body.replace(b"\x7d", b"\x7d\x5d")
        .replace(b"\x7e", b"\x7d\x5e")
        .replace(b"\x18", b"\x7d\x38")
    )


def encode_frame(seq: int, msg_type: int, payload: bytes = b"") -> bytes:
    """A complete wire frame: ``7E esc(LEN SEQ TYPE PAYLOAD CRC16le) 7E``.

    Raw on purpose: any type and payload up to :data:`MAX_PAYLOAD` bytes can be framed (tests
    use it to send unknown commands or wrong lengths). ``seq`` and ``msg_type`` are 0..255.
    """
    if not 0 <= seq <= 0xFF:
        raise ValueError(f"seq must be 0..255, got {seq}")
    if not 0 <= msg_type <= 0xFF:
        raise ValueError(f"msg_type must be 0..255, got {msg_type}")
    n = len(payload)
    if n > MAX_PAYLOAD:
        raise ValueError(f"payload of {n} bytes exceeds MAX_PAYLOAD = {MAX_PAYLOAD}")
    body = bytes((n, seq, msg_type)) + bytes(payload)
    body += crc16(body).to_bytes(2, "little")
    return b"\x7e" + escape(body) + b"\x7e"


@dataclass(frozen=True)
class Frame:
    """A frame that passed the framing and CRC checks (its payload is not interpreted yet:
    :func:`~aracmm.link.protocol.registry.decode_message` does that)."""

    seq: int
    msg_type: int
    payload: bytes
    wire_size: int = field(default=0, compare=False)  #: bytes on the wire, both flags included


class StopByte:
    """The out-of-band STOP byte, as an item of :meth:`Decoder.feed`'s output."""

    _instance: ClassVar[StopByte | None] = None

    def __new__(cls) -> StopByte:
        if cls._instance is None:
            cls._instance = super().__new__(cls)
        return cls._instance

    def __repr__(self) -> str:
        return "STOP_BYTE"


#: The single :class:`StopByte` instance.
STOP_BYTE = StopByte()

Item: TypeAlias = "Frame | StopByte"


@dataclass
class DecoderStats:
    """Counters of a :class:`Decoder` (mutable: they grow as bytes are fed)."""

    frames: int = 0  #: frames accepted (CRC and framing good)
    crc_errors: int = 0  #: complete frames whose CRC did not match
    frame_errors: int = 0  #: bad length, bad escape, truncated or over-long frames
    dropped_bytes: int = 0  #: bytes not part of an accepted frame (flags and STOP not counted)
    stop_bytes: int = 0  #: out-of-band STOP bytes seen
    bytes_in: int = 0  #: every byte fed


class Decoder:
    """Incremental frame decoder: feed it arbitrary chunks, it returns what they completed.

    The rules are the firmware's (docs/protocol.md, "Receiving"): a FLAG always ends the frame in
    progress and starts a new one; a bare STOP byte is reported as :data:`STOP_BYTE` in stream
    order and does not disturb the frame around it; a frame is accepted only if its LEN byte is
    <= ``max_payload``, every escape is valid, exactly ``LEN + 5`` bytes sit between its flags
    and the CRC matches. Anything else is counted (:attr:`stats`) and dropped, and decoding
    resumes at the next FLAG. The decoder never raises on input.
    """

    def __init__(self, max_payload: int = MAX_PAYLOAD) -> None:
        if not 0 <= max_payload <= 255:
            raise ValueError("max_payload must be 0..255")
        self.max_payload = max_payload
        self.stats = DecoderStats()
        self._open = False  # a FLAG has been seen: bytes belong to a frame candidate
        self._buf = bytearray()  # unescaped candidate bytes
        self._raw = 0  # wire bytes of the candidate (without flags)
        self._esc = False
        self._bad = False  # candidate already invalid: skip to the next FLAG

    def reset(self) -> None:
        """Forget any partial frame (counters are kept)."""
        self._open = False
        self._buf.clear()
        self._raw = 0
        self._esc = False
        self._bad = False

    def feed(self, data: bytes | bytearray | memoryview) -> list[Item]:
        """Decode ``data`` and return the frames (and STOP bytes) it completed, in order."""
        out: list[Item] = []
        stats = self.stats
        data = bytes(data)
        stats.bytes_in += len(data)
        if not self._esc and b"\x18" not in data and b"\x7d" not in data:
            return self._feed_plain(data, out)
        return self._feed_bytes(data, out)

    def _feed_bytes(self, data: bytes, out: list[Item]) -> list[Item]:
        """:meth:`feed`, byte by byte (any chunk)."""
        stats = self.stats
        buf = self._buf
        is_open, raw, esc, bad = self._open, self._raw, self._esc, self._bad
        max_payload = self.max_payload
        dropped = 0
        for b in data:
            if b == 0x18:  # STOP
                stats.stop_bytes += 1
                out.append(STOP_BYTE)
            elif b == 0x7E:  # FLAG: ends the candidate, starts the next
                if is_open and (raw or bad):
                    if not bad and not esc:
                        frame = self._check(buf, raw)
                        if frame is not None:
                            out.append(frame)
                    else:
                        stats.frame_errors += 1
                        stats.dropped_bytes += raw
                is_open = True
                buf.clear()
                raw = 0
                esc = bad = False
            elif not is_open:
                dropped += 1
            else:
                raw += 1
                if bad:
                    continue
                if esc:
                    esc = False
                    if b != 0x5E and b != 0x5D and b != 0x38:
                        bad = True
                        continue
                    b ^= ESC_XOR
                elif b == 0x7D:
                    esc = True
                    continue
                buf.append(b)
                n = len(buf)
                if n == 1:
                    if b > max_payload:
                        bad = True
                elif n > buf[0] + HEADER_SIZE + CRC_SIZE:
                    bad = True  # more bytes than LEN announces
        stats.dropped_bytes += dropped
        self._open, self._raw, self._esc, self._bad = is_open, raw, esc, bad
        return out

    def _feed_plain(self, data: bytes, out: list[Item]) -> list[Item]:
        """:meth:`feed` for a chunk without STOP and ESC bytes, outside an escape: the same
        frames, counters and state, a FLAG-delimited piece at a time instead of byte by byte."""
        stats = self.stats
        buf = self._buf
        limit = self.max_payload
        pieces = data.split(b"\x7e")
        for i, piece in enumerate(pieces):
            if i:  # a FLAG: ends the candidate, starts the next
                if self._open and (self._raw or self._bad):
                    if not self._bad:
                        frame = self._check(buf, self._raw)
                        if frame is not None:
                            out.append(frame)
                    else:
                        stats.frame_errors += 1
                        stats.dropped_bytes += self._raw
                self._open = True
                buf.clear()
                self._raw = 0
                self._bad = False
            if not piece:
                continue
            if not self._open:
                stats.dropped_bytes += len(piece)
                continue
            self._raw += len(piece)
            if self._bad:
                continue
            if not buf and piece[0] > limit:
                self._bad = True  # LEN above the limit (the bytes after it are not kept)
                continue
            buf += piece
            if len(buf) > buf[0] + HEADER_SIZE + CRC_SIZE:
                self._bad = True  # more bytes than LEN announces
        return out

    def _check(self, buf: bytearray, raw: int) -> Frame | None:
        """A complete candidate between two flags: length and CRC checks."""
        stats = self.stats
        if len(buf) < HEADER_SIZE + CRC_SIZE or len(buf) != buf[0] + HEADER_SIZE + CRC_SIZE:
            stats.frame_errors += 1
            stats.dropped_bytes += raw
            return None
        body = bytes(buf)
        if crc16(body[:-2]) != int.from_bytes(body[-2:], "little"):
            stats.crc_errors += 1
            stats.dropped_bytes += raw
            return None
        stats.frames += 1
        return Frame(body[1], body[2], body[3:-2], wire_size=raw + 2)


# --------------------------------------------------------------------------------------------
# sequence numbers and flow control (pure helpers shared by the driver and the simulator)


class SeqClass(IntEnum):
    NEW = 0  #: the expected frame: execute it
    DUPLICATE = 1  #: one of the last DEDUP_WINDOW frames: do not re-execute actions
    AHEAD = 2  #: a frame before it was lost: discard and NAK


def classify_seq(expected: int, seq: int, window: int = DEDUP_WINDOW) -> SeqClass:
    """How the board treats a frame with ``seq`` when it expects ``expected`` (both mod 256)."""
    d = (expected - seq) & 0xFF
    if d == 0:
        return SeqClass.NEW
    if d <= window:
        return SeqClass.DUPLICATE
    return SeqClass.AHEAD


def bytes_in_flight(tx_count: int, rx_count: int) -> int:
    """Bytes sent by the host that the board has not yet taken from its receive buffer.

    ``tx_count``: host's count of bytes written since the HELLO (mod 2**16), STOP bytes
    excluded; ``rx_count``: the latest status block's. A negative difference (the board saw more
    bytes than were sent: line noise) counts as 0.
    """
    d = (tx_count - rx_count) & 0xFFFF
    return d if d < 0x8000 else 0
