"""Pose-graph files (g2o, TORO) read into the message stream a robot would send.

Supported lines: ``VERTEX_SE3:QUAT``, ``EDGE_SE3:QUAT`` (g2o 3D); ``VERTEX_SE2``, ``EDGE_SE2`` (g2o 2D);
``VERTEX2``, ``EDGE2``, ``VERTEX3``, ``EDGE3`` (TORO). ``FIX`` lines and TORO's ``EQUIV`` lines (which poses are
the same place: an annotation, as in GTSAM's ``w10000.graph``, whose loops are edges too) are ignored, as GTSAM's
readers ignore them. 2D graphs are lifted to planar 3D: Pose2 ``(x, y, theta)`` becomes a Pose3 rotated about z,
with out-of-plane sigmas that follow each edge's in-plane ones (:func:`_lift_planar_cov`). Information matrices
follow ``gtsam.readG2o``: g2o ``[trans, rot]`` is permuted to GTSAM's ``[rot, trans]``; TORO ``EDGE3`` information
is taken in GTSAM order as GTSAM's reader does.

:func:`stream` orders poses so that each new pose arrives with the edge that links it to the poses already
sent (its odometry) and every other edge arrives as a loop closure once both of its poses exist; files
that do not chain pose i to i+1 or list edges out of order are handled.
"""

from __future__ import annotations

import heapq
import logging
import math
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from factors.builders import msg_from_pose3, pose3_from_msg
from factors.covariance import SWAP_ROT_TRANS, information_to_covariance, upper_triangle_to_matrix
from msn_backend.schema import Keyframe, Pose, RelativeKind, RelativePose

log = logging.getLogger(__name__)

# Edge as parsed: T_i_j and its covariance in GTSAM order.


class PoseGraphError(ValueError):
    """A malformed pose-graph file; the message names the file, line and reason."""


class BadEdge(ValueError):
    """A well-formed edge whose measurement cannot be used (an information matrix that is not positive
    definite): it is skipped with a warning naming its line, as the backend would refuse it."""


def _given_covariance(cov: np.ndarray) -> np.ndarray:
    eig = np.linalg.eigvalsh(cov).min()
    if not eig > 0:
        raise BadEdge(f"covariance is not positive definite (smallest eigenvalue {eig:.3g})")
    return cov


def _covariance(info: np.ndarray) -> np.ndarray:
    try:
        return information_to_covariance(info)
    except ValueError as exc:
        eig = np.linalg.eigvalsh(0.5 * (info + info.T)).min() if np.all(np.isfinite(info)) else float("nan")
        raise BadEdge(f"{exc} (smallest eigenvalue {eig:.3g})") from None


@dataclass
class Edge:
    i: int
    j: int
    T_i_j: Pose
    covariance: np.ndarray
    line: int


@dataclass
class PoseGraph:
    path: Path
    planar: bool
    vertices: dict[int, Pose] = field(default_factory=dict)
    edges: list[Edge] = field(default_factory=list)
    skipped: list[str] = field(default_factory=list)
    """Edges left out, each with its line and reason (see :class:`BadEdge`)."""

    @property
    def pose_ids(self) -> list[int]:
        ids = set(self.vertices)
        for e in self.edges:
            ids.update((e.i, e.j))
        return sorted(ids)


def _quat_xyzw(qx: float, qy: float, qz: float, qw: float) -> list[float]:
    q = np.array([qx, qy, qz, qw], dtype=float)
    n = np.linalg.norm(q)
    if not np.isfinite(n) or n < 1e-12:
        raise ValueError("quaternion has zero or non-finite norm")
    q /= n
    return [float(v) for v in (-q if q[3] < 0 else q)]


def _quat_from_rpy(roll: float, pitch: float, yaw: float) -> list[float]:
    """Quaternion of R = Rz(yaw) Ry(pitch) Rx(roll) (TORO / ``gtsam.Rot3.Ypr``)."""
    cr, sr = math.cos(roll / 2), math.sin(roll / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    return _quat_xyzw(
        sr * cp * cy - cr * sp * sy,
        cr * sp * cy + sr * cp * sy,
        cr * cp * sy - sr * sp * cy,
        cr * cp * cy + sr * sp * sy,
    )


def _planar_pose(x: float, y: float, theta: float) -> Pose:
    return Pose(t=[x, y, 0.0], q=_quat_xyzw(0.0, 0.0, math.sin(theta / 2), math.cos(theta / 2)))


def _lift_planar_cov(cov_xyt: np.ndarray, scale: float) -> np.ndarray:
    """3x3 covariance in Pose2 order [x, y, theta] -> 6x6 Pose3 [rx ry rz tx ty tz].

    Roll and pitch get the edge's heading sigma, z its smaller position sigma, each times ``scale``. Planar
    measurements between planar poses leave the out-of-plane block of the problem independent of the in-plane
    one (a roll or pitch moves only z, and z moves no planar residual), so these sigmas change no planar
    estimate, only how well conditioned the factorization is. A fixed 1e-4 beside loose in-plane sigmas made
    iSAM2's Cholesky fail: 448 recoveries while KITTI 05 streamed, and GTSAM's w20000 did not stream at all.
    """
    var_rot, var_trans = float(cov_xyt[2, 2]), float(min(cov_xyt[0, 0], cov_xyt[1, 1]))
    cov = np.diag([scale**2 * var_rot] * 2 + [0.0] * 3 + [scale**2 * var_trans])
    idx = [3, 4, 2]  # x -> tx, y -> ty, theta -> rz
    cov[np.ix_(idx, idx)] = cov_xyt
    return cov


def _floats(tokens: list[str], n: int, what: str) -> list[float]:
    if len(tokens) < n:
        raise ValueError(f"{what} needs {n} numbers, got {len(tokens)}")
    if len(tokens) > n:
        raise ValueError(f"{what} has {len(tokens) - n} unexpected trailing values")
    out = [float(t) for t in tokens]
    if not all(math.isfinite(v) for v in out):
        raise ValueError(f"{what} holds a non-finite number")
    return out


def _ids(tokens: list[str], n: int) -> list[int]:
    if len(tokens) < n:
        raise ValueError(f"needs {n} vertex ids")
    ids = [int(t) for t in tokens[:n]]
    if any(i < 0 for i in ids):
        raise ValueError(f"vertex ids must be >= 0, got {ids}")
    return ids


def read_pose_graph(path: str | Path, planar_lift_scale: float = 1.0) -> PoseGraph:
    path = Path(path)
    if not path.is_file():
        raise PoseGraphError(f"{path}: file not found")
    graph = PoseGraph(path=path, planar=False)
    kinds: set[str] = set()
    with open(path) as f:
        for lineno, line in enumerate(f, start=1):
            tokens = line.split()
            if not tokens or tokens[0].startswith("#"):
                continue
            tag, rest = tokens[0], tokens[1:]
            try:
                _parse_line(graph, tag, rest, lineno, planar_lift_scale, kinds)
            except BadEdge as exc:  # one bad measurement: that edge is refused, the rest of the file streams
                graph.skipped.append(f"{path}:{lineno}: {tag}: {exc}; edge skipped")
                log.warning("%s", graph.skipped[-1])
            except ValueError as exc:
                raise PoseGraphError(f"{path}:{lineno}: {tag}: {exc}") from None
    if "2d" in kinds and "3d" in kinds:
        raise PoseGraphError(f"{path}: mixes 2D and 3D records")
    graph.planar = "2d" in kinds
    if "edge2-covariance" in kinds:
        log.warning(
            "%s: EDGE2 noise with a zero on TORO's information diagonal was read as an upper-triangle covariance,"
            " as gtsam.load2D's automatic noise format reads it",
            path,
        )
    if not graph.edges and graph.skipped:
        raise PoseGraphError(f"{path}: no usable edges: all {len(graph.skipped)} were skipped, the first: "
                             f"{graph.skipped[0]}")  # fmt: skip
    if not graph.edges:
        raise PoseGraphError(f"{path}: no edges")
    return graph


def _parse_line(graph: PoseGraph, tag: str, rest: list[str], lineno: int, lift: float, kinds: set[str]) -> None:
    if tag == "VERTEX_SE3:QUAT":
        (i,) = _ids(rest, 1)
        x, y, z, qx, qy, qz, qw = _floats(rest[1:], 7, "pose")
        _add_vertex(graph, i, Pose(t=[x, y, z], q=_quat_xyzw(qx, qy, qz, qw)))
        kinds.add("3d")
    elif tag == "VERTEX3":
        (i,) = _ids(rest, 1)
        x, y, z, roll, pitch, yaw = _floats(rest[1:], 6, "pose")
        _add_vertex(graph, i, Pose(t=[x, y, z], q=_quat_from_rpy(roll, pitch, yaw)))
        kinds.add("3d")
    elif tag in ("VERTEX_SE2", "VERTEX2"):
        (i,) = _ids(rest, 1)
        x, y, th = _floats(rest[1:], 3, "pose")
        _add_vertex(graph, i, _planar_pose(x, y, th))
        kinds.add("2d")
    elif tag == "EDGE_SE3:QUAT":
        i, j = _ids(rest, 2)
        v = _floats(rest[2:], 7 + 21, "measurement + information")
        info = upper_triangle_to_matrix(v[7:], 6)[np.ix_(SWAP_ROT_TRANS, SWAP_ROT_TRANS)]
        _add_edge(graph, Edge(i, j, Pose(t=v[0:3], q=_quat_xyzw(*v[3:7])), _covariance(info), lineno))
        kinds.add("3d")
    elif tag == "EDGE3":
        i, j = _ids(rest, 2)
        v = _floats(rest[2:], 6 + 21, "measurement + information")
        info = upper_triangle_to_matrix(v[6:], 6)
        _add_edge(graph, Edge(i, j, Pose(t=v[0:3], q=_quat_from_rpy(*v[3:6])), _covariance(info), lineno))
        kinds.add("3d")
    elif tag in ("EDGE_SE2", "EDGE2"):
        i, j = _ids(rest, 2)
        v = _floats(rest[2:], 3 + 6, "measurement + information")
        if tag == "EDGE_SE2":  # I11 I12 I13 I22 I23 I33
            info = upper_triangle_to_matrix(v[3:], 3)
            cov = _covariance(info)
        elif v[3] * v[5] * v[6] == 0.0 and v[3] * v[6] * v[8] != 0.0:
            # A zero on TORO's information diagonal but none on an upper triangle's: not TORO's order.
            # gtsam.load2D's automatic format reads these as an upper-triangle covariance (w100_30.g2o, w20000.txt).
            cov = _given_covariance(upper_triangle_to_matrix(v[3:], 3))
            kinds.add("edge2-covariance")
        else:  # TORO: I11 I12 I22 I33 I13 I23
            i11, i12, i22, i33, i13, i23 = v[3:]
            cov = _covariance(np.array([[i11, i12, i13], [i12, i22, i23], [i13, i23, i33]]))
        cov = _lift_planar_cov(cov, lift)
        _add_edge(graph, Edge(i, j, _planar_pose(*v[0:3]), cov, lineno))
        kinds.add("2d")
    elif tag == "FIX":
        _ids(rest, 1)
    elif tag == "EQUIV":
        _ids(rest, 2)
    else:
        raise ValueError(
            "unsupported record type (expected VERTEX_SE3:QUAT, EDGE_SE3:QUAT, VERTEX_SE2, EDGE_SE2, "
            "VERTEX2, EDGE2, VERTEX3, EDGE3, FIX or EQUIV)"
        )


def _add_vertex(graph: PoseGraph, i: int, pose: Pose) -> None:
    if i in graph.vertices:
        raise ValueError(f"vertex {i} defined twice")
    graph.vertices[i] = pose


def _add_edge(graph: PoseGraph, edge: Edge) -> None:
    if edge.i == edge.j:
        raise ValueError(f"edge joins vertex {edge.i} to itself")
    graph.edges.append(edge)


# -- streaming -------------------------------------------------------------------------------------------


@dataclass
class Step:
    """What a robot sends when it reaches one new pose."""

    pose_id: int
    T_world_guess: Pose
    odometry: Edge | None
    loops: list[Edge]


def plan(graph: PoseGraph) -> list[Step]:
    """Order poses so each new one links to those already sent; attach every edge exactly once.

    The next pose is the smallest id adjacent to what has been sent (a chain file streams 0, 1, 2, ...).
    Its odometry is the edge to the most recently sent neighbour; the other edges to sent poses are loops.
    """
    ids = graph.pose_ids
    adj: dict[int, list[int]] = {i: [] for i in ids}
    for n, e in enumerate(graph.edges):
        adj[e.i].append(n)
        adj[e.j].append(n)
    order_of: dict[int, int] = {}
    steps: list[Step] = []
    guesses: dict[int, Pose] = {}
    start = ids[0]
    frontier = [start]
    queued = {start}
    while frontier:
        v = heapq.heappop(frontier)
        order_of[v] = len(order_of)
        links = [
            graph.edges[n]
            for n in adj[v]
            if (graph.edges[n].j if graph.edges[n].i == v else graph.edges[n].i) in order_of
            and graph.edges[n].i != graph.edges[n].j
        ]
        odometry = None
        if links:
            odometry = max(links, key=lambda e: (order_of[e.i if e.j == v else e.j], -e.line))
        loops = sorted((e for e in links if e is not odometry), key=lambda e: e.line)
        guesses[v] = graph.vertices.get(v) or _compose_guess(guesses, odometry, v)
        steps.append(Step(v, guesses[v], odometry, loops))
        for n in adj[v]:
            e = graph.edges[n]
            u = e.j if e.i == v else e.i
            if u not in queued:
                queued.add(u)
                heapq.heappush(frontier, u)
    if len(order_of) != len(ids):
        missing = len(ids) - len(order_of)
        raise PoseGraphError(f"{graph.path}: graph is not connected; {missing} poses cannot be reached from {start}")
    return steps


def _compose_guess(guesses: dict[int, Pose], odometry: Edge | None, v: int) -> Pose:
    if odometry is None:
        return Pose(t=[0.0, 0.0, 0.0], q=[0.0, 0.0, 0.0, 1.0])
    T = pose3_from_msg(odometry.T_i_j)
    if odometry.j == v:
        return msg_from_pose3(pose3_from_msg(guesses[odometry.i]).compose(T))
    return msg_from_pose3(pose3_from_msg(guesses[odometry.j]).compose(T.inverse()))


class MessageFactory:
    """Stamps messages with ``source``/``seq`` as a front-end does (seq starts at 0, strictly increasing)."""

    def __init__(self, robot: str, source: str):
        self.robot = robot
        self.source = source
        self.seq = 0

    def _next(self) -> int:
        s = self.seq
        self.seq += 1
        return s

    def keyframe(self, kf_id: int, stamp_ns: int, T_world_cam: Pose) -> Keyframe:
        return Keyframe(
            source=self.source, seq=self._next(), stamp_ns=stamp_ns, robot=self.robot, id=kf_id, T_world_cam=T_world_cam
        )

    def relative(self, kind: RelativeKind, e: Edge, stamp_ns: int) -> RelativePose:
        return RelativePose(
            source=self.source,
            seq=self._next(),
            stamp_ns=stamp_ns,
            robot=self.robot,
            kind=kind,
            from_id=e.i,
            to_id=e.j,
            T_from_to=e.T_i_j,
            covariance=[float(v) for v in e.covariance.ravel()],
        )


def stream(
    graph: PoseGraph, robot: str = "robot", source: str = "graph-replay", period_ns: int = 100_000_000
) -> Iterator[list[Keyframe | RelativePose]]:
    """Per new pose, the messages a robot sends: Keyframe, its odometry, then loop closures."""
    factory = MessageFactory(robot, source)
    for n, step in enumerate(plan(graph)):
        stamp = n * period_ns
        batch: list[Keyframe | RelativePose] = [factory.keyframe(step.pose_id, stamp, step.T_world_guess)]
        if step.odometry is not None:
            batch.append(factory.relative(RelativeKind.ODOMETRY, step.odometry, stamp))
        batch.extend(factory.relative(RelativeKind.LOOP, e, stamp) for e in step.loops)
        yield batch
