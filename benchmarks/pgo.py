"""``msn-backend bench pgo``: stream a pose-graph file through the backend, against bare iSAM2 and batch LM.

Everything is measured in one process and one run, so ratios (ours / baseline) survive a noisy machine.
"""

from __future__ import annotations

import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import gtsam
import numpy as np

from factors.builders import gaussian_noise, pose3_from_msg, robust_estimator
from factors.records import FactorKind, RobustKernelKind
from frontends.posegraph import PoseGraph, plan, read_pose_graph, stream
from msn_backend import schema
from msn_backend.backend import Backend
from msn_backend.config import Config, Initialization
from msn_backend.errors import first_line
from msn_backend.graph.refine import Starts, refine

Progress = Callable[[int, int], None]


def encoded_stream(path: Path, cfg: Config) -> list[list[tuple[str, bytes]]]:
    """The file as the robot would send it: per new pose, (type, MessagePack bytes) of each message."""
    graph = read_pose_graph(path, cfg.graph.planar_lift_scale)
    return [[(type(m).__name__, schema.encode(m)) for m in batch] for batch in stream(graph)]


def feed_batch(backend: Backend, batch: list[tuple[str, bytes]]) -> None:
    """Decode + validate + submit each message of one batch, then one commit (one iSAM2 update)."""
    max_bytes = backend.cfg.storage.max_message_bytes
    for type_name, raw in batch:
        backend.submit(schema.decode(raw, type_name, max_bytes=max_bytes), raw=raw)
    backend.commit()


def feed(backend: Backend, batches: list[list[tuple[str, bytes]]], progress: Progress | None = None) -> None:
    """The whole stream, one commit per new pose."""
    for n, batch in enumerate(batches):
        feed_batch(backend, batch)
        if progress is not None:
            progress(n + 1, len(batches))


class BareISAM2:
    """The baseline: a bare ``gtsam.ISAM2`` loop (default parameters) over the same stream, a batch a step.

    It builds the same factors as the backend, the configured robust kernel on loop closures included, so the
    ratio measures the backend's machinery and not the price of a different measurement model. It is the
    loop a user would write: initial values from the current estimate.
    """

    def __init__(self, cfg: Config):
        g = cfg.graph
        self._kernel, self._kernel_param = g.loop_kernel, g.loop_kernel_param
        self._prior_noise = gtsam.noiseModel.Diagonal.Sigmas([g.prior_sigma_rot] * 3 + [g.prior_sigma_trans] * 3)
        self.isam = gtsam.ISAM2()
        self.graph = gtsam.NonlinearFactorGraph()

    def _loop_noise(self, covariance):
        base = gaussian_noise(covariance)
        if self._kernel is RobustKernelKind.NONE:
            return base
        return gtsam.noiseModel.Robust.Create(robust_estimator(self._kernel, self._kernel_param), base)

    def step(self, batch: list) -> None:
        """One update with one decoded batch (a new pose, its odometry and loop closures)."""
        isam = self.isam
        graph = gtsam.NonlinearFactorGraph()
        values = gtsam.Values()
        kf = batch[0]
        new_key = kf.id
        if len(batch) == 1 or batch[1].kind != schema.RelativeKind.ODOMETRY:
            graph.add(gtsam.PriorFactorPose3(new_key, pose3_from_msg(kf.T_world_cam), self._prior_noise))
            values.insert(new_key, pose3_from_msg(kf.T_world_cam))
        for m in batch[1:]:
            T = pose3_from_msg(m.T_from_to)
            odometry = m.kind == schema.RelativeKind.ODOMETRY
            noise = gaussian_noise(m.covariance) if odometry else self._loop_noise(m.covariance)
            graph.add(gtsam.BetweenFactorPose3(m.from_id, m.to_id, T, noise))
            if odometry:
                if m.to_id == new_key:
                    values.insert(new_key, isam.calculateEstimatePose3(m.from_id).compose(T))
                else:
                    values.insert(new_key, isam.calculateEstimatePose3(m.to_id).compose(T.inverse()))
        isam.update(graph, values)
        self.graph.push_back(graph)

    def finish(self) -> gtsam.Values:
        return self.isam.calculateEstimate()


def decoded_stream(batches: list[list[tuple[str, bytes]]]) -> list[list]:
    """The baseline's input: decoded ahead, off its clock (the backend's clock includes decoding)."""
    return [[schema.decode(raw, t) for t, raw in batch] for batch in batches]


def odometry_values(graph: PoseGraph, key_of: Callable[[int], int]) -> gtsam.Values:
    """Poses composed along the streaming order's odometry; a chain starts at its vertex (identity without one)."""
    values = gtsam.Values()
    for step in plan(graph):
        e = step.odometry
        if e is None:
            T = pose3_from_msg(step.T_world_guess)
        elif e.j == step.pose_id:
            T = values.atPose3(key_of(e.i)).compose(pose3_from_msg(e.T_i_j))
        else:
            T = values.atPose3(key_of(e.j)).compose(pose3_from_msg(e.T_i_j).inverse())
        values.insert(key_of(step.pose_id), T)
    return values


_PLANAR = [3, 4, 2]  # [x, y, theta] inside the lifted 6x6 [rx ry rz tx ty tz]


def file_factors(graph: PoseGraph, key_of: Callable[[int], int]) -> gtsam.NonlinearFactorGraph:
    """The file's own objective: its edges as Gaussian between factors, no kernel, no prior, no damping.

    A planar file is scored in SE(2) (``Pose2`` factors with its 3x3 information), as the literature reports
    it, not through the backend's lift to 3D. Score a ``gtsam.Values`` of Pose3 with :func:`file_error`.
    """
    g = gtsam.NonlinearFactorGraph()
    for e in graph.edges:
        T = pose3_from_msg(e.T_i_j)
        if graph.planar:
            cov = np.asarray(e.covariance)[np.ix_(_PLANAR, _PLANAR)]
            z = gtsam.Pose2(T.x(), T.y(), T.rotation().yaw())
            g.add(gtsam.BetweenFactorPose2(key_of(e.i), key_of(e.j), z, gtsam.noiseModel.Gaussian.Covariance(cov)))
        else:
            g.add(gtsam.BetweenFactorPose3(key_of(e.i), key_of(e.j), T, gaussian_noise(e.covariance)))
    return g


def file_error(factors: gtsam.NonlinearFactorGraph, graph: PoseGraph, values: gtsam.Values) -> float:
    """0.5 x the sum of squared Mahalanobis residuals of the file's edges at ``values`` (GTSAM's error)."""
    if not graph.planar:
        return factors.error(values)
    planar = gtsam.Values()
    for k in values.keys():
        T = values.atPose3(k)
        planar.insert(k, gtsam.Pose2(T.x(), T.y(), T.rotation().yaw()))
    return factors.error(planar)


def vertex_values(graph: PoseGraph, key_of: Callable[[int], int]) -> gtsam.Values:
    """The file's own vertices (the guess start of the batch solves; empty when the file has none)."""
    values = gtsam.Values()
    for i, T in graph.vertices.items():
        values.insert(key_of(i), pose3_from_msg(T))
    return values


@dataclass
class Pass:
    """Seconds of one pass: the backend's stream and close, and the bare loop's (0 without a baseline)."""

    stream_s: float
    close_s: float
    raw_s: float = 0.0
    raw_error: float = float("nan")
    raw_failed: str = ""
    """Why the bare loop stopped (plain iSAM2 has no recovery: CSAIL's lifted planar graph is indeterminate)."""

    @property
    def total_s(self) -> float:
        return self.stream_s + self.close_s

    @property
    def ratio(self) -> float:
        return self.total_s / self.raw_s if self.raw_s > 0 else float("nan")


def _pass(batches, decoded, cfg: Config, run_dir: Path | None, progress: Progress | None):
    """One pass of the backend over the stream; returns (backend, summary, Pass).

    With ``decoded`` the bare loop runs in lockstep: a batch each, taking turns at going first, each on its own
    clock. Both sides then see the same moments of a shared machine, whose speed drifts by tens of percent
    between separate passes here. The bare loop's iSAM2 is its own object; the two share only the process.
    """
    with tempfile.TemporaryDirectory(prefix="msn-bench-") as tmp:
        target = Path(run_dir) if run_dir is not None else Path(tmp) / "run"
        backend = Backend.create(cfg, target, overwrite=run_dir is not None)
        backend.wait_ready()  # the bare loop's clock starts after its imports too
        bare = BareISAM2(cfg) if decoded is not None else None
        ours = raw = 0.0
        failed = ""
        clock = time.perf_counter

        def bare_step(n: int) -> float:
            nonlocal bare, failed
            t = clock()
            try:
                bare.step(decoded[n])
            except RuntimeError as exc:
                failed = f"update {n}: {first_line(exc)}"
                bare = None
            return clock() - t

        for n, batch in enumerate(batches):
            if bare is not None and n % 2:
                raw += bare_step(n)
            t = clock()
            feed_batch(backend, batch)
            ours += clock() - t
            if bare is not None and not n % 2:
                raw += bare_step(n)
            if progress is not None:
                progress(n + 1, len(batches))
        t = clock()
        summary = backend.close()
        close_s = clock() - t
        result = Pass(ours, close_s, raw_failed=failed)
        if bare is not None:
            t = clock()
            estimate = bare.finish()
            result.raw_s = raw + clock() - t
            result.raw_error = bare.graph.error(estimate)
    return backend, summary, result


def run(
    path: str | Path,
    cfg: Config,
    run_dir: str | Path | None = None,
    progress: Progress | None = None,
    baseline: bool = True,
    repeat: int = 1,
    clean: str | Path | None = None,
    best_known: float | None = None,
) -> dict:
    """``repeat`` > 1 runs that many lockstep passes and reports the one with the median overhead ratio.

    ``file_error`` is the estimate on the file's own factors (no kernels, no damping, planar files in SE(2)),
    the figure the pose-graph literature reports; ``best_known`` (that figure's best known value) gives
    ``best_error_ratio``. ``error_ratio`` is on the backend's own objective, over the best of every batch start.

    ``clean``: the outlier-free original of a spoiled file (``bench robust --write``). The estimate is then also
    scored on it: its error there over its own batch optimum, and the position RMSE against that optimum. Without
    it, ``error_ratio`` divides by the optimum of the spoiled graph itself, which a bent map can beat.
    """
    if repeat < 1:
        raise ValueError(f"repeat must be at least 1, got {repeat}")
    path = Path(path)
    batches = encoded_stream(path, cfg)
    out: dict = {"benchmark": "pgo", "dataset": path.name}

    decoded = decoded_stream(batches) if baseline else None
    passes: list[Pass] = []
    for i in range(repeat):
        backend, summary, p = _pass(batches, decoded, cfg, run_dir if i == repeat - 1 else None, progress)
        passes.append(p)

    robot = backend.keys.robots[0]
    key_of = lambda i: backend.keys.pose(robot, i)  # noqa: E731
    records = backend.core.measured_records()  # the objective of final_error: no damping priors
    estimate = backend.core.estimate()
    final_error = backend.core.measured_error(estimate)
    graph = read_pose_graph(path, cfg.graph.planar_lift_scale)
    odo = odometry_values(graph, key_of)
    rc = cfg.refinement
    # Every start the backend's multi-start has, the file's vertices as the front-end's guesses; "odometry" is
    # LM from the chain composed in streaming order (the estimate start of the backend's refine).
    guesses = vertex_values(graph, key_of) if len(graph.vertices) == len(graph.pose_ids) else None
    batch = refine(
        records, odo, Initialization.BEST, rc.max_iterations, rc.relative_error_tol, Starts(records, guesses)
    )
    attempts = {("odometry" if n == Initialization.ESTIMATE.value else n): a for n, a in batch.attempts.items()}
    batch_error = batch.final_error if batch.values is not None else float("nan")
    best_name = "odometry" if batch.initialization == Initialization.ESTIMATE.value else batch.initialization
    factors = file_factors(graph, key_of)
    file_err = file_error(factors, graph, estimate)
    loops_in_file = len(graph.edges) - (len(graph.pose_ids) - 1)
    loops_kept = sum(1 for r in records if r.kind is FactorKind.LOOP)

    # The median pass: by overhead ratio with a baseline, else by total (upper median for even counts).
    order = sorted(range(repeat), key=lambda i: passes[i].ratio if baseline else passes[i].total_s)
    mid = passes[order[repeat // 2]]
    out.update(
        poses=summary["poses"],
        factors=summary["factors"],
        final_error=final_error,
        batch_error=batch_error,
        batch_init=best_name,
        batch_attempts=attempts,
        error_ratio=final_error / batch_error if batch_error > 0 else float("nan"),
        file_error=file_err,
        file_error_at_vertices=file_error(factors, graph, guesses) if guesses is not None else float("nan"),
        loops_in_file=loops_in_file,
        loops_kept=loops_kept,
        final_starts=summary.get("final_attempts", {}),
        p50_update_ms=summary["p50_update_ms"],
        p99_update_ms=summary["p99_update_ms"],
        max_update_ms=summary["max_update_ms"],
        stream_s=mid.stream_s,
        final_refinement_s=mid.close_s,
        total_s=mid.total_s,
        repeat=repeat,
        refinements=summary["refinements_applied"],
        refinements_started=summary["refinements_started"],
        recoveries=summary["recoveries"],
        reorders=summary["reorders"],
        loop_kernel=cfg.graph.loop_kernel.value,
    )
    if repeat > 1:
        out["total_runs_s"] = [p.total_s for p in passes]
    if baseline and mid.raw_failed:
        out.update(raw_isam2_failed=mid.raw_failed, baseline_timing="lockstep")
    elif baseline:
        out.update(
            raw_isam2_error=mid.raw_error,
            raw_isam2_total_s=mid.raw_s,
            overhead_ratio=mid.ratio,
            stream_overhead_ratio=mid.stream_s / mid.raw_s,
            baseline_timing="lockstep",
        )
        if repeat > 1:
            out["raw_isam2_runs_s"] = [p.raw_s for p in passes]
            out["overhead_ratio_runs"] = [p.ratio for p in passes]
    if best_known is not None:
        out.update(best_known_error=best_known, best_error_ratio=file_err / best_known)
    if clean is not None:
        from benchmarks.robust import Scorer

        scorer = Scorer(read_pose_graph(clean, cfg.graph.planar_lift_scale), lambda i: backend.keys.pose(robot, i))
        s = scorer(estimate)
        out.update(
            clean_dataset=Path(clean).name,
            clean_error_ratio=s.error_ratio,
            clean_ate_rmse_m=s.ate_rmse_m,
            clean_optimum_error=scorer.optimum_error,
        )
    if run_dir is not None:
        out["run_dir"] = str(run_dir)
    return out
