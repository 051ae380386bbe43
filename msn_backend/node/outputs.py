"""What the graph node sends after an update, built from the graph alone: ``SubmapAnchors`` and ``PoseUpdate``s per
robot for a set of keys. The service only publishes them; it never decodes a GTSAM key."""

from __future__ import annotations

from dataclasses import dataclass

import msgspec
import numpy as np

from factors.builders import array_from_pose3, msg_from_pose3, pose_rows
from factors.keys import POSE_CHR, SUBMAP_CHR, KeyScheme
from msn_backend.graph.core import GraphCore
from msn_backend.schema import Array, PoseUpdate, SubmapAnchors


@dataclass(frozen=True)
class Outgoing:
    """One message for ``msn/<robot>/out/<kind>``."""

    robot: str
    kind: str
    msg: msgspec.Struct


def estimates(
    core: GraphCore, scheme: KeyScheme, anchors: dict[tuple[str, int], int], version: int, keys: list[int]
) -> list[Outgoing]:
    """The estimates of ``keys`` as SubmapAnchors, then PoseUpdates, per robot. Anchors come first: the mapping node
    assigns a keyframe to its submap when the keyframe's pose arrives. Numpy all through: after a loop closure
    ``keys`` is the whole map."""
    kinds, labels, indices = scheme.split_codes(keys)
    out: list[Outgoing] = []
    submap = kinds == ord(SUBMAP_CHR)
    if submap.any():
        out += _anchors(core, scheme, anchors, version, labels[submap], indices[submap])
    pose = kinds == ord(POSE_CHR)
    if pose.any():
        out += _poses(core, scheme, version, np.asarray(keys, dtype=np.uint64)[pose], labels[pose], indices[pose])
    return out


def _poses(
    core: GraphCore, scheme: KeyScheme, version: int, keys: np.ndarray, labels: np.ndarray, indices: np.ndarray
) -> list[Outgoing]:
    if 8 * len(keys) < core.num_keys:  # a few poses: ask iSAM2 for just those
        rows = np.array([array_from_pose3(core.pose(int(k))) for k in keys])
    else:  # most of the map moved (a loop closure): one vectorized pass over the estimate
        all_keys, all_rows = pose_rows(core.estimate())
        rows = all_rows[np.searchsorted(np.asarray(all_keys, dtype=np.uint64), keys)]
    out = []
    for label in np.unique(labels).tolist():
        mine = labels == label
        robot = scheme.robot_of_code(label)
        msg = PoseUpdate(
            graph_version=version, robot=robot, ids=indices[mine].tolist(), poses=Array.from_numpy(rows[mine])
        )
        out.append(Outgoing(robot, "poses", msg))
    return out


def _anchors(
    core: GraphCore, scheme: KeyScheme, anchors: dict[tuple[str, int], int], version: int, labels: np.ndarray,
    indices: np.ndarray,
) -> list[Outgoing]:  # fmt: skip
    out = []
    for label in np.unique(labels).tolist():
        robot = scheme.robot_of_code(label)
        ids = np.sort(indices[labels == label]).tolist()
        poses = [msg_from_pose3(core.pose(scheme.submap(robot, i))) for i in ids]
        anchor_ids = [anchors[(robot, i)] for i in ids]
        msg = SubmapAnchors(
            graph_version=version, robot=robot, submap_ids=ids, T_world_submap=poses, anchor_ids=anchor_ids
        )
        out.append(Outgoing(robot, "submaps", msg))
    return out
