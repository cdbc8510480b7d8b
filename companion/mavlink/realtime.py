"""The control loop's share of the machine: real-time scheduling, core affinity, and no cyclic
garbage collection during a control step (companion/DESIGN.md §10).

Real-time scheduling (:func:`request_realtime`, ``companion run`` by default, ``--no-realtime``
to skip). As PX4 does on Linux, the thread that runs the service loop asks for ``SCHED_FIFO`` at
a moderate priority (:data:`DEFAULT_PRIORITY`, 10 of 1-99), and so do the worker threads numba's
first parallel kernel started (they compute the same update: a worker preempted by a busy
neighbour would hold the whole parallel region up). Everything else keeps the normal policy:

- the policy is requested with ``SCHED_RESET_ON_FORK``, so threads and processes started later
  (a restarted telemetry child, anything a library starts) begin at the normal policy;
- the telemetry and Foxglove child processes and the parent's feeder threads start before the
  request and stay at the normal policy (``nice 0``): they cannot starve the loop, and the loop
  leaves them the CPU whenever it waits;
- numba's workers are promoted only when each can have a core of its own (threads <= cores in the
  affinity) and their spinning is bounded (``GOMP_SPINCOUNT``, set by
  :func:`companion.mavlink.service.bound_omp_spinning`; not with ``OMP_WAIT_POLICY=ACTIVE``):
  two SCHED_FIFO threads of one priority on one core do not share it until one blocks.

Why this is safe on a shared machine. A SCHED_FIFO thread runs until it blocks, so a runaway one
would take its core for good. The service loop blocks on the vehicle's socket between readings
(``poll`` waits at most until its next timer, 50 ms): at 10 Hz and a 2-5 ms update it holds its
core a few percent of the time, and numba's workers sleep after a few microseconds of spinning.
The priority is moderate: above every normal task (which is the point: a busy neighbour no longer
delays a setpoint), below the kernel's interrupt threads (50) and its own real-time threads (99),
so the network interrupts that bring the readings and the kernel's housekeeping still run first.
And Linux keeps a reserve for normal tasks even against a runaway real-time task
(``/proc/sys/kernel/sched_rt_runtime_us``, by default 0.95 s of real-time work per 1 s per core),
which the line reports: a bug cannot hang the machine, only slow it down.

Permission: root or ``CAP_SYS_NICE``, or a soft ``RLIMIT_RTPRIO`` >= the priority (``ulimit -r``,
``/etc/security/limits.conf`` ``rtprio``, systemd ``LimitRTPRIO=`` or ``CPUSchedulingPolicy=fifo``).
Without it the request falls back to the normal policy and says why, in one line; on systems
without ``sched_setscheduler`` (macOS, Windows) likewise.

Core affinity (:func:`apply_affinity`, ``--cpu-affinity LIST``): the whole process (every thread
it has, and those and the child processes it starts later) runs on the listed cores. numba's
thread count follows the affinity unless ``NUMBA_NUM_THREADS`` is set.

Garbage collection (:class:`HotPathGC`): the cyclic collector is switched off while the service
runs, and the service collects the generation CPython's own thresholds say is due in its idle
time, after a setpoint is written and before it blocks on the socket, so memory stays as bounded
as with the automatic collector. It counts its collections and their time, and any collection
(by anyone in the process) that ran while a control step was in progress.
"""

from __future__ import annotations

import gc
import math
import os
import sys
import threading
import time
from dataclasses import dataclass, field
from typing import Any

from companion.telemetry.stats import LogHistogram
from protocols.errors import FieldError

DEFAULT_PRIORITY = 10
MAX_PRIORITY = 49  # stay below the kernel's interrupt threads (50)
# above this GOMP_SPINCOUNT, numba's workers would spin at real-time priority too long to promote them
MAX_PROMOTED_SPINCOUNT = 1_000_000

_POLICY_NAMES = {
    getattr(os, name): name
    for name in ("SCHED_OTHER", "SCHED_FIFO", "SCHED_RR", "SCHED_BATCH", "SCHED_IDLE")
    if hasattr(os, name)
}


# --- core affinity --------------------------------------------------------------------------------


def parse_cpu_list(text: str) -> list[int]:
    """``"0"``, ``"0,2"``, ``"0-3"``, ``"0-1,3"`` -> sorted core numbers; FieldError if malformed or
    if a core is not one this process may use."""
    cores: set[int] = set()
    for part in str(text).split(","):
        part = part.strip()
        lo, sep, hi = part.partition("-")
        try:
            a = int(lo)
            b = int(hi) if sep else a
        except ValueError:
            raise FieldError("cpu-affinity", f"must be a list of cores like 0 or 0,2 or 0-3, got {text!r}") from None
        if a < 0 or b < a:
            raise FieldError("cpu-affinity", f"must be a list of cores like 0 or 0,2 or 0-3, got {text!r}")
        cores.update(range(a, b + 1))
    allowed = current_affinity()
    if allowed is not None and not cores <= set(allowed):
        raise FieldError(
            "cpu-affinity",
            f"cores {format_cpus(sorted(cores - set(allowed)))} are not available to this process "
            f"(it may use {format_cpus(allowed)})",
        )
    return sorted(cores)


def current_affinity() -> list[int] | None:
    """The cores this thread may run on (None where the system does not say)."""
    if not hasattr(os, "sched_getaffinity"):
        return None
    return sorted(os.sched_getaffinity(0))


def format_cpus(cpus: list[int] | None) -> str:
    if not cpus:
        return "any"
    runs: list[str] = []
    start = prev = cpus[0]
    for c in [*cpus[1:], None]:
        if c is not None and c == prev + 1:
            prev = c
            continue
        runs.append(str(start) if start == prev else f"{start}-{prev}")
        if c is not None:
            start = prev = c
    return ",".join(runs)


def native_threads() -> set[int]:
    """Kernel thread ids of this process (Linux /proc; empty elsewhere)."""
    try:
        return {int(t) for t in os.listdir("/proc/self/task")}
    except (OSError, ValueError):
        return set()


def apply_affinity(cpus: list[int]) -> list[int]:
    """Pin the whole process to ``cpus``: every thread it has now (the calling one first), and so
    every thread and child process started later (they inherit it). Returns the affinity got.
    OSError if the system refuses (or has no ``sched_setaffinity``)."""
    if not hasattr(os, "sched_setaffinity"):
        raise OSError(f"core affinity is not available on {sys.platform}")
    os.sched_setaffinity(0, cpus)
    for tid in native_threads():
        try:
            os.sched_setaffinity(tid, cpus)
        except OSError:
            pass  # a thread that just ended
    return current_affinity() or list(cpus)


def numba_threads_follow_affinity() -> tuple[int, str]:
    """numba's thread count: ``NUMBA_NUM_THREADS`` when set, otherwise the number of cores this
    process may use (set before numba starts its pool; if numba is already imported, the calling
    thread's count via ``numba.set_num_threads``). Returns (threads, where the count came from)."""
    env = os.environ.get("NUMBA_NUM_THREADS")
    if env:
        try:
            return int(env), "NUMBA_NUM_THREADS"
        except ValueError:
            return 0, "NUMBA_NUM_THREADS"  # numba itself will refuse it
    cores = len(current_affinity() or []) or (os.cpu_count() or 1)
    if "numba" not in sys.modules:
        os.environ["NUMBA_NUM_THREADS"] = str(cores)
        return cores, "affinity"
    import numba

    n = max(1, min(cores, int(numba.config.NUMBA_NUM_THREADS)))  # type: ignore[attr-defined]
    numba.set_num_threads(n)
    return n, "affinity"


# --- real-time scheduling -------------------------------------------------------------------------


def rt_throttle() -> str | None:
    """The kernel's cap on real-time work, which leaves the rest to normal tasks: ``"950000/1000000
    us"`` (real-time runtime per period, per core), ``"off"`` (-1: no cap), or None where the system
    does not say."""
    try:
        with open("/proc/sys/kernel/sched_rt_runtime_us") as f:
            runtime = int(f.read())
        with open("/proc/sys/kernel/sched_rt_period_us") as f:
            period = int(f.read())
    except (OSError, ValueError):
        return None
    return "off" if runtime < 0 else f"{runtime}/{period} us"


def policy_name(policy: int) -> str:
    flag = getattr(os, "SCHED_RESET_ON_FORK", 0)
    return _POLICY_NAMES.get(policy & ~flag, str(policy))


def _spin_is_bounded() -> bool:
    """numba's OpenMP workers (libgomp) spin a bounded while before they sleep: not with
    ``OMP_WAIT_POLICY=ACTIVE`` or an infinite or very large ``GOMP_SPINCOUNT``."""
    if os.environ.get("OMP_WAIT_POLICY", "").strip().upper() == "ACTIVE":
        return False
    spin = os.environ.get("GOMP_SPINCOUNT", "").strip().upper()
    if not spin:
        return True  # libgomp's default: 300000 iterations (OMP_WAIT_POLICY unset) or 0 (PASSIVE)
    if spin.startswith("INFINIT"):
        return False
    mult = {"K": 1e3, "M": 1e6, "G": 1e9, "T": 1e12}.get(spin[-1], 1.0)
    try:
        n = float(spin[:-1] if mult != 1.0 else spin) * mult
    except ValueError:
        return False
    return n <= MAX_PROMOTED_SPINCOUNT


@dataclass
class Realtime:
    """What :func:`request_realtime` got; :meth:`restore` puts the threads back as they were."""

    requested: bool
    policy: str
    priority: int
    workers: int = 0  # numba worker threads at the same policy and priority
    reason: str | None = None  # why not (or why the workers were left at the normal policy)
    affinity: list[int] | None = None
    pinned: bool = False  # --cpu-affinity (or an inherited affinity) narrower than the machine
    numba_threads: int | None = None
    rt_throttle: str | None = None
    _saved: list[tuple[int, int, int]] = field(default_factory=list, repr=False)  # (tid, policy, priority)

    def as_dict(self) -> dict[str, Any]:
        return {
            "requested": self.requested,
            "policy": self.policy,
            "priority": self.priority,
            "numba_workers": self.workers,
            "reason": self.reason,
            "affinity": self.affinity,
            "pinned": self.pinned,
            "numba_threads": self.numba_threads,
            "rt_throttle": self.rt_throttle,
        }

    def line(self) -> str:
        """One line: what the loop got."""
        where = f"cores {format_cpus(self.affinity)}" + (" (pinned)" if self.pinned else "")
        n = self.numba_threads
        threads = f"numba {n} thread{'s' if n != 1 else ''}" if n else "numba threads unknown"
        if self.policy == "SCHED_FIFO":
            who = "control thread" + (
                f" and {self.workers} numba worker{'s' * (self.workers != 1)}" if self.workers else ""
            )
            head = f"real-time {self.policy} priority {self.priority} ({who}; other threads and children normal"
            head += f"; real-time runtime capped at {self.rt_throttle})" if self.rt_throttle else ")"
            tail = f"; {self.reason}" if self.reason else ""
            return f"{head}, {where}, {threads}{tail}"
        why = self.reason or "not requested"
        return f"real-time scheduling off ({why}): {self.policy}, {where}, {threads}"

    def restore(self) -> None:
        """Back to the policies saved before the request (for callers that go on in-process)."""
        for tid, policy, prio in reversed(self._saved):
            try:
                os.sched_setscheduler(tid, policy, os.sched_param(prio))
            except OSError:
                pass
        self._saved.clear()


def _current(tid: int = 0) -> tuple[int, int]:
    return os.sched_getscheduler(tid), os.sched_getparam(tid).sched_priority


def check_priority(priority: int) -> None:
    """FieldError unless 1 <= priority <= MAX_PRIORITY."""
    if not (isinstance(priority, int) and 1 <= priority <= MAX_PRIORITY):
        raise FieldError(
            "rt-priority", f"must be in 1..{MAX_PRIORITY} (below the kernel's interrupt threads), got {priority}"
        )


def request_realtime(
    enabled: bool = True,
    priority: int = DEFAULT_PRIORITY,
    *,
    workers: set[int] | frozenset[int] = frozenset(),
    numba_threads: int | None = None,
) -> Realtime:
    """Ask for SCHED_FIFO at ``priority`` for the calling thread (the service loop's) and for the
    numba worker threads ``workers`` (kernel thread ids); fall back to the normal policy when not
    permitted or not available. Never raises for a refusal: the result says what it got and why
    (FieldError only for a priority out of 1..MAX_PRIORITY)."""
    if enabled:
        check_priority(priority)
    affinity = current_affinity()
    ncpu = os.cpu_count() or 0
    now_policy = policy_name(os.sched_getscheduler(0)) if hasattr(os, "sched_getscheduler") else "default"

    def result(policy: str, prio: int, reason: str | None) -> Realtime:
        return Realtime(
            requested=enabled,
            policy=policy,
            priority=prio,
            reason=reason,
            affinity=affinity,
            pinned=affinity is not None and 0 < len(affinity) < ncpu,
            numba_threads=numba_threads,
            rt_throttle=rt_throttle(),
        )

    if not enabled:
        return result(now_policy, 0, "--no-realtime")
    if not (hasattr(os, "sched_setscheduler") and hasattr(os, "SCHED_FIFO")):
        return result(now_policy, 0, f"not available on {sys.platform}")
    prio = int(priority)
    flags = os.SCHED_FIFO | getattr(os, "SCHED_RESET_ON_FORK", 0)
    before = _current(0)
    try:
        os.sched_setscheduler(0, flags, os.sched_param(prio))
    except PermissionError as exc:
        return result(
            now_policy,
            0,
            f"not permitted ({exc.strerror or exc}): needs root, CAP_SYS_NICE or RLIMIT_RTPRIO >= {prio} "
            f"(now {_rtprio_limit()}; ulimit -r, systemd LimitRTPRIO=)",
        )
    except (OSError, ValueError) as exc:
        return result(now_policy, 0, f"refused ({type(exc).__name__}: {exc})")
    got = result(policy_name(os.sched_getscheduler(0)), os.sched_getparam(0).sched_priority, None)
    got._saved.append((threading.get_native_id(), *before))  # (0 above: the calling thread)
    live = sorted(set(workers) & native_threads())
    cores = len(affinity) if affinity else ncpu
    if not live:
        return got
    if not _spin_is_bounded():
        got.reason = "numba's workers left at the normal policy (OMP_WAIT_POLICY / GOMP_SPINCOUNT let them spin)"
    elif numba_threads is not None and numba_threads > cores:
        got.reason = f"numba's workers left at the normal policy ({numba_threads} threads on {cores} cores)"
    else:
        for tid in live:
            try:
                was = _current(tid)
                os.sched_setscheduler(tid, flags, os.sched_param(prio))
            except OSError:
                continue  # a thread that just ended
            got._saved.append((tid, *was))
            got.workers += 1
    return got


def _rtprio_limit() -> str:
    try:
        import resource

        soft, _ = resource.getrlimit(resource.RLIMIT_RTPRIO)
        return "unlimited" if soft == resource.RLIM_INFINITY else str(soft)
    except (ImportError, AttributeError, OSError, ValueError):
        return "unknown"


# --- garbage collection ---------------------------------------------------------------------------

_gc_lock = threading.Lock()
_gc_holders = 0
_gc_was_enabled = True


class HotPathGC:
    """No cyclic garbage collection during a control step (see the module's docstring).

    :meth:`start` switches the automatic collector off (process-wide, counted: the last of several
    services in one process to stop switches it back on), :meth:`stop` restores it.
    :meth:`stepping` marks a control step; :meth:`idle` runs the collection that is due, if any.
    ``enabled=False``: leaves the collector alone (only counts collections during steps)."""

    def __init__(self, enabled: bool = True):
        self.enabled = bool(enabled)
        self.collections = [0, 0, 0]  # our idle collections by generation
        self.ms = LogHistogram()  # their wall time
        self.in_step = 0  # collections (by anyone in this process) that ran during a control step
        self._in_step = False
        self._started = False
        self._t_start = math.nan

    def start(self) -> None:
        global _gc_holders, _gc_was_enabled
        if self._started:
            return
        self._started = True
        gc.callbacks.append(self._on_gc)
        if self.enabled:
            with _gc_lock:
                if _gc_holders == 0:
                    _gc_was_enabled = gc.isenabled()
                    gc.disable()
                _gc_holders += 1

    def stop(self) -> None:
        global _gc_holders
        if not self._started:
            return
        self._started = False
        try:
            gc.callbacks.remove(self._on_gc)
        except ValueError:
            pass
        if self.enabled:
            with _gc_lock:
                _gc_holders -= 1
                if _gc_holders == 0 and _gc_was_enabled:
                    gc.enable()

    def _on_gc(self, phase: str, info: dict) -> None:
        if phase == "start" and self._in_step:
            self.in_step += 1

    def step_begin(self) -> None:
        """A control step starts (a reading is being answered)."""
        self._in_step = True

    def step_end(self) -> None:
        """Its setpoint is out (idempotent)."""
        self._in_step = False

    def due(self) -> int | None:
        """The generation CPython's automatic collector would collect now, or None (nothing due,
        or the collector switched off by thresholds of 0)."""
        thresholds = gc.get_threshold()
        counts = gc.get_count()
        if not thresholds or thresholds[0] <= 0:
            return None
        for g in range(min(len(counts), len(thresholds)) - 1, -1, -1):
            if counts[g] > thresholds[g]:
                return g
        return None

    def idle(self) -> None:
        """Run the collection that is due (the loop calls this in its idle time)."""
        if not (self.enabled and self._started):
            return
        g = self.due()
        if g is None:
            return
        t0 = time.perf_counter()
        gc.collect(g)
        self.ms.add((time.perf_counter() - t0) * 1e3)
        self.collections[min(g, 2)] += 1

    def as_dict(self) -> dict[str, Any]:
        return {
            "managed": self.enabled,
            "collections": list(self.collections),
            "ms_total": self.ms.total,
            **self.ms.summary("ms"),
            "during_steps": self.in_step,
        }
