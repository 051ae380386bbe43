"""``msn-backend``: a thin command line over library functions."""

from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path

import msn_backend
from frontends.cli import progress_bar
from msn_backend.cliapp import add_verbosity, run, setup_logging
from msn_backend.config import load_config

log = logging.getLogger("msn_backend")


def cmd_demo(args: argparse.Namespace) -> int:
    from msn_backend.demo import GET_RGBD, RGBD_DEMO, demo_dataset, run_demo, run_rgbd_demo

    cfg = load_config(args.config)
    rgbd = Path(args.data) / RGBD_DEMO
    if not args.pose_graph and not args.dataset:
        if rgbd.is_dir():
            r = run_rgbd_demo(rgbd, Path(args.run_dir), args.config, args.overwrite, map_s=args.map_s)
            rp = r["replay"]
            print(
                f"\n{rgbd.name}: {rp['frames']} frames tracked at {rp['frames_per_s']:.1f} frames/s, "
                f"{rp['keyframes']} keyframes, all acknowledged: {rp['all_acked']}\n"
                f"  trajectory error   ATE {100 * r['ate_rmse_m']:.2f} cm RMSE over {r['keyframes_in_graph']} "
                f"keyframes (graph estimate vs the dataset's reference, SE(3)-aligned)\n"
                f"  neural map         {r['submaps']} submap(s), {r['map_iterations']} training steps\n"
                f"  held-out views     PSNR {r['psnr_db']:.2f} dB, {r['held_out_views']} frames no submap trained on "
                f"(320x240, after {r['map_train_s']:.0f} s of training)\n"
                f"  Rerun recording    {r['rrd']}  (rerun {r['rrd']})\n"
                f"  session directory  {args.run_dir}  (msn-backend inspect {args.run_dir})"
            )
            return 0
        print(GET_RGBD.format(path=rgbd), file=sys.stderr)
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
    if args.what != "load" and args.path is None:
        raise ValueError(f"bench {args.what} needs a path")
    if args.what == "load":
        from benchmarks import load

        update, bar = progress_bar("front-ends")
        with bar:
            result = load.run(cfg, args.frontends, args.rate, args.duration_s, progress=update)
    elif args.what == "pgo":
        from benchmarks import pgo

        update, bar = progress_bar(Path(args.path).name)
        with bar:
            result = pgo.run(
                args.path,
                cfg,
                run_dir=args.run_dir,
                progress=update,
                repeat=args.repeat,
                clean=args.clean,
                best_known=args.best_known,
            )
    elif args.what == "mapping":
        from benchmarks import mapping

        update, bar = progress_bar(Path(args.path).name)
        with bar:
            result = mapping.run(args.path, budget_s=args.budget_s, cfg=cfg.submaps, progress=update)
    elif args.what == "loops":
        from benchmarks import loops
        from frontends.sim import SimConfig, TrajectoryFormat

        sim = SimConfig(lookalike_distance_m=tuple(args.lookalike_m), swap_loops=args.swap_loops)
        update, bar = progress_bar(Path(args.path).name)
        with bar:
            result = loops.run(
                args.path,
                TrajectoryFormat(args.format),
                cfg,
                args.outliers,
                args.seed,
                sim,
                progress=update,
                keyframe_hz=args.keyframe_hz,
            )
    elif args.what == "robust":
        from benchmarks import robust

        update, bar = progress_bar(Path(args.path).name)
        with bar:
            result = robust.run(
                args.path,
                cfg,
                robust.OutlierKind(args.kind),
                count=args.count,
                seed=args.seed,
                reverse=args.reverse,
                progress=update,
                write=args.write,
                refutable_only=args.refutable_only,
            )
    elif args.what == "tracking":
        from benchmarks import tracking

        update, bar = progress_bar(Path(args.path).name)
        with bar:
            result = tracking.run(args.path, stride=args.stride, progress=update)
    else:
        from benchmarks import transport

        result = transport.run(args.path, cfg, repeat=args.repeat, tls=args.tls, ros2=args.ros2)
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


def serve_config(config: str | None, run_dir: str | Path, resume: bool):
    """The config ``serve`` runs under: a resumed session's own ``config.yaml`` unless ``--config`` says
    otherwise (the same journal under another config can give another graph, so that is said)."""
    from msn_backend.storage.session import CONFIG

    own = Path(run_dir) / CONFIG
    if not resume:
        return load_config(config)
    if config is None:
        return load_config(own)
    log.warning("resuming %s under %s instead of its own %s: the replay may differ", run_dir, config, own)
    return load_config(config)


def cmd_serve(args: argparse.Namespace) -> int:
    from msn_backend.service import serve
    from msn_backend.storage.session import JOURNAL

    resume = args.resume or (args.create_or_resume and (Path(args.run_dir) / JOURNAL).exists())
    cfg = serve_config(args.config, args.run_dir, resume)
    return serve(
        cfg,
        args.run_dir,
        resume=resume,
        listen=args.listen or None,
        zenoh_file=args.zenoh_config,
        mapping=not args.no_mapping,
        rerun=args.rerun,
        secure=args.secure,
        ros2=args.ros2,
    )


def cmd_map(args: argparse.Namespace) -> int:
    from msn_backend.mapping_node import run_mapping_node

    return run_mapping_node(load_config(args.config), args.connect, args.run_dir, args.parent_pid)


def cmd_ros2_bridge(args: argparse.Namespace) -> int:
    import dataclasses
    import signal
    import threading

    from msn_backend.ros2_bridge import run_bridge

    cfg = load_config(args.config)
    ros2 = cfg.ros2
    if args.domain is not None:
        ros2 = dataclasses.replace(ros2, domain=args.domain)
    if args.namespace is not None:
        ros2 = dataclasses.replace(ros2, namespace=args.namespace)
    stop = threading.Event()
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    prefix = args.prefix or cfg.zenoh.prefix
    return run_bridge(args.connect, ros2, prefix=prefix, stop=stop, parent_pid=args.parent_pid)


def report_console(stderr: bool = False):
    """Rich tables on a terminal; plain text elsewhere (no colour, no emoji codes such as ``:robot:`` in
    ``x:robot:12``, and wide enough that no number is cut)."""
    from rich.console import Console

    tty = (sys.stderr if stderr else sys.stdout).isatty()
    return Console(stderr=stderr, width=None if tty else 1000, no_color=not tty, emoji=False, highlight=tty)


def _graph_view(args: argparse.Namespace):
    from msn_backend.inspect import load_live, load_run

    if args.live:
        return load_live(args.live, prefix=args.prefix, timeout_s=args.timeout_s)
    if not args.run_dir:
        raise ValueError("give a RUN_DIR or --live ENDPOINT")
    return load_run(args.run_dir)


def cmd_inspect(args: argparse.Namespace) -> int:

    from msn_backend import inspect

    view = _graph_view(args)
    # With --json, stdout carries nothing but the JSON object; piped output gets wide tables, not 80 columns.
    console = report_console(stderr=args.json)
    if args.key:
        node = inspect.node_report(view, args.key)
        if args.json:
            print(json.dumps(node.to_json()))
        else:
            inspect.render_node(node, console)
        return 0
    report = inspect.build_report(view, worst=args.worst)
    history = None
    if (args.rrd or args.plot) and view.run_dir is not None and view.source is not inspect.GraphSource.LIVE:
        history = inspect.error_history(view.run_dir)
    if args.rrd:
        from msn_backend.viz.rerun_recording import write_rrd

        console.print(f"wrote {write_rrd(view, args.rrd, history, report)}")
    if args.plot:
        from msn_backend.evaluation import Alignment, TrajectoryFormat
        from msn_backend.viz.plots import GroundTruth, plot_session

        gt = GroundTruth(Path(args.gt), TrajectoryFormat(args.gt_format), Alignment(args.align)) if args.gt else None
        console.print(f"wrote {plot_session(view, args.plot, history, gt, robot=args.robot)}")
    if args.json:
        print(json.dumps(report.to_json()))
    else:
        inspect.render_report(report, console)
    return 0


def cmd_export(args: argparse.Namespace) -> int:
    from msn_backend.export import ExportFormat, export

    if ExportFormat(args.format) is ExportFormat.MCAP:
        from msn_backend.ros2_export import export_mcap

        view = _graph_view(args)
        out = export_mcap(view, args.output or Path(view.run_dir or ".") / "session.mcap")
        print(f"wrote {out['output']}: " + ", ".join(f"{t} {n}" for t, n in sorted(out["messages"].items())))
        return 0
    text = export(_graph_view(args), ExportFormat(args.format), robot=args.robot, max_factors=args.max_factors)
    if args.output:
        Path(args.output).write_text(text)
    else:
        sys.stdout.write(text)
    return 0


def cmd_eval(args: argparse.Namespace) -> int:

    from msn_backend import evaluation as ev

    console = report_console(stderr=args.json)
    if args.what == "colmap":
        opts = ev.ColmapOptions(
            max_image_size=args.max_image_size,
            max_features=args.max_features,
            matching=ev.Matching(args.matching),
            overlap=args.overlap,
            threads=args.threads,
        )
        ref = ev.colmap_reference(args.images, opts, work_dir=args.work_dir)
        out = ref.summary()
        console.print(
            f"COLMAP registered {len(ref.registered)} of {len(ref.images)} images "
            f"({ref.models} model(s), {ref.points3d} points) in {ref.duration_s:.1f} s"
        )
        if args.output:
            from evo.tools import file_interface

            file_interface.write_tum_trajectory_file(args.output, ref.trajectory)
            out["reference_tum"] = args.output
        if args.est:
            res = ev.evaluate_against_colmap(ref, args.est, ev.TrajectoryFormat(args.format), ev.Alignment(args.align))
            ev.render_result(res, console)
            out["ate"] = res.to_json()
    else:
        res = ev.evaluate(
            ev.Metric(args.what),
            args.est,
            args.gt,
            ev.TrajectoryFormat(args.format),
            ev.Alignment(args.align),
            ev.PoseRelation(args.relation),
            ref_format=args.gt_format,
            delta=args.delta,
            max_diff_s=args.max_diff,
            fps=args.fps,
        )
        ev.render_result(res, console)
        out = res.to_json()
    if args.json:
        print(json.dumps(out))
    return 0


def identity_args(p: argparse.ArgumentParser) -> None:
    """The client side of a secure setup (``msn-backend secure init``); also from MSN_SECURE_DIR/MSN_IDENTITY."""
    p.add_argument("--secure", metavar="DIR", help="secure directory: connect over TLS as --identity")
    p.add_argument("--identity", metavar="NAME", help="with --secure: the enrolled robot, viewer or mapping name")


def _graph_source_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("run_dir", nargs="?", help="session directory")
    p.add_argument("--live", metavar="ENDPOINT", help="a running backend instead, e.g. tcp/127.0.0.1:7447")
    p.add_argument("--prefix", default="msn", help="--live: the backend's key prefix")
    p.add_argument("--timeout-s", type=float, default=10.0, help="--live: how long to wait for a reply")
    identity_args(p)


def cmd_secure_init(args: argparse.Namespace) -> int:
    from msn_backend.security import enrol

    robots = [r for r in args.robots.split(",") if r]
    d = enrol(args.dir, robots, args.viewer or [], args.host or ["localhost", "127.0.0.1"])
    print(f"wrote {d}: a CA, the backend's and the mapping node's certificates, and for each of")
    print(f"  robots {', '.join(robots)}" + (f" and viewers {', '.join(args.viewer)}" if args.viewer else ""))
    print("  a certificate, a key and a password (keys and passwords readable by you only)")
    print(f"serve:   msn-backend serve --secure {d} --run-dir runs/secure --listen tls/127.0.0.1:7447")
    print(f"a robot: msn-frontend graph FILE --connect tls/127.0.0.1:7447 --secure {d} --identity {robots[0]}")
    print("give each robot only its own NAME.pem, NAME.key, NAME.password and ca.pem; keep ca.key offline")
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="msn-backend", description="SLAM backend: one iSAM2 graph fed over Zenoh.")
    add_verbosity(p)
    p.add_argument("--version", action="version", version=f"msn-backend {msn_backend.__version__}")
    sub = p.add_subparsers(dest="command", required=True)

    d = sub.add_parser(
        "demo",
        help="the whole system on the living-room RGB-D frames (tracking, graph, neural map), else a pose graph",
    )
    d.add_argument("--data", default="../shared/data", help="shared data folder (default ../shared/data)")
    d.add_argument("--dataset", help="pose-graph file to stream instead (implies --pose-graph)")
    d.add_argument("--pose-graph", action="store_true", help="the pose-graph demo (sphere2500) even with RGB-D data")
    d.add_argument("--map-s", type=float, default=60.0, help="RGB-D demo: seconds the map trains after the replay")
    d.add_argument("--config", help="config preset (default configs/default.yaml)")
    d.add_argument("--run-dir", default="runs/demo", help="session directory to write")
    d.add_argument("--overwrite", action="store_true", help="replace an existing run directory")
    d.set_defaults(func=cmd_demo)

    s = sub.add_parser("serve", help="run the backend as a Zenoh service (embedded router on loopback)")
    s.add_argument("--config", help="config preset (default configs/default.yaml; with --resume the session's own)")
    s.add_argument("--run-dir", required=True, help="session directory")
    s.add_argument("--resume", action="store_true", help="rebuild the graph from the run directory's journal")
    s.add_argument(
        "--create-or-resume",
        action="store_true",
        help="resume the run directory if it has a journal, else start it (a supervisor: deploy/msn-backend.service)",
    )
    s.add_argument("--listen", action="append", help="Zenoh endpoint to listen on (repeatable; overrides config)")
    s.add_argument("--zenoh-config", help="a Zenoh JSON5 config file (e.g. configs/zenoh/tls-example.json5)")
    s.add_argument("--no-mapping", action="store_true", help="do not start the mapping node (pose graph only)")
    s.add_argument("--secure", metavar="DIR", help="a directory of 'secure init': TLS only, enrolled clients only")
    s.add_argument("--ros2", nargs="?", const="", metavar="CONFIG",
                   help="also start the ROS 2 bridge (ros2 section of CONFIG, default the session's)")  # fmt: skip
    s.add_argument("--rerun", metavar="DEST", help="stream the graph live to a .rrd file or a loopback viewer "
                   "(rerun+http://127.0.0.1:9876/proxy); never spawns one")  # fmt: skip
    s.set_defaults(func=cmd_serve)

    mp = sub.add_parser("map", help="run the mapping node alone (serve starts one), connected to a backend")
    mp.add_argument("--connect", action="append", required=True, help="the backend's Zenoh endpoint (repeatable)")
    mp.add_argument("--config", help="config preset (default configs/default.yaml)")
    mp.add_argument("--run-dir", help="where frozen submaps are offloaded and saved at exit")
    mp.add_argument("--parent-pid", type=int, help="stop when this process is gone (set by serve)")
    identity_args(mp)
    mp.set_defaults(func=cmd_map)

    rb = sub.add_parser("ros2-bridge", help="the backend's outputs as ROS 2 topics (rmw_zenoh's wire format)")
    rb.add_argument("--connect", action="append", required=True, help="the backend's Zenoh endpoint (repeatable)")
    rb.add_argument("--config", help="config preset whose ros2 section is used (default configs/default.yaml)")
    rb.add_argument("--prefix", help="the backend's key prefix (default: the config's zenoh.prefix)")
    rb.add_argument("--domain", type=int, help="ROS_DOMAIN_ID (default: ros2.domain, 0)")
    rb.add_argument("--namespace", help="topic namespace (default: ros2.namespace, /msn)")
    rb.add_argument("--parent-pid", type=int, help="stop when this process is gone (set by serve --ros2)")
    rb.set_defaults(func=cmd_ros2_bridge)

    sec = sub.add_parser("secure", help="enrol robots and viewers: certificates, credentials, access control")
    ssub = sec.add_subparsers(dest="secure_command", required=True)
    si = ssub.add_parser("init", help="write a new secure directory (CA, certificates, passwords)")
    si.add_argument("dir", help="the directory to create")
    si.add_argument("--robots", required=True, help="comma-separated robot names, e.g. r1,r2")
    si.add_argument("--viewer", action="append", help="a read-only viewer (repeatable)")
    si.add_argument("--host", action="append", help="a name or address the backend is reached at (repeatable; "
                    "default localhost and 127.0.0.1)")  # fmt: skip
    si.set_defaults(func=cmd_secure_init)

    i = sub.add_parser("inspect", help="report on a session directory or a live backend; .rrd and PNG output")
    _graph_source_args(i)
    i.add_argument("--json", action="store_true", help="print one JSON object")
    i.add_argument("--key", help="one node: x:ROBOT:ID, xL:ID (L a robot label), x:ID or an integer key")
    i.add_argument("--worst", type=int, default=10, help="how many worst factors to list (default 10)")
    i.add_argument("--rrd", help="write a Rerun recording here")
    i.add_argument("--plot", help="write a PNG here (trajectory, error over time, loop decisions)")
    i.add_argument("--gt", help="--plot: ground-truth trajectory to plot against (aligned with evo)")
    i.add_argument("--gt-format", choices=["auto", "tum", "kitti", "euroc", "log", "nerf"], default="auto",
                   help="format of --gt (default: by the file; trajectory.log, transforms.json too)")  # fmt: skip
    i.add_argument("--align", choices=["se3", "sim3", "none"], default="se3", help="--gt: alignment")
    i.add_argument("--robot", help="--plot: which robot's trajectory (default: the first)")
    i.set_defaults(func=cmd_inspect)

    x = sub.add_parser("export", help="export a session's graph (g2o) or trajectory (tum, kitti), or a dot graph")
    _graph_source_args(x)
    x.add_argument("--format", choices=["g2o", "tum", "kitti", "dot", "mcap"], required=True)
    x.add_argument("--output", help="file to write (default: standard output; mcap: RUN_DIR/session.mcap)")
    x.add_argument("--robot", help="tum/kitti: which robot (default: the first)")
    x.add_argument("--max-factors", type=int, default=2000, help="dot: at most this many edges (loops first; 0: all)")
    x.set_defaults(func=cmd_export)

    e = sub.add_parser("eval", help="trajectory error with evo (ate, rpe) or a COLMAP reference (colmap)")
    esub = e.add_subparsers(dest="what", required=True)
    for name, text in (("ate", "absolute trajectory error"), ("rpe", "relative pose error")):
        m = esub.add_parser(name, help=text)
        m.add_argument("est", help="estimated trajectory")
        m.add_argument("gt", help="reference trajectory")
        formats = ["auto", "tum", "kitti", "euroc", "log", "nerf"]
        m.add_argument("--format", choices=formats, default="auto", help="estimate's format (default: by the file)")
        m.add_argument("--gt-format", choices=formats, help="reference format (default: by the file)")
        m.add_argument("--fps", type=float, help="reference frame rate where it has no stamps (log, nerf: 30; kitti)")
        m.add_argument("--align", choices=["se3", "sim3", "none"], default="se3", help="alignment (default se3)")
        m.add_argument("--relation", choices=["trans", "angle_deg", "full"], default="trans", help="pose relation")
        m.add_argument("--delta", type=int, default=1, help="rpe: frames between the poses of a pair")
        m.add_argument("--max-diff", type=float, default=0.01, help="max stamp difference to associate (s)")
        m.add_argument("--json", action="store_true", help="print one JSON object last")
        m.set_defaults(func=cmd_eval)
    c = esub.add_parser("colmap", help="COLMAP reference trajectory from RGB images (pycolmap, CPU)")
    c.add_argument("images", help="folder of RGB images (sorted by name)")
    c.add_argument("--est", help="estimate to align to it with --align (one pose per image, in name order)")
    c.add_argument("--format", choices=["tum", "kitti", "euroc"], default="tum", help="format of --est")
    c.add_argument("--align", choices=["se3", "sim3", "none"], default="sim3", help="alignment (default sim3)")
    c.add_argument("--output", help="write the reference trajectory here (TUM, stamps are image indices)")
    c.add_argument("--work-dir", help="keep COLMAP's database and model here (default: a temporary folder)")
    c.add_argument("--max-image-size", type=int, default=640, help="downscale images to this long side (px)")
    c.add_argument("--max-features", type=int, default=2048, help="SIFT features per image")
    c.add_argument("--matching", choices=["sequential", "exhaustive"], default="sequential")
    c.add_argument("--overlap", type=int, default=10, help="sequential matching: neighbours per image")
    c.add_argument("--threads", type=int, default=2)
    c.add_argument("--json", action="store_true", help="print one JSON object last")
    c.set_defaults(func=cmd_eval)

    b = sub.add_parser("bench", help="benchmarks; --json prints one JSON object last")
    b.add_argument(
        "what",
        choices=["pgo", "transport", "loops", "robust", "mapping", "tracking", "load"],
        help="pgo: in-process vs bare iSAM2 and batch LM; transport: the same over Zenoh; "
        "loops: the simulator's robot with false loop candidates, against accept-all, GNC and an oracle; "
        "robust: false loops added to a pose graph the Vertigo way, streamed, against batch LM/Huber/DCS/GNC; "
        "mapping: neural submaps on an RGB-D folder, held-out view synthesis; "
        "tracking: the optical-flow tracker on an RGB-D folder, local window vs frame-to-keyframe; "
        "load: front-end processes at a fixed rate against one serve (acks, memory, resumability)",
    )
    b.add_argument("path", nargs="?", help="pose-graph file (g2o or TORO), or a trajectory for loops (not for load)")
    b.add_argument("--frontends", type=int, default=8, help="load: front-end processes")
    b.add_argument("--rate", type=float, default=200.0, help="load: messages per second of each front-end")
    b.add_argument("--duration-s", type=float, default=120.0, help="load: seconds each front-end sends")
    b.add_argument("--format", choices=["kitti", "tum"], default="kitti", help="loops: trajectory format")
    b.add_argument("--outliers", type=float, default=0.5, help="loops: share of false loop candidates")
    b.add_argument(
        "--lookalike-m", type=float, nargs=2, default=[10.0, 50.0], metavar=("MIN", "MAX"),
        help="loops: a look-alike copies a place this far from its own",
    )  # fmt: skip
    b.add_argument("--swap-loops", action="store_true", help="loops: random false loops written older -> newer")
    b.add_argument(
        "--keyframe-hz", type=float, default=0.0,
        help="loops: keyframes a second, as a robot sends them (default 0: as fast as the graph takes them)",
    )  # fmt: skip
    b.add_argument("--seed", type=int, default=0, help="loops, robust: random seed")
    b.add_argument("--kind", choices=["random", "local", "group"], default="random", help="robust: false loops")
    b.add_argument("--count", type=int, default=100, help="robust: how many false loops")
    b.add_argument("--reverse", action="store_true", help="robust: write every loop newer -> older")
    b.add_argument(
        "--refutable-only",
        action="store_true",
        help="robust: only false loops whose innovation against the clean graph is over chi-square 0.999",
    )
    b.add_argument("--write", help="robust: also save the spoiled graph to this g2o file")
    b.add_argument("--clean", help="pgo: the outlier-free original of a spoiled file, to score the estimate on")
    b.add_argument(
        "--tls", action="store_true", help="transport: also through serve --secure (TLS + access control), same run"
    )
    b.add_argument("--ros2", action="store_true", help="transport: also with a ROS 2 bridge following, same run")
    b.add_argument(
        "--best-known", type=float, help="pgo: the best known error of the file's own objective (best_error_ratio)"
    )
    b.add_argument("--budget-s", type=float, default=600.0, help="mapping: wall-clock training budget")
    b.add_argument("--stride", type=int, default=1, help="tracking: use every N-th frame")
    b.add_argument(
        "--repeat",
        type=int,
        default=1,
        help="pgo, transport: alternate this many passes of each side (backend and baseline), report medians",
    )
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
    setup_logging(args.verbose, args.quiet)
    return run(_run, args)


def _run(args: argparse.Namespace) -> int:
    if getattr(args, "identity", None) is not None or (getattr(args, "secure", None) and args.command != "serve"):
        from msn_backend.wire import use_identity

        use_identity(args.secure, args.identity)
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())
