"""``bench mapping`` end to end on the living-room frames, with tiny fields and budgets (a smoke run of every
part: map, seams with and without distillation, memory slope)."""

import math

import pytest

from benchmarks import mapping
from msn_backend.submaps.config import FieldConfig, MapperConfig
from tests.conftest import DATA

LIVING_ROOM = DATA / "rgbd" / "open3d_livingroom1_clean_micro"


def test_bench_mapping_reports_every_part():
    if not LIVING_ROOM.is_dir():
        pytest.skip(f"{LIVING_ROOM} not present (real data lives in ../shared/data)")
    cfg = MapperConfig(
        field=FieldConfig(resolution=32, channels=8, frequencies=2), rays=256, samples=16, render_samples=16
    )
    r = mapping.run(LIVING_ROOM, budget_s=8.0, width=40, height=30, cfg=cfg, seam_budget_s=4.0)
    assert (r["train_frames"], r["test_frames"]) == (184, 27)
    assert r["iterations"] > 0 and r["psnr_db"] > 8.0 and 0.0 < r["ssim"] <= 1.0
    assert r["seam_submaps"] >= 2 and r["seam_pixels"] > 0 and r["seam_distill_steps"] > 0
    assert math.isfinite(r["seam_psnr_db_distill"]) and math.isfinite(r["seam_psnr_db_no_distill"])
    assert r["frozen_submaps_long_run"] > 100
    assert r["resident_frozen_mb_long_run"] <= 4.5 * r["field_mb"] + 1e-9
    assert math.isfinite(r["rss_mb_per_frozen_submap"])
