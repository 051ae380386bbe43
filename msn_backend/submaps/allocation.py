"""Progressive submap allocation (pure numpy, no torch: the graph node decides it, the mapping node follows).

The paper's trigger: a new submap when the camera is more than ``delta_dist`` from the active submap's centre, or
when fewer than ``delta_vis`` of the active submap's keyframes are visible in the current frustum. A keyframe
stands for the region it looked at: the point ``look_at_m`` along its optical axis.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np


class Camera(Protocol):
    """Pinhole intrinsics (``schema.Intrinsics`` and ``render.Pinhole`` both qualify)."""

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int


class AllocationReason(enum.StrEnum):
    FIRST = "first"
    DISTANCE = "distance"
    VISIBILITY = "visibility"
    GRAPH = "graph"
    """The graph node decided it (the mapping node follows its anchors and does not know which trigger fired)."""


def visible_share(cam: Camera, T_world_cam: np.ndarray, T_world_keyframes: np.ndarray, look_at_m: float, far: float):
    """Share of keyframes whose viewed point the camera at ``T_world_cam`` sees (paper: ``|K_i ∩ V_t| / |K_i|``)."""
    T = np.asarray(T_world_keyframes, dtype=np.float64).reshape(-1, 4, 4)
    if len(T) == 0:
        return 1.0
    points = T[:, :3, 3] + look_at_m * T[:, :3, 2]
    T_cam_world = np.linalg.inv(np.asarray(T_world_cam, dtype=np.float64))
    p = points @ T_cam_world[:3, :3].T + T_cam_world[:3, 3]
    z = p[:, 2]
    zs = np.maximum(z, 1e-9)
    u = cam.fx * p[:, 0] / zs + cam.cx
    v = cam.fy * p[:, 1] / zs + cam.cy
    seen = (z > 0) & (z < far) & (u >= 0) & (u < cam.width) & (v >= 0) & (v < cam.height)
    return float(seen.mean())


def allocation_needed(
    center_world: np.ndarray | None, T_world_cam: np.ndarray, share_visible: float, delta_dist: float, delta_vis: float
) -> AllocationReason | None:
    """Why a new submap must open for this camera (None: the active one, centred at ``center_world``, goes on)."""
    if center_world is None:
        return AllocationReason.FIRST
    if float(np.linalg.norm(np.asarray(T_world_cam)[:3, 3] - center_world)) > delta_dist:
        return AllocationReason.DISTANCE
    if share_visible < delta_vis:
        return AllocationReason.VISIBILITY
    return None


@dataclass
class ActiveSubmap:
    id: int
    anchor_kf: int
    center_world: np.ndarray
    """The anchor camera's position (the submap is built around the path that starts there)."""
    T_world_keyframes: list[np.ndarray] = field(default_factory=list)


@dataclass(frozen=True)
class Allocation:
    submap_id: int
    reason: AllocationReason | None
    """None: the keyframe joins the active submap."""


class Allocator:
    """One robot's allocation decisions, keyframe by keyframe, in tracking poses (locally consistent, and known
    when the keyframe arrives, so the decision never waits for the graph)."""

    def __init__(self, delta_dist: float, delta_vis: float, look_at_m: float, far_m: float):
        self.delta_dist, self.delta_vis, self.look_at_m, self.far_m = delta_dist, delta_vis, look_at_m, far_m
        self.active: ActiveSubmap | None = None
        self.count = 0

    def decide(self, cam: Camera, T_world_cam: np.ndarray) -> AllocationReason | None:
        """The decision for a keyframe, without recording it."""
        a = self.active
        T = np.asarray(T_world_cam, dtype=np.float64)
        share = 1.0 if a is None else visible_share(cam, T, np.array(a.T_world_keyframes), self.look_at_m, self.far_m)
        return allocation_needed(None if a is None else a.center_world, T, share, self.delta_dist, self.delta_vis)

    def add(self, kf_id: int, cam: Camera, T_world_cam: np.ndarray) -> Allocation:
        T = np.asarray(T_world_cam, dtype=np.float64)
        reason = self.decide(cam, T)
        if reason is not None:
            self.active = ActiveSubmap(self.count, kf_id, T[:3, 3].copy())
            self.count += 1
        self.active.T_world_keyframes.append(T)
        return Allocation(self.active.id, reason)
