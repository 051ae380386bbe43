import numpy as np
import pytest

from msn_backend.loops.index import DescriptorIndex


def unit(v):
    v = np.asarray(v, dtype=np.float32)
    return v / np.linalg.norm(v)


def test_query_finds_similar_and_skips_recent_own_keyframes():
    rng = np.random.default_rng(0)
    base = rng.normal(size=64)
    index = DescriptorIndex()
    index.add("a", 0, base + 0.1 * rng.normal(size=64))  # the same place, long ago
    for i in range(1, 40):
        index.add("a", i, rng.normal(size=64))  # unrelated places
    index.add("a", 40, base)  # the same place, just now: inside the temporal gap
    index.add("b", 7, base + 0.1 * rng.normal(size=64))  # another robot was here
    found = index.query("a", base, k=5, min_score=0.75, temporal_gap=5)
    assert {(m.robot, m.kf_id) for m in found} == {("a", 0), ("b", 7)}
    assert all(m.score >= 0.75 for m in found)
    assert found == sorted(found, key=lambda m: -m.score)
    # Another robot's recent keyframes are not excluded by our temporal gap.
    assert ("a", 40) in {(m.robot, m.kf_id) for m in index.query("b", base, k=5, min_score=0.75, temporal_gap=5)}


def test_top_k_threshold_and_growth():
    rng = np.random.default_rng(1)
    index = DescriptorIndex(capacity=2)
    q = unit(rng.normal(size=16))
    for i in range(100):  # grows past its capacity
        index.add("r", i, q + 0.05 * i * rng.normal(size=16))
    found = index.query("r", q, k=3, min_score=0.9, temporal_gap=0)
    assert len(found) == 3 and [m.kf_id for m in found][0] == 0
    assert index.query("r", q, k=3, min_score=1.01, temporal_gap=0) == []


def test_rejects_bad_descriptors():
    index = DescriptorIndex()
    index.add("r", 0, np.ones(8))
    with pytest.raises(ValueError, match="dimensions"):
        index.add("r", 1, np.ones(9))
    with pytest.raises(ValueError, match="non-zero"):
        index.add("r", 1, np.zeros(8))
