"""The telemetry child process (companion.telemetry.process): the same log as the in-process hub,
counts reported back, Zenoh from the child, and no crash or hang when the child dies or the parent
goes away."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from dataclasses import replace
from pathlib import Path

import pytest

from companion.core.config import Params, with_overrides
from companion.telemetry import logreader
from companion.telemetry import messages as tel
from companion.telemetry.hub import TelemetryHub
from companion.telemetry.process import TelemetryProcess
from companion.telemetry.publisher import free_tcp_port, zenoh_config
from companion.telemetry.session_log import SessionLog
from protocols import topics as T

ROOT = Path(__file__).resolve().parents[1]


def _episode(tmp: Path, separate_process: bool) -> SessionLog:
    from companion.commands.closed_loop import run_episode
    from sim.scenarios import get_scenario

    spec = get_scenario("simple")
    params = replace(with_overrides(Params(), {"estimator.n_particles": 200}), direction=spec.direction)
    log = SessionLog.open(
        tmp, kind="simulate", params=params, spec=spec, seed=3, zenoh=False, separate_process=separate_process
    )
    try:
        run_episode(spec, params, seed=3, laps=0.03, on_step=log.on_step)
        log.frame("in", 1.0, b"\xfd\x09\x00\x00\x00\x01\x01\x00\x00\x00")
    finally:
        log.close()
    return log


def test_child_process_records_the_same_messages_as_the_in_process_hub(tmp_path):
    a = _episode(tmp_path / "thread", separate_process=False)
    b = _episode(tmp_path / "process", separate_process=True)
    ra, rb = logreader.read_messages(a.path), logreader.read_messages(b.path)
    assert ra.complete and rb.complete

    def key(m):  # status carries the update's wall times, which differ from run to run
        data = m.data
        if m.topic == "status":
            data = {k: v for k, v in json.loads(data).items() if k != "timings_ms"}
        return m.topic, m.log_time, m.sequence, data

    assert len(ra.messages) > 100
    assert [key(m) for m in ra.messages] == [key(m) for m in rb.messages]
    assert ra.metadata == rb.metadata
    # the counts the child reported back are the parent's view of its recorder
    assert b.recorder.counts == a.recorder.counts and b.recorder.lost == 0 and b.failed is None
    assert b.hub.drops == 0 and b.hub.errors == 0


def test_nothing_live_starts_no_process():
    hub = TelemetryProcess("v1", path=None, zenoh=False)
    assert not hub.live and hub._proc is None
    hub.emit("log", 0, tel.log_message(0, tel.LOG_INFO, "nobody listens"))
    assert hub.flush(0.1)
    hub.close()


def test_flush_reports_the_childs_counts(tmp_path):
    with TelemetryProcess("v1", path=tmp_path / "x.mcap", when_full="wait") as hub:
        for i in range(30):
            hub.emit("log", i, tel.log_message(i, tel.LOG_INFO, f"m{i}"))
        assert hub.flush(30.0)
        assert hub.recorder.written == 30 and hub.recorder.lost == 0
    rec = logreader.read_messages(tmp_path / "x.mcap")
    assert rec.complete and [json.loads(m.data)["message"] for m in rec.messages] == [f"m{i}" for i in range(30)]


def test_a_stopped_child_makes_the_loop_wait_and_the_wait_is_counted(tmp_path):
    # lockstep ("wait"): a child that stops consuming holds the loop, nothing is dropped, and the
    # hub says how long it held it (the demo reports it as telemetry_wait_s_max)
    import threading

    n = 5000
    with TelemetryProcess("v1", path=tmp_path / "x.mcap", when_full="wait", queue_size=2) as hub:
        hub.emit("log", 0, tel.log_message(0, tel.LOG_INFO, "m0"))
        assert hub.flush(30.0) and hub.waits == 0 and hub.wait_s_max == 0.0
        os.kill(hub._proc.pid, signal.SIGSTOP)
        timer = threading.Timer(0.6, os.kill, (hub._proc.pid, signal.SIGCONT))
        timer.start()
        try:
            for i in range(1, n):  # far more than the pipe and the queue hold
                hub.emit("log", i, tel.log_message(i, tel.LOG_INFO, f"m{i}"))
        finally:
            timer.join()
            os.kill(hub._proc.pid, signal.SIGCONT)
        assert hub.flush(60.0)
        assert hub.drops == 0 and hub.waits > 0 and 0.3 <= hub.wait_s_max < 60.0
    rec = logreader.read_messages(tmp_path / "x.mcap")
    assert rec.complete and len(rec.messages) == n


def test_a_dead_child_is_reported_and_never_blocks_the_loop(tmp_path, capfd):
    hub = TelemetryProcess("v1", path=tmp_path / "x.mcap", when_full="wait", queue_size=8)
    try:
        hub.emit("log", 0, tel.log_message(0, tel.LOG_INFO, "before"))
        assert hub.flush(30.0)
        hub._proc.kill()
        hub._proc.wait(10)
        t0 = time.monotonic()
        for i in range(500):  # far more than the queue holds: "wait" must not wait on a dead child
            hub.emit("log", i, tel.log_message(i, tel.LOG_INFO, "after"))
        hub.flush(5.0)
        assert time.monotonic() - t0 < 20.0
        assert hub.failed is not None and "telemetry process exited" in hub.failed
        assert hub.errors + hub.drops > 0
    finally:
        hub.close()
    assert "telemetry and recording stopped" in capfd.readouterr().err


def test_the_child_finishes_the_file_when_the_parent_goes_away(tmp_path):
    path = tmp_path / "orphan.mcap"
    script = textwrap.dedent(f"""
        import os, sys
        sys.path.insert(0, {str(ROOT)!r})
        from companion.telemetry import messages as tel
        from companion.telemetry.process import TelemetryProcess
        hub = TelemetryProcess("v1", path={str(path)!r}, when_full="wait")
        for i in range(20):
            hub.emit("log", i, tel.log_message(i, tel.LOG_INFO, "m%d" % i))
        hub.flush(30.0)
        print(hub._proc.pid, flush=True)
        os._exit(0)  # no close(): the child sees the end of its pipe
    """)
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    pid = int(out.stdout.split()[0])
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline:
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            break
        time.sleep(0.1)
    rec = logreader.read_messages(path)
    assert rec.complete and len(rec.messages) == 20


def test_the_child_ignores_ctrl_c_and_sigterm(tmp_path):
    with TelemetryProcess("v1", path=tmp_path / "x.mcap", when_full="wait") as hub:
        assert hub.flush(30.0)  # the child is up and has installed its handlers
        os.kill(hub._proc.pid, signal.SIGINT)
        os.kill(hub._proc.pid, signal.SIGTERM)
        time.sleep(0.3)
        assert hub._proc.poll() is None
        hub.emit("log", 1, tel.log_message(1, tel.LOG_INFO, "still here"))
    assert hub.failed is None
    assert len(logreader.read_messages(tmp_path / "x.mcap").messages) == 1


def test_zenoh_from_the_child_reaches_a_subscriber():
    zenoh = pytest.importorskip("zenoh")
    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    got: list[str] = []
    hub = TelemetryProcess(
        "v1", path=None, zenoh=True, when_full="wait", publisher_kwargs={"listen": [ep], "multicast": False}
    )
    conf = zenoh_config("peer", [], [ep], multicast=False)
    with zenoh.open(conf) as session:
        sub = session.declare_subscriber(T.zenoh_key("v1", "**"), lambda s: got.append(str(s.key_expr)))
        try:
            deadline = time.monotonic() + 20
            i = 0
            while time.monotonic() < deadline and not got:  # until the session is connected
                hub.emit("log", i, tel.log_message(i, tel.LOG_INFO, "hello"))
                hub.flush(5.0)
                i += 1
                time.sleep(0.1)
            assert got, "no sample from the child's Zenoh session"
            n = len(got)
            for k in range(20):
                hub.emit("log", 1000 + k, tel.log_message(1000 + k, tel.LOG_INFO, "more"))
            hub.close()
            deadline = time.monotonic() + 5
            while len(got) < n + 20 and time.monotonic() < deadline:
                time.sleep(0.05)
        finally:
            sub.undeclare()
            hub.close()
    assert len(got) >= n + 20
    assert hub.publisher.published == i + 20 and hub.publisher.endpoint == ep


def test_session_log_falls_back_to_a_thread_when_no_child_can_start(tmp_path, monkeypatch, capfd):
    import subprocess as sp

    def refuse(*_a, **_k):
        raise OSError("no processes here")

    monkeypatch.setattr(sp, "Popen", refuse)
    log = SessionLog.open(tmp_path, kind="simulate", params=Params(), seed=1, zenoh=False)
    try:
        assert isinstance(log.hub, TelemetryHub)
        log.hub.emit("log", 0, tel.log_message(0, tel.LOG_INFO, "on a thread"))
    finally:
        log.close()
    assert "telemetry process unavailable" in capfd.readouterr().err
    assert logreader.read_messages(log.path).complete


def test_an_item_that_cannot_be_pickled_is_dropped_and_counted(tmp_path, capfd):
    import threading

    with TelemetryProcess("v1", path=tmp_path / "x.mcap", when_full="wait") as hub:
        hub.emit("log", 0, tel.log_message(0, tel.LOG_INFO, "before"))
        hub.emit("log", 1, {"t_ns": 1, "lock": threading.Lock()})  # not picklable
        hub.emit("log", 2, tel.log_message(2, tel.LOG_INFO, "after"))
        assert hub.flush(30.0)
        assert hub.errors == 1 and hub.failed is None
    rec = logreader.read_messages(tmp_path / "x.mcap")
    assert [json.loads(m.data)["message"] for m in rec.messages] == ["before", "after"]
    assert "telemetry item dropped" in capfd.readouterr().err
