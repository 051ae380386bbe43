"""Geometric verification on synthetic scenes: two cameras 2 m and 10 deg apart looking at the same points."""

from __future__ import annotations

import dataclasses
import time

import gtsam
import numpy as np
import pytest

from msn_backend.config import LoopConfig
from msn_backend.loops.verify import FeatureSet, VerifyMethod, _skew, match_descriptors, verify
from msn_backend.schema import Array, Intrinsics, LocalFeatures

K = Intrinsics(fx=500.0, fy=500.0, cx=320.0, cy=240.0, width=640, height=480)
DIM = 64


def pose(yaw_deg: float, axis=(0.2, 1.0, 0.1), t=(1.2, -0.2, 1.6)) -> np.ndarray:
    """4x4 rotation of yaw_deg about axis, then translation t."""
    a = np.asarray(axis, float)
    T = np.eye(4)
    T[:3, :3] = gtsam.Rot3.AxisAngle(a / np.linalg.norm(a), np.radians(yaw_deg)).matrix()
    T[:3, 3] = t
    return T


T_TRUE = pose(10.0)  # T_query_match: |t| = 2.01 m, 10 deg


def apply(T: np.ndarray, p: np.ndarray) -> np.ndarray:
    return p @ T[:3, :3].T + T[:3, 3]


def project(p: np.ndarray) -> np.ndarray:
    return np.stack([K.fx * p[:, 0] / p[:, 2] + K.cx, K.fy * p[:, 1] / p[:, 2] + K.cy], axis=1)


def visible(p: np.ndarray) -> np.ndarray:
    uv = project(p)
    return (p[:, 2] > 0.5) & (uv[:, 0] >= 0) & (uv[:, 0] < K.width) & (uv[:, 1] >= 0) & (uv[:, 1] < K.height)


@dataclasses.dataclass
class Scene:
    query: FeatureSet
    match: FeatureSet
    T_query_match: np.ndarray


def make_scene(
    rng: np.random.Generator,
    n: int = 200,
    T_query_match: np.ndarray = T_TRUE,
    outliers: float = 0.0,
    second_motion: np.ndarray | None = None,
    second_share: float = 0.0,
    noise_m: float = 0.002,
    noise_px: float = 0.5,
    query_depth: bool = True,
    match_depth: bool = True,
    extra: int = 60,
    binary: bool = False,
    points_match: np.ndarray | None = None,
) -> Scene:
    """n shared points seen by both cameras, plus ``extra`` unshared features on each side, shuffled.

    ``outliers`` of the shared points get a query-side point elsewhere in view (a wrong match with a right
    descriptor); ``second_share`` of them move by ``second_motion`` instead of ``T_query_match``.
    """
    if points_match is None:
        cand = rng.uniform([-4, -3, 2], [4, 3, 9], size=(20 * n, 3))
        cand = cand[visible(cand) & visible(apply(T_query_match, cand))]
        assert len(cand) >= n, "scene generator: too few points visible from both cameras"
        points_match = cand[:n]
    n = len(points_match)
    points_query = apply(T_query_match, points_match)
    kinds = rng.permutation(n)
    n_out, n_second = int(round(outliers * n)), int(round(second_share * n))
    wrong = kinds[:n_out]
    moved = kinds[n_out : n_out + n_second]
    if n_out:
        far = rng.uniform([-4, -3, 2], [4, 3, 9], size=(50 * n_out, 3))
        points_query[wrong] = far[visible(far)][:n_out]
    if n_second:
        points_query[moved] = apply(second_motion, points_match[moved])
    desc = descriptors(rng, n + 2 * extra, binary)
    shared, q_only, m_only = desc[:n], desc[n : n + extra], desc[n + extra :]
    q_extra = rng.uniform([-4, -3, 2], [4, 3, 9], size=(50 * extra, 3))
    q_extra = q_extra[visible(q_extra)][:extra]
    m_extra = rng.uniform([-4, -3, 2], [4, 3, 9], size=(50 * extra, 3))
    m_extra = m_extra[visible(m_extra)][:extra]
    query = features(
        rng, np.vstack([points_query, q_extra]), np.vstack([shared, q_only]), query_depth, noise_m, noise_px, binary
    )
    match = features(
        rng, np.vstack([points_match, m_extra]), np.vstack([shared, m_only]), match_depth, noise_m, noise_px, binary
    )
    return Scene(query, match, T_query_match)


def descriptors(rng: np.random.Generator, n: int, binary: bool) -> np.ndarray:
    if binary:
        return rng.integers(0, 256, size=(n, 32), dtype=np.uint8)
    d = rng.normal(size=(n, DIM)).astype(np.float32)
    return d / np.linalg.norm(d, axis=1, keepdims=True)


def features(rng, points, desc, depth: bool, noise_m: float, noise_px: float, binary: bool) -> FeatureSet:
    """One camera's observation: noisy keypoints, noisy descriptors, optionally noisy depth, shuffled rows."""
    n = len(points)
    order = rng.permutation(n)
    points, desc = points[order], desc[order]
    uv = project(points) + rng.normal(scale=noise_px, size=(n, 2))
    if binary:
        flips = (rng.random(size=(n, desc.shape[1] * 8)) < 0.04).astype(np.uint8)
        desc = desc ^ np.packbits(flips, axis=1)
    else:
        desc = desc + rng.normal(scale=0.3 / np.sqrt(DIM), size=desc.shape).astype(np.float32)
        desc /= np.linalg.norm(desc, axis=1, keepdims=True)
    pts = (points + rng.normal(scale=noise_m, size=points.shape)) if depth else np.zeros_like(points)
    return FeatureSet(uv.astype(np.float32), desc, pts.astype(np.float32), np.full(n, depth), K)


def pose_error(T_est: np.ndarray, T_true: np.ndarray) -> tuple[float, float]:
    """(translation error m, rotation error deg)."""
    dT = np.linalg.inv(T_true) @ T_est
    angle = np.arccos(np.clip((np.trace(dT[:3, :3]) - 1) / 2, -1, 1))
    return float(np.linalg.norm(T_est[:3, 3] - T_true[:3, 3])), float(np.degrees(angle))


def log_error(T_est: np.ndarray, T_true: np.ndarray) -> np.ndarray:
    """xi with T_est = T_true Exp(xi), [rot, trans]: the right perturbation the covariance describes."""
    return gtsam.Pose3.Logmap(gtsam.Pose3(T_true).between(gtsam.Pose3(T_est)))


@pytest.fixture
def loop_cfg() -> LoopConfig:
    return LoopConfig()


def assert_spd(cov: np.ndarray) -> None:
    assert cov.shape == (6, 6)
    np.testing.assert_allclose(cov, cov.T, atol=0)
    np.linalg.cholesky(cov)


# -- descriptor matching ---------------------------------------------------------------------------------


@pytest.mark.parametrize("binary", [False, True])
def test_matching_finds_the_shared_features_mutually(binary):
    rng = np.random.default_rng(1)
    base = descriptors(rng, 100, binary)
    perm = rng.permutation(100)
    if binary:
        noisy = base[perm] ^ np.packbits((rng.random((100, 256)) < 0.03).astype(np.uint8), axis=1)
    else:
        noisy = base[perm] + rng.normal(scale=0.03, size=base.shape).astype(np.float32)
    pairs = match_descriptors(base, noisy, 0.8)
    assert len(pairs) >= 95
    np.testing.assert_array_equal(perm[pairs[:, 1]], pairs[:, 0])
    # one-to-one: no match row is claimed twice
    assert len(np.unique(pairs[:, 1])) == len(pairs)


def test_matching_rejects_ambiguous_and_handles_empty():
    d = np.eye(4, dtype=np.float32)
    twins = np.vstack([d[0], d[0], d[1]])  # query row 0 has two equally good candidates
    pairs = match_descriptors(d[:1], twins, 0.8)
    assert len(pairs) == 0
    assert match_descriptors(d[:0], d, 0.8).shape == (0, 2)
    with pytest.raises(ValueError, match="uint8"):
        match_descriptors(d, d.astype(np.uint8), 0.8)


# -- 3D-3D -----------------------------------------------------------------------------------------------


def test_3d3d_recovers_the_relative_pose(loop_cfg):
    scene = make_scene(np.random.default_rng(2))
    v = verify(scene.query, scene.match, loop_cfg, seed=0)
    assert v.accepted, v.reason
    assert v.method is VerifyMethod.RIGID_3D3D and v.reason == ""
    assert v.matches >= 180 and v.inliers >= 180 and v.inlier_ratio > 0.9
    dt, dr = pose_error(v.T_query_match, scene.T_query_match)
    assert dt < 0.01 and dr < 0.1, (dt, dr)
    assert 0.001 < v.residual_rms < 0.01
    assert_spd(v.covariance)


def test_3d3d_with_40_percent_outlier_matches(loop_cfg):
    scene = make_scene(np.random.default_rng(3), outliers=0.4)
    v = verify(scene.query, scene.match, loop_cfg, seed=0)
    assert v.accepted, v.reason
    assert 0.55 < v.inlier_ratio < 0.7
    dt, dr = pose_error(v.T_query_match, scene.T_query_match)
    assert dt < 0.01 and dr < 0.1, (dt, dr)


def test_binary_descriptors_use_hamming(loop_cfg):
    scene = make_scene(np.random.default_rng(4), binary=True, outliers=0.2)
    v = verify(scene.query, scene.match, loop_cfg, seed=0)
    assert v.accepted, v.reason
    dt, dr = pose_error(v.T_query_match, scene.T_query_match)
    assert dt < 0.01 and dr < 0.1, (dt, dr)


def test_majority_motion_wins_over_a_moving_object(loop_cfg):
    """40% of the matched points moved 1.5 m with a different rotation (a parked car that left)."""
    other = pose(25.0, axis=(0, 0, 1), t=(2.5, 0.5, 1.0))
    scene = make_scene(np.random.default_rng(5), second_motion=other, second_share=0.4)
    v = verify(scene.query, scene.match, loop_cfg, seed=0)
    assert v.accepted, v.reason
    dt, dr = pose_error(v.T_query_match, scene.T_query_match)
    assert dt < 0.01 and dr < 0.1, (dt, dr)
    assert 0.55 < v.inlier_ratio < 0.65


def test_frame_convention_p_query_is_T_query_match_p_match(loop_cfg):
    """The match camera sits 1 m to the query camera's right (+x): its points appear 1 m further right."""
    T_query_match = np.eye(4)
    T_query_match[:3, 3] = [1.0, 0.0, 0.0]
    scene = make_scene(np.random.default_rng(6), T_query_match=T_query_match, noise_m=0.0, noise_px=0.0)
    v = verify(scene.query, scene.match, loop_cfg, seed=0)
    assert v.accepted, v.reason
    np.testing.assert_allclose(v.T_query_match[:3, 3], [1.0, 0.0, 0.0], atol=1e-5)
    pairs = match_descriptors(scene.query.descriptors, scene.match.descriptors, loop_cfg.match_ratio)
    p_query = scene.query.points_cam[pairs[:, 0]].astype(float)
    p_match = scene.match.points_cam[pairs[:, 1]].astype(float)
    np.testing.assert_allclose(apply(v.T_query_match, p_match), p_query, atol=1e-4)


def test_deterministic_for_a_seed(loop_cfg):
    scene = make_scene(np.random.default_rng(7), outliers=0.4, noise_m=0.02)
    for query_depth in (True, False):
        q = (
            scene.query
            if query_depth
            else dataclasses.replace(scene.query, has_depth=np.zeros_like(scene.query.has_depth))
        )
        a, b = verify(q, scene.match, loop_cfg, seed=11), verify(q, scene.match, loop_cfg, seed=11)
        assert (a.inliers, a.residual_rms) == (b.inliers, b.residual_rms)
        np.testing.assert_array_equal(a.T_query_match, b.T_query_match)
        np.testing.assert_array_equal(a.covariance, b.covariance)


# -- PnP -------------------------------------------------------------------------------------------------


def test_pnp_when_the_query_has_no_depth(loop_cfg):
    scene = make_scene(np.random.default_rng(8), query_depth=False, noise_m=0.0, noise_px=0.7, outliers=0.3)
    v = verify(scene.query, scene.match, loop_cfg, seed=0)
    assert v.accepted, v.reason
    assert v.method is VerifyMethod.PNP
    dt, dr = pose_error(v.T_query_match, scene.T_query_match)
    assert dt < 0.03 and dr < 0.2, (dt, dr)
    assert 0.3 < v.residual_rms < 1.5
    assert_spd(v.covariance)


def test_pnp_when_only_the_query_has_depth_inverts(loop_cfg):
    scene = make_scene(np.random.default_rng(9), match_depth=False, noise_m=0.0, noise_px=0.7, outliers=0.3)
    v = verify(scene.query, scene.match, loop_cfg, seed=0)
    assert v.accepted, v.reason
    assert v.method is VerifyMethod.PNP
    dt, dr = pose_error(v.T_query_match, scene.T_query_match)
    assert dt < 0.03 and dr < 0.2, (dt, dr)
    assert_spd(v.covariance)


def test_no_depth_or_no_intrinsics_is_rejected_with_method_none(loop_cfg):
    scene = make_scene(np.random.default_rng(10), query_depth=False, match_depth=False)
    v = verify(scene.query, scene.match, loop_cfg, seed=0)
    assert not v.accepted and v.method is VerifyMethod.NONE
    assert "neither keyframe has depth" in v.reason
    assert v.T_query_match is None and v.covariance is None
    scene = make_scene(np.random.default_rng(10), query_depth=False)
    v = verify(dataclasses.replace(scene.query, intrinsics=None), scene.match, loop_cfg, seed=0)
    assert not v.accepted and v.method is VerifyMethod.NONE
    assert "intrinsics" in v.reason


# -- rejection -------------------------------------------------------------------------------------------


def test_unrelated_features_are_rejected_for_too_few_matches(loop_cfg):
    rng = np.random.default_rng(12)
    a, b = make_scene(rng), make_scene(rng)  # independent scenes, independent descriptors
    v = verify(a.query, b.match, loop_cfg, seed=0)
    assert not v.accepted
    assert v.matches < loop_cfg.min_matches
    assert v.reason == f"{v.matches} matches < {loop_cfg.min_matches}"
    assert v.method is VerifyMethod.RIGID_3D3D  # both sides have depth: the method it would have used
    assert v.T_query_match is None and v.covariance is None


def test_too_few_inliers_and_low_inlier_ratio_are_rejected(loop_cfg):
    scene = make_scene(np.random.default_rng(13), n=12, extra=0, outliers=0.0)
    v = verify(scene.query, scene.match, dataclasses.replace(loop_cfg, min_matches=10), seed=0)
    assert not v.accepted and v.reason == f"{v.inliers} inliers < {loop_cfg.min_inliers}", v.reason
    scene = make_scene(np.random.default_rng(14), outliers=0.8)
    v = verify(scene.query, scene.match, loop_cfg, seed=0)
    assert not v.accepted and v.reason.startswith("inlier ratio 0.2"), v.reason


@pytest.mark.parametrize("query_depth", [True, False])
def test_collinear_inliers_are_degenerate(loop_cfg, query_depth):
    """Points along one line (a pole, a cable) leave the rotation about that line free."""
    rng = np.random.default_rng(15)
    s = rng.uniform(-1, 1, size=(80, 1))
    line = np.array([0.0, 0.0, 5.0]) + s * np.array([0.8, 0.5, 0.3]) + rng.normal(scale=1e-4, size=(80, 3))
    for noise_m, noise_px in ((0.0, 0.2), (0.005, 0.5)):  # near-singular Hessian; merely very loose rotation
        scene = make_scene(rng, points_match=line, extra=0, noise_m=noise_m, noise_px=noise_px, query_depth=query_depth)
        v = verify(scene.query, scene.match, loop_cfg, seed=0)
        assert not v.accepted, "collinear points must not give a loop"
        assert v.method is (VerifyMethod.RIGID_3D3D if query_depth else VerifyMethod.PNP)
        assert v.reason.startswith("degenerate geometry"), v.reason
        assert v.T_query_match is None and v.covariance is None


# -- covariance consistency ------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("query_depth", "match_depth", "trials"), [(True, True, 200), (False, True, 150), (True, False, 150)]
)
def test_covariance_is_consistent_with_the_spread_of_estimates(loop_cfg, query_depth, match_depth, trials):
    """Mean NEES over noisy trials should be near 6 for 6 DoF; [3, 12] is a loose consistency band."""
    rng = np.random.default_rng(16)
    cand = rng.uniform([-4, -3, 2], [4, 3, 9], size=(4000, 3))
    points = cand[visible(cand) & visible(apply(T_TRUE, cand))][:100]
    pnp = not (query_depth and match_depth)
    nees = []
    for i in range(trials):
        scene = make_scene(
            np.random.default_rng(1000 + i),
            points_match=points,
            extra=0,
            noise_m=0.0 if pnp else 0.02,  # per side, above the 1 cm floor
            noise_px=1.0 if pnp else 0.0,  # above the 0.5 px floor
            query_depth=query_depth,
            match_depth=match_depth,
        )
        v = verify(scene.query, scene.match, loop_cfg, seed=i)
        assert v.accepted, v.reason
        xi = log_error(v.T_query_match, scene.T_query_match)
        nees.append(float(xi @ np.linalg.solve(v.covariance, xi)))
    mean = float(np.mean(nees))
    print(f"mean NEES {mean:.2f} over {trials} trials (query depth {query_depth}, match depth {match_depth})")
    assert 3.0 < mean < 12.0, mean


def test_3d3d_with_range_dependent_noise_reaches_the_cramer_rao_bound_and_stays_calibrated(loop_cfg):
    """Depth noise that grows with range (sigma = 5 mm + 0.5 % of range per side, points 2-40 m away).

    The weighted refit must be efficient: its errors, measured in the Fisher information of the true noise
    model, average ~6 (one per DoF). An unweighted Kabsch fit lets the noisy far points steer and lands at
    1.66 per DoF here. Its covariance must stay calibrated in total and about every axis.
    """
    rng = np.random.default_rng(21)
    cand = rng.uniform([-20, -8, 2], [20, 8, 40], size=(400, 3))
    points = cand[cand[:, 2] > 0.5 * np.abs(cand[:, 0])][:150]
    points_q = apply(T_TRUE, points)
    sigma_m = 0.005 + 0.005 * np.linalg.norm(points, axis=1)
    sigma_q = 0.005 + 0.005 * np.linalg.norm(points_q, axis=1)
    n = len(points)
    A = np.concatenate([-_skew(points), np.broadcast_to(np.eye(3), (n, 3, 3))], axis=2)
    fisher = np.einsum("nij,nik,n->jk", A, A, 1.0 / (sigma_m**2 + sigma_q**2))  # of the residual R p + t - q
    efficiency, nees, z = [], [], []
    for i in range(120):
        r = np.random.default_rng(2000 + i)
        desc = descriptors(r, n, binary=False)
        uv = np.zeros((n, 2), np.float32)  # 3D-3D ignores keypoints
        noisy_q = points_q + r.normal(size=(n, 3)) * sigma_q[:, None]
        noisy_m = points + r.normal(size=(n, 3)) * sigma_m[:, None]
        query = FeatureSet(uv, desc, noisy_q.astype(np.float32), np.ones(n, bool), K)
        match = FeatureSet(uv, desc, noisy_m.astype(np.float32), np.ones(n, bool), K)
        v = verify(query, match, loop_cfg, seed=i)
        assert v.accepted and v.method is VerifyMethod.RIGID_3D3D, v.reason
        xi = log_error(v.T_query_match, T_TRUE)
        efficiency.append(float(xi @ fisher @ xi))
        nees.append(float(xi @ np.linalg.solve(v.covariance, xi)))
        z.append(xi / np.sqrt(np.diag(v.covariance)))
    per_dof = np.mean(efficiency) / 6
    nees_dof = np.mean(nees) / 6
    axis_var = np.var(z, axis=0)
    print(f"efficiency {per_dof:.2f}/DoF, NEES {nees_dof:.2f}/DoF, per-axis {np.round(axis_var, 2)}")
    assert per_dof < 1.3, per_dof  # the unweighted fit: 1.66 on this scene
    assert 0.75 < nees_dof < 1.35, nees_dof
    assert np.all((axis_var > 0.6) & (axis_var < 1.6)), axis_var


# -- the message path and timing -------------------------------------------------------------------------


def test_from_msg_decodes_and_normalises(loop_cfg):
    scene = make_scene(np.random.default_rng(17))
    m = scene.match
    msg = LocalFeatures(
        keypoints=Array.from_numpy(m.keypoints),
        descriptors=Array.from_numpy(m.descriptors * 3.0),  # not unit rows on the wire
        points_cam=Array.from_numpy(m.points_cam),
        has_depth=Array.from_numpy(m.has_depth.astype(np.uint8)),
    )
    f = FeatureSet.from_msg(msg, K)
    assert f.has_depth.dtype == np.bool_ and f.has_depth.all()
    np.testing.assert_allclose(np.linalg.norm(f.descriptors, axis=1), 1.0, rtol=1e-5)
    v = verify(scene.query, f, loop_cfg, seed=0)
    assert v.accepted, v.reason
    no_depth = FeatureSet.from_msg(LocalFeatures(keypoints=msg.keypoints, descriptors=msg.descriptors), None)
    assert not no_depth.has_depth.any() and no_depth.points_cam.shape == (len(f.keypoints), 3)


def test_timing_of_one_verification_with_300_matches(loop_cfg):
    rng = np.random.default_rng(18)
    for query_depth, label in ((True, "3d3d"), (False, "pnp")):
        scene = make_scene(rng, n=300, outliers=0.3, query_depth=query_depth)
        verify(scene.query, scene.match, loop_cfg, seed=0)  # warm up
        reps = 20
        t0 = time.perf_counter()
        for i in range(reps):
            v = verify(scene.query, scene.match, loop_cfg, seed=i)
        ms = (time.perf_counter() - t0) / reps * 1e3
        assert v.accepted, v.reason
        print(f"verify {label}: {v.matches} matches, {v.inliers} inliers, {ms:.2f} ms per verification")
