"""``serve --rerun``: a real backend process streams its graph to a .rrd file, read back with Rerun's own reader."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time

import gtsam
import numpy as np
import pytest
from rerun.chunk import RrdReader

from frontends.client import BackendClient
from msn_backend.backend import Backend
from msn_backend.launch import free_port
from msn_backend.schema import RelativeKind
from msn_backend.viz.rerun_live import LiveRecording, parse_destination
from tests.conftest import REPO
from tests.msn_backend.inspect_sessions import FALSE_LOOP, TRUE_LOOPS
from tests.msn_backend.loops.test_closer import LOOP_SIGMA, ODO_SIGMA, Robot, circle, noisy
from tests.msn_backend.test_service import graph_batches, send_all

pytestmark = pytest.mark.timeout(300)


def chunks_of(path) -> tuple[RrdReader, dict[str, list]]:
    reader = RrdReader(str(path))
    by_path: dict[str, list] = {}
    for c in reader.stream().to_chunks():
        by_path.setdefault(c.entity_path, []).append(c)
    return reader, by_path


def last_row(chunks: list, column: str):
    """The value of ``column`` at the highest graph version among the temporal rows of an entity."""
    rows = []
    for c in chunks:
        if c.is_static:
            continue
        rb = c.to_record_batch()
        rows += zip(rb.column("graph_version").to_pylist(), rb.column(column).to_pylist(), strict=True)
    assert rows, f"no temporal rows with {column}"
    return max(rows, key=lambda r: r[0])


def stopped(backend, line: str) -> dict:
    return json.loads(next(t for t in backend.output().splitlines() if t.startswith(line)).split(": ", 1)[1])


def test_serve_streams_the_graph_to_an_rrd_file(backend_process, tmp_path):
    rrd = tmp_path / "live.rrd"
    backend = backend_process(extra_args=["--rerun", str(rrd)])
    with BackendClient([backend.endpoint], robot="robot", source="graph-robot") as c:
        assert c.wait_backend(10)
        send_all(c, graph_batches("posegraphs/smallGrid3D/smallGrid3D.g2o"))
        assert c.wait_acked(timeout=60)
    backend.signal(signal.SIGTERM)
    assert backend.wait() == 0
    summary, live = stopped(backend, "msn-backend stopped"), stopped(backend, "msn-backend rerun")
    assert summary["poses"] == 125 and summary["factors"] == 298
    assert live["logs"] >= 1 and live["graph_version"] == summary["graph_version"]

    reader, chunks = chunks_of(rrd)
    assert reader.blueprints(), "no blueprint in the live recording"
    expected = {
        "/world/trajectory/robot",
        "/world/keyframes/robot",
        "/world/edges/odometry",
        "/world/edges/loops/accepted",
        "/metrics/error",
        "/metrics/factors",
        "/metrics/update_ms",
        "/report",
    }
    assert expected <= set(chunks), expected - set(chunks)
    version, strips = last_row(chunks["/world/trajectory/robot"], "LineStrips3D:strips")
    assert version == summary["graph_version"]
    assert len(strips) == 1 and len(strips[0]) == 125  # the final trajectory: every pose
    assert len(last_row(chunks["/world/keyframes/robot"], "Points3D:positions")[1]) == 125
    assert len(last_row(chunks["/world/edges/odometry"], "LineStrips3D:strips")[1]) == 124
    assert len(last_row(chunks["/world/edges/loops/accepted"], "LineStrips3D:strips")[1]) == 173
    _, error = last_row(chunks["/metrics/error"], "Scalars:scalars")
    assert error[0] == pytest.approx(summary["error"], rel=1e-6)
    errors = [c for c in chunks["/metrics/error"] if not c.is_static]
    assert sum(c.num_rows for c in errors) == live["logs"]  # one row per log, on both timelines
    assert {"graph_version", "wall_time"} <= set(errors[0].to_record_batch().schema.names)


def circle_messages(robot: Robot) -> list:
    """The inspection tests' circle (80 keyframes, 10 true loops) with the planted false loop, as messages."""
    gt = circle()
    rng = np.random.default_rng(5)
    loops = {i: [(i - 70, noisy(gt[i].between(gt[i - 70]), LOOP_SIGMA, rng))] for i in TRUE_LOOPS}
    q, m = FALSE_LOOP
    loops[q] = [(m, gtsam.Pose3(gtsam.Rot3(), np.array([50.0, 0.0, 0.0])).compose(gt[q].between(gt[m])))]
    T = gt[0]
    msgs = [robot.keyframe(0, T)]
    for i in range(1, len(gt)):
        z = noisy(gt[i - 1].between(gt[i]), ODO_SIGMA, robot.rng)
        T = T.compose(z)
        msgs += [robot.keyframe(i, T), robot.relative(i - 1, i, z, ODO_SIGMA, RelativeKind.ODOMETRY)]
        msgs += [robot.relative(i, j, T_ij, LOOP_SIGMA, RelativeKind.LOOP) for j, T_ij in loops.get(i, [])]
    return msgs


def test_live_recording_draws_the_refused_loop_in_red(backend_process, tmp_path):
    cfg = tmp_path / "c.yaml"
    cfg.write_text("loops:\n  trust_frontend_loops: false\nrefinement:\n  enabled: false\n")
    rrd = tmp_path / "live.rrd"
    backend = backend_process(config=cfg, extra_args=["--rerun", str(rrd)])
    robot = Robot(seed=0)
    with BackendClient([backend.endpoint], robot=robot.name, source=f"fe-{robot.name}") as c:
        assert c.wait_backend(10)
        for msg in circle_messages(robot):
            c.send(msg)
        assert c.wait_acked(timeout=60)
    backend.signal(signal.SIGTERM)
    assert backend.wait() == 0
    _, chunks = chunks_of(rrd)
    _, strips = last_row(chunks["/world/edges/loops/rejected"], "LineStrips3D:strips")
    assert len(strips) == 1  # exactly the planted loop
    _, accepted = last_row(chunks["/world/edges/loops/accepted"], "LineStrips3D:strips")
    assert len(accepted) == len(TRUE_LOOPS)
    _, labels = last_row(chunks["/world/edges/loops/rejected"], "LineStrips3D:labels")
    assert labels[0].startswith("loop ")


def test_parse_destination():
    assert parse_destination("out/live.rrd") == ("file", "out/live.rrd")
    assert parse_destination("rerun+http://127.0.0.1:9876/proxy") == ("grpc", "rerun+http://127.0.0.1:9876/proxy")
    assert parse_destination("tcp://127.0.0.1:9876") == ("grpc", "rerun+http://127.0.0.1:9876/proxy")
    assert parse_destination("rerun+http://localhost:9000") == ("grpc", "rerun+http://localhost:9000/proxy")
    for bad, why in [
        ("rerun+http://10.1.2.3:9876/proxy", "loopback"),
        ("tcp://example.com:9876", "loopback"),
        ("rerun+http://127.0.0.1/proxy", "port"),
        ("http://127.0.0.1:9876", "expected"),
        ("live.txt", "expected"),
    ]:
        with pytest.raises(ValueError, match=why):
            parse_destination(bad)


def test_no_viewer_listening_is_a_warning_and_the_backend_runs_on(backend_process):
    url = f"rerun+http://127.0.0.1:{free_port()}/proxy"
    t0 = time.monotonic()
    backend = backend_process(extra_args=["--rerun", url])
    with BackendClient([backend.endpoint], robot="robot", source="graph-robot") as c:
        assert c.wait_backend(10)
        send_all(c, graph_batches("posegraphs/tinyGrid3D/tinyGrid3D.g2o"))
        assert c.wait_acked(timeout=60)
    backend.signal(signal.SIGTERM)
    assert backend.wait() == 0
    out = backend.output()
    assert f"{url}: no Rerun viewer listens there" in out and "msn-backend stopped" in out
    assert "msn-backend rerun" not in out
    assert time.monotonic() - t0 < 60


def test_streams_to_a_listening_grpc_server(cfg):
    """An in-process Rerun gRPC server on loopback (no viewer): connecting and closing do not wait."""
    import rerun as rr

    server = rr.RecordingStream("msn_test_sink")
    url = server.serve_grpc(grpc_port=free_port())
    try:
        backend = Backend.create(cfg, None, workers=False)
        for batch in graph_batches("posegraphs/tinyGrid3D/tinyGrid3D.g2o"):
            for m in batch:
                backend.submit(m)
            backend.commit()
        t0 = time.monotonic()
        live = LiveRecording.open(url)
        assert live is not None
        assert live.update(backend, backend.core.version)
        assert not live.update(backend, backend.core.version)  # the same version is not logged twice
        summary = live.close()
        assert summary["logs"] == 1 and time.monotonic() - t0 < 5
    finally:
        server.disconnect()


def test_a_bad_destination_fails_before_the_run_directory_is_made(tmp_path):
    run = tmp_path / "run"
    out = subprocess.run(
        [sys.executable, "-m", "msn_backend.cli", "serve", "--run-dir", str(run), "--no-mapping",
         "--listen", f"tcp/127.0.0.1:{free_port()}", "--rerun", "rerun+http://192.168.1.5:9876/proxy"],
        cwd=REPO, capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert out.returncode == 1 and "loopback" in out.stderr
    assert not run.exists()
