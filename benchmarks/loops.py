"""``msn-backend bench loops``: the simulator's robot through the in-process backend, against baselines.

Everything runs in one process on the same candidates: the backend's layered loop closure (ours), accept-all,
GTSAM's GNC over the whole graph, and an oracle that keeps only the true loops (batch optimum). ATE is the
translation RMSE after SE(3) alignment, computed with evo.

The oracle uses the same factors as ours, robust kernel included, so ``ate_ratio`` measures the rejection
layers and the incremental solver, not the factor model. GTSAM's GNC drops every robust kernel (its optimizer
replaces a Robust noise model by its Gaussian part), so ``ate_oracle_gaussian_m`` (true loops, no kernel) is
what GNC reaches when it classifies every loop right. ``loop_nees_per_dof`` checks the verifier's covariances
against ground truth (1 when calibrated) and ``true_loops_beyond_kernel`` is the share of true loops the
kernel down-weights.
"""

from __future__ import annotations

import copy
import dataclasses
import time
from collections.abc import Callable
from pathlib import Path

import gtsam
import numpy as np
from evo.core import metrics
from evo.core.trajectory import PoseTrajectory3D

from factors.builders import between_record, graph_from_records, msg_from_pose3, pose3_from_msg
from factors.records import FactorKind, FactorRecord, RobustKernelKind
from frontends.sim import SimConfig, Simulator, TrajectoryFormat, read_trajectory
from msn_backend.backend import Backend
from msn_backend.config import Config
from msn_backend.errors import first_line
from msn_backend.loops import gates
from msn_backend.loops.closer import Loop, LoopStatus

Progress = Callable[[int, int], None]


def ate_m(T_world_cam_gt: np.ndarray, T_world_cam_est: np.ndarray) -> float:
    """Translation RMSE after SE(3) (no scale) alignment, by evo."""
    stamps = np.arange(len(T_world_cam_gt), dtype=float)
    ref = PoseTrajectory3D(poses_se3=list(T_world_cam_gt), timestamps=stamps)
    est = PoseTrajectory3D(poses_se3=list(T_world_cam_est), timestamps=stamps.copy())
    est.align(ref, correct_scale=False)
    ape = metrics.APE(metrics.PoseRelation.translation_part)
    ape.process_data((ref, est))
    return float(ape.get_statistic(metrics.StatisticsType.rmse))


def _matrices(values: gtsam.Values, keys: list[int]) -> np.ndarray:
    return np.stack([values.atPose3(k).matrix() for k in keys])


def batch_solve(records: list[FactorRecord], initial: gtsam.Values) -> gtsam.Values:
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(100)
    return gtsam.LevenbergMarquardtOptimizer(graph_from_records(records), initial, params).optimize()


def _gnc(records: list[FactorRecord], initial: gtsam.Values) -> gtsam.Values:
    """GTSAM's graduated non-convexity over the whole graph; odometry and prior are known inliers."""
    params = gtsam.GncLMParams()
    params.setKnownInliers([i for i, r in enumerate(records) if r.kind is not FactorKind.LOOP])
    return gtsam.GncLMOptimizer(graph_from_records(records), initial, params).optimize()


def loop_record(i: int, lp: Loop, cfg: Config, kernel: bool = True) -> FactorRecord:
    """The loop's factor as the backend builds it; ``kernel=False`` leaves the robust kernel off."""
    g = cfg.graph
    kind = g.loop_kernel if kernel else RobustKernelKind.NONE
    return between_record(
        i, FactorKind.LOOP, lp.key_from, lp.key_to, msg_from_pose3(lp.T_from_to), lp.covariance, kind,
        g.loop_kernel_param if kernel else 0.0, lp.origin,
    )  # fmt: skip


def run(
    path: str | Path,
    fmt: TrajectoryFormat,
    cfg: Config,
    outliers: float = 0.5,
    seed: int = 0,
    sim_cfg: SimConfig | None = None,
    progress: Progress | None = None,
    keyframe_hz: float = 0.0,
) -> dict:
    """``keyframe_hz``: keyframes a second, as a robot sends them (0: as fast as the graph takes them). Paced, the
    background checks land mid-stream and the live map's path is measured; as fast as possible, a short trajectory
    may end before any check does, and only the final check decides."""
    if keyframe_hz < 0:
        raise ValueError(f"keyframe_hz must be positive (or 0: as fast as the graph takes them), got {keyframe_hz}")
    path = Path(path)
    cfg = copy.deepcopy(cfg)
    sc = copy.deepcopy(sim_cfg) if sim_cfg is not None else SimConfig()
    sc = dataclasses.replace(sc, outliers=outliers, seed=seed)
    t0 = time.perf_counter()
    sim = Simulator(read_trajectory(path, fmt), sc)
    robot = "robot"
    batches = sim.batches(robot=robot)
    sim_s = time.perf_counter() - t0

    backend = Backend.create(cfg, None, workers=True)
    backend.wait_ready()
    t0 = time.perf_counter()
    for n, batch in enumerate(batches):
        if keyframe_hz > 0:
            time.sleep(max(0.0, t0 + n / keyframe_hz - time.perf_counter()))
        for msg in batch:
            backend.submit(msg)
        backend.commit()
        if progress is not None:
            progress(n + 1, len(batches))
    live = backend.core.estimate()  # the live map at the last keyframe, before the final check and refinement
    backend.close()
    ours_s = time.perf_counter() - t0

    kf_ids = [b[0].id for b in batches]
    keys = [backend.keys.pose(robot, i) for i in kf_ids]
    gt = np.asarray(sim.gt_T_world_cam)
    odo_values = gtsam.Values()
    for k, b in zip(keys, batches, strict=True):
        odo_values.insert(k, pose3_from_msg(b[0].T_world_cam))

    # Candidates: every loop that reached the rejection layers with a measurement (verification passed).
    loops = [lp for lp in backend.loops.loops if lp.T_from_to is not None]
    truth = [sim.is_true_loop(lp.id_from, lp.id_to, lp.T_from_to.matrix()) for lp in loops]
    accepted = [lp.status is LoopStatus.ACCEPTED for lp in loops]
    n_true = sum(truth)
    n_acc = sum(accepted)
    n_acc_true = sum(a and t for a, t in zip(accepted, truth, strict=True))
    by_layer: dict[str, int] = {}
    for lp, t in zip(loops, truth, strict=True):
        if lp.status is LoopStatus.REJECTED:
            name = f"{lp.layer.value}_{'true' if t else 'false'}"
            by_layer[name] = by_layer.get(name, 0) + 1

    base = [r for r in backend.core.records if r.kind is not FactorKind.LOOP]
    next_id = max(r.id for r in backend.core.records) + 1
    cand_records = [loop_record(next_id + i, lp, cfg) for i, lp in enumerate(loops)]
    true_records = [r for r, t in zip(cand_records, truth, strict=True) if t]
    true_gaussian = [
        loop_record(r.id, lp, cfg, kernel=False) for r, lp, t in zip(cand_records, loops, truth, strict=True) if t
    ]
    # The measured loops' errors against ground truth, in their own covariances.
    true_d2 = [
        gates.residual_d2(lp.T_from_to, lp.covariance, gtsam.Pose3(sim.gt_T_query_match(lp.id_from, lp.id_to)))
        for lp, t in zip(loops, truth, strict=True)
        if t
    ]

    # Every baseline may meet an ill-conditioned graph (an unseen trajectory, many outliers): it is reported as
    # failed, and the rest of the benchmark goes on.
    failures: dict[str, str] = {}

    def attempt(name: str, solve: Callable[[], gtsam.Values]) -> gtsam.Values | None:
        try:
            return solve()
        except RuntimeError as exc:
            failures[f"{name}_error"] = first_line(exc)
            return None

    def ate_of(values: gtsam.Values | None) -> float:
        return ate_m(gt, _matrices(values, keys)) if values is not None else float("nan")

    t0 = time.perf_counter()
    oracle = attempt("oracle", lambda: batch_solve(base + true_records, odo_values))
    oracle_gaussian = attempt("oracle_gaussian", lambda: batch_solve(base + true_gaussian, odo_values))
    accept_all = attempt("accept_all", lambda: batch_solve(base + cand_records, odo_values))
    baselines_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    gnc = attempt("gnc", lambda: _gnc(base + cand_records, odo_values))
    gnc_s = time.perf_counter() - t0

    ate_oracle = ate_of(oracle)
    ate_ours = ate_m(gt, _matrices(backend.core.estimate(), keys))
    ate_live = ate_m(gt, _matrices(live, keys))
    out = {
        "benchmark": "loops",
        "dataset": path.name,
        "outliers": outliers,
        "seed": seed,
        "lookalike_distance_m": list(sc.lookalike_distance_m),
        "swap_loops": sc.swap_loops,
        "keyframe_hz": keyframe_hz,
        "keyframes": len(batches),
        "candidates": len(loops),
        "candidates_true": n_true,
        "candidates_false": len(loops) - n_true,
        "proposed_total": len(backend.loops.loops),
        "rejected_at_verification": sum(lp.T_from_to is None for lp in backend.loops.loops),
        "injected_false": len(sim.false_candidates),
        "accepted": n_acc,
        "accepted_true": n_acc_true,
        "loop_precision": n_acc_true / n_acc if n_acc else float("nan"),
        "loop_recall": n_acc_true / n_true if n_true else float("nan"),
        "rejected_by_layer": by_layer,
        "ate_odom_m": ate_m(gt, np.stack([pose3_from_msg(b[0].T_world_cam).matrix() for b in batches])),
        "ate_ours_m": ate_ours,
        "ate_live_m": ate_live,
        "ate_oracle_m": ate_oracle,
        "ate_ratio": ate_ours / ate_oracle if ate_oracle > 0 else float("nan"),
        "ate_oracle_gaussian_m": ate_of(oracle_gaussian),
        "ate_accept_all_m": ate_of(accept_all),
        "ate_gnc_m": ate_of(gnc),
        "loop_nees_per_dof": float(np.mean(true_d2)) / 6 if true_d2 else float("nan"),
        "true_loops_beyond_kernel": _beyond_kernel(true_d2, cfg),
        "p50_update_ms": 1e3 * backend.latency.quantile_s(50),
        "p99_update_ms": 1e3 * backend.latency.quantile_s(99),
        "loop_noise_scale": backend.loops.noise_scale,
        "place_query_ms_at_size": _query_time(backend),
        "sim_s": sim_s,
        "ours_total_s": ours_s,
        "batch_baselines_s": baselines_s,
        "gnc_s": gnc_s,
    }
    out.update(failures)
    return out


def _beyond_kernel(d2: list[float], cfg: Config) -> float:
    """Share of the loops whose whitened error norm exceeds the kernel parameter (Huber/Cauchy down-weight)."""
    g = cfg.graph
    if not d2 or g.loop_kernel is RobustKernelKind.NONE:
        return 0.0 if d2 else float("nan")
    return float(np.mean(np.sqrt(d2) > g.loop_kernel_param))


def _query_time(backend: Backend, sizes=(100_000,)) -> dict[str, float]:
    """Place-recognition query time when the index holds ``sizes`` keyframes (random unit descriptors)."""
    from msn_backend.loops.index import DescriptorIndex

    dim = backend.loops.index.dim or 256
    rng = np.random.default_rng(0)
    out = {}
    for n in sizes:
        index = DescriptorIndex(dim, capacity=n)
        vectors = rng.normal(size=(n, dim)).astype(np.float32)
        for i in range(n):
            index.add("r", i, vectors[i])
        q = rng.normal(size=dim).astype(np.float32)
        t0 = time.perf_counter()
        reps = 20
        for _ in range(reps):
            index.query("r", q, k=5, min_score=0.75, temporal_gap=30)
        out[str(n)] = (time.perf_counter() - t0) / reps * 1e3
    return out
