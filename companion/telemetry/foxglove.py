"""Live telemetry for Foxglove (and Lichtblick): a Foxglove WebSocket server built with Foxglove's
own SDK (``foxglove-sdk``), serving the same topics, schemas and bytes as the MCAP log.

Every message goes out on channel ``/<vehicle>/<topic>`` (``protocols.topics.mcap_topic``) with
message encoding ``json`` and the topic's JSON schema (encoding ``jsonschema``, the same schema
text the MCAP Schema records hold), stamped with its recorded time ``t_ns`` as the log time. A
channel is advertised when its first message arrives, so a viewer sees the topics this run has.

Three pieces:

* :class:`FoxgloveServer`: one ``foxglove.Context`` and WebSocket server; ``write(mcap_topic,
  t_ns, data)`` logs recorded bytes. The SDK's server keeps a bounded backlog per viewer and drops
  that viewer's oldest message when it is full, so a viewer that does not read never holds up
  the writer. ``replay --foxglove`` uses it directly.
* :class:`FoxgloveRelay` (``run`` and ``demo``): the server in a process of its own at idle CPU
  priority (``python -m companion.telemetry.foxglove``), with a local ingest socket (AF_UNIX,
  authenticated by a random key). Every vehicle's telemetry child forwards to it, so ``demo
  --vehicles N`` serves all vehicles on one port, kept apart by their ``/<vehicle>/`` prefix, and
  serving viewers costs the control loop's process nothing.
* :class:`FoxgloveForwarder`: the sink in a vehicle's telemetry child
  (:mod:`companion.telemetry.process`) beside the Zenoh publisher and the MCAP recorder; it gets
  the same encoded bytes. ``write`` only appends to a bounded queue (by bytes; the oldest message
  is dropped and counted when full) and a thread sends batches to the relay, so the relay being
  slow or gone never blocks the telemetry hub (and so never the lockstep loop).

``config`` and ``scene/obstacle`` are sent once (or now and then), before a viewer may connect:
when a viewer subscribes to one of them the server sends the latest one again (to every viewer
subscribed to it; a repeat is harmless), so a late viewer still gets the configuration (the
layout's ``d_des``) and the obstacle.

``[HOST:]PORT`` (``--foxglove``): default port 8765, host 127.0.0.1 (loopback) unless given;
``0.0.0.0`` serves the LAN (no authentication: only on a trusted network). Port 0 picks a free
port, which is printed.
"""

from __future__ import annotations

import os
import pickle
import signal
import subprocess
import sys
import threading
import time
from collections import deque
from collections.abc import Mapping
from multiprocessing.connection import Client, Connection, Listener
from typing import Any

from companion.telemetry.child import spawn
from protocols import topics as T
from protocols.errors import FieldError

DEFAULT_HOST = "127.0.0.1"
DEFAULT_PORT = 8765
SERVER_NAME = "boundary-companion"
# Messages buffered per viewer by the SDK's server before it drops that viewer's oldest (the SDK's
# default is 1024). A lockstep demo sends ~13 messages per control step, in bursts when the idle
# relay gets the CPU back; 16384 keeps a reading viewer from losing messages in such a burst.
VIEWER_BACKLOG = 16384
# The forwarder's queue, in bytes of message data: about 40 s of a demo's telemetry (~1 MB/s at
# lockstep speed); beyond it the oldest message is dropped and counted.
FORWARD_QUEUE_BYTES = 64 << 20
FORWARD_BATCH = 512
LATCHED_TOPICS = ("config", "scene/obstacle", "fence", "scene/fence")  # re-sent to a viewer that subscribes late
CLOSE_LINGER_S = 0.5  # s the server stays up after the last message while a viewer is subscribed
RELAY_START_S = 30.0  # s to wait for the relay process to open its server (a busy machine)


def parse_address(text: str | None, *, option: str = "--foxglove") -> tuple[str, int]:
    """``[HOST:]PORT`` -> (host, port); ``None`` or ``""`` gives the defaults (127.0.0.1, 8765).
    IPv6 hosts in brackets (``[::1]:8765``). A bad value is a :class:`FieldError` naming
    ``option``."""
    if text is None or str(text).strip() == "":
        return DEFAULT_HOST, DEFAULT_PORT
    s = str(text).strip()
    host, sep, port_s = s.rpartition(":")
    if not sep:
        host, port_s = DEFAULT_HOST, s
    host = host.strip("[]") or DEFAULT_HOST
    try:
        port = int(port_s)
    except ValueError:
        raise FieldError(option, f"must be [HOST:]PORT with PORT a number 0..65535, got {text!r}") from None
    if not 0 <= port <= 65535:
        raise FieldError(option, f"PORT must be in 0..65535, got {port}")
    return host, port


def ws_url(host: str, port: int) -> str:
    """The URL a viewer opens (``ws://127.0.0.1:8765``); a wildcard host reads as loopback."""
    shown = "127.0.0.1" if host in ("0.0.0.0", "") else ("localhost" if host == "::" else host)
    if ":" in shown:
        shown = f"[{shown}]"
    return f"ws://{shown}:{port}"


def schema_name_of(topic_name: str) -> str | None:
    """The schema of a topic under the vehicle (``scene`` -> ``foxglove.SceneUpdate``); None for
    a topic the project does not know (a foreign log's channel: served schemaless)."""
    t = T.TOPICS.get(topic_name)
    return t.schema if t is not None else None


class _Listener:
    """The SDK's server listener: counts subscriptions and asks for latched messages again."""

    def __init__(self, server: FoxgloveServer) -> None:
        self._server = server

    def on_subscribe(self, client: Any, channel: Any) -> None:
        self._server._subscribed(channel.topic, +1)

    def on_unsubscribe(self, client: Any, channel: Any) -> None:
        self._server._subscribed(channel.topic, -1)


class FoxgloveServer:
    """A Foxglove WebSocket server for the project's topics (see the module docstring).

    host, port : where to listen (port 0: a free one, then in ``.port``). backlog : messages
    buffered per viewer. playback_range : (start_ns, end_ns) of a recording being replayed
    (advertised to viewers), or None for live data.
    """

    def __init__(
        self,
        host: str = DEFAULT_HOST,
        port: int = DEFAULT_PORT,
        *,
        backlog: int = VIEWER_BACKLOG,
        name: str = SERVER_NAME,
    ) -> None:
        self.host = host
        self.requested_port = int(port)
        self.port: int | None = None
        self.backlog = int(backlog)
        self.name = name
        self.logged = 0
        self.errors = 0
        self.subscriptions = 0  # current (viewer, channel) subscriptions
        self.subscribed_ever = 0
        self._context: Any = None
        self._server: Any = None
        self._channels: dict[str, Any] = {}
        self._latest: dict[str, tuple[int, bytes]] = {}  # latched topics: last (t_ns, data)
        self._lock = threading.Lock()
        self._cv = threading.Condition(self._lock)
        self._channels_lock = threading.Lock()
        self._resend: deque[str] = deque()
        self._resender: threading.Thread | None = None
        self._closing = False

    def open(self) -> FoxgloveServer:
        """Start listening; a taken port or a bad host is a :class:`FieldError` (``--foxglove``)."""
        import foxglove

        self._context = foxglove.Context()
        try:
            self._server = foxglove.start_server(
                name=self.name,
                host=self.host,
                port=self.requested_port,
                context=self._context,
                server_listener=_Listener(self),  # type: ignore[arg-type]  # duck-typed listener
                message_backlog_size=self.backlog,
            )
        except Exception as exc:  # the SDK raises a RuntimeError-like error for a taken port
            raise FieldError("--foxglove", f"cannot serve on {self.host}:{self.requested_port}: {exc}") from None
        self.port = int(self._server.port)
        self._resender = threading.Thread(target=self._resend_latched, name="foxglove-latch", daemon=True)
        self._resender.start()
        return self

    @property
    def url(self) -> str:
        return ws_url(self.host, self.port if self.port is not None else self.requested_port)

    def channel(self, mcap_topic: str, schema_name: str | None):
        """The channel of ``mcap_topic``, created (advertised) on first use."""
        ch = self._channels.get(mcap_topic)
        if ch is None:
            import foxglove

            schema = None
            if schema_name and (T.SCHEMA_DIR / f"{schema_name}.json").exists():
                schema = foxglove.Schema(name=schema_name, encoding=T.SCHEMA_ENCODING, data=T.schema_bytes(schema_name))
            # the relay writes from one thread per vehicle; a lock of its own, never held by the
            # SDK's callbacks (which take _lock)
            with self._channels_lock:
                ch = self._channels.get(mcap_topic)
                if ch is None:
                    ch = foxglove.Channel(
                        mcap_topic, schema=schema, message_encoding=T.MESSAGE_ENCODING, context=self._context
                    )
                    self._channels[mcap_topic] = ch
        return ch

    def write(self, mcap_topic: str, t_ns: int, data: bytes, schema_name: str | None = None) -> None:
        """Log one message's recorded bytes at log time ``t_ns`` (never blocks on a viewer)."""
        if self._server is None:
            return
        split = T.split_mcap_topic(mcap_topic)
        if schema_name is None and split is not None:
            schema_name = schema_name_of(split[1])
        try:
            if split is not None and split[1] in LATCHED_TOPICS:
                with self._lock:
                    self._latest[mcap_topic] = (int(t_ns), bytes(data))
            self.channel(mcap_topic, schema_name).log(bytes(data), log_time=int(t_ns))
            self.logged += 1
        except Exception as exc:  # one bad message must not stop the others
            self.errors += 1
            if self.errors == 1:
                print(
                    f"companion: Foxglove: could not send on {mcap_topic}: {type(exc).__name__}: {exc}", file=sys.stderr
                )

    def _subscribed(self, mcap_topic: str, delta: int) -> None:
        # runs on the SDK's thread: only note it; the resender thread logs
        with self._cv:
            self.subscriptions = max(0, self.subscriptions + delta)
            if delta > 0:
                self.subscribed_ever += 1
                if mcap_topic in self._latest:
                    self._resend.append(mcap_topic)
            self._cv.notify_all()

    def _resend_latched(self) -> None:
        while True:
            with self._cv:
                self._cv.wait_for(lambda: self._resend or self._closing)
                if self._closing:
                    return
                topic = self._resend.popleft()
                t_ns, data = self._latest[topic]
                ch = self._channels.get(topic)
            time.sleep(0.05)  # the SDK sends to a new subscriber only after it has answered it
            if ch is not None:
                try:
                    ch.log(data, log_time=t_ns)
                except Exception:
                    self.errors += 1

    def wait_for_subscriber(self, timeout: float) -> bool:
        """Up to ``timeout`` s for a viewer to subscribe to any channel (True if one did)."""
        with self._cv:
            return self._cv.wait_for(lambda: self.subscribed_ever > 0, max(0.0, timeout))

    def stats(self) -> dict[str, Any]:
        return {
            "port": self.port,
            "logged": self.logged,
            "errors": self.errors,
            "channels": len(self._channels),
            "subscriptions": self.subscriptions,
        }

    def close(self) -> None:
        """Stop serving. With a viewer subscribed, first give the messages still in its backlog
        :data:`CLOSE_LINGER_S` to leave: the SDK has no flush, and ``stop`` drops them
        (measured: the last ~13 messages of a replay were lost without it)."""
        with self._cv:
            self._closing = True
            self._cv.notify_all()
            linger = self.subscriptions > 0 and self._server is not None
        if linger:
            time.sleep(CLOSE_LINGER_S)
        if self._server is not None:
            try:
                self._server.stop()
            except Exception:
                pass
            self._server = None
        for ch in self._channels.values():
            try:
                ch.close()
            except Exception:
                pass

    def __enter__(self) -> FoxgloveServer:
        return self.open() if self._server is None else self

    def __exit__(self, *exc: Any) -> None:
        self.close()


# ---------------------------------------------------------------------------------------------
# the forwarder (a sink in a vehicle's telemetry child)


class FoxgloveForwarder:
    """Sends one vehicle's encoded telemetry to a :class:`FoxgloveRelay` (see the module docstring).

    vehicle : its name (the channel prefix). address, authkey : the relay's ingest socket
    (``FoxgloveRelay.sink_config()``). ``write`` has the recorder's signature, so the telemetry
    hub calls it with the bytes it records. Counters: ``forwarded``, ``drops`` (queue full),
    ``errors`` (the relay was unreachable or went away: the rest is dropped and counted too).
    """

    enabled = True

    def __init__(self, vehicle: str, address: str, authkey: bytes, *, queue_bytes: int = FORWARD_QUEUE_BYTES) -> None:
        self.vehicle = T.check_vehicle(vehicle)
        self.forwarded = 0
        self.drops = 0
        self.errors = 0
        self.failed: str | None = None
        self._queue: deque[tuple[str, int, bytes]] = deque()
        self._queued_bytes = 0
        self._queue_bytes = int(queue_bytes)
        self._cv = threading.Condition()
        self._busy = False
        self._closing = False
        try:
            self._conn: Connection | None = Client(address, family="AF_UNIX", authkey=authkey)
            self._conn.send_bytes(pickle.dumps({"vehicle": self.vehicle}))
        except Exception as exc:
            self._conn = None
            self._fail(f"cannot reach the Foxglove server process ({type(exc).__name__}: {exc})")
        self._thread = threading.Thread(target=self._run, name=f"foxglove-forward-{vehicle}", daemon=True)
        self._thread.start()

    def _fail(self, why: str) -> None:
        if self.failed is None:
            self.failed = why
            print(f"companion: Foxglove for {self.vehicle}: {why}; not serving it", file=sys.stderr)

    def write(self, topic: str, t_ns: int, data: bytes) -> bool:
        """Queue one encoded message (constant time; drops the oldest when the queue is full)."""
        if self._conn is None:
            self.drops += 1
            return False
        data = bytes(data)
        with self._cv:
            self._queue.append((topic, int(t_ns), data))
            self._queued_bytes += len(data)
            while self._queued_bytes > self._queue_bytes and len(self._queue) > 1:
                _, _, old = self._queue.popleft()
                self._queued_bytes -= len(old)
                self.drops += 1
            self._cv.notify()
        return True

    def _run(self) -> None:
        while True:
            with self._cv:
                self._cv.wait_for(lambda: self._queue or self._closing)
                if not self._queue:
                    return
                n = min(len(self._queue), FORWARD_BATCH)
                batch = [self._queue.popleft() for _ in range(n)]
                self._queued_bytes -= sum(len(b[2]) for b in batch)
                self._busy = True
            try:
                if self._conn is None:
                    raise OSError("not connected")
                self._conn.send_bytes(pickle.dumps(batch, protocol=pickle.HIGHEST_PROTOCOL))
                self.forwarded += len(batch)
            except Exception as exc:  # the relay is gone: count what is lost from now on
                self.errors += 1
                self.drops += len(batch)
                if self._conn is not None:
                    self._fail(f"lost the Foxglove server process ({type(exc).__name__}: {exc})")
                    try:
                        self._conn.close()
                    except Exception:
                        pass
                    self._conn = None
            with self._cv:
                self._busy = False
                self._cv.notify_all()

    def flush(self, timeout: float = 5.0) -> bool:
        with self._cv:
            return self._cv.wait_for(lambda: not self._queue and not self._busy, timeout)

    def stats(self) -> dict[str, Any]:
        return {"forwarded": self.forwarded, "drops": self.drops, "errors": self.errors, "failed": self.failed}

    def close(self, timeout: float = 30.0) -> None:
        """Send what is queued (up to ``timeout`` s), then close the connection."""
        self.flush(timeout)
        with self._cv:
            self._closing = True
            self._cv.notify_all()
        self._thread.join(timeout)
        if self._conn is not None:
            try:
                self._conn.close()
            except Exception:
                pass
            self._conn = None


def open_forwarder(vehicle: str, config: Mapping[str, Any] | None) -> FoxgloveForwarder | None:
    """The forwarder of ``config`` (``FoxgloveRelay.sink_config()``), or None without one."""
    if not config:
        return None
    return FoxgloveForwarder(vehicle, config["address"], config["authkey"])


# ---------------------------------------------------------------------------------------------
# the relay: the server in a process of its own


class FoxgloveRelay:
    """The Foxglove server of a ``run`` or ``demo``, in a child process at idle CPU priority.

    ``FoxgloveRelay(host, port)`` starts it and waits until it listens (a taken port is a
    :class:`FieldError`); ``.port`` and ``.url`` say where; ``sink_config()`` is what each
    vehicle's telemetry child needs to forward to it; ``close()`` stops it after the vehicles'
    telemetry has closed (their forwarders flush on close). The child ignores SIGINT/SIGTERM/SIGHUP
    (the parent decides) and exits when the parent's pipe closes.
    """

    def __init__(self, host: str = DEFAULT_HOST, port: int = DEFAULT_PORT, *, backlog: int = VIEWER_BACKLOG) -> None:
        self.host = host
        self.port: int | None = None
        self.stats: dict[str, Any] = {}
        self._authkey = os.urandom(32)
        self._proc: subprocess.Popen | None
        self._proc, self._ctl, self._replies = spawn("companion.telemetry.foxglove")
        self._ctl.send({"host": host, "port": int(port), "authkey": self._authkey, "backlog": int(backlog)})
        reply = None
        if self._replies.poll(RELAY_START_S):
            try:
                reply = self._replies.recv()
            except (EOFError, OSError):
                reply = None
        if reply is None or reply[0] != "opened":
            self.close()
            if reply is not None and reply[0] == "failed":
                raise FieldError("--foxglove", reply[1])
            raise RuntimeError("the Foxglove server process did not start")
        self.port = int(reply[1]["port"])
        self._address = reply[1]["address"]

    @property
    def url(self) -> str:
        return ws_url(self.host, self.port or 0)

    def sink_config(self) -> dict[str, Any]:
        return {"address": self._address, "authkey": self._authkey}

    def close(self, timeout: float = 10.0) -> dict[str, Any]:
        """Stop the server (after the forwarders closed); its final counts."""
        proc = getattr(self, "_proc", None)
        if proc is None:
            return self.stats
        try:
            self._ctl.send(("close",))
        except OSError:
            pass
        if self._replies.poll(timeout):
            try:
                reply = self._replies.recv()
                if reply[0] == "closed":
                    self.stats = reply[1]
            except (EOFError, OSError):
                pass
        try:
            proc.wait(timeout)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
        self._ctl.close()
        self._replies.close()
        self._proc = None
        return self.stats

    def __enter__(self) -> FoxgloveRelay:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


def add_argument(p: Any, *, what: str = "the telemetry") -> None:
    """``--foxglove [HOST:]PORT`` on a subcommand's parser (``run``, ``demo``, ``replay``)."""
    p.add_argument(
        "--foxglove",
        nargs="?",
        const="",
        default=None,
        metavar="[HOST:]PORT",
        help=f"serve {what} to Foxglove/Lichtblick on a WebSocket (default 127.0.0.1:{DEFAULT_PORT}; "
        "a HOST such as 0.0.0.0 serves the network; PORT 0 picks a free one)",
    )


def start_relay(args: Any, say: Any = None) -> FoxgloveRelay | None:
    """The relay of ``--foxglove`` (None when not asked for), stored on ``args.foxglove_relay``
    so :func:`companion.commands.run.open_session_log` hands its sink to every vehicle."""
    if getattr(args, "foxglove", None) is None:
        args.foxglove_relay = None
        return None
    host, port = parse_address(args.foxglove)
    relay = FoxgloveRelay(host, port)
    args.foxglove_relay = relay
    line = f"Foxglove: serving on {relay.url} (Foxglove: Open connection > Foxglove WebSocket)"
    if say is not None:
        say(line)
    else:  # also with --json / --quiet: where to connect (with PORT 0 the only way to know it)
        print(f"companion: {line}", file=sys.stderr, flush=True)
    return relay


def _serve_connection(conn: Connection, server: FoxgloveServer, conns: list) -> None:
    """One forwarder's messages onto the server until it closes."""
    try:
        hello = pickle.loads(conn.recv_bytes())
        vehicle = T.check_vehicle(str(hello["vehicle"]))
        prefix = f"/{vehicle}/"
        while True:
            batch = pickle.loads(conn.recv_bytes())
            for topic, t_ns, data in batch:
                server.write(prefix + topic, t_ns, data, schema_name_of(topic))
    except (EOFError, OSError):
        pass
    except Exception as exc:  # a malformed batch: say it, drop this connection
        server.errors += 1
        print(f"companion: Foxglove relay: dropped a connection ({type(exc).__name__}: {exc})", file=sys.stderr)
    finally:
        conn.close()
        conns.remove(conn)


VIEWER_NICE = 10  # the relay's nice increment: below the control loop and the recorder


def _viewer_priority() -> None:
    """Run the relay below the service and its recorder (nice ``VIEWER_NICE``, an increment on the
    service's own). Not ``SCHED_IDLE``: beside busy processes that gets no CPU at all (the telemetry
    child's finding, README "under load"), and viewers would see nothing; at nice 10 they get a
    small share, and what a viewer cannot take is dropped and counted, never waited for."""
    try:
        os.nice(VIEWER_NICE)
    except OSError:
        pass


def _relay_main(ctl: Connection, replies: Connection) -> None:
    for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):
        signal.signal(sig, signal.SIG_IGN)
    _viewer_priority()  # before the SDK starts its threads: they inherit it
    cfg = ctl.recv()
    server = FoxgloveServer(cfg["host"], cfg["port"], backlog=cfg["backlog"])
    try:
        server.open()
    except FieldError as exc:
        replies.send(("failed", exc.rule))
        return
    listener = Listener(family="AF_UNIX", authkey=cfg["authkey"])
    replies.send(("opened", {"port": server.port, "address": listener.address}))
    conns: list[Connection] = []
    threads: list[threading.Thread] = []

    def accept() -> None:
        while True:
            try:
                conn = listener.accept()
            except OSError:  # closed
                return
            except Exception:  # a peer without the key: refused
                continue
            conns.append(conn)
            t = threading.Thread(target=_serve_connection, args=(conn, server, conns), daemon=True)
            threads.append(t)
            t.start()

    threading.Thread(target=accept, name="foxglove-accept", daemon=True).start()
    try:
        while True:
            try:
                msg = ctl.recv()
            except (EOFError, OSError):  # the parent is gone
                break
            if msg[0] == "close":
                break
    finally:
        for t in threads:  # the forwarders close before the relay is told to
            t.join(5.0)
        try:
            listener.close()
        except Exception:
            pass
        server.close()
        import resource

        ru = resource.getrusage(resource.RUSAGE_SELF)  # the SDK's threads included
        try:
            replies.send(("closed", server.stats() | {"cpu_s": round(ru.ru_utime + ru.ru_stime, 3)}))
        except OSError:
            pass


if __name__ == "__main__":
    _relay_main(Connection(int(sys.argv[1]), writable=False), Connection(int(sys.argv[2]), readable=False))
