"""The load benchmark in a short form: real serve, real front-end processes, the journal read back."""

import pytest

from benchmarks import load

pytestmark = pytest.mark.timeout(300)


def test_short_load_loses_nothing_and_resumes(cfg):
    r = load.run(cfg, frontends=2, rate=100.0, duration_s=4.0)
    assert r["frontends_failed"] == 0 and r["alive_at_end"] and r["serve_exit_code"] == 0
    assert r["lost_acked"] == 0 and r["duplicated"] == 0 and r["refused"] == 0
    assert r["acked"] == r["sent"] > 0
    assert r["resumed_poses"] == r["keyframes"]
    assert 0 < r["resumed_half_way_poses"] <= r["keyframes"]
    # The CPU accounting sees both sides (serve is busy with the stream, each front-end with its own)
    assert 0 < r["cpu_s_serve"] <= r["cores"] * r["wall_s"] and r["cpu_s_frontends"] > 0
    assert r["serve_updates"] > 0 and "serve_chores" in r
