"""Percentiles of update latencies in fixed memory, however long a session runs."""

from __future__ import annotations

import math
from collections import deque

import numpy as np

LOW_S = 1e-6
RATIO = 1.01
"""Bins are 1 % wide, from 1 us to 1000 s: a quantile read from them is within 1 % of the exact one."""
BINS = math.ceil(math.log(1e3 / LOW_S) / math.log(RATIO))
RECENT = 1024


class LatencySketch:
    """Counts in log-spaced bins (a list of every latency grew by one float per update for ever), plus the
    most recent values for live plots."""

    def __init__(self) -> None:
        self._counts = np.zeros(BINS + 2, dtype=np.int64)  # [0]: below LOW_S, [BINS + 1]: above the top
        self.count = 0
        self.max_s = 0.0
        self.recent: deque[float] = deque(maxlen=RECENT)

    def add(self, seconds: float) -> None:
        i = 0 if seconds < LOW_S else min(int(math.log(seconds / LOW_S) / math.log(RATIO)) + 1, BINS + 1)
        self._counts[i] += 1
        self.count += 1
        self.max_s = max(self.max_s, seconds)
        self.recent.append(seconds)

    def quantile_s(self, q: float) -> float:
        """The ``q``-th percentile (0-100) in seconds; 0 before the first value."""
        if self.count == 0:
            return 0.0
        rank = max(1, math.ceil(q / 100.0 * self.count))
        i = int(np.searchsorted(np.cumsum(self._counts), rank))
        if i == 0:
            return LOW_S
        return min(LOW_S * RATIO ** (i - 0.5), self.max_s)  # the bin's geometric middle
