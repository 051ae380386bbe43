"""When the background refinement runs: the worker is looked at no more often than every
:data:`WORKER_CHECK_INTERVAL_S`, a refinement starts after enough new loops once its interval has passed, and the
interval backs off while refinements find nothing. Pure timing: the backend decides what to refine and applies it."""

from __future__ import annotations

import math

from msn_backend.config import RefinementConfig

WORKER_CHECK_INTERVAL_S = 0.01
"""Commits closer together than this share one look at the refinement worker (a pipe poll per commit would
cost a fast stream more than its updates)."""


class RefinementSchedule:
    def __init__(self, cfg: RefinementConfig):
        self.cfg = cfg
        self.interval_s = cfg.min_interval_s
        """The current wait between refinements (backs off, see :meth:`back_off`)."""
        self.last_start = -math.inf
        self.last_check = -math.inf

    def check_due(self, now: float) -> bool:
        """Whether to look at the worker now (``now`` from ``time.perf_counter``)."""
        return now - self.last_check >= WORKER_CHECK_INTERVAL_S

    def checked(self, now: float) -> None:
        self.last_check = now

    def start_due(self, now: float, new_loops: int) -> bool:
        return new_loops >= self.cfg.min_new_loops and now - self.last_start >= self.interval_s

    def started(self, now: float) -> None:
        self.last_start = now

    def back_off(self, applied: bool) -> None:
        """iSAM2 usually tracks the optimum: wait longer while refinements find nothing, so the worker does not
        take a core from the incremental path for nothing; an applied one resets the wait."""
        c = self.cfg
        grown = min(self.interval_s * c.backoff, c.max_interval_s)
        self.interval_s = c.min_interval_s if applied else max(grown, c.min_interval_s)
