"""``msn-backend bench pgo``: stream a pose-graph file through the backend, against bare iSAM2 and batch LM.

Everything is measured in one process and one run, so ratios (ours / baseline) survive a noisy machine.
"""

from __future__ import annotations

import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import gtsam
import numpy as np

from factors.builders import gaussian_noise, pose3_from_msg, robust_estimator
from factors.records import RobustKernelKind
from frontends.posegraph import plan, read_pose_graph, stream
from msn_backend import schema
from msn_backend.backend import Backend
from msn_backend.config import Config, Initialization
from msn_backend.graph.refine import refine

Progress = Callable[[int, int], None]


def encoded_stream(path: Path, cfg: Config) -> list[list[tuple[str, bytes]]]:
    """The file as the robot would send it: per new pose, (type, MessagePack bytes) of each message."""
    graph = read_pose_graph(path, cfg.graph.planar_lift_sigma)
    return [[(type(m).__name__, schema.encode(m)) for m in batch] for batch in stream(graph)]


def feed(backend: Backend, batches: list[list[tuple[str, bytes]]], progress: Progress | None = None) -> None:
    """Decode + validate + submit each message, one commit (one iSAM2 update) per new pose."""
    max_bytes = backend.cfg.storage.max_message_bytes
    for n, batch in enumerate(batches):
        for type_name, raw in batch:
            backend.submit(schema.decode(raw, type_name, max_bytes=max_bytes), raw=raw)
        backend.commit()
        if progress is not None:
            progress(n + 1, len(batches))


def raw_isam2(batches: list[list[tuple[str, bytes]]], cfg: Config) -> tuple[float, float]:
    """A bare ``gtsam.ISAM2`` loop (default parameters) over the same stream; returns (seconds, final error).

    It builds the same factors as the backend, the configured robust kernel on loop closures included, so the
    ratio measures the backend's machinery and not the price of a different measurement model.
    """
    decoded = [[schema.decode(raw, t) for t, raw in batch] for batch in batches]
    g = cfg.graph
    prior_noise = gtsam.noiseModel.Diagonal.Sigmas([g.prior_sigma_rot] * 3 + [g.prior_sigma_trans] * 3)

    def loop_noise(covariance):
        base = gaussian_noise(covariance)
        if g.loop_kernel is RobustKernelKind.NONE:
            return base
        return gtsam.noiseModel.Robust.Create(robust_estimator(g.loop_kernel, g.loop_kernel_param), base)

    t0 = time.perf_counter()
    isam = gtsam.ISAM2()
    graph_all = gtsam.NonlinearFactorGraph()
    for batch in decoded:
        graph = gtsam.NonlinearFactorGraph()
        values = gtsam.Values()
        kf = batch[0]
        new_key = kf.id
        if len(batch) == 1 or batch[1].kind != schema.RelativeKind.ODOMETRY:
            graph.add(gtsam.PriorFactorPose3(new_key, pose3_from_msg(kf.T_world_cam), prior_noise))
            values.insert(new_key, pose3_from_msg(kf.T_world_cam))
        for m in batch[1:]:
            T = pose3_from_msg(m.T_from_to)
            noise = gaussian_noise(m.covariance) if m.kind == schema.RelativeKind.ODOMETRY else loop_noise(m.covariance)
            graph.add(gtsam.BetweenFactorPose3(m.from_id, m.to_id, T, noise))
            if m.kind == schema.RelativeKind.ODOMETRY:
                if m.to_id == new_key:
                    values.insert(new_key, isam.calculateEstimatePose3(m.from_id).compose(T))
                else:
                    values.insert(new_key, isam.calculateEstimatePose3(m.to_id).compose(T.inverse()))
        isam.update(graph, values)
        graph_all.push_back(graph)
    estimate = isam.calculateEstimate()
    seconds = time.perf_counter() - t0
    return seconds, graph_all.error(estimate)


def odometry_initialization(path: Path, cfg: Config, key_of: Callable[[int], int]) -> gtsam.Values:
    """Compose odometry along the streaming order (ignoring any vertex values in the file)."""
    graph = read_pose_graph(path, cfg.graph.planar_lift_sigma)
    values = gtsam.Values()
    for step in plan(graph):
        e = step.odometry
        if e is None:
            T = pose3_from_msg(step.T_world_guess) if step.pose_id in graph.vertices else gtsam.Pose3()
        elif e.j == step.pose_id:
            T = values.atPose3(key_of(e.i)).compose(pose3_from_msg(e.T_i_j))
        else:
            T = values.atPose3(key_of(e.j)).compose(pose3_from_msg(e.T_i_j).inverse())
        values.insert(key_of(step.pose_id), T)
    return values


def _stream_once(batches, cfg: Config, run_dir: Path | None, progress: Progress | None):
    """One timed pass of the backend over the stream; returns (backend, summary, stream_s, close_s)."""
    with tempfile.TemporaryDirectory(prefix="msn-bench-") as tmp:
        target = Path(run_dir) if run_dir is not None else Path(tmp) / "run"
        backend = Backend.create(cfg, target, overwrite=run_dir is not None)
        backend.wait_ready()  # the raw loop's clock starts after its imports too
        t0 = time.perf_counter()
        feed(backend, batches, progress)
        t1 = time.perf_counter()
        summary = backend.close()
        t2 = time.perf_counter()
    return backend, summary, t1 - t0, t2 - t1


def run(
    path: str | Path,
    cfg: Config,
    run_dir: str | Path | None = None,
    progress: Progress | None = None,
    baseline: bool = True,
    repeat: int = 1,
) -> dict:
    """``repeat`` > 1 alternates bare-iSAM2 and backend passes and reports the median of each side, so one
    slow moment of a shared machine does not decide the ratio."""
    if repeat < 1:
        raise ValueError(f"repeat must be at least 1, got {repeat}")
    path = Path(path)
    batches = encoded_stream(path, cfg)
    out: dict = {"benchmark": "pgo", "dataset": path.name}

    raw_runs: list[float] = []
    passes: list[tuple[float, float]] = []  # (stream_s, close_s) of each backend pass
    for i in range(repeat):
        if baseline:  # before every pass and once after the last, so a drifting machine hurts neither side
            raw_s, raw_err = raw_isam2(batches, cfg)
            raw_runs.append(raw_s)
            out["raw_isam2_error"] = raw_err
        backend, summary, stream_s, close_s = _stream_once(batches, cfg, run_dir if i == repeat - 1 else None, progress)
        passes.append((stream_s, close_s))

    robot = backend.keys.robots[0]
    records = backend.core.records
    final_error = backend.core.error()
    odo = odometry_initialization(path, cfg, lambda i: backend.keys.pose(robot, i))
    rc = cfg.refinement
    batch = {  # "odometry": LM from the composed odometry chain; "chordal": from gtsam.InitializePose3
        "odometry": refine(records, odo, Initialization.ESTIMATE, rc.max_iterations, rc.relative_error_tol),
        "chordal": refine(records, odo, Initialization.CHORDAL, rc.max_iterations, rc.relative_error_tol),
    }
    best_name = min((n for n in batch if batch[n].values is not None), key=lambda n: batch[n].final_error)
    batch_error = batch[best_name].final_error

    totals = [a + b for a, b in passes]
    mid = sorted(range(repeat), key=lambda i: totals[i])[repeat // 2]  # the median pass (upper for even counts)
    out.update(
        poses=summary["poses"],
        factors=summary["factors"],
        final_error=final_error,
        batch_error=batch_error,
        batch_init=best_name,
        batch_attempts={n: next(iter(o.attempts.values()), o.error) for n, o in batch.items()},
        error_ratio=final_error / batch_error if batch_error > 0 else float("nan"),
        p50_update_ms=summary["p50_update_ms"],
        p99_update_ms=summary["p99_update_ms"],
        max_update_ms=summary["max_update_ms"],
        stream_s=passes[mid][0],
        final_refinement_s=passes[mid][1],
        total_s=totals[mid],
        repeat=repeat,
        refinements=summary["refinements_applied"],
        refinements_started=summary["refinements_started"],
        recoveries=summary["recoveries"],
        loop_kernel=cfg.graph.loop_kernel.value,
    )
    if repeat > 1:
        out["total_runs_s"] = totals
    if baseline:
        raw_runs.append(raw_isam2(batches, cfg)[0])
        out["raw_isam2_runs_s"] = raw_runs
        out["raw_isam2_total_s"] = float(np.median(raw_runs))
        out["overhead_ratio"] = out["total_s"] / out["raw_isam2_total_s"]
        out["stream_overhead_ratio"] = out["stream_s"] / out["raw_isam2_total_s"]
    if run_dir is not None:
        out["run_dir"] = str(run_dir)
    return out
