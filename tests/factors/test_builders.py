"""record -> factor -> record round-trips, for every factor kind and kernel."""

import gtsam
import numpy as np
import pytest

from factors.builders import between_record, from_gtsam, msg_from_pose3, prior_record, to_gtsam
from factors.keys import KeyScheme
from factors.records import FactorKind, Origin, RobustKernelKind

RNG = np.random.default_rng(7)


def random_cov():
    a = RNG.normal(size=(6, 6))
    return a @ a.T * 0.01 + 0.01 * np.eye(6)


def random_pose():
    return gtsam.Pose3.Expmap(RNG.normal(size=6))


@pytest.mark.parametrize("kind", [FactorKind.ODOMETRY, FactorKind.LOOP, FactorKind.SUBMAP_ANCHOR])
@pytest.mark.parametrize(
    "kernel, param",
    [
        (RobustKernelKind.NONE, 0.0),
        (RobustKernelKind.HUBER, 1.345),
        (RobustKernelKind.CAUCHY, 0.8),
        (RobustKernelKind.DCS, 2.5),
    ],
)
def test_between_roundtrip(kind, kernel, param):
    keys = KeyScheme()
    rec = between_record(
        3,
        kind,
        keys.pose("a", 1),
        keys.submap("a", 2),
        msg_from_pose3(random_pose()),
        random_cov(),
        kernel,
        param,
        Origin("fe", 9, "RelativePose", "a"),
    )
    back = from_gtsam(to_gtsam(rec), rec.id, rec.kind, rec.origin)
    assert back.keys == rec.keys and back.kind == rec.kind and back.kernel == rec.kernel
    np.testing.assert_allclose(back.measurement.t, rec.measurement.t, atol=1e-12)
    np.testing.assert_allclose(back.measurement.q, rec.measurement.q, atol=1e-12)
    np.testing.assert_allclose(back.covariance, rec.covariance, rtol=1e-9, atol=1e-12)
    assert back.kernel_param == pytest.approx(rec.kernel_param, rel=1e-9)


def test_prior_roundtrip_and_error_matches_gtsam():
    rec = prior_record(0, 5, msg_from_pose3(random_pose()), random_cov())
    f = to_gtsam(rec)
    assert isinstance(f, gtsam.PriorFactorPose3)
    back = from_gtsam(f, 0, FactorKind.PRIOR)
    np.testing.assert_allclose(back.covariance, rec.covariance, rtol=1e-9, atol=1e-12)
    v = gtsam.Values()
    v.insert(5, random_pose())
    ref = gtsam.PriorFactorPose3(5, f.prior(), gtsam.noiseModel.Gaussian.Covariance(np.reshape(rec.covariance, (6, 6))))
    assert f.error(v) == pytest.approx(ref.error(v), rel=1e-12)


def test_key_scheme_multi_robot():
    keys = KeyScheme()
    a, b = keys.pose("alpha", 7), keys.pose("beta", 7)
    assert a != b and keys.submap("alpha", 7) not in (a, b)
    assert keys.decode(b) == ("x", "beta", 7)
    assert keys.describe(keys.submap("alpha", 3)) == "s:alpha:3"
    assert KeyScheme(["alpha", "beta"]).pose("beta", 7) == b  # same order, same keys


def test_vectorized_pose_rows_match_gtsam():
    from factors.builders import array_from_pose3, pose_rows

    v = gtsam.Values()
    poses = [random_pose() for _ in range(200)] + [
        gtsam.Pose3(gtsam.Rot3.Rx(np.pi), np.zeros(3)),
        gtsam.Pose3(gtsam.Rot3.Ry(np.pi - 1e-9), np.zeros(3)),
    ]
    for i, T in enumerate(poses):
        v.insert(i, T)
    keys, rows = pose_rows(v)
    assert keys == list(range(len(poses)))
    for i, T in enumerate(poses):
        ref = array_from_pose3(T)
        if abs(ref[6]) < 1e-6:  # q and -q are the same rotation when qw is ~0
            ref = ref if np.dot(ref[3:], rows[i, 3:]) > 0 else np.concatenate([ref[:3], -ref[3:]])
        np.testing.assert_allclose(rows[i], ref, atol=1e-9)


def test_vectorized_compose_rows_match_gtsam():
    from factors.builders import array_from_pose3, compose_rows, pose3_from_array

    T_a_b = random_pose()
    rows_b = np.array([array_from_pose3(random_pose()) for _ in range(200)])
    rows_b[::2, 3:] *= -1.7  # q and -q, unnormalized: the same rotation
    out = compose_rows(T_a_b, rows_b)
    for row_b, row in zip(rows_b, out, strict=True):
        q = row_b[3:] / np.linalg.norm(row_b[3:])
        expected = T_a_b.compose(pose3_from_array(np.concatenate([row_b[:3], q])))
        assert pose3_from_array(row).equals(expected, 1e-9)
        assert row[6] >= 0 and abs(np.linalg.norm(row[3:]) - 1) < 1e-12


def test_vectorized_key_split_matches_gtsam():
    keys = KeyScheme(["alpha", "beta"])
    ks = [keys.pose("alpha", 0), keys.pose("beta", 2**40 + 3), keys.submap("beta", 7)]
    kinds, robots, idx = keys.split(ks)
    assert [chr(c) for c in kinds] == ["x", "x", "s"]
    assert robots == ["alpha", "beta", "beta"]
    assert idx.tolist() == [0, 2**40 + 3, 7]
    assert [keys.decode(k) for k in ks] == [(chr(c), r, i) for c, r, i in zip(kinds, robots, idx.tolist(), strict=True)]
