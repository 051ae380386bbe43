"""``msn-frontend replay`` into a real backend process over Zenoh on loopback."""

import json

import numpy as np
import pytest

from frontends.datasets import MissingImage
from frontends.readers import open_dataset
from frontends.replay import PoseSource, ReplayConfig, replay
from msn_backend.wire import query
from tests.conftest import DATA

LIVING_ROOM = DATA / "rgbd" / "open3d_livingroom1_clean_micro"
pytestmark = pytest.mark.timeout(300)


def backend_state(endpoint: str) -> dict:
    return json.loads(query(endpoint, "msn/backend/state"))


@pytest.mark.parametrize("poses", [PoseSource.TRACK, PoseSource.REFERENCE])
def test_replay_ends_with_every_keyframe_acknowledged(backend_process, poses):
    if not LIVING_ROOM.is_dir():
        pytest.skip(f"{LIVING_ROOM} not present (real data lives in ../shared/data)")
    backend = backend_process()
    frames = open_dataset(LIVING_ROOM, end=40)
    summary = replay(frames, [backend.endpoint], ReplayConfig(poses=poses))
    assert summary.all_acked and summary.frames == 40
    assert 5 <= summary.keyframes <= 40 and len(summary.keyframe_frames) == summary.keyframes
    state = backend_state(backend.endpoint)
    assert state["poses"] == summary.keyframes and state["submaps"] >= 1
    assert state["rejected"] == 0
    if poses is PoseSource.TRACK:  # odometry between consecutive keyframes, local loops besides
        assert state["factors_by_kind"]["odometry"] >= summary.keyframes - 1
    else:
        assert state["factors_by_kind"] == {"prior": 1, "odometry": summary.keyframes - 1, "submap_anchor": 1}


def test_replay_says_what_is_missing(backend_process):
    nerf = DATA / "images" / "instant_ngp_fox"
    if not nerf.is_dir():
        pytest.skip(f"{nerf} not present")
    backend = backend_process()
    frames = open_dataset(nerf, end=3, missing=MissingImage.SKIP)  # RGB only: the RGB-D tracker cannot run on it
    with pytest.raises(ValueError, match="needs depth"):
        replay(frames, [backend.endpoint], ReplayConfig(poses=PoseSource.TRACK))


def test_stereo_frames_are_tracked_on_their_rectified_left_camera():
    from frontends.replay import Replayer
    from tests.frontends.test_stereo import pair

    frame = pair(2.0)  # no depth, an unrectified right image
    counter = iter(range(100))
    msgs, T = Replayer(ReplayConfig()).step(frame, lambda: next(counter))
    (kf,) = msgs  # the first frame is keyframe 0
    assert kf.depth is not None and kf.intrinsics != frame.intrinsics  # stereo depth, rectified camera
    assert not np.allclose(T[:3, :3], np.eye(3), atol=1e-3)  # the rectified camera's pose, not the raw one
