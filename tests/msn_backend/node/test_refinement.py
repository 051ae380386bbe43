"""The refinement schedule alone: it starts after enough new loops once its interval has passed, backs off while
refinements find nothing, and an applied one resets the wait."""

import dataclasses

from msn_backend.config import RefinementConfig
from msn_backend.node.refinement import WORKER_CHECK_INTERVAL_S, RefinementSchedule


def test_the_schedule_waits_backs_off_and_resets():
    cfg = dataclasses.replace(RefinementConfig(), min_interval_s=1.0, max_interval_s=3.0, backoff=2.0, min_new_loops=2)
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
