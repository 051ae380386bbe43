"""One test per bad-input case: each is rejected with a SchemaError naming the field and the reason."""

import math

import msgspec
import numpy as np
import pytest

from msn_backend import schema
from msn_backend.schema import (
    Array,
    Keyframe,
    LocalFeatures,
    Pose,
    PosePrior,
    RelativeKind,
    RelativePose,
    SchemaError,
)

IDENTITY = Pose(t=[0.0, 0.0, 0.0], q=[0.0, 0.0, 0.0, 1.0])
COV = np.diag([0.01] * 3 + [0.1] * 3).ravel().tolist()


def rel(**kw):
    base = dict(
        source="fe",
        seq=0,
        stamp_ns=1,
        robot="r1",
        kind=RelativeKind.ODOMETRY,
        from_id=0,
        to_id=1,
        T_from_to=IDENTITY,
        covariance=COV,
    )
    base.update(kw)
    return RelativePose(**base)


def kf(**kw):
    base = dict(source="fe", seq=0, stamp_ns=1, robot="r1", id=0, T_world_cam=IDENTITY)
    base.update(kw)
    return Keyframe(**base)


def roundtrip(msg):
    return schema.decode(schema.encode(msg), type(msg))


def reject(msg, field, reason):
    with pytest.raises(SchemaError) as exc:
        roundtrip(msg)
    assert exc.value.field == field
    assert reason in exc.value.reason
    assert type(msg).__name__ in str(exc.value)


def test_valid_messages_roundtrip():
    feats = LocalFeatures(
        keypoints=Array.from_numpy(np.zeros((4, 2), np.float32)),
        descriptors=Array.from_numpy(np.ones((4, 8), np.uint8)),
    )
    for msg in [
        rel(),
        kf(descriptor=Array.from_numpy(np.ones(16, np.float32)), features=feats),
        PosePrior(source="g", seq=3, stamp_ns=2, robot="r1", id=0, T_world_cam=IDENTITY, covariance=COV),
    ]:
        assert roundtrip(msg) == msg


def test_array_roundtrip():
    a = np.arange(12, dtype=np.float32).reshape(3, 4)
    np.testing.assert_array_equal(Array.from_numpy(a).to_numpy(), a)


def test_nan_translation():
    reject(rel(T_from_to=Pose(t=[0.0, math.nan, 0.0], q=[0, 0, 0, 1.0])), "T_from_to.t[1]", "finite")


def test_inf_covariance():
    cov = list(COV)
    cov[7] = math.inf
    reject(rel(covariance=cov), "covariance[7]", "finite")


def test_non_unit_quaternion():
    reject(kf(T_world_cam=Pose(t=[0.0, 0, 0], q=[0.0, 0, 0, 1.1])), "T_world_cam.q", "unit norm")


def test_asymmetric_covariance():
    cov = np.diag([0.01] * 6)
    cov[0, 1] = 1e-3
    reject(rel(covariance=cov.ravel().tolist()), "covariance", "not symmetric")


def test_not_positive_definite_covariance():
    cov = np.diag([0.01] * 5 + [-0.01])
    reject(rel(covariance=cov.ravel().tolist()), "covariance", "not positive definite")


def test_wrong_covariance_size():
    reject(rel(covariance=COV[:35]), "covariance", "expected 36")


def test_wrong_translation_size():
    reject(rel(T_from_to=Pose(t=[0.0, 0.0], q=[0, 0, 0, 1.0])), "T_from_to.t", "expected 3")


def test_wrong_array_byte_count():
    bad = Array(dtype="float32", shape=[4], data=b"\0" * 15)
    reject(kf(descriptor=bad), "descriptor.data", "needs 16 bytes")


def test_an_array_whose_shape_product_overflows_is_refused():
    """2^32 x 2^32 wraps around in int64 arithmetic (to 0 bytes); the check must see the true size."""
    reject(kf(descriptor=Array(dtype="float32", shape=[2**32, 2**32], data=b"")), "descriptor.data", "needs")
    reject(kf(descriptor=Array(dtype="uint8", shape=[2**63 + 1], data=b"")), "descriptor.data", "needs")


def test_invalid_utf8_in_a_string_field_is_refused():
    raw = schema.encode(kf(source="fe\u00e9"))
    bad = raw.replace("fe\u00e9".encode(), b"fe\xff\xfe", 1)
    assert bad != raw
    with pytest.raises(SchemaError) as exc:
        schema.decode(bad, Keyframe)
    assert "UTF-8" in exc.value.reason


def test_feature_rows_mismatch():
    feats = LocalFeatures(
        keypoints=Array.from_numpy(np.zeros((4, 2), np.float32)),
        descriptors=Array.from_numpy(np.ones((3, 8), np.uint8)),
    )
    reject(kf(features=feats), "features.descriptors", "3 rows for 4 keypoints")


def test_unknown_version_field():
    reject(rel(version=2), "version", "unknown schema version 2")


def test_unknown_major_in_encoding():
    data = schema.encode(rel())
    with pytest.raises(SchemaError, match="major version 9"):
        schema.decode_with_encoding(data, "application/msgpack;msn.RelativePose/9")
    assert schema.decode_with_encoding(data, schema.encoding_of(RelativePose)) == rel()


def test_wrong_type_names_field():
    data = msgspec.msgpack.encode({**msgspec.structs.asdict(rel()), "from_id": "zero"})
    with pytest.raises(SchemaError) as exc:
        schema.decode(data, RelativePose)
    assert exc.value.field == "from_id"


def test_random_bytes_and_truncation():
    with pytest.raises(SchemaError):
        schema.decode(b"\xc1\xff\x00garbage", RelativePose)
    with pytest.raises(SchemaError):
        schema.decode(schema.encode(rel())[:-5], RelativePose)


def test_oversized_payload():
    with pytest.raises(SchemaError, match="exceeds the limit"):
        schema.decode(schema.encode(rel()), RelativePose, max_bytes=10)


def test_self_loop_and_negative_ids():
    reject(rel(to_id=0), "to_id", "two different keyframes")
    reject(rel(from_id=-1), "from_id", ">= 0")


def test_bad_robot_name():
    reject(rel(robot="r 1"), "robot", "robot names")


def test_pose_update_arrays():
    from msn_backend.schema import PoseUpdate

    rows = np.array([[1.0, 2, 3, 0, 0, 0, 1], [0, 0, 0, 0, 0, 1, 0]])
    u = PoseUpdate(graph_version=3, robot="r1", ids=[4, 5], poses=Array.from_numpy(rows))
    back = roundtrip(u)
    np.testing.assert_array_equal(back.pose_of()[5], rows[1])
    reject(PoseUpdate(graph_version=3, robot="r1", ids=[4], poses=Array.from_numpy(rows)), "poses", "2 poses for 1")
    bad = rows.copy()
    bad[0, 6] = 2.0
    reject(PoseUpdate(graph_version=3, robot="r1", ids=[4, 5], poses=Array.from_numpy(bad)), "poses", "unit norm")


def test_numpy_scalars_and_arrays_are_taken_wherever_numbers_are():
    import numpy as np

    from msn_backend.schema import Pose, RelativeKind, RelativePose, canonical, decode, encode

    plain = RelativePose(source="fe", seq=3, stamp_ns=10, robot="r1", kind=RelativeKind.ODOMETRY, from_id=0,
                         to_id=1, T_from_to=Pose(t=[1.0, 0.0, 0.0], q=[0.0, 0.0, 0.0, 1.0]),
                         covariance=np.diag([1e-2] * 6).ravel().tolist())  # fmt: skip
    numpy_made = RelativePose(source="fe", seq=np.int64(3), stamp_ns=np.int64(10), robot="r1",
                              kind=RelativeKind.ODOMETRY, from_id=np.int32(0), to_id=np.uint16(1),
                              T_from_to=Pose(t=np.array([1.0, 0.0, 0.0]), q=np.array([0.0, 0.0, 0.0, 1.0])),
                              covariance=list(np.diag([np.float64(1e-2)] * 6).ravel()))  # fmt: skip
    assert encode(numpy_made) == encode(plain)
    assert canonical(numpy_made) == plain == decode(encode(numpy_made), RelativePose)
