"""Fixed-size timing statistics and the process's resident memory: what a service that runs for a
day may keep per update.

:class:`LogHistogram` counts durations (ms) in log-spaced bins from :data:`LOW_MS` (0.01 ms) to
:data:`HIGH_MS` (10 s), each bin ``REL_WIDTH`` (1 %) wider than the one below: 1389 bins, about
11 kB, whatever the number of samples. It keeps the exact count, sum, minimum, maximum and the
last sample. Its percentiles follow numpy's default (linear interpolation between the two order
statistics around rank ``(n - 1) q / 100``) with each order statistic replaced by the geometric
centre of its bin (kept within [min, max]; the smallest and the largest sample are exact), so
between 0.01 ms and 10 s a percentile is within ``sqrt(1.01) - 1`` = 0.5 % of ``numpy.percentile``
of the same samples. Below 0.01 ms the error is under 0.01 ms; above 10 s the bin reports the maximum.
NaN, infinities and negative values are not counted (``rejected`` says how many came).

The service, the SITL's wire tap and the soak keep their per-update timings in these instead of
lists that grow with the run (companion/DESIGN.md §10).
"""

from __future__ import annotations

import math
import os
from array import array
from typing import Any

import numpy as np

LOW_MS = 0.01
HIGH_MS = 10_000.0
REL_WIDTH = 0.01  # each bin is 1 % wider than the one below


class LogHistogram:
    """Durations in ms in fixed log-spaced bins (see the module's docstring for the resolution)."""

    __slots__ = (
        "_inv_log_step",
        "_log_low",
        "count",
        "counts",
        "high",
        "last",
        "low",
        "max",
        "min",
        "n_bins",
        "rejected",
        "rel_width",
        "total",
    )

    def __init__(self, low: float = LOW_MS, high: float = HIGH_MS, rel_width: float = REL_WIDTH):
        if not (0 < low < high and math.isfinite(high) and 0 < rel_width < 1):
            raise ValueError(
                f"LogHistogram needs 0 < low < high < inf and 0 < rel_width < 1, got {low} {high} {rel_width}"
            )
        self.low, self.high, self.rel_width = float(low), float(high), float(rel_width)
        self._log_low = math.log(self.low)
        self._inv_log_step = 1.0 / math.log1p(self.rel_width)
        self.n_bins = math.ceil(math.log(self.high / self.low) * self._inv_log_step)
        self.clear()

    def clear(self) -> None:
        """Forget every duration (the bins stay)."""
        # counts[0]: below low; counts[1 + k]: [low (1 + w)^k, low (1 + w)^(k + 1)); counts[-1]: >= high
        self.counts = array("q", bytes(8 * (self.n_bins + 2)))
        self.count = 0
        self.total = 0.0
        self.min = math.inf
        self.max = -math.inf
        self.last = math.nan
        self.rejected = 0

    # --- recording (the hot path: a log, a few compares, no allocation beyond Python's floats) -----

    def add(self, x: float) -> None:
        """Count one duration in ms (NaN, infinite or negative: rejected and counted)."""
        if not (0.0 <= x < math.inf):
            self.rejected += 1
            return
        self.counts[self._bin(x)] += 1
        self.count += 1
        self.total += x
        self.last = x
        if x < self.min:
            self.min = x
        if x > self.max:
            self.max = x

    def extend(self, xs: Any) -> None:
        for x in xs:
            self.add(float(x))

    def __len__(self) -> int:
        return self.count

    # --- reading ---------------------------------------------------------------------------------

    @property
    def mean(self) -> float:
        return self.total / self.count if self.count else math.nan

    def _centre(self, i: int) -> float:
        """The value a sample of bin ``i`` stands for (within [min, max])."""
        if i == 0:
            v = self.low
        elif i == self.n_bins + 1:
            v = self.max
        else:
            v = self.low * (1.0 + self.rel_width) ** (i - 0.5)
        return min(max(v, self.min), self.max)

    def percentiles(self, qs: Any) -> list[float]:
        """The q-th percentiles (q in [0, 100]), as ``numpy.percentile`` of the samples would give
        them to the bins' resolution; NaN when nothing was counted."""
        qs = [float(q) for q in qs]
        if any(not 0.0 <= q <= 100.0 for q in qs):
            raise ValueError(f"percentiles must be in [0, 100], got {qs}")
        n = self.count
        if n == 0:
            return [math.nan] * len(qs)
        cum = np.cumsum(np.frombuffer(self.counts, dtype=np.int64))

        def order_statistic(j: int) -> float:  # the j-th smallest sample (0-based), to the bin
            if j <= 0:
                return self.min
            if j >= n - 1:
                return self.max
            return self._centre(int(np.searchsorted(cum, j, side="right")))

        out = []
        for q in qs:
            h = (n - 1) * q / 100.0
            k = math.floor(h)
            a = order_statistic(k)
            out.append(a + (h - k) * (order_statistic(k + 1) - a) if h > k else a)
        return out

    def _bin(self, x: float) -> int:
        if x < self.low:
            return 0
        if x >= self.high:
            return self.n_bins + 1
        return 1 + min(int((math.log(x) - self._log_low) * self._inv_log_step), self.n_bins - 1)

    def count_at_most(self, x: float) -> int:
        """Samples <= ``x``, to the bins' resolution: a bin counts when its centre is <= x (exact
        when x is below the minimum or at or above the maximum)."""
        if x < self.min:
            return 0
        if x >= self.max:
            return self.count
        i = self._bin(x)
        below = int(np.frombuffer(self.counts, dtype=np.int64)[:i].sum())
        return below + (self.counts[i] if self._centre(i) <= x else 0)

    def percentile(self, q: float) -> float:
        return self.percentiles([q])[0]

    def summary(self, prefix: str) -> dict[str, float | int]:
        """``{prefix_p50, prefix_p99, prefix_max}`` (NaN when empty)."""
        p50, p99 = self.percentiles([50, 99])
        return {f"{prefix}_p50": p50, f"{prefix}_p99": p99, f"{prefix}_max": self.max if self.count else math.nan}

    @property
    def nbytes(self) -> int:
        """Memory held by the counts (constant for a histogram's life)."""
        return self.counts.itemsize * len(self.counts)


def rss_mb() -> float:
    """Resident set size of this process in MiB: /proc/self/statm on Linux; elsewhere the peak
    from ``resource`` (the current size is not available there); NaN when neither works."""
    try:
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20
    except (OSError, ValueError, IndexError):
        pass
    try:
        import resource
        import sys

        peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        return peak / 2**20 if sys.platform == "darwin" else peak / 1024.0  # bytes on macOS, KiB elsewhere
    except (ImportError, OSError, ValueError):
        return math.nan
