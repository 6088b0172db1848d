"""Joint optimisation of an occupancy field and the cameras from silhouettes (bundle adjustment).

Loss (paper Eq. 6, 7): binary cross-entropy between each sampled pixel's mask value and the rendered
silhouette probability, with rays drawn half from foreground and half from background pixels; plus
``depth_smoothness`` times the squared difference of expected depths of neighbouring rays in 2x2 patches
(foreground patches). Samples lie where each ray crosses a cube centred at the origin; space annealing:
that cube's half-side starts at ``anneal_start`` of the field's and widens linearly to the whole field
over the first ``anneal_fraction`` of the iterations (near/far bounds confined, then expanded). The
cameras (rotation via Gram-Schmidt rows, translation, focal) get their own Adam learning rates, decayed
by ``camera_lr_decay`` at each third of the run, and start moving after ``camera_warmup`` of the run
(the field first fits the initial cameras).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np
import torch
import torch.nn.functional as F
from numpy.typing import NDArray

from miner_core.cameras import Camera
from miner_core.errors import InputError
from miner_core.recon.camera_params import CameraParams
from miner_core.recon.fields import FIELDS, OccupancyField
from miner_core.recon.render import ray_box, render_rays


@dataclass
class ReconConfig:
    """Settings of one cluster's reconstruction (each is a ``shapeminer reconstruct`` option or preset).

    Attributes:
        backend: field backend by registry name (grid | mlp).
        iters: optimisation steps.
        rays: rays per step (half foreground, half background).
        samples: samples per ray.
        lr_field: Adam learning rate of the ``grid`` field's logits.
        lr_mlp: Adam learning rate of the ``mlp`` field's weights.
        lr_rotation / lr_translation / lr_focal: Adam learning rates of the camera groups (rotation rows,
            translation in units of the field's half-side, so that the world's scale does not matter, and
            log focal).
        camera_lr_decay: factor applied to the camera learning rates at each third of the run.
        camera_warmup: fraction of the run before the cameras move.
        optimize_rotation / optimize_translation / optimize_focal: which camera groups are adjusted.
        depth_smoothness: weight of the depth-smoothness term.
        patches: 2x2 patches per step for that term.
        anneal_start / anneal_fraction: space annealing (see module docstring).
        seed: seed of ray sampling and jitter.
        device: torch device ("cpu", "cuda", "auto").
    """

    backend: str = "grid"
    iters: int = 800
    rays: int = 1024
    samples: int = 48
    lr_field: float = 0.05
    lr_mlp: float = 5e-3
    lr_rotation: float = 2e-3
    lr_translation: float = 2e-3
    lr_focal: float = 2e-3
    camera_lr_decay: float = 0.3
    camera_warmup: float = 0.08
    optimize_rotation: bool = True
    optimize_translation: bool = True
    optimize_focal: bool = True
    depth_smoothness: float = 0.01
    patches: int = 64
    anneal_start: float = 0.5
    anneal_fraction: float = 0.2
    seed: int = 0
    device: str = "auto"

    def __post_init__(self) -> None:
        FIELDS.get(self.backend)
        if self.iters < 1 or self.rays < 2 or self.samples < 2:
            raise InputError("reconstruction settings", "iters >= 1, rays >= 2 and samples >= 2 are required")

    @property
    def field_lr(self) -> float:
        """The learning rate of the chosen backend's parameters."""
        return self.lr_mlp if self.backend == "mlp" else self.lr_field


@dataclass
class ReconResult:
    """A fitted field and its refined cameras.

    Attributes:
        field: the occupancy field (on the CPU).
        cameras: refined cameras, one per mask (OpenCV, world-to-camera, same pixel frames).
        bound: half-side of the field's cube.
        losses: BCE of each step.
        seconds: wall time of the optimisation.
        device: the device it ran on.
    """

    field: OccupancyField
    cameras: list[Camera]
    bound: float
    losses: list[float] = field(default_factory=list)
    seconds: float = 0.0
    device: str = "cpu"


@dataclass(frozen=True)
class PixelPools:
    """Per-image pools of flat pixel indices, concatenated: ``pixels`` (P,) with ``starts`` and ``sizes``
    (F,) per image. :meth:`sample` draws on the pools' device without a host sync (no per-image Python loop,
    no ``int()`` of a tensor), so a GPU step loop never waits on the host."""

    pixels: torch.Tensor
    starts: torch.Tensor
    sizes: torch.Tensor

    def sample(self, n: int, generator: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
        """``n`` (image, pixel) pairs: the image uniform, then a pixel uniform in its pool. Returns (n,), (n,)."""
        dev = self.pixels.device
        img = torch.randint(0, len(self.sizes), (n,), generator=generator, device=dev)
        size = self.sizes[img]
        r = (torch.rand(n, generator=generator, device=dev, dtype=torch.float64) * size).long()
        return img, self.pixels[self.starts[img] + torch.minimum(r, size - 1)]


def pixel_pools(pools: Sequence[torch.Tensor]) -> PixelPools:
    """:class:`PixelPools` of per-image index tensors (each non-empty)."""
    sizes = torch.tensor([len(p) for p in pools], dtype=torch.long, device=pools[0].device)
    if bool((sizes == 0).any()):
        raise InputError("masks", "a pixel pool is empty")
    return PixelPools(torch.cat(list(pools)), torch.cumsum(sizes, 0) - sizes, sizes)


def resolve_device(name: str) -> torch.device:
    """``auto`` -> CUDA when present, else CPU."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(name)


def object_radius(masks: Sequence[NDArray[np.bool_]], cameras: Sequence[Camera]) -> float:
    """Median over views of the silhouette's radius back-projected to the depth of the world origin."""
    radii = []
    for m, c in zip(masks, cameras, strict=True):
        ys, xs = np.nonzero(m)
        if len(xs) == 0:
            continue
        half_diag = 0.5 * np.hypot(xs.max() - xs.min() + 1, ys.max() - ys.min() + 1)
        z = float(c.t[2])
        radii.append(half_diag * abs(z) / np.sqrt(c.K[0, 0] * c.K[1, 1]))
    if not radii:
        raise InputError("masks", "every mask is empty")
    return float(np.median(radii))


def validate_masks(masks: Sequence[NDArray[np.bool_]], cameras: Sequence[Camera], names: Sequence[str]) -> None:
    """Clear errors for masks that cannot be used (wrong size, empty, full) and too few views."""
    if len(masks) != len(cameras):
        raise InputError("masks", f"{len(masks)} masks for {len(cameras)} cameras")
    if len(masks) < 3:
        raise InputError("cluster", f"reconstruction needs at least 3 views, got {len(masks)}")
    for m, c, n in zip(masks, cameras, names, strict=True):
        if m.shape != (c.height, c.width):
            raise InputError(n, f"mask is {m.shape[1]}x{m.shape[0]} but its image is {c.width}x{c.height}")
        if not m.any():
            raise InputError(n, "mask is empty (no foreground)")
        if m.all():
            raise InputError(n, "mask is full (no background)")


def reconstruct(
    masks: Sequence[NDArray[np.bool_]],
    cameras: Sequence[Camera],
    cfg: ReconConfig,
    names: Sequence[str] | None = None,
    bound: float | None = None,
    progress: Callable[[int, int, float], None] | None = None,
) -> ReconResult:
    """Fit an occupancy field to silhouettes while adjusting the cameras.

    Args:
        masks: (H, W) bool silhouettes, one per image.
        cameras: initial cameras (OpenCV, world-to-camera, each image's pixel frame).
        cfg: settings.
        names: image names for error messages.
        bound: half-side of the field's cube centred at the world origin (default: 1.4 x the object radius
            estimated from the masks).
        progress: called as ``progress(step, iters, loss)`` every 50 steps.
    """
    names = list(names) if names is not None else [f"image {i}" for i in range(len(masks))]
    validate_masks(masks, cameras, names)
    device = resolve_device(cfg.device)
    torch.manual_seed(cfg.seed)
    gen = torch.Generator(device=device).manual_seed(cfg.seed)
    B = float(bound) if bound is not None else 1.4 * object_radius(masks, cameras)
    fld = FIELDS.get(cfg.backend)(B).to(device)
    cams = CameraParams(cameras, cfg.optimize_rotation, cfg.optimize_translation, cfg.optimize_focal).to(device)

    _H, W = masks[0].shape
    mask_t = torch.tensor(np.stack(masks), device=device)
    flat = mask_t.reshape(len(masks), -1)
    fg_idx = [torch.nonzero(f)[:, 0] for f in flat]
    # patches: top-left pixels whose 2x2 block is foreground (an image without one samples its foreground)
    pm = mask_t[:, :-1, :-1] & mask_t[:, 1:, :-1] & mask_t[:, :-1, 1:] & mask_t[:, 1:, 1:]
    fg_pool = pixel_pools(fg_idx)
    bg_pool = pixel_pools([torch.nonzero(~f)[:, 0] for f in flat])
    patch_pool = pixel_pools([p if len(p) else q for p, q in zip((torch.nonzero(m.reshape(-1))[:, 0] for m in pm),
                                                                   fg_idx, strict=True)])  # fmt: skip

    def pick(pool: PixelPools, n: int) -> tuple[torch.Tensor, torch.Tensor]:
        return pool.sample(n, gen)

    cam_groups = [
        {"params": [p], "lr": lr, "base_lr": lr}
        for p, lr in ((cams.rot, cfg.lr_rotation), (cams.trans, cfg.lr_translation * B), (cams.log_focal, cfg.lr_focal))
        if p.requires_grad
    ]
    cam_opt = torch.optim.Adam(cam_groups) if cam_groups else None
    field_opt = torch.optim.Adam(fld.parameters(), lr=cfg.field_lr)
    depth0 = cams.trans.detach()[:, 2].abs()  # distance scale of each camera to the origin
    losses_t = torch.zeros(cfg.iters, device=device)
    t0 = time.perf_counter()
    half = cfg.rays // 2
    offs = torch.tensor([0, 1, W, W + 1], device=device)  # the 2x2 block of a patch's top-left pixel
    for step in range(cfg.iters):
        prog = step / max(cfg.iters - 1, 1)
        if fld.set_progress(prog):
            field_opt = torch.optim.Adam(fld.parameters(), lr=cfg.field_lr)
        anneal = min(1.0, cfg.anneal_start + (1 - cfg.anneal_start) * prog / max(cfg.anneal_fraction, 1e-9))
        img_f, pix_f = pick(fg_pool, half)
        img_b, pix_b = pick(bg_pool, cfg.rays - half)
        img = torch.cat([img_f, img_b])
        pix = torch.cat([pix_f, pix_b])
        use_patches = cfg.depth_smoothness > 0 and cfg.patches > 0
        if use_patches:
            img_p, pix_p = pick(patch_pool, cfg.patches)
            img = torch.cat([img, img_p.repeat_interleave(4)])
            pix = torch.cat([pix, (pix_p[:, None] + offs).reshape(-1)])
        uv = torch.stack([(pix % W).float(), (pix // W).float()], dim=1)
        target = flat[img, pix].float()
        o, d = cams.rays(img, uv)
        zc = depth0[img]
        near, far, _ = ray_box(o, d, anneal * B)
        out = render_rays(fld, o, d, near, far, cfg.samples, jitter=True, generator=gen)
        loss_bce = F.binary_cross_entropy(out.prob.clamp(1e-5, 1 - 1e-5), target)
        loss = loss_bce
        if use_patches:
            dp = out.depth[-4 * cfg.patches :].reshape(-1, 4) / zc[-4 * cfg.patches :].reshape(-1, 4)
            loss = loss + cfg.depth_smoothness * ((dp[:, 0] - dp[:, 1]) ** 2 + (dp[:, 0] - dp[:, 2]) ** 2).mean()
        field_opt.zero_grad()
        if cam_opt is not None:
            cam_opt.zero_grad()
        loss.backward()
        field_opt.step()
        if cam_opt is not None and prog >= cfg.camera_warmup:
            decay = cfg.camera_lr_decay ** int(3 * prog)
            for g in cam_opt.param_groups:
                g["lr"] = g["base_lr"] * decay
            cam_opt.step()
        losses_t[step] = loss_bce.detach()  # kept on the device: no host sync inside the step loop
        if progress and (step % 50 == 0 or step == cfg.iters - 1):
            progress(step + 1, cfg.iters, float(losses_t[step]))
    losses = losses_t.cpu().tolist()
    seconds = time.perf_counter() - t0
    return ReconResult(
        field=fld.cpu(), cameras=cams.cpu().to_cameras(), bound=B, losses=losses, seconds=seconds, device=str(device)
    )
