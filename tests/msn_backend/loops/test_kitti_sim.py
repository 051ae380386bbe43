"""Place recognition, RANSAC and the rejection layers on the simulator's KITTI robot (real trajectory)."""

import numpy as np

from factors.records import FactorKind
from frontends.sim import SimConfig, Simulator, TrajectoryFormat, read_trajectory
from msn_backend.backend import Backend
from msn_backend.bench.loops import ate_m, batch_solve, loop_record
from msn_backend.loops.closer import LoopSource, LoopStatus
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

    # Decisions happen at commits; a replay of the journal reaches the same ones and the same graph.
    again = Backend.resume(tmp_path / "run", workers=False)
    assert [(lp.status, lp.layer) for lp in again.loops.loops] == [(lp.status, lp.layer) for lp in backend.loops.loops]
    assert [r.id for r in again.core.records] == [r.id for r in backend.core.records]
    replayed = again.core.estimate()
    assert max(np.abs(replayed.atPose3(k).localCoordinates(est.atPose3(k))).max() for k in keys) < 1e-6
    again.close()
