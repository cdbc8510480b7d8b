"""Telemetry in a child process: the control loop hands each step over, and a child process builds,
encodes, publishes (Zenoh) and records (MCAP) it.

Why a process. Building and recording one step's telemetry costs about 1 ms of Python: the
messages, their JSON, the MCAP writer and the Zenoh puts. In the control loop's own process this
work runs on a thread that needs the GIL, and it needs one of the two cores exactly when the
update's parallel kernels want both. The lockstep demo ran at 18.5-19.2x real time with that
thread, against 23.6-23.8x with its work skipped (complex scenario, 5000 particles). Here the
loop's side only pickles each batch of queued items, about 0.04 ms per step. The child runs in its
own process at the normal priority (``LOCKSTEP_NICE``, ``LIVE_NICE``: see :func:`_child_priority`
for why; ``SCHED_IDLE``, used before, starved it for good beside busy processes).

:class:`TelemetryProcess` has the interface of :class:`companion.telemetry.hub.TelemetryHub` (``step``,
``emit``, ``frame``, ``flush``, ``close``, ``live``, ``drops``) and gives the same bytes, because the
child runs one. ``when_full`` keeps its meaning:

* ``"wait"`` (lockstep): the loop waits when the child falls behind, so the log stays complete.
* ``"drop"`` (live): the oldest queued item is dropped and counted (:attr:`TelemetryProcess.dropped`).

Nothing is lost silently: at close the parent hands its counts to the child, which writes them in
the file's "end" metadata record (:func:`companion.telemetry.recorder.end_record`) after the last message.
A child whose parent went away without closing writes an end record that says so.

:attr:`TelemetryProcess.recorder` and :attr:`TelemetryProcess.publisher` stand in for the child's
recorder and publisher. They carry ``failed``, ``counts``, ``lost``, ``written``, ``path``,
``published``, ``endpoint`` and ``enabled``, as the child last reported them (it reports on every
flush and at close).

The child ignores SIGINT, SIGTERM and SIGHUP: Ctrl-C, a closed terminal or a service manager's
stop reach the whole process group, and the parent decides when to stop. When the parent goes away
without closing (even by SIGKILL), the child sees the end of its pipe, finishes the MCAP file and
exits.

Protocol: the parent sends the configuration, then pickled lists of the hub's queue items on one
pipe, plus the control tuples ``("flush", n)`` and ``("close", counts)``. The child answers on a
second pipe with ``("opened", info)``, ``("failed", reason)``, ``("flushed", n, stats)`` and ``("closed", stats)``.
"""

from __future__ import annotations

import os
import pickle
import signal
import sys
import threading
import time
from collections.abc import Mapping
from multiprocessing.connection import Connection
from typing import TYPE_CHECKING, Any

from companion.telemetry.child import spawn
from companion.telemetry.loop_queue import LoopQueue
from protocols import topics as T

# s close() waits for the child's final report (then leaves it to finish alone, saying so). A guard
# against a child that is stuck, not a budget: at its priority the child keeps up with the loop, so
# what is left at close is at most its queues' worth (a few seconds on a saturated machine).
CLOSE_WAIT_S = 60.0
# The child's priority (see _child_priority): nice LOCKSTEP_NICE in lockstep runs, LIVE_NICE in live
# ones; the environment may set either (an int, or "idle" for SCHED_IDLE), for measuring.
PRIORITY_ENV = "COMPANION_TELEMETRY_PRIORITY"
LOCKSTEP_NICE = 0
LIVE_NICE = 0
# The child's Zenoh queue: its hub catches up in bursts after the loop has kept the CPU busy, and
# a burst must not overflow the publisher's queue (1024 by default, measured: ~1.4% of a demo's
# messages dropped); the loop's side is bounded by the parent's queue anyway.
CHILD_PUBLISH_QUEUE = 16384
# The feeder thread wakes for each queued step (and for a full batch of frames), not for every
# frame: one pickle and one write per control period. Frames with no step after them (no sensor)
# go out within FEED_PERIOD_S.
FEED_PERIOD_S = 0.05
FEED_BATCH = 256
# ``failed`` is read on every control step (the status message): it looks at the child's replies
# at most this often instead of one poll syscall per step.
REPLY_CHECK_S = 0.2


class _Stats:
    """Attribute bag standing in for the child's recorder or publisher (``close`` is a no-op:
    the child closes the real one)."""

    def __init__(self, owner: TelemetryProcess, **values: Any) -> None:
        self._owner = owner
        self.__dict__.update(values)

    if TYPE_CHECKING:  # the fields are the keyword arguments given

        def __getattr__(self, name: str) -> Any: ...
        def __setattr__(self, name: str, value: Any) -> None: ...

    def close(self) -> None:
        pass


class _RecorderStats(_Stats):
    @property
    def failed(self) -> str | None:
        return self._owner.failed


class TelemetryProcess(LoopQueue):
    """The telemetry hub of one vehicle, run in a child process (see the module docstring).

    vehicle : key chunk. path : MCAP file to record (None: no recording). metadata : the file's
    ``run`` metadata. zenoh : publish on Zenoh (``zenoh_config`` as in
    :class:`companion.telemetry.publisher.TelemetryPublisher`). when_full, scene_every, queue_size : as in
    :class:`companion.telemetry.hub.TelemetryHub`. publisher_kwargs : extra keyword arguments of the
    publisher (``listen``, ``connect``, ``multicast``). foxglove : forward the same bytes to a
    Foxglove server process (``companion.telemetry.foxglove.FoxgloveRelay.sink_config()``), or None.
    """

    def __init__(
        self,
        vehicle: str,
        *,
        path: str | os.PathLike | None,
        metadata: Mapping[str, Any] | None = None,
        zenoh: bool = False,
        zenoh_config: str | None = None,
        when_full: str = "drop",
        scene_every: int = 1,
        queue_size: int = 4096,
        publisher_kwargs: Mapping[str, Any] | None = None,
        foxglove: Mapping[str, Any] | None = None,
    ) -> None:
        self._init_queue(queue_size, when_full)
        self.vehicle = T.check_vehicle(vehicle)
        self.live = path is not None or bool(zenoh) or bool(foxglove)
        self._lost_in_transit = 0  # items that could not be handed to the child
        self._unpicklable = 0  # items that could not be pickled (dropped, counted in errors)
        self._child_errors = 0
        self._failed: str | None = None
        self._dead: str | None = None
        self._replies_lock = threading.Lock()
        self._next_reply_check = 0.0
        self._send_lock = threading.Lock()  # the feeder's batches and flush/close's control tuples
        self._flushes = 0
        self._acked = 0
        self._closed_stats: dict | None = None
        self.recorder = _RecorderStats(
            self,
            path=None if path is None else os.fspath(path),
            counts={},
            lost=0,
            written=0,
            bytes_written=0,
            enabled=path is not None,
        )
        self.publisher = _Stats(self, enabled=bool(zenoh), endpoint=None, published=0, drops=0, errors=0)
        self.foxglove = _Stats(self, enabled=bool(foxglove), forwarded=0, drops=0, errors=0, failed=None)
        cfg = {
            "vehicle": self.vehicle,
            "path": self.recorder.path,
            "metadata": dict(metadata or {}),
            "zenoh": bool(zenoh),
            "zenoh_config": zenoh_config,
            "scene_every": int(scene_every),
            "publisher_kwargs": dict(publisher_kwargs or {}),
            "foxglove": dict(foxglove) if foxglove else None,
            "lockstep": when_full == "wait",
        }
        self._proc = None
        if not self.live:  # --no-zenoh --no-log: every call returns at once, as the hub's
            return
        self._proc, self._data, self._replies = spawn("companion.telemetry.process")
        self._send(cfg)
        self._thread = threading.Thread(target=self._run, name=f"telemetry-feed-{self.vehicle}", daemon=True)
        self._thread.start()

    # -- the loop's side: LoopQueue's step/emit/frame, waking the feeder once per step -----------

    def _wake_for(self, item: tuple) -> bool:
        return item[0] == "step" or len(self._queue) >= FEED_BATCH

    def _gone(self) -> bool:
        return self._dead is not None or self._closing

    # -- feeding the child ----------------------------------------------------------------

    def _run(self) -> None:
        while True:
            with self._cv:
                self._cv.wait_for(lambda: self._wake or self._closing, FEED_PERIOD_S)
                self._wake = False
                if not self._queue:
                    if self._closing:
                        return
                    continue
                batch = list(self._queue)
                self._queue.clear()
                self._busy = True
                self._cv.notify_all()  # a waiting producer may go on
            self._send(batch)
            with self._cv:
                self._busy = False
                self._cv.notify_all()

    def _pickle(self, msg: Any) -> bytes:
        try:
            return pickle.dumps(msg, protocol=pickle.HIGHEST_PROTOCOL)
        except Exception as exc:  # an item that cannot cross: drop it, keep the rest of the batch
            if not isinstance(msg, list):
                raise
            good = []
            for item in msg:
                try:
                    pickle.dumps(item, protocol=pickle.HIGHEST_PROTOCOL)
                    good.append(item)
                except Exception:
                    self._unpicklable += 1
            if self._unpicklable == len(msg) - len(good):  # the first time: say what
                print(f"companion: telemetry item dropped ({type(exc).__name__}: {exc})", file=sys.stderr)
            return pickle.dumps(good, protocol=pickle.HIGHEST_PROTOCOL)

    def _send(self, msg: Any) -> bool:
        if self._dead is None:
            try:
                data = self._pickle(msg)
                with self._send_lock:
                    self._data.send_bytes(data)
                return True
            except (OSError, ValueError) as exc:  # the child is gone (BrokenPipeError) or the pipe closed
                self._died(f"{type(exc).__name__}: {exc}")
        if isinstance(msg, list):
            self._lost_in_transit += len(msg)
        return False

    def _died(self, why: str) -> None:
        with self._cv:
            if self._dead is not None:
                return
            code = self._proc.poll() if self._proc is not None else None
            self._dead = f"telemetry process exited ({why}{'' if code is None else f', exit code {code}'})"
            self._failed = self._failed or self._dead
            self._cv.notify_all()
        print(f"companion: {self._dead}: telemetry and recording stopped", file=sys.stderr)

    # -- the child's answers ----------------------------------------------------------------

    def _read_replies(self, timeout: float = 0.0) -> bool:
        """Handle the replies that arrive within ``timeout`` s; False when the child is gone."""
        if self._proc is None:
            return False
        with self._replies_lock:
            wait = timeout
            while True:
                try:
                    if not self._replies.poll(wait):
                        return True
                    reply = self._replies.recv()
                except (EOFError, OSError):
                    return False
                self._on_reply(reply)
                wait = 0.0

    def _on_reply(self, reply: tuple) -> None:
        kind = reply[0]
        if kind == "opened":
            info = reply[1]
            self.publisher.endpoint = info.get("endpoint")
            self.publisher.enabled = bool(info.get("publishing"))
            self._failed = self._failed or info.get("failed")
        elif kind == "failed":
            self._failed = self._failed or reply[1]
        elif kind == "flushed":
            self._acked = max(self._acked, reply[1])
            self._update(reply[2])
        elif kind == "closed":
            self._closed_stats = reply[1]
            self._update(reply[1])

    def _update(self, stats: Mapping[str, Any]) -> None:
        for k, v in stats.get("recorder", {}).items():
            if k == "failed":
                self._failed = self._failed or v
            else:
                setattr(self.recorder, k, v)
        for k, v in stats.get("publisher", {}).items():
            setattr(self.publisher, k, v)
        for k, v in stats.get("foxglove", {}).items():
            setattr(self.foxglove, k, v)
        self._child_errors = int(stats.get("hub_errors", 0))

    @property
    def dropped(self) -> int:
        """Items of telemetry that will not be in the recording: dropped from the full queue of a
        live run, not handed to the child (it was gone), not picklable, or refused by the child's
        recorder (it failed)."""
        return self.drops + self._lost_in_transit + self._unpicklable + int(getattr(self.recorder, "lost", 0) or 0)

    @property
    def errors(self) -> int:
        """Items not handed to the child (it was gone, or they could not be pickled) plus the child
        hub's errors."""
        return self._lost_in_transit + self._unpicklable + self._child_errors

    @property
    def failed(self) -> str | None:
        """Why recording stopped (the child's recorder failed, or the child is gone), else None."""
        now = time.monotonic()
        if now >= self._next_reply_check:
            self._next_reply_check = now + REPLY_CHECK_S
            self._read_replies()
        return self._failed

    # -- flushing and closing -----------------------------------------------------------------

    def flush(self, timeout: float = 5.0) -> bool:
        """Wait until the child has handled everything queued so far (and reported its counts)."""
        if self._proc is None:
            return True
        deadline = time.monotonic() + timeout
        if not self._drain(timeout) or self._dead is not None:
            return False
        with self._cv:
            self._flushes += 1
            n = self._flushes
        if not self._send(("flush", n)):
            return False
        while self._acked < n:
            remaining = deadline - time.monotonic()
            if remaining <= 0 or not self._read_replies(min(remaining, 0.5)):
                return False
        return True

    def close(self) -> None:
        """Send what is queued, let the child finish the MCAP file and close Zenoh, and collect its
        final counts. A child still at work after ``CLOSE_WAIT_S`` (a starved drain on a saturated
        machine) is left to finish the file on its own, never killed; a silent one is reported."""
        with self._cv:
            if self._closing:
                return
            self._closing = True
            self._cv.notify_all()
        if self._proc is None:
            return
        deadline = time.monotonic() + CLOSE_WAIT_S
        self._thread.join(CLOSE_WAIT_S)
        counts = {
            "dropped": self.drops + self._lost_in_transit + self._unpicklable,
            "queue_full": self.drops,
            "lost_in_transit": self._lost_in_transit,
            "unpicklable": self._unpicklable,
        }
        if not self._thread.is_alive() and self._send(("close", counts)):
            while self._closed_stats is None and time.monotonic() < deadline:
                if not self._read_replies(0.5):
                    break  # the child's end closed
        if self._closed_stats is not None:
            self._proc.wait()
        elif self._proc.poll() is None:
            left = len(self._queue)
            print(
                f"companion: waited {CLOSE_WAIT_S:g} s for the telemetry process (pid {self._proc.pid}) to write"
                f" the rest of the log; it finishes in the background"
                + (
                    f" without the {left} items not yet handed over (the file's end record says it is incomplete)"
                    if left
                    else " (everything was handed over)"
                ),
                file=sys.stderr,
            )
            return  # our pipe ends close with this process, and the child then finishes the file
        else:
            self._died("no final report")
        self._data.close()
        self._replies.close()


# ---------------------------------------------------------------------------------------------
# the child


def _child_priority(lockstep: bool) -> None:
    """Set this process's priority (its threads, and those it starts later): nice
    ``LOCKSTEP_NICE`` or ``LIVE_NICE``, or what the environment's ``COMPANION_TELEMETRY_PRIORITY``
    says (an int nice value, or "idle" for ``SCHED_IDLE``).

    Why not lower. ``SCHED_IDLE`` (the earlier choice) runs only on CPU nobody else wants: on an
    idle machine that made the lockstep demo as fast as with telemetry off (22.8-23.7x against
    21.4-21.7x at nice 19), but beside busy processes the child got no CPU at all; a lockstep run
    waited for it and a live run's log lost its end. A nice value is little better on a busy
    machine: CFS shares a core by weight, and nice 10 weighs 110 against 1024 for each normal
    process, so beside two busy processes (and the other work of this shared machine) the child of
    a one-minute lockstep demo was still writing 44-63 s after the run's end, against 1.6-1.7 s at
    nice 0. In lockstep the loop waits for the child anyway (its work is part of the run). In a
    live run it needs about 1% of a core, in a burst right after each control step, and lowering it
    gave the loop nothing back: ``companion run`` against ``companion sim`` beside two busy
    processes (5000 particles, 45 s, 2 runs each) measured reading -> setpoint p50 46-51 / p99
    618-785 ms with the child at nice 10 against 52-63 / 293-366 ms at nice 0, nothing dropped in
    either, and 4.3-4.6 s against 0.4-1.0 s to close. The value is an increment on the service's
    own: a service started at a raised priority (``nice -n -10``) keeps its child at its level
    unless ``COMPANION_TELEMETRY_PRIORITY`` says otherwise. Figures: the README's reliability
    table ("under load")."""
    want = os.environ.get(PRIORITY_ENV, "").strip().lower() or str(LOCKSTEP_NICE if lockstep else LIVE_NICE)
    if want == "idle":
        try:
            os.sched_setscheduler(0, os.SCHED_IDLE, os.sched_param(0))
            return
        except (AttributeError, OSError):
            want = "19"
    try:
        os.nice(max(0, min(19, int(want))))
    except (ValueError, OSError):
        pass


def _normal_priority() -> None:
    """Back to the normal policy for the final drain, where allowed (root). Without CAP_SYS_NICE
    Linux keeps a process in SCHED_IDLE, which only slows the drain on a busy machine."""
    try:
        tids = [int(t) for t in os.listdir("/proc/self/task")]
    except OSError:
        tids = [0]
    for tid in tids:
        try:
            os.sched_setscheduler(tid, os.SCHED_OTHER, os.sched_param(0))
        except (AttributeError, OSError):
            pass


def _child_main(data: Connection, replies: Connection) -> None:
    for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):  # the parent decides when to stop
        signal.signal(sig, signal.SIG_IGN)
    cfg = pickle.loads(data.recv_bytes())
    _child_priority(bool(cfg.get("lockstep")))
    from companion.telemetry.hub import TelemetryHub
    from companion.telemetry.publisher import NullPublisher
    from companion.telemetry.sinks import open_publisher, open_recorder

    vehicle = cfg["vehicle"]
    recorder = open_recorder(cfg["path"], vehicle, cfg["metadata"])
    publisher: Any = NullPublisher(vehicle)
    if cfg["zenoh"]:
        try:
            publisher = open_publisher(
                vehicle,
                cfg["metadata"],
                cfg["zenoh_config"],
                **{"queue_size": CHILD_PUBLISH_QUEUE, **cfg["publisher_kwargs"]},
            )
        except Exception as exc:  # e.g. Zenoh unavailable: record anyway
            print(f"companion: Zenoh unavailable ({type(exc).__name__}: {exc}); recording only", file=sys.stderr)
            publisher = NullPublisher(vehicle)
    replies.send(
        (
            "opened",
            {
                "failed": recorder.failed,
                "endpoint": publisher.endpoint,
                "publishing": bool(getattr(publisher, "enabled", False)),
            },
        )
    )
    from companion.telemetry.foxglove import open_forwarder

    foxglove = open_forwarder(vehicle, cfg.get("foxglove"))
    hub = TelemetryHub(
        vehicle,
        publisher,
        recorder,
        when_full="wait",
        scene_every=cfg["scene_every"],
        sinks=[foxglove] if foxglove is not None else [],
    )
    reported = recorder.failed
    # how the run ended, for the file's "end" record: the parent's counts arrive with "close"
    parent: dict = {}
    closed_by = "telemetry process: the service went away without closing (what it had not handed over is missing)"

    def stats() -> dict:
        return {
            "recorder": {
                "failed": recorder.failed,
                "counts": dict(recorder.counts),
                "lost": recorder.lost,
                "written": recorder.written,
                "bytes_written": getattr(recorder, "bytes_written", 0),
            },
            "publisher": {"published": publisher.published, "drops": publisher.drops, "errors": publisher.errors},
            "hub_errors": hub.errors,
            "foxglove": foxglove.stats() if foxglove is not None else {},
        }

    try:
        while True:
            try:
                raw = data.recv_bytes()
            except (EOFError, OSError):  # the parent is gone: finish the file
                break
            try:
                msg = pickle.loads(raw)
            except Exception:  # never stop recording over one bad batch
                hub.errors += 1
                continue
            if isinstance(msg, list):
                for item in msg:  # the hub's own items, as LoopQueue made them
                    hub._put(item)
                if recorder.failed != reported:
                    reported = recorder.failed
                    replies.send(("failed", reported))
            elif msg[0] == "flush":
                hub.flush(60.0)
                replies.send(("flushed", msg[1], stats()))
            elif msg[0] == "close":
                parent = dict(msg[1]) if len(msg) > 1 else {}
                closed_by = "service"
                break
    finally:
        _normal_priority()
        hub.flush(CLOSE_WAIT_S)  # everything handed over gets written: the parent decides how long to wait
        hub.close()
        left = len(hub._queue)  # not written (a hub that could not finish): counted, never silent
        recorder.close(
            end={
                "dropped": int(parent.get("dropped", 0)) + hub.errors + left,
                "closed_by": closed_by,
                **{k: int(v) for k, v in parent.items() if k != "dropped"},
                "errors": hub.errors,
                "not_written_at_close": left,
            }
        )
        publisher.close()
        if foxglove is not None:
            foxglove.close()
        try:
            replies.send(("closed", stats()))
        except OSError:
            pass


if __name__ == "__main__":
    _child_main(Connection(int(sys.argv[1]), writable=False), Connection(int(sys.argv[2]), readable=False))
