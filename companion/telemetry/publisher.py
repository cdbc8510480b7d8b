"""Live telemetry over Eclipse Zenoh: the session and a publisher that never blocks its caller.

:class:`TelemetryPublisher` owns one Zenoh session. ``publish()`` only appends to a bounded
in-memory queue (dropping the oldest message when full, counted in ``.drops``); a background thread
encodes and puts with ``CongestionControl.DROP``, so neither a slow subscriber, nor a dead router,
nor Zenoh itself can stall the control loop. :class:`NullPublisher` has the same interface and does
nothing (``--no-zenoh``); :func:`make_publisher` picks one. :func:`zenoh_config` builds the session
configuration that the publisher, ``companion watch``, ``companion router`` and ``replay --zenoh``
share.

Zenoh layout for vehicle ``<v>`` (see ``protocols/topics.py`` for the topic table)::

    companion/<v>/<topic>     put, JSON (encoding application/json;<schema name>)
    companion/<v>/alive       liveliness token while the service runs
    companion/<v>/status      also a queryable: answers the latest status message
    companion/<v>/config      also a queryable: answers the configuration and seed

Default session (companion/DESIGN.md §7): peer mode, listening on ``tcp/127.0.0.1:7447``; when that port
is taken (a second service on the same machine), on a free loopback port that is reported in
``.endpoint`` and printed by the CLI, and the session also connects to ``tcp/127.0.0.1:7447`` so the
services on one machine form one mesh. Zenoh's own multicast and gossip scouting stay on by
default, so ``companion watch`` connected to 7447 learns the other services' endpoints by gossip
and a LAN needs no configuration. ``multicast=False`` turns multicast scouting off (tests do).
``zenoh_config=FILE`` (``--zenoh-config``, a standard Zenoh JSON5 file) replaces all defaults:
use it for routers, TLS, access control or to listen on a LAN interface.

Across machines: start ``companion router --listen tcp/0.0.0.0:7447`` on a reachable host and
give every service a config with ``{mode: "peer", connect: {endpoints: ["tcp/<router>:7447"]}}``;
run ``companion watch --connect tcp/<router>:7447`` anywhere.

Measured on this 2-core machine (tests/test_telemetry.py::test_publish_cost_report prints it):
``publish()`` costs about 0.6 us per call with no subscriber and 0.8 us with a subscriber that
takes 20 ms per sample, since it only touches the in-memory queue.
"""

from __future__ import annotations

import json
import socket
import sys
import threading
import time
from collections import deque
from collections.abc import Iterator, Mapping, Sequence
from contextlib import contextmanager
from typing import Any

from companion.telemetry.messages import config_message
from protocols import topics as T

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"


def free_tcp_port(host: str = "127.0.0.1") -> int:
    """A currently free TCP port (bind to 0, read, close). Small race; callers retry."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return s.getsockname()[1]


def zenoh_config(
    mode: str = "peer",
    listen: Sequence[str] | None = (),
    connect: Sequence[str] | None = (),
    multicast: bool = True,
    config_file: str | None = None,
):
    """A ``zenoh.Config``: from ``config_file`` (JSON5, replaces every default) or built from the
    arguments (None leaves Zenoh's default for that field)."""
    import zenoh

    if config_file:
        return zenoh.Config.from_file(config_file)
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(mode))
    if listen is not None:
        conf.insert_json5("listen/endpoints", json.dumps(list(listen)))
    if connect is not None:
        conf.insert_json5("connect/endpoints", json.dumps(list(connect)))
    conf.insert_json5("scouting/multicast/enabled", "true" if multicast else "false")
    return conf


class NullPublisher:
    """Same interface as :class:`TelemetryPublisher`; publishes nothing (``--no-zenoh``)."""

    endpoint: str | None = None
    enabled = False

    def __init__(self, vehicle: str = "v1", *_: Any, **__: Any) -> None:
        self.vehicle = T.check_vehicle(vehicle)
        self.published = 0
        self.drops = 0
        self.errors = 0

    def __enter__(self) -> NullPublisher:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    def publish(self, topic: str, message: Mapping[str, Any] | bytes) -> None:
        self.published += 1

    def set_config(self, config: Mapping[str, Any], seed: int | None = None) -> None:
        pass

    def flush(self, timeout: float = 1.0) -> bool:
        return True

    @contextmanager
    def paused(self) -> Iterator[None]:
        yield

    def close(self) -> None:
        pass


CLOSE_LINGER_S = 0.3  # s between the last put and closing the session


class TelemetryPublisher:
    """A Zenoh session publishing one vehicle's telemetry without ever blocking the caller.

    vehicle : key chunk ``<vehicle>`` ([A-Za-z0-9_-]+).
    zenoh_config : path of a Zenoh JSON5 config that replaces all defaults, or None.
    enabled : False makes every call a no-op (as :class:`NullPublisher`).
    listen, connect : endpoints when no config file is given; ``listen=None`` means
        ``tcp/127.0.0.1:7447`` or, if taken, a free loopback port (then ``connect`` defaults to
        7447 so the local services form one mesh).
    multicast : Zenoh multicast scouting (default on, as Zenoh's default; tests turn it off).
    queue_size : messages held for the background thread; when full the oldest is dropped and
        ``.drops`` counts it.

    Attributes: ``endpoint`` (the endpoint listened on, or None), ``published`` (messages put on
    Zenoh), ``drops``, ``errors`` (puts that raised; never propagated).
    """

    def __init__(
        self,
        vehicle: str,
        zenoh_config: str | None = None,
        enabled: bool = True,
        *,
        listen: Sequence[str] | None = None,
        connect: Sequence[str] | None = None,
        multicast: bool = True,
        queue_size: int = 1024,
    ) -> None:
        self.vehicle = T.check_vehicle(vehicle)
        self.enabled = bool(enabled)
        self.endpoint: str | None = None
        self.published = 0
        self.drops = 0
        self.errors = 0
        self._config_file = zenoh_config
        self._listen = listen
        self._connect = connect
        self._multicast = multicast
        self._queue: deque = deque()
        self._queue_size = max(1, int(queue_size))
        self._cv = threading.Condition()
        self._gate = threading.Event()
        self._gate.set()
        self._busy = False
        self._closing = False
        self._session: Any = None
        self._publishers: dict[str, Any] = {}
        self._latest_status: bytes = b"{}"
        self._config_bytes: bytes = b"{}"
        self._thread: threading.Thread | None = None
        self._keepalive: list[Any] = []

    # -- lifecycle -------------------------------------------------------------------------

    def __enter__(self) -> TelemetryPublisher:
        self.open()
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    def open(self) -> TelemetryPublisher:
        if not self.enabled or self._session is not None:
            return self
        import zenoh

        if self._config_file:
            self._session = zenoh.open(zenoh_config(config_file=self._config_file))
            try:
                conf = zenoh.Config.from_file(self._config_file)
                listen = conf.get_json("listen/endpoints")
                self.endpoint = listen[0] if isinstance(listen, list) and listen else None
            except Exception:
                self.endpoint = None
        elif self._listen is not None:
            self._session = zenoh.open(zenoh_config("peer", self._listen, self._connect or [], self._multicast))
            self.endpoint = self._listen[0] if self._listen else None
        else:
            try:
                self._session = zenoh.open(
                    zenoh_config("peer", [DEFAULT_ENDPOINT], self._connect or [], self._multicast)
                )
                self.endpoint = DEFAULT_ENDPOINT
            except zenoh.ZError:
                last: Exception | None = None
                for _ in range(5):
                    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
                    connect = list(self._connect) if self._connect is not None else [DEFAULT_ENDPOINT]
                    try:
                        self._session = zenoh.open(zenoh_config("peer", [ep], connect, self._multicast))
                        self.endpoint = ep
                        break
                    except zenoh.ZError as exc:  # lost the race for that port: try another
                        last = exc
                else:
                    raise RuntimeError(f"could not open a Zenoh session: {last}")
        s = self._session
        self._keepalive.append(s.liveliness().declare_token(T.zenoh_key(self.vehicle, T.ALIVE)))
        status_key = T.zenoh_key(self.vehicle, T.QUERY_STATUS)
        config_key = T.zenoh_key(self.vehicle, T.QUERY_CONFIG)
        json_enc = zenoh.Encoding.APPLICATION_JSON
        # Replies run on Zenoh's threads and read a bytes reference: no lock with the loop needed.
        self._keepalive.append(
            s.declare_queryable(status_key, lambda q: q.reply(status_key, self._latest_status, encoding=json_enc))
        )
        self._keepalive.append(
            s.declare_queryable(config_key, lambda q: q.reply(config_key, self._config_bytes, encoding=json_enc))
        )
        self._thread = threading.Thread(target=self._run, name=f"telemetry-{self.vehicle}", daemon=True)
        self._thread.start()
        return self

    def close(self) -> None:
        """Send what is queued (best effort, up to ~1 s), then close the session."""
        if self._session is None:
            return
        self._gate.set()
        self.flush(1.0)
        with self._cv:
            self._closing = True
            self._cv.notify_all()
        if self._thread is not None:
            self._thread.join(2.0)
        for obj in reversed(self._keepalive):
            try:
                obj.undeclare()
            except Exception:
                pass
        self._keepalive.clear()
        # Zenoh batches puts and drops unsent batches when the session closes: give the last
        # messages a moment on the wire (measured: without it the final ~0.4 s of a demo was lost)
        time.sleep(CLOSE_LINGER_S)
        try:
            self._session.close()
        except Exception:
            pass
        self._session = None

    # -- the caller's side (never blocks) ---------------------------------------------------

    def publish(self, topic: str, message: Mapping[str, Any] | bytes) -> None:
        """Queue one message (a dict, or bytes already made by ``protocols.topics.encode``).

        Constant time, no I/O, no encoding: the dict must not be mutated afterwards. When the
        queue is full the oldest message is dropped and counted in ``.drops``.
        """
        if self._session is None:
            return
        with self._cv:
            if len(self._queue) >= self._queue_size:
                self._queue.popleft()
                self.drops += 1
            self._queue.append((topic, message))
            self._cv.notify()

    def set_config(self, config: Mapping[str, Any], seed: int | None = None) -> None:
        """What the ``companion/<vehicle>/config`` queryable answers (companion.Config JSON)."""
        self._config_bytes = T.encode("config", config_message(self.vehicle, 0, config, seed))

    def flush(self, timeout: float = 1.0) -> bool:
        """Wait until the queue is empty (tests, shutdown). True if it emptied in time."""
        if self._session is None:
            return True
        with self._cv:
            return self._cv.wait_for(lambda: not self._queue and not self._busy, timeout)

    @contextmanager
    def paused(self) -> Iterator[None]:
        """Hold the background thread (messages queue up and the oldest drop): for tests and for
        measuring ``publish()`` under a full queue."""
        self._gate.clear()
        try:
            yield
        finally:
            self._gate.set()

    # -- the background thread -----------------------------------------------------------------

    def _publisher(self, topic: str):
        pub = self._publishers.get(topic)
        if pub is None:
            import zenoh

            pub = self._session.declare_publisher(
                T.zenoh_key(self.vehicle, topic),
                encoding=zenoh.Encoding.APPLICATION_JSON.with_schema(T.topic(topic).schema),
                congestion_control=zenoh.CongestionControl.DROP,  # never wait for the network
            )
            self._publishers[topic] = pub
        return pub

    def _run(self) -> None:
        while True:
            self._gate.wait()
            with self._cv:
                self._cv.wait_for(lambda: self._queue or self._closing)
                if not self._queue and self._closing:
                    return
                batch = list(self._queue)
                self._queue.clear()
                self._busy = True
            for topic, message in batch:
                try:
                    data = message if isinstance(message, (bytes, bytearray)) else T.encode(topic, message)
                    if topic == "status":
                        self._latest_status = bytes(data)
                    self._publisher(topic).put(data)
                    self.published += 1
                except Exception as exc:  # a bad message or a closed session must not kill the thread
                    self.errors += 1
                    if self.errors == 1:
                        print(f"telemetry: publish failed on {topic}: {exc}", file=sys.stderr)
            with self._cv:
                self._busy = False
                self._cv.notify_all()


def make_publisher(vehicle: str, enabled: bool = True, zenoh_config: str | None = None, **kwargs: Any):
    """TelemetryPublisher when enabled, else NullPublisher (what ``--no-zenoh`` selects)."""
    if not enabled:
        return NullPublisher(vehicle)
    return TelemetryPublisher(vehicle, zenoh_config, True, **kwargs)
