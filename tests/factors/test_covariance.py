import numpy as np

from factors.covariance import gtsam_to_ros, information_to_covariance, ros_to_gtsam, upper_triangle_to_matrix


def test_ros_gtsam_roundtrip_and_blocks():
    rng = np.random.default_rng(1)
    a = rng.normal(size=(6, 6))
    cov_ros = a @ a.T + 6 * np.eye(6)
    cov_gtsam = ros_to_gtsam(cov_ros)
    np.testing.assert_array_equal(gtsam_to_ros(cov_gtsam), cov_ros)
    # ROS [trans, rot]: its translation block is GTSAM's lower-right block.
    np.testing.assert_array_equal(cov_gtsam[3:, 3:], cov_ros[:3, :3])
    np.testing.assert_array_equal(cov_gtsam[:3, :3], cov_ros[3:, 3:])
    np.testing.assert_array_equal(cov_gtsam[:3, 3:], cov_ros[3:, :3])


def test_upper_triangle_and_inverse():
    m = upper_triangle_to_matrix([4, 1, 0, 3, 0, 2], 3)
    np.testing.assert_array_equal(m, [[4, 1, 0], [1, 3, 0], [0, 0, 2]])
    np.testing.assert_allclose(information_to_covariance(m) @ m, np.eye(3), atol=1e-12)
