"""The two sinks of a run's telemetry, opened the same way wherever the hub runs (in the
service's process, :class:`companion.telemetry.session_log.SessionLog`, or in the telemetry child,
:mod:`companion.telemetry.process`): the MCAP recorder and the Zenoh publisher."""

from __future__ import annotations

import sys
from pathlib import Path

from companion.telemetry.publisher import make_publisher
from companion.telemetry.recorder import NullRecorder, Recorder


def open_recorder(path: Path | str | None, vehicle: str, meta: dict):
    """The MCAP recorder of a run (``NullRecorder`` for no path); a failure to open is said on
    stderr and leaves ``.failed`` set (the run goes on)."""
    if path is None:
        return NullRecorder()
    recorder = Recorder(path, vehicle, meta)
    recorder.open()
    if recorder.failed:
        print(f"companion: recording stopped: {recorder.failed}", file=sys.stderr)
    return recorder


def open_publisher(vehicle: str, meta: dict, zenoh_config: str | None = None, **kwargs):
    """An open Zenoh publisher answering config queries with the run's configuration and seed
    (raises when Zenoh cannot open)."""
    publisher = make_publisher(vehicle, enabled=True, zenoh_config=zenoh_config, **kwargs)
    publisher.open()
    publisher.set_config(meta.get("config", {}), meta.get("seed"))
    return publisher
