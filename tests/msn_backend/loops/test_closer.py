"""The rejection layers end to end through the Backend (real GTSAM, no transport)."""

import gtsam
import msgspec
import numpy as np
import pytest

from factors.builders import msg_from_pose3
from factors.records import FactorKind
from msn_backend.backend import Backend
from msn_backend.loops.closer import LoopLayer, LoopStatus
from msn_backend.schema import EventKind, Keyframe, RelativeKind, RelativePose

ODO_SIGMA = np.array([0.002] * 3 + [0.02] * 3)
LOOP_SIGMA = np.array([0.005] * 3 + [0.05] * 3)


def circle(n=80, radius=20.0):
    """Ground truth: one lap of a circle, ending next to where it started."""
    return [
        gtsam.Pose3(gtsam.Rot3.Yaw(2 * np.pi * i / n), np.array([radius * np.sin(2 * np.pi * i / n),
                    radius * (1 - np.cos(2 * np.pi * i / n)), 0.0]))
        for i in range(n)
    ]  # fmt: skip


def noisy(T: gtsam.Pose3, sigma: np.ndarray, rng) -> gtsam.Pose3:
    return T.compose(gtsam.Pose3.Expmap(rng.normal(0.0, sigma)))


class Robot:
    def __init__(self, name="r1", seed=0):
        self.name, self.seq, self.rng = name, 0, np.random.default_rng(seed)

    def _next(self):
        self.seq += 1
        return self.seq - 1

    def keyframe(self, i, T):
        return Keyframe(source=f"fe-{self.name}", seq=self._next(), stamp_ns=i, robot=self.name, id=i,
                        T_world_cam=msg_from_pose3(T))  # fmt: skip

    def relative(self, a, b, T, sigma, kind, to_robot=""):
        return RelativePose(source=f"fe-{self.name}", seq=self._next(), stamp_ns=b, robot=self.name, kind=kind,
                            from_id=a, to_id=b, T_from_to=msg_from_pose3(T), to_robot=to_robot,
                            covariance=np.diag(sigma**2).ravel().tolist())  # fmt: skip


def stream(cfg, gt, loops, seed=0, run_dir=None, close=True, workers=False):
    """The chain pose by pose (one commit each) with loops {query index: [(match, T_query_match, sigma)]}."""
    robot = Robot(seed=seed)
    backend = Backend.create(cfg, run_dir, workers=workers)
    T = gt[0]
    backend.submit(robot.keyframe(0, T))
    backend.commit()
    for i in range(1, len(gt)):
        z = noisy(gt[i - 1].between(gt[i]), ODO_SIGMA, robot.rng)
        T = T.compose(z)
        backend.submit(robot.keyframe(i, T))
        backend.submit(robot.relative(i - 1, i, z, ODO_SIGMA, RelativeKind.ODOMETRY))
        for j, T_ij, sigma in loops.get(i, []):
            backend.submit(robot.relative(i, j, T_ij, sigma, RelativeKind.LOOP))
        backend.commit()
    if close:
        backend.close()
    return backend


def run(cfg, gt, loops, seed=0):
    """:func:`stream` with loops {query index: [(match, T_query_match)]} at ``LOOP_SIGMA``, closed at the end."""
    return stream(cfg, gt, {i: [(j, T, LOOP_SIGMA) for j, T in ls] for i, ls in loops.items()}, seed)


@pytest.fixture
def gated(cfg):
    cfg.loops.trust_frontend_loops = False
    cfg.refinement.enabled = False
    return cfg


def true_loops(gt, rng, queries=range(70, 80), offset=70):
    return {i: [(i - offset, noisy(gt[i].between(gt[i - offset]), LOOP_SIGMA, rng))] for i in queries}


def test_a_loop_50_m_wrong_is_rejected_and_the_estimate_is_unchanged(gated):
    gt = circle()
    wrong = gtsam.Pose3(gtsam.Rot3(), np.array([50.0, 0.0, 0.0])).compose(gt[75].between(gt[5]))
    with_wrong = run(gated, gt, {75: [(5, wrong)]})
    without = run(gated, gt, {})
    (lp,) = with_wrong.loops.loops
    assert lp.status is LoopStatus.REJECTED and lp.layer is LoopLayer.MAHALANOBIS
    # Refused by the odometry chain's bound (an upper bound of the relative uncertainty), before any marginal.
    assert lp.numbers["chain_d2"] > 100 and "mahalanobis_d2" not in lp.numbers
    assert not [r for r in with_wrong.core.records if r.kind is FactorKind.LOOP]
    a, b = with_wrong.core.estimate(), without.core.estimate()
    assert max(a.atPose3(k).localCoordinates(b.atPose3(k)).__abs__().max() for k in a.keys()) < 1e-9
    rejected = [e for e in with_wrong.events if e.kind is EventKind.LOOP_REJECTED]
    assert len(rejected) == 1 and rejected[0].details["layer"] == "mahalanobis"


def test_a_local_loop_over_the_gate_even_with_the_chains_uncertainty_is_refused_without_a_joint_marginal(gated):
    """Over a few keyframes the odometry chain bounds the relative uncertainty as well as the estimate does, and
    where false loops bent the estimate its joint marginal is the looser of the two (M3500 and intel with 500
    local false loops: 17 and 16 of them over the gate by the chain, under it by the joint marginal). So a local
    loop over the gate by the chain is refused at once; a longer one keeps the margin and gets its marginal."""
    from msn_backend.loops import gates
    from msn_backend.loops.closer import CHAIN_EXACT_SPAN, CHAIN_MARGIN

    gated.loops.noise_scale = False  # a fixed threshold: the chi-square quantile itself
    limit = gates.chi2_threshold(gated.loops.mahalanobis_p)
    gt = circle()
    rng = np.random.default_rng(3)
    loops = {}
    for n, i in enumerate(range(16, 80, 4)):  # wrong by 0.1-1.6 m sideways, local (6) and longer (30) alternately
        j = i - (6 if n % 2 == 0 else min(30, i))
        wrong = gtsam.Pose3(gtsam.Rot3(), np.array([0.0, 0.1 * (n + 1), 0.0])).compose(gt[i].between(gt[j]))
        loops[i] = [(j, noisy(wrong, LOOP_SIGMA, rng), LOOP_SIGMA)]
    backend = stream(gated, gt, loops)
    between = [lp for lp in backend.loops.loops if limit < lp.numbers["chain_d2"] <= CHAIN_MARGIN * limit]
    local = [lp for lp in between if abs(lp.id_from - lp.id_to) <= CHAIN_EXACT_SPAN]
    longer = [lp for lp in between if abs(lp.id_from - lp.id_to) > CHAIN_EXACT_SPAN]
    assert local and longer, sorted((abs(lp.id_from - lp.id_to), lp.numbers["chain_d2"]) for lp in backend.loops.loops)
    for lp in local:
        assert lp.status is LoopStatus.REJECTED and lp.layer is LoopLayer.MAHALANOBIS
        assert "mahalanobis_d2" not in lp.numbers and "odometry chain" in lp.reason
    assert all("mahalanobis_d2" in lp.numbers for lp in longer)


def test_a_consistent_set_of_true_loops_is_all_accepted(gated):
    gt = circle()
    backend = run(gated, gt, true_loops(gt, np.random.default_rng(5)))
    assert len(backend.loops.loops) == 10
    assert all(lp.status is LoopStatus.ACCEPTED for lp in backend.loops.loops), [
        (lp.layer, lp.reason) for lp in backend.loops.loops
    ]
    assert len([r for r in backend.core.records if r.kind is FactorKind.LOOP]) == 10


def test_false_loops_among_true_ones_are_refused_by_pcm(gated):
    gt = circle()
    rng = np.random.default_rng(6)
    loops = true_loops(gt, rng)
    # Plausible but wrong: near-identity poses between places 10-20 m apart, each wrong differently, and
    # inside the Mahalanobis gate (their covariance is inflated as a front-end that over-trusts itself
    # would not do, but a confused one might).
    for i, j in [(72, 10), (76, 14), (78, 2)]:
        loops.setdefault(i, []).append((j, gtsam.Pose3(gtsam.Rot3.Yaw(rng.normal(0, 0.05)), rng.normal(0, 1.0, 3))))
    gated.loops.mahalanobis = False
    backend = run(gated, gt, loops)
    status = {(lp.id_from, lp.id_to): lp for lp in backend.loops.loops}
    for i, j in [(72, 10), (76, 14), (78, 2)]:
        assert status[(i, j)].status is LoopStatus.REJECTED and status[(i, j)].layer is LoopLayer.PCM
    assert sum(lp.status is LoopStatus.ACCEPTED for lp in backend.loops.loops) == 10


def test_a_loop_removed_by_the_post_check_leaves_the_graph_as_if_it_never_came(gated):
    gt = circle()
    gated.loops.mahalanobis = gated.loops.pcm = False
    wrong = gtsam.Pose3(gtsam.Rot3(), np.array([50.0, 0.0, 0.0])).compose(gt[75].between(gt[5]))
    with_wrong = run(gated, gt, {75: [(5, wrong)]})
    without = run(gated, gt, {})
    (lp,) = with_wrong.loops.loops
    assert lp.status is LoopStatus.REJECTED and lp.layer is LoopLayer.POST_CHECK
    assert lp.numbers["post_mean_chi2"] > gated.loops.post_check_chi2

    def factors(b):
        return [(r.kind, r.keys, r.measurement, r.covariance) for r in b.core.records]

    assert factors(with_wrong) == factors(without)
    assert not [r for r in with_wrong.core.records if r.kind is FactorKind.LOOP]
    a, b = with_wrong.core.estimate(), without.core.estimate()
    worst = max(np.abs(a.atPose3(k).localCoordinates(b.atPose3(k))).max() for k in b.keys())
    assert worst < 1e-4
    assert with_wrong.core.error() == pytest.approx(without.core.error(), rel=1e-3, abs=1e-6)


def test_every_layer_off_accepts_what_comes(gated):
    gt = circle()
    gated.loops.mahalanobis = gated.loops.pcm = gated.loops.post_check = False
    wrong = gtsam.Pose3(gtsam.Rot3(), np.array([50.0, 0.0, 0.0])).compose(gt[75].between(gt[5]))
    backend = run(gated, gt, {75: [(5, wrong)]})
    (lp,) = backend.loops.loops
    assert lp.status is LoopStatus.ACCEPTED and lp.layer is LoopLayer.NONE


def test_inter_robot_loops_join_two_trajectories(gated):
    gt = circle()
    r1, r2 = Robot("r1", seed=1), Robot("r2", seed=2)
    backend = Backend.create(gated, None, workers=False)
    # r2 drives the same circle but starts believing it is 5 m off: its own world frame differs from r1's.
    offset = gtsam.Pose3(gtsam.Rot3.Yaw(0.3), np.array([5.0, -3.0, 0.0]))
    T1, T2 = gt[0], offset.compose(gt[0])
    backend.submit(r1.keyframe(0, T1))
    backend.submit(r2.keyframe(0, T2))
    backend.commit()
    for i in range(1, 40):
        for robot, name in ((r1, "r1"), (r2, "r2")):
            z = noisy(gt[i - 1].between(gt[i]), ODO_SIGMA, robot.rng)
            if name == "r1":
                T1 = T1.compose(z)
            else:
                T2 = T2.compose(z)
            backend.submit(robot.keyframe(i, T1 if name == "r1" else T2))
            backend.submit(robot.relative(i - 1, i, z, ODO_SIGMA, RelativeKind.ODOMETRY))
        if 30 <= i < 36:  # r2 recognises r1's places 20 keyframes back
            z = noisy(gt[i].between(gt[i - 20]), LOOP_SIGMA, r2.rng)
            backend.submit(r2.relative(i, i - 20, z, LOOP_SIGMA, RelativeKind.LOOP, to_robot="r1"))
        backend.commit()
    backend.close()
    assert [lp.status for lp in backend.loops.loops] == [LoopStatus.ACCEPTED] * 6
    assert any(e.kind is EventKind.ROBOT_JOINED and e.robot == "r2" for e in backend.events)
    est = backend.core.estimate()

    def gap(i):  # both robots drove the same circle: after joining, their i-th poses coincide up to drift
        return np.linalg.norm(est.atPose3(backend.keys.pose("r1", i)).translation() - est.atPose3(
            backend.keys.pose("r2", i)).translation())  # fmt: skip

    assert np.linalg.norm(offset.translation()) > 5.0  # where r2 started out, in r1's frame
    for i in range(30, 36):  # where the loops put r2, seen from r1's map
        T_r2 = est.atPose3(backend.keys.pose("r1", i - 20)).compose(gt[i - 20].between(gt[i]))
        assert np.linalg.norm(T_r2.translation() - est.atPose3(backend.keys.pose("r2", i)).translation()) < 0.2
    assert max(gap(i) for i in range(40)) < 1.5  # the rest, apart by the two robots' independent drift


def test_unusable_descriptors_are_rejected_before_anything_is_kept(cfg):
    from msn_backend.backend import InputRejected
    from msn_backend.schema import Array

    robot = Robot()
    backend = Backend.create(cfg, None, workers=False)
    good = msgspec.structs.replace(
        robot.keyframe(0, gtsam.Pose3()), descriptor=Array.from_numpy(np.ones(8, np.float32))
    )
    backend.submit(good)
    for i, (d, why) in enumerate([(np.zeros(8, np.float32), "non-zero"), (np.ones(9, np.float32), "dimensions")]):
        bad = msgspec.structs.replace(robot.keyframe(1 + i, gtsam.Pose3()), descriptor=Array.from_numpy(d))
        with pytest.raises(InputRejected, match=why):
            backend.submit(bad)
    backend.submit(robot.keyframe(3, gtsam.Pose3()))  # valid input after the bad one is still taken
    assert sorted(i for _, i in backend.keyframes) == [0, 3]
    assert backend.stats.rejected == 2 and backend.loops.index.size == 1


def test_a_burst_of_loops_shares_one_joint_marginal_query_and_a_failing_one_fails_alone():
    from msn_backend.loops.closer import _Joints

    class View:
        def __init__(self, fail_batches: bool):
            self.fail, self.queries = fail_batches, []

        def joint_marginal_covariances(self, pairs):
            self.queries.append(list(pairs))
            if self.fail and len(pairs) > 1:
                raise RuntimeError("Indeterminant linear system")
            return [np.eye(12) * a for a, _ in pairs]

        def joint_marginal_covariance(self, a, b):
            self.queries.append([(a, b)])
            return np.eye(12) * a

    pairs = [(10, 1), (11, 2), (12, 3)]
    view = View(fail_batches=False)
    joints = _Joints(view, pairs)
    assert [joints(*p)[0, 0] for p in pairs] == [10, 11, 12]
    assert view.queries == [pairs]  # the first loop asked for all three
    view = View(fail_batches=True)
    joints = _Joints(view, pairs)
    assert joints(11, 2)[0, 0] == 11  # the batch (11, 2), (12, 3) failed: the pair alone answers
    assert joints(12, 3)[0, 0] == 12  # and the pairs after it ask alone too
    assert view.queries == [[(11, 2), (12, 3)], [(11, 2)], [(12, 3)]]
