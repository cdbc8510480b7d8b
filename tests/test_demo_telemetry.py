"""A running demo seen from outside: an independent Zenoh subscriber, replay --verify of its log,
and a three-vehicle fleet in `companion watch`.

The subscriber is a separate process written only against ``zenoh``, ``jsonschema`` and the
schema files in ``protocols/schemas/telemetry`` (no project code). All Zenoh traffic stays on an
explicit loopback endpoint with multicast scouting off.
"""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap
import time
from pathlib import Path

from companion.telemetry.publisher import free_tcp_port
from protocols import topics as T

PY = sys.executable

SUBSCRIBER = textwrap.dedent(
    """
    import json, pathlib, sys, time
    import jsonschema, zenoh
    endpoint, schema_dir, quiet_s = sys.argv[1], pathlib.Path(sys.argv[2]), float(sys.argv[3])
    validators, report = {}, {"topics": {}, "keys": [], "invalid": [], "alive": [], "setpoint_t_ns": []}
    last = [time.monotonic()]
    def validator(name):
        if name not in validators:
            schema = json.loads((schema_dir / f"{name}.json").read_text())
            validators[name] = jsonschema.validators.validator_for(schema)(schema)
        return validators[name]
    def on_sample(s):
        last[0] = time.monotonic()
        key = str(s.key_expr)
        if key not in report["keys"]:
            report["keys"].append(key)
        topic = key.split("/", 2)[2]
        enc = str(s.encoding)
        report["topics"][topic] = report["topics"].get(topic, 0) + 1
        try:
            msg = json.loads(s.payload.to_bytes())
            if topic == "setpoint":
                report["setpoint_t_ns"].append(msg["t_ns"])
            validator(enc.split(";", 1)[1]).validate(msg)
        except Exception as exc:
            report["invalid"].append([topic, enc, str(exc)[:200]])
    def on_alive(s):
        if str(s.key_expr) not in report["alive"]:
            report["alive"].append(str(s.key_expr))
    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("listen/endpoints", json.dumps([endpoint]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    with zenoh.open(conf) as session:
        sub = session.declare_subscriber("companion/**", on_sample)
        alive = session.liveliness().declare_subscriber("companion/*/alive", on_alive)
        print("ready", flush=True)
        started = time.monotonic()
        while time.monotonic() - last[0] < quiet_s or (not report["topics"] and time.monotonic() - started < 120):
            time.sleep(0.05)
    print(json.dumps(report), flush=True)
    """
)

# every topic a pf demo publishes on every run (log only appears on depletion or recovery)
EXPECTED = {
    "sensor",
    "pose",
    "tf",
    "estimate",
    "particles",
    "plan",
    "setpoint",
    "truth",
    "scene",
    "scene/obstacle",
    "status",
    "mavlink/in",
    "mavlink/out",
}


def _zenoh_file(tmp_path: Path, connect: str) -> Path:
    f = tmp_path / "zenoh.json5"
    f.write_text(
        json.dumps(
            {
                "mode": "peer",
                "connect": {"endpoints": [connect]},
                "listen": {"endpoints": []},
                "scouting": {"multicast": {"enabled": False}},
            }
        )
    )
    return f


def test_independent_subscriber_sees_every_topic_of_a_demo_and_its_log_verifies(tmp_path):
    script = tmp_path / "sub.py"
    script.write_text(SUBSCRIBER)
    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    sub = subprocess.Popen(
        [PY, str(script), ep, str(T.SCHEMA_DIR), "3"], stdout=subprocess.PIPE, text=True, cwd=tmp_path
    )
    try:
        assert sub.stdout.readline().strip() == "ready"
        demo = subprocess.run(
            # 60 s of lockstep flight (a few s of wall time): scene/obstacle, which is sent every
            # 10 s of it for late subscribers, goes out often enough after the route exists
            [
                PY,
                "-m",
                "companion",
                "demo",
                "--json",
                "--scenario",
                "simple",
                "--particles",
                "200",
                "--max-time",
                "60",
                "--zenoh-config",
                str(_zenoh_file(tmp_path, ep)),
                "--log-dir",
                str(tmp_path),
            ],
            capture_output=True,
            text=True,
            timeout=300,
            cwd=tmp_path,
        )
        assert demo.returncode == 0, demo.stderr
        summary = json.loads(demo.stdout)
        report = json.loads(sub.communicate(timeout=60)[0].strip().splitlines()[-1])
    finally:
        sub.kill()
    assert EXPECTED <= set(report["topics"]), sorted(report["topics"])
    assert report["invalid"] == []
    assert all(k.startswith("companion/v1/") for k in report["keys"])
    assert "companion/v1/alive" in report["alive"]
    # Zenoh drops what is published before the route to the subscriber exists, and (seen here)
    # sometimes the last few hundred ms when the demo's session closes; in between nothing is
    # lost: the setpoints received are one unbroken run of the log's (the log itself is complete)
    from companion.telemetry.logreader import read_messages

    logged = [m.decode()["t_ns"] for m in read_messages(summary["log_path"], topics=["setpoint"]).messages]
    got = report["setpoint_t_ns"]
    assert got and got[0] in logged
    start = logged.index(got[0])
    assert got == logged[start : start + len(got)]
    assert len(logged) == summary["updates"]
    # the same run replays bit for bit from its log
    rep = subprocess.run(
        [PY, "-m", "companion", "replay", summary["log_path"], "--verify", "--json"],
        capture_output=True,
        text=True,
        timeout=300,
        cwd=tmp_path,
    )
    assert rep.returncode == 0, rep.stdout + rep.stderr
    v = json.loads(rep.stdout)
    assert v["verified"] and v["setpoints"] == summary["updates"] and v["first_divergence"] is None


def test_three_vehicles_share_one_zenoh_network_and_watch_shows_them(tmp_path):
    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    router = subprocess.Popen(
        [PY, "-m", "companion", "router", "--listen", ep, "--no-scouting", "--duration", "60"],
        stdout=subprocess.PIPE,
        text=True,
        cwd=tmp_path,
    )
    try:
        assert "listening" in router.stdout.readline()
        demo = subprocess.Popen(
            [
                PY,
                "-m",
                "companion",
                "demo",
                "--json",
                "--vehicles",
                "3",
                "--scenario",
                "simple",
                "--particles",
                "200",
                "--realtime",
                "--max-time",
                "12",
                "--no-log",
                "--zenoh-config",
                str(_zenoh_file(tmp_path, ep)),
            ],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            cwd=tmp_path,
        )
        time.sleep(4.0)  # the vehicles are up and publishing (real time, 12 s of flight)
        watch = subprocess.run(
            [PY, "-m", "companion", "watch", "--connect", ep, "--no-scouting", "--duration", "4", "--json"],
            capture_output=True,
            text=True,
            timeout=60,
            cwd=tmp_path,
        )
        out, err = demo.communicate(timeout=120)
    finally:
        router.kill()
    assert demo.returncode == 0, err
    assert watch.returncode == 0, watch.stderr
    snap = json.loads(watch.stdout.strip().splitlines()[-1])
    rows = snap["vehicles"] if isinstance(snap, dict) and "vehicles" in snap else snap
    names = sorted(r["vehicle"] for r in rows) if isinstance(rows, list) else sorted(rows)
    assert names == ["v1", "v2", "v3"], snap
    fleet = json.loads(out)
    assert fleet["n_vehicles"] == 3 and all(v["collisions"] == 0 for v in fleet["vehicles"])
