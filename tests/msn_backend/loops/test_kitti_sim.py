"""Place recognition, RANSAC and the rejection layers on the simulator's KITTI robot (real trajectory)."""

import numpy as np

from factors.records import FactorKind
from frontends.sim import SimConfig, Simulator, TrajectoryFormat, read_trajectory
from msn_backend.backend import Backend
from msn_backend.bench.loops import ate_m, batch_solve, loop_record
from msn_backend.inspect import summarize
from msn_backend.loops.closer import LoopSource, LoopStatus
from msn_backend.schema import LoopCandidate
from tests.conftest import data_file


def test_kitti_05_slice_with_half_false_candidates(cfg, tmp_path):
    T = read_trajectory(data_file("trajectories/kitti_odometry_gt/05.txt"), TrajectoryFormat.KITTI)[:1600]
    sim = Simulator(T, SimConfig(outliers=0.5, seed=3))
    cfg.loops.trust_frontend_loops = False
    cfg.refinement.enabled = False
    backend = Backend.create(cfg, tmp_path / "run", workers=False)
    batches = sim.batches()
    for batch in batches:
        for msg in batch:
            backend.submit(msg)
        backend.commit()
    backend.close()

    measured = [lp for lp in backend.loops.loops if lp.T_from_to is not None]
    truth = [sim.is_true_loop(lp.id_from, lp.id_to, lp.T_from_to.matrix()) for lp in measured]
    accepted = [lp.status is LoopStatus.ACCEPTED for lp in measured]
    assert sum(truth) >= 50 and len(truth) - sum(truth) >= 20  # both kinds reached the rejection layers
    assert {lp.source for lp in measured} == {LoopSource.PLACE_RECOGNITION, LoopSource.FRONTEND}
    true_accepted = sum(a and t for a, t in zip(accepted, truth, strict=True))
    assert true_accepted / sum(accepted) >= 0.99
    assert true_accepted / sum(truth) >= 0.9

    keys = [backend.keys.pose("robot", b[0].id) for b in batches]
    est = backend.core.estimate()
    ours = ate_m(sim.gt_T_world_cam, np.stack([est.atPose3(k).matrix() for k in keys]))
    assert ours < ate_m(sim.gt_T_world_cam, sim.odom_T_world_cam)
    base = [r for r in backend.core.records if r.kind is not FactorKind.LOOP]
    true_loops = [loop_record(10**6 + i, lp, cfg) for i, (lp, t) in enumerate(zip(measured, truth, strict=True)) if t]
    oracle = batch_solve(base + true_loops, est)
    assert ours <= 1.10 * ate_m(sim.gt_T_world_cam, np.stack([oracle.atPose3(k).matrix() for k in keys]))

    assert summarize(tmp_path / "run")["loop_decisions"]["accepted"] == sum(accepted)  # kept for inspection

    # Decisions happen at commits; a replay of the journal reaches the same ones and the same graph.
    again = Backend.resume(tmp_path / "run", workers=False)
    assert [(lp.status, lp.layer) for lp in again.loops.loops] == [(lp.status, lp.layer) for lp in backend.loops.loops]
    assert [r.id for r in again.core.records] == [r.id for r in backend.core.records]
    replayed = again.core.estimate()
    assert max(np.abs(replayed.atPose3(k).localCoordinates(est.atPose3(k))).max() for k in keys) < 1e-6
    again.close()


def test_a_front_end_loop_candidate_is_verified_by_the_backend(cfg):
    """A LoopCandidate names two keyframes; the backend's RANSAC on their features supplies the pose."""
    T = read_trajectory(data_file("trajectories/kitti_odometry_gt/05.txt"), TrajectoryFormat.KITTI)[:1600]
    sim = Simulator(T, SimConfig(outliers=0.0, seed=1))
    cfg.refinement.enabled = False
    cfg.loops.tau_co = 1.01  # place recognition finds nothing: only the front-end's candidates count
    revisit = sim.true_revisits[0]
    backend = Backend.create(cfg, None, workers=False)
    batches = sim.batches()
    for batch in batches:
        for msg in batch:
            backend.submit(msg)
        if batch[0].id == revisit.query_id:
            kf = batch[0]
            for match_id in (revisit.match_id - 1, revisit.match_id, revisit.match_id + 1):  # a group for PCM
                backend.submit(
                    LoopCandidate(
                        source="detector",
                        seq=match_id - revisit.match_id + 1,
                        stamp_ns=kf.stamp_ns,
                        robot=kf.robot,
                        query_id=kf.id,
                        match_id=match_id,
                        score=0.9,
                    )  # fmt: skip
                )
        backend.commit()
    backend.close()
    loops = backend.loops.loops
    assert [lp.source for lp in loops] == [LoopSource.CANDIDATE] * 3
    for lp in loops:
        assert lp.numbers["inliers"] >= cfg.loops.min_inliers
        assert sim.is_true_loop(lp.id_from, lp.id_to, lp.T_from_to.matrix())
        assert lp.status is LoopStatus.ACCEPTED, lp.reason
