"""``msn-frontend``: front-ends that feed a backend. Thin over the library functions in ``frontends``."""

from __future__ import annotations

import argparse
import json
import sys
import time

from frontends.posegraph import plan, read_pose_graph
from msn_backend.cliapp import add_verbosity, run, setup_logging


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
    return 0 if summary["all_acked"] and not summary["refused"] else 1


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
        config = SimConfig(
            seed=args.seed,
            outliers=args.outliers,
            keyframe_distance_m=args.keyframe_distance,
            lookalike_distance_m=tuple(args.lookalike_m),
            swap_loops=args.swap_loops,
        )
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
            "note: the random false loops arrive as verified RelativePose loops; the backend gates them like any "
            "other loop unless it serves with configs/trust-frontend-loops.yaml.",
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
    keep = ("all_acked", "acked_seq", "resent", "refused", "send_s", "total_s", "msgs_per_s")
    summary.update({k: sent[k] for k in keep})
    print(json.dumps(summary))
    return 0 if summary["all_acked"] and not summary["refused"] else 1


def cmd_replay(args: argparse.Namespace) -> int:
    """Play a recorded sequence into a running backend: tracking (or reference poses), keyframes, odometry."""
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    from frontends.readers import DatasetError, DatasetFormat, open_dataset
    from frontends.replay import PoseSource, ReplayConfig, replay

    try:
        frames = open_dataset(args.path, DatasetFormat(args.format), stride=args.stride, start=args.start, end=args.end)
    except DatasetError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    cfg = ReplayConfig(
        robot=args.robot,
        source=args.source or f"replay-{args.robot}",
        poses=PoseSource(args.poses),
        descriptor=args.descriptor or "",
        weights=args.weights,
        rate_hz=args.rate,
    )
    bar = Progress(
        TextColumn("replay"),
        BarColumn(),
        MofNCompleteColumn(),
        TextColumn("{task.fields[keyframes]} keyframes, {task.fields[fps]:.1f} frames/s"),
        TimeElapsedColumn(),
        console=Console(stderr=True),
        transient=True,
    )
    task = bar.add_task("replay", total=len(frames), keyframes=0, fps=0.0)
    t0 = time.perf_counter()

    def update(done: int, total: int, keyframes: int) -> None:
        bar.update(task, completed=done, keyframes=keyframes, fps=done / max(time.perf_counter() - t0, 1e-9))

    try:
        with bar:
            summary = replay(frames, args.connect or [DEFAULT_CONNECT], cfg, progress=update)
    except (RuntimeError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    out = {"path": args.path, "poses": args.poses, **summary.to_json()}
    print(json.dumps(out))
    return 0 if summary.all_acked else 1


def cmd_dataset(args: argparse.Namespace) -> int:
    """Open a recording as a front-end would and summarise it (frames, camera, depth, poses, stereo, descriptor)."""
    from frontends.descriptors import DescriptorError, make_descriptor
    from frontends.readers import DatasetError, DatasetFormat, open_dataset

    try:
        extractor = None
        if args.descriptor:
            options = {"weights": args.weights} if args.descriptor == "salad" else {}
            extractor = make_descriptor(args.descriptor, **options)
        seq = open_dataset(args.path, DatasetFormat(args.format), stride=args.stride, start=args.start, end=args.end)
        if len(seq) == 0:
            raise DatasetError(f"{args.path}: no frames in the selection")
        first, last = seq[0], seq[-1]
        k = first.intrinsics
        report = {
            "path": args.path,
            "reader": type(getattr(seq, "source", seq)).__name__,
            "frames": len(seq),
            "first_index": first.index,
            "last_index": last.index,
            "duration_s": (last.stamp_ns - first.stamp_ns) / 1e9,
            "size": [k.width, k.height],
            "intrinsics": [k.fx, k.fy, k.cx, k.cy],
            "distorted": first.distortion is not None,
            "depth": first.depth_m is not None,
            "reference_pose": first.T_world_cam is not None,
            "stereo_baseline_m": None if first.right is None else round(first.right.baseline_m, 4),
        }
        if extractor is not None:
            t0 = time.perf_counter()
            d = extractor(first.rgb)
            report.update(
                descriptor=extractor.name, descriptor_dim=int(d.size), descriptor_ms=1e3 * (time.perf_counter() - t0)
            )
        if args.export_reference:
            from pathlib import Path

            from frontends.readers import reference_tum

            text, missing = reference_tum(seq)
            if not text:
                raise DatasetError(f"{args.path}: no frame of the selection has a reference pose")
            Path(args.export_reference).write_text(text)
            report.update(reference_tum=args.export_reference, reference_poses=len(seq) - missing,
                          frames_without_reference=missing)  # fmt: skip
    except (DatasetError, DescriptorError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    print(json.dumps(report))
    return 0


def cmd_vocab_train(args: argparse.Namespace) -> int:
    """Train the VLAD vocabulary (k-means over RootSIFT) of the weight-free ``vlad`` descriptor from images."""
    from frontends.descriptors import DescriptorError, train_vocabulary
    from frontends.readers import image_files, load_rgb

    try:
        files = image_files(args.images, stride=args.stride)
        vocab = train_vocabulary(
            (load_rgb(f) for f in files),
            k=args.k,
            seed=args.seed,
            per_image=args.per_image,
            pca_dim=args.pca_dim,
            meta={"sources": sorted({str(f.parent) for f in files})},
        )
    except (DescriptorError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    path = vocab.save(args.output)
    print(json.dumps({"output": str(path), "bytes": path.stat().st_size, "dim": vocab.dim, **vocab.meta}))
    return 0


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


def _dataset_args(p: argparse.ArgumentParser) -> None:
    """The recording and which of its frames (``frontends.readers.open_dataset``)."""
    p.add_argument("path", help="dataset folder, bag, or transforms.json")
    p.add_argument(
        "--format",
        default="auto",
        choices=["auto", "rgbd-folder", "nerf", "tum", "euroc", "kitti", "rosbag"],
        help="layout (default: detected from the files)",
    )
    p.add_argument("--stride", type=int, default=1, help="use every n-th frame (default: 1)")
    p.add_argument("--start", type=int, default=0, help="first frame (default: 0)")
    p.add_argument("--end", type=int, help="stop before this frame (default: the last)")


def _identity_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--secure", metavar="DIR", help="secure directory (msn-backend secure init): connect over TLS")
    p.add_argument("--identity", metavar="NAME", help="with --secure: this robot's enrolled name")


def build_parser() -> argparse.ArgumentParser:
    import msn_backend

    p = argparse.ArgumentParser(prog="msn-frontend", description="Front-ends for msn-backend.")
    add_verbosity(p)
    p.add_argument("--version", action="version", version=f"msn-frontend {msn_backend.__version__}")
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
    _identity_args(g)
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
    s.add_argument(
        "--lookalike-m", type=float, nargs=2, default=[10.0, 50.0], metavar=("MIN", "MAX"),
        help="a look-alike copies a place this far from its own (default: 10 50)",
    )  # fmt: skip
    s.add_argument("--swap-loops", action="store_true", help="write random false loops from older to newer")
    s.add_argument("--timeout", type=float, default=120.0, help="seconds to wait for the backend and final ack")
    s.add_argument("--dry-run", action="store_true", help="only print the summary; do not connect")
    _identity_args(s)
    s.set_defaults(func=cmd_sim)
    r = sub.add_parser("replay", help="play a recorded sequence into a running backend (tracking or reference poses)")
    _dataset_args(r)
    r.add_argument("--connect", action="append", help=f"backend endpoint (repeatable; default {DEFAULT_CONNECT})")
    r.add_argument("--poses", default="track", choices=["track", "reference"], help="tracker or the dataset's poses")
    r.add_argument("--robot", default="robot", help="robot name (default: robot)")
    r.add_argument("--source", help="front-end id (default: replay-ROBOT)")
    r.add_argument("--descriptor", choices=["vlad", "salad"], help="send a place-recognition descriptor per keyframe")
    r.add_argument("--weights", help="checkpoint for --descriptor salad (dino_salad.ckpt); never downloaded")
    r.add_argument("--rate", type=float, default=0.0, help="frames per second (default: as fast as tracking goes)")
    _identity_args(r)
    r.set_defaults(func=cmd_replay)
    d = sub.add_parser("dataset", help="open a recording (TUM, EuRoC, KITTI, ROS bag, Open3D, NeRF) and summarise it")
    _dataset_args(d)
    d.add_argument("--descriptor", choices=["vlad", "salad"], help="also time one global descriptor")
    d.add_argument("--weights", help="checkpoint for --descriptor salad (dino_salad.ckpt); never downloaded")
    d.add_argument("--export-reference", metavar="FILE.tum",
                   help="write the reference poses as TUM (the frames' own stamps), for eval ate")  # fmt: skip
    d.set_defaults(func=cmd_dataset)
    v = sub.add_parser("vocab", help="descriptor vocabularies").add_subparsers(dest="vocab_command", required=True)
    vt = v.add_parser("train", help="train the VLAD vocabulary of the weight-free 'vlad' descriptor")
    vt.add_argument("images", nargs="+", help="image files or folders of images")
    vt.add_argument("--output", required=True, help="where to write the .npz (e.g. frontends/data/vlad_vocab.npz)")
    vt.add_argument("--k", type=int, default=32, help="number of visual words (default: 32)")
    vt.add_argument("--stride", type=int, default=1, help="use every n-th image of each folder (default: 1)")
    vt.add_argument("--per-image", type=int, default=1000, help="RootSIFT descriptors sampled per image")
    vt.add_argument("--pca-dim", type=int, default=0, help="PCA output dimension, 0 for none (default)")
    vt.add_argument("--seed", type=int, default=0, help="seed of the sampling and k-means (default: 0)")
    vt.set_defaults(func=cmd_vocab_train)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    setup_logging(args.verbose, args.quiet)
    return run(_run, args)


def _run(args: argparse.Namespace) -> int:
    from msn_backend.wire import use_identity

    if getattr(args, "secure", None) or getattr(args, "identity", None):
        use_identity(args.secure, args.identity)
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())
