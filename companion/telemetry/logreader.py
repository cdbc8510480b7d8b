"""Read the project's MCAP recordings, finished or not.

A recording of a process that was killed (SIGKILL, power loss) has no summary and no footer and
may end inside a chunk. The mcap library's indexed (seeking) reader needs the footer; its
non-seeking ``StreamReader`` reads records in file order. This module first walks the record
framing (opcode + length) to find where the last *complete* record ends, then lets
``StreamReader`` parse exactly that prefix, with chunk CRCs checked, so a torn chunk is
dropped whole and every message before it is returned. Nothing here seeks into indexes, so
finished and unfinished files take the same path.

    >>> rec = read_messages("logs/demo-v1-20250101T000000Z.mcap", topics=["setpoint"])
    >>> rec.count, rec.complete, rec.messages[0].decode()["v"]

``info(path)`` summarises a file (topics, counts, duration, metadata), as ``replay --info``
prints it.
"""

from __future__ import annotations

import io
import json
import os
import struct
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from protocols import topics as T

MAGIC = b"\x89MCAP0\r\n"
_OP_FOOTER = 0x02
_OP_DATA_END = 0x0F


@dataclass(frozen=True)
class LogMessage:
    """One recorded message. ``topic`` is the bare topic (``sensor``), ``channel`` the MCAP topic
    (``/v1/sensor``); times are integer ns; ``data`` the JSON bytes as published."""

    topic: str
    vehicle: str
    channel: str
    schema: str
    log_time: int
    publish_time: int
    sequence: int
    data: bytes

    def decode(self) -> dict:
        return json.loads(self.data)


@dataclass
class Recovered:
    """What :func:`read_messages` got out of a file."""

    path: str
    messages: list[LogMessage] = field(default_factory=list)
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    complete: bool = False  # the footer was reached: the file was closed properly
    readable_bytes: int = 0  # bytes of whole records from the start of the file
    file_bytes: int = 0
    error: str | None = None  # why reading stopped early (truncation, bad CRC), None if complete

    @property
    def count(self) -> int:
        return len(self.messages)


class _Prefix(io.RawIOBase):
    """The first ``limit`` bytes of a file, as a raw stream (reads stop there: EOF)."""

    def __init__(self, f: io.BufferedReader, limit: int) -> None:
        self._f = f
        self._left = limit

    def readable(self) -> bool:
        return True

    def readinto(self, b: Any) -> int:
        n = min(len(b), self._left)
        if n <= 0:
            return 0
        data = self._f.read(n)
        b[: len(data)] = data
        self._left -= len(data)
        return len(data)


def _complete_prefix(path: Path) -> tuple[int, bool, int]:
    """(bytes of whole records, footer reached, file size) by walking the record framing."""
    size = path.stat().st_size
    with path.open("rb") as f:
        if f.read(8) != MAGIC:
            return 0, False, size
        pos = 8
        while True:
            head = f.read(9)
            if len(head) < 9:
                return pos, False, size
            opcode, length = struct.unpack("<BQ", head)
            end = pos + 9 + length
            if end > size:
                return pos, False, size
            f.seek(length, os.SEEK_CUR)
            pos = end
            if opcode == _OP_FOOTER:
                # closing magic follows; include it if present so the reader validates it
                return (pos + 8, True, size) if size >= pos + 8 else (pos, False, size)


def iter_messages(
    path: str | os.PathLike, topics: Iterable[str] | None = None, result: Recovered | None = None
) -> Iterator[LogMessage]:
    """Yield recorded messages in file order (= log-time order per chunk), optionally only the
    given bare topics (``"sensor"``, ``"mavlink/in"``). Stops cleanly at a truncation; the
    optional ``result`` receives metadata, completeness and the error if any."""
    from mcap.exceptions import EndOfFile
    from mcap.records import Channel, Footer, Message, Metadata, Schema
    from mcap.stream_reader import StreamReader

    path = Path(path)
    result = result if result is not None else Recovered(str(path))
    wanted = set(topics) if topics is not None else None
    prefix, has_footer, size = _complete_prefix(path)
    result.readable_bytes, result.file_bytes = prefix, size
    if prefix < 8:
        result.error = "not an MCAP file (bad or missing magic)"
        return
    schemas: dict[int, str] = {}
    channels: dict[int, tuple[str, str, str, str]] = {}  # id -> (channel, vehicle, topic, schema)
    with path.open("rb") as f:
        # The opening magic was checked by _complete_prefix; skip it and let the reader parse
        # records only (skip_magic), so it does not demand a closing magic an unfinished file
        # lacks. Chunk CRCs are still checked.
        f.seek(8)
        reader = StreamReader(io.BufferedReader(_Prefix(f, prefix - 8)), skip_magic=True, validate_crcs=True)
        try:
            for rec in reader.records:
                if isinstance(rec, Message):
                    ch = channels.get(rec.channel_id)
                    if ch is None:
                        continue
                    if wanted is not None and ch[2] not in wanted:
                        continue
                    yield LogMessage(
                        ch[2], ch[1], ch[0], ch[3], rec.log_time, rec.publish_time, rec.sequence, bytes(rec.data)
                    )
                elif isinstance(rec, Channel):
                    split = T.split_mcap_topic(rec.topic) or ("", rec.topic)
                    channels[rec.id] = (rec.topic, split[0], split[1], schemas.get(rec.schema_id, ""))
                elif isinstance(rec, Schema):
                    schemas[rec.id] = rec.name
                elif isinstance(rec, Metadata):
                    result.metadata[rec.name] = dict(rec.metadata)
                elif isinstance(rec, Footer):
                    result.complete = has_footer  # and the closing magic is there
        except EndOfFile:
            pass  # the end of the complete prefix of an unfinished file: a clean stop
        except Exception as exc:  # a damaged record inside the complete prefix: stop there
            result.error = f"{type(exc).__name__}: {exc}"
            return
    if not result.complete and result.error is None:
        result.error = (
            f"truncated: {size - prefix} trailing bytes of an unfinished record dropped"
            if size > prefix
            else "unfinished: no footer"
        )


def read_messages(path: str | os.PathLike, topics: Iterable[str] | None = None) -> Recovered:
    """All recoverable messages of a recording (see :func:`iter_messages`), with ``.count``,
    ``.complete``, ``.metadata`` and ``.error``."""
    result = Recovered(str(path))
    result.messages = list(iter_messages(path, topics, result))
    return result


def info(path: str | os.PathLike) -> dict[str, Any]:
    """Summary of a recording: ``topics`` {bare topic: {count, schema, channel}}, ``messages``,
    ``start_ns``, ``end_ns``, ``duration_s``, ``vehicles``, ``metadata`` (the "run" record with
    JSON values decoded), ``complete``, ``error``, ``bytes``."""
    result = Recovered(str(path))
    topics: dict[str, dict[str, Any]] = {}
    start: int | None = None
    end: int | None = None
    vehicles: set[str] = set()
    n = 0
    for m in iter_messages(path, None, result):
        t = topics.setdefault(m.topic, {"count": 0, "schema": m.schema, "channel": m.channel})
        t["count"] += 1
        start = m.log_time if start is None else min(start, m.log_time)
        end = m.log_time if end is None else max(end, m.log_time)
        vehicles.add(m.vehicle)
        n += 1
    meta: dict[str, dict[str, Any]] = {}
    for name, kv in result.metadata.items():
        meta[name] = {}
        for k, v in kv.items():
            try:
                meta[name][k] = json.loads(v)
            except ValueError:
                meta[name][k] = v
    return {
        "path": str(path),
        "topics": dict(sorted(topics.items())),
        "messages": n,
        "start_ns": start,
        "end_ns": end,
        "duration_s": (end - start) / 1e9 if start is not None and end is not None else 0.0,
        "vehicles": sorted(vehicles),
        "metadata": meta,
        "complete": result.complete,
        "error": result.error,
        "bytes": result.file_bytes,
    }
