"""Telemetry over Zenoh: schemas, builders, a subscriber process that knows only zenoh and the
schema files, liveliness, queryables, non-blocking publish, watch and router.

Every session uses explicit loopback endpoints on free ports with multicast scouting off, so the
tests neither need nor disturb anything else on the machine.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
import textwrap
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from companion.core.types import Estimate, Measurement, PlanDiagnostics, Pose, Setpoint, StepResult
from companion.telemetry import messages as tel
from companion.telemetry.hub import TelemetryHub
from companion.telemetry.publisher import TelemetryPublisher, free_tcp_port, zenoh_config
from companion.telemetry.scene import convergence_halfdisk
from protocols import topics as T

ROOT = Path(__file__).resolve().parents[1]
PY = sys.executable


def make_step(i: int = 0, hypotheses: bool = True, plan: bool = True, depleted: bool = False, recovery: bool = False):
    """Hand-made (Measurement, Pose, StepResult) of step i: 500 hypotheses of 21 points,
    22 candidates of 16 positions (infeasible ones with +inf cost, one NaN lambda)."""
    t = 0.1 * i
    m = Measurement(t=t, d=1.2 + 0.001 * i, side=1 if i % 7 else -1)
    p = Pose(t=t, x=0.05 * i, y=1.0, theta=0.3 + 0.01 * i, v=0.4)
    est = Estimate(0.1, 0.05, -0.2, 0.2, 1.2, 0.05, 0.3, 0.1, 4000, 3 if depleted else 2, depleted, 0.5, 2.0)
    c, s = 22, 16
    paths = p.x + np.cumsum(np.full((c, s, 2), 0.05), axis=1)
    cost = np.linspace(-5.0, 5.0, c)
    cost[::3] = np.inf
    pl = PlanDiagnostics(
        safe_radius=0.5,
        line_angle=1.2,
        candidate_first_dv=np.full(c, 0.2),
        candidate_lambda=np.r_[np.linspace(-2.5, 2.5, c - 1), np.nan],
        candidate_cost=cost,
        candidate_feasible=np.isfinite(cost),
        candidate_paths=paths,
        chosen=2,
        chosen_path=paths[2],
        fallback=False,
        recovery=recovery,
    )
    rng = np.random.default_rng(i)
    extra = {"hypotheses": np.cumsum(rng.normal(0, 0.2, size=(500, 21, 2)), axis=1)} if hypotheses else {}
    result = StepResult(Setpoint(0.4, 0.1), est, pl if plan else None, "ok", {"estimator": 1.0, "planner": 3.0}, extra)
    return m, p, result


def make_truth(i: int = 0):
    return SimpleNamespace(
        t=0.1 * i,
        x=0.05 * i,
        y=1.0,
        theta=0.3,
        v=0.4,
        distance=1.1,
        nearest_x=0.0,
        nearest_y=2.1,
        arc=3.0,
        side=1,
        progress_m=0.05 * i,
        laps=0.01 * i,
        min_clearance=1.0,
        collisions=0,
    )


OBSTACLE = np.column_stack(
    [
        3 * np.cos(np.linspace(0, 2 * np.pi, 60, endpoint=False)),
        3 * np.sin(np.linspace(0, 2 * np.pi, 60, endpoint=False)),
    ]
)


def all_topic_messages(vehicle: str = "v1", i: int = 3) -> list[tuple[str, dict]]:
    """At least one message on every topic in protocols.topics.TOPICS."""
    m, p, r = make_step(i, depleted=True)
    msgs = tel.messages_from_step(
        vehicle,
        i * 100_000_000,
        m,
        p,
        r,
        make_truth(i),
        obstacle=OBSTACLE,
        state={"mode": "GUIDED", "armed": True, "commanding": True, "link": "ok"},
    )
    t_ns = i * 100_000_000
    msgs.append(("config", tel.config_message(vehicle, t_ns, {"estimator": {"n_particles": 5000}}, 7)))
    msgs.append(
        (
            "mavlink/in",
            tel.mavlink_frame_message("in", t_ns, bytes.fromhex("fd0900000001010000000000000000000000000000")),
        )
    )
    msgs.append(
        ("mavlink/out", tel.mavlink_frame_message("out", t_ns, bytes.fromhex("fe0900010101000000000000000000000000")))
    )
    from companion.core.fence import FenceZones

    zones = FenceZones.from_shapes([(True, [(-5.0, -5.0), (5.0, -5.0), (5.0, 5.0)])], [(False, 1.0, 0.5, 0.75)])
    msgs.extend(tel.fence_messages(t_ns, zones, 1.0, 1))
    return msgs


# --- schemas and builders ------------------------------------------------------------------


def test_every_topic_has_a_valid_schema_and_key_shapes():
    import jsonschema

    for name, topic in T.TOPICS.items():
        schema = T.schema_for(name)
        jsonschema.validators.validator_for(schema).check_schema(schema)
        assert schema["title"] == topic.schema
    assert T.zenoh_key("v1", "mavlink/in") == "companion/v1/mavlink/in"
    assert T.mcap_topic("v1", "scene/obstacle") == "/v1/scene/obstacle"
    assert T.split_zenoh_key("companion/v2/scene/obstacle") == ("v2", "scene/obstacle")
    assert T.split_mcap_topic("/v2/mavlink/out") == ("v2", "mavlink/out")
    with pytest.raises(ValueError):
        T.zenoh_key("a/b", "pose")
    with pytest.raises(KeyError):
        T.encode("nope", {})
    assert T.foxglove_time(1_500_000_001) == {"sec": 1, "nsec": 500_000_001}


def test_builders_cover_every_topic_and_validate():
    msgs = all_topic_messages()
    assert {t for t, _ in msgs} == set(T.TOPICS)
    for topic, msg in msgs:
        T.validate(topic, msg)
        data = T.encode(topic, msg)
        assert data == T.encode(topic, json.loads(data))  # deterministic, round-trips
        assert b" " not in data[:2]


def test_builders_handle_absence_and_non_finite_values():
    m, p, r = make_step(1, hypotheses=False, plan=False)
    r = StepResult(Setpoint.stop(), None, None, "invalid_measurement")
    msgs = tel.messages_from_step("v1", 5, Measurement(0.0, float("nan"), 0, False), p, r)
    topics = [t for t, _ in msgs]
    assert "estimate" not in topics and "plan" not in topics and "particles" not in topics
    for topic, msg in msgs:
        T.validate(topic, msg)
        T.encode(topic, msg)
    sensor = dict(msgs)["sensor"]
    assert sensor["d"] is None and sensor["valid"] is False
    status = dict(msgs)["status"]
    assert status["health"] == "degraded" and status["sensor"] == "invalid"
    # scene deletes what is no longer drawn, so a viewer drops stale drawings
    scene = dict(msgs)["scene"]
    assert {d["id"] for d in scene["deletions"]} >= {"safe_disk", "plan", "hypotheses"}


def test_particles_are_a_bounded_even_sample_and_sensor_pose_keep_full_precision():
    m, p, r = make_step(2)
    m = Measurement(t=0.1 + 0.2, d=1.0 / 3.0, side=1)
    msgs = dict(tel.messages_from_step("v1", 1, m, p, r))
    part = msgs["particles"]
    assert part["n_total"] == 500 and len(part["hypotheses"]) == tel.MAX_HYPOTHESES
    assert all(len(h) == 21 for h in part["hypotheses"])
    back = json.loads(T.encode("sensor", msgs["sensor"]))
    assert back["t"] == m.t and back["d"] == m.d  # bit-exact floats for replay --verify
    cands = msgs["plan"]["candidates"]
    assert cands[0]["cost"] is None and cands[-1]["lambda"] is None


def test_convergence_halfdisk_lies_in_the_safe_disk_on_the_requested_side():
    pts = convergence_halfdisk(1.0, 2.0, 0.8, 0.3, +1.0, strip=0.1)
    rel = pts - [1.0, 2.0]
    assert np.all(np.hypot(rel[:, 0], rel[:, 1]) <= 0.8 + 1e-9)
    normal = np.array([-math.sin(0.3), math.cos(0.3)])
    assert np.all(rel @ normal >= 0.1 - 1e-9)


# --- Zenoh: an independent subscriber process ----------------------------------------------

SUBSCRIBER = textwrap.dedent(
    r"""
    # Written only against zenoh, jsonschema and the schema files in protocols/schemas/telemetry:
    # the schema of each sample is named by its Zenoh encoding ("application/json;<schema>").
    import json, sys, time, pathlib
    import jsonschema, zenoh
    endpoint, vehicle, schema_dir = sys.argv[1], sys.argv[2], pathlib.Path(sys.argv[3])
    expected = set(sys.argv[4].split(","))
    validators = {}
    def validator(name):
        if name not in validators:
            schema = json.loads((schema_dir / f"{name}.json").read_text())
            validators[name] = jsonschema.validators.validator_for(schema)(schema)
        return validators[name]
    report = {"topics": {}, "invalid": [], "alive": [], "status": None, "config": None}
    def on_sample(s):
        key = str(s.key_expr)
        topic = key.split("/", 2)[2]
        enc = str(s.encoding)
        schema = enc.split(";", 1)[1] if ";" in enc else None
        report["topics"][topic] = report["topics"].get(topic, 0) + 1
        try:
            validator(schema).validate(json.loads(s.payload.to_bytes()))
        except Exception as exc:
            report["invalid"].append([topic, schema, str(exc)[:200]])
    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("listen/endpoints", "[]")
    conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    with zenoh.open(conf) as session:
        sub = session.declare_subscriber(f"companion/{vehicle}/**", on_sample)
        print("ready", flush=True)
        t_end = time.monotonic() + 15
        while time.monotonic() < t_end and not expected <= set(report["topics"]):
            time.sleep(0.02)
        report["alive"] = [str(r.ok.key_expr) for r in session.liveliness().get("companion/*/alive", timeout=3) if r.ok]
        for q in ("status", "config"):
            for r in session.get(f"companion/{vehicle}/{q}", timeout=3):
                if r.ok:
                    report[q] = json.loads(r.ok.payload.to_bytes())
    print(json.dumps(report), flush=True)
    """
)


def _endpoint() -> str:
    return f"tcp/127.0.0.1:{free_tcp_port()}"


def test_independent_subscriber_receives_every_topic_and_all_validate(tmp_path):
    script = tmp_path / "sub.py"
    script.write_text(SUBSCRIBER)
    ep = _endpoint()
    msgs = all_topic_messages("veh_a")
    expected = sorted({t for t, _ in msgs})
    with TelemetryPublisher("veh_a", listen=[ep], multicast=False) as pub:
        pub.set_config({"estimator": {"n_particles": 5000}}, seed=7)
        proc = subprocess.Popen(
            [PY, str(script), ep, "veh_a", str(T.SCHEMA_DIR), ",".join(expected)],
            stdout=subprocess.PIPE,
            text=True,
            cwd=tmp_path,
        )
        assert proc.stdout.readline().strip() == "ready"
        # keep publishing until the subscriber has everything (its declaration propagates
        # asynchronously, so the first rounds may reach nobody)
        while proc.poll() is None:
            for topic, msg in msgs:
                pub.publish(topic, msg)
            time.sleep(0.05)
            if proc.poll() is None:
                try:
                    proc.wait(0.05)
                except subprocess.TimeoutExpired:
                    pass
        report = json.loads(proc.stdout.read().strip().splitlines()[-1])
    assert proc.returncode == 0
    assert set(report["topics"]) >= set(expected), report["topics"]
    assert report["invalid"] == []
    assert "companion/veh_a/alive" in report["alive"]
    assert report["status"]["vehicle"] == "veh_a" and report["status"]["mode"] == "GUIDED"
    assert report["config"]["seed"] == 7 and report["config"]["config"]["estimator"]["n_particles"] == 5000


def test_liveliness_token_disappears_when_the_publisher_closes():
    import zenoh

    ep = _endpoint()
    events = []
    with zenoh.open(zenoh_config("peer", [ep], [], False)) as session:
        sub = session.liveliness().declare_subscriber(
            "companion/*/alive", lambda s: events.append((str(s.key_expr), s.kind)), history=True
        )
        with TelemetryPublisher("veh_b", listen=[], connect=[ep], multicast=False):
            deadline = time.monotonic() + 5
            while not events and time.monotonic() < deadline:
                time.sleep(0.02)
        deadline = time.monotonic() + 5
        while len(events) < 2 and time.monotonic() < deadline:
            time.sleep(0.02)
        sub.undeclare()
    assert events[0] == ("companion/veh_b/alive", zenoh.SampleKind.PUT)
    assert events[1] == ("companion/veh_b/alive", zenoh.SampleKind.DELETE)


def test_publish_never_blocks_a_full_queue_drops_oldest_and_counts():
    ep = _endpoint()
    msgs = all_topic_messages("veh_c")
    with TelemetryPublisher("veh_c", listen=[ep], multicast=False, queue_size=8) as pub:
        with pub.paused():  # the background thread is held: nothing leaves the queue
            for k in range(100):
                pub.publish(*msgs[k % len(msgs)])
            assert pub.drops == 92
            assert pub.published == 0
        assert pub.flush(5.0)
        assert pub.published == 8 and pub.errors == 0


def _cost_us(pub, msgs, n=2000) -> float:
    t0 = time.perf_counter()
    for k in range(n):
        pub.publish(*msgs[k % len(msgs)])
    return (time.perf_counter() - t0) / n * 1e6


def test_publish_cost_report(capsys):
    """Measurement, not a timing assertion: publish() cost with no subscriber and with a
    subscriber that takes 20 ms per sample (run with -s to see it)."""
    import zenoh

    ep = _endpoint()
    msgs = [(t, T.encode(t, m)) for t, m in all_topic_messages("veh_d")]
    with TelemetryPublisher("veh_d", listen=[ep], multicast=False) as pub:
        alone = _cost_us(pub, msgs)
        pub.flush(10)
        with zenoh.open(zenoh_config("peer", [], [ep], False)) as session:
            sub = session.declare_subscriber("companion/**", lambda s: time.sleep(0.02))
            time.sleep(0.3)
            slow = _cost_us(pub, msgs)
            sub.undeclare()
        drops = pub.drops
    with capsys.disabled():
        print(
            f"\npublish(): {alone:.2f} us/call without subscriber, {slow:.2f} us/call with a slow "
            f"subscriber (drops {drops})"
        )
    assert pub.errors == 0


def test_hub_sends_the_same_bytes_to_publisher_and_recorder():
    class Capture:
        def __init__(self):
            self.items = []

        def publish(self, topic, data):
            self.items.append((topic, data))

        def write(self, topic, t_ns, data):
            self.items.append((topic, data))

    pub, rec = Capture(), Capture()
    with TelemetryHub("v1", pub, rec, when_full="wait", scene_every=2) as hub:
        for i in range(4):
            m, p, r = make_step(i)
            hub.step(i * 100_000_000, m, p, r, make_truth(i))
        hub.frame("in", 0, b"\xfd\x00")
        hub.emit("log", 0, tel.log_message(0, tel.LOG_INFO, "hello"))
    assert pub.items == rec.items and hub.errors == 0
    scenes = [t for t, _ in pub.items if t == "scene"]
    assert len(scenes) == 2  # every other step
    for topic, data in pub.items:
        T.validate(topic, json.loads(data))


# --- watch and router ----------------------------------------------------------------------


def _companion(*args: str, timeout: float = 30) -> subprocess.CompletedProcess:
    return subprocess.run([PY, "-m", "companion", *args], capture_output=True, text=True, timeout=timeout, cwd=ROOT)


def test_watch_finds_two_vehicles_through_liveliness_and_keeps_their_keys_apart():
    # as on one machine by default: alpha holds the well-known port, beta its own port and a
    # connection to alpha; watch connects to alpha only and learns beta by gossip
    ep = _endpoint()
    with (
        TelemetryPublisher("alpha", listen=[ep], multicast=False) as a,
        TelemetryPublisher("beta", listen=[_endpoint()], connect=[ep], multicast=False) as b,
    ):
        import threading

        stop = threading.Event()

        def feed():
            i = 0
            while not stop.is_set():
                for name, pub in (("alpha", a), ("beta", b)):
                    for topic, msg in all_topic_messages(name, i):
                        if name == "beta" and topic == "status":
                            msg = dict(msg, mode="HOLD")
                        pub.publish(topic, msg)
                i += 1
                time.sleep(0.05)

        th = threading.Thread(target=feed, daemon=True)
        th.start()
        try:
            out = _companion("watch", "--connect", ep, "--no-scouting", "--once", "--duration", "10", "--json")
        finally:
            stop.set()
            th.join()
    assert out.returncode == 0, out.stderr
    snap = json.loads(out.stdout.strip().splitlines()[-1])["vehicles"]
    assert {k for k, v in snap.items() if v["alive"]} == {"alpha", "beta"}
    assert snap["alpha"]["mode"] == "GUIDED" and snap["beta"]["mode"] == "HOLD"
    assert snap["alpha"]["laps"] is not None and snap["alpha"]["depletions"] == 3


def test_router_forwards_between_peers_that_only_know_the_router():
    import zenoh

    ep = _endpoint()
    router = subprocess.Popen(
        [PY, "-m", "companion", "router", "--listen", ep, "--no-scouting", "--duration", "20"],
        stdout=subprocess.PIPE,
        text=True,
        cwd=ROOT,
    )
    try:
        assert "listening" in router.stdout.readline()
        got = []
        with zenoh.open(zenoh_config("client", None, [ep], False)) as session:
            sub = session.declare_subscriber("companion/veh_r/**", lambda s: got.append(str(s.key_expr)))
            with TelemetryPublisher("veh_r", listen=[], connect=[ep], multicast=False) as pub:
                deadline = time.monotonic() + 10
                while not got and time.monotonic() < deadline:
                    pub.publish("log", tel.log_message(0, tel.LOG_INFO, "via router"))
                    time.sleep(0.05)
            sub.undeclare()
        assert "companion/veh_r/log" in got
    finally:
        router.terminate()
        router.wait(10)
