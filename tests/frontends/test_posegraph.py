import random

import gtsam
import numpy as np
import pytest

from factors.builders import pose3_from_msg
from frontends.posegraph import PoseGraphError, plan, read_pose_graph, stream
from tests.conftest import data_file


@pytest.mark.parametrize(
    "rel, is3d",
    [
        ("posegraphs/sphere2500/sphere2500.g2o", True),
        ("posegraphs/CSAIL/csail.g2o", False),
        ("posegraphs/kitti_05_2d/kitti_05.g2o", False),
    ],
)
def test_matches_gtsam_reader(rel, is3d):
    path = data_file(rel)
    ours = read_pose_graph(path)
    ref, _ = gtsam.readG2o(str(path), is3d)
    assert ref.size() == len(ours.edges)
    for n in range(0, ref.size(), 7):
        f, e = ref.at(n), ours.edges[n]
        assert list(f.keys()) == [e.i, e.j]
        m = pose3_from_msg(e.T_i_j)
        if is3d:
            np.testing.assert_allclose(f.measured().matrix(), m.matrix(), atol=1e-12)
            np.testing.assert_allclose(f.noiseModel().covariance(), e.covariance, rtol=1e-9, atol=1e-15)
        else:
            p = f.measured()
            np.testing.assert_allclose([p.x(), p.y(), p.theta()], [m.x(), m.y(), m.rotation().yaw()], atol=1e-12)
            idx = [3, 4, 2]
            np.testing.assert_allclose(f.noiseModel().covariance(), e.covariance[np.ix_(idx, idx)], rtol=1e-9)


def test_toro_matches_gtsam():
    path = data_file("posegraphs/CSAIL/csail.toro")
    ours = read_pose_graph(path)
    ref, _ = gtsam.load2D(str(path), None, 0, False, True, gtsam.NoiseFormat.NoiseFormatTORO)
    g2o = read_pose_graph(data_file("posegraphs/CSAIL/csail.g2o"))
    assert len(ours.edges) == ref.size() == len(g2o.edges)
    for a, b in zip(ours.edges, g2o.edges, strict=True):
        np.testing.assert_allclose(a.covariance, b.covariance, rtol=1e-9, atol=1e-18)


def test_gtsam_shipped_toro_3d():
    path = gtsam.findExampleDataFile("sphere2500.txt")
    ours = read_pose_graph(path)
    ref, _ = gtsam.readG2o(path, True)
    for n in (0, 100, ref.size() - 1):
        np.testing.assert_allclose(
            ref.at(n).measured().matrix(), pose3_from_msg(ours.edges[n].T_i_j).matrix(), atol=1e-12
        )
        np.testing.assert_allclose(ref.at(n).noiseModel().covariance(), ours.edges[n].covariance, rtol=1e-9)


def test_toro_equiv_annotations_are_ignored_as_gtsam_does():
    """GTSAM's w10000.graph (10,000 poses) ends with 5,875 EQUIV lines: which poses are the same place, each also
    an edge. The file must load as gtsam.load2D loads it, not fail on them."""
    path = gtsam.findExampleDataFile("w10000")
    ours = read_pose_graph(path)
    ref, values = gtsam.load2D(path)
    assert len(ours.edges) == ref.size() and len(ours.vertices) == values.size()
    for n in (0, 9998, 20000, ref.size() - 1):
        f, e = ref.at(n), ours.edges[n]
        assert list(f.keys()) == [e.i, e.j]
        p, m = f.measured(), pose3_from_msg(e.T_i_j)
        np.testing.assert_allclose([p.x(), p.y(), p.theta()], [m.x(), m.y(), m.rotation().yaw()], atol=1e-12)


def check_stream(graph):
    sent: set[int] = set()
    used = []
    for step in plan(graph):
        if sent:
            e = step.odometry
            assert e is not None and step.pose_id in (e.i, e.j) and ({e.i, e.j} - {step.pose_id}) <= sent
        for e in step.loops:
            assert {e.i, e.j} <= sent | {step.pose_id}
        used.extend([step.odometry] if step.odometry else [])
        used.extend(step.loops)
        sent.add(step.pose_id)
    assert sorted(id(e) for e in used) == sorted(id(e) for e in graph.edges)  # every edge exactly once


def test_stream_shuffled_and_reversed_file(tmp_path):
    src = data_file("posegraphs/smallGrid3D/smallGrid3D.g2o")
    lines = src.read_text().splitlines()
    rng = random.Random(3)
    rng.shuffle(lines)
    (tmp_path / "shuffled.g2o").write_text("\n".join(lines) + "\n")
    graph = read_pose_graph(tmp_path / "shuffled.g2o")
    check_stream(graph)
    batches = list(stream(graph))
    assert len(batches) == 125 and sum(len(b) for b in batches) == 125 + 297


def test_stream_without_vertices_composes_guesses():
    graph = read_pose_graph(data_file("posegraphs/kitti_05_2d/kitti_05.g2o"))
    assert not graph.vertices
    check_stream(graph)
    steps = plan(graph)
    assert steps[0].odometry is None and all(s.odometry is not None for s in steps[1:])


@pytest.mark.parametrize(
    "line, reason",
    [
        ("EDGE_SE3:QUAT 0 1 1 2 3", "needs 28 numbers"),
        ("EDGE_SE2 0 1 1 0 0 1 0 0 1 0 nan", "non-finite"),
        ("VERTEX_SE3:QUAT 0 0 0 0 0 0 0 0", "zero or non-finite norm"),
        ("VERTEX_XYZ 3 1 2 3", "unsupported record type"),
        ("EDGE_SE2 a 1 1 0 0 1 0 0 1 0 1", "invalid literal"),
    ],
)
def test_malformed_lines_name_line_and_reason(tmp_path, line, reason):
    p = tmp_path / "bad.g2o"
    p.write_text("VERTEX_SE2 0 0 0 0\nVERTEX_SE2 1 1 0 0\nEDGE_SE2 0 1 1 0 0 1 0 0 1 0 1\n" + line + "\n")
    with pytest.raises(PoseGraphError) as exc:
        read_pose_graph(p)
    assert f"{p}:4:" in str(exc.value) and reason in str(exc.value)


def test_an_edge_with_an_indefinite_information_matrix_is_skipped_with_its_line(tmp_path, caplog):
    """One bad measurement refuses that edge, not the file (a 5,750-pose indoor graph has one such edge)."""
    p = tmp_path / "one-bad-edge.g2o"
    good = "EDGE_SE2 {} {} 1 0 0 1 0 0 1 0 1\n"
    p.write_text(good.format(0, 1) + "EDGE_SE2 1 2 1 0 0 1 0 0 1 0 -1\n" + good.format(1, 2) + good.format(2, 3))
    graph = read_pose_graph(p)
    assert [(e.i, e.j) for e in graph.edges] == [(0, 1), (1, 2), (2, 3)]
    assert len(graph.skipped) == 1 and f"{p}:2: EDGE_SE2" in graph.skipped[0]
    assert "not positive definite" in graph.skipped[0] and "smallest eigenvalue -1" in graph.skipped[0]
    assert any("edge skipped" in r.message for r in caplog.records)
    assert len(plan(graph)) == 4


def test_a_file_whose_every_edge_is_skipped_says_why(tmp_path):
    """The error names how many edges were skipped and the first one's line and reason, not just "no edges"."""
    p = tmp_path / "all-bad.graph"
    p.write_text("EDGE2 0 1 1 0 0 1 5 1 1 0 0\nEDGE2 1 2 1 0 0 1 5 1 1 0 0\n")
    with pytest.raises(PoseGraphError, match=r"no usable edges: all 2 were skipped, the first: .*:1: EDGE2"):
        read_pose_graph(p)


@pytest.mark.parametrize("name", ["w100_30.g2o", "w20000.txt"])
def test_edge2_noise_that_is_not_in_toro_order_is_read_as_gtsam_load2d_reads_it(name, caplog):
    """GTSAM's w100_30.g2o and w20000.txt (20,061 poses) write EDGE2 noise with a zero on TORO's information
    diagonal (every edge was skipped); gtsam.load2D's automatic format reads it as an upper-triangle covariance."""
    path = gtsam.findExampleDataFile(name)
    ours = read_pose_graph(path)
    ref, _ = gtsam.load2D(path)
    assert len(ours.edges) == ref.size() and not ours.skipped
    for n in (0, ref.size() // 2, ref.size() - 1):
        idx = [3, 4, 2]
        np.testing.assert_allclose(ref.at(n).noiseModel().covariance(), ours.edges[n].covariance[np.ix_(idx, idx)])
    assert any("upper-triangle covariance" in r.message for r in caplog.records)


def test_disconnected_graph(tmp_path):
    p = tmp_path / "two.g2o"
    p.write_text("EDGE_SE2 0 1 1 0 0 1 0 0 1 0 1\nEDGE_SE2 5 6 1 0 0 1 0 0 1 0 1\n")
    with pytest.raises(PoseGraphError, match="not connected"):
        plan(read_pose_graph(p))


def test_a_planar_graph_is_lifted_with_out_of_plane_sigmas_that_change_no_planar_estimate():
    """Roll, pitch and z follow each edge's in-plane sigmas (conditioning), and being independent of the planar
    block they leave the planar optimum where it is, whatever their scale."""
    path = data_file("posegraphs/CSAIL/csail.g2o")
    solutions = []
    for scale in (1.0, 1e-2):
        graph = read_pose_graph(path, planar_lift_scale=scale)
        e = graph.edges[0]
        var = np.diag(e.covariance)
        assert var[0] == var[1] == pytest.approx(scale**2 * var[2])  # roll, pitch: the heading's
        assert var[5] == pytest.approx(scale**2 * min(var[3], var[4]))  # z: the smaller position sigma's
        factors = gtsam.NonlinearFactorGraph()
        start = gtsam.Values()
        factors.add(gtsam.PriorFactorPose3(0, gtsam.Pose3(), gtsam.noiseModel.Isotropic.Sigma(6, 1e-6)))
        start.insert(0, gtsam.Pose3())
        for e in graph.edges:
            T = pose3_from_msg(e.T_i_j)
            factors.add(gtsam.BetweenFactorPose3(e.i, e.j, T, gtsam.noiseModel.Gaussian.Covariance(e.covariance)))
            if e.j == e.i + 1:
                start.insert(e.j, start.atPose3(e.i).compose(T))
        solutions.append(gtsam.LevenbergMarquardtOptimizer(factors, start).optimize())
    a, b = solutions
    assert max(np.abs(a.atPose3(k).localCoordinates(b.atPose3(k))).max() for k in a.keys()) < 1e-6
