"""The node's outgoing estimates, built from a real graph: per robot, in id order, the same poses whether a few keys
are asked for one by one or the whole map in one vectorized pass."""

import numpy as np

from msn_backend.backend import Backend
from msn_backend.node.outputs import estimates
from msn_backend.schema import Keyframe, Pose, PoseUpdate, RelativeKind, RelativePose


def test_a_few_poses_and_the_whole_map_give_the_same_estimates(cfg):
    b = Backend.create(cfg, None, workers=False)
    cov = np.diag([1e-2] * 6).ravel().tolist()
    seq = iter(range(1000))
    for robot in ("r1", "r2"):
        for i in range(20):
            b.submit(Keyframe(source=robot, seq=next(seq), stamp_ns=i + 1, robot=robot, id=i,
                              T_world_cam=Pose(t=[float(i), 0.0, 0.0], q=[0.0, 0.0, 0.0, 1.0])))  # fmt: skip
            if i:
                step = Pose(t=[1.0, 0.1, 0.0], q=[0.0, 0.0, 0.0, 1.0])
                odo = dict(kind=RelativeKind.ODOMETRY, from_id=i - 1, to_id=i, T_from_to=step, covariance=cov)
                b.submit(RelativePose(source=robot, seq=next(seq), stamp_ns=i + 1, robot=robot, **odo))
        b.commit()
    keys = b.core.keys()
    whole = estimates(b.core, b.keys, b.submap_anchors, b.core.version, keys)
    assert [(o.robot, o.kind) for o in whole] == [("r1", "poses"), ("r2", "poses")]
    assert all(isinstance(o.msg, PoseUpdate) and o.msg.ids == list(range(20)) for o in whole)
    few_keys = [b.keys.pose("r2", 3), b.keys.pose("r1", 17)]
    few = estimates(b.core, b.keys, b.submap_anchors, b.core.version, few_keys)  # 2 of 40: one by one
    assert [(o.robot, o.msg.ids) for o in few] == [("r1", [17]), ("r2", [3])]
    by_robot = {o.robot: o.msg.poses.to_numpy() for o in whole}
    for o in few:
        assert np.allclose(o.msg.poses.to_numpy()[0], by_robot[o.robot][o.msg.ids[0]], atol=1e-9)
    b.close()
