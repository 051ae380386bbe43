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


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="msn-frontend", description="Front-ends for msn-backend.")
    sub = p.add_subparsers(dest="command", required=True)
    c = sub.add_parser("check", help="parse a g2o/TORO pose graph and summarize the message stream it makes")
    c.add_argument("path")
    c.add_argument("--json", action="store_true", help="one line of JSON")
    c.set_defaults(func=cmd_check)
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
