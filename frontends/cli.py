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
    from frontends.graph_stream import stream_to_backend

    summary = _streamed(
        "poses",
        lambda update: stream_to_backend(
            args.path,
            args.connect,
            robot=args.robot,
            source=args.source,
            rate_hz=args.rate,
            timeout_s=args.timeout,
            progress=update,
        ),
    )
    if summary is None:
        return 1
    print(json.dumps(summary))
    return 0 if summary["all_acked"] else 1


def _streamed(label: str, send) -> dict | None:
    """Run ``send(progress)`` under a progress bar; None (reported on stderr) when no backend answered."""
    from frontends.graph_stream import BackendUnavailable

    update, bar = progress_bar(label)
    try:
        with bar:
            return send(update)
    except BackendUnavailable as exc:
        print(f"error: {exc}", file=sys.stderr)
        return None


DEFAULT_CONNECT = "tcp/127.0.0.1:7447"


def cmd_sim(args: argparse.Namespace) -> int:
    """Drive a ground-truth trajectory as a simulated robot; stream its keyframes and odometry to a backend."""
    from frontends.sim import SimConfig, Simulator, read_trajectory

    try:
        config = SimConfig(seed=args.seed, outliers=args.outliers, keyframe_distance_m=args.keyframe_distance)
        sim = Simulator(read_trajectory(args.path, args.format), config)
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    source = args.source or f"sim-{args.robot}"
    batches = sim.batches(robot=args.robot, source=source)
    summary = {
        "path": args.path,
        "robot": args.robot,
        "source": source,
        **sim.summary(),
        "messages": sum(len(b) for b in batches),
        "all_acked": None,
    }
    if args.dry_run:
        print(json.dumps(summary))
        return 0
    from frontends.graph_stream import stream_batches_to_backend

    if args.outliers > 0:
        print(
            "note: the false loops arrive as verified RelativePose loops; a backend with the default config trusts "
            "those (robust kernel only). Serve with --config configs/loops.yaml to send them through every layer.",
            file=sys.stderr,
        )
    sent = _streamed(
        "keyframes",
        lambda update: stream_batches_to_backend(
            batches,
            args.connect or [DEFAULT_CONNECT],
            robot=args.robot,
            source=source,
            rate_hz=args.rate,
            timeout_s=args.timeout,
            progress=update,
        ),
    )
    if sent is None:
        return 1
    summary.update({k: sent[k] for k in ("all_acked", "acked_seq", "resent", "send_s", "total_s", "msgs_per_s")})
    print(json.dumps(summary))
    return 0 if summary["all_acked"] else 1


def progress_bar(label: str):
    """A rich progress bar on stderr: (update(done, total), context manager)."""
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    bar = Progress(
        TextColumn(label),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        console=Console(stderr=True),
        transient=True,
    )
    task = bar.add_task(label, total=None)

    def update(done: int, total: int) -> None:
        if done % 25 == 0 or done == total:
            bar.update(task, completed=done, total=total)

    return update, bar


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
    s = sub.add_parser(
        "sim",
        help="drive a ground-truth trajectory (KITTI/TUM) as a simulated robot with features and noisy odometry",
    )
    s.add_argument("path", help="trajectory file")
    s.add_argument("--format", choices=["kitti", "tum"], default="kitti", help="trajectory format (default: kitti)")
    s.add_argument(
        "--connect", action="append", help=f"backend endpoint, repeatable (default: {DEFAULT_CONNECT}, loopback)"
    )
    s.add_argument("--outliers", type=float, default=0.0, help="share of false loop candidates, 0 to 0.9")
    s.add_argument("--seed", type=int, default=0, help="seed of every random draw (default: 0)")
    s.add_argument("--robot", default="robot", help="robot name (default: robot)")
    s.add_argument("--source", help="front-end id (default sim-<robot>)")
    s.add_argument("--rate", type=float, default=0.0, help="keyframes per second (default: as fast as acked)")
    s.add_argument("--keyframe-distance", type=float, default=2.0, help="metres travelled per keyframe (default 2)")
    s.add_argument("--timeout", type=float, default=120.0, help="seconds to wait for the backend and final ack")
    s.add_argument("--dry-run", action="store_true", help="only print the summary; do not connect")
    s.set_defaults(func=cmd_sim)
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
