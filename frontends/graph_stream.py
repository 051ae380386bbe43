"""Stream messages to a running backend over Zenoh, as a robot would (``msn-frontend graph`` and ``sim``)."""

from __future__ import annotations

import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path

from frontends.client import BackendClient
from frontends.posegraph import read_pose_graph, stream
from msn_backend.schema import InboundMessage


class BackendUnavailable(RuntimeError):
    pass


def stream_batches_to_backend(
    batches: Sequence[Sequence[InboundMessage]],
    connect: list[str],
    *,
    robot: str,
    source: str,
    rate_hz: float = 0.0,
    timeout_s: float = 120.0,
    progress: Callable[[int, int], None] | None = None,
) -> dict:
    """Send the batches in order (``rate_hz`` batches per second, 0: as fast as acknowledged); wait for the last ack.

    The messages must already carry ``source`` (the client refuses others) and increasing ``seq``.
    """
    n_msgs = sum(len(b) for b in batches)
    period = 1.0 / rate_hz if rate_hz > 0 else 0.0
    with BackendClient(connect, robot=robot, source=source, connect_wait_s=timeout_s) as client:
        if not client.wait_backend(timeout=timeout_s):
            raise BackendUnavailable(f"no backend answered at {connect} within {timeout_s} s")
        t0 = time.perf_counter()
        sent = 0
        try:
            for n, batch in enumerate(batches):
                for msg in batch:
                    client.send(msg)
                    sent += 1
                if progress is not None:
                    progress(n + 1, len(batches))
                if period:
                    time.sleep(max(0.0, t0 + (n + 1) * period - time.perf_counter()))
            sent_s = time.perf_counter() - t0
            ok = client.wait_acked(timeout=timeout_s, stalled=True)  # a busy backend is waited for
        except KeyboardInterrupt:
            # Said before the client closes: what was sent and what the backend holds (it journals before acking).
            print(f"interrupted after {sent} of {n_msgs} messages; the backend acknowledged up to seq {client.acked}, "
                  f"{client.pending} unacknowledged", file=sys.stderr)  # fmt: skip
            raise
        total_s = time.perf_counter() - t0
        return {
            "robot": robot,
            "source": source,
            "batches": len(batches),
            "messages": n_msgs,
            "acked_seq": client.acked,
            "all_acked": ok,
            "resent": client.resends,
            "refused": len(client.refused),
            "send_s": sent_s,
            "total_s": total_s,
            "msgs_per_s": n_msgs / total_s if total_s > 0 else 0.0,
        }


def stream_to_backend(
    path: str | Path,
    connect: list[str],
    *,
    robot: str = "robot",
    source: str | None = None,
    rate_hz: float = 0.0,
    timeout_s: float = 120.0,
    progress: Callable[[int, int], None] | None = None,
) -> dict:
    """Send every pose with its odometry and loops; wait until the backend acknowledged all of it."""
    graph = read_pose_graph(path)
    source = source or f"graph-{robot}"
    batches = list(stream(graph, robot=robot, source=source))
    sent = stream_batches_to_backend(
        batches, connect, robot=robot, source=source, rate_hz=rate_hz, timeout_s=timeout_s, progress=progress
    )
    poses = sent.pop("batches")
    skipped = len(graph.skipped)
    return {"path": str(graph.path), "robot": robot, "source": source, "poses": poses, "skipped_edges": skipped, **sent}
