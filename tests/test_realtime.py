"""The control loop's share of the machine (companion.mavlink.realtime): the real-time request
falls back cleanly and says so, ``--no-realtime`` requests nothing, the core list, numba's thread
count, and the garbage collector kept out of the control step. No scheduling is really changed
here: ``os.sched_setscheduler`` is replaced (or refuses) in every test that would call it."""

from __future__ import annotations

import argparse
import gc
import json
import os
import signal
import socket
import sys

import pytest

from companion.mavlink import realtime as rt
from protocols.errors import FieldError

needs_sched = pytest.mark.skipif(not hasattr(os, "sched_setscheduler"), reason="no sched_setscheduler here")


class _Recorder:
    """os.sched_setscheduler that records its calls (and optionally refuses)."""

    def __init__(self, exc: BaseException | None = None):
        self.calls: list[tuple[int, int, int]] = []
        self.exc = exc

    def __call__(self, pid, policy, param):
        self.calls.append((pid, policy, param.sched_priority))
        if self.exc is not None:
            raise self.exc


@needs_sched
def test_permission_denied_falls_back_and_says_why(monkeypatch):
    rec = _Recorder(PermissionError(1, "Operation not permitted"))
    monkeypatch.setattr(os, "sched_setscheduler", rec)
    got = rt.request_realtime(True, 10, workers={12345}, numba_threads=2)
    assert len(rec.calls) == 1 and rec.calls[0][2] == 10  # asked once, for the calling thread
    assert got.requested and got.policy != "SCHED_FIFO" and got.priority == 0 and got.workers == 0
    assert "not permitted" in got.reason and "RLIMIT_RTPRIO" in got.reason
    line = got.line()
    assert line.startswith("real-time scheduling off (not permitted") and "\n" not in line
    d = got.as_dict()
    assert d["policy"] == got.policy and d["requested"] is True and d["reason"] == got.reason
    got.restore()  # nothing to restore: no call
    assert len(rec.calls) == 1


@needs_sched
def test_other_refusals_fall_back_too(monkeypatch):
    monkeypatch.setattr(os, "sched_setscheduler", _Recorder(OSError(22, "Invalid argument")))
    got = rt.request_realtime(True, 10)
    assert got.policy != "SCHED_FIFO" and "refused" in got.reason


def test_not_available_on_this_system(monkeypatch):
    monkeypatch.delattr(os, "sched_setscheduler", raising=False)
    got = rt.request_realtime(True, 10)
    assert got.priority == 0 and "not available" in got.reason
    assert "real-time scheduling off" in got.line()


@needs_sched
def test_no_realtime_requests_nothing(monkeypatch):
    rec = _Recorder()
    monkeypatch.setattr(os, "sched_setscheduler", rec)
    got = rt.request_realtime(False, 10, workers={1, 2, 3})
    assert rec.calls == [] and not got.requested and got.reason == "--no-realtime"
    assert "--no-realtime" in got.line()


@needs_sched
def test_granted_promotes_the_workers_and_restores(monkeypatch):
    rec = _Recorder()
    monkeypatch.setattr(os, "sched_setscheduler", rec)
    monkeypatch.setattr(os, "sched_getscheduler", lambda tid: os.SCHED_FIFO | getattr(os, "SCHED_RESET_ON_FORK", 0))
    monkeypatch.setattr(os, "sched_getparam", lambda tid: os.sched_param(10))
    workers = {111, 222}
    monkeypatch.setattr(rt, "native_threads", lambda: workers | {999})
    monkeypatch.setattr(rt, "current_affinity", lambda: [0, 1])
    monkeypatch.setenv("GOMP_SPINCOUNT", "10000")
    monkeypatch.delenv("OMP_WAIT_POLICY", raising=False)
    got = rt.request_realtime(True, 12, workers=workers, numba_threads=2)
    assert got.policy == "SCHED_FIFO" and got.priority == 10 and got.workers == 2
    flags = os.SCHED_FIFO | getattr(os, "SCHED_RESET_ON_FORK", 0)
    assert rec.calls[0] == (0, flags, 12)  # the calling thread, children reset to the normal policy
    assert sorted(c[0] for c in rec.calls[1:]) == [111, 222] and all(c[1] == flags for c in rec.calls)
    assert "SCHED_FIFO priority 10" in got.line() and "2 numba workers" in got.line()
    rec.calls.clear()
    got.restore()
    assert len(rec.calls) == 3  # the workers and the loop thread put back
    # spinning workers or more workers than cores: the loop alone
    rec.calls.clear()
    monkeypatch.setenv("OMP_WAIT_POLICY", "ACTIVE")
    got = rt.request_realtime(True, 12, workers=workers, numba_threads=2)
    assert got.workers == 0 and "spin" in got.reason and len(rec.calls) == 1
    monkeypatch.delenv("OMP_WAIT_POLICY")
    rec.calls.clear()
    got = rt.request_realtime(True, 12, workers=workers, numba_threads=4)
    assert got.workers == 0 and "4 threads on 2 cores" in got.reason and len(rec.calls) == 1


def test_priority_is_checked():
    for bad in (0, rt.MAX_PRIORITY + 1, 99, -3):
        with pytest.raises(FieldError) as e:
            rt.check_priority(bad)
        assert e.value.field == "rt-priority"
    rt.check_priority(rt.DEFAULT_PRIORITY)


def test_cpu_list():
    allowed = rt.current_affinity()
    first = allowed[0] if allowed else 0
    assert rt.parse_cpu_list(str(first)) == [first]
    if allowed and len(allowed) >= 2:
        a, b = allowed[0], allowed[1]
        assert rt.parse_cpu_list(f"{a},{b}") == [a, b]
        if b == a + 1:
            assert rt.parse_cpu_list(f"{a}-{b}") == [a, b]
    for bad in ("", "x", "1-0", "-1", "0,,", "0-"):
        with pytest.raises(FieldError):
            rt.parse_cpu_list(bad)
    if allowed is not None:
        with pytest.raises(FieldError) as e:
            rt.parse_cpu_list("4096")
        assert "not available" in e.value.rule
    assert rt.format_cpus([0, 1, 2, 5, 7, 8]) == "0-2,5,7-8" and rt.format_cpus(None) == "any"


@pytest.mark.skipif(not hasattr(os, "sched_setaffinity"), reason="no sched_setaffinity here")
def test_apply_affinity_pins_every_thread():
    now = rt.current_affinity()
    assert rt.apply_affinity(now) == now  # the same set: a no-op for this test process
    for tid in rt.native_threads():
        try:
            assert sorted(os.sched_getaffinity(tid)) == now
        except OSError:
            pass  # ended meanwhile


def test_numba_threads_follow_the_affinity_unless_set(monkeypatch):
    monkeypatch.setenv("NUMBA_NUM_THREADS", "3")
    assert rt.numba_threads_follow_affinity() == (3, "NUMBA_NUM_THREADS")
    monkeypatch.delenv("NUMBA_NUM_THREADS")
    monkeypatch.setattr(rt, "current_affinity", lambda: [0])
    fake_numba = argparse.Namespace(config=argparse.Namespace(NUMBA_NUM_THREADS=2), set_num_threads=None)
    calls = []
    fake_numba.set_num_threads = calls.append
    monkeypatch.setitem(sys.modules, "numba", fake_numba)  # already imported: the calling thread's count
    assert rt.numba_threads_follow_affinity() == (1, "affinity") and calls == [1]
    monkeypatch.delitem(sys.modules, "numba")  # not imported yet: the pool's size, from the environment
    assert rt.numba_threads_follow_affinity() == (1, "affinity") and os.environ["NUMBA_NUM_THREADS"] == "1"


# --- `companion run`: the request, reported -------------------------------------------------------


def _free_udp_port() -> int:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


def _run_in_process(monkeypatch, capsys, *extra: str) -> tuple[dict, str]:
    """``companion run`` against a port nobody answers on, for a moment, in this process (a baseline
    controller: no numba workers); returns its --json summary and stderr."""
    from companion.commands import run as run_cmd

    # run() lets numba's thread count follow the affinity through the environment: keep ours
    monkeypatch.setenv("NUMBA_NUM_THREADS", os.environ.get("NUMBA_NUM_THREADS", "1"))
    p = argparse.ArgumentParser()
    run_cmd.add_arguments(p)
    args = p.parse_args(
        [
            "--connect",
            f"udpout:127.0.0.1:{_free_udp_port()}",
            "--controller",
            "pid-wall",
            "--duration",
            "0.3",
            "--no-log",
            "--no-zenoh",
            "--json",
            *extra,
        ]
    )
    handlers = {sig: signal.getsignal(sig) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        assert run_cmd.run(args) == 0
    finally:
        gc.unfreeze()  # run() freezes what it set up; give this test process its objects back
        for sig, h in handlers.items():  # and its signal handlers
            signal.signal(sig, h)
    out = capsys.readouterr()
    return json.loads(out.out.strip().splitlines()[-1]), out.err


@needs_sched
def test_run_json_reports_the_fallback(monkeypatch, capsys):
    rec = _Recorder(PermissionError(1, "Operation not permitted"))
    monkeypatch.setattr(os, "sched_setscheduler", rec)
    s, err = _run_in_process(monkeypatch, capsys)
    assert len(rec.calls) == 1
    r = s["realtime"]
    assert r["requested"] is True and r["policy"] != "SCHED_FIFO" and "not permitted" in r["reason"]
    assert isinstance(r["affinity"], list) and r["pinned"] in (True, False)
    lines = [ln for ln in err.splitlines() if "real-time" in ln]
    assert len(lines) == 1 and "not permitted" in lines[0]
    for key in ("rss_mb_end", "gc", "update_ms_max", "service_latency_ms_max", "transitions_total", "link_lost"):
        assert key in s, key


@needs_sched
def test_run_no_realtime_requests_nothing(monkeypatch, capsys):
    rec = _Recorder()
    monkeypatch.setattr(os, "sched_setscheduler", rec)
    s, err = _run_in_process(monkeypatch, capsys, "--no-realtime")
    assert rec.calls == []
    assert s["realtime"]["requested"] is False and s["realtime"]["reason"] == "--no-realtime"
    assert "real-time scheduling off (--no-realtime)" in err


def test_run_refuses_a_bad_priority_or_core_list(monkeypatch, capsys):
    from companion import cli

    assert cli.main(["run", "--rt-priority", "90", "--duration", "0.1", "--no-log", "--no-zenoh"]) == 2
    assert "rt-priority" in capsys.readouterr().err
    assert cli.main(["run", "--cpu-affinity", "zero", "--duration", "0.1", "--no-log", "--no-zenoh"]) == 2
    assert "cpu-affinity" in capsys.readouterr().err


# --- garbage collection -----------------------------------------------------------------------------


class _Cycles:
    """Makes ``n`` reference cycles (cyclic garbage) whenever called."""

    def __init__(self, n: int):
        self.n = n

    def __call__(self) -> None:
        for _ in range(self.n):
            a: list = []
            a.append(a)


def test_hot_path_gc_collects_in_idle_time_only():
    was = gc.isenabled()
    old = gc.get_threshold()
    make = _Cycles(300)
    h = rt.HotPathGC()
    gc.set_threshold(100, 10, 10)
    try:
        h.start()
        assert not gc.isenabled()
        for _ in range(50):
            h.step_begin()
            make()  # would trigger the automatic collector here, mid-step
            h.step_end()
            h.idle()
        assert h.in_step == 0 and sum(h.collections) > 10 and h.ms.count == sum(h.collections)
        assert h.collections[1] > 0  # the older generations get their turn as CPython would give it
        h.step_begin()
        gc.collect(0)  # someone collects during a step: counted
        h.step_end()
        assert h.in_step == 1
        d = h.as_dict()
        assert d["managed"] and d["during_steps"] == 1 and d["ms_total"] >= 0.0
    finally:
        h.stop()
        gc.set_threshold(*old)
    assert gc.isenabled() == was


def test_hot_path_gc_is_counted_across_services():
    was = gc.isenabled()
    a, b = rt.HotPathGC(), rt.HotPathGC()
    a.start()
    b.start()
    a.stop()
    assert not gc.isenabled()  # b still runs
    b.stop()
    assert gc.isenabled() == was
    off = rt.HotPathGC(enabled=False)
    off.start()
    assert gc.isenabled() == was
    off.idle()
    assert sum(off.collections) == 0
    off.stop()


class _GarbageController:
    """Wraps a controller: its step also leaves reference cycles behind (as a Python-heavy step might)."""

    def __init__(self, inner, n: int):
        self.inner = inner
        self.make = _Cycles(n)

    def step(self, meas, pose):
        self.make()
        return self.inner.step(meas, pose)

    def reset(self):
        self.inner.reset()

    def __getattr__(self, name):
        return getattr(self.inner, name)


@pytest.mark.parametrize("managed", [True, False])
def test_service_runs_no_collection_during_a_step(managed):
    from test_service_support import Rig

    old = gc.get_threshold()
    gc.set_threshold(200, 10, 10)
    try:
        with Rig(particles=100, manage_gc=managed) as rig:
            rig.service.controller = _GarbageController(rig.controller, 400)
            rig.wait(lambda: rig.service.stats.updates >= 40, 120, "40 updates")
        g = rig.service.summary()["gc"]
    finally:
        gc.set_threshold(*old)
    if managed:
        assert g["during_steps"] == 0 and sum(g["collections"]) > 0
    else:  # the automatic collector runs wherever the allocations cross its threshold: in the steps too
        assert g["during_steps"] > 0 and sum(g["collections"]) == 0
