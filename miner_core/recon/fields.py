"""Occupancy fields over a cube ``[-B, B]^3``: non-negative density per unit length.

Each backend has a settings dataclass beside it, registered by name in :data:`FIELDS` (nerfstudio's
InstantiateConfig pattern: the config knows its target class and :meth:`FieldConfig.setup` builds it):

* ``grid`` (:class:`GridFieldConfig` -> :class:`GridField`): dense voxel logits sampled trilinearly, density
  ``softplus(logit) * scale``; coarse-to-fine by upsampling the grid at milestones (the fast backend for
  CPUs).
* ``mlp`` (:class:`MLPFieldConfig` -> :class:`MLPField`): BARF-style progressive positional encoding (L
  frequencies, weights ``w_k(alpha) = (1 - cos(pi * clamp(alpha - k, 0, 1))) / 2``), raw coordinates always
  passed, softplus output.

Outside the cube the density is zero.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass
from typing import ClassVar

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from miner_core.errors import InputError
from miner_core.registry import Registry


class OccupancyField(nn.Module):
    """Base class: ``forward(x (..., 3)) -> density (...)``; ``set_progress(p in [0, 1])`` drives the
    coarse-to-fine schedule."""

    def __init__(self, bound: float) -> None:
        super().__init__()
        self.bound = float(bound)

    def set_progress(self, progress: float) -> bool:
        """Advance the schedule; returns True when the parameters were replaced (reset the optimiser)."""
        return False

    def inside(self, x: Tensor) -> Tensor:
        return (x.abs() <= self.bound).all(dim=-1)


class GridField(OccupancyField):
    """Dense grid of logits with resolution schedule ``resolutions``: level k from progress k / (1.5 n) on
    (with three levels: 16 until 22 % of the run, 32 until 44 %, 64 for the rest), each new level the
    trilinear upsampling of the last."""

    def __init__(self, bound: float, resolutions: tuple[int, ...] = (16, 32, 64), init_logit: float = -1.0) -> None:
        super().__init__(bound)
        self.resolutions = resolutions
        self.level = 0
        r = resolutions[0]
        self.logits = nn.Parameter(torch.full((1, 1, r, r, r), init_logit))
        self.scale = 8.0 / bound  # density of softplus(logit) = 1 per 1/8 of the half-side

    def set_progress(self, progress: float) -> bool:
        level = min(int(progress * len(self.resolutions) * 1.5), len(self.resolutions) - 1)
        if level == self.level:
            return False
        self.level = level
        r = self.resolutions[level]
        with torch.no_grad():
            up = F.interpolate(self.logits.data, size=(r, r, r), mode="trilinear", align_corners=True)
        self.logits = nn.Parameter(up)
        return True

    def forward(self, x: Tensor) -> Tensor:
        shape = x.shape[:-1]
        g = (x / self.bound).reshape(-1, 3)  # grid_sample: last dim (x, y, z) -> (W, H, D)
        # on the CPU, grid_sample (3D) runs its batch in parallel and each batch item on one thread: the
        # points go in as one batch item per thread over the same (expanded, not copied) grid
        chunks = torch.get_num_threads() if x.device.type == "cpu" else 1
        chunks = max(min(chunks, len(g) // 4096), 1)
        pad = -len(g) % chunks
        if pad:
            g = torch.cat([g, g.new_zeros(pad, 3)])
        grid = self.logits.expand(chunks, -1, -1, -1, -1)
        v = F.grid_sample(grid, g.reshape(chunks, -1, 1, 1, 3), mode="bilinear", padding_mode="border",
                          align_corners=True).reshape(-1)  # fmt: skip
        if pad:
            v = v[: len(v) - pad]
        dens = F.softplus(v.reshape(shape)) * self.scale
        return dens * self.inside(x)


class MLPField(OccupancyField):
    """BARF-style MLP: input ``[x, w_k(alpha) sin(2^k pi x), w_k(alpha) cos(2^k pi x)]``, x scaled to [-1, 1]."""

    def __init__(self, bound: float, frequencies: int = 10, hidden: int = 128, layers: int = 4) -> None:
        super().__init__(bound)
        self.L = frequencies
        self.alpha = 1.0
        dims = [3 + 6 * frequencies] + [hidden] * layers
        mods: list[nn.Module] = []
        for a, b in itertools.pairwise(dims):
            mods += [nn.Linear(a, b), nn.ReLU()]
        mods.append(nn.Linear(hidden, 1))
        self.net = nn.Sequential(*mods)
        self.scale = 8.0 / bound

    def set_progress(self, progress: float) -> bool:
        # alpha rises linearly from 1 to L over the first 60 % (paper: +1 every 20 of 300 epochs)
        self.alpha = 1.0 + (self.L - 1.0) * min(progress / 0.6, 1.0)
        return False

    def encoding_weights(self) -> Tensor:
        """(L,) BARF weights w_k(alpha)."""
        k = torch.arange(self.L, dtype=torch.float32)
        return (1 - torch.cos(math.pi * torch.clamp(self.alpha - k, 0.0, 1.0))) / 2

    def encode(self, x: Tensor) -> Tensor:
        """(..., 3) -> (..., 3 + 6L) progressive positional encoding of ``x / bound``."""
        xs = x / self.bound
        freq = (2.0 ** torch.arange(self.L, dtype=x.dtype, device=x.device)) * math.pi
        ang = xs[..., None, :] * freq[:, None]  # (..., L, 3)
        w = self.encoding_weights().to(x)[:, None]
        enc = torch.cat([w * torch.sin(ang), w * torch.cos(ang)], dim=-1).flatten(-2)
        return torch.cat([xs, enc], dim=-1)

    def forward(self, x: Tensor) -> Tensor:
        out = self.net(self.encode(x))[..., 0]
        return F.softplus(out - 2.0) * self.scale * self.inside(x)


@dataclass(frozen=True)
class FieldConfig:
    """Settings of one field backend (base class): ``name`` is its registry name, :meth:`setup` builds its
    field and ``lr`` (a field of each subclass) is the Adam learning rate of the field's parameters."""

    name: ClassVar[str]

    @property
    def lr(self) -> float:
        raise NotImplementedError

    def __post_init__(self) -> None:
        if not self.lr > 0:
            raise InputError("field settings", f"lr must be > 0, got {self.lr}")

    def setup(self, bound: float) -> OccupancyField:
        """The field over ``[-bound, bound]^3`` with these settings."""
        raise NotImplementedError


FIELDS: Registry[type[FieldConfig]] = Registry("field backend")


@dataclass(frozen=True)
class GridFieldConfig(FieldConfig):
    """Settings of :class:`GridField`.

    Attributes:
        resolutions: cells per side of each level of the coarse-to-fine schedule (>= 2 each, at least one).
        init_logit: initial logit of every cell (default: density ``softplus(-1) * 8 / B`` = 2.5 / B per
            unit length).
        lr: Adam learning rate of the logits.
    """

    name: ClassVar[str] = "grid"
    resolutions: tuple[int, ...] = (16, 32, 64)
    init_logit: float = -1.0
    lr: float = 0.05

    def __post_init__(self) -> None:
        super().__post_init__()
        object.__setattr__(self, "resolutions", tuple(self.resolutions))  # a list (from JSON) too
        if not self.resolutions or min(self.resolutions) < 2:
            raise InputError("field settings", f"resolutions must be >= 2 (at least one), got {self.resolutions}")

    def setup(self, bound: float) -> GridField:
        return GridField(bound, resolutions=self.resolutions, init_logit=self.init_logit)


@dataclass(frozen=True)
class MLPFieldConfig(FieldConfig):
    """Settings of :class:`MLPField`.

    Attributes:
        frequencies: L, the positional encoding's frequencies (``2^k pi``, k < L).
        hidden: width of the hidden layers.
        layers: hidden layers (ReLU), before the linear output.
        lr: Adam learning rate of the weights.
    """

    name: ClassVar[str] = "mlp"
    frequencies: int = 10
    hidden: int = 128
    layers: int = 4
    lr: float = 5e-3

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.frequencies < 1 or self.hidden < 1 or self.layers < 1:
            raise InputError(
                "field settings",
                f"frequencies, hidden and layers must be >= 1, got {self.frequencies}, {self.hidden}, {self.layers}",
            )

    def setup(self, bound: float) -> MLPField:
        return MLPField(bound, frequencies=self.frequencies, hidden=self.hidden, layers=self.layers)


FIELDS.register(GridFieldConfig.name)(GridFieldConfig)
FIELDS.register(MLPFieldConfig.name)(MLPFieldConfig)
