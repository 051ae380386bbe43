"""The refinement schedule alone: it starts after enough new loops once its interval has passed (seconds or
updates), backs off while refinements find nothing, and an applied one resets the wait."""

import dataclasses

from msn_backend.config import RefinementConfig
from msn_backend.node.refinement import WORKER_CHECK_INTERVAL_S, RefinementSchedule


def test_the_schedule_waits_backs_off_and_resets():
    cfg = dataclasses.replace(
        RefinementConfig(), min_interval_s=1.0, max_interval_s=3.0, backoff=2.0, min_new_loops=2, min_interval_updates=0
    )
    s = RefinementSchedule(cfg)
    assert not s.start_due(100.0, new_loops=1) and s.start_due(100.0, new_loops=2)
    s.started(100.0)
    assert not s.start_due(100.5, new_loops=5) and s.start_due(101.0, new_loops=5)
    s.back_off(applied=False)
    assert s.interval_s == 2.0
    s.back_off(applied=False)
    assert s.interval_s == 3.0  # capped
    s.back_off(applied=True)
    assert s.interval_s == 1.0
    s.checked(200.0)
    assert not s.check_due(200.0) and s.check_due(200.0 + 2 * WORKER_CHECK_INTERVAL_S)


def test_a_fast_stream_is_due_after_enough_updates_before_the_seconds_pass():
    cfg = dataclasses.replace(
        RefinementConfig(), min_interval_s=2.0, max_interval_s=8.0, backoff=2.0, min_interval_updates=100
    )
    s = RefinementSchedule(cfg)
    s.started(10.0, updates=1000)
    assert not s.start_due(10.5, new_loops=3, updates=1099)
    assert s.start_due(10.5, new_loops=3, updates=1100)
    assert not s.start_due(10.5, new_loops=0, updates=5000)  # no new loop: nothing to check
    assert s.start_due(12.0, new_loops=3, updates=1001)  # a slow stream: the seconds come first
    s.back_off(applied=False)
    s.back_off(applied=False)
    s.back_off(applied=False)
    assert (s.interval_s, s.interval_updates) == (8.0, 400)  # both capped at max_interval_s / min_interval_s
    assert not s.start_due(10.5, new_loops=3, updates=1399) and s.start_due(10.5, new_loops=3, updates=1400)
    s.back_off(applied=True)
    assert (s.interval_s, s.interval_updates) == (2.0, 100)
