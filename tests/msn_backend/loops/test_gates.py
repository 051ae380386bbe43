"""The statistics behind the gates, against sampling and against GTSAM's own factor errors."""

import gtsam
import numpy as np
import pytest

from msn_backend.loops import gates


def random_pose(rng, scale=1.0) -> gtsam.Pose3:
    return gtsam.Pose3.Expmap(rng.normal(0.0, scale, 6))


def test_relative_covariance_of_a_correlated_pair_matches_sampling():
    rng = np.random.default_rng(0)
    T_a, T_b = random_pose(rng, 2.0), random_pose(rng, 2.0)
    # b shares most of a's uncertainty, as two poses far along one trajectory do.
    shared = rng.normal(0.0, 0.02, (6, 6))
    own = rng.normal(0.0, 0.01, (6, 12))
    L = np.vstack([np.hstack([shared, own[:, :6]]), np.hstack([shared, own[:, 6:]])])
    joint = L @ L.T + 1e-8 * np.eye(12)
    T_ab = T_a.between(T_b)
    xs = rng.multivariate_normal(np.zeros(12), joint, size=40000)
    samples = np.array(
        [T_ab.localCoordinates(T_a.compose(gtsam.Pose3.Expmap(x[:6])).between(T_b.compose(gtsam.Pose3.Expmap(x[6:]))))
         for x in xs]
    )  # fmt: skip

    def spread(cov):  # eigenvalues of the sampled covariance whitened by ``cov``: all 1 when it is right
        W = np.linalg.inv(np.linalg.cholesky(cov))
        return np.linalg.eigvalsh(W @ np.cov(samples.T) @ W.T)

    assert np.all(np.abs(spread(gates.relative_covariance(T_ab, joint)) - 1.0) < 0.1)
    A = T_ab.inverse().AdjointMap()
    independent = A @ joint[:6, :6] @ A.T + joint[6:, 6:]
    assert np.abs(spread(independent) - 1.0).max() > 0.5  # the marginals added as if independent are not it


def test_a_reversed_measurement_has_the_same_whitened_error_everywhere():
    rng = np.random.default_rng(1)
    z = random_pose(rng)
    L = rng.normal(0.0, 0.1, (6, 6))
    cov = L @ L.T + 0.01 * np.eye(6)
    z_r, cov_r = gates.reversed_measurement(z, cov)
    forward = gtsam.BetweenFactorPose3(1, 2, z, gtsam.noiseModel.Gaussian.Covariance(cov))
    backward = gtsam.BetweenFactorPose3(2, 1, z_r, gtsam.noiseModel.Gaussian.Covariance(cov_r))
    for _ in range(20):
        v = gtsam.Values()
        v.insert(1, random_pose(rng, 3.0))
        v.insert(2, random_pose(rng, 3.0))
        np.testing.assert_allclose(forward.error(v), backward.error(v), rtol=1e-9)


def test_the_variance_factor_of_one_scaled_chi_square_is_its_scale():
    rng = np.random.default_rng(3)
    d2 = sorted(80.0 * rng.chisquare(6, 400))
    assert gates.variance_factor(d2) == pytest.approx(80.0, rel=0.15)
    assert gates.variance_factor(d2[:20]) == 1.0  # too few loops to measure a scale


def test_honest_or_mixed_loops_have_no_variance_factor():
    rng = np.random.default_rng(4)
    honest = rng.chisquare(6, 400)
    assert gates.variance_factor(sorted(honest)) == 1.0
    # Overstated true loops among false ones far out, however many: no single chi-square, no factor.
    for share_false in (0.5, 0.8, 0.95):
        n_false = int(400 * share_false)
        true = 1e-3 * rng.chisquare(6, 400 - n_false)
        false = np.exp(rng.uniform(np.log(5.0), np.log(5000.0), n_false))
        assert gates.variance_factor(sorted([*true, *false])) == 1.0
