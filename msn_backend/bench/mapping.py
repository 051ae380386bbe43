"""``msn-backend bench mapping``: progressive multi-submap mapping on RGB-D frames, held-out view synthesis.

Trains on every frame but every 8th (in order, as a robot would deliver them, within a wall-clock budget) and
renders the held-out frames at ``width x height`` from their reference poses.
"""

from __future__ import annotations

import resource
import time
from collections.abc import Callable
from pathlib import Path

import torch
from torch.nn import functional

from frontends.datasets import RGBDFolder, downscaled
from msn_backend.submaps.config import FieldConfig, MapperConfig
from msn_backend.submaps.mapper import MapKeyframe, Mapper
from msn_backend.submaps.render import Pinhole

Progress = Callable[[int, int], None]


def psnr_db(rgb: torch.Tensor, target: torch.Tensor) -> float:
    mse = float(((rgb - target) ** 2).mean())
    return 10.0 * torch.log10(torch.tensor(1.0 / max(mse, 1e-12))).item()


def ssim(rgb: torch.Tensor, target: torch.Tensor, window: int = 11, sigma: float = 1.5) -> float:
    """Structural similarity with an 11x11 Gaussian window (Wang et al. 2004), mean over pixels and channels."""
    x = rgb.permute(2, 0, 1)[None]
    y = target.permute(2, 0, 1)[None]
    g = torch.exp(-((torch.arange(window) - window // 2) ** 2) / (2 * sigma**2))
    g = (g / g.sum()).to(x.dtype)
    k = (g[:, None] * g[None, :]).expand(3, 1, window, window)

    def blur(z):
        return functional.conv2d(z, k, groups=3)

    mx, my = blur(x), blur(y)
    vx, vy, cxy = blur(x * x) - mx**2, blur(y * y) - my**2, blur(x * y) - mx * my
    c1, c2 = 0.01**2, 0.03**2
    s = ((2 * mx * my + c1) * (2 * cxy + c2)) / ((mx**2 + my**2 + c1) * (vx + vy + c2))
    return float(s.mean())


def _keyframe(frame) -> MapKeyframe:
    k = frame.intrinsics
    return MapKeyframe(
        kf_id=frame.index,
        rgb=torch.from_numpy(frame.rgb).float() / 255.0,
        depth=torch.from_numpy(frame.depth_m).float(),
        T_world_cam=torch.from_numpy(frame.T_world_cam).double(),
        cam=Pinhole(k.fx, k.fy, k.cx, k.cy, k.width, k.height),
    )


def run(
    root: str | Path,
    budget_s: float = 600.0,
    width: int = 320,
    height: int = 240,
    field: FieldConfig | None = None,
    progress: Progress | None = None,
    holdout_every: int = 8,
) -> dict:
    torch.manual_seed(0)
    data = RGBDFolder(root)
    frames = [downscaled(data[i], width, height) for i in range(len(data))]
    train = [f for f in frames if f.index % holdout_every != 0]
    test = [f for f in frames if f.index % holdout_every == 0]
    mapper = Mapper(MapperConfig(field=field or FieldConfig()))

    t0 = time.perf_counter()
    for n, frame in enumerate(train):
        mapper.add_keyframe(_keyframe(frame))
        until = t0 + budget_s * (n + 1) / len(train)
        while time.perf_counter() < until:
            mapper.train_step()
        if progress is not None:
            progress(n + 1, len(train))
    train_s = time.perf_counter() - t0

    psnrs, ssims, depth_errs = [], [], []
    t1 = time.perf_counter()
    for frame in test:
        kf = _keyframe(frame)
        rgb, depth = mapper.render(kf.T_world_cam, kf.cam)
        psnrs.append(psnr_db(rgb, kf.rgb))
        ssims.append(ssim(rgb, kf.rgb))
        valid = kf.depth > 0
        depth_errs.append(float((depth[valid] - kf.depth[valid]).abs().mean()))
    render_s = time.perf_counter() - t1
    return {
        "benchmark": "mapping",
        "dataset": Path(root).name,
        "train_frames": len(train),
        "test_frames": len(test),
        "render_width": width,
        "render_height": height,
        "psnr_db": sum(psnrs) / len(psnrs),
        "ssim": sum(ssims) / len(ssims),
        "depth_l1_m": sum(depth_errs) / len(depth_errs),
        "submaps": len(mapper.submaps),
        "iterations": mapper.iterations,
        "iterations_per_s": mapper.iterations / train_s,
        "train_s": train_s,
        "render_s_per_frame": render_s / len(test),
        "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
        "budget_s": budget_s,
    }
