"""The mapping node as a real process behind ``msn-backend serve``: RGB-D keyframes over Zenoh build submaps on
the graph's anchor nodes, a loop closure moves them, and the render queryable answers."""

from __future__ import annotations

import dataclasses
import json
import time

import msgspec
import numpy as np
import pytest
import yaml
import zenoh
from rosbags.highlevel import AnyReader

from factors.builders import pose3_from_msg
from frontends.client import BackendClient
from frontends.datasets import RGBDFolder, downscaled, keyframe_from_frame
from msn_backend import schema
from msn_backend.geometry import pose_from_matrix
from msn_backend.schema import EventKind, MapCloud, RelativeKind, RelativePose, RenderReply, RenderRequest
from msn_backend.storage.session import Snapshot
from msn_backend.wire import client_config, query
from tests.conftest import DATA

pytestmark = pytest.mark.timeout(300)
LIVING_ROOM = DATA / "rgbd" / "open3d_livingroom1_clean_micro"
COV = np.diag([1e-4] * 3 + [1e-4] * 3).ravel().tolist()
# The drifting tracker's own account of its steps: 0.02 rad of yaw drift per step is within its 0.03 rad sigma, so
# the gates see a loop that closes the drift as plausible (with COV it would be refused, rightly).
ODOMETRY_COV = np.diag([9e-4] * 3 + [1e-4] * 3).ravel().tolist()
SMALL_MAPS = {
    "submaps": {
        "field": {"resolution": 32, "channels": 8, "frequencies": 2},
        "rays": 256,
        "samples": 16,
        "render_samples": 16,
        "delta_dist": 0.5,
    },
}


def get(endpoint: str, key: str, payload: bytes | None = None):
    # client_config: client mode on the given loopback endpoints, multicast and gossip scouting off
    s = zenoh.open(client_config([endpoint]))
    try:
        replies = list(s.get(key, payload=payload, timeout=60.0))
    finally:
        s.close()
    assert replies, f"no reply on {key}"
    return replies[0]


def yaw(T: np.ndarray, angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    R = np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])
    out = T.copy()
    out[:3, :3] = T[:3, :3] @ R
    return out


def relative(kind, seq, a, b, T_a_b, cov=COV) -> RelativePose:
    return RelativePose(
        source="replay",
        seq=seq,
        stamp_ns=b,
        robot="robot",
        kind=kind,
        from_id=a,
        to_id=b,
        T_from_to=pose_from_matrix(T_a_b),
        covariance=cov,
    )


def test_keyframes_over_the_wire_make_submaps_that_follow_a_loop_closure(backend_process, tmp_path):
    if not LIVING_ROOM.is_dir():
        pytest.skip(f"{LIVING_ROOM} not present (real data lives in ../shared/data)")
    preset = tmp_path / "small.yaml"
    preset.write_text(yaml.safe_dump(SMALL_MAPS))
    backend = backend_process(config=preset, mapping=True)
    data = RGBDFolder(LIVING_ROOM)
    frames = [downscaled(data[i], 64, 48) for i in range(0, len(data), 8)]
    # A drifting tracker: every step turns 0.02 rad too far, so the chain bends away from the reference poses.
    T_ref = [f.T_world_cam for f in frames]
    T_drift = [T_ref[0]]
    for a, b in zip(T_ref, T_ref[1:], strict=False):
        T_drift.append(yaw(T_drift[-1] @ np.linalg.inv(a) @ b, 0.02))
    events = []

    with BackendClient([backend.endpoint], robot="robot", source="replay", on_event=events.append) as c:
        assert c.wait_backend(10)
        seq = 0
        for i, f in enumerate(frames):
            c.send(keyframe_from_frame(dataclasses.replace(f, T_world_cam=T_drift[i]), "robot", "replay", seq, i))
            seq += 1
            if i:
                c.send(
                    relative(
                        RelativeKind.ODOMETRY, seq, i - 1, i, np.linalg.inv(T_drift[i - 1]) @ T_drift[i], ODOMETRY_COV
                    )
                )
                seq += 1
        assert c.wait_acked(timeout=60)
        before = wait_for_map(backend.endpoint, len(frames))
        submaps = before["robots"]["robot"]["submaps"]
        assert len(submaps) >= 2, submaps
        assert [s["state"] for s in submaps] == ["frozen"] * (len(submaps) - 1) + ["active"]
        assert sum(s["keyframes"] for s in submaps) == len(frames)

        last = len(frames) - 1  # the true relative pose back to the start: the graph bends the chain back
        c.send(relative(RelativeKind.LOOP, seq, last, 0, np.linalg.inv(T_ref[last]) @ T_ref[0]))
        assert c.wait_acked(timeout=60)
        deadline = time.monotonic() + 60
        # A lone loop the map disagrees with waits for the consistency check, which runs in the background.
        while not any(e.kind is EventKind.LOOP_ACCEPTED for e in events) and time.monotonic() < deadline:
            time.sleep(0.2)
        assert any(e.kind is EventKind.LOOP_ACCEPTED for e in events), [e for e in events if "loop" in e.kind]
        while True:
            snap = msgspec.msgpack.decode(query(backend.endpoint, "msn/backend/graph"), type=Snapshot)
            after = get_json(backend.endpoint, "msn/backend/map")
            T_graph = graph_poses(snap)
            moved = [
                np.linalg.norm(np.array(s["T_world_submap"])[:3, 3] - np.array(b["T_world_submap"])[:3, 3])
                for s, b in zip(after["robots"]["robot"]["submaps"], submaps, strict=True)
            ]
            agree = all(
                np.allclose(np.array(s["T_world_submap"]), T_graph[("s", s["id"])], atol=1e-6)
                for s in after["robots"]["robot"]["submaps"]
            )
            if agree or time.monotonic() > deadline:
                break
            time.sleep(0.5)
        assert agree, "the mapping node's submaps must sit where the graph's anchor nodes are"
        assert max(moved) > 0.05, moved  # the loop closure moved the later submaps
        for s in after["robots"]["robot"]["submaps"]:  # each anchor node sits on its anchor keyframe
            assert np.allclose(T_graph[("s", s["id"])], T_graph[("x", s["anchor_kf"])], atol=1e-4)

    created = [e for e in events if e.kind is EventKind.SUBMAP_CREATED]
    frozen = [e for e in events if e.kind is EventKind.SUBMAP_FROZEN]
    assert len(created) == len(submaps) and len(frozen) == len(submaps) - 1

    k = frames[3].intrinsics
    req = RenderRequest(T_world_cam=pose_from_matrix(T_ref[3]), intrinsics=k)
    rendered = schema.decode(query(backend.endpoint, "msn/backend/render", schema.encode(req), 60.0), RenderReply)
    rgb, depth = rendered.rgb.to_numpy(), rendered.depth.to_numpy()
    assert rgb.shape == (k.height, k.width, 3) and rgb.dtype == np.uint8
    assert depth.shape == (k.height, k.width) and np.isfinite(depth).all()
    bad = get(backend.endpoint, "msn/backend/render", b"\x93not a request")
    assert bad.err is not None and "error" in json.loads(bad.err.payload.to_string())

    # The map cloud (what the ROS 2 bridge publishes): points on every submap's surface, in the world frame,
    # in front of the cameras that saw them.
    cloud = schema.decode(query(backend.endpoint, "msn/backend/cloud", b'{"scale": 1.0}', 60.0), MapCloud)
    pts = cloud.points.to_numpy()
    assert cloud.robots == ["robot"] and len(pts) > 0.3 * len(submaps) * k.width * k.height
    assert cloud.colours.to_numpy().shape == pts.shape and np.isfinite(pts).all()
    T_world_cam0 = T_graph[("x", 0)]
    z0 = ((pts - T_world_cam0[:3, 3]) @ T_world_cam0[:3, :3])[:, 2]
    assert np.median(z0) > 0  # the room lies ahead of the first camera, not behind it
    bad = get(backend.endpoint, "msn/backend/cloud", b'{"scale": 7}')
    assert bad.err is not None and "scale" in json.loads(bad.err.payload.to_string())["error"]

    # The ROS 2 bridge publishes it as a PointCloud2 on <ns>/map.
    from msn_backend import rmw_zenoh as rz
    from msn_backend import ros2_bridge as rb
    from msn_backend.config import Ros2Config

    got = []
    ros = zenoh.open(client_config([backend.endpoint]))  # client mode, loopback endpoint, scouting off
    session = zenoh.open(client_config([backend.endpoint]))
    sub = ros.declare_subscriber(rz.topic_key(0, "/msn/map", rz.CLOUD), lambda smp: got.append(smp.payload.to_bytes()))
    bridge = rb.Ros2Bridge(session, Ros2Config(cloud_period_s=0.0, cloud_scale=0.5))
    try:
        time.sleep(0.5)
        sent = bridge.publish_cloud()
        deadline = time.monotonic() + 10
        while not got and time.monotonic() < deadline:
            time.sleep(0.05)
    finally:
        bridge.close()
        sub.undeclare()
        session.close()
        ros.close()
    msg = rz.TYPESTORE.deserialize_cdr(got[-1], rz.CLOUD)
    assert sent > 0 and msg.width == sent and msg.header.frame_id == "map" and len(msg.data) == 16 * sent

    # The exported MCAP holds the same cloud, from the submaps the mapping node saved at shutdown.
    from msn_backend.inspect import load_run
    from msn_backend.ros2_export import export_mcap

    backend.stop()
    summary = export_mcap(load_run(backend.run_dir), tmp_path / "session.mcap", cloud_scale=0.5)
    assert summary["messages"]["/msn/map"] == 1
    with AnyReader([tmp_path / "session.mcap"], default_typestore=rz.TYPESTORE) as reader:
        (exported,) = [reader.deserialize(raw, c.msgtype) for c, _, raw in reader.messages() if c.topic == "/msn/map"]
    xyz = np.frombuffer(bytes(exported.data), dtype=[("xyz", "<f4", 3), ("rgb", "<u4")])["xyz"]
    live = np.frombuffer(bytes(msg.data), dtype=[("xyz", "<f4", 3), ("rgb", "<u4")])["xyz"]
    assert abs(len(xyz) - len(live)) <= 0.1 * len(live)  # the same submaps, seen the same way
    assert np.linalg.norm(np.median(xyz, axis=0) - np.median(live, axis=0)) < 0.1


def get_json(endpoint: str, key: str) -> dict:
    return json.loads(query(endpoint, key, timeout_s=60.0))


def wait_for_map(endpoint: str, keyframes: int, timeout: float = 60.0) -> dict:
    """The mapping node's state once it has taken every keyframe."""
    deadline = time.monotonic() + timeout
    while True:
        state = get_json(endpoint, "msn/backend/map")
        robot = state["robots"].get("robot")
        if robot and sum(s["keyframes"] for s in robot["submaps"]) >= keyframes:
            return state
        if time.monotonic() > deadline:
            raise AssertionError(f"the mapping node took too few keyframes: {state}")
        time.sleep(0.2)


def graph_poses(snap: Snapshot) -> dict[tuple[str, int], np.ndarray]:
    from factors.keys import KeyScheme

    keys = KeyScheme(snap.robots)
    rows = np.frombuffer(snap.poses).reshape(-1, 7)
    out = {}
    for key, row in zip(snap.keys, rows, strict=True):
        kind, _robot, index = keys.decode(key)
        T = pose3_from_msg(schema.Pose(t=row[:3].tolist(), q=row[3:].tolist())).matrix()
        out[(kind, index)] = T
    return out
