"""``msn-backend bench load``: many front-end processes at a fixed rate against one real ``serve``.

Each front-end is a process of its own (``python -m benchmarks.load --frontend ...``) that drives a robot
round a circle (:func:`robot_steps`): a keyframe and its odometry per step, true loops now and then, at ``rate``
messages per second for ``duration_s``. It reports what it sent, what was acknowledged and how long each ack
took. The benchmark samples the backend's memory meanwhile, copies its journal half-way (a kill at that point),
and at the end reads the journal back: every acknowledged seq must be in it once, and both sessions (the copy
and the whole run) must resume.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from pathlib import Path

import gtsam
import numpy as np

from msn_backend.config import Config, dump_config
from msn_backend.launch import BackendProcess, free_port

STEP_M = 1.0
LAP_M = 100.0
LOOP_EVERY = 10
"""Keyframes between two groups of loops of a front-end."""
ODO_SIGMA = (0.01, 0.05)  # rad, m
STOP_TIMEOUT_S = 600.0
"""How long serve may take to stop (its final refinement of the whole map) before it is killed."""
COV = np.diag([ODO_SIGMA[0] ** 2] * 3 + [ODO_SIGMA[1] ** 2] * 3)


def _rss_mb(pid: int) -> float:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return float("nan")


def robot_steps(seed: int, stamp: Callable[..., object]):
    """A robot driving laps of a circle (LAP_M around), one keyframe per STEP_M: per step a keyframe, its
    odometry (with noise), and every LOOP_EVERY steps from the second lap on a group of three loops to the same
    places one lap before, as a place recognizer finds them: a robot in a building. (A random walk that never
    comes back is the hard case of another benchmark: its lever arms grow until iSAM2's Cholesky fails, in
    plain GTSAM at 1800 poses of 1 m steps.) Yields each step's messages, made by ``stamp(cls, **fields)``."""
    from msn_backend.schema import Keyframe, Pose, RelativeKind, RelativePose

    rng = np.random.default_rng(seed)
    lap = round(LAP_M / STEP_M)
    step = gtsam.Pose3(gtsam.Rot3.Yaw(2 * math.pi / lap), np.array([STEP_M, 0.0, 0.0]))
    start = gtsam.Pose3(gtsam.Rot3.Yaw(rng.uniform(-math.pi, math.pi)), np.array([*rng.uniform(-50, 50, 2), 0.0]))
    cov = COV.ravel().tolist()

    def truth(i: int) -> gtsam.Pose3:
        return start.compose(gtsam.Pose3.Expmap(gtsam.Pose3.Logmap(step) * i))

    def pose(T: gtsam.Pose3) -> Pose:
        q = T.rotation().toQuaternion()
        return Pose(t=T.translation().tolist(), q=[q.x(), q.y(), q.z(), q.w()])

    def measured(a: int, b: int) -> Pose:
        xi = np.concatenate([rng.normal(0, ODO_SIGMA[0], 3), rng.normal(0, ODO_SIGMA[1], 3)])
        return pose(truth(a).between(truth(b)).compose(gtsam.Pose3.Expmap(xi)))

    i = 0
    while True:
        msgs = [stamp(Keyframe, id=i, stamp_ns=int(i * 1e8), T_world_cam=pose(truth(i)))]
        if i > 0:
            msgs.append(stamp(RelativePose, kind=RelativeKind.ODOMETRY, from_id=i - 1, to_id=i, stamp_ns=int(i * 1e8),
                              T_from_to=measured(i - 1, i), covariance=cov))  # fmt: skip
        if i >= lap + 2 and i % LOOP_EVERY == 0:
            for a in (i, i - 1, i - 2):
                msgs.append(stamp(RelativePose, kind=RelativeKind.LOOP, from_id=a, to_id=a - lap,
                                  stamp_ns=int(i * 1e8), T_from_to=measured(a, a - lap), covariance=cov))  # fmt: skip
        yield msgs
        i += 1


def frontend(endpoint: str, robot: str, rate: float, duration_s: float, seed: int) -> dict:
    """One front-end's run (in its own process): send, wait for the last ack, report."""
    from frontends.client import BackendClient

    sent_at: dict[int, float] = {}
    latencies: list[float] = []
    seen = [-1]

    def on_ack(seq: int) -> None:
        now = time.monotonic()
        for s in range(seen[0] + 1, seq + 1):
            t = sent_at.pop(s, None)
            if t is not None:
                latencies.append(now - t)
        seen[0] = max(seen[0], seq)

    max_backlog = 0
    source = f"load-{robot}"
    with BackendClient([endpoint], robot=robot, source=source, on_ack=on_ack, connect_wait_s=60) as client:
        if not client.wait_backend(60):
            raise RuntimeError(f"{source}: no backend at {endpoint}")
        t0 = time.monotonic()
        n = keyframes = 0
        steps = robot_steps(seed, client.stamp)
        while time.monotonic() - t0 < duration_s:
            msgs = next(steps)  # stamped now: every seq it hands out is sent
            for m in msgs:
                sent_at[m.seq] = time.monotonic()
                client.send(m)
            n += len(msgs)
            keyframes += 1
            max_backlog = max(max_backlog, client.pending)
            time.sleep(max(0.0, t0 + n / rate - time.monotonic()))
        send_s = time.monotonic() - t0
        all_acked = client.wait_acked(timeout=600)
        lat = np.array(latencies) * 1e3
        return {
            "robot": robot,
            "source": source,
            "sent": n,
            "keyframes": keyframes,
            "acked": client.acked + 1,
            "all_acked": all_acked,
            "refused": len(client.refused),
            "resent": client.resends,
            "send_s": send_s,
            "drain_s": time.monotonic() - t0 - send_s,
            "max_backlog": max_backlog,
            "ack_p50_ms": float(np.percentile(lat, 50)) if lat.size else float("nan"),
            "ack_p99_ms": float(np.percentile(lat, 99)) if lat.size else float("nan"),
            "ack_max_ms": float(lat.max()) if lat.size else float("nan"),
            "cpu_s": time.process_time(),
        }


def journal_census(path: Path) -> tuple[dict[str, set[int]], int]:
    """Per source, the seqs the journal holds (accepted or refused), and how many it holds twice."""
    from msn_backend import schema
    from msn_backend.storage.journal import MessageEntry, RefusalEntry, read_journal

    seqs: dict[str, set[int]] = {}
    duplicated = 0
    for e in read_journal(path).entries:
        if isinstance(e, MessageEntry):
            m = schema.decode(e.data, e.message_type)
            key = (m.source, m.seq)
        elif isinstance(e, RefusalEntry):
            key = (e.source, e.seq)
        else:
            continue
        have = seqs.setdefault(key[0], set())
        duplicated += key[1] in have
        have.add(key[1])
    return seqs, duplicated


def _cpu_s(pid: int) -> tuple[float, float]:
    """CPU seconds (user + system) of a process (all its threads) and of every process under it (serve's
    refinement worker and mapping node), as /proc has them now."""
    tick = os.sysconf("SC_CLK_TCK")
    own = under = 0.0
    todo = [(pid, True)]
    while todo:
        p, top = todo.pop()
        try:
            fields = Path(f"/proc/{p}/stat").read_text().rsplit(")", 1)[1].split()
            t = (int(fields[11]) + int(fields[12])) / tick
            own, under = (own + t, under) if top else (own, under + t)
            for task in Path(f"/proc/{p}/task").iterdir():
                todo += [(int(c), False) for c in (task / "children").read_text().split()]
        except (OSError, ValueError, IndexError):
            continue  # gone meanwhile
    return own, under


def _resumes(run_dir: Path) -> dict:
    from msn_backend.backend import Backend

    t0 = time.perf_counter()
    b = Backend.resume(run_dir, workers=False)
    out = {"poses": b.summary()["poses"], "resume_s": time.perf_counter() - t0}
    b.close()
    return out


def run(
    cfg: Config,
    frontends: int = 8,
    rate: float = 200.0,
    duration_s: float = 120.0,
    progress: Callable[[int, int], None] | None = None,
) -> dict:
    with tempfile.TemporaryDirectory(prefix="msn-bench-load-") as tmp:
        tmp = Path(tmp)
        cfg_file = tmp / "config.yaml"
        cfg_file.write_text(dump_config(cfg))
        run_dir = tmp / "run"
        backend = BackendProcess(run_dir, free_port(), config=cfg_file).start()
        rss: list[float] = [_rss_mb(backend.proc.pid)]
        stop = threading.Event()

        def sample() -> None:
            while not stop.wait(0.5):
                rss.append(_rss_mb(backend.proc.pid))

        sampler = threading.Thread(target=sample, daemon=True)
        procs: list[subprocess.Popen] = []
        try:
            sampler.start()
            procs += [
                subprocess.Popen(
                    [
                        sys.executable,
                        "-m",
                        "benchmarks.load",
                        "--frontend",
                        backend.endpoint,
                        f"r{k}",
                        str(rate),
                        str(duration_s),
                        str(k),
                    ],
                    stdout=subprocess.PIPE,
                    text=True,
                )  # fmt: skip
                for k in range(frontends)
            ]
            t0 = time.monotonic()
            cpu_start = _cpu_s(backend.proc.pid)
            mid = run_dir.parent / "mid"
            while time.monotonic() - t0 < duration_s / 2:
                time.sleep(0.2)
            mid.mkdir()  # the session as a SIGKILL half-way would leave it
            shutil.copy(run_dir / "config.yaml", mid / "config.yaml")
            shutil.copy(run_dir / "journal.msnj", mid / "journal.msnj")
            reports = []
            for k, p in enumerate(procs):
                out, _ = p.communicate(timeout=duration_s + 600)
                if progress is not None:
                    progress(k + 1, frontends)
                lines = out.strip().splitlines()
                reports.append(json.loads(lines[-1]) if p.returncode == 0 and lines else {"failed": p.returncode})
            alive = backend.proc.poll() is None
            wall_s, cpu_end = time.monotonic() - t0, _cpu_s(backend.proc.pid)
            stop.set()
            sampler.join()
            rss_end = _rss_mb(backend.proc.pid)
        finally:
            stop.set()
            for p in procs:
                if p.poll() is None:  # a failure above: none of them outlives the benchmark
                    p.kill()
                    p.wait()
            stopping = time.monotonic()
            backend.stop(timeout=STOP_TIMEOUT_S)
            stop_s = time.monotonic() - stopping
        serve_rc = backend.proc.returncode
        summary_file = run_dir / "summary.json"
        summary = json.loads(summary_file.read_text()) if summary_file.is_file() else {}
        seqs, duplicated = journal_census(run_dir / "journal.msnj")
        lost = sum(len(set(range(r["acked"])) - seqs.get(r["source"], set())) for r in reports if "failed" not in r)
        resumed, resumed_mid = _resumes(run_dir), _resumes(mid)
        ok = [r for r in reports if "failed" not in r]
        p99 = max((r["ack_p99_ms"] for r in ok), default=float("nan"))
        sent = sum(r["sent"] for r in ok)
        return {
            "benchmark": "load",
            "frontends": frontends,
            "rate_per_frontend": rate,
            "duration_s": duration_s,
            "frontends_failed": len(reports) - len(ok),
            "sent": sent,
            "keyframes": sum(r["keyframes"] for r in ok),
            "acked": sum(r["acked"] for r in ok),
            "refused": sum(r["refused"] for r in ok),
            "lost_acked": lost,
            "duplicated": duplicated,
            "ack_p50_ms": float(np.median([r["ack_p50_ms"] for r in ok])) if ok else float("nan"),
            "ack_p99_ms": p99,
            "ack_max_ms": max((r["ack_max_ms"] for r in ok), default=float("nan")),
            "max_backlog": max((r["max_backlog"] for r in ok), default=0),
            "drain_s": max((r["drain_s"] for r in ok), default=float("nan")),
            # Where the machine's time went while the front-ends ran: serve (with its worker processes) and the
            # front-ends share the cores, so a backend that does not keep up may be short of CPU, not slow.
            "cores": os.cpu_count(),
            "wall_s": wall_s,
            "cpu_s_serve": cpu_end[0] - cpu_start[0],
            "cpu_s_serve_workers": cpu_end[1] - cpu_start[1],
            "cpu_s_frontends": sum(r["cpu_s"] for r in ok),
            "rss_mb_start": rss[0],
            "rss_mb_peak": float(np.nanmax(rss)),
            "rss_mb_end": rss_end,
            "alive_at_end": alive,
            "serve_exit_code": serve_rc,
            "stop_s": stop_s,
            # serve's own account (summary.json): its updates, and what else blocked its intake meanwhile
            "serve_updates": summary.get("updates"),
            "serve_p99_update_ms": summary.get("p99_update_ms"),
            "serve_max_update_ms": summary.get("max_update_ms"),
            "serve_refinements_applied": summary.get("refinements_applied"),
            "serve_chores": summary.get("chores"),
            "kept_up": bool(ok) and len(ok) == len(reports) and all(r["all_acked"] for r in ok) and p99 < 1000.0,
            "achieved_msgs_per_s": sent / max(r["send_s"] for r in ok) if ok else 0.0,
            "resumed_poses": resumed["poses"],
            "resume_s": resumed["resume_s"],
            "resumed_half_way_poses": resumed_mid["poses"],
            "resume_half_way_s": resumed_mid["resume_s"],
        }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--frontend", nargs=5, metavar=("ENDPOINT", "ROBOT", "RATE", "DURATION_S", "SEED"), required=True)
    a = p.parse_args()
    endpoint, robot, rate, duration, seed = a.frontend
    print(json.dumps(frontend(endpoint, robot, float(rate), float(duration), int(seed))), flush=True)


if __name__ == "__main__":
    main()
