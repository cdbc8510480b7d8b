"""Under load: a busy companion computer changes neither a lockstep run nor its log, and a live run
counts what it drops.

- A slow control update (what a saturated machine makes of one) does not look like a silent
  vehicle in lockstep: the timeouts count on the vehicle's clock (``ServiceConfig.lockstep``), and
  the SITL waits for a client that answers every reading (``lockstep_guard_s``).
- ``companion demo`` in lockstep beside as many busy processes as cores (started and stopped here)
  commands exactly the setpoints of an idle run, and its log holds every update.
- ``companion run`` against ``companion sim`` beside the same busy processes: the reading ->
  setpoint latency is measured and printed (``-s``), never asserted; what the log dropped is
  counted the same way in the summary and in the file's end record.

Timing is reported, not asserted: the machine is shared.
"""

from __future__ import annotations

import json
import math
import os
import signal
import socket
import subprocess
import sys
import time
from contextlib import contextmanager
from pathlib import Path

import pytest
from test_service_support import Rig

from companion.commands.replay.info import info as replay_info
from companion.telemetry import logreader

ROOT = Path(__file__).resolve().parents[1]
N_HOGS = os.cpu_count() or 2


# a busy loop that also ends when the test process is gone (a killed pytest leaves no hog behind)
HOG = "import os\nparent = os.getppid()\nwhile os.getppid() == parent:\n    for _ in range(1_000_000): pass\n"


@contextmanager
def cpu_hogs(n: int = N_HOGS):
    """``n`` busy processes (one per core by default), stopped (by their own pids) on exit."""
    procs = [subprocess.Popen([sys.executable, "-c", HOG]) for _ in range(n)]
    try:
        time.sleep(0.3)  # let them start spinning
        yield procs
    finally:
        for p in procs:
            p.kill()
        for p in procs:
            p.wait()


# --- a slow update in lockstep ------------------------------------------------------------------


class SlowOnce:
    """Wraps a controller: one ``step`` takes ``stall_s`` longer (a starved update)."""

    def __init__(self, inner, at_step: int, stall_s: float):
        self.inner, self.at_step, self.stall_s, self.n = inner, at_step, stall_s, 0

    def __getattr__(self, name):
        return getattr(self.inner, name)

    def step(self, meas, pose):
        self.n += 1
        if self.n == self.at_step:
            time.sleep(self.stall_s)
        return self.inner.step(meas, pose)

    def reset(self):
        self.inner.reset()


@pytest.mark.parametrize("lockstep", [True, False])
def test_a_stalled_update_is_not_a_lost_link_in_lockstep(lockstep):
    """A 4 s stall of one update (longer than the 3 s link and 0.5 s sensor timeouts), the SITL
    waiting for its answer (the guard): a service told it is lockstep keeps commanding the same
    run; one on wall-clock timeouts (the previous behaviour) takes its own stall for a lost link."""
    with Rig(lockstep_guard_s=30.0, lockstep=lockstep) as rig:
        rig.service.controller = SlowOnce(rig.controller, at_step=20, stall_s=4.0)
        rig.engaged_and_moving()

        def states():
            return [tr.new.value for tr in rig.service.engagement.history]

        if lockstep:
            rig.wait(lambda: rig.service.controller.n > 40, 60, "40 updates")
            assert "link_lost" not in states() and "sensor_stale" not in states(), (states(), rig.lines)
            assert rig.service.stats.controller_resets == 0
            c = rig.sitl.counters
            assert c["lockstep_timeouts"] == 0 and c["lockstep_guard_fired"] == 0, c
            assert 4.0 <= c["lockstep_wait_s_max"] < 30.0, c  # the SITL says how long it waited
        else:
            rig.wait(lambda: "link_lost" in states() or "sensor_stale" in states(), 30, "a wall-clock timeout")


def test_a_reading_sent_armed_in_guided_is_answered_when_commanding_begins_later():
    """The vehicle is armed in GUIDED (a lockstep SITL now waits on every reading) while the
    service still reads the fence: the reading that arrives in between is answered as soon as
    commanding begins, not left to the 30 s guard. The fence's answers are held back here until
    such a reading has come (the order a busy machine's batching can give)."""
    from companion.mavlink.link import DistanceReading, MissionMessage, VehicleHeartbeat

    with Rig(lockstep_guard_s=30.0, lockstep=True) as rig:
        svc, held, seen = rig.service, [], {"engaged": False, "reading": False}
        on_event = svc._on_event

        def reorder(ev, now):
            if isinstance(ev, VehicleHeartbeat) and ev.armed and ev.guided:
                seen["engaged"] = True
            if isinstance(ev, DistanceReading) and seen["engaged"]:
                seen["reading"] = True
            if isinstance(ev, MissionMessage) and not seen["reading"]:
                held.append(ev)
                return
            on_event(ev, now)

        use_reading = svc._use_reading

        def then_the_fence(r, now):
            use_reading(r, now)
            while held and seen["reading"]:
                on_event(held.pop(0), now)

        svc._on_event, svc._use_reading = reorder, then_the_fence
        rig.engaged_and_moving(timeout=25.0)
        c = rig.sitl.counters
        assert seen["reading"], "no reading came between the armed heartbeat and the fence's answer"
        assert c["lockstep_guard_fired"] == 0 and c["lockstep_wait_s_max"] < 5.0, c


def test_lockstep_guard_fires_once_for_a_client_that_went_away(capfd):
    """A client that answered every reading and then stops: the SITL waits the guard once, says
    so, then steps on at ``lockstep_timeout_s`` per reading."""
    with Rig(lockstep_guard_s=2.0, lockstep=True) as rig:
        rig.engaged_and_moving()
        before = rig.sitl.counters
        rig.service.request_stop()
        rig.thread.join(10.0)
        t = rig.sitl.time_s
        rig.wait_sim(t + 1.5, 30)
        c = rig.sitl.counters
        assert c["lockstep_guard_fired"] == before["lockstep_guard_fired"] + 1, (before, c)
        assert c["lockstep_timeouts"] >= before["lockstep_timeouts"] + 3, (before, c)
    assert "no setpoint answered the reading" in capfd.readouterr().err


# --- lockstep demo beside busy processes ----------------------------------------------------------


def _demo(tmp_path: Path, name: str) -> tuple[dict, float]:
    cmd = [
        sys.executable,
        "-m",
        "companion",
        "demo",
        "--json",
        "--scenario",
        "simple",
        "--particles",
        "300",
        "--laps",
        "0.2",
        "--max-time",
        "20",
        "--no-zenoh",
        "--log-dir",
        str(tmp_path / name),
        "--plot",
        str(tmp_path / f"{name}.png"),
    ]
    t0 = time.monotonic()
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=300, cwd=ROOT)
    wall = time.monotonic() - t0
    assert out.returncode == 0, out.stderr
    return json.loads(out.stdout), wall


def _setpoints(log: str) -> list[tuple[float, float]]:
    return [(m["v"], m["yaw_rate"]) for m in (x.decode() for x in logreader.read_messages(log, ["setpoint"]).messages)]


def test_lockstep_demo_beside_busy_processes_is_the_idle_run(tmp_path):
    idle, idle_cmd = _demo(tmp_path, "idle")
    with cpu_hogs():
        busy, busy_cmd = _demo(tmp_path, "busy")
    for s in (idle, busy):
        assert s["stop_reason"] == "laps", s["stop_reason"]
        assert s["link_lost"] == 0 and s["controller_resets"] == 0 and s["final_state"] == "stopped"
        assert s["lockstep_timeouts"] == 0 and s["lockstep_guard_fired"] == 0 and s["log_dropped"] == 0
        assert s["collisions"] == 0 and s["min_clearance_m"] >= 0.3
        i = replay_info(s["log_path"])
        assert i["complete"] and i["end"]["dropped"] == 0 and i["end"]["closed_by"] == "service", i["end"]
        assert i["topics"]["setpoint"]["count"] == s["updates"]  # the log holds every update
    a, b = _setpoints(idle["log_path"]), _setpoints(busy["log_path"])
    assert len(a) == idle["updates"] and a == b  # the same run, setpoint for setpoint
    print(
        f"\nlockstep demo (simple, 300 particles, 0.2 lap, {N_HOGS} busy processes): {len(a)} identical setpoints;"
        f" loop {idle['wall_time_s']:.2f} s idle, {busy['wall_time_s']:.2f} s busy"
        f" ({busy['wall_time_s'] / idle['wall_time_s']:.2f}x); log closed in {idle['log_close_s']:.2f} /"
        f" {busy['log_close_s']:.2f} s; whole command {idle_cmd:.1f} / {busy_cmd:.1f} s"
    )


# --- live run beside busy processes ----------------------------------------------------------------


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_live_run_beside_busy_processes_counts_what_it_drops(tmp_path):
    port = _free_udp_port()
    py = [sys.executable, "-m", "companion"]
    with cpu_hogs():
        sim = subprocess.Popen(
            [*py, "sim", "--scenario", "simple", "--listen", f"udpin:127.0.0.1:{port}", "--json", "--duration", "120"],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            cwd=ROOT,
        )
        try:
            run = subprocess.run(
                [
                    *py,
                    "run",
                    "--connect",
                    f"udpout:127.0.0.1:{port}",
                    "--engage",
                    "--json",
                    "--particles",
                    "300",
                    "--direction",
                    "ccw",
                    "--duration",
                    "12",
                    "--no-zenoh",
                    "--log-dir",
                    str(tmp_path),
                ],
                capture_output=True,
                text=True,
                timeout=120,
                cwd=ROOT,
            )
        finally:
            sim.send_signal(signal.SIGTERM)  # the SITL prints its JSON and exits (SIGINT may come in ignored)
            sim_out, sim_err = sim.communicate(timeout=30)
    assert run.returncode == 0, run.stderr
    r = json.loads(run.stdout.strip().splitlines()[-1])
    answers = json.loads(sim_out.strip().splitlines()[-1])["answers"]
    assert r["updates"] > 20 and r["link_lost"] == 0, r
    assert answers["readings"] > 20 and math.isfinite(answers["latency_ms_p50"]), answers
    # nothing lost silently: the summary's count is the file's, and what is missing is what was counted
    i = replay_info(r["log_path"])
    assert i["end"] is not None and i["end"]["closed_by"] == "service", i["end"]
    assert i["end"]["dropped"] == r["log_dropped"] and i["complete"] == (r["log_dropped"] == 0)
    setpoints = i["topics"]["setpoint"]["count"]
    assert (
        setpoints == r["updates"]
        if r["log_dropped"] == 0
        else r["updates"] - r["log_dropped"] <= setpoints <= r["updates"]
    )
    print(
        f"\nlive run (simple, 300 particles, {N_HOGS} busy processes, 12 s): reading -> setpoint at the SITL"
        f" p50 {answers['latency_ms_p50']:.1f} ms, p99 {answers['latency_ms_p99']:.1f} ms, max"
        f" {answers['latency_ms_max']:.1f} ms; {answers['missed']} of {answers['readings']} setpoints missed"
        f" ({answers['late']} late, {answers['unanswered']} never); {r['log_dropped']} log items dropped;"
        f" log closed in {r['log_close_s']:.2f} s"
    )


# --- what a file says about its end -----------------------------------------------------------------


def test_a_live_runs_drops_are_in_the_files_end_record(tmp_path):
    """A full queue in a live run drops the oldest items: counted on the hub, in the file's "end"
    record, and ``replay --info`` does not call the file complete."""
    from companion.telemetry import messages as tel
    from companion.telemetry.process import TelemetryProcess

    path = tmp_path / "live.mcap"
    hub = TelemetryProcess("v1", path=path, when_full="drop", queue_size=8)
    try:
        with hub._send_lock:  # the feeder cannot hand anything over meanwhile: the queue overflows
            for i in range(100):
                hub.emit("log", i, tel.log_message(i, tel.LOG_INFO, f"m{i}"))
        assert hub.drops > 0 and hub.dropped == hub.drops
    finally:
        hub.close()
    i = replay_info(path)
    assert i["closed"] and not i["complete"] and "dropped" in i["error"]
    assert i["end"]["dropped"] == hub.drops and i["end"]["queue_full"] == hub.drops
    assert i["end"]["messages"] == i["messages"] == 100 - hub.drops


def test_a_file_whose_service_went_away_is_not_complete(tmp_path):
    path = tmp_path / "orphan.mcap"
    script = (
        f"import os, sys\nsys.path.insert(0, {str(ROOT)!r})\n"
        "from companion.telemetry import messages as tel\nfrom companion.telemetry.process import TelemetryProcess\n"
        f"hub = TelemetryProcess('v1', path={str(path)!r}, when_full='wait')\n"
        "for i in range(20):\n    hub.emit('log', i, tel.log_message(i, tel.LOG_INFO, 'm%d' % i))\n"
        "hub.flush(30.0)\nprint(hub._proc.pid, flush=True)\nos._exit(0)\n"
    )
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
    i = replay_info(path)
    assert i["closed"] and i["messages"] == 20  # everything it was handed is there ...
    assert not i["complete"] and i["end"]["closed_by"].startswith("telemetry process"), i["end"]  # ... but not the end
