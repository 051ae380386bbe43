"""ROS 2 topics into the backend, as a robot running ``rmw_zenoh`` publishes them (``shared/ROS2.md``).

Per configured robot (``ros2.inputs``):
- ``nav_msgs/msg/Odometry`` -> a keyframe whenever the base moved ``keyframe_translation_m`` or turned
  ``keyframe_rotation_deg``, and odometry between consecutive keyframes. The step's covariance is the message's pose
  covariance (ROS ``[trans, rot]`` turned into GTSAM's ``[rot, trans]``), taken as the covariance of the step since
  the previous keyframe as RTAB-Map does; where it is zero or not positive definite, the configured sigmas.
- ``geometry_msgs/msg/PoseWithCovarianceStamped`` (GNSS, a fiducial) -> a prior on the latest keyframe before the
  front-end pose nearest in stamp (within ``sync_tolerance_s``), carried there along the front-end's own motion
  (:class:`PriorMatcher`).
- colour ``sensor_msgs/msg/Image`` + depth ``Image`` + ``CameraInfo``, paired by stamp -> the RGB-D tracker
  (``frontends.replay.Replayer``), whose keyframes carry the images for the neural submaps.

The converters are pure (messages in, the backend's messages out); :class:`Ros2Inputs` subscribes on Zenoh with the
rmw_zenoh keys and subscription liveliness tokens and sends through a :class:`BackendClient` (outbox, acks), so a
backend restart loses nothing. A bridge restart neither: each robot is source ``ros2-<robot>``, and a new bridge
carries on after what the backend acknowledged, from the robot's last keyframe. Zenoh's callbacks only enqueue;
one worker per robot decodes and converts.
"""

from __future__ import annotations

import bisect
import json
import logging
import math
import queue
import threading
import time
from collections import deque
from dataclasses import dataclass

import numpy as np
import zenoh

from factors.covariance import ros_to_gtsam
from frontends.client import BackendClient
from frontends.datasets import Frame
from frontends.readers import _decode_image, _intrinsics_from_info, depth_metres
from frontends.replay import PoseSource, ReplayConfig, Replayer
from msn_backend import schema
from msn_backend.config import Ros2Config, Ros2Input
from msn_backend.geometry import matrix_from_pose, moved_enough, pose_from_matrix, rotation_from_quaternion
from msn_backend.rmw_zenoh import TYPESTORE, endpoint_token, topic_key
from msn_backend.schema import Keyframe, Pose, PosePrior, RelativeKind, RelativePose
from msn_backend.wire import Keys, get_one

log = logging.getLogger(__name__)

ODOMETRY = "nav_msgs/msg/Odometry"
POSE_COV = "geometry_msgs/msg/PoseWithCovarianceStamped"
IMAGE = "sensor_msgs/msg/Image"
CAMERA_INFO = "sensor_msgs/msg/CameraInfo"
QUEUE = 1024
"""Samples waiting for a robot's worker; beyond it new samples are dropped (counted and logged), as a KEEP_LAST
subscription of that depth would."""
MAX_WAITING = 64
"""Images, depth images or priors kept while waiting for their partner."""
MAX_POSE_SAMPLES = 8192
"""Front-end poses a late prior can still be matched to (80 s of 100 Hz odometry)."""


def stamp_ns(header) -> int:
    return int(header.stamp.sec) * 1_000_000_000 + int(header.stamp.nanosec)


def matrix_from_ros_pose(pose) -> np.ndarray:
    q = pose.orientation
    T = np.eye(4)
    T[:3, :3] = rotation_from_quaternion([q.x, q.y, q.z, q.w])
    T[:3, 3] = [pose.position.x, pose.position.y, pose.position.z]
    return T


def covariance_or(cov_ros, sigma_rot: float, sigma_trans: float) -> np.ndarray:
    """A ROS 6x6 covariance in GTSAM order, or the sigmas where it is zero, not finite or not positive definite."""
    c = np.asarray(cov_ros, dtype=float).reshape(6, 6)
    if np.all(np.isfinite(c)) and np.any(c != 0):
        c = 0.5 * (c + c.T)
        if np.linalg.eigvalsh(c)[0] > 0:
            return ros_to_gtsam(c)
    return np.diag([sigma_rot**2] * 3 + [sigma_trans**2] * 3)


@dataclass
class _Stamp:
    """Messages of one robot's input; their seq is a placeholder that ``BackendClient.send_next`` replaces."""

    source: str
    robot: str

    def __call__(self, cls: type, stamp_ns: int, **fields):
        return cls(source=self.source, seq=0, stamp_ns=stamp_ns, robot=self.robot, **fields)


class OdometryKeyframer:
    """``nav_msgs/Odometry`` samples -> keyframes (``T_world_cam``: the base in the odometry frame) and odometry."""

    def __init__(self, cfg: Ros2Input, make: _Stamp):
        self.cfg, self.make = cfg, make
        self.last: tuple[int, int, np.ndarray] | None = None
        """(keyframe id, stamp, T_odom_base) of the newest keyframe."""
        self.next_id = 0

    def step(self, stamp: int, T_odom_base: np.ndarray, cov_ros) -> list:
        c = self.cfg
        if self.last is not None:
            kf_id, _, T_last = self.last
            T_rel = np.linalg.inv(T_last) @ T_odom_base
            if not moved_enough(T_rel, c.keyframe_translation_m, c.keyframe_rotation_deg):
                return []
        new = self.next_id
        self.next_id += 1
        msgs = [self.make(Keyframe, stamp, id=new, T_world_cam=pose_from_matrix(T_odom_base))]
        if self.last is not None:
            cov = covariance_or(cov_ros, c.odometry_sigma_rot, c.odometry_sigma_trans)
            msgs.append(
                self.make(
                    RelativePose,
                    stamp,
                    kind=RelativeKind.ODOMETRY,
                    from_id=self.last[0],
                    to_id=new,
                    T_from_to=pose_from_matrix(T_rel),
                    covariance=cov.ravel().tolist(),
                )  # fmt: skip
            )
        self.last = (new, stamp, T_odom_base)
        return msgs


class PriorMatcher:
    """Priors in the map frame -> :class:`PosePrior` on a keyframe, whatever order the streams interleave in.

    The front-end's pose of every sample (odometry message or tracked frame) is kept for a while. A prior at stamp
    ``s`` waits for a sample at or past ``s``, takes the sample nearest to ``s`` (within the tolerance, else it is
    dropped and said) and goes to the latest keyframe at or before that sample, carried there along the front-end's
    own motion: ``T_world_kf = T_world_prior T_fe_sample^-1 T_fe_kf``. The prior's covariance is kept as it is
    (the few centimetres of odometry in between are not added)."""

    def __init__(self, tolerance_s: float, make: _Stamp):
        self.tol = round(tolerance_s * 1e9)
        self.make = make
        self.stamps: list[int] = []
        self.poses: list[np.ndarray] = []
        self.keyframe_of: list[int] = []
        """For each sample, the index of the latest keyframe sample at or before it (-1: none yet)."""
        self.keyframes: dict[int, tuple[int, np.ndarray]] = {}
        """(keyframe id, front-end pose) of each keyframe's sample index."""
        self.waiting: deque[tuple[int, np.ndarray, np.ndarray]] = deque(maxlen=MAX_WAITING)
        self.dropped = 0
        self._offset = 0  # samples trimmed off the front

    def prior(self, stamp: int, T_world_base: np.ndarray, cov_gtsam: np.ndarray) -> list:
        self.waiting.append((stamp, T_world_base, cov_gtsam))
        return self._decide()

    def sample(self, stamp: int, T_fe_base: np.ndarray, kf_id: int | None) -> list:
        """One front-end pose (``kf_id``: the keyframe it became, if any)."""
        if self.stamps and stamp < self.stamps[-1]:
            return []  # stamps went back (a bag restarting): keep the order the samples have
        i = self._offset + len(self.stamps)
        self.stamps.append(stamp)
        self.poses.append(T_fe_base)
        if kf_id is not None:
            self.keyframes[i] = (kf_id, T_fe_base)
        self.keyframe_of.append(i if kf_id is not None else (self.keyframe_of[-1] if self.keyframe_of else -1))
        return self._decide()

    def _decide(self) -> list:
        out = []
        while self.waiting and self.stamps and self.stamps[-1] >= self.waiting[0][0]:
            stamp, T_world_prior, cov = self.waiting.popleft()
            i = bisect.bisect_left(self.stamps, stamp)
            j = min((j for j in (i - 1, i) if 0 <= j < len(self.stamps)), key=lambda j: abs(self.stamps[j] - stamp))
            k = self.keyframe_of[j]
            if abs(self.stamps[j] - stamp) > self.tol or k < 0:
                self.dropped += 1
                log.warning("ROS 2 prior at %d ns: no pose within %.3f s (or no keyframe before it); dropped", stamp,
                            self.tol / 1e9)  # fmt: skip
                continue
            kf_id, T_fe_kf = self.keyframes[k]
            pose = pose_from_matrix(T_world_prior @ np.linalg.inv(self.poses[j]) @ T_fe_kf)
            out.append(self.make(PosePrior, stamp, id=kf_id, T_world_cam=pose, covariance=cov.ravel().tolist()))
        if len(self.stamps) > 2 * MAX_POSE_SAMPLES:
            cut = len(self.stamps) - MAX_POSE_SAMPLES
            del self.stamps[:cut], self.poses[:cut], self.keyframe_of[:cut]
            self._offset += cut
            keep = set(self.keyframe_of)
            self.keyframes = {i: v for i, v in self.keyframes.items() if i in keep}
        return out


class CameraSync:
    """Colour, depth and CameraInfo -> :class:`Frame` where a colour and a depth image lie within the tolerance."""

    def __init__(self, tolerance_s: float):
        self.tol = round(tolerance_s * 1e9)
        self.info = None
        self.colour: deque[tuple[int, object]] = deque(maxlen=MAX_WAITING)
        self.depth: deque[tuple[int, object]] = deque(maxlen=MAX_WAITING)
        self.index = 0
        self.dropped = 0

    def camera_info(self, msg) -> list[Frame]:
        self.info = _intrinsics_from_info(msg)
        return self._pair()

    def add(self, is_depth: bool, stamp: int, msg) -> list[Frame]:
        (self.depth if is_depth else self.colour).append((stamp, msg))
        return self._pair()

    def _pair(self) -> list[Frame]:
        out = []
        while self.colour and self.depth and self.info is not None:
            (sc, c), (sd, d) = self.colour[0], self.depth[0]
            if abs(sc - sd) <= self.tol:
                self.colour.popleft()
                self.depth.popleft()
                out.append(self._frame(sc, c, d))
            elif sc < sd:
                self.colour.popleft()  # its depth never came
                self.dropped += 1
            else:
                self.depth.popleft()
        return out

    def _frame(self, stamp: int, colour, depth) -> Frame:
        k, distortion = self.info
        rgb = _decode_image(colour, IMAGE, f"ROS image at {stamp} ns")
        where = f"ROS depth image at {stamp} ns"
        d = depth_metres(_decode_image(depth, IMAGE, where), where)
        self.index += 1
        return Frame(self.index - 1, rgb, d, None, k, stamp, None, distortion=distortion)


class RobotInput:
    """One robot's topics: a worker thread turns their samples into messages for its client (see the module doc)."""

    def __init__(self, cfg: Ros2Config, inp: Ros2Input, client: BackendClient, resume: dict | None = None):
        """``resume``: the backend's record of the robot's last keyframe (``last_keyframe``, ``stamp_ns``,
        ``T_world_cam``), after which odometry carries on (a restarted bridge)."""
        self.cfg, self.inp, self.client = cfg, inp, client
        make = _Stamp(client.source, inp.robot)
        self.odometry = OdometryKeyframer(inp, make)
        self.priors = PriorMatcher(inp.sync_tolerance_s, make)
        if resume is not None:
            row = resume["T_world_cam"]
            T = matrix_from_pose(Pose(t=row[:3], q=row[3:7]))
            kf_id, stamp = int(resume["last_keyframe"]), int(resume["stamp_ns"])
            self.odometry.next_id, self.odometry.last = kf_id + 1, (kf_id, stamp, T)
            self.priors.sample(stamp, T, kf_id)
        self.camera = CameraSync(inp.sync_tolerance_s)
        self.replayer = Replayer(ReplayConfig(robot=inp.robot, source=client.source, poses=PoseSource.TRACK))
        self.queue: queue.Queue = queue.Queue(QUEUE)
        self.stats = {"received": 0, "dropped": 0, "refused": 0, "keyframes": 0, "priors": 0, "messages": 0}
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=f"msn-ros2-in-{inp.robot}", daemon=True)
        self._thread.start()

    def topics(self) -> list[tuple[str, str, str]]:
        """(topic, ROS type, role) of every stream this input takes."""
        i = self.inp
        spec = [(i.odometry, ODOMETRY, "odometry"), (i.prior, POSE_COV, "prior"), (i.image, IMAGE, "image"),
                (i.depth_image, IMAGE, "depth"), (i.camera_info, CAMERA_INFO, "camera_info")]  # fmt: skip
        return [(t, m, r) for t, m, r in spec if t]

    def offer(self, role: str, raw: bytes) -> None:
        """From Zenoh's callback: only enqueue."""
        self.stats["received"] += 1
        try:
            self.queue.put_nowait((role, raw))
        except queue.Full:
            self.stats["dropped"] += 1
            if self.stats["dropped"] in (1, 10, 100) or self.stats["dropped"] % 1000 == 0:
                log.warning("ROS 2 input of %s: %d samples dropped (the worker is behind)", self.inp.robot,
                            self.stats["dropped"])  # fmt: skip

    def handle(self, role: str, raw: bytes) -> list:
        """The backend's messages for one sample (pure but for the tracker's state)."""
        msgtype = {"odometry": ODOMETRY, "prior": POSE_COV, "camera_info": CAMERA_INFO}.get(role, IMAGE)
        msg = TYPESTORE.deserialize_cdr(raw, msgtype)
        if role == "camera_info":
            return self._track(self.camera.camera_info(msg))
        if role == "prior":
            p = msg.pose
            cov = covariance_or(p.covariance, math.inf, math.inf)
            if not np.all(np.isfinite(cov)):
                raise ValueError("a prior's covariance must be positive definite")
            out = self.priors.prior(stamp_ns(msg.header), matrix_from_ros_pose(p.pose), cov)
            self.stats["priors"] += len(out)
            return out
        if role == "odometry":
            stamp = stamp_ns(msg.header)
            T = matrix_from_ros_pose(msg.pose.pose)
            out = self.odometry.step(stamp, T, msg.pose.covariance)
            return out + self._sampled(stamp, T, out)
        return self._track(self.camera.add(role == "depth", stamp_ns(msg.header), msg))

    def _track(self, frames: list[Frame]) -> list:
        out = []
        for frame in frames:
            msgs, T = self.replayer.step(frame, lambda: 0)
            out += msgs + self._sampled(frame.stamp_ns, T, msgs)
        return out

    def _sampled(self, stamp: int, T: np.ndarray, msgs: list) -> list:
        kf = next((m.id for m in msgs if isinstance(m, Keyframe)), None)
        self.stats["keyframes"] += kf is not None
        out = self.priors.sample(stamp, T, kf)
        self.stats["priors"] += len(out)
        return out

    def _run(self) -> None:
        while not self._stop.is_set() or not self.queue.empty():
            try:
                role, raw = self.queue.get(timeout=0.1)
            except queue.Empty:
                continue
            try:
                self._send(role, self.handle(role, raw))
            except Exception as exc:  # noqa: BLE001 - one bad sample is refused, the input goes on
                self.stats["refused"] += 1
                log.warning("ROS 2 %s sample of %s refused: %s: %s", role, self.inp.robot, type(exc).__name__, exc)
            finally:
                self.queue.task_done()

    def _send(self, role: str, msgs: list) -> None:
        for m in msgs:
            try:
                self.client.send_next(m)
            except schema.SchemaError as exc:
                self.stats["refused"] += 1
                log.warning("ROS 2 %s of %s: %s not sent: %s", role, self.inp.robot, type(m).__name__, exc)
                continue
            self.stats["messages"] += 1

    def drain(self) -> None:
        """Wait until every queued sample is handled (tests, shutdown)."""
        self.queue.join()

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=30)


def check_input(inp: Ros2Input, where: str) -> None:
    """A configured input that cannot work is refused before anything connects, with what to change."""
    if not schema._NAME_RE.fullmatch(inp.robot):
        raise ValueError(f"{where}: robot names are [A-Za-z0-9_-]+, got {inp.robot!r}")
    camera = [inp.image, inp.depth_image, inp.camera_info]
    if any(camera) and not all(camera):
        raise ValueError(f"{where} ({inp.robot}): the RGB-D tracker needs image, depth_image and camera_info")
    if inp.odometry and inp.image:
        raise ValueError(f"{where} ({inp.robot}): odometry and images both make keyframes; give them two robots")
    if not (inp.odometry or inp.image):
        raise ValueError(f"{where} ({inp.robot}): nothing makes keyframes; give odometry or image topics")
    for name in ("odometry", "prior", "image", "depth_image", "camera_info"):
        topic = getattr(inp, name)
        if topic and not topic.startswith("/"):
            raise ValueError(f"{where}.{name}: a fully qualified topic starts with '/', got {topic!r}")


def backend_state(session: zenoh.Session, prefix: str, wait_s: float = 120.0) -> dict:
    """The backend's state (what it acknowledged per source, each robot's last keyframe). A backend still
    replaying its journal (``serve --resume``) answers once it is done, so this asks again for up to ``wait_s``;
    with no answer by then every robot starts fresh (said)."""
    deadline, said = time.monotonic() + wait_s, False
    while True:
        try:
            return json.loads(get_one(session, Keys(prefix).state, timeout_s=5.0))
        except RuntimeError as exc:
            if time.monotonic() >= deadline:
                log.warning("ROS 2 inputs: no backend state (%s); every robot starts at keyframe 0", exc)
                return {}
            if not said:
                log.info("ROS 2 inputs: waiting for the backend's state (a resume may still be replaying)")
                said = True
            time.sleep(0.5)


class Ros2Inputs:
    """Subscribes to every ``ros2.inputs`` topic the rmw_zenoh way and feeds each robot's :class:`RobotInput`."""

    def __init__(self, session: zenoh.Session, cfg: Ros2Config, connect: list[str], *, prefix: str = "msn",
                 entity: object = None, identity=None):  # fmt: skip
        """``entity``: a callable giving the next entity id of the bridge's node (its liveliness tokens)."""
        self.session, self.cfg = session, cfg
        self.robots: list[RobotInput] = []
        self._subs, self._tokens = [], []
        zid = str(session.info.zid())
        counter = iter(range(1000, 1 << 30))
        next_entity = entity or (lambda: next(counter))
        for n, inp in enumerate(cfg.inputs):
            check_input(inp, f"ros2.inputs[{n}]")
        state = backend_state(session, prefix)
        for inp in cfg.inputs:
            # One source per robot, kept across bridge restarts: a robot's keyframes come from one source, and a
            # restarted bridge carries on after what the backend acknowledged, from the robot's last keyframe.
            source = f"ros2-{inp.robot}"
            last = state.get("robots", {}).get(inp.robot)
            if last is not None and inp.image:
                raise ValueError(
                    f"robot {inp.robot} already has keyframes in this session (up to {last['last_keyframe']}): a new "
                    "tracker cannot carry on a camera robot's chain; give the input another robot name"
                )
            first_seq = int(state.get("acked", {}).get(source, -1)) + 1
            client = BackendClient(connect, robot=inp.robot, source=source, prefix=prefix, first_seq=first_seq,
                                   identity=identity)  # fmt: skip
            robot = RobotInput(cfg, inp, client, resume=last)
            self.robots.append(robot)
            for topic, msgtype, role in robot.topics():
                key = topic_key(cfg.domain, topic, msgtype)
                self._subs.append(
                    session.declare_subscriber(key, lambda s, r=robot, ro=role: r.offer(ro, s.payload.to_bytes()))
                )
                token = endpoint_token(cfg.domain, zid, 0, next_entity(), cfg.namespace, cfg.node, topic, msgtype,
                                       cfg.depth, "MS")  # fmt: skip
                self._tokens.append(session.liveliness().declare_token(token))
                log.info("ROS 2 in: %s (%s) -> robot %s %s", topic, msgtype, inp.robot, role)

    def close(self, ack_timeout_s: float = 30.0) -> bool:
        for s in self._subs:
            s.undeclare()
        for t in self._tokens:
            t.undeclare()
        acked = True
        for r in self.robots:
            r.close()
            acked &= r.client.wait_acked(timeout=ack_timeout_s)
            r.client.close()
        return acked
