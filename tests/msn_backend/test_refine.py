"""The multi-start refinement: every start reported, the lowest kept, a failing start never fatal."""

import os
import time
from pathlib import Path

import gtsam
import numpy as np
import pytest

from benchmarks import pgo
from benchmarks.pgo import encoded_stream, feed
from factors.builders import pose_rows, prior_record
from factors.covariance import isotropic
from factors.records import FactorKind, FactorRecord
from msn_backend.backend import Backend
from msn_backend.config import Initialization
from msn_backend.graph.refine import RefinementWorker, Starts, arrays_to_values, refine, tree_values
from msn_backend.schema import Pose
from tests.conftest import data_file

SMALL_GRID = "posegraphs/smallGrid3D/smallGrid3D.g2o"


def _between(rid: int, a: int, b: int, x: float, sigma: float, kind=FactorKind.ODOMETRY) -> FactorRecord:
    cov = np.diag([sigma**2] * 6).ravel().tolist()
    return FactorRecord(rid, kind, [a, b], Pose(t=[x, 0.0, 0.0], q=[0.0, 0.0, 0.0, 1.0]), cov)


def _attempt_errors(attempts: dict[str, str]) -> dict[str, float]:
    return {n: float(a.split()[0]) for n, a in attempts.items() if not a.startswith(("failed", "skipped"))}


def _streamed(cfg, path: str) -> Backend:
    cfg.refinement.enabled = False
    backend = Backend.create(cfg, None, workers=False)
    feed(backend, encoded_stream(data_file(path), cfg))
    return backend


def test_multi_start_keeps_the_lowest_error_and_reports_every_start(cfg):
    backend = _streamed(cfg, SMALL_GRID)
    records = backend.core.measured_records()
    keys, rows = pose_rows(backend.core.estimate())
    rng = np.random.default_rng(3)
    q = rng.normal(size=(len(keys), 4))  # every rotation scrambled: LM from here ends in a poor local minimum
    rows[:, 3:] = q / np.linalg.norm(q, axis=1, keepdims=True)
    scrambled = arrays_to_values(keys, rows)
    guesses = backend.guesses(backend.core.estimate())
    out = refine(records, scrambled, Initialization.BEST, 100, 1e-9, Starts(records, guesses))
    errors = _attempt_errors(out.attempts)
    assert set(out.attempts) == {"estimate", "chordal", "tree", "guess"}
    assert out.final_error == pytest.approx(min(errors.values()), rel=1e-8)
    assert out.initialization == min(errors, key=errors.get)
    assert errors["estimate"] > 1.01 * out.final_error  # the start it was given lost: the multi-start mattered
    alone = refine(records, scrambled, Initialization.ESTIMATE, 100, 1e-9)
    assert alone.final_error == pytest.approx(errors["estimate"], rel=1e-6)


def test_a_graph_whose_chordal_start_throws_still_refines():
    """Chordal initialization throws on a component without a prior; LM (damped) does not need one."""
    cov = isotropic(1e-6, 1e-6)
    records = [prior_record(0, 0, Pose(t=[0.0, 0.0, 0.0], q=[0.0, 0.0, 0.0, 1.0]), cov)]
    records += [_between(1, 0, 1, 1.0, 0.1), _between(2, 1, 2, 1.0, 0.1), _between(3, 10, 11, 1.0, 0.1)]
    initial = gtsam.Values()
    for k, x in [(0, 0.0), (1, 1.3), (2, 1.7), (10, 5.0), (11, 5.2)]:
        initial.insert(k, gtsam.Pose3(gtsam.Rot3(), [x, 0.0, 0.0]))
    out = refine(records, initial, Initialization.BEST, 100, 1e-9)
    assert out.attempts["chordal"].startswith("failed")
    assert out.values is not None and out.error == ""
    assert out.final_error < 1e-6 < out.initial_error


def test_the_tree_start_prefers_consecutive_ids_over_a_tighter_loop():
    """A well-conditioned but wrong loop 0 -> 2 must not place pose 2; the odometry 0 -> 1 -> 2 does."""
    records = [_between(0, 0, 1, 1.0, 0.5), _between(1, 1, 2, 1.0, 0.5), _between(2, 0, 2, 7.0, 0.01, FactorKind.LOOP)]
    seeds = gtsam.Values()
    seeds.insert(0, gtsam.Pose3())
    values = tree_values(records, seeds, gtsam.Values())
    assert values.atPose3(2).x() == pytest.approx(2.0)


def _relabelled(tmp_path, seed: int = 0):
    """smallGrid3D with its ids shuffled: poses are listed before their predecessors, nothing chains i -> i+1."""
    lines = data_file(SMALL_GRID).read_text().splitlines()
    ids = sorted({int(t) for line in lines if line.startswith("VERTEX") for t in line.split()[1:2]})
    perm = dict(zip(ids, np.random.default_rng(seed).permutation(len(ids)).tolist(), strict=True))
    out = []
    for line in lines:
        t = line.split()
        if t and t[0].startswith("VERTEX"):
            t[1] = str(perm[int(t[1])])
        elif t and t[0].startswith("EDGE"):
            t[1], t[2] = str(perm[int(t[1])]), str(perm[int(t[2])])
        out.append(" ".join(t))
    path = tmp_path / "shuffled.g2o"
    path.write_text("\n".join(out) + "\n")
    return path


def test_a_file_listing_poses_before_their_predecessors_refines_to_its_optimum(cfg, tmp_path):
    path = _relabelled(tmp_path)
    graph, initial = gtsam.readG2o(str(path), True)
    graph.add(gtsam.PriorFactorPose3(0, initial.atPose3(0), gtsam.noiseModel.Isotropic.Sigma(6, 1e-6)))
    params = gtsam.LevenbergMarquardtParams()
    params.setRelativeErrorTol(1e-12)
    best = min(
        graph.error(gtsam.LevenbergMarquardtOptimizer(graph, start, params).optimize())
        for start in (initial, gtsam.InitializePose3.initialize(graph))
    )
    result = pgo.run(path, cfg, baseline=False)
    assert result["loops_kept"] == result["loops_in_file"]
    assert result["file_error"] <= 1.001 * best
    assert set(result["final_starts"]) == {"estimate", "chordal", "tree", "guess"}


@pytest.mark.parametrize(("path", "is_3d"), [(SMALL_GRID, True), ("posegraphs/intel/intel.g2o", False)])
def test_file_error_is_gtsams_error_on_the_file(path, is_3d):
    """The figure the literature reports: GTSAM's own reading of the file, planar files in SE(2)."""
    from frontends.posegraph import read_pose_graph

    graph = read_pose_graph(data_file(path))
    factors = pgo.file_factors(graph, lambda i: i)
    values = pgo.vertex_values(graph, lambda i: i)
    reference, vertices = gtsam.readG2o(str(data_file(path)), is_3d)
    assert pgo.file_error(factors, graph, values) == pytest.approx(reference.error(vertices), rel=1e-9)


def test_a_background_refinement_after_a_large_loop_event_tries_every_start(cfg):
    cfg.loops.trust_frontend_loops = True  # a plain refinement: no loop waits for a consistency check
    cfg.refinement.large_loop_event = 5
    backend = Backend.create(cfg, None)
    try:
        backend.wait_ready()
        feed(backend, encoded_stream(data_file(SMALL_GRID), cfg))
        if backend._worker.busy:
            backend._handle_reply(backend._worker.poll(timeout=None))
        backend.stats.loops_since_refinement = 5
        backend._start_refinement()
        backend._handle_reply(backend._worker.poll(timeout=None))
        last = [e for e in backend.events if e.kind.value == "refinement" and "batch_final_error" in e.details][-1]
    finally:
        backend.close()
    assert {"estimate", "chordal", "tree", "guess"} <= set(last.details)


def test_the_worker_yields_the_cpu_to_the_graph_node(cfg):
    """Its batch solves run at a lower priority than the process that serves intake and acks."""
    cfg.refinement.worker_nice = 7
    worker = RefinementWorker(cfg.refinement)
    try:
        worker.wait_ready()
        stat = Path(f"/proc/{worker._proc.pid}/stat").read_text()
        nice = int(stat.rsplit(")", 1)[1].split()[16])  # field 19 of proc(5)
        assert nice == min(19, os.getpriority(os.PRIO_PROCESS, 0) + 7)
    finally:
        worker.close()


def test_the_summary_says_how_long_the_chores_beside_the_updates_blocked(cfg):
    """Requests to the worker and its replies are timed where the graph node does them (housekeeping), and so is
    the rest of its work beside the updates."""
    cfg.loops.trust_frontend_loops = True
    backend = Backend.create(cfg, None)
    try:
        backend.wait_ready()
        feed(backend, encoded_stream(data_file(SMALL_GRID), cfg))
        backend.housekeeping()  # starts one if none is in flight
        while backend._worker.busy:
            time.sleep(0.05)
            backend.housekeeping()
        backend.settle()  # what the service does beside the updates: back-substitution, publishing what moved
        changes = backend.moved()
        backend.estimates(changes.version, changes.moved + changes.new)
        chores = backend.summary()["chores"]
    finally:
        backend.close()
    assert chores["refinement_request"]["count"] >= 1 and chores["refinement_reply"]["count"] >= 1
    assert {"back_substitution", "moved", "estimates"} <= set(chores), chores
    for c in chores.values():
        assert 0 < c["max_ms"] <= 1e3 * c["total_s"] + 1e-9


def test_the_guess_start_is_each_robots_own_poses_moved_onto_the_estimate(cfg):
    """The vectorized rows are, keyframe by keyframe, what one Pose3 each gives: a robot's ``T_world_cam``
    moved by the rigid motion that takes its first keyframe onto the estimate (each robot has its own world)."""
    from benchmarks.load import robot_steps
    from factors.builders import pose3_from_array, pose3_from_msg

    cfg.refinement.enabled = False
    backend = Backend.create(cfg, None, workers=False)

    def stamper(robot: str):
        seqs = iter(range(10**6))
        return lambda cls, **f: cls(robot=robot, source=f"load-{robot}", seq=next(seqs), **f)

    robots = {"a": robot_steps(1, stamper("a")), "b": robot_steps(2, stamper("b"))}
    for _ in range(115):  # past the first lap: loops join the two ends of each robot's lap
        for steps in robots.values():
            for m in next(steps):
                backend.submit(m)
        backend.commit()
    estimate = backend.core.estimate()
    keys, rows = backend.guess_rows(estimate)
    assert len(keys) == 230 and rows.shape == (230, 7)
    row_of = dict(zip(keys, rows, strict=True))
    for robot in robots:
        mine = [kf for kf in backend.keyframes.values() if kf.robot == robot]
        T_first = estimate.atPose3(mine[0].key)
        T_world_guess = T_first.compose(pose3_from_msg(mine[0].T_world_cam).inverse())
        assert pose3_from_array(row_of[mine[0].key]).equals(T_first, 1e-9)
        for kf in mine:
            expected = T_world_guess.compose(pose3_from_msg(kf.T_world_cam))
            assert pose3_from_array(row_of[kf.key]).equals(expected, 1e-9), kf.id
    assert backend.guesses(estimate).size() == 230
    backend.close()


def test_a_planar_graph_streams_without_recoveries(cfg):
    """KITTI 05's 2D graph. With a fixed 1e-4 sigma out of the plane beside its loose odometry, iSAM2's Cholesky
    failed 448 times while it streamed (each a damping prior and a rebuild), and a bare iSAM2 stopped at update
    807; out-of-plane sigmas that follow the in-plane ones keep the factorization well conditioned."""
    result = pgo.run(data_file("posegraphs/kitti_05_2d/kitti_05.g2o"), cfg)
    assert result["recoveries"] == 0
    assert "raw_isam2_failed" not in result
    assert result["error_ratio"] <= 1.0 + 1e-6


def test_a_winning_start_cut_at_the_budget_runs_on_to_convergence(cfg, monkeypatch):
    """Its values re-seed the live graph, whose estimate is one Gauss-Newton step from them: from a solve cut
    short that step can go far (w20000's tree start, cut at 340.5, re-seeded to an estimate at 57,977)."""
    from msn_backend.graph import refine as refine_module

    backend = _streamed(cfg, SMALL_GRID)
    records = backend.core.measured_records()
    keys, rows = pose_rows(backend.core.estimate())
    q = np.random.default_rng(3).normal(size=(len(keys), 4))  # LM from here ends in a poor local minimum
    rows[:, 3:] = q / np.linalg.norm(q, axis=1, keepdims=True)
    scrambled = arrays_to_values(keys, rows)
    best = refine(records, scrambled, Initialization.BEST, 100, 1e-9, Starts(records)).final_error
    real = refine_module._lm

    def lm(graph, initial, max_iterations, rel_tol, deadline=float("inf")):
        if deadline < float("inf"):  # a start under the budget: the budget runs out after one iteration
            values, n, _ = real(graph, initial, 1, rel_tol)
            return values, n, True
        return real(graph, initial, max_iterations, rel_tol)

    monkeypatch.setattr(refine_module, "_lm", lm)
    out = refine(records, scrambled, Initialization.BEST, 100, 1e-9, Starts(records, budget_s=60.0))
    assert "cut at the budget" in out.attempts[out.initialization], out.attempts
    assert "more iterations past it" in out.attempts[out.initialization]
    assert out.final_error == pytest.approx(best, rel=1e-6)
