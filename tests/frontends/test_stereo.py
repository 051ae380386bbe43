"""Stereo depth for the tracker: a textured plane 2 m away seen by a rectified and by an unrectified pair."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from frontends.datasets import Frame, StereoView
from frontends.stereo import with_stereo_depth
from msn_backend.schema import Intrinsics

K = Intrinsics(fx=400.0, fy=400.0, cx=319.5, cy=239.5, width=640, height=480)
PLANE_Z = 2.0


def texture(seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    img = np.zeros((480, 640), np.float32)
    for scale in (4, 8, 16, 32):
        small = rng.random((480 // scale + 1, 640 // scale + 1)).astype(np.float32)
        img += cv2.resize(small, (640 // scale * scale + scale, 480 // scale * scale + scale))[:480, :640]
    img = (255 * (img - img.min()) / (img.max() - img.min())).astype(np.uint8)
    return np.repeat(img[..., None], 3, axis=2)


def pair(roll_deg: float) -> Frame:
    """Left image of a fronto-parallel plane at z = 2 m, and the right camera's view of it (0.1 m to the right,
    rolled by ``roll_deg`` about its optical axis and, when rolled, 5 mm low, so that rectification has to turn
    the left camera too), through the plane-induced homography."""
    a = np.radians(roll_deg)
    T_left_right = np.eye(4)
    T_left_right[:3, :3] = [[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]]
    T_left_right[:3, 3] = [0.1, 0.005 if roll_deg else 0.0, 0.0]
    T_right_left = np.linalg.inv(T_left_right)
    R, t = T_right_left[:3, :3], T_right_left[:3, 3]
    Km = np.array([[K.fx, 0, K.cx], [0, K.fy, K.cy], [0, 0, 1.0]])
    H = Km @ (R + np.outer(t, [0.0, 0.0, 1.0]) / PLANE_Z) @ np.linalg.inv(Km)
    left = texture()
    right = cv2.warpPerspective(left, H, (640, 480), flags=cv2.INTER_LINEAR)
    view = StereoView(rgb=right, intrinsics=K, T_left_right=T_left_right, rectified=roll_deg == 0.0)
    return Frame(index=0, rgb=left, depth_m=None, T_world_cam=np.eye(4), intrinsics=K, stamp_ns=0, right=view)


@pytest.mark.parametrize("roll_deg", [0.0, 2.0])
def test_stereo_depth_finds_the_plane(roll_deg):
    out = with_stereo_depth(pair(roll_deg))
    assert out.depth_m is not None
    k = out.intrinsics
    v, u = np.nonzero(out.depth_m > 0)
    assert len(u) > 0.3 * k.width * k.height
    z = out.depth_m[v, u]
    rays = np.stack([(u - k.cx) / k.fx, (v - k.cy) / k.fy, np.ones_like(z)], axis=1) * z[:, None]
    in_left = rays @ out.T_world_cam[:3, :3].T + out.T_world_cam[:3, 3]  # T_world_cam is the left camera here
    assert np.median(np.abs(in_left[:, 2] - PLANE_Z)) < 0.03 * PLANE_Z
    # Each rectified pixel, through its depth, intrinsics and pose, lands where the original left image shows it.
    left = pair(roll_deg).rgb[..., 0].astype(float)
    u0 = np.rint(K.fx * in_left[:, 0] / in_left[:, 2] + K.cx).astype(int)
    v0 = np.rint(K.fy * in_left[:, 1] / in_left[:, 2] + K.cy).astype(int)
    inside = (u0 >= 0) & (u0 < K.width) & (v0 >= 0) & (v0 < K.height)
    diff = np.abs(out.rgb[v[inside], u[inside], 0].astype(float) - left[v0[inside], u0[inside]])
    assert np.median(diff) < 6.0
    if roll_deg:  # rectified: the frame is a new camera, turned to the baseline
        assert not np.allclose(out.T_world_cam[:3, :3], np.eye(3), atol=1e-3)
