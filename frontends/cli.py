"""``msn-frontend``: front-ends that feed a backend. Thin over the library functions in ``frontends``."""

from __future__ import annotations

import argparse
import json
import sys

from frontends.posegraph import PoseGraphError, plan, read_pose_graph


def cmd_check(args: argparse.Namespace) -> int:
    """Parse a pose-graph file and report the stream a robot would send, without sending it."""
    graph = read_pose_graph(args.path)
    steps = plan(graph)
    report = {
        "path": str(graph.path),
        "planar": graph.planar,
        "poses": len(steps),
        "vertices_in_file": len(graph.vertices),
        "edges": len(graph.edges),
        "odometry": sum(1 for s in steps if s.odometry is not None),
        "loops": sum(len(s.loops) for s in steps),
        "first_pose": steps[0].pose_id,
        "chained_in_id_order": all(b.pose_id > a.pose_id for a, b in zip(steps, steps[1:], strict=False)),
    }
    print(json.dumps(report, indent=None if args.json else 2))
    return 0


def cmd_graph(args: argparse.Namespace) -> int:
    """Stream a pose-graph file to a running backend as a robot would, then wait for the last ack."""
    import time

    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    from frontends.client import BackendClient
    from frontends.posegraph import stream

    graph = read_pose_graph(args.path)
    source = args.source or f"graph-{args.robot}"
    batches = list(stream(graph, robot=args.robot, source=source))
    n_msgs = sum(len(b) for b in batches)
    period = 1.0 / args.rate if args.rate else 0.0
    bar = Progress(
        TextColumn("poses"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        console=Console(stderr=True),
        transient=True,
    )
    with BackendClient(args.connect, robot=args.robot, source=source) as client:
        if not client.wait_backend(timeout=args.timeout):
            print(f"error: no backend answered at {args.connect} within {args.timeout} s", file=sys.stderr)
            return 1
        t0 = time.perf_counter()
        with bar:
            task = bar.add_task("poses", total=len(batches))
            for n, batch in enumerate(batches):
                for msg in batch:
                    client.send(msg)
                bar.update(task, completed=n + 1)
                if period:
                    time.sleep(max(0.0, t0 + (n + 1) * period - time.perf_counter()))
        sent_s = time.perf_counter() - t0
        ok = client.wait_acked(timeout=args.timeout)
        total_s = time.perf_counter() - t0
        summary = {
            "path": str(graph.path),
            "robot": args.robot,
            "source": source,
            "poses": len(batches),
            "messages": n_msgs,
            "acked_seq": client.acked,
            "all_acked": ok,
            "resent": client.resends,
            "send_s": sent_s,
            "total_s": total_s,
            "msgs_per_s": n_msgs / total_s if total_s > 0 else 0.0,
        }
    print(json.dumps(summary))
    return 0 if ok else 1


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="msn-frontend", description="Front-ends for msn-backend.")
    sub = p.add_subparsers(dest="command", required=True)
    c = sub.add_parser("check", help="parse a g2o/TORO pose graph and summarize the message stream it makes")
    c.add_argument("path")
    c.add_argument("--json", action="store_true", help="one line of JSON")
    c.set_defaults(func=cmd_check)
    g = sub.add_parser("graph", help="stream a g2o/TORO pose graph to a running backend")
    g.add_argument("path")
    g.add_argument("--connect", action="append", required=True, help="backend endpoint, e.g. tcp/127.0.0.1:7447")
    g.add_argument("--robot", default="robot", help="robot name (default: robot)")
    g.add_argument("--source", help="front-end id (default graph-<robot>; keep it to resume a stream)")
    g.add_argument("--rate", type=float, default=0.0, help="new poses per second (default: as fast as acked)")
    g.add_argument("--timeout", type=float, default=120.0, help="seconds to wait for the backend and final ack")
    g.set_defaults(func=cmd_graph)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except PoseGraphError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
