"""MAVProxy as the ground station, against the built-in SITL and the service: it uploads the mission
and the fence from plan files (``wp load``, ``fence load``), flies AUTO, pauses and continues the
companion (``long DO_PAUSE_CONTINUE`` to component 191) and prints the companion's STATUSTEXT.
Skipped where MAVProxy is not installed (``pip install MAVProxy``, in the ``test`` extra)."""

from __future__ import annotations

import importlib.util
import os
import queue
import shutil
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from mission_support import D0, FENCE_CLEAR, MissionRig, fence_zones, mission_items

from protocols import mission as pm
from sim.vehicle_mission import HOME_LAT_E7, HOME_LON_E7


def _mavproxy() -> list[str]:
    if importlib.util.find_spec("MAVProxy") is None:
        pytest.skip("MAVProxy is not installed (pip install MAVProxy)")
    exe = shutil.which("mavproxy.py") or str(Path(sys.executable).parent / "mavproxy.py")
    if not Path(exe).is_file():
        pytest.skip("mavproxy.py not found next to this Python")
    return [sys.executable, exe]


class Console:
    """MAVProxy's console over a pipe: commands in, lines out (a reader thread)."""

    def __init__(self, cmd: list[str], cwd: Path):
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        self.proc = subprocess.Popen(
            cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=cwd, env=env
        )
        self.lines: list[str] = []
        self._q: queue.Queue[str] = queue.Queue()
        self._t = threading.Thread(target=self._read, daemon=True)
        self._t.start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            self.lines.append(line.rstrip())
            self._q.put(line)

    def send(self, line: str) -> None:
        assert self.proc.stdin is not None
        self.proc.stdin.write(line + "\n")
        self.proc.stdin.flush()

    def seen(self, fragment: str) -> bool:
        return any(fragment in ln for ln in self.lines)

    def close(self) -> None:
        if self.proc.poll() is None:
            try:
                self.send("exit")
                self.proc.wait(10)
            except (OSError, subprocess.TimeoutExpired):
                self.proc.kill()
                self.proc.wait(5)


def test_mavproxy_loads_the_plan_flies_auto_and_pauses_the_companion(tmp_path):
    cmd = _mavproxy()
    origin = (HOME_LAT_E7, HOME_LON_E7)  # the built-in SITL's home is its local origin
    items = [it.with_seq(i) for i, it in enumerate(mission_items(origin))]
    (tmp_path / "mission.txt").write_text(pm.write_plan(items))
    (tmp_path / "fence.txt").write_text(pm.write_plan(pm.fence_items(fence_zones(origin, FENCE_CLEAR))))
    with MissionRig(laps=1.0, on_complete="continue") as rig:
        con = Console(
            [
                *cmd,
                f"--master=udpout:127.0.0.1:{rig.sitl.port}",
                "--default-modules=wp,fence,mode,cmdlong,arm,param,rally",
                f"--state-basedir={tmp_path}",
            ],
            tmp_path,
        )
        try:

            def until(pred, timeout, what):
                end = time.monotonic() + timeout
                while time.monotonic() < end:
                    rig.gs.pump(0.02)  # (the rig's own ground station keeps its view current)
                    if pred():
                        return
                    assert con.proc.poll() is None, "\n".join(con.lines[-30:])
                raise AssertionError(f"timed out waiting for {what}: " + "\n".join(con.lines[-30:]))

            until(lambda: con.seen("Detected vehicle"), 60, "MAVProxy to see the vehicle")
            time.sleep(3.0)  # its own start-up download of the mission and fence must be over first
            con.send("wp load mission.txt")
            until(lambda: con.seen("TYPE_MISSION: ACCEPTED"), 30, "the mission uploaded")
            con.send("fence load fence.txt")
            until(lambda: con.seen("TYPE_FENCE: ACCEPTED"), 30, "the fence uploaded")
            until(lambda: rig.service.fence_state == "loaded", 30, "the service to read the fence")
            con.send("mode auto")
            con.send("arm throttle")
            until(lambda: rig.state == "commanding", 120, "the hand-over")
            until(lambda: rig.sitl.truth().v > 0.3, 60, "following at speed")
            con.send("set target_component 191")
            con.send("long DO_PAUSE_CONTINUE 0")
            until(lambda: rig.state == "paused", 30, "paused by MAVProxy")
            until(lambda: rig.sitl.truth().v < 0.005, 60, "stopped")
            con.send("long DO_PAUSE_CONTINUE 1")
            until(lambda: rig.state == "commanding", 30, "continued by MAVProxy")
            until(lambda: rig.state == "completed", 300, "the lap and the hand-back")
            until(lambda: rig.sitl.link.runner.state == 5, 300, "the rest of the mission")
            until(lambda: con.seen("DO_PAUSE_CONTINUE: ACCEPTED"), 10, "MAVProxy's ACKs")
        finally:
            con.close()
        truth = rig.sitl.truth()
        assert truth.collisions == 0 and truth.min_clearance >= D0
        out = "\n".join(con.lines)
        assert out.count("DO_PAUSE_CONTINUE: ACCEPTED") >= 2, out[-3000:]
        # MAVProxy shows the companion's STATUSTEXT
        assert "paused: holding in place" in out and "handing back" in out, out[-3000:]
