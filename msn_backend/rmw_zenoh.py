"""The rmw_zenoh (ROS 2 Jazzy) wire contract of ``shared/ROS2.md`` as pure functions: key expressions, type
hashes, the 33-byte attachment, liveliness tokens, and the ROS messages the backend sends, built with ``rosbags``'
Jazzy typestore (CDR, type hashes computed by it, never typed in).

Vocabulary: no Zenoh session, no files. The bridge (``msn_backend.ros2_bridge``), the MCAP export and the ROS 2
inputs of the front-ends (``frontends.ros2_inputs``) all speak through it.
"""

from __future__ import annotations

import struct

import numpy as np
from rosbags.typesys import Stores, get_typestore

from factors.builders import array_from_pose3, pose3_from_array

TYPESTORE = get_typestore(Stores.ROS2_JAZZY)
T = TYPESTORE.types
PATH, POSE, TF = "nav_msgs/msg/Path", "geometry_msgs/msg/PoseStamped", "tf2_msgs/msg/TFMessage"
MARKERS, CLOUD = "visualization_msgs/msg/MarkerArray", "sensor_msgs/msg/PointCloud2"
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


def endpoint_token(
    domain: int, zid: str, nid: int, eid: int, namespace: str, node: str, topic: str, msgtype: str, depth: int,
    kind: str = "MP", enclave: str = "",
) -> str:  # fmt: skip
    """A publisher's (``MP``) or a subscription's (``MS``) liveliness key."""
    return (
        f"{LIVELINESS}/{domain}/{zid}/{nid}/{eid}/{kind}/{mangle(enclave)}/{mangle(namespace)}/{mangle(node)}/"
        f"{mangle(topic)}/{dds_type(msgtype)}/{type_hash(msgtype)}/{qos(depth)}"
    )


def publisher_token(
    domain: int, zid: str, nid: int, eid: int, namespace: str, node: str, topic: str, msgtype: str, depth: int,
    enclave: str = "",
) -> str:  # fmt: skip
    return endpoint_token(domain, zid, nid, eid, namespace, node, topic, msgtype, depth, "MP", enclave)


# -- messages ----------------------------------------------------------------------------------------------


def ros_time(ns: int):
    return T["builtin_interfaces/msg/Time"](sec=int(ns // 1_000_000_000), nanosec=int(ns % 1_000_000_000))


def ros_header(ns: int, frame: str):
    return T["std_msgs/msg/Header"](stamp=ros_time(ns), frame_id=frame)


def ros_pose(row: np.ndarray):
    p = T["geometry_msgs/msg/Point"](x=float(row[0]), y=float(row[1]), z=float(row[2]))
    q = T["geometry_msgs/msg/Quaternion"](x=float(row[3]), y=float(row[4]), z=float(row[5]), w=float(row[6]))
    return T["geometry_msgs/msg/Pose"](position=p, orientation=q)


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


def map_odom_transform(
    stamp_ns: int, robot: str, T_map_base: np.ndarray, T_odom_base: np.ndarray, map_frame: str = "map",
    odom_frame: str = "{robot}/odom",
):  # fmt: skip
    """``map -> robot/odom`` such that it composed with the front-end's ``odom -> base`` is the optimized pose."""
    T_map_odom = pose3_from_array(T_map_base).compose(pose3_from_array(T_odom_base).inverse())
    return transform_msg(stamp_ns, map_frame, odom_frame.format(robot=robot), array_from_pose3(T_map_odom))


def map_odom_msg(stamp_ns: int, robot: str, T_map_base: np.ndarray, T_odom_base: np.ndarray, **frames):
    """:func:`map_odom_transform` as the ``tf2_msgs/msg/TFMessage`` that ``/tf`` carries."""
    return T[TF](transforms=[map_odom_transform(stamp_ns, robot, T_map_base, T_odom_base, **frames)])


def line_marker(mid: int, ns: int, points: list[np.ndarray], accepted: bool, frame: str = "map", name: str = ""):
    """A ``LINE_LIST`` marker (pairs of points): green for accepted loops, red for refused ones."""
    m = T["visualization_msgs/msg/Marker"]
    colour = T["std_msgs/msg/ColorRGBA"](r=0.0 if accepted else 1.0, g=1.0 if accepted else 0.0, b=0.0, a=1.0)
    pts = [T["geometry_msgs/msg/Point"](x=float(p[0]), y=float(p[1]), z=float(p[2])) for p in points]
    no_texture = T["sensor_msgs/msg/CompressedImage"](header=ros_header(0, ""), format="", data=np.zeros(0, np.uint8))
    no_mesh = T["visualization_msgs/msg/MeshFile"](filename="", data=np.zeros(0, np.uint8))
    return m(
        header=ros_header(ns, frame), ns=name or ("accepted" if accepted else "refused"), id=mid, type=m.LINE_LIST,
        action=m.ADD, pose=ros_pose(np.array([0, 0, 0, 0, 0, 0, 1.0])),
        scale=T["geometry_msgs/msg/Vector3"](x=0.05, y=0.0, z=0.0), color=colour,
        lifetime=T["builtin_interfaces/msg/Duration"](sec=0, nanosec=0), frame_locked=False, points=pts, colors=[],
        texture_resource="", texture=no_texture, uv_coordinates=[], text="", mesh_resource="", mesh_file=no_mesh,
        mesh_use_embedded_materials=False,
    )  # fmt: skip


def loops_msg(stamp_ns: int, accepted: list[np.ndarray], refused: list[np.ndarray], frame: str = "map"):
    """``MarkerArray`` of two line lists (``accepted``, ``refused``: flat lists of segment end points)."""
    lines = [line_marker(0, stamp_ns, accepted, True, frame), line_marker(1, stamp_ns, refused, False, frame)]
    return T[MARKERS](markers=lines)


def cloud_msg(stamp_ns: int, points: np.ndarray, colours: np.ndarray, frame: str = "map"):
    """``sensor_msgs/msg/PointCloud2``: float32 x, y, z and the PCL-style packed ``rgb`` (a float32 holding
    0x00RRGGBB), unorganized (height 1), little endian."""
    n = len(points)
    rec = np.zeros(n, dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("rgb", "<u4")])
    rec["x"], rec["y"], rec["z"] = (points[:, i].astype(np.float32) for i in range(3))
    c = colours.astype(np.uint32)
    rec["rgb"] = (c[:, 0] << 16) | (c[:, 1] << 8) | c[:, 2] if n else np.zeros(0, np.uint32)
    pf = T["sensor_msgs/msg/PointField"]
    fields = [pf(name=k, offset=4 * i, datatype=pf.FLOAT32, count=1) for i, k in enumerate(("x", "y", "z", "rgb"))]
    return T[CLOUD](
        header=ros_header(stamp_ns, frame), height=1, width=n, fields=fields, is_bigendian=False, point_step=16,
        row_step=16 * n, data=rec.view(np.uint8).reshape(-1), is_dense=True,
    )  # fmt: skip
