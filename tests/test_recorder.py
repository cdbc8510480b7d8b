"""MCAP recording: round trip with counts, schemas in the file, crash safety (SIGKILL and
truncation at any byte), and the failure policy (unwritable directory, disk full mid-run)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
from test_telemetry import OBSTACLE, all_topic_messages, make_step, make_truth

from companion.telemetry import logreader, recorder
from companion.telemetry import messages as tel
from protocols import topics as T

ROOT = Path(__file__).resolve().parents[1]
FRAME_IN = bytes.fromhex("fd0900000001010000000000000000000000000000")
FRAME_OUT = bytes.fromhex("fd0d0000050101540000") + bytes(13) + b"\x12\x34"


def record_run(path: Path, steps: int = 120, **kwargs) -> dict[str, int]:
    """Record ``steps`` 10 Hz steps plus MAVLink frames both ways; returns the expected counts."""
    expected: dict[str, int] = {}
    with recorder.Recorder(
        path, "v1", {"seed": 42, "config": {"estimator": {"n_particles": 500}}, "command": "test"}, **kwargs
    ) as rec:
        for i in range(steps):
            t_ns = i * 100_000_000
            m, p, r = make_step(i)
            msgs = tel.messages_from_step(
                "v1", t_ns, m, p, r, make_truth(i), obstacle=OBSTACLE if i % 50 == 0 else None
            )
            if i == 0:
                msgs.append(("config", tel.config_message("v1", 0, {"estimator": {"n_particles": 500}}, 42)))
            for topic, msg in msgs:
                assert rec.write(topic, t_ns, T.encode(topic, msg))
                expected[topic] = expected.get(topic, 0) + 1
            rec.write("mavlink/in", t_ns, FRAME_IN)  # raw bytes: wrapped as companion.MavlinkFrame
            rec.write("mavlink/out", t_ns, tel.mavlink_frame_message("out", t_ns, FRAME_OUT))
            expected["mavlink/in"] = expected.get("mavlink/in", 0) + 1
            expected["mavlink/out"] = expected.get("mavlink/out", 0) + 1
    assert rec.failed is None and rec.lost == 0
    assert rec.counts == expected and rec.written == sum(expected.values())
    return expected


def test_round_trip_counts_schemas_metadata_and_frames(tmp_path):
    path = tmp_path / "run.mcap"
    expected = record_run(path)
    got = logreader.read_messages(path)
    assert got.complete and got.error is None
    counts: dict[str, int] = {}
    for m in got.messages:
        counts[m.topic] = counts.get(m.topic, 0) + 1
        assert m.vehicle == "v1" and m.channel == f"/v1/{m.topic}" and m.schema == T.TOPICS[m.topic].schema
        if counts[m.topic] <= 3:  # schema checks are slow on scenes; the builders are tested in full
            T.validate(m.topic, m.decode())
    assert counts == expected
    frames = [m for m in got.messages if m.topic == "mavlink/in"]
    assert tel.frame_bytes(frames[0].decode()) == FRAME_IN and frames[0].decode()["name"] == "HEARTBEAT"
    out = [m.decode() for m in got.messages if m.topic == "mavlink/out"]
    assert tel.frame_bytes(out[0]) == FRAME_OUT and out[0]["msgid"] == 84
    # per-channel sequence numbers and log times as written
    seqs = [m.sequence for m in got.messages if m.topic == "sensor"]
    assert seqs == list(range(len(seqs)))
    sensor = [m.decode() for m in got.messages if m.topic == "sensor"]
    assert [s["t_ns"] for s in sensor] == [m.log_time for m in got.messages if m.topic == "sensor"]
    meta = logreader.info(path)
    assert meta["metadata"]["run"]["seed"] == 42 and meta["metadata"]["run"]["vehicle"] == "v1"
    assert meta["duration_s"] == pytest.approx(11.9)
    assert {k: v["count"] for k, v in meta["topics"].items()} == expected
    # the mcap library's own indexed reader agrees (the summary section is right)
    from mcap.reader import make_reader

    with path.open("rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary.statistics.message_count == sum(expected.values())
        schemas = {s.name: s for s in summary.schemas.values()}
        assert set(schemas) == {t.schema for t in T.TOPICS.values()}
        assert all(s.encoding == "jsonschema" for s in schemas.values())
        assert all(c.message_encoding == "json" for c in summary.channels.values())
        assert {c.compression for c in summary.chunk_indexes} == {recorder.available_compression().replace("none", "")}
        assert len(summary.chunk_indexes) > 1  # chunked


def test_truncation_at_any_point_keeps_every_complete_chunk(tmp_path):
    path = tmp_path / "run.mcap"
    expected = sum(record_run(path, steps=30, chunk_size=16 * 1024).values())
    data = path.read_bytes()
    previous = 0
    cut_path = tmp_path / "cut.mcap"
    for cut in list(range(0, len(data), max(1, len(data) // 29))) + [len(data) - 1, len(data)]:
        cut_path.write_bytes(data[:cut])
        got = logreader.read_messages(cut_path)
        assert got.count >= previous  # more bytes never give fewer messages
        previous = got.count
        for m in got.messages:
            json.loads(m.data)  # whole messages only
        if cut < len(data):
            assert not got.complete
    assert got.complete and got.count == expected


CHILD = textwrap.dedent(
    r"""
    import sys, time
    sys.path.insert(0, sys.argv[2])
    from companion.telemetry import recorder, messages as tel
    from protocols import topics as T
    from test_telemetry import make_step, make_truth
    rec = recorder.Recorder(sys.argv[1], "v1", {"seed": 1}, chunk_seconds=0.05).open()
    committed = -1
    i = 0
    while True:
        m, p, r = make_step(i % 50)
        for topic, msg in tel.messages_from_step("v1", i * 100_000_000, m, p, r, make_truth(i)):
            rec.write(topic, i * 100_000_000, T.encode(topic, msg))
        done = sum(rec.counts.values())  # messages in chunks that reached the file
        if done != committed:
            committed = done
            print(committed, flush=True)
        i += 1
    """
)


def test_sigkill_leaves_a_file_readable_up_to_the_last_completed_chunk(tmp_path):
    path = tmp_path / "killed.mcap"
    script = tmp_path / "child.py"
    script.write_text(CHILD)
    proc = subprocess.Popen(
        [sys.executable, str(script), str(path), str(ROOT / "tests")], stdout=subprocess.PIPE, text=True, cwd=ROOT
    )
    committed = 0
    try:
        for line in proc.stdout:
            committed = int(line)
            if committed >= 2000:
                break
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait(10)
    for line in proc.stdout:  # what it reported between our read and its death
        committed = max(committed, int(line))
    assert committed >= 2000
    got = logreader.read_messages(path)
    assert not got.complete
    assert got.count >= committed  # every message of every completed chunk
    assert got.metadata["run"]["seed"] == "1"
    assert logreader.info(path)["topics"]["sensor"]["count"] >= committed // 12


def test_unwritable_log_dir_sets_failed_and_never_raises(tmp_path):
    blocker = tmp_path / "a_file"
    blocker.write_text("not a directory")
    rec = recorder.Recorder(blocker / "logs" / "run.mcap", "v1", {})
    with rec:
        for topic, msg in all_topic_messages():
            assert rec.write(topic, 0, msg) is False
    assert rec.failed and "Error" in rec.failed
    assert rec.lost == len(all_topic_messages()) and rec.written == 0


@pytest.mark.skipif(not os.path.exists("/dev/full"), reason="needs /dev/full")
def test_disk_full_from_the_start_sets_failed():
    with recorder.Recorder("/dev/full", "v1", {}) as rec:
        assert rec.write("log", 0, tel.log_message(0, 2, "x")) is False
    assert rec.failed and "No space" in rec.failed


def test_disk_full_mid_run_stops_recording_counts_lost_and_keeps_what_was_written(tmp_path, monkeypatch):
    path = tmp_path / "full.mcap"
    rec = recorder.Recorder(path, "v1", {}, chunk_size=8 * 1024).open()
    msgs = [(t, T.encode(t, m)) for t, m in all_topic_messages()]
    n = 0
    while rec.counts == {}:  # until a first chunk is on disk
        for topic, data in msgs:
            rec.write(topic, n, data)
            n += 1
    on_disk = sum(rec.counts.values())

    def full(fd, data):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(recorder.os, "write", full)
    accepted = 0
    for k in range(2000):
        topic, data = msgs[k % len(msgs)]
        accepted += rec.write(topic, n + k, data)
    rec.close()
    assert rec.failed and "No space" in rec.failed
    assert rec.written + rec.lost == n + 2000 and rec.written == sum(rec.counts.values())
    monkeypatch.undo()
    got = logreader.read_messages(path)
    assert got.count == rec.written >= on_disk > 0
