"""The MAVLink 1 and 2 frame layout, read without decoding: where each frame of a byte string
ends, and what a frame's header says.

One reader for every place that looks at frames without pymavlink's codec: the telemetry's
``mavlink/in`` and ``mavlink/out`` records, the transport that sends one datagram per frame, the
wire tap and the fault injector that pick frames by message id, and the vehicle's count of refused
signed frames. No CRC is checked and nothing is decoded here (that is pymavlink's ``parse_buffer``):
a header read here is what the bytes say, not a verified message.

Layout (MAVLink 1: magic 0xFE; MAVLink 2: magic 0xFD)::

    v1: magic len seq sysid compid msgid                      payload[len] crc[2]
    v2: magic len incompat compat seq sysid compid msgid[3]   payload[len] crc[2] (signature[13])

A MAVLink 2 frame is signed when bit 0 of its incompat flags is set; the 13-byte signature then
follows the CRC.
"""

from __future__ import annotations

from typing import Any, NamedTuple

MAGIC_V1 = 0xFE
MAGIC_V2 = 0xFD
HEADER_LEN_V1 = 6  # magic .. msgid
HEADER_LEN_V2 = 10
CRC_LEN = 2
SIGNATURE_LEN = 13
INCOMPAT_SIGNED = 0x01


class FrameHeader(NamedTuple):
    """The header of one MAVLink frame, as the bytes give it."""

    version: int  # 1 or 2
    msgid: int
    sysid: int
    compid: int
    seq: int
    length: int  # payload length the header declares (MAVLink 2 truncates trailing zeros)
    signed: bool  # MAVLink 2 with the signature flag; always False for MAVLink 1
    frame_len: int  # bytes of the whole frame the header announces (header, payload, CRC, signature)
    payload: bytes  # the payload bytes present (fewer than ``length`` when the frame is cut short)
    complete: bool  # the bytes read hold the whole frame the header announces


def frame_length(data: bytes | bytearray | memoryview, offset: int = 0) -> int | None:
    """Length in bytes of the frame that starts at ``data[offset]``, from its first bytes alone (2
    for MAVLink 1, 3 for MAVLink 2); None when no frame starts there or too few bytes are left."""
    n = len(data) - offset
    if n < 1:
        return None
    magic = data[offset]
    if magic == MAGIC_V2 and n >= 3:
        return HEADER_LEN_V2 + data[offset + 1] + CRC_LEN + (SIGNATURE_LEN if data[offset + 2] & INCOMPAT_SIGNED else 0)
    if magic == MAGIC_V1 and n >= 2:
        return HEADER_LEN_V1 + data[offset + 1] + CRC_LEN
    return None


def read_header(data: bytes | bytearray | memoryview) -> FrameHeader | None:
    """The header of the frame at the start of ``data``; None when ``data`` does not start with a
    magic byte or holds fewer bytes than its header. The frame may be cut short (``complete``
    False); bytes after the frame are ignored."""
    n = len(data)
    if n >= HEADER_LEN_V2 and data[0] == MAGIC_V2:
        length = data[1]
        signed = bool(data[2] & INCOMPAT_SIGNED)
        frame_len = HEADER_LEN_V2 + length + CRC_LEN + (SIGNATURE_LEN if signed else 0)
        return FrameHeader(
            2,
            data[7] | (data[8] << 8) | (data[9] << 16),
            data[5],
            data[6],
            data[4],
            length,
            signed,
            frame_len,
            bytes(data[HEADER_LEN_V2 : HEADER_LEN_V2 + length]),
            n >= frame_len,
        )
    if n >= HEADER_LEN_V1 and data[0] == MAGIC_V1:
        length = data[1]
        frame_len = HEADER_LEN_V1 + length + CRC_LEN
        return FrameHeader(
            1,
            data[5],
            data[3],
            data[4],
            data[2],
            length,
            False,
            frame_len,
            bytes(data[HEADER_LEN_V1 : HEADER_LEN_V1 + length]),
            n >= frame_len,
        )
    return None


def split_frames(data: bytes | bytearray | memoryview) -> list[bytes]:
    """Split concatenated MAVLink 1/2 frames into one ``bytes`` per frame, by the lengths their
    headers announce. Where no frame starts (garbage, or a last frame too short to give its length)
    the rest is one last piece, and a last frame cut short is returned as it is: nothing is lost and
    nothing is resynchronised (that is the parser's job)."""
    out: list[bytes] = []
    i, n = 0, len(data)
    while i < n:
        length = frame_length(data, i)
        if length is None:
            out.append(bytes(data[i:]))
            break
        out.append(bytes(data[i : i + length]))
        i += length
    return out


def discard_partial_frame(parser: Any) -> None:
    """Drop what a pymavlink ``MAVLink`` parser holds of an unfinished frame (the end of a
    datagram, or bytes it choked on), keeping the rest of its state (signing, counters): the next
    bytes are read as the start of a new frame."""
    parser.buf = bytearray()
    parser.buf_index = 0
    parser.expected_length = HEADER_LEN_V1 + CRC_LEN
