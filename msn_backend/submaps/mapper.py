"""Progressive multi-submap mapping: allocation, training of the active submap, rendering (pure torch).

Keyframes arrive with RGB, metric depth and their latest pose estimate. The first keyframe of a submap is its
anchor: the submap frame is that keyframe's camera frame, so ``T_world_submap`` is the anchor's pose and follows
the graph. Only the active submap trains; older ones are frozen (and, later, offloaded).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol

import torch

from msn_backend.submaps.field import FieldConfig, TriPlaneField
from msn_backend.submaps.losses import depth_l1, photometric_l2
from msn_backend.submaps.render import Pinhole, camera_rays, pixel_grid, ray_z_scale, render_rays, sample_depths
from msn_backend.submaps.submap import (
    AllocationReason,
    Submap,
    SubmapState,
    allocation_needed,
    visible_share,
)


@dataclass(frozen=True)
class MapperConfig:
    field: FieldConfig = field(default_factory=FieldConfig)
    half_extent_m: float = 2.0
    """Half size of a submap's bounds, centred ``half_extent_m`` in front of its anchor camera."""
    rays: int = 1024
    samples: int = 32
    render_samples: int = 32
    """Samples of the coarse rendering pass (the fine pass uses ``samples`` around the surface it found)."""
    depth_band: float = 0.1
    """Half of the samples fall within this relative band around the measured (or found) depth."""
    mlp_lr: float | None = None
    """Learning rate of the MLP (None: ``lr``, as the planes)."""
    near_m: float = 0.1
    far_m: float = 4.0
    """Indoor default (the living-room frames see 0.9-3.3 m); stratified samples beyond the scene are wasted,
    on those frames far 8 m cost 5 dB at the same budget. Outdoor scenes need more (contraction covers it)."""
    lr: float = 1e-2
    depth_weight: float = 1.0
    """Weight of the metric depth L1 against the photometric L2 (1.0 beat 0.1 by 0.9 dB in a 60 s test)."""
    delta_dist: float = 2.0
    delta_vis: float = 0.6
    max_resident_frozen: int = 4
    """Frozen submaps kept in memory; older ones are offloaded to the store (when there is one)."""
    device: str = "cpu"


@dataclass
class MapKeyframe:
    kf_id: int
    rgb: torch.Tensor
    """(H, W, 3) float32 in [0, 1]"""
    depth: torch.Tensor
    """(H, W) float32 metres, 0 where unknown"""
    T_world_cam: torch.Tensor
    """4x4 float64, latest estimate"""
    cam: Pinhole


class SubmapStore(Protocol):
    """Where frozen submaps go when memory is over budget (``msn_backend.storage.submaps`` on disk)."""

    def save(self, submap: Submap) -> object: ...
    def load_field(self, submap_id: int, device: str = "cpu") -> TriPlaneField: ...


class Mapper:
    def __init__(self, cfg: MapperConfig, seed: int = 0, store: SubmapStore | None = None):
        self.cfg = cfg
        self.store = store
        self._recent: list[int] = []  # frozen resident submap ids, least recently used first
        self.submaps: list[Submap] = []
        self.keyframes: dict[int, MapKeyframe] = {}
        self._optimizer: torch.optim.Optimizer | None = None
        self._generator = torch.Generator().manual_seed(seed)
        self._seed = seed
        self._version = 0  # bumped whenever keyframes or poses change, so the stacked batch source is rebuilt
        self._source_key: tuple | None = None
        self._source: dict[str, torch.Tensor] = {}
        self.iterations = 0

    @property
    def active(self) -> Submap | None:
        return self.submaps[-1] if self.submaps and self.submaps[-1].state is SubmapState.ACTIVE else None

    def add_keyframe(self, kf: MapKeyframe) -> AllocationReason | None:
        """Register a keyframe; opens a new submap (freezing the active one) when the paper's trigger fires."""
        self.keyframes[kf.kf_id] = kf
        self._version += 1
        active = self.active
        share = 1.0
        if active is not None:
            poses = torch.stack([self.keyframes[k].T_world_cam for k in active.keyframes])
            share = visible_share(kf.cam, kf.T_world_cam, poses, look_at_m=self.cfg.half_extent_m, far=self.cfg.far_m)
        reason = allocation_needed(active, kf.T_world_cam, share, self.cfg.delta_dist, self.cfg.delta_vis)
        if reason is not None:
            if active is not None:
                active.state = SubmapState.FROZEN
                active.field.requires_grad_(False)
                self._touch(active)
            self._open(kf)
        self.active.keyframes.append(kf.kf_id)
        return reason

    def _open(self, anchor: MapKeyframe) -> None:
        torch.manual_seed(self._seed + len(self.submaps))
        c = self.cfg
        f = TriPlaneField(c.field, center=torch.tensor([0.0, 0.0, c.half_extent_m]), half_extent=c.half_extent_m)
        f = f.to(c.device)
        self.submaps.append(Submap(len(self.submaps), anchor.kf_id, anchor.T_world_cam.clone(), f))
        self._optimizer = torch.optim.Adam(
            [{"params": [f.planes], "lr": c.lr}, {"params": f.mlp.parameters(), "lr": c.mlp_lr or c.lr}]
        )

    def reanchor(self, T_world_anchor: dict[int, torch.Tensor]) -> None:
        """A new graph estimate: submaps follow their anchor keyframe, keyframes take their new poses."""
        self._version += 1
        for kf_id, T in T_world_anchor.items():
            if kf_id in self.keyframes:
                self.keyframes[kf_id].T_world_cam = T.to(torch.float64)
        for s in self.submaps:
            if s.anchor_key in T_world_anchor:
                s.reanchor(T_world_anchor[s.anchor_key])

    def _batch_source(self, s: Submap) -> dict[str, torch.Tensor]:
        """The submap's keyframes stacked once (images, poses in the submap frame); rebuilt when they change."""
        key = (s.id, self._version)
        if self._source_key != key:
            kfs = [self.keyframes[k] for k in s.keyframes]
            cam = kfs[0].cam
            if any(kf.cam != cam or kf.depth.shape != kfs[0].depth.shape for kf in kfs):
                raise ValueError("keyframes of one submap must share intrinsics and image size")
            self._source = {
                "rgb": torch.stack([kf.rgb.reshape(-1, 3) for kf in kfs]),
                "depth": torch.stack([kf.depth.reshape(-1) for kf in kfs]),
                "T_submap_cam": torch.stack([s.T_submap(kf.T_world_cam) for kf in kfs]).to(torch.float32),
            }
            self._source_key = key
        return self._source

    def train_step(self) -> float:
        """One optimisation step of the active submap on rays from its keyframes (poses in the submap frame)."""
        s = self.active
        c = self.cfg
        g = self._generator
        src = self._batch_source(s)
        cam = self.keyframes[s.keyframes[0]].cam
        n_kf, n_px = src["depth"].shape
        kf = torch.randint(n_kf, (c.rays,), generator=g)
        flat = torch.randint(n_px, (c.rays,), generator=g)
        pix = torch.stack([(flat % cam.width).float(), (flat // cam.width).float()], dim=-1)  # OpenCV centres
        origins, dirs = camera_rays(src["T_submap_cam"][kf], cam, pix)
        rgb_gt = src["rgb"][kf, flat]
        depth_gt = src["depth"][kf, flat] / ray_z_scale(cam, pix)  # sensor depth is camera-z; the ray is longer
        o, d = origins.to(c.device), dirs.to(c.device)
        rgb_gt, depth_gt = rgb_gt.to(c.device), depth_gt.to(c.device)
        t = sample_depths(len(o), c.samples, c.near_m, c.far_m, depth=depth_gt, depth_band=c.depth_band, generator=g)
        t = t.to(c.device)
        out = render_rays(s.field, o, d, t)
        loss = photometric_l2(out.rgb, rgb_gt) + c.depth_weight * depth_l1(out.depth, depth_gt, depth_gt > 0)
        self._optimizer.zero_grad(set_to_none=True)
        loss.backward()
        self._optimizer.step()
        self.iterations += 1
        return loss.item()

    def _touch(self, s: Submap) -> None:
        """Mark a frozen submap as just used; offload the least recently used beyond the budget."""
        if s.id in self._recent:
            self._recent.remove(s.id)
        self._recent.append(s.id)
        while self.store is not None and len(self._recent) > self.cfg.max_resident_frozen:
            old = self.submaps[self._recent.pop(0)]
            self.store.save(old)
            old.field = None
            old.state = SubmapState.OFFLOADED

    def resident(self, submap_id: int) -> Submap:
        """The submap with its field in memory (reloaded from the store if it was offloaded)."""
        s = self.submaps[submap_id]
        if s.state is SubmapState.OFFLOADED:
            s.field = self.store.load_field(s.id, self.cfg.device)
            s.state = SubmapState.FROZEN
        if s.state is SubmapState.FROZEN:
            self._touch(s)
        return s

    def submap_for(self, T_world_cam: torch.Tensor) -> Submap:
        """The submap whose bounds' centre is nearest to the point the camera looks at (made resident)."""
        T = T_world_cam.to(torch.float64)
        look = T[:3, 3] + self.cfg.half_extent_m * T[:3, 2]
        half = self.cfg.half_extent_m  # every submap's bounds sit half_extent in front of its anchor camera
        best = min(
            self.submaps,
            key=lambda s: float(torch.linalg.norm(s.T_world_submap[:3, 3] + half * s.T_world_submap[:3, 2] - look)),
        )
        return self.resident(best.id)

    @torch.no_grad()
    def render(self, T_world_cam: torch.Tensor, cam: Pinhole, chunk: int = 8192) -> tuple[torch.Tensor, torch.Tensor]:
        """(H, W, 3) colour and (H, W) camera-z depth of a full image of ``cam``."""
        s = self.submap_for(T_world_cam)
        c = self.cfg
        pix = pixel_grid(cam)
        o, d = camera_rays(s.T_submap(T_world_cam).to(torch.float32), cam, pix)
        rgb, depth = [], []
        for i in range(0, len(pix), chunk):
            oo, dd = o[i : i + chunk].to(c.device), d[i : i + chunk].to(c.device)
            # Coarse pass for where the surface is, then the training-time sample layout around it.
            t = sample_depths(len(oo), c.render_samples, c.near_m, c.far_m, perturb=False).to(c.device)
            coarse = render_rays(s.field, oo, dd, t)
            guess = torch.where(coarse.opacity > 0.5, coarse.depth / coarse.opacity.clamp_min(1e-6), 0.0)
            t = sample_depths(
                len(oo), c.samples, c.near_m, c.far_m, depth=guess, depth_band=c.depth_band, perturb=False
            ).to(c.device)
            out = render_rays(s.field, oo, dd, t)
            rgb.append(out.rgb.cpu())
            depth.append(out.depth.cpu() * ray_z_scale(cam, pix[i : i + chunk]))
        return torch.cat(rgb).reshape(cam.height, cam.width, 3), torch.cat(depth).reshape(cam.height, cam.width)
