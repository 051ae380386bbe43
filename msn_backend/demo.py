"""``make demo``: the backend as a service, a pose graph streamed into it over Zenoh, a summary at the end."""

from __future__ import annotations

import json
import shutil
import signal
import sys
from pathlib import Path

import numpy as np

from factors.builders import pose3_from_array
from frontends.cli import progress_bar
from frontends.datasets import downscaled
from frontends.graph_stream import stream_to_backend
from msn_backend.config import Config, Initialization
from msn_backend.geometry import pose_from_matrix
from msn_backend.graph.refine import arrays_to_values, refine
from msn_backend.inspect import load_session_graph, summarize
from msn_backend.launch import BackendProcess, free_port
from msn_backend.wire import query


def demo_dataset(data_dir: Path) -> Path:
    """sphere2500 from ../shared/data when present, else the copy GTSAM's Python package ships."""
    local = data_dir / "posegraphs" / "sphere2500" / "sphere2500.g2o"
    if local.is_file():
        return local
    import gtsam

    return Path(gtsam.findExampleDataFile("sphere2500.txt"))


def batch_optimum(run_dir: Path, cfg: Config) -> tuple[float, str]:
    """Best batch LM on the session's graph (from its estimate and from chordal init), for comparison."""
    snap, _, _ = load_session_graph(run_dir)
    values = arrays_to_values(snap.keys, np.frombuffer(snap.poses).reshape(-1, 7))
    rc = cfg.refinement
    out = refine(snap.records, values, Initialization.BEST, rc.max_iterations, rc.relative_error_tol)
    return out.final_error, out.initialization


def _fresh(run_dir: Path, overwrite: bool) -> Path:
    run_dir = Path(run_dir)
    if run_dir.exists() and overwrite:
        shutil.rmtree(run_dir)
    run_dir.parent.mkdir(parents=True, exist_ok=True)
    return run_dir


def _stop(backend: BackendProcess) -> None:
    """SIGTERM and wait: the backend drains, refines, snapshots (and the mapping node saves its submaps)."""
    backend.signal(signal.SIGTERM)
    rc = backend.wait(timeout=600)
    if rc != 0:
        raise RuntimeError(f"backend exited with {rc}; its log: {backend.log}")


def run_demo(dataset: Path, run_dir: Path, cfg: Config, config_path: str | None, overwrite: bool) -> dict:
    run_dir = _fresh(run_dir, overwrite)
    backend = BackendProcess(run_dir, free_port(), config=Path(config_path) if config_path else None)
    print(f"starting the backend on {backend.endpoint} (session {run_dir}) ...", file=sys.stderr)
    with backend:
        print(f"streaming {dataset} over Zenoh (one new pose at a time) ...", file=sys.stderr)
        update, bar = progress_bar("poses")
        with bar:
            sent = stream_to_backend(dataset, [backend.endpoint], progress=update)
        print("stopping the backend (final refinement, snapshot) ...", file=sys.stderr)
        _stop(backend)
    report = summarize(run_dir)
    best, init = batch_optimum(run_dir, cfg)
    stopped = [ln for ln in backend.output().splitlines() if ln.startswith("msn-backend stopped: ")]
    served = json.loads(stopped[-1].removeprefix("msn-backend stopped: ")) if stopped else {}
    return {
        "dataset": str(dataset),
        "sent": sent,
        "session": report,
        "batch_error": best,
        "batch_init": init,
        "backend": served,
        "log": str(backend.log),
    }


# -- the whole system on real RGB-D frames -----------------------------------------------------------------

QUERY_S = 120.0
"""Render queries wait for the mapping node's current training step and a full-image render."""
RGBD_DEMO = Path("rgbd") / "open3d_livingroom1_clean_micro"
GET_RGBD = """no RGB-D sequence at {path}. The full demo runs the tracker, the backend and the neural map on one.
Public RGB-D sequences it reads (msn-frontend replay DATASET, --format auto):
  TUM RGB-D     https://cvg.cit.tum.de/data/datasets/rgbd-dataset   (rgb.txt, depth.txt, groundtruth.txt)
  Redwood/ICL   http://redwood-data.org/indoor/dataset.html          (image/, depth/, *.log trajectory)
  Replica       https://github.com/facebookresearch/Replica-Dataset  (render to an Open3D-style folder)
Running the pose-graph demo instead."""


def run_rgbd_demo(
    dataset: Path, run_dir: Path, config_path: str | None, overwrite: bool, map_s: float = 60.0, views: int = 8
) -> dict:
    """Backend + mapping node + tracked replay of an RGB-D folder; ATE of the graph against the reference poses,
    held-out PSNR of the map (frames the tracker did not make keyframes, at their tracked poses), a .rrd."""
    import time

    import torch
    from evo.core.trajectory import PosePath3D

    from frontends.readers import open_dataset
    from frontends.replay import ReplayConfig, replay
    from msn_backend import schema
    from msn_backend.evaluation import Alignment, Metric, PoseRelation, evaluate_paths
    from msn_backend.inspect import build_report, error_history, load_run
    from msn_backend.submaps.losses import psnr_db
    from msn_backend.viz.rerun_recording import write_rrd

    run_dir = _fresh(run_dir, overwrite)
    frames = open_dataset(dataset)
    backend = BackendProcess(run_dir, free_port(), config=Path(config_path) if config_path else None, mapping=True)
    print(f"starting the backend and the mapping node on {backend.endpoint} (session {run_dir}) ...", file=sys.stderr)
    with backend:
        print(f"replaying {dataset} ({len(frames)} frames, tracking) ...", file=sys.stderr)
        update, bar = progress_bar("frames")
        with bar:
            sent = replay(frames, [backend.endpoint], ReplayConfig(), progress=lambda d, t, k: update(d, t))
        deadline = time.monotonic() + 120.0
        while True:  # the mapping node has every keyframe once they are all in its submaps
            state = json.loads(query(backend.endpoint, "msn/backend/map", timeout_s=QUERY_S))
            taken = sum(s["keyframes"] for r in state["robots"].values() for s in r["submaps"])
            if taken >= sent.keyframes or time.monotonic() > deadline:
                break
            time.sleep(0.5)
        print(f"the mapping node trains for {map_s:.0f} s ...", file=sys.stderr)
        time.sleep(map_s)
        trained = set(sent.keyframe_frames)
        candidates = [n for n, i in enumerate(sent.frame_indices) if i not in trained]
        held_out = candidates[:: max(1, len(candidates) // views)][:views]
        psnrs = []
        for i in held_out:
            k = frames[i].intrinsics
            small = downscaled(frames[i], k.width // 2, k.height // 2)
            req = schema.RenderRequest(T_world_cam=pose_from_matrix(sent.T_world_cam[i]), intrinsics=small.intrinsics)
            reply = schema.decode(
                query(backend.endpoint, "msn/backend/render", schema.encode(req), QUERY_S), "RenderReply"
            )
            rendered = torch.from_numpy(reply.rgb.to_numpy().astype(np.float32) / 255.0)
            psnrs.append(psnr_db(rendered, torch.from_numpy(small.rgb.astype(np.float32) / 255.0)))
        map_state = json.loads(query(backend.endpoint, "msn/backend/map", timeout_s=QUERY_S))
        print("stopping (final refinement, submaps to disk) ...", file=sys.stderr)
        _stop(backend)
    view = load_run(run_dir)
    _, stamps, rows = view.trajectory()
    ref_of = {f.stamp_ns: f.T_world_cam for f in frames}
    T_est = [pose3_from_array(r).matrix() for r in rows]
    T_ref = [ref_of[int(s)] for s in stamps]
    ate = evaluate_paths(
        Metric.ATE, PosePath3D(poses_se3=T_ref), PosePath3D(poses_se3=T_est), Alignment.SE3, PoseRelation.TRANSLATION
    )
    rrd = write_rrd(view, run_dir / "session.rrd", error_history(run_dir), build_report(view))
    robot_map = next(iter(map_state["robots"].values()), {"submaps": [], "iterations": 0})
    return {
        "dataset": str(dataset),
        "replay": sent.to_json(),
        "keyframes_in_graph": len(stamps),
        "ate_rmse_m": ate.stats["rmse"],
        "submaps": len(robot_map["submaps"]),
        "map_iterations": robot_map["iterations"],
        "map_train_s": map_s,
        "held_out_views": len(psnrs),
        "psnr_db": float(np.mean(psnrs)) if psnrs else float("nan"),
        "rrd": str(rrd),
        "log": str(backend.log),
    }
