"""Covariance conventions.

GTSAM orders a Pose3 tangent vector ``[rot, trans]``; ROS (``geometry_msgs/PoseWithCovariance``) and g2o order
it ``[trans, rot]``. The wire format uses GTSAM order; convert only at a ROS or g2o boundary.
"""

from __future__ import annotations

import numpy as np

# Index permutation between [trans, rot] and [rot, trans]; it is its own inverse.
SWAP_ROT_TRANS = np.array([3, 4, 5, 0, 1, 2])


def ros_to_gtsam(cov_ros: np.ndarray) -> np.ndarray:
    """6x6 covariance in ROS order [trans, rot] -> GTSAM order [rot, trans]."""
    c = np.asarray(cov_ros, dtype=float).reshape(6, 6)
    return c[np.ix_(SWAP_ROT_TRANS, SWAP_ROT_TRANS)]


def gtsam_to_ros(cov_gtsam: np.ndarray) -> np.ndarray:
    """6x6 covariance in GTSAM order [rot, trans] -> ROS order [trans, rot]."""
    return ros_to_gtsam(cov_gtsam)


def upper_triangle_to_matrix(values: list[float] | np.ndarray, n: int) -> np.ndarray:
    """Symmetric n x n matrix from its row-major upper triangle (the g2o/TORO information layout)."""
    v = np.asarray(values, dtype=float)
    if v.size != n * (n + 1) // 2:
        raise ValueError(f"expected {n * (n + 1) // 2} upper-triangle values, got {v.size}")
    m = np.zeros((n, n))
    m[np.triu_indices(n)] = v
    return m + np.triu(m, 1).T


def information_to_covariance(info: np.ndarray) -> np.ndarray:
    """Invert an information matrix; raises ValueError when it is not positive definite."""
    info = np.asarray(info, dtype=float)
    try:
        chol = np.linalg.cholesky(info)
    except np.linalg.LinAlgError as exc:
        raise ValueError("information matrix is not positive definite") from exc
    inv_chol = np.linalg.inv(chol)
    cov = inv_chol.T @ inv_chol
    return 0.5 * (cov + cov.T)


def isotropic(sigma_rot: float, sigma_trans: float) -> np.ndarray:
    """Diagonal 6x6 covariance in GTSAM order."""
    return np.diag([sigma_rot**2] * 3 + [sigma_trans**2] * 3)
