"""ROS 2 topics into the backend (``frontends.ros2_inputs``): the converters alone, then streams published the
rmw_zenoh way (raw Zenoh, CDR from ``rosbags``, the 33-byte attachment) into a real ``serve`` through the bridge,
against the same measurements sent natively."""

import struct
import time

import numpy as np
import pytest
import zenoh

from factors.covariance import ros_to_gtsam
from frontends.client import BackendClient
from frontends.readers import open_dataset
from frontends.replay import PoseSource, ReplayConfig, Replayer
from frontends.ros2_inputs import (
    CAMERA_INFO,
    IMAGE,
    ODOMETRY,
    POSE_COV,
    CameraSync,
    OdometryKeyframer,
    PriorMatcher,
    _Stamp,
    check_input,
    covariance_or,
)
from msn_backend import rmw_zenoh as rz
from msn_backend import ros2_bridge as rb
from msn_backend.config import Ros2Config, Ros2Input
from msn_backend.geometry import pose_from_matrix
from msn_backend.inspect import load_run
from msn_backend.schema import Keyframe, PosePrior, RelativeKind, RelativePose
from msn_backend.wire import client_config
from tests.conftest import DATA, data_file

pytestmark = pytest.mark.timeout(300)
T = rz.T
LIVING_ROOM = DATA / "rgbd" / "open3d_livingroom1_clean_micro"
# ROS order [x, y, z, rx, ry, rz]: 1 cm, 1 mrad.
ODOM_COV_ROS = np.diag([1e-4] * 3 + [1e-6] * 3)
GNSS_COV_ROS = np.diag([0.25] * 3 + [1e6] * 3)  # a GNSS fix: 0.5 m, no orientation to speak of


def ros_pose(M: np.ndarray):
    p = pose_from_matrix(M)
    return rz.ros_pose(np.array([*p.t, *p.q]))


def odometry(stamp: int, M: np.ndarray, cov=ODOM_COV_ROS):
    pwc = T["geometry_msgs/msg/PoseWithCovariance"](pose=ros_pose(M), covariance=np.asarray(cov, float).ravel())
    twist = T["geometry_msgs/msg/TwistWithCovariance"](
        twist=T["geometry_msgs/msg/Twist"](linear=T["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0),
                                           angular=T["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0)),
        covariance=np.zeros(36),
    )  # fmt: skip
    return T[ODOMETRY](header=rz.ros_header(stamp, "r1/odom"), child_frame_id="r1/base_link", pose=pwc, twist=twist)


def pose_prior(stamp: int, M: np.ndarray):
    pwc = T["geometry_msgs/msg/PoseWithCovariance"](pose=ros_pose(M), covariance=GNSS_COV_ROS.ravel())
    return T[POSE_COV](header=rz.ros_header(stamp, "map"), pose=pwc)


def image(stamp: int, arr: np.ndarray, frame: str = "cam"):
    enc = {np.dtype(np.uint8): "rgb8", np.dtype(np.float32): "32FC1"}[arr.dtype]
    h, w = arr.shape[:2]
    step = w * arr.itemsize * (3 if arr.ndim == 3 else 1)
    return T[IMAGE](header=rz.ros_header(stamp, frame), height=h, width=w, encoding=enc, is_bigendian=0, step=step,
                    data=np.frombuffer(arr.tobytes(), np.uint8))  # fmt: skip


def camera_info(stamp: int, k):
    return T[CAMERA_INFO](
        header=rz.ros_header(stamp, "cam"), height=k.height, width=k.width, distortion_model="plumb_bob",
        d=np.zeros(5), k=np.array([k.fx, 0, k.cx, 0, k.fy, k.cy, 0, 0, 1.0]), r=np.eye(3).ravel(),
        p=np.array([k.fx, 0, k.cx, 0, 0, k.fy, k.cy, 0, 0, 0, 1.0, 0]), binning_x=0, binning_y=0,
        roi=T["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0, do_rectify=False),
    )  # fmt: skip


def kitti_base_poses(n: int) -> list[np.ndarray]:
    rows = np.loadtxt(data_file("trajectories/kitti_odometry_gt/00.txt"), max_rows=n)
    out = []
    for r in rows:
        M = np.eye(4)
        M[:3, :4] = r.reshape(3, 4)
        out.append(M)
    return out


# -- the converters ---------------------------------------------------------------------------------------


@pytest.mark.parametrize("msgtype", [ODOMETRY, POSE_COV, IMAGE, CAMERA_INFO])
def test_every_input_type_round_trips_through_rosbags_cdr(msgtype):
    M = kitti_base_poses(5)[4]
    msg = {
        ODOMETRY: lambda: odometry(7, M),
        POSE_COV: lambda: pose_prior(7, M),
        IMAGE: lambda: image(7, np.arange(24, dtype=np.uint8).reshape(2, 4, 3)),
        CAMERA_INFO: lambda: camera_info(7, open_dataset(LIVING_ROOM, end=1)[0].intrinsics),
    }[msgtype]()
    raw = rz.TYPESTORE.serialize_cdr(msg, msgtype)
    assert raw[:4] == b"\x00\x01\x00\x00"
    assert rz.TYPESTORE.serialize_cdr(rz.TYPESTORE.deserialize_cdr(raw, msgtype), msgtype) == raw


def test_odometry_makes_keyframes_by_distance_and_angle_with_the_message_covariance_in_gtsam_order():
    inp = Ros2Input(robot="r1", keyframe_translation_m=1.0, keyframe_rotation_deg=10.0)
    k = OdometryKeyframer(inp, _Stamp("s", "r1"))
    M = np.eye(4)
    assert [type(m) for m in k.step(0, M, ODOM_COV_ROS)] == [Keyframe]
    M1 = M.copy()
    M1[0, 3] = 0.5
    assert k.step(1, M1, ODOM_COV_ROS) == []  # 0.5 m: not yet
    M2 = M.copy()
    M2[0, 3] = 1.2
    kf, odo = k.step(2, M2, ODOM_COV_ROS)
    assert (kf.id, odo.from_id, odo.to_id, odo.kind) == (1, 0, 1, RelativeKind.ODOMETRY)
    assert np.allclose(odo.T_from_to.t, [1.2, 0, 0])
    cov = np.array(odo.covariance).reshape(6, 6)
    assert np.allclose(np.diag(cov), [1e-6] * 3 + [1e-4] * 3)  # GTSAM [rot, trans]
    c, s = np.cos(np.radians(15)), np.sin(np.radians(15))
    M3 = M2.copy()
    M3[:2, :2] = [[c, -s], [s, c]]
    kf3, odo3 = k.step(3, M3, np.zeros(36))  # 15 degrees, no translation
    cov0 = np.array(odo3.covariance).reshape(6, 6)
    assert np.allclose(np.diag(cov0), [0.01**2] * 3 + [0.05**2] * 3)  # zero covariance: the configured sigmas


def test_covariances_that_are_not_positive_definite_fall_back():
    bad = np.diag([1.0, 1, 1, 1, 1, -1])
    assert np.allclose(covariance_or(bad, 0.1, 0.2), np.diag([0.01] * 3 + [0.04] * 3))
    assert np.allclose(covariance_or(np.full(36, np.nan), 0.1, 0.2), np.diag([0.01] * 3 + [0.04] * 3))
    good = np.diag([1.0, 2, 3, 4, 5, 6])
    assert np.allclose(covariance_or(good, 0.1, 0.2), ros_to_gtsam(good))


def test_a_prior_waits_for_its_pose_and_goes_to_the_keyframe_before_it_along_the_front_ends_motion():
    m = PriorMatcher(0.05, _Stamp("s", "r1"))
    cov, ms = np.eye(6), 1_000_000
    T_fe = [np.eye(4) for _ in range(4)]
    for i, T in enumerate(T_fe):
        T[0, 3] = float(i)  # the front-end moves 1 m per sample along x
    T_world_fe = np.eye(4)
    T_world_fe[:3, 3] = [10.0, 20.0, 0.0]  # where the map has the front-end's frame
    assert m.sample(1000 * ms, T_fe[0], 0) == []
    assert m.prior(1230 * ms, T_world_fe @ T_fe[2], cov) == []  # a fix of sample 2, whose pose has not come yet
    assert m.sample(1100 * ms, T_fe[1], None) == []
    (p,) = m.sample(1240 * ms, T_fe[2], None)  # nearest: 1240 (10 ms), keyframe before it: 0
    assert isinstance(p, PosePrior) and p.id == 0
    assert np.allclose(p.T_world_cam.t, [10.0, 20.0, 0.0])  # carried back along 2 m of odometry to keyframe 0
    assert m.prior(1500 * ms, np.eye(4), cov) == []
    assert m.sample(1600 * ms, T_fe[3], 1) == [] and m.dropped == 1  # nothing within 50 ms: dropped, said


def test_colour_and_depth_pair_by_stamp_once_the_camera_info_came():
    frames = open_dataset(LIVING_ROOM, end=2)
    sync = CameraSync(0.01)
    f = frames[0]
    ms = 1_000_000
    assert sync.add(False, 100 * ms, image(100 * ms, f.rgb)) == []  # no CameraInfo yet
    sync.camera_info(camera_info(0, f.intrinsics))
    assert sync.add(True, 200 * ms, image(200 * ms, f.depth_m)) == []  # the colour at 100 ms never gets a depth
    (out,) = sync.add(False, 205 * ms, image(205 * ms, f.rgb))
    assert sync.dropped == 1 and out.stamp_ns == 205 * ms and out.intrinsics == f.intrinsics
    assert np.array_equal(out.rgb, f.rgb) and np.array_equal(out.depth_m, f.depth_m)


@pytest.mark.parametrize(
    ("inp", "says"),
    [
        (Ros2Input(robot="r 1", odometry="/odom"), "robot names"),
        (Ros2Input(robot="r1", image="/img"), "needs image, depth_image and camera_info"),
        (Ros2Input(robot="r1", prior="/gnss"), "nothing makes keyframes"),
        (Ros2Input(robot="r1", odometry="odom"), "starts with '/'"),
    ],
)
def test_an_input_that_cannot_work_is_refused_with_what_to_change(inp, says):
    with pytest.raises(ValueError, match=says):
        check_input(inp, "ros2.inputs[0]")


# -- over the wire ----------------------------------------------------------------------------------------


class RosPublisher:
    """A ROS 2 node's publisher as rmw_zenoh writes it: the key, CDR and the attachment (no liveliness needed).
    Congestion control BLOCK, as rmw_zenoh does for KEEP_ALL history (KEEP_LAST drops under congestion, and a 2-core
    machine tracking megabyte images congests), so the test sees every sample."""

    def __init__(self, session: zenoh.Session, topic: str, msgtype: str):
        self.msgtype, self.seq = msgtype, 0
        self.pub = session.declare_publisher(
            rz.topic_key(0, topic, msgtype), congestion_control=zenoh.CongestionControl.BLOCK
        )
        self.gid = bytes(range(16))

    def put(self, msg, stamp: int) -> None:
        self.seq += 1
        att = struct.pack("<qqB", self.seq, stamp, 16) + self.gid
        self.pub.put(bytes(rz.TYPESTORE.serialize_cdr(msg, self.msgtype)), attachment=att)


def run_bridge(endpoint: str, cfg: Ros2Config, publish) -> dict:
    """A bridge following ``serve`` at ``endpoint`` while ``publish(ros_session)`` sends; returns its input's stats
    once everything it sent is acknowledged."""
    ros = zenoh.open(client_config([endpoint]))  # client mode, loopback endpoint, scouting off
    session = zenoh.open(client_config([endpoint]))
    bridge = rb.Ros2Bridge(session, cfg, connect=[endpoint])
    try:
        time.sleep(0.5)  # the subscriptions reach the router
        tokens = [str(r.ok.key_expr) for r in ros.liveliness().get(f"{rz.LIVELINESS}/0/**", timeout=5) if r.ok]
        publish(ros)
        (robot,) = bridge.inputs.robots
        deadline = time.monotonic() + 60
        while robot.stats["received"] < publish.count and time.monotonic() < deadline:
            time.sleep(0.05)
        robot.drain()
        assert robot.client.wait_acked(timeout=60)
        return {**robot.stats, "tokens": tokens}
    finally:
        bridge.close()
        session.close()
        ros.close()


STAMPS = [1_700_000_000_000_000_000 + i * 100_000_000 for i in range(120)]
PRIOR_AT = [0, 40, 80, 119]
ODOM_INPUT = Ros2Input(robot="r1", odometry="/r1/odom", prior="/r1/gnss", keyframe_translation_m=2.5)


def odometry_publisher(poses: list[np.ndarray], frames: range, garbage: bool = False):
    """``publish(ros)`` for :func:`run_bridge`: Odometry of ``frames`` and a GNSS fix at each of PRIOR_AT among
    them (the fix is the frame's true pose, the odometry exact)."""

    def publish(ros):
        odo, gnss = RosPublisher(ros, "/r1/odom", ODOMETRY), RosPublisher(ros, "/r1/gnss", POSE_COV)
        time.sleep(0.5)  # new publishers reach the bridge's subscriptions (rmw_zenoh's are no different)
        if garbage:
            odo.pub.put(b"\x00\x01\x00\x00 not an Odometry")  # refused with a reason; the stream goes on
        for i in frames:
            if i in PRIOR_AT:
                gnss.put(pose_prior(STAMPS[i], poses[i]), STAMPS[i])
            odo.put(odometry(STAMPS[i], poses[i]), STAMPS[i])

    publish.count = garbage + len(frames) + sum(i in PRIOR_AT for i in frames)
    return publish


def send_natively(endpoint: str, poses: list[np.ndarray]) -> None:
    """The same poses sent natively: a keyframe past 2.5 m or 10 degrees, odometry between, each fix a prior on the
    latest keyframe at or before it (the odometry is exact here, so the fix carried there is that keyframe's pose)."""
    with BackendClient([endpoint], robot="r1", source="n") as c:
        last = None
        for i, (s, M) in enumerate(zip(STAMPS, poses, strict=True)):
            step = None if last is None else np.linalg.inv(last[1]) @ M
            turn = 0.0 if step is None else np.degrees(np.arccos(np.clip((np.trace(step[:3, :3]) - 1) / 2, -1, 1)))
            if step is None or np.linalg.norm(step[:3, 3]) >= 2.5 or turn >= 10.0:
                kf = 0 if last is None else last[0] + 1
                c.send(c.stamp(Keyframe, id=kf, stamp_ns=s, T_world_cam=pose_from_matrix(M)))
                if last is not None:
                    c.send(c.stamp(RelativePose, kind=RelativeKind.ODOMETRY, from_id=last[0], to_id=kf, stamp_ns=s,
                                   T_from_to=pose_from_matrix(step),
                                   covariance=ros_to_gtsam(ODOM_COV_ROS).ravel().tolist()))  # fmt: skip
                last = (kf, M)
            if i in PRIOR_AT:
                c.send(c.stamp(PosePrior, id=last[0], stamp_ns=s, T_world_cam=pose_from_matrix(last[1]),
                               covariance=ros_to_gtsam(GNSS_COV_ROS).ravel().tolist()))  # fmt: skip
        assert c.wait_acked(timeout=60)


def assert_same_graph(ros_run, native_run, keyframes: int) -> None:
    ros_view, native_view = load_run(ros_run), load_run(native_run)
    _, ros_stamps, ros_rows = ros_view.trajectory("r1")
    _, native_stamps, native_rows = native_view.trajectory("r1")
    assert keyframes == len(native_stamps) > len(PRIOR_AT)
    assert np.array_equal(ros_stamps, native_stamps)
    assert np.allclose(ros_rows, native_rows, atol=1e-9)
    assert ros_view.summary["factors_by_kind"] == native_view.summary["factors_by_kind"]
    assert ros_view.summary["factors_by_kind"]["prior"] >= len(PRIOR_AT)


def test_an_odometry_stream_with_priors_ends_as_the_same_graph_as_the_same_poses_sent_natively(
    backend_process, tmp_path
):
    poses = kitti_base_poses(120)  # 12 s of KITTI 00 at 10 Hz, about 1 m apart
    cfg = Ros2Config(inputs=[ODOM_INPUT], cloud_period_s=0.0)
    ros_run, native_run = tmp_path / "ros", tmp_path / "native"
    # Both at once: a port just closed can come back from free_port() while its connections linger.
    ros_backend, native_backend = backend_process(ros_run), backend_process(native_run)
    stats = run_bridge(ros_backend.endpoint, cfg, odometry_publisher(poses, range(120), garbage=True))
    ros_backend.stop()  # the final refinement, then the session's files
    assert stats["refused"] == 1 and stats["dropped"] == 0 and stats["priors"] == len(PRIOR_AT), stats
    assert any("/MS/" in t and "%r1%odom" in t for t in stats["tokens"]), stats["tokens"]
    send_natively(native_backend.endpoint, poses)
    native_backend.stop()
    assert_same_graph(ros_run, native_run, stats["keyframes"])


def test_a_restarted_bridge_carries_a_robot_on_from_its_last_keyframe(backend_process, tmp_path):
    poses = kitti_base_poses(120)
    cfg = Ros2Config(inputs=[ODOM_INPUT], cloud_period_s=0.0)
    ros_run, native_run = tmp_path / "ros", tmp_path / "native"
    ros_backend, native_backend = backend_process(ros_run), backend_process(native_run)
    first = run_bridge(ros_backend.endpoint, cfg, odometry_publisher(poses, range(0, 57)))
    second = run_bridge(ros_backend.endpoint, cfg, odometry_publisher(poses, range(57, 120)))  # a new bridge
    ros_backend.stop()
    assert first["refused"] == second["refused"] == 0 and first["keyframes"] > 2 and second["keyframes"] > 2
    send_natively(native_backend.endpoint, poses)
    native_backend.stop()
    assert load_run(ros_run).summary["rejected"] == 0  # no clash: ids and seqs go on where the first run stopped
    assert_same_graph(ros_run, native_run, first["keyframes"] + second["keyframes"])


def test_rgbd_images_published_the_ros_way_are_tracked_as_the_replayer_tracks_them(backend_process, tmp_path):
    if not LIVING_ROOM.is_dir():
        pytest.skip(f"{LIVING_ROOM} not present (real data lives in ../shared/data)")
    import dataclasses

    frames = [dataclasses.replace(f, T_world_cam=None) for f in open_dataset(LIVING_ROOM, end=20)]
    stamps = [1_700_000_000_000_000_000 + i * 33_000_000 for i in range(len(frames))]
    inp = Ros2Input(robot="cam", image="/cam/color/image_raw", depth_image="/cam/depth/image_raw",
                    camera_info="/cam/color/camera_info")  # fmt: skip
    cfg = Ros2Config(inputs=[inp], cloud_period_s=0.0)

    def publish(ros):
        colour = RosPublisher(ros, inp.image, IMAGE)
        depth = RosPublisher(ros, inp.depth_image, IMAGE)
        info = RosPublisher(ros, inp.camera_info, CAMERA_INFO)
        time.sleep(0.5)  # new publishers reach the bridge's subscriptions (rmw_zenoh's are no different)
        for f, s in zip(frames, stamps, strict=True):
            info.put(camera_info(s, f.intrinsics), s)
            depth.put(image(s, f.depth_m), s)
            colour.put(image(s, f.rgb), s)

    publish.count = 3 * len(frames)
    backend = backend_process(tmp_path / "run")
    stats = run_bridge(backend.endpoint, cfg, publish)
    backend.stop()
    assert stats["refused"] == 0 and stats["dropped"] == 0, stats
    # Offline: the same frames through the same tracker.
    replayer, expected = Replayer(ReplayConfig(robot="cam", poses=PoseSource.TRACK)), []
    for f, s in zip(frames, stamps, strict=True):
        msgs, _ = replayer.step(dataclasses.replace(f, stamp_ns=s), lambda: 0)
        expected += [m for m in msgs if isinstance(m, Keyframe)]
    view = load_run(tmp_path / "run")
    got = sorted(view.keyframe_messages(), key=lambda k: k.id)
    assert len(got) == len(expected) == stats["keyframes"] >= 3
    assert [k.stamp_ns for k in got] == [k.stamp_ns for k in expected]
    assert all(np.allclose(a.T_world_cam.t, b.T_world_cam.t, atol=1e-9) for a, b in zip(got, expected, strict=True))
    assert all(k.rgb and k.depth for k in got)  # the images travel on to the neural submaps
