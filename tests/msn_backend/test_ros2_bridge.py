"""The ROS 2 bridge against the rmw_zenoh contract of ``shared/ROS2.md``.

The live test's subscriber is written from that page alone: raw Zenoh, the key built by hand, the attachment and
the CDR parsed here byte by byte (only the type hash comes from ``rosbags``, as the page says it must).
"""

import struct
import threading
import time

import numpy as np
import pytest
import zenoh

from frontends.client import BackendClient
from frontends.posegraph import read_pose_graph, stream
from msn_backend import rmw_zenoh as rz
from msn_backend.launch import BackendProcess, free_port
from msn_backend.wire import client_config
from tests.conftest import data_file

ENCAPSULATION = b"\x00\x01\x00\x00"


def test_keys_and_tokens_follow_the_contract():
    # The page's own example.
    assert rz.topic_key(0, "/robot/pose", "geometry_msgs/msg/PoseStamped") == (
        "0/robot/pose/geometry_msgs::msg::dds_::PoseStamped_/"
        "RIHS01_10f3786d7d40fd2b54367835614bff85d4ad3b5dab62bf8bca0cc232d73b4cd8"
    )
    assert rz.qos(10) == "::,10:,:,:,," and rz.qos(42) == "::,:,:,:,,"
    assert rz.mangle("/msn/r1/path") == "%msn%r1%path" and rz.mangle("") == "%"
    att = rz.attachment(7, 123, bytes(range(16)))
    assert len(att) == 33 and struct.unpack_from("<qqB", att) == (7, 123, 16) and att[17:] == bytes(range(16))
    with pytest.raises(ValueError):
        rz.attachment(1, 1, b"short")
    tok = rz.publisher_token(3, "abc", 0, 5, "/msn", "msn_backend", "/msn/r1/path", rz.PATH, 10)
    parts = tok.split("/")
    assert parts[:6] == ["@ros2_lv", "3", "abc", "0", "5", "MP"]
    assert parts[6:10] == ["%", "%msn", "msn_backend", "%msn%r1%path"]
    assert parts[10] == "nav_msgs::msg::dds_::Path_" and parts[11].startswith("RIHS01_") and parts[12] == rz.qos(10)


@pytest.mark.parametrize("msgtype", [rz.PATH, rz.POSE, rz.TF, rz.MARKERS, rz.CLOUD])
def test_every_type_round_trips_through_rosbags_cdr(msgtype):
    row = np.array([1.0, 2.0, 3.0, 0.0, 0.0, np.sin(0.2), np.cos(0.2)])
    pts = np.array([[1.0, 2.0, 3.0], [-1.0, 0.5, 2.0]])
    msg = {
        rz.PATH: lambda: rz.path_msg([10, 20], [row, row + [1, 0, 0, 0, 0, 0, 0]]),
        rz.POSE: lambda: rz.T[rz.POSE](header=rz.ros_header(5, "map"), pose=rz.ros_pose(row)),
        rz.TF: lambda: rz.map_odom_msg(5, "r1", row, row),
        rz.MARKERS: lambda: rz.loops_msg(5, [row, row + 1], []),
        rz.CLOUD: lambda: rz.cloud_msg(5, pts, np.array([[255, 0, 10], [1, 2, 3]], np.uint8)),
    }[msgtype]()
    raw = rz.TYPESTORE.serialize_cdr(msg, msgtype)
    assert raw[:4] == ENCAPSULATION
    assert rz.TYPESTORE.serialize_cdr(rz.TYPESTORE.deserialize_cdr(raw, msgtype), msgtype) == raw


def test_the_cloud_is_x_y_z_and_packed_rgb_as_pcl_reads_it():
    pts = np.array([[1.0, 2.0, 3.0], [-1.0, 0.5, 2.0]], np.float32)
    msg = rz.cloud_msg(5, pts, np.array([[255, 0, 10], [1, 2, 3]], np.uint8))
    assert (msg.height, msg.width, msg.point_step, msg.row_step) == (1, 2, 16, 32)
    assert [(f.name, f.offset, f.datatype) for f in msg.fields] == [("x", 0, 7), ("y", 4, 7), ("z", 8, 7),
                                                                     ("rgb", 12, 7)]  # fmt: skip
    rec = np.frombuffer(bytes(msg.data), dtype=[("xyz", "<f4", 3), ("rgb", "<u4")])
    assert np.array_equal(rec["xyz"], pts) and list(rec["rgb"]) == [0xFF000A, 0x010203]


class _Cdr:
    """Little-endian CDR, aligned from the byte after the encapsulation header."""

    def __init__(self, raw: bytes):
        assert raw[:4] == ENCAPSULATION
        self.body, self.off = raw[4:], 0

    def _take(self, fmt: str, size: int):
        self.off = (self.off + size - 1) // size * size
        (v,) = struct.unpack_from("<" + fmt, self.body, self.off)
        self.off += size
        return v

    def u32(self) -> int:
        return self._take("I", 4)

    def i32(self) -> int:
        return self._take("i", 4)

    def f64(self) -> float:
        return self._take("d", 8)

    def string(self) -> str:
        n = self.u32()
        s = self.body[self.off : self.off + n - 1].decode()
        self.off += n
        return s

    def header(self) -> tuple[int, str]:
        sec, nsec = self.i32(), self.u32()
        return sec * 10**9 + nsec, self.string()


def parse_path(raw: bytes) -> list[tuple[int, list[float]]]:
    c = _Cdr(raw)
    c.header()
    out = []
    for _ in range(c.u32()):
        stamp, _ = c.header()
        out.append((stamp, [c.f64() for _ in range(7)]))
    return out


def parse_tf(raw: bytes) -> list[tuple[str, str]]:
    c = _Cdr(raw)
    out = []
    for _ in range(c.u32()):
        _, parent = c.header()
        child = c.string()
        [c.f64() for _ in range(7)]
        out.append((parent, child))
    return out


def accepted_points(raw: bytes) -> int:
    markers = rz.TYPESTORE.deserialize_cdr(raw, rz.MARKERS).markers
    return sum(len(m.points) for m in markers if m.ns == "accepted")


def test_a_ros_subscriber_sees_the_path_tf_and_loops_while_serve_ros2_runs(tmp_path):
    graph = read_pose_graph(data_file("posegraphs/tinyGrid3D/tinyGrid3D.g2o"))
    n = len(graph.pose_ids)
    path_key = f"0/msn/robot/path/nav_msgs::msg::dds_::Path_/{rz.TYPESTORE.hash_rihs01('nav_msgs/msg/Path')}"
    tf_key = f"0/tf/tf2_msgs::msg::dds_::TFMessage_/{rz.TYPESTORE.hash_rihs01('tf2_msgs/msg/TFMessage')}"
    loops_key = rz.topic_key(0, "/msn/loops", rz.MARKERS)
    paths: list[tuple[bytes, bytes]] = []
    tfs: list[bytes] = []
    loops: list[bytes] = []
    done = threading.Event()

    def on_path(s: zenoh.Sample) -> None:
        paths.append((s.payload.to_bytes(), s.attachment.to_bytes() if s.attachment is not None else b""))
        if len(parse_path(paths[-1][0])) == n:
            done.set()

    def tokens(session) -> list[str]:
        return [str(r.ok.key_expr) for r in session.liveliness().get(f"{rz.LIVELINESS}/0/**", timeout=5) if r.ok]

    with BackendProcess(tmp_path / "run", free_port(), extra_args=["--ros2"]) as backend:
        assert f"msn-backend listening on {backend.endpoint} (insecure)" in backend.output()
        # client_config: client mode on the given loopback endpoint, multicast and gossip scouting off
        ros = zenoh.open(client_config([backend.endpoint]))  # the ROS side: a plain client of the router
        try:
            subs = [ros.declare_subscriber(path_key, on_path),
                    ros.declare_subscriber(tf_key, lambda s: tfs.append(s.payload.to_bytes())),
                    ros.declare_subscriber(loops_key, lambda s: loops.append(s.payload.to_bytes()))]  # fmt: skip
            deadline = time.monotonic() + 60  # serve's bridge child declares its node once it has connected
            while not any(t.split("/")[5] == "NN" for t in tokens(ros)) and time.monotonic() < deadline:
                time.sleep(0.2)
            with BackendClient([backend.endpoint], robot="robot", source="ros-test") as client:
                for batch in stream(graph, robot="robot", source="ros-test"):
                    for msg in batch:
                        client.send(msg)
                assert client.wait_acked(timeout=60)
            deadline = time.monotonic() + 30  # the loops' events come after their poses: wait for all three
            while not (done.is_set() and tfs and loops and accepted_points(loops[-1]) == 6) and (
                time.monotonic() < deadline
            ):
                time.sleep(0.05)
            last = len(parse_path(paths[-1][0])) if paths else 0
            assert done.is_set() and tfs and loops, f"{len(paths)} paths (the last {last} of {n}), {len(tfs)} tf"
            live = tokens(ros)
            for s in subs:
                s.undeclare()
        finally:
            ros.close()
    heads = [struct.unpack_from("<qqB", att) for _, att in paths]
    assert all(len(att) == 33 for _, att in paths) and {h[2] for h in heads} == {16}
    assert [h[0] for h in heads] == sorted({h[0] for h in heads}) and all(h[1] > 0 for h in heads)
    assert len({att[17:] for _, att in paths}) == 1  # one publisher, one GID
    raw, _ = paths[-1]
    poses = parse_path(raw)
    assert [s for s, _ in poses] == sorted(s for s, _ in poses)
    assert tfs and all(parse_tf(t) == [("map", "robot/odom")] for t in tfs)
    assert accepted_points(loops[-1]) == 2 * 3  # tinyGrid3D's three loops, one segment each
    node = [t for t in live if t.split("/")[5] == "NN"]
    publishers = {t.split("/")[9] for t in live if t.split("/")[5] == "MP"}
    assert len(node) == 1 and node[0].split("/")[-1] == "msn_backend"
    assert publishers == {"%msn%robot%path", "%msn%robot%pose", "%tf", "%msn%loops"}, live
