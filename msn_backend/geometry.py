"""Rigid-transform conversions shared by the front-ends, the factors and the tools: 4x4 matrices, the wire's
:class:`~msn_backend.schema.Pose` and unit quaternions [qx, qy, qz, qw]. Vocabulary: numpy only."""

from __future__ import annotations

import numpy as np

from factors.builders import quaternions_xyzw
from msn_backend.schema import Pose


def quaternion_from_rotation(R: np.ndarray) -> np.ndarray:
    """Unit quaternion [qx, qy, qz, qw] with qw >= 0, of the rotation nearest to ``R``.

    The SVD projection absorbs print rounding; the conversion itself is the shared Shepperd one, stable near 180
    degrees.
    """
    U, _, Vt = np.linalg.svd(np.asarray(R, dtype=float))
    return quaternions_xyzw(U @ np.diag([1.0, 1.0, np.linalg.det(U @ Vt)]) @ Vt)[0]


def rotation_from_quaternion(q: np.ndarray | list[float]) -> np.ndarray:
    """3x3 rotation of a quaternion [qx, qy, qz, qw] (normalised first)."""
    x, y, z, w = np.asarray(q, dtype=float) / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def pose_from_matrix(T: np.ndarray) -> Pose:
    """4x4 rigid transform -> :class:`schema.Pose` (translation + unit quaternion [qx, qy, qz, qw])."""
    return Pose(t=[float(v) for v in T[:3, 3]], q=[float(v) for v in quaternion_from_rotation(T[:3, :3])])


def matrix_from_pose(pose: Pose) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = rotation_from_quaternion(pose.q)
    T[:3, 3] = pose.t
    return T


def rotation_angle_deg(R: np.ndarray) -> float:
    """The angle (degrees) of a rotation matrix (the upper-left 3x3 of ``R``)."""
    return float(np.degrees(np.arccos(np.clip((np.trace(np.asarray(R)[:3, :3]) - 1.0) / 2.0, -1.0, 1.0))))


def moved_enough(T_rel: np.ndarray, translation_m: float, rotation_deg: float) -> bool:
    """Whether a relative motion passes either keyframe threshold (what makes a new keyframe from poses alone)."""
    return bool(np.linalg.norm(T_rel[:3, 3]) >= translation_m or rotation_angle_deg(T_rel) >= rotation_deg)
