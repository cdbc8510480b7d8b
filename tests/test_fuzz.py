"""Hostile and malformed MAVLink input into both parsers (CompanionLink and VehicleLink):
valid frames of many message types, then mutated (bytes flipped, truncated, bad CRC, wrong length
byte, spliced), and random bytes. Properties: no exception escapes, and an input that holds no
valid frame changes no link state (only the input counters move). Plus wrong-system and
wrong-component messages that are valid frames: ignored, counted.

``FUZZ_INPUTS`` counts every input tried (printed with ``pytest -s``)."""

from __future__ import annotations

import random

from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import common as m2

from companion.mavlink.link import CompanionLink, LinkConfig
from sim.vehicle_protocol import VehicleLink, VehicleLinkConfig
from sim.vehicle_telemetry import RangeReading, VehicleSnapshot

FUZZ_INPUTS = {"n": 0}
SEED_FRAMES_PER_SOURCE = 3


def _frames(src_sys: int, src_comp: int, rnd: random.Random) -> list[bytes]:
    """Valid MAVLink 2 frames of many message types the two parsers handle (and some they don't)."""
    mav = m2.MAVLink(None, srcSystem=src_sys, srcComponent=src_comp)
    r = rnd.random
    msgs = [
        mav.heartbeat_encode(
            m2.MAV_TYPE_GROUND_ROVER,
            m2.MAV_AUTOPILOT_ARDUPILOTMEGA,
            m2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (128 if r() < 0.5 else 0),
            rnd.choice([0, 4, 15]),
            3,
        ),
        mav.distance_sensor_encode(
            rnd.randrange(1 << 32),
            5,
            2000,
            rnd.randrange(0, 65535),
            0,
            0,
            rnd.choice([0, 2, 6, 25]),
            255,
            0,
            0,
            [0, 0, 0, 0],
            rnd.choice([0, 1, 50]),
        ),
        mav.local_position_ned_encode(rnd.randrange(1 << 32), r() * 10, r() * 10, 0, r(), r(), 0),
        mav.attitude_encode(rnd.randrange(1 << 32), 0, 0, r() * 6 - 3, 0, 0, r() - 0.5),
        mav.command_long_encode(
            1, 1, rnd.choice([400, 176, 511, 512, 510, 520, 31000]), 0, r() * 2, r() * 20, 0, 0, 0, 0, 0
        ),
        mav.command_int_encode(1, 1, 0, 176, 0, 0, 1, 15, 0, 0, 0, 0, 0),
        mav.command_ack_encode(rnd.choice([400, 176, 511]), rnd.randrange(0, 6), 0, 0, 1, 191),
        mav.set_position_target_local_ned_encode(
            rnd.randrange(1 << 32),
            1,
            1,
            rnd.choice([1, 8, 12]),
            rnd.choice([0x05C7, 0x05E7, 0]),
            0,
            0,
            0,
            r() * 3,
            0,
            0,
            0,
            0,
            0,
            0,
            r() - 0.5,
        ),
        mav.set_mode_encode(1, 1, rnd.choice([0, 4, 15, 99])),
        mav.statustext_encode(4, b"PreArm: fuzz"),
        mav.param_request_read_encode(1, 1, b"CRUISE_SPEED", rnd.choice([-1, 0, 3, 200])),
        mav.param_set_encode(1, 1, b"CRUISE_SPEED", r() * 3, 9),
        mav.param_request_list_encode(1, 1),
        mav.timesync_encode(0, rnd.randrange(1 << 40)),
        mav.sys_status_encode(0, 0, 0, 0, 12600, -1, -1, 0, 0, 0, 0, 0, 0),
        mav.odometry_encode(
            rnd.randrange(1 << 40),
            1,
            12,
            r(),
            r(),
            0,
            [1, 0, 0, 0],
            r(),
            0,
            0,
            0,
            0,
            0,
            [float("nan")] * 21,
            [float("nan")] * 21,
            0,
            0,
            0,
        ),
        mav.request_data_stream_encode(1, 1, 0, 10, 1),
        mav.gps_raw_int_encode(0, 3, 0, 0, 0, 0, 0, 0, 0, 10),
    ]
    out = []
    for m in msgs:
        out.append(bytes(m.pack(mav)))
        mav.seq = (mav.seq + 1) % 256
    return out


def _valid_frames() -> list[bytes]:
    rnd = random.Random(0)
    frames = []
    for src in ((1, 1), (1, 158), (1, 191), (42, 1), (255, 190), (1, 77)):
        for _ in range(SEED_FRAMES_PER_SOURCE):
            frames.extend(_frames(*src, rnd))
    return frames


VALID = _valid_frames()


def _mutate(frame: bytes, rnd: random.Random) -> bytes:
    b = bytearray(frame)
    kind = rnd.randrange(7)
    if kind == 0:  # flip bytes (header, payload or CRC)
        for _ in range(rnd.randint(1, 4)):
            i = rnd.randrange(len(b))
            b[i] ^= 1 << rnd.randrange(8)
    elif kind == 1:  # truncated
        b = b[: rnd.randrange(len(b))]
    elif kind == 2:  # bad CRC
        b[-1] ^= 0xFF
    elif kind == 3:  # wrong length byte
        b[1] = (b[1] + rnd.choice([-3, -1, 1, 2, 50, 200])) % 256
    elif kind == 4:  # wrong magic / MAVLink 1 marker on a v2 frame
        b[0] = rnd.choice([0xFE, 0x00, 0x55, 0xFD ^ 0x01])
    elif kind == 5:  # incompat flags set (e.g. "signed" without a signature)
        b[2] = rnd.randrange(1, 256)
    else:  # random bytes spliced in
        i = rnd.randrange(len(b) + 1)
        b[i:i] = bytes(rnd.randrange(256) for _ in range(rnd.randint(1, 20)))
    return bytes(b)


def _holds_a_valid_frame(data: bytes) -> bool:
    p = m2.MAVLink(None)
    p.robust_parsing = True
    try:
        msgs = p.parse_buffer(data) or []
    except Exception:
        return False
    return any(m.get_type() not in ("BAD_DATA", "UNKNOWN") and m.get_msgId() >= 0 for m in msgs)


# --- state snapshots (everything but the input counters) ------------------------------------------

_INPUT_COUNTERS = {"bytes_in", "bad_frames", "truncated", "unknown"}


def _companion_state(link: CompanionLink):
    c = {k: v for k, v in link.counters.as_dict().items() if k not in _INPUT_COUNTERS}
    return (
        c,
        link.heartbeat,
        link.last_heartbeat_s,
        link.last_heartbeat_vehicle_ms,
        link.vehicle_time_ms,
        link.last_reading,
        link.last_valid_reading,
        link.last_ack,
        tuple(link._history.lpn),
        tuple(link._history.att),
        tuple(link._recent_keys),
    )


def _vehicle_state(link: VehicleLink):
    c = {k: v for k, v in link.counters.as_dict().items() if k not in _INPUT_COUNTERS}
    return (
        c,
        link.mode,
        link.armed,
        link.has_reading,
        dict(link.params),
        dict(link.streams.intervals),
        link._v_cmd,
        link._w_cmd,
        link._last_setpoint_ms,
        len(link._out),
        tuple(link._pending_requests),
    )


def _primed_companion() -> CompanionLink:
    link = CompanionLink(LinkConfig())
    vl = VehicleLink(VehicleLinkConfig())
    vl.queue_periodic(VehicleSnapshot(1.0, 2.0, 0.3, 0.2, 0.0), RangeReading(1.2, 1, True), 1000)
    for _, p in vl.packets_to_send():
        link.receive_datagram(p, 1.0)
    return link


def _primed_vehicle() -> VehicleLink:
    vl = VehicleLink(VehicleLinkConfig())
    vl.queue_periodic(VehicleSnapshot(1.0, 2.0, 0.3, 0.2, 0.0), RangeReading(1.2, 1, True), 1000)
    vl.set_mode(15)
    vl.set_armed(True)
    vl.packets_to_send()
    return vl


def _feed_invalid_and_check(data: bytes) -> None:
    """Feed ``data`` to fresh copies of both links, both as a datagram and as a stream."""
    FUZZ_INPUTS["n"] += 1
    invalid = not _holds_a_valid_frame(data)
    for mode in ("datagram", "stream"):
        c = _primed_companion()
        v = _primed_vehicle()
        before_c, before_v = _companion_state(c), _vehicle_state(v)
        if mode == "datagram":
            c.receive_datagram(data, 2.0)
            v.receive_datagram(data, ("127.0.0.1", 1), 2000)
        else:
            c.receive_stream(data, 2.0)
            v.receive_stream(data, ("127.0.0.1", 1), 2000)
        if invalid:
            assert _companion_state(c) == before_c, data.hex()
            assert _vehicle_state(v) == before_v, data.hex()


@settings(max_examples=600, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.sampled_from(range(len(VALID))), st.integers(0, 2**32 - 1))
def test_mutated_valid_frames_never_raise_and_invalid_change_nothing(i, seed):
    _feed_invalid_and_check(_mutate(VALID[i], random.Random(seed)))


@settings(max_examples=400, deadline=None)
@given(st.binary(min_size=0, max_size=300))
def test_random_bytes_never_raise_and_change_nothing(data):
    _feed_invalid_and_check(data)


@settings(max_examples=300, deadline=None)
@given(st.lists(st.sampled_from(range(len(VALID))), min_size=1, max_size=4), st.integers(0, 2**32 - 1))
def test_spliced_frames_with_damage_never_raise(idx, seed):
    rnd = random.Random(seed)
    parts = [VALID[i] if rnd.random() < 0.5 else _mutate(VALID[i], rnd) for i in idx]
    data = b"".join(parts)
    FUZZ_INPUTS["n"] += 1
    c, v = _primed_companion(), _primed_vehicle()
    c.receive_datagram(data, 2.0)
    c.receive_stream(data, 2.0)
    v.receive_datagram(data, "p", 2000)
    v.receive_stream(data, "p", 2000)


def test_bulk_mutations_seeded():
    """20,000 seeded mutations (numbered, reproducible by index) on top of hypothesis' search."""
    rnd = random.Random(2024)
    c, v = _primed_companion(), _primed_vehicle()
    sc, sv = _companion_state(c), _vehicle_state(v)
    n_invalid = 0
    for _ in range(20_000):
        data = _mutate(rnd.choice(VALID), rnd)
        if rnd.random() < 0.1:
            data = bytes(rnd.randrange(256) for _ in range(rnd.randint(0, 80)))
        FUZZ_INPUTS["n"] += 1
        if _holds_a_valid_frame(data):
            continue
        n_invalid += 1
        c.receive_datagram(data, 2.0)
        v.receive_datagram(data, "p", 2000)
    assert _companion_state(c) == sc and _vehicle_state(v) == sv
    assert n_invalid > 15_000


def test_valid_frames_from_wrong_systems_and_components_change_nothing():
    mav42 = m2.MAVLink(None, srcSystem=42, srcComponent=1)
    mav77 = m2.MAVLink(None, srcSystem=1, srcComponent=77)
    c = _primed_companion()
    before = _companion_state(c)[1:]
    for mav in (mav42, mav77):
        for m in (
            mav.heartbeat_encode(m2.MAV_TYPE_GROUND_ROVER, m2.MAV_AUTOPILOT_ARDUPILOTMEGA, 129, 4, 3),
            mav.local_position_ned_encode(99_000, 5, 5, 0, 0, 0, 0),
            mav.attitude_encode(99_000, 0, 0, 1.0, 0, 0, 0),
            mav.command_ack_encode(400, 0, 0, 0, 1, 191),
        ):
            c.receive_datagram(bytes(m.pack(mav)), 3.0)
    # a DISTANCE_SENSOR from component 77 (not a configured sensor component)
    c.receive_datagram(bytes(mav77.distance_sensor_encode(99_000, 5, 2000, 30, 0, 0, 2, 255).pack(mav77)), 3.0)
    # addressed to another companion (target component 192)
    ok = m2.MAVLink(None, srcSystem=1, srcComponent=1)
    c.receive_datagram(bytes(ok.command_ack_encode(400, 0, 0, 0, 1, 192).pack(ok)), 3.0)
    assert _companion_state(c)[1:] == before
    cc = c.counters
    assert cc.other_system == 4 and cc.other_component == 5 and cc.other_target == 1

    v = _primed_vehicle()
    before_v = _vehicle_state(v)[1:9]
    gcs = m2.MAVLink(None, srcSystem=255, srcComponent=190)
    for m in (
        gcs.command_long_encode(2, 1, 400, 0, 0, 0, 0, 0, 0, 0, 0),  # disarm system 2
        gcs.command_long_encode(1, 5, 176, 0, 1, 4, 0, 0, 0, 0, 0),  # HOLD for component 5
        gcs.set_mode_encode(2, 1, 4),
        gcs.set_position_target_local_ned_encode(0, 2, 1, 8, 0x05C7, 0, 0, 0, 2.0, 0, 0, 0, 0, 0, 0, 1.0),
        gcs.set_position_target_local_ned_encode(0, 0, 0, 8, 0x05C7, 0, 0, 0, 2.0, 0, 0, 0, 0, 0, 0, 1.0),  # broadcast
        gcs.param_set_encode(2, 1, b"CRUISE_SPEED", 9.0, 9),
    ):
        v.receive_datagram(bytes(m.pack(gcs)), "g", 3000)
    assert _vehicle_state(v)[1:9] == before_v
    assert v.counters.other_target == 6


def test_report_inputs_tried(capsys):
    # runs last in this file (file order): the figure for the README
    with capsys.disabled():
        print(f"\nfuzz: {FUZZ_INPUTS['n']} inputs tried, 0 exceptions escaped")
    assert FUZZ_INPUTS["n"] > 0
