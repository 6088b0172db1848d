"""Augmentation-pooled global embeddings (paper Eq. 1).

For each image I, N augmentations A_1..A_N (colour jitter, rotation, perspective; seeded per image) give
CLS features f_i = dino(A_i(I)) (D,); the embedding is z = [max_i f_i, mean_i f_i, min_i f_i] (3D,).
With N = 0 the plain image is embedded and z = [f, f, f]. Images (and masks) are first resized on the
shorter side and centre-cropped to the backbone's size; masking is applied after the augmentation, so a
masked image's background is exactly the fill (see :mod:`miner_core.features.preprocess`).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from numpy.typing import NDArray

from miner_core.errors import InputError
from miner_core.features.augment import AugmentConfig, augment
from miner_core.features.backbones import Backbone
from miner_core.features.collection import Collection, load_collection
from miner_core.features.preprocess import resize_crop, to_tensor

Progress = Callable[[int, int], None]

EMBED_BATCH = 8
"""Images per forward pass. Chosen on 2 CPU threads (AMD EPYC, 16 masked 640 x 480 images with 10 augmentations,
the DINOv2-initialised ViT-S/14 at 224 px, three runs): 0.72-0.81 s per image in batches of 8, 0.75-0.80 in
batches of 16, 0.84-0.91 in batches of 32 (the previous default); ``shapeminer bench --suite speed`` times all
three. A GPU likely wants larger batches: not measured (no device lent), so pass ``batch_size`` there."""


@dataclass(frozen=True)
class Embeddings:
    """Embeddings of a collection.

    Attributes:
        names: file names of the embedded images, in row order.
        embeddings: (N, 3D) float32 rows z = [max, mean, min].
        skipped: (file name, reason) of every image that could not be embedded.
    """

    names: list[str]
    embeddings: NDArray[np.float32]
    skipped: list[tuple[str, str]] = field(default_factory=list)

    def save(self, path: Path) -> None:
        """Write ``names`` and ``embeddings`` (and ``skipped_names``/``skipped_reasons``) to an .npz file,
        atomically (temporary file, then rename)."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(path.name + ".tmp.npz")
        np.savez(
            tmp,
            names=np.array(self.names, dtype=str),
            embeddings=self.embeddings,
            skipped_names=np.array([s[0] for s in self.skipped], dtype=str),
            skipped_reasons=np.array([s[1] for s in self.skipped], dtype=str),
        )
        tmp.replace(path)

    @classmethod
    def load(cls, path: Path) -> Embeddings:
        """Read a file written by :meth:`save` (or any .npz with ``names`` and ``embeddings``)."""
        try:
            with np.load(path) as f:
                names = [str(n) for n in f["names"]]
                emb = np.asarray(f["embeddings"], dtype=np.float32)
                skipped = list(zip(f.get("skipped_names", []), f.get("skipped_reasons", []), strict=True))
        except (OSError, KeyError, ValueError) as e:
            raise InputError(path, f"not an embeddings file with 'names' and 'embeddings' ({e})") from None
        if emb.ndim != 2 or len(emb) != len(names):
            raise InputError(path, f"embeddings of shape {emb.shape} for {len(names)} names")
        return cls(names, emb, [(str(a), str(b)) for a, b in skipped])


def pool(features: torch.Tensor) -> torch.Tensor:
    """(A, D) features of one image's augmentations -> (3D,) [max, mean, min]."""
    return torch.cat([features.max(0).values, features.mean(0), features.min(0).values])


@torch.inference_mode()
def embed_arrays(
    images: Sequence[NDArray[np.uint8]],
    backbone: Backbone,
    augmentations: int = 10,
    masks: Sequence[NDArray[np.bool_]] | None = None,
    seed: int = 0,
    batch_size: int = EMBED_BATCH,
    augment_config: AugmentConfig | None = None,
    progress: Progress | None = None,
) -> NDArray[np.float32]:
    """(H, W, 3) uint8 RGB images (and optional (H, W) masks) -> (N, 3D) embeddings (module docstring).

    Image i's augmentations are drawn from ``numpy.random.default_rng([seed, i])``.
    """
    if augmentations < 0:
        raise InputError("--augmentations", f"must be 0 or more, got {augmentations}")
    if masks is not None and len(masks) != len(images):
        raise InputError("masks", f"{len(masks)} masks for {len(images)} images")
    size = backbone.image_size
    out: list[torch.Tensor] = []
    pending: list[NDArray[np.uint8]] = []
    pending_masks: list[NDArray[np.bool_] | None] = []
    owners: list[int] = []
    feats: dict[int, list[torch.Tensor]] = {}

    def flush() -> None:
        if not pending:
            return
        f = backbone.cls_features(to_tensor(pending, pending_masks)).float().cpu()
        for o, row in zip(owners, f, strict=True):
            feats.setdefault(o, []).append(row)
        pending.clear()
        pending_masks.clear()
        owners.clear()

    for i, img in enumerate(images):
        im = resize_crop(img, size)
        m = resize_crop(masks[i], size, nearest=True) if masks is not None else None
        rng = np.random.default_rng([seed, i])
        views = [(im, m)] if augmentations == 0 else [augment(im, m, rng, augment_config) for _ in range(augmentations)]
        for a_im, a_m in views:
            pending.append(a_im)
            pending_masks.append(a_m)
            owners.append(i)
            if len(pending) >= batch_size:
                flush()
        if progress is not None:
            progress(i + 1, len(images))
    flush()
    for i in range(len(images)):
        out.append(pool(torch.stack(feats[i])))
    if not out:
        return np.zeros((0, 0), np.float32)
    return np.asarray(torch.stack(out).numpy(), dtype=np.float32)


def embed_collection(
    col: Collection,
    backbone: Backbone,
    augmentations: int = 10,
    seed: int = 0,
    batch_size: int = EMBED_BATCH,
    progress: Progress | None = None,
) -> Embeddings:
    """Embed a loaded :class:`~miner_core.features.collection.Collection` (masked when it has masks)."""
    emb = embed_arrays(col.images, backbone, augmentations, col.masks, seed, batch_size, progress=progress)
    return Embeddings(list(col.names), emb, list(col.skipped))


def embed_folder(
    folder: Path,
    backbone: Backbone,
    augmentations: int = 10,
    mask_dir: Path | None = None,
    seed: int = 0,
    batch_size: int = EMBED_BATCH,
    progress: Progress | None = None,
) -> Embeddings:
    """Embed every image of ``folder`` (masks from ``mask_dir`` by file stem); unusable images are skipped
    with their reason (:func:`~miner_core.features.collection.load_collection`)."""
    col = load_collection(folder, mask_dir)
    return embed_collection(col, backbone, augmentations, seed, batch_size, progress)
