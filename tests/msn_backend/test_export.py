"""Exports round-trip through the readers of other tools: gtsam.readG2o, evo's TUM and KITTI readers."""

from __future__ import annotations

import subprocess
import sys

import gtsam
import numpy as np
import pytest
from evo.tools import file_interface

from factors.builders import graph_from_records, pose3_from_msg
from factors.records import FactorKind
from msn_backend.export import ExportFormat, export, export_dot
from msn_backend.inspect import load_run
from tests.conftest import REPO
from tests.msn_backend.inspect_sessions import FALSE_LOOP, circle_session

pytestmark = pytest.mark.timeout(300)


@pytest.fixture(scope="module")
def view(tmp_path_factory):
    run = tmp_path_factory.mktemp("export") / "run"
    circle_session(run, loop_kernel_none=True)  # g2o has no robust kernels: compare like with like
    return load_run(run)


def test_g2o_round_trip_through_gtsam(view, tmp_path):
    path = tmp_path / "graph.g2o"
    path.write_text(export(view, ExportFormat.G2O))
    graph, initial = gtsam.readG2o(str(path), True)
    between = [r for r in view.snapshot.records if r.is_between]
    assert graph.size() == len(between) == 89
    # Integer vertex ids, as g2o's own tools read them, each named in a comment line.
    keys = view.snapshot.keys
    assert sorted(int(k) for k in initial.keys()) == list(range(len(keys)))
    text = path.read_text()
    assert all(f"# VERTEX {i} {view.describe(k)} {k}\n" in text for i, k in enumerate(keys))
    # The same error at the same values: measurements, keys and information order all survived.
    ours = graph_from_records(between)
    assert graph.error(initial) == pytest.approx(ours.error(view.values), rel=1e-9)
    renamed = gtsam.Values()
    for i, k in enumerate(keys):
        renamed.insert(i, view.values.atPose3(k))
    assert graph.error(renamed) == pytest.approx(ours.error(view.values), rel=1e-9)
    # Noise in GTSAM order [rot, trans] again after the [trans, rot] information of the file.
    f0 = graph.at(0)
    np.testing.assert_allclose(
        np.asarray(f0.noiseModel().covariance()), np.asarray(between[0].covariance).reshape(6, 6), rtol=1e-9
    )
    assert [keys[i] for i in f0.keys()] == between[0].keys
    assert gtsam.Pose3.equals(f0.measured(), pose3_from_msg(between[0].measurement), 1e-12)
    prior_key = next(r.keys[0] for r in view.snapshot.records if r.kind is FactorKind.PRIOR)
    assert f"FIX {keys.index(prior_key)}" in text


def test_tum_and_kitti_read_back_with_evo(view, tmp_path):
    tum = tmp_path / "t.tum"
    tum.write_text(export(view, ExportFormat.TUM))
    traj = file_interface.read_tum_trajectory_file(str(tum))
    _, stamps, rows = view.trajectory("r1")
    assert traj.num_poses == len(rows) == 80
    np.testing.assert_allclose(traj.timestamps, 1.0 + 0.1 * np.arange(80), atol=1e-9)  # keyframe stamps
    np.testing.assert_allclose(traj.positions_xyz, rows[:, :3], atol=1e-8)
    np.testing.assert_allclose(np.abs(traj.orientations_quat_wxyz), np.abs(rows[:, [6, 3, 4, 5]]), atol=1e-8)
    kitti = tmp_path / "t.kitti"
    kitti.write_text(export(view, ExportFormat.KITTI))
    path = file_interface.read_kitti_poses_file(str(kitti))
    assert path.num_poses == 80
    for T_evo, row in zip(path.poses_se3[::9], rows[::9], strict=True):
        T = gtsam.Pose3(gtsam.Rot3.Quaternion(row[6], *row[3:6]), row[:3]).matrix()
        np.testing.assert_allclose(T_evo, T, atol=1e-8)
    with pytest.raises(ValueError, match="no robot 'r5'"):
        export(view, ExportFormat.TUM, robot="r5")


def test_dot_shows_edges_by_kind_and_the_rejected_loop(view):
    dot = export_dot(view)
    assert dot.startswith("graph msn {") and dot.rstrip().endswith("}")
    assert dot.count('color="gray40"') == 79 and dot.count('color="forestgreen"') == 10
    q, m = FALSE_LOOP
    assert f'"x:r1:{q}" -- "x:r1:{m}" [color="red", style=dashed' in dot
    # Nodes sit at the estimate (points, 36 per metre).
    first = view.snapshot.keys[0]
    row = view.pose_row(first)
    assert f'"{view.describe(first)}" [label="{view.describe(first)}", pos="{row[0] * 36:.1f},{row[1] * 36:.1f}"' in dot
    # Beyond --max-factors the loops stay and the odometry thins, with a warning instead of a refusal.
    small = export_dot(view, max_factors=30)
    assert small.count('color="forestgreen"') == 10 and small.count('color="gray40"') == 20
    assert export_dot(view, max_factors=0).count(" -- ") == dot.count(" -- ")


def test_export_cli_to_stdout_and_file(view, tmp_path):
    run = str(view.run_dir)
    out = subprocess.run([sys.executable, "-m", "msn_backend.cli", "export", run, "--format", "tum"], cwd=REPO,
                         capture_output=True, text=True, timeout=120)  # fmt: skip
    assert out.returncode == 0, out.stderr
    assert len(out.stdout.strip().splitlines()) == 80
    target = tmp_path / "g.g2o"
    out = subprocess.run([sys.executable, "-m", "msn_backend.cli", "export", run, "--format", "g2o", "--output",
                          str(target)], cwd=REPO, capture_output=True, text=True, timeout=120)  # fmt: skip
    assert out.returncode == 0 and out.stdout == "" and target.read_text().count("EDGE_SE3:QUAT") == 89
