"""The telemetry hub: one worker thread that turns the control loop's queued steps into messages,
encodes each once and hands the same bytes to every sink (the Zenoh publisher, the MCAP recorder,
a Foxglove server).

Measured on this 2-core machine: ``TelemetryHub.step()`` costs about 5 us; the hub's thread then
spends about 0.5 ms of CPU per step building and encoding (steps of the complex scenario at 5000
particles, the scene on every second step: ~0.95 ms for a step with the scene, ~0.1 ms without;
before: ~1.9 and ~1.7 ms), and with the MCAP writer about 0.7 ms in all. In the control loop's
process that competes for the GIL and the cores, so ``run``, ``demo`` and ``simulate`` run the hub
in a child process (:mod:`companion.telemetry.process`); ``scene_every`` thins the visual topics,
and the visual topics of the steps in between are not built.
"""

from __future__ import annotations

import sys
import threading
from collections.abc import Sequence
from typing import Any

from companion.telemetry.loop_queue import LoopQueue
from companion.telemetry.messages import mavlink_frame_message, messages_from_step
from protocols import topics as T


class TelemetryHub(LoopQueue):
    """Fan-out off the control loop: build, encode once, publish on Zenoh and record in MCAP.

    Building and encoding one step's messages costs up to ~1 ms of Python (the scene is ~1000
    points), too much to add to a 5 ms control update, so the loop only queues the step's objects
    (:meth:`step`, :meth:`emit`, :meth:`frame`: constant time) and one background thread does the
    rest. The same bytes go to ``publisher.publish`` and ``recorder.write``.

    publisher : TelemetryPublisher, NullPublisher or None. recorder : Recorder, NullRecorder or
    None. queue_size : queued items. when_full : see :class:`LoopQueue`.
    scene_every : publish ``scene``/``particles`` on every n-th step only (1 = every step).
    sinks : more receivers of the same bytes, each with the recorder's ``write(topic, t_ns, data)``
    (e.g. :class:`companion.telemetry.foxglove.FoxgloveForwarder`); ``write`` must not block.
    With neither sink enabled (``NullPublisher`` and ``NullRecorder``, i.e. ``--no-zenoh
    --no-log``) ``.live`` is False and every call returns at once: nothing is built.
    """

    def __init__(
        self,
        vehicle: str,
        publisher: Any | None = None,
        recorder: Any | None = None,
        *,
        queue_size: int = 4096,
        when_full: str = "drop",
        scene_every: int = 1,
        sinks: Sequence[Any] = (),
    ) -> None:
        self._init_queue(queue_size, when_full)
        self.vehicle = T.check_vehicle(vehicle)
        self.publisher = publisher
        self.recorder = recorder
        self.sinks = tuple(sinks)
        self.scene_every = max(1, int(scene_every))
        self.processed = 0
        self.errors = 0
        self._steps = 0
        # with neither a transport nor a recording (--no-zenoh --no-log) nothing would receive the
        # messages: the loop's calls return at once instead of building and encoding for nobody
        self.live = any(s is not None and getattr(s, "enabled", True) for s in (publisher, recorder, *self.sinks))
        self._thread = threading.Thread(target=self._run, name=f"telemetry-hub-{vehicle}", daemon=True)
        self._thread.start()

    def flush(self, timeout: float = 5.0) -> bool:
        return self._drain(timeout)

    def close(self) -> None:
        """Drain the queue (up to 10 s), stop the thread. Does not close publisher/recorder."""
        self.flush(10.0)
        with self._cv:
            self._closing = True
            self._cv.notify_all()
        self._thread.join(2.0)

    def _send(self, topic: str, t_ns: int, data: bytes) -> None:
        if self.publisher is not None:
            self.publisher.publish(topic, data)
        if self.recorder is not None:
            self.recorder.write(topic, t_ns, data)
        for sink in self.sinks:
            sink.write(topic, t_ns, data)

    def _handle(self, item: tuple) -> None:
        kind, t_ns = item[0], item[1]
        if kind == "step":
            _, _, measurement, pose, result, truth, state, obstacle = item
            self._steps += 1
            visual = (self._steps - 1) % self.scene_every == 0
            # the visual topics of the steps in between are not even built
            for topic, msg in messages_from_step(
                self.vehicle, t_ns, measurement, pose, result, truth, state=state, obstacle=obstacle, visual=visual
            ):
                self._send(topic, t_ns, T.encode(topic, msg))
        elif kind == "msg":
            _, _, topic, message = item
            data = message if isinstance(message, (bytes, bytearray)) else T.encode(topic, message)
            self._send(topic, t_ns, bytes(data))
        else:
            _, _, direction, data = item
            topic = f"mavlink/{direction}"
            self._send(topic, t_ns, T.encode(topic, mavlink_frame_message(direction, t_ns, data)))

    def _run(self) -> None:
        while True:
            with self._cv:
                self._cv.wait_for(lambda: self._queue or self._closing)
                if not self._queue and self._closing:
                    return
                item = self._queue.popleft()
                self._busy = True
                self._cv.notify_all()  # a waiting producer may go on
            try:
                self._handle(item)
                self.processed += 1
            except Exception as exc:  # never let one bad message stop telemetry
                self.errors += 1
                if self.errors == 1:
                    print(f"telemetry: dropped a {item[0]}: {type(exc).__name__}: {exc}", file=sys.stderr)
            with self._cv:
                self._busy = False
                self._cv.notify_all()
