"""Foxglove live view (companion.telemetry.foxglove): a running demo and a replay seen through
Foxglove's own WebSocket client (``@foxglove/ws-protocol`` under Node, installed into tests/node
by ``npm install`` as tests/test_mcap_node.py does; skipped where Node/npm or the registry is
missing), the forwarder that never blocks, and the layout file against the topic table.

All servers listen on 127.0.0.1 port 0 (a free port, read from the line the command prints).
"""

from __future__ import annotations

import hashlib
import json
import re
import shutil
import subprocess
import sys
import threading
from multiprocessing.connection import Listener
from pathlib import Path

import pytest

from companion.telemetry import logreader
from companion.telemetry.foxglove import FoxgloveForwarder, parse_address
from protocols import topics as T
from protocols.errors import FieldError

PY = sys.executable
ROOT = Path(__file__).resolve().parents[1]
NODE_DIR = Path(__file__).resolve().parent / "node"
CLIENT = NODE_DIR / "foxglove_client.mjs"
LAYOUT = ROOT / "protocols" / "foxglove" / "layout.json"


# --------------------------------------------------------------------------------------------
# helpers


@pytest.fixture(scope="module")
def node() -> str:
    node, npm = shutil.which("node"), shutil.which("npm")
    if not node or not npm:
        pytest.skip("node/npm not available")
    if (
        not (NODE_DIR / "node_modules" / "@foxglove" / "ws-protocol").exists()
        or not (NODE_DIR / "node_modules" / "ws").exists()
    ):
        try:
            proc = subprocess.run(
                [npm, "install", "--prefix", str(NODE_DIR), "--no-audit", "--no-fund"],
                capture_output=True,
                text=True,
                timeout=300,
            )
        except subprocess.TimeoutExpired:
            pytest.skip("npm install timed out")
        if proc.returncode != 0:
            pytest.skip(f"npm install failed (offline?): {proc.stderr.strip()[-300:]}")
    return node


class Command:
    """A companion command in the background; ``url`` waits for the server line it prints."""

    def __init__(self, argv: list[str], cwd: Path) -> None:
        self.proc = subprocess.Popen(
            [PY, "-m", "companion", *argv], cwd=cwd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
        )
        self.stderr: list[str] = []
        self._url: str | None = None
        self._seen = threading.Event()
        threading.Thread(target=self._read_stderr, daemon=True).start()

    def _read_stderr(self) -> None:
        for line in self.proc.stderr:
            self.stderr.append(line)
            m = re.search(r"Foxglove: serving on (ws://\S+)", line)
            if m and self._url is None:
                self._url = m.group(1)
                self._seen.set()
        self._seen.set()

    def url(self, timeout: float = 120.0) -> str:
        self._seen.wait(timeout)
        assert self._url, "no server line:\n" + "".join(self.stderr)
        return self._url

    def finish(self, timeout: float = 180.0) -> dict:
        out, _ = self.proc.communicate(timeout=timeout)
        assert self.proc.returncode == 0, "".join(self.stderr)[-3000:]
        return json.loads(out)


def viewer(node: str, url: str, *args: str) -> subprocess.Popen:
    return subprocess.Popen(
        [node, str(CLIENT), url, *args], cwd=NODE_DIR, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )


def viewer_report(proc: subprocess.Popen, timeout: float = 120.0) -> dict:
    out, err = proc.communicate(timeout=timeout)
    assert proc.returncode == 0, err
    return json.loads(out)


def recorded(path: str | Path) -> list[logreader.LogMessage]:
    return list(logreader.read_messages(path).messages)


def is_contiguous_run(part: list, whole: list) -> bool:
    """``part`` equals ``whole[i:i + len(part)]`` for some i."""
    n = len(part)
    return any(whole[i : i + n] == part for i in range(len(whole) - n + 1))


# --------------------------------------------------------------------------------------------
# without Node


def test_address_parsing():
    assert parse_address(None) == ("127.0.0.1", 8765)
    assert parse_address("") == ("127.0.0.1", 8765)
    assert parse_address("9000") == ("127.0.0.1", 9000)
    assert parse_address("0.0.0.0:8766") == ("0.0.0.0", 8766)
    assert parse_address("[::1]:8765") == ("::1", 8765)
    for bad in ("host:", "x", "70000", "h:-1"):
        with pytest.raises(FieldError) as e:
            parse_address(bad)
        assert e.value.field == "--foxglove"


def test_a_taken_port_is_one_clear_error(tmp_path):
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        proc = subprocess.run(
            [
                PY,
                "-m",
                "companion",
                "demo",
                "--scenario",
                "simple",
                "--particles",
                "50",
                "--max-time",
                "1",
                "--no-zenoh",
                "--no-log",
                "--foxglove",
                f"127.0.0.1:{port}",
            ],
            cwd=ROOT,
            capture_output=True,
            text=True,
            timeout=120,
        )
    assert proc.returncode == 2
    assert "--foxglove" in proc.stderr and str(port) in proc.stderr


def test_the_forwarder_never_blocks_when_the_server_process_stops_reading():
    """A relay that accepts the connection and then never reads: ``write`` keeps returning, the
    queue stays within its byte bound, and what it cannot keep is dropped and counted."""
    key = b"k" * 32
    with Listener(family="AF_UNIX", authkey=key) as listener:
        accepted = []
        t = threading.Thread(target=lambda: accepted.append(listener.accept()), daemon=True)
        t.start()
        fw = FoxgloveForwarder("v1", listener.address, key, queue_bytes=1 << 20)
        t.join(10)
        data = b"x" * 10_000
        n = 2000  # 20 MB: far beyond the socket's buffer and the 1 MB queue
        for i in range(n):
            fw.write("scene", i, data)
        assert fw._queued_bytes <= 1 << 20
        assert fw.drops > 0
        accepted[0].close()  # the relay goes away: the next send fails, and what is left is counted
        for i in range(10):
            fw.write("setpoint", n + i, b"{}")
        fw.close(timeout=10)
        assert fw.failed is not None
        assert fw.forwarded + fw.drops == n + 10
        fw.write("setpoint", 0, b"{}")  # after the failure: dropped and counted, no error
        assert fw.drops == n + 11 - fw.forwarded


def test_layout_names_only_topics_the_service_publishes():
    layout = json.loads(LAYOUT.read_text())
    published = {T.mcap_topic("v1", t): T.topic(t).schema for t in T.TOPICS}
    scripts = layout.get("userNodes", {})
    script_outputs = {}
    referenced: list[tuple[str, str | None]] = []  # (topic, first field or None)
    for node_ in scripts.values():
        src = node_["sourceCode"]
        inputs = json.loads(re.search(r"export const inputs = (\[[^\]]*\]);", src).group(1))
        output = re.search(r'export const output = "([^"]+)";', src).group(1)
        script_outputs[output] = node_
        referenced += [(t, None) for t in inputs]

    def path_ref(value: str) -> None:
        m = re.match(r"^(/[^.{\[]+)(?:\.([A-Za-z_][A-Za-z0-9_]*))?", value)
        assert m, value
        referenced.append((m.group(1), m.group(2)))

    for _panel, cfg in layout["configById"].items():
        for topic in cfg.get("topics", {}):
            referenced.append((topic, None))
        for p in cfg.get("paths", []):
            path_ref(p["value"])
        for key in ("topicPath", "topicToRender"):
            if cfg.get(key):
                path_ref(cfg[key])
    assert referenced
    for topic, field in referenced:
        if topic in script_outputs:  # made in the viewer by the layout's own script
            assert field == "d_des"
            continue
        assert topic in published, f"layout names {topic}, which the service does not publish"
        if field is not None:
            assert field in T.load_schema(published[topic])["properties"], f"{topic} has no field {field}"
    # what the issue asks the layout to show
    plotted = {p["value"] for cfg in layout["configById"].values() for p in cfg.get("paths", [])}
    assert {"/v1/pose.v", "/v1/setpoint.yaw_rate", "/v1/sensor.d", "/studio_script/v1/d_des.d_des"} <= plotted
    assert layout["configById"]["3D!companion"]["followTf"] == "map"
    assert layout["configById"]["RosOut!log"]["topicToRender"] == "/v1/log"
    # every panel of the mosaic is configured and every configured panel is placed
    placed = set()

    def walk(node_):
        if isinstance(node_, str):
            placed.add(node_)
        else:
            walk(node_["first"])
            walk(node_["second"])

    walk(layout["layout"])
    assert placed == set(layout["configById"])


# --------------------------------------------------------------------------------------------
# with Foxglove's own client


def test_a_running_demo_in_foxglove_s_client(tmp_path, node):
    """Two vehicles on one server, a reading viewer and a viewer that never reads: every
    recorded channel advertised with its schema, scene and setpoints valid against the project's
    schemas, and each vehicle's setpoints an unbroken run of those its MCAP log recorded."""
    demo = Command(
        [
            "demo",
            "--json",
            "--vehicles",
            "2",
            "--scenario",
            "simple",
            "--particles",
            "200",
            "--realtime",
            "--max-time",
            "8",
            "--no-zenoh",
            "--log-dir",
            str(tmp_path),
            "--foxglove",
            "127.0.0.1:0",
        ],
        ROOT,
    )
    url = demo.url()
    # the viewers outlast the demo (which closes them): with a cold numba cache its start-up
    # alone took 88 s on a 2-core machine, longer than the 90 s a reader once had
    stalled = viewer(node, url, "--stall", "--seconds", "240")
    reader = viewer(node, url, "--keep", "setpoint,scene", "--seconds", "240")
    try:
        summary = demo.finish()
        got = viewer_report(reader)
    finally:
        for p in (stalled, reader):
            if p.poll() is None:
                p.kill()
                p.communicate()
    assert got["opened"] and got["protocol"] == "foxglove.sdk.v1", got
    assert got["errors"] == [], got["errors"]
    assert got["reason"] == "closed"  # the demo's end closed the server
    advertised = {c["topic"]: c for c in got["channels"]}
    vehicles = summary["vehicles"]
    assert [v["vehicle"] for v in vehicles] == ["v1", "v2"]
    channels_in_logs = {}
    for v in vehicles:
        assert v["foxglove_drops"] == 0 and v["foxglove_errors"] == 0 and v["foxglove_forwarded"] > 0
        for m in recorded(v["log_path"]):
            channels_in_logs[m.channel] = m.schema
    assert set(advertised) == set(channels_in_logs)  # one server, both vehicles, apart by prefix
    assert {t.split("/")[1] for t in advertised} == {"v1", "v2"}
    for topic, schema in channels_in_logs.items():
        c = advertised[topic]
        assert (c["schemaName"], c["encoding"], c["schemaEncoding"]) == (schema, "json", "jsonschema")
        assert c["schema"] == T.schema_bytes(schema).decode()
    for v in vehicles:
        name = v["vehicle"]
        scenes = [json.loads(m["text"]) for m in got["messages"] if m["topic"] == f"/{name}/scene"]
        setpoints = [m for m in got["messages"] if m["topic"] == f"/{name}/setpoint"]
        assert scenes and len(setpoints) >= 20, (len(scenes), len(setpoints))
        for s in scenes:
            T.validate("scene", s)
        for s in setpoints:
            T.validate("setpoint", json.loads(s["text"]))
        rec = [m for m in recorded(v["log_path"]) if m.topic == "setpoint"]
        rec_text = [m.data.decode() for m in rec]
        got_text = [m["text"] for m in setpoints]
        assert is_contiguous_run(got_text, rec_text), "setpoints are not an unbroken run of the recorded ones"
        # stamped with their recorded log time
        times = {m.data.decode(): m.log_time for m in rec}
        assert all(int(m["log_time"]) == times[m["text"]] for m in setpoints)
    # the vehicles flew as without a viewer: both at the end of their time, no collision
    assert summary["collisions"] == 0
    assert all(v["stop_reason"] == "max time" for v in vehicles)


def test_replay_serves_a_log_in_order_at_five_times_speed(tmp_path, node):
    sim = subprocess.run(
        [
            PY,
            "-m",
            "companion",
            "simulate",
            "--json",
            "--scenario",
            "simple",
            "--particles",
            "200",
            "--max-time",
            "10",
            "--log-dir",
            str(tmp_path),
        ],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=180,
    )
    assert sim.returncode == 0, sim.stderr
    log = json.loads(sim.stdout)["log_path"]
    msgs = recorded(log)
    rep = Command(["replay", log, "--foxglove", "127.0.0.1:0", "--rate", "5", "--wait", "60", "--json"], ROOT)
    url = rep.url()
    reader = viewer(node, url, "--seconds", "90")
    try:
        result = rep.finish()
        got = viewer_report(reader)
    finally:
        if reader.poll() is None:
            reader.kill()
            reader.communicate()
    assert result["viewer"] is True and result["errors"] == 0
    assert result["published"] == len(msgs)
    # every recorded message, in the recorded order, with its bytes and its log time
    want = [(m.channel, m.log_time, hashlib.sha1(m.data).hexdigest()) for m in msgs]
    have = [(m["topic"], int(m["log_time"]), m["sha1"]) for m in got["messages"]]
    assert have == want
    # paced at 5x: never ahead of the recorded spacing divided by 5 (the SDK's sending can only
    # delay a message); how close to 5x it came is printed, not asserted (a shared machine)
    span_s = (msgs[-1].log_time - msgs[0].log_time) / 1e9
    assert result["wall_s"] >= span_s / 5
    t0_recv = got["messages"][0]["recv_ms"]
    t0_log = msgs[0].log_time
    ahead = max((m.log_time - t0_log) / 1e9 / 5 - (r["recv_ms"] - t0_recv) / 1e3 for m, r in zip(msgs, got["messages"]))
    print(
        f"replay --rate 5: log span {span_s:.2f} s served in {result['wall_s']:.2f} s "
        f"({span_s / result['wall_s']:.2f}x); viewer at most {ahead * 1e3:.0f} ms ahead of the 5x schedule"
    )
