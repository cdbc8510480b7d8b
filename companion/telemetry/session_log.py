"""One run's telemetry and recording: Zenoh publisher + MCAP recorder behind one hub, by default
in a child process (:mod:`companion.telemetry.process`).

``simulate``, ``run`` and ``demo`` open a :class:`SessionLog` the same way, so every log holds the
same topics and ``replay --verify`` can re-run any of them. The MCAP metadata record ``run``
carries what replay needs: the parameters (``config``), the seed, the controller, the obstacle
file (when known) and the kind of run.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from companion.core.config import Params
from companion.telemetry.hub import TelemetryHub
from companion.telemetry.messages import config_message
from companion.telemetry.publisher import NullPublisher
from companion.telemetry.recorder import log_path
from companion.telemetry.sinks import open_publisher, open_recorder

LOG_FORMAT_VERSION = 1
# the visual topics (scene, particles) go out on every SCENE_EVERY-th step: at 10 Hz that is 5 Hz,
# plenty for a viewer, and it halves the telemetry's work
SCENE_EVERY = 2


def t_ns_of(t_s: float) -> int:
    """Integer nanoseconds of a time in seconds (the recorded clock)."""
    return int(round(float(t_s) * 1e9))


@dataclass
class SessionLog:
    vehicle: str
    hub: Any  # TelemetryHub or companion.telemetry.process.TelemetryProcess
    recorder: Any
    publisher: Any
    path: Path | None
    obstacle_polyline: Any = None
    obstacle_every: int = 100  # steps between repeats of the obstacle scene (late subscribers)
    _steps: int = field(default=0, init=False)

    @classmethod
    def open(
        cls,
        log_dir: str | Path | None,
        *,
        kind: str,
        params: Params,
        spec=None,
        seed: int = 0,
        vehicle: str = "v1",
        controller: str = "pf",
        zenoh: bool = False,
        zenoh_config: str | None = None,
        lockstep: bool = True,
        extra_meta: dict | None = None,
        obstacle_polyline=None,
        separate_process: bool = True,
        foxglove: dict | None = None,
    ) -> SessionLog:
        """Open the recorder (``log_dir`` None: no recording) and the publisher (``zenoh``).

        separate_process : build, publish and record in a child process at idle CPU priority
            (:mod:`companion.telemetry.process`; the default), or on a thread of this one
            (:class:`companion.telemetry.hub.TelemetryHub`, with the recorder and publisher opened here).
        foxglove : also serve the messages on a Foxglove server process
            (``companion.telemetry.foxglove.FoxgloveRelay.sink_config()``), or None.
        """
        meta: dict[str, Any] = {
            "format": LOG_FORMAT_VERSION,
            "kind": kind,
            "vehicle": vehicle,
            "seed": int(seed),
            "controller": controller,
            "config": params.to_dict(),
            "argv": sys.argv,
        }
        if spec is not None:
            meta["obstacle"] = spec.to_dict()
            if obstacle_polyline is None:
                obstacle_polyline = spec.obstacle.polyline(0.1)
        meta.update(extra_meta or {})
        path = None if log_dir is None else log_path(log_dir, vehicle, prefix=kind)
        when_full = "wait" if lockstep else "drop"
        if separate_process:
            from companion.telemetry.process import TelemetryProcess

            try:
                hub: Any = TelemetryProcess(
                    vehicle,
                    path=path,
                    metadata=meta,
                    zenoh=zenoh,
                    zenoh_config=zenoh_config,
                    when_full=when_full,
                    scene_every=SCENE_EVERY,
                    foxglove=foxglove,
                )
            except (OSError, ValueError) as exc:  # no child process here (e.g. no fd passing): a thread
                print(
                    f"companion: telemetry process unavailable ({type(exc).__name__}: {exc}); using a thread",
                    file=sys.stderr,
                )
            else:
                hub.emit("config", 0, config_message(vehicle, 0, meta["config"], int(seed)))
                return cls(vehicle, hub, hub.recorder, hub.publisher, path, obstacle_polyline)
        recorder = open_recorder(path, vehicle, meta)
        publisher = open_publisher(vehicle, meta, zenoh_config) if zenoh else NullPublisher(vehicle)
        from companion.telemetry.foxglove import open_forwarder

        forwarder = open_forwarder(vehicle, foxglove)
        hub = TelemetryHub(
            vehicle,
            publisher,
            recorder,
            when_full=when_full,
            scene_every=SCENE_EVERY,
            sinks=[forwarder] if forwarder is not None else [],
        )
        hub.emit("config", 0, config_message(vehicle, 0, meta["config"], int(seed)))
        return cls(vehicle, hub, recorder, publisher, path, obstacle_polyline)

    # observers ---------------------------------------------------------------------------------

    def on_step(self, meas, pose, result, truth=None, state=None) -> None:
        obstacle = self.obstacle_polyline if self._steps % self.obstacle_every == 0 else None
        self._steps += 1
        self.hub.step(t_ns_of(meas.t), meas, pose, result, truth, state=state, obstacle=obstacle)

    def frame(self, direction: str, t_s: float, data: bytes) -> None:
        self.hub.frame(direction, t_ns_of(t_s), data)

    @property
    def failed(self) -> str | None:
        return getattr(self.hub, "failed", None) or getattr(self.recorder, "failed", None)

    @property
    def dropped(self) -> int:
        """Items of telemetry that will not be in the recording (a live run's full queue, items
        the telemetry process never got, messages the recorder could not write)."""
        d = getattr(self.hub, "dropped", None)
        if d is None:  # the hub on a thread
            d = (
                int(getattr(self.hub, "drops", 0))
                + int(getattr(self.hub, "errors", 0))
                + int(getattr(self.recorder, "lost", 0) or 0)
            )
        return int(d)

    def close(self) -> None:
        self.hub.close()
        if isinstance(self.hub, TelemetryHub):  # the hub on a thread: the end record is written here
            left = len(self.hub._queue)  # not drained within the hub's close: counted, never silent
            self.recorder.close(
                end={
                    "dropped": self.hub.drops + self.hub.errors + left,
                    "closed_by": "service",
                    "queue_full": self.hub.drops,
                    "lost_in_transit": 0,
                    "unpicklable": 0,
                    "errors": self.hub.errors,
                    "not_written_at_close": left,
                }
            )
        else:
            self.recorder.close()
        self.publisher.close()
        for sink in getattr(self.hub, "sinks", ()):  # the thread hub's own sinks (the child closes its)
            sink.close()
