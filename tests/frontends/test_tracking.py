"""Optical-flow tracker: keyframe selection, PnP on synthetic shifts, covariances, pose updates, and accuracy on
the Open3D living-room frames against their reference poses (bounds set from measured values with margin)."""

from __future__ import annotations

import dataclasses

import cv2
import gtsam
import numpy as np
import pytest

from benchmarks.loops import ate_m
from benchmarks.tracking import track_frames
from frontends.datasets import PRIMESENSE, RGBDFolder
from frontends.tracking import (
    RelativeMeasurement,
    Tracker,
    TrackerConfig,
    WindowMode,
    relative_covariance,
    stereo_depth_m,
    window_marginals,
)
from msn_backend.schema import Array, PoseUpdate, RelativeKind, RelativePose, decode, encode
from tests.conftest import DATA

LIVINGROOM = DATA / "rgbd" / "open3d_livingroom1_clean_micro"


@pytest.fixture(scope="module")
def livingroom() -> RGBDFolder:
    if not (LIVINGROOM / "test_scene" / "trajectory.log").is_file():
        pytest.skip(f"{LIVINGROOM} not present (real data lives in ../shared/data)")
    return RGBDFolder(LIVINGROOM)


def _texture(h: int = 480, w: int = 640, seed: int = 0) -> np.ndarray:
    """Band-limited random texture (DIS needs gradients at every scale it uses)."""
    rng = np.random.default_rng(seed)
    img = np.zeros((h, w), np.float32)
    for sigma, amp in [(1.5, 0.5), (4.0, 1.0), (12.0, 1.5)]:
        img += amp * cv2.GaussianBlur(rng.standard_normal((h, w)).astype(np.float32), (0, 0), sigma)
    img = (img - img.min()) / (img.max() - img.min()) * 255
    return np.repeat(img.astype(np.uint8)[:, :, None], 3, axis=2)


def _shifted(rgb: np.ndarray, dx: float) -> np.ndarray:
    """The image content moved right by ``dx`` px (a camera moving left in front of a fronto-parallel plane)."""
    M = np.float32([[1, 0, dx], [0, 1, 0]])
    return cv2.warpAffine(rgb, M, (rgb.shape[1], rgb.shape[0]), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)


# -- synthetic ----------------------------------------------------------------------------------------------


@pytest.mark.parametrize(("shift_px", "keyframe"), [(1.0, False), (2.0, False), (3.5, True), (6.0, True)])
def test_keyframe_when_mean_flow_exceeds_tau(shift_px, keyframe):
    rgb = _texture()
    depth = np.full((480, 640), 2.0, np.float32)
    tracker = Tracker(PRIMESENSE, TrackerConfig(tau_flow_px=2.5))
    tracker.track(rgb, depth, 0)
    r = tracker.track(_shifted(rgb, shift_px), depth, 1)
    assert r.mean_flow_px == pytest.approx(shift_px, abs=0.4)
    assert r.is_keyframe is keyframe
    assert tracker.keyframes == (2 if keyframe else 1)
    # image content moving right by s px at depth z: the camera moved by -s z / fx along x
    T_kf_cam = tracker.trajectory()[1][1]
    assert T_kf_cam[0, 3] == pytest.approx(-shift_px * 2.0 / PRIMESENSE.fx, abs=1e-3)
    assert np.abs(T_kf_cam[1:3, 3]).max() < 1e-3
    assert np.degrees(np.arccos(np.clip((np.trace(T_kf_cam[:3, :3]) - 1) / 2, -1, 1))) < 0.1


def test_config_rejects_nonsense():
    with pytest.raises(ValueError):
        TrackerConfig(tau_flow_px=0.0)
    with pytest.raises(ValueError):
        TrackerConfig(window=1)


def test_relative_covariance_matches_sampling():
    """The joint-marginal -> relative-covariance map agrees with Monte-Carlo sampling of right perturbations."""
    rng = np.random.default_rng(1)
    T_i = gtsam.Pose3(gtsam.Rot3.Rodrigues(0.1, -0.3, 0.2), np.array([1.0, 2.0, 0.5]))
    T_j = gtsam.Pose3(gtsam.Rot3.Rodrigues(-0.2, 0.1, 0.4), np.array([1.5, 1.0, 0.2]))
    A = rng.standard_normal((12, 12)) * 1e-3
    joint = A @ A.T + 1e-7 * np.eye(12)
    cov = relative_covariance(T_i.matrix(), T_j.matrix(), joint)
    T_ij = T_i.between(T_j)
    xs = rng.multivariate_normal(np.zeros(12), joint, size=20000)
    d = np.array([T_ij.localCoordinates(T_i.retract(x[:6]).between(T_j.retract(x[6:]))) for x in xs])
    assert np.allclose(np.cov(d.T), cov, atol=0.05 * np.abs(cov).max())


def test_window_marginals_survive_an_edge_that_sees_too_little():
    """An edge with no information along x (a textureless view): LM copes, plain marginals would raise."""
    graph = gtsam.NonlinearFactorGraph()
    graph.add(gtsam.PriorFactorPose3(0, gtsam.Pose3(), gtsam.noiseModel.Isotropic.Sigma(6, 1e-3)))
    information = np.diag([1e4, 1e4, 1e4, 0.0, 1e4, 1e4])
    graph.add(gtsam.BetweenFactorPose3(0, 1, gtsam.Pose3(), gtsam.noiseModel.Gaussian.Information(information)))
    values = gtsam.Values()
    values.insert(0, gtsam.Pose3())
    values.insert(1, gtsam.Pose3())
    with pytest.raises(RuntimeError):
        gtsam.Marginals(graph, values)
    cov = window_marginals(graph, values, [0, 1]).marginalCovariance(1)
    assert np.all(np.isfinite(cov))
    assert cov[3, 3] > 1.0 and cov[4, 4] < 1e-3  # the unseen direction is wide, the seen ones stay tight


def test_stereo_depth_of_a_shifted_pair():
    left = cv2.cvtColor(_texture(), cv2.COLOR_RGB2GRAY)
    right = np.roll(left, -16, axis=1)  # disparity 16 px everywhere
    depth = stereo_depth_m(left, right, fx=500.0, baseline_m=0.1)
    inner = depth[50:-50, 200:-50]
    assert np.median(inner[inner > 0]) == pytest.approx(500.0 * 0.1 / 16, rel=0.02)


# -- real frames ---------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def first90(livingroom):
    """Frames 0..89 through the windowed tracker and the no-window baseline (same tracker, same flows)."""
    idx = list(range(90))
    ours, _, _ = track_frames(livingroom, idx, TrackerConfig())
    base, _, _ = track_frames(livingroom, idx, TrackerConfig(mode=WindowMode.FRAME_TO_KEYFRAME))
    gt = livingroom.T_world_cam[idx]
    return ours, base, ate_m(gt, ours.trajectory()[1]), ate_m(gt, base.trajectory()[1])


def test_window_tracker_is_accurate_on_livingroom(first90):
    _, _, ate, _ = first90
    assert ate < 0.008  # measured 0.0047 m over 90 frames (all frames evaluated, SE(3)-aligned)


def test_window_beats_frame_to_keyframe(first90):
    ours, base, ate, ate_base = first90
    assert ours.keyframes == base.keyframes  # same keyframes: the difference is the window alone
    assert ate < 0.7 * ate_base  # measured 0.0047 vs 0.0102 m


def test_stride3_meets_the_goal(livingroom):
    idx = list(range(0, len(livingroom), 3))
    tracker, _, _ = track_frames(livingroom, idx, TrackerConfig())
    assert ate_m(livingroom.T_world_cam[idx], tracker.trajectory()[1]) <= 0.015  # measured 0.0101 m


def test_keyframes_follow_the_flow_threshold(livingroom):
    cfg = TrackerConfig(tau_flow_px=6.0)
    tracker = Tracker(livingroom.intrinsics, cfg)
    results = [tracker.track(f.rgb, f.depth_m, f.index) for f in (livingroom[i] for i in range(40))]
    kf = [r for r in results[1:] if r.is_keyframe]
    other = [r for r in results[1:] if not r.is_keyframe]
    assert kf and other
    assert all(r.mean_flow_px > cfg.tau_flow_px for r in kf)
    assert all(r.mean_flow_px <= cfg.tau_flow_px for r in other)
    assert [r.keyframe_id for r in kf] == list(range(1, len(kf) + 1))


def test_relatives_have_spd_covariances_and_encode(livingroom):
    tracker = Tracker(livingroom.intrinsics, TrackerConfig())
    rels: list[RelativeMeasurement] = []
    for f in livingroom.frames(step=2):
        if f.index >= 50:
            break
        rels += tracker.track(f.rgb, f.depth_m, f.index, f.stamp_ns).relatives
    kinds = {m.kind for m in rels}
    assert kinds == {RelativeKind.ODOMETRY, RelativeKind.LOOP}
    odo = [m for m in rels if m.kind is RelativeKind.ODOMETRY]
    assert [(m.from_id, m.to_id) for m in odo] == [(i, i + 1) for i in range(len(odo))]
    assert all(m.to_id - m.from_id > 1 for m in rels if m.kind is RelativeKind.LOOP)
    for m in rels:
        C = m.covariance
        assert C.shape == (6, 6)
        assert np.allclose(C, C.T, atol=0, rtol=0)
        assert np.linalg.eigvalsh(C).min() > 0
        # the relative pose agrees with the (final) keyframe poses to within the window's later refinement
        T = np.linalg.inv(tracker.T_world_kf[m.from_id]) @ tracker.T_world_kf[m.to_id]
        assert np.abs(T[:3, 3] - m.T_from_to[:3, 3]).max() < 0.01
    msg = rels[0].to_message(source="tracker", seq=7, stamp_ns=123, robot="r0")
    back = decode(encode(msg), RelativePose)
    assert back.kind is RelativeKind.ODOMETRY and back.seq == 7
    assert np.allclose(np.reshape(back.covariance, (6, 6)), rels[0].covariance)


def test_pose_update_moves_the_reference_frame(livingroom):
    """A backend correction re-anchors the tracker: later poses come out in the corrected frame."""
    frames = [livingroom[i] for i in range(0, 30, 3)]
    tracker = Tracker(livingroom.intrinsics, TrackerConfig())
    twin = Tracker(livingroom.intrinsics, TrackerConfig())  # the same frames, no update
    for f in frames[:6]:
        tracker.track(f.rgb, f.depth_m, f.index)
        twin.track(f.rgb, f.depth_m, f.index)
    # the backend moved everything by a rigid correction, and knows all keyframes but the newest
    T_corr = gtsam.Pose3(gtsam.Rot3.Yaw(0.3), np.array([1.0, -2.0, 0.5])).matrix()
    ids = sorted(tracker.T_world_kf)[:-1]
    rows = []
    for i in ids:
        p = gtsam.Pose3(T_corr @ tracker.T_world_kf[i])
        q = p.rotation().toQuaternion()
        rows.append([*p.translation(), q.x(), q.y(), q.z(), q.w()])
    before = {i: T.copy() for i, T in tracker.T_world_kf.items()}
    update = PoseUpdate(graph_version=1, robot="r0", ids=ids, poses=Array.from_numpy(np.array(rows)))
    assert tracker.apply_pose_update(update) == len(ids)
    for i, T in before.items():  # named ones take the update, the newest follows rigidly
        assert np.allclose(tracker.T_world_kf[i], T_corr @ T, atol=1e-9)
    for f in frames[6:]:
        r = tracker.track(f.rgb, f.depth_m, f.index)
        r_twin = twin.track(f.rgb, f.depth_m, f.index)
        assert np.allclose(r.T_world_cam, T_corr @ r_twin.T_world_cam, atol=1e-4)


def _rotation_error(T: np.ndarray) -> float:
    R = T[:3, :3]
    return float(np.abs(R.T @ R - np.eye(3)).max())


def test_pose_updates_keep_keyframe_poses_rigid(livingroom):
    """A correction is composed with poses that went through float products; its rounding must not compound.

    A keyframe the backend does not know yet moves with the correction, update after update, and so did its
    rounding: it grew with each update until the window's poses were no rotations at all (a demo crashed in the
    window's marginals). Here every pose starts 1e-7 away from a rotation, the way such drift begins.
    """
    tracker = Tracker(livingroom.intrinsics, TrackerConfig())
    for i in range(0, 18, 3):
        f = livingroom[i]
        tracker.track(f.rgb, f.depth_m, f.index)
    for kf in tracker.window:
        kf.T_world_kf = kf.T_world_kf.copy()
        kf.T_world_kf[:3, :3] *= 1 + 1e-7
        tracker.T_world_kf[kf.id] = kf.T_world_kf
    ids = sorted(tracker.T_world_kf)[:-2]  # the backend lags two keyframes behind
    rows = []
    for i in ids:
        p = gtsam.Pose3(gtsam.Rot3.ClosestTo(tracker.T_world_kf[i][:3, :3]), tracker.T_world_kf[i][:3, 3])
        q = p.rotation().toQuaternion()
        rows.append([*p.translation(), q.x(), q.y(), q.z(), q.w()])
    update = PoseUpdate(graph_version=1, robot="r0", ids=ids, poses=Array.from_numpy(np.array(rows)))
    tracker.apply_pose_update(update)
    assert max(_rotation_error(kf.T_world_kf) for kf in tracker.window) < 1e-12
    f = livingroom[18]
    tracker.track(f.rgb, f.depth_m, f.index)
    assert max(_rotation_error(T) for T in tracker.T_world_kf.values()) < 1e-12


def test_frame_to_keyframe_mode_sends_only_odometry(livingroom):
    cfg = dataclasses.replace(TrackerConfig(), mode=WindowMode.FRAME_TO_KEYFRAME)
    tracker = Tracker(livingroom.intrinsics, cfg)
    kinds = set()
    for f in livingroom.frames(step=3):
        if f.index >= 30:
            break
        kinds |= {m.kind for m in tracker.track(f.rgb, f.depth_m, f.index).relatives}
    assert kinds == {RelativeKind.ODOMETRY}
