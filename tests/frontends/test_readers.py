"""Dataset readers on real files: shared/data folders as they are, and tiny TUM / EuRoC / KITTI / ROS bag layouts
built in tmp_path from real living-room images, real ground-truth files and the real file formats."""

from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from frontends.datasets import PRIMESENSE, MissingImage, NerfTransforms, RGBDFolder, downscaled
from frontends.readers import (
    TUM_INTRINSICS,
    DatasetError,
    DatasetFormat,
    EuRoC,
    FrameSequence,
    KittiCamera,
    KittiOdometry,
    RosBag,
    TumCamera,
    TumRGBD,
    associate,
    detect_format,
    open_dataset,
    seconds_to_ns,
)
from msn_backend.schema import Intrinsics
from tests.conftest import data_file

LIVINGROOM = "rgbd/open3d_livingroom1_clean_micro"
SAMPLES = "rgbd/open3d_rgbd_samples"
EVO = "trajectories/evo_test_data"


def _livingroom_root() -> Path:
    return data_file(f"{LIVINGROOM}/test_scene/trajectory.log").parent.parent


def _livingroom_images(n: int, step: int = 10) -> list[tuple[np.ndarray, np.ndarray]]:
    """(bgr uint8, depth uint16 mm) of n real living-room frames."""
    root = _livingroom_root()
    out = []
    for i in range(0, n * step, step):
        bgr = cv2.imread(str(root / "image" / f"{i:05d}.jpg"))
        depth = cv2.imread(str(root / "depth" / f"{i:05d}.png"), cv2.IMREAD_UNCHANGED)
        out.append((bgr, depth))
    return out


# -- existing layouts through open_dataset ----------------------------------------------------------------


def test_livingroom_auto_and_selection():
    root = _livingroom_root()
    assert detect_format(root) is DatasetFormat.RGBD_FOLDER
    full = open_dataset(root)
    assert isinstance(full, RGBDFolder) and isinstance(full, FrameSequence) and len(full) == 211
    sel = open_dataset(root, stride=50, start=10, end=200)
    assert len(sel) == 4
    assert [f.index for f in sel] == [10, 60, 110, 160]
    f = sel[-1]
    assert f.index == 160 and f.depth_m is not None
    np.testing.assert_array_equal(f.T_world_cam, full.T_world_cam[160])
    assert len(open_dataset(root, start=300)) == 0
    with pytest.raises(ValueError, match="stride"):
        open_dataset(root, stride=0)


def test_open3d_samples_root_log():
    root = data_file(f"{SAMPLES}/trajectory.log").parent
    seq = open_dataset(root)
    assert len(seq) == 5
    f = seq[4]
    assert f.depth_m is not None and f.depth_m.max() > 0.5 and f.T_world_cam.shape == (4, 4)


def test_fox_through_open_dataset():
    path = data_file("images/instant_ngp_fox/transforms.json")
    assert detect_format(path) is DatasetFormat.NERF
    with pytest.raises(DatasetError, match="17 of 67 frames have no image"):
        open_dataset(path)
    fox = open_dataset(path.parent, missing=MissingImage.SKIP, stride=25)
    assert isinstance(fox.source, NerfTransforms) and len(fox) == 2 and fox[1].index == 25


# -- TUM RGB-D ---------------------------------------------------------------------------------------------


def _tum_layout(root: Path) -> tuple[Path, list[int]]:
    """Frame 0: the real TUM frame from Open3D's samples; frames 1-4 living-room frames in TUM's depth scale.

    Colour stamps sit on real fr1_xyz ground-truth times (one halfway between two samples, one before the first);
    depth lags by 10 ms, one stray depth is 50 ms off (unpaired) and one colour image has no depth at all.
    """
    gt_src = data_file(f"{EVO}/freiburg1_xyz-groundtruth.txt")
    tum = data_file(f"{SAMPLES}/other_formats/TUM_color.png").parent
    (root / "rgb").mkdir(parents=True)
    (root / "depth").mkdir()
    (root / "groundtruth.txt").write_text(gt_src.read_text())
    gt = [line.split()[0] for line in gt_src.read_text().splitlines() if line and not line.startswith("#")]
    os.symlink(tum / "TUM_color.png", root / "rgb" / "0.png")
    os.symlink(tum / "TUM_depth.png", root / "depth" / "0.png")
    for i, (bgr, depth_mm) in enumerate(_livingroom_images(5), start=1):
        cv2.imwrite(str(root / "rgb" / f"{i}.png"), bgr)
        cv2.imwrite(str(root / "depth" / f"{i}.png"), (depth_mm.astype(np.uint32) * 5).clip(0, 65535).astype(np.uint16))
    g = [seconds_to_ns(s) for s in gt]
    stamps = [g[10], g[20], (g[30] + g[31]) // 2, g[40], g[0] - 500_000_000, g[60]]
    rgb = ["# color images", "# timestamp filename"] + [f"{s / 1e9:.6f} rgb/{i}.png" for i, s in enumerate(stamps)]
    depth = ["# depth maps"] + [f"{(s + 10_000_000) / 1e9:.6f} depth/{i}.png" for i, s in enumerate(stamps[:5])]
    depth.append(f"{(stamps[5] + 50_000_000) / 1e9:.6f} depth/0.png")  # 50 ms off: no pair
    (root / "rgb.txt").write_text("\n".join(rgb) + "\n")
    (root / "depth.txt").write_text("\n".join(depth) + "\n")
    return root, stamps


def test_tum_sequence(tmp_path):
    root, stamps = _tum_layout(tmp_path / "rgbd_dataset_freiburg1_xyz")
    assert detect_format(root) is DatasetFormat.TUM
    seq = open_dataset(root)
    assert isinstance(seq, TumRGBD) and seq.camera is TumCamera.FREIBURG1
    assert len(seq) == 5  # the sixth colour image has no depth within 20 ms
    assert [f.rgb_path.name for f in seq] == ["4.png", "0.png", "1.png", "2.png", "3.png"]  # by time
    f0 = seq[1]
    assert f0.intrinsics == TUM_INTRINSICS[TumCamera.FREIBURG1][0] and f0.distortion is not None
    assert f0.stamp_ns == stamps[0] and f0.rgb_path.name == "0.png"
    valid = f0.depth_m[f0.depth_m > 0]
    assert 0.3 < float(np.median(valid)) < 5.0, np.median(valid)  # scale 5000: a desk scene at metres, not 5x

    # Living-room millimetres written at 5000/m read back exactly in metres.
    depth_mm = _livingroom_images(1)[0][1]
    np.testing.assert_allclose(seq[2].depth_m, depth_mm.astype(np.float32) / 1000.0, rtol=1e-6)

    gt_lines = [line.split() for line in (root / "groundtruth.txt").read_text().splitlines() if line and line[0] != "#"]

    def gt(k: int) -> np.ndarray:
        v = np.array(gt_lines[k][1:], float)
        T = np.eye(4)
        T[:3, :3] = Rotation.from_quat(v[3:]).as_matrix()
        T[:3, 3] = v[:3]
        return T

    np.testing.assert_allclose(f0.T_world_cam, gt(10), atol=1e-9)
    np.testing.assert_allclose(seq[2].T_world_cam, gt(20), atol=1e-9)
    mid = seq[3].T_world_cam
    np.testing.assert_allclose(mid[:3, 3], (gt(30)[:3, 3] + gt(31)[:3, 3]) / 2, atol=1e-6)
    assert seq[0].T_world_cam is None  # before the mocap started

    assert TumRGBD(root, camera=TumCamera.FREIBURG3)[1].intrinsics.fx == 535.4
    assert TumRGBD(root, intrinsics=PRIMESENSE)[0].distortion is None
    (root / "depth.txt").unlink()
    rgb_only = TumRGBD(root)
    assert len(rgb_only) == 6 and rgb_only[5].depth_m is None  # every colour image, no depth


def test_tum_errors(tmp_path):
    root, _ = _tum_layout(tmp_path / "rgbd_dataset_freiburg2_desk")
    assert TumRGBD(root).camera is TumCamera.FREIBURG2
    (root / "rgb" / "3.png").unlink()
    with pytest.raises(DatasetError, match=r"rgb\.txt:6: .*3\.png does not exist"):
        open_dataset(root)
    bad = tmp_path / "b"
    bad.mkdir()
    (bad / "rgb.txt").write_text("# nothing\n")
    with pytest.raises(DatasetError, match=r"rgb\.txt: lists no images"):
        open_dataset(bad, DatasetFormat.TUM)


def test_associate_like_tum():
    # Closest first, each stamp used once, nothing beyond max_dt.
    assert associate([0, 100, 200], [95, 105, 400], 20) == [(1, 0)]
    assert associate([100, 104], [103], 10) == [(1, 0)]
    assert associate([0, 1000], [5, 1030], 20) == [(0, 0)]
    assert seconds_to_ns("1305031098.6659") == 1305031098665900000
    assert seconds_to_ns("1.037359e-01") == 103735900


# -- EuRoC -------------------------------------------------------------------------------------------------

_CAM0_T_BS = [
    [0.0148655429818, -0.999880929698, 0.00414029679422, -0.0216401454975],
    [0.999557249008, 0.0149672133247, 0.025715529948, -0.064676986768],
    [-0.0257744366974, 0.00375618835797, 0.999660727178, 0.00981073058949],
    [0.0, 0.0, 0.0, 1.0],
]
_CAM1_T_BS = [
    [0.0125552670891, -0.999755099723, 0.0182237714554, -0.0198435579556],
    [0.999598781151, 0.0130119051815, 0.0251588363115, 0.0453689425024],
    [-0.0253898008918, 0.0179005838253, 0.999517347078, 0.00786212447038],
    [0.0, 0.0, 0.0, 1.0],
]


def _sensor_yaml(T_BS: list[list[float]], k: list[float], dist: list[float]) -> str:
    data = ", ".join(f"{v!r}" for row in T_BS for v in row)
    return (
        "%YAML:1.0\n# General sensor definitions.\nsensor_type: camera\ncomment: VI-Sensor cam (MT9M034)\n\n"
        f"T_BS:\n  cols: 4\n  rows: 4\n  data: [{data}]\n\nrate_hz: 20\nresolution: [640, 480]\n"
        f"camera_model: pinhole\nintrinsics: {k} #fu, fv, cu, cv\ndistortion_model: radial-tangential\n"
        f"distortion_coefficients: {dist}\n"
    )


def _euroc_layout(root: Path) -> tuple[Path, list[int], list[list[str]]]:
    gt_src = data_file(f"{EVO}/V102_groundtruth.csv")
    mav0 = root / "mav0"
    gt_dir = mav0 / "state_groundtruth_estimate0"
    gt_dir.mkdir(parents=True)
    (gt_dir / "data.csv").write_text(gt_src.read_text())
    rows = [line.split(",") for line in gt_src.read_text().splitlines() if line and not line.startswith("#")]
    g = [int(r[0]) for r in rows]
    stamps = [g[100], g[400], (g[700] + g[701]) // 2, g[0] - 10**9]
    images = _livingroom_images(len(stamps))
    for cam, T_BS, k, dist in (
        ("cam0", _CAM0_T_BS, [458.654, 457.296, 367.215, 248.375], [-0.28340811, 0.07395907, 0.00019359, 1.76e-05]),
        ("cam1", _CAM1_T_BS, [457.587, 456.134, 379.999, 255.238], [-0.28368365, 0.07451284, -0.00010473, -3.5e-05]),
    ):
        (mav0 / cam / "data").mkdir(parents=True)
        (mav0 / cam / "sensor.yaml").write_text(_sensor_yaml(T_BS, k, dist))
        lines = ["#timestamp [ns],filename"]
        for s, (bgr, _) in zip(stamps, images, strict=True):
            gray = cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY)
            cv2.imwrite(str(mav0 / cam / "data" / f"{s}.png"), gray if cam == "cam0" else gray[:, ::-1])
            lines.append(f"{s},{s}.png")
        (mav0 / cam / "data.csv").write_text("\n".join(lines) + "\n")
    return root, stamps, rows


def test_euroc_stereo_and_body_to_camera(tmp_path):
    root, stamps, rows = _euroc_layout(tmp_path / "V1_02_medium")
    assert detect_format(root) is DatasetFormat.EUROC
    seq = open_dataset(root)
    assert isinstance(seq, EuRoC) and len(seq) == 4
    f = seq[0]
    assert f.stamp_ns == stamps[0] and f.depth_m is None
    assert (f.intrinsics.fx, f.intrinsics.cx, f.intrinsics.width) == (458.654, 367.215, 640)
    np.testing.assert_allclose(f.distortion, [-0.28340811, 0.07395907, 0.00019359, 1.76e-05])
    assert (f.rgb[..., 0] == f.rgb[..., 2]).all()  # grey camera, replicated

    def T_world_body(k: int) -> np.ndarray:
        v = np.array(rows[k][1:8], float)
        T = np.eye(4)
        T[:3, :3] = Rotation.from_quat([v[4], v[5], v[6], v[3]]).as_matrix()  # file order is w, x, y, z
        T[:3, 3] = v[:3]
        return T

    T_BS0, T_BS1 = np.array(_CAM0_T_BS), np.array(_CAM1_T_BS)
    np.testing.assert_allclose(f.T_world_cam, T_world_body(100) @ T_BS0, atol=1e-9)
    np.testing.assert_allclose(seq[1].T_world_cam, T_world_body(400) @ T_BS0, atol=1e-9)
    mid = seq[2].T_world_cam
    between = (T_world_body(700) @ T_BS0, T_world_body(701) @ T_BS0)
    assert np.linalg.norm(mid[:3, 3] - between[0][:3, 3]) <= np.linalg.norm(between[1][:3, 3] - between[0][:3, 3])
    assert seq[3].T_world_cam is None
    # T_BS, not its inverse: camera x is body +y (the inverse would make it body -y).
    assert f.T_world_cam[:3, 0] @ T_world_body(100)[:3, 1] > 0.99

    r = f.right
    assert r is not None and not r.rectified and r.intrinsics.fx == 457.587
    np.testing.assert_allclose(r.T_left_right, np.linalg.inv(T_BS0) @ T_BS1, atol=1e-12)
    assert r.baseline_m == pytest.approx(0.110, abs=0.002)  # the VI-sensor baseline
    assert r.T_left_right[0, 3] > 0.1  # cam1 sits to the right (+x) of cam0
    np.testing.assert_array_equal(r.rgb, f.rgb[:, ::-1])
    assert EuRoC(root, stereo=False)[0].right is None


def test_euroc_errors(tmp_path):
    root, _, _ = _euroc_layout(tmp_path / "seq")
    (root / "mav0" / "cam1" / "sensor.yaml").write_text("T_BS: {data: [1, 2]}\nresolution: [640, 480]\n")
    with pytest.raises(DatasetError, match=r"cam1/sensor\.yaml: needs intrinsics"):
        open_dataset(root)
    (root / "mav0" / "cam0" / "sensor.yaml").unlink()
    with pytest.raises(DatasetError, match=r"cam0/sensor\.yaml: missing"):
        open_dataset(root)


# -- KITTI odometry ----------------------------------------------------------------------------------------

_KITTI_00_CALIB = """P0: 7.188560000000e+02 0.000000000000e+00 6.071928000000e+02 0.000000000000e+00 0.000000000000e+00 7.188560000000e+02 1.852157000000e+02 0.000000000000e+00 0.000000000000e+00 0.000000000000e+00 1.000000000000e+00 0.000000000000e+00
P1: 7.188560000000e+02 0.000000000000e+00 6.071928000000e+02 -3.861448000000e+02 0.000000000000e+00 7.188560000000e+02 1.852157000000e+02 0.000000000000e+00 0.000000000000e+00 0.000000000000e+00 1.000000000000e+00 0.000000000000e+00
P2: 7.188560000000e+02 0.000000000000e+00 6.071928000000e+02 4.538225000000e+01 0.000000000000e+00 7.188560000000e+02 1.852157000000e+02 -1.130887000000e-01 0.000000000000e+00 0.000000000000e+00 1.000000000000e+00 3.779761000000e-03
P3: 7.188560000000e+02 0.000000000000e+00 6.071928000000e+02 -3.372877000000e+02 0.000000000000e+00 7.188560000000e+02 1.852157000000e+02 2.369057000000e+00 0.000000000000e+00 0.000000000000e+00 1.000000000000e+00 4.915215000000e-03
Tr: 4.276802385584e-04 -9.999672484946e-01 -8.084491683471e-03 -1.198459927713e-02 -7.210626507497e-03 8.081198471645e-03 -9.999413164504e-01 -5.403984729748e-02 9.999738645903e-01 4.859485810390e-04 -7.206933692422e-03 -2.921968648686e-01
"""  # noqa: E501 - the real file's line format


def _kitti_layout(root: Path, n: int = 4) -> Path:
    seq = root / "sequences" / "00"
    for d in ("image_0", "image_1", "image_2", "image_3"):
        (seq / d).mkdir(parents=True)
    for i, (bgr, _) in enumerate(_livingroom_images(n)):
        gray = cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY)
        for d, img in (("image_0", gray), ("image_1", gray[:, ::-1]), ("image_2", bgr), ("image_3", bgr[:, ::-1])):
            cv2.imwrite(str(seq / d / f"{i:06d}.png"), img)
    (seq / "calib.txt").write_text(_KITTI_00_CALIB)
    times = data_file(f"{EVO}/KITTI_00_gt_times.txt").read_text().splitlines()[:n]
    (seq / "times.txt").write_text("\n".join(times) + "\n")
    (root / "poses").mkdir()
    poses = data_file("trajectories/kitti_odometry_gt/00.txt").read_text().splitlines()[: 50 * n : 50]
    (root / "poses" / "00.txt").write_text("\n".join(poses) + "\n")
    return seq


def test_kitti_gray_and_color(tmp_path):
    seq_dir = _kitti_layout(tmp_path / "dataset")
    assert detect_format(seq_dir) is DatasetFormat.KITTI
    seq = open_dataset(seq_dir)
    assert isinstance(seq, KittiOdometry) and len(seq) == 4
    poses = np.loadtxt(tmp_path / "dataset" / "poses" / "00.txt").reshape(-1, 3, 4)
    f = seq[3]
    np.testing.assert_allclose(f.T_world_cam[:3], poses[3], atol=1e-12)
    assert f.stamp_ns == seconds_to_ns("3.110752e-01")
    assert (f.intrinsics.fx, f.intrinsics.cx, f.intrinsics.cy) == (718.856, 607.1928, 185.2157)
    r = f.right
    assert r is not None and r.rectified
    np.testing.assert_allclose(r.T_left_right[:3, 3], [386.1448 / 718.856, 0, 0], atol=1e-12)
    np.testing.assert_array_equal(r.rgb, f.rgb[:, ::-1])

    color = KittiOdometry(seq_dir, camera=KittiCamera.COLOR)
    assert open_dataset(seq_dir, "kitti", camera="color")[0].rgb_path.parent.name == "image_2"
    g = color[3]
    assert not (g.rgb[..., 0] == g.rgb[..., 2]).all()
    K = np.array([[718.856, 0, 607.1928], [0, 718.856, 185.2157], [0, 0, 1]])
    t2 = np.linalg.solve(K, [45.38225, -0.1130887, 0.003779761])  # cam2 sees X_0 at X_0 + t2
    T_cam0_cam2 = np.eye(4)
    T_cam0_cam2[:3, 3] = -t2
    np.testing.assert_allclose(g.T_world_cam, f.T_world_cam @ T_cam0_cam2, atol=1e-12)
    assert g.right.baseline_m == pytest.approx(0.532, abs=0.01)

    half = downscaled(g, 320, 240)  # the right view follows, the stereo geometry stays
    assert half.right.rgb.shape == (240, 320, 3) and half.right.intrinsics == half.intrinsics
    np.testing.assert_array_equal(half.right.T_left_right, g.right.T_left_right)


def test_kitti_errors(tmp_path):
    seq_dir = _kitti_layout(tmp_path / "dataset")
    (seq_dir / "times.txt").write_text("0.0\n0.1\n")
    with pytest.raises(DatasetError, match=r"times\.txt: 2 times for 4 images"):
        open_dataset(seq_dir)
    (seq_dir / "calib.txt").write_text("P0: 1 2 3\n")
    with pytest.raises(DatasetError, match=r"calib\.txt:1: expected 12 fields"):
        open_dataset(seq_dir, DatasetFormat.KITTI)


# -- ROS bags ----------------------------------------------------------------------------------------------


def _write_bag(path: Path, kind: str, compressed: bool = False, with_info: bool = True) -> list[tuple]:
    """Three living-room frames at 160x120 on a RealSense-like topic layout; returns (stamp, rgb, depth_mm)."""
    from rosbags.typesys import Stores, get_typestore

    ros1 = kind == "rosbag1"
    ts = get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)
    T = ts.types
    Header, Time = T["std_msgs/msg/Header"], T["builtin_interfaces/msg/Time"]
    Image, CImage, Info = (
        T["sensor_msgs/msg/Image"],
        T["sensor_msgs/msg/CompressedImage"],
        T["sensor_msgs/msg/CameraInfo"],
    )
    Roi = T["sensor_msgs/msg/RegionOfInterest"]
    k = [131.25, 0.0, 79.5, 0.0, 131.25, 59.5, 0.0, 0.0, 1.0]

    def header(stamp: int) -> object:
        t = Time(sec=stamp // 10**9, nanosec=stamp % 10**9)
        return Header(seq=0, stamp=t, frame_id="cam") if ros1 else Header(stamp=t, frame_id="cam")

    def info(stamp: int) -> object:
        d = np.array([0.1, -0.05, 0, 0, 0], float)
        rr, pp = np.eye(3).ravel(), np.array([131.25, 0, 79.5, 0, 0, 131.25, 59.5, 0, 0, 0, 1, 0], float)
        fields = ("D", "K", "R", "P") if ros1 else ("d", "k", "r", "p")
        roi = Roi(x_offset=0, y_offset=0, height=0, width=0, do_rectify=False)
        return Info(
            header=header(stamp),
            height=120,
            width=160,
            distortion_model="plumb_bob",
            binning_x=0,
            binning_y=0,
            roi=roi,
            **dict(zip(fields, (d, np.array(k), rr, pp), strict=True)),
        )

    frames = []
    for i, (bgr, depth) in enumerate(_livingroom_images(3, step=30)):
        bgr = cv2.resize(bgr, (160, 120), interpolation=cv2.INTER_AREA)
        depth = cv2.resize(depth, (160, 120), interpolation=cv2.INTER_NEAREST)
        frames.append((1_700_000_000_000_000_000 + i * 33_333_333, bgr, depth))

    def serialize(msg: object, typ: str) -> bytes:
        return ts.serialize_ros1(msg, typ) if ros1 else ts.serialize_cdr(msg, typ)

    if ros1:
        from rosbags.rosbag1 import Writer

        writer = Writer(path)
    else:
        from rosbags.rosbag2 import StoragePlugin, Writer

        plugin = StoragePlugin.MCAP if kind == "mcap" else StoragePlugin.SQLITE3
        writer = Writer(path, version=9, storage_plugin=plugin)
    image_type = "sensor_msgs/msg/CompressedImage" if compressed else "sensor_msgs/msg/Image"
    with writer:
        color = writer.add_connection(
            "/camera/color/image_raw" + ("/compressed" if compressed else ""), image_type, typestore=ts
        )
        depth_c = writer.add_connection("/camera/depth/image_rect_raw", "sensor_msgs/msg/Image", typestore=ts)
        info_c = writer.add_connection("/camera/color/camera_info", "sensor_msgs/msg/CameraInfo", typestore=ts)
        for stamp, bgr, depth in frames:
            bag_t = stamp + 5_000_000  # recorded a little after capture
            if compressed:
                ok, buf = cv2.imencode(".png", bgr)
                msg = CImage(header=header(stamp), format="bgr8; png compressed bgr8", data=buf.ravel())
            else:
                rgb = bgr[:, :, ::-1].copy()
                msg = Image(
                    header=header(stamp), height=120, width=160, encoding="rgb8", is_bigendian=0, step=480,
                    data=rgb.ravel(),
                )  # fmt: skip
            writer.write(color, bag_t, serialize(msg, image_type))
            dmsg = Image(
                header=header(stamp + 3_000_000), height=120, width=160, encoding="16UC1", is_bigendian=0, step=320,
                data=depth.astype("<u2").view(np.uint8).ravel(),
            )  # fmt: skip
            writer.write(depth_c, bag_t + 1000, serialize(dmsg, "sensor_msgs/msg/Image"))
            if with_info:
                writer.write(info_c, bag_t + 2000, serialize(info(stamp), "sensor_msgs/msg/CameraInfo"))
    return frames


@pytest.mark.parametrize(("kind", "name"), [("rosbag2", "bag2"), ("mcap", "bag_mcap"), ("rosbag1", "t.bag")])
def test_rosbag_round_trip(tmp_path, kind, name):
    path = tmp_path / name
    frames = _write_bag(path, kind)
    assert detect_format(path) is DatasetFormat.ROSBAG
    with open_dataset(path) as bag:
        assert isinstance(bag, RosBag)
        assert bag.image_topic == "/camera/color/image_raw"
        assert bag.depth_topic == "/camera/depth/image_rect_raw"
        assert bag.camera_info_topic == "/camera/color/camera_info"
        assert len(bag) == 3
        for f, (stamp, bgr, depth) in zip(bag, frames, strict=True):
            assert f.stamp_ns == stamp and f.T_world_cam is None
            np.testing.assert_array_equal(f.rgb, bgr[:, :, ::-1])
            np.testing.assert_array_equal(f.depth_m, depth.astype(np.float32) / np.float32(1000.0))
        k = bag[1].intrinsics
        assert (k.fx, k.cx, k.cy, k.width, k.height) == (131.25, 79.5, 59.5, 160, 120)
        np.testing.assert_allclose(bag[0].distortion, [0.1, -0.05, 0, 0, 0])


def test_rosbag_compressed_topics_and_errors(tmp_path):
    path = tmp_path / "c_bag"
    frames = _write_bag(path, "rosbag2", compressed=True)
    bag = RosBag(path, depth_topic="/camera/depth/image_rect_raw")
    assert bag.image_topic == "/camera/color/image_raw/compressed" and len(bag) == 3
    np.testing.assert_array_equal(bag[2].rgb, frames[2][1][:, :, ::-1])  # PNG is lossless
    bag.close()
    with pytest.raises(DatasetError, match="no image topic '/nope'"):
        RosBag(path, image_topic="/nope")

    no_info = tmp_path / "n_bag"
    _write_bag(no_info, "rosbag2", with_info=False)
    with pytest.raises(DatasetError, match="no CameraInfo for /camera/color/image_raw"):
        open_dataset(no_info)
    k = RosBag(no_info, intrinsics=Intrinsics(fx=100.0, fy=100.0, cx=79.5, cy=59.5, width=160, height=120))
    assert k[0].intrinsics.fx == 100.0
    k.close()


# -- detection errors --------------------------------------------------------------------------------------


def test_unknown_and_missing_layouts(tmp_path):
    with pytest.raises(DatasetError, match="does not exist"):
        open_dataset(tmp_path / "nowhere")
    with pytest.raises(DatasetError, match="unknown layout"):
        open_dataset(tmp_path)
    (tmp_path / "notes.txt").write_text("x")
    with pytest.raises(DatasetError, match="neither a ROS bag"):
        open_dataset(tmp_path / "notes.txt")
    assert issubclass(DatasetError, ValueError)


def test_dataset_cli(capsys):
    import json

    from frontends.cli import main

    root = _livingroom_root()
    assert main(["dataset", str(root), "--stride", "50", "--start", "10"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["reader"] == "RGBDFolder" and report["frames"] == 5 and report["last_index"] == 210
    assert report["depth"] and report["reference_pose"] and report["stereo_baseline_m"] is None
    assert main(["dataset", str(root / "image")]) == 1
    assert "unknown layout" in capsys.readouterr().err
