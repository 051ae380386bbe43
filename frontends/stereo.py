"""Depth for stereo frames (KITTI, EuRoC), so the RGB-D tracker and the mapper can run on them.

A rectified pair (KITTI) goes straight to semi-global matching. An unrectified one (EuRoC) is rectified first
with both cameras' intrinsics, distortion and ``T_left_right``; the frame then becomes the rectified left
camera: its image, pinhole intrinsics and pose (``T_world_rect = T_world_cam R1^T``) all change together.
"""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np

from frontends.datasets import Frame
from frontends.tracking import stereo_depth_m
from msn_backend.schema import Intrinsics


def _gray(rgb: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)


def _K(k: Intrinsics) -> np.ndarray:
    return np.array([[k.fx, 0.0, k.cx], [0.0, k.fy, k.cy], [0.0, 0.0, 1.0]])


def with_stereo_depth(frame: Frame, num_disparities: int = 128) -> Frame:
    """The frame with ``depth_m`` from its right image (rectified first where the pair is not)."""
    right = frame.right
    if right is None:
        raise ValueError(f"frame {frame.index} has no right image to compute depth from")
    if right.rectified:
        depth = stereo_depth_m(
            _gray(frame.rgb), _gray(right.rgb), frame.intrinsics.fx, right.baseline_m, num_disparities
        )
        return dataclasses.replace(frame, depth_m=depth)
    k = frame.intrinsics
    size = (k.width, k.height)
    d1 = np.zeros((1, 5)) if frame.distortion is None else np.asarray(frame.distortion, float).reshape(1, -1)
    d2 = np.zeros((1, 5)) if right.distortion is None else np.asarray(right.distortion, float).reshape(1, -1)
    T_right_left = np.linalg.inv(right.T_left_right)
    R, t = np.ascontiguousarray(T_right_left[:3, :3]), np.ascontiguousarray(T_right_left[:3, 3:4])
    R1, R2, P1, P2, _, _, _ = cv2.stereoRectify(_K(k), d1, _K(right.intrinsics), d2, size, R, t, alpha=0)
    maps_l = cv2.initUndistortRectifyMap(_K(k), d1, R1, P1, size, cv2.CV_32FC1)
    maps_r = cv2.initUndistortRectifyMap(_K(right.intrinsics), d2, R2, P2, size, cv2.CV_32FC1)
    left_rect = cv2.remap(frame.rgb, *maps_l, cv2.INTER_LINEAR)
    right_rect = cv2.remap(right.rgb, *maps_r, cv2.INTER_LINEAR)
    fx = float(P1[0, 0])
    baseline = float(abs(P2[0, 3]) / P2[0, 0])  # P2 = K [I | -B e_x] in the rectified frame
    depth = stereo_depth_m(_gray(left_rect), _gray(right_rect), fx, baseline, num_disparities)
    T_cam_rect = np.eye(4)
    T_cam_rect[:3, :3] = R1.T
    return dataclasses.replace(
        frame,
        rgb=left_rect,
        depth_m=depth,
        intrinsics=Intrinsics(fx, float(P1[1, 1]), float(P1[0, 2]), float(P1[1, 2]), k.width, k.height),
        T_world_cam=None if frame.T_world_cam is None else frame.T_world_cam @ T_cam_rect,
        distortion=None,
        right=None,
    )
