"""Training losses (pure torch)."""

from __future__ import annotations

import math

import torch


def photometric_l2(rgb: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    return ((rgb - target) ** 2).sum(dim=-1).mean()


def normalized_depth(depth: torch.Tensor, target: torch.Tensor, valid: torch.Tensor | None = None) -> torch.Tensor:
    """Scale- and shift-invariant depth loss: the rendered depth, best aligned to the target by a least-squares
    scale and shift, against the target. Monocular priors (inverse depth from a network) have neither."""
    m = valid if valid is not None else torch.ones_like(target, dtype=torch.bool)
    d, g = depth[m], target[m]
    if d.numel() < 2:
        return depth.sum() * 0.0
    A = torch.stack([d, torch.ones_like(d)], dim=-1)
    sol = torch.linalg.lstsq(A, g[:, None]).solution.squeeze(-1)
    return ((A @ sol - g) ** 2).mean()


def depth_l1(depth: torch.Tensor, target: torch.Tensor, valid: torch.Tensor | None = None) -> torch.Tensor:
    """Metric depth loss where the sensor measured depth (RGB-D)."""
    m = valid if valid is not None else target > 0
    return (depth[m] - target[m]).abs().mean() if m.any() else depth.sum() * 0.0


def free_space(
    occupancy: torch.Tensor, t: torch.Tensor, depth: torch.Tensor, band: float, empty_without_depth: bool = False
) -> torch.Tensor:
    """Occupancy of the samples (M, S) well in front of the measured surface, pushed to 0; with
    ``empty_without_depth``, also along rays without a measurement (beyond the sensor's range).

    Depth-guided training samples the surface densely and free space sparsely, so without this the field keeps
    faint floaters there that a render, which has no measured depth to guide it, runs into."""
    free = (t < (depth * (1.0 - band))[:, None]) & (depth > 0)[:, None]
    if empty_without_depth:
        free = free | (depth <= 0)[:, None]
    return (occupancy[free] ** 2).mean() if free.any() else occupancy.sum() * 0.0


def distillation(
    teacher: tuple[torch.Tensor, torch.Tensor],
    student: tuple[torch.Tensor, torch.Tensor],
    w_g: float,
    w_c: float,
    weights: torch.Tensor | None = None,
) -> torch.Tensor:
    """``sum w_g |o_i - o_j|^2 + w_c |c_i - c_j|^2`` over overlap points (mean, optionally weighted by
    keyframe visibility). The teacher's outputs are detached: its parameters never change."""
    (o_t, c_t), (o_s, c_s) = teacher, student
    per_point = w_g * (o_t.detach() - o_s) ** 2 + w_c * ((c_t.detach() - c_s) ** 2).sum(dim=-1)
    if weights is None:
        return per_point.mean()
    return (weights * per_point).sum() / weights.sum().clamp_min(1e-12)


def psnr_db(rgb: torch.Tensor, target: torch.Tensor, mask: torch.Tensor | None = None) -> float:
    """Peak signal-to-noise ratio (dB) of colours in [0, 1], over ``mask`` where given."""
    err = (rgb - target) ** 2
    mse = float(err[mask].mean()) if mask is not None else float(err.mean())
    return 10.0 * math.log10(1.0 / max(mse, 1e-12))
