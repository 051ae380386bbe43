"""Message -> GTSAM factor builders. Nothing outside this package constructs GTSAM factors."""

from factors.covariance import gtsam_to_ros, ros_to_gtsam
from factors.keys import KeyScheme
from factors.records import FactorKind, FactorRecord, Origin, RobustKernelKind

__all__ = [
    "FactorKind",
    "FactorRecord",
    "KeyScheme",
    "Origin",
    "RobustKernelKind",
    "gtsam_to_ros",
    "ros_to_gtsam",
]
