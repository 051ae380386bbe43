import dataclasses

import msgspec
import numpy as np
import pytest
from evo.tools import file_interface

from benchmarks.pgo import encoded_stream, feed
from factors.builders import pose_rows
from factors.records import FactorKind
from msn_backend import backend as backend_module
from msn_backend import schema
from msn_backend.backend import Backend, InputRejected, SubmitStatus
from msn_backend.inspect import error_history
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


def two_poses(b: Backend) -> Backend:
    """Keyframes 0 and 1 of r1 with the odometry between them, committed (seqs 0-2)."""
    for m in [kf(0, 0), kf(1, 1, x=1.0), odo(2, 0, 1)]:
        b.submit(m)
    b.commit()
    return b


def test_duplicates_and_rejections_lose_nothing(cfg, monkeypatch):
    monkeypatch.setattr(backend_module, "UNKNOWN_KEYFRAME_WAIT_S", 0.0)  # an unknown keyframe: refused for good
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
    # seq 1 and 4 were refused for good: the ack covers them (the front-end drops them), a re-send of the same
    # bytes is a duplicate, and another message under a refused seq is refused as a reused seq.
    assert b.acked("fe-r1") == 4
    assert b.submit(odo(1, 0, 7)) is SubmitStatus.DUPLICATE
    with pytest.raises(InputRejected, match="already used by a different message"):
        b.submit(odo(1, 0, 1))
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
    b = two_poses(Backend.create(cfg, run))
    b.flush()
    b.journal.close()  # a crash: no close()
    resumed = Backend.resume(run, workers=False)
    assert resumed.acked("fe-r1") == 2 and resumed.sources == {"fe-r1": "r1"}
    resumed.close()


def test_reuse_detection_memory_is_bounded(cfg):
    b = Backend.create(cfg, None, workers=False)
    b.seqs.window = 5
    for i in range(40):
        b.submit(kf(i, i, x=float(i)))
    assert b.seqs.digests_held("fe-r1") <= 6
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
    assert applied == 1 and backend.schedule.interval_s == 1.0
    refine_now()  # converged: nothing to apply
    assert backend.stats.refinements_applied == applied and backend.schedule.interval_s == 2.0
    refine_now()
    assert backend.schedule.interval_s == 3.0  # capped
    keys, rows = pose_rows(backend.core.estimate())
    rows[:, :3] += np.random.default_rng(0).normal(0.0, 0.2, (len(keys), 3))
    backend.core.reseed(arrays_to_values(keys, rows))  # knock the estimate off the optimum
    refine_now()
    assert backend.stats.refinements_applied == applied + 1 and backend.schedule.interval_s == 1.0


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
    from msn_backend.imaging import encode_rgb_jpeg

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


def _crash(b: Backend) -> None:
    """What SIGKILL leaves: the journal on disk, no close()."""
    b.flush()
    b.journal.close()


def test_final_refusals_are_journaled_and_acknowledged_after_resume(cfg, tmp_path, monkeypatch):
    monkeypatch.setattr(backend_module, "UNKNOWN_KEYFRAME_WAIT_S", 0.0)
    cfg.refinement.enabled = False
    run = tmp_path / "run"
    b = Backend.create(cfg, run)
    for m in [kf(0, 0), kf(1, 1, x=1.0), odo(2, 0, 1)]:
        b.submit(m)
    with pytest.raises(InputRejected, match="unknown keyframe r1/9"):
        b.submit(odo(3, 1, 9))
    b.submit(kf(4, 2, x=2.0))
    b.submit(odo(5, 1, 2))
    b.commit()
    _crash(b)
    resumed = Backend.resume(run, workers=False)
    assert resumed.acked("fe-r1") == 5  # the refused seq 3 leaves no gap
    assert resumed.submit(odo(3, 1, 9)) is SubmitStatus.DUPLICATE
    with pytest.raises(InputRejected, match="already used"):
        resumed.submit(odo(3, 1, 2))
    assert resumed.summary()["rejected"] == 2  # the replayed refusal and the reused seq
    resumed.close()


def test_a_refused_first_keyframe_hands_out_no_robot_label(cfg, tmp_path):
    """Live and on replay, the same robots get the same labels, whatever was refused in between."""
    cfg.refinement.enabled = False
    run = tmp_path / "run"
    b = Backend.create(cfg, run)
    b.submit(kf(0, 0))
    bad = msgspec.structs.replace(kf(0, 0, robot="r2"), descriptor=schema.Array.from_numpy(np.zeros((2, 3))))
    with pytest.raises(InputRejected, match="descriptor"):
        b.submit(bad)
    b.submit(kf(0, 0, robot="r3"))
    b.commit()
    assert b.keys.robots == ["r1", "r3"]
    live = b.keys.pose("r3", 0)
    _crash(b)
    resumed = Backend.resume(run, workers=False)
    assert resumed.keys.robots == ["r1", "r3"] and resumed.keys.pose("r3", 0) == live
    assert resumed.core.keys() == sorted([resumed.keys.pose("r1", 0), live])
    resumed.close()


def test_a_robot_keyframes_and_odometry_come_from_one_source(cfg):
    """Two front-ends streaming as one robot: the second one's keyframes and odometry are refused with the owner's
    name, what refers to its refused keyframes is refused too, and other sources may still send loops."""
    b = Backend.create(cfg, None, workers=False)
    for m in [kf(0, 0), kf(1, 1, x=1.0), odo(2, 0, 1)]:
        b.submit(m)
    other = dict(source="other")
    with pytest.raises(InputRejected, match="r1's keyframes come from source fe-r1, not other"):
        b.submit(msgspec.structs.replace(kf(0, 2, x=2.0), **other))
    with pytest.raises(InputRejected, match="odometry of robot r1 comes from source fe-r1"):
        b.submit(msgspec.structs.replace(odo(1, 0, 1), **other))
    with pytest.raises(InputRejected, match=r"keyframe r1/2 was refused \(as other#0\)"):
        b.submit(msgspec.structs.replace(odo(2, 1, 2, kind=RelativeKind.LOOP), **other))
    loop = msgspec.structs.replace(odo(3, 1, 0, kind=RelativeKind.LOOP), source="loop-detector")
    assert b.submit(loop) is SubmitStatus.ACCEPTED
    b.commit()
    assert b.acked("other") == 2
    assert b.acked("loop-detector") == -1  # its seqs 0-2 were never sent
    b.close()


def test_a_message_whose_keyframe_has_not_come_waits_unacknowledged_then_is_refused(cfg, monkeypatch):
    """Under load a front-end's keyframe can come after its odometry (lost, then re-sent): refused for good, the
    odometry would cut the robot's chain in two. It stays unacknowledged until the keyframe comes, or for good
    once it has waited UNKNOWN_KEYFRAME_WAIT_S."""
    b = Backend.create(cfg, None, workers=False)
    b.submit(kf(0, 0))
    for msg in (odo(1, 0, 1), odo(2, 0, 0, robot="r1", kind=RelativeKind.LOOP, from_robot="r2")):
        with pytest.raises(InputRejected, match="not acknowledged until it comes") as refused:
            b.submit(msg)
        assert not refused.value.final
    assert b.acked("fe-r1") == 0
    b.submit(kf(3, 1, x=1.0))
    b.submit(kf(0, 0, robot="r2", x=3.0))
    assert b.submit(odo(1, 0, 1)) is SubmitStatus.ACCEPTED  # the re-sends, once they have come
    assert b.submit(odo(2, 0, 0, robot="r1", kind=RelativeKind.LOOP, from_robot="r2")) is SubmitStatus.ACCEPTED
    assert b.acked("fe-r1") == 3
    monkeypatch.setattr(backend_module, "UNKNOWN_KEYFRAME_WAIT_S", 0.0)
    with pytest.raises(InputRejected, match="no Keyframe within") as refused:
        b.submit(odo(4, 1, 9))
    assert refused.value.final and b.acked("fe-r1") == 4
    b.close()


def test_a_record_the_graph_cannot_take_is_quarantined_live_and_on_replay(cfg, tmp_path, monkeypatch):
    """The update of a batch fails even after damping: its other records go in one at a time, the one that fails
    alone is left out with a reason naming its message, and the journal replays to the same graph without
    trying it again."""
    from msn_backend.graph.core import GraphCore, GraphCoreError

    cfg.refinement.enabled = False
    cfg.loops.trust_frontend_loops = True  # a loop message is a record at once
    run = tmp_path / "run"
    b = two_poses(Backend.create(cfg, run))
    real_update = GraphCore.update

    def update(self, new_records=(), new_values=None, remove=()):
        new_records = list(new_records)
        if any(r.origin.seq == 8 for r in new_records):
            raise GraphCoreError("graph stays indeterminant after damping keys [...]")
        return real_update(self, new_records, new_values, remove)

    monkeypatch.setattr(GraphCore, "update", update)
    loop = RelativeKind.LOOP
    for m in [
        kf(3, 2, x=2.0),
        odo(4, 1, 2),
        odo(5, 0, 2, kind=loop),
        kf(6, 3, x=3.0),
        odo(7, 2, 3),
        odo(8, 1, 3, kind=loop),
    ]:
        b.submit(m)
    assert b.commit() is not None
    quarantined = [e for e in b.events if e.details.get("field") == "quarantine"]
    assert [e.seq for e in quarantined] == [8] and "quarantined" in quarantined[0].message
    assert b.summary()["quarantined"] == 1
    origins = {r.origin.seq for r in b.core.records}
    assert {2, 4, 5, 7} <= origins and 8 not in origins
    b.flush()
    assert b.core.has_key(b.keys.pose("r1", 3)) and b.acked("fe-r1") == 8
    b.submit(kf(9, 4, x=4.0))
    b.submit(odo(10, 3, 4))
    b.commit()  # the graph goes on
    live = {r.id for r in b.core.records}
    poses = pose_rows(b.core.estimate())[1]
    _crash(b)
    monkeypatch.setattr(GraphCore, "update", real_update)  # replay must not need the failure to happen again
    resumed = Backend.resume(run, workers=False)
    assert {r.id for r in resumed.core.records} == live
    np.testing.assert_allclose(pose_rows(resumed.core.estimate())[1], poses, atol=1e-9)
    assert resumed.summary()["quarantined"] == 1
    assert error_history(run)[-1].factors == len(live)  # the history offline is the same replay
    resumed.close()


def test_a_full_disk_refuses_new_input_unacknowledged_and_loses_nothing(cfg, tmp_path):
    """The journal's file hits a size limit (RLIMIT_FSIZE: writes fail with EFBIG, as with ENOSPC on a full
    disk): a frame cut short is cut off, new input is refused without an ack and with a reason, what was
    accepted stays buffered in order, and once writes succeed again everything is there, also after a resume."""
    import resource
    import signal

    from msn_backend.storage.journal import read_journal

    cfg.refinement.enabled = False
    run = tmp_path / "run"
    b = two_poses(Backend.create(cfg, run))
    b.flush()
    assert b.acked("fe-r1") == 2
    journal = run / "journal.msnj"
    assert journal.exists()
    soft, hard = resource.getrlimit(resource.RLIMIT_FSIZE)
    old_handler = signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
    try:
        resource.setrlimit(resource.RLIMIT_FSIZE, (journal.stat().st_size + 40, hard))  # mid-frame
        b.submit(kf(3, 2, x=2.0))  # buffered: the write comes with the group commit
        b.submit(odo(4, 1, 2))
        b.commit()
        b.flush()
        assert b.storage_error is not None
        with pytest.raises(InputRejected, match="storage: cannot write the journal") as refused:
            b.submit(kf(5, 3, x=3.0))
        assert not refused.value.final
        assert b.acked("fe-r1") == 2
        assert [e.kind for e in b.events].count(EventKind.STORAGE) == 1
        intact = read_journal(journal)
        assert intact.torn is None and len(intact.entries) == 4  # 3 messages and a commit: no torn frame
    finally:
        resource.setrlimit(resource.RLIMIT_FSIZE, (soft, hard))
        signal.signal(signal.SIGXFSZ, old_handler)
    assert b.submit(kf(5, 3, x=3.0)) is SubmitStatus.ACCEPTED  # space is back: the re-send goes in
    b.submit(odo(6, 2, 3))
    b.commit()
    b.flush()
    assert b.storage_error is None and b.acked("fe-r1") == 6
    live = pose_rows(b.core.estimate())[1]
    _crash(b)
    resumed = Backend.resume(run, workers=False)
    np.testing.assert_allclose(pose_rows(resumed.core.estimate())[1], live, atol=1e-9)
    assert resumed.acked("fe-r1") == 6
    resumed.close()


def test_a_loop_whose_gate_fails_is_refused_and_the_commit_goes_on(cfg, monkeypatch):
    """The loop pipeline's arithmetic failing on one loop (here: the gate's residual raises) refuses that loop;
    the commit it is decided in, and the graph, go on."""
    from msn_backend.loops import closer

    b = two_poses(Backend.create(cfg, None, workers=False))

    def broken(*_a, **_kw):
        raise ValueError("singular matrix")

    monkeypatch.setattr(closer.gates, "residual_d2", broken)
    b.submit(odo(3, 1, 0, kind=RelativeKind.LOOP))
    b.submit(kf(4, 2, x=2.0))
    b.submit(odo(5, 1, 2))
    b.commit()
    b.commit()  # the loop's keyframes are in: it is decided now
    refused = [e for e in b.events if e.kind is EventKind.LOOP_REJECTED]
    assert refused and "the gate failed: ValueError: singular matrix" in refused[-1].message
    monkeypatch.undo()
    b.submit(kf(6, 3, x=3.0))
    b.submit(odo(7, 2, 3))
    assert b.commit() is not None and b.core.has_key(b.keys.pose("r1", 3))
    b.close()


def test_an_in_process_message_built_with_numpy_is_taken_as_the_wire_would_deliver_it(cfg, tmp_path):
    import numpy as np

    from msn_backend.schema import Keyframe, Pose

    b = Backend.create(cfg, tmp_path / "run", workers=False)
    try:
        b.submit(Keyframe(source="fe", seq=np.int64(0), stamp_ns=np.int64(5), robot="r1", id=np.int64(0),
                          T_world_cam=Pose(t=np.zeros(3), q=np.array([0.0, 0.0, 0.0, 1.0]))))  # fmt: skip
        b.commit()
        assert b.summary()["poses"] == 1
    finally:
        b.close()


def test_a_state_query_under_load_does_not_back_substitute_every_time(cfg, tmp_path, monkeypatch):
    """The summary's error needs the whole estimate; a query may take one up to its age limit old, an exact summary
    (the session's at close) never does."""
    from msn_backend.schema import Keyframe, Pose, RelativeKind, RelativePose

    b = Backend.create(cfg, tmp_path / "run", workers=False)
    try:
        calls = []
        real = b.core.estimate
        monkeypatch.setattr(b.core, "estimate", lambda: calls.append(1) or real())
        step, cov = Pose(t=[1.0, 0.0, 0.0], q=[0.0, 0.0, 0.0, 1.0]), np.diag([1e-2] * 6).ravel().tolist()
        for i in range(3):
            b.submit(Keyframe(source="fe", seq=2 * i, stamp_ns=i + 1, robot="r1", id=i,
                              T_world_cam=Pose(t=[float(i), 0.0, 0.0], q=[0.0, 0.0, 0.0, 1.0])))  # fmt: skip
            if i:
                odo = dict(kind=RelativeKind.ODOMETRY, from_id=i - 1, to_id=i, T_from_to=step, covariance=cov)
                b.submit(RelativePose(source="fe", seq=2 * i + 1, stamp_ns=i + 1, robot="r1", **odo))
            b.commit()
            first = b.summary(error_max_age_s=60.0)
        assert len(calls) == 1 and first["error_graph_version"] < b.core.version  # one estimate for three queries
        exact = b.summary()
        assert len(calls) == 2 and exact["error_graph_version"] == b.core.version
    finally:
        b.close()
