"""``msn-backend bench mapping``: progressive multi-submap mapping on RGB-D frames, held-out view synthesis.

Three parts, one run:

1. **Map**: trains on every frame but every 8th (in order, as a robot would deliver them, within a wall-clock
   budget) with the configured submaps, and renders the held-out frames at ``width x height`` from their reference
   poses, samples guided by each frame's sensor depth: PSNR, SSIM (kornia); and from the pose alone (the surface
   searched for, as the render queryable does): PSNR, depth L1.
2. **Seams**: the same frames with submaps small enough that several overlap, trained twice with the same budget,
   with and without inter-submap distillation; PSNR on the held-out pixels whose surface point lies in two or
   more submaps' bounds.
3. **Memory**: a long run that opens a submap at nearly every keyframe under a small resident budget; the slope
   of resident memory against the number of frozen submaps once over budget (about 0 when offload works).
"""

from __future__ import annotations

import dataclasses
import os
import resource
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch
from kornia.metrics import ssim as kornia_ssim

from frontends.datasets import RGBDFolder, downscaled
from msn_backend.storage.submaps import SubmapStore
from msn_backend.submaps.config import MapperConfig
from msn_backend.submaps.field import in_bounds
from msn_backend.submaps.losses import psnr_db
from msn_backend.submaps.mapper import MapKeyframe, Mapper
from msn_backend.submaps.render import Pinhole, camera_rays, pixel_grid, ray_z_scale
from msn_backend.submaps.submap import SubmapState, field_nbytes

Progress = Callable[[int, int], None]


def ssim(rgb: torch.Tensor, target: torch.Tensor) -> float:
    """kornia's SSIM, 11x11 Gaussian window, mean over the image."""
    x, y = rgb.permute(2, 0, 1)[None].clamp(0, 1), target.permute(2, 0, 1)[None]
    return float(kornia_ssim(x, y, window_size=11).mean())


def current_rss_mb() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


def _keyframe(frame) -> MapKeyframe:
    k = frame.intrinsics
    return MapKeyframe(
        kf_id=frame.index,
        rgb=torch.from_numpy(frame.rgb).float() / 255.0,
        depth=torch.from_numpy(frame.depth_m).float(),
        T_world_cam=torch.from_numpy(frame.T_world_cam).double(),
        cam=Pinhole(k.fx, k.fy, k.cx, k.cy, k.width, k.height),
    )


def train(mapper: Mapper, frames: list, budget_s: float, progress: Progress | None = None) -> float:
    """Deliver frames in order, spreading the budget evenly over them; returns the training time."""
    t0 = time.perf_counter()
    for n, frame in enumerate(frames):
        mapper.add_keyframe(_keyframe(frame))
        until = t0 + budget_s * (n + 1) / len(frames)
        while time.perf_counter() < until:
            mapper.train_step()
        if progress is not None:
            progress(n + 1, len(frames))
    return time.perf_counter() - t0


def seam_mask(mapper: Mapper, kf: MapKeyframe) -> torch.Tensor:
    """(H, W) pixels whose measured surface point lies inside the bounds of two or more submaps."""
    pix = pixel_grid(kf.cam)
    o, d = camera_rays(kf.T_world_cam.float(), kf.cam, pix)
    x = o + d * (kf.depth.reshape(-1) / ray_z_scale(kf.cam, pix))[:, None]
    inside = torch.zeros(len(pix), dtype=torch.int64)
    half = mapper.cfg.half_extent_m  # every submap's bounds sit half_extent in front of its anchor camera
    for s in mapper.submaps:
        T = torch.linalg.inv(s.T_world_submap).float()
        inside += in_bounds(x @ T[:3, :3].T + T[:3, 3], torch.tensor([0.0, 0.0, half]), half).long()
    valid = kf.depth.reshape(-1) > 0
    return ((inside >= 2) & valid).reshape(kf.cam.height, kf.cam.width)


def evaluate(mapper: Mapper, frames: list) -> dict:
    """Held-out views rendered with their own sensor depth guiding the samples (as RGB-D neural SLAM systems
    evaluate), and, for the render queryable's case of a pose alone, with the surface searched for."""
    psnrs, ssims, depth_errs, searched = [], [], [], []
    t0 = time.perf_counter()
    for frame in frames:
        kf = _keyframe(frame)
        rgb, _ = mapper.render(kf.T_world_cam, kf.cam, depth_guide=kf.depth)
        psnrs.append(psnr_db(rgb, kf.rgb))
        ssims.append(ssim(rgb, kf.rgb))
        rgb, depth = mapper.render(kf.T_world_cam, kf.cam)
        searched.append(psnr_db(rgb, kf.rgb))
        valid = kf.depth > 0
        depth_errs.append(float((depth[valid] - kf.depth[valid]).abs().mean()))
    return {
        "psnr_db": float(np.mean(psnrs)),
        "ssim": float(np.mean(ssims)),
        "render_guide": "sensor depth of the held-out frame",
        "psnr_db_pose_only": float(np.mean(searched)),
        "depth_l1_m": float(np.mean(depth_errs)),
        "render_s_per_frame": (time.perf_counter() - t0) / len(frames),
    }


def seam_psnr(mapper: Mapper, frames: list) -> tuple[float, int]:
    """PSNR over the seam pixels of all held-out frames together, and how many there were."""
    sq, n = 0.0, 0
    for frame in frames:
        kf = _keyframe(frame)
        mask = seam_mask(mapper, kf)
        if not bool(mask.any()):
            continue
        rgb, _ = mapper.render(kf.T_world_cam, kf.cam, depth_guide=kf.depth)
        sq += float(((rgb - kf.rgb) ** 2)[mask].sum())
        n += int(mask.sum()) * 3
    return (10.0 * float(np.log10(n / max(sq, 1e-12))) if n else float("nan")), n // 3


def memory_slope(cfg: MapperConfig, frames: list, steps_per_keyframe: int = 3) -> dict:
    """Resident memory against the number of frozen submaps, a submap at nearly every keyframe, offloading
    beyond a budget of four frozen fields. Returns the least-squares slope once over budget."""
    with tempfile.TemporaryDirectory(prefix="msn-bench-offload-") as tmp:
        one = field_nbytes(Mapper(cfg)._new_field()) / 2**20
        long_cfg = dataclasses.replace(cfg, delta_dist=0.05, delta_vis=1.01, max_resident_mb=4.5 * one, distill=False)
        mapper = Mapper(long_cfg, store=SubmapStore(tmp))
        counts, rss = [], []
        for frame in frames:
            mapper.add_keyframe(_keyframe(frame))
            for _ in range(steps_per_keyframe):
                mapper.train_step()
            frozen = sum(s.state is not SubmapState.ACTIVE for s in mapper.submaps)
            counts.append(frozen)
            rss.append(current_rss_mb())
        over = [i for i, c in enumerate(counts) if c > 8]  # well past the budget of four resident
        slope = float(np.polyfit(np.array(counts)[over], np.array(rss)[over], 1)[0]) if len(over) > 2 else float("nan")
        return {
            "rss_mb_per_frozen_submap": slope,
            "field_mb": one,
            "frozen_submaps_long_run": counts[-1],
            "resident_frozen_mb_long_run": mapper.resident_frozen_mb(),
        }


def run(
    root: str | Path,
    budget_s: float = 600.0,
    width: int = 320,
    height: int = 240,
    cfg: MapperConfig | None = None,
    progress: Progress | None = None,
    holdout_every: int = 8,
    seam_budget_s: float | None = None,
    seam_delta_dist: float = 0.5,
) -> dict:
    """The three parts; ``seam_budget_s`` defaults to a fifth of ``budget_s`` per seam run."""
    torch.manual_seed(0)
    cfg = cfg or MapperConfig()
    data = RGBDFolder(root)
    frames = [downscaled(data[i], width, height) for i in range(len(data))]
    train_frames = [f for f in frames if f.index % holdout_every != 0]
    test_frames = [f for f in frames if f.index % holdout_every == 0]

    with tempfile.TemporaryDirectory(prefix="msn-bench-mapping-") as tmp:
        mapper = Mapper(cfg, store=SubmapStore(tmp))
        train_s = train(mapper, train_frames, budget_s, progress)
        result = evaluate(mapper, test_frames)
        main = {
            "submaps": len(mapper.submaps),
            "iterations": mapper.iterations,
            "iterations_per_s": mapper.iterations / train_s,
            "train_s": train_s,
            "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
        }
        del mapper

    seam_budget_s = budget_s / 5.0 if seam_budget_s is None else seam_budget_s
    seams = {}
    for distill in (True, False):
        torch.manual_seed(0)
        seam_cfg = dataclasses.replace(cfg, delta_dist=seam_delta_dist, distill=distill)
        mapper = Mapper(seam_cfg)
        train(mapper, train_frames, seam_budget_s)
        psnr, pixels = seam_psnr(mapper, test_frames)
        seams[distill] = (psnr, pixels, len(mapper.submaps), mapper.distill_steps)
    memory = memory_slope(dataclasses.replace(cfg, rays=256), train_frames)
    return {
        "benchmark": "mapping",
        "dataset": Path(root).name,
        "train_frames": len(train_frames),
        "test_frames": len(test_frames),
        "render_width": width,
        "render_height": height,
        **result,
        **main,
        "budget_s": budget_s,
        "seam_psnr_db_distill": seams[True][0],
        "seam_psnr_db_no_distill": seams[False][0],
        "seam_gain_db": seams[True][0] - seams[False][0],
        "seam_pixels": seams[True][1],
        "seam_submaps": seams[True][2],
        "seam_distill_steps": seams[True][3],
        "seam_budget_s": seam_budget_s,
        "seam_delta_dist_m": seam_delta_dist,
        **memory,
    }
