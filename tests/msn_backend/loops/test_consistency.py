"""The consistency check alone (pure core: records in, a verdict out)."""

from types import SimpleNamespace

import gtsam
import numpy as np
import pytest

from benchmarks import pgo
from factors.builders import between_record, graph_from_records, msg_from_pose3, prior_record
from factors.records import FactorKind
from msn_backend.loops import consistency, gates
from tests.conftest import data_file

COV = np.diag([1e-4] * 3 + [1e-2] * 3)
ODO_COV = np.diag([1e-8] * 3 + [1e-6] * 3)


def lap(n=60, radius=10.0, odo=ODO_COV):
    """Ground truth of one lap, its exact odometry records (covariance ``odo``) and the dead-reckoned values."""
    gt = [gtsam.Pose3(gtsam.Rot3.Yaw(2 * np.pi * i / n), np.array([radius * np.sin(2 * np.pi * i / n),
          radius * (1 - np.cos(2 * np.pi * i / n)), 0.0])) for i in range(n)]  # fmt: skip
    base = [prior_record(0, 0, msg_from_pose3(gt[0]), np.eye(6) * 1e-12)]
    for i in range(1, n):
        base.append(between_record(i, FactorKind.ODOMETRY, i - 1, i, msg_from_pose3(gt[i - 1].between(gt[i])), odo))
    values = gtsam.Values()
    for i, T in enumerate(gt):
        values.insert(i, T)
    return gt, base, values


def loop(rid, a, b, T):
    return between_record(rid, FactorKind.LOOP, a, b, msg_from_pose3(T), COV)


def test_threshold_is_the_limit_unless_the_loops_own_scale_is_far_smaller():
    calibrated = np.random.default_rng(0).chisquare(6, 200)
    assert consistency.threshold(calibrated, limit=22.46, fence=50.0) == 22.46
    overstated = calibrated / 100.0  # covariances 100 times too large
    t = consistency.threshold(overstated, limit=22.46, fence=50.0)
    assert t == 50.0 * np.percentile(overstated, 90) < 22.46
    assert consistency.threshold(overstated[:5], limit=22.46, fence=50.0) == 22.46  # too few to measure a scale
    assert consistency.threshold(overstated, limit=22.46, fence=0.0) == 22.46


def test_a_clean_set_is_kept_whole_by_the_live_proposal():
    gt, base, values = lap()
    loops = [loop(100 + k, 55 + k, k, gt[55 + k].between(gt[k])) for k in range(5)]
    v = consistency.check(base, loops, [True] * 5, values)
    assert v.inliers == list(range(5)) and v.start == "live"


def test_a_false_loop_the_live_graph_has_is_left_out_and_refused_true_ones_come_back():
    gt, base, values = lap()
    true = [loop(100 + k, 55 + k, k, gt[55 + k].between(gt[k])) for k in range(5)]
    false = loop(200, 40, 10, gt[40].between(gt[10]).compose(gtsam.Pose3(gtsam.Rot3(), np.array([2.0, 0.0, 0.0]))))
    # The live graph holds the false loop and refused the true ones (as a gate would against the bent map).
    v = consistency.check(base, true + [false], [False] * 5 + [True], values)
    assert v.inliers == list(range(5)), v.attempts
    assert v.d2[5] > v.limit
    for k in range(60):
        assert v.values.atPose3(k).equals(gt[k], 1e-6)


def test_a_clean_graph_keeps_every_loop_and_ends_below_the_basin_its_vertices_lead_to(cfg):
    """MIT: the all-loop solve from the live estimate sits in a local minimum (385.12) where every loop agrees,
    and the truncated cost priced 3 of its 20 true loops out (file error 1.1e7). LM from the file's vertices
    ends in that basin too; the final refinement's chordal start (unit weights) leaves it."""
    path = data_file("posegraphs/MIT/MIT.g2o")
    graph, initial = gtsam.readG2o(str(path), False)
    graph.add(gtsam.PriorFactorPose2(0, initial.atPose2(0), gtsam.noiseModel.Isotropic.Sigma(3, 1e-6)))
    params = gtsam.LevenbergMarquardtParams()
    params.setRelativeErrorTol(1e-12)
    from_vertices = graph.error(gtsam.LevenbergMarquardtOptimizer(graph, initial, params).optimize())
    result = pgo.run(path, cfg, baseline=False)
    assert result["loops_kept"] == result["loops_in_file"] == 20
    assert result["file_error"] < 0.1 * from_vertices
    assert result["file_error"] <= 1.001 * result["batch_error"]


@pytest.mark.parametrize("live", [False, True], ids=["held", "live"])
def test_with_honest_covariances_a_loop_in_the_chi_square_tail_that_lowers_the_cost_is_kept(live):
    """The quantile alone leaves N (1 - p) true loops of N out by chance (6 of sphere_bignoise_vertex3's 6,448).
    Once in, a loop counts at its residual while that is under the outlier's price, as truncated least squares
    has it: here one loop closes four odometry steps whose uncertainty is a quarter of its own, its residual
    once in is 1.15 times the threshold, and the cost with it is lower. Whether the live graph has it (every
    proposal leaves it out: it is over the threshold) or it was held."""
    odo, own = np.diag([1e-8] * 3 + [1e-2] * 3), np.diag([4e-8] * 3 + [0.16] * 3)
    gt = [gtsam.Pose3(gtsam.Rot3(), np.array([float(i), 0.0, 0.0])) for i in range(5)]
    base = [prior_record(0, 0, msg_from_pose3(gt[0]), np.eye(6) * 1e-12)]
    base += [between_record(i, FactorKind.ODOMETRY, i - 1, i, msg_from_pose3(gt[i - 1].between(gt[i])), odo)
             for i in range(1, 5)]  # fmt: skip
    values = gtsam.Values()
    for i, T in enumerate(gt):
        values.insert(i, T)
    limit = 22.46
    offset = gtsam.Pose3(gtsam.Rot3(), np.array([0.0, np.sqrt(1.8 * limit * 0.16), 0.0]))  # d2 1.8 limit, left out
    tail = between_record(10, FactorKind.LOOP, 4, 0, msg_from_pose3(gt[4].between(gt[0]).compose(offset)), own)
    v = consistency.check(base, [tail], [live], values, proposed=[not live], limit=limit, fence=0.0)
    assert v.inliers == [0], v.attempts
    assert limit < v.d2[0] <= consistency.OUTLIER_COST * limit


def test_a_local_loop_the_check_would_add_needs_its_innovation_within_the_loops_own_scale():
    """Sets are compared whole, and a false local loop in a set is only its share of the disagreement: here it
    closes three odometry steps said to be three times as uncertain as itself, so its residual in the all-loop
    solution is a quarter of its innovation (40), and leaving it out is priced at its own residual there (capped at
    twice the threshold of 22.5), above what the bend costs. The true loops' covariances are overstated 3 times,
    as sphere2500's are about 10 times: their residuals' 90th percentile puts the fence just above the threshold.
    The all-loop set wins with the false loop in (sphere2500 with 100 local false loops: 2493 -> 2495, error ratio
    1.011) unless a loop the check would add has its innovation under a cap on the loops' own scale."""
    n, cov = 60, np.diag([1e-6] * 3 + [1e-2] * 3)
    gt = [gtsam.Pose3(gtsam.Rot3.Yaw(2 * np.pi * i / n), np.array([10 * np.sin(2 * np.pi * i / n),
          10 * (1 - np.cos(2 * np.pi * i / n)), 0.0])) for i in range(n)]  # fmt: skip
    base = [prior_record(0, 0, msg_from_pose3(gt[0]), np.eye(6) * 1e-12)]
    base += [between_record(i, FactorKind.ODOMETRY, i - 1, i, msg_from_pose3(gt[i - 1].between(gt[i])), cov)
             for i in range(1, n)]  # fmt: skip
    values = gtsam.Values()
    for i, T in enumerate(gt):
        values.insert(i, T)
    rng = np.random.default_rng(0)
    true = []
    for k in range(12):
        noise = gtsam.Pose3.Expmap(rng.multivariate_normal(np.zeros(6), cov / 3))
        z = gt[48 + k].between(gt[k]).compose(noise)
        true.append(between_record(100 + k, FactorKind.LOOP, 48 + k, k, msg_from_pose3(z), cov))
    offset = gtsam.Pose3(gtsam.Rot3(), np.array([0.0, np.sqrt(40.0 * 0.04), 0.0]))
    false = between_record(200, FactorKind.LOOP, 23, 20, msg_from_pose3(gt[23].between(gt[20]).compose(offset)), cov)
    accepted = [True] * 12 + [False]
    clean = consistency.check(base, true, [True] * 12, values)
    p90 = np.percentile(clean.d2, 90)
    assert clean.limit == 22.46 < 50.0 * p90  # the fence does not bind
    assert consistency.INNOVATION_FENCE * p90 < 40.0  # the false loop's innovation is beyond the cap
    v = consistency.check(base, true + [false], accepted, values, proposed=[False] * 13)
    assert v.inliers == list(range(12)), v.attempts
    assert "outlying_innovation" in v.attempts
    # The same loop in the live graph (an earlier check let it in) goes out too, once the check runs at all (here
    # a true loop is held for it).
    held = [True] * 11 + [False] + [True]
    retracted = consistency.check(base, true + [false], held, values, proposed=[False] * 11 + [True, False])
    assert retracted.inliers == list(range(12)), retracted.attempts
    # In the live graph with the others, the loop agrees with the solution: only its innovation tells.
    kept = consistency.check(base, true + [false], [True] * 13, values)
    assert kept.d2[12] < kept.limit


def test_no_loop_that_agrees_with_the_winning_solution_is_left_out_when_its_growth_was_cut_short():
    """A proposal grows by what agrees with its solution, ``CLASSIFY_ROUNDS`` solves at most, and on a large
    graph each solve stops short of convergence: on the KITTI 00 simulator, with every loop decided at the end of
    the stream, the winner was still growing (160, 691, 876, 1,002 loops) when its rounds ran out, and 39 true
    loops that agreed with its solution stayed out. Here two laps whose heading drifts 0.05 rad a step, every
    loop held for the check, and solves cut at two iterations stand for that: 20 of the 100 true loops agreed and
    stayed out before the winner took in what agrees with it."""
    n, rng = 200, np.random.default_rng(1)
    odo, cov = np.diag([0.05**2] * 3 + [1e-4] * 3), np.diag([1e-4] * 3 + [1e-2] * 3)
    gt = [gtsam.Pose3(gtsam.Rot3.Yaw(2 * np.pi * i / n), np.array([10 * np.sin(2 * np.pi * i / n),
          10 * (1 - np.cos(2 * np.pi * i / n)), 0.0])) for i in range(2 * n)]  # fmt: skip
    base = [prior_record(0, 0, msg_from_pose3(gt[0]), np.eye(6) * 1e-12)]
    values = gtsam.Values()
    values.insert(0, gt[0])
    for i in range(1, 2 * n):
        z = gt[i - 1].between(gt[i]).compose(gtsam.Pose3.Expmap(rng.multivariate_normal(np.zeros(6), odo)))
        base.append(between_record(i, FactorKind.ODOMETRY, i - 1, i, msg_from_pose3(z), odo))
        values.insert(i, values.atPose3(i - 1).compose(z))
    loops = []
    for k in range(0, n, 2):  # every second pose of the second lap sees its place on the first
        z = gt[n + k].between(gt[k]).compose(gtsam.Pose3.Expmap(rng.multivariate_normal(np.zeros(6), cov)))
        loops.append(between_record(1000 + k, FactorKind.LOOP, n + k, k, msg_from_pose3(z), cov))
    m = len(loops)
    v = consistency.check(base, loops, [False] * m, values, proposed=[True] * m, max_iterations=2)
    assert [i for i in range(m) if i not in v.inliers and v.d2[i] <= v.limit] == [], v.attempts
    assert v.inliers == list(range(m)), v.attempts


def overstated_lap():
    """80 poses of loose odometry (10 cm a step) and 12 true loops closing the lap, their covariances overstated
    100 times, so that the fence binds: (ground truth, base, values, the true loops, their clean verdict)."""
    gt, base, values = lap(80, odo=COV)
    rng, true = np.random.default_rng(0), []
    for k in range(12):
        noise = gtsam.Pose3.Expmap(rng.multivariate_normal(np.zeros(6), COV / 100))
        z = gt[68 + k].between(gt[k]).compose(noise)
        true.append(between_record(100 + k, FactorKind.LOOP, 68 + k, k, msg_from_pose3(z), COV))
    clean = consistency.check(base, true, [True] * 12, values)
    assert clean.limit < 22.46  # the fence binds
    return gt, base, values, true, clean


def sized_offset(records: list, solution: gtsam.Values, a: int, b: int, cov: np.ndarray, direction: np.ndarray):
    """The estimated T_a_b, and a function from an innovation to the tangent step along ``direction`` that gives a
    loop a -> b of covariance ``cov`` that innovation against ``solution`` of ``records`` (linearized there)."""
    marginals = gtsam.Marginals(graph_from_records(records), solution)
    T_a_b = solution.atPose3(a).between(solution.atPose3(b))
    rel = gates.relative_covariance(T_a_b, marginals.jointMarginalCovariance([a, b]).fullMatrix())
    unit = direction @ np.linalg.inv(cov + rel) @ direction
    return T_a_b, lambda innovation: np.sqrt(innovation / unit) * direction


def test_where_the_fence_binds_a_loop_tried_alone_goes_in_only_if_its_innovation_agrees():
    """Overstated covariances (the fence binds) make the price of an outlier small, and a false loop across a
    stretch of loose odometry lowers the cost as soon as its innovation is under twice the threshold: it bends the
    map to a small residual (intel with 500 random false loops: 11 -> 522, d2 93.9 out and 0.24 in, innovation 3.9
    against a threshold of 3.5, error ratio 1.082). A loop tried alone goes in only with its innovation (twice
    the rise of the plain objective it brings) under the threshold, as a true loop closing a drift has it."""
    gt, base, values, true, clean = overstated_lap()
    t = clean.limit
    # Two loops 60 -> 30 with tight covariances that contradict each other, so that no solve with both lets
    # either agree and each is tried alone; their offsets sized to a chosen innovation against the clean
    # solution (linearized there). Their ends are 30 poses apart: not a local loop, which is judged alone.
    tight = COV / 10
    T_60_30, offset = sized_offset(base + true, clean.values, 60, 30, tight, np.array([0, 0, 0, 0, 1.0, 0]))

    def verdict(innovation: float) -> consistency.Verdict:
        step = offset(innovation)
        pair = [
            between_record(
                200 + j, FactorKind.LOOP, 60, 30, msg_from_pose3(T_60_30.compose(gtsam.Pose3.Expmap(x))), tight
            )  # fmt: skip
            for j, x in enumerate((step, -1.3 * step))
        ]
        return consistency.check(
            base, true + pair, [True] * 12 + [False] * 2, values, proposed=[False] * 12 + [True] * 2
        )

    for innovation, inliers in ((1.5 * t, list(range(12))), (0.5 * t, list(range(13)))):
        v = verdict(innovation)
        assert v.inliers == inliers, (innovation, v.attempts)
        assert "trials" in v.attempts


def test_where_the_fence_binds_a_revisit_the_check_would_add_needs_its_innovation_within_its_loops_thresholds():
    """A group of false loops that agree with each other bends the map until each agrees with it, and where the
    fence binds the price of the outliers is less than the bend (CSAIL: a group of 10 raised the odometry's error
    from 8.3 to 102.5 and stayed in, error ratio 5.93). Tested whole, a revisit needs its innovation under its
    loops' count times the threshold; a true one closing a drift has it well under."""
    gt, base, values, true, clean = overstated_lap()
    t = clean.limit

    def group(shift: float) -> list:
        """10 loops from 50..59 to 25..34, all saying the second stretch sits ``shift`` m further up."""
        offset = gtsam.Pose3(gtsam.Rot3(), np.array([0.0, 0.0, shift]))
        return [between_record(200 + k, FactorKind.LOOP, 50 + k, 25 + k,
                               msg_from_pose3(gt[50 + k].between(gt[25 + k]).compose(offset)), COV / 10)
                for k in range(10)]  # fmt: skip

    def objective(records: list) -> float:
        graph = graph_from_records(records)
        return graph.error(gtsam.LevenbergMarquardtOptimizer(graph, clean.values).optimize())

    def innovation(shift: float) -> float:  # twice the rise of the objective with the group in
        return 2.0 * (objective(base + true + group(shift)) - objective(base + true))

    unit = innovation(0.1)
    accepted, proposed = [True] * 12 + [False] * 10, [False] * 12 + [True] * 10
    for ratio, inliers in ((1.5, list(range(12))), (0.5, list(range(22)))):
        shift = 0.1 * np.sqrt(ratio * 10 * t / unit)
        assert innovation(shift) == pytest.approx(ratio * 10 * t, rel=0.05)
        v = consistency.check(base, true + group(shift), accepted, values, proposed=proposed)
        assert v.inliers == inliers, (ratio, v.attempts)


def test_where_the_fence_binds_a_local_loop_needs_its_own_innovation_within_the_loops_scale_even_if_live():
    """A local loop (two poses a few steps apart said to coincide) closes no drift, so its innovation alone says
    whether it agrees; pooled in a revisit it hides, and the gate lets it in on arrival (intel with 100 local
    false loops: three accepted live at 0.47-1.64 times the threshold put 17 % on the map's error). Each needs
    an innovation under ``INNOVATION_FENCE`` times the loops' scale, live or not."""
    gt, base, values, true, clean = overstated_lap()
    t = clean.limit
    cap = consistency.INNOVATION_FENCE * t / 50.0  # the check's default fence
    T_40_43, offset = sized_offset(base + true, clean.values, 40, 43, COV, np.array([0, 0, 0, 0, 0, 1.0]))

    # A gross false loop held for the check (a clean live set that all agrees has nothing to settle).
    held = loop(300, 70, 20, gt[70].between(gt[20]).compose(gtsam.Pose3(gtsam.Rot3(), np.array([3.0, 0.0, 0.0]))))

    def verdict(innovation: float) -> consistency.Verdict:
        z = msg_from_pose3(T_40_43.compose(gtsam.Pose3.Expmap(offset(innovation))))
        local = between_record(200, FactorKind.LOOP, 40, 43, z, COV)
        return consistency.check(base, true + [local, held], [True] * 13 + [False], values, [False] * 13 + [True])

    assert 1.5 * cap < t  # both under the threshold the loops' residuals are held to
    for innovation, inliers in ((1.5 * cap, list(range(12))), (0.5 * cap, list(range(13)))):
        v = verdict(innovation)
        assert v.inliers == inliers, (innovation, v.attempts)
    assert "outlying_local" in verdict(1.5 * cap).attempts


def test_the_checks_loop_free_solve_starts_at_the_odometrys_own_optimum(monkeypatch):
    """The robust start from the loop-free optimum: LM from an estimate that loops have bent unbends it slowly
    (100 iterations, 31 s of the check's 120 s on GTSAM's w20000), while the odometry composed along a spanning
    tree is that optimum where the base is a tree."""
    from msn_backend.graph.refine import refine_checked

    gt, base, values = lap()
    bent = gtsam.Values()
    for k in range(60):  # a map pulled by a false loop: every pose off its odometry
        bent.insert(k, gt[k].compose(gtsam.Pose3(gtsam.Rot3.Yaw(0.01 * k), np.array([0.02 * k, 0.0, 0.0]))))
    loops = [loop(100 + k, 55 + k, k, gt[55 + k].between(gt[k])) for k in range(5)]
    base_only, starts = graph_from_records(base), []
    real = consistency.lm

    def lm(graph, initial, *args, **kwargs):
        if graph.size() == base_only.size():
            starts.append(base_only.error(initial))
        return real(graph, initial, *args, **kwargs)

    monkeypatch.setattr(consistency, "lm", lm)
    live = [True, True, False, False, False]  # the live set has loops: its solve is not the loop-free one
    out = refine_checked(base, loops, live, [not a for a in live], bent, 1.0, 22.46, 50.0)
    assert len(starts) == 1 and starts[0] < 1e-9 < base_only.error(bent), starts
    assert out.inliers == list(range(5)), out.attempts


def test_the_winners_solve_runs_to_convergence_past_the_checks_budget(monkeypatch):
    """The verdict's values re-seed the live graph, whose estimate is one Gauss-Newton step from them: a solve cut
    short there leaves that step room to go far. The check's clock is made to advance one second per solve, and the
    budget to run out just before the winner's final solve."""
    gt, base, values = lap()
    true = [loop(100 + k, 55 + k, k, gt[55 + k].between(gt[k])) for k in range(5)]
    false = loop(200, 40, 10, gt[40].between(gt[10]).compose(gtsam.Pose3(gtsam.Rot3(), np.array([2.0, 0.0, 0.0]))))
    clock, calls = [0.0], []
    real = consistency.lm

    def lm(graph, initial, max_iterations, tol, deadline=float("inf")):
        calls.append(deadline)
        clock[0] += 1.0
        return real(graph, initial, max_iterations, tol, deadline)

    monkeypatch.setattr(consistency, "lm", lm)
    monkeypatch.setattr(consistency, "time", SimpleNamespace(perf_counter=lambda: clock[0]))
    unlimited = consistency.check(base, true + [false], [False] * 5 + [True], values)
    solves = len(calls)
    clock[0], calls[:] = 0.0, []
    v = consistency.check(base, true + [false], [False] * 5 + [True], values, budget_s=solves - 1.5)
    assert "final" not in v.attempts, v.attempts
    assert calls[-1] == float("inf")  # the winner's solve, past the budget, is not cut
    assert v.inliers == unlimited.inliers == list(range(5))
    assert v.values.equals(unlimited.values, 1e-9)
