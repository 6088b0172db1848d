"""Silhouette rendering of an occupancy field along rays (paper Eq. 6 and 7).

For samples at depths ``z_i`` between near and far along a ray ``o + z d`` (``d`` has camera-z 1, so a
step ``dz`` covers the length ``|d| dz``), with densities ``sigma_i``:

* silhouette probability ``p = 1 - exp(-sum_i sigma_i |d| dz)`` (the soft maximum occupancy of Eq. 6);
* expected depth ``sum_i w_i z_i / sum_i w_i`` with ``w_i = T_i (1 - exp(-sigma_i |d| dz))`` and
  transmittance ``T_i = exp(-sum_{j<i} sigma_j |d| dz)`` (as RegNeRF, for the smoothness term of Eq. 7).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from miner_core.recon.fields import OccupancyField


def ray_box(origins: Tensor, dirs: Tensor, half: float | Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Slab intersection of rays ``o + z d`` with the cube ``[-half, half]^3``: (near, far, hit), each (B,).

    Rays that miss get ``near = far`` (no samples contribute)."""
    inv = 1.0 / torch.where(dirs.abs() < 1e-9, torch.full_like(dirs, 1e-9), dirs)
    t1 = (-half - origins) * inv
    t2 = (half - origins) * inv
    near = torch.minimum(t1, t2).amax(dim=-1).clamp(min=1e-4)
    far = torch.maximum(t1, t2).amin(dim=-1)
    hit = far > near
    far = torch.where(hit, far, near)
    return near, far, hit


@dataclass
class RayRender:
    """``prob`` (B,) silhouette probability, ``depth`` (B,) expected depth (only the last ``depth_rays``
    when :func:`render_rays` was asked for fewer), ``tau`` (B,) optical depth."""

    prob: Tensor
    depth: Tensor
    tau: Tensor


def render_rays(
    field: OccupancyField,
    origins: Tensor,
    dirs: Tensor,
    near: Tensor,
    far: Tensor,
    n_samples: int,
    jitter: bool,
    generator: torch.Generator | None = None,
    depth_rays: int | None = None,
) -> RayRender:
    """Render rays (B, 3) between per-ray depths ``near`` and ``far`` (B,) with ``n_samples`` samples
    (stratified, jittered when ``jitter``); the expected depth of the last ``depth_rays`` rays only (default
    all: the bundle adjustment needs it for its 2x2 patches alone, and the transmittance costs a cumsum)."""
    B = origins.shape[0]
    u = torch.arange(n_samples, dtype=origins.dtype, device=origins.device)
    if jitter:
        u = u + torch.rand((B, n_samples), generator=generator, device=origins.device, dtype=origins.dtype)
    else:
        u = (u + 0.5).expand(B, n_samples)
    dz = (far - near) / n_samples  # (B,)
    z = near[:, None] + u * dz[:, None]  # (B, S)
    x = origins[:, None, :] + z[..., None] * dirs[:, None, :]
    sigma = field(x)  # (B, S)
    step = (dirs.norm(dim=-1) * dz)[:, None]
    sd = sigma * step
    tau = sd.sum(-1)
    prob = 1.0 - torch.exp(-tau)
    k = B if depth_rays is None else min(depth_rays, B)
    sd_k, z_k = sd[B - k :], z[B - k :]
    trans = torch.exp(-(torch.cumsum(sd_k, dim=-1) - sd_k))
    w = trans * (1.0 - torch.exp(-sd_k))
    depth = (w * z_k).sum(-1) / (w.sum(-1) + 1e-6)
    return RayRender(prob=prob, depth=depth, tau=tau)
