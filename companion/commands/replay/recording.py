"""What the replay modes read of a recording and how they play it: its decoded "run" metadata,
whether its file is finished, how many messages it holds, a progress bar over them, and the paced
playing of a window of its messages at their recorded spacing."""

from __future__ import annotations

import json
import sys
import time
from collections.abc import Callable, Iterable, Mapping
from pathlib import Path
from typing import Any

from companion.telemetry import logreader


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
