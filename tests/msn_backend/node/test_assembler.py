"""The assembler alone: a plan refuses or not and changes nothing; applying it is what changes the state."""

import pickle

import gtsam
import msgspec
import numpy as np
import pytest

from factors.records import FactorKind
from msn_backend import schema
from msn_backend.errors import InputRejected
from msn_backend.imaging import encode_rgb_jpeg
from msn_backend.node.assembler import Assembler, KeyframeMissing
from msn_backend.schema import Keyframe, Pose, RelativeKind, RelativePose

COV = np.diag([1e-2] * 3 + [1e-1] * 3).ravel().tolist()


def kf(seq, kf_id, robot="r1", source=None):
    return Keyframe(
        source=source or f"fe-{robot}", seq=seq, stamp_ns=kf_id, robot=robot, id=kf_id,
        T_world_cam=Pose(t=[float(kf_id), 0.0, 0.0], q=[0.0, 0.0, 0.0, 1.0]),
    )  # fmt: skip


def rel(seq, a, b, robot="r1", kind=RelativeKind.ODOMETRY, source=None, to_robot=""):
    return RelativePose(
        source=source or f"fe-{robot}", seq=seq, stamp_ns=b, robot=robot, kind=kind, from_id=a, to_id=b,
        to_robot=to_robot, T_from_to=Pose(t=[1.0, 0.0, 0.0], q=[0.0, 0.0, 0.0, 1.0]), covariance=COV,
    )  # fmt: skip


def image_kf(seq, kf_id, robot="r1"):
    """A keyframe with a (tiny) image: it takes part in submap allocation."""
    k = schema.Intrinsics(fx=2.0, fy=2.0, cx=4.0, cy=3.0, width=8, height=6)
    rgb = encode_rgb_jpeg(np.full((6, 8, 3), 128, np.uint8))
    return msgspec.structs.replace(kf(seq, kf_id, robot=robot), intrinsics=k, rgb=rgb)


@pytest.fixture
def asm(cfg):
    return Assembler(cfg.graph, cfg.submaps, trust_frontend_loops=True, check_descriptor=lambda d: None)


def state(a: Assembler) -> bytes:
    return pickle.dumps({k: v for k, v in vars(a).items() if k != "check_descriptor"})


def take(a: Assembler, msg):
    """Plan and apply, checking that the plan alone left everything as it was."""
    before = state(a)
    plan = a.plan(msg)
    assert state(a) == before
    a.apply(plan)
    return plan


def test_a_plan_changes_nothing_whether_it_refuses_or_not(asm):
    take(asm, kf(0, 0))
    take(asm, kf(1, 1))
    take(asm, rel(2, 0, 1))
    refused = [
        kf(3, 5, source="intruder"),  # robot r1's keyframes come from fe-r1
        rel(4, 0, 1, source="intruder"),  # and so does its odometry
        rel(5, 1, 9),  # keyframe 9 is unknown
        kf(6, 2**48),  # beyond what the key scheme holds
        msgspec.structs.replace(kf(7, 1), stamp_ns=99),  # keyframe 1 again, with other content
    ]
    for msg in refused:
        before = state(asm)
        with pytest.raises(InputRejected) as info:
            asm.plan(msg)
        assert state(asm) == before, msg
        assert info.value.reason
    assert isinstance(pytest.raises(InputRejected, asm.plan, rel(8, 1, 9)).value, KeyframeMissing)
    # A new robot's first keyframe with an image opens its first submap: planned without making its allocator.
    plan = take(asm, image_kf(10, 0, robot="r3"))
    assert [r.kind for r in plan.records] == [FactorKind.PRIOR, FactorKind.SUBMAP_ANCHOR]
    assert asm.submap_anchors == {("r3", 0): 0}
    # A loop from another source between r1's keyframes is taken.
    assert [r.kind for r in take(asm, rel(9, 1, 0, kind=RelativeKind.LOOP, source="detector")).records] == [
        FactorKind.LOOP
    ]


def test_what_refers_to_a_refused_keyframe_is_refused_for_good(asm):
    take(asm, kf(0, 0))
    asm.refuse_keyframe("r1", 1, "fe-r1#1")
    with pytest.raises(InputRejected, match=r"keyframe r1/1 was refused \(as fe-r1#1\)") as info:
        asm.plan(rel(2, 0, 1))
    assert info.value.final and not isinstance(info.value, KeyframeMissing)


def test_records_are_numbered_in_the_order_plans_are_applied(asm):
    ids = []
    for msg in [kf(0, 0), kf(1, 1), rel(2, 0, 1), kf(3, 0, robot="r2"), kf(4, 1, robot="r2"), rel(5, 0, 1, "r2")]:
        ids += [r.id for r in take(asm, msg).records]
    assert ids + [asm.take_id()] == list(range(len(ids) + 1))
    plan = asm.plan(rel(6, 1, 0, kind=RelativeKind.LOOP))
    asm.take_id()  # another record took the plan's id meanwhile: the plan is stale
    with pytest.raises(AssertionError):
        asm.apply(plan)


def test_records_in_any_order_resolve_in_one_update(asm):
    """Odometry whose start pose is not in the graph yet waits, and goes in with the edge that places it."""
    for msg in [kf(0, 0), kf(1, 1), kf(2, 2), kf(3, 3)]:
        take(asm, msg)
    for msg in [rel(4, 2, 3), rel(5, 1, 2), rel(6, 0, 1)]:
        take(asm, msg)
    ready, values = asm.ready(lambda k: False, lambda k: gtsam.Pose3())
    assert [r.kind for r in ready] == [FactorKind.PRIOR] + [FactorKind.ODOMETRY] * 3
    assert not asm.waiting
    xs = sorted(v.translation()[0] for v in values.values())
    np.testing.assert_allclose(xs, [0.0, 1.0, 2.0, 3.0])


def test_a_robot_joins_the_map_and_loses_its_weak_prior_once_a_loop_ties_it(asm):
    for msg in [kf(0, 0), kf(1, 0, robot="r2")]:
        take(asm, msg)
    ready, _ = asm.ready(lambda k: False, lambda k: gtsam.Pose3())
    weak = ready[1].id
    kept, drop, joined = asm.join(ready)
    assert (len(kept), drop, joined) == (2, [], [])
    assert not asm.same_frame("r1", "r2")
    take(asm, rel(2, 0, 0, robot="r1", kind=RelativeKind.LOOP, source="detector", to_robot="r2"))
    ready, _ = asm.ready(lambda k: True, lambda k: gtsam.Pose3())
    kept, drop, joined = asm.join(ready)
    assert (drop, joined) == ([weak], ["r2"])
    assert asm.same_frame("r1", "r2")
