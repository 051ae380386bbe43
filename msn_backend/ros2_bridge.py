"""The backend's outputs as ROS 2 topics, on Zenoh the way ``rmw_zenoh`` (Jazzy) puts them (``shared/ROS2.md``).

A Zenoh client of the backend's router. It follows the backend's ``PoseUpdate`` and the front-ends' keyframes, and
publishes per robot ``R``, under the namespace (default ``/msn``):
- ``<ns>/R/path`` ``nav_msgs/msg/Path``: the optimized keyframe trajectory, again when it moves (at most every
  ``path_period_s``, and always its last state);
- ``<ns>/R/pose`` ``geometry_msgs/msg/PoseStamped``: the newest keyframe;
- ``/tf`` ``tf2_msgs/msg/TFMessage``: ``map -> R/odom``, the correction between the front-end's own pose and the
  optimized one (REP 105: odometry stays continuous, the backend moves ``odom`` in ``map``).

Each sample is CDR (``rosbags``, Jazzy typestore) on ``<domain>/<topic>/<dds type>/<RIHS01 hash>`` with the 33-byte
attachment, and the node and each publisher hold liveliness tokens, so ``ros2 topic list`` and ``ros2 topic echo``
see them. What comes in from ROS (odometry, priors, images) is not bridged yet.
"""

from __future__ import annotations

import hashlib
import logging
import struct
import threading
import time
from dataclasses import dataclass, field

import numpy as np
import zenoh
from rosbags.typesys import Stores, get_typestore

from factors.builders import pose3_from_array
from msn_backend import schema
from msn_backend.schema import Keyframe, PoseUpdate
from msn_backend.wire import Keys

log = logging.getLogger(__name__)

TYPESTORE = get_typestore(Stores.ROS2_JAZZY)
T = TYPESTORE.types
PATH, POSE, TF = "nav_msgs/msg/Path", "geometry_msgs/msg/PoseStamped", "tf2_msgs/msg/TFMessage"
LIVELINESS = "@ros2_lv"


# -- the contract, as pure functions ----------------------------------------------------------------------


def dds_type(msgtype: str) -> str:
    """``geometry_msgs/msg/PoseStamped`` -> ``geometry_msgs::msg::dds_::PoseStamped_``."""
    pkg, kind, name = msgtype.split("/")
    return f"{pkg}::{kind}::dds_::{name}_"


def type_hash(msgtype: str) -> str:
    return TYPESTORE.hash_rihs01(msgtype)


def topic_key(domain: int, topic: str, msgtype: str) -> str:
    return f"{domain}/{topic.strip('/')}/{dds_type(msgtype)}/{type_hash(msgtype)}"


def mangle(name: str) -> str:
    """A name inside a liveliness key: ``/`` written ``%``, an empty name ``%``."""
    return name.replace("/", "%") if name else "%"


def qos(depth: int) -> str:
    """rmw_zenoh's QoS string with every component at its default except the depth (default 42: left empty)."""
    return f"::,{'' if depth == 42 else depth}:,:,:,,"


def attachment(seq: int, stamp_ns: int, gid: bytes) -> bytes:
    if len(gid) != 16:
        raise ValueError("a GID is 16 bytes")
    return struct.pack("<qqB", seq, stamp_ns, 16) + gid


def node_token(domain: int, zid: str, nid: int, namespace: str, node: str, enclave: str = "") -> str:
    return f"{LIVELINESS}/{domain}/{zid}/{nid}/{nid}/NN/{mangle(enclave)}/{mangle(namespace)}/{mangle(node)}"


def publisher_token(
    domain: int, zid: str, nid: int, eid: int, namespace: str, node: str, topic: str, msgtype: str, depth: int,
    enclave: str = "",
) -> str:  # fmt: skip
    return (
        f"{LIVELINESS}/{domain}/{zid}/{nid}/{eid}/MP/{mangle(enclave)}/{mangle(namespace)}/{mangle(node)}/"
        f"{mangle(topic)}/{dds_type(msgtype)}/{type_hash(msgtype)}/{qos(depth)}"
    )


# -- messages ----------------------------------------------------------------------------------------------


def ros_time(ns: int):
    return T["builtin_interfaces/msg/Time"](sec=int(ns // 1_000_000_000), nanosec=int(ns % 1_000_000_000))


def ros_header(ns: int, frame: str):
    return T["std_msgs/msg/Header"](stamp=ros_time(ns), frame_id=frame)


def ros_pose(row: np.ndarray):
    p = T["geometry_msgs/msg/Point"](x=float(row[0]), y=float(row[1]), z=float(row[2]))
    q = T["geometry_msgs/msg/Quaternion"](x=float(row[3]), y=float(row[4]), z=float(row[5]), w=float(row[6]))
    return T["geometry_msgs/msg/Pose"](position=p, orientation=q)


def pose_row(T_a_b) -> np.ndarray:
    q, t = T_a_b.rotation().toQuaternion(), T_a_b.translation()
    return np.array([t[0], t[1], t[2], q.x(), q.y(), q.z(), q.w()])


def path_msg(stamps_ns: list[int], rows: list[np.ndarray], frame: str = "map"):
    poses = [T[POSE](header=ros_header(ns, frame), pose=ros_pose(r)) for ns, r in zip(stamps_ns, rows, strict=True)]
    return T[PATH](header=ros_header(stamps_ns[-1] if stamps_ns else 0, frame), poses=poses)


def transform_msg(stamp_ns: int, parent: str, child: str, row: np.ndarray):
    """``geometry_msgs/msg/TransformStamped`` of ``T_parent_child`` given as [x y z qx qy qz qw]."""
    tr = T["geometry_msgs/msg/Vector3"](x=float(row[0]), y=float(row[1]), z=float(row[2]))
    q = T["geometry_msgs/msg/Quaternion"](x=float(row[3]), y=float(row[4]), z=float(row[5]), w=float(row[6]))
    return T["geometry_msgs/msg/TransformStamped"](
        header=ros_header(stamp_ns, parent),
        child_frame_id=child,
        transform=T["geometry_msgs/msg/Transform"](translation=tr, rotation=q),
    )


def map_odom_transform(stamp_ns: int, robot: str, T_map_base: np.ndarray, T_odom_base: np.ndarray):
    """``map -> robot/odom`` such that it composed with the front-end's ``odom -> base`` is the optimized pose."""
    T_map_odom = pose3_from_array(T_map_base).compose(pose3_from_array(T_odom_base).inverse())
    return transform_msg(stamp_ns, "map", f"{robot}/odom", pose_row(T_map_odom))


def map_odom_msg(stamp_ns: int, robot: str, T_map_base: np.ndarray, T_odom_base: np.ndarray):
    """:func:`map_odom_transform` as the ``tf2_msgs/msg/TFMessage`` that ``/tf`` carries."""
    return T[TF](transforms=[map_odom_transform(stamp_ns, robot, T_map_base, T_odom_base)])


# -- the bridge --------------------------------------------------------------------------------------------


@dataclass
class _Robot:
    poses: dict[int, np.ndarray] = field(default_factory=dict)
    stamps: dict[int, int] = field(default_factory=dict)
    odom: dict[int, np.ndarray] = field(default_factory=dict)
    """The front-end's own pose of each keyframe (its ``T_world_cam``): the ``odom`` frame's."""


class _Publisher:
    def __init__(self, bridge: Ros2Bridge, topic: str, msgtype: str):
        b = bridge
        self.msgtype = msgtype
        self.key = topic_key(b.domain, topic, msgtype)
        eid = b.next_entity()
        token = publisher_token(b.domain, b.zid, b.nid, eid, b.namespace, b.node, topic, msgtype, b.depth)
        self.gid = hashlib.blake2b(token.encode(), digest_size=16).digest()
        self._token = b.session.liveliness().declare_token(token)
        self._pub = b.session.declare_publisher(self.key)
        self._seq = 0

    def put(self, msg, stamp_ns: int | None = None) -> None:
        self._seq += 1
        att = attachment(self._seq, time.time_ns() if stamp_ns is None else stamp_ns, self.gid)
        self._pub.put(bytes(TYPESTORE.serialize_cdr(msg, self.msgtype)), attachment=att)

    def close(self) -> None:
        self._pub.undeclare()
        self._token.undeclare()


class Ros2Bridge:
    """Follows the backend on ``session`` and publishes its outputs as ROS 2 topics (see the module doc)."""

    def __init__(
        self,
        session: zenoh.Session,
        *,
        prefix: str = "msn",
        domain: int = 0,
        namespace: str = "/msn",
        node: str = "msn_backend",
        depth: int = 10,
        path_period_s: float = 0.2,
    ):
        """``path_period_s``: a robot's ``Path`` goes out at most this often (the newest state, also after the
        last update): it holds the whole trajectory, and sent on every update it doubled the backend's closed-loop
        p50 on sphere2500. Poses and TF go out at once."""
        self.session, self.domain, self.namespace, self.node, self.depth = session, domain, namespace, node, depth
        self.path_period_s = path_period_s
        self._dirty: set[str] = set()
        self._last_path: dict[str, float] = {}
        self.zid = str(session.info.zid())
        self.nid = 0
        self._eid = 0
        self._lock = threading.Lock()
        self._pub_lock = threading.Lock()
        self._robots: dict[str, _Robot] = {}
        self._pubs: dict[tuple[str, str], _Publisher] = {}
        self._node_token = session.liveliness().declare_token(node_token(domain, self.zid, self.nid, namespace, node))
        keys = Keys(prefix)
        self._subs = [
            session.declare_subscriber(keys.out_all("poses"), self._on_poses),
            session.declare_subscriber(keys.inbound_kind_all("keyframe"), self._on_keyframe),
        ]
        self.published = 0
        self._stop = threading.Event()
        self._paths = threading.Thread(target=self._path_loop, name="msn-ros2-paths", daemon=True)
        self._paths.start()

    def next_entity(self) -> int:
        self._eid += 1
        return self._eid

    def _publisher(self, topic: str, msgtype: str) -> _Publisher:
        with self._pub_lock:  # Zenoh's callback thread and the path thread both make publishers
            pub = self._pubs.get((topic, msgtype))
            if pub is None:
                pub = self._pubs[(topic, msgtype)] = _Publisher(self, topic, msgtype)
            return pub

    def _topic(self, robot: str, name: str) -> str:
        return f"{self.namespace.rstrip('/')}/{robot}/{name}"

    def _on_keyframe(self, sample: zenoh.Sample) -> None:
        try:
            kf = schema.decode(sample.payload.to_bytes(), Keyframe)
        except schema.SchemaError:
            return  # the backend refuses it with a reason; the bridge has nothing to show for it
        with self._lock:
            r = self._robots.setdefault(kf.robot, _Robot())
            r.stamps[kf.id] = kf.stamp_ns
            r.odom[kf.id] = np.array([*kf.T_world_cam.t, *kf.T_world_cam.q])

    def _on_poses(self, sample: zenoh.Sample) -> None:
        try:
            update = schema.decode(sample.payload.to_bytes(), PoseUpdate)
            self.publish(update)
        except Exception:  # noqa: BLE001 - one bad sample must not stop the bridge
            log.exception("ROS 2 bridge: could not publish a pose update")

    def _trajectory(self, robot: str) -> tuple[list[int], list[np.ndarray], np.ndarray | None]:
        """(stamps, rows, the newest keyframe's front-end pose) by stamp; call with the lock held."""
        r = self._robots[robot]
        ids = sorted(r.poses, key=lambda i: (r.stamps.get(i, 0), i))
        return [r.stamps.get(i, 0) for i in ids], [r.poses[i] for i in ids], r.odom.get(ids[-1])

    def publish(self, update: PoseUpdate) -> None:
        robot = update.robot
        with self._lock:
            self._robots.setdefault(robot, _Robot()).poses.update(update.pose_of())
            stamps, rows, odom = self._trajectory(robot)
            self._dirty.add(robot)
        stamped = T[POSE](header=ros_header(stamps[-1], "map"), pose=ros_pose(rows[-1]))
        self._publisher(self._topic(robot, "pose"), POSE).put(stamped, stamps[-1] or None)
        if odom is not None:
            self._publisher("/tf", TF).put(map_odom_msg(stamps[-1], robot, rows[-1], odom), stamps[-1] or None)
        self.published += 1

    def publish_paths(self, force: bool = False) -> None:
        """The ``Path`` of every robot that moved, where its period has passed (``force``: all of them now)."""
        now = time.monotonic()
        with self._lock:
            due = [r for r in self._dirty if force or now - self._last_path.get(r, -1e9) >= self.path_period_s]
            out = [(r, *self._trajectory(r)[:2]) for r in due]
            for r in due:
                self._dirty.discard(r)
                self._last_path[r] = now
        for robot, stamps, rows in out:
            self._publisher(self._topic(robot, "path"), PATH).put(path_msg(stamps, rows), stamps[-1] or None)

    def _path_loop(self) -> None:
        while not self._stop.wait(min(0.05, self.path_period_s)):
            try:
                self.publish_paths()
            except Exception:  # noqa: BLE001 - the next period tries again
                log.exception("ROS 2 bridge: could not publish a path")

    def close(self) -> None:
        for s in self._subs:
            s.undeclare()
        self._stop.set()
        self._paths.join(timeout=5)
        self.publish_paths(force=True)
        for p in self._pubs.values():
            p.close()
        self._node_token.undeclare()


def run_bridge(connect: list[str], *, prefix: str, domain: int, namespace: str, stop: threading.Event) -> int:
    """``msn-backend ros2-bridge``: a client of the backend's router until ``stop`` is set."""
    from msn_backend.wire import open_client

    session = open_client(connect)
    bridge = Ros2Bridge(session, prefix=prefix, domain=domain, namespace=namespace)
    print(f"msn-backend ros2 bridge ready: domain {domain}, namespace {namespace}", flush=True)
    try:
        while not stop.wait(0.5):
            pass
    finally:
        bridge.close()
        session.close()
    return 0
