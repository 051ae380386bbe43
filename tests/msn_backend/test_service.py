"""The backend as a real process over real Zenoh sessions on loopback."""

from __future__ import annotations

import itertools
import json
import random
import signal
import subprocess
import sys
import threading
import time

import gtsam
import msgspec
import numpy as np
import pytest
import zenoh

from factors.keys import MAX_INDEX
from frontends.client import BackendClient
from frontends.posegraph import read_pose_graph, stream
from msn_backend import schema
from msn_backend.config import Initialization, ZenohConfig, config_from_dict
from msn_backend.graph.refine import arrays_to_values, refine
from msn_backend.inspect import load_session_graph, summarize
from msn_backend.schema import Array, Event, EventKind, Keyframe, Pose, PoseUpdate, RelativeKind, RelativePose
from msn_backend.wire import client_config, query, zenoh_config
from tests.conftest import REPO, data_file

pytestmark = pytest.mark.timeout(300)
COV = np.diag([1e-2] * 3 + [1e-1] * 3).ravel().tolist()


def query_json(endpoint: str, key: str = "msn/backend/state") -> dict:
    return json.loads(query(endpoint, key))


def graph_batches(rel: str, robot="robot", source=None):
    return list(stream(read_pose_graph(data_file(rel)), robot=robot, source=source or f"graph-{robot}"))


def send_all(client, batches):
    for batch in batches:
        for m in batch:
            client.send(m)


def test_measurements_between_known_poses_wait_briefly_for_the_next_keyframe(cfg):
    """The tail of a burst that came apart (loops of a pose already in the graph) goes into one update with the
    next pose rather than an update of its own, but never waits long for it."""
    from msn_backend.backend import Backend
    from msn_backend.service import HOLD_S, GraphNode

    backend = Backend.create(cfg, None, workers=False)
    node = GraphNode(cfg, backend, session=None)
    batches = graph_batches("posegraphs/smallGrid3D/smallGrid3D.g2o")
    k = next(i for i, b in enumerate(batches) if len(b) > 2)

    def submit(*msgs) -> None:
        for m in msgs:
            backend.submit(m)

    submit(*(m for batch in batches[:k] for m in batch), *batches[k][:2])  # ... up to pose k without its loops
    assert node._commit_due(True, final=False)  # keyframes among them: at once
    backend.commit()
    submit(*batches[k][2:])  # pose k's loops, apart from it
    assert not node._commit_due(True, final=False)
    assert not node._commit_due(False, final=False)
    submit(*batches[k + 1])  # the next pose: one update for both
    assert node._commit_due(True, final=False)
    backend.commit()
    submit(*batches[k][2:])  # re-sent: duplicates, nothing to hold
    assert node._commit_due(True, final=False)
    # A loop with no keyframe after it waits at most HOLD_S, and not at all on shutdown.
    submit(msgspec.structs.replace(batches[k][2], seq=10**6))
    assert not node._commit_due(True, final=False)
    time.sleep(HOLD_S * 1.5)
    assert node._commit_due(False, final=False)
    backend.commit()
    submit(msgspec.structs.replace(batches[k][2], seq=10**6 + 1))
    assert node._commit_due(True, final=True)


def test_back_substitution_runs_ahead_only_while_no_input_waits(cfg, monkeypatch):
    """After publishing new poses, serve back-substitutes while the front-ends answer, but never makes waiting
    input wait: that sample is kept for the next step, not lost."""
    from msn_backend.backend import Backend
    from msn_backend.service import GraphNode

    class Inbound:  # Zenoh's FIFO channel, as far as _settle sees it
        def __init__(self, samples):
            self.samples = list(samples)

        def try_recv(self):
            return self.samples.pop(0) if self.samples else None

    backend = Backend.create(cfg, None, workers=False)
    node = GraphNode(cfg, backend, session=None)
    settled = []
    monkeypatch.setattr(backend.core, "settle", lambda: settled.append(True))
    node._settle(Inbound(["sample"]))
    assert settled == [] and node._stash == ["sample"]
    node._settle(Inbound([]))
    assert settled == [True]
    backend.close()


class _Channel:  # Zenoh's FIFO channel, as far as GraphNode._step sees it
    def __init__(self, items=()):
        self.items = list(items)

    def try_recv(self):
        return self.items.pop(0) if self.items else None


class _Sample:  # a Zenoh sample, as far as GraphNode._ingest sees it
    def __init__(self, key: str, msg):
        self.key_expr, self.encoding, self._raw = key, schema.encoding_of(type(msg)), schema.encode(msg)
        self.payload = self

    def to_bytes(self) -> bytes:
        return self._raw


def _step_through(node, batches) -> None:
    from msn_backend.wire import inbound_kind

    for batch in batches:
        samples = [_Sample(node.keys.inbound(m.robot, inbound_kind(m)), m) for m in batch]
        node._step(_Channel(samples), _Channel(), _Channel(), _Channel())


def test_acks_go_out_before_the_back_substitution_and_the_chores(cfg, monkeypatch):
    """What a commit acknowledged is published before the back-substitution and the chores: a snapshot or a
    refinement's re-seed takes seconds at tens of thousands of poses, and acks waited behind them."""
    from msn_backend.backend import Backend
    from msn_backend.service import GraphNode

    done: list[str] = []

    class Session:  # the router session, as far as _put sees it
        def put(self, key, payload, **_):
            done.append("ack" if key.endswith("/out/ack") else "put")

    cfg.zenoh.moved_poses_max_delay_s = 3600.0  # no chore is overdue: each step runs both once input pauses
    backend = Backend.create(cfg, None, workers=False)
    node = GraphNode(cfg, backend, session=Session())
    monkeypatch.setattr(backend, "housekeeping_due", lambda: True)
    monkeypatch.setattr(backend, "housekeeping", lambda: done.append("housekeeping"))
    monkeypatch.setattr(backend, "settle", lambda: done.append("settle"))
    _step_through(node, graph_batches("posegraphs/smallGrid3D/smallGrid3D.g2o")[:2])
    assert done.count("ack") == 2 and done.count("housekeeping") == 2, done
    for n in range(2):
        ack = [i for i, d in enumerate(done) if d == "ack"][n]
        assert ack < [i for i, d in enumerate(done) if d == "settle"][n], done
        assert ack < [i for i, d in enumerate(done) if d == "housekeeping"][n], done
    backend.close()


def test_the_graph_node_freezes_what_it_built_out_of_the_full_collections(cfg, monkeypatch):
    """Every GC_FREEZE_EVERY_UPDATES graph versions, and once at the start (what startup or a replay built)."""
    from msn_backend import service
    from msn_backend.backend import Backend

    class Session:
        def put(self, *_, **__):
            pass

    cfg.zenoh.moved_poses_max_delay_s = 3600.0
    backend = Backend.create(cfg, None, workers=False)
    node = service.GraphNode(cfg, backend, session=Session())
    frozen_at: list[int] = []
    monkeypatch.setattr(service, "GC_FREEZE_EVERY_UPDATES", 3)
    monkeypatch.setattr(service.gc, "freeze", lambda: frozen_at.append(backend.graph_version))
    monkeypatch.setattr(backend, "housekeeping_due", lambda: True)
    _step_through(node, graph_batches("posegraphs/smallGrid3D/smallGrid3D.g2o")[:10])
    assert backend.graph_version >= 9
    assert frozen_at[0] <= 1 and len(frozen_at) == 1 + (backend.graph_version - frozen_at[0]) // 3, frozen_at
    assert all(b - a >= 3 for a, b in itertools.pairwise(frozen_at)), frozen_at
    backend.close()


def test_stream_end_to_end(backend_process, tmp_path):
    backend = backend_process()
    batches = graph_batches("posegraphs/smallGrid3D/smallGrid3D.g2o")
    updates: list[PoseUpdate] = []
    with BackendClient([backend.endpoint], robot="robot", source="graph-robot", on_pose_update=updates.append) as c:
        assert c.wait_backend(10)
        send_all(c, batches)
        assert c.wait_acked(timeout=60)
        assert c.pending == 0
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline and not any(124 in u.ids for u in updates):
            time.sleep(0.05)
        assert any(124 in u.ids for u in updates)
        # Loops the estimate did not agree with yet wait for a consistency check, which runs in the background;
        # the client stays subscribed to see the poses they move.
        deadline = time.monotonic() + 60
        while (state := query_json(backend.endpoint))["factors"] < 298 and time.monotonic() < deadline:
            time.sleep(0.2)
        assert state["poses"] == 125 and state["factors"] == 298 and state["messages"] == 422
        s = zenoh.open(client_config([backend.endpoint]))
        deadline = time.monotonic() + 30
        while True:  # what moved is published once the input pauses; a refinement may move things once more
            graph = [r for r in s.get("msn/backend/graph", timeout=10.0)]
            snap = msgspec.msgpack.decode(graph[0].ok.payload.to_bytes())
            if max(u.graph_version for u in updates) >= snap["graph_version"] or time.monotonic() > deadline:
                break
            time.sleep(0.1)
        s.close()
    assert len(snap["records"]) == 298
    # A subscriber that keeps the latest pose of each id holds the backend's estimate (to change_tolerance).
    latest: dict[int, np.ndarray] = {}
    for u in sorted(updates, key=lambda u: u.graph_version):
        latest.update(u.pose_of())
    estimate = np.frombuffer(snap["poses"]).reshape(-1, 7)
    indices = [k & MAX_INDEX for k in snap["keys"]]
    assert sorted(latest) == sorted(indices) == list(range(125))
    for i, row in zip(indices, estimate, strict=True):
        assert np.allclose(latest[i][:3], row[:3], atol=1e-5)
        assert min(np.abs(latest[i][3:] - row[3:]).max(), np.abs(latest[i][3:] + row[3:]).max()) < 1e-5
    backend.signal(signal.SIGTERM)
    assert backend.wait() == 0
    assert "msn-backend stopped" in backend.output()
    report = summarize(backend.run_dir)
    assert report["factors"] == 298 and report["poses"] == 125 and report["read_from"] == "snapshot"
    out = subprocess.run(
        [sys.executable, "-m", "msn_backend.cli", "inspect", str(backend.run_dir), "--json"],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=120,
        check=True,
    )
    cli = json.loads(out.stdout.strip().splitlines()[-1])
    assert cli["factors_by_kind"] == {"prior": 1, "odometry": 124, "loop": 173}
    assert cli["error"] == pytest.approx(report["error"])


def test_existing_run_dir_needs_resume(backend_process, tmp_path):
    run = tmp_path / "run"
    run.mkdir()
    (run / "something").write_text("x")
    with pytest.raises(RuntimeError, match="not empty"):
        backend_process(run)


def test_bad_input_over_the_wire(backend_process):
    backend = backend_process()
    events: list[Event] = []
    ident = Pose(t=[0.0, 0.0, 0.0], q=[0.0, 0.0, 0.0, 1.0])
    with BackendClient([backend.endpoint], robot="r1", source="fe", on_event=events.append) as c:
        assert c.wait_backend(10)
        session = zenoh.open(client_config([backend.endpoint]))

        def put(key, payload, encoding):  # must arrive: Zenoh's default put drops under congestion (a busy CI)
            session.put(key, payload, encoding=encoding, congestion_control=zenoh.CongestionControl.BLOCK)

        enc = zenoh.Encoding(schema.encoding_of("RelativePose"))
        good0 = c.stamp(Keyframe, id=0, T_world_cam=ident)
        c.send(good0)
        c.wait_acked(timeout=20)
        put("msn/r1/in/odometry", b"\x93\xff\x00garbage", encoding=enc)  # random bytes
        odo = RelativePose(
            source="raw",
            seq=0,
            stamp_ns=1,
            robot="r1",
            kind=RelativeKind.ODOMETRY,
            from_id=0,
            to_id=1,
            T_from_to=ident,
            covariance=COV,
        )
        put("msn/r1/in/odometry", schema.encode(odo)[:-7], encoding=enc)  # truncated
        put(
            "msn/r1/in/odometry", schema.encode(odo), encoding=zenoh.Encoding("application/msgpack;msn.RelativePose/7")
        )  # wrong schema version
        nan = msgspec.structs.replace(odo, seq=1, T_from_to=Pose(t=[float("nan"), 0.0, 0.0], q=[0.0, 0, 0, 1.0]))
        put("msn/r1/in/odometry", schema.encode(nan), encoding=enc)  # invalid value
        unknown = msgspec.structs.replace(odo, seq=2, to_id=99)
        put("msn/r1/in/odometry", schema.encode(unknown), encoding=enc)  # unknown keyframe id
        # Each of these used to stop serve: an id beyond the key scheme (nanosecond stamps as ids), a string that
        # is not UTF-8, an array whose shape product wraps around in int64.
        kf_enc = zenoh.Encoding(schema.encoding_of("Keyframe"))
        raw_kf = Keyframe(source="raw", seq=3, stamp_ns=1, robot="r1", id=1_700_000_000_000_000_000, T_world_cam=ident)
        put("msn/r1/in/keyframe", schema.encode(raw_kf), encoding=kf_enc)
        latin = schema.encode(msgspec.structs.replace(raw_kf, seq=4, id=3, source="raw\u00e9"))
        put("msn/r1/in/keyframe", latin.replace("raw\u00e9".encode(), b"raw\xff\xfe", 1), encoding=kf_enc)
        wrap = Array(dtype="float32", shape=[2**32, 2**32], data=b"")
        put("msn/r1/in/keyframe", schema.encode(msgspec.structs.replace(raw_kf, seq=5, id=4, descriptor=wrap)), kf_enc)
        good1 = c.stamp(Keyframe, id=1, T_world_cam=Pose(t=[1.0, 0.0, 0.0], q=[0.0, 0, 0, 1.0]))
        c.send(good1)
        c.send(
            c.stamp(
                RelativePose,
                kind=RelativeKind.ODOMETRY,
                from_id=0,
                to_id=1,
                T_from_to=Pose(t=[1.0, 0.0, 0.0], q=[0.0, 0, 0, 1.0]),
                covariance=COV,
            )
        )
        assert c.wait_acked(timeout=20), (c.acked, [e.message for e in events])
        reuse = msgspec.structs.replace(good1, id=5)  # same (source, seq) as good1, different content
        put("msn/r1/in/keyframe", schema.encode(reuse), encoding=zenoh.Encoding(schema.encoding_of("Keyframe")))
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline and sum(e.kind is EventKind.INPUT_REJECTED for e in events) < 9:
            time.sleep(0.05)
        session.close()
    reasons = [e.message for e in events if e.kind is EventKind.INPUT_REJECTED]
    assert len(reasons) == 9, reasons
    needles = ["MessagePack", "major version 7", "finite", "unknown keyframe r1/99", "different message"]
    for needle in needles + ["2^48", "UTF-8", "bytes, got 0"]:
        assert any(needle in r for r in reasons), (needle, reasons)
    state = query_json(backend.endpoint)
    assert state["poses"] == 2 and state["factors_by_kind"] == {"prior": 1, "odometry": 1}
    assert state["rejected"] == 9


def uninterrupted_records(batches, cfg):
    from msn_backend.backend import Backend

    b = Backend.create(cfg, None, workers=False)
    for batch in batches:
        for m in batch:
            b.submit(m)
        b.commit()
    b.close()  # held loops are decided at the end (serve's are by then too)
    return b.core.records


def optimum(records, keys, poses):
    values = arrays_to_values(keys, poses)
    out = refine(records, values, Initialization.ESTIMATE, 200, 1e-12)
    return gtsam.utilities.extractPose3(out.values)


def children(pid: int) -> list[int]:
    with open(f"/proc/{pid}/task/{pid}/children") as f:
        return [int(p) for p in f.read().split()]


def wait_gone(pids: list[int], timeout: float) -> bool:
    """Whether every process in ``pids`` has exited (a zombie awaiting its reaper counts as exited)."""

    def alive(pid: int) -> bool:
        try:
            with open(f"/proc/{pid}/stat") as f:
                return f.read().rsplit(")", 1)[1].split()[0] != "Z"
        except FileNotFoundError:
            return False

    deadline = time.monotonic() + timeout
    while any(alive(p) for p in pids):
        if time.monotonic() > deadline:
            return False
        time.sleep(0.1)
    return True


def test_sigkill_at_random_points_then_resume(backend_process, tmp_path):
    rel = "posegraphs/smallGrid3D/smallGrid3D.g2o"
    batches = graph_batches(rel)
    n_msgs = sum(len(b) for b in batches)
    rng = random.Random(11)
    kill_after = sorted(rng.sample(range(20, len(batches) - 5), 3))
    run = tmp_path / "run"
    backend = backend_process(run)
    with BackendClient([backend.endpoint], robot="robot", source="graph-robot", resend_after_s=1.0) as c:
        assert c.wait_backend(10)
        for n, batch in enumerate(batches):
            for m in batch:
                c.send(m)
            if n in kill_after:
                c.wait_acked(timeout=30, seq=batch[0].seq)  # some acknowledged, the rest in flight
                workers = children(backend.proc.pid)
                assert workers  # the refinement worker
                backend.signal(signal.SIGKILL)
                backend.wait()
                assert wait_gone(workers, timeout=10), f"orphaned after SIGKILL of serve: {workers}"
                backend = backend_process(run, port=backend.port, resume=True)
        assert c.wait_acked(timeout=60)
    backend.signal(signal.SIGTERM)
    assert backend.wait() == 0
    snap, _, _ = load_session_graph(run)
    origins = [(r.origin.source, r.origin.seq) for r in snap.records]
    assert len(origins) == len(set(origins)) == 298  # every factor exactly once
    assert snap.graph_version > 0
    ref = uninterrupted_records(batches, config_from_dict({}))

    # Re-sent messages may arrive in another order, so record ids can differ; the factors may not.
    def content(records):
        return {r.origin: msgspec.structs.replace(r, id=0) for r in records}

    assert content(snap.records) == content(ref)
    est = np.frombuffer(snap.poses).reshape(-1, 7)
    a = optimum(snap.records, snap.keys, est)
    b = optimum(ref, snap.keys, est)
    np.testing.assert_allclose(a, b, atol=1e-6)
    assert n_msgs == 422


def test_killed_frontend_is_seen_through_liveliness(backend_process):
    backend = backend_process()
    events: list[Event] = []
    code = (
        "import time; from frontends.client import BackendClient\n"
        f"c = BackendClient(['{backend.endpoint}'], robot='r9', source='doomed')\n"
        "print('up', flush=True); time.sleep(60)\n"
    )
    watcher = zenoh.open(client_config([backend.endpoint]))
    sub = watcher.declare_subscriber(
        "msn/r9/out/events", lambda s: events.append(schema.decode(s.payload.to_bytes(), Event))
    )
    fe = subprocess.Popen([sys.executable, "-c", code], cwd=REPO, stdout=subprocess.PIPE, text=True)
    try:
        assert fe.stdout.readline().strip() == "up"
        deadline = time.monotonic() + 15
        while time.monotonic() < deadline and not any(e.kind is EventKind.FRONTEND_ONLINE for e in events):
            time.sleep(0.05)
        fe.kill()
        fe.wait(timeout=10)
        while time.monotonic() < deadline + 15 and not any(e.kind is EventKind.FRONTEND_OFFLINE for e in events):
            time.sleep(0.05)
    finally:
        if fe.poll() is None:
            fe.kill()
        sub.undeclare()
        watcher.close()
    kinds = [e.kind for e in events]
    assert EventKind.FRONTEND_ONLINE in kinds and EventKind.FRONTEND_OFFLINE in kinds
    assert all(e.source == "doomed" for e in events)


def robot_stream(client, robot, x0, first=0):
    ident_q = [0.0, 0.0, 0.0, 1.0]
    for i in range(first, 4):
        client.send(client.stamp(Keyframe, id=i, T_world_cam=Pose(t=[x0 + i, 0.0, 0.0], q=ident_q)))
        if i:
            client.send(
                client.stamp(
                    RelativePose,
                    kind=RelativeKind.ODOMETRY,
                    from_id=i - 1,
                    to_id=i,
                    T_from_to=Pose(t=[1.0, 0.0, 0.0], q=ident_q),
                    covariance=COV,
                )
            )


def test_two_robots_one_graph(backend_process, tmp_path):
    cfg = tmp_path / "c.yaml"
    cfg.write_text("graph:\n  loop_kernel: none\n")
    backend = backend_process(config=cfg)
    with (
        BackendClient([backend.endpoint], robot="a", source="fa") as ca,
        BackendClient([backend.endpoint], robot="b", source="fb") as cb,
    ):
        assert ca.wait_backend(10) and cb.wait_backend(10)
        # Robot a must be the first robot the backend hears of: its map is the one b joins.
        ca.send(ca.stamp(Keyframe, id=0, T_world_cam=Pose(t=[0.0, 0.0, 0.0], q=[0.0, 0.0, 0.0, 1.0])))
        assert ca.wait_acked(timeout=30)
        threads = [
            threading.Thread(target=robot_stream, args=(ca, "a", 0.0, 1)),
            threading.Thread(target=robot_stream, args=(cb, "b", 3.4)),
        ]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        assert ca.wait_acked(timeout=30) and cb.wait_acked(timeout=30)
        # b/0 sits one metre after a/3: the inter-robot loop pulls b's trajectory (guessed 0.4 m off) onto a's.
        cb.send(
            cb.stamp(
                RelativePose,
                kind=RelativeKind.LOOP,
                from_robot="a",
                from_id=3,
                to_id=0,
                T_from_to=Pose(t=[1.0, 0.0, 0.0], q=[0.0, 0, 0, 1.0]),
                covariance=COV,
            )
        )
        assert cb.wait_acked(timeout=30)
    backend.signal(signal.SIGTERM)
    assert backend.wait() == 0
    snap, _, _ = load_session_graph(backend.run_dir)
    assert snap.robots == ["a", "b"] or snap.robots == ["b", "a"]
    from factors.keys import KeyScheme

    keys = KeyScheme(snap.robots)
    est = dict(zip(snap.keys, np.frombuffer(snap.poses).reshape(-1, 7), strict=True))
    np.testing.assert_allclose(est[keys.pose("b", 0)][:3], [4.0, 0.0, 0.0], atol=1e-6)
    np.testing.assert_allclose(est[keys.pose("b", 3)][:3], [7.0, 0.0, 0.0], atol=1e-6)


def test_two_routers_with_a_client_on_each(backend_process):
    """Front-end -> its own router -> the backend's router; an observer on the backend's router sees poses."""
    from msn_backend.launch import free_port

    backend = backend_process()
    port2 = free_port()
    router2 = zenoh.open(
        zenoh_config(ZenohConfig(mode="router", listen=[f"tcp/127.0.0.1:{port2}"], connect=[backend.endpoint]))
    )
    seen: list[PoseUpdate] = []
    observer = zenoh.open(client_config([backend.endpoint]))
    sub = observer.declare_subscriber(
        "msn/far/out/poses", lambda s: seen.append(schema.decode(s.payload.to_bytes(), PoseUpdate))
    )
    try:
        with BackendClient([f"tcp/127.0.0.1:{port2}"], robot="far", source="far-fe") as c:
            assert c.wait_backend(15)
            robot_stream(c, "far", 0.0)
            assert c.wait_acked(timeout=30)
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline and not any(3 in u.ids for u in seen):
            time.sleep(0.05)
        assert any(3 in u.ids for u in seen)
    finally:
        sub.undeclare()
        observer.close()
        router2.close()
    state = query_json(backend.endpoint)
    assert state["poses"] == 4


def frontend_graph(path, endpoint, *extra) -> subprocess.Popen:
    cmd = [sys.executable, "-m", "frontends.cli", "graph", str(path), "--connect", endpoint, *extra]
    return subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def test_frontends_wait_for_the_backend_are_acked_again_and_told_why_they_are_refused(backend_process, tmp_path):
    """A front-end started before the backend waits for it; the same stream run again (same source) is acked
    again; a second front-end streaming as the same robot is refused with the owner's name and exits non-zero."""
    from msn_backend.launch import free_port

    port = free_port()
    grid = data_file("posegraphs/tinyGrid3D/tinyGrid3D.g2o")
    early = frontend_graph(grid, f"tcp/127.0.0.1:{port}")
    try:
        time.sleep(1.0)
        assert early.poll() is None, early.communicate()  # still waiting, not dead
        backend = backend_process(port=port)
        out, err = early.communicate(timeout=120)
        assert early.returncode == 0, err
        assert json.loads(out.splitlines()[-1])["all_acked"] and "waiting for it" in err
    finally:
        if early.poll() is None:
            early.kill()
            early.wait()
    again = frontend_graph(grid, backend.endpoint)
    out, err = again.communicate(timeout=120)
    assert again.returncode == 0 and json.loads(out.splitlines()[-1])["all_acked"], err
    other = frontend_graph(data_file("posegraphs/smallGrid3D/smallGrid3D.g2o"), backend.endpoint, "--source", "b")
    out, err = other.communicate(timeout=120)
    assert other.returncode == 1
    assert json.loads(out.splitlines()[-1])["refused"] > 0
    assert "robot's keyframes come from source graph-robot, not b" in err
    state = query_json(backend.endpoint)
    assert state["poses"] == len(read_pose_graph(grid).pose_ids)  # nothing of the second stream landed


def test_a_fatal_error_stops_serve_at_once_with_its_journal_intact(cfg, tmp_path, monkeypatch):
    """A broken invariant (here: a commit that raises) is no input's fault: serve exits non-zero within seconds,
    so a supervisor restarts it, and the journal has what came before."""
    from msn_backend.backend import Backend
    from msn_backend.launch import free_port
    from msn_backend.service import EXIT_FATAL, GraphNode
    from msn_backend.storage.journal import MessageEntry, read_journal

    cfg.refinement.enabled = False
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    session = zenoh.open(zenoh_config(cfg.zenoh, listen=[endpoint]))
    backend = Backend.create(cfg, tmp_path / "run")

    def broken(*_a, **_kw):
        raise RuntimeError("a broken invariant")

    monkeypatch.setattr(backend, "commit", broken)
    node = GraphNode(cfg, backend, session)
    result: list[int] = []
    runner = threading.Thread(target=lambda: result.append(node.run()), daemon=True)
    runner.start()
    with BackendClient([endpoint], robot="r1", source="fe") as c:
        assert c.wait_backend(20)
        c.send(c.stamp(Keyframe, id=0, T_world_cam=Pose(t=[0.0, 0.0, 0.0], q=[0.0, 0.0, 0.0, 1.0])))
        runner.join(timeout=20)
    assert not runner.is_alive() and result == [EXIT_FATAL]
    entries = read_journal(tmp_path / "run" / "journal.msnj").entries
    assert [type(e) for e in entries] == [MessageEntry]
    resumed = Backend.resume(tmp_path / "run", workers=False)
    assert resumed.summary()["poses"] == 1
    resumed.close()


def test_create_or_resume_starts_a_session_then_carries_it_on(backend_process, tmp_path):
    """What a supervisor runs (deploy/msn-backend.service): the same command line for the first start and every
    restart."""
    run = tmp_path / "supervised"
    first = backend_process(run, extra_args=["--create-or-resume"])
    with BackendClient([first.endpoint], robot="r1", source="fe") as c:
        assert c.wait_backend(20)
        c.send(c.stamp(Keyframe, id=0, T_world_cam=Pose(t=[0.0, 0.0, 0.0], q=[0.0, 0.0, 0.0, 1.0])))
        assert c.wait_acked(timeout=20)
    first.signal(signal.SIGKILL)
    first.wait()
    again = backend_process(run, port=first.port, extra_args=["--create-or-resume"])
    assert query_json(again.endpoint)["poses"] == 1
