"""``replay --zenoh``: republish a recording's exact bytes on Zenoh at their recorded spacing, with
the live service's keys, liveliness token and queryables, so ``companion watch`` shows a replay as
it showed the run (see :func:`republish`)."""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

from companion.commands.replay.recording import play, progress_bar, read_window, recorded_meta
from protocols import topics as T
from protocols.errors import FieldError


def _open_session(zenoh_config: str | None, connect: list[str] | None, listen: list[str] | None):
    """(session, endpoint listened on or None), as the live service opens its own
    (companion.telemetry.publisher): a config file replaces every default; ``connect`` endpoints turn
    multicast scouting off (the user said where to go); without ``connect`` or ``listen`` the
    peer listens on tcp/127.0.0.1:7447 or, when taken, a free loopback port."""
    import zenoh

    from companion.telemetry import publisher as tel

    if zenoh_config:
        try:
            return zenoh.open(tel.zenoh_config(config_file=zenoh_config)), None
        except zenoh.ZError as exc:
            raise FieldError(f"--zenoh-config {zenoh_config}", str(exc)) from None
    if connect or listen:
        try:
            session = zenoh.open(tel.zenoh_config("peer", listen or [], connect or [], multicast=not connect))
            return session, (listen[0] if listen else None)
        except zenoh.ZError as exc:
            raise FieldError("--connect/--listen", str(exc)) from None
    try:
        return zenoh.open(tel.zenoh_config("peer", [tel.DEFAULT_ENDPOINT], [], True)), tel.DEFAULT_ENDPOINT
    except zenoh.ZError:
        ep = f"tcp/127.0.0.1:{tel.free_tcp_port()}"
        return zenoh.open(tel.zenoh_config("peer", [ep], [tel.DEFAULT_ENDPOINT], True)), ep


def republish(
    path: str | Path,
    *,
    rate: float = 1.0,
    loops: int = 1,
    start_s: float = 0.0,
    end_s: float | None = None,
    topics: list[str] | None = None,
    vehicle: str | None = None,
    zenoh_config: str | None = None,
    connect: list[str] | None = None,
    listen: list[str] | None = None,
    wait_s: float = 2.0,
    progress: bool = False,
    on_open: Callable[[str | None], None] | None = None,
    session=None,
) -> dict[str, Any]:
    """Put every selected recorded message on ``companion/<vehicle>/<topic>`` with its exact
    recorded bytes and the live encoding (``application/json;<schema>``), at the recorded
    spacing of log times divided by ``rate``. ``loops`` 0 repeats until interrupted.

    The window is ``[start_s, end_s]`` seconds after the log's first message. Puts use
    ``CongestionControl.BLOCK`` (unlike the live service's DROP): a replay has no control loop
    to protect and should deliver everything. Before the first put it waits up to ``wait_s``
    for a matching subscriber, so a subscriber that is already connected misses nothing.
    ``session``: an open zenoh.Session to use instead of opening one (tests, embedding).
    """
    import zenoh

    path = Path(path)
    from companion.cli import UsageError

    if not rate > 0:
        raise UsageError("--rate must be > 0")
    if end_s is not None and end_s < start_s:
        raise UsageError(f"--end {end_s} is before --start {start_s}")
    if vehicle is None:
        vehicle = str(recorded_meta(path).get("vehicle") or "")
    window = read_window(path, start_s, end_s, topics, vehicle, first_vehicle=True)
    msgs, full, config_bytes = window.msgs, window.recovered, window.config
    vehicle = window.vehicle or ""
    T.check_vehicle(vehicle)
    own = session is None
    endpoint = None
    if own:
        session, endpoint = _open_session(zenoh_config, connect, listen)
    if on_open is not None:
        on_open(endpoint)
    keep: list[Any] = []
    publishers: dict[str, Any] = {}
    counts: dict[str, int] = {}
    latest_status = [b"{}"]
    bar = None
    wall0 = time.perf_counter()
    try:
        keep.append(session.liveliness().declare_token(T.zenoh_key(vehicle, T.ALIVE)))
        json_enc = zenoh.Encoding.APPLICATION_JSON
        status_key, config_key = T.zenoh_key(vehicle, T.QUERY_STATUS), T.zenoh_key(vehicle, T.QUERY_CONFIG)
        if config_bytes is not None:
            keep.append(
                session.declare_queryable(config_key, lambda q: q.reply(config_key, config_bytes, encoding=json_enc))
            )
        keep.append(
            session.declare_queryable(status_key, lambda q: q.reply(status_key, latest_status[0], encoding=json_enc))
        )
        for m in msgs:
            if m.topic not in publishers:
                schema = m.schema or (T.TOPICS[m.topic].schema if m.topic in T.TOPICS else "")
                enc = json_enc.with_schema(schema) if schema else json_enc
                publishers[m.topic] = session.declare_publisher(
                    T.zenoh_key(vehicle, m.topic),
                    encoding=enc,
                    congestion_control=zenoh.CongestionControl.BLOCK,
                )
        _wait_for_subscriber(publishers.values(), wait_s)
        bar = progress_bar(len(msgs) * loops if loops else None, progress, "zenoh", "msg")
        wall0 = time.perf_counter()

        def put(m) -> None:
            publishers[m.topic].put(m.data)
            if m.topic == "status":
                latest_status[0] = m.data

        published, passes = play(msgs, rate, loops, put, counts, bar)
    finally:
        if bar is not None:
            bar.close()
        wall = time.perf_counter() - wall0
        for obj in reversed([*publishers.values(), *keep]):
            try:
                obj.undeclare()
            except Exception:
                pass
        if own:
            session.close()
    span = (msgs[-1].log_time - msgs[0].log_time) / 1e9 if msgs else 0.0
    return {
        "published": published,
        "topics": dict(sorted(counts.items())),
        "loops": passes,
        "rate": rate,
        "vehicle": vehicle,
        "keys": sorted(T.zenoh_key(vehicle, t) for t in publishers),
        "endpoint": endpoint,
        "window_s": [start_s, end_s],
        "log_span_s": span,
        "wall_s": wall,
        "complete": full.complete,
        "error": full.error,
    }


def _wait_for_subscriber(publishers: Iterable[Any], wait_s: float) -> bool:
    """Up to ``wait_s`` s for any publisher to have a matching subscriber (True if one does)."""
    pubs = list(publishers)
    deadline = time.monotonic() + max(0.0, wait_s)
    while True:
        try:
            if any(p.matching_status.matching for p in pubs):
                # a matching subscriber is known; give the remaining declarations a moment
                time.sleep(0.05)
                return True
        except Exception:  # pragma: no cover - matching status unsupported: just wait
            pass
        if time.monotonic() >= deadline:
            return False
        time.sleep(0.02)
