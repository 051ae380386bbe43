"""``msn-frontend replay``: play a recorded sequence into a running backend as a robot would.

Frames come from any reader (``frontends.readers.open_dataset``). With ``--poses track`` the optical-flow tracker
picks keyframes and measures odometry and local loops from the images; with ``--poses reference`` the dataset's
own poses are the odometry (a keyframe whenever the camera moved enough), for mapping with known poses. Every
keyframe carries its images (and, if asked, a place-recognition descriptor and local features); every message
goes through the client's outbox, so a backend restart loses nothing.
"""

from __future__ import annotations

import enum
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from frontends.client import BackendClient
from frontends.datasets import Frame, keyframe_from_frame
from frontends.stereo import with_stereo_depth
from frontends.tracking import Tracker, TrackerConfig
from msn_backend.geometry import moved_enough, pose_from_matrix
from msn_backend.schema import PoseUpdate, RelativeKind, RelativePose


class PoseSource(enum.StrEnum):
    TRACK = "track"
    """The optical-flow tracker (keyframes at ``tau_flow``, local window, covariances from its solve)."""
    REFERENCE = "reference"
    """The dataset's poses as odometry (keyframes every ``min_translation_m`` / ``min_rotation_deg``)."""


@dataclass(frozen=True)
class ReplayConfig:
    robot: str = "robot"
    source: str = "replay"
    poses: PoseSource = PoseSource.TRACK
    tracker: TrackerConfig = field(default_factory=TrackerConfig)
    min_translation_m: float = 0.05
    """Reference poses: a new keyframe after this much translation ..."""
    min_rotation_deg: float = 5.0
    """... or this much rotation since the last keyframe."""
    reference_sigma: tuple[float, float] = (1e-3, 1e-3)
    """Reference poses: odometry sigmas (rad, m)."""
    descriptor: str = ""
    """Registered global descriptor for place recognition ('' sends none)."""
    weights: str | None = None
    rate_hz: float = 0.0
    """Frames per second to play at (0: as fast as tracking goes)."""


@dataclass
class ReplaySummary:
    frames: int = 0
    keyframes: int = 0
    messages: int = 0
    total_s: float = 0.0
    all_acked: bool = False
    pose_updates: int = 0
    frame_indices: list[int] = field(default_factory=list)
    keyframe_frames: list[int] = field(default_factory=list)
    """Frame indices that became keyframes (the others are views no submap trained on)."""
    T_world_cam: list[np.ndarray] = field(default_factory=list)
    """The front-end's pose of every frame (tracked, or the reference)."""

    def to_json(self) -> dict:
        return {
            "frames": self.frames,
            "keyframes": self.keyframes,
            "messages": self.messages,
            "total_s": self.total_s,
            "frames_per_s": self.frames / self.total_s if self.total_s else 0.0,
            "all_acked": self.all_acked,
            "pose_updates": self.pose_updates,
        }


Progress = Callable[[int, int, int], None]
"""(frames done, frames total, keyframes)."""


class Replayer:
    """Turns frames into keyframes and relative poses (no transport: :func:`replay` sends them)."""

    def __init__(self, cfg: ReplayConfig):
        self.cfg = cfg
        self.tracker: Tracker | None = None  # made on the first frame (a stereo pair's is the rectified camera)
        self._last_kf: tuple[int, np.ndarray] | None = None  # reference mode: (keyframe id, T_world_cam)
        self.extractor = None
        if cfg.descriptor:
            from frontends.descriptors import make_descriptor

            options = {"weights": cfg.weights} if cfg.weights else {}
            self.extractor = make_descriptor(cfg.descriptor, **options)

    def step(self, frame: Frame, seq: Callable[[], int]) -> tuple[list, np.ndarray]:
        """Messages for one frame (a keyframe and its relative poses, or nothing) and the frame's pose."""
        c = self.cfg
        if c.poses is PoseSource.TRACK:
            if frame.depth_m is None and frame.right is not None:
                frame = with_stereo_depth(frame)  # StereoSGBM (after rectification where the pair needs it)
            if frame.depth_m is None:
                raise ValueError(f"frame {frame.index}: the RGB-D tracker needs depth (use --poses reference)")
            if self.tracker is None:
                self.tracker = Tracker(frame.intrinsics, c.tracker)
            first = not self.tracker.window
            res = self.tracker.track(
                frame.rgb, frame.depth_m, frame.index, frame.stamp_ns, frame.T_world_cam if first else None
            )
            if not res.is_keyframe:
                return [], res.T_world_cam
            msgs = [self._keyframe(frame, res.keyframe_id, res.T_world_cam, seq())]
            msgs += [r.to_message(c.source, seq(), frame.stamp_ns, c.robot) for r in res.relatives]
            return msgs, res.T_world_cam
        if frame.T_world_cam is None:
            raise ValueError(f"frame {frame.index} has no reference pose (use --poses track)")
        T = frame.T_world_cam
        if self._last_kf is not None:
            kf_id, T_last = self._last_kf
            T_rel = np.linalg.inv(T_last) @ T
            if not moved_enough(T_rel, c.min_translation_m, c.min_rotation_deg):
                return [], T
        new_id = 0 if self._last_kf is None else self._last_kf[0] + 1
        msgs = [self._keyframe(frame, new_id, T, seq())]
        if self._last_kf is not None:
            sr, st = c.reference_sigma
            cov = np.diag([sr**2] * 3 + [st**2] * 3)
            msgs.append(
                RelativePose(
                    source=c.source,
                    seq=seq(),
                    stamp_ns=frame.stamp_ns,
                    robot=c.robot,
                    kind=RelativeKind.ODOMETRY,
                    from_id=self._last_kf[0],
                    to_id=new_id,
                    T_from_to=pose_from_matrix(T_rel),
                    covariance=cov.ravel().tolist(),
                )
            )
        self._last_kf = (new_id, T)
        return msgs, T

    def _keyframe(self, frame: Frame, kf_id: int, T_world_cam: np.ndarray, seq: int):
        import dataclasses

        c = self.cfg
        msg = keyframe_from_frame(dataclasses.replace(frame, T_world_cam=T_world_cam), c.robot, c.source, seq, kf_id)
        if self.extractor is not None:
            from frontends.descriptors import describe_keyframe

            msg = describe_keyframe(msg, frame, self.extractor)
        return msg

    def on_pose_update(self, update: PoseUpdate) -> None:
        if self.tracker is not None:
            self.tracker.apply_pose_update(update)


def replay(
    frames, connect: list[str], cfg: ReplayConfig, *, progress: Progress | None = None, ack_timeout_s: float = 120.0
) -> ReplaySummary:
    """Play ``frames`` (a sequence of :class:`Frame`) into the backend at ``connect``; waits for every ack (giving
    up after ``ack_timeout_s`` without a new one)."""
    summary = ReplaySummary()
    if len(frames) == 0:
        raise ValueError("no frames to replay")
    replayer = Replayer(cfg)
    updates: list[PoseUpdate] = []
    with BackendClient(connect, robot=cfg.robot, source=cfg.source, on_pose_update=updates.append) as client:
        if not client.wait_backend(10.0):
            raise RuntimeError(f"no backend answered on {connect} within 10 s (is msn-backend serve running?)")
        counter = iter(range(1 << 62))
        t0 = time.perf_counter()
        try:
            _play(frames, replayer, client, cfg, counter, summary, updates, progress, t0)
        except KeyboardInterrupt:
            print(f"interrupted after {summary.frames} of {len(frames)} frames ({summary.keyframes} keyframes); the "
                  f"backend acknowledged up to seq {client.acked}, {client.pending} unacknowledged",
                  file=sys.stderr)  # fmt: skip
            raise
        summary.all_acked = client.wait_acked(timeout=ack_timeout_s, stalled=True)
        summary.total_s = time.perf_counter() - t0
    return summary


def _play(frames, replayer: Replayer, client: BackendClient, cfg: ReplayConfig, counter, summary: ReplaySummary,
          updates: list, progress: Progress | None, t0: float) -> None:  # fmt: skip
    """Every frame through the replayer to the client, paced by ``cfg.rate_hz``."""
    for n, frame in enumerate(frames):
        while updates:  # the backend's corrections (loop closures) reach the tracker between frames
            replayer.on_pose_update(updates.pop(0))
            summary.pose_updates += 1
        msgs, T = replayer.step(frame, lambda: next(counter))
        for m in msgs:
            client.send(m)
        summary.messages += len(msgs)
        summary.keyframes += bool(msgs)
        if msgs:
            summary.keyframe_frames.append(frame.index)
        summary.frames += 1
        summary.frame_indices.append(frame.index)
        summary.T_world_cam.append(T)
        if progress is not None:
            progress(n + 1, len(frames), summary.keyframes)
        if cfg.rate_hz > 0:
            time.sleep(max(0.0, t0 + (n + 1) / cfg.rate_hz - time.perf_counter()))
