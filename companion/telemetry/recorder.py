"""MCAP recording of everything a run sees and says, that never takes the run down with it.

Layout of a recording (one file per vehicle and run, ``logs/<prefix>-<vehicle>-<UTC>.mcap``)::

    Header            profile "", library "boundary-companion/<ver> mcap-python/<ver>"
    Metadata "run"    the caller's metadata: vehicle, seed, configuration (JSON), command, ...
    Chunk*            lz4- (or zstd-) compressed, <= 256 KiB uncompressed or ~1 s of wall time,
                      whichever comes first; the first holds every Schema and Channel record
      Schema          one per schema name (``foxglove.SceneUpdate``, ``companion.Sensor``, ...),
                      encoding "jsonschema", the JSON schema from protocols/schemas/telemetry
      Channel         one per topic: ``/<vehicle>/<topic>``, message encoding "json",
                      metadata {"zenoh_key": "companion/<vehicle>/<topic>"}
      Message         log_time = publish_time = the message's t_ns (injected clock), sequence =
                      per-channel counter; data = the exact bytes published on Zenoh
    MessageIndex*     after each chunk
    Metadata "end"    how the run ended (see end_record): messages recorded, items dropped before
                      the recorder, complete or not; written at close, after the last message
    DataEnd, summary (schemas, channels, statistics, chunk/metadata indexes), Footer, magic

Raw MAVLink frames go on ``/<vehicle>/mavlink/in`` and ``/<vehicle>/mavlink/out`` as
``companion.MavlinkFrame`` JSON (bytes in base64; see protocols/topics.py for why).

Crash safety: each chunk is written with one unbuffered ``os.write`` as soon as it closes, so a
process killed with SIGKILL leaves every closed chunk on disk and loses at most the last
~1 s (``chunk_seconds``) of messages; ``companion.telemetry.logreader`` reads such files with the
non-seeking reader and stops cleanly at the truncation. (The mcap library has no public call to
close a chunk early; the time bound uses its private ``_Writer__finalize_chunk`` when present and
otherwise falls back to the size bound alone.)

Failure policy (companion/DESIGN.md §9): any ``OSError`` (disk full, unwritable directory, file removed
under it) stops the recording: ``.failed`` holds the reason, ``.lost`` counts messages that were
not recorded (including those of the chunk that could not be written), and ``write`` keeps
returning quietly, so the control loop flies on. The caller reports ``.failed`` (status/log).

Size (measured: 60 s of a 10 Hz loop with every topic on every step, 24 hypotheses of 21 points,
22 candidate paths of 16 points in the scene, 5 MAVLink frames per step; zstd): about 5.3 MB per
minute, nearly all of it ``scene`` and ``particles``; ``TelemetryHub(scene_every=2)`` halves it.
zstd is used when ``zstandard`` is installed (a dependency of mcap), else lz4, else none.
"""

from __future__ import annotations

import json
import os
import sys
import threading
import time
from collections.abc import Callable, Mapping
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

from protocols import topics as T

CHUNK_SIZE = 256 * 1024  # bytes, uncompressed; ~0.5-1 s of a 10 Hz loop with scenes
CHUNK_SECONDS = 1.0  # s of wall time: the most a SIGKILL can lose


def available_compression() -> str:
    """Best chunk compression the installed mcap writer can do: "zstd", "lz4" or "none"."""
    try:
        import zstandard  # noqa: F401

        return "zstd"
    except ImportError:
        pass
    try:
        import lz4.frame  # noqa: F401

        return "lz4"
    except ImportError:
        return "none"


def log_path(log_dir: str | os.PathLike, vehicle: str, prefix: str = "run", when: datetime | None = None) -> Path:
    """``<log_dir>/<prefix>-<vehicle>-YYYYmmddTHHMMSSZ.mcap`` (UTC; a counter is appended on clash)."""
    when = when or datetime.now(timezone.utc)
    stem = f"{prefix}-{T.check_vehicle(vehicle)}-{when.strftime('%Y%m%dT%H%M%SZ')}"
    path = Path(log_dir) / f"{stem}.mcap"
    n = 1
    while path.exists():
        path = Path(log_dir) / f"{stem}-{n}.mcap"
        n += 1
    return path


class _UnbufferedFile:
    """The writer's output: every write goes straight to the OS (one write per chunk), so what
    the writer has written survives a SIGKILL of this process."""

    def __init__(self, path: Path) -> None:
        self._fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        self._pos = 0

    def write(self, data: bytes) -> int:
        view = memoryview(data)
        while view:
            n = os.write(self._fd, view)
            view = view[n:]
            self._pos += n
        return len(data)

    def tell(self) -> int:
        return self._pos

    def flush(self) -> None:
        pass

    def close(self) -> None:
        if self._fd >= 0:
            fd, self._fd = self._fd, -1
            os.close(fd)


def _metadata_strings(metadata: Mapping[str, Any]) -> dict[str, str]:
    """MCAP metadata is str -> str: strings stay, everything else becomes compact JSON."""
    return {
        str(k): v if isinstance(v, str) else json.dumps(v, separators=(",", ":"), sort_keys=True, default=str)
        for k, v in metadata.items()
    }


def end_record(
    *, written: int, unrecorded: int = 0, dropped: int = 0, closed_by: str = "service", **extra: Any
) -> dict[str, Any]:
    """The Metadata record "end" of a recording: ``messages`` (recorded), ``dropped`` (items of
    telemetry that never reached the recorder: a live run's full queue, a pipe that broke, an
    item that could not be encoded), ``unrecorded`` (messages the recorder got but could not
    write), ``closed_by`` ("service": closed by the run that made it; anything else says why the
    run's end may be missing) and ``complete``: True only when closed by the service with nothing
    dropped or unrecorded. ``extra`` keys are kept (e.g. the per-cause counts)."""
    dropped, unrecorded = int(dropped), int(unrecorded)
    return {
        "complete": closed_by == "service" and dropped == 0 and unrecorded == 0,
        "messages": int(written),
        "dropped": dropped,
        "unrecorded": unrecorded,
        "closed_by": str(closed_by),
        **extra,
    }


class Recorder:
    """Write one vehicle's telemetry and MAVLink frames to an MCAP file.

    path : the .mcap file (parent directories are created).
    vehicle : channel prefix ``/<vehicle>/``.
    metadata : written as the Metadata record "run" (configuration, seed, command line ...).
    compression : "zstd", "lz4", "none" or None (best available, see available_compression()).
    chunk_size : bytes per chunk (uncompressed) before it is closed.
    chunk_seconds : a chunk older than this (wall time, ``clock``) is closed at the next write.
    clock : monotonic seconds, for chunk_seconds only (recording never reads the run's clock).

    Thread-safe: the control loop and the MAVLink link thread may both call :meth:`write`.
    Attributes: ``written`` (messages accepted and not lost), ``lost``, ``failed`` (None or the reason),
    ``bytes_written``, ``counts`` (per topic, messages in chunks on disk), ``compression``.
    """

    def __init__(
        self,
        path: str | os.PathLike,
        vehicle: str,
        metadata: Mapping[str, Any] | None = None,
        *,
        compression: str | None = None,
        chunk_size: int = CHUNK_SIZE,
        chunk_seconds: float = CHUNK_SECONDS,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.path = Path(path)
        self.vehicle = T.check_vehicle(vehicle)
        self.metadata = dict(metadata or {})
        self.compression = compression or available_compression()
        self.chunk_size = int(chunk_size)
        self.chunk_seconds = float(chunk_seconds)
        self._clock = clock
        self._written = 0  # messages in chunks already on disk
        self.lost = 0
        self.failed: str | None = None
        self.counts: dict[str, int] = {}
        self._lock = threading.Lock()
        self._writer: Any = None
        self._file: _UnbufferedFile | None = None
        self._channels: dict[str, int] = {}
        self._seq: dict[str, int] = {}
        self._pending = 0  # messages in the open chunk
        self._pending_counts: dict[str, int] = {}
        self._chunk_started = 0.0
        self._closed = False

    # -- lifecycle -------------------------------------------------------------------------

    def __enter__(self) -> Recorder:
        self.open()
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    @property
    def bytes_written(self) -> int:
        return self._file.tell() if self._file is not None else self._final_bytes

    _final_bytes = 0

    def open(self) -> Recorder:
        if self._writer is not None or self.failed:
            return self
        try:
            from mcap import __version__ as mcap_version
        except Exception:  # pragma: no cover
            mcap_version = "?"
        from mcap.writer import CompressionType, Writer

        ctype = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}[
            self.compression
        ]
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._file = _UnbufferedFile(self.path)
            # Writer wants an IO; it only calls write() and tell(), which _UnbufferedFile has
            w = Writer(self._file, chunk_size=self.chunk_size, compression=ctype)  # type: ignore[arg-type]
            w.start(profile="", library=f"boundary-companion mcap-python/{mcap_version}")
            w.add_metadata("run", _metadata_strings({"vehicle": self.vehicle, **self.metadata}))
            schema_ids: dict[str, int] = {}
            for name, topic in T.TOPICS.items():
                sid = schema_ids.get(topic.schema)
                if sid is None:
                    sid = w.register_schema(topic.schema, T.SCHEMA_ENCODING, T.schema_bytes(topic.schema))
                    schema_ids[topic.schema] = sid
                self._channels[name] = w.register_channel(
                    T.mcap_topic(self.vehicle, name),
                    T.MESSAGE_ENCODING,
                    sid,
                    {"zenoh_key": T.zenoh_key(self.vehicle, name)},
                )
            self._writer = w
            self._chunk_started = self._clock()
        except OSError as exc:
            self._fail(exc)
        return self

    def close(self, end: Mapping[str, Any] | None = None) -> None:
        """Finish the file (summary and footer). Safe to call twice or after a failure.

        end : what the caller knows about the run's end (e.g. ``{"dropped": 0, "closed_by":
            "service"}``, see :func:`end_record`): written, after the last message, as the
            Metadata record "end" with the recorder's own counts (``messages``, ``unrecorded``).
            Without it the file has no "end" record and ``replay --info`` does not call it
            complete (nothing says that the run's end is in it)."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            if self._writer is not None and not self.failed:
                try:
                    if end is not None:
                        self._close_chunk(self._clock())  # the end record follows every message
                        record = end_record(written=self.written, unrecorded=self.lost, **dict(end))
                        self._writer.add_metadata("end", _metadata_strings(record))
                    self._writer.finish()
                    self._committed(self._clock())
                except OSError as exc:
                    self._fail(exc)
            self._writer = None
            self._close_file()

    # -- writing ---------------------------------------------------------------------------

    def write(self, topic: str, t_ns: int, message: Mapping[str, Any] | bytes | bytearray) -> bool:
        """Record one message at ``t_ns`` (integer ns). ``message`` is a dict (encoded here), the
        bytes of ``protocols.topics.encode``, or, on ``mavlink/in``/``mavlink/out``, a raw frame.
        Returns False when the message was not recorded (recorder failed or closed)."""
        channel = self._channels.get(topic)
        if channel is None:
            T.topic(topic)  # raises UnknownTopic for a name that is not in the list
        with self._lock:
            if self._writer is None or self._file is None or self.failed or self._closed:
                self.lost += 1
                return False
            if isinstance(message, (bytes, bytearray, memoryview)):
                data = bytes(message)
                if topic in T.MAVLINK_TOPICS and not data.startswith(b"{"):
                    from companion.telemetry.messages import mavlink_frame_message

                    data = T.encode(topic, mavlink_frame_message(topic.rsplit("/", 1)[1], t_ns, data))
            else:
                data = T.encode(topic, message)
            seq = self._seq.get(topic, 0)
            self._seq[topic] = seq + 1
            # Counted as pending first: if the chunk holding it cannot be written, _fail moves
            # every pending message (this one included) to .lost.
            self._pending += 1
            self._pending_counts[topic] = self._pending_counts.get(topic, 0) + 1
            try:
                before = self._file.tell()
                self._writer.add_message(channel, int(t_ns), data, int(t_ns), seq)
                now = self._clock()
                if self._file.tell() != before:  # the writer closed a chunk by size
                    self._committed(now)
                elif now - self._chunk_started >= self.chunk_seconds:
                    self._close_chunk(now)
            except OSError as exc:
                self._fail(exc)
                return False
            return True

    @property
    def written(self) -> int:
        """Messages accepted and not lost (in chunks on disk or in the open one)."""
        return self._written + self._pending

    def flush(self) -> None:
        """Close the open chunk now (e.g. before a risky operation)."""
        with self._lock:
            if self._writer is not None and not self.failed:
                try:
                    self._close_chunk(self._clock())
                except OSError as exc:
                    self._fail(exc)

    def _close_chunk(self, now: float) -> None:
        finalize = getattr(self._writer, "_Writer__finalize_chunk", None)
        if finalize is not None and self._pending:
            finalize()
            self._committed(now)
        self._chunk_started = now

    def _committed(self, now: float) -> None:
        """The open chunk reached the disk."""
        self._written += self._pending
        for k, n in self._pending_counts.items():
            self.counts[k] = self.counts.get(k, 0) + n
        self._pending = 0
        self._pending_counts.clear()
        self._chunk_started = now

    def _fail(self, exc: BaseException) -> None:
        if self.failed is None:
            self.failed = f"{type(exc).__name__}: {exc}"
            print(f"recorder: logging stopped ({self.failed}); the run continues", file=sys.stderr)
        self.lost += self._pending
        self._pending = 0
        self._pending_counts.clear()
        self._writer = None
        self._close_file()

    def _close_file(self) -> None:
        if self._file is not None:
            self._final_bytes = self._file.tell()
            try:
                self._file.close()
            except OSError:
                pass
            self._file = None


class NullRecorder:
    """Same interface as :class:`Recorder`, records nothing (``--no-log``)."""

    failed = None
    path = None
    enabled = False  # TelemetryHub skips its work when no sink is enabled

    def __init__(self, *_: Any, **__: Any) -> None:
        self.written = self.lost = self.bytes_written = 0
        self.counts: dict[str, int] = {}

    def __enter__(self) -> NullRecorder:
        return self

    def __exit__(self, *exc: Any) -> None:
        pass

    def open(self) -> NullRecorder:
        return self

    def write(self, topic: str, t_ns: int, message: Any) -> bool:
        return False

    def flush(self) -> None:
        pass

    def close(self, end: Any = None) -> None:
        pass
