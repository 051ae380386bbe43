"""A Rerun recording (``.rrd``) of a session: trajectory, graph edges by kind, loop decisions, submaps, error.

Written to a file through a :class:`rerun.RecordingStream` of its own (never the global one, never a viewer),
with a blueprint so that ``rerun out.rrd`` opens on the graph and the error plot.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from factors.keys import SUBMAP_CHR
from factors.records import FactorKind
from msn_backend.inspect import GraphView, HistoryPoint, InspectionReport, loop_segments

APPLICATION_ID = "msn_backend"
TIMELINE = "commit"

COLOURS: dict[str, tuple[int, int, int]] = {
    "trajectory": (230, 230, 230),
    FactorKind.ODOMETRY.value: (140, 140, 140),
    FactorKind.LOOP.value: (40, 200, 80),
    FactorKind.SUBMAP_ANCHOR.value: (70, 120, 255),
    FactorKind.SUBMAP_RELATION.value: (255, 150, 30),
    FactorKind.DAMPING.value: (90, 90, 90),
    "rejected": (235, 50, 50),
    "submap": (70, 120, 255),
}
"""Edge colours by factor kind; loop decisions: accepted loops are the graph's loop factors, rejected red."""


def _segments(view: GraphView, kind: FactorKind) -> np.ndarray:
    """(M, 2, 3) endpoints of every between factor of one kind."""
    segs = []
    for r in view.snapshot.records:
        if r.kind is kind and r.is_between:
            a, b = view.pose_row(r.keys[0]), view.pose_row(r.keys[1])
            if a is not None and b is not None:
                segs.append([a[:3], b[:3]])
    return np.asarray(segs, dtype=float).reshape(-1, 2, 3)


def _submap_boxes(view: GraphView) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[str]]:
    """Centres, half sizes and rotations (xyzw) of offloaded submaps' bounds in the world, from their metadata
    (``submaps/<id>/meta.json``) and the graph's estimate of their anchor keyframe."""
    centres, halves, quats, labels = [], [], [], []
    root = view.run_dir / "submaps" if view.run_dir is not None else None
    if root is None or not root.is_dir():
        return np.zeros((0, 3)), np.zeros((0, 3)), np.zeros((0, 4)), []
    from scipy.spatial.transform import Rotation

    for meta_path in sorted(root.glob("*/meta.json")):
        meta = json.loads(meta_path.read_text())
        T_world_submap = np.asarray(meta["T_world_submap"], dtype=float).reshape(4, 4)
        scheme = getattr(view, "scheme", None)
        if meta.get("robot") and scheme is not None and meta["robot"] in scheme.robots:
            anchor = view.pose_row(scheme.submap(meta["robot"], int(meta["id"])))  # the graph's anchor node
        else:
            anchor = view.pose_row(int(meta.get("anchor_key", -1)))
        if anchor is not None:  # the graph has moved it since it was frozen: follow the anchor keyframe
            T_world_submap = np.eye(4)
            T_world_submap[:3, :3] = Rotation.from_quat(anchor[3:]).as_matrix()
            T_world_submap[:3, 3] = anchor[:3]
        centre = T_world_submap[:3, :3] @ np.asarray(meta["center"], dtype=float) + T_world_submap[:3, 3]
        centres.append(centre)
        halves.append([float(meta["half_extent"])] * 3)
        quats.append(Rotation.from_matrix(T_world_submap[:3, :3]).as_quat())
        labels.append(f"submap {meta['id']}")
    return np.asarray(centres), np.asarray(halves), np.asarray(quats), labels


def blueprint() -> rrb.Blueprint:
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Spatial3DView(name="graph", origin="/world"),
            rrb.Vertical(
                rrb.TimeSeriesView(name="graph error", origin="/metrics"),
                rrb.TextDocumentView(name="report", origin="/report"),
            ),
            column_shares=[3, 1],
        ),
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
    )


def _report_markdown(rep: InspectionReport | None) -> str:
    if rep is None:
        return "no report"
    kinds = "\n".join(f"| {t.kind.value} | {t.count} | {t.error:.6g} |" for t in rep.by_kind)
    return (
        f"# {rep.origin}\n\n{rep.poses} poses, {rep.submaps} submaps, {rep.factors} factors, error {rep.error:.6g}\n\n"
        f"| kind | count | error |\n|---|---|---|\n{kinds}\n\nloop decisions: {rep.loop_counts()}\n"
    )


MAX_THUMBNAILS = 48
THUMBNAIL_WIDTH = 96


def _thumbnails(view: GraphView, max_count: int = MAX_THUMBNAILS, width: int = THUMBNAIL_WIDTH) -> list[tuple]:
    """Keyframes that came with an image, from the journal (the session keeps no other copy): up to
    ``max_count``, evenly spaced, as (robot, id, pose row, intrinsics scaled to ``width``, RGB thumbnail)."""
    if view.run_dir is None:
        return []
    import cv2

    from msn_backend.imaging import decode_rgb, scale_intrinsics

    try:
        keyframes = view.keyframe_messages()
    except (OSError, ValueError):
        return []
    picked = []
    for kf in keyframes:
        if kf.rgb is None or kf.intrinsics is None or kf.robot not in view.scheme.robots:
            continue
        row = view.pose_row(view.scheme.pose(kf.robot, kf.id))
        if row is not None:
            picked.append((kf, row))
    step = max(1, -(-len(picked) // max_count))
    out = []
    for kf, row in picked[::step]:
        try:
            rgb = decode_rgb(kf.rgb)
        except ValueError:
            continue
        k = scale_intrinsics(kf.intrinsics, width, max(1, round(kf.intrinsics.height * width / kf.intrinsics.width)))
        thumb = cv2.resize(rgb, (k.width, k.height), interpolation=cv2.INTER_AREA)
        out.append((kf.robot, kf.id, row, (k.fx, k.fy, k.cx, k.cy), thumb))
    return out


def write_rrd(
    view: GraphView,
    path: str | Path,
    history: list[HistoryPoint] | None = None,
    report: InspectionReport | None = None,
) -> Path:
    """Write the recording; returns its path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    rec = rr.RecordingStream(
        APPLICATION_ID, recording_id=f"msn-{Path(view.origin).name}-v{view.snapshot.graph_version}"
    )
    rec.save(path, default_blueprint=blueprint())
    rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
    for robot in view.snapshot.robots:
        _, _, rows = view.trajectory(robot)
        if len(rows):
            rec.log(f"world/trajectory/{robot}", rr.LineStrips3D([rows[:, :3]], colors=[COLOURS["trajectory"]],
                                                                 radii=[0.02]), static=True)  # fmt: skip
            rec.log(f"world/keyframes/{robot}", rr.Points3D(rows[:, :3], radii=[0.04]), static=True)
    for kind in FactorKind:
        segs = _segments(view, kind)
        if len(segs):
            name = "loops/accepted" if kind is FactorKind.LOOP else kind.value
            rec.log(f"world/edges/{name}", rr.LineStrips3D(segs, colors=[COLOURS[kind.value]]), static=True)
    rejected = [(lp, a, b) for lp, a, b in loop_segments(view) if lp["status"] == "rejected" and a is not None
                and b is not None]  # fmt: skip
    if rejected:
        rec.log(
            "world/edges/loops/rejected",
            rr.LineStrips3D(
                np.asarray([[a, b] for _, a, b in rejected]),
                colors=[COLOURS["rejected"]],
                labels=[f"loop {lp['loop_id']}: {lp['layer']}" for lp, _, _ in rejected],
            ),
            static=True,
        )
    kinds, _, _ = view.scheme.split(view.snapshot.keys)
    anchors = view.poses[kinds == ord(SUBMAP_CHR)]
    if len(anchors):
        rec.log("world/submaps/anchors", rr.Points3D(anchors[:, :3], colors=[COLOURS["submap"]], radii=[0.08]),
                static=True)  # fmt: skip
    centres, halves, quats, labels = _submap_boxes(view)
    if len(centres):
        rec.log("world/submaps/bounds", rr.Boxes3D(centers=centres, half_sizes=halves, quaternions=quats,
                                                   labels=labels, colors=[COLOURS["submap"]]), static=True)  # fmt: skip
    for robot, kf_id, row, (fx, fy, cx, cy), thumb in _thumbnails(view):
        camera = f"world/cameras/{robot}/{kf_id}"
        rec.log(camera, rr.Transform3D(translation=row[:3], quaternion=rr.Quaternion(xyzw=row[3:])), static=True)
        h, w = thumb.shape[:2]
        rec.log(camera, rr.Pinhole(focal_length=[fx, fy], principal_point=[cx, cy], resolution=[w, h],
                                   image_plane_distance=0.1), static=True)  # fmt: skip
        rec.log(f"{camera}/image", rr.Image(thumb), static=True)
    rec.log("report", rr.TextDocument(_report_markdown(report), media_type=rr.MediaType.MARKDOWN), static=True)
    for h in history or []:
        rec.set_time(TIMELINE, sequence=h.commit)
        rec.log("metrics/error", rr.Scalars(h.error))
        rec.log("metrics/factors", rr.Scalars(float(h.factors)))
        if h.refinement:
            rec.log("metrics/refinement", rr.Scalars(h.error))
    if history:
        rec.log("metrics/error", rr.SeriesLines(colors=[(230, 120, 40)], names=["graph error"]), static=True)
        rec.log("metrics/factors", rr.SeriesLines(colors=[(120, 120, 120)], names=["factors"]), static=True)
    if any(h.refinement for h in history or []):
        rec.log("metrics/refinement", rr.SeriesPoints(colors=[(40, 200, 80)], names=["refinement applied"],
                                                      marker_sizes=[6.0]), static=True)  # fmt: skip
    rec.flush()
    rec.disconnect()
    return path


def entity_paths(path: str | Path) -> set[str]:
    """Entity paths in a recording, read back with Rerun's own reader (for tests and sanity checks)."""
    from rerun.chunk import RrdReader

    return {c.entity_path for c in RrdReader(str(path)).stream().to_chunks()}
