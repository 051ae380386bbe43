"""When the background refinement runs: the worker is looked at no more often than every
:data:`WORKER_CHECK_INTERVAL_S`, a refinement starts after enough new loops once its interval has passed (in seconds
or in graph updates, whichever comes first), and the interval backs off while refinements find nothing. Pure timing:
the backend decides what to refine and applies it."""

from __future__ import annotations

import math

from msn_backend.config import RefinementConfig

WORKER_CHECK_INTERVAL_S = 0.01
"""Commits closer together than this share one look at the refinement worker (a pipe poll per commit would
cost a fast stream more than its updates)."""


class RefinementSchedule:
    def __init__(self, cfg: RefinementConfig):
        self.cfg = cfg
        self.stretch = 1.0
        """How far the waits have backed off (see :meth:`back_off`): 1 after an applied refinement."""
        self.last_start = -math.inf
        self.last_start_updates = 0
        self.last_check = -math.inf

    @property
    def interval_s(self) -> float:
        """The current wait between refinements, in seconds."""
        return min(self.cfg.min_interval_s * self.stretch, self.cfg.max_interval_s)

    @property
    def interval_updates(self) -> float:
        """The current wait in graph updates (infinite when counted in seconds only)."""
        return self.cfg.min_interval_updates * self.stretch if self.cfg.min_interval_updates > 0 else math.inf

    def check_due(self, now: float) -> bool:
        """Whether to look at the worker now (``now`` from ``time.perf_counter``)."""
        return now - self.last_check >= WORKER_CHECK_INTERVAL_S

    def checked(self, now: float) -> None:
        self.last_check = now

    def start_due(self, now: float, new_loops: int, updates: int = 0) -> bool:
        """``updates``: the graph's update count. A replay faster than real time would otherwise get one check per
        ``min_interval_s`` however many loops it brought in meanwhile, and its live map would lag behind them."""
        if new_loops < self.cfg.min_new_loops:
            return False
        return now - self.last_start >= self.interval_s or updates - self.last_start_updates >= self.interval_updates

    def started(self, now: float, updates: int = 0) -> None:
        self.last_start, self.last_start_updates = now, updates

    def back_off(self, applied: bool) -> None:
        """iSAM2 usually tracks the optimum: wait longer while refinements find nothing, so the worker does not
        take a core from the incremental path for nothing; an applied one resets the wait."""
        c = self.cfg
        most = c.max_interval_s / c.min_interval_s if c.min_interval_s > 0 else 1.0  # no wait: none to stretch
        self.stretch = 1.0 if applied else max(1.0, min(self.stretch * c.backoff, most))
