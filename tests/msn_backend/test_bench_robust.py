"""``bench robust``: the Vertigo protocol on a real pose graph, in a short form (smallGrid3D, 30 false loops)."""

import json
import math

import gtsam
import numpy as np
import pytest

from benchmarks import pgo, robust
from factors.builders import msg_from_pose3, pose3_from_msg
from frontends.posegraph import read_pose_graph
from msn_backend.cli import main
from tests.conftest import data_file

SMALL_GRID = "posegraphs/smallGrid3D/smallGrid3D.g2o"


@pytest.mark.parametrize("kind", list(robust.OutlierKind))
def test_spoil_makes_vertigo_false_loops(kind):
    graph = read_pose_graph(data_file(SMALL_GRID))
    false = robust.spoil(graph, kind, 30, seed=1)
    again = robust.spoil(graph, kind, 30, seed=1)
    assert len(false) == 30 and [(e.i, e.j, e.T_i_j) for e in false] == [(e.i, e.j, e.T_i_j) for e in again]
    assert all(abs(e.j - e.i) >= 2 for e in false)
    if kind is robust.OutlierKind.LOCAL:
        assert all(abs(e.j - e.i) <= robust.LOCAL_SPAN + 1 for e in false)
    if kind is robust.OutlierKind.GROUP:  # runs of 10 along both stretches, each claiming the same placement
        for g in range(3):
            run = false[10 * g : 10 * g + 10]
            assert [e.i - run[0].i for e in run] == list(range(10)) == [e.j - run[0].j for e in run]


def test_bench_robust_reports_ours_and_every_baseline(cfg, tmp_path):
    spoiled = tmp_path / "spoiled.g2o"
    r = robust.run(data_file(SMALL_GRID), cfg, robust.OutlierKind.RANDOM, 30, seed=2, write=spoiled)
    assert (r["true_loops"], r["false_loops"]) == (173, 30)
    # The goals of the robust-SLAM issue, met on this graph.
    assert r["error_ratio"] <= 1.01 and r["loop_precision"] >= 0.99 and r["loop_recall"] >= 0.95, r
    assert r["clean_run_error_ratio"] <= 1.001
    for name in ("lm", "huber_lm", "dcs_lm", "gnc_tls"):
        assert math.isfinite(r[f"{name}_error_ratio"]) or f"{name}_error" in r
    assert r["lm_error_ratio"] > 1.5  # the false loops bend a plain solve: the benchmark is not trivial
    # The spoiled file reads back as the same graph, and bench pgo scores it on the clean original.
    back, original = read_pose_graph(spoiled), read_pose_graph(data_file(SMALL_GRID))
    assert len(back.edges) == len(original.edges) + 30 and back.vertices.keys() == original.vertices.keys()
    p = pgo.run(spoiled, cfg, baseline=False, clean=data_file(SMALL_GRID))
    assert p["clean_error_ratio"] == pytest.approx(r["error_ratio"], rel=1e-3)
    assert p["error_ratio"] < p["clean_error_ratio"] * 10  # both finite; the spoiled optimum is not the reference


def test_bench_robust_cli_prints_one_json_object_last(capsys):
    args = ["bench", "robust", str(data_file(SMALL_GRID)), "--kind", "group", "--count", "20", "--refutable-only"]
    assert main([*args, "--json"]) == 0
    report = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert report["benchmark"] == "robust" and report["kind"] == "group" and report["count"] == 20
    assert report["refutable_only"] and report["false_loops_plausible"] == 0
    assert np.isfinite(report["p99_update_ms"]) and report["p99_ratio"] > 0


def test_a_false_loops_innovation_is_what_it_costs_the_clean_optimum(cfg):
    graph = read_pose_graph(data_file(SMALL_GRID))
    score = robust.Scorer(graph, lambda i: i)
    T = score.optimum.atPose3(3).between(score.optimum.atPose3(9))
    cov = next(e for e in graph.edges if not robust.is_odometry(e)).covariance
    xi = np.sqrt(np.diag(cov)) * 1.5
    fair = robust.Edge(3, 9, msg_from_pose3(T.compose(gtsam.Pose3.Expmap(xi))), cov, -1)
    far = robust.Edge(5, 40, msg_from_pose3(gtsam.Pose3()), cov, -1)  # poses 5 and 40 said to coincide
    found = robust.innovations([fair, far], score, lambda i: i)
    d2 = float(xi @ np.linalg.solve(cov, xi))  # its d2 at the optimum, under its own covariance alone
    assert 0.0 < found["3->9"] < d2 < robust.gates.chi2_threshold(robust.PLAUSIBLE_P, 6) < found["5->40"]
    # The innovation is twice what adding the loop costs the optimum (exact for a linear model; here within 2 %).
    with_loop = gtsam.NonlinearFactorGraph()
    with_loop.push_back(score.graph)
    with_loop.add(
        gtsam.BetweenFactorPose3(3, 9, T.compose(gtsam.Pose3.Expmap(xi)), gtsam.noiseModel.Gaussian.Covariance(cov))
    )
    solved = robust._lm(with_loop, score.optimum)
    assert 2.0 * (with_loop.error(solved) - score.optimum_error) == pytest.approx(found["3->9"], rel=0.02)


def test_refutable_only_keeps_the_plain_draws_it_accepts_in_order_and_refuses_a_loop_the_map_explains():
    graph = read_pose_graph(data_file(SMALL_GRID))
    plain = robust.spoil(graph, robust.OutlierKind.LOCAL, 30, seed=1)
    even = robust.spoil(graph, robust.OutlierKind.LOCAL, 30, seed=1, keep=lambda e: e.i % 2 == 0)
    first = [(e.i, e.j, e.T_i_j) for e in plain if e.i % 2 == 0]
    assert len(even) == 30 and all(e.i % 2 == 0 for e in even)
    assert 0 < len(first) < 30 and [(e.i, e.j, e.T_i_j) for e in even[: len(first)]] == first
    with pytest.raises(ValueError, match="false loops drawn"):
        robust.spoil(graph, robust.OutlierKind.LOCAL, 5, seed=1, keep=lambda e: False)
    refuted = robust.refuted_by(graph)
    score = robust.Scorer(graph, lambda i: i)
    T = score.optimum.atPose3(3).between(score.optimum.atPose3(9))
    cov = next(e for e in graph.edges if not robust.is_odometry(e)).covariance
    assert not refuted(robust.Edge(3, 9, msg_from_pose3(T), cov, -1))  # exactly what the map says
    assert refuted(robust.Edge(5, 40, msg_from_pose3(gtsam.Pose3()), cov, -1))


def test_a_false_loop_between_the_poses_of_a_true_one_leaves_the_true_one_counted_true(cfg, monkeypatch):
    graph = read_pose_graph(data_file(SMALL_GRID))
    true = next(e for e in graph.edges if not robust.is_odometry(e))
    off = pose3_from_msg(true.T_i_j).compose(gtsam.Pose3(gtsam.Rot3(), np.array([5.0, 0.0, 0.0])))
    false = robust.Edge(true.i, true.j, msg_from_pose3(off), true.covariance.copy(), -1)  # the same pair, 5 m off
    monkeypatch.setattr(robust, "spoil", lambda *args, **kwargs: [false])
    r = robust.run(data_file(SMALL_GRID), cfg, robust.OutlierKind.LOCAL, 1, with_baselines=False)
    assert (r["true_loops"], r["false_loops"]) == (173, 1)
    assert r["accepted_false"] == 0 and r["loop_precision"] == 1.0 and r["loop_recall"] == 1.0, r
