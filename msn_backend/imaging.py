"""Images on the wire and cameras: JPEG colour and 16-bit millimetre depth PNGs (the Keyframe's encodings), and
intrinsics of a resampled image. Vocabulary: OpenCV and numpy only, so the mapping node and the tools decode
keyframes without the front-ends."""

from __future__ import annotations

import cv2
import numpy as np

from msn_backend.schema import Intrinsics

JPEG_QUALITY = 95


def scale_intrinsics(intrinsics: Intrinsics, width: int, height: int) -> Intrinsics:
    """Intrinsics of the same camera resampled to ``width`` x ``height``.

    Pixel edges scale, pixel centres do not: with the OpenCV convention the image spans [-0.5, W - 0.5], so
    ``cx' = (cx + 0.5) * s - 0.5`` (plain ``cx * s`` is off by ``(1 - s) / 2`` new pixels).
    """
    sx, sy = width / intrinsics.width, height / intrinsics.height
    return Intrinsics(
        fx=intrinsics.fx * sx,
        fy=intrinsics.fy * sy,
        cx=(intrinsics.cx + 0.5) * sx - 0.5,
        cy=(intrinsics.cy + 0.5) * sy - 0.5,
        width=width,
        height=height,
    )


def encode_rgb_jpeg(rgb: np.ndarray, quality: int = JPEG_QUALITY) -> bytes:
    ok, buf = cv2.imencode(".jpg", np.ascontiguousarray(rgb[:, :, ::-1]), [cv2.IMWRITE_JPEG_QUALITY, quality])
    if not ok:
        raise ValueError("JPEG encoding failed")
    return buf.tobytes()


def encode_depth_png(depth_m: np.ndarray, scale: float = 1000.0) -> bytes:
    """16-bit PNG of ``round(depth * scale)``; invalid (NaN, Inf, <= 0) becomes 0, beyond 65535 / scale is clipped."""
    d = np.nan_to_num(np.asarray(depth_m, dtype=np.float64) * scale, nan=0.0, posinf=0.0, neginf=0.0)
    ok, buf = cv2.imencode(".png", np.clip(np.rint(d), 0, 65535).astype(np.uint16))
    if not ok:
        raise ValueError("PNG encoding failed")
    return buf.tobytes()


def decode_rgb(data: bytes) -> np.ndarray:
    """JPEG/PNG bytes -> (H, W, 3) uint8 RGB."""
    bgr = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_COLOR | cv2.IMREAD_IGNORE_ORIENTATION)
    if bgr is None:
        raise ValueError(f"cannot decode {len(data)} bytes as an image")
    return np.ascontiguousarray(bgr[:, :, ::-1])


def decode_depth_png(data: bytes, scale: float = 1000.0) -> np.ndarray:
    """16-bit PNG bytes -> (H, W) float32 metres (0 stays 0, i.e. invalid)."""
    raw = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_UNCHANGED)
    if raw is None:
        raise ValueError(f"cannot decode {len(data)} bytes as a PNG")
    if raw.dtype != np.uint16 or raw.ndim != 2:
        raise ValueError(f"depth PNG must be single-channel 16-bit, got {raw.dtype} with shape {raw.shape}")
    return raw.astype(np.float32) / np.float32(scale)
