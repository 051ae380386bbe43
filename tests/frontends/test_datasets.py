"""Dataset readers: real-data checks on the Open3D living room and the instant-ngp fox, plus synthetic edge cases."""

from __future__ import annotations

import json
import math
from pathlib import Path

import cv2
import numpy as np
import pytest

from frontends.datasets import (
    GL_FROM_CV,
    PRIMESENSE,
    Frame,
    MissingImage,
    NerfTransforms,
    PixelConvention,
    RGBDFolder,
    backproject,
    downscaled,
    keyframe_from_frame,
    read_log_trajectory,
)
from msn_backend import schema
from msn_backend.geometry import matrix_from_pose, quaternion_from_rotation, rotation_from_quaternion
from msn_backend.imaging import decode_depth_png, decode_rgb, scale_intrinsics
from msn_backend.schema import Intrinsics
from tests.conftest import data_file

LIVINGROOM = "rgbd/open3d_livingroom1_clean_micro"
FOX = "images/instant_ngp_fox/transforms.json"


@pytest.fixture(scope="module")
def livingroom() -> RGBDFolder:
    return RGBDFolder(data_file(f"{LIVINGROOM}/test_scene/trajectory.log").parent.parent)


@pytest.fixture(scope="module")
def fox() -> NerfTransforms:
    return NerfTransforms(data_file(FOX), missing=MissingImage.SKIP)


# -- Open3D / Redwood folder -----------------------------------------------------------------------------


def test_livingroom_frames_depth_and_poses(livingroom):
    assert len(livingroom) == 211
    f = livingroom[0]
    assert f.rgb.shape == (480, 640, 3) and f.rgb.dtype == np.uint8
    assert f.depth_m is not None and f.depth_m.shape == (480, 640) and f.depth_m.dtype == np.float32
    valid = f.depth_m > 0
    assert valid.mean() > 0.5
    assert f.depth_m[valid].min() > 0.1 and f.depth_m[valid].max() < 10.0
    assert f.intrinsics == PRIMESENSE
    np.testing.assert_allclose(f.T_world_cam, np.eye(4), atol=1e-7)

    R = livingroom.T_world_cam[:, :3, :3]
    np.testing.assert_allclose(R.transpose(0, 2, 1) @ R, np.broadcast_to(np.eye(3), R.shape), atol=1e-5)
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-5)
    np.testing.assert_array_equal(livingroom.T_world_cam[:, 3], np.broadcast_to([0, 0, 0, 1], (211, 4)))

    last = livingroom[-1]
    assert last.index == 210 and last.stamp_ns == round(210 * 1e9 / 30.0)
    assert [g.index for g in livingroom.frames(step=100, start=5)] == [5, 105, 205]
    with pytest.raises(IndexError):
        livingroom[211]


def test_rgb_is_rgb_order_not_bgr(livingroom):
    Image = pytest.importorskip("PIL.Image")
    f = livingroom[40]
    with Image.open(f.rgb_path) as im:
        pil = np.asarray(im.convert("RGB")).astype(int)
    ours = f.rgb.astype(int)
    same = np.abs(ours - pil).mean()
    swapped = np.abs(ours[:, :, ::-1] - pil).mean()
    assert same < 1.0, same  # two JPEG decoders may differ by rounding, not more
    assert swapped > 5 * max(same, 1.0), (same, swapped)


def _write_log(path: Path, text: str) -> Path:
    path.write_text(text)
    return path


_GOOD_BLOCK = "0 0 1\n1 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n"


@pytest.mark.parametrize(
    ("body", "line", "reason"),
    [
        (_GOOD_BLOCK + "1 1 2\n1 0 0 0\n0 1 0\n0 0 1 0\n0 0 0 1\n", 8, "4 numbers, got 3"),
        (_GOOD_BLOCK + "1 1 2\n1 0 0 0\n0 1 0 x\n0 0 1 0\n0 0 0 1\n", 8, "not a number"),
        (_GOOD_BLOCK + "1 1 2\n1 0 0 0\n0 1 0 0\n", 8, "truncated"),
        (_GOOD_BLOCK + "1 1 2\n1 0 0 0\n0 1.1 0 0\n0 0 1 0\n0 0 0 1\n", 6, "not orthonormal"),
        (_GOOD_BLOCK + "1 1 2\n-1 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n", 6, "reflection"),
        (_GOOD_BLOCK + "1 1\n1 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n", 6, "three integers"),
    ],
)
def test_malformed_log_names_file_and_line(tmp_path, body, line, reason):
    path = _write_log(tmp_path / "bad.log", body)
    with pytest.raises(ValueError, match=reason) as exc:
        read_log_trajectory(path)
    assert str(exc.value).startswith(f"{path}:{line}: ")


def test_log_round_trip_values(tmp_path):
    path = _write_log(tmp_path / "t.log", _GOOD_BLOCK + "\n" + _GOOD_BLOCK.replace("0 0 0\n0 1", "0 0 2.5\n0 1"))
    poses = read_log_trajectory(path)
    assert poses.shape == (2, 4, 4) and poses.dtype == np.float64
    assert poses[1, 0, 3] == 2.5


def _tiny_folder(root: Path, n_images: int, n_depths: int, n_poses: int) -> Path:
    (root / "image").mkdir(parents=True)
    (root / "depth").mkdir()
    (root / "test_scene").mkdir()
    for i in range(n_images):
        cv2.imwrite(str(root / "image" / f"{i:05d}.png"), np.zeros((4, 6, 3), np.uint8))
    for i in range(n_depths):
        cv2.imwrite(str(root / "depth" / f"{i:05d}.png"), np.full((4, 6), 1500, np.uint16))
    (root / "test_scene" / "trajectory.log").write_text(_GOOD_BLOCK * n_poses)
    return root


def test_folder_counts_must_agree(tmp_path):
    k = Intrinsics(fx=5.0, fy=5.0, cx=2.5, cy=1.5, width=6, height=4)
    with pytest.raises(ValueError, match="3 images but 2 poses"):
        RGBDFolder(_tiny_folder(tmp_path / "a", 3, 3, 2), intrinsics=k)
    with pytest.raises(ValueError, match="3 colour images but 2 depth images"):
        RGBDFolder(_tiny_folder(tmp_path / "b", 3, 2, 3), intrinsics=k)
    ok = RGBDFolder(_tiny_folder(tmp_path / "c", 2, 2, 2), intrinsics=k)
    assert ok[1].depth_m is not None and float(ok[1].depth_m[0, 0]) == 1.5
    with pytest.raises(ValueError, match="intrinsics 640x480"):
        RGBDFolder(_tiny_folder(tmp_path / "d", 1, 1, 1))[0]


def test_downscale_scales_intrinsics_and_keeps_points(livingroom):
    f = livingroom[100]
    g = downscaled(f, 320, 240)
    assert g.rgb.shape == (240, 320, 3) and g.depth_m.shape == (240, 320)
    k = g.intrinsics
    assert (k.fx, k.fy, k.cx, k.cy, k.width, k.height) == (
        262.5,
        262.5,
        159.5,
        119.5,
        320,
        240,
    )  # cx' = (cx + 0.5) s - 0.5
    assert RGBDFolder.downscaled(f, 320, 240).intrinsics == k

    # The continuous mapping is exact: new pixel centre u' sits at 2 u' + 0.5 in the full image.
    uv_small = np.array([[0.0, 0.0], [159.5, 119.5], [319.0, 239.0], [17.0, 200.0]])
    z = np.array([1.0, 2.0, 3.0, 4.0])
    np.testing.assert_allclose(
        backproject(k, uv_small, z), backproject(f.intrinsics, 2 * uv_small + 0.5, z), atol=1e-12
    )

    # Every valid depth pixel lands within half a source pixel of the full-resolution point it was taken from.
    v, u = np.nonzero(g.depth_m > 0)
    assert len(u) > 0.5 * 320 * 240
    src_u, src_v = 2 * u + 1, 2 * v + 1  # INTER_NEAREST_EXACT picks floor((u' + 0.5) * 2)
    np.testing.assert_array_equal(g.depth_m[v, u], f.depth_m[src_v, src_u])
    p_small = backproject(k, np.stack([u, v], 1), g.depth_m[v, u])
    p_full = backproject(f.intrinsics, np.stack([src_u, src_v], 1), f.depth_m[src_v, src_u])
    err = np.linalg.norm((p_small - p_full) @ f.T_world_cam[:3, :3].T, axis=1)  # same offset in the world
    assert err.max() < 0.015, err.max()


def test_scale_intrinsics_round_trip():
    k = scale_intrinsics(scale_intrinsics(PRIMESENSE, 160, 120), 640, 480)
    assert k == PRIMESENSE


# -- NeRF transforms.json ----------------------------------------------------------------------------------


def test_fox_missing_images_are_reported(fox):
    with pytest.raises(FileNotFoundError, match="17 of 67 frames have no image"):
        NerfTransforms(fox.path)
    assert len(fox) == 50 and len(fox.missing) == 17
    assert fox.rgb_paths == sorted(fox.rgb_paths)


def test_fox_intrinsics_and_gl_to_cv(fox):
    raw = json.loads(fox.path.read_text())
    f = fox[0]
    assert f.rgb.shape == (1920, 1080, 3) and f.depth_m is None
    assert f.rgb_path is not None and f.rgb_path.name == "0001.jpg"
    k = f.intrinsics
    assert (k.fx, k.fy, k.width, k.height) == (1375.52, 1374.49, 1080, 1920)
    assert k.cx == pytest.approx(554.558 - 0.5) and k.cy == pytest.approx(965.268 - 0.5)
    assert fox.metadata.aabb_scale == 4 and fox.metadata.scale is None
    assert set(fox.metadata.distortion) == {"k1", "k2", "p1", "p2"}

    by_name = {Path(fr["file_path"]).name: np.array(fr["transform_matrix"]) for fr in raw["frames"]}
    for i in (0, 17, 49):
        T_world_gl = by_name[fox.rgb_paths[i].name]
        np.testing.assert_array_equal(fox.T_world_gl[i], T_world_gl)  # poses kept unscaled, unshifted
        T = fox.T_world_cam[i]
        np.testing.assert_array_equal(T[:3, 2], -T_world_gl[:3, 2])  # looks along +z_cv = -z_gl
        np.testing.assert_array_equal(T[:3, 1], -T_world_gl[:3, 1])
        np.testing.assert_array_equal(T[:3, [0, 3]], T_world_gl[:3, [0, 3]])
    np.testing.assert_array_equal(f.T_world_cam, fox.T_world_cam[0])

    # The cameras circle the fox: the optical axes point towards a common region, not away from it.
    centre = fox.T_world_cam[:, :3, 3].mean(axis=0)
    to_centre = centre - fox.T_world_cam[:, :3, 3]
    assert (np.einsum("ij,ij->i", fox.T_world_cam[:, :3, 2], to_centre) > 0).all()


def test_nerf_synthetic_style_paths_angles_and_order(tmp_path):
    (tmp_path / "train").mkdir()
    names = ["r_10", "r_2", "r_1"]
    for n in names:
        cv2.imwrite(str(tmp_path / "train" / f"{n}.png"), np.zeros((8, 10, 3), np.uint8))
    T = np.eye(4)
    frames = [{"file_path": f"./train/{n}", "transform_matrix": (T + 0).tolist()} for n in names]
    frames[0]["transform_matrix"][0][3] = 10.0
    frames[0]["camera_angle_x"] = 2 * math.atan(0.5)  # per-frame override: fx = w
    path = tmp_path / "transforms_train.json"
    path.write_text(json.dumps({"camera_angle_x": 2 * math.atan(1.0), "scale": 0.33, "frames": frames}))

    scene = NerfTransforms(path)
    assert [p.name for p in scene.rgb_paths] == ["r_1.png", "r_2.png", "r_10.png"]
    assert scene.metadata.scale == 0.33
    k = scene[0].intrinsics
    assert (k.width, k.height) == (10, 8)
    assert k.fx == pytest.approx(5.0) and k.fy == pytest.approx(5.0)
    assert (k.cx, k.cy) == (4.5, 3.5)  # image centre in the OpenCV convention
    assert scene[2].intrinsics.fx == pytest.approx(10.0) and scene.T_world_cam[2, 0, 3] == 10.0
    assert NerfTransforms(path, pixel_convention=PixelConvention.OPENCV)[0].intrinsics.cx == 4.5
    np.testing.assert_array_equal(scene.T_world_cam[0], GL_FROM_CV)


def test_nerf_rejects_bad_matrix(tmp_path):
    path = tmp_path / "transforms.json"
    path.write_text(json.dumps({"frames": [{"file_path": "a.png", "transform_matrix": [[1, 0, 0], [0, 1, 0]]}]}))
    with pytest.raises(ValueError, match=r"frames\[0\]: transform_matrix must be 4x4"):
        NerfTransforms(path)


# -- keyframes ---------------------------------------------------------------------------------------------


def test_keyframe_round_trip(livingroom):
    f = livingroom[150]
    kf = keyframe_from_frame(f, robot="r0", source="livingroom", seq=3, kf_id=150)
    back = schema.decode(schema.encode(kf), "Keyframe")
    assert (back.robot, back.source, back.seq, back.id, back.stamp_ns) == ("r0", "livingroom", 3, 150, f.stamp_ns)
    assert back.intrinsics == f.intrinsics
    np.testing.assert_allclose(matrix_from_pose(back.T_world_cam), f.T_world_cam, atol=1e-6)

    rgb = decode_rgb(back.rgb)
    assert rgb.shape == f.rgb.shape and rgb.dtype == np.uint8
    assert np.abs(rgb.astype(int) - f.rgb).mean() < 2.0
    depth = decode_depth_png(back.depth)
    assert depth.dtype == np.float32
    np.testing.assert_array_equal(depth == 0, f.depth_m == 0)
    assert np.abs(depth - f.depth_m).max() <= 0.0005 + 1e-6  # millimetre rounding; exact for millimetre input


def test_keyframe_rgb_only_and_depth_clipping():
    k = Intrinsics(fx=4.0, fy=4.0, cx=1.5, cy=1.5, width=4, height=4)
    rgb = np.zeros((4, 4, 3), np.uint8)
    rgb[..., 0] = 200  # pure red survives as red, not blue
    depth = np.array([[0.0, np.nan, -1.0, 70.0]] * 4, np.float32)
    f = Frame(index=0, rgb=rgb, depth_m=depth, T_world_cam=np.eye(4), intrinsics=k, stamp_ns=0)
    kf = schema.decode(schema.encode(keyframe_from_frame(f, "r0", "s", 0, 0)), "Keyframe")
    assert decode_rgb(kf.rgb)[..., 0].min() > 190 and decode_rgb(kf.rgb)[..., 2].max() < 10
    np.testing.assert_array_equal(decode_depth_png(kf.depth)[0], np.float32([0.0, 0.0, 0.0, 65.535]))
    no_depth = Frame(index=0, rgb=rgb, depth_m=None, T_world_cam=np.eye(4), intrinsics=k, stamp_ns=0)
    assert schema.decode(schema.encode(keyframe_from_frame(no_depth, "r0", "s", 1, 1)), "Keyframe").depth is None
    with pytest.raises(ValueError, match="rgb must be"):
        Frame(index=0, rgb=rgb[:2], depth_m=None, T_world_cam=np.eye(4), intrinsics=k, stamp_ns=0)


def test_quaternion_from_rotation_is_robust():
    rng = np.random.default_rng(0)
    rotations = [np.eye(3), np.diag([1.0, -1.0, -1.0]), np.diag([-1.0, 1.0, -1.0]), np.diag([-1.0, -1.0, 1.0])]
    for _ in range(200):
        q = rng.normal(size=4)
        rotations.append(rotation_from_quaternion(q))
    axis = np.array([1.0, 2.0, 3.0]) / math.sqrt(14.0)
    K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    for angle in (math.pi - 1e-9, math.pi, 1e-12):
        rotations.append(np.eye(3) + math.sin(angle) * K + (1 - math.cos(angle)) * K @ K)
    for R in rotations:
        q = quaternion_from_rotation(R + 1e-7)  # print rounding is projected away
        assert abs(np.linalg.norm(q) - 1.0) < 1e-12 and q[3] >= 0
        np.testing.assert_allclose(rotation_from_quaternion(q), R, atol=1e-6)
