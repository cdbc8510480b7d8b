"""protocols.mavlink_frames, the one reader of MAVLink frame headers, against pymavlink's own
packing and parsing: MAVLink 1 and 2 frames, signed and unsigned, one-byte and three-byte message
ids, run together, cut short and behind garbage."""

from __future__ import annotations

import struct

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v10 import common as m1
from pymavlink.dialects.v20 import common as m2

from protocols import mavlink_frames as F

KEY = bytes(range(32))


def _sender(version: int, sysid: int, compid: int, seq: int = 0, signed: bool = False, link_id: int = 0):
    mav = (m2 if version == 2 else m1).MAVLink(None, srcSystem=sysid, srcComponent=compid)
    mav.seq = seq
    if signed:
        mav.signing.secret_key = KEY
        mav.signing.link_id = link_id
        mav.signing.timestamp = 1_000_000
        mav.signing.sign_outgoing = True
    return mav


def _messages(mav, tbm: int) -> list:
    """A few messages of different lengths; in MAVLink 2, ODOMETRY's id (331) needs all three id
    bytes and a zero-ended payload is truncated on the wire."""
    out = [
        mav.heartbeat_encode(10, 3, 129, 15, 4, 3),
        mav.distance_sensor_encode(tbm, 5, 2000, 137, 0, 0, 2, 0),
        mav.statustext_encode(6, b"PreArm: Rangefinder: no reading yet"),
        mav.attitude_encode(tbm, 0.0, 0.0, 1.25, 0.0, 0.0, -0.5),
    ]
    if isinstance(mav, m2.MAVLink):
        out.append(mav.set_position_target_local_ned_encode(tbm, 1, 1, 8, 0x05C7, 0, 0, 0, 0.4, 0, 0, 0, 0, 0, 0, 0.25))
        out.append(
            mav.odometry_encode(tbm * 1000, 1, 12, 1.0, 2.0, 0.0, [1, 0, 0, 0], 0.5, 0, 0, 0, 0, 0, [0] * 21, [0] * 21)
        )
        out.append(mav.distance_sensor_encode(0, 0, 0, 0, 0, 0, 0, 0))  # all zeros: payload truncated to 1 byte
    return out


def _pack(mav, msg) -> bytes:
    data = bytes(msg.pack(mav))
    mav.seq = (mav.seq + 1) % 256
    return data


def _parse(data: bytes, signed: bool = False) -> list:
    p = m2.MAVLink(None)
    p.robust_parsing = True
    if signed:
        p.signing.secret_key = KEY
    return [m for m in p.parse_buffer(data) or [] if m.get_type() not in ("BAD_DATA", "UNKNOWN")]


CASES = [(1, False), (2, False), (2, True)]


@pytest.mark.parametrize("version, signed", CASES)
def test_each_header_field_is_what_pymavlink_packed_and_parses(version, signed):
    mav = _sender(version, 42, 158, seq=250, signed=signed, link_id=7)
    for msg in _messages(mav, 123456):
        data = _pack(mav, msg)
        (parsed,) = _parse(data, signed)
        head = parsed.get_header()
        h = F.read_header(data)
        assert h is not None
        assert h.version == version
        assert h.msgid == parsed.get_msgId() == msg.get_msgId()
        assert (h.sysid, h.compid, h.seq) == (head.srcSystem, head.srcComponent, head.seq) == (42, 158, head.seq)
        assert h.length == head.mlen
        assert h.signed is bool(parsed.get_signed()) is signed
        assert h.frame_len == len(data) == F.frame_length(data)
        assert h.complete and len(h.payload) == h.length
        if parsed.get_type() in ("DISTANCE_SENSOR", "ATTITUDE", "SET_POSITION_TARGET_LOCAL_NED"):
            # the payload as read here decodes to pymavlink's field (time_boot_ms leads these messages;
            # MAVLink 2 drops trailing zeros, so pad before unpacking, as the wire tap does)
            assert struct.unpack_from("<I", h.payload.ljust(4, b"\0"))[0] == parsed.time_boot_ms


def test_the_sequence_number_wraps_as_pymavlink_counts_it():
    mav = _sender(2, 1, 1, seq=254)
    seqs = [F.read_header(_pack(mav, mav.heartbeat_encode(10, 3, 0, 0, 4, 3))).seq for _ in range(4)]
    assert seqs == [254, 255, 0, 1]


@settings(max_examples=150, deadline=None)
@given(
    st.lists(
        st.tuples(
            st.sampled_from(CASES),
            st.integers(1, 255),
            st.integers(0, 255),
            st.integers(0, 255),
            st.integers(0, 2**32 - 1),
            st.integers(0, 6),
        ),
        min_size=1,
        max_size=12,
    )
)
def test_split_frames_returns_exactly_the_frames_pymavlink_packed(specs):
    frames, signs = [], []
    for (version, signed), sysid, compid, seq, tbm, which in specs:
        mav = _sender(version, sysid, compid, seq=seq, signed=signed)
        msgs = _messages(mav, tbm)
        frames.append(_pack(mav, msgs[which % len(msgs)]))
        signs.append(signed)
    data = b"".join(frames)
    assert F.split_frames(data) == frames
    for frame, signed in zip(frames, signs):
        (parsed,) = _parse(frame, signed)
        h = F.read_header(frame)
        assert h is not None and h.complete and h.signed is signed
        assert (h.msgid, h.sysid, h.compid, h.seq) == (
            parsed.get_msgId(),
            parsed.get_srcSystem(),
            parsed.get_srcComponent(),
            parsed.get_seq(),
        )


@pytest.mark.parametrize("version, signed", CASES)
def test_a_frame_cut_short(version, signed):
    mav = _sender(version, 3, 1, signed=signed)
    data = _pack(mav, mav.distance_sensor_encode(777, 5, 2000, 150, 0, 0, 6, 0))
    head_len = F.HEADER_LEN_V2 if version == 2 else F.HEADER_LEN_V1
    for cut in range(len(data)):
        part = data[:cut]
        h = F.read_header(part)
        if cut < head_len:
            assert h is None
        else:
            assert h is not None and h.msgid == 132 and h.frame_len == len(data) and not h.complete
        # pymavlink finds no message in it either, and the splitter keeps the piece as it is
        assert _parse(part, signed) == []
        assert F.split_frames(part) == ([part] if part else [])
        whole = _pack(mav, mav.heartbeat_encode(10, 3, 0, 0, 4, 3))
        assert F.split_frames(whole + part) == [whole] + ([part] if part else [])


def test_garbage_before_a_frame_is_not_a_header_and_the_rest_stays_one_piece():
    mav = _sender(2, 1, 1)
    frame = _pack(mav, mav.heartbeat_encode(10, 3, 0, 0, 4, 3))
    for junk in (b"\x00", b"\x55\xaa", b"hello", bytes([0xFD ^ 0x01])):
        data = junk + frame
        assert F.read_header(data) is None and F.frame_length(data) is None
        assert F.split_frames(data) == [data]
        assert F.split_frames(frame + data) == [frame, data]
        # pymavlink skips the junk and still finds the frame: resynchronising is the parser's job
        assert [m.get_type() for m in _parse(data)] == ["HEARTBEAT"]
    assert F.read_header(b"") is None and F.split_frames(b"") == []


def test_discard_partial_frame_lets_the_parser_start_afresh():
    mav = _sender(2, 1, 1)
    first = _pack(mav, mav.distance_sensor_encode(100, 5, 2000, 150, 0, 0, 6, 0))
    second = _pack(mav, mav.distance_sensor_encode(200, 5, 2000, 160, 0, 0, 6, 0))
    p = m2.MAVLink(None)
    p.robust_parsing = True
    assert p.parse_buffer(first[:9]) is None and p.buf_len() == 9
    F.discard_partial_frame(p)
    assert p.buf_len() == 0
    msgs = p.parse_buffer(second) or []
    assert [(m.get_type(), m.time_boot_ms) for m in msgs] == [("DISTANCE_SENSOR", 200)]
    # without it the half frame swallows the start of the next one
    q = m2.MAVLink(None)
    q.robust_parsing = True
    q.parse_buffer(first[:9])
    assert [m.get_type() for m in q.parse_buffer(second) or [] if m.get_type() == "DISTANCE_SENSOR"] == []
