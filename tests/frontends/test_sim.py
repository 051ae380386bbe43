import json
import math
import time

import gtsam
import numpy as np
import pytest

from frontends.cli import main as frontend_main
from frontends.sim import (
    FalseKind,
    SimConfig,
    Simulator,
    TrajectoryFormat,
    exp_se3,
    inv_se3,
    read_trajectory,
)
from msn_backend import schema
from msn_backend.schema import Keyframe, RelativeKind, RelativePose
from tests.conftest import data_file

KITTI = "trajectories/kitti_odometry_gt/{}.txt"


def kitti(seq: str) -> np.ndarray:
    return read_trajectory(data_file(KITTI.format(seq)), TrajectoryFormat.KITTI)


@pytest.fixture(scope="module")
def sim05() -> Simulator:
    """KITTI 05, first 1600 poses: ~600 keyframes and ~110 true revisits, in well under a second."""
    return Simulator(kitti("05")[:1600], SimConfig(outliers=0.3))


@pytest.fixture(scope="module")
def sim00() -> tuple[Simulator, float]:
    t0 = time.perf_counter()
    sim = Simulator(kitti("00"), SimConfig(outliers=0.5))
    return sim, time.perf_counter() - t0


def kabsch(p_a: np.ndarray, p_b: np.ndarray) -> np.ndarray:
    """T_a_b minimising |p_a - T_a_b p_b| over corresponding rows (Umeyama without scale)."""
    p_a, p_b = p_a.astype(float), p_b.astype(float)
    ma, mb = p_a.mean(axis=0), p_b.mean(axis=0)
    U, _, Vt = np.linalg.svd((p_b - mb).T @ (p_a - ma))
    d = np.sign(np.linalg.det(Vt.T @ U.T))
    R = Vt.T @ np.diag([1.0, 1.0, d]) @ U.T
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, ma - R @ mb
    return T


def register(sim: Simulator, q: int, m: int) -> tuple[np.ndarray, int]:
    """T_query_match from the features two keyframes share, as 3D-3D verification would find it."""
    oq, om = sim.observations[q], sim.observations[m]
    _, iq, im = np.intersect1d(oq.landmark_ids, om.landmark_ids, return_indices=True)
    return kabsch(oq.points_cam[iq], om.points_cam[im]), len(iq)


# -- trajectories ----------------------------------------------------------------------------------------


def test_read_kitti_matches_loadtxt():
    path = data_file(KITTI.format("07"))
    T = read_trajectory(path, "kitti")
    raw = np.loadtxt(path).reshape(-1, 3, 4)
    assert T.shape == (len(raw), 4, 4)
    np.testing.assert_allclose(T[:, :3, :], raw, atol=1e-5)
    np.testing.assert_allclose(
        np.swapaxes(T[:, :3, :3], 1, 2) @ T[:, :3, :3], np.broadcast_to(np.eye(3), (len(T), 3, 3)), atol=1e-12
    )


def test_read_tum(tmp_path):
    s = math.sqrt(0.5)
    path = tmp_path / "traj.tum"
    path.write_text(
        "# timestamp tx ty tz qx qy qz qw\n"
        "0.0 0 0 0 0 0 0 1\n"
        "\n"
        f"0.1 1 2 3 0 0 {s} {s}\n"
        "0.2 4 5 6 0 0 0 -2\n"  # unnormalised quaternion, identity rotation
    )
    T = read_trajectory(path, TrajectoryFormat.TUM)
    assert T.shape == (3, 4, 4)
    np.testing.assert_allclose(T[0], np.eye(4), atol=1e-12)
    np.testing.assert_allclose(T[1, :3, 3], [1, 2, 3])
    np.testing.assert_allclose(T[1, :3, :3], [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-12)  # 90 deg about z
    np.testing.assert_allclose(T[2, :3, :3], np.eye(3), atol=1e-12)
    from evo.tools import file_interface

    plain = tmp_path / "plain.tum"  # evo takes neither comments nor blank lines
    plain.write_text("".join(line + "\n" for line in path.read_text().splitlines() if line and line[0] != "#"))
    ref = file_interface.read_tum_trajectory_file(str(plain))
    np.testing.assert_allclose(T, np.stack(ref.poses_se3), atol=1e-12)


@pytest.mark.parametrize(
    "fmt, text, line, reason",
    [
        ("tum", "# c\n0 0 0 0 0 0 0 1\n0.1 0 0 0 0 0 1\n", 3, "expected 8 numbers"),
        ("tum", "0 0 0 0 0 0 0 1\n0.1 0 0 x 0 0 0 1\n", 2, "could not convert"),
        ("tum", "0 0 0 0 0 0 0 0\n", 1, "zero norm"),
        ("tum", "0 0 nan 0 0 0 0 1\n", 1, "non-finite"),
        ("kitti", "1 0 0 0 0 1 0 0 0 0 1 0\n1 0 0 0 0 1 0 0 0 0 1\n", 2, "expected 12 numbers"),
    ],
)
def test_read_trajectory_rejects_malformed_line(tmp_path, fmt, text, line, reason):
    path = tmp_path / "bad.txt"
    path.write_text(text)
    with pytest.raises(ValueError, match=rf"bad\.txt:{line}: .*{reason}"):
        read_trajectory(path, fmt)


def test_read_trajectory_rejects_non_rotation(tmp_path):
    path = tmp_path / "bad.txt"
    path.write_text("1 0 0 0 0 1 0 0 0 0 1 0\n2 0 0 0 0 1 0 0 0 0 1 0\n")
    with pytest.raises(ValueError, match="pose 1 is not a rotation"):
        read_trajectory(path, "kitti")


def test_config_rejects_bad_values():
    with pytest.raises(ValueError, match="outliers"):
        SimConfig(outliers=0.95)
    with pytest.raises(ValueError, match="seed"):
        SimConfig(seed=-1)


# -- simulator -------------------------------------------------------------------------------------------


def encoded(sim: Simulator) -> list[bytes]:
    return [schema.encode(m) for b in sim.batches() for m in b]


def test_deterministic_for_a_seed():
    T = kitti("05")[:1600]
    a = encoded(Simulator(T, SimConfig(seed=3, outliers=0.3)))
    b = encoded(Simulator(T, SimConfig(seed=3, outliers=0.3)))
    c = encoded(Simulator(T, SimConfig(seed=4, outliers=0.3)))
    assert a == b
    assert len(a) == len(b) > 500
    assert a != c


def test_exp_se3_is_gtsam_expmap():
    rng = np.random.default_rng(0)
    xi = rng.standard_normal((20, 6)) * [0.5, 0.5, 0.5, 2, 2, 2]
    xi[0] = 0.0
    xi[1, :3] = 1e-10
    for x, T in zip(xi, exp_se3(xi), strict=True):
        np.testing.assert_allclose(T, gtsam.Pose3.Expmap(x).matrix(), atol=1e-12)


def test_odometry_covariance_matches_the_applied_noise(sim05):
    xi = np.array(
        [
            gtsam.Pose3.Logmap(gtsam.Pose3(np.linalg.inv(gt) @ meas))
            for gt, meas in zip(sim05.gt_T_prev_cur, sim05.odom_T_prev_cur, strict=True)
        ]
    )
    var = np.stack([np.diag(c) for c in sim05.odom_covariance])
    whitened = (xi**2 / var).mean(axis=0)  # 1 where the covariance is right
    assert len(xi) > 500
    assert np.all((whitened > 0.5) & (whitened < 2.0)), whitened
    ratio = xi.var(axis=0) / var.mean(axis=0)
    assert np.all((ratio > 0.5) & (ratio < 2.0)), ratio
    # The sent odometry is what was measured, with that covariance, and the keyframes chain it.
    batches = sim05.batches()
    for k in (1, 100, len(batches) - 1):
        odo = batches[k][1]
        assert isinstance(odo, RelativePose) and odo.kind is RelativeKind.ODOMETRY
        assert (odo.from_id, odo.to_id) == (k - 1, k)
        np.testing.assert_allclose(np.reshape(odo.covariance, (6, 6)), sim05.odom_covariance[k - 1])
        np.testing.assert_allclose(batches[k][0].T_world_cam.t, sim05.odom_T_world_cam[k, :3, 3])


def test_global_descriptors_tell_revisits_from_far_places(sim00):
    sim, _ = sim00
    D = np.stack([o.descriptor for o in sim.observations])
    revisit = np.array([D[r.query_id] @ D[r.match_id] for r in sim.true_revisits])
    assert len(revisit) > 250
    assert (revisit >= 0.75).mean() >= 0.9, np.percentile(revisit, [5, 10, 50])
    rng = np.random.default_rng(0)
    t = sim.gt_T_world_cam[:, :3, 3]
    a, b = rng.integers(0, len(t), (2, 20000))
    far = np.linalg.norm(t[a] - t[b], axis=1) > 50
    far_cos = np.einsum("ij,ij->i", D[a[far]], D[b[far]])
    assert far.sum() > 10000
    assert (far_cos < 0.75).mean() >= 0.99


def test_kitti_00_in_full(sim00):
    """All of KITTI 00 generates fast, sees ~100-300 landmarks per keyframe and drifts tens of metres."""
    sim, seconds = sim00
    assert seconds < 30
    assert 1800 <= len(sim.keyframe_ids) <= 1900
    n = np.array([len(o.landmark_ids) for o in sim.observations])
    assert 100 <= np.median(n) <= 300 and n.min() >= 50
    err = np.linalg.norm(sim.odom_T_world_cam[:, :3, 3] - sim.gt_T_world_cam[:, :3, 3], axis=1)
    assert 10 < err.max() < 200


def test_false_candidates_match_the_outlier_ratio():
    T = kitti("05")[:1600]
    for outliers in (0.0, 0.2, 0.5):
        sim = Simulator(T, SimConfig(outliers=outliers))
        n_true = len(sim.true_revisits)
        n_false = len(sim.false_candidates)
        assert n_false == round(outliers / (1 - outliers) * n_true)
        counts = sim.false_counts()
        assert counts[FalseKind.LOOKALIKE] + counts[FalseKind.RANDOM_PAIR] == n_false
        # Half are look-alikes where the trajectory offers places for them (this slice: ~40), random pairs the rest.
        if outliers <= 0.2:
            assert counts[FalseKind.LOOKALIKE] == n_false // 2
        else:
            assert 30 <= counts[FalseKind.LOOKALIKE] <= n_false // 2
        if n_false:
            assert abs(n_false / (n_false + n_true) - outliers) <= 1 / (n_false + n_true)
        loops = [m for b in sim.batches() for m in b if isinstance(m, RelativePose) and m.kind is RelativeKind.LOOP]
        assert len(loops) == counts[FalseKind.RANDOM_PAIR]


def test_random_pairs_are_far_and_wrong(sim05):
    pairs = [c for c in sim05.false_candidates if c.kind is FalseKind.RANDOM_PAIR]
    assert pairs
    for c in pairs:
        assert c.query_id > c.match_id
        assert c.gt_distance_m >= 100
        assert np.linalg.norm(c.T_query_match[:3, 3]) < 15  # plausible: a few metres
        assert not sim05.is_true_loop(c.query_id, c.match_id, c.T_query_match)


def test_swapped_loops_are_the_same_measurements_written_older_to_newer():
    from msn_backend.loops import gates

    T = kitti("05")[:1600]
    straight, swapped = (Simulator(T, SimConfig(outliers=0.3, swap_loops=s)) for s in (False, True))

    def loops(sim):
        return [m for b in sim.batches() for m in b if isinstance(m, RelativePose) and m.kind is RelativeKind.LOOP]

    a, b = loops(straight), loops(swapped)
    assert a and len(a) == len(b)
    for la, lb in zip(a, b, strict=True):
        assert (lb.from_id, lb.to_id) == (la.to_id, la.from_id) and lb.from_id < lb.to_id
        Ta = gtsam.Pose3(gtsam.Rot3.Quaternion(la.T_from_to.q[3], *la.T_from_to.q[:3]), np.array(la.T_from_to.t))
        T_rev, cov_rev = gates.reversed_measurement(Ta, np.reshape(la.covariance, (6, 6)))
        Tb = gtsam.Pose3(gtsam.Rot3.Quaternion(lb.T_from_to.q[3], *lb.T_from_to.q[:3]), np.array(lb.T_from_to.t))
        assert Tb.equals(T_rev, 1e-9)
        np.testing.assert_allclose(np.reshape(lb.covariance, (6, 6)), cov_rev, atol=1e-12)


def test_lookalike_distance_is_configurable():
    sim = Simulator(kitti("05")[:1600], SimConfig(outliers=0.3, lookalike_distance_m=(2.0, 8.0)))
    near = [c for c in sim.false_candidates if c.kind is FalseKind.LOOKALIKE]
    assert near and all(2.0 <= c.gt_distance_m <= 8.0 + 1e-9 for c in near)


def test_lookalike_registers_to_a_wrong_pose_and_a_revisit_to_the_right_one(sim05):
    D = np.stack([o.descriptor for o in sim05.observations])
    looks = [c for c in sim05.false_candidates if c.kind is FalseKind.LOOKALIKE]
    assert len(looks) >= 10
    for c in looks:
        assert 10 <= c.gt_distance_m <= 50 and c.query_id - c.match_id > 50
        assert D[c.query_id] @ D[c.match_id] >= 0.8
        T, n = register(sim05, c.query_id, c.match_id)
        assert n >= 30
        np.testing.assert_allclose(T, c.T_query_match, atol=0.1)
        e_t, _ = sim05.loop_error(c.query_id, c.match_id, T)
        assert 5 < e_t < 60
        assert not sim05.is_true_loop(c.query_id, c.match_id, T)
    accepted = []
    for r in sim05.true_revisits:
        T, n = register(sim05, r.query_id, r.match_id)
        assert n >= 3
        accepted.append(sim05.is_true_loop(r.query_id, r.match_id, T))
    assert np.mean(accepted) >= 0.95
    # The ground-truth relative pose itself passes; a 3 m shift does not.
    r = sim05.true_revisits[0]
    gt = inv_se3(sim05.gt_T_world_cam[r.query_id]) @ sim05.gt_T_world_cam[r.match_id]
    assert sim05.is_true_loop(r.query_id, r.match_id, gt)
    shifted = gt.copy()
    shifted[:3, 3] += [3.0, 0.0, 0.0]
    assert not sim05.is_true_loop(r.query_id, r.match_id, shifted)
    assert sim05.is_true_loop(r.query_id, r.match_id, shifted, max_trans_err_m=3.5)


def test_local_descriptors_match_across_a_revisit(sim05):
    """Lowe-ratio matching of local descriptors recovers the shared landmarks, as verification needs."""
    correct = []
    for r in sim05.true_revisits[::5]:
        oq, om = sim05.observations[r.query_id], sim05.observations[r.match_id]
        d = np.linalg.norm(oq.descriptors[:, None, :] - om.descriptors[None, :, :], axis=2)
        order = np.argsort(d, axis=1)
        best, second = d[np.arange(len(d)), order[:, 0]], d[np.arange(len(d)), order[:, 1]]
        ok = best < 0.8 * second
        assert ok.sum() >= 30
        correct.append(np.mean(oq.landmark_ids[ok] == om.landmark_ids[order[ok, 0]]))
    assert np.mean(correct) >= 0.95


def test_messages_follow_the_schema(sim05):
    batches = sim05.batches(robot="r7", source="sim-test")
    assert len(batches) == len(sim05.keyframe_ids)
    seqs = []
    k_intr = sim05.intrinsics
    for k, batch in enumerate(batches):
        kf = batch[0]
        assert isinstance(kf, Keyframe) and kf.id == k and kf.stamp_ns == int(sim05.frame_indices[k]) * 100_000_000
        for msg in batch:
            assert msg.source == "sim-test" and msg.robot == "r7"
            again = schema.decode(schema.encode(msg), type(msg))
            assert again == msg
            seqs.append(msg.seq)
        f = kf.features
        kp, pts = f.keypoints.to_numpy(), f.points_cam.to_numpy()
        assert kp.dtype == np.float32 and f.descriptors.to_numpy().shape == (len(kp), 32)
        assert pts.dtype == np.float32 and f.has_depth.to_numpy().tolist() == [1] * len(kp)
        assert np.all((kp >= 0) & (kp < [k_intr.width, k_intr.height]))
        assert np.all(pts[:, 2] > 0) and np.all(np.linalg.norm(pts, axis=1) < 31)
        g = kf.descriptor.to_numpy()
        assert g.dtype == np.float32 and g.shape == (256,) and abs(np.linalg.norm(g) - 1) < 1e-5
        assert kf.descriptor_name == "sim-bow"
    assert seqs == list(range(len(seqs)))


def test_keyframes_see_what_the_camera_sees(sim05):
    """The features are the in-range landmarks in front of the camera and inside the image, and only those."""
    k = 200
    obs = sim05.observations[k]
    T_cam_world = inv_se3(sim05.gt_T_world_cam[k])
    p = sim05.landmarks_world @ T_cam_world[:3, :3].T + T_cam_world[:3, 3]
    K = sim05.intrinsics
    with np.errstate(divide="ignore", invalid="ignore"):
        u, v = K.fx * p[:, 0] / p[:, 2] + K.cx, K.fy * p[:, 1] / p[:, 2] + K.cy
    seen = (p[:, 2] >= 0.5) & (np.linalg.norm(p, axis=1) <= 30) & (u >= 0) & (u < K.width) & (v >= 0) & (v < K.height)
    assert set(np.flatnonzero(seen)) == set(obs.landmark_ids.tolist())
    np.testing.assert_allclose(obs.points_cam, p[obs.landmark_ids], atol=0.03 * 6 + 0.005 * 30 * 6)


def test_cli_dry_run(capsys):
    path = data_file(KITTI.format("07"))
    rc = frontend_main(["sim", str(path), "--format", "kitti", "--outliers", "0.5", "--seed", "2", "--dry-run"])
    assert rc == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["keyframes"] > 300 and summary["true_revisits"] > 0
    assert summary["messages"] == 2 * summary["keyframes"] - 1 + summary["false_candidates"]["random_pair"]
    assert sum(summary["false_candidates"].values()) == summary["true_revisits"]
    assert summary["all_acked"] is None


def test_cli_reports_a_malformed_trajectory(tmp_path, capsys):
    path = tmp_path / "bad.txt"
    path.write_text("0 0 0 0 0 0 1\n")
    assert frontend_main(["sim", str(path), "--format", "tum", "--dry-run"]) == 1
    assert "bad.txt:1" in capsys.readouterr().err


def test_keyframes_score_against_the_trajectory_file_per_frame_by_stamp(sim05, tmp_path):
    """The keyframes' stamps are their frames' (10 Hz), so ``eval ate EST 05.txt --fps 10`` pairs each keyframe with
    its frame of the KITTI file."""
    from evo.core.trajectory import PoseTrajectory3D
    from evo.tools import file_interface

    from msn_backend.evaluation import Metric, evaluate
    from msn_backend.geometry import matrix_from_pose

    kfs = [b[0] for b in sim05.batches()]
    est = tmp_path / "est.tum"
    poses = [matrix_from_pose(k.T_world_cam) for k in kfs]
    stamps = np.array([k.stamp_ns for k in kfs]) / 1e9
    file_interface.write_tum_trajectory_file(str(est), PoseTrajectory3D(poses_se3=poses, timestamps=stamps))
    ref = tmp_path / "05.txt"
    file_interface.write_kitti_poses_file(str(ref), file_interface.PosePath3D(poses_se3=list(kitti("05")[:1600])))
    res = evaluate(Metric.ATE, est, ref, fps=10.0)
    assert res.poses_matched == len(kfs) < 1600
    assert 0 < res.stats["rmse"] < 20  # the drifting odometry guesses (paired by keyframe index instead: >100 m)
