"""The recordings open in an independent MCAP reader: the TypeScript reference implementation
(``@mcap/core``, with Foxglove's wasm lz4/zstd decompressors) under Node, installed here by
``npm install --prefix tests/node`` when ``tests/node/node_modules`` is missing. Its counts
must equal the Python reader's, for a finished file (stream and indexed readers) and for a
truncated one (stream reader)."""

from __future__ import annotations

import json
import shutil
import subprocess
from pathlib import Path

import pytest
from test_recorder import record_run

from companion.telemetry import logreader
from protocols import topics as T

NODE_DIR = Path(__file__).resolve().parent / "node"


@pytest.fixture(scope="module")
def node_reader() -> list[str]:
    node, npm = shutil.which("node"), shutil.which("npm")
    if not node or not npm:
        pytest.skip("node/npm not available")
    if not (NODE_DIR / "node_modules" / "@mcap" / "core").exists():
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
    return [node, str(NODE_DIR / "read_mcap.mjs")]


def _node_read(cmd: list[str], path: Path) -> dict:
    proc = subprocess.run([*cmd, str(path)], capture_output=True, text=True, timeout=60, cwd=NODE_DIR)
    assert proc.returncode == 0, proc.stderr
    return json.loads(proc.stdout)


def _python_counts(path: Path) -> dict[str, int]:
    counts: dict[str, int] = {}
    for m in logreader.read_messages(path).messages:
        counts[m.channel] = counts.get(m.channel, 0) + 1
    return counts


def test_typescript_reader_agrees_with_python_on_a_finished_file(tmp_path, node_reader):
    path = tmp_path / "run.mcap"
    expected = record_run(path, steps=40, chunk_size=32 * 1024)
    got = _node_read(node_reader, path)
    py = _python_counts(path)
    assert py == {T.mcap_topic("v1", k): v for k, v in expected.items()}
    assert got["stream"] == py
    assert got["indexed"] == py
    assert got["json_errors"] == 0
    assert got["schemas"] == {T.mcap_topic("v1", k): t.schema for k, t in T.TOPICS.items()}
    assert set(map(tuple, got["encodings"].values())) == {("jsonschema", "json")}
    assert got["metadata"]["run"]["seed"] == "42"


def test_typescript_stream_reader_agrees_on_a_truncated_file(tmp_path, node_reader):
    path = tmp_path / "run.mcap"
    record_run(path, steps=40, chunk_size=32 * 1024)
    cut = tmp_path / "cut.mcap"
    data = path.read_bytes()
    cut.write_bytes(data[: len(data) * 2 // 3])
    got = _node_read(node_reader, cut)
    py = _python_counts(cut)
    assert got["indexed"] is None  # not finished: no summary to index
    assert sum(py.values()) > 0
    assert got["stream"] == py
