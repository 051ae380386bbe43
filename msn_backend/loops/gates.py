"""Statistical tests a loop closure must pass: a Mahalanobis gate and pairwise consistency (PCM).

Pure core. Poses are ``gtsam.Pose3``; covariances are 6x6 in GTSAM tangent order ``[rot, trans]`` for right
perturbations ``T * Exp(xi)``, so they are moved between frames with ``Pose3.AdjointMap``.
"""

from __future__ import annotations

from functools import lru_cache

import gtsam
import numpy as np
from scipy.stats import chi2


@lru_cache(maxsize=32)
def chi2_threshold(p: float, dof: int = 6) -> float:
    return float(chi2.ppf(p, dof))


NOISE_MIN_LOOPS = 30
"""Loops with a chain d2 needed before their scale is measured."""
NOISE_DEAD_ZONE = 2.0
"""A variance factor up to this is left at 1: the thresholds' quantiles have that much room already."""
NOISE_SHAPE_TOLERANCE = 0.25
"""How far (relative) the sample's 10 %/25 % and 50 %/25 % quantile ratios may be from chi-square's."""


def variance_factor(d2_sorted: list[float], dof: int = 6) -> float:
    """The loops' a-posteriori variance factor, from their sorted chain d2 (each loop's squared Mahalanobis
    distance to the estimate with the odometry chain's uncertainty); 1 unless it is clearly larger.

    Some front-ends and files understate their covariances by a constant: GTSAM's sphere_bignoise_vertex3 has
    every loop at a chain d2 of 150-850 (median 468) where chi-square(6) expects 5.35, and unit-scale gates then
    refuse 6,447 of its 6,448 loops. Such a sample looks like one chi-square scaled up: the same quantile ratios,
    and its lower quartile over chi-square's is the factor. The lower quartile, because false loops sit far out:
    with at least a quarter true loops it is theirs. A mixture does not look like one chi-square either (true
    loops small, false ones spread over orders of magnitude: CSAIL with 500 false loops has its 10 % at 2e-4 and
    its 50 % at 200), and then no factor is taken. On the KITTI simulator with half its candidates false and
    honest covariances the factor stays 1. Overstated covariances (a factor below 1) are left to the consistency
    check's fence (:func:`msn_backend.loops.consistency.threshold`).
    """
    n = len(d2_sorted)
    if n < NOISE_MIN_LOOPS:
        return 1.0
    q10, q25, q50 = (d2_sorted[int(p * (n - 1))] for p in (0.1, 0.25, 0.5))
    c10, c25, c50 = (chi2_threshold(p, dof) for p in (0.1, 0.25, 0.5))
    factor = q25 / c25
    if not np.isfinite(factor) or factor <= NOISE_DEAD_ZONE:
        return 1.0
    shape = ((q10 / q25) / (c10 / c25), (q50 / q25) / (c50 / c25))
    if any(abs(r - 1.0) > NOISE_SHAPE_TOLERANCE for r in shape):
        return 1.0
    return float(factor)


def inverse_covariance(T: gtsam.Pose3, cov: np.ndarray) -> np.ndarray:
    """Covariance of T^-1 given that of T: (T Exp(xi))^-1 = T^-1 Exp(-Ad_T xi)."""
    A = T.AdjointMap()
    return A @ cov @ A.T


def compound(T_ab: gtsam.Pose3, cov_ab: np.ndarray, T_bc: gtsam.Pose3, cov_bc: np.ndarray):
    """T_ac = T_ab T_bc with independent errors: (T_ac, cov_ac)."""
    A = T_bc.inverse().AdjointMap()
    return T_ab.compose(T_bc), A @ cov_ab @ A.T + cov_bc


def mahalanobis_d2(error: np.ndarray, cov: np.ndarray) -> float:
    cov = 0.5 * (cov + cov.T)
    try:
        return float(error @ np.linalg.solve(cov, error))
    except np.linalg.LinAlgError:
        return float("inf")


def residual_d2(z: gtsam.Pose3, cov: np.ndarray, T_est: gtsam.Pose3) -> float:
    """Squared Mahalanobis distance between a measured T_a_b and an estimated one, under ``cov``."""
    return mahalanobis_d2(gtsam.Pose3.Logmap(T_est.between(z)), cov)


def information(cov: np.ndarray) -> np.ndarray | None:
    """The inverse of a covariance, for a measurement scored many times; None where ``cov`` is singular."""
    cov = 0.5 * (cov + cov.T)
    try:
        return np.linalg.inv(cov)
    except np.linalg.LinAlgError:
        return None


def residual_d2_info(z: gtsam.Pose3, info: np.ndarray | None, T_est: gtsam.Pose3) -> float:
    """:func:`residual_d2` with the covariance already inverted (None: singular, so no agreement)."""
    if info is None:
        return float("inf")
    e = gtsam.Pose3.Logmap(T_est.between(z))
    return float(e @ info @ e)


def gate_d2(z: gtsam.Pose3, cov_z: np.ndarray, T_est: gtsam.Pose3, cov_est: np.ndarray) -> float:
    """The same with both uncertainties: the measurement's and the estimate's."""
    return residual_d2(z, cov_z + cov_est, T_est)


def relative_covariance(T_a_b: gtsam.Pose3, joint: np.ndarray) -> np.ndarray:
    """Covariance of T_a_b = T_w_a^-1 T_w_b from the 12x12 joint marginal of (a, b), blocks in that order.

    (T_w_a Exp(xi_a))^-1 T_w_b Exp(xi_b) = T_a_b Exp(-Ad(T_a_b^-1) xi_a + xi_b), so J = [-Ad(T_a_b^-1), I].
    The cross terms matter: two poses far along one trajectory share most of their uncertainty (the drift
    before the older one), and adding their marginals as if independent overstates the relative uncertainty by
    orders of magnitude on long runs.
    """
    J = np.hstack([-T_a_b.inverse().AdjointMap(), np.eye(6)])
    return J @ np.asarray(joint, dtype=float).reshape(12, 12) @ J.T


def reversed_measurement(T_a_b: gtsam.Pose3, cov: np.ndarray) -> tuple[gtsam.Pose3, np.ndarray]:
    """The same measurement written b -> a: T_b_a and its covariance.

    Exact, not a linearization: the BetweenFactor error of the reversed measurement is -Ad(T_a_b) times the
    original's, so both give the same whitened error everywhere.
    """
    return T_a_b.inverse(), inverse_covariance(T_a_b, cov)


def cycle_d2(
    z_i: gtsam.Pose3,
    cov_i: np.ndarray,
    seg_a: tuple[gtsam.Pose3, np.ndarray],
    z_j: gtsam.Pose3,
    cov_j: np.ndarray,
    seg_b: tuple[gtsam.Pose3, np.ndarray],
) -> float:
    """PCM consistency of loops i (a_i -> b_i) and j (a_j -> b_j): the cycle
    z_i^-1 * T_{a_i a_j} * z_j * T_{b_j b_i} should be the identity, within its compounded covariance.
    ``seg_a`` is (T_{a_i a_j}, cov) and ``seg_b`` is (T_{b_j b_i}, cov), along the robots' own trajectories.
    """
    T, cov = z_i.inverse(), inverse_covariance(z_i, cov_i)
    T, cov = compound(T, cov, *seg_a)
    T, cov = compound(T, cov, z_j, cov_j)
    T, cov = compound(T, cov, *seg_b)
    return mahalanobis_d2(gtsam.Pose3.Logmap(T), cov)
