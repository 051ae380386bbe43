import dataclasses

import msgspec
import numpy as np
import pytest
from evo.tools import file_interface

from factors.builders import pose_rows
from factors.records import FactorKind
from msn_backend import schema
from msn_backend.backend import Backend, InputRejected, SubmitStatus
from msn_backend.bench.pgo import encoded_stream, feed
from msn_backend.schema import EventKind, Keyframe, Pose, RelativeKind, RelativePose
from tests.conftest import data_file

IDENTITY = Pose(t=[0.0, 0.0, 0.0], q=[0.0, 0.0, 0.0, 1.0])
COV = np.diag([1e-2] * 3 + [1e-1] * 3).ravel().tolist()


def kf(seq, kf_id, robot="r1", x=0.0):
    return Keyframe(
        source=f"fe-{robot}",
        seq=seq,
        stamp_ns=kf_id * 10**8,
        robot=robot,
        id=kf_id,
        T_world_cam=Pose(t=[x, 0.0, 0.0], q=[0.0, 0.0, 0.0, 1.0]),
    )


def odo(seq, a, b, robot="r1", kind=RelativeKind.ODOMETRY, **kw):
    return RelativePose(
        source=f"fe-{robot}",
        seq=seq,
        stamp_ns=b * 10**8,
        robot=robot,
        kind=kind,
        from_id=a,
        to_id=b,
        T_from_to=Pose(t=[1.0, 0.0, 0.0], q=[0.0, 0.0, 0.0, 1.0]),
        covariance=COV,
        **kw,
    )


def test_duplicates_and_rejections_lose_nothing(cfg):
    b = Backend.create(cfg, None, workers=False)
    assert b.submit(kf(0, 0)) is SubmitStatus.ACCEPTED
    assert b.submit(kf(0, 0)) is SubmitStatus.DUPLICATE
    with pytest.raises(InputRejected, match="unknown keyframe r1/7"):
        b.submit(odo(1, 0, 7))
    assert b.submit(kf(2, 1, x=1.0)) is SubmitStatus.ACCEPTED
    assert b.submit(odo(3, 0, 1)) is SubmitStatus.ACCEPTED
    with pytest.raises(InputRejected, match="different content"):
        b.submit(kf(4, 1, x=5.0))
    b.commit()
    assert len(b.core.keys()) == 2
    np.testing.assert_allclose(b.core.pose(b.keys.pose("r1", 1)).translation(), [1.0, 0, 0], atol=1e-6)
    rejected = [e for e in b.events if e.kind is EventKind.INPUT_REJECTED]
    assert len(rejected) == 2 and rejected[0].seq == 1
    # seq 1 and 4 were rejected, so the ack stops below them: the front-end keeps them and may re-send.
    assert b.acked("fe-r1") == 0
    b.close()


def test_ids_and_robots_the_key_scheme_cannot_hold_are_refused_and_the_rest_is_kept(cfg):
    """A front-end using nanosecond stamps as ids, or a 63rd robot: refused with a reason, nothing else lost."""
    from factors.keys import ROBOT_LABELS

    b = Backend.create(cfg, None, workers=False)
    assert b.submit(kf(0, 0)) is SubmitStatus.ACCEPTED
    with pytest.raises(InputRejected, match=r"id: index \d+ outside"):
        b.submit(msgspec.structs.replace(kf(1, 1), id=1_700_000_000_000_000_000))
    for i in range(1, len(ROBOT_LABELS)):
        assert b.submit(kf(0, 0, robot=f"r{i + 1}")) is SubmitStatus.ACCEPTED
    with pytest.raises(InputRejected, match="more than"):
        b.submit(kf(0, 0, robot="one-too-many"))
    assert b.submit(kf(2, 1, x=1.0)) is SubmitStatus.ACCEPTED
    assert b.submit(odo(3, 0, 1)) is SubmitStatus.ACCEPTED
    b.commit()
    assert len(b.core.keys()) == len(ROBOT_LABELS) + 1
    assert [e.details["field"] for e in b.events if e.kind is EventKind.INPUT_REJECTED] == ["id", "id"]
    b.close()


def test_out_of_order_odometry_resolves(cfg):
    b = Backend.create(cfg, None, workers=False)
    for seq, m in enumerate([kf(0, 0), kf(1, 1), kf(2, 2), odo(3, 1, 2), odo(4, 0, 1)]):
        b.submit(m)
        if seq == 3:
            b.commit()
            assert not b.core.has_key(b.keys.pose("r1", 2))  # waits for a link to the graph
    b.commit()
    np.testing.assert_allclose(b.core.pose(b.keys.pose("r1", 2)).translation(), [2.0, 0, 0], atol=1e-6)
    b.close()


def test_two_robots_joined_by_an_inter_robot_loop(cfg):
    cfg.graph.loop_kernel = cfg.graph.loop_kernel.NONE
    # The joining itself, with one loop: gated, a lone loop between two robots would wait for PCM's company.
    cfg.loops.trust_frontend_loops = True
    b = Backend.create(cfg, None, workers=False)
    msgs = [
        kf(0, 0, "a"),
        kf(1, 1, "a", 1.0),
        odo(2, 0, 1, "a"),
        kf(0, 0, "b", 2.3),
        kf(1, 1, "b", 3.3),
        odo(2, 0, 1, "b"),
    ]
    for m in msgs:
        b.submit(m)
    b.commit()
    loop = odo(3, 1, 0, "b", kind=RelativeKind.LOOP, from_robot="a")  # a/1 -> b/0 is one metre
    b.submit(loop)
    b.commit()
    pb0 = b.core.pose(b.keys.pose("b", 0)).translation()
    np.testing.assert_allclose(pb0, [2.0, 0, 0], atol=1e-6)
    assert not any(r.kind.value == "prior" and r.keys == [b.keys.pose("b", 0)] for r in b.core.records)
    b.close()


def test_session_directory(cfg, tmp_path):
    path = data_file("posegraphs/tinyGrid3D/tinyGrid3D.g2o")
    run = tmp_path / "run"
    b = Backend.create(cfg, run)
    feed(b, encoded_stream(path, cfg))
    b.flush()
    assert b.acked("graph-replay") == b.stats.messages - 1
    summary = b.close()
    assert (run / "config.yaml").is_file() and (run / "journal.msnj").is_file() and (run / "summary.json").is_file()
    snap = b.session.latest_snapshot()
    assert snap is not None and len(snap.records) == summary["factors"] and len(snap.keys) == summary["poses"]
    traj = file_interface.read_tum_trajectory_file(str(run / "trajectory_robot.tum"))
    assert traj.num_poses == summary["poses"]
    est = b.core.estimate()
    np.testing.assert_allclose(traj.positions_xyz[-1], est.atPose3(b.keys.pose("robot", 8)).translation(), atol=1e-6)
    with pytest.raises(Exception, match="not empty"):
        Backend.create(cfg, run)


def test_periodic_snapshots_come_when_housekeeping_runs_only_now_and_then(cfg, tmp_path):
    """serve defers housekeeping while input keeps coming: the snapshot cadence must not depend on running it
    after the very update whose count is a multiple of ``snapshot_every_updates``."""
    storage = dataclasses.replace(cfg.storage, snapshot_every_updates=4, snapshots_kept=100)
    b = Backend.create(dataclasses.replace(cfg, storage=storage), tmp_path / "run", workers=False)
    b.submit(kf(0, 0))
    b.commit(housekeeping=False)
    for i in range(1, 16):
        b.submit(kf(2 * i - 1, i, x=float(i)))
        b.submit(odo(2 * i, i - 1, i))
        b.commit(housekeeping=False)
        if i % 3 == 0:
            b.housekeeping()
    assert b.stats.updates == 16  # housekeeping ran after updates 4, 7, 10, 13 and 16
    # Every housekeeping at least 4 updates after the last snapshot writes one: at 4, 10 and 16 (a modulo
    # would have caught 4 and 16 only).
    assert len(b.session.snapshots()) == 3
    b.close()


def test_wire_roundtrip_into_backend(cfg):
    """Messages go through encode/decode exactly as they would arrive over Zenoh."""
    b = Backend.create(cfg, None, workers=False)
    for m in [kf(0, 0), kf(1, 1, x=1.0), odo(2, 0, 1)]:
        raw = schema.encode(m)
        b.submit(schema.decode_with_encoding(raw, schema.encoding_of(type(m))), raw=raw)
    assert b.commit() is not None
    b.close()


def test_reused_seq_with_different_content_is_rejected(cfg):
    b = Backend.create(cfg, None, workers=False)
    b.submit(kf(0, 0))
    assert b.submit(kf(0, 0)) is SubmitStatus.DUPLICATE  # an exact re-send is fine
    with pytest.raises(InputRejected, match="already used by a different message"):
        b.submit(kf(0, 3, x=3.0))
    assert (("r1", 3) not in b.keyframes) and b.stats.rejected == 1
    b.close()


def test_replayed_messages_are_acknowledged_after_resume(cfg, tmp_path):
    cfg.refinement.enabled = False
    run = tmp_path / "run"
    b = Backend.create(cfg, run)
    for m in [kf(0, 0), kf(1, 1, x=1.0), odo(2, 0, 1)]:
        b.submit(m)
    b.commit()
    b.flush()
    b.journal.close()  # a crash: no close()
    resumed = Backend.resume(run, workers=False)
    assert resumed.acked("fe-r1") == 2 and resumed.sources == {"fe-r1": "r1"}
    resumed.close()


def test_reuse_detection_memory_is_bounded(cfg, monkeypatch):
    import msn_backend.backend as backend_module

    monkeypatch.setattr(backend_module, "DIGEST_WINDOW", 5)
    b = Backend.create(cfg, None, workers=False)
    for i in range(40):
        b.submit(kf(i, i, x=float(i)))
    assert len(b._digests["fe-r1"]) <= 6
    with pytest.raises(InputRejected, match="different message"):
        b.submit(kf(38, 99, x=9.0))  # inside the window: still compared
    assert b.submit(kf(2, 77)) is SubmitStatus.DUPLICATE  # long acknowledged: a plain duplicate
    b.close()


def test_refinement_backs_off_while_it_finds_nothing(cfg):
    from msn_backend.config import Initialization
    from msn_backend.graph.refine import arrays_to_values, refine, reply_from_outcome

    cfg.refinement.min_interval_s, cfg.refinement.backoff, cfg.refinement.max_interval_s = 1.0, 2.0, 3.0
    backend = Backend.create(cfg, None, workers=False)
    feed(backend, encoded_stream(data_file("posegraphs/smallGrid3D/smallGrid3D.g2o"), cfg))

    def refine_now():
        out = refine(backend.core.records, backend.core.estimate(), Initialization.ESTIMATE, 100, 1e-9)
        backend._handle_reply(reply_from_outcome(out))

    refine_now()  # iSAM2 ends a little above the batch optimum here: this one is applied
    applied = backend.stats.refinements_applied
    assert applied == 1 and backend._refine_interval_s == 1.0
    refine_now()  # converged: nothing to apply
    assert backend.stats.refinements_applied == applied and backend._refine_interval_s == 2.0
    refine_now()
    assert backend._refine_interval_s == 3.0  # capped
    keys, rows = pose_rows(backend.core.estimate())
    rows[:, :3] += np.random.default_rng(0).normal(0.0, 0.2, (len(keys), 3))
    backend.core.reseed(arrays_to_values(keys, rows))  # knock the estimate off the optimum
    refine_now()
    assert backend.stats.refinements_applied == applied + 1 and backend._refine_interval_s == 1.0


def test_final_refinement_is_applied_whenever_it_is_better(cfg):
    """``min_improvement`` keeps the live graph from rebuilding for crumbs; the session still ends at the best."""
    cfg.refinement.min_improvement = 0.5  # no background refinement could pass this
    cfg.loops.trust_frontend_loops = True  # the refinement alone: no loop waits for a consistency check
    backend = Backend.create(cfg, None, workers=False)
    feed(backend, encoded_stream(data_file("posegraphs/smallGrid3D/smallGrid3D.g2o"), cfg))
    before = backend.core.error()
    summary = backend.close()
    assert summary["refinements_applied"] == 1
    assert backend.core.error() < before
    refined = [e for e in backend.events if e.kind is EventKind.REFINEMENT]
    assert refined and refined[-1].details["applied"] == 1


def image_kf(seq, kf_id, x, robot="r1"):
    """A keyframe with a (tiny) image: it takes part in submap allocation."""
    from frontends.datasets import encode_rgb_jpeg

    k = schema.Intrinsics(fx=2.0, fy=2.0, cx=4.0, cy=3.0, width=8, height=6)
    rgb = encode_rgb_jpeg(np.full((6, 8, 3), 128, np.uint8))
    return msgspec.structs.replace(kf(seq, kf_id, robot=robot, x=x), intrinsics=k, rgb=rgb)


def test_keyframes_with_images_anchor_submaps_in_the_graph_and_replay_the_same(cfg, tmp_path):
    run = tmp_path / "run"
    b = Backend.create(cfg, run, workers=False)
    seq = 0
    for i in range(6):  # 1 m apart along x; delta_dist 2 m opens submaps at keyframes 0 and 3
        b.submit(image_kf(seq, i, float(i)))
        if i:
            b.submit(odo(seq + 1, i - 1, i))
        seq += 2
        b.commit()
    b.submit(kf(seq, 6, x=6.0))  # pose only (a pose graph): no submap, whatever the distance
    b.submit(odo(seq + 1, 5, 6))
    b.commit()
    anchors = [r for r in b.snapshot().records if r.kind is FactorKind.SUBMAP_ANCHOR]
    assert [r.keys for r in anchors] == [
        [b.keys.pose("r1", 0), b.keys.submap("r1", 0)],
        [b.keys.pose("r1", 3), b.keys.submap("r1", 1)],
    ]
    assert b.submap_anchors == {("r1", 0): 0, ("r1", 1): 3}
    for sid, kf_id in [(0, 0), (1, 3)]:
        T_s = b.core.pose(b.keys.submap("r1", sid))
        assert T_s.equals(b.core.pose(b.keys.pose("r1", kf_id)), 1e-6)
    records = [(r.kind, r.keys) for r in b.snapshot().records]
    b.close()
    resumed = Backend.resume(run, workers=False)
    assert [(r.kind, r.keys) for r in resumed.snapshot().records] == records
    assert resumed.submap_anchors == {("r1", 0): 0, ("r1", 1): 3}
    resumed.close()
