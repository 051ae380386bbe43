"""Readers for public SLAM recordings (TUM RGB-D, EuRoC, KITTI odometry, ROS bags) behind one :func:`open_dataset`.

Every reader is a :class:`FrameSequence` (``len``, indexing, iteration) of :class:`frontends.datasets.Frame` in the
conventions of ``frontends.datasets``: RGB uint8 (grey cameras replicated to three channels), depth float32 metres,
``T_world_cam`` a 4x4 OpenCV camera-to-world reference pose or None where the recording has none for that instant,
OpenCV pixel centres, and real capture times in ``stamp_ns``. Images are read lazily, one frame per index.

Frame conventions per dataset (why each pose is what it is):

- TUM RGB-D: ``groundtruth.txt`` already gives the colour camera's optical frame in the mocap world.
- EuRoC: ``state_groundtruth_estimate0`` is the body (IMU) frame; ``T_world_cam = T_world_body @ T_BS`` with
  ``T_BS`` (body <- sensor) from the camera's ``sensor.yaml``.
- KITTI: ``poses/NN.txt`` is the rectified left grey camera (cam0); the colour camera (cam2) differs by the
  translation in its projection matrix ``P2``.

Anything missing or inconsistent raises :class:`DatasetError` naming the file and what is wrong.
"""

from __future__ import annotations

import enum
import re
import struct
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import cv2
import numpy as np
import yaml
from scipy.spatial.transform import Rotation, Slerp

from frontends.datasets import PRIMESENSE, Frame, NerfTransforms, RGBDFolder, StereoView, _FrameSequence
from frontends.datasets import _read_depth as read_depth_png
from msn_backend.geometry import rotation_from_quaternion
from msn_backend.schema import Intrinsics

TUM_MAX_DT_S = 0.02
"""Largest colour/depth time difference TUM's ``associate.py`` pairs by default."""
TUM_DEPTH_SCALE = 5000.0
"""TUM depth PNGs store depth * 5000."""
GROUND_TRUTH_MAX_GAP_S = 0.1
"""Largest gap between two ground-truth samples a pose is interpolated across; beyond it the pose is unknown."""
STEREO_MAX_DT_NS = 1_000_000
"""Largest left/right time difference of a stereo pair (EuRoC cameras are hardware-triggered together)."""


class DatasetError(ValueError):
    """A recording that is missing files or whose files disagree; the message names the file and the problem."""


class DatasetFormat(enum.StrEnum):
    AUTO = "auto"
    RGBD_FOLDER = "rgbd-folder"
    """Open3D / Redwood: ``image/`` + ``depth/`` + a ``.log`` trajectory."""
    NERF = "nerf"
    """NeRF / instant-ngp ``transforms.json``."""
    TUM = "tum"
    EUROC = "euroc"
    KITTI = "kitti"
    ROSBAG = "rosbag"
    """rosbag1 ``.bag``, rosbag2 folder (sqlite3 or MCAP), or a bare ``.mcap`` file."""


@runtime_checkable
class FrameSequence(Protocol):
    """What every reader offers; front-ends take this, not a concrete reader."""

    def __len__(self) -> int: ...

    def __getitem__(self, i: int) -> Frame: ...

    def reference(self, i: int) -> tuple[int, np.ndarray | None]: ...

    def __iter__(self) -> Iterator[Frame]: ...


class Selection(_FrameSequence):
    """Frames ``start, start + stride, ...`` (before ``end``) of another sequence; ``Frame.index`` is unchanged."""

    def __init__(self, source: FrameSequence, stride: int = 1, start: int = 0, end: int | None = None):
        if stride < 1:
            raise ValueError(f"stride must be >= 1, got {stride}")
        if start < 0 or (end is not None and end < 0):
            raise ValueError(f"start and end must be >= 0, got {start} and {end}")
        self.source = source
        self.indices = range(start, len(source) if end is None else min(end, len(source)), stride)

    def __len__(self) -> int:
        return len(self.indices)

    def _load(self, i: int) -> Frame:
        return self.source[self.indices[i]]

    def reference(self, i: int) -> tuple[int, np.ndarray | None]:
        return self.source.reference(self.indices[i])

    def close(self) -> None:
        if hasattr(self.source, "close"):
            self.source.close()

    def __enter__(self) -> Selection:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


# -- small parsers ---------------------------------------------------------------------------------------


def seconds_to_ns(text: str) -> int:
    """Decimal seconds (``1305031098.6659``, ``1.037359e-01``) -> integer ns without float rounding of the epoch."""
    m = re.fullmatch(r"([+-]?)(\d*)(?:\.(\d*))?", text)
    if m is None or not (m.group(2) or m.group(3)):
        return round(float(text) * 1e9)  # exponent notation: values are small, float is exact enough
    sign = -1 if m.group(1) == "-" else 1
    frac = (m.group(3) or "")[:9].ljust(9, "0")
    return sign * (int(m.group(2) or 0) * 1_000_000_000 + int(frac))


def _data_lines(path: Path, sep: str | None = None) -> list[tuple[int, list[str]]]:
    """(line number, fields) of the non-empty, non-comment lines."""
    if not path.is_file():
        raise DatasetError(f"{path}: missing")
    out = []
    for n, line in enumerate(path.read_text().splitlines(), start=1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        out.append((n, [t.strip() for t in line.split(sep)] if sep else line.split()))
    return out


def _floats(path: Path, n: int, toks: Sequence[str], count: int) -> list[float]:
    if len(toks) < count:
        raise DatasetError(f"{path}:{n}: expected {count} fields, got {len(toks)}")
    try:
        return [float(t) for t in toks[:count]]
    except ValueError:
        raise DatasetError(f"{path}:{n}: not a number in {' '.join(toks)!r}") from None


def _matrix(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t
    return T


def _inv(T: np.ndarray) -> np.ndarray:
    R, t = T[:3, :3], T[:3, 3]
    return _matrix(R.T, -R.T @ t)


@dataclass(frozen=True, eq=False)
class Trajectory:
    """Timestamped rigid poses, interpolated (linear translation, slerp rotation) at query times."""

    stamps_ns: np.ndarray
    """(N,) int64, strictly increasing."""
    T: np.ndarray
    """(N, 4, 4) float64."""

    def at(self, stamp_ns: int, max_gap_ns: int = round(GROUND_TRUTH_MAX_GAP_S * 1e9)) -> np.ndarray | None:
        """The pose at ``stamp_ns``; None outside the samples or across a gap longer than ``max_gap_ns``."""
        s = self.stamps_ns
        j = int(np.searchsorted(s, stamp_ns))
        if j < len(s) and s[j] == stamp_ns:
            return self.T[j].copy()
        if j == 0 or j == len(s) or s[j] - s[j - 1] > max_gap_ns:
            return None
        a = (stamp_ns - s[j - 1]) / (s[j] - s[j - 1])
        rots = Rotation.from_matrix(self.T[j - 1 : j + 1, :3, :3])
        R = Slerp([0.0, 1.0], rots)([a]).as_matrix()[0]
        return _matrix(R, (1 - a) * self.T[j - 1, :3, 3] + a * self.T[j, :3, 3])


def _trajectory(path: Path, stamps: list[int], poses: list[np.ndarray]) -> Trajectory:
    if not stamps:
        raise DatasetError(f"{path}: no poses")
    order = np.argsort(stamps, kind="stable")
    s = np.asarray(stamps, np.int64)[order]
    if (np.diff(s) <= 0).any():
        raise DatasetError(f"{path}: repeated timestamp {int(s[1:][np.diff(s) <= 0][0])}")
    return Trajectory(s, np.stack(poses)[order])


def read_tum_trajectory(path: str | Path) -> Trajectory:
    """A TUM trajectory file: ``timestamp tx ty tz qx qy qz qw`` per line (seconds, metres)."""
    path = Path(path)
    stamps, poses = [], []
    for n, toks in _data_lines(path):
        v = _floats(path, n, toks, 8)
        if abs(np.linalg.norm(v[4:8]) - 1.0) > 1e-2:
            raise DatasetError(f"{path}:{n}: quaternion norm {np.linalg.norm(v[4:8]):.4f} is not 1")
        stamps.append(seconds_to_ns(toks[0]))
        poses.append(_matrix(rotation_from_quaternion(v[4:8]), v[1:4]))
    return _trajectory(path, stamps, poses)


def _gray_to_rgb(img: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(np.repeat(img[:, :, None], 3, axis=2)) if img.ndim == 2 else img


def _read_image(path: Path) -> np.ndarray:
    """RGB uint8 of a colour or grey image file."""
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED | cv2.IMREAD_IGNORE_ORIENTATION)
    if img is None:
        raise DatasetError(f"{path}: cannot read image (missing or not an image)")
    if img.dtype != np.uint8:
        raise DatasetError(f"{path}: expected an 8-bit image, got {img.dtype}")
    if img.ndim == 2:
        return _gray_to_rgb(img)
    if img.shape[2] == 4:
        img = img[:, :, :3]
    return np.ascontiguousarray(img[:, :, ::-1])


def _read_depth(path: Path, scale: float) -> np.ndarray:
    try:
        return read_depth_png(path, scale)
    except (OSError, ValueError) as exc:  # the message names the file already
        raise DatasetError(str(exc)) from exc


def _check_size(path: Path, img: np.ndarray, k: Intrinsics, what: str = "intrinsics") -> None:
    if img.shape[:2] != (k.height, k.width):
        raise DatasetError(f"{path}: image is {img.shape[1]}x{img.shape[0]}, {what} say {k.width}x{k.height}")


def associate(a_ns: Sequence[int], b_ns: Sequence[int], max_dt_ns: int) -> list[tuple[int, int]]:
    """Index pairs (i, j) with |a_i - b_j| <= max_dt, closest first, each index used once (TUM ``associate.py``)."""
    b = np.asarray(b_ns, np.int64)
    order = np.argsort(b, kind="stable")
    bs = b[order]
    cands = []
    for i, t in enumerate(a_ns):
        lo, hi = np.searchsorted(bs, t - max_dt_ns, "left"), np.searchsorted(bs, t + max_dt_ns, "right")
        cands += [(abs(int(bs[k]) - t), i, int(order[k])) for k in range(lo, hi)]
    cands.sort()
    used_a, used_b, pairs = set(), set(), []
    for _, i, j in cands:
        if i not in used_a and j not in used_b:
            used_a.add(i)
            used_b.add(j)
            pairs.append((i, j))
    return sorted(pairs)


# -- TUM RGB-D -------------------------------------------------------------------------------------------


class TumCamera(enum.StrEnum):
    """Which Kinect recorded a TUM sequence (intrinsics differ); the folder name says it (``..._freiburg2_...``)."""

    FREIBURG1 = "freiburg1"
    FREIBURG2 = "freiburg2"
    FREIBURG3 = "freiburg3"
    ROS_DEFAULT = "ros-default"
    """Factory calibration the TUM page lists for unknown sequences."""


TUM_INTRINSICS: dict[TumCamera, tuple[Intrinsics, np.ndarray | None]] = {
    TumCamera.FREIBURG1: (
        Intrinsics(fx=517.3, fy=516.5, cx=318.6, cy=255.3, width=640, height=480),
        np.array([0.2624, -0.9531, -0.0054, 0.0026, 1.1633]),
    ),
    TumCamera.FREIBURG2: (
        Intrinsics(fx=520.9, fy=521.0, cx=325.1, cy=249.7, width=640, height=480),
        np.array([0.2312, -0.7849, -0.0033, -0.0001, 0.9172]),
    ),
    TumCamera.FREIBURG3: (Intrinsics(fx=535.4, fy=539.2, cx=320.1, cy=247.6, width=640, height=480), None),
    TumCamera.ROS_DEFAULT: (PRIMESENSE, None),
}
"""Calibrated colour intrinsics and distortion (k1 k2 p1 p2 k3) from the TUM RGB-D page; fr3 images are already
undistorted."""


def tum_camera_from_name(name: str) -> TumCamera:
    m = re.search(r"freiburg([123])", name)
    return TumCamera(f"freiburg{m.group(1)}") if m else TumCamera.ROS_DEFAULT


class TumRGBD(_FrameSequence):
    """A TUM RGB-D sequence folder: ``rgb.txt``, ``depth.txt`` (optional), ``groundtruth.txt`` (optional).

    Colour and depth pair like ``associate.py`` (closest first, within ``max_dt_s``); unpaired colour images are
    dropped when there is depth. Ground truth (100 Hz mocap) is interpolated at the colour time; frames outside it
    get ``T_world_cam=None``.
    """

    def __init__(
        self,
        root: str | Path,
        camera: TumCamera | None = None,
        intrinsics: Intrinsics | None = None,
        max_dt_s: float = TUM_MAX_DT_S,
        depth_scale: float = TUM_DEPTH_SCALE,
    ):
        self.root = Path(root)
        if not self.root.is_dir():
            raise DatasetError(f"{self.root}: not a directory")
        self.camera = TumCamera(camera) if camera else tum_camera_from_name(self.root.resolve().name)
        k, dist = TUM_INTRINSICS[self.camera]
        self.intrinsics = intrinsics or k
        self.distortion = None if intrinsics is not None else dist
        self.depth_scale = depth_scale
        rgb = self._list(self.root / "rgb.txt")
        depth_file = self.root / "depth.txt"
        depth = self._list(depth_file) if depth_file.exists() else None
        if depth is None:
            self.rgb, self.depth = rgb, None
        else:
            pairs = associate([t for t, _ in rgb], [t for t, _ in depth], round(max_dt_s * 1e9))
            if not pairs:
                raise DatasetError(f"{depth_file}: no depth image within {max_dt_s} s of any image in rgb.txt")
            self.rgb = [rgb[i] for i, _ in pairs]
            self.depth = [depth[j] for _, j in pairs]
        gt = self.root / "groundtruth.txt"
        self.ground_truth = read_tum_trajectory(gt) if gt.exists() else None

    def _list(self, path: Path) -> list[tuple[int, Path]]:
        out = []
        for n, toks in _data_lines(path):
            if len(toks) < 2:
                raise DatasetError(f"{path}:{n}: expected 'timestamp filename', got {' '.join(toks)!r}")
            try:
                stamp = seconds_to_ns(toks[0])
            except ValueError:
                raise DatasetError(f"{path}:{n}: bad timestamp {toks[0]!r}") from None
            file = self.root / toks[1]
            if not file.is_file():
                raise DatasetError(f"{path}:{n}: {file} does not exist")
            out.append((stamp, file))
        if not out:
            raise DatasetError(f"{path}: lists no images")
        return sorted(out)

    def __len__(self) -> int:
        return len(self.rgb)

    def _load(self, i: int) -> Frame:
        stamp, path = self.rgb[i]
        rgb = _read_image(path)
        _check_size(path, rgb, self.intrinsics)
        depth = None
        if self.depth is not None:
            dpath = self.depth[i][1]
            depth = _read_depth(dpath, self.depth_scale)
            _check_size(dpath, depth, self.intrinsics)
        T = None if self.ground_truth is None else self.ground_truth.at(stamp)
        return Frame(i, rgb, depth, T, self.intrinsics, stamp, path, distortion=self.distortion)

    def reference(self, i: int) -> tuple[int, np.ndarray | None]:
        stamp = self.rgb[i][0]
        return stamp, None if self.ground_truth is None else self.ground_truth.at(stamp)


# -- EuRoC -----------------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class EurocCamera:
    """One camera of a EuRoC ``mav0`` folder: calibration from ``sensor.yaml`` and its image list."""

    intrinsics: Intrinsics
    distortion: np.ndarray
    """Radial-tangential (k1 k2 p1 p2), as OpenCV takes it."""
    T_body_cam: np.ndarray
    """``T_BS`` of sensor.yaml: maps camera points into the body (IMU) frame."""
    stamps_ns: np.ndarray
    paths: list[Path]


def _read_yaml(path: Path) -> dict[str, Any]:
    if not path.is_file():
        raise DatasetError(f"{path}: missing")
    text = "\n".join(line for line in path.read_text().splitlines() if not line.startswith("%YAML"))
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise DatasetError(f"{path}: not valid YAML ({exc})") from None
    if not isinstance(data, dict):
        raise DatasetError(f"{path}: expected a mapping")
    return data


def read_euroc_camera(folder: str | Path) -> EurocCamera:
    folder = Path(folder)
    yml = folder / "sensor.yaml"
    cfg = _read_yaml(yml)
    try:
        fu, fv, cu, cv = (float(v) for v in cfg["intrinsics"])
        w, h = (int(v) for v in cfg["resolution"])
        T = np.asarray(cfg["T_BS"]["data"], float).reshape(4, 4)
    except (KeyError, TypeError, ValueError) as exc:
        raise DatasetError(
            f"{yml}: needs intrinsics [fu, fv, cu, cv], resolution [w, h], T_BS.data (16): {exc}"
        ) from None
    model = cfg.get("distortion_model", "radial-tangential")
    if model not in ("radial-tangential", "radtan", "plumb_bob"):
        raise DatasetError(f"{yml}: distortion_model {model!r} is not supported (only radial-tangential)")
    if np.abs(T[:3, :3].T @ T[:3, :3] - np.eye(3)).max() > 1e-4 or np.abs(T[3] - [0, 0, 0, 1]).max() > 1e-9:
        raise DatasetError(f"{yml}: T_BS is not a rigid transform")
    csv = folder / "data.csv"
    stamps, paths = [], []
    for n, toks in _data_lines(csv, sep=","):
        if len(toks) < 2:
            raise DatasetError(f"{csv}:{n}: expected 'timestamp [ns],filename'")
        file = folder / "data" / toks[1]
        if not file.is_file():
            raise DatasetError(f"{csv}:{n}: {file} does not exist")
        try:
            stamps.append(int(toks[0]))
        except ValueError:
            raise DatasetError(f"{csv}:{n}: bad timestamp {toks[0]!r}") from None
        paths.append(file)
    if not stamps:
        raise DatasetError(f"{csv}: lists no images")
    return EurocCamera(
        Intrinsics(fx=fu, fy=fv, cx=cu, cy=cv, width=w, height=h),
        np.asarray(cfg.get("distortion_coefficients", [0, 0, 0, 0]), float),
        T,
        np.asarray(stamps, np.int64),
        paths,
    )


def read_euroc_ground_truth(path: str | Path) -> Trajectory:
    """``state_groundtruth_estimate0/data.csv``: ns, p_RS_R xyz, q_RS wxyz, ... -> ``T_world_body``."""
    path = Path(path)
    stamps, poses = [], []
    for n, toks in _data_lines(path, sep=","):
        v = _floats(path, n, toks, 8)
        try:
            stamps.append(int(toks[0]))
        except ValueError:
            raise DatasetError(f"{path}:{n}: bad timestamp {toks[0]!r}") from None
        qw, qx, qy, qz = v[4:8]
        poses.append(_matrix(rotation_from_quaternion([qx, qy, qz, qw]), v[1:4]))
    return _trajectory(path, stamps, poses)


class EuRoC(_FrameSequence):
    """A EuRoC MAV sequence (``mav0/`` or its parent): left camera ``cam0``, right ``cam1`` as :class:`StereoView`.

    Images are the raw, distorted grey frames (``Frame.distortion`` set); the pair is not rectified. ``T_world_cam``
    is ``T_world_body(t) @ T_BS`` from the ground truth interpolated at the image time, None outside it.
    """

    def __init__(self, root: str | Path, stereo: bool = True):
        root = Path(root)
        self.mav0 = root / "mav0" if (root / "mav0").is_dir() else root
        if not (self.mav0 / "cam0").is_dir():
            raise DatasetError(f"{root}: no mav0/cam0 folder (not a EuRoC sequence)")
        self.cam0 = read_euroc_camera(self.mav0 / "cam0")
        self.cam1 = read_euroc_camera(self.mav0 / "cam1") if stereo and (self.mav0 / "cam1").is_dir() else None
        self.right_index: list[int | None] = [None] * len(self.cam0.paths)
        if self.cam1 is not None:
            T_left_right = _inv(self.cam0.T_body_cam) @ self.cam1.T_body_cam
            self.T_left_right = T_left_right
            for i, j in associate(list(self.cam0.stamps_ns), list(self.cam1.stamps_ns), STEREO_MAX_DT_NS):
                self.right_index[i] = j
        gt = self.mav0 / "state_groundtruth_estimate0" / "data.csv"
        self.ground_truth = read_euroc_ground_truth(gt) if gt.exists() else None

    def __len__(self) -> int:
        return len(self.cam0.paths)

    def _load(self, i: int) -> Frame:
        c = self.cam0
        rgb = _read_image(c.paths[i])
        _check_size(c.paths[i], rgb, c.intrinsics, "cam0/sensor.yaml resolution")
        stamp = int(c.stamps_ns[i])
        T = None
        if self.ground_truth is not None:
            T_world_body = self.ground_truth.at(stamp)
            T = None if T_world_body is None else T_world_body @ c.T_body_cam
        right = None
        j = self.right_index[i]
        if self.cam1 is not None and j is not None:
            img = _read_image(self.cam1.paths[j])
            _check_size(self.cam1.paths[j], img, self.cam1.intrinsics, "cam1/sensor.yaml resolution")
            right = StereoView(img, self.cam1.intrinsics, self.T_left_right.copy(), False, self.cam1.distortion)
        return Frame(i, rgb, None, T, c.intrinsics, stamp, c.paths[i], distortion=c.distortion, right=right)

    def reference(self, i: int) -> tuple[int, np.ndarray | None]:
        stamp = int(self.cam0.stamps_ns[i])
        T_world_body = None if self.ground_truth is None else self.ground_truth.at(stamp)
        return stamp, None if T_world_body is None else T_world_body @ self.cam0.T_body_cam


# -- KITTI odometry --------------------------------------------------------------------------------------


class KittiCamera(enum.StrEnum):
    GRAY = "gray"
    """``image_0`` (left) / ``image_1`` (right): the cameras the poses refer to."""
    COLOR = "color"
    """``image_2`` / ``image_3``."""


def read_kitti_calib(path: str | Path) -> dict[str, np.ndarray]:
    """``calib.txt``: ``P0: 12 numbers`` ... -> name -> (3, 4) projection (rectified) or ``Tr`` (velodyne)."""
    path = Path(path)
    out = {}
    for n, toks in _data_lines(path):
        name = toks[0].rstrip(":")
        out[name] = np.asarray(_floats(path, n, toks[1:], 12)).reshape(3, 4)
    for need in ("P0", "P1", "P2", "P3"):
        if need not in out:
            raise DatasetError(f"{path}: no {need} line")
    return out


def read_kitti_poses(path: str | Path) -> np.ndarray:
    """(N, 4, 4) ``T_world_cam0`` of a KITTI pose file (12 numbers per line, 3x4 row-major)."""
    path = Path(path)
    rows = [_floats(path, n, toks, 12) for n, toks in _data_lines(path)]
    if not rows:
        raise DatasetError(f"{path}: no poses")
    T = np.tile(np.eye(4), (len(rows), 1, 1))
    T[:, :3, :] = np.asarray(rows).reshape(-1, 3, 4)
    return T


class KittiOdometry(_FrameSequence):
    """A KITTI odometry sequence ``sequences/NN`` (``image_0..3``, ``calib.txt``, ``times.txt``).

    Poses come from ``poses/NN.txt`` next to ``sequences/`` (or ``poses`` argument) when it exists. Images are
    rectified; the right camera is a rectified :class:`StereoView` (baseline ~0.54 m), so StereoSGBM applies as is.
    Rectified camera ``i`` sees a cam0 point ``X_0`` at ``X_i = X_0 + t_i`` with ``t_i = K^-1 P_i[:, 3]``.
    """

    def __init__(
        self,
        root: str | Path,
        camera: KittiCamera = KittiCamera.GRAY,
        poses: str | Path | None = None,
        stereo: bool = True,
    ):
        self.root = Path(root)
        if not self.root.is_dir():
            raise DatasetError(f"{self.root}: not a directory")
        self.camera = camera = KittiCamera(camera)
        left, right = ("image_0", "image_1") if camera is KittiCamera.GRAY else ("image_2", "image_3")
        calib = read_kitti_calib(self.root / "calib.txt")
        pl, pr = (
            calib["P0" if camera is KittiCamera.GRAY else "P2"],
            calib["P1" if camera is KittiCamera.GRAY else "P3"],
        )
        K = pl[:, :3]
        self._K = K
        t_left = np.linalg.solve(K, pl[:, 3])
        t_right = np.linalg.solve(pr[:, :3], pr[:, 3])
        self.T_cam0_cam = _matrix(np.eye(3), -t_left)
        self.T_left_right = _matrix(np.eye(3), t_left - t_right)
        left_dir = self.root / left
        if not left_dir.is_dir():
            raise DatasetError(f"{left_dir}: missing")
        self.paths = sorted(p for p in left_dir.iterdir() if p.suffix.lower() == ".png")
        if not self.paths:
            raise DatasetError(f"{left_dir}: no PNG images")
        self.right_paths: list[Path] | None = None
        if stereo and (self.root / right).is_dir():
            self.right_paths = [self.root / right / p.name for p in self.paths]
            if missing := [p for p in self.right_paths if not p.is_file()]:
                raise DatasetError(f"{missing[0]}: missing ({len(missing)} right images missing in all)")
        times = self.root / "times.txt"
        self.stamps_ns = [seconds_to_ns(toks[0]) for _, toks in _data_lines(times)]
        if len(self.stamps_ns) != len(self.paths):
            raise DatasetError(f"{times}: {len(self.stamps_ns)} times for {len(self.paths)} images in {left_dir}")
        pose_file = Path(poses) if poses is not None else self.root.parent.parent / "poses" / f"{self.root.name}.txt"
        self.T_world_cam: np.ndarray | None = None
        if poses is not None or pose_file.is_file():
            T0 = read_kitti_poses(pose_file)
            if len(T0) != len(self.paths):
                raise DatasetError(f"{pose_file}: {len(T0)} poses for {len(self.paths)} images in {left_dir}")
            self.T_world_cam = T0 @ self.T_cam0_cam

    def _intrinsics(self, img: np.ndarray, P: np.ndarray) -> Intrinsics:
        return Intrinsics(
            fx=float(P[0, 0]),
            fy=float(P[1, 1]),
            cx=float(P[0, 2]),
            cy=float(P[1, 2]),
            width=img.shape[1],
            height=img.shape[0],
        )

    def __len__(self) -> int:
        return len(self.paths)

    def _load(self, i: int) -> Frame:
        rgb = _read_image(self.paths[i])
        k = self._intrinsics(rgb, self._K)
        right = None
        if self.right_paths is not None:
            img = _read_image(self.right_paths[i])
            if img.shape != rgb.shape:
                raise DatasetError(
                    f"{self.right_paths[i]}: {img.shape[1]}x{img.shape[0]}, left is {k.width}x{k.height}"
                )
            right = StereoView(img, k, self.T_left_right.copy(), True)
        T = None if self.T_world_cam is None else self.T_world_cam[i].copy()
        return Frame(i, rgb, None, T, k, self.stamps_ns[i], self.paths[i], right=right)

    def reference(self, i: int) -> tuple[int, np.ndarray | None]:
        return int(self.stamps_ns[i]), None if self.T_world_cam is None else self.T_world_cam[i].copy()


# -- ROS bags --------------------------------------------------------------------------------------------

IMAGE_TYPES = ("sensor_msgs/msg/Image", "sensor_msgs/msg/CompressedImage")
CAMERA_INFO_TYPE = "sensor_msgs/msg/CameraInfo"
_DEPTH_ENCODINGS = ("16UC1", "mono16", "32FC1")
_ROS_DEPTH_SCALE = {"16UC1": 1000.0, "mono16": 1000.0}
"""Integer depth images on ROS are millimetres (REP 118); 32FC1 is metres."""


def _header_stamp_ns(raw: bytes, ros2: bool) -> int:
    """``header.stamp`` read from the raw message without decoding the image (Image/CompressedImage start with it)."""
    if ros2:  # CDR: 4-byte encapsulation (byte 1: 0 big, 1 little endian), then int32 sec, uint32 nanosec
        end = "<" if raw[1] & 1 else ">"
        sec, nsec = struct.unpack_from(end + "iI", raw, 4)
    else:  # ROS1: uint32 seq, uint32 secs, uint32 nsecs
        sec, nsec = struct.unpack_from("<II", raw, 4)
    return sec * 1_000_000_000 + nsec


def _decode_image(msg: Any, msgtype: str, where: str) -> np.ndarray:
    """RGB uint8 (H, W, 3), or depth: uint16 / float32 (H, W)."""
    if msgtype.endswith("CompressedImage"):
        data = np.frombuffer(bytes(msg.data), np.uint8)
        if "compressedDepth" in msg.format:
            data = data[12:]  # compressed_depth_image_transport prefixes a 12-byte config header
        img = cv2.imdecode(data, cv2.IMREAD_UNCHANGED)
        if img is None:
            raise DatasetError(f"{where}: cannot decode the {msg.format!r} image")
        if img.ndim == 3:
            return np.ascontiguousarray(img[:, :, 2::-1])
        return img if img.dtype != np.uint8 else _gray_to_rgb(img)
    enc, h, w, step = msg.encoding, int(msg.height), int(msg.width), int(msg.step)
    channels = {"rgb8": 3, "bgr8": 3, "rgba8": 4, "bgra8": 4, "mono8": 1, "8UC1": 1, "8UC3": 3}
    buf = np.frombuffer(bytes(msg.data), np.uint8)
    if enc in channels:
        c = channels[enc]
        img = buf.reshape(h, step)[:, : w * c].reshape(h, w, c)
        if c == 1:
            return _gray_to_rgb(np.ascontiguousarray(img[:, :, 0]))
        order = slice(None, 3) if enc.startswith("rgb") else slice(2, None, -1)  # 8UC3 is OpenCV's BGR
        return np.ascontiguousarray(img[:, :, order])
    if enc in _DEPTH_ENCODINGS:
        dt = np.dtype(np.float32 if enc == "32FC1" else np.uint16).newbyteorder(">" if msg.is_bigendian else "<")
        rows = buf.reshape(h, step)[:, : w * dt.itemsize]
        return np.ascontiguousarray(rows).view(dt).reshape(h, w).astype(dt.newbyteorder("="))
    raise DatasetError(f"{where}: image encoding {enc!r} is not supported")


def depth_metres(raw: np.ndarray, where: str) -> np.ndarray:
    """A decoded ROS depth image (16UC1 millimetres or 32FC1 metres, REP 118) as float32 metres, 0 where invalid."""
    if raw.ndim != 2 or raw.dtype not in (np.uint16, np.float32):
        raise DatasetError(f"{where}: depth must be 16UC1 (mm) or 32FC1 (m), got {raw.dtype} {raw.shape}")
    depth = raw.astype(np.float32) / np.float32(_ROS_DEPTH_SCALE["16UC1"]) if raw.dtype == np.uint16 else raw
    return np.where(np.isfinite(depth) & (depth > 0), depth, np.float32(0.0)).astype(np.float32)


def _intrinsics_from_info(msg: Any) -> tuple[Intrinsics, np.ndarray | None]:
    K = np.asarray(getattr(msg, "k", None) if hasattr(msg, "k") else msg.K, float)
    D = np.asarray(getattr(msg, "d", None) if hasattr(msg, "d") else msg.D, float)
    k = Intrinsics(
        fx=float(K[0]), fy=float(K[4]), cx=float(K[2]), cy=float(K[5]), width=int(msg.width), height=int(msg.height)
    )
    return k, (D if D.size and np.any(D != 0) else None)


@dataclass(frozen=True)
class _BagEntry:
    bag_ns: int
    stamp_ns: int


class RosBag(_FrameSequence):
    """Colour (and depth) images of a rosbag1 / rosbag2 (sqlite3, MCAP) recording, via ``rosbags``.

    Topics default to the first colour image topic (by name; ``Image`` or ``CompressedImage`` whose encoding is not
    a depth one and whose name has no ``depth``), its ``camera_info`` (sibling topic, else the only CameraInfo
    topic), and a depth topic (name with ``depth``) paired by header stamp within ``max_dt_s``. The bag is scanned
    once for stamps; each frame is read back by its bag time. Bags carry no reference pose here:
    ``T_world_cam`` is None.
    """

    def __init__(
        self,
        path: str | Path,
        image_topic: str | None = None,
        camera_info_topic: str | None = None,
        depth_topic: str | None = None,
        intrinsics: Intrinsics | None = None,
        max_dt_s: float = TUM_MAX_DT_S,
    ):
        from rosbags.highlevel import AnyReader, AnyReaderError

        self.path = Path(path)
        if not self.path.exists():
            raise DatasetError(f"{self.path}: missing")
        try:
            self._reader = AnyReader([self.path])
            self._reader.open()
        except (AnyReaderError, Exception) as exc:  # noqa: B014 - rosbags raises several types for broken bags
            raise DatasetError(f"{self.path}: cannot open as a ROS bag ({exc})") from None
        r = self._reader
        self._ros2 = r.is2
        topics = {c.topic: c.msgtype for c in r.connections}
        images = sorted(t for t, m in topics.items() if m in IMAGE_TYPES)
        if not images:
            raise DatasetError(f"{self.path}: no sensor_msgs/Image or CompressedImage topic (has {sorted(topics)})")
        for name, topic in (("image", image_topic), ("camera_info", camera_info_topic), ("depth", depth_topic)):
            if topic is not None and topic not in topics:
                raise DatasetError(f"{self.path}: no {name} topic {topic!r} (has {sorted(topics)})")
        self.image_topic = image_topic or next((t for t in images if "depth" not in t.lower()), None)
        if self.image_topic is None:
            raise DatasetError(f"{self.path}: only depth image topics ({images}); pass image_topic")
        if depth_topic is None:
            depth_topic = next((t for t in images if "depth" in t.lower() and t != self.image_topic), None)
        self.depth_topic = depth_topic
        infos = sorted(t for t, m in topics.items() if m == CAMERA_INFO_TYPE)
        if camera_info_topic is None:
            sibling = self.image_topic.rsplit("/", 1)[0] + "/camera_info"
            camera_info_topic = sibling if sibling in infos else (infos[0] if len(infos) == 1 else None)
        self.camera_info_topic = camera_info_topic

        self._conn = {c.topic: c for c in r.connections}
        self._entries: dict[str, list[_BagEntry]] = {self.image_topic: []}
        if self.depth_topic:
            self._entries[self.depth_topic] = []
        self.distortion: np.ndarray | None = None
        self.intrinsics = intrinsics
        wanted = [self._conn[t] for t in (*self._entries, self.camera_info_topic) if t]
        info_k = None
        for conn, bag_ns, raw in r.messages(connections=wanted):
            if conn.topic == self.camera_info_topic:
                if info_k is None:
                    info_k, self.distortion = _intrinsics_from_info(r.deserialize(raw, conn.msgtype))
                continue
            stamp = _header_stamp_ns(raw, self._ros2) or bag_ns
            self._entries[conn.topic].append(_BagEntry(bag_ns, stamp))
        if self.intrinsics is None:
            if info_k is None:
                raise DatasetError(
                    f"{self.path}: no CameraInfo for {self.image_topic} (topics {infos}); pass camera_info_topic "
                    "or intrinsics"
                )
            self.intrinsics = info_k
        else:
            self.distortion = None
        self._images = self._entries[self.image_topic]
        if not self._images:
            raise DatasetError(f"{self.path}: topic {self.image_topic} has no messages")
        self.depth_index: list[int | None] = [None] * len(self._images)
        if self.depth_topic:
            dep = self._entries[self.depth_topic]
            pairs = associate([e.stamp_ns for e in self._images], [e.stamp_ns for e in dep], round(max_dt_s * 1e9))
            for i, j in pairs:
                self.depth_index[i] = j

    def close(self) -> None:
        self._reader.close()

    def __enter__(self) -> RosBag:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __len__(self) -> int:
        return len(self._images)

    def reference(self, i: int) -> tuple[int, np.ndarray | None]:
        return self._images[i].stamp_ns, None  # bags carry no reference pose here

    def _message(self, topic: str, entries: list[_BagEntry], i: int) -> tuple[Any, str]:
        e, conn = entries[i], self._conn[topic]
        for _, _, raw in self._reader.messages(connections=[conn], start=e.bag_ns, stop=e.bag_ns + 1):
            if (_header_stamp_ns(raw, self._ros2) or e.bag_ns) == e.stamp_ns:
                return self._reader.deserialize(raw, conn.msgtype), conn.msgtype
        raise DatasetError(f"{self.path}: message {i} of {topic} at {e.bag_ns} ns not found on re-read")

    def _load(self, i: int) -> Frame:
        k = self.intrinsics
        assert k is not None
        where = f"{self.path}: {self.image_topic}[{i}]"
        msg, msgtype = self._message(self.image_topic, self._images, i)
        rgb = _decode_image(msg, msgtype, where)
        if rgb.dtype != np.uint8 or rgb.ndim != 3:
            raise DatasetError(f"{where}: a depth image ({rgb.dtype}) on the colour topic; pass image_topic")
        if rgb.shape[:2] != (k.height, k.width):
            raise DatasetError(
                f"{where}: image is {rgb.shape[1]}x{rgb.shape[0]}, camera_info says {k.width}x{k.height}"
            )
        depth = None
        j = self.depth_index[i]
        if j is not None and self.depth_topic:
            dwhere = f"{self.path}: {self.depth_topic}[{j}]"
            dmsg, dtype_ = self._message(self.depth_topic, self._entries[self.depth_topic], j)
            depth = depth_metres(_decode_image(dmsg, dtype_, dwhere), dwhere)
            if depth.shape != rgb.shape[:2]:
                raise DatasetError(f"{dwhere}: depth is {depth.shape[1]}x{depth.shape[0]}, colour {k.width}x{k.height}")
        return Frame(i, rgb, depth, None, k, self._images[i].stamp_ns, None, distortion=self.distortion)


# -- detection and opening -------------------------------------------------------------------------------

_BAG_SUFFIXES = (".bag", ".mcap", ".db3")


def detect_format(path: str | Path) -> DatasetFormat:
    """Guess the layout from the files present; DatasetError lists what was looked for when nothing fits."""
    p = Path(path)
    if not p.exists():
        raise DatasetError(f"{p}: does not exist")
    if p.is_file():
        if p.suffix in _BAG_SUFFIXES:
            return DatasetFormat.ROSBAG
        if p.suffix == ".json":
            return DatasetFormat.NERF
        raise DatasetError(f"{p}: a file that is neither a ROS bag (.bag, .mcap, .db3) nor a transforms .json")
    if (p / "metadata.yaml").is_file():
        return DatasetFormat.ROSBAG
    if (p / "transforms.json").is_file():
        return DatasetFormat.NERF
    if (p / "rgb.txt").is_file():
        return DatasetFormat.TUM
    if (p / "mav0" / "cam0").is_dir() or (p / "cam0" / "sensor.yaml").is_file():
        return DatasetFormat.EUROC
    if (p / "calib.txt").is_file() and ((p / "image_0").is_dir() or (p / "image_2").is_dir()):
        return DatasetFormat.KITTI
    if any((p / d).is_dir() for d in ("image", "color", "rgb")) and _log_file(p) is not None:
        return DatasetFormat.RGBD_FOLDER
    raise DatasetError(
        f"{p}: unknown layout (looked for metadata.yaml or .bag/.mcap, transforms.json, rgb.txt (TUM), mav0/cam0 "
        "(EuRoC), calib.txt + image_0 (KITTI), image|color|rgb + a .log trajectory (Open3D))"
    )


def _log_file(root: Path) -> Path | None:
    default = root / "test_scene" / "trajectory.log"
    if default.is_file():
        return default
    logs = sorted(root.glob("*.log"))
    named = [q for q in logs if q.name == "trajectory.log"]
    return (named or logs or [None])[0]


def open_dataset(
    path: str | Path,
    format: DatasetFormat = DatasetFormat.AUTO,  # noqa: A002 - the name users type
    stride: int = 1,
    start: int = 0,
    end: int | None = None,
    **options: Any,
) -> FrameSequence:
    """The frames ``start:end:stride`` of a recording; ``options`` go to the reader (e.g. ``camera=``, topics).

    Every failure to read the layout is a :class:`DatasetError` naming the file.
    """
    path = Path(path)
    fmt = detect_format(path) if format is DatasetFormat.AUTO else DatasetFormat(format)
    try:
        if fmt is DatasetFormat.RGBD_FOLDER:
            log = options.pop("trajectory", None) or _log_file(path)
            if log is None:
                raise DatasetError(f"{path}: no .log trajectory (test_scene/trajectory.log or *.log)")
            reader: FrameSequence = RGBDFolder(path, trajectory=Path(log).relative_to(path), **options)
        elif fmt is DatasetFormat.NERF:
            reader = NerfTransforms(path, **options)
        elif fmt is DatasetFormat.TUM:
            reader = TumRGBD(path, **options)
        elif fmt is DatasetFormat.EUROC:
            reader = EuRoC(path, **options)
        elif fmt is DatasetFormat.KITTI:
            reader = KittiOdometry(path, **options)
        elif fmt is DatasetFormat.ROSBAG:
            reader = RosBag(path, **options)
        else:
            raise DatasetError(f"{path}: format {fmt} is not readable")
    except DatasetError:
        raise
    except (OSError, ValueError) as exc:  # the Open3D / NeRF readers name the file already
        raise DatasetError(str(exc)) from exc
    if stride == 1 and start == 0 and end is None:
        return reader
    return Selection(reader, stride, start, end)


def reference_tum(seq: FrameSequence) -> tuple[str, int]:
    """The reference poses of ``seq`` as TUM lines (``stamp tx ty tz qx qy qz qw``, seconds) and how many frames
    had none; the stamps are the frames' own, so a keyframe estimate associates with them by stamp."""
    from msn_backend.geometry import quaternion_from_rotation

    lines, missing = [], 0
    for i in range(len(seq)):
        stamp, T = seq.reference(i)
        if T is None:
            missing += 1
            continue
        q = quaternion_from_rotation(T[:3, :3])
        sec = f"{stamp // 1_000_000_000}.{stamp % 1_000_000_000:09d}"
        lines.append(sec + " " + " ".join(f"{v:.9f}" for v in (*T[:3, 3], *q)) + "\n")
    return "".join(lines), missing


__all__ = [
    "DatasetError",
    "DatasetFormat",
    "EuRoC",
    "EurocCamera",
    "FrameSequence",
    "KittiCamera",
    "KittiOdometry",
    "RosBag",
    "Selection",
    "TumCamera",
    "TumRGBD",
    "Trajectory",
    "associate",
    "detect_format",
    "image_files",
    "load_rgb",
    "open_dataset",
    "read_euroc_camera",
    "read_euroc_ground_truth",
    "read_kitti_calib",
    "read_kitti_poses",
    "read_tum_trajectory",
    "reference_tum",
    "seconds_to_ns",
]


def image_files(paths: Sequence[str | Path], stride: int = 1) -> list[Path]:
    """Image files named by ``paths``: files as given, folders expanded to their sorted images (every ``stride``)."""
    if stride < 1:
        raise DatasetError(f"stride must be >= 1, got {stride}")
    out: list[Path] = []
    for p in map(Path, paths):
        if p.is_dir():
            out += sorted(q for q in p.iterdir() if q.suffix.lower() in (".png", ".jpg", ".jpeg"))[::stride]
        elif p.is_file():
            out.append(p)
        else:
            raise DatasetError(f"{p}: no such image or folder")
    if not out:
        raise DatasetError(f"no images in {', '.join(map(str, paths))}")
    return out


def load_rgb(path: str | Path) -> np.ndarray:
    """(H, W, 3) uint8 RGB of any 8-bit image file (grey replicated)."""
    return _read_image(Path(path))
