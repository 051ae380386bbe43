"""``msn-backend bench tracking``: the optical-flow tracker on an RGB-D folder, against its reference poses.

In process, no Zenoh. The same frames go through the tracker with its local window (ours), through the same
tracker with the window disabled (``*_no_window``: keyframe poses chained from the same warm-started keyframe-pair
flow, so the difference is the window alone), and through a plain DIS + PnP frame-to-keyframe chain that keeps the
frame-tracking estimate (``ate_rmse_m_plain``). ATE is over ALL frames: each frame's
pose is its keyframe's final (window-refined) pose composed with the frame-to-keyframe estimate, SE(3)-aligned to
the reference by evo. RPE is between consecutive evaluated frames.
"""

from __future__ import annotations

import dataclasses
import os
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
from evo.core import metrics
from evo.core.trajectory import PoseTrajectory3D

from benchmarks.loops import ate_m
from frontends.datasets import RGBDFolder
from frontends.tracking import Tracker, TrackerConfig, WindowMode

Progress = Callable[[int, int], None]


def rpe(T_world_cam_gt: np.ndarray, T_world_cam_est: np.ndarray) -> tuple[float, float]:
    """(translation RMSE m, rotation RMSE deg) of consecutive relative poses, by evo."""
    stamps = np.arange(len(T_world_cam_gt), dtype=float)
    ref = PoseTrajectory3D(poses_se3=list(T_world_cam_gt), timestamps=stamps)
    est = PoseTrajectory3D(poses_se3=list(T_world_cam_est), timestamps=stamps.copy())
    out = []
    for relation in (metrics.PoseRelation.translation_part, metrics.PoseRelation.rotation_angle_deg):
        m = metrics.RPE(relation, delta=1, delta_unit=metrics.Unit.frames, all_pairs=False)
        m.process_data((ref, est))
        out.append(float(m.get_statistic(metrics.StatisticsType.rmse)))
    return out[0], out[1]


def track_frames(
    dataset: RGBDFolder, indices: list[int], config: TrackerConfig, progress: Progress | None = None
) -> tuple[Tracker, float, float]:
    """One tracker over ``indices``; returns it, the wall time and the process CPU time of tracking alone.

    Frames are decoded before the clock starts: JPEG/PNG decoding is the reader's cost, not the tracker's.
    """
    tracker = Tracker(dataset.intrinsics, config)
    frames = [dataset[i] for i in indices]
    t0, c0 = time.perf_counter(), time.process_time()
    for n, f in enumerate(frames):
        tracker.track(f.rgb, f.depth_m, f.index, f.stamp_ns, T_world_cam0=f.T_world_cam if n == 0 else None)
        if progress is not None:
            progress(n + 1, len(frames))
    return tracker, time.perf_counter() - t0, time.process_time() - c0


def run(
    path: str | Path,
    stride: int = 1,
    config: TrackerConfig | None = None,
    max_frames: int | None = None,
    progress: Progress | None = None,
) -> dict:
    path = Path(path)
    cfg = config or TrackerConfig()
    ds = RGBDFolder(path)
    indices = list(range(0, len(ds), stride))[:max_frames]
    gt = ds.T_world_cam[indices]
    ours, ours_s, ours_cpu = track_frames(ds, indices, dataclasses.replace(cfg, mode=WindowMode.LOCAL_WINDOW), progress)
    base, base_s, _ = track_frames(ds, indices, dataclasses.replace(cfg, mode=WindowMode.FRAME_TO_KEYFRAME))
    plain_cfg = dataclasses.replace(cfg, mode=WindowMode.FRAME_TO_KEYFRAME, remeasure_odometry=False)
    plain, _, _ = track_frames(ds, indices, plain_cfg)
    _, est = ours.trajectory()
    _, est_base = base.trajectory()
    rpe_t, rpe_r = rpe(gt, est)
    rpe_t_base, rpe_r_base = rpe(gt, est_base)
    load1 = os.getloadavg()[0]
    return {
        "benchmark": "tracking",
        "dataset": path.name,
        "stride": stride,
        "frames": len(indices),
        "keyframes": ours.keyframes,
        "evaluated": "all_frames",
        "ate_rmse_m": ate_m(gt, est),
        "rpe_trans_m": rpe_t,
        "rpe_rot_deg": rpe_r,
        "frames_per_s": len(indices) / ours_s,
        "frames_per_cpu_s": len(indices) / ours_cpu,
        "ate_rmse_m_no_window": ate_m(gt, est_base),
        "rpe_trans_m_no_window": rpe_t_base,
        "rpe_rot_deg_no_window": rpe_r_base,
        "keyframes_no_window": base.keyframes,
        "ate_rmse_m_plain": ate_m(gt, plain.trajectory()[1]),
        "frames_per_s_no_window": len(indices) / base_s,
        "time_ratio_vs_no_window": ours_s / base_s,
        "tau_flow_px": cfg.tau_flow_px,
        "window": cfg.window,
        "resolution": f"{ds.intrinsics.width}x{ds.intrinsics.height}",
        "load_avg_1min": load1,
        "cpu_count": os.cpu_count(),
    }
