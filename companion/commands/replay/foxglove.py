"""``replay --foxglove``: serve a recording to Foxglove (or Lichtblick) on a WebSocket, every message
on its MCAP channel with its schema, exact bytes and recorded log time, paced as ``--zenoh`` (see
:func:`serve_foxglove`)."""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from companion.commands.replay.recording import play, progress_bar, read_window

# after the first viewer subscribed: its remaining subscriptions arrive within this quiet time
SUBSCRIBE_SETTLE_S = 0.5


def serve_foxglove(
    path: str | Path,
    *,
    host: str = "127.0.0.1",
    port: int = 8765,
    rate: float = 1.0,
    loops: int = 1,
    start_s: float = 0.0,
    end_s: float | None = None,
    topics: list[str] | None = None,
    vehicle: str | None = None,
    wait_s: float = 2.0,
    progress: bool = False,
    on_open: Callable[[str], None] | None = None,
) -> dict[str, Any]:
    """Serve the recording on a Foxglove WebSocket server (:class:`companion.telemetry.foxglove.
    FoxgloveServer`): every selected message on its MCAP channel with its schema, its exact
    recorded bytes and its recorded log time, at the recorded spacing divided by ``rate``;
    ``loops`` 0 repeats until interrupted. ``vehicle`` None serves every vehicle of the log.

    Every channel is advertised before the first message; then it waits up to ``wait_s`` for a
    viewer to subscribe (and :data:`SUBSCRIBE_SETTLE_S` for the rest of its subscriptions), so a
    viewer that is already connected misses nothing. A viewer that does not keep up loses its
    oldest messages (the SDK's per-viewer backlog); the replay's pace never waits for it.
    """
    from companion.cli import UsageError
    from companion.telemetry.foxglove import FoxgloveServer

    path = Path(path)
    if not rate > 0:
        raise UsageError("--rate must be > 0")
    if end_s is not None and end_s < start_s:
        raise UsageError(f"--end {end_s} is before --start {start_s}")
    window = read_window(path, start_s, end_s, topics, vehicle)
    msgs, full = window.msgs, window.recovered
    server = FoxgloveServer(host, port)
    server.open()
    if on_open is not None:
        on_open(server.url)
    counts: dict[str, int] = {}
    bar = None
    viewer = False
    wall0 = time.perf_counter()
    try:
        for m in msgs:  # advertise every channel before the first message
            server.channel(m.channel, m.schema or None)
        viewer = server.wait_for_subscriber(wait_s)
        if viewer:  # let the viewer's other subscriptions arrive
            seen = -1
            while seen != server.subscriptions:
                seen = server.subscriptions
                time.sleep(SUBSCRIBE_SETTLE_S)
        bar = progress_bar(len(msgs) * loops if loops else None, progress, "foxglove", "msg")
        wall0 = time.perf_counter()
        published, passes = play(
            msgs, rate, loops, lambda m: server.write(m.channel, m.log_time, m.data, m.schema or None), counts, bar
        )
    finally:
        if bar is not None:
            bar.close()
        wall = time.perf_counter() - wall0
        port_used = server.port
        errors = server.errors
        server.close()
    span = (msgs[-1].log_time - msgs[0].log_time) / 1e9 if msgs else 0.0
    return {
        "published": published,
        "topics": dict(sorted(counts.items())),
        "channels": sorted({m.channel for m in msgs}),
        "loops": passes,
        "rate": rate,
        "url": server.url,
        "port": port_used,
        "viewer": viewer,
        "errors": errors,
        "window_s": [start_s, end_s],
        "log_span_s": span,
        "wall_s": wall,
        "complete": full.complete,
        "error": full.error,
    }
