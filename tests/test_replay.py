"""``companion replay``: --verify reproduces every setpoint bit for bit and finds a tampered
reading at its message; unfinished files verify up to their last chunk; --info agrees with the
reader; --zenoh delivers the recorded bytes to a subscriber on an explicit loopback endpoint;
--plot writes a PNG; bad files exit 2. A golden log in tests/golden/ pins the file format and the
core's numerics (regenerate with ``python tests/test_replay.py --regen-golden`` after an
intended change of the core, and say so in the commit).

Logs are made by ``companion simulate`` itself (300 particles, a few seconds of the simple
scenario), in process, so nothing here depends on a hand-built recording.
"""

from __future__ import annotations

import json
import shutil
import sys
import time
from pathlib import Path

import pytest

from companion.cli import main
from companion.commands.replay import recording, verify
from companion.commands.replay.republish import republish
from companion.telemetry import logreader
from protocols import topics as T

ROOT = Path(__file__).resolve().parents[1]
GOLDEN = Path(__file__).resolve().parent / "golden"
GOLDEN_LOG = GOLDEN / "simulate-simple-300.mcap"
GOLDEN_EXPECTED = GOLDEN / "simulate-simple-300.json"
GOLDEN_ARGS = ["--scenario", "simple", "--particles", "300", "--seed", "3", "--max-time", "1.5"]
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def simulate_log(log_dir: Path, *extra: str) -> Path:
    """Run ``companion simulate`` in process and return the MCAP it wrote."""
    log_dir.mkdir(parents=True, exist_ok=True)
    before = set(log_dir.glob("*.mcap"))
    assert main(["simulate", *extra, "--log-dir", str(log_dir), "--json"]) == 0
    (path,) = set(log_dir.glob("*.mcap")) - before
    return path


def replay_json(capsys, *argv: str) -> tuple[int, dict]:
    capsys.readouterr()
    code = main(["replay", *argv, "--json"])
    out = capsys.readouterr().out
    return code, json.loads(out)


def rewrite(src: Path, dst: Path, edit, meta_edit=None) -> None:
    """Copy ``src`` record by record into a new MCAP ``dst`` with the mcap Writer: same header,
    schemas, channels, metadata and messages (times, sequences), except that
    ``edit(topic, sequence, data) -> data`` may change a message's bytes (None: leave it out) and
    ``meta_edit(name, metadata) -> metadata`` a metadata record's."""
    from mcap.records import Channel, Header, Message, Metadata, Schema
    from mcap.stream_reader import StreamReader
    from mcap.writer import CompressionType, Writer

    schema_ids: dict[int, int] = {}
    channel_ids: dict[int, int] = {}
    topics: dict[int, str] = {}
    with src.open("rb") as f, dst.open("wb") as out:
        w = None
        for rec in StreamReader(f, skip_magic=False).records:
            if isinstance(rec, Header):
                w = Writer(out, chunk_size=256 * 1024, compression=CompressionType.ZSTD)
                w.start(profile=rec.profile, library=rec.library)
            elif isinstance(rec, Schema):
                schema_ids[rec.id] = w.register_schema(rec.name, rec.encoding, rec.data)
            elif isinstance(rec, Channel):
                channel_ids[rec.id] = w.register_channel(
                    rec.topic, rec.message_encoding, schema_ids[rec.schema_id], dict(rec.metadata)
                )
                topics[rec.id] = T.split_mcap_topic(rec.topic)[1]
            elif isinstance(rec, Metadata):
                meta = dict(rec.metadata)
                w.add_metadata(rec.name, meta if meta_edit is None else meta_edit(rec.name, meta))
            elif isinstance(rec, Message):
                data = edit(topics[rec.channel_id], rec.sequence, bytes(rec.data))
                if data is not None:
                    w.add_message(channel_ids[rec.channel_id], rec.log_time, data, rec.publish_time, rec.sequence)
        w.finish()


def counts_of(path: Path) -> dict[str, int]:
    counts: dict[str, int] = {}
    for m in logreader.iter_messages(path):
        counts[m.topic] = counts.get(m.topic, 0) + 1
    return counts


@pytest.fixture(scope="module")
def sim_log(tmp_path_factory) -> Path:
    """4 s of the simple scenario (40 control steps), recorded by simulate."""
    return simulate_log(
        tmp_path_factory.mktemp("logs"), "--scenario", "simple", "--particles", "300", "--max-time", "4"
    )


# --------------------------------------------------------------------------------------------
# --verify


def test_verify_reproduces_every_setpoint_of_a_simulate_log(sim_log, capsys):
    code, r = replay_json(capsys, str(sim_log), "--verify")
    assert code == 0, r
    assert r["verified"] is True and r["first_divergence"] is None and r["mismatches"] == 0
    assert r["setpoints"] == counts_of(sim_log)["setpoint"] == 40
    assert r["compared"] == {"setpoint": 40, "estimate": 40, "plan": 40}
    assert r["complete"] is True and r["unpaired"] == 0 and r["controller"] == "pf" and r["particles"] == 300
    # the human form says so too
    assert main(["replay", str(sim_log), "--verify", "--limit", "5"]) == 0
    assert "verified: all 5 setpoints bit-identical" in capsys.readouterr().out


def test_verify_finds_a_tampered_reading_at_exactly_that_message(sim_log, tmp_path, capsys):
    k = 17  # the 18th sensor reading

    def tamper(topic: str, seq: int, data: bytes) -> bytes:
        if topic == "sensor" and seq == k:
            msg = T.decode(data)
            msg["d"] += 0.05
            return T.encode("sensor", msg)
        return data

    bad = tmp_path / "tampered.mcap"
    rewrite(sim_log, bad, tamper)
    # the copy is faithful apart from that one message
    assert counts_of(bad) == counts_of(sim_log)
    assert logreader.info(bad)["metadata"] == logreader.info(sim_log)["metadata"]
    original = [m.decode() for m in logreader.iter_messages(sim_log, ["sensor"])]
    changed = [m.decode() for m in logreader.iter_messages(bad, ["sensor"])]
    assert [i for i, (a, b) in enumerate(zip(original, changed)) if a != b] == [k]

    code, r = replay_json(capsys, str(bad), "--verify")
    assert code == 1 and r["verified"] is False
    d = r["first_divergence"]
    assert d["index"] == k and r["setpoints"] == k + 1
    assert (
        d["t_ns"] == original[k]["t_ns"] and d["input"]["sensor"] == changed[k] and d["input"]["sensor_sequence"] == k
    )
    # the filter moves at once (estimate); the setpoint only when it is not saturated
    assert "estimate" in d["topics"] and "d_mean" in d["fields"]["estimate"]
    code, r = replay_json(capsys, str(bad), "--verify", "--keep-going")
    assert code == 1 and r["setpoints"] == 40 and r["first_divergence"]["index"] == k
    assert r["first_setpoint_divergence"] is not None and r["first_setpoint_divergence"] >= k
    assert r["mismatches"] >= 40 - k - 1
    recorded = [m.decode() for m in logreader.iter_messages(sim_log, ["setpoint"])]
    assert (d["recorded"]["v"], d["recorded"]["yaw_rate"]) == (recorded[k]["v"], recorded[k]["yaw_rate"])
    # the text report names the index and the input
    assert main(["replay", str(bad), "--verify"]) == 1
    text = capsys.readouterr().out
    assert f"DIVERGED at setpoint {k}" in text and "input sensor" in text


def test_verify_on_an_unfinished_file_verifies_what_it_holds(sim_log, tmp_path, capsys):
    cut = tmp_path / "killed.mcap"
    data = sim_log.read_bytes()
    cut.write_bytes(data[: int(len(data) * 0.7)])  # as a SIGKILL mid-chunk leaves it
    readable = counts_of(cut).get("setpoint", 0)
    assert 0 < readable < 40
    code, r = replay_json(capsys, str(cut), "--verify")
    assert code == 0 and r["verified"] is True
    assert r["complete"] is False and r["error"] and r["setpoints"] == readable
    assert main(["replay", str(cut), "--verify"]) == 0
    assert "file is unfinished" in capsys.readouterr().out
    code, i = replay_json(capsys, str(cut), "--info")
    assert code == 0 and i["complete"] is False and i["topics"]["setpoint"]["count"] == readable


def test_verify_rebuilds_params_exactly_from_the_recorded_config(sim_log):
    meta = recording.recorded_meta(sim_log)
    ctrl, params, notes = verify.controller_from_metadata(meta)
    assert json.loads(json.dumps(params.to_dict())) == meta["config"] and notes == []
    assert type(params.planner.lambdas) is tuple and type(params.planner.extra_first_dv) is tuple
    assert ctrl.seed == meta["seed"] == 0


def test_verify_resets_the_controller_where_the_run_did(sim_log, tmp_path, capsys):
    """A run whose controller was reset (step 1 again, e.g. after a link loss): the same 20
    recorded steps twice, the second time 10 s later. Verify re-seeds at the second step 1."""
    from companion.telemetry.recorder import Recorder

    meta = recording.recorded_meta(sim_log)
    steps = [m for m in logreader.iter_messages(sim_log, verify.VERIFY_TOPICS) if m.log_time < 2_000_000_000]
    twice = tmp_path / "reset.mcap"
    with Recorder(twice, "v1", {k: v for k, v in meta.items() if k != "vehicle"}) as rec:
        for offset in (0, 10_000_000_000):
            for m in steps:
                msg = m.decode()
                msg["t_ns"] += offset
                assert rec.write(m.topic, m.log_time + offset, T.encode(m.topic, msg))
    code, r = replay_json(capsys, str(twice), "--verify")
    assert code == 0 and r["verified"] and r["setpoints"] == 40 and r["resets"] == 1


def test_verify_follows_the_obstacle_direction_as_the_run_did(tmp_path, capsys):
    """simulate flies the obstacle's direction (cw here) and records the parameters it flew."""
    log = simulate_log(tmp_path, "--scenario", "small-circle", "--particles", "200", "--max-time", "1.5")
    assert recording.recorded_meta(log)["config"]["direction"] == "cw"
    code, r = replay_json(capsys, str(log), "--verify")
    assert code == 0 and r["verified"] and r["setpoints"] == 15


# --------------------------------------------------------------------------------------------
# --info


def test_info_counts_equal_the_reader_counts(sim_log, capsys):
    code, i = replay_json(capsys, str(sim_log), "--info")
    assert code == 0
    rec = logreader.read_messages(sim_log)
    assert {t: v["count"] for t, v in i["topics"].items()} == counts_of(sim_log)
    assert i["messages"] == rec.count and i["complete"] is True and i["vehicles"] == ["v1"]
    assert i["run"]["kind"] == "simulate" and i["run"]["seed"] == 0 and i["run"]["controller"] == "pf"
    assert i["run"]["particles"] == 300 and i["run"]["obstacle"] == "simple"
    assert i["duration_s"] == pytest.approx(3.9)
    assert main(["replay", str(sim_log)]) == 0  # --info is the default mode
    text = capsys.readouterr().out
    assert "complete" in text and "setpoint" in text and "kind simulate" in text


# --------------------------------------------------------------------------------------------
# --zenoh


def test_zenoh_republishes_the_selected_topics_with_identical_bytes(sim_log, capsys):
    import zenoh

    from companion.telemetry import publisher as tel

    ep = f"tcp/127.0.0.1:{tel.free_tcp_port()}"
    got: list[tuple[str, bytes, str]] = []
    topics = ["sensor", "pose", "setpoint", "scene/obstacle"]
    with zenoh.open(tel.zenoh_config("peer", [ep], [], multicast=False)) as session:
        sub = session.declare_subscriber(
            "companion/v1/**", lambda s: got.append((str(s.key_expr), bytes(s.payload.to_bytes()), str(s.encoding)))
        )
        try:
            code, z = replay_json(
                capsys, str(sim_log), "--zenoh", "--rate", "50", "--connect", ep, "--topics", ",".join(topics)
            )
            assert code == 0
            expected = [m for m in logreader.iter_messages(sim_log, topics)]
            assert z["published"] == len(expected) and z["loops"] == 1
            deadline = time.monotonic() + 20.0
            while len(got) < len(expected) and time.monotonic() < deadline:
                time.sleep(0.05)
        finally:
            sub.undeclare()
    assert len(got) == len(expected)
    for topic in topics:
        want = [m.data for m in expected if m.topic == topic]
        have = [data for key, data, _ in got if key == T.zenoh_key("v1", topic)]
        assert have == want, topic
    encodings = {key: enc for key, _, enc in got}
    assert encodings[T.zenoh_key("v1", "sensor")] == "application/json;companion.Sensor"
    assert encodings[T.zenoh_key("v1", "scene/obstacle")] == "application/json;foxglove.SceneUpdate"


def test_zenoh_window_and_loops_select_the_right_messages(sim_log):
    """--start/--end and --loops through the library call on a session of the test's own."""
    import zenoh

    from companion.telemetry import publisher as tel

    ep = f"tcp/127.0.0.1:{tel.free_tcp_port()}"
    got: list[bytes] = []
    with (
        zenoh.open(tel.zenoh_config("peer", [ep], [], multicast=False)) as session,
        zenoh.open(tel.zenoh_config("peer", [], [ep], multicast=False)) as replayer,
    ):
        sub = session.declare_subscriber("companion/v1/setpoint", lambda s: got.append(bytes(s.payload.to_bytes())))
        z = republish(sim_log, rate=100, loops=2, start_s=1.0, end_s=2.0, topics=["setpoint"], session=replayer)
        want = [
            m.data
            for m in logreader.iter_messages(sim_log, ["setpoint"])
            if 1_000_000_000 <= m.log_time <= 2_000_000_000
        ]
        deadline = time.monotonic() + 20.0
        while len(got) < 2 * len(want) and time.monotonic() < deadline:
            time.sleep(0.05)
        sub.undeclare()
    assert len(want) == 11 and z["published"] == 22 and z["loops"] == 2 and z["topics"] == {"setpoint": 22}
    assert got == want + want


# --------------------------------------------------------------------------------------------
# --plot and errors


def test_plot_writes_a_png(sim_log, tmp_path, capsys):
    out = tmp_path / "replay.png"
    code, p = replay_json(capsys, str(sim_log), "--plot", str(out))
    assert code == 0 and p["path_from"] == "truth" and p["steps"] == 40
    data = out.read_bytes()
    assert data.startswith(PNG_MAGIC) and len(data) > 10_000


def test_plot_of_a_live_run_draws_the_path_and_the_estimated_boundary(sim_log, tmp_path, capsys):
    """A live run's log (companion run) holds no obstacle and no truth: the plot draws the pose's
    path and the filter's estimated nearest points, and says the obstacle was not recorded."""
    live = tmp_path / "live.mcap"

    def no_obstacle(name, meta):
        return {k: v for k, v in meta.items() if k != "obstacle"}

    rewrite(
        sim_log,
        live,
        lambda topic, seq, data: None if topic == "truth" or topic.startswith("scene") else data,
        no_obstacle,
    )
    out = tmp_path / "live.png"
    code, p = replay_json(capsys, str(live), "--plot", str(out))
    assert code == 0 and p["path_from"] == "pose" and p["obstacle"] is False, p
    assert p["steps"] == 40 and p["estimated_points"] == 40, p
    assert out.read_bytes().startswith(PNG_MAGIC)


def test_bad_files_exit_2_with_one_line(tmp_path, capsys):
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"not an mcap file at all")
    empty = tmp_path / "empty"
    empty.mkdir()
    for argv in ([str(tmp_path / "missing.mcap"), "--info"], [str(junk), "--verify"], [str(junk)], [str(empty)]):
        capsys.readouterr()
        assert main(["replay", *argv]) == 2, argv
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("companion replay: error:"), err
    assert main(["replay", str(junk), "--zenoh", "--topics", "nope"]) == 2


def test_a_log_without_run_metadata_cannot_be_verified(sim_log, tmp_path, capsys):
    from mcap.writer import Writer

    bare = tmp_path / "bare.mcap"
    with bare.open("wb") as f:
        w = Writer(f)
        w.start()
        sid = w.register_schema("companion.Setpoint", "jsonschema", b"{}")
        ch = w.register_channel("/v1/setpoint", "json", sid)
        w.add_message(ch, 0, b'{"t_ns":0,"v":0.0,"yaw_rate":0.0,"status":"ok","step":1}', 0)
        w.finish()
    capsys.readouterr()
    assert main(["replay", str(bare), "--verify"]) == 2
    assert "metadata" in capsys.readouterr().err


# --------------------------------------------------------------------------------------------
# golden log: file format and core numerics pinned


def golden_expectation(path: Path) -> dict:
    setpoints = [m.decode() for m in logreader.iter_messages(path, ["setpoint"])]
    return {
        "args": GOLDEN_ARGS,
        "counts": counts_of(path),
        "first_setpoints": [{k: sp[k] for k in ("t_ns", "v", "yaw_rate", "status", "step")} for sp in setpoints[:5]],
        "verify": {"verified": True, "setpoints": len(setpoints)},
    }


@pytest.mark.skipif(not GOLDEN_LOG.exists(), reason="golden log not generated")
def test_golden_log_reads_and_verifies(capsys):
    expected = json.loads(GOLDEN_EXPECTED.read_text())
    assert GOLDEN_LOG.stat().st_size < 200_000
    actual = golden_expectation(GOLDEN_LOG)
    assert actual["counts"] == expected["counts"]
    assert actual["first_setpoints"] == expected["first_setpoints"]
    code, r = replay_json(capsys, str(GOLDEN_LOG), "--verify")
    assert (r["verified"], r["setpoints"]) == (expected["verify"]["verified"], expected["verify"]["setpoints"]), (
        "the golden log no longer reproduces: the core's numerics changed. If intended, run "
        "`python tests/test_replay.py --regen-golden` and say so in the commit.",
        r["first_divergence"],
    )
    assert code == 0


def regen_golden() -> None:
    tmp = GOLDEN / "_tmp"
    shutil.rmtree(tmp, ignore_errors=True)
    path = simulate_log(tmp, *GOLDEN_ARGS)
    GOLDEN_LOG.unlink(missing_ok=True)
    shutil.move(str(path), GOLDEN_LOG)
    shutil.rmtree(tmp)
    GOLDEN_EXPECTED.write_text(json.dumps(golden_expectation(GOLDEN_LOG), indent=1) + "\n")
    print(f"wrote {GOLDEN_LOG} ({GOLDEN_LOG.stat().st_size} bytes) and {GOLDEN_EXPECTED}")


if __name__ == "__main__":
    if "--regen-golden" in sys.argv:
        sys.path.insert(0, str(ROOT))
        regen_golden()
