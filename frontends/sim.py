"""A simulated robot driving a real ground-truth trajectory (``msn-frontend sim``).

The backend's place recognition and 3D-3D RANSAC verification need images' worth of evidence to run for real;
this front-end makes that evidence from a static world of landmarks scattered along the trajectory, so a
benchmark knows the ground truth of every loop the backend accepts. Per keyframe it sends what a stereo or RGB-D
tracker would: a :class:`Keyframe` at the dead-reckoned pose with a global descriptor and local features
(keypoints, descriptors, camera-frame points), and the noisy odometry that links it to the previous keyframe.

Outliers come in two kinds, at a chosen share of all loop candidates: random pairs (a ``LOOP`` relative pose
between far-apart places, with a plausible small motion) and perceptual-aliasing look-alikes (a keyframe that
sees a copy of a place 10-50 m away, so place recognition proposes it and RANSAC verifies a consistent but wrong
pose). Everything is deterministic given the seed: streams come from ``np.random.default_rng([seed, stream,
...])``, never from global state.

Frames: ``T_world_cam`` maps camera-frame points into the world frame; the camera looks along +z, y down.
"""

from __future__ import annotations

import enum
import itertools
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from factors.builders import quaternions_xyzw
from msn_backend.schema import (
    Array,
    InboundMessage,
    Intrinsics,
    Keyframe,
    LocalFeatures,
    Pose,
    RelativeKind,
    RelativePose,
)

DESCRIPTOR_NAME = "sim-bow"

# -- trajectories ----------------------------------------------------------------------------------------


class TrajectoryFormat(enum.StrEnum):
    KITTI = "kitti"
    """12 numbers a line: the 3x4 row-major ``T_world_cam``."""
    TUM = "tum"
    """``stamp tx ty tz qx qy qz qw`` a line; ``#`` comments."""


def _rotation_from_quat(q: np.ndarray) -> np.ndarray:
    """(N, 4) unit quaternions [qx, qy, qz, qw] -> (N, 3, 3) rotation matrices."""
    x, y, z, w = q.T
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], axis=-1),
            np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], axis=-1),
            np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], axis=-1),
        ],
        axis=1,
    )


def read_trajectory(path: str | Path, fmt: TrajectoryFormat | str) -> np.ndarray:
    """(N, 4, 4) ``T_world_cam``; raises ValueError naming the file and line of anything malformed."""
    path = Path(path)
    fmt = TrajectoryFormat(fmt)
    if not path.is_file():
        raise ValueError(f"{path}: file not found")
    n_values = 12 if fmt is TrajectoryFormat.KITTI else 8
    rows: list[list[float]] = []
    with open(path) as f:
        for lineno, line in enumerate(f, start=1):
            tokens = line.split()
            if not tokens or tokens[0].startswith("#"):
                continue
            try:
                if len(tokens) != n_values:
                    raise ValueError(f"expected {n_values} numbers ({fmt.value} format), got {len(tokens)}")
                values = [float(t) for t in tokens]
                if not all(math.isfinite(v) for v in values):
                    raise ValueError("holds a non-finite number")
                if fmt is TrajectoryFormat.TUM and math.sqrt(sum(v * v for v in values[4:])) < 1e-9:
                    raise ValueError("quaternion has zero norm")
            except ValueError as exc:
                raise ValueError(f"{path}:{lineno}: {exc}") from None
            rows.append(values)
    if not rows:
        raise ValueError(f"{path}: no poses")
    a = np.asarray(rows, dtype=float)
    T = np.tile(np.eye(4), (len(a), 1, 1))
    if fmt is TrajectoryFormat.KITTI:
        T[:, :3, :] = a.reshape(-1, 3, 4)
        R = T[:, :3, :3]
        err = np.abs(np.swapaxes(R, 1, 2) @ R - np.eye(3)).max(axis=(1, 2))
        bad = np.flatnonzero((err > 1e-3) | (np.linalg.det(R) <= 0))
        if bad.size:
            raise ValueError(f"{path}: pose {bad[0]} is not a rotation (|R^T R - I| = {err[bad[0]]:.3g})")
        u, _, vt = np.linalg.svd(R)  # project the printed digits back onto SO(3)
        T[:, :3, :3] = u @ vt
    else:
        q = a[:, 4:8] / np.linalg.norm(a[:, 4:8], axis=1, keepdims=True)
        T[:, :3, :3] = _rotation_from_quat(q)
        T[:, :3, 3] = a[:, 1:4]
    return T


# -- SE(3) helpers ---------------------------------------------------------------------------------------


def _skew(w: np.ndarray) -> np.ndarray:
    z = np.zeros(len(w))
    return np.stack(
        [
            np.stack([z, -w[:, 2], w[:, 1]], axis=-1),
            np.stack([w[:, 2], z, -w[:, 0]], axis=-1),
            np.stack([-w[:, 1], w[:, 0], z], axis=-1),
        ],
        axis=1,
    )


def exp_se3(xi: np.ndarray) -> np.ndarray:
    """(N, 6) tangent vectors [rot, trans] -> (N, 4, 4), the exponential map GTSAM's ``Pose3.Expmap`` uses."""
    xi = np.atleast_2d(np.asarray(xi, dtype=float))
    w, v = xi[:, :3], xi[:, 3:]
    th = np.linalg.norm(w, axis=1)[:, None, None]
    W = _skew(w)
    W2 = W @ W
    small = th < 1e-8
    ths = np.where(small, 1.0, th)
    a = np.where(small, 1.0 - th**2 / 6, np.sin(ths) / ths)
    b = np.where(small, 0.5 - th**2 / 24, (1 - np.cos(ths)) / ths**2)
    c = np.where(small, 1.0 / 6 - th**2 / 120, (ths - np.sin(ths)) / ths**3)
    eye = np.eye(3)
    T = np.tile(np.eye(4), (len(xi), 1, 1))
    T[:, :3, :3] = eye + a * W + b * W2
    T[:, :3, 3] = ((eye + b * W + c * W2) @ v[:, :, None])[:, :, 0]
    return T


def inv_se3(T: np.ndarray) -> np.ndarray:
    """Inverse of one (4, 4) or many (N, 4, 4) rigid transforms."""
    R = np.swapaxes(T[..., :3, :3], -1, -2)
    out = np.zeros_like(T)
    out[..., :3, :3] = R
    out[..., :3, 3] = -(R @ T[..., :3, 3, None])[..., 0]
    out[..., 3, 3] = 1.0
    return out


def rotation_angle(R: np.ndarray) -> np.ndarray:
    """Angle (rad) of one or many rotation matrices."""
    c = (np.trace(R, axis1=-2, axis2=-1) - 1.0) / 2.0
    return np.arccos(np.clip(c, -1.0, 1.0))


def adjoint(T: np.ndarray) -> np.ndarray:
    """6x6 adjoint of a 4x4 pose in GTSAM's tangent order [rot, trans]."""
    R, t = T[:3, :3], T[:3, 3]
    A = np.zeros((6, 6))
    A[:3, :3] = A[3:, 3:] = R
    A[3:, :3] = _skew(t[None])[0] @ R
    return A


def poses_from_matrices(T: np.ndarray) -> list[Pose]:
    """(N, 4, 4) -> wire poses with one canonical quaternion sign (equal poses encode equally)."""
    q = quaternions_xyzw(T[:, :3, :3])
    return [Pose(t=[float(v) for v in t], q=[float(v) for v in qq]) for t, qq in zip(T[:, :3, 3], q, strict=True)]


# -- configuration ---------------------------------------------------------------------------------------


@dataclass(frozen=True)
class SimConfig:
    """What the simulated robot sees and how wrong its measurements are; defaults fit KITTI odometry."""

    keyframe_distance_m: float = 2.0
    """A keyframe each time the ground-truth camera travelled another this many metres (path length)."""
    seed: int = 0
    """Seed of every random stream; same seed, byte-identical messages."""
    outliers: float = 0.0
    """Share of false loop candidates among all candidates (true revisits + false), 0 to 0.9."""

    # Odometry: right-multiplied noise per keyframe step, sigmas per axis.
    odom_sigma_rot_rad: float = 0.002
    """Rotation noise per step and axis: dead reckoning drifts by tens of metres on KITTI 00, so loops matter."""
    odom_sigma_trans_m: float = 0.02
    """Translation noise per step and axis, constant part."""
    odom_sigma_trans_rel: float = 0.01
    """Translation noise per step and axis, per metre of step length."""

    # Camera: forward-facing pinhole, KITTI-like image.
    fov_deg: float = 110.0
    """Horizontal field of view; sets fx = fy."""
    image_width: int = 1242
    image_height: int = 376
    sensor_range_m: float = 30.0
    """Landmarks farther than this from the camera are not seen (stereo / depth range)."""
    min_depth_m: float = 0.5

    # World: static landmarks on both sides of the path.
    landmark_density_per_m2: float = 0.35
    """Landmarks per square metre of ground within the lateral band; ~100-300 seen per keyframe."""
    landmark_lateral_m: tuple[float, float] = (3.0, 25.0)
    """Horizontal distance from the path of the band landmarks are scattered in (the road stays empty)."""
    landmark_height_m: tuple[float, float] = (-2.0, 8.0)
    """Height above the camera (against the mean camera y axis, which points down)."""

    # Descriptors.
    local_descriptor_dim: int = 32
    local_descriptor_noise: float = 0.05
    """Per-component noise added to a landmark's unit descriptor at each observation (then renormalised)."""
    global_descriptor_dim: int = 256
    global_descriptor_decay_m: float = 15.0
    """Landmark weight in the global descriptor: exp(-range / decay); near landmarks define a place."""
    global_descriptor_noise: float = 0.05
    """Norm of the noise added to the unit global descriptor."""

    # Measurement noise.
    point_sigma_m: float = 0.03
    """Camera-frame point noise per axis, constant part."""
    point_sigma_rel: float = 0.005
    """Camera-frame point noise per axis, per metre of range."""
    pixel_sigma_px: float = 0.5
    """Keypoint noise on the projection of the true point."""

    # Ground-truth labelling.
    revisit_radius_m: float = 6.0
    """A true revisit: an earlier keyframe at most this far away (ground truth) ..."""
    revisit_max_heading_deg: float = 45.0
    """... with optical axes less than this apart ..."""
    revisit_min_gap: int = 50
    """... and more than this many keyframes earlier."""
    loop_max_trans_err_m: float = 2.0
    """A measured loop agrees with ground truth within this translation error ..."""
    loop_max_rot_err_deg: float = 5.0
    """... and this rotation error."""

    # False candidates.
    random_pair_min_distance_m: float = 100.0
    """Random false pairs join places at least this far apart (ground truth)."""
    false_motion_sigma_trans_m: float = 1.5
    """Wrong relative poses are small random motions: translation sigma per axis ..."""
    false_motion_sigma_rot_deg: float = 3.0
    """... and rotation sigma per axis."""
    false_loop_sigma_trans_m: float = 0.05
    """Covariance a random false pair is sent with, like a verified loop: translation sigma ..."""
    false_loop_sigma_rot_rad: float = 0.01
    """... and rotation sigma."""
    lookalike_distance_m: tuple[float, float] = (10.0, 50.0)
    """A look-alike copies a place this far (ground truth) from its own."""
    lookalike_min_cosine: float = 0.8
    """Global-descriptor cosine a look-alike has with the place it copies."""
    swap_loops: bool = False
    """Write the random false pairs from the older keyframe to the newer one (as pose-graph files write loops)."""

    def __post_init__(self) -> None:
        if not 0.0 <= self.outliers <= 0.9:
            raise ValueError(f"outliers must be in [0, 0.9], got {self.outliers}")
        if self.seed < 0:
            raise ValueError(f"seed must be >= 0, got {self.seed}")
        positive = (
            "keyframe_distance_m",
            "fov_deg",
            "image_width",
            "image_height",
            "sensor_range_m",
            "landmark_density_per_m2",
            "local_descriptor_dim",
            "global_descriptor_dim",
            "global_descriptor_decay_m",
            "revisit_radius_m",
            "false_loop_sigma_trans_m",
            "false_loop_sigma_rot_rad",
        )
        for name in positive:
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")
        if not 0 < self.fov_deg < 180:
            raise ValueError(f"fov_deg must be in (0, 180), got {self.fov_deg}")
        for name in ("landmark_lateral_m", "landmark_height_m", "lookalike_distance_m"):
            lo, hi = getattr(self, name)
            if not lo < hi:
                raise ValueError(f"{name} must be (low, high) with low < high, got {(lo, hi)}")

    @property
    def intrinsics(self) -> Intrinsics:
        f = (self.image_width / 2) / math.tan(math.radians(self.fov_deg) / 2)
        return Intrinsics(
            fx=f,
            fy=f,
            cx=self.image_width / 2,
            cy=self.image_height / 2,
            width=self.image_width,
            height=self.image_height,
        )

    def odometry_sigmas(self, step_m: np.ndarray) -> np.ndarray:
        """(N, 6) per-axis sigmas [rot, trans] of steps of the given lengths."""
        step_m = np.asarray(step_m, dtype=float)
        rot = np.full((len(step_m), 3), self.odom_sigma_rot_rad)
        trans = np.repeat((self.odom_sigma_trans_m + self.odom_sigma_trans_rel * step_m)[:, None], 3, axis=1)
        return np.hstack([rot, trans])


# -- ground-truth records --------------------------------------------------------------------------------


class FalseKind(enum.StrEnum):
    RANDOM_PAIR = "random_pair"
    """A LOOP relative pose between far-apart places, sent by the front-end."""
    LOOKALIKE = "lookalike"
    """A keyframe whose observations copy another place: the backend finds and verifies the wrong loop."""


@dataclass(frozen=True)
class FalseCandidate:
    kind: FalseKind
    query_id: int
    match_id: int
    T_query_match: np.ndarray
    """The wrong relative pose: sent (random pair) or implied by the copied features (look-alike)."""
    gt_distance_m: float
    """Ground-truth distance between the two keyframes."""


@dataclass(frozen=True)
class Revisit:
    """A true revisit opportunity: ``query_id`` is near the earlier ``match_id`` (the one it shares most with)."""

    query_id: int
    match_id: int
    distance_m: float
    heading_deg: float


@dataclass(frozen=True)
class Observation:
    """What one keyframe sees; rows are in the order the features are sent."""

    landmark_ids: np.ndarray
    """(N,) int64 ground-truth landmark of each feature (not sent; for tests and benchmarks)."""
    keypoints: np.ndarray
    """(N, 2) float32 pixels."""
    descriptors: np.ndarray
    """(N, D) float32 unit local descriptors."""
    points_cam: np.ndarray
    """(N, 3) float32 noisy camera-frame points."""
    descriptor: np.ndarray
    """(G,) float32 unit global descriptor."""
    T_world_view: np.ndarray
    """Pose the observation was made from: the ground truth, or the wrong pose of a look-alike."""


class _Stream(enum.IntEnum):
    """Independent random streams, so changing one knob (outliers) leaves the others' draws alone."""

    LANDMARKS = 1
    ODOMETRY = 2
    OBSERVATION = 3
    FALSE_SELECTION = 4
    LOOKALIKE = 5
    RANDOM_PAIR = 6


# -- simulator -------------------------------------------------------------------------------------------


class Simulator:
    """Keyframes, world, noisy measurements and false candidates for one ground-truth trajectory."""

    def __init__(self, T_world_cam: np.ndarray, config: SimConfig | None = None):
        self.config = cfg = config or SimConfig()
        T_world_cam = np.asarray(T_world_cam, dtype=float)
        if T_world_cam.ndim != 3 or T_world_cam.shape[1:] != (4, 4) or len(T_world_cam) < 2:
            raise ValueError(f"expected (N >= 2, 4, 4) poses, got shape {T_world_cam.shape}")
        self.intrinsics = cfg.intrinsics
        self.frame_indices = self._select_keyframes(T_world_cam)
        self.gt_T_world_cam = T_world_cam[self.frame_indices]
        self.keyframe_ids = np.arange(len(self.frame_indices), dtype=np.int64)
        self._make_world(T_world_cam)
        self._make_odometry()
        self.observations = self._observe_all()
        self.true_revisits = self._find_revisits()
        self.false_candidates: list[FalseCandidate] = []
        self._inject_false_candidates()

    @classmethod
    def from_file(cls, path: str | Path, fmt: TrajectoryFormat | str, config: SimConfig | None = None) -> Simulator:
        return cls(read_trajectory(path, fmt), config)

    def _rng(self, stream: _Stream, *key: int) -> np.random.Generator:
        return np.random.default_rng([self.config.seed, int(stream), *key])

    # -- construction --------------------------------------------------------------------------------------

    def _select_keyframes(self, T: np.ndarray) -> np.ndarray:
        """Frame 0, then each frame whose travelled distance passes another multiple of the spacing."""
        s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(T[:, :3, 3], axis=0), axis=1))])
        milestone = np.floor(s / self.config.keyframe_distance_m)
        return np.concatenate([[0], 1 + np.flatnonzero(milestone[1:] > milestone[:-1])]).astype(np.int64)

    def _make_world(self, T: np.ndarray) -> None:
        """Landmarks scattered uniformly over the ground within the lateral band around the whole path."""
        cfg = self.config
        rng = self._rng(_Stream.LANDMARKS)
        up = -T[:, :3, 1].mean(axis=0)  # camera y points down
        up /= np.linalg.norm(up)
        e1 = np.cross(up, [1.0, 0.0, 0.0] if abs(up[0]) < 0.9 else [0.0, 0.0, 1.0])
        e1 /= np.linalg.norm(e1)
        e2 = np.cross(up, e1)
        self.up = up
        t = T[:, :3, 3]
        # The path resampled at <= 0.5 m, so the lateral distance of a landmark is to the path, not to poses.
        seg = np.linalg.norm(np.diff(t, axis=0), axis=1)
        s = np.concatenate([[0.0], np.cumsum(seg)])
        s_new = np.linspace(0.0, s[-1], max(2, int(math.ceil(s[-1] / 0.5)) + 1))
        path = np.stack([np.interp(s_new, s, t[:, i]) for i in range(3)], axis=1)
        ground = path @ np.stack([e1, e2], axis=1)
        height = path @ up
        lat_lo, lat_hi = cfg.landmark_lateral_m
        lo, hi = ground.min(axis=0) - lat_hi, ground.max(axis=0) + lat_hi
        n = int(rng.poisson(cfg.landmark_density_per_m2 * float(np.prod(hi - lo))))
        cand = rng.uniform(lo, hi, size=(n, 2))
        heights = rng.uniform(*cfg.landmark_height_m, size=n)
        dist, nearest = cKDTree(ground).query(cand, distance_upper_bound=lat_hi)
        keep = (dist >= lat_lo) & (dist <= lat_hi)
        cand, heights, nearest = cand[keep], heights[keep], nearest[keep]
        self.landmarks_world = cand[:, :1] * e1 + cand[:, 1:] * e2 + (height[nearest] + heights)[:, None] * up
        n_lm = len(self.landmarks_world)
        d = rng.standard_normal((n_lm, cfg.local_descriptor_dim)).astype(np.float32)
        self._local = d / np.linalg.norm(d, axis=1, keepdims=True)
        self._global_basis = rng.standard_normal((n_lm, cfg.global_descriptor_dim)).astype(np.float32)
        self._tree = cKDTree(self.landmarks_world)

    def _make_odometry(self) -> None:
        cfg = self.config
        rng = self._rng(_Stream.ODOMETRY)
        gt = self.gt_T_world_cam
        self.gt_T_prev_cur = inv_se3(gt[:-1]) @ gt[1:]
        step = np.linalg.norm(self.gt_T_prev_cur[:, :3, 3], axis=1)
        sigmas = cfg.odometry_sigmas(step)
        xi = rng.standard_normal(sigmas.shape) * sigmas
        self.odom_T_prev_cur = self.gt_T_prev_cur @ exp_se3(xi)
        self.odom_covariance = np.stack([np.diag(s**2) for s in sigmas]) if len(sigmas) else np.zeros((0, 6, 6))
        dead = np.empty_like(gt)
        dead[0] = gt[0]
        for k in range(1, len(gt)):
            dead[k] = dead[k - 1] @ self.odom_T_prev_cur[k - 1]
        self.odom_T_world_cam = dead

    def _find_revisits(self) -> list[Revisit]:
        cfg = self.config
        t = self.gt_T_world_cam[:, :3, 3]
        z = self.gt_T_world_cam[:, :3, 2]
        cos_max = math.cos(math.radians(cfg.revisit_max_heading_deg))
        out = []
        for k, near in enumerate(cKDTree(t).query_ball_point(t, cfg.revisit_radius_m)):
            j = np.asarray([j for j in near if k - j > cfg.revisit_min_gap], dtype=np.int64)
            if j.size == 0:
                continue
            j = j[z[j] @ z[k] > cos_max]
            if j.size == 0:
                continue
            # The match is the candidate whose view shares the most landmarks (then the nearest).
            d = np.linalg.norm(t[j] - t[k], axis=1)
            ids = self.observations[k].landmark_ids
            shared = np.asarray([np.intersect1d(ids, self.observations[i].landmark_ids).size for i in j])
            best = int(np.lexsort((d, -shared))[0])
            head = math.degrees(math.acos(min(1.0, float(z[j[best]] @ z[k]))))
            out.append(Revisit(int(k), int(j[best]), float(d[best]), head))
        return out

    def _observe(
        self, T_world_view: np.ndarray, rng: np.random.Generator, near: list[int] | None = None
    ) -> Observation:
        """Render the landmarks a camera at ``T_world_view`` sees, with measurement noise."""
        cfg, k = self.config, self.intrinsics
        c = T_world_view[:3, 3]
        if near is None:
            near = self._tree.query_ball_point(c, cfg.sensor_range_m, return_sorted=True)
        idx = np.asarray(near, dtype=np.int64)
        p = (self.landmarks_world[idx] - c) @ T_world_view[:3, :3]
        z = np.where(p[:, 2] > 0, p[:, 2], 1.0)
        u = k.fx * p[:, 0] / z + k.cx
        v = k.fy * p[:, 1] / z + k.cy
        seen = (p[:, 2] >= cfg.min_depth_m) & (u >= 0) & (u < k.width) & (v >= 0) & (v < k.height)
        idx, p, uv = idx[seen], p[seen], np.stack([u[seen], v[seen]], axis=1)
        rng_m = np.linalg.norm(p, axis=1)
        n = len(idx)
        sigma = cfg.point_sigma_m + cfg.point_sigma_rel * rng_m
        points = p + rng.standard_normal((n, 3)) * sigma[:, None]
        uv = uv + rng.standard_normal((n, 2)) * cfg.pixel_sigma_px
        uv = np.clip(uv, 0.0, [k.width - 1e-3, k.height - 1e-3])
        desc = self._local[idx] + rng.standard_normal((n, cfg.local_descriptor_dim)) * cfg.local_descriptor_noise
        desc /= np.linalg.norm(desc, axis=1, keepdims=True)
        g = np.exp(-rng_m / cfg.global_descriptor_decay_m) @ self._global_basis[idx] if n else np.zeros(0)
        if n == 0 or not np.linalg.norm(g) > 0:
            g = rng.standard_normal(cfg.global_descriptor_dim)
        g = g / np.linalg.norm(g)
        g = g + rng.standard_normal(cfg.global_descriptor_dim) * (cfg.global_descriptor_noise / math.sqrt(g.size))
        g /= np.linalg.norm(g)
        return Observation(
            landmark_ids=idx,
            keypoints=uv.astype(np.float32),
            descriptors=desc.astype(np.float32),
            points_cam=points.astype(np.float32),
            descriptor=g.astype(np.float32),
            T_world_view=T_world_view.copy(),
        )

    def _observe_all(self) -> list[Observation]:
        centres = self.gt_T_world_cam[:, :3, 3]
        near = self._tree.query_ball_point(centres, self.config.sensor_range_m, return_sorted=True)
        return [
            self._observe(T, self._rng(_Stream.OBSERVATION, k), list(nb))
            for k, (T, nb) in enumerate(zip(self.gt_T_world_cam, near, strict=True))
        ]

    def _small_motion(self, rng: np.random.Generator, scale: float = 1.0) -> np.ndarray:
        """A plausible wrong relative pose: a few metres, a few degrees."""
        cfg = self.config
        sig = [math.radians(cfg.false_motion_sigma_rot_deg)] * 3 + [cfg.false_motion_sigma_trans_m] * 3
        return exp_se3(rng.standard_normal(6) * sig * scale)[0]

    def _inject_false_candidates(self) -> None:
        cfg = self.config
        n_true = len(self.true_revisits)
        n_false = round(cfg.outliers / (1.0 - cfg.outliers) * n_true) if cfg.outliers > 0 else 0
        if n_false == 0:
            return
        rng = self._rng(_Stream.FALSE_SELECTION)
        t = self.gt_T_world_cam[:, :3, 3]
        tree = cKDTree(t)
        K = len(t)
        in_revisits = {r.query_id for r in self.true_revisits} | {r.match_id for r in self.true_revisits}
        # Look-alikes: not part of a true revisit (replacing its view would remove one), and a place 10-50 m
        # away, far enough back in the sequence for place recognition to propose it.
        d_lo, d_hi = cfg.lookalike_distance_m
        options: dict[int, np.ndarray] = {}
        for k, near in enumerate(tree.query_ball_point(t, d_hi)):
            if k in in_revisits:
                continue
            j = np.asarray([j for j in near if k - j > cfg.revisit_min_gap], dtype=np.int64)
            if j.size:
                j = j[np.linalg.norm(t[j] - t[k], axis=1) >= d_lo]
            if j.size:
                options[k] = np.sort(j)
        pool = np.asarray(sorted(options), dtype=np.int64)
        n_look = min(n_false // 2, len(pool))
        chosen = set(rng.choice(pool, size=n_look, replace=False).tolist()) if n_look else set()
        for k in sorted(chosen):
            js = options[k][~np.isin(options[k], list(chosen))]
            if js.size == 0:
                continue
            j = int(js[rng.integers(js.size)])
            self._make_lookalike(k, j)
        # Random pairs make up the rest (also what the look-alike pool could not hold).
        n_rand = n_false - sum(1 for c in self.false_candidates if c.kind is FalseKind.LOOKALIKE)
        pairs: set[tuple[int, int]] = set()
        attempts = 0
        while len(pairs) < n_rand and attempts < 100 * n_rand:
            attempts += 1
            k = int(rng.integers(1, K))
            js = np.flatnonzero(np.linalg.norm(t[:k] - t[k], axis=1) >= cfg.random_pair_min_distance_m)
            if js.size == 0:
                continue
            j = int(js[rng.integers(js.size)])
            pairs.add((k, j))
        for k, j in sorted(pairs):
            T = self._small_motion(self._rng(_Stream.RANDOM_PAIR, k, j))
            dist = float(np.linalg.norm(t[k] - t[j]))
            self.false_candidates.append(FalseCandidate(FalseKind.RANDOM_PAIR, k, j, T, dist))
        self.false_candidates.sort(key=lambda c: (c.query_id, c.match_id, c.kind))

    def _make_lookalike(self, k: int, j: int) -> None:
        """Replace k's observation by the view from a wrong pose near j; retry until the descriptors match."""
        cfg = self.config
        rng = self._rng(_Stream.LOOKALIKE, k)
        T_world_j = self.gt_T_world_cam[j]
        for attempt in range(20):
            T_world_fake = T_world_j @ self._small_motion(rng, scale=0.7 ** max(0, attempt - 4))
            T_k_j = inv_se3(T_world_fake) @ T_world_j
            obs = self._observe(T_world_fake, rng)
            alike = float(obs.descriptor @ self.observations[j].descriptor) >= cfg.lookalike_min_cosine
            if alike and not self.is_true_loop(k, j, T_k_j):
                break
        else:
            return
        self.observations[k] = obs
        dist = float(np.linalg.norm(self.gt_T_world_cam[k, :3, 3] - T_world_j[:3, 3]))
        self.false_candidates.append(FalseCandidate(FalseKind.LOOKALIKE, k, j, T_k_j, dist))

    # -- ground truth ----------------------------------------------------------------------------------------

    def gt_T_query_match(self, query_id: int, match_id: int) -> np.ndarray:
        """Ground-truth ``T_query_match`` (maps match-frame points into the query frame)."""
        return inv_se3(self.gt_T_world_cam[query_id]) @ self.gt_T_world_cam[match_id]

    def loop_error(self, query_id: int, match_id: int, T_query_match: np.ndarray) -> tuple[float, float]:
        """(translation error m, rotation error deg) of a measured ``T_query_match`` against ground truth."""
        E = inv_se3(self.gt_T_query_match(query_id, match_id)) @ np.asarray(T_query_match, dtype=float)
        return float(np.linalg.norm(E[:3, 3])), float(np.degrees(rotation_angle(E[:3, :3])))

    def is_true_loop(
        self,
        query_id: int,
        match_id: int,
        T_query_match: np.ndarray,
        *,
        max_trans_err_m: float | None = None,
        max_rot_err_deg: float | None = None,
    ) -> bool:
        """Whether a measured ``T_query_match = inv(T_world_query) @ T_world_match`` agrees with ground truth."""
        max_t = self.config.loop_max_trans_err_m if max_trans_err_m is None else max_trans_err_m
        max_r = self.config.loop_max_rot_err_deg if max_rot_err_deg is None else max_rot_err_deg
        e_t, e_r = self.loop_error(query_id, match_id, T_query_match)
        return e_t <= max_t and e_r <= max_r

    @property
    def odometry_drift_m(self) -> float:
        """End-point error of dead reckoning."""
        return float(np.linalg.norm(self.odom_T_world_cam[-1, :3, 3] - self.gt_T_world_cam[-1, :3, 3]))

    @property
    def path_length_m(self) -> float:
        return float(np.linalg.norm(np.diff(self.gt_T_world_cam[:, :3, 3], axis=0), axis=1).sum())

    def false_counts(self) -> dict[str, int]:
        return {kind.value: sum(1 for c in self.false_candidates if c.kind is kind) for kind in FalseKind}

    # -- messages --------------------------------------------------------------------------------------------

    def batches(
        self, robot: str = "robot", source: str | None = None, period_ns: int = 100_000_000
    ) -> list[list[InboundMessage]]:
        """Per keyframe, what the robot sends: the Keyframe, its odometry, then any random false loop from it.
        A keyframe's stamp is its frame's (``frame index x period_ns``, KITTI's 10 Hz by default), so the estimate
        scores against the trajectory file per frame by stamp (``eval ate EST 00.txt --fps 10``)."""
        cfg = self.config
        source = source or f"sim-{robot}"
        header = {"source": source, "robot": robot}
        seq = itertools.count()
        guesses = poses_from_matrices(self.odom_T_world_cam)
        odometry = poses_from_matrices(self.odom_T_prev_cur) if len(self.odom_T_prev_cur) else []
        loops: dict[int, list[FalseCandidate]] = {}
        for c in self.false_candidates:
            if c.kind is FalseKind.RANDOM_PAIR:
                loops.setdefault(c.query_id, []).append(c)
        loop_sigmas = [cfg.false_loop_sigma_rot_rad] * 3 + [cfg.false_loop_sigma_trans_m] * 3
        loop_cov = _flat_covariance(np.diag(np.square(loop_sigmas)))
        out: list[list[InboundMessage]] = []
        for k, obs in enumerate(self.observations):
            stamp = int(self.frame_indices[k]) * period_ns
            features = LocalFeatures(
                keypoints=Array.from_numpy(obs.keypoints),
                descriptors=Array.from_numpy(obs.descriptors),
                points_cam=Array.from_numpy(obs.points_cam),
                has_depth=Array.from_numpy(np.ones(len(obs.landmark_ids), dtype=np.uint8)),
            )
            batch: list[InboundMessage] = [
                Keyframe(
                    **header,
                    seq=next(seq),
                    stamp_ns=stamp,
                    id=k,
                    T_world_cam=guesses[k],
                    intrinsics=self.intrinsics,
                    descriptor=Array.from_numpy(obs.descriptor),
                    descriptor_name=DESCRIPTOR_NAME,
                    features=features,
                )
            ]
            if k > 0:
                batch.append(
                    RelativePose(
                        **header,
                        seq=next(seq),
                        stamp_ns=stamp,
                        kind=RelativeKind.ODOMETRY,
                        from_id=k - 1,
                        to_id=k,
                        T_from_to=odometry[k - 1],
                        covariance=_flat_covariance(self.odom_covariance[k - 1]),
                    )
                )
            for c in loops.get(k, []):
                T, a, b, cov = c.T_query_match, k, c.match_id, loop_cov
                if cfg.swap_loops:  # the same measurement written the other way: T^-1, Ad(T) C Ad(T)^T
                    A = adjoint(T)
                    T, a, b = inv_se3(T), c.match_id, k
                    cov = _flat_covariance(A @ np.asarray(loop_cov).reshape(6, 6) @ A.T)
                batch.append(
                    RelativePose(
                        **header,
                        seq=next(seq),
                        stamp_ns=stamp,
                        kind=RelativeKind.LOOP,
                        from_id=a,
                        to_id=b,
                        T_from_to=poses_from_matrices(T[None])[0],
                        covariance=cov,
                    )
                )
            out.append(batch)
        return out

    def summary(self) -> dict:
        """Counts a benchmark reports next to its results."""
        n = np.asarray([len(o.landmark_ids) for o in self.observations])
        n_random = self.false_counts()[FalseKind.RANDOM_PAIR.value]
        K = len(self.observations)
        return {
            "keyframes": K,
            "messages": K + max(0, K - 1) + n_random,
            "path_length_m": round(self.path_length_m, 1),
            "landmarks": len(self.landmarks_world),
            "features_per_keyframe": {"mean": round(float(n.mean()), 1), "min": int(n.min()), "max": int(n.max())},
            "true_revisits": len(self.true_revisits),
            "false_candidates": self.false_counts(),
            "outliers": self.config.outliers,
            "seed": self.config.seed,
            "odometry_drift_m": round(self.odometry_drift_m, 2),
        }


def _flat_covariance(c: np.ndarray) -> list[float]:
    return [float(v) for v in np.asarray(c, dtype=float).ravel()]
