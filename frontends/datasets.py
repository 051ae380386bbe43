"""Dataset readers for neural mapping: Open3D/Redwood RGB-D folders and NeRF ``transforms.json`` scenes.

Every reader yields :class:`Frame`s in one convention, so downstream code never has to know where the data came from:

- ``rgb`` is (H, W, 3) uint8 in RGB order (OpenCV reads BGR; we swap once, here).
- ``depth_m`` is (H, W) float32 metres with 0 where invalid, or None for RGB-only data.
- ``T_world_cam`` (4x4 float64) maps camera-frame points into the world; the camera is OpenCV (x right, y down,
  z forward).
- ``intrinsics`` use the OpenCV pixel convention: the centre of pixel (u, v) is at coordinate (u, v), so the image
  centre of a W-wide image is (W - 1) / 2. COLMAP / instant-ngp / nerfstudio put it at (u + 0.5, v + 0.5); the NeRF
  reader converts (see :class:`PixelConvention`).
- ``stamp_ns`` is synthetic (``index / fps``): neither format stores capture times.

TUM RGB-D, EuRoC, KITTI and ROS bags (real capture times, stereo, distortion) are in ``frontends.readers``,
whose ``open_dataset`` also opens the two formats here.

Images are read lazily, one frame per ``__getitem__``, so a reader over thousands of frames costs only its index.
EXIF orientation is ignored: intrinsics and poses refer to the pixels as stored, as COLMAP sees them.
"""

from __future__ import annotations

import dataclasses
import enum
import json
import math
import re
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from msn_backend.geometry import pose_from_matrix
from msn_backend.imaging import (
    JPEG_QUALITY,
    encode_depth_png,
    encode_rgb_jpeg,
    scale_intrinsics,
)
from msn_backend.schema import Intrinsics, Keyframe

PRIMESENSE = Intrinsics(fx=525.0, fy=525.0, cx=319.5, cy=239.5, width=640, height=480)
"""PrimeSense/Kinect v1 default intrinsics, used by Redwood, ICL-NUIM and Open3D's sample data."""

GL_FROM_CV = np.diag([1.0, -1.0, -1.0, 1.0])
"""Flips y and z: ``T_world_cam = T_world_gl @ GL_FROM_CV`` turns an OpenGL/NeRF camera (x right, y up, z backward)
into an OpenCV one. It is its own inverse."""

RIGID_TOL = 1e-4
"""Max |R^T R - I| entry for a pose file; files print 6-8 decimals, so honest rotations stay well below this."""

_IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".PNG", ".JPG", ".JPEG")
_RGB_DIRS = ("image", "color", "rgb")
_DEPTH_DIRS = ("depth",)


class PixelConvention(enum.Enum):
    """Where a dataset puts the centre of pixel (0, 0); principal points differ by half a pixel between the two."""

    OPENCV = "opencv"
    """Centre of pixel u at coordinate u (OpenCV, Open3D, ROS camera_info)."""
    CORNER = "corner"
    """Centre of pixel u at u + 0.5, the image corner at 0 (COLMAP, instant-ngp, nerfstudio)."""


class MissingImage(enum.Enum):
    """What :class:`NerfTransforms` does with a frame whose image file is absent."""

    RAISE = "raise"
    SKIP = "skip"
    """Drop it (listed in ``NerfTransforms.missing``); indices then count only the frames that exist."""


@dataclass(frozen=True, eq=False)
class StereoView:
    """The right camera of a stereo pair at the same instant, so a tracker can compute depth (StereoSGBM).

    ``rectified`` says whether the pair is already row-aligned (KITTI); otherwise (EuRoC) rectify first with
    both cameras' intrinsics and distortion and ``T_left_right``.
    """

    rgb: np.ndarray
    """(H, W, 3) uint8, RGB order (grey cameras replicated to three channels)."""
    intrinsics: Intrinsics
    T_left_right: np.ndarray
    """(4, 4) float64: maps right-camera points into the left (the frame's) camera."""
    rectified: bool
    distortion: np.ndarray | None = None
    """OpenCV coefficients (k1, k2, p1, p2[, k3]) of the right camera; None when the image is undistorted."""

    @property
    def baseline_m(self) -> float:
        return float(np.linalg.norm(self.T_left_right[:3, 3]))


@dataclass(frozen=True, eq=False)
class Frame:
    """One image with what is known about it; ``eq=False`` because array fields have no single truth value."""

    index: int
    """Index in the full recording (kept by stride/start selections, so files and poses stay traceable)."""
    rgb: np.ndarray
    """(H, W, 3) uint8, RGB order."""
    depth_m: np.ndarray | None
    """(H, W) float32 metres, 0 where invalid; None for RGB-only data."""
    T_world_cam: np.ndarray | None
    """(4, 4) float64, OpenCV camera; the dataset's reference pose, None where the dataset has none for it."""
    intrinsics: Intrinsics
    stamp_ns: int
    rgb_path: Path | None = None
    """Where the colour image came from, for messages; None for derived frames."""
    distortion: np.ndarray | None = None
    """OpenCV distortion coefficients (k1, k2, p1, p2[, k3]) of the raw image; None when undistorted."""
    right: StereoView | None = None
    """The second camera of a stereo rig, None for monocular / RGB-D data."""

    def __post_init__(self) -> None:
        h, w = self.intrinsics.height, self.intrinsics.width
        if self.rgb.dtype != np.uint8 or self.rgb.shape != (h, w, 3):
            raise ValueError(
                f"frame {self.index}: rgb must be ({h}, {w}, 3) uint8, got {self.rgb.shape} {self.rgb.dtype}"
            )
        if self.depth_m is not None and (self.depth_m.dtype != np.float32 or self.depth_m.shape != (h, w)):
            raise ValueError(
                f"frame {self.index}: depth_m must be ({h}, {w}) float32, got {self.depth_m.shape} {self.depth_m.dtype}"
            )
        if self.T_world_cam is not None and self.T_world_cam.shape != (4, 4):
            raise ValueError(f"frame {self.index}: T_world_cam must be 4x4, got {self.T_world_cam.shape}")


# -- geometry helpers ------------------------------------------------------------------------------------


def _rigid_error(R: np.ndarray) -> float:
    return float(np.abs(R.T @ R - np.eye(3)).max())


def _check_rigid(T: np.ndarray, where: str, tol: float) -> None:
    if not np.isfinite(T).all():
        raise ValueError(f"{where}: matrix holds NaN or Inf")
    if np.abs(T[3] - [0.0, 0.0, 0.0, 1.0]).max() > tol:
        raise ValueError(f"{where}: last row must be [0 0 0 1], got {T[3].tolist()}")
    err = _rigid_error(T[:3, :3])
    if err > tol:
        raise ValueError(f"{where}: rotation is not orthonormal (max |R^T R - I| = {err:.3g} > {tol:g})")
    if np.linalg.det(T[:3, :3]) < 0:
        raise ValueError(f"{where}: rotation is a reflection (det < 0)")


def backproject(intrinsics: Intrinsics, uv: np.ndarray, depth_m: np.ndarray) -> np.ndarray:
    """(N, 3) camera-frame points of pixels ``uv`` (N, 2; OpenCV pixel convention) at camera-z depths (N,)."""
    uv = np.asarray(uv, dtype=float)
    z = np.asarray(depth_m, dtype=float)
    x = (uv[:, 0] - intrinsics.cx) / intrinsics.fx * z
    y = (uv[:, 1] - intrinsics.cy) / intrinsics.fy * z
    return np.stack([x, y, z], axis=1)


def downscaled(frame: Frame, width: int, height: int) -> Frame:
    """The frame resampled to ``width`` x ``height``: area-averaged colour, nearest depth, scaled intrinsics.

    Depth uses nearest (centre-aligned ``INTER_NEAREST_EXACT``) so edges never get invented depths between
    foreground and background. For even factors no source pixel sits on the new centre, so each depth is off by
    half a source pixel (0.5 / fx * z: under 1 cm at 10 m for the PrimeSense camera).
    """
    if width <= 0 or height <= 0:
        raise ValueError(f"target size must be positive, got {width}x{height}")
    rgb = cv2.resize(frame.rgb, (width, height), interpolation=cv2.INTER_AREA)
    depth = None
    if frame.depth_m is not None:
        depth = cv2.resize(frame.depth_m, (width, height), interpolation=cv2.INTER_NEAREST_EXACT)
    right = frame.right
    if right is not None:
        rw = round(right.intrinsics.width * width / frame.intrinsics.width)
        rh = round(right.intrinsics.height * height / frame.intrinsics.height)
        right = dataclasses.replace(
            right,
            rgb=cv2.resize(right.rgb, (rw, rh), interpolation=cv2.INTER_AREA),
            intrinsics=scale_intrinsics(right.intrinsics, rw, rh),
        )
    return dataclasses.replace(
        frame, rgb=rgb, depth_m=depth, intrinsics=scale_intrinsics(frame.intrinsics, width, height), right=right
    )


# -- image I/O -------------------------------------------------------------------------------------------


def _read_rgb(path: Path) -> np.ndarray:
    bgr = cv2.imread(str(path), cv2.IMREAD_COLOR | cv2.IMREAD_IGNORE_ORIENTATION)
    if bgr is None:
        raise OSError(f"{path}: cannot read image (missing or not an image)")
    return np.ascontiguousarray(bgr[:, :, ::-1])


def _read_depth(path: Path, depth_scale: float) -> np.ndarray:
    raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if raw is None:
        raise OSError(f"{path}: cannot read depth image (missing or not an image)")
    if raw.dtype != np.uint16 or raw.ndim != 2:
        raise ValueError(f"{path}: depth must be single-channel 16-bit, got {raw.dtype} with shape {raw.shape}")
    return raw.astype(np.float32) / np.float32(depth_scale)


def keyframe_from_frame(
    frame: Frame,
    robot: str,
    source: str,
    seq: int,
    kf_id: int,
    *,
    jpeg_quality: int = JPEG_QUALITY,
) -> Keyframe:
    """A wire :class:`schema.Keyframe`: JPEG colour, 16-bit PNG depth in millimetres, pose and intrinsics.

    Depth beyond 65.535 m is clipped: the schema fixes Keyframe depth to 16-bit millimetres. A frame without a
    pose (``T_world_cam`` None: no reference) needs one from tracking first (``dataclasses.replace``).
    """
    if frame.T_world_cam is None:
        raise ValueError(f"frame {frame.index} has no T_world_cam; set the tracked pose before sending it")
    return Keyframe(
        source=source,
        seq=seq,
        stamp_ns=frame.stamp_ns,
        robot=robot,
        id=kf_id,
        T_world_cam=pose_from_matrix(frame.T_world_cam),
        intrinsics=frame.intrinsics,
        rgb=encode_rgb_jpeg(frame.rgb, jpeg_quality),
        depth=None if frame.depth_m is None else encode_depth_png(frame.depth_m, 1000.0),
    )


# -- readers ---------------------------------------------------------------------------------------------


def read_log_trajectory(path: str | Path, rigid_tol: float = RIGID_TOL) -> np.ndarray:
    """(N, 4, 4) float64 camera-to-world poses of a Redwood/Open3D ``.log`` file.

    Each block is a header line of three integers (ignored, as Open3D does) then four matrix rows. Raises
    ``ValueError("file:line: reason")`` on anything malformed. Rotations are returned as read, not re-orthonormalised.
    """
    path = Path(path)
    lines = [(n, line.split()) for n, line in enumerate(path.read_text().splitlines(), start=1)]
    lines = [(n, toks) for n, toks in lines if toks]
    poses: list[np.ndarray] = []
    for b in range(0, len(lines), 5):
        hn, header = lines[b]
        if len(header) != 3 or not all(re.fullmatch(r"[+-]?\d+", t) for t in header):
            raise ValueError(f"{path}:{hn}: header must be three integers, got {' '.join(header)!r}")
        rows = lines[b + 1 : b + 5]
        if len(rows) < 4:
            n = lines[-1][0]
            raise ValueError(
                f"{path}:{n}: truncated block ({len(rows)} of 4 matrix rows after the header at line {hn})"
            )
        T = np.empty((4, 4))
        for r, (n, toks) in enumerate(rows):
            if len(toks) != 4:
                raise ValueError(f"{path}:{n}: matrix row must have 4 numbers, got {len(toks)}")
            try:
                T[r] = [float(t) for t in toks]
            except ValueError:
                raise ValueError(f"{path}:{n}: not a number in {' '.join(toks)!r}") from None
        _check_rigid(T, f"{path}:{hn}", rigid_tol)
        poses.append(T)
    if not poses:
        raise ValueError(f"{path}:1: no poses")
    return np.stack(poses)


class _FrameSequence:
    """Indexing and iteration shared by the readers."""

    def __len__(self) -> int:
        raise NotImplementedError

    def _load(self, i: int) -> Frame:
        raise NotImplementedError

    def __getitem__(self, i: int) -> Frame:
        n = len(self)
        if not -n <= i < n:
            raise IndexError(f"frame {i} out of range for {n} frames")
        return self._load(i % n)

    def frames(self, step: int = 1, start: int = 0) -> Iterator[Frame]:
        if step < 1:
            raise ValueError(f"step must be >= 1, got {step}")
        for i in range(start, len(self), step):
            yield self._load(i)

    def __iter__(self) -> Iterator[Frame]:
        return self.frames()

    def reference(self, i: int) -> tuple[int, np.ndarray | None]:
        """(stamp_ns, the reference T_world_cam or None) of frame ``i`` without reading its images where the
        reader can (this default reads the frame)."""
        f = self[i]
        return f.stamp_ns, f.T_world_cam

    def _frame(self, i: int, rgb: np.ndarray, depth: np.ndarray | None, k: Intrinsics) -> Frame:
        return Frame(
            index=i,
            rgb=rgb,
            depth_m=depth,
            T_world_cam=self.T_world_cam[i].copy(),
            intrinsics=k,
            stamp_ns=round(i * 1e9 / self.fps),
            rgb_path=self.rgb_paths[i],
        )


class _PosedAtRate(_FrameSequence):
    """Readers whose frames carry ``T_world_cam[i]`` and a stamp from the frame rate (Open3D, NeRF)."""

    T_world_cam: np.ndarray
    fps: float

    def reference(self, i: int) -> tuple[int, np.ndarray | None]:
        return round(i * 1e9 / self.fps), self.T_world_cam[i].copy()


def _find_dir(root: Path, names: tuple[str, ...]) -> Path | None:
    return next((root / n for n in names if (root / n).is_dir()), None)


def _images_in(folder: Path) -> list[Path]:
    return sorted(p for p in folder.iterdir() if p.suffix in _IMAGE_SUFFIXES and p.is_file())


class RGBDFolder(_PosedAtRate):
    """An Open3D/Redwood RGB-D folder: ``image/`` (or ``color/``, ``rgb/``), ``depth/`` uint16 PNGs, a ``.log``.

    Colour and depth files pair by sorted name (stems must match); the i-th ``.log`` block is the i-th pair's
    ``T_world_cam``. A folder without ``depth/`` gives ``depth_m=None``.
    """

    downscaled = staticmethod(downscaled)

    def __init__(
        self,
        root: str | Path,
        trajectory: str | Path = "test_scene/trajectory.log",
        intrinsics: Intrinsics | None = None,
        depth_scale: float = 1000.0,
        fps: float = 30.0,
    ):
        self.root = Path(root)
        if not self.root.is_dir():
            raise FileNotFoundError(f"{self.root}: not a directory")
        if depth_scale <= 0 or fps <= 0:
            raise ValueError(f"depth_scale and fps must be positive, got {depth_scale} and {fps}")
        self.intrinsics = intrinsics or PRIMESENSE
        self.depth_scale = depth_scale
        self.fps = fps
        rgb_dir = _find_dir(self.root, _RGB_DIRS)
        if rgb_dir is None:
            raise FileNotFoundError(f"{self.root}: no colour folder (looked for {', '.join(_RGB_DIRS)})")
        self.rgb_paths = _images_in(rgb_dir)
        depth_dir = _find_dir(self.root, _DEPTH_DIRS)
        self.depth_paths: list[Path] | None = None if depth_dir is None else _images_in(depth_dir)
        self.T_world_cam = read_log_trajectory(self.root / trajectory)
        n_rgb, n_pose = len(self.rgb_paths), len(self.T_world_cam)
        if self.depth_paths is not None:
            if len(self.depth_paths) != n_rgb:
                raise ValueError(f"{self.root}: {n_rgb} colour images but {len(self.depth_paths)} depth images")
            for c, d in zip(self.rgb_paths, self.depth_paths, strict=True):
                if c.stem != d.stem:
                    raise ValueError(f"{self.root}: colour {c.name} pairs with depth {d.name}; names must match")
        if n_pose != n_rgb:
            raise ValueError(f"{self.root}: {n_rgb} images but {n_pose} poses in {trajectory}")

    def __len__(self) -> int:
        return len(self.rgb_paths)

    def _load(self, i: int) -> Frame:
        rgb = _read_rgb(self.rgb_paths[i])
        k = self.intrinsics
        if rgb.shape[:2] != (k.height, k.width):
            raise ValueError(
                f"{self.rgb_paths[i]}: image is {rgb.shape[1]}x{rgb.shape[0]}, intrinsics {k.width}x{k.height}"
            )
        depth = None
        if self.depth_paths is not None:
            depth = _read_depth(self.depth_paths[i], self.depth_scale)
            if depth.shape != rgb.shape[:2]:
                raise ValueError(f"{self.depth_paths[i]}: depth is {depth.shape[::-1]}, colour {rgb.shape[1::-1]}")
        return self._frame(i, rgb, depth, k)


@dataclass(frozen=True)
class NerfMetadata:
    """Scene fields of a ``transforms.json`` that the reader keeps but never applies.

    instant-ngp uses ``scale``/``offset`` to map the poses into its unit cube and ``aabb_scale`` to size the
    scene box; applying them silently would change the metric scale of every pose. Distortion (``k1``... of the
    COLMAP OPENCV model) is not undone either: frames are the raw, still distorted images.
    """

    aabb_scale: float | None = None
    scale: float | None = None
    offset: tuple[float, ...] | None = None
    distortion: dict[str, float] = field(default_factory=dict)
    extra: dict[str, Any] = field(default_factory=dict)
    """Other top-level keys (``camera_angle_y``, ``sharpen``...), as read."""


_INTRINSIC_KEYS = ("fl_x", "fl_y", "cx", "cy", "w", "h", "camera_angle_x", "camera_angle_y")
_DISTORTION_KEYS = ("k1", "k2", "k3", "k4", "p1", "p2")


def _natural_key(path: Path) -> list[int | str]:
    return [int(t) if t.isdigit() else t for t in re.split(r"(\d+)", str(path))]


class NerfTransforms(_PosedAtRate):
    """A NeRF / instant-ngp ``transforms.json`` scene (RGB only, ``depth_m`` is None).

    Poses are converted from OpenGL to OpenCV cameras (``T_world_cam = T_world_gl @ GL_FROM_CV``); the originals
    stay in ``T_world_gl``. Intrinsics come from ``fl_x/fl_y/cx/cy/w/h``, or from ``camera_angle_x`` (and
    ``camera_angle_y``) with the principal point at the image centre; a frame's own keys override the global ones;
    a missing ``w``/``h`` is taken from the image. ``pixel_convention`` says how the file measures ``cx, cy``
    (instant-ngp and COLMAP: ``CORNER``) so they can be shifted to OpenCV's. Frames are ordered by file path
    (natural order: ``r_2`` before ``r_10``), not by their order in the file, so indices are reproducible.
    """

    def __init__(
        self,
        path: str | Path,
        missing: MissingImage = MissingImage.RAISE,
        pixel_convention: PixelConvention = PixelConvention.CORNER,
        fps: float = 30.0,
    ):
        path = Path(path)
        self.path = path / "transforms.json" if path.is_dir() else path
        if fps <= 0:
            raise ValueError(f"fps must be positive, got {fps}")
        self.fps = fps
        self.pixel_convention = pixel_convention
        try:
            meta = json.loads(self.path.read_text())
        except json.JSONDecodeError as exc:
            raise ValueError(f"{self.path}:{exc.lineno}: not valid JSON: {exc.msg}") from None
        if not isinstance(meta, dict) or not isinstance(meta.get("frames"), list):
            raise ValueError(f"{self.path}: expected an object with a 'frames' list")
        self._global = {k: meta[k] for k in _INTRINSIC_KEYS if k in meta}
        offset = meta.get("offset")
        self.metadata = NerfMetadata(
            aabb_scale=meta.get("aabb_scale"),
            scale=meta.get("scale"),
            offset=None if offset is None else tuple(float(v) for v in offset),
            distortion={k: float(meta[k]) for k in _DISTORTION_KEYS if k in meta},
            extra={
                k: v
                for k, v in meta.items()
                if k not in (*_INTRINSIC_KEYS, *_DISTORTION_KEYS, "frames", "aabb_scale", "scale", "offset")
            },
        )
        entries: list[tuple[Path, np.ndarray, dict[str, Any]]] = []
        self.missing: list[Path] = []
        for j, f in enumerate(meta["frames"]):
            where = f"{self.path}: frames[{j}]"
            if not isinstance(f, dict) or "file_path" not in f or "transform_matrix" not in f:
                raise ValueError(f"{where}: needs 'file_path' and 'transform_matrix'")
            T = np.asarray(f["transform_matrix"], dtype=float)
            if T.shape != (4, 4):
                raise ValueError(f"{where}: transform_matrix must be 4x4, got shape {T.shape}")
            _check_rigid(T, where, RIGID_TOL)
            image = self._resolve(str(f["file_path"]))
            if image is None:
                self.missing.append(self.path.parent / f["file_path"])
                continue
            entries.append((image, T, {k: f[k] for k in _INTRINSIC_KEYS if k in f}))
        if self.missing and missing is MissingImage.RAISE:
            shown = ", ".join(str(p) for p in self.missing[:3]) + (", ..." if len(self.missing) > 3 else "")
            raise FileNotFoundError(
                f"{self.path}: {len(self.missing)} of {len(meta['frames'])} frames have no image ({shown}); "
                "pass missing=MissingImage.SKIP to drop them"
            )
        entries.sort(key=lambda e: _natural_key(e[0]))
        if len({e[0] for e in entries}) != len(entries):
            raise ValueError(f"{self.path}: several frames name the same image")
        self.rgb_paths = [e[0] for e in entries]
        self.T_world_gl = np.stack([e[1] for e in entries]) if entries else np.empty((0, 4, 4))
        self.T_world_cam = self.T_world_gl @ GL_FROM_CV
        self._overrides = [e[2] for e in entries]

    def _resolve(self, file_path: str) -> Path | None:
        """The image a ``file_path`` names; NeRF-synthetic files omit the extension (``./train/r_0``)."""
        base = self.path.parent / file_path
        if base.is_file():
            return base
        return next((c for s in _IMAGE_SUFFIXES if (c := base.with_name(base.name + s)).is_file()), None)

    def intrinsics_for(self, i: int, width: int | None = None, height: int | None = None) -> Intrinsics:
        """Intrinsics of frame ``i`` in the OpenCV pixel convention; ``width``/``height`` fill a missing ``w``/``h``."""
        k = {**self._global, **self._overrides[i]}
        w = int(k.get("w", width or 0))
        h = int(k.get("h", height or 0))
        if w <= 0 or h <= 0:
            raise ValueError(f"{self.rgb_paths[i]}: image size unknown (no 'w'/'h' in {self.path})")
        if "fl_x" in k:
            fx = float(k["fl_x"])
        elif "camera_angle_x" in k:
            fx = 0.5 * w / math.tan(0.5 * float(k["camera_angle_x"]))
        else:
            raise ValueError(f"{self.rgb_paths[i]}: no focal length ('fl_x' or 'camera_angle_x') in {self.path}")
        if "fl_y" in k:
            fy = float(k["fl_y"])
        elif "camera_angle_y" in k:
            fy = 0.5 * h / math.tan(0.5 * float(k["camera_angle_y"]))
        else:
            fy = fx
        shift = 0.5 if self.pixel_convention is PixelConvention.CORNER else 0.0
        cx = float(k.get("cx", w / 2 if shift else (w - 1) / 2)) - shift
        cy = float(k.get("cy", h / 2 if shift else (h - 1) / 2)) - shift
        return Intrinsics(fx=fx, fy=fy, cx=cx, cy=cy, width=w, height=h)

    def __len__(self) -> int:
        return len(self.rgb_paths)

    def _load(self, i: int) -> Frame:
        rgb = _read_rgb(self.rgb_paths[i])
        k = self.intrinsics_for(i, rgb.shape[1], rgb.shape[0])
        if rgb.shape[:2] != (k.height, k.width):
            raise ValueError(
                f"{self.rgb_paths[i]}: image is {rgb.shape[1]}x{rgb.shape[0]}, json says {k.width}x{k.height}"
            )
        return self._frame(i, rgb, None, k)
