"""Submaps on pose nodes: re-anchoring, rendering one view, distillation (pure torch).

A submap's field never sees world coordinates. Rays reach it through ``T_submap_cam = T_world_submap^-1
T_world_cam``, so when the graph moves the anchor (a loop closure) only ``T_world_submap`` changes, and nothing
is retrained. Poses are 4x4 float64 tensors; rays are built in float32 only after composing them.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, field

import torch

from msn_backend.submaps.field import TriPlaneField
from msn_backend.submaps.losses import distillation
from msn_backend.submaps.render import Pinhole, Rendered, camera_rays, render_rays, sample_depths


class SubmapState(enum.StrEnum):
    ACTIVE = "active"
    FROZEN = "frozen"
    OFFLOADED = "offloaded"


@dataclass
class Submap:
    id: int
    anchor_key: int
    """Graph key of the submap's anchor node (``s`` in the key scheme)."""
    T_world_submap: torch.Tensor
    """4x4 float64, from the latest estimate of ``anchor_key``."""
    field: TriPlaneField | None
    keyframes: list[int] = field(default_factory=list)
    state: SubmapState = SubmapState.ACTIVE

    def T_submap(self, T_world_x: torch.Tensor) -> torch.Tensor:
        return torch.linalg.inv(self.T_world_submap) @ T_world_x.to(torch.float64)

    def center_world(self) -> torch.Tensor:
        """The submap's centre for allocation: its anchor camera's position (it is built around that path)."""
        return self.T_world_submap[:3, 3]

    def reanchor(self, T_world_submap: torch.Tensor) -> None:
        """A new graph estimate of the anchor: the field follows, unchanged."""
        self.T_world_submap = T_world_submap.to(torch.float64).clone()


def render_view(
    submap: Submap,
    T_world_cam: torch.Tensor,
    cam: Pinhole,
    pixels: torch.Tensor,
    near: float,
    far: float,
    n_samples: int,
    depth: torch.Tensor | None = None,
) -> Rendered:
    """Render ``pixels`` of a camera at ``T_world_cam`` from one submap (deterministic sample placement)."""
    T_submap_cam = submap.T_submap(T_world_cam).to(torch.float32)
    origins, dirs = camera_rays(T_submap_cam, cam, pixels.to(torch.float32))
    t = sample_depths(len(pixels), n_samples, near, far, depth=depth, perturb=False)
    return render_rays(submap.field, origins, dirs, t)


def field_nbytes(field: TriPlaneField | None) -> int:
    """Bytes of a field's parameters and buffers (what a resident frozen submap costs)."""
    if field is None:
        return 0
    tensors = list(field.parameters()) + list(field.buffers())
    return sum(t.numel() * t.element_size() for t in tensors)


def distill_step(
    teacher: Submap,
    student: Submap,
    points_world: torch.Tensor,
    optimizer: torch.optim.Optimizer,
    w_g: float,
    w_c: float,
    weights: torch.Tensor | None = None,
) -> float:
    """One step of inter-submap distillation on overlap points; only the student's parameters move."""

    def local(s: Submap) -> torch.Tensor:
        T = torch.linalg.inv(s.T_world_submap)
        return (points_world.to(torch.float64) @ T[:3, :3].T + T[:3, 3]).to(torch.float32)

    with torch.no_grad():
        taught = teacher.field(local(teacher))
    loss = distillation(taught, student.field(local(student)), w_g, w_c, weights)
    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    optimizer.step()
    return loss.item()
