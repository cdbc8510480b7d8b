"""Data survives faults, end to end: a real ``companion simulate`` killed with SIGKILL leaves a log
that ``companion.telemetry.logreader`` reads to its last chunk; an unwritable or full log directory stops
recording with a clear report while the run (and, for the service, the vehicle) goes on safely;
and no message is lost between the recorder, the log reader and ``replay --zenoh``.

(There is no log rotation: one file per vehicle and run, so "rotation" has nothing to lose.)"""

from __future__ import annotations

import json
import os
import resource
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from companion.telemetry import logreader

SIMULATE = [sys.executable, "-m", "companion", "simulate", "--scenario", "simple", "--particles", "300", "--seed", "2"]


def _only_log(d: Path) -> Path:
    files = sorted(d.glob("*.mcap"))
    assert len(files) == 1, files
    return files[0]


def test_simulate_killed_mid_run_reads_back_to_the_last_chunk(tmp_path):
    # SIGKILL to the whole process group, as a power loss: the telemetry child that writes the
    # MCAP file dies too (killing only the parent lets the child finish the file: see
    # tests/test_telemetry_process.py)
    proc = subprocess.Popen(
        [*SIMULATE, "--laps", "20", "--log-dir", str(tmp_path), "--json"],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        start_new_session=True,
    )
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline:
            files = list(tmp_path.glob("*.mcap"))
            if files and files[0].stat().st_size > 300_000:  # several chunks on disk
                break
            time.sleep(0.2)
        else:
            pytest.fail("no log grew")
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(10)
    finally:
        if proc.poll() is None:
            proc.kill()
    path = _only_log(tmp_path)
    rec = logreader.read_messages(path)
    assert not rec.complete
    assert rec.count > 100
    by_topic: dict[str, list] = {}
    for m in rec.messages:
        by_topic.setdefault(m.topic, []).append(m)
    assert {"sensor", "setpoint", "status"} <= set(by_topic)
    # every message decodes, times never go back within a topic, and per-step topics are whole
    for topic, ms in by_topic.items():
        t = [m.log_time for m in ms]
        assert t == sorted(t), topic
        for m in ms[:50]:
            m.decode()
    assert abs(len(by_topic["sensor"]) - len(by_topic["setpoint"])) <= 1


def _bad_dir(tmp_path: Path) -> Path:
    blocker = tmp_path / "not-a-dir"
    blocker.write_text("a file where the log directory should be")
    return blocker / "logs"  # mkdir fails with ENOTDIR, whoever runs it (root ignores chmod)


def test_simulate_with_unwritable_log_dir_completes_and_says_logging_stopped(tmp_path):
    r = subprocess.run(
        [*SIMULATE, "--laps", "0.3", "--log-dir", str(_bad_dir(tmp_path)), "--json"],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert r.returncode == 0, r.stderr
    s = json.loads(r.stdout.strip().splitlines()[-1])
    assert s["collisions"] == 0 and s["laps"] >= 0.3
    assert "stopped" in r.stderr and "not-a-dir" in r.stderr, r.stderr


def _limit_file_size(limit: int):
    def pre() -> None:
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # writes past the limit fail with EFBIG, like ENOSPC
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))

    return pre


def test_simulate_disk_full_mid_run_stops_logging_keeps_flying_and_keeps_what_was_written(tmp_path):
    r = subprocess.run(
        [*SIMULATE, "--laps", "0.5", "--log-dir", str(tmp_path), "--json"],
        capture_output=True,
        text=True,
        timeout=300,
        preexec_fn=_limit_file_size(400_000),
    )
    assert r.returncode == 0, r.stderr
    s = json.loads(r.stdout.strip().splitlines()[-1])
    assert s["collisions"] == 0 and s["laps"] >= 0.5
    assert "logging stopped" in r.stderr, r.stderr
    path = _only_log(tmp_path)
    assert path.stat().st_size <= 400_000
    rec = logreader.read_messages(path)
    assert rec.count > 50 and not rec.complete


def test_service_status_reports_logging_stopped_and_keeps_the_vehicle_safe(tmp_path):
    from test_service_support import Rig

    from companion.core.config import Params
    from companion.telemetry.session_log import SessionLog

    rig = Rig()
    log = SessionLog.open(_bad_dir(tmp_path), kind="run", params=Params(), seed=1, zenoh=False)
    rig.service.log = log
    try:
        with rig:
            rig.engaged_and_moving()
            # the telemetry process reports its recorder's failure asynchronously
            rig.wait(lambda: rig.service.logging_status() != "ok", 30.0, "logging status")
            status = rig.service.logging_status()
            assert status.startswith("stopped:") and "not-a-dir" in status
            assert rig.service._state()["extra"]["logging"] == status
            assert "LOGGING STOPPED" in rig.service.status_line()
            rig.wait_sim(rig.sitl.time_s + 5.0)
            t = rig.sitl.truth()
            assert rig.state == "commanding" and t.v > 0.1
            assert t.collisions == 0 and t.min_clearance >= 0.3
            assert rig.service.summary()["logging"] == status
    finally:
        log.close()


def test_recorder_logreader_and_replay_zenoh_counts_agree(tmp_path):
    """Counts per topic: what the recorder accepted == what the reader returns == what a Zenoh
    subscriber receives from ``replay --zenoh``."""
    import zenoh

    from companion.commands.closed_loop import run_episode
    from companion.commands.replay import republish as replay
    from companion.core.config import Params, with_overrides
    from companion.telemetry import publisher as tel
    from companion.telemetry.session_log import SessionLog
    from sim.scenarios import get_scenario

    spec = get_scenario("simple")
    params = with_overrides(Params(), {"estimator.n_particles": 300})
    from dataclasses import replace as _r

    params = _r(params, direction=spec.direction)
    log = SessionLog.open(tmp_path, kind="simulate", params=params, spec=spec, seed=4, zenoh=False)
    try:
        run_episode(spec, params, seed=4, laps=0.2, on_step=log.on_step)
    finally:
        log.close()
    rec_counts = dict(log.recorder.counts)
    assert log.recorder.lost == 0 and not log.recorder.failed
    read = logreader.read_messages(log.path)
    assert read.complete
    read_counts: dict[str, int] = {}
    for m in read.messages:
        read_counts[m.topic] = read_counts.get(m.topic, 0) + 1
    assert read_counts == rec_counts, (read_counts, rec_counts)

    ep = f"tcp/127.0.0.1:{tel.free_tcp_port()}"
    got: dict[str, int] = {}

    def on_sample(s) -> None:
        topic = str(s.key_expr).split("/", 2)[2]
        got[topic] = got.get(topic, 0) + 1

    with (
        zenoh.open(tel.zenoh_config("peer", [ep], [], multicast=False)) as session,
        zenoh.open(tel.zenoh_config("peer", [], [ep], multicast=False)) as replayer,
    ):
        sub = session.declare_subscriber("companion/v1/**", on_sample)
        try:
            z = replay.republish(log.path, rate=200, session=replayer)
            total = sum(read_counts.values())
            assert z["published"] == total
            deadline = time.monotonic() + 30
            while sum(got.values()) < total and time.monotonic() < deadline:
                time.sleep(0.05)
        finally:
            sub.undeclare()
    assert got == read_counts
    print(
        f"\nrecording: {sum(rec_counts.values())} messages recorded, {sum(read_counts.values())} read back, "
        f"{sum(got.values())} received from replay --zenoh; lost 0"
    )
