"""Exports of a session's graph: g2o (graph), TUM and KITTI (trajectories), Graphviz dot (small graphs).

g2o stores information matrices in [trans, rot] order; the records hold covariances in GTSAM order [rot, trans]
(see factors.covariance), so every edge is permuted on the way out. g2o has no robust kernels and no SE(3)
prior edge that GTSAM reads: edges are written with their Gaussian noise, and prior keys as ``FIX`` lines.
"""

from __future__ import annotations

import enum
import logging

import numpy as np

from factors.covariance import SWAP_ROT_TRANS
from factors.records import FactorKind
from msn_backend.inspect import GraphView

log = logging.getLogger(__name__)

DOT_MAX_FACTORS = 2000
"""Above this a dot file is useless to look at; ``export_dot`` thins the odometry beyond it (and says so)."""


class ExportFormat(enum.StrEnum):
    G2O = "g2o"
    TUM = "tum"
    KITTI = "kitti"
    DOT = "dot"
    MCAP = "mcap"
    """ROS 2 MCAP (``msn_backend.ros2_export``): a file, not text."""


def _num(v: float) -> str:
    return repr(float(v))  # shortest exact form: a g2o round trip gives the same doubles


def export_g2o(view: GraphView) -> str:
    """VERTEX_SE3:QUAT for every key, EDGE_SE3:QUAT for every between factor, FIX for prior keys.

    Vertex ids are 0, 1, 2, ... in the graph's key order: g2o's own tools read ids as 32-bit ints, and a 64-bit
    GTSAM key (``8674214357292285952``) does not fit. A comment line per vertex names its key (``x:robot:12``,
    and the GTSAM key), which g2o and ``gtsam.readG2o`` skip."""
    ids = {key: i for i, key in enumerate(view.snapshot.keys)}
    lines = ["# msn-backend g2o export: vertex id -> key (robot:keyframe or submap) and the GTSAM key"]
    lines += [f"# VERTEX {ids[key]} {view.describe(key)} {key}" for key in view.snapshot.keys]
    for key, row in zip(view.snapshot.keys, view.poses, strict=True):
        lines.append(f"VERTEX_SE3:QUAT {ids[key]} " + " ".join(_num(v) for v in row))
    fixed = sorted({ids[r.keys[0]] for r in view.snapshot.records if not r.is_between and r.keys[0] in ids})
    lines += [f"FIX {k}" for k in fixed]
    iu = np.triu_indices(6)
    for r in view.snapshot.records:
        if not r.is_between or r.keys[0] not in ids or r.keys[1] not in ids:
            continue
        cov_gtsam = np.asarray(r.covariance, dtype=float).reshape(6, 6)
        info_g2o = np.linalg.inv(cov_gtsam)[np.ix_(SWAP_ROT_TRANS, SWAP_ROT_TRANS)]
        info_g2o = 0.5 * (info_g2o + info_g2o.T)
        m = r.measurement
        lines.append(
            f"EDGE_SE3:QUAT {ids[r.keys[0]]} {ids[r.keys[1]]} "
            + " ".join(_num(v) for v in [*m.t, *m.q])
            + " "
            + " ".join(_num(v) for v in info_g2o[iu])
        )
    return "\n".join(lines) + "\n"


def _stamps_s(stamps_ns: np.ndarray) -> np.ndarray:
    """Keyframe stamps in seconds; the index where they are missing or not increasing (evo needs both)."""
    if len(stamps_ns) and np.all(np.diff(stamps_ns) > 0) and stamps_ns[-1] > 0:
        return stamps_ns / 1e9
    return np.arange(len(stamps_ns), dtype=float)


def export_tum(view: GraphView, robot: str | None = None) -> str:
    """``timestamp tx ty tz qx qy qz qw`` per keyframe of one robot (the first by default)."""
    _, stamps, rows = view.trajectory(robot)
    return "".join(
        f"{s:.9f} " + " ".join(f"{v:.9f}" for v in row) + "\n" for s, row in zip(_stamps_s(stamps), rows, strict=True)
    )


def _matrices(rows: np.ndarray) -> np.ndarray:
    """(N, 7) [x y z qx qy qz qw] -> (N, 3, 4) [R | t]."""
    from scipy.spatial.transform import Rotation

    out = np.zeros((len(rows), 3, 4))
    if len(rows):
        out[:, :, :3] = Rotation.from_quat(rows[:, 3:7]).as_matrix()
        out[:, :, 3] = rows[:, :3]
    return out


def export_kitti(view: GraphView, robot: str | None = None) -> str:
    """The 3x4 row-major ``T_world_cam`` per keyframe of one robot, ordered by stamp."""
    _, _, rows = view.trajectory(robot)
    return "".join(" ".join(f"{v:.9e}" for v in m.ravel()) + "\n" for m in _matrices(rows))


EDGE_COLOURS = {
    FactorKind.ODOMETRY: "gray40",
    FactorKind.LOOP: "forestgreen",
    FactorKind.SUBMAP_ANCHOR: "royalblue",
    FactorKind.SUBMAP_RELATION: "darkorange",
    FactorKind.DAMPING: "gray80",
}


def export_dot(view: GraphView, max_factors: int = DOT_MAX_FACTORS, points_per_m: float = 36.0) -> str:
    """Graphviz: nodes are keys placed at the estimate's x, y (``neato -n`` keeps them there, ``dot`` lays them
    out itself), between factors edges coloured by kind, priors a filled node; rejected loops (from the audit)
    dashed red, so the picture shows what the loop closer kept out. Beyond ``max_factors`` (0: no limit) edges,
    loops are kept and odometry is thinned, with a warning."""
    records = view.snapshot.records
    between = [r for r in records if r.is_between]
    if max_factors and len(between) > max_factors:
        loops = [r for r in between if r.kind is FactorKind.LOOP]
        rest = [r for r in between if r.kind is not FactorKind.LOOP]
        keep = max(max_factors - len(loops), 0)
        kept = loops[:max_factors] + (rest[:: max(1, -(-len(rest) // keep))][:keep] if keep else [])
        log.warning("%s: %d factors, the dot file shows %d (--max-factors %d; 0 for all of them)", view.origin,
                    len(between), len(kept), max_factors)  # fmt: skip
        between = kept
    priors = {r.keys[0] for r in records if not r.is_between}
    out = ["graph msn {", "  node [shape=circle, fontsize=9, width=0.3];", "  edge [fontsize=7];"]
    for key in view.snapshot.keys:
        style = ', style=filled, fillcolor="lightgrey"' if key in priors else ""
        row = view.pose_row(key)
        pos = f', pos="{row[0] * points_per_m:.1f},{row[1] * points_per_m:.1f}"' if row is not None else ""
        out.append(f'  "{view.describe(key)}" [label="{view.describe(key)}"{pos}{style}];')
    for r in between:
        a, b = (view.describe(k) for k in r.keys)
        colour = EDGE_COLOURS.get(r.kind, "black")
        out.append(f'  "{a}" -- "{b}" [color="{colour}", tooltip="{r.kind.value} #{r.id}"];')
    keyframe_key = {(k.robot, k.id): k.key for k in view.snapshot.keyframes}
    for lp in view.snapshot.loops:
        ka, kb = keyframe_key.get((lp.robot_from, lp.id_from)), keyframe_key.get((lp.robot_to, lp.id_to))
        if lp.status == "rejected" and ka in view.row_of and kb in view.row_of:
            out.append(
                f'  "{view.describe(ka)}" -- "{view.describe(kb)}" '
                f'[color="red", style=dashed, tooltip="rejected by {lp.layer}"];'
            )
    out.append("}")
    return "\n".join(out) + "\n"


def export(view: GraphView, fmt: ExportFormat, robot: str | None = None, max_factors: int = DOT_MAX_FACTORS) -> str:
    fmt = ExportFormat(fmt)
    if fmt is ExportFormat.G2O:
        return export_g2o(view)
    if fmt is ExportFormat.TUM:
        return export_tum(view, robot)
    if fmt is ExportFormat.KITTI:
        return export_kitti(view, robot)
    return export_dot(view, max_factors)
