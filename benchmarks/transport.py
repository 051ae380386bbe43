"""``msn-backend bench transport``: the ``bench pgo`` stream over Zenoh through the real backend process."""

from __future__ import annotations

import contextlib
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from benchmarks.pgo import encoded_stream, feed
from frontends.client import BackendClient
from frontends.posegraph import read_pose_graph, stream
from msn_backend import security
from msn_backend.backend import Backend
from msn_backend.config import Config, dump_config
from msn_backend.launch import BackendProcess, free_port
from msn_backend.schema import PoseUpdate


def _send(client: BackendClient, batches, sent_at: dict[int, float] | None, arrived: threading.Event | None) -> None:
    """Send every pose; with ``arrived``, wait for each pose's PoseUpdate before the next (closed loop)."""
    for batch in batches:
        if arrived is not None:
            arrived.clear()
        if sent_at is not None:
            sent_at[batch[0].id] = time.perf_counter()
        for m in batch:
            client.send(m)
        if arrived is not None and not arrived.wait(timeout=30):
            raise RuntimeError(f"no PoseUpdate for pose {batch[0].id} within 30 s")


def _over_zenoh(
    path: Path,
    cfg_file: Path,
    tmp: Path,
    robots: int,
    measure_latency: bool,
    closed_loop: bool = False,
    tag: str = "",
    secure: Path | None = None,
    ros2: bool = False,
) -> dict:
    """``secure``: a directory of ``secure.enrol`` with robots robot0..: TLS, credentials and access control.
    ``ros2``: a ``ros2-bridge`` process follows the backend meanwhile (it publishes every robot's path)."""
    graph = read_pose_graph(path)
    plans = {f"robot{i}": list(stream(graph, robot=f"robot{i}", source=f"bench-{i}")) for i in range(robots)}
    n_msgs = sum(len(b) for batches in plans.values() for b in batches)
    sent_at: dict[int, float] = {}
    latency: dict[int, float] = {}
    arrived = threading.Event() if closed_loop else None

    def on_update(u: PoseUpdate) -> None:
        now = time.perf_counter()
        for i in u.ids:
            if i in sent_at and i not in latency:
                latency[i] = now - sent_at[i]
                if arrived is not None:
                    arrived.set()

    with (
        BackendProcess(tmp / f"run-{robots}{tag}", free_port(), config=cfg_file, secure=secure) as backend,
        _bridge(backend.endpoint) if ros2 else contextlib.nullcontext(),
    ):
        clients = [
            BackendClient(
                [backend.endpoint],
                robot=r,
                source=f"bench-{i}",
                on_pose_update=on_update if (measure_latency and i == 0) else None,
                identity=security.identity(secure, r) if secure is not None else None,
            )
            for i, r in enumerate(plans)
        ]
        try:
            for c in clients:
                if not c.wait_backend(30):
                    raise RuntimeError("backend did not come up")
            t0 = time.perf_counter()
            threads = [
                threading.Thread(target=_send, args=(c, plans[c.robot], sent_at if i == 0 else None, arrived))
                for i, c in enumerate(clients)
            ]
            for t in threads:
                t.start()
            for t in threads:
                t.join()
            for c in clients:
                if not c.wait_acked(timeout=600):
                    raise RuntimeError(f"{c.source}: not everything was acknowledged")
            last = plans["robot0"][-1][0].id
            deadline = time.monotonic() + 120
            while measure_latency and last not in latency and time.monotonic() < deadline:
                time.sleep(0.001)
            total = time.perf_counter() - t0
        finally:
            for c in clients:
                c.close()
    out = {"total_s": total, "msgs_per_s": n_msgs / total, "messages": n_msgs}
    if measure_latency:
        lat = np.array(list(latency.values())) * 1e3
        out.update(
            e2e_p50_ms=float(np.percentile(lat, 50)),
            e2e_p99_ms=float(np.percentile(lat, 99)),
            e2e_samples=int(lat.size),
        )
    return out


@contextlib.contextmanager
def _bridge(endpoint: str):
    """``msn-backend ros2-bridge`` as a child process, ready before the stream starts; ended by its PID."""
    cmd = [sys.executable, "-m", "msn_backend.cli", "ros2-bridge", "--connect", endpoint]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        line = proc.stdout.readline()
        if "ros2 bridge ready" not in line:
            raise RuntimeError(f"the ROS 2 bridge did not start: {line.strip()} {proc.stdout.read()[-2000:]}")
        yield proc
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=10)


def _inproc_once(batches, cfg: Config, run_dir: Path) -> tuple[float, float]:
    """(total_s, p99 update ms) of the in-process core over the stream, one update per pose."""
    backend = Backend.create(cfg, run_dir)
    backend.wait_ready()
    t0 = time.perf_counter()
    feed(backend, batches)  # until the last pose is in the graph, as total_s over Zenoh
    total = time.perf_counter() - t0
    return total, backend.close()["p99_update_ms"]


def run(path: str | Path, cfg: Config, repeat: int = 1, tls: bool = False, ros2: bool = False) -> dict:
    """``repeat`` > 1 alternates in-process and closed-loop passes and reports the median of each side: the
    latency goal compares the two, and this machine's speed drifts between minutes.

    ``tls``: the closed-loop and one-front-end passes again through ``serve --secure`` (TLS, client
    certificates, credentials, access control; enrolled in a temporary directory), each right after its plain
    tcp twin, and the ratios secure / plain of the same run. ``ros2``: the closed-loop pass again with a ROS 2
    bridge process following the backend, right after its twin without one."""
    if repeat < 1:
        raise ValueError(f"repeat must be at least 1, got {repeat}")
    path = Path(path)
    out: dict = {"benchmark": "transport", "dataset": path.name}
    inproc_total, inproc_p99, closed = [], [], []
    with tempfile.TemporaryDirectory(prefix="msn-bench-") as tmp:
        tmp = Path(tmp)
        batches = encoded_stream(path, cfg)
        secure = security.enrol(tmp / "secure", ["robot0"]) if tls else None
        secure_closed: list[dict] = []
        ros2_closed: list[dict] = []
        cfg_file = tmp / "config.yaml"
        cfg_file.write_text(dump_config(cfg))
        for i in range(repeat):
            total, p99 = _inproc_once(batches, cfg, tmp / f"inproc-{i}")
            inproc_total.append(total)
            inproc_p99.append(p99)
            # Latency without a backlog: each pose is sent when the previous one's PoseUpdate arrived.
            closed.append(
                _over_zenoh(path, cfg_file, tmp, robots=1, measure_latency=True, closed_loop=True, tag=f"-closed-{i}")
            )
            if ros2:
                ros2_closed.append(
                    _over_zenoh(path, cfg_file, tmp, 1, True, closed_loop=True, tag=f"-ros2-closed-{i}", ros2=True)
                )
            if secure is not None:
                secure_closed.append(
                    _over_zenoh(path, cfg_file, tmp, 1, True, closed_loop=True, tag=f"-tls-closed-{i}", secure=secure)
                )
        one = _over_zenoh(path, cfg_file, tmp, robots=1, measure_latency=True)
        secure_one = _over_zenoh(path, cfg_file, tmp, 1, True, tag="-tls", secure=secure) if secure else None
        four = _over_zenoh(path, cfg_file, tmp, robots=4, measure_latency=False)
    med = float(np.median(inproc_total))
    out.update(
        inproc_total_s=med,
        inproc_p99_update_ms=float(np.median(inproc_p99)),
        total_s=one["total_s"],
        msgs_per_s=one["msgs_per_s"],
        msgs_per_s_4_frontends=four["msgs_per_s"],
        total_s_4_frontends=four["total_s"],
        e2e_p50_ms=float(np.median([c["e2e_p50_ms"] for c in closed])),
        e2e_p99_ms=float(np.median([c["e2e_p99_ms"] for c in closed])),
        e2e_samples=closed[-1]["e2e_samples"],
        e2e_closed_loop_total_s=float(np.median([c["total_s"] for c in closed])),
        e2e_saturated_p50_ms=one["e2e_p50_ms"],
        e2e_saturated_p99_ms=one["e2e_p99_ms"],
        overhead_ratio=one["total_s"] / med,
        repeat=repeat,
    )
    if ros2_closed:
        p99 = float(np.median([c["e2e_p99_ms"] for c in ros2_closed]))
        out.update(
            ros2_e2e_p50_ms=float(np.median([c["e2e_p50_ms"] for c in ros2_closed])),
            ros2_e2e_p99_ms=p99,
            ros2_e2e_p99_ratio=p99 / out["e2e_p99_ms"],
        )
    if secure_one is not None:
        p99 = float(np.median([c["e2e_p99_ms"] for c in secure_closed]))
        out.update(
            tls_e2e_p50_ms=float(np.median([c["e2e_p50_ms"] for c in secure_closed])),
            tls_e2e_p99_ms=p99,
            tls_msgs_per_s=secure_one["msgs_per_s"],
            tls_total_s=secure_one["total_s"],
            tls_e2e_p99_ratio=p99 / out["e2e_p99_ms"],
            tls_msgs_per_s_ratio=secure_one["msgs_per_s"] / one["msgs_per_s"],
        )
    if repeat > 1:
        out.update(
            inproc_p99_runs_ms=inproc_p99,
            e2e_p99_runs_ms=[c["e2e_p99_ms"] for c in closed],
            e2e_closed_loop_total_runs_s=[c["total_s"] for c in closed],
            inproc_total_runs_s=inproc_total,
        )
    return out
