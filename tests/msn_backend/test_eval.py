"""Evaluation on real trajectories with evo, and a COLMAP reference with pycolmap (CPU)."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest
from evo.core.trajectory import PoseTrajectory3D
from evo.tools import file_interface

from msn_backend.evaluation import (
    Alignment,
    ColmapOptions,
    Metric,
    PoseRelation,
    TrajectoryFormat,
    colmap_reference,
    evaluate,
    evaluate_against_colmap,
)
from tests.conftest import DATA, REPO, data_file

pytestmark = pytest.mark.timeout(300)
EVO = "trajectories/evo_test_data"


def cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "msn_backend.cli", *args], cwd=REPO, capture_output=True, text=True, timeout=240
    )


def shifted_tum(src, dst, offset, rotate_deg: float = 0.0):
    """The same trajectory moved by a fixed world offset (and optionally turned about z)."""
    traj = file_interface.read_tum_trajectory_file(str(src))
    T = np.eye(4)
    c, s = np.cos(np.radians(rotate_deg)), np.sin(np.radians(rotate_deg))
    T[:2, :2] = [[c, -s], [s, c]]
    T[:3, 3] = offset
    traj.transform(T)
    file_interface.write_tum_trajectory_file(str(dst), traj)
    return dst


def test_ate_of_a_trajectory_against_itself_is_zero():
    gt = data_file(f"{EVO}/freiburg1_xyz-groundtruth.txt")
    res = evaluate(Metric.ATE, gt, gt, alignment=Alignment.NONE)
    assert res.poses_matched == res.poses_reference == 3000
    assert res.stats["rmse"] == pytest.approx(0.0, abs=1e-12) and res.stats["max"] == pytest.approx(0.0, abs=1e-12)
    rpe = evaluate(Metric.RPE, gt, gt, alignment=Alignment.SE3, pose_relation=PoseRelation.ROTATION_ANGLE)
    assert rpe.stats["rmse"] == pytest.approx(0.0, abs=1e-5)


def test_ate_against_a_known_offset(tmp_path):
    gt = data_file(f"{EVO}/freiburg1_xyz-groundtruth.txt")
    est = shifted_tum(gt, tmp_path / "shifted.tum", [0.3, -0.4, 0.0])  # 0.5 m
    res = evaluate(Metric.ATE, est, gt, alignment=Alignment.NONE)
    assert res.stats["rmse"] == pytest.approx(0.5, abs=1e-6)
    assert res.stats["min"] == pytest.approx(0.5, abs=1e-6) and res.stats["max"] == pytest.approx(0.5, abs=1e-6)
    # SE(3) alignment removes a rigid offset; RPE never sees one.
    assert evaluate(Metric.ATE, est, gt, alignment=Alignment.SE3).stats["rmse"] < 1e-6
    assert evaluate(Metric.RPE, est, gt, alignment=Alignment.NONE).stats["rmse"] < 1e-6
    turned = shifted_tum(gt, tmp_path / "turned.tum", [0.0, 0.0, 0.0], rotate_deg=30.0)
    assert evaluate(Metric.ATE, turned, gt, alignment=Alignment.NONE).stats["rmse"] > 0.05
    assert evaluate(Metric.ATE, turned, gt, alignment=Alignment.SE3).stats["rmse"] < 1e-6


def test_real_estimates_in_tum_kitti_and_euroc(tmp_path):
    tum = evaluate(Metric.ATE, data_file(f"{EVO}/freiburg1_xyz-rgbdslam.txt"),
                   data_file(f"{EVO}/freiburg1_xyz-groundtruth.txt"))  # fmt: skip
    assert tum.poses_matched > 700 and 0.005 < tum.stats["rmse"] < 0.05
    kitti_est, kitti_gt = data_file(f"{EVO}/KITTI_00_ORB.txt"), data_file(f"{EVO}/KITTI_00_gt.txt")
    kitti = evaluate(Metric.ATE, kitti_est, kitti_gt, TrajectoryFormat.KITTI, Alignment.SIM3)
    assert kitti.poses_matched == 4541 and 0.3 < kitti.stats["rmse"] < 5.0 and kitti.scale != 1.0
    euroc = evaluate(Metric.ATE, data_file(f"{EVO}/V102.txt"), data_file(f"{EVO}/V102_groundtruth.csv"),
                     ref_format=TrajectoryFormat.EUROC)  # fmt: skip
    assert euroc.poses_matched > 700 and euroc.stats["rmse"] < 0.5
    short = tmp_path / "short.kitti"
    short.write_text("".join(kitti_gt.read_text().splitlines(keepends=True)[:100]))
    with pytest.raises(ValueError, match="pair by index"):  # KITTI has no stamps: lengths must agree
        evaluate(Metric.ATE, kitti_est, short, TrajectoryFormat.KITTI)
    with pytest.raises(ValueError, match="KITTI_00_gt.txt: not a tum trajectory"):
        evaluate(Metric.ATE, kitti_est, kitti_gt, TrajectoryFormat.KITTI, ref_format=TrajectoryFormat.TUM)


def test_eval_cli_prints_a_table_and_json_last(tmp_path):
    gt = data_file(f"{EVO}/freiburg1_xyz-groundtruth.txt")
    est = shifted_tum(gt, tmp_path / "shifted.tum", [0.0, 0.0, 0.25])
    out = cli("eval", "ate", str(est), str(gt), "--align", "none", "--json")
    assert out.returncode == 0, out.stderr
    res = json.loads(out.stdout.strip().splitlines()[-1])
    assert res["metric"] == "ate" and res["alignment"] == "none"
    assert res["stats"]["rmse"] == pytest.approx(0.25, abs=1e-6)
    table = cli("eval", "rpe", str(est), str(gt), "--delta", "5")
    assert table.returncode == 0 and "RPE" in table.stdout and "rmse" in table.stdout
    missing = cli("eval", "ate", str(tmp_path / "nope.tum"), str(gt))
    assert missing.returncode == 1 and "nope.tum" in missing.stderr


FOX = DATA / "images" / "instant_ngp_fox" / "images"


@pytest.mark.slow
@pytest.mark.skipif(not FOX.is_dir(), reason=f"{FOX} not present (real data lives in ../shared/data)")
def test_colmap_reference_registers_most_fox_images(tmp_path):
    """pycolmap on the CPU, downscaled to 480 px, sequential matching: about 40 s on 2 cores."""
    ref = colmap_reference(FOX, ColmapOptions(max_image_size=480, max_features=1024), work_dir=tmp_path / "colmap")
    assert len(ref.images) == 50
    assert len(ref.registered) >= 40, ref.summary()
    assert ref.points3d > 1000
    # An estimate that is the reference under a known similarity aligns back onto it with Sim(3).
    traj = ref.trajectory
    all_poses = [np.eye(4)] * len(ref.images)
    for stamp, T in zip(traj.timestamps.astype(int), traj.poses_se3, strict=True):
        all_poses[stamp] = T
    scale, R_sim = 2.5, np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    t_sim = np.array([3.0, -1.0, 0.5])
    moved = []
    for T in all_poses:  # T_est_cam = S * T_ref_cam, with S = (scale, R_sim, t_sim)
        M = np.eye(4)
        M[:3, :3] = R_sim @ T[:3, :3]
        M[:3, 3] = scale * R_sim @ T[:3, 3] + t_sim
        moved.append(M)
    est = PoseTrajectory3D(poses_se3=moved, timestamps=np.arange(len(moved), dtype=float))
    est_file = tmp_path / "est.tum"
    file_interface.write_tum_trajectory_file(str(est_file), est)
    res = evaluate_against_colmap(ref, est_file)
    assert res.poses_matched == len(ref.registered)
    assert res.scale == pytest.approx(1 / scale, rel=1e-6) and res.stats["rmse"] < 1e-6
    unaligned = evaluate_against_colmap(ref, est_file, alignment=Alignment.NONE)
    assert unaligned.stats["rmse"] > 1.0


def _keyframe_estimate(T_ref: list[np.ndarray], every: int, fps: float, tmp_path, seed: int = 0):
    """Every ``every``-th frame, at its stamp ``i / fps``, moved rigidly and with 1 cm of noise: what a replay's
    keyframes look like against the dataset's per-frame reference."""
    rng = np.random.default_rng(seed)
    idx = list(range(0, len(T_ref), every))
    offset = np.eye(4)
    offset[:3, 3] = [5.0, -2.0, 1.0]
    poses = []
    for i in idx:
        T = offset @ T_ref[i]
        T[:3, 3] += rng.normal(0, 0.01, 3)
        poses.append(T)
    path = tmp_path / "keyframes.tum"
    file_interface.write_tum_trajectory_file(
        str(path), PoseTrajectory3D(poses_se3=poses, timestamps=np.array(idx) / fps)
    )
    return path, len(idx)


def test_keyframes_are_scored_against_a_datasets_own_reference_by_stamp(tmp_path):
    from frontends.datasets import read_log_trajectory
    from frontends.readers import _log_file  # the trajectory the dataset reader itself takes

    room = DATA / "rgbd" / "open3d_livingroom1_clean_micro"
    if not room.is_dir():
        pytest.skip(f"{room} not present")
    log = _log_file(room)
    est, n = _keyframe_estimate(list(read_log_trajectory(log)), 5, 30.0, tmp_path)
    direct = evaluate(Metric.ATE, est, log)  # the .log as it is: frames at i / 30 s, as the reader stamps them
    assert direct.poses_matched == n and direct.stats["rmse"] < 0.03
    # The same reference written out by the front-end's dataset command scores the same.
    tum = tmp_path / "reference.tum"
    out = subprocess.run([sys.executable, "-m", "frontends.cli", "dataset", str(room), "--export-reference", str(tum)],
                         cwd=REPO, capture_output=True, text=True, timeout=120)  # fmt: skip
    assert out.returncode == 0, out.stderr
    assert json.loads(out.stdout)["reference_poses"] == len(read_log_trajectory(log))
    exported = evaluate(Metric.ATE, est, tum)
    assert exported.poses_matched == n and exported.stats["rmse"] == pytest.approx(direct.stats["rmse"], rel=1e-6)


def test_a_kitti_reference_per_frame_scores_keyframes_with_its_frame_rate(tmp_path):
    gt = data_file("trajectories/kitti_odometry_gt/05.txt")
    poses = list(file_interface.read_kitti_poses_file(str(gt)).poses_se3)[:400]
    ref = tmp_path / "05.txt"
    file_interface.write_kitti_poses_file(str(ref), file_interface.PosePath3D(poses_se3=poses))
    est, n = _keyframe_estimate(poses, 4, 10.0, tmp_path)
    with pytest.raises(ValueError, match="pair by index"):
        evaluate(Metric.ATE, est, ref)  # 100 keyframes, 400 frames, and no stamps to pair them by
    res = evaluate(Metric.ATE, est, ref, fps=10.0)
    assert res.poses_matched == n and res.stats["rmse"] < 0.03


def test_a_nerf_transforms_json_is_a_reference_as_its_reader_poses_it(tmp_path):
    from frontends.datasets import MissingImage, NerfTransforms

    fox = DATA / "images" / "instant_ngp_fox" / "transforms.json"
    if not fox.is_file():
        pytest.skip(f"{fox} not present")
    scene = NerfTransforms(fox, missing=MissingImage.SKIP)
    est, n = _keyframe_estimate([scene.reference(i)[1] for i in range(len(scene))], 3, 30.0, tmp_path)
    res = evaluate(Metric.ATE, est, fox)
    assert res.poses_matched == n and res.stats["rmse"] < 0.03
