"""Inspection of real sessions: report, loop audit, one node, Rerun recording, PNG plots, live backend."""

from __future__ import annotations

import json
import subprocess
import sys

import gtsam
import numpy as np
import pytest
from PIL import Image

from factors.records import FactorKind
from msn_backend.inspect import GraphSource, build_report, error_history, load_run, node_report, parse_key
from msn_backend.viz.plots import DPI, FIGSIZE_IN, GroundTruth, plot_session
from msn_backend.viz.rerun_recording import entity_paths, write_rrd
from tests.conftest import REPO
from tests.msn_backend.inspect_sessions import FALSE_LOOP, TRUE_LOOPS, circle_session, write_tum

pytestmark = pytest.mark.timeout(300)


@pytest.fixture(scope="module")
def session(tmp_path_factory):
    run = tmp_path_factory.mktemp("inspect") / "run"
    gt = circle_session(run)
    return run, gt


def cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "msn_backend.cli", *args], cwd=REPO, capture_output=True, text=True, timeout=120
    )


def test_the_audit_lists_the_planted_false_loop_as_rejected(session):
    run, _ = session
    rep = build_report(load_run(run))
    assert rep.read_from is GraphSource.SNAPSHOT
    q, m = FALSE_LOOP
    (false,) = [lp for lp in rep.loops if (lp["id_from"], lp["id_to"]) == (q, m)]
    assert false["status"] == "rejected" and false["layer"] == "mahalanobis"
    assert false["numbers"]["chain_d2"] > 1000  # 50 m off: beyond any chi2 gate even with the chain's uncertainty
    true = [lp for lp in rep.loops if lp["id_from"] in TRUE_LOOPS]
    assert len(true) == len(TRUE_LOOPS) and all(lp["status"] == "accepted" for lp in true)
    assert rep.loop_counts() == {"rejected_mahalanobis": 1, "accepted": len(TRUE_LOOPS)}
    kinds = {t.kind: t for t in rep.by_kind}
    assert kinds[FactorKind.ODOMETRY].count == 79 and kinds[FactorKind.LOOP].count == len(TRUE_LOOPS)
    assert not any(w.keys == [f"x:r1:{q}", f"x:r1:{m}"] for w in rep.worst)  # never entered the graph
    # Totals are the graph's own error; the worst list is sorted by whitened residual.
    assert sum(t.error for t in rep.by_kind) == pytest.approx(rep.error)
    assert rep.error == pytest.approx(json.loads((run / "summary.json").read_text())["error"], rel=1e-9)
    assert [w.whitened for w in rep.worst] == sorted((w.whitened for w in rep.worst), reverse=True)
    assert rep.latency_ms["p99_update_ms"] >= rep.latency_ms["p50_update_ms"] > 0


def test_inspect_cli_tables_and_json(session):
    run, _ = session
    out = cli("inspect", str(run), "--json")
    assert out.returncode == 0, out.stderr
    report = json.loads(out.stdout.strip().splitlines()[-1])
    assert report["factors_by_kind"] == {"prior": 1, "odometry": 79, "loop": 10}
    assert report["loop_decisions"] == {"rejected_mahalanobis": 1, "accepted": 10}
    assert len(report["worst_factors"]) == 10 and report["refinements"] == []
    text = cli("inspect", str(run))
    assert text.returncode == 0, text.stderr
    assert "loop-closure audit" in text.stdout and "rejected" in text.stdout and "mahalanobis" in text.stdout
    assert "factors by kind" in text.stdout and "update latency" in text.stdout


def test_one_node_estimate_covariance_and_factors(session):
    run, _ = session
    view = load_run(run)
    key = view.scheme.pose("r1", 45)
    assert parse_key("x:r1:45", view.scheme) == key
    assert parse_key("xa:45", view.scheme) == key == parse_key("xa45", view.scheme) == parse_key("x:45", view.scheme)
    node = node_report(view, "x:r1:45")
    np.testing.assert_allclose(node.T_world_node, view.pose_row(key))
    cov = np.array(node.covariance)
    assert cov.shape == (6, 6) and np.all(np.linalg.eigvalsh(cov) > 0)
    marg = gtsam.Marginals(gtsam.NonlinearFactorGraph(_graph(view)), view.values).marginalCovariance(key)
    np.testing.assert_allclose(cov, marg, rtol=1e-9)
    assert sorted(f.kind for f in node.factors) == [FactorKind.ODOMETRY, FactorKind.ODOMETRY]
    assert [lp["status"] for lp in node.loops] == ["rejected"]
    # Farther from the prior, the marginal is wider than at the start of the lap.
    assert np.trace(cov) > np.trace(np.array(node_report(view, "x:r1:1").covariance))
    with pytest.raises(ValueError, match="x:r1:999"):
        node_report(view, "x:r1:999")
    with pytest.raises(ValueError, match="no robot 'r7'"):
        node_report(view, "x:r7:1")
    out = cli("inspect", str(run), "--key", "x:r9:3")
    assert out.returncode == 1 and "r9" in out.stderr
    out = cli("inspect", str(run), "--key", "x:r1:45", "--json")
    assert json.loads(out.stdout.strip().splitlines()[-1])["name"] == "x:r1:45"


def _graph(view):
    from factors.builders import graph_from_records

    return graph_from_records(view.snapshot.records)


def test_error_history_replays_to_the_final_error(session):
    run, _ = session
    hist = error_history(run)
    assert hist[-1].error == pytest.approx(build_report(load_run(run)).error, rel=1e-6)
    assert hist[0].error < 1e-6  # one keyframe and its prior
    before = [h.error for h in hist if h.commit < TRUE_LOOPS.start]
    assert max(before) < hist[-1].error  # the loops are what the odometry has to give way to


def test_rrd_holds_the_expected_entities(session, tmp_path):
    run, _ = session
    view = load_run(run)
    path = write_rrd(view, tmp_path / "out.rrd", error_history(run), build_report(view))
    paths = entity_paths(path)
    expected = {
        "/world/trajectory/r1",
        "/world/keyframes/r1",
        "/world/edges/odometry",
        "/world/edges/loops/accepted",
        "/world/edges/loops/rejected",
        "/metrics/error",
        "/report",
    }
    assert expected <= paths, expected - paths
    from rerun.chunk import RrdReader

    reader = RrdReader(str(path))
    assert reader.blueprints(), "no blueprint in the recording"
    chunks = reader.stream().to_chunks()
    rejected = [c for c in chunks if c.entity_path == "/world/edges/loops/rejected"]
    strips = rejected[0].to_record_batch().column("LineStrips3D:strips").to_pylist()[0]
    assert len(strips) == 1  # exactly the planted loop
    np.testing.assert_allclose(strips[0][0], view.pose_row(view.scheme.pose("r1", FALSE_LOOP[0]))[:3], atol=1e-5)
    errors = [c for c in chunks if c.entity_path == "/metrics/error"]
    assert sum(c.num_rows for c in errors if not c.is_static) == len(error_history(run))


def test_inspect_cli_writes_rrd_and_plot_against_ground_truth(session, tmp_path):
    run, gt = session
    gt_file = write_tum(tmp_path / "gt.tum", 1.0 + 0.1 * np.arange(len(gt)), gt)
    rrd, png = tmp_path / "o.rrd", tmp_path / "o.png"
    out = cli("inspect", str(run), "--rrd", str(rrd), "--plot", str(png), "--gt", str(gt_file), "--json")
    assert out.returncode == 0, out.stderr
    assert "/world/edges/loops/rejected" in entity_paths(rrd)
    with Image.open(png) as im:
        assert im.size == (int(FIGSIZE_IN[0] * DPI), int(FIGSIZE_IN[1] * DPI))
        pixels = np.asarray(im.convert("RGB")).reshape(-1, 3)
    assert len(np.unique(pixels, axis=0)) > 50  # something was drawn, not a blank canvas


def test_plot_needs_an_existing_ground_truth(session, tmp_path):
    run, _ = session
    with pytest.raises(FileNotFoundError, match="missing.tum"):
        plot_session(load_run(run), tmp_path / "p.png", gt=GroundTruth(tmp_path / "missing.tum"))


def test_inspect_rejects_a_folder_that_is_no_session(tmp_path):
    out = cli("inspect", str(tmp_path))
    assert out.returncode == 1 and str(tmp_path) in out.stderr and "journal" in out.stderr


def test_live_inspect_through_the_graph_queryable(backend_process):
    """A real backend process on loopback; inspect --live reads its msn/backend/graph and state queryables."""
    from frontends.client import BackendClient
    from frontends.posegraph import read_pose_graph, stream
    from tests.conftest import data_file

    backend = backend_process()
    batches = list(stream(read_pose_graph(data_file("posegraphs/tinyGrid3D/tinyGrid3D.g2o")), robot="robot",
                          source="graph-robot"))  # fmt: skip
    with BackendClient([backend.endpoint], robot="robot", source="graph-robot") as c:
        assert c.wait_backend(10)
        for batch in batches:
            for m in batch:
                c.send(m)
        assert c.wait_acked(timeout=60)
    assert backend.endpoint.startswith("tcp/127.0.0.1:")
    out = cli("inspect", "--live", backend.endpoint, "--json")
    assert out.returncode == 0, out.stderr
    live = json.loads(out.stdout.strip().splitlines()[-1])
    assert live["read_from"] == "live" and live["poses"] == 9
    assert live["factors"] == sum(live["factors_by_kind"].values()) and live["factors_by_kind"]["odometry"] == 8
    assert "p50_update_ms" in live["latency_ms"]
    node = cli("inspect", "--live", backend.endpoint, "--key", "x:robot:8", "--json")
    assert node.returncode == 0, node.stderr
    assert json.loads(node.stdout.strip().splitlines()[-1])["covariance"] is not None
    nobody = cli("inspect", "--live", "tcp/127.0.0.1:1", "--timeout-s", "1")
    assert nobody.returncode != 0


def test_refinement_history_from_the_journal(cfg, tmp_path):
    """An applied batch refinement is journaled: the report lists it and the replayed history marks it."""
    from benchmarks.pgo import encoded_stream, feed
    from msn_backend.backend import Backend
    from msn_backend.config import Initialization
    from msn_backend.graph.refine import refine, reply_from_outcome
    from tests.conftest import data_file

    run = tmp_path / "run"
    backend = Backend.create(cfg, run, workers=False)
    feed(backend, encoded_stream(data_file("posegraphs/smallGrid3D/smallGrid3D.g2o"), cfg))
    out = refine(backend.core.records, backend.core.estimate(), Initialization.ESTIMATE, 100, 1e-9)
    backend._handle_reply(reply_from_outcome(out))  # iSAM2 ends a little above the batch optimum: applied
    assert backend.stats.refinements_applied == 1
    backend.close()
    rep = build_report(load_run(run))
    assert rep.refinements and rep.refinements[0].initialization == Initialization.ESTIMATE.value
    assert rep.refinements[0].batch_final_error == pytest.approx(out.final_error)
    assert rep.refinement_counts["refinements_applied"] == len(rep.refinements)
    hist = error_history(run)
    marked = [h for h in hist if h.refinement]
    assert len(marked) == len(rep.refinements)
    assert marked[0].error == pytest.approx(out.final_error, rel=1e-6)
    path = write_rrd(load_run(run), tmp_path / "r.rrd", hist)
    assert "/metrics/refinement" in entity_paths(path)


def test_rrd_draws_submap_anchors_and_bounds(session, tmp_path):
    """Submap nodes (``s`` keys) tied to keyframes by anchor factors, and an offloaded submap's bounds."""
    import shutil

    import msgspec

    from factors.builders import anchor_record, array_from_pose3, pose3_from_array
    from factors.covariance import isotropic
    from msn_backend.schema import Pose

    run, _ = session
    copy = tmp_path / "run"
    shutil.copytree(run, copy)
    view = load_run(copy)
    snap = view.snapshot
    identity = Pose(t=[0.0, 0.0, 0.0], q=[0.0, 0.0, 0.0, 1.0])
    keys, rows, records = list(snap.keys), [*view.poses], list(snap.records)
    for sid, kf_id in enumerate([0, 40]):
        key_kf, key_s = view.scheme.pose("r1", kf_id), view.scheme.submap("r1", sid)
        records.append(anchor_record(len(records), key_kf, key_s, identity, isotropic(1e-3, 1e-3)))
        keys.append(key_s)
        rows.append(array_from_pose3(pose3_from_array(view.pose_row(key_kf))))
        meta = {"id": sid, "anchor_key": key_s, "T_world_submap": np.eye(4).tolist(), "center": [1.0, 0.0, 0.0],
                "half_extent": 2.0}  # fmt: skip
        (copy / "submaps" / f"{sid:06d}").mkdir(parents=True)
        (copy / "submaps" / f"{sid:06d}" / "meta.json").write_text(json.dumps(meta))
    snap = msgspec.structs.replace(snap, keys=keys, poses=np.asarray(rows).tobytes(), records=records)
    from msn_backend.inspect import GraphView

    with_submaps = GraphView(snap, view.source, view.origin, run_dir=copy)
    assert build_report(with_submaps).submaps == 2
    paths = entity_paths(write_rrd(with_submaps, tmp_path / "s.rrd"))
    assert {"/world/submaps/anchors", "/world/submaps/bounds", "/world/edges/submap_anchor"} <= paths
    from rerun.chunk import RrdReader

    (bounds,) = [c for c in RrdReader(str(tmp_path / "s.rrd")).stream().to_chunks()
                 if c.entity_path == "/world/submaps/bounds"]  # fmt: skip
    centres = np.array(bounds.to_record_batch().column("Boxes3D:centers").to_pylist()[0])
    kf40 = pose3_from_array(view.pose_row(view.scheme.pose("r1", 40)))
    np.testing.assert_allclose(centres[1], kf40.transformFrom(np.array([1.0, 0.0, 0.0])), atol=1e-4)


def test_a_crashed_session_is_read_by_replaying_its_journal(cfg, tmp_path):
    from msn_backend.backend import Backend
    from tests.msn_backend.test_backend import kf, odo

    cfg.refinement.enabled = False
    run = tmp_path / "run"
    b = Backend.create(cfg, run)
    for m in [kf(0, 0), kf(1, 1, x=1.0), kf(2, 2, x=2.0), odo(3, 0, 1), odo(4, 1, 2)]:
        b.submit(m)
    b.commit()
    b.flush()
    b.journal.close()  # a crash: no snapshot, no summary.json
    rep = build_report(load_run(run))
    assert rep.read_from is GraphSource.JOURNAL_REPLAY and rep.poses == 3 and rep.factors == 3
    assert rep.latency_ms == {} and rep.refinement_counts == {}
    out = cli("inspect", str(run))
    assert out.returncode == 0 and "not recorded" in out.stdout
    tum = cli("export", str(run), "--format", "tum")
    assert [float(line.split()[1]) for line in tum.stdout.splitlines()] == pytest.approx([0.0, 1.0, 2.0], abs=1e-9)


def test_rrd_shows_keyframe_thumbnails_from_the_journal(cfg, tmp_path):
    from msn_backend.backend import Backend
    from tests.msn_backend.test_backend import image_kf, kf, odo

    run = tmp_path / "imgs"
    b = Backend.create(cfg, run, workers=False)
    b.submit(image_kf(0, 0, 0.0))
    b.submit(image_kf(1, 1, 1.0))
    b.submit(odo(2, 0, 1))
    b.submit(kf(3, 2, x=2.0))  # no image: no thumbnail
    b.submit(odo(4, 1, 2))
    b.commit()
    b.close()
    paths = entity_paths(write_rrd(load_run(run), tmp_path / "imgs.rrd"))
    cameras = {p for p in paths if p.startswith("/world/cameras/")}
    assert cameras == {
        "/world/cameras/r1/0",
        "/world/cameras/r1/0/image",
        "/world/cameras/r1/1",
        "/world/cameras/r1/1/image",
    }
