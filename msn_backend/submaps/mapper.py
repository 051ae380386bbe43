"""Progressive multi-submap mapping: allocation, training of the active submap, distillation, memory, rendering
(pure torch; the store that offloads frozen fields is handed in).

The first keyframe of a submap is its anchor: the submap frame is that keyframe's camera frame, so
``T_world_submap`` is the anchor's pose (the graph's ``s`` node, tied to it by a tight factor) and follows every
new estimate. Only the active submap trains; the previous one teaches it where they overlap; older ones are frozen
and, beyond the memory budget, offloaded.
"""

from __future__ import annotations

import ctypes
import functools
from dataclasses import dataclass
from typing import Protocol

import torch

from msn_backend.submaps.allocation import AllocationReason, Allocator
from msn_backend.submaps.config import MapperConfig
from msn_backend.submaps.field import TriPlaneField, in_bounds
from msn_backend.submaps.losses import depth_l1, distillation, free_space, photometric_l2
from msn_backend.submaps.render import (
    Pinhole,
    camera_rays,
    pixel_grid,
    ray_z_scale,
    render_rays,
    sample_depths,
    surface_depth,
)
from msn_backend.submaps.submap import Submap, SubmapState, field_nbytes

TEACHER_SURFACE_SAMPLES = 32768
"""Surface points kept from a submap's keyframes when it freezes (384 KB), for teaching its successor."""


@dataclass
class MapKeyframe:
    kf_id: int
    rgb: torch.Tensor | None
    """(H, W, 3) float32 in [0, 1]; released once the keyframe's submap is frozen."""
    depth: torch.Tensor | None
    """(H, W) float32 metres, 0 where unknown."""
    T_world_cam: torch.Tensor
    """4x4 float64, latest estimate."""
    cam: Pinhole


class SubmapStore(Protocol):
    """Where frozen submaps go when memory is over budget (``msn_backend.storage.submaps`` on disk)."""

    def save(self, submap: Submap) -> object: ...
    def load_field(self, submap_id: int, device: str = "cpu") -> TriPlaneField: ...


@functools.cache
def _malloc_trim():
    try:
        return ctypes.CDLL("libc.so.6").malloc_trim
    except (OSError, AttributeError):  # not glibc: nothing to trim
        return None


def return_freed_memory() -> None:
    """Give freed heap memory back to the OS.

    glibc raises its mmap threshold after the first multi-megabyte free, so later fields come from the heap and
    stay in the process when freed: resident memory grew by 0.55 MB per offloaded 3 MB field without this, by
    0.009 MB with it (bench mapping's long run)."""
    trim = _malloc_trim()
    if trim is not None:
        trim(0)


def resolve_device(name: str) -> str:
    """``auto`` picks CUDA where torch sees it; an explicit CUDA device without CUDA is a clear error."""
    if name == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    if name.startswith("cuda") and not torch.cuda.is_available():
        raise RuntimeError(f"submaps.device is {name!r} but torch sees no CUDA device (use cpu or auto)")
    return name


class TrainingSet:
    """The active submap's keyframes as ray batches come from them.

    Images are appended in place as keyframes arrive (restacking all of them at every new keyframe cost about
    10% of the iterations on the living room); poses are recomposed whenever an estimate changes; and the rays
    drawn from each keyframe are counted, so that late keyframes can catch up (see :meth:`draw`)."""

    def __init__(self, submap_id: int, cam: Pinhole, image_shape: tuple[int, ...]):
        self.submap_id = submap_id
        self.cam = cam
        self.image_shape = tuple(image_shape)
        self.pixels = int(torch.Size(image_shape).numel())
        self.kf_ids: list[int] = []
        self._rgb = torch.empty(0, self.pixels, 3)
        self._depth = torch.empty(0, self.pixels)
        self.rays_drawn = torch.zeros(0)
        self.T_submap_cam = torch.zeros(0, 4, 4)

    def __len__(self) -> int:
        return len(self.kf_ids)

    @property
    def rgb(self) -> torch.Tensor:
        """(K, H*W, 3)"""
        return self._rgb[: len(self)]

    @property
    def depth(self) -> torch.Tensor:
        """(K, H*W) metres, camera z"""
        return self._depth[: len(self)]

    def append(self, kf: MapKeyframe) -> None:
        if kf.cam != self.cam or tuple(kf.depth.shape) != self.image_shape:
            raise ValueError("keyframes of one submap must share intrinsics and image size")
        n = len(self)
        if n == self._rgb.shape[0]:  # grow by doubling: amortised O(1) copies per keyframe
            grown = max(8, 2 * n)
            self._rgb = torch.cat([self._rgb, torch.empty(grown - n, self.pixels, 3)])
            self._depth = torch.cat([self._depth, torch.empty(grown - n, self.pixels)])
        self._rgb[n] = kf.rgb.reshape(-1, 3)
        self._depth[n] = kf.depth.reshape(-1)
        self.kf_ids.append(kf.kf_id)
        self.rays_drawn = torch.cat([self.rays_drawn, torch.zeros(1)])

    def draw(self, n: int, catch_up_share: float, generator: torch.Generator) -> torch.Tensor:
        """(n,) keyframe indices for a batch: ``catch_up_share`` of them from the keyframes behind their fair
        share of the rays drawn so far (in proportion to what they lack), the rest uniformly.

        Keyframes arrive one by one while training runs, so with uniform draws a keyframe's training falls with
        its arrival time: on the living room the last held-out frames ended 1.5 to 2 dB below what training on
        all frames at once gives them."""
        k = len(self)
        n_catch = int(round(n * catch_up_share))
        picks = [torch.randint(k, (n - n_catch,), generator=generator)]
        if n_catch > 0:
            lacking = ((self.rays_drawn.sum() + n) / k - self.rays_drawn).clamp_min(0.0)
            if float(lacking.sum()) > 0.0:
                picks.append(torch.multinomial(lacking, n_catch, replacement=True, generator=generator))
            else:
                picks.append(torch.randint(k, (n_catch,), generator=generator))
        kf = torch.cat(picks)
        self.rays_drawn += torch.bincount(kf, minlength=k).to(self.rays_drawn.dtype)
        return kf


class Mapper:
    """The submaps of one robot. Allocation is the mapper's own (in-process use) or the graph node's
    (``add_keyframe(..., submap_id=...)``, as the mapping node does), never both."""

    def __init__(self, cfg: MapperConfig, seed: int = 0, store: SubmapStore | None = None):
        self.cfg = cfg
        self.device = resolve_device(cfg.device)
        self.store = store
        self.allocator = Allocator(cfg.delta_dist, cfg.delta_vis, cfg.half_extent_m, cfg.far_m)
        self._recent: list[int] = []  # frozen resident submap ids, least recently used first
        self.submaps: list[Submap] = []
        self.keyframes: dict[int, MapKeyframe] = {}
        self._optimizer: torch.optim.Optimizer | None = None
        self._generator = torch.Generator().manual_seed(seed)
        self._seed = seed
        self._version = 0  # bumped whenever keyframes or poses change, so the training set is brought up to date
        self._source_key: tuple | None = None
        self._training: TrainingSet | None = None
        self._teacher_key: tuple | None = None
        # Points near the measured surfaces of the latest frozen submap (its frame), drawn from its keyframes'
        # depth before their images go: what it can teach beyond the student's own rays.
        self._teacher_surface: tuple[int, torch.Tensor] | None = None
        self._T_cam_teacher = torch.zeros(0, 4, 4)
        self.iterations = 0
        self.distill_steps = 0

    @property
    def active(self) -> Submap | None:
        return self.submaps[-1] if self.submaps and self.submaps[-1].state is SubmapState.ACTIVE else None

    def add_keyframe(self, kf: MapKeyframe, submap_id: int | None = None) -> AllocationReason | None:
        """Register a keyframe and give it to its submap; a new submap (the keyframe its anchor) when the
        allocation says so. ``submap_id`` is the graph node's decision; None decides here."""
        self.keyframes[kf.kf_id] = kf
        self._version += 1
        if submap_id is None:
            decision = self.allocator.add(kf.kf_id, kf.cam, kf.T_world_cam.numpy())
            submap_id, reason = decision.submap_id, decision.reason
        else:
            reason = None if any(s.id == submap_id for s in self.submaps) else AllocationReason.GRAPH
        if reason is not None:
            self._open(submap_id, kf)
        s = self.submap(submap_id)
        if s.state is not SubmapState.ACTIVE:  # a late keyframe of an older submap: its pose is all we keep
            kf.rgb = kf.depth = None
        s.keyframes.append(kf.kf_id)
        return reason

    def submap(self, submap_id: int) -> Submap:
        for s in self.submaps:
            if s.id == submap_id:
                return s
        raise KeyError(f"no submap {submap_id}")

    def _open(self, submap_id: int, anchor: MapKeyframe) -> None:
        active = self.active
        if active is not None:
            self._freeze(active)
        torch.manual_seed(self._seed + len(self.submaps))
        c = self.cfg
        f = self._new_field()
        self.submaps.append(Submap(submap_id, anchor.kf_id, anchor.T_world_cam.clone(), f))
        groups = [{"params": [f.planes], "lr": c.lr}, {"params": f.mlp.parameters(), "lr": c.mlp_lr}]
        if f.background is not None:
            groups.append({"params": [f.background], "lr": c.mlp_lr})
        self._optimizer = torch.optim.Adam(groups, fused=True)  # one kernel per step: 0.6 ms against 3.3 ms on CPU

    def _new_field(self) -> TriPlaneField:
        """A field whose bounds sit ``half_extent_m`` in front of the anchor camera (what it looks at)."""
        c = self.cfg
        f = TriPlaneField(c.field, center=torch.tensor([0.0, 0.0, c.half_extent_m]), half_extent=c.half_extent_m)
        return f.to(self.device)

    def _freeze(self, s: Submap) -> None:
        if self.cfg.distill and self.cfg.distill_surface_points > 0:
            self._teacher_surface = (s.id, self._surface_samples(s, TEACHER_SURFACE_SAMPLES))
        s.state = SubmapState.FROZEN
        s.field.requires_grad_(False)
        for k in s.keyframes:  # training images are only needed while a submap trains
            self.keyframes[k].rgb = self.keyframes[k].depth = None
        self._training = self._source_key = None
        self._optimizer = None
        self._touch(s)

    def update_poses(self, T_world_cam: dict[int, torch.Tensor]) -> None:
        """New graph estimates of keyframes (training rays are built from them)."""
        changed = False
        for kf_id, T in T_world_cam.items():
            if kf_id in self.keyframes:
                self.keyframes[kf_id].T_world_cam = T.to(torch.float64)
                changed = True
        if changed:
            self._version += 1

    def reanchor(self, T_world_submap: dict[int, torch.Tensor]) -> None:
        """New graph estimates of submap anchors: the fields follow, nothing is retrained."""
        for s in self.submaps:
            if s.id in T_world_submap:
                s.reanchor(T_world_submap[s.id])
        self._version += 1

    def follow_keyframes(self, T_world_cam: dict[int, torch.Tensor]) -> None:
        """In-process use without a graph: keyframes take new poses and each submap follows its anchor."""
        self.update_poses(T_world_cam)
        self.reanchor({s.id: T_world_cam[s.anchor_key] for s in self.submaps if s.anchor_key in T_world_cam})

    # -- training -----------------------------------------------------------------------------------------

    def _batch_source(self, s: Submap) -> TrainingSet:
        """The submap's training set, brought up to date: new keyframes appended, poses recomposed on change."""
        key = (s.id, self._version)
        if self._source_key != key:
            kfs = [self.keyframes[k] for k in s.keyframes if self.keyframes[k].rgb is not None]
            ts = self._training
            if ts is None or ts.submap_id != s.id or ts.kf_ids != [kf.kf_id for kf in kfs[: len(ts)]]:
                ts = self._training = TrainingSet(s.id, kfs[0].cam, kfs[0].depth.shape)
            for kf in kfs[len(ts) :]:
                ts.append(kf)
            ts.T_submap_cam = torch.stack([s.T_submap(kf.T_world_cam) for kf in kfs]).to(torch.float32)
            self._source_key = key
        return self._training

    def _surface_samples(self, s: Submap, n: int) -> torch.Tensor:
        """(<= n, 3) points within the depth band around surfaces the submap's keyframes measured, its frame."""
        if not any(self.keyframes[k].rgb is not None for k in s.keyframes):
            return torch.zeros(0, 3)
        src = self._batch_source(s)
        cam, g = src.cam, self._generator
        kf = torch.randint(len(src), (n,), generator=g)
        flat = torch.randint(src.pixels, (n,), generator=g)
        depth = src.depth[kf, flat]
        keep = depth > 0
        kf, flat, depth = kf[keep], flat[keep], depth[keep]
        pix = torch.stack([(flat % cam.width).float(), (flat // cam.width).float()], dim=-1)
        o, d = camera_rays(src.T_submap_cam[kf], cam, pix)
        jitter = 1.0 + self.cfg.depth_band * (2.0 * torch.rand(len(depth), generator=g) - 1.0)
        return o + d * (depth / ray_z_scale(cam, pix) * jitter)[:, None]

    def train_step(self) -> float:
        """One optimisation step of the active submap on rays from its keyframes (poses in the submap frame),
        plus the distillation term where the previous submap overlaps."""
        s = self.active
        if s is None:
            raise RuntimeError("no active submap: add a keyframe first")
        c = self.cfg
        g = self._generator
        src = self._batch_source(s)
        cam = src.cam
        kf = src.draw(c.rays, c.catch_up_share, g)
        flat = torch.randint(src.pixels, (c.rays,), generator=g)
        pix = torch.stack([(flat % cam.width).float(), (flat // cam.width).float()], dim=-1)  # OpenCV centres
        origins, dirs = camera_rays(src.T_submap_cam[kf], cam, pix)
        rgb_gt = src.rgb[kf, flat]
        depth_gt = src.depth[kf, flat] / ray_z_scale(cam, pix)  # sensor depth is camera-z; the ray is longer
        t = sample_depths(
            len(origins), c.samples, c.near_m, c.far_m, depth=depth_gt, depth_band=c.depth_band, generator=g
        )
        dev = self.device
        o, d, t = origins.to(dev), dirs.to(dev), t.to(dev)
        rgb_gt, depth_gt = rgb_gt.to(dev), depth_gt.to(dev)
        out = render_rays(s.field, o, d, t)
        loss = photometric_l2(out.rgb, rgb_gt) + c.depth_weight * depth_l1(out.depth, depth_gt, depth_gt > 0)
        if c.free_space_weight > 0:
            empty = free_space(out.occupancy, t, depth_gt, c.depth_band, c.empty_without_depth)
            loss = loss + c.free_space_weight * empty
        teacher = self.teacher()
        if teacher is not None:
            x = (o[:, None, :] + t[..., None] * d[:, None, :]).reshape(-1, 3)
            pick = torch.randint(len(x), (c.distill_points,), generator=g).to(dev)
            term = self._distillation(teacher, s, torch.cat([x[pick], self._taught_surface(teacher, s)]))
            if term is not None:
                loss = loss + term
                self.distill_steps += 1
        self._optimizer.zero_grad(set_to_none=True)
        loss.backward()
        self._optimizer.step()
        self.iterations += 1
        return loss.item()

    def teacher(self) -> Submap | None:
        """The submap before the active one, when distillation is on (made resident)."""
        if not self.cfg.distill or len(self.submaps) < 2 or self.active is None:
            return None
        return self.resident(self.submaps[-2].id)

    def _taught_surface(self, teacher: Submap, student: Submap) -> torch.Tensor:
        """``distill_surface_points`` of the teacher's surface points inside the student's bounds, student frame."""
        n = self.cfg.distill_surface_points
        kept = self._teacher_surface
        if n <= 0 or kept is None or kept[0] != teacher.id or len(kept[1]) == 0:
            return torch.zeros(0, 3, device=self.device)
        points = kept[1]
        T = (torch.linalg.inv(student.T_world_submap) @ teacher.T_world_submap).to(torch.float32)
        x = points[torch.randint(len(points), (n,), generator=self._generator)]
        x = (x @ T[:3, :3].T + T[:3, 3]).to(self.device)
        f = student.field
        return x[in_bounds(x, f.center, f.half_extent)]

    def _distillation(self, teacher: Submap, student: Submap, x_student: torch.Tensor) -> torch.Tensor | None:
        """The paper's teacher-student loss on the student's training samples that lie in the teacher's bounds,
        weighted by the share of the teacher's keyframes that see them; None when none overlap."""
        T_teacher_student = (torch.linalg.inv(teacher.T_world_submap) @ student.T_world_submap).to(torch.float32)
        T_teacher_student = T_teacher_student.to(x_student.device)
        x_teacher = x_student @ T_teacher_student[:3, :3].T + T_teacher_student[:3, 3]
        f = teacher.field
        inside = in_bounds(x_teacher, f.center, f.half_extent)
        if not bool(inside.any()):
            return None
        x_teacher, x_student = x_teacher[inside], x_student[inside]
        weights = self._teacher_visibility(teacher, x_teacher)
        if float(weights.sum()) <= 0.0:
            return None
        with torch.no_grad():
            taught = f(x_teacher)
        return distillation(taught, student.field(x_student), self.cfg.w_g, self.cfg.w_c, weights)

    def _teacher_visibility(self, teacher: Submap, x_teacher: torch.Tensor) -> torch.Tensor:
        """Per point, the share of the teacher's keyframes whose frustum (within far_m) contains it."""
        kfs = [self.keyframes[k] for k in teacher.keyframes]
        key = (teacher.id, self._version)  # the poses change only with new keyframes or estimates
        if self._teacher_key != key:
            T = torch.stack([torch.linalg.inv(teacher.T_submap(kf.T_world_cam)) for kf in kfs])
            self._T_cam_teacher, self._teacher_key = T.to(torch.float32).to(x_teacher.device), key
        T_cam_teacher = self._T_cam_teacher
        p = torch.einsum("kij,nj->kni", T_cam_teacher[:, :3, :3], x_teacher) + T_cam_teacher[:, None, :3, 3]
        cam = kfs[0].cam
        z = p[..., 2]
        zs = z.clamp_min(1e-6)
        u, v = cam.fx * p[..., 0] / zs + cam.cx, cam.fy * p[..., 1] / zs + cam.cy
        seen = (z > 0) & (z < self.cfg.far_m) & (u >= 0) & (u < cam.width) & (v >= 0) & (v < cam.height)
        return seen.float().mean(dim=0)

    # -- memory -------------------------------------------------------------------------------------------

    def resident_frozen_mb(self) -> float:
        return sum(field_nbytes(self.submap(i).field) for i in self._recent) / 2**20

    def _touch(self, s: Submap) -> None:
        """Mark a frozen submap as just used; offload the least recently used while over the budget."""
        if s.id in self._recent:
            self._recent.remove(s.id)
        self._recent.append(s.id)
        offloaded = False
        while self.store is not None and len(self._recent) > 1 and self.resident_frozen_mb() > self.cfg.max_resident_mb:
            old = self.submap(self._recent.pop(0))
            self.store.save(old)
            old.field = None
            old.state = SubmapState.OFFLOADED
            offloaded = True
        if offloaded:
            return_freed_memory()

    def resident(self, submap_id: int) -> Submap:
        """The submap with its field in memory (reloaded from the store if it was offloaded)."""
        s = self.submap(submap_id)
        if s.state is SubmapState.OFFLOADED:
            s.field = self.store.load_field(s.id, self.device)
            s.state = SubmapState.FROZEN
        if s.state is SubmapState.FROZEN and (not self._recent or self._recent[-1] != s.id):
            self._touch(s)
        return s

    # -- rendering ----------------------------------------------------------------------------------------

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

    def surface_points(self, submap_id: int, scale: float) -> tuple[torch.Tensor, torch.Tensor]:
        """:func:`surface_points` of a submap, seen from its anchor keyframe."""
        s = self.resident(submap_id)
        kf = self.keyframes[s.anchor_key]
        return surface_points(s.field, self.cfg, s.T_submap(kf.T_world_cam), kf.cam, scale, self.device)

    def render(
        self,
        T_world_cam: torch.Tensor,
        cam: Pinhole,
        chunk: int = 8192,
        depth_guide: torch.Tensor | None = None,
        submap: Submap | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """:func:`render_view` of the submap :meth:`submap_for` picks (or ``submap``) from ``T_world_cam``."""
        if not self.submaps:
            raise RuntimeError("nothing to render yet: no submap has been created")
        s = submap if submap is not None else self.submap_for(T_world_cam)
        return render_view(s.field, self.cfg, s.T_submap(T_world_cam), cam, self.device, chunk, depth_guide)


@torch.no_grad()
def render_view(
    field: TriPlaneField,
    c: MapperConfig,
    T_submap_cam: torch.Tensor,
    cam: Pinhole,
    dev: str = "cpu",
    chunk: int = 8192,
    depth_guide: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """(H, W, 3) colour and (H, W) camera-z depth of a full image of ``cam``.

    ``depth_guide``: an (H, W) camera-z depth measured from this pose (an RGB-D frame), which places the
    samples as in training instead of a coarse pass searching for the surface (pixels without one, 0,
    still search). This is how RGB-D neural SLAM systems evaluate views; without it, the search costs
    about 2 dB on the living room.
    """
    pix = pixel_grid(cam)
    o, d = camera_rays(T_submap_cam.to(torch.float32), cam, pix)
    guide = None
    if depth_guide is not None:
        if tuple(depth_guide.shape) != (cam.height, cam.width):
            raise ValueError(f"depth_guide is {tuple(depth_guide.shape)}, the image {(cam.height, cam.width)}")
        guide = depth_guide.reshape(-1).float() / ray_z_scale(cam, pix)  # camera-z to distance along the ray
    rgb, depth = [], []
    for i in range(0, len(pix), chunk):
        oo, dd = o[i : i + chunk].to(dev), d[i : i + chunk].to(dev)
        measured = guide[i : i + chunk] if guide is not None else torch.zeros(len(oo))
        guess = measured
        if not bool((measured > 0).all()):
            # Coarse pass for where the surface is, then the training-time sample layout around it.
            t = sample_depths(len(oo), c.render_samples, c.near_m, c.far_m, perturb=False).to(dev)
            coarse = render_rays(field, oo, dd, t)
            found = torch.where(coarse.opacity > 0.5, surface_depth(coarse, t), 0.0).cpu()
            guess = torch.where(measured > 0, measured, found)
        t = sample_depths(
            len(oo), c.samples, c.near_m, c.far_m, depth=guess, depth_band=c.depth_band, perturb=False
        ).to(dev)
        out = render_rays(field, oo, dd, t)
        rgb.append(out.rgb.cpu())
        depth.append(out.depth.cpu() * ray_z_scale(cam, pix[i : i + chunk]))
    return torch.cat(rgb).reshape(cam.height, cam.width, 3), torch.cat(depth).reshape(cam.height, cam.width)


@torch.no_grad()
def surface_points(
    field: TriPlaneField, c: MapperConfig, T_submap_cam: torch.Tensor, k: Pinhole, scale: float, dev: str = "cpu"
) -> tuple[torch.Tensor, torch.Tensor]:
    """(N, 3) points on the field's surface in the submap's frame and their (N, 3) colours in [0, 1]: the field
    rendered from ``T_submap_cam`` at ``scale`` of the image, depth back-projected. In the submap's frame, so a
    re-anchored submap's points move with it and need no new render."""
    w, h = max(1, round(k.width * scale)), max(1, round(k.height * scale))
    cam = Pinhole(k.fx * w / k.width, k.fy * h / k.height, k.cx * w / k.width, k.cy * h / k.height, w, h)
    rgb, depth = render_view(field, c, T_submap_cam, cam, dev)
    pix = pixel_grid(cam)
    z = depth.reshape(-1)
    keep = (z > c.near_m) & (z < c.far_m)
    x = (pix[:, 0] - cam.cx) / cam.fx * z
    y = (pix[:, 1] - cam.cy) / cam.fy * z
    p_cam = torch.stack([x, y, z, torch.ones_like(z)], dim=-1)[keep].to(torch.float64)
    p_submap = (T_submap_cam.to(torch.float64) @ p_cam.T).T[:, :3]
    return p_submap, rgb.reshape(-1, 3)[keep]
