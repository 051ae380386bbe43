"""Tri-plane + MLP neural field of one submap (pure torch: no Zenoh, no files).

The field lives in submap-local coordinates: a point is normalised by the submap's bounds, contracted with the
L-infinity norm (so the background beyond the bounds still lands on the planes), projected onto the xy, xz and
yz planes, looked up bilinearly, and the concatenated features plus a positional encoding are decoded by a small
MLP into an occupancy in [0, 1] and an RGB colour in [0, 1].
"""

from __future__ import annotations

import torch
from torch import nn
from torch.nn import functional

from msn_backend.submaps.config import FieldConfig


def contract(x: torch.Tensor) -> torch.Tensor:
    """L-infinity scene contraction: identity inside the unit cube, the rest of space squeezed into [-2, 2]^3."""
    n = x.abs().amax(dim=-1, keepdim=True).clamp_min(1e-9)
    return torch.where(n <= 1.0, x, (2.0 - 1.0 / n) * (x / n))


def in_bounds(x_submap: torch.Tensor, center: torch.Tensor, half_extent: float | torch.Tensor) -> torch.Tensor:
    """(...,) whether submap-frame points lie inside a submap's (cubic, axis-aligned) bounds."""
    return ((x_submap - center) / half_extent).abs().amax(dim=-1) <= 1.0


def plane_coordinates(x: torch.Tensor, inner_fraction: float) -> torch.Tensor:
    """Normalised points (bounds = unit cube) to plane coordinates in [-1, 1]: the bounds span ``inner_fraction``
    of the plane linearly, the rest of space is contracted (L-infinity) onto the rim."""
    a = inner_fraction
    n = x.abs().amax(dim=-1, keepdim=True).clamp_min(1e-9)
    return x * torch.where(n <= 1.0, a, (a + (1.0 - a) * (1.0 - 1.0 / n)) / n)


def positional_encoding(x: torch.Tensor, frequencies: int) -> torch.Tensor:
    if frequencies == 0:
        return x
    scales = 2.0 ** torch.arange(frequencies, dtype=x.dtype, device=x.device) * torch.pi
    xs = x[..., None, :] * scales[:, None]  # (..., F, 3)
    return torch.cat([x, torch.sin(xs).flatten(-2), torch.cos(xs).flatten(-2)], dim=-1)


class TriPlaneField(nn.Module):
    def __init__(self, cfg: FieldConfig, center: torch.Tensor, half_extent: float):
        super().__init__()
        self.cfg = cfg
        n, c = cfg.resolution, cfg.channels
        self.planes = nn.Parameter(0.1 * torch.randn(3, c, n, n))
        # Bounds of the submap in its own frame; buffers so they travel with state_dict and .to(device).
        self.register_buffer("center", torch.as_tensor(center, dtype=torch.float32).reshape(3))
        self.register_buffer("half_extent", torch.tensor(float(half_extent)))
        width = 3 * c + 3 + 6 * cfg.frequencies
        layers: list[nn.Module] = []
        for _ in range(cfg.layers):
            layers += [nn.Linear(width, cfg.hidden), nn.ReLU()]
            width = cfg.hidden
        self.mlp = nn.Sequential(*layers, nn.Linear(width, 4))
        # Rays that hit nothing in range (a window onto the outdoors, the sky: no sensor depth) see a colour
        # by direction, an equirectangular map in the submap frame: without it the field paints that texture
        # onto the contracted rim, at a fraction of the resolution (on the living room, whose late frames look
        # through a window onto a garden, +1.2 dB over the held-out frames).
        hb = cfg.background_height
        self.background = nn.Parameter(torch.zeros(1, 3, hb, 2 * hb)) if hb > 0 else None

    def features(self, x_submap: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(plane features, contracted point in [-2, 2]^3) of (..., 3) submap-frame points."""
        x = (x_submap - self.center) / self.half_extent
        u = contract(x)
        g = plane_coordinates(x, self.cfg.inner_fraction).reshape(1, -1, 1, 3)
        coords = torch.stack([g[..., [0, 1]], g[..., [0, 2]], g[..., [1, 2]]])  # xy, xz, yz: (3, 1, M, 1, 2)
        f = functional.grid_sample(self.planes, coords.reshape(3, -1, 1, 2), mode="bilinear", align_corners=True)
        f = f.squeeze(-1).permute(2, 0, 1).reshape(*x_submap.shape[:-1], -1)  # (..., 3C) concatenated
        return f, u

    def forward(self, x_submap: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Occupancy (...,) and RGB (..., 3), both in [0, 1]."""
        f, u = self.features(x_submap)
        out = self.mlp(torch.cat([f, positional_encoding(u, self.cfg.frequencies)], dim=-1))
        return torch.sigmoid(out[..., 0]), torch.sigmoid(out[..., 1:])

    def background_rgb(self, dirs_submap: torch.Tensor) -> torch.Tensor | None:
        """(M, 3) background colour seen along unit directions (submap frame, camera convention: y down,
        z forward), or None for a field without a background map."""
        if self.background is None:
            return None
        u = torch.atan2(dirs_submap[:, 0], dirs_submap[:, 2]) / torch.pi  # azimuth about -y, in [-1, 1]
        v = torch.asin(dirs_submap[:, 1].clamp(-1.0, 1.0)) / (0.5 * torch.pi)  # elevation, in [-1, 1]
        grid = torch.stack([u, v], dim=-1).reshape(1, -1, 1, 2)
        rgb = functional.grid_sample(self.background, grid, mode="bilinear", align_corners=False)
        return torch.sigmoid(rgb.reshape(3, -1).T)
