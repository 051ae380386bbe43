"""A session as ROS 2 MCAP, read back with rosbags and with the mcap library."""

import gtsam
import numpy as np
import pytest
from mcap.reader import make_reader
from rosbags.highlevel import AnyReader
from rosbags.typesys import Stores, get_typestore

from msn_backend import schema
from msn_backend.backend import Backend
from msn_backend.imaging import encode_rgb_jpeg
from msn_backend.inspect import load_run
from msn_backend.ros2_export import export_mcap
from msn_backend.schema import Keyframe, Pose, RelativeKind, RelativePose

COV = np.diag([1e-2] * 3 + [1e-1] * 3).ravel().tolist()
N = 6


def _relative(seq: int, a: int, b: int, dx: float, kind: RelativeKind) -> RelativePose:
    move = Pose(t=[dx, 0.0, 0.0], q=[0.0, 0.0, 0.0, 1.0])
    return RelativePose(
        source="fe", seq=seq, stamp_ns=(b + 1) * 10**8, robot="r1", kind=kind, from_id=a, to_id=b, T_from_to=move,
        covariance=COV,
    )  # fmt: skip


def _session(cfg, run):
    """Six keyframes with images, 1 m apart, odometry between them and one loop; the front-end's poses drift."""
    b = Backend.create(cfg, run, workers=False)
    k = schema.Intrinsics(fx=2.0, fy=2.0, cx=4.0, cy=3.0, width=8, height=6)
    rgb = encode_rgb_jpeg(np.full((6, 8, 3), 128, np.uint8))
    seq = 0
    for i in range(N):
        guess = Pose(t=[1.1 * i, 0.05 * i, 0.0], q=[0.0, 0.0, 0.0, 1.0])  # drifting odometry
        b.submit(Keyframe(source="fe", seq=seq, stamp_ns=(i + 1) * 10**8, robot="r1", id=i, T_world_cam=guess,
                          intrinsics=k, rgb=rgb))  # fmt: skip
        seq += 1
        if i:
            b.submit(_relative(seq, i - 1, i, 1.0, RelativeKind.ODOMETRY))
            seq += 1
        b.commit()
    b.submit(_relative(seq, N - 1, 0, -(N - 1.0), RelativeKind.LOOP))
    b.commit()
    b.close()
    return load_run(run)


def test_the_exported_mcap_holds_every_keyframe_and_opens_with_rosbags_and_mcap(cfg, tmp_path):
    view = _session(cfg, tmp_path / "run")
    out = tmp_path / "session.mcap"
    summary = export_mcap(view, out)
    assert summary["messages"]["/msn/r1/pose"] == N and summary["messages"]["/msn/r1/image/compressed"] == N
    with open(out, "rb") as f:
        stats = make_reader(f).get_summary()
    counts = {ch.topic: stats.statistics.channel_message_counts[i] for i, ch in stats.channels.items()}
    assert counts == summary["messages"]
    assert {s.encoding for s in stats.schemas.values()} == {"ros2msg"}

    by_topic: dict[str, list] = {}
    with AnyReader([out], default_typestore=get_typestore(Stores.ROS2_JAZZY)) as reader:
        for conn, _, raw in reader.messages():
            by_topic.setdefault(conn.topic, []).append(reader.deserialize(raw, conn.msgtype))
    assert len(by_topic["/msn/r1/path"][0].poses) == N
    assert all(img.format == "jpeg" and len(img.data) > 0 for img in by_topic["/msn/r1/image/compressed"])
    # map -> odom composed with odom -> base is the optimized pose: what a ROS user's TF tree shows.
    for stamped, tf in zip(by_topic["/msn/r1/pose"], by_topic["/tf"], strict=True):
        assert [t.child_frame_id for t in tf.transforms] == ["r1/odom", "r1/base"]
        chain = gtsam.Pose3()
        for t in tf.transforms:
            r, v = t.transform.rotation, t.transform.translation
            chain = chain.compose(gtsam.Pose3(gtsam.Rot3.Quaternion(r.w, r.x, r.y, r.z), [v.x, v.y, v.z]))
        p = stamped.pose
        T = gtsam.Pose3(gtsam.Rot3.Quaternion(p.orientation.w, p.orientation.x, p.orientation.y, p.orientation.z),
                        [p.position.x, p.position.y, p.position.z])  # fmt: skip
        assert chain.equals(T, 1e-9)
    (markers,) = by_topic["/msn/loops"]
    assert [(m.ns, len(m.points)) for m in markers.markers] == [("accepted", 2)]
    (diagnostics,) = by_topic["/diagnostics"]
    assert any(s.name == "loop 0" and s.message.startswith("accepted") for s in diagnostics.status)


def test_a_live_view_is_refused_for_mcap(cfg, tmp_path):
    view = _session(cfg, tmp_path / "run")
    view.run_dir = None  # what --live gives: no journal to read the front-ends' poses and images from
    with pytest.raises(ValueError, match="run directory"):
        export_mcap(view, tmp_path / "x.mcap")
