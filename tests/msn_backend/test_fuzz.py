"""Property-based fuzzing of the wire decoders and of ``Backend.submit``: whatever arrives, the only failure
allowed is the project's own refusal (SchemaError, InputRejected), and the backend keeps working after it."""

from __future__ import annotations

import contextlib
import math

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from msn_backend import schema
from msn_backend.backend import Backend, InputRejected
from msn_backend.schema import Array, Keyframe, LoopCandidate, Pose, PosePrior, RelativeKind, RelativePose, SchemaError

INBOUND = [Keyframe, RelativePose, LoopCandidate, PosePrior]
FUZZ = settings(max_examples=300, deadline=None, database=None, suppress_health_check=[HealthCheck.too_slow])

floats = st.one_of(
    st.floats(-1e3, 1e3),
    st.sampled_from([0.0, -0.0, 1e-300, 1e300, -1e300, math.inf, -math.inf, math.nan]),
)
ints = st.one_of(st.integers(-3, 12), st.sampled_from([2**47, 2**48, 2**63 - 1, -(2**63)]))
names = st.one_of(st.sampled_from(["r1", "r2", "", "r1/in", "*", "é"]), st.text(max_size=8))
sources = st.sampled_from(["fe-r1", "fe-r2", "other", ""])
finite3 = st.lists(st.floats(-1e3, 1e3), min_size=3, max_size=3)
identity = st.just([0.0, 0.0, 0.0, 1.0])
poses = st.builds(  # mostly valid, so that much of what is drawn gets past the wire's validation
    Pose,
    t=st.one_of(finite3, finite3, st.lists(floats, min_size=2, max_size=4)),
    q=st.one_of(identity, identity, st.lists(floats, min_size=3, max_size=5)),
)
good_cov = st.just(np.diag([1e-2] * 3 + [1e-1] * 3).ravel().tolist())
covariances = st.one_of(
    good_cov,
    good_cov,
    st.lists(floats, min_size=0, max_size=40),
    st.lists(floats, min_size=36, max_size=36),
)
arrays = st.builds(
    Array,
    dtype=st.sampled_from(["float32", "float64", "uint8", "int64", "object", "<f4", ""]),
    shape=st.lists(st.sampled_from([-1, 0, 1, 2, 3, 128, 2**32]), max_size=3),
    data=st.binary(max_size=64),
)
header = dict(source=sources, seq=st.integers(-2, 30), stamp_ns=ints, robot=st.sampled_from(["r1", "r2"]))
messages = st.one_of(
    st.builds(Keyframe, id=ints, T_world_cam=poses, descriptor=st.one_of(st.none(), arrays), **header),
    st.builds(
        RelativePose,
        kind=st.sampled_from(list(RelativeKind)),
        from_id=ints,
        to_id=ints,
        T_from_to=poses,
        covariance=covariances,
        from_robot=st.sampled_from(["", "r1", "r2", "r3"]),
        **header,
    ),
    st.builds(LoopCandidate, query_id=ints, match_id=ints, score=floats, match_robot=names, **header),
    st.builds(PosePrior, id=ints, T_world_cam=poses, covariance=covariances, **header),
)


@FUZZ
@given(data=st.binary(max_size=256), kind=st.sampled_from(INBOUND), version=st.integers(0, 3))
def test_any_bytes_decode_or_are_refused(data, kind, version):
    encoding = f"application/msgpack;msn.{kind.__name__}/{version}"
    with contextlib.suppress(SchemaError):
        schema.decode_with_encoding(data, encoding, max_bytes=1 << 20)


@FUZZ
@given(msg=messages, cut=st.integers(0, 64), flip=st.integers(0, 255))
def test_mutated_messages_decode_or_are_refused(msg, cut, flip):
    raw = bytearray(schema.encode(msg))
    raw[cut % len(raw)] ^= flip
    for data in (bytes(raw), bytes(raw[: len(raw) - cut])):
        with contextlib.suppress(SchemaError):
            schema.decode(data, type(msg))


@settings(
    max_examples=60,
    deadline=None,
    database=None,
    # cfg: the same for every example
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture],
)
@given(stream=st.lists(messages, min_size=1, max_size=25))
def test_submit_takes_or_refuses_anything_valid_on_the_wire(cfg, stream):
    """Every message that passes the wire's validation is accepted, a duplicate, or refused with a reason; the
    graph commits after every one, and a good keyframe still goes in at the end."""
    cfg.refinement.enabled = False
    b = Backend.create(cfg, None, workers=False)
    try:
        for msg in stream:
            try:
                schema.validate(msg)
            except SchemaError:
                continue
            with contextlib.suppress(InputRejected, SchemaError):
                b.submit(msg)
            b.commit()
        origin = Pose(t=[0.0] * 3, q=[0.0, 0.0, 0.0, 1.0])
        probe = Keyframe(source="probe", seq=0, stamp_ns=1, robot="probe", id=0, T_world_cam=origin)
        assert b.submit(probe).value == "accepted"
        b.commit()
        assert b.core.has_key(b.keys.pose("probe", 0))
    finally:
        b.close()


def test_the_fuzzers_reach_the_backend():
    """A fuzzer that never produces a valid message tests nothing: enough of what it draws passes validation."""
    valid: list[bool] = []

    # Derandomized: the share of valid draws varies between random runs (15 of 200 once), and this is a check
    # of the strategy, not a search for bugs.
    @settings(max_examples=200, deadline=None, database=None, derandomize=True)
    @given(msg=messages)
    def draw(msg):
        try:
            schema.validate(msg)
            valid.append(True)
        except SchemaError:
            valid.append(False)

    draw()
    assert sum(valid) >= 20, (sum(valid), len(valid))
