"""What the replay modes read of a recording and how they play it: its decoded "run" metadata,
whether its file is finished, how many messages it holds, a window of its messages read once, a
progress bar over them, and the paced playing of that window at its recorded spacing."""

from __future__ import annotations

import json
import sys
import time
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from companion.telemetry import logreader
from protocols.errors import FieldError


def run_metadata(meta: Mapping[str, Mapping[str, Any]]) -> dict[str, Any]:
    """The "run" metadata record with its JSON values decoded ({} when absent)."""
    run_meta = meta.get("run") or {}
    out: dict[str, Any] = {}
    for k, v in run_meta.items():
        if isinstance(v, str):
            try:
                out[k] = json.loads(v)
            except ValueError:
                out[k] = v
        else:
            out[k] = v
    return out


def recorded_meta(path: str | Path) -> dict[str, Any]:
    """The decoded "run" metadata of a recording ({} when absent), read without its messages."""
    rec = logreader.Recovered(str(path))
    for _ in logreader.iter_messages(path, (), rec):
        break
    return run_metadata(rec.metadata)


def file_state(path: str | Path) -> tuple[bool, str | None]:
    """(finished, why not) from the record framing alone, without decompressing chunks (for
    when reading stopped early). A torn chunk or bad CRC is only found by reading it."""
    prefix, footer, size = logreader._complete_prefix(Path(path))
    if footer:
        return True, None
    return False, (
        f"truncated: {size - prefix} trailing bytes of an unfinished record dropped"
        if size > prefix
        else "unfinished: no footer"
    )


def count_messages(path: str | Path, topics: Iterable[str], vehicle: str | None = None) -> int:
    """How many messages of ``topics`` (of ``vehicle``, or of every vehicle) the recording holds."""
    return sum(1 for m in logreader.iter_messages(path, list(topics)) if vehicle is None or m.vehicle == vehicle)


@dataclass
class Window:
    """What :func:`read_window` read of a recording."""

    msgs: list[logreader.LogMessage]  # the selected messages, in file order
    vehicle: str | None  # the vehicle selected (None: every vehicle)
    config: bytes | None  # that vehicle's first "config" message, whatever the window and topics
    recovered: logreader.Recovered  # whether the file was finished, and why reading stopped early


def read_window(
    path: str | Path,
    start_s: float,
    end_s: float | None,
    topics: Iterable[str] | None,
    vehicle: str | None,
    *,
    first_vehicle: bool = False,
) -> Window:
    """Read at once (a paced replay must not stall on decompression) the messages of ``topics``
    (None: all) of ``vehicle`` whose log time lies in ``[start_s, end_s]`` seconds after the log's
    first message (``end_s`` None: to the end). ``vehicle`` None selects every vehicle; with
    ``first_vehicle`` an empty or None ``vehicle`` is instead the vehicle of the log's first message.
    Raises FieldError when the recording holds no message at all."""
    wanted = set(topics) if topics is not None else None
    log_start = None
    msgs = []
    config = None
    lo: int = 0
    hi: int | None = None
    full = logreader.Recovered(str(path))
    for m in logreader.iter_messages(path, None, full):
        if log_start is None:
            log_start = m.log_time
            lo = log_start + int(round(start_s * 1e9))
            hi = None if end_s is None else log_start + int(round(end_s * 1e9))
            if first_vehicle and not vehicle:
                vehicle = m.vehicle
        if vehicle is not None and m.vehicle != vehicle:
            continue
        if m.topic == "config" and config is None:
            config = m.data
        if wanted is not None and m.topic not in wanted:
            continue
        if m.log_time < lo or (hi is not None and m.log_time > hi):
            continue
        msgs.append(m)
    if log_start is None:
        raise FieldError(str(path), "no messages to replay" + (f" ({full.error})" if full.error else ""))
    return Window(msgs, vehicle, config, full)


def progress_bar(total: int | None, enabled: bool, desc: str, unit: str):
    """A tqdm bar on stderr when ``enabled`` (a terminal, no ``--json``), else None."""
    if not enabled:
        return None
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, unit=unit, leave=False, file=sys.stderr)


def play(
    msgs: list, rate: float, loops: int, send: Callable[[Any], None], counts: dict[str, int], bar: Any
) -> tuple[int, int]:
    """Send ``msgs`` with their recorded spacing divided by ``rate``, ``loops`` times (0: until
    interrupted); count each topic in ``counts``. Returns (messages sent, passes made)."""
    published = passes = 0
    while loops == 0 or passes < loops:
        if msgs:
            t0_log = msgs[0].log_time
            t0_wall = time.perf_counter()
            for m in msgs:
                delay = t0_wall + (m.log_time - t0_log) / 1e9 / rate - time.perf_counter()
                if delay > 0:
                    time.sleep(delay)
                send(m)
                counts[m.topic] = counts.get(m.topic, 0) + 1
                published += 1
                if bar is not None:
                    bar.update(1)
        passes += 1
        if not msgs:
            break
    return published, passes
