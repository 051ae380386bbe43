import gtsam
import numpy as np
import pytest

from benchmarks.pgo import encoded_stream, feed
from factors.builders import between_record, graph_from_records, msg_from_pose3, prior_record
from factors.records import FactorKind, RobustKernelKind
from msn_backend.backend import Backend
from msn_backend.graph.core import GraphCore
from tests.conftest import data_file

COV = np.diag([1e-2] * 3 + [1e-1] * 3)


def poses_of(values: gtsam.Values) -> np.ndarray:
    return gtsam.utilities.extractPose3(values)


def chain_records(n: int, step=(1.0, 0.0, 0.0)):
    recs = [prior_record(0, 0, msg_from_pose3(gtsam.Pose3()), np.eye(6) * 1e-12)]
    values = {0: gtsam.Pose3()}
    T = gtsam.Pose3(gtsam.Rot3.Yaw(0.1), np.array(step))
    for i in range(1, n):
        recs.append(between_record(i, FactorKind.ODOMETRY, i - 1, i, msg_from_pose3(T), COV))
        values[i] = values[i - 1].compose(T)
    return recs, values


def moved_between(before: gtsam.Values, after: gtsam.Values, tol: float) -> set[int]:
    return {k for k in before.keys() if np.abs(before.atPose3(k).matrix() - after.atPose3(k).matrix()).max() > tol}


@pytest.mark.parametrize(("poll_every", "settle"), [(1, False), (3, False), (3, True)])
def test_changes_cover_every_moved_estimate(cfg, poll_every, settle):
    """With ``settle``, the back-substitution runs after every update, as serve does when idle: what it moves
    between two calls of ``changes`` must still be reported."""
    recs, values = chain_records(30)
    core = GraphCore(cfg.graph)
    core.update(recs[:2], {0: values[0], 1: values[1]})
    first = core.changes()
    assert first.new == [0, 1] and first.moved == []
    before = core.estimate()
    for i in range(2, 30):
        new = [recs[i]]
        if i % 7 == 0:  # a loop closure that disagrees with odometry moves many poses
            wrong = gtsam.Pose3(gtsam.Rot3(), np.array([0.5, 0.3, 0.0])).compose(values[i].between(values[0]))
            new.append(between_record(100 + i, FactorKind.LOOP, i, 0, msg_from_pose3(wrong), COV))
        core.update(new, {i: core.pose(i - 1).compose(values[i - 1].between(values[i]))})
        if settle:
            core.settle()
        if i % poll_every:
            continue
        changes = core.changes()
        moved = moved_between(before, core.estimate(), cfg.graph.change_tolerance)
        assert moved <= set(changes.moved), f"update {i} missed {moved - set(changes.moved)}"
        assert i in changes.new and not set(changes.new) & set(before.keys())
        assert set(changes.moved) <= set(before.keys())
        if i % 7 == 0 and poll_every == 1:
            assert len(changes.moved) > i // 2
        before = core.estimate()


def test_estimate_of_a_new_pose_from_its_marginal_equals_back_substitution(cfg):
    """``pose`` of a key the last update added skips iSAM2's back-substitution: it must agree with it also after
    loops that move the new pose, relinearization steps, extra iterations and rebuilds, which all move the
    linearization point it starts from."""
    recs, values = chain_records(40)
    core = GraphCore(cfg.graph)
    core.update(recs[:2], {0: values[0], 1: values[1]})
    for i in range(2, 40):
        new = [recs[i]]
        loop = i % 5 == 0
        if loop:  # pulls the new pose by metres: its marginal mean is far from zero
            wrong = gtsam.Pose3(gtsam.Rot3.Yaw(0.3), np.array([2.0, -1.0, 0.0])).compose(values[i].between(values[0]))
            new.append(between_record(100 + i, FactorKind.LOOP, i, 0, msg_from_pose3(wrong), COV))
        core.update(new, {i: core.pose(i - 1).compose(values[i - 1].between(values[i]))})
        if loop and i % 10 == 0:
            core.iterate()
        elif loop:
            core.rebuild()
        elif i % 3 == 0:
            core.settle()  # the back-substitution done ahead leaves the marginal where it was
        exact = core.estimate()
        assert core.pose(i).equals(exact.atPose3(i), 1e-9), f"update {i}"
        assert core.pose(i - 1).equals(exact.atPose3(i - 1), 1e-9)


def test_a_rebuild_keeps_the_newest_keys_at_the_root(cfg):
    """After a rebuild (a refinement, a recovery), the next pose attaches to the newest one: an update should
    re-eliminate the top of the tree only, as it would have before the rebuild, not a path through the map."""
    n = 300
    recs, values = chain_records(n + 1)
    rng = np.random.default_rng(0)
    loops = []
    for i in range(40, n, 10):  # loops to older poses make the tree bushy
        j = int(rng.integers(0, i - 20))
        T = values[i].between(values[j])
        loops.append(between_record(1000 + i, FactorKind.LOOP, i, j, msg_from_pose3(T), COV))
    core = GraphCore(cfg.graph)
    core.update(recs[:n] + loops, {k: values[k] for k in range(n)})
    core.rebuild()
    result = core.update([recs[n]], {n: core.pose(n - 1).compose(values[n - 1].between(values[n]))})
    assert 0 < result.reeliminated <= 12, result.reeliminated


def test_reorders_change_the_ordering_not_the_solution(cfg):
    path = data_file("posegraphs/smallGrid3D/smallGrid3D.g2o")
    cfg.loops.trust_frontend_loops = True  # every loop of the file in the live graph: the stream reorders need
    errors, reorders = [], []
    for factor in (0.0, 0.5):
        cfg.graph.isam2.reorder_factor = factor
        backend = Backend.create(cfg, None, workers=False)
        feed(backend, encoded_stream(path, cfg))
        errors.append(backend.core.error())
        reorders.append(backend.core.reorders)
    assert reorders[0] == 0 and reorders[1] >= 3
    # A rebuild relinearizes everything at the current estimate: the live estimate is no worse for it.
    assert errors[1] <= errors[0] * (1 + 1e-3)


def test_changes_after_reseed_report_what_moved(cfg):
    recs, values = chain_records(10)
    core = GraphCore(cfg.graph)
    core.update(recs, values)
    core.changes()
    shifted = gtsam.Values()
    for k in range(10):
        shifted.insert(k, core.pose(k).compose(gtsam.Pose3(gtsam.Rot3(), np.array([0.0, 0.0, 0.01 * k]))))
    before = core.estimate()
    core.reseed(shifted)
    changes = core.changes()
    assert moved_between(before, core.estimate(), cfg.graph.change_tolerance) <= set(changes.moved)
    assert changes.new == []
    assert core.changes().moved == []  # nothing moved since


def test_graph_rebuilt_from_records_equals_live(cfg):
    path = data_file("posegraphs/smallGrid3D/smallGrid3D.g2o")
    backend = Backend.create(cfg, None, workers=False)
    feed(backend, encoded_stream(path, cfg))
    live = backend.core.estimate()
    graph = graph_from_records(backend.core.records)
    assert graph.size() == len(backend.core.records)
    assert graph.error(live) == pytest.approx(backend.core.error(), rel=1e-12)
    live_error = backend.core.error()
    # A core rebuilt from the records alone, linearized where the live one is, solves the same problem:
    # one more Gauss-Newton step from the same point, so it is no worse, and rebuilding is deterministic.
    backend.core.rebuild(live)
    first = poses_of(backend.core.estimate())
    assert backend.core.error() <= live_error * (1 + 1e-9)
    np.testing.assert_allclose(first, poses_of(live), atol=0.2)
    backend.core.rebuild(live)
    np.testing.assert_array_equal(poses_of(backend.core.estimate()), first)


def test_removing_a_loop_restores_the_estimate_without_it(cfg):
    recs, values = chain_records(12)
    init = dict(values)
    clean = GraphCore(cfg.graph)
    clean.update(recs, init)
    clean.update()
    wrong = gtsam.Pose3(gtsam.Rot3.Yaw(0.4), np.array([3.0, -2.0, 0.5]))
    bad = between_record(50, FactorKind.LOOP, 11, 2, msg_from_pose3(wrong), COV * 0.1)
    core = GraphCore(cfg.graph)
    core.update(recs, init)
    core.update([bad])
    distorted = poses_of(core.estimate())
    assert np.abs(distorted - poses_of(clean.estimate())).max() > 0.1
    result = core.update(remove=[bad.id])
    assert result.removed_records == [bad.id] and bad.id not in {r.id for r in core.records}
    for _ in range(3):  # let iSAM2 relinearize what the bad loop dragged away
        core.update()
    np.testing.assert_allclose(poses_of(core.estimate()), poses_of(clean.estimate()), atol=1e-4)


def test_indeterminant_system_is_damped_not_fatal(cfg):
    core = GraphCore(cfg.graph)
    recs, values = chain_records(3)
    core.update(recs, values)
    # Keys 10 and 11 are tied to each other but to nothing that fixes them: iSAM2 cannot solve this.
    floating = between_record(9, FactorKind.LOOP, 10, 11, msg_from_pose3(gtsam.Pose3()), COV)
    result = core.update([floating], {10: gtsam.Pose3(), 11: gtsam.Pose3()})
    assert result.recoveries, "expected a recovery"
    assert any(r.kind is FactorKind.DAMPING for r in core.records)
    assert core.has_key(10) and core.has_key(11)
    assert core.recoveries >= 1
    # The graph keeps working afterwards.
    more = between_record(12, FactorKind.ODOMETRY, 2, 3, recs[1].measurement, COV)
    core.update([more], {3: core.pose(2).compose(gtsam.Pose3(gtsam.Rot3.Yaw(0.1), np.array([1.0, 0, 0])))})
    assert core.has_key(3)


def test_reseed_that_leaves_a_key_without_information_is_damped(cfg):
    """A batch point far from a robust loop zeroes its weight: the rebuild must damp, not raise."""
    core = GraphCore(cfg.graph)
    recs, values = chain_records(3)
    core.update(recs, values)
    loose = between_record(
        9, FactorKind.LOOP, 2, 10, msg_from_pose3(gtsam.Pose3()), COV, kernel=RobustKernelKind.DCS, kernel_param=1.0
    )
    core.update([loose], {10: core.pose(2)})
    seed = core.estimate()
    far = gtsam.Pose3(gtsam.Rot3(), np.array([1e8, 0.0, 0.0]))
    seed.update(10, far)
    result = core.reseed(seed)
    assert 10 in result.recoveries
    assert any(r.kind is FactorKind.DAMPING and r.keys == [10] for r in core.records)
    np.testing.assert_allclose(core.pose(10).translation(), far.translation(), rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(poses_of(core.estimate())[:3], poses_of(seed)[:3], atol=1e-6)


def test_reseed_takes_records_out_and_puts_records_in(cfg):
    """What a consistency check's verdict does: the graph after it equals one built from the new record set."""
    recs, values = chain_records(20)
    wrong = gtsam.Pose3(gtsam.Rot3(), np.array([3.0, 0.0, 0.0])).compose(values[19].between(values[2]))
    false = between_record(100, FactorKind.LOOP, 19, 2, msg_from_pose3(wrong), COV)
    true = between_record(101, FactorKind.LOOP, 18, 3, msg_from_pose3(values[18].between(values[3])), COV)
    core = GraphCore(cfg.graph)
    core.update(recs + [false], values)
    seed = gtsam.Values()
    for k, T in values.items():
        seed.insert(k, T)
    result = core.reseed(seed, remove=[100], add=[true])
    assert result.removed_records == [100] and result.added_records == [101]
    assert sorted(r.id for r in core.records) == [*range(20), 101]
    assert [r.id for r in core.removed] == [100]
    expected = gtsam.LevenbergMarquardtOptimizer(graph_from_records(recs + [true]), seed).optimize()
    assert core.error() == pytest.approx(graph_from_records(recs + [true]).error(expected), abs=1e-9)
    with pytest.raises(Exception, match="does not have"):
        core.reseed(seed, add=[between_record(102, FactorKind.LOOP, 5, 77, msg_from_pose3(gtsam.Pose3()), COV)])


def test_an_update_that_stays_indeterminant_leaves_the_graph_as_it_was(cfg, monkeypatch):
    """Recovery given up (no damping allowed here): the update raises GraphCoreError, and the graph has its old
    records, estimate and keys, and takes the next update."""
    from msn_backend.graph import core as core_module
    from msn_backend.graph.core import GraphCoreError

    core = GraphCore(cfg.graph)
    recs, values = chain_records(4)
    core.update(recs[:3], {k: values[k] for k in range(3)})
    before = poses_of(core.estimate())
    ids = [r.id for r in core.records]
    monkeypatch.setattr(core_module, "MAX_RECOVERIES_PER_UPDATE", 0)
    floating = between_record(9, FactorKind.LOOP, 10, 11, msg_from_pose3(gtsam.Pose3()), COV)
    with pytest.raises(GraphCoreError):
        core.update([floating], {10: gtsam.Pose3(), 11: gtsam.Pose3()})
    assert [r.id for r in core.records] == ids and core.keys() == [0, 1, 2]
    assert not core.has_key(10) and not core.removed
    np.testing.assert_allclose(poses_of(core.estimate()), before, atol=1e-9)
    core.update([recs[3]], {3: values[3]})
    np.testing.assert_allclose(poses_of(core.estimate()), poses_of(_values(values)), atol=1e-6)


def _values(values: dict) -> gtsam.Values:
    out = gtsam.Values()
    for k, T in values.items():
        out.insert(k, T)
    return out


def test_damping_leaves_with_the_next_reseed_once_the_graph_is_determined(cfg):
    """A recovery's damping prior is temporary: a re-seed after the keys it held are tied to the map drops it;
    a re-seed while they still float keeps it. Errors of what was measured leave it out."""
    core = GraphCore(cfg.graph)
    recs, values = chain_records(3)
    core.update(recs, values)
    floating = between_record(9, FactorKind.LOOP, 10, 11, msg_from_pose3(gtsam.Pose3()), COV)
    core.update([floating], {10: gtsam.Pose3(), 11: gtsam.Pose3()})
    assert core.damping
    core.reseed(core.estimate())
    assert core.damping, "10 and 11 still float: the damping must stay"
    measured = graph_from_records([r for r in core.records if r.kind is not FactorKind.DAMPING])
    assert core.measured_error() == pytest.approx(measured.error(core.estimate()))
    tie = between_record(12, FactorKind.ODOMETRY, 2, 10, msg_from_pose3(gtsam.Pose3()), COV)
    core.update([tie])
    result = core.reseed(core.estimate())
    assert not core.damping and not result.recoveries
    assert not any(r.kind is FactorKind.DAMPING for r in core.records)
    assert core.measured_error() == pytest.approx(core.error())


def test_joint_marginals_of_several_pairs_from_one_query_equal_each_pair_alone(cfg):
    """The gate asks one Bayes-tree query for a burst of loops; each pair's 12x12 block, in its own (newer, older)
    order, must be what asking for that pair alone gives."""
    recs, values = chain_records(60)
    loop = gtsam.Pose3(gtsam.Rot3.Yaw(0.2), np.array([0.5, 0.1, 0.0]))
    recs += [between_record(100 + i, FactorKind.LOOP, 40 + i, 5 + i, msg_from_pose3(loop), COV) for i in range(3)]
    core = GraphCore(cfg.graph)
    core.update(recs, values)
    pairs = [(59, 20), (58, 3), (12, 57), (30, 31)]
    for pair, joint in zip(pairs, core.joint_marginal_covariances(pairs), strict=True):
        np.testing.assert_allclose(joint, core.joint_marginal_covariance(*pair), rtol=1e-7, atol=1e-12)


def test_keys_stay_sorted_and_unique_when_robots_interleave(cfg):
    """iSAM2's delta is in key order, and the publisher's diff reads it by the core's sorted keys: robots whose
    ids interleave are merged into them, not appended."""
    core = GraphCore(cfg.graph)
    rng = np.random.default_rng(0)
    expected = np.zeros(0, dtype=np.uint64)
    for _ in range(200):
        new = {int(k) for k in rng.integers(0, 2**60, rng.integers(1, 5))} - set(expected.tolist())
        core._add_keys(dict.fromkeys(new, gtsam.Pose3()))
        expected = np.union1d(expected, np.array(sorted(new), dtype=np.uint64))
        assert np.array_equal(core._keys, expected)


def test_a_reseed_keeps_its_seed_as_the_estimate_where_the_undamped_step_from_it_is_worse(cfg, monkeypatch):
    """iSAM2's estimate after a re-seed is one Gauss-Newton step from the seed. On a nearly singular graph that
    step can go far from a converged seed (w20000: 20.66 -> 37,846); the seed then stays the estimate until the
    next update. iSAM2's step is made to overshoot here (a fake of the solver inside the test of the core); a
    step that improves on the seed is the estimate, as before."""
    recs, values = chain_records(20)
    recs.append(between_record(100, FactorKind.LOOP, 19, 0, msg_from_pose3(values[19].between(values[0])), COV))
    core = GraphCore(cfg.graph)
    core.update(recs, values)
    optimum = core.estimate()
    graph = core.measured_graph()
    real_rebuild, overshoot = GraphCore.rebuild, gtsam.Pose3(gtsam.Rot3.Yaw(1.0), np.array([5.0, 0.0, 0.0]))

    class Overshooting:  # iSAM2 whose step from the seed moves pose 7 far off
        def __init__(self, isam):
            self._isam = isam

        def __getattr__(self, name):
            return getattr(self._isam, name)

        def calculateEstimate(self):
            est = self._isam.calculateEstimate()
            est.update(7, est.atPose3(7).compose(overshoot))
            return est

    def rebuild(self, values=None):
        real_rebuild(self, values)
        self._isam = Overshooting(self._isam)

    monkeypatch.setattr(GraphCore, "rebuild", rebuild)
    core.reseed(optimum)
    assert core.estimate().equals(optimum, 1e-9)
    assert core.measured_error() == pytest.approx(graph.error(optimum))
    assert core.pose(7).equals(optimum.atPose3(7), 1e-9)
    monkeypatch.setattr(GraphCore, "rebuild", real_rebuild)
    nudged = gtsam.Values()
    for k in optimum.keys():
        nudged.insert(k, optimum.atPose3(k).retract(np.full(6, 1e-3)))
    core.reseed(nudged)  # the real step improves on this seed: it is the estimate
    assert core.measured_error() < graph.error(nudged)
    assert core.estimate().equals(core._isam.calculateEstimate(), 1e-12)
