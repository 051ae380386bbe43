"""False loops that must not bend the map, end to end through the Backend (real GTSAM, no transport).

Each test is one cause the robust-SLAM benchmark found: the gate's joint covariance, the direction a loop is
written in, PCM's window, consistent groups of false loops, and a false loop that got in and must be taken out.
"""

import gtsam
import msgspec
import numpy as np
import pytest

from benchmarks import robust
from factors.records import FactorKind
from msn_backend.backend import Backend
from msn_backend.loops import gates
from msn_backend.loops.closer import LoopLayer, LoopStatus
from msn_backend.schema import EventKind, RelativeKind
from tests.conftest import data_file
from tests.msn_backend.loops.test_closer import LOOP_SIGMA, ODO_SIGMA, Robot, circle, noisy, stream


def status_of(backend):
    return {(lp.id_from, lp.id_to): lp for lp in backend.loops.loops}


def max_gap(a: gtsam.Values, b: gtsam.Values) -> float:
    return max(np.linalg.norm(a.atPose3(k).translation() - b.atPose3(k).translation()) for k in b.keys())


def assert_resumes_the_same(run, backend, st) -> None:
    """The journal replays the session: the resumed one has the same loop decisions, records and estimate."""
    resumed = Backend.resume(run, workers=False)
    try:
        assert {k: (v.status, v.layer) for k, v in status_of(resumed).items()} == {
            k: (v.status, v.layer) for k, v in st.items()
        }
        rec = lambda b: sorted((r.kind, tuple(r.keys)) for r in b.core.records)  # noqa: E731
        assert rec(resumed) == rec(backend)
        assert max_gap(resumed.core.estimate(), backend.core.estimate()) < 1e-6
    finally:
        resumed.close()


def true_loops(gt, rng, queries, offset):
    return {i: [(i - offset, noisy(gt[i].between(gt[i - offset]), LOOP_SIGMA, rng), LOOP_SIGMA)] for i in queries}


@pytest.fixture
def gated(cfg):
    cfg.refinement.min_interval_s = 0.0
    return cfg


def test_every_loop_is_gated_by_default(cfg):
    assert cfg.loops.trust_frontend_loops is False
    gt = circle()
    wrong = gtsam.Pose3(gtsam.Rot3(), np.array([50.0, 0.0, 0.0])).compose(gt[75].between(gt[5]))
    backend = stream(cfg, gt, {75: [(5, wrong, LOOP_SIGMA)]})
    (lp,) = backend.loops.loops
    assert lp.status is LoopStatus.REJECTED
    assert not [r for r in backend.core.records if r.kind is FactorKind.LOOP]


def test_the_gate_uses_the_joint_marginal_of_the_two_poses(gated):
    """A lap closed by true loops, then a loop 1 m off between two poses the lap's loops tie together: along the
    odometry alone the 1 m is within their uncertainty (the chain's bound lets it pass), with the loops it is
    not; and their marginals added as if independent would overstate what is left."""
    gated.refinement.enabled = False  # the true loops go into the live graph at once (nothing held)
    gt = circle(n=80)
    rng = np.random.default_rng(4)
    loops = true_loops(gt, rng, range(70, 79), offset=70)
    off = gtsam.Pose3(gtsam.Rot3(), np.array([1.0, 0.0, 0.0]))
    loops[79] = [(9, off.compose(gt[79].between(gt[9])), LOOP_SIGMA)]
    backend = stream(gated, gt, loops, close=False)
    backend.commit()  # a loop is decided at the commit after its newer keyframe entered the graph
    st = status_of(backend)
    assert all(st[(i, i - 70)].status is LoopStatus.ACCEPTED for i in range(70, 79))
    lp = st[(79, 9)]
    assert lp.status is LoopStatus.REJECTED and lp.layer is LoopLayer.MAHALANOBIS, lp.reason
    threshold = gates.chi2_threshold(gated.loops.mahalanobis_p)
    assert lp.numbers["chain_d2"] < threshold < lp.numbers["mahalanobis_d2"], lp.numbers
    ka, kb = backend.keys.pose("r1", 79), backend.keys.pose("r1", 9)
    T_est = backend.core.pose(ka).between(backend.core.pose(kb))
    joint = backend.core.joint_marginal_covariance(ka, kb)
    A = T_est.inverse().AdjointMap()
    independent = A @ joint[:6, :6] @ A.T + joint[6:, 6:]
    assert np.trace(independent) > 2 * np.trace(gates.relative_covariance(T_est, joint))
    backend.close()


def test_the_direction_an_edge_is_written_in_changes_no_decision(cfg):
    """smallGrid3D with 20 false loops, once as the file writes its edges (older -> newer), once with its loops
    reversed, once with every edge reversed: GTSAM's w10000.graph writes its odometry newer -> older, and the
    layers then had no odometry chain (PCM refused every group of loops closing a drift for want of one)."""
    path = data_file("posegraphs/smallGrid3D/smallGrid3D.g2o")
    clean = robust.read_pose_graph(path, cfg.graph.planar_lift_scale)
    spoiled = robust.with_edges(clean, clean.edges + robust.spoil(clean, robust.OutlierKind.RANDOM, 20, seed=3))
    flipped = robust.with_edges(
        spoiled, [e if robust.is_odometry(e) else robust.reversed_edge(e) for e in spoiled.edges]
    )
    backwards = robust.with_edges(spoiled, [robust.reversed_edge(e) for e in spoiled.edges])

    def decisions(graph):
        backend = Backend.create(cfg, None, workers=False)
        for batch in robust.stream(graph):
            for m in batch:
                backend.submit(m)
            backend.commit()
        backend.close()
        return {frozenset((lp.id_from, lp.id_to)): lp.status for lp in backend.loops.loops}, backend

    a, backend = decisions(spoiled)
    b, _ = decisions(flipped)
    c, _ = decisions(backwards)
    assert len(a) == 173 + 20 and a == b
    assert c == a
    false = {frozenset((e.i, e.j)) for e in spoiled.edges[len(clean.edges) :]}
    accepted = {k for k, s in a.items() if s is LoopStatus.ACCEPTED}
    assert not accepted & false
    assert len(accepted) >= 0.99 * 173  # measured: 172 of the 173 true loops


@pytest.mark.parametrize("odometry_backwards", [False, True])
def test_pcm_windows_use_the_newer_end(gated, odometry_backwards):
    """Loops written older -> newer, one per keyframe, closing a drift: judged at their older end, they aged out
    of the window before company came (the bug: refused unless three arrived together). The same with the
    odometry written newer -> older, as GTSAM's w10000.graph writes it: PCM compared no pair of loops, having no
    odometry chain between their ends."""
    gated.loops.mahalanobis = False  # every loop goes to PCM...
    gated.refinement.enabled = False  # ...and PCM decides alone (nothing is held for a consistency check)
    gt = circle()
    rng = np.random.default_rng(5)
    backend = Backend.create(gated, None, workers=False)
    robot = Robot(seed=0)
    T = gt[0]
    backend.submit(robot.keyframe(0, T))
    backend.commit()
    for i in range(1, len(gt)):
        z = noisy(gt[i - 1].between(gt[i]), ODO_SIGMA, robot.rng)
        T = T.compose(z)
        backend.submit(robot.keyframe(i, T))
        if odometry_backwards:
            z_back, cov = gates.reversed_measurement(z, np.diag(ODO_SIGMA**2))
            m = robot.relative(i, i - 1, z_back, ODO_SIGMA, RelativeKind.ODOMETRY)
            backend.submit(msgspec.structs.replace(m, covariance=cov.ravel().tolist()))
        else:
            backend.submit(robot.relative(i - 1, i, z, ODO_SIGMA, RelativeKind.ODOMETRY))
        if i >= 70:  # from the older keyframe i - 70 to the new one i
            T_old_new, cov = gates.reversed_measurement(noisy(gt[i].between(gt[i - 70]), LOOP_SIGMA, rng),
                                                        np.diag(LOOP_SIGMA**2))  # fmt: skip
            m = robot.relative(i - 70, i, T_old_new, LOOP_SIGMA, RelativeKind.LOOP)
            backend.submit(msgspec.structs.replace(m, covariance=cov.ravel().tolist()))
        backend.commit()
    backend.close()
    assert [lp.status for lp in backend.loops.loops] == [LoopStatus.ACCEPTED] * 10, [
        lp.reason for lp in backend.loops.loops
    ]


def false_group(gt, first_a, first_b, size=10, offset=None):
    """``size`` mutually consistent false loops: stretch b is claimed to lie at ``offset`` from stretch a."""
    offset = offset or gtsam.Pose3(gtsam.Rot3.Yaw(0.05), np.array([0.2, -0.1, 0.0]))
    out = {}
    for k in range(size):
        a, b = first_a + k, first_b + k
        # Claim: T_world_b = T_world_a * offset (b is next to a), consistent along both stretches.
        T_b_claimed = gt[first_a].compose(offset).compose(gt[first_b].between(gt[b]))
        T_a_b = gt[a].between(T_b_claimed)
        out.setdefault(b, []).append((a, T_a_b, LOOP_SIGMA))
    return out


def test_a_group_of_ten_consistent_false_loops_is_refused(gated):
    gt = circle(n=120, radius=30.0)
    rng = np.random.default_rng(7)
    loops = true_loops(gt, rng, range(100, 120), offset=100)  # the lap closes on its start
    for b, items in false_group(gt, first_a=20, first_b=60).items():  # stretch 60-69 claimed next to 20-29
        loops.setdefault(b, []).extend(items)
    with_false = stream(gated, gt, loops)
    without = stream(gated, gt, true_loops(gt, np.random.default_rng(7), range(100, 120), offset=100))
    st = status_of(with_false)
    group = [(b, a) for b, items in false_group(gt, 20, 60).items() for a, _, _ in items]
    assert all(st[p].status is LoopStatus.REJECTED for p in group), [(p, st[p].layer, st[p].reason) for p in group]
    assert all(st[(i, i - 100)].status is LoopStatus.ACCEPTED for i in range(100, 120))
    assert max_gap(with_false.core.estimate(), without.core.estimate()) < 1e-3


def drifting_lap(cfg, run_dir, look_alike: bool) -> Backend:
    """A lap whose odometry has a yaw bias (about 3 m of drift), closed by 19 true loops onto its start; with
    ``look_alike``, pose 100 first claims to be where the drifted map has pose 5 (what the robot believes)."""
    gt = circle(n=120, radius=30.0)
    bias = gtsam.Pose3.Expmap(np.array([0.0, 0.0, 0.004, 0.0, 0.0, 0.0]))
    robot = Robot(seed=8)
    backend = Backend.create(cfg, run_dir, workers=False)
    T = gt[0]
    dead_reckoned = [T]
    backend.submit(robot.keyframe(0, T))
    backend.commit()
    rng = np.random.default_rng(8)
    for i in range(1, len(gt)):
        z = noisy(gt[i - 1].between(gt[i]), ODO_SIGMA, robot.rng).compose(bias)
        T = T.compose(z)
        dead_reckoned.append(T)
        backend.submit(robot.keyframe(i, T))
        backend.submit(robot.relative(i - 1, i, z, ODO_SIGMA, RelativeKind.ODOMETRY))
        if i == 100 and look_alike:
            backend.submit(robot.relative(100, 5, T.between(dead_reckoned[5]), LOOP_SIGMA, RelativeKind.LOOP))
        if i > 100:
            z_loop = noisy(gt[i].between(gt[i - 100]), LOOP_SIGMA, rng)
            backend.submit(robot.relative(i, i - 100, z_loop, LOOP_SIGMA, RelativeKind.LOOP))
        backend.commit()
    return backend


def test_a_false_loop_accepted_early_is_retracted_when_the_true_loops_arrive(gated, tmp_path):
    """A look-alike that agrees with the drifted estimate gets in and locks the drift in: the gate then refuses the
    true loops of the lap against the bent map. The consistency check takes it out and lets them in, and the
    journal replays the retraction: the resumed session has the same loops, graph and estimate."""
    run = tmp_path / "run"
    backend = drifting_lap(gated, run, look_alike=True)
    st = status_of(backend)
    assert st[(100, 5)].status is LoopStatus.ACCEPTED  # it got in...
    assert sum(st[(i, i - 100)].status is LoopStatus.ACCEPTED for i in range(101, 120)) == 0  # ...and bent the map
    backend.close()
    lp = st[(100, 5)]
    assert lp.status is LoopStatus.REJECTED and lp.layer is LoopLayer.CONSISTENCY and lp.numbers["retractions"] == 1
    assert any(e.kind is EventKind.LOOP_RETRACTED and e.details["loop_id"] == lp.loop_id for e in backend.events)
    assert all(st[(i, i - 100)].status is LoopStatus.ACCEPTED for i in range(101, 120))
    assert backend.summary()["loops_retracted"] == 1
    clean = drifting_lap(gated, None, look_alike=False)
    clean.close()
    assert max_gap(backend.core.estimate(), clean.core.estimate()) < 1e-3  # the map recovered

    assert_resumes_the_same(run, backend, st)


def test_a_loop_let_in_at_a_noise_scale_that_later_falls_is_taken_out_and_gated_again(cfg, tmp_path, monkeypatch):
    """The loops' noise scale is measured on the loops gated so far, and the first of them can all be false (the
    KITTI simulator with look-alikes: 17,905 from 41 false loops, then 1 once true ones came). Here the scale reads
    1e6 until keyframe 60: a false loop (50 said to coincide with 10, some 20 m away) gets in. Once the scale falls
    it is taken out and refused by the gate against the map without it; the lap's loops are decided and the map
    ends as in the clean run, and the journal replays it all."""
    from msn_backend.loops.closer import LoopCloser

    measured = LoopCloser.noise_scale.fget
    monkeypatch.setattr(
        LoopCloser, "noise_scale", property(lambda self: 1e6 if self._latest.get("r1", 0) < 60 else measured(self))
    )
    gt = circle(n=120, radius=30.0)
    loops = true_loops(gt, np.random.default_rng(7), range(100, 120), offset=100)
    clean = stream(cfg, gt, loops, close=False)
    loops[50] = [(10, gtsam.Pose3(), LOOP_SIGMA)]
    run = tmp_path / "run"
    backend = stream(cfg, gt, loops, run_dir=run, close=False)
    st = status_of(backend)
    lp = st[(50, 10)]
    assert lp.status is LoopStatus.REJECTED and lp.layer is LoopLayer.MAHALANOBIS, lp.reason
    assert lp.numbers["retractions"] == 1
    (event,) = [e for e in backend.events if e.kind is EventKind.LOOP_RETRACTED]
    assert event.details["loop_id"] == lp.loop_id and "let in at noise scale 1e+06, now 1" in event.message
    decisions = lambda b: {k: (v.status, v.layer) for k, v in status_of(b).items() if k != (50, 10)}  # noqa: E731
    assert decisions(backend) == decisions(clean)  # the lap's loops are held for the check, as without it
    assert max_gap(backend.core.estimate(), clean.core.estimate()) < 1e-3
    backend.close()
    clean.close()
    assert all(st[(i, i - 100)].status is LoopStatus.ACCEPTED for i in range(100, 120))
    assert max_gap(backend.core.estimate(), clean.core.estimate()) < 1e-3

    assert_resumes_the_same(run, backend, st)


def test_a_loop_the_odometry_strains_to_close_is_kept(gated):
    """One loop closing a long drift, no other loop near it: a robust solve alone (DCS) prefers ignoring it
    (CSAIL has such a loop; without it the map is 50 times the optimum's error). The check keeps it."""
    gt = circle(n=120, radius=30.0)
    rng = np.random.default_rng(9)
    z = noisy(gt[119].between(gt[0]), LOOP_SIGMA, rng)
    backend = stream(gated, gt, {119: [(0, z, LOOP_SIGMA)]})
    (lp,) = backend.loops.loops
    assert lp.status is LoopStatus.ACCEPTED, lp.reason


def test_the_odometry_chain_bounds_the_relative_covariance(cfg):
    """The gate's cheap refusal: the chain's prefix sums give the compounded covariance between any two keyframes,
    which is what the joint marginal of a loop-free chain is and what loops can only shrink."""
    from msn_backend.loops.closer import LoopCloser, Oriented

    rng = np.random.default_rng(3)
    closer = LoopCloser(cfg.loops)
    steps = [gtsam.Pose3.Expmap(rng.normal(0.0, 0.3, 6)) for _ in range(30)]
    covs = []
    for i, T in enumerate(steps):
        L = rng.normal(0.0, 0.02, (6, 6))
        covs.append(L @ L.T + 1e-4 * np.eye(6))
        closer.note_odometry("r", i, i + 1, T, covs[-1])
    for new, old in [(25, 5), (5, 25), (30, 0), (12, 11)]:
        lo, hi = min(new, old), max(new, old)
        T, cov = gtsam.Pose3(), np.zeros((6, 6))
        for k in range(lo, hi):
            T, cov = gates.compound(T, cov, steps[k], covs[k])
        expected = gates.inverse_covariance(T, cov) if old < new else cov  # of T_new_old
        o = Oriented("r", new, new, "r", old, old, gtsam.Pose3(), np.eye(6))
        np.testing.assert_allclose(closer._chain_covariance(o), expected, rtol=1e-9, atol=1e-12)
    assert closer._chain_covariance(Oriented("r", 5, 5, "q", 2, 2, gtsam.Pose3(), np.eye(6))) is None

    class Poses:  # PCM's segments read the estimate's relative pose; any poses will do here
        def pose(self, key):
            return gtsam.Pose3.Expmap(np.full(6, 0.01 * key))

    for i, j in [(25, 5), (5, 25), (30, 0), (12, 11)]:  # PCM's segments from the same prefix sums: as walked
        fast = closer._segment(Poses(), "r", i, i, j, j)
        closer._branched.add("r")  # an odometry that is not one chain: the walk
        walked = closer._segment(Poses(), "r", i, i, j, j)
        closer._branched.discard("r")
        assert fast[0].equals(walked[0], 1e-12)
        np.testing.assert_allclose(fast[1], walked[1], rtol=1e-9, atol=1e-12)
    closer.note_odometry("r", 10, 31, steps[0], covs[0])  # a second edge out of keyframe 10
    assert "r" in closer._branched


def test_a_graph_whose_covariances_are_all_too_confident_keeps_every_loop_and_ends_at_its_optimum(cfg, tmp_path):
    """smallGrid3D with every covariance divided by 50 (the sphere_bignoise_vertex3 case in small): the optimum
    is the same point, its error 50 times the original's. Unit-scale gates refused every loop of it (file error
    4.2e6 against 25,896); the loops' variance factor scales the gates up."""
    import dataclasses

    from benchmarks import pgo
    from frontends.posegraph import read_pose_graph

    graph = read_pose_graph(data_file("posegraphs/smallGrid3D/smallGrid3D.g2o"))
    confident = [dataclasses.replace(e, covariance=e.covariance / 50.0) for e in graph.edges]
    path = tmp_path / "confident.g2o"
    robust.write_g2o(robust.with_edges(graph, confident), path)
    result = pgo.run(path, cfg, run_dir=tmp_path / "run", baseline=False, best_known=50.0 * 517.925332)
    assert result["loops_kept"] == result["loops_in_file"] == 173
    # Once (of ~30 runs, in a full suite) this ended at 1.0877 with every loop kept; the whole result says why.
    assert result["best_error_ratio"] <= 1.001, result
    resumed = Backend.resume(tmp_path / "run", workers=False)  # the journal replays the scaled decisions
    try:
        assert resumed.loops.noise_scale > 2.0
        assert sum(lp.status is LoopStatus.ACCEPTED for lp in resumed.loops.loops) == 173
    finally:
        resumed.close()


def test_loops_that_entered_with_the_kernel_of_another_noise_scale_get_the_sessions_at_close(
    cfg, tmp_path, monkeypatch
):
    """The too-confident smallGrid3D (above) with the loops that enter during the stream given the kernel of
    noise scale 1, as a loop gets in while the variance factor reads 1 (its shape test is a yes or no on an
    estimate that moves): a kernel at a seventh of their residuals, whose Huber optimum is not the file's
    (1.0088 times its error here). The session still ends at the file's optimum, and the journal replays the
    new kernels: the same records, the same estimate."""
    import dataclasses

    from benchmarks.pgo import encoded_stream, feed, file_error, file_factors
    from frontends.posegraph import read_pose_graph
    from msn_backend.storage.journal import RekernelEntry, read_journal

    graph = read_pose_graph(data_file("posegraphs/smallGrid3D/smallGrid3D.g2o"))
    confident = robust.with_edges(graph, [dataclasses.replace(e, covariance=e.covariance / 50.0) for e in graph.edges])
    path = tmp_path / "confident.g2o"
    robust.write_g2o(confident, path)
    unscaled = cfg.graph.loop_kernel_param
    streaming = True
    kernel_param = Backend._loop_kernel_param
    monkeypatch.setattr(Backend, "_loop_kernel_param", lambda self: unscaled if streaming else kernel_param(self))

    backend = Backend.create(cfg, tmp_path / "run", workers=False)
    feed(backend, encoded_stream(path, cfg))
    stale = [r.id for r in backend.core.records if r.kind is FactorKind.LOOP]
    assert stale and all(backend.core.record(i).kernel_param == unscaled for i in stale)
    stale_loops = sorted(lp.loop_id for lp in backend.loops.loops if lp.record_id in stale)
    streaming = False
    backend.close()
    kernels = {r.id: r.kernel_param for r in backend.core.records if r.kind is FactorKind.LOOP}
    assert len(kernels) == 173 and not set(stale) & set(kernels)
    assert min(kernels.values()) > 2.0 * unscaled  # the noise scale is about 50
    robot = backend.keys.robots[0]
    factors = file_factors(confident, lambda i: backend.keys.pose(robot, i))
    assert file_error(factors, confident, backend.core.estimate()) <= 1.001 * 50.0 * 517.925332

    entries = read_journal(tmp_path / "run" / "journal.msnj").entries
    (at,) = [i for i, e in enumerate(entries) if isinstance(e, RekernelEntry)]
    assert sorted(entries[at].loop_ids) == stale_loops

    def progress(done: int, total: int) -> None:  # the replay's stream as the live one was, its close as it was
        nonlocal streaming
        streaming = done <= at

    streaming = True
    resumed = Backend.resume(tmp_path / "run", workers=False, progress=progress)
    try:
        assert {r.id: r.kernel_param for r in resumed.core.records if r.kind is FactorKind.LOOP} == kernels
        live, replayed = backend.core.estimate(), resumed.core.estimate()
        assert max(np.abs(live.atPose3(k).localCoordinates(replayed.atPose3(k))).max() for k in live.keys()) < 1e-9
    finally:
        resumed.close()


def test_a_trial_loop_that_still_disagrees_once_in_stays_out(cfg):
    """CSAIL with the Vertigo benchmark's 100 local false loops (two poses 2-20 apart said to coincide), its
    covariances overstated a hundredfold: such a loop, tried alone, bends the map a little and lowers the check's
    cost while it still disagrees. Two got in that way before; one still gets in otherwise (issue 17's open part)."""
    path = data_file("posegraphs/CSAIL/csail.g2o")
    result = robust.run(path, cfg, robust.OutlierKind.LOCAL, 100, 0, with_baselines=False)
    assert result["accepted_false"] <= 1
    assert result["loop_recall"] == 1.0


def test_the_benchmark_divides_by_the_best_known_optimum_of_the_clean_graph(cfg):
    """MIT: LM from its odometry ends at 385.12, while its optimum is 20.60 (chordal finds it, since the lift's
    out-of-plane sigmas follow the in-plane ones; it threw before, and the backend's own run of the clean graph
    finds it too); divided by the former, every ratio came out 18.7 times too small."""
    result = robust.run(
        data_file("posegraphs/MIT/MIT.g2o"), cfg, robust.OutlierKind.RANDOM, 10, 0, with_baselines=False
    )
    assert result["optimum_error"] < 20.61
    assert float(result["optimum_attempts"]["odometry"]) > 385.0
    assert result["clean_run_error_ratio"] >= 1.0 - 1e-9
