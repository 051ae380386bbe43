"""A session as ROS 2 MCAP: the optimized trajectory, map -> odom, loop closures, keyframe images, decisions.

Written with ``rosbags`` (the ROS 2 Jazzy typestore, CDR, rosbag2's MCAP storage), so Foxglove, ``ros2 bag`` and
the ``mcap`` library open it. The topics, per robot ``R`` (frame ids ``map``, ``R/odom``, ``R/base``):

- ``/msn/R/pose`` ``geometry_msgs/msg/PoseStamped``: each keyframe's optimized pose, at its stamp;
- ``/msn/R/path`` ``nav_msgs/msg/Path``: the whole optimized trajectory, once, at the last keyframe's stamp;
- ``/tf`` ``tf2_msgs/msg/TFMessage``: ``map -> R/odom`` (optimized pose times the inverse of the front-end's own
  ``T_world_cam``) and ``R/odom -> R/base`` (the front-end's pose), at each keyframe;
- ``/msn/R/image/compressed`` ``sensor_msgs/msg/CompressedImage``: keyframe JPEGs, where the front-end sent them;
- ``/msn/loops`` ``visualization_msgs/msg/MarkerArray``: accepted loops in green, refused ones in red, once;
- ``/msn/map`` ``sensor_msgs/msg/PointCloud2``: points on every saved submap's surface, rendered from its anchor
  keyframe at the final estimate (the bridge's cloud), once, where the mapping node saved submaps;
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
from msn_backend.rmw_zenoh import (
    CLOUD,
    MARKERS,
    PATH,
    POSE,
    TF,
    TYPESTORE,
    T,
    cloud_msg,
    line_marker,
    map_odom_transform,
    ros_header,
    ros_pose,
    transform_msg,
)

IMAGE, DIAG = "sensor_msgs/msg/CompressedImage", "diagnostic_msgs/msg/DiagnosticArray"
MAP_FRAME = "map"


def _status(level: int, name: str, message: str, values: dict):
    kv = [T["diagnostic_msgs/msg/KeyValue"](key=str(k), value=str(v)) for k, v in values.items()]
    return T["diagnostic_msgs/msg/DiagnosticStatus"](
        level=level, name=name, message=message, hardware_id="msn-backend", values=kv
    )


def session_cloud(view: GraphView, frontend: dict, scale: float) -> tuple[np.ndarray, np.ndarray] | None:
    """(N, 3) world points and (N, 3) uint8 colours on the surfaces of the submaps the mapping node saved, each
    rendered from its anchor keyframe where the final estimate has both; None without saved submaps."""
    import json

    import torch

    from factors.builders import pose3_from_array
    from msn_backend.config import load_config
    from msn_backend.storage.session import CONFIG
    from msn_backend.storage.submaps import META, SubmapStore
    from msn_backend.submaps.mapper import surface_points
    from msn_backend.submaps.render import Pinhole

    metas = sorted(Path(view.run_dir).glob("submaps/*/" + META))
    if not metas:
        return None
    config = Path(view.run_dir) / CONFIG
    cfg = load_config(config if config.is_file() else None).submaps
    key_of = {(k.robot, k.id): k.key for k in view.snapshot.keyframes}
    points, colours = [], []
    for path in metas:
        meta = json.loads(path.read_text())
        robot, anchor = meta["robot"] or view.snapshot.robots[0], meta["anchor_kf"]
        row, kf = view.pose_row(key_of.get((robot, anchor), -1)), frontend.get((robot, anchor))
        if row is None or kf is None or kf.intrinsics is None:
            continue
        field = SubmapStore(view.run_dir, meta["robot"]).load_field(meta["id"])
        k = kf.intrinsics
        # A submap's frame is its anchor keyframe's camera (the anchor follows that keyframe), so it is seen from
        # T_submap_cam = I and placed where the final estimate has the keyframe.
        cam = Pinhole(k.fx, k.fy, k.cx, k.cy, k.width, k.height)
        p, c = surface_points(field, cfg, torch.eye(4, dtype=torch.float64), cam, scale)
        T_world_submap = torch.from_numpy(pose3_from_array(row).matrix())
        points.append((p @ T_world_submap[:3, :3].T + T_world_submap[:3, 3]).numpy())
        colours.append((c.clamp(0, 1) * 255.0 + 0.5).to(torch.uint8).numpy())
    if not points:
        return None
    return np.concatenate(points), np.concatenate(colours)


def export_mcap(view: GraphView, output: str | Path, cloud_scale: float = 0.125) -> dict:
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
            cloud = session_cloud(view, frontend, cloud_scale)
            if cloud is not None:
                write("/msn/map", CLOUD, last_ns, cloud_msg(last_ns, *cloud, frame=MAP_FRAME))
        (mcap,) = bag.glob("*.mcap")
        output.parent.mkdir(parents=True, exist_ok=True)
        shutil.move(str(mcap), output)
    return {"output": str(output), "messages": counts}
