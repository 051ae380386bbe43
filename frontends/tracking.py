"""Optical-flow tracker with a local keyframe window (paper: "Dense Bundle Adjustment Layer", DESIGN 6).

Pure logic: frames in, poses and relative-pose measurements out; no Zenoh, no files.

- Dense DIS flow from the last keyframe to each frame (grayscale, reduced resolution). A frame whose mean flow
  exceeds ``tau_flow_px`` becomes a keyframe.
- The frame's pose relative to the keyframe comes from flow correspondences on a pixel grid, lifted to 3D with the
  keyframe's depth: PnP RANSAC, then a robust Gauss-Newton refinement whose Hessian is the measurement's
  information (a dense-BA layer with depth held fixed, condensed into one relative pose per pair).
- Local window of ``window`` keyframes: each new keyframe is measured against the previous one and several
  co-visible window keyframes (mean rigid flow below ``covis_flow_px``), and the window poses are refined jointly
  in a small GTSAM problem (oldest pose anchored, Levenberg-Marquardt, Huber kernel). Chaining many 2.5 px steps
  drifts; the longer co-visible edges are what keep dense keyframes accurate.
- Keyframe-pair flow is warm-started: the new image is warped into the old keyframe by the rigid flow of the current
  estimate, and DIS (at a finer level than frame tracking) only measures the residual. Without this, DIS loses
  accuracy on the tens of pixels that separate co-visible keyframes.
- Per new keyframe the tracker emits odometry (previous -> new) and local loops (older co-visible -> new) as
  :class:`RelativeMeasurement`s with covariances from the solve (joint marginal -> relative covariance), ready for
  :class:`schema.RelativePose` (GTSAM order ``[rot, trans]``). They come out of one window solve, so they share
  information: a backend that adds all of them counts the same flow more than once.

Conventions: ``T_a_b`` maps points of frame b into frame a; cameras are OpenCV (x right, y down, z forward);
pixels use the OpenCV convention (centre of pixel u at u). Tangent vectors are GTSAM's ``[omega, v]`` with right
perturbation ``T Exp(xi)``.
"""

from __future__ import annotations

import enum
import math
from collections import deque
from dataclasses import dataclass, field

import cv2
import gtsam
import numpy as np

from factors.builders import msg_from_pose3, pose3_from_array
from frontends.flow import FlowMethod, RaftFlow, dis_flow
from msn_backend.schema import Intrinsics, PoseUpdate, RelativeKind, RelativePose


class FlowPreset(enum.Enum):
    """OpenCV DIS presets: speed against accuracy (``ultrafast`` is about 1 ms at 320x240)."""

    ULTRAFAST = cv2.DISOPTICAL_FLOW_PRESET_ULTRAFAST
    FAST = cv2.DISOPTICAL_FLOW_PRESET_FAST
    MEDIUM = cv2.DISOPTICAL_FLOW_PRESET_MEDIUM


class WindowMode(enum.Enum):
    """Whether keyframe poses are refined in a local window or only chained (the benchmark baseline)."""

    LOCAL_WINDOW = "local_window"
    """Each new keyframe is measured against co-visible window keyframes; the window is solved jointly."""
    FRAME_TO_KEYFRAME = "frame_to_keyframe"
    """Keyframe poses are the chain of previous -> new keyframe estimates (same flow and PnP); no window solve, no
    extra edges. The benchmark's baseline."""


@dataclass(frozen=True)
class TrackerConfig:
    """Tracker settings; defaults are tuned for 640x480 RGB-D at 20+ frames/s on 2 cores."""

    tau_flow_px: float = 2.5
    """A frame becomes a keyframe when its mean flow from the last keyframe exceeds this (full-resolution px)."""
    window: int = 15
    """Keyframes in the local window (``N_local``)."""
    mode: WindowMode = WindowMode.LOCAL_WINDOW
    """Local window or plain frame-to-keyframe chaining."""
    flow: FlowMethod = FlowMethod.DIS
    """Dense flow: OpenCV DIS (no weights) or RAFT from ``flow_weights`` (a local TorchScript file)."""
    flow_weights: str | None = None
    """RAFT's TorchScript weights; required for ``flow = raft``, never downloaded."""
    flow_preset: FlowPreset = FlowPreset.ULTRAFAST
    """DIS preset (patch size, iterations); the finest scale and refinement below override it."""
    flow_scale: float = 0.5
    """Flow is computed on images resized by this factor; flows and pixels are reported at full resolution."""
    track_finest_scale: int = 1
    """DIS finest pyramid level for frame-to-keyframe flow (0 = the resized image itself; 1 is 4x cheaper)."""
    edge_finest_scale: int = 0
    """DIS finest level for the window's keyframe-pair flow, which sets keyframe accuracy."""
    edge_patch_stride: int = 8
    """DIS patch stride (px at the flow resolution) of keyframe-pair flow; cost falls with its square."""
    edge_gd_iterations: int = 12
    """DIS gradient-descent iterations per patch for keyframe-pair flow."""
    variational_iterations: int = 0
    """DIS variational refinement; it smooths flow across depth edges, which hurts PnP, so it is off."""
    warm_start: bool = True
    """Start keyframe-pair flow from the rigid flow of the current window estimate: DIS then only corrects a
    small residual, which keeps long (tens of px) co-visible edges accurate."""
    ransac_sample: int = 300
    """PnP RANSAC runs on at most this many random correspondences (AP3P hypotheses); the refinement uses all."""
    grid_px: int = 12
    """Correspondences are taken every ``grid_px`` full-resolution pixels: dense flow is strongly correlated
    between neighbours, so denser sampling costs time and adds little information."""
    min_depth_m: float = 0.1
    """Depths at or below this are invalid."""
    max_depth_m: float = 8.0
    """Depths above this are ignored (far depth is noisy and constrains rotation only)."""
    ransac_px: float = 2.0
    """PnP RANSAC inlier threshold (reprojection error, px)."""
    ransac_iterations: int = 60
    """PnP RANSAC iterations; flow outliers are few, so a small number suffices."""
    min_inliers: int = 40
    """Fewer PnP inliers than this means tracking failed for that pair."""
    refine_iterations: int = 6
    """Robust Gauss-Newton iterations after RANSAC."""
    huber_px: float = 1.0
    """Huber threshold of the reprojection residuals in the refinement (px)."""
    depth_check_rel: float = 0.05
    """A correspondence whose predicted depth differs from the target's measured depth by more than this fraction
    is dropped (occlusions, flow across depth edges); uses the depth of both frames."""
    pixel_sigma_floor_px: float = 0.3
    """Lower bound of the per-pair reprojection sigma used for the information matrix."""
    information_scale: float = 0.02
    """Multiplies each pair's Gauss-Newton information: grid correspondences share flow errors, so treating them as
    independent would be overconfident. 0.02 puts the median squared Mahalanobis error of the emitted odometry
    against the living-room reference poses at the chi-square(6) median."""
    covis_flow_px: float = 60.0
    """Two keyframes are co-visible when the mean rigid flow between them (reprojection displacement from their
    relative pose and depth) is below this (full-resolution px)."""
    covis_min_overlap: float = 0.6
    """...and at least this share of the grid points reprojects inside the other image."""
    remeasure_odometry: bool = True
    """Measure the previous -> new keyframe edge again with the keyframe-pair flow (warm-started, finer) rather
    than keep the cheaper frame-tracking estimate."""
    max_edges: int = 3
    """Co-visible window keyframes, besides the previous one, that a new keyframe is measured against."""
    edge_huber: float = 3.0
    """Huber threshold (whitened units) of the window's relative-pose factors."""
    lm_iterations: int = 10
    """Levenberg-Marquardt iterations of the window solve."""
    anchor_sigma: float = 1e-4
    """Sigma (rad and m) of the prior that anchors the oldest window pose."""

    def __post_init__(self) -> None:
        if self.tau_flow_px <= 0 or self.window < 2 or not 0 < self.flow_scale <= 1 or self.grid_px < 1:
            raise ValueError(f"invalid tracker config: {self}")


# -- geometry --------------------------------------------------------------------------------------------


def _inv(T: np.ndarray) -> np.ndarray:
    Ti = np.eye(4)
    R = T[:3, :3]
    Ti[:3, :3] = R.T
    Ti[:3, 3] = -R.T @ T[:3, 3]
    return Ti


def _rigid(T: np.ndarray) -> np.ndarray:
    """``T`` with its rotation projected onto SO(3): poses that are composed again and again (a correction per
    pose update) would otherwise carry their rounding on, and it grows with every composition."""
    U, _, Vt = np.linalg.svd(T[:3, :3])
    out = np.eye(4)
    out[:3, :3] = U @ np.diag([1.0, 1.0, np.linalg.det(U @ Vt)]) @ Vt
    out[:3, 3] = T[:3, 3]
    return out


def _exp(xi: np.ndarray) -> np.ndarray:
    return gtsam.Pose3.Expmap(np.asarray(xi, dtype=float)).matrix()


UNOBSERVED_SIGMA = 10.0
"""Sigma (rad, m) of the weak priors that keep a window's marginals finite where the flow saw too little."""


def window_marginals(graph: gtsam.NonlinearFactorGraph, result: gtsam.Values, keys) -> gtsam.Marginals:
    """Marginals of the window; LM damps a rank-deficient edge (a textureless view constrains a direction
    poorly, a Huber weight can vanish), the marginals cannot, so weak priors bound the directions nothing saw."""
    try:
        return gtsam.Marginals(graph, result)
    except RuntimeError:
        regularized = gtsam.NonlinearFactorGraph(graph)
        weak = gtsam.noiseModel.Isotropic.Sigma(6, UNOBSERVED_SIGMA)
        for k in keys:
            regularized.add(gtsam.PriorFactorPose3(k, result.atPose3(k), weak))
        return gtsam.Marginals(regularized, result)


def _skew_rows(p: np.ndarray) -> np.ndarray:
    """(N, 3, 3) skew matrices [p]x."""
    z = np.zeros(len(p))
    x, y, w = p[:, 0], p[:, 1], p[:, 2]
    return np.stack([np.stack([z, -w, y], 1), np.stack([w, z, -x], 1), np.stack([-y, x, z], 1)], 1)


def relative_covariance(T_world_i: np.ndarray, T_world_j: np.ndarray, joint: np.ndarray) -> np.ndarray:
    """Covariance of ``T_i_j = T_world_i^-1 T_world_j`` from the 12x12 joint marginal of (i, j), GTSAM order.

    With right perturbations ``T_i_j Exp(d) = Exp(-xi_i) T_i_j Exp(xi_j)``, so ``d = -Ad(T_j_i) xi_i + xi_j``.
    """
    T_i_j = gtsam.Pose3(_inv(T_world_i) @ T_world_j)
    J = np.hstack([-T_i_j.inverse().AdjointMap(), np.eye(6)])
    cov = J @ joint @ J.T
    return 0.5 * (cov + cov.T)


def _sample_bilinear(img: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Bilinear samples of (H, W) or (H, W, C) ``img`` at float coordinates (clamped inside)."""
    h, w = img.shape[:2]
    x = np.clip(x, 0, w - 1.001)
    y = np.clip(y, 0, h - 1.001)
    x0, y0 = x.astype(np.int64), y.astype(np.int64)
    ax, ay = x - x0, y - y0
    if img.ndim == 3:
        ax, ay = ax[:, None], ay[:, None]
    top = img[y0, x0] * (1 - ax) + img[y0, x0 + 1] * ax
    bot = img[y0 + 1, x0] * (1 - ax) + img[y0 + 1, x0 + 1] * ax
    return top * (1 - ay) + bot * ay


def stereo_depth_m(
    left_gray: np.ndarray, right_gray: np.ndarray, fx: float, baseline_m: float, num_disparities: int = 128
) -> np.ndarray:
    """(H, W) float32 depth of a rectified stereo pair by semi-global matching (0 where invalid).

    The hook for stereo sequences: the tracker only needs a depth image per keyframe.
    """
    block = 5
    sgbm = cv2.StereoSGBM_create(
        minDisparity=0, numDisparities=num_disparities, blockSize=block, P1=8 * block * block,
        P2=32 * block * block, uniquenessRatio=10, speckleWindowSize=100, speckleRange=2,
        mode=cv2.STEREO_SGBM_MODE_SGBM_3WAY,
    )  # fmt: skip
    disparity = sgbm.compute(left_gray, right_gray).astype(np.float32) / 16.0
    depth = np.zeros_like(disparity)
    ok = disparity > 0.5
    depth[ok] = fx * baseline_m / disparity[ok]
    return depth


# -- measurements ----------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class PairMeasurement:
    """``T_src_dst`` from flow src -> dst; ``information`` is 6x6 in GTSAM order, in the tangent at T_src_dst."""

    T_src_dst: np.ndarray
    information: np.ndarray
    inliers: int
    sigma_px: float


@dataclass(frozen=True, eq=False)
class RelativeMeasurement:
    """A relative pose between two keyframes for the backend, covariance 6x6 in GTSAM order ``[rot, trans]``."""

    kind: RelativeKind
    from_id: int
    to_id: int
    T_from_to: np.ndarray
    covariance: np.ndarray

    def to_message(self, source: str, seq: int, stamp_ns: int, robot: str) -> RelativePose:
        return RelativePose(
            source=source,
            seq=seq,
            stamp_ns=stamp_ns,
            robot=robot,
            kind=self.kind,
            from_id=self.from_id,
            to_id=self.to_id,
            T_from_to=msg_from_pose3(gtsam.Pose3(self.T_from_to)),
            covariance=[float(v) for v in self.covariance.reshape(-1)],
        )


@dataclass(eq=False)
class _Keyframe:
    id: int
    frame_index: int
    stamp_ns: int
    gray: np.ndarray
    """Reduced-resolution grayscale, what DIS sees."""
    depth_m: np.ndarray
    """Full-resolution depth, for the depth check when this keyframe is a pair's target."""
    uv: np.ndarray
    """(N, 2) full-resolution pixels of the grid points with valid depth."""
    xy_small: np.ndarray
    """(N, 2) the same points in reduced-resolution coordinates, where flow is sampled."""
    X_kf: np.ndarray
    """(N, 3) grid points in this keyframe's camera frame."""
    T_world_kf: np.ndarray
    points_small: np.ndarray | None = None
    """(h*w, 3) float32 camera points at the flow resolution, made on first use (rigid-flow warm start)."""
    grid_small: np.ndarray | None = None
    valid_small: np.ndarray | None = None


@dataclass(frozen=True)
class _Edge:
    from_id: int
    to_id: int
    measurement: PairMeasurement


@dataclass(frozen=True, eq=False)
class TrackResult:
    """What one frame gives: its pose, and for a new keyframe the relative poses to send."""

    frame_index: int
    keyframe_id: int
    """The keyframe this frame is tracked against (its own id when it is a new keyframe)."""
    is_keyframe: bool
    T_kf_cam: np.ndarray
    T_world_cam: np.ndarray
    """At the time of tracking; later window solves move keyframes (see :meth:`Tracker.trajectory`)."""
    mean_flow_px: float
    inliers: int
    relatives: list[RelativeMeasurement] = field(default_factory=list)


class Tracker:
    """Frame-to-keyframe flow tracker with a local window of keyframes; feed frames in order to :meth:`track`."""

    def __init__(self, intrinsics: Intrinsics, config: TrackerConfig | None = None):
        self.cfg = config or TrackerConfig()
        self.K = intrinsics
        self.K_mat = np.array([[intrinsics.fx, 0, intrinsics.cx], [0, intrinsics.fy, intrinsics.cy], [0, 0, 1.0]])
        s = self.cfg.flow_scale
        self.small_size = (max(8, round(intrinsics.width * s)), max(8, round(intrinsics.height * s)))
        self._sx = self.small_size[0] / intrinsics.width
        self._sy = self.small_size[1] / intrinsics.height
        c = self.cfg
        if c.flow is FlowMethod.RAFT:
            self._flow_track = self._flow_edge = RaftFlow(c.flow_weights)
        else:
            self._flow_track = dis_flow(c.flow_preset.value, c.track_finest_scale, c.variational_iterations)
            self._flow_edge = dis_flow(c.flow_preset.value, c.edge_finest_scale, c.variational_iterations)
            self._flow_edge.setPatchStride(c.edge_patch_stride)
            self._flow_edge.setGradientDescentIterations(c.edge_gd_iterations)
        self._rng = np.random.default_rng(0)
        self._pixel_grid: tuple[np.ndarray, np.ndarray] | None = None
        self.window: deque[_Keyframe] = deque()
        self.edges: list[_Edge] = []
        self.T_world_kf: dict[int, np.ndarray] = {}
        """Every keyframe's latest pose (window poses move with each solve, older ones are final)."""
        self.frames: list[tuple[int, int, np.ndarray]] = []
        """(frame index, keyframe id, T_kf_cam) of every tracked frame."""
        self._next_id = 0
        self._T_kf_cam_prev = np.eye(4)

    # -- public API ------------------------------------------------------------------------------------

    def track(
        self,
        rgb: np.ndarray,
        depth_m: np.ndarray,
        frame_index: int,
        stamp_ns: int = 0,
        T_world_cam0: np.ndarray | None = None,
    ) -> TrackResult:
        """Track one RGB (H, W, 3 uint8) + depth (H, W float32 m) frame; the first frame becomes keyframe 0 at
        ``T_world_cam0`` (identity by default)."""
        gray = self._gray(rgb)
        if not self.window:
            T0 = np.eye(4) if T_world_cam0 is None else np.asarray(T_world_cam0, dtype=float)
            kf = self._make_keyframe(gray, depth_m, frame_index, stamp_ns, T0)
            self.frames.append((frame_index, kf.id, np.eye(4)))
            return TrackResult(frame_index, kf.id, True, np.eye(4), T0.copy(), 0.0, 0)
        kf = self.window[-1]
        flow = self._flow_track.calc(kf.gray, gray, None)
        mean_flow = self._mean_flow_px(flow)
        meas = self._measure(kf, flow, depth_m, self._T_kf_cam_prev)
        if meas is None:  # lost: keep the last relative pose and re-anchor on this frame
            T_kf_cam, inliers = self._T_kf_cam_prev, 0
            meas = PairMeasurement(T_kf_cam, np.eye(6) * 1e-2, 0, float("inf"))
        else:
            T_kf_cam, inliers = meas.T_src_dst, meas.inliers
        if mean_flow <= self.cfg.tau_flow_px and inliers > 0:
            self._T_kf_cam_prev = T_kf_cam
            self.frames.append((frame_index, kf.id, T_kf_cam))
            return TrackResult(frame_index, kf.id, False, T_kf_cam, kf.T_world_kf @ T_kf_cam, mean_flow, inliers)
        new = self._make_keyframe(gray, depth_m, frame_index, stamp_ns, kf.T_world_kf @ T_kf_cam)
        self.frames.append((frame_index, new.id, np.eye(4)))
        self._T_kf_cam_prev = np.eye(4)
        relatives = self._add_keyframe(kf, new, meas)
        return TrackResult(frame_index, new.id, True, np.eye(4), new.T_world_kf.copy(), mean_flow, inliers, relatives)

    def trajectory(self) -> tuple[np.ndarray, np.ndarray]:
        """(frame indices, (N, 4, 4) T_world_cam) of every tracked frame, from the latest keyframe poses."""
        idx = np.array([f for f, _, _ in self.frames])
        poses = np.stack([self.T_world_kf[k] @ T for _, k, T in self.frames]) if self.frames else np.zeros((0, 4, 4))
        return idx, poses

    def apply_pose_update(self, update: PoseUpdate) -> int:
        """Adopt the backend's corrected keyframe poses (after a loop closure); returns how many ids were known.

        Keyframes the update names take its poses; window keyframes it does not name yet (newer than the
        backend's graph) move rigidly with the newest named window keyframe, so local tracking stays continuous.
        """
        poses = update.pose_of()
        known = [i for i in poses if i in self.T_world_kf]
        T_corr = None
        for kf in self.window:  # oldest -> newest; the newest named one sets the correction
            if kf.id in poses:
                T_new = pose3_from_array(poses[kf.id]).matrix()
                T_corr = T_new @ _inv(kf.T_world_kf)
        for i in known:
            self.T_world_kf[i] = pose3_from_array(poses[i]).matrix()
        for kf in self.window:
            if kf.id in poses:
                kf.T_world_kf = self.T_world_kf[kf.id]
            elif T_corr is not None:
                self._set_pose(kf, T_corr @ kf.T_world_kf)
        return len(known)

    @property
    def keyframes(self) -> int:
        return self._next_id

    # -- internals -------------------------------------------------------------------------------------

    def _gray(self, rgb: np.ndarray) -> np.ndarray:
        g = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
        if self.small_size != (g.shape[1], g.shape[0]):
            g = cv2.resize(g, self.small_size, interpolation=cv2.INTER_AREA)
        return g

    def _mean_flow_px(self, flow: np.ndarray) -> float:
        fx = flow[..., 0] / self._sx
        fy = flow[..., 1] / self._sy
        return float(np.sqrt(fx * fx + fy * fy).mean())

    def _make_keyframe(
        self, gray: np.ndarray, depth_m: np.ndarray, frame_index: int, stamp_ns: int, T_world_kf: np.ndarray
    ) -> _Keyframe:
        g = self.cfg.grid_px
        us, vs = np.meshgrid(
            np.arange(g // 2, self.K.width, g, dtype=float), np.arange(g // 2, self.K.height, g, dtype=float)
        )
        uv = np.stack([us.ravel(), vs.ravel()], 1)
        z = depth_m[uv[:, 1].astype(int), uv[:, 0].astype(int)].astype(float)
        ok = (z > self.cfg.min_depth_m) & (z < self.cfg.max_depth_m)
        uv, z = uv[ok], z[ok]
        X = np.stack([(uv[:, 0] - self.K.cx) / self.K.fx * z, (uv[:, 1] - self.K.cy) / self.K.fy * z, z], 1)
        xy_small = np.stack([(uv[:, 0] + 0.5) * self._sx - 0.5, (uv[:, 1] + 0.5) * self._sy - 0.5], 1)
        kf = _Keyframe(self._next_id, frame_index, stamp_ns, gray, depth_m, uv, xy_small, X, T_world_kf)
        self._next_id += 1
        self.window.append(kf)
        self._set_pose(kf, T_world_kf)
        return kf

    def _set_pose(self, kf: _Keyframe, T_world_kf: np.ndarray) -> None:
        kf.T_world_kf = _rigid(T_world_kf)
        self.T_world_kf[kf.id] = kf.T_world_kf

    def _project(self, P: np.ndarray) -> np.ndarray:
        z = P[:, 2]
        return np.stack([self.K.fx * P[:, 0] / z + self.K.cx, self.K.fy * P[:, 1] / z + self.K.cy], 1)

    def _in_image(self, uv: np.ndarray) -> np.ndarray:
        return (uv[:, 0] >= 0) & (uv[:, 0] <= self.K.width - 1) & (uv[:, 1] >= 0) & (uv[:, 1] <= self.K.height - 1)

    def _measure(
        self, src: _Keyframe, flow: np.ndarray, dst_depth: np.ndarray | None, T_src_dst_guess: np.ndarray
    ) -> PairMeasurement | None:
        """``T_src_dst`` from src -> dst flow: PnP RANSAC on grid correspondences, then robust Gauss-Newton."""
        cfg = self.cfg
        f = _sample_bilinear(flow, src.xy_small[:, 0], src.xy_small[:, 1])
        uv_dst = src.uv + np.stack([f[:, 0] / self._sx, f[:, 1] / self._sy], 1)
        ok = self._in_image(uv_dst)
        X, uv_dst = src.X_kf[ok], uv_dst[ok]
        if len(X) < cfg.min_inliers:
            return None
        sel = self._rng.choice(len(X), cfg.ransac_sample, replace=False) if len(X) > cfg.ransac_sample else slice(None)
        found, rvec, tvec, inl = cv2.solvePnPRansac(
            X[sel], uv_dst[sel], self.K_mat, None, iterationsCount=cfg.ransac_iterations,
            reprojectionError=cfg.ransac_px, confidence=0.999, flags=cv2.SOLVEPNP_AP3P,
        )  # fmt: skip
        T_dst_src = _inv(T_src_dst_guess)
        if found and inl is not None and len(inl) >= 6:
            T_dst_src = np.eye(4)
            T_dst_src[:3, :3] = cv2.Rodrigues(rvec)[0]
            T_dst_src[:3, 3] = tvec.ravel()
        P = X @ T_dst_src[:3, :3].T + T_dst_src[:3, 3]
        keep = P[:, 2] > 1e-6
        keep[keep] = np.abs(self._project(P[keep]) - uv_dst[keep]).max(axis=1) <= 2 * cfg.ransac_px
        if keep.sum() < cfg.min_inliers:
            return None
        if dst_depth is not None:  # drop correspondences the target's depth contradicts (occlusion, depth edges)
            uvi = np.rint(uv_dst).astype(int)
            zm = dst_depth[uvi[:, 1], uvi[:, 0]]
            keep &= (zm <= cfg.min_depth_m) | (np.abs(P[:, 2] - zm) <= cfg.depth_check_rel * zm)
        X, uv_dst = X[keep], uv_dst[keep]
        if len(X) < cfg.min_inliers:
            return None
        return self._refine(X, uv_dst, _inv(T_dst_src))

    def _refine(self, X: np.ndarray, uv: np.ndarray, T_src_dst: np.ndarray) -> PairMeasurement | None:
        """Huber-weighted Gauss-Newton on reprojection error over ``T_src_dst`` (right perturbation); its Hessian,
        scaled by the residual variance, is the measurement's information."""
        cfg = self.cfg
        fx, fy = self.K.fx, self.K.fy
        converged = False
        for it in range(cfg.refine_iterations + 1):
            T_dst_src = _inv(T_src_dst)
            P = X @ T_dst_src[:3, :3].T + T_dst_src[:3, 3]
            front = P[:, 2] > 1e-6
            if front.sum() < cfg.min_inliers:
                return None
            P, uvf = P[front], uv[front]
            x, y, iz = P[:, 0], P[:, 1], 1.0 / P[:, 2]
            xz, yz = x * iz, y * iz
            r = np.concatenate([fx * xz + self.K.cx - uvf[:, 0], fy * yz + self.K.cy - uvf[:, 1]])
            zero = np.zeros_like(x)
            # d(u, v)/d[omega, v] of p = Exp(-xi) p0, in closed form (pinhole Jacobian times [[p]x, -I])
            Ju = np.stack([fx * xz * yz, -fx * (1 + xz * xz), fx * yz, -fx * iz, zero, fx * xz * iz], 1)
            Jv = np.stack([fy * (1 + yz * yz), -fy * xz * yz, -fy * xz, zero, -fy * iz, fy * yz * iz], 1)
            J = np.concatenate([Ju, Jv])
            a = np.abs(r)
            w = np.where(a <= cfg.huber_px, 1.0, cfg.huber_px / np.maximum(a, 1e-12))
            Jw = J * w[:, None]
            H = Jw.T @ J
            if converged or it == cfg.refine_iterations:  # H and r are at the final pose
                break
            delta = np.linalg.solve(H + 1e-9 * np.eye(6), -(Jw.T @ r))
            T_src_dst = T_src_dst @ _exp(delta)
            converged = bool(np.abs(delta).max() < 1e-5)
        sigma2 = max(float((w * r * r).sum() / max(w.sum() - 6, 1.0)), cfg.pixel_sigma_floor_px**2)
        inliers = int((np.abs(r.reshape(2, -1)).max(axis=0) <= cfg.ransac_px).sum())
        info = cfg.information_scale * H / sigma2
        return PairMeasurement(T_src_dst, 0.5 * (info + info.T), inliers, math.sqrt(sigma2))

    def _rigid_flow_field(self, src: _Keyframe, T_dst_src: np.ndarray) -> np.ndarray:
        """(h, w, 2) float32 flow at the reduced resolution that ``T_dst_src`` and src's depth induce (0 where
        depth is invalid): the warm start of a keyframe pair's flow."""
        w, h = self.small_size
        if src.points_small is None:  # once per keyframe: its points at the flow resolution, float32
            z = cv2.resize(src.depth_m, (w, h), interpolation=cv2.INTER_NEAREST_EXACT)
            xs, ys = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
            u = (xs + 0.5) / self._sx - 0.5
            v = (ys + 0.5) / self._sy - 0.5
            K = self.K
            src.points_small = np.stack([(u - K.cx) / K.fx * z, (v - K.cy) / K.fy * z, z], -1).reshape(-1, 1, 3)
            src.grid_small = np.stack([u, v], -1)
            src.valid_small = z > self.cfg.min_depth_m
        # cv2.transform, not numpy's matmul: (N, 3) @ (3, 3) goes through BLAS threads, 40x slower on busy cores
        P = cv2.transform(src.points_small, T_dst_src[:3].astype(np.float32)).reshape(h, w, 3)
        ok = src.valid_small & (P[..., 2] > 1e-3)
        z = np.where(ok, P[..., 2], 1.0)
        flow = np.empty((h, w, 2), np.float32)
        flow[..., 0] = (self.K.fx * P[..., 0] / z + self.K.cx - src.grid_small[..., 0]) * self._sx
        flow[..., 1] = (self.K.fy * P[..., 1] / z + self.K.cy - src.grid_small[..., 1]) * self._sy
        flow[~ok] = 0.0
        return flow

    def _rigid_flow(self, src: _Keyframe, dst: _Keyframe) -> tuple[float, float]:
        """(mean rigid flow px, overlap share) of src's grid points moved into dst by the current poses."""
        T_dst_src = _inv(dst.T_world_kf) @ src.T_world_kf
        X = src.X_kf[::4]
        P = X @ T_dst_src[:3, :3].T + T_dst_src[:3, 3]
        front = P[:, 2] > self.cfg.min_depth_m
        uv = self._project(P[front])
        inside = self._in_image(uv)
        if not inside.any():
            return float("inf"), 0.0
        d = np.linalg.norm(uv[inside] - src.uv[::4][front][inside], axis=1)
        return float(d.mean()), float(inside.sum() / len(X))

    def _add_keyframe(self, prev: _Keyframe, new: _Keyframe, odo: PairMeasurement) -> list[RelativeMeasurement]:
        cfg = self.cfg
        if cfg.remeasure_odometry:  # both modes, so the baseline differs from the window by the window alone
            odo = self._measure_pair(prev, new) or odo
        self.edges.append(_Edge(prev.id, new.id, odo))
        if cfg.mode is WindowMode.FRAME_TO_KEYFRAME:
            self._set_pose(new, prev.T_world_kf @ odo.T_src_dst)
            self._slide()
            cov = np.linalg.inv(odo.information)
            return [RelativeMeasurement(RelativeKind.ODOMETRY, prev.id, new.id, odo.T_src_dst, 0.5 * (cov + cov.T))]
        covisible = []
        for kf in list(self.window)[:-2]:
            flow_px, overlap = self._rigid_flow(new, kf)
            if flow_px < cfg.covis_flow_px and overlap >= cfg.covis_min_overlap:
                covisible.append(kf)
        if len(covisible) > cfg.max_edges:  # spread over the window, always keeping the oldest (longest baseline)
            pick = np.unique(np.linspace(0, len(covisible) - 1, cfg.max_edges).round().astype(int))
            covisible = [covisible[i] for i in pick]
        loops = []
        for kf in covisible:
            m = self._measure_pair(kf, new)
            if m is not None:
                self.edges.append(_Edge(kf.id, new.id, m))
                loops.append(kf.id)
        result, marginals, keys = self._solve()
        for kf in self.window:
            self._set_pose(kf, result.atPose3(keys[kf.id]).matrix())
        out = []
        for kind, i in [(RelativeKind.ODOMETRY, prev.id)] + [(RelativeKind.LOOP, i) for i in loops]:
            Ti, Tj = self.T_world_kf[i], new.T_world_kf
            joint = marginals.jointMarginalCovariance(gtsam.KeyVector([keys[i], keys[new.id]])).fullMatrix()
            out.append(RelativeMeasurement(kind, i, new.id, _inv(Ti) @ Tj, relative_covariance(Ti, Tj, joint)))
        self._slide()
        return out

    def _measure_pair(self, old: _Keyframe, new: _Keyframe) -> PairMeasurement | None:
        """``T_old_new`` from keyframe-pair flow, warm-started by the current window estimate."""
        T_old_new = _inv(old.T_world_kf) @ new.T_world_kf
        if not self.cfg.warm_start:
            return self._measure(old, self._flow_edge.calc(old.gray, new.gray, None), new.depth_m, T_old_new)
        # flow to the new image warped by the rigid flow, then the rigid flow added back
        rigid = self._rigid_flow_field(old, _inv(T_old_new))
        w, h = self.small_size
        if self._pixel_grid is None:
            self._pixel_grid = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
        xs, ys = self._pixel_grid
        warped = cv2.remap(
            new.gray, xs + rigid[..., 0], ys + rigid[..., 1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE
        )
        flow = rigid + self._flow_edge.calc(old.gray, warped, None)
        return self._measure(old, flow, new.depth_m, T_old_new)

    def _solve(self) -> tuple[gtsam.Values, gtsam.Marginals, dict[int, int]]:
        """Levenberg-Marquardt over the window poses, the oldest anchored by a tight prior."""
        cfg = self.cfg
        keys = {kf.id: gtsam.symbol("x", kf.id) for kf in self.window}
        graph = gtsam.NonlinearFactorGraph()
        values = gtsam.Values()
        for kf in self.window:
            values.insert(keys[kf.id], gtsam.Pose3(kf.T_world_kf))
        oldest = self.window[0]
        graph.add(
            gtsam.PriorFactorPose3(
                keys[oldest.id], gtsam.Pose3(oldest.T_world_kf), gtsam.noiseModel.Isotropic.Sigma(6, cfg.anchor_sigma)
            )
        )
        huber = gtsam.noiseModel.mEstimator.Huber.Create(cfg.edge_huber)
        for e in self.edges:
            noise = gtsam.noiseModel.Robust.Create(
                huber, gtsam.noiseModel.Gaussian.Information(e.measurement.information)
            )
            graph.add(
                gtsam.BetweenFactorPose3(keys[e.from_id], keys[e.to_id], gtsam.Pose3(e.measurement.T_src_dst), noise)
            )
        params = gtsam.LevenbergMarquardtParams()
        params.setMaxIterations(cfg.lm_iterations)
        result = gtsam.LevenbergMarquardtOptimizer(graph, values, params).optimize()
        return result, window_marginals(graph, result, keys.values()), keys

    def _slide(self) -> None:
        while len(self.window) > self.cfg.window:
            gone = self.window.popleft().id
            self.edges = [e for e in self.edges if e.from_id != gone and e.to_id != gone]
