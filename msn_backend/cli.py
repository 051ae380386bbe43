"""``msn-backend``: a thin command line over library functions."""

from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path

from frontends.cli import progress_bar
from msn_backend.config import ConfigError, load_config

log = logging.getLogger("msn_backend")


def cmd_demo(args: argparse.Namespace) -> int:
    from msn_backend.demo import demo_dataset, run_demo

    cfg = load_config(args.config)
    path = Path(args.dataset) if args.dataset else demo_dataset(Path(args.data))
    r = run_demo(path, Path(args.run_dir), cfg, args.config, args.overwrite)
    s, b, sent = r["session"], r["backend"], r["sent"]
    print(
        f"\n{Path(r['dataset']).name}: {s['poses']} poses, {s['factors']} factors {s['factors_by_kind']}\n"
        f"  streamed           {sent['messages']} messages over Zenoh in {sent['total_s']:.1f} s "
        f"({sent['msgs_per_s']:.0f} msg/s), all acknowledged: {sent['all_acked']}\n"
        f"  final error        {s['error']:.6g}   (after the final batch refinement)\n"
        f"  batch optimum      {r['batch_error']:.6g}   (LM on the same graph, best start: {r['batch_init']})\n"
        f"  error ratio        {s['error'] / r['batch_error']:.6f}\n"
        f"  update latency     p50 {b.get('p50_update_ms', 0):.2f} ms, p99 {b.get('p99_update_ms', 0):.2f} ms "
        f"over {b.get('updates', 0)} updates\n"
        f"  refinements        {b.get('refinements_applied', 0)} applied of {b.get('refinements_started', 0)} run\n"
        f"  session directory  {args.run_dir}  (msn-backend inspect {args.run_dir})"
    )
    return 0


def cmd_bench(args: argparse.Namespace) -> int:
    cfg = load_config(args.config)
    if args.what == "pgo":
        from msn_backend.bench import pgo

        update, bar = progress_bar(Path(args.path).name)
        with bar:
            result = pgo.run(args.path, cfg, run_dir=args.run_dir, progress=update)
    elif args.what == "mapping":
        from msn_backend.bench import mapping

        update, bar = progress_bar(Path(args.path).name)
        with bar:
            result = mapping.run(args.path, budget_s=args.budget_s, progress=update)
    elif args.what == "loops":
        from frontends.sim import TrajectoryFormat
        from msn_backend.bench import loops

        update, bar = progress_bar(Path(args.path).name)
        with bar:
            result = loops.run(
                args.path, TrajectoryFormat(args.format), cfg, outliers=args.outliers, seed=args.seed, progress=update
            )
    else:
        from msn_backend.bench import transport

        result = transport.run(args.path, cfg)
    _print_report(result, args.json)
    return 0


def _print_report(report: dict, as_json: bool) -> None:
    """One JSON object on one line (what scripts parse), or aligned ``key value`` lines for people."""
    if as_json:
        print(json.dumps(report))
        return
    width = max(map(len, report), default=0) + 2
    for k, v in report.items():
        print(f"{k:{width}s}{v}")


def cmd_config(args: argparse.Namespace) -> int:
    from msn_backend.config import dump_config, iter_field_docs

    cfg = load_config(args.config)
    if args.docs:
        for key, text in iter_field_docs():
            print(f"{key:40s} {text}")
    else:
        print(dump_config(cfg), end="")
    return 0


def cmd_serve(args: argparse.Namespace) -> int:
    from msn_backend.service import serve

    cfg = load_config(args.config)
    return serve(cfg, args.run_dir, resume=args.resume, listen=args.listen or None, zenoh_file=args.zenoh_config)


def cmd_inspect(args: argparse.Namespace) -> int:
    from msn_backend.inspect import summarize

    _print_report(summarize(args.run_dir), args.json)
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="msn-backend", description="SLAM backend: one iSAM2 graph fed over Zenoh.")
    p.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = p.add_subparsers(dest="command", required=True)

    d = sub.add_parser("demo", help="start the backend, stream sphere2500 into it over Zenoh, summarize")
    d.add_argument("--data", default="../shared/data", help="shared data folder (default ../shared/data)")
    d.add_argument("--dataset", help="pose-graph file to use instead of sphere2500")
    d.add_argument("--config", help="config preset (default configs/default.yaml)")
    d.add_argument("--run-dir", default="runs/demo", help="session directory to write")
    d.add_argument("--overwrite", action="store_true", help="replace an existing run directory")
    d.set_defaults(func=cmd_demo)

    s = sub.add_parser("serve", help="run the backend as a Zenoh service (embedded router on loopback)")
    s.add_argument("--config", help="config preset (default configs/default.yaml)")
    s.add_argument("--run-dir", required=True, help="session directory")
    s.add_argument("--resume", action="store_true", help="rebuild the graph from the run directory's journal")
    s.add_argument("--listen", action="append", help="Zenoh endpoint to listen on (repeatable; overrides config)")
    s.add_argument("--zenoh-config", help="a Zenoh JSON5 config file (e.g. configs/zenoh/tls-example.json5)")
    s.set_defaults(func=cmd_serve)

    i = sub.add_parser("inspect", help="summarize a session directory")
    i.add_argument("run_dir")
    i.add_argument("--json", action="store_true", help="print one JSON object")
    i.set_defaults(func=cmd_inspect)

    b = sub.add_parser("bench", help="benchmarks; --json prints one JSON object last")
    b.add_argument(
        "what",
        choices=["pgo", "transport", "loops", "mapping"],
        help="pgo: in-process vs bare iSAM2 and batch LM; transport: the same over Zenoh; "
        "loops: the simulator's robot with false loop candidates, against accept-all, GNC and an oracle; "
        "mapping: neural submaps on an RGB-D folder, held-out view synthesis",
    )
    b.add_argument("path", help="pose-graph file (g2o or TORO), or a trajectory for loops")
    b.add_argument("--format", choices=["kitti", "tum"], default="kitti", help="loops: trajectory format")
    b.add_argument("--outliers", type=float, default=0.5, help="loops: share of false loop candidates")
    b.add_argument("--seed", type=int, default=0, help="loops: simulator seed")
    b.add_argument("--budget-s", type=float, default=600.0, help="mapping: wall-clock training budget")
    b.add_argument("--config", help="config preset (default configs/default.yaml)")
    b.add_argument("--run-dir", help="keep the session directory here (default: a temporary one)")
    b.add_argument("--json", action="store_true", help="print one JSON object")
    b.set_defaults(func=cmd_bench)

    c = sub.add_parser("config", help="print the effective configuration")
    c.add_argument("--config", help="config preset (default configs/default.yaml)")
    c.add_argument("--docs", action="store_true", help="print every key with its docstring")
    c.set_defaults(func=cmd_config)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.WARNING, format="%(levelname)s %(message)s")
    try:
        return args.func(args)
    except ConfigError as exc:
        print(f"config error: {exc}", file=sys.stderr)
        return 2
    except (FileNotFoundError, ValueError, RuntimeError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
