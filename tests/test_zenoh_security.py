"""Telemetry security through Zenoh's own configuration (``--zenoh-config FILE``): the documented
TLS + access-control example is a valid Zenoh 1.x config (Zenoh rejects unknown keys and values
on load, so loading it checks every key); a plain config file given to the publisher is the one
used; and a TLS loopback session with a self-signed CA made by ``openssl`` carries telemetry."""

from __future__ import annotations

import json
import shutil
import subprocess
import time
from pathlib import Path

import pytest

zenoh = pytest.importorskip("zenoh")

from companion.telemetry import publisher as tel  # noqa: E402

EXAMPLE = Path(__file__).resolve().parents[1] / "protocols" / "zenoh" / "secure-example.json5"


def test_secure_example_is_a_valid_zenoh_config():
    conf = zenoh.Config.from_file(str(EXAMPLE))
    get = lambda key: json.loads(conf.get_json(key))  # noqa: E731
    assert get("transport/link/tls/enable_mtls") is True
    assert get("transport/link/protocols") == ["tls"]
    assert get("access_control/default_permission") == "deny"
    assert get("scouting/multicast/enabled") is False
    assert len(get("access_control/policies")) == 2


def _receive(
    listen_conf, connect_conf, key: str = "companion/v1/status", n: int = 3, publish=None, wait_s: float = 15.0
) -> list[bytes]:
    got: list[bytes] = []
    with zenoh.open(listen_conf) as a:
        sub = a.declare_subscriber(key, lambda s: got.append(bytes(s.payload.to_bytes())))
        try:
            if publish is not None:
                publish()
            else:
                with zenoh.open(connect_conf) as b:
                    deadline = time.monotonic() + wait_s
                    while len(got) < n and time.monotonic() < deadline:
                        b.put(key, b'{"ok": true}')
                        time.sleep(0.1)
            deadline = time.monotonic() + 5
            while len(got) < n and time.monotonic() < deadline:
                time.sleep(0.05)
        finally:
            sub.undeclare()
    return got


def test_zenoh_config_file_replaces_the_defaults(tmp_path):
    port = tel.free_tcp_port()
    ep = f"tcp/127.0.0.1:{port}"
    cfg = tmp_path / "plain.json5"
    cfg.write_text(
        json.dumps(
            {
                "mode": "peer",
                "connect": {"endpoints": [ep]},
                "listen": {"endpoints": []},
                "scouting": {"multicast": {"enabled": False}},
            }
        )
    )
    listener = tel.zenoh_config("peer", [ep], [], multicast=False)

    def publish() -> None:
        pub = tel.make_publisher("v1", enabled=True, zenoh_config=str(cfg))
        pub.open()
        try:
            deadline = time.monotonic() + 15
            while time.monotonic() < deadline and pub.published < 30:
                pub.publish("status", {"t_ns": 0, "vehicle": "v1"})
                time.sleep(0.1)
        finally:
            pub.close()

    got: list[bytes] = []
    with zenoh.open(listener) as a:
        sub = a.declare_subscriber("companion/v1/**", lambda s: got.append(bytes(s.payload.to_bytes())))
        try:
            publish()
        finally:
            sub.undeclare()
    assert got, "the publisher did not use the config file's endpoint"


def _openssl(*args: str, cwd: Path) -> None:
    subprocess.run(["openssl", *args], cwd=cwd, check=True, capture_output=True, timeout=60)


def _make_certs(d: Path) -> None:
    _openssl(
        "req",
        "-x509",
        "-newkey",
        "rsa:2048",
        "-nodes",
        "-keyout",
        "ca.key",
        "-out",
        "ca.pem",
        "-days",
        "2",
        "-subj",
        "/CN=companion-test-ca",
        cwd=d,
    )
    _openssl(
        "req",
        "-newkey",
        "rsa:2048",
        "-nodes",
        "-keyout",
        "node.key",
        "-out",
        "node.csr",
        "-subj",
        "/CN=localhost",
        cwd=d,
    )
    (d / "ext.cnf").write_text(
        "subjectAltName=DNS:localhost,IP:127.0.0.1\nbasicConstraints=CA:FALSE\n"
        "keyUsage=digitalSignature,keyEncipherment\nextendedKeyUsage=serverAuth,clientAuth\n"
    )
    _openssl(
        "x509",
        "-req",
        "-in",
        "node.csr",
        "-CA",
        "ca.pem",
        "-CAkey",
        "ca.key",
        "-CAcreateserial",
        "-out",
        "node.pem",
        "-days",
        "2",
        "-extfile",
        "ext.cnf",
        cwd=d,
    )


@pytest.mark.skipif(shutil.which("openssl") is None, reason="openssl not installed: cannot make test certificates")
def test_tls_loopback_session_carries_telemetry(tmp_path):
    _make_certs(tmp_path)
    port = tel.free_tcp_port()
    tls = {
        "root_ca_certificate": str(tmp_path / "ca.pem"),
        "listen_private_key": str(tmp_path / "node.key"),
        "listen_certificate": str(tmp_path / "node.pem"),
        "enable_mtls": True,
        "connect_private_key": str(tmp_path / "node.key"),
        "connect_certificate": str(tmp_path / "node.pem"),
    }
    base = {
        "mode": "peer",
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
        "transport": {"link": {"protocols": ["tls"], "tls": tls}},
    }
    listen = tmp_path / "listen.json5"
    listen.write_text(json.dumps({**base, "listen": {"endpoints": [f"tls/localhost:{port}"]}}))
    connect = tmp_path / "connect.json5"
    connect.write_text(
        json.dumps({**base, "listen": {"endpoints": []}, "connect": {"endpoints": [f"tls/localhost:{port}"]}})
    )
    got = _receive(zenoh.Config.from_file(str(listen)), zenoh.Config.from_file(str(connect)))
    assert len(got) >= 3
    # a peer without the CA (plain defaults, tcp) cannot talk to the TLS-only listener
    plain = tel.zenoh_config("peer", [], [f"tcp/127.0.0.1:{port}"], multicast=False)
    got2 = _receive(zenoh.Config.from_file(str(listen)), plain, n=1, wait_s=3.0)
    assert got2 == []
