"""The backend as ROS 2 topics, on Zenoh the way ``rmw_zenoh`` (Jazzy) puts them (``shared/ROS2.md``).

A Zenoh client of the backend's router (``serve --ros2`` starts one; ``msn-backend ros2-bridge`` runs it alone),
configured by the ``ros2`` section. It follows the backend's ``PoseUpdate``, events, the front-ends' keyframes and
the mapping node's cloud, and publishes under the namespace (default ``/msn``):
- ``<ns>/R/path`` ``nav_msgs/msg/Path`` per robot ``R``: the optimized keyframe trajectory, again when it moves (at
  most every ``path_period_s``, and always its last state);
- ``<ns>/R/pose`` ``geometry_msgs/msg/PoseStamped``: the newest keyframe;
- ``/tf`` ``tf2_msgs/msg/TFMessage``: ``map -> R/odom``, the correction between the front-end's own pose and the
  optimized one (REP 105: odometry stays continuous, the backend moves ``odom`` in ``map``);
- ``<ns>/loops`` ``visualization_msgs/msg/MarkerArray``: accepted loops (green lines) and refused or retracted ones
  (red), between the keyframes' optimized positions;
- ``<ns>/map`` ``sensor_msgs/msg/PointCloud2``: points on the submaps' surfaces (x, y, z, rgb), every
  ``cloud_period_s`` while the mapping node runs.

What comes in from ROS (``ros2.inputs``: Odometry, pose priors, RGB-D images) is :mod:`frontends.ros2_inputs`.
Each sample is CDR (``rosbags``, Jazzy typestore) on ``<domain>/<topic>/<dds type>/<RIHS01 hash>`` with the 33-byte
attachment, and the node and each publisher and subscription hold liveliness tokens, so ``ros2 topic list`` and
``ros2 topic echo`` see them.
"""

from __future__ import annotations

import hashlib
import json
import logging
import threading
import time
from dataclasses import dataclass, field

import numpy as np
import zenoh

from msn_backend import schema
from msn_backend.config import Ros2Config
from msn_backend.rmw_zenoh import (  # the contract; re-exported, the bridge's own names
    CLOUD,
    MARKERS,
    PATH,
    POSE,
    TF,
    TYPESTORE,
    T,
    attachment,
    cloud_msg,
    loops_msg,
    map_odom_msg,
    node_token,
    path_msg,
    publisher_token,
    ros_header,
    ros_pose,
    topic_key,
)
from msn_backend.schema import Event, EventKind, Keyframe, MapCloud, PoseUpdate
from msn_backend.wire import Keys

log = logging.getLogger(__name__)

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
    """Follows the backend on ``session`` and publishes its outputs as ROS 2 topics (see the module doc); with
    ``connect`` and ``cfg.inputs``, also brings the configured ROS topics in (:mod:`frontends.ros2_inputs`)."""

    def __init__(
        self,
        session: zenoh.Session,
        cfg: Ros2Config | None = None,
        *,
        prefix: str = "msn",
        connect: list[str] | None = None,
        identity=None,
    ):
        """``cfg.path_period_s``: a robot's ``Path`` goes out at most this often (the newest state, also after the
        last update): it holds the whole trajectory, and sent on every update it doubled the backend's closed-loop
        p50 on sphere2500. Poses and TF go out at once."""
        cfg = cfg or Ros2Config()
        self.cfg = cfg
        self.session, self.domain, self.namespace, self.node, self.depth = (
            session, cfg.domain, cfg.namespace, cfg.node, cfg.depth
        )  # fmt: skip
        self.path_period_s = cfg.path_period_s
        self._dirty: set[str] = set()
        self._last_path: dict[str, float] = {}
        self.zid = str(session.info.zid())
        self.nid = 0
        self._eid = 0
        self._lock = threading.Lock()
        self._pub_lock = threading.Lock()
        self._robots: dict[str, _Robot] = {}
        self._loops: dict[int, tuple[bool, tuple[str, int], tuple[str, int]]] = {}
        self._loops_dirty = False
        self._pubs: dict[tuple[str, str], _Publisher] = {}
        self._node_token = session.liveliness().declare_token(
            node_token(self.domain, self.zid, self.nid, self.namespace, self.node)
        )
        self.keys = keys = Keys(prefix)
        self._subs = [
            session.declare_subscriber(keys.out_all("poses"), self._on_poses),
            session.declare_subscriber(keys.inbound_kind_all("keyframe"), self._on_keyframe),
            session.declare_subscriber(keys.out_all("events"), self._on_event),
        ]
        self.published = 0
        self.clouds = 0
        self.inputs = None
        if cfg.inputs:
            if connect is None:
                raise ValueError("ros2.inputs needs the backend's endpoint (connect) for their clients")
            from frontends.ros2_inputs import Ros2Inputs

            self.inputs = Ros2Inputs(session, cfg, connect, prefix=prefix, entity=self.next_entity, identity=identity)
        self._stop = threading.Event()
        self._threads = [threading.Thread(target=self._path_loop, name="msn-ros2-paths", daemon=True)]
        if cfg.cloud_period_s > 0:
            self._threads.append(threading.Thread(target=self._cloud_loop, name="msn-ros2-cloud", daemon=True))
        for t in self._threads:
            t.start()

    def next_entity(self) -> int:
        with self._lock:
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

    def _on_event(self, sample: zenoh.Sample) -> None:
        try:
            ev = schema.decode(sample.payload.to_bytes(), Event)
        except schema.SchemaError:
            return
        if ev.kind not in (EventKind.LOOP_ACCEPTED, EventKind.LOOP_REJECTED, EventKind.LOOP_RETRACTED):
            return
        d = ev.details
        if not all(isinstance(d.get(k), int) for k in ("loop_id", "from_id", "to_id")):
            return
        to_robot = d.get("to_robot") if isinstance(d.get("to_robot"), str) else ev.robot
        with self._lock:
            self._loops[d["loop_id"]] = (ev.kind is EventKind.LOOP_ACCEPTED, (ev.robot, d["from_id"]),
                                         (to_robot or ev.robot, d["to_id"]))  # fmt: skip
            self._loops_dirty = True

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
        robot, c = update.robot, self.cfg
        with self._lock:
            self._robots.setdefault(robot, _Robot()).poses.update(update.pose_of())
            stamps, rows, odom = self._trajectory(robot)
            self._dirty.add(robot)
            self._loops_dirty |= bool(self._loops)
        stamped = T[POSE](header=ros_header(stamps[-1], c.map_frame), pose=ros_pose(rows[-1]))
        self._publisher(self._topic(robot, "pose"), POSE).put(stamped, stamps[-1] or None)
        if odom is not None:
            tf = map_odom_msg(stamps[-1], robot, rows[-1], odom, map_frame=c.map_frame, odom_frame=c.odom_frame)
            self._publisher("/tf", TF).put(tf, stamps[-1] or None)
        self.published += 1

    def publish_paths(self, force: bool = False) -> None:
        """The ``Path`` of every robot that moved, where its period has passed (``force``: all of them now), and
        the loop markers when a loop or a pose changed."""
        now = time.monotonic()
        with self._lock:
            due = [r for r in self._dirty if force or now - self._last_path.get(r, -1e9) >= self.path_period_s]
            out = [(r, *self._trajectory(r)[:2]) for r in due]
            for r in due:
                self._dirty.discard(r)
                self._last_path[r] = now
            loops = None
            if self._loops_dirty and (force or now - self._last_path.get("", -1e9) >= self.path_period_s):
                loops, self._loops_dirty, self._last_path[""] = self._loop_segments(), False, now
        for robot, stamps, rows in out:
            path = path_msg(stamps, rows, self.cfg.map_frame)
            self._publisher(self._topic(robot, "path"), PATH).put(path, stamps[-1] or None)
        if loops is not None:
            msg = loops_msg(time.time_ns(), *loops, frame=self.cfg.map_frame)
            self._publisher(f"{self.namespace.rstrip('/')}/loops", MARKERS).put(msg)

    def _loop_segments(self) -> tuple[list[np.ndarray], list[np.ndarray]]:
        """End points of accepted and refused loops whose keyframes have poses; call with the lock held."""
        out: tuple[list, list] = ([], [])
        for ok, (ra, ia), (rb, ib) in self._loops.values():
            a, b = self._robots.get(ra), self._robots.get(rb)
            if a is not None and b is not None and ia in a.poses and ib in b.poses:
                out[0 if ok else 1].extend([a.poses[ia], b.poses[ib]])
        return out

    def publish_cloud(self, timeout_s: float = 30.0) -> int:
        """Ask the mapping node for its cloud and publish it; returns the points sent (0 without a mapping node)."""
        for reply in self.session.get(self.keys.map_cloud, payload=json.dumps({"scale": self.cfg.cloud_scale}),
                                      timeout=timeout_s):  # fmt: skip
            if reply.ok is None:
                log.warning("ROS 2 bridge: the map cloud failed: %s", reply.err.payload.to_string())
                return 0
            cloud = schema.decode(reply.ok.payload.to_bytes(), MapCloud)
            msg = cloud_msg(time.time_ns(), cloud.points.to_numpy(), cloud.colours.to_numpy(), self.cfg.map_frame)
            self._publisher(f"{self.namespace.rstrip('/')}/map", CLOUD).put(msg)
            self.clouds += 1
            return cloud.points.shape[0]
        return 0

    def _path_loop(self) -> None:
        while not self._stop.wait(min(0.05, self.path_period_s)):
            try:
                self.publish_paths()
            except Exception:  # noqa: BLE001 - the next period tries again
                log.exception("ROS 2 bridge: could not publish a path")

    def _cloud_loop(self) -> None:
        while not self._stop.wait(self.cfg.cloud_period_s):
            try:
                self.publish_cloud(timeout_s=self.cfg.cloud_period_s)
            except Exception:  # noqa: BLE001 - the next period tries again
                log.exception("ROS 2 bridge: could not publish the map cloud")

    def close(self) -> None:
        for s in self._subs:
            s.undeclare()
        self._stop.set()
        for t in self._threads:
            t.join(timeout=30)
        if self.inputs is not None and not self.inputs.close():
            log.warning("ROS 2 bridge: some ROS input was not acknowledged before closing")
        self.publish_paths(force=True)
        for p in self._pubs.values():
            p.close()
        self._node_token.undeclare()


def run_bridge(connect: list[str], cfg: Ros2Config, *, prefix: str, stop: threading.Event,
               parent_pid: int | None = None) -> int:  # fmt: skip
    """``msn-backend ros2-bridge``: a client of the backend's router until ``stop`` is set (or, started by
    ``serve --ros2``, until its parent is gone)."""
    import os

    from msn_backend.wire import open_client

    session = open_client(connect)
    bridge = Ros2Bridge(session, cfg, prefix=prefix, connect=connect)
    ins = ", ".join(f"{i.robot} <- {', '.join(t for t in (i.odometry, i.prior, i.image) if t)}" for i in cfg.inputs)
    print(f"msn-backend ros2 bridge ready: domain {cfg.domain}, namespace {cfg.namespace}"
          f"{'; in: ' + ins if ins else ''}", flush=True)  # fmt: skip
    try:
        while not stop.wait(0.5):
            if parent_pid is not None and os.getppid() != parent_pid:
                log.warning("the backend that started this bridge is gone: stopping")
                break
    finally:
        bridge.close()
        session.close()
    return 0
