"""Joint optimisation of an occupancy field and the cameras from silhouettes (bundle adjustment).

Loss (paper Eq. 6, 7): binary cross-entropy between each sampled pixel's mask value and the rendered
silhouette probability, with rays drawn half from foreground and half from background pixels; plus
``depth_smoothness`` times the squared difference of expected depths of neighbouring rays in 2x2 patches
(foreground patches). Samples lie where each ray crosses a cube centred at the origin; space annealing:
that cube's half-side starts at ``anneal_start`` of the field's and widens linearly to the whole field
over the first ``anneal_fraction`` of the iterations (near/far bounds confined, then expanded). The
cameras (rotation via Gram-Schmidt rows, translation, focal) get their own Adam learning rates, decayed
by ``camera_lr_decay`` at each third of the run, and start moving after ``camera_warmup`` of the run
(the field first fits the initial cameras). The field and its learning rate come from the backend's settings
(``ReconConfig.field``, a :class:`~miner_core.recon.fields.FieldConfig`).
"""

from __future__ import annotations

import copy
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np
import torch
import torch.nn.functional as F
from numpy.typing import NDArray

from miner_core.errors import InputError
from miner_core.geometry.cameras import Camera
from miner_core.recon.camera_params import CameraParams
from miner_core.recon.fields import FIELDS, FieldConfig, GridFieldConfig, OccupancyField
from miner_core.recon.volume_render import ray_box, render_rays

_DEFAULT_FIELD = GridFieldConfig()  # ReconConfig's default ``field``, told apart from a given one by identity


@dataclass
class ReconConfig:
    """Settings of one cluster's reconstruction (each is a ``shapeminer reconstruct`` option or preset).

    Attributes:
        backend: field backend by registry name (grid | mlp); default: ``field``'s (grid when neither is
            given). After construction it is always the name of ``field``'s backend.
        field: the backend's settings (:class:`~miner_core.recon.fields.GridFieldConfig` |
            :class:`~miner_core.recon.fields.MLPFieldConfig`: schedule or widths, and the Adam learning rate
            of the field's parameters); default: the defaults of ``backend``'s. A ``field`` of another
            backend than a given ``backend`` is an error.
        iters: optimisation steps.
        rays: rays per step (half foreground, half background).
        samples: samples per ray.
        lr_rotation / lr_translation / lr_focal: Adam learning rates of the camera groups (rotation rows,
            translation in units of the field's half-side, so that the world's scale does not matter, and
            log focal).
        camera_lr_decay: factor applied to the camera learning rates at each third of the run.
        camera_warmup: fraction of the run before the cameras move.
        optimize_rotation / optimize_translation / optimize_focal: which camera groups are adjusted.
        depth_smoothness: weight of the depth-smoothness term.
        patches: 2x2 patches per step for that term.
        anneal_start / anneal_fraction: space annealing (see module docstring).
        race_fraction: when several start cameras compete (:mod:`miner_core.recon.candidates`), the
            fraction of the run after which only the lowest training loss goes on (1: every start runs to
            the end and the lowest converged loss is kept).
        race_margin: at the race point, the starts whose training loss is within this fraction of the
            lowest go on too (near ties are settled by the converged loss).
        reselect_from: the pose search's reselected run (:mod:`miner_core.recon.pose_search`) starts from the
            kept run's field at this fraction of the schedule and runs the rest of it (a warm start); 0: a new
            field from the first step, raced against the kept run.
        coherence_misses: the pose search's silhouette coherence forgives this share of the other views
            carving a voxel (:class:`~miner_core.recon.coherence.SilhouetteCoherence`; 0, the default: every
            view carves).
        seed: seed of ray sampling and jitter.
        device: torch device ("cpu", "cuda", "auto").
    """

    backend: str | None = None
    field: FieldConfig = _DEFAULT_FIELD
    iters: int = 800
    rays: int = 1024
    samples: int = 48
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
    race_fraction: float = 0.25
    race_margin: float = 0.05
    reselect_from: float = 0.0
    coherence_misses: float = 0.0
    seed: int = 0
    device: str = "auto"

    def __post_init__(self) -> None:
        name = self.field.name if self.backend is None else self.backend
        config = FIELDS.get(name)  # an unknown name raises with the valid ones
        if self.field.name != name:
            if self.field is not _DEFAULT_FIELD:
                raise InputError(
                    "reconstruction settings", f"backend {name!r} with the settings of the {self.field.name!r} field"
                )
            self.field = config()  # backend="mlp" alone: that backend's defaults
        self.backend = name
        if self.iters < 1 or self.rays < 2 or self.samples < 2:
            raise InputError("reconstruction settings", "iters >= 1, rays >= 2 and samples >= 2 are required")
        if not 0 < self.race_fraction <= 1:
            raise InputError("reconstruction settings", f"race_fraction must be in (0, 1], got {self.race_fraction}")
        if not 0 <= self.coherence_misses < 1:
            raise InputError(
                "reconstruction settings", f"coherence_misses must be in [0, 1), got {self.coherence_misses}"
            )
        if not 0 <= self.reselect_from < 1:
            raise InputError("reconstruction settings", f"reselect_from must be in [0, 1), got {self.reselect_from}")
        if self.race_margin < 0:
            raise InputError("reconstruction settings", f"race_margin must be >= 0, got {self.race_margin}")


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


class BundleAdjustment:
    """One run of the joint optimisation, advanced in pieces: :meth:`run` takes steps up to a given one and
    :meth:`result` snapshots the field and cameras. Running it to ``cfg.iters`` in one call or in several
    gives the same result (the schedule depends on the step only; sampling has its own generator), so a run
    can be stopped early and resumed, as the candidate race does (:mod:`miner_core.recon.candidates`).

    Args:
        masks: (H, W) bool silhouettes, one per image.
        cameras: initial cameras (OpenCV, world-to-camera, each image's pixel frame).
        cfg: settings.
        names: image names for error messages.
        bound: half-side of the field's cube centred at the world origin (default: 1.4 x the object radius
            estimated from the masks; ``field``'s when it is given).
        field: a fitted field to start from instead of a new one (copied; a warm start).
        start_step: the step the run starts at: the field's schedule (coarse-to-fine, annealing) goes on from
            there to ``cfg.iters``, as in the rest of a whole run, and so do the cameras' (warm-up, decay)
            without ``field``; with ``field`` the cameras' schedule runs over the steps left, so that cameras
            new to the field move as far as in a whole run.
    """

    def __init__(
        self,
        masks: Sequence[NDArray[np.bool_]],
        cameras: Sequence[Camera],
        cfg: ReconConfig,
        names: Sequence[str] | None = None,
        bound: float | None = None,
        field: OccupancyField | None = None,
        start_step: int = 0,
    ) -> None:
        names = list(names) if names is not None else [f"image {i}" for i in range(len(masks))]
        validate_masks(masks, cameras, names)
        self.cfg = cfg
        self.device = device = resolve_device(cfg.device)
        torch.manual_seed(cfg.seed)
        self.gen = torch.Generator(device=device).manual_seed(cfg.seed)
        if not 0 <= start_step < cfg.iters:
            raise InputError("reconstruction settings", f"start_step must be in [0, {cfg.iters}), got {start_step}")
        if bound is None:
            bound = field.bound if field is not None else 1.4 * object_radius(masks, cameras)
        self.bound = B = float(bound)
        self.warm = field is not None
        self.field = (copy.deepcopy(field) if field is not None else cfg.field.setup(B)).to(device)
        self.field.set_progress(start_step / max(cfg.iters - 1, 1))
        self.cams = CameraParams(cameras, cfg.optimize_rotation, cfg.optimize_translation, cfg.optimize_focal).to(
            device
        )
        self._sample_pools(masks)
        cam_groups = [
            {"params": [p], "lr": lr, "base_lr": lr}
            for p, lr in (
                (self.cams.rot, cfg.lr_rotation),
                (self.cams.trans, cfg.lr_translation * B),
                (self.cams.log_focal, cfg.lr_focal),
            )
            if p.requires_grad
        ]
        self.cam_opt = torch.optim.Adam(cam_groups) if cam_groups else None
        self.field_opt = torch.optim.Adam(self.field.parameters(), lr=cfg.field.lr)
        self.depth0 = self.cams.trans.detach()[:, 2].abs()  # distance scale of each camera to the origin
        self.losses_t = torch.zeros(cfg.iters, device=device)
        self.first = self.step = start_step
        self.seconds = 0.0

    def _sample_pools(self, masks: Sequence[NDArray[np.bool_]]) -> None:
        """Pixel pools of foreground, background and 2x2 foreground patches (top-left pixels; an image
        without a patch samples its foreground)."""
        mask_t = torch.tensor(np.stack(masks), device=self.device)
        self.width = mask_t.shape[2]
        self.flat = mask_t.reshape(len(masks), -1)
        fg_idx = [torch.nonzero(f)[:, 0] for f in self.flat]
        pm = mask_t[:, :-1, :-1] & mask_t[:, 1:, :-1] & mask_t[:, :-1, 1:] & mask_t[:, 1:, 1:]
        self.fg_pool = pixel_pools(fg_idx)
        self.bg_pool = pixel_pools([torch.nonzero(~f)[:, 0] for f in self.flat])
        self.patch_pool = pixel_pools(
            [p if len(p) else q for p, q in zip((torch.nonzero(m.reshape(-1))[:, 0] for m in pm), fg_idx, strict=True)]
        )
        W = self.width
        self.offs = torch.tensor([0, 1, W, W + 1], device=self.device)  # the 2x2 block of a top-left pixel

    def _rays(self) -> tuple[torch.Tensor, torch.Tensor]:
        """One step's (image, flat pixel) pairs: half foreground, half background, then the patches' 2x2
        blocks (4 per patch, last)."""
        cfg, gen = self.cfg, self.gen
        half = cfg.rays // 2
        img_f, pix_f = self.fg_pool.sample(half, gen)
        img_b, pix_b = self.bg_pool.sample(cfg.rays - half, gen)
        img = torch.cat([img_f, img_b])
        pix = torch.cat([pix_f, pix_b])
        if self.use_patches:
            img_p, pix_p = self.patch_pool.sample(cfg.patches, gen)
            img = torch.cat([img, img_p.repeat_interleave(4)])
            pix = torch.cat([pix, (pix_p[:, None] + self.offs).reshape(-1)])
        return img, pix

    @property
    def use_patches(self) -> bool:
        return self.cfg.depth_smoothness > 0 and self.cfg.patches > 0

    def _loss(self, prog: float) -> tuple[torch.Tensor, torch.Tensor]:
        """The step's loss and its BCE term at schedule position ``prog`` in [0, 1]."""
        cfg, W = self.cfg, self.width
        anneal = min(1.0, cfg.anneal_start + (1 - cfg.anneal_start) * prog / max(cfg.anneal_fraction, 1e-9))
        img, pix = self._rays()
        uv = torch.stack([(pix % W).float(), (pix // W).float()], dim=1)
        target = self.flat[img, pix].float()
        o, d = self.cams.rays(img, uv)
        near, far, _ = ray_box(o, d, anneal * self.bound)
        n = 4 * cfg.patches if self.use_patches else 0
        out = render_rays(self.field, o, d, near, far, cfg.samples, jitter=True, generator=self.gen, depth_rays=n)
        loss_bce = F.binary_cross_entropy(out.prob.clamp(1e-5, 1 - 1e-5), target)
        loss = loss_bce
        if self.use_patches:  # out.depth: the patches' rays only
            dp = out.depth.reshape(-1, 4) / self.depth0[img[-n:]].reshape(-1, 4)
            loss = loss + cfg.depth_smoothness * ((dp[:, 0] - dp[:, 1]) ** 2 + (dp[:, 0] - dp[:, 2]) ** 2).mean()
        return loss, loss_bce

    def run(self, until: int | None = None, progress: Callable[[int, int, float], None] | None = None) -> None:
        """Take the steps up to ``until`` (default ``cfg.iters``; clamped to it); ``progress(step, iters,
        loss)`` every 50 steps and at the last."""
        cfg = self.cfg
        end = cfg.iters if until is None else min(until, cfg.iters)
        t0 = time.perf_counter()
        for step in range(self.step, end):
            prog = step / max(cfg.iters - 1, 1)
            if self.field.set_progress(prog):
                self.field_opt = torch.optim.Adam(self.field.parameters(), lr=cfg.field.lr)
            loss, loss_bce = self._loss(prog)
            self.field_opt.zero_grad()
            if self.cam_opt is not None:
                self.cam_opt.zero_grad()
            loss.backward()
            self.field_opt.step()
            # the cameras' schedule (warm-up, decay at each third) runs over the steps this run takes from a
            # new field; a warm start's cameras get it over their own steps, so new poses move as far
            cam_prog = (step - self.first) / max(cfg.iters - 1 - self.first, 1) if self.warm else prog
            if self.cam_opt is not None and cam_prog >= cfg.camera_warmup:
                decay = cfg.camera_lr_decay ** int(3 * cam_prog)
                for g in self.cam_opt.param_groups:
                    g["lr"] = g["base_lr"] * decay
                self.cam_opt.step()
            self.losses_t[step] = loss_bce.detach()  # kept on the device: no host sync inside the step loop
            if progress and (step % 50 == 0 or step == cfg.iters - 1):
                progress(step + 1, cfg.iters, float(self.losses_t[step]))
        self.step = max(self.step, end)
        self.seconds += time.perf_counter() - t0

    @property
    def done(self) -> bool:
        return self.step >= self.cfg.iters

    def recent_loss(self, window: int) -> float:
        """Mean BCE of the last ``window`` steps taken (a host sync: call it between runs)."""
        if self.step == self.first:
            raise ValueError("no steps taken")
        return float(self.losses_t[max(self.step - window, self.first) : self.step].mean())

    def result(self) -> ReconResult:
        """A copy of the field (on the CPU) and cameras as they are now, with the losses of the steps taken
        (from ``start_step``)."""
        return ReconResult(
            field=copy.deepcopy(self.field).cpu(),
            cameras=self.cams.to_cameras(),
            bound=self.bound,
            losses=self.losses_t[self.first : self.step].cpu().tolist(),
            seconds=self.seconds,
            device=str(self.device),
        )


def reconstruct(
    masks: Sequence[NDArray[np.bool_]],
    cameras: Sequence[Camera],
    cfg: ReconConfig,
    names: Sequence[str] | None = None,
    bound: float | None = None,
    progress: Callable[[int, int, float], None] | None = None,
) -> ReconResult:
    """Fit an occupancy field to silhouettes while adjusting the cameras: a :class:`BundleAdjustment` of
    these arguments (see its Args) run to the end, ``progress(step, iters, loss)`` called every 50 steps."""
    ba = BundleAdjustment(masks, cameras, cfg, names=names, bound=bound)
    ba.run(progress=progress)
    return ba.result()
