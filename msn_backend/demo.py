"""``make demo``: the backend as a service, a pose graph streamed into it over Zenoh, a summary at the end."""

from __future__ import annotations

import json
import shutil
import signal
import sys
from pathlib import Path

import numpy as np

from frontends.cli import progress_bar
from frontends.graph_stream import stream_to_backend
from msn_backend.config import Config, Initialization
from msn_backend.graph.refine import arrays_to_values, refine
from msn_backend.inspect import load_session_graph, summarize
from msn_backend.launch import BackendProcess, free_port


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


def run_demo(dataset: Path, run_dir: Path, cfg: Config, config_path: str | None, overwrite: bool) -> dict:
    run_dir = Path(run_dir)
    if run_dir.exists() and overwrite:
        shutil.rmtree(run_dir)
    run_dir.parent.mkdir(parents=True, exist_ok=True)
    backend = BackendProcess(run_dir, free_port(), config=Path(config_path) if config_path else None)
    print(f"starting the backend on {backend.endpoint} (session {run_dir}) ...", file=sys.stderr)
    with backend:
        print(f"streaming {dataset} over Zenoh (one new pose at a time) ...", file=sys.stderr)
        update, bar = progress_bar("poses")
        with bar:
            sent = stream_to_backend(dataset, [backend.endpoint], progress=update)
        print("stopping the backend (final refinement, snapshot) ...", file=sys.stderr)
        backend.signal(signal.SIGTERM)
        rc = backend.wait(timeout=600)
    if rc != 0:
        raise RuntimeError(f"backend exited with {rc}; its log: {backend.log}")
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
