"""Place recognition, RANSAC and the rejection layers on the simulator's KITTI robot (real trajectory)."""

import gtsam
import numpy as np

from benchmarks.loops import ate_m, batch_solve, loop_record
from factors.records import FactorKind
from frontends.sim import SimConfig, Simulator, TrajectoryFormat, read_trajectory
from msn_backend.backend import Backend
from msn_backend.config import GraphConfig, LoopConfig
from msn_backend.inspect import summarize
from msn_backend.loops.closer import LoopSource, LoopStatus
from msn_backend.loops.verify import FeatureSet, VerifyMethod, verify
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


def test_verified_loop_covariances_are_calibrated_and_the_kernel_spares_true_loops():
    """On KITTI 00's true revisits (depth noise grows with range), the verifier's covariance must describe its
    error: NEES ~1 per DoF in total and about each axis. And the default robust kernel, which bounds the norm
    of the whole whitened 6-DoF error, must leave nearly every true loop at full weight (the 1-D Huber
    constant 1.345 down-weighted ~95% of them and pulled KITTI 00's ATE 4% above GNC's)."""
    T = read_trajectory(data_file("trajectories/kitti_odometry_gt/00.txt"), TrajectoryFormat.KITTI)
    sim = Simulator(T, SimConfig(outliers=0.0, seed=0))
    cfg = LoopConfig()

    def features(k: int) -> FeatureSet:
        o = sim.observations[k]
        return FeatureSet(o.keypoints, o.descriptors, o.points_cam, np.ones(len(o.landmark_ids), bool), sim.intrinsics)

    d2, z = [], []
    for r in sim.true_revisits[::2]:
        v = verify(features(r.query_id), features(r.match_id), cfg, seed=r.query_id)
        assert v.accepted and v.method is VerifyMethod.RIGID_3D3D, v.reason
        gt = gtsam.Pose3(sim.gt_T_query_match(r.query_id, r.match_id))
        xi = gtsam.Pose3.Logmap(gt.between(gtsam.Pose3(v.T_query_match)))
        d2.append(float(xi @ np.linalg.solve(v.covariance, xi)))
        z.append(xi / np.sqrt(np.diag(v.covariance)))
    d2 = np.asarray(d2)
    nees = float(d2.mean()) / 6
    axis_var = np.var(z, axis=0)
    beyond = float(np.mean(np.sqrt(d2) > GraphConfig().loop_kernel_param))
    print(f"{len(d2)} loops: NEES {nees:.2f}/DoF, per-axis {np.round(axis_var, 2)}, {beyond:.1%} beyond the kernel")
    assert len(d2) >= 150
    assert 0.8 < nees < 1.25, nees  # a 2x overconfident covariance would read ~2
    assert np.all((axis_var > 0.6) & (axis_var < 1.6)), axis_var
    assert beyond <= 0.05, beyond
