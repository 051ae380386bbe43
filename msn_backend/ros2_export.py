"""A session as ROS 2 MCAP: the optimized trajectory, map -> odom, loop closures, keyframe images, decisions.

Written with ``rosbags`` (the ROS 2 Jazzy typestore, CDR, rosbag2's MCAP storage), so Foxglove, ``ros2 bag`` and
the ``mcap`` library open it. The topics, per robot ``R`` (frame ids ``map``, ``R/odom``, ``R/base``):

- ``/msn/R/pose`` ``geometry_msgs/msg/PoseStamped``: each keyframe's optimized pose, at its stamp;
- ``/msn/R/path`` ``nav_msgs/msg/Path``: the whole optimized trajectory, once, at the last keyframe's stamp;
- ``/tf`` ``tf2_msgs/msg/TFMessage``: ``map -> R/odom`` (optimized pose times the inverse of the front-end's own
  ``T_world_cam``) and ``R/odom -> R/base`` (the front-end's pose), at each keyframe;
- ``/msn/R/image/compressed`` ``sensor_msgs/msg/CompressedImage``: keyframe JPEGs, where the front-end sent them;
- ``/msn/loops`` ``visualization_msgs/msg/MarkerArray``: accepted loops in green, refused ones in red, once;
- ``/diagnostics`` ``diagnostic_msgs/msg/DiagnosticArray``: every loop decision and applied refinement.

Adapter code (file system, ROS types); the session's journal is read for what the snapshot does not keep (the
front-ends' poses and images).
"""

from __future__ import annotations

import shutil
import tempfile
from pathlib import Path

import numpy as np
from rosbags.rosbag2 import StoragePlugin, Writer

from msn_backend.inspect import GraphView
from msn_backend.ros2_bridge import TYPESTORE, T, line_marker, map_odom_transform, ros_header, ros_pose, transform_msg

PATH, POSE, TF = "nav_msgs/msg/Path", "geometry_msgs/msg/PoseStamped", "tf2_msgs/msg/TFMessage"
IMAGE, MARKERS, DIAG = (
    "sensor_msgs/msg/CompressedImage",
    "visualization_msgs/msg/MarkerArray",
    "diagnostic_msgs/msg/DiagnosticArray",
)  # noqa: E501
MAP_FRAME = "map"


def _status(level: int, name: str, message: str, values: dict):
    kv = [T["diagnostic_msgs/msg/KeyValue"](key=str(k), value=str(v)) for k, v in values.items()]
    return T["diagnostic_msgs/msg/DiagnosticStatus"](
        level=level, name=name, message=message, hardware_id="msn-backend", values=kv
    )


def export_mcap(view: GraphView, output: str | Path) -> dict:
    """Write ``output`` (one ``.mcap`` file) from a session directory's graph; returns what it holds."""
    if view.run_dir is None:
        raise ValueError("--format mcap reads the session's journal: give a run directory, not --live")
    output = Path(output)
    frontend = {(kf.robot, kf.id): kf for kf in view.keyframe_messages()}  # the front-ends' poses and images
    counts: dict[str, int] = {}
    with tempfile.TemporaryDirectory(prefix="msn-mcap-") as tmp:
        bag = Path(tmp) / "bag"
        with Writer(bag, version=9, storage_plugin=StoragePlugin.MCAP) as w:
            conns: dict[str, object] = {}

            def write(topic: str, msgtype: str, ns: int, msg) -> None:
                if topic not in conns:
                    conns[topic] = w.add_connection(topic, msgtype, typestore=TYPESTORE)
                w.write(conns[topic], int(ns), TYPESTORE.serialize_cdr(msg, msgtype))
                counts[topic] = counts.get(topic, 0) + 1

            last_ns = 0
            for robot in view.snapshot.robots:
                _, stamps, rows = view.trajectory(robot)
                kfs = sorted(
                    (k for k in view.snapshot.keyframes if k.robot == robot and k.key in view.row_of),
                    key=lambda k: (k.stamp_ns, k.id),
                )
                poses = []
                for kf, ns, row in zip(kfs, stamps, rows, strict=True):
                    stamped = T[POSE](header=ros_header(ns, MAP_FRAME), pose=ros_pose(row))
                    poses.append(stamped)
                    write(f"/msn/{robot}/pose", POSE, ns, stamped)
                    fe = frontend.get((robot, kf.id))
                    if fe is not None:
                        T_odom_base = np.array([*fe.T_world_cam.t, *fe.T_world_cam.q])
                        tf = [
                            map_odom_transform(ns, robot, row, T_odom_base),
                            transform_msg(ns, f"{robot}/odom", f"{robot}/base", T_odom_base),
                        ]
                        write("/tf", TF, ns, T[TF](transforms=tf))
                        if fe.rgb:
                            img = T[IMAGE](
                                header=ros_header(ns, f"{robot}/base"), format="jpeg",
                                data=np.frombuffer(fe.rgb, dtype=np.uint8),
                            )  # fmt: skip
                            write(f"/msn/{robot}/image/compressed", IMAGE, ns, img)
                if len(stamps):
                    last_ns = max(last_ns, int(stamps[-1]))
                    write(
                        f"/msn/{robot}/path",
                        PATH,
                        stamps[-1],
                        T[PATH](header=ros_header(stamps[-1], MAP_FRAME), poses=poses),
                    )
            key_of = {(k.robot, k.id): k.key for k in view.snapshot.keyframes}
            markers, statuses = [], []
            for n, lp in enumerate(view.snapshot.loops):
                a = view.pose_row(key_of.get((lp.robot_from, lp.id_from), -1))
                b = view.pose_row(key_of.get((lp.robot_to, lp.id_to), -1))
                ok = lp.status == "accepted"
                if a is not None and b is not None:
                    markers.append(line_marker(n, last_ns, [a, b], ok, MAP_FRAME))
                where = f"{lp.robot_from}/{lp.id_from} -> {lp.robot_to}/{lp.id_to}"
                statuses.append(_status(0 if ok else 1, f"loop {lp.loop_id}", f"{lp.status} by {lp.layer}: {lp.reason}",
                                        {"loop": where, "source": lp.source, **lp.numbers}))  # fmt: skip
            for r in view.refinements or []:
                statuses.append(_status(0, "refinement", f"applied ({r.initialization})",
                                        {"batch_final_error": r.batch_final_error, "poses": r.poses,
                                         "graph_version": r.graph_version}))  # fmt: skip
            if markers:
                write("/msn/loops", MARKERS, last_ns, T[MARKERS](markers=markers))
            if statuses:
                write("/diagnostics", DIAG, last_ns, T[DIAG](header=ros_header(last_ns, ""), status=statuses))
        (mcap,) = bag.glob("*.mcap")
        output.parent.mkdir(parents=True, exist_ok=True)
        shutil.move(str(mcap), output)
    return {"output": str(output), "messages": counts}
