"""Tests of the link protocol codec (aracmm/link/protocol/) against docs/protocol.md.

- the document's hex vectors and worked example, byte for byte, and its code and message tables;
- CRC parameters and the detection guarantees the document claims (and the residual risk);
- every message type: exhaustive round trips, wrong lengths, undefined values, property-based
  round trips with hypothesis through randomly chunked streams;
- the decoder: resynchronisation, the STOP byte, malformed frames, fuzzing with random and
  corrupted bytes (never raises, never accepts a corrupt frame, decodes what follows);
- segment packing from numpy arrays, the configuration hash, the reference checks, the errors.
"""

from __future__ import annotations

import itertools
import re
from dataclasses import fields
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from aracmm.errors import AracmmError
from aracmm.link import errors as E
from aracmm.link import protocol as P
from aracmm.link.protocol import (
    Code,
    CodeKind,
    DecodeError,
    Decoder,
    Frame,
    MsgType,
    SegFlags,
    State,
    Status,
    StatusFlags,
    encode,
    encode_frame,
)
from aracmm.link.protocol.messages import bool01, parse_field_spec
from aracmm.link.protocol.wire import INT_RANGES

DOC = Path(__file__).resolve().parent.parent / "docs" / "protocol.md"
DOC_TEXT = DOC.read_text(encoding="utf-8")

S, C, EN, H = StatusFlags.SESSION, StatusFlags.CONFIGURED, StatusFlags.ENABLED, StatusFlags.HOMED

# --------------------------------------------------------------------------------------------
# the document's vectors


def doc_vectors() -> dict[str, bytes]:
    """``<!-- vector: name -->`` followed by a fenced block of hex bytes."""
    out = {}
    for m in re.finditer(r"<!-- vector: (\w+) -->\s*```[^\n]*\n(.*?)```", DOC_TEXT, re.S):
        out[m.group(1)] = bytes.fromhex(m.group(2))
    return out


EXAMPLE_CONFIG = P.BoardConfig(
    (
        P.JointConfig(15110, 0, 2500, 1000, 100, 500, 17621, 0),
        P.JointConfig(7198, 0, 2430, 972, 97, 500, 8917, 0),
        P.JointConfig(7984, 7984, 2798, 1119, 112, 500, 9782, P.JointFlags.HOME_TO_MAX),
        P.JointConfig(14056, 0, 3205, 1282, 128, 500, 16461, 0),
        P.JointConfig(4560, 0, 2463, 985, 99, 500, 6016, 0),
        P.JointConfig(6320, 6320, 2401, 960, 96, 500, 7952, P.JointFlags.HOME_TO_MAX),
    ),
    P.GlobalConfig(P.GlobalFlags(0), 3, 0, 20, 0, 0),
)
LATCHED = (512, 492, 7427, 500, 500, 5820)


def worked_example() -> list[tuple[str, str, P.Message | None, int, bytes]]:
    """Section 17: (name, direction, message, seq, wire bytes), with rx_count as the board
    would count it (host bytes after the HELLO, the STOP byte excluded)."""
    out: list[tuple[str, str, P.Message | None, int, bytes]] = []
    rx = 0

    def host(name: str, seq: int, msg: P.Message, corrupt: int | None = None) -> None:
        nonlocal rx
        b = encode(msg, seq)
        if corrupt is not None:
            bb = bytearray(b)
            bb[corrupt] ^= 0x01
            b = bytes(bb)
        out.append((name, "H>B", msg, seq, b))
        rx += len(b)

    def board(name: str, seq: int, msg: P.Message) -> None:
        out.append((name, "B>H", msg, seq, encode(msg, seq)))

    def status(state: State, flags: int, free: int = 64, halt: Code = Code.OK, done: int = 0):
        return Status(state, StatusFlags(flags), free, halt, rx, done)

    board("boot", 0, P.Boot(status(State.IDLE, 0), 1, 0x02, 7))
    host("hello", 0x00, P.Hello(1))
    rx = 0
    board(
        "hello_reply",
        0x00,
        P.HelloReply(
            status(State.IDLE, S), 1, Code.OK, (1, 0, 0), 6, 64, 4, 16, 256, 7, 0, 20000, 0, 1523
        ),
    )
    for i, m in enumerate(EXAMPLE_CONFIG.messages()):
        host(f"config{i}", 0x01 + i, m)
        board(f"config{i}_ack", 0x01 + i, P.Ack(status(State.IDLE, S | (C if i == 6 else 0))))
    host("enable", 0x08, P.Enable(True, EXAMPLE_CONFIG.hash()))
    board("enable_ack", 0x08, P.Ack(status(State.IDLE, S | C | EN)))
    host("home", 0x09, P.Home.sequence(0x3F))
    board("home_ack", 0x09, P.Ack(status(State.HOMING, S | C | EN)))
    board("homed", 0x00, P.HomedEvent(status(State.IDLE, S | C | EN | H), 0x3F))
    seg = P.Segments.from_arrays(
        0,
        [[12, -8, -40, 0, 0, 0], [0, 0, -30, 0, 0, 0]],
        [20000, 60000],
        [SegFlags.CHAIN, SegFlags.PROBE],
    )
    host("segments", 0x0A, seg)
    board("segments_ack", 0x0A, P.Ack(status(State.RUNNING, S | C | EN | H, free=62)))
    halted = status(State.HALTED, S | C | EN | H, halt=Code.PROBE_CONTACT, done=2)
    board("probe", 0x01, P.ProbeEvent(halted, Code.PROBE_CONTACT, 1, 1, LATCHED))
    host("clear", 0x0B, P.Clear())
    board("clear_ack", 0x0B, P.Ack(status(State.IDLE, S | C | EN | H, done=2)))
    host("query_position", 0x0C, P.QueryPosition())
    board(
        "position", 0x0C, P.PositionReply(status(State.IDLE, S | C | EN | H, done=2), 0x3F, LATCHED)
    )
    out.append(("stop", "H>B", None, -1, bytes([P.STOP])))
    stopped = status(State.HALTED, S | C | EN | H, halt=Code.STOPPED, done=2)
    board("stopped", 0x02, P.AlarmEvent(stopped, Code.STOPPED, 0, 2, LATCHED))
    host("clear_corrupt", 0x0D, P.Clear(), corrupt=4)
    stopped = status(State.HALTED, S | C | EN | H, halt=Code.STOPPED, done=2)
    board("nak", 0x03, P.Nak(stopped, 0x0D, Code.BAD_CRC))
    host("clear_resent", 0x0D, P.Clear())
    board("clear_resent_ack", 0x0D, P.Ack(status(State.IDLE, S | C | EN | H, done=2)))
    return out


def other_vectors() -> dict[str, tuple[P.Message, int]]:
    """Section 16: one frame per message type not in the worked example."""
    st_ = Status(State.IDLE, S | C | EN | H, 64, Code.OK, 0x0123, 2)
    return {
        "ping": (P.Ping(0x12345678), 0x10),
        "pong": (P.Pong(st_, 0x12345678, 60000), 0x10),
        "query_status": (P.QueryStatus(), 0x11),
        "status_reply": (
            P.StatusReply(st_, 0, 0x3F, 0, 2, 2, 61234, 0x56D734DC, 1, 0, 0, 3),
            0x11,
        ),
        "query_probe": (P.QueryProbe(), 0x12),
        "probe_reply": (P.ProbeReply(st_, Code.PROBE_CONTACT, 1, 1, LATCHED), 0x12),
        "set_position": (P.SetPosition(0x3F, (7555, 3598, 7984, 7028, 2280, 3160)), 0x13),
        "disable": (P.Enable(False, 0), 0x14),
        "progress": (
            P.Progress(Status(State.RUNNING, S | C | EN | H, 40, Code.OK, 0x0456, 0x0102)),
            0x04,
        ),
    }


def test_doc_vectors_match_the_code_byte_for_byte() -> None:
    vec = doc_vectors()
    expected = {name: b for name, _, _, _, b in worked_example()}
    expected.update({name: encode(m, seq) for name, (m, seq) in other_vectors().items()})
    expected["escape"] = P.escape(bytes([0x7E, 0x7D, 0x18, 0x5E]))
    in_doc_only = set(vec) - set(expected)
    assert not in_doc_only, f"doc vectors without a definition here: {in_doc_only}"
    for name, b in vec.items():
        assert b == expected[name], (
            f"vector {name}: doc {b.hex(' ')} != code {expected[name].hex(' ')}"
        )
    # every message type appears in some vector
    types = {m.TYPE for _, _, m, _, _ in worked_example() if m is not None}
    types |= {m.TYPE for m, _ in other_vectors().values()}
    assert types == set(MsgType)
    assert len(vec) >= 35


def test_worked_example_decodes_as_documented() -> None:
    ex = worked_example()
    vec = doc_vectors()
    # each direction as one stream (the doc's bytes; the code's for the elided CONFIG parts),
    # fed in uneven chunks
    elided = {"config1_ack", "config5_ack"} | {
        f"config{i}{a}" for i in (2, 3, 4) for a in ("", "_ack")
    }
    assert {n for n, *_ in ex} - set(vec) == elided
    for direction in ("H>B", "B>H"):
        stream = b"".join(vec.get(name, b) for name, d, _, _, b in ex if d == direction)
        dec = Decoder()
        items = []
        for i in range(0, len(stream), 7):
            items += dec.feed(stream[i : i + 7])
        want = [(seq, m) for name, d, m, seq, _ in ex if d == direction and name != "clear_corrupt"]
        got = [
            (it.seq, P.decode_message(it)) if isinstance(it, Frame) else (-1, None) for it in items
        ]
        assert got == want
        if direction == "H>B":
            assert dec.stats.crc_errors == 1 and dec.stats.stop_bytes == 1
        else:
            assert dec.stats.crc_errors == 0 and dec.stats.frame_errors == 0
    # rx_count in each reply = host bytes after the HELLO, STOP not counted
    rx = None
    for name, d, m, _, b in ex:
        if d == "H>B":
            if name == "hello":
                rx = 0
            elif name != "stop" and rx is not None:
                rx += len(b)
        elif isinstance(m, P.Reply | P.Event) and name != "boot":
            assert m.status.rx_count == rx, name


def test_doc_config_table_and_hash() -> None:
    rows = re.findall(
        r"^\| J(\d) \| (\d+) \| (\d+) \| (\d+) \| (\d+) \| (\d+) \| (\d+) \| (\d+) \| (\d+) \|$",
        DOC_TEXT,
        re.M,
    )
    assert len(rows) == 6
    joints = tuple(P.JointConfig(*(int(v) for v in r[1:])) for r in rows)
    cfg = P.BoardConfig(joints, P.GlobalConfig(P.GlobalFlags(0), 3, 0, 20, 0, 0))
    assert cfg == EXAMPLE_CONFIG
    assert cfg.hash() == 0x56D734DC
    assert "hash **0x56D734DC**" in DOC_TEXT
    assert len(cfg.blob()) == 147
    assert cfg.hash() == P.crc32(cfg.blob())


def test_doc_code_table_matches_enum() -> None:
    rows = re.findall(r"^\| 0x([0-9A-F]{2}) \| ([A-Z_]+) \| (\w+) \| [^|]+ \|$", DOC_TEXT, re.M)
    table = {int(v, 16): (name, kind) for v, name, kind in rows}
    assert table == {int(c): (c.name, c.kind.name.lower()) for c in Code}


def test_doc_message_table_matches_types_and_sizes() -> None:
    rows = re.findall(
        r"^\| 0x([0-9A-F]{2}) \| ([A-Z_]+) \| (H>B|B>H) \| ([^|]+) \|[^|]*\|$", DOC_TEXT, re.M
    )
    table = {int(v, 16): (name, d, ln.strip()) for v, name, d, ln in rows}
    assert set(table) == set(MsgType)
    for t in MsgType:
        name, d, ln = table[t]
        assert name == t.name
        assert d == ("H>B" if P.is_command(t) else "B>H")
        cls = P.MESSAGE_CLASSES[t]
        if cls is P.Segments:
            assert ln == "2 + 15 n, n = 1..4"
        else:
            assert int(ln) == cls.payload_size(), t.name


def test_doc_sizing_numbers() -> None:
    # section 15.1: bytes per frame for n segments and the resulting rates
    for n, per_frame, rate_full in ((1, 24, 480), (2, 39, 591), (3, 54, 640), (4, 69, 668)):
        seg = P.Segments.from_arrays(0x0101, np.full((n, 6), 1), 5000, 0)
        assert len(encode(seg, 1)) == per_frame
        assert round(11520 / per_frame * n) == rate_full
        assert f"| {n} | {per_frame} |" in DOC_TEXT
        assert 200 * per_frame / n <= 11520 / 2  # 200 segments/s at most half busy
    assert P.MAX_WIRE_FRAME == 140 and "**140 bytes**" in DOC_TEXT


# --------------------------------------------------------------------------------------------
# CRC and the detection guarantees


def test_crc_parameters() -> None:
    assert P.crc16(b"123456789") == 0x29B1
    assert P.crc16(bytes([1, 0, 1, 1])) == 0xD164
    assert P.crc32(b"123456789") == 0xCBF43926

    # a bitwise CRC-16/CCITT-FALSE written from the parameters in the document
    def ref16(data: bytes) -> int:
        crc = 0xFFFF
        for b in data:
            crc ^= b << 8
            for _ in range(8):
                crc = ((crc << 1) ^ 0x1021) & 0xFFFF if crc & 0x8000 else (crc << 1) & 0xFFFF
        return crc

    def ref32(data: bytes) -> int:
        crc = 0xFFFFFFFF
        for b in data:
            crc ^= b
            for _ in range(8):
                crc = (crc >> 1) ^ (0xEDB88320 if crc & 1 else 0)
        return crc ^ 0xFFFFFFFF

    rng = np.random.default_rng(1)
    for n in (0, 1, 5, 69, 147):
        data = rng.integers(0, 256, n, dtype=np.uint8).tobytes()
        assert P.crc16(data) == ref16(data)
        assert P.crc32(data) == ref32(data)


def _max_body() -> bytes:
    seg = P.Segments.from_arrays(0xBEEF, np.arange(24).reshape(4, 6) - 12, 4321, 3)
    payload = seg.payload()
    body = bytes((len(payload), 0x5A, MsgType.SEGMENTS)) + payload
    return body + P.crc16(body).to_bytes(2, "little")


def _crc_ok(body: bytes) -> bool:
    return P.crc16(body[:-2]) == int.from_bytes(body[-2:], "little")


def _flip(body: bytes, bits: tuple[int, ...]) -> bytes:
    b = bytearray(body)
    for k in bits:
        b[k >> 3] ^= 0x80 >> (k & 7)
    return bytes(b)


def test_crc_detects_all_one_and_two_bit_errors_in_a_largest_frame() -> None:
    body = _max_body()
    nbits = 8 * len(body)
    assert len(body) == 67
    for k in range(nbits):
        assert not _crc_ok(_flip(body, (k,)))
    for pair in itertools.combinations(range(nbits), 2):
        assert not _crc_ok(_flip(body, pair))


def test_crc_detects_three_bit_odd_and_burst_errors() -> None:
    body = _max_body()
    nbits = 8 * len(body)
    rng = np.random.default_rng(2)
    for _ in range(20000):  # 3-bit errors (Hamming distance 4)
        assert not _crc_ok(_flip(body, tuple(rng.choice(nbits, 3, replace=False))))
    for _ in range(5000):  # any odd number of bit errors (the x + 1 factor)
        w = int(rng.integers(1, 40)) * 2 + 1
        assert not _crc_ok(_flip(body, tuple(rng.choice(nbits, w, replace=False))))
    for length in range(1, 17):  # every burst of up to 16 bits, sampled positions
        for _ in range(400):
            start = int(rng.integers(0, nbits - length + 1))
            inner = rng.integers(0, 2, max(length - 2, 0))
            pattern = [1, *inner.tolist(), 1] if length > 1 else [1]
            bits = tuple(start + i for i, v in enumerate(pattern) if v)
            assert not _crc_ok(_flip(body, bits))


def test_residual_risk_of_random_payload_damage_is_about_2_to_the_minus_16() -> None:
    """Damage confined to the payload leaves only the CRC: about 1 in 65536 gets through."""
    rng = np.random.default_rng(3)
    trials = 1 << 18
    frame = bytearray(encode(P.Ping(0x01020304), 7))
    passed = 0
    dec = Decoder()
    clean = [bytes(frame)]
    for _ in range(trials):
        bad = bytearray(frame)
        bad[4:8] = rng.integers(0, 256, 4, dtype=np.uint8).tobytes()  # payload bytes
        if bytes(bad) == clean[0] or not set(bad[4:8]).isdisjoint(P.SPECIAL_BYTES):
            continue
        items = dec.feed(bytes(bad))
        passed += sum(isinstance(i, Frame) for i in items)
    expected = trials / 65536  # 4
    assert passed <= 4 * expected + 4, passed  # measured, not guaranteed: about 4 expected
    assert dec.stats.frames == passed


# --------------------------------------------------------------------------------------------
# hypothesis strategies for every message type


def _int_for(kind: str) -> st.SearchStrategy[int]:
    lo, hi = INT_RANGES[kind]
    return st.integers(lo, hi)


def _field_strategy(spec: tuple[Any, ...]) -> st.SearchStrategy[Any]:
    code = spec[1]
    conv = spec[2] if len(spec) > 2 else None
    count, kind = parse_field_spec(code)
    if kind == "s":
        return st.binary(min_size=count, max_size=count)
    if count:
        return st.tuples(*[_int_for(kind)] * count)
    if conv is Code:
        return st.sampled_from(list(Code))
    if conv is bool01:
        return st.booleans()
    return _int_for(kind)


statuses = st.builds(
    Status,
    st.sampled_from(list(State)),
    st.integers(0, 255).map(StatusFlags),
    st.integers(0, 255),
    st.sampled_from(list(Code)),
    st.integers(0, 0xFFFF),
    st.integers(0, 0xFFFF),
)


def message_strategy(cls: type[P.Message]) -> st.SearchStrategy[P.Message]:
    if cls is P.Segments:
        return st.builds(
            P.Segments,
            st.integers(0, 0xFFFF),
            st.integers(1, 4).flatmap(lambda n: st.binary(min_size=15 * n, max_size=15 * n)),
        )
    kwargs = {spec[0]: _field_strategy(spec) for spec in cls._FIELDS}
    if cls._HAS_STATUS:
        kwargs["status"] = statuses
    return st.builds(cls, **kwargs)


any_message = st.one_of([message_strategy(c) for c in P.MESSAGE_CLASSES.values()])


@pytest.mark.parametrize("cls", list(P.MESSAGE_CLASSES.values()), ids=lambda c: c.__name__)
@settings(max_examples=60, deadline=None)
@given(data=st.data())
def test_every_message_type_round_trips(cls: type[P.Message], data: st.DataObject) -> None:
    msg = data.draw(message_strategy(cls))
    seq = data.draw(st.integers(0, 255))
    wire = encode(msg, seq)
    assert wire[0] == P.FLAG and wire[-1] == P.FLAG
    assert P.FLAG not in wire[1:-1] and P.STOP not in wire
    assert len(wire) <= P.MAX_WIRE_FRAME
    items = Decoder().feed(wire)
    assert len(items) == 1 and isinstance(items[0], Frame)
    frame = items[0]
    assert (frame.seq, frame.msg_type, frame.wire_size) == (seq, cls.TYPE, len(wire))
    back = P.decode_message(frame)
    assert type(back) is cls and back == msg
    assert encode(back, seq) == wire


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    msgs=st.lists(st.tuples(any_message, st.integers(0, 255)), min_size=1, max_size=25),
    cuts=st.lists(st.integers(0, 5000), max_size=30),
    stops=st.lists(st.integers(0, 5000), max_size=3),
)
def test_stream_round_trip_with_random_chunking_and_stop_bytes(
    msgs: list[tuple[P.Message, int]], cuts: list[int], stops: list[int]
) -> None:
    stream = bytearray(b"".join(encode(m, s) for m, s in msgs))
    at = sorted({p % (len(stream) + 1) for p in stops}, reverse=True)
    for p in at:
        stream[p:p] = bytes([P.STOP])  # STOP bytes anywhere, even inside frames
    points = sorted({0, len(stream), *(c % (len(stream) + 1) for c in cuts)})
    dec = Decoder()
    items: list[Any] = []
    for a, b in itertools.pairwise(points):
        items += dec.feed(bytes(stream[a:b]))
    frames = [i for i in items if isinstance(i, Frame)]
    assert [(f.seq, P.decode_message(f)) for f in frames] == [(s, m) for m, s in msgs]
    assert sum(i is P.STOP_BYTE for i in items) == len(at)
    assert dec.stats.crc_errors == dec.stats.frame_errors == dec.stats.dropped_bytes == 0


# --------------------------------------------------------------------------------------------
# exhaustive per-type checks


@pytest.mark.parametrize("cls", list(P.MESSAGE_CLASSES.values()), ids=lambda c: c.__name__)
def test_wrong_payload_length_is_bad_length(cls: type[P.Message]) -> None:
    good = {cls.payload_size()} if cls is not P.Segments else {2 + 15 * n for n in range(1, 5)}
    if cls._ALLOW_EXTRA:  # HELLO, HELLO_REPLY: later versions may append fields
        good = set(range(cls.payload_size(), P.MAX_PAYLOAD + 1))
    for n in range(P.MAX_PAYLOAD + 1):
        frame = Frame(0, cls.TYPE, bytes(n))
        if n in good:
            if cls._HAS_STATUS or cls is P.Segments or not cls._FIELDS:
                P.decode_message(frame)  # all-zero payloads are valid for these
            continue
        with pytest.raises(DecodeError) as info:
            P.decode_message(frame)
        assert info.value.code is Code.BAD_LENGTH


def test_hello_layouts_accept_appended_fields() -> None:
    assert P.Hello.from_payload(b"\x02\xaa\xbb") == P.Hello(2)
    hr = P.HelloReply(
        Status(), 2, Code.PROTOCOL_MISMATCH, (2, 1, 0), 6, 32, 2, 8, 128, 1, 0, 9000, 0, 5
    )
    assert P.HelloReply.from_payload(hr.payload() + b"future") == hr


def test_unknown_types_are_unknown_command() -> None:
    known = set(MsgType)
    for t in range(256):
        if t in known:
            continue
        with pytest.raises(DecodeError) as info:
            P.decode_message(Frame(3, t, b""))
        assert info.value.code is Code.UNKNOWN_COMMAND


def test_undefined_enum_values_are_bad_argument() -> None:
    base = Status().payload()
    with pytest.raises(DecodeError) as info:
        P.Ack.from_payload(base + bytes([0x77, 0]))  # undefined code at offset 8
    assert info.value.code is Code.BAD_ARGUMENT and info.value.detail == 8
    with pytest.raises(DecodeError) as info:
        P.Ack.from_payload(bytes([9]) + base[1:] + bytes(2))  # undefined state
    assert info.value.code is Code.BAD_ARGUMENT and info.value.detail == 0
    with pytest.raises(DecodeError) as info:
        P.Ack.from_payload(base[:3] + bytes([0x99]) + base[4:] + bytes(2))  # undefined halt code
    assert info.value.code is Code.BAD_ARGUMENT and info.value.detail == 3
    with pytest.raises(DecodeError) as info:
        P.Enable.from_payload(bytes([2, 0, 0, 0, 0]))  # on must be 0 or 1
    assert info.value.code is Code.BAD_ARGUMENT and info.value.detail == 0


def test_out_of_range_fields_are_refused_at_construction() -> None:
    st_ = Status()
    with pytest.raises(ValueError):
        P.Ping(1 << 32)
    with pytest.raises(ValueError):
        P.Ping(-1)
    with pytest.raises(ValueError):
        P.SetPosition(0x3F, (0, 0, 0, 0, 0, 1 << 31))
    with pytest.raises(ValueError):
        P.SetPosition(0x3F, (0, 0, 0, 0, 0))
    with pytest.raises(ValueError):
        P.Configure(6, bytes(20))
    with pytest.raises(ValueError):
        P.Ack(st_, 0x77)
    with pytest.raises(ValueError):
        Status(queue_free=256)
    with pytest.raises(ValueError):
        Status(state=7)
    with pytest.raises(TypeError):
        P.Ack("not a status")  # type: ignore[arg-type]
    with pytest.raises(ValueError):
        P.Segments(0, bytes(14))
    with pytest.raises(ValueError):
        P.Segments(0, bytes(75))
    with pytest.raises(ValueError):
        P.Segments(0x10000, bytes(15))
    with pytest.raises(ValueError):
        encode_frame(256, 1)
    with pytest.raises(ValueError):
        encode_frame(0, 1, bytes(65))


def test_message_classes_are_frozen_and_typed() -> None:
    for t, cls in P.MESSAGE_CLASSES.items():
        assert cls.TYPE == t
        assert P.is_command(t) == issubclass(cls, P.Command)
        assert P.is_reply(t) == issubclass(cls, P.Reply)
        assert P.is_event(t) == issubclass(cls, P.Event)
        assert cls.payload_size() <= P.MAX_PAYLOAD
        if cls._HAS_STATUS:
            assert fields(cls)[0].name == "status"
    with pytest.raises(AttributeError):
        P.Ping(1).token = 2  # type: ignore[misc]
    assert P.is_query(MsgType.QUERY_PROBE) and not P.is_query(MsgType.SEGMENTS)
    assert all(P.is_query(t) == (t < 0x10) for t in MsgType if P.is_command(t))


def test_status_block_layout() -> None:
    s = Status(State.HALTED, S | StatusFlags.PROBE, 17, Code.PROBE_CONTACT, 0xABCD, 0x1234)
    assert s.payload() == bytes([3, 0x11, 17, 0x41, 0xCD, 0xAB, 0x34, 0x12])
    assert Status.from_bytes(s.payload()) == s
    assert P.STATUS_SIZE == 8


def test_home_and_configure_helpers() -> None:
    assert P.Home.sequence(1, 2, 4).stages == (1, 2, 4, 0, 0, 0)
    with pytest.raises(ValueError):
        P.Home.sequence(1, 2, 3, 4, 5, 6, 7)
    m = EXAMPLE_CONFIG.messages()
    assert [x.part for x in m] == list(range(7))
    assert m[2].joint_config() == EXAMPLE_CONFIG.joints[2]
    assert m[6].global_config() == EXAMPLE_CONFIG.global_
    assert P.BoardConfig.from_parts([x.data for x in m]) == EXAMPLE_CONFIG
    with pytest.raises(ValueError):
        P.GlobalConfig.from_bytes(bytes(20) + b"\x01")


# --------------------------------------------------------------------------------------------
# the decoder


def test_escaping_of_every_special_byte_in_every_field() -> None:
    for b in P.SPECIAL_BYTES:
        payload = bytes([b]) * 4
        wire = encode_frame(b, b, payload)  # special bytes as SEQ, TYPE and payload
        assert wire.count(b"\x7d") >= 6
        (frame,) = Decoder().feed(wire)
        assert isinstance(frame, Frame)
        assert (frame.seq, frame.msg_type, frame.payload) == (b, b, payload)
    assert P.escape(b"\x7d\x5d") == b"\x7d\x5d\x5d"


def test_decoder_resynchronises_after_garbage() -> None:
    good = [encode(P.Ping(i), i) for i in range(5)]
    garbage = bytes(range(256)).replace(b"\x18", b"")  # contains 7E and 7D, no STOP
    stream = garbage + good[0] + garbage + good[1] + good[2] + b"\x7d" + good[3] + good[4]
    dec = Decoder()
    items = dec.feed(stream)
    got = [P.decode_message(f) for f in items if isinstance(f, Frame)]
    # a FLAG always ends the frame in progress, so the stray ESC cannot swallow good[3]'s flag
    assert got == [P.Ping(i) for i in range(5)]
    assert dec.stats.frames == 5
    assert dec.stats.dropped_bytes > 0 and dec.stats.frame_errors >= 1


def test_decoder_rules() -> None:
    ping = encode(P.Ping(7), 1)
    body = ping[1:-1]
    cases = {
        "empty frames are ignored": (b"\x7e\x7e\x7e" + ping, 1, 0, 0),
        "garbage before the first flag is dropped": (b"abc" + ping, 1, 0, 0),
        "truncated": (b"\x7e" + body[:-1] + ping, 1, 1, 0),
        "too long": (b"\x7e" + body + b"\x00" + ping, 1, 1, 0),
        "LEN > 64": (b"\x7e\x41" + bytes(69) + ping, 1, 1, 0),
        "invalid escape": (b"\x7e" + body[:3] + b"\x7d\x41" + body[3:] + ping, 1, 1, 0),
        "escape at the end": (b"\x7e" + body + b"\x7d" + ping, 1, 1, 0),
        "bad CRC": (b"\x7e" + body[:-1] + bytes([body[-1] ^ 1]) + ping, 1, 0, 1),
        "shorter than 5 bytes": (b"\x7e\x00\x00\x00\x00" + ping, 1, 1, 0),
    }
    for name, (stream, frames, frame_errors, crc_errors) in cases.items():
        dec = Decoder()
        items = dec.feed(stream)
        assert [P.decode_message(i) for i in items if isinstance(i, Frame)] == [
            P.Ping(7)
        ] * frames, name
        assert dec.stats.frame_errors == frame_errors, name
        assert dec.stats.crc_errors == crc_errors, name


def test_decoder_accepts_the_largest_payload_and_no_larger() -> None:
    """LEN = MAX_PAYLOAD (64) is a frame, in one chunk or byte by byte, with every special byte
    escaped; LEN = 65 (built by hand: encode_frame refuses it) is a frame error, and the frame
    after it survives. A smaller ``max_payload`` moves the bound with it."""
    payload = bytes((0x7E, 0x7D, 0x18, *range(61)))
    assert len(payload) == P.MAX_PAYLOAD == 64
    wire = P.encode_frame(9, 0x42, payload)
    for chunks in ([wire], [wire[i : i + 1] for i in range(len(wire))]):
        dec = Decoder()
        items = [it for c in chunks for it in dec.feed(c)]
        assert items == [Frame(9, 0x42, payload)] and items[0].wire_size == len(wire)
        assert dec.stats.frames == 1 and dec.stats.frame_errors == 0
    body = bytes((65, 9, 0x42)) + bytes(65)
    body += P.crc16(body).to_bytes(2, "little")
    ping = encode(P.Ping(3), 4)
    dec = Decoder()
    items = dec.feed(b"\x7e" + P.escape(body) + b"\x7e" + ping)
    assert [P.decode_message(i) for i in items if isinstance(i, Frame)] == [P.Ping(3)]
    assert dec.stats.frame_errors == 1 and dec.stats.crc_errors == 0
    small = P.encode_frame(1, 0x42, bytes(10))
    assert Decoder(max_payload=10).feed(small) == [Frame(1, 0x42, bytes(10))]
    dec = Decoder(max_payload=9)
    assert dec.feed(small) == [] and dec.stats.frame_errors == 1


def test_stop_byte_inside_a_frame_and_inside_an_escape() -> None:
    wire = encode(P.Configure(5, EXAMPLE_CONFIG.parts()[5]), 6)  # has 7D 38 escapes
    k = wire.index(b"\x7d")
    for pos in (1, 5, k + 1, len(wire) - 1, len(wire)):
        stream = wire[:pos] + b"\x18" + wire[pos:]
        dec = Decoder()
        items = dec.feed(stream)
        assert items.count(P.STOP_BYTE) == 1
        frames = [i for i in items if isinstance(i, Frame)]
        assert len(frames) == 1 and P.decode_message(frames[0]) == P.Configure(
            5, EXAMPLE_CONFIG.parts()[5]
        )
        assert items.index(P.STOP_BYTE) == (1 if pos == len(wire) else 0)
        assert dec.stats.stop_bytes == 1


def _stream_and_frames() -> tuple[list[bytes], list[tuple[int, int, bytes]]]:
    msgs: list[P.Message] = [
        P.Segments.from_arrays(100, [[24, -24, 125, 126, 0, 1], [-1, 2, 3, -4, 5, 6]], 5000, 3),
        P.Configure(5, EXAMPLE_CONFIG.parts()[5]),
        P.Ack(Status(State.RUNNING, 0x1F, 3, Code.OK, 0x7E18, 0x7D00), Code.QUEUE_FULL, 3),
        P.Clear(),
        P.AlarmEvent(Status(), Code.LIMIT_HIT, 2, 0x187E, (1, -2, 3, -4, 5, -6)),
    ]
    wires = [encode(m, 0x7D + i) for i, m in enumerate(msgs)]
    keys = [(0x7D + i, m.TYPE, m.payload()) for i, m in enumerate(msgs)]
    return wires, keys


def _decode_keys(stream: bytes) -> tuple[list[tuple[int, int, bytes]], Decoder]:
    dec = Decoder()
    items = dec.feed(stream)
    return [(f.seq, f.msg_type, f.payload) for f in items if isinstance(f, Frame)], dec


def test_every_single_byte_error_is_detected_and_the_next_frame_survives() -> None:
    """Exhaustive: every substitution, deletion and insertion of one byte, and so every bit
    flip, in every frame of a stream. A damaged frame is never accepted (it is accepted exactly
    when its bytes still stand intact in the stream once STOP bytes are taken out, e.g. when
    garbage was inserted before it or its closing flag became a STOP), no
    frame that was not sent appears, and the frame after it decodes."""
    wires, keys = _stream_and_frames()
    trailer = encode(P.Ping(0xCAFE), 9)
    tkey = (9, MsgType.PING, P.Ping(0xCAFE).payload())
    n_variants = 0
    for w, key in zip(wires, keys, strict=True):
        variants: list[bytes] = []
        for i in range(len(w)):
            for v in range(256):
                if v != w[i]:
                    variants.append(w[:i] + bytes([v]) + w[i + 1 :])
            variants.append(w[:i] + w[i + 1 :])
        for i in range(len(w) + 1):
            for v in (0x00, 0x7D, 0x7E, 0x5E, 0x5D, 0x38, 0xFF):
                variants.append(w[:i] + bytes([v]) + w[i:])
        n_variants += len(variants)
        for bad in variants:
            stream = bad + trailer
            got, _ = _decode_keys(stream)
            assert all(k in (key, tkey) for k in got), (bad.hex(" "), got)
            assert got[-1] == tkey
            # STOP bytes are taken out of the stream before framing
            assert (key in got) == (w in stream.replace(b"\x18", b"")), bad.hex(" ")
    assert n_variants > 35_000


@settings(max_examples=300, deadline=None, derandomize=True)
@given(
    data=st.binary(min_size=0, max_size=3000),
    cuts=st.lists(st.integers(0, 3000), max_size=20),
)
def test_fuzz_random_bytes_never_crash_and_are_never_accepted(data: bytes, cuts: list[int]) -> None:
    dec = Decoder()
    items: list[Any] = []
    points = sorted({0, len(data), *(c % (len(data) + 1) for c in cuts)})
    for a, b in itertools.pairwise(points):
        items += dec.feed(data[a:b])
    # random bytes essentially never form a frame (length, delimiters and CRC must all agree)
    assert not any(isinstance(i, Frame) for i in items)
    assert [i for i in items if i is P.STOP_BYTE] == [P.STOP_BYTE] * data.count(P.STOP)
    # every byte is accounted for: a flag, a STOP, dropped, or part of the open candidate
    s = dec.stats
    pending = dec._raw  # the candidate after the last flag, not judged yet
    assert s.dropped_bytes + data.count(P.FLAG) + s.stop_bytes + pending == len(data)
    assert s.bytes_in == len(data)
    assert s.stop_bytes == data.count(P.STOP)


def test_fuzz_large_random_stream() -> None:
    rng = np.random.default_rng(4)
    data = rng.integers(0, 256, 400_000, dtype=np.uint8).tobytes()
    dec = Decoder()
    items = dec.feed(data)
    assert not any(isinstance(i, Frame) for i in items)
    assert dec.stats.stop_bytes == data.count(P.STOP)
    assert dec.stats.frame_errors + dec.stats.crc_errors > 1000


@settings(max_examples=200, deadline=None, derandomize=True)
@given(
    msgs=st.lists(st.tuples(any_message, st.integers(0, 255)), min_size=2, max_size=12),
    damage=st.lists(
        st.tuples(st.integers(0, 10**6), st.integers(1, 255), st.sampled_from("xdi")),
        min_size=1,
        max_size=8,
    ),
    garbage=st.binary(max_size=40),
)
def test_fuzz_corrupted_streams(
    msgs: list[tuple[P.Message, int]], damage: list[tuple[int, int, str]], garbage: bytes
) -> None:
    """Random damage (xor, delete, insert) to a stream of valid frames, plus garbage: every
    decoded frame is one of the originals, in order, and a clean frame after it decodes."""
    wires = [encode(m, s) for m, s in msgs]
    stream = bytearray(garbage + b"".join(wires))
    for pos, val, op in damage:
        p = pos % len(stream)
        if op == "x":
            stream[p] ^= val
        elif op == "d":
            del stream[p]
        else:
            stream.insert(p, val)
    sentinel = encode(P.Ping(0x5E7D7E18), 0x18)
    got, _ = _decode_keys(bytes(stream) + sentinel)
    originals = [(s, m.TYPE, m.payload()) for m, s in msgs]
    assert got[-1] == (0x18, MsgType.PING, P.Ping(0x5E7D7E18).payload())
    it = iter(originals)
    for k in got[:-1]:
        assert any(k == o for o in it), f"accepted a frame that was not sent: {k}"


# --------------------------------------------------------------------------------------------
# segments from numpy arrays


def test_segment_record_layout() -> None:
    assert P.SEGMENT_DTYPE.itemsize == 15
    rec = P.segment_records([[1, -1, 256, -256, 32767, -32767]], [0xABCD], [SegFlags.PROBE])
    assert rec.tobytes() == bytes.fromhex("0100 ffff 0001 00ff ff7f 0180 cdab 01")
    seg = P.Segments(0x1234, rec.tobytes())
    assert seg.payload()[:2] == b"\x34\x12"
    assert seg.count == 1
    assert seg.steps.tolist() == [[1, -1, 256, -256, 32767, -32767]]
    assert seg.duration_us.tolist() == [0xABCD] and seg.flags.tolist() == [1]


def test_pack_segments_vectorised_round_trip() -> None:
    rng = np.random.default_rng(5)
    n = 1003
    steps = rng.integers(-32767, 32768, (n, 6))
    dur = rng.integers(1, 65536, n)
    flags = rng.integers(0, 4, n)
    frames = P.pack_segments(65530, steps, dur, flags)
    assert len(frames) == 251 and frames[-1].count == 3
    assert [f.first_index for f in frames[:3]] == [65530, 65534, 2]  # wraps mod 2**16
    back = np.concatenate([f.array for f in frames])
    assert np.array_equal(back["steps"], steps)
    assert np.array_equal(back["duration_us"], dur)
    assert np.array_equal(back["flags"], flags)
    idx = np.concatenate([f.indices for f in frames])
    assert np.array_equal(idx, (65530 + np.arange(n)) % 65536)
    # through the wire
    stream = b"".join(encode(f, i & 0xFF) for i, f in enumerate(frames))
    dec = P.decode(stream)
    assert [m for _, m in dec] == frames
    for per in (1, 2, 3):
        assert sum(f.count for f in P.pack_segments(0, steps, dur, flags, per_frame=per)) == n


def test_pack_segments_checks_the_contract() -> None:
    ok = np.zeros((2, 6), dtype=np.int64)
    with pytest.raises(ValueError):
        P.pack_segments(0, ok, [0, 5])  # zero duration
    with pytest.raises(ValueError):
        P.pack_segments(0, ok, [1, 65536])
    with pytest.raises(ValueError):
        P.pack_segments(0, [[-32768, 0, 0, 0, 0, 0]], 10)  # |delta| <= 32767
    with pytest.raises(ValueError):
        P.pack_segments(0, ok, 10, [4, 0])  # reserved flag bit
    with pytest.raises(ValueError):
        P.pack_segments(0, np.zeros((2, 5)), 10)
    with pytest.raises(ValueError):
        P.pack_segments(0, ok + 0.5, 10)
    with pytest.raises(ValueError):
        P.pack_segments(0, ok, 10, per_frame=5)
    # without the check, only the wire types bound the values (to provoke board errors)
    seg = P.pack_segments(0, [[-32768, 0, 0, 0, 0, 0]], 0, 0xFC, check=False)[0]
    assert seg.duration_us.tolist() == [0] and seg.flags.tolist() == [0xFC]
    with pytest.raises(ValueError):
        P.pack_segments(0, ok, 10, 256, check=False)
    assert P.pack_segments(0, np.zeros((0, 6)), 10) == []


def test_pack_segments_of_a_long_plan() -> None:
    """100,000 segments: 4 per frame, every one back from the wire, about 17.25 bytes each
    (its speed, about 1 us per segment, is benchmarks/bench_wallclock.py's to measure)."""
    n = 100_000
    rng = np.random.default_rng(6)
    steps = rng.integers(-20, 21, (n, 6))
    frames = P.pack_segments(0, steps, 5000, SegFlags.CHAIN)
    assert len(frames) == n // 4
    wire = [encode(f, i & 0xFF) for i, f in enumerate(frames)]
    assert sum(map(len, wire)) / n < 17.25 * 1.01
    back = [m for w in wire[:: n // 400] for _, m in P.decode(w)]
    k = np.arange(0, n // 4, n // 400)
    np.testing.assert_array_equal(
        np.concatenate([np.asarray(m.steps) for m in back]),
        steps.reshape(-1, 4, 6)[k].reshape(-1, 6),
    )


def test_escape_overhead_of_a_synthetic_ar3_plan_is_under_one_percent() -> None:
    """Trapezoidal joint moves at up to the AR3 limits in 5 and 10 ms segments (section 15)."""
    rng = np.random.default_rng(7)
    max_rate = np.array([2000, 1944, 2238, 2563, 1970, 1920])
    rows, durs = [], []
    for _ in range(200):
        dur = int(rng.choice([5000, 10000]))
        peak = max_rate * rng.uniform(0.05, 1.0, 6) * rng.choice([-1, 1], 6)
        k = int(rng.integers(10, 80))
        profile = np.minimum(np.arange(k) + 1, np.minimum(k - np.arange(k), k // 4 + 1)) / (
            k // 4 + 1
        )
        ideal = np.cumsum(profile[:, None] * peak[None, :] * dur / 1e6, axis=0)
        steps = np.diff(np.rint(ideal), axis=0, prepend=0).astype(np.int64)
        rows.append(steps)
        durs.append(np.full(k, dur))
    steps = np.concatenate(rows)
    dur = np.concatenate(durs)
    frames = P.pack_segments(0, steps, dur, SegFlags.CHAIN)
    wire = sum(len(encode(f, i & 0xFF)) for i, f in enumerate(frames))
    nominal = sum(9 + 15 * f.count for f in frames)
    overhead = wire / nominal - 1
    assert overhead < 0.01, overhead
    assert wire / len(steps) < 17.25 * 1.01 + 0.1


def test_bresenham_reference_schedule() -> None:
    delta = np.array([7, -3, 0, 10, -10, 1])
    n = 10
    pos = P.bresenham_offsets(delta, np.arange(n + 1))
    assert pos[0].tolist() == [0] * 6 and pos[-1].tolist() == delta.tolist()
    steps = np.abs(np.diff(pos, axis=0))
    assert steps.max() <= 1  # at most one step per joint per tick
    assert steps[:, 3].min() == 1  # the leading joints step on every tick
    assert (np.diff(pos[:, 0]) >= 0).all() and (np.diff(pos[:, 1]) <= 0).all()
    # the accumulator form of section 8.2
    acc = np.full(6, n // 2)
    p = np.zeros(6, dtype=np.int64)
    for i in range(1, n + 1):
        acc += np.abs(delta)
        s = acc >= n
        acc[s] -= n
        p[s] += np.sign(delta[s])
        assert p.tolist() == pos[i].tolist()
    assert P.bresenham_offsets(np.zeros(6), [0]).tolist() == [[0] * 6]
    with pytest.raises(ValueError):
        P.bresenham_offsets(delta, [11])


# --------------------------------------------------------------------------------------------
# the board's reference checks and the flow-control helpers


def test_validate_segments() -> None:
    mx = [15110, 7198, 7984, 14056, 4560, 6320]
    rate = [2500, 2430, 2798, 3205, 2463, 2401]
    here = [500, 500, 7484, 500, 500, 5820]
    edge = [150, 500, 7484, 500, 500, 6200]

    def check(steps, dur, flags=0, start=here):
        rec = P.segment_records(np.atleast_2d(steps), dur, flags, check=False)
        return P.validate_segments(rec, start, mx, rate)

    code, detail, end = check([[12, -8, -40, 0, 0, 0], [0, 0, -30, 0, 0, 0]], [20000, 60000])
    assert (code, detail) == (Code.OK, 0) and end.tolist() == [512, 492, 7414, 500, 500, 5820]
    assert check([[0] * 6, [0] * 6], [10, 0])[:2] == (Code.BAD_ARGUMENT, 0x1F)
    assert check([[0] * 6], 10, 4)[:2] == (Code.BAD_ARGUMENT, 0x0F)
    # 2500 steps/s on J1 exactly is allowed, one step more is too fast
    assert check([[25, 0, 0, 0, 0, 0]], 10000)[0] is Code.OK
    assert check([[0] * 6, [0, 0, 0, 0, 0, 0], [0, 0, 0, 0, 26, 0]], 10000)[:2] == (
        Code.TOO_FAST,
        0x24,
    )
    code, _, end = check([[-150, 0, 0, 0, 0, 120]], 65535, start=edge)
    assert code is Code.OK and end.tolist() == [0, 500, 7484, 500, 500, 6320]
    assert check([[0, 0, 0, 0, 0, 121]], 65535, start=edge)[:2] == (Code.SOFT_LIMIT, 0x05)
    assert check([[-151, 0, 0, 0, 0, 0]], 65535, start=edge)[:2] == (Code.SOFT_LIMIT, 0x00)
    two = check([[-100, 0, 0, 0, 0, 0], [-51, 0, 0, 0, 0, 0]], 65535, start=edge)
    assert two[:2] == (Code.SOFT_LIMIT, 0x10) and two[2].tolist() == [50, *edge[1:]]
    # a large delta does not overflow the rate check (it is done in 64 bits)
    assert check([[32767, 0, 0, 0, 0, 0]], 1)[:2] == (Code.TOO_FAST, 0)


def test_validate_config_part() -> None:
    parts = EXAMPLE_CONFIG.parts()
    for i, p in enumerate(parts):
        assert P.validate_config_part(i, p, 20000) == (Code.OK, 0)
    assert P.validate_config_part(7, parts[0], 20000) == (Code.BAD_ARGUMENT, 0)
    j = EXAMPLE_CONFIG.joints[0]

    def joint(**kw):
        return P.validate_config_part(0, P.JointConfig(**{**j.__dict__, **kw}).to_bytes(), 20000)

    assert joint(max_steps=0) == (Code.BAD_ARGUMENT, 1)
    assert joint(max_rate=20001) == (Code.BAD_ARGUMENT, 9)
    assert joint(home_fast_rate=2501) == (Code.BAD_ARGUMENT, 11)
    assert joint(home_slow_rate=0) == (Code.BAD_ARGUMENT, 13)
    assert joint(home_backoff=0) == (Code.BAD_ARGUMENT, 15)
    assert joint(home_max_travel=0) == (Code.BAD_ARGUMENT, 17)
    assert joint(flags=0x08) == (Code.BAD_ARGUMENT, 21)
    g = bytearray(parts[6])
    assert P.validate_config_part(6, bytes([0x10]) + bytes(g[1:]), 1) == (Code.BAD_ARGUMENT, 1)
    assert P.validate_config_part(6, bytes(g[:1]) + b"\x00" + bytes(g[2:]), 1) == (
        Code.BAD_ARGUMENT,
        2,
    )
    g[20] = 1
    assert P.validate_config_part(6, bytes(g), 1) == (Code.BAD_ARGUMENT, 21)


def test_config_from_the_ar3_model() -> None:
    from aracmm.config import load_model

    model = load_model(Path(__file__).resolve().parent.parent / "configs" / "ar3.toml")
    cfg = P.BoardConfig.from_model(model)
    for joint, jc in zip(model.joints, cfg.joints, strict=True):
        assert jc.max_steps == joint.steps_over_range
        assert jc.home_to_max == (joint.home == "max")
        assert jc.home_steps == (joint.steps_over_range if joint.home == "max" else 0)
        assert jc.max_rate >= joint.max_speed_deg_s * joint.steps_per_deg
        assert jc.home_slow_rate <= jc.home_fast_rate <= jc.max_rate
        assert jc.home_backoff == 500 and jc.home_max_travel > jc.max_steps
    for i, p in enumerate(cfg.parts()):
        assert P.validate_config_part(i, p, 20000) == (Code.OK, 0)
    assert P.config_hash(cfg) == cfg.hash() == P.crc32(cfg.blob())
    inverted = P.BoardConfig.from_model(model, invert_dir=(True,) + (False,) * 5)
    assert inverted.joints[0].flags & P.JointFlags.INVERT_DIR and inverted.hash() != cfg.hash()
    with pytest.raises(ValueError):
        P.config_hash(b"short")


def test_classify_seq() -> None:
    assert P.classify_seq(10, 10) is P.SeqClass.NEW
    assert P.classify_seq(10, 9) is P.SeqClass.DUPLICATE
    assert P.classify_seq(10, 250) is P.SeqClass.DUPLICATE  # 16 back, across the wrap
    assert P.classify_seq(10, 249) is P.SeqClass.AHEAD
    assert P.classify_seq(10, 11) is P.SeqClass.AHEAD
    assert P.classify_seq(0, 255) is P.SeqClass.DUPLICATE
    counts = [P.classify_seq(77, s) for s in range(256)]
    assert counts.count(P.SeqClass.DUPLICATE) == P.DEDUP_WINDOW
    assert counts.count(P.SeqClass.NEW) == 1


def test_bytes_in_flight() -> None:
    assert P.bytes_in_flight(100, 40) == 60
    assert P.bytes_in_flight(10, 65530) == 16  # across the wrap
    assert P.bytes_in_flight(40, 100) == 0  # the board saw more than was sent: clamp
    assert P.bytes_in_flight(5, 5) == 0


# --------------------------------------------------------------------------------------------
# codes and errors


def test_code_table() -> None:
    assert set(P.CODE_INFO) == set(Code)
    for c in Code:
        kind, msg = P.CODE_INFO[c]
        assert c.kind is kind and c.message == msg and msg and "\n" not in msg
        assert c.is_halt == (kind in (CodeKind.HALT, CodeKind.ALARM))
        assert (0x01 <= c <= 0x0F) == (kind is CodeKind.LINK)
        assert (0x10 <= c <= 0x3F) == (kind is CodeKind.COMMAND)
        assert (0x40 <= c) == c.is_halt
    required = [
        Code.PROBE_ALREADY_TRIGGERED,
        Code.PROBE_NO_CONTACT,
        Code.PROBE_UNEXPECTED,
        Code.LIMIT_HIT,
        Code.QUEUE_FULL,
        Code.BAD_CRC,
        Code.BAD_FRAME,
        Code.UNKNOWN_COMMAND,
        Code.BAD_ARGUMENT,
        Code.NOT_HOMED,
        Code.MOTORS_DISABLED,
        Code.ESTOP,
        Code.CONFIG_MISMATCH,
    ]
    assert len(set(required)) == len(required)


def test_one_exception_class_per_code() -> None:
    assert set(E.ERROR_CLASSES) == set(Code) - {Code.OK}
    assert len(set(E.ERROR_CLASSES.values())) == len(E.ERROR_CLASSES)
    for code, cls in E.ERROR_CLASSES.items():
        assert cls.code is code
        assert issubclass(cls, E.BASE_FOR_KIND[code.kind])
        assert issubclass(cls, E.BoardError) and issubclass(cls, AracmmError)
        err = E.error_for(code, 0x21, "probing point 3", segment_index=7, steps=LATCHED)
        assert type(err) is cls
        text = str(err)
        assert "\n" not in text and code.message in text and code.name in text
        assert text.startswith("probing point 3: ") and "segment 7" in text
        assert err.code is code and err.detail == 0x21 and err.steps == LATCHED
    for cls in (E.LinkTimeoutError, E.LinkLostError, E.BoardResetError, E.ProtocolMismatchError):
        assert issubclass(cls, E.LinkError) and issubclass(cls, AracmmError)
    assert issubclass(E.ProtocolVersionError, E.ProtocolMismatchError)
    assert issubclass(E.ProbeNoContactError, E.ProbeError)


def test_error_details_in_words() -> None:
    assert "J3" in str(E.error_for(Code.LIMIT_HIT, 2))
    assert "segment 1 of the frame, J5" in str(E.error_for(Code.TOO_FAST, 0x14))
    assert "duration or flags" in str(
        E.error_for(Code.BAD_ARGUMENT, 0x2F, command=MsgType.SEGMENTS)
    )
    assert "payload byte 9" in str(E.error_for(Code.BAD_ARGUMENT, 9, command=MsgType.CONFIG))
    assert "J2, fast approach" in str(E.error_for(Code.HOMING_FAILED, 0x21))
    assert "J1, J6" in str(E.error_for(Code.NOT_HOMED, 0x21))
    assert "undefined board code 0x77" in str(E.error_for(0x77))
    assert isinstance(E.error_for(0x77), E.FirmwareInternalError)
    with pytest.raises(ValueError):
        E.error_for(Code.OK)
    with pytest.raises(E.ProbeNoContactError):
        raise E.error_for(Code.PROBE_NO_CONTACT)


def test_int_ranges_are_the_struct_types() -> None:
    """Each wire integer type's range is exactly what struct packs (little-endian, standard
    sizes): its ends pack, one past them does not."""
    import struct

    assert set(P.INT_RANGES) == {"B", "H", "I", "h", "i"}
    for code, (lo, hi) in P.INT_RANGES.items():
        for v in (lo, hi):
            assert struct.unpack("<" + code, struct.pack("<" + code, v))[0] == v
        for v in (lo - 1, hi + 1):
            with pytest.raises(struct.error):
                struct.pack("<" + code, v)
