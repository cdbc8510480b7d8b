"""Fault injection for the SITL and the one-process loop: a seeded plan of fault windows, and the
pieces that apply it (sensor readings, the UDP transport, vehicle events).

A :class:`FaultPlan` is data: windows in simulated seconds (``FaultWindow(kind, start_s, end_s,
magnitude)``) plus the link's steady impairments (loss, delay, reordering). It is made from a
command-line spec (:func:`parse_spec`, ``companion sim --faults SPEC``), at random
(:meth:`FaultPlan.random`) or by hand in tests, and applied by

- :class:`SensorFaults` -- ``apply(reading, t_s) -> reading or None``: ``dropout`` (no reading at
  all: no DISTANCE_SENSOR goes out), ``invalid`` (readings flagged invalid: out of range or
  signal_quality 1), ``overnoise`` (valid-looking readings whose noise exceeds the configured
  bound by ``magnitude`` m), ``odometry`` (one-process loop only: the pose jumps ``magnitude`` m);
- :class:`FaultyTransport` -- wraps ``sim.sitl.UdpTransport`` (or the demo's ``WireTap``):
  ``loss`` % of frames dropped each way, frames out delayed by ``delay`` ms (wall clock) and
  ``reorder`` % of them held back behind the next one, HEARTBEAT withheld during
  ``heartbeat_stop`` windows;
- ``SitlVehicle`` itself for vehicle events: ``reboot`` (time_boot_ms starts again from 0,
  disarmed, in HOLD, default stream rates, as an autopilot that rebooted) and ``mode_away``
  (another client switches to HOLD at the window's start and back to GUIDED at its end: the pilot
  takes over, then hands back).

Spec syntax (comma-separated ``key=value``; all optional)::

    loss=5              % of frames dropped, each direction
    delay=30            ms added to every frame the SITL sends
    reorder=10          % of frames sent after the frame that follows them
    dropout=0.02        probability per sensor period that a dropout starts ...
    dropout_s=1.0       ... lasting this long (s)
    invalid=0.01        probability per period that a burst of invalid readings starts ...
    invalid_s=0.5       ... lasting this long (s)
    overnoise=0.05      probability per reading of noise beyond the bound ...
    overnoise_m=0.3     ... by up to this much (m) beyond the bound
    heartbeat_stop_at=20, heartbeat_stop_s=5    heartbeats stop at 20 s for 5 s
    reboot_at=60        the autopilot reboots at 60 s (must be > 5 s: the service detects a reboot
                        by time_boot_ms going back more than 5 s)
    mode_away_at=30, mode_away_s=3              HOLD at 30 s, GUIDED again at 33 s
    seed=0              seed of the fault draws (default: the SITL's --seed)
    duration=3600       horizon (s) over which the random windows are drawn

A bad spec raises ``FieldError("faults", ...)`` (exit 2 at the CLI). Same spec + same seed ->
the same windows and the same draws, so a faulty run in lockstep is reproducible up to the
wall-clock parts (delay, and loss decisions are per frame, so their sequence is seeded but
which frame meets which draw depends on the traffic).
"""

from __future__ import annotations

import bisect
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from protocols.errors import FieldError
from protocols.mavlink_frames import read_header

SENSOR_KINDS = ("dropout", "invalid", "overnoise")
ODOMETRY_KINDS = ("odometry",)
EVENT_KINDS = ("heartbeat_stop", "reboot", "mode_away")
KINDS = SENSOR_KINDS + ODOMETRY_KINDS + EVENT_KINDS

MSG_HEARTBEAT = 0


@dataclass(frozen=True)
class FaultWindow:
    kind: str  # one of KINDS
    start_s: float  # simulated s
    end_s: float  # simulated s (== start_s for an instant: reboot)
    magnitude: float = 0.0  # overnoise: m beyond the bound; odometry: m of pose jump

    def active(self, t_s: float) -> bool:
        return self.start_s <= t_s < self.end_s or (self.start_s == self.end_s == t_s)


@dataclass(frozen=True)
class FaultPlan:
    """What goes wrong and when. Times in simulated seconds."""

    windows: tuple[FaultWindow, ...] = ()
    loss_pct: float = 0.0  # % of frames dropped, each direction
    delay_ms: float = 0.0  # wall ms added to frames the SITL sends
    reorder_pct: float = 0.0  # % of frames sent after the next one
    seed: int = 0

    def __post_init__(self) -> None:
        for name, hi in (("loss_pct", 100.0), ("reorder_pct", 100.0), ("delay_ms", 10_000.0)):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and 0.0 <= v <= hi):
                raise FieldError(f"faults.{name.split('_')[0]}", f"must be in [0, {hi:g}], got {v!r}")
        for w in self.windows:
            if w.kind not in KINDS:
                raise FieldError("faults", f"unknown fault kind {w.kind!r} (known: {', '.join(KINDS)})")
        object.__setattr__(self, "windows", tuple(sorted(self.windows, key=lambda w: (w.start_s, w.kind))))
        starts: dict[str, list[float]] = {}
        for w in self.windows:
            starts.setdefault(w.kind, []).append(w.start_s)
        object.__setattr__(self, "_starts", starts)
        object.__setattr__(self, "_by_kind", {k: [w for w in self.windows if w.kind == k] for k in starts})

    # --- queries ----------------------------------------------------------------------------

    def active(self, kind: str, t_s: float) -> FaultWindow | None:
        """The window of ``kind`` in force at ``t_s``, or None."""
        ws = self._by_kind.get(kind)  # type: ignore[attr-defined]
        if not ws:
            return None
        i = bisect.bisect_right(self._starts[kind], t_s) - 1  # type: ignore[attr-defined]
        # windows of one kind may overlap (random draws): look back a few
        for j in range(i, max(i - 8, -1), -1):
            if ws[j].active(t_s):
                return ws[j]
        return None

    def of_kind(self, *kinds: str) -> list[FaultWindow]:
        return [w for w in self.windows if w.kind in kinds]

    @property
    def link_faults(self) -> bool:
        return self.loss_pct > 0 or self.delay_ms > 0 or self.reorder_pct > 0 or bool(self.of_kind("heartbeat_stop"))

    @property
    def empty(self) -> bool:
        return not self.windows and not self.link_faults

    def describe(self) -> str:
        counts: dict[str, int] = {}
        for w in self.windows:
            counts[w.kind] = counts.get(w.kind, 0) + 1
        parts = [f"{k} x{n}" for k, n in counts.items()]
        if self.loss_pct:
            parts.append(f"loss {self.loss_pct:g} %")
        if self.delay_ms:
            parts.append(f"delay {self.delay_ms:g} ms")
        if self.reorder_pct:
            parts.append(f"reorder {self.reorder_pct:g} %")
        return ", ".join(parts) or "none"

    # --- construction -----------------------------------------------------------------------

    @classmethod
    def random(
        cls,
        seed: int,
        duration_s: float,
        *,
        kinds: tuple[str, ...] = SENSOR_KINDS,
        per_minute: float = 2.0,
        period_s: float = 0.1,
        first_s: float = 5.0,
        dropout_s: tuple[float, float] = (0.3, 2.0),
        invalid_s: tuple[float, float] = (0.2, 1.0),
        overnoise_m: tuple[float, float] = (0.1, 0.4),
        odometry_m: tuple[float, float] = (0.1, 0.5),
        loss_pct: float = 0.0,
        delay_ms: float = 0.0,
        reorder_pct: float = 0.0,
    ) -> FaultPlan:
        """Random windows: about ``per_minute`` faults a simulated minute (Poisson), each of a kind
        drawn uniformly from ``kinds``, none before ``first_s`` (let the filter converge first).
        Durations and magnitudes are uniform in the given ranges; overnoise lasts one reading."""
        rng = np.random.default_rng([int(seed), 0xFA17])
        out: list[FaultWindow] = []
        t = float(first_s)
        rate = per_minute / 60.0
        while rate > 0:
            t += float(rng.exponential(1.0 / rate))
            if t >= duration_s:
                break
            kind = str(kinds[int(rng.integers(len(kinds)))])
            t0 = round(t / period_s) * period_s
            if kind == "dropout":
                out.append(FaultWindow(kind, t0, t0 + float(rng.uniform(*dropout_s))))
            elif kind == "invalid":
                out.append(FaultWindow(kind, t0, t0 + float(rng.uniform(*invalid_s))))
            elif kind == "overnoise":
                n = int(rng.integers(1, 4))  # a few consecutive bad readings
                out.append(FaultWindow(kind, t0, t0 + n * period_s, float(rng.uniform(*overnoise_m))))
            elif kind == "odometry":
                out.append(FaultWindow(kind, t0, t0 + period_s, float(rng.uniform(*odometry_m))))
            elif kind == "heartbeat_stop":
                out.append(FaultWindow(kind, t0, t0 + float(rng.uniform(4.0, 6.0))))
            elif kind == "mode_away":
                out.append(FaultWindow(kind, t0, t0 + float(rng.uniform(1.0, 3.0))))
            elif kind == "reboot":
                if t0 > 6.0:
                    out.append(FaultWindow(kind, t0, t0))
            t = max(t, out[-1].end_s if out else t)
        return cls(tuple(out), loss_pct=loss_pct, delay_ms=delay_ms, reorder_pct=reorder_pct, seed=int(seed))


_SPEC_KEYS = {
    "loss": "%",
    "delay": "ms",
    "reorder": "%",
    "dropout": "p",
    "dropout_s": "s",
    "invalid": "p",
    "invalid_s": "s",
    "overnoise": "p",
    "overnoise_m": "m",
    "heartbeat_stop_at": "s",
    "heartbeat_stop_s": "s",
    "reboot_at": "s",
    "mode_away_at": "s",
    "mode_away_s": "s",
    "seed": "n",
    "duration": "s",
    "period": "s",
}


def parse_spec(spec: str, *, seed: int = 0, period_s: float = 0.1) -> FaultPlan:
    """Plan from ``"loss=5,dropout=0.02,reboot_at=60"`` (keys in the module docstring)."""
    vals: dict[str, float] = {}
    for part in (p.strip() for p in str(spec).split(",")):
        if not part:
            continue
        key, eq, raw = part.partition("=")
        key = key.strip().replace("-", "_")
        if key not in _SPEC_KEYS:
            raise FieldError("faults", f"unknown fault {key!r} (known: {', '.join(_SPEC_KEYS)})")
        if not eq:
            raise FieldError(f"faults.{key}", "needs a value (key=value)")
        try:
            v = float(raw)
        except ValueError:
            raise FieldError(f"faults.{key}", f"must be a number, got {raw.strip()!r}") from None
        if not math.isfinite(v) or v < 0:
            raise FieldError(f"faults.{key}", f"must be a finite number >= 0, got {raw.strip()}")
        if _SPEC_KEYS[key] == "p" and v > 1:
            raise FieldError(f"faults.{key}", f"is a probability per reading, must be <= 1, got {v:g}")
        if _SPEC_KEYS[key] == "%" and v > 100:
            raise FieldError(f"faults.{key}", f"is a percentage, must be <= 100, got {v:g}")
        vals[key] = v
    if "reboot_at" in vals and vals["reboot_at"] <= 5.0:
        raise FieldError("faults.reboot_at", "must be > 5 s (a reboot is detected by time_boot_ms going back > 5 s)")
    period = vals.get("period", period_s)
    duration = vals.get("duration", 3600.0)
    seed = int(vals.get("seed", seed))
    rng = np.random.default_rng([seed, 0x5EC])
    windows: list[FaultWindow] = []
    n = int(duration / period)
    for kind, length_key, default_len in (
        ("dropout", "dropout_s", 1.0),
        ("invalid", "invalid_s", 0.5),
        ("overnoise", None, period),
    ):
        p = vals.get(kind, 0.0)
        if p <= 0:
            continue
        length = vals.get(length_key, default_len) if length_key else period
        starts = np.nonzero(rng.random(n) < p)[0] * period
        mag = vals.get("overnoise_m", 0.3)
        end = -math.inf
        for t0 in starts:
            if t0 < end or t0 < 1.0:  # no overlapping windows; the first second stays clean
                continue
            end = float(t0 + max(length, period))
            windows.append(FaultWindow(kind, float(t0), end, mag if kind == "overnoise" else 0.0))
    if "heartbeat_stop_at" in vals:
        t0 = vals["heartbeat_stop_at"]
        windows.append(FaultWindow("heartbeat_stop", t0, t0 + vals.get("heartbeat_stop_s", 5.0)))
    if "reboot_at" in vals:
        windows.append(FaultWindow("reboot", vals["reboot_at"], vals["reboot_at"]))
    if "mode_away_at" in vals:
        t0 = vals["mode_away_at"]
        windows.append(FaultWindow("mode_away", t0, t0 + vals.get("mode_away_s", 3.0)))
    return FaultPlan(
        tuple(windows),
        loss_pct=vals.get("loss", 0.0),
        delay_ms=vals.get("delay", 0.0),
        reorder_pct=vals.get("reorder", 0.0),
        seed=seed,
    )


# --- applying it -------------------------------------------------------------------------------


@dataclass
class FaultCounters:
    """What was injected (per kind) and what the link impairments did."""

    readings_dropped: int = 0
    readings_invalid: int = 0
    readings_overnoise: int = 0
    odometry_glitches: int = 0
    frames_lost_out: int = 0
    frames_lost_in: int = 0
    frames_delayed: int = 0
    frames_reordered: int = 0
    heartbeats_withheld: int = 0
    reboots: int = 0
    mode_switches: int = 0
    windows_started: dict = field(default_factory=dict)  # kind -> windows that took effect

    def started(self, w: FaultWindow, seen: set) -> None:
        """Count ``w`` once (``seen``: the windows counted so far by this caller; the windows that
        ended before ``w`` started are forgotten now and then, as simulated time only goes on)."""
        if w not in seen:
            seen.add(w)
            self.windows_started[w.kind] = self.windows_started.get(w.kind, 0) + 1
            if len(seen) > 256:
                seen.difference_update([x for x in seen if x.end_s < w.start_s])

    def as_dict(self) -> dict[str, Any]:
        d = {k: v for k, v in self.__dict__.items() if k != "windows_started"}
        d["windows_started"] = dict(self.windows_started)
        d["faults_injected"] = sum(self.windows_started.values()) + (
            1 if (self.frames_lost_out or self.frames_lost_in or self.frames_delayed or self.frames_reordered) else 0
        )
        return d


class SensorFaults:
    """Applies the sensor windows of a plan to readings (``sim.sensor.SensorReading``).

    rng : the generator of the fault values (seeded from the plan; separate from the sensor's own
    noise, so the clean readings of a faulty run equal those of a clean run)."""

    def __init__(
        self,
        plan: FaultPlan,
        noise_bound: float,
        min_distance: float,
        max_distance: float,
        counters: FaultCounters | None = None,
    ):
        self.plan = plan
        self.noise_bound = float(noise_bound)
        self.min_distance = float(min_distance)
        self.max_distance = float(max_distance)
        self.counters = counters or FaultCounters()
        self.rng = np.random.default_rng([plan.seed, 0x5E45])
        self._seen: set = set()

    def apply(self, reading: Any, t_s: float) -> Any:
        """The reading as the faulty sensor gives it at ``t_s``; None: no reading (dropout)."""
        from sim.sensor import SensorReading

        p, c = self.plan, self.counters
        w = p.active("dropout", t_s)
        if w is not None:
            c.started(w, self._seen)
            c.readings_dropped += 1
            return None
        w = p.active("invalid", t_s)
        if w is not None:
            c.started(w, self._seen)
            c.readings_invalid += 1
            # alternate the two ways a reading is invalid (companion/DESIGN.md §6): out of range, or
            # flagged by the sensor (signal_quality 1) with a plausible-looking distance
            if self.rng.random() < 0.5:
                d = float(self.rng.choice([0.0, self.max_distance + 1.0]))
            else:
                d = float(reading.d_meas)
            return SensorReading(d_meas=d, side=reading.side, valid=False, true_distance=reading.true_distance)
        w = p.active("overnoise", t_s)
        if w is not None and reading.valid:
            c.started(w, self._seen)
            c.readings_overnoise += 1
            excess = self.noise_bound + float(self.rng.uniform(0.0, w.magnitude))
            d = max(self.min_distance, reading.true_distance + float(self.rng.choice([-1.0, 1.0])) * excess)
            return SensorReading(d_meas=d, side=reading.side, valid=True, true_distance=reading.true_distance)
        return reading


class FaultyTransport:
    """Wraps a SITL transport (``send(packet, peer)``, ``recv_ready(timeout, now)``, ...) with the
    link impairments of a plan. ``sim_time_s`` gives the simulated time (for the heartbeat windows);
    ``clock`` the wall clock (for delays). Everything else is delegated."""

    REORDER_HOLD_S = 0.02  # longest a frame waits for a successor to overtake it

    def __init__(
        self,
        inner: Any,
        plan: FaultPlan,
        sim_time_s: Callable[[], float],
        counters: FaultCounters | None = None,
        clock: Callable[[], float] = time.monotonic,
    ):
        self.inner = inner
        self.plan = plan
        self.sim_time_s = sim_time_s
        self.clock = clock
        self.counters = counters or FaultCounters()
        self.rng = np.random.default_rng([plan.seed, 0x11F0])
        self._delayed: list[tuple[float, int, bytes, Any]] = []  # (release wall time, seq, packet, peer)
        self._held: tuple[float, bytes, Any] | None = None  # a frame waiting to be overtaken
        self._seq = 0
        self._seen: set = set()

    def __getattr__(self, name: str) -> Any:
        return getattr(self.inner, name)

    def _out(self, packet: bytes, peer: Any) -> None:
        if self.plan.delay_ms > 0:
            self.counters.frames_delayed += 1
            self._seq += 1
            bisect.insort(self._delayed, (self.clock() + self.plan.delay_ms / 1000.0, self._seq, packet, peer))
        else:
            self.inner.send(packet, peer)

    def send(self, packet: bytes, peer: Any) -> None:
        c, p = self.counters, self.plan
        h = read_header(packet)
        if h is not None and h.msgid == MSG_HEARTBEAT:
            w = p.active("heartbeat_stop", self.sim_time_s())
            if w is not None:
                c.started(w, self._seen)
                c.heartbeats_withheld += 1
                return
        if p.loss_pct > 0 and self.rng.random() * 100.0 < p.loss_pct:
            c.frames_lost_out += 1
            return
        if p.reorder_pct > 0:
            if self._held is not None:
                _, held, held_peer = self._held
                self._held = None
                self._out(packet, peer)  # the later frame overtakes
                self._out(held, held_peer)
                return
            if self.rng.random() * 100.0 < p.reorder_pct:
                c.frames_reordered += 1
                self._held = (self.clock(), packet, peer)
                return
        self._out(packet, peer)

    def release(self) -> None:
        """Send what is due (delayed frames; a held frame nobody overtook)."""
        now = self.clock()
        if self._held is not None and now - self._held[0] >= self.REORDER_HOLD_S:
            _, held, peer = self._held
            self._held = None
            self._out(held, peer)
        while self._delayed and self._delayed[0][0] <= now:
            _, _, packet, peer = self._delayed.pop(0)
            self.inner.send(packet, peer)

    def _next_due(self) -> float:
        d = math.inf
        if self._delayed:
            d = self._delayed[0][0]
        if self._held is not None:
            d = min(d, self._held[0] + self.REORDER_HOLD_S)
        return d

    def recv_ready(self, timeout: float, now: float) -> list:
        self.release()
        due = self._next_due()
        if math.isfinite(due):
            timeout = min(timeout, max(0.0, due - self.clock()))
        got = self.inner.recv_ready(timeout, now)
        self.release()
        if not got or self.plan.loss_pct <= 0:
            return got
        out = []
        for item in got:
            if self.rng.random() * 100.0 < self.plan.loss_pct:
                self.counters.frames_lost_in += 1
                continue
            out.append(item)
        return out


def with_seed(plan: FaultPlan, seed: int) -> FaultPlan:
    return replace(plan, seed=int(seed))
